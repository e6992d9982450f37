//! The image resampler's two passes (`runtime::resample::ImageResampler`): a camera's 8-bit
//! interleaved rows shrunk to the network size by separable tent taps.
//!
//! * [`tent_rows_u8`]: the vertical pass. One output row is `Σ_k w_k · row_{first+k}` over
//!   the source's interleaved bytes; a block of [`KernelPath`]-wide lanes keeps its sums in
//!   registers across every tap and is stored once, so the row is read once per tap and the
//!   sums never go through memory (the pass this replaced added one source row at a time
//!   into a row-long accumulator: a load and a store of it per tap).
//! * [`tent_pixels_rgb`]: the horizontal pass over that row. One output pixel's three
//!   channels sit in the first three lanes of a four-float vector, so each tap is one
//!   four-wide multiply and add (the scalar loop took three of each).
//!
//! Both keep the arithmetic of the plain loop, term by term: a sum starts at 0 and takes
//! `w · x` (a rounded product, then a rounded add; no fused multiply-add) in tap order. So
//! every path — AVX-512, AVX2, the baseline build (SSE2 on x86-64, NEON on aarch64, which
//! LLVM vectorizes the same body for) — gives the same bits, the same as the scalar loop.

use super::cpu::KernelPath;

/// Lanes a vertical block keeps in registers: four vectors of the path's width.
#[cfg(target_arch = "x86_64")]
const BLOCK_AVX512: usize = 64;
#[cfg(target_arch = "x86_64")]
const BLOCK_AVX2: usize = 32;
const BLOCK_BASE: usize = 16;

/// Why a call was refused (checked before anything is written).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ResampleError(pub &'static str);

impl std::fmt::Display for ResampleError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.0)
    }
}

impl std::error::Error for ResampleError {}

/// The path [`tent_rows_u8`] takes on this machine (AVX-512 and AVX2 as
/// [`KernelPath::detect`] says; otherwise the baseline build, which is NEON on aarch64).
pub fn path() -> KernelPath {
    match KernelPath::detect() {
        p @ (KernelPath::Avx512 | KernelPath::Avx2) => p,
        _ if cfg!(target_arch = "aarch64") => KernelPath::Neon,
        _ => KernelPath::Scalar,
    }
}

/// `out[i] = Σ_k weights[k] · src[(first + k)·stride + i]` for `i < out.len()`, the sum
/// taken from 0 in tap order over the nonzero weights (a zero one adds nothing to a sum of
/// bytes). `src` holds the rows `first..first + weights.len()` of `stride` bytes each (the
/// last one at least `out.len()` long).
///
/// `ahead`: the source rows the next call will read first, fetched into the cache while
/// this one runs (rows past `src` are skipped). A camera's image comes from memory the
/// caches have not seen; without the hint the pass waits on those rows (AMD EPYC Zen 5,
/// one 1600×900 camera of twelve in turn: 1.16 ms without it, 0.61 ms with it).
pub fn tent_rows_u8(
    src: &[u8],
    stride: usize,
    first: usize,
    weights: &[f32],
    out: &mut [f32],
    ahead: std::ops::Range<usize>,
) -> Result<(), ResampleError> {
    tent_rows_u8_on(path(), src, stride, first, weights, out, ahead)
}

/// [`tent_rows_u8`] on a chosen path (tests and benches compare paths); a path the CPU
/// does not run is refused.
pub fn tent_rows_u8_on(
    path: KernelPath,
    src: &[u8],
    stride: usize,
    first: usize,
    weights: &[f32],
    out: &mut [f32],
    ahead: std::ops::Range<usize>,
) -> Result<(), ResampleError> {
    rows_on(path, src, stride, first, weights, out, ahead)
}

/// The same pass over a float map (the depth map widened to a camera's width): `out[i] =
/// Σ_k weights[k] · src[(first + k)·stride + i]` over the nonzero weights, from 0 in tap
/// order (a NaN sample stays NaN where a nonzero weight takes it).
pub fn tent_rows_f32_on(
    path: KernelPath,
    src: &[f32],
    stride: usize,
    first: usize,
    weights: &[f32],
    out: &mut [f32],
) -> Result<(), ResampleError> {
    rows_on(path, src, stride, first, weights, out, 0..0)
}

fn rows_on<T: Sample>(
    path: KernelPath,
    src: &[T],
    stride: usize,
    first: usize,
    weights: &[f32],
    out: &mut [f32],
    ahead: std::ops::Range<usize>,
) -> Result<(), ResampleError> {
    if !path.supported() {
        return Err(ResampleError("kernel path not supported by this CPU"));
    }
    if let Some(last) = weights.len().checked_sub(1) {
        let end = (first + last)
            .checked_mul(stride)
            .and_then(|s| s.checked_add(out.len()));
        if end.is_none_or(|e| e > src.len()) || out.len() > stride {
            return Err(ResampleError("source rows shorter than the taps reach"));
        }
    }
    // Whole rows of the source only, each at least as long as `out`.
    let rows_in_src = (src.len() + stride - out.len().min(stride)) / stride.max(1);
    let ahead = ahead.start.min(rows_in_src)..ahead.end.min(rows_in_src);
    let job = Rows {
        src,
        stride,
        first,
        weights,
        ahead,
    };
    match path {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU supports AVX-512 F/BW and AVX2 (`supported` above); the body is
        // safe code.
        KernelPath::Avx512 => unsafe { rows_avx512(job, out) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU supports AVX2 and FMA (`supported` above); the body is safe code.
        KernelPath::Avx2 => unsafe { rows_avx2(job, out) },
        _ => rows_body::<BLOCK_BASE, T>(job, out),
    }
    Ok(())
}

/// A source sample the vertical pass reads: an image's byte or a map's float.
trait Sample: Copy {
    fn value(self) -> f32;
}

impl Sample for u8 {
    #[inline(always)]
    fn value(self) -> f32 {
        self as f32
    }
}

impl Sample for f32 {
    #[inline(always)]
    fn value(self) -> f32 {
        self
    }
}

/// One vertical pass: its source rows, taps, and the rows to fetch ahead (inside `src`).
struct Rows<'a, T> {
    src: &'a [T],
    stride: usize,
    first: usize,
    weights: &'a [f32],
    ahead: std::ops::Range<usize>,
}

/// Asks for the cache line at `src[at]` (a hint: it changes no value, and does nothing
/// where the target has no stable prefetch instruction).
#[inline(always)]
fn fetch<T>(src: &[T], at: usize) {
    #[cfg(target_arch = "x86_64")]
    if let Some(p) = src.get(at) {
        // SAFETY: a prefetch reads nothing into the program and cannot fault; the pointer
        // is to an element of `src`.
        unsafe {
            std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
                (p as *const T).cast(),
            )
        };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (src, at);
}

/// A zero weight is skipped, not multiplied: it adds nothing to a finite sum, and a map's
/// NaN (a pixel without a value) spreads only as far as its nonzero taps reach.
#[inline(always)]
fn rows_body<const B: usize, T: Sample>(job: Rows<'_, T>, out: &mut [f32]) {
    let Rows {
        src,
        stride,
        first,
        weights: w,
        ahead,
    } = job;
    let len = out.len();
    let mut blocks = out.chunks_exact_mut(B);
    for (b, o) in (&mut blocks).enumerate() {
        // The next call's new rows, one cache line of each per 64 bytes of this block's
        // columns (a block is 16 to 64 columns).
        if (b * B * std::mem::size_of::<T>()).is_multiple_of(64) {
            for r in ahead.clone() {
                fetch(src, r * stride + b * B);
            }
        }
        let mut acc = [0f32; B];
        for (k, &wk) in w.iter().enumerate() {
            if wk == 0.0 {
                continue;
            }
            let at = (first + k) * stride + b * B;
            let row = &src[at..at + B];
            for j in 0..B {
                acc[j] += wk * row[j].value();
            }
        }
        o.copy_from_slice(&acc);
    }
    let done = len - blocks.into_remainder().len();
    for (i, o) in out.iter_mut().enumerate().skip(done) {
        let mut a = 0f32;
        for (k, &wk) in w.iter().enumerate() {
            if wk != 0.0 {
                a += wk * src[(first + k) * stride + i].value();
            }
        }
        *o = a;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
fn rows_avx512<T: Sample>(job: Rows<'_, T>, out: &mut [f32]) {
    rows_body::<BLOCK_AVX512, T>(job, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn rows_avx2<T: Sample>(job: Rows<'_, T>, out: &mut [f32]) {
    rows_body::<BLOCK_AVX2, T>(job, out)
}

/// The horizontal taps of an output row, for an interleaved three-channel row (the
/// vertical pass's sums, source pixel `p`'s channel `c` at `3p + c`), built once per camera
/// size: per output pixel its first source pixel and `per_output` weights (zero past its
/// last tap), and the same weights laid out for the AVX2 kernel — for each pair of pixels
/// and each tap, the first pixel's weight four times, then the second's.
#[derive(Debug, Clone)]
pub struct PixelPlan {
    first: Vec<u32>,
    weights: Vec<f32>,
    per_output: usize,
    // Read by the AVX2 kernel only (other targets sum a pixel at a time).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pairs: Vec<f32>,
    row_len: usize,
}

impl PixelPlan {
    pub fn new(first: &[u32], weights: &[f32], per_output: usize) -> Result<Self, ResampleError> {
        let n = per_output;
        if n == 0 || weights.len() != first.len() * n {
            return Err(ResampleError("taps are not per_output per output pixel"));
        }
        // The last tap of the farthest pixel reads floats 3·(first + n − 1) .. + 4.
        let reach = first.iter().map(|&f| f as usize).max().unwrap_or(0) + n;
        let row_len = reach
            .checked_mul(3)
            .and_then(|r| r.checked_add(1))
            .ok_or(ResampleError("taps reach past any row"))?;
        let mut pairs = Vec::with_capacity(first.len() / 2 * n * 8);
        for q in 0..first.len() / 2 {
            for k in 0..n {
                for x in [2 * q, 2 * q + 1] {
                    pairs.extend_from_slice(&[weights[x * n + k]; 4]);
                }
            }
        }
        Ok(PixelPlan {
            first: first.to_vec(),
            weights: weights.to_vec(),
            per_output: n,
            pairs,
            row_len,
        })
    }

    /// Floats a row must hold for every tap: the source's pixels, then zeros the last taps
    /// read with zero weights (a zero weight times a finite value adds nothing to the sum).
    pub fn row_len(&self) -> usize {
        self.row_len
    }
}

/// How the horizontal pass writes a pixel: RGB channel `c` is the row's channel `ch[c]`,
/// its sum `s` written as `s · scale[c] + bias[c]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Normalize {
    pub ch: [usize; 3],
    pub scale: [f32; 3],
    pub bias: [f32; 3],
}

/// Output pixel `x`, RGB channel `c`: `s = Σ_k w[x, k] · row[3·(first[x] + k) + ch[c]]`
/// from 0 in tap order, then `s · scale[c] + bias[c]` into `planes[c·plane + offset + x]`
/// (`plane = planes.len() / 3`). `row` is at least [`PixelPlan::row_len`] long.
pub fn tent_pixels_rgb(
    row: &[f32],
    plan: &PixelPlan,
    norm: Normalize,
    planes: &mut [f32],
    offset: usize,
) -> Result<(), ResampleError> {
    tent_pixels_rgb_on(path(), row, plan, norm, planes, offset)
}

/// [`tent_pixels_rgb`] on a chosen path; a path the CPU does not run is refused.
pub fn tent_pixels_rgb_on(
    path: KernelPath,
    row: &[f32],
    plan: &PixelPlan,
    norm: Normalize,
    planes: &mut [f32],
    offset: usize,
) -> Result<(), ResampleError> {
    if !path.supported() {
        return Err(ResampleError("kernel path not supported by this CPU"));
    }
    let dst = plan.first.len();
    let plane = planes.len() / 3;
    if norm.ch.iter().any(|&c| c > 2) {
        return Err(ResampleError("channel index past three"));
    }
    if offset.checked_add(dst).is_none_or(|e| e > plane) {
        return Err(ResampleError("output row outside the planes"));
    }
    if row.len() < plan.row_len {
        return Err(ResampleError("row shorter than the taps reach (pad it)"));
    }
    let (r, rest) = planes.split_at_mut(plane);
    let (g, b) = rest.split_at_mut(plane);
    let out = Out {
        planes: [
            &mut r[offset..offset + dst],
            &mut g[offset..offset + dst],
            &mut b[offset..offset + dst],
        ],
        norm,
    };
    match path {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU supports AVX2 and FMA (AVX-512 implies them: `supported` above);
        // the row reaches every tap (checked above).
        KernelPath::Avx512 | KernelPath::Avx2 => unsafe { pixels_avx2(row, plan, out) },
        _ => pixels_body(row, plan, out, 0),
    }
    Ok(())
}

/// Where a row's pixels go: the three planes' slices for this row, and how.
struct Out<'a> {
    planes: [&'a mut [f32]; 3],
    norm: Normalize,
}

impl Out<'_> {
    #[inline(always)]
    fn put(&mut self, x: usize, s: &[f32]) {
        for c in 0..3 {
            let n = &self.norm;
            self.planes[c][x] = s[n.ch[c]] * n.scale[c] + n.bias[c];
        }
    }
}

/// Pixels `from..` one at a time, the three channels (and a fourth, unused) in four lanes.
fn pixels_body(row: &[f32], plan: &PixelPlan, mut out: Out<'_>, from: usize) {
    let n = plan.per_output;
    for x in from..plan.first.len() {
        let span = &row[3 * plan.first[x] as usize..][..3 * n + 1];
        let mut s = [0f32; 4];
        for (p, &wk) in span
            .windows(4)
            .step_by(3)
            .zip(&plan.weights[x * n..(x + 1) * n])
        {
            for j in 0..4 {
                s[j] += wk * p[j];
            }
        }
        out.put(x, &s);
    }
}

/// Two pixels per 256-bit vector (one in each half), four vectors at a time: a sum's
/// taps depend on each other (an add waits for the one before), so eight pixels' sums run
/// side by side to keep the adders busy.
///
/// # Safety
/// The CPU runs AVX2, and `row.len() >= plan.row_len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn pixels_avx2(row: &[f32], plan: &PixelPlan, mut out: Out<'_>) {
    use std::arch::x86_64::*;
    const V: usize = 4;
    let n = plan.per_output;
    let pairs = plan.first.len() / 2;
    let base = row.as_ptr();
    let mut lanes = [0f32; 8 * V];
    let mut q = 0;
    while q < pairs {
        let v = V.min(pairs - q);
        let mut s = [_mm256_setzero_ps(); V];
        // SAFETY: pixel x's taps read floats 3·first[x] .. 3·(first[x] + n − 1) + 4, inside
        // the row (the caller's contract); pair q's weights are floats 8·n·q .. 8·n·(q + 1)
        // of `pairs` (built so); the stores go to `lanes`, 8·V floats.
        unsafe {
            // Vectors past the last pair (when fewer than V are left) repeat it.
            let pair = |i: usize| (q + i).min(pairs - 1);
            let lo: [*const f32; V] =
                std::array::from_fn(|i| base.add(3 * plan.first[2 * pair(i)] as usize));
            let hi: [*const f32; V] =
                std::array::from_fn(|i| base.add(3 * plan.first[2 * pair(i) + 1] as usize));
            let w: [*const f32; V] =
                std::array::from_fn(|i| plan.pairs.as_ptr().add(8 * n * pair(i)));
            for k in 0..n {
                for i in 0..V {
                    let p = _mm256_insertf128_ps::<1>(
                        _mm256_castps128_ps256(_mm_loadu_ps(lo[i].add(3 * k))),
                        _mm_loadu_ps(hi[i].add(3 * k)),
                    );
                    let wk = _mm256_loadu_ps(w[i].add(8 * k));
                    s[i] = _mm256_add_ps(s[i], _mm256_mul_ps(wk, p));
                }
            }
            for (i, si) in s.iter().enumerate() {
                _mm256_storeu_ps(lanes.as_mut_ptr().add(8 * i), *si);
            }
        }
        for i in 0..v {
            let x = 2 * (q + i);
            out.put(x, &lanes[8 * i..8 * i + 4]);
            out.put(x + 1, &lanes[8 * i + 4..8 * i + 8]);
        }
        q += v;
    }
    pixels_body(row, plan, out, 2 * pairs);
}

/// [`tent_rows_f32_on`] on this machine's path.
pub fn tent_rows_f32(
    src: &[f32],
    stride: usize,
    first: usize,
    weights: &[f32],
    out: &mut [f32],
) -> Result<(), ResampleError> {
    tent_rows_f32_on(path(), src, stride, first, weights, out)
}

/// Output pixels per group of the map's horizontal pass (one AVX2 vector).
const GROUP: usize = 8;

/// The horizontal taps of a single-channel map's rows (the depth map widened to a
/// camera's width), built once per size. Where a group of eight output pixels reads at
/// most eight consecutive source pixels — an enlargement of about 2× or more, as from the
/// network's 288 columns to a camera's — the group is one vector: the eight source pixels
/// loaded once, each tap a lane permutation of them, a multiply and an add. Other groups,
/// and the pixels whose taps stop at the source's edge, are summed one at a time.
#[derive(Debug, Clone)]
pub struct MapPlan {
    src: usize,
    first: Vec<u32>,
    weights: Vec<f32>,
    per_output: usize,
    /// Per group: its first source pixel, or `u32::MAX` for a group summed pixel by pixel.
    group_first: Vec<u32>,
    /// Per group and tap: the eight lanes' source offsets and weights (read by the AVX2
    /// kernel only; other targets sum a pixel at a time).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    lanes: Vec<i32>,
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    lane_weights: Vec<f32>,
}

impl MapPlan {
    pub fn new(
        src: usize,
        first: &[u32],
        weights: &[f32],
        per_output: usize,
    ) -> Result<Self, ResampleError> {
        let n = per_output;
        if n == 0 || weights.len() != first.len() * n || first.iter().any(|&f| f as usize >= src) {
            return Err(ResampleError(
                "taps are not per_output per output pixel inside the source",
            ));
        }
        let groups = first.len() / GROUP;
        let (mut group_first, mut lanes, mut lane_weights) = (
            vec![],
            vec![0i32; groups * n * GROUP],
            vec![0f32; groups * n * GROUP],
        );
        for g in 0..groups {
            let xs = g * GROUP..(g + 1) * GROUP;
            let f0 = first[xs.start] as usize;
            // Every lane takes all n taps (none stops at the edge), inside the 8 loaded.
            let fits = f0 + GROUP <= src
                && xs.clone().all(|x| {
                    let f = first[x] as usize;
                    f >= f0 && f + n <= src && f - f0 + n <= GROUP
                });
            group_first.push(if fits { f0 as u32 } else { u32::MAX });
            if fits {
                for k in 0..n {
                    for (lane, x) in xs.clone().enumerate() {
                        let at = (g * n + k) * GROUP + lane;
                        lanes[at] = (first[x] as usize - f0 + k) as i32;
                        lane_weights[at] = weights[x * n + k];
                    }
                }
            }
        }
        Ok(MapPlan {
            src,
            first: first.to_vec(),
            weights: weights.to_vec(),
            per_output: n,
            group_first,
            lanes,
            lane_weights,
        })
    }
}

/// `out[x] = Σ_k w[x, k] · row[first[x] + k]` over the pixel's taps that lie inside the
/// source, from 0 in tap order (zero weights included, so a NaN sample reaches the pixels
/// whose taps cover it). `row` holds the plan's source width, `out` its output width.
pub fn tent_map_row(row: &[f32], plan: &MapPlan, out: &mut [f32]) -> Result<(), ResampleError> {
    tent_map_row_on(path(), row, plan, out)
}

/// [`tent_map_row`] on a chosen path; a path the CPU does not run is refused.
pub fn tent_map_row_on(
    path: KernelPath,
    row: &[f32],
    plan: &MapPlan,
    out: &mut [f32],
) -> Result<(), ResampleError> {
    if !path.supported() {
        return Err(ResampleError("kernel path not supported by this CPU"));
    }
    if row.len() != plan.src || out.len() != plan.first.len() {
        return Err(ResampleError("row or output is not the plan's width"));
    }
    let vectors_done = match path {
        #[cfg(target_arch = "x86_64")]
        KernelPath::Avx512 | KernelPath::Avx2 => {
            // SAFETY: the CPU runs AVX2 (`supported` above); the row and output are the
            // plan's widths (checked above), which its vector groups were built inside.
            unsafe { map_groups_avx2(row, plan, out) };
            true
        }
        _ => false,
    };
    map_pixels(row, plan, out, vectors_done);
    Ok(())
}

/// The pixels one at a time: all of them, or (`vectors_done`) those outside the vector
/// groups.
fn map_pixels(row: &[f32], plan: &MapPlan, out: &mut [f32], vectors_done: bool) {
    let n = plan.per_output;
    for (x, o) in out.iter_mut().enumerate() {
        let in_vector = plan
            .group_first
            .get(x / GROUP)
            .is_some_and(|&f| f != u32::MAX);
        if vectors_done && in_vector {
            continue;
        }
        let f = plan.first[x] as usize;
        let taps = n.min(plan.src - f);
        let mut s = 0f32;
        for (k, &w) in plan.weights[x * n..x * n + taps].iter().enumerate() {
            s += w * row[f + k];
        }
        *o = s;
    }
}

/// # Safety
/// The CPU runs AVX2; `row.len() == plan.src` and `out.len() == plan.first.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn map_groups_avx2(row: &[f32], plan: &MapPlan, out: &mut [f32]) {
    use std::arch::x86_64::*;
    let n = plan.per_output;
    for (g, &f0) in plan.group_first.iter().enumerate() {
        if f0 == u32::MAX {
            continue;
        }
        // SAFETY: a vector group's eight source pixels f0 .. f0 + 8 lie inside the row and
        // its eight outputs inside `out` (`MapPlan::new` and the caller's widths); its
        // lanes and weights are n·8 entries at (g·n)·8.
        unsafe {
            let v = _mm256_loadu_ps(row.as_ptr().add(f0 as usize));
            let mut s = _mm256_setzero_ps();
            for k in 0..n {
                let at = (g * n + k) * GROUP;
                let idx = _mm256_loadu_si256(plan.lanes.as_ptr().add(at).cast());
                let w = _mm256_loadu_ps(plan.lane_weights.as_ptr().add(at));
                s = _mm256_add_ps(s, _mm256_mul_ps(w, _mm256_permutevar8x32_ps(v, idx)));
            }
            _mm256_storeu_ps(out.as_mut_ptr().add(g * GROUP), s);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// The loops these passes replaced: a row-long accumulator that takes one source row
    /// at a time, then three scalar sums per output pixel.
    fn reference_rows(src: &[u8], stride: usize, first: usize, w: &[f32], len: usize) -> Vec<f32> {
        let mut acc = vec![0f32; len];
        for (k, &wk) in w.iter().enumerate() {
            for (i, a) in acc.iter_mut().enumerate() {
                *a += wk * src[(first + k) * stride + i] as f32;
            }
        }
        acc
    }

    fn bytes(rng: &mut Rng, n: usize) -> Vec<u8> {
        (0..n).map(|_| (rng.next_u64() & 0xff) as u8).collect()
    }

    #[test]
    fn every_path_gives_the_bits_of_the_plain_loop_and_the_f64_sum() {
        let mut rng = Rng::new(11);
        // Row lengths around each block width, with and without a tail.
        for &len in &[1usize, 15, 16, 17, 63, 64, 65, 100, 4800] {
            let stride = len + 5;
            let taps = 1 + (rng.next_u64() % 13) as usize;
            let first = (rng.next_u64() % 4) as usize;
            let src = bytes(&mut rng, (first + taps) * stride);
            let w: Vec<f32> = (0..taps).map(|_| rng.f64() as f32).collect();
            let want = reference_rows(&src, stride, first, &w, len);
            for p in KernelPath::all() {
                if !p.supported() {
                    continue;
                }
                let mut out = vec![f32::NAN; len];
                tent_rows_u8_on(
                    p,
                    &src,
                    stride,
                    first,
                    &w,
                    &mut out,
                    first + taps..first + taps + 9,
                )
                .unwrap();
                assert!(
                    out.iter()
                        .zip(&want)
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{p:?}, len {len}"
                );
                for (i, &o) in out.iter().enumerate() {
                    let exact: f64 = (0..taps)
                        .map(|k| w[k] as f64 * src[(first + k) * stride + i] as f64)
                        .sum();
                    assert!(
                        (o as f64 - exact).abs() <= 1e-5 * (1.0 + exact),
                        "{o} vs {exact}"
                    );
                }
            }
        }
    }

    #[test]
    fn the_horizontal_pass_gives_the_bits_of_three_scalar_sums() {
        let mut rng = Rng::new(12);
        // Odd and even pixel counts, fewer and more than one vector of pairs.
        for &(src_w, dst_w) in &[(50usize, 9usize), (1600, 288), (40, 17), (8, 1), (30, 4)] {
            let n = 2 * src_w.div_ceil(dst_w) + 1;
            let mut row: Vec<f32> = (0..3 * src_w).map(|_| 255.0 * rng.f64() as f32).collect();
            let first: Vec<u32> = (0..dst_w).map(|x| (x * src_w / dst_w) as u32).collect();
            let mut weights = vec![0f32; dst_w * n];
            for (x, w) in weights.chunks_exact_mut(n).enumerate() {
                // Taps that stop at the source's edge, as the resampler's do.
                let live = n.min(src_w - first[x] as usize);
                for v in &mut w[..live] {
                    *v = rng.f64() as f32;
                }
            }
            let plan = PixelPlan::new(&first, &weights, n).unwrap();
            row.resize(plan.row_len(), 0.0);
            let (ch, scale, bias) = ([2, 1, 0], [0.017, 0.018, 0.019], [-2.1, -2.0, -1.8]);
            let norm = Normalize { ch, scale, bias };
            for p in KernelPath::all().into_iter().filter(|p| p.supported()) {
                let mut planes = vec![f32::NAN; 3 * 2 * dst_w];
                tent_pixels_rgb_on(p, &row, &plan, norm, &mut planes, dst_w).unwrap();
                for x in 0..dst_w {
                    let live = n.min(src_w - first[x] as usize);
                    for c in 0..3 {
                        let mut s = 0f32;
                        for k in 0..live {
                            s += weights[x * n + k] * row[3 * (first[x] as usize + k) + ch[c]];
                        }
                        let want = s * scale[c] + bias[c];
                        let got = planes[c * 2 * dst_w + dst_w + x];
                        assert_eq!(
                            got.to_bits(),
                            want.to_bits(),
                            "{p:?} {src_w}→{dst_w} x {x} c {c}"
                        );
                    }
                }
                let untouched =
                    (0..3).all(|c| planes[c * 2 * dst_w..][..dst_w].iter().all(|v| v.is_nan()));
                assert!(untouched, "only the asked row is written");
            }
        }
    }

    #[test]
    fn the_map_passes_give_the_same_bits_on_every_path() {
        let mut rng = Rng::new(13);
        let (sw, dw, n) = (288usize, 1600usize, 3usize);
        let row: Vec<f32> = (0..sw)
            .map(|_| {
                if rng.chance(0.05) {
                    f32::NAN
                } else {
                    50.0 * rng.f64() as f32
                }
            })
            .collect();
        let first: Vec<u32> = (0..dw)
            .map(|x| ((x * sw / dw).saturating_sub(1)).min(sw - 1) as u32)
            .collect();
        let weights: Vec<f32> = (0..dw * n)
            .map(|_| {
                if rng.chance(0.1) {
                    0.0
                } else {
                    rng.f64() as f32
                }
            })
            .collect();
        let plan = MapPlan::new(sw, &first, &weights, n).unwrap();
        assert!(
            plan.group_first.iter().filter(|&&f| f != u32::MAX).count() > 150,
            "vector groups"
        );
        let mut want = vec![0f32; dw];
        tent_map_row_on(KernelPath::Scalar, &row, &plan, &mut want).unwrap();
        for x in 0..dw {
            let f = first[x] as usize;
            let mut s = 0f32;
            for k in 0..n.min(sw - f) {
                s += weights[x * n + k] * row[f + k];
            }
            assert_eq!(want[x].to_bits(), s.to_bits(), "x {x}");
        }
        let wide: Vec<f32> = (0..4 * 100)
            .map(|i| if i % 37 == 0 { f32::NAN } else { i as f32 })
            .collect();
        let w = [0.25f32, 0.0, 0.75, 0.5];
        let mut rows_want = vec![0f32; 100];
        tent_rows_f32_on(KernelPath::Scalar, &wide, 100, 0, &w, &mut rows_want).unwrap();
        for p in KernelPath::all().into_iter().filter(|p| p.supported()) {
            let mut got = vec![-1f32; dw];
            tent_map_row_on(p, &row, &plan, &mut got).unwrap();
            assert!(
                got.iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{p:?}"
            );
            let mut rows = vec![-1f32; 100];
            tent_rows_f32_on(p, &wide, 100, 0, &w, &mut rows).unwrap();
            assert!(
                rows.iter()
                    .zip(&rows_want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{p:?}"
            );
        }
        // A zero weight does not take its row's NaN: column 11 is NaN in row 1 only.
        assert!(rows_want[11].is_finite() && rows_want[0].is_nan());
    }

    #[test]
    fn short_buffers_are_refused_before_a_write() {
        let w = [0.5f32, 0.5];
        let mut out = vec![7f32; 8];
        assert!(tent_rows_u8(&[0u8; 15], 8, 0, &w, &mut out, 0..0).is_err());
        assert!(tent_rows_u8(&[0u8; 16], 4, 0, &w, &mut out, 2..3).is_err());
        assert!(out.iter().all(|&v| v == 7.0));
        let plan = PixelPlan::new(&[0, 2], &[1.0; 4], 2).unwrap();
        assert_eq!(plan.row_len(), 13);
        assert!(PixelPlan::new(&[0, 2], &[1.0; 3], 2).is_err());
        assert!(PixelPlan::new(&[0, 2], &[], 0).is_err());
        let mut planes = vec![7f32; 6];
        let short = vec![0f32; 12];
        let unit = Normalize {
            ch: [0, 1, 2],
            scale: [1.0; 3],
            bias: [0.0; 3],
        };
        let bad = Normalize {
            ch: [0, 1, 3],
            ..unit
        };
        let e = tent_pixels_rgb(&short, &plan, unit, &mut planes, 0);
        assert!(e.is_err());
        let row = vec![0f32; 13];
        assert!(tent_pixels_rgb(&row, &plan, unit, &mut planes, 1).is_err());
        assert!(tent_pixels_rgb(&row, &plan, bad, &mut planes, 0).is_err());
        assert!(planes.iter().all(|&v| v == 7.0));
        tent_pixels_rgb(&row, &plan, unit, &mut planes, 0).unwrap();
        assert!(planes.iter().all(|&v| v == 0.0));
    }
}
