//! The cost volume of PWC-Net (NVlabs' `Correlation(pad_size=4, kernel_size=1,
//! max_displacement=4, stride1=1, stride2=1)` divided by the channel count): for every pixel
//! and every displacement `(dx, dy) ∈ [−d, d]²`, the channel mean of `f1[y][x] · f2[y+dy][x+dx]`,
//! zero where the displaced pixel is outside the image.
//!
//! Output channel `(dy + d)·(2d + 1) + (dx + d)` (displacement rows outer, as the NVlabs and
//! spatial-correlation-sampler layouts), written into a channel range of a wider NHWC buffer so
//! the decoder's concatenation needs no copy. An activation is fused (PWC-Net applies
//! LeakyReLU(0.1) right after the normalisation).
//!
//! Fast path: each dot product runs over the channels in SIMD registers (two accumulators),
//! reduced once per displacement; parallel over output rows.

use rayon::prelude::*;

use super::Activation;
use super::simd::{Simd, dispatch_fn};
use crate::engine::{Isa, Shape};

/// Where the cost volume goes: channels `offset .. offset + (2d+1)²` of pixels of `stride`
/// values each.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CostVolumeOut {
    /// Values per output pixel (the wider buffer's channel count).
    pub stride: usize,
    /// First output channel.
    pub offset: usize,
}

/// Channels of the cost volume for `max_displacement`: `(2d + 1)²`.
pub const fn cost_volume_channels(max_displacement: usize) -> usize {
    (2 * max_displacement + 1) * (2 * max_displacement + 1)
}

/// Largest SIMD width (AVX-512) in lanes: the size of the reduction scratch.
const MAX_LANES: usize = 16;

dispatch_fn! {
    /// One output row of the cost volume.
    fn cost_volume_row = cost_volume_row_body(
        f1: &[f32],
        f2: &[f32],
        shape: Shape,
        d: usize,
        y: usize,
        row: &mut [f32],
        out: CostVolumeOut,
        activation: Activation,
    );
}

/// `Σ a[i]·b[i]` for `i < n`, in SIMD accumulators.
///
/// # Safety
/// `S` must be supported; `a` and `b` must be valid for `n` reads.
#[inline(always)]
unsafe fn dot<S: Simd>(a: *const f32, b: *const f32, n: usize) -> f32 {
    // SAFETY: the caller guarantees the ISA; every load is inside `[0, n)` (full vectors while
    // `i + LANES ≤ n`, then a partial one of `n − i` lanes); `lanes` holds `MAX_LANES ≥ LANES`.
    unsafe {
        let mut acc0 = S::splat(0.0);
        let mut acc1 = S::splat(0.0);
        let mut i = 0;
        while i + 2 * S::LANES <= n {
            acc0 = S::fma(S::load(a.add(i)), S::load(b.add(i)), acc0);
            acc1 = S::fma(
                S::load(a.add(i + S::LANES)),
                S::load(b.add(i + S::LANES)),
                acc1,
            );
            i += 2 * S::LANES;
        }
        if i + S::LANES <= n {
            acc0 = S::fma(S::load(a.add(i)), S::load(b.add(i)), acc0);
            i += S::LANES;
        }
        if i < n {
            acc1 = S::fma(
                S::load_part(a.add(i), n - i),
                S::load_part(b.add(i), n - i),
                acc1,
            );
        }
        let mut lanes = [0.0f32; MAX_LANES];
        S::store(lanes.as_mut_ptr(), S::add(acc0, acc1));
        lanes[..S::LANES].iter().sum()
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn cost_volume_row_body<S: Simd>(
    f1: &[f32],
    f2: &[f32],
    shape: Shape,
    d: usize,
    y: usize,
    row: &mut [f32],
    out: CostVolumeOut,
    activation: Activation,
) {
    let (h, w, c) = (shape.h, shape.w, shape.c);
    let side = 2 * d + 1;
    let channels = c as f32;
    for x in 0..w {
        let a = &f1[(y * w + x) * c..][..c];
        let o = &mut row[x * out.stride + out.offset..][..side * side];
        for (j, dy) in (-(d as isize)..=d as isize).enumerate() {
            let y2 = y as isize + dy;
            let cells = &mut o[j * side..(j + 1) * side];
            if y2 < 0 || y2 >= h as isize {
                cells.fill(activation.apply(0.0));
                continue;
            }
            for (i, dx) in (-(d as isize)..=d as isize).enumerate() {
                let x2 = x as isize + dx;
                cells[i] = if x2 < 0 || x2 >= w as isize {
                    activation.apply(0.0)
                } else {
                    let b = &f2[(y2 as usize * w + x2 as usize) * c..][..c];
                    // SAFETY: `S` is supported (contract); `a` and `b` hold `c` values each.
                    let sum = unsafe { dot::<S>(a.as_ptr(), b.as_ptr(), c) };
                    activation.apply(sum / channels)
                };
            }
        }
    }
}

fn check_args(
    f1: &[f32],
    f2: &[f32],
    shape: Shape,
    max_displacement: usize,
    out: &[f32],
    layout: CostVolumeOut,
) {
    assert!(shape.c > 0, "cost_volume: features have no channels");
    assert_eq!(f1.len(), shape.len(), "cost_volume: f1 length vs {shape:?}");
    assert_eq!(f2.len(), shape.len(), "cost_volume: f2 length vs {shape:?}");
    assert!(
        layout.offset + cost_volume_channels(max_displacement) <= layout.stride,
        "cost_volume: {} channels at offset {} exceed the output stride {}",
        cost_volume_channels(max_displacement),
        layout.offset,
        layout.stride
    );
    assert_eq!(
        out.len(),
        shape.h * shape.w * layout.stride,
        "cost_volume: output must hold h·w pixels of the stride"
    );
}

/// `out[y][x][offset + (dy+d)(2d+1) + (dx+d)] = activation(Σ_c f1[y][x][c] · f2[y+dy][x+dx][c] / C)`,
/// zero (before the activation) where `(y+dy, x+dx)` is outside the image; `f1` and `f2` are
/// NHWC of `shape`, `out` holds `h·w` pixels of `layout.stride` values, the other channels
/// untouched. Runs in rayon's current pool (split over rows).
///
/// # Panics
/// If a length does not match, the features have no channels, or the channel range does not
/// fit the stride.
#[allow(clippy::too_many_arguments)]
pub fn cost_volume(
    isa: Isa,
    f1: &[f32],
    f2: &[f32],
    shape: Shape,
    max_displacement: usize,
    out: &mut [f32],
    layout: CostVolumeOut,
    activation: Activation,
) {
    check_args(f1, f2, shape, max_displacement, out, layout);
    if out.is_empty() {
        return;
    }
    let row_len = shape.w * layout.stride;
    let run = |y: usize, row: &mut [f32]| {
        cost_volume_row(
            isa,
            f1,
            f2,
            shape,
            max_displacement,
            y,
            row,
            layout,
            activation,
        )
    };
    let flops_per_row = 2 * shape.w * shape.c * cost_volume_channels(max_displacement);
    if rayon::current_num_threads() == 1 || flops_per_row * shape.h < (1 << 20) {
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
    use super::{CostVolumeOut, cost_volume_channels};
    use crate::engine::Shape;
    use crate::engine::kernels::Activation;

    /// The cost volume as documented on [`super::cost_volume`], accumulated in `f64`.
    pub fn cost_volume(
        f1: &[f32],
        f2: &[f32],
        shape: Shape,
        max_displacement: usize,
        out: &mut [f32],
        layout: CostVolumeOut,
        activation: Activation,
    ) {
        super::check_args(f1, f2, shape, max_displacement, out, layout);
        let d = max_displacement as isize;
        let side = 2 * max_displacement + 1;
        for y in 0..shape.h {
            for x in 0..shape.w {
                for k in 0..cost_volume_channels(max_displacement) {
                    let (dy, dx) = ((k / side) as isize - d, (k % side) as isize - d);
                    let (y2, x2) = (y as isize + dy, x as isize + dx);
                    let mut sum = 0.0f64;
                    if y2 >= 0 && y2 < shape.h as isize && x2 >= 0 && x2 < shape.w as isize {
                        let p1 = (y * shape.w + x) * shape.c;
                        let p2 = (y2 as usize * shape.w + x2 as usize) * shape.c;
                        for c in 0..shape.c {
                            sum += f64::from(f1[p1 + c]) * f64::from(f2[p2 + c]);
                        }
                    }
                    let value = (sum / shape.c as f64) as f32;
                    out[(y * shape.w + x) * layout.stride + layout.offset + k] =
                        activation.apply(value);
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

    fn check(shape: Shape, d: usize, extra_before: usize, extra_after: usize, seed: u64) {
        let layout = CostVolumeOut {
            stride: extra_before + cost_volume_channels(d) + extra_after,
            offset: extra_before,
        };
        let f1 = random_values(seed, shape.len());
        let f2 = random_values(seed ^ 1, shape.len());
        let out_len = shape.h * shape.w * layout.stride;
        let activation = Activation::LeakyRelu(0.1);
        let mut expected = vec![7.5; out_len];
        reference::cost_volume(&f1, &f2, shape, d, &mut expected, layout, activation);
        let mut magnitude = vec![7.5; out_len];
        let (a1, a2) = (abs_all(&f1), abs_all(&f2));
        reference::cost_volume(&a1, &a2, shape, d, &mut magnitude, layout, Activation::None);
        for isa in Isa::all_supported() {
            let mut out = vec![7.5; out_len];
            cost_volume(isa, &f1, &f2, shape, d, &mut out, layout, activation);
            let what = format!(
                "{shape:?} d {d} +{extra_before}/+{extra_after} on {}",
                isa.level()
            );
            assert_close(&out, &expected, &magnitude, &what);
            // Channels outside the range stay untouched.
            for px in out.chunks_exact(layout.stride) {
                assert!(px[..extra_before].iter().all(|&v| v == 7.5), "{what}");
                assert!(
                    px[layout.offset + cost_volume_channels(d)..]
                        .iter()
                        .all(|&v| v == 7.5),
                    "{what}"
                );
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]
        #[test]
        fn fast_paths_match_reference(
            h in odd_size(20),
            w in odd_size(20),
            c in odd_size(70),
            d in 0usize..=4,
            extra_before in prop_oneof![Just(0usize), 1usize..40],
            extra_after in prop_oneof![Just(0usize), 1usize..9],
            seed in any::<u64>(),
        ) {
            check(Shape::new(h, w, c), d, extra_before, extra_after, seed);
        }
    }

    #[test]
    fn pwc_net_levels_match_reference() {
        check(Shape::new(2, 3, 196), 4, 448, 0, 1);
        check(Shape::new(9, 12, 32), 4, 448, 36, 2);
        check(Shape::new(1, 1, 1), 4, 0, 0, 3);
        check(Shape::new(5, 6, 128), 4, 0, 0, 4);
    }

    #[test]
    fn identical_features_peak_at_zero_displacement() {
        let shape = Shape::new(4, 5, 3);
        let f = random_values(9, shape.len());
        let layout = CostVolumeOut {
            stride: 81,
            offset: 0,
        };
        let mut out = vec![0.0; shape.h * shape.w * 81];
        cost_volume(
            Isa::best(),
            &f,
            &f,
            shape,
            4,
            &mut out,
            layout,
            Activation::None,
        );
        for (p, px) in out.chunks_exact(81).enumerate() {
            let own: f32 = f[p * 3..p * 3 + 3].iter().map(|v| v * v).sum::<f32>() / 3.0;
            assert!(
                (px[40] - own).abs() < 1e-6,
                "pixel {p}: {} vs {own}",
                px[40]
            );
        }
        // (y, x) = (0, 0) with dy = −1 is outside: exactly zero.
        assert_eq!(out[3], 0.0);
    }
}
