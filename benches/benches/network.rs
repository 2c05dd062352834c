//! The whole LR-ASPP MobileNetV3-large forward pass (normalisation, network, fused
//! upsample + argmax into a label map) at 960×604 and 1920×1208, with 1 and 2 threads, on the
//! fixture's random weights (timing does not depend on the values).

use std::path::Path;
use std::time::Duration;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use semshare_service::engine::weights::WeightFile;
use semshare_service::engine::{Isa, Rgb8Image};
use semshare_service::model::LrasppMobileNetV3;

fn test_pattern(width: usize, height: usize) -> Vec<u8> {
    (0..height)
        .flat_map(|y| {
            (0..width).flat_map(move |x| [(x * 7 + y) as u8, (y * 3) as u8, (x ^ y) as u8])
        })
        .collect()
}

fn network(c: &mut Criterion) {
    let weights = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../service/tests/fixtures/lraspp/weights.safetensors");
    let file = WeightFile::open(&weights).expect("fixture weights");
    let model = LrasppMobileNetV3::from_file(&file).expect("fixture model");
    let isa = Isa::selected();
    let mut group = c.benchmark_group("lraspp_mobilenet_v3_large");
    group
        .sample_size(20)
        .measurement_time(Duration::from_secs(8));
    for (width, height) in [(960, 604), (1920, 1208)] {
        let image = test_pattern(width, height);
        let view = Rgb8Image::packed(&image, width, height).unwrap();
        let mut ws = model.workspace(height, width);
        let mut labels = vec![0u8; width * height];
        group.throughput(Throughput::Elements((width * height) as u64));
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let id = BenchmarkId::new(format!("{width}x{height}"), format!("{threads}t"));
            group.bench_function(id, |b| {
                b.iter(|| {
                    pool.install(|| {
                        model
                            .segment(isa, view, &mut ws, &mut labels, width)
                            .unwrap()
                    })
                })
            });
        }
    }
    group.finish();
}

criterion_group!(group, network);
criterion_main!(group);
