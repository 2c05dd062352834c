//! A branch of a plain segmentation file: the whole network on one camera, with its own
//! workspace, on the engine pool it was given (the shared one, or its own: the kernels
//! parallelise inside whatever pool is installed), writing that camera's labels itself. Shared
//! and per-branch, each branch has a thread; serial, one thread runs both branches in turn
//! ([`run_branch`] and [`run_serial`] serve the dual-camera branches of `dual_branch` too).

use std::panic::{AssertUnwindSafe, catch_unwind};

use crossbeam_channel::{Receiver, Sender};
use semshare_proto::{CameraId, monotonic_now_ns};

use super::StageWarmUpError;
use super::pools::EnginePool;
use crate::engine::{CameraImage, Isa, Rgb8Image};
use crate::handoff::{BranchFailure, BranchJob, BranchReport, JoinInput};
use crate::model::LrasppMobileNetV3;
use crate::model::lraspp::SegmentationWorkspace;

/// A branch thread's work: one camera's part of each pair.
pub trait BranchWorker {
    /// The branch's camera.
    fn camera(&self) -> CameraId;

    /// Runs `job`; returns the report of a finished part of a pair.
    fn handle(&mut self, job: BranchJob) -> Option<BranchReport>;
}

/// The stage name of `camera`'s branch, for logs and warm-up errors.
pub fn stage_name(camera: CameraId) -> &'static str {
    match camera {
        CameraId::Cam120 => "cam120 branch",
        CameraId::Cam60 => "cam60 branch",
    }
}

/// What a branch runs.
#[derive(Debug)]
pub struct BranchSetup<'a> {
    /// Which camera.
    pub camera: CameraId,
    /// The network (shared, read-only).
    pub model: &'a LrasppMobileNetV3,
    /// The kernel path.
    pub isa: Isa,
    /// The pool the branch's kernels run on.
    pub pool: EnginePool,
    /// The camera's image width.
    pub width: usize,
    /// The camera's image height.
    pub height: usize,
}

/// One camera's network with its pool and planned workspace, serving [`BranchJob`]s.
pub struct Branch<'a> {
    setup: BranchSetup<'a>,
    ws: SegmentationWorkspace,
    /// The `Forward` result, start and end time of the pair whose labels are awaited.
    forwarded: Option<(usize, u64, u64, Result<(), BranchFailure>)>,
    /// Test-only fault injection: the next network call panics.
    #[cfg(test)]
    panic_next: bool,
}

impl std::fmt::Debug for Branch<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Branch")
            .field("camera", &self.setup.camera)
            .field("threads", &self.setup.pool.current_num_threads())
            .finish_non_exhaustive()
    }
}

impl<'a> Branch<'a> {
    /// Builds the pool, plans the workspace and runs one warm-up pass on a black image.
    pub fn new(setup: BranchSetup<'a>) -> Result<Branch<'a>, StageWarmUpError> {
        let camera = setup.camera;
        let (width, height) = (setup.width, setup.height);
        let mut ws = setup.model.workspace(height, width);
        let image = vec![0u8; 3 * width * height];
        let mut labels = vec![0u8; width * height];
        let view = Rgb8Image::packed(&image, width, height).expect("a packed image fits");
        setup
            .pool
            .install(|| {
                setup
                    .model
                    .segment(setup.isa, view, &mut ws, &mut labels, width)
            })
            .map_err(|source| StageWarmUpError::WarmUp { camera, source })?;
        Ok(Branch {
            setup,
            ws,
            forwarded: None,
            #[cfg(test)]
            panic_next: false,
        })
    }

    /// Runs `job`; returns the report of a finished pair (after `WriteLabels` or `Discard`).
    fn handle_job(&mut self, job: BranchJob) -> Option<BranchReport> {
        let camera = self.setup.camera;
        match job {
            BranchJob::Forward {
                slot,
                frame,
                images,
            } => {
                let image = &images[camera.index()];
                let inference_start_ns = monotonic_now_ns();
                let result = CameraImage::new(
                    image.format,
                    &frame.bytes()[image.byte_range.clone()],
                    image.width,
                    image.height,
                    image.row_stride,
                )
                .map_err(BranchFailure::Image)
                .and_then(|view| {
                    self.contained(|model, isa, ws| model.forward(isa, view, ws))
                        .and_then(|result| result.map_err(BranchFailure::Segment))
                });
                let branch_end_ns = monotonic_now_ns();
                self.forwarded = Some((slot, inference_start_ns, branch_end_ns, result));
                None
            }
            BranchJob::WriteLabels { slot, mut labels } => {
                let (inference_start_ns, branch_end_ns, result) = self.take_forwarded(slot);
                let width = self.setup.width;
                let result = result.and_then(|()| {
                    self.contained(|model, isa, ws| {
                        model.write_labels(isa, ws, labels.bytes_mut(), width)
                    })
                    .and_then(|result| result.map_err(BranchFailure::Segment))
                });
                Some(BranchReport {
                    slot,
                    camera,
                    inference_start_ns,
                    branch_end_ns,
                    result,
                    workspace: None,
                })
            }
            BranchJob::Discard { slot } => {
                let (inference_start_ns, branch_end_ns, _) = self.take_forwarded(slot);
                Some(BranchReport {
                    slot,
                    camera,
                    inference_start_ns,
                    branch_end_ns,
                    result: Err(BranchFailure::Discarded),
                    workspace: None,
                })
            }
        }
    }

    /// Runs `work` in the branch's pool. A panic (an engine bug) is caught and logged, the
    /// workspace it may have left half-written is planned afresh, and the pair fails with
    /// [`BranchFailure::Panicked`]: the next pair is served normally.
    fn contained<T: Send>(
        &mut self,
        work: impl FnOnce(&LrasppMobileNetV3, Isa, &mut SegmentationWorkspace) -> T + Send,
    ) -> Result<T, BranchFailure> {
        let (model, isa) = (self.setup.model, self.setup.isa);
        #[cfg(test)]
        let inject = std::mem::take(&mut self.panic_next);
        let ws = &mut self.ws;
        let outcome = catch_unwind(AssertUnwindSafe(|| {
            self.setup.pool.install(|| {
                #[cfg(test)]
                if inject {
                    panic!("injected fault");
                }
                work(model, isa, ws)
            })
        }));
        outcome.map_err(|payload| {
            let message = panic_message(payload.as_ref());
            tracing::error!(
                camera = %self.setup.camera,
                "branch panicked: {message}; workspace re-planned, the pair has no labels"
            );
            self.ws = model.workspace(self.setup.height, self.setup.width);
            BranchFailure::Panicked(message)
        })
    }

    fn take_forwarded(&mut self, slot: usize) -> (u64, u64, Result<(), BranchFailure>) {
        match self.forwarded.take() {
            Some((forwarded_slot, start, end, result)) => {
                debug_assert_eq!(forwarded_slot, slot, "jobs alternate Forward, then labels");
                (start, end, result)
            }
            None => unreachable!("the IPC thread sends Forward before the labels of a slot"),
        }
    }
}

impl BranchWorker for Branch<'_> {
    fn camera(&self) -> CameraId {
        self.setup.camera
    }

    fn handle(&mut self, job: BranchJob) -> Option<BranchReport> {
        self.handle_job(job)
    }
}

/// The text of a panic payload (`&str` or `String`; anything else is named as such).
pub fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(text) = payload.downcast_ref::<&str>() {
        (*text).to_owned()
    } else if let Some(text) = payload.downcast_ref::<String>() {
        text.clone()
    } else {
        "a panic without a message".to_owned()
    }
}

/// Pipelined: one branch on its own thread. Builds it from `setup` with `make` (planning and
/// warm-up), reports ready, then serves `jobs` until the IPC thread drops its sender.
pub fn run_branch<S, W: BranchWorker>(
    setup: S,
    make: impl FnOnce(S) -> Result<W, StageWarmUpError>,
    jobs: Receiver<BranchJob>,
    reports: Sender<JoinInput>,
    ready: Sender<Result<&'static str, StageWarmUpError>>,
) {
    let mut branch = match make(setup) {
        Ok(branch) => branch,
        Err(err) => {
            let _ = ready.send(Err(err));
            return;
        }
    };
    if ready.send(Ok(stage_name(branch.camera()))).is_err() {
        return;
    }
    drop(ready);
    for job in jobs {
        if let Some(report) = branch.handle(job)
            && reports.send(JoinInput::Report(report)).is_err()
        {
            return;
        }
    }
}

/// Serial: both branches on this one thread, each with its own pool and workspace. The IPC
/// thread sends every job to the CAM-120 branch and then the same kind of job to the CAM-60
/// branch, so taking one job from each queue in turn runs CAM-120's part of a pair, then
/// CAM-60's, never both at once. Ends when the IPC thread drops its senders.
pub fn run_serial<S, W: BranchWorker>(
    setups: [S; 2],
    make: impl Fn(S) -> Result<W, StageWarmUpError>,
    jobs: [Receiver<BranchJob>; 2],
    reports: Sender<JoinInput>,
    ready: Sender<Result<&'static str, StageWarmUpError>>,
) {
    let mut branches = Vec::with_capacity(2);
    for setup in setups {
        match make(setup) {
            Ok(branch) => {
                if ready.send(Ok(stage_name(branch.camera()))).is_err() {
                    return;
                }
                branches.push(branch);
            }
            Err(err) => {
                let _ = ready.send(Err(err));
                return;
            }
        }
    }
    drop(ready);
    loop {
        for branch in &mut branches {
            let Ok(job) = jobs[branch.camera().index()].recv() else {
                return;
            };
            if let Some(report) = branch.handle(job)
                && reports.send(JoinInput::Report(report)).is_err()
            {
                return;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::borrow::{Lease, LentFrame, LentLabels};
    use crate::engine::weights::WeightFile;
    use crate::handoff::ImagePlacement;

    const WIDTH: usize = 40;
    const HEIGHT: usize = 24;

    fn model() -> LrasppMobileNetV3 {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/lraspp/weights.safetensors"
        );
        LrasppMobileNetV3::from_file(&WeightFile::open(std::path::Path::new(path)).unwrap())
            .unwrap()
    }

    /// Runs `Forward` then `WriteLabels` of one pair through `branch`: its report and the
    /// labels it wrote over `fill`.
    fn serve_pair(branch: &mut Branch<'_>, image: &[u8], fill: u8) -> (BranchReport, Vec<u8>) {
        let (frame_lent, frame) = LentFrame::new(Box::<[u8]>::from(image), Lease::new());
        let placement = ImagePlacement {
            format: semshare_proto::PixelFormat::Rgb8,
            byte_range: 0..image.len(),
            row_stride: 3 * WIDTH,
            width: WIDTH,
            height: HEIGHT,
        };
        let forward = BranchJob::Forward {
            slot: 1,
            frame,
            images: [placement.clone(), placement],
        };
        assert!(branch.handle(forward).is_none());
        let (labels_lent, labels) =
            LentLabels::new(vec![fill; WIDTH * HEIGHT].into_boxed_slice(), Lease::new());
        let report = branch
            .handle(BranchJob::WriteLabels { slot: 1, labels })
            .expect("labels finish a pair");
        assert!(frame_lent.take_back().is_ok(), "the branch kept the frame");
        let (labels, _) = labels_lent.take_back().expect("the branch kept the labels");
        (report, labels.into_vec())
    }

    #[test]
    fn a_panicking_pass_fails_its_pair_and_the_next_pair_gets_the_same_labels_as_before() {
        let model = model();
        let mut branch = Branch::new(BranchSetup {
            camera: CameraId::Cam60,
            model: &model,
            isa: Isa::from_env().unwrap(),
            pool: super::super::pools::engine_pool("test", "test", 1, 0, &[]).unwrap(),
            width: WIDTH,
            height: HEIGHT,
        })
        .unwrap();
        let image: Vec<u8> = (0..3 * WIDTH * HEIGHT)
            .map(|i| (i * 37 % 251) as u8)
            .collect();
        let (report, before) = serve_pair(&mut branch, &image, 0);
        assert!(report.result.is_ok());

        branch.panic_next = true;
        let (report, _) = serve_pair(&mut branch, &image, 0);
        assert!(
            matches!(&report.result, Err(BranchFailure::Panicked(message)) if message == "injected fault"),
            "{:?}",
            report.result
        );

        let (report, after) = serve_pair(&mut branch, &image, 0xFF);
        assert!(report.result.is_ok(), "{:?}", report.result);
        assert_eq!(before, after);
    }
}
