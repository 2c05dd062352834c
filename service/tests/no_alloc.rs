//! A forward pass allocates nothing: every buffer is planned by `workspace()` and reused.
//! Checked with a counting global allocator over the whole process (engine threads included).

use std::path::Path;

use semshare_proto::PixelFormat;
use semshare_service::engine::weights::WeightFile;
use semshare_service::engine::{CameraImage, Isa, Rgb8Image};
use semshare_service::model::LrasppMobileNetV3;
use semshare_test_support::CountingAllocator;

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn forward_and_labels_allocate_nothing_after_planning() {
    let weights =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lraspp/weights.safetensors");
    let file = WeightFile::open(weights).unwrap();
    let model = LrasppMobileNetV3::from_file(&file).unwrap();
    // Every pixel format is converted while it is read: no pass allocates. At 416 × 320 the
    // early blocks run in row bands (their chunks' buffers are planned too).
    let (width, height) = (131, 97);
    let image: Vec<u8> = (0..width * height * 3)
        .map(|i| (i * 31 % 251) as u8)
        .collect();
    let (wide, tall) = (320, 416);
    let large: Vec<u8> = (0..wide * tall * 3).map(|i| (i * 31 % 251) as u8).collect();
    let views = [
        CameraImage::from(Rgb8Image::packed(&image, width, height).unwrap()),
        CameraImage::packed(PixelFormat::Bgr8, &image, width, height).unwrap(),
        CameraImage::packed(PixelFormat::Nv12, &image, width - 1, height - 1).unwrap(),
        CameraImage::packed(PixelFormat::Rgb8, &large, wide, tall).unwrap(),
    ];
    for view in views {
        let (width, height) = (view.width(), view.height());
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            for isa in Isa::all_supported() {
                let mut ws = model.workspace(height, width);
                let mut labels = vec![0u8; width * height];
                // Warm-up: thread-local state of the pool's workers is created here.
                pool.install(|| model.segment(isa, view, &mut ws, &mut labels, width))
                    .unwrap();
                let before = CountingAllocator::counts();
                for _ in 0..3 {
                    pool.install(|| model.segment(isa, view, &mut ws, &mut labels, width))
                        .unwrap();
                }
                let counted = CountingAllocator::counts() - before;
                let (count, bytes) = (counted.allocations, counted.bytes);
                assert_eq!(
                    (count, bytes),
                    (0, 0),
                    "{}, {threads} thread(s), {}: {count} allocation(s), {bytes} B in three passes",
                    view.format(),
                    isa.level()
                );
            }
        }
    }
}
