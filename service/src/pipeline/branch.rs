//! One branch thread: the segmentation network on one camera, with its own workspace and its
//! own rayon pool (the kernels parallelise inside whatever pool is installed).

use crossbeam_channel::{Receiver, Sender};
use semshare_proto::{CameraId, monotonic_now_ns};

use super::{BranchFailure, BranchJob, BranchReport};
use crate::engine::{CameraImage, Isa, Rgb8Image};
use crate::model::LrasppMobileNetV3;
use crate::model::lraspp::SegmentError;

/// A branch could not start.
#[derive(Debug, thiserror::Error)]
pub enum BranchWarmUpError {
    /// Its thread pool could not be built.
    #[error("{camera} branch: cannot start {threads} engine thread(s): {reason}")]
    ThreadPool {
        /// The branch.
        camera: CameraId,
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
    /// Engine threads of this branch's pool.
    pub threads: usize,
    /// The camera's image width.
    pub width: usize,
    /// The camera's image height.
    pub height: usize,
}

/// Plans the workspace, warms up with one pass, reports ready, then serves `jobs` until the
/// IPC thread drops its sender.
pub fn run_branch(
    setup: BranchSetup<'_>,
    jobs: Receiver<BranchJob>,
    reports: Sender<BranchReport>,
    ready: Sender<Result<CameraId, BranchWarmUpError>>,
) {
    let BranchSetup {
        camera,
        model,
        isa,
        threads,
        width,
        height,
    } = setup;
    let pool = match rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(move |i| format!("engine-{camera}-{i}"))
        .build()
    {
        Ok(pool) => pool,
        Err(err) => {
            let _ = ready.send(Err(BranchWarmUpError::ThreadPool {
                camera,
                threads,
                reason: err.to_string(),
            }));
            return;
        }
    };
    let mut ws = model.workspace(height, width);
    {
        let image = vec![0u8; 3 * width * height];
        let mut labels = vec![0u8; width * height];
        let view = Rgb8Image::packed(&image, width, height).expect("a packed image fits");
        if let Err(source) = pool.install(|| model.segment(isa, view, &mut ws, &mut labels, width))
        {
            let _ = ready.send(Err(BranchWarmUpError::WarmUp { camera, source }));
            return;
        }
    }
    if ready.send(Ok(camera)).is_err() {
        return;
    }
    drop(ready);

    // The `Forward` result and start time of the pair whose labels are awaited.
    let mut forwarded: Option<(usize, u64, Result<(), BranchFailure>)> = None;
    for job in jobs {
        match job {
            BranchJob::Forward { slot, frame, image } => {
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
                    pool.install(|| model.forward(isa, view, &mut ws))
                        .map_err(BranchFailure::Segment)
                });
                forwarded = Some((slot, inference_start_ns, result));
            }
            BranchJob::WriteLabels { slot, mut labels } => {
                let (inference_start_ns, result) = take_forwarded(&mut forwarded, slot);
                let result = result.and_then(|()| {
                    pool.install(|| model.write_labels(isa, &ws, labels.bytes_mut(), width))
                        .map_err(BranchFailure::Segment)
                });
                let report = BranchReport {
                    slot,
                    camera,
                    inference_start_ns,
                    result,
                };
                if reports.send(report).is_err() {
                    return;
                }
            }
            BranchJob::Discard { slot } => {
                let (inference_start_ns, _) = take_forwarded(&mut forwarded, slot);
                let report = BranchReport {
                    slot,
                    camera,
                    inference_start_ns,
                    result: Err(BranchFailure::Discarded),
                };
                if reports.send(report).is_err() {
                    return;
                }
            }
        }
    }
}

fn take_forwarded(
    forwarded: &mut Option<(usize, u64, Result<(), BranchFailure>)>,
    slot: usize,
) -> (u64, Result<(), BranchFailure>) {
    match forwarded.take() {
        Some((forwarded_slot, start, result)) => {
            debug_assert_eq!(forwarded_slot, slot, "jobs alternate Forward, then labels");
            (start, result)
        }
        None => unreachable!("the IPC thread sends Forward before the labels of a slot"),
    }
}
