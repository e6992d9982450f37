//! The AVX2+FMA version of the blocked attention loop (see the parent module).

use super::*;
use std::arch::x86_64::*;

/// exp of 8 lanes (Cephes polynomial; exactly 0 below ln(FLT_MIN)).
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(super) fn exp8(x: __m256) -> __m256 {
    let keep = _mm256_cmp_ps::<_CMP_GE_OQ>(x, _mm256_set1_ps(EXP_LO));
    let x = _mm256_min_ps(
        _mm256_max_ps(x, _mm256_set1_ps(EXP_LO)),
        _mm256_set1_ps(EXP_HI),
    );
    let fx = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm256_mul_ps(
        x,
        _mm256_set1_ps(LOG2E),
    ));
    let r = _mm256_fnmadd_ps(fx, _mm256_set1_ps(LN2_HI), x);
    let r = _mm256_fnmadd_ps(fx, _mm256_set1_ps(LN2_LO), r);
    let r2 = _mm256_mul_ps(r, r);
    let mut y = _mm256_set1_ps(P0);
    y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(P1));
    y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(P2));
    y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(P3));
    y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(P4));
    y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(P5));
    y = _mm256_fmadd_ps(y, r2, _mm256_add_ps(r, _mm256_set1_ps(1.0)));
    let e = _mm256_slli_epi32::<23>(_mm256_add_epi32(
        _mm256_cvtps_epi32(fx),
        _mm256_set1_epi32(127),
    ));
    _mm256_and_ps(_mm256_mul_ps(y, _mm256_castsi256_ps(e)), keep)
}

/// Horizontal sum in a fixed order.
#[inline]
#[target_feature(enable = "avx2")]
pub(crate) fn hsum(v: __m256) -> f32 {
    let lo = _mm256_castps256_ps128(v);
    let hi = _mm256_extractf128_ps::<1>(v);
    let s = _mm_add_ps(lo, hi);
    let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    let s = _mm_add_ss(s, _mm_movehdup_ps(s));
    _mm_cvtss_f32(s)
}

#[inline]
#[target_feature(enable = "avx2,fma")]
fn hmax(v: __m256) -> f32 {
    let lo = _mm256_castps256_ps128(v);
    let hi = _mm256_extractf128_ps::<1>(v);
    let s = _mm_max_ps(lo, hi);
    let s = _mm_max_ps(s, _mm_movehl_ps(s, s));
    let s = _mm_max_ss(s, _mm_movehdup_ps(s));
    _mm_cvtss_f32(s)
}

/// S[ROWS × 16·panels] = Q[ROWS × d] · Kᵀ panels, stored with row stride BLOCK_K.
///
/// # Safety
/// AVX2+FMA present; `q` holds ROWS·d floats, `kt` panels·d·PANEL, `s` ROWS·BLOCK_K
/// with 16·panels ≤ BLOCK_K.
#[inline(never)]
#[target_feature(enable = "avx2,fma")]
unsafe fn qk(q: *const f32, kt: *const f32, d: usize, panels: usize, s: *mut f32) {
    for p in 0..panels {
        // SAFETY: pointer arithmetic stays inside the buffers described in the contract.
        unsafe {
            let b = kt.add(p * d * PANEL);
            let mut acc = [[_mm256_setzero_ps(); 2]; ROWS];
            for kk in 0..d {
                let b0 = _mm256_loadu_ps(b.add(kk * PANEL));
                let b1 = _mm256_loadu_ps(b.add(kk * PANEL + 8));
                for (r, a) in acc.iter_mut().enumerate() {
                    let x = _mm256_broadcast_ss(&*q.add(r * d + kk));
                    a[0] = _mm256_fmadd_ps(x, b0, a[0]);
                    a[1] = _mm256_fmadd_ps(x, b1, a[1]);
                }
            }
            for (r, a) in acc.iter().enumerate() {
                let dst = s.add(r * BLOCK_K + p * PANEL);
                _mm256_storeu_ps(dst, a[0]);
                _mm256_storeu_ps(dst.add(8), a[1]);
            }
        }
    }
}

/// The lanes below `n` (at most 8) as an all-ones lane mask.
#[inline]
#[target_feature(enable = "avx2")]
fn lanes_below(n: usize) -> __m256i {
    _mm256_cmpgt_epi32(
        _mm256_set1_epi32(n.min(8) as i32),
        _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
    )
}

/// Online-softmax update for one score block (see `softmax_block_scalar`): the last
/// partial chunk of a row through masked lanes, and the six rows' rescale factors in one
/// `exp8` (a scalar exp per row, or per tail element, was a dependent chain of scalar
/// multiply-adds).
///
/// # Safety
/// AVX2+FMA present; `s` holds ROWS·BLOCK_K floats; cols ≤ BLOCK_K.
#[inline(never)]
#[target_feature(enable = "avx2,fma")]
unsafe fn softmax_block(
    s: *mut f32,
    cols: usize,
    m: &mut [f32; ROWS],
    l: &mut [f32; ROWS],
) -> [f32; ROWS] {
    let full = cols / 8 * 8;
    let tail = cols - full;
    let keep = lanes_below(tail);
    let mut mn = [0f32; ROWS];
    for (r, mn) in mn.iter_mut().enumerate() {
        // SAFETY: row r spans s[r·BLOCK_K .. r·BLOCK_K + cols], inside the buffer; the masked
        // load reads the tail's lanes only.
        unsafe {
            let row = s.add(r * BLOCK_K);
            let mut vm = _mm256_set1_ps(f32::NEG_INFINITY);
            let mut j = 0;
            while j < full {
                vm = _mm256_max_ps(vm, _mm256_loadu_ps(row.add(j)));
                j += 8;
            }
            if tail > 0 {
                let x = _mm256_maskload_ps(row.add(full), keep);
                let x = _mm256_blendv_ps(vm, x, _mm256_castsi256_ps(keep));
                vm = _mm256_max_ps(vm, x);
            }
            *mn = m[r].max(hmax(vm));
        }
    }
    let mut shift = [0f32; 8];
    for r in 0..ROWS {
        shift[r] = m[r] - mn[r];
    }
    let mut alpha8 = [0f32; 8];
    // SAFETY: both arrays hold 8 floats.
    unsafe { _mm256_storeu_ps(alpha8.as_mut_ptr(), exp8(_mm256_loadu_ps(shift.as_ptr()))) };
    let mut alpha = [0f32; ROWS];
    alpha.copy_from_slice(&alpha8[..ROWS]);
    for r in 0..ROWS {
        // SAFETY: as above; the masked load and store touch the tail's lanes only.
        unsafe {
            let row = s.add(r * BLOCK_K);
            let vmn = _mm256_set1_ps(mn[r]);
            let mut vs = _mm256_setzero_ps();
            let mut j = 0;
            while j < full {
                let e = exp8(_mm256_sub_ps(_mm256_loadu_ps(row.add(j)), vmn));
                _mm256_storeu_ps(row.add(j), e);
                vs = _mm256_add_ps(vs, e);
                j += 8;
            }
            if tail > 0 {
                let x = _mm256_maskload_ps(row.add(full), keep);
                let e = _mm256_and_ps(exp8(_mm256_sub_ps(x, vmn)), _mm256_castsi256_ps(keep));
                _mm256_maskstore_ps(row.add(full), keep, e);
                vs = _mm256_add_ps(vs, e);
            }
            l[r] = l[r] * alpha[r] + hsum(vs);
            m[r] = mn[r];
        }
    }
    alpha
}

/// O[ROWS × dv] = O·alpha + P[ROWS × cols] · V[cols × dv] (dv a multiple of 8).
///
/// # Safety
/// AVX2+FMA present; `p` holds ROWS·BLOCK_K floats, `v` cols·dv, `o` ROWS·dv.
#[inline(never)]
#[target_feature(enable = "avx2,fma")]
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
        // SAFETY: columns e0..e0+16 of o and v are inside their buffers (e0 + 16 ≤ dv).
        unsafe {
            let mut acc = [[_mm256_setzero_ps(); 2]; ROWS];
            for (r, a) in acc.iter_mut().enumerate() {
                let al = _mm256_set1_ps(alpha[r]);
                a[0] = _mm256_mul_ps(_mm256_loadu_ps(o.add(r * dv + e0)), al);
                a[1] = _mm256_mul_ps(_mm256_loadu_ps(o.add(r * dv + e0 + 8)), al);
            }
            for j in 0..cols {
                let v0 = _mm256_loadu_ps(v.add(j * dv + e0));
                let v1 = _mm256_loadu_ps(v.add(j * dv + e0 + 8));
                for (r, a) in acc.iter_mut().enumerate() {
                    let x = _mm256_broadcast_ss(&*p.add(r * BLOCK_K + j));
                    a[0] = _mm256_fmadd_ps(x, v0, a[0]);
                    a[1] = _mm256_fmadd_ps(x, v1, a[1]);
                }
            }
            for (r, a) in acc.iter().enumerate() {
                _mm256_storeu_ps(o.add(r * dv + e0), a[0]);
                _mm256_storeu_ps(o.add(r * dv + e0 + 8), a[1]);
            }
        }
        e0 += 16;
    }
    if e0 < dv {
        // SAFETY: dv is a multiple of 8, so columns e0..e0+8 are inside the buffers.
        unsafe {
            let mut acc = [_mm256_setzero_ps(); ROWS];
            for (r, a) in acc.iter_mut().enumerate() {
                *a = _mm256_mul_ps(
                    _mm256_loadu_ps(o.add(r * dv + e0)),
                    _mm256_set1_ps(alpha[r]),
                );
            }
            for j in 0..cols {
                let v0 = _mm256_loadu_ps(v.add(j * dv + e0));
                for (r, a) in acc.iter_mut().enumerate() {
                    let x = _mm256_broadcast_ss(&*p.add(r * BLOCK_K + j));
                    *a = _mm256_fmadd_ps(x, v0, *a);
                }
            }
            for (r, a) in acc.iter().enumerate() {
                _mm256_storeu_ps(o.add(r * dv + e0), *a);
            }
        }
    }
}

/// S[ROWS × 16·panels] from the integer buffers (see the `int8` module): per group of four
/// k, `vpmaddubsw` ((q + 128) × k pairs: at most 255·63·2, exact in i16) then `vpmaddwd`
/// against ones into i32; `− 128·Σk`, then `(f32(acc) · sq) · sk`; one panel (two
/// registers per row) at a time, stored with row stride BLOCK_K.
///
/// # Safety
/// AVX2 present; `qq` holds ROWS·4·groups bytes, `kq` panels·groups·64, `ks` and `kc`
/// 16·panels values, `s` ROWS·BLOCK_K floats with 16·panels ≤ BLOCK_K.
#[inline(never)]
#[target_feature(enable = "avx2,fma")]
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
    let gb = groups * int8::GROUP;
    let ones = _mm256_set1_epi16(1);
    for p in 0..panels {
        // SAFETY: panel p exists; rows and columns stay inside qq, s, ks and kc as described
        // in the contract.
        unsafe {
            let bp = kq.add(p * gb * PANEL);
            let mut acc = [[_mm256_setzero_si256(); 2]; ROWS];
            for g in 0..groups {
                let b0 = _mm256_loadu_si256(bp.add(g * 64) as *const _);
                let b1 = _mm256_loadu_si256(bp.add(g * 64 + 32) as *const _);
                for (r, a) in acc.iter_mut().enumerate() {
                    let x = _mm256_set1_epi32(std::ptr::read_unaligned(
                        qq.add(r * gb + g * int8::GROUP) as *const i32,
                    ));
                    let p0 = _mm256_madd_epi16(_mm256_maddubs_epi16(x, b0), ones);
                    let p1 = _mm256_madd_epi16(_mm256_maddubs_epi16(x, b1), ones);
                    a[0] = _mm256_add_epi32(a[0], p0);
                    a[1] = _mm256_add_epi32(a[1], p1);
                }
            }
            let c = p * PANEL;
            let corr0 = _mm256_loadu_si256(kc.add(c) as *const _);
            let corr1 = _mm256_loadu_si256(kc.add(c + 8) as *const _);
            let sc0 = _mm256_loadu_ps(ks.add(c));
            let sc1 = _mm256_loadu_ps(ks.add(c + 8));
            for (r, a) in acc.iter().enumerate() {
                let q = _mm256_set1_ps(qs[r]);
                let y0 = _mm256_cvtepi32_ps(_mm256_sub_epi32(a[0], corr0));
                let y1 = _mm256_cvtepi32_ps(_mm256_sub_epi32(a[1], corr1));
                _mm256_storeu_ps(
                    s.add(r * BLOCK_K + c),
                    _mm256_mul_ps(_mm256_mul_ps(y0, q), sc0),
                );
                _mm256_storeu_ps(
                    s.add(r * BLOCK_K + c + 8),
                    _mm256_mul_ps(_mm256_mul_ps(y1, q), sc1),
                );
            }
        }
    }
}

/// The blocked loop over query rows and key blocks.
///
/// # Safety
/// AVX2+FMA present; K and V packed into `s` for `lk` keys; dv a multiple of 8; the
/// views in bounds and the scratch fitting (checked by `attention`).
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn run(
    q: &Mat<'_>,
    bias: Option<&Mat<'_>>,
    out: &mut MatMut<'_>,
    s: &mut AttentionScratch,
    lk: usize,
) {
    blocked_loop!(q, bias, out, s, lk, f32)
}

/// The blocked loop with integer scores.
///
/// # Safety
/// As [`run`], with the scratch holding the integer buffers, K packed into them.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn run_i8(
    q: &Mat<'_>,
    bias: Option<&Mat<'_>>,
    out: &mut MatMut<'_>,
    s: &mut AttentionScratch,
    lk: usize,
) {
    blocked_loop!(q, bias, out, s, lk, int8)
}
