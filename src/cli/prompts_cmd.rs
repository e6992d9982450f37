use std::path::PathBuf;

use clap::Args;
use nexo::eval::prompt_anchors::{prompt_age_file, prompt_files, write_prompt_anchors};
use nexo::eval::{Caps, Prompt};

#[derive(Args, Debug)]
pub struct PromptsArgs {
    /// A `nexo synth` dataset folder; every frame folder gets the prompts' files.
    #[arg(long)]
    data: PathBuf,
    /// A prompt to write (repeatable): lidar16, lidar8, lidar4, sector90, none, random0.1,
    /// random1, lidar32 — as `nexo eval --prompt` gives them (not alternate).
    #[arg(long = "prompt", required = true)]
    prompts: Vec<String>,
    /// Random pixels are drawn among ground truth in [min, max] metres.
    #[arg(long, default_value_t = 0.1)]
    min_depth: f32,
    #[arg(long, default_value_t = 80.0)]
    max_depth: f32,
    /// Frame i's random pixels use seed + i.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Write the anchors a streaming runtime with this many past sweeps extracts (the
    /// frames of each scene in order, the prompt's last sweeps moved with the poses), as
    /// `anchors.<prompt>+past<N>.npy`; 0: the prompt's own anchors.
    #[arg(long, default_value_t = 0)]
    past_sweeps: usize,
    /// The anchor selection phase (0 or 1): 1 writes the anchors a streaming runtime takes
    /// on every other frame that uses the past, as `anchors.<name>@1.npy`.
    #[arg(long, default_value_t = 0)]
    phase: u8,
}

pub fn run(a: PromptsArgs) -> Result<(), String> {
    let prompts = a
        .prompts
        .iter()
        .map(|p| Prompt::parse(p).map_err(|e| format!("--prompt: {e}")))
        .collect::<Result<Vec<_>, _>>()?;
    let caps = Caps::new(a.min_depth, a.max_depth)?;
    let t0 = std::time::Instant::now();
    let s = write_prompt_anchors(&a.data, &prompts, &caps, a.seed, a.past_sweeps, a.phase)
        .map_err(|e| e.to_string())?;
    println!(
        "wrote the anchors of {} prompt(s) into {} frames of {} in {:.1} s",
        prompts.len(),
        s.frames,
        a.data.display(),
        t0.elapsed().as_secs_f64()
    );
    for (p, (name, mean)) in prompts.iter().zip(&s.prompts) {
        let (fa, fm) = prompt_files(p, a.past_sweeps, a.phase);
        let ages = if a.past_sweeps > 0 {
            format!(" {}", prompt_age_file(p, a.past_sweeps, a.phase))
        } else {
            String::new()
        };
        println!("  {name:<10} {fa} {fm}{ages}: {mean:.1} valid anchors per camera");
    }
    Ok(())
}
