"""SurroundNEXO-small: the PyTorch definition of the network shipped as models/nexo-small.onnx.

Shapes (V cameras, symbolic; everything else fixed):
  images       [V, 3, 160, 288]  (rgb/255 - mean)/std, ImageNet mean/std, RGB
  erpe         [V, 180, 64]      MLP_ray(fourier) — produced by the separate ErpeMLP
  anchors      [V, 256, 3]       (u/W, v/H, depth m)
  anchor_mask  [V, 256]          1 valid, 0 invalid
  -> depth [V, 1, 160, 288] metres in [0.1, 150], confidence [V, 1, 160, 288] = 1 + exp(c)

The streaming network (`streaming=True`, models/nexo-small-stream.onnx) adds the paper's
cross-frame attention: after each cross-view block, camera v's tokens attend to the tokens
camera v had at the previous frame. Extra inputs and one extra output:
  past_tokens  [V, 180, 64]  the `tokens` output of the previous frame (zeros on a reset)
  past_fourier [V, 180, 24]  Fourier(θ, φ) of the previous frame's patch rays rotated into
                             the current ego frame (the pose-aware position of the past)
  past_motion  [1, 4]        the previous ego origin in the current ego frame (x, y, z m)
                             and the time since the previous frame (s)
  past_valid   [V]           1 where camera v's past may be used, 0 on a reset: the
                             cross-frame update is multiplied by it, so 0 is exactly the
                             single-frame network
  -> tokens    [V, 180, 64]  to cache for the next frame: the tokens after block CACHE_AFTER
                             (they never depend on the past, so a stream cannot drift)

A network with the camera mask (`camera_mask=True`; formats nexo-small/2 and
nexo-small-stream/2) has one more input, last:
  camera_valid [V]           1 for a camera seen in this frame, 0 for a missing one (or a
                             frozen one the runtime masks): cross-view and global attention
                             get a key bias of -1e4 on its tokens, so no other camera reads
                             them. All ones is exactly the network without the mask.

A streaming network with anchor ages (`anchor_age=True`; format nexo-small-stream/3, which
has the camera mask too) has one more input, last:
  anchor_age   [V, 256]      seconds since the sweep each anchor came from: 0 for the
                             current sweep's, the gap to an older sweep's for the anchors
                             past sweeps fill in (the runtime's `past_sweeps`). All zeros
                             is exactly the network without ages.

Export-friendly by construction: reshapes use -1 for the camera axis (V stays symbolic),
attention is MatMul -> Softmax -> MatMul, bilinear sampling of the token map at the anchors
is a MatMul with tent weights (no GridSample), the head upsamples with ConvTranspose and
PixelShuffle (DepthToSpace), never Resize.
"""
import math
import os

import torch
import torch.nn as nn
import torch.nn.functional as F

from .erpe import FOURIER_DIM

# NEXO_MODEL_SIZE=tiny (read at import) builds the same architecture at 64x32 input, 16
# channels and 32 anchors: models/tiny/, the contract model the soak, the fuzz target of the
# C ABI and the slow-instrumented tests run (untrained; its depth means nothing).
SIZE = os.environ.get("NEXO_MODEL_SIZE", "small")
if SIZE not in ("small", "tiny"):
    raise ValueError(f"NEXO_MODEL_SIZE={SIZE!r}: expected small or tiny")
IMG_W, IMG_H = (288, 160) if SIZE == "small" else (64, 32)
PATCH = 16
COLS, ROWS = IMG_W // PATCH, IMG_H // PATCH  # 18, 10 (tiny: 4, 2)
N_TOK = COLS * ROWS  # 180 (tiny: 8)
WIDTH = 64 if SIZE == "small" else 16
HEADS = 2
ANCHORS = 256 if SIZE == "small" else 32
DEPTH_MIN, DEPTH_MAX = 0.1, 150.0
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)

# PGT schedule over the 8 blocks, and where SMA is injected (before those blocks).
SCHEDULE = ("local", "local", "local", "cross", "local", "cross", "global", "global")
SMA_BLOCKS = (3, 7)
HEAD_TAPS = (1, 3, 5, 7)  # tokens after these blocks feed the depth head
# Streaming: a cross-frame attention after these blocks (the cross-view ones), fed by the
# tokens the previous frame had after block CACHE_AFTER.
CROSS_FRAME_AFTER = (3, 5)
CACHE_AFTER = 3
MOTION_SCALE = (0.2, 0.2, 0.2, 10.0)  # metres / 5 m, seconds / 0.1 s

POS_OCTAVES = 4   # φ_pos: sin/cos(2^k π u), sin/cos(2^k π v), k < 4 -> 16 features
DEP_FREQS = (0.5, 1.0, 2.0, 4.0)  # φ_dep: [log d, sin/cos(f log d)] -> 9 features
AGE_SCALE = 10.0  # an anchor's age in seconds -> in frames of a 10 Hz rig


class ErpeMLP(nn.Module):
    """MLP_ray: Fourier(θ, φ) [V, N, 24] -> erpe [V, N, C]. Exported separately."""

    def __init__(self, fdim=FOURIER_DIM, c=WIDTH):
        super().__init__()
        self.fc1 = nn.Linear(fdim, c)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(c, c)

    def forward(self, fourier):
        return self.fc2(self.act(self.fc1(fourier)))


def _ring_neighbours(t):
    """concat(roll(t, +1), t, roll(t, -1)) over cameras, joined along tokens.

    roll(t, +1)[i] = t[i-1]. Written with constant-index Slices + Concat (what
    torch.roll exports to anyway) so V stays symbolic."""
    prev = torch.cat([t[-1:], t[:-1]], dim=0)
    nxt = torch.cat([t[1:], t[:1]], dim=0)
    return torch.cat([prev, t, nxt], dim=1)


class Attention(nn.Module):
    def __init__(self, c=WIDTH, heads=HEADS):
        super().__init__()
        self.c, self.h, self.d = c, heads, c // heads
        self.qkv = nn.Linear(c, 3 * c)
        self.proj = nn.Linear(c, c)
        self.scale = 1.0 / math.sqrt(self.d)

    def forward(self, x, mode, key_bias=None):
        c, h, d = self.c, self.h, self.d
        qkv = self.qkv(x)  # [V, N, 3C]
        q = qkv[..., :c] * self.scale
        k = qkv[..., c:2 * c]
        v = qkv[..., 2 * c:]
        if mode == "global":
            q = q.reshape(1, -1, c)
            k = k.reshape(1, -1, c)
            v = v.reshape(1, -1, c)
            lq = lk = -1
        elif mode == "cross":
            k = _ring_neighbours(k)
            v = _ring_neighbours(v)
            lq, lk = N_TOK, 3 * N_TOK
        else:
            lq = lk = N_TOK
        if mode == "global":
            q = q.reshape(1, lq, h, d).transpose(1, 2)
            k = k.reshape(1, lk, h, d).permute(0, 2, 3, 1)
            v = v.reshape(1, lk, h, d).transpose(1, 2)
        else:
            q = q.reshape(-1, lq, h, d).transpose(1, 2)       # [B, h, Lq, d]
            k = k.reshape(-1, lk, h, d).permute(0, 2, 3, 1)   # [B, h, d, Lk]
            v = v.reshape(-1, lk, h, d).transpose(1, 2)       # [B, h, Lk, d]
        s = torch.matmul(q, k)
        if key_bias is not None and mode != "local":
            s = s + key_bias[mode]
        a = torch.softmax(s, dim=-1)
        o = torch.matmul(a, v).transpose(1, 2).reshape(-1, N_TOK, c)  # back to [V, N, C]
        return self.proj(o)


class Block(nn.Module):
    def __init__(self, mode, c=WIDTH, heads=HEADS, mlp_ratio=4):
        super().__init__()
        self.mode = mode
        self.norm1 = nn.LayerNorm(c)
        self.attn = Attention(c, heads)
        self.norm2 = nn.LayerNorm(c)
        self.mlp = nn.Sequential(nn.Linear(c, mlp_ratio * c), nn.GELU(), nn.Linear(mlp_ratio * c, c))

    def forward(self, x, key_bias=None):
        x = x + self.attn(self.norm1(x), self.mode, key_bias)
        return x + self.mlp(self.norm2(x))


def camera_key_bias(camera_valid):
    """Key biases of cross-view and global attention from camera_valid [V]: 0 on the
    tokens of a valid camera, -1e4 on those of a masked one (finite, as the SMA mask, so a
    query with every key masked still has a defined softmax)."""
    tok = (camera_valid.reshape(-1, 1) - 1.0) * 1e4 * torch.ones(1, N_TOK)  # [V, N]
    return {
        "cross": _ring_neighbours(tok).reshape(-1, 1, 1, 3 * N_TOK),  # [V, 1, 1, 3N]
        "global": tok.reshape(1, 1, 1, -1),  # [1, 1, 1, V*N]
    }


class SMA(nn.Module):
    """Sparse Metric Anchoring (paper eq. 7-10): dense tokens query the camera's anchors."""

    def __init__(self, c=WIDTH, heads=HEADS, sigma0=0.15, anchor_age=False):
        super().__init__()
        self.c, self.h, self.d = c, heads, c // heads
        self.pos = nn.Linear(4 * POS_OCTAVES, c // 4)
        self.dep = nn.Linear(1 + 2 * len(DEP_FREQS), c // 2)
        # The age of the sweep an anchor came from (seconds; 0 for the current one), so that
        # the block can weigh an older point, which may have moved since, below a fresh
        # one: it moves the anchor's depth code along one learned direction (`age_w`), and
        # lowers its attention logit by `age_bias` per frame of age (shift-invariant: it
        # only ranks anchors of different ages, so a camera whose anchors all come from one
        # past sweep is attended to as before). Zero at the start: a network warm-started
        # from one without them is unchanged.
        self.age_w = nn.Parameter(torch.zeros(c // 2)) if anchor_age else None
        self.age_bias = nn.Parameter(torch.zeros(())) if anchor_age else None
        self.vis = nn.Linear(c, c // 4)
        self.fuse = nn.Sequential(nn.Linear(c, c), nn.GELU(), nn.Linear(c, c))
        self.norm_x = nn.LayerNorm(c)
        self.q = nn.Linear(c, c)
        self.kv = nn.Linear(c, 2 * c)
        self.o = nn.Linear(c, c)
        self.log_sigma = nn.Parameter(torch.tensor(math.log(sigma0)))
        self.scale = 1.0 / math.sqrt(self.d)
        n = torch.arange(N_TOK)
        col = (n % COLS).float()
        row = (n // COLS).float()
        self.register_buffer("tok_col", col.view(1, 1, N_TOK), persistent=False)
        self.register_buffer("tok_row", row.view(1, 1, N_TOK), persistent=False)
        self.register_buffer("pc_x", ((col + 0.5) / COLS).view(1, N_TOK, 1), persistent=False)
        self.register_buffer("pc_y", ((row + 0.5) / ROWS).view(1, N_TOK, 1), persistent=False)
        self.register_buffer("pos_freq", (math.pi * 2.0 ** torch.arange(POS_OCTAVES).float()).view(1, 1, -1),
                             persistent=False)
        self.register_buffer("dep_freq", torch.tensor(DEP_FREQS).view(1, 1, -1), persistent=False)

    def inv_sigma2(self):
        ls = self.log_sigma.clamp(math.log(0.03), math.log(2.0))
        return torch.exp(-2.0 * ls)

    def forward(self, x, anchors, mask, age=None):
        c, h, d = self.c, self.h, self.d
        u = anchors[..., 0:1]  # [V, A, 1]
        v = anchors[..., 1:2]
        dep = anchors[..., 2:3]
        # Bilinear sampling of the (normalized) token map at (u, v) as a MatMul with tent
        # weights; clamping the continuous coordinate gives border-replicate behaviour and
        # weights that sum to exactly 1. relu(1-|t|) = min(relu(1-t), relu(1+t)).
        xs = torch.clamp(u * COLS - 0.5, 0.0, COLS - 1.0) - self.tok_col  # [V, A, N]
        ys = torch.clamp(v * ROWS - 0.5, 0.0, ROWS - 1.0) - self.tok_row
        wx = torch.minimum(F.relu(1.0 - xs), F.relu(1.0 + xs))
        wy = torch.minimum(F.relu(1.0 - ys), F.relu(1.0 + ys))
        xn = self.norm_x(x)
        sampled = torch.matmul(wx * wy, xn)  # [V, A, C]
        pu = u * self.pos_freq
        pv = v * self.pos_freq
        pos_f = torch.cat([torch.sin(pu), torch.cos(pu), torch.sin(pv), torch.cos(pv)], dim=-1)
        ld = torch.log(torch.clamp(dep, min=DEPTH_MIN))
        lf = ld * self.dep_freq
        dep_f = torch.cat([ld, torch.sin(lf), torch.cos(lf)], dim=-1)
        dep_code = self.dep(dep_f)
        if self.age_w is not None and age is not None:
            dep_code = dep_code + (age * AGE_SCALE).unsqueeze(-1) * self.age_w  # [V, A, c/2]
        a = torch.cat([self.pos(pos_f), dep_code, self.vis(sampled)], dim=-1)
        a = self.fuse(a)  # [V, A, C]
        kv = self.kv(a)
        k = kv[..., :c].reshape(-1, ANCHORS, h, d).permute(0, 2, 3, 1)  # [V, h, d, A]
        val = kv[..., c:].reshape(-1, ANCHORS, h, d).transpose(1, 2)    # [V, h, A, d]
        q = (self.q(xn) * self.scale).reshape(-1, N_TOK, h, d).transpose(1, 2)  # [V, h, N, d]
        # Spatial decay bias between patch centres and anchors, and the finite mask bias.
        ua = u.transpose(1, 2)  # [V, 1, A]
        va = v.transpose(1, 2)
        dx = self.pc_x - ua
        dy = self.pc_y - va
        dist2 = dx * dx + dy * dy  # [V, N, A]
        m = (mask - 1.0) * 1e4  # [V, A]: 0 valid, -1e4 invalid
        if self.age_bias is not None and age is not None:
            m = m - (age * AGE_SCALE) * self.age_bias
        bias = (m.unsqueeze(1) - dist2 * self.inv_sigma2()).unsqueeze(1)  # [V, 1, N, A]
        att = torch.softmax(torch.matmul(q, k) + bias, dim=-1)
        o = torch.matmul(att, val).transpose(1, 2).reshape(-1, N_TOK, c)
        gate = torch.amax(mask, dim=1, keepdim=True).unsqueeze(-1)  # [V, 1, 1]: any valid anchor
        return self.o(o) * gate


class PastEncoding(nn.Module):
    """The pose-aware position of the cached tokens: MLP(Fourier of their rays rotated into
    the current ego frame) + MLP(ego translation, time gap). The ray MLP starts as a copy
    of MLP_ray (warm start), the motion MLP at zero."""

    def __init__(self, fdim=FOURIER_DIM, c=WIDTH):
        super().__init__()
        self.ray = ErpeMLP(fdim, c)
        self.motion = nn.Sequential(nn.Linear(4, c), nn.GELU(), nn.Linear(c, c))
        self.register_buffer("motion_scale", torch.tensor(MOTION_SCALE).view(1, 4), persistent=False)

    def forward(self, past_fourier, past_motion):
        m = self.motion(past_motion * self.motion_scale)  # [1, C]
        return self.ray(past_fourier) + m.unsqueeze(1)     # [V, N, C]


class CrossFrame(nn.Module):
    """Camera v's tokens (queries) attend to camera v's cached tokens of the previous frame
    (keys/values, with their pose-aware encoding); the update is gated by past_valid and
    starts at zero (the output projection is zero-initialized)."""

    def __init__(self, c=WIDTH, heads=HEADS):
        super().__init__()
        self.c, self.h, self.d = c, heads, c // heads
        self.norm_q = nn.LayerNorm(c)
        self.norm_kv = nn.LayerNorm(c)
        self.q = nn.Linear(c, c)
        self.kv = nn.Linear(c, 2 * c)
        self.o = nn.Linear(c, c)
        self.scale = 1.0 / math.sqrt(self.d)

    def reset_output(self):
        nn.init.zeros_(self.o.weight)
        nn.init.zeros_(self.o.bias)

    def forward(self, x, past, gate):
        c, h, d = self.c, self.h, self.d
        q = (self.q(self.norm_q(x)) * self.scale).reshape(-1, N_TOK, h, d).transpose(1, 2)
        kv = self.kv(self.norm_kv(past))
        k = kv[..., :c].reshape(-1, N_TOK, h, d).permute(0, 2, 3, 1)  # [V, h, d, N]
        v = kv[..., c:].reshape(-1, N_TOK, h, d).transpose(1, 2)      # [V, h, N, d]
        a = torch.softmax(torch.matmul(q, k), dim=-1)
        o = torch.matmul(a, v).transpose(1, 2).reshape(-1, N_TOK, c)
        return self.o(o) * gate


def conv(cin, cout, k, s=1, p=0):
    return nn.Conv2d(cin, cout, k, stride=s, padding=p)


class SepConv3(nn.Module):
    """3x3 conv as depthwise 3x3 + pointwise 1x1 (keeps the 6-camera budget under 3 GFLOP)."""

    def __init__(self, c):
        super().__init__()
        self.dw = nn.Conv2d(c, c, 3, padding=1, groups=c)
        self.pw = nn.Conv2d(c, c, 1)

    def forward(self, x):
        return self.pw(self.dw(x))


PRIOR_SIGMA = 0.3  # tokens (~5 px)
Q_COLS, Q_ROWS = IMG_W // 4, IMG_H // 4  # 72, 40


class AnchorPrior(nn.Module):
    """Dense anchor prior at 1/4 resolution (a nexo addition, not in the paper).

    At every 1/4-res cell, a softmax over the camera's anchors of −d²/(2σ²) (d = distance in
    token units, σ = 0.3 token ≈ 5 px; invalid anchors get the same finite −1e4 bias as SMA)
    weights the anchors' log depths: a normalized-Gaussian interpolation that degrades to the
    nearest anchor far from all anchors. One MatMul [V, 2880, A] x [V, A, 1]. Output
    [V, 2, 40, 72]: (prior log-depth − log 10)·has_any, and exp(0.1·max logit) (closeness of
    the nearest valid anchor; exactly 0 when none). The network predicts a residual on top
    of the upsampled prior (the final conv is zero-initialized). Also the exact x4 bilinear
    upsampling (border replicate) of a 1/4-res map as a fixed ConvTranspose2d — no Resize."""

    def __init__(self, log_d0):
        super().__init__()
        self.log_d0 = log_d0
        n = torch.arange(Q_COLS * Q_ROWS)
        self.register_buffer("qx", ((n % Q_COLS).float() + 0.5).view(1, -1, 1) / Q_COLS, persistent=False)
        self.register_buffer("qy", ((n // Q_COLS).float() + 0.5).view(1, -1, 1) / Q_ROWS, persistent=False)
        up = nn.ConvTranspose2d(1, 1, 8, stride=4, padding=6, bias=False)
        k1 = torch.tensor([0.125, 0.375, 0.625, 0.875, 0.875, 0.625, 0.375, 0.125])
        with torch.no_grad():
            up.weight.copy_((k1[:, None] * k1[None, :]).view(1, 1, 8, 8))
        up.weight.requires_grad_(False)
        self.up = up

    def forward(self, anchors, mask):
        u = anchors[..., 0].unsqueeze(1)  # [V, 1, A]
        v = anchors[..., 1].unsqueeze(1)
        du = (self.qx - u) * COLS  # token units
        dv = (self.qy - v) * ROWS
        m = ((mask - 1.0) * 1e4).unsqueeze(1)  # [V, 1, A]
        logit = (du * du + dv * dv) * (-0.5 / (PRIOR_SIGMA * PRIOR_SIGMA)) + m  # [V, 2880, A]
        w = torch.softmax(logit, dim=-1)
        ld = torch.log(torch.clamp(anchors[..., 2:3], min=DEPTH_MIN)) - self.log_d0  # [V, A, 1]
        gate = torch.amax(mask, dim=1, keepdim=True).unsqueeze(-1)  # [V, 1, 1]
        prior = torch.matmul(w, ld) * gate  # [V, 2880, 1]
        near = torch.exp(0.1 * torch.amax(logit, dim=-1, keepdim=True))
        return torch.cat([prior, near], dim=-1).transpose(1, 2).reshape(-1, 2, Q_ROWS, Q_COLS)

    def upsample4(self, x):
        """[V, 1, 40, 72] -> [V, 1, 160, 288] bilinear (align_corners=False, border replicate)."""
        x = torch.cat([x[:, :, :1], x, x[:, :, -1:]], dim=2)
        x = torch.cat([x[:, :, :, :1], x, x[:, :, :, -1:]], dim=3)
        return self.up(x)


class DepthHead(nn.Module):
    def __init__(self, c=WIDTH):
        super().__init__()
        self.tap_norm = nn.ModuleList([nn.LayerNorm(c) for _ in HEAD_TAPS])
        self.tap_proj = nn.ModuleList([conv(c, 64, 1) for _ in HEAD_TAPS])
        self.up8 = nn.ConvTranspose2d(64, 48, 2, stride=2)
        self.conv8 = SepConv3(48)
        self.up4 = nn.ConvTranspose2d(48, 32, 2, stride=2)
        self.skip4 = conv(32, 32, 1)
        self.prior4 = conv(2, 32, 1)
        self.conv4 = SepConv3(32)
        self.up2 = nn.ConvTranspose2d(32, 16, 2, stride=2)
        self.skip2 = conv(16, 16, 1)
        self.conv2 = conv(16, 16, 1)
        self.out = conv(16, 8, 1)
        nn.init.zeros_(self.out.weight)  # start as the anchor prior exactly (residual = 0)
        nn.init.zeros_(self.out.bias)

    def forward(self, taps, s2, s4, pf):
        f = None
        for t, norm, proj in zip(taps, self.tap_norm, self.tap_proj):
            g = norm(t).transpose(1, 2).reshape(-1, WIDTH, ROWS, COLS)
            g = proj(g)
            f = g if f is None else f + g
        f = F.relu(self.up8(F.relu(f)))
        f = F.relu(self.conv8(f))
        f = F.relu(self.up4(f) + self.skip4(s4) + self.prior4(pf))
        f = F.relu(self.conv4(f))
        f = F.relu(self.up2(f) + self.skip2(s2))
        f = F.relu(self.conv2(f))
        return F.pixel_shuffle(self.out(f), 2)  # [V, 2, 160, 288]


class SurroundNexoSmall(nn.Module):
    def __init__(self, streaming=False, camera_mask=False, anchor_age=False):
        super().__init__()
        if anchor_age and not (streaming and camera_mask):
            raise ValueError("anchor_age is format nexo-small-stream/3: streaming with the camera mask")
        self.streaming = streaming
        self.camera_mask = camera_mask
        self.anchor_age = anchor_age
        self.stem1 = conv(3, 16, 3, 2, 1)
        self.stem2 = conv(16, 32, 3, 2, 1)
        self.patch = conv(32, WIDTH, 4, 4)
        self.blocks = nn.ModuleList([Block(m) for m in SCHEDULE])
        self.sma = nn.ModuleDict({str(i): SMA(anchor_age=anchor_age) for i in SMA_BLOCKS})
        self.head = DepthHead()
        self.log_d0 = math.log(10.0)
        self.prior = AnchorPrior(self.log_d0)
        if streaming:
            self.past_enc = PastEncoding()
            self.cross_frame = nn.ModuleDict({str(i): CrossFrame() for i in CROSS_FRAME_AFTER})
        self.apply(self._init)
        if streaming:
            nn.init.zeros_(self.past_enc.motion[2].weight)
            nn.init.zeros_(self.past_enc.motion[2].bias)
            for m in self.cross_frame.values():
                m.reset_output()

    @staticmethod
    def _init(m):
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02)
            nn.init.zeros_(m.bias)

    def forward_raw(self, images, erpe, anchors, anchor_mask, past=None, camera_valid=None,
                    anchor_age=None):
        """-> log-depth [V,1,H,W] (before clamping), confidence logit [V,1,H,W] and the
        tokens to cache. `past` = (past_tokens, past_fourier, past_motion, past_valid) or
        None (a reset: no cross-frame update at all). `camera_valid` [V] or None (every
        camera's tokens visible to the others). `anchor_age` [V, A] seconds, or None (every
        anchor from the current sweep)."""
        key_bias = None if camera_valid is None else camera_key_bias(camera_valid)
        s2 = F.relu(self.stem1(images))   # [V, 16, 80, 144]
        s4 = F.relu(self.stem2(s2))       # [V, 32, 40, 72]
        x = self.patch(s4).reshape(-1, WIDTH, N_TOK).transpose(1, 2)  # [V, N, C]
        x = x + erpe
        taps = []
        cache = None
        kv_past = gate = None
        if past is not None:
            p_tok, p_four, p_mot, p_valid = past
            kv_past = p_tok + self.past_enc(p_four, p_mot)
            gate = p_valid.reshape(-1, 1, 1)
        for i, blk in enumerate(self.blocks):
            if i in SMA_BLOCKS:
                x = x + self.sma[str(i)](x, anchors, anchor_mask, anchor_age)
            x = blk(x, key_bias)
            if i == CACHE_AFTER:
                cache = x
            if kv_past is not None and i in CROSS_FRAME_AFTER:
                x = x + self.cross_frame[str(i)](x, kv_past, gate)
            if i in HEAD_TAPS:
                taps.append(x)
        pf = self.prior(anchors, anchor_mask)  # [V, 2, 40, 72]
        out = self.head(taps, s2, s4, pf)
        # log-depth = log 10 + upsampled anchor prior + the head's residual
        return out[:, 0:1] + self.prior.upsample4(pf[:, 0:1]) + self.log_d0, out[:, 1:2], cache

    def forward(self, images, erpe, anchors, anchor_mask, *rest):
        """The exported signature: the past inputs follow for a streaming network, then
        camera_valid for a network with the camera mask, then anchor_age for one with it."""
        rest = list(rest)
        anchor_age = rest.pop() if self.anchor_age else None
        with_mask = self.camera_mask and len(rest) == (5 if self.streaming else 1)
        camera_valid = rest.pop() if with_mask else None
        past = tuple(rest) if rest and rest[0] is not None else None
        logd, c, cache = self.forward_raw(images, erpe, anchors, anchor_mask, past, camera_valid,
                                          anchor_age)
        depth = torch.exp(torch.clamp(logd, math.log(DEPTH_MIN), math.log(DEPTH_MAX)))
        conf = 1.0 + torch.exp(torch.clamp(c, -10.0, 10.0))
        if self.streaming:
            return depth, conf, cache
        return depth, conf


class Full(nn.Module):
    """ERPE MLP + network, for training (fourier features in, depth out)."""

    def __init__(self, streaming=False, camera_mask=False, anchor_age=False):
        super().__init__()
        self.erpe = ErpeMLP()
        self.net = SurroundNexoSmall(streaming, camera_mask, anchor_age)

    def warm_start(self, state):
        """Loads a single-frame checkpoint into a streaming model: every shared weight, the
        past's ray MLP as a copy of MLP_ray; the cross-frame updates stay at zero."""
        missing, unexpected = self.load_state_dict(state, strict=False)
        new = ("net.past_enc.", "net.cross_frame.")
        if unexpected or any(not (k.startswith(new) or k.endswith((".age_w", ".age_bias"))) for k in missing):
            raise ValueError(f"checkpoint does not fit: missing {missing}, unexpected {unexpected}")
        if self.net.streaming and any(k.startswith("net.past_enc.ray.") for k in missing):
            self.net.past_enc.ray.load_state_dict(self.erpe.state_dict())

    def forward_raw(self, images, fourier, anchors, mask, past=None, camera_valid=None, anchor_age=None):
        return self.net.forward_raw(images, self.erpe(fourier), anchors, mask, past, camera_valid,
                                    anchor_age)

    def forward(self, images, fourier, anchors, mask, *rest):
        return self.net(images, self.erpe(fourier), anchors, mask, *rest)
