//! The samples on the network: one key per stream, named like the shared-memory service it
//! mirrors, and a payload that is the contract's header bytes followed by the data bytes,
//! exactly as in shared memory (`proto/README.md`, "Over the network").
//!
//! A sample from the network is untrusted input: [`decode`] checks it with the same
//! validation the daemon and the planners use before anything is published.

use semshare_proto::{
    BridgeStream, CameraId, FramePairHeader, FrameValidationError, LabelMapHeader,
    LabelMapValidationError, RigLimits, RigName, ValidatedFramePair, frames_service_name,
    labels_service_name,
};

/// The key of `stream`: the name of the shared-memory service it mirrors
/// (`semshare/<rig>/labels/cam120`, `…/cam60`, `semshare/<rig>/frames`).
pub fn key(rig: &RigName, stream: BridgeStream) -> String {
    match stream {
        BridgeStream::Labels(camera) => labels_service_name(rig, camera),
        BridgeStream::Frames => frames_service_name(rig),
    }
}

/// The schema of the samples of `stream` (Zenoh encoding `application/octet-stream;<schema>`):
/// the iceoryx2 type name of the header that starts the payload.
pub fn schema(stream: BridgeStream) -> &'static str {
    match stream {
        BridgeStream::Labels(_) => "semshare.LabelMapHeader.v2",
        BridgeStream::Frames => "semshare.FramePairHeader.v1",
    }
}

/// Bytes of the header that starts a sample of `stream`.
pub const fn header_len(stream: BridgeStream) -> usize {
    match stream {
        BridgeStream::Labels(_) => LabelMapHeader::SIZE,
        BridgeStream::Frames => FramePairHeader::SIZE,
    }
}

/// `header` followed by `data`: the wire form of a sample, in one allocation of its size (the
/// network takes it: it is not reused).
pub fn encode(header: &[u8], data: &[u8]) -> Vec<u8> {
    let mut bytes = Vec::with_capacity(header.len() + data.len());
    bytes.extend_from_slice(header);
    bytes.extend_from_slice(data);
    bytes
}

/// A sample that passed [`decode`].
#[derive(Debug)]
pub enum Decoded<'a> {
    /// A label map: its header and `width·height` class indices.
    LabelMap {
        /// The header, as sent.
        header: LabelMapHeader,
        /// The class indices.
        labels: &'a [u8],
    },
    /// A frame pair: its header and the payload holding both images.
    FramePair {
        /// The header, as sent.
        header: FramePairHeader,
        /// The payload the header's offsets point into.
        payload: &'a [u8],
        /// What validation found.
        validated: ValidatedFramePair,
    },
}

/// Why a sample was refused.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// The sample is shorter than the header its stream starts with.
    #[error("{stream} sample of {len} bytes is shorter than its {header_len}-byte header")]
    TooShort {
        /// The stream (the key it arrived on).
        stream: BridgeStream,
        /// Bytes in the sample.
        len: usize,
        /// Bytes of the header.
        header_len: usize,
    },
    /// The encoding names another schema than the stream's.
    #[error("{stream} sample has encoding {found:?}; expected application/octet-stream;{expected}")]
    WrongSchema {
        /// The stream.
        stream: BridgeStream,
        /// The encoding as received.
        found: String,
        /// The stream's schema.
        expected: &'static str,
    },
    /// The label map's header failed [`LabelMapHeader::validate`].
    #[error("{stream} sample (sequence {sequence}): {error}")]
    LabelMap {
        /// The stream.
        stream: BridgeStream,
        /// `sequence` as written (untrusted).
        sequence: u64,
        /// The failed check.
        error: LabelMapValidationError,
    },
    /// A valid label map of another camera than the key's.
    #[error("a {found} label map arrived on the {camera} key")]
    WrongCamera {
        /// The key's camera.
        camera: CameraId,
        /// The camera in the header.
        found: CameraId,
    },
    /// The frame pair's header failed [`FramePairHeader::validate`].
    #[error("frames sample (sequence {sequence}): {error}")]
    FramePair {
        /// `sequence` as written (untrusted).
        sequence: u64,
        /// The failed check.
        error: FrameValidationError,
    },
}

/// Checks a sample of `stream` and splits it into header and data.
///
/// Label maps: [`LabelMapHeader::validate`] on the rest of the sample and the key's camera.
/// Frame pairs: [`FramePairHeader::validate`], with the dimensions the header states as the
/// rig's (the bridge does not know the daemon's configuration: the daemon checks those itself)
/// and every format accepted.
pub fn decode(stream: BridgeStream, bytes: &[u8]) -> Result<Decoded<'_>, WireError> {
    let header_len = header_len(stream);
    if bytes.len() < header_len {
        return Err(WireError::TooShort {
            stream,
            len: bytes.len(),
            header_len,
        });
    }
    let (header_bytes, data) = bytes.split_at(header_len);
    match stream {
        BridgeStream::Labels(camera) => {
            let header =
                LabelMapHeader::from_bytes(header_bytes).expect("split at the header's size");
            let geometry = header
                .validate(data.len())
                .map_err(|error| WireError::LabelMap {
                    stream,
                    sequence: header.sequence,
                    error,
                })?;
            if geometry.camera != camera {
                return Err(WireError::WrongCamera {
                    camera,
                    found: geometry.camera,
                });
            }
            Ok(Decoded::LabelMap {
                header,
                labels: data,
            })
        }
        BridgeStream::Frames => {
            let header =
                FramePairHeader::from_bytes(header_bytes).expect("split at the header's size");
            let size = |camera: CameraId| {
                let frame = header.camera(camera);
                (frame.width, frame.height)
            };
            let limits = RigLimits::new(size(CameraId::Cam120), size(CameraId::Cam60));
            let validated =
                header
                    .validate(data.len(), &limits)
                    .map_err(|error| WireError::FramePair {
                        sequence: header.sequence,
                        error,
                    })?;
            Ok(Decoded::FramePair {
                header,
                payload: data,
                validated,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use semshare_proto::{
        CLASS_TABLE_ID, CameraFrame, InferenceMode, LABEL_MAP_MAGIC, LABEL_MAP_VERSION, PixelFormat,
    };

    use super::*;

    fn label_header(camera: CameraId, width: u32, height: u32) -> LabelMapHeader {
        LabelMapHeader {
            magic: LABEL_MAP_MAGIC,
            version: LABEL_MAP_VERSION,
            sequence: 42,
            capture_timestamp_ns: 1,
            receive_timestamp_ns: 2,
            inference_start_timestamp_ns: 3,
            publish_timestamp_ns: 6,
            model_id: 0xABCD,
            camera_id: camera.code(),
            width,
            height,
            class_table_id: CLASS_TABLE_ID,
            mode: InferenceMode::LooselyCoupled.code(),
            flags: 0,
            branch_end_timestamp_ns: 4,
            join_end_timestamp_ns: 5,
        }
    }

    fn label_sample(header: &LabelMapHeader, labels: &[u8]) -> Vec<u8> {
        encode(&header.to_bytes(), labels)
    }

    #[test]
    fn a_label_map_round_trips_byte_for_byte() {
        let header = label_header(CameraId::Cam60, 4, 3);
        let labels: Vec<u8> = (0..12).map(|i| i % 6).collect();
        let bytes = label_sample(&header, &labels);
        assert_eq!(bytes.len(), 96 + 12);
        match decode(BridgeStream::Labels(CameraId::Cam60), &bytes).unwrap() {
            Decoded::LabelMap {
                header: decoded,
                labels: decoded_labels,
            } => {
                assert_eq!(decoded, header);
                assert_eq!(decoded_labels, &labels[..]);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn malformed_label_maps_name_what_is_wrong() {
        let stream = BridgeStream::Labels(CameraId::Cam120);
        assert_eq!(
            decode(stream, &[0; 95]).unwrap_err(),
            WireError::TooShort {
                stream,
                len: 95,
                header_len: 96
            }
        );
        let header = label_header(CameraId::Cam120, 4, 3);
        let short = label_sample(&header, &[0; 11]);
        assert!(matches!(
            decode(stream, &short),
            Err(WireError::LabelMap {
                error: LabelMapValidationError::PayloadLengthMismatch {
                    payload_len: 11,
                    expected_len: 12
                },
                ..
            })
        ));
        let mut garbage = label_sample(&header, &[0; 12]);
        garbage[0] ^= 0xFF;
        assert!(matches!(
            decode(stream, &garbage),
            Err(WireError::LabelMap {
                error: LabelMapValidationError::BadMagic { .. },
                ..
            })
        ));
        let other = label_sample(&label_header(CameraId::Cam60, 4, 3), &[0; 12]);
        assert_eq!(
            decode(stream, &other).unwrap_err(),
            WireError::WrongCamera {
                camera: CameraId::Cam120,
                found: CameraId::Cam60
            }
        );
    }

    fn frame(offset: u64, width: u32, height: u32) -> CameraFrame {
        CameraFrame {
            capture_timestamp_ns: 10,
            image_offset: offset,
            width,
            height,
            row_stride: 3 * width,
            pixel_format: PixelFormat::Rgb8.code(),
        }
    }

    #[test]
    fn frame_pairs_are_validated_as_the_daemon_does() {
        let header = FramePairHeader::new(7, 0, [frame(0, 4, 2), frame(64, 2, 2)]);
        let payload = vec![9u8; 64 + 12];
        let mut bytes = encode(&header.to_bytes(), &payload);
        match decode(BridgeStream::Frames, &bytes).unwrap() {
            Decoded::FramePair {
                header: decoded,
                payload: decoded_payload,
                validated,
            } => {
                assert_eq!(decoded, header);
                assert_eq!(decoded_payload, &payload[..]);
                assert_eq!(validated.sequence(), 7);
            }
            other => panic!("{other:?}"),
        }
        // The CAM-60 image reaches past the payload's end.
        bytes.truncate(bytes.len() - 1);
        assert!(matches!(
            decode(BridgeStream::Frames, &bytes),
            Err(WireError::FramePair {
                error: FrameValidationError::ImageOutOfBounds { .. },
                ..
            })
        ));
        // Overlapping images.
        let overlapping = FramePairHeader::new(8, 0, [frame(0, 4, 2), frame(8, 2, 2)]);
        bytes = encode(&overlapping.to_bytes(), &payload);
        assert!(matches!(
            decode(BridgeStream::Frames, &bytes),
            Err(WireError::FramePair {
                error: FrameValidationError::ImagesOverlap { .. },
                ..
            })
        ));
        // Zero-sized and oversized images are refused before any size arithmetic.
        let empty = FramePairHeader::new(9, 0, [frame(0, 0, 2), frame(64, 2, 2)]);
        bytes = encode(&empty.to_bytes(), &payload);
        assert!(decode(BridgeStream::Frames, &bytes).is_err());
        let huge = FramePairHeader::new(9, 0, [frame(0, 9000, 2), frame(64, 2, 2)]);
        bytes = encode(&huge.to_bytes(), &payload);
        assert!(decode(BridgeStream::Frames, &bytes).is_err());
    }

    #[test]
    fn keys_are_the_service_names() {
        let rig = RigName::new("car1").unwrap();
        assert_eq!(
            key(&rig, BridgeStream::Labels(CameraId::Cam120)),
            "semshare/car1/labels/cam120"
        );
        assert_eq!(key(&rig, BridgeStream::Frames), "semshare/car1/frames");
    }
}
