//! What `semshared serve` ends with: the process exit codes, and its errors, those of startup
//! ([`StartupError`], exit code 3) apart from those of serving (exit code 1).

use semshare_proto::CameraId;

use crate::engine::isa::IsaSelectError;
use crate::engine::weights::WeightLoadError;
use crate::ipc::{IpcOpenError, ServingError, WakerError};
use crate::memory::MemoryBudgetError;
use crate::metrics::MetricsServerError;
use crate::model::ServedModelLoadError;
use crate::model::lraspp::SegmentError;
use crate::model::rig::RigGeometryError;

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

/// `semshared serve` failed: before it was ready, or while serving.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The daemon could not start (it served nothing).
    #[error(transparent)]
    Startup(#[from] StartupError),
    /// The IPC thread's loop stopped serving.
    #[error(transparent)]
    Serving(#[from] ServingError),
}

impl ServeError {
    /// The exit code this error ends the process with.
    pub fn exit_code(&self) -> DaemonExitCode {
        match self {
            ServeError::Startup(_) => DaemonExitCode::Startup,
            ServeError::Serving(_) => DaemonExitCode::Runtime,
        }
    }
}

/// The daemon could not start: kernels, weights, config against weights, shared memory,
/// threads, warm-up, metrics. (A reload that fails the same way leaves the model serving.)
#[derive(Debug, thiserror::Error)]
pub enum StartupError {
    /// `SEMSHARE_KERNELS` names no usable kernel path.
    #[error(transparent)]
    Kernels(#[from] IsaSelectError),
    /// The weights file cannot be read.
    #[error("cannot open weights: {0}")]
    WeightFile(#[from] WeightLoadError),
    /// The weights hold no network this build serves, or one with another class table.
    #[error(transparent)]
    Model(#[from] ServedModelLoadError),
    /// The config's `inference.mode` is not the mode of the weights file.
    #[error(
        "config key `inference.mode` asks for {expected:?}, but the weights {path} are {found:?} \
         ({source_key})"
    )]
    ModeMismatch {
        /// The weights file.
        path: String,
        /// The config's mode.
        expected: &'static str,
        /// The file's mode.
        found: &'static str,
        /// Where the file's mode comes from: its `semshare.mode` metadata, or a plain
        /// segmentation file (baseline).
        source_key: &'static str,
    },
    /// `/dev/shm` is too small, or the node, a service or a port could not be made.
    #[error(transparent)]
    Ipc(#[from] IpcOpenError),
    /// The waker socket pair could not be made.
    #[error(transparent)]
    Waker(#[from] WakerError),
    /// The OS refused `SCHED_FIFO` for the IPC thread.
    #[error(
        "config key `threads.ipc_realtime_priority` = {priority}: the OS refused SCHED_FIFO for \
         the IPC thread ({source}); run with CAP_SYS_NICE (or as root), raise RLIMIT_RTPRIO \
         (`ulimit -r`), or set it to 0"
    )]
    RealtimePriority {
        /// The priority asked for.
        priority: u8,
        /// The OS's answer.
        source: std::io::Error,
    },
    /// The OS refused to pin the IPC thread to the CPUs of `threads.affinity.ipc`.
    #[error(
        "config key `threads.affinity.ipc` = {cpus:?}: the OS refused to pin the IPC thread ({source})"
    )]
    Affinity {
        /// The CPUs asked for.
        cpus: Vec<usize>,
        /// The OS's answer.
        source: std::io::Error,
    },
    /// The shared memory and engine workspaces would exceed the host's memory or
    /// `limits.memory_mib`.
    #[error(transparent)]
    Memory(#[from] MemoryBudgetError),
    /// A branch or the join stage failed to start or warm up.
    #[error(transparent)]
    WarmUp(#[from] StageWarmUpError),
    /// A pipeline thread could not be started, or ended before it was warm.
    #[error("pipeline thread {0} stopped unexpectedly")]
    PipelineStopped(&'static str),
    /// The metrics server could not bind its address.
    #[error(transparent)]
    Metrics(#[from] MetricsServerError),
}

/// A branch or the join stage could not start.
#[derive(Debug, thiserror::Error)]
pub enum StageWarmUpError {
    /// Its thread pool could not be built.
    #[error("{stage}: cannot start {threads} engine thread(s): {reason}")]
    ThreadPool {
        /// The stage (`cam120 branch`, `cam60 branch`, `join`).
        stage: &'static str,
        /// Threads asked for.
        threads: usize,
        /// rayon's error.
        reason: String,
    },
    /// The warm-up pass failed.
    #[error("{camera} branch: warm-up pass failed: {source}")]
    WarmUp {
        /// The branch.
        camera: CameraId,
        /// The engine's error.
        source: SegmentError,
    },
    /// The warm-up pass panicked (an engine bug).
    #[error("{stage}: warm-up pass panicked: {message}")]
    WarmUpPanicked {
        /// The stage.
        stage: &'static str,
        /// The panic's message.
        message: String,
    },
    /// The rig's stage I cannot be planned at the camera sizes (ruled out by the config
    /// loader).
    #[error("{stage}: cannot plan the rig geometry: {source}")]
    Geometry {
        /// The stage.
        stage: &'static str,
        /// The geometry's error.
        source: RigGeometryError,
    },
}
