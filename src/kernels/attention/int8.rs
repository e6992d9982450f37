//! Integer scores for the attention loop ([`Scores::Int8`]): `Q·Kᵀ` as an exact i32 sum of
//! u8 × s8 products, then rescaled to f32; the softmax and `P·V` stay in f32.
//!
//! * K is **smoothed** first: the mean key `μ` (over the keys of the problem) is taken off
//!   every key. `q·(k − μ) = q·k − q·μ` moves each query row's scores by one constant, which
//!   the softmax does not see, and what is left has a smaller range to quantize (the
//!   scheme of SageAttention).
//! * Each smoothed key is quantized on its own scale to **7 bits** (|k| ≤ 63) and each query
//!   row on its own to 8 bits, stored as `q + 128` (u8). `vpmaddubsw` (AVX2) adds two
//!   u8 × s8 products into a saturating i16: 255 · 63 · 2 = 32130 fits, so the sums are
//!   exact on every path; `vpdpbusd` (AVX-512 VNNI) has no such limit. `128·Σk` per key
//!   takes the shift off again.
//! * score = `(f32(acc) · sq) · sk`, in that order on every path: the scores (and so the
//!   whole softmax input) are the same bits on the scalar, AVX2 and AVX-512 paths.
//!
//! The quantization is portable code shared by every path: it touches `(Lq + Lk)·d` values
//! against the products' `Lq·Lk·d`.

use super::{round_up, Mat, PANEL, ROWS};

/// Bytes of k per group: what one `vpdpbusd` / `vpmaddubsw`+`vpmaddwd` lane sums.
pub(crate) const GROUP: usize = 4;
/// The largest |k| of a quantized key (7 bits; see the module doc).
const K_MAX: f32 = 63.0;
/// The largest |q| of a quantized query row.
const Q_MAX: f32 = 127.0;

/// The int8 part of [`super::AttentionScratch`].
#[derive(Debug, Clone)]
pub(crate) struct Int8Scratch {
    /// d rounded up to whole groups.
    pub d4: usize,
    /// Smoothed, quantized K in panels: panel p, group g, key j of the panel, byte i is
    /// `kq[((p·G + g)·PANEL + j)·4 + i]` = k[16p + j, 4g + i] (zero past Lk and d).
    pub kq: Vec<i8>,
    /// Per key: its scale (0 past Lk).
    pub ks: Vec<f32>,
    /// Per key: `128 · Σ kq` (the u8 shift's correction).
    pub kc: Vec<i32>,
    /// The mean key of the problem.
    mean: Vec<f32>,
    /// One row (d) being quantized, and its integers (d4).
    row: Vec<f32>,
    qrow: Vec<i32>,
    /// The current ROWS × d4 query block as `q + 128`.
    pub qq: Vec<u8>,
    /// Per row of the block: its scale.
    pub qs: [f32; ROWS],
}

impl Int8Scratch {
    pub fn new(max_lk: usize, d: usize) -> Int8Scratch {
        let lkp = round_up(max_lk.max(1), PANEL);
        let d4 = round_up(d.max(1), GROUP);
        Int8Scratch {
            d4,
            kq: vec![0; lkp * d4],
            ks: vec![0.0; lkp],
            kc: vec![0; lkp],
            mean: vec![0.0; d],
            row: vec![0.0; d],
            qrow: vec![0; d4],
            qq: vec![128; ROWS * d4],
            qs: [0.0; ROWS],
        }
    }

    pub fn bytes(&self) -> usize {
        self.kq.len()
            + 4 * (self.ks.len() + self.kc.len() + self.mean.len() + self.row.len())
            + 4 * self.qrow.len()
            + self.qq.len()
    }
}

/// The largest |x| of a row, and whether the row has a NaN or an infinity (then its scale
/// is NaN: the scores, and so the output rows, come out NaN as on the f32 path). Written so
/// that the compiler vectorizes it (`maxps`, a compare).
fn amax(row: &[f32]) -> (f32, bool) {
    let (mut m, mut bad) = (0f32, false);
    for &x in row {
        let a = x.abs();
        m = if a > m { a } else { m };
        bad |= !a.is_finite();
    }
    (m, bad)
}

/// The scale of a row with largest |x| `m` (`bad`: not finite) and the factor that
/// quantizes it to ±`lim`.
fn scales(m: f32, bad: bool, lim: f32) -> (f32, f32) {
    if bad {
        (f32::NAN, 0.0)
    } else if m == 0.0 {
        (0.0, 0.0)
    } else {
        (m / lim, lim / m)
    }
}

/// Rounds to nearest, ties to even, for |x| ≤ 2²² (what `cvtps2dq` does in the default
/// rounding mode): adding and taking off 1.5·2²³ leaves no fraction bits. Exact, and
/// vectorized where `f32::round_ties_even` is a library call on baseline x86-64.
const ROUND: f32 = 12_582_912.0;

/// `dst[i] = round(src[i] · inv)` clamped to ±`lim` (0 past `src`), for a row whose values
/// are all finite (`amax` said so) and `inv` finite.
fn quantize_row(src: &[f32], inv: f32, lim: f32, dst: &mut [i32]) {
    for (i, y) in dst.iter_mut().enumerate() {
        *y = match src.get(i) {
            Some(&x) => {
                let r = ((x * inv).clamp(-lim, lim) + ROUND) - ROUND;
                // SAFETY: x and inv are finite, so r is a whole number within ±lim (the
                // clamp bounds it, the rounding keeps it whole): it converts exactly.
                unsafe { r.to_int_unchecked::<i32>() }
            }
            None => 0,
        };
    }
}

/// Smooths and quantizes K into the scratch's panels (every key of the problem, zero
/// padding to a whole panel).
pub(crate) fn pack_k(k: &Mat<'_>, s: &mut Int8Scratch) {
    let (lk, d4) = (k.rows, s.d4);
    let groups = d4 / GROUP;
    let Int8Scratch {
        kq,
        ks,
        kc,
        mean,
        row,
        qrow,
        ..
    } = s;
    // The mean key, summed in key order (per dim, the same order as a loop over keys).
    mean.fill(0.0);
    for j in 0..lk {
        k.row_into(j, row);
        for (m, x) in mean.iter_mut().zip(row.iter()) {
            *m += *x;
        }
    }
    let n = lk as f32;
    for m in mean.iter_mut() {
        *m /= n;
    }
    let panels = lk.div_ceil(PANEL);
    for key in 0..panels * PANEL {
        let (p, j) = (key / PANEL, key % PANEL);
        let (scale, sum) = if key < lk {
            k.row_into(key, row);
            for (x, m) in row.iter_mut().zip(mean.iter()) {
                *x -= *m;
            }
            let (m, bad) = amax(row);
            let (scale, inv) = scales(m, bad, K_MAX);
            if bad {
                qrow.fill(0);
            } else {
                quantize_row(row, inv, K_MAX, qrow);
            }
            (scale, qrow.iter().sum::<i32>())
        } else {
            qrow.fill(0);
            (0.0, 0)
        };
        for g in 0..groups {
            let o = ((p * groups + g) * PANEL + j) * GROUP;
            for i in 0..GROUP {
                kq[o + i] = qrow[g * GROUP + i] as i8;
            }
        }
        ks[key] = scale;
        kc[key] = 128 * sum;
    }
}

/// Quantizes the gathered ROWS × d query block (`qb`, zero rows past Lq) into `qq`/`qs`.
pub(crate) fn quantize_q(qb: &[f32], d: usize, s: &mut Int8Scratch) {
    let d4 = s.d4;
    for r in 0..ROWS {
        let src = &qb[r * d..(r + 1) * d];
        let (m, bad) = amax(src);
        let (scale, inv) = scales(m, bad, Q_MAX);
        if bad {
            s.qrow.fill(0);
        } else {
            quantize_row(src, inv, Q_MAX, &mut s.qrow);
        }
        for (b, x) in s.qq[r * d4..(r + 1) * d4].iter_mut().zip(s.qrow.iter()) {
            *b = (*x + 128) as u8;
        }
        s.qs[r] = scale;
    }
}

/// The scores of one key block on the portable path: keys `c0..c0 + cols` into
/// `s[r·BLOCK_K + j]`; the reference the SIMD paths equal bit for bit.
pub(crate) fn qk_scalar(i8s: &Int8Scratch, c0: usize, cols: usize, s: &mut [f32]) {
    let (d4, groups) = (i8s.d4, i8s.d4 / GROUP);
    for r in 0..ROWS {
        let qrow = &i8s.qq[r * d4..(r + 1) * d4];
        for j in 0..cols {
            let key = c0 + j;
            let (p, jj) = (key / PANEL, key % PANEL);
            let mut acc = 0i32;
            for g in 0..groups {
                let o = ((p * groups + g) * PANEL + jj) * GROUP;
                for i in 0..GROUP {
                    acc += qrow[g * GROUP + i] as i32 * i8s.kq[o + i] as i32;
                }
            }
            let acc = acc - i8s.kc[key];
            s[r * super::BLOCK_K + j] = (acc as f32 * i8s.qs[r]) * i8s.ks[key];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::{KernelPath, BLOCK_K};
    use super::*;

    fn rng(seed: u64) -> impl FnMut() -> f32 {
        let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 23) as f32 * 2.0 - 1.0
        }
    }

    /// The scores of every key block of a problem on `path` (None: the portable loop).
    // (Off x86-64 only the portable loop runs: the SIMD arguments go unused.)
    #[cfg_attr(not(target_arch = "x86_64"), allow(unused_variables))]
    fn scores(path: Option<KernelPath>, q: &[f32], k: &Mat<'_>, d: usize) -> Vec<Vec<f32>> {
        let mut s = Int8Scratch::new(k.rows, d);
        pack_k(k, &mut s);
        quantize_q(q, d, &mut s);
        let groups = s.d4 / GROUP;
        let mut blocks = vec![];
        for c0 in (0..k.rows).step_by(BLOCK_K) {
            let cols = BLOCK_K.min(k.rows - c0);
            let panels = cols.div_ceil(PANEL);
            let mut out = vec![f32::NAN; ROWS * BLOCK_K];
            let args = (
                s.qq.as_ptr(),
                s.kq[c0 * s.d4..].as_ptr(),
                s.ks[c0..].as_ptr(),
                s.kc[c0..].as_ptr(),
            );
            match path {
                None => qk_scalar(&s, c0, cols, &mut out),
                #[cfg(target_arch = "x86_64")]
                // SAFETY: the CPU has AVX-512F and VNNI (checked by the caller); the buffers
                // are the scratch's, sized for the problem, `out` ROWS·BLOCK_K.
                Some(KernelPath::Avx512) => unsafe {
                    super::super::avx512::qk_i8(
                        args.0,
                        &s.qs,
                        args.1,
                        args.2,
                        args.3,
                        groups,
                        panels,
                        out.as_mut_ptr(),
                    )
                },
                #[cfg(target_arch = "x86_64")]
                // SAFETY: the CPU has AVX2 (checked by the caller); buffers as above.
                Some(KernelPath::Avx2) => unsafe {
                    super::super::avx2::qk_i8(
                        args.0,
                        &s.qs,
                        args.1,
                        args.2,
                        args.3,
                        groups,
                        panels,
                        out.as_mut_ptr(),
                    )
                },
                Some(p) => panic!("no integer kernel on {p:?}"),
            }
            let valid: Vec<f32> = (0..ROWS)
                .flat_map(|r| out[r * BLOCK_K..r * BLOCK_K + cols].to_vec())
                .collect();
            blocks.push(valid);
        }
        blocks
    }

    fn simd_paths() -> Vec<KernelPath> {
        let mut p = vec![];
        if super::super::uses_avx2() {
            p.push(KernelPath::Avx2);
        }
        if super::super::uses_avx512() && super::super::super::cpu::uses_avx512_vnni() {
            p.push(KernelPath::Avx512);
        }
        p
    }

    fn bits(b: &[Vec<f32>]) -> Vec<u32> {
        b.iter().flatten().map(|x| x.to_bits()).collect()
    }

    /// Every SIMD path forms the same score bits as the portable loop, on odd shapes (d not a
    /// multiple of 4, key counts across panel and block edges, an odd last panel).
    #[test]
    fn simd_scores_equal_the_portable_loop_bit_for_bit() {
        for (i, &(lk, d)) in [(1, 32), (17, 7), (130, 32), (300, 13), (48, 64)]
            .iter()
            .enumerate()
        {
            let mut r = rng(i as u64 + 1);
            let q: Vec<f32> = (0..ROWS * d).map(|_| 2.0 * r()).collect();
            let kd: Vec<f32> = (0..lk * d).map(|_| 3.0 * r() + 0.5).collect();
            let k = Mat::dense(&kd, lk, d);
            let want = scores(None, &q, &k, d);
            for path in simd_paths() {
                assert_eq!(
                    bits(&scores(Some(path), &q, &k, d)),
                    bits(&want),
                    "{path:?}: Lk {lk} d {d}"
                );
            }
        }
    }

    /// The integer sums are exact at the largest magnitudes (|q| = 127 as u8 1 and 255, |k| =
    /// 63: 255·63·2 in `vpmaddubsw`'s i16), against an i64 sum of the quantized values.
    #[test]
    fn worst_case_magnitudes_sum_exactly() {
        let d = 64;
        let lk = 32;
        // Keys ±(1..) around a zero mean: key j and key j + 16 are opposite, so the mean is 0
        // and each key quantizes to ±63 where it is largest.
        let mut kd = vec![0f32; lk * d];
        for j in 0..16 {
            for kk in 0..d {
                let x = if (j + kk) % 3 == 0 { 1.0 } else { -1.0 };
                kd[j * d + kk] = x;
                kd[(j + 16) * d + kk] = -x;
            }
        }
        let mut q = vec![0f32; ROWS * d];
        for r in 0..ROWS {
            for kk in 0..d {
                // Row 0 all +127 (u8 255: two of them against two +63 keys is the i16's
                // worst pair), the others alternating.
                q[r * d + kk] = if r == 0 || (r + kk) % 2 == 0 {
                    1.0
                } else {
                    -1.0
                };
            }
        }
        let k = Mat::dense(&kd, lk, d);
        let got = scores(None, &q, &k, d);
        for (r, row) in got[0].chunks(lk).enumerate() {
            for (j, s) in row.iter().enumerate() {
                let want: i64 = (0..d)
                    .map(|kk| (127.0 * q[r * d + kk]) as i64 * (63.0 * kd[j * d + kk]) as i64)
                    .sum();
                let scale = (1.0f32 / 127.0) * (1.0f32 / 63.0);
                assert_eq!(
                    *s,
                    (want as f32 * (1.0 / 127.0)) * (1.0 / 63.0),
                    "r {r} j {j}"
                );
                assert!((*s - want as f32 * scale).abs() <= 1e-5 * s.abs().max(1.0));
            }
        }
        for path in simd_paths() {
            assert_eq!(bits(&scores(Some(path), &q, &k, d)), bits(&got), "{path:?}");
        }
    }

    /// A NaN or an infinity in a query row or a key gives NaN scores for that row or key
    /// (never a finite, wrong one), the same on every path.
    #[test]
    fn non_finite_inputs_give_nan_scores() {
        let (lk, d) = (20, 32);
        let mut r = rng(9);
        let mut q: Vec<f32> = (0..ROWS * d).map(|_| r()).collect();
        let mut kd: Vec<f32> = (0..lk * d).map(|_| r()).collect();
        q[2 * d + 5] = f32::NAN;
        kd[7 * d + 3] = f32::INFINITY;
        let k = Mat::dense(&kd, lk, d);
        let got = scores(None, &q, &k, d);
        for (row, s) in got[0].chunks(lk).enumerate() {
            for (j, x) in s.iter().enumerate() {
                // An infinite key moves the mean too: every smoothed key is then infinite.
                assert!(x.is_nan(), "row {row} key {j}: {x}");
            }
        }
        kd[7 * d + 3] = 0.5;
        let k = Mat::dense(&kd, lk, d);
        let got = scores(None, &q, &k, d);
        for (row, s) in got[0].chunks(lk).enumerate() {
            assert_eq!(s.iter().all(|x| x.is_nan()), row == 2, "row {row}");
            assert!(s.iter().all(|x| x.is_nan() || x.is_finite()));
        }
        for path in simd_paths() {
            assert_eq!(bits(&scores(Some(path), &q, &k, d)), bits(&got), "{path:?}");
        }
    }
}
