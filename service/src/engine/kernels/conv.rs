//! Dense 2-D convolution (any kernel size, stride, zero padding, dilation and groups), also
//! into and from channel windows of wider tensors (concatenation without a copy). The first
//! layer, which reads the camera's bytes, is [`stem`](super::stem).
//!
//! Fast path: implicit GEMM. The weights of each group are packed once into a [`PackedB`] of
//! `kernel_h · kernel_w · cin_per_group` rows (tap-major, then input channel) by
//! `cout_per_group` columns. An output row is one GEMM row block whose `A` rows are the input
//! pixels under each tap (`lda = stride_w · C_in`), summed over the taps in the
//! [`gemm`](super::gemm) micro-kernels' registers, so no im2col buffer is built and the bias and
//! activation are fused into the store. Taps outside the image are skipped: rows that lose taps
//! vertically simply run fewer taps, and the few output columns near the left/right edges run as
//! single rows with their own tap range. With dilation 1 and one group, the taps of a kernel row
//! read consecutive memory and run as one long reduction.
//!
//! 3 × 3, stride-1, single-group convolutions with at least 8 channels in and out (PWC-Net's
//! decoders and context network, the fusion modules) run by Winograd's F(2 × 2, 3 × 3) instead
//! ([`winograd`](super::winograd)): 16 GEMMs on transformed tiles, 4/9 of the multiply-adds.
//! Their weights are transformed at load time (and not packed for the implicit GEMM) and they
//! need the scratch [`conv2d_scratch_len`] gives.

use super::Activation;
use super::gemm::{PackedB, RowBlock, TapWindow, compute_row_block, rows_per_task};
use super::winograd::{self, WinogradWeights};
use crate::engine::{Isa, Shape};
use rayon::prelude::*;

/// Geometry of a 2-D convolution, as `nn.Conv2d`'s arguments.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2dParams {
    pub kernel_h: usize,
    pub kernel_w: usize,
    pub stride_h: usize,
    pub stride_w: usize,
    /// Zero padding above and below.
    pub pad_h: usize,
    /// Zero padding left and right.
    pub pad_w: usize,
    pub dilation_h: usize,
    pub dilation_w: usize,
    /// Channel groups: input and output channels must both be multiples.
    pub groups: usize,
}

impl Conv2dParams {
    /// A square `kernel × kernel` convolution with the same stride, padding and dilation along
    /// both axes and one group.
    pub const fn square(kernel: usize, stride: usize, padding: usize, dilation: usize) -> Self {
        Conv2dParams {
            kernel_h: kernel,
            kernel_w: kernel,
            stride_h: stride,
            stride_w: stride,
            pad_h: padding,
            pad_w: padding,
            dilation_h: dilation,
            dilation_w: dilation,
            groups: 1,
        }
    }

    /// The output shape for `input`, PyTorch's formula
    /// `floor((H + 2p − d(k−1) − 1) / s) + 1` per axis; `None` if an output axis would be empty
    /// or a kernel size, stride, dilation or group count is zero.
    pub fn output_shape(&self, input: Shape, out_channels: usize) -> Option<Shape> {
        fn axis(
            size: usize,
            kernel: usize,
            stride: usize,
            pad: usize,
            dilation: usize,
        ) -> Option<usize> {
            if kernel == 0 || stride == 0 || dilation == 0 {
                return None;
            }
            let span = dilation * (kernel - 1) + 1;
            let padded = size + 2 * pad;
            (padded >= span).then(|| (padded - span) / stride + 1)
        }
        if self.groups == 0 {
            return None;
        }
        let h = axis(
            input.h,
            self.kernel_h,
            self.stride_h,
            self.pad_h,
            self.dilation_h,
        )?;
        let w = axis(
            input.w,
            self.kernel_w,
            self.stride_w,
            self.pad_w,
            self.dilation_w,
        )?;
        Some(Shape::new(h, w, out_channels))
    }
}

/// Convolution weights, packed once from PyTorch's layout, and the optional bias.
#[derive(Clone, Debug)]
pub struct Conv2dWeights {
    pub(super) out_channels: usize,
    pub(super) in_channels: usize,
    kernel_h: usize,
    kernel_w: usize,
    groups: usize,
    /// One packed matrix per group: rows `(ky · kernel_w + kx) · cin_g + ci`, columns the
    /// group's output channels; empty where the convolution runs by Winograd.
    pub(super) per_group: Vec<PackedB>,
    /// The transformed filters where [`winograd::applies`] (3 × 3, stride 1, one group).
    winograd: Option<WinogradWeights>,
    pub(super) bias: Option<Vec<f32>>,
}

impl Conv2dWeights {
    /// Packs a PyTorch weight `[cout][cin / groups][kh][kw]` (OIHW) and an optional bias of
    /// `cout` values.
    ///
    /// # Panics
    /// If the channel counts are not multiples of `params.groups` or a slice has the wrong length.
    pub fn from_pytorch(
        out_channels: usize,
        in_channels: usize,
        params: &Conv2dParams,
        weight_oihw: &[f32],
        bias: Option<&[f32]>,
    ) -> Conv2dWeights {
        let groups = params.groups;
        assert!(
            groups > 0 && in_channels.is_multiple_of(groups) && out_channels.is_multiple_of(groups),
            "Conv2dWeights: {in_channels} → {out_channels} channels do not split into {groups} groups"
        );
        let (kh, kw) = (params.kernel_h, params.kernel_w);
        let (cin_g, cout_g) = (in_channels / groups, out_channels / groups);
        assert_eq!(
            weight_oihw.len(),
            out_channels * cin_g * kh * kw,
            "Conv2dWeights: weight must be [{out_channels}][{cin_g}][{kh}][{kw}]"
        );
        if let Some(bias) = bias {
            assert_eq!(
                bias.len(),
                out_channels,
                "Conv2dWeights: bias must have {out_channels} values"
            );
        }
        let winograd = winograd::applies(params, in_channels, out_channels)
            .then(|| WinogradWeights::from_oihw(out_channels, in_channels, weight_oihw));
        let direct_groups = if winograd.is_some() { 0 } else { groups };
        let per_group = (0..direct_groups)
            .map(|g| {
                PackedB::from_fn(kh * kw * cin_g, cout_g, |row, j| {
                    let (tap, ci) = (row / cin_g, row % cin_g);
                    let (ky, kx) = (tap / kw, tap % kw);
                    let co = g * cout_g + j;
                    weight_oihw[((co * cin_g + ci) * kh + ky) * kw + kx]
                })
            })
            .collect();
        Conv2dWeights {
            out_channels,
            in_channels,
            kernel_h: kh,
            kernel_w: kw,
            groups,
            per_group,
            winograd,
            bias: bias.map(<[f32]>::to_vec),
        }
    }

    /// Output channels.
    pub fn out_channels(&self) -> usize {
        self.out_channels
    }

    /// Input channels.
    pub fn in_channels(&self) -> usize {
        self.in_channels
    }

    /// The scratch ([`conv2d_scratch_len`]) these weights need at any image size, with the
    /// params they were packed for.
    pub fn scratch_len(&self) -> usize {
        match self.winograd {
            Some(_) => winograd::scratch_len(self.in_channels, self.out_channels),
            None => 0,
        }
    }

    pub(super) fn check_params(&self, params: &Conv2dParams) {
        assert!(
            params.kernel_h == self.kernel_h
                && params.kernel_w == self.kernel_w
                && params.groups == self.groups,
            "conv2d: params {params:?} do not match the packed weights ({}×{} kernel, {} groups)",
            self.kernel_h,
            self.kernel_w,
            self.groups
        );
        assert_eq!(
            winograd::applies(params, self.in_channels, self.out_channels),
            self.winograd.is_some(),
            "conv2d: params {params:?} differ in stride from the ones the weights were packed for"
        );
    }
}

/// Scratch that [`conv2d`] and [`conv2d_concat`] need, in `f32` values: none for the implicit
/// GEMM (it reads the input in place); the transformed tiles of the Winograd path (3 × 3,
/// stride 1, one group, at least 8 channels in and out) otherwise.
pub fn conv2d_scratch_len(params: &Conv2dParams, input: Shape, out: Shape) -> usize {
    if winograd::applies(params, input.c, out.c) {
        winograd::scratch_len(input.c, out.c)
    } else {
        0
    }
}

/// `out = activation(conv2d(input, weights) + bias)`, NHWC, zero padding; the bias is the one
/// given to [`Conv2dWeights::from_pytorch`]. Runs in rayon's current pool (split over output
/// rows).
///
/// # Panics
/// If a shape or length does not match: `in_shape.c` must be the weights' input channels,
/// `out_shape` must be `params.output_shape(in_shape, out_channels)`, slices must have exactly
/// their shapes' lengths and `scratch` at least [`conv2d_scratch_len`] values.
pub fn conv2d(
    isa: Isa,
    input: &[f32],
    in_shape: Shape,
    weights: &Conv2dWeights,
    params: &Conv2dParams,
    out: &mut [f32],
    out_shape: Shape,
    activation: Activation,
    scratch: &mut [f32],
) {
    weights.check_params(params);
    assert_eq!(
        in_shape.c, weights.in_channels,
        "conv2d: input channels differ from the weights'"
    );
    assert_eq!(
        input.len(),
        in_shape.len(),
        "conv2d: input length does not match {in_shape:?}"
    );
    assert_eq!(
        Some(out_shape),
        params.output_shape(in_shape, weights.out_channels),
        "conv2d: output shape does not match the input shape and params"
    );
    assert_eq!(
        out.len(),
        out_shape.len(),
        "conv2d: output length does not match {out_shape:?}"
    );
    // SAFETY: `input` and `out` are distinct slices holding exactly `in_shape` and `out_shape`
    // (asserted), which the full-width windows describe; the shapes match the params.
    unsafe {
        conv2d_windows(
            isa,
            input.as_ptr(),
            in_shape,
            ChannelWindow::whole(in_shape.c),
            weights,
            params,
            out.as_mut_ptr(),
            out_shape,
            ChannelWindow::whole(out_shape.c),
            activation,
            scratch,
        )
    };
}

/// A channel range of an NHWC buffer whose pixels hold `stride` values: channels
/// `offset .. offset + n` for the `n` channels a convolution reads or writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct ChannelWindow {
    stride: usize,
    offset: usize,
}

impl ChannelWindow {
    const fn whole(channels: usize) -> ChannelWindow {
        ChannelWindow {
            stride: channels,
            offset: 0,
        }
    }
}

/// A pointer that rayon tasks may share: each task writes only its own output rows.
#[derive(Clone, Copy)]
struct SharedPtr(*mut f32);
// SAFETY: the tasks of `conv2d_windows` write disjoint output rows and only read the input.
unsafe impl Send for SharedPtr {}
// SAFETY: as above.
unsafe impl Sync for SharedPtr {}

impl SharedPtr {
    /// The pointer (a method, so closures capture the `Sync` wrapper, not its field).
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// The convolution driver: `in_shape.c` channels read through `in_window`, `out_shape.c`
/// channels written through `out_window`; parallel over output rows.
///
/// # Safety
/// `input` must hold `in_shape.h × in_shape.w` pixels of `in_window.stride` values with
/// `in_window.offset + in_shape.c ≤ stride`, likewise `out` for `out_shape`/`out_window`;
/// `out_shape` must be `params.output_shape(in_shape, weights.out_channels)` and the weights
/// must match `params` and `in_shape.c`; no value written may be read by the convolution
/// (the windows may share a buffer only if their channel ranges are disjoint), and nothing
/// else may access the written values while this runs.
#[allow(clippy::too_many_arguments)]
unsafe fn conv2d_windows(
    isa: Isa,
    input: *const f32,
    in_shape: Shape,
    in_window: ChannelWindow,
    weights: &Conv2dWeights,
    params: &Conv2dParams,
    out: *mut f32,
    out_shape: Shape,
    out_window: ChannelWindow,
    activation: Activation,
    scratch: &mut [f32],
) {
    // Both public entry points come through here: one check, naming what to call.
    let needed = conv2d_scratch_len(params, in_shape, out_shape);
    assert!(
        scratch.len() >= needed,
        "conv2d: scratch of {} values, {in_shape:?} → {out_shape:?} needs {needed} (conv2d_scratch_len)",
        scratch.len()
    );
    if out_shape.is_empty() {
        return;
    }
    if let Some(transformed) = &weights.winograd {
        // SAFETY: the windows' offsets are inside a pixel (contract), so the `add`s stay in
        // the buffers.
        let (inp, outp) = unsafe {
            (
                winograd::Image {
                    ptr: input.add(in_window.offset),
                    h: in_shape.h,
                    w: in_shape.w,
                    stride: in_window.stride,
                    channels: in_shape.c,
                },
                winograd::Image {
                    ptr: out.add(out_window.offset),
                    h: out_shape.h,
                    w: out_shape.w,
                    stride: out_window.stride,
                    channels: out_shape.c,
                },
            )
        };
        // SAFETY: the windows describe the caller's buffers (contract), offset to their first
        // channel; the weights were transformed for these channel counts and `check_params`
        // proved the params 3 × 3, stride 1; the output size is the params' (contract); the
        // scratch length is checked above.
        unsafe {
            winograd::conv3x3(
                isa,
                inp,
                outp,
                transformed,
                weights.bias.as_deref(),
                (params.pad_h, params.pad_w),
                (params.dilation_h, params.dilation_w),
                activation,
                scratch,
            )
        };
        return;
    }
    let groups = weights.per_group.len();
    let (cin_g, cout_g) = (in_shape.c / groups, out_shape.c / groups);
    let row_len = out_shape.w * out_window.stride;
    let out = SharedPtr(out);
    let input = SharedPtr(input.cast_mut());
    let run_rows = |oy0: usize, rows: usize| {
        for oy in oy0..oy0 + rows {
            for (g, packed) in weights.per_group.iter().enumerate() {
                let row = ConvRow {
                    input: input.get().cast_const(),
                    in_h: in_shape.h,
                    in_w: in_shape.w,
                    pixel_stride: in_window.stride,
                    channel_offset: in_window.offset + g * cin_g,
                    cin: cin_g,
                    kernel_h: params.kernel_h,
                    kernel_w: params.kernel_w,
                    stride_w: params.stride_w,
                    dilation_h: params.dilation_h,
                    dilation_w: params.dilation_w,
                    iy0: (oy * params.stride_h) as isize - params.pad_h as isize,
                    x_origin: -(params.pad_w as isize),
                    out_w: out_shape.w,
                    packed,
                    bias: weights
                        .bias
                        .as_ref()
                        .map_or(std::ptr::null(), |b| b[g * cout_g..].as_ptr()),
                    activation,
                };
                // SAFETY: the input holds `in_shape` pixels of `in_window.stride` values, which
                // `ConvRow` describes (contract); the packed matrix has `kernel_h·kernel_w·cin_g`
                // rows (checked params); output row `oy` holds `out_w` pixels of
                // `out_window.stride ≥ offset + (g+1)·cout_g` values and belongs to this task
                // alone; the bias, when present, holds `cout` values.
                unsafe {
                    let c = out.get().add(oy * row_len + out_window.offset + g * cout_g);
                    conv_row(isa, &row, c, out_window.stride)
                };
            }
        }
    };
    let flops_per_row = 2 * out_shape.w * out_shape.c * cin_g * params.kernel_h * params.kernel_w;
    let rows_per_task = rows_per_task(out_shape.h, flops_per_row, 1);
    if rows_per_task >= out_shape.h {
        run_rows(0, out_shape.h);
    } else {
        (0..out_shape.h.div_ceil(rows_per_task))
            .into_par_iter()
            .for_each(|task| {
                let oy0 = task * rows_per_task;
                run_rows(oy0, rows_per_task.min(out_shape.h - oy0));
            });
    }
}

/// A densely connected layer in place (PWC-Net's `x = cat(conv(x), x)`): convolves channels
/// `input_channels` of `buffer` (NHWC, `shape.c` values per pixel) and writes the
/// `weights.out_channels()` outputs into channels `output_offset ..` of the same pixels, so
/// the concatenation is the buffer itself. The convolution must keep the spatial size
/// (e.g. 3×3, stride 1, padding = dilation). Same arithmetic as [`conv2d`].
///
/// # Panics
/// If the channel ranges overlap or exceed `shape.c`, the input range is not the weights'
/// input channel count, the params change the spatial size, or `buffer` is not `shape`.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_concat(
    isa: Isa,
    buffer: &mut [f32],
    shape: Shape,
    input_channels: std::ops::Range<usize>,
    output_offset: usize,
    weights: &Conv2dWeights,
    params: &Conv2dParams,
    activation: Activation,
    scratch: &mut [f32],
) {
    weights.check_params(params);
    let cout = weights.out_channels;
    let output_channels = output_offset..output_offset + cout;
    assert_eq!(
        buffer.len(),
        shape.len(),
        "conv2d_concat: buffer length does not match {shape:?}"
    );
    assert!(
        input_channels.end <= shape.c && output_channels.end <= shape.c,
        "conv2d_concat: channels {input_channels:?} / {output_channels:?} exceed {}",
        shape.c
    );
    assert!(
        input_channels.end <= output_channels.start || output_channels.end <= input_channels.start,
        "conv2d_concat: input channels {input_channels:?} overlap output channels {output_channels:?}"
    );
    let in_shape = Shape::new(shape.h, shape.w, input_channels.len());
    assert_eq!(
        in_shape.c, weights.in_channels,
        "conv2d_concat: input channels differ from the weights'"
    );
    let out_shape = Shape::new(shape.h, shape.w, cout);
    assert_eq!(
        params.output_shape(in_shape, cout),
        Some(out_shape),
        "conv2d_concat: the convolution must keep the spatial size"
    );
    let base = buffer.as_mut_ptr();
    // SAFETY: both windows describe `buffer` (its length is `shape`, both ranges fit
    // `shape.c`); the ranges are disjoint, so nothing written is read; `buffer` is borrowed
    // mutably for the whole call, so nothing else accesses it.
    unsafe {
        conv2d_windows(
            isa,
            base.cast_const(),
            in_shape,
            ChannelWindow {
                stride: shape.c,
                offset: input_channels.start,
            },
            weights,
            params,
            base,
            out_shape,
            ChannelWindow {
                stride: shape.c,
                offset: output_offset,
            },
            activation,
            scratch,
        )
    };
}

/// One output row of a convolution over an NHWC input: the shared driver of [`conv2d`],
/// [`conv2d_from_rgb8`] and the transposed convolution's phases.
#[derive(Debug)]
pub(crate) struct ConvRow<'a> {
    /// Input pixel (0, 0), channel 0.
    pub input: *const f32,
    pub in_h: usize,
    pub in_w: usize,
    /// Values per input pixel.
    pub pixel_stride: usize,
    /// First input channel read (the group's).
    pub channel_offset: usize,
    /// Input channels read per tap.
    pub cin: usize,
    pub kernel_h: usize,
    pub kernel_w: usize,
    pub stride_w: usize,
    pub dilation_h: usize,
    pub dilation_w: usize,
    /// Input row under kernel row 0 (may be outside the image).
    pub iy0: isize,
    /// Input column under kernel column 0 for output column 0 (`−pad_w`).
    pub x_origin: isize,
    /// Output columns.
    pub out_w: usize,
    /// `kernel_h · kernel_w · cin` rows, tap-major.
    pub packed: &'a PackedB,
    /// `packed.n()` values or null.
    pub bias: *const f32,
    pub activation: Activation,
}

/// The kernel positions `lo..hi` whose input coordinate `origin + t·dilation` is inside
/// `0..size`.
fn valid_taps(origin: isize, size: usize, dilation: usize, taps: usize) -> (usize, usize) {
    let d = dilation as isize;
    let lo = if origin >= 0 {
        0
    } else {
        ((-origin + d - 1) / d) as usize
    };
    let last = size as isize - 1 - origin;
    let hi = if last < 0 { 0 } else { (last / d + 1) as usize };
    let (lo, hi) = (lo.min(taps), hi.min(taps));
    (lo, hi.max(lo))
}

/// Computes one output row: `out_w` pixels of `row.packed.n()` channels, pixel `x` at
/// `c + x·ldc`.
///
/// # Safety
/// `row.input` must hold an `in_h × in_w` image of `pixel_stride` values per pixel with
/// `channel_offset + cin ≤ pixel_stride`; `row.packed` must have `kernel_h·kernel_w·cin` rows;
/// `c + x·ldc + j` must be writable by this thread alone for `x < out_w`, `j < packed.n()`;
/// `row.bias` null or `packed.n()` values.
pub(crate) unsafe fn conv_row(isa: Isa, row: &ConvRow<'_>, c: *mut f32, ldc: usize) {
    debug_assert_eq!(row.packed.k(), row.kernel_h * row.kernel_w * row.cin);
    let (ky_lo, ky_hi) = valid_taps(row.iy0, row.in_h, row.dilation_h, row.kernel_h);
    let (sw, dw) = (row.stride_w as isize, row.dilation_w);
    // Output columns whose every kernel column is inside the image.
    let x_lo = if row.x_origin >= 0 {
        0
    } else {
        (-row.x_origin + sw - 1) / sw
    } as usize;
    let last = row.in_w as isize - 1 - row.x_origin - ((row.kernel_w - 1) * dw) as isize;
    let x_hi = if last < 0 {
        0
    } else {
        (last / sw + 1) as usize
    };
    let x_lo = x_lo.min(row.out_w);
    let x_hi = x_hi.clamp(x_lo, row.out_w);
    let ps = row.pixel_stride as isize;
    let block = |x: usize, pixels: usize, kx_lo: usize, kx_hi: usize| {
        let taps_y = ky_hi - ky_lo;
        let taps_x = kx_hi - kx_lo;
        let a = if taps_y == 0 || taps_x == 0 {
            row.input
        } else {
            let iy = row.iy0 + (ky_lo * row.dilation_h) as isize;
            let ix = row.x_origin + x as isize * sw + (kx_lo * dw) as isize;
            // SAFETY: (iy, ix) is a valid tap, so inside the image.
            unsafe {
                row.input
                    .offset((iy * row.in_w as isize + ix) * ps + row.channel_offset as isize)
            }
        };
        RowBlock {
            rows: pixels,
            a,
            lda: row.stride_w * row.pixel_stride,
            k: row.cin,
            window: TapWindow {
                taps_y,
                taps_x,
                a_step_y: (row.dilation_h * row.in_w) as isize * ps,
                a_step_x: dw as isize * ps,
                b_step_y: row.kernel_w * row.cin,
                b_step_x: row.cin,
            },
            b_first_row: (ky_lo * row.kernel_w + kx_lo) * row.cin,
            // SAFETY: x < out_w, inside the caller's row.
            c: unsafe { c.add(x * ldc) },
            ldc,
            bias: row.bias,
            residual: std::ptr::null(),
            ld_residual: 0,
            activation: row.activation,
        }
    };
    if x_hi > x_lo {
        let job = block(x_lo, x_hi - x_lo, 0, row.kernel_w);
        // SAFETY: every pixel of x_lo..x_hi has all kernel columns inside the image and rows
        // ky_lo..ky_hi inside it, so all A reads are in the image; B rows are < packed.k();
        // the output pixels are the caller's.
        unsafe { compute_row_block(isa, row.packed, &job) };
    }
    for x in (0..x_lo).chain(x_hi..row.out_w) {
        let base = row.x_origin + x as isize * sw;
        let (kx_lo, kx_hi) = valid_taps(base, row.in_w, dw, row.kernel_w);
        let job = block(x, 1, kx_lo, kx_hi);
        // SAFETY: as above, with this pixel's own range of valid kernel columns.
        unsafe { compute_row_block(isa, row.packed, &job) };
    }
}

/// Plain scalar definitions.
pub mod reference {
    use super::Conv2dParams;
    use crate::engine::Shape;
    use crate::engine::kernels::Activation;

    /// `out[oy][ox][co] = act(bias[co] + Σ in[iy][ix][g·cin_g + ci] · w[co][ci][ky][kx])` with
    /// `iy = oy·s − p + ky·d` (likewise x), out-of-image taps zero, `g = co / cout_g`;
    /// accumulates in `f64`. `weight_oihw` is PyTorch's layout; `out_shape` must be the output
    /// shape.
    pub fn conv2d(
        input: &[f32],
        in_shape: Shape,
        weight_oihw: &[f32],
        bias: Option<&[f32]>,
        params: &Conv2dParams,
        out: &mut [f32],
        out_shape: Shape,
        activation: Activation,
    ) {
        let groups = params.groups;
        let (cin_g, cout_g) = (in_shape.c / groups, out_shape.c / groups);
        let (kh, kw) = (params.kernel_h, params.kernel_w);
        for oy in 0..out_shape.h {
            for ox in 0..out_shape.w {
                for co in 0..out_shape.c {
                    let g = co / cout_g;
                    let mut sum = bias.map_or(0.0, |b| f64::from(b[co]));
                    for ky in 0..kh {
                        let iy = (oy * params.stride_h + ky * params.dilation_h) as isize
                            - params.pad_h as isize;
                        if iy < 0 || iy >= in_shape.h as isize {
                            continue;
                        }
                        for kx in 0..kw {
                            let ix = (ox * params.stride_w + kx * params.dilation_w) as isize
                                - params.pad_w as isize;
                            if ix < 0 || ix >= in_shape.w as isize {
                                continue;
                            }
                            let pixel = (iy as usize * in_shape.w + ix as usize) * in_shape.c;
                            for ci in 0..cin_g {
                                let w = weight_oihw[((co * cin_g + ci) * kh + ky) * kw + kx];
                                sum += f64::from(input[pixel + g * cin_g + ci]) * f64::from(w);
                            }
                        }
                    }
                    out[(oy * out_shape.w + ox) * out_shape.c + co] = activation.apply(sum as f32);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::kernels::gemm::test_util::*;
    use proptest::prelude::*;

    #[derive(Clone, Debug)]
    struct Case {
        in_shape: Shape,
        out_channels: usize,
        params: Conv2dParams,
        with_bias: bool,
        activation: Activation,
        seed: u64,
    }

    fn check(case: &Case) {
        let Case {
            in_shape,
            out_channels,
            params,
            with_bias,
            activation,
            seed,
        } = *case;
        let out_shape = params
            .output_shape(in_shape, out_channels)
            .expect("valid case");
        let cin_g = in_shape.c / params.groups;
        let input = random_values(seed, in_shape.len());
        let weight = random_values(
            seed ^ 1,
            out_channels * cin_g * params.kernel_h * params.kernel_w,
        );
        let bias = with_bias.then(|| random_values(seed ^ 2, out_channels));
        let mut expected = vec![0.0; out_shape.len()];
        reference::conv2d(
            &input,
            in_shape,
            &weight,
            bias.as_deref(),
            &params,
            &mut expected,
            out_shape,
            activation,
        );
        let mut magnitude = vec![0.0; out_shape.len()];
        let abs_bias = bias.as_deref().map(abs_all);
        reference::conv2d(
            &abs_all(&input),
            in_shape,
            &abs_all(&weight),
            abs_bias.as_deref(),
            &params,
            &mut magnitude,
            out_shape,
            Activation::None,
        );
        let weights = Conv2dWeights::from_pytorch(
            out_channels,
            in_shape.c,
            &params,
            &weight,
            bias.as_deref(),
        );
        let mut scratch = vec![0.0; conv2d_scratch_len(&params, in_shape, out_shape)];
        for isa in Isa::all_supported() {
            let mut out = vec![f32::NAN; out_shape.len()];
            conv2d(
                isa,
                &input,
                in_shape,
                &weights,
                &params,
                &mut out,
                out_shape,
                activation,
                &mut scratch,
            );
            assert_close(
                &out,
                &expected,
                &magnitude,
                &format!("{case:?} on {}", isa.level()),
            );
        }
    }

    fn case_strategy() -> impl Strategy<Value = Case> {
        (
            (
                odd_size(40),
                odd_size(40),
                1usize..=3,
                1usize..=12,
                1usize..=12,
            ),
            (
                1usize..=5,
                1usize..=5,
                1usize..=3,
                1usize..=3,
                0usize..=3,
                0usize..=3,
            ),
            (
                1usize..=3,
                1usize..=3,
                any::<bool>(),
                any_activation(),
                any::<u64>(),
            ),
        )
            .prop_filter_map(
                "empty output",
                |(
                    (h, w, groups, cin_g, cout_g),
                    (kh, kw, sh, sw, ph, pw),
                    (dh, dw, with_bias, activation, seed),
                )| {
                    let params = Conv2dParams {
                        kernel_h: kh,
                        kernel_w: kw,
                        stride_h: sh,
                        stride_w: sw,
                        pad_h: ph,
                        pad_w: pw,
                        dilation_h: dh,
                        dilation_w: dw,
                        groups,
                    };
                    let in_shape = Shape::new(h, w, groups * cin_g);
                    params.output_shape(in_shape, groups * cout_g)?;
                    Some(Case {
                        in_shape,
                        out_channels: groups * cout_g,
                        params,
                        with_bias,
                        activation,
                        seed,
                    })
                },
            )
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]
        #[test]
        fn fast_paths_match_reference(case in case_strategy()) {
            check(&case);
        }
    }

    /// The Winograd path's shapes (3 × 3, stride 1, one group, at least 8 channels each side),
    /// with padding and dilation apart per axis: from a single output to several tasks of tiles,
    /// odd sizes whose last tiles are cut, patches reaching past every border.
    fn winograd_case() -> impl Strategy<Value = Case> {
        (
            (1usize..=26, 1usize..=26, 8usize..=40, 8usize..=40),
            (0usize..=3, 0usize..=3, 1usize..=3, 1usize..=3),
            (any::<bool>(), any::<bool>(), any::<u64>()),
        )
            .prop_filter_map(
                "the output is not empty",
                |((h, w, cin, cout), (pad_h, pad_w, dil_h, dil_w), (with_bias, leaky, seed))| {
                    let params = Conv2dParams {
                        pad_h,
                        pad_w,
                        dilation_h: dil_h,
                        dilation_w: dil_w,
                        ..Conv2dParams::square(3, 1, 0, 1)
                    };
                    let in_shape = Shape::new(h, w, cin);
                    params.output_shape(in_shape, cout)?;
                    Some(Case {
                        in_shape,
                        out_channels: cout,
                        params,
                        with_bias,
                        activation: if leaky {
                            Activation::LeakyRelu(0.1)
                        } else {
                            Activation::None
                        },
                        seed,
                    })
                },
            )
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]
        #[test]
        fn winograd_matches_reference(case in winograd_case()) {
            prop_assert!(winograd::applies(&case.params, case.in_shape.c, case.out_channels));
            check(&case);
        }
    }

    /// A tile's values do not depend on the task it falls in or on the threads: the same bits
    /// on 1, 2 and 3 threads (several tasks of tiles, dilation 2, a cut last tile row).
    #[test]
    fn winograd_gives_the_same_bits_on_every_split() {
        let (in_shape, cout) = (Shape::new(41, 38, 37), 21);
        let params = Conv2dParams::square(3, 1, 2, 2);
        let out_shape = params.output_shape(in_shape, cout).unwrap();
        let input = random_values(11, in_shape.len());
        let weight = random_values(12, cout * in_shape.c * 9);
        let bias = random_values(13, cout);
        let weights = Conv2dWeights::from_pytorch(cout, in_shape.c, &params, &weight, Some(&bias));
        let mut scratch = vec![0.0; weights.scratch_len()];
        for isa in Isa::all_supported() {
            let runs: Vec<Vec<u32>> = [1, 2, 3]
                .into_iter()
                .map(|threads| {
                    let pool = rayon::ThreadPoolBuilder::new()
                        .num_threads(threads)
                        .build()
                        .unwrap();
                    let mut out = vec![0.0; out_shape.len()];
                    pool.install(|| {
                        conv2d(
                            isa,
                            &input,
                            in_shape,
                            &weights,
                            &params,
                            &mut out,
                            out_shape,
                            Activation::LeakyRelu(0.1),
                            &mut scratch,
                        )
                    });
                    out.iter().map(|v| v.to_bits()).collect()
                })
                .collect();
            assert!(runs.iter().all(|r| *r == runs[0]), "{}", isa.level());
        }
    }

    #[test]
    #[should_panic(expected = "conv2d_scratch_len")]
    fn winograd_without_its_scratch_names_what_it_needs() {
        let params = Conv2dParams::square(3, 1, 1, 1);
        let weights = Conv2dWeights::from_pytorch(16, 16, &params, &[0.0; 16 * 16 * 9], None);
        let shape = Shape::new(4, 4, 16);
        let mut out = vec![0.0; shape.len()];
        let input = vec![0.0; shape.len()];
        let isa = Isa::portable();
        conv2d(
            isa,
            &input,
            shape,
            &weights,
            &params,
            &mut out,
            shape,
            Activation::None,
            &mut [],
        );
    }

    #[test]
    fn pwc_net_like_shapes_match_reference() {
        let cases = [
            (Shape::new(9, 13, 64), 64, Conv2dParams::square(3, 1, 1, 1)),
            (Shape::new(11, 8, 35), 33, Conv2dParams::square(3, 2, 1, 1)),
            (
                Shape::new(21, 40, 34),
                18,
                Conv2dParams::square(3, 1, 16, 16),
            ),
            (Shape::new(10, 19, 32), 17, Conv2dParams::square(3, 1, 4, 4)),
            (Shape::new(65, 63, 3), 16, Conv2dParams::square(3, 2, 1, 1)),
            (Shape::new(40, 40, 32), 40, Conv2dParams::square(3, 1, 1, 1)),
        ];
        for (i, (in_shape, out_channels, params)) in cases.into_iter().enumerate() {
            check(&Case {
                in_shape,
                out_channels,
                params,
                with_bias: true,
                activation: Activation::LeakyRelu(0.1),
                seed: i as u64,
            });
        }
    }

    /// `conv2d_concat` reads `input` channels of a wide buffer and writes `cout` channels at
    /// `out_at`; every other channel must stay as it was.
    fn check_concat(
        h: usize,
        w: usize,
        total: usize,
        input: std::ops::Range<usize>,
        out_at: usize,
        cout: usize,
        dilation: usize,
        seed: u64,
    ) {
        let shape = Shape::new(h, w, total);
        let params = Conv2dParams::square(3, 1, dilation, dilation);
        let buffer = random_values(seed, shape.len());
        let cin = input.len();
        let in_shape = Shape::new(h, w, cin);
        let out_shape = Shape::new(h, w, cout);
        let gathered: Vec<f32> = buffer
            .chunks_exact(total)
            .flat_map(|px| px[input.clone()].to_vec())
            .collect();
        let weight = random_values(seed ^ 1, cout * cin * 9);
        let bias = random_values(seed ^ 2, cout);
        let activation = Activation::LeakyRelu(0.1);
        let mut expected = vec![0.0; out_shape.len()];
        reference::conv2d(
            &gathered,
            in_shape,
            &weight,
            Some(&bias),
            &params,
            &mut expected,
            out_shape,
            activation,
        );
        let mut magnitude = vec![0.0; out_shape.len()];
        reference::conv2d(
            &abs_all(&gathered),
            in_shape,
            &abs_all(&weight),
            Some(&abs_all(&bias)),
            &params,
            &mut magnitude,
            out_shape,
            Activation::None,
        );
        let weights = Conv2dWeights::from_pytorch(cout, cin, &params, &weight, Some(&bias));
        let mut scratch = vec![0.0; weights.scratch_len()];
        for isa in Isa::all_supported() {
            let mut out = buffer.clone();
            conv2d_concat(
                isa,
                &mut out,
                shape,
                input.clone(),
                out_at,
                &weights,
                &params,
                activation,
                &mut scratch,
            );
            let what = format!(
                "concat {shape:?} {input:?} → {out_at}+{cout} on {}",
                isa.level()
            );
            let written: Vec<f32> = out
                .chunks_exact(total)
                .flat_map(|px| px[out_at..out_at + cout].to_vec())
                .collect();
            assert_close(&written, &expected, &magnitude, &what);
            for (p, (px, orig)) in out
                .chunks_exact(total)
                .zip(buffer.chunks_exact(total))
                .enumerate()
            {
                for ch in (0..total).filter(|ch| !(out_at..out_at + cout).contains(ch)) {
                    assert_eq!(px[ch], orig[ch], "{what}: pixel {p} channel {ch} changed");
                }
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 32, ..ProptestConfig::default() })]
        #[test]
        fn concat_matches_reference_on_the_slice(
            h in odd_size(20),
            w in odd_size(20),
            cin in 1usize..40,
            cout in 1usize..20,
            gap in 0usize..5,
            tail in 0usize..5,
            dilation in 1usize..=3,
            seed in any::<u64>(),
        ) {
            // The PWC-Net layout: new features in front of the ones they read.
            let total = cout + gap + cin + tail;
            check_concat(h, w, total, cout + gap..cout + gap + cin, 0, cout, dilation, seed);
        }
    }

    #[test]
    fn concat_pwc_net_layouts_and_output_after_input() {
        check_concat(6, 9, 81 + 448, 448..529, 320, 128, 1, 1);
        check_concat(5, 7, 115 + 448, 32..563, 0, 32, 1, 2);
        check_concat(9, 4, 20, 0..8, 12, 5, 2, 3);
    }

    #[test]
    #[should_panic(expected = "overlap")]
    fn concat_rejects_overlapping_ranges() {
        let params = Conv2dParams::square(3, 1, 1, 1);
        let weights = Conv2dWeights::from_pytorch(4, 8, &params, &[0.0; 4 * 8 * 9], None);
        let shape = Shape::new(3, 3, 10);
        let mut buffer = vec![0.0; shape.len()];
        conv2d_concat(
            Isa::portable(),
            &mut buffer,
            shape,
            2..10,
            0,
            &weights,
            &params,
            Activation::None,
            &mut [],
        );
    }

    #[test]
    fn output_shape_follows_pytorch() {
        let p = Conv2dParams::square(3, 2, 1, 1);
        assert_eq!(
            p.output_shape(Shape::new(604, 960, 3), 16),
            Some(Shape::new(302, 480, 16))
        );
        assert_eq!(
            Conv2dParams::square(3, 1, 16, 16).output_shape(Shape::new(5, 7, 2), 2),
            Some(Shape::new(5, 7, 2))
        );
        assert_eq!(
            Conv2dParams::square(5, 1, 0, 1).output_shape(Shape::new(4, 9, 1), 1),
            None
        );
        assert_eq!(
            Conv2dParams::square(3, 0, 0, 1).output_shape(Shape::new(4, 9, 1), 1),
            None
        );
    }
}
