//! A forward pass allocates nothing: every buffer is planned by `workspace()` and reused.
//! Checked with a counting global allocator over the whole process (engine threads included).

use std::path::Path;

use semshare_proto::PixelFormat;
use semshare_service::engine::weights::WeightFile;
use semshare_service::engine::{CameraImage, Isa, Rgb8Image};
use semshare_service::model::LrasppMobileNetV3;
use semshare_service::model::pwcnet::{PwcNet, detect_config};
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
        on_every_pool_and_isa(|pool, threads, isa| {
            let mut ws = model.workspace(height, width);
            let mut labels = vec![0u8; width * height];
            let what = format!("{}, {threads} thread(s), {}", view.format(), isa.level());
            assert_passes_allocate_nothing(&what, pool, || {
                model
                    .segment(isa, view, &mut ws, &mut labels, width)
                    .unwrap()
            });
        });
    }
    flow_allocates_nothing_after_planning();
}

/// PWC-Net's pass (its 3 × 3 convolutions by Winograd, each task on a planned scratch slot, and
/// the resizes around the network) allocates nothing either, on one and two threads. Run from
/// the test above: the counts are the whole process's, so no other test may run meanwhile (nor
/// finish: the harness allocates to report it).
fn flow_allocates_nothing_after_planning() {
    let weights = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/pwcnet/lite_weights.safetensors");
    let file = WeightFile::open(weights).unwrap();
    let net = PwcNet::from_file(&file, &detect_config(&file).unwrap()).unwrap();
    // Not a multiple of the network's stride: the input and output resizes run too.
    let (width, height) = (101, 70);
    let frame = |shift: usize| -> Vec<u8> {
        (0..height * width * 3)
            .map(|i| ((i / 3 % width + shift) * 5 + (i / 3 / width) * 3 + i % 3 * 40) as u8)
            .collect()
    };
    let (a, b) = (frame(0), frame(2));
    let a = Rgb8Image::packed(&a, width, height).unwrap();
    let b = Rgb8Image::packed(&b, width, height).unwrap();
    on_every_pool_and_isa(|pool, threads, isa| {
        let mut ws = net.flow_workspace(height, width);
        let what = format!("PWC-Net, {threads} thread(s), {}", isa.level());
        assert_passes_allocate_nothing(&what, pool, || {
            net.flow_rgb8(isa, a, b, &mut ws).map(|_| ()).unwrap()
        });
    });
}

/// Runs `check` with a pool of one and of two threads, on every ISA this CPU supports.
fn on_every_pool_and_isa(mut check: impl FnMut(&rayon::ThreadPool, usize, Isa)) {
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        for isa in Isa::all_supported() {
            check(&pool, threads, isa);
        }
    }
}

/// Runs `pass` once in `pool` (warm-up: the pool's workers create their thread-local state
/// here), then three times, and fails naming `what` if those three allocated anything.
fn assert_passes_allocate_nothing(
    what: &str,
    pool: &rayon::ThreadPool,
    mut pass: impl FnMut() + Send,
) {
    pool.install(&mut pass);
    let before = CountingAllocator::counts();
    for _ in 0..3 {
        pool.install(&mut pass);
    }
    let counted = CountingAllocator::counts() - before;
    let (count, bytes) = (counted.allocations, counted.bytes);
    assert_eq!(
        (count, bytes),
        (0, 0),
        "{what}: {count} allocation(s), {bytes} B in three passes"
    );
}
