//! `semshared`: the semshare daemon and its offline tools.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

#[path = "semshared/eval.rs"]
mod eval;
#[path = "semshared/profile.rs"]
mod profile;

use profile::Profile;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use semshare_service::config::{ConfigOverrides, ServeConfig};
use semshare_service::engine::weights::WeightFile;
use semshare_service::engine::{Isa, Shape, Tensor};
use semshare_service::flo::write_flo;
use semshare_service::image::{RgbImage, read_rgb_png, write_label_png, write_overlay_png};
use semshare_service::model::dual::{DualModel, FlowKind};
use semshare_service::model::pwcnet::{self, PwcNet};
use semshare_service::model::{LrasppMobileNetV3, ServedModel};
use semshare_service::pipeline::{self, DaemonExitCode, ReloadRequest, Shutdown};
use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};

/// Counts the bytes each thread requests, so that the daemon measures its workspaces before it
/// plans them (`semshare_service::memory`).
#[global_allocator]
static ALLOCATOR: semshare_service::memory::MeteredAllocator =
    semshare_service::memory::MeteredAllocator;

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
    /// overlay), a dual-camera model on a CAM-120 / CAM-60 pair (`--model dual`: both logit
    /// maps, label maps and overlays) or optical flow between two PNGs (`--model pwcnet`: a
    /// `.flo` file).
    Infer(InferArgs),
    /// Serve the rig: frame pairs in, label maps out, over iceoryx2 shared memory.
    Serve(ServeArgs),
    /// Evaluate a model on an exported split (`semshare sim export`): per-class IoU of CAM-60,
    /// CAM-120 and CAM-120's overlap, pixel accuracy, flow end-point error, parameters, fps.
    Eval(eval::EvalArgs),
    /// Remove what dead daemons, sensors and planners left in shared memory under a prefix:
    /// their nodes' resources and, once no node is alive on the prefix, every file of it in
    /// /dev/shm. Live nodes are listed and left alone.
    Cleanup(CleanupArgs),
}

#[derive(Debug, clap::Args)]
struct CleanupArgs {
    /// iceoryx2 prefix to clean (the daemon's `ipc.prefix`).
    #[arg(long, default_value = "iox2_")]
    prefix: String,
}

#[derive(Debug, clap::Args)]
struct ServeArgs {
    /// Weights (safetensors): a segmentation network or a dual-camera model file; overrides
    /// the config's `model.weights` (default: the shipped loosely coupled model, built in).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// A TOML config laid over the shipped defaults (`models/default.toml`, built in).
    #[arg(long)]
    config: Option<PathBuf>,
    /// iceoryx2 prefix of every shared-memory file; overrides `ipc.prefix`.
    #[arg(long)]
    prefix: Option<String>,
    /// Rig name, root of the service names; overrides `rig.name`.
    #[arg(long)]
    rig: Option<String>,
    /// How the IPC thread waits for frame pairs: block, backoff, spin or predictive; overrides
    /// `ipc.wait`.
    #[arg(long)]
    wait: Option<String>,
    /// Serve Prometheus metrics at http://ADDR/metrics and health at /live and /ready, e.g.
    /// 127.0.0.1:9464 (port 0: any free port, logged); overrides `metrics.listen`.
    #[arg(long, value_name = "ADDR")]
    metrics: Option<String>,
}

/// The networks `semshared infer` runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum InferModel {
    /// torchvision's `lraspp_mobilenet_v3_large`: segmentation of `--image`.
    Lraspp,
    /// A dual-camera model file (`semshare.mode` in its metadata): the pair `--pair CAM120
    /// CAM60`.
    Dual,
    /// PWC-Net with NVlabs' names (e.g. ptlflow's `pwcnet` state dict): flow of `--pair`.
    Pwcnet,
}

#[derive(Debug, clap::Args)]
struct InferArgs {
    /// Which network the weights are; without it, a file with `semshare.mode` in its metadata
    /// is a dual-camera model and any other a segmentation network (`lraspp`).
    #[arg(long, value_enum)]
    model: Option<InferModel>,
    /// Weights as safetensors: torchvision's `lraspp_mobilenet_v3_large` state dict, a
    /// dual-camera model file (`seg.`, `ffm60.`, `ffm120.` and its `semshare.*` metadata), or
    /// an NVlabs-layout PWC-Net (its configuration — dense connections, context network,
    /// channels, finest level — is read from the tensor shapes).
    #[arg(long)]
    weights: PathBuf,
    /// Input image (lraspp): 8-bit RGB or RGBA PNG.
    #[arg(long)]
    image: Option<PathBuf>,
    /// Two images: CAM-120 then CAM-60 (dual; each at its own size), or A and B of the same
    /// size (pwcnet: the flow maps pixels of A to B).
    #[arg(long, num_args = 2, value_names = ["A", "B"])]
    pair: Option<Vec<PathBuf>>,
    /// The rig a dual model shares semantics on (`semshared serve`'s TOML config; only its
    /// `rig` tables are used, the intrinsics rescaled to the images' sizes). Default: the
    /// shipped rig.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Write the flow at the input resolution as a Middlebury `.flo` file (pwcnet; dual models
    /// with a flow network: CAM-60 → the homography-warped CAM-120 image).
    #[arg(long)]
    flow_out: Option<PathBuf>,
    /// Write the logits as safetensors, NCHW f32 at 1/8 resolution: tensor `logits` (lraspp),
    /// or `logits120` and `logits60`, both cameras' final logits (dual).
    #[arg(long)]
    logits_out: Option<PathBuf>,
    /// Write the label map as an 8-bit gray PNG of class indices at the input resolution
    /// (lraspp); dual: a folder that gets `labels120.png`, `labels60.png`, `overlay120.png`
    /// and `overlay60.png`.
    #[arg(long)]
    labels_out: Option<PathBuf>,
    /// Write the image with the class colours blended over it (RGB PNG; lraspp).
    #[arg(long)]
    overlay_out: Option<PathBuf>,
    /// After one warm-up pass, time this many more passes and print, as the last line,
    /// `forward_ms_median=` (lraspp, pwcnet) or `pair_ms_median=` (dual: all stages and
    /// both label writes).
    #[arg(long, default_value_t = 0)]
    repeat: usize,
    /// Time the engine's layer spans over the `--repeat` passes in memory and print their
    /// per-pass medians as a table before the last line (unlike `RUST_LOG=…=trace`, which
    /// writes a line per span from inside the pass and slows a two-thread pass by a quarter).
    #[arg(long)]
    profile: bool,
    /// Engine threads.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u16).range(1..=256))]
    threads: u16,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let profile = match &cli.command {
        Command::Infer(args) if args.profile => Some(Profile::default()),
        _ => None,
    };
    init_tracing(profile.as_ref());
    let result = match cli.command {
        Command::Infer(args) => infer(&args, profile.as_ref()),
        Command::Eval(args) => eval::eval(&args),
        Command::Serve(args) => return serve(&args),
        Command::Cleanup(args) => cleanup(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}

fn cleanup(args: &CleanupArgs) -> anyhow::Result<()> {
    let shm = std::path::Path::new("/dev/shm");
    let report = semshare_service::ipc::cleanup(&args.prefix, shm)?;
    println!(
        "prefix {:?}: removed the resources of {} dead node(s)",
        args.prefix, report.dead_nodes_removed
    );
    for (name, pid) in &report.alive {
        println!("alive, left alone: node {name:?} of process {pid}");
    }
    if report.unknown > 0 {
        println!(
            "{} node(s) of unknown state (no permission, or inconsistent), left alone",
            report.unknown
        );
    }
    for path in &report.files_removed {
        println!("removed {}", path.display());
    }
    if report.alive.is_empty() && report.unknown == 0 {
        println!(
            "no node is left on the prefix: {} file(s) removed from {}",
            report.files_removed.len(),
            shm.display()
        );
    }
    Ok(())
}

fn serve(args: &ServeArgs) -> ExitCode {
    let overrides = ConfigOverrides {
        weights: args.weights.clone(),
        prefix: args.prefix.clone(),
        rig: args.rig.clone(),
        ipc_wait: args.wait.clone(),
        metrics_listen: args.metrics.clone(),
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
    // SIGHUP: reload the weights named in the config, keeping the model serving if they do
    // not fit.
    let reload = ReloadRequest::new();
    if let Err(err) = signal_hook::flag::register(SIGHUP, reload.flag()) {
        eprintln!("error: cannot install the SIGHUP handler: {err}");
        return ExitCode::from(DaemonExitCode::Startup.code());
    }
    match pipeline::run(&config, &shutdown, &reload) {
        Ok(()) => ExitCode::from(DaemonExitCode::Success.code()),
        Err(err) => {
            tracing::error!("{err}");
            eprintln!("error: {err}");
            ExitCode::from(err.exit_code().code())
        }
    }
}

/// Logs to stderr as `RUST_LOG` says (default `info`); layer spans are at TRACE:
/// `RUST_LOG=semshare_service=trace` prints each layer's time as it closes. With `profile`, the
/// engine's spans are also timed into it, whatever `RUST_LOG` says.
fn init_tracing(profile: Option<&Profile>) {
    use tracing_subscriber::Layer as _;
    use tracing_subscriber::layer::SubscriberExt as _;
    use tracing_subscriber::util::SubscriberInitExt as _;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let log = tracing_subscriber::fmt::layer()
        .with_span_events(tracing_subscriber::fmt::format::FmtSpan::CLOSE)
        .with_writer(std::io::stderr)
        .with_filter(filter);
    let profile = profile.map(|profile| {
        profile.clone().with_filter(
            tracing_subscriber::filter::Targets::new()
                .with_target("semshare_service", tracing::Level::TRACE),
        )
    });
    tracing_subscriber::registry()
        .with(log)
        .with(profile)
        .init();
}

fn infer(args: &InferArgs, profile: Option<&Profile>) -> Result<()> {
    if profile.is_some() && args.repeat == 0 {
        bail!("--profile times the --repeat passes: give --repeat N (N ≥ 1)");
    }
    let isa = Isa::from_env()?;
    tracing::info!(kernels = %isa.level(), "kernel path selected");
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads as usize)
        .build()
        .context("cannot start the engine's threads")?;
    let file = WeightFile::open(&args.weights)?;
    let is_dual = ServedModel::is_dual_file(&file);
    match (args.model, is_dual) {
        (Some(InferModel::Pwcnet), _) => infer_flow(args, &file, isa, &pool, profile),
        (Some(InferModel::Dual) | None, true) => infer_dual(args, &file, isa, &pool, profile),
        (None | Some(InferModel::Lraspp), false) => {
            infer_segmentation(args, &file, isa, &pool, profile)
        }
        (Some(InferModel::Lraspp), true) => bail!(
            "{} is a dual-camera model file (it has `semshare.mode` metadata): leave out \
             --model or give --model dual, with --pair CAM120.png CAM60.png",
            args.weights.display()
        ),
        (Some(InferModel::Dual), false) => bail!(
            "{}: metadata `semshare.mode` is missing, so it is no dual-camera model file",
            args.weights.display()
        ),
    }
}

/// Runs `run` once, then `args.repeat` timed times, printing `{label}=<median ms>` when timed, and
/// before it, with `profile`, the layer spans' table of the timed passes.
fn run_timed<E>(
    pool: &rayon::ThreadPool,
    args: &InferArgs,
    label: &str,
    profile: Option<&Profile>,
    mut run: impl FnMut() -> std::result::Result<(), E> + Send,
) -> std::result::Result<(), E>
where
    E: Send,
{
    let (repeat, threads) = (args.repeat, args.threads);
    pool.install(&mut run)?;
    if repeat > 0 {
        let mut times = Vec::with_capacity(repeat);
        for pass in 0..repeat {
            if let Some(profile) = profile {
                profile.start_pass(pass);
            }
            let start = Instant::now();
            pool.install(&mut run)?;
            times.push(start.elapsed().as_secs_f64() * 1e3);
        }
        if let Some(profile) = profile {
            profile.stop();
            print!("{}", profile.report(repeat));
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
            "timed passes"
        );
        println!("{label}={median:.3}");
    }
    Ok(())
}

/// A PNG as the engine reads it, with the path in any error.
fn read_image(path: &Path) -> Result<RgbImage> {
    let image = read_rgb_png(path)?;
    image
        .view()
        .with_context(|| format!("{}", path.display()))?;
    Ok(image)
}

fn infer_dual(
    args: &InferArgs,
    file: &WeightFile,
    isa: Isa,
    pool: &rayon::ThreadPool,
    profile: Option<&Profile>,
) -> Result<()> {
    let Some([path120, path60]) = args.pair.as_deref() else {
        bail!("a dual-camera model needs --pair CAM120.png CAM60.png");
    };
    if args.image.is_some() || args.overlay_out.is_some() {
        bail!(
            "--image and --overlay-out are for --model lraspp; a dual model reads --pair and \
             writes both overlays into the --labels-out folder"
        );
    }
    let model = DualModel::from_file(file)?;
    if args.flow_out.is_some() && model.flow() == FlowKind::None {
        bail!(
            "--flow-out: {} has no flow network (metadata `semshare.flow` = \"none\", or \
             mode {}: stage I alone), so there is no flow to write",
            args.weights.display(),
            model.mode()
        );
    }
    let rig = ServeConfig::load(args.config.as_deref(), &ConfigOverrides::default())?.geometry;
    let cam120 = read_image(path120)?;
    let cam60 = read_image(path60)?;
    let size = |image: &RgbImage| (image.width as u32, image.height as u32);
    let mut ws = model
        .workspace(&rig, size(&cam120), size(&cam60))
        .context("cannot plan the sharing module for these image sizes on this rig")?;
    let (view120, view60) = (cam120.view()?, cam60.view()?);
    let mut labels120 = vec![0u8; cam120.width * cam120.height];
    let mut labels60 = vec![0u8; cam60.width * cam60.height];
    tracing::info!(
        mode = %model.mode(),
        ffm = ?model.ffm_kinds(),
        logit_bias60 = ?model.logit_bias()[0],
        logit_bias120 = ?model.logit_bias()[1],
        cam120 = format_args!("{}×{}", cam120.width, cam120.height),
        cam60 = format_args!("{}×{}", cam60.width, cam60.height),
        "dual-camera model loaded"
    );
    run_timed(pool, args, "pair_ms_median", profile, || {
        model.forward(isa, view120, view60, &mut ws);
        model.write_labels(
            isa,
            &ws.join,
            &mut labels120,
            cam120.width,
            &mut labels60,
            cam60.width,
        );
        Ok::<(), std::convert::Infallible>(())
    })?;

    if let Some(path) = &args.logits_out {
        let (logits120, shape120) = ws.logits120();
        let (logits60, shape60) = ws.logits60();
        write_logits(
            path,
            &[
                ("logits120", logits120, shape120),
                ("logits60", logits60, shape60),
            ],
        )?;
    }
    if let Some(dir) = &args.labels_out {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create the folder {}", dir.display()))?;
        write_label_png(
            dir.join("labels120.png"),
            &labels120,
            cam120.width,
            cam120.height,
        )?;
        write_label_png(
            dir.join("labels60.png"),
            &labels60,
            cam60.width,
            cam60.height,
        )?;
        write_overlay_png(dir.join("overlay120.png"), &cam120, &labels120)?;
        write_overlay_png(dir.join("overlay60.png"), &cam60, &labels60)?;
    }
    if let Some(path) = &args.flow_out {
        // The flow the sharing module used, from its own grid to every CAM-60 pixel: the map
        // from CAM-60 to the homography-warped CAM-120 image (service/README.md).
        let field = ws.flow().context("the model ran without its flow")?;
        let mut flow = vec![0.0f32; 2 * cam60.width * cam60.height];
        field.to_full_resolution(size(&cam60), &mut flow);
        write_flo(path, &flow, cam60.width, cam60.height)?;
    }
    Ok(())
}

fn infer_flow(
    args: &InferArgs,
    file: &WeightFile,
    isa: Isa,
    pool: &rayon::ThreadPool,
    profile: Option<&Profile>,
) -> Result<()> {
    let Some([path_a, path_b]) = args.pair.as_deref() else {
        bail!("--model pwcnet needs --pair A.png B.png");
    };
    if args.image.is_some()
        || args.logits_out.is_some()
        || args.labels_out.is_some()
        || args.overlay_out.is_some()
        || args.config.is_some()
    {
        bail!(
            "--image, --logits-out, --labels-out, --overlay-out and --config are for a \
             segmentation or dual-camera model"
        );
    }
    let config = pwcnet::detect_config(file)?;
    tracing::info!(?config, "PWC-Net configuration read from the weights");
    let model = PwcNet::from_file(file, &config)?;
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
    run_timed(pool, args, "forward_ms_median", profile, || {
        model.flow_rgb8(isa, view_a, view_b, &mut ws).map(|_| ())
    })?;
    if let Some(path) = &args.flow_out {
        write_flo(path, ws.flow(), a.width, a.height)?;
    }
    Ok(())
}

fn infer_segmentation(
    args: &InferArgs,
    file: &WeightFile,
    isa: Isa,
    pool: &rayon::ThreadPool,
    profile: Option<&Profile>,
) -> Result<()> {
    let Some(image_path) = &args.image else {
        bail!("--model lraspp needs --image");
    };
    if args.pair.is_some() || args.flow_out.is_some() || args.config.is_some() {
        bail!("--pair, --flow-out and --config are for a dual-camera model file or --model pwcnet");
    }
    let model = LrasppMobileNetV3::from_file(file)?;
    let image = read_rgb_png(image_path)?;
    let view = image
        .view()
        .with_context(|| format!("{}", image_path.display()))?;

    let mut ws = model.workspace(image.height, image.width);
    let mut labels = vec![0u8; image.width * image.height];
    run_timed(pool, args, "forward_ms_median", profile, || {
        model.segment(isa, view, &mut ws, &mut labels, image.width)
    })?;

    if let Some(path) = &args.logits_out {
        let (logits, shape) = ws.logits();
        write_logits(path, &[("logits", logits, shape)])?;
    }
    if let Some(path) = &args.labels_out {
        write_label_png(path, &labels, image.width, image.height)?;
    }
    if let Some(path) = &args.overlay_out {
        write_overlay_png(path, &image, &labels)?;
    }
    Ok(())
}

/// Writes each `(name, NHWC logits, shape)` as an NCHW f32 tensor `[1, c, h, w]` of one
/// safetensors file.
fn write_logits(path: &Path, tensors: &[(&str, &[f32], Shape)]) -> Result<()> {
    if path.as_os_str().is_empty() {
        bail!("--logits-out is empty");
    }
    let bytes: Vec<(&str, Shape, Vec<u8>)> = tensors
        .iter()
        .map(|&(name, logits, shape)| {
            let nchw = Tensor::from_vec(shape, logits.to_vec()).to_nchw();
            (
                name,
                shape,
                nchw.iter().flat_map(|v| v.to_le_bytes()).collect(),
            )
        })
        .collect();
    let mut views = Vec::with_capacity(bytes.len());
    for (name, shape, data) in &bytes {
        let view = safetensors::tensor::TensorView::new(
            safetensors::Dtype::F32,
            vec![1, shape.c, shape.h, shape.w],
            data,
        )?;
        views.push((*name, view));
    }
    safetensors::serialize_to_file(views, None, path)
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}
