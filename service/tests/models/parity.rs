//! PyTorch parity of the LR-ASPP MobileNetV3-large on golden fixtures made by
//! `train/semshare_train/fixtures.py` (torchvision, random f16-representable weights with
//! randomised batch-norm statistics, f32 reference outputs).
//!
//! Tolerances: max |Δlogit| ≤ 1e-3 and relative L2 error ≤ 1e-5 on the head's logits; labels
//! identical except at pixels whose top-two margin in PyTorch's output is within twice the
//! largest logit error (near-exact ties, where either answer is right).

use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors};
use semshare_service::engine::weights::WeightFile;
use semshare_service::engine::{Isa, Shape, Tensor};
use semshare_service::image::read_rgb_png;
use semshare_service::model::LrasppMobileNetV3;

const MAX_ABS: f32 = 1e-3;
const MAX_REL_L2: f64 = 1e-5;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lraspp")
}

/// A tensor of a fixture file as f32 values (f32, f16 or u8 storage) and its shape.
fn read_tensor(bytes: &[u8], name: &str) -> (Vec<f32>, Vec<usize>) {
    let tensors = SafeTensors::deserialize(bytes).expect("fixture is valid safetensors");
    let view = tensors
        .tensor(name)
        .unwrap_or_else(|_| panic!("fixture lacks tensor `{name}`"));
    let data = view.data();
    let values = match view.dtype() {
        Dtype::F32 => data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect(),
        Dtype::F16 => data
            .chunks_exact(2)
            .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect(),
        Dtype::U8 => data.iter().map(|&b| b as f32).collect(),
        other => panic!("fixture tensor `{name}` has unexpected dtype {other:?}"),
    };
    (values, view.shape().to_vec())
}

/// NCHW `[1, c, h, w]` → NHWC tensor.
fn nchw_tensor(values: &[f32], shape: &[usize]) -> Tensor {
    assert_eq!(
        shape.len(),
        4,
        "expected an NCHW tensor, got shape {shape:?}"
    );
    Tensor::from_nchw(Shape::new(shape[2], shape[3], shape[1]), values)
}

struct Comparison {
    max_abs: f32,
    rel_l2: f64,
}

fn compare(actual: &[f32], expected: &[f32]) -> Comparison {
    assert_eq!(actual.len(), expected.len());
    let (mut diff2, mut ref2, mut max_abs) = (0.0f64, 0.0f64, 0.0f32);
    for (&a, &e) in actual.iter().zip(expected) {
        let d = a - e;
        max_abs = max_abs.max(d.abs());
        diff2 += (d as f64).powi(2);
        ref2 += (e as f64).powi(2);
    }
    Comparison {
        max_abs,
        rel_l2: (diff2 / ref2.max(f64::MIN_POSITIVE)).sqrt(),
    }
}

fn images() -> Vec<(String, PathBuf, PathBuf)> {
    let mut found: Vec<_> = std::fs::read_dir(fixtures())
        .expect("fixture directory exists")
        .filter_map(|entry| {
            let path = entry.ok()?.path();
            let stem = path.file_stem()?.to_str()?.to_string();
            (path.extension()? == "png" && stem.starts_with("img_")).then_some((stem, path))
        })
        .map(|(stem, png)| {
            let expected =
                fixtures().join(format!("expected_{}.safetensors", &stem["img_".len()..]));
            (stem, png, expected)
        })
        .collect();
    found.sort();
    assert!(
        found.len() >= 3,
        "expected at least three fixture images, found {found:?}"
    );
    found
}

fn run_parity(isa: Isa) {
    let file = WeightFile::open(fixtures().join("weights.safetensors")).unwrap();
    let model = LrasppMobileNetV3::from_file(&file).unwrap();
    assert_eq!(model.num_classes(), 6);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    for (name, png, expected_path) in images() {
        let image = read_rgb_png(&png).unwrap();
        let expected = std::fs::read(&expected_path)
            .unwrap_or_else(|e| panic!("{}: {e}", expected_path.display()));
        let mut ws = model.workspace(image.height, image.width);
        let mut labels = vec![0u8; image.width * image.height];
        pool.install(|| {
            model.segment(
                isa,
                image.view().unwrap(),
                &mut ws,
                &mut labels,
                image.width,
            )
        })
        .unwrap();

        let (logits, logits_shape) = ws.logits();
        let (exp_values, exp_shape) = read_tensor(&expected, "logits");
        let exp_logits = nchw_tensor(&exp_values, &exp_shape);
        assert_eq!(logits_shape, exp_logits.shape(), "{name}: logits shape");
        let cmp = compare(logits, exp_logits.as_slice());
        eprintln!(
            "{name} [{}]: logits max|Δ| = {:.3e}, rel L2 = {:.3e}",
            isa.level(),
            cmp.max_abs,
            cmp.rel_l2
        );
        assert!(
            cmp.max_abs <= MAX_ABS,
            "{name}: max |Δlogit| {} > {MAX_ABS}",
            cmp.max_abs
        );
        assert!(
            cmp.rel_l2 <= MAX_REL_L2,
            "{name}: relative L2 {} > {MAX_REL_L2}",
            cmp.rel_l2
        );

        let (exp_labels, label_shape) = read_tensor(&expected, "labels");
        let (margin, _) = read_tensor(&expected, "margin");
        assert_eq!(
            label_shape,
            vec![image.height, image.width],
            "{name}: labels shape"
        );
        let tie_margin = 2.0 * cmp.max_abs + 1e-6;
        let mut ties = 0;
        for (i, (&got, &want)) in labels.iter().zip(&exp_labels).enumerate() {
            if got as f32 != want {
                assert!(
                    margin[i] <= tie_margin,
                    "{name}: label differs at pixel ({}, {}): got {got}, PyTorch {want}, margin {}",
                    i % image.width,
                    i / image.width,
                    margin[i]
                );
                ties += 1;
            }
        }
        eprintln!("{name}: labels identical except {ties} near-tie pixel(s)");
    }
}

#[test]
fn logits_and_labels_match_pytorch_on_every_kernel_path() {
    for isa in Isa::all_supported() {
        run_parity(isa);
    }
}

#[test]
fn every_backbone_stage_matches_pytorch() {
    let features_path = fixtures().join("features_97x131.safetensors");
    let expected = std::fs::read(&features_path).unwrap();
    let file = WeightFile::open(fixtures().join("weights.safetensors")).unwrap();
    let model = LrasppMobileNetV3::from_file(&file).unwrap();
    let image = read_rgb_png(fixtures().join("img_97x131.png")).unwrap();
    let mut ws = model.workspace(image.height, image.width);
    model
        .forward(Isa::selected(), image.view().unwrap(), &mut ws)
        .unwrap();
    for index in 0..=16 {
        let (values, shape) = read_tensor(&expected, &format!("features.{index}"));
        let want = nchw_tensor(&values, &shape);
        let (got, got_shape) = ws.backbone().feature(index);
        assert_eq!(got_shape, want.shape(), "features.{index}: shape");
        let cmp = compare(got, want.as_slice());
        eprintln!(
            "features.{index}: max|Δ| = {:.3e}, rel L2 = {:.3e}",
            cmp.max_abs, cmp.rel_l2
        );
        assert!(
            cmp.rel_l2 <= MAX_REL_L2,
            "features.{index} diverges: rel L2 {} (max |Δ| {})",
            cmp.rel_l2,
            cmp.max_abs
        );
    }
}

#[test]
fn corrupt_or_mismatched_weight_files_are_errors_naming_the_problem() {
    let bytes = std::fs::read(fixtures().join("weights.safetensors")).unwrap();
    let truncated = WeightFile::from_bytes("cut.safetensors", bytes[..bytes.len() / 2].to_vec())
        .unwrap_err()
        .to_string();
    assert!(truncated.contains("cut.safetensors"), "{truncated}");

    let tensors = SafeTensors::deserialize(&bytes).unwrap();
    let all: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
        .iter()
        .map(|(name, view)| (name.to_string(), view))
        .collect();
    let load = |name: &str, entries: Vec<(String, safetensors::tensor::TensorView<'_>)>| {
        let file =
            WeightFile::from_bytes(name, safetensors::serialize(entries, None).unwrap()).unwrap();
        LrasppMobileNetV3::from_file(&file).unwrap_err().to_string()
    };

    let missing: Vec<_> = all
        .iter()
        .filter(|(name, _)| name != "backbone.5.block.2.fc1.bias")
        .cloned()
        .collect();
    let err = load("missing.safetensors", missing);
    assert!(
        err.contains("missing tensor `backbone.5.block.2.fc1.bias`"),
        "{err}"
    );

    let mut extra = all.clone();
    let bias = tensors.tensor("classifier.low_classifier.bias").unwrap();
    extra.push(("classifier.extra.bias".to_string(), bias));
    let err = load("extra.safetensors", extra);
    assert!(
        err.contains("unexpected") && err.contains("classifier.extra.bias"),
        "{err}"
    );

    // The 1280-channel head of the classification model instead of the 960 one.
    let wrong = vec![0u8; 2 * 1280 * 160];
    let mut misshaped = all.clone();
    for (name, view) in &mut misshaped {
        if name == "backbone.16.0.weight" {
            *view = safetensors::tensor::TensorView::new(Dtype::F16, vec![1280, 160, 1, 1], &wrong)
                .unwrap();
        }
    }
    let err = load("misshaped.safetensors", misshaped);
    assert!(
        err.contains("backbone.16.0.weight")
            && err.contains("[1280, 160, 1, 1]")
            && err.contains("[960, 160, 1, 1]"),
        "{err}"
    );
}
