//! Layers shared by the models: convolutions with batch norm folded in at load, and
//! squeeze-excitation. Each is built from the PyTorch submodule it mirrors.

use crate::engine::Isa;
use crate::engine::kernels::Activation;
use crate::engine::kernels::conv::{Conv2dParams, Conv2dWeights};
use crate::engine::kernels::depthwise::{ChannelSums, DepthwiseParams, DepthwiseWeights};
use crate::engine::kernels::gemm::{Epilogue, PackedB, gemm, gemm_column_blocks, gemm_on_caller};
use crate::engine::kernels::stem::InputNormalization;
use crate::engine::weights::{WeightLoadError, Weights};
use crate::engine::{CameraImage, Shape};
use std::ops::Range;

/// [`gemm`] or [`gemm_on_caller`].
type GemmFn = fn(Isa, usize, &[f32], usize, &PackedB, &mut [f32], usize, &Epilogue<'_>);

/// `nn.BatchNorm2d` in inference form: `y = x · scale + shift` per channel.
#[derive(Clone, Debug)]
pub struct FoldedBatchNorm {
    scale: Vec<f64>,
    shift: Vec<f64>,
}

impl FoldedBatchNorm {
    /// Loads `weight`, `bias`, `running_mean`, `running_var` of a `BatchNorm2d(channels, eps)`.
    pub fn load(
        w: &Weights<'_>,
        channels: usize,
        eps: f64,
    ) -> Result<FoldedBatchNorm, WeightLoadError> {
        let gamma = w.get("weight", &[channels])?;
        let beta = w.get("bias", &[channels])?;
        let mean = w.get("running_mean", &[channels])?;
        let var = w.get("running_var", &[channels])?;
        let scale: Vec<f64> = gamma
            .iter()
            .zip(&var)
            .map(|(&g, &v)| g as f64 / (v as f64 + eps).sqrt())
            .collect();
        let shift = beta
            .iter()
            .zip(&mean)
            .zip(&scale)
            .map(|((&b, &m), &s)| b as f64 - m as f64 * s)
            .collect();
        Ok(FoldedBatchNorm { scale, shift })
    }

    /// Folds into a conv's weight (`[out][...]`, `per_out` values per output channel) and
    /// optional bias, returning the new weight and bias.
    pub fn fold(
        &self,
        weight: &[f32],
        bias: Option<&[f32]>,
        per_out: usize,
    ) -> (Vec<f32>, Vec<f32>) {
        let folded_weight = weight
            .chunks_exact(per_out)
            .zip(&self.scale)
            .flat_map(|(row, &s)| row.iter().map(move |&v| (v as f64 * s) as f32))
            .collect();
        let folded_bias = (0..self.scale.len())
            .map(|o| {
                let b = bias.map_or(0.0, |b| b[o] as f64);
                (b * self.scale[o] + self.shift[o]) as f32
            })
            .collect();
        (folded_weight, folded_bias)
    }
}

/// `Conv2dNormActivation` with a 1×1 kernel (`<prefix>.0` conv without bias, `<prefix>.1` BN),
/// run as a GEMM over pixels.
#[derive(Clone, Debug)]
pub struct PointwiseConvBn {
    weights: PackedB,
    bias: Vec<f32>,
    activation: Activation,
}

impl PointwiseConvBn {
    /// Loads `<w>.0.weight` `[out, in, 1, 1]` and the batch norm `<w>.1.*`.
    pub fn load(
        w: &Weights<'_>,
        in_channels: usize,
        out_channels: usize,
        bn_eps: f64,
        activation: Activation,
    ) -> Result<PointwiseConvBn, WeightLoadError> {
        let weight = w.pp(0).get("weight", &[out_channels, in_channels, 1, 1])?;
        let bn = FoldedBatchNorm::load(&w.pp(1), out_channels, bn_eps)?;
        let (weight, bias) = bn.fold(&weight, None, in_channels);
        Ok(PointwiseConvBn {
            weights: PackedB::from_conv1x1(out_channels, in_channels, &weight),
            bias,
            activation,
        })
    }

    /// Input channels.
    pub fn in_channels(&self) -> usize {
        self.weights.k()
    }

    /// Output channels.
    pub fn out_channels(&self) -> usize {
        self.weights.n()
    }

    /// The packed weights, e.g. to fold a per-frame channel scale into a copy.
    pub fn weights(&self) -> &PackedB {
        &self.weights
    }

    /// Output channels `range` of this layer alone (same input and activation).
    ///
    /// # Panics
    /// If `range` is empty or reaches past the output channels.
    pub fn select_outputs(&self, range: Range<usize>) -> PointwiseConvBn {
        assert!(
            !range.is_empty() && range.end <= self.out_channels(),
            "outputs {range:?} of a 1×1 conv with {} outputs",
            self.out_channels()
        );
        let first = range.start;
        PointwiseConvBn {
            weights: PackedB::from_fn(self.in_channels(), range.len(), |p, j| {
                self.weights.get(p, first + j)
            }),
            bias: self.bias[range].to_vec(),
            activation: self.activation,
        }
    }

    /// `out = act(conv(input)) [+ residual]` where the input's channels are stored as
    /// `blocks` slices of `pixels × (in / blocks)` values, `block_stride` apart (the depthwise
    /// output of a block computed channel slice by channel slice); the same bits as
    /// [`forward`](Self::forward) on the reassembled input.
    pub fn forward_column_blocks(
        &self,
        isa: Isa,
        input: &[f32],
        blocks: usize,
        block_stride: usize,
        pixels: usize,
        out: &mut [f32],
        residual: Option<&[f32]>,
        weights: Option<&PackedB>,
    ) {
        gemm_column_blocks(
            isa,
            pixels,
            input,
            blocks,
            block_stride,
            weights.unwrap_or(&self.weights),
            out,
            self.out_channels(),
            &self.epilogue(residual),
        );
    }

    /// `out = act(conv(input)) [+ residual]` over `pixels` pixels, using `weights` in place of
    /// the layer's own (same shape; a squeeze-excitation-scaled copy) when given.
    pub fn forward(
        &self,
        isa: Isa,
        input: &[f32],
        pixels: usize,
        out: &mut [f32],
        residual: Option<&[f32]>,
        weights: Option<&PackedB>,
    ) {
        self.run(isa, input, pixels, out, residual, weights, gemm);
    }

    /// [`forward`](Self::forward) on the caller's thread only (for passes in row bands that
    /// split the work among threads themselves); the same bits.
    pub fn forward_on_caller(
        &self,
        isa: Isa,
        input: &[f32],
        pixels: usize,
        out: &mut [f32],
        residual: Option<&[f32]>,
        weights: Option<&PackedB>,
    ) {
        self.run(isa, input, pixels, out, residual, weights, gemm_on_caller);
    }

    fn run(
        &self,
        isa: Isa,
        input: &[f32],
        pixels: usize,
        out: &mut [f32],
        residual: Option<&[f32]>,
        weights: Option<&PackedB>,
        gemm: GemmFn,
    ) {
        let weights = weights.unwrap_or(&self.weights);
        let (k, n) = (self.in_channels(), self.out_channels());
        gemm(
            isa,
            pixels,
            input,
            k,
            weights,
            out,
            n,
            &self.epilogue(residual),
        );
    }

    /// Bias and activation of this layer, plus `residual` (`n` values a pixel) when given.
    fn epilogue<'a>(&'a self, residual: Option<&'a [f32]>) -> Epilogue<'a> {
        let n = self.out_channels();
        Epilogue {
            bias: Some(&self.bias),
            activation: self.activation,
            residual: residual.map(|r| (r, n)),
        }
    }
}

/// `Conv2dNormActivation` with `groups = channels` (`<prefix>.0` conv, `<prefix>.1` BN).
#[derive(Debug)]
pub struct DepthwiseConvBn {
    weights: DepthwiseWeights,
    params: DepthwiseParams,
    activation: Activation,
}

impl DepthwiseConvBn {
    /// Loads `<w>.0.weight` `[c, 1, k, k]` and the batch norm `<w>.1.*`.
    pub fn load(
        w: &Weights<'_>,
        channels: usize,
        params: DepthwiseParams,
        bn_eps: f64,
        activation: Activation,
    ) -> Result<DepthwiseConvBn, WeightLoadError> {
        let k = params.kernel;
        let weight = w.pp(0).get("weight", &[channels, 1, k, k])?;
        let bn = FoldedBatchNorm::load(&w.pp(1), channels, bn_eps)?;
        let (weight, bias) = bn.fold(&weight, None, k * k);
        Ok(DepthwiseConvBn {
            weights: DepthwiseWeights::from_pytorch(channels, k, &weight, Some(&bias)),
            params,
            activation,
        })
    }

    /// The output shape for `input`, if the input is large enough.
    pub fn output_shape(&self, input: Shape) -> Option<Shape> {
        self.params.output_shape(input)
    }

    /// The convolution's geometry.
    pub fn params(&self) -> &DepthwiseParams {
        &self.params
    }

    /// Channels `range` of this layer alone (same geometry and activation).
    pub fn select_channels(&self, range: Range<usize>) -> DepthwiseConvBn {
        DepthwiseConvBn {
            weights: self.weights.select_channels(range),
            params: self.params,
            activation: self.activation,
        }
    }

    /// Output rows `[oy0, …)` of [`forward`](Self::forward) from a window of input rows
    /// starting at row `window_row0`, on the caller's thread
    /// ([`depthwise_rows`](crate::engine::kernels::depthwise::depthwise_rows)); with `sums`, the
    /// rows' channel sums are added to it (from its channel `sums.1` on, for a channel slice).
    pub fn forward_rows(
        &self,
        isa: Isa,
        window: &[f32],
        window_row0: usize,
        in_shape: Shape,
        out_rows: &mut [f32],
        out_shape: Shape,
        oy0: usize,
        sums: Option<(&ChannelSums, usize)>,
    ) {
        crate::engine::kernels::depthwise::depthwise_rows(
            isa,
            window,
            window_row0,
            in_shape,
            &self.weights,
            &self.params,
            out_rows,
            out_shape,
            oy0,
            self.activation,
            sums,
        );
    }

    /// `out = act(dwconv(input))`; with `channel_sums`, also the per-channel sums of `out`.
    pub fn forward(
        &self,
        isa: Isa,
        input: &[f32],
        in_shape: Shape,
        out: &mut [f32],
        out_shape: Shape,
        channel_sums: Option<&mut [f32]>,
    ) {
        crate::engine::kernels::depthwise::depthwise_conv(
            isa,
            input,
            in_shape,
            &self.weights,
            &self.params,
            out,
            out_shape,
            self.activation,
            channel_sums,
        );
    }
}

/// The stem `Conv2dNormActivation(3, c, 3, stride 2)` reading camera bytes directly (RGB8, BGR8
/// or NV12), with the colour conversion and the ImageNet normalisation applied as the bytes are
/// read.
#[derive(Debug)]
pub struct RgbStemConvBn {
    weights: Conv2dWeights,
    params: Conv2dParams,
    out_channels: usize,
    activation: Activation,
}

/// torchvision's ImageNet normalisation: `(byte / 255 − mean) / std` per RGB channel.
pub fn imagenet_normalization() -> InputNormalization {
    const MEAN: [f64; 3] = [0.485, 0.456, 0.406];
    const STD: [f64; 3] = [0.229, 0.224, 0.225];
    InputNormalization {
        scale: [0, 1, 2].map(|c| (1.0 / (255.0 * STD[c])) as f32),
        shift: [0, 1, 2].map(|c| (-MEAN[c] / STD[c]) as f32),
    }
}

impl RgbStemConvBn {
    /// Loads `<w>.0.weight` `[out, 3, k, k]` and the batch norm `<w>.1.*`.
    pub fn load(
        w: &Weights<'_>,
        out_channels: usize,
        params: Conv2dParams,
        bn_eps: f64,
        activation: Activation,
    ) -> Result<RgbStemConvBn, WeightLoadError> {
        let (kh, kw) = (params.kernel_h, params.kernel_w);
        let weight = w.pp(0).get("weight", &[out_channels, 3, kh, kw])?;
        let bn = FoldedBatchNorm::load(&w.pp(1), out_channels, bn_eps)?;
        let (weight, bias) = bn.fold(&weight, None, 3 * kh * kw);
        Ok(RgbStemConvBn {
            weights: Conv2dWeights::from_pytorch(out_channels, 3, &params, &weight, Some(&bias)),
            params,
            out_channels,
            activation,
        })
    }

    /// The output shape for an image of `height × width`.
    pub fn output_shape(&self, height: usize, width: usize) -> Option<Shape> {
        self.params
            .output_shape(Shape::new(height, width, 3), self.out_channels)
    }

    /// Converts, normalises and convolves `image` into `out`.
    pub fn forward(&self, isa: Isa, image: &CameraImage<'_>, out: &mut [f32], out_shape: Shape) {
        crate::engine::kernels::stem::conv2d_from_image(
            isa,
            image,
            &imagenet_normalization(),
            &self.weights,
            &self.params,
            out,
            out_shape,
            self.activation,
        );
    }
}

/// torchvision's `SqueezeExcitation`: global average pool → `fc1` (1×1, bias) → ReLU →
/// `fc2` (1×1, bias) → `scale_activation`, giving one scale per channel.
#[derive(Clone, Debug)]
pub struct SqueezeExcitation {
    channels: usize,
    squeeze: usize,
    /// `fc1` as a `channels × squeeze` GEMM operand, `fc2` as `squeeze × channels`.
    fc1: PackedB,
    fc1_bias: Vec<f32>,
    fc2: PackedB,
    fc2_bias: Vec<f32>,
    scale_activation: Activation,
}

impl SqueezeExcitation {
    /// Loads `<w>.fc1.{weight,bias}` `[squeeze, c, 1, 1]` and `<w>.fc2.*` `[c, squeeze, 1, 1]`.
    pub fn load(
        w: &Weights<'_>,
        channels: usize,
        squeeze: usize,
        scale_activation: Activation,
    ) -> Result<SqueezeExcitation, WeightLoadError> {
        let fc1_weight = w.pp("fc1").get("weight", &[squeeze, channels, 1, 1])?;
        let fc2_weight = w.pp("fc2").get("weight", &[channels, squeeze, 1, 1])?;
        Ok(SqueezeExcitation {
            channels,
            squeeze,
            fc1: PackedB::from_conv1x1(squeeze, channels, &fc1_weight),
            fc1_bias: w.pp("fc1").get("bias", &[squeeze])?,
            fc2: PackedB::from_conv1x1(channels, squeeze, &fc2_weight),
            fc2_bias: w.pp("fc2").get("bias", &[channels])?,
            scale_activation,
        })
    }

    /// Channels scaled.
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// Width of the bottleneck.
    pub fn squeeze_channels(&self) -> usize {
        self.squeeze
    }

    /// Per-channel scales from per-channel means; `hidden` holds `squeeze` values of scratch.
    ///
    /// Both layers are one-row GEMMs on the caller's thread (as scalar dot products, one
    /// serial chain of additions each, they took ~0.25 ms per 960-channel block on Zen 3,
    /// about 1 % of the network).
    ///
    /// # Panics
    /// If `means` or `scales` hold fewer than `channels` values, or `hidden` fewer than
    /// `squeeze`.
    pub fn scales(&self, isa: Isa, means: &[f32], hidden: &mut [f32], scales: &mut [f32]) {
        let (c, s) = (self.channels, self.squeeze);
        let fc1 = Epilogue {
            bias: Some(&self.fc1_bias),
            activation: Activation::Relu,
            residual: None,
        };
        gemm_on_caller(isa, 1, &means[..c], c, &self.fc1, &mut hidden[..s], s, &fc1);
        let fc2 = Epilogue {
            bias: Some(&self.fc2_bias),
            activation: self.scale_activation,
            residual: None,
        };
        gemm_on_caller(
            isa,
            1,
            &hidden[..s],
            s,
            &self.fc2,
            &mut scales[..c],
            c,
            &fc2,
        );
    }
}

/// torchvision's `_make_divisible`: rounds `v` to the nearest multiple of `divisor`, never more
/// than 10% below `v`.
pub fn make_divisible(v: usize, divisor: usize) -> usize {
    let rounded = ((v + divisor / 2) / divisor * divisor).max(divisor);
    if (rounded as f64) < 0.9 * v as f64 {
        rounded + divisor
    } else {
        rounded
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn make_divisible_matches_torchvision() {
        assert_eq!(make_divisible(72 / 4, 8), 24);
        assert_eq!(make_divisible(120 / 4, 8), 32);
        assert_eq!(make_divisible(480 / 4, 8), 120);
        assert_eq!(make_divisible(672 / 4, 8), 168);
        assert_eq!(make_divisible(960 / 4, 8), 240);
        assert_eq!(make_divisible(3, 8), 8);
    }

    /// Folding the squeeze-excitation scales into the projection's weight rows computes
    /// `project(x · s)`, the order torchvision uses.
    #[test]
    fn se_scales_folded_into_projection_equal_scaling_the_input() {
        let (pixels, c, n) = (37, 24, 10);
        let x: Vec<f32> = (0..pixels * c)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) / 25.0)
            .collect();
        let weight: Vec<f32> = (0..n * c)
            .map(|i| ((i * 53 % 97) as f32 - 48.0) / 60.0)
            .collect();
        let scales: Vec<f32> = (0..c).map(|i| (i as f32 + 1.0) / c as f32).collect();
        let layer = PointwiseConvBn {
            weights: PackedB::from_conv1x1(n, c, &weight),
            bias: (0..n).map(|j| j as f32 * 0.1).collect(),
            activation: Activation::None,
        };
        for isa in Isa::all_supported() {
            let mut scaled_input = x.clone();
            crate::engine::kernels::elementwise::scale_channels(isa, &mut scaled_input, c, &scales);
            let mut expected = vec![0.0; pixels * n];
            layer.forward(isa, &scaled_input, pixels, &mut expected, None, None);

            let mut folded = layer.weights().clone();
            folded.assign_scaled_rows(layer.weights(), &scales);
            let mut got = vec![0.0; pixels * n];
            layer.forward(isa, &x, pixels, &mut got, None, Some(&folded));
            for (g, e) in got.iter().zip(&expected) {
                assert!(
                    (g - e).abs() <= 1e-5 * (1.0 + e.abs()),
                    "{:?}: {g} vs {e}",
                    isa.level()
                );
            }
        }
    }

    #[test]
    fn imagenet_normalization_maps_bytes_like_torchvision() {
        let n = imagenet_normalization();
        let byte = 200.0f32;
        let expected = (200.0 / 255.0 - 0.456) / 0.224;
        assert!((byte * n.scale[1] + n.shift[1] - expected).abs() < 1e-6);
    }
}
