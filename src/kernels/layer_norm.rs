//! The layer norm of [`super::linear`]'s prologue over a tile of token rows at once, each
//! row's sums in its own SIMD lane: the same additions in the same order as tract's row
//! kernels (so the same bits), eight rows advancing together.
//!
//! Why: on x86-64 tract-linalg sums a row with its generic kernel (`iter().sum()` over the
//! row's 16-byte-aligned middle; the unaligned head and tail summed apart and added to it),
//! and without AVX-512 it also takes the sum of squares of its RMS normalization in plain
//! order. One row at a time each is a chain of dependent adds (one add latency per channel)
//! plus the calls around it; on an AVX2-only host the prologue cost as much as the product
//! it feeds (`docs/performance.md`, lever 14). With the rows in lanes the chain is the same
//! length but serves eight rows.
//!
//! What it reproduces, per row (the scalar path of [`super::linear`], which calls tract):
//! `mean = sum(x) / K` with the sum split where tract's reduction splits it, `c = x − mean`,
//! `inv = 1 / √(Σ c² / K + eps)` (squares then adds, in order), `((c · inv) · gamma) + beta`
//! — each a separate IEEE operation, none fused. Where tract's RMS kernel is not the generic
//! one (AVX-512 hosts), the centred rows go through tract's kernel row by row as before and
//! only the mean is taken here.

use super::linear::LayerNorm;

/// Rows one call takes (the lanes of an AVX2 register; the tiles of `linear` are 6 or 8).
pub(crate) const LANES: usize = 8;

/// Which of tract's row kernels this host runs, read once: the lanes below reproduce only the
/// generic ones.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct TractRowKernels {
    /// tract's f32 sum is its generic `iter().sum()` kernel (4 lanes, 16-byte alignment).
    pub generic_sum: bool,
    /// tract's f32 RMS normalization is its generic (in-order) one.
    pub generic_rms: bool,
}

impl TractRowKernels {
    /// What tract-linalg's dispatch picks on this host.
    pub fn detect() -> TractRowKernels {
        use tract_onnx::prelude::DatumType;
        use tract_onnx::tract_core::tract_linalg::{isa, routines};
        let isa = isa::native();
        let generic = |func, name: &str| {
            routines::best_for(func, DatumType::F32, &isa)
                .is_some_and(|r| r.arch.is_none() && r.name() == name)
        };
        TractRowKernels {
            generic_sum: generic(routines::Func::ReduceSum, "SSum4"),
            generic_rms: generic(routines::Func::RmsNorm, "generic"),
        }
    }
}

/// tract's generic sum splits a row at 16-byte boundaries: (head, middle) lengths for a row
/// starting at `addr` of `len` floats (what `reduce_slice_with_alignment` computes).
fn split(addr: usize, len: usize) -> (usize, usize) {
    const NR: usize = 4;
    const ALIGN: usize = 16;
    let head = (addr.next_multiple_of(ALIGN) - addr).div_ceil(4).min(len);
    let middle = (len - head) / NR * NR;
    (head, middle)
}

/// Normalizes `rows` (1..=[`LANES`]) rows of `k` floats from `src` into `dst` (the same
/// layout) when this path applies: x86-64 with AVX2, tract's generic sum, and K a multiple of
/// 4 (so every row splits where the first does — `dst` must sit at `src`'s address modulo 16
/// bytes, as tract's own tensor would). Returns false, having written nothing, otherwise.
/// `rms` is tract's RMS kernel, used row by row where it is not the generic one.
pub(crate) fn normalize_rows(
    src: &[f32],
    dst: &mut [std::mem::MaybeUninit<f32>],
    rows: usize,
    k: usize,
    norm: &LayerNorm,
    tract: TractRowKernels,
    rms: fn(&mut [f32], f32),
) -> bool {
    let fits = (1..=LANES).contains(&rows)
        && k > 0
        && k.is_multiple_of(4)
        && src.len() == rows * k
        && dst.len() == rows * k
        && (src.as_ptr() as usize) % 16 == (dst.as_ptr() as usize) % 16
        && norm.gamma.as_ref().is_none_or(|g| g.len() == k)
        && norm.beta.as_ref().is_none_or(|b| b.len() == k);
    if !(fits && tract.generic_sum && super::cpu::uses_avx2()) {
        return false;
    }
    #[cfg(target_arch = "x86_64")]
    {
        let (head, middle) = split(src.as_ptr() as usize, k);
        let out = dst.as_mut_ptr() as *mut f32;
        // SAFETY: AVX2 and FMA are present (checked above); src and dst hold rows·k floats
        // each, which is all the body reads and writes.
        unsafe {
            avx2::normalize(
                src.as_ptr(),
                out,
                rows,
                k,
                (head, middle),
                norm,
                tract.generic_rms,
            )
        };
        if !tract.generic_rms {
            // SAFETY: every one of the rows·k elements was written by the body.
            let d = unsafe { std::slice::from_raw_parts_mut(out, rows * k) };
            for row in d.chunks_exact_mut(k) {
                rms(row, norm.eps);
                if let Some(g) = &norm.gamma {
                    row.iter_mut().zip(g).for_each(|(v, g)| *v *= *g);
                }
                if let Some(b) = &norm.beta {
                    row.iter_mut().zip(b).for_each(|(v, b)| *v += *b);
                }
            }
        }
        true
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (rms, split(0, k));
        false
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::*;
    use std::arch::x86_64::*;

    /// Columns j..j+8 of eight rows, transposed: register c holds column j + c, lane r row r.
    ///
    /// # Safety
    /// AVX2 present; each `rows[r]` has 8 readable floats from `j`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn columns8(rows: &[*const f32; LANES], j: usize) -> [__m256; 8] {
        // SAFETY: the caller's contract.
        let r = rows.map(|p| unsafe { _mm256_loadu_ps(p.add(j)) });
        let t0 = _mm256_unpacklo_ps(r[0], r[1]);
        let t1 = _mm256_unpackhi_ps(r[0], r[1]);
        let t2 = _mm256_unpacklo_ps(r[2], r[3]);
        let t3 = _mm256_unpackhi_ps(r[2], r[3]);
        let t4 = _mm256_unpacklo_ps(r[4], r[5]);
        let t5 = _mm256_unpackhi_ps(r[4], r[5]);
        let t6 = _mm256_unpacklo_ps(r[6], r[7]);
        let t7 = _mm256_unpackhi_ps(r[6], r[7]);
        let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
        let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
        let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
        let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
        let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
        let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
        let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
        let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
        [
            _mm256_permute2f128_ps::<0x20>(u0, u4),
            _mm256_permute2f128_ps::<0x20>(u1, u5),
            _mm256_permute2f128_ps::<0x20>(u2, u6),
            _mm256_permute2f128_ps::<0x20>(u3, u7),
            _mm256_permute2f128_ps::<0x31>(u0, u4),
            _mm256_permute2f128_ps::<0x31>(u1, u5),
            _mm256_permute2f128_ps::<0x31>(u2, u6),
            _mm256_permute2f128_ps::<0x31>(u3, u7),
        ]
    }

    /// Column j of eight rows (for the columns after the last whole 8).
    ///
    /// # Safety
    /// Each `rows[r]` has a readable float at `j`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn column(rows: &[*const f32; LANES], j: usize) -> __m256 {
        // SAFETY: the caller's contract.
        let v = rows.map(|p| unsafe { *p.add(j) });
        _mm256_setr_ps(v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7])
    }

    /// Per lane, tract's split sum of x (or of x·x when `squares`): in order within each
    /// part, parts added to a running total from 0 at the part boundaries `cuts` (part ends;
    /// a cut at 0 or at k is no boundary).
    ///
    /// # Safety
    /// AVX2 present; each `rows[r]` has k readable floats.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn lane_sums(
        rows: &[*const f32; LANES],
        k: usize,
        cuts: [usize; 2],
        squares: bool,
    ) -> __m256 {
        let mut total = _mm256_setzero_ps();
        let mut part = _mm256_setzero_ps();
        let mut add = |j: usize, x: __m256| {
            if j != 0 && (j == cuts[0] || j == cuts[1]) {
                total = _mm256_add_ps(total, part);
                part = _mm256_setzero_ps();
            }
            let x = if squares { _mm256_mul_ps(x, x) } else { x };
            part = _mm256_add_ps(part, x);
        };
        let whole = k / 8 * 8;
        for j in (0..whole).step_by(8) {
            // SAFETY: j + 8 ≤ k floats of every row.
            let c = unsafe { columns8(rows, j) };
            for (i, x) in c.into_iter().enumerate() {
                add(j + i, x);
            }
        }
        for j in whole..k {
            // SAFETY: j < k.
            add(j, unsafe { column(rows, j) });
        }
        _mm256_add_ps(total, part)
    }

    /// `dst[r] = op(src[r], s[r])` over a row, 8 columns at a time then the tail, with the
    /// per-column operands `col` (gamma or beta) when given.
    ///
    /// # Safety
    /// AVX2 present; src and dst hold k floats (they may be the same row); col holds k.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn row_op(
        src: *const f32,
        dst: *mut f32,
        k: usize,
        s: f32,
        col: Option<&[f32]>,
        op: impl Fn(__m256, __m256) -> __m256,
        op1: impl Fn(f32, f32) -> f32,
    ) {
        let vs = _mm256_set1_ps(s);
        let whole = k / 8 * 8;
        // SAFETY: every access is below k floats of src, dst and col.
        unsafe {
            for j in (0..whole).step_by(8) {
                let b = match col {
                    Some(c) => _mm256_loadu_ps(c.as_ptr().add(j)),
                    None => vs,
                };
                _mm256_storeu_ps(dst.add(j), op(_mm256_loadu_ps(src.add(j)), b));
            }
            for j in whole..k {
                let b = col.map_or(s, |c| c[j]);
                *dst.add(j) = op1(*src.add(j), b);
            }
        }
    }

    /// The whole normalization of `rows` rows (the RMS step here only when `rms_here`;
    /// otherwise dst holds the centred rows).
    ///
    /// # Safety
    /// AVX2 present; src and dst hold rows·k floats; 1 ≤ rows ≤ LANES.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn normalize(
        src: *const f32,
        dst: *mut f32,
        rows: usize,
        k: usize,
        (head, middle): (usize, usize),
        norm: &LayerNorm,
        rms_here: bool,
    ) {
        // Lanes past `rows` repeat row 0: read, never written back.
        let lane = |base: *const f32| -> [*const f32; LANES] {
            std::array::from_fn(|r| {
                if r < rows {
                    base.wrapping_add(r * k)
                } else {
                    base
                }
            })
        };
        let n = _mm256_set1_ps(k as f32);
        // SAFETY: every row pointer has k floats (the contract).
        let sum = unsafe { lane_sums(&lane(src), k, [head, head + middle], false) };
        let mut mean = [0f32; LANES];
        _mm256_storeu_ps(mean.as_mut_ptr(), _mm256_div_ps(sum, n));
        for (r, m) in mean.iter().enumerate().take(rows) {
            // SAFETY: row r of src and dst, k floats each.
            unsafe {
                row_op(
                    src.add(r * k),
                    dst.add(r * k),
                    k,
                    *m,
                    None,
                    |x, m| _mm256_sub_ps(x, m),
                    |x, m| x - m,
                )
            };
        }
        if !rms_here {
            return;
        }
        // SAFETY: dst's rows were all written just above.
        let sq = unsafe { lane_sums(&lane(dst), k, [0, 0], true) };
        let var = _mm256_add_ps(_mm256_div_ps(sq, n), _mm256_set1_ps(norm.eps));
        let mut inv = [0f32; LANES];
        _mm256_storeu_ps(
            inv.as_mut_ptr(),
            _mm256_div_ps(_mm256_set1_ps(1.0), _mm256_sqrt_ps(var)),
        );
        for (r, s) in inv.iter().enumerate().take(rows) {
            // SAFETY: row r of dst, k floats; gamma and beta hold k (checked by the caller).
            unsafe {
                let d = dst.add(r * k);
                row_op(d, d, k, *s, None, |x, s| _mm256_mul_ps(x, s), |x, s| x * s);
                if let Some(g) = &norm.gamma {
                    row_op(
                        d,
                        d,
                        k,
                        0.0,
                        Some(g),
                        |x, g| _mm256_mul_ps(x, g),
                        |x, g| x * g,
                    );
                }
                if let Some(b) = &norm.beta {
                    row_op(
                        d,
                        d,
                        k,
                        0.0,
                        Some(b),
                        |x, b| _mm256_add_ps(x, b),
                        |x, b| x + b,
                    );
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_is_tracts() {
        // A row at a 16-byte boundary has no head; one float past it, three floats of head.
        assert_eq!(split(64, 64), (0, 64));
        assert_eq!(split(68, 64), (3, 60));
        assert_eq!(split(72, 10), (2, 8));
        assert_eq!(split(76, 2), (1, 0));
        assert_eq!(split(68, 2), (2, 0));
    }
}
