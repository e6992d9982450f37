//! Everything that depends only on calibration, prepared off the frame path.
//!
//! A [`Calibration`] holds the ring order of the cameras, the anchor projector (K' at the
//! network size), and the ERPE embedding table (Rust Fourier features → one tract run of
//! `erpe_mlp`) — or, in [`ErpeMode::Baked`], a whole network plan with that table folded in
//! as a constant. [`CalibrationUpdater::submit`] prepares one on the caller's thread and
//! queues it; the runtime swaps it in at the start of its next frame (a pointer swap), so
//! no frame waits for it and none is dropped.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use crossbeam::queue::ArrayQueue;
use tract_onnx::prelude::Tensor;

use crate::anchors::{AnchorConfig, AnchorProjector};
use crate::calib::Rig;
use crate::erpe::{self, PatchGrid};
use crate::error::{Error, Result};
use crate::model::{DepthQuantity, ErpeMlp, Network, NetworkPlan};

/// How the ERPE table reaches the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErpeMode {
    /// Fed as the `erpe` input each frame (a reference-counted constant tensor).
    Input,
    /// Folded into the graph as a constant; the network is re-optimized per calibration.
    Baked,
}

/// A prepared calibration.
pub struct Calibration {
    pub generation: u64,
    /// As given (rig order).
    pub rig: Rig,
    /// `order[slot]` = rig camera index fed to network slot `slot` (ring order).
    pub order: Vec<usize>,
    pub projector: AnchorProjector,
    /// ERPE embedding [V, N, C].
    pub erpe: Arc<Tensor>,
    /// Unit ego-frame ray of every patch centre [V·N] (ring slot order): what a streaming
    /// network's past is rotated by the ego motion.
    pub rays: Vec<[f64; 3]>,
    /// In baked mode, the network planned with this table.
    pub baked: Option<NetworkPlan>,
    /// Per rig camera, the factor from the network's depth quantity to the camera's at each
    /// network pixel (row-major H × W; NaN where the pixel has no ray or no value in the
    /// camera's quantity), or `None` when the two agree and every pixel has a ray.
    pub depth_factors: Vec<Option<Vec<f32>>>,
    pub prepare_ms: f64,
}

/// The factor from the network's depth quantity to `cam`'s (at network resolution) per
/// pixel: z → range is 1/cos of the ray's angle from the axis, range → z its cosine; NaN
/// for pixels without a ray (a fisheye's corners) or without a positive z. `None` when
/// every factor is 1.
pub fn depth_factors(cam: &crate::calib::Camera, network: DepthQuantity) -> Option<Vec<f32>> {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let want_range = cam.depth_is_range();
    let identity = (network == DepthQuantity::Range) == want_range;
    if identity && cam.lens.model() == crate::calib::LensModel::Pinhole {
        return None;
    }
    let mut map = vec![1f32; w * h];
    let mut all_one = identity;
    for v in 0..h {
        for u in 0..w {
            let f = match cam.ray_cam(u as f64, v as f64) {
                None => f32::NAN,
                Some(_) if identity => 1.0,
                Some(r) if r.z <= 1e-6 => f32::NAN,
                Some(r) if want_range => (1.0 / r.z) as f32,
                Some(r) => r.z as f32,
            };
            all_one &= f == 1.0;
            map[v * w + u] = f;
        }
    }
    (!all_one).then_some(map)
}

/// Builds calibrations for one layout (camera count and native sizes).
pub struct CalibrationPreparer {
    pub(crate) layout: Rig,
    pub(crate) grid: PatchGrid,
    pub(crate) anchors: AnchorConfig,
    pub(crate) erpe_mlp: ErpeMlp,
    pub(crate) network: Arc<Network>,
    pub(crate) mode: ErpeMode,
    /// How network plans are made for this runtime.
    pub(crate) plan: crate::model::PlanOptions,
    pub(crate) generation: AtomicU64,
    pub(crate) ring: bool,
}

/// Ring order: cameras sorted by the yaw of their optical axis.
pub fn ring_order(rig: &Rig) -> Vec<usize> {
    let mut order: Vec<usize> = (0..rig.len()).collect();
    order.sort_by(|&a, &b| {
        rig.cameras[a]
            .yaw()
            .total_cmp(&rig.cameras[b].yaw())
            .then(a.cmp(&b))
    });
    order
}

impl CalibrationPreparer {
    /// Validates `rig` against the layout and prepares everything calibration-dependent.
    pub fn prepare(&self, rig: &Rig) -> Result<Box<Calibration>> {
        let t0 = std::time::Instant::now();
        rig.validate()?;
        if rig.len() != self.layout.len() {
            return Err(Error::Shape(format!(
                "new calibration has {} cameras, the runtime was built for {}",
                rig.len(),
                self.layout.len()
            )));
        }
        for (i, (a, b)) in rig.cameras.iter().zip(&self.layout.cameras).enumerate() {
            if (a.width, a.height) != (b.width, b.height) {
                return Err(Error::Shape(format!(
                    "new calibration: camera {i} ({}) is {}x{}, the runtime was built for {}x{}",
                    a.name, a.width, a.height, b.width, b.height
                )));
            }
        }
        let order = if self.ring {
            ring_order(rig)
        } else {
            (0..rig.len()).collect()
        };
        let ring_rig = Rig {
            cameras: order.iter().map(|&i| rig.cameras[i].clone()).collect(),
        };
        let projector =
            AnchorProjector::new(&ring_rig, self.grid.width, self.grid.height, self.anchors)
                .map_err(|e| Error::InvalidArgument(e.to_string()))?;
        let fourier = erpe::features(&ring_rig, &self.grid);
        let rays = erpe::rays(&ring_rig, &self.grid);
        let table = self.erpe_mlp.run(&fourier)?;
        let baked = match self.mode {
            ErpeMode::Input => None,
            ErpeMode::Baked => Some(self.network.plan_with(
                rig.len(),
                Some(table.clone()),
                &self.plan,
            )?),
        };
        let depth_factors = rig
            .cameras
            .iter()
            .map(|c| {
                depth_factors(
                    &c.resized(self.grid.width, self.grid.height),
                    self.network.contract.depth_quantity,
                )
            })
            .collect();
        Ok(Box::new(Calibration {
            generation: self.generation.fetch_add(1, Ordering::Relaxed) + 1,
            rig: rig.clone(),
            order,
            projector,
            erpe: table,
            rays,
            baked,
            depth_factors,
            prepare_ms: t0.elapsed().as_secs_f64() * 1e3,
        }))
    }
}

/// A handle that prepares calibrations on its own thread and hands them to the runtime.
#[derive(Clone)]
pub struct CalibrationUpdater {
    pub(crate) preparer: Arc<CalibrationPreparer>,
    pub(crate) pending: Arc<ArrayQueue<Box<Calibration>>>,
    pub(crate) retired: Arc<ArrayQueue<Box<Calibration>>>,
}

impl CalibrationUpdater {
    /// Prepares `rig` here and queues it; the runtime applies it before its next frame.
    /// Returns the calibration generation it will carry. A rig with another layout is
    /// refused and the current calibration stays.
    pub fn submit(&self, rig: &Rig) -> Result<u64> {
        // Calibrations the runtime swapped out are freed here, not on the frame path.
        while self.retired.pop().is_some() {}
        let c = self.preparer.prepare(rig)?;
        let generation = c.generation;
        // A newer calibration supersedes one not yet applied.
        drop(self.pending.force_push(c));
        Ok(generation)
    }
}
