use std::path::PathBuf;

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use nexo::calib::resolve_rig;
use nexo::synth::dataset::{write_dataset, DatasetOptions};
use nexo::synth::{Synth, SynthConfig};

#[derive(Args, Debug)]
pub struct SynthArgs {
    /// Shipped rig name (nuscenes, ddad, waymo5) or rig TOML file.
    #[arg(long, default_value = "nuscenes")]
    rig: String,
    /// Number of frames.
    #[arg(long, default_value_t = 8)]
    frames: u64,
    /// World seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output directory (`--format dataset`) or recording file (`--format mcap`).
    #[arg(long)]
    out: PathBuf,
    /// `dataset` (nexo's folder: PNGs, .npy) or `mcap` (a ROS 2 recording of the drive at
    /// --rate, ground-truth depth on `/<cam>/depth/ground_truth`).
    #[arg(long, default_value = "dataset", value_parser = ["dataset", "mcap"])]
    format: String,
    /// With --format mcap: `raw` (sensor_msgs/Image rgb8), `jpeg` or `png`
    /// (CompressedImage).
    #[arg(long, default_value = "raw", value_parser = ["raw", "jpeg", "png"])]
    image_format: String,
    /// With --format mcap and jpeg: the JPEG quality.
    #[arg(long, default_value_t = 90)]
    jpeg_quality: u8,
    /// Frames per second within a scene (10: a camera rig's rate).
    #[arg(long, default_value_t = 10.0)]
    rate: f64,
    /// With --format mcap: ms between one camera's exposure and the next's.
    #[arg(long, default_value_t = 5.0)]
    stagger_ms: f64,
    /// With --format mcap: render this many frames and cycle through them (0 = render
    /// every frame): long recordings for memory and soak measurements.
    #[arg(long, default_value_t = 0)]
    distinct: u64,
    /// With --format mcap: leave the ground-truth depth topics out.
    #[arg(long)]
    no_ground_truth: bool,
    /// Render size WxH for every camera (default: each camera's native size).
    #[arg(long)]
    size: Option<String>,
    /// Perturb the rig once per scene and draw rigs of 4-7 cameras (training data).
    #[arg(long)]
    jitter: bool,
    /// With --jitter, also draw lens models: plumb_bob distortion and whole fisheye rigs.
    #[arg(long, requires = "jitter")]
    lenses: bool,
    /// With --lenses, the share of scenes drawn as fisheye rigs (0..=1).
    #[arg(long, default_value_t = 0.25, requires = "lenses")]
    fisheye_share: f64,
    /// Frames per world before a new street is drawn.
    #[arg(long, default_value_t = 8)]
    scene_length: u32,
    /// Anchors per camera written to anchors.npy.
    #[arg(long, default_value_t = 256)]
    anchors: usize,
    /// Patch size for erpe_angles.npy.
    #[arg(long, default_value_t = 16)]
    patch: u32,
    /// Worker threads.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Skip shadow rays (faster, flatter images).
    #[arg(long)]
    no_shadows: bool,
    /// Write ground-truth depth and anchors as range along the ray for every camera
    /// (training data of a network whose depth quantity is range), not in each camera's
    /// own quantity.
    #[arg(long)]
    depth_range: bool,
}

pub fn run(a: SynthArgs) -> Result<(), String> {
    let rig = resolve_rig(&a.rig).map_err(|e| e.to_string())?;
    let size = a.size.as_deref().map(nexo::parse_size).transpose()?;
    if a.jitter
        && size.is_none()
        && rig
            .cameras
            .iter()
            .any(|c| (c.width, c.height) != (rig.cameras[0].width, rig.cameras[0].height))
    {
        return Err("--jitter needs --size when the rig's cameras differ in size".into());
    }
    if a.anchors == 0 || a.anchors > nexo::anchors::MAX_ANCHORS {
        return Err(format!(
            "--anchors must be in 1..={}",
            nexo::anchors::MAX_ANCHORS
        ));
    }
    if !(a.rate.is_finite() && a.rate > 0.0 && a.rate <= 1000.0) {
        return Err(format!("--rate {}: expected 0 < Hz ≤ 1000", a.rate));
    }
    if !(0.0..=1.0).contains(&a.fisheye_share) {
        return Err(format!(
            "--fisheye-share {}: expected a share in 0..=1",
            a.fisheye_share
        ));
    }
    let cfg = SynthConfig {
        size,
        jitter: a.jitter,
        lenses: a.lenses,
        fisheye_share: a.fisheye_share,
        frame_dt: 1.0 / a.rate,
        shadows: !a.no_shadows,
        scene_length: a.scene_length.max(1),
        ..SynthConfig::default()
    };
    if a.format == "mcap" {
        if a.depth_range {
            return Err("--depth-range applies to --format dataset only (a recording's depth topics are in each camera's quantity)".into());
        }
        return run_mcap(&a, rig, cfg);
    }
    let synth = Synth::new(rig, a.seed, cfg);
    let opts = DatasetOptions {
        frames: a.frames,
        patch: a.patch,
        anchors: a.anchors,
        threads: a.threads,
        range: a.depth_range,
    };
    let bar = progress(a.frames)?;
    let t0 = std::time::Instant::now();
    let manifest = write_dataset(&synth, &a.out, &opts, a.seed, &|| bar.inc(1))?;
    bar.finish_and_clear();
    println!(
        "wrote {} frames to {} in {:.1} s (manifest {}, contact sheet {})",
        a.frames,
        a.out.display(),
        t0.elapsed().as_secs_f64(),
        manifest.display(),
        a.out.join("contact_sheet.png").display()
    );
    Ok(())
}

fn run_mcap(a: &SynthArgs, rig: nexo::calib::Rig, cfg: SynthConfig) -> Result<(), String> {
    use nexo::synth::recording::{write_recording, ImageFormat, RecordingOptions};
    if !(a.stagger_ms.is_finite() && a.stagger_ms >= 0.0 && a.stagger_ms < 1000.0) {
        return Err(format!(
            "--stagger-ms {}: expected 0 ≤ ms < 1000",
            a.stagger_ms
        ));
    }
    if !(1..=100).contains(&a.jpeg_quality) {
        return Err("--jpeg-quality must be in 1..=100".into());
    }
    let images = match a.image_format.as_str() {
        "jpeg" => ImageFormat::Jpeg(a.jpeg_quality),
        "png" => ImageFormat::Png,
        _ => ImageFormat::Raw,
    };
    let mut synth = Synth::new(rig, a.seed, cfg);
    let bar = progress(a.frames)?;
    let t0 = std::time::Instant::now();
    let opts = RecordingOptions {
        frames: a.frames,
        images,
        ground_truth: !a.no_ground_truth,
        stagger_ns: (a.stagger_ms * 1e6).round() as u64,
        distinct: a.distinct,
    };
    write_recording(&mut synth, &a.out, &opts, &|| bar.inc(1))?;
    bar.finish_and_clear();
    let size = std::fs::metadata(&a.out).map(|m| m.len()).unwrap_or(0);
    println!(
        "wrote {} frames ({} images) to {} in {:.1} s ({:.1} MB)",
        a.frames,
        a.image_format,
        a.out.display(),
        t0.elapsed().as_secs_f64(),
        size as f64 / 1e6
    );
    Ok(())
}

fn progress(frames: u64) -> Result<ProgressBar, String> {
    let bar = ProgressBar::new(frames);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} frames ({per_sec}, eta {eta})")
            .map_err(|e| e.to_string())?
            .progress_chars("=> "),
    );
    bar.set_message("synth");
    Ok(bar)
}
