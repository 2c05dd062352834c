//! The seed inputs of each target: small valid inputs of every kind the parser accepts (each
//! pixel format and rig, each camera and mode, each model mode, the shipped config, each PNG
//! colour type), from which the fuzzer's mutations start. Written to `fuzz/seeds/TARGET/` by
//! `cargo run -p semshare-fuzz --bin fuzz-seeds`; `tests/short.rs` mutates them in memory.

use semshare_proto::{
    CLASS_TABLE_ID, CLASSES, CameraFrame, CameraId, FramePairHeader, InferenceMode,
    LABEL_MAP_MAGIC, LABEL_MAP_VERSION, LabelMapHeader, PixelFormat,
};

use crate::{CALIBRATION_ID, RIG_CALIBRATION, RIG_NO_BGR8, RIG_SIZES, RIG_SKEW};

/// One seed: its file name and its bytes.
pub type Seed = (String, Vec<u8>);

/// Every target's name with its seeds.
pub fn all() -> Vec<(&'static str, Vec<Seed>)> {
    vec![
        ("frame_pair", frame_pairs()),
        ("label_map", label_maps()),
        ("weights", weight_files()),
        ("config", configs()),
        ("png", pngs()),
        ("recording", recordings()),
    ]
}

/// A deterministic byte pattern.
fn pattern(len: usize, seed: u64) -> Vec<u8> {
    (0..len as u64)
        .map(|i| (i.wrapping_mul(0x9E37_79B9).wrapping_add(seed * 77) >> 3) as u8)
        .collect()
}

/// A valid frame pair for each rig size, pixel format and row padding, and with the rig's
/// calibration and skew checks on.
pub fn frame_pairs() -> Vec<Seed> {
    let mut seeds = Vec::new();
    for (size_index, &(cam120, cam60)) in RIG_SIZES.iter().enumerate() {
        for format in PixelFormat::ALL {
            for padding in [0u32, 5] {
                let even = |(w, h): (u32, u32)| w % 2 == 0 && h % 2 == 0;
                if format == PixelFormat::Nv12 && !(even(cam120) && even(cam60)) {
                    continue;
                }
                let mut rig_byte = size_index as u8;
                let (calibration, skew) = if padding == 0 {
                    (0, 0)
                } else {
                    rig_byte |= RIG_CALIBRATION | RIG_SKEW;
                    (CALIBRATION_ID, 999_000)
                };
                let mut offset = 16u64; // images need not start at the payload's first byte
                let cameras = [cam120, cam60].map(|(width, height)| {
                    let row_stride = format.min_row_stride(width) as u32 + padding;
                    let frame = CameraFrame {
                        capture_timestamp_ns: 1_000_000_000 + u64::from(width) * skew / 8,
                        image_offset: offset,
                        width,
                        height,
                        row_stride,
                        pixel_format: format.code(),
                    };
                    offset += u64::from(row_stride) * format.stored_rows(height);
                    frame
                });
                let header = FramePairHeader::new(7 + size_index as u64, calibration, cameras);
                let mut bytes = vec![rig_byte];
                bytes.extend_from_slice(&header.to_bytes());
                bytes.extend_from_slice(&pattern(offset as usize, size_index as u64));
                let format_name = match format {
                    PixelFormat::Rgb8 => "rgb8",
                    PixelFormat::Bgr8 => "bgr8",
                    PixelFormat::Nv12 => "nv12",
                };
                seeds.push((
                    format!("{format_name}_{}x{}_pad{padding}", cam120.0, cam120.1),
                    bytes,
                ));
            }
        }
    }
    // A BGR8 pair for a rig that accepts none: the rejection path.
    let mut rejected = seeds
        .iter()
        .find(|(name, _)| name.starts_with("bgr8"))
        .expect("a BGR8 seed")
        .1
        .clone();
    rejected[0] |= RIG_NO_BGR8;
    seeds.push(("rejected_format".into(), rejected));
    seeds
}

/// A valid map of each camera and mode.
pub fn label_maps() -> Vec<Seed> {
    let mut seeds = Vec::new();
    for (camera, (width, height)) in CameraId::ALL.into_iter().zip([(8u32, 6u32), (5, 3)]) {
        for mode in [
            InferenceMode::Baseline,
            InferenceMode::LooselyCoupled,
            InferenceMode::TightlyCoupled,
        ] {
            let header = LabelMapHeader {
                magic: LABEL_MAP_MAGIC,
                version: LABEL_MAP_VERSION,
                sequence: 42,
                capture_timestamp_ns: 10,
                receive_timestamp_ns: 20,
                inference_start_timestamp_ns: 30,
                publish_timestamp_ns: 40,
                model_id: 0xfeed,
                camera_id: camera.code(),
                width,
                height,
                class_table_id: CLASS_TABLE_ID,
                mode: mode.code(),
                ..LabelMapHeader::default()
            };
            let mut bytes = header.to_bytes().to_vec();
            bytes.extend((0..width * height).map(|i| (i % CLASSES.len() as u32) as u8));
            seeds.push((format!("{camera}_{}", mode.name()), bytes));
        }
    }
    seeds
}

/// A safetensors file of `tensors` (name, shape; f32 values of a pattern) and `metadata`,
/// written out by hand (the format's 8-byte header length, the JSON header padded with spaces
/// to 8 bytes, the data) so that the bytes are the same on every run: `safetensors::serialize`
/// takes the metadata as a `HashMap` and writes it in a random order.
fn safetensors_file(tensors: &[(&str, &[usize])], metadata: &[(&str, &str)]) -> Vec<u8> {
    let mut entries = Vec::new();
    if !metadata.is_empty() {
        let pairs: Vec<String> = metadata
            .iter()
            .map(|(key, value)| format!("{key:?}:{value:?}"))
            .collect();
        entries.push(format!("\"__metadata__\":{{{}}}", pairs.join(",")));
    }
    let mut data = Vec::new();
    for (i, (name, shape)) in tensors.iter().enumerate() {
        let len: usize = shape.iter().product();
        let start = data.len();
        for j in 0..len {
            data.extend_from_slice(&(((i * 31 + j) % 17) as f32 * 0.01).to_le_bytes());
        }
        let dims: Vec<String> = shape.iter().map(usize::to_string).collect();
        entries.push(format!(
            "{name:?}:{{\"dtype\":\"F32\",\"shape\":[{}],\"data_offsets\":[{start},{}]}}",
            dims.join(","),
            data.len()
        ));
    }
    let mut header = format!("{{{}}}", entries.join(",")).into_bytes();
    header.resize(header.len().next_multiple_of(8), b' ');
    let mut file = (header.len() as u64).to_le_bytes().to_vec();
    file.extend_from_slice(&header);
    file.extend_from_slice(&data);
    file
}

/// Small files of each kind the loader tells apart: a plain segmentation state dict and dual
/// files of each mode and flow, every one of them incomplete (the full models are megabytes)
/// so that the loader's key and metadata checks are what the fuzzer explores.
pub fn weight_files() -> Vec<Seed> {
    let seg = [
        ("features.0.0.weight", &[16usize, 3, 3, 3][..]),
        ("features.0.1.weight", &[16][..]),
        ("classifier.low_classifier.weight", &[6, 40, 1, 1][..]),
    ];
    let dual = [
        ("seg.features.0.0.weight", &[16usize, 3, 3, 3][..]),
        ("ffm60.conv.0.weight", &[8, 16, 1, 1][..]),
    ];
    let mut seeds = vec![("segmentation".to_string(), safetensors_file(&seg, &[]))];
    for (name, meta) in [
        (
            "baseline",
            &[("semshare.mode", "baseline"), ("semshare.classes", "6")][..],
        ),
        (
            "loosely_none",
            &[
                ("semshare.mode", "loosely"),
                ("semshare.classes", "6"),
                ("semshare.flow", "none"),
                ("semshare.ffm60", "residual"),
                ("semshare.ffm120", "bottleneck"),
            ][..],
        ),
        (
            "loosely_pwc",
            &[
                ("semshare.mode", "loosely"),
                ("semshare.classes", "6"),
                ("semshare.flow", "pwc"),
                ("semshare.flow_scale", "0.4"),
                ("semshare.ffm60", "basic"),
                ("semshare.ffm120", "basic"),
            ][..],
        ),
        (
            "tightly",
            &[
                ("semshare.mode", "tightly"),
                ("semshare.classes", "6"),
                ("semshare.flow", "tight"),
                ("semshare.ffm60", "residual"),
                ("semshare.ffm120", "residual"),
            ][..],
        ),
    ] {
        seeds.push((name.to_string(), safetensors_file(&dual, meta)));
    }
    seeds
}

/// The shipped config, and small configs that change each section.
pub fn configs() -> Vec<Seed> {
    let shipped = include_str!("../../models/default.toml");
    let small = "[rig]\nname = \"fuzz\"\n[rig.cam120]\nwidth = 64\nheight = 48\n\
                 [rig.cam60]\nwidth = 48\nheight = 32\n";
    let threads = "[threads]\nschedule = \"per-branch\"\ncam120 = 1\ncam60 = 1\njoin = 1\n\
                   [ipc]\nwait = \"backoff\"\nsensor_timeout_ms = 500\n";
    let model = "[model]\nweights = \"m.safetensors\"\n[inference]\nmode = \"loosely\"\n\
                 [limits]\nmemory_mib = 512\n";
    [
        ("shipped", shipped),
        ("small_rig", small),
        ("threads", threads),
        ("model", model),
    ]
    .into_iter()
    .map(|(name, text)| (name.to_string(), text.as_bytes().to_vec()))
    .collect()
}

/// A small PNG of each colour type and depth (8-bit RGB and RGBA are read as images, 8-bit
/// gray as label maps, the rest refused).
pub fn pngs() -> Vec<Seed> {
    let mut seeds = Vec::new();
    for (name, color, depth, channels) in [
        ("rgb8", png::ColorType::Rgb, png::BitDepth::Eight, 3usize),
        ("rgba8", png::ColorType::Rgba, png::BitDepth::Eight, 4),
        ("gray8", png::ColorType::Grayscale, png::BitDepth::Eight, 1),
        ("rgb16", png::ColorType::Rgb, png::BitDepth::Sixteen, 6),
    ] {
        let (width, height) = (5u32, 3u32);
        let mut bytes = Vec::new();
        {
            let mut encoder = png::Encoder::new(&mut bytes, width, height);
            encoder.set_color(color);
            encoder.set_depth(depth);
            let mut writer = encoder.write_header().expect("a valid header");
            writer
                .write_image_data(&pattern(width as usize * height as usize * channels, 3))
                .expect("the image's bytes");
            writer.finish().expect("a finished PNG");
        }
        seeds.push((name.to_string(), bytes));
    }
    seeds
}

/// Recordings as `semshare record` writes them, but without chunks and CRCs (so that mutations
/// reach the reader's checks instead of failing a checksum): frame pairs of each pixel format
/// with and without row padding, and label maps of both cameras.
pub fn recordings() -> Vec<Seed> {
    use semshare_client::recording::RecordingWriter;
    let options = || {
        mcap::WriteOptions::new()
            .use_chunks(false)
            .calculate_data_section_crc(false)
            .calculate_summary_section_crc(false)
            .library("semshare fuzz seeds")
    };
    let rig = semshare_proto::RigName::new("fuzz").expect("a valid rig name");
    let mut seeds = Vec::new();
    for (name, format, padding) in [
        ("rgb8_packed", PixelFormat::Rgb8, 0),
        ("bgr8_padded", PixelFormat::Bgr8, 5),
        ("nv12_padded", PixelFormat::Nv12, 2),
    ] {
        let mut writer =
            RecordingWriter::with_options(std::io::Cursor::new(Vec::new()), &rig, options(), 0)
                .expect("a recording starts in memory");
        let (width, height) = (4u32, 2u32);
        let stride = format.min_row_stride(width) as u32 + padding;
        let len = format.stored_rows(height) * u64::from(stride);
        let cameras = [0u64, 1].map(|index| CameraFrame {
            capture_timestamp_ns: 1_000 + index,
            image_offset: index * len.next_multiple_of(64),
            width,
            height,
            row_stride: stride,
            pixel_format: format.code(),
        });
        let header = FramePairHeader::new(1, CALIBRATION_ID, cameras);
        let payload = pattern((len.next_multiple_of(64) + len) as usize, 3);
        writer
            .write_frame_pair(&header, &payload)
            .expect("a valid pair is recorded");
        for camera in CameraId::ALL {
            let header = LabelMapHeader {
                magic: LABEL_MAP_MAGIC,
                version: LABEL_MAP_VERSION,
                sequence: 1,
                camera_id: camera.code(),
                width,
                height,
                class_table_id: CLASS_TABLE_ID,
                mode: InferenceMode::Baseline.code(),
                ..LabelMapHeader::default()
            };
            let labels: Vec<u8> = (0..width * height).map(|i| (i % 6) as u8).collect();
            writer
                .write_label_map(&header, &labels)
                .expect("a valid map is recorded");
        }
        let (out, _) = writer.finish().expect("a recording in memory finishes");
        seeds.push((name.to_string(), out.into_inner()));
    }
    seeds
}
