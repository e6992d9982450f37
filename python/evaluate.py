"""Held-out evaluation of the shipped ONNX models (onnxruntime, CPU, 2 threads).

  python python/evaluate.py --data $DATA/val_nuscenes_s1001 $DATA/val_waymo5_s2001 \
      --out models/eval.json

Methods: f32 (models/nexo-small.onnx), int8 (models/nexo-small-int8.onnx), idw (the LiDAR
anchors alone densified by inverse-distance weighting, k = 8 nearest, power 2, per image),
prior (the model's internal anchor prior alone, no learned weights),
noanchors (f32 model with anchor_mask all 0). Metrics per image (camera) on pixels with GT in
(0.1, 80] m, prediction clamped to [0.1, 80], then averaged over images: AbsRel, SqRel,
RMSE, RMSElog, δ<1.25^k. Cross-view consistency (f32, --cv): each camera's predicted depth
is transferred into its ring neighbours with the calibrated relative pose and compared with
the neighbour's prediction at the landing pixel, inside the overlap where the ground truth
says the point is visible in both (GT transfer agrees within 5 %), both directions.
"""
import argparse
import json
import math
import pathlib
import sys
import time

import numpy as np
import onnxruntime as ort
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))
from nexo_model import model as M  # noqa: E402
from nexo_model.data import frame_dirs, load_frame, normalize_u8  # noqa: E402
from nexo_model.metrics import depth_metrics, idw_densify, mean_metrics  # noqa: E402
import train as T  # noqa: E402


def session(path):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def run_net(sess, mlp, f, mask=None, erpe=None):
    if erpe is None:
        erpe = mlp.run(None, {"fourier": f["fourier"]})[0]
    d, c = sess.run(None, {"images": normalize_u8(f["images"]), "erpe": erpe, "anchors": f["anchors"],
                           "anchor_mask": f["mask"] if mask is None else mask})
    return d[:, 0], c[:, 0]


_PRIOR = None


def anchor_prior_depth(f):
    """The model's internal anchor prior alone (softmax-Gaussian interpolation of the anchors'
    log depths at 1/4 res, bilinear x4) — shows what the learned network adds on top of it."""
    global _PRIOR
    if _PRIOR is None:
        _PRIOR = M.AnchorPrior(math.log(10.0)).eval()
    with torch.no_grad():
        pf = _PRIOR(torch.from_numpy(f["anchors"]), torch.from_numpy(f["mask"]))
        return torch.exp(_PRIOR.upsample4(pf[:, 0:1]) + math.log(10.0))[:, 0].numpy()


def cross_view_consistency(depth, f):
    """AbsRel / δ1 between transferred and neighbour predictions over GT-visible overlap."""
    V, H, W = depth.shape
    if V < 2:
        return None
    gt = torch.from_numpy(f["depth"].astype(np.float32)).unsqueeze(1)
    pred = torch.from_numpy(depth).unsqueeze(1)
    K, R, t = (torch.from_numpy(f[k]) for k in ("K", "R", "t"))
    uv = T._pix_grid(H, W, 2, 0.0)
    rel, d1, n = [], [], 0
    for a in range(V if V > 2 else 1):
        b = (a + 1) % V
        for i, j in ((a, b), (b, a)):
            gi = gt[i, 0, ::2, ::2].reshape(-1)
            ok = (gi > 0.1) & (gi < 80)
            uvj, zj = T._transfer(gi.clamp(min=0.1), uv, K[i], R[i], t[i], K[j], R[j], t[j])
            inside = (uvj[:, 0] >= 0) & (uvj[:, 0] <= W - 1) & (uvj[:, 1] >= 0) & (uvj[:, 1] <= H - 1)
            gj = T._sample(gt[j:j + 1], uvj, W, H, "nearest")
            ok &= inside & (zj > 0.1) & (gj > 0.1) & (gj < 80)
            ok &= (torch.log(zj.clamp(min=0.1)) - torch.log(gj.clamp(min=0.1))).abs() < 0.05
            if ok.sum() < 16:
                continue
            di = pred[i, 0, ::2, ::2].reshape(-1)[ok]
            uvp, zp = T._transfer(di, uv[ok], K[i], R[i], t[i], K[j], R[j], t[j])
            pj = T._sample(pred[j:j + 1], uvp, W, H, "bilinear")
            good = zp > 0.1
            zp, pj = zp[good].clamp(0.1, 80), pj[good].clamp(0.1, 80)
            rel.append(float(((zp - pj).abs() / pj).mean()))
            d1.append(float((torch.maximum(zp / pj, pj / zp) < 1.25).float().mean()))
            n += int(good.sum())
    if not rel:
        return None
    return dict(absrel=float(np.mean(rel)), d1=float(np.mean(d1)), pixels=n)


def evaluate(data, methods, limit=None, cv=True, extra_erpe_zero=False, models=ROOT / "models"):
    models = pathlib.Path(models)
    net = session(models / "nexo-small.onnx")
    mlp = session(models / "erpe_mlp.onnx")
    int8 = session(models / "nexo-small-int8.onnx") if "int8" in methods else None
    rows = {m: [] for m in methods}
    cvs = {"f32": [], "noanchors": []}
    if extra_erpe_zero:
        cvs["f32_erpe_zeroed"] = []
        rows["f32_erpe_zeroed"] = []
    dirs = frame_dirs(data)[:limit] if limit else frame_dirs(data)
    close = []
    t0 = time.time()
    for fd in dirs:
        f = load_frame(fd)
        gts = f["depth"].astype(np.float32)
        V = len(gts)
        for m in methods:
            if m == "idw":
                pred = np.stack([idw_densify(f["anchors"][v], f["mask"][v], gts.shape[2], gts.shape[1])
                                 for v in range(V)])
            elif m == "prior":
                pred = anchor_prior_depth(f)
            elif m == "f32":
                pred, _ = run_net(net, mlp, f)
            elif m == "int8":
                pred, _ = run_net(int8, mlp, f)
            elif m == "noanchors":
                pred, _ = run_net(net, mlp, f, mask=np.zeros_like(f["mask"]))
            rows[m] += [depth_metrics(pred[v], gts[v]) for v in range(V)]
            if cv and m in cvs:
                c = cross_view_consistency(pred, f)
                if c:
                    cvs[m].append(c)
        if extra_erpe_zero:
            pred, _ = run_net(net, mlp, f, erpe=np.zeros((V, 180, 64), np.float32))
            rows["f32_erpe_zeroed"] += [depth_metrics(pred[v], gts[v]) for v in range(V)]
            c = cross_view_consistency(pred, f)
            if c:
                cvs["f32_erpe_zeroed"].append(c)
        close.append([bool(((g > 0.1) & (g < 1.0)).mean() > 0.01) for g in gts])
    close = np.concatenate(close) if close else np.zeros(0, bool)
    out = {"data": str(data), "frames": len(dirs), "seconds": round(time.time() - t0, 1),
           "metrics": {m: mean_metrics(r) for m, r in rows.items()},
           # Some synthetic frames have a surface at 0.15-0.3 m over the bottom of a camera
           # (ego body / an object touching the camera): images with > 1 % of GT pixels
           # closer than 1 m. Reported separately as well, never instead.
           "close_surface_images": int(close.sum()),
           "metrics_without_close_surface_images": {
               m: mean_metrics([x for x, c in zip(r, close) if not c]) for m, r in rows.items()}}
    if cv:
        out["cross_view"] = {m: {k: float(np.mean([c[k] for c in v])) for k in ("absrel", "d1")} | {"frames": len(v)}
                             for m, v in cvs.items() if v}
    return out


def table(res):
    lines = [f"### {pathlib.Path(res['data']).name} ({res['frames']} frames, "
             f"{next(iter(res['metrics'].values()))['images']} images)", "",
             "| method | AbsRel | SqRel | RMSE (m) | RMSElog | δ<1.25 | δ<1.25² | δ<1.25³ |",
             "|---|---|---|---|---|---|---|---|"]
    for m, r in res["metrics"].items():
        lines.append(f"| {m} | {r['absrel']:.4f} | {r['sqrel']:.4f} | {r['rmse']:.3f} | {r['rmselog']:.4f} | "
                     f"{r['d1']:.4f} | {r['d2']:.4f} | {r['d3']:.4f} |")
    lines += ["", f"Without the {res['close_surface_images']} images with a surface closer than 1 m "
              "(> 1 % of GT pixels; see models/README.md):", "",
              "| method | AbsRel | SqRel | RMSE (m) | RMSElog | δ<1.25 | δ<1.25² | δ<1.25³ |",
              "|---|---|---|---|---|---|---|---|"]
    for m, r in res["metrics_without_close_surface_images"].items():
        lines.append(f"| {m} | {r['absrel']:.4f} | {r['sqrel']:.4f} | {r['rmse']:.3f} | {r['rmselog']:.4f} | "
                     f"{r['d1']:.4f} | {r['d2']:.4f} | {r['d3']:.4f} |")
    if "cross_view" in res:
        lines += ["", "| cross-view consistency | AbsRel | δ<1.25 | frames |", "|---|---|---|---|"]
        for m, r in res["cross_view"].items():
            lines.append(f"| {m} | {r['absrel']:.4f} | {r['d1']:.4f} | {r['frames']} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--methods", nargs="+", default=["f32", "int8", "idw", "prior", "noanchors"])
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--no-cv", action="store_true")
    ap.add_argument("--erpe-zeroed", action="store_true",
                    help="also run the f32 model with the erpe input zeroed (a sensitivity check, "
                         "not a retrained ablation)")
    ap.add_argument("--models", default=str(ROOT / "models"), help="folder with the ONNX files")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(2)
    results = [evaluate(d, args.methods, args.limit, not args.no_cv, args.erpe_zeroed, args.models)
               for d in args.data]
    for r in results:
        print(table(r))
        print()
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(results, indent=1))
        pathlib.Path(args.out).with_suffix(".md").write_text("\n\n".join(table(r) for r in results) + "\n")


if __name__ == "__main__":
    main()
