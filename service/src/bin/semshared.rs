//! `semshared`: the semshare daemon and its offline tools.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

#[path = "semshared/eval.rs"]
mod eval;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use semshare_service::config::{ConfigOverrides, ServeConfig};
use semshare_service::engine::weights::WeightFile;
use semshare_service::engine::{Isa, Shape, Tensor};
use semshare_service::flo::write_flo;
use semshare_service::image::{read_rgb_png, write_label_png, write_overlay_png};
use semshare_service::model::LrasppMobileNetV3;
use semshare_service::model::pwcnet::{self, PwcNet};
use semshare_service::pipeline::{self, DaemonExitCode, Shutdown};
use signal_hook::consts::{SIGINT, SIGTERM};

#[derive(Debug, Parser)]
#[command(
    name = "semshared",
    version,
    about = "semshare: dual-camera scene parsing with shared semantics"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run a network offline: segmentation of one PNG (`--model lraspp`: logits, labels,
    /// overlay) or optical flow between two PNGs (`--model pwcnet`: a `.flo` file).
    Infer(InferArgs),
    /// Serve the rig: frame pairs in, label maps out, over iceoryx2 shared memory.
    Serve(ServeArgs),
    /// Evaluate a model on an exported split (`semshare sim export`): per-class IoU of CAM-60,
    /// CAM-120 and CAM-120's overlap, pixel accuracy, flow end-point error, parameters, fps.
    Eval(eval::EvalArgs),
}

#[derive(Debug, clap::Args)]
struct ServeArgs {
    /// Segmentation weights (safetensors); overrides the config's `model.weights`.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// A TOML config laid over the shipped defaults (`models/default.toml`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// iceoryx2 prefix of every shared-memory file; overrides `ipc.prefix`.
    #[arg(long)]
    prefix: Option<String>,
    /// Rig name, root of the service names; overrides `rig.name`.
    #[arg(long)]
    rig: Option<String>,
}

/// The networks `semshared infer` runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum InferModel {
    /// torchvision's `lraspp_mobilenet_v3_large`: segmentation of `--image`.
    Lraspp,
    /// PWC-Net with NVlabs' names (e.g. ptlflow's `pwcnet` state dict): flow of `--pair`.
    Pwcnet,
}

#[derive(Debug, clap::Args)]
struct InferArgs {
    /// Which network the weights are.
    #[arg(long, value_enum, default_value_t = InferModel::Lraspp)]
    model: InferModel,
    /// Weights as safetensors with the PyTorch state-dict names: torchvision's
    /// `lraspp_mobilenet_v3_large`, or an NVlabs-layout PWC-Net (its configuration — dense
    /// connections, context network, channels, finest level — is read from the tensor shapes).
    #[arg(long)]
    weights: PathBuf,
    /// Input image (lraspp): 8-bit RGB or RGBA PNG.
    #[arg(long)]
    image: Option<PathBuf>,
    /// Two images of the same size (pwcnet): the flow maps pixels of A to B.
    #[arg(long, num_args = 2, value_names = ["A", "B"])]
    pair: Option<Vec<PathBuf>>,
    /// Write the flow (pwcnet) at the input resolution as a Middlebury `.flo` file.
    #[arg(long)]
    flow_out: Option<PathBuf>,
    /// Write the head's logits (tensor `logits`, NCHW f32, 1/8 resolution) as safetensors.
    #[arg(long)]
    logits_out: Option<PathBuf>,
    /// Write the label map (8-bit gray PNG of class indices, input resolution).
    #[arg(long)]
    labels_out: Option<PathBuf>,
    /// Write the image with the class colours blended over it (RGB PNG).
    #[arg(long)]
    overlay_out: Option<PathBuf>,
    /// After one warm-up pass, time this many more passes and print `forward_ms_median=`.
    #[arg(long, default_value_t = 0)]
    repeat: usize,
    /// Engine threads.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u16).range(1..=256))]
    threads: u16,
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        // Layer spans are at TRACE: `RUST_LOG=semshare_service=trace` prints each layer's time.
        .with_span_events(tracing_subscriber::fmt::format::FmtSpan::CLOSE)
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Infer(args) => infer(&args),
        Command::Eval(args) => eval::eval(&args),
        Command::Serve(args) => return serve(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}

fn serve(args: &ServeArgs) -> ExitCode {
    let overrides = ConfigOverrides {
        weights: args.weights.clone(),
        prefix: args.prefix.clone(),
        rig: args.rig.clone(),
    };
    let config = match ServeConfig::load(args.config.as_deref(), &overrides) {
        Ok(config) => config,
        Err(err) => {
            tracing::error!("{err}");
            eprintln!("error: {err}");
            return ExitCode::from(DaemonExitCode::Config.code());
        }
    };
    let shutdown = Shutdown::new();
    // First SIGINT/SIGTERM: set the flag, the daemon drains and exits 0. Second: exit at once.
    for signal in [SIGINT, SIGTERM] {
        let registered = signal_hook::flag::register_conditional_shutdown(
            signal,
            i32::from(DaemonExitCode::ForcedStop.code()),
            shutdown.flag(),
        )
        .and_then(|_| signal_hook::flag::register(signal, shutdown.flag()));
        if let Err(err) = registered {
            eprintln!("error: cannot install the signal handlers: {err}");
            return ExitCode::from(DaemonExitCode::Startup.code());
        }
    }
    match pipeline::run(&config, &shutdown) {
        Ok(()) => ExitCode::from(DaemonExitCode::Success.code()),
        Err(err) => {
            tracing::error!("{err}");
            eprintln!("error: {err}");
            ExitCode::from(err.exit_code().code())
        }
    }
}

fn infer(args: &InferArgs) -> Result<()> {
    let isa = Isa::from_env()?;
    tracing::info!(kernels = %isa.level(), "kernel path selected");
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads as usize)
        .build()
        .context("cannot start the engine's threads")?;
    match args.model {
        InferModel::Lraspp => infer_segmentation(args, isa, &pool),
        InferModel::Pwcnet => infer_flow(args, isa, &pool),
    }
}

/// Runs `run` once, then `repeat` timed times, printing `forward_ms_median=` when timed.
fn run_timed<E>(
    pool: &rayon::ThreadPool,
    repeat: usize,
    threads: u16,
    mut run: impl FnMut() -> std::result::Result<(), E> + Send,
) -> std::result::Result<(), E>
where
    E: Send,
{
    pool.install(&mut run)?;
    if repeat > 0 {
        let mut times = Vec::with_capacity(repeat);
        for _ in 0..repeat {
            let start = Instant::now();
            pool.install(&mut run)?;
            times.push(start.elapsed().as_secs_f64() * 1e3);
        }
        times.sort_by(f64::total_cmp);
        let median = if times.len() % 2 == 1 {
            times[times.len() / 2]
        } else {
            (times[times.len() / 2 - 1] + times[times.len() / 2]) / 2.0
        };
        tracing::info!(
            runs = times.len(),
            min_ms = times[0],
            max_ms = times[times.len() - 1],
            threads,
            "timed forward passes"
        );
        println!("forward_ms_median={median:.3}");
    }
    Ok(())
}

fn infer_flow(args: &InferArgs, isa: Isa, pool: &rayon::ThreadPool) -> Result<()> {
    let Some([path_a, path_b]) = args.pair.as_deref() else {
        bail!("--model pwcnet needs --pair A.png B.png");
    };
    if args.image.is_some()
        || args.logits_out.is_some()
        || args.labels_out.is_some()
        || args.overlay_out.is_some()
    {
        bail!("--image, --logits-out, --labels-out and --overlay-out are for --model lraspp");
    }
    let file = WeightFile::open(&args.weights)?;
    let config = pwcnet::detect_config(&file)?;
    tracing::info!(?config, "PWC-Net configuration read from the weights");
    let model = PwcNet::from_file(&file, &config)?;
    let a = read_rgb_png(path_a)?;
    let b = read_rgb_png(path_b)?;
    let view_a = a.view().with_context(|| format!("{}", path_a.display()))?;
    let view_b = b.view().with_context(|| format!("{}", path_b.display()))?;
    if (a.width, a.height) != (b.width, b.height) {
        bail!(
            "{} is {}×{} but {} is {}×{}",
            path_a.display(),
            a.width,
            a.height,
            path_b.display(),
            b.width,
            b.height
        );
    }
    let mut ws = model.flow_workspace(a.height, a.width);
    run_timed(pool, args.repeat, args.threads, || {
        model.flow_rgb8(isa, view_a, view_b, &mut ws).map(|_| ())
    })?;
    if let Some(path) = &args.flow_out {
        write_flo(path, ws.flow(), a.width, a.height)?;
    }
    Ok(())
}

fn infer_segmentation(args: &InferArgs, isa: Isa, pool: &rayon::ThreadPool) -> Result<()> {
    let Some(image_path) = &args.image else {
        bail!("--model lraspp needs --image");
    };
    if args.pair.is_some() || args.flow_out.is_some() {
        bail!("--pair and --flow-out are for --model pwcnet");
    }
    let file = WeightFile::open(&args.weights)?;
    let model = LrasppMobileNetV3::from_file(&file)?;
    let image = read_rgb_png(image_path)?;
    let view = image
        .view()
        .with_context(|| format!("{}", image_path.display()))?;

    let mut ws = model.workspace(image.height, image.width);
    let mut labels = vec![0u8; image.width * image.height];
    run_timed(pool, args.repeat, args.threads, || {
        model.segment(isa, view, &mut ws, &mut labels, image.width)
    })?;

    if let Some(path) = &args.logits_out {
        let (logits, shape) = ws.logits();
        write_logits(path, logits, shape)?;
    }
    if let Some(path) = &args.labels_out {
        write_label_png(path, &labels, image.width, image.height)?;
    }
    if let Some(path) = &args.overlay_out {
        write_overlay_png(path, &image, &labels)?;
    }
    Ok(())
}

fn write_logits(path: &Path, logits: &[f32], shape: Shape) -> Result<()> {
    let nchw = Tensor::from_vec(shape, logits.to_vec()).to_nchw();
    let bytes: Vec<u8> = nchw.iter().flat_map(|v| v.to_le_bytes()).collect();
    let view = safetensors::tensor::TensorView::new(
        safetensors::Dtype::F32,
        vec![1, shape.c, shape.h, shape.w],
        &bytes,
    )?;
    if path.as_os_str().is_empty() {
        bail!("--logits-out is empty");
    }
    safetensors::serialize_to_file([("logits", view)], None, path)
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}
