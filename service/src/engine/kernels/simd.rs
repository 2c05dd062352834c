//! A minimal SIMD abstraction: one generic kernel body, instantiated inside
//! `#[target_feature]` wrappers for AVX-512, AVX2+FMA and a portable fallback.
//!
//! Every method is `unsafe`: the x86 implementations may only run on a CPU with their features
//! (callers hold an [`Isa`](crate::engine::Isa) token proving it), and the memory methods take raw pointers that
//! must be valid for the lanes they touch.
//!
//! Also defines [`dispatch_fn!`], which instantiates such a generic body per ISA behind an
//! [`Isa`](crate::engine::Isa) token.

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
            unsafe { _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(a) }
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

/// The kernel paths, the one table of them: expands `$m!(module, SimdType, [attributes])` once
/// per path this target can have — `avx512` ([`Avx512`], AVX-512F/BW/DQ/VL + FMA), `avx2`
/// ([`Avx2`], AVX2 + FMA) and `portable` ([`Portable`], no attribute) — so that a kernel
/// compiled per path is written once and a new path (NEON) is added here and in [`by_isa!`],
/// which picks the item of an [`Isa`](crate::engine::Isa) token's path. Tokens after the
/// callback (`for_each_isa!(path::to::m, extra…)`) are passed on to each call after the attributes.
macro_rules! for_each_isa {
    ($($m:ident)::+ $(, $($extra:tt)*)?) => {
        #[cfg(target_arch = "x86_64")]
        $($m)::+!(
            avx512,
            $crate::engine::kernels::simd::Avx512,
            [target_feature(
                enable = "avx512f,avx512bw,avx512dq,avx512vl,fma"
            )]
            $(, $($extra)*)?
        );
        #[cfg(target_arch = "x86_64")]
        $($m)::+!(
            avx2,
            $crate::engine::kernels::simd::Avx2,
            [target_feature(enable = "avx2,fma")]
            $(, $($extra)*)?
        );
        $($m)::+!(portable, $crate::engine::kernels::simd::Portable, [] $(, $($extra)*)?);
    };
}
pub(crate) use for_each_isa;

/// `by_isa!(isa, |m| expr)`: `expr` with `m` naming the item that [`for_each_isa!`] made for
/// the path of the [`Isa`](crate::engine::Isa) token `isa` (`avx512`, `avx2` or `portable`: a
/// module or a function in scope at the call).
macro_rules! by_isa {
    ($isa:expr, |$m:ident| $e:expr) => {
        match $isa.level() {
            #[cfg(target_arch = "x86_64")]
            $crate::engine::isa::IsaLevel::Avx512 => {
                use avx512 as $m;
                $e
            }
            #[cfg(target_arch = "x86_64")]
            $crate::engine::isa::IsaLevel::Avx2Fma => {
                use avx2 as $m;
                $e
            }
            _ => {
                use portable as $m;
                $e
            }
        }
    };
}
pub(crate) use by_isa;

/// One path's wrapper of [`dispatch_fn!`]: `unsafe fn $path(args…)` running `$body::<$simd>`
/// with the path's target features enabled.
macro_rules! dispatch_wrapper {
    ($path:ident, $simd:ty, [$($attr:meta)?], $body:ident, ($($p:ident: $t:ty),*)) => {
        $(#[$attr])?
        unsafe fn $path($($p: $t),*) {
            // SAFETY: the caller holds an `Isa` token of this path: its target features, which
            // this function enables, are available (the portable path needs none).
            unsafe { $body::<$simd>($($p),*) }
        }
    };
}
pub(crate) use dispatch_wrapper;

/// Defines `fn $name(isa: Isa, args...)` that runs the generic `unsafe fn $body::<S: Simd>(args...)`
/// (an `#[inline(always)]` body whose only contract is that `S` is supported) inside a
/// `#[target_feature]` wrapper for the token's ISA, so LLVM vectorises it for that ISA. The
/// paths are [`for_each_isa!`]'s.
macro_rules! dispatch_fn {
    ($(#[$meta:meta])* $vis:vis fn $name:ident = $body:ident($($p:ident: $t:ty),* $(,)?);) => {
        $(#[$meta])*
        $vis fn $name(isa: $crate::engine::isa::Isa, $($p: $t),*) {
            $crate::engine::kernels::simd::for_each_isa!(
                $crate::engine::kernels::simd::dispatch_wrapper,
                $body,
                ($($p: $t),*)
            );
            $crate::engine::kernels::simd::by_isa!(isa, |path| {
                // SAFETY: `isa` is the token of `path`'s kernel path.
                unsafe { path($($p),*) }
            })
        }
    };
}
pub(crate) use dispatch_fn;
