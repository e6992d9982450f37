//! The anchors of other sparse prompts, written beside a `nexo synth` dataset's own: for
//! each frame and prompt, `anchors.<prompt>.npy` [V, A, 3] and `anchor_mask.<prompt>.npy`
//! [V, A], in the dataset's rig order, anchor count and depth quantity — the anchors the
//! runtime extracts when `nexo eval --prompt <prompt>` gives it that prompt's cloud. A
//! training set that has them can teach the network the prompts' own patterns (a 4-beam
//! sweep's few lines, random pixels above the LiDAR's footprint), which thinning the full
//! sweep's anchors at random does not show it.

use std::path::Path;

use super::dataset::{Dataset, SynthDataset};
use super::error::EvalError;
use super::metrics::Caps;
use super::prompt::{prompt_cloud, Prompt, STRIDE};
use crate::anchors::{AnchorConfig, AnchorDepth, AnchorProjector, BeamFilter, PointCloud};
use crate::npy;

/// What [`write_prompt_anchors`] wrote.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct PromptAnchorsSummary {
    pub frames: usize,
    /// Per prompt (in the order given): its name and the mean valid anchors per camera.
    pub prompts: Vec<(String, f64)>,
}

/// The file names of a prompt's anchors and mask in a frame folder.
pub fn prompt_files(prompt: &Prompt) -> (String, String) {
    let n = prompt.name();
    (format!("anchors.{n}.npy"), format!("anchor_mask.{n}.npy"))
}

/// Writes every prompt's anchors into every frame folder of the `nexo synth` dataset at
/// `root`. The anchor count is the manifest's; the depth quantity is the dataset's (range
/// for a `--depth-range` set, else each camera's own). Frame `i`'s random pixels are drawn
/// with seed `seed + i`, as `nexo eval --seed` draws them.
pub fn write_prompt_anchors(
    root: &Path,
    prompts: &[Prompt],
    caps: &Caps,
    seed: u64,
) -> Result<PromptAnchorsSummary, EvalError> {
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
    for i in 0..ds.len() {
        let frame = ds.load(i)?;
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
        let v = frame.rig.len();
        cameras += v as u64;
        for (k, prompt) in prompts.iter().enumerate() {
            let cloud = prompt_cloud(prompt, &frame, caps, seed.wrapping_add(i as u64));
            let cloud = PointCloud::new(&cloud, STRIDE)
                .map_err(|e| EvalError::frame(&frame.name, &dir, e))?;
            let set = proj.project(cloud, BeamFilter::All);
            let mut a = vec![0f32; v * count * 3];
            let mut m = vec![0f32; v * count];
            set.write_tensors(count, &mut a, &mut m);
            valid[k] += m.iter().filter(|&&x| x > 0.5).count() as u64;
            let (fa, fm) = prompt_files(prompt);
            let p = dir.join(fa);
            npy::save(&p, &[v, count, 3], &a).map_err(|e| EvalError::frame(&frame.name, &p, e))?;
            let p = dir.join(fm);
            npy::save(&p, &[v, count], &m).map_err(|e| EvalError::frame(&frame.name, &p, e))?;
        }
    }
    Ok(PromptAnchorsSummary {
        frames: ds.len(),
        prompts: prompts
            .iter()
            .zip(valid)
            .map(|(p, n)| (p.name(), n as f64 / cameras.max(1) as f64))
            .collect(),
    })
}
