//! Matrix multiply with a fused epilogue: the 1×1 convolution, and the micro-kernel that the
//! dense convolutions ([`conv`](super::conv), [`deconv`](super::deconv)) reuse.
//!
//! `C = act(A · B + bias) + residual`, with `A` the NHWC activations viewed as an `m × k`
//! row-major matrix (one row per pixel, possibly a channel slice of a wider tensor), `B` the
//! weights packed once at load time into [`PackedB`], and `C` written in place (possibly a
//! channel slice of a wider tensor, which makes concatenation free).
//!
//! Fast paths: register-blocked micro-kernels, `MR` rows × `NV` panels of 16 columns,
//! broadcasting one `A` value per row and multiply-adding it with the `B` panel rows; the bias is
//! the accumulators' initial value and the activation and residual are applied as the tile is
//! stored (partial column panels use masked loads and stores). AVX-512 uses
//! `(MR, NV) ∈ {(6, 4), (8, 3), (12, 2), (16, 1)}` zmm tiles (32 registers), AVX2 `(6, 1)`
//! with two ymm per panel (16 registers) and, for the last 24 columns of a width 8 past a
//! multiple of 16, 3 × 24 tiles; the portable path 4 × 1 panels the compiler
//! vectorises. On both x86 paths the whole-row tiles of a column block run in one call
//! (`full_tiles`: the accumulators in registers, the activation dispatched once), short
//! reductions in bands of rows across all panels, and `A`s of far-apart taps (a sliced
//! projection's column blocks) are prefetched by hand. Rows are split into tasks for rayon's
//! current pool; problems too small to pay for a task run on the caller.

use super::Activation;
#[cfg(target_arch = "x86_64")]
use super::simd;
use crate::engine::Isa;
#[cfg(target_arch = "x86_64")]
use crate::engine::IsaLevel;
use rayon::prelude::*;
use std::fmt;

/// Columns per packed panel of `B`: one AVX-512 register of `f32`.
pub const PANEL_WIDTH: usize = 16;

/// One row of one panel: 16 `f32`, 64-byte aligned (one cache line, one zmm load).
#[repr(C, align(64))]
#[derive(Clone, Copy, PartialEq)]
struct PanelRow([f32; PANEL_WIDTH]);

/// The right-hand matrix `B` (`k × n`, e.g. input × output channels), packed for the
/// micro-kernels: `ceil(n / 16)` panels of 16 columns, each panel `k` rows of 16 contiguous,
/// 64-byte aligned values; columns past `n` are zero.
#[derive(Clone, PartialEq)]
pub struct PackedB {
    k: usize,
    n: usize,
    panels: usize,
    rows: Vec<PanelRow>,
}

impl fmt::Debug for PackedB {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("PackedB")
            .field("k", &self.k)
            .field("n", &self.n)
            .finish_non_exhaustive()
    }
}

impl PackedB {
    /// Packs a row-major `[k][n]` matrix (`k` = input channels, `n` = output channels).
    ///
    /// # Panics
    /// If `b_kn.len() != k · n`.
    pub fn pack(k: usize, n: usize, b_kn: &[f32]) -> PackedB {
        assert_eq!(
            b_kn.len(),
            k * n,
            "PackedB::pack: b_kn must hold k·n = {k}·{n} values"
        );
        PackedB::from_fn(k, n, |p, j| b_kn[p * n + j])
    }

    /// Packs a PyTorch 1×1 convolution weight `[n][k][1][1]` (= `[n][k]` row-major).
    ///
    /// # Panics
    /// If `weight_oi.len() != n · k`.
    pub fn from_conv1x1(n: usize, k: usize, weight_oi: &[f32]) -> PackedB {
        assert_eq!(
            weight_oi.len(),
            n * k,
            "PackedB::from_conv1x1: weight must hold n·k = {n}·{k} values"
        );
        PackedB::from_fn(k, n, |p, j| weight_oi[j * k + p])
    }

    /// Packs the `k × n` matrix whose element `(p, j)` is `value(p, j)`.
    pub(crate) fn from_fn(k: usize, n: usize, value: impl Fn(usize, usize) -> f32) -> PackedB {
        let panels = n.div_ceil(PANEL_WIDTH);
        let mut rows = vec![PanelRow([0.0; PANEL_WIDTH]); panels * k];
        for panel in 0..panels {
            for p in 0..k {
                let row = &mut rows[panel * k + p].0;
                for (jj, v) in row.iter_mut().enumerate() {
                    let j = panel * PANEL_WIDTH + jj;
                    if j < n {
                        *v = value(p, j);
                    }
                }
            }
        }
        PackedB { k, n, panels, rows }
    }

    /// Rows of `B` (the reduction length, input channels).
    pub fn k(&self) -> usize {
        self.k
    }

    /// Columns of `B` (output channels).
    pub fn n(&self) -> usize {
        self.n
    }

    /// Element `(p, j)` of `B`.
    pub fn get(&self, p: usize, j: usize) -> f32 {
        assert!(
            p < self.k && j < self.n,
            "PackedB::get({p}, {j}) outside {}×{}",
            self.k,
            self.n
        );
        self.rows[(j / PANEL_WIDTH) * self.k + p].0[j % PANEL_WIDTH]
    }

    /// `self := src` with row `p` multiplied by `scale[p]` (folds a squeeze-excitation scale of
    /// the input channels into the following 1×1 convolution, once per frame). No allocation.
    ///
    /// # Panics
    /// If the shapes differ or `scale.len() != k`.
    pub fn assign_scaled_rows(&mut self, src: &PackedB, scale: &[f32]) {
        assert!(
            self.k == src.k && self.n == src.n,
            "assign_scaled_rows: shape {}×{} differs from source {}×{}",
            self.k,
            self.n,
            src.k,
            src.n
        );
        assert_eq!(
            scale.len(),
            self.k,
            "assign_scaled_rows: one scale per row (k)"
        );
        for (dst_panel, src_panel) in self
            .rows
            .chunks_exact_mut(self.k.max(1))
            .zip(src.rows.chunks_exact(self.k.max(1)))
        {
            for ((dst, src), &s) in dst_panel.iter_mut().zip(src_panel).zip(scale) {
                for (d, &v) in dst.0.iter_mut().zip(&src.0) {
                    *d = v * s;
                }
            }
        }
    }

    fn as_ptr(&self) -> *const f32 {
        self.rows.as_ptr().cast()
    }
}

/// What is applied to each accumulated value as it is stored:
/// `c[i][j] = activation(acc + bias[j]) + residual[i][j]`.
#[derive(Clone, Copy, Debug, Default)]
pub struct Epilogue<'a> {
    /// One value per output column (`n`), added before the activation.
    pub bias: Option<&'a [f32]>,
    /// Applied after the bias.
    pub activation: Activation,
    /// A matrix added after the activation, with its row stride (≥ `n`), e.g. a residual branch.
    pub residual: Option<(&'a [f32], usize)>,
}

/// `c[i][j] = act(Σ_p a[i][p]·b[p][j] + bias[j]) + residual[i][j]` for `i < m`, `j < n`.
///
/// Rows of `a` are `lda ≥ k` apart and rows of `c` are `ldc ≥ n` apart, so either can be a
/// channel slice of a wider NHWC tensor; `c` values outside the `m × n` block are untouched.
/// Runs in rayon's current pool (split over rows of `m`).
///
/// # Panics
/// If `lda < k`, `ldc < n`, a slice is too short for its `m` rows, or the bias length is not `n`.
pub fn gemm(
    isa: Isa,
    m: usize,
    a: &[f32],
    lda: usize,
    b: &PackedB,
    c: &mut [f32],
    ldc: usize,
    epilogue: &Epilogue<'_>,
) {
    gemm_rows(isa, m, a, ALayout::rows(lda), b, c, ldc, epilogue, true);
}

/// [`gemm`] on the caller's thread only: for callers that already split their work among the
/// pool's threads (a layer computed in row bands). The same bits as [`gemm`].
///
/// # Panics
/// As [`gemm`].
pub fn gemm_on_caller(
    isa: Isa,
    m: usize,
    a: &[f32],
    lda: usize,
    b: &PackedB,
    c: &mut [f32],
    ldc: usize,
    epilogue: &Epilogue<'_>,
) {
    gemm_rows(isa, m, a, ALayout::rows(lda), b, c, ldc, epilogue, false);
}

/// [`gemm`] whose `A` (`m × k`) is stored as `blocks` slices of its columns, `kb = k / blocks`
/// columns each: slice `s` (columns `s·kb..(s + 1)·kb`, e.g. a channel slice of the input
/// computed on its own) is an `m × kb` row-major matrix at `a[s · block_stride..]`. The products
/// are summed in the same order as [`gemm`] on the reassembled `A`: the same bits.
///
/// # Panics
/// As [`gemm`]; also if `blocks` does not divide `k` or the slices overlap or are too short.
pub fn gemm_column_blocks(
    isa: Isa,
    m: usize,
    a: &[f32],
    blocks: usize,
    block_stride: usize,
    b: &PackedB,
    c: &mut [f32],
    ldc: usize,
    epilogue: &Epilogue<'_>,
) {
    assert!(
        blocks > 0 && b.k.is_multiple_of(blocks),
        "gemm: {blocks} column blocks do not divide k = {}",
        b.k
    );
    let kb = b.k / blocks;
    assert!(
        blocks == 1 || block_stride >= m * kb,
        "gemm: column blocks of {m} × {kb} values overlap at stride {block_stride}"
    );
    let layout = ALayout {
        lda: kb,
        blocks,
        block_stride,
    };
    gemm_rows(isa, m, a, layout, b, c, ldc, epilogue, true);
}

/// How `A`'s rows lie in memory: rows `lda` apart, its columns in `blocks` slices
/// `block_stride` apart (one slice of all `k` columns for a plain matrix).
#[derive(Clone, Copy, Debug)]
struct ALayout {
    lda: usize,
    blocks: usize,
    block_stride: usize,
}

impl ALayout {
    fn rows(lda: usize) -> ALayout {
        ALayout {
            lda,
            blocks: 1,
            block_stride: 0,
        }
    }
}

fn gemm_rows(
    isa: Isa,
    m: usize,
    a: &[f32],
    layout: ALayout,
    b: &PackedB,
    c: &mut [f32],
    ldc: usize,
    epilogue: &Epilogue<'_>,
    parallel: bool,
) {
    let (k, n) = (b.k, b.n);
    let lda = layout.lda;
    // Columns per slice of A (all of them for a plain matrix).
    let kb = k / layout.blocks;
    assert!(lda >= kb, "gemm: lda {lda} < k {kb}");
    assert!(ldc >= n, "gemm: ldc {ldc} < n {n}");
    if let Some(bias) = epilogue.bias {
        assert_eq!(bias.len(), n, "gemm: bias must have n = {n} values");
    }
    if m == 0 || n == 0 {
        return;
    }
    let a_len = (layout.blocks - 1) * layout.block_stride + (m - 1) * lda + kb;
    assert!(
        a.len() >= a_len,
        "gemm: a has {} values, {m} rows of stride {lda} need {a_len}",
        a.len(),
    );
    let window = if layout.blocks == 1 {
        TapWindow::SINGLE
    } else {
        TapWindow {
            taps_y: 1,
            taps_x: layout.blocks,
            a_step_y: 0,
            a_step_x: layout.block_stride as isize,
            b_step_y: 0,
            b_step_x: kb,
        }
    };
    let c_len = (m - 1) * ldc + n;
    assert!(
        c.len() >= c_len,
        "gemm: c has {} values, {m} rows of stride {ldc} need {c_len}",
        c.len()
    );
    if let Some((residual, ld)) = epilogue.residual {
        assert!(ld >= n, "gemm: residual stride {ld} < n {n}");
        assert!(
            residual.len() >= (m - 1) * ld + n,
            "gemm: residual has {} values, {m} rows of stride {ld} need {}",
            residual.len(),
            (m - 1) * ld + n
        );
    }
    let c = &mut c[..c_len];
    // Rows per cache block: keep the A block (rows × k) within about 128 KiB of L2.
    let cache_rows = (32 * 1024 / k.max(1)).clamp(48, 4096) / 48 * 48;
    let run_rows = |row0: usize, rows: usize, c_rows: &mut [f32]| {
        let mut done = 0;
        while done < rows {
            let block_rows = cache_rows.min(rows - done);
            let r = row0 + done;
            let job = RowBlock {
                rows: block_rows,
                a: a[r * lda..].as_ptr(),
                lda,
                k: kb,
                window,
                b_first_row: 0,
                c: c_rows[done * ldc..].as_mut_ptr(),
                ldc,
                bias: epilogue.bias.map_or(std::ptr::null(), <[f32]>::as_ptr),
                residual: epilogue
                    .residual
                    .map_or(std::ptr::null(), |(res, ld)| res[r * ld..].as_ptr()),
                ld_residual: epilogue.residual.map_or(0, |(_, ld)| ld),
                activation: epilogue.activation,
            };
            // SAFETY: the asserts above prove that rows r..r+block_rows of every slice of a
            // (kb values each, stride lda, slices block_stride apart), of c and of the residual
            // (n values each) lie inside their slices; c_rows is this task's exclusive part of
            // c; bias holds n values; the taps read B rows 0..k (slice s: s·kb..(s + 1)·kb).
            unsafe { compute_row_block(isa, b, &job) };
            done += block_rows;
        }
    };
    let rows_per_task = if parallel {
        rows_per_task(m, 2 * k * n, 48)
    } else {
        m
    };
    if rows_per_task >= m {
        run_rows(0, m, c);
    } else {
        c.par_chunks_mut(rows_per_task * ldc)
            .enumerate()
            .for_each(|(task, c_rows)| {
                let row0 = task * rows_per_task;
                run_rows(row0, rows_per_task.min(m - row0), c_rows);
            });
    }
}

/// Splits `rows` units of `flops_per_row` work into tasks for the current rayon pool: about four
/// tasks per thread, each a multiple of `granule` rows and worth at least ~0.5 MFLOP; returns
/// `rows` (one task, run on the caller) when splitting does not pay.
pub(crate) fn rows_per_task(rows: usize, flops_per_row: usize, granule: usize) -> usize {
    const MIN_TASK_FLOPS: usize = 1 << 19;
    let threads = rayon::current_num_threads();
    let total = rows.saturating_mul(flops_per_row.max(1));
    if threads <= 1 || total < 2 * MIN_TASK_FLOPS {
        return rows.max(1);
    }
    let by_balance = rows.div_ceil(threads * 4);
    let by_size = MIN_TASK_FLOPS.div_ceil(flops_per_row.max(1));
    let per_task = by_balance.max(by_size).div_ceil(granule) * granule;
    per_task.min(rows).max(1)
}

/// Which taps (positions of a convolution window) one output row sums over, as strides from the
/// first tap: `taps_y × taps_x` taps; tap `(ty, tx)` reads `A` at
/// `a + ty·a_step_y + tx·a_step_x` and `B` rows from `b_first_row + ty·b_step_y + tx·b_step_x`,
/// `k` consecutive values/rows each. A plain GEMM is one tap.
#[derive(Clone, Copy, Debug)]
pub(crate) struct TapWindow {
    pub taps_y: usize,
    pub taps_x: usize,
    pub a_step_y: isize,
    pub a_step_x: isize,
    pub b_step_y: usize,
    pub b_step_x: usize,
}

impl TapWindow {
    /// One tap: a plain matrix multiply.
    pub const SINGLE: TapWindow = TapWindow {
        taps_y: 1,
        taps_x: 1,
        a_step_y: 0,
        a_step_x: 0,
        b_step_y: 0,
        b_step_x: 0,
    };
}

/// A block of output rows for the micro-kernels, in raw pointers (see [`compute_row_block`]).
#[derive(Clone, Copy, Debug)]
pub(crate) struct RowBlock {
    /// Output rows in the block.
    pub rows: usize,
    /// Row 0's `A` values at the first tap.
    pub a: *const f32,
    /// Distance between consecutive rows' `A` values.
    pub lda: usize,
    /// Values per tap (input channels read per tap).
    pub k: usize,
    pub window: TapWindow,
    /// Row of `B` that the first tap's first value multiplies.
    pub b_first_row: usize,
    /// Row 0 of the output.
    pub c: *mut f32,
    pub ldc: usize,
    /// `n` values, or null.
    pub bias: *const f32,
    /// Row 0 of the residual (`n` values per row, `ld_residual` apart), or null.
    pub residual: *const f32,
    pub ld_residual: usize,
    pub activation: Activation,
}

/// Computes `job.rows` output rows against all columns of `b`.
///
/// # Safety
/// For every row `r < job.rows`, tap `(ty, tx)` of the window and `p < job.k`,
/// `job.a + r·lda + ty·a_step_y + tx·a_step_x + p` must be readable, and
/// `b_first_row + ty·b_step_y + tx·b_step_x + p < b.k()`; `job.c + r·ldc + j` must be writable
/// and not accessed by anyone else for `j < b.n()`; `job.bias` must be null or hold `b.n()`
/// values; `job.residual` null or readable at `r·ld_residual + j` for `j < b.n()`.
pub(crate) unsafe fn compute_row_block(isa: Isa, b: &PackedB, job: &RowBlock) {
    if job.rows == 0 || b.n == 0 {
        return;
    }
    let mut job = *job;
    // Taps along x that read consecutive A values and consecutive B rows (dilation 1, one group)
    // are one long tap.
    let w = job.window;
    if w.taps_x > 1 && w.a_step_x == job.k as isize && w.b_step_x == job.k {
        job.k *= w.taps_x;
        job.window.taps_x = 1;
    }
    if job.window.taps_y == 0 || job.window.taps_x == 0 {
        job.k = 0;
        job.window = TapWindow::SINGLE;
    }
    // The micro-kernels' stores must not contain calls (the compiler would spill the
    // accumulators around them, or speculate `exp` into every path), so the sigmoid, and the
    // residual that follows it, run as a second pass over the freshly stored, cache-hot block.
    let sigmoid_residual = if job.activation == Activation::Sigmoid {
        let residual = (job.residual, job.ld_residual);
        job.activation = Activation::None;
        job.residual = std::ptr::null();
        Some(residual)
    } else {
        None
    };
    // SAFETY: forwarded contract (the window is normalised above).
    unsafe { row_block_for_isa(isa, b, &job) };
    if let Some((residual, ld_residual)) = sigmoid_residual {
        for r in 0..job.rows {
            for j in 0..b.n {
                // SAFETY: c and residual element (r, j) are inside the regions of the contract.
                unsafe {
                    let out = job.c.add(r * job.ldc + j);
                    let mut x = Activation::Sigmoid.apply(*out);
                    if !residual.is_null() {
                        x += *residual.add(r * ld_residual + j);
                    }
                    *out = x;
                }
            }
        }
    }
}

/// Runs the micro-kernels of `isa` on a normalised block.
///
/// # Safety
/// As [`compute_row_block`], with a window of at least one tap.
unsafe fn row_block_for_isa(isa: Isa, b: &PackedB, job: &RowBlock) {
    match isa.level() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the token proves the CPU supports AVX-512F/BW/DQ/VL and FMA; the caller
        // guarantees the memory contract.
        IsaLevel::Avx512 => unsafe { avx512::row_block(b, job) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the token proves the CPU supports AVX2 and FMA; the caller guarantees the
        // memory contract.
        IsaLevel::Avx2Fma => unsafe { avx2::row_block(b, job) },
        // SAFETY: the caller guarantees the memory contract.
        _ => unsafe { portable::row_block(b, job) },
    }
}

/// Panels in the next column block when `left` panels remain, at most `max_nv`; splits 5 as
/// 3 + 2 rather than leaving a lone 1-panel block.
#[inline(always)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
fn column_block_width(left: usize, max_nv: usize) -> usize {
    if max_nv == 4 && left == 5 {
        3
    } else {
        left.min(max_nv)
    }
}

/// Row offsets of a tile's `A` rows: `r·lda`, clamped to the last valid row for partial tiles
/// (their extra rows are computed but not stored).
#[inline(always)]
fn tile_row_offsets<const MR: usize, const PARTIAL: bool>(lda: usize, rows: usize) -> [usize; MR] {
    std::array::from_fn(|r| {
        if PARTIAL {
            r.min(rows - 1) * lda
        } else {
            r * lda
        }
    })
}

/// Walks the rows of one column block in tiles: full `MR` tiles, then the tail as a partial
/// `MR` tile, partial `SMALL` tiles or single rows.
macro_rules! row_tiles {
    ($job:expr, $mr:tt, $small:tt, $tile:ident, $nv:tt, $($arg:expr),*) => {{
        let rows = $job.rows;
        let mut r = 0;
        while r + $mr <= rows {
            $tile::<$mr, $nv, false>($($arg,)* r, $mr);
            r += $mr;
        }
        while r < rows {
            let left = rows - r;
            if left == 1 {
                $tile::<1, $nv, false>($($arg,)* r, 1);
                r += 1;
            } else if left <= $small {
                $tile::<$small, $nv, true>($($arg,)* r, left);
                r += left;
            } else {
                $tile::<$mr, $nv, true>($($arg,)* r, left);
                r += left;
            }
        }
    }};
}

/// Runs `$body` with `$act` bound to the activation as a closure on `$v` vectors of `$simd`
/// that the compiler sees whole: one arm per common activation, so a tile's stores are a
/// straight run of vector code (a match per vector was a jump table, and kept the tile on the
/// stack).
#[cfg(target_arch = "x86_64")]
macro_rules! by_activation {
    ($activation:expr, $v:ty, $simd:ty, $act:ident => $body:expr) => {
        match $activation {
            Activation::None => {
                let $act = |x: $v| x;
                $body
            }
            Activation::Relu => {
                let $act = |x: $v| simd::activate::<$simd>(x, Activation::Relu, false);
                $body
            }
            Activation::Hardswish => {
                let $act = |x: $v| simd::activate::<$simd>(x, Activation::Hardswish, false);
                $body
            }
            other => {
                let $act = move |x: $v| simd::activate::<$simd>(x, other, false);
                $body
            }
        }
    };
}

/// `f32` in a 4 KiB page: taps whose `A` runs are farther apart are prefetched by hand.
#[cfg(target_arch = "x86_64")]
const PAGE_FLOATS: usize = 1024;

/// Whether `job`'s taps are runs of `A` far apart (the column blocks of a sliced projection:
/// 30 runs of 32 values per row, 285 KiB apart). They defeat the hardware prefetcher, which
/// stops at every run, so the first column block, which brings `A` into L2, asks for the next
/// tile's runs itself (2280 × 960 × 160 in 30 blocks: 9.8 → 8.6 ms on Zen 3). (A
/// convolution's taps are neighbouring pixels, which the prefetcher follows.)
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn far_taps(job: &RowBlock) -> bool {
    job.window.taps_x > 1 && job.window.a_step_x.unsigned_abs() >= PAGE_FLOATS
}

/// Asks for the `A` values of the next `MR` rows after a tile's (`k` per row, `lda` apart)
/// to be brought into L1; prefetches only form addresses, they never fault.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn prefetch_next_tile<const MR: usize>(a_tap: *const f32, lda: usize, k: usize) {
    use core::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
    for r in 0..MR {
        let next = a_tap.wrapping_add((MR + r) * lda);
        let mut p = 0;
        while p < k {
            // SAFETY: a prefetch reads nothing and cannot fault.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(next.wrapping_add(p).cast()) };
            p += 16;
        }
    }
}

/// Rows `r..r + rows` of `job`.
///
/// # Safety
/// Those rows are inside the job.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn sub_block(job: &RowBlock, r: usize, rows: usize) -> RowBlock {
    // SAFETY: the caller's contract.
    unsafe {
        RowBlock {
            rows,
            a: job.a.add(r * job.lda),
            c: job.c.add(r * job.ldc),
            residual: if job.residual.is_null() {
                job.residual
            } else {
                job.residual.add(r * job.ld_residual)
            },
            ..*job
        }
    }
}

/// `acc += A · B` over `k` for an `MR × (U·LANES)` tile: rows of `A` at `a`, the `U` groups
/// of `LANES` columns of `B` at `b` (rows [`PANEL_WIDTH`] values apart). A function of its own
/// that returns the accumulators by value: inline in the tap loops, LLVM stored every
/// accumulator to the stack on every step (the epilogue's arms read them from there), at half
/// the speed.
///
/// # Safety
/// `S`'s ISA is available; `k` values readable at every `a[r]`, `k` rows of `LANES` at every
/// `b[u]`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn reduce<S: simd::Simd, const MR: usize, const U: usize>(
    mut acc: [[S::V; U]; MR],
    a: [*const f32; MR],
    b: [*const f32; U],
    k: usize,
) -> [[S::V; U]; MR] {
    // SAFETY: the caller's contract.
    unsafe {
        for p in 0..k {
            let at = p * PANEL_WIDTH;
            let b_row: [S::V; U] = std::array::from_fn(|u| S::load(b[u].add(at)));
            for r in 0..MR {
                let a_value = S::splat(*a[r].add(p));
                for u in 0..U {
                    acc[r][u] = S::fma(a_value, b_row[u], acc[r][u]);
                }
            }
        }
    }
    acc
}

/// Reductions up to this length (`k` × taps) are bound by storing `C`, not by the
/// multiply-adds: they take bands of rows across all panels, so whole `C` rows are written
/// while their lines are in cache (`B` is a few KiB).
#[cfg(target_arch = "x86_64")]
const SHORT_REDUCTION: usize = 64;

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{
        Activation, PANEL_WIDTH, PackedB, RowBlock, SHORT_REDUCTION, column_block_width, far_taps,
        prefetch_next_tile, reduce, sub_block, tile_row_offsets,
    };
    use crate::engine::kernels::simd;
    use core::arch::x86_64::*;

    /// Rows of a band of a short reduction: a multiple of every tile height (6, 8, 12, 16).
    const BAND_ROWS: usize = 48;

    /// Reductions (`k` × taps) up to this length prefetch the next tile's `A` and `C`
    /// ([`prefetch_short`]).
    const PREFETCH_REDUCTION: usize = 32;

    /// # Safety
    /// AVX-512F/BW/DQ/VL and FMA must be available; the memory contract of
    /// [`super::compute_row_block`] holds and the window is normalised (taps ≥ 1).
    #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,fma")]
    pub(super) unsafe fn row_block(b: &PackedB, job: &RowBlock) {
        // Short reductions in bands of rows across all panels, as in the AVX2 `row_block` (the
        // same loop there: as one helper taking a closure it ran 1.19× slower on 36240 × 16 →
        // 16).
        let reduction = job.k * job.window.taps_y * job.window.taps_x;
        let band_rows = if reduction <= SHORT_REDUCTION {
            BAND_ROWS
        } else {
            job.rows
        };
        let mut r = 0;
        while r < job.rows {
            let rows = band_rows.min(job.rows - r);
            // SAFETY: rows r..r + rows are inside the job.
            let band = &unsafe { sub_block(job, r, rows) };
            let mut panel = 0;
            while panel < b.panels {
                let nv = column_block_width(b.panels - panel, 4);
                let cols = (b.n - panel * PANEL_WIDTH).min(nv * PANEL_WIDTH);
                // Far-apart taps: the first column block brings `A` into L2 ([`far_taps`]).
                let prefetch_a = panel == 0 && far_taps(job);
                // SAFETY: forwarded contract; every panel of the block holds ≥ 1 of the `cols`.
                unsafe {
                    match nv {
                        4 => column_block::<6, 4>(b, band, panel, cols, prefetch_a),
                        3 => column_block::<8, 3>(b, band, panel, cols, prefetch_a),
                        2 => column_block::<12, 2>(b, band, panel, cols, prefetch_a),
                        _ => column_block::<16, 1>(b, band, panel, cols, prefetch_a),
                    }
                }
                panel += nv;
            }
            r += rows;
        }
    }

    /// All rows of `job` against the `NV` panels from `panel` (`cols` columns): its whole
    /// `MR`-row tiles in one call of [`full_tiles`], the tail rows as [`tile`]s.
    ///
    /// # Safety
    /// As [`row_block`]; every one of the `NV` panels from `panel` holds at least one of the
    /// `cols` columns.
    #[inline(always)]
    unsafe fn column_block<const MR: usize, const NV: usize>(
        b: &PackedB,
        job: &RowBlock,
        panel: usize,
        cols: usize,
        prefetch_a: bool,
    ) {
        let full = job.rows / MR;
        // SAFETY: the caller's contract; rows 0..MR·full and MR·full.. are inside the job.
        unsafe {
            full_tiles::<MR, NV>(b, job, panel, cols, prefetch_a, full);
            if full * MR < job.rows {
                let tail = sub_block(job, full * MR, job.rows - full * MR);
                row_tiles!(tail, MR, 4, tile, NV, b, &tail, panel, cols, prefetch_a);
            }
        }
    }

    /// The lane masks of `NV` consecutive panels that hold `cols` columns from the first.
    #[inline(always)]
    fn panel_masks<const NV: usize>(cols: usize) -> [__mmask16; NV] {
        std::array::from_fn(|v| {
            let n = (cols - v * PANEL_WIDTH).min(PANEL_WIDTH);
            ((1u32 << n) - 1) as __mmask16
        })
    }

    /// The first `count` `MR × (NV·16)` tiles of `job` from column `panel·16` (rows
    /// `0..MR·count`). The same arithmetic as [`tile`] (bias, the products in order, the
    /// activation, the residual), with the setup and the activation's dispatch once per call
    /// rather than per tile, and the accumulators kept in registers through the store ([`tile`]
    /// dispatches the activation per vector).
    ///
    /// # Safety
    /// As [`tile`], with `MR·count ≤ job.rows`.
    #[inline(never)]
    #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,fma")]
    unsafe fn full_tiles<const MR: usize, const NV: usize>(
        b: &PackedB,
        job: &RowBlock,
        panel: usize,
        cols: usize,
        prefetch_a: bool,
        count: usize,
    ) {
        // SAFETY: forwarded contract; the activation closures are register arithmetic.
        unsafe {
            by_activation!(job.activation, __m512, simd::Avx512, act => {
                full_tiles_with::<MR, NV>(b, job, panel, cols, prefetch_a, count, act)
            })
        }
    }

    /// [`full_tiles`] with its activation.
    ///
    /// # Safety
    /// As [`full_tiles`].
    #[inline(always)]
    unsafe fn full_tiles_with<const MR: usize, const NV: usize>(
        b: &PackedB,
        job: &RowBlock,
        panel: usize,
        cols: usize,
        prefetch_a: bool,
        count: usize,
        act: impl Fn(__m512) -> __m512,
    ) {
        let panel_stride = b.k * PANEL_WIDTH;
        let col0 = panel * PANEL_WIDTH;
        let masks = panel_masks::<NV>(cols);
        let w = job.window;
        let short = job.k * w.taps_y * w.taps_x <= PREFETCH_REDUCTION;
        // SAFETY: the caller's contract: every tile's `A` rows and taps, its panels' `B` rows,
        // the valid lanes of its columns of `C`, the bias and the residual are inside their
        // regions (masked lanes are not accessed).
        unsafe {
            let b_block = b
                .as_ptr()
                .add(panel * panel_stride + job.b_first_row * PANEL_WIDTH);
            let mut init = [_mm512_setzero_ps(); NV];
            if !job.bias.is_null() {
                for (v, init_v) in init.iter_mut().enumerate() {
                    *init_v = _mm512_maskz_loadu_ps(masks[v], job.bias.add(col0 + v * PANEL_WIDTH));
                }
            }
            for t in 0..count {
                let row0 = t * MR;
                let mut acc = [init; MR];
                let a_tile = job.a.add(row0 * job.lda);
                if short {
                    prefetch_short::<MR, NV>(job, a_tile, row0, col0);
                }
                for ty in 0..w.taps_y {
                    for tx in 0..w.taps_x {
                        let a_tap =
                            a_tile.offset(ty as isize * w.a_step_y + tx as isize * w.a_step_x);
                        let b_tap = b_block.add((ty * w.b_step_y + tx * w.b_step_x) * PANEL_WIDTH);
                        if prefetch_a {
                            prefetch_next_tile::<MR>(a_tap, job.lda, job.k);
                        }
                        let a_rows: [*const f32; MR] =
                            std::array::from_fn(|r| a_tap.add(r * job.lda));
                        let b_panels: [*const f32; NV] =
                            std::array::from_fn(|v| b_tap.add(v * panel_stride));
                        acc = reduce::<simd::Avx512, MR, NV>(acc, a_rows, b_panels, job.k);
                    }
                }
                let c = job.c.add(row0 * job.ldc + col0);
                for (r, acc_r) in acc.iter().enumerate() {
                    for (v, &acc_rv) in acc_r.iter().enumerate() {
                        let mut x = act(acc_rv);
                        if !job.residual.is_null() {
                            let res = job
                                .residual
                                .add((row0 + r) * job.ld_residual + col0 + v * PANEL_WIDTH);
                            x = _mm512_add_ps(x, _mm512_maskz_loadu_ps(masks[v], res));
                        }
                        _mm512_mask_storeu_ps(c.add(r * job.ldc + v * PANEL_WIDTH), masks[v], x);
                    }
                }
            }
        }
    }

    /// Short reductions are bound by streaming `A` and `C`: asks for the next tile's `A` rows
    /// and `C` lines early (prefetches never fault; the address is only formed).
    #[inline(always)]
    fn prefetch_short<const MR: usize, const NV: usize>(
        job: &RowBlock,
        a_tile: *const f32,
        row0: usize,
        col0: usize,
    ) {
        for r in 0..MR {
            let c_next = job.c.wrapping_add((row0 + MR + r) * job.ldc + col0);
            // SAFETY: prefetches read nothing and cannot fault.
            unsafe {
                _mm_prefetch::<_MM_HINT_T0>(a_tile.wrapping_add((MR + r) * job.lda).cast());
                for v in 0..NV {
                    _mm_prefetch::<_MM_HINT_ET0>(c_next.wrapping_add(v * PANEL_WIDTH).cast());
                }
            }
        }
    }

    /// One `MR × (NV·16)` tile at output row `row0` (`rows ≤ MR` of them stored).
    ///
    /// # Safety
    /// As [`row_block`]; rows `row0..row0 + rows` are within the job; every one of the `NV`
    /// panels from `panel` holds at least one of the `cols` columns.
    #[inline(never)]
    #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,fma")]
    unsafe fn tile<const MR: usize, const NV: usize, const PARTIAL: bool>(
        b: &PackedB,
        job: &RowBlock,
        panel: usize,
        cols: usize,
        prefetch_a: bool,
        row0: usize,
        rows: usize,
    ) {
        let panel_stride = b.k * PANEL_WIDTH;
        let col0 = panel * PANEL_WIDTH;
        let masks = panel_masks::<NV>(cols);
        let row_offsets = tile_row_offsets::<MR, PARTIAL>(job.lda, rows);
        let w = job.window;
        // SAFETY: all pointers below stay within the regions the contract of
        // `compute_row_block` names: B rows < k inside panels < b.panels, A values of rows
        // < job.rows (partial tiles clamp to the last row), bias/residual/c columns < n
        // (masked lanes are not accessed).
        unsafe {
            let mut init = [_mm512_setzero_ps(); NV];
            if !job.bias.is_null() {
                for v in 0..NV {
                    init[v] = _mm512_maskz_loadu_ps(masks[v], job.bias.add(col0 + v * PANEL_WIDTH));
                }
            }
            let mut acc = [init; MR];
            let a_tile = job.a.add(row0 * job.lda);
            if !PARTIAL && job.k * w.taps_y * w.taps_x <= PREFETCH_REDUCTION {
                prefetch_short::<MR, NV>(job, a_tile, row0, col0);
            }
            let b_block = b
                .as_ptr()
                .add(panel * panel_stride + job.b_first_row * PANEL_WIDTH);
            for ty in 0..w.taps_y {
                for tx in 0..w.taps_x {
                    let a_tap = a_tile.offset(ty as isize * w.a_step_y + tx as isize * w.a_step_x);
                    let b_tap = b_block.add((ty * w.b_step_y + tx * w.b_step_x) * PANEL_WIDTH);
                    if prefetch_a && !PARTIAL {
                        prefetch_next_tile::<MR>(a_tap, job.lda, job.k);
                    }
                    for p in 0..job.k {
                        let b_row: [__m512; NV] = std::array::from_fn(|v| {
                            _mm512_load_ps(b_tap.add(v * panel_stride + p * PANEL_WIDTH))
                        });
                        for r in 0..MR {
                            let a_value = _mm512_set1_ps(*a_tap.add(row_offsets[r] + p));
                            for v in 0..NV {
                                acc[r][v] = _mm512_fmadd_ps(a_value, b_row[v], acc[r][v]);
                            }
                        }
                    }
                }
            }
            for r in 0..MR {
                if PARTIAL && r >= rows {
                    break;
                }
                let c_row = job.c.add((row0 + r) * job.ldc + col0);
                for v in 0..NV {
                    let sum = acc[r][v];
                    let mut x = simd::activate::<simd::Avx512>(sum, job.activation, false);
                    if !job.residual.is_null() {
                        let res = job.residual.add((row0 + r) * job.ld_residual + col0);
                        x = _mm512_add_ps(
                            x,
                            _mm512_maskz_loadu_ps(masks[v], res.add(v * PANEL_WIDTH)),
                        );
                    }
                    _mm512_mask_storeu_ps(c_row.add(v * PANEL_WIDTH), masks[v], x);
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{
        Activation, PANEL_WIDTH, PackedB, RowBlock, SHORT_REDUCTION, far_taps, prefetch_next_tile,
        reduce, sub_block, tile_row_offsets,
    };
    use crate::engine::kernels::simd;
    use core::arch::x86_64::*;

    /// Where a tile at output row `row0` of `panel` starts: its first `A` row (at the first
    /// tap) and its panel's `B` from the job's first row.
    ///
    /// # Safety
    /// Row `row0` is inside the job and `panel` inside `b`.
    #[inline(always)]
    unsafe fn tile_origin(
        b: &PackedB,
        job: &RowBlock,
        panel: usize,
        row0: usize,
    ) -> (*const f32, *const f32) {
        // SAFETY: the caller's contract.
        unsafe {
            let b_block = b
                .as_ptr()
                .add((panel * b.k + job.b_first_row) * PANEL_WIDTH);
            (job.a.add(row0 * job.lda), b_block)
        }
    }

    /// # Safety
    /// AVX2 and FMA must be available; the memory contract of [`super::compute_row_block`]
    /// holds and the window is normalised (taps ≥ 1).
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn row_block(b: &PackedB, job: &RowBlock) {
        // One panel at a time: a 6 × 16 tile is 12 ymm accumulators, 2 `B` vectors and the
        // broadcast `A` value, 15 of the 16 registers. A 3 × 32 tile needs 17 and spills into
        // the reduction loop (it ran at 0.5–0.7× the speed of 6 × 16 on Zen 3).
        // A short reduction is bound by storing C: then all panels of a band of rows in turn,
        // so whole C rows are written while their lines are in cache (B is a few KiB).
        let reduction = job.k * job.window.taps_y * job.window.taps_x;
        let band_rows = if reduction <= SHORT_REDUCTION {
            BAND_ROWS
        } else {
            job.rows
        };
        let mut r = 0;
        while r < job.rows {
            let rows = band_rows.min(job.rows - r);
            // SAFETY: rows r..r + rows are inside the job.
            let band = &unsafe { sub_block(job, r, rows) };
            // Where `n` is 8 past a multiple of 16 (24, 40, 72, 120, 184, 200: the early
            // blocks of MobileNetV3), the last 24 columns are 3 × 24 tiles instead of a full
            // and a half 16-column panel: no multiply-adds on padding (a third of the work of
            // the projections to 24 channels was). Nine accumulators, three `B` vectors and the
            // broadcast: 13 ymm (4 × 24 needs all 16 and spills).
            let tail24 = b.n >= 24 && b.n % PANEL_WIDTH == 8;
            let wide_panels = if tail24 { b.panels - 2 } else { b.panels };
            if tail24 {
                let prefetch_a = wide_panels == 0 && far_taps(job);
                let full = band.rows / 3;
                // SAFETY: forwarded contract; panels `wide_panels` and `wide_panels + 1` hold
                // the last 24 columns (all of them valid); rows 0..3·full are in the band.
                unsafe { full_tiles::<3, 3>(b, band, wide_panels, prefetch_a, full) };
                if full * 3 < band.rows {
                    // SAFETY: rows 3·full.. are inside the band.
                    let tail = unsafe { sub_block(band, full * 3, band.rows - full * 3) };
                    // SAFETY: as above.
                    unsafe { row_tiles!(tail, 3, 2, tile24, 1, b, &tail, wide_panels, prefetch_a) }
                }
            }
            for panel in 0..wide_panels {
                let cols = (b.n - panel * PANEL_WIDTH).min(PANEL_WIDTH);
                // Far-apart taps: the first panel brings `A` into L2 ([`far_taps`]).
                let prefetch_a = panel == 0 && far_taps(job);
                if cols < PANEL_WIDTH {
                    // SAFETY: forwarded contract; the panel holds ≥ 1 of the `cols`;
                    // prefetches only form addresses, they never fault.
                    unsafe { row_tiles!(band, 6, 4, tile, 1, b, band, panel, cols, prefetch_a) }
                    continue;
                }
                // A full panel: its whole 6-row tiles in one call (the setup and the store's
                // dispatch once, not per tile), then the tail rows as before.
                let full = band.rows / 6;
                // SAFETY: forwarded contract; rows 0..6·full are inside the band.
                unsafe { full_tiles::<6, 2>(b, band, panel, prefetch_a, full) };
                if full * 6 < band.rows {
                    // SAFETY: rows 6·full.. are inside the band.
                    let tail = unsafe { sub_block(band, full * 6, band.rows - full * 6) };
                    // SAFETY: as above.
                    unsafe { row_tiles!(tail, 6, 4, tile, 1, b, &tail, panel, cols, prefetch_a) }
                }
            }
            r += rows;
        }
    }

    /// The first `count` `MR × (U·8)` tiles of `job` from column `panel·16` (rows
    /// `0..MR·count`): 6 × 16 on a full panel (`U = 2`), or 3 × 24 on the last 24 columns
    /// (`U = 3`: the panel and the first half of the next). The same arithmetic as [`tile`] and
    /// [`tile24`] (bias, the products in order, the activation, the residual), with the setup
    /// and the activation's dispatch once per call rather than per tile, and the accumulators
    /// kept in registers through the store ([`tile`] spills them to the stack for its masked
    /// store): the 960×604 LR-ASPP pass 3–4 % faster on Zen 3, one thread and two.
    ///
    /// # Safety
    /// As [`tile`], with all `U·8` columns below `n` and `MR·count ≤ job.rows`.
    #[inline(never)]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn full_tiles<const MR: usize, const U: usize>(
        b: &PackedB,
        job: &RowBlock,
        panel: usize,
        prefetch_a: bool,
        count: usize,
    ) {
        // SAFETY: forwarded contract; the activation closures are register arithmetic on AVX2.
        unsafe {
            by_activation!(job.activation, __m256, simd::Avx2, act => {
                full_tiles_with::<MR, U>(b, job, panel, prefetch_a, count, act)
            })
        }
    }

    /// [`full_tiles`] with its activation.
    ///
    /// # Safety
    /// As [`full_tiles`].
    #[inline(always)]
    unsafe fn full_tiles_with<const MR: usize, const U: usize>(
        b: &PackedB,
        job: &RowBlock,
        panel: usize,
        prefetch_a: bool,
        count: usize,
        act: impl Fn(__m256) -> __m256,
    ) {
        let panel_stride = b.k * PANEL_WIDTH;
        let col0 = panel * PANEL_WIDTH;
        let w = job.window;
        // SAFETY: the caller's contract: every tile's `A` rows and taps, its columns' `B` rows,
        // its `U·8` columns of `C`, the bias and the residual are inside their regions.
        unsafe {
            for t in 0..count {
                let row0 = t * MR;
                let mut acc = [[_mm256_setzero_ps(); U]; MR];
                if !job.bias.is_null() {
                    let bias = job.bias.add(col0);
                    let init: [__m256; U] =
                        std::array::from_fn(|u| _mm256_loadu_ps(bias.add(u * 8)));
                    acc = [init; MR];
                }
                let (a_tile, b_block) = tile_origin(b, job, panel, row0);
                for ty in 0..w.taps_y {
                    for tx in 0..w.taps_x {
                        let a_tap =
                            a_tile.offset(ty as isize * w.a_step_y + tx as isize * w.a_step_x);
                        let b_tap = b_block.add((ty * w.b_step_y + tx * w.b_step_x) * PANEL_WIDTH);
                        if prefetch_a {
                            prefetch_next_tile::<MR>(a_tap, job.lda, job.k);
                        }
                        let a_rows: [*const f32; MR] =
                            std::array::from_fn(|r| a_tap.add(r * job.lda));
                        let b_groups = column_groups(b_tap, panel_stride);
                        acc = reduce::<simd::Avx2, MR, U>(acc, a_rows, b_groups, job.k);
                    }
                }
                let c = job.c.add(row0 * job.ldc + col0);
                let residual = job.residual;
                for (r, acc_r) in acc.iter().enumerate() {
                    for (u, &acc_ru) in acc_r.iter().enumerate() {
                        let mut x = act(acc_ru);
                        if !residual.is_null() {
                            let res = residual.add((row0 + r) * job.ld_residual + col0 + u * 8);
                            x = _mm256_add_ps(x, _mm256_loadu_ps(res));
                        }
                        _mm256_storeu_ps(c.add(r * job.ldc + u * 8), x);
                    }
                }
            }
        }
    }

    /// Where the `U` groups of 8 columns of a tile start in `B` (rows 16 values apart): both
    /// halves of its panel, then the first half of the next (in a row of C: 0, 8, 16).
    #[inline(always)]
    fn column_groups<const U: usize>(b_tap: *const f32, panel_stride: usize) -> [*const f32; U] {
        std::array::from_fn(|u| b_tap.wrapping_add((u / 2) * panel_stride + (u % 2) * 8))
    }

    /// Rows of a band: a multiple of the 6-row tile, its C rows (`n` ≤ a few hundred values)
    /// a few KiB.
    const BAND_ROWS: usize = 24;

    /// One `MR × (NV·16)` tile, two ymm per panel (used with `NV = 1`) with masked lanes: the
    /// partial panels and the tail rows (whole tiles go through [`full_tiles`]); see the AVX-512
    /// version.
    ///
    /// # Safety
    /// As the AVX-512 `tile`.
    #[inline(never)]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile<const MR: usize, const NV: usize, const PARTIAL: bool>(
        b: &PackedB,
        job: &RowBlock,
        panel: usize,
        cols: usize,
        prefetch_a: bool,
        row0: usize,
        rows: usize,
    ) {
        let panel_stride = b.k * PANEL_WIDTH;
        let col0 = panel * PANEL_WIDTH;
        // Valid lanes of each half panel (0..=8).
        let lanes: [[usize; 2]; NV] = std::array::from_fn(|v| {
            std::array::from_fn(|h| cols.saturating_sub(v * PANEL_WIDTH + h * 8).min(8))
        });
        let iota = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let masks: [[__m256i; 2]; NV] = std::array::from_fn(|v| {
            std::array::from_fn(|h| _mm256_cmpgt_epi32(_mm256_set1_epi32(lanes[v][h] as i32), iota))
        });
        let row_offsets = tile_row_offsets::<MR, PARTIAL>(job.lda, rows);
        let w = job.window;
        // SAFETY: as in the AVX-512 tile; half panels without a valid lane are skipped, partial
        // ones use masked loads and stores.
        unsafe {
            let mut init = [[_mm256_setzero_ps(); 2]; NV];
            if !job.bias.is_null() {
                for v in 0..NV {
                    for h in 0..2 {
                        let at = job.bias.add(col0 + v * PANEL_WIDTH + h * 8);
                        if lanes[v][h] == 8 {
                            init[v][h] = _mm256_loadu_ps(at);
                        } else if lanes[v][h] > 0 {
                            init[v][h] = _mm256_maskload_ps(at, masks[v][h]);
                        }
                    }
                }
            }
            let mut acc = [init; MR];
            let (a_tile, b_block) = tile_origin(b, job, panel, row0);
            for ty in 0..w.taps_y {
                for tx in 0..w.taps_x {
                    let a_tap = a_tile.offset(ty as isize * w.a_step_y + tx as isize * w.a_step_x);
                    let b_tap = b_block.add((ty * w.b_step_y + tx * w.b_step_x) * PANEL_WIDTH);
                    if prefetch_a && !PARTIAL {
                        prefetch_next_tile::<MR>(a_tap, job.lda, job.k);
                    }
                    for p in 0..job.k {
                        let b_row: [[__m256; 2]; NV] = std::array::from_fn(|v| {
                            let row = b_tap.add(v * panel_stride + p * PANEL_WIDTH);
                            [_mm256_load_ps(row), _mm256_load_ps(row.add(8))]
                        });
                        for r in 0..MR {
                            let a_value = _mm256_set1_ps(*a_tap.add(row_offsets[r] + p));
                            for v in 0..NV {
                                for h in 0..2 {
                                    acc[r][v][h] =
                                        _mm256_fmadd_ps(a_value, b_row[v][h], acc[r][v][h]);
                                }
                            }
                        }
                    }
                }
            }
            // The store: one activation dispatch per tile ([`by_activation`]), and no lane
            // count checks per vector on full panels.
            let store = StoreTile::at(job, row0, col0, rows, cols == NV * PANEL_WIDTH);
            by_activation!(job.activation, __m256, simd::Avx2, act => {
                store.rows::<MR, NV, PARTIAL>(&acc, &lanes, &masks, act)
            });
        }
    }

    /// One `MR × 24` tile (`MR ≤ 3`): columns `panel·16..panel·16 + 24` (all valid: the panel
    /// and the first half of the next), three ymm per row; otherwise as [`tile`]. (`NV` is
    /// unused: the row-tile walker passes it.)
    ///
    /// # Safety
    /// As [`tile`]; columns `panel·16..panel·16 + 24` are all below `n`.
    #[inline(never)]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile24<const MR: usize, const NV: usize, const PARTIAL: bool>(
        b: &PackedB,
        job: &RowBlock,
        panel: usize,
        prefetch_a: bool,
        row0: usize,
        rows: usize,
    ) {
        let panel_stride = b.k * PANEL_WIDTH;
        let col0 = panel * PANEL_WIDTH;
        let row_offsets = tile_row_offsets::<MR, PARTIAL>(job.lda, rows);
        let w = job.window;
        // SAFETY: as in `tile`; all 24 columns are valid, so nothing is masked.
        unsafe {
            let mut init = [_mm256_setzero_ps(); 3];
            if !job.bias.is_null() {
                for u in 0..3 {
                    init[u] = _mm256_loadu_ps(job.bias.add(col0 + u * 8));
                }
            }
            let mut acc = [init; MR];
            let (a_tile, b_block) = tile_origin(b, job, panel, row0);
            for ty in 0..w.taps_y {
                for tx in 0..w.taps_x {
                    let a_tap = a_tile.offset(ty as isize * w.a_step_y + tx as isize * w.a_step_x);
                    let b_tap = b_block.add((ty * w.b_step_y + tx * w.b_step_x) * PANEL_WIDTH);
                    if prefetch_a && !PARTIAL {
                        prefetch_next_tile::<MR>(a_tap, job.lda, job.k);
                    }
                    let a_rows: [*const f32; MR] =
                        std::array::from_fn(|r| a_tap.add(row_offsets[r]));
                    // The three groups of 8 columns: both halves of the panel and the first of
                    // the next (in a row of C: 0, 8, 16).
                    let b_groups = column_groups(b_tap, panel_stride);
                    acc = reduce::<simd::Avx2, MR, 3>(acc, a_rows, b_groups, job.k);
                }
            }
            let store = StoreTile::at(job, row0, col0, rows, true);
            by_activation!(job.activation, __m256, simd::Avx2, act => {
                store.rows24::<MR, PARTIAL>(&acc, act)
            });
        }
    }

    /// Where one tile's values go: `rows` rows of `c` from its first column (`ldc` apart), the
    /// residual rows to add (null: none); `full` when every lane of every panel is a column.
    struct StoreTile {
        c: *mut f32,
        ldc: usize,
        residual: *const f32,
        ld_residual: usize,
        full: bool,
        rows: usize,
    }

    impl StoreTile {
        /// The store of the tile of `job` at row `row0`, column `col0`, `rows` rows.
        ///
        /// # Safety
        /// Row `row0` and column `col0` lie inside the job's `C` (and residual).
        #[inline(always)]
        unsafe fn at(job: &RowBlock, row0: usize, col0: usize, rows: usize, full: bool) -> Self {
            // SAFETY: the caller's contract.
            unsafe {
                StoreTile {
                    c: job.c.add(row0 * job.ldc + col0),
                    ldc: job.ldc,
                    residual: if job.residual.is_null() {
                        job.residual
                    } else {
                        job.residual.add(row0 * job.ld_residual + col0)
                    },
                    ld_residual: job.ld_residual,
                    full,
                    rows,
                }
            }
        }

        /// `x` plus the residual (if any) into row `r`, columns `offset..offset + 8` (all valid).
        ///
        /// # Safety
        /// AVX2; those 8 values of row `r` lie inside `c` (and the residual).
        #[inline(always)]
        unsafe fn store_full(&self, r: usize, offset: usize, mut x: __m256) {
            // SAFETY: the caller's contract.
            unsafe {
                if !self.residual.is_null() {
                    let res = self.residual.add(r * self.ld_residual + offset);
                    x = _mm256_add_ps(x, _mm256_loadu_ps(res));
                }
                _mm256_storeu_ps(self.c.add(r * self.ldc + offset), x);
            }
        }

        /// [`rows`](Self::rows) for a [`tile24`]: three full ymm per row.
        ///
        /// # Safety
        /// As [`rows`](Self::rows), with 24 valid columns.
        #[inline(always)]
        unsafe fn rows24<const MR: usize, const PARTIAL: bool>(
            &self,
            acc: &[[__m256; 3]; MR],
            act: impl Fn(__m256) -> __m256,
        ) {
            // SAFETY: the caller's contract.
            unsafe {
                for r in 0..MR {
                    if PARTIAL && r >= self.rows {
                        break;
                    }
                    for u in 0..3 {
                        self.store_full(r, u * 8, act(acc[r][u]));
                    }
                }
            }
        }

        /// Stores `act(acc) + residual` (masked lanes untouched).
        ///
        /// # Safety
        /// AVX2 must be available; the tile's rows (the first `rows` of `MR`) of `c` and of the
        /// residual hold every valid lane; `lanes` and `masks` describe the valid lanes.
        #[inline(always)]
        unsafe fn rows<const MR: usize, const NV: usize, const PARTIAL: bool>(
            &self,
            acc: &[[[__m256; 2]; NV]; MR],
            lanes: &[[usize; 2]; NV],
            masks: &[[__m256i; 2]; NV],
            act: impl Fn(__m256) -> __m256,
        ) {
            // SAFETY: the caller's contract: every address below is a valid lane of the tile.
            unsafe {
                for r in 0..MR {
                    if PARTIAL && r >= self.rows {
                        break;
                    }
                    let c_row = self.c.add(r * self.ldc);
                    let res_row = self.residual.wrapping_add(r * self.ld_residual);
                    for v in 0..NV {
                        for h in 0..2 {
                            let offset = v * PANEL_WIDTH + h * 8;
                            let mut x = act(acc[r][v][h]);
                            if self.full {
                                self.store_full(r, offset, x);
                            } else if lanes[v][h] > 0 {
                                if !self.residual.is_null() {
                                    let res = _mm256_maskload_ps(res_row.add(offset), masks[v][h]);
                                    x = _mm256_add_ps(x, res);
                                }
                                _mm256_maskstore_ps(c_row.add(offset), masks[v][h], x);
                            }
                        }
                    }
                }
            }
        }
    }
}

mod portable {
    use super::{Activation, PANEL_WIDTH, PackedB, RowBlock, tile_row_offsets};

    /// # Safety
    /// The memory contract of [`super::compute_row_block`] holds and the window is normalised.
    pub(super) unsafe fn row_block(b: &PackedB, job: &RowBlock) {
        for panel in 0..b.panels {
            let cols = (b.n - panel * PANEL_WIDTH).min(PANEL_WIDTH);
            // SAFETY: forwarded contract.
            unsafe { row_tiles!(job, 4, 2, tile, 1, b, job, panel, cols) }
        }
    }

    /// One `MR × 16` tile in plain Rust (the compiler vectorises the 16-wide inner loops).
    ///
    /// # Safety
    /// As the AVX-512 `tile` with `NV == 1`.
    #[inline]
    unsafe fn tile<const MR: usize, const NV: usize, const PARTIAL: bool>(
        b: &PackedB,
        job: &RowBlock,
        panel: usize,
        cols: usize,
        row0: usize,
        rows: usize,
    ) {
        debug_assert_eq!(NV, 1);
        let panel_stride = b.k * PANEL_WIDTH;
        let col0 = panel * PANEL_WIDTH;
        let row_offsets = tile_row_offsets::<MR, PARTIAL>(job.lda, rows);
        let w = job.window;
        // SAFETY: as in the AVX-512 tile; only the `cols` valid columns of bias, residual and c
        // are accessed.
        unsafe {
            let mut init = [0.0f32; PANEL_WIDTH];
            if !job.bias.is_null() {
                for j in 0..cols {
                    init[j] = *job.bias.add(col0 + j);
                }
            }
            let mut acc = [init; MR];
            let a_tile = job.a.add(row0 * job.lda);
            let b_block = b
                .as_ptr()
                .add(panel * panel_stride + job.b_first_row * PANEL_WIDTH);
            for ty in 0..w.taps_y {
                for tx in 0..w.taps_x {
                    let a_tap = a_tile.offset(ty as isize * w.a_step_y + tx as isize * w.a_step_x);
                    let b_tap = b_block.add((ty * w.b_step_y + tx * w.b_step_x) * PANEL_WIDTH);
                    for p in 0..job.k {
                        let b_row = &*b_tap.add(p * PANEL_WIDTH).cast::<[f32; PANEL_WIDTH]>();
                        for r in 0..MR {
                            let a_value = *a_tap.add(row_offsets[r] + p);
                            for j in 0..PANEL_WIDTH {
                                acc[r][j] += a_value * b_row[j];
                            }
                        }
                    }
                }
            }
            for r in 0..MR {
                if PARTIAL && r >= rows {
                    break;
                }
                let c_row = job.c.add((row0 + r) * job.ldc + col0);
                for (j, &v) in acc[r][..cols].iter().enumerate() {
                    let mut x = match job.activation {
                        // Applied after the store by `compute_row_block`.
                        Activation::Sigmoid => v,
                        activation => activation.apply(v),
                    };
                    if !job.residual.is_null() {
                        x += *job.residual.add((row0 + r) * job.ld_residual + col0 + j);
                    }
                    *c_row.add(j) = x;
                }
            }
        }
    }
}

/// Plain scalar definitions.
pub mod reference {
    use super::Epilogue;

    /// [`gemm`](super::gemm) with `B` as a plain row-major `[k][n]` matrix, accumulating in
    /// `f64`.
    pub fn gemm(
        m: usize,
        k: usize,
        n: usize,
        a: &[f32],
        lda: usize,
        b_kn: &[f32],
        c: &mut [f32],
        ldc: usize,
        epilogue: &Epilogue<'_>,
    ) {
        for i in 0..m {
            for j in 0..n {
                let mut sum = 0.0f64;
                for p in 0..k {
                    sum += f64::from(a[i * lda + p]) * f64::from(b_kn[p * n + j]);
                }
                if let Some(bias) = epilogue.bias {
                    sum += f64::from(bias[j]);
                }
                let mut x = epilogue.activation.apply(sum as f32);
                if let Some((residual, ld)) = epilogue.residual {
                    x += residual[i * ld + j];
                }
                c[i * ldc + j] = x;
            }
        }
    }
}

/// Helpers shared by the kernel tests of this module and its users.
#[cfg(test)]
pub(crate) mod test_util {
    use super::Activation;
    use proptest::prelude::*;

    /// Deterministic values in `[-1, 1)` from `seed` (SplitMix64).
    pub fn random_values(seed: u64, len: usize) -> Vec<f32> {
        let mut state = seed;
        (0..len)
            .map(|_| {
                state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
                let mut z = state;
                z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
                z ^= z >> 31;
                ((z >> 40) as f32) / (1u64 << 23) as f32 - 1.0
            })
            .collect()
    }

    /// Every activation, LeakyRelu with PWC-Net's slope.
    pub fn any_activation() -> impl Strategy<Value = Activation> {
        prop_oneof![
            Just(Activation::None),
            Just(Activation::Relu),
            Just(Activation::Hardswish),
            Just(Activation::Hardsigmoid),
            Just(Activation::Sigmoid),
            Just(Activation::LeakyRelu(0.1)),
        ]
    }

    /// Sizes that stress the tails (1, 3, 7, 63, 65, …) or anything in `1..=max`.
    pub fn odd_size(max: usize) -> impl Strategy<Value = usize> {
        prop_oneof![
            prop::sample::select(vec![1usize, 3, 7, 16, 17, 63, 65]).prop_map(move |s| s.min(max)),
            1..=max,
        ]
    }

    /// Checks `|fast − reference| ≤ 2e-5 · (1 + magnitude)` elementwise, where `magnitude` is
    /// the same computation on absolute values (Σ|terms|).
    pub fn assert_close(fast: &[f32], reference: &[f32], magnitude: &[f32], what: &str) {
        assert_eq!(fast.len(), reference.len());
        for (i, ((&f, &r), &mag)) in fast.iter().zip(reference).zip(magnitude).enumerate() {
            let bound = 2e-5 * (1.0 + mag.abs());
            assert!(
                (f - r).abs() <= bound || (f.is_nan() && r.is_nan()),
                "{what}: element {i}: fast {f} vs reference {r} (bound {bound})"
            );
        }
    }

    /// `values` with every value replaced by its absolute value.
    pub fn abs_all(values: &[f32]) -> Vec<f32> {
        values.iter().map(|v| v.abs()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::test_util::*;
    use super::*;
    use proptest::prelude::*;

    /// `A` stored as column slices gives the bits of `A` stored whole.
    #[test]
    fn column_blocks_equal_the_whole_matrix() {
        let (m, k, n, blocks) = (301, 96, 40, 3);
        let kb = k / blocks;
        let a = random_values(5, m * k);
        // Slice s: an m × kb matrix of columns s·kb.., with a gap of 7 values between slices.
        let stride = m * kb + 7;
        let mut sliced = vec![f32::NAN; blocks * stride];
        for s in 0..blocks {
            for r in 0..m {
                for p in 0..kb {
                    sliced[s * stride + r * kb + p] = a[r * k + s * kb + p];
                }
            }
        }
        let b = PackedB::pack(k, n, &random_values(6, k * n));
        let bias = random_values(7, n);
        let residual = random_values(8, m * n);
        let epilogue = Epilogue {
            bias: Some(&bias),
            activation: Activation::Relu,
            residual: Some((&residual, n)),
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        for isa in Isa::all_supported() {
            let mut whole = vec![0.0; m * n];
            let mut from_slices = vec![0.0; m * n];
            pool.install(|| {
                gemm(isa, m, &a, k, &b, &mut whole, n, &epilogue);
                gemm_column_blocks(
                    isa,
                    m,
                    &sliced,
                    blocks,
                    stride,
                    &b,
                    &mut from_slices,
                    n,
                    &epilogue,
                );
            });
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&whole), bits(&from_slices), "{isa:?}");
        }
    }

    /// On the caller or split among a pool's threads: the same bits.
    #[test]
    fn on_caller_equals_the_parallel_split() {
        let (m, k, n) = (1000, 40, 72);
        let a = random_values(1, m * k);
        let b = PackedB::pack(k, n, &random_values(2, k * n));
        let bias = random_values(3, n);
        let residual = random_values(4, m * n);
        let epilogue = Epilogue {
            bias: Some(&bias),
            activation: Activation::Hardswish,
            residual: Some((&residual, n)),
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        for isa in Isa::all_supported() {
            let mut split = vec![0.0; m * n];
            let mut caller = vec![0.0; m * n];
            pool.install(|| {
                assert!(rows_per_task(m, 2 * k * n, 48) < m, "the case is split");
                gemm(isa, m, &a, k, &b, &mut split, n, &epilogue);
                gemm_on_caller(isa, m, &a, k, &b, &mut caller, n, &epilogue);
            });
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&split), bits(&caller), "{isa:?}");
        }
    }

    #[derive(Clone, Debug)]
    struct Case {
        m: usize,
        k: usize,
        n: usize,
        lda_extra: usize,
        ldc_extra: usize,
        with_bias: bool,
        activation: Activation,
        residual_stride_extra: Option<usize>,
        seed: u64,
    }

    fn check(case: &Case) {
        let Case {
            m,
            k,
            n,
            lda_extra,
            ldc_extra,
            with_bias,
            activation,
            residual_stride_extra,
            seed,
        } = *case;
        let (lda, ldc) = (k + lda_extra, n + ldc_extra);
        let a = random_values(seed, m * lda);
        let b_kn = random_values(seed ^ 1, k * n);
        let bias = with_bias.then(|| random_values(seed ^ 2, n));
        let ld_res = residual_stride_extra.map(|extra| n + extra);
        let residual = ld_res.map(|ld| random_values(seed ^ 3, m * ld));
        let epilogue = Epilogue {
            bias: bias.as_deref(),
            activation,
            residual: residual.as_deref().zip(ld_res),
        };
        let fill = -7.5f32;
        let mut expected = vec![fill; m * ldc];
        reference::gemm(m, k, n, &a, lda, &b_kn, &mut expected, ldc, &epilogue);
        let (abs_bias, abs_res) = (
            bias.as_deref().map(abs_all),
            residual.as_deref().map(abs_all),
        );
        let abs_epilogue = Epilogue {
            bias: abs_bias.as_deref(),
            activation: Activation::None,
            residual: abs_res.as_deref().zip(ld_res),
        };
        let mut magnitude = vec![0.0; m * ldc];
        reference::gemm(
            m,
            k,
            n,
            &abs_all(&a),
            lda,
            &abs_all(&b_kn),
            &mut magnitude,
            ldc,
            &abs_epilogue,
        );
        let packed = PackedB::pack(k, n, &b_kn);
        for isa in Isa::all_supported() {
            let mut c = vec![fill; m * ldc];
            gemm(isa, m, &a, lda, &packed, &mut c, ldc, &epilogue);
            assert_close(
                &c,
                &expected,
                &magnitude,
                &format!("{:?} on {}", case, isa.level()),
            );
        }
    }

    fn case_strategy(max_m: usize, max_k: usize, max_n: usize) -> impl Strategy<Value = Case> {
        (
            (
                odd_size(max_m),
                prop_oneof![Just(0usize), odd_size(max_k)],
                odd_size(max_n),
            ),
            (0usize..3, 0usize..3, any::<bool>()),
            (any_activation(), prop::option::of(0usize..3), any::<u64>()),
        )
            .prop_map(
                |((m, k, n), (lda_extra, ldc_extra, with_bias), (activation, res, seed))| Case {
                    m,
                    k,
                    n,
                    lda_extra,
                    ldc_extra,
                    with_bias,
                    activation,
                    residual_stride_extra: res,
                    seed,
                },
            )
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]
        #[test]
        fn fast_paths_match_reference(case in case_strategy(130, 100, 130)) {
            check(&case);
        }
    }

    #[test]
    fn large_parallel_problem_matches_reference() {
        // Big enough to split into rayon tasks; awkward n and m tails.
        check(&Case {
            m: 1001,
            k: 72,
            n: 88,
            lda_extra: 1,
            ldc_extra: 2,
            with_bias: true,
            activation: Activation::Hardswish,
            residual_stride_extra: Some(0),
            seed: 11,
        });
    }

    /// Widths 8 past a multiple of 16, whose last 24 columns are one AVX2 tile of 3 × 24
    /// (the property test's widths are odd): every row tail of that tile, short and long
    /// reductions (the banded and the plain path), every activation, with a residual.
    #[test]
    fn widths_eight_past_a_panel_match_reference() {
        let activations = [
            Activation::None,
            Activation::Relu,
            Activation::Hardswish,
            Activation::Hardsigmoid,
            Activation::Sigmoid,
            Activation::LeakyRelu(0.1),
        ];
        let mut seed = 500;
        for n in [24, 40, 56, 72, 120, 200] {
            for m in [1, 2, 3, 4, 5, 7, 26, 31] {
                for k in [1, 24, 72] {
                    seed += 1;
                    check(&Case {
                        m,
                        k,
                        n,
                        lda_extra: (seed % 2) as usize,
                        ldc_extra: (seed % 3) as usize,
                        with_bias: seed % 4 != 0,
                        activation: activations[seed as usize % activations.len()],
                        residual_stride_extra: (seed % 5 != 0).then_some(1),
                        seed,
                    });
                }
            }
        }
    }

    #[test]
    fn network_shapes_match_reference() {
        for &(k, n) in &[
            (16, 64),
            (16, 16),
            (64, 24),
            (72, 40),
            (40, 120),
            (120, 40),
            (80, 200),
            (960, 160),
        ] {
            check(&Case {
                m: 97,
                k,
                n,
                lda_extra: 0,
                ldc_extra: 0,
                with_bias: true,
                activation: Activation::Relu,
                residual_stride_extra: None,
                seed: (k * 1000 + n) as u64,
            });
        }
    }

    #[test]
    fn from_conv1x1_is_the_transpose() {
        let (n, k) = (5, 3);
        let w_oi = random_values(5, n * k);
        let packed = PackedB::from_conv1x1(n, k, &w_oi);
        for p in 0..k {
            for j in 0..n {
                assert_eq!(packed.get(p, j), w_oi[j * k + p]);
            }
        }
    }

    #[test]
    fn assign_scaled_rows_scales_each_input_channel() {
        let (k, n) = (7, 33);
        let b_kn = random_values(3, k * n);
        let src = PackedB::pack(k, n, &b_kn);
        let scale = random_values(4, k);
        let mut dst = PackedB::pack(k, n, &vec![0.0; k * n]);
        dst.assign_scaled_rows(&src, &scale);
        for p in 0..k {
            for j in 0..n {
                assert_eq!(dst.get(p, j), b_kn[p * n + j] * scale[p]);
            }
        }
        assert_eq!(dst.rows[k * 2].0[1], 0.0, "padding columns stay zero");
    }

    #[test]
    fn leaves_values_outside_the_block_untouched() {
        let (m, k, n, ldc) = (5, 4, 3, 8);
        let a = random_values(1, m * k);
        let packed = PackedB::pack(k, n, &random_values(2, k * n));
        for isa in Isa::all_supported() {
            let mut c = vec![9.0; (m - 1) * ldc + n];
            gemm(isa, m, &a, k, &packed, &mut c, ldc, &Epilogue::default());
            for i in 0..m - 1 {
                assert!(c[i * ldc + n..(i + 1) * ldc].iter().all(|&v| v == 9.0));
            }
        }
    }

    #[test]
    #[should_panic(expected = "gemm: a has")]
    fn short_a_panics() {
        let packed = PackedB::pack(4, 4, &[0.0; 16]);
        let mut c = vec![0.0; 8];
        gemm(
            Isa::portable(),
            2,
            &[0.0; 7],
            4,
            &packed,
            &mut c,
            4,
            &Epilogue::default(),
        );
    }
}
