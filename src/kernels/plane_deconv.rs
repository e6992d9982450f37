//! A single-channel transposed convolution with overlapping taps, on one image: the depth
//! head's exact ×4 bilinear upsampling of the anchor prior (an 8×8 kernel at stride 4, so
//! each output pixel receives 2×2 taps). tract runs it as a matmul with one input channel
//! into a `[kh·kw, H·W]` column tensor and a `DeconvSum` that scatters the 64 kernel
//! positions one after the other onto the output; here each output pixel gathers its few
//! taps directly, in the same order (kernel row-major, from the bias up), so the sums are
//! tract's bit for bit.

/// Most taps along one axis: a kernel at most this many strides long.
pub(crate) const MAX_TAPS: usize = 4;

/// The taps one output row (or column) receives: kernel index and input index, ascending in
/// the kernel index (tract's order).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Taps {
    pub len: u8,
    pub kernel: [u16; MAX_TAPS],
    pub input: [u16; MAX_TAPS],
}

/// The taps of each of `outputs` positions along an axis with `inputs` input positions,
/// `kernel` taps at `stride`, `pad` before; `None` when a position would receive more than
/// [`MAX_TAPS`] or an index does not fit 16 bits.
pub fn axis_taps(
    outputs: usize,
    inputs: usize,
    kernel: usize,
    stride: usize,
    pad: usize,
) -> Option<Vec<Taps>> {
    if stride == 0 || inputs > u16::MAX as usize || kernel > u16::MAX as usize {
        return None;
    }
    (0..outputs)
        .map(|o| {
            let mut t = Taps::default();
            for k in 0..kernel {
                // Output o = input i · stride + k − pad.
                let Some(shifted) = (o + pad).checked_sub(k) else {
                    continue;
                };
                if shifted % stride != 0 || shifted / stride >= inputs {
                    continue;
                }
                if t.len as usize == MAX_TAPS {
                    return None;
                }
                t.kernel[t.len as usize] = k as u16;
                t.input[t.len as usize] = (shifted / stride) as u16;
                t.len += 1;
            }
            Some(t)
        })
        .collect()
}

/// One image: `x` is `ih × iw` (row-major, `iw` = its row length), `weights` `kh × kw`
/// (`kw` its row length), `out` `rows.len() × cols.len()`. `out[r][c] = bias + Σ x·w` over
/// the taps of row r and column c, added in kernel row-major order. Lengths are the
/// caller's to check (the op does, once per run); an index out of range panics, which the
/// worker pool reports as an error.
#[allow(clippy::too_many_arguments)]
pub fn plane_deconv(
    x: &[f32],
    iw: usize,
    weights: &[f32],
    kw: usize,
    bias: f32,
    rows: &[Taps],
    cols: &[Taps],
    out: &mut [f32],
) {
    // Every position with two taps on both axes (the prior's upsampling of its padded map):
    // constant trip counts, which the compiler unrolls.
    if rows.iter().chain(cols).all(|t| t.len == 2) {
        return uniform::<2, 2>(x, iw, weights, kw, bias, rows, cols, out);
    }
    let ow = cols.len();
    for (r, row) in rows.iter().enumerate() {
        let line = &mut out[r * ow..(r + 1) * ow];
        for (y, col) in line.iter_mut().zip(cols) {
            let mut acc = bias;
            for a in 0..row.len as usize {
                let xr = &x[row.input[a] as usize * iw..];
                let wr = &weights[row.kernel[a] as usize * kw..];
                for b in 0..col.len as usize {
                    acc += xr[col.input[b] as usize] * wr[col.kernel[b] as usize];
                }
            }
            *y = acc;
        }
    }
}

/// [`plane_deconv`] where every row has `R` taps and every column `C`: the same sums.
#[allow(clippy::too_many_arguments)]
fn uniform<const R: usize, const C: usize>(
    x: &[f32],
    iw: usize,
    weights: &[f32],
    kw: usize,
    bias: f32,
    rows: &[Taps],
    cols: &[Taps],
    out: &mut [f32],
) {
    let ow = cols.len();
    for (r, row) in rows.iter().enumerate() {
        let line = &mut out[r * ow..(r + 1) * ow];
        let xr: [&[f32]; R] = std::array::from_fn(|a| &x[row.input[a] as usize * iw..]);
        let wr: [&[f32]; R] = std::array::from_fn(|a| &weights[row.kernel[a] as usize * kw..]);
        for (y, col) in line.iter_mut().zip(cols) {
            let mut acc = bias;
            for a in 0..R {
                for b in 0..C {
                    acc += xr[a][col.input[b] as usize] * wr[a][col.kernel[b] as usize];
                }
            }
            *y = acc;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against a scatter written as tract's DeconvSum is (kernel positions one after the
    /// other, each onto every input pixel), in f64 for the values, bitwise for the order.
    #[test]
    fn gathers_what_a_scatter_adds() {
        let (ih, iw, kh, kw, s, p) = (5, 7, 8, 8, 4, 6);
        let (oh, ow) = ((ih - 1) * s + kh - 2 * p, (iw - 1) * s + kw - 2 * p);
        let x: Vec<f32> = (0..ih * iw).map(|i| (i as f32 * 0.37).sin()).collect();
        let w: Vec<f32> = (0..kh * kw).map(|i| (i as f32 * 0.11).cos()).collect();
        let mut want = vec![0.5f32; oh * ow];
        for ky in 0..kh {
            for kx in 0..kw {
                for iy in 0..ih {
                    for ix in 0..iw {
                        let (oy, ox) = (iy * s + ky, ix * s + kx);
                        if oy < p || ox < p || oy - p >= oh || ox - p >= ow {
                            continue;
                        }
                        want[(oy - p) * ow + ox - p] += x[iy * iw + ix] * w[ky * kw + kx];
                    }
                }
            }
        }
        let rows = axis_taps(oh, ih, kh, s, p).unwrap();
        let cols = axis_taps(ow, iw, kw, s, p).unwrap();
        assert!(rows.iter().chain(&cols).all(|t| t.len == 2));
        let mut got = vec![0f32; oh * ow];
        plane_deconv(&x, iw, &w, kw, 0.5, &rows, &cols, &mut got);
        assert_eq!(
            got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            want.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    }

    #[test]
    fn refuses_kernels_longer_than_the_tap_arrays() {
        assert!(axis_taps(12, 8, 5 * 2, 2, 0).is_none()); // 5 taps at output 8
        assert!(axis_taps(10, 3, 8, 0, 0).is_none());
        let t = axis_taps(6, 3, 2, 2, 0).unwrap();
        assert!(t.iter().all(|t| t.len == 1));
    }
}
