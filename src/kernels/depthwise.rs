//! One plane of a depthwise convolution (one channel of one image, its own kh × kw filter):
//! the depth head's 3×3 convolutions before each 1×1 (`conv8.dw`, `conv4.dw`).
//!
//! Every output pixel starts from the bias and adds the products of its taps inside the
//! image in kernel row-major order, each with a separate multiply and add (no fused
//! multiply-add): tract's `DepthWiseConv` does the same, so the sums are tract's bit for
//! bit. Where all of a row's taps are inside the image (stride 1), a block of 16
//! neighbouring pixels (AVX2 and AVX-512 hosts: two AVX2 registers, intrinsics) or 8 (the
//! portable body: NEON, SSE2) is summed at once, one lane per pixel, the accumulators in
//! registers and each tap one unaligned load of the input row; the borders go pixel by
//! pixel. The arithmetic is the same on every path.

use super::cpu::KernelPath;
use super::unfold::Window;

/// `out` (OH × OW, row-major) = the depthwise convolution of `x` (H × W) with `weights`
/// (kh × kw, row-major) and `bias`, zero padding, on the widest path this CPU runs.
/// Lengths are the caller's to check (`x` H·W, `weights` kh·kw, `out` OH·OW, strides above
/// zero); a slice out of range panics, which the worker pool reports as an error.
pub fn depthwise_plane(x: &[f32], weights: &[f32], bias: f32, win: &Window, out: &mut [f32]) {
    depthwise_plane_on(KernelPath::detect(), x, weights, bias, win, out)
}

/// [`depthwise_plane`] on `path` (a path this CPU does not run, or this target does not
/// have, runs the portable body): the same bits on every path.
pub fn depthwise_plane_on(
    path: KernelPath,
    x: &[f32],
    weights: &[f32],
    bias: f32,
    win: &Window,
    out: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    {
        if path == KernelPath::Avx512 && path.supported() {
            // SAFETY: the CPU supports AVX-512F (checked just above); the body is safe code.
            unsafe { plane_avx512(x, weights, bias, win, out) };
            return;
        }
        if matches!(path, KernelPath::Avx2 | KernelPath::Avx512) && KernelPath::Avx2.supported() {
            // SAFETY: the CPU supports AVX2 (checked just above); the body is safe code.
            unsafe { plane_avx2(x, weights, bias, win, out) };
            return;
        }
    }
    // aarch64: Advanced SIMD is the target's baseline, so the portable body is the NEON
    // path; elsewhere it gets the baseline's lanes.
    let _ = path;
    plane::<8>(x, weights, bias, win, out, |x, w, k, b, kys, from| {
        block::<8>(x, w, k, 3, b, kys, from)
    })
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn plane_avx512(x: &[f32], weights: &[f32], bias: f32, win: &Window, out: &mut [f32]) {
    // The AVX2 block (16 lanes in two registers) on AVX-512 hosts too: the rows are 36 and
    // 72 pixels wide, where 32-lane blocks would overlap more than they gain.
    plane::<16>(x, weights, bias, win, out, |x, w, k, b, kys, from| {
        // A safe call: this function enables AVX2 (implied by AVX-512F), which the block needs.
        avx2::block3(x, w, k, b, kys, from)
    })
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn plane_avx2(x: &[f32], weights: &[f32], bias: f32, win: &Window, out: &mut [f32]) {
    plane::<16>(x, weights, bias, win, out, |x, w, k, b, kys, from| {
        // A safe call: this function enables AVX2, which the block needs.
        avx2::block3(x, w, k, b, kys, from)
    })
}

/// The output columns `lo..hi` whose tap `k` (of a window with `pad` before, at `stride`)
/// reads an input column inside `0..input`.
#[inline(always)]
fn valid_columns(
    k: usize,
    pad: usize,
    stride: usize,
    input: usize,
    outputs: usize,
) -> (usize, usize) {
    // Input column ox·stride + k − pad ∈ [0, input).
    let lo = pad.saturating_sub(k).div_ceil(stride);
    let hi = match (input + pad).checked_sub(k + 1) {
        Some(last) => (last / stride + 1).min(outputs),
        None => 0,
    };
    (lo.min(hi), hi)
}

/// The plane, `L` output pixels at a time where every tap of a row is inside the image
/// (stride 1): each lane's sum is the per-pixel one, operation for operation.
#[inline(always)]
fn plane<const L: usize>(
    x: &[f32],
    weights: &[f32],
    bias: f32,
    win: &Window,
    out: &mut [f32],
    block3: impl Fn(&[f32], usize, &[f32], f32, &[(usize, usize)], usize) -> [f32; L],
) {
    let [kh, kw] = win.kernel;
    let [sy, sx] = win.stride;
    let py = win.pad[0];
    let (h, w) = (win.input[0], win.input[1]);
    let [oh, ow] = win.output;
    // The columns where every tap is inside the image.
    let (mut full_lo, mut full_hi) = (0, ow);
    for kx in 0..kw {
        let (lo, hi) = valid_columns(kx, win.pad[1], sx, w, ow);
        (full_lo, full_hi) = (full_lo.max(lo), full_hi.min(hi));
    }
    let lanes = sx == 1 && full_hi >= full_lo + L;
    let mut kys = [(0usize, 0usize); MAX_KERNEL_ROWS];
    for oy in 0..oh {
        let row = &mut out[oy * ow..(oy + 1) * ow];
        // The kernel rows inside the image, in order, with their input row.
        let mut n = 0;
        for ky in 0..kh.min(MAX_KERNEL_ROWS) {
            if let Some(iy) = (oy * sy + ky).checked_sub(py).filter(|&iy| iy < h) {
                kys[n] = (ky, iy);
                n += 1;
            }
        }
        let kys = &kys[..n];
        if !lanes || kh > MAX_KERNEL_ROWS {
            for (ox, y) in row.iter_mut().enumerate() {
                *y = pixel(x, weights, bias, win, oy, ox);
            }
            continue;
        }
        for (ox, y) in row.iter_mut().enumerate().take(full_lo) {
            *y = border(x, weights, bias, win, kys, ox);
        }
        for (ox, y) in row.iter_mut().enumerate().skip(full_hi) {
            *y = border(x, weights, bias, win, kys, ox);
        }
        // Blocks of L from full_lo; the last one ends at full_hi (it may overlap the one
        // before: the same sums, the same bits).
        let mut ox0 = full_lo;
        loop {
            let start = ox0.min(full_hi - L);
            // Inside the image by the choice of full_lo..full_hi: input columns
            // start − px .. start − px + kw − 1 + L.
            let from = start - win.pad[1];
            let acc = if kw == 3 {
                block3(x, w, weights, bias, kys, from)
            } else {
                block::<L>(x, w, weights, kw, bias, kys, from)
            };
            row[start..start + L].copy_from_slice(&acc);
            if start + L >= full_hi {
                break;
            }
            ox0 += L;
        }
    }
}

/// `L` neighbouring pixels of a row whose taps are all inside the image: per lane the
/// bias, then per kernel row its taps in order.
#[inline(always)]
fn block<const L: usize>(
    x: &[f32],
    w: usize,
    weights: &[f32],
    kw: usize,
    bias: f32,
    kys: &[(usize, usize)],
    from: usize,
) -> [f32; L] {
    let mut acc = [bias; L];
    for &(ky, iy) in kys {
        // The L lanes' inputs and the kw − 1 to their right (a slice out of range panics,
        // which the pool reports: the caller's block bounds keep it inside).
        let xr = &x[iy * w + from..][..L + kw - 1];
        for kx in 0..kw {
            let wk = weights[ky * kw + kx];
            let xs = &xr[kx..kx + L];
            for l in 0..L {
                acc[l] += xs[l] * wk;
            }
        }
    }
    acc
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    /// [`super::block`] of a kernel 3 columns wide, for 16 lanes in two registers: each
    /// tap two unaligned loads, a multiply and an add (no fused multiply-add: the same
    /// roundings as the other paths).
    #[target_feature(enable = "avx2")]
    pub(super) fn block3(
        x: &[f32],
        w: usize,
        weights: &[f32],
        bias: f32,
        kys: &[(usize, usize)],
        from: usize,
    ) -> [f32; 16] {
        let b = _mm256_set1_ps(bias);
        let (mut lo, mut hi) = (b, b);
        for &(ky, iy) in kys {
            // 18 inputs: the 16 lanes' and the two taps' to their right (out of range
            // panics, which the pool reports; the caller's block bounds keep it inside).
            let xr = &x[iy * w + from..][..18];
            for (kx, &wk) in weights[ky * 3..ky * 3 + 3].iter().enumerate() {
                let kv = _mm256_set1_ps(wk);
                // SAFETY: xr holds 18 floats, and kx + 8 + 8 ≤ 18.
                let (a, c) = unsafe {
                    (
                        _mm256_loadu_ps(xr.as_ptr().add(kx)),
                        _mm256_loadu_ps(xr.as_ptr().add(kx + 8)),
                    )
                };
                lo = _mm256_add_ps(lo, _mm256_mul_ps(a, kv));
                hi = _mm256_add_ps(hi, _mm256_mul_ps(c, kv));
            }
        }
        let mut out = [0f32; 16];
        // SAFETY: out holds 16 floats.
        unsafe {
            _mm256_storeu_ps(out.as_mut_ptr(), lo);
            _mm256_storeu_ps(out.as_mut_ptr().add(8), hi);
        }
        out
    }
}

/// A pixel at stride 1 whose row's taps are `kys` (kernel row, input row): the bias, then
/// per kernel row the taps whose column is inside the image, in order — [`pixel`]'s sum
/// with the column range computed once instead of a check per tap.
#[inline(always)]
fn border(
    x: &[f32],
    weights: &[f32],
    bias: f32,
    win: &Window,
    kys: &[(usize, usize)],
    ox: usize,
) -> f32 {
    let (kw, px, w) = (win.kernel[1], win.pad[1], win.input[1]);
    // Input column ox + kx − px ∈ [0, w).
    let (lo, hi) = (px.saturating_sub(ox), kw.min((w + px).saturating_sub(ox)));
    let mut acc = bias;
    for &(ky, iy) in kys {
        let (xr, kr) = (&x[iy * w..(iy + 1) * w], &weights[ky * kw..(ky + 1) * kw]);
        for kx in lo..hi {
            acc += xr[ox + kx - px] * kr[kx];
        }
    }
    acc
}

/// Kernel rows the block loop takes (the network's are 3): taller kernels go pixel by
/// pixel.
const MAX_KERNEL_ROWS: usize = 16;

/// One output pixel (the borders, and every pixel of windows the blocks do not take): the
/// bias, then the taps inside the image in kernel order, each checked.
#[inline(never)]
fn pixel(x: &[f32], weights: &[f32], bias: f32, win: &Window, oy: usize, ox: usize) -> f32 {
    let [kh, kw] = win.kernel;
    let (h, w) = (win.input[0], win.input[1]);
    let mut acc = bias;
    for ky in 0..kh {
        let Some(iy) = (oy * win.stride[0] + ky)
            .checked_sub(win.pad[0])
            .filter(|&iy| iy < h)
        else {
            continue;
        };
        for kx in 0..kw {
            if let Some(ix) = (ox * win.stride[1] + kx)
                .checked_sub(win.pad[1])
                .filter(|&ix| ix < w)
            {
                acc += x[iy * w + ix] * weights[ky * kw + kx];
            }
        }
    }
    acc
}

#[cfg(test)]
mod tests {
    use super::*;

    fn window(
        kernel: [usize; 2],
        stride: [usize; 2],
        pad: [usize; 2],
        input: [usize; 2],
    ) -> Window {
        let output = std::array::from_fn(|a| (input[a] + 2 * pad[a] - kernel[a]) / stride[a] + 1);
        Window {
            kernel,
            stride,
            pad,
            input,
            output,
        }
    }

    /// Against an f64 reference (symmetric padding), on every path this CPU runs, and the
    /// paths against each other bit for bit.
    #[test]
    fn equals_an_f64_reference_on_every_path() {
        let cases = [
            window([3, 3], [1, 1], [1, 1], [20, 36]),
            window([3, 3], [1, 1], [1, 1], [1, 1]),
            window([5, 3], [2, 1], [2, 1], [9, 13]),
            window([3, 3], [2, 2], [0, 1], [7, 8]),
            window([1, 4], [1, 3], [0, 2], [3, 17]),
            // Five columns wide: the generic block on rows wide enough for it.
            window([3, 5], [1, 1], [1, 2], [6, 41]),
        ];
        for (c, win) in cases.iter().enumerate() {
            let x: Vec<f32> = (0..win.input[0] * win.input[1])
                .map(|i| ((i * 37 + c) as f32 * 0.113).sin())
                .collect();
            let wts: Vec<f32> = (0..win.taps())
                .map(|i| ((i + c) as f32 * 0.7).cos())
                .collect();
            let bias = 0.25 - c as f32 * 0.1;
            let mut want = vec![0f64; win.pixels()];
            for oy in 0..win.output[0] {
                for ox in 0..win.output[1] {
                    let mut acc = bias as f64;
                    for ky in 0..win.kernel[0] {
                        for kx in 0..win.kernel[1] {
                            let iy = (oy * win.stride[0] + ky) as isize - win.pad[0] as isize;
                            let ix = (ox * win.stride[1] + kx) as isize - win.pad[1] as isize;
                            if iy < 0 || ix < 0 {
                                continue;
                            }
                            let (iy, ix) = (iy as usize, ix as usize);
                            if iy >= win.input[0] || ix >= win.input[1] {
                                continue;
                            }
                            acc += x[iy * win.input[1] + ix] as f64
                                * wts[ky * win.kernel[1] + kx] as f64;
                        }
                    }
                    want[oy * win.output[1] + ox] = acc;
                }
            }
            let mut first: Option<Vec<u32>> = None;
            for path in KernelPath::all().into_iter().filter(|p| p.supported()) {
                let mut out = vec![f32::NAN; win.pixels()];
                depthwise_plane_on(path, &x, &wts, bias, win, &mut out);
                for (i, (&g, &r)) in out.iter().zip(&want).enumerate() {
                    assert!(
                        (g as f64 - r).abs() <= 1e-6 * (1.0 + r.abs()),
                        "case {c} {path:?} [{i}]: {g} vs {r}"
                    );
                }
                let bits: Vec<u32> = out.iter().map(|v| v.to_bits()).collect();
                match &first {
                    None => first = Some(bits),
                    Some(b) => assert_eq!(b, &bits, "case {c}: {path:?} differs"),
                }
            }
        }
    }

    #[test]
    fn valid_columns_keep_the_input_inside() {
        for (k, pad, stride, input, outputs) in [
            (0, 1, 1, 5, 5),
            (2, 1, 1, 5, 5),
            (1, 1, 1, 5, 5),
            (0, 3, 2, 4, 4),
            (4, 0, 1, 3, 3),
        ] {
            let (lo, hi) = valid_columns(k, pad, stride, input, outputs);
            for ox in 0..outputs {
                let ix = (ox * stride + k) as isize - pad as isize;
                let inside = ix >= 0 && (ix as usize) < input;
                assert_eq!(
                    inside,
                    (lo..hi).contains(&ox),
                    "{k} {pad} {stride} {input}: {ox}"
                );
            }
        }
    }
}
