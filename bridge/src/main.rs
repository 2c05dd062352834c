//! `semshare-bridge` (also run as `semshare bridge`): the rig's label maps and frame pairs
//! between this host's shared memory and a Zenoh network.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use semshare_bridge::network::NetworkOptions;
use semshare_bridge::{inbound, out};
use semshare_client::proto::{BridgeStream, CameraId, DEFAULT_RIG_NAME, RigName};
use semshare_client::{DEFAULT_PREFIX, catch_termination_signals};

#[derive(Debug, Parser)]
#[command(
    name = "semshare-bridge",
    version,
    about = "Label maps and frame pairs between shared memory and a Zenoh network"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// From this host's shared memory to the network: the rig's label maps (and, with
    /// --frames, its frame pairs), each as one sample on `semshare/<rig>/labels/cam120`,
    /// `…/cam60` (`semshare/<rig>/frames`).
    Out(BridgeArgs),
    /// From the network into this host's shared memory: samples of those keys, validated, then
    /// published on the rig's services as the daemon (or a sensor) would.
    In(BridgeArgs),
}

#[derive(Debug, Args)]
struct BridgeArgs {
    /// iceoryx2 shared-memory prefix on this host.
    #[arg(long, default_value = DEFAULT_PREFIX)]
    prefix: String,
    /// Rig name: the root of the service names and the keys.
    #[arg(long, value_parser = parse_rig, default_value = DEFAULT_RIG_NAME)]
    rig: RigName,
    /// Carry the frame pairs too (a remote sensor feeding a daemon, a remote recorder).
    #[arg(long)]
    frames: bool,
    /// Do not carry the label maps (with --frames: frames only).
    #[arg(long, requires = "frames")]
    no_labels: bool,
    /// A Zenoh configuration file (JSON5); the options below are applied over it.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    /// Zenoh mode: peer (the default), client or router.
    #[arg(long)]
    mode: Option<String>,
    /// An endpoint to connect to, e.g. tcp/192.168.1.20:7447 (repeatable); retried until it
    /// answers, and again after it went away.
    #[arg(long)]
    connect: Vec<String>,
    /// An endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable).
    #[arg(long)]
    listen: Vec<String>,
    /// Use only the endpoints given: no multicast scouting for other peers.
    #[arg(long)]
    no_multicast_scouting: bool,
}

impl BridgeArgs {
    fn streams(&self) -> Vec<BridgeStream> {
        let mut streams = Vec::new();
        if !self.no_labels {
            streams.push(BridgeStream::Labels(CameraId::Cam120));
            streams.push(BridgeStream::Labels(CameraId::Cam60));
        }
        if self.frames {
            streams.push(BridgeStream::Frames);
        }
        streams
    }

    fn network(&self) -> NetworkOptions {
        NetworkOptions {
            config_file: self.zenoh_config.clone(),
            mode: self.mode.clone(),
            connect: self.connect.clone(),
            listen: self.listen.clone(),
            no_multicast_scouting: self.no_multicast_scouting,
        }
    }
}

/// `out::run` or `inbound::run`.
type Runner = fn(&str, &RigName, &[BridgeStream], &zenoh::Session) -> anyhow::Result<()>;

fn parse_rig(text: &str) -> Result<RigName, String> {
    RigName::new(text).map_err(|error| error.to_string())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,zenoh=warn".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(
            std::io::IsTerminal::is_terminal(&std::io::stderr())
                && std::env::var_os("NO_COLOR").is_none(),
        )
        .init();
    catch_termination_signals();
    let (args, run): (_, Runner) = match &cli.command {
        Command::Out(args) => (args, out::run),
        Command::In(args) => (args, inbound::run),
    };
    let result = args
        .network()
        .open()
        .map_err(anyhow::Error::from)
        .and_then(|session| run(&args.prefix, &args.rig, &args.streams(), &session));
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            tracing::error!("{error:#}");
            ExitCode::FAILURE
        }
    }
}
