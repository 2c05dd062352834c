//! Prometheus metrics and health over HTTP (`metrics.listen`, `semshared serve --metrics`):
//! `/metrics` in the OpenMetrics text format (`prometheus-client`), `/live` and `/ready`
//! (`tiny_http`, one thread, off by default).
//!
//! The IPC thread updates [`Metrics`] where it updates the heartbeat, so the two always agree;
//! the HTTP thread only reads. Updates are atomic adds (histograms take a short lock), no
//! allocation after the first pair.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;
use semshare_proto::{CameraId, LabelMapHeader, RejectReason};

/// One label, e.g. `("reason", "bad_magic")`.
type Label = [(&'static str, &'static str); 1];
/// The labels of a per-stage histogram: `stage` and `camera`.
type StageLabels = [(&'static str, &'static str); 2];
/// The labels of `semshare_model_info`: `mode` and `model_id`.
type ModelLabels = [(&'static str, String); 2];
/// Latency buckets, seconds: 0.1 ms … ~3.3 s, ×2.
fn latency_buckets() -> Histogram {
    Histogram::new(exponential_buckets(1e-4, 2.0, 16))
}

/// A stamp of a label map's header.
type Stamp = fn(&LabelMapHeader) -> u64;

/// The stages of a pair between two stamps of its label map's header (proto/README.md), in
/// order: name, start stamp, end stamp.
const STAGES: [(&str, Stamp, Stamp); 5] = [
    (
        "transport",
        |h| h.capture_timestamp_ns,
        |h| h.receive_timestamp_ns,
    ),
    (
        "queue",
        |h| h.receive_timestamp_ns,
        |h| h.inference_start_timestamp_ns,
    ),
    (
        "branch",
        |h| h.inference_start_timestamp_ns,
        |h| h.branch_end_timestamp_ns,
    ),
    (
        "join",
        |h| h.branch_end_timestamp_ns,
        |h| h.join_end_timestamp_ns,
    ),
    (
        "publish",
        |h| h.join_end_timestamp_ns,
        |h| h.publish_timestamp_ns,
    ),
];

/// Why a pair the sensor sent has no labels (besides rejection).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DropCause {
    /// A newer pair overtook it before the daemon took it (latest frame wins).
    Superseded = 0,
    /// The daemon took it, but a branch or the join failed (no labels for at least one camera).
    Failed = 1,
}

impl DropCause {
    const ALL: [DropCause; 2] = [DropCause::Superseded, DropCause::Failed];

    fn name(self) -> &'static str {
        match self {
            DropCause::Superseded => "superseded",
            DropCause::Failed => "failed",
        }
    }
}

/// Every metric of the daemon, and what `/ready` answers.
///
/// The members of each labelled family are created at start and kept here as handles (they
/// share their values with the registry's family), so that an update on the IPC thread is an
/// atomic add or a histogram's short lock, without hashing a label set per pair.
#[derive(Debug)]
pub struct Metrics {
    registry: Registry,
    received: Counter,
    processed: Counter,
    /// `semshare_frames_rejected_total{reason}`, in [`RejectReason::ALL`] order.
    rejected: [Counter; RejectReason::ALL.len()],
    /// `semshare_frames_dropped_total{cause}`, in [`DropCause::ALL`] order.
    dropped: [Counter; DropCause::ALL.len()],
    pair_latency: Histogram,
    /// `semshare_stage_seconds{stage, camera}`, by [`CameraId::index`], then in [`STAGES`] order.
    stages: [[Histogram; STAGES.len()]; 2],
    model: Family<ModelLabels, Gauge>,
    up: Gauge,
    /// The model is loaded and warmed up, the ports are open ("ready" was logged).
    serving: AtomicBool,
    /// The heartbeat's `sensor_silent`.
    sensor_silent: AtomicBool,
    /// Shutdown requested: draining.
    stopping: AtomicBool,
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics::new()
    }
}

impl Metrics {
    /// Every metric at zero, registered; `semshare_up` is 1.
    pub fn new() -> Metrics {
        let mut registry = Registry::default();
        let received = Counter::default();
        let processed = Counter::default();
        let rejected = Family::<Label, Counter>::default();
        let dropped = Family::<Label, Counter>::default();
        let pair_latency = latency_buckets();
        let stages = Family::<StageLabels, Histogram, fn() -> Histogram>::new_with_constructor(
            latency_buckets,
        );
        let model = Family::<ModelLabels, Gauge>::default();
        let up = Gauge::default();
        up.set(1);
        // Every label value exists from the start, so a rate over it is defined at once.
        let rejected_by_reason = RejectReason::ALL
            .map(|reason| rejected.get_or_create(&[("reason", reason.name())]).clone());
        let dropped_by_cause =
            DropCause::ALL.map(|cause| dropped.get_or_create(&[("cause", cause.name())]).clone());
        let stage_histograms = CameraId::ALL.map(|camera| {
            STAGES.map(|(stage, _, _)| {
                stages
                    .get_or_create(&[("stage", stage), ("camera", camera_name(camera))])
                    .clone()
            })
        });
        registry.register(
            "semshare_frames_received",
            "Frame pairs the daemon took from the frames service",
            received.clone(),
        );
        registry.register(
            "semshare_frames_processed",
            "Frame pairs whose two label maps were published",
            processed.clone(),
        );
        registry.register(
            "semshare_frames_rejected",
            "Frame pairs refused by validation, by reason (proto/README.md, reject reasons)",
            rejected.clone(),
        );
        registry.register(
            "semshare_frames_dropped",
            "Frame pairs sent that got no labels: superseded (a newer pair overtook it before \
             it was taken) or failed (taken, a branch or the join failed)",
            dropped.clone(),
        );
        registry.register(
            "semshare_pair_latency_seconds",
            "CAM-120 capture to the later of the pair's two label maps published",
            pair_latency.clone(),
        );
        registry.register(
            "semshare_stage_seconds",
            "Time between two stamps of a label map's header: transport (capture to receive), \
             queue (receive to inference start), branch, join, publish",
            stages.clone(),
        );
        registry.register(
            "semshare_model_info",
            "1 for the model being served (its mode and the model_id of its label maps)",
            model.clone(),
        );
        registry.register("semshare_up", "1 while the daemon runs", up.clone());
        Metrics {
            registry,
            received,
            processed,
            rejected: rejected_by_reason,
            dropped: dropped_by_cause,
            pair_latency,
            stages: stage_histograms,
            model,
            up,
            serving: AtomicBool::new(false),
            sensor_silent: AtomicBool::new(false),
            stopping: AtomicBool::new(false),
        }
    }

    /// Sets `semshare_model_info{mode, model_id}` to 1 (once the model is known).
    /// After a reload the series of the model before is removed: one series, the model serving.
    pub fn set_model(&self, mode: &'static str, model_id: u64) {
        self.model.clear();
        self.model
            .get_or_create(&[
                ("mode", mode.to_owned()),
                ("model_id", format!("{model_id:016x}")),
            ])
            .set(1);
    }

    /// A pair was taken from the frames service.
    pub fn received(&self) {
        self.received.inc();
    }

    /// A pair was refused by validation.
    pub fn rejected(&self, reason: RejectReason) {
        // Codes are 1-based positions in `RejectReason::ALL`.
        self.rejected[reason.code() as usize - 1].inc();
    }

    /// `count` pairs got no labels for `cause`.
    pub fn dropped(&self, cause: DropCause, count: u64) {
        self.dropped[cause as usize].inc_by(count);
    }

    /// Both label maps of a pair were published, with these headers (CAM-120, CAM-60).
    pub fn processed(&self, headers: &[LabelMapHeader; 2]) {
        self.processed.inc();
        let capture = headers[CameraId::Cam120.index()].capture_timestamp_ns;
        let published = headers[0]
            .publish_timestamp_ns
            .max(headers[1].publish_timestamp_ns);
        self.pair_latency
            .observe(seconds(published.saturating_sub(capture)));
        for (histograms, header) in self.stages.iter().zip(headers) {
            for (histogram, (_, start, end)) in histograms.iter().zip(STAGES) {
                histogram.observe(seconds(end(header).saturating_sub(start(header))));
            }
        }
    }

    /// The daemon is ready: model loaded and warmed up, ports open.
    pub fn set_serving(&self) {
        self.serving.store(true, Ordering::Release);
    }

    /// The heartbeat's `sensor_silent` changed.
    pub fn set_sensor_silent(&self, silent: bool) {
        self.sensor_silent.store(silent, Ordering::Release);
    }

    /// Shutdown was requested: no longer ready, and `semshare_up` 0.
    pub fn set_stopping(&self) {
        self.stopping.store(true, Ordering::Release);
        self.up.set(0);
    }

    /// `Ok` when ready, else why not (the body of a 503).
    pub fn readiness(&self) -> Result<(), &'static str> {
        if self.stopping.load(Ordering::Acquire) {
            Err("shutting down: draining the pairs in flight")
        } else if !self.serving.load(Ordering::Acquire) {
            Err("starting: the model is loading or warming up")
        } else if self.sensor_silent.load(Ordering::Acquire) {
            Err("sensor silent: no frame pair within ipc.sensor_timeout_ms")
        } else {
            Ok(())
        }
    }

    /// The OpenMetrics text of every metric.
    pub fn encode(&self) -> String {
        let mut text = String::new();
        encode(&mut text, &self.registry).expect("writing to a String cannot fail");
        text
    }
}

fn camera_name(camera: CameraId) -> &'static str {
    match camera {
        CameraId::Cam120 => "cam120",
        CameraId::Cam60 => "cam60",
    }
}

fn seconds(ns: u64) -> f64 {
    ns as f64 * 1e-9
}

/// Why the metrics server did not start.
#[derive(Debug, thiserror::Error)]
#[error("cannot serve metrics on {addr} (`metrics.listen`, --metrics): {reason}")]
pub struct MetricsServerError {
    /// The address asked for.
    pub addr: SocketAddr,
    /// What the OS said.
    pub reason: String,
}

/// The HTTP thread serving `/metrics`, `/live` and `/ready`; stops when dropped.
#[derive(Debug)]
pub struct MetricsServer {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl MetricsServer {
    /// Binds `addr` (port 0: any free port, see [`MetricsServer::addr`]) and serves `metrics`
    /// from a thread of its own.
    pub fn start(
        addr: SocketAddr,
        metrics: Arc<Metrics>,
    ) -> Result<MetricsServer, MetricsServerError> {
        let server = tiny_http::Server::http(addr).map_err(|err| MetricsServerError {
            addr,
            reason: err.to_string(),
        })?;
        let bound = server
            .server_addr()
            .to_ip()
            .ok_or_else(|| MetricsServerError {
                addr,
                reason: "not an IP address".into(),
            })?;
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let stop = Arc::clone(&stop);
            std::thread::Builder::new()
                .name("semshare-metrics".into())
                .spawn(move || serve(&server, &metrics, &stop))
                .map_err(|err| MetricsServerError {
                    addr,
                    reason: format!("cannot start its thread: {err}"),
                })?
        };
        tracing::info!(addr = %bound, "metrics at http://{bound}/metrics, health at /live and /ready");
        Ok(MetricsServer {
            stop,
            thread: Some(thread),
        })
    }
}

impl Drop for MetricsServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// Answers requests until `stop` is set (checked every 100 ms).
fn serve(server: &tiny_http::Server, metrics: &Metrics, stop: &AtomicBool) {
    while !stop.load(Ordering::Acquire) {
        let request = match server.recv_timeout(Duration::from_millis(100)) {
            Ok(Some(request)) => request,
            Ok(None) => continue,
            Err(err) => {
                tracing::warn!(%err, "metrics server: cannot receive a request");
                continue;
            }
        };
        let (status, content_type, body) = respond(request.method(), request.url(), metrics);
        let header = tiny_http::Header::from_bytes("Content-Type", content_type)
            .expect("a valid static header");
        let response = tiny_http::Response::from_string(body)
            .with_status_code(status)
            .with_header(header);
        if let Err(err) = request.respond(response) {
            tracing::debug!(%err, "metrics server: the client went away");
        }
    }
}

/// Status code, content type and body for a request.
fn respond(
    method: &tiny_http::Method,
    url: &str,
    metrics: &Metrics,
) -> (u16, &'static str, String) {
    const TEXT: &str = "text/plain; charset=utf-8";
    if *method != tiny_http::Method::Get && *method != tiny_http::Method::Head {
        return (405, TEXT, "only GET and HEAD\n".into());
    }
    let path = url.split('?').next().unwrap_or(url);
    match path {
        "/metrics" => (
            200,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
            metrics.encode(),
        ),
        "/live" => (200, TEXT, "live\n".into()),
        "/ready" => match metrics.readiness() {
            Ok(()) => (200, TEXT, "ready\n".into()),
            Err(reason) => (503, TEXT, format!("not ready: {reason}\n")),
        },
        _ => (
            404,
            TEXT,
            "not found: try /metrics, /live or /ready\n".into(),
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(camera: CameraId, base: u64) -> LabelMapHeader {
        LabelMapHeader {
            camera_id: camera.code(),
            capture_timestamp_ns: base,
            receive_timestamp_ns: base + 1_000_000,
            inference_start_timestamp_ns: base + 2_000_000,
            branch_end_timestamp_ns: base + 30_000_000,
            join_end_timestamp_ns: base + 40_000_000,
            publish_timestamp_ns: base + 41_000_000,
            ..LabelMapHeader::default()
        }
    }

    #[test]
    fn counters_and_histograms_appear_in_the_text() {
        let metrics = Metrics::new();
        metrics.set_model("loosely", 0xfeed);
        metrics.received();
        metrics.received();
        metrics.rejected(RejectReason::BadMagic);
        metrics.dropped(DropCause::Superseded, 3);
        metrics.processed(&[
            header(CameraId::Cam120, 0),
            header(CameraId::Cam60, 500_000),
        ]);
        let text = metrics.encode();
        for line in [
            "semshare_frames_received_total 2",
            "semshare_frames_processed_total 1",
            "semshare_frames_rejected_total{reason=\"bad_magic\"} 1",
            "semshare_frames_rejected_total{reason=\"images_overlap\"} 0",
            "semshare_frames_dropped_total{cause=\"superseded\"} 3",
            "semshare_frames_dropped_total{cause=\"failed\"} 0",
            "semshare_pair_latency_seconds_count 1",
            "semshare_pair_latency_seconds_sum 0.0415",
            "semshare_stage_seconds_count{stage=\"branch\",camera=\"cam60\"} 1",
            "semshare_model_info{mode=\"loosely\",model_id=\"000000000000feed\"} 1",
            "semshare_up 1",
        ] {
            assert!(
                text.lines().any(|l| l == line),
                "no line {line:?} in\n{text}"
            );
        }
        assert!(text.ends_with("# EOF\n"));
    }

    #[test]
    fn readiness_follows_startup_the_sensor_and_shutdown() {
        let metrics = Metrics::new();
        assert!(metrics.readiness().unwrap_err().contains("starting"));
        metrics.set_serving();
        assert_eq!(metrics.readiness(), Ok(()));
        metrics.set_sensor_silent(true);
        assert!(metrics.readiness().unwrap_err().contains("sensor silent"));
        metrics.set_sensor_silent(false);
        assert_eq!(metrics.readiness(), Ok(()));
        metrics.set_stopping();
        assert!(metrics.readiness().unwrap_err().contains("shutting down"));
        assert!(metrics.encode().lines().any(|l| l == "semshare_up 0"));
    }

    #[test]
    fn routes() {
        let metrics = Metrics::new();
        let get = tiny_http::Method::Get;
        assert_eq!(respond(&get, "/live", &metrics).0, 200);
        assert_eq!(respond(&get, "/ready", &metrics).0, 503);
        assert_eq!(respond(&get, "/metrics?x=1", &metrics).0, 200);
        assert_eq!(respond(&get, "/nope", &metrics).0, 404);
        assert_eq!(
            respond(&tiny_http::Method::Post, "/metrics", &metrics).0,
            405
        );
    }
}
