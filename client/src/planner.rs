//! The planner side: receiving label maps zero-copy, per camera or as matched pairs.

use core::marker::PhantomData;
use core::time::Duration;
use std::time::Instant;

use iceoryx2::port::ReceiveError;
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::waitset::{WaitSetAttachmentError, WaitSetRunError, WaitSetRunResult};
use semshare_proto::{
    ArrivalPeriod, CameraId, Idle, InferenceMode, LABELS_EVENT, LABELS_SERVICE, LabelFlags,
    LabelMapHeader, LabelMapValidationError, RigName, WaitStep, WaitStrategy, WaitTuning,
    labels_event_service_name, labels_service_name, monotonic_now_ns, open_event,
    open_pub_sub_slice,
};

use crate::ipc::{IpcSetupError, create_node, create_waitset, subscribe};
use crate::signal::{TerminationSignal, termination_requested};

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
    /// SIGINT or SIGTERM was received, during this wait or before it (a termination request
    /// stays requested, so every later wait returns this at once); nothing was received.
    #[error("interrupted by {signal}")]
    Interrupted {
        /// The signal.
        signal: TerminationSignal,
    },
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

impl LabelMapWaitError {
    /// The signal, if the wait ended because SIGINT or SIGTERM was received.
    pub fn termination_signal(&self) -> Option<TerminationSignal> {
        match self {
            LabelMapWaitError::Interrupted { signal } => Some(*signal),
            _ => None,
        }
    }
}

/// Waiting for a matched pair of label maps failed.
#[derive(Debug, thiserror::Error)]
pub enum LabelPairWaitError {
    /// Receiving one of the maps failed, or the wait was interrupted
    /// ([`LabelMapWaitError::Interrupted`]).
    #[error(transparent)]
    LabelMap(#[from] LabelMapWaitError),
}

impl LabelPairWaitError {
    /// The signal, if the wait ended because SIGINT or SIGTERM was received.
    pub fn termination_signal(&self) -> Option<TerminationSignal> {
        match self {
            LabelPairWaitError::LabelMap(error) => error.termination_signal(),
        }
    }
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
///
/// Every wait idles between polls as its [`WaitStrategy`] says ([`PlannerClient::set_wait`];
/// default [`WaitStrategy::Block`]) and ends with [`LabelMapWaitError::Interrupted`] once SIGINT
/// or SIGTERM has been received ([`crate::termination_requested`]).
#[derive(Debug)]
pub struct PlannerClient {
    subscribers: [Subscriber<ipc::Service, [u8], LabelMapHeader>; 2],
    listeners: [Listener<ipc::Service>; 2],
    waitset: WaitSet<ipc::Service>,
    strategy: WaitStrategy,
    tuning: WaitTuning,
    arrivals: Arrivals,
    /// The maps a [`PlannerClient::wait_pair`] that timed out held, waiting for their partner:
    /// the next call (or any receive of that camera) starts from them, so a pair whose two maps
    /// straddle a timeout is not lost.
    pending: [Option<ReceivedMap>; 2],
    node: Node<ipc::Service>,
}

/// What a [`WaitStrategy::Predictive`] wait knows of the stream: the period of frame pairs (the
/// arrival of the first map of each new sequence), each camera's newest sequence, and the
/// caller's expected time.
#[derive(Clone, Copy, Debug, Default)]
struct Arrivals {
    pairs: ArrivalPeriod,
    newest: [Option<u64>; 2],
    expected_ns: Option<u64>,
}

impl Arrivals {
    fn record(&mut self, camera: CameraId, sequence: u64, at_ns: u64) {
        if self.newest[camera.index()].is_some_and(|newest| sequence < newest) {
            // The sensor restarted its count: forget which maps were outstanding.
            self.newest = [None, None];
        }
        if self
            .newest
            .iter()
            .flatten()
            .all(|&newest| sequence > newest)
        {
            self.pairs.observe(at_ns);
        }
        self.newest[camera.index()] = Some(sequence);
        self.expected_ns = None;
    }

    /// When the next map of one of `cameras` is due: the caller's expected time; else, if one
    /// of them still lacks the newest pair's map, when that pair's first map came (its partner
    /// follows closely); else one pair period after it.
    fn due_ns(&self, cameras: &[CameraId]) -> Option<u64> {
        if self.expected_ns.is_some() {
            return self.expected_ns;
        }
        let newest = self.newest.iter().flatten().max();
        if cameras
            .iter()
            .any(|camera| self.newest[camera.index()].as_ref() < newest)
        {
            return self.pairs.last_ns();
        }
        self.pairs.next_due_ns()
    }
}

impl PlannerClient {
    /// Opens (or creates) `semshare/<rig>/labels/{cam120,cam60}` and their events with the
    /// contract's settings, under the shared-memory prefix `prefix`.
    pub fn new(prefix: &str, rig: &RigName) -> Result<PlannerClient, PlannerClientCreateError> {
        let node = create_node(prefix, "semshare-planner")?;
        let subscriber = |camera: CameraId| -> Result<_, IpcSetupError> {
            let name = labels_service_name(rig, camera);
            let settings = LABELS_SERVICE;
            let service = open_pub_sub_slice::<u8, LabelMapHeader>(&node, &name, &settings)?;
            subscribe(&service, &name, &settings)
        };
        let listener = |camera: CameraId| -> Result<_, IpcSetupError> {
            let name = labels_event_service_name(rig, camera);
            open_event(&node, &name, &LABELS_EVENT)?
                .listener_builder()
                .create()
                .map_err(|source| IpcSetupError::Listener {
                    service: name.clone(),
                    source,
                })
        };
        let subscribers = [subscriber(CameraId::Cam120)?, subscriber(CameraId::Cam60)?];
        let listeners = [listener(CameraId::Cam120)?, listener(CameraId::Cam60)?];
        let waitset = create_waitset()?;
        Ok(PlannerClient {
            subscribers,
            listeners,
            waitset,
            strategy: WaitStrategy::Block,
            tuning: WaitTuning::DEFAULT,
            arrivals: Arrivals::default(),
            pending: [None, None],
            node,
        })
    }

    /// The iceoryx2 node. It is created with iceoryx2's signal handling disabled, so its
    /// `wait` does not report SIGINT/SIGTERM: use [`crate::termination_requested`] or
    /// [`crate::sleep_until`].
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    /// How the waits idle from now on, with the default [`WaitTuning`].
    pub fn set_wait(&mut self, strategy: WaitStrategy) {
        self.strategy = strategy;
    }

    /// The time bounds of [`WaitStrategy::Backoff`] and [`WaitStrategy::Predictive`].
    pub fn set_wait_tuning(&mut self, tuning: WaitTuning) {
        self.tuning = tuning;
    }

    /// The strategy the waits use.
    pub fn wait_strategy(&self) -> WaitStrategy {
        self.strategy
    }

    /// For [`WaitStrategy::Predictive`]: the next map is due at `at_ns` (`CLOCK_MONOTONIC`),
    /// instead of the time learned from the stream's period; holds until a map arrives.
    pub fn expect_next_map_at(&mut self, at_ns: u64) {
        self.arrivals.expected_ns = Some(at_ns);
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
        let idle = self.start_idle();
        loop {
            check_termination()?;
            if let Some(received) = self.receive(camera)? {
                return Ok(Some(LabelMap::new(received)));
            }
            if !self.idle(&idle, &[camera], deadline)? {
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
        let idle = self.start_idle();
        loop {
            check_termination()?;
            for camera in CameraId::ALL {
                if let Some(received) = self.receive(camera)? {
                    return Ok(Some(LabelMap::new(received)));
                }
            }
            if !self.idle(&idle, &CameraId::ALL, deadline)? {
                return Ok(None);
            }
        }
    }

    /// Waits up to `timeout` for maps of both cameras with the same sequence number; `None`
    /// when the time ran out. A map whose partner was dropped (latest wins) is skipped; one
    /// whose partner had not come when the time ran out is kept, and the next wait (of either
    /// kind) starts from it.
    pub fn wait_pair(
        &mut self,
        timeout: Duration,
    ) -> Result<Option<LabelPair<'_>>, LabelPairWaitError> {
        let deadline = Instant::now().checked_add(timeout);
        let idle = self.start_idle();
        let mut held = std::mem::take(&mut self.pending);
        loop {
            check_termination()?;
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
            let waited = self.idle(&idle, &[missing], deadline);
            if !matches!(waited, Ok(true)) {
                // Kept for the next call: the partner may be one publish away.
                self.pending = held;
                return waited.map(|_| None).map_err(Into::into);
            }
        }
    }

    /// Takes the newest map of `camera` from its subscriber and validates a copy of its header.
    fn receive(&mut self, camera: CameraId) -> Result<Option<ReceivedMap>, LabelMapWaitError> {
        if let Some(pending) = self.pending[camera.index()].take() {
            return Ok(Some(pending));
        }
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
        self.arrivals
            .record(camera, header.sequence, received_timestamp_ns);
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

    /// A wait that starts now.
    fn start_idle(&self) -> Idle {
        Idle::new(self.strategy, self.tuning, monotonic_now_ns())
    }

    /// Spends the time until the next poll as `idle` says: spins once, yields, or blocks on the
    /// labels events of `cameras` (until one fires, the plan's limit, the poll fallback, a
    /// signal, or `deadline`; none: forever). `false` when the deadline has passed.
    fn idle(
        &self,
        idle: &Idle,
        cameras: &[CameraId],
        deadline: Option<Instant>,
    ) -> Result<bool, LabelMapWaitError> {
        let now = Instant::now();
        let mut timeout = POLL_FALLBACK;
        if let Some(deadline) = deadline {
            if now >= deadline {
                return Ok(false);
            }
            timeout = timeout.min(deadline - now);
        }
        match idle.step(monotonic_now_ns(), self.arrivals.due_ns(cameras)) {
            WaitStep::Spin => core::hint::spin_loop(),
            WaitStep::Yield => std::thread::yield_now(),
            WaitStep::Block(None) => match cameras {
                [camera] => self.block_on(*camera, timeout)?,
                _ => self.block_on_events(cameras, timeout)?,
            },
            WaitStep::Block(Some(at_most)) => {
                // The plan wants us back on time to spin. iceoryx2's WaitSet rounds a timeout
                // up to whole milliseconds (epoll): block for the whole milliseconds of it and
                // poll through the rest (under 1 ms of spinning more per wait; a sleep there
                // would make a map that arrives during it wait up to 1 ms).
                let at_most = at_most.min(timeout);
                let whole_ms = Duration::from_millis(at_most.as_millis() as u64);
                if whole_ms.is_zero() {
                    core::hint::spin_loop();
                } else {
                    self.block_on_events(cameras, whole_ms)?;
                }
            }
        }
        Ok(true)
    }

    /// Sleeps until `camera`'s labels event fires, `timeout` passes, or a signal arrives.
    fn block_on(&self, camera: CameraId, timeout: Duration) -> Result<(), LabelMapWaitError> {
        // Every id wakes us: label maps, the daemon's death, or ids added later.
        match self.listeners[camera.index()].timed_wait(|_| {}, timeout) {
            // A signal woke us: the caller's next round looks at what it was.
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
            Err(source) => Err(LabelMapWaitError::Wait { camera, source }),
        }
    }

    /// Sleeps until the labels event of one of `cameras` fires, `timeout` (rounded up to whole
    /// milliseconds) passes, or a signal arrives.
    fn block_on_events(
        &self,
        cameras: &[CameraId],
        timeout: Duration,
    ) -> Result<(), LabelMapWaitError> {
        let mut guards = Vec::with_capacity(cameras.len());
        for &camera in cameras {
            let guard = self
                .waitset
                .attach_notification(&self.listeners[camera.index()])
                .map_err(|source| LabelMapWaitError::Attach { camera, source })?;
            guards.push((camera, guard));
        }
        let mut failure = None;
        let outcome = self
            .waitset
            .wait_and_process_once_with_timeout(
                |attachment| {
                    for (camera, guard) in &guards {
                        let camera = *camera;
                        if attachment.has_event_from(guard) {
                            // Consume the ids so the WaitSet does not fire again for them.
                            if let Err(source) = self.listeners[camera.index()].try_wait(|_| {}) {
                                failure = Some(LabelMapWaitError::Wait { camera, source });
                            }
                        }
                    }
                    CallbackProgression::Continue
                },
                timeout,
            )
            .map_err(|source| LabelMapWaitError::WaitSet { source })?;
        drop(guards);
        if let Some(failure) = failure {
            return Err(failure);
        }
        match outcome {
            // A signal woke us (the WaitSet's own signal handling is off, so it reports every
            // interrupted wait as `Interrupt`): the caller's next round looks at what it was.
            WaitSetRunResult::Interrupt
            | WaitSetRunResult::TerminationRequest
            | WaitSetRunResult::StopRequest
            | WaitSetRunResult::AllEventsHandled => Ok(()),
        }
    }
}

/// [`LabelMapWaitError::Interrupted`] once SIGINT or SIGTERM was received.
fn check_termination() -> Result<(), LabelMapWaitError> {
    match termination_requested() {
        Some(signal) => Err(LabelMapWaitError::Interrupted { signal }),
        None => Ok(()),
    }
}
