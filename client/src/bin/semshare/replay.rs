//! `semshare publish --mcap`: the frame pairs of a recording published again, paired as
//! recorded, at the recorded pace or a fixed rate.

use std::fs::File;
use std::io::BufReader;
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use semshare_client::proto::{CameraId, FramePairHeader, PixelFormat, monotonic_now_ns};
use semshare_client::recording::{Recorded, RecordedPair, RecordingReader};
use semshare_client::{
    ImageGeometry, SensorClient, SensorGeometry, catch_termination_signals, sleep_until,
};

use crate::progress::{DaemonWatch, StatusLine};
use crate::{Common, Ended, Rate};

type Reader = RecordingReader<BufReader<File>>;

fn open(path: &Path) -> Result<Reader> {
    let file = File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    Ok(RecordingReader::new(BufReader::with_capacity(
        8 << 20,
        file,
    )))
}

/// The next frame pair of the recording (label maps are skipped); `None` at its end.
fn next_pair(reader: &mut Reader, path: &Path) -> Result<Option<RecordedPair>> {
    for recorded in reader {
        match recorded.with_context(|| format!("reading {}", path.display()))? {
            Recorded::FramePair(pair) => return Ok(Some(pair)),
            Recorded::LabelMap(_) => {}
        }
    }
    Ok(None)
}

/// The geometry the sensor publishes a recorded pair with: the recorded sizes, formats, row
/// strides and calibration id.
fn geometry_of(header: &FramePairHeader) -> SensorGeometry {
    let camera = |camera: CameraId| {
        let frame = header.camera(camera);
        ImageGeometry {
            width: frame.width,
            height: frame.height,
            // Validated when the recording was read.
            pixel_format: PixelFormat::from_code(frame.pixel_format)
                .expect("a recorded pair has known pixel formats"),
            row_stride: frame.row_stride,
        }
    };
    SensorGeometry {
        cameras: [camera(CameraId::Cam120), camera(CameraId::Cam60)],
        calibration_id: header.calibration_id,
    }
}

/// When each pair is due at the recorded pace: the recorded capture interval after the last
/// one; a gap longer than [`MAX_RECORDED_GAP`] or a step back in time (the loop's restart)
/// takes the last interval instead.
#[derive(Debug)]
struct RecordedPace {
    last: Option<(Instant, u64)>,
    interval: Duration,
}

const MAX_RECORDED_GAP: Duration = Duration::from_secs(2);

impl RecordedPace {
    fn due(&mut self, capture_ns: u64) -> Instant {
        let due = match self.last {
            None => Instant::now(),
            Some((last_due, last_capture)) => {
                let recorded = Duration::from_nanos(capture_ns.saturating_sub(last_capture));
                if capture_ns > last_capture && recorded <= MAX_RECORDED_GAP {
                    self.interval = recorded;
                }
                last_due + self.interval
            }
        };
        self.last = Some((due, capture_ns));
        due
    }
}

/// Publishes the recording's pairs (`count` of them, 0 = all, or without end with `looping`).
pub fn run(
    common: &Common,
    path: &Path,
    rate: Option<Rate>,
    looping: bool,
    count: u64,
) -> Result<Ended> {
    let mut reader = open(path)?;
    let Some(first) = next_pair(&mut reader, path)? else {
        bail!("{} holds no frame pairs", path.display());
    };
    let geometry = geometry_of(&first.header);
    let mut sensor = SensorClient::new(&common.prefix, &common.rig, geometry)
        .context("cannot open the frames service")?;
    let mut daemon = DaemonWatch::new(common);
    catch_termination_signals();
    let describe = |camera: CameraId| {
        let g = geometry.camera(camera);
        format!("{}x{} {}", g.width, g.height, g.pixel_format.name())
    };
    eprintln!(
        "replaying {} ({} + {}) to semshare/{}/frames at {}{}",
        path.display(),
        describe(CameraId::Cam120),
        describe(CameraId::Cam60),
        common.rig,
        match rate {
            Some(Rate::Hz(hz)) => format!("{hz} Hz"),
            _ => String::from("the recorded pace"),
        },
        if looping { ", looping" } else { "" }
    );
    let mut pace = RecordedPace {
        last: None,
        interval: Duration::from_millis(100),
    };
    let mut line = StatusLine::new();
    let start = Instant::now();
    let (mut sent, mut undelivered, mut passes) = (0u64, 0u64, 1u64);
    let mut pending = Some(first);
    let mut ended = Ended::Complete;
    while count == 0 || sent < count {
        let pair = match pending.take() {
            Some(pair) => pair,
            None => match next_pair(&mut reader, path)? {
                Some(pair) => pair,
                None if looping => {
                    reader = open(path)?;
                    passes += 1;
                    match next_pair(&mut reader, path)? {
                        Some(pair) => pair,
                        None => bail!("{} holds no frame pairs any more", path.display()),
                    }
                }
                None => break,
            },
        };
        if geometry_of(&pair.header) != geometry {
            bail!(
                "pair {} of {} has other image sizes, formats or calibration than the first; a \
                 sensor publishes one geometry",
                pair.header.sequence,
                path.display()
            );
        }
        let due = match rate {
            Some(Rate::Hz(hz)) => start + Duration::from_secs_f64(1.0 / hz).mul_f64(sent as f64),
            _ => pace.due(pair.header.camera(CameraId::Cam120).capture_timestamp_ns),
        };
        if let Err(signal) = sleep_until(due) {
            if count != 0 || !looping {
                ended = Ended::Interrupted(signal);
            }
            break;
        }
        // The recorded numbers, as long as they go up (a second pass continues after them).
        if pair.header.sequence >= sensor.next_sequence() {
            sensor.set_next_sequence(pair.header.sequence);
        }
        // Captured now, with the recorded skew between the cameras, neither in the future.
        let [cam120_ns, cam60_ns] =
            CameraId::ALL.map(|camera| pair.header.camera(camera).capture_timestamp_ns);
        let now = monotonic_now_ns();
        let stamps = if cam60_ns >= cam120_ns {
            [now - (cam60_ns - cam120_ns).min(now), now]
        } else {
            [now, now - (cam120_ns - cam60_ns).min(now)]
        };
        let published = sensor
            .publish_slices(&pair.images[0], &pair.images[1], Some(stamps))
            .with_context(|| format!("publishing recorded pair {}", pair.header.sequence))?;
        sent += 1;
        if published.delivered_to == 0 {
            undelivered += 1;
        }
        let daemon_text = daemon.text();
        line.show(
            &format!(
                "sent {sent} (seq {}, pass {passes})  undelivered {undelivered}  {daemon_text}",
                published.sequence
            ),
            count != 0 && sent == count,
        );
    }
    line.finish();
    eprintln!(
        "sent {sent} recorded frame pairs in {:.1} s, {undelivered} reached no subscriber",
        start.elapsed().as_secs_f64()
    );
    Ok(ended)
}
