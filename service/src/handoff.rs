//! What the IPC thread and the pipeline threads hand each other: the leaf module that
//! [`crate::ipc`] and [`crate::pipeline`] both import, and that imports neither.
//!
//! - The messages: [`BranchJob`] (IPC → branch), [`JoinInput`] (branch or IPC → join),
//!   [`PairDone`] (join → IPC), drawn in [`crate::pipeline`]'s module documentation. They carry
//!   [`crate::borrow`]'s handles to the samples that the IPC thread owns.
//! - [`Shutdown`] (a stop request), [`ReloadRequest`] (reload the weights) and
//!   [`PipelineAlarm`] (a pipeline thread panicked), which every thread of the daemon reads.
//!
//! The waker that tells the IPC thread's wait set a [`PairDone`] is queued is iceoryx2 code,
//! and lives in [`crate::ipc`] ([`crate::ipc::PairWaker`]).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use semshare_proto::{CameraId, InferenceMode, PixelFormat, ValidatedImage};

use crate::borrow::{FrameBytes, LabelBuffer};
use crate::engine::ImageViewError;
use crate::model::dual::{Cam60Workspace, Cam120Workspace};
use crate::model::lraspp::SegmentError;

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

/// A request to reload the weights (`SIGHUP`, or `semshare reload` over the control service):
/// set by the signal handler, taken by the IPC thread.
#[derive(Clone, Debug, Default)]
pub struct ReloadRequest(Arc<AtomicBool>);

impl ReloadRequest {
    /// A handle nobody has requested yet.
    pub fn new() -> ReloadRequest {
        ReloadRequest::default()
    }

    /// Asks the daemon to reload its weights.
    pub fn request(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    /// Whether a reload was requested since the last call (clears the request).
    pub fn take(&self) -> bool {
        self.0.swap(false, Ordering::SeqCst)
    }

    /// The flag itself, for a signal handler to set.
    pub fn flag(&self) -> Arc<AtomicBool> {
        Arc::clone(&self.0)
    }
}

/// The stage threads of one model, as the IPC thread feeds them: the branches' job queues,
/// the join's labels queue (dual models) and what every label map of the model carries.
/// Dropping it ends those threads once they finished the pairs they hold.
#[derive(Debug)]
pub struct ModelStages {
    /// Jobs for the CAM-120 and CAM-60 branches.
    pub jobs: [crossbeam_channel::Sender<BranchJob>; 2],
    /// Dual models: the join stage, which gets the label buffers (it writes both maps);
    /// `None` for a plain segmentation file, whose branches get them.
    pub labels_to_join: Option<crossbeam_channel::Sender<JoinInput>>,
    /// The `model_id` of every label map the stages make.
    pub model_id: u64,
    /// Their mode.
    pub mode: InferenceMode,
}

/// How a reload ended.
#[derive(Debug)]
pub enum ReloadOutcome {
    /// The new model's stages are warm: swap them in between two pairs.
    Swap(ModelStages),
    /// The file holds the model serving now (the same `model_id`): nothing to swap.
    Unchanged,
}

/// Loads the weights named in the config beside the serving model, off the IPC thread.
pub trait ModelReloader: Sync {
    /// Starts a reload; its outcome, or why the file does not replace `serving` (it does not
    /// load, or its mode, kind, class table or sizes do not fit), arrives on the receiver.
    fn begin(
        &self,
        serving: &ModelStages,
    ) -> crossbeam_channel::Receiver<Result<ReloadOutcome, String>>;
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

/// Work for one branch thread. With a plain segmentation file the jobs of a branch alternate
/// `Forward`, then `WriteLabels` or `Discard`, for the same slot; with a dual-camera model a
/// branch only gets `Forward` (the join stage writes the labels).
#[derive(Debug)]
pub enum BranchJob {
    /// Run the branch's network on the pair in `slot`.
    Forward {
        /// In-flight slot of the pair.
        slot: usize,
        /// The pair's payload.
        frame: FrameBytes,
        /// Both cameras' images in it, in [`CameraId`] order (the CAM-60 branch of a dual
        /// model reads the CAM-120 image too).
        images: [ImagePlacement; 2],
    },
    /// Write the labels of the last `Forward` into the loaned sample (plain segmentation files).
    WriteLabels {
        /// In-flight slot of the pair.
        slot: usize,
        /// The loaned label sample's payload.
        labels: LabelBuffer,
    },
    /// No label sample could be loaned: report the pair done without labels (plain
    /// segmentation files).
    Discard {
        /// In-flight slot of the pair.
        slot: usize,
    },
}

/// Why a camera's map of a pair was not written.
#[derive(Debug)]
pub enum BranchFailure {
    /// The image does not fit its bytes (ruled out by validation).
    Image(ImageViewError),
    /// The engine refused the image or the label buffer.
    Segment(SegmentError),
    /// The IPC thread could not loan a label sample.
    Discarded,
    /// The network call panicked (an engine bug); the branch planned a fresh workspace.
    Panicked(String),
    /// The other camera's branch failed, so the pair could not be joined.
    OtherBranchFailed(CameraId),
    /// The join stage panicked (an engine bug); it planned a fresh workspace.
    JoinPanicked(String),
}

impl std::fmt::Display for BranchFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            BranchFailure::Image(err) => write!(f, "{err}"),
            BranchFailure::Segment(err) => write!(f, "{err}"),
            BranchFailure::Discarded => f.write_str("no label sample"),
            BranchFailure::Panicked(message) => write!(f, "the branch panicked: {message}"),
            BranchFailure::OtherBranchFailed(camera) => {
                write!(f, "the {camera} branch failed, so the pair was not joined")
            }
            BranchFailure::JoinPanicked(message) => {
                write!(f, "the join stage panicked: {message}")
            }
        }
    }
}

/// A dual-camera branch's workspace, travelling with its report to the join stage and back to
/// its branch once the join has read it.
#[derive(Debug)]
pub enum BranchWorkspace {
    /// The CAM-120 branch's.
    Cam120(Box<Cam120Workspace>),
    /// The CAM-60 branch's.
    Cam60(Box<Cam60Workspace>),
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
    /// Whether the branch's part succeeded (for plain segmentation files: the labels were
    /// written; for dual models: the branch's network ran).
    pub result: Result<(), BranchFailure>,
    /// Dual models: the workspace holding the branch's results, for the join stage (`None`
    /// for plain segmentation files, and in a [`PairDone`]: the join stage returned it).
    pub workspace: Option<BranchWorkspace>,
}

/// What the join stage receives: branch reports, and (dual models) the pair's label buffers.
#[derive(Debug)]
pub enum JoinInput {
    /// A branch finished its part of a pair.
    Report(BranchReport),
    /// The loaned label samples of the pair in `slot`, in [`CameraId`] order, for the join
    /// stage to write (dual models).
    Labels {
        /// In-flight slot of the pair.
        slot: usize,
        /// The loaned samples' payloads.
        labels: [LabelBuffer; 2],
    },
    /// No label samples could be loaned for the pair in `slot` (dual models).
    Discard {
        /// In-flight slot of the pair.
        slot: usize,
    },
}

/// The join stage finished a pair: both branches' reports, in [`CameraId`] order.
#[derive(Debug)]
pub struct PairDone {
    /// In-flight slot of the pair.
    pub slot: usize,
    /// The branches' reports, each `result` saying whether its camera's labels were written.
    pub reports: [BranchReport; 2],
    /// `CLOCK_MONOTONIC` ns when sharing and fusion were done (dual models; `None` for plain
    /// segmentation files, whose join shares nothing).
    pub join_end_ns: Option<u64>,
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
