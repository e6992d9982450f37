//! A transposed convolution whose kernel equals its stride (the depth head's ×2
//! upsamplings): every output pixel receives exactly one kernel tap, so it is a 1×1
//! convolution to `O·kh·kw` channels ([`super::pointwise::pointwise`]) whose channel
//! `(o·kh + a)·kw + b` at input pixel (i, j) is output pixel (i·kh + a, j·kw + b) of channel
//! o. This file is the second half: the scatter with the bias, then the element-wise steps
//! that follow in the graph (skip additions, ReLU), on one image.

/// An element-wise step after the scatter, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DeconvStep {
    /// `y + extra[i]`, the op's i-th extra input (same shape as y).
    Add(usize),
    /// `max(y, 0)` as x86's `maxps(y, 0)` orders it: `y > 0 ? y : 0` (so −0 and NaN give +0).
    Relu,
}

/// Scatters one image's `O·kh·kw × H·W` product `cols` into `out` (`O × H·kh × W·kw`)
/// adding `bias[o]`, then runs `steps` with `extra[i]` the image's part of extra input i.
/// Shapes are the caller's to check (the op does, once per run).
///
/// One pass: each output row gets its taps, its bias and all the steps while it is in
/// registers (the steps as separate passes over the image cost as much as the scatter); each
/// element sees the same operations in the same order either way (`b + v`, then the steps).
/// Kernels two wide (the head's) interleave their taps with AVX2 where the CPU has it.
pub fn scatter(
    cols: &[f32],
    bias: &[f32],
    [h, w]: [usize; 2],
    [kh, kw]: [usize; 2],
    steps: &[DeconvStep],
    extra: &[&[f32]],
    out: &mut [f32],
) {
    let (oh, ow) = (h * kh, w * kw);
    let p = h * w;
    // The AVX2 rows read the extra inputs unchecked: taken only when every one covers the
    // output (the scalar loop below checks each index).
    #[cfg(target_arch = "x86_64")]
    let wide = kw == 2
        && super::cpu::uses_avx2()
        && extra.iter().all(|e| e.len() >= out.len())
        && out.len() >= bias.len() * oh * ow;
    for (o, &b) in bias.iter().enumerate() {
        for i in 0..h {
            for a in 0..kh {
                let at = o * oh * ow + (i * kh + a) * ow;
                let row = &mut out[at..at + ow];
                let tap = |bb: usize| &cols[((o * kh + a) * kw + bb) * p + i * w..][..w];
                #[cfg(target_arch = "x86_64")]
                if wide {
                    // SAFETY: the CPU has AVX2 (checked above); the two taps hold w floats
                    // and the row 2·w (slices); every extra input holds at least out's
                    // length (checked above), so 2·w floats from `at`.
                    unsafe { avx2::row2(tap(0), tap(1), b, steps, extra, at, row) };
                    continue;
                }
                for bb in 0..kw {
                    for (j, &v) in tap(bb).iter().enumerate() {
                        // tract's DeconvSum starts from the bias and adds the tap: b + v.
                        row[j * kw + bb] = b + v;
                    }
                }
                for step in steps {
                    match *step {
                        DeconvStep::Add(e) => {
                            let e = &extra[e][at..at + ow];
                            row.iter_mut().zip(e).for_each(|(y, e)| *y += *e);
                        }
                        DeconvStep::Relu => row.iter_mut().for_each(|y| *y = relu(*y)),
                    }
                }
            }
        }
    }
}

/// x86's `maxps(y, 0)`: `y > 0 ? y : 0` (−0 and NaN give +0).
#[inline]
fn relu(y: f32) -> f32 {
    if y > 0.0 {
        y
    } else {
        0.0
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::*;
    use std::arch::x86_64::*;

    /// One output row of a kernel two wide: `row[2j + bb] = b + tap_bb[j]`, then the steps.
    ///
    /// # Safety
    /// AVX2 present; `t0`, `t1` hold w floats; `row` 2·w; each extra input has 2·w floats
    /// from `at`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn row2(
        t0: &[f32],
        t1: &[f32],
        b: f32,
        steps: &[DeconvStep],
        extra: &[&[f32]],
        at: usize,
        row: &mut [f32],
    ) {
        let w = t0.len();
        let whole = w / 8 * 8;
        let (vb, zero) = (_mm256_set1_ps(b), _mm256_setzero_ps());
        // SAFETY: j + 8 ≤ w, so taps j..j+8 and row (and extra) 2j..2j+16 are inside.
        unsafe {
            for j in (0..whole).step_by(8) {
                let y0 = _mm256_add_ps(vb, _mm256_loadu_ps(t0.as_ptr().add(j)));
                let y1 = _mm256_add_ps(vb, _mm256_loadu_ps(t1.as_ptr().add(j)));
                let lo = _mm256_unpacklo_ps(y0, y1);
                let hi = _mm256_unpackhi_ps(y0, y1);
                let mut ya = _mm256_permute2f128_ps::<0x20>(lo, hi);
                let mut yb = _mm256_permute2f128_ps::<0x31>(lo, hi);
                for step in steps {
                    match *step {
                        DeconvStep::Add(e) => {
                            let e = extra[e].as_ptr().add(at + 2 * j);
                            ya = _mm256_add_ps(ya, _mm256_loadu_ps(e));
                            yb = _mm256_add_ps(yb, _mm256_loadu_ps(e.add(8)));
                        }
                        DeconvStep::Relu => {
                            ya = _mm256_max_ps(ya, zero);
                            yb = _mm256_max_ps(yb, zero);
                        }
                    }
                }
                _mm256_storeu_ps(row.as_mut_ptr().add(2 * j), ya);
                _mm256_storeu_ps(row.as_mut_ptr().add(2 * j + 8), yb);
            }
        }
        for j in whole..w {
            for (bb, t) in [t0, t1].into_iter().enumerate() {
                let mut y = b + t[j];
                for step in steps {
                    match *step {
                        DeconvStep::Add(e) => y += extra[e][at + 2 * j + bb],
                        DeconvStep::Relu => y = relu(y),
                    }
                }
                row[2 * j + bb] = y;
            }
        }
    }
}
