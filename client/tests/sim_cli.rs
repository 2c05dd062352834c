//! `semshare sim export` end to end, and `publish` sending what it wrote or rendered itself.

use std::process::{Command, Output};

mod common;
use common::{isolated_prefix, remove_leftovers};

fn semshare(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_semshare"))
        .args(args)
        .output()
        .expect("semshare runs")
}

fn assert_success(output: &Output) {
    assert!(
        output.status.success(),
        "semshare failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
}

#[test]
fn export_writes_a_folder_that_publish_sends() {
    let dir = std::env::temp_dir().join(format!("semshare_sim_cli_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = dir.to_str().unwrap();
    let output = semshare(&[
        "sim",
        "export",
        "--pairs",
        "2",
        "--seed",
        "3",
        "--size",
        "40x26",
        "--size60",
        "32x20",
        "--frames-per-scene",
        "2",
        "--out",
        out,
        "--threads",
        "1",
    ]);
    assert_success(&output);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("2/2 pairs"), "no progress: {stderr}");
    for name in [
        "0000_120.png",
        "0001_60.png",
        "0001_120_labels.png",
        "0000_flow_60_to_120.flo",
        "0000_map_120_to_60.flo",
        "0001_60_occlusion.png",
        "0001_120_depth.pfm",
        "manifest.json",
    ] {
        assert!(dir.join(name).is_file(), "{name} missing");
    }
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["samples"].as_array().unwrap().len(), 2);
    assert_eq!(manifest["intrinsics"]["cam120"]["width"], 40);

    // The same seed writes the same files.
    let again = dir.join("again");
    assert_success(&semshare(&[
        "sim",
        "export",
        "--pairs",
        "2",
        "--seed",
        "3",
        "--size",
        "40x26",
        "--size60",
        "32x20",
        "--frames-per-scene",
        "2",
        "--out",
        again.to_str().unwrap(),
    ]));
    for name in ["0001_120.png", "0001_flow_60_to_120.flo"] {
        assert_eq!(
            std::fs::read(dir.join(name)).unwrap(),
            std::fs::read(again.join(name)).unwrap()
        );
    }

    // `publish --images` reads the export (no daemon: the pairs reach no subscriber).
    let prefix = isolated_prefix("sim_images");
    let output = semshare(&[
        "publish", "--prefix", &prefix, "--rig", "sim-test", "--images", out, "--count", "2",
        "--rate", "100",
    ]);
    remove_leftovers(&prefix);
    assert_success(&output);
    assert!(String::from_utf8_lossy(&output.stderr).contains("sent 2 frame pairs"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn publish_sim_renders_and_sends_a_sequence() {
    let prefix = isolated_prefix("sim_live");
    let output = semshare(&[
        "publish",
        "--prefix",
        &prefix,
        "--rig",
        "sim-test",
        "--sim",
        "--seed",
        "5",
        "--sim-size",
        "32x20",
        "--sim-frames",
        "2",
        "--count",
        "3",
        "--rate",
        "100",
    ]);
    remove_leftovers(&prefix);
    assert_success(&output);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("rendered 2/2 frames"), "{stderr}");
    assert!(stderr.contains("32x20"), "{stderr}");
    assert!(stderr.contains("sent 3 frame pairs"), "{stderr}");
}
