//! The three feature fusion modules against PyTorch (`train/semshare_train/ffm.py`) on the
//! fixtures of `train/semshare_train/ffm_fixtures.py`, on every kernel path of this CPU.
//!
//! Tolerance: max |Δ| ≤ 1e-4 on logits of magnitude up to ~12 (f32, batch norm folded in f64).

use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors};
use semshare_service::engine::Isa;
use semshare_service::engine::weights::WeightFile;
use semshare_service::model::fusion::{FeatureFusion, FfmKind};

const CLASSES: usize = 6;
const OWN60: usize = 40;
const MAX_ABS: f32 = 1e-4;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/fusion")
}

fn read(bytes: &[u8], name: &str) -> (Vec<f32>, Vec<usize>) {
    let tensors = SafeTensors::deserialize(bytes).unwrap();
    let view = tensors
        .tensor(name)
        .unwrap_or_else(|_| panic!("fixture lacks `{name}`"));
    assert_eq!(view.dtype(), Dtype::F32, "{name}");
    let values = view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    (values, view.shape().to_vec())
}

#[test]
fn every_ffm_type_matches_pytorch_on_both_branches() {
    for kind in FfmKind::ALL {
        let file =
            WeightFile::open(fixtures().join(format!("weights_{kind}.safetensors"))).unwrap();
        let metadata = file.metadata();
        assert_eq!(metadata.get("ffm60").map(String::as_str), Some(kind.name()));
        let ffm60 = FeatureFusion::load(&file.root().pp("ffm60"), kind, OWN60, CLASSES).unwrap();
        let ffm120 =
            FeatureFusion::load(&file.root().pp("ffm120"), kind, CLASSES, CLASSES).unwrap();
        file.check_all_used().unwrap();
        let io = std::fs::read(fixtures().join(format!("io_{kind}.safetensors"))).unwrap();
        for isa in Isa::all_supported() {
            for (ffm, branch) in [(&ffm60, "60"), (&ffm120, "120")] {
                let (own, shape) = read(&io, &format!("own{branch}"));
                let (shared, _) = read(&io, &format!("shared{branch}"));
                let (expected, _) = read(&io, &format!("out{branch}"));
                let mut ws = ffm.workspace(shape[0], shape[1]);
                let mut out = vec![f32::NAN; expected.len()];
                ffm.forward(isa, &own, &shared, &mut ws, &mut out);
                let worst = out
                    .iter()
                    .zip(&expected)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0f32, f32::max);
                assert!(
                    worst <= MAX_ABS,
                    "{kind} ffm{branch} on {isa:?}: max |Δ| = {worst}"
                );
            }
        }
    }
}

#[test]
fn a_module_with_a_missing_or_misshaped_tensor_names_the_key() {
    let file = WeightFile::open(fixtures().join("weights_residual.safetensors")).unwrap();
    // Loading the residual weights as a bottleneck: its first key is missing.
    let err = FeatureFusion::load(
        &file.root().pp("ffm60"),
        FfmKind::Bottleneck,
        OWN60,
        CLASSES,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("ffm60.expand.0.weight"), "{err}");
    // The wrong own-channel count: conv1's input channels do not fit.
    let err = FeatureFusion::load(&file.root().pp("ffm60"), FfmKind::Residual, 24, CLASSES)
        .unwrap_err()
        .to_string();
    assert!(err.contains("ffm60.conv1.0.weight"), "{err}");
    assert!("tight".parse::<FfmKind>().is_err());
    assert_eq!("bottleneck".parse::<FfmKind>(), Ok(FfmKind::Bottleneck));
}
