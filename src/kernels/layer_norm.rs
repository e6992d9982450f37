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
//! `inv = 1 / √(Σ c² / K + eps)`, `((c · inv) · gamma) + beta` — each a separate IEEE
//! operation. The sum of squares is taken as tract's RMS kernel on the host takes it: the
//! generic one squares then adds in order; the x86-64 AVX-512 one (AVX-512 hosts) squares
//! into four 16-lane accumulators 64 floats at a time with fused multiply-adds, adds them as
//! a fixed tree and the remainder in order ([`TractRms`]). Any other RMS kernel (aarch64's)
//! is called row by row on the centred rows, and only the mean is taken here.

use super::linear::LayerNorm;

/// Rows one call takes (the lanes of an AVX2 register; the tiles of `linear` are 6 or 8).
pub(crate) const LANES: usize = 8;

/// How tract's f32 RMS normalization sums a row's squares on this host.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum TractRms {
    /// The generic kernel: squares, then adds in order.
    Generic,
    /// x86-64's AVX-512 kernel (`x86_64_avx512_rms_norm_f32`): each 64-float chunk squared
    /// into four 16-lane accumulators by fused multiply-adds, the accumulators added as
    /// `(a0 + a1) + (a2 + a3)`, their lanes halved 16 → 8 → 4 → 2 → 1, then the remainder's
    /// squares added in order.
    Avx512,
    /// Another kernel, called row by row.
    Other,
}

/// Which of tract's row kernels this host runs, read once: the lanes below reproduce the
/// generic sum and the RMS kernels of [`TractRms`] other than `Other`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct TractRowKernels {
    /// tract's f32 sum is its generic `iter().sum()` kernel (4 lanes, 16-byte alignment).
    pub generic_sum: bool,
    /// tract's f32 RMS normalization.
    pub rms: TractRms,
}

impl TractRowKernels {
    /// What tract-linalg's dispatch picks on this host.
    pub fn detect() -> TractRowKernels {
        use tract_onnx::prelude::DatumType;
        use tract_onnx::tract_core::tract_linalg::{isa, routines};
        let isa = isa::native();
        let name = |func| {
            routines::best_for(func, DatumType::F32, &isa).map(|r| (r.arch.is_none(), r.name()))
        };
        let rms = match name(routines::Func::RmsNorm) {
            Some((true, "generic")) => TractRms::Generic,
            Some((false, "x86_64_avx512_rms_norm_f32")) if cfg!(target_arch = "x86_64") => {
                TractRms::Avx512
            }
            _ => TractRms::Other,
        };
        TractRowKernels {
            generic_sum: name(routines::Func::ReduceSum) == Some((true, "SSum4")),
            rms,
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
/// `rms` is tract's RMS kernel, used row by row where the lanes do not reproduce it.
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
        unsafe { avx2::normalize(src.as_ptr(), out, rows, k, (head, middle), norm, tract.rms) };
        if tract.rms == TractRms::Other {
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

    /// Per lane, the sum of squares as tract's AVX-512 RMS kernel takes it ([`TractRms::Avx512`]):
    /// column c of chunk 0 squared into accumulator c (of 64), each later chunk's column
    /// fused-multiply-added into the same one, the 64 reduced as that kernel reduces its
    /// four registers and their lanes, then the remainder's squares added in order.
    ///
    /// # Safety
    /// AVX2 and FMA present; each `rows[r]` has k readable floats.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn lane_squares_chunked(rows: &[*const f32; LANES], k: usize) -> __m256 {
        const CHUNK: usize = 64;
        let whole = k / CHUNK * CHUNK;
        let mut s = _mm256_setzero_ps();
        if whole > 0 {
            let mut acc = [_mm256_setzero_ps(); CHUNK];
            for j in (0..whole).step_by(8) {
                // SAFETY: j + 8 ≤ whole ≤ k floats of every row.
                let c = unsafe { columns8(rows, j) };
                for (i, x) in c.into_iter().enumerate() {
                    let a = &mut acc[(j + i) % CHUNK];
                    // The kernel's accumulators start at zero: x·x + 0 rounds as x·x.
                    *a = if j < CHUNK {
                        _mm256_mul_ps(x, x)
                    } else {
                        _mm256_fmadd_ps(x, x, *a)
                    };
                }
            }
            let add = |a, b| _mm256_add_ps(a, b);
            // (zmm0 + zmm1) + (zmm2 + zmm3), lane l of each register being column 16·r + l.
            let t: [__m256; 16] = std::array::from_fn(|l| {
                add(add(acc[l], acc[16 + l]), add(acc[32 + l], acc[48 + l]))
            });
            // The upper half onto the lower: 16 → 8 → 4, then (0 + 2) + (1 + 3).
            let h: [__m256; 8] = std::array::from_fn(|l| add(t[l], t[l + 8]));
            let q: [__m256; 4] = std::array::from_fn(|l| add(h[l], h[l + 4]));
            s = add(add(q[0], q[2]), add(q[1], q[3]));
        }
        for j in whole..k {
            // SAFETY: j < k.
            let x = unsafe { column(rows, j) };
            s = _mm256_add_ps(s, _mm256_mul_ps(x, x));
        }
        s
    }

    /// `dst = src − mean` over a row, 8 columns at a time then the tail.
    ///
    /// # Safety
    /// AVX2 present; src and dst hold k floats.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn centre_row(src: *const f32, dst: *mut f32, k: usize, mean: f32) {
        let vm = _mm256_set1_ps(mean);
        let whole = k / 8 * 8;
        // SAFETY: every access is below k floats of src and dst.
        unsafe {
            for j in (0..whole).step_by(8) {
                _mm256_storeu_ps(dst.add(j), _mm256_sub_ps(_mm256_loadu_ps(src.add(j)), vm));
            }
            for j in whole..k {
                *dst.add(j) = *src.add(j) - mean;
            }
        }
    }

    /// The whole normalization of `rows` rows (the RMS step here unless `rms` is
    /// [`TractRms::Other`]; dst then holds the centred rows).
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
        rms: TractRms,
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
            unsafe { centre_row(src.add(r * k), dst.add(r * k), k, *m) };
        }
        let rows_out = lane(dst);
        let sq = match rms {
            // SAFETY: dst's rows were all written just above, k floats each.
            TractRms::Generic => unsafe { lane_sums(&rows_out, k, [0, 0], true) },
            // SAFETY: as above.
            TractRms::Avx512 => unsafe { lane_squares_chunked(&rows_out, k) },
            TractRms::Other => return,
        };
        let var = _mm256_add_ps(_mm256_div_ps(sq, n), _mm256_set1_ps(norm.eps));
        let mut inv = [0f32; LANES];
        _mm256_storeu_ps(
            inv.as_mut_ptr(),
            _mm256_div_ps(_mm256_set1_ps(1.0), _mm256_sqrt_ps(var)),
        );
        let whole = k / 8 * 8;
        let (gamma, beta) = (norm.gamma.as_deref(), norm.beta.as_deref());
        for (r, s) in inv.iter().enumerate().take(rows) {
            // `((c · inv) · gamma) + beta` in one pass, each operation rounded as the three
            // passes of the row-by-row path round it.
            let vs = _mm256_set1_ps(*s);
            // SAFETY: row r of dst, k floats; gamma and beta hold k (checked by the caller).
            unsafe {
                let d = dst.add(r * k);
                for j in (0..whole).step_by(8) {
                    let mut v = _mm256_mul_ps(_mm256_loadu_ps(d.add(j)), vs);
                    if let Some(g) = gamma {
                        v = _mm256_mul_ps(v, _mm256_loadu_ps(g.as_ptr().add(j)));
                    }
                    if let Some(b) = beta {
                        v = _mm256_add_ps(v, _mm256_loadu_ps(b.as_ptr().add(j)));
                    }
                    _mm256_storeu_ps(d.add(j), v);
                }
                for j in whole..k {
                    let mut v = *d.add(j) * *s;
                    if let Some(g) = gamma {
                        v *= g[j];
                    }
                    if let Some(b) = beta {
                        v += b[j];
                    }
                    *d.add(j) = v;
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
