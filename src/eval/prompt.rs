//! Prompt subsampling (paper, "Prompt Depth Estimation"): which sparse depth the runtime is
//! given. The runtime takes a LiDAR sweep and extracts its anchors itself, so every prompt
//! is expressed as a point cloud in the ego frame:
//!
//! - `lidar32`: the whole sweep (a 32-beam sensor);
//! - `lidar16`, `lidar8`, `lidar4`: every 2nd / 4th / 8th beam (half the beams gone, …), by
//!   the ring column (ring % (32/k) == 0), as [`crate::anchors::BeamFilter::hdl32`] selects;
//! - `sector90`: the whole sweep but a 90° azimuth sector blocked (the front-left quadrant
//!   of the ego frame, 0° ≤ atan2(y, x) < 90°: a sensor partly covered);
//! - `none`: no LiDAR at all (the sensor failed; the network runs without anchors);
//! - `alternate`: the whole sweep on every other frame of the evaluation (0, 2, 4, …) and no
//!   LiDAR on the others: sweeps dropped every second frame, or a LiDAR at half the camera
//!   rate. A streaming network's past carries the last sweep's metric depth into the frames
//!   without one, which is what this prompt measures;
//! - `random0.1`, `random1`: 0.1 % / 1 % of each camera's pixels, drawn uniformly (seeded)
//!   among the pixels that have ground truth, unprojected into the ego frame at their
//!   ground-truth depth.

use crate::rng::Rng;

use super::dataset::Frame;

use super::metrics::Caps;

/// Floats per prompt point: x, y, z (ego, metres), intensity, ring — the sweep layout.
pub(crate) const STRIDE: usize = 5;

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Prompt {
    /// Keep this many of 32 beams.
    Lidar(u32),
    /// This percentage of each camera's pixels, from the ground truth.
    Random(f32),
    /// The whole sweep without the points in this many degrees of azimuth from ego +x
    /// towards +y.
    Sector(u32),
    /// No points.
    None,
    /// The whole sweep on even frames, no points on odd ones.
    Alternate,
}

impl Prompt {
    pub const NAMES: [&'static str; 9] = [
        "lidar32",
        "lidar16",
        "lidar8",
        "lidar4",
        "sector90",
        "none",
        "alternate",
        "random0.1",
        "random1",
    ];

    pub fn parse(s: &str) -> Result<Prompt, String> {
        match s {
            "lidar32" => Ok(Prompt::Lidar(32)),
            "lidar16" => Ok(Prompt::Lidar(16)),
            "sector90" => Ok(Prompt::Sector(90)),
            "none" => Ok(Prompt::None),
            "alternate" => Ok(Prompt::Alternate),
            "lidar8" => Ok(Prompt::Lidar(8)),
            "lidar4" => Ok(Prompt::Lidar(4)),
            "random0.1" => Ok(Prompt::Random(0.1)),
            "random1" => Ok(Prompt::Random(1.0)),
            _ => Err(format!(
                "prompt {s:?}: expected one of {}",
                Prompt::NAMES.join(", ")
            )),
        }
    }

    /// The prompt of the evaluation's `i`-th frame: `alternate` is the whole sweep on even
    /// frames and `none` on odd ones; every other prompt is the same on all frames.
    pub fn at_frame(&self, i: usize) -> Prompt {
        match self {
            Prompt::Alternate if i % 2 == 1 => Prompt::None,
            Prompt::Alternate => Prompt::Lidar(32),
            p => *p,
        }
    }

    pub fn name(&self) -> String {
        match self {
            Prompt::Lidar(k) => format!("lidar{k}"),
            Prompt::Random(p) => format!("random{p}"),
            Prompt::Sector(d) => format!("sector{d}"),
            Prompt::None => "none".into(),
            Prompt::Alternate => "alternate".into(),
        }
    }
}

/// HDL-32E elevations (degrees) and mounting height (metres), for sweeps without a ring
/// column, as in [`crate::anchors::BeamFilter::hdl32`].
const ELEV_MIN: f32 = -30.67;
const ELEV_MAX: f32 = 10.67;
const SENSOR_HEIGHT: f32 = 1.84;

/// The beam of a point: its ring column when there is one (finite), else its elevation
/// binned into 32 beams.
fn ring(p: &[f32]) -> i64 {
    match p.get(4) {
        Some(r) if r.is_finite() => *r as i64,
        _ => {
            let r = (p[0] * p[0] + p[1] * p[1]).sqrt();
            let elev = (p[2] - SENSOR_HEIGHT).atan2(r).to_degrees();
            ((elev - ELEV_MIN) / (ELEV_MAX - ELEV_MIN) * 31.0).round() as i64
        }
    }
}

/// Keeps the points of `lidar` (`stride` ≥ 3 floats each) whose beam is a multiple of
/// `32 / keep`; the result has [`STRIDE`] floats per point.
pub fn beam_subset(lidar: &[f32], stride: usize, keep: u32) -> Vec<f32> {
    let step = (32 / keep.max(1)).max(1) as i64;
    let mut out = Vec::with_capacity(lidar.len() / stride.max(1) * STRIDE);
    for p in lidar.chunks_exact(stride.max(3)) {
        let b = ring(p);
        if keep < 32 && (b < 0 || b % step != 0) {
            continue;
        }
        out.extend_from_slice(&[
            p[0],
            p[1],
            p[2],
            p.get(3).copied().unwrap_or(0.0),
            p.get(4).copied().unwrap_or(0.0),
        ]);
    }
    out
}

/// The sweep without the points whose azimuth (ego frame, from +x towards +y) lies in
/// [0°, `deg`).
pub fn blocked_sector(lidar: &[f32], stride: usize, deg: f32) -> Vec<f32> {
    let mut out = beam_subset(lidar, stride, 32);
    let mut keep = Vec::with_capacity(out.len());
    for p in out.chunks_exact(STRIDE) {
        let az = p[1].atan2(p[0]).to_degrees();
        if !(0.0..deg).contains(&az) {
            keep.extend_from_slice(p);
        }
    }
    out.clear();
    out.extend(keep);
    out
}

/// Draws `percent` % of each camera's pixels among those with ground truth in the caps
/// (partial Fisher–Yates, seeded per frame and camera) and unprojects them to ego points
/// at their ground-truth depth (in the frame's quantity: [`Frame::gt_range`]).
pub fn random_pixels(frame: &Frame, percent: f32, caps: &Caps, seed: u64) -> Vec<f32> {
    let mut out = Vec::new();
    for (c, (cam, map)) in frame.rig.cameras.iter().zip(&frame.gt).enumerate() {
        let mut valid: Vec<u32> = (0..map.len() as u32)
            .filter(|&i| caps.valid(map[i as usize]))
            .collect();
        let want = ((percent as f64 / 100.0) * (cam.width * cam.height) as f64).round() as usize;
        let take = want.min(valid.len());
        let mut rng = Rng::fork(seed, c as u64);
        for k in 0..take {
            let j = k + (rng.next_u64() % (valid.len() - k) as u64) as usize;
            valid.swap(k, j);
            let i = valid[k] as usize;
            let (u, v) = (
                (i % cam.width as usize) as f64,
                (i / cam.width as usize) as f64,
            );
            let d = map[i] as f64;
            let p = if frame.gt_range {
                // The ray is of unit length.
                cam.ray_cam(u, v).map(|r| r * d)
            } else {
                cam.point_at(u, v, d)
            };
            let Some(p) = p else {
                continue;
            };
            let p = cam.cam_to_ego(&p);
            out.extend_from_slice(&[p.x as f32, p.y as f32, p.z as f32, 0.0, 0.0]);
        }
    }
    out
}

/// The prompt cloud of one frame ([`STRIDE`] floats per point).
pub fn prompt_cloud(prompt: &Prompt, frame: &Frame, caps: &Caps, seed: u64) -> Vec<f32> {
    let lidar = &frame.lidar;
    match *prompt {
        Prompt::Lidar(keep) => beam_subset(lidar, STRIDE, keep),
        Prompt::Random(p) => random_pixels(frame, p, caps, seed),
        Prompt::Sector(deg) => blocked_sector(lidar, STRIDE, deg as f32),
        Prompt::None => Vec::new(),
        // The caller resolves the frame's prompt first (`Prompt::at_frame`).
        Prompt::Alternate => beam_subset(lidar, STRIDE, 32),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn degraded_lidar_prompts() {
        // Four points at azimuth 45°, 135°, 225°, 315°, rings 0..3.
        let pts: Vec<f32> = [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)]
            .iter()
            .enumerate()
            .flat_map(|(i, &(x, y))| [x, y, 0.0, 7.0, i as f32])
            .collect();
        let kept = blocked_sector(&pts, STRIDE, 90.0);
        assert_eq!(kept.len(), 3 * STRIDE);
        assert!(kept
            .chunks_exact(STRIDE)
            .all(|p| !(p[0] > 0.0 && p[1] > 0.0)));
        assert_eq!(beam_subset(&pts, STRIDE, 16).len(), 2 * STRIDE);
        for name in Prompt::NAMES {
            assert_eq!(Prompt::parse(name).unwrap().name(), name);
        }
        let caps = Caps {
            min: 0.1,
            max: 80.0,
        };
        let frame = Frame {
            name: "f".into(),
            rig: crate::calib::shipped_rig("nuscenes").unwrap(),
            images: Vec::new(),
            gt: Vec::new(),
            gt_range: false,
            dense_gt: true,
            lidar: pts.clone(),
            timestamp_us: 0,
            ego_pose: None,
            scene: None,
        };
        assert!(prompt_cloud(&Prompt::None, &frame, &caps, 0).is_empty());
        assert_eq!(
            prompt_cloud(&Prompt::Lidar(16), &frame, &caps, 0).len(),
            2 * STRIDE
        );
        assert_eq!(Prompt::Alternate.at_frame(4), Prompt::Lidar(32));
        assert_eq!(Prompt::Alternate.at_frame(5), Prompt::None);
        assert_eq!(Prompt::Lidar(8).at_frame(5), Prompt::Lidar(8));
    }
}
