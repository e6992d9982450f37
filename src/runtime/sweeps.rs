//! Past LiDAR sweeps of a stream, kept to fill in the anchors a sparse sweep leaves out.
//!
//! A 4-beam LiDAR or a handful of depth pixels gives each camera far fewer than A anchors.
//! Consecutive sweeps of a moving vehicle hit other places, so the last few of them, moved
//! into the current ego frame with the frames' poses, fill cells of the anchor grid the
//! current sweep leaves empty (`AnchorProjector::offer_past`): the current sweep keeps every
//! anchor it has, and a camera it already gives A anchors is unchanged. Things that moved
//! since an old sweep put its points in the wrong place, which is why the newest sweep wins
//! a cell and only a few are kept.
//!
//! The sweeps follow the stream's decision: they are used only on a frame that uses the
//! past (`StreamStatus::Past`, so every check between consecutive frames passed) and
//! forgotten on any reset. A frame without points keeps the sweeps it found, so that a
//! LiDAR slower than the cameras still fills the frames between its sweeps, and a sweep
//! older than the longest gap the past may span (`stream_max_gap_us`) is not used. Storage is allocated and written once at start-up; keeping a
//! sweep copies its points (x, y, z, at most [`SWEEP_POINTS`], evenly strided beyond),
//! moving them writes a scratch buffer: no allocation per frame.

use nalgebra::{Matrix3, Vector3};

use super::stream::EgoPose;
use crate::anchors::PointCloud;

/// The most past sweeps a runtime keeps (`RuntimeConfig::past_sweeps`).
pub const MAX_PAST_SWEEPS: usize = 8;
/// Points kept of one sweep: a denser one is kept at an even stride.
pub const SWEEP_POINTS: usize = 65_536;

struct Sweep {
    /// x, y, z in the ego frame of its own frame.
    points: Box<[f32]>,
    len: usize,
    pose: EgoPose,
    timestamp_us: u64,
}

pub(crate) struct PastSweeps {
    /// Ring of sweeps; `newest` is the index of the last one kept, `count` how many hold
    /// one.
    slots: Box<[Sweep]>,
    newest: usize,
    count: usize,
    /// A sweep moved into the current ego frame.
    scratch: Box<[f32]>,
}

const IDENTITY: EgoPose = EgoPose {
    rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    translation: [0.0; 3],
};

/// A buffer of `n` floats with every page written: zeroed memory from the allocator may
/// be mapped lazily, and a store of a known zero into it may be left out by the compiler,
/// so the value written is opaque to it.
fn prefaulted(n: usize) -> Box<[f32]> {
    let mut b = vec![0f32; n].into_boxed_slice();
    for x in b.iter_mut().step_by(1024) {
        *x = std::hint::black_box(0.0);
    }
    b
}

impl PastSweeps {
    /// Room for `n` sweeps (1 ..= [`MAX_PAST_SWEEPS`]), every page written now.
    pub fn new(n: usize) -> PastSweeps {
        let n = n.clamp(1, MAX_PAST_SWEEPS);
        PastSweeps {
            slots: (0..n)
                .map(|_| Sweep {
                    points: prefaulted(3 * SWEEP_POINTS),
                    len: 0,
                    pose: IDENTITY,
                    timestamp_us: 0,
                })
                .collect(),
            newest: 0,
            count: 0,
            scratch: prefaulted(3 * SWEEP_POINTS),
        }
    }

    /// Bytes held (the sweeps and the scratch buffer).
    pub fn bytes(n: usize) -> usize {
        4 * 3 * SWEEP_POINTS * (n.clamp(1, MAX_PAST_SWEEPS) + 1)
    }

    /// Sweeps held.
    pub fn len(&self) -> usize {
        self.count
    }

    pub fn clear(&mut self) {
        self.count = 0;
    }

    /// After a frame: keeps its sweep as the newest when the frame used the past (the
    /// sweeps held are of the same stream), else starts again from it; a frame without a
    /// usable pose (`pose` None) leaves none. A frame without points (a LiDAR slower than
    /// the cameras, a dropped sweep) keeps the sweeps as they are: they count sweeps, not
    /// frames.
    pub fn commit(
        &mut self,
        used_past: bool,
        pose: Option<&EgoPose>,
        timestamp_us: u64,
        cloud: PointCloud<'_>,
    ) {
        if !used_past {
            self.count = 0;
        }
        let Some(pose) = pose else {
            self.count = 0;
            return;
        };
        let n = self.slots.len();
        let slot = if self.count == 0 {
            0
        } else {
            (self.newest + 1) % n
        };
        let s = &mut self.slots[slot];
        let stride = cloud.len().div_ceil(SWEEP_POINTS).max(1);
        let mut len = 0;
        for i in (0..cloud.len()).step_by(stride) {
            let p = cloud.point(i);
            if p[0].is_finite() && p[1].is_finite() && p[2].is_finite() {
                s.points[3 * len..3 * len + 3].copy_from_slice(&p[..3]);
                len += 1;
            }
        }
        if len == 0 {
            return;
        }
        s.len = len;
        s.pose = *pose;
        s.timestamp_us = timestamp_us;
        self.newest = slot;
        self.count = (self.count + 1).min(n);
    }

    /// Each sweep held that is at most `max_age_us` older than `now_us`, newest first,
    /// moved into the ego frame of `now`, with its rank (1 = the newest) and its age in
    /// seconds.
    pub fn for_each_moved(
        &mut self,
        now: &EgoPose,
        now_us: u64,
        max_age_us: u64,
        mut f: impl FnMut(PointCloud<'_>, u8, f32),
    ) {
        let n = self.slots.len();
        for rank in 1..=self.count {
            let s = &self.slots[(self.newest + n + 1 - rank) % n];
            let age_us = now_us.saturating_sub(s.timestamp_us);
            if age_us > max_age_us {
                // Older ones are older still.
                break;
            }
            let (r, t) = now.relative_to(&s.pose);
            move_points(&s.points[..3 * s.len], &r, &t, &mut self.scratch);
            f(
                PointCloud {
                    data: &self.scratch[..3 * s.len],
                    stride: 3,
                },
                rank as u8,
                age_us as f32 * 1e-6,
            );
        }
    }
}

/// `out = R·p + t` for each point of `points` (x, y, z), in f32.
fn move_points(points: &[f32], r: &Matrix3<f64>, t: &Vector3<f64>, out: &mut [f32]) {
    let m = |i: usize, j: usize| r[(i, j)] as f32;
    let (r00, r01, r02) = (m(0, 0), m(0, 1), m(0, 2));
    let (r10, r11, r12) = (m(1, 0), m(1, 1), m(1, 2));
    let (r20, r21, r22) = (m(2, 0), m(2, 1), m(2, 2));
    let (tx, ty, tz) = (t.x as f32, t.y as f32, t.z as f32);
    for (p, o) in points.chunks_exact(3).zip(out.chunks_exact_mut(3)) {
        let (x, y, z) = (p[0], p[1], p[2]);
        o[0] = r00 * x + r01 * y + r02 * z + tx;
        o[1] = r10 * x + r11 * y + r12 * z + ty;
        o[2] = r20 * x + r21 * y + r22 * z + tz;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose_at(x: f64, yaw: f64) -> EgoPose {
        // world → ego of an ego at (x, 0, 0) turned by `yaw`: p_ego = Rᵀ(p_world − c).
        let (c, s) = (yaw.cos(), yaw.sin());
        let rt = [[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]];
        let t = [-(rt[0][0] * x), -(rt[1][0] * x), 0.0];
        EgoPose {
            rotation: rt,
            translation: t,
        }
    }

    fn world_to_ego(p: &EgoPose, w: [f64; 3]) -> [f32; 3] {
        let r = p.rotation;
        let t = p.translation;
        [0, 1, 2].map(|i| (r[i][0] * w[0] + r[i][1] * w[1] + r[i][2] * w[2] + t[i]) as f32)
    }

    #[test]
    fn past_points_land_where_the_world_point_is_now() {
        let (p0, p1, p2) = (pose_at(0.0, 0.0), pose_at(1.0, 0.05), pose_at(2.1, 0.12));
        let world = [[10.0, 2.0, 0.5], [-4.0, 7.0, 1.5]];
        let mut sweeps = PastSweeps::new(3);
        for (k, p) in [&p0, &p1].into_iter().enumerate() {
            let pts: Vec<f32> = world.iter().flat_map(|w| world_to_ego(p, *w)).collect();
            sweeps.commit(true, Some(p), k as u64, PointCloud::new(&pts, 3).unwrap());
        }
        assert_eq!(sweeps.len(), 2);
        let want: Vec<f32> = world.iter().flat_map(|w| world_to_ego(&p2, *w)).collect();
        let mut ages = Vec::new();
        sweeps.for_each_moved(&p2, 2, 10, |cloud, age, _| {
            ages.push(age);
            for (g, w) in cloud.data.iter().zip(&want) {
                assert!((g - w).abs() < 1e-4, "age {age}: {g} vs {w}");
            }
        });
        assert_eq!(ages, [1, 2]);
    }

    #[test]
    fn the_ring_keeps_the_newest_and_a_reset_starts_again() {
        let mut sweeps = PastSweeps::new(2);
        let p = pose_at(0.0, 0.0);
        for k in 0..3 {
            let pts = [k as f32, 0.0, 0.0];
            sweeps.commit(true, Some(&p), k, PointCloud::new(&pts, 3).unwrap());
        }
        let mut seen = Vec::new();
        let mut seconds = Vec::new();
        sweeps.for_each_moved(&p, 3, 10, |c, age, s| {
            seen.push((c.data[0], age));
            seconds.push(s);
        });
        assert_eq!(seen, [(2.0, 1), (1.0, 2)]);
        assert_eq!(seconds, [1e-6, 2e-6]);
        // A frame without points keeps the sweeps; one past the age limit is not used.
        sweeps.commit(
            true,
            Some(&p),
            3,
            PointCloud::new(&[f32::NAN; 3], 3).unwrap(),
        );
        seen.clear();
        sweeps.for_each_moved(&p, 4, 2, |c, age, _| seen.push((c.data[0], age)));
        assert_eq!(seen, [(2.0, 1)]);
        // A reset frame: only its own sweep is kept.
        sweeps.commit(
            false,
            Some(&p),
            5,
            PointCloud::new(&[9.0, 0.0, 0.0], 3).unwrap(),
        );
        seen.clear();
        sweeps.for_each_moved(&p, 6, 10, |c, age, _| seen.push((c.data[0], age)));
        assert_eq!(seen, [(9.0, 1)]);
        // No pose: nothing.
        sweeps.commit(true, None, 7, PointCloud::new(&[1.0, 0.0, 0.0], 3).unwrap());
        assert_eq!(sweeps.len(), 0);
    }

    #[test]
    fn a_dense_sweep_is_kept_at_an_even_stride_without_its_nonfinite_points() {
        let mut sweeps = PastSweeps::new(1);
        let n = SWEEP_POINTS * 2 + 10;
        let mut pts: Vec<f32> = (0..n).flat_map(|i| [i as f32, 0.0, 0.0, 7.0]).collect();
        pts[0] = f32::NAN;
        sweeps.commit(
            true,
            Some(&pose_at(0.0, 0.0)),
            0,
            PointCloud::new(&pts, 4).unwrap(),
        );
        let mut got = Vec::new();
        sweeps.for_each_moved(&pose_at(0.0, 0.0), 0, 0, |c, _, _| {
            got = c.data.chunks(3).map(|p| p[0]).collect()
        });
        // Stride 3: points 0, 3, 6, … with the NaN one left out.
        assert_eq!(got.len(), n.div_ceil(3) - 1);
        assert_eq!(&got[..3], &[3.0, 6.0, 9.0]);
    }
}
