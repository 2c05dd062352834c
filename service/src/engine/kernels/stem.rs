//! The network's first layer reading the camera's bytes: a dense convolution of the
//! normalised image straight from RGB8, BGR8 or NV12 rows, with the colour conversion and the
//! ImageNet normalisation applied as each row is read (no normalised copy of the image).
//!
//! Each output row loads the input rows under its kernel window, converted and normalised,
//! into an on-stack patch, and runs the [`gemm`](super::gemm) micro-kernels over it as
//! [`conv`](super::conv) does over a tensor.

use super::Activation;
use super::conv::{Conv2dParams, Conv2dWeights};
use super::gemm::{RowBlock, TapWindow, compute_row_block, rows_per_task};
use crate::engine::{CameraImage, Isa, Shape};
use rayon::prelude::*;
use semshare_image::PixelFormat;
use semshare_image::color::ycbcr_to_rgb;

/// Per input channel affine normalisation applied while reading bytes:
/// `x = byte · scale[c] + shift[c]` (ImageNet: `scale = 1/(255·std)`, `shift = −mean/std`).
/// Out-of-image taps read 0, i.e. zero padding in the normalised space, as PyTorch.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InputNormalization {
    pub scale: [f32; 3],
    pub shift: [f32; 3],
}

impl InputNormalization {
    /// torchvision's ImageNet normalisation of `[0, 1]` images
    /// (mean 0.485, 0.456, 0.406; std 0.229, 0.224, 0.225).
    pub fn imagenet() -> InputNormalization {
        let mean = [0.485f32, 0.456, 0.406];
        let std = [0.229f32, 0.224, 0.225];
        InputNormalization {
            scale: std::array::from_fn(|c| 1.0 / (255.0 * std[c])),
            shift: std::array::from_fn(|c| -mean[c] / std[c]),
        }
    }

    /// The normalised value of `byte` in channel `c`.
    #[inline(always)]
    pub fn apply(&self, byte: u8, c: usize) -> f32 {
        f32::from(byte) * self.scale[c] + self.shift[c]
    }
}

/// Capacity of the on-stack normalised input patch of the stem convolutions, in `f32`.
const RGB_PATCH_CAPACITY: usize = 4096;

/// [`conv2d`] of the normalised image, reading the interleaved RGB8 `image` (rows
/// `row_stride_bytes ≥ 3·width` apart) directly; [`conv2d_from_image`] on an RGB8 image.
///
/// # Panics
/// If the weights do not have 3 input channels and one group, the image is too short, the
/// output shape is not `params.output_shape((height, width, 3), out_channels)`, or the kernel
/// window of a single output pixel does not fit the patch buffer (4096 values).
pub fn conv2d_from_rgb8(
    isa: Isa,
    image: &[u8],
    height: usize,
    width: usize,
    row_stride_bytes: usize,
    normalization: &InputNormalization,
    weights: &Conv2dWeights,
    params: &Conv2dParams,
    out: &mut [f32],
    out_shape: Shape,
    activation: Activation,
) {
    assert!(
        row_stride_bytes >= 3 * width,
        "conv2d_from_rgb8: row stride < 3·width"
    );
    assert!(
        height == 0 || image.len() >= (height - 1) * row_stride_bytes + 3 * width,
        "conv2d_from_rgb8: image has {} bytes, {height} rows of stride {row_stride_bytes} need more",
        image.len()
    );
    let loader = InterleavedRows::<false> {
        image,
        row_stride: row_stride_bytes,
    };
    conv2d_from_rows(
        isa,
        &loader,
        height,
        width,
        normalization,
        weights,
        params,
        out,
        out_shape,
        activation,
    );
}

/// [`conv2d`] of the normalised camera image, reading its bytes in place in any format: each
/// tile of output columns converts the input window it needs (RGB8 and BGR8 bytes as they are,
/// NV12 through BT.601 limited range, see [`CameraImage`]) into a small stack buffer (zero
/// outside the image) and runs the GEMM micro-kernels on it. No converted or normalised copy of
/// the image is made; each format's loader is a separate monomorphised copy of the loop.
///
/// # Panics
/// If the weights do not have 3 input channels and one group, the output shape is not
/// `params.output_shape((height, width, 3), out_channels)`, or the kernel window of a single
/// output pixel does not fit the patch buffer (4096 values).
pub fn conv2d_from_image(
    isa: Isa,
    image: &CameraImage<'_>,
    normalization: &InputNormalization,
    weights: &Conv2dWeights,
    params: &Conv2dParams,
    out: &mut [f32],
    out_shape: Shape,
    activation: Activation,
) {
    let (data, row_stride) = (image.data(), image.row_stride());
    let (height, width) = (image.height(), image.width());
    match image.format() {
        PixelFormat::Rgb8 => conv2d_from_rows(
            isa,
            &InterleavedRows::<false> {
                image: data,
                row_stride,
            },
            height,
            width,
            normalization,
            weights,
            params,
            out,
            out_shape,
            activation,
        ),
        PixelFormat::Bgr8 => conv2d_from_rows(
            isa,
            &InterleavedRows::<true> {
                image: data,
                row_stride,
            },
            height,
            width,
            normalization,
            weights,
            params,
            out,
            out_shape,
            activation,
        ),
        PixelFormat::Nv12 => conv2d_from_rows(
            isa,
            &Nv12Rows {
                image: data,
                height,
                row_stride,
            },
            height,
            width,
            normalization,
            weights,
            params,
            out,
            out_shape,
            activation,
        ),
    }
}

/// How the stem's patch loader reads one pixel format.
trait RowLoader: Sync {
    /// Writes pixels `x0 .. x0 + dst.len() / 3` of row `y` as normalised R, G, B into `dst`.
    /// The caller keeps every pixel inside the image the loader was built for.
    fn load(&self, y: usize, x0: usize, dst: &mut [f32], normalization: &InputNormalization);
}

/// RGB8 (`SWAP_RB = false`) or BGR8 (`true`) bytes, rows `row_stride` apart, the image checked
/// to hold every pixel the loader is asked for.
struct InterleavedRows<'a, const SWAP_RB: bool> {
    image: &'a [u8],
    row_stride: usize,
}

impl<const SWAP_RB: bool> RowLoader for InterleavedRows<'_, SWAP_RB> {
    #[inline(always)]
    fn load(&self, y: usize, x0: usize, dst: &mut [f32], normalization: &InputNormalization) {
        let first_byte = y * self.row_stride + x0 * 3;
        let src = &self.image[first_byte..first_byte + dst.len()];
        let [s0, s1, s2] = normalization.scale;
        let [t0, t1, t2] = normalization.shift;
        for (px, bytes) in dst.chunks_exact_mut(3).zip(src.chunks_exact(3)) {
            let (r, b) = if SWAP_RB {
                (bytes[2], bytes[0])
            } else {
                (bytes[0], bytes[2])
            };
            // Same operations as `InputNormalization::apply`.
            px[0] = f32::from(r) * s0 + t0;
            px[1] = f32::from(bytes[1]) * s1 + t1;
            px[2] = f32::from(b) * s2 + t2;
        }
    }
}

/// NV12 planes of an image of `height` (even) rows, every row `row_stride` bytes apart, checked
/// by [`CameraImage::new`].
struct Nv12Rows<'a> {
    image: &'a [u8],
    height: usize,
    row_stride: usize,
}

impl RowLoader for Nv12Rows<'_> {
    #[inline(always)]
    fn load(&self, y: usize, x0: usize, dst: &mut [f32], normalization: &InputNormalization) {
        let pixels = dst.len() / 3;
        let luma_start = y * self.row_stride + x0;
        let luma = &self.image[luma_start..luma_start + pixels];
        // The Cb, Cr pairs of the blocks holding x0 .. x0 + pixels (the width is even, so the
        // last pair is inside the row).
        let chroma_row = (self.height + y / 2) * self.row_stride;
        let first_pair = x0 & !1;
        let chroma = &self.image[chroma_row + first_pair..chroma_row + ((x0 + pixels + 1) & !1)];
        let [s0, s1, s2] = normalization.scale;
        let [t0, t1, t2] = normalization.shift;
        for (i, (px, &l)) in dst.chunks_exact_mut(3).zip(luma).enumerate() {
            let c = ((x0 + i) & !1) - first_pair;
            let [r, g, b] = ycbcr_to_rgb(l, chroma[c], chroma[c + 1]);
            px[0] = r * s0 + t0;
            px[1] = g * s1 + t1;
            px[2] = b * s2 + t2;
        }
    }
}

/// The stem convolution over any [`RowLoader`]: the shared driver of [`conv2d_from_rgb8`] and
/// [`conv2d_from_image`].
fn conv2d_from_rows<L: RowLoader>(
    isa: Isa,
    loader: &L,
    height: usize,
    width: usize,
    normalization: &InputNormalization,
    weights: &Conv2dWeights,
    params: &Conv2dParams,
    out: &mut [f32],
    out_shape: Shape,
    activation: Activation,
) {
    weights.check_params(params);
    assert!(
        weights.in_channels == 3 && weights.per_group.len() == 1,
        "stem conv2d: weights must read 3 channels in one group"
    );
    let in_shape = Shape::new(height, width, 3);
    assert_eq!(
        Some(out_shape),
        params.output_shape(in_shape, weights.out_channels),
        "stem conv2d: output shape does not match the image and params"
    );
    assert_eq!(
        out.len(),
        out_shape.len(),
        "stem conv2d: output length does not match {out_shape:?}"
    );
    if out.is_empty() {
        return;
    }
    let (sh, sw, dh, dw) = (
        params.stride_h,
        params.stride_w,
        params.dilation_h,
        params.dilation_w,
    );
    let patch_rows = (params.kernel_h - 1) * dh + 1;
    let span = |tile: usize| (tile - 1) * sw + (params.kernel_w - 1) * dw + 1;
    let mut tile_w = out_shape.w.min(128);
    while tile_w > 1 && patch_rows * span(tile_w) * 3 > RGB_PATCH_CAPACITY {
        tile_w -= 1;
    }
    assert!(
        patch_rows * span(tile_w) * 3 <= RGB_PATCH_CAPACITY,
        "stem conv2d: kernel window too large for the patch buffer"
    );
    let packed = &weights.per_group[0];
    let row_len = out_shape.w * out_shape.c;
    let run_rows = |oy0: usize, out_rows: &mut [f32]| {
        let mut patch = [0.0f32; RGB_PATCH_CAPACITY];
        for (i, out_row) in out_rows.chunks_exact_mut(row_len).enumerate() {
            let oy = oy0 + i;
            let iy0 = (oy * sh) as isize - params.pad_h as isize;
            for x0 in (0..out_shape.w).step_by(tile_w) {
                let tile = tile_w.min(out_shape.w - x0);
                let tile_span = span(tile);
                let ix0 = (x0 * sw) as isize - params.pad_w as isize;
                for r in 0..patch_rows {
                    let iy = iy0 + r as isize;
                    let dst = &mut patch[r * tile_span * 3..(r + 1) * tile_span * 3];
                    if iy < 0 || iy >= height as isize {
                        dst.fill(0.0);
                        continue;
                    }
                    // Patch pixels q_lo..q_hi are inside the image; the rest is padding.
                    let q_lo = (-ix0).clamp(0, tile_span as isize) as usize;
                    let q_hi =
                        (width as isize - ix0).clamp(q_lo as isize, tile_span as isize) as usize;
                    dst[..q_lo * 3].fill(0.0);
                    dst[q_hi * 3..].fill(0.0);
                    if q_hi > q_lo {
                        let x = (ix0 + q_lo as isize) as usize;
                        loader.load(iy as usize, x, &mut dst[q_lo * 3..q_hi * 3], normalization);
                    }
                }
                let job = RowBlock {
                    rows: tile,
                    a: patch.as_ptr(),
                    lda: sw * 3,
                    k: 3,
                    window: TapWindow {
                        taps_y: params.kernel_h,
                        taps_x: params.kernel_w,
                        a_step_y: (dh * tile_span * 3) as isize,
                        a_step_x: (dw * 3) as isize,
                        b_step_y: params.kernel_w * 3,
                        b_step_x: 3,
                    },
                    b_first_row: 0,
                    c: out_row[x0 * out_shape.c..].as_mut_ptr(),
                    ldc: out_shape.c,
                    bias: weights
                        .bias
                        .as_ref()
                        .map_or(std::ptr::null(), |b| b.as_ptr()),
                    residual: std::ptr::null(),
                    ld_residual: 0,
                    activation,
                };
                // SAFETY: the patch holds `patch_rows × tile_span` pixels of 3 values, which
                // covers every tap of the `tile` output pixels (pixel t, tap (ky, kx) reads
                // patch pixel (ky·dh, t·sw + kx·dw)); B has kh·kw·3 rows; the tile's output
                // pixels are in this task's rows; the bias holds cout values.
                unsafe { compute_row_block(isa, packed, &job) };
            }
        }
    };
    let flops_per_row = 2 * out_shape.w * out_shape.c * 3 * params.kernel_h * params.kernel_w;
    let rows_per_task = rows_per_task(out_shape.h, flops_per_row, 1);
    if rows_per_task >= out_shape.h {
        run_rows(0, out);
    } else {
        out.par_chunks_mut(rows_per_task * row_len)
            .enumerate()
            .for_each(|(task, rows)| run_rows(task * rows_per_task, rows));
    }
}

/// Plain scalar definitions.
pub mod reference {
    use super::InputNormalization;
    use crate::engine::CameraImage;

    /// The camera image converted to R, G, B by [`CameraImage::rgb`] into an NHWC
    /// `(height, width, 3)` tensor of values in `[0, 255]`.
    pub fn camera_rgb(image: &CameraImage<'_>) -> Vec<f32> {
        let mut out = Vec::with_capacity(image.height() * image.width() * 3);
        for y in 0..image.height() {
            for x in 0..image.width() {
                out.extend_from_slice(&image.rgb(x, y));
            }
        }
        out
    }

    /// [`camera_rgb`] normalised, `value · scale[c] + shift[c]`, into an NHWC
    /// `(height, width, 3)` tensor.
    pub fn normalize_image(
        image: &CameraImage<'_>,
        normalization: &InputNormalization,
    ) -> Vec<f32> {
        let mut out = camera_rgb(image);
        for pixel in out.chunks_exact_mut(3) {
            for (c, value) in pixel.iter_mut().enumerate() {
                *value = *value * normalization.scale[c] + normalization.shift[c];
            }
        }
        out
    }

    /// The image normalised into an NHWC `(height, width, 3)` tensor.
    pub fn normalize_rgb8(
        image: &[u8],
        height: usize,
        width: usize,
        row_stride_bytes: usize,
        normalization: &InputNormalization,
    ) -> Vec<f32> {
        let mut out = Vec::with_capacity(height * width * 3);
        for y in 0..height {
            for x in 0..width {
                for c in 0..3 {
                    out.push(normalization.apply(image[y * row_stride_bytes + x * 3 + c], c));
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::kernels::conv::reference::conv2d as reference_conv2d;
    use crate::engine::kernels::gemm::test_util::*;
    use proptest::prelude::*;

    fn check_rgb8(
        height: usize,
        width: usize,
        padding_bytes: usize,
        params: Conv2dParams,
        seed: u64,
    ) {
        let stride = 3 * width + padding_bytes;
        let image: Vec<u8> = random_values(seed, height * stride)
            .iter()
            .map(|v| ((v + 1.0) * 127.9) as u8)
            .collect();
        let normalization = InputNormalization::imagenet();
        let in_shape = Shape::new(height, width, 3);
        let out_shape = params.output_shape(in_shape, 16).expect("valid case");
        let weight = random_values(seed ^ 1, 16 * 3 * params.kernel_h * params.kernel_w);
        let bias = random_values(seed ^ 2, 16);
        let normalized = reference::normalize_rgb8(&image, height, width, stride, &normalization);
        let mut expected = vec![0.0; out_shape.len()];
        reference_conv2d(
            &normalized,
            in_shape,
            &weight,
            Some(&bias),
            &params,
            &mut expected,
            out_shape,
            Activation::Hardswish,
        );
        let mut magnitude = vec![0.0; out_shape.len()];
        reference_conv2d(
            &abs_all(&normalized),
            in_shape,
            &abs_all(&weight),
            Some(&abs_all(&bias)),
            &params,
            &mut magnitude,
            out_shape,
            Activation::None,
        );
        let weights = Conv2dWeights::from_pytorch(16, 3, &params, &weight, Some(&bias));
        for isa in Isa::all_supported() {
            let mut out = vec![f32::NAN; out_shape.len()];
            // Extra bytes after the last row's pixels are not required.
            let used = (height - 1) * stride + 3 * width;
            conv2d_from_rgb8(
                isa,
                &image[..used],
                height,
                width,
                stride,
                &normalization,
                &weights,
                &params,
                &mut out,
                out_shape,
                Activation::Hardswish,
            );
            let what = format!(
                "rgb8 {height}×{width} +{padding_bytes} {params:?} on {}",
                isa.level()
            );
            assert_close(&out, &expected, &magnitude, &what);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 32, ..ProptestConfig::default() })]
        #[test]
        fn rgb8_stem_matches_normalize_then_reference(
            height in odd_size(70),
            width in odd_size(300),
            padding_bytes in prop_oneof![Just(0usize), 1usize..9],
            stride in 1usize..=2,
            seed in any::<u64>(),
        ) {
            check_rgb8(height, width, padding_bytes, Conv2dParams::square(3, stride, 1, 1), seed);
        }
    }

    #[test]
    fn rgb8_stem_odd_geometries() {
        check_rgb8(7, 65, 5, Conv2dParams::square(3, 2, 1, 1), 1);
        check_rgb8(1, 1, 0, Conv2dParams::square(3, 2, 1, 1), 2);
        check_rgb8(9, 140, 1, Conv2dParams::square(5, 2, 3, 2), 3);
        check_rgb8(64, 64, 0, Conv2dParams::square(7, 1, 0, 1), 4);
    }

    fn random_bytes(seed: u64, len: usize) -> Vec<u8> {
        random_values(seed, len)
            .iter()
            .map(|v| ((v + 1.0) * 127.9) as u8)
            .collect()
    }

    /// The BGR8 stem equals, bit for bit, the RGB8 stem on the image with R and B swapped.
    fn check_bgr8(
        height: usize,
        width: usize,
        padding_bytes: usize,
        params: Conv2dParams,
        seed: u64,
    ) {
        let stride = 3 * width + padding_bytes;
        let used = (height - 1) * stride + 3 * width;
        let bgr = random_bytes(seed, used);
        let mut rgb = bgr.clone();
        for y in 0..height {
            for x in 0..width {
                rgb.swap(y * stride + 3 * x, y * stride + 3 * x + 2);
            }
        }
        let bgr_image = CameraImage::new(PixelFormat::Bgr8, &bgr, width, height, stride).unwrap();
        let rgb_image = CameraImage::new(PixelFormat::Rgb8, &rgb, width, height, stride).unwrap();
        let normalization = InputNormalization::imagenet();
        let out_shape = params
            .output_shape(Shape::new(height, width, 3), 16)
            .expect("valid case");
        let weight = random_values(seed ^ 1, 16 * 3 * params.kernel_h * params.kernel_w);
        let bias = random_values(seed ^ 2, 16);
        let weights = Conv2dWeights::from_pytorch(16, 3, &params, &weight, Some(&bias));
        for isa in Isa::all_supported() {
            let mut from_bgr = vec![f32::NAN; out_shape.len()];
            let mut from_rgb = vec![f32::NAN; out_shape.len()];
            let mut from_rgb_bytes = vec![f32::NAN; out_shape.len()];
            for (image, out) in [(&bgr_image, &mut from_bgr), (&rgb_image, &mut from_rgb)] {
                conv2d_from_image(
                    isa,
                    image,
                    &normalization,
                    &weights,
                    &params,
                    out,
                    out_shape,
                    Activation::Hardswish,
                );
            }
            conv2d_from_rgb8(
                isa,
                &rgb,
                height,
                width,
                stride,
                &normalization,
                &weights,
                &params,
                &mut from_rgb_bytes,
                out_shape,
                Activation::Hardswish,
            );
            let what = format!(
                "bgr8 {height}×{width} +{padding_bytes} {params:?} on {}",
                isa.level()
            );
            let bits = |values: &[f32]| values.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&from_bgr), bits(&from_rgb), "{what}");
            assert_eq!(bits(&from_rgb), bits(&from_rgb_bytes), "{what}");
        }
    }

    /// The NV12 stem equals the reference conversion followed by the reference convolution.
    fn check_nv12(
        height: usize,
        width: usize,
        padding_bytes: usize,
        params: Conv2dParams,
        seed: u64,
    ) {
        let stride = width + padding_bytes;
        // Extra bytes after the last chroma row's pixels are not required.
        let used = (height + height / 2 - 1) * stride + width;
        let bytes = random_bytes(seed, used);
        let image = CameraImage::new(PixelFormat::Nv12, &bytes, width, height, stride).unwrap();
        let normalization = InputNormalization::imagenet();
        let in_shape = Shape::new(height, width, 3);
        let out_shape = params.output_shape(in_shape, 16).expect("valid case");
        let weight = random_values(seed ^ 1, 16 * 3 * params.kernel_h * params.kernel_w);
        let bias = random_values(seed ^ 2, 16);
        let normalized = reference::normalize_image(&image, &normalization);
        let mut expected = vec![0.0; out_shape.len()];
        reference_conv2d(
            &normalized,
            in_shape,
            &weight,
            Some(&bias),
            &params,
            &mut expected,
            out_shape,
            Activation::Hardswish,
        );
        let mut magnitude = vec![0.0; out_shape.len()];
        reference_conv2d(
            &abs_all(&normalized),
            in_shape,
            &abs_all(&weight),
            Some(&abs_all(&bias)),
            &params,
            &mut magnitude,
            out_shape,
            Activation::None,
        );
        let weights = Conv2dWeights::from_pytorch(16, 3, &params, &weight, Some(&bias));
        for isa in Isa::all_supported() {
            let mut out = vec![f32::NAN; out_shape.len()];
            conv2d_from_image(
                isa,
                &image,
                &normalization,
                &weights,
                &params,
                &mut out,
                out_shape,
                Activation::Hardswish,
            );
            let what = format!(
                "nv12 {height}×{width} +{padding_bytes} {params:?} on {}",
                isa.level()
            );
            assert_close(&out, &expected, &magnitude, &what);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]
        #[test]
        fn bgr8_stem_equals_rgb8_stem_on_swapped_channels(
            height in odd_size(70),
            width in odd_size(300),
            padding_bytes in prop_oneof![Just(0usize), 1usize..9],
            stride in 1usize..=2,
            seed in any::<u64>(),
        ) {
            check_bgr8(height, width, padding_bytes, Conv2dParams::square(3, stride, 1, 1), seed);
        }

        #[test]
        fn nv12_stem_matches_convert_then_reference(
            half_height in odd_size(35),
            half_width in odd_size(150),
            padding_bytes in prop_oneof![Just(0usize), 1usize..9],
            stride in 1usize..=2,
            seed in any::<u64>(),
        ) {
            check_nv12(
                2 * half_height,
                2 * half_width,
                padding_bytes,
                Conv2dParams::square(3, stride, 1, 1),
                seed,
            );
        }
    }

    #[test]
    fn bgr8_and_nv12_stem_odd_geometries() {
        check_bgr8(7, 65, 5, Conv2dParams::square(3, 2, 1, 1), 1);
        check_bgr8(1, 1, 0, Conv2dParams::square(3, 2, 1, 1), 2);
        check_bgr8(9, 140, 1, Conv2dParams::square(5, 2, 3, 2), 3);
        check_nv12(2, 2, 0, Conv2dParams::square(3, 2, 1, 1), 4);
        check_nv12(6, 130, 3, Conv2dParams::square(3, 2, 1, 1), 5);
        // Tiles that start on an odd column (stride 1, pad 1) and a dilated window.
        check_nv12(10, 258, 1, Conv2dParams::square(3, 1, 1, 1), 6);
        check_nv12(14, 140, 7, Conv2dParams::square(5, 2, 3, 2), 7);
        check_nv12(64, 64, 0, Conv2dParams::square(7, 1, 0, 1), 8);
    }

    /// Bytes outside the valid range decode clamped, so the stem sees the clamped values.
    #[test]
    fn nv12_stem_reads_clamped_colours() {
        // A 2×2 image: Y 255 (above white) and 0 (below black), chroma at the extremes.
        let bytes = [255u8, 0, 255, 0, 0, 255];
        let image = CameraImage::packed(PixelFormat::Nv12, &bytes, 2, 2).unwrap();
        let rgb = reference::camera_rgb(&image);
        assert!(rgb.iter().all(|v| (0.0..=255.0).contains(v)), "{rgb:?}");
        assert_eq!(&rgb[..3], &ycbcr_to_rgb(255, 0, 255));
    }
}
