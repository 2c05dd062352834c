//! The Python client (`client/python`, iceoryx2 from PyPI) against the real daemon: a frame pair
//! published by `python -m semshare_client roundtrip` comes back as two label maps equal, byte
//! for byte, to `semshared infer` on the same images. Also runs the client's own unit tests
//! (its structures against `proto/README.md`).
//!
//! The interpreter is `$SEMSHARE_PYTHON`, else `python3`; it needs
//! `pip install -r client/python/requirements.txt`. Without the packages the tests fail.

use std::io::BufReader;
use std::path::{Path, PathBuf};
use std::process::Command;

use crate::serve_support::{DaemonProcess, python, run_with_patience};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lraspp")
}

fn scratch_dir(test: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("semshare_py_{test}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `semshared serve` on the shipped rig's sizes (two 960×604 cameras) under `rig` and `prefix`,
/// with the parity network.
fn start_daemon(prefix: &str, rig: &str) -> DaemonProcess {
    let text = format!(
        "[rig]\nname = \"{rig}\"\n[ipc]\nprefix = \"{prefix}\"\n[model]\nweights = {:?}\n",
        fixtures().join("weights.safetensors")
    );
    DaemonProcess::start_with_config(prefix, &text)
}

/// An 8-bit PNG's width, height, colour type and pixel bytes.
fn read_png(path: &Path) -> (u32, u32, png::ColorType, Vec<u8>) {
    let file = std::fs::File::open(path).unwrap_or_else(|err| panic!("{}: {err}", path.display()));
    let mut reader = png::Decoder::new(BufReader::new(file)).read_info().unwrap();
    let mut data = vec![0; reader.output_buffer_size().unwrap()];
    let frame = reader.next_frame(&mut data).unwrap();
    assert_eq!(frame.bit_depth, png::BitDepth::Eight, "{}", path.display());
    data.truncate(frame.buffer_size());
    (frame.width, frame.height, frame.color_type, data)
}

fn write_rgb_png(path: &Path, width: u32, height: u32, rgb: &[u8]) {
    let file = std::fs::File::create(path).unwrap();
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().unwrap();
    writer.write_image_data(rgb).unwrap();
    writer.finish().unwrap();
}

/// `semshared infer`'s label map of `image` (one engine thread, as the daemon's branches).
fn infer_labels(image: &Path, out: &Path) -> Vec<u8> {
    let mut command = Command::new(env!("CARGO_BIN_EXE_semshared"));
    command
        .args(["infer", "--threads", "1", "--weights"])
        .arg(fixtures().join("weights.safetensors"))
        .arg("--image")
        .arg(image)
        .arg("--labels-out")
        .arg(out)
        .env("RUST_LOG", "warn");
    let output = run_with_patience(command, "semshared infer");
    assert!(
        output.status.success(),
        "semshared infer failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let (width, height, color, labels) = read_png(out);
    assert_eq!(
        (width, height, color),
        (960, 604, png::ColorType::Grayscale)
    );
    labels
}

#[test]
fn python_client_round_trip_equals_semshared_infer() {
    let dir = scratch_dir("roundtrip");
    let cam120 = fixtures().join("img_604x960.png");
    // CAM-60 gets the mirrored image, so swapped cameras cannot pass.
    let (width, height, color, rgb) = read_png(&cam120);
    assert_eq!((width, height, color), (960, 604, png::ColorType::Rgb));
    let row_len = width as usize * 3;
    let mirrored: Vec<u8> = rgb
        .chunks_exact(row_len)
        .flat_map(|row| row.chunks_exact(3).rev().flatten().copied())
        .collect();
    let cam60 = dir.join("cam60_input.png");
    write_rgb_png(&cam60, width, height, &mirrored);
    let expected = [
        infer_labels(&cam120, &dir.join("infer_cam120.png")),
        infer_labels(&cam60, &dir.join("infer_cam60.png")),
    ];
    assert_ne!(
        expected[0], expected[1],
        "the mirrored image must label differently"
    );

    let prefix = format!("sspy_{}_", std::process::id());
    let rig = "py-roundtrip";
    let mut python = python();
    let mut daemon = start_daemon(&prefix, rig);
    let out = dir.join("out");
    python
        .args([
            "-m",
            "semshare_client",
            "roundtrip",
            "--prefix",
            &prefix,
            "--rig",
            rig,
        ])
        .arg("--cam120")
        .arg(&cam120)
        .arg("--cam60")
        .arg(&cam60)
        .arg("--out")
        .arg(&out)
        .args(["--timeout", "60"]);
    let output = run_with_patience(python, "the Python client");
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "the Python client failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    daemon.signal("TERM");
    assert!(daemon.wait().success(), "semshared did not exit cleanly");

    for (camera, expected) in ["cam120", "cam60"].into_iter().zip(expected) {
        assert!(
            stdout.contains(&format!("{camera}: pair 1 960x604")),
            "{stdout}"
        );
        let (width, height, color, labels) = read_png(&out.join(format!("{camera}.png")));
        assert_eq!(
            (width, height, color),
            (960, 604, png::ColorType::Grayscale)
        );
        assert!(
            labels == expected,
            "{camera}: the daemon's labels received in Python differ from semshared infer"
        );
    }
    let report = std::fs::read_to_string(out.join("roundtrip.json")).unwrap();
    assert!(report.contains("\"mode\": \"baseline\""), "{report}");
    // The v2 header's stage stamps reach Python at their offsets: both are there, and every
    // stage the client derives from them is non-negative (stamps in order).
    for key in ["branch_end_timestamp_ns", "join_end_timestamp_ns"] {
        assert_eq!(
            report.matches(&format!("\"{key}\": ")).count(),
            2,
            "{report}"
        );
    }
    for stage in ["branch_ns", "join_ns", "labels_write_ns", "queueing_ns"] {
        assert!(report.contains(&format!("\"{stage}\": ")), "{report}");
        assert!(
            !report.contains(&format!("\"{stage}\": -")),
            "{stage} is negative: {report}"
        );
    }
    assert!(
        !report.contains("\"branch_end_timestamp_ns\": 0,"),
        "{report}"
    );
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn python_client_unit_tests_pass() {
    let mut python = python();
    python.args([
        "-m",
        "unittest",
        "discover",
        "-s",
        "client/python/tests",
        "-v",
    ]);
    let output = run_with_patience(python, "the Python unit tests");
    let stderr = String::from_utf8_lossy(&output.stderr);
    eprintln!("{stderr}");
    assert!(
        output.status.success(),
        "Python unit tests failed:\n{stderr}"
    );
    assert!(stderr.contains("OK"), "{stderr}");
}
