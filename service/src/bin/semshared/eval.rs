//! `semshared eval`: a model over an exported split (`semshare sim export`), with the columns of
//! the paper's Table II.
//!
//! - Per-class IoU `TP / (TP + FP + FN)` over every pixel of the split, for CAM-60, CAM-120 and
//!   CAM-120's overlap with CAM-60 ("120-OL": the CAM-120 pixels whose surface point lies inside
//!   CAM-60's image, `NNNN_120_occlusion.png` ≠ 2); mIoU over the classes that occur in the
//!   ground truth or the prediction; pixel accuracy.
//! - Flow end-point error of the model's own flow (dual models with a flow network), upsampled
//!   to CAM-60's resolution, against the exact `NNNN_flow_60_to_120.flo` over the CAM-60 pixels
//!   that are visible in CAM-120 (`NNNN_60_occlusion.png` = 0) with a known flow; beside it the
//!   error of stage I alone (a zero flow), which is what the flow network has to beat.
//! - Parameters (every tensor of the file but batch-norm statistics), and the median time of a
//!   pair (both networks, sharing and both label maps, all stages one after the other on one
//!   pool of `--threads`; the daemon overlaps the branches, see `semshare bench`) as fps.
//! - The warping ablation of the paper's Table V (semantics propagated without fusion): CAM-60
//!   labelled by CAM-120's segmentation alone (the network's own CAM-120 logits, before any
//!   fusion module), its logits sampled bilinearly at `m(p) = H⁻¹(p + f(p))` for every CAM-60
//!   pixel `p` (the map of `model::sharing`) and arg-maxed: with `f = 0` (stage I, the
//!   homography alone), with the model's own flow (models with a flow network), and with the
//!   exact flow of the export (where it is unknown, i.e. the point is outside CAM-120, `f = 0`):
//!   what a perfect flow network would give. Counted over the CAM-60 pixels whose surface point
//!   lies inside CAM-120's image (`NNNN_60_occlusion.png` ≠ 2; occluded pixels count, no warp can
//!   label them right), next to the model's own CAM-60 labels on the same pixels.
//! - The unsupervised losses of the paper's Table III (photometric L1 and SSIM of CAM-120
//!   carried into CAM-60 along the map, edge-aware smoothness; see [`UnsupervisedLoss`]) for the
//!   zero flow, the model's own flow and the exact flow.
//! - With several `--weights`, each model's tables and then all of them side by side, the first
//!   one the reference of the differences: Table II per class and camera, a summary row per model
//!   (mode, flow, FFM types: Tables II and VI) and the flow networks' errors (Table III).
//! - Beside each camera's mIoU in Table II and the summary, and beside each difference to the
//!   first model, a 95 % bootstrap interval over the pairs of the split (`--bootstrap N`
//!   resamples, default 1000; [`Bootstrap`]): `52.6 [50.1, 55.0]`, `+4.1 [+2.9, +5.3]`. The
//!   differences' intervals are paired (both models on the same resampled pairs). They measure
//!   how much a figure depends on which pairs are in the split, not how it varies over training
//!   runs.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use semshare_proto::CLASSES;
use semshare_service::config::{ConfigOverrides, ServeConfig};
use semshare_service::engine::tensor::Shape;
use semshare_service::engine::weights::WeightFile;
use semshare_service::engine::{Isa, Rgb8Image};
use semshare_service::eval::{
    Bootstrap, Confusion, EndPointError, UNKNOWN_FLOW, UnsupervisedLoss, class_names, one_hot,
    warp_labels,
};
use semshare_service::flo::read_flo;
use semshare_service::image::{RgbImage, read_gray_png, read_rgb_png};
use semshare_service::model::ServedModel;
use semshare_service::model::dual::DualWorkspace;
use semshare_service::model::lraspp::SegmentationWorkspace;
use semshare_service::model::rig::{RigGeometry, StageOneHomography};
use semshare_service::model::sharing::{Correspondence, FlowField, map_60_to_120, warp_features};

#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// The models: dual-model files (any mode) or plain segmentation files (run as baseline).
    /// With several (`--weights A B …`), each one's tables, then all of them side by side, the
    /// first one the reference of the differences.
    #[arg(long, required = true, num_args = 1..)]
    weights: Vec<PathBuf>,
    /// An export of `semshare sim export` (`NNNN_120.png`, `NNNN_60.png`, their `_labels.png`,
    /// `NNNN_flow_60_to_120.flo`, the occlusion PNGs).
    #[arg(long)]
    data: PathBuf,
    /// A daemon config whose rig the export was rendered with (default: the shipped rig).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Evaluate only the first N pairs.
    #[arg(long)]
    limit: Option<usize>,
    /// Engine threads.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u16).range(1..=256))]
    threads: u16,
    /// Also write the numbers as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Also write the markdown table to this file.
    #[arg(long)]
    markdown: Option<PathBuf>,
    /// Resamples of the pairs for the 95 % bootstrap intervals beside each mIoU and each
    /// difference to the first model (0: no intervals).
    #[arg(long, default_value_t = Bootstrap::RESAMPLES as u32,
          value_parser = clap::value_parser!(u32).range(0..=100_000))]
    bootstrap: u32,
}

/// The unsupervised losses of stage I, of the model's flow (models with a flow network) and of
/// the exact flow.
#[derive(Debug, Default)]
struct UnsupervisedRows {
    homography: UnsupervisedLoss,
    model_flow: Option<UnsupervisedLoss>,
    exact_flow: UnsupervisedLoss,
}

/// A confusion over the split kept pair by pair too, for the bootstrap interval of its mIoU: a
/// camera of Table II or a row of the warping ablation.
#[derive(Debug, Default)]
struct PairedConfusion {
    /// The sum of `pairs`.
    total: Confusion,
    pairs: Vec<Confusion>,
    /// The 95 % bootstrap interval of `total`'s mIoU (set by [`set_intervals`]).
    ci95: Option<(f64, f64)>,
}

impl PairedConfusion {
    fn push(&mut self, pair: Confusion) {
        self.total += &pair;
        self.pairs.push(pair);
    }
}

/// The rows of the warping ablation (see the module doc), each a confusion over the CAM-60
/// pixels inside CAM-120.
#[derive(Debug, Default)]
struct WarpAblation {
    homography: PairedConfusion,
    model_flow: Option<PairedConfusion>,
    exact_flow: PairedConfusion,
    own: PairedConfusion,
    /// CAM-120's ground-truth labels (one-hot) warped by H and by H + the exact flow: how much
    /// the geometry alone loses, whatever the network.
    truth_homography: PairedConfusion,
    truth_exact_flow: PairedConfusion,
}

impl WarpAblation {
    fn rows_mut(&mut self) -> impl Iterator<Item = &mut PairedConfusion> {
        [
            Some(&mut self.homography),
            self.model_flow.as_mut(),
            Some(&mut self.exact_flow),
            Some(&mut self.own),
            Some(&mut self.truth_homography),
            Some(&mut self.truth_exact_flow),
        ]
        .into_iter()
        .flatten()
    }
}

/// Per image size: stage I and the buffers the ablation reuses.
struct WarpPlan {
    stage_one: StageOneHomography,
    map: Correspondence,
    warped: Vec<f32>,
    labels: Vec<u8>,
    exact: Vec<f32>,
    one_hot: Vec<f32>,
    /// The images in `[0, 1]` (NHWC), CAM-120 warped into CAM-60, a CAM-60 map at full
    /// resolution and the model's flow there, for [`UnsupervisedLoss`].
    img120: Vec<f32>,
    img60: Vec<f32>,
    warped_rgb: Vec<f32>,
    map_full: Correspondence,
    model_flow_full: Vec<f32>,
}

impl WarpPlan {
    fn new(
        rig: &RigGeometry,
        size120: (u32, u32),
        size60: (u32, u32),
        classes: usize,
    ) -> Result<WarpPlan> {
        let stage_one = rig
            .homography_120_to_60(size120, size60)
            .map_err(|err| anyhow::anyhow!("{err}"))?;
        let (w60, h60) = (size60.0 as usize, size60.1 as usize);
        Ok(WarpPlan {
            stage_one,
            map: Correspondence::new(h60, w60),
            warped: vec![0.0; h60 * w60 * classes],
            labels: vec![0; h60 * w60],
            exact: vec![0.0; 2 * h60 * w60],
            one_hot: vec![0.0; size120.0 as usize * size120.1 as usize * classes],
            img120: vec![0.0; size120.0 as usize * size120.1 as usize * 3],
            img60: vec![0.0; h60 * w60 * 3],
            warped_rgb: vec![0.0; h60 * w60 * 3],
            map_full: Correspondence::new(h60, w60),
            model_flow_full: vec![0.0; 2 * h60 * w60],
        })
    }

    /// Fills `self.exact` with the export's exact flow `uv`, `f = 0` where it is unknown.
    fn set_exact_flow(&mut self, uv: &[f32]) {
        for (dst, &v) in self.exact.iter_mut().zip(uv) {
            *dst = if v.abs() > UNKNOWN_FLOW { 0.0 } else { v };
        }
    }
}

/// A markdown table row per confusion: per-class IoU, mIoU, pixel accuracy.
fn iou_row(name: &str, c: &PairedConfusion) -> String {
    let mut row = format!("| {name} |");
    for iou in c.total.iou() {
        row.push_str(&format!(" {} |", fmt_pct(iou)));
    }
    row.push_str(&format!(
        " {} | {} |\n",
        fmt_miou(c.total.miou(), c.ci95),
        fmt_pct(c.total.pixel_accuracy())
    ));
    row
}

/// A confusion's figures as a JSON object.
fn iou_json(c: &Confusion) -> serde_json::Value {
    serde_json::json!({
        "iou": c.iou(),
        "miou": c.miou(),
        "pixel_accuracy": c.pixel_accuracy(),
        "pixels": c.pixels(),
    })
}

/// A paired confusion's figures, the interval of its mIoU included.
fn paired_json(c: &PairedConfusion) -> serde_json::Value {
    let mut value = iou_json(&c.total);
    value["miou_ci95"] = ci95_json(c.ci95);
    value
}

enum EvalWorkspace {
    Plain(Box<[SegmentationWorkspace; 2]>),
    Dual(Box<DualWorkspace>),
}

struct Sample {
    stem: String,
    cam120: RgbImage,
    cam60: RgbImage,
    labels120: Vec<u8>,
    labels60: Vec<u8>,
    overlap120: Option<Vec<bool>>,
    flow: Option<ExactFlow>,
}

/// The export's exact flow CAM-60 → warped CAM-120 and what the CAM-60 occlusion mask says.
struct ExactFlow {
    /// `(u, v)` per CAM-60 pixel, Middlebury "unknown" (> 1e9) where the point has no match.
    uv: Vec<f32>,
    /// The CAM-60 pixels CAM-120 sees (occlusion 0).
    visible: Vec<bool>,
    /// The CAM-60 pixels whose point lies inside CAM-120's image (occlusion ≠ 2).
    inside120: Vec<bool>,
}

fn read_labels(path: &Path, width: usize, height: usize) -> Result<Vec<u8>> {
    let labels = read_gray_png(path, width, height)?;
    if let Some(bad) = labels.iter().find(|&&v| usize::from(v) >= CLASSES.len()) {
        bail!(
            "{}: class index {bad}, the labels have {} classes",
            path.display(),
            CLASSES.len()
        );
    }
    Ok(labels)
}

/// The stems `NNNN` of every `NNNN_120.png` in `dir`, sorted.
fn stems(dir: &Path) -> Result<Vec<String>> {
    let mut stems: Vec<String> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read the export folder {}", dir.display()))?
        .filter_map(|entry| {
            let name = entry.ok()?.file_name().into_string().ok()?;
            name.strip_suffix("_120.png").map(str::to_owned)
        })
        .collect();
    stems.sort();
    if stems.is_empty() {
        bail!(
            "{}: no NNNN_120.png pairs (a `semshare sim export` folder?)",
            dir.display()
        );
    }
    Ok(stems)
}

fn load_sample(dir: &Path, stem: &str, with_flow: bool) -> Result<Sample> {
    let path = |suffix: &str| dir.join(format!("{stem}_{suffix}"));
    let cam120 = read_rgb_png(path("120.png"))?;
    let cam60 = read_rgb_png(path("60.png"))?;
    let labels120 = read_labels(&path("120_labels.png"), cam120.width, cam120.height)?;
    let labels60 = read_labels(&path("60_labels.png"), cam60.width, cam60.height)?;
    let occlusion120 = path("120_occlusion.png");
    let overlap120 = if occlusion120.exists() {
        let occ = read_gray_png(&occlusion120, cam120.width, cam120.height)?;
        Some(occ.iter().map(|&v| v != 2).collect())
    } else {
        None
    };
    let flo_path = path("flow_60_to_120.flo");
    let flow = if with_flow || flo_path.exists() {
        let flo = read_flo(&flo_path)?;
        if (flo.width, flo.height) != (cam60.width, cam60.height) {
            bail!(
                "{}: {}×{}, but CAM-60 is {}×{}",
                flo_path.display(),
                flo.width,
                flo.height,
                cam60.width,
                cam60.height
            );
        }
        let occ = read_gray_png(path("60_occlusion.png"), cam60.width, cam60.height)?;
        Some(ExactFlow {
            uv: flo.uv,
            visible: occ.iter().map(|&v| v == 0).collect(),
            inside120: occ.iter().map(|&v| v != 2).collect(),
        })
    } else {
        None
    };
    Ok(Sample {
        stem: stem.to_owned(),
        cam120,
        cam60,
        labels120,
        labels60,
        overlap120,
        flow,
    })
}

fn fmt_pct(v: Option<f64>) -> String {
    v.map_or_else(|| "—".into(), |v| format!("{:.1}", 100.0 * v))
}

/// An mIoU in percent with its 95 % interval in brackets, `52.6 [50.1, 55.0]` (the interval
/// left out where there is none).
fn fmt_miou(v: Option<f64>, ci95: Option<(f64, f64)>) -> String {
    match (v, ci95) {
        (Some(_), Some((lo, hi))) => {
            format!("{} [{:.1}, {:.1}]", fmt_pct(v), 100.0 * lo, 100.0 * hi)
        }
        _ => fmt_pct(v),
    }
}

/// A difference of mIoU in points with its 95 % interval, `+4.1 [+2.9, +5.3]`.
fn fmt_delta(delta: Option<f64>, ci95: Option<(f64, f64)>) -> String {
    match (delta, ci95) {
        (None, _) => "—".into(),
        (Some(d), None) => format!("{:+.1}", 100.0 * d),
        (Some(d), Some((lo, hi))) => {
            format!("{:+.1} [{:+.1}, {:+.1}]", 100.0 * d, 100.0 * lo, 100.0 * hi)
        }
    }
}

/// The bootstrap intervals of every model: each camera's mIoU and, with several models, its
/// paired difference to the first model's (the first one's to itself: `[0, 0]`).
fn set_intervals(results: &mut [ModelEval], bootstrap: &Bootstrap) {
    for r in results.iter_mut() {
        for row in r.cameras.iter_mut().chain(r.ablation.rows_mut()) {
            row.ci95 = bootstrap.miou_ci95(&row.pairs);
        }
    }
    if results.len() < 2 {
        return;
    }
    let deltas: Vec<[Option<(f64, f64)>; 3]> = results
        .iter()
        .map(|r| {
            std::array::from_fn(|c| {
                bootstrap.miou_difference_ci95(&r.cameras[c].pairs, &results[0].cameras[c].pairs)
            })
        })
        .collect();
    for (r, delta) in results.iter_mut().zip(deltas) {
        r.delta_ci95 = delta;
    }
}

/// What the brackets are, written once under the tables that have them (empty without
/// intervals).
fn bootstrap_note(bootstrap: &Bootstrap, pairs: usize, compared: bool) -> String {
    if bootstrap.resamples() == 0 {
        return String::new();
    }
    format!(
        "Brackets: 95 % bootstrap interval over the {pairs} pairs ({} resamples of the pairs with replacement, percentile method): how much a figure depends on which pairs are in the split, not its spread over training runs.{}\n",
        bootstrap.resamples(),
        if compared {
            " Δ intervals paired (both models on the same resampled pairs)."
        } else {
            ""
        }
    )
}

/// Parameters of a weights file: every tensor but batch-norm statistics.
fn parameters(file: &WeightFile) -> u64 {
    file.keys()
        .iter()
        .filter(|(k, _)| {
            !k.ends_with("running_mean")
                && !k.ends_with("running_var")
                && !k.ends_with("num_batches_tracked")
        })
        .map(|(_, shape)| shape.iter().product::<usize>() as u64)
        .sum()
}

/// One model's figures over the split.
struct ModelEval {
    weights: PathBuf,
    description: String,
    /// `semshare.mode` (`baseline` for a plain segmentation file).
    mode: String,
    /// `semshare.flow` (`none` for a plain segmentation file).
    flow: String,
    /// The FFM types `60 / 120` of a dual model with fusion.
    ffm: Option<String>,
    /// A dual file's per-class logit offsets, CAM-60's and CAM-120's (`logit_bias60/120`).
    logit_bias: [Option<Vec<f32>>; 2],
    params: u64,
    pairs: usize,
    /// CAM-60, CAM-120, 120-OL, pair by pair (in the order of the split) with each camera's
    /// 95 % bootstrap interval (`None`: no mIoU, or `--bootstrap 0`).
    cameras: [PairedConfusion; 3],
    /// The paired 95 % bootstrap interval of each camera's mIoU minus the first model's (set
    /// when several models are compared).
    delta_ci95: [Option<(f64, f64)>; 3],
    epe: EndPointError,
    ablation: WarpAblation,
    unsupervised: UnsupervisedRows,
    median_ms: f64,
}

const CAMERAS: [&str; 3] = ["60", "120", "120-OL"];

impl ModelEval {
    /// The file's stem: what the comparison tables call the model.
    fn name(&self) -> String {
        self.weights.file_stem().map_or_else(
            || self.weights.display().to_string(),
            |s| s.to_string_lossy().into_owned(),
        )
    }

    fn miou(&self, camera: usize) -> Option<f64> {
        self.cameras[camera].total.miou()
    }

    /// This model's mIoU minus `first`'s on `camera`.
    fn delta(&self, first: &ModelEval, camera: usize) -> Option<f64> {
        Some(self.miou(camera)? - first.miou(camera)?)
    }

    fn fps(&self) -> f64 {
        1000.0 / self.median_ms
    }
}

pub fn eval(args: &EvalArgs) -> Result<()> {
    let isa = Isa::from_env()?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads as usize)
        .build()
        .context("cannot start the engine's threads")?;
    let config = ServeConfig::load(args.config.as_deref(), &ConfigOverrides::default())
        .map_err(|err| anyhow::anyhow!("{err}"))?;
    let rig: RigGeometry = config.geometry;
    let mut stems = stems(&args.data)?;
    if let Some(limit) = args.limit {
        stems.truncate(limit);
    }
    let mut results = Vec::with_capacity(args.weights.len());
    for (k, weights) in args.weights.iter().enumerate() {
        if args.weights.len() > 1 {
            eprintln!(
                "model {}/{}: {}",
                k + 1,
                args.weights.len(),
                weights.display()
            );
        }
        results.push(evaluate(weights, &args.data, &stems, &rig, isa, &pool)?);
    }
    let bootstrap = Bootstrap::new(args.bootstrap as usize, Bootstrap::SEED);
    set_intervals(&mut results, &bootstrap);
    let note = bootstrap_note(&bootstrap, stems.len(), results.len() > 1);
    let mut md = String::new();
    for r in &results {
        let note = (results.len() == 1).then_some(note.as_str());
        md.push_str(&markdown(r, &args.data, args.threads, note));
    }
    if results.len() > 1 {
        md.push_str(&comparison(&results, &note));
    }
    print!("{md}");
    if let Some(path) = &args.markdown {
        std::fs::write(path, &md).with_context(|| format!("cannot write {}", path.display()))?;
    }
    if let Some(path) = &args.json {
        let json = match &results[..] {
            [one] => json(one, &bootstrap),
            many => serde_json::json!({
                "pairs": stems.len(),
                "models": many
                    .iter()
                    .map(|r| {
                        let mut model = json(r, &bootstrap);
                        model["delta_vs_first"] = delta_json(r, &many[0]);
                        model
                    })
                    .collect::<Vec<_>>(),
            }),
        };
        let text = serde_json::to_string_pretty(&json).expect("a JSON value serialises");
        std::fs::write(path, text + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

/// Runs one model over the pairs `stems` of `data`.
fn evaluate(
    weights: &Path,
    data: &Path,
    stems: &[String],
    rig: &RigGeometry,
    isa: Isa,
    pool: &rayon::ThreadPool,
) -> Result<ModelEval> {
    let file = WeightFile::open(weights)?;
    let params = parameters(&file);
    let model = ServedModel::from_file(&file)?;
    drop(file);
    let classes = model.num_classes();
    let (description, mode, flow, ffm, logit_bias) = match &model {
        ServedModel::Dual(model) => {
            let ffm = model.ffm_kinds().map(|(a, b)| format!("{a} / {b}"));
            let kinds = ffm
                .as_ref()
                .map(|k| format!(", FFM {k}"))
                .unwrap_or_default();
            let logit_bias = model.logit_bias().map(|b| b.map(<[f32]>::to_vec));
            let offsets = if logit_bias.iter().any(Option::is_some) {
                ", logit offsets"
            } else {
                ""
            };
            let desc = format!(
                "{} (flow {}{kinds}{offsets})",
                model.mode(),
                model.flow().name()
            );
            (
                desc,
                model.mode().to_string(),
                model.flow().name().to_string(),
                ffm,
                logit_bias,
            )
        }
        ServedModel::Segmentation(_) => (
            "segmentation network on both cameras (baseline)".into(),
            "baseline".into(),
            "none".into(),
            None,
            [None, None],
        ),
    };
    let with_flow = matches!(&model, ServedModel::Dual(m) if m.flow() != semshare_service::model::dual::FlowKind::None);
    let mut cameras: [PairedConfusion; 3] = Default::default();
    let mut epe = EndPointError::default();
    let mut ablation = WarpAblation {
        model_flow: with_flow.then(PairedConfusion::default),
        ..WarpAblation::default()
    };
    let mut unsupervised = UnsupervisedRows {
        model_flow: with_flow.then(UnsupervisedLoss::default),
        ..UnsupervisedRows::default()
    };
    let mut warp_plan: Option<WarpPlan> = None;
    let mut times_ms = Vec::with_capacity(stems.len());
    let mut planned: Option<((usize, usize, usize, usize), EvalWorkspace)> = None;
    let started = Instant::now();
    for (i, stem) in stems.iter().enumerate() {
        let sample = load_sample(data, stem, with_flow)?;
        let (w120, h120, w60, h60) = (
            sample.cam120.width,
            sample.cam120.height,
            sample.cam60.width,
            sample.cam60.height,
        );
        let sizes = (w120, h120, w60, h60);
        if planned.as_ref().is_none_or(|(s, _)| *s != sizes) {
            let ws = match &model {
                ServedModel::Segmentation(m) => {
                    EvalWorkspace::Plain(Box::new([m.workspace(h120, w120), m.workspace(h60, w60)]))
                }
                ServedModel::Dual(m) => EvalWorkspace::Dual(Box::new(
                    m.workspace(rig, (w120 as u32, h120 as u32), (w60 as u32, h60 as u32))
                        .map_err(|err| anyhow::anyhow!("{err}"))?,
                )),
            };
            planned = Some((sizes, ws));
            warp_plan = None;
        }
        let ws = &mut planned.as_mut().expect("planned above").1;
        let mut pred120 = vec![0u8; w120 * h120];
        let mut pred60 = vec![0u8; w60 * h60];
        let view120: Rgb8Image<'_> = sample.cam120.view()?;
        let view60: Rgb8Image<'_> = sample.cam60.view()?;
        let start = Instant::now();
        pool.install(|| -> Result<()> {
            match (&model, &mut *ws) {
                (ServedModel::Segmentation(m), EvalWorkspace::Plain(pair)) => {
                    let [a, b] = &mut **pair;
                    m.segment(isa, view120, a, &mut pred120, w120)?;
                    m.segment(isa, view60, b, &mut pred60, w60)?;
                }
                (ServedModel::Dual(m), EvalWorkspace::Dual(dw)) => {
                    m.forward(isa, view120, view60, dw);
                    m.write_labels(isa, &dw.join, &mut pred120, w120, &mut pred60, w60);
                }
                _ => unreachable!("the workspace is planned for its model"),
            }
            Ok(())
        })?;
        times_ms.push(start.elapsed().as_secs_f64() * 1e3);
        let mut pair = [
            Confusion::default(),
            Confusion::default(),
            Confusion::default(),
        ];
        pair[0].add(&sample.labels60, &pred60, None);
        pair[1].add(&sample.labels120, &pred120, None);
        if let Some(overlap) = &sample.overlap120 {
            pair[2].add(&sample.labels120, &pred120, Some(overlap));
        }
        for (camera, pair) in cameras.iter_mut().zip(pair) {
            camera.push(pair);
        }
        if let (Some(exact), EvalWorkspace::Dual(dw)) = (&sample.flow, &*ws)
            && let Some(field) = dw.flow()
        {
            let mut estimate = vec![0.0f32; 2 * w60 * h60];
            field.to_full_resolution((w60 as u32, h60 as u32), &mut estimate);
            epe.add(&estimate, &exact.uv, &exact.visible);
        }
        if let Some(exact) = &sample.flow {
            if warp_plan.is_none() {
                warp_plan = Some(WarpPlan::new(
                    rig,
                    (w120 as u32, h120 as u32),
                    (w60 as u32, h60 as u32),
                    classes,
                )?);
            }
            let plan = warp_plan.as_mut().expect("planned above");
            let (logits, shape) = match &*ws {
                EvalWorkspace::Plain(pair) => pair[0].logits(),
                EvalWorkspace::Dual(dw) => dw.seg_logits120(),
            };
            let model_flow = match &*ws {
                EvalWorkspace::Dual(dw) => dw.flow(),
                EvalWorkspace::Plain(_) => None,
            };
            one_hot(&sample.labels120, classes, &mut plan.one_hot);
            plan.set_exact_flow(&exact.uv);
            let exact_flow = FlowField {
                data: &plan.exact,
                height: h60,
                width: w60,
            };
            let net = (logits, shape);
            let truth = (&plan.one_hot[..], Shape::new(h120, w120, classes));
            let inside = Some(exact.inside120.as_slice());
            let rows = [
                (&mut ablation.homography, net, None),
                (&mut ablation.exact_flow, net, Some(exact_flow)),
                (&mut ablation.truth_homography, truth, None),
                (&mut ablation.truth_exact_flow, truth, Some(exact_flow)),
            ];
            let model_row = match (&mut ablation.model_flow, model_flow) {
                (Some(conf), Some(field)) => Some((conf, net, Some(field))),
                _ => None,
            };
            for (conf, (source, source_shape), flow) in rows.into_iter().chain(model_row) {
                warp_labels(
                    &plan.stage_one,
                    flow,
                    source,
                    source_shape,
                    &mut plan.map,
                    &mut plan.warped,
                    &mut plan.labels,
                );
                let mut pair = Confusion::default();
                pair.add(&sample.labels60, &plan.labels, inside);
                conf.push(pair);
            }
            let mut own = Confusion::default();
            own.add(&sample.labels60, &pred60, inside);
            ablation.own.push(own);
            for (dst, &v) in plan.img120.iter_mut().zip(&sample.cam120.data) {
                *dst = f32::from(v) / 255.0;
            }
            for (dst, &v) in plan.img60.iter_mut().zip(&sample.cam60.data) {
                *dst = f32::from(v) / 255.0;
            }
            if let Some(field) = model_flow {
                field.to_full_resolution((w60 as u32, h60 as u32), &mut plan.model_flow_full);
            }
            let model_full = FlowField {
                data: &plan.model_flow_full,
                height: h60,
                width: w60,
            };
            let rows = [
                (&mut unsupervised.homography, None),
                (&mut unsupervised.exact_flow, Some(exact_flow)),
            ];
            let model_row = unsupervised
                .model_flow
                .as_mut()
                .map(|loss| (loss, Some(model_full)));
            for (loss, flow) in rows.into_iter().chain(model_row) {
                map_60_to_120(&plan.stage_one, flow, (h120, w120), &mut plan.map_full);
                warp_features(
                    &plan.img120,
                    Shape::new(h120, w120, 3),
                    &plan.map_full,
                    &mut plan.warped_rgb,
                );
                loss.add(
                    &plan.img60,
                    &plan.warped_rgb,
                    &plan.map_full.valid,
                    flow.map(|f| f.data),
                    (w60, h60),
                );
            }
        }
        let elapsed = started.elapsed().as_secs_f64();
        let left = elapsed / (i + 1) as f64 * (stems.len() - i - 1) as f64;
        eprint!(
            "\r[{}/{}] {}  {:.0} ms/pair  {:.0} s left   ",
            i + 1,
            stems.len(),
            sample.stem,
            times_ms[times_ms.len() - 1],
            left
        );
    }
    eprintln!();
    times_ms.sort_by(f64::total_cmp);
    let median_ms = times_ms[times_ms.len() / 2];
    Ok(ModelEval {
        weights: weights.to_owned(),
        description,
        mode,
        flow,
        ffm,
        logit_bias,
        params,
        pairs: stems.len(),
        cameras,
        delta_ci95: [None; 3],
        epe,
        ablation,
        unsupervised,
        median_ms,
    })
}

/// The paper's Table II: a row per camera of each model (per-class IoU, mIoU, pixel accuracy,
/// parameters, FPS); `named`: with a first column naming the model.
fn table_ii(results: &[ModelEval], named: bool) -> String {
    let mut md = String::from(if named {
        "| model | camera |"
    } else {
        "| camera |"
    });
    for c in class_names() {
        md.push_str(&format!(" {c} |"));
    }
    md.push_str(" mIoU | pixel acc. | params | FPS |\n|---|");
    if named {
        md.push_str("---|");
    }
    md.push_str(&"---:|".repeat(CLASSES.len() + 4));
    md.push('\n');
    for r in results {
        for (name, camera) in CAMERAS.iter().zip(&r.cameras) {
            let c = &camera.total;
            if c.pixels() == 0 {
                continue;
            }
            if named {
                md.push_str(&format!("| {} ", r.name()));
            }
            md.push_str(&format!("| {name} |"));
            for iou in c.iou() {
                md.push_str(&format!(" {} |", fmt_pct(iou)));
            }
            md.push_str(&format!(
                " {} | {} | {:.2}M | {:.1} |\n",
                fmt_miou(c.miou(), camera.ci95),
                fmt_pct(c.pixel_accuracy()),
                r.params as f64 / 1e6,
                r.fps()
            ));
        }
    }
    md
}

/// One model's tables: Table II's rows (per camera), the flow error, the warping ablation;
/// `note` (what the brackets are) under Table II.
fn markdown(r: &ModelEval, data: &Path, threads: u16, note: Option<&str>) -> String {
    let mut md = String::new();
    md.push_str(&format!(
        "`{}`: {}; {} pairs of `{}`\n\n",
        r.weights.display(),
        r.description,
        r.pairs,
        data.display()
    ));
    md.push_str(&table_ii(std::slice::from_ref(r), false));
    if let Some(note) = note.filter(|note| !note.is_empty()) {
        md.push_str(&format!("\n{note}"));
    }
    md.push_str(&format!(
        "\nPair time: median {:.1} ms on {threads} engine thread(s), all stages in sequence.\n",
        r.median_ms
    ));
    if let Some((model_epe, stage_one_epe)) = r.epe.means() {
        md.push_str(&format!(
            "Flow end-point error (CAM-60 pixels visible in CAM-120): {model_epe:.3} px; stage I alone (zero flow): {stage_one_epe:.3} px, over {} pixels.\n",
            r.epe.pixels()
        ));
    }
    let ablation = &r.ablation;
    if ablation.own.total.pixels() > 0 {
        md.push_str(&format!(
            "\nCAM-60 from CAM-120's segmentation alone, warped into CAM-60's view without fusion (the paper's Table V), over the {} CAM-60 pixels inside CAM-120:\n\n| CAM-60 labels |",
            ablation.own.total.pixels()
        ));
        for c in class_names() {
            md.push_str(&format!(" {c} |"));
        }
        md.push_str(" mIoU | pixel acc. |\n|---|");
        md.push_str(&"---:|".repeat(CLASSES.len() + 2));
        md.push('\n');
        md.push_str(&iou_row(
            "CAM-120 warped by H (stage I)",
            &ablation.homography,
        ));
        if let Some(conf) = &ablation.model_flow {
            md.push_str(&iou_row("CAM-120 warped by H + the model's flow", conf));
        }
        md.push_str(&iou_row(
            "CAM-120 warped by H + the exact flow",
            &ablation.exact_flow,
        ));
        md.push_str(&iou_row("the model's CAM-60 output", &ablation.own));
        md.push_str(&iou_row(
            "CAM-120 ground truth warped by H",
            &ablation.truth_homography,
        ));
        md.push_str(&iou_row(
            "CAM-120 ground truth warped by H + the exact flow",
            &ablation.truth_exact_flow,
        ));
    }
    let unsupervised = &r.unsupervised;
    if unsupervised.homography.pixels() > 0 {
        md.push_str("\nUnsupervised losses of the flow (the paper's Table III): CAM-120 warped into CAM-60 by H⁻¹(p + f(p)) against CAM-60 (L1 in 8-bit levels, (1 − SSIM) / 2 on 3×3 windows), and the edge-aware smoothness of f / 20:\n\n| flow | L1 | SSIM | smooth |\n|---|---:|---:|---:|\n");
        let rows = [
            ("zero (H alone, stage I)", Some(&unsupervised.homography)),
            ("the model's", unsupervised.model_flow.as_ref()),
            ("the exact flow", Some(&unsupervised.exact_flow)),
        ];
        for (name, loss) in rows {
            if let Some((l1, ssim, smooth)) = loss.and_then(UnsupervisedLoss::means) {
                md.push_str(&format!("| {name} | {l1:.2} | {ssim:.4} | {smooth:.4} |\n"));
            }
        }
    }
    md.push('\n');
    md
}

/// Several models side by side, the first one the reference: the paper's Table II (per class,
/// camera by camera), a summary with the differences to the first model (Tables II and VI: the
/// modes and the FFM types; `note`, what the brackets are, under it) and the flow error of the
/// models with a flow network (Table III).
fn comparison(results: &[ModelEval], note: &str) -> String {
    let first = &results[0];
    let mut md = format!(
        "## {} models, `{}` the reference\n\n",
        results.len(),
        first.name()
    );
    md.push_str(&table_ii(results, true));
    md.push_str(&format!(
        "\n| model | mode | flow | FFM 60 / 120 | CAM-60 mIoU | Δ vs `{0}` | CAM-120 mIoU | Δ vs `{0}` | 120-OL mIoU | Δ vs `{0}` | params | FPS |\n|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|\n",
        first.name()
    ));
    for (k, r) in results.iter().enumerate() {
        md.push_str(&format!(
            "| {} | {} | {} | {} |",
            r.name(),
            r.mode,
            r.flow,
            r.ffm.as_deref().unwrap_or("—"),
        ));
        for camera in 0..CAMERAS.len() {
            // The reference's difference to itself is 0 by definition: no interval.
            let delta_ci95 = if k == 0 { None } else { r.delta_ci95[camera] };
            md.push_str(&format!(
                " {} | {} |",
                fmt_miou(r.miou(camera), r.cameras[camera].ci95),
                fmt_delta(r.delta(first, camera), delta_ci95),
            ));
        }
        md.push_str(&format!(
            " {:.2}M | {:.1} |\n",
            r.params as f64 / 1e6,
            r.fps()
        ));
    }
    if !note.is_empty() {
        md.push_str(&format!("\n{note}"));
    }
    let flows: Vec<&ModelEval> = results.iter().filter(|r| r.epe.pixels() > 0).collect();
    if !flows.is_empty() {
        md.push_str("\nThe flow networks (the paper's Table III): the end-point error against the exact flow over the CAM-60 pixels visible in CAM-120, the unsupervised losses of the model's flow (L1 in 8-bit levels, SSIM, smooth; zero flow's in brackets), and CAM-60 labelled by CAM-120's logits warped with H + the model's flow:\n\n| model | flow | AEPE (px) | stage I alone (px) | L1 | SSIM | smooth | CAM-60 by warping, mIoU |\n|---|---|---:|---:|---:|---:|---:|---:|\n");
        for r in flows {
            let (model_epe, stage_one_epe) = r.epe.means().expect("pixels > 0");
            let own = r
                .unsupervised
                .model_flow
                .as_ref()
                .and_then(UnsupervisedLoss::means);
            let zero = r.unsupervised.homography.means();
            let cell = |pick: fn((f64, f64, f64)) -> f64, digits: usize| match (own, zero) {
                (Some(o), Some(z)) => format!("{:.*} ({:.*})", digits, pick(o), digits, pick(z)),
                _ => "—".into(),
            };
            md.push_str(&format!(
                "| {} | {} | {model_epe:.3} | {stage_one_epe:.3} | {} | {} | {} | {} |\n",
                r.name(),
                r.flow,
                cell(|v| v.0, 2),
                cell(|v| v.1, 4),
                cell(|v| v.2, 4),
                r.ablation
                    .model_flow
                    .as_ref()
                    .map_or_else(|| "—".into(), |c| fmt_miou(c.total.miou(), c.ci95))
            ));
        }
    }
    md.push('\n');
    md
}

/// An interval as a JSON pair `[lo, hi]` (`null` without one).
fn ci95_json(ci95: Option<(f64, f64)>) -> serde_json::Value {
    serde_json::json!(ci95.map(|(lo, hi)| [lo, hi]))
}

/// `r`'s mIoU minus `first`'s per camera, with its paired 95 % interval:
/// `{camera: {delta, ci95}}`.
fn delta_json(r: &ModelEval, first: &ModelEval) -> serde_json::Value {
    let cameras: serde_json::Map<String, serde_json::Value> = CAMERAS
        .iter()
        .enumerate()
        .map(|(c, name)| {
            let delta = serde_json::json!({
                "delta": r.delta(first, c),
                "ci95": ci95_json(r.delta_ci95[c]),
            });
            ((*name).to_owned(), delta)
        })
        .collect();
    serde_json::Value::Object(cameras)
}

/// One model's figures as a JSON object.
fn json(r: &ModelEval, bootstrap: &Bootstrap) -> serde_json::Value {
    let cameras: serde_json::Map<String, serde_json::Value> = CAMERAS
        .iter()
        .zip(&r.cameras)
        .map(|(name, c)| ((*name).to_owned(), paired_json(c)))
        .collect();
    let (model_epe, stage_one_epe) = r.epe.means().unzip();
    let ablation = &r.ablation;
    let warp = (ablation.own.total.pixels() > 0).then(|| {
        serde_json::json!({
            "homography": paired_json(&ablation.homography),
            "model_flow": ablation.model_flow.as_ref().map(paired_json),
            "exact_flow": paired_json(&ablation.exact_flow),
            "model": paired_json(&ablation.own),
            "truth_homography": paired_json(&ablation.truth_homography),
            "truth_exact_flow": paired_json(&ablation.truth_exact_flow),
        })
    });
    let unsupervised_json = |loss: Option<&UnsupervisedLoss>| {
        loss.and_then(UnsupervisedLoss::means)
            .map(|(l1, ssim, smooth)| serde_json::json!({"l1": l1, "ssim": ssim, "smooth": smooth}))
    };
    let unsupervised = &r.unsupervised;
    serde_json::json!({
        "weights": r.weights.display().to_string(),
        "mode": r.mode,
        "flow": r.flow,
        "ffm": r.ffm,
        "logit_bias": {"60": r.logit_bias[0], "120": r.logit_bias[1]},
        "pairs": r.pairs,
        "bootstrap": {"resamples": bootstrap.resamples(), "seed": bootstrap.seed()},
        "classes": class_names(),
        "cameras": cameras,
        "params": r.params,
        "pair_ms_median": r.median_ms,
        "fps": r.fps(),
        "flow_epe": model_epe,
        "stage_one_epe": stage_one_epe,
        "flow_pixels": r.epe.pixels(),
        "warp_ablation": warp,
        "unsupervised": {
            "homography": unsupervised_json(Some(&unsupervised.homography)),
            "model_flow": unsupervised_json(unsupervised.model_flow.as_ref()),
            "exact_flow": unsupervised_json(Some(&unsupervised.exact_flow)),
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_miou_and_a_difference_carry_their_interval_in_brackets() {
        assert_eq!(
            fmt_miou(Some(0.526), Some((0.501, 0.55))),
            "52.6 [50.1, 55.0]"
        );
        assert_eq!(fmt_miou(Some(0.526), None), "52.6");
        assert_eq!(fmt_miou(None, Some((0.1, 0.2))), "—");
        assert_eq!(
            fmt_delta(Some(0.041), Some((0.029, 0.053))),
            "+4.1 [+2.9, +5.3]"
        );
        assert_eq!(
            fmt_delta(Some(-0.021), Some((-0.04, 0.003))),
            "-2.1 [-4.0, +0.3]"
        );
        assert_eq!(fmt_delta(Some(0.0), None), "+0.0");
        assert_eq!(fmt_delta(None, Some((0.0, 0.0))), "—");
        let note = bootstrap_note(&Bootstrap::default(), 30, true);
        assert!(
            note.contains("95 % bootstrap interval over the 30 pairs (1000 resamples")
                && note.contains("Δ intervals paired"),
            "{note}"
        );
        assert!(!bootstrap_note(&Bootstrap::default(), 30, false).contains("Δ"));
        assert_eq!(bootstrap_note(&Bootstrap::new(0, 1), 30, true), "");
    }

    #[test]
    fn an_unknown_exact_flow_warps_like_the_homography_and_a_known_one_moves_labels() {
        let rig = ServeConfig::load(None, &ConfigOverrides::default())
            .unwrap()
            .geometry;
        let (size120, size60) = ((64u32, 40u32), (48u32, 30u32));
        let mut plan = WarpPlan::new(&rig, size120, size60, 3).unwrap();
        let shape = Shape::new(40, 64, 3);
        // Stripes of classes 0, 1, 2 along x, 8 CAM-120 pixels wide.
        let labels120: Vec<u8> = (0..40 * 64).map(|k| ((k % 64) / 8 % 3) as u8).collect();
        let mut logits = vec![0.0f32; shape.len()];
        one_hot(&labels120, 3, &mut logits);
        // The labels warped by H alone (`None`) or along the exact flow `uv`, as the eval loop does.
        let mut warp = |uv: Option<&[f32]>| {
            if let Some(uv) = uv {
                plan.set_exact_flow(uv);
            }
            let flow = uv.map(|_| FlowField {
                data: &plan.exact,
                height: 30,
                width: 48,
            });
            warp_labels(
                &plan.stage_one,
                flow,
                &logits,
                shape,
                &mut plan.map,
                &mut plan.warped,
                &mut plan.labels,
            );
            plan.labels.clone()
        };
        let homography = warp(None);
        let unknown = vec![1e10f32; 2 * 48 * 30];
        assert_eq!(warp(Some(&unknown)), homography);
        // A flow of +40 px in x samples CAM-120 further right: the labels change.
        let shifted: Vec<f32> = (0..48 * 30).flat_map(|_| [40.0f32, 0.0]).collect();
        assert_ne!(warp(Some(&shifted)), homography);
    }
}
