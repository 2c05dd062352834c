//! `semshare`: publish frame pairs, watch label maps, record and replay drives, benchmark the
//! daemon's latency, render the synthetic rig.

mod bench;
mod images;
mod progress;
mod publish;
mod record;
mod reload;
mod replay;
mod sim;
mod source;
mod status;
mod watch;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand, ValueEnum};
use semshare_client::proto::{DEFAULT_RIG_NAME, PixelFormat, RigName, WaitStrategy};
use semshare_client::{DEFAULT_PREFIX, TerminationSignal};

#[derive(Debug, Parser)]
#[command(
    name = "semshare",
    version,
    about = "Talk to the semshare daemon over shared memory"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// Options every command takes.
#[derive(Debug, Args)]
struct Common {
    /// iceoryx2 shared-memory prefix; must equal the daemon's.
    #[arg(long, default_value = DEFAULT_PREFIX)]
    prefix: String,
    /// Rig name: the root of the service names (`semshare/<rig>/...`); must equal the daemon's
    /// `rig.name` (the shipped config's is the default).
    #[arg(long, value_parser = parse_rig, default_value = DEFAULT_RIG_NAME)]
    rig: RigName,
}

/// Where frame pairs come from.
#[derive(Debug, Args)]
#[group(required = true, multiple = false)]
struct SourceArgs {
    /// A folder of `NNNN_120.png` / `NNNN_60.png` pairs (8-bit RGB or RGBA), sent in name order.
    #[arg(long)]
    images: Option<PathBuf>,
    /// A generated moving test pattern of WIDTHxHEIGHT for both cameras.
    #[arg(long, value_parser = images::parse_size)]
    pattern: Option<(u32, u32)>,
    /// A sequence of the synthetic rig (semshare-sim), pre-rendered at start and looped: see
    /// --seed, --sim-size, --sim-frames.
    #[arg(long)]
    sim: bool,
    /// A recording of `semshare record`: its frame pairs as recorded (sizes, formats, strides,
    /// calibration id, sequence numbers), stamped with the time they are sent.
    #[arg(long)]
    mcap: Option<PathBuf>,
}

/// How fast `publish` sends.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Rate {
    /// At the pace of the recording's capture times (`--mcap` only).
    Recorded,
    /// Pairs per second.
    Hz(f64),
}

/// How `--sim` renders its sequence.
#[derive(Debug, Args)]
struct SimSourceArgs {
    /// Scene seed of `--sim`.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Image size of CAM-120 (and of CAM-60 without --sim-size60) for `--sim`.
    #[arg(long, value_parser = images::parse_size, default_value = "960x604")]
    sim_size: (u32, u32),
    /// CAM-60's image size for `--sim` when it differs.
    #[arg(long, value_parser = images::parse_size)]
    sim_size60: Option<(u32, u32)>,
    /// Consecutive 30 fps frames `--sim` renders before publishing (then loops over).
    #[arg(long, default_value_t = 30, value_parser = clap::value_parser!(u32).range(1..))]
    sim_frames: u32,
}

/// The pixel format frame pairs are sent in; PNGs and the pattern are converted to it (NV12:
/// BT.601 limited range, as `proto/README.md` defines).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Format {
    /// Interleaved R, G, B (`RGB3`).
    Rgb8,
    /// Interleaved B, G, R (`BGR3`).
    Bgr8,
    /// Y plane, then interleaved Cb, Cr at half resolution (`NV12`); even sizes only.
    Nv12,
}

impl Format {
    fn pixel_format(self) -> PixelFormat {
        match self {
            Format::Rgb8 => PixelFormat::Rgb8,
            Format::Bgr8 => PixelFormat::Bgr8,
            Format::Nv12 => PixelFormat::Nv12,
        }
    }
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Publish frame pairs at a rate, looping over the folder.
    Publish {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        source: SourceArgs,
        #[command(flatten)]
        sim: SimSourceArgs,
        /// CAM-60's size when it differs from --pattern's.
        #[arg(long, value_parser = images::parse_size, requires = "pattern")]
        pattern60: Option<(u32, u32)>,
        /// Frame pairs per second, or `recorded` (the pace of --mcap's capture times). Default:
        /// `recorded` with --mcap, 10 otherwise.
        #[arg(long, value_parser = parse_publish_rate)]
        rate: Option<Rate>,
        /// Pairs to send; 0 = until interrupted (with --mcap: the whole recording, once unless
        /// --loop).
        #[arg(long, default_value_t = 0)]
        count: u64,
        /// With --mcap: start again at the end of the recording (sequence numbers go on).
        #[arg(long = "loop", requires = "mcap")]
        looping: bool,
        /// Pixel format of both cameras' images (with --mcap: as recorded).
        #[arg(long, value_enum, default_value_t = Format::Rgb8, conflicts_with = "mcap")]
        format: Format,
    },
    /// Receive label maps: rate, capture→received latency, drops; optional overlays.
    Watch {
        #[command(flatten)]
        common: Common,
        /// Write an overlay PNG for every frame pair whose sequence is a multiple of N.
        #[arg(long, requires = "overlay_dir", value_parser = clap::value_parser!(u64).range(1..))]
        overlay_every: Option<u64>,
        /// Folder for overlays (created if missing).
        #[arg(long, requires = "overlay_every")]
        overlay_dir: Option<PathBuf>,
        /// Stop after this many seconds (default: until interrupted).
        #[arg(long)]
        duration: Option<f64>,
        /// How the planner waits for label maps: block, backoff, spin or predictive.
        #[arg(long, value_parser = parse_wait, default_value = "block")]
        wait: WaitStrategy,
    },
    /// Record the rig's frame pairs and label maps into an MCAP file that Foxglove and Rerun
    /// open (foxglove.RawImage per image, the contract's headers as JSON beside them).
    Record {
        #[command(flatten)]
        common: Common,
        /// The MCAP file to write.
        #[arg(long)]
        out: PathBuf,
        /// Record the frame pairs (both images; the frames service's spare subscriber slot).
        /// Neither --frames nor --labels: both.
        #[arg(long)]
        frames: bool,
        /// Record the label maps (class indices and a colour view per camera).
        #[arg(long)]
        labels: bool,
        /// Stop after this many seconds.
        #[arg(long, value_parser = parse_seconds)]
        duration: Option<f64>,
        /// Stop when the file holds this many frame pairs and label maps per camera (whichever
        /// are recorded).
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
        count: Option<u64>,
        /// Overwrite --out if it exists.
        #[arg(long)]
        force: bool,
    },
    /// Latency harness: publish N pairs, collect their label maps, report percentiles.
    Bench {
        #[command(flatten)]
        common: Common,
        /// Frame pairs to publish.
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
        count: u64,
        /// Pairs per second; without it, closed loop (the next pair when the last one's labels
        /// arrived).
        #[arg(long, value_parser = parse_rate)]
        rate: Option<f64>,
        /// A folder of PNG pairs instead of the pattern.
        #[arg(long, conflicts_with = "pattern")]
        images: Option<PathBuf>,
        /// Test pattern size for both cameras.
        #[arg(long, value_parser = images::parse_size, default_value = "960x604")]
        pattern: (u32, u32),
        /// Pixel format of both cameras' images.
        #[arg(long, value_enum, default_value_t = Format::Rgb8)]
        format: Format,
        /// Seconds to wait for a pair's labels before counting it dropped.
        #[arg(long, default_value_t = 5.0)]
        timeout: f64,
        /// Write the report as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write the latency histogram as SVG.
        #[arg(long)]
        plot: Option<PathBuf>,
        /// How the planner waits for label maps: block, backoff, spin or predictive.
        #[arg(long, value_parser = parse_wait, default_value = "block")]
        wait: WaitStrategy,
    },
    /// Label maps (and frame pairs) to and from other hosts over Zenoh: runs the
    /// `semshare-bridge` binary with these arguments (`semshare bridge out --help`,
    /// `semshare bridge in --help`). It is a binary of its own so that this one and the daemon
    /// do not link Zenoh.
    Bridge {
        /// `out …` or `in …`: everything after `bridge` is passed on.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<std::ffi::OsString>,
    },
    /// The daemon's latest heartbeat: mode, uptime, the sensor's state and every counter, and
    /// the heartbeats of the rig's bridges on this prefix. Fails when no daemon serves the rig
    /// on the prefix.
    Status {
        #[command(flatten)]
        common: Common,
        /// Seconds to wait for a heartbeat (the daemon sends one a second).
        #[arg(long, default_value_t = 2.0, value_parser = parse_seconds)]
        timeout: f64,
    },
    /// Ask the daemon to reload the weights named in its config (as SIGHUP does) and wait for
    /// the outcome: the model it serves now, or an error when it refused the file (it then
    /// keeps the model it had; its log says why).
    Reload {
        #[command(flatten)]
        common: Common,
        /// Seconds to wait for the outcome (loading and warming up the new model).
        #[arg(long, default_value_t = 60.0, value_parser = parse_seconds)]
        timeout: f64,
    },
    /// The synthetic dual-camera rig (semshare-sim).
    Sim {
        #[command(subcommand)]
        command: SimCommand,
    },
}

#[derive(Debug, Subcommand)]
enum SimCommand {
    /// Render samples with exact labels, depth, flow and occlusion into a folder (layout:
    /// sim/README.md), with manifest.json.
    Export {
        /// Samples (frame pairs) to write.
        #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
        pairs: u32,
        /// Seed; the same seed writes the same files.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Image size of CAM-120 (and of CAM-60 without --size60).
        #[arg(long, value_parser = images::parse_size, default_value = "960x604")]
        size: (u32, u32),
        /// CAM-60's image size when it differs.
        #[arg(long, value_parser = images::parse_size)]
        size60: Option<(u32, u32)>,
        /// Consecutive 30 fps frames per scene: 1 = independent scenes, N = sequences.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
        frames_per_scene: u32,
        /// Output folder (created if missing).
        #[arg(long)]
        out: PathBuf,
        /// Also write palette-coloured label PNGs (`NNNN_120_labels_color.png`, ...).
        #[arg(long)]
        color_labels: bool,
        /// Render threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Render frames of one scene and print each pair's render time (no files written).
    Bench {
        /// Seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Image size of both cameras.
        #[arg(long, value_parser = images::parse_size, default_value = "1920x1208")]
        size: (u32, u32),
        /// Pairs to render.
        #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..))]
        pairs: u32,
        /// Render threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
    },
}

fn set_threads(threads: Option<usize>) -> anyhow::Result<()> {
    if let Some(threads) = threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build_global()
            .map_err(|error| anyhow::anyhow!("cannot start {threads} render threads: {error}"))?;
    }
    Ok(())
}

fn parse_rig(text: &str) -> Result<RigName, String> {
    RigName::new(text).map_err(|error| error.to_string())
}

fn parse_wait(text: &str) -> Result<WaitStrategy, String> {
    text.parse()
        .map_err(|error: semshare_client::proto::WaitStrategyParseError| error.to_string())
}

/// How a command that ran ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Ended {
    /// It did all it was asked, or it was asked to run until interrupted and was.
    Complete,
    /// A signal stopped it before it was done; its summary covers what it got so far.
    Interrupted(TerminationSignal),
}

impl Ended {
    /// 0 when complete; 128 + the signal's number when interrupted, as a shell reports a
    /// command killed by it (130 for SIGINT, 143 for SIGTERM).
    fn exit_code(self) -> ExitCode {
        match self {
            Ended::Complete => ExitCode::SUCCESS,
            Ended::Interrupted(TerminationSignal::Interrupt) => ExitCode::from(130),
            Ended::Interrupted(TerminationSignal::Terminate) => ExitCode::from(143),
        }
    }
}

fn parse_rate(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(rate) if rate.is_finite() && rate > 0.0 => Ok(rate),
        _ => Err(format!("{text:?} is not a positive rate in Hz")),
    }
}

fn parse_publish_rate(text: &str) -> Result<Rate, String> {
    if text == "recorded" {
        Ok(Rate::Recorded)
    } else {
        parse_rate(text)
            .map(Rate::Hz)
            .map_err(|error| format!("{error}, or `recorded`"))
    }
}

fn parse_seconds(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(seconds) if seconds.is_finite() && seconds > 0.0 && seconds <= 86_400.0 => Ok(seconds),
        _ => Err(format!("{text:?} is not a number of seconds in (0, 86400]")),
    }
}

/// Replaces this process by `semshare-bridge args…`: the one beside this executable (as cargo
/// and the release archive place them), else the one on `PATH`. Returns only on failure.
fn bridge(args: &[std::ffi::OsString]) -> anyhow::Result<Ended> {
    use std::os::unix::process::CommandExt;
    const BRIDGE: &str = "semshare-bridge";
    let beside = std::env::current_exe()
        .ok()
        .and_then(|exe| Some(exe.parent()?.join(BRIDGE)))
        .filter(|path| path.is_file());
    let program = beside.unwrap_or_else(|| PathBuf::from(BRIDGE));
    let error = std::process::Command::new(&program).args(args).exec();
    Err(anyhow::anyhow!(
        "cannot run {}: {error} (it is built with `cargo build --release -p semshare-bridge`, \
         and found beside this executable or on PATH)",
        program.display()
    ))
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Publish {
            common,
            source,
            sim,
            pattern60,
            rate,
            count,
            format,
            looping,
        } => {
            if let Some(path) = &source.mcap {
                replay::run(&common, path, rate, looping, count)
            } else {
                let rate = match rate {
                    Some(Rate::Hz(hz)) => Ok(hz),
                    None => Ok(10.0),
                    Some(Rate::Recorded) => Err(anyhow::anyhow!(
                        "--rate recorded needs --mcap (a recording has a pace; images and \
                         patterns do not)"
                    )),
                };
                rate.and_then(|rate| {
                    if source.sim {
                        sim::prerender(
                            sim.seed,
                            sim.sim_size,
                            sim.sim_size60.unwrap_or(sim.sim_size),
                            sim.sim_frames,
                        )
                        .and_then(|pairs| {
                            source::FrameSource::from_pairs(pairs, format.pixel_format())
                        })
                    } else {
                        source::FrameSource::new(
                            source.images.as_deref(),
                            source.pattern,
                            pattern60,
                            format.pixel_format(),
                        )
                    }
                    .and_then(|frames| publish::run(&common, &frames, rate, count))
                })
            }
        }
        Command::Record {
            common,
            out,
            frames,
            labels,
            duration,
            count,
            force,
        } => record::run(
            &common,
            record::Options {
                out,
                frames,
                labels,
                duration,
                count,
                force,
            },
        ),
        Command::Watch {
            common,
            overlay_every,
            overlay_dir,
            duration,
            wait,
        } => watch::run(&common, overlay_every.zip(overlay_dir), duration, wait),
        Command::Bench {
            common,
            count,
            rate,
            images,
            pattern,
            format,
            timeout,
            json,
            plot,
            wait,
        } => source::FrameSource::new(
            images.as_deref(),
            Some(pattern),
            None,
            format.pixel_format(),
        )
        .and_then(|frames| {
            bench::run(
                &common,
                &frames,
                bench::Options {
                    count,
                    rate,
                    timeout: std::time::Duration::from_secs_f64(timeout.max(0.001)),
                    json,
                    plot,
                    wait,
                },
            )
        }),
        Command::Reload { common, timeout } => {
            reload::run(&common, std::time::Duration::from_secs_f64(timeout))
        }
        Command::Bridge { args } => bridge(&args),
        Command::Status { common, timeout } => {
            status::run(&common, std::time::Duration::from_secs_f64(timeout))
        }
        Command::Sim {
            command:
                SimCommand::Export {
                    pairs,
                    seed,
                    size,
                    size60,
                    frames_per_scene,
                    out,
                    color_labels,
                    threads,
                },
        } => set_threads(threads).and_then(|()| {
            sim::export(sim::ExportArgs {
                pairs,
                seed,
                size,
                size60,
                frames_per_scene,
                out,
                color_labels,
            })
            .map(|()| Ended::Complete)
        }),
        Command::Sim {
            command:
                SimCommand::Bench {
                    seed,
                    size,
                    pairs,
                    threads,
                },
        } => set_threads(threads)
            .and_then(|()| sim::bench(seed, size, pairs))
            .map(|()| Ended::Complete),
    };
    match result {
        Ok(ended) => {
            if let Ended::Interrupted(signal) = ended {
                eprintln!("semshare: stopped by {signal} before the run was complete");
            }
            ended.exit_code()
        }
        Err(error) => {
            eprintln!("semshare: error: {error:#}");
            ExitCode::FAILURE
        }
    }
}
