//! Depthwise 2-D convolution (`groups == channels`, one `k × k` filter per channel), NHWC, with
//! bias and activation fused into the store and, optionally, the squeeze-excitation global sum
//! fused into the same pass.
//!
//! The fast paths keep one vector of channels in flight per output pixel, walk the taps with
//! fused multiply-adds, and compute four adjacent interior output pixels at once so every weight
//! vector loaded is used four times. Border pixels take the same code with the tap ranges
//! clipped to the image (zero padding), so no tap is ever bounds-checked.

use std::ops::Range;
use std::sync::Mutex;

use rayon::prelude::*;

use crate::engine::isa::Isa;
use crate::engine::kernels::Activation;
use crate::engine::kernels::simd::{self, Simd};
use crate::engine::tensor::Shape;

/// Weights and bias are padded to a multiple of this many channels, so full vectors of every
/// supported ISA can be loaded from them.
const CHANNEL_PAD: usize = 16;

/// Channels handled per pass over a row band (bounds the stack buffers of the fused sums).
const CHANNEL_BLOCK: usize = 1024;

/// The most channels whose squeeze-excitation sums can be fused (MobileNetV3 has at most 960).
pub const MAX_FUSED_SUM_CHANNELS: usize = 2048;

/// The fused sums are accumulated across rows in fixed point, in units of `2^-40`: integer
/// addition is associative, so the total is the same bits however the rows were split among
/// threads and in whatever order the bands finished. (Each row's sum is a plain `f32` sum in
/// pixel order, the same in every split.) `i128` holds `2^87` in these units: no activation
/// map overflows it.
const SUM_UNITS_PER_ONE: f64 = (1u64 << 40) as f64;

/// Fixed-point channel sums shared by the bands of one call.
struct FixedSums(Mutex<[i128; MAX_FUSED_SUM_CHANNELS]>);

impl FixedSums {
    /// Adds one band's sums of channels `c0..c0 + band.len()`.
    fn add(&self, c0: usize, band: &[i128]) {
        let mut total = self.0.lock().unwrap_or_else(|e| e.into_inner());
        for (t, &b) in total[c0..c0 + band.len()].iter_mut().zip(band) {
            *t = t.saturating_add(b);
        }
    }
}

/// Where a band adds its sums: channel `i` of the band's input is channel `first + i` of the
/// sums (a pass over a channel slice of a wider tensor).
#[derive(Clone, Copy)]
struct SumsAt<'a> {
    fixed: &'a FixedSums,
    first: usize,
}

/// `value` in the fixed-point units of [`FixedSums`] (saturating; NaN counts as 0).
fn to_fixed(value: f32) -> i128 {
    let units = f64::from(value) * SUM_UNITS_PER_ONE;
    // Through `i64` where it fits (every sum of a sane activation map: |value| < 2^22), in
    // inline instructions where `round` and `f64 as i128` are library calls (0.8 % of a
    // one-thread pass); the same value as the plain conversion, rounding half away from zero.
    if units.abs() < I64_EXACT {
        // Exact: below 2^53 `whole` and `units - whole` are representable, above it `units` is
        // an integer.
        let whole = units as i64;
        let frac = units - whole as f64;
        let rounded = if frac >= 0.5 {
            whole + 1
        } else if frac <= -0.5 {
            whole - 1
        } else {
            whole
        };
        i128::from(rounded)
    } else {
        units.round() as i128
    }
}

/// Fixed-point values below this magnitude convert through `i64` exactly.
const I64_EXACT: f64 = (1u64 << 62) as f64;

/// Channels computed together along a row by [`row_generic`] (a multiple of 16).
const CHANNEL_TILE: usize = 64;

/// Geometry of a depthwise convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DepthwiseParams {
    /// Filter size `k` (the filter is `k × k`); MobileNetV3 uses 3 and 5, any `k ≥ 1` works.
    pub kernel: usize,
    /// Stride, both axes (`≥ 1`).
    pub stride: usize,
    /// Zero padding on every side.
    pub padding: usize,
    /// Dilation, both axes (`≥ 1`).
    pub dilation: usize,
}

impl DepthwiseParams {
    /// The output shape for `input`, PyTorch's
    /// `floor((H + 2p − d(k − 1) − 1) / s) + 1` per axis, same channels; `None` when a parameter
    /// is zero or the dilated filter does not fit the padded input.
    pub fn output_shape(&self, input: Shape) -> Option<Shape> {
        if self.kernel == 0 || self.stride == 0 || self.dilation == 0 {
            return None;
        }
        let span = self.dilation * (self.kernel - 1) + 1;
        let axis = |n: usize| {
            let padded = n + 2 * self.padding;
            (padded >= span).then(|| (padded - span) / self.stride + 1)
        };
        Some(Shape::new(axis(input.h)?, axis(input.w)?, input.c))
    }
}

/// Depthwise filters in the kernels' layout: `[ky][kx][c]` with channels padded with zeros to a
/// multiple of 16, plus a (zero-padded) bias.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthwiseWeights {
    channels: usize,
    padded: usize,
    kernel: usize,
    /// `kernel · kernel · padded` values, `[ky][kx][c]`.
    weights: Vec<f32>,
    /// `padded` values.
    bias: Vec<f32>,
}

impl DepthwiseWeights {
    /// Converts PyTorch's `[channels][1][kernel][kernel]` weight and optional `[channels]` bias.
    ///
    /// # Panics
    /// If `kernel` or `channels` is zero or a length does not match.
    pub fn from_pytorch(
        channels: usize,
        kernel: usize,
        weight: &[f32],
        bias: Option<&[f32]>,
    ) -> DepthwiseWeights {
        assert!(
            channels > 0 && kernel > 0,
            "depthwise weights need channels and a kernel"
        );
        assert_eq!(
            weight.len(),
            channels * kernel * kernel,
            "depthwise weight must be [{channels}][1][{kernel}][{kernel}]"
        );
        let padded = channels.div_ceil(CHANNEL_PAD) * CHANNEL_PAD;
        let taps = kernel * kernel;
        let mut weights = vec![0.0; taps * padded];
        for c in 0..channels {
            for t in 0..taps {
                weights[t * padded + c] = weight[c * taps + t];
            }
        }
        let mut padded_bias = vec![0.0; padded];
        if let Some(bias) = bias {
            assert_eq!(
                bias.len(),
                channels,
                "depthwise bias must have {channels} values"
            );
            padded_bias[..channels].copy_from_slice(bias);
        }
        DepthwiseWeights {
            channels,
            padded,
            kernel,
            weights,
            bias: padded_bias,
        }
    }

    /// Number of channels (input = output).
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// The filters and biases of channels `range` alone (a channel slice of the layer).
    ///
    /// # Panics
    /// If `range` is empty or reaches past the channels.
    pub fn select_channels(&self, range: Range<usize>) -> DepthwiseWeights {
        assert!(
            !range.is_empty() && range.end <= self.channels,
            "channels {range:?} of a {}-channel depthwise layer",
            self.channels
        );
        let taps = self.kernel * self.kernel;
        let weight: Vec<f32> = range
            .clone()
            .flat_map(|c| (0..taps).map(move |t| (c, t)))
            .map(|(c, t)| self.weights[t * self.padded + c])
            .collect();
        DepthwiseWeights::from_pytorch(range.len(), self.kernel, &weight, Some(&self.bias[range]))
    }

    /// Filter size `k`.
    pub fn kernel(&self) -> usize {
        self.kernel
    }

    /// The weight of channel `c` at tap `(ky, kx)`.
    fn at(&self, ky: usize, kx: usize, c: usize) -> f32 {
        self.weights[(ky * self.kernel + kx) * self.padded + c]
    }
}

/// Checks that `weights` and `params` fit `in_shape` and produce `out_shape`.
fn check_geometry(
    in_shape: Shape,
    weights: &DepthwiseWeights,
    params: &DepthwiseParams,
    out_shape: Shape,
) {
    assert_eq!(
        weights.kernel, params.kernel,
        "depthwise weights are {0}×{0}, params say {1}",
        weights.kernel, params.kernel
    );
    assert_eq!(
        weights.channels, in_shape.c,
        "depthwise weights have {} channels, input {}",
        weights.channels, in_shape.c
    );
    assert_eq!(
        params.output_shape(in_shape),
        Some(out_shape),
        "depthwise output shape does not match {params:?} on {in_shape:?}"
    );
}

/// Checks every length and shape the unsafe paths rely on.
fn check(
    input: &[f32],
    in_shape: Shape,
    weights: &DepthwiseWeights,
    params: &DepthwiseParams,
    out: &[f32],
    out_shape: Shape,
    channel_sums: Option<&[f32]>,
) {
    assert_eq!(
        input.len(),
        in_shape.len(),
        "depthwise input does not fit {in_shape:?}"
    );
    assert_eq!(
        out.len(),
        out_shape.len(),
        "depthwise output does not fit {out_shape:?}"
    );
    check_geometry(in_shape, weights, params, out_shape);
    if let Some(sums) = channel_sums {
        assert_eq!(
            sums.len(),
            in_shape.c,
            "channel_sums must have one value per channel"
        );
        assert!(
            in_shape.c <= MAX_FUSED_SUM_CHANNELS,
            "fused channel sums support at most {MAX_FUSED_SUM_CHANNELS} channels, not {}",
            in_shape.c
        );
    }
}

/// `out = act(dwconv(input) + bias)` with zero padding; `out_shape` must be
/// `params.output_shape(in_shape)`.
///
/// If `channel_sums` is `Some`, it receives, per channel, the sum over all output pixels of the
/// activated output (the squeeze-excitation global pool, fused into this pass). The sums are
/// within about `1e-5` relative of the [`reference`] (accumulated per row in `f32`, across rows
/// in fixed point), and the same bits for every thread count and schedule.
///
/// # Panics
/// On any shape, length or channel mismatch.
pub fn depthwise_conv(
    isa: Isa,
    input: &[f32],
    in_shape: Shape,
    weights: &DepthwiseWeights,
    params: &DepthwiseParams,
    out: &mut [f32],
    out_shape: Shape,
    activation: Activation,
    mut channel_sums: Option<&mut [f32]>,
) {
    check(
        input,
        in_shape,
        weights,
        params,
        out,
        out_shape,
        channel_sums.as_deref(),
    );
    if let Some(sums) = channel_sums.as_deref_mut() {
        sums.fill(0.0);
    }
    if out_shape.is_empty() {
        return;
    }
    let fixed = channel_sums
        .is_some()
        .then(|| FixedSums(Mutex::new([0; MAX_FUSED_SUM_CHANNELS])));
    let geo = Geometry::new(in_shape, out_shape, params);
    let sums = fixed.as_ref().map(|fixed| SumsAt { fixed, first: 0 });
    let row_len = out_shape.w * out_shape.c;
    let work = out_shape.len() * params.kernel * params.kernel;
    let threads = rayon::current_num_threads();
    if threads == 1 || work < (1 << 17) || out_shape.h == 1 {
        band(isa, &geo, rows_of(input), weights, out, 0, activation, sums);
    } else {
        let bands = (threads * 4).min(out_shape.h);
        let rows_per_band = out_shape.h.div_ceil(bands);
        out.par_chunks_mut(rows_per_band * row_len)
            .enumerate()
            .for_each(|(i, chunk)| {
                band(
                    isa,
                    &geo,
                    rows_of(input),
                    weights,
                    chunk,
                    i * rows_per_band,
                    activation,
                    sums,
                );
            });
    }
    if let (Some(out_sums), Some(fixed)) = (channel_sums, fixed) {
        let total = fixed.0.into_inner().unwrap_or_else(|e| e.into_inner());
        for (o, &t) in out_sums.iter_mut().zip(&total) {
            *o = (t as f64 / SUM_UNITS_PER_ONE) as f32;
        }
    }
}

/// Per-channel sums of a depthwise output computed in row bands by [`depthwise_rows`]: the
/// fixed-point accumulation of [`depthwise_conv`]'s fused sums, so the bands give the same bits
/// as one call, however they were split among threads and in whatever order they finished.
pub struct ChannelSums {
    fixed: FixedSums,
    channels: usize,
}

impl std::fmt::Debug for ChannelSums {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ChannelSums")
            .field("channels", &self.channels)
            .finish_non_exhaustive()
    }
}

impl ChannelSums {
    /// Zero sums of `channels` channels.
    ///
    /// # Panics
    /// If `channels` exceeds [`MAX_FUSED_SUM_CHANNELS`].
    pub fn new(channels: usize) -> ChannelSums {
        assert!(
            channels <= MAX_FUSED_SUM_CHANNELS,
            "fused channel sums support at most {MAX_FUSED_SUM_CHANNELS} channels, not {channels}"
        );
        ChannelSums {
            fixed: FixedSums(Mutex::new([0; MAX_FUSED_SUM_CHANNELS])),
            channels,
        }
    }

    /// Channels summed.
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// Sets every sum to zero, for `channels` channels.
    ///
    /// # Panics
    /// If `channels` exceeds [`MAX_FUSED_SUM_CHANNELS`].
    pub fn reset(&mut self, channels: usize) {
        assert!(channels <= MAX_FUSED_SUM_CHANNELS);
        self.channels = channels;
        self.fixed
            .0
            .get_mut()
            .unwrap_or_else(|e| e.into_inner())
            .fill(0);
    }

    /// The sums as `f32`, one per channel (`out.len() == channels`).
    ///
    /// # Panics
    /// On a length mismatch.
    pub fn store(&mut self, out: &mut [f32]) {
        assert_eq!(out.len(), self.channels, "one sum per channel");
        let total = self.fixed.0.get_mut().unwrap_or_else(|e| e.into_inner());
        for (o, &t) in out.iter_mut().zip(total.iter()) {
            *o = (t as f64 / SUM_UNITS_PER_ONE) as f32;
        }
    }
}

/// Input rows `[lo, hi)` that output rows `[oy0, oy1)` of a depthwise convolution with `params`
/// on `in_shape` read (the filters clipped to the image; empty for no output rows).
pub fn input_rows(
    params: &DepthwiseParams,
    in_shape: Shape,
    oy0: usize,
    oy1: usize,
) -> Range<usize> {
    let out_shape = params
        .output_shape(in_shape)
        .unwrap_or(Shape::new(0, 0, in_shape.c));
    Geometry::new(in_shape, out_shape, params).input_rows(oy0, oy1)
}

/// Output rows `[oy0, oy0 + out_rows.len() / (out_w · c))` of [`depthwise_conv`], on the caller's
/// thread, from `window`: input rows `[window_row0, window_row0 + window.len() / (in_w · c))`,
/// which must hold every row [`input_rows`] names for them (the rest of the input is never read).
/// The building block of passes that compute a layer in row bands (or channel slices), so that
/// the tensors between layers stay in cache; the rows are the same bits as [`depthwise_conv`]'s.
/// With `sums = Some((sums, first))`, the rows' per-channel sums of the activated output are
/// added to channels `first..first + c` of `sums` (`first > 0`: the input is a channel slice).
///
/// # Panics
/// On any shape, length or channel mismatch, or a window that lacks a row the output reads.
pub fn depthwise_rows(
    isa: Isa,
    window: &[f32],
    window_row0: usize,
    in_shape: Shape,
    weights: &DepthwiseWeights,
    params: &DepthwiseParams,
    out_rows: &mut [f32],
    out_shape: Shape,
    oy0: usize,
    activation: Activation,
    sums: Option<(&ChannelSums, usize)>,
) {
    check_geometry(in_shape, weights, params, out_shape);
    if let Some((sums, first)) = sums {
        assert!(
            first + in_shape.c <= sums.channels,
            "channel sums are for {} channels, the input is channels {first}..{}",
            sums.channels,
            first + in_shape.c
        );
    }
    let row_len = out_shape.w * out_shape.c;
    if out_rows.is_empty() || row_len == 0 {
        return;
    }
    assert!(
        out_rows.len().is_multiple_of(row_len),
        "depthwise output rows are not whole rows of {row_len} values"
    );
    let geo = Geometry::new(in_shape, out_shape, params);
    let input = InputRows {
        data: window,
        row0: window_row0,
    };
    band(
        isa,
        &geo,
        input,
        weights,
        out_rows,
        oy0,
        activation,
        sums.map(|(s, first)| SumsAt {
            fixed: &s.fixed,
            first,
        }),
    );
}

/// Expands `$body` once per listed value of `$i` (a `const` item of type `usize` in each copy,
/// so conditions on it can be `const` blocks).
macro_rules! unroll {
    ($i:ident in [$($n:literal),*] $body:block) => {
        $({
            const $i: usize = $n;
            $body
        })*
    };
}

/// Everything the row loops need about the convolution.
#[derive(Clone, Copy, Debug)]
struct Geometry {
    in_h: usize,
    in_w: usize,
    c: usize,
    out_h: usize,
    out_w: usize,
    k: usize,
    s: usize,
    d: usize,
    p: usize,
}

impl Geometry {
    fn new(in_shape: Shape, out_shape: Shape, params: &DepthwiseParams) -> Geometry {
        Geometry {
            in_h: in_shape.h,
            in_w: in_shape.w,
            c: in_shape.c,
            out_h: out_shape.h,
            out_w: out_shape.w,
            k: params.kernel,
            s: params.stride,
            d: params.dilation,
            p: params.padding,
        }
    }

    /// Taps `[lo, hi)` of a filter starting at input coordinate `base` that fall inside
    /// `[0, n)`.
    #[inline(always)]
    fn taps(&self, base: isize, n: usize) -> (usize, usize) {
        let d = self.d as isize;
        let lo = if base >= 0 { 0 } else { (-base + d - 1) / d };
        let last = n as isize - 1 - base;
        let hi = if last < 0 {
            0
        } else {
            (last / d + 1).min(self.k as isize)
        };
        let lo = lo.min(self.k as isize);
        (lo as usize, hi.max(lo) as usize)
    }

    /// Input rows that output rows `[oy0, oy1)` read (their filters clipped to the image).
    fn input_rows(&self, oy0: usize, oy1: usize) -> Range<usize> {
        if oy1 <= oy0 {
            return 0..0;
        }
        let first = (oy0 * self.s) as isize - self.p as isize;
        let last = ((oy1 - 1) * self.s + (self.k - 1) * self.d) as isize - self.p as isize;
        let lo = first.clamp(0, self.in_h as isize) as usize;
        let hi = (last + 1).clamp(0, self.in_h as isize) as usize;
        lo..hi.max(lo)
    }

    /// Output columns `[lo, hi)` whose whole filter row lies inside the input.
    fn interior_columns(&self) -> (usize, usize) {
        let lo = self.p.div_ceil(self.s).min(self.out_w);
        let reach = self.in_w as isize - 1 + self.p as isize - ((self.k - 1) * self.d) as isize;
        let hi = if reach < 0 {
            0
        } else {
            (reach as usize / self.s + 1).min(self.out_w)
        };
        (lo, hi.max(lo))
    }
}

/// Input rows `[row0, row0 + data.len() / (in_w · c))` of a depthwise convolution: the whole
/// input (`row0 = 0`) or a window of it.
#[derive(Clone, Copy, Debug)]
struct InputRows<'a> {
    data: &'a [f32],
    row0: usize,
}

/// The whole input as [`InputRows`].
fn rows_of(input: &[f32]) -> InputRows<'_> {
    InputRows {
        data: input,
        row0: 0,
    }
}

impl InputRows<'_> {
    /// Where input row 0 would start: only offset (with `wrapping_offset`) to rows inside the
    /// window, never read outside it.
    fn origin(&self, geo: &Geometry) -> *const f32 {
        self.data
            .as_ptr()
            .wrapping_sub(self.row0 * geo.in_w * geo.c)
    }
}

/// Computes output rows `[oy0, oy0 + out_band.len() / row_len)` on the ISA of `isa`; `input`
/// holds every input row those rows read ([`input_rows`]).
fn band(
    isa: Isa,
    geo: &Geometry,
    input: InputRows<'_>,
    weights: &DepthwiseWeights,
    out_band: &mut [f32],
    oy0: usize,
    act: Activation,
    sums: Option<SumsAt<'_>>,
) {
    let rows = out_band.len() / (geo.out_w * geo.c);
    assert!(oy0 + rows <= geo.out_h && rows * geo.out_w * geo.c == out_band.len());
    let row_values = geo.in_w * geo.c;
    assert!(
        input.data.len().is_multiple_of(row_values),
        "depthwise input window is not whole rows"
    );
    let need = geo.input_rows(oy0, oy0 + rows);
    let have = input.row0..input.row0 + input.data.len() / row_values;
    assert!(
        need.is_empty() || (have.start <= need.start && need.end <= have.end),
        "depthwise output rows {oy0}..{} read input rows {need:?}, the window holds {have:?}",
        oy0 + rows
    );
    let row = row_kernel(isa, geo);
    // SAFETY: `row_kernel` returns a kernel of the ISA the `Isa` token proves; every slice
    // length was checked against the geometry by `check` and the assertion above.
    unsafe { band_rows(row, geo, input, weights, out_band, oy0, rows, act, sums) }
}

/// The row kernel for `geo`'s filter shape on `isa`.
fn row_kernel(isa: Isa, geo: &Geometry) -> RowFn {
    simd::by_isa!(isa, |path| path::select(geo))
}

/// `f32` buffer aligned for any vector width.
#[repr(C, align(64))]
struct Aligned<const N: usize>([f32; N]);

/// Runs `row` over output rows `[oy0, oy0 + rows)`, a block of channels at a time, and adds
/// the rows' channel sums to `sums`.
///
/// # Safety
/// `row` runs on this CPU (its ISA is proven by an `Isa` token); `input` holds every input row
/// that output rows `[oy0, oy0 + rows)` read (`Geometry::input_rows`), `out_band` holds `rows`
/// output rows starting at `oy0`, `weights` match `geo`.
unsafe fn band_rows(
    row: RowFn,
    geo: &Geometry,
    input: InputRows<'_>,
    weights: &DepthwiseWeights,
    out_band: &mut [f32],
    oy0: usize,
    rows: usize,
    act: Activation,
    sums: Option<SumsAt<'_>>,
) {
    let row_len = geo.out_w * geo.c;
    let origin = input.origin(geo);
    let mut row_sums = Aligned([0.0f32; CHANNEL_BLOCK + CHANNEL_PAD]);
    let mut band_sums = [0i128; CHANNEL_BLOCK];
    for c0 in (0..geo.c).step_by(CHANNEL_BLOCK) {
        let c1 = (c0 + CHANNEL_BLOCK).min(geo.c);
        band_sums[..c1 - c0].fill(0);
        for r in 0..rows {
            let out_row = out_band[r * row_len..(r + 1) * row_len].as_mut_ptr();
            let sums_out = if sums.is_some() {
                row_sums.0[..c1 - c0].fill(0.0);
                row_sums.0.as_mut_ptr()
            } else {
                std::ptr::null_mut()
            };
            // SAFETY: contract of this function; `sums_out` is null or has `c1 - c0` rounded up
            // to a vector of room.
            unsafe {
                row((
                    geo,
                    origin,
                    weights,
                    out_row,
                    oy0 + r,
                    c0,
                    c1,
                    act,
                    sums_out,
                ))
            };
            if sums.is_some() {
                for (b, &s) in band_sums.iter_mut().zip(&row_sums.0[..c1 - c0]) {
                    *b = b.saturating_add(to_fixed(s));
                }
            }
        }
        if let Some(sums) = sums {
            sums.fixed.add(sums.first + c0, &band_sums[..c1 - c0]);
        }
    }
}

/// One output row `oy`, channels `[c0, c1)`, of one filter shape on one ISA.
///
/// # Safety
/// The CPU supports the kernel's ISA; `input` is where input row 0 starts (see
/// [`InputRows::origin`]) and holds every row that output row `oy` reads; `out_row` points at
/// the start of output row `oy`; `row_sums` is null (no sums) or valid for `c1 - c0` values
/// rounded up to a multiple of the ISA's lanes.
type RowFn = unsafe fn(RowArgs<'_>);

/// Compiles the row kernels of one ISA: each filter shape with a register-blocked path is its
/// own function in its own module, hence its own codegen unit, and so is [`row_generic`] for
/// every other shape. (As one function per ISA, every shape inlined into it, LLVM took minutes
/// to optimise it, on one core.)
macro_rules! row_kernels {
    ($module:ident, $simd:ty, [$($attr:meta),*]) => {
        mod $module {
            use super::{Geometry, RowFn};
            row_kernels!(@blocked k3_s1_d1, $simd, 3, 1, 1, [$($attr),*]);
            row_kernels!(@blocked k3_s2_d1, $simd, 3, 2, 1, [$($attr),*]);
            row_kernels!(@blocked k5_s1_d1, $simd, 5, 1, 1, [$($attr),*]);
            row_kernels!(@blocked k5_s2_d1, $simd, 5, 2, 1, [$($attr),*]);
            row_kernels!(@blocked k5_s1_d2, $simd, 5, 1, 2, [$($attr),*]);

            mod any_shape {
                use super::super::{RowArgs, row_generic};
                /// [`row_generic`] on this ISA.
                ///
                /// # Safety
                /// See [`RowFn`](super::RowFn).
                #[inline(never)]
                $(#[$attr])*
                pub(super) unsafe fn row(
                    (geo, input, weights, out_row, oy, c0, c1, act, row_sums): RowArgs<'_>,
                ) {
                    // SAFETY: forwarded contract; the ISA's features are enabled here.
                    unsafe {
                        row_generic::<$simd>(geo, input, weights, out_row, oy, c0, c1, act, row_sums)
                    }
                }
            }

            /// The kernel for `geo`'s filter shape.
            pub(super) fn select(geo: &Geometry) -> RowFn {
                match (geo.k, geo.s, geo.d) {
                    (3, 1, 1) => k3_s1_d1::row,
                    (3, 2, 1) => k3_s2_d1::row,
                    (5, 1, 1) => k5_s1_d1::row,
                    (5, 2, 1) => k5_s2_d1::row,
                    (5, 1, 2) => k5_s1_d2::row,
                    _ => any_shape::row,
                }
            }
        }
    };
    (@blocked $name:ident, $simd:ty, $k:literal, $sx:literal, $d:literal, [$($attr:meta),*]) => {
        mod $name {
            use super::super::{RowArgs, row_blocked};
            /// [`row_blocked`] for this filter shape on this ISA.
            ///
            /// # Safety
            /// See [`RowFn`](super::RowFn).
            #[inline(never)]
            $(#[$attr])*
            pub(super) unsafe fn row(args: RowArgs<'_>) {
                // SAFETY: forwarded contract; the ISA's features are enabled here.
                unsafe { row_blocked::<$simd, $k, $sx, $d>(args) }
            }
        }
    };
}

simd::for_each_isa!(row_kernels);

/// The arguments of a [`RowFn`], as one value.
type RowArgs<'a> = (
    &'a Geometry,
    *const f32,
    &'a DepthwiseWeights,
    *mut f32,
    usize,
    usize,
    usize,
    Activation,
    *mut f32,
);

/// What the register-blocked kernels need about one output row.
#[derive(Clone, Copy)]
struct RowCtx {
    /// The input value at `(iy_base + ky_lo · d, 0, 0)`: the first filter row inside the image.
    /// Only offset with `wrapping_offset`, since column `-p` may lie before the buffer.
    in_row: *const f32,
    /// Values between vertically adjacent taps (`d · in_w · c`).
    tap_row_stride: isize,
    /// Channels (values between horizontally adjacent pixels).
    c: usize,
    in_w: usize,
    pad: usize,
    /// Filter rows `[ky_lo, ky_hi)` inside the image.
    ky_lo: usize,
    ky_hi: usize,
    /// `[ky][kx][c]` weights, padded channels `cp`.
    w: *const f32,
    cp: usize,
    bias: *const f32,
    out_row: *mut f32,
    /// Row sums of channel `c0`, or null (no sums).
    row_sums: *mut f32,
    c0: usize,
    act: Activation,
}

/// One output row ([`RowFn`]) for a `K × K` filter with stride `SX` and dilation `D`: output pixels in blocks of
/// 8 (or 4, 1) along the row, each input column loaded once per block and fed to every output
/// of the block that uses it, accumulators in registers; within a block the channel vectors
/// are walked in order, so each input pixel is read as one contiguous run (measured faster
/// than channel tiles, whose short strided runs the hardware prefetchers do not follow).
/// Border blocks take the same code with out-of-image columns skipped (zero padding).
///
/// # Safety
/// As [`RowFn`], on a CPU with `S`.
#[inline(always)]
unsafe fn row_blocked<S: Simd, const K: usize, const SX: usize, const D: usize>(
    (geo, input, weights, out_row, oy, c0, c1, act, row_sums): RowArgs<'_>,
) {
    let iy_base = (oy * SX) as isize - geo.p as isize;
    let (ky_lo, ky_hi) = geo.taps(iy_base, geo.in_h);
    let (x_lo, x_hi) = geo.interior_columns();
    let c = geo.c;
    let ctx = RowCtx {
        in_row: input.wrapping_offset((iy_base + (ky_lo * D) as isize) * (geo.in_w * c) as isize),
        tap_row_stride: (D * geo.in_w * c) as isize,
        c,
        in_w: geo.in_w,
        pad: geo.p,
        ky_lo,
        ky_hi,
        w: weights.weights.as_ptr(),
        cp: weights.padded,
        bias: weights.bias.as_ptr(),
        out_row,
        row_sums,
        c0,
        act,
    };
    let out_w = geo.out_w;
    let (t0, t1) = (c0, c1);
    // SAFETY: blocks stay inside `[0, out_w)`; clipped blocks skip columns outside the
    // image and unclipped ones lie in `[x_lo, x_hi)`, whose filters are inside it; rows
    // are clipped by `Geometry::taps`.
    unsafe {
        let mut ox = 0;
        while ox < x_lo {
            if x_lo - ox >= 4 {
                tile::<S, K, SX, D, 4, true>(&ctx, ox, t0, t1);
                ox += 4;
            } else {
                tile::<S, K, SX, D, 1, true>(&ctx, ox, t0, t1);
                ox += 1;
            }
        }
        // Eight pixels: eight independent chains of FMAs. With 8 lanes, for 5×5 filters only
        // (14 of 16 ymm): four chains of five taps a filter row leave AVX2's two FMA units
        // waiting on the latency (Zen 3, one thread, 5×5 rows 10–20 % faster at eight); a 3×3
        // row has fewer taps per chain and its band of columns outgrew the prefetchers (a
        // 151 × 240 × 72 3×3 row was slower at eight).
        if S::LANES >= 16 || K >= 5 {
            while ox + 8 <= x_hi {
                tile::<S, K, SX, D, 8, false>(&ctx, ox, t0, t1);
                ox += 8;
            }
        }
        while ox + 4 <= x_hi {
            tile::<S, K, SX, D, 4, false>(&ctx, ox, t0, t1);
            ox += 4;
        }
        while ox < x_hi {
            tile::<S, K, SX, D, 1, false>(&ctx, ox, t0, t1);
            ox += 1;
        }
        while ox < out_w {
            if out_w - ox >= 4 {
                tile::<S, K, SX, D, 4, true>(&ctx, ox, t0, t1);
                ox += 4;
            } else {
                tile::<S, K, SX, D, 1, true>(&ctx, ox, t0, t1);
                ox += 1;
            }
        }
    }
}

/// Output pixels `[ox, ox + P)` of the row, channels `[t0, t1)`, one vector at a time.
/// `CLIP` skips input columns outside the image; without it every column must be inside.
/// A last partial vector of channels runs through the clipping kernels (which take partial
/// vectors at run time), so each shape compiles five kernels rather than one per
/// combination of pixels, clipping, tail and sums.
///
/// # Safety
/// `ox + P ≤ out_w`; without `CLIP`, the block's filters lie inside the image horizontally.
#[inline(always)]
unsafe fn tile<
    S: Simd,
    const K: usize,
    const SX: usize,
    const D: usize,
    const P: usize,
    const CLIP: bool,
>(
    ctx: &RowCtx,
    ox: usize,
    t0: usize,
    t1: usize,
) {
    let ix0 = (ox * SX) as isize - ctx.pad as isize;
    let ncol = (P - 1) * SX + (K - 1) * D + 1;
    let (j_lo, j_hi) = if CLIP {
        let lo = (-ix0).clamp(0, ncol as isize) as usize;
        let hi = (ctx.in_w as isize - ix0).clamp(0, ncol as isize) as usize;
        (lo, hi.max(lo))
    } else {
        (0, ncol)
    };
    let mut cv = t0;
    // SAFETY: forwarded contract; `cv < t1` and full vectors only where `LANES` values remain.
    unsafe {
        while cv + S::LANES <= t1 {
            kernel::<S, K, SX, D, P, CLIP>(ctx, ix0, ox, cv, S::LANES, j_lo, j_hi);
            cv += S::LANES;
        }
        if cv < t1 {
            if CLIP {
                kernel::<S, K, SX, D, P, true>(ctx, ix0, ox, cv, t1 - cv, j_lo, j_hi);
            } else {
                // Every column of an interior pixel is inside the image: nothing is clipped.
                let ncol1 = (K - 1) * D + 1;
                for i in 0..P {
                    let ix = ix0 + (i * SX) as isize;
                    kernel::<S, K, SX, D, 1, true>(ctx, ix, ox + i, cv, t1 - cv, 0, ncol1);
                }
            }
        }
    }
}

/// `P` output pixels starting at `ox` (input column `ix0`), channels `[cv, cv + n)` with
/// `n == LANES` unless `CLIP` (the clipping kernels also serve partial vectors). Each
/// accumulator receives its taps in the reference order (`ky`, then `kx`), so results match
/// [`row_generic`] bit for bit.
///
/// # Safety
/// As [`tile`]; input columns `ix0 + j` for `j` in `[j_lo, j_hi)` are inside the image (all
/// `ncol` of them without `CLIP`).
#[inline(always)]
unsafe fn kernel<
    S: Simd,
    const K: usize,
    const SX: usize,
    const D: usize,
    const P: usize,
    const CLIP: bool,
>(
    ctx: &RowCtx,
    ix0: isize,
    ox: usize,
    cv: usize,
    n: usize,
    j_lo: usize,
    j_hi: usize,
) {
    const { assert!((P - 1) * SX + (K - 1) * D < 20 && K <= 5) };
    let c = ctx.c as isize;
    debug_assert!(CLIP || n == S::LANES);
    let tail = CLIP && n < S::LANES;
    let sums = !ctx.row_sums.is_null();
    // SAFETY: see the contract; weights and bias are padded to a multiple of 16 channels, so
    // full vectors load from them at any `cv < c`. Input pointers are formed with
    // `wrapping_offset` and only dereferenced for columns and rows inside the image.
    unsafe {
        let mut acc = [S::load(ctx.bias.add(cv)); P];
        let mut in_row = ctx.in_row.wrapping_offset(ix0 * c + cv as isize);
        let mut w_row = ctx.w.add(ctx.ky_lo * K * ctx.cp + cv);
        for _ in ctx.ky_lo..ctx.ky_hi {
            let wv: [S::V; K] = std::array::from_fn(|kx| S::load(w_row.add(kx * ctx.cp)));
            // Unrolled by the macro (LLVM leaves long loops rolled, with the accumulators on
            // the stack). The conditions on the column and tap are `const` blocks, so what a
            // shape does not have is dropped before code generation instead of left to LLVM.
            unroll!(J in [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19] {
                if const { J < (P - 1) * SX + (K - 1) * D + 1 }
                    && (!CLIP || (j_lo..j_hi).contains(&J))
                {
                    let p = in_row.wrapping_offset(J as isize * c);
                    let x = if tail { S::load_part(p, n) } else { S::load(p) };
                    unroll!(KX in [0, 1, 2, 3, 4] {
                        if const { feeds(J, KX, K, SX, D, P) } {
                            let i = (J - KX * D) / SX;
                            acc[i] = S::fma(x, wv[KX], acc[i]);
                        }
                    });
                }
            });
            in_row = in_row.wrapping_offset(ctx.tap_row_stride);
            w_row = w_row.add(K * ctx.cp);
        }
        let mut sum = S::splat(0.0);
        for (i, &a) in acc.iter().enumerate() {
            let y = simd::activate::<S>(a, ctx.act, false);
            let o = ctx.out_row.add((ox + i) * ctx.c + cv);
            if tail {
                S::store_part(o, y, n);
            } else {
                S::store(o, y);
            }
            if sums {
                sum = S::add(sum, y);
            }
        }
        if sums {
            let s = ctx.row_sums.add(cv - ctx.c0);
            S::store(s, S::add(S::load(s), sum));
        }
    }
}

/// Whether input column `j` of a block of `p` output pixels (stride `sx`) meets filter column
/// `kx` of a `k`-wide filter with dilation `d`: output `(j − kx·d) / sx` then uses it.
const fn feeds(j: usize, kx: usize, k: usize, sx: usize, d: usize, p: usize) -> bool {
    kx < k && j >= kx * d && (j - kx * d).is_multiple_of(sx) && (j - kx * d) / sx < p
}

/// One output row ([`RowFn`]) for any filter: one or four pixels at a time, the tap loop unrolled for 3 and 5.
///
/// # Safety
/// As [`RowFn`], on a CPU with `S`.
#[inline(always)]
unsafe fn row_generic<S: Simd>(
    geo: &Geometry,
    input: *const f32,
    weights: &DepthwiseWeights,
    out_row: *mut f32,
    oy: usize,
    c0: usize,
    c1: usize,
    act: Activation,
    row_sums: *mut f32,
) {
    let iy_base = (oy * geo.s) as isize - geo.p as isize;
    let (ky_lo, ky_hi) = geo.taps(iy_base, geo.in_h);
    let (x_lo, x_hi) = geo.interior_columns();
    let px = |ox: usize| Pixel {
        ix_base: (ox * geo.s) as isize - geo.p as isize,
        // SAFETY: `ox < out_w`, inside the row.
        out: unsafe { out_row.add(ox * geo.c) },
    };
    let taps = |ox: usize| geo.taps((ox * geo.s) as isize - geo.p as isize, geo.in_w);
    let rows = (ky_lo, ky_hi);
    // Channel tiles keep the filter window of a few adjacent pixels in L1 as the block slides
    // along the row (the whole row of all channels may not even fit L2).
    let mut t0 = c0;
    while t0 < c1 {
        let t1 = (t0 + CHANNEL_TILE).min(c1);
        // Null without sums; else it stays inside the row sums buffer.
        let row_sums = if row_sums.is_null() {
            row_sums
        } else {
            row_sums.wrapping_add(t0 - c0)
        };
        let (c0, c1) = (t0, t1);
        // SAFETY: tap ranges are clipped to the input by `Geometry::taps`, or
        // are the full filter on interior columns; pointers stay inside the row and buffers.
        unsafe {
            for ox in 0..x_lo {
                pixels::<S, 1, 0>(
                    geo,
                    input,
                    weights,
                    iy_base,
                    rows,
                    taps(ox),
                    [px(ox)],
                    c0,
                    c1,
                    act,
                    row_sums,
                );
            }
            let mut ox = x_lo;
            while ox + 4 <= x_hi {
                let block = [px(ox), px(ox + 1), px(ox + 2), px(ox + 3)];
                let full = (0, geo.k);
                match geo.k {
                    3 => pixels::<S, 4, 3>(
                        geo, input, weights, iy_base, rows, full, block, c0, c1, act, row_sums,
                    ),
                    5 => pixels::<S, 4, 5>(
                        geo, input, weights, iy_base, rows, full, block, c0, c1, act, row_sums,
                    ),
                    _ => pixels::<S, 4, 0>(
                        geo, input, weights, iy_base, rows, full, block, c0, c1, act, row_sums,
                    ),
                }
                ox += 4;
            }
            while ox < x_hi {
                pixels::<S, 1, 0>(
                    geo,
                    input,
                    weights,
                    iy_base,
                    rows,
                    (0, geo.k),
                    [px(ox)],
                    c0,
                    c1,
                    act,
                    row_sums,
                );
                ox += 1;
            }
            for ox in x_hi.max(x_lo)..geo.out_w {
                pixels::<S, 1, 0>(
                    geo,
                    input,
                    weights,
                    iy_base,
                    rows,
                    taps(ox),
                    [px(ox)],
                    c0,
                    c1,
                    act,
                    row_sums,
                );
            }
        }
        t0 = t1;
    }
}

/// An output pixel: where its filter starts horizontally and where it is stored.
#[derive(Clone, Copy)]
struct Pixel {
    ix_base: isize,
    out: *mut f32,
}

/// `P` output pixels of one row sharing the tap ranges `rows` × `cols`, channels `[c0, c1)`.
/// `KX > 0` promises `cols == (0, KX)`, so the tap loop is unrolled at compile time.
///
/// # Safety
/// Every tap in the ranges is inside the input for every pixel; see [`RowFn`].
#[inline(always)]
unsafe fn pixels<S: Simd, const P: usize, const KX: usize>(
    geo: &Geometry,
    input: *const f32,
    weights: &DepthwiseWeights,
    iy_base: isize,
    (ky_lo, ky_hi): (usize, usize),
    (kx_lo, kx_hi): (usize, usize),
    px: [Pixel; P],
    c0: usize,
    c1: usize,
    act: Activation,
    row_sums: *mut f32,
) {
    let c = geo.c;
    let k = geo.k;
    let cp = weights.padded;
    let w = weights.weights.as_ptr();
    let b = weights.bias.as_ptr();
    // SAFETY: see the function contract; weights and bias are padded to a
    // multiple of 16 ≥ any vector, so full loads from them at `cv < c1` are in bounds.
    unsafe {
        // Offsets of each pixel's first tap column, in values.
        let x_off: [isize; P] = std::array::from_fn(|i| px[i].ix_base * c as isize);
        let mut cv = c0;
        while cv < c1 {
            let n = (c1 - cv).min(S::LANES);
            let full = n == S::LANES;
            let mut acc = [S::load(b.add(cv)); P];
            for ky in ky_lo..ky_hi {
                let iy = (iy_base + (ky * geo.d) as isize) as usize;
                let row_ptr = input.add(iy * geo.in_w * c + cv);
                let w_row = w.add(ky * k * cp + cv);
                let (kx_lo, kx_hi) = if KX > 0 { (0, KX) } else { (kx_lo, kx_hi) };
                for kx in kx_lo..kx_hi {
                    let wv = S::load(w_row.add(kx * cp));
                    let tap = (kx * geo.d * c) as isize;
                    for i in 0..P {
                        let p = row_ptr.offset(x_off[i] + tap);
                        let x = if full { S::load(p) } else { S::load_part(p, n) };
                        acc[i] = S::fma(x, wv, acc[i]);
                    }
                }
            }
            for i in 0..P {
                let y = simd::activate::<S>(acc[i], act, false);
                let o = px[i].out.add(cv);
                if full {
                    S::store(o, y);
                } else {
                    S::store_part(o, y, n);
                }
                if !row_sums.is_null() {
                    let s = row_sums.add(cv - c0);
                    S::store(s, S::add(S::load(s), y));
                }
            }
            cv += S::LANES;
        }
    }
}

/// Plain scalar definitions the fast paths are tested against.
pub mod reference {
    use super::*;

    /// Scalar depthwise convolution; same contract as [`depthwise_conv`](super::depthwise_conv).
    /// Accumulates `bias + Σ x·w` in `f32` in tap order (`ky`, then `kx`); the channel sums in
    /// `f64`.
    pub fn depthwise_conv(
        input: &[f32],
        in_shape: Shape,
        weights: &DepthwiseWeights,
        params: &DepthwiseParams,
        out: &mut [f32],
        out_shape: Shape,
        activation: Activation,
        channel_sums: Option<&mut [f32]>,
    ) {
        check(
            input,
            in_shape,
            weights,
            params,
            out,
            out_shape,
            channel_sums.as_deref(),
        );
        let (k, s, d, p) = (
            params.kernel,
            params.stride,
            params.dilation,
            params.padding,
        );
        let c_n = in_shape.c;
        let mut sums = vec![0.0f64; c_n];
        for oy in 0..out_shape.h {
            for ox in 0..out_shape.w {
                for c in 0..c_n {
                    let mut acc = weights.bias[c];
                    for ky in 0..k {
                        let iy = (oy * s + ky * d) as isize - p as isize;
                        if iy < 0 || iy >= in_shape.h as isize {
                            continue;
                        }
                        for kx in 0..k {
                            let ix = (ox * s + kx * d) as isize - p as isize;
                            if ix < 0 || ix >= in_shape.w as isize {
                                continue;
                            }
                            let x = input[(iy as usize * in_shape.w + ix as usize) * c_n + c];
                            acc += x * weights.at(ky, kx, c);
                        }
                    }
                    let y = activation.apply(acc);
                    out[(oy * out_shape.w + ox) * c_n + c] = y;
                    sums[c] += f64::from(y);
                }
            }
        }
        if let Some(out_sums) = channel_sums {
            for (o, s) in out_sums.iter_mut().zip(sums) {
                *o = s as f32;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The `i64` fast path of `to_fixed` gives the value of the plain `f64 → i128` conversion,
    /// on both sides of its threshold, at the saturation ends and for NaN.
    #[test]
    fn to_fixed_equals_the_i128_conversion() {
        let plain = |v: f32| (f64::from(v) * SUM_UNITS_PER_ONE).round() as i128;
        let edge = (I64_EXACT / SUM_UNITS_PER_ONE) as f32;
        let mut cases = vec![
            0.0,
            -0.0,
            f32::MIN_POSITIVE,
            0.5 / SUM_UNITS_PER_ONE as f32,
            1.5 / SUM_UNITS_PER_ONE as f32,
            -2.5 / SUM_UNITS_PER_ONE as f32,
            1.0,
            -1.0,
            123.456,
            edge,
            -edge,
            edge.next_down(),
            edge.next_up(),
            -edge.next_up(),
            f32::MAX,
            f32::MIN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
        ];
        cases.extend(values(1000, 9).iter().map(|v| v * 1e3));
        // Halves and their neighbours, in units, both signs.
        for units in [0.5f64, 1.5, 2.5, 1e6 + 0.5, (1u64 << 52) as f64 + 1.0] {
            for u in [units, -units] {
                let v = (u / SUM_UNITS_PER_ONE) as f32;
                cases.extend([v, v.next_up(), v.next_down()]);
            }
        }
        for v in cases {
            assert_eq!(to_fixed(v), plain(v), "to_fixed({v:e})");
        }
        assert_eq!(to_fixed(f32::NAN), 0);
        assert_eq!(to_fixed(f32::INFINITY), i128::MAX);
    }

    fn values(n: usize, seed: u64) -> Vec<f32> {
        // Deterministic pseudo-random values in [-2, 2).
        let mut state = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (0..n)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((state >> 40) as f32 / (1u64 << 24) as f32) * 4.0 - 2.0
            })
            .collect()
    }

    /// Runs every supported ISA against the reference; tolerance `1e-5 · Σ|terms|` per output
    /// (and per channel sum, `1e-5 · Σ|outputs|`).
    fn check_all(in_shape: Shape, params: DepthwiseParams, act: Activation, bias: bool, seed: u64) {
        let Some(out_shape) = params.output_shape(in_shape) else {
            return;
        };
        let c = in_shape.c;
        let k = params.kernel;
        let input = values(in_shape.len(), seed);
        let w = values(c * k * k, seed ^ 0x5555);
        let b = values(c, seed ^ 0xaaaa);
        let weights = DepthwiseWeights::from_pytorch(c, k, &w, bias.then_some(&b[..]));
        let mut expected = vec![0.0; out_shape.len()];
        let mut expected_sums = vec![0.0; c];
        reference::depthwise_conv(
            &input,
            in_shape,
            &weights,
            &params,
            &mut expected,
            out_shape,
            act,
            Some(&mut expected_sums),
        );
        // Magnitudes: the same convolution on absolute values bounds the rounding error.
        let abs_in: Vec<f32> = input.iter().map(|v| v.abs()).collect();
        let abs_w: Vec<f32> = w.iter().map(|v| v.abs()).collect();
        let abs_b: Vec<f32> = b.iter().map(|v| v.abs()).collect();
        let abs_weights = DepthwiseWeights::from_pytorch(c, k, &abs_w, bias.then_some(&abs_b[..]));
        let mut magnitude = vec![0.0; out_shape.len()];
        let mut abs_sums = vec![0.0; c];
        reference::depthwise_conv(
            &abs_in,
            in_shape,
            &abs_weights,
            &params,
            &mut magnitude,
            out_shape,
            Activation::None,
            None,
        );
        for (p, m) in magnitude.iter().enumerate() {
            abs_sums[p % c] += 2.0 * m + 1.0;
        }
        for isa in Isa::all_supported() {
            for with_sums in [false, true] {
                let mut out = vec![f32::NAN; out_shape.len()];
                let mut sums = vec![f32::NAN; c];
                depthwise_conv(
                    isa,
                    &input,
                    in_shape,
                    &weights,
                    &params,
                    &mut out,
                    out_shape,
                    act,
                    with_sums.then_some(&mut sums[..]),
                );
                for i in 0..out.len() {
                    let tol = 2e-6 * magnitude[i] + 5e-7;
                    assert!(
                        (out[i] - expected[i]).abs() <= tol,
                        "{isa:?} {in_shape:?} {params:?} {act:?}: out[{i}] = {} vs {}",
                        out[i],
                        expected[i]
                    );
                }
                if with_sums {
                    for ch in 0..c {
                        let tol = 1e-5 * abs_sums[ch];
                        assert!(
                            (sums[ch] - expected_sums[ch]).abs() <= tol,
                            "{isa:?} {in_shape:?} {params:?}: sum[{ch}] = {} vs {}",
                            sums[ch],
                            expected_sums[ch]
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn output_shape_matches_pytorch() {
        let p = DepthwiseParams {
            kernel: 3,
            stride: 2,
            padding: 1,
            dilation: 1,
        };
        assert_eq!(
            p.output_shape(Shape::new(604, 960, 16)),
            Some(Shape::new(302, 480, 16))
        );
        assert_eq!(
            p.output_shape(Shape::new(151, 240, 8)),
            Some(Shape::new(76, 120, 8))
        );
        let p = DepthwiseParams {
            kernel: 5,
            stride: 1,
            padding: 4,
            dilation: 2,
        };
        assert_eq!(
            p.output_shape(Shape::new(38, 60, 960)),
            Some(Shape::new(38, 60, 960))
        );
        let p = DepthwiseParams {
            kernel: 5,
            stride: 1,
            padding: 0,
            dilation: 1,
        };
        assert_eq!(p.output_shape(Shape::new(4, 9, 1)), None);
        let p = DepthwiseParams {
            kernel: 3,
            stride: 0,
            padding: 0,
            dilation: 1,
        };
        assert_eq!(p.output_shape(Shape::new(4, 9, 1)), None);
    }

    #[test]
    fn from_pytorch_layout() {
        // channel 1, tap (ky=0, kx=2) is weight[1*9 + 2].
        let w: Vec<f32> = (0..18).map(|i| i as f32).collect();
        let dw = DepthwiseWeights::from_pytorch(2, 3, &w, None);
        assert_eq!(dw.at(0, 2, 1), 11.0);
        assert_eq!(dw.at(2, 1, 0), 7.0);
        assert_eq!((dw.channels(), dw.kernel()), (2, 3));
    }

    #[test]
    fn mobilenet_like_shapes() {
        let cases = [
            (Shape::new(9, 17, 16), 3, 1, 1, 1),
            (Shape::new(10, 13, 64), 3, 2, 1, 1),
            (Shape::new(11, 9, 72), 5, 2, 2, 1),
            (Shape::new(8, 12, 120), 5, 1, 2, 1),
            (Shape::new(7, 9, 184), 3, 1, 1, 1),
            (Shape::new(9, 11, 200), 5, 1, 4, 2),
        ];
        for (i, (shape, k, s, p, d)) in cases.into_iter().enumerate() {
            let params = DepthwiseParams {
                kernel: k,
                stride: s,
                padding: p,
                dilation: d,
            };
            check_all(shape, params, Activation::Hardswish, true, i as u64);
            check_all(shape, params, Activation::Relu, false, i as u64 + 100);
        }
    }

    #[test]
    fn parallel_bands_match() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        pool.install(|| {
            let params = DepthwiseParams {
                kernel: 3,
                stride: 1,
                padding: 1,
                dilation: 1,
            };
            check_all(
                Shape::new(67, 65, 40),
                params,
                Activation::Hardswish,
                true,
                7,
            );
            let params = DepthwiseParams {
                kernel: 5,
                stride: 2,
                padding: 2,
                dilation: 1,
            };
            check_all(Shape::new(63, 70, 72), params, Activation::None, true, 8);
        });
    }

    /// The daemon serves the offline bytes whatever its pool size: outputs and fused sums are
    /// the same bits on 1 to 4 threads, on every kernel path.
    #[test]
    fn every_thread_count_gives_the_same_bits() {
        let params = DepthwiseParams {
            kernel: 5,
            stride: 1,
            padding: 4,
            dilation: 2,
        };
        let in_shape = Shape::new(61, 47, 72);
        let out_shape = params.output_shape(in_shape).unwrap();
        let input = values(in_shape.len(), 31);
        let w = values(72 * 25, 32);
        let b = values(72, 33);
        let weights = DepthwiseWeights::from_pytorch(72, 5, &w, Some(&b));
        for isa in Isa::all_supported() {
            let run = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let mut out = vec![0.0; out_shape.len()];
                let mut sums = vec![0.0; 72];
                pool.install(|| {
                    depthwise_conv(
                        isa,
                        &input,
                        in_shape,
                        &weights,
                        &params,
                        &mut out,
                        out_shape,
                        Activation::Hardswish,
                        Some(&mut sums),
                    )
                });
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                (bits(&out), bits(&sums))
            };
            let one = run(1);
            for threads in 2..=4 {
                assert!(
                    run(threads) == one,
                    "{isa:?}: {threads} threads differ from 1"
                );
            }
        }
    }

    #[test]
    fn more_channels_than_a_block() {
        let params = DepthwiseParams {
            kernel: 3,
            stride: 1,
            padding: 1,
            dilation: 1,
        };
        check_all(
            Shape::new(3, 5, CHANNEL_BLOCK + 24),
            params,
            Activation::Relu,
            true,
            9,
        );
    }

    /// Every register-blocked filter shape, with channel counts whose last vector is masked
    /// (8, 24, 72, 184, 200) or full (16, 32), widths below, at and above the 8-pixel block
    /// (so 8-, 4- and 1-pixel blocks, clipped and not, all run), with and without sums.
    #[test]
    fn blocked_paths_tails_and_narrow_widths() {
        let shapes = [(3, 1, 1), (3, 2, 1), (5, 1, 1), (5, 2, 1), (5, 1, 2)];
        let mut seed = 200;
        for (k, s, d) in shapes {
            let params = DepthwiseParams {
                kernel: k,
                stride: s,
                padding: d * (k - 1) / 2,
                dilation: d,
            };
            for c in [8, 16, 24, 32, 72, 184, 200] {
                for w in [1, 2, 5, 8, 13, 29] {
                    let h = if c > 100 { 5 } else { 7 };
                    check_all(
                        Shape::new(h, w, c),
                        params,
                        Activation::Hardswish,
                        true,
                        seed,
                    );
                    seed += 1;
                }
            }
        }
    }

    /// Blocked shapes without padding (no clipped blocks, interior starts at column 0) and
    /// with more padding than the filter needs (whole blocks outside the image).
    #[test]
    fn blocked_paths_unusual_padding() {
        for (k, s, d) in [(3, 1, 1), (3, 2, 1), (5, 1, 1), (5, 2, 1), (5, 1, 2)] {
            for padding in [0, 5] {
                let params = DepthwiseParams {
                    kernel: k,
                    stride: s,
                    padding,
                    dilation: d,
                };
                check_all(
                    Shape::new(11, 23, 40),
                    params,
                    Activation::Relu,
                    true,
                    300 + padding as u64,
                );
            }
        }
    }

    /// The case proptest once shrank a failure to (its seed was in
    /// `proptest-regressions/engine/kernels/depthwise.txt`): one row of seven pixels, one
    /// channel, a 1×1 filter without bias — the narrowest generic row.
    #[test]
    fn one_channel_one_by_one_filter_on_a_single_row() {
        let params = DepthwiseParams {
            kernel: 1,
            stride: 1,
            padding: 0,
            dilation: 1,
        };
        check_all(Shape::new(1, 7, 1), params, Activation::None, false, 0);
    }

    #[test]
    fn filter_larger_than_input() {
        // Every tap of some pixels falls outside: the output is act(bias).
        let params = DepthwiseParams {
            kernel: 5,
            stride: 1,
            padding: 4,
            dilation: 2,
        };
        check_all(Shape::new(1, 1, 3), params, Activation::Hardswish, true, 10);
        check_all(Shape::new(3, 1, 7), params, Activation::Sigmoid, true, 11);
    }

    fn activation() -> impl Strategy<Value = Activation> {
        prop_oneof![
            Just(Activation::None),
            Just(Activation::Relu),
            Just(Activation::Hardswish),
            Just(Activation::Hardsigmoid),
            Just(Activation::Sigmoid),
            Just(Activation::LeakyRelu(0.1)),
        ]
    }

    fn size() -> impl Strategy<Value = usize> {
        prop_oneof![
            Just(1usize),
            Just(3),
            Just(7),
            Just(63),
            Just(65),
            1usize..20
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        #[test]
        fn matches_reference(
            h in size(),
            w in size(),
            c in prop_oneof![Just(1usize), Just(3), Just(7), Just(8), Just(16), Just(63), Just(65), 1usize..40],
            kernel in prop_oneof![Just(1usize), Just(3), Just(5), Just(2)],
            stride in 1usize..=3,
            padding in 0usize..=4,
            dilation in 1usize..=3,
            act in activation(),
            bias in any::<bool>(),
            seed in any::<u64>(),
        ) {
            // Keep each case small enough to stay fast.
            prop_assume!(h * w * c <= 40_000);
            let params = DepthwiseParams { kernel, stride, padding, dilation };
            check_all(Shape::new(h, w, c), params, act, bias, seed);
        }
    }

    /// Output rows computed band by band from windows of the input (only the rows each band
    /// reads, at their offset) are the same bits as one call, sums included.
    fn check_rows_equal_whole(
        in_shape: Shape,
        params: DepthwiseParams,
        act: Activation,
        band_rows: usize,
        seed: u64,
    ) {
        let Some(out_shape) = params.output_shape(in_shape) else {
            return;
        };
        let c = in_shape.c;
        let k = params.kernel;
        let input = values(in_shape.len(), seed);
        let weights = DepthwiseWeights::from_pytorch(
            c,
            k,
            &values(c * k * k, seed ^ 0x5555),
            Some(&values(c, seed ^ 0xaaaa)),
        );
        let in_row = in_shape.w * c;
        let out_row = out_shape.w * c;
        for isa in Isa::all_supported() {
            let mut whole = vec![0.0; out_shape.len()];
            let mut whole_sums = vec![0.0; c];
            depthwise_conv(
                isa,
                &input,
                in_shape,
                &weights,
                &params,
                &mut whole,
                out_shape,
                act,
                Some(&mut whole_sums),
            );
            let mut banded = vec![f32::NAN; out_shape.len()];
            let mut sums = ChannelSums::new(c);
            // Bands in reverse order: the fixed-point sums do not depend on it.
            let starts: Vec<usize> = (0..out_shape.h).step_by(band_rows).collect();
            for &oy0 in starts.iter().rev() {
                let oy1 = (oy0 + band_rows).min(out_shape.h);
                let need = input_rows(&params, in_shape, oy0, oy1);
                depthwise_rows(
                    isa,
                    &input[need.start * in_row..need.end * in_row],
                    need.start,
                    in_shape,
                    &weights,
                    &params,
                    &mut banded[oy0 * out_row..oy1 * out_row],
                    out_shape,
                    oy0,
                    act,
                    Some((&sums, 0)),
                );
            }
            let mut banded_sums = vec![0.0; c];
            sums.store(&mut banded_sums);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&banded),
                bits(&whole),
                "{isa:?} {in_shape:?} {params:?}"
            );
            assert_eq!(bits(&banded_sums), bits(&whole_sums), "{isa:?} sums");
        }
    }

    #[test]
    fn rows_of_a_window_equal_the_whole_for_the_mobilenet_shapes() {
        for (k, s, d) in [(3, 1, 1), (3, 2, 1), (5, 1, 1), (5, 2, 1), (5, 1, 2)] {
            let params = DepthwiseParams {
                kernel: k,
                stride: s,
                padding: (k - 1) / 2 * d,
                dilation: d,
            };
            for band_rows in [1, 2, 5] {
                check_rows_equal_whole(
                    Shape::new(23, 19, 24),
                    params,
                    Activation::Hardswish,
                    band_rows,
                    7,
                );
            }
        }
    }

    #[test]
    fn input_rows_are_clipped_to_the_image() {
        let params = DepthwiseParams {
            kernel: 5,
            stride: 1,
            padding: 4,
            dilation: 2,
        };
        let shape = Shape::new(10, 4, 8);
        assert_eq!(input_rows(&params, shape, 0, 1), 0..5);
        assert_eq!(input_rows(&params, shape, 3, 5), 0..9);
        assert_eq!(input_rows(&params, shape, 9, 10), 5..10);
        assert_eq!(input_rows(&params, shape, 4, 4), 0..0);
        let s2 = DepthwiseParams {
            kernel: 3,
            stride: 2,
            padding: 1,
            dilation: 1,
        };
        assert_eq!(input_rows(&s2, shape, 2, 3), 3..6);
    }

    #[test]
    #[should_panic(expected = "the window holds")]
    fn a_window_without_a_row_the_output_reads_is_refused() {
        let params = DepthwiseParams {
            kernel: 3,
            stride: 1,
            padding: 1,
            dilation: 1,
        };
        let shape = Shape::new(6, 4, 16);
        let weights = DepthwiseWeights::from_pytorch(16, 3, &values(16 * 9, 1), None);
        let input = values(shape.len(), 2);
        let row = 4 * 16;
        let mut out = vec![0.0; 2 * row];
        // Output rows 2..4 read input rows 1..5; the window starts at row 2.
        depthwise_rows(
            Isa::selected(),
            &input[2 * row..5 * row],
            2,
            shape,
            &weights,
            &params,
            &mut out,
            shape,
            2,
            Activation::None,
            None,
        );
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        #[test]
        fn rows_of_a_window_equal_the_whole(
            h in 1usize..24,
            w in 1usize..12,
            c in prop_oneof![Just(1usize), Just(8), Just(17), 1usize..40],
            kernel in prop_oneof![Just(1usize), Just(3), Just(5), Just(2)],
            stride in 1usize..=3,
            padding in 0usize..=4,
            dilation in 1usize..=3,
            band_rows in 1usize..6,
            act in activation(),
            seed in any::<u64>(),
        ) {
            let params = DepthwiseParams { kernel, stride, padding, dilation };
            check_rows_equal_whole(Shape::new(h, w, c), params, act, band_rows, seed);
        }
    }
}
