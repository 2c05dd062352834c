//! The stage threads of one model (a generation), and the reload that starts a second one
//! beside it.
//!
//! Each generation's branch threads and join stage run inside a supervisor thread's own scope,
//! so they borrow the model the supervisor owns; the supervisors live in [`run`](super::run)'s
//! scope and borrow the config and the engine pools, which every generation shares. A
//! generation ends when the IPC thread drops its [`ModelStages`]: the branches finish the jobs
//! they hold and return, the join stage follows, and the supervisor joins them and the model is
//! dropped. The finished pairs of every generation come back on the one done channel and waker
//! the IPC thread reads.

use std::thread::Scope;

use crossbeam_channel::{Receiver, Sender, bounded};

use super::pools::StagePools;
use super::{
    DualStages, SegmentationStages, ServedModel, StageWarmUpError, StartupError, join, model_id,
    spawn, spawn_dual, spawn_segmentation,
};
use crate::config::ServeConfig;
use crate::engine::Isa;
use crate::handoff::{
    BranchJob, JoinInput, ModelReloader, ModelStages, PAIRS_IN_FLIGHT, PairDone, PipelineAlarm,
    ReloadOutcome,
};
use crate::ipc::PairWaker;

/// What every generation shares. The supervisors are joined with [`run`](super::run)'s scope
/// (they never panic: each joins its stage threads itself).
pub(super) struct Generations<'env> {
    pub config: &'env ServeConfig,
    pub pools: &'env StagePools,
    pub isa: Isa,
    pub alarm: &'env PipelineAlarm,
    pub done: Sender<PairDone>,
    pub waker: PairWaker,
}

impl std::fmt::Debug for Generations<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Generations").finish_non_exhaustive()
    }
}

impl<'env> Generations<'env> {
    /// Starts the stage threads of `model` in `scope` and waits until each has run its warm-up
    /// pass.
    pub fn start<'scope>(
        &'env self,
        scope: &'scope Scope<'scope, 'env>,
        model: ServedModel,
        model_id: u64,
    ) -> Result<ModelStages, StartupError> {
        let (job_tx_120, job_rx_120) = bounded::<BranchJob>(PAIRS_IN_FLIGHT);
        let (job_tx_60, job_rx_60) = bounded::<BranchJob>(PAIRS_IN_FLIGHT);
        // Per pair in flight: two reports and (dual models) one labels message.
        let (join_tx, join_rx) = bounded::<JoinInput>(3 * PAIRS_IN_FLIGHT);
        let (ready_tx, ready_rx) = bounded::<Result<&'static str, StageWarmUpError>>(3);
        let mode = model.mode();
        let dual = matches!(model, ServedModel::Dual(_));
        let labels_to_join = dual.then(|| join_tx.clone());
        let (config, pools, isa, alarm) = (self.config, self.pools, self.isa, self.alarm);
        let (done, waker) = (self.done.clone(), self.waker.clone());
        std::thread::Builder::new()
            .name("generation".into())
            .spawn_scoped(scope, move || {
                std::thread::scope(|inner| {
                    let mut threads = Vec::with_capacity(3);
                    let spawned = match &model {
                        ServedModel::Segmentation(model) => spawn_segmentation(
                            inner,
                            alarm,
                            &mut threads,
                            SegmentationStages {
                                config,
                                model,
                                isa,
                                pools,
                                jobs: [job_rx_120, job_rx_60],
                                reports: join_tx,
                                ready: ready_tx,
                            },
                        )
                        .and_then(|()| {
                            threads.push(spawn(inner, alarm, "join", move || {
                                join::run_join(join_rx, done, waker)
                            })?);
                            Ok(())
                        }),
                        ServedModel::Dual(model) => spawn_dual(
                            inner,
                            alarm,
                            &mut threads,
                            DualStages {
                                config,
                                model,
                                isa,
                                pools,
                                jobs: [job_rx_120, job_rx_60],
                                join_tx,
                                join_rx,
                                done,
                                waker,
                                ready: ready_tx,
                            },
                        ),
                    };
                    if let Err(err) = spawned {
                        // The stages started so far end with their channels; the warm-up
                        // waiter sees the ready channel close.
                        tracing::error!("{err}");
                    }
                    // A thread that panicked was reported through the alarm; joining it here
                    // keeps the scope from re-raising the panic.
                    for thread in threads {
                        let _ = thread.join();
                    }
                });
            })
            .map_err(|_| StartupError::PipelineStopped("generation"))?;
        let stages = if dual { 3 } else { 2 };
        for _ in 0..stages {
            match ready_rx.recv() {
                Ok(Ok(stage)) => tracing::debug!(stage, "warmed up"),
                // Returning drops the job queues: the stages that did warm up end.
                Ok(Err(err)) => return Err(err.into()),
                Err(_) => return Err(StartupError::PipelineStopped("warm-up")),
            }
        }
        Ok(ModelStages {
            jobs: [job_tx_120, job_tx_60],
            labels_to_join,
            model_id,
            mode,
        })
    }

    /// Loads the configured weights and starts their stages, unless they are not a model that
    /// may replace `serving`'s.
    fn reload<'scope>(
        &'env self,
        scope: &'scope Scope<'scope, 'env>,
        serving_id: u64,
        serving_mode: semshare_proto::InferenceMode,
        serving_dual: bool,
    ) -> Result<ReloadOutcome, String> {
        let config = self.config;
        let file = config.weights.open().map_err(|err| err.to_string())?;
        let id = model_id(file.bytes());
        if id == serving_id {
            return Ok(ReloadOutcome::Unchanged);
        }
        let model = ServedModel::from_file(&file).map_err(|err| err.to_string())?;
        drop(file);
        let (mode, dual) = (model.mode(), matches!(model, ServedModel::Dual(_)));
        if mode != serving_mode {
            return Err(format!(
                "{} is a {} model ({}); the daemon serves {} label maps and keeps its mode",
                config.weights,
                mode.name(),
                model.mode_source(),
                serving_mode.name()
            ));
        }
        if dual != serving_dual {
            let kind = |dual: bool| {
                if dual {
                    "a dual-camera model file"
                } else {
                    "a plain segmentation file"
                }
            };
            return Err(format!(
                "{} is {}, the model serving is {}: its stages and engine pools differ; \
                 restart the daemon to change the kind",
                config.weights,
                kind(dual),
                kind(serving_dual)
            ));
        }
        super::startup::log_loaded(&model, config, id);
        self.start(scope, model, id)
            .map(ReloadOutcome::Swap)
            .map_err(|err| err.to_string())
    }
}

/// [`Generations`] with the scope their threads run in: the IPC thread's [`ModelReloader`].
pub(super) struct ScopedReloader<'scope, 'env> {
    pub scope: &'scope Scope<'scope, 'env>,
    pub generations: &'env Generations<'env>,
}

impl std::fmt::Debug for ScopedReloader<'_, '_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ScopedReloader").finish_non_exhaustive()
    }
}

impl ModelReloader for ScopedReloader<'_, '_> {
    fn begin(&self, serving: &ModelStages) -> Receiver<Result<ReloadOutcome, String>> {
        let (tx, rx) = bounded(1);
        let (id, mode, dual) = (
            serving.model_id,
            serving.mode,
            serving.labels_to_join.is_some(),
        );
        let (scope, generations) = (self.scope, self.generations);
        let loader = std::thread::Builder::new()
            .name("reload".into())
            .spawn_scoped(scope, move || {
                let _ = tx.send(generations.reload(scope, id, mode, dual));
            });
        match loader {
            // Joined with the scope: it ends once the outcome is sent.
            Ok(_) => {}
            Err(err) => {
                let (tx, failed) = bounded(1);
                let _ = tx.send(Err(format!("cannot start the reload thread: {err}")));
                return failed;
            }
        }
        rx
    }
}
