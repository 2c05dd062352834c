//! Bilinear resizing with PyTorch's exact CPU semantics
//! (`F.interpolate(x, size=(H, W), mode="bilinear", align_corners=...)`), and a fused
//! upsample + channel argmax that writes class labels without materialising the logits.
//!
//! Coordinates, per axis, in `f32` as PyTorch computes them:
//! - `align_corners = false`: `scale = in / out`, `src = max(scale · (dst + 0.5) − 0.5, 0)`;
//! - `align_corners = true`: `scale = (in − 1) / (out − 1)` (0 when `out == 1`), `src = scale · dst`;
//! - `i0 = floor(src)`, `i1 = i0 + (i0 < in − 1)`, `λ1 = src − i0`, `λ0 = 1 − λ1`
//!   (equal sizes map each pixel to itself).
//!
//! Values: `h0λ · (w0λ · x[h0][w0] + w1λ · x[h0][w1]) + h1λ · (w0λ · x[h1][w0] + w1λ · x[h1][w1])`,
//! unfused, in exactly this association. Every path here computes that same expression, so the
//! fast paths are bit-identical to the [`reference`].

use rayon::prelude::*;

use crate::engine::isa::Isa;
use crate::engine::kernels::simd::{by_isa, for_each_isa};
use crate::engine::tensor::Shape;

/// The row kernels compiled once per kernel path ([`for_each_isa!`]): plain Rust bodies that
/// LLVM vectorises for the path's features.
macro_rules! resize_paths {
    ($module:ident, $simd:ty, [$($attr:meta),*]) => {
        mod $module {
            use super::{Axis, Shape};

            /// [`resize_row`](super::resize_row) compiled for this path.
            ///
            /// # Safety
            /// The CPU must have this path's features.
            $(#[$attr])*
            pub(super) unsafe fn resize_row(
                input: &[f32],
                in_shape: Shape,
                ax_h: Axis,
                ax_w: Axis,
                oy: usize,
                row: &mut [f32],
            ) {
                super::resize_row(input, in_shape, ax_h, ax_w, oy, row)
            }

            /// [`argmax_band`](super::argmax_band) compiled for this path.
            ///
            /// # Safety
            /// The CPU must have this path's features.
            $(#[$attr])*
            pub(super) unsafe fn argmax_band(
                logits: &[f32],
                in_shape: Shape,
                ax_h: Axis,
                ax_w: Axis,
                oy0: usize,
                rows: usize,
                band: &mut [u8],
                stride: usize,
            ) {
                super::argmax_band(logits, in_shape, ax_h, ax_w, oy0, rows, band, stride)
            }
        }
    };
}
for_each_isa!(resize_paths);

/// Source coordinates along one axis.
#[derive(Clone, Copy, Debug)]
struct Axis {
    scale: f32,
    in_size: usize,
    out_size: usize,
    align_corners: bool,
}

/// Where output index `dst` samples: `(i0, i1, λ0, λ1)`.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Tap {
    i0: usize,
    i1: usize,
    l0: f32,
    l1: f32,
}

impl Axis {
    fn new(in_size: usize, out_size: usize, align_corners: bool) -> Axis {
        let scale = if align_corners {
            if out_size > 1 {
                (in_size - 1) as f32 / (out_size - 1) as f32
            } else {
                0.0
            }
        } else {
            in_size as f32 / out_size as f32
        };
        Axis {
            scale,
            in_size,
            out_size,
            align_corners,
        }
    }

    #[inline(always)]
    fn tap(&self, dst: usize) -> Tap {
        if self.in_size == self.out_size {
            return Tap {
                i0: dst,
                i1: dst,
                l0: 1.0,
                l1: 0.0,
            };
        }
        let src = if self.align_corners {
            self.scale * dst as f32
        } else {
            (self.scale * (dst as f32 + 0.5) - 0.5).max(0.0)
        };
        let i0 = (src as usize).min(self.in_size - 1);
        let l1 = (src - i0 as f32).clamp(0.0, 1.0);
        let i1 = i0 + usize::from(i0 < self.in_size - 1);
        Tap {
            i0,
            i1,
            l0: 1.0 - l1,
            l1,
        }
    }
}

/// One interpolated value, in PyTorch's association.
#[inline(always)]
fn lerp2(h: Tap, w: Tap, x00: f32, x01: f32, x10: f32, x11: f32) -> f32 {
    h.l0 * (w.l0 * x00 + w.l1 * x01) + h.l1 * (w.l0 * x10 + w.l1 * x11)
}

fn check_resize(input: &[f32], in_shape: Shape, out: &[f32], out_shape: Shape) {
    assert_eq!(
        input.len(),
        in_shape.len(),
        "resize input does not fit {in_shape:?}"
    );
    assert_eq!(
        out.len(),
        out_shape.len(),
        "resize output does not fit {out_shape:?}"
    );
    assert_eq!(in_shape.c, out_shape.c, "resize keeps the channel count");
    assert!(
        out_shape.is_empty() || in_shape.h > 0 && in_shape.w > 0,
        "resize of an empty image to {out_shape:?}"
    );
}

/// Bilinear resize of `input` to `out_shape` (same channels), PyTorch semantics (see the module
/// documentation); bit-identical to [`reference::resize_bilinear`].
///
/// # Panics
/// On a length or channel mismatch, or when resizing an empty image to a non-empty one.
pub fn resize_bilinear(
    isa: Isa,
    input: &[f32],
    in_shape: Shape,
    out: &mut [f32],
    out_shape: Shape,
    align_corners: bool,
) {
    check_resize(input, in_shape, out, out_shape);
    if out_shape.is_empty() {
        return;
    }
    let ax_h = Axis::new(in_shape.h, out_shape.h, align_corners);
    let ax_w = Axis::new(in_shape.w, out_shape.w, align_corners);
    let row_len = out_shape.w * out_shape.c;
    let run = |oy: usize, row: &mut [f32]| {
        by_isa!(isa, |path| {
            // SAFETY: the `Isa` token proves the CPU has the features of its path.
            unsafe { path::resize_row(input, in_shape, ax_h, ax_w, oy, row) }
        })
    };
    if out_shape.len() < (1 << 15) || rayon::current_num_threads() == 1 {
        for (oy, row) in out.chunks_exact_mut(row_len).enumerate() {
            run(oy, row);
        }
    } else {
        out.par_chunks_exact_mut(row_len)
            .with_min_len((1 << 14) / row_len + 1)
            .enumerate()
            .for_each(|(oy, row)| run(oy, row));
    }
}

#[inline(always)]
fn resize_row(input: &[f32], in_shape: Shape, ax_h: Axis, ax_w: Axis, oy: usize, row: &mut [f32]) {
    let c = in_shape.c;
    let h = ax_h.tap(oy);
    let r0 = &input[h.i0 * in_shape.w * c..(h.i0 + 1) * in_shape.w * c];
    let r1 = &input[h.i1 * in_shape.w * c..(h.i1 + 1) * in_shape.w * c];
    for (ox, o) in row.chunks_exact_mut(c).enumerate() {
        let w = ax_w.tap(ox);
        let (a, b) = (&r0[w.i0 * c..][..c], &r0[w.i1 * c..][..c]);
        let (d, e) = (&r1[w.i0 * c..][..c], &r1[w.i1 * c..][..c]);
        for ch in 0..c {
            o[ch] = lerp2(h, w, a[ch], b[ch], d[ch], e[ch]);
        }
    }
}

/// Floats of horizontally interpolated logits per buffer (two buffers on the stack per task).
const ROW_BUFFER: usize = 4096;
/// Most output columns processed per chunk.
const MAX_CHUNK: usize = 1024;

/// Fused bilinear upsample of `logits` (`in_shape`, `c ≤ 256` classes) to `out_h × out_w`
/// (`align_corners` as given) and argmax over classes: `labels[y · label_row_stride + x]` is the
/// class with the largest interpolated logit, the lowest index on exact ties (`torch.argmax`'s
/// first maximum). Only bytes `[0, out_w)` of each label row are written.
///
/// The interpolated values are computed with the same expression as [`resize_bilinear`], so the
/// labels equal `argmax(resize_bilinear(logits))` exactly (NaN logits aside). Works on column
/// chunks with fixed-size stack buffers: horizontally interpolated input rows are cached and
/// reused by every output row between the same two input rows. Parallel over output row bands.
///
/// # Panics
/// If `logits` does not fit `in_shape`, there are no or more than 256 classes, the input is
/// empty while the output is not, `label_row_stride < out_w`, or `labels` is too short for
/// `out_h` rows.
pub fn upsample_argmax(
    isa: Isa,
    logits: &[f32],
    in_shape: Shape,
    out_h: usize,
    out_w: usize,
    align_corners: bool,
    labels: &mut [u8],
    label_row_stride: usize,
) {
    check_argmax(logits, in_shape, out_h, out_w, labels, label_row_stride);
    if out_h == 0 || out_w == 0 {
        return;
    }
    let ax_h = Axis::new(in_shape.h, out_h, align_corners);
    let ax_w = Axis::new(in_shape.w, out_w, align_corners);
    let labels = &mut labels[..(out_h - 1) * label_row_stride + out_w];
    let run = |oy0: usize, band: &mut [u8]| {
        let rows = band.len().div_ceil(label_row_stride);
        by_isa!(isa, |path| {
            // SAFETY: the `Isa` token proves the CPU has the features of its path.
            unsafe {
                path::argmax_band(
                    logits,
                    in_shape,
                    ax_h,
                    ax_w,
                    oy0,
                    rows,
                    band,
                    label_row_stride,
                )
            }
        })
    };
    let threads = rayon::current_num_threads();
    let work = out_h * out_w * in_shape.c;
    if threads == 1 || work < (1 << 16) {
        run(0, labels);
    } else {
        let bands = (threads * 4).min(out_h);
        let rows_per_band = out_h.div_ceil(bands);
        labels
            .par_chunks_mut(rows_per_band * label_row_stride)
            .enumerate()
            .for_each(|(i, band)| run(i * rows_per_band, band));
    }
}

fn check_argmax(
    logits: &[f32],
    in_shape: Shape,
    out_h: usize,
    out_w: usize,
    labels: &[u8],
    label_row_stride: usize,
) {
    assert_eq!(
        logits.len(),
        in_shape.len(),
        "logits do not fit {in_shape:?}"
    );
    assert!(
        (1..=256).contains(&in_shape.c),
        "upsample_argmax needs 1 to 256 classes, got {}",
        in_shape.c
    );
    assert!(
        label_row_stride >= out_w,
        "label row stride {label_row_stride} < width {out_w}"
    );
    if out_h > 0 && out_w > 0 {
        assert!(
            in_shape.h > 0 && in_shape.w > 0,
            "upsample_argmax of an empty image"
        );
        assert!(
            labels.len() >= (out_h - 1) * label_row_stride + out_w,
            "labels hold {} bytes, {out_h} rows of stride {label_row_stride} need {}",
            labels.len(),
            (out_h - 1) * label_row_stride + out_w
        );
    }
}

/// Horizontally interpolated input row `iy` for output columns `[x0, x0 + n)`, class-planar:
/// `t[c · n + x]`.
#[inline(always)]
fn interp_row(logits: &[f32], in_shape: Shape, iy: usize, taps: &[Tap], t: &mut [f32]) {
    let c = in_shape.c;
    let n = taps.len();
    let row = &logits[iy * in_shape.w * c..(iy + 1) * in_shape.w * c];
    for (x, w) in taps.iter().enumerate() {
        let a = &row[w.i0 * c..][..c];
        let b = &row[w.i1 * c..][..c];
        for ch in 0..c {
            t[ch * n + x] = w.l0 * a[ch] + w.l1 * b[ch];
        }
    }
}

/// Output rows `[oy0, oy0 + rows)` into `band` (row `oy0` at offset 0).
#[inline(always)]
fn argmax_band(
    logits: &[f32],
    in_shape: Shape,
    ax_h: Axis,
    ax_w: Axis,
    oy0: usize,
    rows: usize,
    band: &mut [u8],
    stride: usize,
) {
    let c = in_shape.c;
    let chunk = (ROW_BUFFER / c).clamp(1, MAX_CHUNK);
    let mut taps = [Tap {
        i0: 0,
        i1: 0,
        l0: 0.0,
        l1: 0.0,
    }; MAX_CHUNK];
    // Two cached horizontally interpolated input rows and which input row each holds.
    let mut bufs = [[0.0f32; ROW_BUFFER]; 2];
    let mut best = [0.0f32; MAX_CHUNK];
    let mut arg = [0u32; MAX_CHUNK];
    let out_w = ax_w.out_size;
    for x0 in (0..out_w).step_by(chunk) {
        let n = chunk.min(out_w - x0);
        for (x, t) in taps[..n].iter_mut().enumerate() {
            *t = ax_w.tap(x0 + x);
        }
        let mut held = [usize::MAX; 2];
        for r in 0..rows {
            let h = ax_h.tap(oy0 + r);
            // Slot 0 must hold input row h.i0 and slot 1 row h.i1. Moving down the image, the
            // old bottom row usually becomes the new top one.
            if held[0] != h.i0 && held[1] == h.i0 {
                bufs.swap(0, 1);
                held.swap(0, 1);
            }
            for (slot, want) in [(0usize, h.i0), (1, h.i1)] {
                if held[slot] != want {
                    interp_row(logits, in_shape, want, &taps[..n], &mut bufs[slot][..c * n]);
                    held[slot] = want;
                }
            }
            let [t0, t1] = &bufs;
            let (best, arg) = (&mut best[..n], &mut arg[..n]);
            let (hl0, hl1) = (h.l0, h.l1);
            let (p0, p1) = (&t0[..n], &t1[..n]);
            for x in 0..n {
                best[x] = hl0 * p0[x] + hl1 * p1[x];
                arg[x] = 0;
            }
            for ch in 1..c {
                let (p0, p1) = (&t0[ch * n..][..n], &t1[ch * n..][..n]);
                for x in 0..n {
                    let v = hl0 * p0[x] + hl1 * p1[x];
                    let gt = v > best[x];
                    best[x] = if gt { v } else { best[x] };
                    arg[x] = if gt { ch as u32 } else { arg[x] };
                }
            }
            let out = &mut band[r * stride + x0..][..n];
            for (o, &a) in out.iter_mut().zip(arg.iter()) {
                *o = a as u8;
            }
        }
    }
}

/// Plain scalar definitions the fast paths are tested against.
pub mod reference {
    use super::*;

    /// Scalar bilinear resize, PyTorch semantics (see the module documentation).
    pub fn resize_bilinear(
        input: &[f32],
        in_shape: Shape,
        out: &mut [f32],
        out_shape: Shape,
        align_corners: bool,
    ) {
        check_resize(input, in_shape, out, out_shape);
        if out_shape.is_empty() {
            return;
        }
        let ax_h = Axis::new(in_shape.h, out_shape.h, align_corners);
        let ax_w = Axis::new(in_shape.w, out_shape.w, align_corners);
        let c = in_shape.c;
        let at = |y: usize, x: usize, ch: usize| input[(y * in_shape.w + x) * c + ch];
        for oy in 0..out_shape.h {
            let h = ax_h.tap(oy);
            for ox in 0..out_shape.w {
                let w = ax_w.tap(ox);
                for ch in 0..c {
                    out[(oy * out_shape.w + ox) * c + ch] = lerp2(
                        h,
                        w,
                        at(h.i0, w.i0, ch),
                        at(h.i0, w.i1, ch),
                        at(h.i1, w.i0, ch),
                        at(h.i1, w.i1, ch),
                    );
                }
            }
        }
    }

    /// Index of the first maximum of `values` (`torch.argmax`), 0 for an empty slice.
    pub fn argmax(values: &[f32]) -> usize {
        let mut best = 0;
        for (i, &v) in values.iter().enumerate() {
            if v > values[best] {
                best = i;
            }
        }
        best
    }

    /// Reference resize followed by a per-pixel [`argmax`]; same contract as
    /// [`upsample_argmax`](super::upsample_argmax) (allocates the upsampled logits).
    pub fn upsample_argmax(
        logits: &[f32],
        in_shape: Shape,
        out_h: usize,
        out_w: usize,
        align_corners: bool,
        labels: &mut [u8],
        label_row_stride: usize,
    ) {
        check_argmax(logits, in_shape, out_h, out_w, labels, label_row_stride);
        let out_shape = Shape::new(out_h, out_w, in_shape.c);
        let mut up = vec![0.0; out_shape.len()];
        resize_bilinear(logits, in_shape, &mut up, out_shape, align_corners);
        for y in 0..out_h {
            for x in 0..out_w {
                let px = &up[(y * out_w + x) * in_shape.c..][..in_shape.c];
                labels[y * label_row_stride + x] = argmax(px) as u8;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut state = seed ^ 0x9e37_79b9_7f4a_7c15;
        (0..n)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((state >> 40) as f32 / (1u64 << 24) as f32) * 8.0 - 4.0
            })
            .collect()
    }

    fn check_resize_all(in_shape: Shape, out_shape: Shape, align: bool, seed: u64) {
        let input = values(in_shape.len(), seed);
        let mut expected = vec![0.0; out_shape.len()];
        reference::resize_bilinear(&input, in_shape, &mut expected, out_shape, align);
        for isa in Isa::all_supported() {
            let mut out = vec![f32::NAN; out_shape.len()];
            resize_bilinear(isa, &input, in_shape, &mut out, out_shape, align);
            // Exact: every path evaluates the same expression.
            assert!(
                out.iter()
                    .zip(&expected)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{isa:?} {in_shape:?} -> {out_shape:?} align={align}"
            );
        }
    }

    fn check_argmax_all(logits: &[f32], in_shape: Shape, out_h: usize, out_w: usize, align: bool) {
        let stride = out_w + 3;
        let mut expected = vec![0xEEu8; out_h * stride];
        reference::upsample_argmax(logits, in_shape, out_h, out_w, align, &mut expected, stride);
        for isa in Isa::all_supported() {
            let mut labels = vec![0xEEu8; out_h * stride];
            upsample_argmax(
                isa,
                logits,
                in_shape,
                out_h,
                out_w,
                align,
                &mut labels,
                stride,
            );
            assert_eq!(
                labels, expected,
                "{isa:?} {in_shape:?} -> {out_h}x{out_w} align={align}"
            );
        }
    }

    #[test]
    fn known_values_align_corners_false() {
        // 2 → 4 along w: PyTorch gives [0, 0.25, 0.75, 1] · (x1 − x0) + x0.
        let input = [0.0, 4.0];
        let mut out = [0.0; 4];
        reference::resize_bilinear(
            &input,
            Shape::new(1, 2, 1),
            &mut out,
            Shape::new(1, 4, 1),
            false,
        );
        assert_eq!(out, [0.0, 1.0, 3.0, 4.0]);
        reference::resize_bilinear(
            &input,
            Shape::new(1, 2, 1),
            &mut out,
            Shape::new(1, 4, 1),
            true,
        );
        assert_eq!(out, [0.0, 4.0 / 3.0, 8.0 / 3.0, 4.0]);
    }

    #[test]
    fn one_pixel_in_and_out() {
        for align in [false, true] {
            check_resize_all(Shape::new(1, 1, 5), Shape::new(7, 3, 5), align, 1);
            check_resize_all(Shape::new(7, 3, 5), Shape::new(1, 1, 5), align, 2);
            check_resize_all(Shape::new(1, 1, 1), Shape::new(1, 1, 1), align, 3);
            let logits = values(6, 4);
            check_argmax_all(&logits, Shape::new(1, 1, 6), 5, 9, align);
            let logits = values(7 * 3 * 6, 5);
            check_argmax_all(&logits, Shape::new(7, 3, 6), 1, 1, align);
        }
    }

    #[test]
    fn model_like_sizes() {
        for align in [false, true] {
            let logits = values(19 * 30 * 6, 6);
            check_argmax_all(&logits, Shape::new(19, 30, 6), 151, 240, align);
            check_resize_all(Shape::new(10, 15, 128), Shape::new(19, 30, 128), align, 7);
        }
        // Wide enough for several column chunks, many classes.
        let logits = values(5 * 40 * 21, 8);
        check_argmax_all(&logits, Shape::new(5, 40, 21), 17, 2100, false);
        let logits = values(3 * 4 * 256, 9);
        check_argmax_all(&logits, Shape::new(3, 4, 256), 9, 35, true);
    }

    #[test]
    fn ties_resolve_to_the_lowest_class() {
        // All classes equal everywhere: class 0.
        let logits = vec![1.5f32; 4 * 5 * 6];
        check_argmax_all(&logits, Shape::new(4, 5, 6), 9, 11, false);
        let mut labels = vec![9u8; 9 * 11];
        upsample_argmax(
            Isa::best(),
            &logits,
            Shape::new(4, 5, 6),
            9,
            11,
            false,
            &mut labels,
            11,
        );
        assert!(labels.iter().all(|&l| l == 0));
        // Classes 2 and 4 tie above the rest: class 2.
        let mut logits = vec![0.0f32; 4 * 5 * 6];
        for px in logits.chunks_exact_mut(6) {
            px[2] = 3.0;
            px[4] = 3.0;
        }
        for isa in Isa::all_supported() {
            upsample_argmax(
                isa,
                &logits,
                Shape::new(4, 5, 6),
                9,
                11,
                true,
                &mut labels,
                11,
            );
            assert!(labels.iter().all(|&l| l == 2), "{isa:?}");
        }
        // Integer-valued logits make many interpolated ties.
        let ints: Vec<f32> = values(6 * 7 * 4, 10).iter().map(|v| v.round()).collect();
        check_argmax_all(&ints, Shape::new(6, 7, 4), 25, 29, false);
        check_argmax_all(&ints, Shape::new(6, 7, 4), 11, 13, true);
    }

    #[test]
    fn labels_outside_rows_untouched() {
        let logits = values(3 * 3 * 6, 11);
        let mut labels = vec![0xEEu8; 4 * 10];
        upsample_argmax(
            Isa::best(),
            &logits,
            Shape::new(3, 3, 6),
            4,
            7,
            false,
            &mut labels,
            10,
        );
        for y in 0..4 {
            assert!(labels[y * 10 + 7..y * 10 + 10].iter().all(|&b| b == 0xEE));
            assert!(labels[y * 10..y * 10 + 7].iter().all(|&b| b < 6));
        }
    }

    #[test]
    fn parallel_matches() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        pool.install(|| {
            let logits = values(13 * 20 * 6, 12);
            check_argmax_all(&logits, Shape::new(13, 20, 6), 103, 161, false);
            check_resize_all(Shape::new(13, 20, 24), Shape::new(71, 65, 24), true, 13);
        });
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

    /// The case proptest once shrank a failure to (its seed was in
    /// `proptest-regressions/engine/kernels/resize.txt`): a 1×1 map of two channels whose
    /// rounded logits may tie, upsampled to 1×1, and one with an exact tie: broken as the
    /// reference breaks ties.
    #[test]
    fn argmax_of_a_single_pixel_with_tied_logits() {
        let mut logits = values(2, 7852474049662331704);
        logits.iter_mut().for_each(|v| *v = v.round());
        check_argmax_all(&logits, Shape::new(1, 1, 2), 1, 1, false);
        check_argmax_all(&[1.0, 1.0], Shape::new(1, 1, 2), 1, 1, false);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        #[test]
        fn resize_matches_reference(
            ih in size(), iw in size(), oh in size(), ow in size(),
            c in prop_oneof![Just(1usize), Just(3), Just(7), Just(63), Just(65), 1usize..20],
            align in any::<bool>(), seed in any::<u64>(),
        ) {
            prop_assume!((ih * iw + oh * ow) * c <= 60_000);
            check_resize_all(Shape::new(ih, iw, c), Shape::new(oh, ow, c), align, seed);
        }

        #[test]
        fn argmax_matches_reference(
            ih in size(), iw in size(), oh in size(), ow in size(),
            c in prop_oneof![Just(1usize), Just(2), Just(6), Just(21), 1usize..40],
            align in any::<bool>(), integral in any::<bool>(), seed in any::<u64>(),
        ) {
            let mut logits = values(ih * iw * c, seed);
            if integral {
                // Coarse values: many exact ties.
                logits.iter_mut().for_each(|v| *v = v.round());
            }
            check_argmax_all(&logits, Shape::new(ih, iw, c), oh, ow, align);
        }
    }
}
