//! `semshared serve`: the startup sequence, and the two-branch pipeline it runs.
//!
//! ```text
//! IPC thread ──BranchJob (cap 2)──► CAM-120 branch ──BranchReport──┐
//!     │      ──BranchJob (cap 2)──► CAM-60 branch  ──BranchReport──┤ (cap 4)
//!     ▲                                                            ▼
//!     └──────────── PairDone (cap 2) + one byte on the waker ◄── join stage
//! ```
//! With `threads.schedule = "serial"` one thread takes the place of both branches and runs
//! CAM-120's job, then CAM-60's ([`branch::run_serial`]); queues and join stay as drawn.
//!
//! A panic inside a network call is caught in its branch: the pair goes without labels and the
//! next is served. A pipeline thread that dies anyway raises the [`PipelineAlarm`], and the IPC
//! thread stops the daemon with [`DaemonExitCode::Runtime`] instead of waiting forever.
//!
//! The IPC thread (the caller of [`run`]) owns the node, every port and every sample; the branch
//! threads and the join stage only see [`FrameBytes`] and [`LabelBuffer`] handles into samples
//! the IPC thread keeps alive until the pair's [`PairDone`] comes back. `service/README.md`
//! draws the whole picture.

mod branch;
mod join;

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use crossbeam_channel::bounded;
use iceoryx2_bb_posix::socket_pair::StreamingSocket;
use semshare_proto::{CameraId, PixelFormat, ValidatedImage};
use sha2::{Digest, Sha256};

use crate::config::{Schedule, ServeConfig};
use crate::engine::Isa;
use crate::engine::isa::IsaSelectError;
use crate::engine::weights::{WeightFile, WeightLoadError};
use crate::ipc::{self, DaemonPorts, FrameBytes, IpcSetupError, LabelBuffer, ShmCheckError};
use crate::model::lraspp::SegmentError;
use crate::model::{LrasppMobileNetV3, ModelLoadError};

pub use branch::BranchWarmUpError;

/// Frame pairs in the pipeline at once: one in the join stage while the next is in the
/// branches. Equal to the frames service's `subscriber_max_borrowed_samples`.
pub const PAIRS_IN_FLIGHT: usize = 2;

/// A request that the daemon stop, shared between the signal handler (or a test) and [`run`].
/// The first request drains the pair in flight and returns; the binary exits at once on a second
/// signal.
#[derive(Clone, Debug, Default)]
pub struct Shutdown(Arc<AtomicBool>);

impl Shutdown {
    /// A handle nobody has requested yet.
    pub fn new() -> Shutdown {
        Shutdown::default()
    }

    /// Asks the daemon to drain and stop.
    pub fn request(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    /// Whether a stop was requested.
    pub fn is_requested(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }

    /// The flag itself, for a signal handler to set.
    pub fn flag(&self) -> Arc<AtomicBool> {
        Arc::clone(&self.0)
    }
}

/// The process exit codes of `semshared`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum DaemonExitCode {
    /// Stopped on request after draining.
    Success = 0,
    /// Failed while serving.
    Runtime = 1,
    /// The configuration or command line is invalid.
    Config = 2,
    /// Startup failed (weights, shared memory, iceoryx2, threads).
    Startup = 3,
    /// A second SIGINT/SIGTERM arrived before the drain finished.
    ForcedStop = 130,
}

impl DaemonExitCode {
    /// The numeric exit status.
    pub const fn code(self) -> u8 {
        self as u8
    }
}

/// `semshared serve` failed.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// `SEMSHARE_KERNELS` names no usable kernel path.
    #[error(transparent)]
    Kernels(#[from] IsaSelectError),
    /// The weights file cannot be read.
    #[error("cannot open weights: {0}")]
    WeightFile(#[from] WeightLoadError),
    /// The weights do not build the segmentation network.
    #[error("cannot load the segmentation network: {0}")]
    Model(#[from] ModelLoadError),
    /// `/dev/shm` is too small.
    #[error(transparent)]
    SharedMemory(#[from] ShmCheckError),
    /// The node, a service or a port could not be made.
    #[error(transparent)]
    Ipc(#[from] IpcSetupError),
    /// The waker socket pair could not be made.
    #[error("cannot create the pipeline's waker socket pair: {0}")]
    Waker(String),
    /// A branch failed to start or warm up.
    #[error(transparent)]
    BranchWarmUp(#[from] BranchWarmUpError),
    /// The iceoryx2 wait set failed while serving.
    #[error("the wait set failed: {0}")]
    WaitSet(String),
    /// A pipeline thread ended unexpectedly.
    #[error("pipeline thread {0} stopped unexpectedly")]
    PipelineStopped(&'static str),
    /// A pipeline thread panicked outside a network call.
    #[error("pipeline thread {0} panicked")]
    PipelinePanicked(String),
}

impl ServeError {
    /// The exit code this error ends the process with.
    pub fn exit_code(&self) -> DaemonExitCode {
        match self {
            ServeError::WaitSet(_)
            | ServeError::PipelineStopped(_)
            | ServeError::PipelinePanicked(_) => DaemonExitCode::Runtime,
            _ => DaemonExitCode::Startup,
        }
    }
}

/// Where a camera's image lies in the frame payload and how its bytes encode pixels (checked
/// by `FramePairHeader::validate`).
#[derive(Clone, Debug)]
pub struct ImagePlacement {
    /// The pixel format.
    pub format: PixelFormat,
    /// Byte range of the image in the payload (every plane, for NV12).
    pub byte_range: std::ops::Range<usize>,
    /// Bytes between rows.
    pub row_stride: usize,
    /// Pixels.
    pub width: usize,
    /// Pixels.
    pub height: usize,
}

impl From<&ValidatedImage> for ImagePlacement {
    fn from(image: &ValidatedImage) -> ImagePlacement {
        ImagePlacement {
            format: image.format(),
            byte_range: image.byte_range(),
            row_stride: image.row_stride(),
            width: image.width(),
            height: image.height(),
        }
    }
}

/// Work for one branch thread. Per branch the jobs alternate `Forward`, then `WriteLabels` or
/// `Discard`, for the same slot.
#[derive(Debug)]
pub enum BranchJob {
    /// Run the network on this camera's image of the pair in `slot`.
    Forward {
        /// In-flight slot of the pair.
        slot: usize,
        /// The pair's payload.
        frame: FrameBytes,
        /// This camera's image in it.
        image: ImagePlacement,
    },
    /// Write the labels of the last `Forward` into the loaned sample.
    WriteLabels {
        /// In-flight slot of the pair.
        slot: usize,
        /// The loaned label sample's payload.
        labels: LabelBuffer,
    },
    /// No label sample could be loaned: report the pair done without labels.
    Discard {
        /// In-flight slot of the pair.
        slot: usize,
    },
}

/// Why a branch produced no labels for a pair.
#[derive(Debug)]
pub enum BranchFailure {
    /// The image does not fit its bytes (ruled out by validation).
    Image(crate::engine::ImageViewError),
    /// The engine refused the image or the label buffer.
    Segment(SegmentError),
    /// The IPC thread could not loan a label sample.
    Discarded,
    /// The network call panicked (an engine bug); the branch planned a fresh workspace.
    Panicked(String),
}

/// A branch finished its part of a pair.
#[derive(Debug)]
pub struct BranchReport {
    /// In-flight slot of the pair.
    pub slot: usize,
    /// Which branch.
    pub camera: CameraId,
    /// `CLOCK_MONOTONIC` ns when the branch started the network on the pair.
    pub inference_start_ns: u64,
    /// `CLOCK_MONOTONIC` ns when the branch's network finished on the pair.
    pub branch_end_ns: u64,
    /// Whether the labels were written.
    pub result: Result<(), BranchFailure>,
}

/// The join stage finished a pair: both branches' reports, in [`CameraId`] order.
#[derive(Debug)]
pub struct PairDone {
    /// In-flight slot of the pair.
    pub slot: usize,
    /// The branches' reports.
    pub reports: [BranchReport; 2],
}

/// Raised when a pipeline thread unwinds: each thread holds a [`PipelineAlarmGuard`], and the
/// IPC thread checks the alarm every time it wakes (at least every 100 ms).
#[derive(Clone, Debug, Default)]
pub struct PipelineAlarm(Arc<std::sync::Mutex<Option<String>>>);

impl PipelineAlarm {
    /// The name of the first thread that panicked, if any did.
    pub fn raised(&self) -> Option<String> {
        self.0
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone()
    }

    /// A guard for the calling thread, named `thread` in the alarm.
    pub fn guard(&self, thread: &'static str) -> PipelineAlarmGuard {
        PipelineAlarmGuard {
            alarm: self.clone(),
            thread,
        }
    }
}

/// Raises its [`PipelineAlarm`] when dropped during a panic.
#[derive(Debug)]
pub struct PipelineAlarmGuard {
    alarm: PipelineAlarm,
    thread: &'static str,
}

impl Drop for PipelineAlarmGuard {
    fn drop(&mut self) {
        if std::thread::panicking() {
            tracing::error!(thread = self.thread, "pipeline thread panicked");
            let mut raised = self
                .alarm
                .0
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            raised.get_or_insert_with(|| self.thread.to_owned());
        }
    }
}

/// The first 8 bytes (little-endian) of the SHA-256 of the weights file: the `model_id` of every
/// label map.
pub fn model_id(weights: &[u8]) -> u64 {
    let digest = Sha256::digest(weights);
    u64::from_le_bytes(digest[..8].try_into().expect("a SHA-256 has 32 bytes"))
}

/// Logs stage I at the camera resolutions (the config loader has already checked it).
fn log_rig_geometry(config: &ServeConfig) {
    let geometry = &config.geometry;
    let sizes = (
        config.camera_size(CameraId::Cam120),
        config.camera_size(CameraId::Cam60),
    );
    if let Ok(stage_one) = geometry.homography_120_to_60(sizes.0, sizes.1) {
        tracing::info!(
            cam120_hfov_deg = format_args!("{:.1}", geometry.cam120.horizontal_fov_deg()),
            cam60_hfov_deg = format_args!("{:.1}", geometry.cam60.horizontal_fov_deg()),
            cam60_seen_by_cam120 = format_args!("{:.1}%", 100.0 * stage_one.overlap_fraction()),
            "rig geometry checked: H(120→60) = K60·R·K120⁻¹"
        );
    }
}

/// Runs the daemon until `shutdown` is requested, then drains the pairs in flight and returns.
///
/// Startup: kernels, weights, dead-node cleanup, `/dev/shm` capacity check, node and ports,
/// branch threads with one warm-up pass each, label pages touched; then "ready" is logged.
pub fn run(config: &ServeConfig, shutdown: &Shutdown) -> Result<(), ServeError> {
    let isa = Isa::from_env()?;
    tracing::info!(kernels = %isa.level(), "kernel path selected");
    log_rig_geometry(config);
    let file = WeightFile::open(&config.weights)?;
    let model = LrasppMobileNetV3::from_file(&file)?;
    let model_id = model_id(file.bytes());
    tracing::info!(weights = %config.weights.display(), model_id = format_args!("{model_id:#018x}"), "segmentation network loaded");
    drop(file);

    let iceoryx2_config = ipc::iceoryx2_config(&config.prefix)?;
    let removed = ipc::remove_dead_nodes(&iceoryx2_config);
    if removed > 0 {
        tracing::info!(removed, "removed the resources of dead iceoryx2 nodes");
    }
    let needed = ipc::shm_bytes_needed(config);
    let available = ipc::check_shm_capacity(Path::new("/dev/shm"), needed)?;
    tracing::info!(needed, available, "shared memory capacity checked");

    let node = ipc::create_node(&iceoryx2_config)?;
    let ports = DaemonPorts::open(&node, config)?;
    let (waker_tx, waker_rx) =
        StreamingSocket::create_pair().map_err(|err| ServeError::Waker(format!("{err:?}")))?;

    let (job_tx_120, job_rx_120) = bounded::<BranchJob>(PAIRS_IN_FLIGHT);
    let (job_tx_60, job_rx_60) = bounded::<BranchJob>(PAIRS_IN_FLIGHT);
    let (report_tx, report_rx) = bounded::<BranchReport>(2 * PAIRS_IN_FLIGHT);
    let (done_tx, done_rx) = bounded::<PairDone>(PAIRS_IN_FLIGHT);
    let (ready_tx, ready_rx) = bounded::<Result<CameraId, BranchWarmUpError>>(2);

    let alarm = PipelineAlarm::default();
    std::thread::scope(|scope| {
        let model = &model;
        let setup = |camera: CameraId| {
            let (width, height) = config.camera_size(camera);
            branch::BranchSetup {
                camera,
                model,
                isa,
                threads: config.threads[camera.index()],
                width: width as usize,
                height: height as usize,
            }
        };
        let mut threads = Vec::with_capacity(3);
        match config.schedule {
            Schedule::Pipelined => {
                let (reports, ready) = (report_tx.clone(), ready_tx.clone());
                let cam120 = setup(CameraId::Cam120);
                threads.push(spawn(scope, &alarm, "branch-cam120", move || {
                    branch::run_branch(cam120, job_rx_120, reports, ready)
                })?);
                let cam60 = setup(CameraId::Cam60);
                threads.push(spawn(scope, &alarm, "branch-cam60", move || {
                    branch::run_branch(cam60, job_rx_60, report_tx, ready_tx)
                })?);
            }
            Schedule::Serial => {
                let setups = [setup(CameraId::Cam120), setup(CameraId::Cam60)];
                let jobs = [job_rx_120, job_rx_60];
                threads.push(spawn(scope, &alarm, "branches-serial", move || {
                    branch::run_serial(setups, jobs, report_tx, ready_tx)
                })?);
            }
        }
        threads.push(spawn(scope, &alarm, "join", move || {
            join::run_join(report_rx, done_tx, waker_tx)
        })?);
        ports.warm_up_label_pages();
        for _ in CameraId::ALL {
            match ready_rx.recv() {
                Ok(Ok(camera)) => tracing::debug!(%camera, "branch warmed up"),
                Ok(Err(err)) => return Err(err.into()),
                Err(_) => return Err(ServeError::PipelineStopped("branch warm-up")),
            }
        }
        let result = ipc::serve(ipc::ServeContext {
            config,
            iceoryx2_config: &iceoryx2_config,
            ports: &ports,
            model_id,
            shutdown,
            waker: waker_rx,
            jobs: [job_tx_120, job_tx_60],
            done: done_rx,
            alarm: &alarm,
        });
        // Dropping the context's senders (in `serve`) ended the branches, then the join stage.
        // A thread that panicked was reported through the alarm; joining it here keeps the
        // scope from re-raising the panic, so the exit code stays the typed one.
        for thread in threads {
            let _ = thread.join();
        }
        result
    })
}

/// Spawns pipeline thread `name` in `scope`, guarded by `alarm`.
fn spawn<'scope>(
    scope: &'scope std::thread::Scope<'scope, '_>,
    alarm: &PipelineAlarm,
    name: &'static str,
    work: impl FnOnce() + Send + 'scope,
) -> Result<std::thread::ScopedJoinHandle<'scope, ()>, ServeError> {
    let guard = alarm.guard(name);
    std::thread::Builder::new()
        .name(name.into())
        .spawn_scoped(scope, move || {
            let _guard = guard;
            work();
        })
        .map_err(|_| ServeError::PipelineStopped(name))
}
