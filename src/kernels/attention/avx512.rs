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

/// Scores of one register tile from the integer buffers (see the `int8` module): ROWS rows
/// × two panels from panel p (one when `TWO` is false). `Σ (q + 128)·k` by `vpdpbusd`,
/// `− 128·Σk`, then `(f32(acc) · sq) · sk`, stored with row stride BLOCK_K.
///
/// # Safety
/// AVX-512F and VNNI present; `qq` holds ROWS·4·groups bytes, panel p (and p + 1) exists
/// in `kq` (groups·64 bytes each) with its scales and corrections in `ks` and `kc`, and
/// `s` holds ROWS·BLOCK_K floats with (p + 1 + TWO)·16 ≤ BLOCK_K.
#[inline]
#[target_feature(enable = "avx512f,avx512vnni")]
#[allow(clippy::too_many_arguments)]
unsafe fn qk_i8_tile<const TWO: bool>(
    qq: *const u8,
    qs: &[f32; ROWS],
    kq: *const i8,
    ks: *const f32,
    kc: *const i32,
    groups: usize,
    p: usize,
    s: *mut f32,
) {
    let gb = groups * int8::GROUP;
    // SAFETY: every pointer stays inside the buffers of the contract.
    unsafe {
        let b0p = kq.add(p * gb * PANEL);
        let b1p = if TWO { b0p.add(gb * PANEL) } else { b0p };
        let mut acc = [[_mm512_setzero_si512(); 2]; ROWS];
        for g in 0..groups {
            let b0 = _mm512_loadu_si512(b0p.add(g * 64) as *const _);
            let b1 = _mm512_loadu_si512(b1p.add(g * 64) as *const _);
            for (r, a) in acc.iter_mut().enumerate() {
                let x = _mm512_set1_epi32(std::ptr::read_unaligned(
                    qq.add(r * gb + g * int8::GROUP) as *const i32,
                ));
                a[0] = _mm512_dpbusd_epi32(a[0], x, b0);
                if TWO {
                    a[1] = _mm512_dpbusd_epi32(a[1], x, b1);
                }
            }
        }
        let c = p * PANEL;
        let corr0 = _mm512_loadu_si512(kc.add(c) as *const _);
        let scale0 = _mm512_loadu_ps(ks.add(c));
        let (corr1, scale1) = if TWO {
            (
                _mm512_loadu_si512(kc.add(c + PANEL) as *const _),
                _mm512_loadu_ps(ks.add(c + PANEL)),
            )
        } else {
            (corr0, scale0)
        };
        for (r, a) in acc.iter().enumerate() {
            let q = _mm512_set1_ps(qs[r]);
            let y = _mm512_cvtepi32_ps(_mm512_sub_epi32(a[0], corr0));
            _mm512_storeu_ps(
                s.add(r * BLOCK_K + c),
                _mm512_mul_ps(_mm512_mul_ps(y, q), scale0),
            );
            if TWO {
                let y = _mm512_cvtepi32_ps(_mm512_sub_epi32(a[1], corr1));
                _mm512_storeu_ps(
                    s.add(r * BLOCK_K + c + PANEL),
                    _mm512_mul_ps(_mm512_mul_ps(y, q), scale1),
                );
            }
        }
    }
}

/// S[ROWS × 16·panels] from the integer buffers, two panels per register tile (a last odd
/// panel alone).
///
/// # Safety
/// AVX-512F and VNNI present; `qq` holds ROWS·4·groups bytes, `kq` panels·groups·64, `ks`
/// and `kc` 16·panels values, `s` ROWS·BLOCK_K floats with 16·panels ≤ BLOCK_K.
#[inline]
#[target_feature(enable = "avx512f,avx512vnni")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn qk_i8(
    qq: *const u8,
    qs: &[f32; ROWS],
    kq: *const i8,
    ks: *const f32,
    kc: *const i32,
    groups: usize,
    panels: usize,
    s: *mut f32,
) {
    let mut p = 0;
    while p + 2 <= panels {
        // SAFETY: panels p and p + 1 exist (p + 2 ≤ panels); the rest as in the contract.
        unsafe { qk_i8_tile::<true>(qq, qs, kq, ks, kc, groups, p, s) };
        p += 2;
    }
    if p < panels {
        // SAFETY: panel p exists (p < panels).
        unsafe { qk_i8_tile::<false>(qq, qs, kq, ks, kc, groups, p, s) };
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
    blocked_loop!(q, bias, out, s, lk, false)
}

/// The blocked loop with integer scores.
///
/// # Safety
/// As [`run`], with AVX-512 VNNI present and the scratch holding the integer buffers, K
/// packed into them.
#[target_feature(enable = "avx512f,avx512vnni")]
pub(super) unsafe fn run_i8(
    q: &Mat<'_>,
    bias: Option<&Mat<'_>>,
    out: &mut MatMut<'_>,
    s: &mut AttentionScratch,
    lk: usize,
) {
    blocked_loop!(q, bias, out, s, lk, true)
}
