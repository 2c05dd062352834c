//! `semshared serve --metrics`: the Prometheus endpoint scraped and parsed by the Python
//! `prometheus-client` OpenMetrics parser while valid and bad pairs are sent, and `/ready`
//! flipping with a silent sensor.

use std::time::{Duration, Instant};

use semshare_proto::{CameraId, RigName};

use crate::serve_support::*;

/// What one scrape saw.
struct Scrape {
    live: u64,
    ready: (u64, String),
    content_type: String,
    samples: serde_json::Map<String, serde_json::Value>,
}

impl Scrape {
    fn of(base: &str) -> Scrape {
        let mut command = python();
        command
            .arg(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/tests/serve/scrape_metrics.py"
            ))
            .arg(base);
        let output = run_with_patience(command, "scrape_metrics.py");
        assert!(
            output.status.success(),
            "scrape_metrics.py failed:\n{}",
            String::from_utf8_lossy(&output.stderr)
        );
        let value: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
        Scrape {
            live: value["/live"]["status"].as_u64().unwrap(),
            ready: (
                value["/ready"]["status"].as_u64().unwrap(),
                value["/ready"]["body"].as_str().unwrap().to_owned(),
            ),
            content_type: value["/metrics"]["content_type"]
                .as_str()
                .unwrap()
                .to_owned(),
            samples: value["/metrics"]["samples"].as_object().unwrap().clone(),
        }
    }

    /// The value of the sample `key` (name with its labels, sorted, as the script writes them).
    fn value(&self, key: &str) -> f64 {
        self.samples
            .get(key)
            .and_then(serde_json::Value::as_f64)
            .unwrap_or_else(|| panic!("no sample {key} among {:?}", self.samples.keys()))
    }
}

/// A free TCP port on loopback (bound and released; the daemon binds it right after).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[test]
fn metrics_count_the_pairs_and_ready_flips_with_a_silent_sensor() {
    let prefix = unique_prefix("metrics");
    let rig_name = "metrics";
    let port = free_port();
    // Long enough for the scrapes (a Python process each) between the last pair and `/ready`.
    let timeout_ms = 5000;
    let text = format!(
        "{}[metrics]\nlisten = \"127.0.0.1:{port}\"\n",
        config_text(&prefix, rig_name, timeout_ms)
    );
    let daemon = DaemonProcess::start_with_config(&prefix, &text);
    let base = format!("http://127.0.0.1:{port}");
    let before = Scrape::of(&base);
    assert_eq!(before.live, 200);
    assert!(
        before
            .content_type
            .starts_with("application/openmetrics-text"),
        "{}",
        before.content_type
    );
    assert_eq!(before.value("semshare_up"), 1.0);
    assert_eq!(before.value("semshare_frames_received_total"), 0.0);
    let model = before
        .samples
        .keys()
        .find(|key| key.starts_with("semshare_model_info{"))
        .expect("semshare_model_info");
    assert!(model.contains("mode=\"baseline\""), "{model}");

    let rig = RigName::new(rig_name).unwrap();
    let node = node(&prefix);
    let planner = Planner::new(&node, &rig);
    let mut rng = Rng(0x5eed);
    let (_, probe) = valid_pair(0, &mut rng);
    let sensor = Sensor::new(&node, &rig, probe.len());
    let (valid, bad) = (5u64, 3u64);
    let mut sequence = 0;
    for _ in 0..valid {
        sequence += 1;
        let (header, payload) = valid_pair(sequence, &mut rng);
        sensor.publish(header, &payload);
        planner.receive(CameraId::Cam120, sequence);
        planner.receive(CameraId::Cam60, sequence);
    }
    let monitor = Monitor::new(&node, &rig);
    for _ in 0..bad {
        sequence += 1;
        let (mut header, payload) = valid_pair(sequence, &mut rng);
        header.magic ^= 1;
        sensor.publish(header, &payload);
        // One at a time: a pair sent before the daemon took the last is superseded, not received.
        assert_eq!(monitor.next_rejection().sequence, sequence);
    }
    // A pair sent while the sensor is active: ready.
    let deadline = Instant::now() + PATIENCE;
    let during = loop {
        let scrape = Scrape::of(&base);
        if scrape.value("semshare_frames_received_total") == (valid + bad) as f64 {
            break scrape;
        }
        assert!(
            Instant::now() < deadline,
            "the received counter never reached {}",
            valid + bad
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(during.ready.0, 200, "{}", during.ready.1);
    assert_eq!(
        during.value("semshare_frames_processed_total"),
        valid as f64
    );
    assert_eq!(
        during.value("semshare_frames_rejected_total{reason=\"bad_magic\"}"),
        bad as f64
    );
    assert_eq!(
        during.value("semshare_frames_rejected_total{reason=\"image_out_of_bounds\"}"),
        0.0
    );
    assert_eq!(
        during.value("semshare_frames_dropped_total{cause=\"failed\"}"),
        0.0
    );
    assert_eq!(
        during.value("semshare_pair_latency_seconds_count"),
        valid as f64
    );
    assert!(during.value("semshare_pair_latency_seconds_sum") > 0.0);
    assert_eq!(
        during.value("semshare_stage_seconds_count{camera=\"cam60\",stage=\"branch\"}"),
        valid as f64
    );

    // No pair for longer than the sensor timeout: not ready, and why.
    std::thread::sleep(Duration::from_millis(timeout_ms + 400));
    let silent = Scrape::of(&base);
    assert_eq!(silent.ready.0, 503);
    assert!(
        silent.ready.1.contains("sensor silent"),
        "{}",
        silent.ready.1
    );
    assert_eq!(silent.live, 200);
    drop(daemon);
}
