//! PyTorch parity of the PWC-Net on fixtures made by `train/semshare_train/flow_fixtures.py`:
//! ptlflow 0.4.2's `pwcnet` (NVlabs PWC-Net-DC) with random f16 weights, and our own PyTorch
//! module in a lite configuration.
//!
//! Tolerances: the network's own output (flow at 1/4 in pixels of that level, i.e. ×20 of the
//! raw prediction) within 1e-3 px of PyTorch; the whole ptlflow pipeline (BGR flip, resize to
//! a multiple of 64 and back, flow rescaling) within 1e-2 px at the input resolution. The
//! kernels are pinned on small cases: cost volume within 1e-5, warp within 1e-6 (the warp is
//! bit-exact on AVX-512 PyTorch builds; the bound leaves room for other builds' rounding).

use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors};
use semshare_service::engine::kernels::Activation;
use semshare_service::engine::kernels::correlation::{CostVolumeOut, cost_volume};
use semshare_service::engine::kernels::warp::backward_warp;
use semshare_service::engine::weights::WeightFile;
use semshare_service::engine::{Isa, Shape, Tensor};
use semshare_service::image::read_rgb_png;
use semshare_service::model::pwcnet::{DIV_FLOW, PwcConfig, PwcNet};

const NETWORK_TOLERANCE_PX: f32 = 1e-3;
const PIPELINE_TOLERANCE_PX: f32 = 1e-2;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pwcnet")
}

/// Tensor `name` of a fixture file as f32 values and its shape.
fn read_tensor(file: &str, name: &str) -> (Vec<f32>, Vec<usize>) {
    let bytes = std::fs::read(fixtures().join(file)).expect("fixture file exists");
    let tensors = SafeTensors::deserialize(&bytes).expect("fixture is valid safetensors");
    let view = tensors
        .tensor(name)
        .unwrap_or_else(|_| panic!("{file} lacks tensor `{name}`"));
    assert_eq!(view.dtype(), Dtype::F32, "{file}: `{name}` is not f32");
    let values = view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    (values, view.shape().to_vec())
}

/// NCHW `[1, c, h, w]` tensor `name` as NHWC values and shape.
fn read_nhwc(file: &str, name: &str) -> (Vec<f32>, Shape) {
    let (values, shape) = read_tensor(file, name);
    assert_eq!(shape.len(), 4, "{name}: expected NCHW, got {shape:?}");
    let shape = Shape::new(shape[2], shape[3], shape[1]);
    let tensor = Tensor::from_nchw(shape, &values);
    (tensor.as_slice().to_vec(), shape)
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn load(weights: &str, config: &PwcConfig) -> PwcNet {
    let file = WeightFile::open(fixtures().join(weights)).expect("weights open");
    PwcNet::from_file(&file, config).expect("weights load")
}

fn lite_fixture_config() -> PwcConfig {
    PwcConfig {
        pyramid_channels: [8, 8, 16, 16, 24, 24],
        decoder_channels: [32, 32, 24, 16, 8],
        ..PwcConfig::lite()
    }
}

/// The network on the fixture's own inputs; returns max |Δ| in pixels at the output level.
fn network_error(isa: Isa, model: &PwcNet, expected_file: &str) -> f32 {
    let (in1, in_shape) = read_nhwc("pwcnet_expected.safetensors", "net_input1");
    let (in2, _) = read_nhwc("pwcnet_expected.safetensors", "net_input2");
    let (expected, expected_shape) = read_nhwc(expected_file, "net_flow");
    let mut ws = model.workspace(in_shape.h, in_shape.w);
    let (flow, shape) = model.forward(isa, &in1, &in2, &mut ws);
    assert_eq!(shape, expected_shape);
    max_abs_diff(flow, &expected) * DIV_FLOW
}

#[test]
fn ptlflow_pwcnet_network_output_matches() {
    let model = load("pwcnet_ptlflow.safetensors", &PwcConfig::nvlabs());
    for isa in Isa::all_supported() {
        let err = network_error(isa, &model, "pwcnet_expected.safetensors");
        println!(
            "nvlabs network on {}: max |Δflow| {err:.2e} px",
            isa.level()
        );
        assert!(
            err <= NETWORK_TOLERANCE_PX,
            "{}: network flow differs by {err} px",
            isa.level()
        );
    }
}

#[test]
fn lite_network_output_matches() {
    let model = load("lite_weights.safetensors", &lite_fixture_config());
    for isa in Isa::all_supported() {
        let err = network_error(isa, &model, "lite_expected.safetensors");
        println!("lite network on {}: max |Δflow| {err:.2e} px", isa.level());
        assert!(err <= NETWORK_TOLERANCE_PX, "{}: {err} px", isa.level());
    }
}

fn pipeline_error(isa: Isa, model: &PwcNet, expected_file: &str) -> f32 {
    let a = read_rgb_png(fixtures().join("frame_a.png")).expect("frame a");
    let b = read_rgb_png(fixtures().join("frame_b.png")).expect("frame b");
    let (expected, shape) = read_nhwc(expected_file, "flow");
    assert_eq!((shape.h, shape.w, shape.c), (a.height, a.width, 2));
    let mut ws = model.flow_workspace(a.height, a.width);
    let flow = model
        .flow_rgb8(isa, a.view().unwrap(), b.view().unwrap(), &mut ws)
        .expect("same-size images");
    max_abs_diff(flow, &expected)
}

#[test]
fn ptlflow_pwcnet_whole_pipeline_matches() {
    let model = load("pwcnet_ptlflow.safetensors", &PwcConfig::nvlabs());
    let isa = Isa::best();
    let err = pipeline_error(isa, &model, "pwcnet_expected.safetensors");
    println!("nvlabs pipeline: max |Δflow| {err:.2e} px at input resolution");
    assert!(err <= PIPELINE_TOLERANCE_PX, "{err} px");
}

#[test]
fn lite_whole_pipeline_matches() {
    let model = load("lite_weights.safetensors", &lite_fixture_config());
    let err = pipeline_error(Isa::best(), &model, "lite_expected.safetensors");
    println!("lite pipeline: max |Δflow| {err:.2e} px at input resolution");
    assert!(err <= PIPELINE_TOLERANCE_PX, "{err} px");
}

#[test]
fn cost_volume_matches_pytorch() {
    let (f1, shape) = read_nhwc("kernels.safetensors", "corr_f1");
    let (f2, _) = read_nhwc("kernels.safetensors", "corr_f2");
    let (expected, out_shape) = read_nhwc("kernels.safetensors", "corr_expected");
    assert_eq!(out_shape.c, 81);
    for isa in Isa::all_supported() {
        let mut out = vec![f32::NAN; out_shape.len()];
        let layout = CostVolumeOut {
            stride: 81,
            offset: 0,
        };
        let leaky = Activation::LeakyRelu(0.1);
        cost_volume(isa, &f1, &f2, shape, 4, &mut out, layout, leaky);
        let err = max_abs_diff(&out, &expected);
        assert!(err <= 1e-5, "{}: cost volume differs by {err}", isa.level());
    }
}

#[test]
fn warp_matches_pytorch() {
    let (input, shape) = read_nhwc("kernels.safetensors", "warp_input");
    let (flow, _) = read_nhwc("kernels.safetensors", "warp_flow");
    let (expected, _) = read_nhwc("kernels.safetensors", "warp_expected");
    for isa in Isa::all_supported() {
        let mut out = vec![f32::NAN; shape.len()];
        backward_warp(isa, &input, shape, &flow, 1.0, &mut out);
        let err = max_abs_diff(&out, &expected);
        let inexact = out
            .iter()
            .zip(&expected)
            .filter(|(a, b)| a.to_bits() != b.to_bits() && !(**a == 0.0 && **b == 0.0))
            .count();
        println!(
            "warp on {}: {inexact} values not bit-identical, max |Δ| {err:e}",
            isa.level()
        );
        assert!(err <= 1e-6, "{}: warp differs by {err}", isa.level());
    }
}

#[test]
fn extra_or_mismatched_weights_are_errors_naming_the_key() {
    let file = WeightFile::open(fixtures().join("pwcnet_ptlflow.safetensors")).unwrap();
    // Without the context network, the dc_conv tensors are left over.
    let no_context = PwcConfig {
        context: false,
        ..PwcConfig::nvlabs()
    };
    let err = PwcNet::from_file(&file, &no_context)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("unexpected") && err.contains("dc_conv1.0."),
        "{err}"
    );
    // Lite channel counts do not fit NVlabs' tensors.
    let file = WeightFile::open(fixtures().join("pwcnet_ptlflow.safetensors")).unwrap();
    let err = PwcNet::from_file(&file, &PwcConfig::lite())
        .unwrap_err()
        .to_string();
    assert!(err.contains("conv6aa.0.weight"), "{err}");
}

#[test]
fn flops_of_nvlabs_at_the_issue_size() {
    // Issue 4: NVlabs PWC-Net at 384×242 (network input 384×256) costs 36 GFLOP; PyTorch
    // forward hooks count 36.05 GFLOP in its convs and transposed convs at that size, the
    // cost volumes add ~0.1.
    let model = load("pwcnet_ptlflow.safetensors", &PwcConfig::nvlabs());
    let gflop = model.flops(256, 384) as f64 / 1e9;
    println!("nvlabs PWC-Net at 256×384: {gflop:.2} GFLOP");
    assert!((36.05..36.3).contains(&gflop), "{gflop} GFLOP");
}
