//! A status line: rewritten in place on a terminal, one plain line per second otherwise.

use std::io::{IsTerminal, Write};
use std::time::{Duration, Instant};

#[derive(Debug)]
pub struct StatusLine {
    tty: bool,
    last: Option<Instant>,
}

impl StatusLine {
    pub fn new() -> StatusLine {
        StatusLine {
            tty: std::io::stderr().is_terminal(),
            last: None,
        }
    }

    /// Shows `text` if the last line is old enough (10 Hz on a terminal, 1 Hz otherwise) or
    /// `force`.
    pub fn show(&mut self, text: &str, force: bool) {
        let interval = if self.tty {
            Duration::from_millis(100)
        } else {
            Duration::from_secs(1)
        };
        if !force && self.last.is_some_and(|last| last.elapsed() < interval) {
            return;
        }
        self.last = Some(Instant::now());
        let mut stderr = std::io::stderr().lock();
        if self.tty {
            let _ = write!(stderr, "\r{text}\x1b[K");
        } else {
            let _ = writeln!(stderr, "{text}");
        }
        let _ = stderr.flush();
    }

    /// Ends the in-place line.
    pub fn finish(&mut self) {
        if self.tty && self.last.is_some() {
            eprintln!();
        }
    }
}

/// The daemon's counters for the sensor-side status lines (`publish`, `publish --mcap`): the
/// latest heartbeat, when the status service can be opened.
#[derive(Debug)]
pub struct DaemonWatch {
    status: Option<semshare_client::StatusClient>,
    latest: Option<semshare_client::proto::StatusHeartbeat>,
}

impl DaemonWatch {
    pub fn new(common: &crate::Common) -> DaemonWatch {
        DaemonWatch {
            status: semshare_client::StatusClient::new(&common.prefix, &common.rig).ok(),
            latest: None,
        }
    }

    /// `daemon: processed … dropped … rejected … failed …` of the newest heartbeat so far.
    pub fn text(&mut self) -> String {
        if let Some(status) = &self.status {
            while let Ok(Some(heartbeat)) = status.try_heartbeat() {
                self.latest = Some(heartbeat);
            }
        }
        self.latest
            .map_or(String::from("daemon: no heartbeat"), |h| {
                format!(
                    "daemon: processed {} dropped {} rejected {} failed {}",
                    h.frames_processed, h.frames_dropped_stale, h.frames_rejected, h.frames_failed
                )
            })
    }
}
