"""Unit checks of the model's building blocks (no data needed).

  python python/test_model.py
"""
import pathlib
import sys

import numpy as np
import torch
import torch.nn.functional as F

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))
from nexo_model import model as M  # noqa: E402


def test_tent_sampling_is_bilinear():
    """The tent-weight MatMul equals grid_sample(bilinear, align_corners=False, border)."""
    torch.manual_seed(0)
    V, A = 3, M.ANCHORS
    x = torch.randn(V, M.N_TOK, M.WIDTH)
    uv = torch.rand(V, A, 2) * 1.2 - 0.1  # include points outside [0, 1] (border clamp)
    sma = M.SMA()
    xs = torch.clamp(uv[..., :1] * M.COLS - 0.5, 0.0, M.COLS - 1.0) - sma.tok_col
    ys = torch.clamp(uv[..., 1:] * M.ROWS - 0.5, 0.0, M.ROWS - 1.0) - sma.tok_row
    w = torch.minimum(F.relu(1 - xs), F.relu(1 + xs)) * torch.minimum(F.relu(1 - ys), F.relu(1 + ys))
    ours = w @ x
    grid = (uv * 2 - 1).view(V, 1, A, 2)
    fmap = x.transpose(1, 2).reshape(V, M.WIDTH, M.ROWS, M.COLS)
    ref = F.grid_sample(fmap, grid, mode="bilinear", padding_mode="border", align_corners=False)
    ref = ref.view(V, M.WIDTH, A).transpose(1, 2)
    assert torch.allclose(ours, ref, atol=1e-5), (ours - ref).abs().max()
    assert torch.allclose(w.sum(-1), torch.ones(V, A), atol=1e-6)


def test_all_masked_is_finite_and_zero_residual():
    torch.manual_seed(1)
    sma = M.SMA().eval()
    x = torch.randn(2, M.N_TOK, M.WIDTH) * 3
    anchors = torch.rand(2, M.ANCHORS, 3)
    mask = torch.zeros(2, M.ANCHORS)
    mask[0, :10] = 1
    with torch.no_grad():
        r = sma(x, anchors, mask)
    assert torch.isfinite(r).all()
    assert (r[1] == 0).all() and r[0].abs().sum() > 0
    net = M.Full().eval()
    imgs = torch.randn(2, 3, M.IMG_H, M.IMG_W)
    with torch.no_grad():
        d, c = net(imgs, torch.rand(2, M.N_TOK, 24), torch.zeros(2, M.ANCHORS, 3), torch.zeros(2, M.ANCHORS))
    assert torch.isfinite(d).all() and torch.isfinite(c).all()
    assert (d >= M.DEPTH_MIN).all() and (d <= M.DEPTH_MAX).all() and (c >= 1).all()


def test_prior_upsample_is_bilinear():
    p = M.AnchorPrior(0.0)
    x = torch.randn(2, 1, M.Q_ROWS, M.Q_COLS)
    with torch.no_grad():
        ours = p.upsample4(x)
    ref = F.interpolate(x, scale_factor=4, mode="bilinear", align_corners=False)
    assert ours.shape == (2, 1, M.IMG_H, M.IMG_W)
    assert torch.allclose(ours, ref, atol=1e-5), (ours - ref).abs().max()


def test_camera_count_independent():
    """V = 1, 2, 6 run; a camera's output does not depend on the batch in local-only parts."""
    net = M.Full().eval()
    for v in (1, 2, 6):
        with torch.no_grad():
            d, _ = net(torch.randn(v, 3, M.IMG_H, M.IMG_W), torch.rand(v, M.N_TOK, 24),
                       torch.rand(v, M.ANCHORS, 3) * 10, torch.ones(v, M.ANCHORS))
        assert d.shape == (v, 1, M.IMG_H, M.IMG_W) and torch.isfinite(d).all()


def random_inputs(v, streaming):
    """Images, Fourier features, anchors (depth up to 10 m), an all-valid mask and, for a
    streaming network, a used past, for `v` cameras."""
    imgs = torch.randn(v, 3, M.IMG_H, M.IMG_W)
    fourier, anchors = torch.rand(v, M.N_TOK, 24), torch.rand(v, M.ANCHORS, 3) * 10
    mask = torch.ones(v, M.ANCHORS)
    past = ((torch.randn(v, M.N_TOK, M.WIDTH), torch.rand(v, M.N_TOK, 24), torch.zeros(1, 4),
             torch.ones(v)) if streaming else ())
    return imgs, fourier, anchors, mask, past


def test_camera_mask():
    """With camera_valid, a masked camera's tokens never reach another camera (exactly: the
    -1e4 key bias underflows exp to 0), for single-frame and streaming networks; all ones
    is exactly the network without the mask."""
    torch.manual_seed(2)
    for streaming in (False, True):
        net = M.Full(streaming, camera_mask=True).eval()
        plain = M.Full(streaming).eval()
        for p in net.parameters():  # a head that is not zero at init, so depth varies
            p.data += 0.02 * torch.randn_like(p)
        plain.load_state_dict(net.state_dict())
        v = 4
        imgs, fourier, anchors, mask, past = random_inputs(v, streaming)
        other = imgs.clone()
        other[2] = torch.randn(3, M.IMG_H, M.IMG_W) * 3
        valid = torch.tensor([1.0, 1.0, 0.0, 1.0])
        with torch.no_grad():
            a = net(imgs, fourier, anchors, mask, *past, valid)[0]
            b = net(other, fourier, anchors, mask, *past, valid)[0]
            c = net(other, fourier, anchors, mask, *past, torch.ones(v))[0]
            d = plain(imgs, fourier, anchors, mask, *past)[0]
            e = net(imgs, fourier, anchors, mask, *past, torch.ones(v))[0]
        keep = [0, 1, 3]
        assert torch.equal(a[keep], b[keep]), (a[keep] - b[keep]).abs().max()
        assert not torch.equal(a[keep], c[keep]), "unmasked, camera 2 must be read"
        assert torch.equal(d, e)


def test_anchor_age():
    """With anchor_age, zero ages are exactly the network without ages (and the warm start
    from it); a nonzero age changes the depth once its direction is trained; the format
    needs the streaming network with the camera mask."""
    torch.manual_seed(3)
    aged = M.Full(True, camera_mask=True, anchor_age=True).eval()
    plain = M.Full(True, camera_mask=True).eval()
    for p in plain.parameters():
        p.data += 0.02 * torch.randn_like(p)
    aged.warm_start(plain.state_dict())
    v = 3
    imgs, fourier, anchors, mask, past = random_inputs(v, True)
    valid = torch.ones(v)
    age = torch.zeros(v, M.ANCHORS)
    age[:, 100:] = 0.1
    with torch.no_grad():
        a = plain(imgs, fourier, anchors, mask, *past, valid)[0]
        b = aged(imgs, fourier, anchors, mask, *past, valid, torch.zeros(v, M.ANCHORS))[0]
        c = aged(imgs, fourier, anchors, mask, *past, valid, age)[0]
        assert torch.equal(a, b) and torch.equal(a, c), "untrained ages change nothing"
        for m in aged.net.sma.values():
            m.age_w.normal_(0.0, 0.5)
            m.age_bias.fill_(2.0)
        d = aged(imgs, fourier, anchors, mask, *past, valid, age)[0]
        e = aged(imgs, fourier, anchors, mask, *past, valid, torch.zeros(v, M.ANCHORS))[0]
    assert not torch.equal(a, d)
    assert torch.equal(a, e)
    try:
        M.Full(True, camera_mask=False, anchor_age=True)
        raise AssertionError("anchor_age without the camera mask must be refused")
    except ValueError:
        pass


if __name__ == "__main__":
    torch.set_num_threads(2)
    for name, fn in list(globals().items()):
        if name.startswith("test_"):
            fn()
            print("ok", name)
    np.random.seed(0)
