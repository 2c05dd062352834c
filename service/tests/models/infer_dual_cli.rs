//! `semshared infer --pair CAM120.png CAM60.png` on a dual-camera model file: both label maps
//! and overlays, both logit maps (against the PyTorch reference of `tests/models/dual_parity.rs`), the
//! median pair time, the rig from `--config`, and its errors.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use crate::dual_support::*;
use safetensors::SafeTensors;
use semshare_service::engine::Isa;
use semshare_service::engine::weights::WeightFile;
use semshare_service::image::read_rgb_png;
use semshare_service::model::dual::DualModel;
use semshare_service::model::fusion::FfmKind;
use semshare_service::model::rig::RigGeometry;

fn scratch_dir(name: &str) -> PathBuf {
    let dir =
        std::env::temp_dir().join(format!("semshare-infer-dual-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn pair() -> [PathBuf; 2] {
    [
        fixtures().join("dual/cam120.png"),
        fixtures().join("dual/cam60.png"),
    ]
}

fn infer(args: &[&OsStr]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_semshared"))
        .env("RUST_LOG", "warn")
        .arg("infer")
        .args(args)
        .output()
        .unwrap()
}

fn infer_ok(args: &[&OsStr]) -> String {
    let output = infer(args);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8(output.stdout).unwrap()
}

fn infer_error(args: &[&OsStr]) -> String {
    let output = infer(args);
    assert!(!output.status.success(), "expected a failure");
    String::from_utf8(output.stderr).unwrap()
}

/// An 8-bit PNG's width, height, colour type and bytes.
fn read_png(path: &Path) -> (u32, u32, png::ColorType, Vec<u8>) {
    let file = std::fs::File::open(path).unwrap_or_else(|err| panic!("{}: {err}", path.display()));
    let mut reader = png::Decoder::new(std::io::BufReader::new(file))
        .read_info()
        .unwrap();
    let mut data = vec![0; reader.output_buffer_size().unwrap()];
    let frame = reader.next_frame(&mut data).unwrap();
    data.truncate(frame.buffer_size());
    (frame.width, frame.height, frame.color_type, data)
}

/// A tensor of a safetensors file as f32, with its shape.
fn tensor(bytes: &[u8], name: &str) -> (Vec<usize>, Vec<f32>) {
    let file = SafeTensors::deserialize(bytes).unwrap();
    let view = file
        .tensor(name)
        .unwrap_or_else(|_| panic!("no tensor `{name}`"));
    let values = view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    (view.shape().to_vec(), values)
}

/// `[1, c, h, w]` NCHW values as NHWC.
fn nchw_to_nhwc(shape: &[usize], values: &[f32]) -> Vec<f32> {
    let (c, h, w) = (shape[1], shape[2], shape[3]);
    let mut out = vec![0.0; values.len()];
    for ch in 0..c {
        for y in 0..h {
            for x in 0..w {
                out[(y * w + x) * c + ch] = values[(ch * h + y) * w + x];
            }
        }
    }
    out
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn writes_both_label_maps_overlays_and_logit_maps_and_the_median_pair_time() {
    let dir = scratch_dir("ok");
    let kind = FfmKind::Basic;
    let weights = dir.join("loosely_basic.safetensors");
    std::fs::write(&weights, loosely_bytes(kind)).unwrap();
    let [cam120, cam60] = pair();
    let labels_dir = dir.join("labels");
    let logits = dir.join("logits.safetensors");
    let stdout = infer_ok(&[
        "--weights".as_ref(),
        weights.as_ref(),
        "--pair".as_ref(),
        cam120.as_ref(),
        cam60.as_ref(),
        "--labels-out".as_ref(),
        labels_dir.as_ref(),
        "--logits-out".as_ref(),
        logits.as_ref(),
        "--repeat".as_ref(),
        "3".as_ref(),
        "--threads".as_ref(),
        "1".as_ref(),
    ]);
    let last = stdout.lines().last().unwrap();
    let median: f64 = last
        .strip_prefix("pair_ms_median=")
        .unwrap_or_else(|| panic!("last line is {last:?}"))
        .parse()
        .unwrap();
    assert!(median > 0.0);

    // Both logit maps, NCHW at 1/8, against PyTorch on the same weights and images.
    let written = std::fs::read(&logits).unwrap();
    let expected =
        std::fs::read(fixtures().join(format!("dual/expected_loosely_stage1_{kind}.safetensors")))
            .unwrap();
    for (name, shape) in [("logits120", [1, 6, 19, 30]), ("logits60", [1, 6, 16, 25])] {
        let (written_shape, values) = tensor(&written, name);
        assert_eq!(written_shape, shape, "{name}");
        let (_, reference) = tensor(&expected, name);
        let err = max_abs(&nchw_to_nhwc(&written_shape, &values), &reference);
        assert!(err <= 1e-3, "{name}: max |Δ| = {err} against PyTorch");
    }

    // Both label maps: what the model computes in-process, byte for byte; both overlays.
    let model = DualModel::from_file(&WeightFile::open(&weights).unwrap()).unwrap();
    let (image120, image60) = (
        read_rgb_png(&cam120).unwrap(),
        read_rgb_png(&cam60).unwrap(),
    );
    let mut ws = model
        .workspace(&RigGeometry::AUTHORS, PAIR120, PAIR60)
        .unwrap();
    let isa = Isa::from_env().unwrap();
    let mut labels120 = vec![0u8; image120.width * image120.height];
    let mut labels60 = vec![0u8; image60.width * image60.height];
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(|| {
            model.forward(
                isa,
                image120.view().unwrap(),
                image60.view().unwrap(),
                &mut ws,
            );
            model.write_labels(
                isa,
                &ws.join,
                &mut labels120,
                image120.width,
                &mut labels60,
                image60.width,
            );
        });
    for (name, (width, height), expected) in
        [("120", PAIR120, &labels120), ("60", PAIR60, &labels60)]
    {
        let (w, h, color, labels) = read_png(&labels_dir.join(format!("labels{name}.png")));
        assert_eq!((w, h, color), (width, height, png::ColorType::Grayscale));
        assert!(
            labels == *expected,
            "labels{name}.png differs from the model in-process"
        );
        let overlay = read_rgb_png(labels_dir.join(format!("overlay{name}.png"))).unwrap();
        assert_eq!(
            (overlay.width as u32, overlay.height as u32),
            (width, height)
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_rig_comes_from_the_config() {
    let dir = scratch_dir("rig");
    let weights = dir.join("loosely_residual.safetensors");
    std::fs::write(&weights, loosely_bytes(FfmKind::Residual)).unwrap();
    let [cam120, cam60] = pair();
    let logits_on = |config: Option<&Path>, out: &str| {
        let out = dir.join(out);
        let mut args: Vec<&OsStr> = vec![
            "--weights".as_ref(),
            weights.as_ref(),
            "--pair".as_ref(),
            cam120.as_ref(),
            cam60.as_ref(),
            "--logits-out".as_ref(),
            out.as_ref(),
        ];
        if let Some(config) = config {
            args.extend(["--config".as_ref(), config.as_os_str()]);
        }
        infer_ok(&args);
        tensor(&std::fs::read(&out).unwrap(), "logits60").1
    };
    let shipped = logits_on(None, "shipped.safetensors");
    let turned = dir.join("turned.toml");
    std::fs::write(
        &turned,
        "[rig.extrinsics]\neuler_xyz_rad = [0.0, 0.08, 0.0]\n",
    )
    .unwrap();
    let other = logits_on(Some(&turned), "turned.safetensors");
    assert!(
        max_abs(&shipped, &other) > 1e-3,
        "CAM-60 turned by 0.08 rad must see other CAM-120 semantics"
    );

    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "[rig.cam60.intrinsics]\nfx = -1.0\n").unwrap();
    let err = infer_error(&[
        "--weights".as_ref(),
        weights.as_ref(),
        "--pair".as_ref(),
        cam120.as_ref(),
        cam60.as_ref(),
        "--config".as_ref(),
        bad.as_ref(),
    ]);
    assert!(err.contains("`rig.cam60.intrinsics.fx`"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_requests_are_errors_naming_what_is_wrong() {
    let dir = scratch_dir("bad");
    let weights = dir.join("loosely_basic.safetensors");
    std::fs::write(&weights, loosely_bytes(FfmKind::Basic)).unwrap();
    let [cam120, cam60] = pair();
    let segmentation = fixtures().join("lraspp/weights.safetensors");
    let with_pair = |extra: &[&OsStr]| {
        let mut args: Vec<&OsStr> = vec![
            "--weights".as_ref(),
            weights.as_ref(),
            "--pair".as_ref(),
            cam120.as_ref(),
            cam60.as_ref(),
        ];
        args.extend_from_slice(extra);
        infer_error(&args)
    };

    let flow = dir.join("flow.flo");
    let err = with_pair(&["--flow-out".as_ref(), flow.as_ref()]);
    assert!(
        err.contains("--flow-out") && err.contains("`semshare.flow`"),
        "{err}"
    );
    assert!(!flow.exists());

    let err = with_pair(&["--model".as_ref(), "lraspp".as_ref()]);
    assert!(
        err.contains("semshare.mode") && err.contains("--model dual"),
        "{err}"
    );

    let err = with_pair(&["--image".as_ref(), cam120.as_ref()]);
    assert!(err.contains("--image"), "{err}");

    let err = infer_error(&["--weights".as_ref(), weights.as_ref()]);
    assert!(err.contains("--pair CAM120.png CAM60.png"), "{err}");

    let err = infer_error(&[
        "--model".as_ref(),
        "dual".as_ref(),
        "--weights".as_ref(),
        segmentation.as_ref(),
        "--pair".as_ref(),
        cam120.as_ref(),
        cam60.as_ref(),
    ]);
    assert!(err.contains("`semshare.mode` is missing"), "{err}");

    let gray = dir.join("gray.png");
    semshare_service::image::write_label_png(&gray, &[1, 2, 3, 4], 2, 2).unwrap();
    let err = infer_error(&[
        "--weights".as_ref(),
        weights.as_ref(),
        "--pair".as_ref(),
        cam120.as_ref(),
        gray.as_ref(),
    ]);
    assert!(err.contains("gray.png"), "{err}");

    // A file in the way of the labels folder.
    let blocker = dir.join("blocker");
    std::fs::write(&blocker, b"x").unwrap();
    let err = with_pair(&["--labels-out".as_ref(), blocker.as_ref()]);
    assert!(err.contains("blocker"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
