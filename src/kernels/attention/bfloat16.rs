//! bf16 products for the attention loop ([`Scores::Bf16`]): Q, K, V and the probabilities
//! P rounded to bf16, both products (`Q·Kᵀ` and `P·V`) summed in f32 two terms at a time as
//! `vdpbf16ps` (AVX-512 BF16) sums them; the softmax, its running max and sum, and the
//! output stay f32.
//!
//! * bf16 keeps f32's exponent and 8 of its 24 significand bits, so a product of two bf16
//!   values is exact in f32, and one instruction does twice the multiply-adds of an f32
//!   `vfmadd`: on a CPU whose BF16 dot product runs at the FMA's rate, half the time of
//!   both products.
//! * `vdpbf16ps` adds, per f32 lane, the product of the odd (high) halves of its two
//!   operands first and then that of the even (low) halves, each add rounded to nearest even,
//!   bf16 subnormals read as zero and a subnormal sum flushed to zero (Intel's SDM; AMD's
//!   Zen 5 gives the same bits). [`dot2`] is that, so the portable loop and the AVX-512 loop
//!   give the same bits.
//! * Pairs are packed as u32, the even element in the low half: Q by pairs of dims per row,
//!   Kᵀ panels by pairs of dims per key, V by pairs of keys per value column, P by pairs of
//!   keys per row. An odd head dim or key count is padded with zero.
//!
//! The rounding of Q, K and V is portable code shared by every path (it touches
//! `(Lq + 2·Lk)·d` values against the products' `2·Lq·Lk·d`).

use super::{round_up, Mat, BLOCK_K, PANEL, ROWS};

/// f32 → bf16, round to nearest even (what `vcvtneps2bf16` does, to the bit, NaNs
/// included); a subnormal becomes a zero of its sign (the dot product would read it as zero
/// anyway), a NaN stays a quiet NaN. Without branches, so that loops over it vectorize.
#[inline]
pub(crate) fn to_bf16(x: f32) -> u32 {
    let b = x.to_bits();
    let rounded = b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16;
    let nan = (b >> 16) | 0x40;
    let zero = (b >> 16) & 0x8000;
    let r = if b & 0x7f80_0000 == 0 { zero } else { rounded };
    if b & 0x7fff_ffff > 0x7f80_0000 {
        nan
    } else {
        r
    }
}

/// Two bf16 values as one u32: `lo` in the low half.
#[inline]
pub(crate) fn pair(lo: f32, hi: f32) -> u32 {
    to_bf16(lo) | (to_bf16(hi) << 16)
}

#[inline]
fn lo(w: u32) -> f32 {
    f32::from_bits(w << 16)
}

#[inline]
fn hi(w: u32) -> f32 {
    f32::from_bits(w & 0xffff_0000)
}

/// A subnormal flushed to a zero of its sign (the instruction's FTZ).
#[inline]
fn ftz(x: f32) -> f32 {
    if x.is_subnormal() {
        f32::from_bits(x.to_bits() & 0x8000_0000)
    } else {
        x
    }
}

/// One lane of `vdpbf16ps`: `acc + hi·hi`, then `+ lo·lo` (each product exact in f32).
#[inline]
pub(crate) fn dot2(acc: f32, a: u32, b: u32) -> f32 {
    let acc = ftz(acc + hi(a) * hi(b));
    ftz(acc + lo(a) * lo(b))
}

/// Pairs per row of BF16 probabilities (BLOCK_K keys).
pub(crate) const P_PAIRS: usize = BLOCK_K / 2;

/// The bf16 part of [`super::AttentionScratch`].
#[derive(Debug, Clone)]
pub(crate) struct Bf16Scratch {
    /// Pairs of head dims (d rounded up to even, halved).
    pub d2: usize,
    /// Kᵀ in panels: `kt[(p·d2 + i)·PANEL + j]` = dims 2i, 2i + 1 of key 16p + j (zero past
    /// Lk and d).
    pub kt: Vec<u32>,
    /// V by pairs of keys: `v[jj·dv + c]` = keys 2jj, 2jj + 1 of column c (zero past Lk).
    pub v: Vec<u32>,
    /// The current ROWS × d2 query block.
    pub qq: Vec<u32>,
    /// The current ROWS × [`P_PAIRS`] probabilities.
    pub pp: Vec<u32>,
    /// One key row (d) being packed, and its pairs (d2).
    row: Vec<f32>,
    krow: Vec<u32>,
}

impl Bf16Scratch {
    pub fn new(max_lk: usize, d: usize, dv: usize) -> Bf16Scratch {
        let lkp = round_up(max_lk.max(1), PANEL);
        let d2 = d.max(1).div_ceil(2);
        Bf16Scratch {
            d2,
            kt: vec![0; lkp * d2],
            v: vec![0; lkp / 2 * dv],
            qq: vec![0; ROWS * d2],
            pp: vec![0; ROWS * P_PAIRS],
            row: vec![0.0; d],
            krow: vec![0; d2],
        }
    }

    pub fn bytes(&self) -> usize {
        4 * (self.kt.len() + self.v.len() + self.qq.len() + self.pp.len())
            + 4 * (self.row.len() + self.krow.len())
    }
}

/// The pairs of a row of `d` floats (zero past d) into `dst` (d2 long).
fn pairs_of(row: &[f32], dst: &mut [u32]) {
    let at = |i: usize| row.get(i).copied().unwrap_or(0.0);
    for (i, w) in dst.iter_mut().enumerate() {
        *w = pair(at(2 * i), at(2 * i + 1));
    }
}

/// Rounds K into the scratch's panels (zero padding to a whole panel).
pub(crate) fn pack_k(k: &Mat<'_>, s: &mut Bf16Scratch) {
    let (lk, d2) = (k.rows, s.d2);
    let Bf16Scratch { kt, row, krow, .. } = s;
    for key in 0..lk.div_ceil(PANEL) * PANEL {
        let (p, j) = (key / PANEL, key % PANEL);
        if key < lk {
            k.row_into(key, row);
            pairs_of(row, krow);
        } else {
            krow.fill(0);
        }
        for (i, w) in krow.iter().enumerate() {
            kt[(p * d2 + i) * PANEL + j] = *w;
        }
    }
}

/// Rounds V into pairs of keys (zero past Lk, to a whole panel).
pub(crate) fn pack_v(v: &Mat<'_>, s: &mut Bf16Scratch) {
    let (lk, dv) = (v.rows, v.cols);
    let at = |j: usize, c: usize| {
        if j < lk {
            v.data[v.offset + j * v.row_stride + c * v.col_stride]
        } else {
            0.0
        }
    };
    for jj in 0..lk.div_ceil(PANEL) * PANEL / 2 {
        for c in 0..dv {
            s.v[jj * dv + c] = pair(at(2 * jj, c), at(2 * jj + 1, c));
        }
    }
}

/// Rounds the gathered ROWS × d query block (`qb`) into `qq`.
pub(crate) fn pack_q(qb: &[f32], d: usize, s: &mut Bf16Scratch) {
    let d2 = s.d2;
    for r in 0..ROWS {
        pairs_of(&qb[r * d..(r + 1) * d], &mut s.qq[r * d2..(r + 1) * d2]);
    }
}

/// The scores of one key block on the portable path: keys `c0..c0 + cols` into
/// `s[r·BLOCK_K + j]`; the reference the AVX-512 path equals bit for bit.
pub(crate) fn qk_scalar(b: &Bf16Scratch, c0: usize, cols: usize, s: &mut [f32]) {
    let d2 = b.d2;
    for r in 0..ROWS {
        let qrow = &b.qq[r * d2..(r + 1) * d2];
        for j in 0..cols {
            let key = c0 + j;
            let (p, jj) = (key / PANEL, key % PANEL);
            let mut acc = 0f32;
            for (i, q) in qrow.iter().enumerate() {
                acc = dot2(acc, *q, b.kt[(p * d2 + i) * PANEL + jj]);
            }
            s[r * BLOCK_K + j] = acc;
        }
    }
}

/// The probabilities of one block (`s`, keys 0..cols of each row) as pairs into `pp`, zero
/// past cols.
pub(crate) fn pack_p(s: &[f32], cols: usize, pp: &mut [u32]) {
    for r in 0..ROWS {
        let row = &s[r * BLOCK_K..r * BLOCK_K + cols];
        let dst = &mut pp[r * P_PAIRS..r * P_PAIRS + cols.div_ceil(2)];
        for (jj, w) in dst.iter_mut().enumerate() {
            let a = row[2 * jj];
            let b = if 2 * jj + 1 < cols {
                row[2 * jj + 1]
            } else {
                0.0
            };
            *w = pair(a, b);
        }
    }
}

/// `o = o·alpha + P·V` for one block on the portable path (keys c0.. of V, `cols` of them).
pub(crate) fn pv_scalar(
    b: &Bf16Scratch,
    c0: usize,
    cols: usize,
    dv: usize,
    o: &mut [f32],
    alpha: &[f32; ROWS],
) {
    let v = &b.v[c0 / 2 * dv..];
    for r in 0..ROWS {
        let prow = &b.pp[r * P_PAIRS..r * P_PAIRS + cols.div_ceil(2)];
        for (c, x) in o[r * dv..(r + 1) * dv].iter_mut().enumerate() {
            let mut acc = *x * alpha[r];
            for (jj, p) in prow.iter().enumerate() {
                acc = dot2(acc, *p, v[jj * dv + c]);
            }
            *x = acc;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(target_arch = "x86_64")]
    fn rng(seed: u64) -> impl FnMut() -> f32 {
        let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 23) as f32 * 2.0 - 1.0
        }
    }

    /// The AVX-512 BF16 packing, scores, probabilities and `P·V` give the portable code's
    /// bits, on odd shapes (an odd head dim, key counts across panel and block edges, an odd
    /// last block, a 16-wide value dim).
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx512_bf16_equals_the_portable_code_bit_for_bit() {
        use super::super::{avx512, bf16_path, KernelPath};
        if bf16_path(KernelPath::Avx512, 16) != KernelPath::Avx512 {
            eprintln!("no AVX-512 BF16 on this CPU: nothing to compare");
            return;
        }
        for (i, &(lk, d, dv)) in [(1, 32, 16), (17, 7, 32), (131, 32, 32), (300, 13, 48)]
            .iter()
            .enumerate()
        {
            let mut r = rng(i as u64 + 1);
            let kd: Vec<f32> = (0..lk * d).map(|_| 3.0 * r()).collect();
            let vd: Vec<f32> = (0..lk * dv).map(|_| r()).collect();
            let qb: Vec<f32> = (0..ROWS * d).map(|_| 2.0 * r()).collect();
            let (k, v) = (Mat::dense(&kd, lk, d), Mat::dense(&vd, lk, dv));
            let (mut want, mut got) = (Bf16Scratch::new(lk, d, dv), Bf16Scratch::new(lk, d, dv));
            pack_k(&k, &mut want);
            pack_v(&v, &mut want);
            pack_q(&qb, d, &mut want);
            // SAFETY: the CPU has AVX-512 BF16 (checked above); the views are dense and in
            // bounds, dv a multiple of 16, the scratch sized for them.
            unsafe {
                avx512::pack_k_bf16(&k, &mut got);
                avx512::pack_v_bf16(&v, &mut got);
                avx512::pack_q_bf16(&qb, d, &mut got);
            }
            assert_eq!(got.kt, want.kt, "K: Lk {lk} d {d}");
            assert_eq!(got.v, want.v, "V: Lk {lk} dv {dv}");
            assert_eq!(got.qq, want.qq, "Q: d {d}");
            // The running softmax state, carried from block to block on both sides.
            let (mut m0, mut l0) = ([f32::NEG_INFINITY; ROWS], [0f32; ROWS]);
            let (mut m1, mut l1) = (m0, l0);
            for c0 in (0..lk).step_by(BLOCK_K) {
                let cols = BLOCK_K.min(lk - c0);
                let (mut s0, mut s1) = (vec![0f32; ROWS * BLOCK_K], vec![0f32; ROWS * BLOCK_K]);
                qk_scalar(&want, c0, cols, &mut s0);
                // SAFETY: as above; the panels of keys c0.. exist, s1 is ROWS·BLOCK_K.
                unsafe {
                    avx512::qk_bf16(
                        got.qq.as_ptr(),
                        got.kt.as_ptr().add(c0 * got.d2),
                        got.d2,
                        cols.div_ceil(PANEL),
                        s1.as_mut_ptr(),
                    )
                };
                for r in 0..ROWS {
                    let row = r * BLOCK_K..r * BLOCK_K + cols;
                    let bits = |s: &[f32]| s.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(&s1[row.clone()]), bits(&s0[row]), "scores, Lk {lk}");
                }
                // The softmax in place on the f32 scores then rounded into pairs, against the
                // one that writes the pairs itself: the same pairs, maxima, sums and factors.
                // SAFETY: s0 and s1 are ROWS·BLOCK_K, pp ROWS·P_PAIRS, cols ≤ BLOCK_K.
                let (a0, a1) = unsafe {
                    (
                        avx512::softmax_block(s0.as_mut_ptr(), cols, &mut m0, &mut l0),
                        avx512::softmax_block_bf16(
                            s1.as_ptr(),
                            cols,
                            &mut m1,
                            &mut l1,
                            got.pp.as_mut_ptr(),
                        ),
                    )
                };
                pack_p(&s0, cols, &mut want.pp);
                for r in 0..ROWS {
                    let row = r * P_PAIRS..r * P_PAIRS + cols.div_ceil(2);
                    assert_eq!(got.pp[row.clone()], want.pp[row], "P, Lk {lk}");
                }
                let bits = |s: &[f32]| s.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&a1), bits(&a0), "rescale factors, Lk {lk}");
                assert_eq!(
                    (bits(&m1), bits(&l1)),
                    (bits(&m0), bits(&l0)),
                    "max, sum, Lk {lk}"
                );
                let alpha = a0;
                let o0: Vec<f32> = (0..ROWS * dv).map(|_| r()).collect();
                let mut o1 = o0.clone();
                let mut o0 = o0;
                pv_scalar(&want, c0, cols, dv, &mut o0, &alpha);
                // SAFETY: pp holds this block's pairs, V the pairs of keys c0.., o ROWS·dv.
                unsafe {
                    avx512::pv_bf16(
                        got.pp.as_ptr(),
                        got.v.as_ptr().add(c0 / 2 * dv),
                        cols,
                        dv,
                        o1.as_mut_ptr(),
                        &alpha,
                    )
                };
                let bits = |s: &[f32]| s.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&o1), bits(&o0), "P·V, Lk {lk} dv {dv}");
            }
        }
    }

    #[test]
    fn rounding_is_to_nearest_even() {
        // 1 + 2⁻⁸ is halfway between 1 and 1 + 2⁻⁷: to the even one, 1.
        assert_eq!(to_bf16(1.0 + 1.0 / 256.0), to_bf16(1.0));
        // 1 + 3·2⁻⁸ is halfway between 1 + 2⁻⁷ and 1 + 2⁻⁶: up, to the even one.
        assert_eq!(lo(to_bf16(1.0 + 3.0 / 256.0)), 1.0 + 4.0 / 256.0);
        assert_eq!(lo(to_bf16(-2.5)), -2.5);
        assert_eq!(to_bf16(1e-40), 0);
        assert_eq!(to_bf16(-1e-40), 0x8000);
        assert!(lo(to_bf16(f32::NAN)).is_nan());
        assert_eq!(lo(to_bf16(f32::INFINITY)), f32::INFINITY);
        assert_eq!(lo(to_bf16(f32::MAX)), f32::INFINITY);
    }

    #[test]
    fn dot2_adds_the_high_product_first() {
        // acc = 1, hi·hi = 2⁻²⁴ (half an ulp of 1: lost on its own), lo·lo = 2⁻²⁴: in that
        // order both are lost; summed first they would not be.
        let tiny = 2f32.powi(-12);
        let a = pair(tiny, tiny);
        assert_eq!(dot2(1.0, a, a), 1.0);
        assert_eq!(dot2(0.0, pair(2.0, 3.0), pair(5.0, 7.0)), 31.0);
    }
}
