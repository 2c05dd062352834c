//! torchvision's `mobilenet_v3_large(dilated=True).features`, as used by
//! `lraspp_mobilenet_v3_large`: the last stage keeps output stride 16 with dilation 2.
//!
//! Key layout (`<p>` = the prefix, `backbone` in the segmentation model):
//! - `<p>.0.{0,1}`: stem conv 3×3 stride 2, 3→16, BN, hardswish;
//! - `<p>.{1..15}.block.{j}`: inverted residuals — `j` counts the expand conv (absent when the
//!   expansion equals the input width), the depthwise conv, the squeeze-excitation (`fc1`,
//!   `fc2`) when present, then the linear projection;
//! - `<p>.16.{0,1}`: the last 1×1 conv 160→960, BN, hardswish.
//!
//! Batch norms use `eps = 0.001`, as torchvision's MobileNetV3.

use crate::engine::kernels::Activation;
use crate::engine::kernels::conv::Conv2dParams;
use crate::engine::kernels::depthwise::DepthwiseParams;
use crate::engine::kernels::gemm::PackedB;
use crate::engine::weights::{WeightLoadError, Weights};
use crate::engine::{CameraImage, Isa, Shape};

use super::layers::{
    DepthwiseConvBn, PointwiseConvBn, RgbStemConvBn, SqueezeExcitation, make_divisible,
};

const BN_EPS: f64 = 0.001;

/// One row of torchvision's `inverted_residual_setting` for the large model.
#[derive(Clone, Copy, Debug)]
struct BlockConfig {
    input: usize,
    kernel: usize,
    expanded: usize,
    out: usize,
    squeeze_excite: bool,
    hardswish: bool,
    stride: usize,
    dilation: usize,
}

const fn cfg(
    input: usize,
    kernel: usize,
    expanded: usize,
    out: usize,
    squeeze_excite: bool,
    hardswish: bool,
    stride: usize,
    dilation: usize,
) -> BlockConfig {
    BlockConfig {
        input,
        kernel,
        expanded,
        out,
        squeeze_excite,
        hardswish,
        stride,
        dilation,
    }
}

/// `features.1` … `features.15` of the dilated large model.
const BLOCKS: [BlockConfig; 15] = [
    cfg(16, 3, 16, 16, false, false, 1, 1),
    cfg(16, 3, 64, 24, false, false, 2, 1),
    cfg(24, 3, 72, 24, false, false, 1, 1),
    cfg(24, 5, 72, 40, true, false, 2, 1),
    cfg(40, 5, 120, 40, true, false, 1, 1),
    cfg(40, 5, 120, 40, true, false, 1, 1),
    cfg(40, 3, 240, 80, false, true, 2, 1),
    cfg(80, 3, 200, 80, false, true, 1, 1),
    cfg(80, 3, 184, 80, false, true, 1, 1),
    cfg(80, 3, 184, 80, false, true, 1, 1),
    cfg(80, 3, 480, 112, true, true, 1, 1),
    cfg(112, 3, 672, 112, true, true, 1, 1),
    cfg(112, 5, 672, 160, true, true, 2, 2),
    cfg(160, 5, 960, 160, true, true, 1, 2),
    cfg(160, 5, 960, 160, true, true, 1, 2),
];

/// Index of the last feature module (`features.16`, the 1×1 conv to 960 channels).
pub const LAST_FEATURE: usize = 16;
/// Channels of the last feature module.
pub const LAST_CHANNELS: usize = 960;

/// Named backbone outputs the segmentation head and the sharing module read.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackboneStage {
    /// `features.3`: 24 channels at 1/4 resolution.
    Quarter,
    /// `features.4`: 40 channels at 1/8, LR-ASPP's "low" input.
    Low,
    /// `features.6`: 40 channels at 1/8, the end of the 1/8 stage.
    Eighth,
    /// `features.12`: 112 channels at 1/16, the end of the undilated part.
    Sixteenth,
    /// `features.16`: 960 channels at 1/16, LR-ASPP's "high" input.
    High,
}

impl BackboneStage {
    /// The `features` index whose output this is.
    pub fn feature_index(self) -> usize {
        match self {
            BackboneStage::Quarter => 3,
            BackboneStage::Low => 4,
            BackboneStage::Eighth => 6,
            BackboneStage::Sixteenth => 12,
            BackboneStage::High => LAST_FEATURE,
        }
    }
}

/// An inverted residual block (`features.1` … `features.15`).
#[derive(Debug)]
pub struct InvertedResidual {
    expand: Option<PointwiseConvBn>,
    depthwise: DepthwiseConvBn,
    squeeze_excite: Option<SqueezeExcitation>,
    project: PointwiseConvBn,
    residual: bool,
}

impl InvertedResidual {
    fn load(w: &Weights<'_>, c: &BlockConfig) -> Result<InvertedResidual, WeightLoadError> {
        let activation = if c.hardswish {
            Activation::Hardswish
        } else {
            Activation::Relu
        };
        let block = w.pp("block");
        let mut j = 0;
        let expand = if c.expanded != c.input {
            j += 1;
            Some(PointwiseConvBn::load(
                &block.pp(j - 1),
                c.input,
                c.expanded,
                BN_EPS,
                activation,
            )?)
        } else {
            None
        };
        // torchvision: a dilated block keeps stride 1.
        let stride = if c.dilation > 1 { 1 } else { c.stride };
        let params = DepthwiseParams {
            kernel: c.kernel,
            stride,
            padding: (c.kernel - 1) / 2 * c.dilation,
            dilation: c.dilation,
        };
        let depthwise =
            DepthwiseConvBn::load(&block.pp(j), c.expanded, params, BN_EPS, activation)?;
        j += 1;
        let squeeze_excite = if c.squeeze_excite {
            j += 1;
            Some(SqueezeExcitation::load(
                &block.pp(j - 1),
                c.expanded,
                make_divisible(c.expanded / 4, 8),
                Activation::Hardsigmoid,
            )?)
        } else {
            None
        };
        let project =
            PointwiseConvBn::load(&block.pp(j), c.expanded, c.out, BN_EPS, Activation::None)?;
        Ok(InvertedResidual {
            expand,
            depthwise,
            squeeze_excite,
            project,
            residual: c.stride == 1 && c.input == c.out,
        })
    }
}

/// The dilated MobileNetV3-large feature extractor.
#[derive(Debug)]
pub struct MobileNetV3Large {
    stem: RgbStemConvBn,
    blocks: Vec<InvertedResidual>,
    last: PointwiseConvBn,
}

/// Buffers for one input size: every feature module's output (so any stage can be read after
/// the pass) plus scratch for the expanded and depthwise tensors, planned once.
#[derive(Debug)]
pub struct BackboneWorkspace {
    height: usize,
    width: usize,
    /// Output of `features.i` and its shape, for i in 0..=16.
    features: Vec<(Vec<f32>, Shape)>,
    expanded: Vec<f32>,
    depthwise: Vec<f32>,
    sums: Vec<f32>,
    hidden: Vec<f32>,
    scales: Vec<f32>,
    /// Per block with squeeze-excitation: its projection weights scaled for this frame.
    scaled_project: Vec<Option<PackedB>>,
}

impl BackboneWorkspace {
    /// Input rows this workspace was planned for.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Input columns this workspace was planned for.
    pub fn width(&self) -> usize {
        self.width
    }

    /// The output of `features.index` after a forward pass (NHWC) and its shape.
    pub fn feature(&self, index: usize) -> (&[f32], Shape) {
        let (data, shape) = &self.features[index];
        (data, *shape)
    }

    /// A named stage's output after a forward pass.
    pub fn stage(&self, stage: BackboneStage) -> (&[f32], Shape) {
        self.feature(stage.feature_index())
    }
}

impl MobileNetV3Large {
    /// Loads `features.0` … `features.16` from `w` (e.g. `root.pp("backbone")`).
    pub fn load(w: &Weights<'_>) -> Result<MobileNetV3Large, WeightLoadError> {
        let stem_params = Conv2dParams {
            kernel_h: 3,
            kernel_w: 3,
            stride_h: 2,
            stride_w: 2,
            pad_h: 1,
            pad_w: 1,
            dilation_h: 1,
            dilation_w: 1,
            groups: 1,
        };
        let stem = RgbStemConvBn::load(&w.pp(0), 16, stem_params, BN_EPS, Activation::Hardswish)?;
        let blocks = BLOCKS
            .iter()
            .enumerate()
            .map(|(i, c)| InvertedResidual::load(&w.pp(i + 1), c))
            .collect::<Result<Vec<_>, _>>()?;
        let last = PointwiseConvBn::load(
            &w.pp(LAST_FEATURE),
            BLOCKS[14].out,
            LAST_CHANNELS,
            BN_EPS,
            Activation::Hardswish,
        )?;
        Ok(MobileNetV3Large { stem, blocks, last })
    }

    /// Plans the buffers for `height × width` inputs; `None` if the image is too small for
    /// any layer to have an output (it never is for 1×1 and up: every conv is padded).
    pub fn workspace(&self, height: usize, width: usize) -> Option<BackboneWorkspace> {
        let mut features = Vec::with_capacity(LAST_FEATURE + 1);
        let mut shape = self.stem.output_shape(height, width)?;
        features.push((vec![0.0; shape.len()], shape));
        let (mut expanded_len, mut depthwise_len, mut widest) = (0, 0, 0);
        let mut scaled_project = Vec::with_capacity(self.blocks.len());
        for block in &self.blocks {
            let expanded = shape.with_channels(block.depthwise_channels());
            expanded_len = expanded_len.max(expanded.len());
            let dw_shape = block.depthwise.output_shape(expanded)?;
            depthwise_len = depthwise_len.max(dw_shape.len());
            widest = widest.max(dw_shape.c);
            scaled_project.push(
                block
                    .squeeze_excite
                    .as_ref()
                    .map(|_| block.project.weights().clone()),
            );
            shape = dw_shape.with_channels(block.project.out_channels());
            features.push((vec![0.0; shape.len()], shape));
        }
        shape = shape.with_channels(self.last.out_channels());
        features.push((vec![0.0; shape.len()], shape));
        Some(BackboneWorkspace {
            height,
            width,
            features,
            expanded: vec![0.0; expanded_len],
            depthwise: vec![0.0; depthwise_len],
            sums: vec![0.0; widest],
            hidden: vec![0.0; widest],
            scales: vec![0.0; widest],
            scaled_project,
        })
    }

    /// Runs every feature module on `image` (any pixel format); the outputs stay in `ws`.
    ///
    /// # Panics
    /// If `ws` was planned for another image size (callers check it).
    pub fn forward(&self, isa: Isa, image: &CameraImage<'_>, ws: &mut BackboneWorkspace) {
        let _span = tracing::trace_span!("mobilenet_v3_large").entered();
        self.forward_until(isa, image, ws, LAST_FEATURE);
    }

    /// Runs `features[0..=last]` on `image` (the light CNN of the loosely coupled model stops
    /// at the 1/8 stage); [`BackboneWorkspace::feature`] holds each output.
    ///
    /// # Panics
    /// If `ws` was planned for another image size, or `last` is past the last feature module.
    pub fn forward_until(
        &self,
        isa: Isa,
        image: &CameraImage<'_>,
        ws: &mut BackboneWorkspace,
        last: usize,
    ) {
        assert_eq!(
            (image.height(), image.width()),
            (ws.height, ws.width),
            "workspace planned for another input size"
        );
        assert!(last <= LAST_FEATURE, "features[{last}] does not exist");
        {
            let (stem_out, stem_shape) = &mut ws.features[0];
            let _span = tracing::trace_span!("features.0").entered();
            self.stem.forward(isa, image, stem_out, *stem_shape);
        }
        for i in 0..self.blocks.len().min(last) {
            self.block_forward(isa, i, ws);
        }
        if last == LAST_FEATURE {
            let (done, rest) = ws.features.split_at_mut(LAST_FEATURE);
            let (input, in_shape) = (&done[LAST_FEATURE - 1].0, done[LAST_FEATURE - 1].1);
            let _span = tracing::trace_span!("features", index = LAST_FEATURE).entered();
            self.last
                .forward(isa, input, in_shape.pixels(), &mut rest[0].0, None, None);
        }
    }

    /// `features[i + 1]` = inverted residual block `i` applied to `features[i]`.
    fn block_forward(&self, isa: Isa, i: usize, ws: &mut BackboneWorkspace) {
        let block = &self.blocks[i];
        let _span = tracing::trace_span!("features", index = i + 1).entered();
        let (done, rest) = ws.features.split_at_mut(i + 1);
        let (input, in_shape) = (&done[i].0, done[i].1);
        let (output, out_shape) = (&mut rest[0].0, rest[0].1);
        let expanded_shape = in_shape.with_channels(block.depthwise_channels());
        let dw_input: &[f32] = match &block.expand {
            Some(expand) => {
                let buf = &mut ws.expanded[..expanded_shape.len()];
                let _span = tracing::trace_span!("expand").entered();
                expand.forward(isa, input, in_shape.pixels(), buf, None, None);
                buf
            }
            None => input,
        };
        let dw_shape = out_shape.with_channels(block.depthwise_channels());
        let dw_out = &mut ws.depthwise[..dw_shape.len()];
        let dw_span = tracing::trace_span!("depthwise").entered();
        let project_weights = match (&block.squeeze_excite, &mut ws.scaled_project[i]) {
            (Some(se), Some(scaled)) => {
                let c = se.channels();
                let sums = &mut ws.sums[..c];
                block.depthwise.forward(
                    isa,
                    dw_input,
                    expanded_shape,
                    dw_out,
                    dw_shape,
                    Some(sums),
                );
                let inv = 1.0 / dw_shape.pixels() as f32;
                sums.iter_mut().for_each(|s| *s *= inv);
                se.scales(sums, &mut ws.hidden, &mut ws.scales[..c]);
                scaled.assign_scaled_rows(block.project.weights(), &ws.scales[..c]);
                Some(&*scaled)
            }
            _ => {
                block
                    .depthwise
                    .forward(isa, dw_input, expanded_shape, dw_out, dw_shape, None);
                None
            }
        };
        drop(dw_span);
        let residual = block.residual.then_some(input.as_slice());
        let _span = tracing::trace_span!("project").entered();
        block.project.forward(
            isa,
            dw_out,
            dw_shape.pixels(),
            output,
            residual,
            project_weights,
        );
    }
}

impl InvertedResidual {
    fn depthwise_channels(&self) -> usize {
        self.project.in_channels()
    }
}
