"""Export SurroundNEXO-small to the ONNX contract the Rust runtime loads.

  python python/export.py [--ckpt models/ckpt/final.pt] [--out models]
  NEXO_MODEL_SIZE=tiny python python/export.py --out models/tiny   (the tiny contract model)

Without --ckpt the model is random-initialized with torch.manual_seed(0) (the untrained
contract model). Writes models/nexo-small.onnx and models/erpe_mlp.onnx (opset 17, V symbolic,
metadata_props nexo.*), then checks both load and run in onnxruntime for V = 1, 2, 6.
"""
import argparse
import pathlib
import sys

import numpy as np
import onnx
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))
from nexo_model import model as M  # noqa: E402
from nexo_model.erpe import FOURIER_DIM  # noqa: E402

OPSET = 17

COMMON_META = {
    "nexo.input_size": f"{M.IMG_W}x{M.IMG_H}",
    "nexo.patch": str(M.PATCH),
    "nexo.fourier_dim": str(FOURIER_DIM),
    "nexo.channels": str(M.WIDTH),
    "nexo.anchors": str(M.ANCHORS),
    "nexo.norm_mean": ",".join(str(x) for x in M.MEAN),
    "nexo.norm_std": ",".join(str(x) for x in M.STD),
    "nexo.depth_range": "0.1,150",
    "nexo.camera_order": "ring",
    "nexo.precision": "f32",
}


def set_meta(model, meta):
    del model.metadata_props[:]
    for k, v in meta.items():
        p = model.metadata_props.add()
        p.key, p.value = k, v


def dummy_inputs(v, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = torch.randn(v, 3, M.IMG_H, M.IMG_W, generator=g)
    fourier = torch.rand(v, M.N_TOK, FOURIER_DIM, generator=g) * 2 - 1
    anchors = torch.rand(v, M.ANCHORS, 3, generator=g)
    anchors[..., 2] = anchors[..., 2] * 60 + 1
    mask = torch.ones(v, M.ANCHORS)
    mask[-1, 100:] = 0
    return images, fourier, anchors, mask


STREAM_ONLY = ("net.past_enc.", "net.cross_frame.")


def checkpoint_depth_quantity(ckpt):
    """What the checkpoint's network predicts: `range` when it was trained on
    `nexo synth --depth-range` data, else `z` (every checkpoint before that option)."""
    if not ckpt:
        return "z"
    return torch.load(ckpt, map_location="cpu").get("depth_quantity", "z")


def load_full(ckpt, streaming=False, camera_mask=False, anchor_age=False):
    torch.manual_seed(0)
    full = M.Full(streaming, camera_mask, anchor_age)
    if ckpt:
        sd = torch.load(ckpt, map_location="cpu")
        sd = sd["model"] if "model" in sd else sd
        if (streaming and not any(k.startswith("net.cross_frame.") for k in sd)) or (
                anchor_age and not any(k.endswith(".age_w") for k in sd)):
            full.warm_start(sd)  # the past, or the anchors' ages, start unused
        elif not streaming and any(k.startswith(STREAM_ONLY) for k in sd):
            # A streaming checkpoint as the single-frame network: its shared weights are
            # exactly what the streaming network runs with the past absent (past_valid 0).
            full.load_state_dict({k: v for k, v in sd.items() if not k.startswith(STREAM_ONLY)})
        else:
            full.load_state_dict(sd)
    elif streaming:
        # The untrained contract model: a past that changes the depth, so that the tests
        # of the runtime's streaming can tell a used past from a reset (the head's last
        # layer starts at zero, so untrained depth is the anchor prior alone).
        for m in [*full.net.cross_frame.values()]:
            torch.nn.init.trunc_normal_(m.o.weight, std=0.5)
        torch.nn.init.trunc_normal_(full.net.past_enc.motion[2].weight, std=0.5)
        torch.nn.init.trunc_normal_(full.net.head.out.weight, std=0.05)
        for m in full.net.sma.values():
            if m.age_w is not None:
                # Drawn large so that the tests of the runtime see the ages in the depth;
                # every other weight is the tiny streaming model's.
                torch.nn.init.trunc_normal_(m.age_w, mean=0.0, std=5.0, a=-10.0, b=10.0)
                torch.nn.init.constant_(m.age_bias, 1.0)
    return full.eval()


STREAM_INPUTS = ["past_tokens", "past_fourier", "past_motion", "past_valid"]


def dummy_camera_valid(v):
    """Every camera but the last of three or more (a missing one in the checks)."""
    valid = torch.ones(v)
    if v >= 3:
        valid[-1] = 0.0
    return valid


def dummy_anchor_age(v, seed=0):
    """Ages of the dummy anchors: the last half of each camera's from a past sweep."""
    age = torch.zeros(v, M.ANCHORS)
    age[:, M.ANCHORS // 2:] = 0.1 * (1 + seed % 2)
    return age


def dummy_past(v, seed=0):
    g = torch.Generator().manual_seed(100 + seed)
    tokens = torch.randn(v, M.N_TOK, M.WIDTH, generator=g)
    fourier = torch.rand(v, M.N_TOK, FOURIER_DIM, generator=g) * 2 - 1
    motion = torch.tensor([[1.2, -0.1, 0.0, 0.1]])
    valid = torch.ones(v)
    valid[0] = 0.0
    return tokens, fourier, motion, valid


def fix_output_shapes(model, shapes):
    """The exporter leaves the head's spatial output dims symbolic; pin them."""
    for out in model.graph.output:
        dims = out.type.tensor_type.shape.dim
        for d, want in zip(dims, shapes[out.name]):
            if isinstance(want, str):
                d.Clear()
                d.dim_param = want
            else:
                d.Clear()
                d.dim_value = want


def check_shared_mlp(full, mlp_path):
    """The checkpoint's MLP_ray computes what `mlp_path` computes (within 1e-6)."""
    import onnxruntime as ort
    if not mlp_path.exists():
        raise SystemExit(f"{mlp_path} is missing: a streaming export reuses the single-frame network's MLP_ray")
    fourier = dummy_inputs(3, seed=7)[1]
    theirs = ort.InferenceSession(str(mlp_path), providers=["CPUExecutionProvider"]).run(
        None, {"fourier": fourier.numpy()})[0]
    worst = float(np.abs(full.erpe(fourier).numpy() - theirs).max())
    if worst > 1e-6:
        raise SystemExit(f"the checkpoint's MLP_ray differs from {mlp_path} by {worst:.2e}")


def export(full, out_dir, extra_meta=None):
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    images, fourier, anchors, mask = dummy_inputs(2)
    streaming, masked, aged = full.net.streaming, full.net.camera_mask, full.net.anchor_age
    with torch.no_grad():
        erpe = full.erpe(fourier)
    net_path = out_dir / (f"nexo-{M.SIZE}-stream.onnx" if streaming else f"nexo-{M.SIZE}.onnx")
    mlp_path = out_dir / "erpe_mlp.onnx"
    inputs = (["images", "erpe", "anchors", "anchor_mask"] + (STREAM_INPUTS if streaming else [])
              + (["camera_valid"] if masked else []) + (["anchor_age"] if aged else []))
    outputs = ["depth", "confidence"] + (["tokens"] if streaming else [])
    args = ((images, erpe, anchors, mask) + (dummy_past(2) if streaming else ())
            + ((dummy_camera_valid(2),) if masked else ()) + ((dummy_anchor_age(2),) if aged else ()))
    axes = {n: {0: "V"} for n in inputs + outputs if n != "past_motion"}
    with torch.no_grad():
        torch.onnx.export(full.net, args, str(net_path), dynamo=False,
                          opset_version=OPSET, input_names=inputs, output_names=outputs,
                          dynamic_axes=axes, do_constant_folding=True)
        if streaming:
            # MLP_ray is the single-frame network's (frozen in streaming training): the
            # shared erpe_mlp.onnx must already be there and hold the same weights.
            check_shared_mlp(full, mlp_path)
        else:
            torch.onnx.export(full.erpe, (fourier,), str(mlp_path), dynamo=False, opset_version=OPSET,
                              input_names=["fourier"], output_names=["erpe"],
                              dynamic_axes={"fourier": {0: "V"}, "erpe": {0: "V"}}, do_constant_folding=True)
    meta = dict(COMMON_META, **(extra_meta or {}))
    out_shapes = {"depth": ("V", 1, M.IMG_H, M.IMG_W), "confidence": ("V", 1, M.IMG_H, M.IMG_W),
                  "erpe": ("V", M.N_TOK, M.WIDTH), "tokens": ("V", M.N_TOK, M.WIDTH)}
    version = 3 if aged else 2 if masked else 1
    net_fmt = f"nexo-small-stream/{version}" if streaming else f"nexo-small/{version}"
    files = ((net_path, net_fmt),) if streaming else ((net_path, net_fmt), (mlp_path, "nexo-erpe-mlp/1"))
    for path, fmt in files:
        m = onnx.load(str(path))
        fix_output_shapes(m, out_shapes)
        onnx.shape_inference.infer_shapes(m, check_type=True, strict_mode=True)
        set_meta(m, {"nexo.format": fmt, **meta})
        m.producer_name = "nexo python/export.py"
        onnx.checker.check_model(m)
        onnx.save(m, str(path))
    return net_path, mlp_path


def check_ort(full, net_path, mlp_path):
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    net = ort.InferenceSession(str(net_path), so, providers=["CPUExecutionProvider"])
    mlp = ort.InferenceSession(str(mlp_path), so, providers=["CPUExecutionProvider"])
    worst = 0.0
    streaming, masked, aged = full.net.streaming, full.net.camera_mask, full.net.anchor_age
    for v in (1, 2, 6):
        images, fourier, anchors, mask = dummy_inputs(v, seed=v)
        erpe = mlp.run(None, {"fourier": fourier.numpy()})[0]
        feed = {"images": images.numpy(), "erpe": erpe, "anchors": anchors.numpy(), "anchor_mask": mask.numpy()}
        past = dummy_past(v, seed=v) if streaming else ()
        feed.update({n: t.numpy() for n, t in zip(STREAM_INPUTS, past)})
        cam = (dummy_camera_valid(v),) if masked else ()
        if masked:
            feed["camera_valid"] = cam[0].numpy()
        age = (dummy_anchor_age(v, seed=v),) if aged else ()
        if aged:
            feed["anchor_age"] = age[0].numpy()
        d, c = net.run(None, feed)[:2]
        with torch.no_grad():
            td, tc = full(images, fourier, anchors, mask, *past, *cam, *age)[:2]
        err = float(np.abs(d - td.numpy()).max())
        worst = max(worst, err)
        print(f"V={v}: depth {d.shape} conf {c.shape} max|Δdepth| torch vs ort = {err:.2e} m, "
              f"depth range [{d.min():.3f}, {d.max():.3f}]")
        assert d.shape == (v, 1, M.IMG_H, M.IMG_W) and c.shape == d.shape
        assert np.isfinite(d).all() and np.isfinite(c).all()
    ops = sorted({n.op_type for n in onnx.load(str(net_path)).graph.node})
    print(f"ops in {net_path.name}:", ", ".join(ops))
    return worst


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ckpt", default=None)
    ap.add_argument("--out", default=str(ROOT / "models"))
    ap.add_argument("--streaming", action="store_true",
                    help="the streaming network (nexo-<size>-stream.onnx: past inputs, tokens output)")
    ap.add_argument("--camera-mask", action="store_true",
                    help="a camera_valid [V] input that masks missing cameras' tokens out of "
                         "cross-view and global attention (format nexo-small[-stream]/2)")
    ap.add_argument("--anchor-age", action="store_true",
                    help="an anchor_age [V, A] input, last: the seconds since each anchor's sweep "
                         "(format nexo-small-stream/3; needs --streaming and --camera-mask)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    full = load_full(args.ckpt, args.streaming, args.camera_mask, args.anchor_age)
    quantity = checkpoint_depth_quantity(args.ckpt)
    net_path, mlp_path = export(full, args.out, {"nexo.depth_quantity": quantity})
    print(f"depth quantity: {quantity}")
    worst = check_ort(full, net_path, mlp_path)
    assert worst <= 1e-3, worst
    print("wrote", net_path, f"({net_path.stat().st_size / 1e6:.2f} MB)", mlp_path)


if __name__ == "__main__":
    main()
