//! The runtime: calibration-time preparation, then frames → depth with no heap allocation
//! in nexo's code and tract's intermediates served from a prefaulted pool.

pub(crate) mod calibration;
mod config;
mod frame;
mod frozen;
mod resample;
mod stats;
mod stream;
pub(crate) mod sweeps;

pub use calibration::{
    depth_factors, ring_order, Calibration, CalibrationPreparer, CalibrationUpdater, ErpeMode,
};
pub use config::{RuntimeConfig, ALTERNATE_ANCHORS_DEFAULT, PAST_SWEEPS_DEFAULT};
pub use frame::{rgb_views, CameraImage, CameraState, DepthOut, FrameView, PixelFormat};
pub use resample::{ImageResampler, MapResampler, Taps};
pub use stats::{CameraStatus, FrameStats, StageTimes};
pub use stream::{
    write_past_fourier, EgoPose, StreamCounters, StreamLimits, StreamStatus, STREAM_STATUS_KINDS,
};
pub use sweeps::{MAX_PAST_SWEEPS, SWEEP_POINTS};

use std::sync::atomic::AtomicU64;
use std::sync::Arc;
use std::time::Instant;

use crossbeam::queue::ArrayQueue;
use tract_onnx::prelude::*;

use crate::alloc;
use crate::anchors::{AnchorConfig, BeamFilter, PointCloud};
use crate::calib::Rig;
use crate::erpe::PatchGrid;
use crate::error::{Error, Result};
use crate::kernels::cpu;
use crate::kernels::workers::{par_pairs_mut, Workers};
use crate::model::{ErpeMlp, ModelContract, ModelSource, Network, NetworkPlan, Precision};

/// Where the runtime stands after start-up.
#[derive(Debug, Clone, PartialEq)]
pub struct RuntimeInfo {
    pub model: String,
    pub precision: Precision,
    pub cameras: usize,
    pub input_width: u32,
    pub input_height: u32,
    pub anchors: usize,
    pub threads: usize,
    pub erpe_mode: ErpeMode,
    pub pool_reserved: usize,
    pub pool_locked: bool,
    /// Attention subgraphs running as nexo's fused operator (0 when
    /// `RuntimeConfig::fused_attention` is off).
    pub fused_attention_nodes: usize,
    /// Whether the anchor prior runs as nexo's fused operator (0 or 1 node; 0 when
    /// `RuntimeConfig::fused_prior` is off or the load-time check refused it).
    pub fused_prior_nodes: usize,
    /// SMA's sampling products running as nexo's operator (0 when
    /// `RuntimeConfig::fused_prior` is off or the load-time check refused them).
    pub fused_sample_nodes: usize,
    /// SMA's spatial biases running as nexo's operator (0 when `RuntimeConfig::fused_prior`
    /// is off or the load-time check refused them).
    pub fused_anchor_bias_nodes: usize,
    /// The depth head's pixel shuffles running as nexo's operator (0 when
    /// `RuntimeConfig::fused_conv` is off).
    pub fused_depth_to_space_nodes: usize,
    /// Chains of element-wise nodes (the output stage) running as nexo's operator (0 when
    /// `RuntimeConfig::fused_conv` is off).
    pub fused_map_chain_nodes: usize,
    /// Layer norms running as nexo's standalone op (their output goes elsewhere than into
    /// linear layers; 0 when `RuntimeConfig::fused_linear` is off).
    pub standalone_layer_norm_nodes: usize,
    /// Convolutions running as nexo's operators (0 when `RuntimeConfig::fused_conv` is
    /// off).
    pub fused_conv_nodes: usize,
    /// Of the depth head's ×2 upsamplings, those run with their skip and following 1×1
    /// convolutions a band of rows at a time (`model::up_stage`).
    pub fused_up_stages: usize,
    /// Matrix products running as nexo's `NexoLinear` (0 when `RuntimeConfig::fused_linear`
    /// is off), and how many of them also run the layer norm before them.
    pub fused_linear_nodes: usize,
    pub fused_layer_norm_nodes: usize,
    /// Of those, the layers that share one layer norm with their siblings (the attention
    /// blocks' q, k and v: each row normalized once for the three).
    pub grouped_linear_layers: usize,
    /// Of the `NexoLinear` nodes, the quantized products of an int8 model that run on
    /// integer kernels, and which kernel (`avx512-vnni`, `avx2`, `neon-dotprod`; `none` when
    /// there are none: an f32 model, or a CPU without a SIMD integer path, where the
    /// quantized products run the f32 kernels on the same weights instead of a scalar
    /// integer loop).
    pub int8_linears: usize,
    pub int8_kernel: &'static str,
    /// Of `int8_linears`, those whose weights fit 7 bits: on AVX2 they take the activations
    /// as u8 (`vpmaddubsw` without the sign trick).
    pub int8_narrow_linears: usize,
    /// Quantized convolutions (the encoder's stems) on integer kernels, of the same kernel
    /// as `int8_kernel` (0 on an f32 model, or where the CPU has no SIMD integer kernel for
    /// them: then they run the f32 convolution on the same weights).
    pub int8_convs: usize,
    /// Attention nodes of an int8 model whose scores `Q·Kᵀ` are integer sums (8-bit queries,
    /// 7-bit smoothed keys; the softmax and `P·V` stay f32), and the kernel they run
    /// (`avx512-vnni`, `avx2`; `none`: f32 scores, on an f32 model, on a CPU without a SIMD
    /// integer kernel for them, or with `NEXO_INT8_SCORES=0`).
    pub int8_attention_nodes: usize,
    pub int8_scores_kernel: &'static str,
    /// Attention nodes with bf16 products (`RuntimeConfig::bf16_attention` on a CPU with
    /// AVX-512 BF16), and their kernel (`avx512-bf16`; `none`: f32 products).
    pub bf16_attention_nodes: usize,
    pub bf16_attention_kernel: &'static str,
    /// The SIMD build nexo's kernels run (chosen at run time for this CPU).
    pub kernel_path: cpu::KernelPath,
    /// Cores the frame's threads are pinned to (entry t: thread t; empty: none).
    pub pin: Vec<usize>,
    pub prepare_ms: f64,
    /// A streaming network (cross-frame attention over the previous frame), and the bytes
    /// its past takes: the cached tokens plus the pose-aware inputs, allocated at
    /// start-up (0 for a single-frame network).
    pub streaming: bool,
    pub past_bytes: usize,
    /// Past LiDAR sweeps kept to fill in sparse anchors (0: none, or not a streaming
    /// network), and the bytes they take, allocated at start-up.
    pub past_sweeps: usize,
    pub past_sweep_bytes: usize,
    /// Whether frames that use the past alternate the anchor selection phase
    /// (`RuntimeConfig::alternate_anchors`; false for a network that is not streaming).
    pub alternate_anchors: bool,
    /// The network takes `camera_valid`: a missing camera's tokens are masked out of
    /// cross-view and global attention (without it, only its image and anchors are blank).
    pub camera_mask: bool,
    /// The network takes `anchor_age`: the seconds since the sweep of each anchor, so that
    /// it can weigh a past sweep's point below a fresh one.
    pub anchor_age: bool,
}

/// SurroundNEXO on tract for one rig layout.
pub struct Runtime {
    contract: ModelContract,
    config: RuntimeConfig,
    info: RuntimeInfo,
    /// Network planned with `erpe` as an input (absent in baked mode).
    engine: Option<NetworkPlan>,
    calib: Box<Calibration>,
    updater: CalibrationUpdater,
    /// Input tensors, written in place each frame: tract holds a reference only while it
    /// runs, so `Arc::get_mut` succeeds between runs (checked, never a copy).
    images: Arc<Tensor>,
    anchors: Arc<Tensor>,
    mask: Arc<Tensor>,
    /// `camera_valid` [V] (slot order) of a network with the camera mask.
    camera_valid: Option<Arc<Tensor>>,
    /// `anchor_age` [V, A] of a network that takes it.
    anchor_age: Option<Arc<Tensor>>,
    /// Per rig camera (sizes are fixed by the layout).
    resamplers: Vec<ImageResampler>,
    upsamplers: Vec<MapResampler>,
    sequence: u64,
    thread_ready: bool,
    /// The frame's worker threads (`threads − 1` of them), started with the runtime.
    workers: Workers,
    /// Repeats of each camera's image content (frozen cameras).
    frozen: frozen::FrozenTracker,
    /// Each camera's status in the last frame inferred.
    last_status: [stats::CameraStatus; crate::calib::MAX_CAMERAS],
    /// The past of a streaming network (`None` for a single-frame one).
    stream: Option<stream::StreamState>,
    /// The stream decision of the last frame inferred (for `network_inputs`).
    last_decision: Option<stream::Decision>,
    /// Past LiDAR sweeps of the stream (`None`: a single-frame network or none asked for).
    sweeps: Option<sweeps::PastSweeps>,
}

/// Refuses a thread count or pin list this process cannot honour, naming the value.
pub fn check_threads(threads: usize, pin: &[usize]) -> Result<()> {
    let allowed = cpu::allowed_cores();
    if threads == 0 || threads > allowed.len() {
        return Err(Error::InvalidArgument(format!(
            "threads = {threads}: must be in 1..={} (the cores this process may run on: {allowed:?})",
            allowed.len()
        )));
    }
    if pin.len() > threads {
        return Err(Error::InvalidArgument(format!(
            "pin list {pin:?} names {} cores for {threads} threads",
            pin.len()
        )));
    }
    for (i, &core) in pin.iter().enumerate() {
        if !allowed.contains(&core) {
            return Err(Error::InvalidArgument(format!(
                "pin: core {core} is not one this process may run on ({allowed:?})"
            )));
        }
        if pin[..i].contains(&core) {
            return Err(Error::InvalidArgument(format!(
                "pin: core {core} is listed twice in {pin:?}"
            )));
        }
    }
    Ok(())
}

/// Start-up of worker thread `index`: FTZ/DAZ like the inference thread, then its core.
fn worker_setup(pin: Vec<usize>) -> impl Fn(usize) -> std::result::Result<(), String> {
    move |index| {
        cpu::set_ftz_daz();
        match pin.get(index) {
            Some(&core) => {
                cpu::pin_current_thread(core).map_err(|e| format!("pinning to core {core}: {e}"))
            }
            None => Ok(()),
        }
    }
}

fn zeros(shape: &[usize]) -> Result<Arc<Tensor>> {
    let mut t = Tensor::zero::<f32>(shape).map_err(|e| Error::Inference(e.to_string()))?;
    // Prefault: write every element (calloc'ed memory may be lazily mapped).
    with_slice_mut(&mut t, |s| s.fill(0.0))?;
    Ok(Arc::new(t))
}

/// Exclusive access to an input tensor between runs (tract released its reference when
/// the last run ended); an error, never a copy, if it did not.
fn writable(t: &mut Arc<Tensor>) -> Result<&mut Tensor> {
    Arc::get_mut(t).ok_or_else(|| {
        Error::Inference("input tensor is still shared with tract after a run".into())
    })
}

/// Runs `f` on the f32 elements of `t`.
fn with_slice_mut<R>(t: &mut Tensor, f: impl FnOnce(&mut [f32]) -> R) -> Result<R> {
    let mut view = t
        .try_as_plain_ram_mut()
        .map_err(|e| Error::Inference(e.to_string()))?;
    let s = view
        .as_slice_mut::<f32>()
        .map_err(|e| Error::Inference(e.to_string()))?;
    Ok(f(s))
}

fn as_slice(t: &Tensor) -> Result<&[f32]> {
    t.try_as_plain_ram()
        .and_then(|v| v.as_slice::<f32>())
        .map_err(|e| Error::Inference(e.to_string()))
}

impl Runtime {
    /// Loads the model, validates its contract, fixes shapes for `rig`, optimizes, reserves
    /// and prefaults memory, precomputes the calibration, and warms up.
    pub fn new(source: &ModelSource, rig: &Rig, config: RuntimeConfig) -> Result<Runtime> {
        let t0 = Instant::now();
        rig.validate()?;
        check_threads(config.threads, &config.pin)?;
        if config.past_sweeps > MAX_PAST_SWEEPS {
            return Err(Error::InvalidArgument(format!(
                "past_sweeps {} is above {MAX_PAST_SWEEPS}",
                config.past_sweeps
            )));
        }
        let ((net_name, net_bytes), (mlp_name, mlp_bytes)) = source.read()?;
        let network = Arc::new(Network::decode(&net_name, &net_bytes)?);
        drop(net_bytes);
        let contract = network.contract.clone();
        if let ModelSource::Embedded(p) = source {
            if *p != contract.precision {
                return Err(Error::Contract {
                    path: net_name,
                    what: format!(
                        "expected a {} model, metadata says {}",
                        p.name(),
                        contract.precision.name()
                    ),
                });
            }
        }
        let v = rig.len();
        let grid = PatchGrid::new(contract.width, contract.height, contract.patch)
            .map_err(|e| Error::Shape(e.to_string()))?;
        let erpe_mlp = ErpeMlp::load(&mlp_name, &mlp_bytes, &contract, v)?;
        let anchors = AnchorConfig {
            count: contract.anchors,
            min_depth: config.anchor_min_depth,
            max_depth: config.anchor_max_depth,
            depth: match contract.depth_quantity {
                crate::model::DepthQuantity::Z => crate::anchors::AnchorDepth::Z,
                crate::model::DepthQuantity::Range => crate::anchors::AnchorDepth::Range,
            },
        };
        let preparer = Arc::new(CalibrationPreparer {
            layout: rig.clone(),
            grid,
            anchors,
            erpe_mlp,
            network: network.clone(),
            mode: config.erpe_mode,
            plan: crate::model::PlanOptions {
                fused_attention: config.fused_attention,
                fused_prior: config.fused_prior,
                fused_conv: config.fused_conv,
                fused_linear: config.fused_linear,
                int8_scores: config.int8_scores,
                bf16_attention: config.bf16_attention,
            },
            generation: AtomicU64::new(0),
            ring: contract.ring_order,
        });
        let calib = preparer.prepare(rig)?;
        let engine = match config.erpe_mode {
            ErpeMode::Input => Some(network.plan_with(v, None, &preparer.plan)?),
            ErpeMode::Baked => None,
        };
        let (h, w, a) = (
            contract.height as usize,
            contract.width as usize,
            contract.anchors,
        );
        let resamplers = rig
            .cameras
            .iter()
            .map(|c| ImageResampler::new(c.width, c.height, contract.width, contract.height))
            .collect();
        let upsamplers = if config.native_output {
            rig.cameras
                .iter()
                .map(|c| MapResampler::new(contract.width, contract.height, c.width, c.height))
                .collect()
        } else {
            Vec::new()
        };
        let (pool_reserved, pool_locked) = if config.pool_bytes > 0 && alloc::installed() {
            let r = alloc::reserve_pool(config.pool_bytes, config.lock_memory)
                .map_err(|e| Error::InvalidArgument(e.to_string()))?;
            (r.reserved, r.locked)
        } else {
            (0, false)
        };
        let info = RuntimeInfo {
            model: net_name,
            precision: contract.precision,
            cameras: v,
            input_width: contract.width,
            input_height: contract.height,
            anchors: a,
            threads: config.threads,
            erpe_mode: config.erpe_mode,
            pool_reserved,
            pool_locked,
            fused_attention_nodes: 0,
            fused_prior_nodes: 0,
            fused_sample_nodes: 0,
            fused_anchor_bias_nodes: 0,
            fused_depth_to_space_nodes: 0,
            fused_map_chain_nodes: 0,
            standalone_layer_norm_nodes: 0,
            fused_conv_nodes: 0,
            fused_up_stages: 0,
            fused_linear_nodes: 0,
            int8_linears: 0,
            int8_convs: 0,
            int8_kernel: "none",
            int8_narrow_linears: 0,
            int8_attention_nodes: 0,
            int8_scores_kernel: "none",
            bf16_attention_nodes: 0,
            bf16_attention_kernel: "none",
            fused_layer_norm_nodes: 0,
            grouped_linear_layers: 0,
            kernel_path: cpu::KernelPath::detect(),
            pin: config.pin.clone(),
            prepare_ms: 0.0,
            streaming: contract.streaming,
            camera_mask: contract.camera_mask,
            anchor_age: contract.anchor_age,
            // Cached tokens (the previous output, held) + the zero tokens of a reset +
            // past_fourier + past_motion + past_valid, f32.
            past_bytes: if contract.streaming {
                4 * (2 * v * contract.tokens() * contract.channels
                    + v * contract.tokens() * contract.fourier_dim
                    + 4
                    + v)
            } else {
                0
            },
            past_sweeps: if contract.streaming {
                config.past_sweeps
            } else {
                0
            },
            past_sweep_bytes: if contract.streaming && config.past_sweeps > 0 {
                sweeps::PastSweeps::bytes(config.past_sweeps)
            } else {
                0
            },
            alternate_anchors: contract.streaming && config.alternate_anchors,
        };
        let workers = Workers::start(
            config.threads,
            config.spin,
            worker_setup(config.pin.clone()),
        )
        .map_err(|e| Error::InvalidArgument(e.to_string()))?;
        let updater = CalibrationUpdater {
            preparer,
            pending: Arc::new(ArrayQueue::new(1)),
            retired: Arc::new(ArrayQueue::new(4)),
        };
        let stream = if contract.streaming {
            Some(stream::StreamState::new(
                v,
                contract.tokens(),
                contract.channels,
                contract.fourier_dim,
            )?)
        } else {
            None
        };
        let camera_valid = if contract.camera_mask {
            Some(zeros(&[v])?)
        } else {
            None
        };
        let anchor_age = if contract.anchor_age {
            Some(zeros(&[v, a])?)
        } else {
            None
        };
        let sweeps = (info.past_sweeps > 0).then(|| sweeps::PastSweeps::new(info.past_sweeps));
        let mut rt = Runtime {
            stream,
            sweeps,
            contract,
            info,
            engine,
            calib,
            updater,
            images: zeros(&[v, 3, h, w])?,
            anchors: zeros(&[v, a, 3])?,
            mask: zeros(&[v, a])?,
            camera_valid,
            anchor_age,
            resamplers,
            upsamplers,
            sequence: 0,
            thread_ready: false,
            workers,
            frozen: Default::default(),
            last_status: Default::default(),
            last_decision: None,
            config,
        };
        rt.warm_up()?;
        if let (Some(p), _) | (None, Some(p)) = (&rt.calib.baked, &rt.engine) {
            rt.info.fused_attention_nodes = p.fused_attention;
            rt.info.fused_prior_nodes = p.fused_prior;
            rt.info.fused_sample_nodes = p.fused_tent_sample;
            rt.info.fused_anchor_bias_nodes = p.fused_anchor_bias;
            rt.info.fused_depth_to_space_nodes = p.fused_depth_to_space;
            rt.info.fused_map_chain_nodes = p.fused_map_chains;
            rt.info.standalone_layer_norm_nodes = p.fused_standalone_norms;
            rt.info.fused_conv_nodes = p.fused_conv;
            rt.info.fused_up_stages = p.fused_up_stages;
            rt.info.fused_linear_nodes = p.fused_linear;
            rt.info.fused_layer_norm_nodes = p.fused_layer_norm;
            rt.info.grouped_linear_layers = p.grouped_linear;
            rt.info.int8_linears = p.int8_linears;
            rt.info.int8_narrow_linears = p.int8_narrow_linears;
            rt.info.int8_convs = p.int8_convs;
            if p.int8_linears > 0 {
                rt.info.int8_kernel = crate::kernels::linear_int8::Int8Path::detect().name();
            }
            rt.info.int8_attention_nodes = p.int8_attention;
            if p.int8_attention > 0 {
                rt.info.int8_scores_kernel = crate::kernels::attention::int8_scores_kernel();
            }
            rt.info.bf16_attention_nodes = p.bf16_attention;
            if p.bf16_attention > 0 {
                rt.info.bf16_attention_kernel = crate::kernels::attention::bf16_kernel();
            }
        }
        rt.info.prepare_ms = t0.elapsed().as_secs_f64() * 1e3;
        Ok(rt)
    }

    fn warm_up(&mut self) -> Result<()> {
        if self.config.warmup_frames == 0 {
            return Ok(());
        }
        let rig = self.calib.rig.clone();
        let bufs: Vec<Vec<u8>> = rig
            .cameras
            .iter()
            .map(|c| vec![96u8; (c.width * c.height * 3) as usize])
            .collect();
        let cams: Vec<CameraImage<'_>> = rig
            .cameras
            .iter()
            .zip(&bufs)
            .map(|(c, b)| CameraImage::rgb(b, c.width, c.height))
            .collect();
        let lidar = [5.0f32, 0.0, 1.0, 10.0, -3.0, 1.0];
        let frame = FrameView {
            cameras: &cams,
            lidar: &lidar,
            lidar_stride: 3,
            timestamp_us: 0,
            ego_pose: None,
        };
        let n = self.output_len();
        let mut depth = vec![0f32; n];
        let mut conf = vec![0f32; n];
        let mut native = vec![0f32; self.native_output_len()];
        for _ in 0..self.config.warmup_frames {
            let out = DepthOut {
                depth: &mut depth,
                confidence: Some(&mut conf),
                native_depth: if native.is_empty() {
                    None
                } else {
                    Some(&mut native)
                },
            };
            self.infer(&frame, out)?;
        }
        self.sequence = 0;
        self.last_decision = None;
        if let Some(s) = &mut self.stream {
            s.clear();
        }
        if let Some(s) = &mut self.sweeps {
            s.clear();
        }
        Ok(())
    }

    pub fn info(&self) -> &RuntimeInfo {
        &self.info
    }

    pub fn contract(&self) -> &ModelContract {
        &self.contract
    }

    pub fn config(&self) -> &RuntimeConfig {
        &self.config
    }

    /// The calibration frames are currently inferred with.
    pub fn calibration(&self) -> &Calibration {
        &self.calib
    }

    /// Elements of `DepthOut::depth` (and `confidence`): V·H·W.
    pub fn output_len(&self) -> usize {
        self.calib.rig.len() * (self.contract.width * self.contract.height) as usize
    }

    /// Elements of `DepthOut::native_depth`: Σ native W·H (0 without `native_output`).
    pub fn native_output_len(&self) -> usize {
        self.upsamplers.iter().map(MapResampler::output_len).sum()
    }

    /// A handle to prepare calibrations on another thread (hot swap).
    pub fn calibration_updater(&self) -> CalibrationUpdater {
        self.updater.clone()
    }

    /// Prepares `rig` on this thread and applies it before the next frame.
    pub fn set_calibration(&mut self, rig: &Rig) -> Result<u64> {
        let g = self.updater.submit(rig)?;
        self.apply_pending();
        Ok(g)
    }

    fn apply_pending(&mut self) {
        if let Some(new) = self.updater.pending.pop() {
            let old = std::mem::replace(&mut self.calib, new);
            // Freed by the updater's next submit (or when the runtime drops), not here.
            if let Err(old) = self.updater.retired.push(old) {
                drop(old);
            }
        }
    }

    /// The network inputs of the last frame, as fed to tract (ring slot order): images
    /// [V,3,H,W], erpe [V,N,C], anchors [V,A,3], anchor_mask [V,A] and, for a streaming
    /// network, the four past inputs as the last frame had them, then `camera_valid` and
    /// `anchor_age` where the network takes them. For peers and tools that
    /// run the same ONNX file on the same inputs (it allocates the list).
    pub fn network_inputs(&self) -> Vec<(&'static str, Arc<Tensor>)> {
        let mut v = vec![
            ("images", self.images.clone()),
            ("erpe", self.calib.erpe.clone()),
            ("anchors", self.anchors.clone()),
            ("anchor_mask", self.mask.clone()),
        ];
        if let (Some(s), Some(d)) = (&self.stream, &self.last_decision) {
            let names = ["past_tokens", "past_fourier", "past_motion", "past_valid"];
            v.extend(names.into_iter().zip(s.inputs(d)));
        }
        if let Some(c) = &self.camera_valid {
            v.push(("camera_valid", c.clone()));
        }
        if let Some(g) = &self.anchor_age {
            v.push(("anchor_age", g.clone()));
        }
        v
    }

    /// Forgets the streaming network's past: the next frame runs as a reset frame
    /// ([`StreamStatus::Requested`]). Nothing to do for a single-frame network.
    pub fn reset_stream(&mut self) {
        if let Some(s) = &mut self.stream {
            s.request_reset();
        }
    }

    /// The [`StreamStatus`] of the last frame inferred (`NotStreaming` for a single-frame
    /// network or before the first frame).
    pub fn last_stream_status(&self) -> StreamStatus {
        self.last_decision.map(|d| d.status).unwrap_or_default()
    }

    /// Frames per [`StreamStatus`] since start-up (all zero for a single-frame network).
    pub fn stream_counters(&self) -> StreamCounters {
        self.stream
            .as_ref()
            .map(|s| s.counters())
            .unwrap_or_default()
    }

    /// The network as decoded (for FLOP counts and re-planning).
    pub fn network(&self) -> &Arc<Network> {
        &self.updater.preparer.network
    }

    /// Profiles tract on the inputs of the last frame: time per node, averaged over `runs`
    /// runs, slowest first ([`crate::model::by_op`] sums them per operator kind). A
    /// diagnostic that allocates; call it outside the frame loop.
    pub fn profile_last_frame(&mut self, runs: usize) -> Result<Vec<crate::model::NodeProfile>> {
        let baked = self.calib.baked.is_some();
        let inputs: TVec<TValue> = self
            .network_inputs()
            .into_iter()
            .filter(|(name, _)| !(baked && *name == "erpe"))
            .map(|(_, t)| TValue::from_const(t))
            .collect();
        let workers = &self.workers;
        match (&mut self.calib.baked, &mut self.engine) {
            (Some(plan), _) | (None, Some(plan)) => {
                workers.enter(|| plan.profile_nodes(&inputs, runs))
            }
            (None, None) => Err(Error::Inference("no network plan".into())),
        }
    }

    /// Applies FTZ/DAZ and the optional pinning to the calling thread. `infer` does this on
    /// its first call; call it explicitly to choose the moment.
    pub fn prepare_inference_thread(&mut self) -> Result<()> {
        cpu::set_ftz_daz();
        if let Some(&core) = self.config.pin.first() {
            cpu::pin_current_thread(core)
                .map_err(|e| Error::InvalidArgument(format!("pinning to core {core}: {e}")))?;
        }
        self.thread_ready = true;
        Ok(())
    }

    fn check_outputs(&self, out: &DepthOut<'_>) -> Result<()> {
        let n = self.output_len();
        if out.depth.len() < n {
            return Err(Error::Capacity {
                what: "depth output",
                needed: n,
                got: out.depth.len(),
            });
        }
        if let Some(c) = &out.confidence {
            if c.len() < n {
                return Err(Error::Capacity {
                    what: "confidence output",
                    needed: n,
                    got: c.len(),
                });
            }
        }
        if let Some(nd) = &out.native_depth {
            if self.upsamplers.is_empty() {
                return Err(Error::InvalidArgument(
                    "native depth output was not enabled (RuntimeConfig::native_output)".into(),
                ));
            }
            let m = self.native_output_len();
            if nd.len() < m {
                return Err(Error::Capacity {
                    what: "native depth output",
                    needed: m,
                    got: nd.len(),
                });
            }
        }
        Ok(())
    }

    /// Each rig camera's status in the last frame inferred, or refused with
    /// [`Error::NoCameras`] (all `Ok` before the first).
    pub fn last_camera_status(&self) -> &[CameraStatus] {
        &self.last_status[..self.calib.rig.len()]
    }

    /// Turns one frame into depth. Validates everything before touching any state, so a
    /// rejected frame leaves the runtime as it was.
    pub fn infer(&mut self, frame: &FrameView<'_>, out: DepthOut<'_>) -> Result<FrameStats> {
        if !self.thread_ready {
            self.prepare_inference_thread()?;
        }
        self.apply_pending();
        frame.validate(&self.calib.rig)?;
        self.check_outputs(&out)?;
        let faults0 = if self.config.measure_faults {
            alloc::thread_minor_faults()
        } else {
            0
        };
        let counters0 = alloc::thread_counters();
        let workers0 = self.workers.tallies();
        let cpu0 = self.workers.cpu_ns();
        let t0 = Instant::now();
        let (h, w) = (self.contract.height as usize, self.contract.width as usize);
        let plane = h * w;
        let mut stats = FrameStats {
            timestamp_us: frame.timestamp_us,
            calibration_generation: self.calib.generation,
            ..Default::default()
        };

        // Which cameras take part: missing ones never; frozen ones when masked. The
        // tracker is committed only when the frame succeeds.
        let mut frozen = self.frozen;
        let mut status = [stats::CameraStatus::Ok; crate::calib::MAX_CAMERAS];
        for (cam, img) in frame.cameras.iter().enumerate() {
            status[cam] = if img.is_missing() {
                frozen.reset(cam);
                stats::CameraStatus::Missing
            } else if self.config.frozen_after > 0
                && frozen.update(cam, frozen::signature(img)) >= self.config.frozen_after
            {
                if self.config.mask_frozen {
                    stats::CameraStatus::FrozenMasked
                } else {
                    stats::CameraStatus::Frozen
                }
            } else {
                stats::CameraStatus::Ok
            };
        }
        let v = frame.cameras.len();
        if status[..v].iter().all(|s| s.masked()) {
            // Nothing is written and the tracker stays as it was, but the statuses say why
            // (every camera missing, or frozen and masked).
            self.last_status = status;
            return Err(Error::NoCameras);
        }
        stats.camera_status = status;
        stats.cameras_masked = status[..v].iter().filter(|s| s.masked()).count() as u32;

        // Preprocess: resize + normalize each camera into its ring slot.
        let images = writable(&mut self.images)?;
        let (mean, std) = (self.contract.mean, self.contract.std);
        // Camera `cam` goes to ring slot `slot_of[cam]`; the cameras are the tasks of the
        // worker pool.
        let mut slot_of = [0usize; crate::calib::MAX_CAMERAS];
        for (slot, &cam) in self.calib.order.iter().enumerate() {
            slot_of[cam] = slot;
        }
        let v = self.resamplers.len();
        let resamplers = &mut self.resamplers;
        let workers = &self.workers;
        with_slice_mut(images, |dst| {
            workers.enter(|| {
                par_pairs_mut(resamplers, dst, 3 * plane, &slot_of[..v], &|cam, r, out| {
                    if status[cam].masked() {
                        // Blank to the network: the normalized mean colour.
                        out.fill(0.0);
                    } else {
                        r.run(&frame.cameras[cam], mean, std, out)
                    }
                })
            })
        })?
        .map_err(|e| Error::Inference(format!("preprocess: {e}")))?;
        let t1 = Instant::now();
        let cpu1 = self.workers.cpu_ns();

        // Anchors: subsample an oversized sweep evenly (a longer stride over the same
        // buffer: deterministic, no copy), project, select, write the tensors.
        let n_points = frame.lidar.len() / frame.lidar_stride;
        let cap = self.config.max_lidar_points.max(1);
        let k = n_points.div_ceil(cap).max(1);
        let used = n_points / k;
        stats.lidar_dropped = (n_points - used) as u32;
        let cloud = PointCloud {
            data: &frame.lidar[..used * k * frame.lidar_stride],
            stride: frame.lidar_stride * k,
        };
        let mut present = [true; crate::calib::MAX_CAMERAS];
        for (slot, &cam) in self.calib.order.iter().enumerate() {
            present[slot] = !status[cam].masked();
        }
        if let Some(c) = &mut self.camera_valid {
            with_slice_mut(writable(c)?, |cv| {
                cv.iter_mut()
                    .zip(&present)
                    .for_each(|(x, p)| *x = if *p { 1.0 } else { 0.0 })
            })?;
        }
        // The streaming network's past: used, or a reset (and why).
        let decision = match &mut self.stream {
            Some(s) => {
                let limits = StreamLimits {
                    enabled: self.config.temporal,
                    max_gap_us: self.config.stream_max_gap_us,
                    max_speed: self.config.stream_max_speed,
                    max_turn_rate: self.config.stream_max_turn_rate,
                    alternate_anchors: self.config.alternate_anchors,
                };
                Some(s.prepare(
                    &limits,
                    frame.ego_pose.as_ref(),
                    frame.timestamp_us,
                    self.calib.generation,
                    &present[..v],
                    &self.calib.rays,
                    self.contract.tokens(),
                )?)
            }
            None => None,
        };
        self.calib
            .projector
            .set_phase(decision.as_ref().map_or(0, |d| d.anchor_phase));
        self.calib
            .projector
            .project_into(cloud, BeamFilter::All, &present);
        // Past sweeps fill in the anchors of cameras the sweep leaves short.
        if let (Some(sw), Some(d), Some(now)) = (&mut self.sweeps, &decision, &frame.ego_pose) {
            let mut short = [false; crate::calib::MAX_CAMERAS];
            if d.status.used_past()
                && sw.len() > 0
                && self
                    .calib
                    .projector
                    .short_cameras(&present[..v], &mut short)
            {
                let proj = &mut self.calib.projector;
                // A sweep older than the longest gap the past may span is not used.
                let max_age = self.config.stream_max_gap_us;
                sw.for_each_moved(now, frame.timestamp_us, max_age, |past, age, seconds| {
                    proj.offer_past(past, age, seconds, &short[..v])
                });
                proj.finish_with_past();
            }
        }
        let set = self.calib.projector.anchors();
        stats.anchors = set.stats;
        stats.anchor_phase = self.calib.projector.phase();
        let count = self.contract.anchors;
        let (anchors, mask) = (writable(&mut self.anchors)?, writable(&mut self.mask)?);
        with_slice_mut(anchors, |a| {
            with_slice_mut(mask, |m| set.write_tensors(count, a, m))
        })??;
        if let Some(g) = &mut self.anchor_age {
            with_slice_mut(writable(g)?, |g| set.write_ages(count, g))?;
        }
        let t2 = Instant::now();
        let cpu2 = self.workers.cpu_ns();

        let past = match (&self.stream, &decision) {
            (Some(s), Some(d)) => Some(s.inputs(d).map(TValue::from_const)),
            _ => None,
        };

        // Inference.
        let (img, anc, msk) = (
            TValue::from_const(self.images.clone()),
            TValue::from_const(self.anchors.clone()),
            TValue::from_const(self.mask.clone()),
        );
        let cam_valid = self.camera_valid.clone().map(TValue::from_const);
        let ages = self.anchor_age.clone().map(TValue::from_const);
        let workers = &self.workers;
        let erpe = match self.calib.baked {
            Some(_) => None,
            None => Some(TValue::from_const(self.calib.erpe.clone())),
        };
        let mut outputs = match (&mut self.calib.baked, &mut self.engine) {
            (Some(plan), _) | (None, Some(plan)) => workers.enter(|| {
                alloc::tract_scope(|| {
                    // Built here: a streaming network's eight inputs outgrow the inline
                    // TVec, and that allocation is tract's API, counted as tract's.
                    let mut inputs: TVec<TValue> = tvec![img];
                    inputs.extend(erpe);
                    inputs.push(anc);
                    inputs.push(msk);
                    if let Some(p) = past {
                        inputs.extend(p);
                    }
                    inputs.extend(cam_valid);
                    inputs.extend(ages);
                    plan.state.run(inputs)
                })
            }),
            (None, None) => return Err(Error::Inference("no network plan".into())),
        }
        .map_err(|e| Error::Inference(format!("{e:#}")))?;
        let tokens = if self.stream.is_some() {
            outputs.pop().map(TValue::into_arc_tensor)
        } else {
            None
        };
        let t3 = Instant::now();
        let cpu3 = self.workers.cpu_ns();

        // Postprocess: slot order back to rig order, optional native-size depth.
        let depth = as_slice(&outputs[0])?;
        let conf = as_slice(&outputs[1])?;
        if depth.len() != self.calib.rig.len() * plane || conf.len() != depth.len() {
            return Err(Error::Inference(format!(
                "network returned {} depth values, expected {}",
                depth.len(),
                self.calib.rig.len() * plane
            )));
        }
        let DepthOut {
            depth: out_depth,
            confidence: mut out_conf,
            native_depth,
        } = out;
        let mut native = native_depth;
        let mut native_off = 0;
        let mut native_offsets = [0usize; crate::calib::MAX_CAMERAS + 1];
        for (cam, up) in self.upsamplers.iter().enumerate() {
            native_offsets[cam] = native_off;
            native_off += up.output_len();
        }
        for (slot, &cam) in self.calib.order.iter().enumerate() {
            let dst = &mut out_depth[cam * plane..(cam + 1) * plane];
            if status[cam].masked() {
                // No depth for a camera that was not seen: NaN, confidence 0.
                dst.fill(f32::NAN);
                if let Some(c) = out_conf.as_deref_mut() {
                    c[cam * plane..(cam + 1) * plane].fill(0.0);
                }
                if let Some(nd) = native.as_deref_mut() {
                    let o = native_offsets[cam];
                    nd[o..o + self.upsamplers[cam].output_len()].fill(f32::NAN);
                }
                continue;
            }
            let src = &depth[slot * plane..(slot + 1) * plane];
            dst.copy_from_slice(src);
            // The camera's quantity (z, or range for a fisheye); NaN where a pixel has no
            // ray or no value in it.
            let factors = self.calib.depth_factors[cam].as_deref();
            if let Some(f) = factors {
                dst.iter_mut().zip(f).for_each(|(d, f)| *d *= *f);
            }
            if let Some(c) = out_conf.as_deref_mut() {
                let c = &mut c[cam * plane..(cam + 1) * plane];
                c.copy_from_slice(&conf[slot * plane..(slot + 1) * plane]);
                if let Some(f) = factors {
                    c.iter_mut()
                        .zip(f)
                        .filter(|(_, f)| f.is_nan())
                        .for_each(|(c, _)| *c = 0.0);
                }
            }
            if let Some(nd) = native.as_deref_mut() {
                let up = &mut self.upsamplers[cam];
                let o = native_offsets[cam];
                up.run(dst, &mut nd[o..o + up.output_len()]);
            }
        }
        drop(outputs);
        let t4 = Instant::now();

        self.sequence += 1;
        self.frozen = frozen;
        self.last_status = status;
        if let (Some(s), Some(d)) = (&mut self.stream, decision) {
            s.commit(d, tokens);
            stats.stream = d.status;
            if let Some(sw) = &mut self.sweeps {
                sw.commit(d.status.used_past(), d.pose(), frame.timestamp_us, cloud);
            }
        }
        self.last_decision = decision;
        stats.sequence = self.sequence;
        stats.preprocess_ns = (t1 - t0).as_nanos() as u64;
        stats.anchors_ns = (t2 - t1).as_nanos() as u64;
        stats.inference_ns = (t3 - t2).as_nanos() as u64;
        stats.postprocess_ns = (t4 - t3).as_nanos() as u64;
        stats.total_ns = (t4 - t0).as_nanos() as u64;
        let cpu4 = self.workers.cpu_ns();
        stats.cpu = stats::StageTimes {
            preprocess_ns: cpu1.saturating_sub(cpu0),
            anchors_ns: cpu2.saturating_sub(cpu1),
            inference_ns: cpu3.saturating_sub(cpu2),
            postprocess_ns: cpu4.saturating_sub(cpu3),
            total_ns: cpu4.saturating_sub(cpu0),
        };
        // The workers publish their tallies after each job, all done by now.
        let workers1 = self.workers.tallies();
        let w = workers1.0.since(&workers0.0);
        stats.allocations = alloc::thread_counters().since(&counters0);
        stats.allocations.own += w.own;
        stats.allocations.tract += w.tract;
        stats.allocations.system += w.system;
        if self.config.measure_faults {
            stats.minor_faults = alloc::thread_minor_faults() - faults0 + (workers1.1 - workers0.1);
        }
        Ok(stats)
    }
}
