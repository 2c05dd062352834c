//! `semshare sim export`: render samples and write them with a manifest (layout in
//! `sim/README.md`).

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::formats::{SimFileError, write_flo, write_gray_png, write_pfm, write_rgb_png};
use crate::render::{PairRender, RigViews, render_pair_into};
use crate::rig::{Intrinsics, Rig};
use crate::scene::{EgoPose, FRAME_RATE, ObjectCounts, Scene};
use crate::world::PALETTE;

/// What to export.
#[derive(Clone, Debug, PartialEq)]
pub struct ExportSettings {
    /// Number of samples (frame pairs).
    pub pairs: u32,
    /// The export's seed; scene `k` uses [`scene_seed`]`(seed, k)`.
    pub seed: u64,
    /// CAM-120's image size.
    pub size120: (u32, u32),
    /// CAM-60's image size.
    pub size60: (u32, u32),
    /// Consecutive 30 fps frames per scene: 1 gives independent scenes, `pairs` one sequence.
    pub frames_per_scene: u32,
    /// The rig.
    pub rig: Rig,
    /// Output folder (created if missing).
    pub out: PathBuf,
    /// Also write palette-coloured label PNGs.
    pub colour_labels: bool,
}

/// The export could not be done.
#[derive(Debug, thiserror::Error)]
pub enum SimExportError {
    /// A size, count or frames-per-scene of zero.
    #[error("invalid settings: {0}")]
    Settings(String),
    /// The output folder could not be created.
    #[error("cannot create {path}: {source}")]
    CreateDir {
        /// The folder.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// A sample's file could not be written.
    #[error(transparent)]
    File(#[from] SimFileError),
    /// The manifest could not be serialised.
    #[error("manifest: {0}")]
    Manifest(#[from] serde_json::Error),
}

/// The seed of scene `scene` of an export seeded `seed`.
pub fn scene_seed(seed: u64, scene: u64) -> u64 {
    crate::random::mix64(seed ^ crate::random::mix64(scene.wrapping_add(1)))
}

/// `manifest.json`.
#[derive(Clone, Debug, Serialize)]
pub struct Manifest {
    /// `semshare-sim.v1`.
    pub format: &'static str,
    /// The export's seed.
    pub seed: u64,
    /// Frames per scene.
    pub frames_per_scene: u32,
    /// Sequence frame rate, Hz.
    pub frame_rate: f64,
    /// The rig at its calibration size.
    pub rig: Rig,
    /// Both cameras' intrinsics at the exported sizes.
    pub intrinsics: CameraPairIntrinsics,
    /// `H(120→60)` in exported pixels, row-major.
    pub homography_120_to_60: [[f64; 3]; 3],
    /// Class names in label order.
    pub classes: [&'static str; 6],
    /// The overlay palette in label order.
    pub palette: [[u8; 3]; 6],
    /// Markers used in the ground truth files.
    pub markers: Markers,
    /// One entry per sample.
    pub samples: Vec<SampleRecord>,
}

/// Intrinsics of both cameras.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct CameraPairIntrinsics {
    /// CAM-120.
    pub cam120: Intrinsics,
    /// CAM-60.
    pub cam60: Intrinsics,
}

/// Special values in the files.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Markers {
    /// Value of both components of an unknown flow or map entry.
    pub unknown_flow: f32,
    /// Occlusion PNG value: visible in the other camera.
    pub visible: u8,
    /// Occlusion PNG value: hidden in the other camera.
    pub occluded: u8,
    /// Occlusion PNG value: outside the other camera's image.
    pub outside: u8,
    /// Depth of the sky.
    pub sky_depth: &'static str,
}

/// A camera's pose in the world.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct CameraPoseRecord {
    /// Rotation camera → world, row-major.
    pub world_from_camera: [[f64; 3]; 3],
    /// Optical centre, world metres.
    pub centre: [f64; 3],
}

/// One sample's metadata.
#[derive(Clone, Debug, Serialize)]
pub struct SampleRecord {
    /// The sample's number (the `NNNN` of its files).
    pub index: u32,
    /// File stem, `NNNN`.
    pub stem: String,
    /// Scene number.
    pub scene: u64,
    /// The scene's seed.
    pub scene_seed: u64,
    /// Frame within the scene.
    pub frame: u32,
    /// Time since the scene's first frame, seconds (frame / 30).
    pub timestamp_s: f64,
    /// The ego vehicle (world: x along the road, y left, z up, metres).
    pub ego_position_m: [f64; 3],
    /// Ego heading, radians.
    pub ego_heading_rad: f64,
    /// Ego speed, metres per second.
    pub ego_speed_mps: f64,
    /// CAM-120's pose.
    pub cam120: CameraPoseRecord,
    /// CAM-60's pose.
    pub cam60: CameraPoseRecord,
    /// Sun elevation, degrees.
    pub sun_elevation_deg: f32,
    /// Exposure scale.
    pub exposure: f32,
    /// Sensor noise standard deviation, 8-bit steps.
    pub noise_sigma: f32,
    /// Objects in the scene.
    pub objects: ObjectCounts,
    /// Pixels per class in CAM-120's labels.
    pub class_pixels_120: [u64; 6],
    /// Pixels per class in CAM-60's labels.
    pub class_pixels_60: [u64; 6],
}

fn rows(m: &nalgebra::Matrix3<f64>) -> [[f64; 3]; 3] {
    [0, 1, 2].map(|r| [0, 1, 2].map(|c| m[(r, c)]))
}

fn class_pixels(labels: &[u8]) -> [u64; 6] {
    let mut counts = [0; 6];
    for &label in labels {
        counts[usize::from(label).min(5)] += 1;
    }
    counts
}

fn colourise(labels: &[u8]) -> Vec<u8> {
    labels
        .iter()
        .flat_map(|&label| PALETTE[usize::from(label).min(5)])
        .collect()
}

impl ExportSettings {
    fn check(&self) -> Result<(), SimExportError> {
        let sizes = [self.size120, self.size60];
        if sizes.iter().any(|&(w, h)| w == 0 || h == 0) {
            return Err(SimExportError::Settings(format!(
                "empty image size in {sizes:?}"
            )));
        }
        if self.pairs == 0 || self.frames_per_scene == 0 {
            return Err(SimExportError::Settings(
                "pairs and frames per scene must be at least 1".into(),
            ));
        }
        Ok(())
    }

    /// File stem of sample `index`: four digits, more when needed.
    pub fn stem(&self, index: u32) -> String {
        let digits = self.pairs.saturating_sub(1).max(1).ilog10() as usize + 1;
        format!("{index:0width$}", width = digits.max(4))
    }
}

/// The ego pose and views of frame `frame` of a scene.
pub fn frame_views(
    scene: &Scene,
    rig: &Rig,
    frame: u32,
    size120: (u32, u32),
    size60: (u32, u32),
) -> (EgoPose, RigViews) {
    let ego = scene.ego_at(f64::from(frame) / FRAME_RATE);
    (ego, RigViews::mounted(rig, &ego, size120, size60))
}

/// Renders and writes every sample, calling `progress(done, total)` after each; returns the
/// manifest it wrote.
pub fn export(
    settings: &ExportSettings,
    mut progress: impl FnMut(u32, u32),
) -> Result<Manifest, SimExportError> {
    settings.check()?;
    std::fs::create_dir_all(&settings.out).map_err(|source| SimExportError::CreateDir {
        path: settings.out.clone(),
        source,
    })?;
    let [k120, k60] = settings
        .rig
        .intrinsics_at(settings.size120, settings.size60);
    let mut manifest = Manifest {
        format: "semshare-sim.v1",
        seed: settings.seed,
        frames_per_scene: settings.frames_per_scene,
        frame_rate: FRAME_RATE,
        rig: settings.rig,
        intrinsics: CameraPairIntrinsics {
            cam120: k120,
            cam60: k60,
        },
        homography_120_to_60: rows(
            &settings
                .rig
                .homography_120_to_60(settings.size120, settings.size60),
        ),
        classes: crate::world::CLASS_NAMES,
        palette: PALETTE,
        markers: Markers {
            unknown_flow: crate::render::UNKNOWN_FLOW,
            visible: crate::render::VISIBLE,
            occluded: crate::render::OCCLUDED,
            outside: crate::render::OUTSIDE,
            sky_depth: "inf",
        },
        samples: Vec::with_capacity(settings.pairs as usize),
    };
    let mut pair = PairRender::new(settings.size120, settings.size60);
    let mut scene: Option<Scene> = None;
    let duration = settings.frames_per_scene as f32 / FRAME_RATE as f32;
    for index in 0..settings.pairs {
        let scene_index = u64::from(index / settings.frames_per_scene);
        let frame = index % settings.frames_per_scene;
        let seed = scene_seed(settings.seed, scene_index);
        if scene.as_ref().is_none_or(|s| s.seed != seed) {
            scene = Some(Scene::generate(seed, duration));
        }
        let scene = scene.as_ref().expect("generated above");
        let (ego, views) = frame_views(
            scene,
            &settings.rig,
            frame,
            settings.size120,
            settings.size60,
        );
        let world = scene.world_at(f64::from(frame) / FRAME_RATE);
        render_pair_into(
            &world,
            &views,
            crate::random::mix64(seed ^ u64::from(frame)),
            &mut pair,
        );
        let stem = settings.stem(index);
        write_sample(&settings.out, &stem, &pair, settings.colour_labels)?;
        let pose = |view: &crate::render::CameraView| CameraPoseRecord {
            world_from_camera: rows(&view.world_from_camera),
            centre: view.centre.into(),
        };
        manifest.samples.push(SampleRecord {
            index,
            stem,
            scene: scene_index,
            scene_seed: seed,
            frame,
            timestamp_s: f64::from(frame) / FRAME_RATE,
            ego_position_m: ego.position,
            ego_heading_rad: ego.heading_rad,
            ego_speed_mps: ego.speed_mps,
            cam120: pose(&views.cam120),
            cam60: pose(&views.cam60),
            sun_elevation_deg: scene.lighting.sun_direction.z.asin().to_degrees(),
            exposure: scene.lighting.exposure,
            noise_sigma: scene.lighting.noise_sigma,
            objects: scene.counts(),
            class_pixels_120: class_pixels(&pair.cam120.labels),
            class_pixels_60: class_pixels(&pair.cam60.labels),
        });
        progress(index + 1, settings.pairs);
    }
    let path = settings.out.join("manifest.json");
    let text = serde_json::to_string_pretty(&manifest)?;
    std::fs::write(&path, text).map_err(|source| SimFileError::Io { path, source })?;
    Ok(manifest)
}

/// Writes one sample's files under `dir` with the stem `stem`.
pub fn write_sample(
    dir: &Path,
    stem: &str,
    pair: &PairRender,
    colour_labels: bool,
) -> Result<(), SimFileError> {
    let path = |suffix: &str| dir.join(format!("{stem}_{suffix}"));
    for (name, image) in [("120", &pair.cam120), ("60", &pair.cam60)] {
        let (w, h) = (image.width, image.height);
        write_rgb_png(&path(&format!("{name}.png")), w, h, &image.rgb)?;
        write_gray_png(&path(&format!("{name}_labels.png")), w, h, &image.labels)?;
        if colour_labels {
            write_rgb_png(
                &path(&format!("{name}_labels_color.png")),
                w,
                h,
                &colourise(&image.labels),
            )?;
        }
        write_pfm(&path(&format!("{name}_depth.pfm")), w, h, &image.depth)?;
    }
    let (w60, h60) = (pair.cam60.width, pair.cam60.height);
    let (w120, h120) = (pair.cam120.width, pair.cam120.height);
    write_flo(&path("flow_60_to_120.flo"), w60, h60, &pair.flow_60_to_120)?;
    write_gray_png(
        &path("60_occlusion.png"),
        w60,
        h60,
        &pair.visibility_60_in_120,
    )?;
    write_flo(&path("map_120_to_60.flo"), w120, h120, &pair.map_120_to_60)?;
    write_gray_png(
        &path("120_occlusion.png"),
        w120,
        h120,
        &pair.visibility_120_in_60,
    )?;
    Ok(())
}
