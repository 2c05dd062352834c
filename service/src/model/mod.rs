//! Models built from engine layers, loaded from PyTorch state dicts with the same key names.
//!
//! - [`layers`]: convolution + folded batch norm + activation, squeeze-excitation.
//! - [`mobilenet_v3`]: torchvision's dilated MobileNetV3-large feature extractor.
//! - [`lraspp`]: the LR-ASPP segmentation head and the whole `lraspp_mobilenet_v3_large`.
//! - [`pwcnet`]: PWC-Net optical flow with NVlabs' weight names.
//! - [`rig`]: camera intrinsics, the rotation between the cameras, stage I's homography.
//! - [`sharing`]: the maps between the views (homography + flow) and the feature warp.
//! - [`fusion`]: the three feature fusion modules.
//! - [`dual`]: the dual-camera model that puts them together.
//! - [`served`]: which of the two a weights file holds, checked against the class table.

pub mod dual;
pub mod fusion;
pub mod layers;
pub mod lraspp;
pub mod mobilenet_v3;
pub mod pwcnet;
pub mod rig;
pub mod served;
pub mod sharing;
pub mod tightly;

pub use lraspp::{LrasppMobileNetV3, SegmentationWorkspace};
pub use mobilenet_v3::{BackboneStage, MobileNetV3Large};
pub use pwcnet::{PwcConfig, PwcNet};
pub use served::{DUAL_MODE_KEY, ServedModel, ServedModelLoadError};

use crate::engine::weights::WeightLoadError;

/// Why a model could not be built from a weight file.
#[derive(Debug, thiserror::Error)]
pub enum ModelLoadError {
    /// A tensor is missing, mis-shaped, of the wrong type, or left over.
    #[error(transparent)]
    Weights(#[from] WeightLoadError),
    /// The weights describe a different architecture than requested.
    #[error("{0}")]
    Architecture(String),
}
