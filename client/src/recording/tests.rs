use std::io::Cursor;

use semshare_proto::{
    CameraFrame, CameraId, FramePairHeader, InferenceMode, LABEL_MAP_MAGIC, LABEL_MAP_VERSION,
    LabelFlags, LabelMapHeader, PixelFormat, RigName,
};

use super::*;

/// A pair: CAM-120 RGB 4×2 with padded rows (stride 16) at 0, CAM-60 NV12 2×2 at 64.
fn frame_pair(sequence: u64) -> (FramePairHeader, Vec<u8>) {
    let cam120 = CameraFrame {
        capture_timestamp_ns: 1_000 + sequence,
        image_offset: 0,
        width: 4,
        height: 2,
        row_stride: 16,
        pixel_format: PixelFormat::Rgb8.code(),
    };
    let cam60 = CameraFrame {
        capture_timestamp_ns: 1_100 + sequence,
        image_offset: 64,
        width: 2,
        height: 2,
        row_stride: 2,
        pixel_format: PixelFormat::Nv12.code(),
    };
    let header = FramePairHeader::new(sequence, 0xca11, [cam120, cam60]);
    let payload = (0..64 + 6)
        .map(|i| (i as u64 * 7 + sequence) as u8)
        .collect();
    (header, payload)
}

fn label_map(sequence: u64, camera: CameraId) -> (LabelMapHeader, Vec<u8>) {
    let header = LabelMapHeader {
        magic: LABEL_MAP_MAGIC,
        version: LABEL_MAP_VERSION,
        sequence,
        capture_timestamp_ns: 1_000 + sequence,
        receive_timestamp_ns: 2_000,
        inference_start_timestamp_ns: 2_001,
        publish_timestamp_ns: 2_010,
        model_id: 0xfeed_beef_0123_4567,
        camera_id: camera.code(),
        width: 3,
        height: 2,
        class_table_id: CLASS_TABLE_ID,
        mode: InferenceMode::LooselyCoupled.code(),
        flags: LabelFlags::SHARING_SKIPPED.0,
        branch_end_timestamp_ns: 2_005,
        join_end_timestamp_ns: 2_008,
    };
    let labels = (0..6).map(|i| ((i + sequence) % 6) as u8).collect();
    (header, labels)
}

fn record(write: impl FnOnce(&mut RecordingWriter<Cursor<Vec<u8>>>)) -> Vec<u8> {
    let mut writer =
        RecordingWriter::new(Cursor::new(Vec::new()), &RigName::new("test").unwrap()).unwrap();
    write(&mut writer);
    writer.finish().unwrap().0.into_inner()
}

fn read_all(bytes: &[u8]) -> Result<Vec<Recorded>, RecordingReadError> {
    RecordingReader::new(bytes).collect()
}

#[test]
fn frame_pairs_and_label_maps_read_back_as_written() {
    let mut expected = Vec::new();
    let bytes = record(|writer| {
        for sequence in 1..=3 {
            let (header, payload) = frame_pair(sequence);
            writer.write_frame_pair(&header, &payload).unwrap();
            // CAM-120's rows are kept with their padding (2 rows of stride 16), CAM-60's NV12
            // with its chroma row.
            expected.push(Recorded::FramePair(RecordedPair {
                header,
                images: [payload[..32].to_vec(), payload[64..70].to_vec()],
            }));
            for camera in CameraId::ALL {
                let (header, labels) = label_map(sequence, camera);
                writer.write_label_map(&header, &labels).unwrap();
                expected.push(Recorded::LabelMap(RecordedLabelMap { header, labels }));
            }
        }
        assert_eq!(writer.counts().frame_pairs, 3, "{:?}", writer.counts());
        assert_eq!(writer.counts().label_maps, [3, 3]);
    });
    assert_eq!(read_all(&bytes).unwrap(), expected);
}

#[test]
fn the_file_has_a_summary_with_every_channel() {
    let bytes = record(|writer| {
        let (header, payload) = frame_pair(7);
        writer.write_frame_pair(&header, &payload).unwrap();
        let (header, labels) = label_map(7, CameraId::Cam60);
        writer.write_label_map(&header, &labels).unwrap();
    });
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
    let mut topics: Vec<&str> = summary
        .channels
        .values()
        .map(|c| c.topic.as_str())
        .collect();
    topics.sort_unstable();
    assert_eq!(
        topics,
        [
            "/cam120/image",
            "/cam60/image",
            "/cam60/labels",
            "/cam60/labels/color",
            "/cam60/labels/header",
            "/frames/header"
        ]
    );
    let stats = summary.stats.expect("statistics");
    assert_eq!(stats.message_count, 6);
    let labels = summary
        .channels
        .values()
        .find(|c| c.topic == "/cam60/labels")
        .unwrap();
    assert_eq!(labels.metadata["model_id"], "0xfeedbeef01234567");
    assert_eq!(labels.metadata["mode"], "loosely");
    assert!(labels.metadata["class_table"].contains("\"person\""));
    assert_eq!(labels.schema.as_ref().unwrap().name, RAW_IMAGE_SCHEMA);
}

#[test]
fn an_invalid_pair_is_refused_and_not_written() {
    let bytes = record(|writer| {
        let (mut header, payload) = frame_pair(1);
        header.cameras[1].image_offset = 1 << 20;
        let error = writer.write_frame_pair(&header, &payload).unwrap_err();
        assert!(
            error.to_string().contains("frame pair 1 is not valid"),
            "{error}"
        );
        assert_eq!(writer.counts(), RecordingCounts::default());
    });
    assert_eq!(read_all(&bytes).unwrap(), []);
}

#[test]
fn a_damaged_recording_is_a_named_error() {
    let bytes = record(|writer| {
        let (header, payload) = frame_pair(1);
        writer.write_frame_pair(&header, &payload).unwrap();
    });
    // Not MCAP at all.
    let error = read_all(b"not an mcap file").unwrap_err();
    assert!(
        error.to_string().contains("not a readable MCAP file"),
        "{error}"
    );
    // Cut short inside the data.
    let error = read_all(&bytes[..bytes.len() / 2]).unwrap_err();
    assert!(
        error.to_string().contains("not a readable MCAP file"),
        "{error}"
    );
}

/// A message written by hand: topic, message encoding, data.
type HandMessage<'a> = (&'a str, &'a str, Vec<u8>);

/// Messages written by hand onto the recording's topics, to reach the reader's checks.
fn hand_written(messages: &[HandMessage<'_>]) -> Vec<u8> {
    let mut writer = mcap::Writer::new(Cursor::new(Vec::new())).unwrap();
    for (sequence, (topic, encoding, data)) in messages.iter().enumerate() {
        let channel = writer
            .add_channel(0, topic, encoding, &BTreeMap::new())
            .unwrap();
        writer
            .write_to_known_channel(
                &MessageHeader {
                    channel_id: channel,
                    sequence: sequence as u32,
                    log_time: 0,
                    publish_time: 0,
                },
                data,
            )
            .unwrap();
    }
    writer.finish().unwrap();
    writer.into_inner().into_inner()
}

#[test]
fn messages_that_do_not_fit_the_layout_are_named() {
    let (header, payload) = frame_pair(1);
    let header_json = frame_header_json(&header).to_string().into_bytes();
    let image = |width: u32, data: &[u8]| {
        let mut bytes = Vec::new();
        RawImage {
            timestamp_ns: 0,
            frame_id: "cam120",
            width,
            height: 2,
            encoding: "rgb8",
            step: 16,
            data,
        }
        .encode(&mut bytes);
        bytes
    };
    let cases: Vec<(Vec<HandMessage<'_>>, &str)> = vec![
        (
            vec![("/cam120/image", "protobuf", image(4, &payload[..32]))],
            "message 0 on /cam120/image: an image without its frame pair header",
        ),
        (
            vec![("/frames/header", "json", b"{".to_vec())],
            "message 0 on /frames/header: not JSON",
        ),
        (
            vec![("/frames/header", "json", b"{\"wire\": \"abc\"}".to_vec())],
            "odd number of hex digits",
        ),
        (
            vec![("/frames/header", "json", b"{\"wire\": \"00\"}".to_vec())],
            "`wire` is 1 bytes, a frame pair header 88",
        ),
        (
            vec![
                ("/frames/header", "json", header_json.clone()),
                ("/cam120/image", "protobuf", image(5, &payload[..32])),
            ],
            "message 1 on /cam120/image: 5x2 with step 16, the header says 4x2 with step 16",
        ),
        (
            vec![
                ("/frames/header", "json", header_json.clone()),
                ("/cam120/image", "protobuf", image(4, &payload[..31])),
            ],
            "31 bytes of data, the header's geometry needs 32",
        ),
        (
            vec![
                ("/frames/header", "json", header_json.clone()),
                ("/cam120/image", "protobuf", vec![0x0b]),
            ],
            "not a RawImage: field 1 has wire type 3",
        ),
        (
            vec![
                ("/frames/header", "json", header_json.clone()),
                ("/frames/header", "json", header_json.clone()),
            ],
            "message 1 on /frames/header: a header for pair 1 before both images of pair 1",
        ),
        (
            vec![("/cam60/labels", "protobuf", image(4, &payload[..32]))],
            "a label map without its header",
        ),
    ];
    for (messages, expected) in cases {
        let error = read_all(&hand_written(&messages)).unwrap_err().to_string();
        assert!(
            error.contains(expected),
            "expected {expected:?} in {error:?}"
        );
    }
}

#[test]
fn header_json_names_every_field() {
    let (header, _) = label_map(9, CameraId::Cam120);
    let json = label_header_json(&header);
    assert_eq!(json["camera"], "cam120");
    assert_eq!(json["mode"], "loosely");
    assert_eq!(json["flag_names"], serde_json::json!(["sharing_skipped"]));
    assert_eq!(json["join_end_timestamp_ns"], 2_008);
    let (header, _) = frame_pair(9);
    let json = frame_header_json(&header);
    assert_eq!(json["cam60"]["pixel_format"], "NV12");
    assert_eq!(json["calibration_id"], "0x000000000000ca11");
    assert_eq!(
        json["wire"].as_str().unwrap().len(),
        2 * FramePairHeader::SIZE
    );
}
