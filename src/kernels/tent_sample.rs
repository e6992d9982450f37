//! SMA's bilinear sampling of the token map at the anchors: for each anchor (u, v) of a
//! camera, `out[a, c] = Σ_n w[a, n] · x[n, c]` over the camera's `rows × cols` tokens, with
//! the tent weights of the model code (`python/nexo_model/model.py`, `SMA.forward`):
//!
//! ```text
//! tx = min(max(u·cols − 0.5, 0), cols − 1)      ty likewise with v and rows
//! wx(col) = min(max(1 − (tx − col), 0), max((tx − col) + 1, 0))
//! w(n = row·cols + col) = wx(col) · wy(row)
//! ```
//!
//! The exported graph computes all `rows × cols` weights of every anchor (a [V, A, N]
//! tensor through a dozen element-wise passes) and multiplies them with the tokens as a
//! dense matrix product, although at most four weights per anchor are non-zero. Here only
//! the columns and rows within one token of `tx`, `ty` are evaluated, with the same f32
//! operations in the same order, and the non-zero terms are summed in ascending n with one
//! fused multiply-add each from zero: what the matrix product does with the zeros left out
//! (a zero term adds ±0, which leaves any sum as it is, +0 included). So the output is the
//! graph's bit for bit as long as the tokens are finite (a zero weight times an infinite
//! token is NaN in the product and nothing here); `model::tent_sample` checks the bits on
//! random anchors before it swaps the op in.
//!
//! One portable body; on x86-64 it is compiled a second time with FMA enabled, so that
//! `mul_add` is one instruction there (the crate's baseline has no FMA, and the library
//! call it falls back to would cost more than the whole sum). aarch64 has FMA in its
//! baseline.

/// The token grid the anchors are sampled on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TentGrid {
    /// Tokens per row and per column of one camera's map.
    pub cols: usize,
    pub rows: usize,
}

/// Why a call was refused (checked before anything is written).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TentError(pub &'static str);

impl std::fmt::Display for TentError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.0)
    }
}

impl std::error::Error for TentError {}

/// Samples one camera: `anchors` is A × 3 (u, v, depth; the depth is not used), `x` is
/// N × C tokens (N = rows·cols, row major), `out` A × C. Allocates nothing.
pub fn tent_sample(
    grid: TentGrid,
    anchors: &[f32],
    x: &[f32],
    channels: usize,
    out: &mut [f32],
) -> Result<(), TentError> {
    let n = grid.cols * grid.rows;
    if grid.cols == 0 || grid.rows == 0 {
        return Err(TentError("empty token grid"));
    }
    if !anchors.len().is_multiple_of(3) {
        return Err(TentError("anchors are not A × 3"));
    }
    if n.checked_mul(channels) != Some(x.len()) {
        return Err(TentError("tokens are not N × C"));
    }
    if (anchors.len() / 3).checked_mul(channels) != Some(out.len()) {
        return Err(TentError("output is not A × C"));
    }
    #[cfg(target_arch = "x86_64")]
    if super::cpu::uses_avx2() {
        // SAFETY: the CPU supports AVX2 and FMA (checked just above); the body is safe code.
        unsafe { body_fma(grid, anchors, x, channels, out) };
        return Ok(());
    }
    body(grid, anchors, x, channels, out);
    Ok(())
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn body_fma(grid: TentGrid, anchors: &[f32], x: &[f32], channels: usize, out: &mut [f32]) {
    body(grid, anchors, x, channels, out)
}

/// The tent weights along one axis of `len` tokens at normalized coordinate `t`: the first
/// token index and the weights of it and the next two (zero past the axis), in the graph's
/// operations (`t·len − 0.5`, clamped to [0, len − 1], minus the index, the two ReLUs and
/// their minimum).
#[inline(always)]
fn axis_weights(t: f32, len: usize) -> (usize, [f32; 3]) {
    let last = (len - 1) as f32;
    let p = (t * len as f32 - 0.5).max(0.0).min(last);
    // p is in [0, len − 1] (or NaN, which the casts take to 0): the non-zero weights are at
    // floor(p) and floor(p) + 1; floor(p) − 1 is evaluated too, so that no rounding of the
    // subtraction can hide a non-zero weight at the edge of the window.
    let first = (p as usize).saturating_sub(1);
    let mut w = [0f32; 3];
    for (k, wk) in w.iter_mut().enumerate() {
        let i = first + k;
        if i < len {
            let d = p - i as f32;
            *wk = (1.0 - d).max(0.0).min((d + 1.0).max(0.0));
        }
    }
    (first, w)
}

#[inline(always)]
fn body(grid: TentGrid, anchors: &[f32], x: &[f32], channels: usize, out: &mut [f32]) {
    for (anchor, y) in anchors.chunks_exact(3).zip(out.chunks_exact_mut(channels)) {
        let (c0, wx) = axis_weights(anchor[0], grid.cols);
        let (r0, wy) = axis_weights(anchor[1], grid.rows);
        y.fill(0.0);
        for (dr, &wr) in wy.iter().enumerate() {
            for (dc, &wc) in wx.iter().enumerate() {
                let w = wc * wr;
                if w == 0.0 {
                    continue;
                }
                let n = (r0 + dr) * grid.cols + c0 + dc;
                for (yc, &xc) in y.iter_mut().zip(&x[n * channels..(n + 1) * channels]) {
                    *yc = w.mul_add(xc, *yc);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The dense definition: every weight of the grid, in the graph's operations, summed
    /// over all N tokens in ascending order with a fused multiply-add each (zeros included).
    fn dense(grid: TentGrid, anchors: &[f32], x: &[f32], channels: usize) -> Vec<f32> {
        let mut out = vec![0f32; anchors.len() / 3 * channels];
        for (anchor, y) in anchors.chunks_exact(3).zip(out.chunks_exact_mut(channels)) {
            let tent = |t: f32, len: usize, i: usize| {
                let p = (t * len as f32 - 0.5).max(0.0).min((len - 1) as f32);
                let d = p - i as f32;
                (1.0 - d).max(0.0).min((d + 1.0).max(0.0))
            };
            for n in 0..grid.rows * grid.cols {
                let w = tent(anchor[0], grid.cols, n % grid.cols)
                    * tent(anchor[1], grid.rows, n / grid.cols);
                for (c, yc) in y.iter_mut().enumerate() {
                    *yc = w.mul_add(x[n * channels + c], *yc);
                }
            }
        }
        out
    }

    #[test]
    fn is_the_dense_sum_bit_for_bit() {
        let grid = TentGrid { cols: 18, rows: 10 };
        let channels = 64;
        let mut s = 0x9E37_79B9u32;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            s as f32 / u32::MAX as f32
        };
        let x: Vec<f32> = (0..grid.cols * grid.rows * channels)
            .map(|_| next() * 4.0 - 2.0)
            .collect();
        // Random anchors, anchors on token centres and edges, outside the image (clamped)
        // and at the corners.
        let mut anchors = vec![];
        for _ in 0..200 {
            anchors.extend([next() * 1.2 - 0.1, next() * 1.2 - 0.1, 5.0]);
        }
        for (u, v) in [
            (0.0, 0.0),
            (1.0, 1.0),
            (0.5 / 18.0, 0.5 / 10.0),
            (1.5 / 18.0, 9.5 / 10.0),
            (17.5 / 18.0, 0.25),
            (-3.0, 7.0),
            (0.5, 0.5),
        ] {
            anchors.extend([u, v, 1.0]);
        }
        let mut out = vec![f32::NAN; anchors.len() / 3 * channels];
        tent_sample(grid, &anchors, &x, channels, &mut out).unwrap();
        let want = dense(grid, &anchors, &x, channels);
        for (k, (g, w)) in out.iter().zip(&want).enumerate() {
            assert_eq!(
                g.to_bits(),
                w.to_bits(),
                "anchor {}, channel {}",
                k / channels,
                k % channels
            );
        }
        let mut portable = vec![f32::NAN; out.len()];
        body(grid, &anchors, &x, channels, &mut portable);
        assert!(portable
            .iter()
            .zip(&out)
            .all(|(a, b)| a.to_bits() == b.to_bits()));
    }

    #[test]
    fn refuses_mismatched_buffers_without_writing() {
        let grid = TentGrid { cols: 2, rows: 2 };
        let mut out = vec![7f32; 2 * 3];
        let x = [0f32; 4 * 3];
        let anchors = [0.5f32; 6];
        assert!(tent_sample(grid, &anchors[..5], &x, 3, &mut out).is_err());
        assert!(tent_sample(grid, &anchors, &x[..11], 3, &mut out).is_err());
        assert!(tent_sample(grid, &anchors, &x, 3, &mut out[..5]).is_err());
        assert!(tent_sample(TentGrid { cols: 0, rows: 2 }, &anchors, &[], 3, &mut out).is_err());
        assert!(out.iter().all(|&v| v == 7.0));
    }
}
