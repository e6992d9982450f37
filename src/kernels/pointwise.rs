//! Pointwise (1×1) convolution of one image: `out[o, p] = Σ_i w[o, i] · x[i, p] + b[o]` with
//! x laid out I × P and out O × P (NCHW, pixels contiguous), which is how the depth head's
//! tensors already are.
//!
//! Why a kernel of our own: tract lowers these convolutions to a matmul with the *pixels* as
//! its packed side, so each one moved the activations to NHWC, packed them, multiplied,
//! moved the result back and added the bias in a separate broadcasting pass — 5–7 ms for a
//! 16→16 convolution of six 144×80 maps that is ~35 MFLOP and a few MB of memory traffic.
//! Here the weights are packed once (at load time) and the activations are read in place.
//!
//! * Register tile: `ROWS` output channels × `TILE` pixels (two AVX registers: eight
//!   accumulators), the sum over input channels in ascending order, the bias added last (as
//!   tract's separate Add does). Pixels past the last whole tile go through the same sum
//!   eight at a time with a fused multiply-add per lane, so every pixel of the AVX2 path
//!   has the same bits whatever its position. A 24-pixel tile (twelve accumulators, the
//!   three x registers and the broadcast: all sixteen) had the compiler spill an
//!   accumulator to the stack in the inner loop, which put a store-to-load round trip on
//!   its chain: 41 GFLOP/s against 62–68 with this tile (Zen 3, in L1).
//! * An optional ReLU after the bias ([`PointwiseWeights::with_relu`]: `y > 0 ? y : 0`,
//!   x86's `maxps(y, 0)`, so −0 and NaN give +0 on every path), where the graph had one.
//! * Four builds, the widest the CPU runs chosen at run time ([`KernelPath::detect`]):
//!   AVX-512 (ROWS × 48 pixels, then the AVX2 tiles and the tail for the rest), AVX2+FMA,
//!   aarch64 NEON (ROWS × 16 pixels, then the tail) and a portable loop of the same order
//!   with `mul_add`. Every path forms each pixel with the same fused multiply-adds in the
//!   same order: they all give the same bits (tested).

/// Output channels per register tile.
const ROWS: usize = 4;
/// Pixels per register tile of the AVX2 path.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
const TILE: usize = 16;

/// Why a call or a weight set was refused (checked before anything is written).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PointwiseError(pub &'static str);

impl std::fmt::Display for PointwiseError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.0)
    }
}

impl std::error::Error for PointwiseError {}

/// An O × I weight matrix packed for the register tile, and the bias.
#[derive(Debug, Clone, PartialEq)]
pub struct PointwiseWeights {
    outputs: usize,
    inputs: usize,
    /// Block `b` holds, for each input channel i, the weights of outputs `b·ROWS..` (zero
    /// past O): `packed[(b·I + i)·ROWS + r] = w[b·ROWS + r, i]`.
    packed: Vec<f32>,
    bias: Vec<f32>,
    /// Whether `max(·, 0)` follows the bias (x86's `maxps(y, 0)`: `y > 0 ? y : 0`, so −0
    /// and NaN give +0 on every path), as a ReLU node after the convolution would.
    relu: bool,
}

impl PointwiseWeights {
    /// Packs row-major O × I `weights` and an optional bias of O values.
    pub fn new(
        weights: &[f32],
        outputs: usize,
        inputs: usize,
        bias: Option<&[f32]>,
    ) -> Result<PointwiseWeights, PointwiseError> {
        if outputs == 0 || inputs == 0 {
            return Err(PointwiseError("no channels"));
        }
        if outputs.checked_mul(inputs) != Some(weights.len()) {
            return Err(PointwiseError("weights are not O × I"));
        }
        if bias.is_some_and(|b| b.len() != outputs) {
            return Err(PointwiseError("bias is not O values"));
        }
        let blocks = outputs.div_ceil(ROWS);
        let mut packed = vec![0f32; blocks * inputs * ROWS];
        for o in 0..outputs {
            let (b, r) = (o / ROWS, o % ROWS);
            for i in 0..inputs {
                packed[(b * inputs + i) * ROWS + r] = weights[o * inputs + i];
            }
        }
        Ok(PointwiseWeights {
            outputs,
            inputs,
            packed,
            bias: bias.map_or_else(|| vec![0.0; outputs], <[f32]>::to_vec),
            relu: false,
        })
    }

    /// The same weights with a ReLU after the bias.
    pub fn with_relu(mut self) -> PointwiseWeights {
        self.relu = true;
        self
    }

    /// Whether a ReLU follows the bias.
    pub fn relu(&self) -> bool {
        self.relu
    }

    /// Output channels.
    pub fn outputs(&self) -> usize {
        self.outputs
    }

    /// Input channels.
    pub fn inputs(&self) -> usize {
        self.inputs
    }

    #[inline(always)]
    fn w(&self, o: usize, i: usize) -> f32 {
        self.packed[((o / ROWS) * self.inputs + i) * ROWS + o % ROWS]
    }
}

use super::cpu::KernelPath;

/// `out = w · x + b` for one image: `x` is I × `pixels`, `out` O × `pixels`, both dense.
/// Allocates nothing.
pub fn pointwise(
    w: &PointwiseWeights,
    x: &[f32],
    pixels: usize,
    out: &mut [f32],
) -> Result<(), PointwiseError> {
    if w.outputs.checked_mul(pixels) != Some(out.len()) {
        return Err(PointwiseError("output is not O × pixels"));
    }
    pointwise_strided(w, x, pixels, out, pixels)
}

/// `out = w · x + b` for a run of `pixels` pixels: `x` is I × `pixels` (dense), and output
/// channel o's pixels start at `out[o · out_stride]` (a band of columns of a wider O-row
/// image, as `model::conv` writes one band of output rows at a time). Each pixel gets the
/// bits [`pointwise`] gives it. Allocates nothing; checks everything before writing.
pub fn pointwise_strided(
    w: &PointwiseWeights,
    x: &[f32],
    pixels: usize,
    out: &mut [f32],
    out_stride: usize,
) -> Result<(), PointwiseError> {
    if w.inputs.checked_mul(pixels) != Some(x.len()) {
        return Err(PointwiseError("input is not I × pixels"));
    }
    if out_stride < pixels
        || (w.outputs - 1)
            .checked_mul(out_stride)
            .and_then(|n| n.checked_add(pixels))
            .is_none_or(|n| n > out.len())
    {
        return Err(PointwiseError(
            "output rows do not fit O × pixels at the stride",
        ));
    }
    if pixels == 0 {
        return Ok(());
    }
    let os = out_stride;
    match KernelPath::detect() {
        #[cfg(target_arch = "x86_64")]
        KernelPath::Avx512 => {
            // SAFETY: the CPU supports AVX-512F, AVX2 and FMA (what `detect` found); x was
            // checked to be I × pixels and out to hold O rows of `pixels` at stride `os`,
            // all the kernel relies on.
            unsafe { avx512::run(w, x, pixels, out, os) }
        }
        #[cfg(target_arch = "x86_64")]
        KernelPath::Avx2 => {
            // SAFETY: the CPU supports AVX2 and FMA (what `detect` found); shapes as above.
            unsafe { avx2::run(w, x, pixels, out, os, 0) }
        }
        #[cfg(target_arch = "aarch64")]
        KernelPath::Neon => {
            // SAFETY: NEON is present (what `detect` found); shapes as above.
            unsafe { neon::run(w, x, pixels, out, os) }
        }
        _ => scalar_run(w, x, pixels, out, os),
    }
    Ok(())
}

/// x86's `maxps(y, 0)`: `y > 0 ? y : 0` (−0 and NaN give +0), what tract's ReLU gives on
/// x86 and what every path here gives.
#[inline]
fn relu(y: f32) -> f32 {
    if y > 0.0 {
        y
    } else {
        0.0
    }
}

/// The portable path: the same fused multiply-adds in the same order of inputs as the SIMD
/// paths and tract's kernels (`mul_add` rounds once; native on aarch64), so the same bits.
fn scalar_run(w: &PointwiseWeights, x: &[f32], pixels: usize, out: &mut [f32], os: usize) {
    for o in 0..w.outputs {
        let row = &mut out[o * os..o * os + pixels];
        row.fill(0.0);
        for i in 0..w.inputs {
            let wi = w.w(o, i);
            for (y, xi) in row.iter_mut().zip(&x[i * pixels..(i + 1) * pixels]) {
                *y = wi.mul_add(*xi, *y);
            }
        }
        for y in row.iter_mut() {
            *y += w.bias[o];
            if w.relu {
                *y = relu(*y);
            }
        }
    }
}

/// Pixels `from..` one at a time, with the fused multiply-adds of the tiles in their order
/// (so a pixel has the same bits in the tail as inside a tile): the SIMD paths' last
/// partial tile on aarch64.
#[cfg(target_arch = "aarch64")]
fn tail_pixels(
    w: &PointwiseWeights,
    x: &[f32],
    pixels: usize,
    out: &mut [f32],
    os: usize,
    from: usize,
) {
    for p in from..pixels {
        for o in 0..w.outputs {
            let mut acc = 0f32;
            for i in 0..w.inputs {
                acc = w.w(o, i).mul_add(x[i * pixels + p], acc);
            }
            let y = acc + w.bias[o];
            out[o * os + p] = if w.relu { relu(y) } else { y };
        }
    }
}

/// The loop over whole pixel tiles of `$width` from pixel `$from` on (outer, so a tile of x
/// stays in L1 across the output blocks) and output blocks, calling the `tile` of the module
/// it expands in; evaluates to the end of the last whole tile. Its unsafe block relies on
/// that module's `run` contract (x is I × pixels, out O rows of pixels at stride `os`, the
/// CPU has the features).
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
macro_rules! tile_loop {
    ($w:ident, $x:ident, $pixels:ident, $out:ident, $os:ident, $from:expr, $width:expr) => {{
        let (outputs, inputs) = ($w.outputs, $w.inputs);
        let whole = $from + ($pixels - $from) / $width * $width;
        for p0 in ($from..whole).step_by($width) {
            for o0 in (0..outputs).step_by(ROWS) {
                // SAFETY: p0 + width ≤ whole ≤ pixels; o0 < O and rows = min(ROWS, O − o0);
                // block o0/ROWS of `packed` holds I·ROWS floats.
                unsafe {
                    tile(
                        $w.packed.as_ptr().add(o0 * inputs),
                        &$w.bias,
                        inputs,
                        $x.as_ptr(),
                        $pixels,
                        p0,
                        $out.as_mut_ptr(),
                        $os,
                        $w.relu,
                        o0,
                        ROWS.min(outputs - o0),
                    )
                };
            }
        }
        whole
    }};
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::*;
    use std::arch::x86_64::*;

    /// One ROWS × TILE tile: outputs `o0..o0+rows`, pixels `p0..p0+TILE`.
    ///
    /// # Safety
    /// AVX2+FMA present; `x` holds I × pixels floats and `out` O rows of pixels at stride
    /// `os`; p0 + TILE ≤ pixels; o0 + rows ≤ O with rows ≤ ROWS; `packed` is block o0/ROWS
    /// (I·ROWS floats).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile(
        packed: *const f32,
        bias: &[f32],
        inputs: usize,
        x: *const f32,
        pixels: usize,
        p0: usize,
        out: *mut f32,
        os: usize,
        relu: bool,
        o0: usize,
        rows: usize,
    ) {
        // SAFETY: every pointer below stays inside the buffers described in the contract.
        unsafe {
            let mut acc = [[_mm256_setzero_ps(); 2]; ROWS];
            for i in 0..inputs {
                let xr = x.add(i * pixels + p0);
                let x0 = _mm256_loadu_ps(xr);
                let x1 = _mm256_loadu_ps(xr.add(8));
                let wr = packed.add(i * ROWS);
                for (r, a) in acc.iter_mut().enumerate() {
                    let wv = _mm256_broadcast_ss(&*wr.add(r));
                    a[0] = _mm256_fmadd_ps(wv, x0, a[0]);
                    a[1] = _mm256_fmadd_ps(wv, x1, a[1]);
                }
            }
            for (r, a) in acc.iter().enumerate().take(rows) {
                let b = _mm256_set1_ps(bias[o0 + r]);
                let dst = out.add((o0 + r) * os + p0);
                let (mut y0, mut y1) = (_mm256_add_ps(a[0], b), _mm256_add_ps(a[1], b));
                if relu {
                    // maxps(y, 0) returns its second operand for zeros and NaN: y > 0 ? y : 0.
                    y0 = _mm256_max_ps(y0, _mm256_setzero_ps());
                    y1 = _mm256_max_ps(y1, _mm256_setzero_ps());
                }
                _mm256_storeu_ps(dst, y0);
                _mm256_storeu_ps(dst.add(8), y1);
            }
        }
    }

    /// The pixels after the last whole tile, eight at a time (the last group masked), ROWS
    /// outputs at a time: per lane the same fused multiply-adds in the same order as a tile
    /// and as the portable loop (one pixel at a time, a tail waits on each FMA's latency: on
    /// the head's 10×18 maps it took a third of the transposed convolution).
    ///
    /// # Safety
    /// AVX2+FMA present; `x` is I × pixels and `out` O rows of pixels at stride `os`;
    /// from ≤ pixels.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tail(
        w: &PointwiseWeights,
        x: &[f32],
        pixels: usize,
        out: &mut [f32],
        os: usize,
        from: usize,
    ) {
        let (outputs, inputs) = (w.outputs, w.inputs);
        let (xp, op) = (x.as_ptr(), out.as_mut_ptr());
        for p0 in (from..pixels).step_by(8) {
            let n = (pixels - p0).min(8) as i32;
            let mask = _mm256_cmpgt_epi32(
                _mm256_set1_epi32(n),
                _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
            );
            for o0 in (0..outputs).step_by(ROWS) {
                // SAFETY: lanes past `n` are masked off, so every load and store stays in
                // pixels p0..p0+n of a row of x or out; block o0/ROWS of `packed` holds
                // I·ROWS floats; bias has O values and r < rows ≤ O − o0.
                unsafe {
                    let packed = w.packed.as_ptr().add(o0 * inputs);
                    let mut acc = [_mm256_setzero_ps(); ROWS];
                    for i in 0..inputs {
                        let xv = _mm256_maskload_ps(xp.add(i * pixels + p0), mask);
                        for (r, a) in acc.iter_mut().enumerate() {
                            let wv = _mm256_broadcast_ss(&*packed.add(i * ROWS + r));
                            *a = _mm256_fmadd_ps(wv, xv, *a);
                        }
                    }
                    for (r, a) in acc.iter().enumerate().take(ROWS.min(outputs - o0)) {
                        let b = _mm256_set1_ps(*w.bias.get_unchecked(o0 + r));
                        let dst = op.add((o0 + r) * os + p0);
                        let y = _mm256_add_ps(*a, b);
                        let y = if w.relu {
                            _mm256_max_ps(y, _mm256_setzero_ps())
                        } else {
                            y
                        };
                        _mm256_maskstore_ps(dst, mask, y);
                    }
                }
            }
        }
    }

    /// The loop over pixel tiles from pixel `from` on (outer, so a tile of x stays in L1
    /// across the output blocks) and output blocks; the pixels after the last whole tile
    /// eight at a time.
    ///
    /// # Safety
    /// AVX2+FMA present; `x` is I × pixels and `out` O rows of pixels at stride `os`
    /// (checked by `pointwise_strided`).
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn run(
        w: &PointwiseWeights,
        x: &[f32],
        pixels: usize,
        out: &mut [f32],
        os: usize,
        from: usize,
    ) {
        let whole = tile_loop!(w, x, pixels, out, os, from, TILE);
        // SAFETY: the same contract; whole ≤ pixels.
        unsafe { tail(w, x, pixels, out, os, whole) };
    }
}

/// The aarch64 NEON register tile: ROWS output channels × 16 pixels (four 4-lane registers
/// each: 16 accumulators), the same fused multiply-adds per pixel in the same order as the
/// x86 tiles and the portable loop.
#[cfg(target_arch = "aarch64")]
mod neon {
    use super::*;
    use std::arch::aarch64::*;

    const WIDE: usize = 16;

    /// One ROWS × WIDE tile: outputs `o0..o0+rows`, pixels `p0..p0+WIDE`.
    ///
    /// # Safety
    /// `x` holds I × pixels floats and `out` O rows of pixels at stride `os`; p0 + WIDE ≤
    /// pixels; o0 + rows ≤ O
    /// with rows ≤ ROWS; `packed` is block o0/ROWS (I·ROWS floats).
    #[inline]
    unsafe fn tile(
        packed: *const f32,
        bias: &[f32],
        inputs: usize,
        x: *const f32,
        pixels: usize,
        p0: usize,
        out: *mut f32,
        os: usize,
        relu: bool,
        o0: usize,
        rows: usize,
    ) {
        // SAFETY: every pointer below stays inside the buffers described in the contract.
        unsafe {
            let mut acc = [[vdupq_n_f32(0.0); 4]; ROWS];
            for i in 0..inputs {
                let xr = x.add(i * pixels + p0);
                let xv = [
                    vld1q_f32(xr),
                    vld1q_f32(xr.add(4)),
                    vld1q_f32(xr.add(8)),
                    vld1q_f32(xr.add(12)),
                ];
                let wr = packed.add(i * ROWS);
                for (r, a) in acc.iter_mut().enumerate() {
                    let wv = vld1q_dup_f32(wr.add(r));
                    for (ai, xi) in a.iter_mut().zip(&xv) {
                        *ai = vfmaq_f32(*ai, wv, *xi);
                    }
                }
            }
            for (r, a) in acc.iter().enumerate().take(rows) {
                let b = vdupq_n_f32(bias[o0 + r]);
                let dst = out.add((o0 + r) * os + p0);
                for (j, aj) in a.iter().enumerate() {
                    let y = vaddq_f32(*aj, b);
                    // y > 0 ? y : 0 (vmaxq would keep a NaN).
                    let y = if relu {
                        vbslq_f32(vcgtq_f32(y, vdupq_n_f32(0.0)), y, vdupq_n_f32(0.0))
                    } else {
                        y
                    };
                    vst1q_f32(dst.add(4 * j), y);
                }
            }
        }
    }

    /// Whole WIDE tiles, then the last pixels one at a time.
    ///
    /// # Safety
    /// `x` is I × pixels and `out` O rows of pixels at stride `os` (checked by
    /// `pointwise_strided`).
    pub(super) unsafe fn run(
        w: &PointwiseWeights,
        x: &[f32],
        pixels: usize,
        out: &mut [f32],
        os: usize,
    ) {
        let whole = tile_loop!(w, x, pixels, out, os, 0, WIDE);
        tail_pixels(w, x, pixels, out, os, whole);
    }
}

/// The AVX-512 register tile: ROWS output channels × 48 pixels (three 16-lane registers),
/// the same fused multiply-adds per pixel in the same order as the AVX2 tile, so every
/// pixel has the same bits on either path.
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::*;
    use std::arch::x86_64::*;

    const WIDE: usize = 48;

    /// One ROWS × WIDE tile (see `avx2::tile`).
    ///
    /// # Safety
    /// AVX-512F present; as `avx2::tile` with WIDE for TILE.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn tile(
        packed: *const f32,
        bias: &[f32],
        inputs: usize,
        x: *const f32,
        pixels: usize,
        p0: usize,
        out: *mut f32,
        os: usize,
        relu: bool,
        o0: usize,
        rows: usize,
    ) {
        // SAFETY: every pointer below stays inside the buffers described in the contract.
        unsafe {
            let mut acc = [[_mm512_setzero_ps(); 3]; ROWS];
            for i in 0..inputs {
                let xr = x.add(i * pixels + p0);
                let x0 = _mm512_loadu_ps(xr);
                let x1 = _mm512_loadu_ps(xr.add(16));
                let x2 = _mm512_loadu_ps(xr.add(32));
                let wr = packed.add(i * ROWS);
                for (r, a) in acc.iter_mut().enumerate() {
                    let wv = _mm512_set1_ps(*wr.add(r));
                    a[0] = _mm512_fmadd_ps(wv, x0, a[0]);
                    a[1] = _mm512_fmadd_ps(wv, x1, a[1]);
                    a[2] = _mm512_fmadd_ps(wv, x2, a[2]);
                }
            }
            for (r, a) in acc.iter().enumerate().take(rows) {
                let b = _mm512_set1_ps(bias[o0 + r]);
                let dst = out.add((o0 + r) * os + p0);
                let mut y = [
                    _mm512_add_ps(a[0], b),
                    _mm512_add_ps(a[1], b),
                    _mm512_add_ps(a[2], b),
                ];
                if relu {
                    // maxps(y, 0): y > 0 ? y : 0, as on the AVX2 path.
                    for v in y.iter_mut() {
                        *v = _mm512_max_ps(*v, _mm512_setzero_ps());
                    }
                }
                _mm512_storeu_ps(dst, y[0]);
                _mm512_storeu_ps(dst.add(16), y[1]);
                _mm512_storeu_ps(dst.add(32), y[2]);
            }
        }
    }

    /// Whole WIDE tiles, then the AVX2 loop for the rest.
    ///
    /// # Safety
    /// AVX-512F, AVX2 and FMA present; `x` is I × pixels and `out` O rows of pixels at
    /// stride `os`.
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn run(
        w: &PointwiseWeights,
        x: &[f32],
        pixels: usize,
        out: &mut [f32],
        os: usize,
    ) {
        let whole = tile_loop!(w, x, pixels, out, os, 0, WIDE);
        // SAFETY: AVX2 and FMA present (this function's features); shapes as above.
        unsafe { avx2::run(w, x, pixels, out, os, whole) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(w: &[f32], b: &[f32], o: usize, i: usize, x: &[f32], p: usize) -> Vec<f64> {
        let mut out = vec![0f64; o * p];
        for oo in 0..o {
            for pp in 0..p {
                let mut s = b[oo] as f64;
                for ii in 0..i {
                    s += w[oo * i + ii] as f64 * x[ii * p + pp] as f64;
                }
                out[oo * p + pp] = s;
            }
        }
        out
    }

    fn values(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2_654_435_761).max(1);
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                (s as f32 / u32::MAX as f32) * 2.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn matches_an_f64_reference_on_odd_shapes() {
        for &(o, i, p) in &[
            (16, 16, 240),
            (8, 16, 49),
            (3, 5, 24),
            (48, 48, 1),
            (7, 256, 180),
        ] {
            let w = values(o * i, 1);
            let b = values(o, 2);
            let x = values(i * p, 3);
            let packed = PointwiseWeights::new(&w, o, i, Some(&b)).unwrap();
            let mut out = vec![f32::NAN; o * p];
            pointwise(&packed, &x, p, &mut out).unwrap();
            let want = reference(&w, &b, o, i, &x, p);
            for (k, (&got, &want)) in out.iter().zip(&want).enumerate() {
                let tol = 1e-5 * (1.0 + want.abs()) * (i as f64).sqrt();
                assert!(
                    (got as f64 - want).abs() <= tol,
                    "O {o} I {i} P {p} at {k}: {got} vs {want}"
                );
            }
        }
    }

    /// The portable path gives the bits of the path this CPU runs (fused multiply-adds in
    /// the same order), on shapes that hit every tile tail.
    #[test]
    fn portable_path_is_bitwise_the_detected_path() {
        for &(o, i, p) in &[(16, 16, 240), (7, 33, 101), (48, 48, 1), (5, 256, 57)] {
            let w = values(o * i, 4);
            let b = values(o, 5);
            let x = values(i * p, 6);
            let packed = PointwiseWeights::new(&w, o, i, Some(&b)).unwrap();
            let (mut simd, mut portable) = (vec![f32::NAN; o * p], vec![f32::NAN; o * p]);
            pointwise(&packed, &x, p, &mut simd).unwrap();
            scalar_run(&packed, &x, p, &mut portable, p);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&simd), bits(&portable), "O {o} I {i} P {p}");
        }
    }

    #[test]
    fn refuses_mismatched_buffers_without_writing() {
        let packed = PointwiseWeights::new(&[1.0; 6], 2, 3, None).unwrap();
        let mut out = vec![7.0f32; 8];
        assert!(pointwise(&packed, &[0.0; 11], 4, &mut out).is_err());
        assert!(pointwise(&packed, &[0.0; 12], 4, &mut out[..7]).is_err());
        assert!(out.iter().all(|&v| v == 7.0));
        assert!(PointwiseWeights::new(&[1.0; 5], 2, 3, None).is_err());
        assert!(PointwiseWeights::new(&[1.0; 6], 2, 3, Some(&[0.0; 3])).is_err());
    }

    /// With the ReLU, every path gives the bits of the product without it followed by
    /// `y > 0 ? y : 0` (NaN, −0 and negative outputs give +0), tiles and tails alike.
    #[test]
    fn relu_is_applied_after_the_bias_on_every_path() {
        for &(o, i, p) in &[(16, 16, 240), (7, 33, 101), (9, 5, 48 * 2 + 16 + 3)] {
            let w = values(o * i, 13);
            let b = values(o, 14);
            let mut x = values(i * p, 15);
            // A NaN in pixel 0 and zeros in pixel 1 (the output there is the bias, some of
            // them negative).
            x[0] = f32::NAN;
            for ii in 0..i {
                x[ii * p + 1] = 0.0;
            }
            let plain = PointwiseWeights::new(&w, o, i, Some(&b)).unwrap();
            let relu_w = plain.clone().with_relu();
            let mut want = vec![0f32; o * p];
            pointwise(&plain, &x, p, &mut want).unwrap();
            want.iter_mut().for_each(|v| *v = relu(*v));
            let (mut simd, mut portable) = (vec![f32::NAN; o * p], vec![f32::NAN; o * p]);
            pointwise(&relu_w, &x, p, &mut simd).unwrap();
            scalar_run(&relu_w, &x, p, &mut portable, p);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&simd), bits(&want), "O {o} I {i} P {p}");
            assert_eq!(bits(&portable), bits(&want), "portable, O {o} I {i} P {p}");
            assert!(simd.iter().all(|v| *v >= 0.0 && v.to_bits() >> 31 == 0));
        }
    }

    /// A band of columns written at the image's stride has the bits the whole image has in
    /// those columns, on every path; the pixels outside the band are left as they were.
    #[test]
    fn strided_band_is_that_band_of_the_whole() {
        let (o, i, p) = (6, 19, 100);
        let packed = PointwiseWeights::new(&values(o * i, 10), o, i, Some(&values(o, 11))).unwrap();
        let x = values(i * p, 12);
        let mut whole = vec![0f32; o * p];
        pointwise(&packed, &x, p, &mut whole).unwrap();
        for (start, n) in [(0, 100), (0, 33), (16, 48), (37, 63), (99, 1)] {
            let band: Vec<f32> = (0..i)
                .flat_map(|ii| x[ii * p + start..ii * p + start + n].iter().copied())
                .collect();
            let mut out = vec![f32::NAN; o * p];
            pointwise_strided(&packed, &band, n, &mut out[start..], p).unwrap();
            let mut portable = vec![f32::NAN; o * p];
            scalar_run(&packed, &band, n, &mut portable[start..], p);
            for oo in 0..o {
                for pp in 0..p {
                    let (got, port) = (out[oo * p + pp], portable[oo * p + pp]);
                    if (start..start + n).contains(&pp) {
                        let want = whole[oo * p + pp].to_bits();
                        assert_eq!(got.to_bits(), want, "band {start}+{n}, {oo}, {pp}");
                        assert_eq!(port.to_bits(), want, "portable, band {start}+{n}");
                    } else {
                        assert!(got.is_nan() && port.is_nan(), "wrote outside the band");
                    }
                }
            }
        }
        // Rows that would not fit at the stride, and a stride shorter than the band.
        let mut out = vec![7f32; o * p];
        let band = &x[..i * 10];
        assert!(pointwise_strided(&packed, band, 10, &mut out[p - 9..], p).is_err());
        assert!(pointwise_strided(&packed, band, 10, &mut out, 9).is_err());
        assert!(out.iter().all(|&v| v == 7.0));
    }

    /// The AVX-512 and AVX2 tiles form each pixel with the same fused multiply-adds in the
    /// same order: the same bits (the module promises it).
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn avx512_and_avx2_paths_agree_bitwise() {
        if !crate::kernels::cpu::uses_avx512() {
            return;
        }
        let (o, i, p) = (9, 37, 48 * 2 + 24 + 5);
        let packed = PointwiseWeights::new(&values(o * i, 7), o, i, Some(&values(o, 8))).unwrap();
        let x = values(i * p, 9);
        let (mut a, mut b) = (vec![0f32; o * p], vec![0f32; o * p]);
        // SAFETY: the CPU has AVX-512F (checked above), hence AVX2 and FMA; x is I × P and
        // the outputs O × P.
        unsafe {
            avx512::run(&packed, &x, p, &mut a, p);
            avx2::run(&packed, &x, p, &mut b, p, 0);
        }
        assert!(a.iter().zip(&b).all(|(u, v)| u.to_bits() == v.to_bits()));
    }

    #[test]
    fn tail_pixels_have_the_bits_of_the_tiles() {
        // The same pixel column placed inside a whole tile and in the tail.
        // Tails shorter than, as long as and longer than one 8-pixel group; the column at
        // each position of the tail.
        let (o, i) = (5, 9);
        let w = values(o * i, 4);
        let b = values(o, 5);
        let packed = PointwiseWeights::new(&w, o, i, Some(&b)).unwrap();
        let col = values(i, 6);
        for t in [1, 3, 7, 8, 9, TILE - 1] {
            let p = TILE + t;
            for at in TILE..p {
                let mut x = vec![0f32; i * p];
                for ii in 0..i {
                    x[ii * p] = col[ii];
                    x[ii * p + at] = col[ii];
                }
                let mut out = vec![0f32; o * p];
                pointwise(&packed, &x, p, &mut out).unwrap();
                for oo in 0..o {
                    assert_eq!(
                        out[oo * p].to_bits(),
                        out[oo * p + at].to_bits(),
                        "tail {t}, pixel {at}, output {oo}"
                    );
                }
            }
        }
    }
}
