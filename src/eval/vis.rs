//! What a person looks at: colour-mapped depth, ground truth and error PNGs per camera
//! (`--vis DIR`), and the fused predicted point cloud of a frame as a coloured PLY
//! (`--ply DIR`).

use std::io::{BufWriter, Write};
use std::path::Path;

use super::error::EvalError;
use super::metrics::Caps;
use crate::image;

fn out_err(path: &Path, e: impl std::fmt::Display) -> EvalError {
    EvalError::Output {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

/// AbsRel at which the error map saturates (red).
pub(crate) const ERROR_SCALE: f32 = 0.3;

/// Writes `<stem>_depth.png`, `<stem>_gt.png` and `<stem>_error.png` (|pred − gt| / gt,
/// 0 → blue, ≥ [`ERROR_SCALE`] → red, black without ground truth).
pub fn write_camera_pngs(
    dir: &Path,
    stem: &str,
    width: u32,
    height: u32,
    pred: &[f32],
    gt: &[f32],
    caps: &Caps,
) -> Result<(), EvalError> {
    let write = |suffix: &str, rgb: &[u8]| {
        let p = dir.join(format!("{stem}_{suffix}.png"));
        image::write_png_rgb(&p, width, height, rgb).map_err(|e| out_err(&p, e))
    };
    write("depth", &image::colorize_depth(pred, caps.max))?;
    write("gt", &image::colorize_depth(gt, caps.max))?;
    let err: Vec<f32> = pred
        .iter()
        .zip(gt)
        .map(|(&p, &g)| {
            if caps.valid(g) {
                (caps.clamp(p) - g).abs() / g
            } else {
                f32::NAN
            }
        })
        .collect();
    write("error", &image::colorize_error(&err, ERROR_SCALE))
}

/// Writes a binary little-endian PLY of coloured points.
pub fn write_ply(path: &Path, points: &[[f32; 3]], colors: &[[u8; 3]]) -> Result<(), EvalError> {
    let f = std::fs::File::create(path).map_err(|e| out_err(path, e))?;
    let mut w = BufWriter::new(f);
    let n = points.len().min(colors.len());
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment nexo eval: predicted depth, ego frame \
         (x forward, y left, z up), metres\nelement vertex {n}\nproperty float x\n\
         property float y\nproperty float z\nproperty uchar red\nproperty uchar green\n\
         property uchar blue\nend_header\n"
    );
    let mut body = Vec::with_capacity(header.len() + n * 15);
    body.extend_from_slice(header.as_bytes());
    for (p, c) in points.iter().zip(colors).take(n) {
        for v in p {
            body.extend_from_slice(&v.to_le_bytes());
        }
        body.extend_from_slice(c);
    }
    w.write_all(&body)
        .and_then(|_| w.flush())
        .map_err(|e| out_err(path, e))
}
