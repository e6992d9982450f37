//! The frame loop's real-time invariants, measured with nexo's counting allocator:
//! after warm-up, nexo's own code makes no heap allocation per frame; tract's intermediates
//! are all served by the prefaulted pool (no system-allocator call, hence no mmap/munmap/brk
//! from the heap), and the frame's threads take no minor page faults — at one thread and at
//! two.
//!
//! Under qemu-user (`ci/aarch64.sh`), `getrusage` reports the faults of qemu's host threads,
//! its code translation included, so there the page-fault half is asserted on the guest's
//! own first touches of memory, counted by the `pagetouch` plugin of `ci/qemu-insn` (see
//! [`guest_pages`]); the host count is printed beside it.

use nexo::calib::{shipped_rig, Rig};
use nexo::synth::native::native_frames;
use nexo::{CameraImage, DepthOut, FrameView, ModelSource, Runtime, RuntimeConfig};

/// The frame count of a test: `n`, or fewer where `NEXO_TEST_FRAMES` says so — under
/// emulation (`ci/aarch64.sh` runs these tests in qemu, where a frame takes seconds) the
/// invariants are checked over fewer frames; the counts printed say how many.
fn frame_count(n: usize) -> usize {
    std::env::var("NEXO_TEST_FRAMES")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .map_or(n, |m| m.clamp(1, n))
}

/// The guest's own page faults under qemu-user: when `NEXO_PAGETOUCH_REPORT` names the
/// report file of the `pagetouch` plugin that qemu runs this test with, a stretch of the
/// test is bracketed by the plugin's marker system call and the plugin's line for it says
/// how many guest pages the stretch touched for the first time (where the kernel faults for
/// the guest), apart from the faults of qemu's own work. Natively nothing is called.
mod guest_pages {
    use std::path::PathBuf;

    /// The marker: a system-call number no kernel has, and nexo's magic as its first
    /// argument (the plugin's contract; the call returns ENOSYS).
    const MARKER: libc::c_long = 0x4e58;
    const MAGIC: libc::c_long = 0x6e65_786f;

    /// An open stretch.
    pub struct Stretch {
        report: PathBuf,
    }

    /// The plugin's counts for one stretch.
    #[derive(Debug)]
    pub struct Touches {
        pub first_touches: u64,
        pub translations: u64,
        pub line: String,
    }

    fn mark(what: libc::c_long) {
        // SAFETY: an unknown system call takes no pointer and changes nothing; it returns
        // ENOSYS (qemu's plugin sees its arguments on the way).
        unsafe { libc::syscall(MARKER, MAGIC, what) };
    }

    /// Opens a stretch when the plugin is there (call it before the counters start: it
    /// reads the environment).
    pub fn begin() -> Option<Stretch> {
        let report = PathBuf::from(std::env::var_os("NEXO_PAGETOUCH_REPORT")?);
        mark(1);
        Some(Stretch { report })
    }

    impl Touches {
        /// The lines of `/proc/self/maps` (qemu's view of the guest's) that hold the pages
        /// the plugin showed: which mapping a first touch was in.
        pub fn mappings(&self) -> String {
            let maps = std::fs::read_to_string("/proc/self/maps").unwrap_or_default();
            let pages: Vec<u64> = self
                .line
                .split_whitespace()
                .filter_map(|w| u64::from_str_radix(w.strip_prefix("0x")?, 16).ok())
                .collect();
            maps.lines()
                .filter(|l| {
                    let Some((a, b)) = l.split_whitespace().next().and_then(|r| r.split_once('-'))
                    else {
                        return false;
                    };
                    let (Ok(a), Ok(b)) = (u64::from_str_radix(a, 16), u64::from_str_radix(b, 16))
                    else {
                        return false;
                    };
                    pages.iter().any(|p| (a..b).contains(p))
                })
                .collect::<Vec<_>>()
                .join("\n")
        }
    }

    impl Stretch {
        /// Closes the stretch and reads the plugin's line for it (the plugin appends it
        /// before the marker call returns).
        pub fn end(self) -> Touches {
            mark(2);
            let text = std::fs::read_to_string(&self.report)
                .unwrap_or_else(|e| panic!("pagetouch report {}: {e}", self.report.display()));
            let line = text
                .lines()
                .last()
                .expect("pagetouch wrote no line")
                .to_string();
            let field = |name: &str| -> u64 {
                let mut it = line.split_whitespace();
                it.position(|w| w == name)
                    .and_then(|_| it.next())
                    .and_then(|v| v.parse().ok())
                    .unwrap_or_else(|| panic!("no {name} in pagetouch line {line:?}"))
            };
            assert_eq!(
                field("overlapped"),
                0,
                "two stretches overlapped: run this suite with --test-threads=1 under the plugin"
            );
            Touches {
                first_touches: field("first_touches"),
                translations: field("translations"),
                line,
            }
        }
    }
}

/// The page-fault verdict of a measured stretch: the guest's first touches where the
/// plugin counted them (qemu), else the frame threads' minor faults.
fn assert_no_page_faults(touches: Option<guest_pages::Touches>, host_faults: Option<u64>) {
    match touches {
        Some(t) => {
            eprintln!(
                "  under qemu: guest first touches {}, blocks translated by qemu {}, host \
                 minor faults of qemu's threads {} (qemu's work included)",
                t.first_touches,
                t.translations,
                host_faults.map_or("not counted".into(), |f| f.to_string())
            );
            assert_eq!(
                t.first_touches,
                0,
                "the frames touched guest memory for the first time: {}\nin the mappings:\n{}",
                t.line,
                t.mappings()
            );
        }
        None => {
            if let Some(f) = host_faults {
                assert_eq!(f, 0, "a frame thread took page faults");
            }
        }
    }
}

/// `n` frames of `cameras` cameras on `threads` threads of the embedded network of
/// `precision`: the counters summed over the frames (the workers' included).
fn frames_without_allocation(precision: nexo::Precision, threads: usize, cameras: usize, n: usize) {
    let n = frame_count(n);
    assert!(
        nexo::alloc::installed(),
        "the test needs the pool-allocator feature"
    );
    let rig = shipped_rig("nuscenes").unwrap();
    let rig = Rig::new(
        rig.cameras[..cameras]
            .iter()
            .map(|c| c.resized(400, 225))
            .collect(),
    )
    .unwrap();
    let frames = native_frames(&rig, 9, 4, (288, 160));
    let config = RuntimeConfig {
        threads,
        pool_bytes: 256 << 20,
        warmup_frames: 3,
        ..Default::default()
    };
    let mut rt = Runtime::new(&ModelSource::Embedded(precision), &rig, config).unwrap();
    let mut depth = vec![0f32; rt.output_len()];
    let mut conf = vec![0f32; rt.output_len()];
    let mut native = vec![0f32; rt.native_output_len()];
    let views: Vec<Vec<CameraImage<'_>>> = frames
        .iter()
        .map(|f| {
            f.images
                .iter()
                .map(|im| CameraImage::rgb(im, 400, 225))
                .collect()
        })
        .collect();
    let pool0 = nexo::alloc::pool_stats();
    let stretch = guest_pages::begin();
    let (mut own, mut tract, mut system, mut faults) = (0u64, 0u64, 0u64, 0u64);
    for i in 0..n {
        let f = &frames[i % frames.len()];
        let view = FrameView {
            cameras: &views[i % frames.len()],
            lidar: &f.lidar,
            lidar_stride: 5,
            timestamp_us: i as u64,
            ego_pose: None,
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
    // The stretch ends with the frames (the report below formats and writes).
    let touches = stretch.map(|s| s.end());
    let pool1 = nexo::alloc::pool_stats();
    eprintln!(
        "{precision:?}, {threads} thread(s), {cameras} camera(s), {n} frames: int8 products on \
         integer kernels {}, nexo allocations {own}, tract \
         allocations {tract} ({:.0}/frame, all from the pool), system-allocator calls {system}, \
         minor faults {faults}, pool peak {} MiB of {} MiB",
        rt.info().int8_linears,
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
    assert_no_page_faults(touches, Some(faults));
    assert!(
        tract > 0,
        "tract's allocations are counted (the counter works)"
    );
}

#[test]
fn a_thousand_frames_without_allocation_page_faults_or_memory_syscalls() {
    frames_without_allocation(nexo::Precision::F32, 1, 1, 1000);
}

/// The same on two threads (the inference thread and a worker), two cameras so that the
/// per-camera tasks split too: the workers' counters are part of each frame's.
#[test]
fn two_threads_without_allocation_page_faults_or_memory_syscalls() {
    frames_without_allocation(nexo::Precision::F32, 2, 2, 400);
}

/// The int8 network (its quantized products on the integer kernels, the activations
/// quantized in the products' prologue on the stack) at one and two threads.
#[test]
fn int8_frames_without_allocation_page_faults_or_memory_syscalls() {
    if !nexo::model::has_embedded_network(nexo::model::Precision::Int8) {
        eprintln!("no embedded int8 model in this build");
        return;
    }
    frames_without_allocation(nexo::Precision::Int8, 1, 1, 300);
    frames_without_allocation(nexo::Precision::Int8, 2, 2, 200);
}

/// The same guarantee through the C ABI, counting around the whole `nexo_runtime_infer`
/// call (argument checks and slice building included), not just inside the runtime.
#[test]
fn the_c_abi_frame_path_does_not_allocate_either() {
    use nexo::ffi::*;
    let front = shipped_rig("nuscenes").unwrap().cameras[0].resized(400, 225);
    let frames = native_frames(&Rig::new(vec![front.clone()]).unwrap(), 10, 2, (288, 160));
    let mut cam = nexo_camera {
        name: [0; NEXO_CAMERA_NAME_LEN],
        width: front.width,
        height: front.height,
        fx: front.fx,
        fy: front.fy,
        cx: front.cx,
        cy: front.cy,
        rotation: {
            let q = front.quaternion();
            [q.w, q.i, q.j, q.k]
        },
        translation: [
            front.translation.x,
            front.translation.y,
            front.translation.z,
        ],
        distortion_model: 0,
        reserved: 0,
        distortion: [0.0; 8],
    };
    for (d, s) in cam.name.iter_mut().zip(b"CAM_FRONT") {
        *d = *s as std::ffi::c_char;
    }
    let mut cfg = std::mem::MaybeUninit::<nexo_runtime_config>::uninit();
    // SAFETY: a valid out-pointer; config_init writes the whole struct.
    let st = unsafe { nexo_runtime_config_init(cfg.as_mut_ptr()) };
    assert_eq!(st, nexo_status::Ok);
    // SAFETY: initialized just above.
    let mut cfg = unsafe { cfg.assume_init() };
    cfg.cameras = &cam;
    cfg.camera_count = 1;
    cfg.pool_bytes = 256 << 20;
    cfg.warmup_frames = 3;
    // Two frame threads: the workers' counters are part of what the stats report.
    cfg.threads = 2;
    let mut rt: *mut nexo_runtime = std::ptr::null_mut();
    // SAFETY: valid config and out-pointer.
    assert_eq!(unsafe { nexo_runtime_new(&cfg, &mut rt) }, nexo_status::Ok);
    let mut info = nexo_runtime_info::default();
    // SAFETY: live handle, valid out-pointer.
    let st = unsafe { nexo_runtime_get_info(rt, &mut info) };
    assert_eq!(st, nexo_status::Ok);
    let mut depth = vec![0f32; info.output_len];
    let mut native = vec![0f32; info.native_output_len];
    let images: Vec<nexo_image> = frames
        .iter()
        .map(|f| nexo_image {
            data: f.images[0].as_ptr(),
            width: 400,
            height: 225,
            stride: 1200,
            format: 0,
        })
        .collect();
    let out = nexo_depth_out {
        depth: depth.as_mut_ptr(),
        depth_capacity: depth.len(),
        confidence: std::ptr::null_mut(),
        confidence_capacity: 0,
        native_depth: native.as_mut_ptr(),
        native_capacity: native.len(),
    };
    // Read before the counters start: reading the variable allocates its value.
    let n = frame_count(1000);
    let stretch = guest_pages::begin();
    let before = nexo::alloc::thread_counters();
    let mut stats = nexo_frame_stats::default();
    for i in 0..n {
        let f = &frames[i % 2];
        let frame = nexo_frame {
            images: &images[i % 2],
            image_count: 1,
            lidar: f.lidar.as_ptr(),
            lidar_count: f.lidar.len() / 5,
            lidar_stride: 5,
            timestamp_us: i as u64,
        };
        // SAFETY: all pointers describe live buffers of the stated sizes.
        let s = unsafe { nexo_runtime_infer(rt, &frame, &out, &mut stats) };
        assert_eq!(s, nexo_status::Ok);
    }
    let d = nexo::alloc::thread_counters().since(&before);
    let touches = stretch.map(|s| s.end());
    // The runtime's fault counts are not read here (the C ABI path is what is measured);
    // under qemu the plugin still says whether the frames touched new memory.
    assert_no_page_faults(touches, None);
    // SAFETY: handle from nexo_runtime_new, freed once.
    unsafe { nexo_runtime_free(rt) };
    assert_eq!(
        d.own, 0,
        "the C ABI frame path allocated {} times in {n} frames",
        d.own
    );
    assert_eq!(d.system, 0);
    assert!(d.tract > 0);
    assert!(depth.iter().all(|x| x.is_finite() && *x > 0.0));
}
