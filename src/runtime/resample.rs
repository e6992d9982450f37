//! Separable resampling with taps precomputed once per camera size.
//!
//! Filter: a triangle (tent) kernel whose half-width is the scale factor when shrinking and
//! one pixel when enlarging — i.e. antialiased bilinear, as PIL's `BILINEAR` resize. Source
//! and destination use the pixel-centre convention (centre of output pixel i maps to
//! `(i + 0.5)·src/dst − 0.5`), matching the intrinsics rescaling in `calib`. Taps are
//! normalized to sum to 1, clamped at the borders.

use super::frame::{CameraImage, PixelFormat};
use crate::kernels::resample::{self, MapPlan, Normalize, PixelPlan};

/// Per output index: first source index and a fixed number of weights (zero-padded).
#[derive(Debug, Clone)]
pub struct Taps {
    pub per_output: usize,
    pub first: Vec<u32>,
    pub weights: Vec<f32>,
}

impl Taps {
    pub fn new(src: usize, dst: usize) -> Taps {
        let scale = src as f64 / dst as f64;
        let support = scale.max(1.0);
        let per_output = (2.0 * support).ceil() as usize + 1;
        let mut first = Vec::with_capacity(dst);
        let mut weights = vec![0f32; dst * per_output];
        for i in 0..dst {
            let centre = (i as f64 + 0.5) * scale - 0.5;
            let lo = ((centre - support).ceil() as i64).max(0);
            let hi = ((centre + support).floor() as i64).min(src as i64 - 1);
            let lo = lo.min(hi.max(0));
            let mut ws = Vec::with_capacity(per_output);
            for j in lo..=hi {
                ws.push((1.0 - (j as f64 - centre).abs() / support).max(0.0));
            }
            let sum: f64 = ws.iter().sum();
            let ws: Vec<f64> = if sum > 0.0 {
                ws.iter().map(|w| w / sum).collect()
            } else {
                vec![1.0]
            };
            first.push(lo as u32);
            for (k, w) in ws.iter().take(per_output).enumerate() {
                weights[i * per_output + k] = *w as f32;
            }
        }
        Taps {
            per_output,
            first,
            weights,
        }
    }

    /// Number of source indices an output reads (the last may exceed the source: clamped
    /// by the caller through zero weights).
    #[inline]
    fn span(&self, i: usize, src: usize) -> (usize, &[f32]) {
        let f = self.first[i] as usize;
        let n = self.per_output.min(src - f);
        (
            f,
            &self.weights[i * self.per_output..i * self.per_output + n],
        )
    }
}

/// Resizes a camera image to the network size and normalizes it into a planar [3, H, W]
/// slice: `out[c] = (x/255 − mean[c]) / std[c]` in RGB order.
pub struct ImageResampler {
    src_w: usize,
    src_h: usize,
    dst_w: usize,
    dst_h: usize,
    plan: PixelPlan,
    ty: Taps,
    row: Vec<f32>,
}

impl ImageResampler {
    pub fn new(src_w: u32, src_h: u32, dst_w: u32, dst_h: u32) -> ImageResampler {
        let (sw, sh, dw, dh) = (
            src_w as usize,
            src_h as usize,
            dst_w as usize,
            dst_h as usize,
        );
        let tx = Taps::new(sw, dw);
        let plan = PixelPlan::new(&tx.first, &tx.weights, tx.per_output)
            .expect("Taps::new gives per_output weights per output");
        // The vertical pass's sums, then zeros that the horizontal pass's last taps read
        // (with zero weights) past the source's edge.
        let mut row = vec![0f32; plan.row_len().max(3 * sw)];
        row.fill(0.0); // prefault
        ImageResampler {
            src_w: sw,
            src_h: sh,
            dst_w: dw,
            dst_h: dh,
            plan,
            ty: Taps::new(sh, dh),
            row,
        }
    }

    /// `img` must have been validated for this resampler's source size.
    // Not inlined: `nexo gate` finds the preprocess stage's instructions by this symbol.
    #[inline(never)]
    pub fn run(&mut self, img: &CameraImage<'_>, mean: [f32; 3], std: [f32; 3], out: &mut [f32]) {
        let plane = self.dst_w * self.dst_h;
        debug_assert_eq!(out.len(), 3 * plane);
        let norm = Normalize {
            // RGB channel c reads byte `ch[c]` of each pixel.
            ch: match img.format {
                PixelFormat::Rgb8 => [0, 1, 2],
                PixelFormat::Bgr8 => [2, 1, 0],
            },
            scale: [0, 1, 2].map(|c| 1.0 / (255.0 * std[c])),
            bias: [0, 1, 2].map(|c| -mean[c] / std[c]),
        };
        let row_len = self.src_w * 3;
        for y in 0..self.dst_h {
            let (fy, wy) = self.ty.span(y, self.src_h);
            // The rows the next output row adds to the window, fetched while this one runs.
            let next = self.ty.first.get(y + 1).map_or(0, |&f| f as usize);
            let ahead = (fy + wy.len()).max(next)..next + self.ty.per_output;
            let row = &mut self.row[..row_len];
            let v = resample::tent_rows_u8(img.data, img.stride, fy, wy, row, ahead);
            let h = resample::tent_pixels_rgb(&self.row, &self.plan, norm, out, y * self.dst_w);
            // The image was validated for this size and the row is sized for these taps at
            // construction, so neither pass refuses (each checks before it writes).
            debug_assert!(v.is_ok() && h.is_ok(), "{v:?} {h:?}");
        }
    }
}

/// Resamples a single-channel map (depth) from the network size to a camera's native size.
/// Horizontal pass first (each of the few source rows is widened once), then each output
/// row is a weighted sum of widened rows — the wide loop vectorizes.
pub struct MapResampler {
    src_w: usize,
    src_h: usize,
    dst_w: usize,
    dst_h: usize,
    plan: MapPlan,
    ty: Taps,
    /// Source rows widened to `dst_w`: [src_h, dst_w].
    wide: Vec<f32>,
}

impl MapResampler {
    pub fn new(src_w: u32, src_h: u32, dst_w: u32, dst_h: u32) -> MapResampler {
        let (sw, sh, dw, dh) = (
            src_w as usize,
            src_h as usize,
            dst_w as usize,
            dst_h as usize,
        );
        let mut wide = vec![0f32; sh * dw];
        wide.fill(0.0); // prefault
        let tx = Taps::new(sw.max(1), dw);
        let plan = MapPlan::new(sw.max(1), &tx.first, &tx.weights, tx.per_output)
            .expect("Taps::new gives per_output weights per output, inside the source");
        MapResampler {
            src_w: sw,
            src_h: sh,
            dst_w: dw,
            dst_h: dh,
            plan,
            ty: Taps::new(sh, dh),
            wide,
        }
    }

    pub fn output_len(&self) -> usize {
        self.dst_w * self.dst_h
    }

    pub fn run(&mut self, src: &[f32], out: &mut [f32]) {
        debug_assert_eq!(src.len(), self.src_w * self.src_h);
        debug_assert_eq!(out.len(), self.dst_w * self.dst_h);
        if self.src_w == 0 || self.dst_w == 0 {
            return;
        }
        // The sizes were fixed at construction and the caller passes buffers of them, so
        // neither pass refuses (each checks before it writes).
        for (row, wide) in src
            .chunks_exact(self.src_w)
            .zip(self.wide.chunks_exact_mut(self.dst_w))
        {
            let h = resample::tent_map_row(row, &self.plan, wide);
            debug_assert!(h.is_ok(), "{h:?}");
        }
        for (y, o) in out.chunks_exact_mut(self.dst_w).enumerate() {
            let (fy, wy) = self.ty.span(y, self.src_h);
            let v = resample::tent_rows_f32(&self.wide, self.dst_w, fy, wy, o);
            debug_assert!(v.is_ok(), "{v:?}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// The resamplers as first written — a row-long accumulator taking one source row at a
    /// time, scalar sums per pixel — which the kernels must reproduce bit for bit.
    fn image_reference(img: &CameraImage<'_>, dst: (usize, usize), out: &mut [f32]) {
        let (sw, sh) = (img.width as usize, img.height as usize);
        let (tx, ty) = (Taps::new(sw, dst.0), Taps::new(sh, dst.1));
        let (mean, std) = ([0.485f32, 0.456, 0.406], [0.229f32, 0.224, 0.225]);
        let ch = match img.format {
            PixelFormat::Rgb8 => [0usize, 1, 2],
            PixelFormat::Bgr8 => [2usize, 1, 0],
        };
        let scale = [0, 1, 2].map(|c| 1.0 / (255.0 * std[c]));
        let bias = [0, 1, 2].map(|c| -mean[c] / std[c]);
        let plane = dst.0 * dst.1;
        let mut acc = vec![0f32; sw * 3];
        for y in 0..dst.1 {
            let (fy, wy) = ty.span(y, sh);
            acc.fill(0.0);
            for (k, &w) in wy.iter().enumerate() {
                let off = (fy + k) * img.stride;
                for (a, &p) in acc.iter_mut().zip(&img.data[off..off + sw * 3]) {
                    *a += w * p as f32;
                }
            }
            for x in 0..dst.0 {
                let (fx, wx) = tx.span(x, sw);
                let mut s = [0f32; 3];
                for (k, &w) in wx.iter().enumerate() {
                    for c in 0..3 {
                        s[c] += w * acc[(fx + k) * 3 + ch[c]];
                    }
                }
                for c in 0..3 {
                    out[c * plane + y * dst.0 + x] = s[c] * scale[c] + bias[c];
                }
            }
        }
    }

    fn map_reference(src: &[f32], s: (usize, usize), d: (usize, usize), out: &mut [f32]) {
        let (tx, ty) = (Taps::new(s.0, d.0), Taps::new(s.1, d.1));
        let mut wide = vec![0f32; s.1 * d.0];
        for sy in 0..s.1 {
            for x in 0..d.0 {
                let (fx, wx) = tx.span(x, s.0);
                let mut v = 0.0;
                for (k, &w) in wx.iter().enumerate() {
                    v += w * src[sy * s.0 + fx + k];
                }
                wide[sy * d.0 + x] = v;
            }
        }
        for y in 0..d.1 {
            let (fy, wy) = ty.span(y, s.1);
            let o = &mut out[y * d.0..(y + 1) * d.0];
            o.fill(0.0);
            for (k, &w) in wy.iter().enumerate() {
                if w != 0.0 {
                    for (a, &p) in o.iter_mut().zip(&wide[(fy + k) * d.0..(fy + k + 1) * d.0]) {
                        *a += w * p;
                    }
                }
            }
        }
    }

    fn same_bits(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
    }

    #[test]
    fn the_image_resampler_gives_the_first_loops_bits() {
        let mut rng = Rng::new(21);
        // Shrinking by 5.6 and 4.4, a stride with padding, BGR, and an enlargement.
        for &(sw, sh, pad, bgr) in &[
            (1600usize, 900usize, 0usize, false),
            (1280, 800, 12, true),
            (100, 50, 3, false),
        ] {
            let stride = 3 * sw + pad;
            let data: Vec<u8> = (0..stride * sh)
                .map(|_| (rng.next_u64() & 0xff) as u8)
                .collect();
            let mut img = CameraImage::rgb(&data, sw as u32, sh as u32);
            img.stride = stride;
            if bgr {
                img.format = PixelFormat::Bgr8;
            }
            let mut want = vec![0f32; 3 * 288 * 160];
            image_reference(&img, (288, 160), &mut want);
            let mut r = ImageResampler::new(sw as u32, sh as u32, 288, 160);
            let mut got = vec![f32::NAN; 3 * 288 * 160];
            r.run(&img, [0.485, 0.456, 0.406], [0.229, 0.224, 0.225], &mut got);
            assert!(same_bits(&got, &want), "{sw}x{sh}");
        }
    }

    #[test]
    fn the_map_resampler_gives_the_first_loops_bits_nans_included() {
        let mut rng = Rng::new(22);
        let (sw, sh) = (288usize, 160usize);
        // A depth map with pixels that have no value (NaN), as a fisheye's corners.
        let src: Vec<f32> = (0..sw * sh)
            .map(|_| {
                if rng.chance(0.02) {
                    f32::NAN
                } else {
                    0.1 + 80.0 * rng.f64() as f32
                }
            })
            .collect();
        for &(dw, dh) in &[
            (1600usize, 900usize),
            (1280, 800),
            (1920, 1208),
            (200, 100),
            (288, 160),
            (1001, 7),
        ] {
            let mut want = vec![0f32; dw * dh];
            map_reference(&src, (sw, sh), (dw, dh), &mut want);
            let mut up = MapResampler::new(sw as u32, sh as u32, dw as u32, dh as u32);
            let mut got = vec![-1f32; dw * dh];
            up.run(&src, &mut got);
            assert!(same_bits(&got, &want), "{dw}x{dh}");
        }
    }
}
