//! A branch of a dual-camera model: [`DualModel::forward_cam120`] or
//! [`DualModel::forward_cam60`] on one pair at a time, each into a workspace box taken from the
//! branch's channel of free ones. The box travels to the join stage inside the report and comes
//! back through the same channel once the join has read it, so a branch never writes a
//! workspace the join is reading, and nothing is allocated or copied per pair.

use std::panic::{AssertUnwindSafe, catch_unwind};

use crossbeam_channel::{Receiver, Sender};
use semshare_proto::{CameraId, PixelFormat, monotonic_now_ns};

use super::StageWarmUpError;
use super::branch::{BranchWorker, panic_message, stage_name};
use super::pools::EnginePool;
use crate::engine::{CameraImage, ImageViewError, Isa};
use crate::handoff::{BranchFailure, BranchJob, BranchReport, BranchWorkspace, ImagePlacement};
use crate::model::dual::DualModel;
use crate::model::rig::RigGeometry;

/// What a dual-model branch runs.
#[derive(Debug)]
pub struct DualBranchSetup<'a> {
    /// Which camera.
    pub camera: CameraId,
    /// The model (shared, read-only).
    pub model: &'a DualModel,
    /// The kernel path.
    pub isa: Isa,
    /// The pool the branch's kernels run on.
    pub pool: EnginePool,
    /// The rig the CAM-60 workspace plans stage I for.
    pub geometry: &'a RigGeometry,
    /// `(width, height)` of each camera's images, in [`CameraId`] order.
    pub sizes: [(u32, u32); 2],
    /// How many workspaces circulate between this branch and the join stage.
    pub workspaces: usize,
    /// Where the branch puts its fresh workspaces; the join stage holds the other senders and
    /// returns them here. The branch drops this one once they are in, so it sees the join
    /// stage gone instead of waiting forever.
    pub free_tx: Sender<BranchWorkspace>,
    /// Where the branch takes a free workspace for each pair.
    pub free_rx: Receiver<BranchWorkspace>,
}

/// What a [`DualBranch`] keeps of its setup.
#[derive(Debug)]
struct Plan<'a> {
    camera: CameraId,
    model: &'a DualModel,
    isa: Isa,
    geometry: &'a RigGeometry,
    sizes: [(u32, u32); 2],
    workspaces: usize,
    free: Receiver<BranchWorkspace>,
}

/// One camera's part of a dual model, serving [`BranchJob::Forward`]s.
pub struct DualBranch<'a> {
    setup: Plan<'a>,
    pool: EnginePool,
}

impl std::fmt::Debug for DualBranch<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DualBranch")
            .field("camera", &self.setup.camera)
            .field("threads", &self.pool.current_num_threads())
            .field("workspaces", &self.setup.workspaces)
            .finish_non_exhaustive()
    }
}

impl<'a> DualBranch<'a> {
    /// Builds the pool, plans `setup.workspaces` workspaces, runs one warm-up pass on black
    /// images into each (touching their pages) and puts them into the free channel.
    pub fn new(setup: DualBranchSetup<'a>) -> Result<DualBranch<'a>, StageWarmUpError> {
        let DualBranchSetup {
            camera,
            model,
            isa,
            pool,
            geometry,
            sizes,
            workspaces,
            free_tx,
            free_rx,
        } = setup;
        let stage = stage_name(camera);
        let branch = DualBranch {
            setup: Plan {
                camera,
                model,
                isa,
                geometry,
                sizes,
                workspaces,
                free: free_rx,
            },
            pool,
        };
        let black = CameraId::ALL.map(|camera| {
            let (width, height) = branch.setup.sizes[camera.index()];
            vec![0u8; 3 * width as usize * height as usize]
        });
        let [image120, image60] = [CameraId::Cam120, CameraId::Cam60].map(|camera| {
            let (width, height) = branch.setup.sizes[camera.index()];
            let (width, height) = (width as usize, height as usize);
            CameraImage::new(
                PixelFormat::Rgb8,
                &black[camera.index()],
                width,
                height,
                3 * width,
            )
            .expect("a packed black image fits its bytes")
        });
        for _ in 0..branch.setup.workspaces {
            let mut workspace = branch.plan()?;
            let warm_up = catch_unwind(AssertUnwindSafe(|| {
                branch.pool.install(|| {
                    branch.run(&image120, &image60, &mut workspace);
                })
            }));
            if let Err(payload) = warm_up {
                return Err(StageWarmUpError::WarmUpPanicked {
                    stage,
                    message: panic_message(payload.as_ref()),
                });
            }
            free_tx
                .try_send(workspace)
                .expect("the free channel holds every workspace of its branch");
        }
        Ok(branch)
    }

    /// A fresh workspace for this branch's camera.
    fn plan(&self) -> Result<BranchWorkspace, StageWarmUpError> {
        let [size120, size60] = self.setup.sizes;
        let model = self.setup.model;
        Ok(match self.setup.camera {
            CameraId::Cam120 => BranchWorkspace::Cam120(Box::new(model.cam120_workspace(size120))),
            CameraId::Cam60 => BranchWorkspace::Cam60(Box::new(
                model
                    .cam60_workspace(self.setup.geometry, size120, size60)
                    .map_err(|source| StageWarmUpError::Geometry {
                        stage: stage_name(CameraId::Cam60),
                        source,
                    })?,
            )),
        })
    }

    /// This branch's network on the pair, inside the installed pool.
    ///
    /// # Panics
    /// If the workspace belongs to the other camera (the channels keep them apart) or an
    /// image's size is not the rig's (ruled out by validation).
    fn run(
        &self,
        cam120: &CameraImage<'_>,
        cam60: &CameraImage<'_>,
        workspace: &mut BranchWorkspace,
    ) {
        let (model, isa) = (self.setup.model, self.setup.isa);
        match workspace {
            BranchWorkspace::Cam120(ws) => model.forward_cam120(isa, cam120, ws),
            BranchWorkspace::Cam60(ws) => model.forward_cam60(isa, cam120, cam60, ws),
        }
    }

    fn forward(
        &mut self,
        slot: usize,
        frame: &[u8],
        images: &[ImagePlacement; 2],
    ) -> Option<BranchReport> {
        let camera = self.setup.camera;
        // Waiting here is waiting for the join stage to hand a workspace back: at most
        // `workspaces` pairs are between this branch and the end of their join.
        let Ok(mut workspace) = self.setup.free.recv() else {
            tracing::error!(%camera, "the join stage is gone; no workspace comes back");
            return None;
        };
        let inference_start_ns = monotonic_now_ns();
        let view = |placement: &ImagePlacement| -> Result<CameraImage<'_>, ImageViewError> {
            CameraImage::new(
                placement.format,
                &frame[placement.byte_range.clone()],
                placement.width,
                placement.height,
                placement.row_stride,
            )
        };
        let result = match (view(&images[0]), view(&images[1])) {
            (Ok(cam120), Ok(cam60)) => {
                let outcome = catch_unwind(AssertUnwindSafe(|| {
                    self.pool
                        .install(|| self.run(&cam120, &cam60, &mut workspace))
                }));
                outcome.map_err(|payload| {
                    let message = panic_message(payload.as_ref());
                    tracing::error!(
                        %camera,
                        "branch panicked: {message}; workspace re-planned, the pair has no labels"
                    );
                    match self.plan() {
                        Ok(fresh) => workspace = fresh,
                        Err(err) => tracing::error!(%camera, "cannot re-plan: {err}"),
                    }
                    BranchFailure::Panicked(message)
                })
            }
            (Err(err), _) | (_, Err(err)) => Err(BranchFailure::Image(err)),
        };
        Some(BranchReport {
            slot,
            camera,
            inference_start_ns,
            branch_end_ns: monotonic_now_ns(),
            result,
            workspace: Some(workspace),
        })
    }
}

impl BranchWorker for DualBranch<'_> {
    fn camera(&self) -> CameraId {
        self.setup.camera
    }

    fn handle(&mut self, job: BranchJob) -> Option<BranchReport> {
        match job {
            BranchJob::Forward {
                slot,
                frame,
                images,
            } => self.forward(slot, frame.bytes(), &images),
            BranchJob::WriteLabels { slot, .. } | BranchJob::Discard { slot } => {
                tracing::error!(
                    camera = %self.setup.camera,
                    slot,
                    "a dual-model branch got a labels job; the join stage writes the labels"
                );
                None
            }
        }
    }
}
