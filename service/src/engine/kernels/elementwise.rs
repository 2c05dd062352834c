//! Element-wise kernels: in-place add, multiply, per-channel scale, activations, and channel
//! concatenation without a temporary.
//!
//! Also home of [`simd`], the small vector abstraction the hand-vectorised kernels of this crate
//! (depthwise convolution, activations) are written against once and instantiated per ISA.

/// A minimal SIMD abstraction: one generic kernel body, instantiated inside
/// `#[target_feature]` wrappers for AVX-512, AVX2+FMA and a portable fallback.
///
/// Every method is `unsafe`: the x86 implementations may only run on a CPU with their features
/// (callers hold an [`Isa`] token proving it), and the memory methods take raw pointers that
/// must be valid for the lanes they touch.
pub(crate) mod simd {
    /// A vector of `f32` lanes with the operations the kernels need.
    pub(crate) trait Simd: Copy {
        /// Lanes per vector.
        const LANES: usize;
        /// The vector type.
        type V: Copy;

        /// All lanes `x`.
        unsafe fn splat(x: f32) -> Self::V;
        /// Loads `LANES` values (unaligned).
        unsafe fn load(p: *const f32) -> Self::V;
        /// Stores `LANES` values (unaligned).
        unsafe fn store(p: *mut f32, v: Self::V);
        /// Loads the first `n < LANES` values, the other lanes zero; touches only `n` values.
        unsafe fn load_part(p: *const f32, n: usize) -> Self::V;
        /// Stores the first `n < LANES` lanes; touches only `n` values.
        unsafe fn store_part(p: *mut f32, v: Self::V, n: usize);
        /// `a + b`.
        unsafe fn add(a: Self::V, b: Self::V) -> Self::V;
        /// `a - b`.
        unsafe fn sub(a: Self::V, b: Self::V) -> Self::V;
        /// `a · b`.
        unsafe fn mul(a: Self::V, b: Self::V) -> Self::V;
        /// `a / b`.
        unsafe fn div(a: Self::V, b: Self::V) -> Self::V;
        /// `a · b + c` (fused where the ISA has FMA).
        unsafe fn fma(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
        /// Lane-wise maximum, `f32::max` semantics for ordinary values.
        unsafe fn max(a: Self::V, b: Self::V) -> Self::V;
        /// Lane-wise minimum.
        unsafe fn min(a: Self::V, b: Self::V) -> Self::V;
        /// Rounds to the nearest integer (ties either way).
        unsafe fn round(a: Self::V) -> Self::V;
        /// `a · 2^n` for integral `n` in `[-126, 127]`.
        unsafe fn scale_pow2(a: Self::V, n: Self::V) -> Self::V;
        /// Lane-wise `if x >= 0 { a } else { b }`.
        unsafe fn select_nonneg(x: Self::V, a: Self::V, b: Self::V) -> Self::V;
    }

    /// `exp(x)`, Cephes-style: within about 2 ulp of `f32::exp` for `x` in `[-87.3, 88.3]`;
    /// inputs are clamped to that range (so results saturate near `f32::MAX` and `1e-38`).
    #[inline(always)]
    pub(crate) unsafe fn exp<S: Simd>(x: S::V) -> S::V {
        // SAFETY: only register arithmetic; the caller guarantees the ISA.
        unsafe {
            let x = S::min(S::max(x, S::splat(-87.3)), S::splat(88.3));
            let n = S::round(S::mul(x, S::splat(std::f32::consts::LOG2_E)));
            let r = S::sub(x, S::mul(n, S::splat(0.693_359_4)));
            let r = S::sub(r, S::mul(n, S::splat(-2.121_944_4e-4)));
            let z = S::mul(r, r);
            let mut y = S::splat(1.987_569_1e-4);
            y = S::fma(y, r, S::splat(1.398_2e-3));
            y = S::fma(y, r, S::splat(8.333_452e-3));
            y = S::fma(y, r, S::splat(4.166_579_6e-2));
            y = S::fma(y, r, S::splat(1.666_666_5e-1));
            y = S::fma(y, r, S::splat(0.5));
            y = S::fma(y, z, S::add(r, S::splat(1.0)));
            S::scale_pow2(y, n)
        }
    }

    /// The activation of a vector. `exact` selects PyTorch's operation order for hardswish and
    /// hardsigmoid (a true division by 6, so results are bit-identical to
    /// [`Activation::apply`](crate::engine::kernels::Activation::apply)); otherwise they
    /// multiply by `1/6` (≤ 1 ulp away, cheaper inside convolutions). Sigmoid uses [`exp`].
    #[inline(always)]
    pub(crate) unsafe fn activate<S: Simd>(
        v: S::V,
        act: crate::engine::kernels::Activation,
        exact: bool,
    ) -> S::V {
        use crate::engine::kernels::Activation;
        // SAFETY: register arithmetic only; the caller guarantees the ISA.
        unsafe {
            match act {
                Activation::None => v,
                Activation::Relu => S::max(v, S::splat(0.0)),
                Activation::Hardswish => {
                    let r6 = S::min(
                        S::max(S::add(v, S::splat(3.0)), S::splat(0.0)),
                        S::splat(6.0),
                    );
                    if exact {
                        S::div(S::mul(v, r6), S::splat(6.0))
                    } else {
                        S::mul(S::mul(v, r6), S::splat(1.0 / 6.0))
                    }
                }
                Activation::Hardsigmoid => {
                    let r6 = S::min(
                        S::max(S::add(v, S::splat(3.0)), S::splat(0.0)),
                        S::splat(6.0),
                    );
                    if exact {
                        S::div(r6, S::splat(6.0))
                    } else {
                        S::mul(r6, S::splat(1.0 / 6.0))
                    }
                }
                Activation::Sigmoid => {
                    let e = exp::<S>(S::sub(S::splat(0.0), v));
                    S::div(S::splat(1.0), S::add(S::splat(1.0), e))
                }
                Activation::LeakyRelu(slope) => S::select_nonneg(v, v, S::mul(v, S::splat(slope))),
            }
        }
    }

    /// Plain Rust, 8 lanes as an array (LLVM maps it onto whatever the baseline target has).
    #[derive(Clone, Copy, Debug)]
    pub(crate) struct Portable;

    impl Simd for Portable {
        const LANES: usize = 8;
        type V = [f32; 8];

        #[inline(always)]
        unsafe fn splat(x: f32) -> [f32; 8] {
            [x; 8]
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> [f32; 8] {
            // SAFETY: the caller guarantees 8 readable values at `p`.
            unsafe { (p as *const [f32; 8]).read_unaligned() }
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: [f32; 8]) {
            // SAFETY: the caller guarantees 8 writable values at `p`.
            unsafe { (p as *mut [f32; 8]).write_unaligned(v) }
        }
        #[inline(always)]
        unsafe fn load_part(p: *const f32, n: usize) -> [f32; 8] {
            let mut v = [0.0; 8];
            for (i, lane) in v.iter_mut().enumerate().take(n) {
                // SAFETY: the caller guarantees `n` readable values at `p`.
                *lane = unsafe { *p.add(i) };
            }
            v
        }
        #[inline(always)]
        unsafe fn store_part(p: *mut f32, v: [f32; 8], n: usize) {
            for (i, lane) in v.iter().enumerate().take(n) {
                // SAFETY: the caller guarantees `n` writable values at `p`.
                unsafe { *p.add(i) = *lane };
            }
        }
        #[inline(always)]
        unsafe fn add(a: [f32; 8], b: [f32; 8]) -> [f32; 8] {
            std::array::from_fn(|i| a[i] + b[i])
        }
        #[inline(always)]
        unsafe fn sub(a: [f32; 8], b: [f32; 8]) -> [f32; 8] {
            std::array::from_fn(|i| a[i] - b[i])
        }
        #[inline(always)]
        unsafe fn mul(a: [f32; 8], b: [f32; 8]) -> [f32; 8] {
            std::array::from_fn(|i| a[i] * b[i])
        }
        #[inline(always)]
        unsafe fn div(a: [f32; 8], b: [f32; 8]) -> [f32; 8] {
            std::array::from_fn(|i| a[i] / b[i])
        }
        #[inline(always)]
        unsafe fn fma(a: [f32; 8], b: [f32; 8], c: [f32; 8]) -> [f32; 8] {
            // Unfused: `mul_add` would be a libm call on targets without FMA.
            std::array::from_fn(|i| a[i] * b[i] + c[i])
        }
        #[inline(always)]
        unsafe fn max(a: [f32; 8], b: [f32; 8]) -> [f32; 8] {
            std::array::from_fn(|i| if a[i] > b[i] { a[i] } else { b[i] })
        }
        #[inline(always)]
        unsafe fn min(a: [f32; 8], b: [f32; 8]) -> [f32; 8] {
            std::array::from_fn(|i| if a[i] < b[i] { a[i] } else { b[i] })
        }
        #[inline(always)]
        unsafe fn round(a: [f32; 8]) -> [f32; 8] {
            std::array::from_fn(|i| a[i].round_ties_even())
        }
        #[inline(always)]
        unsafe fn scale_pow2(a: [f32; 8], n: [f32; 8]) -> [f32; 8] {
            std::array::from_fn(|i| a[i] * f32::from_bits((((n[i] as i32) + 127) as u32) << 23))
        }
        #[inline(always)]
        unsafe fn select_nonneg(x: [f32; 8], a: [f32; 8], b: [f32; 8]) -> [f32; 8] {
            std::array::from_fn(|i| if x[i] >= 0.0 { a[i] } else { b[i] })
        }
    }

    #[cfg(target_arch = "x86_64")]
    pub(crate) use x86::{Avx2, Avx512};

    #[cfg(target_arch = "x86_64")]
    mod x86 {
        use super::Simd;
        use std::arch::x86_64::*;

        /// 16 lanes of AVX-512F (masked loads and stores for tails).
        #[derive(Clone, Copy, Debug)]
        pub(crate) struct Avx512;

        /// 8 lanes of AVX2 with FMA.
        #[derive(Clone, Copy, Debug)]
        pub(crate) struct Avx2;

        // All methods: `#[inline(always)]` bodies that are only instantiated inside functions
        // compiled with `#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,fma")]`
        // (resp. "avx2,fma"), which callers reach only through an `Isa` token.
        impl Simd for Avx512 {
            const LANES: usize = 16;
            type V = __m512;

            #[inline(always)]
            unsafe fn splat(x: f32) -> __m512 {
                // SAFETY: AVX-512F is available (see the impl comment).
                unsafe { _mm512_set1_ps(x) }
            }
            #[inline(always)]
            unsafe fn load(p: *const f32) -> __m512 {
                // SAFETY: the caller guarantees 16 readable values and AVX-512F.
                unsafe { _mm512_loadu_ps(p) }
            }
            #[inline(always)]
            unsafe fn store(p: *mut f32, v: __m512) {
                // SAFETY: the caller guarantees 16 writable values and AVX-512F.
                unsafe { _mm512_storeu_ps(p, v) }
            }
            #[inline(always)]
            unsafe fn load_part(p: *const f32, n: usize) -> __m512 {
                // SAFETY: masked lanes are not accessed; the caller guarantees `n` values.
                unsafe { _mm512_maskz_loadu_ps(((1u32 << n) - 1) as u16, p) }
            }
            #[inline(always)]
            unsafe fn store_part(p: *mut f32, v: __m512, n: usize) {
                // SAFETY: masked lanes are not accessed; the caller guarantees `n` values.
                unsafe { _mm512_mask_storeu_ps(p, ((1u32 << n) - 1) as u16, v) }
            }
            #[inline(always)]
            unsafe fn add(a: __m512, b: __m512) -> __m512 {
                // SAFETY: AVX-512F is available.
                unsafe { _mm512_add_ps(a, b) }
            }
            #[inline(always)]
            unsafe fn sub(a: __m512, b: __m512) -> __m512 {
                // SAFETY: AVX-512F is available.
                unsafe { _mm512_sub_ps(a, b) }
            }
            #[inline(always)]
            unsafe fn mul(a: __m512, b: __m512) -> __m512 {
                // SAFETY: AVX-512F is available.
                unsafe { _mm512_mul_ps(a, b) }
            }
            #[inline(always)]
            unsafe fn div(a: __m512, b: __m512) -> __m512 {
                // SAFETY: AVX-512F is available.
                unsafe { _mm512_div_ps(a, b) }
            }
            #[inline(always)]
            unsafe fn fma(a: __m512, b: __m512, c: __m512) -> __m512 {
                // SAFETY: AVX-512F is available.
                unsafe { _mm512_fmadd_ps(a, b, c) }
            }
            #[inline(always)]
            unsafe fn max(a: __m512, b: __m512) -> __m512 {
                // SAFETY: AVX-512F is available.
                unsafe { _mm512_max_ps(a, b) }
            }
            #[inline(always)]
            unsafe fn min(a: __m512, b: __m512) -> __m512 {
                // SAFETY: AVX-512F is available.
                unsafe { _mm512_min_ps(a, b) }
            }
            #[inline(always)]
            unsafe fn round(a: __m512) -> __m512 {
                // SAFETY: AVX-512F is available.
                unsafe {
                    _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(a)
                }
            }
            #[inline(always)]
            unsafe fn scale_pow2(a: __m512, n: __m512) -> __m512 {
                // SAFETY: AVX-512F is available.
                unsafe { _mm512_scalef_ps(a, n) }
            }
            #[inline(always)]
            unsafe fn select_nonneg(x: __m512, a: __m512, b: __m512) -> __m512 {
                // SAFETY: AVX-512F is available.
                unsafe {
                    let ge = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(x, _mm512_setzero_ps());
                    _mm512_mask_blend_ps(ge, b, a)
                }
            }
        }

        impl Avx2 {
            #[inline(always)]
            unsafe fn mask(n: usize) -> __m256i {
                // SAFETY: AVX2 is available (see the impl comment above).
                unsafe {
                    _mm256_cmpgt_epi32(
                        _mm256_set1_epi32(n as i32),
                        _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
                    )
                }
            }
        }

        impl Simd for Avx2 {
            const LANES: usize = 8;
            type V = __m256;

            #[inline(always)]
            unsafe fn splat(x: f32) -> __m256 {
                // SAFETY: AVX is available.
                unsafe { _mm256_set1_ps(x) }
            }
            #[inline(always)]
            unsafe fn load(p: *const f32) -> __m256 {
                // SAFETY: the caller guarantees 8 readable values and AVX.
                unsafe { _mm256_loadu_ps(p) }
            }
            #[inline(always)]
            unsafe fn store(p: *mut f32, v: __m256) {
                // SAFETY: the caller guarantees 8 writable values and AVX.
                unsafe { _mm256_storeu_ps(p, v) }
            }
            #[inline(always)]
            unsafe fn load_part(p: *const f32, n: usize) -> __m256 {
                // SAFETY: masked-off lanes are not accessed (no fault); `n` values are valid.
                unsafe { _mm256_maskload_ps(p, Avx2::mask(n)) }
            }
            #[inline(always)]
            unsafe fn store_part(p: *mut f32, v: __m256, n: usize) {
                // SAFETY: masked-off lanes are not accessed; `n` values are valid.
                unsafe { _mm256_maskstore_ps(p, Avx2::mask(n), v) }
            }
            #[inline(always)]
            unsafe fn add(a: __m256, b: __m256) -> __m256 {
                // SAFETY: AVX is available.
                unsafe { _mm256_add_ps(a, b) }
            }
            #[inline(always)]
            unsafe fn sub(a: __m256, b: __m256) -> __m256 {
                // SAFETY: AVX is available.
                unsafe { _mm256_sub_ps(a, b) }
            }
            #[inline(always)]
            unsafe fn mul(a: __m256, b: __m256) -> __m256 {
                // SAFETY: AVX is available.
                unsafe { _mm256_mul_ps(a, b) }
            }
            #[inline(always)]
            unsafe fn div(a: __m256, b: __m256) -> __m256 {
                // SAFETY: AVX is available.
                unsafe { _mm256_div_ps(a, b) }
            }
            #[inline(always)]
            unsafe fn fma(a: __m256, b: __m256, c: __m256) -> __m256 {
                // SAFETY: FMA is available.
                unsafe { _mm256_fmadd_ps(a, b, c) }
            }
            #[inline(always)]
            unsafe fn max(a: __m256, b: __m256) -> __m256 {
                // SAFETY: AVX is available.
                unsafe { _mm256_max_ps(a, b) }
            }
            #[inline(always)]
            unsafe fn min(a: __m256, b: __m256) -> __m256 {
                // SAFETY: AVX is available.
                unsafe { _mm256_min_ps(a, b) }
            }
            #[inline(always)]
            unsafe fn round(a: __m256) -> __m256 {
                // SAFETY: AVX is available.
                unsafe { _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(a) }
            }
            #[inline(always)]
            unsafe fn scale_pow2(a: __m256, n: __m256) -> __m256 {
                // SAFETY: AVX2 is available; `n` is integral in [-126, 127] so the biased
                // exponent is a normal one.
                unsafe {
                    let e = _mm256_slli_epi32::<23>(_mm256_add_epi32(
                        _mm256_cvtps_epi32(n),
                        _mm256_set1_epi32(127),
                    ));
                    _mm256_mul_ps(a, _mm256_castsi256_ps(e))
                }
            }
            #[inline(always)]
            unsafe fn select_nonneg(x: __m256, a: __m256, b: __m256) -> __m256 {
                // SAFETY: AVX is available.
                unsafe {
                    let ge = _mm256_cmp_ps::<_CMP_GE_OQ>(x, _mm256_setzero_ps());
                    _mm256_blendv_ps(b, a, ge)
                }
            }
        }
    }
}

use rayon::prelude::*;

use crate::engine::isa::Isa;
use crate::engine::kernels::Activation;
use simd::Simd;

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

/// Defines `fn $name(isa: Isa, args...)` that runs the generic `unsafe fn $body::<S: Simd>(args...)`
/// (an `#[inline(always)]` body whose only contract is that `S` is supported) inside a
/// `#[target_feature]` wrapper for the token's ISA, so LLVM vectorises it for that ISA.
macro_rules! dispatch_fn {
    ($(#[$meta:meta])* $vis:vis fn $name:ident = $body:ident($($p:ident: $t:ty),* $(,)?);) => {
        $(#[$meta])*
        $vis fn $name(isa: $crate::engine::isa::Isa, $($p: $t),*) {
            use $crate::engine::kernels::elementwise::simd;
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,fma")]
            unsafe fn avx512($($p: $t),*) {
                // SAFETY: AVX-512F/BW/DQ/VL and FMA are enabled for this function.
                unsafe { $body::<simd::Avx512>($($p),*) }
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            unsafe fn avx2($($p: $t),*) {
                // SAFETY: AVX2 and FMA are enabled for this function.
                unsafe { $body::<simd::Avx2>($($p),*) }
            }
            match isa.level() {
                #[cfg(target_arch = "x86_64")]
                $crate::engine::isa::IsaLevel::Avx512 => {
                    // SAFETY: the `Isa` token proves AVX-512F/BW/DQ/VL and FMA are available.
                    unsafe { avx512($($p),*) }
                }
                #[cfg(target_arch = "x86_64")]
                $crate::engine::isa::IsaLevel::Avx2Fma => {
                    // SAFETY: the `Isa` token proves AVX2 and FMA are available.
                    unsafe { avx2($($p),*) }
                }
                _ => {
                    // SAFETY: the portable vector type runs on any CPU.
                    unsafe { $body::<simd::Portable>($($p),*) }
                }
            }
        }
    };
}
pub(crate) use dispatch_fn;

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
