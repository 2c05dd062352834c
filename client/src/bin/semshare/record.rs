//! `semshare record`: the rig's frame pairs and label maps into an MCAP file
//! (`semshare_client::recording` has the layout).

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use semshare_client::proto::CameraId;
use semshare_client::recording::{RecordingCounts, RecordingWriteError, RecordingWriter};
use semshare_client::{
    FrameTap, PlannerClient, TerminationSignal, catch_termination_signals, sleep_until,
};

use crate::progress::StatusLine;
use crate::{Common, Ended};

/// What to record and when to stop.
#[derive(Debug)]
pub struct Options {
    pub out: PathBuf,
    pub frames: bool,
    pub labels: bool,
    pub duration: Option<f64>,
    pub count: Option<u64>,
    pub force: bool,
}

/// Sequence gaps of one stream: pairs published that this recorder never saw (latest wins).
#[derive(Debug, Default)]
struct Gaps {
    last: Option<u64>,
    missed: u64,
}

impl Gaps {
    fn saw(&mut self, sequence: u64) {
        if let Some(last) = self.last
            && sequence > last + 1
        {
            self.missed += sequence - last - 1;
        }
        self.last = Some(sequence);
    }
}

/// How long a wait for label maps lasts before the frames are polled again: far below a
/// frame period, so the frames service's one-pair buffer is emptied before the next pair.
const POLL: Duration = Duration::from_millis(2);

/// Records until `count` messages per stream, `duration` seconds, or SIGINT/SIGTERM; the file is
/// finished (summary and index written) in every case but an I/O error.
pub fn run(common: &Common, options: Options) -> Result<Ended> {
    // Neither flag: both.
    let (frames, labels) = if options.frames || options.labels {
        (options.frames, options.labels)
    } else {
        (true, true)
    };
    // Refused before anything is opened; the file itself is created once the services are.
    if options.out.exists() && !options.force {
        anyhow::bail!(
            "{} exists; give --force to overwrite it",
            options.out.display()
        );
    }
    let tap = frames
        .then(|| FrameTap::new(&common.prefix, &common.rig))
        .transpose()
        .context(
            "cannot take the frames service's spare subscriber slot (is another `semshare \
             record` or a `semshare watch --overlay-every` running?)",
        )?;
    let mut planner = labels
        .then(|| PlannerClient::new(&common.prefix, &common.rig))
        .transpose()
        .context("cannot open the labels services")?;
    let file = OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .open(&options.out)
        .with_context(|| format!("cannot create {}", options.out.display()))?;
    let mut writer = RecordingWriter::new(BufWriter::with_capacity(8 << 20, file), &common.rig)
        .context("cannot start the recording")?;
    // From here on SIGINT/SIGTERM end the recording with a finished file.
    catch_termination_signals();
    let what = match (frames, labels) {
        (true, true) => "frame pairs and label maps",
        (true, false) => "frame pairs",
        _ => "label maps",
    };
    eprintln!(
        "recording the {what} of rig {} into {}{}",
        common.rig,
        options.out.display(),
        match (options.count, options.duration) {
            (Some(count), _) => format!(" until {count} of each"),
            (None, Some(seconds)) => format!(" for {seconds} s"),
            (None, None) => String::from(" until interrupted"),
        }
    );
    let limit = options.count.unwrap_or(u64::MAX);
    let start = Instant::now();
    let mut line = StatusLine::new();
    let mut frame_gaps = Gaps::default();
    let mut label_gaps: [Gaps; 2] = Default::default();
    let mut invalid = 0u64;
    let done = |counts: &RecordingCounts| {
        (!frames || counts.frame_pairs >= limit) && (!labels || counts.label_maps >= [limit; 2])
    };
    let stopped_by = |signal: TerminationSignal| {
        // Without a limit, a signal is how a recording is meant to end.
        if options.count.is_some() || options.duration.is_some() {
            Ended::Interrupted(signal)
        } else {
            Ended::Complete
        }
    };
    let ended = loop {
        if done(&writer.counts()) {
            break Ended::Complete;
        }
        if options
            .duration
            .is_some_and(|d| start.elapsed().as_secs_f64() >= d)
        {
            break Ended::Complete;
        }
        if let Some(tap) = &tap {
            while let Some(pair) = tap.try_receive().context("receiving a frame pair failed")? {
                if writer.counts().frame_pairs >= limit {
                    continue;
                }
                frame_gaps.saw(pair.header().sequence);
                match writer.write_frame_pair(pair.header(), pair.payload()) {
                    Ok(()) => {}
                    Err(error @ RecordingWriteError::InvalidFramePair { .. }) => {
                        invalid += 1;
                        eprintln!("semshare record: {error}");
                    }
                    Err(error) => {
                        return Err(error).context(format!("writing {}", options.out.display()));
                    }
                }
            }
        }
        match &mut planner {
            Some(planner) => match planner.wait_any(POLL) {
                Ok(Some(map)) => {
                    let camera = map.camera();
                    if writer.counts().label_maps[camera.index()] < limit {
                        label_gaps[camera.index()].saw(map.sequence());
                        writer
                            .write_label_map(map.header(), map.labels())
                            .with_context(|| format!("writing {}", options.out.display()))?;
                    }
                }
                Ok(None) => {}
                Err(error) => match error.termination_signal() {
                    Some(signal) => break stopped_by(signal),
                    None => return Err(error).context("receiving a label map failed"),
                },
            },
            None => {
                if let Err(signal) = sleep_until(Instant::now() + POLL) {
                    break stopped_by(signal);
                }
            }
        }
        let counts = writer.counts();
        line.show(
            &progress(
                start.elapsed(),
                &counts,
                (frames, labels),
                &frame_gaps,
                &label_gaps,
            ),
            false,
        );
    };
    let elapsed = start.elapsed();
    let (mut out, counts) = writer
        .finish()
        .with_context(|| format!("finishing {}", options.out.display()))?;
    out.flush()
        .and_then(|()| out.get_ref().sync_all())
        .with_context(|| format!("writing {}", options.out.display()))?;
    line.show(
        &progress(elapsed, &counts, (frames, labels), &frame_gaps, &label_gaps),
        true,
    );
    line.finish();
    let size = File::open(&options.out)
        .and_then(|file| file.metadata())
        .map_or(0, |metadata| metadata.len());
    eprintln!(
        "wrote {}: {} frame pairs, {} + {} label maps, {:.1} MB in {:.1} s{}",
        options.out.display(),
        counts.frame_pairs,
        counts.label_maps[0],
        counts.label_maps[1],
        size as f64 / 1e6,
        elapsed.as_secs_f64(),
        if invalid > 0 {
            format!(", {invalid} invalid frame pairs not recorded")
        } else {
            String::new()
        }
    );
    Ok(ended)
}

/// The status line: what is in the file, the frame pairs the recorder missed (gaps in the
/// sensor's sequence) and the gaps in each camera's label maps (pairs the daemon dropped as
/// superseded, or maps the recorder missed).
fn progress(
    elapsed: Duration,
    counts: &RecordingCounts,
    (frames, labels): (bool, bool),
    frame_gaps: &Gaps,
    label_gaps: &[Gaps; 2],
) -> String {
    let mut parts = vec![format!("{:.1} s", elapsed.as_secs_f64())];
    if frames {
        parts.push(format!(
            "{} frame pairs (missed {})",
            counts.frame_pairs, frame_gaps.missed
        ));
    }
    if labels {
        let text: Vec<String> = CameraId::ALL
            .iter()
            .map(|&camera| {
                format!(
                    "{camera} {} (gaps {})",
                    counts.label_maps[camera.index()],
                    label_gaps[camera.index()].missed
                )
            })
            .collect();
        parts.push(format!("label maps {}", text.join(", ")));
    }
    parts.push(format!("{:.1} MB", counts.message_bytes as f64 / 1e6));
    parts.join("  ")
}
