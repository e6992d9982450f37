//! The anchors of other sparse prompts, written beside a `nexo synth` dataset's own: for
//! each frame and prompt, `anchors.<prompt>.npy` [V, A, 3] and `anchor_mask.<prompt>.npy`
//! [V, A], in the dataset's rig order, anchor count and depth quantity — the anchors the
//! runtime extracts when `nexo eval --prompt <prompt>` gives it that prompt's cloud. A
//! training set that has them can teach the network the prompts' own patterns (a 4-beam
//! sweep's few lines, random pixels above the LiDAR's footprint), which thinning the full
//! sweep's anchors at random does not show it.
//!
//! With `past_sweeps` K > 0 the anchors are those a streaming runtime with K past sweeps
//! extracts (`RuntimeConfig::past_sweeps`): the frames of a scene in order, each prompt's
//! last K clouds moved with the poses into the cells the current one leaves empty, from the
//! second frame of a scene on (consecutive frames, at most 250 ms apart, rigid poses), in
//! files named `<prompt>+past<K>`, with `anchor_age.<prompt>+past<K>.npy` [V, A] beside
//! them: each anchor's age in seconds (0 for the current sweep's), the streaming network's
//! `anchor_age` input.
//!
//! With `phase` 1 the anchors are selected at the other selection phase (`anchors`,
//! "Selection"), the one a streaming runtime gives every other frame that uses the past,
//! in files named `<name>@1`: a training set with both can pair a frame's anchors with its
//! past's at the other phase, as the runtime does.

use std::path::Path;

use super::dataset::{Dataset, SynthDataset};
use super::error::EvalError;
use super::metrics::Caps;
use super::prompt::{prompt_cloud, Prompt, STRIDE};
use crate::anchors::{AnchorConfig, AnchorDepth, AnchorProjector, BeamFilter, PointCloud};
use crate::npy;
use crate::runtime::sweeps::PastSweeps;

/// What [`write_prompt_anchors`] wrote.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct PromptAnchorsSummary {
    pub frames: usize,
    /// Per prompt (in the order given): its name and the mean valid anchors per camera.
    pub prompts: Vec<(String, f64)>,
}

/// The name of a prompt's anchors with `past_sweeps` past sweeps (the prompt's own name
/// with none) at anchor selection phase `phase` (`@1` appended for phase 1).
pub fn prompt_file_name(prompt: &Prompt, past_sweeps: usize, phase: u8) -> String {
    let base = match past_sweeps {
        0 => prompt.name(),
        k => format!("{}+past{k}", prompt.name()),
    };
    match phase {
        0 => base,
        p => format!("{base}@{p}"),
    }
}

/// The file names of a prompt's anchors and mask in a frame folder.
pub fn prompt_files(prompt: &Prompt, past_sweeps: usize, phase: u8) -> (String, String) {
    let n = prompt_file_name(prompt, past_sweeps, phase);
    (format!("anchors.{n}.npy"), format!("anchor_mask.{n}.npy"))
}

/// The file name of a prompt's anchor ages (written with past sweeps only).
pub fn prompt_age_file(prompt: &Prompt, past_sweeps: usize, phase: u8) -> String {
    format!(
        "anchor_age.{}.npy",
        prompt_file_name(prompt, past_sweeps, phase)
    )
}

/// The longest gap between frames across which past sweeps are used (the runtime's
/// default `stream_max_gap_us`).
const MAX_GAP_US: u64 = 250_000;

/// Writes every prompt's anchors into every frame folder of the `nexo synth` dataset at
/// `root`. The anchor count is the manifest's; the depth quantity is the dataset's (range
/// for a `--depth-range` set, else each camera's own). Frame `i`'s random pixels are drawn
/// with seed `seed + i`, as `nexo eval --seed` draws them.
pub fn write_prompt_anchors(
    root: &Path,
    prompts: &[Prompt],
    caps: &Caps,
    seed: u64,
    past_sweeps: usize,
    phase: u8,
) -> Result<PromptAnchorsSummary, EvalError> {
    if phase > 1 {
        return Err(EvalError::Argument(format!(
            "anchor selection phase {phase} is not 0 or 1"
        )));
    }
    if past_sweeps > crate::runtime::MAX_PAST_SWEEPS {
        return Err(EvalError::Argument(format!(
            "past sweeps {past_sweeps} is above {}",
            crate::runtime::MAX_PAST_SWEEPS
        )));
    }
    if let Some(p) = prompts.iter().find(|p| matches!(p, Prompt::Alternate)) {
        return Err(EvalError::Argument(format!(
            "prompt {}: it changes from frame to frame, and a frame's anchors are one prompt's",
            p.name()
        )));
    }
    let synth = SynthDataset::open(root)?;
    let count = synth.anchor_count().ok_or_else(|| {
        EvalError::dataset(&root.join("manifest.json"), "no anchor count (\"anchors\")")
    })?;
    let ds = Dataset::Synth(synth);
    let depth = if ds.gt_range() {
        AnchorDepth::Range
    } else {
        AnchorDepth::PerCamera
    };
    let mut valid = vec![0u64; prompts.len()];
    let mut cameras = 0u64;
    // Per prompt, its past clouds; and the previous frame (scene, time) they follow.
    let mut sweeps: Vec<PastSweeps> = if past_sweeps > 0 {
        prompts
            .iter()
            .map(|_| PastSweeps::new(past_sweeps))
            .collect()
    } else {
        Vec::new()
    };
    let mut previous: Option<(Option<u64>, u64)> = None;
    for i in 0..ds.len() {
        let frame = ds.load(i)?;
        let pose = frame.ego_pose.filter(|p| p.is_rigid());
        let consecutive = previous.is_some_and(|(scene, ts)| {
            scene == frame.scene && frame.timestamp_us > ts && frame.timestamp_us - ts <= MAX_GAP_US
        }) && pose.is_some();
        previous = Some((frame.scene, frame.timestamp_us));
        let dir = root.join(ds.frame_name(i));
        let c0 = &frame.rig.cameras[0];
        if let Some(c) = frame
            .rig
            .cameras
            .iter()
            .find(|c| (c.width, c.height) != (c0.width, c0.height))
        {
            // The anchors are those of one network input size; such a set has no
            // `anchors.npy` of its own either.
            return Err(EvalError::frame(
                &frame.name,
                &dir,
                format!(
                    "camera {} is {}x{}, {} is {}x{}: anchors need one image size for every camera",
                    c.name, c.width, c.height, c0.name, c0.width, c0.height
                ),
            ));
        }
        let cfg = AnchorConfig {
            count,
            depth,
            ..Default::default()
        };
        let mut proj = AnchorProjector::new(&frame.rig, c0.width, c0.height, cfg)
            .map_err(|e| EvalError::frame(&frame.name, &dir, e))?;
        proj.set_phase(phase);
        let v = frame.rig.len();
        cameras += v as u64;
        for (k, prompt) in prompts.iter().enumerate() {
            let cloud = prompt_cloud(prompt, &frame, caps, seed.wrapping_add(i as u64));
            let cloud = PointCloud::new(&cloud, STRIDE)
                .map_err(|e| EvalError::frame(&frame.name, &dir, e))?;
            proj.project(cloud, BeamFilter::All);
            if let (Some(sw), Some(now)) = (sweeps.get_mut(k), pose.as_ref()) {
                let mut short = [false; crate::calib::MAX_CAMERAS];
                if consecutive
                    && sw.len() > 0
                    && proj.short_cameras(&[true; crate::calib::MAX_CAMERAS][..v], &mut short)
                {
                    sw.for_each_moved(now, frame.timestamp_us, MAX_GAP_US, |past, age, seconds| {
                        proj.offer_past(past, age, seconds, &short[..v])
                    });
                    proj.finish_with_past();
                }
                sw.commit(consecutive, pose.as_ref(), frame.timestamp_us, cloud);
            }
            let set = proj.anchors();
            let mut a = vec![0f32; v * count * 3];
            let mut m = vec![0f32; v * count];
            set.write_tensors(count, &mut a, &mut m);
            valid[k] += m.iter().filter(|&&x| x > 0.5).count() as u64;
            let (fa, fm) = prompt_files(prompt, past_sweeps, phase);
            let p = dir.join(fa);
            npy::save(&p, &[v, count, 3], &a).map_err(|e| EvalError::frame(&frame.name, &p, e))?;
            let p = dir.join(fm);
            npy::save(&p, &[v, count], &m).map_err(|e| EvalError::frame(&frame.name, &p, e))?;
            if past_sweeps > 0 {
                set.write_ages(count, &mut m);
                let p = dir.join(prompt_age_file(prompt, past_sweeps, phase));
                npy::save(&p, &[v, count], &m).map_err(|e| EvalError::frame(&frame.name, &p, e))?;
            }
        }
    }
    Ok(PromptAnchorsSummary {
        frames: ds.len(),
        prompts: prompts
            .iter()
            .zip(valid)
            .map(|(p, n)| {
                (
                    prompt_file_name(p, past_sweeps, phase),
                    n as f64 / cameras.max(1) as f64,
                )
            })
            .collect(),
    })
}
