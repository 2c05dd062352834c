//! System tests of semshare: the `semshared serve` daemon, sensors (`system-sensor`) and
//! planners (`system-planner`) run as real processes on a prefix of their own; a test kills,
//! restarts and signals them and reads what each one reports.
//!
//! Every child is killed and reaped when its handle drops, and [`ShmPrefix`] removes the
//! prefix's `/dev/shm` files. Waits are hang guards ([`PATIENCE`]), never timing claims.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::OnceLock;
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

use semshare_client::proto::CameraId;

pub use semshare_test_support::{CAM60, CAM120, PATIENCE};

/// Byte `index` of `camera`'s image in the frame pair with `sequence`: the content of a pair
/// depends only on its sequence number, so two runs can compare their labels.
pub fn frame_byte(sequence: u64, camera: CameraId, index: usize) -> u8 {
    let mut x = sequence
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add((camera.index() as u64) << 40)
        .wrapping_add(index as u64);
    x ^= x >> 30;
    x = x.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x ^= x >> 27;
    x = x.wrapping_mul(0x94D0_49BB_1331_11EB);
    (x ^ (x >> 31)) as u8
}

/// 64-bit FNV-1a of `bytes`.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |hash, &byte| {
        (hash ^ u64::from(byte)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// `WxH` as `(width, height)`.
pub fn parse_size(text: &str) -> anyhow::Result<(u32, u32)> {
    let (width, height) = text
        .split_once('x')
        .ok_or_else(|| anyhow::anyhow!("{text:?} is not WIDTHxHEIGHT"))?;
    Ok((width.parse()?, height.parse()?))
}

/// Prints `value` as one line on stdout and flushes (the reader is a test, line by line).
pub fn print_json(value: &serde_json::Value) {
    let mut stdout = std::io::stdout().lock();
    let _ = writeln!(stdout, "{value}");
    let _ = stdout.flush();
}

pub use semshare_test_support::ShmPrefix;

/// `<target>/<profile>` of the running executable: a test lives in `<profile>/deps/`, a binary
/// of this package (`chaos`) in `<profile>/`; where cargo put this package's helper binaries.
fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("the process knows its executable");
    let dir = exe.parent().expect("an executable lies in a folder");
    if dir.file_name().is_some_and(|name| name == "deps") {
        dir.parent().expect("<target>/<profile>/deps").to_owned()
    } else {
        dir.to_owned()
    }
}

/// A helper binary of this package (`system-sensor`, `system-planner`).
fn helper_bin(name: &str) -> PathBuf {
    let path = profile_dir().join(name);
    assert!(path.exists(), "{} is not built", path.display());
    path
}

/// The `semshared` binary of this workspace, as `cargo test --workspace` built it with the
/// running test's profile and target folder; `SEMSHARED_BIN` overrides it.
pub fn semshared_bin() -> &'static Path {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| workspace_bin("SEMSHARED_BIN", "semshared"))
}

/// The `semshare` CLI of this workspace, found like [`semshared_bin`]; `SEMSHARE_BIN`
/// overrides it.
pub fn semshare_bin() -> &'static Path {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| workspace_bin("SEMSHARE_BIN", "semshare"))
}

/// The `semshare-bridge` binary of this workspace, found like [`semshared_bin`];
/// `SEMSHARE_BRIDGE_BIN` overrides it.
pub fn semshare_bridge_bin() -> &'static Path {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| workspace_bin("SEMSHARE_BRIDGE_BIN", "semshare-bridge"))
}

/// Binary `bin` of this workspace, unless environment variable `override_var` names one.
///
/// The first call runs `cargo test --workspace --no-run` with the running test's profile and
/// target folder. Under `cargo test --workspace` that is a no-op that leaves the binaries the
/// other packages' integration tests use in `<target>/<profile>/`: the same command, so the same
/// feature unification. (A `cargo build -p semshare-service --bin semshared` would unify the
/// features without the dev-dependencies and rebuild the engine a second time, about ten
/// minutes on two cores.) Run alone, `cargo test -p semshare-system-tests` builds the rest of
/// the workspace's tests once.
fn workspace_bin(override_var: &str, bin: &str) -> PathBuf {
    static BUILT: OnceLock<PathBuf> = OnceLock::new();
    if let Some(path) = std::env::var_os(override_var) {
        return PathBuf::from(path);
    }
    let profile_dir = BUILT.get_or_init(|| {
        let profile_dir = profile_dir();
        let target_dir = profile_dir.parent().expect("<target>/<profile>");
        let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
        let manifest = Path::new(env!("CARGO_MANIFEST_DIR")).join("../Cargo.toml");
        let mut command = Command::new(cargo);
        command.args(["test", "--workspace", "--no-run", "--quiet"]);
        match profile_dir.file_name().and_then(|name| name.to_str()) {
            Some("debug") => {}
            Some("release") => {
                command.arg("--release");
            }
            Some(name) => {
                command.args(["--profile", name]);
            }
            None => panic!("{} has no profile name", profile_dir.display()),
        }
        let status = command
            .arg("--target-dir")
            .arg(target_dir)
            .arg("--manifest-path")
            .arg(manifest)
            .status()
            .expect("cargo runs");
        assert!(
            status.success(),
            "building the workspace's binaries failed: {status}"
        );
        profile_dir
    });
    let path = profile_dir.join(bin);
    assert!(path.exists(), "{} was not built", path.display());
    path
}

/// An empty scratch folder for `test`, unique to this process.
pub fn scratch(test: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("semshare_{test}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("the temp folder is writable");
    dir
}

/// The pixels of an 8-bit gray PNG (a label map), row after row.
///
/// # Panics
/// If the file is not one.
pub fn read_gray(path: &Path) -> Vec<u8> {
    let file = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let decoder = png::Decoder::new(std::io::BufReader::new(file));
    let mut reader = decoder.read_info().expect("a PNG");
    let mut buf = vec![0; reader.output_buffer_size().expect("a sane size")];
    let info = reader.next_frame(&mut buf).expect("a decodable PNG");
    assert_eq!(
        info.color_type,
        png::ColorType::Grayscale,
        "{}",
        path.display()
    );
    buf.truncate(info.buffer_size());
    buf
}

/// A line a child wrote, with the stream it came from.
#[derive(Clone, Debug)]
pub struct Line {
    /// `true` for stdout, `false` for stderr.
    pub stdout: bool,
    /// The text, without the newline.
    pub text: String,
}

/// A child process, killed and reaped on drop; its output lines arrive on a channel (and are
/// echoed to the test's stderr, tagged with the child's name).
#[derive(Debug)]
pub struct Process {
    name: String,
    child: Option<Child>,
    lines: Receiver<Line>,
}

impl Process {
    /// Spawns `command` with piped stdout and stderr.
    pub fn spawn(name: &str, mut command: Command) -> Process {
        let mut child = command
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|err| panic!("cannot start {name}: {err}"));
        let (tx, lines) = mpsc::channel();
        let forward = |stream: Box<dyn Read + Send>, stdout: bool| {
            let tx = tx.clone();
            let tag = format!("[{name}{}]", if stdout { "" } else { " err" });
            std::thread::spawn(move || {
                for text in BufReader::new(stream).lines().map_while(Result::ok) {
                    eprintln!("{tag} {text}");
                    // The receiver may be gone; the echo goes on until the child ends.
                    let _ = tx.send(Line { stdout, text });
                }
            });
        };
        forward(Box::new(child.stdout.take().expect("piped")), true);
        forward(Box::new(child.stderr.take().expect("piped")), false);
        Process {
            name: name.to_owned(),
            child: Some(child),
            lines,
        }
    }

    /// The child's process id.
    pub fn pid(&self) -> u32 {
        self.child.as_ref().expect("the child is running").id()
    }

    /// Waits for a line that `accept` maps to `Some`; panics after [`PATIENCE`] or when the child
    /// closed its output first. Lines before it are consumed.
    pub fn wait_for<T>(&self, what: &str, mut accept: impl FnMut(&Line) -> Option<T>) -> T {
        let deadline = Instant::now() + PATIENCE;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(line) => {
                    if let Some(found) = accept(&line) {
                        return found;
                    }
                }
                Err(RecvTimeoutError::Timeout) => {
                    panic!("{}: no {what} within {PATIENCE:?}", self.name)
                }
                Err(RecvTimeoutError::Disconnected) => {
                    panic!("{}: exited before {what}", self.name)
                }
            }
        }
    }

    /// Waits for a stderr line containing `needle`.
    pub fn wait_for_log(&self, needle: &str) -> String {
        self.wait_for(&format!("log line {needle:?}"), |line| {
            (!line.stdout && line.text.contains(needle)).then(|| line.text.clone())
        })
    }

    /// Waits for a JSON line on stdout with `"event": event` that `accept` takes.
    pub fn wait_for_event<T>(
        &self,
        event: &str,
        mut accept: impl FnMut(&serde_json::Value) -> Option<T>,
    ) -> T {
        self.wait_for(&format!("{event:?} event"), |line| {
            let value: serde_json::Value = serde_json::from_str(&line.text).ok()?;
            if !line.stdout || value["event"] != event {
                return None;
            }
            accept(&value)
        })
    }

    /// Lines already written and not yet consumed.
    pub fn drain(&self) -> Vec<Line> {
        self.lines.try_iter().collect()
    }

    /// Sends `signal` (e.g. `KILL`, `TERM`) with `kill(1)`.
    pub fn signal(&self, signal: &str) {
        let status = Command::new("kill")
            .arg(format!("-{signal}"))
            .arg(self.pid().to_string())
            .status()
            .expect("kill(1) runs");
        assert!(status.success(), "kill -{signal} {} failed", self.name);
    }

    /// Whether the child is still running (not exited, not reaped).
    pub fn is_running(&mut self) -> bool {
        match &mut self.child {
            Some(child) => child.try_wait().expect("waitpid works").is_none(),
            None => false,
        }
    }

    /// `kill -9`, then reaps the child.
    pub fn kill9(&mut self) -> ExitStatus {
        self.signal("KILL");
        self.wait_exit()
    }

    /// Waits for the child to exit (killing it after [`PATIENCE`]) and returns its status.
    pub fn wait_exit(&mut self) -> ExitStatus {
        let mut child = self.child.take().expect("the child is running");
        let deadline = Instant::now() + PATIENCE;
        loop {
            if let Some(status) = child.try_wait().expect("waitpid works") {
                return status;
            }
            if Instant::now() > deadline {
                let _ = child.kill();
                let _ = child.wait();
                panic!("{} did not exit within {PATIENCE:?}", self.name);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// What a daemon of the tests' rig runs with.
#[derive(Clone, Debug)]
pub struct DaemonConfig {
    /// The rig name.
    pub rig: String,
    /// `ipc.sensor_timeout_ms`.
    pub sensor_timeout_ms: u64,
    /// More TOML tables laid over the rig, prefix and timeout (e.g. `[threads]`).
    pub extra_toml: String,
}

impl DaemonConfig {
    /// The tests' rig under `rig`, with a sensor timeout of 300 ms.
    pub fn new(rig: &str) -> DaemonConfig {
        DaemonConfig {
            rig: rig.to_owned(),
            sensor_timeout_ms: 300,
            extra_toml: String::new(),
        }
    }

    fn to_toml(&self, prefix: &ShmPrefix) -> String {
        let weights = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../service/tests/fixtures/lraspp/weights.safetensors");
        format!(
            "[rig]\nname = \"{rig}\"\n[rig.cam120]\nwidth = {}\nheight = {}\n\
             [rig.cam60]\nwidth = {}\nheight = {}\n[model]\nweights = {weights:?}\n\
             [ipc]\nprefix = \"{prefix}\"\nsensor_timeout_ms = {timeout}\n{extra}\n",
            CAM120.0,
            CAM120.1,
            CAM60.0,
            CAM60.1,
            rig = self.rig,
            prefix = prefix.as_str(),
            timeout = self.sensor_timeout_ms,
            extra = self.extra_toml,
        )
    }
}

/// A `semshared serve` process.
#[derive(Debug)]
pub struct Daemon {
    /// The process; its stderr carries the log.
    pub process: Process,
    config_path: PathBuf,
}

impl Daemon {
    /// Starts the daemon on `prefix` and waits for its `ready` log line.
    pub fn start(prefix: &ShmPrefix, config: &DaemonConfig) -> Daemon {
        let daemon = Daemon::spawn(prefix, config);
        daemon.process.wait_for_log(" ready");
        daemon
    }

    /// Starts the daemon without waiting for it.
    pub fn spawn(prefix: &ShmPrefix, config: &DaemonConfig) -> Daemon {
        static STARTS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let start = STARTS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let config_path =
            std::env::temp_dir().join(format!("{}daemon{start}.toml", prefix.as_str()));
        std::fs::write(&config_path, config.to_toml(prefix)).expect("the temp dir is writable");
        let mut command = Command::new(semshared_bin());
        command
            .arg("serve")
            .arg("--config")
            .arg(&config_path)
            .env("RUST_LOG", "info")
            .env("NO_COLOR", "1");
        Daemon {
            process: Process::spawn("semshared", command),
            config_path,
        }
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.config_path);
    }
}

/// Options of a `system-sensor` process.
#[derive(Clone, Debug)]
pub struct SensorOptions {
    /// Between pairs.
    pub period: Duration,
    /// Keep the loan of this pair forever (see the binary's docs).
    pub hold_loan_at: Option<u64>,
    /// The first pair's sequence (default 1).
    pub first_sequence: Option<u64>,
}

impl Default for SensorOptions {
    fn default() -> Self {
        SensorOptions {
            period: Duration::from_millis(20),
            hold_loan_at: None,
            first_sequence: None,
        }
    }
}

/// Starts `system-sensor` on `prefix`/`rig` and waits for its `ready` line.
pub fn start_sensor(prefix: &ShmPrefix, rig: &str, options: &SensorOptions) -> Process {
    let mut command = Command::new(helper_bin("system-sensor"));
    command
        .args(["--prefix", prefix.as_str(), "--rig", rig])
        .args(["--cam120", &format!("{}x{}", CAM120.0, CAM120.1)])
        .args(["--cam60", &format!("{}x{}", CAM60.0, CAM60.1)])
        .args(["--period-ms", &options.period.as_millis().to_string()]);
    if let Some(sequence) = options.hold_loan_at {
        command.args(["--hold-loan-at", &sequence.to_string()]);
    }
    if let Some(sequence) = options.first_sequence {
        command.args(["--first-sequence", &sequence.to_string()]);
    }
    let sensor = Process::spawn("sensor", command);
    sensor.wait_for_event("ready", |_| Some(()));
    sensor
}

/// Starts `system-planner` on `prefix`/`rig` and waits for its `ready` line.
pub fn start_planner(prefix: &ShmPrefix, rig: &str) -> Process {
    start_planner_holding(prefix, rig, None)
}

/// Starts `system-planner` that keeps the first pair from sequence `hold_from` on borrowed.
pub fn start_planner_holding(prefix: &ShmPrefix, rig: &str, hold_from: Option<u64>) -> Process {
    let mut command = Command::new(helper_bin("system-planner"));
    command.args(["--prefix", prefix.as_str(), "--rig", rig]);
    if let Some(sequence) = hold_from {
        command.args(["--hold-from", &sequence.to_string()]);
    }
    let planner = Process::spawn("planner", command);
    planner.wait_for_event("ready", |_| Some(()));
    planner
}

/// A label-map pair a planner reported.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ReceivedPair {
    /// The frame pair's sequence.
    pub sequence: u64,
    /// FNV-1a of CAM-120's labels.
    pub cam120: String,
    /// FNV-1a of CAM-60's labels.
    pub cam60: String,
    /// FNV-1a of both headers' wire bytes (timestamps included: equal only for the same maps,
    /// e.g. on both sides of a bridge).
    pub headers: String,
}

/// Waits for the planner to report a pair that `accept` takes.
pub fn wait_for_pair(
    planner: &Process,
    mut accept: impl FnMut(&ReceivedPair) -> bool,
) -> ReceivedPair {
    planner.wait_for_event("pair", |value| {
        let pair = ReceivedPair {
            sequence: value["sequence"].as_u64()?,
            cam120: value["cam120"].as_str()?.to_owned(),
            cam60: value["cam60"].as_str()?.to_owned(),
            headers: value["headers"].as_str()?.to_owned(),
        };
        accept(&pair).then_some(pair)
    })
}

/// Waits for the sensor to report a published pair with `accept`ed sequence; returns it.
pub fn wait_for_published(sensor: &Process, accept: impl Fn(u64) -> bool) -> u64 {
    sensor.wait_for_event("published", |value| {
        let sequence = value["sequence"].as_u64()?;
        accept(sequence).then_some(sequence)
    })
}

/// A TCP port on 127.0.0.1 that was free a moment ago (the OS picked it), for a bridge's
/// `--listen`. Another process could take it before the bridge does; the bridge then fails at
/// start, naming the endpoint.
pub fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("a loopback port is free");
    listener.local_addr().expect("a bound socket").port()
}

/// Starts `semshare-bridge <direction>` (`out`, `in`) for `rig` on `prefix` with `network`
/// (e.g. `--listen tcp/127.0.0.1:PORT`; multicast scouting is off, so tests running at the
/// same time do not find each other), and waits for its `ready` log line.
pub fn start_bridge(prefix: &ShmPrefix, rig: &str, direction: &str, network: &[&str]) -> Process {
    let mut command = Command::new(semshare_bridge_bin());
    command
        .arg(direction)
        .args([
            "--prefix",
            prefix.as_str(),
            "--rig",
            rig,
            "--no-multicast-scouting",
        ])
        .args(network)
        .env("RUST_LOG", "info,zenoh=warn")
        .env("NO_COLOR", "1");
    let bridge = Process::spawn(&format!("bridge {direction}"), command);
    bridge.wait_for_log(&format!("bridge {direction} ready"));
    bridge
}
