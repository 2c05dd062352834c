//! `semshare-bridge` refuses bad input with a message that names it, and a second bridge of
//! the same rig and direction on one prefix with one that names the first. (The bridging
//! itself is tested between processes in `tests/tests/bridge.rs`.)

use std::io::{BufRead, BufReader};
use std::process::{Command, Output, Stdio};

use semshare_test_support::ShmPrefix;

fn bridge() -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_semshare-bridge"));
    command
        .env("NO_COLOR", "1")
        .env("RUST_LOG", "info,zenoh=warn");
    command
}

fn run(args: &[&str]) -> Output {
    bridge()
        .args(args)
        .stdin(Stdio::null())
        .output()
        .expect("semshare-bridge runs")
}

fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

#[test]
fn a_bad_rig_name_is_refused_before_anything_starts() {
    let output = run(&["out", "--rig", "front/left"]);
    assert_eq!(output.status.code(), Some(2));
    assert!(
        stderr(&output).contains("rig name holds '/'"),
        "{}",
        stderr(&output)
    );
}

#[test]
fn a_missing_zenoh_configuration_names_the_file() {
    let output = run(&["in", "--zenoh-config", "/nonexistent/zenoh.json5"]);
    assert_eq!(output.status.code(), Some(1));
    let text = stderr(&output);
    assert!(
        text.contains("Zenoh configuration /nonexistent/zenoh.json5"),
        "{text}"
    );
}

#[test]
fn an_endpoint_zenoh_cannot_parse_names_the_option() {
    let output = run(&[
        "out",
        "--no-multicast-scouting",
        "--listen",
        "carrier-pigeon",
    ]);
    assert_eq!(output.status.code(), Some(1));
    let text = stderr(&output);
    assert!(text.contains("--listen carrier-pigeon"), "{text}");
}

#[test]
fn a_second_bridge_of_the_rig_and_direction_names_the_first() {
    let prefix = ShmPrefix::new("bridge_cli_second");
    let args = [
        "out",
        "--prefix",
        prefix.as_str(),
        "--rig",
        "second",
        "--no-multicast-scouting",
    ];
    let mut first = bridge()
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("semshare-bridge starts");
    // Until it logs `ready` the first holds the heartbeat's one publisher slot.
    let log = BufReader::new(first.stderr.take().expect("piped"));
    let ready = log
        .lines()
        .map_while(Result::ok)
        .any(|line| line.contains("bridge out ready"));
    assert!(ready, "the first bridge exited before it was ready");
    let second = run(&args);
    assert_eq!(second.status.code(), Some(1), "{}", stderr(&second));
    let refusal = stderr(&second);
    let _ = first.kill();
    let _ = first.wait();
    assert!(
        refusal.contains("semshare/second/bridge/out/status")
            && refusal.contains("is another `semshare-bridge out` of this rig running"),
        "{refusal}"
    );
}
