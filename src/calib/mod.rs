//! Rig calibration: cameras with intrinsics, lens models (pinhole, radial–tangential,
//! fisheye) and camera→ego extrinsics.
//!
//! Frames (DEVELOPERS.md): ego x forward, y left, z up; camera optical frame x right,
//! y down, z forward. Intrinsics follow OpenCV: integer pixel coordinates are pixel
//! centres, so the image spans [-0.5, W-0.5] × [-0.5, H-0.5].

mod camera;
mod error;
mod lens;
pub mod nuscenes;
mod rigfile;
pub mod ros;
mod shipped;

pub use camera::{Camera, Rig, MAX_CAMERAS, MAX_NAME_LEN};
pub use error::CalibError;
pub use lens::{Lens, LensError, LensF32, LensModel};
pub use rigfile::{lens_from_c, lens_to_c, parse_rig_toml, rig_to_toml};
pub use shipped::{look_rotation, shipped_rig, SHIPPED_RIGS};

use std::path::Path;

/// Resolves `spec` as a shipped rig name (`nuscenes`, `ddad`, `waymo5`) or else as a path
/// to a rig TOML file.
pub fn resolve_rig(spec: &str) -> Result<Rig, CalibError> {
    if let Some(rig) = shipped_rig(spec) {
        return Ok(rig);
    }
    load_rig(Path::new(spec))
}

/// Loads and validates a rig TOML file.
pub fn load_rig(path: &Path) -> Result<Rig, CalibError> {
    let text = std::fs::read_to_string(path).map_err(|e| CalibError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    parse_rig_toml(&text)
}
