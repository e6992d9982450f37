//! The aarch64 NEON version of the blocked attention loop: the blocks, packing and order of
//! summation of the AVX2 version (see the parent module) on 4-lane registers. QKᵀ keeps a
//! 16-key panel in four registers per row (6 rows × 16 keys: 24 accumulators of the 32
//! registers); the softmax runs 8 scores at a time as two registers and reduces their sum
//! in the AVX2 path's order; PV 16 value columns at a time, then 4. Every multiply-add is
//! fused (`fmla`), like the x86 paths, so the scores have their bits.

use super::*;
use std::arch::aarch64::*;

/// exp of 4 lanes: the AVX2 `exp8` polynomial, exactly 0 below ln(FLT_MIN) (and for NaN).
#[inline]
fn exp4(x: float32x4_t) -> float32x4_t {
    // SAFETY: NEON is part of the aarch64 baseline; these are register-only operations.
    unsafe {
        let keep = vcgeq_f32(x, vdupq_n_f32(EXP_LO));
        let x = vminq_f32(vmaxq_f32(x, vdupq_n_f32(EXP_LO)), vdupq_n_f32(EXP_HI));
        let fx = vrndnq_f32(vmulq_f32(x, vdupq_n_f32(LOG2E)));
        let r = vfmsq_f32(x, fx, vdupq_n_f32(LN2_HI));
        let r = vfmsq_f32(r, fx, vdupq_n_f32(LN2_LO));
        let r2 = vmulq_f32(r, r);
        let mut y = vdupq_n_f32(P0);
        y = vfmaq_f32(vdupq_n_f32(P1), y, r);
        y = vfmaq_f32(vdupq_n_f32(P2), y, r);
        y = vfmaq_f32(vdupq_n_f32(P3), y, r);
        y = vfmaq_f32(vdupq_n_f32(P4), y, r);
        y = vfmaq_f32(vdupq_n_f32(P5), y, r);
        y = vfmaq_f32(vaddq_f32(r, vdupq_n_f32(1.0)), y, r2);
        // fx is integral and within [-127, 128]: the conversion is exact.
        let e = vshlq_n_s32::<23>(vaddq_s32(vcvtq_s32_f32(fx), vdupq_n_s32(127)));
        let p = vmulq_f32(y, vreinterpretq_f32_s32(e));
        vreinterpretq_f32_u32(vandq_u32(vreinterpretq_u32_f32(p), keep))
    }
}

/// The sum of 8 lanes held as `lo` (0..4) and `hi` (4..8), in the AVX2 `hsum` order:
/// `(lo + hi)`, then lanes 0+2 and 1+3, then those two.
#[inline]
fn hsum8(lo: float32x4_t, hi: float32x4_t) -> f32 {
    // SAFETY: register-only NEON operations.
    unsafe {
        let s = vaddq_f32(lo, hi);
        let t = vadd_f32(vget_low_f32(s), vget_high_f32(s));
        vget_lane_f32::<0>(t) + vget_lane_f32::<1>(t)
    }
}

/// S[ROWS × 16·panels] = Q[ROWS × d] · Kᵀ panels, stored with row stride BLOCK_K.
///
/// # Safety
/// `q` holds ROWS·d floats, `kt` panels·d·PANEL, `s` ROWS·BLOCK_K with 16·panels ≤ BLOCK_K.
#[inline]
unsafe fn qk(q: *const f32, kt: *const f32, d: usize, panels: usize, s: *mut f32) {
    for p in 0..panels {
        // SAFETY: pointer arithmetic stays inside the buffers described in the contract.
        unsafe {
            let b = kt.add(p * d * PANEL);
            let mut acc = [[vdupq_n_f32(0.0); 4]; ROWS];
            for kk in 0..d {
                let bk = b.add(kk * PANEL);
                let w = [
                    vld1q_f32(bk),
                    vld1q_f32(bk.add(4)),
                    vld1q_f32(bk.add(8)),
                    vld1q_f32(bk.add(12)),
                ];
                for (r, a) in acc.iter_mut().enumerate() {
                    let x = vld1q_dup_f32(q.add(r * d + kk));
                    for (ai, wi) in a.iter_mut().zip(&w) {
                        *ai = vfmaq_f32(*ai, x, *wi);
                    }
                }
            }
            for (r, a) in acc.iter().enumerate() {
                let dst = s.add(r * BLOCK_K + p * PANEL);
                for (i, ai) in a.iter().enumerate() {
                    vst1q_f32(dst.add(4 * i), *ai);
                }
            }
        }
    }
}

/// Online-softmax update for one score block (see `softmax_block_scalar`).
///
/// # Safety
/// `s` holds ROWS·BLOCK_K floats; cols ≤ BLOCK_K.
#[inline]
unsafe fn softmax_block(
    s: *mut f32,
    cols: usize,
    m: &mut [f32; ROWS],
    l: &mut [f32; ROWS],
) -> [f32; ROWS] {
    let mut alpha = [0f32; ROWS];
    let full = cols / 8 * 8;
    for r in 0..ROWS {
        // SAFETY: row r spans s[r·BLOCK_K .. r·BLOCK_K + cols], inside the buffer.
        unsafe {
            let row = s.add(r * BLOCK_K);
            let mut vm = vdupq_n_f32(f32::NEG_INFINITY);
            let mut j = 0;
            while j < full {
                vm = vmaxq_f32(vm, vld1q_f32(row.add(j)));
                vm = vmaxq_f32(vm, vld1q_f32(row.add(j + 4)));
                j += 8;
            }
            let mut bm = vmaxvq_f32(vm);
            for j in full..cols {
                bm = bm.max(*row.add(j));
            }
            let mn = m[r].max(bm);
            alpha[r] = exp_scalar(m[r] - mn);
            let vmn = vdupq_n_f32(mn);
            let (mut lo, mut hi) = (vdupq_n_f32(0.0), vdupq_n_f32(0.0));
            let mut j = 0;
            while j < full {
                let e0 = exp4(vsubq_f32(vld1q_f32(row.add(j)), vmn));
                let e1 = exp4(vsubq_f32(vld1q_f32(row.add(j + 4)), vmn));
                vst1q_f32(row.add(j), e0);
                vst1q_f32(row.add(j + 4), e1);
                lo = vaddq_f32(lo, e0);
                hi = vaddq_f32(hi, e1);
                j += 8;
            }
            let mut sum = hsum8(lo, hi);
            for j in full..cols {
                let e = exp_scalar(*row.add(j) - mn);
                *row.add(j) = e;
                sum += e;
            }
            l[r] = l[r] * alpha[r] + sum;
            m[r] = mn;
        }
    }
    alpha
}

/// Columns e0..e0+4·W of O = O·alpha + P · V.
///
/// # Safety
/// `p` holds ROWS·BLOCK_K floats, `v` cols·dv, `o` ROWS·dv; e0 + 4·W ≤ dv.
#[inline(always)]
unsafe fn pv_cols<const W: usize>(
    p: *const f32,
    v: *const f32,
    cols: usize,
    dv: usize,
    o: *mut f32,
    alpha: &[f32; ROWS],
    e0: usize,
) {
    // SAFETY: columns e0..e0+4·W of o and v are inside their buffers (the contract).
    unsafe {
        let mut acc = [[vdupq_n_f32(0.0); W]; ROWS];
        for (r, a) in acc.iter_mut().enumerate() {
            let al = vdupq_n_f32(alpha[r]);
            for (i, ai) in a.iter_mut().enumerate() {
                *ai = vmulq_f32(vld1q_f32(o.add(r * dv + e0 + 4 * i)), al);
            }
        }
        for j in 0..cols {
            let mut vj = [vdupq_n_f32(0.0); W];
            for (i, x) in vj.iter_mut().enumerate() {
                *x = vld1q_f32(v.add(j * dv + e0 + 4 * i));
            }
            for (r, a) in acc.iter_mut().enumerate() {
                let x = vld1q_dup_f32(p.add(r * BLOCK_K + j));
                for (ai, vi) in a.iter_mut().zip(&vj) {
                    *ai = vfmaq_f32(*ai, x, *vi);
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            for (i, ai) in a.iter().enumerate() {
                vst1q_f32(o.add(r * dv + e0 + 4 * i), *ai);
            }
        }
    }
}

/// O[ROWS × dv] = O·alpha + P[ROWS × cols] · V[cols × dv] (dv a multiple of 4).
///
/// # Safety
/// `p` holds ROWS·BLOCK_K floats, `v` cols·dv, `o` ROWS·dv.
#[inline]
unsafe fn pv(
    p: *const f32,
    v: *const f32,
    cols: usize,
    dv: usize,
    o: *mut f32,
    alpha: &[f32; ROWS],
) {
    let mut e0 = 0;
    while e0 + 16 <= dv {
        // SAFETY: e0 + 16 ≤ dv.
        unsafe { pv_cols::<4>(p, v, cols, dv, o, alpha, e0) };
        e0 += 16;
    }
    while e0 < dv {
        // SAFETY: dv is a multiple of 4, so e0 + 4 ≤ dv.
        unsafe { pv_cols::<1>(p, v, cols, dv, o, alpha, e0) };
        e0 += 4;
    }
}

/// The blocked loop over query rows and key blocks.
///
/// # Safety
/// K and V packed into `s` for `lk` keys; dv a multiple of 4; the views in bounds and the
/// scratch fitting (checked by `attention`).
pub(super) unsafe fn run(
    q: &Mat<'_>,
    bias: Option<&Mat<'_>>,
    out: &mut MatMut<'_>,
    s: &mut AttentionScratch,
    lk: usize,
) {
    blocked_loop!(q, bias, out, s, lk, f32)
}
