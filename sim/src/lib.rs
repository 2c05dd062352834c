//! A synthetic dual-camera rig: procedural driving scenes ray cast into CAM-120 and CAM-60, with
//! exact per-pixel labels, depth, and the ground truth of the semantics sharing module's map
//! (the flow from CAM-60 to the homography-warped CAM-120 image, the reverse map, occlusion).
//!
//! A [`scene::Scene`] is a function of its seed; [`scene::Scene::world_at`] places its actors at
//! a time, [`render::RigViews::mounted`] puts the [`rig::Rig`] on the ego vehicle and
//! [`render::render_pair`] renders both cameras. [`export::export`] writes samples to disk.

pub mod bvh;
pub mod export;
pub mod formats;
pub mod geometry;
pub mod objects;
pub mod random;
pub mod render;
pub mod rig;
pub mod scene;
pub mod texture;
pub mod world;

pub use export::{ExportSettings, Manifest, SimExportError, export, scene_seed};
pub use render::{PairRender, RigViews, render_pair, render_pair_into};
pub use rig::{Intrinsics, Rig};
pub use scene::{EgoPose, FRAME_RATE, Scene};
pub use world::{CLASS_NAMES, Class, PALETTE};
