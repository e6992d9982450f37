use std::path::PathBuf;

use clap::Args;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use nexo::eval::{evaluate, Caps, EvalOptions, Prompt, StreamOptions};
use nexo::ModelSource;

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Dataset folder: `nexo synth` output (manifest.json) or nuScenes format (samples/,
    /// v1.0-*/).
    #[arg(long, required_unless_present = "mcap", conflicts_with = "mcap")]
    pub data: Option<PathBuf>,
    /// A ROS 2 recording with ground-truth depth on `/<ns>/depth/ground_truth` (32FC1;
    /// `nexo synth --format mcap` writes them), read as `nexo infer --mcap` reads it.
    #[arg(long)]
    pub mcap: Option<PathBuf>,
    /// `f32` or `int8` (the embedded models) or a network ONNX file (erpe_mlp.onnx beside
    /// it). Default: the embedded model of --precision.
    #[arg(long)]
    pub model: Option<String>,
    /// Precision of the embedded model when --model is not given.
    #[arg(long, default_value = "f32", value_parser = ["f32", "int8"])]
    pub precision: String,
    /// A second model evaluated side by side (same forms as --model).
    #[arg(long)]
    pub compare: Option<String>,
    /// Sparse depth given to the runtime: lidar32 (the whole sweep), lidar16, lidar8, lidar4
    /// (beam subsets), sector90 (a 90° sector blocked), none (no LiDAR), alternate (the whole
    /// sweep on even frames, none on odd ones), random0.1, random1 (that percentage of each
    /// camera's pixels, drawn among those with ground truth).
    #[arg(long, default_value = "lidar32")]
    pub prompt: String,
    /// Ground truth at or below this (metres) is ignored; predictions are clamped to it.
    #[arg(long, default_value_t = 0.1)]
    pub min_depth: f32,
    /// Ground truth beyond this (metres) is ignored; predictions are clamped to it.
    #[arg(long, default_value_t = 80.0)]
    pub max_depth: f32,
    /// Evaluate only the first N frames.
    #[arg(long)]
    pub frames: Option<usize>,
    /// Print one JSON object instead of Markdown tables.
    #[arg(long)]
    pub json: bool,
    /// Write colour-mapped depth, ground-truth and error PNGs per camera here.
    #[arg(long)]
    pub vis: Option<PathBuf>,
    /// Write the fused predicted point cloud of each frame here (PLY, coloured).
    #[arg(long)]
    pub ply: Option<PathBuf>,
    /// Intra-op threads of each runtime.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Seed of the random prompts (and of the dropped cameras).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also run the model with K cameras per frame marked missing (seeded) and report its
    /// accuracy on the cameras that remain beside the full rig's on the same cameras.
    #[arg(long, default_value_t = 0)]
    pub drop_cameras: usize,
    /// A streaming network runs every frame as a reset frame (the same network without
    /// its past), for --model.
    #[arg(long)]
    pub no_temporal: bool,
    /// The same for --compare: `--model M --compare M --compare-no-temporal` scores a
    /// streaming network with and without its past in one run.
    #[arg(long, requires = "compare")]
    pub compare_no_temporal: bool,
    /// Past LiDAR sweeps a streaming network keeps to fill in the anchors a sparse sweep
    /// leaves out (0 = none), for --model.
    #[arg(long, default_value_t = nexo::runtime::PAST_SWEEPS_DEFAULT)]
    pub past_sweeps: usize,
    /// The same for --compare.
    #[arg(long, requires = "compare", default_value_t = nexo::runtime::PAST_SWEEPS_DEFAULT)]
    pub compare_past_sweeps: usize,
    /// A streaming network alternates the anchor selection between frames that use the
    /// past (`RuntimeConfig::alternate_anchors`), for --model.
    #[arg(long)]
    pub alternate_anchors: bool,
    /// The same for --compare.
    #[arg(long, requires = "compare")]
    pub compare_alternate_anchors: bool,
}

pub fn run(a: EvalArgs) -> Result<(), String> {
    let caps = Caps::new(a.min_depth, a.max_depth)?;
    let data = a
        .data
        .clone()
        .or_else(|| a.mcap.clone())
        .ok_or("--data or --mcap is required")?;
    if a.mcap.as_ref().is_some_and(|m| !m.exists()) {
        return Err(format!("--mcap {}: no such file", data.display()));
    }
    let prompt = Prompt::parse(&a.prompt).map_err(|e| format!("--prompt: {e}"))?;
    let model = ModelSource::parse(a.model.as_deref().unwrap_or(&a.precision));
    let compare = a.compare.as_deref().map(ModelSource::parse);
    let opts = EvalOptions {
        caps,
        prompt,
        frames: a.frames,
        vis: a.vis.clone(),
        ply: a.ply.clone(),
        threads: a.threads,
        seed: a.seed,
        drop_cameras: a.drop_cameras,
        stream: StreamOptions {
            temporal: !a.no_temporal,
            past_sweeps: a.past_sweeps,
            alternate_anchors: a.alternate_anchors,
        },
        compare_stream: StreamOptions {
            temporal: !a.compare_no_temporal,
            past_sweeps: a.compare_past_sweeps,
            alternate_anchors: a.compare_alternate_anchors,
        },
        ..Default::default()
    };
    eprintln!(
        "evaluating {}{} on {} (prompt {}) ...",
        model.describe(),
        compare
            .as_ref()
            .map(|c| format!(" and {}", c.describe()))
            .unwrap_or_default(),
        data.display(),
        prompt.name()
    );
    let bar = ProgressBar::with_draw_target(None, ProgressDrawTarget::stderr());
    bar.set_style(
        ProgressStyle::with_template("eval [{bar:40}] {pos}/{len} frames ({per_sec}, eta {eta})")
            .map_err(|e| e.to_string())?
            .progress_chars("=> "),
    );
    let t0 = std::time::Instant::now();
    let report = evaluate(
        &data,
        &model,
        compare.as_ref(),
        &opts,
        &mut |done, total| {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
        },
    )
    .map_err(|e| e.to_string())?;
    bar.finish_and_clear();
    for s in &report.skipped {
        eprintln!("skipped {}: {}", s.frame, s.reason);
    }
    eprintln!(
        "{} frames in {:.1} s",
        report.frames,
        t0.elapsed().as_secs_f64()
    );
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&report.to_json()).map_err(|e| e.to_string())?
        );
    } else {
        print!("{}", report.to_markdown());
    }
    Ok(())
}
