//! The client side of the sidecar: publish frames written in place into shared memory, and
//! receive depth samples read in place.

use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut::SampleMut;

use super::layout::*;
use super::services::{self, ServiceNames, Svc};
use super::sidecar::msg_from_rig;
use super::{iox, now_us, IpcError, EVENT_CALIBRATION, EVENT_FRAME};
use crate::calib::Rig;

/// A frame being written in shared memory.
pub struct FrameLoan {
    sample: SampleMut<Svc, [u8], nexo_frame_header>,
}

impl FrameLoan {
    pub fn header(&self) -> &nexo_frame_header {
        self.sample.user_header()
    }

    pub fn header_mut(&mut self) -> &mut nexo_frame_header {
        self.sample.user_header_mut()
    }

    /// The whole payload (images and LiDAR at the header's offsets).
    pub fn payload_mut(&mut self) -> &mut [u8] {
        self.sample.payload_mut()
    }

    /// The ego pose at this frame's capture time (world → ego), for a streaming network;
    /// without one the sidecar runs the frame as a reset frame.
    pub fn set_ego_pose(&mut self, pose: Option<&crate::runtime::EgoPose>) {
        self.sample.user_header_mut().set_ego_pose(pose);
    }

    /// Marks camera `i` missing in this frame (its slot then carries no image: width and
    /// height 0). Out-of-range `i` is ignored by returning false.
    pub fn mark_missing(&mut self, i: usize) -> bool {
        let h = self.sample.user_header_mut();
        if i >= h.camera_count as usize {
            return false;
        }
        let slot = &mut h.cameras[i];
        slot.status = crate::ipc::layout::nexo_camera_slot_status::Missing as u32;
        slot.width = 0;
        slot.height = 0;
        true
    }

    /// Camera `i`'s image bytes (rows of `stride` bytes).
    pub fn image_mut(&mut self, i: usize) -> &mut [u8] {
        let slot = self.sample.user_header().cameras[i];
        if slot.height == 0 || slot.width == 0 {
            // Marked missing: no image.
            return &mut [];
        }
        let len = slot.stride as usize * (slot.height as usize - 1) + 3 * slot.width as usize;
        &mut self.sample.payload_mut()[slot.offset as usize..slot.offset as usize + len]
    }

    /// The LiDAR buffer (capacity points × stride floats).
    pub fn lidar_mut(&mut self) -> &mut [f32] {
        let off = self.sample.user_header().lidar_offset as usize;
        bytemuck::cast_slice_mut(&mut self.sample.payload_mut()[off..])
    }
}

/// A received depth sample, read in place; release it by dropping.
pub struct DepthSample {
    sample: Sample<Svc, [f32], nexo_depth_header>,
}

impl DepthSample {
    pub fn header(&self) -> &nexo_depth_header {
        self.sample.user_header()
    }

    pub fn status(&self) -> u32 {
        self.sample.user_header().status
    }

    /// Depth [V, H, W] metres (empty for drop records).
    pub fn depth(&self) -> &[f32] {
        let h = self.sample.user_header();
        let p = self.sample.payload();
        &p[(h.depth_offset as usize).min(p.len())..(h.confidence_offset as usize).min(p.len())]
    }

    pub fn confidence(&self) -> &[f32] {
        let h = self.sample.user_header();
        let p = self.sample.payload();
        &p[(h.confidence_offset as usize).min(p.len())..]
    }
}

/// A client of one sidecar service.
pub struct Client {
    frames: Publisher<Svc, [u8], nexo_frame_header>,
    frames_wake: Notifier<Svc>,
    depth: Subscriber<Svc, [f32], nexo_depth_header>,
    depth_wake: Listener<Svc>,
    calibration: Publisher<Svc, nexo_calibration_msg, ()>,
    stats: Subscriber<Svc, nexo_sidecar_stats, ()>,
    template: nexo_frame_header,
    slice_len: usize,
    sequence: u64,
    _node: Node<Svc>,
}

impl Client {
    /// Opens the services of `service` for frames of `rig`'s camera sizes with room for
    /// `max_points` LiDAR points of `lidar_stride` floats.
    pub fn open(
        service: &str,
        rig: &Rig,
        max_points: usize,
        lidar_stride: u32,
    ) -> Result<Client, IpcError> {
        services::clean_dead_nodes();
        let names = ServiceNames::new(service);
        let node = services::node("nexo-client")?;
        let sizes: Vec<(u32, u32)> = rig.cameras.iter().map(|c| (c.width, c.height)).collect();
        let (template, slice_len) = pack(&sizes, max_points, lidar_stride.max(3));
        let frames = services::frames(&node, &names)?
            .publisher_builder()
            .initial_max_slice_len(slice_len)
            .max_loaned_samples(2)
            .create()
            .map_err(iox("frames publisher"))?;
        let frames_wake = services::wake(&node, &names, "frames")?
            .notifier_builder()
            .create()
            .map_err(iox("frames notifier"))?;
        let depth = services::depth(&node, &names)?
            .subscriber_builder()
            .create()
            .map_err(iox("depth subscriber"))?;
        let depth_wake = services::wake(&node, &names, "depth")?
            .listener_builder()
            .create()
            .map_err(iox("depth listener"))?;
        let calibration = services::calibration(&node, &names)?
            .publisher_builder()
            .create()
            .map_err(iox("calibration publisher"))?;
        let stats = services::stats(&node, &names)?
            .subscriber_builder()
            .create()
            .map_err(iox("stats subscriber"))?;
        Ok(Client {
            frames,
            frames_wake,
            depth,
            depth_wake,
            calibration,
            stats,
            template,
            slice_len,
            sequence: 0,
            _node: node,
        })
    }

    /// Bytes of one frame slice.
    pub fn frame_len(&self) -> usize {
        self.slice_len
    }

    /// Loans a frame in shared memory, header pre-filled with the packed layout.
    pub fn loan_frame(&mut self) -> Result<FrameLoan, IpcError> {
        let s = crate::alloc::ipc_scope(|| self.frames.loan_slice_uninit(self.slice_len))
            .map_err(iox("loaning a frame"))?;
        // SAFETY: shared-memory segments are zero-filled by the kernel when created and only
        // ever written with initialized bytes, so every u8 of a loaned slice is initialized;
        // u8 has no invalid bit patterns.
        let mut sample = unsafe { s.assume_init() };
        *sample.user_header_mut() = self.template;
        Ok(FrameLoan { sample })
    }

    /// Publishes a loaned frame with its capture time and LiDAR point count; returns its
    /// sequence number.
    pub fn publish(
        &mut self,
        mut loan: FrameLoan,
        capture_us: u64,
        lidar_points: usize,
    ) -> Result<u64, IpcError> {
        self.sequence += 1;
        let h = loan.header_mut();
        h.sequence = self.sequence;
        h.capture_us = capture_us;
        h.lidar_count = lidar_points as u64;
        h.publish_us = now_us();
        loan.sample.send().map_err(iox("sending a frame"))?;
        let _ = self
            .frames_wake
            .notify_with_custom_event_id(EventId::new(EVENT_FRAME));
        Ok(self.sequence)
    }

    /// Sends a new calibration to the sidecar.
    pub fn send_calibration(&self, rig: &Rig) -> Result<(), IpcError> {
        self.calibration
            .send_copy(msg_from_rig(rig))
            .map_err(iox("sending a calibration"))?;
        let _ = self
            .frames_wake
            .notify_with_custom_event_id(EventId::new(EVENT_CALIBRATION));
        Ok(())
    }

    /// The next depth sample: waits up to `timeout` (`None`: do not wait).
    pub fn receive_depth(
        &mut self,
        timeout: Option<Duration>,
    ) -> Result<Option<DepthSample>, IpcError> {
        if let Some(s) = self.depth.receive().map_err(iox("receiving depth"))? {
            return Ok(Some(DepthSample { sample: s }));
        }
        if let Some(t) = timeout {
            let deadline = std::time::Instant::now() + t;
            loop {
                let left = deadline.saturating_duration_since(std::time::Instant::now());
                if left.is_zero() {
                    return Ok(None);
                }
                let _ = self
                    .depth_wake
                    .timed_wait(|_| {}, left.min(Duration::from_millis(50)));
                if let Some(s) = self.depth.receive().map_err(iox("receiving depth"))? {
                    return Ok(Some(DepthSample { sample: s }));
                }
            }
        }
        Ok(None)
    }

    /// The latest statistics the sidecar published, if any arrived.
    pub fn latest_stats(&self) -> Option<nexo_sidecar_stats> {
        let mut last = None;
        while let Ok(Some(s)) = self.stats.receive() {
            last = Some(*s);
        }
        last
    }
}
