"""Reading `nexo synth` datasets (format: src/synth/dataset.rs) into RAM, in ring order.

Per frame we keep: images u8 [V,H,W,3], depth f16 [V,H,W] (0 = sky; z, or range along the ray
where `range` is set: `nexo synth --depth-range`), anchors f32 [V,A,3] (the same quantity),
anchor_mask f32 [V,A], fourier f32 [V,N,24] (from erpe_angles.npy), K [V,3,3],
R [V,3,3] (camera->ego), t [V,3] (camera->ego, m), pinhole [V] (no distortion: the
geometric losses, which project through K, use only these). Per frame also scene (int),
ts (s) and world_to_ego [4,4] (from the manifest) for streaming pairs. Cameras are re-ordered
into ring order: ascending yaw = atan2(axis_y, axis_x) of the optical axis in the ego frame.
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
        model = c.get("distortion_model", "none")
        cams.append(dict(name=c["name"], width=int(c["width"]), height=int(c["height"]), K=K, R=R,
                         t=np.array(c["translation"], dtype=np.float64),
                         pinhole=model in ("none", "") or not any(c.get("distortion", []))))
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
        angles=angles.astype(np.float32),
        K=np.stack([c["K"] for c in cams]).astype(np.float32),
        R=np.stack([c["R"] for c in cams]).astype(np.float32),
        t=np.stack([c["t"] for c in cams]).astype(np.float32),
        pinhole=np.array([c["pinhole"] for c in cams], dtype=np.bool_),
    )


def frame_dirs(root):
    root = pathlib.Path(root)
    man = json.loads((root / "manifest.json").read_text())
    return [root / f["dir"] for f in man["frame_list"]]


def depth_quantity(root):
    """`range` when the dataset's depth and anchors are range along the ray for every camera
    (`nexo synth --depth-range`), else `camera` (each camera's own: z, range for a fisheye)."""
    man = json.loads((pathlib.Path(root) / "manifest.json").read_text())
    return man.get("depth_quantity", "camera")


def frame_meta(root):
    """Per frame: scene, timestamp (s), world_to_ego [4,4] (identity where the manifest
    predates ego poses: such frames are never paired)."""
    man = json.loads((pathlib.Path(root) / "manifest.json").read_text())
    scene, ts, pose = [], [], []
    for f in man["frame_list"]:
        scene.append(int(f["scene"]) if "world_to_ego" in f else -1 - len(scene))
        ts.append(float(f["timestamp_us"]) * 1e-6)
        pose.append(np.array(f.get("world_to_ego", np.eye(4)), dtype=np.float64))
    return np.array(scene, np.int64), np.array(ts, np.float64), np.stack(pose)


def load_dataset(root, limit=None, cache_dir=None):
    """All frames of a dataset as a list of dicts; cached as one .npz per dataset, by default
    in a `cache/` folder beside the dataset's own."""
    root = pathlib.Path(root)
    if cache_dir is None:
        cache_dir = root.resolve().parent / "cache"
    cache = pathlib.Path(cache_dir) / (root.name + (f"_{limit}" if limit else "") + ".npz")
    keys = ("images", "depth", "anchors", "mask", "fourier", "angles", "K", "R", "t", "pinhole")
    scene, ts, pose = frame_meta(root)
    is_range = depth_quantity(root) == "range"

    def with_meta(frames):
        for i, f in enumerate(frames):
            f["scene"], f["ts"], f["world_to_ego"] = int(scene[i]), float(ts[i]), pose[i]
            f["range"] = is_range
        return frames

    if cache.exists():
        z = np.load(cache, allow_pickle=False)
        off = z["offsets"]
        arrs = {k: z[k] for k in keys}  # read each array once; frames are views
        return with_meta([{k: arrs[k][off[i]:off[i + 1]] for k in keys} for i in range(len(off) - 1)])
    dirs = frame_dirs(root)
    if limit:
        dirs = dirs[:limit]
    frames = [load_frame(d) for d in dirs]
    for f in frames:
        f.pop("names")
    cache.parent.mkdir(parents=True, exist_ok=True)
    off = np.cumsum([0] + [len(f["images"]) for f in frames])
    np.savez(cache, offsets=off, **{k: np.concatenate([f[k] for f in frames]) for k in keys})
    return with_meta(frames)


def prompt_names(root):
    """The prompts whose anchors `nexo prompts` wrote into the dataset (found in its first
    frame folder: `anchors.<prompt>.npy`)."""
    first = frame_dirs(root)[0]
    return sorted(p.name[len("anchors."):-len(".npy")] for p in first.glob("anchors.*.npy"))


def load_prompt_anchors(root, names, limit=None, cache_dir=None):
    """Per frame, {prompt: (anchors [V,A,3], mask [V,A], age [V,A])} in ring order, for the
    prompts `names` (files written by `nexo prompts`; the ages, in seconds, are those of
    past sweeps' anchors, `anchor_age.<name>.npy`, zeros for a prompt without past sweeps);
    cached beside the dataset cache."""
    root = pathlib.Path(root)
    if not names:
        return None
    if cache_dir is None:
        cache_dir = root.resolve().parent / "cache"
    tag = "-".join(names)
    cache = pathlib.Path(cache_dir) / (root.name + (f"_{limit}" if limit else "") + f"_prompts2_{tag}.npz")
    dirs = frame_dirs(root)
    if limit:
        dirs = dirs[:limit]
    if cache.exists():
        z = np.load(cache, allow_pickle=False)
        off = z["offsets"]
        arrs = {k: z[k] for k in z.files if k != "offsets"}
        return [{n: tuple(arrs[f"{k}_{n}"][off[i]:off[i + 1]] for k in "amg") for n in names}
                for i in range(len(off) - 1)]
    out = []
    for d in dirs:
        order = ring_order(load_rig(d / "rig.toml"))
        fr = {}
        for n in names:
            a, m = d / f"anchors.{n}.npy", d / f"anchor_mask.{n}.npy"
            if not (a.exists() and m.exists()):
                raise SystemExit(f"{d}: no anchors of prompt {n} (run `nexo prompts --data {root} --prompt {n}`)")
            g = d / f"anchor_age.{n}.npy"
            if "+past" in n and not g.exists():
                raise SystemExit(f"{d}: no anchor ages of prompt {n} (written by `nexo prompts --past-sweeps K` "
                                 "since the anchors carry ages: run it again)")
            mm = np.load(m)[order].astype(np.float32)
            age = np.load(g)[order].astype(np.float32) if g.exists() else np.zeros_like(mm)
            fr[n] = (np.load(a)[order].astype(np.float32), mm, age)
        out.append(fr)
    cache.parent.mkdir(parents=True, exist_ok=True)
    off = np.cumsum([0] + [len(fr[names[0]][1]) for fr in out])
    arrays = {}
    for n in names:
        arrays[f"a_{n}"] = np.concatenate([fr[n][0] for fr in out])
        arrays[f"m_{n}"] = np.concatenate([fr[n][1] for fr in out])
        arrays[f"g_{n}"] = np.concatenate([fr[n][2] for fr in out])
    np.savez(cache, offsets=off, **arrays)
    return out


def relative_motion(w2e_cur, w2e_past):
    """The transform past ego -> current ego (4x4): p_cur = T · p_past."""
    return w2e_cur @ np.linalg.inv(w2e_past)


def rays_from_angles(angles):
    """[..., 2] (θ, φ) -> unit ego-frame rays [..., 3] (the inverse of the ERPE angles)."""
    th, ph = angles[..., 0].astype(np.float64), angles[..., 1].astype(np.float64)
    return np.stack([np.cos(ph) * np.cos(th), np.cos(ph) * np.sin(th), np.sin(ph)], axis=-1)


def angles_from_rays(r):
    return np.stack([np.arctan2(r[..., 1], r[..., 0]),
                     np.arctan2(r[..., 2], np.sqrt(r[..., 0] ** 2 + r[..., 1] ** 2))], axis=-1)


def past_inputs(angles_past, T_cur_past, dt):
    """The streaming inputs that encode the past's position in the current ego frame:
    past_fourier [V,N,24] (Fourier of the past patch rays rotated by T's rotation) and
    past_motion [1,4] (T's translation, i.e. the past ego origin in the current frame, m;
    and dt, s). The same computation as the Rust runtime's."""
    R = T_cur_past[:3, :3]
    rays = rays_from_angles(angles_past) @ R.T
    fourier = fourier_from_angles(angles_from_rays(rays))
    motion = np.array([[T_cur_past[0, 3], T_cur_past[1, 3], T_cur_past[2, 3], dt]], dtype=np.float32)
    return fourier, motion


def normalize_u8(images_u8):
    """[V,H,W,3] u8 -> [V,3,H,W] f32, (x/255 - mean)/std in f32 (the runtime's formula)."""
    x = images_u8.astype(np.float32) / np.float32(255.0)
    x = (x - MEAN) / STD
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))
