//! CPU kernels on NHWC `f32` data, each with a scalar reference and fast paths chosen by
//! [`Isa`](crate::engine::Isa).
//!
//! Conventions shared by every kernel:
//! - Tensors are batch 1, NHWC, contiguous: element `(y, x, c)` of a `Shape { h, w, c }` is at
//!   `(y · w + x) · C + c`, where `C` is the channel count `shape.c`.
//! - Kernels write into caller-provided buffers and never allocate: the model plans every buffer
//!   once per input size.
//! - Kernels parallelise with rayon inside the current thread pool; the caller decides the thread
//!   count by installing its pool (`ThreadPool::install`).
//! - `reference` submodules hold plain scalar implementations that define what each fast path
//!   must compute; property tests compare them on every supported [`Isa`](crate::engine::Isa).

pub mod activation;
pub mod buffer;
pub mod conv;
pub mod correlation;
pub mod deconv;
pub mod depthwise;
pub mod elementwise;
pub mod gemm;
pub mod pool;
pub mod resize;
pub(crate) mod simd;
pub mod stem;
pub mod warp;
pub(crate) mod winograd;

pub use activation::Activation;
pub use buffer::AlignedBuf;
