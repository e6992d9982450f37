"""Static int8 quantization "for tract" (the field notes on tract: static scales, standard int8 ops only).

  python python/quantize.py --calib $DATA/calib_s901 --frames 32

Every MatMul whose B input is a constant weight [K, N] becomes
    xq  = QuantizeLinear(x, sx, int8 0)              (static per-tensor activation scale)
    y32 = MatMulInteger(xq, Wq, int8 0, int8 0)      (Wq int8, symmetric per output column)
    y   = Mul(Cast(y32, FLOAT), sx·sw)               (sx·sw a constant [N])
and the original bias Add follows unchanged. No QDQ pairs around float ops, no contrib ops.
The convolutions named by `--convs` (by default the encoder's dense ones: the two stems and
the patch embedding) become the same pattern around ONNX's ConvInteger:
    xq  = QuantizeLinear(x, sx, int8 0)
    y32 = ConvInteger(xq, Wq, int8 0, int8 0)    (Wq int8, symmetric per output channel;
                                                 the Conv's kernel, strides and pads)
    y   = Add(Mul(Cast(y32, FLOAT), sx·sw), b)  (sx·sw and b constants [1, O, 1, 1])
Activation-by-activation MatMuls (attention, bilinear tent sampling, the anchor prior),
the head's convolutions (1×1, depthwise and transposed, on wide maps whose f32 inputs and
outputs cost more than their products) and everything else stay f32. The small anchor-encoding Linears of SMA
(φ_pos, φ_dep: log-depth features, where int8 steps would cost ~4 % depth resolution)
stay f32 too.

Weights are symmetric per output column at `--weight-bits` (7 by default: |w| ≤ 63). Seven
bits let AVX2 hosts without VNNI take the activations as u8 (q + 128) against the weights in
`vpmaddubsw`, whose i16 pair sums hold 255·63·2 but not 255·127·2; VNNI and aarch64 `sdot`
run either. `--weight-bits 8` (|w| ≤ 127) is the previous form, slower on AVX2.

sx = max |x| over the calibration frames (or a percentile with --percentile), measured with
onnxruntime on the f32 model with those tensors exposed as extra outputs.
Writes models/nexo-small-int8.onnx with the same inputs/outputs/metadata (nexo.precision=int8).
"""
import argparse
import pathlib
import sys

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))
from nexo_model.data import frame_dirs, load_frame, normalize_u8  # noqa: E402

EXCLUDE = ("/pos/", "/dep/")
CONVS = ("/stem1/Conv", "/stem2/Conv", "/patch/Conv")


def weight_matmuls(model):
    inits = {i.name: i for i in model.graph.initializer}
    consts = {n.output[0]: n.attribute[0].t for n in model.graph.node if n.op_type == "Constant"}
    out = []
    for n in model.graph.node:
        if n.op_type != "MatMul":
            continue
        b = n.input[1]
        w = inits.get(b)
        w = numpy_helper.to_array(w) if w is not None else (numpy_helper.to_array(consts[b]) if b in consts else None)
        if w is None or w.ndim != 2 or any(e in n.name for e in EXCLUDE):
            continue
        out.append((n, w))
    return out


def weight_convs(model, names):
    """The dense (group 1) 2-D Conv nodes named in `names` with constant weights and bias."""
    inits = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    out = []
    for n in model.graph.node:
        if n.op_type != "Conv" or n.name not in names:
            continue
        attrs = {a.name: helper.get_attribute_value(a) for a in n.attribute}
        w = inits.get(n.input[1])
        b = inits.get(n.input[2]) if len(n.input) > 2 else None
        if w is None or w.ndim != 4 or attrs.get("group", 1) != 1 or attrs.get("auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET"):
            raise SystemExit(f"{n.name}: not a dense Conv with constant weights")
        out.append((n, w, b, attrs))
    missing = set(names) - {n.name for n, *_ in out}
    if missing:
        raise SystemExit(f"--convs: no such Conv: {sorted(missing)}")
    return out


def calibrate(f32_path, mlp_path, names, frames, percentile=None):
    m = onnx.load(str(f32_path))
    existing = {o.name for o in m.graph.output}
    for nm in names:
        if nm not in existing:
            m.graph.output.append(helper.make_tensor_value_info(nm, TensorProto.FLOAT, None))
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    sess = ort.InferenceSession(m.SerializeToString(), so, providers=["CPUExecutionProvider"])
    mlp = ort.InferenceSession(str(mlp_path), so, providers=["CPUExecutionProvider"])
    outs = [o.name for o in sess.get_outputs()]
    stats = {nm: [] for nm in names}
    for f in frames:
        erpe = mlp.run(None, {"fourier": f["fourier"]})[0]
        res = sess.run(None, {"images": normalize_u8(f["images"]), "erpe": erpe, "anchors": f["anchors"],
                              "anchor_mask": f["mask"]})
        for nm, r in zip(outs, res):
            if nm in stats:
                a = np.abs(r).reshape(-1)
                stats[nm].append(float(a.max()) if percentile is None else float(np.percentile(a, percentile)))
    return {nm: max(v) for nm, v in stats.items()}


def quantize(f32_path, mlp_path, out_path, frames, percentile=None, weight_bits=7, convs=CONVS):
    model = onnx.load(str(f32_path))
    mms = weight_matmuls(model)
    cvs = weight_convs(model, convs)
    amax = calibrate(f32_path, mlp_path, sorted({n.input[0] for n, _ in mms} | {n.input[0] for n, *_ in cvs}),
                     frames, percentile)
    new_nodes, new_inits = [], []
    zero = numpy_helper.from_array(np.array(0, dtype=np.int8), "q_zero_i8")
    new_inits.append(zero)
    replaced = {}
    for k, (n, w) in enumerate(mms):
        sx = max(amax[n.input[0]], 1e-8) / 127.0
        top = float(2 ** (weight_bits - 1) - 1)
        sw = np.maximum(np.abs(w).max(axis=0), 1e-12) / top  # per output column
        wq = np.clip(np.round(w / sw[None, :]), -top, top).astype(np.int8)
        p = f"q{k}"
        new_inits += [numpy_helper.from_array(np.array(sx, dtype=np.float32), p + "_sx"),
                      numpy_helper.from_array(wq, p + "_wq"),
                      numpy_helper.from_array((sx * sw).astype(np.float32), p + "_scale")]
        replaced[n.name] = [
            helper.make_node("QuantizeLinear", [n.input[0], p + "_sx", "q_zero_i8"], [p + "_xq"], name=p + "_quant"),
            helper.make_node("MatMulInteger", [p + "_xq", p + "_wq", "q_zero_i8", "q_zero_i8"], [p + "_y32"],
                             name=p + "_mmi"),
            helper.make_node("Cast", [p + "_y32"], [p + "_yf"], to=TensorProto.FLOAT, name=p + "_cast"),
            helper.make_node("Mul", [p + "_yf", p + "_scale"], [n.output[0]], name=p + "_rescale"),
        ]
    for k, (n, w, b, attrs) in enumerate(cvs):
        sx = max(amax[n.input[0]], 1e-8) / 127.0
        top = float(2 ** (weight_bits - 1) - 1)
        o = w.shape[0]
        sw = np.maximum(np.abs(w).reshape(o, -1).max(axis=1), 1e-12) / top  # per output channel
        wq = np.clip(np.round(w / sw[:, None, None, None]), -top, top).astype(np.int8)
        p = f"qc{k}"
        new_inits += [numpy_helper.from_array(np.array(sx, dtype=np.float32), p + "_sx"),
                      numpy_helper.from_array(wq, p + "_wq"),
                      numpy_helper.from_array((sx * sw).astype(np.float32).reshape(1, o, 1, 1), p + "_scale")]
        conv_attrs = {a: v for a, v in attrs.items() if a in ("kernel_shape", "pads", "strides", "dilations")}
        nodes = [
            helper.make_node("QuantizeLinear", [n.input[0], p + "_sx", "q_zero_i8"], [p + "_xq"], name=p + "_quant"),
            helper.make_node("ConvInteger", [p + "_xq", p + "_wq", "q_zero_i8", "q_zero_i8"], [p + "_y32"],
                             name=p + "_convi", **conv_attrs),
            helper.make_node("Cast", [p + "_y32"], [p + "_yf"], to=TensorProto.FLOAT, name=p + "_cast"),
        ]
        if b is None:
            nodes.append(helper.make_node("Mul", [p + "_yf", p + "_scale"], [n.output[0]], name=p + "_rescale"))
        else:
            new_inits.append(numpy_helper.from_array(b.astype(np.float32).reshape(1, o, 1, 1), p + "_bias"))
            nodes += [helper.make_node("Mul", [p + "_yf", p + "_scale"], [p + "_ys"], name=p + "_rescale"),
                      helper.make_node("Add", [p + "_ys", p + "_bias"], [n.output[0]], name=p + "_bias_add")]
        replaced[n.name] = nodes
    for n in model.graph.node:
        new_nodes += replaced.get(n.name, [n])
    used = {i for n in new_nodes for i in n.input}
    keep_inits = [i for i in model.graph.initializer if i.name in used]
    del model.graph.node[:]
    model.graph.node.extend(new_nodes)
    del model.graph.initializer[:]
    model.graph.initializer.extend(keep_inits + new_inits)
    # Drop Constant nodes whose outputs are no longer used (the old f32 weights).
    used = {i for n in model.graph.node for i in n.input} | {o.name for o in model.graph.output}
    nodes = [n for n in model.graph.node if not (n.op_type == "Constant" and n.output[0] not in used)]
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    for p in model.metadata_props:
        if p.key == "nexo.precision":
            p.value = "int8"
    model.producer_name = "nexo python/quantize.py"
    onnx.checker.check_model(model)
    onnx.save(model, str(out_path))
    return len(mms), len(cvs), amax


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--calib", required=True, help="calibration frames of another seed, e.g. $DATA/calib_s901")
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--percentile", type=float, default=None, help="e.g. 99.99 instead of max-abs")
    ap.add_argument("--weight-bits", type=int, choices=(7, 8), default=7,
                    help="7: |w| <= 63 (AVX2 multiplies u8 activations against them exactly); 8: |w| <= 127")
    ap.add_argument("--convs", nargs="*", default=list(CONVS),
                    help="Conv nodes to quantize (ConvInteger); none: --convs with no names")
    ap.add_argument("--model", default=str(ROOT / "models" / "nexo-small.onnx"))
    ap.add_argument("--out", default=str(ROOT / "models" / "nexo-small-int8.onnx"))
    args = ap.parse_args()
    frames = [load_frame(d) for d in frame_dirs(args.calib)[: args.frames]]
    mlp = pathlib.Path(args.model).with_name("erpe_mlp.onnx")
    n, nc, amax = quantize(args.model, mlp, args.out, frames, args.percentile, args.weight_bits, tuple(args.convs))
    print(f"rewrote {n} weight MatMuls and {nc} Convs ({args.weight_bits}-bit weights); calibrated on {len(frames)} frames of {args.calib}; wrote {args.out} "
          f"({pathlib.Path(args.out).stat().st_size / 1e6:.2f} MB)")
    # Quick check against f32 on the calibration frames' first 4.
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    s32 = ort.InferenceSession(args.model, so, providers=["CPUExecutionProvider"])
    s8 = ort.InferenceSession(args.out, so, providers=["CPUExecutionProvider"])
    sm = ort.InferenceSession(str(mlp), so, providers=["CPUExecutionProvider"])
    for f in frames[:4]:
        feed = {"images": normalize_u8(f["images"]), "erpe": sm.run(None, {"fourier": f["fourier"]})[0],
                "anchors": f["anchors"], "anchor_mask": f["mask"]}
        d32 = s32.run(None, feed)[0]
        d8 = s8.run(None, feed)[0]
        rel = np.abs(d8 - d32) / d32
        print(f"  V={len(d32)}: int8 vs f32 depth: mean rel diff {rel.mean():.4f}, max |Δ| {np.abs(d8 - d32).max():.3f} m")
    print("ops:", sorted({nd.op_type for nd in onnx.load(args.out).graph.node}))


if __name__ == "__main__":
    main()
