//! `semshared eval` on a small `semshare sim export`: its IoUs, pixel accuracies and the 120-OL
//! region equal a confusion count made here from `semshared infer`'s label maps of the same
//! images and the export's own label and occlusion PNGs.

use std::path::{Path, PathBuf};
use std::process::Command;

use semshare_system_tests::{read_gray, scratch, semshare_bin, semshared_bin};

const CLASSES: usize = 6;

fn weights() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../service/tests/fixtures/lraspp/weights.safetensors")
}

fn run(mut command: Command) {
    let output = command.output().unwrap();
    assert!(
        output.status.success(),
        "{command:?} failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
}

/// Two pairs of `semshare sim export` at 320×200 into `out`.
fn sim_export(out: &Path, seed: u32) {
    let mut export = Command::new(semshare_bin());
    export.args([
        "sim", "export", "--pairs", "2", "--size", "320x200", "--seed",
    ]);
    export.arg(seed.to_string()).arg("--out").arg(out);
    run(export);
}

#[derive(Default)]
struct Counts([[u64; CLASSES]; CLASSES]);

impl Counts {
    fn add(&mut self, truth: &[u8], prediction: &[u8], mask: Option<&[u8]>) {
        for k in 0..truth.len() {
            if mask.is_none_or(|m| m[k] != 2) {
                self.0[truth[k] as usize][prediction[k] as usize] += 1;
            }
        }
    }

    fn iou(&self, c: usize) -> Option<f64> {
        let tp = self.0[c][c];
        let fn_: u64 = self.0[c].iter().sum::<u64>() - tp;
        let fp: u64 = self.0.iter().map(|r| r[c]).sum::<u64>() - tp;
        (tp + fp + fn_ > 0).then(|| tp as f64 / (tp + fp + fn_) as f64)
    }

    fn accuracy(&self) -> f64 {
        let total: u64 = self.0.iter().flatten().sum();
        (0..CLASSES).map(|c| self.0[c][c]).sum::<u64>() as f64 / total as f64
    }
}

#[test]
fn eval_counts_what_infer_labels() {
    let dir = scratch("eval");
    let data = dir.join("export");
    sim_export(&data, 5);

    let json = dir.join("eval.json");
    let mut eval = Command::new(semshared_bin());
    eval.args(["eval", "--threads", "1", "--weights"])
        .arg(weights());
    eval.arg("--data").arg(&data).arg("--json").arg(&json);
    run(eval);
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["pairs"], 2);

    let mut counts = [Counts::default(), Counts::default(), Counts::default()];
    for stem in ["0000", "0001"] {
        for (cam, index) in [("60", 0), ("120", 1)] {
            let labels = dir.join(format!("{stem}_{cam}_ours.png"));
            let mut infer = Command::new(semshared_bin());
            infer
                .args(["infer", "--threads", "1", "--weights"])
                .arg(weights());
            infer
                .arg("--image")
                .arg(data.join(format!("{stem}_{cam}.png")));
            infer.arg("--labels-out").arg(&labels);
            run(infer);
            let ours = read_gray(&labels);
            let truth = read_gray(&data.join(format!("{stem}_{cam}_labels.png")));
            counts[index].add(&truth, &ours, None);
            if cam == "120" {
                let occlusion = read_gray(&data.join(format!("{stem}_120_occlusion.png")));
                assert!(occlusion.contains(&2) && occlusion.iter().any(|&v| v != 2));
                counts[2].add(&truth, &ours, Some(&occlusion));
            }
        }
    }
    for (name, c) in ["60", "120", "120-OL"].iter().zip(&counts) {
        let camera = &report["cameras"][*name];
        for class in 0..CLASSES {
            let theirs = camera["iou"][class].as_f64();
            match (c.iou(class), theirs) {
                (Some(a), Some(b)) => {
                    assert!((a - b).abs() < 1e-5, "{name} class {class}: {a} vs {b}")
                }
                (None, None) => {}
                other => panic!("{name} class {class}: {other:?}"),
            }
        }
        let accuracy = camera["pixel_accuracy"].as_f64().unwrap();
        assert!(
            (c.accuracy() - accuracy).abs() < 1e-5,
            "{name}: {} vs {accuracy}",
            c.accuracy()
        );
        let pixels: u64 = c.0.iter().flatten().sum();
        assert_eq!(camera["pixels"].as_u64(), Some(pixels), "{name}");
    }
    // A plain segmentation file has no flow to score.
    assert!(report["flow_epe"].is_null());
    // The warping ablation: CAM-120's ground truth carried into CAM-60 by the exact flow labels
    // CAM-60 almost everywhere (what is left: occluded pixels, bilinear blur at edges); by the
    // homography alone it misses the parallax. A wrong sign or scale of the flow, or a sim flow
    // that is not the sharing module's map, would fail both.
    let warp = &report["warp_ablation"];
    assert!(warp["model_flow"].is_null(), "{warp}");
    let exact = warp["truth_exact_flow"]["pixel_accuracy"].as_f64().unwrap();
    let homography = warp["truth_homography"]["pixel_accuracy"].as_f64().unwrap();
    assert!(
        exact > 0.9,
        "ground truth warped by the exact flow: {exact}"
    );
    assert!(
        exact > homography,
        "exact flow {exact} vs homography {homography}"
    );
    let exact_miou = warp["truth_exact_flow"]["miou"].as_f64().unwrap();
    let homography_miou = warp["truth_homography"]["miou"].as_f64().unwrap();
    // (72.4 vs 77.6 mIoU on these two pairs when written; person and cycle gain the most.)
    assert!(
        exact_miou > homography_miou + 0.02,
        "{exact_miou} vs {homography_miou}"
    );
    assert_eq!(
        warp["model"]["pixels"].as_u64(),
        warp["homography"]["pixels"].as_u64()
    );
    assert!(report["params"].as_u64().unwrap() > 3_000_000);
    // The unsupervised losses (Table III): CAM-120 carried into CAM-60 by the exact flow matches
    // CAM-60's pixels better than by the homography alone; a plain file has no flow of its own.
    let unsupervised = &report["unsupervised"];
    assert!(unsupervised["model_flow"].is_null(), "{unsupervised}");
    for term in ["l1", "ssim"] {
        let (exact, homography) = (
            unsupervised["exact_flow"][term].as_f64().unwrap(),
            unsupervised["homography"][term].as_f64().unwrap(),
        );
        assert!(
            exact < homography,
            "{term}: exact {exact} vs H {homography}"
        );
    }
    assert_eq!(unsupervised["homography"]["smooth"].as_f64(), Some(0.0));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn eval_names_what_is_wrong_with_its_input() {
    let dir = scratch("eval_bad");
    let mut eval = Command::new(semshared_bin());
    eval.args(["eval", "--weights"])
        .arg(weights())
        .arg("--data")
        .arg(&dir);
    let output = eval.output().unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("no NNNN_120.png pairs"), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn eval_of_several_models_sets_them_side_by_side() {
    let dir = scratch("eval_many");
    let data = dir.join("export");
    sim_export(&data, 6);
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let (baseline, loosely) = (
        models.join("baseline.safetensors"),
        models.join("loosely_bottleneck.safetensors"),
    );
    let eval = |weights: &[&Path], json: &Path| {
        let mut eval = Command::new(semshared_bin());
        eval.args(["eval", "--threads", "1", "--weights"]);
        eval.args(weights);
        eval.arg("--data").arg(&data).arg("--json").arg(json);
        let output = eval.output().unwrap();
        assert!(
            output.status.success(),
            "{eval:?} failed: {}",
            String::from_utf8_lossy(&output.stderr)
        );
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
        (String::from_utf8(output.stdout).unwrap(), report)
    };
    let (_, alone) = eval(&[&loosely], &dir.join("alone.json"));
    let (md, both) = eval(&[&baseline, &loosely], &dir.join("both.json"));
    assert_eq!(both["pairs"], 2);
    let [first, second] = [&both["models"][0], &both["models"][1]];
    assert_eq!(
        (first["mode"].as_str(), second["mode"].as_str()),
        (Some("baseline"), Some("loosely"))
    );
    assert_eq!(second["ffm"], "bottleneck / bottleneck");
    // The shipped dual files are calibrated (`train/calibrate.sh`): each camera's offsets, six
    // finite numbers with background's at 0; a segmentation file's are in its classifier bias.
    for camera in ["60", "120"] {
        let offsets = second["logit_bias"][camera]
            .as_array()
            .unwrap_or_else(|| panic!("no CAM-{camera} offsets in {}", second["logit_bias"]));
        assert_eq!(offsets.len(), 6, "{offsets:?}");
        assert_eq!(offsets[0].as_f64(), Some(0.0), "{offsets:?}");
        assert!(
            offsets
                .iter()
                .all(|v| v.as_f64().is_some_and(f64::is_finite))
        );
    }
    assert!(first["logit_bias"]["60"].is_null() && first["logit_bias"]["120"].is_null());
    // The second model's figures are the ones it gets alone (up to the engine's last-bit noise
    // flipping a near-tie pixel).
    for camera in ["60", "120", "120-OL"] {
        let (a, b) = (
            second["cameras"][camera]["miou"].as_f64().unwrap(),
            alone["cameras"][camera]["miou"].as_f64().unwrap(),
        );
        assert!((a - b).abs() < 1e-3, "{camera}: {a} vs {b}");
    }
    // The summary row of the second model: per camera its mIoU and its difference to the
    // first, each with the 95 % bootstrap interval of the JSON in brackets.
    let row = md
        .lines()
        .find(|l| l.starts_with("| loosely_bottleneck | loosely | none |"))
        .unwrap_or_else(|| panic!("no summary row for the loosely model in\n{md}"));
    let cells: Vec<&str> = row.split('|').map(str::trim).collect();
    // "52.6 [50.1, 55.0]" → (52.6, (50.1, 55.0)).
    let split = |cell: &str| -> (f64, (f64, f64)) {
        let (value, interval) = cell
            .split_once(" [")
            .unwrap_or_else(|| panic!("no interval in {cell:?} of {row}"));
        let (lo, hi) = interval.trim_end_matches(']').split_once(", ").unwrap();
        let parse = |v: &str| v.parse::<f64>().unwrap();
        (parse(value), (parse(lo), parse(hi)))
    };
    let pct = |v: &serde_json::Value| 100.0 * v.as_f64().unwrap();
    for (k, camera) in ["60", "120", "120-OL"].into_iter().enumerate() {
        let (miou, interval) = split(cells[5 + 2 * k]);
        let theirs = &second["cameras"][camera];
        assert_eq!(
            format!("{miou:.1}"),
            format!("{:.1}", pct(&theirs["miou"])),
            "{row}"
        );
        // What the row prints of a JSON fraction: percent to one decimal.
        let rounded = |v: &serde_json::Value| format!("{:.1}", pct(v)).parse::<f64>().unwrap();
        let ci = &theirs["miou_ci95"];
        assert_eq!(
            interval,
            (rounded(&ci[0]), rounded(&ci[1])),
            "{camera}: {row}"
        );
        assert!(interval.0 <= interval.1, "{row}");
        let (delta, interval) = split(cells[6 + 2 * k]);
        let expected = pct(&theirs["miou"]) - pct(&first["cameras"][camera]["miou"]);
        assert!((delta - expected).abs() < 0.051, "{camera}: {row}");
        let theirs = &second["delta_vs_first"][camera];
        assert!((pct(&theirs["delta"]) - expected).abs() < 1e-9);
        let ci = &theirs["ci95"];
        assert_eq!(
            interval,
            (rounded(&ci[0]), rounded(&ci[1])),
            "{camera}: {row}"
        );
        // The reference against itself: exactly 0.
        assert_eq!(
            first["delta_vs_first"][camera]["ci95"],
            serde_json::json!([0.0, 0.0])
        );
    }
    // The reference's own row has its mIoU intervals but no interval on its Δ of 0.
    let reference = md
        .lines()
        .find(|l| l.starts_with("| baseline | baseline | none |"))
        .unwrap_or_else(|| panic!("no summary row for the baseline in\n{md}"));
    let cells: Vec<&str> = reference.split('|').map(str::trim).collect();
    assert!(cells[5].contains(" ["), "{reference}");
    assert_eq!([cells[6], cells[8], cells[10]], ["+0.0"; 3], "{reference}");
    assert!(
        md.contains("95 % bootstrap interval over the 2 pairs (1000 resamples"),
        "{md}"
    );
    assert!(md.contains("## 2 models, `baseline` the reference"), "{md}");
    // The warping ablation (Table V) carries intervals too: the first model's (the baseline's)
    // row of its own CAM-60 output prints the JSON's mIoU and interval.
    let own = md
        .lines()
        .find(|l| l.starts_with("| the model's CAM-60 output |"))
        .unwrap_or_else(|| panic!("no Table V row in\n{md}"));
    let cells: Vec<&str> = own.split('|').map(str::trim).collect();
    let (miou, interval) = split(cells[cells.len() - 3]);
    let theirs = &first["warp_ablation"]["model"];
    assert_eq!(format!("{miou:.1}"), format!("{:.1}", pct(&theirs["miou"])));
    let ci = &theirs["miou_ci95"];
    let rounded = |v: &serde_json::Value| format!("{:.1}", pct(v)).parse::<f64>().unwrap();
    assert_eq!(interval, (rounded(&ci[0]), rounded(&ci[1])), "{own}");
    assert!(interval.0 <= interval.1, "{own}");
    for row in [
        "homography",
        "exact_flow",
        "truth_homography",
        "truth_exact_flow",
    ] {
        let ci = &second["warp_ablation"][row]["miou_ci95"];
        assert!(
            ci[0].as_f64().unwrap() <= ci[1].as_f64().unwrap(),
            "{row}: {ci}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn every_shipped_model_loads_and_segments() {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&models)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "safetensors"))
        .collect();
    files.sort();
    assert!(files.len() >= 3, "{files:?}");
    let dir = scratch("eval_shipped");
    let data = dir.join("export");
    sim_export(&data, 7);
    let json = dir.join("all.json");
    let mut eval = Command::new(semshared_bin());
    eval.args(["eval", "--threads", "1", "--weights"]);
    eval.args(&files);
    eval.arg("--data").arg(&data).arg("--json").arg(&json);
    run(eval);
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let reports = report["models"].as_array().unwrap();
    assert_eq!(reports.len(), files.len());
    for (file, m) in files.iter().zip(reports) {
        // Trained networks, not random ones: the shipped ones score 0.42–0.45 on these two
        // pairs, a network after a few steps of training 0.13–0.19.
        for camera in ["60", "120", "120-OL"] {
            let miou = m["cameras"][camera]["miou"].as_f64().unwrap();
            assert!(miou > 0.3, "{}: {camera} mIoU {miou}", file.display());
        }
        let has_flow = m["flow"] != "none";
        assert_eq!(m["flow_epe"].is_null(), !has_flow, "{}", file.display());
    }
    let _ = std::fs::remove_dir_all(&dir);
}
