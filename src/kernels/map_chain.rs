//! A chain of element-wise steps over one buffer, the roundings of tract's own nodes: the
//! body of [`crate::model::map_chain::NexoMapChain`] (the network's output stage,
//! `exp(clamp(log-depth))` and `1 + exp(clamp(c))`, which tract runs on one thread).
//!
//! Each step is one IEEE operation per element (add, multiply, maximum, minimum: the
//! vectorizer may widen them, never change their rounding), or tract-linalg's own `exp`
//! kernel (`Func::Exp`, what tract's `Exp` node calls), run on blocks of the buffer.

use super::cpu::KernelPath;
use tract_onnx::tract_core::tract_linalg::element_wise::ElementWise;

/// One step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MapStep {
    /// `y + r`, r the chain's second input (same shape).
    AddInput,
    /// `y + c`, `y · c`, `max(y, c)`, `min(y, c)` with a constant.
    Add(f32),
    Mul(f32),
    Max(f32),
    Min(f32),
    /// tract-linalg's `exp`.
    Exp,
}

/// Why a chain could not run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct MapChainError(pub &'static str);

/// tract-linalg's exp kernel, fetched once per process (a fetch allocates a box).
fn exp_kernel() -> Result<&'static dyn ElementWise<f32>, MapChainError> {
    use tract_onnx::tract_core::tract_linalg::routines::Func;
    static K: std::sync::OnceLock<Option<Box<dyn ElementWise<f32>>>> = std::sync::OnceLock::new();
    K.get_or_init(|| Func::Exp.ew_f32().ok())
        .as_deref()
        .ok_or(MapChainError("tract-linalg has no exp kernel here"))
}

/// Fetches the kernels at start-up, so that the first frame does not allocate.
pub fn prepare() -> Result<(), MapChainError> {
    exp_kernel().map(|_| ())
}

/// Elements per block: every step runs over a block while it is in L1.
const BLOCK: usize = 2048;

/// The steps over one block: `y = x`, then each step in place. Inlined into each
/// target-feature wrapper below, so that the compiler widens the loops to the vector unit
/// (the crate is built for baseline x86-64: SSE) without changing a rounding.
#[inline(always)]
fn block_body(
    steps: &[MapStep],
    x: &[f32],
    r: &[f32],
    y: &mut [f32],
    exp: Option<&dyn ElementWise<f32>>,
) -> Result<(), MapChainError> {
    y.copy_from_slice(x);
    for step in steps {
        match *step {
            MapStep::AddInput => y.iter_mut().zip(r).for_each(|(y, r)| *y += *r),
            MapStep::Add(c) => y.iter_mut().for_each(|y| *y += c),
            MapStep::Mul(c) => y.iter_mut().for_each(|y| *y *= c),
            MapStep::Max(c) => y.iter_mut().for_each(|y| *y = y.max(c)),
            MapStep::Min(c) => y.iter_mut().for_each(|y| *y = y.min(c)),
            MapStep::Exp => exp
                .ok_or(MapChainError("no exp kernel"))?
                .run(y)
                .map_err(|_| MapChainError("tract's exp kernel failed"))?,
        }
    }
    Ok(())
}

#[cfg(target_arch = "x86_64")]
mod wide {
    use super::{block_body, ElementWise, MapChainError, MapStep};

    macro_rules! wide_body {
        ($feat:literal, $name:ident) => {
            /// # Safety
            /// The CPU has the features named in the attribute.
            #[target_feature(enable = $feat)]
            pub(super) unsafe fn $name(
                steps: &[MapStep],
                x: &[f32],
                r: &[f32],
                y: &mut [f32],
                exp: Option<&dyn ElementWise<f32>>,
            ) -> Result<(), MapChainError> {
                block_body(steps, x, r, y, exp)
            }
        };
    }
    wide_body!("avx512f", body_512);
    wide_body!("avx2", body_256);
}

/// Runs `steps` over `x` into `y` (as long as `x`); `r` (as long as `x`) is the second
/// input of [`MapStep::AddInput`]. Every path gives the same bits. Allocates nothing.
pub fn map_chain(
    steps: &[MapStep],
    x: &[f32],
    r: Option<&[f32]>,
    y: &mut [f32],
    path: KernelPath,
) -> Result<(), MapChainError> {
    if x.len() != y.len() {
        return Err(MapChainError("the output is not as long as the input"));
    }
    let r = match r {
        Some(r) if r.len() == x.len() => r,
        Some(_) => {
            return Err(MapChainError(
                "the second input is not as long as the first",
            ))
        }
        None if steps.contains(&MapStep::AddInput) => {
            return Err(MapChainError("a step adds a second input that is missing"))
        }
        None => &[],
    };
    let exp = if steps.contains(&MapStep::Exp) {
        Some(exp_kernel()?)
    } else {
        None
    };
    for (b, y) in y.chunks_mut(BLOCK).enumerate() {
        let at = b * BLOCK..b * BLOCK + y.len();
        let r = r.get(at.clone()).unwrap_or(&[]);
        let x = &x[at];
        match path {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the guard checked that the CPU has AVX-512F.
            KernelPath::Avx512 if super::cpu::uses_avx512() => unsafe {
                wide::body_512(steps, x, r, y, exp)
            },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the guard checked that the CPU has AVX2.
            KernelPath::Avx2 if super::cpu::uses_avx2() => unsafe {
                wide::body_256(steps, x, r, y, exp)
            },
            _ => block_body(steps, x, r, y, exp),
        }?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against an f64 evaluation of the same roundings (each step rounded to f32; exp
    /// within tract's kernel's accuracy), every path bit for bit with the portable one,
    /// and the lengths checked.
    #[test]
    fn steps_in_order_against_f64_on_every_path() {
        let n = 5000;
        let x: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin() * 8.0).collect();
        let r: Vec<f32> = (0..n).map(|i| (i as f32 * 0.11).cos()).collect();
        let steps = [
            MapStep::AddInput,
            MapStep::Add(2.25),
            MapStep::Max(-2.25),
            MapStep::Min(5.010_635),
            MapStep::Mul(0.5),
            MapStep::Exp,
        ];
        let want: Vec<f64> = x
            .iter()
            .zip(&r)
            .map(|(&x, &r)| {
                let t = x + r;
                let t = t + 2.25;
                // max then min, as the steps (not clamp, whose NaN rule differs).
                #[allow(clippy::manual_clamp)]
                let t = t.max(-2.25).min(5.010_635) * 0.5;
                (t as f64).exp()
            })
            .collect();
        let mut portable = vec![0f32; n];
        map_chain(&steps, &x, Some(&r), &mut portable, KernelPath::Scalar).unwrap();
        for (g, w) in portable.iter().zip(&want) {
            assert!(((*g as f64) - w).abs() <= 4e-7 * w.abs(), "{g} vs {w}");
        }
        for path in KernelPath::all() {
            let mut y = vec![0f32; n];
            map_chain(&steps, &x, Some(&r), &mut y, path).unwrap();
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&y), bits(&portable), "{path:?}");
        }
        let mut y = vec![0f32; n];
        assert!(map_chain(&steps, &x, None, &mut y, KernelPath::Scalar).is_err());
        assert!(map_chain(&steps, &x, Some(&r[1..]), &mut y, KernelPath::Scalar).is_err());
        assert!(map_chain(&steps, &x[1..], Some(&r), &mut y, KernelPath::Scalar).is_err());
        assert!(map_chain(&[MapStep::Add(1.0)], &x, None, &mut y, KernelPath::Scalar).is_ok());
    }
}
