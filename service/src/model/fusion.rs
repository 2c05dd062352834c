//! The paper's feature fusion modules (Fig. 4): basic, residual and bottleneck, loaded from the
//! state-dict names of `train/semshare_train/ffm.py` (`ffm60.*`, `ffm120.*` in a dual model).
//!
//! Every module fuses a branch's own features (`own`, `C_own` channels) with the semantics
//! shared from the other camera (`shared`, `classes` channels), both NHWC at the same
//! resolution, into `classes` logits:
//! - **basic**: `conv(cat(own, shared))`, one 1×1 convolution with bias (`conv`);
//! - **residual**: `y = relu(bn(conv3×3(cat(own, shared))))` (`conv1`),
//!   `r = relu(y + bn(conv3×3(y)))` (`conv2`), then a 1×1 classifier with bias (`classifier`);
//! - **bottleneck**: `s = reshape(own) + shared` (`reshape`, a 1×1 with bias, present only when
//!   `C_own ≠ classes`), `e = relu(bn(conv1×1(s)))` (`expand`), `d = relu(bn(conv3×3(e)))`
//!   (`conv`), `out = relu(s + bn(conv1×1(d)))` (`project`).
//!
//! Batch norms (eps 1e-5) are folded into their convolutions at load.

use std::fmt;
use std::str::FromStr;

use crate::engine::Isa;
use crate::engine::kernels::conv::{Conv2dParams, Conv2dWeights, conv2d};
use crate::engine::kernels::elementwise::{activation_in_place, add_in_place, copy_into_channels};
use crate::engine::kernels::gemm::{Epilogue, PackedB, gemm};
use crate::engine::kernels::{Activation, AlignedBuf};
use crate::engine::tensor::Shape;
use crate::engine::weights::{WeightLoadError, Weights};
use crate::model::layers::{FoldedBatchNorm, PointwiseConvBn};

/// PyTorch's default batch-norm epsilon, which the FFMs use.
const BN_EPS: f64 = 1e-5;

/// Which of the paper's three fusion modules.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FfmKind {
    /// Concatenate, 1×1 conv.
    Basic,
    /// Concatenate, residual block of 3×3 convs, 1×1 classifier.
    Residual,
    /// Reshape and add, bottleneck with expansion, ReLU.
    Bottleneck,
}

impl FfmKind {
    /// Every kind, in the paper's order.
    pub const ALL: [FfmKind; 3] = [FfmKind::Basic, FfmKind::Residual, FfmKind::Bottleneck];

    /// The name used in configs and weight-file metadata.
    pub const fn name(self) -> &'static str {
        match self {
            FfmKind::Basic => "basic",
            FfmKind::Residual => "residual",
            FfmKind::Bottleneck => "bottleneck",
        }
    }
}

impl fmt::Display for FfmKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A name that is not `basic`, `residual` or `bottleneck`.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error(
    "unknown feature fusion module type {0:?} (expected \"basic\", \"residual\" or \"bottleneck\")"
)]
pub struct UnknownFfmKind(pub String);

impl FromStr for FfmKind {
    type Err = UnknownFfmKind;

    fn from_str(s: &str) -> Result<FfmKind, UnknownFfmKind> {
        FfmKind::ALL
            .into_iter()
            .find(|kind| kind.name() == s)
            .ok_or_else(|| UnknownFfmKind(s.to_owned()))
    }
}

/// A 3×3 stride-1 "same" conv with its batch norm folded in (`<w>.0` conv, `<w>.1` BN).
#[derive(Clone, Debug)]
struct Conv3x3Bn {
    weights: Conv2dWeights,
}

const SAME_3X3: Conv2dParams = Conv2dParams::square(3, 1, 1, 1);

impl Conv3x3Bn {
    fn load(w: &Weights<'_>, cin: usize, cout: usize) -> Result<Conv3x3Bn, WeightLoadError> {
        let weight = w.pp(0).get("weight", &[cout, cin, 3, 3])?;
        let bn = FoldedBatchNorm::load(&w.pp(1), cout, BN_EPS)?;
        let (weight, bias) = bn.fold(&weight, None, cin * 9);
        Ok(Conv3x3Bn {
            weights: Conv2dWeights::from_pytorch(cout, cin, &SAME_3X3, &weight, Some(&bias)),
        })
    }

    fn forward(
        &self,
        isa: Isa,
        input: &[f32],
        in_shape: Shape,
        out: &mut [f32],
        act: Activation,
        scratch: &mut [f32],
    ) {
        let out_shape = Shape::new(in_shape.h, in_shape.w, self.weights.out_channels());
        conv2d(
            isa,
            input,
            in_shape,
            &self.weights,
            &SAME_3X3,
            out,
            out_shape,
            act,
            scratch,
        );
    }
}

/// A 1×1 conv with bias and no batch norm.
#[derive(Clone, Debug)]
struct Conv1x1 {
    weights: PackedB,
    bias: Vec<f32>,
}

impl Conv1x1 {
    fn load(w: &Weights<'_>, cin: usize, cout: usize) -> Result<Conv1x1, WeightLoadError> {
        let weight = w.get("weight", &[cout, cin, 1, 1])?;
        Ok(Conv1x1 {
            weights: PackedB::from_conv1x1(cout, cin, &weight),
            bias: w.get("bias", &[cout])?,
        })
    }

    fn forward(&self, isa: Isa, input: &[f32], pixels: usize, out: &mut [f32]) {
        let epilogue = Epilogue {
            bias: Some(&self.bias),
            activation: Activation::None,
            residual: None,
        };
        let (k, n) = (self.weights.k(), self.weights.n());
        gemm(isa, pixels, input, k, &self.weights, out, n, &epilogue);
    }
}

#[derive(Clone, Debug)]
enum Layers {
    Basic {
        conv: Conv1x1,
    },
    Residual {
        conv1: Conv3x3Bn,
        conv2: Conv3x3Bn,
        classifier: Conv1x1,
    },
    Bottleneck {
        reshape: Option<Conv1x1>,
        expand: PointwiseConvBn,
        conv: Conv3x3Bn,
        project: PointwiseConvBn,
    },
}

/// One feature fusion module.
#[derive(Clone, Debug)]
pub struct FeatureFusion {
    kind: FfmKind,
    own_channels: usize,
    classes: usize,
    /// Hidden channels (residual and bottleneck; 0 for basic).
    mid: usize,
    layers: Layers,
}

/// Buffers for one resolution, planned by [`FeatureFusion::workspace`].
#[derive(Clone, Debug)]
pub struct FusionWorkspace {
    height: usize,
    width: usize,
    concat: AlignedBuf,
    hidden_a: AlignedBuf,
    hidden_b: AlignedBuf,
    /// The 3 × 3 convolutions' scratch.
    conv_scratch: AlignedBuf,
}

/// Hidden width of a module, read off its first hidden weight.
fn mid_channels(w: &Weights<'_>, name: &str) -> Result<usize, WeightLoadError> {
    match w.shape(name).as_deref() {
        Some([mid, ..]) if *mid > 0 => Ok(*mid),
        // Reading it reports the key as missing (or mis-shaped) with its full name.
        _ => w.get(name, &[1]).map(|_| 1),
    }
}

impl FeatureFusion {
    /// Loads a `kind` module under `w` fusing `own_channels` own channels with `classes` shared
    /// ones. The hidden width is read off the weights.
    pub fn load(
        w: &Weights<'_>,
        kind: FfmKind,
        own_channels: usize,
        classes: usize,
    ) -> Result<FeatureFusion, WeightLoadError> {
        let cat = own_channels + classes;
        let (mid, layers) = match kind {
            FfmKind::Basic => (
                0,
                Layers::Basic {
                    conv: Conv1x1::load(&w.pp("conv"), cat, classes)?,
                },
            ),
            FfmKind::Residual => {
                let mid = mid_channels(w, "conv1.0.weight")?;
                (
                    mid,
                    Layers::Residual {
                        conv1: Conv3x3Bn::load(&w.pp("conv1"), cat, mid)?,
                        conv2: Conv3x3Bn::load(&w.pp("conv2"), mid, mid)?,
                        classifier: Conv1x1::load(&w.pp("classifier"), mid, classes)?,
                    },
                )
            }
            FfmKind::Bottleneck => {
                let mid = mid_channels(w, "expand.0.weight")?;
                let reshape = if own_channels == classes {
                    None
                } else {
                    Some(Conv1x1::load(&w.pp("reshape"), own_channels, classes)?)
                };
                (
                    mid,
                    Layers::Bottleneck {
                        reshape,
                        expand: PointwiseConvBn::load(
                            &w.pp("expand"),
                            classes,
                            mid,
                            BN_EPS,
                            Activation::Relu,
                        )?,
                        conv: Conv3x3Bn::load(&w.pp("conv"), mid, mid)?,
                        project: PointwiseConvBn::load(
                            &w.pp("project"),
                            mid,
                            classes,
                            BN_EPS,
                            Activation::None,
                        )?,
                    },
                )
            }
        };
        Ok(FeatureFusion {
            kind,
            own_channels,
            classes,
            mid,
            layers,
        })
    }

    /// The module's type.
    pub fn kind(&self) -> FfmKind {
        self.kind
    }

    /// Channels of the branch's own input.
    pub fn own_channels(&self) -> usize {
        self.own_channels
    }

    /// Channels of the shared input and of the output.
    pub fn classes(&self) -> usize {
        self.classes
    }

    /// Multiply-accumulates per pixel.
    pub fn macs_per_pixel(&self) -> usize {
        let (cat, n, mid) = (self.own_channels + self.classes, self.classes, self.mid);
        match self.kind {
            FfmKind::Basic => cat * n,
            FfmKind::Residual => 9 * cat * mid + 9 * mid * mid + mid * n,
            FfmKind::Bottleneck => {
                let reshape = if self.own_channels == n {
                    0
                } else {
                    self.own_channels * n
                };
                reshape + n * mid + 9 * mid * mid + mid * n
            }
        }
    }

    /// Buffers for `height × width` inputs.
    pub fn workspace(&self, height: usize, width: usize) -> FusionWorkspace {
        let pixels = height * width;
        let (concat, a, b) = match self.kind {
            FfmKind::Basic => ((self.own_channels + self.classes) * pixels, 0, 0),
            FfmKind::Residual => (
                (self.own_channels + self.classes) * pixels,
                self.mid * pixels,
                self.mid * pixels,
            ),
            FfmKind::Bottleneck => (self.classes * pixels, self.mid * pixels, self.mid * pixels),
        };
        let conv_scratch = match &self.layers {
            Layers::Basic { .. } => 0,
            Layers::Residual { conv1, conv2, .. } => {
                conv1.weights.scratch_len().max(conv2.weights.scratch_len())
            }
            Layers::Bottleneck { conv, .. } => conv.weights.scratch_len(),
        };
        FusionWorkspace {
            height,
            width,
            concat: AlignedBuf::zeros(concat),
            hidden_a: AlignedBuf::zeros(a),
            hidden_b: AlignedBuf::zeros(b),
            conv_scratch: AlignedBuf::zeros(conv_scratch),
        }
    }

    /// `out = ffm(own, shared)`, all NHWC at the workspace's resolution.
    ///
    /// # Panics
    /// If a slice does not have its shape's length.
    pub fn forward(
        &self,
        isa: Isa,
        own: &[f32],
        shared: &[f32],
        ws: &mut FusionWorkspace,
        out: &mut [f32],
    ) {
        let _span = tracing::trace_span!("ffm", kind = self.kind.name()).entered();
        let (h, w) = (ws.height, ws.width);
        let pixels = h * w;
        assert_eq!(own.len(), pixels * self.own_channels, "ffm: own input size");
        assert_eq!(
            shared.len(),
            pixels * self.classes,
            "ffm: shared input size"
        );
        assert_eq!(out.len(), pixels * self.classes, "ffm: output size");
        let cat = self.own_channels + self.classes;
        let concat = |ws: &mut FusionWorkspace| {
            copy_into_channels(isa, &mut ws.concat, cat, 0, own, self.own_channels);
            copy_into_channels(
                isa,
                &mut ws.concat,
                cat,
                self.own_channels,
                shared,
                self.classes,
            );
        };
        match &self.layers {
            Layers::Basic { conv } => {
                concat(ws);
                conv.forward(isa, &ws.concat, pixels, out);
            }
            Layers::Residual {
                conv1,
                conv2,
                classifier,
            } => {
                concat(ws);
                conv1.forward(
                    isa,
                    &ws.concat,
                    Shape::new(h, w, cat),
                    &mut ws.hidden_a,
                    Activation::Relu,
                    &mut ws.conv_scratch,
                );
                let mid_shape = Shape::new(h, w, self.mid);
                conv2.forward(
                    isa,
                    &ws.hidden_a,
                    mid_shape,
                    &mut ws.hidden_b,
                    Activation::None,
                    &mut ws.conv_scratch,
                );
                add_in_place(isa, &mut ws.hidden_b, &ws.hidden_a);
                activation_in_place(isa, &mut ws.hidden_b, Activation::Relu);
                classifier.forward(isa, &ws.hidden_b, pixels, out);
            }
            Layers::Bottleneck {
                reshape,
                expand,
                conv,
                project,
            } => {
                let sum = &mut ws.concat;
                match reshape {
                    Some(reshape) => reshape.forward(isa, own, pixels, sum),
                    None => sum.copy_from_slice(own),
                }
                add_in_place(isa, sum, shared);
                expand.forward(isa, sum, pixels, &mut ws.hidden_a, None, None);
                conv.forward(
                    isa,
                    &ws.hidden_a,
                    Shape::new(h, w, self.mid),
                    &mut ws.hidden_b,
                    Activation::Relu,
                    &mut ws.conv_scratch,
                );
                project.forward(isa, &ws.hidden_b, pixels, out, Some(sum), None);
                activation_in_place(isa, out, Activation::Relu);
            }
        }
    }
}
