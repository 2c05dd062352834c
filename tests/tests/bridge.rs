//! `semshare-bridge` between two "hosts" (two iceoryx2 prefixes) over Zenoh on TCP loopback:
//! a planner on the second host receives the daemon's label maps byte-equal; a Python Zenoh
//! subscriber reads them straight from the keys; malformed samples are counted and dropped;
//! `kill -9` of either bridge leaves the daemon alone and maps flow again after a restart.

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use semshare_system_tests::{
    Daemon, DaemonConfig, Process, ReceivedPair, SensorOptions, ShmPrefix, free_port, semshare_bin,
    start_bridge, start_planner, start_sensor, wait_for_pair, wait_for_published,
};

/// The daemon's side: a daemon, a sensor and a planner on `prefix`, and a `bridge out`
/// listening on `port`.
struct HostA {
    daemon: Daemon,
    planner: Process,
    sensor: Process,
    out: Process,
}

fn host_a(prefix: &ShmPrefix, rig: &str, port: u16) -> HostA {
    let daemon = Daemon::start(prefix, &DaemonConfig::new(rig));
    let planner = start_planner(prefix, rig);
    let out = start_bridge(prefix, rig, "out", &["--listen", &endpoint(port)]);
    let sensor = start_sensor(prefix, rig, &SensorOptions::default());
    HostA {
        daemon,
        planner,
        sensor,
        out,
    }
}

fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// Collects what `planner` reports until a pair passes `until`; every pair by sequence.
fn collect_until(
    planner: &Process,
    seen: &mut HashMap<u64, ReceivedPair>,
    mut until: impl FnMut(&ReceivedPair) -> bool,
) -> ReceivedPair {
    wait_for_pair(planner, |pair| {
        seen.insert(pair.sequence, pair.clone());
        until(pair)
    })
}

/// Waits until `remote` has received `count` pairs and checks each against what the daemon's
/// planner on host A received for the same sequence: labels and headers byte-equal.
fn assert_remote_equals_local(a: &HostA, remote: &Process, count: usize) {
    let mut local = HashMap::new();
    let mut received = Vec::new();
    while received.len() < count {
        received.push(wait_for_pair(remote, |_| true));
    }
    let newest = received.iter().map(|p| p.sequence).max().unwrap();
    collect_until(&a.planner, &mut local, |pair| pair.sequence >= newest);
    let mut compared = 0;
    for pair in &received {
        // Latest wins on both sides: host A's planner may have missed a pair the bridge took.
        if let Some(same) = local.get(&pair.sequence) {
            assert_eq!(
                pair, same,
                "pair {} differs across the bridge",
                pair.sequence
            );
            compared += 1;
        }
    }
    assert!(
        compared >= count / 2,
        "only {compared} of {count} remote pairs were seen by the local planner too"
    );
}

#[test]
fn a_planner_on_the_second_host_receives_the_daemons_label_maps_byte_equal() {
    let (prefix_a, prefix_b) = (ShmPrefix::new("bridge_a"), ShmPrefix::new("bridge_b"));
    let (rig, port) = ("bridged", free_port());
    let a = host_a(&prefix_a, rig, port);
    let _in = start_bridge(&prefix_b, rig, "in", &["--connect", &endpoint(port)]);
    let remote = start_planner(&prefix_b, rig);
    assert_remote_equals_local(&a, &remote, 10);

    // The bridges' heartbeats are on each host's shared memory, with what they forwarded.
    let status = |prefix: &ShmPrefix| {
        let output = Command::new(semshare_bin())
            .args(["status", "--prefix", prefix.as_str(), "--rig", rig])
            .output()
            .expect("semshare runs");
        String::from_utf8_lossy(&output.stdout).into_owned()
    };
    let text = status(&prefix_a);
    assert!(text.contains("bridge out: up"), "{text}");
    let text = status(&prefix_b);
    assert!(text.contains("bridge in: up"), "{text}");
    assert!(text.contains("malformed 0"), "{text}");
    drop(a.out);
    assert!(
        a.daemon
            .process
            .drain()
            .iter()
            .all(|l| !l.text.contains("ERROR"))
    );
}

#[test]
fn kill_9_of_either_bridge_leaves_the_daemon_alone_and_maps_flow_again_after_a_restart() {
    let (prefix_a, prefix_b) = (
        ShmPrefix::new("bridge_kill_a"),
        ShmPrefix::new("bridge_kill_b"),
    );
    let (rig, port) = ("bridgekill", free_port());
    let mut a = host_a(&prefix_a, rig, port);
    let mut inbound = start_bridge(&prefix_b, rig, "in", &["--connect", &endpoint(port)]);
    let remote = start_planner(&prefix_b, rig);
    let first = wait_for_pair(&remote, |_| true);

    // The receiving bridge dies holding the labels services' one publisher slot on host B;
    // its successor reclaims it (dead nodes are removed at start).
    inbound.kill9();
    let _inbound = start_bridge(&prefix_b, rig, "in", &["--connect", &endpoint(port)]);
    let after_in = wait_for_pair(&remote, |pair| pair.sequence > first.sequence + 2);

    // The sending bridge dies; the daemon and its local planner go on; a new one listens on
    // the same port and the receiving bridge reconnects to it.
    a.out.kill9();
    let local = wait_for_pair(&a.planner, |pair| pair.sequence > after_in.sequence + 3);
    assert!(
        a.daemon.process.is_running(),
        "semshared died with the bridge"
    );
    let _out = start_bridge(&prefix_a, rig, "out", &["--listen", &endpoint(port)]);
    wait_for_pair(&remote, |pair| pair.sequence > local.sequence);
    assert_remote_equals_local(&a, &remote, 5);
}

/// The interpreter with the client's requirements (`$SEMSHARE_PYTHON`, else `python3`).
fn python() -> Command {
    let interpreter = std::env::var("SEMSHARE_PYTHON").unwrap_or_else(|_| "python3".to_owned());
    Command::new(interpreter)
}

fn zenoh_script() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("python/zenoh_labels.py")
}

#[test]
fn a_python_zenoh_subscriber_decodes_the_label_maps_from_the_keys() {
    let prefix = ShmPrefix::new("bridge_python");
    let (rig, port) = ("bridgepy", free_port());
    let a = host_a(&prefix, rig, port);
    let output = python()
        .arg(zenoh_script())
        .args([
            "read",
            "--connect",
            &endpoint(port),
            "--rig",
            rig,
            "--count",
            "6",
        ])
        .output()
        .expect("python3 runs");
    assert!(
        output.status.success(),
        "tests/python/zenoh_labels.py read failed (python3 -m pip install -r \
         client/python/requirements.txt installs eclipse-zenoh):\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let mut maps = Vec::new();
    for line in String::from_utf8_lossy(&output.stdout).lines() {
        let value: serde_json::Value = serde_json::from_str(line).expect("one JSON map per line");
        maps.push(value);
    }
    assert_eq!(maps.len(), 6, "{maps:?}");
    let newest = maps
        .iter()
        .filter_map(|m| m["sequence"].as_u64())
        .max()
        .unwrap();
    let mut local = HashMap::new();
    collect_until(&a.planner, &mut local, |pair| pair.sequence >= newest);
    let mut compared = 0;
    for map in &maps {
        let sequence = map["sequence"].as_u64().unwrap();
        let (camera, width, height) = match map["camera"].as_str().unwrap() {
            "cam120" => ("cam120", 64, 48),
            "cam60" => ("cam60", 48, 32),
            other => panic!("camera {other}"),
        };
        assert_eq!(
            (map["width"].as_u64(), map["height"].as_u64()),
            (Some(width), Some(height)),
            "{map}"
        );
        if let Some(pair) = local.get(&sequence) {
            let expected = if camera == "cam120" {
                &pair.cam120
            } else {
                &pair.cam60
            };
            assert_eq!(
                map["labels_fnv1a"].as_str(),
                Some(expected.as_str()),
                "{map}"
            );
            compared += 1;
        }
    }
    assert!(compared >= 3, "only {compared} maps compared");
}

#[test]
fn malformed_samples_from_the_network_are_counted_and_dropped_and_the_bridge_keeps_serving() {
    let (prefix_a, prefix_b) = (
        ShmPrefix::new("bridge_bad_a"),
        ShmPrefix::new("bridge_bad_b"),
    );
    let (rig, port) = ("bridgebad", free_port());
    let mut a = host_a(&prefix_a, rig, port);
    let inbound = start_bridge(&prefix_b, rig, "in", &["--connect", &endpoint(port)]);
    let remote = start_planner(&prefix_b, rig);
    let before = wait_for_pair(&remote, |_| true);

    // No label maps while the garbage arrives: each malformed sample is looked at, none is
    // replaced in the bridge's slot by a newer real map first (latest wins).
    let last = wait_for_published(&a.sensor, |_| true);
    a.sensor.kill9();
    a.daemon.process.wait_for_log("sensor silent");
    let output = python()
        .arg(zenoh_script())
        .args(["garbage", "--connect", &endpoint(port), "--rig", rig])
        .output()
        .expect("python3 runs");
    assert!(
        output.status.success(),
        "zenoh_labels.py garbage failed:\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let sent = String::from_utf8_lossy(&output.stdout).into_owned();
    let expected = [
        "shorter than its 96-byte header",
        "magic is 0xdeadbeef",
        "a cam60 label map arrived on the cam120 key",
        "payload has 11 B, width·height is 12 B",
        "has encoding \"text/plain\"",
    ];
    assert_eq!(sent.lines().count(), expected.len(), "{sent}");
    let refusals: Vec<String> = expected
        .iter()
        .map(|_| inbound.wait_for_log("dropped a malformed sample"))
        .collect();
    for needle in expected {
        assert!(
            refusals.iter().any(|line| line.contains(needle)),
            "no refusal says {needle:?}: {refusals:#?}"
        );
    }

    // Still serving: a new sensor's pairs cross byte-equal.
    let options = SensorOptions {
        first_sequence: Some(last + 1),
        ..SensorOptions::default()
    };
    a.sensor = start_sensor(&prefix_a, rig, &options);
    wait_for_pair(&remote, |pair| {
        pair.sequence > last.max(before.sequence) + 3
    });
    assert_remote_equals_local(&a, &remote, 5);
    let output = Command::new(semshare_bin())
        .args(["status", "--prefix", prefix_b.as_str(), "--rig", rig])
        .output()
        .expect("semshare runs");
    let text = String::from_utf8_lossy(&output.stdout);
    assert!(text.contains("malformed 5;"), "{text}");
}

#[test]
fn a_sensor_on_another_host_feeds_the_daemon_through_the_bridges() {
    let (daemon_host, sensor_host) = (
        ShmPrefix::new("bridge_frames_a"),
        ShmPrefix::new("bridge_frames_b"),
    );
    let (rig, port) = ("bridgeframes", free_port());
    let at = endpoint(port);
    let frames_only = ["--frames", "--no-labels"];
    let mut daemon = Daemon::start(&daemon_host, &DaemonConfig::new(rig));
    let planner = start_planner(&daemon_host, rig);
    let out_args = [&frames_only[..], &["--listen", &at]].concat();
    let _out = start_bridge(&sensor_host, rig, "out", &out_args);
    let in_args = [&frames_only[..], &["--connect", &at]].concat();
    let _in = start_bridge(&daemon_host, rig, "in", &in_args);
    let sensor = start_sensor(&sensor_host, rig, &SensorOptions::default());

    let first = wait_for_pair(&planner, |_| true);
    let last = wait_for_pair(&planner, |pair| pair.sequence >= first.sequence + 5);
    assert!(
        wait_for_published(&sensor, |sequence| sequence >= last.sequence) >= last.sequence,
        "the daemon labelled pairs the remote sensor sent"
    );
    let output = Command::new(semshare_bin())
        .args(["status", "--prefix", daemon_host.as_str(), "--rig", rig])
        .output()
        .expect("semshare runs");
    let text = String::from_utf8_lossy(&output.stdout);
    assert!(text.contains("+ rejected 0 +"), "{text}");
    assert!(text.contains("bridge in: up"), "{text}");
    assert!(daemon.process.is_running());
    daemon.process.signal("TERM");
    assert_eq!(daemon.process.wait_exit().code(), Some(0));
}
