//! The tightly coupled structure (the paper's Fig. 5): the flow network keeps no feature
//! extractor of its own for CAM-120. `train/semshare_train/dual.py` (`LightPyramid`,
//! `TightFlow`, `DualTightly`) is the PyTorch reference with the same names.
//!
//! - **`light.`, the CAM-60 light CNN**: a 4-level pyramid of PWC-style convs (3×3 with bias and
//!   LeakyReLU(0.1); `conv{l}a` with stride 2, then `conv{l}b`), channels
//!   [`PYRAMID_CHANNELS`] = 16, 24, 40, 112 at 1/2, 1/4, 1/8, 1/16: from 1/4 on the channel
//!   counts of the segmentation backbone's `features[3]`, `[6]` and `[12]`. `conv1a` reads the
//!   camera image in place, ImageNet-normalised like the segmentation network's stem. Level 3
//!   (1/8, 40 channels) is what CAM-60's fusion module takes, as the loosely coupled light CNN.
//! - **`flow.`, the flow decoders** for levels 4 → 2 (1/16 → 1/4), NVlabs' names and structure
//!   (`conv{l}_0` … `conv{l}_4` as a chain of [`DECODER_CHANNELS`], `predict_flow{l}`,
//!   `deconv{l}`, `upfeat{l}`). Level `l` correlates CAM-60's pyramid level with the
//!   segmentation backbone's CAM-120 feature of the same stride, homography-warped onto CAM-60's
//!   grid of that level ([`crate::model::sharing::map_60_to_120`] without flow, zero outside
//!   CAM-120), and backward-warped by the upsampled coarser flow (× 20/2^l) as in PWC-Net. An
//!   upsampled flow or feature map (2h × 2w) is cropped to the finer level's size, which is
//!   `⌈h'/2⌉`-halved from the image and may be one less.
//! - The finest flow × 20 / 4 is the sharing module's flow on CAM-60's 1/4 grid.
//!
//! The CAM-60 thread runs the pyramid while the CAM-120 thread runs the segmentation network;
//! everything that needs both (the warps, the decoders) runs in the join.

use crate::engine::kernels::correlation::{CostVolumeOut, cost_volume, cost_volume_channels};
use crate::engine::kernels::elementwise::copy_into_channels;
use crate::engine::kernels::stem::InputNormalization;
use crate::engine::kernels::warp::backward_warp;
use crate::engine::kernels::{Activation, AlignedBuf};
use crate::engine::weights::{WeightLoadError, Weights};
use crate::engine::{CameraImage, Isa, Shape};
use crate::model::mobilenet_v3::BackboneWorkspace;
use crate::model::pwcnet::{Conv3x3, DIV_FLOW, Deconv, MAX_DISPLACEMENT};
use crate::model::rig::StageOneHomography;
use crate::model::sharing::{Correspondence, map_60_to_120, warp_features};

/// Channels of the light pyramid's levels 1 … 4.
pub const PYRAMID_CHANNELS: [usize; 4] = [16, 24, 40, 112];
/// Output channels of each decoder's `conv{l}_0` … `conv{l}_4`.
pub const DECODER_CHANNELS: [usize; 5] = [32, 32, 24, 16, 8];
/// The finest level the flow is estimated at (1/4).
pub const FINEST_LEVEL: usize = 2;
/// The coarsest level (1/16).
pub const COARSEST_LEVEL: usize = 4;
/// The segmentation backbone's feature reused at levels 2, 3, 4 (`features[3]`, `[6]`, `[12]`).
pub const SEG_FEATURES: [usize; 3] = [3, 6, 12];
/// The pyramid level CAM-60's fusion module takes (1/8, 40 channels).
pub const LIGHT_LEVEL: usize = 3;

const LEAKY: Activation = Activation::LeakyRelu(0.1);

/// The CAM-60 pyramid (`light.`).
#[derive(Clone, Debug)]
pub struct LightPyramid {
    /// Level `l` at index `l − 1`: `conv{l}a`, `conv{l}b`.
    levels: [[Conv3x3; 2]; 4],
}

/// The pyramid's outputs for one image size.
#[derive(Debug)]
pub struct PyramidWorkspace {
    /// Level `l` at index `l − 1`, with its shape.
    levels: [(AlignedBuf, Shape); 4],
    scratch: AlignedBuf,
    /// The convolutions' scratch.
    conv_scratch: AlignedBuf,
}

impl PyramidWorkspace {
    /// Level `l` (1 … 4) of the last pass.
    pub fn level(&self, level: usize) -> (&[f32], Shape) {
        let (data, shape) = &self.levels[level - 1];
        (data, *shape)
    }
}

impl LightPyramid {
    /// Loads `conv1a` … `conv4b` under `w` (e.g. `root.pp("light")`).
    pub fn load(w: &Weights<'_>) -> Result<LightPyramid, WeightLoadError> {
        let mut levels = Vec::with_capacity(4);
        let mut cin = 3;
        for (i, &c) in PYRAMID_CHANNELS.iter().enumerate() {
            let level = i + 1;
            levels.push([
                Conv3x3::load_leaky(&w.pp(format!("conv{level}a")), cin, c, 2, 1)?,
                Conv3x3::load_leaky(&w.pp(format!("conv{level}b")), c, c, 1, 1)?,
            ]);
            cin = c;
        }
        Ok(LightPyramid {
            levels: levels.try_into().expect("four levels"),
        })
    }

    /// Plans the pyramid of a `height × width` image.
    pub fn workspace(&self, height: usize, width: usize) -> PyramidWorkspace {
        let mut shape = Shape::new(height, width, 3);
        let levels = std::array::from_fn(|i| {
            shape = self.levels[i][1].output_shape(self.levels[i][0].output_shape(shape));
            (AlignedBuf::zeros(shape.len()), shape)
        });
        let scratch = levels.iter().map(|(v, _)| v.len()).max().unwrap_or(0);
        let conv_scratch = self.levels.iter().flatten().map(Conv3x3::scratch_len).max();
        PyramidWorkspace {
            levels,
            scratch: AlignedBuf::zeros(scratch),
            conv_scratch: AlignedBuf::zeros(conv_scratch.unwrap_or(0)),
        }
    }

    /// Runs the pyramid on `image`.
    ///
    /// # Panics
    /// If the image is not the size `ws` was planned for.
    pub fn forward(&self, isa: Isa, image: &CameraImage<'_>, ws: &mut PyramidWorkspace) {
        let _span = tracing::trace_span!("light_pyramid").entered();
        let first = self.levels[0][0].output_shape(Shape::new(image.height(), image.width(), 3));
        assert_eq!(
            self.levels[0][1].output_shape(first),
            ws.levels[0].1,
            "the pyramid workspace was planned for another image size"
        );
        let normalization = InputNormalization::imagenet();
        let mut shape =
            self.levels[0][0].forward_image(isa, image, &normalization, &mut ws.scratch);
        let cs = &mut ws.conv_scratch[..];
        let first = &ws.scratch[..shape.len()];
        shape = self.levels[0][1].forward(isa, first, shape, &mut ws.levels[0].0, cs);
        for level in 1..4 {
            let (done, rest) = ws.levels.split_at_mut(level);
            let input = &done[level - 1].0[..shape.len()];
            let a = self.levels[level][0].forward(isa, input, shape, &mut ws.scratch, cs);
            let a_out = &ws.scratch[..a.len()];
            shape = self.levels[level][1].forward(isa, a_out, a, &mut rest[0].0, cs);
        }
    }
}

/// The flow decoder of one level.
#[derive(Clone, Debug)]
struct Decoder {
    level: usize,
    convs: [Conv3x3; 5],
    predict_flow: Conv3x3,
    upsample: Option<(Deconv, Deconv)>,
}

/// The tightly coupled flow decoders (`flow.`).
#[derive(Clone, Debug)]
pub struct TightFlow {
    /// Levels 4, 3, 2.
    decoders: Vec<Decoder>,
}

/// Decoder input channels at `level`: the cost volume, and below the coarsest level CAM-60's
/// features, the upsampled flow and the upsampled decoder features.
fn decoder_inputs(level: usize) -> usize {
    let cost = cost_volume_channels(MAX_DISPLACEMENT);
    if level == COARSEST_LEVEL {
        cost
    } else {
        cost + PYRAMID_CHANNELS[level - 1] + 4
    }
}

impl TightFlow {
    /// Loads `conv{l}_{i}`, `predict_flow{l}`, `deconv{l}`, `upfeat{l}` for levels 4 … 2 under
    /// `w` (e.g. `root.pp("flow")`).
    pub fn load(w: &Weights<'_>) -> Result<TightFlow, WeightLoadError> {
        let mut decoders = Vec::with_capacity(3);
        for level in (FINEST_LEVEL..=COARSEST_LEVEL).rev() {
            let mut cin = decoder_inputs(level);
            let mut convs = Vec::with_capacity(5);
            for (i, &cout) in DECODER_CHANNELS.iter().enumerate() {
                convs.push(Conv3x3::load_leaky(
                    &w.pp(format!("conv{level}_{i}")),
                    cin,
                    cout,
                    1,
                    1,
                )?);
                cin = cout;
            }
            let predict_flow =
                Conv3x3::load_predict_flow(&w.pp(format!("predict_flow{level}")), cin)?;
            let upsample = if level > FINEST_LEVEL {
                Some((
                    Deconv::load(&w.pp(format!("deconv{level}")), 2, 2)?,
                    Deconv::load(&w.pp(format!("upfeat{level}")), cin, 2)?,
                ))
            } else {
                None
            };
            decoders.push(Decoder {
                level,
                convs: convs.try_into().expect("five convs"),
                predict_flow,
                upsample,
            });
        }
        Ok(TightFlow { decoders })
    }

    /// Plans the join's part for CAM-60 pyramids of `pyramid`'s sizes, CAM-120 backbone
    /// features of `backbone120`'s sizes, and `stage_one`.
    pub fn workspace(
        &self,
        pyramid: &PyramidWorkspace,
        backbone120: &BackboneWorkspace,
        stage_one: StageOneHomography,
    ) -> TightJoinWorkspace {
        let shapes: [Shape; 3] = std::array::from_fn(|i| pyramid.level(i + FINEST_LEVEL).1);
        let warped = std::array::from_fn(|i| AlignedBuf::zeros(shapes[i].len()));
        let maps = std::array::from_fn(|i| Correspondence::new(shapes[i].h, shapes[i].w));
        let seg_shapes = std::array::from_fn(|i| backbone120.feature(SEG_FEATURES[i]).1);
        let max = |f: &dyn Fn(usize, Shape) -> usize| {
            shapes
                .iter()
                .enumerate()
                .map(|(i, s)| f(i + FINEST_LEVEL, *s))
                .max()
                .unwrap_or(0)
        };
        let x_len = max(&|level, s| s.h * s.w * decoder_inputs(level));
        let chain_len = max(&|_, s| s.h * s.w * DECODER_CHANNELS.iter().max().unwrap_or(&0));
        let pixels = max(&|_, s| s.h * s.w);
        let finest = shapes[0];
        let conv_scratch = self
            .decoders
            .iter()
            .flat_map(|d| d.convs.iter().chain([&d.predict_flow]))
            .map(Conv3x3::scratch_len)
            .max();
        TightJoinWorkspace {
            stage_one,
            shapes,
            seg_shapes,
            maps,
            warped,
            target: AlignedBuf::zeros(max(&|_, s| s.len())),
            x: AlignedBuf::zeros(x_len),
            chain: [AlignedBuf::zeros(chain_len), AlignedBuf::zeros(chain_len)],
            flow: AlignedBuf::zeros(2 * pixels),
            up_full: [AlignedBuf::zeros(8 * pixels), AlignedBuf::zeros(8 * pixels)],
            up_flow: AlignedBuf::zeros(2 * pixels),
            up_feat: AlignedBuf::zeros(2 * pixels),
            grid_flow: AlignedBuf::zeros(finest.h * finest.w * 2),
            grid_shape: finest.with_channels(2),
            conv_scratch: AlignedBuf::zeros(conv_scratch.unwrap_or(0)),
        }
    }

    /// Warps the CAM-120 backbone features onto CAM-60's pyramid grids and runs the decoders;
    /// the flow on CAM-60's 1/4 grid (in that grid's pixels) is then `ws.grid_flow()`.
    ///
    /// # Panics
    /// If a workspace was planned for other sizes.
    pub fn forward(
        &self,
        isa: Isa,
        pyramid: &PyramidWorkspace,
        backbone120: &BackboneWorkspace,
        ws: &mut TightJoinWorkspace,
    ) {
        let _span = tracing::trace_span!("tight_flow").entered();
        for i in 0..3 {
            let (features, shape) = backbone120.feature(SEG_FEATURES[i]);
            assert_eq!(shape, ws.seg_shapes[i], "CAM-120 workspace of another size");
            assert_eq!(
                pyramid.level(i + FINEST_LEVEL).1,
                ws.shapes[i],
                "CAM-60 pyramid of another size"
            );
            map_60_to_120(&ws.stage_one, None, (shape.h, shape.w), &mut ws.maps[i]);
            warp_features(features, shape, &ws.maps[i], &mut ws.warped[i]);
        }
        let cost = cost_volume_channels(MAX_DISPLACEMENT);
        let mut up_shape = Shape::new(0, 0, 2);
        for decoder in &self.decoders {
            let level = decoder.level;
            let _span = tracing::trace_span!("tight_flow.level", level).entered();
            let i = level - FINEST_LEVEL;
            let feat = ws.shapes[i];
            let pixels = feat.h * feat.w;
            let c1 = &pyramid.level(level).0[..feat.len()];
            let total = decoder_inputs(level);
            let x = &mut ws.x[..pixels * total];
            let target: &[f32] = if level == COARSEST_LEVEL {
                &ws.warped[i]
            } else {
                // The upsampled flow and features of the coarser level, cropped to this one.
                crop(
                    &ws.up_full[0],
                    up_shape,
                    feat.h,
                    feat.w,
                    &mut ws.up_flow[..2 * pixels],
                );
                crop(
                    &ws.up_full[1],
                    up_shape,
                    feat.h,
                    feat.w,
                    &mut ws.up_feat[..2 * pixels],
                );
                let scale = DIV_FLOW / (1u32 << level) as f32;
                backward_warp(
                    isa,
                    &ws.warped[i],
                    feat,
                    &ws.up_flow[..2 * pixels],
                    scale,
                    &mut ws.target[..feat.len()],
                );
                &ws.target[..feat.len()]
            };
            cost_volume(
                isa,
                c1,
                target,
                feat,
                MAX_DISPLACEMENT,
                x,
                CostVolumeOut {
                    stride: total,
                    offset: 0,
                },
                LEAKY,
            );
            if level < COARSEST_LEVEL {
                copy_into_channels(isa, x, total, cost, c1, feat.c);
                copy_into_channels(isa, x, total, cost + feat.c, &ws.up_flow[..2 * pixels], 2);
                copy_into_channels(
                    isa,
                    x,
                    total,
                    cost + feat.c + 2,
                    &ws.up_feat[..2 * pixels],
                    2,
                );
            }
            let [a, b] = &mut ws.chain;
            let cs = &mut ws.conv_scratch[..];
            let mut shape = decoder.convs[0].forward(isa, x, feat.with_channels(total), a, cs);
            let (mut src, mut dst) = (a, b);
            for conv in &decoder.convs[1..] {
                shape = conv.forward(isa, &src[..shape.len()], shape, dst, cs);
                std::mem::swap(&mut src, &mut dst);
            }
            let out = &src[..shape.len()];
            let flow_shape = decoder
                .predict_flow
                .forward(isa, out, shape, &mut ws.flow, cs);
            if let Some((deconv, upfeat)) = &decoder.upsample {
                let [up_flow, up_feat] = &mut ws.up_full;
                up_shape = deconv.forward(isa, &ws.flow[..flow_shape.len()], flow_shape, up_flow);
                upfeat.forward(isa, out, shape, up_feat);
            }
        }
        let scale = DIV_FLOW / (1u32 << FINEST_LEVEL) as f32;
        for (out, v) in ws.grid_flow.iter_mut().zip(&ws.flow) {
            *out = v * scale;
        }
    }
}

/// Copies the top-left `height × width` pixels of `src` (`src_shape`, 2 channels) into `out`.
fn crop(src: &[f32], src_shape: Shape, height: usize, width: usize, out: &mut [f32]) {
    assert!(
        height <= src_shape.h && width <= src_shape.w,
        "cannot crop {}×{} to {height}×{width}",
        src_shape.h,
        src_shape.w
    );
    let c = src_shape.c;
    for y in 0..height {
        out[y * width * c..(y + 1) * width * c]
            .copy_from_slice(&src[y * src_shape.w * c..][..width * c]);
    }
}

/// The join's buffers of the tightly coupled flow, planned by [`TightFlow::workspace`].
#[derive(Debug)]
pub struct TightJoinWorkspace {
    stage_one: StageOneHomography,
    /// CAM-60's pyramid shapes of levels 2, 3, 4.
    shapes: [Shape; 3],
    /// The CAM-120 backbone features' shapes.
    seg_shapes: [Shape; 3],
    maps: [Correspondence; 3],
    /// The CAM-120 features on CAM-60's grids, levels 2, 3, 4.
    warped: [AlignedBuf; 3],
    /// `warped` backward-warped by the upsampled flow.
    target: AlignedBuf,
    x: AlignedBuf,
    chain: [AlignedBuf; 2],
    flow: AlignedBuf,
    /// The coarser level's upsampled flow and features (2h × 2w).
    up_full: [AlignedBuf; 2],
    up_flow: AlignedBuf,
    up_feat: AlignedBuf,
    grid_flow: AlignedBuf,
    grid_shape: Shape,
    /// The convolutions' scratch.
    conv_scratch: AlignedBuf,
}

impl TightJoinWorkspace {
    /// The last pass's flow on CAM-60's 1/4 grid, in that grid's pixels (NHWC, `(u, v)`).
    pub fn grid_flow(&self) -> (&[f32], Shape) {
        (&self.grid_flow, self.grid_shape)
    }

    /// The CAM-120 backbone feature of `level` (2 … 4) on CAM-60's grid of that level.
    pub fn warped120(&self, level: usize) -> (&[f32], Shape) {
        let i = level - FINEST_LEVEL;
        (&self.warped[i], self.shapes[i])
    }
}
