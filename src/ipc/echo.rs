//! A transport-only peer for `nexo transport`: it takes frames from the `frames` service
//! and answers each with a full-size depth sample at once, no inference, so that what is
//! measured between two processes is iceoryx2 alone (publish → received, published →
//! received back).

use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use super::layout::*;
use super::services::{self, ServiceNames, Svc};
use super::{iox, now_us, IpcError};

pub struct Echo {
    frames: Subscriber<Svc, [u8], nexo_frame_header>,
    wake: Listener<Svc>,
    depth: Publisher<Svc, [f32], nexo_depth_header>,
    depth_wake: Notifier<Svc>,
    /// f32 elements of depth (and as many of confidence) per answer.
    depth_len: usize,
    _node: Node<Svc>,
}

impl Echo {
    pub fn open(service: &str, depth_len: usize) -> Result<Echo, IpcError> {
        services::clean_dead_nodes();
        let names = ServiceNames::new(service);
        let node = services::node("nexo-echo")?;
        let services::ServerPorts {
            frames,
            wake,
            depth,
            depth_wake,
        } = services::server_ports(&node, &names, depth_len)?;
        Ok(Echo {
            frames,
            wake,
            depth,
            depth_wake,
            depth_len,
            _node: node,
        })
    }

    /// Waits up to `timeout` for frames and answers every one received; returns how many.
    pub fn serve_once(&mut self, timeout: Duration) -> Result<usize, IpcError> {
        let _ = self.wake.timed_wait(|_| {}, timeout);
        let mut n = 0;
        while let Some(s) = self.frames.receive().map_err(iox("receiving a frame"))? {
            let received = now_us();
            let h = *s.user_header();
            drop(s);
            let sample = self
                .depth
                .loan_slice_uninit(2 * self.depth_len)
                .map_err(iox("loaning depth"))?;
            let mut out = sample.write_from_fn(|_| 1.0);
            *out.user_header_mut() = nexo_depth_header {
                magic: NEXO_DEPTH_MAGIC,
                status: nexo_depth_status::Ok as u32,
                sequence: h.sequence,
                capture_us: h.capture_us,
                frame_publish_us: h.publish_us,
                received_us: received,
                inferred_us: received,
                camera_count: h.camera_count,
                depth_offset: 0,
                confidence_offset: self.depth_len as u64,
                published_us: now_us(),
                ..Default::default()
            };
            out.send().map_err(iox("sending depth"))?;
            let _ = self.depth_wake.notify();
            n += 1;
        }
        Ok(n)
    }
}
