//! Zero-copy is proven, not claimed: the daemon, run in-process, makes no allocation as large as
//! a label map (let alone a frame) while it serves frame pairs after warm-up, with a plain
//! segmentation file and with a loosely coupled dual-camera file (whose branch workspaces
//! circulate through the pipeline's channels). A counting global allocator counts every thread
//! except the tests' own (the sensor and planner); the tests run one at a time.

mod dual_support;
mod serve_support;

use std::path::Path;
use std::sync::Mutex;

use semshare_proto::{CameraId, InferenceMode, RigName};
use semshare_service::config::ServeConfig;
use semshare_service::model::fusion::FfmKind;
use semshare_service::pipeline::{self, ReloadRequest, Shutdown};
use semshare_test_support::CountingAllocator;
use serve_support::*;

/// The smallest label map of the test rig (48×32 B); every image is larger.
const LARGE: usize = (CAM60.0 * CAM60.1) as usize;

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

/// One daemon at a time: the counters count every daemon thread of this process.
static ONE_DAEMON: Mutex<()> = Mutex::new(());

#[test]
fn serving_frame_pairs_allocates_no_frame_or_label_sized_buffer() {
    let _one = ONE_DAEMON
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    serves_without_large_allocations("noalloc", None, InferenceMode::Baseline);
}

#[test]
fn serving_a_loosely_coupled_model_allocates_no_frame_or_label_sized_buffer() {
    let _one = ONE_DAEMON
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let weights = dual_support::write_temp(
        "noalloc_loosely.safetensors",
        &dual_support::loosely_bytes(FfmKind::Residual),
    );
    serves_without_large_allocations(
        "noalloc_loosely",
        Some(&weights),
        InferenceMode::LooselyCoupled,
    );
    let _ = std::fs::remove_file(&weights);
}

/// Serves 5 pairs to warm up, then counts the daemon threads' allocations over 100 more;
/// `weights` (default: the plain segmentation fixture) must serve maps of `mode`.
fn serves_without_large_allocations(rig_name: &str, weights: Option<&Path>, mode: InferenceMode) {
    CountingAllocator::exclude_this_thread();
    CountingAllocator::set_large(LARGE);
    let prefix = unique_prefix(rig_name);
    remove_shm(&prefix);
    let weights = weights.map_or_else(fixture_weights, Path::to_path_buf);
    let model = format!("[model]\nweights = {:?}\n", weights);
    let toml = format!(
        "[rig]\nname = \"{rig_name}\"\n[rig.cam120]\nwidth = {}\nheight = {}\n\
         [rig.cam60]\nwidth = {}\nheight = {}\n[ipc]\nprefix = \"{prefix}\"\n{model}",
        CAM120.0, CAM120.1, CAM60.0, CAM60.1
    );
    let config = ServeConfig::from_toml_str(&toml, None).unwrap();
    let shutdown = Shutdown::new();
    let daemon = {
        let shutdown = shutdown.clone();
        std::thread::spawn(move || pipeline::run(&config, &shutdown, &ReloadRequest::new()))
    };

    let rig = RigName::new(rig_name).unwrap();
    let node = node(&prefix);
    let monitor = Monitor::new(&node, &rig);
    monitor.heartbeat_where(|_| true);
    let planner = Planner::new(&node, &rig);
    let mut rng = Rng(0xdead_beef);
    let (_, probe) = valid_pair(0, &mut rng);
    let sensor = Sensor::new(&node, &rig, probe.len());
    let serve = |sequence: u64, rng: &mut Rng| {
        let (header, payload) = valid_pair(sequence, rng);
        sensor.publish(header, &payload);
        for camera in CameraId::ALL {
            let (header, _) = planner.receive(camera, sequence);
            assert_eq!(header.mode, mode.code(), "{camera} map of pair {sequence}");
        }
    };

    for sequence in 1..=5 {
        serve(sequence, &mut rng);
    }
    let before = CountingAllocator::counts();
    let pairs = 100;
    for sequence in 6..6 + pairs {
        serve(sequence, &mut rng);
    }
    let counted = CountingAllocator::counts() - before;
    let (large, all) = (counted.large, counted.allocations);
    eprintln!("daemon threads: {all} allocation(s) in {pairs} pairs, {large} of ≥ {LARGE} B");

    shutdown.request();
    daemon.join().unwrap().unwrap();
    drop((sensor, planner, monitor, node));
    remove_shm(&prefix);
    assert_eq!(
        large, 0,
        "{large} allocation(s) of ≥ {LARGE} B on the daemon's threads in {pairs} pairs"
    );
}
