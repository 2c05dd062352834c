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
//! threads and the join stage only see [`FrameBytes`](crate::borrow::FrameBytes) and
//! [`LabelBuffer`](crate::borrow::LabelBuffer) handles into samples the IPC thread keeps alive
//! until the pair's [`PairDone`] comes back. The messages live in [`crate::handoff`], all
//! iceoryx2 code in [`crate::ipc`]. `service/README.md` draws the whole picture.

mod branch;
mod dual_branch;
mod error;
mod generation;
mod join;
pub mod pools;
mod startup;

use std::sync::Arc;

use crossbeam_channel::{Receiver, Sender, bounded};
use semshare_proto::CameraId;

use crate::config::{Schedule, ServeConfig};
use crate::engine::Isa;
use crate::handoff::{
    BranchJob, BranchWorkspace, JoinInput, PAIRS_IN_FLIGHT, PairDone, PipelineAlarm,
};
use crate::ipc::{self, PairWaker};
use crate::metrics::Metrics;
use crate::model::LrasppMobileNetV3;
pub use crate::model::ServedModel;
use crate::model::dual::DualModel;
use generation::{Generations, ScopedReloader};
use pools::{EnginePool, StagePools};

pub use crate::handoff::{ReloadRequest, Shutdown};
pub use error::{DaemonExitCode, ServeError, StageWarmUpError, StartupError};
use startup::Started;
pub use startup::model_id;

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
    let Started {
        metrics_server: _metrics_server,
        isa,
        model,
        model_id,
        node,
        waker: (waker_tx, waker_rx),
        pools,
    } = startup::start(config, &metrics)?;
    let (done_tx, done_rx) = bounded::<PairDone>(PAIRS_IN_FLIGHT);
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
) -> Result<(), StartupError> {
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
) -> Result<(), StartupError> {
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
) -> Result<std::thread::ScopedJoinHandle<'scope, ()>, StartupError> {
    let guard = alarm.guard(name);
    std::thread::Builder::new()
        .name(name.into())
        .spawn_scoped(scope, move || {
            let _guard = guard;
            work();
        })
        .map_err(|_| StartupError::PipelineStopped(name))
}
