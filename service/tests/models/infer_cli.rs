//! `semshared infer` end to end: the files it writes, and its errors for bad input.

use std::path::{Path, PathBuf};
use std::process::Command;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lraspp")
}

fn scratch_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("semshare-infer-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn semshared() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_semshared"));
    cmd.env("RUST_LOG", "warn");
    cmd
}

/// The stdout and stderr of a run that must have succeeded (else its stderr is the failure).
fn succeeded(output: std::process::Output) -> (String, String) {
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    assert!(output.status.success(), "{stderr}");
    (String::from_utf8(output.stdout).unwrap(), stderr)
}

#[test]
fn writes_logits_labels_and_overlay_and_reports_the_median() {
    let dir = scratch_dir("ok");
    let output = semshared()
        .args(["infer", "--weights"])
        .arg(fixtures().join("weights.safetensors"))
        .arg("--image")
        .arg(fixtures().join("img_97x131.png"))
        .arg("--logits-out")
        .arg(dir.join("logits.safetensors"))
        .arg("--labels-out")
        .arg(dir.join("labels.png"))
        .arg("--overlay-out")
        .arg(dir.join("overlay.png"))
        .args(["--repeat", "3", "--threads", "1"])
        .output()
        .unwrap();
    let (stdout, _) = succeeded(output);
    let last = stdout.lines().last().unwrap();
    let median: f64 = last
        .strip_prefix("forward_ms_median=")
        .unwrap_or_else(|| panic!("last line is {last:?}"))
        .parse()
        .unwrap();
    assert!(median > 0.0);

    // The logits file holds exactly the fixture's logits (NCHW), within the parity tolerance.
    let written = std::fs::read(dir.join("logits.safetensors")).unwrap();
    let expected = std::fs::read(fixtures().join("expected_97x131.safetensors")).unwrap();
    let written = safetensors::SafeTensors::deserialize(&written).unwrap();
    let expected = safetensors::SafeTensors::deserialize(&expected).unwrap();
    let (w, e) = (
        written.tensor("logits").unwrap(),
        expected.tensor("logits").unwrap(),
    );
    assert_eq!(w.shape(), e.shape());
    assert_eq!(w.shape(), &[1, 6, 13, 17]);
    let floats = |b: &[u8]| -> Vec<f32> {
        b.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    };
    let max_abs = floats(w.data())
        .iter()
        .zip(floats(e.data()))
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(max_abs <= 1e-3, "max |Δlogit| {max_abs}");

    let labels = png::Decoder::new(std::io::BufReader::new(
        std::fs::File::open(dir.join("labels.png")).unwrap(),
    ))
    .read_info()
    .unwrap();
    assert_eq!((labels.info().width, labels.info().height), (131, 97));
    assert_eq!(labels.info().color_type, png::ColorType::Grayscale);
    let overlay = semshare_service::image::read_rgb_png(dir.join("overlay.png")).unwrap();
    assert_eq!((overlay.width, overlay.height), (131, 97));
    std::fs::remove_dir_all(&dir).unwrap();
}

fn infer_error(args: &[&std::ffi::OsStr]) -> String {
    let output = semshared().arg("infer").args(args).output().unwrap();
    assert!(!output.status.success(), "expected failure");
    String::from_utf8(output.stderr).unwrap()
}

#[test]
fn bad_inputs_are_errors_naming_what_is_wrong() {
    let dir = scratch_dir("bad");
    let weights = fixtures().join("weights.safetensors");
    let image = fixtures().join("img_33x17.png");

    let gray = dir.join("gray.png");
    semshare_service::image::write_label_png(&gray, &[1, 2, 3, 4], 2, 2).unwrap();
    let err = infer_error(&[
        "--weights".as_ref(),
        weights.as_ref(),
        "--image".as_ref(),
        gray.as_ref(),
    ]);
    assert!(
        err.contains("gray.png") && err.contains("expected 8-bit RGB or RGBA"),
        "{err}"
    );

    let missing = dir.join("nope.safetensors");
    let err = infer_error(&[
        "--weights".as_ref(),
        missing.as_ref(),
        "--image".as_ref(),
        image.as_ref(),
    ]);
    assert!(err.contains("nope.safetensors"), "{err}");

    let junk = dir.join("junk.safetensors");
    std::fs::write(&junk, b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}").unwrap();
    let err = infer_error(&[
        "--weights".as_ref(),
        junk.as_ref(),
        "--image".as_ref(),
        image.as_ref(),
    ]);
    assert!(
        err.contains("junk.safetensors") && err.contains("not a valid safetensors"),
        "{err}"
    );

    let err = infer_error(&[
        "--weights".as_ref(),
        weights.as_ref(),
        "--image".as_ref(),
        image.as_ref(),
        "--threads".as_ref(),
        "0".as_ref(),
    ]);
    assert!(err.contains("--threads"), "{err}");

    let output = semshared()
        .env("SEMSHARE_KERNELS", "sse9")
        .arg("infer")
        .arg("--weights")
        .arg(&weights)
        .arg("--image")
        .arg(&image)
        .output()
        .unwrap();
    let err = String::from_utf8(output.stderr).unwrap();
    assert!(
        !output.status.success() && err.contains("SEMSHARE_KERNELS=\"sse9\""),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn profile_prints_the_layer_spans_per_pass_before_the_median() {
    let weights = fixtures().join("weights.safetensors");
    let image = fixtures().join("img_97x131.png");
    let output = semshared()
        .args(["infer", "--weights"])
        .arg(&weights)
        .arg("--image")
        .arg(&image)
        .args(["--repeat", "3", "--threads", "2", "--profile"])
        .output()
        .unwrap();
    let (stdout, stderr) = succeeded(output);
    let lines: Vec<&str> = stdout.lines().collect();
    assert!(
        lines.last().unwrap().starts_with("forward_ms_median="),
        "{stdout}"
    );
    assert!(
        lines[0].starts_with("| span (3 passes) | median ms | share |"),
        "{stdout}"
    );
    // The network's root span is the whole pass, its blocks nested under it, each with a time.
    let row = |name: &str| {
        lines
            .iter()
            .find(|l| {
                l.trim_start_matches("| ")
                    .trim_start_matches('\u{a0}')
                    .starts_with(name)
            })
            .unwrap_or_else(|| panic!("no row {name:?} in\n{stdout}"))
    };
    let ms = |line: &str| -> f64 { line.split('|').nth(2).unwrap().trim().parse().unwrap() };
    let pass = row("the pass (its root spans)");
    assert!(pass.ends_with("| 100.0 % |"), "{stdout}");
    assert!(ms(pass) >= ms(row("mobilenet_v3_large ")), "{stdout}");
    assert!(
        row("features{index=14}").contains("\u{a0}\u{a0}features"),
        "{stdout}"
    );
    assert!(ms(row("features{index=14}")) > 0.0, "{stdout}");
    assert!(ms(row("lraspp_head")) > 0.0, "{stdout}");
    // RUST_LOG does not decide what is profiled, and the log stays as quiet as it says.
    assert!(!stderr.contains("close time.busy"), "{stderr}");

    let err = infer_error(&[
        "--weights".as_ref(),
        weights.as_ref(),
        "--image".as_ref(),
        image.as_ref(),
        "--profile".as_ref(),
    ]);
    assert!(
        err.contains("--profile") && err.contains("--repeat"),
        "{err}"
    );
}
