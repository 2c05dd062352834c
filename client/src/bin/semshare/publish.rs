//! `semshare publish`: send frame pairs at a rate.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use semshare_client::{SensorClient, catch_termination_signals, sleep_until};

use crate::progress::{DaemonWatch, StatusLine};
use crate::source::FrameSource;
use crate::{Common, Ended};

/// Publishes `count` pairs (0: until SIGINT/SIGTERM) at `rate`; a signal ends the run within
/// 50 ms with the summary line.
pub fn run(common: &Common, frames: &FrameSource, rate: f64, count: u64) -> Result<Ended> {
    let mut sensor = SensorClient::new(&common.prefix, &common.rig, frames.geometry())
        .context("cannot open the frames service")?;
    let mut daemon = DaemonWatch::new(common);
    // From here on SIGINT/SIGTERM end the run with its summary.
    catch_termination_signals();
    let period = Duration::from_secs_f64(1.0 / rate);
    let mut line = StatusLine::new();
    let start = Instant::now();
    let (mut sent, mut undelivered) = (0u64, 0u64);
    let mut ended = Ended::Complete;
    eprintln!(
        "publishing {} {} pairs to semshare/{}/frames at {rate} Hz{}",
        frames.describe(),
        frames.format(),
        common.rig,
        if count == 0 {
            String::new()
        } else {
            format!(", {count} pairs")
        }
    );
    while count == 0 || sent < count {
        if let Err(signal) = sleep_until(start + period.mul_f64(sent as f64)) {
            if count != 0 {
                ended = Ended::Interrupted(signal);
            }
            break;
        }
        let (published, _fill_ns) = frames.publish(&mut sensor, sent)?;
        sent += 1;
        if published.delivered_to == 0 {
            undelivered += 1;
        }
        let elapsed = start.elapsed().as_secs_f64();
        let measured_rate = if sent > 1 && elapsed > 0.0 {
            (sent - 1) as f64 / elapsed
        } else {
            0.0
        };
        let daemon_text = daemon.text();
        line.show(
            &format!(
                "sent {sent} (seq {})  rate {:.1} Hz  undelivered {undelivered}  {daemon_text}",
                published.sequence, measured_rate
            ),
            count != 0 && sent == count,
        );
    }
    line.finish();
    eprintln!("sent {sent} frame pairs, {undelivered} reached no subscriber");
    Ok(ended)
}
