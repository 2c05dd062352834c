//! The planner side: receiving label maps zero-copy, per camera or as matched pairs.

use core::marker::PhantomData;
use core::time::Duration;
use std::time::Instant;

use iceoryx2::port::ReceiveError;
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::waitset::{WaitSetAttachmentError, WaitSetRunError};
use semshare_proto::{
    CameraId, InferenceMode, LABELS_EVENT, LABELS_SERVICE, LabelFlags, LabelMapHeader,
    LabelMapValidationError, RigName, WakeEvent, labels_event_service_name, labels_service_name,
    monotonic_now_ns,
};

use crate::ipc::{IpcSetupError, create_node, service_name, with_pubsub_settings};

/// The longest a wait sleeps between polls of the subscriber: a daemon that sends without
/// notifying is still seen, with this much extra latency.
const POLL_FALLBACK: Duration = Duration::from_millis(50);

/// Creating a [`PlannerClient`] failed.
#[derive(Debug, thiserror::Error)]
pub enum PlannerClientCreateError {
    /// Opening the labels services failed.
    #[error(transparent)]
    Ipc(#[from] IpcSetupError),
}

/// Waiting for one camera's label map failed. The offending sample is released.
#[derive(Debug, thiserror::Error)]
pub enum LabelMapWaitError {
    /// iceoryx2 could not receive (e.g. the subscriber holds its maximum of borrowed samples).
    #[error("receiving a {camera} label map failed: {source:?}")]
    Receive {
        /// The camera.
        camera: CameraId,
        /// iceoryx2's reason.
        source: ReceiveError,
    },
    /// Waiting on the labels event failed.
    #[error("waiting on the {camera} labels event failed: {source:?}")]
    Wait {
        /// The camera.
        camera: CameraId,
        /// iceoryx2's reason.
        source: ListenerWaitError,
    },
    /// A labels listener could not be attached to the client's WaitSet.
    #[error("attaching the {camera} labels event to a WaitSet failed: {source:?}")]
    Attach {
        /// The camera.
        camera: CameraId,
        /// iceoryx2's reason.
        source: WaitSetAttachmentError,
    },
    /// Waiting on the WaitSet failed.
    #[error("waiting on the labels events failed: {source:?}")]
    WaitSet {
        /// iceoryx2's reason.
        source: WaitSetRunError,
    },
    /// The map's header failed [`LabelMapHeader::validate`]; the map was dropped unread.
    #[error("a {camera} label map (sequence {sequence}) is malformed: {error}")]
    Invalid {
        /// The service it arrived on.
        camera: CameraId,
        /// `sequence` as written in the header (untrusted).
        sequence: u64,
        /// The failed check.
        error: LabelMapValidationError,
    },
    /// A valid map names another camera than the service it arrived on.
    #[error("a label map for {found} arrived on the {camera} labels service")]
    WrongCamera {
        /// The service it arrived on.
        camera: CameraId,
        /// The camera in the header.
        found: CameraId,
    },
}

/// Waiting for a matched pair of label maps failed.
#[derive(Debug, thiserror::Error)]
pub enum LabelPairWaitError {
    /// Receiving one of the maps failed.
    #[error(transparent)]
    LabelMap(#[from] LabelMapWaitError),
}

/// A received, validated label map, still in shared memory: holding it keeps the sample
/// borrowed (each labels subscriber may borrow one), so the next map of this camera can only be
/// received once it is dropped. The borrow of the [`PlannerClient`] enforces that.
#[derive(Debug)]
pub struct LabelMap<'client> {
    received: ReceivedMap,
    _client: PhantomData<&'client mut PlannerClient>,
}

/// A sample whose copied header passed validation.
#[derive(Debug)]
struct ReceivedMap {
    sample: Sample<ipc::Service, [u8], LabelMapHeader>,
    header: LabelMapHeader,
    camera: CameraId,
    mode: InferenceMode,
    width: usize,
    height: usize,
    received_timestamp_ns: u64,
}

impl LabelMap<'_> {
    fn new(received: ReceivedMap) -> Self {
        LabelMap {
            received,
            _client: PhantomData,
        }
    }

    /// The header, as validated (a copy taken at receipt, so it cannot change underneath).
    pub fn header(&self) -> &LabelMapHeader {
        &self.received.header
    }

    /// The class index of every pixel, row-major, `width·height` bytes, pixel `(x, y)` at
    /// `y·width + x`. Read in place from shared memory; values are whatever the daemon wrote
    /// (class table 1 has indices 0–5; treat others as background).
    pub fn labels(&self) -> &[u8] {
        self.received.sample.payload()
    }

    /// Columns.
    pub fn width(&self) -> usize {
        self.received.width
    }

    /// Rows.
    pub fn height(&self) -> usize {
        self.received.height
    }

    /// The camera the map belongs to.
    pub fn camera(&self) -> CameraId {
        self.received.camera
    }

    /// The frame pair's sequence number.
    pub fn sequence(&self) -> u64 {
        self.received.header.sequence
    }

    /// The mode that computed it.
    pub fn mode(&self) -> InferenceMode {
        self.received.mode
    }

    /// The header's flags.
    pub fn flags(&self) -> LabelFlags {
        self.received.header.label_flags()
    }

    /// When this client took the map from the service, ns of `CLOCK_MONOTONIC`.
    pub fn received_timestamp_ns(&self) -> u64 {
        self.received.received_timestamp_ns
    }
}

/// Both cameras' label maps of one frame pair (equal sequence numbers).
#[derive(Debug)]
pub struct LabelPair<'client> {
    /// CAM-120's map.
    pub cam120: LabelMap<'client>,
    /// CAM-60's map.
    pub cam60: LabelMap<'client>,
}

impl LabelPair<'_> {
    /// The frame pair's sequence number.
    pub fn sequence(&self) -> u64 {
        self.cam120.sequence()
    }

    /// The map of `camera`.
    pub fn get(&self, camera: CameraId) -> &LabelMap<'_> {
        match camera {
            CameraId::Cam120 => &self.cam120,
            CameraId::Cam60 => &self.cam60,
        }
    }
}

/// A planner's connection to both labels services and their events.
///
/// Latest map wins: a planner that falls behind gets the newest map of each camera, older ones
/// are dropped. Ports are not `Send`: create and use the client on one thread.
#[derive(Debug)]
pub struct PlannerClient {
    subscribers: [Subscriber<ipc::Service, [u8], LabelMapHeader>; 2],
    listeners: [Listener<ipc::Service>; 2],
    waitset: WaitSet<ipc::Service>,
    node: Node<ipc::Service>,
}

impl PlannerClient {
    /// Opens (or creates) `semshare/<rig>/labels/{cam120,cam60}` and their events with the
    /// contract's settings, under the shared-memory prefix `prefix`.
    pub fn new(prefix: &str, rig: &RigName) -> Result<PlannerClient, PlannerClientCreateError> {
        let node = create_node(prefix, "semshare-planner")?;
        let subscriber = |camera: CameraId| -> Result<_, IpcSetupError> {
            let name = labels_service_name(rig, camera);
            let settings = LABELS_SERVICE;
            with_pubsub_settings(
                node.service_builder(&service_name(&name)?)
                    .publish_subscribe::<[u8]>()
                    .user_header::<LabelMapHeader>(),
                &settings,
            )
            .open_or_create()
            .map_err(|source| IpcSetupError::PublishSubscribe {
                service: name.clone(),
                source,
            })?
            .subscriber_builder()
            .buffer_size(settings.subscriber_max_buffer_size)
            .create()
            .map_err(|source| IpcSetupError::Subscriber {
                service: name.clone(),
                source,
            })
        };
        let listener = |camera: CameraId| -> Result<_, IpcSetupError> {
            let name = labels_event_service_name(rig, camera);
            let settings = LABELS_EVENT;
            node.service_builder(&service_name(&name)?)
                .event()
                .max_notifiers(settings.max_notifiers)
                .max_listeners(settings.max_listeners)
                .max_nodes(settings.max_nodes)
                .event_id_max_value(settings.event_id_max_value)
                .notifier_dead_event(EventId::new(WakeEvent::NotifierDied.id()))
                .open_or_create()
                .map_err(|source| IpcSetupError::Event {
                    service: name.clone(),
                    source,
                })?
                .listener_builder()
                .create()
                .map_err(|source| IpcSetupError::Listener {
                    service: name.clone(),
                    source,
                })
        };
        let subscribers = [subscriber(CameraId::Cam120)?, subscriber(CameraId::Cam60)?];
        let listeners = [listener(CameraId::Cam120)?, listener(CameraId::Cam60)?];
        let waitset = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(IpcSetupError::WaitSet)?;
        Ok(PlannerClient {
            subscribers,
            listeners,
            waitset,
            node,
        })
    }

    /// The iceoryx2 node (e.g. for `node.wait(period)`, which returns on SIGINT/SIGTERM).
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    /// The newest unreceived map of `camera`, without waiting; `None` if there is none.
    pub fn try_label_map(
        &mut self,
        camera: CameraId,
    ) -> Result<Option<LabelMap<'_>>, LabelMapWaitError> {
        Ok(self.receive(camera)?.map(LabelMap::new))
    }

    /// Waits up to `timeout` for a map of `camera` (returns at once if an unreceived one is
    /// there); `None` when the time ran out.
    pub fn wait_label_map(
        &mut self,
        camera: CameraId,
        timeout: Duration,
    ) -> Result<Option<LabelMap<'_>>, LabelMapWaitError> {
        let deadline = Instant::now().checked_add(timeout);
        loop {
            if let Some(received) = self.receive(camera)? {
                return Ok(Some(LabelMap::new(received)));
            }
            if !self.wait_for_event(camera, deadline)? {
                return Ok(None);
            }
        }
    }

    /// Waits up to `timeout` for a map of either camera (CAM-120 first when both are there);
    /// `None` when the time ran out. For monitors that take every map as it comes.
    pub fn wait_any(
        &mut self,
        timeout: Duration,
    ) -> Result<Option<LabelMap<'_>>, LabelMapWaitError> {
        let deadline = Instant::now().checked_add(timeout);
        loop {
            for camera in CameraId::ALL {
                if let Some(received) = self.receive(camera)? {
                    return Ok(Some(LabelMap::new(received)));
                }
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
            let attach = |camera: CameraId| {
                self.waitset
                    .attach_notification(&self.listeners[camera.index()])
                    .map_err(|source| LabelMapWaitError::Attach { camera, source })
            };
            let guards = [attach(CameraId::Cam120)?, attach(CameraId::Cam60)?];
            let mut failure = None;
            self.waitset
                .wait_and_process_once_with_timeout(
                    |attachment| {
                        for camera in CameraId::ALL {
                            if attachment.has_event_from(&guards[camera.index()]) {
                                // Consume the ids so the WaitSet does not fire again for them.
                                if let Err(source) = self.listeners[camera.index()].try_wait(|_| {})
                                {
                                    failure = Some(LabelMapWaitError::Wait { camera, source });
                                }
                            }
                        }
                        CallbackProgression::Continue
                    },
                    wait,
                )
                .map_err(|source| LabelMapWaitError::WaitSet { source })?;
            drop(guards);
            if let Some(failure) = failure {
                return Err(failure);
            }
        }
    }

    /// Waits up to `timeout` for maps of both cameras with the same sequence number; `None`
    /// when the time ran out. A map whose partner was dropped (latest wins) is skipped.
    pub fn wait_pair(
        &mut self,
        timeout: Duration,
    ) -> Result<Option<LabelPair<'_>>, LabelPairWaitError> {
        let deadline = Instant::now().checked_add(timeout);
        let mut held: [Option<ReceivedMap>; 2] = [None, None];
        loop {
            let mut progressed = true;
            while progressed {
                progressed = false;
                for camera in CameraId::ALL {
                    let other = 1 - camera.index();
                    let behind = match (&held[camera.index()], &held[other]) {
                        (None, _) => true,
                        (Some(mine), Some(theirs)) => mine.header.sequence < theirs.header.sequence,
                        (Some(_), None) => false,
                    };
                    if behind {
                        // Release the old map first: the subscriber may borrow only one.
                        held[camera.index()] = None;
                        if let Some(received) = self.receive(camera)? {
                            held[camera.index()] = Some(received);
                            progressed = true;
                        }
                    }
                }
            }
            match held {
                [Some(cam120), Some(cam60)] if cam120.header.sequence == cam60.header.sequence => {
                    return Ok(Some(LabelPair {
                        cam120: LabelMap::new(cam120),
                        cam60: LabelMap::new(cam60),
                    }));
                }
                _ => {}
            }
            let missing = match &held {
                [Some(cam120), Some(cam60)] if cam120.header.sequence > cam60.header.sequence => {
                    CameraId::Cam60
                }
                [Some(_), Some(_)] | [None, _] => CameraId::Cam120,
                [Some(_), None] => CameraId::Cam60,
            };
            if !self.wait_for_event(missing, deadline)? {
                return Ok(None);
            }
        }
    }

    /// Takes the newest map of `camera` from its subscriber and validates a copy of its header.
    fn receive(&self, camera: CameraId) -> Result<Option<ReceivedMap>, LabelMapWaitError> {
        let Some(sample) = self.subscribers[camera.index()]
            .receive()
            .map_err(|source| LabelMapWaitError::Receive { camera, source })?
        else {
            return Ok(None);
        };
        let received_timestamp_ns = monotonic_now_ns();
        let header = *sample.user_header();
        let geometry = header.validate(sample.payload().len()).map_err(|error| {
            LabelMapWaitError::Invalid {
                camera,
                sequence: header.sequence,
                error,
            }
        })?;
        if geometry.camera != camera {
            return Err(LabelMapWaitError::WrongCamera {
                camera,
                found: geometry.camera,
            });
        }
        Ok(Some(ReceivedMap {
            sample,
            header,
            camera,
            mode: geometry.mode,
            width: geometry.width,
            height: geometry.height,
            received_timestamp_ns,
        }))
    }

    /// Sleeps until `camera`'s labels event fires, the poll fallback passes, or `deadline`
    /// (none: forever); `false` when the deadline has passed.
    fn wait_for_event(
        &self,
        camera: CameraId,
        deadline: Option<Instant>,
    ) -> Result<bool, LabelMapWaitError> {
        let timeout = match deadline {
            Some(deadline) => {
                let now = Instant::now();
                if now >= deadline {
                    return Ok(false);
                }
                (deadline - now).min(POLL_FALLBACK)
            }
            None => POLL_FALLBACK,
        };
        // Every id wakes us: label maps, the daemon's death, or ids added later.
        self.listeners[camera.index()]
            .timed_wait(|_| {}, timeout)
            .map_err(|source| LabelMapWaitError::Wait { camera, source })?;
        Ok(true)
    }
}
