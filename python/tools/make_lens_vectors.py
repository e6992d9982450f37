"""Reference vectors for nexo's lens models, from implementations independent of nexo's:
OpenCV (`cv2.undistortPointsIter`, `cv2.projectPoints`) for plumb_bob and rational_polynomial,
and for the equidistant fisheye numpy's polynomial root finder (OpenCV's fisheye functions
stop at 90°, the rig's fisheyes reach 97°).

  python python/tools/make_lens_vectors.py     # writes tests/data/lens_vectors.json

A rig nexo never shipped (two fisheyes, a plumb_bob and a rational camera at 288x160, the
network size), and per camera:
  * pixels (the network's patch centres and a grid) with their unit rays in the camera frame
    (null where the pixel is outside the lens's valid domain) and the ERPE angles (theta,
    phi) of the patch centres in the ego frame;
  * random rays with their projected pixels.
"""
import json
import math
import pathlib

import cv2
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[2]
W, H, PATCH = 288, 160, 16


def look(yaw_deg, pitch_deg):
    """camera->ego rotation for a camera looking along yaw/pitch (ego x fwd, y left, z up)."""
    y, p = math.radians(yaw_deg), math.radians(pitch_deg)
    base = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    # pitch up = rotation about -y
    ry = np.array([[math.cos(p), 0, -math.sin(p)], [0, 1, 0], [math.sin(p), 0, math.cos(p)]])
    return rz @ ry @ base


CAMERAS = [
    dict(name="FISH_FRONT", model="equidistant", d=[-0.015, 0.002, -0.0003, 0.00001],
         fx=84.0, fy=84.0, cx=143.5, cy=79.5, yaw=0.0, pitch=-20.0, t=[3.7, 0.0, 0.6]),
    dict(name="PB_LEFT", model="plumb_bob", d=[-0.28, 0.07, 0.0006, -0.0004, -0.008],
         fx=150.0, fy=151.0, cx=144.2, cy=80.1, yaw=80.0, pitch=-8.0, t=[2.0, 0.95, 1.1]),
    dict(name="FISH_REAR", model="equidistant", d=[0.01, -0.004, 0.0008, -0.00006],
         fx=80.0, fy=80.5, cx=143.0, cy=80.0, yaw=180.0, pitch=-25.0, t=[-0.9, 0.0, 0.8]),
    dict(name="RAT_RIGHT", model="rational_polynomial",
         d=[0.4, -0.05, 0.0003, 0.0002, 0.001, 0.75, 0.02, 0.002],
         fx=160.0, fy=160.0, cx=143.5, cy=79.5, yaw=-85.0, pitch=-5.0, t=[2.0, -0.95, 1.1]),
]


def fisheye_ray(c, u, v):
    """Unit camera ray of a pixel of an equidistant fisheye, or None past the domain."""
    xd, yd = (u - c["cx"]) / c["fx"], (v - c["cy"]) / c["fy"]
    td = math.hypot(xd, yd)
    if td == 0.0:
        return [0.0, 0.0, 1.0]
    k1, k2, k3, k4 = c["d"]
    # theta (1 + k1 theta^2 + ...) - td = 0: the smallest positive real root, where the
    # polynomial is still increasing.
    poly = [k4, 0, k3, 0, k2, 0, k1, 0, 1, -td]
    roots = [r.real for r in np.roots(poly) if abs(r.imag) < 1e-12 and 0 <= r.real <= math.pi]
    deriv = np.polyder(np.poly1d([k4, 0, k3, 0, k2, 0, k1, 0, 1, 0]))
    roots = sorted(r for r in roots if all(deriv(t) > 0 for t in np.linspace(0, r, 200)))
    if not roots:
        return None
    th = roots[0]
    s = math.sin(th) / td
    return [xd * s, yd * s, math.cos(th)]


def fisheye_project(c, ray):
    x, y, z = ray
    rxy = math.hypot(x, y)
    th = math.atan2(rxy, z)
    k1, k2, k3, k4 = c["d"]
    td = th * (1 + k1 * th**2 + k2 * th**4 + k3 * th**6 + k4 * th**8)
    if rxy == 0:
        return [c["cx"], c["cy"]]
    return [c["fx"] * td * x / rxy + c["cx"], c["fy"] * td * y / rxy + c["cy"]]


def cv_ray(c, u, v):
    K = np.array([[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1]], dtype=np.float64)
    D = np.array(c["d"], dtype=np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 500, 1e-15)
    p = cv2.undistortPointsIter(np.array([[[u, v]]], dtype=np.float64), K, D, None, None, crit)
    x, y = p[0, 0]
    # Keep only inversions that project back onto the pixel (OpenCV iterates blindly).
    if not (math.isfinite(x) and math.isfinite(y)):
        return None
    back = cv_project(c, [x, y, 1.0])
    if not math.hypot(back[0] - u, back[1] - v) <= 1e-6:
        return None
    n = math.sqrt(x * x + y * y + 1)
    return [x / n, y / n, 1 / n]


def cv_project(c, ray):
    K = np.array([[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1]], dtype=np.float64)
    D = np.array(c["d"], dtype=np.float64)
    pts, _ = cv2.projectPoints(np.array([ray], dtype=np.float64), np.zeros(3), np.zeros(3), K, D)
    return [float(pts[0, 0, 0]), float(pts[0, 0, 1])]


def main():
    rng = np.random.default_rng(7)
    out = {"width": W, "height": H, "patch": PATCH, "cameras": []}
    centres = [(cc * PATCH + (PATCH - 1) / 2, r * PATCH + (PATCH - 1) / 2)
               for r in range(H // PATCH) for cc in range(W // PATCH)]
    grid = [(u, v) for v in np.linspace(-0.5, H - 0.5, 9) for u in np.linspace(-0.5, W - 0.5, 13)]
    for c in CAMERAS:
        fish = c["model"] == "equidistant"
        ray = (lambda u, v: fisheye_ray(c, u, v)) if fish else (lambda u, v: cv_ray(c, u, v))
        proj = (lambda r: fisheye_project(c, r)) if fish else (lambda r: cv_project(c, r))
        R = look(c["yaw"], c["pitch"])
        pixels, angles = [], []
        for u, v in centres + grid:
            r = ray(float(u), float(v))
            pixels.append({"u": float(u), "v": float(v), "ray": r})
        for u, v in centres:
            r = ray(float(u), float(v))
            if r is None:
                angles.append(None)
                continue
            e = R @ np.array(r)
            angles.append([math.atan2(e[1], e[0]), math.atan2(e[2], math.hypot(e[0], e[1]))])
        rays = []
        max_angle = math.radians(96.0 if fish else 55.0)
        while len(rays) < 64:
            th = rng.uniform(0, max_angle)
            az = rng.uniform(-math.pi, math.pi)
            r = [math.sin(th) * math.cos(az), math.sin(th) * math.sin(az), math.cos(th)]
            p = proj(r)
            if all(math.isfinite(x) for x in p):
                rays.append({"ray": r, "pixel": p})
        rot = R.tolist()
        out["cameras"].append({**c, "rotation_matrix": rot, "pixels": pixels, "angles": angles,
                               "rays": rays})
    path = ROOT / "tests/data/lens_vectors.json"
    path.write_text(json.dumps(out, indent=1))
    print(f"wrote {path}: {len(CAMERAS)} cameras")


if __name__ == "__main__":
    main()
