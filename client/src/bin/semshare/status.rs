//! `semshare status`: the daemon's latest heartbeat, its counters and its health, in one look;
//! and those of the rig's bridges on this host.

use std::time::Duration;

use anyhow::Context;
use semshare_client::StatusClient;
use semshare_client::proto::{
    BridgeDirection, BridgeHeartbeat, BridgeStream, InferenceMode, RejectReason, StatusHeartbeat,
    monotonic_now_ns,
};

use crate::{Common, Ended};

/// Waits up to `timeout` for a heartbeat of the daemon serving `common.rig` on
/// `common.prefix` and prints it, then the heartbeats of the rig's bridges on this prefix; an
/// error when no daemon heartbeat came (after printing the bridges).
pub fn run(common: &Common, timeout: Duration) -> anyhow::Result<Ended> {
    let status = StatusClient::new(&common.prefix, &common.rig)
        .context("cannot open the status services")?;
    let waited = status.wait_heartbeat(timeout);
    let mut bridges = String::new();
    for direction in BridgeDirection::ALL {
        // A running bridge publishes once a second.
        match status.wait_bridge_heartbeat(direction, Duration::from_millis(1500)) {
            Ok(Some(heartbeat)) => {
                bridges += &describe_bridge(&heartbeat, monotonic_now_ns());
            }
            Ok(None) => {}
            Err(error) => bridges += &format!("bridge {direction}: {error}\n"),
        }
    }
    let heartbeat = match waited {
        Ok(Some(heartbeat)) => heartbeat,
        Ok(None) => {
            print!("{bridges}");
            anyhow::bail!(
                "no daemon serves rig {:?} on prefix {:?}: no heartbeat within {:.1} s",
                common.rig.as_str(),
                common.prefix,
                timeout.as_secs_f64()
            )
        }
        Err(semshare_client::StatusReceiveError::Interrupted(signal)) => {
            return Ok(Ended::Interrupted(signal));
        }
        Err(error) => return Err(error).context("cannot read the heartbeat"),
    };
    print!(
        "{}{bridges}",
        describe(&heartbeat, common.rig.as_str(), &common.prefix)
    );
    Ok(Ended::Complete)
}

/// A bridge heartbeat as one line, `now_ns` being the reader's clock.
fn describe_bridge(h: &BridgeHeartbeat, now_ns: u64) -> String {
    let direction = BridgeDirection::from_code(h.direction).map_or("?", BridgeDirection::name);
    let carried: Vec<String> = BridgeStream::ALL
        .into_iter()
        .filter(|stream| h.streams & stream.bit() != 0)
        .map(|stream| format!("{stream} {}", h.forwarded[stream.index()]))
        .collect();
    let sum = |values: &[u64; 3]| values.iter().sum::<u64>();
    let last = if h.last_forward_timestamp_ns == 0 {
        "nothing forwarded yet".to_owned()
    } else {
        format!(
            "last forward {:.2} s ago",
            now_ns.saturating_sub(h.last_forward_timestamp_ns) as f64 / 1e9
        )
    };
    format!(
        "bridge {direction}: up {:.1} s; forwarded {} ({:.1} MB); dropped {} (latest wins); \
         malformed {}; failed {}; {last}\n",
        h.publish_timestamp_ns
            .saturating_sub(h.bridge_start_timestamp_ns) as f64
            / 1e9,
        if carried.is_empty() {
            "nothing".to_owned()
        } else {
            carried.join(", ")
        },
        h.forwarded_bytes as f64 / 1e6,
        sum(&h.dropped),
        sum(&h.malformed),
        h.failed,
    )
}

/// The heartbeat as lines of text.
fn describe(h: &StatusHeartbeat, rig: &str, prefix: &str) -> String {
    let mode = InferenceMode::from_code(h.mode).map_or("unknown", InferenceMode::name);
    let mut text = format!(
        "daemon serving rig {rig:?} on prefix {prefix:?}: mode {mode}, up {:.1} s, started at \
         CLOCK_MONOTONIC {} ns\n",
        h.uptime_ns as f64 / 1e9,
        h.daemon_start_timestamp_ns
    );
    text += &format!(
        "model: id {:#018x}, reloads {} (refused {})\n",
        h.model_id, h.reloads, h.reload_failures
    );
    text += &format!(
        "sensor: {}, last sequence {}\n",
        if h.sensor_silent != 0 {
            "silent (no pair within the daemon's sensor timeout)"
        } else {
            "sending"
        },
        h.last_sequence
    );
    text += &format!(
        "pairs received {} = processed {} + rejected {} + failed {} + in flight {}{}\n",
        h.frames_received,
        h.frames_processed,
        h.frames_rejected,
        h.frames_failed,
        h.frames_in_flight,
        if h.accounted() == h.frames_received {
            ""
        } else {
            "  (do not add up: a daemon older than heartbeat v2?)"
        }
    );
    text += &format!(
        "pairs never taken (superseded by a newer pair): {}\n",
        h.frames_dropped_stale
    );
    for (code, &count) in h.frames_rejected_by_reason.iter().enumerate() {
        if count == 0 {
            continue;
        }
        let reason = RejectReason::from_code(code as u32).map_or("unknown", RejectReason::name);
        text += &format!("  rejected {reason}: {count}\n");
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn describes_counters_and_rejection_reasons() {
        let mut h = StatusHeartbeat::new(1, InferenceMode::LooselyCoupled.code(), 0xfeed);
        h.uptime_ns = 2_500_000_000;
        h.frames_received = 10;
        h.frames_processed = 7;
        h.frames_failed = 1;
        h.frames_in_flight = 1;
        h.count_rejection(RejectReason::BadMagic);
        h.frames_dropped_stale = 4;
        let text = describe(&h, "small", "semshare_");
        assert!(text.contains("mode loosely, up 2.5 s"), "{text}");
        assert!(
            text.contains("received 10 = processed 7 + rejected 1 + failed 1 + in flight 1\n"),
            "{text}"
        );
        assert!(text.contains("rejected bad_magic: 1"), "{text}");
        assert!(text.contains("superseded by a newer pair): 4"), "{text}");
        assert!(
            text.contains("model: id 0x000000000000feed, reloads 0 (refused 0)"),
            "{text}"
        );
        h.frames_processed = 3;
        assert!(describe(&h, "small", "p").contains("do not add up"));
    }

    #[test]
    fn describes_a_bridge() {
        let streams = BridgeStream::Labels(semshare_client::proto::CameraId::Cam120).bit()
            | BridgeStream::Labels(semshare_client::proto::CameraId::Cam60).bit();
        let mut h = BridgeHeartbeat::new(BridgeDirection::In, streams, 1_000_000_000);
        h.publish_timestamp_ns = 3_500_000_000;
        h.forwarded = [5, 4, 0];
        h.malformed = [2, 1, 0];
        h.forwarded_bytes = 2_000_000;
        h.last_forward_timestamp_ns = 3_000_000_000;
        let text = describe_bridge(&h, 3_250_000_000);
        assert_eq!(
            text,
            "bridge in: up 2.5 s; forwarded cam120 labels 5, cam60 labels 4 (2.0 MB); dropped 0 \
             (latest wins); malformed 3; failed 0; last forward 0.25 s ago\n"
        );
    }
}
