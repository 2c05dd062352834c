//! Test helpers for `semshared serve`: a daemon child process that is always reaped, and a
//! sensor, planner and monitor talking iceoryx2 directly, configured as `proto/README.md` says.

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use iceoryx2::port::event_id::EventId;
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use semshare_proto::{
    CameraFrame, CameraId, EventSettings, FRAMES_EVENT, FRAMES_SERVICE, FramePairHeader,
    HEARTBEAT_SERVICE, LABELS_EVENT, LABELS_SERVICE, LabelMapHeader, PixelFormat,
    REJECTED_FRAMES_SERVICE, RejectedFrameEvent, RigName, STATUS_EVENT, StatusHeartbeat, WakeEvent,
    frames_event_service_name, frames_service_name, labels_event_service_name, labels_service_name,
    open_event, open_pub_sub, open_pub_sub_slice, rejected_frames_service_name,
    status_event_service_name, status_service_name,
};

pub use semshare_test_support::{
    CAM60, CAM120, PATIENCE, remove_shm_files as remove_shm, unique_prefix,
};

pub fn fixture_weights() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lraspp/weights.safetensors")
}

/// The config text of `rig` with the small camera sizes, a sensor timeout of `timeout_ms` and
/// the random-weight parity network ([`fixture_weights`], which the tests compare against).
pub fn config_text(prefix: &str, rig: &str, timeout_ms: u64) -> String {
    format!(
        "[rig]\nname = \"{rig}\"\n[rig.cam120]\nwidth = {}\nheight = {}\n\
         [rig.cam60]\nwidth = {}\nheight = {}\n[ipc]\nprefix = \"{prefix}\"\n\
         sensor_timeout_ms = {timeout_ms}\n[model]\nweights = {:?}\n",
        CAM120.0,
        CAM120.1,
        CAM60.0,
        CAM60.1,
        fixture_weights()
    )
}

/// A config file for `rig` with the small camera sizes and a sensor timeout of `timeout_ms`.
pub fn write_config(prefix: &str, rig: &str, timeout_ms: u64) -> PathBuf {
    write_config_text(prefix, &config_text(prefix, rig, timeout_ms))
}

/// Writes `text` as the config file of the daemon on `prefix`.
pub fn write_config_text(prefix: &str, text: &str) -> PathBuf {
    let path = std::env::temp_dir().join(format!("{prefix}config.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

/// `semshared serve --config CONFIG` with info logs on a piped stderr.
fn spawn_serve(config: &Path) -> Child {
    Command::new(env!("CARGO_BIN_EXE_semshared"))
        .arg("serve")
        .arg("--config")
        .arg(config)
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("semshared starts")
}

/// `semshared serve --config` on `text` run to its exit, which must come before "ready":
/// the exit status and everything it wrote to stderr.
pub fn serve_until_exit(prefix: &str, text: &str) -> (std::process::ExitStatus, String) {
    remove_shm(prefix);
    let config = write_config_text(prefix, text);
    let mut child = spawn_serve(&config);
    let stderr = child.stderr.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut text = String::new();
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            eprintln!("[semshared] {line}");
            text.push_str(&line);
            text.push('\n');
        }
        text
    });
    let deadline = Instant::now() + PATIENCE;
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("semshared did not exit");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let stderr = reader.join().unwrap();
    let _ = std::fs::remove_file(&config);
    remove_shm(prefix);
    (status, stderr)
}

/// The repository's root folder.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the service crate lies in the workspace")
        .to_path_buf()
}

/// How long a Python step may take (interpreter start, imports) before the test fails.
pub const PYTHON_PATIENCE: Duration = Duration::from_secs(120);

/// The interpreter with the client's requirements installed (`$SEMSHARE_PYTHON`, else
/// `python3`); panics with the install command when they are missing.
pub fn python() -> Command {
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

/// Runs `command` to completion, killing it after [`PYTHON_PATIENCE`].
pub fn run_with_patience(mut command: Command, what: &str) -> Output {
    let mut child = command
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|err| panic!("{what} does not start: {err}"));
    let deadline = Instant::now() + PYTHON_PATIENCE;
    while child.try_wait().unwrap().is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
            let output = child.wait_with_output().unwrap();
            panic!(
                "{what} did not finish within {PYTHON_PATIENCE:?}:\n{}",
                String::from_utf8_lossy(&output.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

/// A `semshared serve` child process, killed and reaped on drop; its shared memory removed.
pub struct DaemonProcess {
    child: Option<Child>,
    prefix: String,
    config: PathBuf,
    pub lines: mpsc::Receiver<String>,
}

impl DaemonProcess {
    /// Starts the daemon on a fresh prefix and waits for its "ready" line.
    pub fn start(prefix: &str, rig: &str, timeout_ms: u64) -> DaemonProcess {
        DaemonProcess::start_with_config(prefix, &config_text(prefix, rig, timeout_ms))
    }

    /// Starts the daemon with the config `text` on a fresh `prefix` (which `text` must name)
    /// and waits for its "ready" line.
    pub fn start_with_config(prefix: &str, text: &str) -> DaemonProcess {
        remove_shm(prefix);
        let config = write_config_text(prefix, text);
        let mut child = spawn_serve(&config);
        let stderr = child.stderr.take().unwrap();
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                eprintln!("[semshared] {line}");
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let daemon = DaemonProcess {
            child: Some(child),
            prefix: prefix.to_owned(),
            config,
            lines,
        };
        daemon.wait_for_line(" ready");
        daemon
    }

    /// Waits for a log line containing `needle`; panics if the daemon exits first.
    pub fn wait_for_line(&self, needle: &str) -> String {
        let deadline = Instant::now() + PATIENCE;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(line) if line.contains(needle) => return line,
                Ok(_) => {}
                Err(err) => panic!("no log line with {needle:?} from semshared: {err}"),
            }
        }
    }

    pub fn pid(&self) -> i32 {
        self.child.as_ref().unwrap().id() as i32
    }

    /// Sends `signal` (`TERM`, `INT`, …) with `kill(1)`.
    pub fn signal(&self, signal: &str) {
        let sent = Command::new("kill")
            .arg(format!("-{signal}"))
            .arg(self.pid().to_string())
            .status()
            .unwrap();
        assert!(sent.success(), "kill -{signal} semshared failed");
    }

    /// Waits for the child to exit and returns its status.
    pub fn wait(&mut self) -> std::process::ExitStatus {
        let mut child = self.child.take().unwrap();
        let deadline = Instant::now() + PATIENCE;
        loop {
            if let Some(status) = child.try_wait().unwrap() {
                return status;
            }
            if Instant::now() > deadline {
                let _ = child.kill();
                let _ = child.wait();
                panic!("semshared did not exit");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for DaemonProcess {
    fn drop(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
        let _ = std::fs::remove_file(&self.config);
        remove_shm(&self.prefix);
    }
}

pub fn node(prefix: &str) -> Node<ipc::Service> {
    let mut config = Config::default();
    config.global.prefix = FileName::new(prefix.as_bytes()).unwrap();
    NodeBuilder::new()
        .config(&config)
        .create::<ipc::Service>()
        .unwrap()
}

/// `name`'s event service with the contract's `settings`.
pub fn event_service(
    node: &Node<ipc::Service>,
    name: &str,
    settings: EventSettings,
) -> iceoryx2::service::port_factory::event::PortFactory<ipc::Service> {
    open_event(node, name, &settings).unwrap()
}

/// A sensor driver: publishes frame pairs and notifies the frames event.
pub struct Sensor {
    publisher: Publisher<ipc::Service, [u8], FramePairHeader>,
    notifier: Notifier<ipc::Service>,
    pub max_len: usize,
}

impl Sensor {
    pub fn new(node: &Node<ipc::Service>, rig: &RigName, max_len: usize) -> Sensor {
        let service = open_pub_sub_slice::<u8, FramePairHeader>(
            node,
            &frames_service_name(rig),
            &FRAMES_SERVICE,
        )
        .unwrap();
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(max_len)
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(FRAMES_SERVICE.publisher_max_loaned_samples)
            .create()
            .unwrap();
        let notifier = event_service(node, &frames_event_service_name(rig), FRAMES_EVENT)
            .notifier_builder()
            .default_event_id(EventId::new(WakeEvent::FramePairPublished.id()))
            .create()
            .unwrap();
        Sensor {
            publisher,
            notifier,
            max_len,
        }
    }

    /// Publishes `header` with `payload` and notifies.
    pub fn publish(&self, header: FramePairHeader, payload: &[u8]) {
        let mut sample = self.publisher.loan_slice_uninit(payload.len()).unwrap();
        *sample.user_header_mut() = header;
        let sample = sample.write_from_slice(payload);
        sample.send().unwrap();
        self.notifier.notify().unwrap();
    }
}

/// Deterministic pseudo-random bytes (xorshift).
pub struct Rng(pub u64);

impl Rng {
    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }

    pub fn bytes(&mut self, len: usize) -> Vec<u8> {
        (0..len).map(|_| self.next_u64() as u8).collect()
    }
}

/// A valid packed RGB8 pair: CAM-120 image at 0, CAM-60 image right after (64-byte aligned).
pub fn valid_pair(sequence: u64, rng: &mut Rng) -> (FramePairHeader, Vec<u8>) {
    let len120 = (CAM120.0 * CAM120.1 * 3) as usize;
    let offset60 = len120.div_ceil(64) * 64;
    let len60 = (CAM60.0 * CAM60.1 * 3) as usize;
    let payload = rng.bytes(offset60 + len60);
    let frame = |(width, height): (u32, u32), offset: usize| CameraFrame {
        capture_timestamp_ns: semshare_proto::monotonic_now_ns(),
        image_offset: offset as u64,
        width,
        height,
        row_stride: 3 * width,
        pixel_format: PixelFormat::Rgb8.code(),
    };
    let header = FramePairHeader::new(sequence, 0, [frame(CAM120, 0), frame(CAM60, offset60)]);
    (header, payload)
}

/// A planner: subscribes to both label services.
pub struct Planner {
    subscribers: [Subscriber<ipc::Service, [u8], LabelMapHeader>; 2],
    listeners: [Listener<ipc::Service>; 2],
}

impl Planner {
    pub fn new(node: &Node<ipc::Service>, rig: &RigName) -> Planner {
        let subscriber = |camera| {
            open_pub_sub_slice::<u8, LabelMapHeader>(
                node,
                &labels_service_name(rig, camera),
                &LABELS_SERVICE,
            )
            .unwrap()
            .subscriber_builder()
            .buffer_size(LABELS_SERVICE.subscriber_max_buffer_size)
            .create()
            .unwrap()
        };
        let listener = |camera| {
            event_service(node, &labels_event_service_name(rig, camera), LABELS_EVENT)
                .listener_builder()
                .create()
                .unwrap()
        };
        Planner {
            subscribers: [subscriber(CameraId::Cam120), subscriber(CameraId::Cam60)],
            listeners: [listener(CameraId::Cam120), listener(CameraId::Cam60)],
        }
    }

    /// Every label map of `camera` received until the one with sequence `last` (included);
    /// maps the subscriber's buffer dropped are missing.
    pub fn receive_through(&self, camera: CameraId, last: u64) -> Vec<(LabelMapHeader, Vec<u8>)> {
        let deadline = Instant::now() + PATIENCE;
        let index = camera.index();
        let mut maps = Vec::new();
        loop {
            while let Some(sample) = self.subscribers[index].receive().unwrap() {
                let header = *sample.user_header();
                maps.push((header, sample.payload().to_vec()));
                if header.sequence >= last {
                    return maps;
                }
            }
            assert!(
                Instant::now() < deadline,
                "no {camera} labels for sequence {last}"
            );
            nap(&self.listeners[index]);
        }
    }

    /// Waits for the label map of `camera` with sequence `sequence` (older ones are skipped).
    pub fn receive(&self, camera: CameraId, sequence: u64) -> (LabelMapHeader, Vec<u8>) {
        let deadline = Instant::now() + PATIENCE;
        let index = camera.index();
        loop {
            while let Some(sample) = self.subscribers[index].receive().unwrap() {
                let header = *sample.user_header();
                if header.sequence == sequence {
                    return (header, sample.payload().to_vec());
                }
            }
            assert!(
                Instant::now() < deadline,
                "no {camera} labels for sequence {sequence}"
            );
            nap(&self.listeners[index]);
        }
    }
}

/// A monitor: heartbeats and rejections.
pub struct Monitor {
    status: Subscriber<ipc::Service, StatusHeartbeat, ()>,
    rejected: Subscriber<ipc::Service, RejectedFrameEvent, ()>,
    listener: Listener<ipc::Service>,
}

impl Monitor {
    pub fn new(node: &Node<ipc::Service>, rig: &RigName) -> Monitor {
        let status = open_pub_sub::<StatusHeartbeat, ()>(
            node,
            &status_service_name(rig),
            &HEARTBEAT_SERVICE,
        )
        .unwrap()
        .subscriber_builder()
        .buffer_size(HEARTBEAT_SERVICE.subscriber_max_buffer_size)
        .create()
        .unwrap();
        let rejected = open_pub_sub::<RejectedFrameEvent, ()>(
            node,
            &rejected_frames_service_name(rig),
            &REJECTED_FRAMES_SERVICE,
        )
        .unwrap()
        .subscriber_builder()
        .buffer_size(REJECTED_FRAMES_SERVICE.subscriber_max_buffer_size)
        .create()
        .unwrap();
        let listener = event_service(node, &status_event_service_name(rig), STATUS_EVENT)
            .listener_builder()
            .create()
            .unwrap();
        Monitor {
            status,
            rejected,
            listener,
        }
    }

    /// Waits for the next rejection event.
    pub fn next_rejection(&self) -> RejectedFrameEvent {
        let deadline = Instant::now() + PATIENCE;
        loop {
            if let Some(sample) = self.rejected.receive().unwrap() {
                return *sample.payload();
            }
            assert!(Instant::now() < deadline, "no rejection event");
            nap(&self.listener);
        }
    }

    /// Waits for a heartbeat that satisfies `accept`.
    pub fn heartbeat_where(&self, accept: impl Fn(&StatusHeartbeat) -> bool) -> StatusHeartbeat {
        let deadline = Instant::now() + PATIENCE;
        loop {
            while let Some(sample) = self.status.receive().unwrap() {
                let heartbeat = *sample.payload();
                if accept(&heartbeat) {
                    return heartbeat;
                }
            }
            assert!(Instant::now() < deadline, "no matching heartbeat");
            nap(&self.listener);
        }
    }
}

/// Waits up to 50 ms for an event on `listener`. A signal that interrupts the wait (the
/// `SIGCHLD` of another test's child process, in a test binary that runs daemons in parallel) is
/// a wakeup like any other: the callers loop until their deadline.
fn nap(listener: &Listener<ipc::Service>) {
    match listener.timed_wait(|_| {}, Duration::from_millis(50)) {
        Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
        Err(err) => panic!("waiting on a listener failed: {err:?}"),
    }
}
