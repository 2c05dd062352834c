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

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use semshare_service::config::{ConfigOverrides, ServeConfig};
use semshare_service::engine::tensor::Shape;
use semshare_service::engine::weights::WeightFile;
use semshare_service::engine::{Isa, Rgb8Image};
use semshare_service::flo::read_flo;
use semshare_service::image::{RgbImage, read_gray_png, read_rgb_png};
use semshare_service::model::ServedModel;
use semshare_service::model::dual::DualWorkspace;
use semshare_service::model::lraspp::SegmentationWorkspace;
use semshare_service::model::rig::{RigGeometry, StageOneHomography};
use semshare_service::model::sharing::{Correspondence, FlowField, map_60_to_120, warp_features};

/// The classes of the synthetic rig's labels, in index order.
pub const CLASSES: [&str; 6] = ["background", "road", "person", "car", "barrier", "cycle"];

/// Middlebury's "unknown flow": components above this.
const UNKNOWN_FLOW: f32 = 1e9;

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
}

/// A confusion matrix over [`CLASSES`]: `counts[truth][prediction]`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Confusion {
    counts: [[u64; CLASSES.len()]; CLASSES.len()],
}

impl Confusion {
    /// Adds the pixels where `include` is true (all of them without a mask).
    pub fn add(&mut self, truth: &[u8], prediction: &[u8], include: Option<&[bool]>) {
        assert_eq!(truth.len(), prediction.len());
        for (k, (&t, &p)) in truth.iter().zip(prediction).enumerate() {
            if include.is_none_or(|mask| mask[k]) {
                self.counts[usize::from(t)][usize::from(p)] += 1;
            }
        }
    }

    /// IoU per class, `None` for a class absent from both truth and prediction.
    pub fn iou(&self) -> [Option<f64>; CLASSES.len()] {
        std::array::from_fn(|c| {
            let tp = self.counts[c][c];
            let fn_: u64 = self.counts[c].iter().sum::<u64>() - tp;
            let fp: u64 = self.counts.iter().map(|row| row[c]).sum::<u64>() - tp;
            let union = tp + fp + fn_;
            (union > 0).then(|| tp as f64 / union as f64)
        })
    }

    /// Mean IoU over the classes that have one.
    pub fn miou(&self) -> Option<f64> {
        let ious: Vec<f64> = self.iou().into_iter().flatten().collect();
        (!ious.is_empty()).then(|| ious.iter().sum::<f64>() / ious.len() as f64)
    }

    /// Fraction of correctly labelled pixels.
    pub fn pixel_accuracy(&self) -> Option<f64> {
        let total: u64 = self.counts.iter().flatten().sum();
        let correct: u64 = (0..CLASSES.len()).map(|c| self.counts[c][c]).sum();
        (total > 0).then(|| correct as f64 / total as f64)
    }

    /// Pixels counted.
    pub fn pixels(&self) -> u64 {
        self.counts.iter().flatten().sum()
    }
}

/// Sums of the end-point error over the pixels with a known, visible ground truth.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EndPointError {
    model: f64,
    stage_one: f64,
    pixels: u64,
}

impl EndPointError {
    /// Adds one pair: `estimate` and `truth` are `(u, v)` per pixel, `visible` the pixels whose
    /// point CAM-120 sees.
    pub fn add(&mut self, estimate: &[f32], truth: &[f32], visible: &[bool]) {
        for (k, &seen) in visible.iter().enumerate() {
            let (gu, gv) = (truth[2 * k], truth[2 * k + 1]);
            if !seen || gu.abs() > UNKNOWN_FLOW || gv.abs() > UNKNOWN_FLOW {
                continue;
            }
            let (du, dv) = (estimate[2 * k] - gu, estimate[2 * k + 1] - gv);
            self.model += f64::from(du.hypot(dv));
            self.stage_one += f64::from(gu.hypot(gv));
            self.pixels += 1;
        }
    }

    /// Mean EPE of the model and of a zero flow (stage I alone).
    pub fn means(&self) -> Option<(f64, f64)> {
        (self.pixels > 0).then(|| {
            (
                self.model / self.pixels as f64,
                self.stage_one / self.pixels as f64,
            )
        })
    }
}

/// The unsupervised losses of a flow, the paper's Table III (and `train/semshare_train/flow_train.py`'s
/// `unsupervised_loss` terms, unweighted): CAM-120 sampled at `m(p) = H⁻¹(p + f(p))` for every
/// CAM-60 pixel `p` (bilinear, the sharing module's map at full resolution) against CAM-60, over
/// the pixels where `m(p)` lies inside CAM-120, images in `[0, 1]`:
/// - L1: the mean absolute difference per pixel and channel, reported in 8-bit levels (× 255);
/// - SSIM: the mean of `(1 − SSIM) / 2` on 3×3 windows (zero padding, as `avg_pool2d`), clamped
///   to `[0, 1]`, per pixel and channel;
/// - smooth: the first-order edge-aware smoothness of `f / 20` over the whole image,
///   `mean |∂x f| e^(−10 |∂x I|) + mean |∂y f| e^(−10 |∂y I|)` (`|∂I|`: the mean over the channels
///   of CAM-60's gradient).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct UnsupervisedLoss {
    l1: f64,
    ssim: f64,
    pixels: u64,
    smooth: [f64; 2],
    smooth_terms: [u64; 2],
}

impl UnsupervisedLoss {
    /// Adds one pair: `img60` and `warped` NHWC `h × w × 3`, `inside` per pixel, `flow` the
    /// `(u, v)` per pixel at full resolution (`None`: the zero flow of stage I).
    pub fn add(
        &mut self,
        img60: &[f32],
        warped: &[f32],
        inside: &[bool],
        flow: Option<&[f32]>,
        (w, h): (usize, usize),
    ) {
        for (k, _) in inside.iter().enumerate().filter(|(_, inside)| **inside) {
            for c in 0..3 {
                let i = 3 * k + c;
                self.l1 += f64::from((warped[i] - img60[i]).abs());
                self.ssim += dssim_at(warped, img60, (w, h), (k % w, k / w), c);
            }
            self.pixels += 1;
        }
        let terms = [2 * h * (w - 1), 2 * (h - 1) * w];
        for (count, n) in self.smooth_terms.iter_mut().zip(terms) {
            *count += n as u64;
        }
        let Some(flow) = flow else {
            return; // the zero flow is perfectly smooth
        };
        let grad = |a: usize, b: usize| {
            (0..3)
                .map(|c| (img60[3 * a + c] - img60[3 * b + c]).abs())
                .sum::<f32>()
                / 3.0
        };
        for (axis, (dx, dy)) in [(1usize, 0usize), (0, 1)].into_iter().enumerate() {
            for y in 0..h - dy {
                for x in 0..w - dx {
                    let (a, b) = (y * w + x, (y + dy) * w + x + dx);
                    let weight = f64::from((-10.0 * grad(b, a)).exp());
                    for c in 0..2 {
                        let df = (flow[2 * b + c] - flow[2 * a + c]).abs() / 20.0;
                        self.smooth[axis] += f64::from(df) * weight;
                    }
                }
            }
        }
    }

    /// (L1 in 8-bit levels, SSIM, smooth).
    pub fn means(&self) -> Option<(f64, f64, f64)> {
        (self.pixels > 0).then(|| {
            let n = 3.0 * self.pixels as f64;
            let smooth = (0..2)
                .map(|a| self.smooth[a] / self.smooth_terms[a].max(1) as f64)
                .sum();
            (255.0 * self.l1 / n, self.ssim / n, smooth)
        })
    }
}

/// `(1 − SSIM(a, b)) / 2` at pixel `(x, y)`, channel `c` of two NHWC `h × w × 3` images, on the
/// 3×3 window with zero padding (the divisor always 9), clamped to `[0, 1]`; in f64 (`E[a²] −
/// E[a]²` of a flat window cancels to noise in f32, and `C2` is only 9e-4).
fn dssim_at(a: &[f32], b: &[f32], (w, h): (usize, usize), (x, y): (usize, usize), c: usize) -> f64 {
    const C1: f64 = 0.01 * 0.01;
    const C2: f64 = 0.03 * 0.03;
    let mut m = [0.0f64; 5];
    for yy in y.saturating_sub(1)..(y + 2).min(h) {
        for xx in x.saturating_sub(1)..(x + 2).min(w) {
            let i = 3 * (yy * w + xx) + c;
            let (a, b) = (f64::from(a[i]), f64::from(b[i]));
            for (acc, v) in m.iter_mut().zip([a, b, a * a, b * b, a * b]) {
                *acc += v;
            }
        }
    }
    let [mu_a, mu_b, aa, bb, ab] = m.map(|v| v / 9.0);
    let (var_a, var_b, cov) = (aa - mu_a * mu_a, bb - mu_b * mu_b, ab - mu_a * mu_b);
    let ssim = ((2.0 * mu_a * mu_b + C1) * (2.0 * cov + C2))
        / ((mu_a * mu_a + mu_b * mu_b + C1) * (var_a + var_b + C2));
    ((1.0 - ssim) / 2.0).clamp(0.0, 1.0)
}

/// The unsupervised losses of stage I, of the model's flow (models with a flow network) and of
/// the exact flow.
#[derive(Debug, Default)]
struct UnsupervisedRows {
    homography: UnsupervisedLoss,
    model_flow: Option<UnsupervisedLoss>,
    exact_flow: UnsupervisedLoss,
}

/// The rows of the warping ablation (see the module doc), each a confusion over the CAM-60
/// pixels inside CAM-120.
#[derive(Debug, Default)]
struct WarpAblation {
    homography: Confusion,
    model_flow: Option<Confusion>,
    exact_flow: Confusion,
    own: Confusion,
    /// CAM-120's ground-truth labels (one-hot) warped by H and by H + the exact flow: how much
    /// the geometry alone loses, whatever the network.
    truth_homography: Confusion,
    truth_exact_flow: Confusion,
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

/// CAM-60's labels from CAM-120's `logits` (NHWC over CAM-120) warped along
/// `m(p) = H⁻¹(p + f(p))`, into `labels` (class 0 where the map leaves CAM-120); `map` and
/// `warped` are the plan's scratch.
fn warp_labels(
    stage_one: &StageOneHomography,
    flow: Option<FlowField<'_>>,
    logits: &[f32],
    shape: Shape,
    map: &mut Correspondence,
    warped: &mut [f32],
    labels: &mut [u8],
) {
    map_60_to_120(stage_one, flow, (shape.h, shape.w), map);
    warp_features(logits, shape, map, warped);
    argmax_labels(warped, shape.c, labels);
}

/// `labels` as a one-hot NHWC map of `classes` channels.
fn one_hot(labels: &[u8], classes: usize, out: &mut [f32]) {
    out.fill(0.0);
    for (pixel, &label) in out.chunks_exact_mut(classes).zip(labels) {
        pixel[usize::from(label)] = 1.0;
    }
}

/// Arg-max over the channels of an NHWC map of `classes` channels (the first of equal maxima).
fn argmax_labels(logits: &[f32], classes: usize, out: &mut [u8]) {
    for (label, pixel) in out.iter_mut().zip(logits.chunks_exact(classes)) {
        let mut best = 0;
        for (c, &v) in pixel.iter().enumerate() {
            if v > pixel[best] {
                best = c;
            }
        }
        *label = best as u8;
    }
}

/// A markdown table row per confusion: per-class IoU, mIoU, pixel accuracy.
fn iou_row(name: &str, c: &Confusion) -> String {
    let mut row = format!("| {name} |");
    for iou in c.iou() {
        row.push_str(&format!(" {} |", fmt_pct(iou)));
    }
    row.push_str(&format!(
        " {} | {} |\n",
        fmt_pct(c.miou()),
        fmt_pct(c.pixel_accuracy())
    ));
    row
}

/// A confusion's figures as a JSON object.
fn iou_json(c: &Confusion) -> String {
    let ious: Vec<String> = c.iou().into_iter().map(json_num).collect();
    format!(
        "{{\"iou\": [{}], \"miou\": {}, \"pixel_accuracy\": {}, \"pixels\": {}}}",
        ious.join(", "),
        json_num(c.miou()),
        json_num(c.pixel_accuracy()),
        c.pixels()
    )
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

fn json_num(v: Option<f64>) -> String {
    v.map_or_else(|| "null".into(), |v| format!("{v:.6}"))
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
    params: u64,
    pairs: usize,
    /// CAM-60, CAM-120, 120-OL.
    cameras: [Confusion; 3],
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
        self.cameras[camera].miou()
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
    let mut md = String::new();
    for r in &results {
        md.push_str(&markdown(r, &args.data, args.threads));
    }
    if results.len() > 1 {
        md.push_str(&comparison(&results));
    }
    print!("{md}");
    if let Some(path) = &args.markdown {
        std::fs::write(path, &md).with_context(|| format!("cannot write {}", path.display()))?;
    }
    if let Some(path) = &args.json {
        let json = match &results[..] {
            [one] => json(one),
            many => format!(
                "{{\"pairs\": {}, \"models\": [{}]}}",
                stems.len(),
                many.iter().map(json).collect::<Vec<_>>().join(", ")
            ),
        };
        std::fs::write(path, json + "\n")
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
    let (description, mode, flow, ffm) = match &model {
        ServedModel::Dual(model) => {
            let ffm = model.ffm_kinds().map(|(a, b)| format!("{a} / {b}"));
            let kinds = ffm
                .as_ref()
                .map(|k| format!(", FFM {k}"))
                .unwrap_or_default();
            let desc = format!("{} (flow {}{kinds})", model.mode(), model.flow().name());
            (
                desc,
                model.mode().to_string(),
                model.flow().name().to_string(),
                ffm,
            )
        }
        ServedModel::Segmentation(_) => (
            "segmentation network on both cameras (baseline)".into(),
            "baseline".into(),
            "none".into(),
            None,
        ),
    };
    let with_flow = matches!(&model, ServedModel::Dual(m) if m.flow() != semshare_service::model::dual::FlowKind::None);
    let mut conf = [
        Confusion::default(),
        Confusion::default(),
        Confusion::default(),
    ];
    let mut epe = EndPointError::default();
    let mut ablation = WarpAblation {
        model_flow: with_flow.then(Confusion::default),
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
        conf[0].add(&sample.labels60, &pred60, None);
        conf[1].add(&sample.labels120, &pred120, None);
        if let Some(overlap) = &sample.overlap120 {
            conf[2].add(&sample.labels120, &pred120, Some(overlap));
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
                conf.add(&sample.labels60, &plan.labels, inside);
            }
            ablation.own.add(&sample.labels60, &pred60, inside);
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
        params,
        pairs: stems.len(),
        cameras: conf,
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
    for c in CLASSES {
        md.push_str(&format!(" {c} |"));
    }
    md.push_str(" mIoU | pixel acc. | params | FPS |\n|---|");
    if named {
        md.push_str("---|");
    }
    md.push_str(&"---:|".repeat(CLASSES.len() + 4));
    md.push('\n');
    for r in results {
        for (name, c) in CAMERAS.iter().zip(&r.cameras) {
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
                fmt_pct(c.miou()),
                fmt_pct(c.pixel_accuracy()),
                r.params as f64 / 1e6,
                r.fps()
            ));
        }
    }
    md
}

/// One model's tables: Table II's rows (per camera), the flow error, the warping ablation.
fn markdown(r: &ModelEval, data: &Path, threads: u16) -> String {
    let mut md = String::new();
    md.push_str(&format!(
        "`{}`: {}; {} pairs of `{}`\n\n",
        r.weights.display(),
        r.description,
        r.pairs,
        data.display()
    ));
    md.push_str(&table_ii(std::slice::from_ref(r), false));
    md.push_str(&format!(
        "\nPair time: median {:.1} ms on {threads} engine thread(s), all stages in sequence.\n",
        r.median_ms
    ));
    if let Some((model_epe, stage_one_epe)) = r.epe.means() {
        md.push_str(&format!(
            "Flow end-point error (CAM-60 pixels visible in CAM-120): {model_epe:.3} px; stage I alone (zero flow): {stage_one_epe:.3} px, over {} pixels.\n",
            r.epe.pixels
        ));
    }
    let ablation = &r.ablation;
    if ablation.own.pixels() > 0 {
        md.push_str(&format!(
            "\nCAM-60 from CAM-120's segmentation alone, warped into CAM-60's view without fusion (the paper's Table V), over the {} CAM-60 pixels inside CAM-120:\n\n| CAM-60 labels |",
            ablation.own.pixels()
        ));
        for c in CLASSES {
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
    if unsupervised.homography.pixels > 0 {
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
/// modes and the FFM types) and the flow error of the models with a flow network (Table III).
fn comparison(results: &[ModelEval]) -> String {
    let first = &results[0];
    let mut md = format!(
        "## {} models, `{}` the reference\n\n",
        results.len(),
        first.name()
    );
    md.push_str(&table_ii(results, true));
    let delta = |r: &ModelEval, camera: usize| match (r.miou(camera), first.miou(camera)) {
        (Some(a), Some(b)) => format!("{:+.1}", 100.0 * (a - b)),
        _ => "—".into(),
    };
    md.push_str(&format!(
        "\n| model | mode | flow | FFM 60 / 120 | CAM-60 mIoU | Δ vs `{0}` | 120-OL mIoU | Δ vs `{0}` | params | FPS |\n|---|---|---|---|---:|---:|---:|---:|---:|---:|\n",
        first.name()
    ));
    for r in results {
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {:.2}M | {:.1} |\n",
            r.name(),
            r.mode,
            r.flow,
            r.ffm.as_deref().unwrap_or("—"),
            fmt_pct(r.miou(0)),
            delta(r, 0),
            fmt_pct(r.miou(2)),
            delta(r, 2),
            r.params as f64 / 1e6,
            r.fps()
        ));
    }
    let flows: Vec<&ModelEval> = results.iter().filter(|r| r.epe.pixels > 0).collect();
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
                fmt_pct(r.ablation.model_flow.as_ref().and_then(Confusion::miou))
            ));
        }
    }
    md.push('\n');
    md
}

/// One model's figures as a JSON object.
fn json(r: &ModelEval) -> String {
    let mut cams = BTreeMap::new();
    for (name, c) in CAMERAS.iter().zip(&r.cameras) {
        cams.insert(*name, iou_json(c));
    }
    let cams: Vec<String> = cams.iter().map(|(k, v)| format!("\"{k}\": {v}")).collect();
    let (model_epe, stage_one_epe) = r.epe.means().unzip();
    let ablation = &r.ablation;
    let warp = if ablation.own.pixels() > 0 {
        format!(
            "{{\"homography\": {}, \"model_flow\": {}, \"exact_flow\": {}, \"model\": {}, \"truth_homography\": {}, \"truth_exact_flow\": {}}}",
            iou_json(&ablation.homography),
            ablation
                .model_flow
                .as_ref()
                .map_or_else(|| "null".into(), iou_json),
            iou_json(&ablation.exact_flow),
            iou_json(&ablation.own),
            iou_json(&ablation.truth_homography),
            iou_json(&ablation.truth_exact_flow)
        )
    } else {
        "null".into()
    };
    let unsupervised_json = |loss: Option<&UnsupervisedLoss>| {
        loss.and_then(UnsupervisedLoss::means).map_or_else(
            || "null".into(),
            |(l1, ssim, smooth)| {
                format!("{{\"l1\": {l1:.6}, \"ssim\": {ssim:.6}, \"smooth\": {smooth:.6}}}")
            },
        )
    };
    let unsupervised = &r.unsupervised;
    let unsupervised = format!(
        "{{\"homography\": {}, \"model_flow\": {}, \"exact_flow\": {}}}",
        unsupervised_json(Some(&unsupervised.homography)),
        unsupervised_json(unsupervised.model_flow.as_ref()),
        unsupervised_json(Some(&unsupervised.exact_flow))
    );
    format!(
        "{{\"weights\": {}, \"mode\": \"{}\", \"flow\": \"{}\", \"ffm\": {}, \"pairs\": {}, \"classes\": [{}], \"cameras\": {{{}}}, \"params\": {}, \"pair_ms_median\": {:.3}, \"fps\": {:.3}, \"flow_epe\": {}, \"stage_one_epe\": {}, \"flow_pixels\": {}, \"warp_ablation\": {warp}, \"unsupervised\": {unsupervised}}}",
        json_string(&r.weights.display().to_string()),
        r.mode,
        r.flow,
        r.ffm.as_deref().map_or_else(|| "null".into(), json_string),
        r.pairs,
        CLASSES.map(|c| format!("\"{c}\"")).join(", "),
        cams.join(", "),
        r.params,
        r.median_ms,
        r.fps(),
        json_num(model_epe),
        json_num(stage_one_epe),
        r.epe.pixels
    )
}

/// `s` as a JSON string literal.
fn json_string(s: &str) -> String {
    let mut out = String::with_capacity(s.len() + 2);
    out.push('"');
    for ch in s.chars() {
        match ch {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c if u32::from(c) < 0x20 => out.push_str(&format!("\\u{:04x}", u32::from(c))),
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iou_of_a_known_confusion() {
        let truth = [0u8, 0, 1, 1, 2, 2];
        let pred = [0u8, 1, 1, 1, 2, 0];
        let mut c = Confusion::default();
        c.add(&truth, &pred, None);
        let iou = c.iou();
        // class 0: TP 1, FP 1 (a 2 labelled 0), FN 1 (a 0 labelled 1) → 1/3
        assert!((iou[0].unwrap() - 1.0 / 3.0).abs() < 1e-12);
        // class 1: TP 2, FP 1 → 2/3; class 2: TP 1, FN 1 → 1/2; the others absent.
        assert!((iou[1].unwrap() - 2.0 / 3.0).abs() < 1e-12);
        assert!((iou[2].unwrap() - 0.5).abs() < 1e-12);
        assert!(iou[3..].iter().all(Option::is_none));
        assert!((c.miou().unwrap() - (1.0 / 3.0 + 2.0 / 3.0 + 0.5) / 3.0).abs() < 1e-12);
        assert!((c.pixel_accuracy().unwrap() - 4.0 / 6.0).abs() < 1e-12);
        let mut masked = Confusion::default();
        masked.add(
            &truth,
            &pred,
            Some(&[true, true, false, false, false, false]),
        );
        assert_eq!(masked.pixels(), 2);
        assert_eq!(masked.pixel_accuracy(), Some(0.5));
    }

    #[test]
    fn argmax_takes_the_first_of_equal_maxima() {
        let logits = [0.0f32, 2.0, 2.0, 5.0, -1.0, 0.0, 1.0, 1.0, 1.0];
        let mut labels = [9u8; 3];
        argmax_labels(&logits, 3, &mut labels);
        assert_eq!(labels, [1, 0, 0]);
        let mut map = [7.0f32; 6];
        one_hot(&[2, 0], 3, &mut map);
        assert_eq!(map, [0.0, 0.0, 1.0, 1.0, 0.0, 0.0]);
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

    #[test]
    fn ssim_of_flat_images_is_the_closed_form() {
        let (w, h) = (5, 4);
        let a = vec![0.5f32; w * h * 3];
        let b = vec![0.7f32; w * h * 3];
        let d = |x: usize, y: usize| dssim_at(&a, &b, (w, h), (x, y), 0) as f32;
        // An interior pixel: means 0.5 and 0.7, no variance, no covariance.
        let (c1, c2) = (1e-4f32, 9e-4f32);
        let ssim = ((2.0 * 0.5 * 0.7 + c1) * c2) / ((0.25 + 0.49 + c1) * c2);
        assert!((d(1, 1) - (1.0 - ssim) / 2.0).abs() < 1e-5, "{}", d(1, 1));
        // A corner sees 4 of 9 window pixels (zero padding): means 4/9 of the values, and the
        // padding's zeros make a variance.
        let (ma, mb) = (0.5f32 * 4.0 / 9.0, 0.7f32 * 4.0 / 9.0);
        let (va, vb) = (0.25f32 * 4.0 / 9.0 - ma * ma, 0.49f32 * 4.0 / 9.0 - mb * mb);
        let cov = 0.35f32 * 4.0 / 9.0 - ma * mb;
        let corner =
            ((2.0 * ma * mb + c1) * (2.0 * cov + c2)) / ((ma * ma + mb * mb + c1) * (va + vb + c2));
        assert!(
            (d(0, 0) - (1.0 - corner) / 2.0).abs() < 1e-5,
            "{} vs {}",
            d(0, 0),
            (1.0 - corner) / 2.0
        );
        let pixels = (0..h).flat_map(|y| (0..w).flat_map(move |x| (0..3).map(move |c| (x, y, c))));
        assert!(
            pixels
                .map(|(x, y, c)| dssim_at(&a, &a, (w, h), (x, y), c))
                .all(|v| v.abs() < 1e-6)
        );
    }

    #[test]
    fn unsupervised_losses_of_known_flows() {
        let (w, h) = (4, 3);
        let img: Vec<f32> = (0..w * h * 3).map(|k| (k % 7) as f32 / 7.0).collect();
        let mut off = img.clone();
        off[0] += 0.2; // one channel of pixel 0, 51 levels off
        let mut inside = vec![true; w * h];
        inside[w * h - 1] = false;
        let mut loss = UnsupervisedLoss::default();
        loss.add(&img, &off, &inside, None, (w, h));
        let (l1, _, smooth) = loss.means().unwrap();
        assert!((l1 - 0.2 * 255.0 / (3.0 * 11.0)).abs() < 1e-3, "{l1}");
        assert_eq!(smooth, 0.0);
        // A flow constant in space is perfectly smooth; a jump of 20 px (1 in units of 20)
        // between columns 1 and 2 of a flat image costs 1 per channel on those pairs: the x term
        // is (3 rows · 2 channels · 1) / (3 · 3 · 2) = 1/3, the y term 0.
        let flat = vec![0.5f32; w * h * 3];
        let constant: Vec<f32> = (0..w * h).flat_map(|_| [3.0f32, -1.0]).collect();
        let mut loss = UnsupervisedLoss::default();
        loss.add(&flat, &flat, &inside, Some(&constant), (w, h));
        assert_eq!(loss.means().unwrap(), (0.0, 0.0, 0.0));
        let jump: Vec<f32> = (0..w * h)
            .flat_map(|k| {
                if k % w >= 2 {
                    [20.0f32, 20.0]
                } else {
                    [0.0, 0.0]
                }
            })
            .collect();
        let mut loss = UnsupervisedLoss::default();
        loss.add(&flat, &flat, &inside, Some(&jump), (w, h));
        let smooth = loss.means().unwrap().2;
        assert!((smooth - 1.0 / 3.0).abs() < 1e-9, "{smooth}");
    }

    #[test]
    fn epe_skips_unknown_and_occluded_pixels() {
        let truth = [3.0f32, 4.0, 1e10, 1e10, 0.0, 1.0, 5.0, 0.0];
        let estimate = [0.0f32, 0.0, 0.0, 0.0, 0.0, 0.0, 5.0, 0.0];
        let mut epe = EndPointError::default();
        epe.add(&estimate, &truth, &[true, true, true, false]);
        assert_eq!(epe.pixels, 2);
        let (model, stage_one) = epe.means().unwrap();
        assert!((model - (5.0 + 1.0) / 2.0).abs() < 1e-9);
        assert!((stage_one - (5.0 + 1.0) / 2.0).abs() < 1e-9);
    }
}
