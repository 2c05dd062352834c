//! `semshare publish`, `watch` and `bench` as real processes stop on SIGINT and SIGTERM with
//! their summary: exit 0 when they were to run until interrupted, 128 + the signal's number when
//! the signal cut a bounded run short.

use std::io::{BufRead, BufReader, Read};
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

mod common;
use common::{Echo, isolated_prefix, remove_leftovers};

/// A hang guard, not a timing claim: a command that ignores the signal fails the test here.
const PATIENCE: Duration = Duration::from_secs(5);

/// A `semshare` child with its stderr lines on a channel; killed and reaped on drop.
struct Semshare {
    child: Option<Child>,
    stderr: Receiver<String>,
    stdout: Option<std::thread::JoinHandle<String>>,
}

impl Semshare {
    fn spawn(args: &[&str]) -> Semshare {
        let mut child = Command::new(env!("CARGO_BIN_EXE_semshare"))
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("semshare runs");
        let (send, stderr) = channel();
        let lines = BufReader::new(child.stderr.take().unwrap());
        std::thread::spawn(move || {
            for line in lines.lines().map_while(Result::ok) {
                let _ = send.send(line);
            }
        });
        let mut out = child.stdout.take().unwrap();
        let stdout = std::thread::spawn(move || {
            let mut text = String::new();
            let _ = out.read_to_string(&mut text);
            text
        });
        Semshare {
            child: Some(child),
            stderr,
            stdout: Some(stdout),
        }
    }

    /// Waits for a stderr line containing `text` (the command's start-up line, printed once its
    /// ports, and with them the signal handler, exist); returns the lines read.
    fn wait_for_stderr(&self, text: &str) -> Vec<String> {
        let mut seen = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(60);
        while Instant::now() < deadline {
            if let Ok(line) = self.stderr.recv_timeout(Duration::from_millis(100)) {
                let found = line.contains(text);
                seen.push(line);
                if found {
                    return seen;
                }
            }
        }
        panic!("no stderr line with {text:?}: {seen:#?}");
    }

    /// Sends `signal` (`INT`, `TERM`) with kill(1).
    fn signal(&self, signal: &str) {
        let pid = self.child.as_ref().unwrap().id();
        let status = Command::new("kill")
            .arg(format!("-{signal}"))
            .arg(pid.to_string())
            .status()
            .expect("kill(1) runs");
        assert!(status.success(), "kill -{signal} {pid} failed");
    }

    /// The exit status (waiting at most [`PATIENCE`]), the whole stdout and the rest of stderr.
    fn finish(mut self) -> (ExitStatus, String, String) {
        let mut child = self.child.take().unwrap();
        let deadline = Instant::now() + PATIENCE;
        let status = loop {
            if let Some(status) = child.try_wait().expect("waitpid works") {
                break status;
            }
            if Instant::now() > deadline {
                let _ = child.kill();
                let _ = child.wait();
                panic!("semshare did not exit within {PATIENCE:?} of the signal");
            }
            std::thread::sleep(Duration::from_millis(10));
        };
        let stdout = self.stdout.take().unwrap().join().unwrap();
        let stderr: Vec<String> = self.stderr.try_iter().collect();
        (status, stdout, stderr.join("\n"))
    }
}

impl Drop for Semshare {
    fn drop(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

fn scratch_dir(test: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("semshare_signal_{test}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn watch_without_a_daemon_stops_on_sigint_and_sigterm_with_its_summary() {
    for (signal, strategy) in [
        ("INT", "block"),
        ("TERM", "block"),
        ("INT", "spin"),
        ("TERM", "predictive"),
    ] {
        let prefix = isolated_prefix(&format!("watch_{signal}_{strategy}"));
        let watch = Semshare::spawn(&[
            "watch", "--prefix", &prefix, "--rig", "t", "--wait", strategy,
        ]);
        watch.wait_for_stderr("watching semshare/t/labels");
        watch.signal(signal);
        let (status, stdout, stderr) = watch.finish();
        assert_eq!(status.code(), Some(0), "{signal} {strategy}: {stderr}");
        assert!(
            stdout.contains("watched ") && stdout.contains("cam60: 0 maps"),
            "{signal} {strategy}: {stdout}"
        );
        remove_leftovers(&prefix);
    }
}

#[test]
fn watch_cut_short_of_its_duration_exits_with_the_signal_code() {
    let prefix = isolated_prefix("watch_duration");
    let watch = Semshare::spawn(&[
        "watch",
        "--prefix",
        &prefix,
        "--rig",
        "t",
        "--duration",
        "600",
        "--wait",
        "backoff",
    ]);
    watch.wait_for_stderr("watching semshare/t/labels");
    watch.signal("TERM");
    let (status, stdout, stderr) = watch.finish();
    assert_eq!(status.code(), Some(143), "{stderr}");
    assert!(stdout.contains("watched "), "{stdout}");
    assert!(
        stderr.contains("stopped by SIGTERM before the run was complete"),
        "{stderr}"
    );
    remove_leftovers(&prefix);
}

#[test]
fn publish_stops_on_sigint_and_sigterm_with_its_summary() {
    // 1 Hz: the signal comes while publish sleeps until the next pair is due.
    for (signal, count, code) in [("INT", "0", 0), ("TERM", "0", 0), ("INT", "100", 130)] {
        let prefix = isolated_prefix(&format!("publish_{signal}_{count}"));
        let publish = Semshare::spawn(&[
            "publish",
            "--prefix",
            &prefix,
            "--rig",
            "t",
            "--pattern",
            "32x16",
            "--rate",
            "1",
            "--count",
            count,
        ]);
        publish.wait_for_stderr("publishing 32x16 RGB3 pairs");
        std::thread::sleep(Duration::from_millis(200));
        publish.signal(signal);
        let (status, _, stderr) = publish.finish();
        assert_eq!(status.code(), Some(code), "{signal} {count}: {stderr}");
        assert!(
            stderr.contains("frame pairs, ") && stderr.contains("reached no subscriber"),
            "{signal} {count}: {stderr}"
        );
        remove_leftovers(&prefix);
    }
}

#[test]
fn bench_stops_on_a_signal_with_the_report_of_the_pairs_it_got() {
    for (signal, code, strategy) in [("INT", 130, "block"), ("TERM", 143, "spin")] {
        let prefix = isolated_prefix(&format!("bench_{signal}"));
        let dir = scratch_dir(&format!("bench_{signal}"));
        let json = dir.join("bench.json");
        let (status, stdout, stderr) = {
            let echo = Echo::new(&prefix, 32 * 16);
            let bench = Semshare::spawn(&[
                "bench",
                "--prefix",
                &prefix,
                "--rig",
                "client-test",
                "--count",
                "1000000",
                "--rate",
                "100",
                "--pattern",
                "32x16",
                "--wait",
                strategy,
                "--json",
                json.to_str().unwrap(),
            ]);
            // Serve until the bench has been running for a while, signal it once, serve on
            // until it is gone (a bench that ignored the signal would run for hours).
            let started = Instant::now();
            let mut signalled = None;
            echo.serve_until(|| {
                if signalled.is_none() && started.elapsed() > Duration::from_millis(700) {
                    bench.signal(signal);
                    signalled = Some(Instant::now());
                }
                signalled.is_some_and(|at| at.elapsed() > PATIENCE)
                    || bench
                        .stderr
                        .try_recv()
                        .is_ok_and(|line| line.contains("stopped by"))
            });
            bench.finish()
        };
        assert_eq!(status.code(), Some(code), "{signal}: {stderr}");
        assert!(
            stdout.contains(&format!("interrupted by SIG{signal}")),
            "{signal}: {stdout}"
        );
        assert!(stdout.contains("receive CPU"), "{stdout}");
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert_eq!(report["interrupted"], format!("SIG{signal}"));
        assert_eq!(report["wait"], strategy);
        let received = report["frames_received"].as_u64().unwrap();
        assert!(received > 0, "{report}");
        assert!(received < 1_000_000, "{report}");
        assert!(report["receive_cpu_us_per_pair"].as_f64().unwrap() > 0.0);
        let _ = std::fs::remove_dir_all(dir);
        remove_leftovers(&prefix);
    }
}
