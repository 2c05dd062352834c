//! SIGTERM and SIGINT stop the daemon with exit code 0 after it drained.

use std::process::Command;

use crate::serve_support::*;
use semshare_proto::{CameraId, RigName};

fn stop_with(signal: &str, test: &str) {
    let prefix = unique_prefix(test);
    let mut daemon = DaemonProcess::start(&prefix, test, 5_000);
    {
        // One pair served first, so that the drain runs after real work.
        let rig = RigName::new(test).unwrap();
        let node = node(&prefix);
        let planner = Planner::new(&node, &rig);
        let mut rng = Rng(7);
        let (header, payload) = valid_pair(1, &mut rng);
        let sensor = Sensor::new(&node, &rig, payload.len());
        sensor.publish(header, &payload);
        planner.receive(CameraId::Cam60, 1);
    }
    let status = Command::new("kill")
        .arg(format!("-{signal}"))
        .arg(daemon.pid().to_string())
        .status()
        .unwrap();
    assert!(status.success());
    let exit = daemon.wait();
    assert_eq!(
        exit.code(),
        Some(0),
        "semshared exit after SIG{signal}: {exit:?}"
    );
    daemon.wait_for_line("drained");
}

#[test]
fn sigterm_drains_and_exits_zero() {
    stop_with("TERM", "sigterm");
}

#[test]
fn sigint_drains_and_exits_zero() {
    stop_with("INT", "sigint");
}

#[test]
fn a_bad_config_exits_with_the_config_code_naming_the_key() {
    let path = std::env::temp_dir().join(format!("{}bad.toml", unique_prefix("badcfg")));
    std::fs::write(&path, "[rig]\ncolour = \"red\"\n").unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_semshared"))
        .args(["serve", "--config"])
        .arg(&path)
        .output()
        .unwrap();
    let _ = std::fs::remove_file(&path);
    assert_eq!(output.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("`rig.colour`"), "{stderr}");
}

#[test]
fn a_config_over_the_memory_limit_is_refused_before_it_allocates_naming_both_numbers() {
    let prefix = unique_prefix("memlimit");
    let text = format!(
        "{}[limits]\nmemory_mib = 1\n",
        config_text(&prefix, "memlimit", 1000)
    );
    let (status, stderr) = serve_until_exit(&prefix, &text);
    assert_eq!(status.code(), Some(3), "{stderr}");
    assert!(
        stderr.contains("the daemon needs about")
            && stderr.contains("MiB of engine workspaces")
            && stderr.contains("more than `limits.memory_mib` allows: 1 MiB"),
        "{stderr}"
    );
    assert!(!stderr.contains(" ready"), "{stderr}");
}
