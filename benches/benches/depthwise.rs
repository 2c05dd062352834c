//! Depthwise convolution on LR-ASPP MobileNetV3-large's shapes (960×604 input) and the fused
//! upsample + argmax of the segmentation head, on 1 and 2 threads with `Isa::selected()`.
//!
//! Criterion reports bytes/s (input + output bytes per call). A short table printed at the end
//! gives GB/s and GFLOP/s (2·k² FLOPs per output value) from its own median timings.

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use semshare_service::engine::kernels::Activation;
use semshare_service::engine::kernels::depthwise::{
    DepthwiseParams, DepthwiseWeights, depthwise_conv,
};
use semshare_service::engine::kernels::resize::upsample_argmax;
use semshare_service::engine::{Isa, Shape};

struct DwCase {
    name: &'static str,
    input: Shape,
    params: DepthwiseParams,
    activation: Activation,
    se: bool,
}

fn dw(k: usize, s: usize, d: usize) -> DepthwiseParams {
    DepthwiseParams {
        kernel: k,
        stride: s,
        padding: d * (k - 1) / 2,
        dilation: d,
    }
}

fn cases() -> Vec<DwCase> {
    let case = |name, h, w, c, p, activation, se| DwCase {
        name,
        input: Shape::new(h, w, c),
        params: p,
        activation,
        se,
    };
    use Activation::{Hardswish as HS, Relu as RE};
    vec![
        case("3x3s1_302x480x16", 302, 480, 16, dw(3, 1, 1), RE, false),
        case("3x3s2_302x480x64", 302, 480, 64, dw(3, 2, 1), RE, false),
        case("3x3s1_151x240x72", 151, 240, 72, dw(3, 1, 1), RE, false),
        case("5x5s2_151x240x72_se", 151, 240, 72, dw(5, 2, 1), RE, true),
        case("5x5s1_76x120x120_se", 76, 120, 120, dw(5, 1, 1), RE, true),
        case("3x3s2_76x120x240", 76, 120, 240, dw(3, 2, 1), HS, false),
        case("3x3s1_38x60x200", 38, 60, 200, dw(3, 1, 1), HS, false),
        case("3x3s1_38x60x184", 38, 60, 184, dw(3, 1, 1), HS, false),
        case("3x3s1_38x60x480_se", 38, 60, 480, dw(3, 1, 1), HS, true),
        case("3x3s1_38x60x672_se", 38, 60, 672, dw(3, 1, 1), HS, true),
        case("5x5d2_38x60x672_se", 38, 60, 672, dw(5, 1, 2), HS, true),
        case("5x5d2_38x60x960_se", 38, 60, 960, dw(5, 1, 2), HS, true),
    ]
}

fn values(n: usize) -> Vec<f32> {
    (0..n)
        .map(|i| ((i * 7919 % 1000) as f32) / 500.0 - 1.0)
        .collect()
}

/// Everything one depthwise call needs, allocated once.
struct DwBuffers {
    input: Vec<f32>,
    weights: DepthwiseWeights,
    out: Vec<f32>,
    out_shape: Shape,
    sums: Vec<f32>,
}

impl DwBuffers {
    fn new(case: &DwCase) -> DwBuffers {
        let c = case.input.c;
        let k = case.params.kernel;
        let out_shape = case.params.output_shape(case.input).expect("valid case");
        DwBuffers {
            input: values(case.input.len()),
            weights: DepthwiseWeights::from_pytorch(c, k, &values(c * k * k), Some(&values(c))),
            out: vec![0.0; out_shape.len()],
            out_shape,
            sums: vec![0.0; c],
        }
    }

    fn run(&mut self, isa: Isa, case: &DwCase) {
        depthwise_conv(
            isa,
            black_box(&self.input),
            case.input,
            &self.weights,
            &case.params,
            &mut self.out,
            self.out_shape,
            case.activation,
            case.se.then_some(&mut self.sums[..]),
        );
    }

    fn bytes(&self) -> u64 {
        ((self.input.len() + self.out.len()) * 4) as u64
    }

    fn flops(&self, case: &DwCase) -> f64 {
        (self.out.len() * 2 * case.params.kernel * case.params.kernel) as f64
    }
}

struct ArgmaxCase {
    name: &'static str,
    input: Shape,
    out_h: usize,
    out_w: usize,
}

fn argmax_cases() -> [ArgmaxCase; 2] {
    [
        ArgmaxCase {
            name: "76x120x6_to_604x960",
            input: Shape::new(76, 120, 6),
            out_h: 604,
            out_w: 960,
        },
        ArgmaxCase {
            name: "151x240x6_to_1208x1920",
            input: Shape::new(151, 240, 6),
            out_h: 1208,
            out_w: 1920,
        },
    ]
}

fn pools() -> Vec<(usize, rayon::ThreadPool)> {
    [1, 2]
        .into_iter()
        .map(|t| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .expect("thread pool");
            (t, pool)
        })
        .collect()
}

/// Median seconds per call of `f` over `reps` calls (after a warm-up).
fn median_secs(mut f: impl FnMut(), reps: usize) -> f64 {
    f();
    let mut times: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[reps / 2]
}

fn benches(c: &mut Criterion) {
    let isa = Isa::selected();
    let pools = pools();

    let mut group = c.benchmark_group("depthwise");
    group
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_secs(1))
        .sample_size(20);
    for case in cases() {
        let mut bufs = DwBuffers::new(&case);
        group.throughput(Throughput::Bytes(bufs.bytes()));
        for (threads, pool) in &pools {
            let id = BenchmarkId::new(case.name, format!("{threads}t"));
            group.bench_function(id, |b| pool.install(|| b.iter(|| bufs.run(isa, &case))));
        }
    }
    group.finish();

    let mut group = c.benchmark_group("upsample_argmax");
    group
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_secs(1))
        .sample_size(20);
    for case in argmax_cases() {
        let logits = values(case.input.len());
        let mut labels = vec![0u8; case.out_h * case.out_w];
        group.throughput(Throughput::Bytes((logits.len() * 4 + labels.len()) as u64));
        for (threads, pool) in &pools {
            let id = BenchmarkId::new(case.name, format!("{threads}t"));
            group.bench_function(id, |b| {
                pool.install(|| {
                    b.iter(|| {
                        upsample_argmax(
                            isa,
                            black_box(&logits),
                            case.input,
                            case.out_h,
                            case.out_w,
                            false,
                            &mut labels,
                            case.out_w,
                        )
                    })
                })
            });
        }
    }
    group.finish();

    summary(isa, &pools);
}

/// GB/s and GFLOP/s table (own timing, median of `DW_REPS` calls, default 30), over the cases
/// whose name contains `DW_FILTER` (all when unset) and, if set, only `DW_THREADS` threads.
fn summary(isa: Isa, pools: &[(usize, rayon::ThreadPool)]) {
    let filter = std::env::var("DW_FILTER").unwrap_or_default();
    let reps: usize = std::env::var("DW_REPS")
        .ok()
        .and_then(|r| r.parse().ok())
        .unwrap_or(30);
    let only_threads: Option<usize> = std::env::var("DW_THREADS")
        .ok()
        .and_then(|t| t.parse().ok());
    let pools: Vec<_> = pools
        .iter()
        .filter(|(t, _)| only_threads.is_none_or(|o| o == *t))
        .collect();
    println!("\nsummary ({:?}), median of {reps} calls:", isa.level());
    println!(
        "{:<24} {:>7} {:>10} {:>8} {:>9}",
        "depthwise", "threads", "ms", "GB/s", "GFLOP/s"
    );
    for case in cases().into_iter().filter(|c| c.name.contains(&filter)) {
        let mut bufs = DwBuffers::new(&case);
        for (threads, pool) in &pools {
            let t = pool.install(|| median_secs(|| bufs.run(isa, &case), reps));
            println!(
                "{:<24} {:>7} {:>10.3} {:>8.1} {:>9.1}",
                case.name,
                threads,
                t * 1e3,
                bufs.bytes() as f64 / t / 1e9,
                bufs.flops(&case) / t / 1e9
            );
        }
    }
    println!(
        "{:<24} {:>7} {:>10} {:>8} {:>9}",
        "upsample_argmax", "threads", "ms", "GB/s", "Gpix/s"
    );
    for case in argmax_cases()
        .into_iter()
        .filter(|c| c.name.contains(&filter))
    {
        let logits = values(case.input.len());
        let mut labels = vec![0u8; case.out_h * case.out_w];
        for (threads, pool) in &pools {
            let t = pool.install(|| {
                median_secs(
                    || {
                        upsample_argmax(
                            isa,
                            black_box(&logits),
                            case.input,
                            case.out_h,
                            case.out_w,
                            false,
                            &mut labels,
                            case.out_w,
                        )
                    },
                    reps,
                )
            });
            println!(
                "{:<24} {:>7} {:>10.3} {:>8.1} {:>9.2}",
                case.name,
                threads,
                t * 1e3,
                (logits.len() * 4 + labels.len()) as f64 / t / 1e9,
                labels.len() as f64 / t / 1e9
            );
        }
    }
}

criterion_group!(group, benches);
criterion_main!(group);
