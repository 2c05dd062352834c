//! semshare's inference service: the NHWC `f32` engine, the segmentation network and the
//! `semshared` daemon built on them.
//!
//! - [`engine`]: tensors, CPU kernels with runtime dispatch, safetensors weight loading.
//! - [`model`]: torchvision's LR-ASPP MobileNetV3-large, loaded from its own state dict.
//! - [`image`]: PNG input/output for the offline tools.

pub mod engine;
pub mod image;
pub mod model;
