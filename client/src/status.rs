//! The monitor side: the daemon's heartbeats and rejected-frame reports.

use core::time::Duration;
use std::time::Instant;

use iceoryx2::port::ReceiveError;
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use semshare_proto::{
    BRIDGE_HEARTBEAT_SERVICE, BridgeDirection, BridgeHeartbeat, HEARTBEAT_SERVICE,
    REJECTED_FRAME_MAGIC, REJECTED_FRAME_VERSION, REJECTED_FRAMES_SERVICE, RejectedFrameEvent,
    RigName, STATUS_EVENT, STATUS_HEARTBEAT_MAGIC, STATUS_HEARTBEAT_VERSION, StatusHeartbeat,
    bridge_status_service_name, open_event, open_pub_sub, rejected_frames_service_name,
    status_event_service_name, status_service_name,
};

use crate::ipc::{IpcSetupError, create_node, subscribe};
use crate::signal::{TerminationSignal, termination_requested};

/// The longest a wait sleeps between polls when no event arrives.
const POLL_FALLBACK: Duration = Duration::from_millis(100);

/// Creating a [`StatusClient`] failed.
#[derive(Debug, thiserror::Error)]
pub enum StatusClientCreateError {
    /// Opening the status services failed.
    #[error(transparent)]
    Ipc(#[from] IpcSetupError),
}

/// Receiving a heartbeat or a rejection report failed.
#[derive(Debug, thiserror::Error)]
pub enum StatusReceiveError {
    /// iceoryx2 could not receive.
    #[error("receiving from {service} failed: {source:?}")]
    Receive {
        /// `heartbeat` or `rejected`.
        service: &'static str,
        /// iceoryx2's reason.
        source: ReceiveError,
    },
    /// Waiting on the status event failed.
    #[error("waiting on the status event failed: {0:?}")]
    Wait(ListenerWaitError),
    /// SIGINT or SIGTERM was received, during this wait or before it; nothing was received.
    #[error("interrupted by {0}")]
    Interrupted(TerminationSignal),
    /// A heartbeat has a wrong magic or version; it was dropped.
    #[error("a heartbeat has magic {magic:#010x} and version {version}")]
    BadHeartbeat {
        /// The magic found.
        magic: u32,
        /// The version found.
        version: u32,
    },
    /// A bridge heartbeat has a wrong magic, version or direction; it was dropped.
    #[error("a bridge heartbeat has magic {magic:#010x}, version {version}, direction {direction}")]
    BadBridgeHeartbeat {
        /// The magic found.
        magic: u32,
        /// The version found.
        version: u32,
        /// The direction code found.
        direction: u32,
    },
    /// A rejection report has a wrong magic or version; it was dropped.
    #[error("a rejected-frame report has magic {magic:#010x} and version {version}")]
    BadRejection {
        /// The magic found.
        magic: u32,
        /// The version found.
        version: u32,
    },
}

/// A bridge heartbeat service and the client's subscriber of it.
#[derive(Debug)]
struct BridgeStatus {
    service: iceoryx2::service::port_factory::publish_subscribe::PortFactory<
        ipc::Service,
        BridgeHeartbeat,
        (),
    >,
    subscriber: Subscriber<ipc::Service, BridgeHeartbeat, ()>,
}

/// A monitor's connection to `semshare/<rig>/status`, `…/status/rejected` and their event,
/// and to the heartbeats of the rig's bridges (`semshare/<rig>/bridge/{out,in}/status`).
/// Heartbeats and reports are small and copied out of shared memory.
#[derive(Debug)]
pub struct StatusClient {
    heartbeats: Subscriber<ipc::Service, StatusHeartbeat, ()>,
    bridges: [BridgeStatus; 2],
    rejections: Subscriber<ipc::Service, RejectedFrameEvent, ()>,
    listener: Listener<ipc::Service>,
    _node: Node<ipc::Service>,
}

impl StatusClient {
    /// Opens (or creates) the status services with the contract's settings under `prefix`.
    pub fn new(prefix: &str, rig: &RigName) -> Result<StatusClient, StatusClientCreateError> {
        let node = create_node(prefix, "semshare-status")?;

        let name = status_service_name(rig);
        let settings = HEARTBEAT_SERVICE;
        let heartbeats = subscribe(
            &open_pub_sub::<StatusHeartbeat, ()>(&node, &name, &settings)
                .map_err(IpcSetupError::from)?,
            &name,
            &settings,
        )?;

        let name = rejected_frames_service_name(rig);
        let settings = REJECTED_FRAMES_SERVICE;
        let rejections = subscribe(
            &open_pub_sub::<RejectedFrameEvent, ()>(&node, &name, &settings)
                .map_err(IpcSetupError::from)?,
            &name,
            &settings,
        )?;

        let bridge = |direction: BridgeDirection| {
            let name = bridge_status_service_name(rig, direction);
            let settings = BRIDGE_HEARTBEAT_SERVICE;
            let service = open_pub_sub::<BridgeHeartbeat, ()>(&node, &name, &settings)
                .map_err(IpcSetupError::from)?;
            let subscriber = subscribe(&service, &name, &settings)?;
            Ok::<_, IpcSetupError>(BridgeStatus {
                service,
                subscriber,
            })
        };
        let bridges = [bridge(BridgeDirection::Out)?, bridge(BridgeDirection::In)?];

        let name = status_event_service_name(rig);
        let listener = open_event(&node, &name, &STATUS_EVENT)
            .map_err(IpcSetupError::from)?
            .listener_builder()
            .create()
            .map_err(|source| IpcSetupError::Listener {
                service: name.clone(),
                source,
            })?;
        Ok(StatusClient {
            heartbeats,
            bridges,
            rejections,
            listener,
            _node: node,
        })
    }

    /// The newest unreceived heartbeat, without waiting (a new client gets the latest one the
    /// daemon sent: the service keeps a history of 1).
    pub fn try_heartbeat(&self) -> Result<Option<StatusHeartbeat>, StatusReceiveError> {
        let Some(sample) =
            self.heartbeats
                .receive()
                .map_err(|source| StatusReceiveError::Receive {
                    service: "heartbeat",
                    source,
                })?
        else {
            return Ok(None);
        };
        let heartbeat = *sample.payload();
        if heartbeat.magic != STATUS_HEARTBEAT_MAGIC
            || heartbeat.version != STATUS_HEARTBEAT_VERSION
        {
            return Err(StatusReceiveError::BadHeartbeat {
                magic: heartbeat.magic,
                version: heartbeat.version,
            });
        }
        Ok(Some(heartbeat))
    }

    /// The newest unreceived heartbeat of the rig's bridge of `direction` on this host, without
    /// waiting (history 1: a new client gets the latest one at once, while the bridge runs).
    pub fn try_bridge_heartbeat(
        &self,
        direction: BridgeDirection,
    ) -> Result<Option<BridgeHeartbeat>, StatusReceiveError> {
        let Some(sample) = self
            .bridge(direction)
            .subscriber
            .receive()
            .map_err(|source| StatusReceiveError::Receive {
                service: "bridge heartbeat",
                source,
            })?
        else {
            return Ok(None);
        };
        let heartbeat = *sample.payload();
        if !heartbeat.is_valid() {
            return Err(StatusReceiveError::BadBridgeHeartbeat {
                magic: heartbeat.magic,
                version: heartbeat.version,
                direction: heartbeat.direction,
            });
        }
        Ok(Some(heartbeat))
    }

    /// Waits up to `timeout` for a heartbeat of the rig's bridge of `direction` on this host;
    /// `None` at once when no such bridge runs (its service has no publisher), or when the time
    /// ran out.
    pub fn wait_bridge_heartbeat(
        &self,
        direction: BridgeDirection,
        timeout: Duration,
    ) -> Result<Option<BridgeHeartbeat>, StatusReceiveError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(signal) = termination_requested() {
                return Err(StatusReceiveError::Interrupted(signal));
            }
            if self
                .bridge(direction)
                .service
                .dynamic_config()
                .number_of_publishers()
                == 0
            {
                return Ok(None);
            }
            if let Some(heartbeat) = self.try_bridge_heartbeat(direction)? {
                return Ok(Some(heartbeat));
            }
            if Instant::now() >= deadline {
                return Ok(None);
            }
            // A bridge publishes once a second and notifies no event: poll.
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn bridge(&self, direction: BridgeDirection) -> &BridgeStatus {
        &self.bridges[match direction {
            BridgeDirection::Out => 0,
            BridgeDirection::In => 1,
        }]
    }

    /// The oldest unreceived rejection report (up to 16 are buffered), without waiting.
    pub fn try_rejected(&self) -> Result<Option<RejectedFrameEvent>, StatusReceiveError> {
        let Some(sample) =
            self.rejections
                .receive()
                .map_err(|source| StatusReceiveError::Receive {
                    service: "rejected",
                    source,
                })?
        else {
            return Ok(None);
        };
        let report = *sample.payload();
        if report.magic != REJECTED_FRAME_MAGIC || report.version != REJECTED_FRAME_VERSION {
            return Err(StatusReceiveError::BadRejection {
                magic: report.magic,
                version: report.version,
            });
        }
        Ok(Some(report))
    }

    /// Waits up to `timeout` for a heartbeat; `None` when the time ran out,
    /// [`StatusReceiveError::Interrupted`] once SIGINT or SIGTERM was received.
    pub fn wait_heartbeat(
        &self,
        timeout: Duration,
    ) -> Result<Option<StatusHeartbeat>, StatusReceiveError> {
        let deadline = Instant::now().checked_add(timeout);
        loop {
            if let Some(signal) = termination_requested() {
                return Err(StatusReceiveError::Interrupted(signal));
            }
            if let Some(heartbeat) = self.try_heartbeat()? {
                return Ok(Some(heartbeat));
            }
            let wait = match deadline {
                Some(deadline) => {
                    let now = Instant::now();
                    if now >= deadline {
                        return Ok(None);
                    }
                    (deadline - now).min(POLL_FALLBACK)
                }
                None => POLL_FALLBACK,
            };
            match self.listener.timed_wait(|_| {}, wait) {
                // A signal woke us: the next round looks at what it was.
                Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
                Err(error) => return Err(StatusReceiveError::Wait(error)),
            }
        }
    }
}
