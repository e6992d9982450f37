//! The AVX-512 version of the blocked attention loop: the same blocks, packing and order of
//! summation as the AVX2 version (see the parent module), 16 lanes wide. QKᵀ takes two
//! 16-key panels per register tile (6 rows × 32 keys), the softmax 16 scores at a time,
//! PV 32 value columns at a time. Scores have the same bits as on the AVX2 path (the same
//! fused multiply-adds over d in the same order); the row sums are reduced in another
//! order, so outputs differ from the AVX2 path by rounding only.

use super::*;
use std::arch::x86_64::*;

/// exp of 16 lanes of the softmax's arguments (every x ≤ 0, or NaN): the AVX2 `exp8`
/// polynomial, exactly 0 below ln(FLT_MIN) (and for NaN). Without `exp8`'s clamps to
/// [ln(FLT_MIN), ln(FLT_MAX)]: for x ≤ 0 the upper one changes nothing, and a lane below the
/// lower one is zeroed by the mask whatever the polynomial made of it.
#[inline]
#[target_feature(enable = "avx512f")]
fn exp16(x: __m512) -> __m512 {
    let keep = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(x, _mm512_set1_ps(EXP_LO));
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
    // y · 2^fx in one `vscalefps`: the AVX2 twin's exponent built in the integer lanes and
    // multiplied in, to the bit, for every argument ≤ 0 (the softmax's; at the top of the
    // range the two saturate differently).
    _mm512_maskz_scalef_ps(keep, y, fx)
}

/// S[ROWS × 16·panels] = Q[ROWS × d] · Kᵀ panels, two panels per register tile (a last odd
/// panel with one register per row), stored with row stride BLOCK_K.
///
/// # Safety
/// AVX-512F present; `q` holds ROWS·d floats, `kt` panels·d·PANEL, `s` ROWS·BLOCK_K with
/// 16·panels ≤ BLOCK_K.
#[inline(never)]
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
#[inline(never)]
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

/// Lanes of bf16 pairs (an `__m512i`) as the dot product's operand type: the same 512 bits.
/// A macro, so that it stays one register move inside the loops (a function with target
/// features cannot be forced inline).
macro_rules! as_bh {
    ($x:expr) => {
        std::mem::transmute::<__m512i, __m512bh>($x)
    };
}

/// The lanes below `n` (at most 16) of a 16-lane mask.
#[inline]
fn mask16(n: usize) -> __mmask16 {
    ((1u32 << n.min(16)) - 1) as __mmask16
}

/// 32 floats from `src` (the first `n` of them; zero past n, never read) rounded into 16
/// bf16 pairs, as `bfloat16::to_bf16` rounds them.
///
/// # Safety
/// AVX-512F and BF16 present; `src` valid for reads of min(n, 32) floats.
#[inline]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn pairs32(src: *const f32, n: usize) -> __m512i {
    // SAFETY: the masked loads read the first min(n, 32) floats only (masked-off lanes are
    // not accessed); the pointer of the second half is formed with wrapping arithmetic.
    unsafe {
        let lo = _mm512_maskz_loadu_ps(mask16(n), src);
        let hi = _mm512_maskz_loadu_ps(mask16(n.saturating_sub(16)), src.wrapping_add(16));
        std::mem::transmute::<__m512bh, __m512i>(_mm512_cvtne2ps_pbh(hi, lo))
    }
}

/// `bfloat16::pack_k` for a K whose rows are contiguous (`col_stride` 1): each key's dims
/// rounded 32 at a time, then written into its panel column.
///
/// # Safety
/// AVX-512F and BF16 present; `k` in bounds with `col_stride` 1; the scratch fits `k`.
#[target_feature(enable = "avx512f,avx512bf16")]
pub(super) unsafe fn pack_k_bf16(k: &Mat<'_>, b: &mut bfloat16::Bf16Scratch) {
    let (lk, d, d2) = (k.rows, k.cols, b.d2);
    let mut w = [0u32; 16];
    for key in 0..lk.div_ceil(PANEL) * PANEL {
        let (p, j) = (key / PANEL, key % PANEL);
        let mut c = 0;
        while c < d.max(1) {
            if key < lk {
                // SAFETY: row `key` of k holds d floats from this index (in bounds, columns
                // contiguous); pairs32 reads d − c of them from c.
                unsafe {
                    let row = k.data.as_ptr().add(k.offset + key * k.row_stride);
                    _mm512_storeu_si512(w.as_mut_ptr() as *mut _, pairs32(row.add(c), d - c));
                }
            } else {
                w = [0; 16];
            }
            for (i, x) in w.iter().take(d2 - c / 2).enumerate() {
                b.kt[(p * d2 + c / 2 + i) * PANEL + j] = *x;
            }
            c += 32;
        }
    }
}

/// `bfloat16::pack_v` for a V whose rows are contiguous and whose value dim is a multiple
/// of 16: each pair of keys rounded and interleaved 16 columns at a time.
///
/// # Safety
/// AVX-512F and BF16 present; `v` in bounds with `col_stride` 1 and cols a multiple of 16;
/// the scratch fits `v`.
#[target_feature(enable = "avx512f,avx512bf16")]
pub(super) unsafe fn pack_v_bf16(v: &Mat<'_>, b: &mut bfloat16::Bf16Scratch) {
    let (lk, dv) = (v.rows, v.cols);
    // SAFETY: rows below lk hold dv contiguous floats from their index (in bounds); the
    // stores write pairs jj·dv + c.. + 16 ≤ (lkp/2)·dv, inside the scratch.
    unsafe {
        let row = |j: usize, c: usize| {
            if j < lk {
                _mm512_loadu_ps(v.data.as_ptr().add(v.offset + j * v.row_stride + c))
            } else {
                _mm512_setzero_ps()
            }
        };
        for jj in 0..lk.div_ceil(PANEL) * PANEL / 2 {
            for c in (0..dv).step_by(16) {
                let even: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(row(2 * jj, c)));
                let odd: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(row(2 * jj + 1, c)));
                let w = _mm512_or_si512(
                    _mm512_cvtepu16_epi32(even),
                    _mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(odd)),
                );
                _mm512_storeu_si512(b.v.as_mut_ptr().add(jj * dv + c) as *mut _, w);
            }
        }
    }
}

/// `bfloat16::pack_q` on AVX-512: the gathered ROWS × d block rounded 32 dims at a time.
///
/// # Safety
/// AVX-512F and BF16 present; `qb` holds ROWS·d floats, the scratch's query block ROWS·d2.
#[inline]
#[target_feature(enable = "avx512f,avx512bf16")]
pub(super) unsafe fn pack_q_bf16(qb: &[f32], d: usize, b: &mut bfloat16::Bf16Scratch) {
    let d2 = b.d2;
    for r in 0..ROWS {
        let mut c = 0;
        while c < d {
            // SAFETY: row r of qb holds d floats (pairs32 reads d − c from c); the masked
            // store writes pairs c/2.. below d2 of row r of qq.
            unsafe {
                let w = pairs32(qb.as_ptr().add(r * d + c), d - c);
                _mm512_mask_storeu_epi32(
                    b.qq.as_mut_ptr().add(r * d2 + c / 2) as *mut _,
                    mask16(d2 - c / 2),
                    w,
                );
            }
            c += 32;
        }
    }
}

/// Scores of one register tile from the bf16 buffers (see the `bfloat16` module): ROWS rows ×
/// two panels from panel p (one when `TWO` is false), by `vdpbf16ps` over the pairs of
/// dims, stored with row stride BLOCK_K.
///
/// # Safety
/// AVX-512F and BF16 present; `qq` holds ROWS·d2 pairs, panel p (and p + 1) exists in `kt`
/// (d2·PANEL pairs each), `s` holds ROWS·BLOCK_K floats with (p + 1 + TWO)·16 ≤ BLOCK_K.
#[inline]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn qk_bf16_tile<const TWO: bool>(
    qq: *const u32,
    kt: *const u32,
    d2: usize,
    p: usize,
    s: *mut f32,
) {
    // SAFETY: every pointer stays inside the buffers of the contract.
    unsafe {
        let b0p = kt.add(p * d2 * PANEL);
        let b1p = if TWO { b0p.add(d2 * PANEL) } else { b0p };
        let mut acc = [[_mm512_setzero_ps(); 2]; ROWS];
        for i in 0..d2 {
            let b0 = as_bh!(_mm512_loadu_si512(b0p.add(i * PANEL) as *const _));
            let b1 = as_bh!(_mm512_loadu_si512(b1p.add(i * PANEL) as *const _));
            for (r, a) in acc.iter_mut().enumerate() {
                let x = as_bh!(_mm512_set1_epi32(*qq.add(r * d2 + i) as i32));
                a[0] = _mm512_dpbf16_ps(a[0], x, b0);
                if TWO {
                    a[1] = _mm512_dpbf16_ps(a[1], x, b1);
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            let dst = s.add(r * BLOCK_K + p * PANEL);
            _mm512_storeu_ps(dst, a[0]);
            if TWO {
                _mm512_storeu_ps(dst.add(PANEL), a[1]);
            }
        }
    }
}

/// S[ROWS × 16·panels] from the bf16 buffers, two panels per register tile (a last odd panel
/// alone).
///
/// # Safety
/// AVX-512F and BF16 present; `qq` holds ROWS·d2 pairs, `kt` panels·d2·PANEL, `s`
/// ROWS·BLOCK_K floats with 16·panels ≤ BLOCK_K.
#[inline(never)]
#[target_feature(enable = "avx512f,avx512bf16")]
pub(super) unsafe fn qk_bf16(
    qq: *const u32,
    kt: *const u32,
    d2: usize,
    panels: usize,
    s: *mut f32,
) {
    let mut p = 0;
    while p + 2 <= panels {
        // SAFETY: panels p and p + 1 exist (p + 2 ≤ panels); the rest as in the contract.
        unsafe { qk_bf16_tile::<true>(qq, kt, d2, p, s) };
        p += 2;
    }
    if p < panels {
        // SAFETY: panel p exists (p < panels).
        unsafe { qk_bf16_tile::<false>(qq, kt, d2, p, s) };
    }
}

/// O[ROWS × dv] = O·alpha + P[ROWS × cols] · V[cols × dv] from the bf16 pairs (dv a multiple
/// of 16), `vdpbf16ps` over pairs of keys.
///
/// # Safety
/// AVX-512F and BF16 present; `p` holds ROWS·P_PAIRS pairs, `v` ceil(cols/2)·dv, `o` ROWS·dv.
#[inline(never)]
#[target_feature(enable = "avx512f,avx512bf16")]
pub(super) unsafe fn pv_bf16(
    p: *const u32,
    v: *const u32,
    cols: usize,
    dv: usize,
    o: *mut f32,
    alpha: &[f32; ROWS],
) {
    let pairs = cols.div_ceil(2);
    let mut e0 = 0;
    while e0 < dv {
        let two = e0 + 32 <= dv;
        // SAFETY: columns e0..e0+16 (e0+32 when `two`) of o and v are inside their buffers
        // (dv is a multiple of 16); pairs 0..pairs of p and v exist (the contract).
        unsafe {
            let mut acc = [[_mm512_setzero_ps(); 2]; ROWS];
            for (r, a) in acc.iter_mut().enumerate() {
                let al = _mm512_set1_ps(alpha[r]);
                a[0] = _mm512_mul_ps(_mm512_loadu_ps(o.add(r * dv + e0)), al);
                if two {
                    a[1] = _mm512_mul_ps(_mm512_loadu_ps(o.add(r * dv + e0 + 16)), al);
                }
            }
            for jj in 0..pairs {
                let v0 = as_bh!(_mm512_loadu_si512(v.add(jj * dv + e0) as *const _));
                let v1 = if two {
                    as_bh!(_mm512_loadu_si512(v.add(jj * dv + e0 + 16) as *const _))
                } else {
                    v0
                };
                for (r, a) in acc.iter_mut().enumerate() {
                    let x = as_bh!(_mm512_set1_epi32(*p.add(r * bfloat16::P_PAIRS + jj) as i32));
                    a[0] = _mm512_dpbf16_ps(a[0], x, v0);
                    if two {
                        a[1] = _mm512_dpbf16_ps(a[1], x, v1);
                    }
                }
            }
            for (r, a) in acc.iter().enumerate() {
                _mm512_storeu_ps(o.add(r * dv + e0), a[0]);
                if two {
                    _mm512_storeu_ps(o.add(r * dv + e0 + 16), a[1]);
                }
            }
        }
        e0 += if two { 32 } else { 16 };
    }
}

/// The running maxima of one score block (keys 0..cols of each row of `s`) and the six
/// rows' rescale factors exp(m_old − m_new), in one `exp16` (a scalar exp per row was a
/// dependent chain of scalar multiply-adds).
///
/// # Safety
/// AVX-512F present; `s` holds ROWS·BLOCK_K floats; cols ≤ BLOCK_K.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn block_max(s: *const f32, cols: usize, m: &[f32; ROWS]) -> ([f32; ROWS], [f32; ROWS]) {
    let full = cols / 16 * 16;
    let tail = mask16(cols - full);
    let mut mn = [0f32; ROWS];
    for (r, mn) in mn.iter_mut().enumerate() {
        // SAFETY: row r spans s[r·BLOCK_K .. r·BLOCK_K + cols], inside the buffer; the masked
        // load reads the tail's lanes only.
        unsafe {
            let row = s.add(r * BLOCK_K);
            let mut vm = _mm512_set1_ps(f32::NEG_INFINITY);
            let mut j = 0;
            while j < full {
                vm = _mm512_max_ps(vm, _mm512_loadu_ps(row.add(j)));
                j += 16;
            }
            if tail != 0 {
                let x = _mm512_maskz_loadu_ps(tail, row.add(full));
                vm = _mm512_mask_max_ps(vm, tail, vm, x);
            }
            *mn = m[r].max(_mm512_reduce_max_ps(vm));
        }
    }
    let mut shift = [0f32; 16];
    for r in 0..ROWS {
        shift[r] = m[r] - mn[r];
    }
    let mut alpha16 = [0f32; 16];
    // SAFETY: both arrays hold 16 floats.
    unsafe { _mm512_storeu_ps(alpha16.as_mut_ptr(), exp16(_mm512_loadu_ps(shift.as_ptr()))) };
    let mut alpha = [0f32; ROWS];
    alpha.copy_from_slice(&alpha16[..ROWS]);
    (mn, alpha)
}

/// exp(x − max) of the lanes of `mask` of the 16 scores at `p`, zero in the others (which
/// are not read).
///
/// # Safety
/// AVX-512F present; the masked lanes of `p` readable.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn masked_exp(p: *const f32, mask: __mmask16, max: __m512) -> __m512 {
    // SAFETY: the masked load reads the lanes of `mask` only (the contract).
    let x = unsafe { _mm512_maskz_loadu_ps(mask, p) };
    _mm512_maskz_mov_ps(mask, exp16(_mm512_sub_ps(x, max)))
}

/// Online-softmax update for one score block (see `softmax_block_scalar`), 16 lanes: the
/// last partial chunk of a row through masked lanes.
///
/// # Safety
/// AVX-512F present; `s` holds ROWS·BLOCK_K floats; cols ≤ BLOCK_K.
#[inline(never)]
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn softmax_block(
    s: *mut f32,
    cols: usize,
    m: &mut [f32; ROWS],
    l: &mut [f32; ROWS],
) -> [f32; ROWS] {
    let full = cols / 16 * 16;
    let tail = mask16(cols - full);
    // SAFETY: the contract.
    let (mn, alpha) = unsafe { block_max(s, cols, m) };
    for r in 0..ROWS {
        // SAFETY: as above; the masked load and store touch the tail's lanes only.
        unsafe {
            let row = s.add(r * BLOCK_K);
            let vmn = _mm512_set1_ps(mn[r]);
            let mut vs = _mm512_setzero_ps();
            let mut j = 0;
            while j < full {
                let e = exp16(_mm512_sub_ps(_mm512_loadu_ps(row.add(j)), vmn));
                _mm512_storeu_ps(row.add(j), e);
                vs = _mm512_add_ps(vs, e);
                j += 16;
            }
            if tail != 0 {
                let e = masked_exp(row.add(full), tail, vmn);
                _mm512_mask_storeu_ps(row.add(full), tail, e);
                vs = _mm512_add_ps(vs, e);
            }
            l[r] = l[r] * alpha[r] + _mm512_reduce_add_ps(vs);
            m[r] = mn[r];
        }
    }
    alpha
}

/// [`softmax_block`] for bf16 products: the same probabilities, sums and bits, but each 32
/// written straight into the pairs `pv_bf16` reads (`vcvtne2ps2bf16`; zero past cols, what
/// `bfloat16::pack_p` gives) instead of back into `s` to be read and rounded again.
///
/// # Safety
/// AVX-512F and BF16 present; `s` holds ROWS·BLOCK_K floats, `pp` ROWS·P_PAIRS pairs;
/// cols ≤ BLOCK_K.
#[inline(never)]
#[target_feature(enable = "avx512f,avx512bf16")]
pub(super) unsafe fn softmax_block_bf16(
    s: *const f32,
    cols: usize,
    m: &mut [f32; ROWS],
    l: &mut [f32; ROWS],
    pp: *mut u32,
) -> [f32; ROWS] {
    // SAFETY: the contract.
    let (mn, alpha) = unsafe { block_max(s, cols, m) };
    for r in 0..ROWS {
        // SAFETY: the masked loads read keys j..min(j + 32, cols) of row r only; the store
        // writes pairs j/2..j/2 + 16 ≤ P_PAIRS of row r (j < cols ≤ BLOCK_K, j a multiple of
        // 32).
        unsafe {
            let row = s.add(r * BLOCK_K);
            let vmn = _mm512_set1_ps(mn[r]);
            let mut vs = _mm512_setzero_ps();
            let mut j = 0;
            while j < cols {
                // Lanes past cols are zero: an all-zero half adds nothing to the sum (its
                // lanes are ≥ +0), so the sum is `softmax_block`'s to the bit.
                let (m0, m1) = (mask16(cols - j), mask16((cols - j).saturating_sub(16)));
                let e0 = masked_exp(row.add(j), m0, vmn);
                vs = _mm512_add_ps(vs, e0);
                let e1 = masked_exp(row.wrapping_add(j + 16), m1, vmn);
                vs = _mm512_add_ps(vs, e1);
                let w = std::mem::transmute::<__m512bh, __m512i>(_mm512_cvtne2ps_pbh(e1, e0));
                _mm512_storeu_si512(pp.add(r * bfloat16::P_PAIRS + j / 2) as *mut _, w);
                j += 32;
            }
            l[r] = l[r] * alpha[r] + _mm512_reduce_add_ps(vs);
            m[r] = mn[r];
        }
    }
    alpha
}

/// O[ROWS × dv] = O·alpha + P[ROWS × cols] · V[cols × dv] (dv a multiple of 16).
///
/// # Safety
/// AVX-512F present; `p` holds ROWS·BLOCK_K floats, `v` cols·dv, `o` ROWS·dv.
#[inline(never)]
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
    blocked_loop!(q, bias, out, s, lk, f32)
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
    blocked_loop!(q, bias, out, s, lk, int8)
}

/// The blocked loop with bf16 products.
///
/// # Safety
/// As [`run`], with AVX-512 BF16 present and the scratch holding the bf16 buffers, K and V
/// packed into them.
#[target_feature(enable = "avx512f,avx512bf16")]
pub(super) unsafe fn run_bf16(
    q: &Mat<'_>,
    bias: Option<&Mat<'_>>,
    out: &mut MatMut<'_>,
    s: &mut AttentionScratch,
    lk: usize,
) {
    blocked_loop!(q, bias, out, s, lk, bf16)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `exp16` gives `exp8`'s bits on the softmax's arguments (every x ≤ 0, the exact-zero
    /// range below ln(FLT_MIN) and −∞ included), so the two paths' probabilities agree.
    #[test]
    fn exp16_equals_the_avx2_exp8_bit_for_bit_on_non_positive_arguments() {
        if !(uses_avx512() && uses_avx2()) {
            eprintln!("no AVX-512 on this CPU: nothing to compare");
            return;
        }
        let mut xs: Vec<f32> = (0..200_000).map(|i| -(i as f32) * 0.000_5).collect();
        xs.extend([
            f32::NEG_INFINITY,
            -0.0,
            EXP_LO,
            EXP_LO - 1e-3,
            -1e-30,
            -1e30,
            f32::NAN,
            -f32::MAX,
        ]);
        xs.resize(xs.len().div_ceil(16) * 16, 0.0);
        for chunk in xs.chunks(16) {
            let (mut a, mut b) = ([0f32; 16], [0f32; 16]);
            // SAFETY: the CPU has AVX-512F and AVX2 with FMA (checked above); the buffers
            // hold 16 floats each.
            unsafe {
                _mm512_storeu_ps(a.as_mut_ptr(), exp16(_mm512_loadu_ps(chunk.as_ptr())));
                for h in 0..2 {
                    let x = _mm256_loadu_ps(chunk.as_ptr().add(8 * h));
                    _mm256_storeu_ps(b.as_mut_ptr().add(8 * h), super::super::avx2::exp8(x));
                }
            }
            for i in 0..16 {
                assert_eq!(a[i].to_bits(), b[i].to_bits(), "exp({})", chunk[i]);
            }
        }
    }
}
