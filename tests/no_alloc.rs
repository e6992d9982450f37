//! The frame loop's real-time invariants, measured with nexo's counting allocator:
//! after warm-up, nexo's own code makes no heap allocation per frame; tract's intermediates
//! are all served by the prefaulted pool (no system-allocator call, hence no mmap/munmap/brk
//! from the heap), and the inference thread takes no minor page faults.

use nexo::calib::{shipped_rig, Rig};
use nexo::synth::native::native_frames;
use nexo::{CameraImage, DepthOut, FrameView, ModelSource, Runtime, RuntimeConfig};

#[test]
fn a_thousand_frames_without_allocation_page_faults_or_memory_syscalls() {
    assert!(
        nexo::alloc::installed(),
        "the test needs the pool-allocator feature"
    );
    let front = shipped_rig("nuscenes").unwrap().cameras[0].resized(400, 225);
    let rig = Rig::new(vec![front]).unwrap();
    let frames = native_frames(&rig, 9, 4, (288, 160));
    let config = RuntimeConfig {
        pool_bytes: 256 << 20,
        warmup_frames: 3,
        ..Default::default()
    };
    let mut rt = Runtime::new(&ModelSource::Embedded(nexo::Precision::F32), &rig, config).unwrap();
    let mut depth = vec![0f32; rt.output_len()];
    let mut conf = vec![0f32; rt.output_len()];
    let mut native = vec![0f32; rt.native_output_len()];
    let views: Vec<Vec<CameraImage<'_>>> = frames
        .iter()
        .map(|f| vec![CameraImage::rgb(&f.images[0], 400, 225)])
        .collect();
    let pool0 = nexo::alloc::pool_stats();
    let (mut own, mut tract, mut system, mut faults) = (0u64, 0u64, 0u64, 0u64);
    let n = 1000;
    for i in 0..n {
        let f = &frames[i % frames.len()];
        let view = FrameView {
            cameras: &views[i % frames.len()],
            lidar: &f.lidar,
            lidar_stride: 5,
            timestamp_us: i as u64,
        };
        let out = DepthOut {
            depth: &mut depth,
            confidence: Some(&mut conf),
            native_depth: Some(&mut native),
        };
        let st = rt.infer(&view, out).unwrap();
        own += st.allocations.own;
        tract += st.allocations.tract;
        system += st.allocations.system;
        faults += st.minor_faults;
    }
    let pool1 = nexo::alloc::pool_stats();
    eprintln!(
        "{n} frames: nexo allocations {own}, tract allocations {tract} ({:.0}/frame, all from the pool), \
         system-allocator calls {system}, minor faults {faults}, pool peak {} MiB of {} MiB",
        tract as f64 / n as f64,
        pool1.peak >> 20,
        pool1.reserved >> 20
    );
    assert_eq!(own, 0, "nexo's own code allocated in the frame loop");
    assert_eq!(
        system, 0,
        "an allocation reached the system allocator (possible mmap/brk)"
    );
    assert_eq!(pool1.fallbacks, pool0.fallbacks);
    assert_eq!(faults, 0, "the inference thread took page faults");
    assert!(
        tract > 0,
        "tract's allocations are counted (the counter works)"
    );
}
