//! The dual-camera scene parser: the segmentation network on CAM-120, the light CNN on CAM-60,
//! the semantics sharing module between them and a feature fusion module per branch.
//!
//! One safetensors file holds a whole model under prefixes (`seg.`, `ffm60.`, `ffm120.`; later
//! `flow.` and `light.`), and its metadata names the architecture (`semshare.mode`,
//! `semshare.ffm60`, `semshare.ffm120`, `semshare.flow`, `semshare.classes`);
//! `train/semshare_train/dual.py` is the PyTorch reference with the same names.
//!
//! Loosely coupled pass (each camera at its own size):
//! 1. CAM-120: `logits120 = seg(cam120)` at 1/8.
//! 2. CAM-60: the light CNN is the same backbone's `features[0..=6]` (1/8, 40 channels).
//! 3. `shared60 = warp(logits120, m60→120)`, `logits60 = ffm60(light60, shared60)`;
//!    `shared120 = warp(logits60, m120→60)`, `fused120 = ffm120(logits120, shared120)`, and
//!    CAM-120 keeps `logits120` outside the overlap (see [`crate::model::sharing`] for the maps).
//! 4. Labels: bilinear upsample + argmax of each camera's logits, into any `u8` buffer.

use std::collections::BTreeMap;
use std::fmt;

use crate::engine::CameraImage;
use crate::engine::Isa;
use crate::engine::kernels::resize::upsample_argmax;
use crate::engine::tensor::Shape;
use crate::engine::weights::{WeightFile, WeightLoadError};
use crate::model::fusion::{FeatureFusion, FfmKind, FusionWorkspace};
use crate::model::lraspp::{LrasppMobileNetV3, SegmentationWorkspace};
use crate::model::mobilenet_v3::BackboneWorkspace;
use crate::model::rig::{RigGeometry, RigGeometryError, StageOneHomography};
use crate::model::sharing::{Correspondence, map_60_to_120, map_120_to_60, warp_features};

/// The backbone feature module that ends the light CNN (the last block at 1/8, 40 channels).
pub const LIGHT_LAST_FEATURE: usize = 6;
/// Channels of the light CNN's output.
pub const LIGHT_CHANNELS: usize = 40;

/// How the two branches share semantics.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DualMode {
    /// The segmentation network on each camera, nothing shared.
    Baseline,
    /// A complete flow network after the homography; the light CNN is the backbone to 1/8.
    Loosely,
    /// The flow network reuses the segmentation features.
    Tightly,
}

impl DualMode {
    /// The metadata / config name.
    pub const fn name(self) -> &'static str {
        match self {
            DualMode::Baseline => "baseline",
            DualMode::Loosely => "loosely",
            DualMode::Tightly => "tightly",
        }
    }
}

impl fmt::Display for DualMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// What corrects the homography's parallax.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FlowKind {
    /// Nothing: stage I alone (the paper's "P.T. only" ablation).
    None,
}

/// A dual model file does not describe a model this build can run.
#[derive(Debug, thiserror::Error)]
pub enum DualModelLoadError {
    /// A metadata entry is missing or has a value this build does not know.
    #[error("{path}: metadata `{key}`: {reason}")]
    Metadata {
        /// The weights file.
        path: String,
        /// The metadata key.
        key: String,
        /// What is wrong.
        reason: String,
    },
    /// A tensor is missing, mis-shaped, non-finite or unused.
    #[error(transparent)]
    Weights(#[from] WeightLoadError),
}

/// A loaded dual-camera model.
#[derive(Debug)]
pub struct DualModel {
    mode: DualMode,
    flow: FlowKind,
    seg: LrasppMobileNetV3,
    ffm60: FeatureFusion,
    ffm120: FeatureFusion,
}

fn metadata<'m>(
    file: &WeightFile,
    meta: &'m BTreeMap<String, String>,
    key: &str,
) -> Result<&'m str, DualModelLoadError> {
    meta.get(key)
        .map(String::as_str)
        .ok_or_else(|| DualModelLoadError::Metadata {
            path: file.path().display().to_string(),
            key: key.to_owned(),
            reason: "missing".into(),
        })
}

impl DualModel {
    /// Reads the architecture from `file`'s metadata and loads every part; every tensor in
    /// the file must be used.
    pub fn from_file(file: &WeightFile) -> Result<DualModel, DualModelLoadError> {
        let meta = file.metadata();
        let bad = |key: &str, reason: String| DualModelLoadError::Metadata {
            path: file.path().display().to_string(),
            key: key.to_owned(),
            reason,
        };
        let mode = match metadata(file, &meta, "semshare.mode")? {
            "loosely" => DualMode::Loosely,
            other @ ("baseline" | "tightly") => {
                return Err(bad(
                    "semshare.mode",
                    format!("{other:?} dual files are not supported yet (only \"loosely\")"),
                ));
            }
            other => {
                return Err(bad(
                    "semshare.mode",
                    format!("{other:?} is not \"baseline\", \"loosely\" or \"tightly\""),
                ));
            }
        };
        let flow = match metadata(file, &meta, "semshare.flow")? {
            "none" => FlowKind::None,
            other => {
                return Err(bad(
                    "semshare.flow",
                    format!("{other:?}: only \"none\" (stage I alone) is supported yet"),
                ));
            }
        };
        let classes: usize = metadata(file, &meta, "semshare.classes")?
            .parse()
            .ok()
            .filter(|n| (1..=256).contains(n))
            .ok_or_else(|| bad("semshare.classes", "must be an integer in 1..=256".into()))?;
        let kind = |key: &str| -> Result<FfmKind, DualModelLoadError> {
            metadata(file, &meta, key)?
                .parse()
                .map_err(|err: crate::model::fusion::UnknownFfmKind| bad(key, err.to_string()))
        };
        let (kind60, kind120) = (kind("semshare.ffm60")?, kind("semshare.ffm120")?);
        let root = file.root();
        let seg = LrasppMobileNetV3::load(&root.pp("seg"), classes)?;
        let ffm60 = FeatureFusion::load(&root.pp("ffm60"), kind60, LIGHT_CHANNELS, classes)?;
        let ffm120 = FeatureFusion::load(&root.pp("ffm120"), kind120, classes, classes)?;
        file.check_all_used()?;
        Ok(DualModel {
            mode,
            flow,
            seg,
            ffm60,
            ffm120,
        })
    }

    /// The sharing structure.
    pub fn mode(&self) -> DualMode {
        self.mode
    }

    /// What corrects the homography.
    pub fn flow(&self) -> FlowKind {
        self.flow
    }

    /// Number of classes.
    pub fn num_classes(&self) -> usize {
        self.seg.num_classes()
    }

    /// The fusion modules' types, CAM-60 then CAM-120.
    pub fn ffm_kinds(&self) -> (FfmKind, FfmKind) {
        (self.ffm60.kind(), self.ffm120.kind())
    }

    /// Plans every buffer and the sharing maps' homography for CAM-120 images of `size120` and
    /// CAM-60 images of `size60` (each `(width, height)`) on `rig`.
    pub fn workspace(
        &self,
        rig: &RigGeometry,
        size120: (u32, u32),
        size60: (u32, u32),
    ) -> Result<DualWorkspace, RigGeometryError> {
        let stage_one = rig.homography_120_to_60(size120, size60)?;
        let seg120 = self.seg.workspace(size120.1 as usize, size120.0 as usize);
        let light60 = self
            .seg
            .backbone()
            .workspace(size60.1 as usize, size60.0 as usize)
            .expect("every layer is padded, so any non-empty input has outputs");
        let (_, logits120_shape) = seg120.logits();
        let (_, light_shape) = light60.feature(LIGHT_LAST_FEATURE);
        let classes = self.num_classes();
        let logits60_shape = light_shape.with_channels(classes);
        Ok(DualWorkspace {
            stage_one,
            map60: Correspondence::new(light_shape.h, light_shape.w),
            map120: Correspondence::new(logits120_shape.h, logits120_shape.w),
            shared60: vec![0.0; logits60_shape.len()],
            logits60: vec![0.0; logits60_shape.len()],
            shared120: vec![0.0; logits120_shape.len()],
            logits120: vec![0.0; logits120_shape.len()],
            ffm60: self.ffm60.workspace(light_shape.h, light_shape.w),
            ffm120: self.ffm120.workspace(logits120_shape.h, logits120_shape.w),
            logits60_shape,
            logits120_shape,
            seg120,
            light60,
        })
    }

    /// Runs the whole pair; the logits stay in `ws`.
    ///
    /// # Panics
    /// If an image's size is not the one `ws` was planned for.
    pub fn forward<'a, 'b>(
        &self,
        isa: Isa,
        cam120: impl Into<CameraImage<'a>>,
        cam60: impl Into<CameraImage<'b>>,
        ws: &mut DualWorkspace,
    ) {
        let _span = tracing::trace_span!("dual_model", mode = self.mode.name()).entered();
        self.seg
            .forward(isa, cam120, &mut ws.seg120)
            .expect("the workspace was planned for this CAM-120 size");
        self.forward_cam60_light(isa, &cam60.into(), ws);
        self.join(isa, ws);
    }

    /// The CAM-60 branch's own work: the light CNN.
    pub fn forward_cam60_light(&self, isa: Isa, cam60: &CameraImage<'_>, ws: &mut DualWorkspace) {
        let _span = tracing::trace_span!("light_cnn").entered();
        self.seg
            .backbone()
            .forward_until(isa, cam60, &mut ws.light60, LIGHT_LAST_FEATURE);
    }

    /// The sharing module and both fusion modules, after both branches ran.
    pub fn join(&self, isa: Isa, ws: &mut DualWorkspace) {
        let _span = tracing::trace_span!("sharing_and_fusion").entered();
        let (logits120, logits120_shape) = ws.seg120.logits();
        let grid120 = (logits120_shape.h, logits120_shape.w);
        let grid60 = (ws.logits60_shape.h, ws.logits60_shape.w);
        map_60_to_120(&ws.stage_one, None, grid120, &mut ws.map60);
        warp_features(logits120, logits120_shape, &ws.map60, &mut ws.shared60);
        let (light, _) = ws.light60.feature(LIGHT_LAST_FEATURE);
        self.ffm60
            .forward(isa, light, &ws.shared60, &mut ws.ffm60, &mut ws.logits60);
        map_120_to_60(&ws.stage_one, None, grid60, &mut ws.map120);
        warp_features(
            &ws.logits60,
            ws.logits60_shape,
            &ws.map120,
            &mut ws.shared120,
        );
        self.ffm120.forward(
            isa,
            logits120,
            &ws.shared120,
            &mut ws.ffm120,
            &mut ws.logits120,
        );
        let classes = logits120_shape.c;
        for (k, valid) in ws.map120.valid.iter().enumerate() {
            if !valid {
                let own = &logits120[k * classes..(k + 1) * classes];
                ws.logits120[k * classes..(k + 1) * classes].copy_from_slice(own);
            }
        }
    }

    /// Writes both label maps of the last pass (bilinear upsample + argmax) into `labels120`
    /// and `labels60`, rows `stride120` / `stride60` bytes apart.
    ///
    /// # Panics
    /// If a buffer is shorter than its image.
    pub fn write_labels(
        &self,
        isa: Isa,
        ws: &DualWorkspace,
        labels120: &mut [u8],
        stride120: usize,
        labels60: &mut [u8],
        stride60: usize,
    ) {
        let (w120, h120) = ws.stage_one.size120;
        let (w60, h60) = ws.stage_one.size60;
        let _span = tracing::trace_span!("upsample_argmax").entered();
        upsample_argmax(
            isa,
            &ws.logits120,
            ws.logits120_shape,
            h120 as usize,
            w120 as usize,
            false,
            labels120,
            stride120,
        );
        upsample_argmax(
            isa,
            &ws.logits60,
            ws.logits60_shape,
            h60 as usize,
            w60 as usize,
            false,
            labels60,
            stride60,
        );
    }
}

/// Buffers and maps for one pair of image sizes, planned by [`DualModel::workspace`].
#[derive(Debug)]
pub struct DualWorkspace {
    stage_one: StageOneHomography,
    seg120: SegmentationWorkspace,
    light60: BackboneWorkspace,
    map60: Correspondence,
    map120: Correspondence,
    shared60: Vec<f32>,
    logits60: Vec<f32>,
    shared120: Vec<f32>,
    logits120: Vec<f32>,
    ffm60: FusionWorkspace,
    ffm120: FusionWorkspace,
    logits60_shape: Shape,
    logits120_shape: Shape,
}

impl DualWorkspace {
    /// CAM-120's fused logits (1/8, NHWC).
    pub fn logits120(&self) -> (&[f32], Shape) {
        (&self.logits120, self.logits120_shape)
    }

    /// CAM-60's logits (1/8, NHWC).
    pub fn logits60(&self) -> (&[f32], Shape) {
        (&self.logits60, self.logits60_shape)
    }

    /// The segmentation network's own CAM-120 logits, before fusion.
    pub fn seg_logits120(&self) -> (&[f32], Shape) {
        self.seg120.logits()
    }

    /// CAM-120's semantics warped into CAM-60's 1/8 grid.
    pub fn shared60(&self) -> &[f32] {
        &self.shared60
    }

    /// CAM-60's logits warped into CAM-120's 1/8 grid (zeros outside the overlap).
    pub fn shared120(&self) -> &[f32] {
        &self.shared120
    }

    /// Which CAM-120 1/8 pixels CAM-60 sees.
    pub fn overlap120(&self) -> &[bool] {
        &self.map120.valid
    }
}
