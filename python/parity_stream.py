"""Parity of the streaming network over two consecutive frames: torch vs onnxruntime, and
the committed vectors the Rust tests check tract and nexo's own past inputs against.

  python python/parity_stream.py --data $DATA/val_seq_range_nuscenes_s1001            # check
  python python/parity_stream.py --data $DATA/val_seq_range_nuscenes_s1001 --write    # + vectors

Inputs: the first 2 ring-adjacent cameras of frames 0 and 1 of a held-out 10 Hz sequence
in the network's depth quantity (range for the shipped one: `nexo synth --rig nuscenes
--frames 48 --seed 1001 --size 288x160 --depth-range`), as in parity.py
(camera 1 of frame 1 keeps only its first 100 anchors). Frame 0 runs as a reset frame
(past_valid 0); its `tokens` output is frame 1's past, with past_fourier / past_motion from
the two frames' ego poses (`nexo_model.data.past_inputs`, the formula the runtime
implements). Asserts max |Δdepth| <= 1e-3 m between torch and onnxruntime on both frames,
and that the past changes frame 1's depth. A network with the camera mask (format version
2) also runs frame 1 with camera 1 masked (camera_valid [1, 0], its past unused): checked
against torch the same way and written as depth1_masked. A network with anchor ages (format
version 3) gets ages 0 on frame 0 and, on frame 1, 0.1 s on camera 0's anchors from 150 on
and 0.2 s on camera 1's from 50 on (as if past sweeps had filled them; `anchor_age1`); the
check asserts that the ages move frame 1's depth. The shipped network is version 2, and
tests/stream_parity.rs feeds version 2's inputs: a version-3 network shipped later needs
its ages added there.
"""
import argparse
import json
import pathlib
import sys

import numpy as np
import onnxruntime as ort
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))
from nexo_model import model as M  # noqa: E402
from nexo_model.data import frame_dirs, load_frame, normalize_u8, past_inputs, relative_motion  # noqa: E402

OUT = ROOT / "tests" / "data" / "stream_parity"


def frame_inputs(d, thin=False):
    f = load_frame(d)
    images = f["images"][:2].copy()
    anchors = f["anchors"][:2].copy()
    mask = f["mask"][:2].copy()
    if thin:
        mask[1, 100:] = 0.0
        anchors[1, 100:] = 0.0
    return f, images, f["fourier"][:2].copy(), f["angles"][:2].copy(), anchors, mask


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True, help="a held-out 10 Hz synth folder")
    ap.add_argument("--ckpt", default=str(ROOT / "models" / "nexo-small-stream.pt"))
    ap.add_argument("--models", default=str(ROOT / "models"))
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(2)
    man = json.loads((pathlib.Path(args.data) / "manifest.json").read_text())
    recs = man["frame_list"][:2]
    assert recs[0]["scene"] == recs[1]["scene"], "frames 0 and 1 must share a scene"
    dirs = frame_dirs(args.data)[:2]
    f0, im0, fo0, an0, a0, m0 = frame_inputs(dirs[0])
    f1, im1, fo1, _, a1, m1 = frame_inputs(dirs[1], thin=True)
    w2e0 = np.array(recs[0]["world_to_ego"], dtype=np.float64)
    w2e1 = np.array(recs[1]["world_to_ego"], dtype=np.float64)
    dt = (recs[1]["timestamp_us"] - recs[0]["timestamp_us"]) * 1e-6
    past_fourier, past_motion = past_inputs(an0, relative_motion(w2e1, w2e0), dt)

    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    models = pathlib.Path(args.models)
    net = ort.InferenceSession(str(models / "nexo-small-stream.onnx"), so, providers=["CPUExecutionProvider"])
    masked = any(i.name == "camera_valid" for i in net.get_inputs())
    aged = any(i.name == "anchor_age" for i in net.get_inputs())
    mlp = ort.InferenceSession(str(models / "erpe_mlp.onnx"), so, providers=["CPUExecutionProvider"])
    erpe0 = mlp.run(None, {"fourier": fo0})[0]
    erpe1 = mlp.run(None, {"fourier": fo1})[0]
    v, n, c = 2, M.N_TOK, M.WIDTH
    reset = dict(past_tokens=np.zeros((v, n, c), np.float32), past_fourier=np.zeros((v, n, 24), np.float32),
                 past_motion=np.zeros((1, 4), np.float32), past_valid=np.zeros(v, np.float32))
    seen = dict(camera_valid=np.ones(v, np.float32)) if masked else {}
    age0 = np.zeros(m0.shape, np.float32)
    age1 = np.zeros(m1.shape, np.float32)
    age1[0, 150:], age1[1, 50:] = 0.1, 0.2
    age1 *= m1
    ages0 = dict(anchor_age=age0) if aged else {}
    ages1 = dict(anchor_age=age1) if aged else {}
    x0, x1 = normalize_u8(im0), normalize_u8(im1)
    d0, c0, tok0 = net.run(None, dict(images=x0, erpe=erpe0, anchors=a0, anchor_mask=m0, **reset, **seen, **ages0))
    past = dict(past_tokens=tok0, past_fourier=past_fourier, past_motion=past_motion,
                past_valid=np.ones(v, np.float32))
    d1, c1, tok1 = net.run(None, dict(images=x1, erpe=erpe1, anchors=a1, anchor_mask=m1, **past, **seen, **ages1))
    d1_reset = net.run(None, dict(images=x1, erpe=erpe1, anchors=a1, anchor_mask=m1, **reset, **seen, **ages1))[0]
    if aged:
        d1_fresh = net.run(None, dict(images=x1, erpe=erpe1, anchors=a1, anchor_mask=m1, **past, **seen,
                                      anchor_age=np.zeros_like(age1)))[0]
        by_age = float(np.abs(d1 - d1_fresh).max())
        print(f"the anchors' ages move frame 1's depth by up to {by_age:.3f} m")
        assert by_age > 1e-3, by_age
    if masked:
        # Camera 1 missing, as the runtime feeds it: blank image, no anchors, no past.
        x1m, a1m, m1m = x1.copy(), a1.copy(), m1.copy()
        x1m[1], a1m[1], m1m[1] = 0.0, 0.0, 0.0
        age1m = age1.copy()
        age1m[1] = 0.0
        ages1m = dict(anchor_age=age1m) if aged else {}
        past_m = dict(past, past_valid=np.array([1.0, 0.0], np.float32))
        cv = np.array([1.0, 0.0], np.float32)
        d1m = net.run(None, dict(images=x1m, erpe=erpe1, anchors=a1m, anchor_mask=m1m, **past_m,
                                 camera_valid=cv, **ages1m))[0]

    full = M.Full(streaming=True, camera_mask=masked, anchor_age=aged).eval()
    full.load_state_dict(torch.load(args.ckpt, map_location="cpu")["model"])
    T = torch.from_numpy
    cam = (torch.ones(v),) if masked else ()
    g0, g1 = ((T(age0),), (T(age1),)) if aged else ((), ())
    with torch.no_grad():
        td0, _, ttok0 = full(T(x0), T(fo0), T(a0), T(m0), *(T(reset[k]) for k in reset), *cam, *g0)
        td1, _, _ = full(T(x1), T(fo1), T(a1), T(m1), ttok0, T(past_fourier), T(past_motion), torch.ones(v),
                         *cam, *g1)
        if masked:
            td1m = full(T(x1m), T(fo1), T(a1m), T(m1m), ttok0, T(past_fourier), T(past_motion),
                        T(past_m["past_valid"]), T(cv), *((T(age1m),) if aged else ()))[0]
    e0 = float(np.abs(td0.numpy() - d0).max())
    e1 = float(np.abs(td1.numpy() - d1).max())
    if masked:
        em = float(np.abs(td1m.numpy() - d1m).max())
        moved = float(np.abs(d1m[0] - d1[0]).max())
        print(f"camera 1 masked: torch vs onnxruntime max|Δdepth| {em:.2e} m; camera 0's depth moves by up to "
              f"{moved:.3f} m")
        assert em <= 1e-3, em
        assert moved > 1e-3, moved
    gain = float(np.abs(d1 - d1_reset).max())
    print(f"torch vs onnxruntime: frame 0 (reset) max|Δdepth| {e0:.2e} m, frame 1 (past) {e1:.2e} m; "
          f"the past moves frame 1's depth by up to {gain:.3f} m; motion {past_motion.tolist()}")
    assert e0 <= 1e-3 and e1 <= 1e-3, (e0, e1)
    assert gain > 1e-3, gain
    if args.write:
        OUT.mkdir(parents=True, exist_ok=True)
        arrays = dict(images0_u8=im0, images1_u8=im1, anchors0=a0, anchor_mask0=m0, anchors1=a1,
                      anchor_mask1=m1, erpe0=erpe0, erpe1=erpe1, tokens0=tok0, past_fourier=past_fourier,
                      past_motion=past_motion, depth0=d0, depth1=d1, world_to_ego0=w2e0, world_to_ego1=w2e1,
                      timestamps_us=np.array([recs[0]["timestamp_us"], recs[1]["timestamp_us"]], np.float64))
        if masked:
            arrays["depth1_masked"] = d1m
        if aged:
            arrays["anchor_age1"] = age1
        for k, a in arrays.items():
            np.save(OUT / f"{k}.npy", a)
        total = sum(p.stat().st_size for p in OUT.glob("*.npy"))
        print(f"wrote {OUT} ({total / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
