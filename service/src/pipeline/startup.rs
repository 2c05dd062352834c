//! The startup sequence of `semshared serve`, up to the pipeline threads: kernels, weights
//! (checked against the class table and `inference.mode`), the memory budget, the node and its
//! ports, the waker, the engine pools and the IPC thread's priority and CPUs.

use std::sync::Arc;

use semshare_proto::CameraId;
use sha2::{Digest, Sha256};

use super::error::{StageWarmUpError, StartupError};
use super::pools::{self, StagePools};
use crate::config::ServeConfig;
use crate::engine::Isa;
use crate::ipc::{self, DaemonNode};
use crate::memory::{self, MemoryBudget, Planned};
use crate::metrics::{Metrics, MetricsServer};
use crate::model::ServedModel;

/// What startup made, for the pipeline to run on.
pub(super) struct Started {
    /// Serves `/metrics` and `/ready` until dropped (`None`: no `metrics.listen`).
    pub metrics_server: Option<MetricsServer>,
    pub isa: Isa,
    pub model: ServedModel,
    pub model_id: u64,
    pub node: DaemonNode,
    pub waker: (ipc::PairWaker, ipc::PairWakeups),
    pub pools: StagePools,
}

/// Runs the startup sequence for `config`; `metrics` learns the model.
pub(super) fn start(config: &ServeConfig, metrics: &Arc<Metrics>) -> Result<Started, StartupError> {
    // Before the model loads: `/ready` says "starting" meanwhile; stops when dropped.
    let metrics_server = match config.metrics_listen {
        Some(addr) => Some(MetricsServer::start(addr, Arc::clone(metrics))?),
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
        return Err(StartupError::ModeMismatch {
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
    let waker = ipc::waker_pair()?;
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
            .map_err(|source| StartupError::RealtimePriority { priority, source })?;
        tracing::info!(priority, "IPC thread under SCHED_FIFO");
    }
    if !config.ipc_cpus.is_empty() {
        crate::cpus::pin_current_thread(&config.ipc_cpus).map_err(|source| {
            StartupError::Affinity {
                cpus: config.ipc_cpus.clone(),
                source,
            }
        })?;
        tracing::info!(cpus = ?config.ipc_cpus, "IPC thread pinned");
    }
    Ok(Started {
        metrics_server,
        isa,
        model,
        model_id,
        node,
        waker,
        pools,
    })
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

/// Logs what the weights file holds.
pub(super) fn log_loaded(model: &ServedModel, config: &ServeConfig, model_id: u64) {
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
            logit_bias60 = ?dual.logit_bias()[0],
            logit_bias120 = ?dual.logit_bias()[1],
            "dual-camera model loaded"
        ),
    }
}

/// Refuses a config whose shared memory and engine workspaces exceed the host's `MemAvailable`
/// or `limits.memory_mib`, before any of it is allocated ([`crate::memory`]).
fn check_memory(model: &ServedModel, config: &ServeConfig) -> Result<(), StartupError> {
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
