//! `semshare watch`: per-second rate, capture→received latency percentiles and drops per
//! camera; optional colour overlays.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use semshare_client::proto::color::ycbcr_to_rgb;
use semshare_client::proto::{CameraId, Class, PixelFormat, RigLimits, WaitStrategy};
use semshare_client::stats::Percentiles;
use semshare_client::{PlannerClient, catch_termination_signals};

use crate::images::write_rgb_png;
use crate::{Common, Ended};

/// Per camera, what arrived in the current one-second window and in the whole run.
#[derive(Debug, Default)]
struct Window {
    maps: u64,
    latencies_ms: Vec<f64>,
    dropped: u64,
    last_sequence: Option<u64>,
    total_maps: u64,
    total_dropped: u64,
    total_latencies_ms: Vec<f64>,
}

/// Watches until `duration` seconds have passed or, without one, until SIGINT/SIGTERM; either
/// way it ends with a summary of the whole run on stdout.
pub fn run(
    common: &Common,
    overlays: Option<(u64, PathBuf)>,
    duration: Option<f64>,
    wait: WaitStrategy,
) -> Result<Ended> {
    let mut planner = PlannerClient::new(&common.prefix, &common.rig)
        .context("cannot open the labels services")?;
    planner.set_wait(wait);
    // From here on SIGINT/SIGTERM end the run with its summary.
    catch_termination_signals();
    let tap = match &overlays {
        Some((_, dir)) => {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("cannot create {}", dir.display()))?;
            let tap = FrameTap::new(common);
            if tap.is_none() {
                eprintln!("no frames subscriber slot: overlays show the label maps only");
            }
            tap
        }
        None => None,
    };
    let mut sources: BTreeMap<u64, [Option<Vec<u8>>; 2]> = BTreeMap::new();
    let mut windows: [Window; 2] = Default::default();
    let start = Instant::now();
    let mut window_start = Instant::now();
    eprintln!(
        "watching semshare/{}/labels/{{cam120,cam60}} ({wait} wait)",
        common.rig
    );
    let ended = loop {
        if duration.is_some_and(|d| start.elapsed().as_secs_f64() >= d) {
            break Ended::Complete;
        }
        if let (Some(tap), Some((every, _))) = (&tap, &overlays) {
            tap.collect(*every, &mut sources);
        }
        let map = match planner.wait_any(Duration::from_millis(100)) {
            Ok(map) => map,
            Err(error) => match error.termination_signal() {
                // Without --duration, a signal is how a watch is meant to end.
                Some(signal) if duration.is_some() => break Ended::Interrupted(signal),
                Some(_) => break Ended::Complete,
                None => return Err(error.into()),
            },
        };
        if let Some(map) = map {
            let window = &mut windows[map.camera().index()];
            window.maps += 1;
            window.total_maps += 1;
            let latency_ns = map
                .received_timestamp_ns()
                .saturating_sub(map.header().capture_timestamp_ns);
            window.latencies_ms.push(latency_ns as f64 / 1e6);
            window.total_latencies_ms.push(latency_ns as f64 / 1e6);
            if let Some(last) = window.last_sequence
                && map.sequence() > last + 1
            {
                window.dropped += map.sequence() - last - 1;
                window.total_dropped += map.sequence() - last - 1;
            }
            window.last_sequence = Some(map.sequence());
            if let Some((every, dir)) = &overlays
                && map.sequence() % every == 0
            {
                let source = sources
                    .get_mut(&map.sequence())
                    .and_then(|images| images[map.camera().index()].take());
                write_overlay(dir, &map, source.as_deref())?;
            }
        }
        if window_start.elapsed() >= Duration::from_secs(1) {
            let seconds = window_start.elapsed().as_secs_f64();
            let text: Vec<String> = CameraId::ALL
                .iter()
                .map(|&camera| {
                    let window = &mut windows[camera.index()];
                    let line = format!(
                        "{camera}: {:.1} Hz {} dropped {} (total {} maps, {} dropped)",
                        window.maps as f64 / seconds,
                        latency_text(&window.latencies_ms),
                        window.dropped,
                        window.total_maps,
                        window.total_dropped
                    );
                    window.maps = 0;
                    window.dropped = 0;
                    window.latencies_ms.clear();
                    line
                })
                .collect();
            println!("{}", text.join(" | "));
            window_start = Instant::now();
        }
    };
    let seconds = start.elapsed().as_secs_f64();
    let text: Vec<String> = CameraId::ALL
        .iter()
        .map(|&camera| {
            let window = &windows[camera.index()];
            format!(
                "{camera}: {} maps {} dropped {}",
                window.total_maps,
                latency_text(&window.total_latencies_ms),
                window.total_dropped
            )
        })
        .collect();
    println!("watched {seconds:.1} s: {}", text.join(" | "));
    Ok(ended)
}

/// `latency p50 … p90 … p99 … ms`, or `latency -` without samples.
fn latency_text(latencies_ms: &[f64]) -> String {
    Percentiles::of(latencies_ms).map_or(String::from("latency -"), |p| {
        format!(
            "latency p50 {:.1} p90 {:.1} p99 {:.1} ms",
            p.p50, p.p90, p.p99
        )
    })
}

/// `DIR/<sequence>_<camera>.png`: the label colours blended over the camera image, or the
/// colourised label map alone when the image is not available.
fn write_overlay(
    dir: &Path,
    map: &semshare_client::LabelMap<'_>,
    source: Option<&[u8]>,
) -> Result<()> {
    let colour = |label: u8| Class::from_index(label).map_or([0, 0, 0], Class::color);
    let mut pixels = Vec::with_capacity(map.labels().len() * 3);
    match source {
        Some(rgb) if rgb.len() == map.labels().len() * 3 => {
            for (&label, pixel) in map.labels().iter().zip(rgb.chunks_exact(3)) {
                let c = colour(label);
                for channel in 0..3 {
                    pixels.push(((u16::from(pixel[channel]) + u16::from(c[channel])) / 2) as u8);
                }
            }
        }
        _ => {
            for &label in map.labels() {
                pixels.extend_from_slice(&colour(label));
            }
        }
    }
    let path = dir.join(format!("{:08}_{}.png", map.sequence(), map.camera()));
    write_rgb_png(&path, map.width() as u32, map.height() as u32, &pixels)
}

/// The images of the pairs that overlays are drawn on, from the frames service's spare slot.
struct FrameTap(semshare_client::FrameTap);

impl FrameTap {
    fn new(common: &Common) -> Option<FrameTap> {
        semshare_client::FrameTap::new(&common.prefix, &common.rig)
            .ok()
            .map(FrameTap)
    }

    /// Copies the RGB images of waiting pairs with `sequence % every == 0` into `sources`
    /// (keeping the newest 8); BGR is swapped, NV12 decoded with the contract's colour matrix.
    fn collect(&self, every: u64, sources: &mut BTreeMap<u64, [Option<Vec<u8>>; 2]>) {
        while let Ok(Some(sample)) = self.0.try_receive() {
            let header = *sample.header();
            if header.sequence % every != 0 {
                continue;
            }
            let dims = |c: CameraId| (header.camera(c).width, header.camera(c).height);
            let rig = RigLimits::new(dims(CameraId::Cam120), dims(CameraId::Cam60));
            let Ok(pair) = header.validate(sample.payload().len(), &rig) else {
                continue;
            };
            let images = CameraId::ALL.map(|camera| {
                let image = pair.image(camera);
                let bytes = image.bytes(sample.payload());
                let (width, height, stride) = (image.width(), image.height(), image.row_stride());
                let mut rgb = Vec::with_capacity(width * height * 3);
                for y in 0..height {
                    let row = &bytes[y * stride..];
                    for x in 0..width {
                        let pixel = match image.format() {
                            PixelFormat::Rgb8 => [row[3 * x], row[3 * x + 1], row[3 * x + 2]],
                            PixelFormat::Bgr8 => [row[3 * x + 2], row[3 * x + 1], row[3 * x]],
                            PixelFormat::Nv12 => {
                                let chroma = (height + y / 2) * stride + 2 * (x / 2);
                                ycbcr_to_rgb(row[x], bytes[chroma], bytes[chroma + 1])
                                    .map(|v| v.round() as u8)
                            }
                        };
                        rgb.extend_from_slice(&pixel);
                    }
                }
                Some(rgb)
            });
            sources.insert(header.sequence, images);
            while sources.len() > 8 {
                sources.pop_first();
            }
        }
    }
}
