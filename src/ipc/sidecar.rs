//! The sidecar loop: latest frame wins, every sequence number answered.
//!
//! Per wake-up: apply a pending calibration; take every frame waiting in the queue, record
//! the older ones as superseded (and sequence gaps as lost in transport), then — for the
//! newest — validate its header against the slice and the rig, check its age against the
//! deadline and its calibration generation, run the runtime on the images and LiDAR read in
//! place from shared memory, and write depth and confidence straight into a loaned depth
//! sample. Every frame yields exactly one depth sample: depth, or a drop record with the
//! reason. Nothing on this path allocates after the first frame (counted, and published in
//! the stats).

use std::time::Duration;

use hdrhistogram::Histogram;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;

use super::layout::*;
use super::services::{self, ServiceNames, Svc};
use super::{iox, now_us, signals, IpcError, EVENT_CALIBRATION};
use crate::calib::{Camera, Rig};
use crate::runtime::{CameraImage, DepthOut, FrameView, PixelFormat, Runtime};

/// Sidecar settings.
#[derive(Debug, Clone)]
pub struct SidecarConfig {
    pub service: String,
    /// Frames older than this when inference would start are dropped (µs).
    pub deadline_us: u64,
    /// Spin on the queue instead of sleeping on the wake-up event.
    pub busy_poll: bool,
    /// Stop after this many frames were answered (tests, demo); `None` = until SIGTERM.
    pub max_frames: Option<u64>,
    pub stats_interval: Duration,
}

impl Default for SidecarConfig {
    fn default() -> Self {
        SidecarConfig {
            service: "nexo/nuscenes".into(),
            deadline_us: 500_000,
            busy_poll: false,
            max_frames: None,
            stats_interval: Duration::from_secs(1),
        }
    }
}

type FrameSample = Sample<Svc, [u8], nexo_frame_header>;

pub struct Sidecar {
    cfg: SidecarConfig,
    runtime: Runtime,
    sizes: heapless::Vec<(u32, u32), { crate::calib::MAX_CAMERAS }>,
    frames: Subscriber<Svc, [u8], nexo_frame_header>,
    wake: Listener<Svc>,
    depth: Publisher<Svc, [f32], nexo_depth_header>,
    depth_wake: Notifier<Svc>,
    calibration: Subscriber<Svc, nexo_calibration_msg, ()>,
    stats_pub: Publisher<Svc, nexo_sidecar_stats, ()>,
    stats: nexo_sidecar_stats,
    latency: Histogram<u64>,
    last_sequence: Option<u64>,
    started_us: u64,
    last_stats_us: u64,
    answered: u64,
    alloc_baseline: Option<u64>,
    // Field order matters for Drop: ports before the node.
    _node: Node<Svc>,
}

fn camera_from_msg(c: &nexo_calibration_camera) -> Result<Camera, String> {
    let end = c
        .name
        .iter()
        .position(|&b| b == 0)
        .ok_or("camera name is not NUL-terminated")?;
    let name = std::str::from_utf8(&c.name[..end]).map_err(|_| "camera name is not UTF-8")?;
    let q = nalgebra::Quaternion::new(c.rotation[0], c.rotation[1], c.rotation[2], c.rotation[3]);
    if !q.coords.iter().all(|v| v.is_finite()) || (q.norm() - 1.0).abs() > 1e-3 {
        return Err(format!("camera {name}: rotation is not a unit quaternion"));
    }
    Ok(Camera {
        name: name.into(),
        width: c.width,
        height: c.height,
        fx: c.fx,
        fy: c.fy,
        cx: c.cx,
        cy: c.cy,
        rotation: nalgebra::UnitQuaternion::from_quaternion(q).to_rotation_matrix(),
        translation: nalgebra::Vector3::from(c.translation),
        lens: crate::calib::lens_from_c(name, c.distortion_model, &c.distortion)
            .map_err(|e| e.to_string())?,
    })
}

/// A rig from a calibration message (validated).
pub fn rig_from_msg(m: &nexo_calibration_msg) -> Result<Rig, String> {
    if m.magic != NEXO_CALIBRATION_MAGIC {
        return Err("bad calibration magic".into());
    }
    if m.version != NEXO_LAYOUT_VERSION {
        return Err(format!(
            "calibration layout version {}, this sidecar speaks {NEXO_LAYOUT_VERSION}",
            m.version
        ));
    }
    let n = m.camera_count as usize;
    if n == 0 || n > m.cameras.len() {
        return Err(format!("camera count {n}"));
    }
    let cams = m.cameras[..n]
        .iter()
        .map(camera_from_msg)
        .collect::<Result<Vec<_>, _>>()?;
    Rig::new(cams).map_err(|e| e.to_string())
}

/// The calibration message for a rig.
pub fn msg_from_rig(rig: &Rig) -> nexo_calibration_msg {
    let empty = nexo_calibration_camera {
        name: [0; 64],
        width: 0,
        height: 0,
        fx: 0.0,
        fy: 0.0,
        cx: 0.0,
        cy: 0.0,
        rotation: [1.0, 0.0, 0.0, 0.0],
        translation: [0.0; 3],
        distortion_model: 0,
        reserved: 0,
        distortion: [0.0; 8],
    };
    let mut m = nexo_calibration_msg {
        magic: NEXO_CALIBRATION_MAGIC,
        version: NEXO_LAYOUT_VERSION,
        camera_count: rig.len() as u32,
        reserved: 0,
        cameras: [empty; crate::calib::MAX_CAMERAS],
    };
    for (d, c) in m.cameras.iter_mut().zip(&rig.cameras) {
        let q = c.quaternion();
        let q = q.quaternion();
        let mut name = [0u8; 64];
        for (x, b) in name.iter_mut().zip(c.name.bytes().take(63)) {
            *x = b;
        }
        *d = nexo_calibration_camera {
            name,
            width: c.width,
            height: c.height,
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
            rotation: [q.w, q.i, q.j, q.k],
            translation: [c.translation.x, c.translation.y, c.translation.z],
            distortion_model: crate::calib::lens_to_c(&c.lens).0,
            reserved: 0,
            distortion: crate::calib::lens_to_c(&c.lens).1,
        };
    }
    m
}

impl Sidecar {
    /// Opens the services under `cfg.service` for a runtime already prepared for its rig.
    pub fn new(runtime: Runtime, cfg: SidecarConfig) -> Result<Sidecar, IpcError> {
        services::clean_dead_nodes();
        let names = ServiceNames::new(&cfg.service);
        let node = services::node("nexo-sidecar")?;
        let n = runtime.output_len();
        let services::ServerPorts {
            frames,
            wake,
            depth,
            depth_wake,
        } = services::server_ports(&node, &names, n)?;
        let calibration = services::calibration(&node, &names)?
            .subscriber_builder()
            .create()
            .map_err(iox("calibration subscriber"))?;
        let stats_pub = services::stats(&node, &names)?
            .publisher_builder()
            .create()
            .map_err(iox("stats publisher"))?;
        let mut sizes = heapless::Vec::new();
        for c in &runtime.calibration().rig.cameras {
            let _ = sizes.push((c.width, c.height));
        }
        let now = now_us();
        Ok(Sidecar {
            runtime,
            sizes,
            frames,
            wake,
            depth,
            depth_wake,
            calibration,
            stats_pub,
            stats: nexo_sidecar_stats::default(),
            latency: Histogram::new_with_bounds(1, 600_000_000, 3)
                .map_err(|e| IpcError::Frame(e.to_string()))?,
            last_sequence: None,
            started_us: now,
            last_stats_us: now,
            answered: 0,
            alloc_baseline: None,
            cfg,
            _node: node,
        })
    }

    pub fn stats(&self) -> &nexo_sidecar_stats {
        &self.stats
    }

    /// Runs until SIGTERM/SIGINT (or `max_frames`); returns the final statistics.
    pub fn run(&mut self) -> Result<nexo_sidecar_stats, IpcError> {
        signals::install();
        while !signals::stop_requested() && self.cfg.max_frames.is_none_or(|m| self.answered < m) {
            if self.cfg.busy_poll {
                if !self.frames.has_samples().unwrap_or(false) {
                    std::hint::spin_loop();
                }
                let _ = self.wake.try_wait(|_| {});
            } else {
                // Sleeps in the kernel until a client notifies (or 100 ms pass, to check for
                // a stop request and publish statistics).
                let _ = self.wake.timed_wait(|_| {}, Duration::from_millis(100));
            }
            self.poll_once()?;
        }
        self.publish_stats();
        Ok(self.stats)
    }

    /// Handles everything that is waiting; returns the number of frames answered.
    pub fn poll_once(&mut self) -> Result<u64, IpcError> {
        let before = self.answered;
        while let Ok(Some(c)) = self.calibration.receive() {
            match rig_from_msg(&c).map_err(|e| e.to_string()).and_then(|rig| {
                self.runtime
                    .set_calibration(&rig)
                    .map_err(|e| e.to_string())
            }) {
                Ok(_) => self.stats.calibration_swaps += 1,
                Err(_) => self.stats.calibration_rejected += 1,
            }
        }
        self.stats.calibration_generation = self.runtime.calibration().generation;
        let mut latest: Option<FrameSample> = None;
        loop {
            let s = match crate::alloc::ipc_scope(|| self.frames.receive()) {
                Ok(Some(s)) => s,
                Ok(None) => break,
                Err(_) => break,
            };
            self.stats.received += 1;
            let seq = s.user_header().sequence;
            self.note_sequence(seq, s.user_header());
            if let Some(old) = latest.replace(s) {
                let h = *old.user_header();
                drop(old);
                self.stats.dropped_superseded += 1;
                self.record(&h, nexo_depth_status::DroppedSuperseded, now_us());
            }
        }
        if let Some(s) = latest {
            self.process(s);
        }
        let now = now_us();
        if now.saturating_sub(self.last_stats_us) >= self.cfg.stats_interval.as_micros() as u64 {
            self.publish_stats();
        }
        Ok(self.answered - before)
    }

    /// Sequence bookkeeping: a gap means frames overwritten in the queue; going backwards
    /// starts a new stream (a restarted publisher).
    fn note_sequence(&mut self, seq: u64, h: &nexo_frame_header) {
        if let Some(last) = self.last_sequence {
            if seq <= last {
                self.stats.stream_restarts += 1;
            } else if seq > last + 1 {
                let missing = seq - last - 1;
                self.stats.lost_in_transport += missing;
                // A drop record for each lost sequence number (bounded: a huge jump is a
                // new stream, not a million losses).
                if missing <= 1024 {
                    let mut hh = *h;
                    for s in last + 1..seq {
                        hh.sequence = s;
                        hh.capture_us = 0;
                        self.record(&hh, nexo_depth_status::LostInTransport, now_us());
                    }
                }
            }
        }
        self.last_sequence = Some(seq);
    }

    /// Publishes a depth sample without payload for a frame that was not inferred.
    fn record(&mut self, h: &nexo_frame_header, status: nexo_depth_status, received_us: u64) {
        self.answered += 1;
        let Ok(sample) = crate::alloc::ipc_scope(|| self.depth.loan_slice_uninit(0)) else {
            return;
        };
        let mut sample = sample.write_from_fn(|_| 0.0);
        *sample.user_header_mut() = nexo_depth_header {
            magic: NEXO_DEPTH_MAGIC,
            status: status as u32,
            sequence: h.sequence,
            capture_us: h.capture_us,
            frame_publish_us: h.publish_us,
            received_us,
            published_us: now_us(),
            calibration_generation: self.stats.calibration_generation,
            ..Default::default()
        };
        let _ = crate::alloc::ipc_scope(|| sample.send());
        let _ = crate::alloc::ipc_scope(|| self.depth_wake.notify());
    }

    fn process(&mut self, s: FrameSample) {
        let received = now_us();
        let h = *s.user_header();
        let counters0 = crate::alloc::thread_counters();
        let layout = match h.validate(s.payload().len(), &self.sizes) {
            Ok(l) => l,
            Err(crate::ipc::HeaderError::Version(_)) => {
                self.stats.rejected_version += 1;
                return self.record(&h, nexo_depth_status::RejectedVersion, received);
            }
            Err(_) => {
                self.stats.rejected_malformed += 1;
                return self.record(&h, nexo_depth_status::RejectedMalformed, received);
            }
        };
        if h.calibration_generation != 0
            && h.calibration_generation != self.runtime.calibration().generation
        {
            self.stats.rejected_calibration += 1;
            return self.record(&h, nexo_depth_status::RejectedCalibration, received);
        }
        if h.capture_us != 0 && received.saturating_sub(h.capture_us) > self.cfg.deadline_us {
            self.stats.dropped_deadline += 1;
            return self.record(&h, nexo_depth_status::DroppedDeadline, received);
        }
        let payload = s.payload();
        let Ok(lidar) =
            bytemuck::try_cast_slice::<u8, f32>(&payload[layout.lidar.0..layout.lidar.1])
        else {
            self.stats.rejected_malformed += 1;
            return self.record(&h, nexo_depth_status::RejectedMalformed, received);
        };
        let mut cams: heapless::Vec<CameraImage<'_>, { crate::calib::MAX_CAMERAS }> =
            heapless::Vec::new();
        for (i, slot) in h.cameras[..layout.cameras].iter().enumerate() {
            let (a, b) = layout.images[i];
            let format = if slot.format == 1 {
                PixelFormat::Bgr8
            } else {
                PixelFormat::Rgb8
            };
            let _ = cams.push(
                if slot.status == crate::ipc::layout::nexo_camera_slot_status::Missing as u32 {
                    CameraImage::missing()
                } else {
                    CameraImage {
                        data: &payload[a..b],
                        width: slot.width,
                        height: slot.height,
                        stride: slot.stride as usize,
                        format,
                        state: crate::runtime::CameraState::Present,
                    }
                },
            );
        }
        let view = FrameView {
            cameras: &cams,
            lidar,
            lidar_stride: h.lidar_stride as usize,
            timestamp_us: h.capture_us,
            ego_pose: h.ego_pose(),
        };
        let n = self.runtime.output_len();
        let Ok(sample) = crate::alloc::ipc_scope(|| self.depth.loan_slice_uninit(2 * n)) else {
            self.stats.failed += 1;
            return self.record(&h, nexo_depth_status::Failed, received);
        };
        // Written by the runtime directly; no 2.2 MB zero-fill per frame first.
        // SAFETY: shared-memory segments are zero-filled by the kernel when created and only
        // ever written with whole f32 values, so every element of a loaned slice is an
        // initialized f32 (any bit pattern is a valid f32); `infer` overwrites all of depth
        // and confidence before the sample is sent, and a failed frame is never sent.
        let mut out = unsafe { sample.assume_init() };
        let (depth, conf) = out.payload_mut().split_at_mut(n);
        let result = self.runtime.infer(
            &view,
            DepthOut {
                depth,
                confidence: Some(conf),
                native_depth: None,
            },
        );
        drop(cams);
        drop(s); // release the frame back to the publisher as early as possible
        let st = match result {
            Ok(st) => st,
            Err(_) => {
                drop(out);
                self.stats.failed += 1;
                return self.record(&h, nexo_depth_status::Failed, received);
            }
        };
        let inferred = now_us();
        let (w, hh) = (
            self.runtime.info().input_width,
            self.runtime.info().input_height,
        );
        *out.user_header_mut() = nexo_depth_header {
            magic: NEXO_DEPTH_MAGIC,
            status: nexo_depth_status::Ok as u32,
            sequence: h.sequence,
            capture_us: h.capture_us,
            frame_publish_us: h.publish_us,
            received_us: received,
            inferred_us: inferred,
            published_us: now_us(),
            calibration_generation: st.calibration_generation,
            camera_count: self.sizes.len() as u32,
            width: w,
            height: hh,
            cameras_masked: st.cameras_masked,
            depth_offset: 0,
            confidence_offset: n as u64,
            preprocess_ns: st.preprocess_ns,
            anchors_ns: st.anchors_ns,
            inference_ns: st.inference_ns,
            postprocess_ns: st.postprocess_ns,
            camera_status: st.camera_status.map(|s| s as u32),
            stream_status: st.stream as u32,
            reserved: 0,
        };
        // iceoryx2 allocates when it (re)connects ports, e.g. to a client that appeared since
        // the last sample: counted as IPC allocations, not as the loop's own.
        let _ = crate::alloc::ipc_scope(|| out.send());
        let _ = crate::alloc::ipc_scope(|| self.depth_wake.notify());
        self.answered += 1;
        self.stats.inferred += 1;
        let _ = self
            .latency
            .record(now_us().saturating_sub(received).max(1));
        let d = crate::alloc::thread_counters().since(&counters0);
        // The first frame may touch lazily created port state; count from the second on.
        match self.alloc_baseline {
            None => self.alloc_baseline = Some(0),
            Some(_) => {
                self.stats.loop_allocations += d.own;
                self.stats.ipc_allocations += d.ipc;
                self.stats.system_allocations += d.system;
            }
        }
    }

    fn publish_stats(&mut self) {
        let now = now_us();
        self.last_stats_us = now;
        let q = |p: f64| self.latency.value_at_quantile(p) as f64;
        self.stats.uptime_us = now - self.started_us;
        self.stats.latency_p50_us = q(0.5);
        self.stats.latency_p99_us = q(0.99);
        self.stats.latency_p999_us = q(0.999);
        self.stats.latency_max_us = self.latency.max() as f64;
        let _ = self.stats_pub.send_copy(self.stats);
    }
}

/// Whether an event id on `frames.wake` announces a calibration.
pub fn is_calibration_event(id: usize) -> bool {
    id == EVENT_CALIBRATION
}
