//! The element-wise passes of the fused linear layer's epilogue (GELU's scale and finish,
//! a scale, a residual add), compiled for the widest vector unit the CPU has.
//!
//! Why: the crate is built for baseline x86-64, so these loops were SSE (four lanes). A
//! GELU over a 24 × 256 row block spent about five times as long in them as in tract's
//! AVX-512 erf kernel between them (`perf annotate` of a frame). The bodies are plain
//! loops of IEEE multiplies and adds, one rounding each, no contraction (Rust does not fuse
//! `a * b + c`): whatever the vector width, every element gets the same bits as the
//! portable loop (tested below), so the fused layer keeps tract's bits.

use super::cpu::KernelPath;
use std::mem::MaybeUninit;

/// The loops themselves, inlined into each target-feature wrapper below (and called as they
/// are by the portable path).
mod body {
    use super::MaybeUninit;

    #[inline(always)]
    pub(super) fn scale(v: &mut [f32], s: f32) {
        v.iter_mut().for_each(|v| *v *= s);
    }
    #[inline(always)]
    pub(super) fn add(v: &mut [f32], r: &[f32]) {
        v.iter_mut().zip(r).for_each(|(v, r)| *v += *r);
    }
    #[inline(always)]
    pub(super) fn mul_into(d: &mut [MaybeUninit<f32>], x: &[f32], c: f32) {
        d.iter_mut().zip(x).for_each(|(d, x)| {
            d.write(*x * c);
        });
    }
    #[inline(always)]
    pub(super) fn gelu_finish(y: &mut [f32], e: &[f32]) {
        y.iter_mut()
            .zip(e)
            .for_each(|(y, e)| *y = (*y * 0.5) * (*e + 1.0));
    }
}

#[cfg(target_arch = "x86_64")]
mod wide {
    use super::body;
    use super::MaybeUninit;

    macro_rules! features {
        ($feat:literal, $scale:ident, $add:ident, $mul:ident, $finish:ident) => {
            /// # Safety
            /// The CPU has the features named in the attribute.
            #[target_feature(enable = $feat)]
            pub(super) unsafe fn $scale(v: &mut [f32], s: f32) {
                body::scale(v, s)
            }
            /// # Safety
            /// As above.
            #[target_feature(enable = $feat)]
            pub(super) unsafe fn $add(v: &mut [f32], r: &[f32]) {
                body::add(v, r)
            }
            /// # Safety
            /// As above.
            #[target_feature(enable = $feat)]
            pub(super) unsafe fn $mul(d: &mut [MaybeUninit<f32>], x: &[f32], c: f32) {
                body::mul_into(d, x, c)
            }
            /// # Safety
            /// As above.
            #[target_feature(enable = $feat)]
            pub(super) unsafe fn $finish(y: &mut [f32], e: &[f32]) {
                body::gelu_finish(y, e)
            }
        };
    }
    features!("avx512f", scale_512, add_512, mul_512, finish_512);
    features!("avx2", scale_256, add_256, mul_256, finish_256);
}

/// Calls the body for `path`: AVX-512 or AVX2 where the path asks for them and the CPU has
/// them (a cached feature check), the portable loop (which the compiler vectorizes for the
/// target's baseline) elsewhere.
macro_rules! dispatch {
    ($path:expr, $w512:ident, $w256:ident, $p:ident, ($($arg:expr),*)) => {
        match $path {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the guard checked that the CPU has AVX-512F.
            KernelPath::Avx512 if super::cpu::uses_avx512() => unsafe { wide::$w512($($arg),*) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the guard checked that the CPU has AVX2.
            KernelPath::Avx2 if super::cpu::uses_avx2() => unsafe { wide::$w256($($arg),*) },
            _ => body::$p($($arg),*),
        }
    };
}

/// `v[i] *= s`.
pub fn scale(v: &mut [f32], s: f32, path: KernelPath) {
    dispatch!(path, scale_512, scale_256, scale, (v, s))
}

/// `v[i] += r[i]` over the shorter of the two.
pub fn add(v: &mut [f32], r: &[f32], path: KernelPath) {
    dispatch!(path, add_512, add_256, add, (v, r))
}

/// `d[i] = x[i] · c` over the shorter of the two (every element of `d` written when
/// `d.len() <= x.len()`).
pub fn mul_into(d: &mut [MaybeUninit<f32>], x: &[f32], c: f32, path: KernelPath) {
    dispatch!(path, mul_512, mul_256, mul_into, (d, x, c))
}

/// GELU's last step as tract's `GeluExact` rounds it: `y[i] = (y[i] · 0.5) · (e[i] + 1)`,
/// `e` the erf of `y / √2`.
pub fn gelu_finish(y: &mut [f32], e: &[f32], path: KernelPath) {
    dispatch!(path, finish_512, finish_256, gelu_finish, (y, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Values of every kind, including ones where a fused multiply-add would round
    /// differently, and lengths that leave vector tails.
    fn values(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed;
        (0..n)
            .map(|i| {
                s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                let u = (s >> 8) as f32 / (1u32 << 24) as f32;
                match i % 7 {
                    0 => (u - 0.5) * 1e-38,
                    1 => (u - 0.5) * 3e38,
                    2 => 1.0 + u * f32::EPSILON * 4.0,
                    _ => (u - 0.5) * 20.0,
                }
            })
            .collect()
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|v| v.to_bits()).collect()
    }

    #[test]
    fn every_path_gives_the_portable_bits() {
        for path in KernelPath::all().into_iter().filter(|p| p.supported()) {
            for n in [0, 1, 3, 15, 16, 17, 63, 1000, 1024] {
                let (x, r) = (values(n, 7), values(n, 11));
                let c = std::f32::consts::FRAC_1_SQRT_2;

                let (mut a, mut b) = (x.clone(), x.clone());
                scale(&mut a, 0.125_7, path);
                body::scale(&mut b, 0.125_7);
                assert_eq!(bits(&a), bits(&b), "scale {path:?} n={n}");

                let (mut a, mut b) = (x.clone(), x.clone());
                add(&mut a, &r, path);
                body::add(&mut b, &r);
                assert_eq!(bits(&a), bits(&b), "add {path:?} n={n}");

                let mut d = vec![MaybeUninit::new(f32::NAN); n];
                mul_into(&mut d, &x, c, path);
                // SAFETY: every element was initialized (to NaN), and mul_into wrote them all.
                let d: Vec<f32> = d.iter().map(|v| unsafe { v.assume_init() }).collect();
                let want: Vec<f32> = x.iter().map(|v| v * c).collect();
                assert_eq!(bits(&d), bits(&want), "mul_into {path:?} n={n}");

                let (mut a, mut b) = (x.clone(), x.clone());
                gelu_finish(&mut a, &r, path);
                body::gelu_finish(&mut b, &r);
                let want: Vec<f32> = x
                    .iter()
                    .zip(&r)
                    .map(|(y, e)| (y * 0.5) * (e + 1.0))
                    .collect();
                assert_eq!(bits(&a), bits(&b), "gelu_finish {path:?} n={n}");
                assert_eq!(bits(&a), bits(&want), "gelu_finish {path:?} n={n}");
            }
        }
    }
}
