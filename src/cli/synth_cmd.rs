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
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// Render size WxH for every camera (default: each camera's native size).
    #[arg(long)]
    size: Option<String>,
    /// Perturb the rig per frame and draw rigs of 4-7 cameras (training data).
    #[arg(long)]
    jitter: bool,
    /// With --jitter, also draw lens models: plumb_bob distortion and whole fisheye rigs.
    #[arg(long, requires = "jitter")]
    lenses: bool,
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
    let cfg = SynthConfig {
        size,
        jitter: a.jitter,
        lenses: a.lenses,
        shadows: !a.no_shadows,
        scene_length: a.scene_length.max(1),
        ..SynthConfig::default()
    };
    let synth = Synth::new(rig, a.seed, cfg);
    let opts = DatasetOptions {
        frames: a.frames,
        patch: a.patch,
        anchors: a.anchors,
        threads: a.threads,
    };
    let bar = ProgressBar::new(a.frames);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} frames ({per_sec}, eta {eta})")
            .map_err(|e| e.to_string())?
            .progress_chars("=> "),
    );
    bar.set_message("synth");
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
