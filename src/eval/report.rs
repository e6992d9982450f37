//! The evaluation report: one JSON object (`--json`) or Markdown tables. Nothing in it
//! depends on timing, so the same data and models give the same report byte for byte.

use serde_json::{json, Value};

use super::metrics::{Caps, DepthMetrics};

/// Per-camera means.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraReport {
    pub camera: String,
    pub images: usize,
    pub metrics: DepthMetrics,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CrossViewReport {
    pub metrics: DepthMetrics,
    /// Frames with at least one overlapping pair.
    pub frames: usize,
    /// Directed pairs per frame, averaged.
    pub pairs: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReconReport {
    pub acc: f64,
    pub comp: f64,
    pub frames: usize,
}

/// The results of one method (a model, or the IDW baseline).
#[derive(Debug, Clone, PartialEq)]
pub struct MethodReport {
    pub name: String,
    /// Mean over images; `None` when no image had ground truth.
    pub metrics: Option<DepthMetrics>,
    pub images: usize,
    pub per_camera: Vec<CameraReport>,
    pub cross_view: Option<CrossViewReport>,
    /// Each camera's depth against its previous frame's, warped with the ego motion
    /// (consecutive frames of a scene with ego poses only).
    pub temporal: Option<CrossViewReport>,
    /// For a streaming network: frames that used the previous frame, and reset frames.
    pub stream: Option<(u64, u64)>,
    pub recon: Option<ReconReport>,
}

impl MethodReport {
    /// The seven keys (null when absent), `images`, `cross_view`, `recon`, `per_camera`.
    pub fn to_json(&self) -> Value {
        let mut o = match &self.metrics {
            Some(m) => m.to_json(),
            None => json!({
                "abs_rel": null, "sq_rel": null, "rmse": null, "rmse_log": null,
                "delta1": null, "delta2": null, "delta3": null,
            }),
        };
        o["name"] = json!(self.name);
        o["images"] = json!(self.images);
        o["cross_view"] = match &self.cross_view {
            Some(c) => {
                let mut v = c.metrics.to_json();
                v["frames"] = json!(c.frames);
                v["pairs_per_frame"] = json!(c.pairs);
                v
            }
            None => Value::Null,
        };
        o["temporal_consistency"] = match &self.temporal {
            Some(c) => {
                let mut v = c.metrics.to_json();
                v["frame_pairs"] = json!(c.frames);
                v["cameras_per_pair"] = json!(c.pairs);
                v
            }
            None => Value::Null,
        };
        o["stream"] = match self.stream {
            Some((past, reset)) => json!({"frames_with_past": past, "reset_frames": reset}),
            None => Value::Null,
        };
        o["recon"] = match &self.recon {
            Some(r) => json!({"acc": r.acc, "comp": r.comp, "frames": r.frames}),
            None => Value::Null,
        };
        o["per_camera"] = self
            .per_camera
            .iter()
            .map(|c| {
                let mut v = json!({"camera": c.camera, "images": c.images});
                c.metrics.extend_json(&mut v);
                v
            })
            .collect();
        o
    }
}

/// A frame that was not evaluated, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct Skipped {
    pub frame: String,
    pub reason: String,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    pub data: String,
    pub format: &'static str,
    /// Frames evaluated.
    pub frames: usize,
    pub skipped: Vec<Skipped>,
    pub prompt: String,
    pub caps: Caps,
    /// How cross-view overlap was decided: `zbuffer` or `zbuffer+gt`.
    pub visibility: &'static str,
    pub model: MethodReport,
    pub baseline: MethodReport,
    pub compare: Option<MethodReport>,
    /// With `--drop-cameras K`: the first model on the cameras that remained, with the full
    /// rig and with K cameras missing, same frames.
    pub dropped: Option<DroppedReport>,
}

/// Depth on the remaining cameras with and without K cameras missing.
#[derive(Debug, Clone, PartialEq)]
pub struct DroppedReport {
    pub cameras: usize,
    pub full: MethodReport,
    pub degraded: MethodReport,
}

impl DroppedReport {
    /// AbsRel with cameras missing over AbsRel of the full rig, same cameras.
    pub fn abs_rel_ratio(&self) -> Option<f64> {
        Some(self.degraded.metrics.as_ref()?.abs_rel / self.full.metrics.as_ref()?.abs_rel)
    }
}

fn f(x: f64, digits: usize) -> String {
    format!("{x:.digits$}")
}

fn metric_cells(m: &Option<DepthMetrics>) -> String {
    match m {
        Some(m) => format!(
            "{} | {} | {} | {} | {} | {} | {}",
            f(m.abs_rel, 4),
            f(m.sq_rel, 4),
            f(m.rmse, 3),
            f(m.rmse_log, 4),
            f(m.delta1, 4),
            f(m.delta2, 4),
            f(m.delta3, 4)
        ),
        None => "– | – | – | – | – | – | –".into(),
    }
}

const HEADER: &str = "| AbsRel | SqRel | RMSE (m) | RMSElog | δ<1.25 | δ<1.25² | δ<1.25³ |";
const RULE: &str = "|---|---|---|---|---|---|---|";

impl Report {
    fn methods(&self) -> Vec<&MethodReport> {
        let mut v = vec![&self.model];
        if let Some(c) = &self.compare {
            v.push(c);
        }
        v.push(&self.baseline);
        v
    }

    /// The model's results at the top level, `baseline` and `compare` beside them.
    pub fn to_json(&self) -> Value {
        let mut o = self.model.to_json();
        if let Some(m) = o.as_object_mut() {
            m.remove("name");
        }
        o["model"] = json!(self.model.name);
        o["data"] = json!(self.data);
        o["format"] = json!(self.format);
        o["frames"] = json!(self.frames);
        o["prompt"] = json!(self.prompt);
        o["min_depth"] = json!(self.caps.min);
        o["max_depth"] = json!(self.caps.max);
        o["cross_view_visibility"] = json!(self.visibility);
        o["baseline"] = self.baseline.to_json();
        if let Some(c) = &self.compare {
            o["compare"] = c.to_json();
        }
        if let Some(d) = &self.dropped {
            o["drop_cameras"] = json!({
                "cameras": d.cameras,
                "full_rig": d.full.to_json(),
                "degraded": d.degraded.to_json(),
                "abs_rel_ratio": d.abs_rel_ratio(),
            });
        }
        o["skipped"] = self
            .skipped
            .iter()
            .map(|s| json!({"frame": s.frame, "reason": s.reason}))
            .collect();
        o
    }

    pub fn to_markdown(&self) -> String {
        let mut s = String::new();
        let line = |s: &mut String, l: &str| {
            s.push_str(l);
            s.push('\n');
        };
        line(
            &mut s,
            &format!(
                "### {} ({}, {} frames, {} images, prompt {}, depth in ({}, {}] m)\n",
                self.data,
                self.format,
                self.frames,
                self.model.images,
                self.prompt,
                self.caps.min,
                self.caps.max
            ),
        );
        line(&mut s, &format!("| method {HEADER}"));
        line(&mut s, &format!("|---{RULE}"));
        for m in self.methods() {
            line(
                &mut s,
                &format!("| {} | {} |", m.name, metric_cells(&m.metrics)),
            );
        }
        line(
            &mut s,
            &format!(
                "\nCross-view consistency (warped source prediction vs target prediction, \
                 adjacent pairs, both directions; visibility: {}):\n",
                self.visibility
            ),
        );
        line(&mut s, &format!("| method {HEADER} pairs/frame |"));
        line(&mut s, &format!("|---{RULE}---|"));
        for m in self.methods() {
            let (cells, pairs) = match &m.cross_view {
                Some(c) => (metric_cells(&Some(c.metrics)), f(c.pairs, 1)),
                None => (metric_cells(&None), "–".into()),
            };
            line(&mut s, &format!("| {} | {cells} | {pairs} |", m.name));
        }
        if self.methods().iter().any(|m| m.temporal.is_some()) {
            line(
                &mut s,
                "\nTemporal consistency (each camera's depth warped into its previous frame \
                 with the ego motion, both directions; consecutive frames of a scene):\n",
            );
            line(&mut s, &format!("| method {HEADER} frame pairs | stream |"));
            line(&mut s, &format!("|---{RULE}---|---|"));
            for m in self.methods() {
                let (cells, pairs) = match &m.temporal {
                    Some(c) => (metric_cells(&Some(c.metrics)), c.frames.to_string()),
                    None => (metric_cells(&None), "–".into()),
                };
                let stream = match m.stream {
                    Some((past, reset)) => format!("{past} with past, {reset} reset"),
                    None => "–".into(),
                };
                line(
                    &mut s,
                    &format!("| {} | {cells} | {pairs} | {stream} |", m.name),
                );
            }
        }
        line(
            &mut s,
            "\n3-D reconstruction (ICP-aligned predicted cloud vs ground-truth cloud, metres):\n",
        );
        line(&mut s, "| method | Acc | Comp |");
        line(&mut s, "|---|---|---|");
        for m in self.methods() {
            let cells = match &m.recon {
                Some(r) => format!("{} | {}", f(r.acc, 3), f(r.comp, 3)),
                None => "– | –".into(),
            };
            line(&mut s, &format!("| {} | {cells} |", m.name));
        }
        line(&mut s, &format!("\nPer camera ({}):\n", self.model.name));
        line(&mut s, &format!("| camera | images {HEADER}"));
        line(&mut s, &format!("|---|---{RULE}"));
        for c in &self.model.per_camera {
            line(
                &mut s,
                &format!(
                    "| {} | {} | {} |",
                    c.camera,
                    c.images,
                    metric_cells(&Some(c.metrics))
                ),
            );
        }
        if let Some(d) = &self.dropped {
            line(
                &mut s,
                &format!(
                    "\nWith {} camera(s) per frame missing (drawn per frame), on the cameras \
                     that remained ({} images):\n",
                    d.cameras, d.degraded.images
                ),
            );
            line(&mut s, &format!("| run {HEADER}"));
            line(&mut s, &format!("|---{RULE}"));
            for m in [&d.full, &d.degraded] {
                line(
                    &mut s,
                    &format!("| {} | {} |", m.name, metric_cells(&m.metrics)),
                );
            }
            if let Some(r) = d.abs_rel_ratio() {
                line(&mut s, &format!("\nAbsRel degraded / full rig: {r:.4}"));
            }
        }
        if !self.skipped.is_empty() {
            line(
                &mut s,
                &format!("\nSkipped {} frame(s):\n", self.skipped.len()),
            );
            for k in &self.skipped {
                line(&mut s, &format!("- {}: {}", k.frame, k.reason));
            }
        }
        s
    }
}
