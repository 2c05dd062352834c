//! The engine's 1×1-convolution GEMM against the `gemm` crate (the micro-kernels of faer and
//! candle) on the shapes of LR-ASPP MobileNetV3-large at 960×604, with 1 and 2 threads:
//!
//!     cargo bench -p semshare-benches --features gemm-crate --bench gemm_crate
//!
//! Both sides run in turns, round after round, and the table gives the median of the rounds.
//! The engine's time includes its fused epilogue (bias, hardswish); the `gemm` crate's is the
//! product alone (`C = A·B`), so the comparison favours the crate. Not part of CI: the `gemm`
//! crate is an optional dependency of this bench only.

use std::time::{Duration, Instant};

use semshare_benches::values;
use semshare_service::engine::Isa;
use semshare_service::engine::kernels::gemm::{Epilogue, PackedB, gemm};
use semshare_service::engine::kernels::{Activation, AlignedBuf};

/// `(m, k, n)`: rows (pixels), reduction (input channels), columns (output channels).
const SHAPES: [(usize, usize, usize); 7] = [
    (36240, 72, 24),
    (36240, 24, 72),
    (144960, 16, 64),
    (9120, 40, 120),
    (2280, 960, 160),
    (2280, 160, 960),
    (2280, 184, 80),
];
const ROUNDS: usize = 7;
/// Minimum time per side per round.
const ROUND_TIME: Duration = Duration::from_millis(300);

/// Median seconds per call of `f` over `ROUND_TIME`.
fn time_per_call(mut f: impl FnMut()) -> f64 {
    f();
    let mut samples = Vec::new();
    let start = Instant::now();
    while start.elapsed() < ROUND_TIME || samples.len() < 3 {
        let t = Instant::now();
        f();
        samples.push(t.elapsed().as_secs_f64());
    }
    median(&mut samples)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let isa = Isa::selected();
    println!("kernels={}, {ROUNDS} rounds, medians", isa.level());
    println!();
    println!(
        "| m × k × n | threads | semshare ms | semshare GFLOP/s | gemm crate ms | gemm crate GFLOP/s | semshare / gemm crate |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|");
    for (m, k, n) in SHAPES {
        // Cache-line aligned, as the network's planned buffers are (a `Vec<f32>` of this size
        // starts 16 bytes past a page, so every 64-byte row segment straddles two lines).
        let a = AlignedBuf::from_slice(&values(m * k, 1));
        let b_kn = AlignedBuf::from_slice(&values(k * n, 2));
        let b = PackedB::pack(k, n, &b_kn);
        let bias = values(n, 3);
        let epilogue = Epilogue {
            bias: Some(&bias),
            activation: Activation::Hardswish,
            residual: None,
        };
        let mut ours = AlignedBuf::zeros(m * n);
        let mut theirs = AlignedBuf::zeros(m * n);
        let flop = (2 * m * k * n) as f64;
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("thread pool");
            let parallelism = if threads == 1 {
                gemm::Parallelism::None
            } else {
                gemm::Parallelism::Rayon(threads)
            };
            let (mut t_ours, mut t_theirs) = (Vec::new(), Vec::new());
            pool.install(|| {
                for _ in 0..ROUNDS {
                    t_ours.push(time_per_call(|| {
                        gemm(isa, m, &a, k, &b, &mut ours, n, &epilogue)
                    }));
                    t_theirs.push(time_per_call(|| {
                        // SAFETY: row-major m×k, k×n and m×n buffers of exactly those sizes;
                        // the strides below describe them.
                        unsafe {
                            gemm::gemm(
                                m,
                                n,
                                k,
                                theirs.as_mut_ptr(),
                                1,
                                n as isize,
                                false,
                                a.as_ptr(),
                                1,
                                k as isize,
                                b_kn.as_ptr(),
                                1,
                                n as isize,
                                0.0,
                                1.0,
                                false,
                                false,
                                false,
                                parallelism,
                            )
                        }
                    }));
                }
            });
            // The same product (before the engine's epilogue) within rounding.
            let check = (0..n.min(64))
                .map(|j| {
                    let x = theirs[j] + bias[j];
                    let y = x * (x + 3.0).clamp(0.0, 6.0) / 6.0;
                    (y - ours[j]).abs()
                })
                .fold(0.0f32, f32::max);
            assert!(check < 1e-3, "results differ by {check}");
            let (o, t) = (median(&mut t_ours), median(&mut t_theirs));
            println!(
                "| {m} × {k} × {n} | {threads} | {:.3} | {:.1} | {:.3} | {:.1} | {:.2} |",
                o * 1e3,
                flop / o * 1e-9,
                t * 1e3,
                flop / t * 1e-9,
                o / t
            );
        }
    }
}
