//! SMA's spatial bias between patch centres and anchors, for one camera:
//! `bias[i, j] = m[j] − ((cx[i] − u[j])² + (cy[i] − v[j])²) · s` over N patch centres
//! `(cx, cy)` and A anchors `(u, v)` with their mask term `m` (`(mask − 1)·1e4`), `s` the
//! block's `1/σ_l²`. The exported graph computes it as seven element-wise nodes over
//! `[V, N, A]` tensors (two subtractions, two squares, an add, a multiply, a subtraction),
//! each a pass over 1.1 MB for six cameras, on one thread.
//!
//! One pass here, anchors in the vector lanes: the body is plain IEEE subtractions,
//! multiplies and adds in the graph's order, one rounding each, no contraction (Rust does
//! not fuse `a * b + c`), compiled for AVX-512F, AVX2 and the baseline; every path gives
//! tract's bits (tested against the portable loop, and the op against tract's subgraph).

use super::cpu::KernelPath;

/// Why a call was refused (checked before anything is written).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AnchorBiasError(pub &'static str);

mod body {
    /// One camera, rows i of `out` (A values each).
    #[inline(always)]
    pub(super) fn bias(
        cx: &[f32],
        cy: &[f32],
        u: &[f32],
        v: &[f32],
        m: &[f32],
        s: f32,
        out: &mut [f32],
    ) {
        let a = u.len();
        for ((row, &x), &y) in out.chunks_exact_mut(a).zip(cx).zip(cy) {
            for (j, o) in row.iter_mut().enumerate() {
                let (dx, dy) = (x - u[j], y - v[j]);
                *o = m[j] - (dx * dx + dy * dy) * s;
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod wide {
    use super::body;

    /// # Safety
    /// The CPU has AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn bias_512(
        cx: &[f32],
        cy: &[f32],
        u: &[f32],
        v: &[f32],
        m: &[f32],
        s: f32,
        out: &mut [f32],
    ) {
        body::bias(cx, cy, u, v, m, s, out)
    }

    /// # Safety
    /// The CPU has AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn bias_256(
        cx: &[f32],
        cy: &[f32],
        u: &[f32],
        v: &[f32],
        m: &[f32],
        s: f32,
        out: &mut [f32],
    ) {
        body::bias(cx, cy, u, v, m, s, out)
    }
}

/// One camera's bias `[N, A]` (row-major) from the patch centres `cx`, `cy` (N each) and
/// the anchors' `u`, `v` and mask terms `m` (A each), on the body of `path` (where the CPU
/// has it; the portable loop otherwise). Checks the lengths before writing.
pub fn anchor_bias(
    cx: &[f32],
    cy: &[f32],
    u: &[f32],
    v: &[f32],
    m: &[f32],
    s: f32,
    out: &mut [f32],
    path: KernelPath,
) -> Result<(), AnchorBiasError> {
    let (n, a) = (cx.len(), u.len());
    if cy.len() != n || v.len() != a || m.len() != a || n.checked_mul(a) != Some(out.len()) {
        return Err(AnchorBiasError(
            "centres, anchors or output of other lengths",
        ));
    }
    match path {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the guard checked that the CPU has AVX-512F.
        KernelPath::Avx512 if super::cpu::uses_avx512() => unsafe {
            wide::bias_512(cx, cy, u, v, m, s, out)
        },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the guard checked that the CPU has AVX2.
        KernelPath::Avx2 if super::cpu::uses_avx2() => unsafe {
            wide::bias_256(cx, cy, u, v, m, s, out)
        },
        _ => body::bias(cx, cy, u, v, m, s, out),
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every path against an f64 evaluation of the same roundings (each operation rounded
    /// to f32 in the graph's order), with values where a fused multiply-add would round
    /// differently, and lengths that leave vector tails.
    #[test]
    fn every_path_gives_the_graphs_roundings() {
        let (n, a) = (7, 37);
        let mut st = 11u32;
        let mut next = || {
            st = st.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (st >> 8) as f32 / (1u32 << 24) as f32
        };
        let cx: Vec<f32> = (0..n).map(|_| next()).collect();
        let cy: Vec<f32> = (0..n).map(|_| next()).collect();
        let u: Vec<f32> = (0..a).map(|_| next() * 1.2 - 0.1).collect();
        let v: Vec<f32> = (0..a).map(|_| next() * 1.2 - 0.1).collect();
        let m: Vec<f32> = (0..a)
            .map(|j| if j % 5 == 0 { -1e4 } else { 0.0 })
            .collect();
        let s = 44.444_443;
        let r = |x: f64| x as f32 as f64;
        let mut want = vec![0u32; n * a];
        for i in 0..n {
            for j in 0..a {
                let dx = r(cx[i] as f64 - u[j] as f64);
                let dy = r(cy[i] as f64 - v[j] as f64);
                let d2 = r(r(dx * dx) + r(dy * dy));
                want[i * a + j] = (r(m[j] as f64 - r(d2 * s as f64)) as f32).to_bits();
            }
        }
        for path in KernelPath::all() {
            let mut out = vec![f32::NAN; n * a];
            anchor_bias(&cx, &cy, &u, &v, &m, s, &mut out, path).unwrap();
            let got: Vec<u32> = out.iter().map(|x| x.to_bits()).collect();
            assert_eq!(got, want, "{path:?}");
        }
        let mut short = vec![7.0; n * a - 1];
        assert!(anchor_bias(&cx, &cy, &u, &v, &m, s, &mut short, KernelPath::Scalar).is_err());
        assert!(short.iter().all(|&x| x == 7.0));
    }
}
