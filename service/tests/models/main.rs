//! The models against PyTorch on golden fixtures made by `train/` (LR-ASPP, PWC-Net, the
//! feature fusion, the semantics sharing module, the dual-camera assemblies), and the
//! `semshared infer` command end to end. One test binary, each former test file a module, so
//! that the engine links once (`no_alloc.rs` stays apart: it installs its own global allocator).

#[path = "../dual_support/mod.rs"]
mod dual_support;

mod dual_parity;
mod fusion_parity;
mod infer_cli;
mod infer_dual_cli;
mod infer_flow_cli;
mod parity;
mod pwcnet_parity;
mod sharing_parity;
