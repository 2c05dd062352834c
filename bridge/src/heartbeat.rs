//! The bridge's own heartbeat: its counters, once a second, in shared memory
//! (`semshare/<rig>/bridge/<direction>/status`) and on the network under the same key, and a
//! progress line in the log every ten seconds.

use std::time::{Duration, Instant};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use semshare_client::{IpcSetupError, create_node, remove_dead_nodes};
use semshare_proto::{
    BRIDGE_HEARTBEAT_SERVICE, BridgeDirection, BridgeHeartbeat, BridgeStream,
    HEARTBEAT_INTERVAL_NS, RigName, bridge_status_service_name, monotonic_now_ns, open_pub_sub,
};
use zenoh::Wait;

/// A bridge's start on this host: the resources of dead nodes under `prefix` removed (a
/// bridge killed before it left its ports behind: the one publisher slot of each service it
/// publishes), its node (`semshare-bridge-<direction>`), and its heartbeat.
pub(crate) fn start(
    prefix: &str,
    session: &zenoh::Session,
    rig: &RigName,
    direction: BridgeDirection,
    streams: &[BridgeStream],
) -> anyhow::Result<(Node<ipc::Service>, Heartbeat)> {
    let removed = remove_dead_nodes(prefix)?;
    if removed > 0 {
        tracing::info!(removed, "removed the resources of dead iceoryx2 nodes");
    }
    let node = create_node(prefix, &format!("semshare-bridge-{direction}"))?;
    let heartbeat = Heartbeat::new(&node, session, rig, direction, streams)?;
    Ok((node, heartbeat))
}

/// How often the log gets a progress line.
const PROGRESS_INTERVAL: Duration = Duration::from_secs(10);

/// The counters and the two places they are published.
pub(crate) struct Heartbeat {
    /// The counters; the forwarding loops update them.
    pub(crate) counters: BridgeHeartbeat,
    shared_memory: Publisher<ipc::Service, BridgeHeartbeat, ()>,
    network: zenoh::pubsub::Publisher<'static>,
    next_ns: u64,
    next_progress: Instant,
    service: String,
}

impl std::fmt::Debug for Heartbeat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Heartbeat")
            .field("service", &self.service)
            .field("counters", &self.counters)
            .finish_non_exhaustive()
    }
}

/// The heartbeat could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum HeartbeatError {
    /// The shared-memory service or its publisher could not be created: typically another
    /// bridge of the same direction already serves the rig on this prefix.
    #[error(
        "cannot publish the bridge heartbeat on {service:?} ({source}); is another `semshare-bridge {direction}` of this rig running on this prefix?"
    )]
    SharedMemory {
        /// The service.
        service: String,
        /// The direction.
        direction: BridgeDirection,
        /// What failed.
        source: IpcSetupError,
    },
    /// The network publisher could not be declared.
    #[error("declaring the Zenoh publisher {key:?} failed: {message}")]
    Network {
        /// The key.
        key: String,
        /// Zenoh's reason.
        message: String,
    },
}

impl Heartbeat {
    /// The heartbeat of a bridge `direction` of `rig` carrying `streams`, published through
    /// `node` and `session`.
    pub(crate) fn new(
        node: &Node<ipc::Service>,
        session: &zenoh::Session,
        rig: &RigName,
        direction: BridgeDirection,
        streams: &[BridgeStream],
    ) -> Result<Heartbeat, HeartbeatError> {
        let service = bridge_status_service_name(rig, direction);
        let shared_memory_error = |source: IpcSetupError| HeartbeatError::SharedMemory {
            service: service.clone(),
            direction,
            source,
        };
        let factory =
            open_pub_sub::<BridgeHeartbeat, ()>(node, &service, &BRIDGE_HEARTBEAT_SERVICE)
                .map_err(|error| shared_memory_error(error.into()))?;
        let shared_memory = factory
            .publisher_builder()
            .max_loaned_samples(BRIDGE_HEARTBEAT_SERVICE.publisher_max_loaned_samples)
            .create()
            .map_err(|source| {
                shared_memory_error(IpcSetupError::Publisher {
                    service: service.clone(),
                    source,
                })
            })?;
        let network = session
            .declare_publisher(service.clone())
            .encoding(
                zenoh::bytes::Encoding::APPLICATION_OCTET_STREAM
                    .with_schema("semshare.BridgeHeartbeat.v1"),
            )
            .wait()
            .map_err(|error| HeartbeatError::Network {
                key: service.clone(),
                message: error.to_string(),
            })?;
        let streams = streams.iter().fold(0, |bits, stream| bits | stream.bit());
        let now = monotonic_now_ns();
        Ok(Heartbeat {
            counters: BridgeHeartbeat::new(direction, streams, now),
            shared_memory,
            network,
            next_ns: now,
            next_progress: Instant::now() + PROGRESS_INTERVAL,
            service,
        })
    }

    /// Counts `bytes` forwarded on `stream` now.
    pub(crate) fn forwarded(&mut self, stream: BridgeStream, bytes: usize) {
        let counters = &mut self.counters;
        counters.forwarded[stream.index()] += 1;
        counters.forwarded_bytes += bytes as u64;
        counters.last_forward_timestamp_ns = monotonic_now_ns();
    }

    /// How long until the next heartbeat is due (zero when it is).
    pub(crate) fn due_in(&self) -> Duration {
        Duration::from_nanos(self.next_ns.saturating_sub(monotonic_now_ns()))
    }

    /// Publishes the heartbeat if it is due, and logs progress every ten seconds. A failed
    /// publication is logged and counted; the bridge goes on.
    pub(crate) fn tick(&mut self) {
        let now = monotonic_now_ns();
        if now < self.next_ns {
            return;
        }
        self.next_ns = now + HEARTBEAT_INTERVAL_NS;
        self.counters.publish_timestamp_ns = now;
        if let Err(error) = self.shared_memory.send_copy(self.counters) {
            self.counters.failed += 1;
            tracing::warn!(service = %self.service, ?error, "cannot publish the heartbeat");
        }
        if let Err(error) = self.network.put(self.counters.to_bytes().to_vec()).wait() {
            self.counters.failed += 1;
            tracing::warn!(key = %self.service, %error, "cannot put the heartbeat");
        }
        if Instant::now() >= self.next_progress {
            self.next_progress += PROGRESS_INTERVAL;
            self.log_progress();
        }
    }

    /// One line with every counter.
    pub(crate) fn log_progress(&self) {
        let c = &self.counters;
        let sum = |values: &[u64; 3]| values.iter().sum::<u64>();
        tracing::info!(
            "forwarded: cam120 labels {}, cam60 labels {}, frame pairs {} ({:.1} MB); \
             dropped (latest wins) {}; malformed {}; failed {}",
            c.forwarded[0],
            c.forwarded[1],
            c.forwarded[2],
            c.forwarded_bytes as f64 / 1e6,
            sum(&c.dropped),
            sum(&c.malformed),
            c.failed,
        );
    }
}
