//! The IPC thread's loop: wait, take frame pairs, validate, dispatch handles to the branches,
//! publish the label maps the pipeline finished, heartbeat, reject.

use std::collections::VecDeque;
use std::time::Duration;

use crossbeam_channel::{Receiver, Sender};
use iceoryx2::prelude::*;
use semshare_proto::{
    ArrivalPeriod, CLASS_TABLE_ID, CameraId, HEARTBEAT_INTERVAL_NS, Idle, LABEL_MAP_MAGIC,
    LABEL_MAP_VERSION, LabelMapHeader, RejectedFrameEvent, StatusHeartbeat, ValidatedFramePair,
    WaitStep, WaitStrategy, WaitTuning, WakeEvent, monotonic_now_ns, thread_cpu_time_ns,
};

use super::{DaemonNode, FrameSample, Ipc, LabelLoan, PairWakeups};
use crate::borrow::{Lease, LentFrame, LentLabels};
use crate::config::ServeConfig;
use crate::handoff::{
    BranchJob, BranchReport, ImagePlacement, JoinInput, ModelReloader, ModelStages,
    PAIRS_IN_FLIGHT, PairDone, PipelineAlarm, ReloadOutcome, ReloadRequest, Shutdown,
};
use crate::metrics::{DropCause, Metrics};

/// The IPC thread's loop stopped serving.
#[derive(Debug, thiserror::Error)]
pub enum ServingError {
    /// The iceoryx2 wait set failed.
    #[error("the wait set failed: {0}")]
    WaitSet(String),
    /// A pipeline thread ended unexpectedly.
    #[error("pipeline thread {0} stopped unexpectedly")]
    PipelineStopped(&'static str),
    /// A pipeline thread panicked outside a network call.
    #[error("pipeline thread {0} panicked")]
    PipelinePanicked(String),
}

/// How often the loop looks at the shutdown flag when nothing else wakes it.
const SHUTDOWN_POLL: Duration = Duration::from_millis(100);

/// Everything the IPC thread serves with.
pub struct ServeContext<'a> {
    /// The configuration.
    pub config: &'a ServeConfig,
    /// The daemon's node and ports (this thread's).
    pub node: &'a DaemonNode,
    /// Stop request.
    pub shutdown: &'a Shutdown,
    /// Reload request (`SIGHUP`); the control service's requests are read here.
    pub reload: &'a ReloadRequest,
    /// Starts a reload beside the serving model.
    pub reloader: &'a dyn ModelReloader,
    /// Readable when the join stage finished a pair.
    pub waker: PairWakeups,
    /// Pairs the join stage finished (every model's).
    pub done: Receiver<PairDone>,
    /// Raised when a pipeline thread panicked.
    pub alarm: &'a PipelineAlarm,
    /// Updated with the heartbeat's counters, read by the metrics server.
    pub metrics: &'a Metrics,
}

/// A pair in the pipeline: the IPC thread keeps its frame sample (and, while the branches write
/// them, its label loans) here, lent to the pipeline, until the join stage reports it done.
struct InFlight {
    frame: LentFrame<FrameSample>,
    pair: ValidatedFramePair,
    receive_ns: u64,
    labels: Option<[LentLabels<LabelLoan>; 2]>,
}

/// Leases for every sample that can be lent at once (a frame and two label maps per pair in
/// flight), reused from pair to pair.
const LEASES: usize = 3 * PAIRS_IN_FLIGHT;

impl std::fmt::Debug for ServeContext<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServeContext")
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

/// A reload under way: loading and warming up the new model, then waiting for the pairs in
/// flight to finish before the swap.
#[derive(Debug)]
enum Reload {
    Loading(Receiver<Result<ReloadOutcome, String>>),
    Draining(ModelStages),
}

struct Daemon<'a> {
    ctx: &'a ServeContext<'a>,
    /// The stages of the model serving now.
    stages: ModelStages,
    reload: Option<Reload>,
    slots: [Option<InFlight>; PAIRS_IN_FLIGHT],
    /// Leases not lent now (a `Vec` of capacity [`LEASES`]: pushing one back never allocates).
    leases: Vec<Lease>,
    /// Slots forwarded to the branches that wait for label loans (each publisher loans one
    /// sample at a time, so only one pair holds loans).
    awaiting_labels: VecDeque<usize>,
    labels_holder: Option<usize>,
    heartbeat: StatusHeartbeat,
    last_valid_sequence: Option<u64>,
    /// Pairs taken and rejected since the last valid one: they fill part of the next sequence
    /// gap, which is not all stale then.
    rejected_since_valid: u64,
    rejection_log: RejectionLog,
    arrivals: FrameArrivals,
}

/// What the IPC thread knows of when the next frame pair will come, for
/// [`WaitStrategy::Predictive`]: the period of the pairs that arrived while it was idle (a
/// pair taken late, after the daemon was busy, says nothing about the period), and when it
/// last published labels (a closed-loop sensor sends its next pair right after it got them).
#[derive(Debug, Default)]
struct FrameArrivals {
    period: ArrivalPeriod,
    /// When the last pair in flight was published and the daemon became idle.
    idle_since_ns: Option<u64>,
}

impl FrameArrivals {
    /// A pair captured at `capture_ns` was taken at `receive_ns`.
    fn taken(&mut self, capture_ns: u64, receive_ns: u64) {
        // Arrived while the daemon waited for it: its arrival time is the sensor's rhythm.
        if self.idle_since_ns.is_none_or(|idle| capture_ns >= idle) {
            self.period.observe(receive_ns);
        }
        self.idle_since_ns = None;
    }

    /// When the next pair is due, seen at `now_ns`: right after the daemon's own publish (for
    /// `predictive_late` after it), else one learned period after the last idle arrival.
    fn due_ns(&self, now_ns: u64, tuning: &WaitTuning) -> Option<u64> {
        if let Some(idle) = self.idle_since_ns {
            let late = u64::try_from(tuning.predictive_late.as_nanos()).unwrap_or(u64::MAX);
            if now_ns <= idle.saturating_add(late) {
                return Some(idle);
            }
        }
        self.period.next_due_ns()
    }
}

/// Serves until the shutdown is requested and the pipeline is drained. `stages` are the first
/// model's; a reload swaps others in.
pub fn serve(ctx: ServeContext<'_>, stages: ModelStages) -> Result<(), ServingError> {
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|err| ServingError::WaitSet(format!("{err:?}")))?;
    let attach_error = |err| ServingError::WaitSet(format!("{err:?}"));
    let frames_guard = waitset
        .attach_deadline(&ctx.node.ports().frames_listener, ctx.config.sensor_timeout)
        .map_err(attach_error)?;
    let waker_guard = waitset
        .attach_notification(&ctx.waker.0)
        .map_err(attach_error)?;
    let heartbeat_guard = waitset
        .attach_interval(Duration::from_nanos(HEARTBEAT_INTERVAL_NS))
        .map_err(attach_error)?;
    let _shutdown_guard = waitset
        .attach_interval(SHUTDOWN_POLL)
        .map_err(attach_error)?;
    let control_guard = waitset
        .attach_notification(&ctx.node.ports().control_listener)
        .map_err(attach_error)?;

    let start_ns = monotonic_now_ns();
    let mut daemon = Daemon {
        heartbeat: StatusHeartbeat::new(start_ns, stages.mode.code(), stages.model_id),
        ctx: &ctx,
        stages,
        reload: None,
        slots: Default::default(),
        leases: (0..LEASES).map(|_| Lease::new()).collect(),
        awaiting_labels: VecDeque::with_capacity(PAIRS_IN_FLIGHT),
        labels_holder: None,
        last_valid_sequence: None,
        rejected_since_valid: 0,
        rejection_log: RejectionLog::default(),
        arrivals: FrameArrivals::default(),
    };
    daemon.publish_heartbeat();
    ctx.metrics.set_serving();
    tracing::info!(
        rig = %daemon.ctx.config.rig,
        prefix = %daemon.ctx.config.prefix,
        mode = daemon.stages.mode.name(),
        schedule = daemon.ctx.config.schedule.name(),
        wait = daemon.ctx.config.ipc_wait.name(),
        "ready"
    );

    let cpu_start_ns = thread_cpu_time_ns();
    let result = daemon.serve_loop(
        &waitset,
        &frames_guard,
        &waker_guard,
        &heartbeat_guard,
        &control_guard,
    );
    if result.is_err() {
        daemon.abandon_in_flight();
    }
    let cpu_ns = thread_cpu_time_ns().saturating_sub(cpu_start_ns);
    let pairs = daemon.heartbeat.frames_received.max(1);
    tracing::info!(
        wait = daemon.ctx.config.ipc_wait.name(),
        pairs_received = daemon.heartbeat.frames_received,
        ipc_thread_cpu_ms = format_args!("{:.1}", cpu_ns as f64 / 1e6),
        ipc_thread_cpu_us_per_pair = format_args!("{:.1}", cpu_ns as f64 / 1e3 / pairs as f64),
        "IPC thread CPU time"
    );
    result
}

impl Daemon<'_> {
    fn serve_loop(
        &mut self,
        waitset: &WaitSet<Ipc>,
        frames_guard: &WaitSetGuard<'_, '_, Ipc>,
        waker_guard: &WaitSetGuard<'_, '_, Ipc>,
        heartbeat_guard: &WaitSetGuard<'_, '_, Ipc>,
        control_guard: &WaitSetGuard<'_, '_, Ipc>,
    ) -> Result<(), ServingError> {
        let mut draining = false;
        loop {
            let (mut frames_event, mut sensor_silent, mut pair_done, mut heartbeat_due) =
                (false, false, false, false);
            let mut control_event = false;
            self.wait(waitset, |id| {
                if id.has_event_from(control_guard) {
                    control_event = true;
                }
                if id.has_event_from(frames_guard) {
                    frames_event = true;
                }
                if id.has_missed_deadline(frames_guard) {
                    sensor_silent = true;
                }
                if id.has_event_from(waker_guard) {
                    pair_done = true;
                }
                if id.has_event_from(heartbeat_guard) {
                    heartbeat_due = true;
                }
            })?;
            if let Some(thread) = self.ctx.alarm.raised() {
                return Err(ServingError::PipelinePanicked(thread));
            }
            if frames_event {
                self.drain_frames_listener();
            }
            if sensor_silent && self.heartbeat.sensor_silent == 0 {
                self.heartbeat.sensor_silent = 1;
                self.ctx.metrics.set_sensor_silent(true);
                tracing::warn!(
                    timeout_ms = self.ctx.config.sensor_timeout.as_millis() as u64,
                    "sensor silent: no frame pair within the sensor timeout"
                );
            }
            if pair_done {
                self.ctx.waker.drain();
            }
            // Finished pairs are collected on every wake-up: a byte on the waker may be read before
            // its pair was received from the channel, never after.
            self.publish_finished()?;
            let reload_requested =
                (control_event && self.control_requests_reload()) | self.ctx.reload.take();
            if !draining {
                self.advance_reload(reload_requested);
            }
            if heartbeat_due {
                self.rejection_log.summarize(monotonic_now_ns());
                self.publish_heartbeat();
            }
            if !draining && self.ctx.shutdown.is_requested() {
                draining = true;
                self.ctx.metrics.set_stopping();
                tracing::info!(
                    in_flight = self.in_flight(),
                    "shutdown requested: draining the pairs in flight"
                );
            }
            if draining {
                if self.in_flight() == 0 {
                    self.publish_heartbeat();
                    tracing::info!("drained; stopping");
                    return Ok(());
                }
            } else if !matches!(self.reload, Some(Reload::Draining(_))) {
                self.take_frames()?;
            }
        }
    }

    /// Whether the control service's waiting events include a reload request.
    fn control_requests_reload(&self) -> bool {
        let mut requested = false;
        let result = self
            .ctx
            .node
            .ports()
            .control_listener
            .try_wait(|activation| {
                if activation.id.as_value() == WakeEvent::ReloadRequested.id() {
                    requested = true;
                }
            });
        if let Err(err) = result {
            tracing::warn!(?err, "cannot read the control event");
        }
        requested
    }

    /// Starts a requested reload, takes a finished load, and swaps the new model's stages in
    /// once no pair is in flight (new pairs wait in the frames service meanwhile).
    fn advance_reload(&mut self, requested: bool) {
        if requested {
            if self.reload.is_some() {
                tracing::info!("reload requested while one is under way: ignored");
            } else {
                tracing::info!(weights = %self.ctx.config.weights, "reload requested: loading the weights beside the model serving");
                self.reload = Some(Reload::Loading(self.ctx.reloader.begin(&self.stages)));
            }
        }
        if let Some(Reload::Loading(outcome)) = &self.reload {
            let outcome = match outcome.try_recv() {
                Ok(outcome) => outcome,
                Err(crossbeam_channel::TryRecvError::Empty) => return,
                Err(crossbeam_channel::TryRecvError::Disconnected) => {
                    Err("the reload thread ended without an outcome".to_owned())
                }
            };
            self.reload = None;
            match outcome {
                Ok(ReloadOutcome::Swap(stages)) => {
                    tracing::info!(
                        in_flight = self.in_flight(),
                        "new model warmed up: swapping it in after the pairs in flight"
                    );
                    self.reload = Some(Reload::Draining(stages));
                }
                Ok(ReloadOutcome::Unchanged) => {
                    self.heartbeat.reloads = self.heartbeat.reloads.saturating_add(1);
                    tracing::info!(
                        model_id = format_args!("{:#018x}", self.stages.model_id),
                        "reload: the weights are the model serving; nothing to swap"
                    );
                    self.publish_heartbeat();
                }
                Err(reason) => {
                    self.heartbeat.reload_failures =
                        self.heartbeat.reload_failures.saturating_add(1);
                    tracing::error!("reload refused, the model before keeps serving: {reason}");
                    self.publish_heartbeat();
                }
            }
        }
        if matches!(self.reload, Some(Reload::Draining(_))) && self.in_flight() == 0 {
            let Some(Reload::Draining(stages)) = self.reload.take() else {
                unreachable!("matched above")
            };
            // Dropping the old stages' queues ends their threads (they hold no pair).
            let old = std::mem::replace(&mut self.stages, stages);
            let old_id = old.model_id;
            drop(old);
            self.heartbeat.reloads = self.heartbeat.reloads.saturating_add(1);
            self.heartbeat.model_id = self.stages.model_id;
            self.ctx
                .metrics
                .set_model(self.stages.mode.name(), self.stages.model_id);
            tracing::info!(
                old_model_id = format_args!("{old_id:#018x}"),
                model_id = format_args!("{:#018x}", self.stages.model_id),
                "reloaded: the new model serves from the next pair"
            );
            self.publish_heartbeat();
        }
    }

    /// Waits until the wait set reports at least one event and hands each to `on_event`. While
    /// a pair is in flight the thread blocks (the join's waker ends the wait); while idle it
    /// waits for the next frame pair the way `ipc.wait` says, polling the wait set without
    /// blocking in the phases that spin.
    fn wait(
        &self,
        waitset: &WaitSet<Ipc>,
        mut on_event: impl FnMut(WaitSetAttachmentId<Ipc>),
    ) -> Result<(), ServingError> {
        let strategy = self.ctx.config.ipc_wait;
        let failed = |err| ServingError::WaitSet(format!("{err:?}"));
        let mut callback = |id: WaitSetAttachmentId<Ipc>, any: &mut bool| {
            *any = true;
            on_event(id);
            CallbackProgression::Continue
        };
        if strategy == WaitStrategy::Block || self.in_flight() > 0 {
            let mut any = false;
            waitset
                .wait_and_process_once(|id| callback(id, &mut any))
                .map_err(failed)?;
            return Ok(());
        }
        let tuning = WaitTuning::DEFAULT;
        let idle = Idle::new(strategy, tuning, monotonic_now_ns());
        loop {
            let now_ns = monotonic_now_ns();
            let timeout = match idle.step(now_ns, self.arrivals.due_ns(now_ns, &tuning)) {
                // `predictive` spins right after a publish: the planner it just woke may have
                // been queued on this thread's own CPU (the kernel places a wakee beside its
                // waker), where a busy poll would hold it off for the whole spin budget (ipc out
                // ~1.1 ms on 2 vCPUs). Yielding between polls lets it run at once; `spin`, for
                // a dedicated core, polls without pause.
                WaitStep::Spin if strategy == WaitStrategy::Predictive => {
                    std::thread::yield_now();
                    Duration::ZERO
                }
                WaitStep::Spin => Duration::ZERO,
                WaitStep::Yield => {
                    std::thread::yield_now();
                    Duration::ZERO
                }
                // The WaitSet rounds its timeout up to whole milliseconds (epoll): block for the
                // whole milliseconds of the plan and poll through the rest.
                WaitStep::Block(Some(timeout)) => {
                    Duration::from_millis(u64::try_from(timeout.as_millis()).unwrap_or(u64::MAX))
                }
                WaitStep::Block(None) => {
                    let mut any = false;
                    waitset
                        .wait_and_process_once(|id| callback(id, &mut any))
                        .map_err(failed)?;
                    return Ok(());
                }
            };
            let mut any = false;
            waitset
                .wait_and_process_once_with_timeout(|id| callback(id, &mut any), timeout)
                .map_err(failed)?;
            if any {
                return Ok(());
            }
            std::hint::spin_loop();
        }
    }

    /// After a fatal error, while a branch may still read a frame or write a label sample:
    /// the lenders give back the samples no handle points into and leak the others rather
    /// than hand them back to iceoryx2 under a reader. The process exits next and the
    /// sensor's node cleanup reclaims them.
    fn abandon_in_flight(&mut self) {
        for slot in &mut self.slots {
            drop(slot.take());
        }
    }

    fn in_flight(&self) -> usize {
        self.slots.iter().filter(|slot| slot.is_some()).count()
    }

    fn drain_frames_listener(&mut self) {
        let mut notifier_died = false;
        let result = self
            .ctx
            .node
            .ports()
            .frames_listener
            .try_wait(|activation| {
                if activation.id.as_value() == WakeEvent::NotifierDied.id() {
                    notifier_died = true;
                }
            });
        if let Err(err) = result {
            tracing::warn!(?err, "cannot read the frames event");
        }
        if notifier_died {
            tracing::warn!("the sensor's notifier died; removing dead nodes");
            self.ctx.node.remove_dead_nodes();
        }
    }

    /// Takes frame pairs while a slot is free (the schedule's `pairs_in_flight` of them): the
    /// subscriber holds only the newest pair, so pairs superseded meanwhile are dropped by
    /// iceoryx2 and counted here by sequence gaps, and a pair taken later is a newer one.
    fn take_frames(&mut self) -> Result<(), ServingError> {
        let slots = self.ctx.config.schedule.pairs_in_flight();
        while let Some(slot) = self.slots[..slots].iter().position(Option::is_none) {
            let sample = match self.ctx.node.ports().frames.receive() {
                Ok(Some(sample)) => sample,
                Ok(None) => return Ok(()),
                Err(err) => {
                    tracing::warn!(?err, "cannot receive a frame pair");
                    return Ok(());
                }
            };
            self.accept(slot, sample)?;
        }
        Ok(())
    }

    fn accept(&mut self, slot: usize, sample: FrameSample) -> Result<(), ServingError> {
        let receive_ns = monotonic_now_ns();
        let header = *sample.user_header();
        self.arrivals.taken(
            header.camera(CameraId::Cam120).capture_timestamp_ns,
            receive_ns,
        );
        let heartbeat = &mut self.heartbeat;
        heartbeat.frames_received = heartbeat.frames_received.saturating_add(1);
        heartbeat.last_sequence = header.sequence;
        self.ctx.metrics.received();
        if heartbeat.sensor_silent != 0 {
            heartbeat.sensor_silent = 0;
            self.ctx.metrics.set_sensor_silent(false);
            tracing::info!("sensor back: frame pairs arrive again");
        }
        let payload_len = sample.payload().len();
        let pair = match header.validate(payload_len, &self.ctx.config.rig_limits()) {
            Ok(pair) => pair,
            Err(error) => {
                let reason = error.reason();
                self.heartbeat.count_rejection(reason);
                self.ctx.metrics.rejected(reason);
                self.rejected_since_valid = self.rejected_since_valid.saturating_add(1);
                let now_ns = monotonic_now_ns();
                if self.rejection_log.admit(now_ns) {
                    tracing::warn!(
                        sequence = header.sequence,
                        reason = reason.name(),
                        "frame pair rejected: {error}"
                    );
                }
                self.ctx
                    .node
                    .ports()
                    .publish_rejection(RejectedFrameEvent::new(header.sequence, now_ns, &error));
                return Ok(());
            }
        };
        let rejected_between = std::mem::take(&mut self.rejected_since_valid);
        if let Some(last) = self.last_valid_sequence {
            let skipped = stale_between(last, pair.sequence(), rejected_between);
            if skipped > 0 {
                self.heartbeat.frames_dropped_stale =
                    self.heartbeat.frames_dropped_stale.saturating_add(skipped);
                self.ctx.metrics.dropped(DropCause::Superseded, skipped);
                tracing::debug!(skipped, "superseded frame pairs dropped");
            }
        }
        self.last_valid_sequence = Some(pair.sequence());

        let (lent, frame) = LentFrame::new(sample, self.lease());
        let images = CameraId::ALL.map(|camera| ImagePlacement::from(pair.image(camera)));
        let forwards = [(images.clone(), frame.clone()), (images, frame)];
        // Stored before the branches get the handles, and taken back from the lender only
        // after the pair's `PairDone`, when the handles are gone.
        self.slots[slot] = Some(InFlight {
            frame: lent,
            pair,
            receive_ns,
            labels: None,
        });
        for (camera, (images, frame)) in CameraId::ALL.into_iter().zip(forwards) {
            self.send_job(
                camera,
                BranchJob::Forward {
                    slot,
                    frame,
                    images,
                },
            )?;
        }
        if self.labels_holder.is_none() {
            self.hand_out_labels(slot)
        } else {
            self.awaiting_labels.push_back(slot);
            Ok(())
        }
    }

    /// A lease for the next sample to lend (the pool holds one for every sample that can be out
    /// at once; a new one only if that count were wrong).
    fn lease(&mut self) -> Lease {
        self.leases.pop().unwrap_or_default()
    }

    /// A lender's owner back, its lease back to the pool; `None` (the owner leaked: a reader
    /// or writer of its bytes may still run) if a handle is still out after `PairDone`.
    fn take_back<S>(&mut self, owner: Result<(S, Lease), impl Sized>, what: &str) -> Option<S> {
        match owner {
            Ok((owner, lease)) => {
                self.leases.push(lease);
                Some(owner)
            }
            Err(_lender) => {
                tracing::error!("a handle to the {what} is still out after its pair was done");
                None
            }
        }
    }

    /// Hands `job` to `camera`'s branch; a branch that is gone stops the daemon.
    fn send_job(&self, camera: CameraId, job: BranchJob) -> Result<(), ServingError> {
        // Never blocks: per branch at most `Forward` + labels of one pair and `Forward` of the
        // next are queued (dual models: the `Forward`s of both pairs), within the channel's
        // capacity.
        self.stages.jobs[camera.index()].send(job).map_err(|_| {
            tracing::error!(%camera, "branch thread is gone");
            ServingError::PipelineStopped("branch")
        })
    }

    /// Hands `input` to the join stage; a join that is gone stops the daemon.
    fn send_to_join(&self, join: &Sender<JoinInput>, input: JoinInput) -> Result<(), ServingError> {
        // Never blocks: per pair in flight at most two reports and one labels message are
        // queued, within the channel's capacity of three per pair.
        join.send(input).map_err(|_| {
            tracing::error!("the join stage is gone");
            ServingError::PipelineStopped("join")
        })
    }

    /// Loans both label samples of `slot` and hands their buffers to whoever writes them: the
    /// branches (plain segmentation files) or the join stage (dual models).
    fn hand_out_labels(&mut self, slot: usize) -> Result<(), ServingError> {
        let loan = |camera: CameraId| {
            let publisher = &self.ctx.node.ports().labels[camera.index()].publisher;
            let (width, height) = self.ctx.config.camera_size(camera);
            // Zero-filled (a memset of the map, which also faults its pages in before the
            // writer's turn): the pipeline overwrites every byte, and the sample is initialised
            // bytes without an `assume_init`.
            publisher
                .loan_slice(width as usize * height as usize)
                .map_err(|err| {
                    tracing::error!(%camera, ?err, "cannot loan a label sample; pair dropped");
                })
                .ok()
        };
        let (Some(cam120), Some(cam60)) = (loan(CameraId::Cam120), loan(CameraId::Cam60)) else {
            if let Some(join) = &self.stages.labels_to_join {
                return self.send_to_join(join, JoinInput::Discard { slot });
            }
            for camera in CameraId::ALL {
                self.send_job(camera, BranchJob::Discard { slot })?;
            }
            return Ok(());
        };
        let [(lent120, buffer120), (lent60, buffer60)] =
            [cam120, cam60].map(|loan| LentLabels::new(loan, self.lease()));
        let buffers = [buffer120, buffer60];
        if let Some(in_flight) = &mut self.slots[slot] {
            in_flight.labels = Some([lent120, lent60]);
        }
        self.labels_holder = Some(slot);
        if let Some(join) = &self.stages.labels_to_join {
            return self.send_to_join(
                join,
                JoinInput::Labels {
                    slot,
                    labels: buffers,
                },
            );
        }
        for (camera, labels) in CameraId::ALL.into_iter().zip(buffers) {
            self.send_job(camera, BranchJob::WriteLabels { slot, labels })?;
        }
        Ok(())
    }

    fn publish_finished(&mut self) -> Result<(), ServingError> {
        loop {
            let done = match self.ctx.done.try_recv() {
                Ok(done) => done,
                Err(crossbeam_channel::TryRecvError::Empty) => return Ok(()),
                Err(crossbeam_channel::TryRecvError::Disconnected) => {
                    return Err(ServingError::PipelineStopped("join"));
                }
            };
            self.publish_pair(done)?;
        }
    }

    fn publish_pair(&mut self, done: PairDone) -> Result<(), ServingError> {
        let Some(in_flight) = self.slots[done.slot].take() else {
            tracing::error!(slot = done.slot, "the join stage finished an empty slot");
            return Ok(());
        };
        let InFlight {
            frame,
            pair,
            receive_ns,
            labels,
        } = in_flight;
        if self.labels_holder == Some(done.slot) {
            self.labels_holder = None;
        }
        let mut published = 0;
        let mut headers = [LabelMapHeader::default(); 2];
        if let Some(loans) = labels {
            for (loan, report) in loans.into_iter().zip(done.reports) {
                let camera = report.camera;
                let Some(loan) = self.take_back(loan.take_back(), "label buffer") else {
                    continue;
                };
                match report.result {
                    Ok(()) => {
                        if let Some(header) =
                            self.publish_labels(loan, &pair, &report, receive_ns, done.join_end_ns)
                        {
                            headers[camera.index()] = header;
                            published += 1;
                        }
                    }
                    Err(failure) => {
                        tracing::error!(%camera, sequence = pair.sequence(), "no labels: {failure}");
                    }
                }
            }
        }
        if published == CameraId::ALL.len() {
            self.heartbeat.frames_processed = self.heartbeat.frames_processed.saturating_add(1);
            self.ctx.metrics.processed(&headers);
        } else {
            self.heartbeat.frames_failed = self.heartbeat.frames_failed.saturating_add(1);
            self.ctx.metrics.dropped(DropCause::Failed, 1);
        }
        // The branches and the join are done with the frame: release it to the sensor.
        drop(self.take_back(frame.take_back(), "frame"));
        if self.in_flight() == 0 {
            self.arrivals.idle_since_ns = Some(monotonic_now_ns());
        }
        match self.awaiting_labels.pop_front() {
            Some(next) => self.hand_out_labels(next),
            None => Ok(()),
        }
    }

    fn publish_labels(
        &self,
        mut loan: LabelLoan,
        pair: &ValidatedFramePair,
        report: &BranchReport,
        receive_ns: u64,
        join_end_ns: Option<u64>,
    ) -> Option<LabelMapHeader> {
        let camera = report.camera;
        let image = pair.image(camera);
        // Each stamp is clamped to the one before: the contract promises non-decreasing stamps.
        let inference_start_ns = report.inference_start_ns.max(receive_ns);
        let branch_end_ns = report.branch_end_ns.max(inference_start_ns);
        // Plain segmentation files share nothing: their join ends with the branch.
        let join_end_ns = join_end_ns.unwrap_or(branch_end_ns).max(branch_end_ns);
        let header = LabelMapHeader {
            magic: LABEL_MAP_MAGIC,
            version: LABEL_MAP_VERSION,
            sequence: pair.sequence(),
            capture_timestamp_ns: image.capture_timestamp_ns(),
            receive_timestamp_ns: receive_ns,
            inference_start_timestamp_ns: inference_start_ns,
            publish_timestamp_ns: monotonic_now_ns().max(join_end_ns),
            model_id: self.stages.model_id,
            camera_id: camera.code(),
            width: image.width() as u32,
            height: image.height() as u32,
            class_table_id: CLASS_TABLE_ID,
            mode: self.stages.mode.code(),
            flags: 0,
            branch_end_timestamp_ns: branch_end_ns,
            join_end_timestamp_ns: join_end_ns,
        };
        *loan.user_header_mut() = header;
        let ports = &self.ctx.node.ports().labels[camera.index()];
        if let Err(err) = loan.send() {
            tracing::error!(%camera, ?err, "cannot send a label map");
            return None;
        }
        if let Err(err) = ports.notifier.notify() {
            tracing::warn!(%camera, ?err, "cannot notify the labels event");
        }
        Some(header)
    }

    fn publish_heartbeat(&mut self) {
        self.heartbeat.frames_in_flight = self.in_flight() as u32;
        debug_assert_eq!(self.heartbeat.accounted(), self.heartbeat.frames_received);
        self.heartbeat.stamp(monotonic_now_ns());
        self.ctx.node.ports().publish_heartbeat(self.heartbeat);
    }
}

/// Pairs the sensor sent between valid pairs `last` and `next` that the daemon never took:
/// the sequence gap less the `rejected` pairs it did take (and reject) in between. A sequence
/// that does not go forward (a restarted sensor) adds nothing.
fn stale_between(last: u64, next: u64, rejected: u64) -> u64 {
    next.saturating_sub(last)
        .saturating_sub(1)
        .saturating_sub(rejected)
}

/// Rejected frame pairs logged one by one before the log is rate-limited.
const REJECTIONS_LOGGED_IN_FULL: u32 = 10;
/// While rate-limited, at most one summary line per this many ns.
const REJECTION_SUMMARY_INTERVAL_NS: u64 = 1_000_000_000;

/// Rate limit of the per-rejected-pair WARN line: the first [`REJECTIONS_LOGGED_IN_FULL`] are
/// logged, later ones only counted and summarised at most once per
/// [`REJECTION_SUMMARY_INTERVAL_NS`]. Counters and rejection events are unaffected.
#[derive(Debug, Default)]
struct RejectionLog {
    logged: u32,
    suppressed: u64,
    last_summary_ns: u64,
}

impl RejectionLog {
    /// Whether the rejection at `now_ns` gets its own log line; otherwise it is counted for the
    /// next summary (which is written here once the interval has passed).
    fn admit(&mut self, now_ns: u64) -> bool {
        if self.logged < REJECTIONS_LOGGED_IN_FULL {
            self.logged += 1;
            if self.logged == REJECTIONS_LOGGED_IN_FULL {
                self.last_summary_ns = now_ns;
                tracing::warn!(
                    "{REJECTIONS_LOGGED_IN_FULL} frame pairs rejected: from now on rejections \
                     are summarised once per second (counters and events stay exact)"
                );
            }
            return true;
        }
        self.suppressed += 1;
        self.summarize(now_ns);
        false
    }

    /// Writes the summary of the rejections counted since the last one, if the interval passed.
    fn summarize(&mut self, now_ns: u64) -> Option<u64> {
        if self.suppressed == 0
            || now_ns.saturating_sub(self.last_summary_ns) < REJECTION_SUMMARY_INTERVAL_NS
        {
            return None;
        }
        let suppressed = std::mem::take(&mut self.suppressed);
        let seconds = now_ns.saturating_sub(self.last_summary_ns) as f64 / 1e9;
        self.last_summary_ns = now_ns;
        tracing::warn!(
            rejected = suppressed,
            "{suppressed} more frame pairs rejected in the last {seconds:.1} s (see the \
             heartbeat's per-reason counters and the rejected-frames events)"
        );
        Some(suppressed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SECOND: u64 = 1_000_000_000;

    #[test]
    fn stale_pairs_are_the_gap_less_the_rejected_pairs_taken_in_it() {
        assert_eq!(stale_between(4, 5, 0), 0, "consecutive");
        assert_eq!(stale_between(4, 9, 0), 4, "5..=8 superseded");
        assert_eq!(stale_between(4, 9, 2), 2, "two of 5..=8 taken and rejected");
        assert_eq!(stale_between(4, 6, 3), 0, "garbage-numbered rejections");
        assert_eq!(stale_between(9, 2, 0), 0, "a restarted sensor");
        assert_eq!(stale_between(3, 3, 0), 0, "a repeated sequence");
    }

    #[test]
    fn the_first_rejections_are_logged_then_one_summary_per_second_counts_the_rest() {
        let mut log = RejectionLog::default();
        let t0 = 5 * SECOND;
        for i in 0..REJECTIONS_LOGGED_IN_FULL {
            assert!(log.admit(t0 + u64::from(i)), "rejection {i} is logged");
        }
        for i in 0..100 {
            assert!(!log.admit(t0 + SECOND / 2 + i));
        }
        assert_eq!(
            log.summarize(t0 + SECOND / 2 + 100),
            None,
            "within the interval"
        );
        // The next rejection after the interval writes the summary of all 101 counted.
        assert!(!log.admit(t0 + SECOND + 10));
        assert_eq!(log.suppressed, 0);
        assert!(!log.admit(t0 + SECOND + 20));
        assert_eq!(
            log.summarize(t0 + 2 * SECOND + 10),
            Some(1),
            "the heartbeat flushes"
        );
        assert_eq!(log.summarize(t0 + 5 * SECOND), None, "nothing to summarise");
    }
}
