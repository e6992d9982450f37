"""Reading `nexo synth` datasets (format: src/synth/dataset.rs) into RAM, in ring order.

Per frame we keep: images u8 [V,H,W,3], depth f16 [V,H,W] (0 = sky), anchors f32 [V,A,3],
anchor_mask f32 [V,A], fourier f32 [V,N,24] (from erpe_angles.npy), K [V,3,3],
R [V,3,3] (camera->ego), t [V,3] (camera->ego, m). Cameras are re-ordered into ring
order: ascending yaw = atan2(axis_y, axis_x) of the optical axis in the ego frame.
"""
import json
import math
import pathlib
import tomllib

import numpy as np
from PIL import Image

from .erpe import fourier_from_angles

MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def quat_wxyz_to_R(q):
    w, x, y, z = [float(a) for a in q]
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ], dtype=np.float64)


def load_rig(path):
    t = tomllib.loads(pathlib.Path(path).read_text())
    cams = []
    for c in t["camera"]:
        if "rotation" in c:
            R = quat_wxyz_to_R(c["rotation"])
        else:
            R = np.array(c["rotation_matrix"], dtype=np.float64).reshape(3, 3)
        K = np.array([[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1]], dtype=np.float64)
        cams.append(dict(name=c["name"], width=int(c["width"]), height=int(c["height"]), K=K, R=R,
                         t=np.array(c["translation"], dtype=np.float64)))
    return cams


def yaw(cam):
    axis = cam["R"][:, 2]  # optical axis (camera z) in the ego frame
    return math.atan2(axis[1], axis[0])


def ring_order(cams):
    """Indices of cams sorted by ascending yaw (the order the Rust runtime feeds)."""
    return sorted(range(len(cams)), key=lambda i: yaw(cams[i]))


def load_frame(fdir):
    fdir = pathlib.Path(fdir)
    cams = load_rig(fdir / "rig.toml")
    order = ring_order(cams)
    cams = [cams[i] for i in order]
    images = np.stack([np.asarray(Image.open(fdir / f"{c['name']}.png").convert("RGB")) for c in cams])
    depth = np.stack([np.load(fdir / f"{c['name']}.depth.npy") for c in cams]).astype(np.float16)
    anchors = np.load(fdir / "anchors.npy")[order].astype(np.float32)
    mask = np.load(fdir / "anchor_mask.npy")[order].astype(np.float32)
    angles = np.load(fdir / "erpe_angles.npy")[order]
    return dict(
        names=[c["name"] for c in cams],
        images=images, depth=depth, anchors=anchors, mask=mask,
        fourier=fourier_from_angles(angles),
        K=np.stack([c["K"] for c in cams]).astype(np.float32),
        R=np.stack([c["R"] for c in cams]).astype(np.float32),
        t=np.stack([c["t"] for c in cams]).astype(np.float32),
    )


def frame_dirs(root):
    root = pathlib.Path(root)
    man = json.loads((root / "manifest.json").read_text())
    return [root / f["dir"] for f in man["frame_list"]]


def load_dataset(root, limit=None, cache_dir=None):
    """All frames of a dataset as a list of dicts; cached as one .npz per dataset, by default
    in a `cache/` folder beside the dataset's own."""
    root = pathlib.Path(root)
    if cache_dir is None:
        cache_dir = root.resolve().parent / "cache"
    cache = pathlib.Path(cache_dir) / (root.name + (f"_{limit}" if limit else "") + ".npz")
    keys = ("images", "depth", "anchors", "mask", "fourier", "K", "R", "t")
    if cache.exists():
        z = np.load(cache, allow_pickle=False)
        off = z["offsets"]
        arrs = {k: z[k] for k in keys}  # read each array once; frames are views
        return [{k: arrs[k][off[i]:off[i + 1]] for k in keys} for i in range(len(off) - 1)]
    dirs = frame_dirs(root)
    if limit:
        dirs = dirs[:limit]
    frames = [load_frame(d) for d in dirs]
    for f in frames:
        f.pop("names")
    cache.parent.mkdir(parents=True, exist_ok=True)
    off = np.cumsum([0] + [len(f["images"]) for f in frames])
    np.savez(cache, offsets=off, **{k: np.concatenate([f[k] for f in frames]) for k in keys})
    return frames


def normalize_u8(images_u8):
    """[V,H,W,3] u8 -> [V,3,H,W] f32, (x/255 - mean)/std in f32 (the runtime's formula)."""
    x = images_u8.astype(np.float32) / np.float32(255.0)
    x = (x - MEAN) / STD
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))
