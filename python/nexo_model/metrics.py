"""Depth metrics and the classical IDW-densification baseline."""
import numpy as np
import torch

CAP_MIN, CAP_MAX = 0.1, 80.0


def depth_metrics(pred, gt, cap_min=CAP_MIN, cap_max=CAP_MAX):
    """Per-image metrics on pixels with GT in (cap_min, cap_max]; pred clamped to the cap.

    Returns dict of sums so callers can average per image: absrel, sqrel, rmse, rmselog, d1, d2, d3."""
    pred = np.asarray(pred, dtype=np.float64).reshape(-1)
    gt = np.asarray(gt, dtype=np.float64).reshape(-1)
    m = (gt > cap_min) & (gt <= cap_max)
    if m.sum() == 0:
        return None
    p = np.clip(pred[m], cap_min, cap_max)
    g = gt[m]
    ratio = np.maximum(p / g, g / p)
    return dict(
        absrel=float(np.mean(np.abs(p - g) / g)),
        sqrel=float(np.mean((p - g) ** 2 / g)),
        rmse=float(np.sqrt(np.mean((p - g) ** 2))),
        rmselog=float(np.sqrt(np.mean((np.log(p) - np.log(g)) ** 2))),
        d1=float(np.mean(ratio < 1.25)),
        d2=float(np.mean(ratio < 1.25 ** 2)),
        d3=float(np.mean(ratio < 1.25 ** 3)),
    )


def mean_metrics(rows):
    rows = [r for r in rows if r is not None]
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]} | {"images": len(rows)}


def idw_densify(anchors, mask, width, height, k=8, power=2.0, fill=10.0):
    """Inverse-distance-weighted densification of one camera's anchors [A,3] (u/W, v/H, m).

    Each pixel (OpenCV pixel centres x, y) takes its k nearest valid anchors in pixel
    distance with weights 1/dist^power. No anchors -> constant `fill` metres."""
    valid = mask > 0.5
    if valid.sum() == 0:
        return np.full((height, width), fill, dtype=np.float32)
    a = torch.from_numpy(anchors[valid].astype(np.float32))
    apx = torch.stack([a[:, 0] * width, a[:, 1] * height], dim=1)
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float32), torch.arange(width, dtype=torch.float32),
                            indexing="ij")
    pix = torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=1)
    d = torch.cdist(pix, apx)  # [HW, Av]
    kk = min(k, apx.shape[0])
    dist, idx = torch.topk(d, kk, dim=1, largest=False)
    w = 1.0 / torch.clamp(dist, min=1e-3) ** power
    z = a[:, 2][idx]
    out = (w * z).sum(1) / w.sum(1)
    return out.reshape(height, width).numpy().astype(np.float32)
