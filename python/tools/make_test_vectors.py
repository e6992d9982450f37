"""Offline generator of the committed cross-language test vectors in tests/data/.

- fourier_vectors.json: γ(θ, φ) computed with numpy (float64) from the definition in
  src/erpe.rs / python/nexo_model/erpe.py — the Rust and Python implementations are both
  checked against it.
- nuscenes_view_points.json: ego-frame points projected with the nuScenes devkit
  (`map_pointcloud_to_image`'s steps: translate by −t, rotate by Rᵀ, `view_points` with K,
  normalize=True) for nuScenes-style calibrated_sensor rows.

Run: python python/tools/make_test_vectors.py  (needs numpy, pyquaternion, nuscenes-devkit
installed with --no-deps; the devkit's geometry_utils is imported by path because the
package __init__ pulls in OpenCV).
"""
import importlib.util
import json
import math
import pathlib
import sys

import numpy as np
from pyquaternion import Quaternion

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "python"))
from nexo_model.erpe import fourier_features_np  # noqa: E402


def load_view_points():
    spec = importlib.util.find_spec("nuscenes")
    path = pathlib.Path(spec.submodule_search_locations[0]) / "utils" / "geometry_utils.py"
    s = importlib.util.spec_from_file_location("nusc_geometry_utils", path)
    mod = importlib.util.module_from_spec(s)
    s.loader.exec_module(mod)
    return mod.view_points


def fourier_vectors():
    rng = np.random.default_rng(7)
    angles = [(0.0, 0.0), (math.pi, 0.0), (-math.pi, 0.0), (math.pi / 2, -0.3),
              (-math.pi / 2, 0.3), (0.1, math.pi / 2), (3.1, -math.pi / 2), (1e-7, -1e-7)]
    angles += [(float(t), float(p)) for t, p in zip(rng.uniform(-math.pi, math.pi, 24),
                                                     rng.uniform(-math.pi / 2, math.pi / 2, 24))]
    th = np.array([a[0] for a in angles], dtype=np.float64)
    ph = np.array([a[1] for a in angles], dtype=np.float64)
    feats = fourier_features_np(th, ph)
    return {"definition": "see src/erpe.rs: [sin(2^k θ)]_k ++ [cos(2^k θ)]_k ++ [sin(2^k φ)]_k ++ [cos(2^k φ)]_k, k = 0..L-1",
            "octaves": int(feats.shape[1] // 4),
            "cases": [{"theta": a[0], "phi": a[1], "features": [float(x) for x in f]} for a, f in zip(angles, feats)]}


def view_points_vectors():
    view_points = load_view_points()
    rng = np.random.default_rng(11)
    rows = [
        # CAM_FRONT as in the example rig file.
        dict(channel="CAM_FRONT", translation=[1.70, 0.02, 1.51], rotation=[0.4998, -0.5030, 0.4997, -0.4973],
             camera_intrinsic=[[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]]),
        # A left-looking camera with a little pitch and roll.
        dict(channel="CAM_FRONT_LEFT", translation=[1.52, 0.49, 1.51],
             rotation=list((Quaternion(axis=[0, 0, 1], angle=math.radians(55.2)) *
                            Quaternion(axis=[0, 1, 0], angle=math.radians(-1.5)) *
                            Quaternion(0.5, -0.5, 0.5, -0.5)).elements),
             camera_intrinsic=[[1272.6, 0.0, 826.6], [0.0, 1272.6, 479.8], [0.0, 0.0, 1.0]]),
        dict(channel="CAM_BACK", translation=[0.03, 0.00, 1.58],
             rotation=list((Quaternion(axis=[0, 0, 1], angle=math.radians(179.9)) *
                            Quaternion(0.5, -0.5, 0.5, -0.5)).elements),
             camera_intrinsic=[[809.2, 0.0, 829.2], [0.0, 809.2, 481.8], [0.0, 0.0, 1.0]]),
    ]
    cases = []
    for row in rows:
        q = Quaternion(row["rotation"])
        # Ego points in front of this camera (1-60 m), plus a few random.
        fwd = q.rotation_matrix @ np.array([0.0, 0.0, 1.0])
        pts = []
        for _ in range(40):
            d = rng.uniform(1.0, 60.0)
            lateral = rng.normal(0, 0.35, 3)
            pts.append(np.array(row["translation"]) + d * (fwd + lateral))
        pts = np.array(pts).T  # 3 x n
        pc = pts - np.array(row["translation"])[:, None]
        pc = q.rotation_matrix.T @ pc
        uv = view_points(pc, np.array(row["camera_intrinsic"]), normalize=True)
        cases.append({**row, "points_ego": pts.T.tolist(), "pixels": uv[:2].T.tolist(), "depth": pc[2].tolist()})
    return {"source": "nuscenes-devkit 1.2.0 geometry_utils.view_points", "cameras": cases}


def main():
    out = ROOT / "tests" / "data"
    out.mkdir(parents=True, exist_ok=True)
    (out / "fourier_vectors.json").write_text(json.dumps(fourier_vectors(), indent=1))
    (out / "nuscenes_view_points.json").write_text(json.dumps(view_points_vectors(), indent=1))
    print("wrote", out / "fourier_vectors.json", out / "nuscenes_view_points.json")


if __name__ == "__main__":
    main()
