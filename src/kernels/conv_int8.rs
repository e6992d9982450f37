//! The integer path of a convolution over an unfolded band (the layout of
//! [`super::unfold::unfold_rows`]: K = C·kh·kw rows × pixels, pixels contiguous):
//! `y[o, p] = f32(Σ_k q(x[k, p]) · w[o, k]) · s[o] + b[o]` (then an optional ReLU), with
//! `q(x) = clamp(round_half_even(x · x_scale), −128, 127)` and w int8.
//!
//! This is what `python/quantize.py` writes for a dense convolution and tract runs as
//! `QuantizeLinear → ConvInteger → Cast → Mul(sx·sw) → Add(b)`: the sums are exact
//! integers and the rescale and bias the same two f32 roundings as tract's Mul and Add, so
//! every path gives tract's bits.
//!
//! Pixels lie in the vector lanes, as in the f32 1×1 kernel ([`super::pointwise`]); the
//! reduction runs over k, four at a time:
//! * The quads: each pixel's four consecutive k as the four bytes of one u32, shifted to
//!   u8 (`q + 128`): `quads[g·n + p]` holds k = 4g … 4g + 3 (128, i.e. q = 0, past K).
//!   On AVX-512 and AVX2 they are gathered from the image quantized once into bytes
//!   ([`quantize_plane`], then [`unfold_pack`] per band: the `plane` module); elsewhere
//!   [`pack`] quantizes an f32 unfolded band, and a 1×1 band is packed from the image in
//!   place ([`pack_rows`]). All give the same quads.
//! * **AVX-512 VNNI**: one `vpdpbusd` multiplies 16 pixels' quads by an output channel's
//!   four weights (broadcast) and adds the four products into each pixel's i32 lane. A
//!   tile is 8 output channels × 32 pixels (16 accumulators); `128 · Σ_k w[o, k]` comes off
//!   in the epilogue — exact.
//! * **AVX2** (7-bit weights, |w| ≤ 63): `vpmaddubsw` adds pairs of u8 × s8 products into
//!   i16 (at most 255 · 63 · 2 = 32130: no saturation), `vpmaddwd` by ones the pairs of
//!   pairs into i32. 4 output channels × 16 pixels. A layer with wider weights runs the
//!   portable path.
//! * **Portable**: the same sums in i32 on any target.
//!
//! No aarch64 kernel yet: where the CPU has no fast path here, `model::conv_int8` runs the
//! f32 convolution on the same weights instead (and reports it), not this loop.

use super::linear_int8::{quantize, Int8Path};

mod plane;
pub use plane::{fused_unfold, quantize_plane, quantize_plane_on, unfold_pack, unfold_pack_on};

/// k values per quad (what `vpdpbusd` and `vpmaddubsw` + `vpmaddwd` sum per lane).
const GROUP: usize = 4;
/// The largest |w| of 7-bit weights (see the AVX2 path).
const NARROW_MAX: i8 = 63;

/// Why weights or a call were refused (checked before anything is written).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvInt8Error(pub &'static str);

impl std::fmt::Display for ConvInt8Error {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.0)
    }
}

impl std::error::Error for ConvInt8Error {}

/// O × K int8 weights, packed four k to an i32, with the activation scale, the
/// per-channel rescale and bias, and whether a ReLU follows.
#[derive(Debug, Clone, PartialEq)]
pub struct ConvQuantWeights {
    o: usize,
    k: usize,
    /// `w[o, k]` as given (row major).
    w: Vec<i8>,
    /// `quads[o·G + g]`: bytes `w[o, 4g + j]` for j = 0 … 3 (little endian; 0 past K).
    quads: Vec<i32>,
    /// `128 · Σ_k w[o, k]`: the u8 shift's correction.
    shift: Vec<i32>,
    /// Multiplier of x before rounding (tract's `QuantizeLinearI8::scale`, 1/sx).
    x_scale: f32,
    /// `sx · sw[o]`.
    scale: Vec<f32>,
    bias: Vec<f32>,
    relu: bool,
    /// Every |w| ≤ 63: the AVX2 path is exact.
    narrow: bool,
}

impl ConvQuantWeights {
    /// `w` is O × K (the OIHW tensor's rows), `scale` and `bias` O values each.
    pub fn new(
        o: usize,
        k: usize,
        w: &[i8],
        x_scale: f32,
        scale: &[f32],
        bias: &[f32],
    ) -> Result<ConvQuantWeights, ConvInt8Error> {
        if o == 0 || k == 0 || o.checked_mul(k) != Some(w.len()) {
            return Err(ConvInt8Error("weights are not O × K"));
        }
        if scale.len() != o || bias.len() != o {
            return Err(ConvInt8Error("scale or bias is not O values"));
        }
        if !(x_scale.is_finite() && x_scale > 0.0)
            || scale.iter().any(|s| !(s.is_finite() && *s > 0.0))
        {
            return Err(ConvInt8Error("a scale is not finite and positive"));
        }
        if bias.iter().any(|b| !b.is_finite()) {
            return Err(ConvInt8Error("a bias is not finite"));
        }
        let g = k.div_ceil(GROUP);
        let mut quads = vec![0i32; o * g];
        for (r, row) in w.chunks_exact(k).enumerate() {
            for (i, v) in row.iter().enumerate() {
                quads[r * g + i / GROUP] |= ((*v as u8) as i32) << (8 * (i % GROUP));
            }
        }
        let shift = w
            .chunks_exact(k)
            .map(|row| 128 * row.iter().map(|v| *v as i32).sum::<i32>())
            .collect();
        Ok(ConvQuantWeights {
            o,
            k,
            w: w.to_vec(),
            quads,
            shift,
            x_scale,
            scale: scale.to_vec(),
            bias: bias.to_vec(),
            relu: false,
            narrow: w.iter().all(|v| (-NARROW_MAX..=NARROW_MAX).contains(v)),
        })
    }

    /// The same weights with a ReLU after the bias (`y > 0 ? y : 0`, as tract's on x86).
    pub fn with_relu(mut self) -> ConvQuantWeights {
        self.relu = true;
        self
    }

    pub fn relu(&self) -> bool {
        self.relu
    }

    pub fn outputs(&self) -> usize {
        self.o
    }

    pub fn inputs(&self) -> usize {
        self.k
    }

    /// Quads per pixel (K / 4 rounded up): the length of a band's packed column.
    pub fn groups(&self) -> usize {
        self.k.div_ceil(GROUP)
    }

    pub fn x_scale(&self) -> f32 {
        self.x_scale
    }

    /// The real weight `w[o, k] · sw[o]` (`s[o] · x_scale`, since s = sx · sw and x_scale =
    /// 1/sx): what the f32 convolution on the same weights multiplies by.
    pub fn dequantized(&self, o: usize, k: usize) -> f32 {
        self.w[o * self.k + k] as f32 * (self.scale[o] * self.x_scale)
    }

    pub fn bias(&self) -> &[f32] {
        &self.bias
    }

    /// `w[o, k]`.
    pub fn w(&self, o: usize, k: usize) -> i8 {
        self.w[o * self.k + k]
    }

    /// `sx · sw[o]` per output channel.
    pub fn scale(&self) -> &[f32] {
        &self.scale
    }

    /// The path these weights run on `path`: AVX2 only with 7-bit weights.
    pub fn path_for(&self, path: Int8Path) -> Int8Path {
        match path {
            Int8Path::Avx512Vnni if path.supported() => path,
            Int8Path::Avx2 | Int8Path::Avx2U8 if path.supported() && self.narrow => {
                Int8Path::Avx2U8
            }
            _ => Int8Path::Portable,
        }
    }

    #[inline(always)]
    fn finish(&self, acc: i32, o: usize) -> f32 {
        let y = acc as f32 * self.scale[o] + self.bias[o];
        // x86's `maxps(y, 0)`: NaN and −0 give +0.
        if self.relu && y.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
            0.0
        } else {
            y
        }
    }
}

/// Quantizes a band `x` (K rows × `n` pixels) into `quads` (G rows × n, see the module
/// docs). Checks the lengths before writing.
pub fn pack(
    w: &ConvQuantWeights,
    x: &[f32],
    n: usize,
    quads: &mut [u32],
) -> Result<(), ConvInt8Error> {
    pack_on(super::cpu::KernelPath::detect(), w, x, n, n, quads)
}

/// [`pack`] of `n` pixels of K rows that lie `stride` floats apart: a 1×1 convolution's
/// band read in place from its image (`x` starts at the band's first pixel of channel 0).
pub fn pack_rows(
    w: &ConvQuantWeights,
    x: &[f32],
    n: usize,
    stride: usize,
    quads: &mut [u32],
) -> Result<(), ConvInt8Error> {
    pack_on(super::cpu::KernelPath::detect(), w, x, n, stride, quads)
}

/// [`pack_rows`] on the vector width of `path` (where the CPU has it; the portable loop
/// otherwise): every path writes the same quads.
pub fn pack_on(
    path: super::cpu::KernelPath,
    w: &ConvQuantWeights,
    x: &[f32],
    n: usize,
    stride: usize,
    quads: &mut [u32],
) -> Result<(), ConvInt8Error> {
    let (k, g) = (w.k, w.groups());
    // The last row's n pixels end at (K − 1) · stride + n.
    let end = k
        .checked_sub(1)
        .and_then(|r| r.checked_mul(stride))
        .and_then(|e| e.checked_add(n));
    if stride < n || end.is_none_or(|e| e > x.len()) || g.checked_mul(n) != Some(quads.len()) {
        return Err(ConvInt8Error(
            "band or quads of another size than K rows of n (at the stride) / G × n",
        ));
    }
    let s = w.x_scale;
    let path = if path.supported() {
        path
    } else {
        super::cpu::KernelPath::Scalar
    };
    match path {
        #[cfg(target_arch = "x86_64")]
        super::cpu::KernelPath::Avx512 if std::is_x86_feature_detected!("avx512bw") => {
            // SAFETY: AVX-512F/BW present (checked); lengths checked above.
            unsafe { avx512::pack(x, k, n, stride, s, quads) };
            pack_columns(x, k, n, stride, s, quads, n / 16 * 16);
        }
        #[cfg(target_arch = "x86_64")]
        super::cpu::KernelPath::Avx512 | super::cpu::KernelPath::Avx2 => {
            // SAFETY: AVX2 present (both paths imply it); lengths checked above.
            unsafe { avx2::pack(x, k, n, stride, s, quads) };
            pack_columns(x, k, n, stride, s, quads, n / 8 * 8);
        }
        _ => pack_columns(x, k, n, stride, s, quads, 0),
    }
    Ok(())
}

/// The portable packing of the pixels `from..n` of every quad row (all of them from 0;
/// the last ones after the vector loops).
fn pack_columns(
    x: &[f32],
    k: usize,
    n: usize,
    stride: usize,
    s: f32,
    quads: &mut [u32],
    from: usize,
) {
    for (gi, row) in quads.chunks_exact_mut(n).enumerate() {
        for (p, q) in row.iter_mut().enumerate().skip(from) {
            let mut v = 0u32;
            for j in 0..GROUP {
                let kk = gi * GROUP + j;
                let b = if kk < k {
                    byte(x[kk * stride + p], s)
                } else {
                    128
                };
                v |= b << (8 * j);
            }
            *q = v;
        }
    }
}

#[inline(always)]
fn byte(x: f32, s: f32) -> u32 {
    (quantize(x, s) as i32 + 128) as u32
}

/// `out[o · os + p] = y[o, p]` for the band's `n` pixels from its `quads` (see [`pack`]), on
/// `path` (what [`ConvQuantWeights::path_for`] allows; the portable loop otherwise). Checks
/// the lengths before writing.
pub fn product(
    w: &ConvQuantWeights,
    path: Int8Path,
    quads: &[u32],
    n: usize,
    out: &mut [f32],
    os: usize,
) -> Result<(), ConvInt8Error> {
    if w.groups().checked_mul(n) != Some(quads.len()) {
        return Err(ConvInt8Error("quads of another size than G × n"));
    }
    if os < n
        || (w.o - 1)
            .checked_mul(os)
            .and_then(|v| v.checked_add(n))
            .is_none_or(|v| v > out.len())
    {
        return Err(ConvInt8Error("output rows do not fit O × n at the stride"));
    }
    if n == 0 {
        return Ok(());
    }
    match w.path_for(path) {
        #[cfg(target_arch = "x86_64")]
        Int8Path::Avx512Vnni => {
            // SAFETY: AVX-512F/BW/VNNI present (`path_for` checked `supported`); quads is
            // G × n and out holds O rows of n at stride os (checked above).
            unsafe { vnni::run(w, quads, n, out, os) }
        }
        #[cfg(target_arch = "x86_64")]
        Int8Path::Avx2U8 => {
            // SAFETY: AVX2 present and every |w| ≤ 63 (`path_for`); shapes as above.
            unsafe { avx2::run(w, quads, n, out, os) }
        }
        _ => portable(w, quads, n, out, os),
    }
    Ok(())
}

fn portable(w: &ConvQuantWeights, quads: &[u32], n: usize, out: &mut [f32], os: usize) {
    let g = w.groups();
    for o in 0..w.o {
        let wq = &w.quads[o * g..(o + 1) * g];
        for p in 0..n {
            let mut acc = 0i32;
            for (gi, wv) in wq.iter().enumerate() {
                let xv = quads[gi * n + p];
                for j in 0..GROUP {
                    let xb = ((xv >> (8 * j)) & 0xff) as i32;
                    let wb = (wv >> (8 * j)) as i8 as i32;
                    acc += xb * wb;
                }
            }
            out[o * os + p] = w.finish(acc - w.shift[o], o);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::*;
    use std::arch::x86_64::*;

    /// 16 pixels at a time (the pixels past the last multiple of 16 are left to the
    /// caller): the four rows of a quad quantized as tract rounds (x · s, then round half
    /// to even: `vcvtps2dq` under the default rounding mode; clamped in f32 first, NaN to 0
    /// as Rust's `as i32` makes it), shifted to u8 and shifted into their bytes.
    ///
    /// # Safety
    /// AVX-512F/BW present; x holds k rows of n at `stride` ≥ n, quads G × n.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub(super) unsafe fn pack(
        x: &[f32],
        k: usize,
        n: usize,
        stride: usize,
        s: f32,
        quads: &mut [u32],
    ) {
        let g = k.div_ceil(GROUP);
        let full = n / 16 * 16;
        // SAFETY: loads read x[kk·stride + p .. + 16] with kk < k and p + 16 ≤ full ≤ n;
        // stores write quads[gi·n + p .. + 16] with gi < G, the same bound.
        unsafe {
            let sv = _mm512_set1_ps(s);
            let (lo, hi) = (_mm512_set1_ps(-128.0), _mm512_set1_ps(127.0));
            let off = _mm512_set1_epi32(128);
            let mask8 = _mm512_set1_epi32(0xff);
            for gi in 0..g {
                let mut p = 0;
                while p < full {
                    let mut v = _mm512_setzero_si512();
                    for j in 0..GROUP {
                        let kk = gi * GROUP + j;
                        let b = if kk < k {
                            let f =
                                _mm512_mul_ps(_mm512_loadu_ps(x.as_ptr().add(kk * stride + p)), sv);
                            let nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(f, f);
                            let f =
                                _mm512_maskz_mov_ps(!nan, _mm512_min_ps(_mm512_max_ps(f, lo), hi));
                            _mm512_and_si512(_mm512_add_epi32(_mm512_cvtps_epi32(f), off), mask8)
                        } else {
                            off
                        };
                        v = _mm512_or_si512(
                            v,
                            _mm512_sllv_epi32(b, _mm512_set1_epi32(8 * j as i32)),
                        );
                    }
                    _mm512_storeu_si512(quads.as_mut_ptr().add(gi * n + p) as *mut __m512i, v);
                    p += 16;
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod vnni {
    use super::*;
    use std::arch::x86_64::*;

    /// R output channels (from `o0`) × 32 pixels (from `p0`; `valid` of them, masked).
    ///
    /// # Safety
    /// AVX-512F/BW/VNNI present; quads is G × n with p0 + valid ≤ n, out holds rows o0 …
    /// o0 + R − 1 at stride os with p0 + valid ≤ os.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    unsafe fn tile<const R: usize>(
        w: &ConvQuantWeights,
        quads: &[u32],
        n: usize,
        o0: usize,
        p0: usize,
        valid: usize,
        out: &mut [f32],
        os: usize,
    ) {
        let g = w.groups();
        let m0: __mmask16 = if valid >= 16 {
            0xffff
        } else {
            (1u16 << valid) - 1
        };
        let m1: __mmask16 = if valid >= 32 {
            0xffff
        } else if valid > 16 {
            (1u16 << (valid - 16)) - 1
        } else {
            0
        };
        // SAFETY: every load reads quads[gi·n + p0 ..] under the masks (p0 + valid ≤ n),
        // every weight index is below (o0 + R)·G, every store writes row o < O at p0 +
        // valid ≤ os under the masks.
        unsafe {
            let mut acc = [[_mm512_setzero_si512(); 2]; R];
            let wq = w.quads.as_ptr().add(o0 * g);
            for gi in 0..g {
                let row = quads.as_ptr().add(gi * n + p0) as *const i32;
                let x0 = _mm512_maskz_loadu_epi32(m0, row);
                let x1 = _mm512_maskz_loadu_epi32(m1, row.add(16));
                for (r, a) in acc.iter_mut().enumerate() {
                    let wb = _mm512_set1_epi32(*wq.add(r * g + gi));
                    a[0] = _mm512_dpbusd_epi32(a[0], x0, wb);
                    a[1] = _mm512_dpbusd_epi32(a[1], x1, wb);
                }
            }
            for (r, a) in acc.iter().enumerate() {
                let o = o0 + r;
                let shift = _mm512_set1_epi32(w.shift[o]);
                let (s, b) = (_mm512_set1_ps(w.scale[o]), _mm512_set1_ps(w.bias[o]));
                let dst = out.as_mut_ptr().add(o * os + p0);
                for (h, m) in [(0, m0), (1, m1)] {
                    if m == 0 {
                        continue;
                    }
                    let y = _mm512_cvtepi32_ps(_mm512_sub_epi32(a[h], shift));
                    let mut y = _mm512_add_ps(_mm512_mul_ps(y, s), b);
                    if w.relu {
                        y = _mm512_max_ps(y, _mm512_setzero_ps());
                    }
                    _mm512_mask_storeu_ps(dst.add(16 * h), m, y);
                }
            }
        }
    }

    /// # Safety
    /// AVX-512F/BW/VNNI present; shapes as [`super::product`] checked.
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub(super) unsafe fn run(
        w: &ConvQuantWeights,
        quads: &[u32],
        n: usize,
        out: &mut [f32],
        os: usize,
    ) {
        for p0 in (0..n).step_by(32) {
            let valid = (n - p0).min(32);
            let mut o0 = 0;
            while o0 < w.o {
                let r = (w.o - o0).min(8);
                // SAFETY: rows o0 … o0 + r − 1 < O, pixels p0 + valid ≤ n (the contract).
                unsafe {
                    with_rows!(
                        r,
                        tile,
                        (w, quads, n, o0, p0, valid, out, os),
                        [1, 2, 3, 4, 5, 6, 7, 8]
                    );
                }
                o0 += r;
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::*;
    use std::arch::x86_64::*;

    /// [`super::avx512::pack`] 8 pixels at a time (the last `n % 8` left to the caller).
    ///
    /// # Safety
    /// AVX2 present; x holds k rows of n at `stride` ≥ n, quads G × n.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn pack(
        x: &[f32],
        k: usize,
        n: usize,
        stride: usize,
        s: f32,
        quads: &mut [u32],
    ) {
        let g = k.div_ceil(GROUP);
        let full = n / 8 * 8;
        // SAFETY: loads read x[kk·stride + p .. + 8] with kk < k and p + 8 ≤ full ≤ n;
        // stores write quads[gi·n + p .. + 8] with gi < G, the same bound.
        unsafe {
            let sv = _mm256_set1_ps(s);
            let (lo, hi) = (_mm256_set1_ps(-128.0), _mm256_set1_ps(127.0));
            let off = _mm256_set1_epi32(128);
            let mask8 = _mm256_set1_epi32(0xff);
            for gi in 0..g {
                let mut p = 0;
                while p < full {
                    let mut v = _mm256_setzero_si256();
                    for j in 0..GROUP {
                        let kk = gi * GROUP + j;
                        let b = if kk < k {
                            let f =
                                _mm256_mul_ps(_mm256_loadu_ps(x.as_ptr().add(kk * stride + p)), sv);
                            let nan = _mm256_cmp_ps::<_CMP_UNORD_Q>(f, f);
                            let f = _mm256_andnot_ps(nan, _mm256_min_ps(_mm256_max_ps(f, lo), hi));
                            _mm256_and_si256(_mm256_add_epi32(_mm256_cvtps_epi32(f), off), mask8)
                        } else {
                            off
                        };
                        v = _mm256_or_si256(
                            v,
                            _mm256_sllv_epi32(b, _mm256_set1_epi32(8 * j as i32)),
                        );
                    }
                    _mm256_storeu_si256(quads.as_mut_ptr().add(gi * n + p) as *mut __m256i, v);
                    p += 8;
                }
            }
        }
    }

    /// R output channels × 16 pixels (two registers of 8), `valid` of them.
    ///
    /// # Safety
    /// AVX2 present; every |w| ≤ 63; quads is G × n with p0 + valid ≤ n, out holds rows
    /// o0 … o0 + R − 1 at stride os with p0 + valid ≤ os.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn tile<const R: usize>(
        w: &ConvQuantWeights,
        quads: &[u32],
        n: usize,
        o0: usize,
        p0: usize,
        valid: usize,
        out: &mut [f32],
        os: usize,
    ) {
        let g = w.groups();
        // SAFETY: full loads only when all 16 pixels are valid; otherwise a copy of the
        // valid quads into a zeroed buffer; stores likewise.
        unsafe {
            let ones = _mm256_set1_epi16(1);
            let mut acc = [[_mm256_setzero_si256(); 2]; R];
            let wq = w.quads.as_ptr().add(o0 * g);
            for gi in 0..g {
                let row = quads.as_ptr().add(gi * n + p0);
                let (x0, x1) = if valid == 16 {
                    (
                        _mm256_loadu_si256(row as *const __m256i),
                        _mm256_loadu_si256(row.add(8) as *const __m256i),
                    )
                } else {
                    let mut tmp = [0u32; 16];
                    std::ptr::copy_nonoverlapping(row, tmp.as_mut_ptr(), valid);
                    (
                        _mm256_loadu_si256(tmp.as_ptr() as *const __m256i),
                        _mm256_loadu_si256(tmp.as_ptr().add(8) as *const __m256i),
                    )
                };
                for (r, a) in acc.iter_mut().enumerate() {
                    let wb = _mm256_set1_epi32(*wq.add(r * g + gi));
                    let s0 = _mm256_madd_epi16(_mm256_maddubs_epi16(x0, wb), ones);
                    let s1 = _mm256_madd_epi16(_mm256_maddubs_epi16(x1, wb), ones);
                    a[0] = _mm256_add_epi32(a[0], s0);
                    a[1] = _mm256_add_epi32(a[1], s1);
                }
            }
            for (r, a) in acc.iter().enumerate() {
                let o = o0 + r;
                let shift = _mm256_set1_epi32(w.shift[o]);
                let (s, b) = (_mm256_set1_ps(w.scale[o]), _mm256_set1_ps(w.bias[o]));
                let dst = out.as_mut_ptr().add(o * os + p0);
                let mut ys = [_mm256_setzero_ps(); 2];
                for (h, y) in ys.iter_mut().enumerate() {
                    let v = _mm256_cvtepi32_ps(_mm256_sub_epi32(a[h], shift));
                    *y = _mm256_add_ps(_mm256_mul_ps(v, s), b);
                    if w.relu {
                        *y = _mm256_max_ps(*y, _mm256_setzero_ps());
                    }
                }
                if valid == 16 {
                    _mm256_storeu_ps(dst, ys[0]);
                    _mm256_storeu_ps(dst.add(8), ys[1]);
                } else {
                    let mut tmp = [0f32; 16];
                    _mm256_storeu_ps(tmp.as_mut_ptr(), ys[0]);
                    _mm256_storeu_ps(tmp.as_mut_ptr().add(8), ys[1]);
                    std::ptr::copy_nonoverlapping(tmp.as_ptr(), dst, valid);
                }
            }
        }
    }

    /// # Safety
    /// AVX2 present, every |w| ≤ 63; shapes as [`super::product`] checked.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn run(
        w: &ConvQuantWeights,
        quads: &[u32],
        n: usize,
        out: &mut [f32],
        os: usize,
    ) {
        for p0 in (0..n).step_by(16) {
            let valid = (n - p0).min(16);
            let mut o0 = 0;
            while o0 < w.o {
                let r = (w.o - o0).min(4);
                // SAFETY: rows o0 … o0 + r − 1 < O, pixels p0 + valid ≤ n (the contract).
                unsafe {
                    with_rows!(r, tile, (w, quads, n, o0, p0, valid, out, os), [1, 2, 3, 4]);
                }
                o0 += r;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rand(n: usize, seed: &mut u64, scale: f32) -> Vec<f32> {
        (0..n)
            .map(|_| {
                *seed = seed
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((*seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 2.0 * scale
            })
            .collect()
    }

    fn weights(o: usize, k: usize, top: i8, seed: &mut u64, relu: bool) -> ConvQuantWeights {
        let w: Vec<i8> = rand(o * k, seed, top as f32 + 0.49)
            .iter()
            .map(|v| v.round().clamp(-(top as f32), top as f32) as i8)
            .collect();
        let scale: Vec<f32> = rand(o, seed, 1.0)
            .iter()
            .map(|v| 1e-3 + v.abs() * 1e-2)
            .collect();
        let bias = rand(o, seed, 0.5);
        let w = ConvQuantWeights::new(o, k, &w, 127.0 / 3.0, &scale, &bias).unwrap();
        if relu {
            w.with_relu()
        } else {
            w
        }
    }

    /// f64 reference of the quantized product (exact integer sums), then tract's two f32
    /// roundings.
    fn reference(w: &ConvQuantWeights, x: &[f32], n: usize) -> Vec<f32> {
        let mut y = vec![0f32; w.o * n];
        for o in 0..w.o {
            for p in 0..n {
                let mut acc = 0f64;
                for k in 0..w.k {
                    acc += quantize(x[k * n + p], w.x_scale) as f64 * w.w[o * w.k + k] as f64;
                }
                let v = (acc as i32) as f32 * w.scale[o] + w.bias[o];
                let keep = !w.relu || v.partial_cmp(&0.0) == Some(std::cmp::Ordering::Greater);
                y[o * n + p] = if keep { v } else { 0.0 };
            }
        }
        y
    }

    fn run(w: &ConvQuantWeights, path: Int8Path, x: &[f32], n: usize) -> Vec<f32> {
        let mut q = vec![0x5a5a_5a5a; w.groups() * n];
        pack(w, x, n, &mut q).unwrap();
        // Every vector width packs the same quads.
        for kp in super::super::cpu::KernelPath::all() {
            let mut other = vec![0xa5a5_a5a5; q.len()];
            pack_on(kp, w, x, n, n, &mut other).unwrap();
            assert_eq!(other, q, "pack on {kp:?}");
        }
        let mut y = vec![f32::NAN; w.o * n];
        product(w, path, &q, n, &mut y, n).unwrap();
        y
    }

    #[test]
    fn every_path_equals_the_exact_reference_bit_for_bit() {
        let mut seed = 5;
        let paths = [Int8Path::Portable, Int8Path::Avx2U8, Int8Path::Avx512Vnni];
        for (o, k, n) in [
            (16, 27, 69),
            (32, 144, 256),
            (3, 5, 1),
            (9, 13, 47),
            (8, 4, 32),
        ] {
            for (top, relu) in [(63, false), (63, true), (127, false)] {
                let w = weights(o, k, top, &mut seed, relu);
                // Values past the int8 range and exactly on rounding ties.
                let mut x = rand(k * n, &mut seed, 4.0);
                x[0] = 1.5 / w.x_scale;
                if x.len() > 2 {
                    x[1] = -2.5 / w.x_scale;
                    x[2] = 1e9;
                }
                let want = reference(&w, &x, n);
                for path in paths.into_iter().filter(|p| p.supported()) {
                    let got = run(&w, path, &x, n);
                    let same = got
                        .iter()
                        .zip(&want)
                        .all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(
                        same,
                        "{:?} o={o} k={k} n={n} top={top} relu={relu}",
                        w.path_for(path)
                    );
                }
            }
        }
    }

    /// A band read in place at its image's row stride packs as the same band copied out
    /// (every path; the band's last row ending at the image's end), and a stride below n or
    /// rows past the image are refused before anything is written.
    #[test]
    fn packing_rows_at_a_stride_equals_packing_the_band() {
        let mut seed = 33;
        for (k, n, stride, at) in [(16, 69, 200, 131), (5, 16, 16, 0), (9, 33, 40, 3)] {
            let w = weights(4, k, 63, &mut seed, false);
            let image = rand(k * stride, &mut seed, 4.0);
            let band: Vec<f32> = (0..k)
                .flat_map(|r| image[r * stride + at..r * stride + at + n].to_vec())
                .collect();
            let mut want = vec![0; w.groups() * n];
            pack(&w, &band, n, &mut want).unwrap();
            for kp in super::super::cpu::KernelPath::all() {
                let mut got = vec![0xa5a5_a5a5; want.len()];
                pack_on(kp, &w, &image[at..], n, stride, &mut got).unwrap();
                assert_eq!(got, want, "{kp:?} k={k} n={n} stride={stride}");
            }
            let mut untouched = vec![7u32; want.len()];
            assert!(pack_rows(&w, &image[at..], n, n - 1, &mut untouched).is_err());
            assert!(pack_rows(
                &w,
                &image[at + 1..at + 1 + (k - 1) * stride + n - 1],
                n,
                stride,
                &mut untouched
            )
            .is_err());
            assert!(untouched.iter().all(|&q| q == 7));
        }
    }

    #[test]
    fn unfolding_into_quads_equals_unfolding_then_packing() {
        use super::super::unfold::{unfold_rows, Window};
        let mut seed = 21;
        // (channels, input, kernel, stride, pad): the stems, odd sizes, stride 1, an
        // asymmetric window, no padding, a column stride the fused loop leaves alone.
        type Case = (usize, [usize; 2], [usize; 2], [usize; 2], [usize; 2]);
        let cases: [Case; 7] = [
            (3, [20, 37], [3, 3], [2, 2], [1, 1]),
            (16, [12, 40], [3, 3], [2, 2], [1, 1]),
            (5, [9, 13], [3, 3], [1, 1], [1, 1]),
            (2, [11, 35], [5, 3], [2, 1], [2, 1]),
            (4, [8, 33], [3, 3], [2, 2], [0, 0]),
            (3, [7, 70], [2, 4], [1, 2], [0, 3]),
            (2, [9, 20], [3, 3], [3, 3], [1, 1]),
        ];
        for (c, [h, wd], kernel, stride, pad) in cases {
            let out =
                |i: usize| (([h, wd][i] + 2 * pad[i]).saturating_sub(kernel[i])) / stride[i] + 1;
            let win = Window {
                kernel,
                stride,
                pad,
                input: [h, wd],
                output: [out(0), out(1)],
            };
            let k = c * win.taps();
            let w = weights(4, k, 63, &mut seed, false);
            let mut x = rand(c * h * wd, &mut seed, 4.0);
            x[3] = f32::NAN;
            x[5] = -1e30;
            let ow = win.output[1];
            for rows in [0..win.output[0], 1..win.output[0].min(3)] {
                let n = rows.len() * ow;
                let mut cols = vec![0f32; k * n];
                unfold_rows(&x, c, &win, rows.clone(), &mut cols).unwrap();
                let mut want = vec![0u32; w.groups() * n];
                pack(&w, &cols, n, &mut want).unwrap();
                let want_plane: Vec<u8> = x.iter().map(|v| byte(*v, w.x_scale) as u8).collect();
                for kp in super::super::cpu::KernelPath::all() {
                    let mut plane = vec![0u8; x.len()];
                    quantize_plane_on(kp, &w, &x, &mut plane).unwrap();
                    assert_eq!(plane, want_plane, "{kp:?}");
                    let mut got = vec![0x5a5a_5a5a; w.groups() * n];
                    let ran =
                        unfold_pack_on(kp, &w, &plane, c, &win, rows.clone(), &mut got).unwrap();
                    if ran {
                        assert_eq!(
                            got, want,
                            "{kp:?} c={c} {h}x{wd} {kernel:?} {stride:?} {pad:?} rows {rows:?}"
                        );
                    }
                    // The fused loops must not step aside where they claim to run: every
                    // column stride ≤ 2 on an x86 path this CPU has (AVX-512 or AVX2).
                    let x86 = cfg!(target_arch = "x86_64")
                        && kp.supported()
                        && matches!(
                            kp,
                            super::super::cpu::KernelPath::Avx512
                                | super::super::cpu::KernelPath::Avx2
                        );
                    assert_eq!(ran, x86 && stride[1] <= 2, "{kp:?} {stride:?}");
                }
            }
        }
        let w = weights(4, 27, 63, &mut seed, false);
        let win = Window {
            kernel: [3, 3],
            stride: [2, 2],
            pad: [1, 1],
            input: [8, 8],
            output: [4, 4],
        };
        let mut q = vec![0u32; 7 * 8];
        assert!(unfold_pack(&w, &[0; 3 * 64], 3, &win, 0..2, &mut q).is_ok());
        assert!(unfold_pack(&w, &[0; 3 * 63], 3, &win, 0..2, &mut q).is_err());
        assert!(unfold_pack(&w, &[0; 3 * 64], 3, &win, 0..3, &mut q).is_err());
        assert!(unfold_pack(&w, &[0; 3 * 64], 3, &win, 3..5, &mut q).is_err());
        assert!(quantize_plane(&w, &[0.0; 5], &mut [0; 4]).is_err());
    }

    #[test]
    fn the_avx2_path_is_taken_only_with_seven_bit_weights() {
        let mut seed = 9;
        let narrow = weights(4, 9, 63, &mut seed, false);
        let wide = weights(4, 9, 127, &mut seed, false);
        if Int8Path::Avx2.supported() {
            assert_eq!(narrow.path_for(Int8Path::Avx2), Int8Path::Avx2U8);
        }
        assert_eq!(wide.path_for(Int8Path::Avx2), Int8Path::Portable);
        assert_eq!(narrow.path_for(Int8Path::NeonDot), Int8Path::Portable);
    }

    #[test]
    fn bad_weights_and_buffers_are_refused() {
        let ok = |s: &[f32]| ConvQuantWeights::new(2, 2, &[1, 2, 3, 4], 1.0, s, &[0.0, 0.0]);
        assert!(ok(&[1.0, 1.0]).is_ok());
        assert!(ok(&[0.0, 1.0]).is_err());
        assert!(ok(&[f32::NAN, 1.0]).is_err());
        assert!(ok(&[1.0]).is_err());
        assert!(
            ConvQuantWeights::new(2, 2, &[1, 2, 3, 4], -1.0, &[1.0, 1.0], &[0.0, 0.0]).is_err()
        );
        assert!(ConvQuantWeights::new(2, 3, &[1, 2, 3, 4], 1.0, &[1.0, 1.0], &[0.0, 0.0]).is_err());
        let w = ok(&[1.0, 1.0]).unwrap();
        let mut q = vec![0u32; 3];
        assert!(pack(&w, &[0.0; 8], 4, &mut q).is_err());
        let q = vec![0u32; 4];
        let mut y = vec![0f32; 7];
        assert!(product(&w, Int8Path::Portable, &q, 4, &mut y, 4).is_err());
        assert!(product(&w, Int8Path::Portable, &q, 4, &mut y, 3).is_err());
    }
}
