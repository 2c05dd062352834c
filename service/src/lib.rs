//! semshare's inference service: the NHWC `f32` engine, the segmentation network and the
//! `semshared` daemon built on them.
//!
//! - [`engine`]: tensors, CPU kernels with runtime dispatch, safetensors weight loading.
//! - [`model`]: torchvision's LR-ASPP MobileNetV3-large and PWC-Net, loaded from their own state dicts.
//! - [`image`]: PNG input/output for the offline tools.
//! - [`flo`]: Middlebury `.flo` optical flow files.
//! - [`eval`]: the figures of `semshared eval` (IoU, flow error, unsupervised losses, warps).
//! - [`config`]: the daemon's TOML configuration.
//! - [`ipc`]: the daemon's iceoryx2 node, ports and IPC thread (the only iceoryx2 code).
//! - [`pipeline`]: `semshared serve`: startup, branch threads, join stage, shutdown.

pub mod borrow;
pub mod config;
pub mod cpus;
pub mod engine;
pub mod eval;
pub mod flo;
pub mod handoff;
pub mod image;
pub mod ipc;
pub mod memory;
pub mod metrics;
pub mod model;
pub mod pipeline;
