//! The integer path of the linear layer: `y[m, n] = f32(Σ_k q(x[m, k]) · w[k, n]) · s[n]
//! (+ b[n])`, with `q(x) = clamp(round_half_even(x · x_scale), −128, 127)` and w int8.
//!
//! This is what `python/quantize.py` writes and tract runs as `QuantizeLinear →
//! MatMulInteger → Cast → Mul(sx·sw) → Add(b)`, as one pass over a row block: the
//! activations are quantized while the tile is in L1 (no int8 tensor in memory, no
//! standalone quantization node), the products accumulate exactly in i32, and the
//! rescale and bias are the same two f32 roundings as tract's Mul and Add, so the result is
//! bitwise tract's (the runtime's tests compare whole int8 networks).
//!
//! * **AVX-512 VNNI** (`vpdpbusd`: u8 × s8, four products into each i32 lane): the
//!   activations are shifted to u8 (`q + 128`) and `128 · Σ_k w[k, n]` is taken off in the
//!   epilogue — exact. 8 rows × 32 columns (16 accumulators). The activations are
//!   quantized 16 at a time (AVX-512F/BW/VL; the other x86 paths 32 at a time with AVX2).
//! * **AVX2** (`vpmaddubsw` then `vpmaddwd`): `vpmaddubsw` adds two u8 × s8 products into
//!   a *saturating* i16, so with 8-bit weights the u8 shift would overflow (255·127·2 >
//!   32767). Two schemes, chosen per layer at load from its weights:
//!   - **7-bit weights** (every |w| ≤ 63, what `quantize.py --weight-bits 7` writes):
//!     the activations as u8 (`q + 128`, as for VNNI) against w, a pair at most
//!     255·63·2 = 32130, exact; `128 · Σ_k w` comes off in the epilogue. Per four k of a
//!     row and 16 columns: one broadcast, two `vpmaddubsw`, two `vpmaddwd`, two adds.
//!     6 rows × 16 columns (`Int8Path::Avx2U8`).
//!   - **8-bit weights**: the sign of x moves onto w (`vpsignb`) and |x| ≤ 128 is the
//!     unsigned operand: a pair is at most 128·127·2 = 32512, exact — when no weight is
//!     −128 (`quantize.py` clips to ±127; a layer with a −128 weight runs the portable
//!     path, checked at load). A `vpabsb` per row and a `vpsignb` per register more than
//!     the 7-bit scheme. 4 rows × 16 columns.
//! * **aarch64 dot product** (`sdot`, FEAT_DotProd: s8 × s8, four products into each i32
//!   lane): the signed operands as they are, no shift, 6 rows × 16 columns (24
//!   accumulators). CPUs without FEAT_DotProd (Cortex-A72 and older) run the portable path.
//! * **Portable**: the same sums in i32 on any target (exact integers: every path gives
//!   the same bits).

use super::cpu::KernelPath;
use super::linear::LinearError;
use std::mem::MaybeUninit;

/// Columns per packed panel.
const PANEL: usize = 16;
/// k values per i32 lane (what `vpdpbusd` and `vpmaddubsw`+`vpmaddwd` sum).
const GROUP: usize = 4;
/// Rows of the largest tile.
pub(crate) const MAX_TILE_ROWS: usize = 8;
/// The largest |w| of 7-bit weights: 255 · 63 · 2 = 32130 fits `vpmaddubsw`'s i16.
const NARROW_MAX: i8 = 63;
/// Longest row (K) the quantized scratch of a tile holds.
pub(crate) const MAX_K: usize = 4096;

/// Which integer kernel a layer runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Int8Path {
    Portable,
    Avx2,
    /// AVX2 on a layer whose weights all fit 7 bits (chosen per layer by
    /// [`QuantWeights::path_for`], never detected as a CPU's path).
    Avx2U8,
    Avx512Vnni,
    NeonDot,
}

impl Int8Path {
    /// The fastest integer kernel this CPU runs (`NEXO_AVX512=0` rules out AVX-512 as for
    /// the f32 kernels).
    pub fn detect() -> Int8Path {
        match KernelPath::detect() {
            KernelPath::Avx512 if vnni() => Int8Path::Avx512Vnni,
            KernelPath::Avx512 | KernelPath::Avx2 => Int8Path::Avx2,
            KernelPath::Neon if super::cpu::uses_dotprod() => Int8Path::NeonDot,
            KernelPath::Scalar | KernelPath::Neon => Int8Path::Portable,
        }
    }

    /// Whether this CPU runs the path.
    pub fn supported(self) -> bool {
        match self {
            Int8Path::Portable => true,
            Int8Path::Avx2 | Int8Path::Avx2U8 => super::cpu::uses_avx2(),
            Int8Path::Avx512Vnni => super::cpu::uses_avx512() && vnni(),
            Int8Path::NeonDot => super::cpu::uses_neon() && super::cpu::uses_dotprod(),
        }
    }

    /// The name the runtime reports (`int8_kernel`).
    pub fn name(self) -> &'static str {
        match self {
            Int8Path::Portable => "portable",
            Int8Path::Avx2 => "avx2",
            Int8Path::Avx2U8 => "avx2-u8",
            Int8Path::Avx512Vnni => "avx512-vnni",
            Int8Path::NeonDot => "neon-dotprod",
        }
    }

    /// Whether the path is SIMD (faster than the f32 kernels); the portable path is not.
    pub fn is_fast(self) -> bool {
        self != Int8Path::Portable
    }

    /// Rows of the path's register tile.
    pub(crate) fn tile(self) -> usize {
        match self {
            Int8Path::Avx512Vnni => 8,
            Int8Path::NeonDot => 6,
            Int8Path::Avx2 => 4,
            Int8Path::Avx2U8 => 6,
            Int8Path::Portable => MAX_TILE_ROWS,
        }
    }
}

fn vnni() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512bw")
            && std::is_x86_feature_detected!("avx512vl")
            && std::is_x86_feature_detected!("avx512vnni")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// An int8 K × N weight matrix packed for the integer kernels, with the activation scale,
/// the per-column rescale and the bias.
#[derive(Debug, Clone, PartialEq)]
pub struct QuantWeights {
    k: usize,
    n: usize,
    /// Panel p, k-group g: 16 columns × 4 consecutive k,
    /// `panels[((p·G + g)·16 + j)·4 + i] = w[4g + i, 16p + j]` (zero past K and N).
    panels: Vec<i8>,
    /// `128 · Σ_k w[k, n]` per column (padded to whole panels): the VNNI shift's correction.
    shift: Vec<i32>,
    /// Multiplier of x before rounding (tract's `QuantizeLinearI8::scale`, 1/sx).
    x_scale: f32,
    /// `sx · sw[n]` per column, padded.
    scale: Vec<f32>,
    bias: Option<Vec<f32>>,
    /// Some weight is −128 (the AVX2 kernel's sign trick would overflow).
    has_min: bool,
    /// Every weight fits 7 bits (|w| ≤ 63): AVX2 can take the activations as u8.
    narrow: bool,
}

impl QuantWeights {
    /// Packs `w(k, n)`; `x_scale` multiplies x before rounding, `scale` has N values.
    pub fn new(
        k: usize,
        n: usize,
        w: impl Fn(usize, usize) -> i8,
        x_scale: f32,
        scale: &[f32],
        bias: Option<&[f32]>,
    ) -> Result<QuantWeights, LinearError> {
        if k == 0 || n == 0 {
            return Err(LinearError("no rows or columns"));
        }
        if k > MAX_K {
            return Err(LinearError("int8 rows longer than MAX_K"));
        }
        if scale.len() != n || bias.is_some_and(|b| b.len() != n) {
            return Err(LinearError("scale or bias is not N values"));
        }
        if !(x_scale.is_finite() && x_scale > 0.0) {
            return Err(LinearError("activation scale is not finite and positive"));
        }
        if scale.iter().any(|s| !s.is_finite()) {
            return Err(LinearError("a weight scale is not finite"));
        }
        let (pn, g) = (n.div_ceil(PANEL), k.div_ceil(GROUP));
        let mut panels = vec![0i8; pn * g * PANEL * GROUP];
        let mut shift = vec![0i32; pn * PANEL];
        let mut has_min = false;
        let mut narrow = true;
        for c in 0..n {
            let (p, j) = (c / PANEL, c % PANEL);
            let mut sum = 0i32;
            for kk in 0..k {
                let v = w(kk, c);
                has_min |= v == i8::MIN;
                narrow &= (-NARROW_MAX..=NARROW_MAX).contains(&v);
                sum += v as i32;
                panels[((p * g + kk / GROUP) * PANEL + j) * GROUP + kk % GROUP] = v;
            }
            shift[c] = 128 * sum;
        }
        let pad = |v: &[f32]| {
            let mut p = v.to_vec();
            p.resize(pn * PANEL, 0.0);
            p
        };
        Ok(QuantWeights {
            k,
            n,
            panels,
            shift,
            x_scale,
            scale: pad(scale),
            bias: bias.map(pad),
            has_min,
            narrow,
        })
    }

    pub fn k(&self) -> usize {
        self.k
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn has_bias(&self) -> bool {
        self.bias.is_some()
    }

    /// The weight at (k, n).
    pub fn w(&self, k: usize, n: usize) -> i8 {
        let g = self.k.div_ceil(GROUP);
        self.panels[(((n / PANEL) * g + k / GROUP) * PANEL + n % PANEL) * GROUP + k % GROUP]
    }

    /// The real-valued weight the integer product stands for, `w · sw[n]` (`sw = s[n] ·
    /// x_scale`): the f32 path of the same weights on a CPU without an integer kernel.
    pub fn dequantized(&self, k: usize, n: usize) -> f32 {
        self.w(k, n) as f32 * (self.scale[n] * self.x_scale)
    }

    /// The bias (N values) when the layer has one.
    pub fn bias(&self) -> Option<&[f32]> {
        self.bias.as_deref().map(|b| &b[..self.n])
    }

    /// The kernel this layer runs on `path`: on AVX2 the u8 scheme when its weights fit 7
    /// bits, the sign trick otherwise, and the portable kernel when the sign trick does
    /// not hold for its weights (a −128).
    pub fn path_for(&self, path: Int8Path) -> Int8Path {
        match path {
            Int8Path::Avx2 | Int8Path::Avx2U8 if self.narrow => Int8Path::Avx2U8,
            Int8Path::Avx2 | Int8Path::Avx2U8 if self.has_min => Int8Path::Portable,
            Int8Path::Avx2U8 => Int8Path::Avx2,
            _ => path,
        }
    }

    /// Whether every weight fits 7 bits (|w| ≤ 63).
    pub fn is_narrow(&self) -> bool {
        self.narrow
    }
}

/// tract's `quantize_linear_f32_i8` with zero point 0.
#[inline]
pub fn quantize(x: f32, x_scale: f32) -> i8 {
    (tract_onnx::tract_core::tract_data::prelude::round_ties_to_even(x * x_scale) as i32)
        .clamp(i8::MIN as i32, i8::MAX as i32) as i8
}

/// A tile's quantized rows: R rows of K padded to whole groups (zeros past K), written
/// before they are read (not zeroed: 32 KiB per tile would cost more than the tile).
#[repr(C, align(64))]
struct Quantized([MaybeUninit<i8>; MAX_TILE_ROWS * (MAX_K + GROUP)]);

/// `out = f32(q(x) · w) · s (+ b)` for `m` rows of x (m × K) into out (m × N), tile by tile
/// on `path` (unsupported paths fall back to the portable one). Allocates nothing.
pub fn product(w: &QuantWeights, path: Int8Path, x: &[f32], m: usize, out: &mut [f32]) {
    let path = w.path_for(if path.supported() {
        path
    } else {
        Int8Path::Portable
    });
    let (k, n) = (w.k, w.n);
    let kp = k.div_ceil(GROUP) * GROUP;
    let tile = path.tile();
    let mut q = Quantized([MaybeUninit::uninit(); MAX_TILE_ROWS * (MAX_K + GROUP)]);
    for t0 in (0..m).step_by(tile) {
        let tr = tile.min(m - t0);
        let xt = &x[t0 * k..(t0 + tr) * k];
        let qt = &mut q.0[..tr * kp];
        quantize_rows(path, xt, k, kp, w.x_scale, qt);
        // SAFETY: quantize_rows wrote all tr·kp bytes (k values and the zero padding of
        // each row).
        let qt = unsafe { &*(qt as *const [MaybeUninit<i8>] as *const [i8]) };
        let o = &mut out[t0 * n..(t0 + tr) * n];
        match path {
            #[cfg(target_arch = "x86_64")]
            Int8Path::Avx512Vnni => {
                // SAFETY: the CPU has AVX-512F/BW/VNNI (`supported`); qt is tr ≤ 8 rows of
                // kp bytes, o tr rows of N.
                unsafe { vnni::rows(w, qt, kp, tr, o) }
            }
            #[cfg(target_arch = "x86_64")]
            Int8Path::Avx2 => {
                // SAFETY: the CPU has AVX2 (`supported`); no weight is −128 (`path_for`);
                // qt is tr ≤ 4 rows of kp bytes, o tr rows of N.
                unsafe { avx2::rows(w, qt, kp, tr, o) }
            }
            #[cfg(target_arch = "x86_64")]
            Int8Path::Avx2U8 => {
                // SAFETY: the CPU has AVX2 (`supported`); every |w| ≤ 63 (`path_for`); qt
                // is tr ≤ 6 rows of kp bytes holding q + 128, o tr rows of N.
                unsafe { avx2::rows_u8(w, qt, kp, tr, o) }
            }
            #[cfg(target_arch = "aarch64")]
            Int8Path::NeonDot => {
                // SAFETY: the CPU has NEON and FEAT_DotProd (`supported`); qt is tr ≤ 6 rows
                // of kp bytes, o tr rows of N.
                unsafe { neondot::rows(w, qt, kp, tr, o) }
            }
            _ => portable_rows(w, qt, kp, tr, o),
        }
    }
}

/// Quantizes `rows` rows of K floats into rows of `kp` bytes (zero padded): signed q for
/// every path (the VNNI kernel flips the sign bit itself).
fn quantize_rows(
    path: Int8Path,
    x: &[f32],
    k: usize,
    kp: usize,
    s: f32,
    q: &mut [MaybeUninit<i8>],
) {
    // VNNI and AVX2's u8 scheme read u8 = q + 128 (the sign bit flipped; the zero padding
    // then reads 128, against zero weights).
    let flip = if matches!(path, Int8Path::Avx512Vnni | Int8Path::Avx2U8) {
        0x80u8
    } else {
        0
    };
    for (xr, qr) in x.chunks_exact(k).zip(q.chunks_exact_mut(kp)) {
        match path {
            #[cfg(target_arch = "x86_64")]
            Int8Path::Avx512Vnni => {
                // SAFETY: the path implies AVX-512F/BW/VL on this CPU; xr has k floats, qr
                // kp ≥ k bytes.
                unsafe { vnni::quantize_row(xr, s, qr, flip) }
            }
            #[cfg(target_arch = "x86_64")]
            Int8Path::Avx2 | Int8Path::Avx2U8 => {
                // SAFETY: both paths imply AVX2 on this CPU; xr has k floats, qr kp ≥ k bytes.
                unsafe { avx2::quantize_row(xr, s, qr, flip) }
            }
            _ => {
                for (d, v) in qr.iter_mut().zip(xr) {
                    d.write(quantize(*v, s));
                }
            }
        }
        qr[k..].iter_mut().for_each(|d| {
            d.write(flip as i8);
        });
    }
}

/// The epilogue of one output: tract's Cast, Mul and Add.
#[inline(always)]
fn finish(acc: i32, w: &QuantWeights, c: usize) -> f32 {
    let y = acc as f32 * w.scale[c];
    match &w.bias {
        Some(b) => y + b[c],
        None => y,
    }
}

fn portable_rows(w: &QuantWeights, q: &[i8], kp: usize, rows: usize, out: &mut [f32]) {
    let (k, n) = (w.k, w.n);
    for r in 0..rows {
        let qr = &q[r * kp..r * kp + k];
        for c in 0..n {
            let acc: i32 = qr
                .iter()
                .enumerate()
                .map(|(kk, v)| *v as i32 * w.w(kk, c) as i32)
                .sum();
            out[r * n + c] = finish(acc, w, c);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::*;
    use std::arch::x86_64::*;

    /// The epilogue of a tile in registers: tract's Cast, Mul and Add, then the store of
    /// `cols` floats per row. A macro, not a function: the accumulators stay in registers.
    macro_rules! store {
        ($w:expr, $acc:expr, $p:expr, $out:expr, $cols:expr) => {{
            let (n, c0) = ($w.n, $p * PANEL);
            let s0 = _mm256_loadu_ps($w.scale.as_ptr().add(c0));
            let s1 = _mm256_loadu_ps($w.scale.as_ptr().add(c0 + 8));
            let b = $w.bias.as_ref().map(|b| {
                (
                    _mm256_loadu_ps(b.as_ptr().add(c0)),
                    _mm256_loadu_ps(b.as_ptr().add(c0 + 8)),
                )
            });
            for (r, a) in $acc.iter().enumerate() {
                let mut y0 = _mm256_mul_ps(_mm256_cvtepi32_ps(a[0]), s0);
                let mut y1 = _mm256_mul_ps(_mm256_cvtepi32_ps(a[1]), s1);
                if let Some((b0, b1)) = b {
                    y0 = _mm256_add_ps(y0, b0);
                    y1 = _mm256_add_ps(y1, b1);
                }
                let dst = $out.as_mut_ptr().add(r * n + c0);
                if $cols == PANEL {
                    _mm256_storeu_ps(dst, y0);
                    _mm256_storeu_ps(dst.add(8), y1);
                } else {
                    let mut tmp = [0f32; PANEL];
                    _mm256_storeu_ps(tmp.as_mut_ptr(), y0);
                    _mm256_storeu_ps(tmp.as_mut_ptr().add(8), y1);
                    std::ptr::copy_nonoverlapping(tmp.as_ptr(), dst, $cols);
                }
            }
        }};
    }

    /// q = clamp(round_half_even(x · s)) for one row, 8 at a time. tract rounds with the
    /// `x + 2²³ − 2²³` trick, which is round-half-even under the default rounding mode —
    /// what `vcvtps2dq` does; the clamp happens in f32 first (so that out-of-range values
    /// do not wrap to i32::MIN) and NaN becomes 0 as Rust's `as i32` makes it.
    ///
    /// # Safety
    /// AVX2 present; `q.len() ≥ x.len()`.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn quantize_row(x: &[f32], s: f32, q: &mut [MaybeUninit<i8>], flip: u8) {
        let k = x.len();
        let (wide, full) = (k / 32 * 32, k / 8 * 8);
        // SAFETY: loads read x[i..i + 32] (i + 32 ≤ wide) or x[i..i + 8] (i + 8 ≤ full ≤ k);
        // stores write 32 or 8 bytes of q below the same bounds, and k ≤ q.len().
        unsafe {
            let sv = _mm256_set1_ps(s);
            let (lo, hi) = (_mm256_set1_ps(-128.0), _mm256_set1_ps(127.0));
            let to_i32 = |v: __m256| {
                let v = _mm256_mul_ps(v, sv);
                let nan = _mm256_cmp_ps::<_CMP_UNORD_Q>(v, v);
                _mm256_cvtps_epi32(_mm256_andnot_ps(
                    nan,
                    _mm256_min_ps(_mm256_max_ps(v, lo), hi),
                ))
            };
            // 32 at a time: two packs to i16 and one to i8 (values in range: no saturation)
            // interleave the four registers' halves, one permute puts them in order.
            let order = _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7);
            let fv = _mm256_set1_epi8(flip as i8);
            let mut i = 0;
            while i < wide {
                let p = x.as_ptr().add(i);
                let a = _mm256_packs_epi32(
                    to_i32(_mm256_loadu_ps(p)),
                    to_i32(_mm256_loadu_ps(p.add(8))),
                );
                let b = _mm256_packs_epi32(
                    to_i32(_mm256_loadu_ps(p.add(16))),
                    to_i32(_mm256_loadu_ps(p.add(24))),
                );
                let bytes = _mm256_permutevar8x32_epi32(_mm256_packs_epi16(a, b), order);
                _mm256_storeu_si256(
                    q.as_mut_ptr().add(i) as *mut __m256i,
                    _mm256_xor_si256(bytes, fv),
                );
                i += 32;
            }
            while i < full {
                let i32s = to_i32(_mm256_loadu_ps(x.as_ptr().add(i)));
                // 8 × i32 → 8 × i8.
                let w16 = _mm256_packs_epi32(i32s, i32s);
                let w16 = _mm256_permute4x64_epi64::<0b1000>(w16);
                let b8 = _mm256_packs_epi16(w16, w16);
                let lo64 =
                    _mm_cvtsi128_si64(_mm256_castsi256_si128(b8)) ^ i64::from_ne_bytes([flip; 8]);
                std::ptr::write_unaligned(q.as_mut_ptr().add(i) as *mut i64, lo64);
                i += 8;
            }
        }
        for i in full..k {
            q[i].write((quantize(x[i], s) as u8 ^ flip) as i8);
        }
    }

    /// R rows × one panel (16 columns), pairs of products into i16 and pairs of pairs into
    /// i32. With `U8` (7-bit weights): `Σ (q + 128)·w` (exact: ≤ 255·63·2), then `− 128·Σw`;
    /// without: `Σ |x|·(w·sign x)` (exact: |x| ≤ 128, |w| ≤ 127).
    ///
    /// # Safety
    /// AVX2 present; q holds R rows of kp bytes (q + 128 with `U8`); panel p exists; every
    /// |w| ≤ 63 with `U8`, no weight −128 without.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn tile<const R: usize, const U8: bool>(
        w: &QuantWeights,
        q: *const i8,
        kp: usize,
        p: usize,
        out: &mut [f32],
        cols: usize,
    ) {
        let g = kp / GROUP;
        // SAFETY: every pointer stays inside the buffers of the contract.
        unsafe {
            let base = w.panels.as_ptr().add(p * g * PANEL * GROUP);
            let ones = _mm256_set1_epi16(1);
            let mut acc = [[_mm256_setzero_si256(); 2]; R];
            for gg in 0..g {
                let w0 = _mm256_loadu_si256(base.add(gg * PANEL * GROUP) as *const __m256i);
                let w1 = _mm256_loadu_si256(base.add(gg * PANEL * GROUP + 32) as *const __m256i);
                for (r, a) in acc.iter_mut().enumerate() {
                    let xv = _mm256_set1_epi32(std::ptr::read_unaligned(
                        q.add(r * kp + gg * GROUP) as *const i32,
                    ));
                    let (p0, p1) = if U8 {
                        (_mm256_maddubs_epi16(xv, w0), _mm256_maddubs_epi16(xv, w1))
                    } else {
                        let ax = _mm256_abs_epi8(xv);
                        (
                            _mm256_maddubs_epi16(ax, _mm256_sign_epi8(w0, xv)),
                            _mm256_maddubs_epi16(ax, _mm256_sign_epi8(w1, xv)),
                        )
                    };
                    a[0] = _mm256_add_epi32(a[0], _mm256_madd_epi16(p0, ones));
                    a[1] = _mm256_add_epi32(a[1], _mm256_madd_epi16(p1, ones));
                }
            }
            if U8 {
                let c0 = p * PANEL;
                let sh0 = _mm256_loadu_si256(w.shift.as_ptr().add(c0) as *const __m256i);
                let sh1 = _mm256_loadu_si256(w.shift.as_ptr().add(c0 + 8) as *const __m256i);
                for a in acc.iter_mut() {
                    a[0] = _mm256_sub_epi32(a[0], sh0);
                    a[1] = _mm256_sub_epi32(a[1], sh1);
                }
            }
            // The panel's 16 scale and bias values exist (padded); the stores write `cols`
            // floats of each of the R rows of out.
            store!(w, acc, p, out, cols);
        }
    }

    /// All panels of `rows` (≤ 6) rows of a layer with 7-bit weights.
    ///
    /// # Safety
    /// AVX2 present; q is rows × kp bytes (q + 128), out rows × N; every |w| ≤ 63.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn rows_u8(
        w: &QuantWeights,
        q: &[i8],
        kp: usize,
        rows: usize,
        out: &mut [f32],
    ) {
        let qp = q.as_ptr();
        for p in 0..w.n.div_ceil(PANEL) {
            let cols = (w.n - p * PANEL).min(PANEL);
            // SAFETY: rows ≤ 6 rows of q and out; panel p exists.
            unsafe {
                with_rows!(
                    rows,
                    tile::<_, true>,
                    (w, qp, kp, p, out, cols),
                    [1, 2, 3, 4, 5, 6]
                );
            }
        }
    }

    /// All panels of `rows` (≤ 4) rows.
    ///
    /// # Safety
    /// AVX2 present; q is rows × kp bytes, out rows × N; no weight is −128.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn rows(w: &QuantWeights, q: &[i8], kp: usize, rows: usize, out: &mut [f32]) {
        let qp = q.as_ptr();
        for p in 0..w.n.div_ceil(PANEL) {
            let cols = (w.n - p * PANEL).min(PANEL);
            // SAFETY: rows ≤ 4 rows of q and out; panel p exists.
            unsafe {
                with_rows!(
                    rows,
                    tile::<_, false>,
                    (w, qp, kp, p, out, cols),
                    [1, 2, 3, 4]
                );
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod vnni {
    use super::*;
    use std::arch::x86_64::*;

    /// [`super::avx2::quantize_row`] 16 at a time, the last `k % 16` under a mask (no
    /// scalar tail): the same rounding (x · s, clamped in f32, NaN to 0, `vcvtps2dq`), the
    /// narrowing by `vpmovsdb` (in range after the clamp: it does not saturate).
    ///
    /// # Safety
    /// AVX-512F/BW/VL present (every VNNI CPU has them; `Int8Path::detect` checks);
    /// `q.len() ≥ x.len()`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(super) unsafe fn quantize_row(x: &[f32], s: f32, q: &mut [MaybeUninit<i8>], flip: u8) {
        let k = x.len();
        // SAFETY: loads and stores cover x[i..i + 16] / q[i..i + 16] for i + 16 ≤ k, and
        // the last chunk only its k − i valid lanes (masked: the others are neither read
        // nor written); k ≤ q.len().
        unsafe {
            let sv = _mm512_set1_ps(s);
            let (lo, hi) = (_mm512_set1_ps(-128.0), _mm512_set1_ps(127.0));
            let fv = _mm_set1_epi8(flip as i8);
            let mut i = 0;
            while i < k {
                let m: __mmask16 = if k - i >= 16 {
                    0xffff
                } else {
                    (1u16 << (k - i)) - 1
                };
                let v = _mm512_mul_ps(_mm512_maskz_loadu_ps(m, x.as_ptr().add(i)), sv);
                let nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(v, v);
                let v = _mm512_maskz_mov_ps(!nan, _mm512_min_ps(_mm512_max_ps(v, lo), hi));
                let b = _mm_xor_si128(_mm512_cvtsepi32_epi8(_mm512_cvtps_epi32(v)), fv);
                _mm_mask_storeu_epi8(q.as_mut_ptr().add(i) as *mut i8, m, b);
                i += 16;
            }
        }
    }

    /// R rows × two panels (32 columns) from panel p, or one when `TWO` is false:
    /// `Σ (q + 128)·w` by `vpdpbusd` (q holds q + 128 as u8: `quantize_rows` flipped the
    /// sign bits), then `− 128·Σw`.
    ///
    /// # Safety
    /// AVX-512F/BW/VNNI present; q holds R rows of kp bytes; panels p (and p + 1) exist;
    /// `out` holds R rows of N floats.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    unsafe fn tile<const R: usize, const TWO: bool>(
        w: &QuantWeights,
        q: *const i8,
        kp: usize,
        p: usize,
        out: &mut [f32],
        cols: usize,
    ) {
        let g = kp / GROUP;
        // SAFETY: every pointer stays inside the buffers of the contract.
        unsafe {
            let b0 = w.panels.as_ptr().add(p * g * PANEL * GROUP);
            let b1 = if TWO { b0.add(g * PANEL * GROUP) } else { b0 };
            let mut acc = [[_mm512_setzero_si512(); 2]; R];
            for gg in 0..g {
                let w0 = _mm512_loadu_si512(b0.add(gg * PANEL * GROUP) as *const _);
                let w1 = _mm512_loadu_si512(b1.add(gg * PANEL * GROUP) as *const _);
                for (r, a) in acc.iter_mut().enumerate() {
                    let xv = _mm512_set1_epi32(std::ptr::read_unaligned(
                        q.add(r * kp + gg * GROUP) as *const i32,
                    ));
                    a[0] = _mm512_dpbusd_epi32(a[0], xv, w0);
                    if TWO {
                        a[1] = _mm512_dpbusd_epi32(a[1], xv, w1);
                    }
                }
            }
            // Epilogue in registers: − 128·Σw, then tract's Cast, Mul and Add.
            let n = w.n;
            let bias = w.bias.as_ref().map(|b| b.as_ptr());
            for half in 0..(1 + TWO as usize) {
                let pp = p + half;
                let c0 = pp * PANEL;
                let left = cols - half * PANEL;
                let mask: __mmask16 = if left >= PANEL {
                    0xffff
                } else {
                    (1u16 << left) - 1
                };
                let shift = _mm512_loadu_si512(w.shift.as_ptr().add(c0) as *const _);
                let scale = _mm512_loadu_ps(w.scale.as_ptr().add(c0));
                let b = bias.map(|b| _mm512_loadu_ps(b.add(c0)));
                for (r, a) in acc.iter().enumerate() {
                    let y = _mm512_cvtepi32_ps(_mm512_sub_epi32(a[half], shift));
                    let mut y = _mm512_mul_ps(y, scale);
                    if let Some(b) = b {
                        y = _mm512_add_ps(y, b);
                    }
                    _mm512_mask_storeu_ps(out.as_mut_ptr().add(r * n + c0), mask, y);
                }
            }
        }
    }

    /// All panels of `rows` (≤ 8) rows, two at a time.
    ///
    /// # Safety
    /// AVX-512F/BW/VNNI present; q is rows × kp bytes, out rows × N.
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub(super) unsafe fn rows(w: &QuantWeights, q: &[i8], kp: usize, rows: usize, out: &mut [f32]) {
        let qp = q.as_ptr();
        let pn = w.n.div_ceil(PANEL);
        let mut p = 0;
        while p < pn {
            let cols = (w.n - p * PANEL).min(2 * PANEL);
            // SAFETY: rows ≤ 8 rows of q and out; panels p (and p + 1 when two) exist.
            unsafe {
                if p + 1 < pn {
                    with_rows!(
                        rows,
                        tile::<_, true>,
                        (w, qp, kp, p, out, cols),
                        [1, 2, 3, 4, 5, 6, 7, 8]
                    );
                    p += 2;
                } else {
                    with_rows!(
                        rows,
                        tile::<_, false>,
                        (w, qp, kp, p, out, cols),
                        [1, 2, 3, 4, 5, 6, 7, 8]
                    );
                    p += 1;
                }
            }
        }
    }
}

#[cfg(target_arch = "aarch64")]
mod neondot {
    use super::*;
    use std::arch::aarch64::*;

    /// `acc[l] += Σ_t w[4l + t] · x[4l + t]` over signed bytes (one `sdot`).
    ///
    /// # Safety
    /// The CPU has FEAT_DotProd.
    #[inline]
    #[target_feature(enable = "dotprod")]
    unsafe fn sdot(acc: int32x4_t, w: int8x16_t, x: int8x16_t) -> int32x4_t {
        let mut acc = acc;
        // SAFETY: a register-only instruction the CPU has (the contract). The intrinsic
        // `vdotq_s32` is not stable Rust yet, hence the assembly.
        unsafe {
            std::arch::asm!(
                "sdot {a:v}.4s, {w:v}.16b, {x:v}.16b",
                a = inout(vreg) acc,
                w = in(vreg) w,
                x = in(vreg) x,
                options(pure, nomem, nostack),
            );
        }
        acc
    }

    /// R rows × one panel (16 columns, four registers of 4 columns × 4 k) at panel `p`.
    ///
    /// # Safety
    /// NEON and FEAT_DotProd present; `q` holds R rows of `kp` bytes (kp = whole groups);
    /// panel p exists; `out` holds R rows of N floats from which columns p·16 .. p·16 +
    /// `cols` (≤ 16) are written.
    #[inline]
    #[target_feature(enable = "dotprod")]
    unsafe fn tile<const R: usize>(
        w: &QuantWeights,
        q: *const i8,
        kp: usize,
        p: usize,
        out: *mut f32,
        cols: usize,
    ) {
        let (n, g) = (w.n, kp / GROUP);
        // SAFETY: every pointer stays inside the buffers of the contract (panel p spans
        // g·64 bytes; scale and bias are padded to whole panels).
        unsafe {
            let base = w.panels.as_ptr().add(p * g * PANEL * GROUP);
            let mut acc = [[vdupq_n_s32(0); 4]; R];
            for gi in 0..g {
                let wp = base.add(gi * PANEL * GROUP);
                let wv = [
                    vld1q_s8(wp),
                    vld1q_s8(wp.add(16)),
                    vld1q_s8(wp.add(32)),
                    vld1q_s8(wp.add(48)),
                ];
                for (r, a) in acc.iter_mut().enumerate() {
                    let four = std::ptr::read_unaligned(q.add(r * kp + gi * GROUP) as *const i32);
                    let xv = vreinterpretq_s8_s32(vdupq_n_s32(four));
                    for (ai, wi) in a.iter_mut().zip(&wv) {
                        *ai = sdot(*ai, *wi, xv);
                    }
                }
            }
            let sc = w.scale.as_ptr().add(p * PANEL);
            let bias = w.bias.as_ref().map(|b| b.as_ptr().add(p * PANEL));
            for (r, a) in acc.iter().enumerate() {
                let mut tmp = [0f32; PANEL];
                for (i, ai) in a.iter().enumerate() {
                    // tract's Cast, Mul and Add: the same roundings as `finish`.
                    let mut y = vmulq_f32(vcvtq_f32_s32(*ai), vld1q_f32(sc.add(4 * i)));
                    if let Some(b) = bias {
                        y = vaddq_f32(y, vld1q_f32(b.add(4 * i)));
                    }
                    vst1q_f32(tmp.as_mut_ptr().add(4 * i), y);
                }
                std::ptr::copy_nonoverlapping(tmp.as_ptr(), out.add(r * n + p * PANEL), cols);
            }
        }
    }

    /// All column panels of `rows` (≤ 6) rows.
    ///
    /// # Safety
    /// NEON and FEAT_DotProd present; q is rows × kp bytes, out rows × N.
    #[target_feature(enable = "dotprod")]
    pub(super) unsafe fn rows(w: &QuantWeights, q: &[i8], kp: usize, rows: usize, out: &mut [f32]) {
        let (qp, op) = (q.as_ptr(), out.as_mut_ptr());
        for p in 0..w.n.div_ceil(PANEL) {
            let cols = (w.n - p * PANEL).min(PANEL);
            // SAFETY: rows ≤ 6 rows of q and out; panel p exists; cols ≤ 16 are left.
            unsafe {
                with_rows!(rows, tile, (w, qp, kp, p, op, cols), [1, 2, 3, 4, 5, 6]);
            }
        }
    }
}

/// The paths this CPU runs: what tests compare bitwise.
pub fn paths() -> Vec<Int8Path> {
    [
        Int8Path::Portable,
        Int8Path::Avx2,
        Int8Path::Avx512Vnni,
        Int8Path::NeonDot,
    ]
    .into_iter()
    .filter(|p| p.supported())
    .collect()
}
