"""Train SurroundNEXO-small on `nexo synth --jitter` frames (CPU, 2 threads).

  python python/train.py --train $DATA/train_s1 --val $DATA/val_nuscenes_s1001 \
      --steps 9000 --out models/nexo-small.pt --log models/train_log.txt

Loss (paper, "Training Objective"): SILog + multi-scale log-depth gradient + cross-view
reprojection consistency between ring-neighbour cameras (weight ramped in) + VGGT-style
confidence loss. Sparse-anchor augmentation per camera: unchanged / light / moderate /
extreme / removed with p = 0.50 / 0.25 / 0.15 / 0.05 / 0.05 keeping 100 / 50 / 15 / 3 / 0 %
of the valid anchors (kept anchors stay a prefix, as the runtime writes them).
One frame (all its 4-7 cameras, ring order) per step; AdamW, linear warm-up + cosine; EMA
weights are the ones saved and evaluated.
"""
import argparse
import copy
import math
import os
import pathlib
import sys
import time

# Sleep (not spin) in OpenMP barriers: on 2 cores shared with other work (cargo builds) the
# default busy-wait made steps 3-5x slower.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import torch
import torch.nn.functional as F

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))
from nexo_model import model as M  # noqa: E402
from nexo_model.data import (MEAN, STD, load_dataset, load_prompt_anchors, past_inputs,  # noqa: E402
                             prompt_names, relative_motion)

GT_MIN, GT_MAX = 0.1, 120.0
AUG_P = (0.50, 0.25, 0.15, 0.05, 0.05)
AUG_KEEP = (1.0, 0.50, 0.15, 0.03, 0.0)
# Prompts scored beside the full sweep at each evaluation, where the validation set has them.
VAL_PROMPTS = ("lidar4", "random0.1")

_MEAN_T = torch.tensor(MEAN).view(1, 3, 1, 1)
_STD_T = torch.tensor(STD).view(1, 3, 1, 1)


def normalize(images_u8):
    x = torch.from_numpy(images_u8).permute(0, 3, 1, 2).float() / 255.0
    return (x - _MEAN_T) / _STD_T


def augment_anchors(anchors, mask, rng):
    anchors = anchors.copy()
    mask = mask.copy()
    for v in range(len(mask)):
        mode = rng.choice(len(AUG_P), p=AUG_P)
        if mode == 0:
            continue
        valid = np.flatnonzero(mask[v] > 0.5)
        keep_n = int(round(len(valid) * AUG_KEEP[mode]))
        keep = np.sort(rng.choice(valid, size=keep_n, replace=False)) if keep_n > 0 else np.zeros(0, int)
        a = np.zeros_like(anchors[v])
        m = np.zeros_like(mask[v])
        a[:keep_n] = anchors[v][keep]
        m[:keep_n] = 1.0
        anchors[v], mask[v] = a, m
    return anchors, mask


def view_subset(f, rng, subset_p=0.1):
    idx = np.arange(len(f["images"]))
    if rng is not None and rng.random() < subset_p:
        # Dynamic view sampling: a contiguous ring segment of 2-3 cameras.
        n = int(rng.integers(2, 4))
        s = int(rng.integers(0, len(idx)))
        idx = np.array([(s + i) % len(idx) for i in range(n)])
    return idx


def at_phase(f, prompt, phase):
    """The name of the anchors of `prompt` (None: the full sweep) at anchor selection phase
    `phase`, as `nexo prompts --phase 1` names them (`<name>@1`); phase 0 or a frame
    without them: the phase-0 anchors."""
    if not phase:
        return prompt
    name = ("lidar32" if prompt is None else prompt) + "@1"
    return name if name in f.get("prompts", {}) else prompt


def make_batch(f, rng=None, subset_p=0.1, idx=None, drop=None, prompt=None, phase=0):
    """One frame's tensors for cameras `idx` (drawn when None). `drop`: a camera slot
    blanked as the runtime blanks a missing camera (image 0 after normalization, no
    anchors) and left out of the losses. `prompt`: the anchors of that prompt (`nexo
    prompts`) instead of the full sweep's, as they are (no further thinning). `phase`: the
    anchors at that selection phase where the frame has them (`at_phase`); the full sweep's
    are thinned at random at either phase."""
    if idx is None:
        idx = view_subset(f, rng, subset_p)
    name = at_phase(f, prompt, phase)
    if name is not None:
        a, m, g = f["prompts"][name]
        anchors, mask, age = a[idx], m[idx], g[idx]
        if prompt is None and rng is not None:
            # The full sweep's own anchors: all of the current sweep, age 0.
            anchors, mask = augment_anchors(anchors, mask, rng)
    else:
        anchors, mask = f["anchors"][idx], f["mask"][idx]
        age = np.zeros_like(mask)
        if rng is not None:
            anchors, mask = augment_anchors(anchors, mask, rng)
    images = normalize(f["images"][idx])
    gt = torch.from_numpy(f["depth"][idx].astype(np.float32)).unsqueeze(1)
    valid = torch.ones(len(idx))
    if drop is not None:
        images[drop] = 0.0
        mask = mask.copy()
        mask[drop] = 0.0
        gt[drop] = 0.0
        valid[drop] = 0.0
    return dict(
        valid=valid,
        images=images,
        fourier=torch.from_numpy(f["fourier"][idx]),
        anchors=torch.from_numpy(anchors),
        mask=torch.from_numpy(mask),
        age=torch.from_numpy(age * mask),
        gt=gt,
        K=torch.from_numpy(f["K"][idx]), R=torch.from_numpy(f["R"][idx]), t=torch.from_numpy(f["t"][idx]),
        pinhole=f["pinhole"][idx] if "pinhole" in f else np.ones(len(idx), bool),
        range=bool(f.get("range", False)),
    )


def silog_loss(logd, loggt, valid, lam=0.5):
    g = (logd - loggt)[valid]
    if g.numel() == 0:
        return logd.sum() * 0
    return torch.sqrt(torch.clamp((g * g).mean() - lam * g.mean() ** 2, min=1e-8))


def grad_loss(logd, loggt, valid, scales=4):
    r = torch.where(valid, logd - loggt, torch.zeros_like(logd))
    vm = valid.float()
    total = 0.0
    for s in range(scales):
        st = 2 ** s
        rs, ms = r[:, :, ::st, ::st], vm[:, :, ::st, ::st]
        mx = ms[..., 1:] * ms[..., :-1]
        my = ms[..., 1:, :] * ms[..., :-1, :]
        gx = (rs[..., 1:] - rs[..., :-1]).abs() * mx
        gy = (rs[..., 1:, :] - rs[..., :-1, :]).abs() * my
        total = total + (gx.sum() + gy.sum()) / (mx.sum() + my.sum()).clamp(min=1.0)
    return total / scales


def _pix_grid(h, w, step, offset):
    ys, xs = torch.meshgrid(torch.arange(0, h, step, dtype=torch.float32),
                            torch.arange(0, w, step, dtype=torch.float32), indexing="ij")
    return torch.stack([xs.reshape(-1) + offset, ys.reshape(-1) + offset], dim=1)  # [M, 2]


def _transfer(d, uv, Ki, Ri, ti, Kj, Rj, tj, is_range=False):
    """Pixels uv [M,2] of cam i at depth d [M] (z, or range along the ray with `is_range`)
    -> (uv in cam j [M,2], depth in cam j in the same quantity [M], z in cam j [M])."""
    ones = torch.ones_like(uv[:, :1])
    rays = torch.cat([uv, ones], 1) @ torch.linalg.inv(Ki).T  # [M, 3], z = 1
    if is_range:
        rays = rays / rays.norm(dim=1, keepdim=True)
    pe = (rays * d[:, None]) @ Ri.T + ti
    pj = (pe - tj) @ Rj  # Rjᵀ (pe - tj) as row vectors
    z = pj[:, 2]
    proj = pj @ Kj.T
    uvj = proj[:, :2] / z.clamp(min=1e-3)[:, None]
    return uvj, (pj.norm(dim=1) if is_range else z), z


def _sample(img, uv, w, h, mode):
    """img [1,1,H',W'] sampled at full-res pixel coords uv [M,2] (align_corners=False)."""
    g = torch.stack([(uv[:, 0] + 0.5) / w * 2 - 1, (uv[:, 1] + 0.5) / h * 2 - 1], 1).view(1, 1, -1, 2)
    return F.grid_sample(img, g, mode=mode, padding_mode="border", align_corners=False).view(-1)


def pair_consistency(ld_i, gt_i, cam_i, ld_j, gt_j, cam_j, H, W, is_range=False):
    """Reprojection consistency of camera i's predicted log-depth into camera j (half res),
    on pixels whose ground-truth point lands in j, in front of it and unoccluded (GT
    transferred into j agrees with j's GT within 5 %: moving objects drop out too).
    cam = (K, R, t) camera -> a shared frame. -> (loss or None, pixels)."""
    uv_pred = _pix_grid(H, W, 2, 0.5)   # centres of the half-res pixels
    uv_gt = _pix_grid(H, W, 2, 0.0)
    with torch.no_grad():
        gi = gt_i[0, ::2, ::2].reshape(-1)
        gvalid = (gi > GT_MIN) & (gi < GT_MAX)
        if gvalid.sum() == 0:
            return None, 0
        uvj, dj, zj = _transfer(gi.clamp(min=GT_MIN), uv_gt, *cam_i, *cam_j, is_range)
        inside = (uvj[:, 0] >= 0) & (uvj[:, 0] <= W - 1) & (uvj[:, 1] >= 0) & (uvj[:, 1] <= H - 1)
        gj = _sample(gt_j[None], uvj, W, H, "nearest")
        ok = gvalid & inside & (zj > GT_MIN) & (gj > GT_MIN) & (gj < GT_MAX)
        ok &= (torch.log(dj.clamp(min=GT_MIN)) - torch.log(gj.clamp(min=GT_MIN))).abs() < 0.05
    if ok.sum() < 16:
        return None, 0
    di = torch.exp(ld_i.reshape(-1)[ok].clamp(math.log(M.DEPTH_MIN), math.log(M.DEPTH_MAX)))
    uvp, dp, _ = _transfer(di, uv_pred[ok], *cam_i, *cam_j, is_range)
    lj = _sample(ld_j[None], uvp, W, H, "bilinear")
    return (torch.log(dp.clamp(min=GT_MIN)) - lj).abs().mean(), int(ok.sum())


def cross_view_loss(logd, gt, K, R, t, pinhole, is_range=False):
    """Reprojection consistency between ring neighbours (both directions), at half res.
    Only undistorted cameras take part (the transfer projects through K); depth is z, or
    range along the ray with `is_range`."""
    V, _, H, W = logd.shape
    if V < 2:
        return logd.sum() * 0, 0
    ld_half = F.avg_pool2d(logd, 2)
    pairs = [(i, (i + 1) % V) for i in range(V if V > 2 else 1)]
    losses, npix = [], 0
    for a, b in pairs:
        if not (pinhole[a] and pinhole[b]):
            continue
        for i, j in ((a, b), (b, a)):
            l, n = pair_consistency(ld_half[i], gt[i], (K[i], R[i], t[i]), ld_half[j], gt[j],
                                    (K[j], R[j], t[j]), H, W, is_range)
            if l is not None:
                losses.append(l)
                npix += n
    if not losses:
        return logd.sum() * 0, 0
    return torch.stack(losses).mean(), npix


def temporal_loss(logd, gt, b, logd_past, gt_past, bp, T_past_cur):
    """Each camera's depth at t reprojected into the same camera at t-1 (the previous
    frame's prediction, no gradient) through the ego motion, on static, co-visible pixels."""
    V, _, H, W = logd.shape
    ld_half = F.avg_pool2d(logd, 2)
    lp_half = F.avg_pool2d(logd_past, 2)
    Rm = torch.from_numpy(T_past_cur[:3, :3].astype(np.float32))
    tm = torch.from_numpy(T_past_cur[:3, 3].astype(np.float32))
    losses, npix = [], 0
    for v in range(V):
        if not b["pinhole"][v]:
            continue
        cam_cur = (b["K"][v], Rm @ b["R"][v], Rm @ b["t"][v] + tm)  # camera(t) -> ego(t-1)
        cam_past = (bp["K"][v], bp["R"][v], bp["t"][v])
        l, n = pair_consistency(ld_half[v], gt[v], cam_cur, lp_half[v], gt_past[v], cam_past, H, W,
                                b["range"])
        if l is not None:
            losses.append(l)
            npix += n
    if not losses:
        return logd.sum() * 0, 0
    return torch.stack(losses).mean(), npix


def conf_loss(logd, cl, loggt, valid, alpha=0.2):
    conf = 1.0 + torch.exp(torch.clamp(cl, -10.0, 10.0))
    err = (logd - loggt).abs().detach()
    c, e = conf[valid], err[valid]
    if c.numel() == 0:
        return cl.sum() * 0
    return (c * e - alpha * torch.log(c)).mean()


def absrel_loss(logd, loggt, valid, max_log_ratio=3.0):
    """Mean |d/gt - 1|, the held-out metric itself: unlike the log losses it weighs an
    overestimate of a near surface (the frames' largest errors) far more than the same log
    error the other way. The log ratio is clamped so one wild pixel cannot dominate."""
    r = (logd - loggt)[valid]
    if r.numel() == 0:
        return logd.sum() * 0
    return (torch.exp(r.clamp(-max_log_ratio, max_log_ratio)) - 1).abs().mean()


def camera_valid(model, b):
    """The batch's camera_valid for a network with the camera mask, else None."""
    return b["valid"] if model.net.camera_mask else None


def anchor_age(model, b):
    """The batch's anchor ages for a network that takes them, else None."""
    return b["age"] if model.net.anchor_age else None


def compute_losses(model, b, w_cv, past=None, w_tc=0.0, tc=None, w_rel=0.0):
    logd, cl, _ = model.forward_raw(b["images"], b["fourier"], b["anchors"], b["mask"], past,
                                    camera_valid(model, b), anchor_age(model, b))
    gt = b["gt"]
    valid = (gt > GT_MIN) & (gt < GT_MAX)
    loggt = torch.log(gt.clamp(min=GT_MIN))
    l_si = silog_loss(logd, loggt, valid)
    l_gr = grad_loss(logd, loggt, valid)
    l_cf = conf_loss(logd, cl, loggt, valid)
    l_rel = absrel_loss(logd, loggt, valid) if w_rel > 0 else logd.sum() * 0
    if w_cv > 0:
        l_cv, npix = cross_view_loss(logd, gt, b["K"], b["R"], b["t"], b["pinhole"], b["range"])
    else:
        l_cv, npix = logd.sum() * 0, 0
    if w_tc > 0 and tc is not None:
        l_tc, _ = temporal_loss(logd, gt, b, *tc)
    else:
        l_tc = logd.sum() * 0
    total = 1.0 * l_si + 0.5 * l_gr + w_cv * l_cv + 0.05 * l_cf + w_tc * l_tc + w_rel * l_rel
    f = lambda x: float(x.detach())  # noqa: E731
    return total, dict(silog=f(l_si), grad=f(l_gr), cv=f(l_cv), conf=f(l_cf), tc=f(l_tc), rel=f(l_rel),
                       cv_px=npix)


def past_pairs(frames, max_gap=2):
    """For each frame, the earlier frames of its scene within `max_gap` frames (the
    candidates for its past), by list index."""
    out = []
    for i, f in enumerate(frames):
        c = [j for j in range(max(0, i - max_gap), i)
             if frames[j]["scene"] == f["scene"] and frames[j]["ts"] < f["ts"]
             and frames[j]["images"].shape == f["images"].shape and f["scene"] >= 0]
        out.append(c)
    return out


def streaming_inputs(fp, f, idx, drop):
    """(past_tokens placeholder, past_fourier, past_motion, past_valid) for frame f with past
    fp over cameras idx; tokens are filled in by the caller. -> also T (past <- current)."""
    T_cur_past = relative_motion(f["world_to_ego"], fp["world_to_ego"])
    four, motion = past_inputs(fp["angles"][idx], T_cur_past, f["ts"] - fp["ts"])
    valid = torch.ones(len(idx))
    if drop is not None:
        valid[drop] = 0.0
    return torch.from_numpy(four), torch.from_numpy(motion), valid, np.linalg.inv(T_cur_past)


@torch.no_grad()
def quick_eval(model, frames, cap=80.0, streaming=False, drop=False, blank=True, prompt=None,
               alternate=False):
    """AbsRel, δ1 over the frames' cameras. With `streaming`, each frame whose predecessor in
    the list is the previous frame of its scene gets that frame's tokens as its past. With
    `drop`, frame k is scored without camera k mod V, which runs missing (`blank`) or seen
    (the full-rig figure on the same cameras). `prompt`: that prompt's anchors. With
    `alternate` (and `streaming`), a frame with a past takes the other anchor selection
    phase than its past's, as the runtime's `alternate_anchors` does; a reset frame phase 0."""
    model.eval()
    rel, d1, n = 0.0, 0.0, 0
    prev = None  # (frame, tokens, phase)
    for k, f in enumerate(frames):
        idx = np.arange(len(f["images"]))
        gone = k % len(idx) if drop else None
        with_past = streaming and prev is not None and prev[0]["scene"] == f["scene"] >= 0 \
            and prev[0]["images"].shape == f["images"].shape
        phase = 1 - prev[2] if with_past and alternate else 0
        b = make_batch(f, idx=idx, drop=gone if blank else None, prompt=prompt, phase=phase)
        past = None
        if with_past:
            four, motion, valid, _ = streaming_inputs(prev[0], f, idx, gone if blank else None)
            past = (prev[1], four, motion, valid)
        logd, _, cache = model.forward_raw(b["images"], b["fourier"], b["anchors"], b["mask"], past,
                                           camera_valid(model, b), anchor_age(model, b))
        depth = torch.exp(torch.clamp(logd, math.log(M.DEPTH_MIN), math.log(M.DEPTH_MAX)))
        prev = (f, cache, phase)
        for v in range(depth.shape[0]):
            if v == gone:
                continue
            g = b["gt"][v, 0]
            m = (g > 0.1) & (g <= cap)
            if m.sum() == 0:
                continue
            p = depth[v, 0][m].clamp(0.1, cap)
            gg = g[m]
            rel += float(((p - gg).abs() / gg).mean())
            d1 += float((torch.maximum(p / gg, gg / p) < 1.25).float().mean())
            n += 1
    model.train()
    return rel / max(n, 1), d1 / max(n, 1)


def eval_line(ema, val, args, what="eval"):
    alt = args.alternate_anchors
    rel, d1 = quick_eval(ema, val)
    msg = f"  {what} (EMA, {len(val)} val frames): AbsRel {rel:.4f} d1 {d1:.4f}"
    if args.streaming:
        srel, sd1 = quick_eval(ema, val, streaming=True, alternate=alt)
        msg += f" | streaming AbsRel {srel:.4f} d1 {sd1:.4f} (x{srel / rel:.3f})"
    if args.drop_camera_p > 0:
        same = quick_eval(ema, val, streaming=args.streaming, drop=True, blank=False, alternate=alt)[0]
        gone = quick_eval(ema, val, streaming=args.streaming, drop=True, alternate=alt)[0]
        msg += f" | one camera missing AbsRel {gone:.4f} vs {same:.4f} full rig (x{gone / same:.3f})"
    for p in args.val_prompts:
        if val and p in val[0].get("prompts", {}):
            prel = quick_eval(ema, val, streaming=args.streaming, prompt=p, alternate=alt)[0]
            msg += f" | {p} AbsRel {prel:.4f}"
    return msg


def lr_at(frac, peak, warmup, floor=0.02):
    """Linear warm-up over the first `warmup` fraction of training, then cosine to floor·peak."""
    if frac < warmup:
        return peak * max(frac, 1e-3) / warmup
    p = (frac - warmup) / max(1e-9, 1 - warmup)
    return peak * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * p)))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--train", nargs="+", required=True)
    ap.add_argument("--val", default=None)
    ap.add_argument("--val-frames", type=int, default=24)
    ap.add_argument("--steps", type=int, default=9000)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--wd", type=float, default=0.05)
    ap.add_argument("--warmup", type=float, default=0.04, help="warm-up fraction of the schedule")
    ap.add_argument("--cv-weight", type=float, default=0.2)
    ap.add_argument("--cv-start", type=float, default=0.1, help="fraction of steps where the cv ramp starts")
    ap.add_argument("--cv-full", type=float, default=0.4, help="fraction of steps where it reaches full weight")
    ap.add_argument("--ema", type=float, default=0.999)
    ap.add_argument("--eval-every", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2,
                    help="torch's intra-op threads (1 leaves a core of a 2-core host for other work)")
    ap.add_argument("--budget-minutes", type=float, default=None,
                    help="time-budgeted schedule: progress = max(step/steps, elapsed/budget); the cosine "
                         "schedule and the cv ramp follow progress and training stops when it reaches 1")
    ap.add_argument("--streaming", action="store_true",
                    help="the streaming network: pairs (t-1, t) of a scene, cross-frame attention")
    ap.add_argument("--init", default=None,
                    help="start from these weights (a single-frame checkpoint warm-starts a streaming model)")
    ap.add_argument("--reset-p", type=float, default=0.2, help="streaming: share of steps with no past")
    ap.add_argument("--tc-weight", type=float, default=0.1, help="streaming: temporal consistency weight")
    ap.add_argument("--drop-camera-p", type=float, default=0.0,
                    help="share of steps with one camera blanked as a missing camera")
    ap.add_argument("--camera-mask", action="store_true",
                    help="the network with the camera_valid input (missing cameras masked out of "
                         "cross-view and global attention); pair with --drop-camera-p")
    ap.add_argument("--absrel-weight", type=float, default=0.0,
                    help="weight of a direct AbsRel term (the metric; punishes near-field overestimates)")
    ap.add_argument("--past-no-anchors-p", type=float, default=0.0,
                    help="streaming: share of the steps with a past whose current frame has no anchors "
                         "at all (a dropped LiDAR sweep), so that the past has to carry metric depth")
    ap.add_argument("--prompts", nargs="*", default=[],
                    help="prompts whose anchors (`nexo prompts`) the training sets carry: a step "
                         "takes one of them, for the current and the past frame alike, with --prompt-p; "
                         "a prompt named twice is drawn twice as often")
    ap.add_argument("--prompt-p", type=float, default=0.0,
                    help="share of the steps whose anchors are one of --prompts' instead of the "
                         "full sweep's (thinned at random as above)")
    ap.add_argument("--alternate-anchors", action="store_true",
                    help="streaming: a step whose past is the previous frame takes its anchors at one "
                         "selection phase and the past's at the other (`nexo prompts --phase 1` files, "
                         "`<name>@1`), as the runtime alternates them; the validation runs so too")
    ap.add_argument("--anchor-age", action="store_true",
                    help="streaming: the network takes each anchor's age (format nexo-small-stream/3; "
                         "needs --camera-mask): the ages of the +pastK prompts' anchors")
    ap.add_argument("--age-lr-mult", type=float, default=100.0,
                    help="--anchor-age: the rate of the age parameters, as a multiple of --lr")
    ap.add_argument("--val-prompts", nargs="*", default=list(VAL_PROMPTS),
                    help="prompts the validation line scores (those the validation set has)")
    ap.add_argument("--state", default=None,
                    help="training state (weights, EMA, optimizer, step, elapsed time), saved every "
                         "--state-every minutes and at the end; resumed from when it exists")
    ap.add_argument("--state-every", type=float, default=10.0)
    ap.add_argument("--out", default=str(ROOT / "models" / "nexo-small.pt"))
    ap.add_argument("--log", default=str(ROOT / "models" / "train_log.txt"))
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    resume = args.state and pathlib.Path(args.state).exists()
    logf = open(args.log, "a" if resume else "w")

    def log(msg):
        print(msg, flush=True)
        logf.write(msg + "\n")
        logf.flush()

    t0 = time.time()
    log(("resumed: " if resume else "command: ") + "python " + " ".join(sys.argv))
    frames = []
    for d in args.train:
        fs = load_dataset(d)
        if args.prompts:
            # A prompt with past sweeps (`<prompt>+pastK`) also needs its own anchors: a
            # step without a past takes those, as the runtime's reset frames do.
            names = set(args.prompts) | {p.split("+past")[0] for p in args.prompts}
        else:
            names = set()
        if args.alternate_anchors:
            # The phase-1 anchors of the full sweep and of the prompts that have them.
            have = set(prompt_names(d))
            names |= {n + "@1" for n in set(args.prompts) | {"lidar32"} if n + "@1" in have}
        if names:
            for f, pa in zip(fs, load_prompt_anchors(d, sorted(names))):
                f["prompts"] = pa
        for f in fs:  # scenes of different datasets never pair
            f["scene"] = f["scene"] + 1_000_000 * len(frames) if f["scene"] >= 0 else f["scene"]
        frames += fs
    val = load_dataset(args.val)[: args.val_frames] if args.val else []
    if val:
        have = [p for p in args.val_prompts if p in prompt_names(args.val)]
        if args.alternate_anchors:
            have += [p + "@1" for p in ["lidar32"] + list(args.val_prompts) if p + "@1" in prompt_names(args.val)]
        for f, pa in zip(val, load_prompt_anchors(args.val, have, limit=None) or [{}] * len(val)):
            f["prompts"] = pa
    quantities = {bool(f["range"]) for f in frames + val}
    if len(quantities) != 1:
        raise SystemExit("training and validation sets mix depth quantities (z and range): "
                         "render them all with or all without `nexo synth --depth-range`")
    depth_quantity = "range" if quantities.pop() else "z"
    ncams = sum(len(f["images"]) for f in frames)
    pasts = past_pairs(frames) if args.streaming else [[] for _ in frames]
    log(f"train frames {len(frames)} ({ncams} images, {sum(1 for p in pasts if p)} with a past) from "
        f"{args.train}; val frames {len(val)}; depth quantity {depth_quantity}; loaded in {time.time() - t0:.0f} s")

    model = M.Full(streaming=args.streaming, camera_mask=args.camera_mask, anchor_age=args.anchor_age)
    if args.init:
        sd = torch.load(args.init, map_location="cpu")
        model.warm_start(sd["model"] if "model" in sd else sd)
        log(f"initialized from {args.init}")
        if args.streaming:
            # MLP_ray stays as shipped: models/erpe_mlp.onnx serves both networks.
            model.erpe.requires_grad_(False)
            log("MLP_ray frozen (shared with the single-frame network)")
    ema = copy.deepcopy(model).eval()
    for p in ema.parameters():
        p.requires_grad_(False)
    log(f"parameters: {sum(p.numel() for p in model.parameters()):,}")
    # The anchor-age parameters start at zero in a fine-tune whose rate suits the rest:
    # they take `--age-lr-mult` times the rate, without weight decay.
    aged = [p for n, p in model.named_parameters() if n.endswith((".age_w", ".age_bias"))]
    decay = [p for n, p in model.named_parameters()
             if p.ndim >= 2 and p.requires_grad and not n.endswith((".age_w", ".age_bias"))]
    no_decay = [p for n, p in model.named_parameters()
                if p.ndim < 2 and p.requires_grad and not n.endswith((".age_w", ".age_bias"))]
    groups = [{"params": decay, "weight_decay": args.wd}, {"params": no_decay, "weight_decay": 0.0}]
    if aged:
        groups.append({"params": aged, "weight_decay": 0.0, "lr_mult": args.age_lr_mult})
    opt = torch.optim.AdamW(groups, lr=args.lr, betas=(0.9, 0.999))
    start, elapsed0 = 0, 0.0
    if resume:
        st = torch.load(args.state, map_location="cpu", weights_only=False)
        model.load_state_dict(st["model"])
        ema.load_state_dict(st["ema"])
        opt.load_state_dict(st["opt"])
        start, elapsed0 = st["step"], st["elapsed"]
        rng = np.random.default_rng([args.seed, start])
        log(f"resumed at step {start}, {elapsed0 / 60:.1f} training minutes done")

    def save_state(step, elapsed):
        if args.state:
            tmp = pathlib.Path(args.state + ".tmp")
            torch.save({"model": model.state_dict(), "ema": ema.state_dict(), "opt": opt.state_dict(),
                        "step": step, "elapsed": elapsed}, tmp)
            tmp.replace(args.state)

    t_train = time.time() - elapsed0
    last_state = time.time()
    order = rng.permutation(len(frames))
    pos = 0
    acc = {}
    step = start
    for step in range(start, args.steps):
        if pos >= len(order):
            order, pos = rng.permutation(len(frames)), 0
        fi = int(order[pos])
        f = frames[fi]
        pos += 1
        frac = step / args.steps
        if args.budget_minutes:
            frac = max(frac, (time.time() - t_train) / 60 / args.budget_minutes)
        if frac >= 1.0:
            log(f"stopping at step {step}: schedule complete (budget {args.budget_minutes} min)")
            break
        for g in opt.param_groups:
            g["lr"] = lr_at(frac, args.lr, args.warmup) * g.get("lr_mult", 1.0)
        w_cv = args.cv_weight * min(1.0, max(0.0, (frac - args.cv_start) / (args.cv_full - args.cv_start)))
        idx = view_subset(f, rng)
        drop = None
        if len(idx) >= 3 and rng.random() < args.drop_camera_p:
            drop = int(rng.integers(0, len(idx)))
        prompt = None
        if args.prompts and rng.random() < args.prompt_p:
            prompt = str(rng.choice(args.prompts))
        with_past = bool(pasts[fi]) and rng.random() >= args.reset_p
        # The anchors of past sweeps come only with a past (the runtime uses them on frames
        # that use the past): a reset step takes the prompt's own.
        prompt_now = prompt if with_past or prompt is None else prompt.split("+past")[0]
        # With a past that is the previous frame, the runtime's alternating anchor phases:
        # this frame at phase q, its past at 1 - q.
        pi = (pasts[fi][-1] if rng.random() < 0.8 else int(rng.choice(pasts[fi]))) if with_past else None
        q = int(rng.integers(0, 2)) if args.alternate_anchors and pi == fi - 1 else 0
        b = make_batch(f, rng, idx=idx, drop=drop, prompt=prompt_now, phase=q)
        past, tc = None, None
        if with_past:
            fp = frames[pi]
            bp = make_batch(fp, rng, idx=idx, prompt=prompt, phase=(1 - q) if pi == fi - 1 and args.alternate_anchors else 0)
            with torch.no_grad():
                logd_p, _, tokens_p = model.forward_raw(bp["images"], bp["fourier"], bp["anchors"], bp["mask"],
                                                        anchor_age=anchor_age(model, bp))
            four, motion, valid, T_past_cur = streaming_inputs(fp, f, idx, drop)
            past = (tokens_p, four, motion, valid)
            tc = (logd_p, bp["gt"], bp, T_past_cur)
            if rng.random() < args.past_no_anchors_p:
                b["mask"] = torch.zeros_like(b["mask"])
                b["anchors"] = torch.zeros_like(b["anchors"])
                b["age"] = torch.zeros_like(b["age"])
        loss, parts = compute_losses(model, b, w_cv, past, args.tc_weight, tc, args.absrel_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gn = torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        with torch.no_grad():
            d = min(args.ema, (1 + step) / (10 + step)) if not args.init else args.ema
            for pe, pm in zip(ema.parameters(), model.parameters()):
                if pm.requires_grad:
                    pe.mul_(d).add_(pm.detach(), alpha=1 - d)
                else:  # frozen (MLP_ray of a streaming run): exactly the model's, no rounding drift
                    pe.copy_(pm)
        parts["loss"] = float(loss.detach())
        parts["gnorm"] = float(gn)
        parts["past"] = float(past is not None)
        parts["prompt"] = float(prompt is not None)
        parts["phase1"] = float(q)
        for k, v in parts.items():
            acc[k] = acc.get(k, 0.0) + v
        acc["n"] = acc.get("n", 0) + 1
        if (step + 1) % 50 == 0 or step == start:
            el = time.time() - t_train
            n = acc.pop("n")
            msg = " ".join(f"{k} {v / n:.4f}" for k, v in acc.items() if k != "cv_px")
            log(f"step {step + 1}/{args.steps} {msg} cv_px {acc.get('cv_px', 0) / n:.0f} w_cv {w_cv:.3f} "
                f"lr {opt.param_groups[0]['lr']:.2e} | {(el - elapsed0) / (step + 1 - start):.3f} s/step, "
                f"{el / 60:.1f} min")
            acc = {}
        if val and (step + 1) % args.eval_every == 0:
            log(eval_line(ema, val, args))
        if time.time() - last_state > args.state_every * 60:
            save_state(step + 1, time.time() - t_train)
            last_state = time.time()
    steps_done = step + 1 if step + 1 == args.steps else step
    save_state(steps_done, time.time() - t_train)
    if val:
        log(eval_line(ema, val, args, "final eval"))
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model": ema.state_dict(), "steps": steps_done, "args": vars(args),
                "streaming": args.streaming, "anchor_age": args.anchor_age,
                "depth_quantity": depth_quantity}, args.out)
    log(f"saved EMA weights to {args.out}; wall time {(time.time() - t0) / 60:.1f} min "
        f"(training {(time.time() - t_train) / 60:.1f} min)")


if __name__ == "__main__":
    main()
