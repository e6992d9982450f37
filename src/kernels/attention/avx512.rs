//! The AVX-512 version of the blocked attention loop: the same blocks, packing and order of
//! summation as the AVX2 version (see the parent module), 16 lanes wide. QKᵀ takes two
//! 16-key panels per register tile (6 rows × 32 keys), the softmax 16 scores at a time,
//! PV 32 value columns at a time. Scores have the same bits as on the AVX2 path (the same
//! fused multiply-adds over d in the same order); the row sums are reduced in another
//! order, so outputs differ from the AVX2 path by rounding only.

use super::*;
use std::arch::x86_64::*;

/// exp of 16 lanes: the AVX2 `exp8` polynomial, exactly 0 below ln(FLT_MIN) (and for NaN).
#[inline]
#[target_feature(enable = "avx512f")]
fn exp16(x: __m512) -> __m512 {
    let keep = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(x, _mm512_set1_ps(EXP_LO));
    let x = _mm512_min_ps(
        _mm512_max_ps(x, _mm512_set1_ps(EXP_LO)),
        _mm512_set1_ps(EXP_HI),
    );
    let fx = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
        _mm512_mul_ps(x, _mm512_set1_ps(LOG2E)),
    );
    let r = _mm512_fnmadd_ps(fx, _mm512_set1_ps(LN2_HI), x);
    let r = _mm512_fnmadd_ps(fx, _mm512_set1_ps(LN2_LO), r);
    let r2 = _mm512_mul_ps(r, r);
    let mut y = _mm512_set1_ps(P0);
    y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(P1));
    y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(P2));
    y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(P3));
    y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(P4));
    y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(P5));
    y = _mm512_fmadd_ps(y, r2, _mm512_add_ps(r, _mm512_set1_ps(1.0)));
    let e = _mm512_slli_epi32::<23>(_mm512_add_epi32(
        _mm512_cvtps_epi32(fx),
        _mm512_set1_epi32(127),
    ));
    _mm512_maskz_mul_ps(keep, y, _mm512_castsi512_ps(e))
}

/// S[ROWS × 16·panels] = Q[ROWS × d] · Kᵀ panels, two panels per register tile (a last odd
/// panel with one register per row), stored with row stride BLOCK_K.
///
/// # Safety
/// AVX-512F present; `q` holds ROWS·d floats, `kt` panels·d·PANEL, `s` ROWS·BLOCK_K with
/// 16·panels ≤ BLOCK_K.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn qk(q: *const f32, kt: *const f32, d: usize, panels: usize, s: *mut f32) {
    let mut p = 0;
    while p + 2 <= panels {
        // SAFETY: panels p and p+1 exist (p + 2 ≤ panels); rows and columns stay inside q
        // and s as described in the contract.
        unsafe {
            let b0p = kt.add(p * d * PANEL);
            let b1p = kt.add((p + 1) * d * PANEL);
            let mut acc = [[_mm512_setzero_ps(); 2]; ROWS];
            for kk in 0..d {
                let b0 = _mm512_loadu_ps(b0p.add(kk * PANEL));
                let b1 = _mm512_loadu_ps(b1p.add(kk * PANEL));
                for (r, a) in acc.iter_mut().enumerate() {
                    let x = _mm512_set1_ps(*q.add(r * d + kk));
                    a[0] = _mm512_fmadd_ps(x, b0, a[0]);
                    a[1] = _mm512_fmadd_ps(x, b1, a[1]);
                }
            }
            for (r, a) in acc.iter().enumerate() {
                let dst = s.add(r * BLOCK_K + p * PANEL);
                _mm512_storeu_ps(dst, a[0]);
                _mm512_storeu_ps(dst.add(PANEL), a[1]);
            }
        }
        p += 2;
    }
    if p < panels {
        // SAFETY: panel p exists (p < panels).
        unsafe {
            let bp = kt.add(p * d * PANEL);
            let mut acc = [_mm512_setzero_ps(); ROWS];
            for kk in 0..d {
                let b = _mm512_loadu_ps(bp.add(kk * PANEL));
                for (r, a) in acc.iter_mut().enumerate() {
                    *a = _mm512_fmadd_ps(_mm512_set1_ps(*q.add(r * d + kk)), b, *a);
                }
            }
            for (r, a) in acc.iter().enumerate() {
                _mm512_storeu_ps(s.add(r * BLOCK_K + p * PANEL), *a);
            }
        }
    }
}

/// Online-softmax update for one score block (see `softmax_block_scalar`), 16 lanes.
///
/// # Safety
/// AVX-512F present; `s` holds ROWS·BLOCK_K floats; cols ≤ BLOCK_K.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn softmax_block(
    s: *mut f32,
    cols: usize,
    m: &mut [f32; ROWS],
    l: &mut [f32; ROWS],
) -> [f32; ROWS] {
    let mut alpha = [0f32; ROWS];
    let full = cols / 16 * 16;
    for r in 0..ROWS {
        // SAFETY: row r spans s[r·BLOCK_K .. r·BLOCK_K + cols], inside the buffer.
        unsafe {
            let row = s.add(r * BLOCK_K);
            let mut vm = _mm512_set1_ps(f32::NEG_INFINITY);
            let mut j = 0;
            while j < full {
                vm = _mm512_max_ps(vm, _mm512_loadu_ps(row.add(j)));
                j += 16;
            }
            let mut bm = _mm512_reduce_max_ps(vm);
            for j in full..cols {
                bm = bm.max(*row.add(j));
            }
            let mn = m[r].max(bm);
            alpha[r] = exp_scalar(m[r] - mn);
            let vmn = _mm512_set1_ps(mn);
            let mut vs = _mm512_setzero_ps();
            let mut j = 0;
            while j < full {
                let e = exp16(_mm512_sub_ps(_mm512_loadu_ps(row.add(j)), vmn));
                _mm512_storeu_ps(row.add(j), e);
                vs = _mm512_add_ps(vs, e);
                j += 16;
            }
            let mut sum = _mm512_reduce_add_ps(vs);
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

/// O[ROWS × dv] = O·alpha + P[ROWS × cols] · V[cols × dv] (dv a multiple of 16).
///
/// # Safety
/// AVX-512F present; `p` holds ROWS·BLOCK_K floats, `v` cols·dv, `o` ROWS·dv.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn pv(
    p: *const f32,
    v: *const f32,
    cols: usize,
    dv: usize,
    o: *mut f32,
    alpha: &[f32; ROWS],
) {
    let mut e0 = 0;
    while e0 + 32 <= dv {
        // SAFETY: columns e0..e0+32 of o and v are inside their buffers (e0 + 32 ≤ dv).
        unsafe {
            let mut acc = [[_mm512_setzero_ps(); 2]; ROWS];
            for (r, a) in acc.iter_mut().enumerate() {
                let al = _mm512_set1_ps(alpha[r]);
                a[0] = _mm512_mul_ps(_mm512_loadu_ps(o.add(r * dv + e0)), al);
                a[1] = _mm512_mul_ps(_mm512_loadu_ps(o.add(r * dv + e0 + 16)), al);
            }
            for j in 0..cols {
                let v0 = _mm512_loadu_ps(v.add(j * dv + e0));
                let v1 = _mm512_loadu_ps(v.add(j * dv + e0 + 16));
                for (r, a) in acc.iter_mut().enumerate() {
                    let x = _mm512_set1_ps(*p.add(r * BLOCK_K + j));
                    a[0] = _mm512_fmadd_ps(x, v0, a[0]);
                    a[1] = _mm512_fmadd_ps(x, v1, a[1]);
                }
            }
            for (r, a) in acc.iter().enumerate() {
                _mm512_storeu_ps(o.add(r * dv + e0), a[0]);
                _mm512_storeu_ps(o.add(r * dv + e0 + 16), a[1]);
            }
        }
        e0 += 32;
    }
    if e0 < dv {
        // SAFETY: dv is a multiple of 16, so columns e0..e0+16 are inside the buffers.
        unsafe {
            let mut acc = [_mm512_setzero_ps(); ROWS];
            for (r, a) in acc.iter_mut().enumerate() {
                *a = _mm512_mul_ps(
                    _mm512_loadu_ps(o.add(r * dv + e0)),
                    _mm512_set1_ps(alpha[r]),
                );
            }
            for j in 0..cols {
                let v0 = _mm512_loadu_ps(v.add(j * dv + e0));
                for (r, a) in acc.iter_mut().enumerate() {
                    *a = _mm512_fmadd_ps(_mm512_set1_ps(*p.add(r * BLOCK_K + j)), v0, *a);
                }
            }
            for (r, a) in acc.iter().enumerate() {
                _mm512_storeu_ps(o.add(r * dv + e0), *a);
            }
        }
    }
}

/// The blocked loop over query rows and key blocks.
///
/// # Safety
/// AVX-512F present; K and V packed into `s` for `lk` keys; dv a multiple of 16; the views
/// in bounds and the scratch fitting (checked by `attention`).
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn run(
    q: &Mat<'_>,
    bias: Option<&Mat<'_>>,
    out: &mut MatMut<'_>,
    s: &mut AttentionScratch,
    lk: usize,
) {
    blocked_loop!(q, bias, out, s, lk)
}
