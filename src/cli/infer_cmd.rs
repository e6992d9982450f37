use std::path::PathBuf;

use clap::Args;
use hdrhistogram::Histogram;
use nexo::calib::resolve_rig;
use nexo::runtime::ErpeMode;
use nexo::synth::native::native_frames;
use nexo::{DepthOut, FrameView, ModelSource, Runtime, RuntimeConfig};

#[derive(Args, Debug)]
pub struct InferArgs {
    /// Shipped rig name (nuscenes, ddad, waymo5) or rig TOML file (synthetic frames; a
    /// recording brings its own rig).
    #[arg(long, default_value = "nuscenes")]
    pub rig: String,
    /// A ROS 2 recording (an MCAP file, or a rosbag2 bag folder holding one) to run instead
    /// of synthetic frames; depth goes to the recording given by --out.
    #[arg(long)]
    pub mcap: Option<PathBuf>,
    /// With --mcap: the frame the rig and LiDAR are resolved to through tf.
    #[arg(long, default_value = "base_link")]
    pub base_frame: String,
    /// With --mcap: the PointCloud2 topic (needed when there are several).
    #[arg(long)]
    pub lidar_topic: Option<String>,
    /// With --mcap: cameras by name or namespace (default: every image topic).
    #[arg(long, value_delimiter = ',')]
    pub cameras: Vec<String>,
    /// With --mcap: images further than this from a sweep are not part of its frame.
    #[arg(long, default_value_t = 60.0)]
    pub sync_ms: f64,
    /// With --mcap: first frame this many seconds after the recording's start.
    #[arg(long, default_value_t = 0.0)]
    pub start: f64,
    /// With --mcap: seconds of the recording to run (default: to the end).
    #[arg(long)]
    pub duration: Option<f64>,
    /// With --mcap: `auto` (per topic: image_rect* rectified, else raw), `raw` (K and the
    /// distortion model) or `rectified` (P, no distortion).
    #[arg(long, default_value = "auto", value_parser = ["auto", "raw", "rectified"])]
    pub images: String,
    /// With --mcap: write only nexo's topics, not the input messages.
    #[arg(long)]
    pub only_depth: bool,
    /// With --mcap: chunk compression of the output (`zstd`, `lz4`, `none`).
    #[arg(long, default_value = "zstd")]
    pub compression: String,
    /// With --mcap: depth (and confidence, camera_info) at `native` size — each source
    /// image's — or at the `network`'s (288x160 for the shipped models: 30x fewer bytes
    /// to write for 1600x900 cameras).
    #[arg(long, default_value = "native", value_parser = ["native", "network"])]
    pub depth_size: String,
    /// With --mcap: print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// `f32` or `int8` (the embedded models) or a path to a network ONNX file (its
    /// erpe_mlp.onnx beside it).
    #[arg(long, default_value = "f32")]
    pub model: String,
    /// Frames to run.
    #[arg(long, default_value_t = 20)]
    pub frames: usize,
    /// Distinct synthetic frames to render and cycle through.
    #[arg(long, default_value_t = 4)]
    pub distinct: usize,
    /// World seed of the synthetic frames.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Write colour-mapped depth PNGs (first distinct frames) here; with --mcap, the
    /// output recording.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Threads per frame (the inference thread and its workers).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// `input` (ERPE fed per frame) or `baked` (folded into the graph per calibration).
    #[arg(long, default_value = "input")]
    pub erpe: String,
    /// Cores to pin the frame's threads to, comma-separated (the first: the inference
    /// thread).
    #[arg(long, value_delimiter = ',')]
    pub pin: Vec<usize>,
    /// After the frames, print tract's time per operator kind (averaged over 3 runs).
    #[arg(long)]
    pub profile: bool,
}

pub fn parse_erpe(s: &str) -> Result<ErpeMode, String> {
    match s {
        "input" => Ok(ErpeMode::Input),
        "baked" => Ok(ErpeMode::Baked),
        _ => Err(format!("--erpe {s:?}: expected input or baked")),
    }
}

fn pct(h: &Histogram<u64>, q: f64) -> f64 {
    h.value_at_quantile(q) as f64 / 1e3
}

fn seconds_ns(what: &str, s: f64) -> Result<u64, String> {
    if !(s.is_finite() && s >= 0.0) {
        return Err(format!("{what} {s}: expected seconds ≥ 0"));
    }
    Ok((s * 1e9).round() as u64)
}

fn run_mcap(a: &InferArgs, input: &std::path::Path) -> Result<(), String> {
    let input = &nexo::recording::recording_file(input).map_err(|e| e.to_string())?;
    let output = a
        .out
        .as_deref()
        .ok_or("--mcap needs --out OUT.mcap (the output recording)")?;
    if output == input {
        return Err("--out must differ from --mcap".into());
    }
    let opts = nexo::recording::RecordingOptions {
        base_frame: a.base_frame.clone(),
        lidar_topic: a.lidar_topic.clone(),
        cameras: a.cameras.clone(),
        sync_ns: seconds_ns("--sync-ms", a.sync_ms / 1e3)?,
        start_ns: seconds_ns("--start", a.start)?,
        duration_ns: a
            .duration
            .map(|d| seconds_ns("--duration", d))
            .transpose()?,
        images: match a.images.as_str() {
            "raw" => nexo::recording::ImagesRule::Raw,
            "rectified" => nexo::recording::ImagesRule::Rectified,
            _ => nexo::recording::ImagesRule::Auto,
        },
        ground_truth: false,
    };
    super::recording_cmd::run(super::recording_cmd::McapJob {
        input,
        output,
        opts,
        model: &a.model,
        config: RuntimeConfig {
            threads: a.threads,
            erpe_mode: parse_erpe(&a.erpe)?,
            pin: a.pin.clone(),
            ..Default::default()
        },
        only_depth: a.only_depth,
        json: a.json,
        compression: nexo::recording::ChunkCompression::parse(&a.compression)?,
        network_size: a.depth_size == "network",
    })
}

pub fn run(a: InferArgs) -> Result<(), String> {
    if let Some(input) = a.mcap.clone() {
        return run_mcap(&a, &input);
    }
    let rig = resolve_rig(&a.rig).map_err(|e| e.to_string())?;
    let config = RuntimeConfig {
        threads: a.threads,
        erpe_mode: parse_erpe(&a.erpe)?,
        pin: a.pin.clone(),
        ..Default::default()
    };
    let source = ModelSource::parse(&a.model);
    eprintln!(
        "loading {} for {} cameras ...",
        source.describe(),
        rig.len()
    );
    let mut rt = Runtime::new(&source, &rig, config).map_err(|e| e.to_string())?;
    let info = rt.info().clone();
    let (w, h) = (info.input_width, info.input_height);
    eprintln!(
        "ready in {:.0} ms: {} {}x{}, {} anchors/camera, {} thread(s), ERPE {:?}, pool {} MiB",
        info.prepare_ms,
        info.precision.name(),
        w,
        h,
        info.anchors,
        info.threads,
        info.erpe_mode,
        info.pool_reserved >> 20
    );
    let distinct = a.distinct.clamp(1, a.frames.max(1));
    eprintln!("rendering {distinct} synthetic frame(s) ...");
    let frames = native_frames(&rig, a.seed, distinct, (w * 2, h * 2));
    let n = rt.output_len();
    let mut depth = vec![0f32; n];
    let mut conf = vec![0f32; n];
    let mut native = vec![0f32; rt.native_output_len()];
    let mut hist =
        Histogram::<u64>::new_with_bounds(1, 60_000_000, 3).map_err(|e| e.to_string())?;
    let mut allocs = 0u64;
    let mut stages = [0u64; 4];
    let mut faults = 0u64;
    if let Some(dir) = &a.out {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    for i in 0..a.frames {
        let f = &frames[i % frames.len()];
        let cams = nexo::runtime::rgb_views(&f.images, &rig, &[]);
        let view = FrameView {
            cameras: &cams,
            lidar: &f.lidar,
            lidar_stride: 5,
            timestamp_us: f.timestamp_us,
            ego_pose: Some(f.ego_pose),
        };
        let out = DepthOut {
            depth: &mut depth,
            confidence: Some(&mut conf),
            native_depth: Some(&mut native),
        };
        let st = rt.infer(&view, out).map_err(|e| e.to_string())?;
        hist.record(st.total_ns / 1000).map_err(|e| e.to_string())?;
        allocs += st.allocations.own;
        for (acc, ns) in stages.iter_mut().zip([
            st.preprocess_ns,
            st.anchors_ns,
            st.inference_ns,
            st.postprocess_ns,
        ]) {
            *acc += ns;
        }
        faults += st.minor_faults;
        if let Some(dir) = &a.out {
            if i < frames.len() {
                let plane = (w * h) as usize;
                let tiles: Vec<Vec<u8>> = (0..rig.len())
                    .map(|c| nexo::image::colorize_depth(&depth[c * plane..(c + 1) * plane], 80.0))
                    .collect();
                let refs: Vec<&[u8]> = tiles.iter().map(Vec::as_slice).collect();
                let (tw, th, rgb) = nexo::image::tile(&refs, w, h, rig.len());
                let p = dir.join(format!("depth_{i:03}.png"));
                nexo::image::write_png_rgb(&p, tw, th, &rgb)
                    .map_err(|e| format!("{}: {e}", p.display()))?;
                for (c, cam) in rig.cameras.iter().enumerate() {
                    let p = dir.join(format!("depth_{i:03}_{}.png", cam.name));
                    let rgb = nexo::image::colorize_depth(&depth[c * plane..(c + 1) * plane], 80.0);
                    nexo::image::write_png_rgb(&p, w, h, &rgb)
                        .map_err(|e| format!("{}: {e}", p.display()))?;
                }
            }
        }
    }
    let mean_depth = depth.iter().sum::<f32>() / depth.len() as f32;
    println!(
        "{} frames, {} cameras: latency p50 {:.2} ms  p99 {:.2} ms  p99.9 {:.2} ms  max {:.2} ms; \
         nexo allocations/frame {:.2}, minor faults/frame {:.2}; last frame mean depth {:.2} m",
        a.frames,
        rig.len(),
        pct(&hist, 0.5),
        pct(&hist, 0.99),
        pct(&hist, 0.999),
        hist.max() as f64 / 1e3,
        allocs as f64 / a.frames.max(1) as f64,
        faults as f64 / a.frames.max(1) as f64,
        mean_depth
    );
    let per = |ns: u64| ns as f64 / a.frames.max(1) as f64 / 1e6;
    println!(
        "mean per stage: preprocess {:.2} ms, anchors {:.2} ms, inference {:.2} ms, postprocess {:.2} ms",
        per(stages[0]),
        per(stages[1]),
        per(stages[2]),
        per(stages[3])
    );
    if let Some(dir) = &a.out {
        println!("depth PNGs in {}", dir.display());
    }
    if a.profile {
        print_profile(&mut rt, 25, 0)?;
    }
    Ok(())
}

/// Prints tract's time per operator kind of the runtime's last frame (3 profiled runs), the
/// `top` slowest kinds, then the `top_nodes` slowest nodes.
pub(crate) fn print_profile(
    rt: &mut nexo::Runtime,
    top: usize,
    top_nodes: usize,
) -> Result<(), String> {
    let nodes = rt.profile_last_frame(3).map_err(|e| e.to_string())?;
    let prof = nexo::model::by_op(&nodes);
    let total: u64 = prof.iter().map(|p| p.total_ns).sum();
    println!(
        "tract profile (per run, {:.1} ms in all):",
        total as f64 / 1e6
    );
    for p in prof.iter().take(top) {
        println!(
            "  {:<32} {:>4} nodes {:>9.2} ms {:>5.1} %",
            p.op,
            p.nodes,
            p.total_ns as f64 / 1e6,
            100.0 * p.total_ns as f64 / total.max(1) as f64
        );
    }
    if top_nodes > 0 {
        println!("slowest nodes:");
        for n in nodes.iter().take(top_nodes) {
            println!("  {:>9.3} ms  {:<28} {}", n.ns as f64 / 1e6, n.op, n.node);
        }
    }
    Ok(())
}
