//! The figures `semshared eval` reports, as a library: per-class IoU over a confusion matrix,
//! the flow end-point error, the unsupervised losses of the paper's Table III, and the warp of
//! one camera's logits into the other's view that the warping ablation (Table V) labels by.
//! The command (`src/bin/semshared/eval.rs`) runs the models over an export and writes the
//! tables; everything here is checked on small known cases below. [`Bootstrap`] puts a 95 %
//! interval beside an mIoU and beside the difference of two models' mIoU, by resampling the
//! pairs of the split.

use semshare_proto::CLASSES;

use crate::engine::tensor::Shape;
use crate::model::rig::StageOneHomography;
use crate::model::sharing::{Correspondence, FlowField, map_60_to_120, warp_features};

/// Middlebury's "unknown flow": components above this.
pub const UNKNOWN_FLOW: f32 = 1e9;

/// The class names of the label class table, in index order.
pub fn class_names() -> [&'static str; CLASSES.len()] {
    CLASSES.map(|class| class.name())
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

impl std::ops::AddAssign<&Confusion> for Confusion {
    /// Adds `other`'s counts: the confusion of the pixels of both.
    fn add_assign(&mut self, other: &Confusion) {
        for (row, other_row) in self.counts.iter_mut().zip(&other.counts) {
            for (count, &other_count) in row.iter_mut().zip(other_row) {
                *count += other_count;
            }
        }
    }
}

impl<'a> std::iter::Sum<&'a Confusion> for Confusion {
    fn sum<I: Iterator<Item = &'a Confusion>>(iter: I) -> Confusion {
        let mut sum = Confusion::default();
        for c in iter {
            sum += c;
        }
        sum
    }
}

/// A deterministic bootstrap over the pairs of a split: `resamples` times, `n` pair indices
/// drawn uniformly with replacement from `0..n` (a splitmix64 stream from `seed`; the same seed
/// and `n` give the same resamples, so two models resampled by one `Bootstrap` see the same
/// pairs), the figure computed on each resample, and the 2.5 % and 97.5 % order statistics of
/// those figures (the percentile method, see [`percentile_95`]).
///
/// The interval is an approximate 95 % confidence interval for the figure the same weights
/// would score on the population of scenes the split was drawn from: it says how much the
/// figure depends on which pairs happened to be in the split. It is *not* an interval over
/// training runs (the weights are fixed; another training seed moves the figure too, and that
/// is not in it), and it assumes the pairs are independent draws (pairs that share a scene or
/// a sequence are not, and then it is too narrow). With a handful of pairs it is rough: there
/// are few distinct resamples. An mIoU is not a mean over pairs (the
/// confusion is summed over the pixels of all pairs first), so a resample's figure is the
/// mIoU of the sum of its pairs' confusions, not an average of per-pair mIoUs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Bootstrap {
    resamples: usize,
    seed: u64,
}

impl Default for Bootstrap {
    fn default() -> Bootstrap {
        Bootstrap::new(Bootstrap::RESAMPLES, Bootstrap::SEED)
    }
}

impl Bootstrap {
    /// The default number of resamples.
    pub const RESAMPLES: usize = 1000;
    /// The default seed (any fixed value: the intervals of a run are reproducible).
    pub const SEED: u64 = 0x0017_0004;

    /// `resamples` resamples (0: none, every interval is `None`) from `seed`.
    pub fn new(resamples: usize, seed: u64) -> Bootstrap {
        Bootstrap { resamples, seed }
    }

    /// The number of resamples.
    pub fn resamples(&self) -> usize {
        self.resamples
    }

    /// The seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The resamples of `n` pairs: [`Bootstrap::resamples`] index sets of `n` indices each,
    /// drawn with replacement from `0..n` (none when `n` is 0).
    pub fn indices(&self, n: usize) -> Resamples {
        Resamples {
            rng: SplitMix64(self.seed),
            n,
            left: if n == 0 { 0 } else { self.resamples },
        }
    }

    /// The 95 % interval `(lo, hi)` of the mIoU of the summed confusion of `pairs` (one
    /// confusion per pair of the split, one camera), resampling the pairs. A resample whose
    /// pairs have no pixels (no mIoU) is left out; `None` where no resample has an mIoU (no
    /// pixels at all) or there are no resamples.
    pub fn miou_ci95(&self, pairs: &[Confusion]) -> Option<(f64, f64)> {
        let values = self
            .indices(pairs.len())
            .filter_map(|indices| resampled_sum(pairs, &indices).miou())
            .collect();
        percentile_95(values)
    }

    /// The paired 95 % interval `(lo, hi)` of `miou(model) − miou(reference)`, both summed
    /// over the same pairs (`model[k]` and `reference[k]` the two models' confusions on pair
    /// `k`): each resample draws one set of pairs and takes the difference of the two models'
    /// mIoU on it, so what the pairs share (an easy scene is easy for both) cancels, and the
    /// interval is narrower than one made from the two models' intervals. A resample where
    /// either mIoU is undefined is left out; `None` where none is left.
    ///
    /// # Panics
    /// If the two do not have as many pairs.
    pub fn miou_difference_ci95(
        &self,
        model: &[Confusion],
        reference: &[Confusion],
    ) -> Option<(f64, f64)> {
        assert_eq!(
            model.len(),
            reference.len(),
            "a paired bootstrap needs both models on the same pairs"
        );
        let values = self
            .indices(model.len())
            .filter_map(|indices| {
                let a = resampled_sum(model, &indices).miou()?;
                let b = resampled_sum(reference, &indices).miou()?;
                Some(a - b)
            })
            .collect();
        percentile_95(values)
    }
}

/// The resamples of [`Bootstrap::indices`]: each one `n` indices in `0..n`.
#[derive(Clone, Debug)]
pub struct Resamples {
    rng: SplitMix64,
    n: usize,
    left: usize,
}

impl Iterator for Resamples {
    type Item = Vec<usize>;

    fn next(&mut self) -> Option<Vec<usize>> {
        if self.left == 0 {
            return None;
        }
        self.left -= 1;
        Some((0..self.n).map(|_| self.rng.below(self.n)).collect())
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        (self.left, Some(self.left))
    }
}

impl ExactSizeIterator for Resamples {}

/// Vigna's splitmix64: a 64-bit state, one multiply-xorshift mix per draw.
#[derive(Clone, Debug)]
struct SplitMix64(u64);

impl SplitMix64 {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (`n > 0`) by Lemire's multiply-shift: the high word of `x · n`; its
    /// bias, under `n / 2⁶⁴`, is nothing for the split sizes here.
    fn below(&mut self, n: usize) -> usize {
        ((u128::from(self.next_u64()) * n as u128) >> 64) as usize
    }
}

/// The sum of the confusions of the pairs `indices` (an index drawn twice counts twice).
fn resampled_sum(pairs: &[Confusion], indices: &[usize]) -> Confusion {
    indices.iter().map(|&k| &pairs[k]).sum()
}

/// The percentile interval of `values` (one figure per resample): sorted ascending as
/// `v[0] ≤ … ≤ v[m−1]`, with `k = ⌊0.025 · m⌋`, `(v[k], v[m−1−k])`, the same number of values
/// cut from each end (for 1000 resamples `v[25]` and `v[974]`, 950 values from one to the other,
/// both included; under 40 values `k = 0`, the smallest and the largest). `None` if empty.
pub fn percentile_95(mut values: Vec<f64>) -> Option<(f64, f64)> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    let k = values.len() * 25 / 1000;
    Some((values[k], values[values.len() - 1 - k]))
}

/// Sums of the end-point error over the pixels with a known, visible ground truth.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EndPointError {
    model: f64,
    stage_one: f64,
    pixels: u64,
}

impl EndPointError {
    /// Pixels counted (known and visible ground truth).
    pub fn pixels(&self) -> u64 {
        self.pixels
    }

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
    /// Pixels the photometric terms counted (their map inside CAM-120).
    pub fn pixels(&self) -> u64 {
        self.pixels
    }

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

/// CAM-60's labels from CAM-120's `logits` (NHWC over CAM-120) warped along
/// `m(p) = H⁻¹(p + f(p))`, into `labels` (class 0 where the map leaves CAM-120); `map` and
/// `warped` are the plan's scratch.
pub fn warp_labels(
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
pub fn one_hot(labels: &[u8], classes: usize, out: &mut [f32]) {
    out.fill(0.0);
    for (pixel, &label) in out.chunks_exact_mut(classes).zip(labels) {
        pixel[usize::from(label)] = 1.0;
    }
}

/// Arg-max over the channels of an NHWC map of `classes` channels (the first of equal maxima).
pub fn argmax_labels(logits: &[f32], classes: usize, out: &mut [u8]) {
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

    /// A pair of `pixels` pixels over classes `0..4`: labels from `seed`, a fraction `error`
    /// of them predicted as another class.
    fn synthetic_pair(seed: u64, pixels: usize, error: f64) -> (Vec<u8>, Vec<u8>) {
        let mut rng = SplitMix64(seed);
        let truth: Vec<u8> = (0..pixels).map(|_| rng.below(4) as u8).collect();
        let prediction = truth
            .iter()
            .map(|&t| {
                let uniform = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
                let wrong = uniform < error;
                if wrong {
                    (t + 1 + rng.below(3) as u8) % 4
                } else {
                    t
                }
            })
            .collect();
        (truth, prediction)
    }

    fn confusion(truth: &[u8], prediction: &[u8]) -> Confusion {
        let mut c = Confusion::default();
        c.add(truth, prediction, None);
        c
    }

    /// 30 pairs whose error rates run from 5 % to 45 %.
    fn varied_pairs() -> Vec<(Vec<u8>, Vec<u8>)> {
        (0..30)
            .map(|k| synthetic_pair(100 + k, 200, 0.05 + 0.4 * (k as f64 / 29.0)))
            .collect()
    }

    /// The confusions of [`varied_pairs`].
    fn varied_confusions() -> Vec<Confusion> {
        varied_pairs()
            .iter()
            .map(|(t, p)| confusion(t, p))
            .collect()
    }

    fn total(pairs: &[Confusion]) -> Confusion {
        pairs.iter().sum()
    }

    #[test]
    fn adding_sums_the_counts_of_both() {
        let (truth, pred) = synthetic_pair(1, 50, 0.3);
        let mut both = Confusion::default();
        both.add(&truth[..20], &pred[..20], None);
        both += &confusion(&truth[20..], &pred[20..]);
        assert_eq!(both, confusion(&truth, &pred));
    }

    #[test]
    fn the_resampler_draws_every_index_in_range_uniformly() {
        let n = 37;
        let bootstrap = Bootstrap::new(2000, 9);
        let resamples: Vec<Vec<usize>> = bootstrap.indices(n).collect();
        assert_eq!(resamples.len(), 2000);
        assert!(resamples.iter().all(|r| r.len() == n));
        let all: Vec<usize> = resamples.into_iter().flatten().collect();
        assert!(all.iter().all(|&k| k < n));
        // 74 000 draws of a uniform index in 0..37: mean 18, standard error 10.7 / √74 000 ≈ 0.04.
        let mean = all.iter().sum::<usize>() as f64 / all.len() as f64;
        assert!((mean - (n - 1) as f64 / 2.0).abs() < 0.2, "{mean}");
        // Every index is drawn, none far from 1/37 of the time (2000 ± 44).
        let mut hits = [0usize; 37];
        for &k in &all {
            hits[k] += 1;
        }
        assert!(hits.iter().all(|&h| (1800..2200).contains(&h)), "{hits:?}");
        // One pair: always index 0; no pairs or no resamples: nothing.
        assert!(Bootstrap::new(5, 9).indices(1).all(|r| r == [0]));
        assert_eq!(bootstrap.indices(0).count(), 0);
        assert_eq!(Bootstrap::new(0, 9).indices(5).count(), 0);
    }

    #[test]
    fn the_percentile_interval_cuts_as_many_values_from_each_end() {
        // 1000 values 0..999 shuffled: v[25] and v[974].
        let mut values: Vec<f64> = (0..1000).map(|k| ((k * 379) % 1000) as f64).collect();
        values.reverse();
        assert_eq!(percentile_95(values), Some((25.0, 974.0)));
        assert_eq!(percentile_95(vec![3.0, 1.0, 2.0]), Some((1.0, 3.0)));
        assert_eq!(
            percentile_95((0..80).map(f64::from).collect()),
            Some((2.0, 77.0))
        );
        assert_eq!(percentile_95(Vec::new()), None);
    }

    #[test]
    fn identical_pairs_collapse_the_interval_to_the_point_estimate() {
        let (truth, pred) = synthetic_pair(7, 300, 0.2);
        let pairs = vec![confusion(&truth, &pred); 12];
        let point = total(&pairs).miou().unwrap();
        assert_eq!(Bootstrap::default().miou_ci95(&pairs), Some((point, point)));
    }

    #[test]
    fn varied_pairs_give_an_interval_around_the_estimate_with_width() {
        let pairs = varied_confusions();
        let point = total(&pairs).miou().unwrap();
        let (lo, hi) = Bootstrap::default().miou_ci95(&pairs).unwrap();
        assert!(lo < point && point < hi, "{lo} {point} {hi}");
        // Per-pair accuracy runs from 95 % to 55 %: the mIoU of a resample moves by points,
        // but not by tens of them.
        assert!(hi - lo > 0.01 && hi - lo < 0.2, "{lo} {hi}");
    }

    #[test]
    fn a_model_against_itself_differs_by_exactly_zero() {
        let pairs = varied_confusions();
        let bootstrap = Bootstrap::default();
        assert_eq!(
            bootstrap.miou_difference_ci95(&pairs, &pairs),
            Some((0.0, 0.0))
        );
        // Unpaired, the same figures would spread: the pairing is what cancels them.
        let (lo, hi) = bootstrap.miou_ci95(&pairs).unwrap();
        assert!(hi > lo);
    }

    #[test]
    fn a_model_better_on_every_pair_differs_by_more_than_zero_throughout() {
        let pairs = varied_pairs();
        let reference: Vec<Confusion> = pairs.iter().map(|(t, p)| confusion(t, p)).collect();
        // The same predictions with every other wrong pixel put right: on any set of pairs a
        // class gains true positives over the same union and none loses.
        let better: Vec<Confusion> = pairs
            .iter()
            .map(|(truth, pred)| {
                let mut fixed = pred.clone();
                let wrong = (0..truth.len()).filter(|&k| truth[k] != pred[k]);
                for k in wrong.step_by(2) {
                    fixed[k] = truth[k];
                }
                confusion(truth, &fixed)
            })
            .collect();
        let bootstrap = Bootstrap::default();
        let (lo, hi) = bootstrap.miou_difference_ci95(&better, &reference).unwrap();
        let delta = total(&better).miou().unwrap() - total(&reference).miou().unwrap();
        assert!(0.0 < lo && lo <= delta && delta <= hi, "{lo} {delta} {hi}");
        // Paired, what the two share cancels: the difference varies less than either mIoU.
        let (b_lo, b_hi) = bootstrap.miou_ci95(&reference).unwrap();
        assert!(hi - lo < b_hi - b_lo, "{lo} {hi} against {b_lo} {b_hi}");
        // The other way round, entirely below zero.
        let (lo2, hi2) = bootstrap.miou_difference_ci95(&reference, &better).unwrap();
        assert!(hi2 < 0.0);
        assert!((lo2 + hi).abs() < 1e-12 && (hi2 + lo).abs() < 1e-12);
    }

    #[test]
    fn the_same_seed_gives_the_same_interval() {
        let pairs = varied_confusions();
        let a = Bootstrap::new(500, 42).miou_ci95(&pairs);
        assert_eq!(a, Bootstrap::new(500, 42).miou_ci95(&pairs));
        assert_eq!(
            Bootstrap::new(500, 42).indices(30).collect::<Vec<_>>(),
            Bootstrap::new(500, 42).indices(30).collect::<Vec<_>>()
        );
        assert_ne!(
            Bootstrap::new(500, 42).indices(30).collect::<Vec<_>>(),
            Bootstrap::new(500, 43).indices(30).collect::<Vec<_>>()
        );
    }

    #[test]
    fn no_pixels_or_no_resamples_give_no_interval() {
        let empty = vec![Confusion::default(); 5];
        assert_eq!(Bootstrap::default().miou_ci95(&empty), None);
        assert_eq!(Bootstrap::default().miou_ci95(&[]), None);
        assert_eq!(
            Bootstrap::default().miou_difference_ci95(&empty, &empty),
            None
        );
        let (truth, pred) = synthetic_pair(3, 100, 0.1);
        let one = [confusion(&truth, &pred)];
        assert_eq!(Bootstrap::new(0, 1).miou_ci95(&one), None);
        // A split where only some pairs have pixels (a 120-OL region that most pairs lack):
        // the resamples that drew none of them are left out, the others give the interval.
        let mut sparse = vec![Confusion::default(); 4];
        sparse[2] = one[0].clone();
        let point = one[0].miou().unwrap();
        assert_eq!(
            Bootstrap::default().miou_ci95(&sparse),
            Some((point, point))
        );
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
