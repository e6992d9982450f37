//! The evaluation loop: frames from a [`Dataset`], depth from one or two models through
//! the [`Runtime`] and from the IDW baseline, metrics accumulated into a [`Report`].

use std::path::PathBuf;

use super::baseline::{idw_densify, IdwConfig};
use super::consistency::{cross_view, temporal};
use super::dataset::{Dataset, Frame};
use super::error::EvalError;
use super::kdtree::KdTree;
use super::metrics::{image_metrics, CameraMetrics, Caps, MeanMetrics};
use super::prompt::{prompt_cloud, Prompt, STRIDE};
use super::recon::{reconstruct, IcpConfig};
use super::report::{CameraReport, CrossViewReport, MethodReport, ReconReport, Report, Skipped};
use super::vis;
use crate::anchors::{AnchorConfig, AnchorProjector, BeamFilter, PointCloud};
use crate::calib::Rig;
use crate::runtime::MapResampler;
use crate::{DepthOut, FrameView, ModelSource, Runtime, RuntimeConfig};

/// What `nexo eval` measures and writes.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    pub caps: Caps,
    pub prompt: Prompt,
    /// Evaluate only the first N frames.
    pub frames: Option<usize>,
    pub vis: Option<PathBuf>,
    pub ply: Option<PathBuf>,
    /// Intra-op threads of each runtime.
    pub threads: usize,
    /// Seed of the random prompts.
    pub seed: u64,
    pub icp: IcpConfig,
    pub idw: IdwConfig,
    /// At most this many ground-truth pixels per frame go into the reconstruction clouds
    /// (an even pixel grid over dense ground truth), which bounds the k-d tree work.
    pub recon_points: usize,
    /// Also run the first model with this many cameras per frame marked missing (drawn
    /// with `seed`), and score it and the full-rig run on the cameras that remain.
    pub drop_cameras: usize,
    /// How a streaming network runs, for the model and for the compared model.
    pub stream: StreamOptions,
    pub compare_stream: StreamOptions,
}

/// The streaming settings of one evaluated runtime (no effect on a single-frame network).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamOptions {
    /// Use the previous frame (false: every frame is a reset frame, the same network
    /// without its past; `RuntimeConfig::temporal`).
    pub temporal: bool,
    /// Past LiDAR sweeps kept to fill in sparse anchors (`RuntimeConfig::past_sweeps`).
    pub past_sweeps: usize,
    /// Alternate the anchor selection phase (`RuntimeConfig::alternate_anchors`).
    pub alternate_anchors: bool,
}

impl Default for StreamOptions {
    fn default() -> Self {
        StreamOptions {
            temporal: true,
            past_sweeps: crate::runtime::PAST_SWEEPS_DEFAULT,
            alternate_anchors: crate::runtime::ALTERNATE_ANCHORS_DEFAULT,
        }
    }
}

impl StreamOptions {
    /// What a label says of settings other than the defaults.
    fn describe(&self) -> String {
        let d = StreamOptions::default();
        let mut parts = Vec::new();
        if !self.temporal {
            parts.push("no temporal".to_string());
        }
        if self.temporal && self.past_sweeps != d.past_sweeps {
            parts.push(format!("{} past sweeps", self.past_sweeps));
        }
        if self.temporal && self.alternate_anchors != d.alternate_anchors {
            parts.push(if self.alternate_anchors {
                "alternating anchors".to_string()
            } else {
                "fixed anchors".to_string()
            });
        }
        parts.join(", ")
    }
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            caps: Caps::default(),
            prompt: Prompt::Lidar(32),
            frames: None,
            vis: None,
            ply: None,
            threads: 1,
            seed: 0,
            icp: IcpConfig::default(),
            idw: IdwConfig::default(),
            recon_points: 40_000,
            drop_cameras: 0,
            stream: StreamOptions::default(),
            compare_stream: StreamOptions::default(),
        }
    }
}

/// A model and the runtime built for the current rig layout.
struct Engine {
    source: ModelSource,
    label: String,
    runtime: Option<Runtime>,
    stream: StreamOptions,
    /// The scene of the last frame (a new scene is a new drive: the stream is reset, as a
    /// user resets at a recording's segment boundary).
    scene: Option<u64>,
}

fn runtime_config(threads: usize, stream: StreamOptions) -> RuntimeConfig {
    RuntimeConfig {
        threads,
        temporal: stream.temporal,
        past_sweeps: stream.past_sweeps,
        alternate_anchors: stream.alternate_anchors,
        // Evaluation does not need the prefaulted pool (and two runtimes would each ask
        // for one); the frame loop's zero-allocation property is not what is measured.
        pool_bytes: 0,
        warmup_frames: 1,
        native_output: true,
        measure_faults: false,
        ..Default::default()
    }
}

impl Engine {
    /// The runtime for `rig`: recalibrated when only the calibration differs, rebuilt
    /// when the camera count or sizes differ.
    fn runtime(&mut self, rig: &Rig, threads: usize) -> Result<&mut Runtime, EvalError> {
        let reuse = self
            .runtime
            .as_ref()
            .is_some_and(|rt| rt.calibration().rig.same_layout(rig));
        if !reuse {
            self.runtime = None;
            self.runtime = Some(Runtime::new(
                &self.source,
                rig,
                runtime_config(threads, self.stream),
            )?);
        }
        let rt = self
            .runtime
            .as_mut()
            .ok_or_else(|| EvalError::Argument("runtime was not created".into()))?;
        if rt.calibration().rig != *rig {
            rt.set_calibration(rig)?;
        }
        Ok(rt)
    }

    /// [`Engine::runtime`] for `frame`, with a streaming network's past forgotten when the
    /// dataset says a new scene begins.
    fn runtime_for(&mut self, frame: &Frame, threads: usize) -> Result<&mut Runtime, EvalError> {
        let new_scene = frame.scene.is_some() && frame.scene != self.scene;
        self.scene = frame.scene;
        let rt = self.runtime(&frame.rig, threads)?;
        if new_scene {
            rt.reset_stream();
        }
        Ok(rt)
    }
}

/// A method's depth for one frame: at the network size ([V, h, w], rig order) and at each
/// camera's native size.
struct Prediction {
    net: Vec<f32>,
    native: Vec<Vec<f32>>,
}

#[derive(Default)]
struct MethodAcc {
    depth: CameraMetrics,
    cross_view: MeanMetrics,
    cv_pairs: usize,
    temporal: MeanMetrics,
    tc_cameras: usize,
    stream: Option<(u64, u64)>,
    acc: f64,
    comp: f64,
    recon_frames: usize,
}

impl MethodAcc {
    fn report(&self, name: &str) -> MethodReport {
        MethodReport {
            name: name.to_string(),
            metrics: self.depth.overall.mean(),
            images: self.depth.overall.count(),
            per_camera: self
                .depth
                .cameras
                .iter()
                .filter_map(|(c, m)| {
                    Some(CameraReport {
                        camera: c.clone(),
                        images: m.count(),
                        metrics: m.mean()?,
                    })
                })
                .collect(),
            cross_view: self.cross_view.mean().map(|m| CrossViewReport {
                metrics: m,
                frames: self.cross_view.count(),
                pairs: self.cv_pairs as f64 / self.cross_view.count().max(1) as f64,
            }),
            temporal: self.temporal.mean().map(|m| CrossViewReport {
                metrics: m,
                frames: self.temporal.count(),
                pairs: self.tc_cameras as f64 / self.temporal.count().max(1) as f64,
            }),
            stream: self.stream,
            recon: (self.recon_frames > 0).then(|| ReconReport {
                acc: self.acc / self.recon_frames as f64,
                comp: self.comp / self.recon_frames as f64,
                frames: self.recon_frames,
            }),
        }
    }
}

/// The previous frame, for temporal consistency: its network-size rig, ego pose,
/// timestamp, scene, network-size ground truth (when dense) and every method's depth.
type PrevFrame = (
    Rig,
    crate::runtime::EgoPose,
    u64,
    Option<u64>,
    Option<Vec<f32>>,
    Vec<Vec<f32>>,
);

/// The network geometry every method shares.
#[derive(Clone, Copy)]
struct NetShape {
    width: u32,
    height: u32,
    anchors: usize,
    anchor_min: f32,
    anchor_max: f32,
    max_lidar_points: usize,
}

/// The prompt cloud as the runtime reads it: an oversized sweep is strided, not copied.
fn runtime_view(cloud: &[f32], max_points: usize) -> PointCloud<'_> {
    let n = cloud.len() / STRIDE;
    let k = n.div_ceil(max_points.max(1)).max(1);
    let used = n / k;
    PointCloud {
        data: &cloud[..used * k * STRIDE],
        stride: STRIDE * k,
    }
}

fn upsample(rig: &Rig, net: &[f32], shape: &NetShape) -> Vec<Vec<f32>> {
    let plane = (shape.width * shape.height) as usize;
    rig.cameras
        .iter()
        .enumerate()
        .map(|(c, cam)| {
            let src = &net[c * plane..(c + 1) * plane];
            if (cam.width, cam.height) == (shape.width, shape.height) {
                return src.to_vec();
            }
            let mut up = MapResampler::new(shape.width, shape.height, cam.width, cam.height);
            let mut out = vec![0f32; up.output_len()];
            up.run(src, &mut out);
            out
        })
        .collect()
}

/// IDW of the anchors the runtime extracts from the same cloud.
fn baseline(
    frame: &Frame,
    cloud: &[f32],
    shape: &NetShape,
    idw: &IdwConfig,
) -> Result<Prediction, EvalError> {
    let cfg = AnchorConfig {
        count: shape.anchors,
        min_depth: shape.anchor_min,
        max_depth: shape.anchor_max,
        // The baseline's depth is compared with each camera's ground truth.
        depth: crate::anchors::AnchorDepth::PerCamera,
    };
    let mut proj = AnchorProjector::new(&frame.rig, shape.width, shape.height, cfg)
        .map_err(|e| EvalError::Argument(e.to_string()))?;
    let set = proj.project(runtime_view(cloud, shape.max_lidar_points), BeamFilter::All);
    let mut net = Vec::with_capacity(frame.rig.len() * (shape.width * shape.height) as usize);
    for list in set.cameras.iter() {
        net.extend(idw_densify(list, shape.width, shape.height, idw));
    }
    let native = upsample(&frame.rig, &net, shape);
    Ok(Prediction { net, native })
}

fn infer(
    rt: &mut Runtime,
    frame: &Frame,
    cloud: &[f32],
    missing: &[usize],
) -> Result<Prediction, EvalError> {
    let cams = crate::runtime::rgb_views(&frame.images, &frame.rig, missing);
    let view = FrameView {
        cameras: &cams,
        lidar: cloud,
        lidar_stride: STRIDE,
        timestamp_us: frame.timestamp_us,
        ego_pose: frame.ego_pose,
    };
    let mut net = vec![0f32; rt.output_len()];
    let mut all = vec![0f32; rt.native_output_len()];
    rt.infer(
        &view,
        DepthOut {
            depth: &mut net,
            confidence: None,
            native_depth: Some(&mut all),
        },
    )?;
    let mut native = Vec::with_capacity(frame.rig.len());
    let mut o = 0;
    for c in &frame.rig.cameras {
        let n = (c.width * c.height) as usize;
        native.push(all[o..o + n].to_vec());
        o += n;
    }
    Ok(Prediction { net, native })
}

/// Ground-truth pixels of every camera (an even grid when there are too many):
/// (camera, x, y, depth).
fn recon_pixels(frame: &Frame, caps: &Caps, budget: usize) -> Vec<(usize, u32, u32, f32)> {
    let valid: usize = frame
        .gt
        .iter()
        .map(|g| g.iter().filter(|d| caps.valid(**d)).count())
        .sum();
    let step = ((valid as f64 / budget.max(1) as f64).sqrt().ceil() as u32).max(1);
    let mut out = Vec::new();
    for (c, (cam, g)) in frame.rig.cameras.iter().zip(&frame.gt).enumerate() {
        for y in (0..cam.height).step_by(step as usize) {
            for x in (0..cam.width).step_by(step as usize) {
                let d = g[(y * cam.width + x) as usize];
                if caps.valid(d) {
                    out.push((c, x, y, d));
                }
            }
        }
    }
    out
}

/// The ego-frame point of pixel (x, y) at depth `d` (the camera's quantity); NaN for a
/// pixel without a ray.
fn unproject(rig: &Rig, c: usize, x: u32, y: u32, d: f32) -> [f32; 3] {
    let cam = &rig.cameras[c];
    match cam.point_at(x as f64, y as f64, d as f64) {
        Some(p) => {
            let p = cam.cam_to_ego(&p);
            [p.x as f32, p.y as f32, p.z as f32]
        }
        None => [f32::NAN; 3],
    }
}

/// The fused predicted cloud at the network resolution, coloured from the images.
fn fused_cloud(
    frame: &Frame,
    pred: &Prediction,
    shape: &NetShape,
    caps: &Caps,
) -> (Vec<[f32; 3]>, Vec<[u8; 3]>) {
    let net_rig = frame.rig.resized(shape.width, shape.height);
    let (w, h) = (shape.width, shape.height);
    let (mut pts, mut cols) = (Vec::new(), Vec::new());
    for (c, cam) in frame.rig.cameras.iter().enumerate() {
        for y in 0..h {
            for x in 0..w {
                let d = pred.net[c * (w * h) as usize + (y * w + x) as usize];
                if !caps.valid(d) {
                    continue;
                }
                pts.push(unproject(&net_rig, c, x, y, d));
                // The native pixel under this network pixel's centre.
                let nx =
                    (((x as f32 + 0.5) * cam.width as f32 / w as f32) as u32).min(cam.width - 1);
                let ny =
                    (((y as f32 + 0.5) * cam.height as f32 / h as f32) as u32).min(cam.height - 1);
                let o = ((ny * cam.width + nx) * 3) as usize;
                let img = &frame.images[c];
                cols.push([img[o], img[o + 1], img[o + 2]]);
            }
        }
    }
    (pts, cols)
}

/// Every model's depth for one frame, and the network geometry they share.
fn predict(
    engines: &mut [Engine],
    frame: &Frame,
    cloud: &[f32],
    threads: usize,
) -> Result<(Vec<Prediction>, NetShape), EvalError> {
    let mut preds = Vec::with_capacity(engines.len() + 1);
    let mut shape = None;
    for e in engines.iter_mut() {
        let rt = e.runtime_for(frame, threads)?;
        let (c, cfg) = (rt.contract(), rt.config());
        shape.get_or_insert(NetShape {
            width: c.width,
            height: c.height,
            anchors: c.anchors,
            anchor_min: cfg.anchor_min_depth,
            anchor_max: cfg.anchor_max_depth,
            max_lidar_points: cfg.max_lidar_points,
        });
        preds.push(infer(rt, frame, cloud, &[])?);
    }
    let shape = shape.ok_or_else(|| EvalError::Argument("no model to evaluate".into()))?;
    Ok((preds, shape))
}

/// Scores every method's prediction of one frame; returns the visibility test used.
fn score(
    frame: &Frame,
    preds: &[Prediction],
    shape: &NetShape,
    opts: &EvalOptions,
    accs: &mut [MethodAcc],
) -> &'static str {
    let caps = &opts.caps;
    // Dense ground truth at the network size also decides cross-view visibility.
    let net_gt: Option<Vec<f32>> = (frame.dense_gt
        && frame
            .rig
            .cameras
            .iter()
            .all(|c| (c.width, c.height) == (shape.width, shape.height)))
    .then(|| frame.gt.concat());
    let net_rig = frame.rig.resized(shape.width, shape.height);
    let pixels = recon_pixels(frame, caps, opts.recon_points);
    let gt_cloud: Vec<[f32; 3]> = pixels
        .iter()
        .map(|&(c, x, y, d)| unproject(&frame.rig, c, x, y, d))
        .collect();
    let gt_tree = KdTree::new(&gt_cloud);
    for (pred, acc) in preds.iter().zip(accs.iter_mut()) {
        for (c, cam) in frame.rig.cameras.iter().enumerate() {
            if let Some(m) = image_metrics(&pred.native[c], &frame.gt[c], caps) {
                acc.depth.add(&cam.name, &m);
            }
        }
        if let Some(cv) = cross_view(&net_rig, &pred.net, net_gt.as_deref(), caps) {
            acc.cross_view.add(&cv.metrics);
            acc.cv_pairs += cv.pairs;
        }
        let pred_cloud: Vec<[f32; 3]> = pixels
            .iter()
            .map(|&(c, x, y, _)| {
                let cam = &frame.rig.cameras[c];
                let d = caps.clamp(pred.native[c][(y * cam.width + x) as usize]);
                unproject(&frame.rig, c, x, y, d)
            })
            .collect();
        if let Some(r) = reconstruct(&pred_cloud, &gt_cloud, &gt_tree, &opts.icp) {
            acc.acc += r.acc;
            acc.comp += r.comp;
            acc.recon_frames += 1;
        }
    }
    if net_gt.is_some() {
        "zbuffer+gt"
    } else {
        "zbuffer"
    }
}

/// `--vis` and `--ply` outputs of the first model.
fn write_outputs(
    i: usize,
    frame: &Frame,
    pred: &Prediction,
    shape: &NetShape,
    opts: &EvalOptions,
) -> Result<(), EvalError> {
    if let Some(dir) = &opts.vis {
        for (c, cam) in frame.rig.cameras.iter().enumerate() {
            vis::write_camera_pngs(
                dir,
                &format!("{i:06}_{}", cam.name),
                cam.width,
                cam.height,
                &pred.native[c],
                &frame.gt[c],
                &opts.caps,
            )?;
        }
    }
    if let Some(dir) = &opts.ply {
        let (pts, cols) = fused_cloud(frame, pred, shape, &opts.caps);
        vis::write_ply(&dir.join(format!("{i:06}.ply")), &pts, &cols)?;
    }
    Ok(())
}

fn label(s: &ModelSource) -> String {
    match s {
        ModelSource::Embedded(p) => p.name().to_string(),
        other => other.describe(),
    }
}

/// Runs the evaluation. `compare` is an optional second model; `progress(done, total)`
/// is called after each frame.
pub fn evaluate(
    data: &std::path::Path,
    model: &ModelSource,
    compare: Option<&ModelSource>,
    opts: &EvalOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Report, EvalError> {
    let ds = Dataset::open(data)?;
    if ds.gt_range() {
        // The runtime's outputs are each camera's own quantity (z for a perspective
        // camera): against range, every pinhole's error would be off by its ray's slant.
        return Err(EvalError::dataset(
            data,
            "its depth is range along the ray for every camera (depth_quantity \"range\", \
             a training set); nexo eval compares each camera's own quantity: render the \
             evaluation set without --depth-range",
        ));
    }
    let total = opts.frames.map_or(ds.len(), |n| n.min(ds.len()));
    let mut engines: Vec<Engine> = std::iter::once(model)
        .chain(compare)
        .zip([opts.stream, opts.compare_stream])
        .map(|(s, stream)| Engine {
            source: s.clone(),
            label: match stream.describe() {
                d if d.is_empty() => label(s),
                d => format!("{} ({d})", label(s)),
            },
            runtime: None,
            stream,
            scene: None,
        })
        .collect();
    // The degraded runs of --drop-cameras get their own runtime, so that a streaming
    // network's past stays that of the full-rig frames (and theirs that of theirs).
    let mut degraded_engine = Engine {
        source: model.clone(),
        label: String::new(),
        runtime: None,
        stream: opts.stream,
        scene: None,
    };
    // The previous frame (network-size rig, pose, time, ground truth, every method's
    // depth) for temporal consistency.
    let mut prev: Option<PrevFrame> = None;
    if engines.len() == 2 && engines[0].label == engines[1].label {
        engines[1].label.push_str(" (compare)");
    }
    // One accumulator per model, then the baseline's.
    let mut accs: Vec<MethodAcc> = (0..engines.len() + 1)
        .map(|_| MethodAcc::default())
        .collect();
    for dir in [&opts.vis, &opts.ply].into_iter().flatten() {
        std::fs::create_dir_all(dir).map_err(|e| EvalError::Output {
            path: dir.display().to_string(),
            reason: e.to_string(),
        })?;
    }
    // With --drop-cameras: the full-rig run and the degraded run, on the remaining cameras.
    let mut dropped = (MethodAcc::default(), MethodAcc::default());
    let mut skipped = Vec::new();
    let mut evaluated = 0usize;
    let mut visibility = "zbuffer";
    for i in 0..total {
        let step = ds.load(i).and_then(|frame| {
            let cloud = prompt_cloud(
                &opts.prompt.at_frame(i),
                &frame,
                &opts.caps,
                opts.seed.wrapping_add(i as u64),
            );
            let (mut preds, shape) =
                predict(&mut engines, &frame, &cloud, opts.threads).map_err(|e| match e {
                    // A model that does not load fails the evaluation; anything else that
                    // the runtime refuses is this frame's problem.
                    EvalError::Runtime(
                        err @ (crate::Error::Model { .. } | crate::Error::Contract { .. }),
                    ) => EvalError::Runtime(err),
                    EvalError::Runtime(err) => EvalError::Frame {
                        frame: frame.name.clone(),
                        path: "(runtime)".into(),
                        reason: err.to_string(),
                    },
                    e => e,
                })?;
            preds.push(baseline(&frame, &cloud, &shape, &opts.idw)?);
            visibility = score(&frame, &preds, &shape, opts, &mut accs);
            for (e, acc) in engines.iter().zip(accs.iter_mut()) {
                if let Some(rt) = &e.runtime {
                    if rt.info().streaming {
                        let c = rt.stream_counters();
                        let past = c.get(crate::StreamStatus::Past);
                        acc.stream = Some((past, c.frames.iter().sum::<u64>() - past));
                    }
                }
            }
            let net_rig = frame.rig.resized(shape.width, shape.height);
            let net_gt = (frame.dense_gt
                && frame
                    .rig
                    .cameras
                    .iter()
                    .all(|c| (c.width, c.height) == (shape.width, shape.height)))
            .then(|| frame.gt.concat());
            let here = frame.ego_pose.filter(|p| p.is_rigid());
            if let (Some((prig, ppose, pts, pscene, pgt, pnets)), Some(pose)) = (&prev, &here) {
                let consecutive = prig.same_layout(&net_rig)
                    && *pscene == frame.scene
                    && frame.timestamp_us > *pts
                    && frame.timestamp_us - pts <= 250_000;
                if consecutive {
                    let (r, t) = ppose.relative_to(pose); // now → past
                    let motion = (nalgebra::Rotation3::from_matrix_unchecked(r), t);
                    for (k, acc) in accs.iter_mut().enumerate() {
                        let gt = pgt.as_deref().zip(net_gt.as_deref()).map(|(p, n)| (n, p));
                        if let Some(tc) = temporal(
                            &net_rig,
                            prig,
                            motion,
                            &preds[k].net,
                            &pnets[k],
                            gt,
                            &opts.caps,
                        ) {
                            acc.temporal.add(&tc.metrics);
                            acc.tc_cameras += tc.pairs;
                        }
                    }
                }
            }
            prev = here.map(|p| {
                (
                    net_rig,
                    p,
                    frame.timestamp_us,
                    frame.scene,
                    net_gt,
                    preds.iter().map(|p| p.net.clone()).collect(),
                )
            });
            if opts.drop_cameras > 0 {
                // K distinct cameras (never all of them), drawn per frame.
                let v = frame.rig.len();
                let k = opts.drop_cameras.min(v - 1);
                let mut rng = crate::rng::Rng::fork(opts.seed, 0xD40F ^ i as u64);
                let mut order: Vec<usize> = (0..v).collect();
                for j in 0..k {
                    let pick = rng.int(j as i64, v as i64 - 1) as usize;
                    order.swap(j, pick);
                }
                let missing = &order[..k];
                let rt = degraded_engine.runtime_for(&frame, opts.threads)?;
                let degraded = infer(rt, &frame, &cloud, missing)?;
                for (c, cam) in frame.rig.cameras.iter().enumerate() {
                    if missing.contains(&c) {
                        continue;
                    }
                    let (full, part) = (&mut dropped.0, &mut dropped.1);
                    if let Some(m) = image_metrics(&preds[0].native[c], &frame.gt[c], &opts.caps) {
                        full.depth.add(&cam.name, &m);
                    }
                    if let Some(m) = image_metrics(&degraded.native[c], &frame.gt[c], &opts.caps) {
                        part.depth.add(&cam.name, &m);
                    }
                }
            }
            write_outputs(i, &frame, &preds[0], &shape, opts)
        });
        match step {
            Ok(()) => evaluated += 1,
            Err(e @ EvalError::Frame { .. }) => skipped.push(Skipped {
                frame: ds.frame_name(i),
                reason: e.to_string(),
            }),
            Err(e) => return Err(e),
        }
        progress(i + 1, total);
    }
    if evaluated == 0 {
        return Err(EvalError::NoFrames {
            data: data.display().to_string(),
            first: skipped
                .first()
                .map_or("the dataset has no frames".into(), |s| s.reason.clone()),
        });
    }
    let n = engines.len();
    Ok(Report {
        data: data.display().to_string(),
        format: ds.format(),
        frames: evaluated,
        skipped,
        prompt: opts.prompt.name(),
        caps: opts.caps,
        visibility,
        model: accs[0].report(&engines[0].label),
        compare: (n == 2).then(|| accs[1].report(&engines[1].label)),
        baseline: accs[n].report("idw"),
        dropped: (opts.drop_cameras > 0).then(|| super::report::DroppedReport {
            cameras: opts.drop_cameras,
            full: dropped
                .0
                .report(&format!("{} (full rig)", engines[0].label)),
            degraded: dropped.1.report(&format!(
                "{} ({} missing)",
                engines[0].label, opts.drop_cameras
            )),
        }),
    })
}
