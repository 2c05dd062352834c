//! The checks behind every fuzz target: each function takes arbitrary bytes, feeds them to one
//! parser of outside input exactly as the daemon or a client does, and panics only when an
//! invariant of that parser breaks (a panic, an out-of-bounds read or an allocation past
//! libFuzzer's limit inside the parser is a finding too).
//!
//! | target | the parser | invariants checked beyond "no panic" |
//! |---|---|---|
//! | [`frame_pair`] | `FramePairHeader::from_bytes` + `validate`, then the engine's image view and colour-decoding stem on every kernel path, as the daemon's IPC thread and branches do | the header round-trips through its wire form; a validated image always gives an engine view; the stem's row loaders read every pixel as `CameraImage::rgb` defines it |
//! | [`label_map`] | `LabelMapHeader::from_bytes` + `validate`, as `PlannerClient` reads a map | round-trip; a validated map's last pixel is inside the payload |
//! | [`weights`] | `WeightFile::from_bytes` (safetensors, metadata) + `ServedModel::from_file`, as `semshared serve` loads `--weights` | a refusal has a message |
//! | [`config`] | `ServeConfig::from_toml_str`, as `semshared serve --config` | an accepted config gives rig limits the validator accepts a frame of |
//! | [`recording`] | `RecordingReader` (MCAP records, `foxglove.RawImage` protobuf, the JSON header messages), as `semshare publish --mcap` reads a drive | a frame pair's images have the lengths its validated header gives; a label map `width·height` bytes; a refusal names the message |
//! | [`png`] | `image::decode_rgb_png` and `decode_gray_png`, as `semshared infer` / `eval` read images, label maps and masks | a decoded image holds `width·height·3` bytes and gives an engine view; a gray one `width·height` |
//!
//! The same functions run under libFuzzer (`fuzz_targets/`, `cargo fuzz run --features
//! libfuzzer TARGET`) and, briefly, under proptest in the workspace's tests (`tests/short.rs`).
//! [`seeds`] makes the committed seed corpus (`fuzz/seeds/`).

pub mod seeds;

/// How far an input got: for the fuzz targets nothing, for the short tests the proof that
/// their mutations reach past the first check.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    /// The parser refused the input (with a message, checked).
    Rejected,
    /// The parser accepted it and every check on what it returned passed.
    Accepted,
}

use std::io::Cursor;
use std::path::Path;

use semshare_client::recording::{Recorded, RecordingReader};
use semshare_proto::{
    CameraFrame, CameraId, FramePairHeader, LabelMapHeader, PixelFormat, PixelFormatSet,
    RejectedFrameEvent, RigLimits,
};
use semshare_service::config::ServeConfig;
use semshare_service::engine::kernels::Activation;
use semshare_service::engine::kernels::conv::{Conv2dParams, Conv2dWeights};
use semshare_service::engine::kernels::stem::{InputNormalization, conv2d_from_image};
use semshare_service::engine::weights::WeightFile;
use semshare_service::engine::{CameraImage, Isa, Shape};
use semshare_service::handoff::ImagePlacement;
use semshare_service::image::{decode_gray_png, decode_rgb_png};
use semshare_service::pipeline::ServedModel;

/// The calibration id the rig demands when [`RIG_CALIBRATION`] is set in the rig byte.
pub const CALIBRATION_ID: u64 = 0x5eed_ca1b;
/// Largest capture skew the rig accepts when [`RIG_SKEW`] is set, ns.
pub const MAX_SKEW_NS: u64 = 1_000_000;
/// Rig byte bit: the rig demands [`CALIBRATION_ID`].
pub const RIG_CALIBRATION: u8 = 1 << 2;
/// Rig byte bit: the rig limits the capture skew to [`MAX_SKEW_NS`].
pub const RIG_SKEW: u8 = 1 << 3;
/// Rig byte bit: the rig accepts no BGR8 (a daemon configured for fewer formats).
pub const RIG_NO_BGR8: u8 = 1 << 4;

/// Camera sizes `(CAM-120, CAM-60)` selected by the rig byte's two low bits: even and odd
/// sides, so that NV12's even-size rule is exercised. Small, so a fuzz run does many per second.
pub const RIG_SIZES: [((u32, u32), (u32, u32)); 4] = [
    ((8, 6), (6, 4)),
    ((16, 10), (12, 8)),
    ((7, 5), (5, 3)),
    ((2, 2), (4, 2)),
];

/// The rig a frame-pair input is validated against, chosen by its first byte.
pub fn fuzz_rig(rig_byte: u8) -> RigLimits {
    let (cam120, cam60) = RIG_SIZES[usize::from(rig_byte & 0b11)];
    let mut rig = RigLimits::new(cam120, cam60);
    if rig_byte & RIG_CALIBRATION != 0 {
        rig.calibration_id = Some(CALIBRATION_ID);
    }
    if rig_byte & RIG_SKEW != 0 {
        rig.max_capture_skew_ns = Some(MAX_SKEW_NS);
    }
    if rig_byte & RIG_NO_BGR8 != 0 {
        rig.accepted_formats = PixelFormatSet::only(PixelFormat::Rgb8).with(PixelFormat::Nv12);
    }
    rig
}

/// A frame pair as it arrives in shared memory: input = one rig byte ([`fuzz_rig`]), the
/// header's wire form ([`FramePairHeader::SIZE`] bytes), then the payload.
///
/// Rejections go through what the daemon does with them (the message it logs, the reason it
/// counts, the event it publishes); accepted pairs through the engine's image view and the
/// stem's row loaders on every kernel path this CPU has, compared with the per-pixel
/// definition.
pub fn frame_pair(data: &[u8]) -> Outcome {
    let Some((&rig_byte, rest)) = data.split_first() else {
        return Outcome::Rejected;
    };
    if rest.len() < FramePairHeader::SIZE {
        assert_eq!(FramePairHeader::from_bytes(rest), None);
        return Outcome::Rejected;
    }
    let (wire, payload) = rest.split_at(FramePairHeader::SIZE);
    let header = FramePairHeader::from_bytes(wire).expect("a header of exactly SIZE bytes");
    assert_eq!(
        &header.to_bytes()[..],
        wire,
        "the header's wire form round-trips"
    );
    let rig = fuzz_rig(rig_byte);
    let pair = match header.validate(payload.len(), &rig) {
        Ok(pair) => pair,
        Err(error) => {
            rejected(&error);
            let _ = error.value_and_limit();
            let event = RejectedFrameEvent::new(header.sequence, 1, &error);
            assert_eq!(event.reject_reason(), Some(error.reason()));
            return Outcome::Rejected;
        }
    };
    assert_eq!(pair.sequence(), header.sequence);
    for camera in CameraId::ALL {
        let placement = ImagePlacement::from(pair.image(camera));
        let limits = rig.camera(camera);
        assert_eq!(
            (placement.width, placement.height),
            (limits.width as usize, limits.height as usize),
            "a validated image has the rig's size"
        );
        let bytes = &payload[placement.byte_range.clone()];
        let view = CameraImage::new(
            placement.format,
            bytes,
            placement.width,
            placement.height,
            placement.row_stride,
        )
        .unwrap_or_else(|err| panic!("{camera}: validated, yet no engine view: {err}"));
        check_stem_reads_every_pixel(&view);
    }
    Outcome::Accepted
}

/// The stem's row loaders against [`CameraImage::rgb`]: a 1×1 convolution with identity weights
/// returns the normalised pixel itself, on every kernel path.
fn check_stem_reads_every_pixel(image: &CameraImage<'_>) {
    let params = Conv2dParams::square(1, 1, 0, 1);
    let identity: Vec<f32> = (0..9).map(|i| if i % 4 == 0 { 1.0 } else { 0.0 }).collect();
    let weights = Conv2dWeights::from_pytorch(3, 3, &params, &identity, None);
    let normalization = InputNormalization::imagenet();
    let (height, width) = (image.height(), image.width());
    let out_shape = params
        .output_shape(Shape::new(height, width, 3), 3)
        .expect("a 1×1 convolution keeps the size");
    let mut out = vec![0.0f32; height * width * 3];
    for isa in Isa::all_supported() {
        out.fill(f32::NAN);
        conv2d_from_image(
            isa,
            image,
            &normalization,
            &weights,
            &params,
            &mut out,
            out_shape,
            Activation::None,
        );
        for y in 0..height {
            for x in 0..width {
                let rgb = image.rgb(x, y);
                for c in 0..3 {
                    let expected = rgb[c] * normalization.scale[c] + normalization.shift[c];
                    let got = out[(y * width + x) * 3 + c];
                    assert!(
                        (got - expected).abs() <= 1e-5 * (1.0 + expected.abs()),
                        "{isa:?} {:?}: pixel ({x}, {y}) channel {c} is {got}, expected {expected}",
                        image.format()
                    );
                }
            }
        }
    }
}

/// A label map as a planner receives it: the header's wire form ([`LabelMapHeader::SIZE`]
/// bytes), then the payload.
pub fn label_map(data: &[u8]) -> Outcome {
    if data.len() < LabelMapHeader::SIZE {
        assert_eq!(LabelMapHeader::from_bytes(data), None);
        return Outcome::Rejected;
    }
    let (wire, payload) = data.split_at(LabelMapHeader::SIZE);
    let header = LabelMapHeader::from_bytes(wire).expect("a header of exactly SIZE bytes");
    assert_eq!(
        &header.to_bytes()[..],
        wire,
        "the header's wire form round-trips"
    );
    match header.validate(payload.len()) {
        Ok(geometry) => {
            assert_eq!(geometry.camera.code(), header.camera_id);
            let last = (geometry.height - 1) * geometry.width + geometry.width - 1;
            assert!(last < payload.len(), "the last pixel lies in the payload");
            let _ = header.label_flags();
            Outcome::Accepted
        }
        Err(error) => rejected(&error),
    }
}

/// A weights file as `semshared serve --weights` loads it.
pub fn weights(data: &[u8]) -> Outcome {
    let file = match WeightFile::from_bytes("fuzz.safetensors", data.to_vec()) {
        Ok(file) => file,
        Err(error) => return rejected(&error),
    };
    let _ = file.metadata();
    let _ = file.keys();
    // The file parsed: what follows is the model's own checks (a refusal is expected of the
    // small seeds, a load of a complete model file).
    match ServedModel::from_file(&file) {
        Ok(model) => {
            let _ = model.mode();
        }
        Err(error) => {
            rejected(&error);
        }
    }
    Outcome::Accepted
}

/// A config file as `semshared serve --config` reads it (laid over the shipped defaults).
pub fn config(data: &[u8]) -> Outcome {
    let Ok(text) = std::str::from_utf8(data) else {
        return Outcome::Rejected;
    };
    match ServeConfig::from_toml_str(text, Some(Path::new("/fuzz"))) {
        Ok(config) => {
            // What the daemon validates every frame against: a packed RGB8 pair of the
            // configured sizes must pass it.
            let rig = config.rig_limits();
            let mut offset = 0u64;
            let cameras = CameraId::ALL.map(|camera| {
                let (width, height) = config.camera_size(camera);
                let frame = CameraFrame {
                    capture_timestamp_ns: 1,
                    image_offset: offset,
                    width,
                    height,
                    row_stride: width * 3,
                    pixel_format: PixelFormat::Rgb8.code(),
                };
                offset += u64::from(width) * 3 * u64::from(height);
                frame
            });
            let header = FramePairHeader::new(1, rig.calibration_id.unwrap_or(0), cameras);
            if let Err(error) = header.validate(offset as usize, &rig) {
                panic!("an accepted config's own frame size is rejected: {error}");
            }
            Outcome::Accepted
        }
        Err(error) => rejected(&error),
    }
}

/// A PNG as `semshared infer` and `semshared eval` read camera images, and as `eval` reads
/// label maps and occlusion masks (8-bit gray of a known size: the size the PNG header says,
/// at most 64 × 64, so that both readers see the same bytes).
pub fn png(data: &[u8]) -> Outcome {
    if let Some((width, height)) = png_header_size(data) {
        match decode_gray_png(Cursor::new(data), Path::new("fuzz.png"), width, height) {
            Ok(labels) => assert_eq!(labels.len(), width * height),
            Err(error) => {
                rejected(&error);
            }
        }
    }
    match decode_rgb_png(Cursor::new(data), Path::new("fuzz.png")) {
        Ok(image) => {
            assert_eq!(image.data.len(), image.width * image.height * 3);
            if image.width > 0 && image.height > 0 {
                image.view().expect("a decoded image gives an engine view");
            }
            Outcome::Accepted
        }
        Err(error) => rejected(&error),
    }
}

/// An MCAP file as `semshare publish --mcap` reads a recording: every frame pair and label map
/// in it, up to the first refusal.
pub fn recording(data: &[u8]) -> Outcome {
    let mut outcome = Outcome::Rejected;
    for recorded in RecordingReader::new(data) {
        match recorded {
            Ok(Recorded::FramePair(pair)) => {
                let dims = |camera: CameraId| {
                    let frame = pair.header.camera(camera);
                    (frame.width, frame.height)
                };
                let limits = RigLimits::new(dims(CameraId::Cam120), dims(CameraId::Cam60));
                let end = CameraId::ALL
                    .map(|c| {
                        let frame = pair.header.camera(c);
                        frame.image_offset as usize + pair.images[c.index()].len()
                    })
                    .into_iter()
                    .max()
                    .unwrap_or(0);
                let validated = pair
                    .header
                    .validate(end, &limits)
                    .expect("a recorded pair's header validates against its images");
                for camera in CameraId::ALL {
                    assert_eq!(
                        validated.image(camera).byte_range().len(),
                        pair.images[camera.index()].len(),
                        "a recorded image holds what its header says"
                    );
                }
                outcome = Outcome::Accepted;
            }
            Ok(Recorded::LabelMap(map)) => {
                let geometry = map
                    .header
                    .validate(map.labels.len())
                    .expect("a recorded label map's header validates against its labels");
                assert_eq!(map.labels.len(), geometry.width * geometry.height);
                outcome = Outcome::Accepted;
            }
            Err(error) => {
                rejected(&error);
                break;
            }
        }
    }
    outcome
}

/// The width and height in a PNG's IHDR chunk when both are in 1..=64.
fn png_header_size(data: &[u8]) -> Option<(usize, usize)> {
    let field = |at: usize| -> Option<usize> {
        let bytes: [u8; 4] = data.get(at..at + 4)?.try_into().ok()?;
        let value = u32::from_be_bytes(bytes) as usize;
        (1..=64).contains(&value).then_some(value)
    };
    Some((field(16)?, field(20)?))
}

/// A refusal must say what is wrong.
fn rejected(error: &dyn std::error::Error) -> Outcome {
    assert!(!error.to_string().is_empty(), "an error without a message");
    Outcome::Rejected
}
