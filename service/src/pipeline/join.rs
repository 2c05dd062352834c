//! The join stage: where the two branches of a pair meet.
//!
//! With a plain segmentation file ([`run_join`]) it only pairs the branches' reports (each
//! branch wrote its own labels) and hands the pair back to the IPC thread. With a dual-camera
//! model ([`run_dual_join`]) it runs the sharing module and both fusion modules
//! ([`DualModel::join`]) on the two branch workspaces, returns them to their branches, and
//! writes both label maps into the loaned samples.

use std::collections::VecDeque;
use std::panic::{AssertUnwindSafe, catch_unwind};

use crossbeam_channel::{Receiver, Sender};
use semshare_proto::{CameraId, monotonic_now_ns};

use super::StageWarmUpError;
use super::branch::panic_message;
use super::pools::EnginePool;
use crate::borrow::LabelBuffer;
use crate::engine::Isa;
use crate::handoff::{
    BranchFailure, BranchReport, BranchWorkspace, JoinInput, PAIRS_IN_FLIGHT, PairDone,
};
use crate::ipc::PairWaker;
use crate::model::dual::{Cam60Workspace, Cam120Workspace, DualModel, JoinWorkspace};
use crate::model::rig::RigGeometry;

/// The join stage's name, for logs and warm-up errors.
const STAGE: &str = "join";

/// Sends `pair` to the IPC thread and writes one byte to `waker`, which wakes its wait set.
/// `false` once the IPC thread is gone.
fn hand_back(pair: PairDone, done: &Sender<PairDone>, waker: &PairWaker) -> bool {
    if done.send(pair).is_err() {
        return false;
    }
    waker.wake();
    true
}

/// Plain segmentation files: pairs reports by slot and hands each complete pair back. Ends
/// when both branches and the IPC thread are gone.
pub fn run_join(inputs: Receiver<JoinInput>, done: Sender<PairDone>, waker: PairWaker) {
    let mut pending: [[Option<BranchReport>; 2]; PAIRS_IN_FLIGHT] = Default::default();
    for input in inputs {
        let JoinInput::Report(report) = input else {
            tracing::error!("the join of a plain segmentation file got labels; ignored");
            continue;
        };
        let slot = report.slot;
        let camera = report.camera.index();
        pending[slot][camera] = Some(report);
        if pending[slot].iter().all(Option::is_some) {
            let [cam120, cam60] = std::mem::take(&mut pending[slot]);
            let pair = PairDone {
                slot,
                reports: [
                    cam120.expect("checked above"),
                    cam60.expect("checked above"),
                ],
                join_end_ns: None,
            };
            if !hand_back(pair, &done, &waker) {
                return;
            }
        }
    }
}

/// What the join stage of a dual model runs.
#[derive(Debug)]
pub struct DualJoinSetup<'a> {
    /// The model (shared, read-only).
    pub model: &'a DualModel,
    /// The kernel path.
    pub isa: Isa,
    /// The pool the join's kernels run on.
    pub pool: EnginePool,
    /// The rig.
    pub geometry: &'a RigGeometry,
    /// `(width, height)` of each camera's images, in [`CameraId`] order.
    pub sizes: [(u32, u32); 2],
    /// Where each branch's workspaces go back, in [`CameraId`] order.
    pub free: [Sender<BranchWorkspace>; 2],
}

/// The labels of a pair, as the IPC thread sent them.
#[derive(Debug)]
enum LabelsJob {
    Write([LabelBuffer; 2]),
    Discard,
}

/// A pair whose join ran: when, and per camera whether its labels can be written.
#[derive(Debug)]
struct Joined {
    slot: usize,
    join_end_ns: u64,
    /// `Ok` when both branches and the join succeeded.
    ok: bool,
}

/// The join stage of a dual model: its pool, its workspace (one pair at a time) and the pairs
/// between their reports and their labels.
pub struct DualJoin<'a> {
    setup: DualJoinSetup<'a>,
    ws: JoinWorkspace,
    reports: [[Option<BranchReport>; 2]; PAIRS_IN_FLIGHT],
    labels: [Option<LabelsJob>; PAIRS_IN_FLIGHT],
    /// Slots in the order the pairs entered the pipeline (the order of their CAM-120 reports:
    /// the CAM-120 branch serves its jobs first in, first out, and reports every one).
    order: VecDeque<usize>,
    /// The pair whose final logits are in `ws`, waiting for its label buffers.
    joined: Option<Joined>,
}

impl std::fmt::Debug for DualJoin<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DualJoin")
            .field("threads", &self.setup.pool.current_num_threads())
            .field("order", &self.order)
            .finish_non_exhaustive()
    }
}

impl<'a> DualJoin<'a> {
    /// Builds the pool, plans the join workspace and runs one warm-up join and label write on
    /// freshly planned (zero) branch workspaces, which are dropped afterwards.
    pub fn new(setup: DualJoinSetup<'a>) -> Result<DualJoin<'a>, StageWarmUpError> {
        let [size120, size60] = setup.sizes;
        let geometry = |source| StageWarmUpError::Geometry {
            stage: STAGE,
            source,
        };
        let model = setup.model;
        let mut ws = model
            .join_workspace(setup.geometry, size120, size60)
            .map_err(geometry)?;
        let cam120 = model.cam120_workspace(size120);
        let cam60 = model
            .cam60_workspace(setup.geometry, size120, size60)
            .map_err(geometry)?;
        let mut labels120 = vec![0u8; size120.0 as usize * size120.1 as usize];
        let mut labels60 = vec![0u8; size60.0 as usize * size60.1 as usize];
        let warm_up = catch_unwind(AssertUnwindSafe(|| {
            setup.pool.install(|| {
                model.join(setup.isa, &cam120, &cam60, &mut ws);
                model.write_labels(
                    setup.isa,
                    &ws,
                    &mut labels120,
                    size120.0 as usize,
                    &mut labels60,
                    size60.0 as usize,
                );
            })
        }));
        if let Err(payload) = warm_up {
            return Err(StageWarmUpError::WarmUpPanicked {
                stage: STAGE,
                message: panic_message(payload.as_ref()),
            });
        }
        Ok(DualJoin {
            setup,
            ws,
            reports: Default::default(),
            labels: Default::default(),
            order: VecDeque::with_capacity(PAIRS_IN_FLIGHT),
            joined: None,
        })
    }

    /// Takes one input; returns the pairs it finished (at most [`PAIRS_IN_FLIGHT`]) through
    /// `finished`. `false` once a branch's workspace channel or the IPC thread is gone.
    fn take(&mut self, input: JoinInput, finished: &mut impl FnMut(PairDone) -> bool) -> bool {
        match input {
            JoinInput::Report(report) => {
                let (slot, camera) = (report.slot, report.camera);
                if camera == CameraId::Cam120 {
                    self.order.push_back(slot);
                }
                self.reports[slot][camera.index()] = Some(report);
            }
            JoinInput::Labels { slot, labels } => {
                self.labels[slot] = Some(LabelsJob::Write(labels))
            }
            JoinInput::Discard { slot } => self.labels[slot] = Some(LabelsJob::Discard),
        }
        self.advance(finished)
    }

    /// Runs the oldest pair as far as its inputs allow: the join once both reports are in
    /// (and the workspace is free), the label writes once its buffers are in; repeats while
    /// pairs finish.
    fn advance(&mut self, finished: &mut impl FnMut(PairDone) -> bool) -> bool {
        while let Some(&slot) = self.order.front() {
            if self.joined.is_none() {
                if !self.reports[slot].iter().all(Option::is_some) {
                    return true;
                }
                match self.join(slot) {
                    Some(joined) => self.joined = Some(joined),
                    None => return false,
                }
            }
            let Some(labels) = self.labels[slot].take() else {
                return true;
            };
            let joined = self.joined.take().expect("joined above");
            debug_assert_eq!(joined.slot, slot);
            let pair = self.write(joined, labels);
            self.order.pop_front();
            if !finished(pair) {
                return false;
            }
        }
        true
    }

    /// Joins the pair in `slot` (both reports are in) and returns both branch workspaces to
    /// their branches. `None` once a branch is gone.
    fn join(&mut self, slot: usize) -> Option<Joined> {
        let [report120, report60] = &mut self.reports[slot];
        let (report120, report60) = (
            report120.as_mut().expect("both reports are in"),
            report60.as_mut().expect("both reports are in"),
        );
        let ok = match (&report120.result, &report60.result) {
            (Ok(()), Ok(())) => true,
            (Err(_), Ok(())) => {
                report60.result = Err(BranchFailure::OtherBranchFailed(CameraId::Cam120));
                false
            }
            (Ok(()), Err(_)) => {
                report120.result = Err(BranchFailure::OtherBranchFailed(CameraId::Cam60));
                false
            }
            (Err(_), Err(_)) => false,
        };
        let workspaces = (report120.workspace.take(), report60.workspace.take());
        let (Some(BranchWorkspace::Cam120(ws120)), Some(BranchWorkspace::Cam60(ws60))) = workspaces
        else {
            unreachable!("each dual branch reports with its own camera's workspace");
        };
        let ok = ok && self.contained(slot, |join| join.run_join(&ws120, &ws60));
        let join_end_ns = monotonic_now_ns();
        // The join read them: they go back to their branches for the next pairs.
        let returned = self.setup.free[CameraId::Cam120.index()]
            .send(BranchWorkspace::Cam120(ws120))
            .is_ok()
            && self.setup.free[CameraId::Cam60.index()]
                .send(BranchWorkspace::Cam60(ws60))
                .is_ok();
        returned.then_some(Joined {
            slot,
            join_end_ns,
            ok,
        })
    }

    fn run_join(&mut self, cam120: &Cam120Workspace, cam60: &Cam60Workspace) {
        let (model, isa) = (self.setup.model, self.setup.isa);
        let ws = &mut self.ws;
        self.setup
            .pool
            .install(|| model.join(isa, cam120, cam60, ws));
    }

    /// Writes (or discards) both label maps of the joined pair and makes its [`PairDone`].
    fn write(&mut self, joined: Joined, labels: LabelsJob) -> PairDone {
        let slot = joined.slot;
        match labels {
            LabelsJob::Write(mut buffers) if joined.ok => {
                let [width120, width60] = self.setup.sizes.map(|(width, _)| width as usize);
                self.contained(slot, |join| {
                    let (model, isa, ws) = (join.setup.model, join.setup.isa, &join.ws);
                    let [labels120, labels60] = &mut buffers;
                    join.setup.pool.install(|| {
                        model.write_labels_120(isa, ws, labels120.bytes_mut(), width120);
                        model.write_labels_60(isa, ws, labels60.bytes_mut(), width60);
                    });
                });
            }
            LabelsJob::Write(_) => {}
            LabelsJob::Discard => {
                for report in self.reports[slot].iter_mut().flatten() {
                    report.result = Err(BranchFailure::Discarded);
                }
            }
        }
        let [cam120, cam60] = std::mem::take(&mut self.reports[slot]);
        PairDone {
            slot,
            reports: [
                cam120.expect("both reports are in"),
                cam60.expect("both reports are in"),
            ],
            join_end_ns: Some(joined.join_end_ns),
        }
    }

    /// Runs `work` on the join; a panic (an engine bug) is caught and logged, the join
    /// workspace is planned afresh and both cameras of the pair in `slot` fail. `true` when
    /// `work` returned.
    fn contained(&mut self, slot: usize, work: impl FnOnce(&mut DualJoin<'a>)) -> bool {
        let outcome = catch_unwind(AssertUnwindSafe(|| work(self)));
        let Err(payload) = outcome else {
            return true;
        };
        let message = panic_message(payload.as_ref());
        tracing::error!(
            "join stage panicked: {message}; workspace re-planned, the pair has no labels"
        );
        let [size120, size60] = self.setup.sizes;
        match self
            .setup
            .model
            .join_workspace(self.setup.geometry, size120, size60)
        {
            Ok(ws) => self.ws = ws,
            Err(err) => tracing::error!("cannot re-plan the join workspace: {err}"),
        }
        for report in self.reports[slot].iter_mut().flatten() {
            report.result = Err(BranchFailure::JoinPanicked(message.clone()));
        }
        false
    }
}

/// Dual models: builds the join stage, reports ready, then joins pairs and hands each back to
/// the IPC thread. Ends when both branches and the IPC thread are gone, or a branch or the IPC
/// thread stops taking what the join hands back.
pub fn run_dual_join(
    setup: DualJoinSetup<'_>,
    inputs: Receiver<JoinInput>,
    done: Sender<PairDone>,
    waker: PairWaker,
    ready: Sender<Result<&'static str, StageWarmUpError>>,
) {
    let mut join = match DualJoin::new(setup) {
        Ok(join) => join,
        Err(err) => {
            let _ = ready.send(Err(err));
            return;
        }
    };
    if ready.send(Ok(STAGE)).is_err() {
        return;
    }
    drop(ready);
    let mut finished = |pair: PairDone| hand_back(pair, &done, &waker);
    for input in inputs {
        if !join.take(input, &mut finished) {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use crossbeam_channel::bounded;
    use safetensors::SafeTensors;
    use safetensors::tensor::TensorView;
    use semshare_proto::PixelFormat;

    use super::*;
    use crate::borrow::{Lease, LentLabels};
    use crate::engine::CameraImage;
    use crate::engine::weights::WeightFile;

    const SIZES: [(u32, u32); 2] = [(64, 48), (48, 32)];

    /// A loosely coupled file (basic FFMs) assembled from the committed fixtures.
    fn loosely_model() -> DualModel {
        let fixtures = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures");
        let seg = std::fs::read(format!("{fixtures}/lraspp/weights.safetensors")).unwrap();
        let ffm = std::fs::read(format!("{fixtures}/fusion/weights_basic.safetensors")).unwrap();
        let (seg, ffm) = (
            SafeTensors::deserialize(&seg).unwrap(),
            SafeTensors::deserialize(&ffm).unwrap(),
        );
        let mut views = Vec::new();
        for (name, view) in seg.tensors() {
            let view = TensorView::new(view.dtype(), view.shape().to_vec(), view.data()).unwrap();
            views.push((format!("seg.{name}"), view));
        }
        for (name, view) in ffm.tensors() {
            if name.starts_with("ffm60.") || name.starts_with("ffm120.") {
                let view =
                    TensorView::new(view.dtype(), view.shape().to_vec(), view.data()).unwrap();
                views.push((name, view));
            }
        }
        let metadata: HashMap<String, String> = [
            ("semshare.mode", "loosely"),
            ("semshare.flow", "none"),
            ("semshare.classes", "6"),
            ("semshare.ffm60", "basic"),
            ("semshare.ffm120", "basic"),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_owned(), v.to_owned()))
        .collect();
        let bytes = safetensors::serialize(views, Some(metadata)).unwrap();
        DualModel::from_file(&WeightFile::from_bytes("loosely.safetensors", bytes).unwrap())
            .unwrap()
    }

    /// A pool of one engine thread, as the join's own.
    fn one_thread() -> rayon::ThreadPool {
        rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
    }

    /// Deterministic RGB bytes of camera `camera`'s size, different per `seed`.
    fn image(camera: CameraId, seed: usize) -> Vec<u8> {
        let (w, h) = SIZES[camera.index()];
        (0..3 * (w * h) as usize)
            .map(|i| ((i * 37 + seed * 101) % 251) as u8)
            .collect()
    }

    fn view(camera: CameraId, bytes: &[u8]) -> CameraImage<'_> {
        let (w, h) = SIZES[camera.index()];
        let (w, h) = (w as usize, h as usize);
        CameraImage::new(PixelFormat::Rgb8, bytes, w, h, 3 * w).unwrap()
    }

    /// Both branches' reports of pair `seed` in `slot`, their networks run for real.
    fn reports(model: &DualModel, isa: Isa, slot: usize, seed: usize) -> [BranchReport; 2] {
        let (cam120, cam60) = (image(CameraId::Cam120, seed), image(CameraId::Cam60, seed));
        let (cam120, cam60) = (
            view(CameraId::Cam120, &cam120),
            view(CameraId::Cam60, &cam60),
        );
        let mut ws120 = Box::new(model.cam120_workspace(SIZES[0]));
        let mut ws60 = Box::new(
            model
                .cam60_workspace(&RigGeometry::AUTHORS, SIZES[0], SIZES[1])
                .unwrap(),
        );
        one_thread().install(|| {
            model.forward_cam120(isa, &cam120, &mut ws120);
            model.forward_cam60(isa, &cam120, &cam60, &mut ws60);
        });
        let report = |camera, workspace| BranchReport {
            slot,
            camera,
            inference_start_ns: 1,
            branch_end_ns: 2,
            result: Ok(()),
            workspace: Some(workspace),
        };
        [
            report(CameraId::Cam120, BranchWorkspace::Cam120(ws120)),
            report(CameraId::Cam60, BranchWorkspace::Cam60(ws60)),
        ]
    }

    /// Both label maps of pair `seed` from the offline path.
    fn offline_labels(model: &DualModel, isa: Isa, seed: usize) -> [Vec<u8>; 2] {
        let mut ws = model
            .workspace(&RigGeometry::AUTHORS, SIZES[0], SIZES[1])
            .unwrap();
        let (cam120, cam60) = (image(CameraId::Cam120, seed), image(CameraId::Cam60, seed));
        let mut labels = SIZES.map(|(w, h)| vec![0u8; (w * h) as usize]);
        let [labels120, labels60] = &mut labels;
        one_thread().install(|| {
            model.forward(
                isa,
                view(CameraId::Cam120, &cam120),
                view(CameraId::Cam60, &cam60),
                &mut ws,
            );
            model.write_labels(
                isa,
                &ws.join,
                labels120,
                SIZES[0].0 as usize,
                labels60,
                SIZES[1].0 as usize,
            );
        });
        labels
    }

    /// Both cameras' label maps as the test keeps them while the join writes them.
    type Lenders = [LentLabels<Box<[u8]>>; 2];

    /// Both cameras' label maps, 0xFF, lent to the join: the lenders and the buffers.
    fn lent_labels() -> (Lenders, [LabelBuffer; 2]) {
        let [(lent120, buffer120), (lent60, buffer60)] =
            SIZES.map(|(w, h)| LentLabels::new(vec![0xFF; (w * h) as usize].into(), Lease::new()));
        ([lent120, lent60], [buffer120, buffer60])
    }

    /// The maps back from the lenders: the join must have dropped both buffers.
    fn written(lent: Lenders) -> [Vec<u8>; 2] {
        lent.map(|lent| {
            let (bytes, _lease) = lent.take_back().expect("the join dropped the buffer");
            bytes.into_vec()
        })
    }

    #[test]
    fn pairs_finish_in_order_with_their_labels_and_failures_spread_to_both_maps() {
        let model = loosely_model();
        let isa = Isa::from_env().unwrap();
        // Room for every workspace the test makes: it never hands them back to a branch.
        let (free120_tx, free120_rx) = bounded(8);
        let (free60_tx, free60_rx) = bounded(8);
        let mut join = DualJoin::new(DualJoinSetup {
            model: &model,
            isa,
            pool: super::super::pools::engine_pool("test", "join", 1, 0, &[]).unwrap(),
            geometry: &RigGeometry::AUTHORS,
            sizes: SIZES,
            free: [free120_tx, free60_tx],
        })
        .unwrap();
        let (done_tx, done) = bounded::<PairDone>(2 * PAIRS_IN_FLIGHT);
        let mut finished = |pair: PairDone| done_tx.send(pair).is_ok();

        // Pair A in slot 0, pair B in slot 1 behind it (CAM-120 reports come in pair order,
        // as the CAM-120 branch serves its jobs in order); A's labels come before its CAM-60.
        let [a120, a60] = reports(&model, isa, 0, 1);
        let [b120, b60] = reports(&model, isa, 1, 2);
        let (labels_a, buffers_a) = lent_labels();
        assert!(join.take(JoinInput::Report(a120), &mut finished));
        assert!(join.take(
            JoinInput::Labels {
                slot: 0,
                labels: buffers_a,
            },
            &mut finished
        ));
        assert!(join.take(JoinInput::Report(b60), &mut finished));
        assert!(join.take(JoinInput::Report(b120), &mut finished));
        // B's reports are all in, but A (entered first) is not: nothing is done yet.
        assert!(done.is_empty() && free120_rx.is_empty());
        assert!(join.take(JoinInput::Report(a60), &mut finished));
        // A joined and written; B joined too (the workspace was free), waiting for its labels.
        assert_eq!(done.len(), 1);
        assert_eq!((free120_rx.len(), free60_rx.len()), (2, 2));
        let pair = done.try_recv().unwrap();
        assert_eq!(pair.slot, 0);
        assert!(pair.join_end_ns.is_some());
        assert!(
            pair.reports
                .iter()
                .all(|r| r.result.is_ok() && r.workspace.is_none())
        );
        assert_eq!(written(labels_a), offline_labels(&model, isa, 1));

        let (labels_b, buffers_b) = lent_labels();
        assert!(join.take(
            JoinInput::Labels {
                slot: 1,
                labels: buffers_b,
            },
            &mut finished
        ));
        assert_eq!(done.len(), 1);
        assert_eq!(done.try_recv().unwrap().slot, 1);
        assert_eq!(written(labels_b), offline_labels(&model, isa, 2));

        // A failed CAM-120 branch: no join, both maps fail, the workspaces still go back.
        let [mut c120, c60] = reports(&model, isa, 0, 3);
        c120.result = Err(BranchFailure::Panicked("injected".into()));
        let (labels_c, buffers_c) = lent_labels();
        for input in [
            JoinInput::Report(c120),
            JoinInput::Report(c60),
            JoinInput::Labels {
                slot: 0,
                labels: buffers_c,
            },
        ] {
            assert!(join.take(input, &mut finished));
        }
        let pair = done.try_recv().unwrap();
        assert!(
            matches!(&pair.reports[0].result, Err(BranchFailure::Panicked(m)) if m == "injected")
        );
        assert!(matches!(
            pair.reports[1].result,
            Err(BranchFailure::OtherBranchFailed(CameraId::Cam120))
        ));
        assert_eq!((free120_rx.len(), free60_rx.len()), (3, 3));
        assert!(
            written(labels_c).iter().flatten().all(|&b| b == 0xFF),
            "nothing written"
        );

        // No label samples: the pair is done without labels.
        let [d120, d60] = reports(&model, isa, 1, 4);
        for input in [
            JoinInput::Discard { slot: 1 },
            JoinInput::Report(d120),
            JoinInput::Report(d60),
        ] {
            assert!(join.take(input, &mut finished));
        }
        let pair = done.try_recv().unwrap();
        assert_eq!(pair.slot, 1);
        assert!(
            pair.reports
                .iter()
                .all(|r| matches!(r.result, Err(BranchFailure::Discarded)))
        );
        assert!(done.is_empty());
    }
}
