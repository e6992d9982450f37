"""How far past LiDAR sweeps, moved into the current ego frame, land from the ground truth.

For each frame of a `nexo synth` sequence whose scene holds the frame `age` frames back, the
sweep of that frame (thinned to a beam subset like `--prompt lidar4`) is moved with the
frames' world -> ego poses, projected into every pinhole camera of the current frame, and
its depth compared with the current ground truth at the nearest pixel. The same for the
current sweep. The share of points more than 20 % off says how much an accumulated sweep
puts where the scene has changed (objects that moved, near surfaces the LiDAR cannot see)
beyond what the LiDAR-camera parallax of the current sweep does.

    python3 python/tools/sweep_outliers.py data/val_seq_nuscenes_s1001 --frames 40 --keep 4

numpy only; pinhole rigs only (the nuscenes and waymo5 rigs).
"""

import argparse
import json
import re

import numpy as np


def rig_cameras(path):
    text = open(path).read()
    cams = []
    for block in text.split("[[camera]]")[1:]:

        def field(key):
            return re.search(r"^" + key + r"\s*=\s*(.+?)\s*(#.*)?$", block, re.M).group(1)

        if re.search(r"^distortion_model", block, re.M):
            raise SystemExit("sweep_outliers: pinhole cameras only")
        w, x, y, z = json.loads(field("rotation"))
        rot = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        cams.append(
            dict(
                name=json.loads(field("name")),
                width=int(field("width")),
                height=int(field("height")),
                fx=float(field("fx")),
                fy=float(field("fy")),
                cx=float(field("cx")),
                cy=float(field("cy")),
                rot=rot,  # camera -> ego
                t=np.array(json.loads(field("translation"))),
            )
        )
    return cams


def relative_error(points, cam, gt):
    """|d - gt| / gt of the points (ego frame) that land on a pixel with ground truth."""
    pc = (points - cam["t"]) @ cam["rot"]  # ego -> camera: R^T (p - t)
    pc = pc[pc[:, 2] > 0.5]
    u = np.round(cam["fx"] * pc[:, 0] / pc[:, 2] + cam["cx"]).astype(int)
    v = np.round(cam["fy"] * pc[:, 1] / pc[:, 2] + cam["cy"]).astype(int)
    inside = (u >= 0) & (u < cam["width"]) & (v >= 0) & (v < cam["height"])
    d, g = pc[inside, 2], gt[v[inside], u[inside]]
    hit = g > 0
    return np.abs(d[hit] - g[hit]) / g[hit]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--keep", type=int, default=4, help="beams kept of 32 (lidar4: 4)")
    ap.add_argument("--ages", type=int, nargs="+", default=[1, 2, 3])
    a = ap.parse_args()
    frames = json.load(open(f"{a.data}/manifest.json"))["frame_list"]
    cams = rig_cameras(f"{a.data}/rig.toml")
    step = 32 // a.keep

    def sweep(f):
        p = np.load(f"{a.data}/{f['dir']}/lidar.npy")
        return p[p[:, 4] % step == 0][:, :3]

    for age in a.ages:
        cur, past = [], []
        for i in range(age, min(a.frames, len(frames))):
            f, p = frames[i], frames[i - age]
            if f["scene"] != p["scene"]:
                continue
            rel = np.array(f["world_to_ego"]) @ np.linalg.inv(np.array(p["world_to_ego"]))
            moved = sweep(p) @ rel[:3, :3].T + rel[:3, 3]
            for c in cams:
                gt = np.load(f"{a.data}/{f['dir']}/{c['name']}.depth.npy")
                cur.append(relative_error(sweep(f), c, gt))
                past.append(relative_error(moved, c, gt))
        for name, e in (("current sweep", np.concatenate(cur)), (f"sweep {age} back", np.concatenate(past))):
            print(f"age {age}: {name}: {len(e)} points, {100 * (e > 0.2).mean():.1f} % over 20 % off")


if __name__ == "__main__":
    main()
