//! `semshare bench`: publish N frame pairs, collect both label maps of each, report latency.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use semshare_client::proto::{
    CameraId, InferenceMode, LabelMapHeader, WaitStrategy, thread_cpu_time_ns,
};
use semshare_client::stats::{BenchReport, Histogram, Percentiles};
use semshare_client::{PlannerClient, SensorClient, catch_termination_signals};

use crate::source::FrameSource;
use crate::{Common, Ended};

#[derive(Debug)]
pub struct Options {
    pub count: u64,
    pub rate: Option<f64>,
    pub timeout: Duration,
    pub json: Option<PathBuf>,
    pub plot: Option<PathBuf>,
    pub wait: WaitStrategy,
}

/// A pair sent whose maps are not all in yet.
#[derive(Debug)]
struct Pending {
    sent_at: Instant,
    /// Per camera: the map's header and when the planner took it.
    received: [Option<(LabelMapHeader, u64)>; 2],
}

fn us(later_ns: u64, earlier_ns: u64) -> f64 {
    later_ns.saturating_sub(earlier_ns) as f64 / 1000.0
}

/// Publishes `options.count` pairs and collects their maps; SIGINT/SIGTERM ends the run at once
/// with the report of the pairs received so far.
pub fn run(common: &Common, frames: &FrameSource, options: Options) -> Result<Ended> {
    // The planner first, so no map of the first pair can be missed.
    let mut planner = PlannerClient::new(&common.prefix, &common.rig)
        .context("cannot open the labels services")?;
    planner.set_wait(options.wait);
    let mut sensor = SensorClient::new(&common.prefix, &common.rig, frames.geometry())
        .context("cannot open the frames service")?;
    // From here on SIGINT/SIGTERM end the run with its summary.
    catch_termination_signals();
    let mut report = BenchReport {
        rate_hz: options.rate,
        resolution: frames.describe(),
        wait: options.wait.name().to_owned(),
        ..BenchReport::default()
    };
    let mut pending: BTreeMap<u64, Pending> = BTreeMap::new();
    let period = options.rate.map(|rate| Duration::from_secs_f64(1.0 / rate));
    eprintln!(
        "bench: {} pairs of {} {} {}, {} wait",
        options.count,
        report.resolution,
        frames.format(),
        period.map_or(String::from("closed loop"), |_| format!(
            "at {} Hz",
            options.rate.unwrap_or(0.0)
        )),
        options.wait
    );
    let start = Instant::now();
    let mut last_received = start;
    let mut ended = Ended::Complete;
    loop {
        let now = Instant::now();
        // Pairs whose labels did not come in time count as dropped.
        pending.retain(|_, p| now.duration_since(p.sent_at) < options.timeout);
        let all_sent = report.frames_sent >= options.count;
        if all_sent && pending.is_empty() {
            break;
        }
        let due = match period {
            _ if all_sent => None,
            Some(period) => Some(start + period.mul_f64(report.frames_sent as f64)),
            None if pending.is_empty() => Some(now),
            None => None,
        };
        if let Some(due) = due
            && due <= now
        {
            let (sent, fill_ns) = frames.publish(&mut sensor, report.frames_sent)?;
            report.fill_us.push(fill_ns as f64 / 1000.0);
            if report.frames_sent == 0 && sent.delivered_to == 0 {
                bail!(
                    "no daemon is subscribed to semshare/{}/frames under prefix {:?}",
                    common.rig,
                    common.prefix
                );
            }
            report.frames_sent += 1;
            pending.insert(
                sent.sequence,
                Pending {
                    sent_at: Instant::now(),
                    received: [None, None],
                },
            );
            continue;
        }
        let wait = match due {
            Some(due) => due.saturating_duration_since(now),
            None => Duration::from_millis(100),
        };
        let cpu_before_ns = thread_cpu_time_ns();
        let waited = planner.wait_any(wait);
        report.receive_cpu_us += thread_cpu_time_ns().saturating_sub(cpu_before_ns) as f64 / 1000.0;
        let map = match waited {
            Ok(Some(map)) => map,
            Ok(None) => continue,
            Err(error) => match error.termination_signal() {
                Some(signal) => {
                    report.interrupted = Some(signal);
                    ended = Ended::Interrupted(signal);
                    break;
                }
                None => return Err(error.into()),
            },
        };
        let header: LabelMapHeader = *map.header();
        let received_ns = map.received_timestamp_ns();
        let camera = map.camera();
        drop(map);
        let Some(pair) = pending.get_mut(&header.sequence) else {
            continue;
        };
        let latency = us(received_ns, header.capture_timestamp_ns);
        match camera {
            CameraId::Cam120 => report.latency_cam120_us.push(latency),
            CameraId::Cam60 => report.latency_cam60_us.push(latency),
        }
        report
            .ipc_in_us
            .push(us(header.receive_timestamp_ns, header.capture_timestamp_ns));
        let branch = us(
            header.branch_end_timestamp_ns,
            header.inference_start_timestamp_ns,
        );
        match camera {
            CameraId::Cam120 => report.cam120_branch_us.push(branch),
            CameraId::Cam60 => report.cam60_branch_us.push(branch),
        }
        report.labels_write_us.push(us(
            header.publish_timestamp_ns,
            header.join_end_timestamp_ns,
        ));
        report
            .ipc_out_us
            .push(us(received_ns, header.publish_timestamp_ns));
        if report.mode.is_empty() {
            report.mode = InferenceMode::from_code(header.mode)
                .map_or_else(|| format!("code {}", header.mode), |m| m.name().to_owned());
        }
        pair.received[camera.index()] = Some((header, received_ns));
        if let [Some((cam120, received120)), Some((cam60, received60))] = pair.received {
            // The join starts when the later branch is done.
            let branches_done = cam120
                .branch_end_timestamp_ns
                .max(cam60.branch_end_timestamp_ns);
            let join_end = cam120
                .join_end_timestamp_ns
                .max(cam60.join_end_timestamp_ns);
            report.join_us.push(us(join_end, branches_done));
            // The pair waits until its first branch starts (serial, CAM-60's later start is
            // CAM-120's branch, not a wait).
            let first_start = cam120
                .inference_start_timestamp_ns
                .min(cam60.inference_start_timestamp_ns);
            report
                .queue_us
                .push(us(first_start, header.receive_timestamp_ns));
            report
                .latency_us
                .push(us(received120.max(received60), header.capture_timestamp_ns));
            report.frames_received += 1;
            pending.remove(&header.sequence);
            last_received = Instant::now();
        }
    }
    report.elapsed_s = last_received.duration_since(start).as_secs_f64();
    print_report(&report);
    if let Some(path) = &options.json {
        let text = serde_json::to_string_pretty(&report.to_json())?;
        std::fs::write(path, text + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    if let (Some(path), Some(histogram)) = (&options.plot, Histogram::of(&report.latency_us)) {
        let p = Percentiles::of(&report.latency_us);
        let marks: Vec<(&str, f64)> =
            p.map_or(Vec::new(), |p| vec![("p50", p.p50), ("p99", p.p99)]);
        let title = format!(
            "capture → labels latency, {} ({} pairs)",
            report.resolution, report.frames_received
        );
        std::fs::write(path, histogram.to_svg(&title, "µs", &marks))
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(ended)
}

fn print_report(report: &BenchReport) {
    let line = |name: &str, samples: &[f64]| match Percentiles::of(samples) {
        Some(p) => println!(
            "{name:<22} p50 {:>9.1}  p90 {:>9.1}  p99 {:>9.1}  max {:>9.1} µs",
            p.p50, p.p90, p.p99, p.max
        ),
        None => println!("{name:<22} no samples"),
    };
    line("capture→labels (pair)", &report.latency_us);
    line("capture→labels cam120", &report.latency_cam120_us);
    line("capture→labels cam60", &report.latency_cam60_us);
    line("fill (sensor)", &report.fill_us);
    line("ipc in", &report.ipc_in_us);
    line("queue", &report.queue_us);
    line("cam120 branch", &report.cam120_branch_us);
    line("cam60 branch", &report.cam60_branch_us);
    line("join", &report.join_us);
    line("labels write", &report.labels_write_us);
    line("ipc out", &report.ipc_out_us);
    match report.receive_cpu_us_per_pair() {
        Some(cpu_us) => println!(
            "{:<22} {cpu_us:>9.1} µs per pair ({} wait)",
            "receive CPU", report.wait
        ),
        None => println!("{:<22} no pairs ({} wait)", "receive CPU", report.wait),
    }
    if let Some([first, middle, last]) = report.latency_p50_by_third_us() {
        println!(
            "{:<22} {:>9.1} {:>9.1} {:>9.1} ms (p50 of each third of the run: growth {:.2}×)",
            "latency by third",
            first / 1000.0,
            middle / 1000.0,
            last / 1000.0,
            last / first
        );
    }
    println!(
        "mode {}  sent {}  received {}  dropped {}  throughput {:.2} pairs/s{}",
        if report.mode.is_empty() {
            "?"
        } else {
            &report.mode
        },
        report.frames_sent,
        report.frames_received,
        report.dropped(),
        report.throughput_fps(),
        report
            .interrupted
            .map_or(String::new(), |signal| format!("  interrupted by {signal}"))
    );
    if let Some(histogram) = Histogram::of(&report.latency_us) {
        println!("capture→labels latency histogram:");
        print!("{}", histogram.to_text("µs", 50));
    }
}
