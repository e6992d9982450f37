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
    for (o, &b) in bias.iter().enumerate() {
        let plane = &mut out[o * oh * ow..(o + 1) * oh * ow];
        for a in 0..kh {
            for bb in 0..kw {
                let src = &cols[((o * kh + a) * kw + bb) * p..][..p];
                for i in 0..h {
                    let row = &mut plane[(i * kh + a) * ow..][..ow];
                    for (j, &v) in src[i * w..(i + 1) * w].iter().enumerate() {
                        // tract's DeconvSum starts from the bias and adds the tap: b + v.
                        row[j * kw + bb] = b + v;
                    }
                }
            }
        }
    }
    for step in steps {
        match *step {
            DeconvStep::Add(i) => out.iter_mut().zip(extra[i]).for_each(|(y, e)| *y += *e),
            DeconvStep::Relu => out
                .iter_mut()
                .for_each(|y| *y = if *y > 0.0 { *y } else { 0.0 }),
        }
    }
}
