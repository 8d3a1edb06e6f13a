//! The iceoryx2 transport between the coordinator and one worker: two publish-subscribe
//! services of byte slices under a per-sweep prefix, `<prefix>/w<k>/down` (coordinator →
//! worker) and `<prefix>/w<k>/up` (worker → coordinator), each message one sample.
//!
//! Both sides build the services with [`Link::open`], so their settings always agree. The
//! services never drop a message: no safe overflow, and a full buffer makes the sender retry
//! until the receiver has taken something (results are rare and must all arrive). Messages
//! grow the shared memory as needed (a full result is a few hundred kB).

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

#[derive(Debug, thiserror::Error)]
#[error("iceoryx2: {what}: {detail}")]
pub struct IpcError {
    pub what: String,
    pub detail: String,
}

fn ipc_err<E: core::fmt::Debug>(what: impl Into<String>) -> impl FnOnce(E) -> IpcError {
    let what = what.into();
    move |e| IpcError {
        what,
        detail: format!("{e:?}"),
    }
}

/// Which end of the link this process is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    Coordinator,
    Worker,
}

/// iceoryx2 logs to stderr; only its errors are worth a user's attention.
pub fn quiet_logs() {
    set_log_level(LogLevel::Error);
}

/// A node that leaves signals to us (the coordinator handles Ctrl-C itself).
pub fn node(name: &str) -> Result<Node<ipc::Service>, IpcError> {
    let name: NodeName = name
        .try_into()
        .map_err(ipc_err(format!("node name {name}")))?;
    NodeBuilder::new()
        .name(&name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(ipc_err("create node"))
}

/// Removes what dead nodes (processes killed without cleaning up) left behind; returns how
/// many were cleaned.
pub fn cleanup_dead_nodes() -> usize {
    let mut n = 0;
    let _ = Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::<ipc::Service>::Dead(view) = state {
            if view.try_remove_stale_resources().is_ok() {
                n += 1;
            }
        }
        CallbackProgression::Continue
    });
    n
}

/// One end of the coordinator ↔ worker link.
pub struct Link {
    tx: Publisher<ipc::Service, [u8], ()>,
    rx: Subscriber<ipc::Service, [u8], ()>,
}

const BUFFER: usize = 256;
const INITIAL_SLICE: usize = 64 * 1024;

fn service(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], ()>,
    IpcError,
> {
    let sname: ServiceName = name
        .try_into()
        .map_err(ipc_err(format!("service name {name}")))?;
    node.service_builder(&sname)
        .publish_subscribe::<[u8]>()
        .max_publishers(1)
        .max_subscribers(1)
        .max_nodes(2)
        .history_size(0)
        .subscriber_max_buffer_size(BUFFER)
        .subscriber_max_borrowed_samples(2)
        .enable_safe_overflow(false)
        .open_or_create()
        .map_err(ipc_err(format!("service {name}")))
}

impl Link {
    /// Opens (or creates) worker `k`'s two services under `prefix` and this side's ports.
    /// The coordinator opens its link before it starts the worker, so that nothing the
    /// worker sends can be missed.
    pub fn open(
        node: &Node<ipc::Service>,
        prefix: &str,
        k: usize,
        side: Side,
    ) -> Result<Link, IpcError> {
        let down = service(node, &format!("{prefix}/w{k}/down"))?;
        let up = service(node, &format!("{prefix}/w{k}/up"))?;
        let (out, inc) = match side {
            Side::Coordinator => (&down, &up),
            Side::Worker => (&up, &down),
        };
        let rx = inc
            .subscriber_builder()
            .buffer_size(BUFFER)
            .create()
            .map_err(ipc_err("create subscriber"))?;
        let tx = out
            .publisher_builder()
            .initial_max_slice_len(INITIAL_SLICE)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(ipc_err("create publisher"))?;
        Ok(Link { tx, rx })
    }

    /// Sends one message (a JSON document).
    pub fn send(&self, bytes: &[u8]) -> Result<(), IpcError> {
        let sample = self
            .tx
            .loan_slice_uninit(bytes.len())
            .map_err(ipc_err(format!("loan {} bytes", bytes.len())))?;
        sample
            .write_from_slice(bytes)
            .send()
            .map_err(ipc_err("send"))?;
        Ok(())
    }

    /// The next message, if one is waiting.
    pub fn try_recv(&self) -> Result<Option<Vec<u8>>, IpcError> {
        match self.rx.receive().map_err(ipc_err("receive"))? {
            Some(sample) => Ok(Some(sample.payload().to_vec())),
            None => Ok(None),
        }
    }
}
