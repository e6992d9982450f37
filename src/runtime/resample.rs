//! Separable resampling with taps precomputed once per camera size.
//!
//! Filter: a triangle (tent) kernel whose half-width is the scale factor when shrinking and
//! one pixel when enlarging — i.e. antialiased bilinear, as PIL's `BILINEAR` resize. Source
//! and destination use the pixel-centre convention (centre of output pixel i maps to
//! `(i + 0.5)·src/dst − 0.5`), matching the intrinsics rescaling in `calib`. Taps are
//! normalized to sum to 1, clamped at the borders.

use super::frame::{CameraImage, PixelFormat};
use crate::kernels::resample::{self, PixelPlan};
use crate::kernels::rows::axpy_f32;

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
        // RGB channel c reads byte `ch[c]` of each pixel.
        let ch = match img.format {
            PixelFormat::Rgb8 => [0usize, 1, 2],
            PixelFormat::Bgr8 => [2usize, 1, 0],
        };
        let scale = [
            1.0 / (255.0 * std[0]),
            1.0 / (255.0 * std[1]),
            1.0 / (255.0 * std[2]),
        ];
        let bias = [-mean[0] / std[0], -mean[1] / std[1], -mean[2] / std[2]];
        let row_len = self.src_w * 3;
        for y in 0..self.dst_h {
            let (fy, wy) = self.ty.span(y, self.src_h);
            // The image was validated for this size and the row is sized for these taps at
            // construction, so neither pass refuses (each checks before it writes).
            // The rows the next output row adds to the window, fetched while this one runs.
            let next = self.ty.first.get(y + 1).map_or(0, |&f| f as usize);
            let ahead = (fy + wy.len()).max(next)..next + self.ty.per_output;
            let row = &mut self.row[..row_len];
            let v = resample::tent_rows_u8(img.data, img.stride, fy, wy, row, ahead);
            let h = resample::tent_pixels_rgb(
                &self.row,
                &self.plan,
                ch,
                scale,
                bias,
                out,
                y * self.dst_w,
            );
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
    tx: Taps,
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
        MapResampler {
            src_w: sw,
            src_h: sh,
            dst_w: dw,
            dst_h: dh,
            tx: Taps::new(sw, dw),
            ty: Taps::new(sh, dh),
            wide,
        }
    }

    pub fn output_len(&self) -> usize {
        self.dst_w * self.dst_h
    }

    pub fn run(&mut self, src: &[f32], out: &mut [f32]) {
        debug_assert_eq!(src.len(), self.src_w * self.src_h);
        for sy in 0..self.src_h {
            let row = &src[sy * self.src_w..(sy + 1) * self.src_w];
            let dst = &mut self.wide[sy * self.dst_w..(sy + 1) * self.dst_w];
            for (x, d) in dst.iter_mut().enumerate() {
                let (fx, wx) = self.tx.span(x, self.src_w);
                let mut s = 0.0;
                for (k, &w) in wx.iter().enumerate() {
                    s += w * row[fx + k];
                }
                *d = s;
            }
        }
        for y in 0..self.dst_h {
            let (fy, wy) = self.ty.span(y, self.src_h);
            let o = &mut out[y * self.dst_w..(y + 1) * self.dst_w];
            o.fill(0.0);
            for (k, &w) in wy.iter().enumerate() {
                if w != 0.0 {
                    axpy_f32(
                        o,
                        &self.wide[(fy + k) * self.dst_w..(fy + k + 1) * self.dst_w],
                        w,
                    );
                }
            }
        }
    }
}
