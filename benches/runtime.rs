//! Throughput micro-benches of the runtime: one 6-camera `infer` with the ERPE table fed as
//! an input and baked into the graph (side by side, same frames), and the preprocessing of
//! one 1600×900 camera (the same image again, and twelve in turn). Latency percentiles come from `nexo bench`; these are for
//! comparing code changes.

use criterion::{criterion_group, criterion_main, Criterion};
use nexo::calib::shipped_rig;
use nexo::runtime::{ErpeMode, ImageResampler};
use nexo::synth::native::native_frames;
use nexo::{CameraImage, DepthOut, FrameView, ModelSource, Precision, Runtime, RuntimeConfig};

fn benches(c: &mut Criterion) {
    let rig = shipped_rig("nuscenes").unwrap();
    let frames = native_frames(&rig, 21, 2, (576, 320));
    let views: Vec<Vec<CameraImage<'_>>> = frames
        .iter()
        .map(|f| {
            f.images
                .iter()
                .map(|i| CameraImage::rgb(i, 1600, 900))
                .collect()
        })
        .collect();

    let mut g = c.benchmark_group("infer_6cam_288x160");
    g.sample_size(10);
    for mode in [ErpeMode::Input, ErpeMode::Baked] {
        let cfg = RuntimeConfig {
            erpe_mode: mode,
            native_output: false,
            ..Default::default()
        };
        let mut rt = Runtime::new(&ModelSource::Embedded(Precision::F32), &rig, cfg).unwrap();
        let mut depth = vec![0f32; rt.output_len()];
        let mut i = 0usize;
        g.bench_function(format!("erpe_{mode:?}").to_lowercase(), |b| {
            b.iter(|| {
                i += 1;
                let f = &frames[i % 2];
                let view = FrameView {
                    cameras: &views[i % 2],
                    lidar: &f.lidar,
                    lidar_stride: 5,
                    timestamp_us: 0,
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
                .unwrap()
                .total_ns
            })
        });
    }
    g.finish();

    let mut r = ImageResampler::new(1600, 900, 288, 160);
    let img = CameraImage::rgb(&frames[0].images[0], 1600, 900);
    let mut out = vec![0f32; 3 * 288 * 160];
    c.bench_function("preprocess_1600x900_to_288x160", |b| {
        b.iter(|| r.run(&img, [0.485, 0.456, 0.406], [0.229, 0.224, 0.225], &mut out))
    });
    // The runtime's case: six cameras of one frame, then the six of the next — images the
    // caches have not seen (52 MB in all), as a live stream's are.
    let mut next = 0usize;
    c.bench_function("preprocess_1600x900_to_288x160_12_images_round", |b| {
        b.iter(|| {
            let f = &views[(next / 6) % 2];
            r.run(
                &f[next % 6],
                [0.485, 0.456, 0.406],
                [0.229, 0.224, 0.225],
                &mut out,
            );
            next += 1;
        })
    });
}

criterion_group!(runtime, benches);
criterion_main!(runtime);
