"""Parity of the shipped model: torch vs onnxruntime, and the committed vectors for Rust.

  python python/parity.py                 # check torch (models/nexo-small.pt) vs onnxruntime
  python python/parity.py --write         # also (re)write tests/data/model_parity/

Inputs: the first 2 ring-adjacent cameras (ring order) of frame 0 of the held-out nuscenes set
(`nexo synth --rig nuscenes --frames 150 --seed 1001 --size 288x160`); camera 1 keeps only
its first 100 anchors (mask partly zero, zeroed anchors, valid first as the runtime writes).
Images are normalized from u8 exactly as the runtime does, in f32: (x/255 - mean)/std.
Asserts max |Δdepth| <= 1e-3 m between torch and onnxruntime (f32 model and erpe_mlp).
"""
import argparse
import pathlib
import sys

import numpy as np
import onnxruntime as ort
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))
from nexo_model import model as M  # noqa: E402
from nexo_model.data import frame_dirs, load_frame, normalize_u8  # noqa: E402

OUT = ROOT / "tests" / "data" / "model_parity"


def parity_inputs(data):
    f = load_frame(frame_dirs(data)[0])
    images = f["images"][:2].copy()
    fourier = f["fourier"][:2].copy()
    anchors = f["anchors"][:2].copy()
    mask = f["mask"][:2].copy()
    keep = 100
    mask[1, keep:] = 0.0
    anchors[1, keep:] = 0.0
    return f["names"][:2], images, fourier, anchors, mask


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True, help="a held-out synth folder, e.g. $DATA/val_nuscenes_s1001")
    ap.add_argument("--ckpt", default=str(ROOT / "models" / "nexo-small.pt"))
    ap.add_argument("--models", default=str(ROOT / "models"), help="folder with the ONNX files")
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(2)
    names, images, fourier, anchors, mask = parity_inputs(args.data)
    x = normalize_u8(images)

    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    net = ort.InferenceSession(str(pathlib.Path(args.models) / "nexo-small.onnx"), so, providers=["CPUExecutionProvider"])
    mlp = ort.InferenceSession(str(pathlib.Path(args.models) / "erpe_mlp.onnx"), so, providers=["CPUExecutionProvider"])
    erpe = mlp.run(None, {"fourier": fourier})[0]
    depth, conf = net.run(None, {"images": x, "erpe": erpe, "anchors": anchors, "anchor_mask": mask})

    full = M.Full().eval()
    sd = torch.load(args.ckpt, map_location="cpu")
    full.load_state_dict(sd["model"])
    with torch.no_grad():
        t_erpe = full.erpe(torch.from_numpy(fourier))
        td, tc = full(torch.from_numpy(x), torch.from_numpy(fourier), torch.from_numpy(anchors),
                      torch.from_numpy(mask))
    d_err = float(np.abs(td.numpy() - depth).max())
    c_err = float(np.abs(tc.numpy() - conf).max() / np.abs(conf).max())
    e_err = float(np.abs(t_erpe.numpy() - erpe).max())
    print(f"cameras {names}; anchors valid {mask.sum(1).astype(int).tolist()}")
    print(f"torch vs onnxruntime: max|Δerpe| {e_err:.2e}, max|Δdepth| {d_err:.2e} m, "
          f"max|Δconf|/max conf {c_err:.2e}; depth range [{depth.min():.2f}, {depth.max():.2f}] m")
    assert d_err <= 1e-3, d_err
    # No-anchor robustness: all masked -> finite.
    d0, c0 = net.run(None, {"images": x, "erpe": erpe, "anchors": anchors, "anchor_mask": np.zeros_like(mask)})
    assert np.isfinite(d0).all() and np.isfinite(c0).all()
    print(f"all anchors masked: finite, depth range [{d0.min():.2f}, {d0.max():.2f}] m")
    if args.write:
        OUT.mkdir(parents=True, exist_ok=True)
        np.save(OUT / "images_u8.npy", images)
        np.save(OUT / "erpe_fourier.npy", fourier)
        np.save(OUT / "anchors.npy", anchors)
        np.save(OUT / "anchor_mask.npy", mask)
        np.save(OUT / "erpe.npy", erpe)
        np.save(OUT / "depth.npy", depth)
        np.save(OUT / "confidence.npy", conf)
        total = sum(p.stat().st_size for p in OUT.glob("*.npy"))
        print(f"wrote {OUT} ({total / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
