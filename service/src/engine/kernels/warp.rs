//! Backward warp of an NHWC feature map by a flow field, with PWC-Net's validity mask: NVlabs'
//! `warp(x, flo)`, i.e. `grid_sample(x, grid + flo, mode="bilinear", padding_mode="zeros",
//! align_corners=True)` times the mask `grid_sample(ones, …) ≥ 0.9999`.
//!
//! Arithmetic, per output pixel `(y, x)`, in `f32` exactly as PyTorch's CPU kernels do it:
//! - `u = flow_u · scale`, `gx = (x + u) · 2 / max(W − 1, 1) − 1` (the normalised grid), then
//!   `ix = (gx + 1) · ((W − 1) / 2)` (`grid_sample`'s unnormalisation); likewise `y`;
//! - `x0 = floor(ix)`, `wx = ix − x0`, `ex = 1 − wx`; `y0 = floor(iy)`, `ny = iy − y0`,
//!   `sy = 1 − ny`; corner weights `nw = sy·ex`, `ne = sy·wx`, `sw = ny·ex`, `se = ny·wx`;
//! - the mask is `((nw + ne) + sw) + se` over the corners inside the image; below `0.9999` the
//!   output pixel is zero;
//! - otherwise `out[c] = fma(x_se[c], se, fma(x_sw[c], sw, fma(x_ne[c], ne, x_nw[c]·nw)))` over
//!   the corners inside the image (PyTorch's vectorised `grid_sample` is compiled with its
//!   multiply-adds contracted; this reproduces it bit for bit).
//!
//! Every path computes exactly these operations (the channel loop is vectorised with fused
//! multiply-adds), so the fast paths are bit-identical to the [`reference`].

use rayon::prelude::*;

use super::simd::{Simd, dispatch_fn};
use crate::engine::{Isa, Shape};

/// The mask threshold of NVlabs' warp (`mask[mask < 0.9999] = 0`).
pub const WARP_MASK_THRESHOLD: f32 = 0.9999;

/// One output pixel's corners: flat pixel indices (inside the image) and weights, in the
/// order nw, ne, sw, se; `None` when the pixel is masked out.
#[inline(always)]
fn corners(shape: Shape, y: usize, x: usize, u: f32, v: f32) -> Option<[(Option<usize>, f32); 4]> {
    let (h, w) = (shape.h, shape.w);
    let gx = (x as f32 + u) * 2.0 / (w.max(2) - 1) as f32 - 1.0;
    let gy = (y as f32 + v) * 2.0 / (h.max(2) - 1) as f32 - 1.0;
    let ix = (gx + 1.0) * ((w - 1) as f32 / 2.0);
    let iy = (gy + 1.0) * ((h - 1) as f32 / 2.0);
    let (x0, y0) = (ix.floor(), iy.floor());
    let (wx, ny) = (ix - x0, iy - y0);
    let (ex, sy) = (1.0 - wx, 1.0 - ny);
    let (xi, yi) = (x0 as isize, y0 as isize);
    let at = |cy: isize, cx: isize| {
        (cy >= 0 && cy < h as isize && cx >= 0 && cx < w as isize)
            .then(|| cy as usize * w + cx as usize)
    };
    let taps = [
        (at(yi, xi), sy * ex),
        (at(yi, xi.saturating_add(1)), sy * wx),
        (at(yi.saturating_add(1), xi), ny * ex),
        (at(yi.saturating_add(1), xi.saturating_add(1)), ny * wx),
    ];
    let mut mask = 0.0f32;
    for (index, weight) in taps {
        if index.is_some() {
            mask += weight;
        }
    }
    (mask >= WARP_MASK_THRESHOLD).then_some(taps)
}

dispatch_fn! {
    /// One output row of the warp.
    fn warp_row = warp_row_body(
        input: &[f32],
        shape: Shape,
        flow: &[f32],
        flow_scale: f32,
        y: usize,
        row: &mut [f32],
    );
}

#[inline(always)]
unsafe fn warp_row_body<S: Simd>(
    input: &[f32],
    shape: Shape,
    flow: &[f32],
    flow_scale: f32,
    y: usize,
    row: &mut [f32],
) {
    let c = shape.c;
    for (x, o) in row.chunks_exact_mut(c).enumerate() {
        let p = y * shape.w + x;
        let (u, v) = (flow[2 * p] * flow_scale, flow[2 * p + 1] * flow_scale);
        o.fill(0.0);
        let Some(taps) = corners(shape, y, x, u, v) else {
            continue;
        };
        for (index, weight) in taps {
            if let Some(q) = index {
                for (out, &value) in o.iter_mut().zip(&input[q * c..(q + 1) * c]) {
                    *out = value.mul_add(weight, *out);
                }
            }
        }
    }
}

fn check_args(input: &[f32], shape: Shape, flow: &[f32], out: &[f32]) {
    assert_eq!(input.len(), shape.len(), "warp: input length vs {shape:?}");
    assert_eq!(out.len(), shape.len(), "warp: output length vs {shape:?}");
    assert_eq!(
        flow.len(),
        shape.h * shape.w * 2,
        "warp: the flow must be h·w pixels of (u, v)"
    );
}

/// `out[y][x] = input` sampled at `(x + flow_u·flow_scale, y + flow_v·flow_scale)` as the
/// module documentation defines it (bilinear, zero outside the image, masked where less than
/// 0.9999 of the bilinear weight lies inside). `input` and `out` are NHWC of `shape`, `flow` is
/// `h × w × 2` (u, v) in pixels. Runs in rayon's current pool (split over rows).
///
/// # Panics
/// If a length does not match.
pub fn backward_warp(
    isa: Isa,
    input: &[f32],
    shape: Shape,
    flow: &[f32],
    flow_scale: f32,
    out: &mut [f32],
) {
    check_args(input, shape, flow, out);
    if out.is_empty() {
        return;
    }
    let row_len = shape.w * shape.c;
    let run = |y: usize, row: &mut [f32]| warp_row(isa, input, shape, flow, flow_scale, y, row);
    if rayon::current_num_threads() == 1 || out.len() < (1 << 15) {
        for (y, row) in out.chunks_exact_mut(row_len).enumerate() {
            run(y, row);
        }
    } else {
        out.par_chunks_exact_mut(row_len)
            .enumerate()
            .for_each(|(y, row)| run(y, row));
    }
}

/// Plain scalar definitions.
pub mod reference {
    use crate::engine::Shape;

    /// The warp as the module documentation defines it, one value at a time.
    pub fn backward_warp(
        input: &[f32],
        shape: Shape,
        flow: &[f32],
        flow_scale: f32,
        out: &mut [f32],
    ) {
        super::check_args(input, shape, flow, out);
        for y in 0..shape.h {
            for x in 0..shape.w {
                let p = y * shape.w + x;
                let (u, v) = (flow[2 * p] * flow_scale, flow[2 * p + 1] * flow_scale);
                let taps = super::corners(shape, y, x, u, v);
                for ch in 0..shape.c {
                    let mut value = 0.0f32;
                    if let Some(taps) = taps {
                        for (index, weight) in taps {
                            if let Some(q) = index {
                                value = input[q * shape.c + ch].mul_add(weight, value);
                            }
                        }
                    }
                    out[p * shape.c + ch] = value;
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

    fn check(shape: Shape, flow_range: f32, flow_scale: f32, seed: u64) {
        let input = random_values(seed, shape.len());
        let flow: Vec<f32> = random_values(seed ^ 1, shape.h * shape.w * 2)
            .iter()
            .map(|v| v * flow_range)
            .collect();
        let mut expected = vec![f32::NAN; shape.len()];
        reference::backward_warp(&input, shape, &flow, flow_scale, &mut expected);
        for isa in Isa::all_supported() {
            let mut out = vec![f32::NAN; shape.len()];
            backward_warp(isa, &input, shape, &flow, flow_scale, &mut out);
            for (i, (o, e)) in out.iter().zip(&expected).enumerate() {
                assert!(
                    o.to_bits() == e.to_bits() || (*o == 0.0 && *e == 0.0),
                    "{shape:?} flow ±{flow_range}·{flow_scale} on {}: element {i}: {o} vs {e}",
                    isa.level()
                );
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]
        #[test]
        fn fast_paths_equal_reference(
            h in odd_size(24),
            w in odd_size(24),
            c in odd_size(70),
            flow_range in prop_oneof![Just(0.0f32), Just(0.5), Just(3.0), Just(40.0)],
            flow_scale in prop_oneof![Just(1.0f32), Just(0.625), Just(5.0)],
            seed in any::<u64>(),
        ) {
            check(Shape::new(h, w, c), flow_range, flow_scale, seed);
        }
    }

    #[test]
    fn zero_flow_is_identity_up_to_grid_rounding() {
        // The normalise/unnormalise round trip of the grid is not exact in f32 (as in
        // PyTorch), so a pixel may blend ~1e-7 of a neighbour; nothing is masked.
        let shape = Shape::new(5, 7, 3);
        let input = random_values(3, shape.len());
        let flow = vec![0.0; 5 * 7 * 2];
        let mut out = vec![0.0; shape.len()];
        backward_warp(Isa::best(), &input, shape, &flow, 1.0, &mut out);
        for (i, (o, v)) in out.iter().zip(&input).enumerate() {
            assert!((o - v).abs() <= 1e-5, "element {i}: {o} vs {v}");
        }
    }

    #[test]
    fn integer_shift_moves_pixels_and_masks_the_border() {
        // u = +1: out[y][x] = in[y][x + 1]; the last column samples outside and is masked.
        let shape = Shape::new(2, 4, 1);
        let input: Vec<f32> = (0..8).map(|v| v as f32).collect();
        let flow: Vec<f32> = (0..8).flat_map(|_| [1.0, 0.0]).collect();
        let mut out = vec![f32::NAN; 8];
        backward_warp(Isa::best(), &input, shape, &flow, 1.0, &mut out);
        assert_eq!(out, vec![1.0, 2.0, 3.0, 0.0, 5.0, 6.0, 7.0, 0.0]);
    }

    #[test]
    fn half_pixel_outside_is_masked_tiny_overhang_is_kept() {
        let shape = Shape::new(1, 3, 1);
        let input = vec![1.0, 2.0, 4.0];
        // Pixel 0 at x = −0.5 (half its weight outside: masked); pixel 1 at 1.25; pixel 2 at
        // 2 + 5e-5 (weight 0.99995 inside: kept).
        let flow = vec![-0.5, 0.0, 0.25, 0.0, 5e-5, 0.0];
        let mut out = vec![f32::NAN; 3];
        backward_warp(Isa::best(), &input, shape, &flow, 1.0, &mut out);
        assert_eq!(out[0], 0.0);
        assert!((out[1] - 2.5).abs() < 1e-6, "{}", out[1]);
        assert!((out[2] - 4.0).abs() < 1e-3, "{}", out[2]);
    }

    #[test]
    fn single_pixel_image() {
        check(Shape::new(1, 1, 5), 3.0, 1.0, 11);
        check(Shape::new(1, 9, 2), 3.0, 1.0, 12);
    }
}
