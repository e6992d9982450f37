//! Unfolding an NCHW image for a convolution with overlapping windows: the plain
//! (C·kh·kw) × pixels matrix that turns the convolution into the 1×1 kernel's matrix
//! product ([`super::pointwise::pointwise`]). Used by `model::conv` for `stem2`.

use super::pointwise::PointwiseError;

/// The window of a 2-D convolution over an NCHW image: kernel, stride and leading padding
/// per axis (rows, columns), and the output size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    pub kernel: [usize; 2],
    pub stride: [usize; 2],
    pub pad: [usize; 2],
    pub input: [usize; 2],
    pub output: [usize; 2],
}

impl Window {
    /// Rows of the unfolded matrix per input channel (kernel rows × kernel columns).
    pub fn taps(&self) -> usize {
        self.kernel[0] * self.kernel[1]
    }

    /// Output pixels.
    pub fn pixels(&self) -> usize {
        self.output[0] * self.output[1]
    }
}

/// Unfolds one C × H × W image for a convolution as a matrix of C·taps rows × output
/// pixels: row `(c·kh + ky)·kw + kx`, column `oy·OW + ox` holds
/// `x[c, oy·sh + ky − ph, ox·sw + kx − pw]`, 0 in the padding. That row order is the
/// OIHW weight tensor's, so the weights are its O × (C·kh·kw) reshape and the convolution
/// is [`super::pointwise::pointwise`] over this matrix.
pub fn unfold(
    x: &[f32],
    channels: usize,
    win: &Window,
    cols: &mut [f32],
) -> Result<(), PointwiseError> {
    unfold_rows(x, channels, win, 0..win.output[0], cols)
}

/// [`unfold`] of the output rows `rows` only: `cols` is C·taps × (rows.len()·OW), column
/// `(oy − rows.start)·OW + ox`. A band of a few rows stays in the L2 cache for the product
/// that reads it (the whole matrix of `stem2` is 1.7 MB per image, and each of its 144
/// rows on a page of its own).
pub fn unfold_rows(
    x: &[f32],
    channels: usize,
    win: &Window,
    rows: std::ops::Range<usize>,
    cols: &mut [f32],
) -> Result<(), PointwiseError> {
    let [h, w] = win.input;
    let [oh, ow] = win.output;
    if channels.checked_mul(h * w) != Some(x.len()) {
        return Err(PointwiseError("input is not C × H × W"));
    }
    if rows.start > rows.end || rows.end > oh {
        return Err(PointwiseError("output rows outside the image"));
    }
    if channels.checked_mul(win.taps() * rows.len() * ow) != Some(cols.len()) {
        return Err(PointwiseError("unfolded buffer is not C·taps × pixels"));
    }
    if win.stride.contains(&0) {
        return Err(PointwiseError("zero stride"));
    }
    #[cfg(target_arch = "x86_64")]
    if super::cpu::uses_avx2() {
        // SAFETY: the CPU supports AVX2 and FMA (checked just above); the body is safe code.
        unsafe { unfold_avx2(x, channels, win, rows, cols) };
        return Ok(());
    }
    unfold_body(x, channels, win, rows, cols);
    Ok(())
}

/// Unfolds one C × H × W image for a convolution without padding as token rows: row
/// `oy·OW + ox` (an output pixel), column `(c·kh + ky)·kw + kx` holds
/// `x[c, oy·sh + ky, ox·sw + kx]` — the transpose of [`unfold`]'s matrix, so that the
/// convolution is a linear layer over the rows (`kernels::linear`) whose output is already
/// channels-last (the patch embedding's tokens). `rows` is OH·OW × C·kh·kw.
pub fn unfold_tokens(
    x: &[f32],
    channels: usize,
    win: &Window,
    rows: &mut [f32],
) -> Result<(), PointwiseError> {
    let [h, w] = win.input;
    let [oh, ow] = win.output;
    let [kh, kw] = win.kernel;
    let [sh, sw] = win.stride;
    if channels.checked_mul(h * w) != Some(x.len()) {
        return Err(PointwiseError("input is not C × H × W"));
    }
    let depth = channels * kh * kw;
    if depth.checked_mul(oh * ow) != Some(rows.len()) {
        return Err(PointwiseError("token rows are not pixels × C·taps"));
    }
    if win.pad != [0, 0] || oh > 0 && (oh - 1) * sh + kh > h || ow > 0 && (ow - 1) * sw + kw > w {
        return Err(PointwiseError(
            "window reaches past the image (padding is not taken)",
        ));
    }
    if depth == 0 {
        return Ok(());
    }
    for (t, row) in rows.chunks_exact_mut(depth).enumerate() {
        let (oy, ox) = (t / ow, t % ow);
        for c in 0..channels {
            for ky in 0..kh {
                let src = (c * h + oy * sh + ky) * w + ox * sw;
                let dst = (c * kh + ky) * kw;
                row[dst..dst + kw].copy_from_slice(&x[src..src + kw]);
            }
        }
    }
    Ok(())
}

/// [`unfold_body`] compiled with AVX2, so that the stride-2 gathers can become vector
/// shuffles (the crate is built for baseline x86-64).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn unfold_avx2(
    x: &[f32],
    channels: usize,
    win: &Window,
    rows: std::ops::Range<usize>,
    cols: &mut [f32],
) {
    unfold_body(x, channels, win, rows, cols)
}

#[inline(always)]
fn unfold_body(
    x: &[f32],
    channels: usize,
    win: &Window,
    rows: std::ops::Range<usize>,
    cols: &mut [f32],
) {
    let [h, w] = win.input;
    let ow = win.output[1];
    let [kh, kw] = win.kernel;
    let [sh, sw] = win.stride;
    let [ph, pw] = win.pad;
    let band = rows.len() * ow;
    if band == 0 {
        return;
    }
    for c in 0..channels {
        let plane = &x[c * h * w..(c + 1) * h * w];
        for ky in 0..kh {
            for kx in 0..kw {
                let row = (c * kh + ky) * kw + kx;
                let dst = &mut cols[row * band..(row + 1) * band];
                // Output columns whose input column is inside the image: ox·sw + kx ≥ pw
                // and ox·sw + kx − pw < w.
                let lo = pw.saturating_sub(kx).div_ceil(sw).min(ow);
                let hi = (w + pw).saturating_sub(kx).div_ceil(sw).clamp(lo, ow);
                for (oy, out) in rows.clone().zip(dst.chunks_exact_mut(ow)) {
                    let iy = (oy * sh + ky).wrapping_sub(ph);
                    if iy >= h {
                        out.fill(0.0);
                        continue;
                    }
                    let src = &plane[iy * w..(iy + 1) * w];
                    out[..lo].fill(0.0);
                    out[hi..].fill(0.0);
                    let x0 = lo * sw + kx - pw;
                    if sw == 1 {
                        out[lo..hi].copy_from_slice(&src[x0..x0 + (hi - lo)]);
                    } else if sw == 2 {
                        gather_even(&mut out[lo..hi], &src[x0..]);
                    } else {
                        for (o, s) in out[lo..hi].iter_mut().zip(src[x0..].iter().step_by(sw)) {
                            *o = *s;
                        }
                    }
                }
            }
        }
    }
}

/// `dst[i] = src[2i]`; `src` holds at least `2·dst.len() − 1` floats (the last one may
/// have no partner). NEON's de-interleaving load on aarch64; elsewhere pairs, so that the
/// compiler sees a fixed-stride gather (AVX2 shuffles in `unfold_avx2`).
#[inline(always)]
fn gather_even(dst: &mut [f32], src: &[f32]) {
    #[cfg(target_arch = "aarch64")]
    gather_even_neon(dst, src);
    #[cfg(not(target_arch = "aarch64"))]
    {
        let n = dst.len();
        let (pairs, _) = src.as_chunks::<2>();
        let full = n.min(pairs.len());
        for (o, pair) in dst[..full].iter_mut().zip(pairs) {
            *o = pair[0];
        }
        if full < n {
            // The last element has no partner inside the row.
            dst[full] = src[2 * full];
        }
    }
}

/// `dst[i] = src[2i]` with NEON's de-interleaving load (`ld2`: 8 floats into the even and
/// the odd lanes, the even ones stored), the last elements one at a time. `src` holds at
/// least `2·dst.len() − 1` floats (the last one may have no partner).
#[cfg(target_arch = "aarch64")]
fn gather_even_neon(dst: &mut [f32], src: &[f32]) {
    use std::arch::aarch64::{vld2q_f32, vst1q_f32};
    let n = dst.len();
    assert!(
        n == 0 || src.len() >= 2 * n - 1,
        "stride-2 source too short"
    );
    let mut i = 0;
    // Whole groups of 4 whose 8 source floats are inside `src`.
    while i + 4 <= n && 2 * i + 8 <= src.len() {
        // SAFETY: src[2i .. 2i + 8] and dst[i .. i + 4] are inside their slices (the loop
        // condition); NEON is part of the aarch64 baseline.
        unsafe {
            let pair = vld2q_f32(src.as_ptr().add(2 * i));
            vst1q_f32(dst.as_mut_ptr().add(i), pair.0);
        }
        i += 4;
    }
    for (d, s) in dst[i..].iter_mut().zip(src[2 * i..].iter().step_by(2)) {
        *d = *s;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against the definition, element by element, for strides 1–3, odd widths (the
    /// stride-2 gather's last element without a partner) and padding on every side.
    #[test]
    fn matches_the_definition() {
        for (c, h, w, k, s, p) in [
            (2, 7, 9, [3, 3], [2, 2], [1, 1]),
            (1, 5, 8, [3, 3], [2, 2], [1, 1]),
            (3, 6, 5, [2, 3], [1, 1], [0, 1]),
            (1, 9, 11, [5, 3], [3, 2], [2, 1]),
            // Rows long enough for several 4-wide NEON groups, with and without a tail.
            (2, 4, 37, [3, 3], [2, 2], [1, 1]),
            (1, 3, 40, [1, 2], [1, 2], [0, 0]),
        ] {
            let oh = (h + 2 * p[0] - k[0]) / s[0] + 1;
            let ow = (w + 2 * p[1] - k[1]) / s[1] + 1;
            let win = Window {
                kernel: k,
                stride: s,
                pad: p,
                input: [h, w],
                output: [oh, ow],
            };
            let x: Vec<f32> = (0..c * h * w).map(|i| i as f32 + 1.0).collect();
            let mut cols = vec![f32::NAN; c * win.taps() * oh * ow];
            unfold(&x, c, &win, &mut cols).unwrap();
            for ci in 0..c {
                for ky in 0..k[0] {
                    for kx in 0..k[1] {
                        let row = (ci * k[0] + ky) * k[1] + kx;
                        for oy in 0..oh {
                            for ox in 0..ow {
                                let iy = (oy * s[0] + ky) as isize - p[0] as isize;
                                let ix = (ox * s[1] + kx) as isize - p[1] as isize;
                                let inside =
                                    (0..h as isize).contains(&iy) && (0..w as isize).contains(&ix);
                                let want = if inside {
                                    x[ci * h * w + iy as usize * w + ix as usize]
                                } else {
                                    0.0
                                };
                                assert_eq!(cols[row * oh * ow + oy * ow + ox], want);
                            }
                        }
                    }
                }
            }
        }
    }

    /// A band of output rows is that band of the whole matrix, for every band of 1–3 rows
    /// (the last one shorter) and an empty one.
    #[test]
    fn a_band_of_rows_is_that_part_of_the_whole() {
        let (c, h, w) = (2, 9, 11);
        let win = Window {
            kernel: [3, 3],
            stride: [2, 2],
            pad: [1, 1],
            input: [h, w],
            output: [5, 6],
        };
        let x: Vec<f32> = (0..c * h * w).map(|i| i as f32 * 0.5 - 7.0).collect();
        let (oh, ow, rows) = (5, 6, c * win.taps());
        let mut whole = vec![f32::NAN; rows * oh * ow];
        unfold(&x, c, &win, &mut whole).unwrap();
        for band in 1..=3 {
            for oy in (0..oh).step_by(band) {
                let r = oy..(oy + band).min(oh);
                let n = r.len() * ow;
                let mut cols = vec![f32::NAN; rows * n];
                unfold_rows(&x, c, &win, r.clone(), &mut cols).unwrap();
                for row in 0..rows {
                    let want = &whole[row * oh * ow + oy * ow..][..n];
                    assert_eq!(&cols[row * n..(row + 1) * n], want, "band {r:?}, row {row}");
                }
            }
        }
        unfold_rows(&x, c, &win, 2..2, &mut []).unwrap();
        let mut cols = vec![7f32; rows * ow];
        assert!(unfold_rows(&x, c, &win, 4..6, &mut cols).is_err());
        assert!(unfold_rows(&x, c, &win, 1..3, &mut cols).is_err());
        assert!(cols.iter().all(|&v| v == 7.0));
    }

    /// Token rows are the transpose of the unfolded matrix, for windows without padding
    /// (the patch embedding's 4×4 / 4 and an uneven one with a gap between windows);
    /// padding and windows past the image are refused.
    #[test]
    fn token_rows_are_the_unfolded_matrix_transposed() {
        for (c, h, w, k, s) in [(3, 8, 12, [4, 4], [4, 4]), (2, 7, 9, [2, 3], [3, 2])] {
            let oh = (h - k[0]) / s[0] + 1;
            let ow = (w - k[1]) / s[1] + 1;
            let win = Window {
                kernel: k,
                stride: s,
                pad: [0, 0],
                input: [h, w],
                output: [oh, ow],
            };
            let x: Vec<f32> = (0..c * h * w).map(|i| i as f32 - 3.5).collect();
            let depth = c * win.taps();
            let mut cols = vec![f32::NAN; depth * oh * ow];
            unfold(&x, c, &win, &mut cols).unwrap();
            let mut rows = vec![f32::NAN; depth * oh * ow];
            unfold_tokens(&x, c, &win, &mut rows).unwrap();
            for p in 0..oh * ow {
                for d in 0..depth {
                    assert_eq!(
                        rows[p * depth + d],
                        cols[d * oh * ow + p],
                        "pixel {p}, row {d}"
                    );
                }
            }
            let padded = Window { pad: [1, 0], ..win };
            assert!(unfold_tokens(&x, c, &padded, &mut rows).is_err());
            let past = Window {
                output: [oh + 1, ow],
                ..win
            };
            let mut more = vec![0f32; depth * (oh + 1) * ow];
            assert!(unfold_tokens(&x, c, &past, &mut more).is_err());
            assert!(unfold_tokens(&x, c, &win, &mut rows[1..]).is_err());
        }
    }

    #[test]
    fn refuses_mismatched_buffers() {
        let win = Window {
            kernel: [3, 3],
            stride: [2, 2],
            pad: [1, 1],
            input: [4, 4],
            output: [2, 2],
        };
        let mut cols = vec![0f32; 9 * 4];
        assert!(unfold(&[0.0; 15], 1, &win, &mut cols).is_err());
        assert!(unfold(&[0.0; 16], 1, &win, &mut cols[..35]).is_err());
        let zero = Window {
            stride: [0, 2],
            ..win
        };
        assert!(unfold(&[0.0; 16], 1, &zero, &mut cols).is_err());
    }
}
