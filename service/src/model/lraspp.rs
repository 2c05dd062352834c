//! torchvision's `lraspp_mobilenet_v3_large`: the dilated MobileNetV3-large backbone and the
//! LR-ASPP head, loaded from the model's own state dict (`backbone.*`, `classifier.*`).
//!
//! Head (`classifier.*`, batch norms with PyTorch's default `eps = 1e-5`):
//! `x = relu(bn(cbr.0(high)))`, `s = sigmoid(scale.1(avgpool(high)))`,
//! `logits = low_classifier(low) + high_classifier(upsample(x · s, size(low)))`,
//! all bilinear resizes with `align_corners = False`. The model's output is `logits`
//! upsampled to the input size; [`LrasppMobileNetV3::write_labels`] fuses that upsample with
//! the argmax.

use std::fmt;

use crate::engine::kernels::gemm::{Epilogue, PackedB, gemm, gemm_on_caller};
use crate::engine::kernels::pool::global_avg_pool;
use crate::engine::kernels::resize::{resize_bilinear, upsample_argmax};
use crate::engine::kernels::{Activation, AlignedBuf};
use crate::engine::weights::{WeightFile, WeightLoadError, Weights};
use crate::engine::{CameraImage, Isa, Shape};

use super::ModelLoadError;
use super::layers::PointwiseConvBn;
use super::mobilenet_v3::{BackboneStage, BackboneWorkspace, LAST_CHANNELS, MobileNetV3Large};

const LOW_CHANNELS: usize = 40;
const INTER_CHANNELS: usize = 128;
const HEAD_BN_EPS: f64 = 1e-5;

/// The LR-ASPP segmentation network on a MobileNetV3-large backbone.
#[derive(Debug)]
pub struct LrasppMobileNetV3 {
    backbone: MobileNetV3Large,
    cbr: PointwiseConvBn,
    /// `classifier.scale.1.weight` (`[inter][high]`, no bias), packed: the attention is a
    /// one-row GEMM (as a scalar dot product per output, 123 K dependent adds, it was ~0.1 ms
    /// of one core that the other waited for).
    scale_weight: PackedB,
    low_classifier: PackedB,
    low_bias: Vec<f32>,
    high_classifier: PackedB,
    high_bias: Vec<f32>,
    num_classes: usize,
}

/// Buffers for one input size, planned once and reused for every frame.
#[derive(Debug)]
pub struct SegmentationWorkspace {
    backbone: BackboneWorkspace,
    pooled: Vec<f32>,
    attention: Vec<f32>,
    head_high: AlignedBuf,
    /// `high_classifier` with its input channels scaled by this frame's attention.
    scaled_high_classifier: PackedB,
    /// The high branch's logits at 1/16 and upsampled to 1/8.
    high_logits: AlignedBuf,
    high_logits_upsampled: AlignedBuf,
    logits: AlignedBuf,
    high_shape: Shape,
    logits_shape: Shape,
}

impl SegmentationWorkspace {
    /// The head's logits after a forward pass: NHWC at the resolution of the "low" features
    /// (1/8), exactly what torchvision's `classifier` returns before the final upsample.
    pub fn logits(&self) -> (&[f32], Shape) {
        (&self.logits, self.logits_shape)
    }

    /// The backbone's buffers, to read intermediate features.
    pub fn backbone(&self) -> &BackboneWorkspace {
        &self.backbone
    }

    /// A named backbone stage's output after a forward pass.
    pub fn stage(&self, stage: BackboneStage) -> (&[f32], Shape) {
        self.backbone.stage(stage)
    }

    /// Input `(height, width)` this workspace was planned for.
    pub fn input_size(&self) -> (usize, usize) {
        (self.backbone.height(), self.backbone.width())
    }
}

/// An input does not fit the workspace or the label buffer it is given.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SegmentError {
    /// The image's size differs from the workspace's.
    SizeMismatch {
        /// `(height, width)` of the workspace.
        planned: (usize, usize),
        /// `(height, width)` of the image.
        image: (usize, usize),
    },
    /// The label buffer is too small for `height` rows of `row_stride` bytes.
    LabelsTooShort {
        /// Bytes needed.
        needed: usize,
        /// Bytes given.
        len: usize,
    },
}

impl fmt::Display for SegmentError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SegmentError::SizeMismatch { planned, image } => write!(
                f,
                "image is {}×{} (h×w) but the workspace was planned for {}×{}",
                image.0, image.1, planned.0, planned.1
            ),
            SegmentError::LabelsTooShort { needed, len } => {
                write!(f, "label buffer has {len} B, needs {needed} B")
            }
        }
    }
}

impl std::error::Error for SegmentError {}

impl LrasppMobileNetV3 {
    /// Loads `lraspp_mobilenet_v3_large(num_classes=N)` from a state-dict file; `N` is read
    /// from `classifier.low_classifier.weight`. Every tensor must be used.
    pub fn from_file(file: &WeightFile) -> Result<LrasppMobileNetV3, ModelLoadError> {
        let num_classes = file
            .keys()
            .into_iter()
            .find(|(k, _)| k == "classifier.low_classifier.weight")
            .map(|(_, shape)| shape[0])
            .ok_or_else(|| WeightLoadError::Missing {
                path: file.path().to_path_buf(),
                key: "classifier.low_classifier.weight".into(),
                expected: vec![0, LOW_CHANNELS, 1, 1],
            })?;
        if num_classes == 0 || num_classes > 256 {
            return Err(ModelLoadError::Architecture(format!(
                "{}: classifier.low_classifier.weight has {num_classes} classes; 1 to 256 are supported",
                file.path().display()
            )));
        }
        let model = LrasppMobileNetV3::load(&file.root(), num_classes)?;
        file.check_all_used()?;
        Ok(model)
    }

    /// Loads the model under `w` (`w.pp("backbone")`, `w.pp("classifier")`).
    pub fn load(w: &Weights<'_>, num_classes: usize) -> Result<LrasppMobileNetV3, WeightLoadError> {
        let backbone = MobileNetV3Large::load(&w.pp("backbone"))?;
        let head = w.pp("classifier");
        let cbr = PointwiseConvBn::load(
            &head.pp("cbr"),
            LAST_CHANNELS,
            INTER_CHANNELS,
            HEAD_BN_EPS,
            Activation::Relu,
        )?;
        let scale_weight = PackedB::from_conv1x1(
            INTER_CHANNELS,
            LAST_CHANNELS,
            &head
                .pp("scale")
                .pp(1)
                .get("weight", &[INTER_CHANNELS, LAST_CHANNELS, 1, 1])?,
        );
        let low = head.pp("low_classifier");
        let high = head.pp("high_classifier");
        Ok(LrasppMobileNetV3 {
            backbone,
            cbr,
            scale_weight,
            low_classifier: PackedB::from_conv1x1(
                num_classes,
                LOW_CHANNELS,
                &low.get("weight", &[num_classes, LOW_CHANNELS, 1, 1])?,
            ),
            low_bias: low.get("bias", &[num_classes])?,
            high_classifier: PackedB::from_conv1x1(
                num_classes,
                INTER_CHANNELS,
                &high.get("weight", &[num_classes, INTER_CHANNELS, 1, 1])?,
            ),
            high_bias: high.get("bias", &[num_classes])?,
            num_classes,
        })
    }

    /// The MobileNetV3-large backbone (`backbone.*`).
    pub fn backbone(&self) -> &MobileNetV3Large {
        &self.backbone
    }

    /// Number of classes.
    pub fn num_classes(&self) -> usize {
        self.num_classes
    }

    /// Plans every buffer for `height × width` images.
    ///
    /// # Panics
    /// If `height` or `width` is zero.
    pub fn workspace(&self, height: usize, width: usize) -> SegmentationWorkspace {
        assert!(height > 0 && width > 0, "empty input size {height}×{width}");
        let backbone = self
            .backbone
            .workspace(height, width)
            .expect("every layer is padded, so any non-empty input has outputs");
        let (_, low_shape) = backbone.stage(BackboneStage::Low);
        let (_, high_shape) = backbone.stage(BackboneStage::High);
        let logits_shape = low_shape.with_channels(self.num_classes);
        SegmentationWorkspace {
            pooled: vec![0.0; LAST_CHANNELS],
            attention: vec![0.0; INTER_CHANNELS],
            head_high: AlignedBuf::zeros(high_shape.pixels() * INTER_CHANNELS),
            scaled_high_classifier: self.high_classifier.clone(),
            high_logits: AlignedBuf::zeros(high_shape.pixels() * self.num_classes),
            high_logits_upsampled: AlignedBuf::zeros(logits_shape.len()),
            logits: AlignedBuf::zeros(logits_shape.len()),
            high_shape: high_shape.with_channels(INTER_CHANNELS),
            logits_shape,
            backbone,
        }
    }

    /// Runs the network up to the head's logits (1/8 resolution), left in `ws`. `image` is a
    /// [`CameraImage`] in any pixel format, or an [`Rgb8Image`](crate::engine::Rgb8Image).
    pub fn forward<'a>(
        &self,
        isa: Isa,
        image: impl Into<CameraImage<'a>>,
        ws: &mut SegmentationWorkspace,
    ) -> Result<(), SegmentError> {
        let image = image.into();
        let planned = ws.input_size();
        if (image.height(), image.width()) != planned {
            return Err(SegmentError::SizeMismatch {
                planned,
                image: (image.height(), image.width()),
            });
        }
        self.backbone.forward(isa, &image, &mut ws.backbone);
        let _span = tracing::trace_span!("lraspp_head").entered();
        let (low, low_shape) = ws.backbone.stage(BackboneStage::Low);
        let (high, high_shape) = ws.backbone.stage(BackboneStage::High);

        self.cbr.forward(
            isa,
            high,
            high_shape.pixels(),
            &mut ws.head_high,
            None,
            None,
        );
        global_avg_pool(isa, high, high_shape, &mut ws.pooled);
        let attention = Epilogue {
            bias: None,
            activation: Activation::Sigmoid,
            residual: None,
        };
        gemm_on_caller(
            isa,
            1,
            &ws.pooled,
            LAST_CHANNELS,
            &self.scale_weight,
            &mut ws.attention,
            INTER_CHANNELS,
            &attention,
        );
        // torchvision: `high_classifier(upsample(cbr ⊙ attention)) + low_classifier(low)`. The
        // attention scales the classifier's input channels and the bilinear upsample commutes
        // with a 1×1 convolution (its weights sum to one), so the classes are computed at 1/16
        // and only they are upsampled: 6 channels instead of 128 (the same function, rounded in
        // another order).
        ws.scaled_high_classifier
            .assign_scaled_rows(&self.high_classifier, &ws.attention);
        let n = self.num_classes;
        let high_epilogue = Epilogue {
            bias: Some(&self.high_bias),
            activation: Activation::None,
            residual: None,
        };
        gemm(
            isa,
            high_shape.pixels(),
            &ws.head_high,
            INTER_CHANNELS,
            &ws.scaled_high_classifier,
            &mut ws.high_logits,
            n,
            &high_epilogue,
        );
        resize_bilinear(
            isa,
            &ws.high_logits,
            ws.high_shape.with_channels(n),
            &mut ws.high_logits_upsampled,
            ws.logits_shape,
            false,
        );
        let low_epilogue = Epilogue {
            bias: Some(&self.low_bias),
            activation: Activation::None,
            residual: Some((&ws.high_logits_upsampled, n)),
        };
        gemm(
            isa,
            low_shape.pixels(),
            low,
            LOW_CHANNELS,
            &self.low_classifier,
            &mut ws.logits,
            n,
            &low_epilogue,
        );
        Ok(())
    }

    /// Writes the label map of the last forward pass: the logits bilinearly upsampled to the
    /// input size (`align_corners = False`) and arg-maxed, fused, into `labels` (rows of
    /// `row_stride` bytes; ties go to the lowest class index).
    pub fn write_labels(
        &self,
        isa: Isa,
        ws: &SegmentationWorkspace,
        labels: &mut [u8],
        row_stride: usize,
    ) -> Result<(), SegmentError> {
        let (height, width) = ws.input_size();
        let needed = (height - 1) * row_stride + width;
        if row_stride < width || labels.len() < needed {
            return Err(SegmentError::LabelsTooShort {
                needed: needed.max(height * width),
                len: labels.len(),
            });
        }
        let _span = tracing::trace_span!("upsample_argmax").entered();
        upsample_argmax(
            isa,
            &ws.logits,
            ws.logits_shape,
            height,
            width,
            false,
            labels,
            row_stride,
        );
        Ok(())
    }

    /// [`forward`](Self::forward) then [`write_labels`](Self::write_labels).
    pub fn segment<'a>(
        &self,
        isa: Isa,
        image: impl Into<CameraImage<'a>>,
        ws: &mut SegmentationWorkspace,
        labels: &mut [u8],
        row_stride: usize,
    ) -> Result<(), SegmentError> {
        self.forward(isa, image, ws)?;
        self.write_labels(isa, ws, labels, row_stride)
    }
}
