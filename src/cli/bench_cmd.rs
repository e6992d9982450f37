//! `nexo bench`: latency per stage and end to end (HdrHistogram), allocations and page
//! faults per frame, onnxruntime side by side on the same file/inputs/threads, the matmul
//! roofline, and (with `--instructions`) instruction counts per frame across LiDAR
//! densities under callgrind.

use std::path::PathBuf;
use std::process::Command;

use clap::Args;
use nexo::bench::{
    histogram, local_ratios, peer, plot, quantile, record, roofline, summary, Summary,
};
use nexo::calib::{resolve_rig, Rig};
use nexo::synth::native::native_frames;
use nexo::{CameraImage, DepthOut, FrameView, ModelSource, Runtime, RuntimeConfig};
use serde_json::{json, Value};

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// `f32`, `int8` (embedded) or a network ONNX path.
    #[arg(long, default_value = "f32")]
    model: String,
    #[arg(long, default_value = "nuscenes")]
    rig: String,
    /// Measured frames (after warm-up).
    #[arg(long, default_value_t = 200)]
    frames: usize,
    #[arg(long, default_value_t = 10)]
    warmup: usize,
    /// Threads per frame (nexo's inference thread and workers; onnxruntime's intra-op
    /// threads alike).
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
    /// Write a latency CDF (PNG).
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Skip the onnxruntime peer.
    #[arg(long)]
    no_peer: bool,
    /// Also resample depth to every camera's native size (part of postprocess).
    #[arg(long)]
    native: bool,
    /// `input` or `baked` ERPE.
    #[arg(long, default_value = "input")]
    erpe: String,
    /// Print tract's time per operator kind.
    #[arg(long)]
    profile: bool,
    /// With `--profile`, also print the N slowest nodes (name and operator).
    #[arg(long, default_value_t = 0)]
    profile_nodes: usize,
    /// Count instructions per frame under callgrind for 0, 1k, 34k and 300k LiDAR points
    /// (slow: minutes), on the first `--instructions-cameras` cameras of the rig.
    #[arg(long)]
    instructions: bool,
    #[arg(long, default_value_t = 1)]
    instructions_cameras: usize,
    /// Cores to pin the frame's threads to, comma-separated (the first: the inference
    /// thread).
    #[arg(long, value_delimiter = ',')]
    pin: Vec<usize>,
    /// Also run a second runtime with this many threads on the same frames, interleaved in
    /// blocks of 10 with the first (and onnxruntime): `threads_speedup` is its inference
    /// p50 over the first's, measured side by side.
    #[arg(long)]
    vs_threads: Option<usize>,
    /// Also run a second runtime with this model (f32, int8 or a path), same threads, on the
    /// same frames, interleaved in blocks of 10 with the first: `vs_model_ratio_*` is the
    /// first's p50 over the second's (`--model int8 --vs-model f32`: int8's speed against
    /// f32's, side by side).
    #[arg(long, conflicts_with = "vs_threads")]
    vs_model: Option<String>,
    /// The attention's products: `f32`, or `bf16` (where the CPU has AVX-512 BF16; see
    /// `RuntimeConfig::bf16_attention`). Default: `NEXO_BF16_ATTENTION`, else bf16 for an
    /// int8 network and f32 for an f32 one.
    #[arg(long, value_parser = ["f32", "bf16"])]
    attention: Option<String>,
    /// Also run a second runtime whose attention takes these products (`f32` or `bf16`): the
    /// same model, or `--vs-model`'s, interleaved as `--vs-model` is; `vs_model_ratio_*` is
    /// the first's p50 over the second's.
    #[arg(long, value_parser = ["f32", "bf16"], conflicts_with = "vs_threads")]
    vs_attention: Option<String>,
    /// A streaming network runs every frame as a reset frame (the same network without its
    /// past). Frames otherwise come 100 ms apart with an ego pose moving 1 m per frame, so
    /// that a streaming network uses its past on every frame.
    #[arg(long)]
    no_temporal: bool,
    /// Past LiDAR sweeps a streaming network keeps to fill in sparse anchors (0 = none).
    #[arg(long, default_value_t = nexo::runtime::PAST_SWEEPS_DEFAULT)]
    past_sweeps: usize,
    /// A streaming network alternates the anchor selection between frames that use the
    /// past (`RuntimeConfig::alternate_anchors`).
    #[arg(long)]
    alternate_anchors: bool,
    /// Replace each frame's LiDAR sweep by a synthetic cloud of this many points around the
    /// car (e.g. 300000: the runtime's cap, the worst case of the anchor stage).
    #[arg(long)]
    points: Option<usize>,
    /// Write one CSV line per measured frame of the first runtime (wall and CPU time per
    /// stage, in ns): the order of the slow frames, which percentiles do not show.
    #[arg(long)]
    trace: Option<PathBuf>,
}

/// Frames on each side of the window `cpu_time_vs_neighbours` compares a frame with.
const NEIGHBOURS: usize = 4;

/// Hidden helper run under callgrind: K frames with P synthetic LiDAR points.
#[derive(Args, Debug)]
pub struct FramesArgs {
    #[arg(long, default_value = "f32")]
    model: String,
    #[arg(long, default_value = "nuscenes")]
    rig: String,
    #[arg(long, default_value_t = 1)]
    cameras: usize,
    #[arg(long, default_value_t = 1)]
    frames: usize,
    #[arg(long, default_value_t = 34_000)]
    points: usize,
}

fn sub_rig(rig: &Rig, n: usize) -> Result<Rig, String> {
    Rig::new(
        rig.cameras
            .iter()
            .take(n.clamp(1, rig.len()))
            .cloned()
            .collect(),
    )
    .map_err(|e| e.to_string())
}

/// A deterministic LiDAR-like cloud of `n` points (rings around the car), stride 5.
fn synthetic_cloud(n: usize) -> Vec<f32> {
    let mut r = nexo::rng::Rng::new(n as u64);
    let mut v = Vec::with_capacity(n * 5);
    for i in 0..n {
        let az = r.range(-std::f64::consts::PI, std::f64::consts::PI);
        let d = r.range(2.0, 80.0);
        v.extend_from_slice(&[
            (d * az.cos()) as f32,
            (d * az.sin()) as f32,
            r.range(-1.5, 3.0) as f32,
            50.0,
            (i % 32) as f32,
        ]);
    }
    v
}

pub fn run_frames(a: FramesArgs) -> Result<(), String> {
    let rig = sub_rig(&resolve_rig(&a.rig).map_err(|e| e.to_string())?, a.cameras)?;
    let cfg = RuntimeConfig {
        warmup_frames: 0,
        pool_bytes: 256 << 20,
        measure_faults: false,
        native_output: false,
        ..Default::default()
    };
    let mut rt =
        Runtime::new(&ModelSource::parse(&a.model), &rig, cfg).map_err(|e| e.to_string())?;
    let frames = native_frames(&rig, 1, 1, (rt.info().input_width, rt.info().input_height));
    let cloud = synthetic_cloud(a.points);
    let cams: Vec<CameraImage<'_>> = frames[0]
        .images
        .iter()
        .zip(&rig.cameras)
        .map(|(i, c)| CameraImage::rgb(i, c.width, c.height))
        .collect();
    let mut depth = vec![0f32; rt.output_len()];
    for k in 0..a.frames {
        let view = FrameView {
            cameras: &cams,
            lidar: &cloud,
            lidar_stride: 5,
            timestamp_us: k as u64,
            ego_pose: None,
        };
        rt.infer(
            &view,
            DepthOut {
                depth: &mut depth,
                confidence: None,
                native_depth: None,
            },
        )
        .map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// Instructions inside `Runtime::infer` for `frames` frames (callgrind, collection toggled
/// on that function only).
fn callgrind_ir(a: &BenchArgs, points: usize, frames: usize) -> Result<u64, String> {
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    let out = std::env::temp_dir().join(format!(
        "nexo-cg-{}-{points}-{frames}.out",
        std::process::id()
    ));
    let st = Command::new("valgrind")
        .arg("--tool=callgrind")
        .arg(super::CALLGRIND_TOGGLE)
        .arg(format!("--callgrind-out-file={}", out.display()))
        .arg(&exe)
        .args(["frames", "--model", &a.model, "--rig", &a.rig])
        .args([
            "--cameras",
            &a.instructions_cameras.to_string(),
            "--frames",
            &frames.to_string(),
            "--points",
            &points.to_string(),
        ])
        .output()
        .map_err(|e| format!("valgrind: {e}"))?;
    if !st.status.success() {
        return Err(format!(
            "callgrind run failed: {}",
            String::from_utf8_lossy(&st.stderr)
        ));
    }
    let text = std::fs::read_to_string(&out).map_err(|e| e.to_string())?;
    let _ = std::fs::remove_file(&out);
    text.lines()
        .find_map(|l| {
            l.strip_prefix("totals:")
                .or_else(|| l.strip_prefix("summary:"))
        })
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| "no totals in the callgrind output".into())
}

fn s_json(s: &Summary) -> Value {
    json!({"p50_ms": s.p50_ms, "p99_ms": s.p99_ms, "p999_ms": s.p999_ms, "max_ms": s.max_ms, "mean_ms": s.mean_ms})
}

fn spread_json(s: roofline::Spread) -> Value {
    json!({"first": s.first, "min": s.min, "median": s.median, "max": s.max, "samples": s.samples})
}

pub fn run(a: BenchArgs) -> Result<(), String> {
    let rig = resolve_rig(&a.rig).map_err(|e| e.to_string())?;
    let config = RuntimeConfig {
        threads: a.threads,
        temporal: !a.no_temporal,
        past_sweeps: a.past_sweeps,
        alternate_anchors: a.alternate_anchors,
        erpe_mode: super::infer_cmd::parse_erpe(&a.erpe)?,
        native_output: a.native,
        pin: a.pin.clone(),
        ..Default::default()
    };
    let config = RuntimeConfig {
        bf16_attention: a
            .attention
            .as_deref()
            .map_or(config.bf16_attention, |p| Some(p == "bf16")),
        ..config
    };
    let source = ModelSource::parse(&a.model);
    let say = |m: &str| {
        if !a.json {
            eprintln!("{m}");
        }
    };
    say(&format!(
        "loading {} for {} cameras, {} thread(s) ...",
        source.describe(),
        rig.len(),
        a.threads
    ));
    let mut other = match a.vs_threads {
        Some(t) => Some(
            Runtime::new(
                &source,
                &rig,
                RuntimeConfig {
                    threads: t,
                    pin: Vec::new(),
                    ..config.clone()
                },
            )
            .map_err(|e| e.to_string())?,
        ),
        None if a.vs_model.is_some() || a.vs_attention.is_some() => {
            let model = a
                .vs_model
                .as_deref()
                .map_or(source.clone(), ModelSource::parse);
            let bf16_attention = a
                .vs_attention
                .as_deref()
                .map_or(config.bf16_attention, |p| Some(p == "bf16"));
            Some(
                Runtime::new(
                    &model,
                    &rig,
                    RuntimeConfig {
                        bf16_attention,
                        ..config.clone()
                    },
                )
                .map_err(|e| e.to_string())?,
            )
        }
        None => None,
    };
    let mut rt = Runtime::new(&source, &rig, config).map_err(|e| e.to_string())?;
    let info = rt.info().clone();
    let (w, h) = (info.input_width, info.input_height);
    let frames = native_frames(&rig, 11, 4, (w * 2, h * 2));
    let views: Vec<Vec<CameraImage<'_>>> = frames
        .iter()
        .map(|f| {
            f.images
                .iter()
                .zip(&rig.cameras)
                .map(|(i, c)| CameraImage::rgb(i, c.width, c.height))
                .collect()
        })
        .collect();
    let cloud = a.points.map(synthetic_cloud);
    let n = rt.output_len();
    let mut depth = vec![0f32; n];
    let mut conf = vec![0f32; n];
    let mut native = vec![0f32; rt.native_output_len()];
    let mut infer = |rt: &mut Runtime, i: usize| {
        let f = &frames[i % frames.len()];
        let mut pose = frames[0].ego_pose;
        pose.translation[0] -= i as f64;
        let view = FrameView {
            cameras: &views[i % frames.len()],
            lidar: cloud.as_deref().unwrap_or(&f.lidar),
            lidar_stride: 5,
            timestamp_us: 1_000_000 + i as u64 * 100_000,
            ego_pose: Some(pose),
        };
        let out = DepthOut {
            depth: &mut depth,
            confidence: Some(&mut conf),
            native_depth: if a.native { Some(&mut native) } else { None },
        };
        rt.infer(&view, out).map_err(|e| e.to_string())
    };
    for i in 0..a.warmup.max(1) {
        infer(&mut rt, i)?;
        if let Some(o) = other.as_mut() {
            infer(o, i)?;
        }
    }

    say("probing the matmul peak ...");
    // nexo's integer kernel, probed only where an int8 network runs on it, with the weight
    // width of the network's layers (AVX2 runs 7- and 8-bit weights differently). Sampled
    // once here and again after every block of frames (`bench::roofline`).
    let int8_bits =
        (info.int8_linears > 0).then_some(if info.int8_narrow_linears == info.int8_linears {
            7
        } else {
            8
        });
    let mut probe = roofline::PeakProbe::new(a.threads, int8_bits)
        .and_then(|mut p| p.sample(roofline::REPS).map(|()| p))
        .ok();
    let mut sampling = probe.is_some();
    let (f32_ops, int_ops) = rt
        .network()
        .operations(rig.len())
        .map_err(|e| e.to_string())?;
    let gflop = (f32_ops + int_ops) / 1e9;

    // The onnxruntime peer on the same file and the same input tensors.
    let mut peer_note = None;
    let mut ort = None;
    if a.no_peer {
        peer_note = Some("skipped (--no-peer)".to_string());
    } else {
        match peer::available() {
            Err(e) => peer_note = Some(e),
            Ok(ver) => {
                let model_file = match &source {
                    ModelSource::Files { network, .. } => network.clone(),
                    ModelSource::Embedded(_) | ModelSource::Bytes { .. } => {
                        let ((_, bytes), _) = source.read().map_err(|e| e.to_string())?;
                        let p = std::env::temp_dir().join(format!(
                            "nexo-bench-{}-{}.onnx",
                            std::process::id(),
                            info.precision.name()
                        ));
                        std::fs::write(&p, bytes).map_err(|e| e.to_string())?;
                        p
                    }
                };
                let inputs: Vec<(&str, Vec<usize>, Vec<f32>)> = rt
                    .network_inputs()
                    .iter()
                    .map(|(name, t)| {
                        let data = t
                            .try_as_plain_ram()
                            .and_then(|v| v.as_slice::<f32>().map(|s| s.to_vec()))
                            .unwrap_or_default();
                        (*name, t.shape().to_vec(), data)
                    })
                    .collect();
                say(&format!(
                    "starting onnxruntime {ver} on {} ...",
                    model_file.display()
                ));
                ort = Some(peer::OrtPeer::start(&model_file, &inputs, a.threads)?);
            }
        }
    }

    let mut stage_h = [histogram(), histogram(), histogram(), histogram()];
    let mut stage_cpu = [histogram(), histogram(), histogram(), histogram()];
    let mut e2e = histogram();
    let mut e2e_cpu = histogram();
    let mut ort_h = histogram();
    let (mut other_inf, mut other_e2e) = (histogram(), histogram());
    let (mut e2e_ms, mut ort_ms) = (Vec::new(), Vec::new());
    let (mut allocs, mut tract_allocs, mut system, mut faults) = (0u64, 0u64, 0u64, 0u64);
    let mut anchors_selected = (u32::MAX, 0u32);
    let mut past_selected = (u32::MAX, 0u32);
    // Reserved before the loop: the trace is written after it.
    let mut trace: Vec<nexo::FrameStats> =
        Vec::with_capacity(if a.trace.is_some() { a.frames } else { 0 });
    let mut cpu_ns: Vec<u64> = Vec::with_capacity(a.frames);
    let block = 10;
    let ticks0 = nexo::bench::steal::read();
    let t0 = std::time::Instant::now();
    let mut nexo_time = 0f64;
    let mut done = 0;
    say(&format!(
        "running {} frames{} ...",
        a.frames,
        if ort.is_some() {
            " interleaved with onnxruntime in blocks of 10"
        } else {
            ""
        }
    ));
    while done < a.frames {
        let k = block.min(a.frames - done);
        for i in 0..k {
            let st = infer(&mut rt, done + i)?;
            for (hh, ns) in stage_h.iter_mut().zip([
                st.preprocess_ns,
                st.anchors_ns,
                st.inference_ns,
                st.postprocess_ns,
            ]) {
                record(hh, ns);
            }
            for (hh, ns) in stage_cpu.iter_mut().zip([
                st.cpu.preprocess_ns,
                st.cpu.anchors_ns,
                st.cpu.inference_ns,
                st.cpu.postprocess_ns,
            ]) {
                record(hh, ns);
            }
            record(&mut e2e, st.total_ns);
            record(&mut e2e_cpu, st.cpu.total_ns);
            cpu_ns.push(st.cpu.total_ns);
            if a.trace.is_some() {
                trace.push(st);
            }
            e2e_ms.push(st.total_ns as f64 / 1e6);
            nexo_time += st.total_ns as f64 / 1e9;
            allocs += st.allocations.own;
            tract_allocs += st.allocations.tract;
            system += st.allocations.system;
            faults += st.minor_faults;
            anchors_selected = (
                anchors_selected.0.min(st.anchors.selected),
                anchors_selected.1.max(st.anchors.selected),
            );
            past_selected = (
                past_selected.0.min(st.anchors.past_selected),
                past_selected.1.max(st.anchors.past_selected),
            );
        }
        if let Some(o) = other.as_mut() {
            for i in 0..k {
                let st = infer(o, done + i)?;
                record(&mut other_inf, st.inference_ns);
                record(&mut other_e2e, st.total_ns);
            }
        }
        if let Some(p) = ort.as_mut() {
            for ns in p.run(k)? {
                record(&mut ort_h, ns);
                ort_ms.push(ns as f64 / 1e6);
            }
        }
        // A sample that fails ends the sampling; the samples taken so far still count.
        if let Some(p) = probe.as_mut().filter(|_| sampling) {
            sampling = p.sample(roofline::REPS).is_ok();
        }
        done += k;
    }
    let wall = t0.elapsed().as_secs_f64();
    let steal = ticks0
        .zip(nexo::bench::steal::read())
        .and_then(|(a, b)| nexo::bench::steal::fraction(a, b));
    let peak_f32_spread = probe.as_ref().and_then(|p| p.f32_peak());
    let peak_i8_spread = probe.as_ref().and_then(|p| p.int8_peak());
    let peak_f32 = peak_f32_spread.map(|s| s.median);
    let peak_i8 = peak_i8_spread.map(|s| s.median);
    if let Some(path) = &a.trace {
        write_trace(path, &trace)?;
    }
    let frames_n = a.frames.max(1) as f64;
    let stages: Vec<Summary> = stage_h.iter().map(summary).collect();
    let stages_cpu: Vec<Summary> = stage_cpu.iter().map(summary).collect();
    let total = summary(&e2e);
    let total_cpu = summary(&e2e_cpu);
    let local = local_ratios(&cpu_ns, NEIGHBOURS);
    let stage_json = |i: usize| {
        let mut v = s_json(&stages[i]);
        v["cpu_time"] = s_json(&stages_cpu[i]);
        v
    };
    let inference = stages[2];
    let achieved = gflop / (inference.p50_ms / 1e3);
    // The time the network's operations would take at the probed peaks (the integer ones at
    // nexo's int8 kernel's, or at the f32 peak where they run the f32 kernels), over the
    // measured inference time.
    let roofline_fraction = peak_f32.map(|pf| {
        let int_peak = peak_i8.unwrap_or(pf);
        (f32_ops / (pf * 1e9) + int_ops / (int_peak * 1e9)) / (inference.p50_ms / 1e3)
    });
    let mut j = json!({
        "model": source.describe(),
        "precision": info.precision.name(),
        "rig": a.rig,
        "cameras": rig.len(),
        "input_size": format!("{w}x{h}"),
        "host": nexo::bench::host::describe(),
        "threads": a.threads,
        "pin": info.pin,
        "tract_threads": "1 (tract's executor single-threaded; nexo's operators on the pool)",
        "erpe_mode": format!("{:?}", info.erpe_mode).to_lowercase(),
        "frames": a.frames,
        "lidar_points": a.points.map_or("the synthetic frames' sweeps (~34k)".to_string(), |p| p.to_string()),
        "p50_ms": total.p50_ms, "p99_ms": total.p99_ms, "p999_ms": total.p999_ms, "max_ms": total.max_ms, "mean_ms": total.mean_ms,
        "fps": frames_n / nexo_time,
        "tail_ratio_p999_p50": total.p999_ms / total.p50_ms,
        "allocs_per_frame": allocs as f64 / frames_n,
        "tract_allocs_per_frame": tract_allocs as f64 / frames_n,
        "system_allocs_per_frame": system as f64 / frames_n,
        "minor_faults_per_frame": faults as f64 / frames_n,
        // Anchors taken per frame (all cameras), least and most: with every anchor slot
        // filled the anchor stage and SMA do their most work.
        "anchors_selected": {"min": anchors_selected.0, "max": anchors_selected.1,
            "capacity": info.anchors * rig.len(),
            // Of them, from past sweeps (a streaming network, cameras the sweep leaves short).
            "from_past_sweeps": {"min": past_selected.0, "max": past_selected.1}},
        "cpu_time": s_json(&total_cpu),
        // The share of the machine's CPU ticks the hypervisor took from the first timed
        // frame to the last (the peer's and the probe's turns between blocks included;
        // `/proc/stat`; null where the kernel does not say): a 2-thread figure read with
        // steal time is the host's state as much as nexo's.
        "host_steal_fraction": steal,
        "cpu_tail_ratio_p999_p50": total_cpu.p999_ms / total_cpu.p50_ms,
        "cpu_time_vs_neighbours": {
            "window_frames": 2 * NEIGHBOURS + 1,
            "p50": quantile(&local, 0.5), "p99": quantile(&local, 0.99),
            "p999": quantile(&local, 0.999), "max": quantile(&local, 1.0),
        },
        "stages": {
            "preprocess": stage_json(0), "anchors": stage_json(1),
            "inference": stage_json(2), "postprocess": stage_json(3),
        },
        "model_gflop": gflop,
        "achieved_gflops": achieved,
        // The medians of the peaks sampled before the frames and after each block of them,
        // and their spread over the run.
        "peak_f32_gflops": peak_f32,
        "peak_int8_gops": peak_i8,
        "peak_samples": {
            "reps_per_sample": roofline::REPS,
            "f32_gflops": peak_f32_spread.map(spread_json),
            "int8_gops": peak_i8_spread.map(spread_json),
        },
        "roofline_fraction": roofline_fraction,
        "model_int_gop": int_ops / 1e9,
        // The resampling passes of the preprocessing and the native-size depth
        // (`kernels::resample`).
        "resample_kernel": format!("{:?}", nexo::kernels::resample::path()).to_lowercase(),
        // The SIMD build of nexo's kernels (attention, anchor prior, convolutions, linear),
        // chosen at run time for this CPU.
        "kernel_path": format!("{:?}", info.kernel_path).to_lowercase(),
        "attention_kernel": format!("{:?}", nexo::kernels::attention::KernelPath::detect()),
        // Kernel choice (docs/performance.md, levers 2 and 4): nexo's fused attention nodes in the plan,
        // and the CPU kind tract's matmul cost model was told to assume (auto = CPUID).
        "fused_attention_nodes": info.fused_attention_nodes,
        "fused_prior_nodes": info.fused_prior_nodes,
        "fused_sample_nodes": info.fused_sample_nodes,
        "fused_anchor_bias_nodes": info.fused_anchor_bias_nodes,
        "fused_depth_to_space_nodes": info.fused_depth_to_space_nodes,
        "fused_map_chain_nodes": info.fused_map_chain_nodes,
        "standalone_layer_norm_nodes": info.standalone_layer_norm_nodes,
        "fused_conv_nodes": info.fused_conv_nodes,
        "fused_up_stages": info.fused_up_stages,
        "fused_linear_nodes": info.fused_linear_nodes,
        "fused_layer_norm_nodes": info.fused_layer_norm_nodes,
        "grouped_linear_layers": info.grouped_linear_layers,
        "int8_linears": info.int8_linears,
        "int8_kernel": info.int8_kernel,
        "int8_narrow_linears": info.int8_narrow_linears,
        "int8_convs": info.int8_convs,
        "int8_attention_nodes": info.int8_attention_nodes,
        "int8_scores_kernel": info.int8_scores_kernel,
        "bf16_attention_nodes": info.bf16_attention_nodes,
        "bf16_attention_kernel": info.bf16_attention_kernel,
        // A streaming network: the past's memory, and the frames that used it (all of the
        // timed ones unless --no-temporal).
        "streaming": info.streaming,
        "past_bytes": info.past_bytes,
        "past_sweeps": info.past_sweeps,
        "alternate_anchors": info.alternate_anchors,
        "past_sweep_bytes": info.past_sweep_bytes,
        "camera_mask": info.camera_mask,
        "anchor_age": info.anchor_age,
        "stream_frames_with_past": rt.stream_counters().get(nexo::StreamStatus::Past),
        "tract_x86_kind": std::env::var("TRACT_X86_KIND").unwrap_or_else(|_| "auto".into()),
        "pool_reserved_mib": info.pool_reserved >> 20,
        "wall_s": wall,
    });
    if ort.is_some() {
        let o = summary(&ort_h);
        j["ort_p50_ms"] = json!(o.p50_ms);
        j["ort_p99_ms"] = json!(o.p99_ms);
        j["ort_p999_ms"] = json!(o.p999_ms);
        j["ort_max_ms"] = json!(o.max_ms);
        j["ort_providers"] = json!(ort.as_ref().map(|p| p.providers.clone()));
        // The peer's workers spin inside its runs only (`session.force_spinning_stop`):
        // spinning between runs would take cores from the runtime under measurement.
        j["ort_spinning"] = json!("within runs only");
        // Model execution against model execution: nexo's inference stage vs one
        // onnxruntime run on the same tensors.
        j["vs_onnxruntime_p50"] = json!(inference.p50_ms / o.p50_ms);
        j["vs_onnxruntime_p99"] = json!(inference.p99_ms / o.p99_ms);
        j["vs_onnxruntime_p999"] = json!(inference.p999_ms / o.p999_ms);
        j["vs_onnxruntime_e2e_p50"] = json!(total.p50_ms / o.p50_ms);
    } else {
        j["onnxruntime"] = json!(peer_note.clone().unwrap_or_default());
    }
    drop(ort);
    if let Some(t) = a.vs_threads {
        let (oi, oe) = (summary(&other_inf), summary(&other_e2e));
        j["vs_threads"] = json!({
            "threads": t,
            "inference": s_json(&oi),
            "end_to_end": s_json(&oe),
        });
        // How much faster `--threads` is than `--vs-threads`, same frames, same run.
        j["threads_speedup_inference_p50"] = json!(oi.p50_ms / inference.p50_ms);
        j["threads_speedup_e2e_p50"] = json!(oe.p50_ms / total.p50_ms);
    }
    if let (None, Some(o)) = (a.vs_threads, other.as_ref()) {
        let (oi, oe) = (summary(&other_inf), summary(&other_e2e));
        j["vs_model"] = json!({
            "model": a.vs_model.as_deref().unwrap_or(&a.model),
            "precision": o.info().precision.name(),
            "bf16_attention_nodes": o.info().bf16_attention_nodes,
            "inference": s_json(&oi),
            "end_to_end": s_json(&oe),
        });
        // This model's time over the other's, same frames, same run.
        j["vs_model_ratio_inference_p50"] = json!(inference.p50_ms / oi.p50_ms);
        j["vs_model_ratio_e2e_p50"] = json!(total.p50_ms / oe.p50_ms);
    }

    if a.instructions {
        say("counting instructions per frame under callgrind (slow) ...");
        let mut per = serde_json::Map::new();
        let mut counts = Vec::new();
        for points in [0usize, 1_000, 34_000, 300_000] {
            let one = callgrind_ir(&a, points, 1)?;
            let two = callgrind_ir(&a, points, 2)?;
            let f = two.saturating_sub(one);
            counts.push(f as f64);
            per.insert(points.to_string(), json!(f));
            say(&format!("  {points:>7} points: {f} instructions per frame"));
        }
        let (lo, hi) = counts
            .iter()
            .fold((f64::INFINITY, 0f64), |(l, h), &c| (l.min(c), h.max(c)));
        j["instructions_per_frame"] = Value::Object(per);
        j["instructions_cameras"] = json!(a.instructions_cameras.min(rig.len()));
        j["instructions_spread"] = json!((hi - lo) / lo);
    }

    // Goals (issue: latency benches) and how far off each is.
    let mut goals = serde_json::Map::new();
    if let Some(r) = j["vs_onnxruntime_p50"].as_f64() {
        goals.insert(
            "vs_onnxruntime_p50_le_0.8".into(),
            json!({"met": r <= 0.8, "value": r}),
        );
        if let Some(r999) = j["vs_onnxruntime_p999"].as_f64() {
            goals.insert(
                "p999_ratio_below_p50_ratio".into(),
                json!({"met": r999 < r, "value": r999}),
            );
        }
    }
    let tail = total.p999_ms / total.p50_ms;
    goals.insert(
        "tail_p999_over_p50_le_1.10".into(),
        json!({"met": tail <= 1.10, "value": tail}),
    );
    let cpu_tail = total_cpu.p999_ms / total_cpu.p50_ms;
    goals.insert(
        "cpu_time_p999_over_p50_le_1.05".into(),
        json!({"met": cpu_tail <= 1.05, "value": cpu_tail}),
    );
    // The same spread with the host's slow regimes taken out (`local_ratios`): a frame
    // against the 9 around it.
    // (No verdict from a run shorter than one window.)
    if !local.is_empty() {
        let local_max = quantile(&local, 1.0);
        goals.insert(
            "cpu_time_vs_neighbours_max_le_1.05".into(),
            json!({"met": local_max <= 1.05, "value": local_max}),
        );
    }
    goals.insert(
        "zero_allocations".into(),
        json!({"met": allocs == 0, "value": allocs as f64 / frames_n}),
    );
    goals.insert(
        "zero_page_faults".into(),
        json!({"met": faults == 0, "value": faults as f64 / frames_n}),
    );
    // int8 against f32 side by side (`--model int8 --vs-model f32`), and against
    // onnxruntime on the same int8 file.
    if info.precision.name() == "int8" {
        if let (Some(r), Some("f32")) = (
            j["vs_model_ratio_inference_p50"].as_f64(),
            j["vs_model"]["precision"].as_str(),
        ) {
            goals.insert(
                "int8_over_f32_inference_p50_le_0.7".into(),
                json!({"met": r <= 0.7, "value": r}),
            );
        }
        if let Some(r) = j["vs_onnxruntime_p50"].as_f64() {
            goals.insert(
                "int8_vs_onnxruntime_int8_p50_le_0.6".into(),
                json!({"met": r <= 0.6, "value": r}),
            );
        }
    }
    if let Some(sp) = j["instructions_spread"].as_f64() {
        goals.insert(
            "instructions_spread_le_0.001".into(),
            json!({"met": sp <= 0.001, "value": sp}),
        );
    }
    j["goals"] = Value::Object(goals);

    if let Some(p) = &a.plot {
        let mut series = vec![("nexo end-to-end", [200u8, 40, 40], e2e_ms.clone())];
        if !ort_ms.is_empty() {
            series.push(("onnxruntime run", [40, 80, 200], ort_ms.clone()));
        }
        plot::write_cdf(p, &series).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&j).map_err(|e| e.to_string())?
        );
    } else {
        print_table(&j, &stages, &total);
        if let Some(note) = peer_note {
            println!("onnxruntime peer: {note}");
        }
        if let Some(p) = &a.plot {
            println!(
                "latency CDF (red: nexo end-to-end, blue: onnxruntime run): {}",
                p.display()
            );
        }
    }
    if a.profile {
        super::infer_cmd::print_profile(&mut rt, 20, a.profile_nodes)?;
    }
    Ok(())
}

fn write_trace(path: &std::path::Path, frames: &[nexo::FrameStats]) -> Result<(), String> {
    use std::fmt::Write as _;
    let mut out = String::from(
        "frame,preprocess_ns,anchors_ns,inference_ns,postprocess_ns,total_ns,\
         cpu_preprocess_ns,cpu_anchors_ns,cpu_inference_ns,cpu_postprocess_ns,cpu_total_ns\n",
    );
    for (i, s) in frames.iter().enumerate() {
        let c = &s.cpu;
        let _ = writeln!(
            out,
            "{i},{},{},{},{},{},{},{},{},{},{}",
            s.preprocess_ns,
            s.anchors_ns,
            s.inference_ns,
            s.postprocess_ns,
            s.total_ns,
            c.preprocess_ns,
            c.anchors_ns,
            c.inference_ns,
            c.postprocess_ns,
            c.total_ns
        );
    }
    std::fs::write(path, out).map_err(|e| format!("writing the trace {}: {e}", path.display()))
}

fn print_table(j: &Value, stages: &[Summary], total: &Summary) {
    println!(
        "{} ({}), {} cameras at {}, {} thread(s), {} frames",
        j["model"].as_str().unwrap_or(""),
        j["precision"].as_str().unwrap_or(""),
        j["cameras"],
        j["input_size"].as_str().unwrap_or(""),
        j["threads"],
        j["frames"]
    );
    let host = &j["host"];
    println!(
        "host: {} ({}), kernels {}",
        host["cpu_model"].as_str().unwrap_or("unknown"),
        host["cpu_family"].as_str().unwrap_or("unknown"),
        j["kernel_path"].as_str().unwrap_or("unknown")
    );
    if j["precision"].as_str() == Some("int8") {
        match j["int8_linears"].as_u64() {
            Some(n) if n > 0 => println!(
                "int8: {n} quantized products on the {} integer kernel, {} of them with 7-bit weights; {} quantized convolutions",
                j["int8_kernel"].as_str().unwrap_or(""),
                j["int8_narrow_linears"],
                j["int8_convs"]
            ),
            _ => println!(
                "int8: no SIMD integer kernel on this CPU (or NEXO_FUSED_LINEAR=0): the \
                 quantized products run the f32 kernels on the int8 weights"
            ),
        }
        match j["int8_attention_nodes"].as_u64() {
            Some(n) if n > 0 => println!(
                "int8: {n} attention nodes with integer scores on the {} kernel",
                j["int8_scores_kernel"].as_str().unwrap_or("")
            ),
            _ => println!("int8: the attention's scores in f32"),
        }
    }
    if let Some(n) = j["bf16_attention_nodes"].as_u64().filter(|n| *n > 0) {
        println!(
            "attention: {n} nodes with bf16 products on the {} kernel",
            j["bf16_attention_kernel"].as_str().unwrap_or("")
        );
    }
    println!(
        "{:<12} {:>9} {:>9} {:>9} {:>9}",
        "stage", "p50 ms", "p99 ms", "p99.9 ms", "max ms"
    );
    for (name, s) in ["preprocess", "anchors", "inference", "postprocess"]
        .iter()
        .zip(stages)
        .chain([(&"end-to-end", total)])
    {
        println!(
            "{:<12} {:>9.2} {:>9.2} {:>9.2} {:>9.2}",
            name, s.p50_ms, s.p99_ms, s.p999_ms, s.max_ms
        );
    }
    if let Some(o) = j["ort_p50_ms"].as_f64() {
        println!(
            "{:<12} {:>9.2} {:>9.2} {:>9.2} {:>9.2}   (same file, inputs, threads; interleaved)",
            "onnxruntime",
            o,
            j["ort_p99_ms"].as_f64().unwrap_or(0.0),
            j["ort_p999_ms"].as_f64().unwrap_or(0.0),
            j["ort_max_ms"].as_f64().unwrap_or(0.0)
        );
        println!(
            "nexo inference / onnxruntime: p50 {:.2}×, p99 {:.2}×, p99.9 {:.2}×",
            j["vs_onnxruntime_p50"].as_f64().unwrap_or(0.0),
            j["vs_onnxruntime_p99"].as_f64().unwrap_or(0.0),
            j["vs_onnxruntime_p999"].as_f64().unwrap_or(0.0)
        );
    }
    if let Some(r) = j["vs_model_ratio_inference_p50"].as_f64() {
        println!(
            "the second runtime ({}, {}, {} attention nodes with bf16 products): inference p50 {:.2} ms; this one over it {r:.3}×",
            j["vs_model"]["model"].as_str().unwrap_or(""),
            j["vs_model"]["precision"].as_str().unwrap_or(""),
            j["vs_model"]["bf16_attention_nodes"],
            j["vs_model"]["inference"]["p50_ms"].as_f64().unwrap_or(0.0)
        );
    }
    if let Some(r) = j["threads_speedup_inference_p50"].as_f64() {
        println!(
            "the second runtime ({} thread(s)): inference p50 {:.2} ms; this one is {r:.3}× as fast",
            j["vs_threads"]["threads"],
            j["vs_threads"]["inference"]["p50_ms"].as_f64().unwrap_or(0.0)
        );
    }
    println!(
        "{:.1} frames/s; allocations/frame {} (tract {:.0}, from the pool; system {}); minor faults/frame {}",
        j["fps"].as_f64().unwrap_or(0.0),
        j["allocs_per_frame"],
        j["tract_allocs_per_frame"].as_f64().unwrap_or(0.0),
        j["system_allocs_per_frame"],
        j["minor_faults_per_frame"]
    );
    println!(
        "CPU time: p99.9/p50 {:.3}; {}",
        j["cpu_tail_ratio_p999_p50"].as_f64().unwrap_or(0.0),
        match (
            j["cpu_time_vs_neighbours"]["p99"].as_f64(),
            j["cpu_time_vs_neighbours"]["max"].as_f64(),
        ) {
            (Some(p99), Some(max)) => format!(
                "a frame against the {} around it: p99 {p99:.3}, max {max:.3}",
                j["cpu_time_vs_neighbours"]["window_frames"]
            ),
            _ => format!(
                "too few frames to compare each with the {} around it",
                j["cpu_time_vs_neighbours"]["window_frames"]
            ),
        }
    );
    println!(
        "model {:.2} GFLOP; achieved {:.1} GFLOP/s; matmul peak f32 (tract) {:.1} GFLOP/s, int8 (nexo's kernel) {} GOP/s; roofline fraction {}",
        j["model_gflop"].as_f64().unwrap_or(0.0),
        j["achieved_gflops"].as_f64().unwrap_or(0.0),
        j["peak_f32_gflops"].as_f64().unwrap_or(0.0),
        j["peak_int8_gops"].as_f64().map_or("n/a".into(), |v| format!("{v:.1}")),
        j["roofline_fraction"].as_f64().map_or("n/a".into(), |v| format!("{v:.3}"))
    );
    if let Some(st) = j["host_steal_fraction"].as_f64() {
        println!(
            "host steal time over the frames: {:.1} % of the CPUs' ticks",
            100.0 * st
        );
    }
    if let Some(f) = j["peak_samples"]["f32_gflops"].as_object() {
        println!(
            "  f32 peak: median of {} samples through the run, {:.1}–{:.1} GFLOP/s (before the frames {:.1})",
            f["samples"],
            f["min"].as_f64().unwrap_or(0.0),
            f["max"].as_f64().unwrap_or(0.0),
            f["first"].as_f64().unwrap_or(0.0)
        );
    }
    if let Some(sp) = j["instructions_spread"].as_f64() {
        println!(
            "instructions per frame across LiDAR densities: {} (spread {:.4} %)",
            j["instructions_per_frame"],
            sp * 100.0
        );
    }
    if let Some(g) = j["goals"].as_object() {
        for (k, v) in g {
            println!(
                "goal {k}: {} ({:.4})",
                if v["met"].as_bool() == Some(true) {
                    "met"
                } else {
                    "NOT met"
                },
                v["value"].as_f64().unwrap_or(f64::NAN)
            );
        }
    }
}
