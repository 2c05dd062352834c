//! The inference engine: NHWC `f32` tensors (batch 1), kernels chosen once from the CPU's
//! features, and safetensors weight loading.

pub mod input;
pub mod isa;
pub mod kernels;
pub mod tensor;
pub mod weights;

pub use input::{CameraImage, ImageViewError, Rgb8Image};
pub use isa::{Isa, IsaLevel};
pub use semshare_image::PixelFormat;
pub use tensor::{Shape, Tensor};
