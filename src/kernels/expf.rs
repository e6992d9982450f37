//! `exp` in f32 as a Cephes polynomial, shared by the kernels that exponentiate (the
//! attention's softmax and the anchor prior). The SIMD twins in `attention/` use these
//! constants with fused multiply-adds; the functions here use none, so they give the same
//! bits on every target and dispatch path.

pub(crate) const EXP_HI: f32 = 88.376_26;
/// ln(FLT_MIN): below this exp is a denormal or 0; the kernels return exactly 0.
pub(crate) const EXP_LO: f32 = -87.336_55;
pub(crate) const LOG2E: f32 = std::f32::consts::LOG2_E;
pub(crate) const LN2_HI: f32 = 0.693_359_4;
pub(crate) const LN2_LO: f32 = -2.121_944_4e-4;
pub(crate) const P0: f32 = 1.987_569_1e-4;
pub(crate) const P1: f32 = 1.398_199_9e-3;
pub(crate) const P2: f32 = 8.333_452e-3;
pub(crate) const P3: f32 = 4.166_579_6e-2;
pub(crate) const P4: f32 = 0.166_666_65;
pub(crate) const P5: f32 = 0.5;

/// 1.5·2²³: an f32 integer below 2²² in magnitude plus this has that integer in its low bits.
pub(crate) const SHIFTER: f32 = 12_582_912.0;

/// The polynomial on an argument already within `[EXP_LO, EXP_HI]`.
#[inline(always)]
fn exp_in_range(x: f32) -> f32 {
    let fx = (x * LOG2E).round_ties_even();
    let r = x - fx * LN2_HI - fx * LN2_LO;
    let r2 = r * r;
    let mut y = P0;
    y = y * r + P1;
    y = y * r + P2;
    y = y * r + P3;
    y = y * r + P4;
    y = y * r + P5;
    y = y * r2 + r + 1.0;
    // fx is an integer in [−126, 128]; adding 1.5·2²³ puts it in the low mantissa bits, which
    // maps to vector integer lanes (`fx as i32` saturates, which compilers scalarize). The
    // biased exponent is then a normal one (or +inf at the top).
    let n = (fx + SHIFTER).to_bits().wrapping_sub(SHIFTER.to_bits());
    y * f32::from_bits(n.wrapping_add(127) << 23)
}

/// exp(x): NaN stays NaN, exactly 0 below [`EXP_LO`], saturating at [`EXP_HI`].
#[inline]
pub(crate) fn exp_scalar(x: f32) -> f32 {
    if x.is_nan() {
        return x;
    }
    if x < EXP_LO {
        return 0.0;
    }
    exp_in_range(x.min(EXP_HI))
}

/// exp of every lane without branches, so that the compiler maps the loop to the target's
/// vector registers: the same bits as [`exp_scalar`] for every non-NaN lane; a NaN lane
/// gives 0 (callers mask such lanes out).
#[inline(always)]
pub(crate) fn exp_lanes<const L: usize>(x: [f32; L]) -> [f32; L] {
    let mut y = [0f32; L];
    for k in 0..L {
        let keep = x[k] >= EXP_LO;
        // A lane that is not kept goes through the polynomial as 0, not as EXP_LO, where the
        // final product is a denormal (slow on x86 cores that take a microcode assist for
        // it when the thread does not flush denormals; the prior puts many lanes there).
        let e = exp_in_range(if keep { x[k].min(EXP_HI) } else { 0.0 });
        y[k] = if keep { e } else { 0.0 };
    }
    y
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn within_two_ulp_of_f64_and_the_lanes_equal_the_scalar() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let lanes = exp_lanes([x, x * 0.5, -x, x - 0.3]);
            for (k, &xi) in [x, x * 0.5, -x, x - 0.3].iter().enumerate() {
                let e = exp_scalar(xi);
                assert_eq!(lanes[k].to_bits(), e.to_bits(), "{xi}");
                let want = (xi as f64).exp();
                if want < f32::MAX as f64 && want > f32::MIN_POSITIVE as f64 {
                    let ulp = (want as f32).to_bits().abs_diff(e.to_bits());
                    worst = worst.max(ulp as f64);
                }
            }
            x += 0.0137;
        }
        assert!(worst <= 2.0, "{worst} ulp");
    }

    #[test]
    fn edges_are_defined() {
        assert_eq!(exp_scalar(0.0), 1.0);
        assert_eq!(exp_scalar(-100.0), 0.0);
        assert!(exp_scalar(f32::NAN).is_nan());
        assert_eq!(
            exp_lanes([f32::NEG_INFINITY, f32::NAN, -88.0, 0.0]),
            [0.0, 0.0, 0.0, 1.0]
        );
        // Saturates at EXP_HI: past it, exp(EXP_HI) (finite, near f32::MAX), not inf or NaN.
        assert_eq!(exp_scalar(1000.0), exp_scalar(EXP_HI));
        assert!(exp_scalar(EXP_HI).is_finite() && exp_scalar(EXP_HI) > 1e38);
        assert_eq!(exp_lanes([1000.0])[0], exp_scalar(EXP_HI));
    }
}
