//! 3 × 3, stride-1 convolutions by Winograd's minimal filtering F(2 × 2, 3 × 3) (Lavin and
//! Gray, "Fast Algorithms for Convolutional Neural Networks", CVPR 2016).
//!
//! Each 2 × 2 block of outputs ("tile") of an output channel is
//! `Aᵀ [Σ_ci (G g Gᵀ) ⊙ (Bᵀ d B)] A`, `d` the tile's 4 × 4 input patch of channel `ci` and `g`
//! the 3 × 3 filter. The sum over input channels is, for each of the 16 patch positions `e`,
//! one GEMM of `tiles × cin` (the transformed patches `V_e = (Bᵀ d B)_e`) by `cin × cout`
//! (the transformed filters `U_e = (G g Gᵀ)_e`, packed once at load time): 16 multiply-adds per
//! 4 outputs where the direct convolution spends 36, so the dense 3 × 3 layers (PWC-Net's
//! decoders and context network, the fusion modules) run on 4/9 of the FMAs of the implicit
//! GEMM at the same micro-kernels' speed. The transforms are additions only.
//!
//! A dilated convolution is one on each of the `d × d` sub-grids: a tile's outputs and its
//! patch's samples are `dilation` apart, so the same transforms serve every dilation.
//!
//! Work is split into tasks of [`tiles_per_task`] tiles (input transform, 16 GEMMs, output
//! transform), each on a scratch slot of the pool thread that runs it. A tile's values depend
//! neither on the task it falls in nor on the thread count: the same bits on every split.
//!
//! Numerics: the input and output transforms add and subtract (no scaling), the filter
//! transform is computed in `f64`; the error is a small multiple of the direct convolution's
//! (the property tests hold it to the same bound).

use std::ops::Range;
use std::sync::Mutex;

use rayon::prelude::*;

use super::Activation;
use super::gemm::{Epilogue, PackedB, gemm_on_caller};
use super::simd::{Simd, activate};
use crate::engine::Isa;

/// Patch positions of one tile: 4 × 4.
const POSITIONS: usize = 16;

/// Scratch slots: tasks run on the slot of their pool thread (`thread index % SLOTS`).
pub(crate) const SLOTS: usize = 8;

/// Values of one slot's scratch the tile count per task aims at (512 KiB).
const SLOT_BUDGET: usize = 1 << 17;

/// Whether a convolution runs by [`conv3x3`]: 3 × 3, stride 1, one group, with enough channels
/// on both sides for the GEMMs to beat the direct convolution (the transforms cost about as
/// much as a GEMM with a handful of channels).
pub(crate) fn applies(params: &super::conv::Conv2dParams, cin: usize, cout: usize) -> bool {
    params.kernel_h == 3
        && params.kernel_w == 3
        && params.stride_h == 1
        && params.stride_w == 1
        && params.groups == 1
        && cin >= MIN_CHANNELS
        && cout >= MIN_CHANNELS
}

/// The fewest input and output channels [`applies`] takes.
const MIN_CHANNELS: usize = 8;

/// The transformed filters of one convolution: `U_e` for each patch position `e`, a
/// `cin × cout` [`PackedB`].
#[derive(Clone, Debug)]
pub(crate) struct WinogradWeights {
    /// One per patch position, all `cin × cout`.
    u: Vec<PackedB>,
}

impl WinogradWeights {
    /// Transforms a PyTorch weight `[cout][cin][3][3]` (OIHW): `U = G g Gᵀ` per channel pair,
    /// in `f64`, rounded once.
    ///
    /// # Panics
    /// If `weight_oihw.len() != cout · cin · 9`.
    pub(crate) fn from_oihw(cout: usize, cin: usize, weight_oihw: &[f32]) -> WinogradWeights {
        assert_eq!(
            weight_oihw.len(),
            cout * cin * 9,
            "WinogradWeights: weight must be [{cout}][{cin}][3][3]"
        );
        const G: [[f64; 3]; 4] = [
            [1.0, 0.0, 0.0],
            [0.5, 0.5, 0.5],
            [0.5, -0.5, 0.5],
            [0.0, 0.0, 1.0],
        ];
        // transformed[(ci · cout + co) · 16 + e]
        let mut transformed = vec![0.0f32; cin * cout * POSITIONS];
        for co in 0..cout {
            for ci in 0..cin {
                let g = &weight_oihw[(co * cin + ci) * 9..][..9];
                let dst = &mut transformed[(ci * cout + co) * POSITIONS..][..POSITIONS];
                for (a, ga) in G.iter().enumerate() {
                    for (b, gb) in G.iter().enumerate() {
                        let mut sum = 0.0f64;
                        for ky in 0..3 {
                            for kx in 0..3 {
                                sum += ga[ky] * f64::from(g[ky * 3 + kx]) * gb[kx];
                            }
                        }
                        dst[a * 4 + b] = sum as f32;
                    }
                }
            }
        }
        let u = (0..POSITIONS)
            .map(|e| {
                PackedB::from_fn(cin, cout, |ci, co| {
                    transformed[(ci * cout + co) * POSITIONS + e]
                })
            })
            .collect();
        WinogradWeights { u }
    }

    pub(crate) fn cin(&self) -> usize {
        self.u[0].k()
    }

    pub(crate) fn cout(&self) -> usize {
        self.u[0].n()
    }
}

/// `v` rounded up to a cache line of `f32`.
const fn lines(v: usize) -> usize {
    v.div_ceil(16) * 16
}

/// How one convolution's tiles are split and where a task's matrices lie in its slot.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Plan {
    /// Tiles per task (a multiple of the micro-kernels' 6 rows).
    tiles: usize,
    cin: usize,
    /// Row stride of the GEMM outputs (`cout` rounded up to a cache line).
    ldm: usize,
    /// Distance between the `V_e` of consecutive positions.
    v_stride: usize,
    /// Distance between the GEMM outputs of consecutive positions.
    m_stride: usize,
}

impl Plan {
    fn new(cin: usize, cout: usize) -> Plan {
        let tiles = tiles_per_task(cin, cout);
        let ldm = lines(cout);
        Plan {
            tiles,
            cin,
            ldm,
            v_stride: lines(tiles * cin),
            m_stride: lines(tiles * ldm),
        }
    }

    /// Values of one slot.
    fn slot_len(&self) -> usize {
        POSITIONS * (self.v_stride + self.m_stride)
    }
}

/// Tiles per task for `cin → cout` channels: as many as keep a slot's transformed patches and
/// GEMM outputs within [`SLOT_BUDGET`] values, a multiple of 6 in `6..=96`.
fn tiles_per_task(cin: usize, cout: usize) -> usize {
    let per_tile = POSITIONS * (cin + lines(cout));
    (SLOT_BUDGET / per_tile.max(1) / 6 * 6).clamp(6, 96)
}

/// Scratch values [`conv3x3`] needs for `cin → cout` channels: [`SLOTS`] slots.
pub(crate) fn scratch_len(cin: usize, cout: usize) -> usize {
    SLOTS * Plan::new(cin, cout).slot_len()
}

/// Tiles along one axis of `size` outputs at `dilation`: output `o` belongs to the tile whose
/// first output is `base(t) = 2d·(t / d) + t % d`, the tile's second output `d` further.
fn axis_tiles(size: usize, dilation: usize) -> usize {
    let period = 2 * dilation;
    size / period * dilation + (size % period).min(dilation)
}

/// The first output of tile `t` along an axis at `dilation` (see [`axis_tiles`]).
fn tile_base(t: usize, dilation: usize) -> usize {
    2 * dilation * (t / dilation) + t % dilation
}

/// An NHWC image seen through a channel window: pixel `(y, x)` channel `c` at
/// `ptr + (y·w + x)·stride + c`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Image<P> {
    pub ptr: P,
    pub h: usize,
    pub w: usize,
    /// Values per pixel.
    pub stride: usize,
    /// Channels used (starting at `ptr`).
    pub channels: usize,
}

/// What both transforms of one convolution need.
#[derive(Clone, Copy, Debug)]
struct Geometry {
    input: Image<*const f32>,
    output: Image<*mut f32>,
    pad_h: usize,
    pad_w: usize,
    dil_h: usize,
    dil_w: usize,
    tiles_x: usize,
    /// `cout` values, or null.
    bias: *const f32,
}

// SAFETY: the tasks of `conv3x3` read the input and write disjoint output pixels (one tile's
// outputs belong to one task) through these pointers.
unsafe impl Send for Geometry {}
// SAFETY: as above.
unsafe impl Sync for Geometry {}

/// `out = activation(conv3x3(input, weights, dilation, padding) + bias)`, NHWC, stride 1.
///
/// # Safety
/// `input` must be readable and `output` writable as their [`Image`]s describe
/// (`channels ≤ stride`), `input.channels == weights.cin()` and `output.channels ==
/// weights.cout()`; `output.h × output.w` must be the convolution's output size
/// (`in + 2·pad − 2·dilation` per axis); no value written may be read (input and output may
/// share a buffer only with disjoint channel ranges) and nothing else may access the written
/// values while this runs; `bias` must be `None` or hold `cout` values; `scratch` must hold at
/// least [`scratch_len`]`(cin, cout)` values.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn conv3x3(
    isa: Isa,
    input: Image<*const f32>,
    output: Image<*mut f32>,
    weights: &WinogradWeights,
    bias: Option<&[f32]>,
    (pad_h, pad_w): (usize, usize),
    (dil_h, dil_w): (usize, usize),
    activation: Activation,
    scratch: &mut [f32],
) {
    let (cin, cout) = (weights.cin(), weights.cout());
    debug_assert!(input.channels == cin && output.channels == cout);
    let plan = Plan::new(cin, cout);
    assert!(
        scratch.len() >= SLOTS * plan.slot_len(),
        "winograd: scratch of {} values, {cin} → {cout} channels need {}",
        scratch.len(),
        SLOTS * plan.slot_len()
    );
    if let Some(bias) = bias {
        assert_eq!(bias.len(), cout, "winograd: one bias per output channel");
    }
    let tiles_x = axis_tiles(output.w, dil_w);
    let tiles = axis_tiles(output.h, dil_h) * tiles_x;
    if tiles == 0 {
        return;
    }
    let geometry = Geometry {
        input,
        output,
        pad_h,
        pad_w,
        dil_h,
        dil_w,
        tiles_x,
        bias: bias.map_or(std::ptr::null(), <[f32]>::as_ptr),
    };
    let run = |task: usize, slot: &mut [f32]| {
        let range = task * plan.tiles..((task + 1) * plan.tiles).min(tiles);
        // SAFETY: the slot holds `slot_len` values (asserted above); the geometry is the
        // caller's (contract); this task alone writes its tiles' output pixels.
        unsafe { run_task(isa, &geometry, &plan, weights, activation, range, slot) };
    };
    let tasks = tiles.div_ceil(plan.tiles);
    let mut slots = scratch.chunks_exact_mut(plan.slot_len());
    if tasks == 1 || rayon::current_num_threads() == 1 {
        let slot = slots.next().expect("the scratch holds SLOTS slots");
        (0..tasks).for_each(|task| run(task, slot));
        return;
    }
    // The tasks call nothing parallel, so a thread never holds two slots; the locks are for
    // the borrow checker (and pools wider than `SLOTS`, whose threads share slots).
    let slots: [Mutex<Option<&mut [f32]>>; SLOTS] =
        std::array::from_fn(|_| Mutex::new(slots.next()));
    (0..tasks).into_par_iter().for_each(|task| {
        let slot = rayon::current_thread_index().unwrap_or(0) % SLOTS;
        let mut guard = slots[slot].lock().unwrap_or_else(|e| e.into_inner());
        let slot = guard.as_mut().expect("the scratch holds SLOTS slots");
        run(task, slot);
    });
}

/// One task: the tiles `range` transformed into the slot, the 16 GEMMs, the outputs.
///
/// # Safety
/// As [`conv3x3`]; `slot` holds `plan.slot_len()` values; only this task writes the output
/// pixels of `range`.
#[allow(clippy::too_many_arguments)]
unsafe fn run_task(
    isa: Isa,
    g: &Geometry,
    plan: &Plan,
    weights: &WinogradWeights,
    activation: Activation,
    range: Range<usize>,
    slot: &mut [f32],
) {
    let n = range.len();
    let (v, m) = slot.split_at_mut(POSITIONS * plan.v_stride);
    // SAFETY: `v` holds 16 strides of `tiles · cin ≥ n · cin` values; the geometry is valid.
    unsafe { input_transform(isa, g, range.clone(), v.as_mut_ptr(), plan.v_stride) };
    for (e, u) in weights.u.iter().enumerate() {
        gemm_on_caller(
            isa,
            n,
            &v[e * plan.v_stride..][..n * plan.cin],
            plan.cin,
            u,
            &mut m[e * plan.m_stride..][..n * plan.ldm],
            plan.ldm,
            &Epilogue::default(),
        );
    }
    // SAFETY: `m` holds the 16 GEMM outputs of `n` rows, `ldm` apart; the tiles' output pixels
    // are this task's.
    unsafe {
        output_transform(
            isa,
            g,
            range,
            m.as_ptr(),
            plan.m_stride,
            plan.ldm,
            activation,
        )
    };
}

/// `input_transform` / `output_transform` per kernel path.
macro_rules! transforms {
    ($path:ident, $simd:ty, [$($attr:meta)?]) => {
        mod $path {
            use super::*;

            $(#[$attr])?
            pub(super) unsafe fn input(g: &Geometry, range: Range<usize>, v: *mut f32, stride: usize) {
                // SAFETY: the caller holds this path's `Isa` token and the pointers' contract.
                unsafe { input_tiles::<$simd>(g, range, v, stride) }
            }

            $(#[$attr])?
            #[allow(clippy::too_many_arguments)]
            pub(super) unsafe fn output(
                g: &Geometry,
                range: Range<usize>,
                m: *const f32,
                stride: usize,
                ldm: usize,
                activation: Activation,
            ) {
                // SAFETY: as above.
                unsafe { output_tiles::<$simd>(g, range, m, stride, ldm, activation) }
            }
        }
    };
}
super::simd::for_each_isa!(transforms);

/// `V_e` of the tiles `range`: tile `range.start + t`'s channel `c` at `v + e·stride + t·cin + c`.
///
/// # Safety
/// The geometry's input is readable; `v` is writable for 16 strides of `range.len() · cin`.
unsafe fn input_transform(isa: Isa, g: &Geometry, range: Range<usize>, v: *mut f32, stride: usize) {
    super::simd::by_isa!(isa, |path| {
        // SAFETY: `isa` is the token of `path`; the rest is the caller's contract.
        unsafe { path::input(g, range, v, stride) }
    })
}

/// The outputs of the tiles `range` from the GEMM results at `m` (position `e`, tile `t`,
/// channel `c` at `m + e·stride + t·ldm + c`), with bias and activation.
///
/// # Safety
/// `m` is readable as described; the tiles' output pixels are writable by this thread alone;
/// the geometry's bias null or `cout` values.
unsafe fn output_transform(
    isa: Isa,
    g: &Geometry,
    range: Range<usize>,
    m: *const f32,
    stride: usize,
    ldm: usize,
    activation: Activation,
) {
    super::simd::by_isa!(isa, |path| {
        // SAFETY: `isa` is the token of `path`; the rest is the caller's contract.
        unsafe { path::output(g, range, m, stride, ldm, activation) }
    })
}

/// `Bᵀ d B` of one 4 × 4 patch (row-major), in place.
#[inline(always)]
unsafe fn transform_patch<S: Simd>(d: &mut [S::V; POSITIONS]) {
    // SAFETY: register arithmetic; the caller guarantees the ISA.
    unsafe {
        // Bᵀ d: combine rows.
        for j in 0..4 {
            let (r0, r1, r2, r3) = (d[j], d[4 + j], d[8 + j], d[12 + j]);
            d[j] = S::sub(r0, r2);
            d[4 + j] = S::add(r1, r2);
            d[8 + j] = S::sub(r2, r1);
            d[12 + j] = S::sub(r1, r3);
        }
        // (Bᵀ d) B: combine columns.
        for i in 0..4 {
            let (c0, c1, c2, c3) = (d[4 * i], d[4 * i + 1], d[4 * i + 2], d[4 * i + 3]);
            d[4 * i] = S::sub(c0, c2);
            d[4 * i + 1] = S::add(c1, c2);
            d[4 * i + 2] = S::sub(c2, c1);
            d[4 * i + 3] = S::sub(c1, c3);
        }
    }
}

/// `Aᵀ m A` of one 4 × 4 block of GEMM results: the tile's 2 × 2 outputs, row-major.
#[inline(always)]
unsafe fn untransform<S: Simd>(m: &[S::V; POSITIONS]) -> [S::V; 4] {
    // SAFETY: register arithmetic; the caller guarantees the ISA.
    unsafe {
        let mut s = [S::splat(0.0); 8];
        for j in 0..4 {
            s[j] = S::add(S::add(m[j], m[4 + j]), m[8 + j]);
            s[4 + j] = S::sub(S::sub(m[4 + j], m[8 + j]), m[12 + j]);
        }
        let mut y = [S::splat(0.0); 4];
        for i in 0..2 {
            let r = &s[4 * i..4 * i + 4];
            y[2 * i] = S::add(S::add(r[0], r[1]), r[2]);
            y[2 * i + 1] = S::sub(S::sub(r[1], r[2]), r[3]);
        }
        y
    }
}

/// See [`input_transform`].
#[inline(always)]
unsafe fn input_tiles<S: Simd>(g: &Geometry, range: Range<usize>, v: *mut f32, stride: usize) {
    let zeros = [0.0f32; 16];
    debug_assert!(S::LANES <= zeros.len());
    let inp = g.input;
    let cin = inp.channels;
    for (local, t) in range.enumerate() {
        let by = tile_base(t / g.tiles_x, g.dil_h) as isize - g.pad_h as isize;
        let bx = tile_base(t % g.tiles_x, g.dil_w) as isize - g.pad_w as isize;
        // Per patch sample: its pixel, or the zeros (outside the image) read at step 0.
        let mut src = [zeros.as_ptr(); POSITIONS];
        let mut step = [0usize; POSITIONS];
        for i in 0..4 {
            let iy = by + (i * g.dil_h) as isize;
            if iy < 0 || iy >= inp.h as isize {
                continue;
            }
            for j in 0..4 {
                let ix = bx + (j * g.dil_w) as isize;
                if ix < 0 || ix >= inp.w as isize {
                    continue;
                }
                // SAFETY: (iy, ix) is inside the image.
                src[4 * i + j] = unsafe {
                    inp.ptr
                        .add((iy as usize * inp.w + ix as usize) * inp.stride)
                };
                step[4 * i + j] = 1;
            }
        }
        // SAFETY: tile `local` of the slot.
        let dst = unsafe { v.add(local * cin) };
        let mut c = 0;
        // SAFETY: sample pointers are inside the image for `c + LANES ≤ cin` channels (or the
        // zeros at step 0); the slot holds 16 strides of the task's tiles; the ISA is the
        // caller's.
        unsafe {
            while c + S::LANES <= cin {
                let mut d = [S::splat(0.0); POSITIONS];
                for k in 0..POSITIONS {
                    d[k] = S::load(src[k].add(c * step[k]));
                }
                transform_patch::<S>(&mut d);
                for (e, &x) in d.iter().enumerate() {
                    S::store(dst.add(e * stride + c), x);
                }
                c += S::LANES;
            }
            if c < cin {
                let n = cin - c;
                let mut d = [S::splat(0.0); POSITIONS];
                for k in 0..POSITIONS {
                    d[k] = S::load_part(src[k].add(c * step[k]), n);
                }
                transform_patch::<S>(&mut d);
                for (e, &x) in d.iter().enumerate() {
                    S::store_part(dst.add(e * stride + c), x, n);
                }
            }
        }
    }
}

/// See [`output_transform`].
#[inline(always)]
unsafe fn output_tiles<S: Simd>(
    g: &Geometry,
    range: Range<usize>,
    m: *const f32,
    stride: usize,
    ldm: usize,
    activation: Activation,
) {
    let (out, bias) = (g.output, g.bias);
    let cout = out.channels;
    for (local, t) in range.enumerate() {
        let by = tile_base(t / g.tiles_x, g.dil_h);
        let bx = tile_base(t % g.tiles_x, g.dil_w);
        // The tile's four outputs, row-major, or null outside the image.
        let mut dst = [std::ptr::null_mut::<f32>(); 4];
        for a in 0..2 {
            let oy = by + a * g.dil_h;
            for b in 0..2 {
                let ox = bx + b * g.dil_w;
                if oy < out.h && ox < out.w {
                    // SAFETY: (oy, ox) is inside the output.
                    dst[2 * a + b] = unsafe { out.ptr.add((oy * out.w + ox) * out.stride) };
                }
            }
        }
        // SAFETY: tile `local`'s GEMM results.
        let src = unsafe { m.add(local * ldm) };
        let mut c = 0;
        // SAFETY: the GEMM results hold `cout` values per tile and position; the outputs are
        // this task's; `bias` is null or `cout` values; the ISA is the caller's.
        unsafe {
            while c < cout {
                let n = (cout - c).min(S::LANES);
                let full = n == S::LANES;
                let mut v = [S::splat(0.0); POSITIONS];
                for (e, x) in v.iter_mut().enumerate() {
                    let p = src.add(e * stride + c);
                    *x = if full { S::load(p) } else { S::load_part(p, n) };
                }
                let b = if bias.is_null() {
                    S::splat(0.0)
                } else if full {
                    S::load(bias.add(c))
                } else {
                    S::load_part(bias.add(c), n)
                };
                let y = untransform::<S>(&v);
                for (q, &p) in dst.iter().enumerate() {
                    if p.is_null() {
                        continue;
                    }
                    let r = activate::<S>(S::add(y[q], b), activation, false);
                    if full {
                        S::store(p.add(c), r);
                    } else {
                        S::store_part(p.add(c), r, n);
                    }
                }
                c += S::LANES;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Output positions enumerated tile by tile cover every output exactly once.
    #[test]
    fn tiles_cover_every_output_once() {
        for size in 0..70 {
            for dilation in 1..=17 {
                let mut seen = vec![0u8; size];
                for t in 0..axis_tiles(size, dilation) {
                    let base = tile_base(t, dilation);
                    assert!(
                        base < size,
                        "size {size}, dilation {dilation}: tile {t} at {base}"
                    );
                    for o in [base, base + dilation] {
                        if o < size {
                            seen[o] += 1;
                        }
                    }
                }
                assert!(
                    seen.iter().all(|&s| s == 1),
                    "size {size}, dilation {dilation}: {seen:?}"
                );
            }
        }
    }

    #[test]
    fn tasks_are_whole_micro_kernel_rows() {
        for (cin, cout) in [(8, 8), (117, 128), (565, 128), (32, 2000), (4000, 4000)] {
            let t = tiles_per_task(cin, cout);
            assert!(
                t.is_multiple_of(6) && (6..=96).contains(&t),
                "{cin} → {cout}: {t}"
            );
        }
    }
}
