//! GEMM (1×1 conv), dense 3×3 conv and the camera stem (RGB8, BGR8, NV12), with 1 and 2 threads.
//!
//! Throughput is in FLOP (2 per multiply-add), so criterion's "elem/s" reads as FLOP/s.

use std::time::Duration;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use semshare_benches::values;
use semshare_service::engine::kernels::conv::{
    Conv2dParams, Conv2dWeights, conv2d, conv2d_scratch_len,
};
use semshare_service::engine::kernels::gemm::{Epilogue, PackedB, gemm};
use semshare_service::engine::kernels::stem::{
    InputNormalization, conv2d_from_image, conv2d_from_rgb8,
};
use semshare_service::engine::kernels::{Activation, AlignedBuf};
use semshare_service::engine::{CameraImage, Isa, PixelFormat, Shape};

const THREADS: [usize; 2] = [1, 2];

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("thread pool")
}

fn bench_gemm(c: &mut Criterion) {
    let isa = Isa::selected();
    let mut group = c.benchmark_group(format!("gemm_{}", isa.level()));
    group
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_millis(500))
        .sample_size(20);
    let shapes = [
        (36240, 72, 24),
        (36240, 24, 72),
        (144960, 16, 64),
        (2280, 960, 160),
        (2280, 160, 960),
        (9120, 40, 120),
    ];
    for (m, k, n) in shapes {
        // Cache-line aligned, as the network's planned buffers are.
        let a = AlignedBuf::from_slice(&values(m * k, 1));
        let b = PackedB::pack(k, n, &values(k * n, 2));
        let bias = values(n, 3);
        let mut out = AlignedBuf::zeros(m * n);
        let epilogue = Epilogue {
            bias: Some(&bias),
            activation: Activation::Hardswish,
            residual: None,
        };
        group.throughput(Throughput::Elements((2 * m * k * n) as u64));
        for threads in THREADS {
            let pool = pool(threads);
            let id = BenchmarkId::new(format!("m{m}_k{k}_n{n}"), format!("{threads}t"));
            group.bench_function(id, |bench| {
                pool.install(|| bench.iter(|| gemm(isa, m, &a, k, &b, &mut out, n, &epilogue)))
            });
        }
    }
    group.finish();
}

fn bench_conv(c: &mut Criterion) {
    let isa = Isa::selected();
    let mut group = c.benchmark_group(format!("conv_{}", isa.level()));
    group
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_millis(500))
        .sample_size(20);

    // PWC-Net-like 3×3 stride-1 conv, LeakyReLU(0.1).
    let in_shape = Shape::new(121, 192, 64);
    let params = Conv2dParams::square(3, 1, 1, 1);
    let out_shape = params.output_shape(in_shape, 64).expect("valid conv");
    let input = values(in_shape.len(), 4);
    let bias = values(64, 6);
    let weights =
        Conv2dWeights::from_pytorch(64, 64, &params, &values(64 * 64 * 9, 5), Some(&bias));
    let mut out = vec![0.0; out_shape.len()];
    let mut scratch = vec![0.0; conv2d_scratch_len(&params, in_shape, out_shape)];
    group.throughput(Throughput::Elements((2 * out_shape.len() * 64 * 9) as u64));
    for threads in THREADS {
        let pool = pool(threads);
        let id = BenchmarkId::new("3x3s1_121x192x64_to_64", format!("{threads}t"));
        group.bench_function(id, |bench| {
            pool.install(|| {
                bench.iter(|| {
                    conv2d(
                        isa,
                        &input,
                        in_shape,
                        &weights,
                        &params,
                        &mut out,
                        out_shape,
                        Activation::LeakyRelu(0.1),
                        &mut scratch,
                    )
                })
            })
        });
    }

    // MobileNetV3 stem from the camera image: 3×3 stride 2 pad 1, 3 → 16, hardswish.
    let (height, width) = (604, 960);
    let image: Vec<u8> = values(height * width * 3, 7)
        .iter()
        .map(|v| ((v + 0.5) * 255.0) as u8)
        .collect();
    let params = Conv2dParams::square(3, 2, 1, 1);
    let out_shape = params
        .output_shape(Shape::new(height, width, 3), 16)
        .expect("valid conv");
    let weights =
        Conv2dWeights::from_pytorch(16, 3, &params, &values(16 * 27, 8), Some(&values(16, 9)));
    let normalization = InputNormalization::imagenet();
    let mut out = vec![0.0; out_shape.len()];
    group.throughput(Throughput::Elements((2 * out_shape.len() * 27) as u64));
    for threads in THREADS {
        let pool = pool(threads);
        let id = BenchmarkId::new("rgb8_stem_604x960", format!("{threads}t"));
        group.bench_function(id, |bench| {
            pool.install(|| {
                bench.iter(|| {
                    conv2d_from_rgb8(
                        isa,
                        &image,
                        height,
                        width,
                        3 * width,
                        &normalization,
                        &weights,
                        &params,
                        &mut out,
                        out_shape,
                        Activation::Hardswish,
                    )
                })
            })
        });
    }
    // The same stem reading BGR8 and NV12 in place (same bytes, read as each format).
    for (format, name) in [
        (PixelFormat::Bgr8, "bgr8_stem_604x960"),
        (PixelFormat::Nv12, "nv12_stem_604x960"),
    ] {
        let view = CameraImage::packed(format, &image, width, height).expect("image fits");
        for threads in THREADS {
            let pool = pool(threads);
            let id = BenchmarkId::new(name, format!("{threads}t"));
            group.bench_function(id, |bench| {
                pool.install(|| {
                    bench.iter(|| {
                        conv2d_from_image(
                            isa,
                            &view,
                            &normalization,
                            &weights,
                            &params,
                            &mut out,
                            out_shape,
                            Activation::Hardswish,
                        )
                    })
                })
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench_gemm, bench_conv);
criterion_main!(benches);
