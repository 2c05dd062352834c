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
//!
//! The workspace plans, per block and input size, whether a block runs layer by layer, in row
//! bands ([`BandPlan`]) or in channel slices ([`ChannelSlices`]), so that its expanded tensor
//! stays in cache; all three compute the same bits.

use crate::engine::kernels::conv::Conv2dParams;
use crate::engine::kernels::depthwise::{ChannelSums, DepthwiseParams, input_rows};
use crate::engine::kernels::gemm::PackedB;
use crate::engine::kernels::{Activation, AlignedBuf};
use crate::engine::weights::{WeightLoadError, Weights};
use crate::engine::{CameraImage, Isa, Shape};
use rayon::prelude::*;
use std::ops::Range;
use std::sync::Mutex;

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
    features: Vec<(AlignedBuf, Shape)>,
    expanded: AlignedBuf,
    depthwise: AlignedBuf,
    sums: Vec<f32>,
    hidden: Vec<f32>,
    scales: Vec<f32>,
    /// Per block with squeeze-excitation: its projection weights scaled for this frame.
    scaled_project: Vec<Option<PackedB>>,
    /// Per block: how it runs in row bands, or `None` (layer by layer).
    banded: Vec<Option<BandPlan>>,
    /// Per block: its channel slices, where it runs slice by slice, or `None`.
    sliced: Vec<Option<ChannelSlices>>,
    /// One per chunk of output rows of a banded block, or per pool thread running the slices
    /// of a sliced one ([`MAX_CHUNKS`] of them).
    chunks: Vec<ChunkScratch>,
    /// The squeeze-excitation sums of a banded block, shared by its chunks.
    band_sums: ChannelSums,
}

/// How an inverted residual runs in row bands: the expanded tensor (or, without expansion, the
/// depthwise output) is never written whole. Each chunk of output rows walks its rows
/// `rows` at a time: the 1×1 expansion of just the input rows the band's depthwise rows read
/// (the rows it shares with the previous band are kept), the depthwise rows, and, without
/// squeeze-excitation, their projection, so the intermediate tensors stay in cache.
/// The same arithmetic in the same order as layer by layer: the same bits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct BandPlan {
    /// Output rows per band.
    rows: usize,
}

/// How an inverted residual whose rows cannot be banded (small images, where the filter's
/// overlap is a large share of the rows: MobileNetV3's 1/16 blocks) keeps its expanded tensor in
/// cache instead: channel slice by channel slice. The expansion is a GEMM over a slice of its
/// output columns and the depthwise convolution works on each channel alone, so a slice of
/// `width` expanded channels is computed over the whole image, and its depthwise output at
/// once, while it is in L2; the projection then reduces over the slices in order (the same
/// bits as layer by layer). No row is computed twice.
#[derive(Debug)]
struct ChannelSlices {
    /// Expanded channels per slice (a multiple of 16 dividing the expansion).
    width: usize,
    /// Per slice: the expansion's output columns and the depthwise filters of its channels.
    slices: Vec<(PointwiseConvBn, DepthwiseConvBn)>,
}

/// Bytes of one slice of the expanded tensor (all pixels) that slicing aims for.
const SLICE_BYTES: usize = 384 << 10;

/// Where no slice fits [`SLICE_BYTES`], the narrowest slice is at least this wide if the
/// channels allow: a 16-channel slice is a one-panel expansion (a broadcast load per
/// multiply-add) and a 16-long reduction per column block of the projection, and twice the
/// slices each read the whole input. At 1920×1208 (`features.13`–`.15`, 9120 pixels) 32
/// channels, 1.17 MB a slice, took 0.96 of the time of 16 on one thread and 0.98 on two
/// (AMD Zen 5, AVX-512, whose L2 neither fits).
const MIN_WIDE_SLICE: usize = 32;

/// The most bytes the narrowest slice may take.
const MAX_SLICE_BYTES: usize = 1280 << 10;

impl ChannelSlices {
    /// Slices for `block` on an input of `in_shape`, if it has an expansion whose tensor is at
    /// least `min_bytes`, its channels are a multiple of 16 and a slice fits
    /// [`MAX_SLICE_BYTES`]: the widest slice within [`SLICE_BYTES`], else the narrowest of at
    /// least [`MIN_WIDE_SLICE`] channels.
    fn new(block: &InvertedResidual, in_shape: Shape, min_bytes: usize) -> Option<ChannelSlices> {
        let expand = block.expand.as_ref()?;
        let channels = block.depthwise_channels();
        let bytes_per_channel = in_shape.pixels() * std::mem::size_of::<f32>();
        let expanded_bytes = channels * bytes_per_channel;
        if expanded_bytes < min_bytes || !channels.is_multiple_of(16) {
            return None;
        }
        let widths = || {
            (16..=channels / 2)
                .step_by(16)
                .filter(|w| channels.is_multiple_of(*w))
        };
        let width = widths()
            .filter(|w| w * bytes_per_channel <= SLICE_BYTES)
            .max()
            .or_else(|| widths().find(|&w| w >= MIN_WIDE_SLICE))
            .unwrap_or(16);
        if width * bytes_per_channel > MAX_SLICE_BYTES {
            return None;
        }
        if channels / width < 2 {
            return None;
        }
        let slices = (0..channels / width)
            .map(|s| {
                let range = s * width..(s + 1) * width;
                (
                    expand.select_outputs(range.clone()),
                    block.depthwise.select_channels(range),
                )
            })
            .collect();
        Some(ChannelSlices { width, slices })
    }
}

/// Which blocks a workspace runs in row bands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Banding {
    /// Those whose kept tensor is at least [`BANDED_MIN_BYTES`] (the default).
    Auto,
    /// None: layer by layer (the reference the banded pass is tested against).
    #[cfg_attr(not(test), allow(dead_code))]
    Never,
    /// Every block the overlap rule allows, at any size (tests at small sizes).
    #[cfg_attr(not(test), allow(dead_code))]
    AnySize,
}

/// Buffers of one chunk of a banded block.
#[derive(Debug)]
struct ChunkScratch {
    /// Expanded input rows of the current band (depthwise input).
    window: AlignedBuf,
    /// Depthwise output rows of the current band (blocks without squeeze-excitation).
    depthwise: AlignedBuf,
}

/// The most chunks a banded block's output rows are split into (two per thread, at most this).
const MAX_CHUNKS: usize = 8;

/// Banding pays where the tensor it keeps in cache would not fit there: at least this many bytes.
const BANDED_MIN_BYTES: usize = 2 << 20;

/// A block is banded if its rows are at least this many times the filter's overlap, and
/// otherwise sliced by channels ([`ChannelSlices`]) where it can be.
const STRICT_ROWS_PER_OVERLAP: usize = 32;

/// A block that cannot be sliced (channels not a multiple of 16) is still banded if its rows
/// are at least this many times the overlap: features.5 and .6 at 960×604 (76 rows under a
/// 5×5 filter, 120 channels) ran layer by layer and wrote their 4.4 MB expanded tensors out to
/// L3; banded they took 0.75 of the time on one thread and 0.9 on two (AMD Zen 5, AVX-512).
/// (Banding features.11 and .12, which slicing serves, was slower.)
const LOOSE_ROWS_PER_OVERLAP: usize = 16;

/// Bytes of expanded rows a band aims to keep (about half of a Zen 3 / Skylake-SP L2).
const BAND_WINDOW_BYTES: usize = 256 << 10;

/// How `block` runs on an input of `in_shape`: in row bands where the filter's overlap is
/// small ([`STRICT_ROWS_PER_OVERLAP`]), else in channel slices where it can be, else in row
/// bands at [`LOOSE_ROWS_PER_OVERLAP`]; neither where layer by layer is better.
fn block_plan(
    block: &InvertedResidual,
    in_shape: Shape,
    min_bytes: usize,
) -> (Option<BandPlan>, Option<ChannelSlices>) {
    if let Some(plan) = BandPlan::new(block, in_shape, min_bytes, STRICT_ROWS_PER_OVERLAP) {
        return (Some(plan), None);
    }
    if let Some(slices) = ChannelSlices::new(block, in_shape, min_bytes) {
        return (None, Some(slices));
    }
    let loose = BandPlan::new(block, in_shape, min_bytes, LOOSE_ROWS_PER_OVERLAP);
    (loose, None)
}

impl BandPlan {
    /// The plan for `block` on an input of `in_shape`, or `None` where layer by layer is
    /// better: tensors below `min_bytes` (they stay in cache anyway), and where the rows each chunk
    /// recomputes at its top (the filter's overlap) would be more than `1/rows_per_overlap` of
    /// the block's rows ([`STRICT_ROWS_PER_OVERLAP`], [`LOOSE_ROWS_PER_OVERLAP`]).
    fn new(
        block: &InvertedResidual,
        in_shape: Shape,
        min_bytes: usize,
        rows_per_overlap: usize,
    ) -> Option<BandPlan> {
        let params = block.depthwise.params();
        let dw_in = in_shape.with_channels(block.depthwise_channels());
        let dw_out = block.depthwise.output_shape(dw_in)?;
        let kept_bytes = match block.expand {
            Some(_) => dw_in.len(),
            None => dw_out.len(),
        } * std::mem::size_of::<f32>();
        let span = (params.kernel - 1) * params.dilation + 1;
        let overlap = span.saturating_sub(params.stride);
        if kept_bytes < min_bytes || dw_out.h < 2 || dw_in.h < rows_per_overlap * overlap.max(1) {
            return None;
        }
        let row_bytes = dw_in.w * dw_in.c * std::mem::size_of::<f32>();
        // Input rows of `r` output rows: (r − 1)·stride + span.
        let mut rows = 1;
        while rows < dw_out.h && (rows * params.stride + span) * row_bytes <= BAND_WINDOW_BYTES {
            rows += 1;
        }
        Some(BandPlan { rows })
    }

    /// Values of the expanded-rows window and of the depthwise rows of one band.
    fn scratch_lens(&self, block: &InvertedResidual, in_shape: Shape) -> (usize, usize) {
        let params = block.depthwise.params();
        let dw_in = in_shape.with_channels(block.depthwise_channels());
        let dw_out = block
            .depthwise
            .output_shape(dw_in)
            .expect("planned blocks have an output");
        let span = (params.kernel - 1) * params.dilation + 1;
        let in_rows = ((self.rows - 1) * params.stride + span).min(dw_in.h);
        let window = if block.expand.is_some() {
            in_rows * dw_in.w * dw_in.c
        } else {
            0
        };
        let depthwise = if block.squeeze_excite.is_none() {
            self.rows * dw_out.w * dw_out.c
        } else {
            0
        };
        (window, depthwise)
    }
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
        self.workspace_banded(height, width, Banding::Auto)
    }

    /// [`workspace`](Self::workspace) with the blocks run in row bands as `banding` says.
    fn workspace_banded(
        &self,
        height: usize,
        width: usize,
        banding: Banding,
    ) -> Option<BackboneWorkspace> {
        let mut features = Vec::with_capacity(LAST_FEATURE + 1);
        let mut shape = self.stem.output_shape(height, width)?;
        features.push((AlignedBuf::zeros(shape.len()), shape));
        let (mut expanded_len, mut depthwise_len, mut widest) = (0, 0, 0);
        let mut scaled_project = Vec::with_capacity(self.blocks.len());
        let mut banded = Vec::with_capacity(self.blocks.len());
        let mut sliced = Vec::with_capacity(self.blocks.len());
        let (mut window_len, mut band_dw_len) = (0, 0);
        for block in &self.blocks {
            let min_bytes = match banding {
                Banding::Never => None,
                Banding::Auto => Some(BANDED_MIN_BYTES),
                Banding::AnySize => Some(0),
            };
            let (plan, slices) = match min_bytes {
                Some(min) => block_plan(block, shape, min),
                None => (None, None),
            };
            let expanded = shape.with_channels(block.depthwise_channels());
            let dw_shape = block.depthwise.output_shape(expanded)?;
            if let Some(plan) = plan {
                let (window, dw) = plan.scratch_lens(block, shape);
                window_len = window_len.max(window);
                band_dw_len = band_dw_len.max(dw);
            }
            if let Some(slices) = &slices {
                window_len = window_len.max(shape.pixels() * slices.width);
            }
            // The whole expanded tensor only where a block runs layer by layer; the whole
            // depthwise output except where bands project their rows themselves.
            if plan.is_none() && slices.is_none() {
                expanded_len = expanded_len.max(expanded.len());
            }
            if plan.is_none() || block.squeeze_excite.is_some() {
                depthwise_len = depthwise_len.max(dw_shape.len());
            }
            banded.push(plan);
            sliced.push(slices);
            widest = widest.max(dw_shape.c);
            scaled_project.push(
                block
                    .squeeze_excite
                    .as_ref()
                    .map(|_| block.project.weights().clone()),
            );
            shape = dw_shape.with_channels(block.project.out_channels());
            features.push((AlignedBuf::zeros(shape.len()), shape));
        }
        shape = shape.with_channels(self.last.out_channels());
        features.push((AlignedBuf::zeros(shape.len()), shape));
        Some(BackboneWorkspace {
            height,
            width,
            features,
            expanded: AlignedBuf::zeros(expanded_len),
            depthwise: AlignedBuf::zeros(depthwise_len),
            sums: vec![0.0; widest],
            hidden: vec![0.0; widest],
            scales: vec![0.0; widest],
            scaled_project,
            chunks: if banded.iter().any(Option::is_some) || sliced.iter().any(Option::is_some) {
                (0..MAX_CHUNKS)
                    .map(|_| ChunkScratch {
                        window: AlignedBuf::zeros(window_len),
                        depthwise: AlignedBuf::zeros(band_dw_len),
                    })
                    .collect()
            } else {
                Vec::new()
            },
            banded,
            sliced,
            band_sums: ChannelSums::new(0),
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
        if let Some(plan) = ws.banded[i] {
            self.block_forward_banded(isa, i, plan, ws);
            return;
        }
        if ws.sliced[i].is_some() {
            self.block_forward_sliced(isa, i, ws);
            return;
        }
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
                let (hidden, scales) = (&mut ws.hidden, &mut ws.scales[..c]);
                let pixels = dw_shape.pixels();
                Some(fold_squeeze_excitation(
                    isa, block, se, sums, pixels, hidden, scales, scaled,
                ))
            }
            _ => {
                block
                    .depthwise
                    .forward(isa, dw_input, expanded_shape, dw_out, dw_shape, None);
                None
            }
        };
        drop(dw_span);
        let residual = block.residual.then_some(&input[..]);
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

    /// [`block_forward`](Self::block_forward) in row bands ([`BandPlan`]): chunks of output rows
    /// in parallel, each walking its rows band by band on one thread.
    fn block_forward_banded(&self, isa: Isa, i: usize, plan: BandPlan, ws: &mut BackboneWorkspace) {
        let block = &self.blocks[i];
        let (done, rest) = ws.features.split_at_mut(i + 1);
        let (input, in_shape) = (&done[i].0[..], done[i].1);
        let (output, out_shape) = (&mut rest[0].0[..], rest[0].1);
        let dw_shape = out_shape.with_channels(block.depthwise_channels());
        let chunks = (2 * rayon::current_num_threads())
            .clamp(1, MAX_CHUNKS)
            .min(out_shape.h);
        let rows_per_chunk = out_shape.h.div_ceil(chunks);
        let scratch = &mut ws.chunks[..];
        let Some(se) = &block.squeeze_excite else {
            let _span = tracing::trace_span!("banded").entered();
            let row_len = out_shape.w * out_shape.c;
            let chunking = (rows_per_chunk, row_len);
            block.run_chunks(
                isa,
                plan,
                input,
                in_shape,
                output,
                |rows| ChunkOut::Projected(rows),
                chunking,
                scratch,
                None,
            );
            return;
        };
        let c = se.channels();
        ws.band_sums.reset(c);
        let dw_out = &mut ws.depthwise[..dw_shape.len()];
        {
            let _span = tracing::trace_span!("banded_depthwise").entered();
            let row_len = dw_shape.w * dw_shape.c;
            let chunking = (rows_per_chunk, row_len);
            let sums = Some(&ws.band_sums);
            block.run_chunks(
                isa,
                plan,
                input,
                in_shape,
                dw_out,
                |rows| ChunkOut::Depthwise(rows),
                chunking,
                scratch,
                sums,
            );
        }
        let sums = &mut ws.sums[..c];
        ws.band_sums.store(sums);
        let scaled = ws.scaled_project[i]
            .as_mut()
            .expect("blocks with squeeze-excitation have scaled projection weights");
        let (hidden, scales) = (&mut ws.hidden, &mut ws.scales[..c]);
        let pixels = dw_shape.pixels();
        let scaled = fold_squeeze_excitation(isa, block, se, sums, pixels, hidden, scales, scaled);
        let residual = block.residual.then_some(input);
        let _span = tracing::trace_span!("project").entered();
        block.project.forward(
            isa,
            dw_out,
            dw_shape.pixels(),
            output,
            residual,
            Some(scaled),
        );
    }
}

impl MobileNetV3Large {
    /// [`block_forward`](Self::block_forward) channel slice by channel slice
    /// ([`ChannelSlices`]): chunks of slices in parallel, each slice's expansion and depthwise
    /// convolution on one thread, then the squeeze-excitation and the projection over all.
    fn block_forward_sliced(&self, isa: Isa, i: usize, ws: &mut BackboneWorkspace) {
        let block = &self.blocks[i];
        let plan = ws.sliced[i]
            .as_ref()
            .expect("block_forward checked the plan");
        let (done, rest) = ws.features.split_at_mut(i + 1);
        let (input, in_shape) = (&done[i].0[..], done[i].1);
        let (output, out_shape) = (&mut rest[0].0[..], rest[0].1);
        let slice_in = in_shape.with_channels(plan.width);
        let slice_out = out_shape.with_channels(plan.width);
        let count = plan.slices.len();
        let region = slice_out.len();
        let channels = block.depthwise_channels();
        ws.band_sums.reset(channels);
        let dw_out = &mut ws.depthwise[..region * count];
        {
            let _span = tracing::trace_span!("sliced_depthwise").entered();
            let sums = block.squeeze_excite.as_ref().map(|_| &ws.band_sums);
            // One task per slice, each on the scratch of the pool thread that runs it: fixed
            // chunks of slices left threads idle (21 slices in chunks of 6, 6, 6, 3 on two
            // threads: 12 against 9). The tasks call nothing parallel, so a thread never
            // holds two of them; the locks are for the borrow checker (and for pools wider
            // than `MAX_CHUNKS`, whose threads share slots), never contended otherwise.
            let mut scratch = ws.chunks.iter_mut();
            let slots: [Mutex<Option<&mut ChunkScratch>>; MAX_CHUNKS] =
                std::array::from_fn(|_| Mutex::new(scratch.next()));
            dw_out
                .par_chunks_mut(region)
                .enumerate()
                .for_each(|(s, slice_dw)| {
                    let slot = rayon::current_thread_index().unwrap_or(0) % MAX_CHUNKS;
                    let mut guard = slots[slot].lock().unwrap_or_else(|e| e.into_inner());
                    let scratch = guard
                        .as_mut()
                        .expect("sliced workspaces have MAX_CHUNKS scratch buffers");
                    let (expand, depthwise) = &plan.slices[s];
                    let window = &mut scratch.window[..slice_in.len()];
                    expand.forward_on_caller(isa, input, in_shape.pixels(), window, None, None);
                    let sums = sums.map(|sums| (sums, s * plan.width));
                    depthwise.forward_rows(isa, window, 0, slice_in, slice_dw, slice_out, 0, sums);
                });
        }
        let project_weights = match (&block.squeeze_excite, &mut ws.scaled_project[i]) {
            (Some(se), Some(scaled)) => {
                let sums = &mut ws.sums[..channels];
                ws.band_sums.store(sums);
                let (hidden, scales) = (&mut ws.hidden, &mut ws.scales[..channels]);
                let pixels = slice_out.pixels();
                Some(fold_squeeze_excitation(
                    isa, block, se, sums, pixels, hidden, scales, scaled,
                ))
            }
            _ => None,
        };
        let residual = block.residual.then_some(input);
        let _span = tracing::trace_span!("project").entered();
        block.project.forward_column_blocks(
            isa,
            dw_out,
            count,
            region,
            slice_out.pixels(),
            output,
            residual,
            project_weights,
        );
    }
}

/// Folds a block's squeeze-excitation into `scaled`, its projection weights scaled for this
/// frame: `sums` are the depthwise output's per-channel sums over `pixels` pixels (made means
/// here), `hidden` and `scales` the excitation's scratch and result.
fn fold_squeeze_excitation<'a>(
    isa: Isa,
    block: &InvertedResidual,
    se: &SqueezeExcitation,
    sums: &mut [f32],
    pixels: usize,
    hidden: &mut [f32],
    scales: &mut [f32],
    scaled: &'a mut PackedB,
) -> &'a PackedB {
    let inv = 1.0 / pixels as f32;
    sums.iter_mut().for_each(|s| *s *= inv);
    se.scales(isa, sums, hidden, scales);
    scaled.assign_scaled_rows(block.project.weights(), scales);
    scaled
}

/// Where a chunk of a banded block writes: the block's output (expand, depthwise and project
/// fused) or the depthwise output (squeeze-excitation needs all of it before the projection).
enum ChunkOut<'a> {
    Projected(&'a mut [f32]),
    Depthwise(&'a mut [f32]),
}

impl InvertedResidual {
    fn depthwise_channels(&self) -> usize {
        self.project.in_channels()
    }

    /// [`run_chunk`](Self::run_chunk) on every chunk of `target` in parallel: chunk `i` is
    /// output rows `i·rows_per_chunk..` (`chunking = (rows_per_chunk, values per row)`), written
    /// as `wrap` says, with its own scratch.
    fn run_chunks(
        &self,
        isa: Isa,
        plan: BandPlan,
        input: &[f32],
        in_shape: Shape,
        target: &mut [f32],
        wrap: impl Fn(&mut [f32]) -> ChunkOut<'_> + Sync,
        (rows_per_chunk, row_len): (usize, usize),
        scratch: &mut [ChunkScratch],
        sums: Option<&ChannelSums>,
    ) {
        target
            .par_chunks_mut(rows_per_chunk * row_len)
            .zip(scratch.par_iter_mut())
            .enumerate()
            .for_each(|(chunk, (rows_out, scratch))| {
                let oy0 = chunk * rows_per_chunk;
                let rows = oy0..oy0 + rows_out.len() / row_len;
                self.run_chunk(
                    isa,
                    plan,
                    input,
                    in_shape,
                    rows,
                    scratch,
                    wrap(rows_out),
                    sums,
                );
            });
    }

    /// Output rows `rows` of this block (or of its depthwise conv, for [`ChunkOut::Depthwise`])
    /// on the caller's thread, `plan.rows` at a time, `out` holding just those rows.
    fn run_chunk(
        &self,
        isa: Isa,
        plan: BandPlan,
        input: &[f32],
        in_shape: Shape,
        rows: Range<usize>,
        scratch: &mut ChunkScratch,
        mut out: ChunkOut<'_>,
        sums: Option<&ChannelSums>,
    ) {
        let dw_in = in_shape.with_channels(self.depthwise_channels());
        let dw_out = self
            .depthwise
            .output_shape(dw_in)
            .expect("planned blocks have an output");
        let in_row = in_shape.w * in_shape.c;
        let window_row = dw_in.w * dw_in.c;
        let dw_row = dw_out.w * dw_out.c;
        let out_row = dw_out.w * self.project.out_channels();
        // Input rows whose expansion is in the window (window row 0 = `have.start`).
        let mut have = 0..0;
        let mut oy = rows.start;
        while oy < rows.end {
            let oy1 = (oy + plan.rows).min(rows.end);
            let need = input_rows(self.depthwise.params(), dw_in, oy, oy1);
            let (window, row0): (&[f32], usize) = match &self.expand {
                Some(expand) => {
                    // Rows the previous band expanded and this one reads move to the top.
                    let fresh_from = if have.start <= need.start && need.start < have.end {
                        let kept = need.start..have.end.min(need.end);
                        scratch.window.copy_within(
                            (kept.start - have.start) * window_row
                                ..(kept.end - have.start) * window_row,
                            0,
                        );
                        kept.end
                    } else {
                        need.start
                    };
                    let fresh = fresh_from..need.end;
                    let dst = (fresh.start - need.start) * window_row
                        ..(fresh.end - need.start) * window_row;
                    expand.forward_on_caller(
                        isa,
                        &input[fresh.start * in_row..fresh.end * in_row],
                        fresh.len() * in_shape.w,
                        &mut scratch.window[dst],
                        None,
                        None,
                    );
                    have = need.clone();
                    (&scratch.window[..need.len() * window_row], need.start)
                }
                None => (input, 0),
            };
            let local = oy - rows.start..oy1 - rows.start;
            match &mut out {
                ChunkOut::Depthwise(dst) => self.depthwise.forward_rows(
                    isa,
                    window,
                    row0,
                    dw_in,
                    &mut dst[local.start * dw_row..local.end * dw_row],
                    dw_out,
                    oy,
                    sums.map(|sums| (sums, 0)),
                ),
                ChunkOut::Projected(dst) => {
                    let dw = &mut scratch.depthwise[..(oy1 - oy) * dw_row];
                    self.depthwise
                        .forward_rows(isa, window, row0, dw_in, dw, dw_out, oy, None);
                    let residual = self.residual.then(|| &input[oy * out_row..oy1 * out_row]);
                    self.project.forward_on_caller(
                        isa,
                        dw,
                        (oy1 - oy) * dw_out.w,
                        &mut dst[local.start * out_row..local.end * out_row],
                        residual,
                        None,
                    );
                }
            }
            oy = oy1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::weights::WeightFile;

    /// Row bands give the same bits as layer by layer, for every feature, ISA and thread count.
    #[test]
    fn banded_blocks_equal_layer_by_layer_bit_for_bit() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/lraspp/weights.safetensors");
        let file = WeightFile::open(path).unwrap();
        let model = MobileNetV3Large::load(&file.root().pp("backbone")).unwrap();
        // Large enough for a block of each kind to be banded: no expansion (features.1),
        // expansion + stride 2 (2), residual (3), squeeze-excitation + 5×5 stride 2 (4).
        let (height, width) = (416, 320);
        let image: Vec<u8> = (0..width * height * 3)
            .map(|i| (i * 37 % 253) as u8)
            .collect();
        let view =
            CameraImage::packed(crate::engine::PixelFormat::Rgb8, &image, width, height).unwrap();
        let mut reference = model
            .workspace_banded(height, width, Banding::Never)
            .unwrap();
        let mut banded = model
            .workspace_banded(height, width, Banding::AnySize)
            .unwrap();
        let planned: Vec<usize> = (0..model.blocks.len())
            .filter(|&i| banded.banded[i].is_some())
            .map(|i| i + 1)
            .collect();
        for feature in [1, 2, 3, 4, 7] {
            assert!(
                planned.contains(&feature),
                "features.{feature} not banded: {planned:?}"
            );
        }
        assert!(
            banded.banded.iter().flatten().any(|plan| plan.rows > 1),
            "some band holds several rows"
        );
        let sliced: Vec<usize> = (0..model.blocks.len())
            .filter(|&i| banded.sliced[i].is_some())
            .map(|i| i + 1)
            .collect();
        // The 1/16 blocks with an expansion to a multiple of 16 channels, squeeze-excitation
        // and residual among them.
        assert_eq!(sliced, [11, 12, 13, 14, 15]);
        // Nine threads: more than the scratch slots of the sliced blocks, which then share.
        for isa in Isa::all_supported() {
            for threads in [1, 2, 3, 9] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                pool.install(|| {
                    model.forward(isa, &view, &mut reference);
                    model.forward(isa, &view, &mut banded);
                });
                for i in 0..=LAST_FEATURE {
                    let (want, _) = reference.feature(i);
                    let (got, _) = banded.feature(i);
                    let same = want
                        .iter()
                        .zip(got)
                        .all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(same, "features.{i} differs ({isa:?}, {threads} threads)");
                }
            }
        }
    }

    /// The default plan bands the full-resolution blocks of the daemon's camera size and slices
    /// the 1/16 blocks by channels (their 5×5 dilated filters overlap by 8 rows).
    #[test]
    fn default_plan_bands_the_early_blocks_at_960x604() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/lraspp/weights.safetensors");
        let file = WeightFile::open(path).unwrap();
        let model = MobileNetV3Large::load(&file.root().pp("backbone")).unwrap();
        let ws = model.workspace(604, 960).unwrap();
        let planned: Vec<usize> = (0..model.blocks.len())
            .filter(|&i| ws.banded[i].is_some())
            .map(|i| i + 1)
            .collect();
        assert_eq!(planned, [1, 2, 3, 4, 5, 6, 7]);
        let sliced: Vec<(usize, usize)> = (0..model.blocks.len())
            .filter_map(|i| ws.sliced[i].as_ref().map(|s| (i + 1, s.width)))
            .collect();
        assert_eq!(sliced, [(11, 32), (12, 32), (13, 32), (14, 32), (15, 32)]);
        // At 1920×1208 no slice of the 1/16 blocks fits the budget: the fallback is 32 wide.
        let large = model.workspace(1208, 1920).unwrap();
        let sliced: Vec<(usize, usize)> = (0..model.blocks.len())
            .filter_map(|i| large.sliced[i].as_ref().map(|s| (i + 1, s.width)))
            .collect();
        assert_eq!(sliced, [(13, 32), (14, 32), (15, 32)]);
        let small = model.workspace(97, 131).unwrap();
        assert!(small.banded.iter().all(Option::is_none));
        assert!(small.sliced.iter().all(Option::is_none));
    }
}
