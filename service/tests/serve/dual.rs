//! `semshared serve` on dual-camera model files: a loosely coupled file served end to end gives
//! label maps equal, byte for byte, to the offline `DualModel::forward` + `write_labels` on the
//! same images, on every schedule; files and configs that do not fit are refused at startup
//! with the key named.

use std::path::Path;
use std::time::Duration;

use crate::dual_support::*;
use crate::serve_support::*;
use semshare_proto::{
    CameraFrame, CameraId, FramePairHeader, InferenceMode, LabelMapHeader, PixelFormat, RigName,
};
use semshare_service::engine::weights::WeightFile;
use semshare_service::engine::{CameraImage, Isa};
use semshare_service::image::read_rgb_png;
use semshare_service::model::dual::DualModel;
use semshare_service::model::fusion::FfmKind;
use semshare_service::model::rig::RigGeometry;
use semshare_service::pipeline::model_id;

/// The config of a daemon on `prefix` serving `weights` on a rig with the fixture pair's
/// camera sizes (and the shipped, i.e. the authors', calibration), one engine thread per stage.
fn dual_config(prefix: &str, rig: &str, weights: &Path, schedule: &str) -> String {
    format!(
        "[rig]\nname = \"{rig}\"\n[rig.cam120]\nwidth = {}\nheight = {}\n\
         [rig.cam60]\nwidth = {}\nheight = {}\n[model]\nweights = \"{}\"\n\
         [ipc]\nprefix = \"{prefix}\"\nsensor_timeout_ms = 5000\n\
         [threads]\ncam120 = 1\ncam60 = 1\njoin = 1\nschedule = \"{schedule}\"\n",
        PAIR120.0,
        PAIR120.1,
        PAIR60.0,
        PAIR60.1,
        weights.display()
    )
}

/// One camera's image of a test pair.
struct Image {
    format: PixelFormat,
    bytes: Vec<u8>,
    width: usize,
    height: usize,
}

impl Image {
    fn view(&self) -> CameraImage<'_> {
        CameraImage::new(
            self.format,
            &self.bytes,
            self.width,
            self.height,
            3 * self.width,
        )
        .unwrap()
    }
}

/// Variant `k` of a packed RGB image: rows rolled by `11·k`, mirrored for odd `k`, and stored
/// as BGR8 when `bgr`.
fn variant(rgb: &[u8], width: usize, height: usize, k: usize, bgr: bool) -> Image {
    let mut bytes = vec![0u8; rgb.len()];
    for y in 0..height {
        let source_y = (y + 11 * k) % height;
        for x in 0..width {
            let source_x = if k % 2 == 1 { width - 1 - x } else { x };
            let pixel = &rgb[3 * (source_y * width + source_x)..][..3];
            let out = &mut bytes[3 * (y * width + x)..][..3];
            if bgr {
                out.copy_from_slice(&[pixel[2], pixel[1], pixel[0]]);
            } else {
                out.copy_from_slice(pixel);
            }
        }
    }
    let format = if bgr {
        PixelFormat::Bgr8
    } else {
        PixelFormat::Rgb8
    };
    Image {
        format,
        bytes,
        width,
        height,
    }
}

/// Four distinct pairs made from the fixture pair; CAM-60 is BGR8 in the odd ones.
fn test_pairs() -> Vec<[Image; 2]> {
    let cam120 = read_rgb_png(fixtures().join("dual/cam120.png")).unwrap();
    let cam60 = read_rgb_png(fixtures().join("dual/cam60.png")).unwrap();
    assert_eq!((cam120.width as u32, cam120.height as u32), PAIR120);
    assert_eq!((cam60.width as u32, cam60.height as u32), PAIR60);
    (0..4)
        .map(|k| {
            [
                variant(&cam120.data, cam120.width, cam120.height, k, false),
                variant(&cam60.data, cam60.width, cam60.height, k, k % 2 == 1),
            ]
        })
        .collect()
}

/// The frame pair of `images` (CAM-120 at 0, CAM-60 at the next 64-byte boundary).
fn frame_pair(sequence: u64, images: &[Image; 2]) -> (FramePairHeader, Vec<u8>) {
    let offset60 = images[0].bytes.len().div_ceil(64) * 64;
    let mut payload = vec![0u8; offset60 + images[1].bytes.len()];
    payload[..images[0].bytes.len()].copy_from_slice(&images[0].bytes);
    payload[offset60..].copy_from_slice(&images[1].bytes);
    let frame = |image: &Image, offset: usize| CameraFrame {
        capture_timestamp_ns: semshare_proto::monotonic_now_ns(),
        image_offset: offset as u64,
        width: image.width as u32,
        height: image.height as u32,
        row_stride: 3 * image.width as u32,
        pixel_format: image.format.code(),
    };
    let header = FramePairHeader::new(
        sequence,
        0,
        [frame(&images[0], 0), frame(&images[1], offset60)],
    );
    (header, payload)
}

/// Both label maps of each pair, computed offline by `DualModel::forward` + `write_labels` on
/// one engine thread.
fn offline_labels(weights: &Path, pairs: &[[Image; 2]]) -> Vec<[Vec<u8>; 2]> {
    let model = DualModel::from_file(&WeightFile::open(weights).unwrap()).unwrap();
    let isa = Isa::from_env().unwrap();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let mut ws = model
        .workspace(&RigGeometry::AUTHORS, PAIR120, PAIR60)
        .unwrap();
    pairs
        .iter()
        .map(|[cam120, cam60]| {
            let mut labels120 = vec![0u8; cam120.width * cam120.height];
            let mut labels60 = vec![0u8; cam60.width * cam60.height];
            pool.install(|| {
                model.forward(isa, cam120.view(), cam60.view(), &mut ws);
                model.write_labels(
                    isa,
                    &ws.join,
                    &mut labels120,
                    cam120.width,
                    &mut labels60,
                    cam60.width,
                );
            });
            [labels120, labels60]
        })
        .collect()
}

/// The header of a map served from a loosely coupled file: its mode, model and stamps.
fn check_header(header: &LabelMapHeader, labels: &[u8], camera: CameraId, model_id: u64) {
    let geometry = header.validate(labels.len()).unwrap();
    assert_eq!(geometry.camera, camera);
    assert_eq!(geometry.mode, InferenceMode::LooselyCoupled);
    assert_eq!(header.model_id, model_id);
    let stamps = [
        header.capture_timestamp_ns,
        header.receive_timestamp_ns,
        header.inference_start_timestamp_ns,
        header.branch_end_timestamp_ns,
        header.join_end_timestamp_ns,
        header.publish_timestamp_ns,
    ];
    assert!(
        stamps.windows(2).all(|w| w[0] <= w[1]),
        "{camera} stamps of pair {} are not in order: {stamps:?}",
        header.sequence
    );
}

/// Serves the test pairs from a loosely coupled file with fusion modules of `kind` on
/// `schedule`: first one at a time, then in a burst that keeps two pairs in flight.
fn serves_loosely_coupled_labels_equal_to_the_offline_model(kind: FfmKind, schedule: &str) {
    let prefix = unique_prefix(&format!("dual_{schedule}"));
    let rig_name = format!("dual-{schedule}");
    let weights = write_temp(
        &format!("loosely_{kind}_{schedule}.safetensors"),
        &loosely_bytes(kind),
    );
    let pairs = test_pairs();
    let expected = offline_labels(&weights, &pairs);
    assert_ne!(
        expected[0][1], expected[1][1],
        "the variants must label differently"
    );
    let model_id = model_id(&std::fs::read(&weights).unwrap());

    let daemon = DaemonProcess::start_with_config(
        &prefix,
        &dual_config(&prefix, &rig_name, &weights, schedule),
    );
    let rig = RigName::new(&rig_name).unwrap();
    let node = node(&prefix);
    let planner = Planner::new(&node, &rig);
    let sensor = Sensor::new(&node, &rig, frame_pair(0, &pairs[0]).1.len());

    // One at a time: each workspace of each branch is used in turn.
    for sequence in 1..=4u64 {
        let k = sequence as usize % pairs.len();
        let (header, payload) = frame_pair(sequence, &pairs[k]);
        sensor.publish(header, &payload);
        let maps = CameraId::ALL.map(|camera| planner.receive(camera, sequence));
        for camera in CameraId::ALL {
            let (header, labels) = &maps[camera.index()];
            check_header(header, labels, camera, model_id);
            assert!(
                *labels == expected[k][camera.index()],
                "{schedule}: {camera} labels of pair {sequence} differ from the offline model"
            );
        }
        let [(cam120, _), (cam60, _)] = &maps;
        assert_eq!(
            cam120.join_end_timestamp_ns, cam60.join_end_timestamp_ns,
            "both maps of a pair come from one join"
        );
        assert!(
            cam120.join_end_timestamp_ns
                >= cam120
                    .branch_end_timestamp_ns
                    .max(cam60.branch_end_timestamp_ns),
            "the join ends after both branches"
        );
    }

    // A burst: the next pair's branches may run while the previous pair is joined. Pairs the
    // latest-wins frames service superseded are never served; the last one always is.
    let (first, last) = (5u64, 16u64);
    for sequence in first..=last {
        let (header, payload) = frame_pair(sequence, &pairs[sequence as usize % pairs.len()]);
        sensor.publish(header, &payload);
        std::thread::sleep(Duration::from_millis(2));
    }
    let mut served = [0usize; 2];
    let mut starts120 = Vec::new();
    let mut joins = Vec::new();
    for camera in CameraId::ALL {
        let maps = planner.receive_through(camera, last);
        assert_eq!(maps.last().unwrap().0.sequence, last, "{camera}");
        for (header, labels) in maps {
            let sequence = header.sequence;
            if sequence < first {
                continue;
            }
            check_header(&header, &labels, camera, model_id);
            assert!(
                labels == expected[sequence as usize % pairs.len()][camera.index()],
                "{schedule}: {camera} labels of burst pair {sequence} differ from the offline model"
            );
            served[camera.index()] += 1;
            if camera == CameraId::Cam120 {
                starts120.push((sequence, header.inference_start_timestamp_ns));
                joins.push((sequence, header.join_end_timestamp_ns));
            }
        }
    }
    let overlapped = starts120
        .iter()
        .filter(|(sequence, start)| {
            joins
                .iter()
                .any(|(earlier, join_end)| earlier + 1 == *sequence && start < join_end)
        })
        .count();
    eprintln!(
        "{schedule}: burst of {} pairs: {served:?} maps received, {overlapped} CAM-120 branch(es) \
         started before the previous pair's join ended",
        last - first + 1
    );
    if schedule != "per-branch" {
        // Serial: one workspace per branch, the next pair's branch gets it back only after
        // the join. Shared: one pair in flight, the next is taken once its labels are out.
        assert_eq!(
            overlapped, 0,
            "{schedule}: a CAM-120 branch started before the join of the previous pair ended"
        );
    }
    drop((sensor, planner, node));
    drop(daemon);
    let _ = std::fs::remove_file(&weights);
}

#[test]
fn a_loosely_coupled_file_is_served_on_the_shared_pool_with_the_offline_labels() {
    serves_loosely_coupled_labels_equal_to_the_offline_model(FfmKind::Basic, "shared");
}

#[test]
fn a_loosely_coupled_file_is_served_per_branch_with_the_offline_labels() {
    serves_loosely_coupled_labels_equal_to_the_offline_model(FfmKind::Residual, "per-branch");
}

#[test]
fn a_loosely_coupled_file_is_served_serially_with_the_offline_labels() {
    serves_loosely_coupled_labels_equal_to_the_offline_model(FfmKind::Bottleneck, "serial");
}

/// Starts the daemon on `weights` with the config passed through `edit` and expects it to exit
/// before "ready" with `code`; returns its stderr.
fn refused(test: &str, weights: &Path, edit: impl Fn(String) -> String, code: i32) -> String {
    let prefix = unique_prefix(test);
    let config = edit(dual_config(&prefix, test, weights, "per-branch"));
    let (status, stderr) = serve_until_exit(&prefix, &config);
    assert_eq!(status.code(), Some(code), "{stderr}");
    assert!(!stderr.contains(" ready"), "{stderr}");
    stderr
}

#[test]
fn files_and_configs_that_do_not_fit_are_refused_at_startup_naming_the_key() {
    // An FFM type this build does not know.
    let mut metadata = loosely_metadata(FfmKind::Basic);
    metadata.retain(|(key, _)| *key != "semshare.ffm60");
    metadata.push(("semshare.ffm60", "fancy"));
    let bytes = serialize(&tensors(&loosely_parts(FfmKind::Basic), |_| ()), &metadata);
    let weights = write_temp("bad_ffm.safetensors", &bytes);
    let stderr = refused("refuse_ffm", &weights, |c| c, 3);
    assert!(
        stderr.contains("`semshare.ffm60`") && stderr.contains("fancy"),
        "{stderr}"
    );
    let _ = std::fs::remove_file(&weights);

    // A missing metadata key.
    let mut metadata = loosely_metadata(FfmKind::Basic);
    metadata.retain(|(key, _)| *key != "semshare.flow");
    let bytes = serialize(&tensors(&loosely_parts(FfmKind::Basic), |_| ()), &metadata);
    let weights = write_temp("no_flow.safetensors", &bytes);
    let stderr = refused("refuse_flow", &weights, |c| c, 3);
    assert!(
        stderr.contains("`semshare.flow`") && stderr.contains("missing"),
        "{stderr}"
    );
    let _ = std::fs::remove_file(&weights);

    // A consistent file of five classes: not the label maps' six-class table.
    let weights = write_temp("five_classes.safetensors", &baseline_bytes_with_classes(5));
    let stderr = refused("refuse_classes", &weights, |c| c, 3);
    assert!(
        stderr.contains("`semshare.classes` gives 5 classes") && stderr.contains("class table 1"),
        "{stderr}"
    );
    let _ = std::fs::remove_file(&weights);

    // The config asks for another mode than the file has.
    let weights = write_temp("loosely_basic.safetensors", &loosely_bytes(FfmKind::Basic));
    let stderr = refused(
        "refuse_mode",
        &weights,
        |c| c + "[inference]\nmode = \"baseline\"\n",
        3,
    );
    assert!(
        stderr.contains("`inference.mode`") && stderr.contains("\"loosely\""),
        "{stderr}"
    );
    // A bad value of the join stage's thread count is a config error (exit code 2).
    let stderr = refused(
        "refuse_join_threads",
        &weights,
        |c| c.replace("join = 1", "join = 0"),
        2,
    );
    assert!(stderr.contains("`threads.join`"), "{stderr}");
    let _ = std::fs::remove_file(&weights);
}
