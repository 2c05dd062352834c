//! `semshared infer --model pwcnet` end to end: the `.flo` it writes reproduces ptlflow's
//! `pwcnet` on the fixture pair (1e-2 px at the input resolution), and its errors.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::Command;

use safetensors::SafeTensors;
use semshare_service::flo::read_flo;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn scratch_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("semshare-flow-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn semshared() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_semshared"));
    cmd.env("RUST_LOG", "warn");
    cmd
}

/// The fixture's expected flow `[1, 2, h, w]` as interleaved `(u, v)` pixels.
fn expected_flow() -> (Vec<f32>, usize, usize) {
    let bytes = std::fs::read(fixtures().join("pwcnet/pwcnet_expected.safetensors")).unwrap();
    let tensors = SafeTensors::deserialize(&bytes).unwrap();
    let flow = tensors.tensor("flow").unwrap();
    let (h, w) = (flow.shape()[2], flow.shape()[3]);
    let planar: Vec<f32> = flow
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    let uv = (0..h * w)
        .flat_map(|p| [planar[p], planar[h * w + p]])
        .collect();
    (uv, h, w)
}

#[test]
fn writes_the_ptlflow_flow_as_flo() {
    let dir = scratch_dir("ok");
    let out = dir.join("flow.flo");
    let output = semshared()
        .args(["infer", "--model", "pwcnet", "--weights"])
        .arg(fixtures().join("pwcnet/pwcnet_ptlflow.safetensors"))
        .arg("--pair")
        .arg(fixtures().join("pwcnet/frame_a.png"))
        .arg(fixtures().join("pwcnet/frame_b.png"))
        .arg("--flow-out")
        .arg(&out)
        .args(["--repeat", "1", "--threads", "2"])
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let stdout = String::from_utf8(output.stdout).unwrap();
    assert!(
        stdout
            .lines()
            .last()
            .unwrap()
            .starts_with("forward_ms_median="),
        "{stdout}"
    );
    let field = read_flo(&out).unwrap();
    let (expected, h, w) = expected_flow();
    assert_eq!((field.height, field.width), (h, w));
    let max_abs = field
        .uv
        .iter()
        .zip(&expected)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(max_abs <= 1e-2, "max |Δflow| {max_abs} px");
    std::fs::remove_dir_all(&dir).unwrap();
}

fn infer_error(args: &[&OsStr]) -> String {
    let output = semshared().arg("infer").args(args).output().unwrap();
    assert!(!output.status.success(), "expected failure");
    String::from_utf8(output.stderr).unwrap()
}

#[test]
fn bad_flow_inputs_are_errors_naming_what_is_wrong() {
    let weights = fixtures().join("pwcnet/pwcnet_ptlflow.safetensors");
    let a = fixtures().join("pwcnet/frame_a.png");
    let other_size = fixtures().join("lraspp/img_97x131.png");
    let model: [&OsStr; 2] = ["--model".as_ref(), "pwcnet".as_ref()];

    let err = infer_error(&[model[0], model[1], "--weights".as_ref(), weights.as_ref()]);
    assert!(err.contains("--pair"), "{err}");

    let err = infer_error(&[
        model[0],
        model[1],
        "--weights".as_ref(),
        weights.as_ref(),
        "--pair".as_ref(),
        a.as_ref(),
        other_size.as_ref(),
    ]);
    assert!(
        err.contains("frame_a.png") && err.contains("img_97x131.png"),
        "{err}"
    );

    // Segmentation weights are not a PWC-Net.
    let seg = fixtures().join("lraspp/weights.safetensors");
    let err = infer_error(&[
        model[0],
        model[1],
        "--weights".as_ref(),
        seg.as_ref(),
        "--pair".as_ref(),
        a.as_ref(),
        a.as_ref(),
    ]);
    assert!(err.contains("conv1a.0.weight"), "{err}");

    // Flow flags are refused for the segmentation model and the other way round.
    let err = infer_error(&[
        "--weights".as_ref(),
        seg.as_ref(),
        "--image".as_ref(),
        a.as_ref(),
        "--flow-out".as_ref(),
        "x.flo".as_ref(),
    ]);
    assert!(err.contains("--flow-out"), "{err}");
}
