//! Pooling: global average pooling (`nn.AdaptiveAvgPool2d(1)`) over NHWC data.

use rayon::prelude::*;

use crate::engine::isa::Isa;
use crate::engine::kernels::simd::{Simd, dispatch_fn};
use crate::engine::tensor::Shape;

/// Channels per parallel task (and per stack accumulator).
const CHANNEL_BLOCK: usize = 64;
/// Pixels summed in `f32` before folding into the `f64` totals.
const PIXEL_BLOCK: usize = 256;

/// `out[c]` = mean over all `h · w` pixels of channel `c`, like `nn.AdaptiveAvgPool2d(1)`.
/// Sums in `f32` over blocks of 256 pixels and across blocks in `f64`: within about `1e-6` of
/// the mean of absolute values of the [`reference`].
///
/// # Panics
/// If `input` does not fit `shape`, `out.len() != shape.c`, or the image has no pixel.
pub fn global_avg_pool(isa: Isa, input: &[f32], shape: Shape, out: &mut [f32]) {
    assert_eq!(
        input.len(),
        shape.len(),
        "global_avg_pool: input does not fit {shape:?}"
    );
    assert_eq!(
        out.len(),
        shape.c,
        "global_avg_pool: one output per channel"
    );
    assert!(shape.pixels() > 0, "global_avg_pool of an empty image");
    let c = shape.c;
    let blocks = c.div_ceil(CHANNEL_BLOCK);
    if blocks == 1 || rayon::current_num_threads() == 1 || input.len() < (1 << 16) {
        for (b, o) in out.chunks_mut(CHANNEL_BLOCK).enumerate() {
            pool_block(isa, input, c, b * CHANNEL_BLOCK, o);
        }
    } else {
        out.par_chunks_mut(CHANNEL_BLOCK)
            .enumerate()
            .for_each(|(b, o)| pool_block(isa, input, c, b * CHANNEL_BLOCK, o));
    }
}

dispatch_fn! {
    /// Means of channels `[c0, c0 + out.len())`.
    fn pool_block = pool_body(input: &[f32], channels: usize, c0: usize, out: &mut [f32]);
}

#[inline(always)]
unsafe fn pool_body<S: Simd>(input: &[f32], channels: usize, c0: usize, out: &mut [f32]) {
    let n = out.len();
    let pixels = input.len() / channels;
    let mut total = [0.0f64; CHANNEL_BLOCK];
    for first in (0..pixels).step_by(PIXEL_BLOCK) {
        let mut acc = [0.0f32; CHANNEL_BLOCK];
        let end = (first + PIXEL_BLOCK).min(pixels);
        for px in input[first * channels..end * channels].chunks_exact(channels) {
            for (a, &v) in acc[..n].iter_mut().zip(&px[c0..c0 + n]) {
                *a += v;
            }
        }
        for (t, &a) in total[..n].iter_mut().zip(&acc[..n]) {
            *t += f64::from(a);
        }
    }
    for (o, &t) in out.iter_mut().zip(&total[..n]) {
        *o = (t / pixels as f64) as f32;
    }
}

/// Plain scalar definitions the fast paths are tested against.
pub mod reference {
    use super::*;

    /// Mean per channel, summed in `f64`.
    pub fn global_avg_pool(input: &[f32], shape: Shape, out: &mut [f32]) {
        assert_eq!(input.len(), shape.len());
        assert_eq!(out.len(), shape.c);
        let mut sums = vec![0.0f64; shape.c];
        for (i, &v) in input.iter().enumerate() {
            sums[i % shape.c] += f64::from(v);
        }
        for (o, s) in out.iter_mut().zip(sums) {
            *o = (s / shape.pixels() as f64) as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut state = seed ^ 0x1234_5678_9abc_def0;
        (0..n)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (state >> 40) as f32 / (1u64 << 24) as f32 * 6.0 - 2.0
            })
            .collect()
    }

    /// Tolerance: `1e-6 ·` mean of `|x|` (plus a denormal floor).
    fn check(shape: Shape, seed: u64) {
        let input = values(shape.len(), seed);
        let mut expected = vec![0.0; shape.c];
        reference::global_avg_pool(&input, shape, &mut expected);
        let abs: Vec<f32> = input.iter().map(|v| v.abs()).collect();
        let mut scale = vec![0.0; shape.c];
        reference::global_avg_pool(&abs, shape, &mut scale);
        for isa in Isa::all_supported() {
            let mut out = vec![f32::NAN; shape.c];
            global_avg_pool(isa, &input, shape, &mut out);
            for ch in 0..shape.c {
                assert!(
                    (out[ch] - expected[ch]).abs() <= 1e-6 * scale[ch] + 1e-30,
                    "{isa:?} {shape:?} channel {ch}: {} vs {}",
                    out[ch],
                    expected[ch]
                );
            }
        }
    }

    #[test]
    fn lraspp_shape_in_parallel() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        pool.install(|| check(Shape::new(38, 60, 960), 1));
        check(Shape::new(38, 60, 960), 2);
    }

    #[test]
    fn constant_input_is_exact() {
        let shape = Shape::new(7, 9, 5);
        let input = vec![0.75f32; shape.len()];
        for isa in Isa::all_supported() {
            let mut out = vec![0.0; 5];
            global_avg_pool(isa, &input, shape, &mut out);
            assert_eq!(out, vec![0.75; 5]);
        }
    }

    fn size() -> impl Strategy<Value = usize> {
        prop_oneof![
            Just(1usize),
            Just(3),
            Just(7),
            Just(63),
            Just(65),
            1usize..30
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        #[test]
        fn matches_reference(h in size(), w in size(), c in prop_oneof![size(), Just(130usize)], seed in any::<u64>()) {
            check(Shape::new(h, w, c), seed);
        }
    }
}
