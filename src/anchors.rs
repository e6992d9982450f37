//! LiDAR anchors: the sparse metric input of Sparse Metric Anchoring (SMA).
//!
//! Points in the ego frame are transformed into each camera, kept when in front of it
//! (z > `min_depth`) and inside the image, projected with the network-size intrinsics K',
//! and reduced to at most A anchors `(u_n, v_n, d)` per camera, where
//! `u_n = (u + 0.5) / W`, `v_n = (v + 0.5) / H` ∈ [0, 1] (pixel-centre convention) and `d`
//! is the depth z in metres.
//!
//! # Selection
//! Deterministic and even over the image, independent of point order: the image is cut
//! into a grid of about 4·A cells and each cell keeps its *nearest* point (smallest depth,
//! ties to the earlier point; nearest so that points seen through gaps by the LiDAR's other
//! viewpoint lose to the occluder). When more than A cells are occupied, A of them are
//! taken at evenly spaced ranks of the row-major order. Output anchors are in row-major
//! cell order; slots past the count are zero with mask 0.
//!
//! A selection *phase* of 1 shifts those ranks by half a step (the k-th of A taken is rank
//! ⌊(k + ½)·occupied / A⌋ instead of ⌊k·occupied / A⌋): when more than 2·A cells are
//! occupied, the two phases take disjoint cells. A streaming runtime alternates them from
//! frame to frame, so that the previous frame's tokens carry the cells the current one
//! skips ([`AnchorProjector::set_phase`]); with at most A occupied cells both phases take
//! every cell.
//!
//! Everything lives in fixed-capacity storage sized at compile time ([`MAX_ANCHORS`],
//! [`MAX_CAMERAS`]): projecting a cloud of any size makes no heap allocation.

use heapless::Vec as HVec;

use crate::calib::{Rig, MAX_CAMERAS};
use crate::kernels::cpu::KernelPath;
use crate::kernels::lens_project::{project_block, CameraProjection, PointBlock, Projected, BLOCK};

/// Compile-time maximum of anchors per camera.
pub const MAX_ANCHORS: usize = 512;
const CELLS_PER_ANCHOR: usize = 4;
const MAX_CELLS: usize = CELLS_PER_ANCHOR * MAX_ANCHORS;

/// One anchor: normalized image coordinates, metric depth, and the age of the sweep it
/// came from (seconds; 0 for the current sweep, more for a past sweep's point).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Anchor {
    pub u: f32,
    pub v: f32,
    pub depth: f32,
    pub age: f32,
}

/// Counters of one projection pass.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct AnchorStats {
    /// Points offered.
    pub points: u32,
    /// Points skipped because a coordinate was NaN or infinite.
    pub nonfinite: u32,
    /// Points rejected by the prompt filter (beam subsets).
    pub filtered: u32,
    /// (point, camera) pairs that landed in an image.
    pub in_view: u32,
    /// Anchors kept over all cameras (past sweeps' included).
    pub selected: u32,
    /// Points of past sweeps offered (after moving them into the current ego frame), and
    /// the anchors they gave: only cameras the current sweep leaves short of anchors take
    /// any ([`AnchorProjector::offer_past`]).
    pub past_points: u32,
    pub past_selected: u32,
}

/// A borrowed point cloud: `stride` f32 per point, x, y, z (ego frame, metres) first, then
/// optionally intensity and ring.
#[derive(Debug, Clone, Copy)]
pub struct PointCloud<'a> {
    pub data: &'a [f32],
    pub stride: usize,
}

/// Why a point cloud cannot be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CloudError {
    #[error("point stride {0} is below 3 floats (x, y, z)")]
    Stride(usize),
    #[error("point buffer of {len} floats is not a whole number of {stride}-float points")]
    Ragged { len: usize, stride: usize },
}

impl<'a> PointCloud<'a> {
    pub fn new(data: &'a [f32], stride: usize) -> Result<Self, CloudError> {
        if stride < 3 {
            return Err(CloudError::Stride(stride));
        }
        if !data.len().is_multiple_of(stride) {
            return Err(CloudError::Ragged {
                len: data.len(),
                stride,
            });
        }
        Ok(PointCloud { data, stride })
    }

    pub fn empty() -> PointCloud<'static> {
        PointCloud {
            data: &[],
            stride: 3,
        }
    }

    pub fn len(&self) -> usize {
        self.data.len() / self.stride
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    #[inline]
    pub fn point(&self, i: usize) -> &'a [f32] {
        &self.data[i * self.stride..(i + 1) * self.stride]
    }
}

/// Which LiDAR points become prompts (paper, "Prompt Depth Estimation").
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BeamFilter {
    /// Every point.
    All,
    /// Keep `keep` of `total` beams, evenly spaced: ring index (5th float) with
    /// `ring % (total / keep) == 0`. Points without a ring column are binned by elevation
    /// over `[elev_min, elev_max]` degrees into `total` beams.
    Beams {
        keep: u32,
        total: u32,
        elev_min: f32,
        elev_max: f32,
    },
}

impl BeamFilter {
    /// The HDL-32E subsets used for evaluation: 32, 8 or 4 beams.
    pub fn hdl32(keep: u32) -> BeamFilter {
        BeamFilter::Beams {
            keep,
            total: 32,
            elev_min: -30.67,
            elev_max: 10.67,
        }
    }

    #[inline]
    fn keeps(&self, p: &[f32], sensor_height: f32) -> bool {
        match *self {
            BeamFilter::All => true,
            BeamFilter::Beams {
                keep,
                total,
                elev_min,
                elev_max,
            } => {
                let step = (total / keep.max(1)).max(1);
                let ring = if p.len() >= 5 {
                    p[4] as i64
                } else {
                    let r = (p[0] * p[0] + p[1] * p[1]).sqrt();
                    let elev = (p[2] - sensor_height).atan2(r).to_degrees();
                    let t = (elev - elev_min) / (elev_max - elev_min);
                    (t * (total - 1) as f32).round() as i64
                };
                ring >= 0 && ring % step as i64 == 0
            }
        }
    }
}

/// The cosine of the widest angle from the optical axis among the rays of the image's
/// border pixels (sampled along every edge), widened by 1°: a conservative cone around
/// every ray that lands in the image.
fn view_cos(c: &crate::calib::Camera) -> f32 {
    let (w, h) = (c.width as f64, c.height as f64);
    let mut widest = 0f64;
    let steps = 64;
    for i in 0..=steps {
        let t = i as f64 / steps as f64;
        for (u, v) in [
            (t * w - 0.5, -0.5),
            (t * w - 0.5, h - 0.5),
            (-0.5, t * h - 0.5),
            (w - 0.5, t * h - 0.5),
        ] {
            let r = c.ray_cam_clamped(u, v);
            widest = widest.max(r.x.hypot(r.y).atan2(r.z));
        }
    }
    (widest + 1f64.to_radians()).min(std::f64::consts::PI).cos() as f32
}

/// Settings of anchor extraction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AnchorConfig {
    /// Anchors per camera, A ≤ [`MAX_ANCHORS`].
    pub count: usize,
    /// Points with a depth at or below this (metres) are dropped.
    pub min_depth: f32,
    /// Points with a depth above this (metres) are dropped.
    pub max_depth: f32,
    /// What the anchors' depth measures.
    pub depth: AnchorDepth,
}

/// The depth quantity of anchors.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AnchorDepth {
    /// z in every camera (a fisheye's points past 90° have none and are dropped).
    #[default]
    Z,
    /// Range along the ray in every camera.
    Range,
    /// Each camera's own output quantity: z, range for a fisheye (what ground truth and
    /// the runtime's outputs use; for baselines that predict depth from the anchors).
    PerCamera,
}

impl Default for AnchorConfig {
    fn default() -> Self {
        AnchorConfig {
            count: 256,
            min_depth: 0.5,
            max_depth: 200.0,
            depth: AnchorDepth::Z,
        }
    }
}

/// Why anchors cannot be configured.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AnchorError {
    #[error("anchor count {0} must be in 1..={MAX_ANCHORS}")]
    Count(usize),
    #[error("rig has {0} cameras, more than {MAX_CAMERAS}")]
    Cameras(usize),
    #[error("depth range [{0}, {1}] is not a finite positive interval")]
    Range(f32, f32),
}

/// The age in seconds of each past sweep offered since the last projection, by rank.
type PastSeconds = [f32; 256];

/// The cell grid of one camera: nearest candidate per cell, of the current sweep and,
/// apart, of past sweeps.
struct CellGrid {
    gx: usize,
    gy: usize,
    depth: [f32; MAX_CELLS],
    uv: [[f32; 2]; MAX_CELLS],
    /// Past sweeps' candidates in cells the current sweep leaves empty: the newest sweep's
    /// nearest point (age 0 = none; sweeps are offered newest first, so an older sweep
    /// never displaces a newer one).
    past_age: [u8; MAX_CELLS],
    past_depth: [f32; MAX_CELLS],
    past_uv: [[f32; 2]; MAX_CELLS],
    /// Whether any past candidate was offered since the last clear.
    past_dirty: bool,
}

impl CellGrid {
    /// Cells per row and rows for `count` anchors on a `width × height` image.
    fn dims(count: usize, width: u32, height: u32) -> (usize, usize) {
        let cells = (CELLS_PER_ANCHOR * count) as f64;
        let aspect = width as f64 / height as f64;
        let gx = ((cells * aspect).sqrt().round() as usize).clamp(1, CELLS_PER_ANCHOR * count);
        let gy = ((CELLS_PER_ANCHOR * count) / gx).max(1);
        (gx, gy)
    }

    fn new(count: usize, width: u32, height: u32) -> CellGrid {
        let (gx, gy) = CellGrid::dims(count, width, height);
        CellGrid {
            gx,
            gy,
            depth: [f32::INFINITY; MAX_CELLS],
            uv: [[0.0; 2]; MAX_CELLS],
            past_age: [0; MAX_CELLS],
            past_depth: [f32::INFINITY; MAX_CELLS],
            past_uv: [[0.0; 2]; MAX_CELLS],
            past_dirty: false,
        }
    }

    fn clear(&mut self) {
        self.depth[..self.gx * self.gy].fill(f32::INFINITY);
        if self.past_dirty {
            self.past_age[..self.gx * self.gy].fill(0);
            self.past_dirty = false;
        }
    }

    /// Offers a past sweep's candidate (age ≥ 1) to cell `c`: taken only where the current
    /// sweep has none, by the newest sweep, nearest first.
    #[inline]
    fn offer_past_cell(&mut self, c: usize, un: f32, vn: f32, d: f32, age: u8) {
        if self.depth[c].is_finite() {
            return;
        }
        let held = self.past_age[c];
        if held == 0 || (held == age && d < self.past_depth[c]) {
            self.past_age[c] = age;
            self.past_depth[c] = d;
            self.past_uv[c] = [un, vn];
            self.past_dirty = true;
        }
    }

    /// Offers a candidate at normalized (un, vn) ∈ [0, 1) with depth d: its cell keeps
    /// the nearest (the first of equals).
    #[inline]
    fn offer(&mut self, un: f32, vn: f32, d: f32) {
        let cx = ((un * self.gx as f32) as usize).min(self.gx - 1);
        let cy = ((vn * self.gy as f32) as usize).min(self.gy - 1);
        self.offer_cell(cy * self.gx + cx, un, vn, d);
    }

    /// [`CellGrid::offer`] with the cell already computed (row-major, inside the grid).
    #[inline]
    fn offer_cell(&mut self, c: usize, un: f32, vn: f32, d: f32) {
        if d < self.depth[c] {
            self.depth[c] = d;
            self.uv[c] = [un, vn];
        }
    }

    /// Picks at most `count` occupied cells, evenly over the row-major order, at the
    /// ranks of selection phase `phase` (0 or 1).
    fn select(&self, count: usize, phase: u8, out: &mut HVec<Anchor, MAX_ANCHORS>) {
        out.clear();
        let cells = self.gx * self.gy;
        let occupied = self.depth[..cells].iter().filter(|d| d.is_finite()).count();
        let take = occupied.min(count);
        if take == 0 {
            return;
        }
        // The k-th chosen occupied rank is floor((2k + phase)·occupied / (2·take)): all
        // cells when occupied ≤ count (either phase), evenly spaced ranks otherwise, a
        // strictly increasing sequence below `occupied` since occupied / take ≥ 1.
        let phase = usize::from(phase.min(1));
        let rank_of = |k: usize| (2 * k + phase) * occupied / (2 * take);
        let mut next_k = 0usize;
        let mut next_rank = rank_of(0);
        let mut rank = 0usize;
        for c in 0..cells {
            if !self.depth[c].is_finite() {
                continue;
            }
            if rank == next_rank {
                let [u, v] = self.uv[c];
                // Capacity is MAX_ANCHORS ≥ count ≥ take: push cannot fail.
                let _ = out.push(Anchor {
                    u,
                    v,
                    depth: self.depth[c],
                    age: 0.0,
                });
                next_k += 1;
                if next_k == take {
                    break;
                }
                next_rank = rank_of(next_k);
            }
            rank += 1;
        }
    }

    /// [`CellGrid::select`], then, when the current sweep fills fewer than `count` cells,
    /// every one of them plus past candidates for the rest, at evenly spaced ranks of the
    /// row-major order of the cells that hold only a past candidate; all in row-major cell
    /// order. Returns the anchors taken from past sweeps. A camera the current sweep
    /// fills gets exactly the anchors it gets without a past.
    /// A camera the current sweep fills takes its cells at the ranks of `phase`.
    fn select_with_past(
        &self,
        count: usize,
        phase: u8,
        seconds: &PastSeconds,
        out: &mut HVec<Anchor, MAX_ANCHORS>,
    ) -> usize {
        let cells = self.gx * self.gy;
        let current = self.depth[..cells].iter().filter(|d| d.is_finite()).count();
        if !self.past_dirty || current >= count {
            self.select(count, phase, out);
            return 0;
        }
        out.clear();
        let past = (0..cells)
            .filter(|&c| !self.depth[c].is_finite() && self.past_age[c] != 0)
            .count();
        let take = past.min(count - current);
        let (mut next_k, mut next_rank, mut rank) = (0usize, 0usize, 0usize);
        for c in 0..cells {
            let anchor = if self.depth[c].is_finite() {
                let [u, v] = self.uv[c];
                Anchor {
                    u,
                    v,
                    depth: self.depth[c],
                    age: 0.0,
                }
            } else if self.past_age[c] != 0 {
                let chosen = next_k < take && rank == next_rank;
                rank += 1;
                if !chosen {
                    continue;
                }
                next_k += 1;
                next_rank = next_k * past / take;
                let [u, v] = self.past_uv[c];
                Anchor {
                    u,
                    v,
                    depth: self.past_depth[c],
                    age: seconds[usize::from(self.past_age[c])],
                }
            } else {
                continue;
            };
            // current + take ≤ count ≤ MAX_ANCHORS: push cannot fail.
            let _ = out.push(anchor);
        }
        next_k
    }
}

/// Bit j set where `oks[j]` is 1 (at most 64 flags, each 0 or 1): eight at a time, the
/// bytes of a `u64` gathered into its top byte by one multiplication — the term of byte k
/// lands on bit 56 + k, and no two terms share a bit, so nothing carries.
#[inline(always)]
fn candidate_mask(oks: &[u8]) -> u64 {
    let mut mask = 0u64;
    for (b, eight) in oks.chunks(8).enumerate() {
        let mut bytes = [0u8; 8];
        bytes[..eight.len()].copy_from_slice(eight);
        let bits = u64::from_le_bytes(bytes).wrapping_mul(0x0102_0408_1020_4080) >> 56;
        mask |= bits << (8 * b);
    }
    mask
}

/// Anchors of every camera of one frame, in fixed-capacity storage.
pub struct AnchorSet {
    pub cameras: HVec<HVec<Anchor, MAX_ANCHORS>, MAX_CAMERAS>,
    pub stats: AnchorStats,
}

impl AnchorSet {
    fn with_cameras(n: usize) -> Box<AnchorSet> {
        let mut set = Box::new(AnchorSet {
            cameras: HVec::new(),
            stats: AnchorStats::default(),
        });
        for _ in 0..n {
            let _ = set.cameras.push(HVec::new());
        }
        set
    }

    /// Writes the model inputs: `anchors` [V, A, 3] and `anchor_mask` [V, A] (1 valid).
    pub fn write_tensors(&self, count: usize, anchors: &mut [f32], mask: &mut [f32]) {
        let v = self.cameras.len();
        assert_eq!(
            anchors.len(),
            v * count * 3,
            "anchor tensor has the wrong size"
        );
        assert_eq!(mask.len(), v * count, "anchor mask has the wrong size");
        anchors.fill(0.0);
        mask.fill(0.0);
        for (c, list) in self.cameras.iter().enumerate() {
            for (i, a) in list.iter().take(count).enumerate() {
                let o = c * count + i;
                anchors[o * 3] = a.u;
                anchors[o * 3 + 1] = a.v;
                anchors[o * 3 + 2] = a.depth;
                mask[o] = 1.0;
            }
        }
    }

    /// Writes the streaming network's `anchor_age` [V, A]: each anchor's
    /// [`Anchor::age`], 0 where there is none.
    pub fn write_ages(&self, count: usize, ages: &mut [f32]) {
        let v = self.cameras.len();
        assert_eq!(
            ages.len(),
            v * count,
            "anchor age tensor has the wrong size"
        );
        ages.fill(0.0);
        for (c, list) in self.cameras.iter().enumerate() {
            for (i, a) in list.iter().take(count).enumerate() {
                ages[c * count + i] = a.age;
            }
        }
    }
}

/// Projects clouds into the cameras of one rig at the network size. Build once per
/// calibration; [`AnchorProjector::project`] allocates nothing.
pub struct AnchorProjector {
    config: AnchorConfig,
    cams: HVec<CameraProjection, MAX_CAMERAS>,
    /// The projection kernel's path ([`KernelPath::detect`]; every path gives the same bits).
    path: KernelPath,
    width: u32,
    height: u32,
    grids: Box<[CellGrid]>,
    set: Box<AnchorSet>,
    /// The selection phase of the next selections (0 or 1; the module docs say what).
    phase: u8,
    /// The age in seconds of the past sweep of each rank offered
    /// ([`AnchorProjector::offer_past`]).
    past_seconds: PastSeconds,
}

impl AnchorProjector {
    /// `rig` is the native calibration; `width × height` the network input size.
    pub fn new(
        rig: &Rig,
        width: u32,
        height: u32,
        config: AnchorConfig,
    ) -> Result<AnchorProjector, AnchorError> {
        if config.count == 0 || config.count > MAX_ANCHORS {
            return Err(AnchorError::Count(config.count));
        }
        if !(config.min_depth.is_finite() && config.max_depth.is_finite())
            || config.min_depth < 0.0
            || config.max_depth <= config.min_depth
        {
            return Err(AnchorError::Range(config.min_depth, config.max_depth));
        }
        if rig.len() > MAX_CAMERAS {
            return Err(AnchorError::Cameras(rig.len()));
        }
        let mut cams = HVec::new();
        let (gx, gy) = CellGrid::dims(config.count, width, height);
        for cam in &rig.cameras {
            let c = cam.resized(width, height);
            let m = c.rotation.matrix();
            // R_ego→cam rows are the columns of R_cam→ego.
            let r = [
                [m[(0, 0)] as f32, m[(1, 0)] as f32, m[(2, 0)] as f32],
                [m[(0, 1)] as f32, m[(1, 1)] as f32, m[(2, 1)] as f32],
                [m[(0, 2)] as f32, m[(1, 2)] as f32, m[(2, 2)] as f32],
            ];
            let t = [
                c.translation.x as f32,
                c.translation.y as f32,
                c.translation.z as f32,
            ];
            let _ = cams.push(CameraProjection {
                r,
                t,
                fx: c.fx as f32,
                fy: c.fy as f32,
                cx: c.cx as f32,
                cy: c.cy as f32,
                width: width as f32,
                height: height as f32,
                min_depth: config.min_depth,
                max_depth: config.max_depth,
                cells_x: gx as u32,
                cells_y: gy as u32,
                // For a lens: a cone around the rays that land in the image, so that most
                // points outside a narrow lens's view are no candidates whatever its
                // formulas give.
                lens: (c.lens.model() != crate::calib::LensModel::Pinhole)
                    .then_some(c.lens.to_f32()),
                view_cos: view_cos(&c),
                range: match config.depth {
                    AnchorDepth::Z => false,
                    AnchorDepth::Range => true,
                    AnchorDepth::PerCamera => c.depth_is_range(),
                },
            });
        }
        let grids = (0..rig.len())
            .map(|_| CellGrid::new(config.count, width, height))
            .collect();
        Ok(AnchorProjector {
            config,
            cams,
            path: KernelPath::detect(),
            width,
            height,
            grids,
            set: AnchorSet::with_cameras(rig.len()),
            phase: 0,
            past_seconds: [0.0; 256],
        })
    }

    /// The projection kernel's path.
    pub fn kernel_path(&self) -> KernelPath {
        self.path
    }

    /// Runs the projection on `path` (tests and benches compare paths; one this CPU does
    /// not run falls back to the portable body, which gives the same bits).
    pub fn set_kernel_path(&mut self, path: KernelPath) {
        self.path = path;
    }

    /// Sets the selection phase of the following selections: 0 (the default, the ranks
    /// of a single frame) or 1 (half a step further); anything above 1 reads as 1.
    pub fn set_phase(&mut self, phase: u8) {
        self.phase = phase.min(1);
    }

    /// The selection phase in use.
    pub fn phase(&self) -> u8 {
        self.phase
    }

    pub fn config(&self) -> &AnchorConfig {
        &self.config
    }

    /// The anchors of the last selection.
    pub fn anchors(&self) -> &AnchorSet {
        &self.set
    }

    /// Selection grid (columns, rows) of each camera.
    pub fn cell_grid(&self) -> (usize, usize) {
        (self.grids[0].gx, self.grids[0].gy)
    }

    /// Projects `cloud` (after `filter`) and selects the anchors of every camera.
    pub fn project(&mut self, cloud: PointCloud<'_>, filter: BeamFilter) -> &AnchorSet {
        self.project_into(cloud, filter, &[true; MAX_CAMERAS])
    }

    /// [`AnchorProjector::project`] into the cameras with `present[c]` only (a missing
    /// camera gets no anchors); `present` has at least one entry per camera.
    // Not inlined: `nexo gate` finds the anchor stage's instructions by this symbol.
    #[inline(never)]
    pub fn project_into(
        &mut self,
        cloud: PointCloud<'_>,
        filter: BeamFilter,
        present: &[bool],
    ) -> &AnchorSet {
        for g in self.grids.iter_mut() {
            g.clear();
        }
        let mut stats = AnchorStats {
            points: cloud.len() as u32,
            ..Default::default()
        };
        self.offer_cloud(cloud, filter, present, 0, &mut stats);
        self.finish(stats)
    }

    /// Offers the points of `cloud` (after `filter`) to the grids of the cameras with
    /// `present[c]`: the current sweep's (`age` 0) or a past sweep's.
    #[inline(always)]
    fn offer_cloud(
        &mut self,
        cloud: PointCloud<'_>,
        filter: BeamFilter,
        present: &[bool],
        age: u8,
        stats: &mut AnchorStats,
    ) {
        // Blocks of the points that pass the filters, projected into one camera at a time
        // (`kernels::lens_project`); each camera's grid still sees its points in cloud
        // order, so the selection is the point-by-point one.
        let mut block = PointBlock::default();
        let mut projected = Projected::default();
        let mut i = 0;
        while i < cloud.len() {
            block.len = 0;
            while block.len < BLOCK && i < cloud.len() {
                let p = cloud.point(i);
                i += 1;
                let (x, y, z) = (p[0], p[1], p[2]);
                if !(x.is_finite() && y.is_finite() && z.is_finite()) {
                    stats.nonfinite += 1;
                    continue;
                }
                if !filter.keeps(p, 1.84) {
                    stats.filtered += 1;
                    continue;
                }
                let j = block.len;
                (block.x[j], block.y[j], block.z[j]) = (x, y, z);
                block.len += 1;
            }
            for ((cam, grid), _) in self
                .cams
                .iter()
                .zip(self.grids.iter_mut())
                .zip(present)
                .filter(|(_, p)| **p)
            {
                project_block(self.path, cam, &block, &mut projected);
                // The candidates as bits of 64-point words, then their offers in point
                // order, one per set bit: the work follows the candidates, not the block.
                for (w, oks) in projected.ok[..block.len].chunks(64).enumerate() {
                    let mut mask = candidate_mask(oks);
                    stats.in_view += mask.count_ones();
                    while mask != 0 {
                        let j = w * 64 + mask.trailing_zeros() as usize;
                        mask &= mask - 1;
                        let c = projected.cell[j] as usize;
                        let (u, v, d) = (projected.u[j], projected.v[j], projected.depth[j]);
                        if age == 0 {
                            grid.offer_cell(c, u, v, d);
                        } else {
                            grid.offer_past_cell(c, u, v, d, age);
                        }
                    }
                }
            }
        }
    }

    /// Cameras (`out[c]`, slot order) among `present` whose last selection holds fewer
    /// than A anchors: those a past sweep can add to. Returns whether there is any.
    pub fn short_cameras(&self, present: &[bool], out: &mut [bool; MAX_CAMERAS]) -> bool {
        let mut any = false;
        for (c, list) in self.set.cameras.iter().enumerate() {
            out[c] = present.get(c).copied().unwrap_or(false) && list.len() < self.config.count;
            any |= out[c];
        }
        any
    }

    /// After [`AnchorProjector::project_into`]: offers a past sweep's points, already
    /// moved into the current ego frame, of rank `age` (1 = the newest past sweep; offer
    /// the newest first) and `seconds` older than the current frame, to the cameras with
    /// `cameras[c]`. Past candidates only fill cells the current sweep left empty, and
    /// only up to A anchors in all
    /// ([`AnchorProjector::finish_with_past`] selects them): where the current sweep gives
    /// a camera its A anchors, the past changes nothing. Allocates nothing.
    pub fn offer_past(&mut self, cloud: PointCloud<'_>, age: u8, seconds: f32, cameras: &[bool]) {
        let age = age.max(1);
        self.past_seconds[usize::from(age)] = seconds;
        let mut stats = AnchorStats::default();
        self.offer_cloud(cloud, BeamFilter::All, cameras, age, &mut stats);
        self.set.stats.past_points += cloud.len() as u32 - stats.nonfinite;
    }

    /// Selects every camera's anchors again, with the past sweeps' candidates offered
    /// since [`AnchorProjector::project_into`].
    pub fn finish_with_past(&mut self) -> &AnchorSet {
        let mut selected = 0u32;
        let mut past = 0u32;
        for (grid, out) in self.grids.iter().zip(self.set.cameras.iter_mut()) {
            past += grid.select_with_past(self.config.count, self.phase, &self.past_seconds, out)
                as u32;
            selected += out.len() as u32;
        }
        self.set.stats.selected = selected;
        self.set.stats.past_selected = past;
        &self.set
    }

    /// Selects anchors from per-camera pixel samples `(u, v, depth)` in network-input
    /// pixels (e.g. random ground-truth pixels for the `random0.1` / `random1` prompts).
    pub fn from_pixels<'s>(&mut self, samples: impl Fn(usize) -> &'s [[f32; 3]]) -> &AnchorSet {
        let mut stats = AnchorStats::default();
        let (w, h) = (self.width as f32, self.height as f32);
        for (c, grid) in self.grids.iter_mut().enumerate() {
            grid.clear();
            for &[u, v, d] in samples(c) {
                stats.points += 1;
                if !(u.is_finite() && v.is_finite() && d.is_finite()) {
                    stats.nonfinite += 1;
                    continue;
                }
                let (un, vn) = ((u + 0.5) / w, (v + 0.5) / h);
                if d > self.config.min_depth
                    && d <= self.config.max_depth
                    && (0.0..1.0).contains(&un)
                    && (0.0..1.0).contains(&vn)
                {
                    stats.in_view += 1;
                    grid.offer(un, vn, d);
                }
            }
        }
        self.finish(stats)
    }

    fn finish(&mut self, mut stats: AnchorStats) -> &AnchorSet {
        for (grid, out) in self.grids.iter().zip(self.set.cameras.iter_mut()) {
            grid.select(self.config.count, self.phase, out);
            stats.selected += out.len() as u32;
        }
        self.set.stats = stats;
        &self.set
    }
}
