//! Latency statistics: nearest-rank percentiles, a log-scale histogram (text and SVG), and the
//! JSON report of `semshare bench`.

use core::fmt::Write as _;

use serde_json::{Value, json};

use crate::TerminationSignal;

/// Percentiles of a set of samples, in the samples' unit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Percentiles {
    /// Samples.
    pub count: usize,
    /// Smallest sample.
    pub min: f64,
    /// Median (nearest rank).
    pub p50: f64,
    /// 90th percentile (nearest rank).
    pub p90: f64,
    /// 99th percentile (nearest rank).
    pub p99: f64,
    /// Largest sample.
    pub max: f64,
    /// Arithmetic mean.
    pub mean: f64,
}

impl Percentiles {
    /// The percentiles of `samples` (any order; NaNs sort last); `None` if there are none.
    pub fn of(samples: &[f64]) -> Option<Percentiles> {
        if samples.is_empty() {
            return None;
        }
        let mut sorted = samples.to_vec();
        sorted.sort_by(f64::total_cmp);
        Some(Percentiles {
            count: sorted.len(),
            min: sorted[0],
            p50: nearest_rank(&sorted, 50.0),
            p90: nearest_rank(&sorted, 90.0),
            p99: nearest_rank(&sorted, 99.0),
            max: sorted[sorted.len() - 1],
            mean: sorted.iter().sum::<f64>() / sorted.len() as f64,
        })
    }

    /// `{"p50", "p90", "p99", "max", "min", "mean", "count"}`.
    pub fn to_json(&self) -> Value {
        json!({
            "p50": self.p50,
            "p90": self.p90,
            "p99": self.p99,
            "max": self.max,
            "min": self.min,
            "mean": self.mean,
            "count": self.count,
        })
    }
}

/// The nearest-rank `percent` percentile of sorted, non-empty `sorted`: the smallest sample
/// with at least `percent`% of the samples at or below it.
pub fn nearest_rank(sorted: &[f64], percent: f64) -> f64 {
    let rank = (percent / 100.0 * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// The median of `samples`, `None` if empty.
pub fn median(samples: &[f64]) -> Option<f64> {
    Percentiles::of(samples).map(|p| p.p50)
}

/// A histogram with logarithmic bins (4 per octave) over positive samples.
#[derive(Clone, Debug, PartialEq)]
pub struct Histogram {
    /// `(lower edge, upper edge, count)` per bin, ascending, covering min..=max.
    pub bins: Vec<(f64, f64, usize)>,
}

const BINS_PER_OCTAVE: f64 = 4.0;

impl Histogram {
    /// Bins `samples` (values ≤ 0 go into the first bin); `None` if empty.
    pub fn of(samples: &[f64]) -> Option<Histogram> {
        let stats = Percentiles::of(samples)?;
        let floor = stats.min.max(1e-9);
        let first = (floor.log2() * BINS_PER_OCTAVE).floor() as i64;
        let last = (stats.max.max(floor).log2() * BINS_PER_OCTAVE).floor() as i64;
        let edge = |index: i64| 2f64.powf(index as f64 / BINS_PER_OCTAVE);
        let mut bins: Vec<(f64, f64, usize)> =
            (first..=last).map(|i| (edge(i), edge(i + 1), 0)).collect();
        for &sample in samples {
            let index = (sample.max(floor).log2() * BINS_PER_OCTAVE).floor() as i64;
            let slot = (index - first).clamp(0, bins.len() as i64 - 1) as usize;
            bins[slot].2 += 1;
        }
        Some(Histogram { bins })
    }

    /// One line per bin: range, count and a bar of `#` scaled to `width` characters.
    pub fn to_text(&self, unit: &str, width: usize) -> String {
        let peak = self.bins.iter().map(|b| b.2).max().unwrap_or(0).max(1);
        let mut text = String::new();
        for &(low, high, count) in &self.bins {
            let bar = "#".repeat((count * width).div_ceil(peak));
            let _ = writeln!(text, "{low:>10.1} – {high:>10.1} {unit} | {count:>6} {bar}");
        }
        text
    }

    /// The histogram as a standalone SVG bar chart titled `title`, x in `unit` (log scale).
    pub fn to_svg(&self, title: &str, unit: &str, marks: &[(&str, f64)]) -> String {
        let (width, height, margin) = (800.0, 400.0, 60.0);
        let plot_w = width - 2.0 * margin;
        let plot_h = height - 2.0 * margin;
        let peak = self.bins.iter().map(|b| b.2).max().unwrap_or(0).max(1) as f64;
        let n = self.bins.len().max(1) as f64;
        let bar_w = plot_w / n;
        let low_log = self.bins.first().map_or(0.0, |b| b.0.log2());
        let high_log = self.bins.last().map_or(1.0, |b| b.1.log2());
        let x_of = |value: f64| {
            margin + (value.max(1e-9).log2() - low_log) / (high_log - low_log).max(1e-9) * plot_w
        };
        let mut svg = String::new();
        let _ = writeln!(
            svg,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" viewBox="0 0 {width} {height}" font-family="sans-serif" font-size="12">"#
        );
        let _ = writeln!(
            svg,
            r#"<rect width="{width}" height="{height}" fill="white"/><text x="{}" y="24" text-anchor="middle" font-size="16">{}</text>"#,
            width / 2.0,
            escape(title)
        );
        for (i, &(low, high, count)) in self.bins.iter().enumerate() {
            let h = count as f64 / peak * plot_h;
            let x = margin + i as f64 * bar_w;
            let _ = writeln!(
                svg,
                r##"<rect x="{x:.1}" y="{:.1}" width="{:.1}" height="{h:.1}" fill="#4878a8"><title>{low:.1}–{high:.1} {}: {count}</title></rect>"##,
                margin + plot_h - h,
                (bar_w - 1.0).max(0.5),
                escape(unit)
            );
        }
        // Axes, tick labels at every fourth bin edge (each octave), the peak count.
        let base = margin + plot_h;
        let _ = writeln!(
            svg,
            r#"<line x1="{margin}" y1="{base}" x2="{}" y2="{base}" stroke="black"/><line x1="{margin}" y1="{margin}" x2="{margin}" y2="{base}" stroke="black"/>"#,
            margin + plot_w
        );
        for (i, &(low, _, _)) in self.bins.iter().enumerate().step_by(4) {
            let x = margin + i as f64 * bar_w;
            let _ = writeln!(
                svg,
                r#"<text x="{x:.1}" y="{:.1}" text-anchor="middle">{low:.0}</text>"#,
                base + 16.0
            );
        }
        let _ = writeln!(
            svg,
            r#"<text x="{}" y="{}" text-anchor="middle">{}</text><text x="{}" y="{}" text-anchor="end">{peak}</text><text x="{}" y="{base}" text-anchor="end">0</text>"#,
            width / 2.0,
            height - 12.0,
            escape(&format!("{unit} (log scale)")),
            margin - 4.0,
            margin + 4.0,
            margin - 4.0
        );
        for &(label, value) in marks {
            let x = x_of(value);
            let _ = writeln!(
                svg,
                r##"<line x1="{x:.1}" y1="{margin}" x2="{x:.1}" y2="{base}" stroke="#c03030" stroke-dasharray="4 3"/><text x="{x:.1}" y="{:.1}" text-anchor="middle" fill="#c03030">{} {value:.0}</text>"##,
                margin - 6.0,
                escape(label)
            );
        }
        svg.push_str("</svg>\n");
        svg
    }
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// What one `semshare bench` run measured. Latencies in µs, stages in ms.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BenchReport {
    /// Capture → both label maps received, per completed pair, µs.
    pub latency_us: Vec<f64>,
    /// Capture → label map received, per map of CAM-120, µs.
    pub latency_cam120_us: Vec<f64>,
    /// Capture → label map received, per map of CAM-60, µs.
    pub latency_cam60_us: Vec<f64>,
    /// The sensor's fill of the loaned sample (first byte written → last byte written), per
    /// pair, µs; before the capture stamp, so in no other stage.
    pub fill_us: Vec<f64>,
    /// Daemon receive − capture, per map, µs: header, send, notify and the daemon's wake-up.
    pub ipc_in_us: Vec<f64>,
    /// The earlier of the pair's two branch starts − daemon receive, per pair, µs.
    pub queue_us: Vec<f64>,
    /// Branch end − inference start, per CAM-120 map, µs: the segmentation network.
    pub cam120_branch_us: Vec<f64>,
    /// Branch end − inference start, per CAM-60 map, µs: the light CNN (the segmentation
    /// network in the baseline).
    pub cam60_branch_us: Vec<f64>,
    /// Join end − the later of the pair's two branch ends, per pair, µs: sharing and fusion,
    /// with any wait for the join stage (0 in the baseline, which shares nothing).
    pub join_us: Vec<f64>,
    /// Publish − join end, per map, µs: the label write (upsample + argmax into the loaned
    /// sample), waiting for a label loan, and the hand-over to the IPC thread.
    pub labels_write_us: Vec<f64>,
    /// Client receive − publish, per map, µs.
    pub ipc_out_us: Vec<f64>,
    /// Frame pairs published.
    pub frames_sent: u64,
    /// Frame pairs with both label maps received.
    pub frames_received: u64,
    /// Seconds from the first publish to the last map received.
    pub elapsed_s: f64,
    /// The requested rate, `None` for closed loop.
    pub rate_hz: Option<f64>,
    /// `WIDTHxHEIGHT` of the frames.
    pub resolution: String,
    /// The daemon's inference mode as its label maps name it (`baseline`, `loosely`,
    /// `tightly`); empty before the first map.
    pub mode: String,
    /// The planner's wait strategy (`block`, `backoff`, `spin`, `predictive`).
    pub wait: String,
    /// CPU time the receiving thread spent in the planner's waits (polling, spinning, the
    /// wake-ups and receives), summed over the run, µs.
    pub receive_cpu_us: f64,
    /// The signal that ended the run early, if one did; pairs in flight then count as dropped.
    pub interrupted: Option<TerminationSignal>,
}

impl BenchReport {
    /// Pairs sent whose labels never (completely) arrived.
    pub fn dropped(&self) -> u64 {
        self.frames_sent.saturating_sub(self.frames_received)
    }

    /// [`BenchReport::receive_cpu_us`] per completed pair; `None` without one.
    pub fn receive_cpu_us_per_pair(&self) -> Option<f64> {
        (self.frames_received > 0).then(|| self.receive_cpu_us / self.frames_received as f64)
    }

    /// The median pair latency (µs) of each third of the run, in the order the pairs completed:
    /// a latency that grows over an open-loop run (a queue building up) shows as a last third
    /// above the first. `None` with fewer than three pairs.
    pub fn latency_p50_by_third_us(&self) -> Option<[f64; 3]> {
        let n = self.latency_us.len();
        if n < 3 {
            return None;
        }
        let third = |k: usize| median(&self.latency_us[k * n / 3..(k + 1) * n / 3]);
        Some([third(0)?, third(1)?, third(2)?])
    }

    /// Completed pairs per second.
    pub fn throughput_fps(&self) -> f64 {
        if self.elapsed_s > 0.0 {
            self.frames_received as f64 / self.elapsed_s
        } else {
            0.0
        }
    }

    /// The report as JSON: `latency_us`, `fill_us`, `ipc_in_us`, `ipc_out_us` (percentile
    /// objects, `null` without samples), `latency_by_camera_us`, `stages_ms` (per-stage
    /// medians: `fill`, `ipc_in`, `queue`, `cam120_branch`, `cam60_branch`, `join`,
    /// `labels_write`, `ipc_out`, `total`), `throughput_fps`, `frames_sent`, `frames_received`,
    /// `dropped`, `rate_hz`, `resolution`, `mode`, `elapsed_s`, `wait`,
    /// `receive_cpu_us_per_pair` (`null` without a pair), `latency_p50_by_third_us` (`[first,
    /// middle, last]`, `null` below three pairs), `interrupted` (`"SIGINT"`, `"SIGTERM"` or
    /// `null`).
    pub fn to_json(&self) -> Value {
        let percentiles =
            |samples: &[f64]| Percentiles::of(samples).map_or(Value::Null, |p| p.to_json());
        let median_ms = |samples: &[f64]| median(samples).map(|us| us / 1000.0);
        json!({
            "latency_us": percentiles(&self.latency_us),
            "latency_by_camera_us": {
                "cam120": percentiles(&self.latency_cam120_us),
                "cam60": percentiles(&self.latency_cam60_us),
            },
            "fill_us": percentiles(&self.fill_us),
            "ipc_in_us": percentiles(&self.ipc_in_us),
            "ipc_out_us": percentiles(&self.ipc_out_us),
            "stages_ms": {
                "fill": median_ms(&self.fill_us),
                "ipc_in": median_ms(&self.ipc_in_us),
                "queue": median_ms(&self.queue_us),
                "cam120_branch": median_ms(&self.cam120_branch_us),
                "cam60_branch": median_ms(&self.cam60_branch_us),
                "join": median_ms(&self.join_us),
                "labels_write": median_ms(&self.labels_write_us),
                "ipc_out": median_ms(&self.ipc_out_us),
                "total": median_ms(&self.latency_us),
            },
            "throughput_fps": self.throughput_fps(),
            "frames_sent": self.frames_sent,
            "frames_received": self.frames_received,
            "dropped": self.dropped(),
            "rate_hz": self.rate_hz,
            "resolution": self.resolution,
            "mode": self.mode,
            "elapsed_s": self.elapsed_s,
            "wait": self.wait,
            "receive_cpu_us_per_pair": self.receive_cpu_us_per_pair(),
            "latency_p50_by_third_us": self.latency_p50_by_third_us(),
            "interrupted": self.interrupted.map(TerminationSignal::name),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles_of_one_to_a_hundred() {
        let samples: Vec<f64> = (1..=100).rev().map(f64::from).collect();
        let p = Percentiles::of(&samples).unwrap();
        assert_eq!(
            (p.min, p.p50, p.p90, p.p99, p.max),
            (1.0, 50.0, 90.0, 99.0, 100.0)
        );
        assert_eq!(p.mean, 50.5);
        assert_eq!(p.count, 100);
    }

    #[test]
    fn latency_by_third_is_the_median_of_each_third_in_completion_order() {
        let mut report = BenchReport {
            latency_us: vec![1.0, 2.0],
            ..BenchReport::default()
        };
        assert_eq!(report.latency_p50_by_third_us(), None);
        // 1..=9: thirds 1..=3, 4..=6, 7..=9; a shuffled order within a third changes nothing.
        report.latency_us = vec![3.0, 1.0, 2.0, 5.0, 6.0, 4.0, 9.0, 7.0, 8.0];
        assert_eq!(report.latency_p50_by_third_us(), Some([2.0, 5.0, 8.0]));
        assert_eq!(
            report.to_json()["latency_p50_by_third_us"],
            serde_json::json!([2.0, 5.0, 8.0])
        );
    }

    #[test]
    fn percentiles_of_few_samples_are_samples() {
        let p = Percentiles::of(&[7.0]).unwrap();
        assert_eq!((p.p50, p.p99, p.max), (7.0, 7.0, 7.0));
        let p = Percentiles::of(&[3.0, 1.0, 2.0]).unwrap();
        assert_eq!((p.p50, p.p90, p.p99), (2.0, 3.0, 3.0));
        assert_eq!(Percentiles::of(&[]), None);
    }

    #[test]
    fn histogram_counts_every_sample_once() {
        let samples = [1.0, 1.1, 2.0, 100.0, 1000.0, 0.0];
        let histogram = Histogram::of(&samples).unwrap();
        assert_eq!(
            histogram.bins.iter().map(|b| b.2).sum::<usize>(),
            samples.len()
        );
        assert!(histogram.bins.windows(2).all(|w| w[0].1 == w[1].0));
        let text = histogram.to_text("µs", 20);
        assert_eq!(text.lines().count(), histogram.bins.len());
        let svg = histogram.to_svg("t <1>", "µs", &[("p50", 2.0)]);
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert!(svg.contains("t &lt;1&gt;"));
    }

    #[test]
    fn bench_json_has_the_documented_shape() {
        let report = BenchReport {
            latency_us: vec![10.0, 20.0, 30.0],
            latency_cam120_us: vec![9.0],
            latency_cam60_us: vec![],
            fill_us: vec![700.0],
            ipc_in_us: vec![1.0, 2.0],
            queue_us: vec![3.0],
            cam120_branch_us: vec![4000.0],
            cam60_branch_us: vec![2000.0, 3000.0, 2500.0],
            join_us: vec![600.0],
            labels_write_us: vec![0.0],
            ipc_out_us: vec![5.0],
            frames_sent: 4,
            frames_received: 3,
            elapsed_s: 1.5,
            rate_hz: Some(30.0),
            resolution: "64x32".into(),
            mode: "loosely".into(),
            wait: "spin".into(),
            receive_cpu_us: 45.0,
            interrupted: Some(TerminationSignal::Terminate),
        };
        let json = report.to_json();
        assert_eq!(json["wait"], "spin");
        assert_eq!(json["receive_cpu_us_per_pair"], 15.0);
        assert_eq!(json["interrupted"], "SIGTERM");
        let idle = BenchReport::default().to_json();
        assert_eq!(idle["receive_cpu_us_per_pair"], Value::Null);
        assert_eq!(idle["interrupted"], Value::Null);
        for key in ["latency_us", "fill_us", "ipc_in_us", "ipc_out_us"] {
            for field in ["p50", "p90", "p99", "max"] {
                assert!(json[key][field].is_number(), "{key}.{field}");
            }
        }
        assert_eq!(json["latency_us"]["p50"], 20.0);
        assert_eq!(json["stages_ms"]["cam120_branch"], 4.0);
        assert_eq!(json["stages_ms"]["cam60_branch"], 2.5);
        assert_eq!(json["stages_ms"]["join"], 0.6);
        assert_eq!(json["stages_ms"]["labels_write"], 0.0);
        assert_eq!(json["stages_ms"]["fill"], 0.7);
        for stage in [
            "fill",
            "ipc_in",
            "queue",
            "cam120_branch",
            "cam60_branch",
            "join",
            "labels_write",
            "ipc_out",
            "total",
        ] {
            assert!(json["stages_ms"][stage].is_number(), "{stage}");
        }
        assert_eq!(json["mode"], "loosely");
        assert_eq!(json["throughput_fps"], 2.0);
        assert_eq!(json["frames_sent"], 4);
        assert_eq!(json["frames_received"], 3);
        assert_eq!(json["dropped"], 1);
        assert!(json["latency_by_camera_us"]["cam60"].is_null());
        let empty = BenchReport::default().to_json();
        assert!(empty["latency_us"].is_null());
        assert_eq!(empty["dropped"], 0);
    }
}
