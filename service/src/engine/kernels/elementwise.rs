//! Element-wise kernels: in-place add, multiply, per-channel scale, activations, and channel
//! concatenation without a temporary.

use rayon::prelude::*;

use crate::engine::isa::Isa;
use crate::engine::kernels::Activation;
use crate::engine::kernels::simd::{self, Simd, dispatch_fn};

/// Elements per parallel task of the streaming kernels; below two tasks' worth they run serially.
const PAR_CHUNK: usize = 1 << 16;

/// Runs `f` over matching chunks of `dst` (and `src`, `src_per_dst` values per `dst` value), in
/// parallel when the data is large and the pool has several threads.
fn for_chunks<F>(dst: &mut [f32], chunk: usize, f: F)
where
    F: Fn(usize, &mut [f32]) + Sync,
{
    if dst.len() < 2 * chunk || rayon::current_num_threads() == 1 {
        f(0, dst);
    } else {
        dst.par_chunks_mut(chunk)
            .enumerate()
            .for_each(|(i, d)| f(i * chunk, d));
    }
}

dispatch_fn! {
    /// `dst += src` on one chunk.
    fn add_chunk = add_body(dst: &mut [f32], src: &[f32]);
}
dispatch_fn! {
    /// `dst *= src` on one chunk.
    fn mul_chunk = mul_body(dst: &mut [f32], src: &[f32]);
}
dispatch_fn! {
    /// Per-channel scale on whole pixels.
    fn scale_chunk = scale_body(data: &mut [f32], scale: &[f32]);
}
dispatch_fn! {
    /// Activation on one chunk.
    fn activation_chunk = activation_body(data: &mut [f32], act: Activation);
}

#[inline(always)]
unsafe fn add_body<S: Simd>(dst: &mut [f32], src: &[f32]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d += *s;
    }
}

#[inline(always)]
unsafe fn mul_body<S: Simd>(dst: &mut [f32], src: &[f32]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d *= *s;
    }
}

#[inline(always)]
unsafe fn scale_body<S: Simd>(data: &mut [f32], scale: &[f32]) {
    for px in data.chunks_exact_mut(scale.len()) {
        for (d, s) in px.iter_mut().zip(scale) {
            *d *= *s;
        }
    }
}

#[inline(always)]
unsafe fn activation_body<S: Simd>(data: &mut [f32], act: Activation) {
    let n = data.len();
    let p = data.as_mut_ptr();
    let mut i = 0;
    // SAFETY: `S` is supported (contract); every access is inside `data` (full vectors while
    // `i + LANES <= n`, then a partial one of `n - i` lanes).
    unsafe {
        while i + S::LANES <= n {
            let v = simd::activate::<S>(S::load(p.add(i)), act, true);
            S::store(p.add(i), v);
            i += S::LANES;
        }
        if i < n {
            let v = simd::activate::<S>(S::load_part(p.add(i), n - i), act, true);
            S::store_part(p.add(i), v, n - i);
        }
    }
}

/// `dst += src`, element-wise; exact.
///
/// # Panics
/// If the lengths differ.
pub fn add_in_place(isa: Isa, dst: &mut [f32], src: &[f32]) {
    assert_eq!(dst.len(), src.len(), "add_in_place: lengths differ");
    for_chunks(dst, PAR_CHUNK, |start, d| {
        add_chunk(isa, d, &src[start..start + d.len()])
    });
}

/// `dst *= src`, element-wise; exact.
///
/// # Panics
/// If the lengths differ.
pub fn mul_in_place(isa: Isa, dst: &mut [f32], src: &[f32]) {
    assert_eq!(dst.len(), src.len(), "mul_in_place: lengths differ");
    for_chunks(dst, PAR_CHUNK, |start, d| {
        mul_chunk(isa, d, &src[start..start + d.len()])
    });
}

/// `data[p][c] *= scale[c]` for NHWC `data` with `channels` channels (the squeeze-excitation
/// rescale); exact.
///
/// # Panics
/// If `channels == 0`, `scale.len() != channels` or `data` is not whole pixels.
pub fn scale_channels(isa: Isa, data: &mut [f32], channels: usize, scale: &[f32]) {
    assert!(channels > 0, "scale_channels: zero channels");
    assert_eq!(
        scale.len(),
        channels,
        "scale_channels: one scale per channel"
    );
    assert_eq!(
        data.len() % channels,
        0,
        "scale_channels: data is not whole pixels"
    );
    let chunk = PAR_CHUNK.div_ceil(channels) * channels;
    for_chunks(data, chunk, |_, d| scale_chunk(isa, d, scale));
}

/// Applies `activation` to every value, vectorised. Bit-identical to
/// [`Activation::apply`] except sigmoid, which uses a vector `exp` (within `2e-7` absolute and
/// `1e-6` relative of the scalar one).
pub fn activation_in_place(isa: Isa, data: &mut [f32], activation: Activation) {
    if activation == Activation::None {
        return;
    }
    for_chunks(data, PAR_CHUNK, |_, d| activation_chunk(isa, d, activation));
}

/// Concatenation along channels without a temporary: copies `src` (`[pixels][src_channels]`)
/// into channels `[offset, offset + src_channels)` of `dst` (`[pixels][dst_channels]`).
///
/// # Panics
/// If the channel range does not fit `dst_channels`, a slice is not whole pixels, or the pixel
/// counts differ.
pub fn copy_into_channels(
    isa: Isa,
    dst: &mut [f32],
    dst_channels: usize,
    offset: usize,
    src: &[f32],
    src_channels: usize,
) {
    let _ = isa; // A copy: `copy_from_slice` is already the fastest loop on every ISA.
    assert!(src_channels > 0, "copy_into_channels: zero source channels");
    assert!(
        offset + src_channels <= dst_channels,
        "copy_into_channels: channels [{offset}, {}) exceed {dst_channels}",
        offset + src_channels
    );
    assert_eq!(
        dst.len() % dst_channels,
        0,
        "copy_into_channels: dst is not whole pixels"
    );
    assert_eq!(
        src.len() % src_channels,
        0,
        "copy_into_channels: src is not whole pixels"
    );
    let pixels = dst.len() / dst_channels;
    assert_eq!(
        src.len() / src_channels,
        pixels,
        "copy_into_channels: pixel counts differ"
    );
    let copy = |first_px: usize, d: &mut [f32]| {
        let s = &src[first_px * src_channels..];
        for (dp, sp) in d
            .chunks_exact_mut(dst_channels)
            .zip(s.chunks_exact(src_channels))
        {
            dp[offset..offset + src_channels].copy_from_slice(sp);
        }
    };
    let chunk_px = PAR_CHUNK.div_ceil(dst_channels);
    for_chunks(dst, chunk_px * dst_channels, |start, d| {
        copy(start / dst_channels, d)
    });
}

/// Plain scalar definitions the fast paths are tested against.
pub mod reference {
    use crate::engine::kernels::Activation;

    /// `dst += src`.
    pub fn add_in_place(dst: &mut [f32], src: &[f32]) {
        assert_eq!(dst.len(), src.len());
        for (d, s) in dst.iter_mut().zip(src) {
            *d += *s;
        }
    }

    /// `dst *= src`.
    pub fn mul_in_place(dst: &mut [f32], src: &[f32]) {
        assert_eq!(dst.len(), src.len());
        for (d, s) in dst.iter_mut().zip(src) {
            *d *= *s;
        }
    }

    /// `data[p][c] *= scale[c]`.
    pub fn scale_channels(data: &mut [f32], channels: usize, scale: &[f32]) {
        assert_eq!(scale.len(), channels);
        for (i, d) in data.iter_mut().enumerate() {
            *d *= scale[i % channels];
        }
    }

    /// [`Activation::apply`] on every value.
    pub fn activation_in_place(data: &mut [f32], activation: Activation) {
        for d in data {
            *d = activation.apply(*d);
        }
    }

    /// Channel-offset copy, pixel by pixel, channel by channel.
    pub fn copy_into_channels(
        dst: &mut [f32],
        dst_channels: usize,
        offset: usize,
        src: &[f32],
        src_channels: usize,
    ) {
        assert!(offset + src_channels <= dst_channels);
        for p in 0..src.len() / src_channels {
            for c in 0..src_channels {
                dst[p * dst_channels + offset + c] = src[p * src_channels + c];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn values(n: usize, seed: u64, range: f32) -> Vec<f32> {
        let mut state = seed ^ 0x2545_f491_4f6c_dd1d;
        (0..n)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((state >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * range
            })
            .collect()
    }

    fn activations() -> [Activation; 6] {
        [
            Activation::None,
            Activation::Relu,
            Activation::Hardswish,
            Activation::Hardsigmoid,
            Activation::Sigmoid,
            Activation::LeakyRelu(0.01),
        ]
    }

    fn check_activation(data: &[f32], act: Activation) {
        let mut expected = data.to_vec();
        reference::activation_in_place(&mut expected, act);
        for isa in Isa::all_supported() {
            let mut out = data.to_vec();
            activation_in_place(isa, &mut out, act);
            for i in 0..out.len() {
                let (a, e) = (out[i], expected[i]);
                if act == Activation::Sigmoid {
                    assert!(
                        (a - e).abs() <= 2e-7 && (a - e).abs() <= 1e-6 * e.abs().max(1e-30),
                        "{isa:?} sigmoid({}) = {a} vs {e}",
                        data[i]
                    );
                } else {
                    assert!(a == e, "{isa:?} {act:?}({}) = {a} vs {e}", data[i]);
                }
            }
        }
    }

    #[test]
    fn sigmoid_over_the_whole_range() {
        // Dense sweep of [-100, 100], including saturation, plus special points.
        let mut data: Vec<f32> = (0..200_001).map(|i| -100.0 + i as f32 * 1e-3).collect();
        data.extend([
            0.0, -0.0, 1e-30, -1e-30, 88.0, -88.0, 87.5, -87.5, 1e5, -1e5,
        ]);
        check_activation(&data, Activation::Sigmoid);
    }

    #[test]
    fn activations_at_breakpoints() {
        let data = [
            -3.0f32, 3.0, -2.999, 2.999, 0.0, -0.0, 6.0, -6.0, 1.0, -1.0, 1e-20, 1e20,
        ];
        for act in activations() {
            check_activation(&data, act);
        }
    }

    #[test]
    fn large_buffers_in_parallel() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        pool.install(|| {
            let n = 5 * PAR_CHUNK + 13;
            let a = values(n, 1, 10.0);
            let b = values(n, 2, 10.0);
            for act in activations() {
                check_activation(&a, act);
            }
            let mut e = a.clone();
            reference::add_in_place(&mut e, &b);
            let mut o = a.clone();
            add_in_place(Isa::best(), &mut o, &b);
            assert_eq!(o, e);
            let c = 120;
            let n = (3 * PAR_CHUNK / c + 7) * c;
            let data = values(n, 3, 5.0);
            let scale = values(c, 4, 2.0);
            let mut e = data.clone();
            reference::scale_channels(&mut e, c, &scale);
            let mut o = data.clone();
            scale_channels(Isa::best(), &mut o, c, &scale);
            assert_eq!(o, e);
            let src = values(n / c * 40, 5, 1.0);
            let mut e = data.clone();
            reference::copy_into_channels(&mut e, c, 70, &src, 40);
            let mut o = data.clone();
            copy_into_channels(Isa::best(), &mut o, c, 70, &src, 40);
            assert_eq!(o, e);
        });
    }

    fn size() -> impl Strategy<Value = usize> {
        prop_oneof![
            Just(1usize),
            Just(3),
            Just(7),
            Just(63),
            Just(65),
            1usize..100
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        #[test]
        fn binary_ops_exact(pixels in size(), c in size(), seed in any::<u64>()) {
            let n = pixels * c;
            let a = values(n, seed, 8.0);
            let b = values(n, seed.wrapping_add(1), 8.0);
            let scale = values(c, seed.wrapping_add(2), 3.0);
            for isa in Isa::all_supported() {
                let (mut e, mut o) = (a.clone(), a.clone());
                reference::add_in_place(&mut e, &b);
                add_in_place(isa, &mut o, &b);
                prop_assert_eq!(&o, &e);
                let (mut e, mut o) = (a.clone(), a.clone());
                reference::mul_in_place(&mut e, &b);
                mul_in_place(isa, &mut o, &b);
                prop_assert_eq!(&o, &e);
                let (mut e, mut o) = (a.clone(), a.clone());
                reference::scale_channels(&mut e, c, &scale);
                scale_channels(isa, &mut o, c, &scale);
                prop_assert_eq!(&o, &e);
            }
        }

        #[test]
        fn activation_matches(n in size(), range in prop_oneof![Just(1.0f32), Just(4.0), Just(120.0)], seed in any::<u64>()) {
            let data = values(n, seed, range);
            for act in activations() {
                check_activation(&data, act);
            }
        }

        #[test]
        fn copy_into_channels_matches(
            pixels in size(), src_c in 1usize..70, before in 0usize..9, after in 0usize..9, seed in any::<u64>()
        ) {
            let dst_c = before + src_c + after;
            let dst = values(pixels * dst_c, seed, 1.0);
            let src = values(pixels * src_c, seed.wrapping_add(9), 1.0);
            let mut e = dst.clone();
            reference::copy_into_channels(&mut e, dst_c, before, &src, src_c);
            for isa in Isa::all_supported() {
                let mut o = dst.clone();
                copy_into_channels(isa, &mut o, dst_c, before, &src, src_c);
                prop_assert_eq!(&o, &e);
            }
        }
    }
}
