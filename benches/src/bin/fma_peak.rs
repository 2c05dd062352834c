//! The machine's fp32 multiply-add peak: what "share of the FMA peak" in `BENCHMARKS.md` and
//! in the peers table is a share of.
//!
//! `cargo run --release -p semshare-benches --bin fma-peak -- [--threads N] [--seconds S]`
//!
//! Each thread runs independent chains of vector FMAs on registers only (no memory traffic), as
//! many chains as the widest unit needs to hide the FMA latency (AVX-512: 16 zmm, AVX2: 12 ymm),
//! for about `S` seconds; the peak is the sum over the threads of `2 · lanes · FMAs / second`.
//! Prints one JSON line: `{"isa":"avx2","threads":2,"gflops":177.3,"per_thread":[88.6,88.7]}`.
//! The ISA is the widest this CPU has (`SEMSHARE_KERNELS=avx2` picks AVX2 on an AVX-512 CPU, as
//! the engine does).

use std::process::ExitCode;
use std::time::{Duration, Instant};

fn main() -> ExitCode {
    match run(std::env::args().skip(1)) {
        Ok(line) => {
            println!("{line}");
            ExitCode::SUCCESS
        }
        Err(message) => {
            eprintln!("fma-peak: {message}");
            ExitCode::from(2)
        }
    }
}

fn run(mut args: impl Iterator<Item = String>) -> Result<String, String> {
    let mut threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut seconds = 1.0f64;
    while let Some(arg) = args.next() {
        let mut value = |name: &str| args.next().ok_or_else(|| format!("{name} needs a value"));
        match arg.as_str() {
            "--threads" => {
                let v = value("--threads")?;
                threads = v
                    .parse()
                    .ok()
                    .filter(|&n: &usize| (1..=1024).contains(&n))
                    .ok_or_else(|| format!("--threads {v:?}: want a count from 1 to 1024"))?;
            }
            "--seconds" => {
                let v = value("--seconds")?;
                seconds = v
                    .parse()
                    .ok()
                    .filter(|s: &f64| s.is_finite() && (0.05..=600.0).contains(s))
                    .ok_or_else(|| format!("--seconds {v:?}: want 0.05 to 600"))?;
            }
            "-h" | "--help" => {
                return Err("usage: fma-peak [--threads N] [--seconds S]".to_owned());
            }
            other => return Err(format!("unknown argument {other:?} (see --help)")),
        }
    }
    let isa = Isa::detect();
    let deadline = Duration::from_secs_f64(seconds);
    let per_thread: Vec<f64> = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..threads)
            .map(|_| scope.spawn(move || thread_gflops(isa, deadline)))
            .collect();
        workers
            .into_iter()
            .map(|w| w.join().expect("an FMA loop does not panic"))
            .collect()
    });
    let total: f64 = per_thread.iter().sum();
    let list: Vec<String> = per_thread.iter().map(|g| format!("{g:.1}")).collect();
    Ok(format!(
        "{{\"isa\":\"{}\",\"threads\":{threads},\"gflops\":{total:.1},\"per_thread\":[{}]}}",
        isa.name(),
        list.join(",")
    ))
}

/// GFLOP/s of one thread: rounds of `ROUND` FMAs per chain until `deadline` has passed; the best
/// tenth of the rounds' rates (a tenant that takes the core for a moment does not count).
fn thread_gflops(isa: Isa, deadline: Duration) -> f64 {
    const ROUND: u64 = 1 << 20;
    let start = Instant::now();
    let mut rates = Vec::new();
    let mut sink = 0.0f32;
    while start.elapsed() < deadline || rates.len() < 10 {
        let t = Instant::now();
        let (flops, value) = isa.round(ROUND);
        let s = t.elapsed().as_secs_f64();
        sink += value;
        rates.push(flops as f64 / s / 1e9);
    }
    std::hint::black_box(sink);
    rates.sort_by(|a, b| b.total_cmp(a));
    rates[rates.len() / 10]
}

#[derive(Clone, Copy)]
enum Isa {
    #[cfg(target_arch = "x86_64")]
    Avx512,
    #[cfg(target_arch = "x86_64")]
    Avx2Fma,
    Portable,
}

impl Isa {
    fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            let forced = std::env::var("SEMSHARE_KERNELS").ok();
            if forced.as_deref() != Some("avx2")
                && forced.as_deref() != Some("portable")
                && is_x86_feature_detected!("avx512f")
            {
                return Isa::Avx512;
            }
            if forced.as_deref() != Some("portable")
                && is_x86_feature_detected!("avx2")
                && is_x86_feature_detected!("fma")
            {
                return Isa::Avx2Fma;
            }
        }
        Isa::Portable
    }

    fn name(self) -> &'static str {
        match self {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => "avx512",
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Fma => "avx2",
            Isa::Portable => "portable",
        }
    }

    /// `rounds` FMAs on every chain: (flops done, a value that depends on all of them).
    fn round(self, rounds: u64) -> (u64, f32) {
        match self {
            // SAFETY: detect() saw the features.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { x86::avx512(rounds) },
            // SAFETY: detect() saw the features.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Fma => unsafe { x86::avx2(rounds) },
            Isa::Portable => portable(rounds),
        }
    }
}

/// Scalar `mul_add` chains, vectorised as the compiler sees fit: a lower bound where no
/// intrinsics path exists (Arm today).
fn portable(rounds: u64) -> (u64, f32) {
    const CHAINS: usize = 32;
    let mut acc = [1.0f32; CHAINS];
    let (a, b) = (
        std::hint::black_box(0.999_999f32),
        std::hint::black_box(1e-7f32),
    );
    for _ in 0..rounds {
        for x in &mut acc {
            *x = x.mul_add(a, b);
        }
    }
    (2 * CHAINS as u64 * rounds, acc.iter().sum())
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use core::arch::x86_64::*;

    /// # Safety
    /// AVX2 and FMA must be available.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn avx2(rounds: u64) -> (u64, f32) {
        const CHAINS: usize = 12;
        let a = _mm256_set1_ps(std::hint::black_box(0.999_999));
        let b = _mm256_set1_ps(std::hint::black_box(1e-7));
        let mut acc = [_mm256_set1_ps(1.0); CHAINS];
        for _ in 0..rounds {
            for x in &mut acc {
                *x = _mm256_fmadd_ps(*x, a, b);
            }
        }
        let mut sum = _mm256_setzero_ps();
        for x in acc {
            sum = _mm256_add_ps(sum, x);
        }
        let mut lanes = [0.0f32; 8];
        // SAFETY: 8 writable floats.
        unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), sum) };
        (2 * 8 * CHAINS as u64 * rounds, lanes.iter().sum())
    }

    /// # Safety
    /// AVX-512F must be available.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn avx512(rounds: u64) -> (u64, f32) {
        const CHAINS: usize = 16;
        let a = _mm512_set1_ps(std::hint::black_box(0.999_999));
        let b = _mm512_set1_ps(std::hint::black_box(1e-7));
        let mut acc = [_mm512_set1_ps(1.0); CHAINS];
        for _ in 0..rounds {
            for x in &mut acc {
                *x = _mm512_fmadd_ps(*x, a, b);
            }
        }
        let mut sum = _mm512_setzero_ps();
        for x in acc {
            sum = _mm512_add_ps(sum, x);
        }
        (2 * 16 * CHAINS as u64 * rounds, _mm512_reduce_add_ps(sum))
    }
}
