//! The C ABI's pointer handling with mock buffers, without a model: so that Miri can run it
//! (`cargo +nightly miri test --test ffi_pointers`, README "Reliability") and check every
//! `from_raw_parts`, struct read and buffer write the checks make. Each case asserts the
//! status, and that outputs stay untouched when a call fails.

use std::ffi::CStr;

use nexo::ffi::*;

fn last_error() -> String {
    let mut buf = [0u8; 256];
    let mut n = 0usize;
    // SAFETY: 256 writable bytes; `n` is writable.
    let st = unsafe { nexo_last_error(buf.as_mut_ptr().cast(), buf.len(), &mut n) };
    assert_eq!(st, nexo_status::Ok);
    assert!(n < buf.len() && buf[n] == 0);
    String::from_utf8(buf[..n].to_vec()).unwrap()
}

fn image(data: &[u8], width: u32, height: u32, stride: usize) -> nexo_image {
    nexo_image {
        data: data.as_ptr(),
        width,
        height,
        stride,
        format: nexo_pixel_format::Rgb8 as u32,
    }
}

fn frame(images: &[nexo_image], lidar: &[f32], stride: usize) -> nexo_frame {
    nexo_frame {
        images: images.as_ptr(),
        image_count: images.len(),
        lidar: lidar.as_ptr(),
        lidar_count: lidar.len() / stride.max(1),
        lidar_stride: stride,
        timestamp_us: 1,
    }
}

/// `nexo_runtime_infer` on a NULL runtime: the frame's and outputs' pointers are checked
/// first, so a well-formed call ends in NULL_PARAMETER for the runtime and a malformed one in
/// its own status.
fn infer_without_runtime(f: &nexo_frame, depth: &mut [f32]) -> (nexo_status, String) {
    let out = nexo_depth_out {
        depth: depth.as_mut_ptr(),
        depth_capacity: depth.len(),
        confidence: std::ptr::null_mut(),
        confidence_capacity: 0,
        native_depth: std::ptr::null_mut(),
        native_capacity: 0,
    };
    // SAFETY: every pointer in `f` and `out` is backed by what its sizes describe.
    let st = unsafe { nexo_runtime_infer(std::ptr::null_mut(), f, &out, std::ptr::null_mut()) };
    (st, last_error())
}

#[test]
fn frame_views_read_exactly_the_described_bytes() {
    // A 5×3 image with a padded stride: the last row ends at stride·2 + 15 bytes; the
    // buffer is exactly that long, so one byte more would be out of bounds under Miri.
    let px = vec![7u8; 20 * 2 + 15];
    let tight = vec![1u8; 2 * 3 * 2];
    let lidar = vec![1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0];
    let imgs = [image(&px, 5, 3, 20), image(&tight, 2, 2, 6)];
    let mut depth = vec![-1.0f32; 8];
    let (st, msg) = infer_without_runtime(&frame(&imgs, &lidar, 4), &mut depth);
    assert_eq!(st, nexo_status::NullParameter, "{msg}");
    assert!(msg.contains("runtime"), "{msg}");
    assert!(depth.iter().all(|&d| d == -1.0));
}

#[test]
fn malformed_frames_are_refused_before_any_read() {
    let px = vec![0u8; 64];
    let lidar = [0.0f32; 8];
    let mut depth = vec![-1.0f32; 4];
    // The image arrays live as long as the frames that point at them.
    let ok = [image(&px, 4, 2, 12)];
    let short_stride = [image(&px, 4, 2, 11)];
    let zero = [image(&px, 0, 2, 0)];
    let overflow = [image(&px, 4, u32::MAX, usize::MAX / 2)];
    let bad_format = [nexo_image {
        format: 7,
        ..image(&px, 4, 2, 12)
    }];
    let null_data = [nexo_image {
        data: std::ptr::null(),
        ..image(&px, 4, 2, 12)
    }];
    let cases: Vec<(&str, nexo_frame, nexo_status)> = vec![
        (
            "stride below 3·width",
            frame(&short_stride, &lidar, 4),
            nexo_status::Shape,
        ),
        ("zero width", frame(&zero, &lidar, 4), nexo_status::Shape),
        (
            "stride × height overflows",
            frame(&overflow, &lidar, 4),
            nexo_status::InvalidArgument,
        ),
        (
            "unknown pixel format",
            frame(&bad_format, &lidar, 4),
            nexo_status::InvalidArgument,
        ),
        (
            "NULL image data",
            frame(&null_data, &lidar, 4),
            nexo_status::NullParameter,
        ),
        (
            "lidar stride below 3",
            frame(&ok, &lidar, 2),
            nexo_status::Shape,
        ),
        (
            "lidar count × stride overflows",
            nexo_frame {
                lidar_count: usize::MAX / 2,
                ..frame(&ok, &lidar, 4)
            },
            nexo_status::InvalidArgument,
        ),
        (
            "NULL lidar with points",
            nexo_frame {
                lidar: std::ptr::null(),
                ..frame(&ok, &lidar, 4)
            },
            nexo_status::NullParameter,
        ),
        (
            "more images than NEXO_MAX_CAMERAS",
            nexo_frame {
                image_count: NEXO_MAX_CAMERAS + 1,
                ..frame(&[], &lidar, 4)
            },
            nexo_status::Shape,
        ),
        (
            "NULL image array with a count",
            nexo_frame {
                images: std::ptr::null(),
                image_count: 2,
                ..frame(&[], &lidar, 4)
            },
            nexo_status::NullParameter,
        ),
    ];
    for (what, f, want) in cases {
        let (st, msg) = infer_without_runtime(&f, &mut depth);
        assert_eq!(st, want, "{what}: {msg}");
        assert!(!msg.is_empty());
        assert!(depth.iter().all(|&d| d == -1.0), "{what} wrote depth");
    }
    // An output capacity that cannot be real is refused before a slice is made of it.
    let f = frame(&ok, &lidar, 4);
    let out = nexo_depth_out {
        depth: depth.as_mut_ptr(),
        depth_capacity: usize::MAX / 2,
        confidence: std::ptr::null_mut(),
        confidence_capacity: 0,
        native_depth: std::ptr::null_mut(),
        native_capacity: 0,
    };
    // SAFETY: the huge capacity is refused before any access (what this asserts).
    let st = unsafe { nexo_runtime_infer(std::ptr::null_mut(), &f, &out, std::ptr::null_mut()) };
    assert_eq!(st, nexo_status::InvalidArgument, "{}", last_error());
}

#[test]
fn last_error_fits_any_buffer_and_never_overruns() {
    // SAFETY: a NULL config is refused.
    let st = unsafe { nexo_runtime_config_init(std::ptr::null_mut()) };
    assert_eq!(st, nexo_status::NullParameter);
    let full = last_error();
    assert!(full.len() > 4, "{full}");
    for len in 0..8 {
        // Exactly `len` bytes: Miri flags a write past them.
        let mut buf = vec![0xAAu8; len];
        let mut n = usize::MAX;
        let p = if len == 0 {
            std::ptr::null_mut()
        } else {
            buf.as_mut_ptr().cast()
        };
        // SAFETY: `buf` has `len` writable bytes (NULL with 0).
        assert_eq!(unsafe { nexo_last_error(p, len, &mut n) }, nexo_status::Ok);
        assert_eq!(n, len.saturating_sub(1).min(full.len()));
        if len > 0 {
            assert_eq!(&buf[..n], &full.as_bytes()[..n]);
            assert_eq!(buf[n], 0);
        }
    }
    // NULL buffer with a length is refused; NULL `written` is allowed.
    // SAFETY: pointers are NULL or valid.
    unsafe {
        assert_eq!(
            nexo_last_error(std::ptr::null_mut(), 4, std::ptr::null_mut()),
            nexo_status::NullParameter
        );
        let mut b = [0u8; 4];
        assert_eq!(
            nexo_last_error(b.as_mut_ptr().cast(), 4, std::ptr::null_mut()),
            nexo_status::Ok
        );
    }
}

#[test]
fn status_names_are_static_for_every_value() {
    for v in [0u32, 1, 5, 12, 13, 99, u32::MAX] {
        // SAFETY: nexo_status_name returns a static NUL-terminated string for any value.
        let s = unsafe { CStr::from_ptr(nexo_status_name(v)) }
            .to_str()
            .unwrap();
        assert!(s.starts_with("NEXO_STATUS_"), "{s}");
    }
    // SAFETY: as above.
    let v = unsafe { CStr::from_ptr(nexo_version()) }.to_str().unwrap();
    assert_eq!(v, env!("CARGO_PKG_VERSION"));
}

#[test]
fn configs_of_older_and_broken_sizes_and_bad_cameras_are_refused_without_a_model() {
    // SAFETY: all-zero is valid for the config; config_init fills it.
    let mut cfg: nexo_runtime_config = unsafe { std::mem::zeroed() };
    // SAFETY: writable.
    let st = unsafe { nexo_runtime_config_init(&mut cfg) };
    assert_eq!(st, nexo_status::Ok);
    assert_eq!(cfg.struct_size, std::mem::size_of::<nexo_runtime_config>());
    let mut out: *mut nexo_runtime = std::ptr::null_mut();
    // struct_size too small to hold itself.
    let mut tiny = cfg;
    tiny.struct_size = 3;
    // SAFETY: `tiny` is a whole struct; `out` is writable.
    let st = unsafe { nexo_runtime_new(&tiny, &mut out) };
    assert_eq!(st, nexo_status::InvalidArgument);
    // Cameras that fail before any model is loaded: a non-NUL-terminated name, a
    // non-unit quaternion, a count of zero, a NULL array with a count.
    let good = nexo_camera {
        name: [b'c' as std::ffi::c_char; NEXO_CAMERA_NAME_LEN],
        width: 640,
        height: 480,
        fx: 500.0,
        fy: 500.0,
        cx: 319.5,
        cy: 239.5,
        rotation: [0.5, -0.5, 0.5, -0.5],
        translation: [1.5, 0.0, 1.6],
        distortion_model: 0,
        reserved: 0,
        distortion: [0.0; 8],
    };
    let mut named = good;
    named.name[1] = 0;
    let mut bad_q = named;
    bad_q.rotation = [2.0, 0.0, 0.0, 0.0];
    let mut nan_q = named;
    nan_q.rotation[2] = f64::NAN;
    let cams_a = [good];
    let cams_b = [named, bad_q];
    let cams_c = [nan_q];
    for (cams, count, want) in [
        (cams_a.as_ptr(), 1, nexo_status::InvalidArgument),
        (cams_b.as_ptr(), 2, nexo_status::Calibration),
        (cams_c.as_ptr(), 1, nexo_status::Calibration),
        (cams_b.as_ptr(), 0, nexo_status::InvalidArgument),
        (std::ptr::null(), 1, nexo_status::NullParameter),
    ] {
        let mut c = cfg;
        c.cameras = cams;
        c.camera_count = count;
        if cams.is_null() {
            c.rig = std::ptr::null();
        }
        // SAFETY: `cams` is NULL or holds `count` cameras; `out` is writable.
        let st = unsafe { nexo_runtime_new(&c, &mut out) };
        assert_eq!(st, want, "{}", last_error());
        assert!(out.is_null(), "out written on failure");
    }
    // NULL arguments and NULL handles.
    // SAFETY: NULL pointers are refused.
    unsafe {
        assert_eq!(
            nexo_runtime_new(std::ptr::null(), &mut out),
            nexo_status::NullParameter
        );
        assert_eq!(
            nexo_runtime_new(&cfg, std::ptr::null_mut()),
            nexo_status::NullParameter
        );
        nexo_runtime_free(std::ptr::null_mut());
        nexo_client_free(std::ptr::null_mut());
    }
}
