//! `bridge-latency`: what `semshare-bridge out` → Zenoh over TCP loopback → `semshare-bridge in`
//! adds to a label map's latency, and the bytes per second it sustains.
//!
//! ```text
//! cargo build --release -p semshare-bridge -p semshare-benches --bin semshare-bridge --bin bridge-latency
//! target/release/bridge-latency [--size 960x604] [--rate 30] [--seconds 20] [--flood-seconds 5]
//! ```
//! This process publishes label maps of both cameras as a daemon would (two prefixes stand for
//! two hosts; the `semshare-bridge` beside this binary runs `out` on the first and `in` on the
//! second) and receives them with a `PlannerClient` on each prefix: the latency of a map is
//! `CLOCK_MONOTONIC` at receipt − its `publish_timestamp_ns` (one host, one clock). The planner
//! beside the publisher is the baseline, measured in the same run. A paced phase (`--rate` pairs
//! per second) gives the latency percentiles; a flood phase (pairs published back to back) the
//! maps and bytes per second that come out of `in`. Prints one markdown table and a JSON line.

use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, mpsc};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use semshare_client::proto::{
    CLASS_TABLE_ID, CameraId, InferenceMode, LABEL_MAP_MAGIC, LABEL_MAP_VERSION, LABELS_EVENT,
    LABELS_SERVICE, LabelMapHeader, RigName, WakeEvent, labels_event_service_name,
    labels_service_name, monotonic_now_ns, open_event, open_pub_sub_slice,
};
use semshare_client::stats::Percentiles;
use semshare_client::{PlannerClient, create_node};

/// Seconds published before the measured phases.
const WARM_UP_S: f64 = 5.0;

#[derive(Clone, Copy, Debug)]
struct Options {
    size: (u32, u32),
    rate: f64,
    seconds: f64,
    flood_seconds: f64,
    port: u16,
}

fn parse() -> Result<Options> {
    let mut options = Options {
        size: (960, 604),
        rate: 30.0,
        seconds: 20.0,
        flood_seconds: 5.0,
        port: 0,
    };
    let mut args = std::env::args().skip(1);
    while let Some(flag) = args.next() {
        let value = args
            .next()
            .with_context(|| format!("{flag} needs a value"))?;
        match flag.as_str() {
            "--size" => {
                let (w, h) = value
                    .split_once('x')
                    .with_context(|| format!("--size {value}: not WIDTHxHEIGHT"))?;
                options.size = (w.parse()?, h.parse()?);
                if !(1..=8192).contains(&options.size.0) || !(1..=8192).contains(&options.size.1) {
                    bail!("--size {value}: each side must be 1..=8192");
                }
            }
            "--rate" => options.rate = value.parse()?,
            "--seconds" => options.seconds = value.parse()?,
            "--flood-seconds" => options.flood_seconds = value.parse()?,
            "--port" => options.port = value.parse()?,
            other => bail!(
                "unknown argument {other:?} (--size, --rate, --seconds, --flood-seconds, --port)"
            ),
        }
    }
    if options.rate <= 0.0 || options.seconds <= 0.0 || options.flood_seconds < 0.0 {
        bail!("--rate and --seconds must be positive, --flood-seconds not negative");
    }
    if options.port == 0 {
        let listener = std::net::TcpListener::bind("127.0.0.1:0")?;
        options.port = listener.local_addr()?.port();
    }
    Ok(options)
}

/// A child process killed and reaped on drop.
struct Bridge(Child);

impl Drop for Bridge {
    fn drop(&mut self) {
        // SIGTERM first: the bridge prints its totals.
        let _ = Command::new("kill").arg(self.0.id().to_string()).status();
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn_bridge(direction: &str, prefix: &str, rig: &str, network: [&str; 2]) -> Result<Bridge> {
    let exe = std::env::current_exe()?;
    let bin = exe.with_file_name("semshare-bridge");
    let child = Command::new(&bin)
        .args([
            direction,
            "--prefix",
            prefix,
            "--rig",
            rig,
            "--no-multicast-scouting",
        ])
        .args(network)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .spawn()
        .with_context(|| format!("cannot start {}", bin.display()))?;
    Ok(Bridge(child))
}

type LabelPublisher = Publisher<ipc::Service, [u8], LabelMapHeader>;

/// The daemon's side of the labels services: a publisher and a notifier per camera.
struct Labels {
    ports: Vec<(LabelPublisher, Notifier<ipc::Service>)>,
    labels: Vec<u8>,
    size: (u32, u32),
    _node: Node<ipc::Service>,
}

impl Labels {
    fn new(prefix: &str, rig: &RigName, size: (u32, u32)) -> Result<Labels> {
        let node = create_node(prefix, "bridge-latency")?;
        let len = size.0 as usize * size.1 as usize;
        let mut ports = Vec::new();
        for camera in CameraId::ALL {
            let name = labels_service_name(rig, camera);
            let publisher =
                open_pub_sub_slice::<u8, LabelMapHeader>(&node, &name, &LABELS_SERVICE)?
                    .publisher_builder()
                    .initial_max_slice_len(len)
                    .allocation_strategy(AllocationStrategy::Static)
                    .max_loaned_samples(LABELS_SERVICE.publisher_max_loaned_samples)
                    .create()
                    .map_err(|e| anyhow::anyhow!("publisher on {name}: {e:?}"))?;
            let event = labels_event_service_name(rig, camera);
            let notifier = open_event(&node, &event, &LABELS_EVENT)?
                .notifier_builder()
                .default_event_id(EventId::new(WakeEvent::LabelMapPublished.id()))
                .create()
                .map_err(|e| anyhow::anyhow!("notifier on {event}: {e:?}"))?;
            ports.push((publisher, notifier));
        }
        // Class indices with the blocks and edges of a street scene's map.
        let labels = (0..len)
            .map(|i| ((i / 4096 + i % size.0 as usize / 97) % 6) as u8)
            .collect();
        Ok(Labels {
            ports,
            labels,
            size,
            _node: node,
        })
    }

    fn publish_pair(&self, sequence: u64) -> Result<()> {
        for (camera, (publisher, notifier)) in CameraId::ALL.into_iter().zip(&self.ports) {
            let mut sample = publisher
                .loan_slice_uninit(self.labels.len())
                .map_err(|e| anyhow::anyhow!("loan: {e:?}"))?;
            let now = monotonic_now_ns();
            *sample.user_header_mut() = LabelMapHeader {
                magic: LABEL_MAP_MAGIC,
                version: LABEL_MAP_VERSION,
                sequence,
                capture_timestamp_ns: now,
                receive_timestamp_ns: now,
                inference_start_timestamp_ns: now,
                publish_timestamp_ns: now,
                model_id: 0,
                camera_id: camera.code(),
                width: self.size.0,
                height: self.size.1,
                class_table_id: CLASS_TABLE_ID,
                mode: InferenceMode::LooselyCoupled.code(),
                flags: 0,
                branch_end_timestamp_ns: now,
                join_end_timestamp_ns: now,
            };
            sample
                .write_from_slice(&self.labels)
                .send()
                .map_err(|e| anyhow::anyhow!("send: {e:?}"))?;
            notifier
                .notify()
                .map_err(|e| anyhow::anyhow!("notify: {e:?}"))?;
        }
        Ok(())
    }
}

/// What a receiver saw: per map, (sequence, latency µs, monotonic ns at receipt, bytes).
type Received = Vec<(u64, f64, u64, usize)>;

/// Receives maps on `prefix` until `stop`, after telling `ready` it listens.
fn receive(
    prefix: String,
    rig: RigName,
    stop: Arc<AtomicBool>,
    ready: mpsc::Sender<()>,
) -> Result<Received> {
    let mut planner = PlannerClient::new(&prefix, &rig)?;
    ready.send(()).ok();
    let mut received = Vec::with_capacity(100_000);
    while !stop.load(Ordering::Relaxed) {
        if let Some(map) = planner.wait_any(Duration::from_millis(50))? {
            let now = monotonic_now_ns();
            let header = map.header();
            received.push((
                header.sequence,
                now.saturating_sub(header.publish_timestamp_ns) as f64 / 1e3,
                now,
                map.labels().len() + LabelMapHeader::SIZE,
            ));
        }
    }
    Ok(received)
}

fn main() -> Result<()> {
    let options = parse()?;
    let pid = std::process::id();
    let (prefix_a, prefix_b) = (format!("bb_a_{pid}_"), format!("bb_b_{pid}_"));
    let rig_name = "bridgebench";
    let rig = RigName::new(rig_name)?;
    let endpoint = format!("tcp/127.0.0.1:{}", options.port);

    let labels = Labels::new(&prefix_a, &rig, options.size)?;
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = mpsc::channel();
    let spawn_receiver = |prefix: &str| {
        let (prefix, rig, stop, ready) = (
            prefix.to_owned(),
            rig.clone(),
            Arc::clone(&stop),
            ready_tx.clone(),
        );
        std::thread::spawn(move || receive(prefix, rig, stop, ready))
    };
    let local = spawn_receiver(&prefix_a);
    let _out = spawn_bridge("out", &prefix_a, rig_name, ["--listen", &endpoint])?;
    let _in = spawn_bridge("in", &prefix_b, rig_name, ["--connect", &endpoint])?;
    let remote = spawn_receiver(&prefix_b);
    for _ in 0..2 {
        ready_rx
            .recv_timeout(Duration::from_secs(30))
            .context("a receiver did not start")?;
    }

    // Warm-up, not measured: Zenoh connects the bridges on loopback, the first samples pay
    // their page faults, the routes are set up.
    let period = Duration::from_secs_f64(1.0 / options.rate);
    let mut sequence = 0;
    let warm_end = (WARM_UP_S * options.rate).ceil() as u64;
    // Pairs 1..=warm_end warm up; warm_end+1..=paced_end are measured.
    let mut next = Instant::now();
    let paced_end = warm_end + (options.seconds * options.rate) as u64;
    while sequence < paced_end {
        sequence += 1;
        labels.publish_pair(sequence)?;
        next += period;
        if let Some(wait) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
    }
    std::thread::sleep(Duration::from_millis(500));
    let flood_start_sequence = sequence + 1;
    let flood_start = monotonic_now_ns();
    let flood_until = Instant::now() + Duration::from_secs_f64(options.flood_seconds);
    while Instant::now() < flood_until {
        sequence += 1;
        labels.publish_pair(sequence)?;
    }
    let flood_end = monotonic_now_ns();
    let flood_sent = sequence + 1 - flood_start_sequence;
    std::thread::sleep(Duration::from_millis(1000));
    stop.store(true, Ordering::Relaxed);
    let local = local.join().expect("the local receiver does not panic")?;
    let remote = remote.join().expect("the remote receiver does not panic")?;

    let paced = |received: &Received| -> Vec<f64> {
        received
            .iter()
            .filter(|(s, ..)| *s > warm_end && *s <= paced_end)
            .map(|&(_, latency, ..)| latency)
            .collect()
    };
    let (local_paced, remote_paced) = (paced(&local), paced(&remote));
    let expected = 2 * (paced_end - warm_end) as usize;
    let (Some(l), Some(r)) = (
        Percentiles::of(&local_paced),
        Percentiles::of(&remote_paced),
    ) else {
        bail!(
            "no maps received in the paced phase (local {}, remote {})",
            local_paced.len(),
            remote_paced.len()
        );
    };
    let flood: Vec<_> = remote
        .iter()
        .filter(|(s, ..)| *s >= flood_start_sequence)
        .collect();
    let flood_span_s = flood
        .iter()
        .map(|&&(_, _, at, _)| at)
        .max()
        .map_or(0.0, |last| last.saturating_sub(flood_start) as f64 / 1e9)
        .max((flood_end - flood_start) as f64 / 1e9);
    let flood_maps = flood.len() as f64 / flood_span_s;
    let flood_mb = flood.iter().map(|&&(.., bytes)| bytes as f64).sum::<f64>() / 1e6 / flood_span_s;

    let (w, h) = options.size;
    println!(
        "label maps {w}×{h} ({} B each with the header), both cameras, {} pairs/s for {} s:",
        w as usize * h as usize + LabelMapHeader::SIZE,
        options.rate,
        options.seconds
    );
    println!();
    println!("| path | maps received / sent | p50 µs | p90 µs | p99 µs | max µs |");
    println!("|---|---:|---:|---:|---:|---:|");
    for (name, p) in [
        ("shared memory (planner beside the publisher)", l),
        ("bridge: out → Zenoh TCP loopback → in", r),
    ] {
        println!(
            "| {name} | {} / {expected} | {:.0} | {:.0} | {:.0} | {:.0} |",
            p.count, p.p50, p.p90, p.p99, p.max
        );
    }
    println!(
        "| added by the bridge (p50, p99) | | {:.0} | | {:.0} | |",
        r.p50 - l.p50,
        r.p99 - l.p99
    );
    println!();
    println!(
        "flood ({} s, pairs back to back): {} pairs sent, {} maps out of `in` = {flood_maps:.0} maps/s, {flood_mb:.0} MB/s",
        options.flood_seconds,
        flood_sent,
        flood.len()
    );
    println!(
        "{}",
        serde_json::json!({
            "size": [w, h], "rate": options.rate, "seconds": options.seconds,
            "local_us": l.to_json(), "bridged_us": r.to_json(), "expected_maps": expected,
            "flood": {"pairs_sent": flood_sent, "maps_received": flood.len(), "maps_per_s": flood_maps, "mb_per_s": flood_mb},
        })
    );
    Ok(())
}
