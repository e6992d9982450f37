//! Depth to space with blocks of 2 × 2 (the depth head's last pixel shuffle): one plane of
//! `[2, 2, H, W]` sub-pixel maps → `[2H, 2W]`, `out[2y + a][2x + b] = in[a][b][y][x]`.
//! A permutation: no arithmetic, the same bits on every target. Each output row interleaves
//! two input rows; the loop is written so that the compiler turns it into vector unpacks.

/// Why a call was refused (checked before anything is written).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DepthToSpaceError(pub &'static str);

/// One plane: `x` is `[2, 2, h, w]`, `out` `[2h, 2w]`.
pub fn depth_to_space_2x2(
    x: &[f32],
    [h, w]: [usize; 2],
    out: &mut [f32],
) -> Result<(), DepthToSpaceError> {
    let p = h
        .checked_mul(w)
        .ok_or(DepthToSpaceError("plane too large"))?;
    if x.len() != 4 * p || out.len() != 4 * p {
        return Err(DepthToSpaceError(
            "input or output of another size than 4 · H · W",
        ));
    }
    if p == 0 {
        return Ok(());
    }
    for (r, row) in out.chunks_exact_mut(2 * w).enumerate() {
        let (y, a) = (r / 2, r % 2);
        let t0 = &x[(2 * a) * p + y * w..][..w];
        let t1 = &x[(2 * a + 1) * p + y * w..][..w];
        for ((pair, &v0), &v1) in row.chunks_exact_mut(2).zip(t0).zip(t1) {
            pair[0] = v0;
            pair[1] = v1;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_index_formula_and_refuses_other_sizes() {
        let (h, w) = (3, 5);
        let x: Vec<f32> = (0..4 * h * w).map(|i| i as f32).collect();
        let mut out = vec![f32::NAN; 4 * h * w];
        depth_to_space_2x2(&x, [h, w], &mut out).unwrap();
        for y in 0..h {
            for a in 0..2 {
                for xx in 0..w {
                    for b in 0..2 {
                        let want = x[((a * 2 + b) * h + y) * w + xx];
                        assert_eq!(out[(2 * y + a) * 2 * w + 2 * xx + b], want);
                    }
                }
            }
        }
        let mut short = vec![7.0; 4 * h * w - 1];
        assert!(depth_to_space_2x2(&x, [h, w], &mut short).is_err());
        assert!(short.iter().all(|&v| v == 7.0));
    }
}
