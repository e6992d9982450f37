//! The streaming network's past: which frames may use the previous frame's tokens, and the
//! pose-aware inputs that tell the network where that past lies in the current ego frame.
//!
//! The past is the `tokens` output of the previous run, kept by reference (the tensor tract
//! returned, no copy) and fed back as `past_tokens`; a reset frame gets a zero tensor
//! allocated at start-up and `past_valid` = 0, which makes the network exactly the
//! single-frame one. The other three inputs are written in place each frame.

use std::sync::Arc;

use nalgebra::{Matrix3, Vector3};
use tract_onnx::prelude::*;

use super::{with_slice_mut, writable, zeros};
use crate::calib::MAX_CAMERAS;
use crate::error::Result;

/// The ego pose of a frame: the rigid transform world → ego (`p_ego = R·p_world + t`).
/// Any fixed world frame will do (odometry's, a map's): only the motion between
/// consecutive frames is used.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoPose {
    /// Row-major rotation.
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
}

impl EgoPose {
    /// The pose from a row-major 4×4 matrix (the last row is not read).
    pub fn from_matrix(m: &[[f64; 4]; 4]) -> EgoPose {
        EgoPose {
            rotation: [
                [m[0][0], m[0][1], m[0][2]],
                [m[1][0], m[1][1], m[1][2]],
                [m[2][0], m[2][1], m[2][2]],
            ],
            translation: [m[0][3], m[1][3], m[2][3]],
        }
    }

    /// The pose from 16 doubles, a row-major 4×4 (the C ABI's and the sidecar's form).
    pub fn from_row_major(m: &[f64]) -> Option<EgoPose> {
        let m: &[f64; 16] = m.try_into().ok()?;
        let row = |r: usize| [m[r * 4], m[r * 4 + 1], m[r * 4 + 2], m[r * 4 + 3]];
        Some(EgoPose::from_matrix(&[row(0), row(1), row(2), row(3)]))
    }

    fn r(&self) -> Matrix3<f64> {
        Matrix3::from_fn(|i, j| self.rotation[i][j])
    }

    fn t(&self) -> Vector3<f64> {
        Vector3::from(self.translation)
    }

    /// Whether this is a rigid transform: finite, the rotation orthonormal (RᵀR = I within
    /// 1e-4) and proper (det +1).
    pub fn is_rigid(&self) -> bool {
        let finite = self.rotation.iter().flatten().all(|x| x.is_finite())
            && self.translation.iter().all(|x| x.is_finite());
        if !finite {
            return false;
        }
        let r = self.r();
        let e = r.transpose() * r - Matrix3::identity();
        e.iter().all(|x| x.abs() <= 1e-4) && (r.determinant() - 1.0).abs() <= 1e-4
    }

    /// The motion from `past`'s ego frame to this one: `p_cur = R·p_past + t`.
    pub fn relative_to(&self, past: &EgoPose) -> (Matrix3<f64>, Vector3<f64>) {
        let r = self.r() * past.r().transpose();
        (r, self.t() - r * past.t())
    }
}

/// `past_fourier`: the Fourier features of each past patch ray rotated by `r` (the
/// rotation from the past ego frame to the current one), `FOURIER_DIM` per ray.
pub fn write_past_fourier(rays: &[[f64; 3]], r: &Matrix3<f64>, out: &mut [f32]) {
    let f = crate::erpe::FOURIER_DIM;
    for (i, ray) in rays.iter().enumerate() {
        let d = r * Vector3::from(*ray);
        let (theta, phi) = crate::erpe::spherical(&d);
        crate::erpe::fourier_features(theta, phi, &mut out[i * f..(i + 1) * f]);
    }
}

/// Whether a frame used the past, or why not. Values are stable (C ABI, sidecar).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[repr(u32)]
pub enum StreamStatus {
    /// The network is not a streaming one.
    #[default]
    NotStreaming = 0,
    /// The previous frame's tokens were used.
    Past = 1,
    /// Reset: the first frame of the runtime (or after a rejected stream state).
    First = 2,
    /// Reset: asked for (`Runtime::reset_stream`).
    Requested = 3,
    /// Reset: the calibration changed since the previous frame.
    Calibration = 4,
    /// Reset: the frame carries no ego pose (or the previous one did not).
    NoPose = 5,
    /// Reset: the frame's pose is not a rigid transform (NaN, not orthonormal).
    BadPose = 6,
    /// Reset: more time passed since the previous frame than `stream_max_gap_ms`.
    Gap = 7,
    /// Reset: the timestamp did not advance (out of order, or another stream interleaved).
    Backwards = 8,
    /// Reset: the ego moved or turned faster than physically plausible since the previous
    /// frame (`stream_max_speed`, `stream_max_turn_rate`).
    Motion = 9,
    /// Reset: temporal fusion is off (`RuntimeConfig::temporal`).
    Disabled = 10,
}

/// Kinds of [`StreamStatus`] (the length of [`StreamCounters::frames`]).
pub const STREAM_STATUS_KINDS: usize = 11;

impl StreamStatus {
    pub fn name(self) -> &'static str {
        match self {
            StreamStatus::NotStreaming => "not_streaming",
            StreamStatus::Past => "past",
            StreamStatus::First => "first",
            StreamStatus::Requested => "requested",
            StreamStatus::Calibration => "calibration",
            StreamStatus::NoPose => "no_pose",
            StreamStatus::BadPose => "bad_pose",
            StreamStatus::Gap => "gap",
            StreamStatus::Backwards => "backwards",
            StreamStatus::Motion => "motion",
            StreamStatus::Disabled => "disabled",
        }
    }

    pub fn all() -> [StreamStatus; STREAM_STATUS_KINDS] {
        use StreamStatus::*;
        [
            NotStreaming,
            Past,
            First,
            Requested,
            Calibration,
            NoPose,
            BadPose,
            Gap,
            Backwards,
            Motion,
            Disabled,
        ]
    }

    /// Whether the frame used the past.
    pub fn used_past(self) -> bool {
        self == StreamStatus::Past
    }
}

/// Frames per [`StreamStatus`] since the runtime started (warm-up excluded).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StreamCounters {
    pub frames: [u64; STREAM_STATUS_KINDS],
}

impl StreamCounters {
    pub fn get(&self, s: StreamStatus) -> u64 {
        self.frames[s as usize]
    }
}

/// The limits that decide whether the previous frame is a usable past.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamLimits {
    pub enabled: bool,
    pub max_gap_us: u64,
    pub max_speed: f64,
    pub max_turn_rate: f64,
    /// Whether frames that use the past alternate the anchor selection phase.
    pub alternate_anchors: bool,
}

/// What the next frame needs to know of the previous one.
#[derive(Debug, Clone, Copy)]
struct Past {
    pose: EgoPose,
    timestamp_us: u64,
    generation: u64,
    /// Per ring slot: the camera took part (its tokens hold an image).
    present: [bool; MAX_CAMERAS],
    /// The anchor selection phase of the frame (`anchors::AnchorProjector::set_phase`).
    anchor_phase: u8,
}

/// A decision for one frame, committed only when the frame succeeds.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Decision {
    pub status: StreamStatus,
    /// The anchor selection phase of this frame: 0 on a reset frame; on a frame that uses
    /// the past, the other phase than the past frame's when the limits alternate them, so
    /// that the cached tokens carry cells this frame's anchors skip.
    pub anchor_phase: u8,
    next: Option<Past>,
}

impl Decision {
    /// The frame's pose when it is one the stream can go on from (rigid, fusion on).
    pub fn pose(&self) -> Option<&EgoPose> {
        self.next.as_ref().map(|n| &n.pose)
    }
}

pub(crate) struct StreamState {
    zero_tokens: Arc<Tensor>,
    past_tokens: Arc<Tensor>,
    fourier: Arc<Tensor>,
    motion: Arc<Tensor>,
    valid: Arc<Tensor>,
    last: Option<Past>,
    reset_requested: bool,
    counters: StreamCounters,
}

impl StreamState {
    pub fn new(v: usize, tokens: usize, channels: usize, fourier_dim: usize) -> Result<Self> {
        let zero_tokens = zeros(&[v, tokens, channels])?;
        Ok(StreamState {
            past_tokens: zero_tokens.clone(),
            zero_tokens,
            fourier: zeros(&[v, tokens, fourier_dim])?,
            motion: zeros(&[1, 4])?,
            valid: zeros(&[v])?,
            last: None,
            reset_requested: false,
            counters: StreamCounters::default(),
        })
    }

    /// Forgets the past: the next frame is a reset frame (`Requested`).
    pub fn request_reset(&mut self) {
        self.reset_requested = true;
    }

    /// Back to the state after start-up (after warm-up: the next frame is `First`).
    pub fn clear(&mut self) {
        self.last = None;
        self.reset_requested = false;
        self.past_tokens = self.zero_tokens.clone();
        self.counters = StreamCounters::default();
    }

    pub fn counters(&self) -> StreamCounters {
        self.counters
    }

    /// The four past inputs of a frame, in contract order: a reset frame gets the zero
    /// tokens, whatever the previous frame left.
    pub fn inputs(&self, d: &Decision) -> [Arc<Tensor>; 4] {
        [
            if d.status.used_past() {
                self.past_tokens.clone()
            } else {
                self.zero_tokens.clone()
            },
            self.fourier.clone(),
            self.motion.clone(),
            self.valid.clone(),
        ]
    }

    /// Decides whether this frame uses the past and writes `past_fourier`, `past_motion`
    /// and `past_valid` (slot order) accordingly. Touches no state that a failed frame
    /// would have to undo: the decision is committed by [`StreamState::commit`].
    #[allow(clippy::too_many_arguments)]
    pub fn prepare(
        &mut self,
        limits: &StreamLimits,
        pose: Option<&EgoPose>,
        timestamp_us: u64,
        generation: u64,
        present: &[bool],
        rays: &[[f64; 3]],
        tokens: usize,
    ) -> Result<Decision> {
        let v = present.len();
        let pose_ok = pose.filter(|p| p.is_rigid()).copied();
        let mut slot_present = [false; MAX_CAMERAS];
        slot_present[..v].copy_from_slice(present);
        let mut next = pose_ok.map(|pose| Past {
            pose,
            timestamp_us,
            generation,
            present: slot_present,
            anchor_phase: 0,
        });
        let status = match (self.last, pose) {
            _ if !limits.enabled => StreamStatus::Disabled,
            (_, Some(p)) if !p.is_rigid() => StreamStatus::BadPose,
            _ if self.reset_requested => StreamStatus::Requested,
            (_, None) => StreamStatus::NoPose,
            (None, Some(_)) => StreamStatus::First,
            (Some(last), Some(p)) => {
                if last.generation != generation {
                    StreamStatus::Calibration
                } else if timestamp_us <= last.timestamp_us {
                    StreamStatus::Backwards
                } else if timestamp_us - last.timestamp_us > limits.max_gap_us {
                    StreamStatus::Gap
                } else {
                    let dt = (timestamp_us - last.timestamp_us) as f64 * 1e-6;
                    let (r, t) = p.relative_to(&last.pose);
                    // The rotation's angle from its trace (clamped: rounding).
                    let angle = ((r.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos();
                    if t.norm() / dt > limits.max_speed || angle / dt > limits.max_turn_rate {
                        StreamStatus::Motion
                    } else {
                        self.write_past(&r, &t, dt, &last.present, present, rays, tokens)?;
                        StreamStatus::Past
                    }
                }
            }
        };
        if status != StreamStatus::Past {
            with_slice_mut(writable(&mut self.valid)?, |s| s.fill(0.0))?;
        }
        let anchor_phase = match self.last {
            Some(last) if status == StreamStatus::Past && limits.alternate_anchors => {
                1 - last.anchor_phase.min(1)
            }
            _ => 0,
        };
        if let Some(n) = &mut next {
            n.anchor_phase = anchor_phase;
        }
        Ok(Decision {
            status,
            anchor_phase,
            next: if limits.enabled { next } else { None },
        })
    }

    #[allow(clippy::too_many_arguments)]
    fn write_past(
        &mut self,
        r: &Matrix3<f64>,
        t: &Vector3<f64>,
        dt: f64,
        was_present: &[bool; MAX_CAMERAS],
        present: &[bool],
        rays: &[[f64; 3]],
        tokens: usize,
    ) -> Result<()> {
        with_slice_mut(writable(&mut self.fourier)?, |out| {
            write_past_fourier(rays, r, out)
        })?;
        debug_assert_eq!(rays.len(), present.len() * tokens);
        with_slice_mut(writable(&mut self.motion)?, |m| {
            m.copy_from_slice(&[t.x as f32, t.y as f32, t.z as f32, dt as f32])
        })?;
        with_slice_mut(writable(&mut self.valid)?, |s| {
            for (slot, x) in s.iter_mut().enumerate() {
                *x = if was_present[slot] && present[slot] {
                    1.0
                } else {
                    0.0
                };
            }
        })?;
        Ok(())
    }

    /// The frame succeeded: its tokens become the next frame's past (a reference to the
    /// tensor tract returned, never a copy).
    pub fn commit(&mut self, d: Decision, tokens: Option<Arc<Tensor>>) {
        self.counters.frames[d.status as usize] += 1;
        self.reset_requested = false;
        match (d.next, tokens) {
            (Some(next), Some(t)) => {
                self.last = Some(next);
                self.past_tokens = t;
            }
            _ => {
                self.last = None;
                self.past_tokens = self.zero_tokens.clone();
            }
        }
    }
}
