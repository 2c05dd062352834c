//! `semshared serve`: the startup sequence, and the two-branch pipeline it runs.
//!
//! ```text
//! IPC thread ──BranchJob (cap 2)──► CAM-120 branch ──JoinInput::Report──┐
//!     │      ──BranchJob (cap 2)──► CAM-60 branch  ──JoinInput::Report──┤ (cap 6)
//!     │      ──JoinInput::Labels / Discard (dual models) ───────────────┤
//!     ▲                                                                 ▼
//!     └──────────── PairDone (cap 2) + one byte on the waker ◄───── join stage
//! ```
//! What runs where depends on the weights file ([`ServedModel`]):
//! - a plain segmentation file: each branch runs the whole network on its camera and writes
//!   that camera's labels itself ([`branch::Branch`]); the join only pairs the reports;
//! - a dual-camera file ([`DualModel`]): the CAM-120 branch runs
//!   [`DualModel::forward_cam120`], the CAM-60 branch [`DualModel::forward_cam60`] (it reads
//!   the pair's CAM-120 image too), each into a workspace box it takes from its pool of free
//!   ones and hands to the join stage inside its report; the join runs [`DualModel::join`],
//!   sends the boxes back, and writes both label maps into the loaned samples
//!   ([`dual_branch::DualBranch`], [`join::DualJoin`]).
//!
//! With `threads.schedule = "serial"` one thread takes the place of both branches and runs
//! CAM-120's job, then CAM-60's ([`branch::run_serial`]); queues and join stay as drawn.
//!
//! A panic inside a network call is caught in its stage: the pair goes without labels and the
//! next is served. A pipeline thread that dies anyway raises the [`PipelineAlarm`], and the IPC
//! thread stops the daemon with [`DaemonExitCode::Runtime`] instead of waiting forever.
//!
//! The IPC thread (the caller of [`run`]) owns the node, every port and every sample; the branch
//! threads and the join stage only see [`FrameBytes`](crate::handoff::FrameBytes) and
//! [`LabelBuffer`](crate::handoff::LabelBuffer) handles into samples the IPC thread keeps alive
//! until the pair's [`PairDone`] comes back. The messages live in [`crate::handoff`], all
//! iceoryx2 code in [`crate::ipc`]. `service/README.md` draws the whole picture.

mod branch;
mod dual_branch;
mod generation;
mod join;
pub mod pools;

use std::sync::Arc;

use crossbeam_channel::{Receiver, Sender, bounded};
use semshare_proto::CameraId;
use sha2::{Digest, Sha256};

use crate::config::{Schedule, ServeConfig};
use crate::engine::Isa;
use crate::engine::isa::IsaSelectError;
use crate::engine::weights::WeightLoadError;
use crate::handoff::{
    BranchJob, BranchWorkspace, JoinInput, PAIRS_IN_FLIGHT, PairDone, PipelineAlarm,
};
use crate::ipc::{self, DaemonNode, IpcOpenError, PairWaker, ServingError, WakerError};
use crate::memory::{self, MemoryBudget, MemoryBudgetError, Planned};
use crate::metrics::{Metrics, MetricsServer, MetricsServerError};
pub use crate::model::ServedModel;
use crate::model::dual::DualModel;
use crate::model::lraspp::SegmentError;
use crate::model::rig::RigGeometryError;
use crate::model::{LrasppMobileNetV3, ServedModelLoadError};
use generation::{Generations, ScopedReloader};
use pools::{EnginePool, StagePools};

pub use crate::handoff::{ReloadRequest, Shutdown};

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
    /// The IPC thread's loop stopped serving.
    #[error(transparent)]
    Serving(#[from] ServingError),
    /// The metrics server could not bind its address.
    #[error(transparent)]
    Metrics(#[from] MetricsServerError),
}

impl ServeError {
    /// The exit code this error ends the process with.
    pub fn exit_code(&self) -> DaemonExitCode {
        match self {
            ServeError::PipelineStopped(_) | ServeError::Serving(_) => DaemonExitCode::Runtime,
            _ => DaemonExitCode::Startup,
        }
    }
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
/// Startup: kernels, weights (a plain segmentation file or a dual-camera model, checked against
/// the label class table and `inference.mode`), dead-node cleanup, `/dev/shm` capacity check,
/// node and ports, branch threads (and, for a dual model, the join stage) with one warm-up pass
/// each, label pages touched; then "ready" is logged.
///
/// A `reload` request (or a monitor's on the control service) loads the weights named in the
/// config again beside the serving model and swaps them in between two pairs
/// ([`generation`]); a file that does not fit leaves the model serving.
pub fn run(
    config: &ServeConfig,
    shutdown: &Shutdown,
    reload: &ReloadRequest,
) -> Result<(), ServeError> {
    let metrics = Arc::new(Metrics::new());
    // Before the model loads: `/ready` says "starting" meanwhile; stops when dropped.
    let _metrics_server = match config.metrics_listen {
        Some(addr) => Some(MetricsServer::start(addr, Arc::clone(&metrics))?),
        None => None,
    };
    let isa = Isa::from_env()?;
    tracing::info!(kernels = %isa.level(), "kernel path selected");
    log_rig_geometry(config);
    let file = config.weights.open()?;
    let model = ServedModel::from_file(&file)?;
    let mode = model.mode();
    if let Some(expected) = config.mode
        && expected != mode
    {
        return Err(ServeError::ModeMismatch {
            path: config.weights.to_string(),
            expected: expected.name(),
            found: mode.name(),
            source_key: model.mode_source(),
        });
    }
    let model_id = model_id(file.bytes());
    metrics.set_model(mode.name(), model_id);
    log_loaded(&model, config, model_id);
    drop(file);
    check_memory(&model, config)?;

    let node = DaemonNode::open(config)?;
    let (waker_tx, waker_rx) = ipc::waker_pair()?;
    let (done_tx, done_rx) = bounded::<PairDone>(PAIRS_IN_FLIGHT);

    let pools = StagePools::build(config, matches!(model, ServedModel::Dual(_)))?;
    tracing::info!(
        schedule = config.schedule.name(),
        engine_threads = pools.branches[0].current_num_threads(),
        shared = Arc::ptr_eq(&pools.branches[0], &pools.branches[1]),
        engine_nice = config.engine_nice,
        pairs_in_flight = config.schedule.pairs_in_flight(),
        "engine pools built"
    );
    if let Some(priority) = config.ipc_realtime_priority {
        pools::set_realtime(priority)
            .map_err(|source| ServeError::RealtimePriority { priority, source })?;
        tracing::info!(priority, "IPC thread under SCHED_FIFO");
    }
    if !config.ipc_cpus.is_empty() {
        crate::cpus::pin_current_thread(&config.ipc_cpus).map_err(|source| {
            ServeError::Affinity {
                cpus: config.ipc_cpus.clone(),
                source,
            }
        })?;
        tracing::info!(cpus = ?config.ipc_cpus, "IPC thread pinned");
    }

    let alarm = PipelineAlarm::default();
    let generations = Generations {
        config,
        pools: &pools,
        isa,
        alarm: &alarm,
        done: done_tx,
        waker: waker_tx,
    };
    std::thread::scope(|scope| {
        let stages = generations.start(scope, model, model_id)?;
        node.ports().warm_up_label_pages();
        let reloader = ScopedReloader {
            scope,
            generations: &generations,
        };
        // The stages (every generation's) end when `serve` drops them; the scope then joins
        // their supervisors, which joined their stage threads.
        ipc::serve(
            ipc::ServeContext {
                config,
                node: &node,
                shutdown,
                reload,
                reloader: &reloader,
                waker: waker_rx,
                done: done_rx,
                alarm: &alarm,
                metrics: &metrics,
            },
            stages,
        )
        .map_err(ServeError::from)
    })
}

/// Logs what the weights file holds.
fn log_loaded(model: &ServedModel, config: &ServeConfig, model_id: u64) {
    match model {
        ServedModel::Segmentation(_) => tracing::info!(
            weights = %config.weights,
            model_id = format_args!("{model_id:#018x}"),
            "segmentation network loaded: serving the per-branch baseline"
        ),
        ServedModel::Dual(dual) => tracing::info!(
            weights = %config.weights,
            model_id = format_args!("{model_id:#018x}"),
            mode = model.mode().name(),
            ffm = ?dual.ffm_kinds(),
            flow = ?dual.flow(),
            "dual-camera model loaded"
        ),
    }
}

/// Refuses a config whose shared memory and engine workspaces exceed the host's `MemAvailable`
/// or `limits.memory_mib`, before any of it is allocated ([`crate::memory`]).
fn check_memory(model: &ServedModel, config: &ServeConfig) -> Result<(), ServeError> {
    let planned = match model {
        ServedModel::Segmentation(net) => Planned::Segmentation(net),
        ServedModel::Dual(dual) => Planned::Dual(dual),
    };
    let budget = MemoryBudget::estimate(planned, config, ipc::shm_bytes_needed(config)).map_err(
        |source| StageWarmUpError::Geometry {
            stage: "memory budget",
            source,
        },
    )?;
    let available = memory::mem_available()
        .inspect_err(|err| tracing::warn!("cannot read MemAvailable: {err}"))
        .ok();
    let needed = budget.check(config.cameras, available, config.memory_limit)?;
    match budget.workspaces {
        Some(workspaces) => tracing::info!(
            needed_mib = needed >> 20,
            shared_memory_mib = budget.shared_memory >> 20,
            workspaces_mib = workspaces >> 20,
            available_mib = available.map(|bytes| bytes >> 20),
            limit_mib = config.memory_limit.map(|bytes| bytes >> 20),
            "memory budget checked"
        ),
        None => tracing::info!(
            shared_memory_mib = budget.shared_memory >> 20,
            "memory budget: workspaces not measured (no metered allocator), shared memory checked"
        ),
    }
    Ok(())
}

/// What the threads of a plain segmentation file run with.
struct SegmentationStages<'a> {
    config: &'a ServeConfig,
    model: &'a LrasppMobileNetV3,
    isa: Isa,
    pools: &'a StagePools,
    jobs: [Receiver<BranchJob>; 2],
    reports: Sender<JoinInput>,
    ready: Sender<Result<&'static str, StageWarmUpError>>,
}

/// Spawns the branch threads of a plain segmentation file (one per camera, shared or
/// per-branch; or one serial).
fn spawn_segmentation<'scope>(
    scope: &'scope std::thread::Scope<'scope, '_>,
    alarm: &PipelineAlarm,
    threads: &mut Vec<std::thread::ScopedJoinHandle<'scope, ()>>,
    stages: SegmentationStages<'scope>,
) -> Result<(), ServeError> {
    let SegmentationStages {
        config,
        model,
        isa,
        pools,
        jobs: [jobs_120, jobs_60],
        reports,
        ready,
    } = stages;
    let setup = |camera: CameraId| {
        let (width, height) = config.camera_size(camera);
        branch::BranchSetup {
            camera,
            model,
            isa,
            pool: EnginePool::clone(&pools.branches[camera.index()]),
            width: width as usize,
            height: height as usize,
        }
    };
    match config.schedule {
        Schedule::Shared | Schedule::PerBranch => {
            let (reports_120, ready_120) = (reports.clone(), ready.clone());
            let cam120 = setup(CameraId::Cam120);
            threads.push(spawn(scope, alarm, "branch-cam120", move || {
                branch::run_branch(
                    cam120,
                    branch::Branch::new,
                    jobs_120,
                    reports_120,
                    ready_120,
                )
            })?);
            let cam60 = setup(CameraId::Cam60);
            threads.push(spawn(scope, alarm, "branch-cam60", move || {
                branch::run_branch(cam60, branch::Branch::new, jobs_60, reports, ready)
            })?);
        }
        Schedule::Serial => {
            let setups = [setup(CameraId::Cam120), setup(CameraId::Cam60)];
            threads.push(spawn(scope, alarm, "branches-serial", move || {
                branch::run_serial(
                    setups,
                    branch::Branch::new,
                    [jobs_120, jobs_60],
                    reports,
                    ready,
                )
            })?);
        }
    }
    Ok(())
}

/// What the threads of a dual-camera model run with.
struct DualStages<'a> {
    config: &'a ServeConfig,
    model: &'a DualModel,
    isa: Isa,
    pools: &'a StagePools,
    jobs: [Receiver<BranchJob>; 2],
    join_tx: Sender<JoinInput>,
    join_rx: Receiver<JoinInput>,
    done: Sender<PairDone>,
    waker: PairWaker,
    ready: Sender<Result<&'static str, StageWarmUpError>>,
}

/// Spawns the branch threads (one per camera, or one serial) and the join stage of a dual
/// model, with the channels its branch workspaces circulate through.
///
/// Each branch owns a channel of free workspace boxes, filled with
/// [`Schedule::branch_workspaces`] of them.
fn spawn_dual<'scope>(
    scope: &'scope std::thread::Scope<'scope, '_>,
    alarm: &PipelineAlarm,
    threads: &mut Vec<std::thread::ScopedJoinHandle<'scope, ()>>,
    stages: DualStages<'scope>,
) -> Result<(), ServeError> {
    let DualStages {
        config,
        model,
        isa,
        pools,
        jobs: [jobs_120, jobs_60],
        join_tx,
        join_rx,
        done,
        waker,
        ready,
    } = stages;
    let workspaces = config.schedule.branch_workspaces();
    let (free_tx_120, free_rx_120) = bounded::<BranchWorkspace>(workspaces);
    let (free_tx_60, free_rx_60) = bounded::<BranchWorkspace>(workspaces);
    let setup = |camera: CameraId, free_tx: Sender<BranchWorkspace>, free_rx| {
        dual_branch::DualBranchSetup {
            camera,
            model,
            isa,
            pool: EnginePool::clone(&pools.branches[camera.index()]),
            geometry: &config.geometry,
            sizes: [
                config.camera_size(CameraId::Cam120),
                config.camera_size(CameraId::Cam60),
            ],
            workspaces,
            free_tx,
            free_rx,
        }
    };
    let cam120 = setup(CameraId::Cam120, free_tx_120.clone(), free_rx_120);
    let cam60 = setup(CameraId::Cam60, free_tx_60.clone(), free_rx_60);
    match config.schedule {
        Schedule::Shared | Schedule::PerBranch => {
            let (reports_120, ready_120) = (join_tx.clone(), ready.clone());
            threads.push(spawn(scope, alarm, "branch-cam120", move || {
                branch::run_branch(
                    cam120,
                    dual_branch::DualBranch::new,
                    jobs_120,
                    reports_120,
                    ready_120,
                )
            })?);
            let (reports_60, ready_60) = (join_tx, ready.clone());
            threads.push(spawn(scope, alarm, "branch-cam60", move || {
                branch::run_branch(
                    cam60,
                    dual_branch::DualBranch::new,
                    jobs_60,
                    reports_60,
                    ready_60,
                )
            })?);
        }
        Schedule::Serial => {
            let ready_serial = ready.clone();
            threads.push(spawn(scope, alarm, "branches-serial", move || {
                branch::run_serial(
                    [cam120, cam60],
                    dual_branch::DualBranch::new,
                    [jobs_120, jobs_60],
                    join_tx,
                    ready_serial,
                )
            })?);
        }
    }
    let join = join::DualJoinSetup {
        model,
        isa,
        pool: EnginePool::clone(pools.join.as_ref().expect("a dual model's join has a pool")),
        geometry: &config.geometry,
        sizes: [
            config.camera_size(CameraId::Cam120),
            config.camera_size(CameraId::Cam60),
        ],
        free: [free_tx_120, free_tx_60],
    };
    threads.push(spawn(scope, alarm, "join", move || {
        join::run_dual_join(join, join_rx, done, waker, ready)
    })?);
    Ok(())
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
