//! `nexo infer --mcap IN.mcap --out OUT.mcap`: a recorded drive through the runtime, depth
//! back as REP 118 images beside (or instead of) the input messages.

use std::path::Path;
use std::time::Instant;

use hdrhistogram::Histogram;
use indicatif::{ProgressBar, ProgressStyle};
use nexo::recording::msgs::encode_image_f32;
use nexo::recording::{discover, FrameStream, RecordingError, RecordingOptions, RecordingWriter};
use nexo::runtime::MapResampler;
use nexo::{CameraImage, DepthOut, FrameView, ModelSource, Runtime, RuntimeConfig};
use serde_json::json;

/// What `nexo infer --mcap` was asked.
pub struct McapJob<'a> {
    pub input: &'a Path,
    pub output: &'a Path,
    pub opts: RecordingOptions,
    pub model: &'a str,
    pub config: RuntimeConfig,
    pub only_depth: bool,
    pub json: bool,
    pub compression: nexo::recording::ChunkCompression,
}

fn hist() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 600_000_000, 3).expect("static bounds")
}

fn pct_json(h: &Histogram<u64>) -> serde_json::Value {
    let ms = |q: f64| h.value_at_quantile(q) as f64 / 1e3;
    json!({
        "p50_ms": ms(0.5), "p99_ms": ms(0.99), "p999_ms": ms(0.999),
        "max_ms": h.max() as f64 / 1e3,
    })
}

pub fn run(job: McapJob<'_>) -> Result<(), String> {
    let err = |e: RecordingError| e.to_string();
    let t0 = Instant::now();
    let found = discover(job.input, &job.opts).map_err(err)?;
    let rig = found.rig.clone();
    eprintln!(
        "{}: {} cameras ({}), LiDAR {}, base frame {}; rig from {} in {:.0} ms",
        job.input.display(),
        rig.len(),
        found
            .selection
            .cameras
            .iter()
            .zip(&rig.cameras)
            .zip(&found.images)
            .map(|((t, c), i)| format!(
                "{} {}x{} {} {:?}",
                t.name,
                c.width,
                c.height,
                c.lens.model().name(),
                i
            ))
            .collect::<Vec<_>>()
            .join(", "),
        found.selection.lidar_topic,
        job.opts.base_frame,
        if found.full_scan {
            "a full first pass (no summary)"
        } else {
            "the summary and the first messages"
        },
        t0.elapsed().as_secs_f64() * 1e3
    );
    let config = RuntimeConfig {
        native_output: true,
        ..job.config
    };
    let source = ModelSource::parse(job.model);
    let mut rt = Runtime::new(&source, &rig, config).map_err(|e| e.to_string())?;
    let info = rt.info().clone();
    let (nw, nh) = (info.input_width, info.input_height);
    let mut depth = vec![0f32; rt.output_len()];
    let mut conf = vec![0f32; rt.output_len()];
    let mut native = vec![0f32; rt.native_output_len()];
    let mut conf_native = vec![0f32; rt.native_output_len()];
    let mut conf_up: Vec<MapResampler> = rig
        .cameras
        .iter()
        .map(|c| MapResampler::new(nw, nh, c.width, c.height))
        .collect();
    let mut writer = RecordingWriter::create(job.output, job.compression).map_err(err)?;
    let mut channels = Vec::new();
    for cam in &found.selection.cameras {
        let ns = &cam.namespace;
        channels.push((
            writer
                .channel(&format!("{ns}/depth"), "sensor_msgs/msg/Image")
                .map_err(err)?,
            writer
                .channel(&format!("{ns}/depth/confidence"), "sensor_msgs/msg/Image")
                .map_err(err)?,
            writer
                .channel(
                    &format!("{ns}/depth/camera_info"),
                    "sensor_msgs/msg/CameraInfo",
                )
                .map_err(err)?,
        ));
    }
    let infos = found.infos.clone();
    let cam_topics = found.selection.cameras.clone();
    let total = found.selection.lidar_messages;
    let lidar_topic = found.selection.lidar_topic.clone();
    let mut stream = FrameStream::open(job.input, found, &job.opts).map_err(err)?;
    let bar = match total {
        Some(n) => ProgressBar::new(n),
        None => ProgressBar::new_spinner(),
    };
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} sweeps ({per_sec}, eta {eta})")
            .map_err(|e| e.to_string())?
            .progress_chars("=> "),
    );
    bar.set_message("infer");
    let (mut h_total, mut h_infer, mut h_read, mut h_write) = (hist(), hist(), hist(), hist());
    let mut inferred = 0u64;
    let mut runtime_skips: std::collections::BTreeMap<String, u64> = Default::default();
    let mut offsets = hist();
    let copy = !job.only_depth;
    let mut last_sweeps = 0;
    loop {
        let t_read = Instant::now();
        let frame = stream
            .next_frame(&mut |m| if copy { writer.copy(m) } else { Ok(()) })
            .map_err(err)?;
        let read_us = t_read.elapsed().as_micros() as u64;
        let sweeps = stream.stats().sweeps;
        bar.inc(sweeps - last_sweeps);
        last_sweeps = sweeps;
        let Some(frame) = frame else { break };
        let views: Vec<CameraImage<'_>> = frame
            .cameras
            .iter()
            .zip(&rig.cameras)
            .map(|(s, c)| match s {
                Some(s) => CameraImage::rgb(&s.rgb, c.width, c.height),
                None => CameraImage::missing(),
            })
            .collect();
        let view = FrameView {
            cameras: &views,
            lidar: &frame.lidar,
            lidar_stride: nexo::recording::sensors::POINT_STRIDE,
            timestamp_us: frame.stamp_ns / 1000,
        };
        let out = DepthOut {
            depth: &mut depth,
            confidence: Some(&mut conf),
            native_depth: Some(&mut native),
        };
        let st = match rt.infer(&view, out) {
            Ok(st) => st,
            Err(e) => {
                // The runtime refuses this frame (every camera missing, a shape): counted.
                *runtime_skips.entry(e.to_string()).or_insert(0) += 1;
                continue;
            }
        };
        let t_write = Instant::now();
        let plane = (nw * nh) as usize;
        let mut off = 0usize;
        for (c, cam) in rig.cameras.iter().enumerate() {
            let n = (cam.width * cam.height) as usize;
            let Some(shot) = &frame.cameras[c] else {
                off += n;
                continue;
            };
            offsets
                .record(shot.offset_ns.unsigned_abs() / 1000 + 1)
                .map_err(|e| e.to_string())?;
            conf_up[c].run(
                &conf[c * plane..(c + 1) * plane],
                &mut conf_native[off..off + n],
            );
            let (d_ch, c_ch, i_ch) = channels[c];
            let h = &shot.header;
            let log = shot.log_time;
            let msg = encode_image_f32(h, cam.width, cam.height, &native[off..off + n]);
            writer.write(d_ch, log, log, &msg).map_err(err)?;
            let msg = encode_image_f32(h, cam.width, cam.height, &conf_native[off..off + n]);
            writer.write(c_ch, log, log, &msg).map_err(err)?;
            let mut ci = infos[c].clone();
            ci.header = h.clone();
            writer.write(i_ch, log, log, &ci.encode()).map_err(err)?;
            off += n;
        }
        let write_us = t_write.elapsed().as_micros() as u64;
        inferred += 1;
        let infer_us = st.total_ns / 1000;
        for (h, v) in [
            (&mut h_total, read_us + infer_us + write_us),
            (&mut h_infer, infer_us),
            (&mut h_read, read_us),
            (&mut h_write, write_us),
        ] {
            h.record(v.max(1)).map_err(|e| e.to_string())?;
        }
    }
    bar.finish_and_clear();
    let stats = stream.stats().clone();
    if inferred == 0 {
        let first = stats
            .errors
            .first()
            .cloned()
            .or_else(|| runtime_skips.keys().next().cloned())
            .unwrap_or_else(|| "no LiDAR sweep in the recording (or the window)".into());
        return Err(RecordingError::NoFrames {
            path: job.input.display().to_string(),
            first,
        }
        .to_string());
    }
    let out = writer.finish().map_err(err)?;
    let mut skipped = stats.skipped_frames.clone();
    for (k, v) in runtime_skips {
        *skipped.entry(format!("runtime: {k}")).or_insert(0) += v;
    }
    let missing: serde_json::Map<String, serde_json::Value> = cam_topics
        .iter()
        .zip(&stats.camera_missing)
        .map(|(c, &n)| (c.name.clone(), json!(n)))
        .collect();
    let ratio = (h_read.value_at_quantile(0.5) + h_write.value_at_quantile(0.5)) as f64
        / h_infer.value_at_quantile(0.5).max(1) as f64;
    let summary = json!({
        "input": job.input.display().to_string(),
        "output": out.display().to_string(),
        "cameras": cam_topics.iter().map(|c| c.name.clone()).collect::<Vec<_>>(),
        "lidar_topic": lidar_topic,
        "messages_read": stats.messages,
        "sweeps": stats.sweeps,
        "frames": inferred,
        "skipped_frames": skipped,
        "camera_missing": missing,
        "images_dropped": stats.images_dropped,
        "sync_offset_us": {
            "p50": offsets.value_at_quantile(0.5), "p99": offsets.value_at_quantile(0.99),
            "max": offsets.max(),
        },
        "latency": {
            "frame": pct_json(&h_total),
            "inference": pct_json(&h_infer),
            "read_decode": pct_json(&h_read),
            "encode_write": pct_json(&h_write),
            "decode_encode_vs_inference_p50": ratio,
        },
        "first_errors": stats.errors,
        "copied_input": copy,
        "model": info.model,
        "threads": info.threads,
    });
    if job.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&summary).map_err(|e| e.to_string())?
        );
    } else {
        let ms = |h: &Histogram<u64>, q: f64| h.value_at_quantile(q) as f64 / 1e3;
        println!(
            "{} frames from {} sweeps ({} messages) → {}",
            inferred,
            stats.sweeps,
            stats.messages,
            out.display()
        );
        println!(
            "latency per frame: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms (inference p50 {:.2} ms, \
             read+decode p50 {:.2} ms, encode+write p50 {:.2} ms: {:.1} % of inference)",
            ms(&h_total, 0.5),
            ms(&h_total, 0.99),
            h_total.max() as f64 / 1e3,
            ms(&h_infer, 0.5),
            ms(&h_read, 0.5),
            ms(&h_write, 0.5),
            100.0 * ratio
        );
        println!(
            "sync offsets: p50 {} µs, max {} µs; skipped frames: {}; cameras missing: {}",
            offsets.value_at_quantile(0.5),
            offsets.max(),
            if skipped.is_empty() {
                "none".to_string()
            } else {
                skipped
                    .iter()
                    .map(|(k, v)| format!("{v} ({k})"))
                    .collect::<Vec<_>>()
                    .join(", ")
            },
            cam_topics
                .iter()
                .zip(&stats.camera_missing)
                .filter(|(_, &n)| n > 0)
                .map(|(c, n)| format!("{} {n}", c.name))
                .collect::<Vec<_>>()
                .join(", ")
        );
        for e in &stats.errors {
            println!("  {e}");
        }
    }
    Ok(())
}
