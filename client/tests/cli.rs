//! The `semshare` binary: argument errors, and `bench` end to end against a test echo.

use std::path::PathBuf;
use std::process::{Command, Output};

mod common;
use common::{Echo, isolated_prefix, remove_leftovers};

fn semshare(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_semshare"))
        .args(args)
        .output()
        .expect("semshare runs")
}

fn scratch_dir(test: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("semshare_cli_{test}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

fn write_png(path: &std::path::Path, color: png::ColorType, depth: png::BitDepth, data: &[u8]) {
    let file = std::fs::File::create(path).unwrap();
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), 2, 2);
    encoder.set_color(color);
    encoder.set_depth(depth);
    let mut writer = encoder.write_header().unwrap();
    writer.write_image_data(data).unwrap();
    writer.finish().unwrap();
}

#[test]
fn a_missing_image_folder_is_a_clear_error() {
    let prefix = isolated_prefix("cli_nodir");
    let output = semshare(&[
        "publish",
        "--prefix",
        &prefix,
        "--rig",
        "t",
        "--images",
        "/nonexistent/semshare",
        "--count",
        "1",
    ]);
    assert!(!output.status.success());
    assert!(
        stderr(&output).contains("is not a directory"),
        "{}",
        stderr(&output)
    );

    let empty = scratch_dir("empty");
    let output = semshare(&[
        "publish",
        "--prefix",
        &prefix,
        "--rig",
        "t",
        "--images",
        empty.to_str().unwrap(),
    ]);
    assert!(!output.status.success());
    assert!(
        stderr(&output).contains("no NNNN_120.png"),
        "{}",
        stderr(&output)
    );
    let _ = std::fs::remove_dir_all(empty);
    remove_leftovers(&prefix);
}

#[test]
fn bad_pngs_are_clear_errors() {
    let prefix = isolated_prefix("cli_badpng");
    let dir = scratch_dir("badpng");
    let folder = dir.to_str().unwrap();
    let publish = || {
        semshare(&[
            "publish", "--prefix", &prefix, "--rig", "t", "--images", folder, "--count", "1",
        ])
    };

    std::fs::write(dir.join("0001_120.png"), b"not a png").unwrap();
    write_png(
        &dir.join("0001_60.png"),
        png::ColorType::Rgb,
        png::BitDepth::Eight,
        &[0; 12],
    );
    let output = publish();
    assert!(!output.status.success());
    assert!(
        stderr(&output).contains("0001_120.png is not a readable PNG"),
        "{}",
        stderr(&output)
    );

    write_png(
        &dir.join("0001_120.png"),
        png::ColorType::Grayscale,
        png::BitDepth::Eight,
        &[0; 4],
    );
    let output = publish();
    assert!(
        stderr(&output).contains("only 8-bit RGB or RGBA"),
        "{}",
        stderr(&output)
    );

    write_png(
        &dir.join("0001_120.png"),
        png::ColorType::Rgb,
        png::BitDepth::Sixteen,
        &[0; 24],
    );
    let output = publish();
    assert!(
        stderr(&output).contains("only 8-bit RGB or RGBA"),
        "{}",
        stderr(&output)
    );

    std::fs::remove_file(dir.join("0001_60.png")).unwrap();
    write_png(
        &dir.join("0001_120.png"),
        png::ColorType::Rgba,
        png::BitDepth::Eight,
        &[0; 16],
    );
    let output = publish();
    assert!(
        stderr(&output).contains("has no partner"),
        "{}",
        stderr(&output)
    );

    let _ = std::fs::remove_dir_all(dir);
    remove_leftovers(&prefix);
}

#[test]
fn bad_arguments_are_refused() {
    for args in [
        &["publish", "--rig", "t", "--pattern", "64x0"][..],
        &["publish", "--rig", "t", "--pattern", "64x32", "--rate", "0"],
        &["publish", "--rig", "no/slash", "--pattern", "64x32"],
        &["publish", "--rig", "t"],
        &["bench", "--rig", "t"],
        &["watch", "--rig", "t", "--overlay-every", "3"],
    ] {
        let output = semshare(args);
        assert_eq!(
            output.status.code(),
            Some(2),
            "{args:?}: {}",
            stderr(&output)
        );
    }
}

#[test]
fn publish_runs_without_a_daemon() {
    let prefix = isolated_prefix("cli_publish");
    let dir = scratch_dir("goodpng");
    write_png(
        &dir.join("0001_120.png"),
        png::ColorType::Rgba,
        png::BitDepth::Eight,
        &[7; 16],
    );
    write_png(
        &dir.join("0001_60.png"),
        png::ColorType::Rgb,
        png::BitDepth::Eight,
        &[9; 12],
    );
    let output = semshare(&[
        "publish",
        "--prefix",
        &prefix,
        "--rig",
        "t",
        "--images",
        dir.to_str().unwrap(),
        "--rate",
        "200",
        "--count",
        "3",
    ]);
    assert!(output.status.success(), "{}", stderr(&output));
    assert!(
        stderr(&output).contains("sent 3 frame pairs"),
        "{}",
        stderr(&output)
    );
    let _ = std::fs::remove_dir_all(dir);
    remove_leftovers(&prefix);
}

#[test]
fn publish_sends_every_pixel_format_and_refuses_odd_nv12() {
    let prefix = isolated_prefix("cli_formats");
    let dir = scratch_dir("formats");
    write_png(
        &dir.join("0001_120.png"),
        png::ColorType::Rgb,
        png::BitDepth::Eight,
        &[10, 200, 30, 40, 50, 60, 70, 80, 90, 255, 0, 128],
    );
    write_png(
        &dir.join("0001_60.png"),
        png::ColorType::Rgb,
        png::BitDepth::Eight,
        &[9; 12],
    );
    let folder = dir.to_str().unwrap();
    for (format, fourcc) in [("rgb8", "RGB3"), ("bgr8", "BGR3"), ("nv12", "NV12")] {
        for source in [["--images", folder], ["--pattern", "32x16"]] {
            let output = semshare(&[
                "publish", "--prefix", &prefix, "--rig", "t", "--format", format, source[0],
                source[1], "--rate", "200", "--count", "2",
            ]);
            let text = stderr(&output);
            assert!(output.status.success(), "{format}: {text}");
            assert!(text.contains(&format!(" {fourcc} pairs")), "{text}");
            assert!(text.contains("sent 2 frame pairs"), "{text}");
        }
    }
    let output = semshare(&[
        "publish",
        "--prefix",
        &prefix,
        "--rig",
        "t",
        "--pattern",
        "33x16",
        "--format",
        "nv12",
        "--count",
        "1",
    ]);
    assert!(!output.status.success());
    assert!(
        stderr(&output).contains("NV12 needs even image sizes; 33x16 is odd"),
        "{}",
        stderr(&output)
    );
    let output = semshare(&[
        "publish",
        "--rig",
        "t",
        "--pattern",
        "32x16",
        "--format",
        "yuyv",
    ]);
    assert_eq!(output.status.code(), Some(2), "{}", stderr(&output));
    let _ = std::fs::remove_dir_all(dir);
    remove_leftovers(&prefix);
}

#[test]
fn bench_reports_latency_json_and_svg_against_an_echo() {
    let prefix = isolated_prefix("cli_bench");
    let dir = scratch_dir("bench");
    let (json, svg) = (dir.join("bench.json"), dir.join("bench.svg"));
    {
        let echo = Echo::new(&prefix, 32 * 16);
        let mut child = Command::new(env!("CARGO_BIN_EXE_semshare"))
            .args([
                "bench",
                "--prefix",
                &prefix,
                "--rig",
                "client-test",
                "--count",
                "20",
            ])
            .args(["--pattern", "32x16", "--json", json.to_str().unwrap()])
            .args(["--plot", svg.to_str().unwrap()])
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        echo.serve_until(|| child.try_wait().unwrap().is_some());
        let output = child.wait_with_output().unwrap();
        assert!(output.status.success());
        let text = String::from_utf8_lossy(&output.stdout);
        assert!(text.contains("capture→labels latency histogram"), "{text}");
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["frames_sent"], 20);
    assert_eq!(report["frames_received"], 20);
    assert_eq!(report["dropped"], 0);
    for key in ["latency_us", "ipc_in_us", "ipc_out_us"] {
        for field in ["p50", "p90", "p99", "max"] {
            assert!(report[key][field].as_f64().unwrap() >= 0.0, "{key}.{field}");
        }
    }
    assert!(
        report["latency_us"]["p50"].as_f64().unwrap()
            <= report["latency_us"]["max"].as_f64().unwrap()
    );
    assert!(report["throughput_fps"].as_f64().unwrap() > 0.0);
    for stage in [
        "ipc_in",
        "queue",
        "cam120_branch",
        "cam60_branch",
        "join",
        "labels_write",
        "ipc_out",
    ] {
        assert!(report["stages_ms"][stage].is_number(), "{stage}");
    }
    assert_eq!(report["mode"], "baseline");
    assert!(std::fs::read_to_string(&svg).unwrap().starts_with("<svg"));
    let _ = std::fs::remove_dir_all(dir);
    remove_leftovers(&prefix);
}

#[test]
fn bench_receives_every_pair_with_every_wait_strategy() {
    for strategy in ["block", "backoff", "spin", "predictive"] {
        // Paced at 50 Hz, the predictive wait learns the period (the echo keeps up with it on
        // a loaded machine: a frame is lost only if it stalls for 20 ms).
        for rate in [None, Some("50")] {
            let prefix = isolated_prefix(&format!("cli_wait_{strategy}"));
            let dir = scratch_dir(&format!("wait_{strategy}"));
            let json = dir.join("bench.json");
            {
                let echo = Echo::new(&prefix, 32 * 16);
                let mut command = Command::new(env!("CARGO_BIN_EXE_semshare"));
                command
                    .args(["bench", "--prefix", &prefix, "--rig", "client-test"])
                    .args(["--count", "30", "--pattern", "32x16", "--wait", strategy])
                    .args(["--json", json.to_str().unwrap()])
                    .stdout(std::process::Stdio::piped());
                if let Some(rate) = rate {
                    command.args(["--rate", rate]);
                }
                let mut child = command.spawn().unwrap();
                echo.serve_until(|| child.try_wait().unwrap().is_some());
                let output = child.wait_with_output().unwrap();
                assert!(output.status.success(), "{strategy} {rate:?}");
                let text = String::from_utf8_lossy(&output.stdout);
                assert!(
                    text.contains(&format!("µs per pair ({strategy} wait)")),
                    "{text}"
                );
            }
            let report: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
            assert_eq!(report["wait"], strategy);
            assert_eq!(
                report["frames_received"], 30,
                "{strategy} {rate:?}: {report}"
            );
            assert_eq!(report["dropped"], 0, "{strategy} {rate:?}");
            assert!(report["receive_cpu_us_per_pair"].as_f64().unwrap() > 0.0);
            assert_eq!(report["interrupted"], serde_json::Value::Null);
            let _ = std::fs::remove_dir_all(dir);
            remove_leftovers(&prefix);
        }
    }
}

#[test]
fn a_bad_wait_strategy_is_named_with_the_allowed_ones() {
    let output = semshare(&["watch", "--rig", "t", "--wait", "busy"]);
    assert_eq!(output.status.code(), Some(2));
    assert!(
        stderr(&output).contains(
            "unknown wait strategy \"busy\": expected one of block, backoff, spin, predictive"
        ),
        "{}",
        stderr(&output)
    );
}
