//! PWC-Net: the whole forward pass of ptlflow's `pwcnet` (NVlabs PWC-Net-DC, fixture weights)
//! at the 384×242 input (network 384×256) and at 0.4 × the 1920×1208 camera (network
//! 768×512), the lite fixture network at the same sizes, and the cost-volume and warp kernels
//! at NVlabs' level-2 shape; 1 and 2 threads, `Isa::selected()`. Timing does not depend on
//! the weights' values. GFLOP per pass: `PwcNet::flops`.

use std::path::Path;
use std::time::Duration;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use semshare_service::engine::kernels::Activation;
use semshare_service::engine::kernels::correlation::{CostVolumeOut, cost_volume};
use semshare_service::engine::kernels::warp::backward_warp;
use semshare_service::engine::weights::WeightFile;
use semshare_service::engine::{Isa, Shape};
use semshare_service::model::pwcnet::{PwcNet, detect_config};

fn pattern(len: usize, seed: usize) -> Vec<f32> {
    (0..len)
        .map(|i| ((i * 7919 + seed * 104_729) % 1000) as f32 / 1000.0)
        .collect()
}

fn load(name: &str) -> PwcNet {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../service/tests/fixtures/pwcnet")
        .join(name);
    let file = WeightFile::open(&path).expect("fixture weights");
    let config = detect_config(&file).expect("a PWC-Net");
    PwcNet::from_file(&file, &config).expect("fixture model")
}

fn networks(c: &mut Criterion) {
    let isa = Isa::selected();
    let mut group = c.benchmark_group("pwcnet");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(8));
    for (label, weights) in [
        ("nvlabs", "pwcnet_ptlflow.safetensors"),
        ("lite_fixture", "lite_weights.safetensors"),
    ] {
        let model = load(weights);
        for (height, width) in [(256, 384), (512, 768)] {
            let image1 = pattern(height * width * 3, 1);
            let image2 = pattern(height * width * 3, 2);
            let mut ws = model.workspace(height, width);
            group.throughput(Throughput::Elements(model.flops(height, width)));
            for threads in [1, 2] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let id =
                    BenchmarkId::new(format!("{label}/{width}x{height}"), format!("{threads}t"));
                group.bench_function(id, |b| {
                    b.iter(|| pool.install(|| model.forward(isa, &image1, &image2, &mut ws).1))
                });
            }
        }
    }
    group.finish();
}

fn kernels(c: &mut Criterion) {
    let isa = Isa::selected();
    let mut group = c.benchmark_group("pwcnet_kernels");
    // NVlabs level 2 at a 768×512 network input: 128×192 pixels, 32 channels, and the dense
    // decoder buffer of 565 channels the cost volume writes into.
    let shape = Shape::new(128, 192, 32);
    let f1 = pattern(shape.len(), 3);
    let f2 = pattern(shape.len(), 4);
    let flow = pattern(shape.h * shape.w * 2, 5);
    let layout = CostVolumeOut {
        stride: 565,
        offset: 448,
    };
    let mut volume = vec![0.0; shape.h * shape.w * layout.stride];
    let mut warped = vec![0.0; shape.len()];
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        group.bench_function(
            BenchmarkId::new("cost_volume_128x192x32", format!("{threads}t")),
            |b| {
                b.iter(|| {
                    pool.install(|| {
                        let leaky = Activation::LeakyRelu(0.1);
                        cost_volume(isa, &f1, &f2, shape, 4, &mut volume, layout, leaky)
                    })
                })
            },
        );
        group.bench_function(
            BenchmarkId::new("warp_128x192x32", format!("{threads}t")),
            |b| b.iter(|| pool.install(|| backward_warp(isa, &f2, shape, &flow, 5.0, &mut warped))),
        );
    }
    group.finish();
}

criterion_group!(group, networks, kernels);
criterion_main!(group);
