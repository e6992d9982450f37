"""Count FLOPs and parameters of models/nexo-small.onnx (+ erpe_mlp.onnx) for V cameras.

  python python/count_flops.py [--v 6]

Method: fix V, run ONNX shape inference, then for every MatMul / Gemm count 2·M·K·N
(batched over leading dims; includes attention QKᵀ and PV), for Conv count
2·Cout·Hout·Wout·(Cin/groups)·kh·kw, for ConvTranspose 2·Cin·Hin·Win·Cout·kh·kw.
Element-wise ops, Softmax, LayerNorm and bias adds are NOT counted (they are listed
separately as "other elements" for reference). 1 multiply-add = 2 FLOPs.
Parameters = elements of all float initializers (+ Constant nodes holding > 16 floats).
"""
import argparse
import pathlib

import numpy as np
import onnx
from onnx import numpy_helper, shape_inference

ROOT = pathlib.Path(__file__).resolve().parents[1]


def count(path, v):
    m = onnx.load(str(path))
    for i in list(m.graph.input) + list(m.graph.output):
        d = i.type.tensor_type.shape.dim[0]
        if d.dim_param:
            d.Clear()
            d.dim_value = v
    m = shape_inference.infer_shapes(m, strict_mode=True)
    shapes = {}
    for vi in list(m.graph.value_info) + list(m.graph.input) + list(m.graph.output):
        shapes[vi.name] = [d.dim_value for d in vi.type.tensor_type.shape.dim]
    params = 0
    for init in m.graph.initializer:
        a = numpy_helper.to_array(init)
        shapes[init.name] = list(a.shape)
        if a.dtype.kind == "f":
            params += a.size
    for n in m.graph.node:
        if n.op_type == "Constant":
            a = numpy_helper.to_array(n.attribute[0].t)
            shapes[n.output[0]] = list(a.shape)
            if a.dtype.kind == "f" and a.size > 16:
                params += a.size
    flops = {}
    other = 0
    for n in m.graph.node:
        op = n.op_type
        if op in ("MatMul", "Gemm"):
            a, b = shapes[n.input[0]], shapes[n.input[1]]
            out = shapes[n.output[0]]
            k = a[-1] if not (op == "Gemm" and any(at.name == "transA" and at.i for at in n.attribute)) else a[-2]
            f = 2 * int(np.prod(out)) * k
            key = "matmul (weights)" if n.input[1] in {i.name for i in m.graph.initializer} or len(b) == 2 else "matmul (attention/activations)"
        elif op == "Conv":
            w = shapes[n.input[1]]
            out = shapes[n.output[0]]
            f = 2 * int(np.prod(out)) * int(np.prod(w[1:]))
            key = "conv"
        elif op == "ConvTranspose":
            w = shapes[n.input[1]]  # [Cin, Cout/g, kh, kw]
            x = shapes[n.input[0]]
            f = 2 * int(np.prod(x)) * int(np.prod(w[1:]))
            key = "conv-transpose"
        else:
            if n.output and n.output[0] in shapes:
                other += int(np.prod(shapes[n.output[0]]))
            continue
        flops[key] = flops.get(key, 0) + f
    return flops, params, other


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--v", type=int, default=6)
    args = ap.parse_args()
    total_f, total_p = 0, 0
    for name in ("nexo-small.onnx", "erpe_mlp.onnx"):
        flops, params, other = count(ROOT / "models" / name, args.v)
        tf = sum(flops.values())
        total_f += tf
        total_p += params
        print(f"{name}: V={args.v}: {tf / 1e9:.3f} GFLOP, {params:,} parameters")
        for k, f in sorted(flops.items()):
            print(f"    {k:32s} {f / 1e9:.3f} GFLOP")
        print(f"    (other elements produced by element-wise/norm/softmax ops: {other / 1e6:.1f} M, not counted)")
    print(f"total (network + erpe_mlp): {total_f / 1e9:.3f} GFLOP per {args.v}-camera frame, {total_p:,} parameters")


if __name__ == "__main__":
    main()
