//! Opening the services with identical settings on both sides.

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use super::layout::*;
use super::{iox, IpcError};

pub type Svc = ipc::Service;

/// Names of one sidecar's services.
#[derive(Debug, Clone)]
pub struct ServiceNames {
    pub base: String,
}

impl ServiceNames {
    pub fn new(base: &str) -> ServiceNames {
        ServiceNames {
            base: base.trim_end_matches('/').to_string(),
        }
    }

    pub fn name(&self, suffix: &str) -> Result<ServiceName, IpcError> {
        let s = format!("{}/{suffix}", self.base);
        ServiceName::new(&s).map_err(|_| IpcError::Name(s))
    }
}

/// Frames waiting in the sidecar's queue before the oldest is overwritten (and recorded
/// as lost in transport).
pub(crate) const FRAME_BUFFER: usize = 4;
/// Depth samples a slow client may leave unread before the oldest is overwritten.
pub const DEPTH_BUFFER: usize = 8;

/// iceoryx2 logs a warning when no config file exists; its defaults are what nexo wants.
fn quiet() {
    set_log_level(LogLevel::Error);
}

pub fn node(name: &str) -> Result<Node<Svc>, IpcError> {
    quiet();
    let name = NodeName::new(name).map_err(|_| IpcError::Name(name.into()))?;
    NodeBuilder::new()
        .name(&name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(iox("creating the node"))
}

/// Removes what crashed processes left behind (their nodes are reported dead).
pub fn clean_dead_nodes() -> usize {
    quiet();
    let mut cleaned = 0;
    let _ = Node::<Svc>::list(Config::global_config(), |state| {
        if let NodeState::<Svc>::Dead(view) = state {
            if view.try_remove_stale_resources().is_ok() {
                cleaned += 1;
            }
        }
        CallbackProgression::Continue
    });
    cleaned
}

pub fn frames(
    node: &Node<Svc>,
    n: &ServiceNames,
) -> Result<PubSubFactory<Svc, [u8], nexo_frame_header>, IpcError> {
    node.service_builder(&n.name("frames")?)
        .publish_subscribe::<[u8]>()
        .user_header::<nexo_frame_header>()
        .payload_alignment(Alignment::new(64).expect("64 is a power of two"))
        .max_publishers(4)
        .max_subscribers(2)
        .subscriber_max_buffer_size(FRAME_BUFFER)
        .history_size(0)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(iox("frames service"))
}

pub fn depth(
    node: &Node<Svc>,
    n: &ServiceNames,
) -> Result<PubSubFactory<Svc, [f32], nexo_depth_header>, IpcError> {
    node.service_builder(&n.name("depth")?)
        .publish_subscribe::<[f32]>()
        .user_header::<nexo_depth_header>()
        .max_publishers(2)
        .max_subscribers(8)
        .subscriber_max_buffer_size(DEPTH_BUFFER)
        .history_size(0)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(iox("depth service"))
}

pub fn calibration(
    node: &Node<Svc>,
    n: &ServiceNames,
) -> Result<PubSubFactory<Svc, nexo_calibration_msg, ()>, IpcError> {
    node.service_builder(&n.name("calibration")?)
        .publish_subscribe::<nexo_calibration_msg>()
        .max_publishers(4)
        .max_subscribers(2)
        .subscriber_max_buffer_size(2)
        .history_size(1)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(iox("calibration service"))
}

pub fn stats(
    node: &Node<Svc>,
    n: &ServiceNames,
) -> Result<PubSubFactory<Svc, nexo_sidecar_stats, ()>, IpcError> {
    node.service_builder(&n.name("stats")?)
        .publish_subscribe::<nexo_sidecar_stats>()
        .max_publishers(2)
        .max_subscribers(8)
        .subscriber_max_buffer_size(2)
        .history_size(1)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(iox("stats service"))
}

pub fn wake(
    node: &Node<Svc>,
    n: &ServiceNames,
    which: &str,
) -> Result<EventFactory<Svc>, IpcError> {
    node.service_builder(&n.name(&format!("{which}.wake"))?)
        .event()
        .max_notifiers(8)
        .max_listeners(8)
        .open_or_create()
        .map_err(iox("event service"))
}

/// The ports of the serving side of a sidecar service: frames in (with their wake-up
/// listener), depth out (with its notifier). Opened the same way by the sidecar and by the
/// transport echo of `nexo transport`.
pub struct ServerPorts {
    pub frames: Subscriber<Svc, [u8], nexo_frame_header>,
    pub wake: Listener<Svc>,
    pub depth: Publisher<Svc, [f32], nexo_depth_header>,
    pub depth_wake: Notifier<Svc>,
}

/// Opens the server ports; depth samples hold up to `2 · depth_len` floats (depth then
/// confidence).
pub fn server_ports(
    node: &Node<Svc>,
    names: &ServiceNames,
    depth_len: usize,
) -> Result<ServerPorts, IpcError> {
    Ok(ServerPorts {
        frames: frames(node, names)?
            .subscriber_builder()
            .create()
            .map_err(iox("frames subscriber"))?,
        wake: wake(node, names, "frames")?
            .listener_builder()
            .create()
            .map_err(iox("frames listener"))?,
        depth: depth(node, names)?
            .publisher_builder()
            .initial_max_slice_len(2 * depth_len)
            .max_loaned_samples(2)
            .create()
            .map_err(iox("depth publisher"))?,
        depth_wake: wake(node, names, "depth")?
            .notifier_builder()
            .create()
            .map_err(iox("depth notifier"))?,
    })
}
