//! The dual-camera scene parser: the segmentation network on CAM-120, the light CNN on CAM-60,
//! the semantics sharing module between them and a feature fusion module per branch.
//!
//! One safetensors file holds a whole model under prefixes (`seg.`, `ffm60.`, `ffm120.`, `flow.`,
//! `light.`), and its metadata names the architecture; `train/semshare_train/dual.py` is the
//! PyTorch reference with the same names:
//!
//! | key | values |
//! |---|---|
//! | `semshare.mode` | `baseline` (only `seg.`), `loosely`, `tightly` |
//! | `semshare.classes` | the number of classes, 1 … 256 |
//! | `semshare.flow` | loosely: `none` (stage I alone, the homography-only ablation) or `pwc` (a PWC-Net under `flow.`, its configuration read from the tensor shapes); tightly: `tight` |
//! | `semshare.flow_scale` | with `pwc`: the flow network's working scale of the CAM-60 image, in (0, 1]; default 0.4 |
//! | `semshare.ffm60`, `semshare.ffm120` | `basic`, `residual`, `bottleneck` (not in baseline) |
//!
//! Two optional tensors, `logit_bias60` and `logit_bias120` (`[classes]`, any mode), are per-class
//! offsets added to each camera's final logits before the labels' argmax: post-hoc class
//! balancing fitted on a calibration split (`train/semshare_train/calibrate.py`). The fusion
//! modules end in a ReLU, so no bias inside them can shift the final logits; these do.
//!
//! Stage I of the loosely coupled PWC-Net ([`sample_onto_grid`]): both images are sampled onto
//! the network's input grid over CAM-60 — `0.4 ×` the CAM-60 size, each side rounded up to a
//! multiple of 64 — CAM-60 bilinearly, CAM-120 at `H⁻¹` of each grid point, as RGB in `[0, 1]`
//! (not BGR: these are our own weights); `flow = pwc(net60, warped120) · 20 / 2^L` is the flow on
//! the network's `1/2^L` grid, in that grid's pixels, the convention of
//! [`crate::model::sharing::FlowField`]. The tightly coupled structure is
//! [`crate::model::tightly`].
//!
//! Loosely coupled pass (each camera at its own size):
//! 1. CAM-120: `logits120 = seg(cam120)` at 1/8.
//! 2. CAM-60: the light CNN is the same backbone's `features[0..=6]` (1/8, 40 channels), and with
//!    a PWC-Net, stage I and the flow (on the CAM-60 thread: it needs only the raw CAM-120
//!    image). Tightly coupled: the `light.` pyramid; its flow decoders run in the join.
//! 3. `shared60 = warp(logits120, m60→120)`, `logits60 = ffm60(light60, shared60)`;
//!    `shared120 = warp(logits60, m120→60)`, `fused120 = ffm120(logits120, shared120)`, and
//!    CAM-120 keeps `logits120` outside the overlap (see [`crate::model::sharing`] for the maps).
//! 4. Labels: bilinear upsample + argmax of each camera's logits, into any `u8` buffer.
//!
//! Baseline (`semshare.mode = "baseline"`, only `seg.`): the segmentation network on each camera,
//! nothing shared.
//!
//! # Stages and who owns what
//! The pass is split where the daemon's threads meet, each stage with its own workspace, so a
//! CAM-120 thread, a CAM-60 thread and a join stage can run a pair between them:
//!
//! | stage | reads | writes |
//! |---|---|---|
//! | [`DualModel::forward_cam120`] | the CAM-120 image | [`Cam120Workspace`] (CAM-120 logits) |
//! | [`DualModel::forward_cam60`] | the CAM-60 image (and the raw CAM-120 image, for stage I of a flow network) | [`Cam60Workspace`] (the light CNN's features, or CAM-60's logits in baseline) |
//! | [`DualModel::join`] | both branch workspaces | [`JoinWorkspace`] (both final logit maps) |
//! | [`DualModel::write_labels`] | the join workspace | both label maps |
//!
//! [`DualWorkspace`] bundles one of each for the offline path ([`DualModel::forward`]).

use std::collections::BTreeMap;
use std::fmt;

use crate::engine::CameraImage;
use crate::engine::Isa;
use crate::engine::kernels::AlignedBuf;
use crate::engine::kernels::resize::upsample_argmax;
use crate::engine::tensor::Shape;
use crate::engine::weights::{WeightFile, WeightLoadError};
use crate::model::fusion::{FeatureFusion, FfmKind, FusionWorkspace};
use crate::model::lraspp::{LrasppMobileNetV3, SegmentationWorkspace};
use crate::model::mobilenet_v3::BackboneWorkspace;
use crate::model::pwcnet::{DIV_FLOW, PwcNet, PwcWorkspace, detect_config_in, network_size};
use crate::model::rig::{RigGeometry, RigGeometryError, StageOneHomography};
use crate::model::sharing::{Correspondence, map_60_to_120, map_120_to_60, warp_features};
use crate::model::sharing::{FlowField, sample_onto_grid};
use crate::model::tightly::{
    LIGHT_LEVEL, LightPyramid, PyramidWorkspace, TightFlow, TightJoinWorkspace,
};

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
    /// A complete PWC-Net after stage I (loosely coupled).
    Pwc,
    /// The tightly coupled flow decoders on the segmentation backbone's features.
    Tight,
}

impl FlowKind {
    /// The metadata name.
    pub const fn name(self) -> &'static str {
        match self {
            FlowKind::None => "none",
            FlowKind::Pwc => "pwc",
            FlowKind::Tight => "tight",
        }
    }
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
    /// The flow network's tensors describe no network this build can run.
    #[error("{path}: flow network: {reason}")]
    Flow {
        /// The weights file.
        path: String,
        /// What is wrong.
        reason: String,
    },
}

/// A loaded dual-camera model.
#[derive(Debug)]
pub struct DualModel {
    /// The segmentation network (CAM-120's; in baseline, CAM-60's too).
    seg: LrasppMobileNetV3,
    /// What the mode adds to it: each mode's parts and nothing else.
    sharing: Sharing,
    /// Per-class offsets of the final logits, CAM-60's then CAM-120's (`logit_bias60`,
    /// `logit_bias120`), where the file has them.
    logit_bias: [Option<Box<[f32]>>; 2],
}

/// Reads the optional per-class offsets `name` (`[classes]`).
fn logit_bias(
    file: &WeightFile,
    name: &str,
    classes: usize,
) -> Result<Option<Box<[f32]>>, WeightLoadError> {
    let root = file.root();
    if root.contains(name) {
        Ok(Some(root.get(name, &[classes])?.into_boxed_slice()))
    } else {
        Ok(None)
    }
}

/// Adds `offsets[c]` to class `c` of every pixel of an NHWC logit map.
fn add_logit_bias(logits: &mut [f32], offsets: Option<&[f32]>) {
    if let Some(offsets) = offsets {
        for pixel in logits.chunks_exact_mut(offsets.len()) {
            for (l, b) in pixel.iter_mut().zip(offsets) {
                *l += b;
            }
        }
    }
}

/// A dual model's parts beside the segmentation network, one variant per mode, so that a
/// model with, say, a PWC-Net but no fusion modules cannot be represented.
#[derive(Debug)]
#[expect(
    clippy::large_enum_variant,
    reason = "one per loaded model, held by value: the variants are the parts of each mode"
)]
enum Sharing {
    /// Each camera runs the segmentation network; nothing is shared.
    Baseline,
    /// CAM-60 runs the backbone to 1/8; stage I (the homography), with `pwc` the PWC-Net and
    /// its working scale after it; both fusion modules.
    Loosely {
        ffm: Fusions,
        pwc: Option<(PwcNet, f32)>,
    },
    /// CAM-60 runs the `light.` pyramid; the flow decoders on both cameras' features; both
    /// fusion modules.
    Tightly {
        ffm: Fusions,
        light: LightPyramid,
        flow: TightFlow,
    },
}

impl Sharing {
    fn fusions(&self) -> Option<&Fusions> {
        match self {
            Sharing::Baseline => None,
            Sharing::Loosely { ffm, .. } | Sharing::Tightly { ffm, .. } => Some(ffm),
        }
    }

    fn pwc(&self) -> Option<&(PwcNet, f32)> {
        match self {
            Sharing::Loosely { pwc, .. } => pwc.as_ref(),
            _ => None,
        }
    }

    fn tight(&self) -> Option<(&LightPyramid, &TightFlow)> {
        match self {
            Sharing::Tightly { light, flow, .. } => Some((light, flow)),
            _ => None,
        }
    }
}

#[derive(Debug)]
struct Fusions {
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
            "baseline" => DualMode::Baseline,
            "loosely" => DualMode::Loosely,
            "tightly" => DualMode::Tightly,
            other => {
                return Err(bad(
                    "semshare.mode",
                    format!("{other:?} is not \"baseline\", \"loosely\" or \"tightly\""),
                ));
            }
        };
        let classes: usize = metadata(file, &meta, "semshare.classes")?
            .parse()
            .ok()
            .filter(|n| (1..=256).contains(n))
            .ok_or_else(|| bad("semshare.classes", "must be an integer in 1..=256".into()))?;
        let root = file.root();
        let seg = LrasppMobileNetV3::load(&root.pp("seg"), classes)?;
        let logit_bias = [
            logit_bias(file, "logit_bias60", classes)?,
            logit_bias(file, "logit_bias120", classes)?,
        ];
        if mode == DualMode::Baseline {
            file.check_all_used()?;
            return Ok(DualModel {
                seg,
                sharing: Sharing::Baseline,
                logit_bias,
            });
        }
        let flow = match (mode, metadata(file, &meta, "semshare.flow")?) {
            (DualMode::Loosely, "none") => FlowKind::None,
            (DualMode::Loosely, "pwc") => FlowKind::Pwc,
            (DualMode::Tightly, "tight") => FlowKind::Tight,
            (DualMode::Loosely, other) => {
                return Err(bad(
                    "semshare.flow",
                    format!("{other:?}: a loosely coupled model has \"none\" or \"pwc\""),
                ));
            }
            (_, other) => {
                return Err(bad(
                    "semshare.flow",
                    format!("{other:?}: a tightly coupled model has \"tight\""),
                ));
            }
        };
        let pwc = if flow == FlowKind::Pwc {
            let mut config =
                detect_config_in(file, "flow.").map_err(|err| DualModelLoadError::Flow {
                    path: file.path().display().to_string(),
                    reason: err.to_string(),
                })?;
            if let Some(scale) = meta.get("semshare.flow_scale") {
                config.working_scale = scale
                    .parse::<f32>()
                    .ok()
                    .filter(|s| s.is_finite() && *s > 0.0 && *s <= 1.0)
                    .ok_or_else(|| {
                        bad(
                            "semshare.flow_scale",
                            format!("{scale:?} is not a number in (0, 1]"),
                        )
                    })?;
            }
            let net = PwcNet::load(&root.pp("flow"), &config).map_err(|err| {
                DualModelLoadError::Flow {
                    path: file.path().display().to_string(),
                    reason: err.to_string(),
                }
            })?;
            Some((net, config.working_scale))
        } else {
            None
        };
        let tight = if flow == FlowKind::Tight {
            Some((
                LightPyramid::load(&root.pp("light"))?,
                TightFlow::load(&root.pp("flow"))?,
            ))
        } else {
            None
        };
        let kind = |key: &str| -> Result<FfmKind, DualModelLoadError> {
            metadata(file, &meta, key)?
                .parse()
                .map_err(|err: crate::model::fusion::UnknownFfmKind| bad(key, err.to_string()))
        };
        let (kind60, kind120) = (kind("semshare.ffm60")?, kind("semshare.ffm120")?);
        let ffm60 = FeatureFusion::load(&root.pp("ffm60"), kind60, LIGHT_CHANNELS, classes)?;
        let ffm120 = FeatureFusion::load(&root.pp("ffm120"), kind120, classes, classes)?;
        file.check_all_used()?;
        let ffm = Fusions { ffm60, ffm120 };
        let sharing = match tight {
            Some((light, flow)) => Sharing::Tightly { ffm, light, flow },
            None => Sharing::Loosely { ffm, pwc },
        };
        Ok(DualModel {
            seg,
            sharing,
            logit_bias,
        })
    }

    /// The per-class offsets added to CAM-60's and CAM-120's final logits, where the file has
    /// them (`logit_bias60`, `logit_bias120`).
    pub fn logit_bias(&self) -> [Option<&[f32]>; 2] {
        [self.logit_bias[0].as_deref(), self.logit_bias[1].as_deref()]
    }

    /// The sharing structure.
    pub fn mode(&self) -> DualMode {
        match self.sharing {
            Sharing::Baseline => DualMode::Baseline,
            Sharing::Loosely { .. } => DualMode::Loosely,
            Sharing::Tightly { .. } => DualMode::Tightly,
        }
    }

    /// What corrects the homography.
    pub fn flow(&self) -> FlowKind {
        match self.sharing {
            Sharing::Baseline | Sharing::Loosely { pwc: None, .. } => FlowKind::None,
            Sharing::Loosely { pwc: Some(_), .. } => FlowKind::Pwc,
            Sharing::Tightly { .. } => FlowKind::Tight,
        }
    }

    /// Number of classes.
    pub fn num_classes(&self) -> usize {
        self.seg.num_classes()
    }

    /// The fusion modules' types, CAM-60 then CAM-120 (`None` in baseline).
    pub fn ffm_kinds(&self) -> Option<(FfmKind, FfmKind)> {
        self.sharing
            .fusions()
            .map(|ffm| (ffm.ffm60.kind(), ffm.ffm120.kind()))
    }

    /// The segmentation network (CAM-120's; in baseline, CAM-60's too).
    pub fn seg(&self) -> &LrasppMobileNetV3 {
        &self.seg
    }

    /// Plans the CAM-120 branch for images of `size120 = (width, height)`.
    pub fn cam120_workspace(&self, size120: (u32, u32)) -> Cam120Workspace {
        Cam120Workspace {
            seg: self.seg.workspace(size120.1 as usize, size120.0 as usize),
        }
    }

    /// The flow network's input size `(height, width)` for CAM-60 images of `size60`:
    /// the working scale of the CAM-60 size, each side rounded up to a multiple of 64.
    fn pwc_input_size(scale: f32, size60: (u32, u32)) -> (usize, usize) {
        let working = |v: u32| ((f64::from(v) * f64::from(scale)).round() as usize).max(1);
        network_size(working(size60.1), working(size60.0))
    }

    /// Plans the CAM-60 branch for CAM-120 images of `size120` and CAM-60 images of `size60`
    /// (each `(width, height)`) on `rig`.
    pub fn cam60_workspace(
        &self,
        rig: &RigGeometry,
        size120: (u32, u32),
        size60: (u32, u32),
    ) -> Result<Cam60Workspace, RigGeometryError> {
        let stage_one = rig.homography_120_to_60(size120, size60)?;
        let (h, w) = (size60.1 as usize, size60.0 as usize);
        let own = match &self.sharing {
            Sharing::Baseline => Cam60Features::Segmentation(Box::new(self.seg.workspace(h, w))),
            Sharing::Tightly { light, .. } => {
                Cam60Features::Pyramid(Box::new(light.workspace(h, w)))
            }
            Sharing::Loosely { .. } => Cam60Features::Light(Box::new(
                self.seg
                    .backbone()
                    .workspace(h, w)
                    .expect("every layer is padded, so any non-empty input has outputs"),
            )),
        };
        let flow = self.sharing.pwc().map(|(net, scale)| {
            let (nh, nw) = Self::pwc_input_size(*scale, size60);
            let level = net.config().finest_level;
            let grid_shape = Shape::new(nh >> level, nw >> level, 2);
            PwcStage {
                net60: AlignedBuf::zeros(nh * nw * 3),
                warped120: AlignedBuf::zeros(nh * nw * 3),
                network: net.workspace(nh, nw),
                grid_flow: AlignedBuf::zeros(grid_shape.len()),
                grid_shape,
            }
        });
        Ok(Cam60Workspace {
            stage_one,
            own,
            flow,
        })
    }

    /// Plans the join stage (the sharing maps, the tightly coupled flow decoders and both
    /// fusion modules) for CAM-120 images of `size120` and CAM-60 images of `size60` on `rig`.
    pub fn join_workspace(
        &self,
        rig: &RigGeometry,
        size120: (u32, u32),
        size60: (u32, u32),
    ) -> Result<JoinWorkspace, RigGeometryError> {
        let stage_one = rig.homography_120_to_60(size120, size60)?;
        let classes = self.num_classes();
        let seg120 = self.seg.workspace(size120.1 as usize, size120.0 as usize);
        let logits120_shape = seg120.logits().1;
        let cam60 = self.cam60_workspace(rig, size120, size60)?;
        let logits60_shape = match &cam60.own {
            Cam60Features::Segmentation(seg) => seg.logits().1,
            Cam60Features::Light(light) => {
                light.feature(LIGHT_LAST_FEATURE).1.with_channels(classes)
            }
            Cam60Features::Pyramid(pyramid) => pyramid.level(LIGHT_LEVEL).1.with_channels(classes),
        };
        let tight = match (self.sharing.tight(), &cam60.own) {
            (Some((_, flow)), Cam60Features::Pyramid(pyramid)) => {
                Some(flow.workspace(pyramid, seg120.backbone(), stage_one))
            }
            _ => None,
        };
        let sharing = self.sharing.fusions().map(|ffm| SharingBuffers {
            map60: Correspondence::new(logits60_shape.h, logits60_shape.w),
            map120: Correspondence::new(logits120_shape.h, logits120_shape.w),
            shared60: AlignedBuf::zeros(logits60_shape.len()),
            shared120: AlignedBuf::zeros(logits120_shape.len()),
            ffm60: ffm.ffm60.workspace(logits60_shape.h, logits60_shape.w),
            ffm120: ffm.ffm120.workspace(logits120_shape.h, logits120_shape.w),
        });
        Ok(JoinWorkspace {
            stage_one,
            logits60: AlignedBuf::zeros(logits60_shape.len()),
            logits120: AlignedBuf::zeros(logits120_shape.len()),
            logits60_shape,
            logits120_shape,
            sharing,
            tight,
        })
    }

    /// Plans all three stages for CAM-120 images of `size120` and CAM-60 images of `size60`
    /// (each `(width, height)`) on `rig`.
    pub fn workspace(
        &self,
        rig: &RigGeometry,
        size120: (u32, u32),
        size60: (u32, u32),
    ) -> Result<DualWorkspace, RigGeometryError> {
        Ok(DualWorkspace {
            cam120: self.cam120_workspace(size120),
            cam60: self.cam60_workspace(rig, size120, size60)?,
            join: self.join_workspace(rig, size120, size60)?,
        })
    }

    /// Runs the whole pair, stage after stage; the logits stay in `ws`.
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
        let _span = tracing::trace_span!("dual_model", mode = self.mode().name()).entered();
        let cam120 = cam120.into();
        self.forward_cam120(isa, &cam120, &mut ws.cam120);
        self.forward_cam60(isa, &cam120, &cam60.into(), &mut ws.cam60);
        self.join(isa, &ws.cam120, &ws.cam60, &mut ws.join);
    }

    /// The CAM-120 branch: the segmentation network.
    ///
    /// # Panics
    /// If the image's size is not the one `ws` was planned for.
    pub fn forward_cam120(&self, isa: Isa, cam120: &CameraImage<'_>, ws: &mut Cam120Workspace) {
        let _span = tracing::trace_span!("cam120_segmentation").entered();
        self.seg
            .forward(isa, *cam120, &mut ws.seg)
            .expect("the workspace was planned for this CAM-120 size");
    }

    /// The CAM-60 branch's own work: the light CNN (in baseline, the whole segmentation
    /// network), and with a loosely coupled PWC-Net stage I and the flow. `cam120` is the raw
    /// CAM-120 image of the same pair, which stage I warps into CAM-60's view; nothing else
    /// reads it.
    ///
    /// # Panics
    /// If an image's size is not the one `ws` was planned for.
    pub fn forward_cam60(
        &self,
        isa: Isa,
        cam120: &CameraImage<'_>,
        cam60: &CameraImage<'_>,
        ws: &mut Cam60Workspace,
    ) {
        match &mut ws.own {
            Cam60Features::Segmentation(seg) => {
                let _span = tracing::trace_span!("cam60_segmentation").entered();
                self.seg
                    .forward(isa, *cam60, seg)
                    .expect("the workspace was planned for this CAM-60 size");
            }
            Cam60Features::Light(light) => {
                let _span = tracing::trace_span!("light_cnn").entered();
                self.seg
                    .backbone()
                    .forward_until(isa, cam60, light, LIGHT_LAST_FEATURE);
            }
            Cam60Features::Pyramid(pyramid) => {
                let (light, _) = self
                    .sharing
                    .tight()
                    .expect("a pyramid workspace is planned for a tightly coupled model");
                light.forward(isa, cam60, pyramid);
            }
        }
        if let (Some((net, _)), Some(stage)) = (self.sharing.pwc(), &mut ws.flow) {
            let _span = tracing::trace_span!("stage_one_and_flow").entered();
            assert_eq!(
                (cam120.width() as u32, cam120.height() as u32),
                ws.stage_one.size120,
                "the CAM-60 workspace was planned for another CAM-120 size"
            );
            let size60 = ws.stage_one.size60;
            let grid = stage.network.input_size();
            sample_onto_grid(cam60, None, size60, grid, &mut stage.net60);
            sample_onto_grid(
                cam120,
                Some(&ws.stage_one.inverse),
                size60,
                grid,
                &mut stage.warped120,
            );
            let (raw, _) = net.forward(isa, &stage.net60, &stage.warped120, &mut stage.network);
            let scale = DIV_FLOW / (1u32 << net.config().finest_level) as f32;
            for (out, v) in stage.grid_flow.iter_mut().zip(raw) {
                *out = v * scale;
            }
        }
    }

    /// The sharing module and both fusion modules, after both branches ran (in baseline, each
    /// camera's logits as they are); tightly coupled, the flow decoders first; then each
    /// camera's logit offsets, where the file has them.
    pub fn join(
        &self,
        isa: Isa,
        cam120: &Cam120Workspace,
        cam60: &Cam60Workspace,
        ws: &mut JoinWorkspace,
    ) {
        let _span = tracing::trace_span!("sharing_and_fusion").entered();
        self.share_and_fuse(isa, cam120, cam60, ws);
        add_logit_bias(&mut ws.logits60[..], self.logit_bias[0].as_deref());
        add_logit_bias(&mut ws.logits120[..], self.logit_bias[1].as_deref());
    }

    fn share_and_fuse(
        &self,
        isa: Isa,
        cam120: &Cam120Workspace,
        cam60: &Cam60Workspace,
        ws: &mut JoinWorkspace,
    ) {
        let (logits120, logits120_shape) = cam120.seg.logits();
        assert_eq!(
            logits120_shape, ws.logits120_shape,
            "the CAM-120 workspace was planned for another size than the join's"
        );
        let JoinWorkspace {
            stage_one,
            logits60,
            logits120: fused120,
            logits60_shape,
            sharing,
            tight,
            ..
        } = ws;
        let (light, sharing, ffm) = match (&cam60.own, sharing, self.sharing.fusions()) {
            (Cam60Features::Segmentation(seg), None, None) => {
                fused120.copy_from_slice(logits120);
                logits60.copy_from_slice(seg.logits().0);
                return;
            }
            (Cam60Features::Light(light), Some(sharing), Some(ffm)) => {
                (light.feature(LIGHT_LAST_FEATURE).0, sharing, ffm)
            }
            (Cam60Features::Pyramid(pyramid), Some(sharing), Some(ffm)) => {
                (pyramid.level(LIGHT_LEVEL).0, sharing, ffm)
            }
            _ => panic!("the CAM-60 and join workspaces were planned for another model"),
        };
        let flow = match (&cam60.flow, self.sharing.tight(), &cam60.own, tight) {
            (Some(stage), _, _, _) => Some(FlowField {
                data: &stage.grid_flow,
                height: stage.grid_shape.h,
                width: stage.grid_shape.w,
            }),
            (None, Some((_, decoders)), Cam60Features::Pyramid(pyramid), Some(tight)) => {
                decoders.forward(isa, pyramid, cam120.seg.backbone(), tight);
                let (data, shape) = tight.grid_flow();
                Some(FlowField {
                    data,
                    height: shape.h,
                    width: shape.w,
                })
            }
            _ => None,
        };
        let grid120 = (logits120_shape.h, logits120_shape.w);
        let grid60 = (logits60_shape.h, logits60_shape.w);
        map_60_to_120(stage_one, flow, grid120, &mut sharing.map60);
        warp_features(
            logits120,
            logits120_shape,
            &sharing.map60,
            &mut sharing.shared60,
        );
        ffm.ffm60
            .forward(isa, light, &sharing.shared60, &mut sharing.ffm60, logits60);
        map_120_to_60(stage_one, flow, grid60, &mut sharing.map120);
        warp_features(
            logits60,
            *logits60_shape,
            &sharing.map120,
            &mut sharing.shared120,
        );
        ffm.ffm120.forward(
            isa,
            logits120,
            &sharing.shared120,
            &mut sharing.ffm120,
            fused120,
        );
        let classes = logits120_shape.c;
        for (k, valid) in sharing.map120.valid.iter().enumerate() {
            if !valid {
                let own = &logits120[k * classes..(k + 1) * classes];
                fused120[k * classes..(k + 1) * classes].copy_from_slice(own);
            }
        }
    }

    /// Writes both label maps of the last join (bilinear upsample + argmax) into `labels120`
    /// and `labels60`, rows `stride120` / `stride60` bytes apart.
    ///
    /// # Panics
    /// If a buffer is shorter than its image.
    pub fn write_labels(
        &self,
        isa: Isa,
        ws: &JoinWorkspace,
        labels120: &mut [u8],
        stride120: usize,
        labels60: &mut [u8],
        stride60: usize,
    ) {
        let _span = tracing::trace_span!("upsample_argmax").entered();
        self.write_labels_120(isa, ws, labels120, stride120);
        self.write_labels_60(isa, ws, labels60, stride60);
    }

    /// Writes CAM-120's label map of the last join (see [`write_labels`](Self::write_labels)).
    ///
    /// # Panics
    /// If the buffer is shorter than the image.
    pub fn write_labels_120(&self, isa: Isa, ws: &JoinWorkspace, labels: &mut [u8], stride: usize) {
        let (w, h) = ws.stage_one.size120;
        upsample_argmax(
            isa,
            &ws.logits120,
            ws.logits120_shape,
            h as usize,
            w as usize,
            false,
            labels,
            stride,
        );
    }

    /// Writes CAM-60's label map of the last join (see [`write_labels`](Self::write_labels)).
    ///
    /// # Panics
    /// If the buffer is shorter than the image.
    pub fn write_labels_60(&self, isa: Isa, ws: &JoinWorkspace, labels: &mut [u8], stride: usize) {
        let (w, h) = ws.stage_one.size60;
        upsample_argmax(
            isa,
            &ws.logits60,
            ws.logits60_shape,
            h as usize,
            w as usize,
            false,
            labels,
            stride,
        );
    }
}

/// The CAM-120 branch's buffers, planned by [`DualModel::cam120_workspace`].
#[derive(Debug)]
pub struct Cam120Workspace {
    seg: SegmentationWorkspace,
}

impl Cam120Workspace {
    /// The segmentation network's own CAM-120 logits (1/8, NHWC), before fusion.
    pub fn logits(&self) -> (&[f32], Shape) {
        self.seg.logits()
    }
}

/// What the CAM-60 branch computes.
#[derive(Debug)]
enum Cam60Features {
    /// Baseline: the whole segmentation network.
    Segmentation(Box<SegmentationWorkspace>),
    /// Loosely coupled: the backbone to 1/8.
    Light(Box<BackboneWorkspace>),
    /// Tightly coupled: the `light.` pyramid.
    Pyramid(Box<PyramidWorkspace>),
}

/// Stage I and the loosely coupled PWC-Net.
#[derive(Debug)]
struct PwcStage {
    /// CAM-60 on the network's grid, RGB in `[0, 1]`.
    net60: AlignedBuf,
    /// CAM-120 warped into CAM-60's view on the same grid.
    warped120: AlignedBuf,
    network: PwcWorkspace,
    /// The network's flow × 20 / 2^L: on its finest grid, in that grid's pixels.
    grid_flow: AlignedBuf,
    grid_shape: Shape,
}

/// Stage I's images on a PWC-Net's input grid, from [`Cam60Workspace::stage_one_images`].
#[derive(Clone, Copy, Debug)]
pub struct StageOneImages<'a> {
    /// CAM-60, NHWC RGB in `[0, 1]`.
    pub cam60: &'a [f32],
    /// CAM-120 warped into CAM-60's view.
    pub warped120: &'a [f32],
    /// The grid's `(height, width)`.
    pub grid: (usize, usize),
}

/// The CAM-60 branch's buffers, planned by [`DualModel::cam60_workspace`].
#[derive(Debug)]
pub struct Cam60Workspace {
    stage_one: StageOneHomography,
    own: Cam60Features,
    flow: Option<PwcStage>,
}

impl Cam60Workspace {
    /// Stage I's two images on the PWC-Net's input grid (CAM-60, then CAM-120 warped into its
    /// view; NHWC RGB in `[0, 1]`) and the grid's size, for a loosely coupled PWC-Net.
    pub fn stage_one_images(&self) -> Option<StageOneImages<'_>> {
        self.flow.as_ref().map(|stage| StageOneImages {
            cam60: &stage.net60,
            warped120: &stage.warped120,
            grid: stage.network.input_size(),
        })
    }
}

/// The sharing module's maps and the fusion modules' buffers (not in baseline).
#[derive(Debug)]
struct SharingBuffers {
    map60: Correspondence,
    map120: Correspondence,
    shared60: AlignedBuf,
    shared120: AlignedBuf,
    ffm60: FusionWorkspace,
    ffm120: FusionWorkspace,
}

/// The join stage's buffers and both final logit maps, planned by
/// [`DualModel::join_workspace`].
#[derive(Debug)]
pub struct JoinWorkspace {
    stage_one: StageOneHomography,
    logits60: AlignedBuf,
    logits120: AlignedBuf,
    logits60_shape: Shape,
    logits120_shape: Shape,
    sharing: Option<SharingBuffers>,
    tight: Option<TightJoinWorkspace>,
}

impl JoinWorkspace {
    /// CAM-120's final logits (1/8, NHWC): fused inside the overlap, its own outside.
    pub fn logits120(&self) -> (&[f32], Shape) {
        (&self.logits120, self.logits120_shape)
    }

    /// CAM-60's final logits (1/8, NHWC).
    pub fn logits60(&self) -> (&[f32], Shape) {
        (&self.logits60, self.logits60_shape)
    }

    /// CAM-120's semantics warped into CAM-60's 1/8 grid (`None` in baseline).
    pub fn shared60(&self) -> Option<&[f32]> {
        self.sharing.as_ref().map(|s| s.shared60.as_slice())
    }

    /// CAM-60's logits warped into CAM-120's 1/8 grid, zeros outside the overlap (`None` in
    /// baseline).
    pub fn shared120(&self) -> Option<&[f32]> {
        self.sharing.as_ref().map(|s| s.shared120.as_slice())
    }

    /// Which CAM-120 1/8 pixels CAM-60 sees (`None` in baseline).
    pub fn overlap120(&self) -> Option<&[bool]> {
        self.sharing.as_ref().map(|s| s.map120.valid.as_slice())
    }

    /// The tightly coupled flow decoders' buffers (`None` unless tightly coupled).
    pub fn tight(&self) -> Option<&TightJoinWorkspace> {
        self.tight.as_ref()
    }
}

/// One workspace per stage, planned by [`DualModel::workspace`], for the offline path.
#[derive(Debug)]
pub struct DualWorkspace {
    /// The CAM-120 branch's.
    pub cam120: Cam120Workspace,
    /// The CAM-60 branch's.
    pub cam60: Cam60Workspace,
    /// The join stage's, with both final logit maps.
    pub join: JoinWorkspace,
}

impl DualWorkspace {
    /// CAM-120's final logits (1/8, NHWC).
    pub fn logits120(&self) -> (&[f32], Shape) {
        self.join.logits120()
    }

    /// CAM-60's final logits (1/8, NHWC).
    pub fn logits60(&self) -> (&[f32], Shape) {
        self.join.logits60()
    }

    /// The segmentation network's own CAM-120 logits, before fusion.
    pub fn seg_logits120(&self) -> (&[f32], Shape) {
        self.cam120.logits()
    }

    /// The flow the last join used (`None` without a flow network), on its own grid: the
    /// loosely coupled PWC-Net's finest grid, or CAM-60's 1/4 grid tightly coupled.
    pub fn flow(&self) -> Option<FlowField<'_>> {
        if let Some(stage) = &self.cam60.flow {
            return Some(FlowField {
                data: &stage.grid_flow,
                height: stage.grid_shape.h,
                width: stage.grid_shape.w,
            });
        }
        self.join.tight.as_ref().map(|tight| {
            let (data, shape) = tight.grid_flow();
            FlowField {
                data,
                height: shape.h,
                width: shape.w,
            }
        })
    }

    /// CAM-60's image size `(width, height)` the workspace was planned for.
    pub fn size60(&self) -> (u32, u32) {
        self.join.stage_one.size60
    }

    /// CAM-120's image size `(width, height)` the workspace was planned for.
    pub fn size120(&self) -> (u32, u32) {
        self.join.stage_one.size120
    }
}
