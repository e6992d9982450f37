//! `nexo infer --mcap IN.mcap --out OUT.mcap`: a recorded drive through the runtime, depth
//! back as REP 118 images beside (or instead of) the input messages.

use std::path::Path;
use std::time::Instant;

use hdrhistogram::Histogram;
use indicatif::{ProgressBar, ProgressStyle};
use nexo::recording::msgs::{encode_image_f32, CameraInfo};
use nexo::recording::{
    discover, FrameStream, RecordedFrame, RecordingError, RecordingOptions, RecordingWriter,
    StreamStats,
};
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
    /// Depth at the network's resolution (with a resized camera_info) instead of each
    /// camera's own.
    pub network_size: bool,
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
    let stream = FrameStream::open(job.input, found, &job.opts).map_err(err)?;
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
    let copy = !job.only_depth;
    // Three stages on their own threads, so that reading and writing overlap inference:
    // the reader decodes frame k+1 and the writer compresses frame k−1 while the runtime
    // runs frame k. Bounded queues keep memory to a few frames; the order of everything
    // written is the reader's, so the output is the same for any timing.
    let (frames_tx, frames_rx) = crossbeam::channel::bounded::<Batch>(2);
    let (jobs_tx, jobs_rx) = crossbeam::channel::bounded::<WriteJob>(64);
    let reader = std::thread::Builder::new()
        .name("nexo-mcap-read".into())
        .spawn(move || read_stage(stream, copy, frames_tx))
        .map_err(|e| e.to_string())?;
    let writer = std::thread::Builder::new()
        .name("nexo-mcap-write".into())
        .spawn(move || write_stage(writer, jobs_rx))
        .map_err(|e| e.to_string())?;
    let (mut h_frame, mut h_infer) = (hist(), hist());
    let mut inferred = 0u64;
    let mut infer_cpu_ns = 0u64;
    let mut runtime_skips: std::collections::BTreeMap<String, u64> = Default::default();
    let mut offsets = hist();
    let mut last_sweeps = 0;
    let t_loop = Instant::now();
    let mut t_prev = Instant::now();
    let mut end = None;
    for batch in frames_rx.iter() {
        let (copies, frame, sweeps) = match batch {
            Batch::Frame {
                copies,
                frame,
                sweeps,
            } => (copies, Some(frame), sweeps),
            Batch::End {
                copies,
                result,
                sweeps,
            } => {
                end = Some(result);
                (copies, None, sweeps)
            }
        };
        bar.inc(sweeps - last_sweeps);
        last_sweeps = sweeps;
        if copies
            .into_iter()
            .any(|m| jobs_tx.send(WriteJob::Copy(m)).is_err())
        {
            break;
        }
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
            ego_pose: None,
        };
        let out = DepthOut {
            depth: &mut depth,
            confidence: Some(&mut conf),
            native_depth: Some(&mut native),
        };
        let st = match rt.infer(&view, out) {
            Ok(st) => {
                infer_cpu_ns += st.cpu.total_ns;
                st
            }
            Err(e) => {
                // The runtime refuses this frame (every camera missing, a shape): counted.
                *runtime_skips.entry(e.to_string()).or_insert(0) += 1;
                continue;
            }
        };
        let plane = (nw * nh) as usize;
        let mut off = 0usize;
        let mut outputs = Vec::with_capacity(rig.len());
        for (c, cam) in rig.cameras.iter().enumerate() {
            let n = (cam.width * cam.height) as usize;
            let Some(shot) = &frame.cameras[c] else {
                off += n;
                continue;
            };
            offsets
                .record(shot.offset_ns.unsigned_abs() / 1000 + 1)
                .map_err(|e| e.to_string())?;
            let (d_ch, c_ch, i_ch) = channels[c];
            let net = c * plane..(c + 1) * plane;
            let (mut ci, size, values, confidence_values) = if job.network_size {
                (
                    infos[c].resized(nw, nh),
                    (nw, nh),
                    depth[net.clone()].to_vec(),
                    conf[net].to_vec(),
                )
            } else {
                conf_up[c].run(&conf[net], &mut conf_native[off..off + n]);
                (
                    infos[c].clone(),
                    (cam.width, cam.height),
                    native[off..off + n].to_vec(),
                    conf_native[off..off + n].to_vec(),
                )
            };
            ci.header = shot.header.clone();
            outputs.push(CameraDepth {
                depth: d_ch,
                confidence: c_ch,
                info: i_ch,
                log_time: shot.log_time,
                camera_info: ci,
                size,
                values,
                confidence_values,
            });
            off += n;
        }
        if jobs_tx.send(WriteJob::Frame(outputs)).is_err() {
            break;
        }
        inferred += 1;
        h_infer
            .record((st.total_ns / 1000).max(1))
            .map_err(|e| e.to_string())?;
        let now = Instant::now();
        h_frame
            .record(((now - t_prev).as_micros() as u64).max(1))
            .map_err(|e| e.to_string())?;
        t_prev = now;
    }
    let wall_s = t_loop.elapsed().as_secs_f64();
    bar.finish_and_clear();
    // Unblocks a reader waiting on a full queue when the loop stopped early.
    drop(frames_rx);
    let read = reader
        .join()
        .map_err(|_| "the reader thread panicked".to_string())?;
    // A reader error fails the run; a writer error comes from its join below.
    let failure = match end {
        Some(Err(e)) => Some(e),
        _ => None,
    };
    let finish = failure.is_none() && inferred > 0;
    if finish {
        let _ = jobs_tx.send(WriteJob::Finish);
    }
    drop(jobs_tx);
    let written = writer
        .join()
        .map_err(|_| "the writer thread panicked".to_string())?;
    if let Some(e) = failure {
        return Err(e);
    }
    let (stats, read_cpu_ns, h_read) = read;
    let (out, write_cpu_ns, h_write) = written?;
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
    let out = out.ok_or("the output recording was not finished")?;
    let h_total = h_frame;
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
    // CPU time of the reader and writer threads against the runtime's own, per frame.
    let cpu_ratio = (read_cpu_ns + write_cpu_ns) as f64 / infer_cpu_ns.max(1) as f64;
    let per = |ns: u64| ns as f64 / inferred as f64 / 1e6;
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
        "cpu_ms_per_frame": {
            "read_decode": per(read_cpu_ns),
            "encode_write": per(write_cpu_ns),
            "inference": per(infer_cpu_ns),
            "decode_encode_vs_inference": cpu_ratio,
        },
        "frames_per_s": inferred as f64 / wall_s,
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
            "per frame: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms ({:.1} frames/s); inference p50 \
             {:.2} ms; beside it on their own threads, read+decode p50 {:.2} ms and \
             encode+write p50 {:.2} ms (CPU time {:.1} % of the runtime's)",
            ms(&h_total, 0.5),
            ms(&h_total, 0.99),
            h_total.max() as f64 / 1e3,
            inferred as f64 / wall_s,
            ms(&h_infer, 0.5),
            ms(&h_read, 0.5),
            ms(&h_write, 0.5),
            100.0 * cpu_ratio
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
            {
                let m: Vec<String> = cam_topics
                    .iter()
                    .zip(&stats.camera_missing)
                    .filter(|(_, &n)| n > 0)
                    .map(|(c, n)| format!("{} {n}", c.name))
                    .collect();
                if m.is_empty() {
                    "none".into()
                } else {
                    m.join(", ")
                }
            }
        );
        for e in &stats.errors {
            println!("  {e}");
        }
    }
    Ok(())
}

/// What the reader hands the inference loop: the input messages read since the last
/// frame (to copy), then the frame — or the end of the recording.
enum Batch {
    Frame {
        copies: Vec<mcap::Message<'static>>,
        frame: RecordedFrame,
        sweeps: u64,
    },
    End {
        copies: Vec<mcap::Message<'static>>,
        result: Result<(), String>,
        sweeps: u64,
    },
}

/// One camera's outputs of a frame.
struct CameraDepth {
    depth: u16,
    confidence: u16,
    info: u16,
    log_time: u64,
    camera_info: CameraInfo,
    size: (u32, u32),
    values: Vec<f32>,
    confidence_values: Vec<f32>,
}

/// What the writer is asked, in order.
enum WriteJob {
    Copy(mcap::Message<'static>),
    /// nexo's topics of one frame.
    Frame(Vec<CameraDepth>),
    /// Everything is written: summary, rename.
    Finish,
}

type ReadResult = (StreamStats, u64, Histogram<u64>);

fn read_stage(
    mut stream: FrameStream,
    copy: bool,
    tx: crossbeam::channel::Sender<Batch>,
) -> ReadResult {
    let mut h = hist();
    let cpu0 = nexo::kernels::cpu::thread_cpu_ns();
    loop {
        let mut copies = Vec::new();
        let t = Instant::now();
        let next = stream.next_frame(&mut |m| {
            if copy {
                copies.push(m.clone());
            }
            Ok(())
        });
        let sweeps = stream.stats().sweeps;
        let batch = match next {
            Ok(Some(frame)) => {
                let _ = h.record((t.elapsed().as_micros() as u64).max(1));
                Batch::Frame {
                    copies,
                    frame,
                    sweeps,
                }
            }
            Ok(None) => Batch::End {
                copies,
                result: Ok(()),
                sweeps,
            },
            Err(e) => Batch::End {
                copies,
                result: Err(e.to_string()),
                sweeps,
            },
        };
        let end = matches!(batch, Batch::End { .. });
        if tx.send(batch).is_err() || end {
            break;
        }
    }
    let cpu = nexo::kernels::cpu::thread_cpu_ns() - cpu0;
    (stream.stats().clone(), cpu, h)
}

type WriteResult = Result<(Option<std::path::PathBuf>, u64, Histogram<u64>), String>;

fn write_stage(mut w: RecordingWriter, rx: crossbeam::channel::Receiver<WriteJob>) -> WriteResult {
    let mut h = hist();
    let cpu0 = nexo::kernels::cpu::thread_cpu_ns();
    let e = |e: RecordingError| e.to_string();
    for job in rx.iter() {
        match job {
            WriteJob::Copy(m) => w.copy(&m).map_err(e)?,
            WriteJob::Frame(cams) => {
                let t = Instant::now();
                for c in cams {
                    let (hd, (width, height), log) = (&c.camera_info.header, c.size, c.log_time);
                    let msg = encode_image_f32(hd, width, height, &c.values);
                    w.write(c.depth, log, log, &msg).map_err(e)?;
                    let msg = encode_image_f32(hd, width, height, &c.confidence_values);
                    w.write(c.confidence, log, log, &msg).map_err(e)?;
                    w.write(c.info, log, log, &c.camera_info.encode())
                        .map_err(e)?;
                }
                let _ = h.record((t.elapsed().as_micros() as u64).max(1));
            }
            WriteJob::Finish => {
                let path = w.finish().map_err(e)?;
                let cpu = nexo::kernels::cpu::thread_cpu_ns() - cpu0;
                return Ok((Some(path), cpu, h));
            }
        }
    }
    // No Finish: the run failed; dropping the writer removes the partial file.
    let cpu = nexo::kernels::cpu::thread_cpu_ns() - cpu0;
    Ok((None, cpu, h))
}
