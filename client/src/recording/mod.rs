//! Drives on disk: frame pairs and label maps in an [MCAP](https://mcap.dev) file that
//! Foxglove and Rerun open as it is, and read back for replay.
//!
//! # Layout of a recording
//!
//! | topic | schema (encoding) | one message per |
//! |---|---|---|
//! | `/cam120/image`, `/cam60/image` | `foxglove.RawImage` (protobuf) | frame pair: the image as the sensor sent it (`rgb8`, `bgr8`, or `nv12` with its chroma rows), `step` = the row stride |
//! | `/frames/header` | `semshare.FramePairHeader` (JSON) | frame pair: every header field by name, and `wire`, the header's 88-byte wire form in hex |
//! | `/cam120/labels`, `/cam60/labels` | `foxglove.RawImage` (protobuf) | label map: `mono8` class indices, as the daemon served them |
//! | `/cam120/labels/color`, `/cam60/labels/color` | `foxglove.RawImage` (protobuf) | label map: `rgb8`, the class table's palette |
//! | `/cam120/labels/header`, `/cam60/labels/header` | `semshare.LabelMapHeader` (JSON) | label map: every header field by name, and `wire` (80 bytes, hex) |
//!
//! - `log_time` = the capture time (`CLOCK_MONOTONIC` ns of the recording host, as in the
//!   contract's headers), so images and their labels line up on a viewer's timeline;
//!   `publish_time` = the daemon's publish time for label maps, the capture time for images.
//!   The message `sequence` is the frame pair's sequence modulo 2³² (the JSON header has the
//!   whole number).
//! - The messages of one frame pair are written together: header, CAM-120, CAM-60; those of one
//!   label map: header, class indices, colours.
//! - Label channels carry the class table (`class_table`: JSON list of index, name, colour;
//!   `class_table_id`), and the `mode` and `model_id` of the first map of the channel (each
//!   map's own are in its header message).
//! - The file's `semshare` metadata record names the rig, the clock, the offset from it to
//!   `CLOCK_REALTIME` at the start (`realtime_minus_monotonic_ns`), and the versions.
//!
//! Chunks are not compressed (camera images hardly compress with MCAP's lz4/zstd, and the C
//! builds of both would be paid by every compile); `mcap convert`/`mcap compress` can recompress
//! a file afterwards.

mod protobuf;

use std::collections::BTreeMap;
use std::io::{Read, Seek, Write};

use mcap::records::{MessageHeader, Metadata};
use semshare_proto::{
    CLASS_TABLE_ID, CLASSES, CameraFrame, CameraId, FramePairHeader, FrameValidationError,
    InferenceMode, LabelFlags, LabelMapHeader, LabelMapValidationError, PixelFormat, RigLimits,
    RigName,
};
use serde_json::{Value, json};

pub use protobuf::{RAW_IMAGE_SCHEMA, RawImage, RawImageDecodeError, raw_image_descriptor_set};

/// The topic of `camera`'s images.
pub fn image_topic(camera: CameraId) -> String {
    format!("/{camera}/image")
}

/// The topic of the frame pair headers.
pub const FRAMES_HEADER_TOPIC: &str = "/frames/header";

/// The topic of `camera`'s label maps (class indices).
pub fn labels_topic(camera: CameraId) -> String {
    format!("/{camera}/labels")
}

/// The topic of `camera`'s label maps in the palette's colours.
pub fn labels_color_topic(camera: CameraId) -> String {
    format!("/{camera}/labels/color")
}

/// The topic of `camera`'s label map headers.
pub fn labels_header_topic(camera: CameraId) -> String {
    format!("/{camera}/labels/header")
}

/// The schema name of the frame pair header messages.
pub const FRAMES_HEADER_SCHEMA: &str = "semshare.FramePairHeader";
/// The schema name of the label map header messages.
pub const LABELS_HEADER_SCHEMA: &str = "semshare.LabelMapHeader";
/// The name of the file's metadata record.
pub const METADATA_NAME: &str = "semshare";

/// `RawImage.encoding` of a pixel format.
pub fn encoding_of(format: PixelFormat) -> &'static str {
    match format {
        PixelFormat::Rgb8 => "rgb8",
        PixelFormat::Bgr8 => "bgr8",
        PixelFormat::Nv12 => "nv12",
    }
}

/// Why a recording could not be written.
#[derive(Debug, thiserror::Error)]
pub enum RecordingWriteError {
    /// The MCAP writer (or the file under it) failed.
    #[error("cannot write the MCAP file: {0}")]
    Mcap(#[from] mcap::McapError),
    /// A frame pair whose header does not describe its payload (not recorded).
    #[error("frame pair {sequence} is not valid, not recorded: {source}")]
    InvalidFramePair {
        sequence: u64,
        source: FrameValidationError,
    },
    /// A label map whose header does not describe its payload (not recorded).
    #[error("label map {sequence} is not valid, not recorded: {source}")]
    InvalidLabelMap {
        sequence: u64,
        source: LabelMapValidationError,
    },
}

/// What a recording holds so far.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RecordingCounts {
    /// Frame pairs (each one image per camera).
    pub frame_pairs: u64,
    /// Label maps per camera, indexed by [`CameraId::index`].
    pub label_maps: [u64; 2],
    /// Bytes of message data written (the file is a little larger: records, indexes, summary).
    pub message_bytes: u64,
}

/// The channels of one camera's label maps.
#[derive(Debug, Clone, Copy)]
struct LabelChannels {
    labels: u16,
    color: u16,
    header: u16,
}

/// Writes a recording ([module docs](self) for the layout). Call [`RecordingWriter::finish`]
/// to write the summary: a file that is dropped unfinished has its messages but no index.
pub struct RecordingWriter<W: Write + Seek> {
    mcap: mcap::Writer<W>,
    raw_image_schema: u16,
    labels_header_schema: u16,
    frames_header_schema: u16,
    /// `[cam120 image, cam60 image, header]`, once the first pair is written.
    frame_channels: Option<[u16; 3]>,
    label_channels: [Option<LabelChannels>; 2],
    /// The encoded message being written (reused: no allocation per image once grown).
    scratch: Vec<u8>,
    /// The colour view being encoded (reused likewise).
    colors: Vec<u8>,
    counts: RecordingCounts,
}

impl<W: Write + Seek> std::fmt::Debug for RecordingWriter<W> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecordingWriter")
            .field("counts", &self.counts)
            .finish_non_exhaustive()
    }
}

/// The class table as JSON: `[{"index", "name", "color"}, …]`.
fn class_table_json() -> String {
    let classes: Vec<Value> = CLASSES
        .iter()
        .map(|class| json!({"index": class.index(), "name": class.name(), "color": class.color()}))
        .collect();
    Value::Array(classes).to_string()
}

fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write as _;
    let mut text = String::with_capacity(2 * bytes.len());
    for byte in bytes {
        let _ = write!(text, "{byte:02x}");
    }
    text
}

fn camera_json(frame: &CameraFrame) -> Value {
    json!({
        "capture_timestamp_ns": frame.capture_timestamp_ns,
        "image_offset": frame.image_offset,
        "width": frame.width,
        "height": frame.height,
        "row_stride": frame.row_stride,
        "pixel_format": PixelFormat::from_code(frame.pixel_format)
            .map_or_else(|| format!("0x{:08x}", frame.pixel_format), |f| f.name().to_owned()),
    })
}

/// A frame pair header as its JSON message.
pub fn frame_header_json(header: &FramePairHeader) -> Value {
    json!({
        "sequence": header.sequence,
        "calibration_id": format!("0x{:016x}", header.calibration_id),
        "cam120": camera_json(header.camera(CameraId::Cam120)),
        "cam60": camera_json(header.camera(CameraId::Cam60)),
        "wire": hex(&header.to_bytes()),
    })
}

/// A label map header as its JSON message.
pub fn label_header_json(header: &LabelMapHeader) -> Value {
    let flags = header.label_flags();
    let names: Vec<&str> = [
        (LabelFlags::DEGRADED, "degraded"),
        (LabelFlags::SHARING_SKIPPED, "sharing_skipped"),
        (LabelFlags::STALE_INPUT, "stale_input"),
    ]
    .into_iter()
    .filter(|(flag, _)| flags.contains(*flag))
    .map(|(_, name)| name)
    .collect();
    json!({
        "sequence": header.sequence,
        "camera": CameraId::from_code(header.camera_id).map_or("unknown", CameraId::name),
        "width": header.width,
        "height": header.height,
        "class_table_id": header.class_table_id,
        "mode": InferenceMode::from_code(header.mode).map_or("unknown", InferenceMode::name),
        "model_id": format!("0x{:016x}", header.model_id),
        "flags": header.flags,
        "flag_names": names,
        "capture_timestamp_ns": header.capture_timestamp_ns,
        "receive_timestamp_ns": header.receive_timestamp_ns,
        "inference_start_timestamp_ns": header.inference_start_timestamp_ns,
        "branch_end_timestamp_ns": header.branch_end_timestamp_ns,
        "join_end_timestamp_ns": header.join_end_timestamp_ns,
        "publish_timestamp_ns": header.publish_timestamp_ns,
        "wire": hex(&header.to_bytes()),
    })
}

/// A JSON schema for header messages: an object with the named properties (the viewer needs
/// only the shape; the contract in `proto/README.md` defines the meaning).
fn header_schema(title: &str, integers: &[&str], strings: &[&str]) -> Vec<u8> {
    let mut properties = serde_json::Map::new();
    for name in integers {
        properties.insert((*name).to_owned(), json!({"type": "integer"}));
    }
    for name in strings {
        properties.insert((*name).to_owned(), json!({"type": "string"}));
    }
    json!({"title": title, "type": "object", "properties": properties})
        .to_string()
        .into_bytes()
}

impl<W: Write + Seek> RecordingWriter<W> {
    /// Starts a recording of `rig` into `out`: header, schemas and the metadata record.
    pub fn new(out: W, rig: &RigName) -> Result<RecordingWriter<W>, RecordingWriteError> {
        let options = mcap::WriteOptions::new()
            .library(format!("semshare {}", env!("CARGO_PKG_VERSION")))
            .compression(None);
        RecordingWriter::with_options(out, rig, options, realtime_minus_monotonic_ns())
    }

    /// As [`RecordingWriter::new`] with the MCAP writer's options and the clock offset of the
    /// metadata record given (e.g. no chunks and no CRCs and a fixed offset, for fuzzing seeds
    /// that are the same on every run and whose mutations reach the reader's own checks).
    pub fn with_options(
        out: W,
        rig: &RigName,
        options: mcap::WriteOptions,
        realtime_minus_monotonic_ns: i128,
    ) -> Result<RecordingWriter<W>, RecordingWriteError> {
        let mut mcap = options.create(out)?;
        let raw_image_schema =
            mcap.add_schema(RAW_IMAGE_SCHEMA, "protobuf", &raw_image_descriptor_set())?;
        let frames_header_schema = mcap.add_schema(
            FRAMES_HEADER_SCHEMA,
            "jsonschema",
            &header_schema(
                FRAMES_HEADER_SCHEMA,
                &["sequence"],
                &["calibration_id", "wire"],
            ),
        )?;
        let labels_header_schema = mcap.add_schema(
            LABELS_HEADER_SCHEMA,
            "jsonschema",
            &header_schema(
                LABELS_HEADER_SCHEMA,
                &[
                    "sequence",
                    "width",
                    "height",
                    "class_table_id",
                    "flags",
                    "capture_timestamp_ns",
                    "receive_timestamp_ns",
                    "inference_start_timestamp_ns",
                    "branch_end_timestamp_ns",
                    "join_end_timestamp_ns",
                    "publish_timestamp_ns",
                ],
                &["camera", "mode", "model_id", "wire"],
            ),
        )?;
        let metadata = BTreeMap::from([
            ("rig".to_owned(), rig.to_string()),
            ("clock".to_owned(), "CLOCK_MONOTONIC".to_owned()),
            (
                "realtime_minus_monotonic_ns".to_owned(),
                realtime_minus_monotonic_ns.to_string(),
            ),
            (
                "semshare_version".to_owned(),
                env!("CARGO_PKG_VERSION").to_owned(),
            ),
            (
                "frame_pair_header".to_owned(),
                format!(
                    "semshare.FramePairHeader.v{}",
                    semshare_proto::FRAME_PAIR_VERSION
                ),
            ),
            (
                "label_map_header".to_owned(),
                format!(
                    "semshare.LabelMapHeader.v{}",
                    semshare_proto::LABEL_MAP_VERSION
                ),
            ),
            ("class_table".to_owned(), class_table_json()),
        ]);
        mcap.write_metadata(&Metadata {
            name: METADATA_NAME.to_owned(),
            metadata,
        })?;
        Ok(RecordingWriter {
            mcap,
            raw_image_schema,
            labels_header_schema,
            frames_header_schema,
            frame_channels: None,
            label_channels: [None, None],
            scratch: Vec::new(),
            colors: Vec::new(),
            counts: RecordingCounts::default(),
        })
    }

    /// What has been written so far.
    pub fn counts(&self) -> RecordingCounts {
        self.counts
    }

    fn message(
        &mut self,
        channel_id: u16,
        sequence: u64,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> Result<(), RecordingWriteError> {
        self.mcap.write_to_known_channel(
            &MessageHeader {
                channel_id,
                sequence: sequence as u32,
                log_time,
                publish_time,
            },
            data,
        )?;
        self.counts.message_bytes += data.len() as u64;
        Ok(())
    }

    /// Writes `image` on `channel` (encoded into the scratch buffer).
    fn image_message(
        &mut self,
        channel: u16,
        sequence: u64,
        publish_time: u64,
        image: &RawImage<'_>,
    ) -> Result<(), RecordingWriteError> {
        let mut scratch = std::mem::take(&mut self.scratch);
        scratch.clear();
        image.encode(&mut scratch);
        let result = self.message(
            channel,
            sequence,
            image.timestamp_ns,
            publish_time,
            &scratch,
        );
        self.scratch = scratch;
        result
    }

    /// Records a frame pair as the frames service carried it (header and payload); the header
    /// is validated against the payload first (its own sizes as the rig).
    pub fn write_frame_pair(
        &mut self,
        header: &FramePairHeader,
        payload: &[u8],
    ) -> Result<(), RecordingWriteError> {
        let dims = |camera| {
            let frame = header.camera(camera);
            (frame.width, frame.height)
        };
        let limits = RigLimits::new(dims(CameraId::Cam120), dims(CameraId::Cam60));
        let pair = header.validate(payload.len(), &limits).map_err(|source| {
            RecordingWriteError::InvalidFramePair {
                sequence: header.sequence,
                source,
            }
        })?;
        let channels = match self.frame_channels {
            Some(channels) => channels,
            None => {
                let none = BTreeMap::new();
                let mut image_channel = |camera: CameraId| {
                    self.mcap.add_channel(
                        self.raw_image_schema,
                        &image_topic(camera),
                        "protobuf",
                        &none,
                    )
                };
                let cam120 = image_channel(CameraId::Cam120)?;
                let cam60 = image_channel(CameraId::Cam60)?;
                let header = self.mcap.add_channel(
                    self.frames_header_schema,
                    FRAMES_HEADER_TOPIC,
                    "json",
                    &none,
                )?;
                let channels = [cam120, cam60, header];
                self.frame_channels = Some(channels);
                channels
            }
        };
        let sequence = header.sequence;
        let capture = header.camera(CameraId::Cam120).capture_timestamp_ns;
        let json = frame_header_json(header).to_string();
        self.message(channels[2], sequence, capture, capture, json.as_bytes())?;
        for camera in CameraId::ALL {
            let image = pair.image(camera);
            let raw = RawImage {
                timestamp_ns: image.capture_timestamp_ns(),
                frame_id: camera.name(),
                width: image.width() as u32,
                height: image.height() as u32,
                encoding: encoding_of(image.format()),
                step: image.row_stride() as u32,
                data: image.bytes(payload),
            };
            self.image_message(channels[camera.index()], sequence, raw.timestamp_ns, &raw)?;
        }
        self.counts.frame_pairs += 1;
        Ok(())
    }

    /// Records a label map as the labels service carried it (header and class indices), with
    /// its colour view.
    pub fn write_label_map(
        &mut self,
        header: &LabelMapHeader,
        labels: &[u8],
    ) -> Result<(), RecordingWriteError> {
        let geometry = header.validate(labels.len()).map_err(|source| {
            RecordingWriteError::InvalidLabelMap {
                sequence: header.sequence,
                source,
            }
        })?;
        let camera = geometry.camera;
        let channels = match self.label_channels[camera.index()] {
            Some(channels) => channels,
            None => {
                let metadata = BTreeMap::from([
                    ("class_table".to_owned(), class_table_json()),
                    ("class_table_id".to_owned(), CLASS_TABLE_ID.to_string()),
                    ("mode".to_owned(), geometry.mode.name().to_owned()),
                    ("model_id".to_owned(), format!("0x{:016x}", header.model_id)),
                ]);
                let schema = self.raw_image_schema;
                let labels =
                    self.mcap
                        .add_channel(schema, &labels_topic(camera), "protobuf", &metadata)?;
                let color = self.mcap.add_channel(
                    schema,
                    &labels_color_topic(camera),
                    "protobuf",
                    &metadata,
                )?;
                let header = self.mcap.add_channel(
                    self.labels_header_schema,
                    &labels_header_topic(camera),
                    "json",
                    &metadata,
                )?;
                let channels = LabelChannels {
                    labels,
                    color,
                    header,
                };
                self.label_channels[camera.index()] = Some(channels);
                channels
            }
        };
        let (sequence, capture, publish) = (
            header.sequence,
            header.capture_timestamp_ns,
            header.publish_timestamp_ns,
        );
        let json = label_header_json(header).to_string();
        self.message(channels.header, sequence, capture, publish, json.as_bytes())?;
        let (width, height) = (geometry.width as u32, geometry.height as u32);
        let mono = RawImage {
            timestamp_ns: capture,
            frame_id: camera.name(),
            width,
            height,
            encoding: "mono8",
            step: width,
            data: labels,
        };
        self.image_message(channels.labels, sequence, publish, &mono)?;
        let mut colors = std::mem::take(&mut self.colors);
        colors.clear();
        colors.extend(labels.iter().flat_map(|&label| {
            CLASSES
                .get(usize::from(label))
                .map_or([0, 0, 0], |class| class.color())
        }));
        let color = RawImage {
            encoding: "rgb8",
            step: 3 * width,
            data: &colors,
            ..mono
        };
        let result = self.image_message(channels.color, sequence, publish, &color);
        self.colors = colors;
        result?;
        self.counts.label_maps[camera.index()] += 1;
        Ok(())
    }

    /// Writes the summary and the footer, and returns the output (flush it) and the counts.
    pub fn finish(mut self) -> Result<(W, RecordingCounts), RecordingWriteError> {
        self.mcap.finish()?;
        Ok((self.mcap.into_inner(), self.counts))
    }
}

/// `CLOCK_REALTIME − CLOCK_MONOTONIC` now, ns.
fn realtime_minus_monotonic_ns() -> i128 {
    let realtime = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i128);
    realtime - i128::from(semshare_proto::monotonic_now_ns())
}

/// A frame pair read back from a recording.
#[derive(Clone, PartialEq, Eq)]
pub struct RecordedPair {
    /// The header as the sensor wrote it (its `image_offset`s refer to the recorded payload).
    pub header: FramePairHeader,
    /// Each camera's image, `stored rows × row_stride` bytes, indexed by [`CameraId::index`].
    pub images: [Vec<u8>; 2],
}

impl std::fmt::Debug for RecordedPair {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecordedPair")
            .field("header", &self.header)
            .field("image_lens", &[self.images[0].len(), self.images[1].len()])
            .finish()
    }
}

/// A label map read back from a recording.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RecordedLabelMap {
    /// The header as the daemon wrote it.
    pub header: LabelMapHeader,
    /// The class indices, `width·height` bytes.
    pub labels: Vec<u8>,
}

/// What [`RecordingReader`] yields.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Recorded {
    /// A frame pair (header, then both images).
    FramePair(RecordedPair),
    /// A label map (header, then its class indices; the colour view is not returned).
    LabelMap(RecordedLabelMap),
}

/// Why a recording could not be read.
#[derive(Debug, thiserror::Error)]
pub enum RecordingReadError {
    /// Not an MCAP file, or a damaged one.
    #[error("not a readable MCAP file: {0}")]
    Mcap(#[from] mcap::McapError),
    /// A message that does not fit the layout of a semshare recording.
    #[error("message {index} on {topic}: {problem}")]
    Message {
        /// 0-based among the file's messages.
        index: u64,
        topic: String,
        problem: String,
    },
}

/// The messages of one frame pair or label map seen so far.
#[derive(Debug)]
enum Pending {
    Pair {
        header: FramePairHeader,
        images: [Option<Vec<u8>>; 2],
    },
    Labels {
        header: LabelMapHeader,
    },
}

/// Reads a recording message by message (memory: one image at a time, not the file).
pub struct RecordingReader<R: Read> {
    messages: mcap::io::MessageReader<R>,
    index: u64,
    pending_pair: Option<Pending>,
    pending_labels: [Option<Pending>; 2],
}

impl<R: Read> std::fmt::Debug for RecordingReader<R> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecordingReader")
            .field("index", &self.index)
            .finish_non_exhaustive()
    }
}

/// The header's wire form from a header message: its `wire` field in hex.
fn wire_bytes(data: &[u8]) -> Result<Vec<u8>, String> {
    let value: Value =
        serde_json::from_slice(data).map_err(|error| format!("not JSON: {error}"))?;
    let wire = value
        .get("wire")
        .and_then(Value::as_str)
        .ok_or("no `wire` string field")?;
    if !wire.len().is_multiple_of(2) {
        return Err(format!(
            "`wire` has an odd number of hex digits ({})",
            wire.len()
        ));
    }
    (0..wire.len())
        .step_by(2)
        .map(|i| {
            wire.get(i..i + 2)
                .and_then(|digits| u8::from_str_radix(digits, 16).ok())
                .ok_or_else(|| format!("`wire` is not hex at digit {i}"))
        })
        .collect()
}

/// The camera of an image or label topic.
fn camera_of(topic: &str, suffix: &str) -> Option<CameraId> {
    CameraId::ALL.into_iter().find(|camera| {
        topic
            .strip_prefix('/')
            .and_then(|t| t.strip_prefix(camera.name()))
            == Some(suffix)
    })
}

/// Checks a recorded image against what its header says.
fn check_image(
    image: &RawImage<'_>,
    camera: CameraId,
    encoding: &str,
    (width, height, step): (u32, u32, u32),
    len: u64,
) -> Result<(), String> {
    if image.frame_id != camera.name() {
        return Err(format!(
            "frame_id {:?}, expected {:?}",
            image.frame_id,
            camera.name()
        ));
    }
    if image.encoding != encoding {
        return Err(format!(
            "encoding {:?}, the header says {encoding:?}",
            image.encoding
        ));
    }
    if (image.width, image.height, image.step) != (width, height, step) {
        return Err(format!(
            "{}x{} with step {}, the header says {width}x{height} with step {step}",
            image.width, image.height, image.step
        ));
    }
    if image.data.len() as u64 != len {
        return Err(format!(
            "{} bytes of data, the header's geometry needs {len}",
            image.data.len()
        ));
    }
    Ok(())
}

/// The longest record the reader loads: the largest image the contract allows (8192 × 8192
/// RGB), plus the rest of an uncompressed chunk (MCAP's writer closes a chunk past 1 MiB) and
/// the records' own fields. A file that declares a longer one is refused before anything that
/// size is allocated.
pub const MAX_RECORD_LEN: usize =
    (semshare_proto::MAX_IMAGE_DIMENSION as usize).pow(2) * 3 + (2 << 20);

impl<R: Read> RecordingReader<R> {
    /// Reads the recording in `source` from its start.
    pub fn new(source: R) -> RecordingReader<R> {
        let options =
            mcap::sans_io::LinearReaderOptions::default().with_record_length_limit(MAX_RECORD_LEN);
        RecordingReader {
            messages: mcap::io::MessageReader::new_with_options(source, options),
            index: 0,
            pending_pair: None,
            pending_labels: [None, None],
        }
    }

    /// Takes one message; `Some` when it completed a frame pair or a label map.
    fn take(&mut self, message: &mcap::Message<'_>) -> Result<Option<Recorded>, String> {
        let topic = message.channel.topic.as_str();
        let data = &message.data[..];
        if topic == FRAMES_HEADER_TOPIC {
            if let Some(Pending::Pair { header, .. }) = &self.pending_pair {
                return Err(format!(
                    "a header for pair {} before both images of pair {}",
                    message.sequence, header.sequence
                ));
            }
            let wire = wire_bytes(data)?;
            let header = FramePairHeader::from_bytes(&wire).ok_or_else(|| {
                format!(
                    "`wire` is {} bytes, a frame pair header {}",
                    wire.len(),
                    FramePairHeader::SIZE
                )
            })?;
            // The recorded payload's length: the end of the later image.
            let payload_len = CameraId::ALL
                .map(|camera| {
                    let frame = header.camera(camera);
                    let rows = PixelFormat::from_code(frame.pixel_format)
                        .map_or(0, |format| format.stored_rows(frame.height));
                    frame
                        .image_offset
                        .saturating_add(rows.saturating_mul(u64::from(frame.row_stride)))
                })
                .into_iter()
                .max()
                .unwrap_or(0);
            let dims = |camera| {
                let frame = header.camera(camera);
                (frame.width, frame.height)
            };
            let limits = RigLimits::new(dims(CameraId::Cam120), dims(CameraId::Cam60));
            let payload_len = usize::try_from(payload_len).map_err(|_| "images too large")?;
            header
                .validate(payload_len, &limits)
                .map_err(|error| format!("the header is not valid: {error}"))?;
            self.pending_pair = Some(Pending::Pair {
                header,
                images: [None, None],
            });
            return Ok(None);
        }
        if let Some(camera) = camera_of(topic, "/image") {
            let Some(Pending::Pair { header, images }) = &mut self.pending_pair else {
                return Err("an image without its frame pair header before it".to_owned());
            };
            if images[camera.index()].is_some() {
                return Err(format!(
                    "a second {camera} image for pair {}",
                    header.sequence
                ));
            }
            let image =
                RawImage::decode(data).map_err(|error| format!("not a RawImage: {error}"))?;
            let frame = header.camera(camera);
            let format = PixelFormat::from_code(frame.pixel_format)
                .ok_or("the header's pixel format is unknown")?;
            let len = format.stored_rows(frame.height) * u64::from(frame.row_stride);
            check_image(
                &image,
                camera,
                encoding_of(format),
                (frame.width, frame.height, frame.row_stride),
                len,
            )?;
            images[camera.index()] = Some(image.data.to_vec());
            if let [Some(_), Some(_)] = images {
                let Some(Pending::Pair { header, images }) = self.pending_pair.take() else {
                    unreachable!("matched above")
                };
                let [Some(cam120), Some(cam60)] = images else {
                    unreachable!("both checked")
                };
                return Ok(Some(Recorded::FramePair(RecordedPair {
                    header,
                    images: [cam120, cam60],
                })));
            }
            return Ok(None);
        }
        if let Some(camera) = camera_of(topic, "/labels/header") {
            let wire = wire_bytes(data)?;
            let header = LabelMapHeader::from_bytes(&wire).ok_or_else(|| {
                format!(
                    "`wire` is {} bytes, a label map header {}",
                    wire.len(),
                    LabelMapHeader::SIZE
                )
            })?;
            let len = header.width as usize * header.height as usize;
            let geometry = header
                .validate(len)
                .map_err(|error| format!("the header is not valid: {error}"))?;
            if geometry.camera != camera {
                return Err(format!("a {} header on {camera}'s topic", geometry.camera));
            }
            self.pending_labels[camera.index()] = Some(Pending::Labels { header });
            return Ok(None);
        }
        if let Some(camera) = camera_of(topic, "/labels") {
            let Some(Pending::Labels { header }) = self.pending_labels[camera.index()].take()
            else {
                return Err("a label map without its header before it".to_owned());
            };
            let image =
                RawImage::decode(data).map_err(|error| format!("not a RawImage: {error}"))?;
            let (width, height) = (header.width, header.height);
            check_image(
                &image,
                camera,
                "mono8",
                (width, height, width),
                u64::from(width) * u64::from(height),
            )?;
            return Ok(Some(Recorded::LabelMap(RecordedLabelMap {
                header,
                labels: image.data.to_vec(),
            })));
        }
        // Colour views and topics of other writers.
        Ok(None)
    }
}

impl<R: Read> Iterator for RecordingReader<R> {
    type Item = Result<Recorded, RecordingReadError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            let message = match self.messages.next()? {
                Ok(message) => message,
                Err(error) => return Some(Err(error.into())),
            };
            let index = self.index;
            self.index += 1;
            match self.take(&message) {
                Ok(Some(recorded)) => return Some(Ok(recorded)),
                Ok(None) => {}
                Err(problem) => {
                    return Some(Err(RecordingReadError::Message {
                        index,
                        topic: message.channel.topic.clone(),
                        problem,
                    }));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests;
