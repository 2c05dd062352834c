//! The only place that talks to iceoryx2: the daemon's node, every port of every service sized
//! exactly as `semshare-proto` says, the `/dev/shm` capacity check, the IPC thread's loop
//! ([`serve`]) and the waker the join stage ends its waits with ([`PairWaker`]). It imports the
//! messages it exchanges with the pipeline threads from [`crate::handoff`], never from
//! [`crate::pipeline`], which calls it.
//!
//! Ports and samples of `ipc::Service` are not `Send`: everything in [`DaemonPorts`] lives and
//! dies on the thread that created the node.

mod serve;
mod shm;
mod waker;

use iceoryx2::node::NodeView;
use iceoryx2::port::event_id::EventId;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut::SampleMut;
use semshare_proto::{
    CONTROL_EVENT, CameraId, FRAMES_EVENT, FRAMES_SERVICE, FramePairHeader, HEARTBEAT_SERVICE,
    LABELS_EVENT, LABELS_SERVICE, LabelMapHeader, REJECTED_FRAMES_SERVICE, RejectedFrameEvent,
    STATUS_EVENT, ServiceOpenError, StatusHeartbeat, WakeEvent, control_service_name,
    frames_event_service_name, frames_service_name, labels_event_service_name, labels_service_name,
    open_event, open_pub_sub, open_pub_sub_slice, rejected_frames_service_name,
    status_event_service_name, status_service_name,
};

pub use serve::{ServeContext, ServingError, serve};
pub use shm::{ShmCheckError, check_shm_capacity, shm_bytes_needed};
pub use waker::{PairWaker, PairWakeups, WakerError, waker_pair};

use crate::config::ServeConfig;

/// The daemon's kind of iceoryx2 service: inter-process, ports bound to their thread.
pub type Ipc = ipc::Service;
/// A frame pair sample as received from the sensor.
pub type FrameSample = Sample<Ipc, [u8], FramePairHeader>;
/// A loaned label-map sample (zero-filled, then written by the pipeline).
pub type LabelLoan = SampleMut<Ipc, [u8], LabelMapHeader>;

/// Creating the node or a service or port failed.
#[derive(Debug, thiserror::Error)]
pub enum IpcSetupError {
    /// The iceoryx2 prefix is not a valid file name.
    #[error("iceoryx2 prefix {0:?} is not a valid file name")]
    BadPrefix(String),
    /// iceoryx2 refused to create the node.
    #[error("cannot create the iceoryx2 node: {0}")]
    Node(String),
    /// iceoryx2 refused to open or create a service (e.g. one created with smaller limits or
    /// other types by another party).
    #[error(transparent)]
    Service(#[from] ServiceOpenError),
    /// A publisher the daemon must hold alone exists already: another daemon serves the rig.
    #[error(
        "another semshared already serves rig {rig:?} on prefix {prefix:?} (it holds the only \
         publisher of {service}); stop it, or give this one another --rig or --prefix. \
         `semshare status --prefix {prefix} --rig {rig}` shows the running daemon's heartbeat"
    )]
    AnotherDaemon {
        /// The rig.
        rig: String,
        /// The iceoryx2 prefix.
        prefix: String,
        /// The service whose publisher is taken.
        service: String,
    },
    /// iceoryx2 refused to create a port.
    #[error("cannot create a {port} port on {service}: {reason}")]
    Port {
        /// Which kind of port.
        port: &'static str,
        /// The service name.
        service: String,
        /// iceoryx2's error.
        reason: String,
    },
}

/// The iceoryx2 configuration of prefix `prefix`.
pub fn iceoryx2_config(prefix: &str) -> Result<Config, IpcSetupError> {
    let mut config = Config::default();
    config.global.prefix =
        FileName::new(prefix.as_bytes()).map_err(|_| IpcSetupError::BadPrefix(prefix.into()))?;
    Ok(config)
}

/// Removes the resources of nodes of `config` whose processes died; returns how many.
pub fn remove_dead_nodes(config: &Config) -> usize {
    let mut removed = 0;
    let listed = Node::<Ipc>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            match view.try_remove_stale_resources() {
                Ok(()) => removed += 1,
                Err(err) => tracing::warn!(?err, "cannot remove a dead node's resources"),
            }
        }
        CallbackProgression::Continue
    });
    if let Err(err) = listed {
        tracing::warn!(?err, "cannot list iceoryx2 nodes");
    }
    removed
}

/// What [`cleanup`] found and did under one prefix.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Cleanup {
    /// Dead nodes whose resources were removed.
    pub dead_nodes_removed: usize,
    /// Nodes still alive, as `(node name, process id)`: nothing of theirs was touched.
    pub alive: Vec<(String, i32)>,
    /// Nodes iceoryx2 could not classify (no permission, or inconsistent), left alone.
    pub unknown: usize,
    /// Files under the shared-memory directory removed because no node was left to use them
    /// (the prefix's global management segment, a dead node's remains).
    pub files_removed: Vec<std::path::PathBuf>,
}

/// [`cleanup`] could not look at the prefix.
#[derive(Debug, thiserror::Error)]
pub enum CleanupError {
    /// The prefix is not a valid iceoryx2 prefix.
    #[error(transparent)]
    Prefix(#[from] IpcSetupError),
    /// iceoryx2 could not list the nodes under the prefix.
    #[error("cannot list the iceoryx2 nodes under prefix {prefix:?}: {reason}")]
    ListNodes {
        /// The prefix.
        prefix: String,
        /// iceoryx2's error.
        reason: String,
    },
    /// The shared-memory directory could not be read.
    #[error("cannot list {}: {source}", path.display())]
    ListFiles {
        /// The directory.
        path: std::path::PathBuf,
        /// The OS's answer.
        source: std::io::Error,
    },
}

/// `semshared cleanup`: removes the resources of every dead node under `prefix` (what a daemon
/// does at startup), then, when no node is alive or unknown under it, every file of the prefix
/// left in `shm_dir` (`/dev/shm`), such as the 16-byte global management segment iceoryx2 keeps
/// after the last node exits. A process that opens the prefix during the cleanup is the one
/// race: run it while nothing is starting on the prefix.
pub fn cleanup(prefix: &str, shm_dir: &std::path::Path) -> Result<Cleanup, CleanupError> {
    let config = iceoryx2_config(prefix)?;
    let mut report = Cleanup {
        dead_nodes_removed: remove_dead_nodes(&config),
        ..Cleanup::default()
    };
    Node::<Ipc>::list(&config, |state| {
        match state {
            NodeState::Alive(view) => {
                let (name, pid) = view.details().as_ref().map_or((String::new(), -1), |d| {
                    (d.name().as_str().to_owned(), d.process_id().value())
                });
                report.alive.push((name, pid));
            }
            NodeState::Dead(_) | NodeState::Inaccessible(_) | NodeState::Undefined(_) => {
                report.unknown += 1;
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|err| CleanupError::ListNodes {
        prefix: prefix.to_owned(),
        reason: format!("{err:?}"),
    })?;
    if report.alive.is_empty() && report.unknown == 0 {
        let entries = std::fs::read_dir(shm_dir).map_err(|source| CleanupError::ListFiles {
            path: shm_dir.to_owned(),
            source,
        })?;
        for entry in entries.flatten() {
            let path = entry.path();
            let ours = entry
                .file_name()
                .to_str()
                .is_some_and(|n| n.starts_with(prefix));
            if ours && entry.file_type().is_ok_and(|t| t.is_file()) {
                match std::fs::remove_file(&path) {
                    Ok(()) => report.files_removed.push(path),
                    Err(err) => tracing::warn!(path = %path.display(), "cannot remove: {err}"),
                }
            }
        }
        report.files_removed.sort();
    }
    Ok(report)
}

/// The daemon's node. Its own signal handling is off: shutdown is injected by the caller.
pub fn create_node(config: &Config) -> Result<Node<Ipc>, IpcSetupError> {
    NodeBuilder::new()
        .name(&NodeName::new("semshared").expect("a valid node name"))
        .config(config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|err| IpcSetupError::Node(format!("{err:?}")))
}

/// The daemon's side of shared memory, opened by [`DaemonNode::open`] on the IPC thread: the
/// iceoryx2 configuration of the prefix, the node and every port.
#[derive(Debug)]
pub struct DaemonNode {
    // Declared before the node: ports are dropped first.
    ports: DaemonPorts,
    _node: Node<Ipc>,
    iceoryx2_config: Config,
}

/// The daemon's side of shared memory could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum IpcOpenError {
    /// `/dev/shm` is too small.
    #[error(transparent)]
    SharedMemory(#[from] ShmCheckError),
    /// The node, a service or a port could not be made.
    #[error(transparent)]
    Setup(#[from] IpcSetupError),
}

impl DaemonNode {
    /// Removes the resources of dead nodes under `config.prefix`, checks that `/dev/shm` holds
    /// every service at its size, then creates the node and opens every port.
    pub fn open(config: &ServeConfig) -> Result<DaemonNode, IpcOpenError> {
        let iceoryx2_config = iceoryx2_config(&config.prefix)?;
        let removed = remove_dead_nodes(&iceoryx2_config);
        if removed > 0 {
            tracing::info!(removed, "removed the resources of dead iceoryx2 nodes");
        }
        let needed = shm_bytes_needed(config);
        let available = check_shm_capacity(std::path::Path::new("/dev/shm"), needed)?;
        tracing::info!(needed, available, "shared memory capacity checked");
        let node = create_node(&iceoryx2_config)?;
        let ports = DaemonPorts::open(&node, config)?;
        Ok(DaemonNode {
            ports,
            _node: node,
            iceoryx2_config,
        })
    }

    /// Every port.
    pub fn ports(&self) -> &DaemonPorts {
        &self.ports
    }

    /// Removes the resources of dead nodes (a sensor that died) under the daemon's prefix.
    pub fn remove_dead_nodes(&self) -> usize {
        remove_dead_nodes(&self.iceoryx2_config)
    }
}

/// The ports of one camera's labels service.
#[derive(Debug)]
pub struct LabelPorts {
    /// Publishes the maps; `initial_max_slice_len` = width·height.
    pub publisher: Publisher<Ipc, [u8], LabelMapHeader>,
    /// Notifies [`WakeEvent::LabelMapPublished`].
    pub notifier: Notifier<Ipc>,
}

/// Every port the daemon holds.
#[derive(Debug)]
pub struct DaemonPorts {
    /// The frames subscriber (latest frame wins).
    pub frames: Subscriber<Ipc, [u8], FramePairHeader>,
    /// Woken by the sensor's [`WakeEvent::FramePairPublished`].
    pub frames_listener: Listener<Ipc>,
    /// Per camera, in [`CameraId`] order.
    pub labels: [LabelPorts; 2],
    /// The heartbeat publisher.
    pub status: Publisher<Ipc, StatusHeartbeat, ()>,
    /// One event per rejected frame pair.
    pub rejected: Publisher<Ipc, RejectedFrameEvent, ()>,
    /// Notifies [`WakeEvent::HeartbeatPublished`] and [`WakeEvent::FrameRejected`].
    pub status_notifier: Notifier<Ipc>,
    /// Woken by a monitor's [`WakeEvent::ReloadRequested`] (`semshare reload`).
    pub control_listener: Listener<Ipc>,
}

/// A publisher of a service only the daemon publishes on could not be made: with
/// `ExceedsMaxSupportedPublishers` (each allows one) another daemon holds it.
fn publisher_error(
    config: &ServeConfig,
    service: &str,
    err: PublisherCreateError,
) -> IpcSetupError {
    match err {
        PublisherCreateError::ExceedsMaxSupportedPublishers => IpcSetupError::AnotherDaemon {
            rig: config.rig.as_str().to_owned(),
            prefix: config.prefix.clone(),
            service: service.to_owned(),
        },
        err => port_error("publisher", service, err),
    }
}

fn port_error(port: &'static str, service: &str, err: impl std::fmt::Debug) -> IpcSetupError {
    IpcSetupError::Port {
        port,
        service: service.into(),
        reason: format!("{err:?}"),
    }
}

impl DaemonPorts {
    /// Opens or creates every service of `config`'s rig and creates the daemon's ports.
    pub fn open(node: &Node<Ipc>, config: &ServeConfig) -> Result<DaemonPorts, IpcSetupError> {
        let rig = &config.rig;

        let name = frames_service_name(rig);
        let frames_service =
            open_pub_sub_slice::<u8, FramePairHeader>(node, &name, &FRAMES_SERVICE)?;
        let frames = frames_service
            .subscriber_builder()
            .buffer_size(FRAMES_SERVICE.subscriber_max_buffer_size)
            .create()
            .map_err(|err| port_error("subscriber", &name, err))?;
        let name = frames_event_service_name(rig);
        let frames_listener = open_event(node, &name, &FRAMES_EVENT)?
            .listener_builder()
            .create()
            .map_err(|err| port_error("listener", &name, err))?;

        let labels = [
            Self::label_ports(node, config, CameraId::Cam120)?,
            Self::label_ports(node, config, CameraId::Cam60)?,
        ];

        let name = status_service_name(rig);
        let status = open_pub_sub::<StatusHeartbeat, ()>(node, &name, &HEARTBEAT_SERVICE)?
            .publisher_builder()
            .max_loaned_samples(HEARTBEAT_SERVICE.publisher_max_loaned_samples)
            .create()
            .map_err(|err| publisher_error(config, &name, err))?;
        let name = rejected_frames_service_name(rig);
        let rejected =
            open_pub_sub::<RejectedFrameEvent, ()>(node, &name, &REJECTED_FRAMES_SERVICE)?
                .publisher_builder()
                .max_loaned_samples(REJECTED_FRAMES_SERVICE.publisher_max_loaned_samples)
                .create()
                .map_err(|err| publisher_error(config, &name, err))?;
        let name = status_event_service_name(rig);
        let status_notifier = open_event(node, &name, &STATUS_EVENT)?
            .notifier_builder()
            .default_event_id(EventId::new(WakeEvent::HeartbeatPublished.id()))
            .create()
            .map_err(|err| port_error("notifier", &name, err))?;

        let name = control_service_name(rig);
        let control_listener = open_event(node, &name, &CONTROL_EVENT)?
            .listener_builder()
            .create()
            .map_err(|err| port_error("listener", &name, err))?;

        Ok(DaemonPorts {
            frames,
            frames_listener,
            labels,
            status,
            rejected,
            status_notifier,
            control_listener,
        })
    }

    fn label_ports(
        node: &Node<Ipc>,
        config: &ServeConfig,
        camera: CameraId,
    ) -> Result<LabelPorts, IpcSetupError> {
        let (width, height) = config.camera_size(camera);
        let name = labels_service_name(&config.rig, camera);
        let publisher = open_pub_sub_slice::<u8, LabelMapHeader>(node, &name, &LABELS_SERVICE)?
            .publisher_builder()
            .initial_max_slice_len(width as usize * height as usize)
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(LABELS_SERVICE.publisher_max_loaned_samples)
            .create()
            .map_err(|err| publisher_error(config, &name, err))?;
        let name = labels_event_service_name(&config.rig, camera);
        let notifier = open_event(node, &name, &LABELS_EVENT)?
            .notifier_builder()
            .default_event_id(EventId::new(WakeEvent::LabelMapPublished.id()))
            .create()
            .map_err(|err| port_error("notifier", &name, err))?;
        Ok(LabelPorts {
            publisher,
            notifier,
        })
    }

    /// Touches every page of the label sample each publisher loans first, so the first
    /// published maps pay no page faults; the loan is dropped unsent: planners see nothing.
    ///
    /// Only that one sample can be touched: a publisher lends one sample at a time and iceoryx2
    /// hands a returned sample out again first (its free list is LIFO), so loaning in a loop
    /// would touch the same sample again. The other samples (those a planner still holds while
    /// the next map is written) fault in on their first use, within the first few frames.
    /// The frame samples belong to the sensor's publisher and the workspaces are touched by
    /// each branch's warm-up pass.
    pub fn warm_up_label_pages(&self) {
        for ports in &self.labels {
            match ports
                .publisher
                .loan_slice_uninit(ports.publisher.initial_max_slice_len())
            {
                Ok(mut loan) => {
                    for byte in loan.payload_mut() {
                        byte.write(0);
                    }
                }
                Err(err) => tracing::warn!(?err, "cannot loan a label sample to warm it up"),
            }
        }
    }

    /// Sends `event` on the status service and notifies [`WakeEvent::FrameRejected`].
    pub fn publish_rejection(&self, event: RejectedFrameEvent) {
        if let Err(err) = self.rejected.send_copy(event) {
            tracing::warn!(?err, "cannot publish a rejected-frame event");
        }
        self.notify_status(WakeEvent::FrameRejected);
    }

    /// Sends `heartbeat` and notifies [`WakeEvent::HeartbeatPublished`].
    pub fn publish_heartbeat(&self, heartbeat: StatusHeartbeat) {
        if let Err(err) = self.status.send_copy(heartbeat) {
            tracing::warn!(?err, "cannot publish a heartbeat");
        }
        self.notify_status(WakeEvent::HeartbeatPublished);
    }

    fn notify_status(&self, event: WakeEvent) {
        if let Err(err) = self
            .status_notifier
            .notify_with_custom_event_id(EventId::new(event.id()))
        {
            tracing::warn!(?err, "cannot notify the status event");
        }
    }
}
