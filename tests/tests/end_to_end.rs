//! End to end through real processes: `semshared serve`, the `semshare publish --images` CLI as
//! the sensor and `system-planner` as the planner. The label maps the planner receives equal,
//! byte for byte, what `semshared infer` writes for the same PNGs.

use std::path::Path;
use std::process::Command;

use semshare_system_tests::{
    CAM60, CAM120, Daemon, DaemonConfig, Process, ShmPrefix, fnv1a, read_gray, scratch,
    semshare_bin, semshared_bin, start_planner, wait_for_pair,
};

/// A textured RGB PNG of `size` (different per `seed`), so the network's labels vary.
fn write_image(path: &Path, (width, height): (u32, u32), seed: u32) {
    let mut data = Vec::with_capacity((width * height * 3) as usize);
    for y in 0..height {
        for x in 0..width {
            for c in 0..3u32 {
                let v = (x * (7 + c + seed) + y * (13 + 2 * c) + (x * y * (seed + 1)) / 5) % 256;
                data.push(v as u8);
            }
        }
    }
    let file = std::fs::File::create(path).unwrap();
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder
        .write_header()
        .unwrap()
        .write_image_data(&data)
        .unwrap();
}

/// FNV-1a (as the planner prints it) of `semshared infer`'s labels for `image`.
fn infer_hash(image: &Path, out: &Path) -> String {
    let weights = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../service/tests/fixtures/lraspp/weights.safetensors");
    let status = Command::new(semshared_bin())
        .arg("infer")
        .arg("--weights")
        .arg(&weights)
        .arg("--image")
        .arg(image)
        .arg("--labels-out")
        .arg(out)
        .status()
        .unwrap();
    assert!(status.success(), "semshared infer failed: {status}");
    format!("{:016x}", fnv1a(&read_gray(out)))
}

#[test]
fn a_published_png_pair_comes_back_as_the_labels_of_semshared_infer() {
    let dir = scratch("e2e");
    let images = dir.join("images");
    std::fs::create_dir_all(&images).unwrap();
    write_image(&images.join("0000_120.png"), CAM120, 1);
    write_image(&images.join("0000_60.png"), CAM60, 2);
    let expected120 = infer_hash(&images.join("0000_120.png"), &dir.join("labels120.png"));
    let expected60 = infer_hash(&images.join("0000_60.png"), &dir.join("labels60.png"));
    assert_ne!(expected120, expected60);

    let prefix = ShmPrefix::new("e2e");
    let rig = "e2e";
    let mut daemon = Daemon::start(&prefix, &DaemonConfig::new(rig));
    let planner = start_planner(&prefix, rig);
    let mut command = Command::new(semshare_bin());
    command
        .args(["publish", "--prefix", prefix.as_str(), "--rig", rig])
        .arg("--images")
        .arg(&images)
        .args(["--rate", "20", "--count", "5"]);
    let mut publisher = Process::spawn("publish", command);
    let pair = wait_for_pair(&planner, |_| true);
    let status = publisher.wait_exit();
    assert!(status.success(), "semshare publish failed: {status}");
    assert_eq!(
        pair.cam120, expected120,
        "CAM-120 labels differ from semshared infer"
    );
    assert_eq!(
        pair.cam60, expected60,
        "CAM-60 labels differ from semshared infer"
    );

    daemon.process.signal("TERM");
    let status = daemon.process.wait_exit();
    assert_eq!(status.code(), Some(0), "the daemon exits 0 on SIGTERM");
    let _ = std::fs::remove_dir_all(&dir);
}
