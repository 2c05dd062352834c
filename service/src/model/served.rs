//! Which network a weights file holds: the one place that decides it, for the daemon, its
//! reload, `semshared infer` and `semshared eval`.
//!
//! A dual-camera model file names its mode in its `semshare.mode` metadata; any other file is
//! torchvision's plain `lraspp_mobilenet_v3_large` state dict, which the daemon serves as the
//! per-branch baseline. Either must have the classes of the label maps' class table.

use semshare_proto::{CLASS_TABLE_ID, CLASSES, InferenceMode};

use crate::engine::weights::WeightFile;

use super::ModelLoadError;
use super::dual::{DualMode, DualModel, DualModelLoadError};
use super::lraspp::LrasppMobileNetV3;

/// The metadata key that makes a weights file a dual-camera model file (its value: the mode).
pub const DUAL_MODE_KEY: &str = "semshare.mode";

/// The network a weights file holds.
#[derive(Debug)]
pub enum ServedModel {
    /// torchvision's `lraspp_mobilenet_v3_large` state dict: the per-branch baseline.
    Segmentation(Box<LrasppMobileNetV3>),
    /// A dual-camera model (any mode; its baseline too).
    Dual(Box<DualModel>),
}

/// A weights file holds no network this build serves.
#[derive(Debug, thiserror::Error)]
pub enum ServedModelLoadError {
    /// The weights do not build the segmentation network.
    #[error("cannot load the segmentation network: {0}")]
    Segmentation(#[from] ModelLoadError),
    /// The weights are a dual-camera model file that does not describe a model this build
    /// runs (the error names the metadata key or tensor).
    #[error("cannot load the dual-camera model: {0}")]
    Dual(#[from] DualModelLoadError),
    /// The weights' class count is not that of the label maps' class table.
    #[error(
        "{path}: `{key}` gives {classes} classes, but label maps carry class table \
         {CLASS_TABLE_ID} of {} classes",
        CLASSES.len()
    )]
    ClassTable {
        /// The weights file.
        path: String,
        /// The metadata key or tensor that fixes the class count.
        key: &'static str,
        /// Classes the weights have.
        classes: usize,
    },
}

impl ServedModel {
    /// Whether `file` is a dual-camera model file (it has [`DUAL_MODE_KEY`] metadata).
    pub fn is_dual_file(file: &WeightFile) -> bool {
        file.metadata().contains_key(DUAL_MODE_KEY)
    }

    /// Loads `file` as a dual-camera model when [`is_dual_file`](Self::is_dual_file), else as a
    /// segmentation network; refuses a class count other than the label class table's.
    pub fn from_file(file: &WeightFile) -> Result<ServedModel, ServedModelLoadError> {
        let (model, key) = if Self::is_dual_file(file) {
            let model = ServedModel::Dual(Box::new(DualModel::from_file(file)?));
            (model, "semshare.classes")
        } else {
            let model = ServedModel::Segmentation(Box::new(LrasppMobileNetV3::from_file(file)?));
            (model, "classifier.low_classifier.weight")
        };
        let classes = model.num_classes();
        if classes != CLASSES.len() {
            return Err(ServedModelLoadError::ClassTable {
                path: file.path().display().to_string(),
                key,
                classes,
            });
        }
        Ok(model)
    }

    /// Number of classes.
    pub fn num_classes(&self) -> usize {
        match self {
            ServedModel::Segmentation(model) => model.num_classes(),
            ServedModel::Dual(model) => model.num_classes(),
        }
    }

    /// The mode its label maps carry.
    pub fn mode(&self) -> InferenceMode {
        match self {
            ServedModel::Segmentation(_) => InferenceMode::Baseline,
            ServedModel::Dual(model) => match model.mode() {
                DualMode::Baseline => InferenceMode::Baseline,
                DualMode::Loosely => InferenceMode::LooselyCoupled,
                DualMode::Tightly => InferenceMode::TightlyCoupled,
            },
        }
    }

    /// Where the mode comes from, for error messages.
    pub fn mode_source(&self) -> &'static str {
        match self {
            ServedModel::Segmentation(_) => "a plain segmentation file: the per-branch baseline",
            ServedModel::Dual(_) => "its `semshare.mode` metadata",
        }
    }
}
