//! PWC-Net optical flow (Sun et al., CVPR 2018) with the canonical NVlabs weight names, as
//! ptlflow's `pwcnet` / `pwcdcnet` and `train/semshare_train/pwcnet.py`.
//!
//! - Feature pyramid: `conv{l}a` (stride 2), `conv{l}aa`, `conv{l}b` for levels 1 … 5, and
//!   `conv6aa` (stride 2), `conv6a`, `conv6b` for level 6 (NVlabs' naming), each a 3×3 conv
//!   with LeakyReLU(0.1).
//! - Per level `l` from 6 down to the finest: cost volume of the image-1 features against the
//!   image-2 features backward-warped by the upsampled flow of level `l+1` (scaled by 20/2^l),
//!   LeakyReLU; decoder `conv{l}_0` … `conv{l}_4` over `[cost, features₁, up_flow, up_feat]`
//!   (densely connected or a chain); `predict_flow{l}`; `deconv{l}` and `upfeat{l}` (4×4
//!   transposed convs) feed the next level.
//! - Optional context network `dc_conv1` … `dc_conv7` (dilations 1, 2, 4, 8, 16, 1) adds a
//!   residual to the finest flow.
//!
//! Dense decoders write every conv's output into its channel range of one wide buffer laid out
//! as ptlflow concatenates (`x = cat(conv(x), x)`: the newest features first), so no
//! concatenation is ever copied. All buffers are planned by [`PwcNet::workspace`];
//! [`PwcNet::forward`] and [`PwcNet::flow_rgb8`] allocate nothing.

mod config;

pub use config::{
    CONTEXT_DILATIONS, DIV_FLOW, MAX_DISPLACEMENT, OUTPUT_STRIDE, PwcConfig, PwcConfigError,
    network_size,
};

use crate::engine::kernels::conv::{Conv2dParams, Conv2dWeights, conv2d, conv2d_concat};
pub use crate::engine::kernels::correlation::cost_volume_channels;
use crate::engine::kernels::correlation::{CostVolumeOut, cost_volume};
use crate::engine::kernels::deconv::{ConvTranspose2dWeights, conv_transpose_4x4_s2};
use crate::engine::kernels::elementwise::{add_in_place, copy_into_channels};
use crate::engine::kernels::resize::resize_bilinear;
use crate::engine::kernels::stem::{InputNormalization, conv2d_from_image};
use crate::engine::kernels::warp::backward_warp;
use crate::engine::kernels::{Activation, AlignedBuf};
use crate::engine::weights::{WeightFile, WeightLoadError, Weights};
use crate::engine::{CameraImage, Isa, Rgb8Image, Shape};
use crate::model::ModelLoadError;

use config::COARSEST_LEVEL;

/// PWC-Net's activation after every conv but the flow predictors.
const LEAKY: Activation = Activation::LeakyRelu(0.1);

/// A 3×3 convolution with bias (`nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation)`)
/// and a fused activation.
#[derive(Clone, Debug)]
pub(crate) struct Conv3x3 {
    weights: Conv2dWeights,
    params: Conv2dParams,
    activation: Activation,
}

impl Conv3x3 {
    /// `nn.Conv2d` at `w` (`w.weight` `[cout, cin, 3, 3]`, `w.bias` `[cout]`).
    fn load(
        w: &Weights<'_>,
        cin: usize,
        cout: usize,
        stride: usize,
        dilation: usize,
        activation: Activation,
    ) -> Result<Conv3x3, WeightLoadError> {
        let params = Conv2dParams::square(3, stride, dilation, dilation);
        let weight = w.get("weight", &[cout, cin, 3, 3])?;
        let bias = w.get("bias", &[cout])?;
        Ok(Conv3x3 {
            weights: Conv2dWeights::from_pytorch(cout, cin, &params, &weight, Some(&bias)),
            params,
            activation,
        })
    }

    /// NVlabs' `conv(...)`: `Sequential(Conv2d, LeakyReLU(0.1))`, keys `w.0.weight`, `w.0.bias`.
    pub(crate) fn load_leaky(
        w: &Weights<'_>,
        cin: usize,
        cout: usize,
        stride: usize,
        dilation: usize,
    ) -> Result<Conv3x3, WeightLoadError> {
        Conv3x3::load(&w.pp(0), cin, cout, stride, dilation, LEAKY)
    }

    /// NVlabs' `predict_flow(cin)`: a plain `Conv2d(cin, 2, 3, 1, 1)`.
    pub(crate) fn load_predict_flow(
        w: &Weights<'_>,
        cin: usize,
    ) -> Result<Conv3x3, WeightLoadError> {
        Conv3x3::load(w, cin, 2, 1, 1, Activation::None)
    }

    pub(crate) fn output_shape(&self, input: Shape) -> Shape {
        self.params
            .output_shape(input, self.weights.out_channels())
            .expect("3×3 convs padded by their dilation have outputs for any non-empty input")
    }

    /// The conv on a camera image read in place (normalised by `normalization`), for a first
    /// layer; see [`conv2d_from_image`].
    pub(crate) fn forward_image(
        &self,
        isa: Isa,
        image: &CameraImage<'_>,
        normalization: &InputNormalization,
        out: &mut [f32],
    ) -> Shape {
        let out_shape = self.output_shape(Shape::new(image.height(), image.width(), 3));
        conv2d_from_image(
            isa,
            image,
            normalization,
            &self.weights,
            &self.params,
            &mut out[..out_shape.len()],
            out_shape,
            self.activation,
        );
        out_shape
    }

    /// The conv, with `scratch` of at least [`scratch_len`](Self::scratch_len) values.
    pub(crate) fn forward(
        &self,
        isa: Isa,
        input: &[f32],
        in_shape: Shape,
        out: &mut [f32],
        scratch: &mut [f32],
    ) -> Shape {
        let out_shape = self.output_shape(in_shape);
        conv2d(
            isa,
            input,
            in_shape,
            &self.weights,
            &self.params,
            &mut out[..out_shape.len()],
            out_shape,
            self.activation,
            scratch,
        );
        out_shape
    }

    /// Scratch values [`forward`](Self::forward) needs at any image size.
    pub(crate) fn scratch_len(&self) -> usize {
        self.weights.scratch_len()
    }
}

/// NVlabs' `deconv(cin, cout)`: `ConvTranspose2d(cin, cout, 4, 2, 1)` with bias, no activation.
#[derive(Clone, Debug)]
pub(crate) struct Deconv {
    weights: ConvTranspose2dWeights,
}

impl Deconv {
    pub(crate) fn load(
        w: &Weights<'_>,
        cin: usize,
        cout: usize,
    ) -> Result<Deconv, WeightLoadError> {
        let weight = w.get("weight", &[cin, cout, 4, 4])?;
        let bias = w.get("bias", &[cout])?;
        Ok(Deconv {
            weights: ConvTranspose2dWeights::from_pytorch(cin, cout, &weight, Some(&bias)),
        })
    }

    pub(crate) fn forward(
        &self,
        isa: Isa,
        input: &[f32],
        in_shape: Shape,
        out: &mut [f32],
    ) -> Shape {
        let out_shape = Shape::new(2 * in_shape.h, 2 * in_shape.w, self.weights.out_channels());
        conv_transpose_4x4_s2(
            isa,
            &input[..in_shape.len()],
            in_shape,
            &self.weights,
            &mut out[..out_shape.len()],
            out_shape,
            Activation::None,
        );
        out_shape
    }
}

/// The six-level feature pyramid, shared by both images.
#[derive(Clone, Debug)]
struct FeaturePyramid {
    /// Level `l` at index `l − 1`: its three convs in execution order.
    levels: [[Conv3x3; 3]; 6],
}

impl FeaturePyramid {
    fn load(w: &Weights<'_>, cfg: &PwcConfig) -> Result<FeaturePyramid, WeightLoadError> {
        let mut levels = Vec::with_capacity(6);
        for level in 1..=COARSEST_LEVEL {
            let cin = if level == 1 {
                3
            } else {
                cfg.pyramid_channels[level - 2]
            };
            let c = cfg.pyramid_channels[level - 1];
            // NVlabs names level 6's stride-2 conv `conv6aa` and its second `conv6a`.
            let (first, second) = if level < COARSEST_LEVEL {
                ("a", "aa")
            } else {
                ("aa", "a")
            };
            levels.push([
                Conv3x3::load_leaky(&w.pp(format!("conv{level}{first}")), cin, c, 2, 1)?,
                Conv3x3::load_leaky(&w.pp(format!("conv{level}{second}")), c, c, 1, 1)?,
                Conv3x3::load_leaky(&w.pp(format!("conv{level}b")), c, c, 1, 1)?,
            ]);
        }
        Ok(FeaturePyramid {
            levels: levels.try_into().expect("six levels"),
        })
    }

    /// Fills `features[l − 1]` with level `l` of `image` (`in_shape`), using `scratch` for
    /// the intermediate convs.
    fn forward(
        &self,
        isa: Isa,
        image: &[f32],
        in_shape: Shape,
        features: &mut [AlignedBuf; 6],
        scratch: &mut [AlignedBuf; 2],
        conv_scratch: &mut [f32],
    ) {
        let mut shape = in_shape;
        for (level, convs) in self.levels.iter().enumerate() {
            let _span = tracing::trace_span!("pwcnet.pyramid", level = level + 1).entered();
            let [s0, s1] = &mut *scratch;
            let (done, rest) = features.split_at_mut(level);
            let input: &[f32] = if level == 0 {
                image
            } else {
                &done[level - 1][..shape.len()]
            };
            let cs = &mut *conv_scratch;
            let a = convs[0].forward(isa, input, shape, s0, cs);
            let aa = convs[1].forward(isa, &s0[..a.len()], a, s1, cs);
            shape = convs[2].forward(isa, &s1[..aa.len()], aa, &mut rest[0], cs);
        }
    }
}

/// The flow decoder of one level.
#[derive(Clone, Debug)]
struct Decoder {
    level: usize,
    convs: [Conv3x3; 5],
    predict_flow: Conv3x3,
    /// `deconv{l}` (flow) and `upfeat{l}` (features) for the next finer level; absent at the
    /// finest level.
    upsample: Option<(Deconv, Deconv)>,
}

impl Decoder {
    fn load(w: &Weights<'_>, cfg: &PwcConfig, level: usize) -> Result<Decoder, WeightLoadError> {
        let inputs = cfg.decoder_conv_inputs(level);
        let mut convs = Vec::with_capacity(5);
        for (i, (&cin, &cout)) in inputs.iter().zip(&cfg.decoder_channels).enumerate() {
            convs.push(Conv3x3::load_leaky(
                &w.pp(format!("conv{level}_{i}")),
                cin,
                cout,
                1,
                1,
            )?);
        }
        let out = cfg.decoder_output_channels(level);
        let predict_flow = Conv3x3::load_predict_flow(&w.pp(format!("predict_flow{level}")), out)?;
        let upsample = if level > cfg.finest_level {
            Some((
                Deconv::load(&w.pp(format!("deconv{level}")), 2, 2)?,
                Deconv::load(&w.pp(format!("upfeat{level}")), out, 2)?,
            ))
        } else {
            None
        };
        Ok(Decoder {
            level,
            convs: convs.try_into().expect("five convs"),
            predict_flow,
            upsample,
        })
    }
}

/// The dilated context network refining the finest flow.
#[derive(Clone, Debug)]
struct ContextNetwork {
    convs: [Conv3x3; 6],
    predict: Conv3x3,
}

impl ContextNetwork {
    fn load(w: &Weights<'_>, cfg: &PwcConfig) -> Result<ContextNetwork, WeightLoadError> {
        let mut cin = cfg.decoder_output_channels(cfg.finest_level);
        let mut convs = Vec::with_capacity(6);
        for (i, (&cout, &dilation)) in cfg
            .context_channels
            .iter()
            .zip(&CONTEXT_DILATIONS)
            .enumerate()
        {
            convs.push(Conv3x3::load_leaky(
                &w.pp(format!("dc_conv{}", i + 1)),
                cin,
                cout,
                1,
                dilation,
            )?);
            cin = cout;
        }
        Ok(ContextNetwork {
            convs: convs.try_into().expect("six convs"),
            predict: Conv3x3::load_predict_flow(&w.pp("dc_conv7"), cin)?,
        })
    }
}

/// The configuration a weight file describes, read from its tensor shapes: pyramid channels
/// from `conv{l}a` / `conv6aa`, decoder widths from `conv6_{i}`, dense connections from
/// `conv6_1`'s input width, the finest level from the finest `predict_flow{l}`, the context
/// network from `dc_conv*`. `working_scale` is the default. Loading with the result still
/// checks every tensor.
pub fn detect_config(file: &WeightFile) -> Result<PwcConfig, ModelLoadError> {
    detect_config_in(file, "")
}

/// [`detect_config`] of the PWC-Net whose keys start with `prefix` (e.g. `"flow."` in a dual
/// model file).
pub fn detect_config_in(file: &WeightFile, prefix: &str) -> Result<PwcConfig, ModelLoadError> {
    let keys: Vec<(String, Vec<usize>)> = file
        .keys()
        .into_iter()
        .filter_map(|(k, s)| k.strip_prefix(prefix).map(|k| (k.to_owned(), s)))
        .collect();
    let shape = |key: &str| -> Result<Vec<usize>, ModelLoadError> {
        keys.iter()
            .find(|(k, _)| k == key)
            .map(|(_, s)| s.clone())
            .ok_or_else(|| {
                ModelLoadError::Architecture(format!(
                    "{}: no tensor `{prefix}{key}`, not an NVlabs PWC-Net",
                    file.path().display()
                ))
            })
    };
    let out_channels = |key: &str| -> Result<usize, ModelLoadError> {
        shape(key)?
            .first()
            .copied()
            .ok_or_else(|| ModelLoadError::Architecture(format!("`{key}` has no dimensions")))
    };
    let mut config = PwcConfig::nvlabs();
    for level in 1..=COARSEST_LEVEL {
        let name = if level == COARSEST_LEVEL {
            "conv6aa.0.weight".to_string()
        } else {
            format!("conv{level}a.0.weight")
        };
        config.pyramid_channels[level - 1] = out_channels(&name)?;
    }
    for i in 0..5 {
        config.decoder_channels[i] = out_channels(&format!("conv6_{i}.0.weight"))?;
    }
    let conv6_1_inputs = shape("conv6_1.0.weight")?.get(1).copied().unwrap_or(0);
    config.dense =
        conv6_1_inputs == cost_volume_channels(MAX_DISPLACEMENT) + config.decoder_channels[0];
    config.finest_level = (2..=COARSEST_LEVEL)
        .find(|level| {
            keys.iter()
                .any(|(k, _)| *k == format!("predict_flow{level}.weight"))
        })
        .ok_or_else(|| {
            ModelLoadError::Architecture(format!(
                "{}: no `{prefix}predict_flow{{2..6}}.weight`",
                file.path().display()
            ))
        })?;
    config.context = keys.iter().any(|(k, _)| k.starts_with("dc_conv"));
    if config.context {
        for i in 0..6 {
            config.context_channels[i] = out_channels(&format!("dc_conv{}.0.weight", i + 1))?;
        }
    }
    Ok(config)
}

/// PWC-Net, loaded from NVlabs-layout weights.
#[derive(Clone, Debug)]
pub struct PwcNet {
    config: PwcConfig,
    pyramid: FeaturePyramid,
    /// Levels 6 down to `finest_level`.
    decoders: Vec<Decoder>,
    context: Option<ContextNetwork>,
}

/// Buffers of one forward pass at one network input size, planned by [`PwcNet::workspace`].
#[derive(Debug)]
pub struct PwcWorkspace {
    height: usize,
    width: usize,
    /// Per image, level `l` features at index `l − 1`.
    features: [[AlignedBuf; 6]; 2],
    pyramid_scratch: [AlignedBuf; 2],
    /// The convolutions' scratch ([`PwcNet::conv_scratch_len`]).
    conv_scratch: AlignedBuf,
    /// The decoder input (dense: the whole concatenation).
    x: AlignedBuf,
    /// Chain decoders' conv outputs, alternately.
    chain: [AlignedBuf; 2],
    warped: AlignedBuf,
    flow: AlignedBuf,
    up_flow: AlignedBuf,
    up_feat: AlignedBuf,
    context: [AlignedBuf; 2],
    context_flow: AlignedBuf,
}

impl PwcWorkspace {
    /// The network input size this workspace was planned for.
    pub fn input_size(&self) -> (usize, usize) {
        (self.height, self.width)
    }
}

/// Buffers of [`PwcNet::flow_rgb8`] for one image size: the network input and the flow at the
/// image's resolution.
#[derive(Debug)]
pub struct FlowWorkspace {
    height: usize,
    width: usize,
    /// One image in `[0, 1]`, BGR, at its own size.
    image: AlignedBuf,
    /// The two network inputs.
    inputs: [AlignedBuf; 2],
    /// The flow at the network input size.
    upsampled: AlignedBuf,
    /// The result: `height × width × (u, v)` in pixels.
    flow: AlignedBuf,
    network: PwcWorkspace,
}

impl FlowWorkspace {
    /// The flow of the last [`PwcNet::flow_rgb8`]: `height × width` pixels of `(u, v)`.
    pub fn flow(&self) -> &[f32] {
        &self.flow
    }

    /// The network's workspace (its output of the last pass).
    pub fn network(&self) -> &PwcWorkspace {
        &self.network
    }
}

/// Why two images cannot be matched.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum FlowInputError {
    /// The images differ in size.
    #[error("the images differ in size: {0}×{1} and {2}×{3}")]
    SizeMismatch(usize, usize, usize, usize),
    /// The images are not the size the workspace was planned for.
    #[error("the workspace was planned for {expected:?} (height, width), the images are {found:?}")]
    WorkspaceSize {
        /// The workspace's size.
        expected: (usize, usize),
        /// The images' size.
        found: (usize, usize),
    },
}

impl PwcNet {
    /// Loads the network described by `config` from the NVlabs keys under `w` (`conv1a.0.weight`,
    /// …); every tensor must have the shape the configuration implies.
    pub fn load(w: &Weights<'_>, config: &PwcConfig) -> Result<PwcNet, ModelLoadError> {
        config
            .validate()
            .map_err(|err| ModelLoadError::Architecture(err.to_string()))?;
        let pyramid = FeaturePyramid::load(w, config)?;
        let decoders = (config.finest_level..=COARSEST_LEVEL)
            .rev()
            .map(|level| Decoder::load(w, config, level))
            .collect::<Result<Vec<_>, _>>()?;
        let context = if config.context {
            Some(ContextNetwork::load(w, config)?)
        } else {
            None
        };
        Ok(PwcNet {
            config: config.clone(),
            pyramid,
            decoders,
            context,
        })
    }

    /// Loads the whole file (the keys at its root) and fails on any tensor the configuration
    /// does not use.
    pub fn from_file(file: &WeightFile, config: &PwcConfig) -> Result<PwcNet, ModelLoadError> {
        let model = PwcNet::load(&file.root(), config)?;
        file.check_all_used()?;
        Ok(model)
    }

    /// The configuration the network was built with.
    pub fn config(&self) -> &PwcConfig {
        &self.config
    }

    fn level_shape(height: usize, width: usize, level: usize, channels: usize) -> Shape {
        Shape::new(height >> level, width >> level, channels)
    }

    /// Scratch values the largest of the network's convolutions needs ([`Conv3x3::scratch_len`]):
    /// the same at every input size.
    fn conv_scratch_len(&self) -> usize {
        let pyramid = self.pyramid.levels.iter().flatten();
        let decoders = self
            .decoders
            .iter()
            .flat_map(|d| d.convs.iter().chain([&d.predict_flow]));
        let context = self
            .context
            .iter()
            .flat_map(|c| c.convs.iter().chain([&c.predict]));
        pyramid
            .chain(decoders)
            .chain(context)
            .map(Conv3x3::scratch_len)
            .max()
            .unwrap_or(0)
    }

    /// Plans every buffer of [`forward`](Self::forward) for a `height × width` network input.
    ///
    /// # Panics
    /// If a side is zero or not a multiple of [`OUTPUT_STRIDE`].
    pub fn workspace(&self, height: usize, width: usize) -> PwcWorkspace {
        assert!(
            height > 0
                && width > 0
                && height.is_multiple_of(OUTPUT_STRIDE)
                && width.is_multiple_of(OUTPUT_STRIDE),
            "PWC-Net input {height}×{width} is not a non-zero multiple of {OUTPUT_STRIDE}"
        );
        let cfg = &self.config;
        let at = |level: usize, channels: usize| Self::level_shape(height, width, level, channels);
        let features = std::array::from_fn(|_| {
            std::array::from_fn(|i| AlignedBuf::zeros(at(i + 1, cfg.pyramid_channels[i]).len()))
        });
        let scratch_len = (1..=COARSEST_LEVEL)
            .map(|l| at(l, cfg.pyramid_channels[l - 1]).len())
            .max()
            .unwrap_or(0);
        let levels = cfg.finest_level..=COARSEST_LEVEL;
        let max_over = |f: &dyn Fn(usize) -> usize| levels.clone().map(f).max().unwrap_or(0);
        let x_len = max_over(&|l| {
            let channels = if cfg.dense {
                cfg.decoder_output_channels(l)
            } else {
                cfg.decoder_input_channels(l)
            };
            at(l, channels).len()
        });
        let chain_len = if cfg.dense {
            0
        } else {
            max_over(&|l| at(l, *cfg.decoder_channels.iter().max().unwrap_or(&0)).len())
        };
        let warped_len = max_over(&|l| at(l, cfg.pyramid_channels[l - 1]).len());
        let flow_len = at(cfg.finest_level, 2).len();
        let context_len = if cfg.context {
            at(
                cfg.finest_level,
                *cfg.context_channels.iter().max().unwrap_or(&0),
            )
            .len()
        } else {
            0
        };
        PwcWorkspace {
            height,
            width,
            features,
            pyramid_scratch: [
                AlignedBuf::zeros(scratch_len),
                AlignedBuf::zeros(scratch_len),
            ],
            conv_scratch: AlignedBuf::zeros(self.conv_scratch_len()),
            x: AlignedBuf::zeros(x_len),
            chain: [AlignedBuf::zeros(chain_len), AlignedBuf::zeros(chain_len)],
            warped: AlignedBuf::zeros(warped_len),
            flow: AlignedBuf::zeros(flow_len),
            up_flow: AlignedBuf::zeros(flow_len),
            up_feat: AlignedBuf::zeros(flow_len),
            context: [
                AlignedBuf::zeros(context_len),
                AlignedBuf::zeros(context_len),
            ],
            context_flow: AlignedBuf::zeros(if cfg.context { flow_len } else { 0 }),
        }
    }

    /// The network's output for two inputs of the workspace's size (NHWC, 3 channels, in the
    /// order and range the weights were trained on — ptlflow's `pwcnet`: BGR in `[0, 1]`):
    /// the flow at `finest_level` divided by [`DIV_FLOW`], `(h / 2^L) × (w / 2^L) × (u, v)`,
    /// with its shape.
    ///
    /// # Panics
    /// If an image does not hold the workspace's `height × width × 3` values.
    pub fn forward<'w>(
        &self,
        isa: Isa,
        image1: &[f32],
        image2: &[f32],
        ws: &'w mut PwcWorkspace,
    ) -> (&'w [f32], Shape) {
        let _span = tracing::trace_span!("pwcnet.forward").entered();
        let input = Shape::new(ws.height, ws.width, 3);
        assert_eq!(
            image1.len(),
            input.len(),
            "PWC-Net image 1 must be {input:?}"
        );
        assert_eq!(
            image2.len(),
            input.len(),
            "PWC-Net image 2 must be {input:?}"
        );
        let [f1, f2] = &mut ws.features;
        let cs = &mut ws.conv_scratch[..];
        self.pyramid
            .forward(isa, image1, input, f1, &mut ws.pyramid_scratch, cs);
        self.pyramid
            .forward(isa, image2, input, f2, &mut ws.pyramid_scratch, cs);
        let cfg = &self.config;
        let cost_channels = cost_volume_channels(MAX_DISPLACEMENT);
        let mut flow_shape = Shape::new(0, 0, 2);
        for decoder in &self.decoders {
            let level = decoder.level;
            let _span = tracing::trace_span!("pwcnet.level", level).entered();
            let c = cfg.pyramid_channels[level - 1];
            let feat = Self::level_shape(ws.height, ws.width, level, c);
            let od = cfg.decoder_input_channels(level);
            let new_channels: usize = cfg.decoder_channels.iter().sum();
            // Dense: [conv_4 | conv_3 | … | conv_0 | cost | f₁ | up_flow | up_feat]; chain: the
            // base [cost | f₁ | up_flow | up_feat] alone.
            let (total, base) = if cfg.dense {
                (od + new_channels, new_channels)
            } else {
                (od, 0)
            };
            let x_shape = Shape::new(feat.h, feat.w, total);
            let x = &mut ws.x[..x_shape.len()];
            let f1l = &ws.features[0][level - 1][..feat.len()];
            let f2l = &ws.features[1][level - 1][..feat.len()];
            let target: &[f32] = if level == COARSEST_LEVEL {
                f2l
            } else {
                let scale = DIV_FLOW / (1u32 << level) as f32;
                let up = &ws.up_flow[..feat.h * feat.w * 2];
                backward_warp(isa, f2l, feat, up, scale, &mut ws.warped[..feat.len()]);
                &ws.warped[..feat.len()]
            };
            cost_volume(
                isa,
                f1l,
                target,
                feat,
                MAX_DISPLACEMENT,
                x,
                CostVolumeOut {
                    stride: total,
                    offset: base,
                },
                LEAKY,
            );
            if level < COARSEST_LEVEL {
                let pixels = feat.h * feat.w;
                copy_into_channels(isa, x, total, base + cost_channels, f1l, c);
                let at = base + cost_channels + c;
                copy_into_channels(isa, x, total, at, &ws.up_flow[..2 * pixels], 2);
                copy_into_channels(isa, x, total, at + 2, &ws.up_feat[..2 * pixels], 2);
            }
            // The decoder; `out` is its output `x` and channel count.
            let (out, out_channels): (&[f32], usize) = if cfg.dense {
                let mut read_from = base;
                for (conv, &cout) in decoder.convs.iter().zip(&cfg.decoder_channels) {
                    let write_at = read_from - cout;
                    conv2d_concat(
                        isa,
                        x,
                        x_shape,
                        read_from..total,
                        write_at,
                        &conv.weights,
                        &conv.params,
                        conv.activation,
                        cs,
                    );
                    read_from = write_at;
                }
                (&ws.x[..x_shape.len()], total)
            } else {
                let [a, b] = &mut ws.chain;
                let mut shape = x_shape;
                let mut src: &mut AlignedBuf = a;
                let mut dst: &mut AlignedBuf = b;
                shape = decoder.convs[0].forward(isa, x, shape, src, cs);
                for conv in &decoder.convs[1..] {
                    shape = conv.forward(isa, &src[..shape.len()], shape, dst, cs);
                    std::mem::swap(&mut src, &mut dst);
                }
                (&src[..shape.len()], shape.c)
            };
            let out_shape = Shape::new(feat.h, feat.w, out_channels);
            flow_shape = decoder
                .predict_flow
                .forward(isa, out, out_shape, &mut ws.flow, cs);
            if let Some((deconv, upfeat)) = &decoder.upsample {
                deconv.forward(isa, &ws.flow, flow_shape, &mut ws.up_flow);
                upfeat.forward(isa, out, out_shape, &mut ws.up_feat);
            } else if let Some(context) = &self.context {
                let _span = tracing::trace_span!("pwcnet.context").entered();
                let [a, b] = &mut ws.context;
                let mut shape = context.convs[0].forward(isa, out, out_shape, a, cs);
                let (mut src, mut dst) = (a, b);
                for conv in &context.convs[1..] {
                    shape = conv.forward(isa, &src[..shape.len()], shape, dst, cs);
                    std::mem::swap(&mut src, &mut dst);
                }
                context
                    .predict
                    .forward(isa, &src[..shape.len()], shape, &mut ws.context_flow, cs);
                add_in_place(
                    isa,
                    &mut ws.flow[..flow_shape.len()],
                    &ws.context_flow[..flow_shape.len()],
                );
            }
        }
        (&ws.flow[..flow_shape.len()], flow_shape)
    }

    /// Plans [`flow_rgb8`](Self::flow_rgb8) for `height × width` images.
    ///
    /// # Panics
    /// If a side is zero.
    pub fn flow_workspace(&self, height: usize, width: usize) -> FlowWorkspace {
        assert!(height > 0 && width > 0, "empty image size {height}×{width}");
        let (nh, nw) = network_size(height, width);
        FlowWorkspace {
            height,
            width,
            image: AlignedBuf::zeros(height * width * 3),
            inputs: [
                AlignedBuf::zeros(nh * nw * 3),
                AlignedBuf::zeros(nh * nw * 3),
            ],
            upsampled: AlignedBuf::zeros(nh * nw * 2),
            flow: AlignedBuf::zeros(height * width * 2),
            network: self.workspace(nh, nw),
        }
    }

    /// The flow from image `a` to image `b` at their resolution, with ptlflow's `pwcnet`
    /// conventions: bytes / 255, channels flipped to BGR, bilinear resize (align_corners=True)
    /// to the next multiple of 64; the network's flow × 20, upsampled to the network input
    /// size and resized to the images' size (both bilinear, align_corners=True), then u scaled
    /// by `width / W₆₄` and v by `height / H₆₄`. The result is `ws.flow()`
    /// (`height × width × (u, v)`, pixels; image `b` at `(x + u, y + v)` matches `a` at
    /// `(x, y)`).
    pub fn flow_rgb8<'w>(
        &self,
        isa: Isa,
        a: Rgb8Image<'_>,
        b: Rgb8Image<'_>,
        ws: &'w mut FlowWorkspace,
    ) -> Result<&'w [f32], FlowInputError> {
        if (a.height(), a.width()) != (b.height(), b.width()) {
            return Err(FlowInputError::SizeMismatch(
                a.height(),
                a.width(),
                b.height(),
                b.width(),
            ));
        }
        if (a.height(), a.width()) != (ws.height, ws.width) {
            return Err(FlowInputError::WorkspaceSize {
                expected: (ws.height, ws.width),
                found: (a.height(), a.width()),
            });
        }
        let image_shape = Shape::new(ws.height, ws.width, 3);
        let (nh, nw) = ws.network.input_size();
        let net_shape = Shape::new(nh, nw, 3);
        for (image, input) in [a, b].into_iter().zip(&mut ws.inputs) {
            for y in 0..ws.height {
                let row = &image.data()[y * image.row_stride()..][..3 * ws.width];
                let dst = &mut ws.image[y * ws.width * 3..(y + 1) * ws.width * 3];
                for (px, rgb) in dst.chunks_exact_mut(3).zip(row.chunks_exact(3)) {
                    px[0] = f32::from(rgb[2]) / 255.0;
                    px[1] = f32::from(rgb[1]) / 255.0;
                    px[2] = f32::from(rgb[0]) / 255.0;
                }
            }
            resize_bilinear(isa, &ws.image, image_shape, input, net_shape, true);
        }
        let [in1, in2] = &ws.inputs;
        let (flow, flow_shape) = self.forward(isa, in1, in2, &mut ws.network);
        // ptlflow multiplies before interpolating; the network's buffer is reused in place.
        let flow_len = flow.len();
        let flow = &mut ws.network.flow[..flow_len];
        for v in flow.iter_mut() {
            *v *= DIV_FLOW;
        }
        let up_shape = Shape::new(nh, nw, 2);
        resize_bilinear(isa, flow, flow_shape, &mut ws.upsampled, up_shape, true);
        let out_shape = Shape::new(ws.height, ws.width, 2);
        resize_bilinear(isa, &ws.upsampled, up_shape, &mut ws.flow, out_shape, true);
        let scale_u = (ws.width as f64 / nw as f64) as f32;
        let scale_v = (ws.height as f64 / nh as f64) as f32;
        for uv in ws.flow.chunks_exact_mut(2) {
            uv[0] *= scale_u;
            uv[1] *= scale_v;
        }
        Ok(&ws.flow)
    }

    /// Multiply-accumulate operations ×2 of one [`forward`](Self::forward) at a
    /// `height × width` network input: every conv, transposed conv and cost volume (the
    /// warps, copies and additions are not counted).
    pub fn flops(&self, height: usize, width: usize) -> u64 {
        let cfg = &self.config;
        let pixels = |level: usize| ((height >> level) * (width >> level)) as u64;
        let conv =
            |level: usize, cin: usize, cout: usize| 2 * 9 * pixels(level) * (cin * cout) as u64;
        let mut total = 0u64;
        for level in 1..=COARSEST_LEVEL {
            let cin = if level == 1 {
                3
            } else {
                cfg.pyramid_channels[level - 2]
            };
            let c = cfg.pyramid_channels[level - 1];
            total += 2 * (conv(level, cin, c) + 2 * conv(level, c, c));
        }
        for level in cfg.finest_level..=COARSEST_LEVEL {
            let c = cfg.pyramid_channels[level - 1];
            total += 2 * pixels(level) * (cost_volume_channels(MAX_DISPLACEMENT) * c) as u64;
            for (cin, &cout) in cfg
                .decoder_conv_inputs(level)
                .iter()
                .zip(&cfg.decoder_channels)
            {
                total += conv(level, *cin, cout);
            }
            let out = cfg.decoder_output_channels(level);
            total += conv(level, out, 2);
            if level > cfg.finest_level {
                // A 4×4 stride-2 transposed conv: 4 taps per output pixel at level − 1.
                total += 2 * 4 * pixels(level - 1) * (2 * 2 + out * 2) as u64;
            }
        }
        if cfg.context {
            let mut cin = cfg.decoder_output_channels(cfg.finest_level);
            for &cout in &cfg.context_channels {
                total += conv(cfg.finest_level, cin, cout);
                cin = cout;
            }
            total += conv(cfg.finest_level, cin, 2);
        }
        total
    }
}
