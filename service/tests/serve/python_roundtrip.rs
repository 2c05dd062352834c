//! The Python client (`client/python`, iceoryx2 from PyPI) against the real daemon: a frame pair
//! published by `python -m semshare_client roundtrip` comes back as two label maps equal, byte
//! for byte, to `semshared infer` on the same images. Also runs the client's own unit tests
//! (its structures against `proto/README.md`).
//!
//! The interpreter is `$SEMSHARE_PYTHON`, else `python3`; it needs
//! `pip install -r client/python/requirements.txt`. Without the packages the tests fail.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// How long a step may take before the test fails (a hang guard, not a timing claim).
const PATIENCE: Duration = Duration::from_secs(120);

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the service crate lies in the workspace")
        .to_path_buf()
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lraspp")
}

/// The interpreter with the client's requirements installed; panics with the install command
/// when they are missing.
pub(crate) fn python() -> Command {
    let interpreter = std::env::var("SEMSHARE_PYTHON").unwrap_or_else(|_| "python3".to_owned());
    let probe = Command::new(&interpreter)
        .args(["-c", "import iceoryx2, numpy, PIL"])
        .output();
    match probe {
        Ok(output) if output.status.success() => {}
        Ok(output) => panic!(
            "{interpreter} cannot import the Python client's packages; run \
             `{interpreter} -m pip install -r client/python/requirements.txt` (or set \
             SEMSHARE_PYTHON to an interpreter that has them):\n{}",
            String::from_utf8_lossy(&output.stderr)
        ),
        Err(err) => panic!(
            "cannot run {interpreter} ({err}); install Python 3 and `pip install -r \
             client/python/requirements.txt`, or set SEMSHARE_PYTHON"
        ),
    }
    let mut command = Command::new(interpreter);
    command
        .current_dir(repo_root())
        .env("PYTHONPATH", repo_root().join("client/python"))
        .env("PYTHONDONTWRITEBYTECODE", "1");
    command
}

/// Runs `command` to completion, killing it after [`PATIENCE`].
pub(crate) fn run_with_patience(mut command: Command, what: &str) -> Output {
    let mut child = command
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|err| panic!("{what} does not start: {err}"));
    let deadline = Instant::now() + PATIENCE;
    while child.try_wait().unwrap().is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
            let output = child.wait_with_output().unwrap();
            panic!(
                "{what} did not finish within {PATIENCE:?}:\n{}",
                String::from_utf8_lossy(&output.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

fn scratch_dir(test: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("semshare_py_{test}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Removes every `/dev/shm` file of `prefix`.
fn remove_shm(prefix: &str) {
    let Ok(entries) = std::fs::read_dir("/dev/shm") else {
        return;
    };
    for entry in entries.flatten() {
        if entry.file_name().to_string_lossy().starts_with(prefix) {
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

/// `semshared serve` on the default rig (two 960×604 cameras), stopped and reaped on drop.
struct Daemon {
    child: Option<Child>,
    prefix: String,
}

impl Daemon {
    fn start(prefix: &str, rig: &str) -> Daemon {
        remove_shm(prefix);
        let mut child = Command::new(env!("CARGO_BIN_EXE_semshared"))
            .arg("serve")
            .args(["--prefix", prefix, "--rig", rig, "--weights"])
            .arg(fixtures().join("weights.safetensors"))
            .env("RUST_LOG", "info")
            .env("NO_COLOR", "1")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("semshared starts");
        let (tx, lines) = mpsc::channel();
        let stderr = child.stderr.take().unwrap();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                eprintln!("[semshared] {line}");
                let _ = tx.send(line);
            }
        });
        let daemon = Daemon {
            child: Some(child),
            prefix: prefix.to_owned(),
        };
        let deadline = Instant::now() + PATIENCE;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match lines.recv_timeout(left) {
                Ok(line) if line.contains(" ready") => return daemon,
                Ok(_) => {}
                Err(err) => panic!("semshared serve did not log \"ready\": {err}"),
            }
        }
    }

    /// SIGTERM, then the exit status once it drained.
    fn stop(mut self) -> std::process::ExitStatus {
        let mut child = self.child.take().unwrap();
        let sent = Command::new("kill")
            .args(["-TERM", &child.id().to_string()])
            .status()
            .unwrap();
        assert!(sent.success(), "kill -TERM failed");
        let deadline = Instant::now() + PATIENCE;
        loop {
            if let Some(status) = child.try_wait().unwrap() {
                return status;
            }
            if Instant::now() > deadline {
                let _ = child.kill();
                let _ = child.wait();
                panic!("semshared did not exit after SIGTERM");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
        remove_shm(&self.prefix);
    }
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
    let daemon = Daemon::start(&prefix, rig);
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
    assert!(daemon.stop().success(), "semshared did not exit cleanly");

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
