//! `semshare record` and `semshare publish --mcap` as real processes: a drive from
//! `semshare publish --sim` recorded off a daemon, read back by the Python MCAP readers (PyPI
//! `mcap` + `mcap-protobuf-support`), and replayed into a second daemon, whose labels equal the
//! first one's byte for byte.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use semshare_system_tests::{
    CAM60, CAM120, Daemon, DaemonConfig, Process, ShmPrefix, scratch, semshare_bin, start_planner,
    wait_for_pair,
};

/// Frame pairs of the drive.
const PAIRS: u64 = 6;

/// The interpreter with the client's requirements (`$SEMSHARE_PYTHON`, else `python3`).
fn python() -> Command {
    let interpreter = std::env::var("SEMSHARE_PYTHON").unwrap_or_else(|_| "python3".to_owned());
    let probe = Command::new(&interpreter)
        .args(["-c", "import mcap, mcap_protobuf"])
        .output()
        .unwrap_or_else(|err| panic!("cannot run {interpreter}: {err}"));
    assert!(
        probe.status.success(),
        "{interpreter} cannot import mcap and mcap_protobuf; run `{interpreter} -m pip install -r \
         client/python/requirements.txt`:\n{}",
        String::from_utf8_lossy(&probe.stderr)
    );
    Command::new(interpreter)
}

/// What `tests/python/read_mcap.py` says about `path`.
fn read_mcap(path: &Path) -> serde_json::Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/read_mcap.py");
    let output = python().arg(script).arg(path).output().unwrap();
    assert!(
        output.status.success(),
        "read_mcap.py {} failed:\n{}",
        path.display(),
        String::from_utf8_lossy(&output.stderr)
    );
    serde_json::from_slice(&output.stdout).unwrap()
}

/// Per camera, sequence → FNV-1a of the recorded class indices, from read_mcap.py's output.
fn recorded_labels(recording: &serde_json::Value) -> [BTreeMap<u64, String>; 2] {
    ["cam120", "cam60"].map(|camera| {
        let headers = recording["topics"][format!("/{camera}/labels/header")]
            .as_array()
            .unwrap_or_else(|| panic!("no {camera} label headers"));
        let maps = recording["topics"][format!("/{camera}/labels")]
            .as_array()
            .unwrap();
        assert_eq!(headers.len(), maps.len());
        headers
            .iter()
            .zip(maps)
            .map(|(header, map)| {
                assert_eq!(map["encoding"], "mono8");
                assert_eq!(map["frame_id"], camera);
                (
                    header["json"]["sequence"].as_u64().unwrap(),
                    map["fnv1a"].as_str().unwrap().to_owned(),
                )
            })
            .collect()
    })
}

/// `semshare SUBCOMMAND --prefix P --rig R`, to which the caller adds the rest.
fn semshare(subcommand: &str, prefix: &ShmPrefix, rig: &str) -> Command {
    let mut command = Command::new(semshare_bin());
    command.args([subcommand, "--prefix", prefix.as_str(), "--rig", rig]);
    command
}

fn record(prefix: &ShmPrefix, rig: &str, out: &Path, extra: &[&str]) -> Process {
    let mut command = semshare("record", prefix, rig);
    command.arg("--out").arg(out).args(extra);
    let recorder = Process::spawn("record", command);
    recorder.wait_for_log("recording the ");
    recorder
}

/// The planner's label hashes per camera of the pairs it reported up to the last one,
/// `PAIRS`. A planner is a latest-wins subscriber: under load it may miss a pair the daemon
/// served (the recorder, which polls every 2 ms, has them all), so the comparisons below take
/// the pairs it got, which must include the last.
fn planner_labels(planner: &Process) -> [BTreeMap<u64, String>; 2] {
    let mut labels: [BTreeMap<u64, String>; 2] = Default::default();
    loop {
        let pair = wait_for_pair(planner, |pair| pair.sequence <= PAIRS);
        labels[0].insert(pair.sequence, pair.cam120);
        labels[1].insert(pair.sequence, pair.cam60);
        if pair.sequence == PAIRS {
            return labels;
        }
    }
}

/// Asserts that every map `planner` got is the recording's map of that pair.
fn assert_subset(
    planner: &[BTreeMap<u64, String>; 2],
    recorded: &[BTreeMap<u64, String>; 2],
    what: &str,
) {
    for camera in 0..2 {
        for (sequence, hash) in &planner[camera] {
            assert_eq!(
                recorded[camera].get(sequence),
                Some(hash),
                "{what}: camera {camera}, pair {sequence}"
            );
        }
    }
}

#[test]
fn a_recorded_drive_reads_back_in_python_and_replays_to_the_same_labels() {
    let dir = scratch("record");
    let drive = dir.join("drive.mcap");
    let rig = "rec";

    // Record a simulated drive off the first daemon.
    let prefix = ShmPrefix::new("rec_a");
    let daemon = Daemon::start(&prefix, &DaemonConfig::new(rig));
    let planner = start_planner(&prefix, rig);
    let count = PAIRS.to_string();
    let mut recorder = record(&prefix, rig, &drive, &["--count", &count]);
    let mut command = semshare("publish", &prefix, rig);
    command
        .arg("--sim")
        .args(["--sim-size", &format!("{}x{}", CAM120.0, CAM120.1)])
        .args(["--sim-size60", &format!("{}x{}", CAM60.0, CAM60.1)])
        .args(["--sim-frames", &count, "--count", &count, "--rate", "5"]);
    let mut publisher = Process::spawn("publish", command);
    let served = planner_labels(&planner);
    assert!(publisher.wait_exit().success(), "semshare publish failed");
    let status = recorder.wait_exit();
    assert_eq!(status.code(), Some(0), "record --count ends by itself, 0");
    drop(daemon);

    let recording = read_mcap(&drive);
    for topic in [
        "/frames/header",
        "/cam120/image",
        "/cam60/image",
        "/cam120/labels",
        "/cam120/labels/color",
        "/cam120/labels/header",
        "/cam60/labels",
        "/cam60/labels/color",
        "/cam60/labels/header",
    ] {
        let messages = recording["topics"][topic]
            .as_array()
            .unwrap_or_else(|| panic!("no {topic} in the recording"));
        assert_eq!(messages.len() as u64, PAIRS, "{topic}");
    }
    assert_eq!(recording["message_count"], 9 * PAIRS);
    assert_eq!(recording["metadata"]["semshare"]["rig"], rig);
    assert_eq!(
        recording["channels"]["/cam60/labels"]["schema"],
        "foxglove.RawImage"
    );
    let labels_meta = &recording["channels"]["/cam120/labels"]["metadata"];
    assert_eq!(labels_meta["mode"], "baseline");
    assert!(
        labels_meta["class_table"]
            .as_str()
            .unwrap()
            .contains("\"road\"")
    );
    for (camera, (width, height)) in [("cam120", CAM120), ("cam60", CAM60)] {
        for (index, image) in recording["topics"][format!("/{camera}/image")]
            .as_array()
            .unwrap()
            .iter()
            .enumerate()
        {
            assert_eq!(image["encoding"], "rgb8");
            assert_eq!(
                (image["width"].as_u64(), image["height"].as_u64()),
                (Some(width.into()), Some(height.into()))
            );
            assert_eq!(image["data_len"], width * height * 3);
            assert_eq!(image["sequence"], index as u64 + 1);
            // log_time is the capture time, also the RawImage's own timestamp.
            assert_eq!(image["log_time"], image["timestamp_ns"]);
        }
        let colors = recording["topics"][format!("/{camera}/labels/color")]
            .as_array()
            .unwrap();
        assert!(colors.iter().all(|c| c["encoding"] == "rgb8"));
    }
    let recorded = recorded_labels(&recording);
    assert_eq!(recorded[0].len() as u64, PAIRS);
    assert_subset(
        &served,
        &recorded,
        "the recorded label maps differ from what the planner received",
    );

    // Replay it into a second daemon, recording its labels until Ctrl-C.
    let prefix = ShmPrefix::new("rec_b");
    let mut daemon = Daemon::start(&prefix, &DaemonConfig::new(rig));
    let planner = start_planner(&prefix, rig);
    let replayed_drive = dir.join("replayed.mcap");
    let mut recorder = record(&prefix, rig, &replayed_drive, &["--labels"]);
    let mut command = semshare("publish", &prefix, rig);
    command.arg("--mcap").arg(&drive).args(["--rate", "5"]);
    let mut replay = Process::spawn("replay", command);
    let replayed = planner_labels(&planner);
    assert!(
        replay.wait_exit().success(),
        "semshare publish --mcap failed"
    );
    assert_eq!(
        replayed, served,
        "the replayed drive's labels differ from the recorded drive's"
    );
    // The recorder has the last maps once the planner has them (both take each as it comes).
    std::thread::sleep(std::time::Duration::from_millis(500));
    recorder.signal("INT");
    let status = recorder.wait_exit();
    assert_eq!(
        status.code(),
        Some(0),
        "record without a limit ends on SIGINT, 0"
    );
    let replayed_recording = read_mcap(&replayed_drive);
    assert!(replayed_recording["topics"]["/cam120/image"].is_null());
    assert_eq!(
        recorded_labels(&replayed_recording),
        recorded,
        "the labels recorded off the replay differ from the first recording's"
    );

    daemon.process.signal("TERM");
    assert_eq!(daemon.process.wait_exit().code(), Some(0));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn record_refuses_to_overwrite_and_replay_names_a_bad_file() {
    let dir = scratch("record_errors");
    let existing = dir.join("existing.mcap");
    std::fs::write(&existing, b"keep me").unwrap();
    let prefix = ShmPrefix::new("rec_err");
    let output = semshare("record", &prefix, "rec")
        .arg("--out")
        .arg(&existing)
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("exists; give --force"), "{stderr}");
    assert_eq!(std::fs::read(&existing).unwrap(), b"keep me");

    let output = semshare("publish", &prefix, "rec")
        .arg("--mcap")
        .arg(&existing)
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("not a readable MCAP file"), "{stderr}");

    let output = semshare("publish", &prefix, "rec")
        .args(["--pattern", "8x8", "--rate", "recorded", "--count", "1"])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("--rate recorded needs --mcap"), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}
