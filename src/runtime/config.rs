use super::calibration::ErpeMode;
use crate::anchors::AnchorConfig;

/// Runtime settings. `Default` is what `nexo infer` uses.
#[derive(Debug, Clone, PartialEq)]
pub struct RuntimeConfig {
    /// Threads that run a frame: the inference thread (the caller of `infer`) and
    /// `threads − 1` workers created at start-up, which nexo's operators split their work
    /// across. 1 ..= the cores this process may run on; depth is bitwise identical whatever
    /// the count.
    pub threads: usize,
    /// Cores to pin the frame's threads to: entry t pins thread t (0 = the inference thread,
    /// the one that runs the first frame); threads past the end of the list are not pinned.
    /// Every entry must be a core this process may run on, and appear once.
    pub pin: Vec<usize>,
    /// How long an idle worker spins for the next job of a frame before it parks (see
    /// `kernels::workers`). Overridable with `NEXO_SPIN_US`.
    pub spin: std::time::Duration,
    pub erpe_mode: ErpeMode,
    /// Bytes of prefaulted pool memory to reserve for the frame loop (0 = none, use the
    /// system allocator; page faults and memory syscalls then happen per frame).
    pub pool_bytes: usize,
    /// `mlock` the pool (needs CAP_IPC_LOCK or a large RLIMIT_MEMLOCK; failure is reported,
    /// not fatal).
    pub lock_memory: bool,
    /// Frames run at start-up on a blank frame, so that lazy allocations inside tract
    /// happen before the first real frame.
    pub warmup_frames: usize,
    /// Depth range of LiDAR points accepted as anchors (metres); the count comes from the
    /// model's contract.
    pub anchor_min_depth: f32,
    pub anchor_max_depth: f32,
    /// LiDAR points beyond this are subsampled (every k-th point) and counted.
    pub max_lidar_points: usize,
    /// Prepare the resamplers for native-size depth output.
    pub native_output: bool,
    /// Measure minor page faults per frame (one getrusage call per frame).
    pub measure_faults: bool,
    /// Run attention with nexo's fused operator instead of tract's
    /// MatMul → Softmax → MatMul (see `docs/performance.md`). The default can be overridden
    /// with the environment variable `NEXO_FUSED_ATTENTION=0|1`, so that one binary can be
    /// measured both ways.
    pub fused_attention: bool,
    /// Run the depth head's anchor prior as nexo's fused operator instead of tract's
    /// `[V, Q, A]` subgraph (see `docs/performance.md`); checked against that subgraph at load
    /// time. Overridable with `NEXO_FUSED_PRIOR=0|1`.
    pub fused_prior: bool,
    /// Run 1×1 convolutions with their bias as nexo's operator instead of tract's
    /// move → pack → matmul → move → add, and overlapping-window convolutions (`stem2`) as
    /// an unfold into plain memory and the same kernel instead of tract's Im2col + matmul
    /// (see `docs/performance.md`). Overridable with `NEXO_FUSED_CONV=0|1`.
    pub fused_conv: bool,
    /// Run the network's constant-weight matrix products, with their bias, scale, GELU,
    /// residual add and the layer norm before them, as nexo's operator instead of tract's
    /// pack → matmul and separate element-wise passes (see `docs/performance.md`; bitwise
    /// equal to tract's graph). Overridable with `NEXO_FUSED_LINEAR=0|1`.
    pub fused_linear: bool,
    /// In an int8 network (whose products run as `NexoLinear`), form the attention's scores
    /// `Q·Kᵀ` as integer sums (8-bit queries, 7-bit smoothed keys; the softmax and `P·V`
    /// stay f32) where the CPU has a SIMD integer kernel for them (see
    /// `docs/performance.md`). No effect on an f32 network. Overridable with
    /// `NEXO_INT8_SCORES=0|1`.
    pub int8_scores: bool,
    /// Whether every fused attention node takes bf16 products: Q, K, V and the
    /// probabilities rounded to bf16, `Q·Kᵀ` and `P·V` summed in f32 pairs by `vdpbf16ps`
    /// (the softmax stays f32), where the CPU has AVX-512 BF16 (see `docs/performance.md`);
    /// elsewhere nothing changes. `None`: by the network's precision, on for an int8
    /// network (in place of integer scores), off for an f32 one, which keeps f32 products
    /// end to end. Overridable with `NEXO_BF16_ATTENTION=0|1`.
    pub bf16_attention: Option<bool>,
    /// A camera whose image content repeats for this many consecutive frames is reported
    /// frozen (`FrameStats::camera_status`); 0 turns the check off. The check hashes a
    /// fixed sample of 4,096 pixels per image (a frozen camera repeats every byte; a live
    /// one changes its sensor noise everywhere).
    pub frozen_after: u32,
    /// Whether a frozen camera is also masked like a missing one (blank image, no anchors,
    /// NaN depth); otherwise it is only reported.
    pub mask_frozen: bool,
    /// With a streaming network: use the previous frame (off: every frame runs as a reset
    /// frame, the same network without its past — `--no-temporal`).
    pub temporal: bool,
    /// The longest gap between two frames across which the past is still used (µs).
    pub stream_max_gap_us: u64,
    /// Ego motion faster than this since the previous frame (m/s, rad/s) is not physical:
    /// the frame runs as a reset frame ([`super::StreamStatus::Motion`]).
    pub stream_max_speed: f64,
    pub stream_max_turn_rate: f64,
    /// With a streaming network: past LiDAR sweeps kept (0 ..= `MAX_PAST_SWEEPS`) to fill
    /// in anchors a sparse sweep leaves out, moved into the current ego frame with the
    /// poses; used only on frames that use the past (`runtime::sweeps` says how).
    pub past_sweeps: usize,
    /// With a streaming network: frames that use the past alternate the anchor
    /// selection's phase (`anchors`, "Selection"), so that where a sweep fills more than
    /// twice the anchor count's cells, the cached tokens of the previous frame carry cells
    /// the current anchors skip. Reset frames, and every frame with this off, take phase
    /// 0, the anchors of a single-frame network. Off by default: measured, the shipped
    /// streaming network gains nothing from it and its depth is less steady from frame
    /// to frame (README, "Alternating anchors").
    pub alternate_anchors: bool,
}

/// The built-in default of [`RuntimeConfig::past_sweeps`].
pub const PAST_SWEEPS_DEFAULT: usize = 1;

/// The built-in default of [`RuntimeConfig::alternate_anchors`].
pub const ALTERNATE_ANCHORS_DEFAULT: bool = false;

/// The built-in default of [`RuntimeConfig::fused_attention`].
pub(crate) const FUSED_ATTENTION_DEFAULT: bool = true;

fn fused_attention_default() -> bool {
    env_switch("NEXO_FUSED_ATTENTION", FUSED_ATTENTION_DEFAULT)
}

/// The built-in default of [`RuntimeConfig::fused_prior`].
pub(crate) const FUSED_PRIOR_DEFAULT: bool = true;

/// The built-in default of [`RuntimeConfig::fused_conv`].
pub(crate) const FUSED_CONV_DEFAULT: bool = true;

/// The built-in default of [`RuntimeConfig::fused_linear`].
pub(crate) const FUSED_LINEAR_DEFAULT: bool = true;

/// The built-in default of [`RuntimeConfig::int8_scores`].
pub(crate) const INT8_SCORES_DEFAULT: bool = false;

/// An optional boolean that an environment variable can set.
fn env_option(name: &str) -> Option<bool> {
    match std::env::var(name).as_deref() {
        Ok("0") | Ok("false") | Ok("off") => Some(false),
        Ok("1") | Ok("true") | Ok("on") => Some(true),
        _ => None,
    }
}

/// A boolean default that an environment variable can override (so that one binary can
/// be measured both ways).
fn env_switch(name: &str, default: bool) -> bool {
    match std::env::var(name).as_deref() {
        Ok("0") | Ok("false") | Ok("off") => false,
        Ok("1") | Ok("true") | Ok("on") => true,
        _ => default,
    }
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        RuntimeConfig {
            threads: 1,
            pin: Vec::new(),
            spin: std::env::var("NEXO_SPIN_US")
                .ok()
                .and_then(|v| v.parse().ok())
                .map_or(
                    crate::kernels::workers::DEFAULT_SPIN,
                    std::time::Duration::from_micros,
                ),
            erpe_mode: ErpeMode::Input,
            pool_bytes: 1 << 30,
            lock_memory: false,
            warmup_frames: 2,
            anchor_min_depth: AnchorConfig::default().min_depth,
            anchor_max_depth: AnchorConfig::default().max_depth,
            max_lidar_points: 300_000,
            native_output: true,
            measure_faults: true,
            fused_attention: fused_attention_default(),
            fused_prior: env_switch("NEXO_FUSED_PRIOR", FUSED_PRIOR_DEFAULT),
            fused_conv: env_switch("NEXO_FUSED_CONV", FUSED_CONV_DEFAULT),
            fused_linear: env_switch("NEXO_FUSED_LINEAR", FUSED_LINEAR_DEFAULT),
            int8_scores: env_switch("NEXO_INT8_SCORES", INT8_SCORES_DEFAULT),
            bf16_attention: env_option("NEXO_BF16_ATTENTION"),
            frozen_after: 10,
            mask_frozen: false,
            temporal: true,
            stream_max_gap_us: 250_000,
            stream_max_speed: 70.0,
            stream_max_turn_rate: 2.0,
            past_sweeps: PAST_SWEEPS_DEFAULT,
            alternate_anchors: ALTERNATE_ANCHORS_DEFAULT,
        }
    }
}
