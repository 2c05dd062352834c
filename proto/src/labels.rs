//! The labels services: one per camera, a class index per pixel for each processed frame pair.

use core::mem::{offset_of, size_of};

use iceoryx2::prelude::ZeroCopySend;

use crate::camera::CameraId;
use crate::frame::MAX_IMAGE_DIMENSION;
use crate::{read_u32, read_u64, write_u32, write_u64};

/// [`LabelMapHeader::magic`]: the ASCII bytes `SSLM` read as a little-endian `u32`.
pub const LABEL_MAP_MAGIC: u32 = u32::from_le_bytes(*b"SSLM");
/// [`LabelMapHeader::version`] of this layout.
pub const LABEL_MAP_VERSION: u32 = 2;
/// [`LabelMapHeader::class_table_id`] of the six-class table [`CLASSES`].
pub const CLASS_TABLE_ID: u32 = 1;

/// A semantic class; the discriminant is the `u8` written per pixel.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Class {
    /// Everything else.
    Background = 0,
    /// Drivable road surface.
    Road = 1,
    /// Pedestrians.
    Person = 2,
    /// Cars, vans, trucks, buses.
    Car = 3,
    /// Barriers, walls, fences, poles.
    Barrier = 4,
    /// Bicycles and motorcycles with or without riders.
    Cycle = 5,
}

/// The class table [`CLASS_TABLE_ID`], in index order.
pub const CLASSES: [Class; 6] = [
    Class::Background,
    Class::Road,
    Class::Person,
    Class::Car,
    Class::Barrier,
    Class::Cycle,
];

impl Class {
    /// The per-pixel label value.
    pub const fn index(self) -> u8 {
        self as u8
    }

    /// The class with label value `index`, if any.
    pub const fn from_index(index: u8) -> Option<Class> {
        if index as usize >= CLASSES.len() {
            return None;
        }
        Some(CLASSES[index as usize])
    }

    /// The lower-case name (`background`, `road`, `person`, `car`, `barrier`, `cycle`).
    pub const fn name(self) -> &'static str {
        match self {
            Class::Background => "background",
            Class::Road => "road",
            Class::Person => "person",
            Class::Car => "car",
            Class::Barrier => "barrier",
            Class::Cycle => "cycle",
        }
    }

    /// The display colour (R, G, B), Cityscapes-style.
    pub const fn color(self) -> [u8; 3] {
        match self {
            Class::Background => [0, 0, 0],
            Class::Road => [128, 64, 128],
            Class::Person => [220, 20, 60],
            Class::Car => [0, 0, 142],
            Class::Barrier => [153, 153, 153],
            Class::Cycle => [119, 11, 32],
        }
    }
}

/// Which network structure produced a label map.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum InferenceMode {
    /// The segmentation network run independently on both cameras, no sharing.
    Baseline = 1,
    /// Semantics sharing with a complete optical-flow network.
    LooselyCoupled = 2,
    /// Semantics sharing with the flow network reusing the segmentation feature pyramid.
    TightlyCoupled = 3,
}

impl InferenceMode {
    /// The stable wire code.
    pub const fn code(self) -> u32 {
        self as u32
    }

    /// The mode with wire code `code`, if any.
    pub const fn from_code(code: u32) -> Option<InferenceMode> {
        match code {
            1 => Some(InferenceMode::Baseline),
            2 => Some(InferenceMode::LooselyCoupled),
            3 => Some(InferenceMode::TightlyCoupled),
            _ => None,
        }
    }

    /// The name used in configuration and logs (`baseline`, `loosely`, `tightly`).
    pub const fn name(self) -> &'static str {
        match self {
            InferenceMode::Baseline => "baseline",
            InferenceMode::LooselyCoupled => "loosely",
            InferenceMode::TightlyCoupled => "tightly",
        }
    }
}

/// The bit set in [`LabelMapHeader::flags`]. Clients ignore bits they do not know.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub struct LabelFlags(pub u32);

impl LabelFlags {
    /// Bit 0: the map is less accurate than the mode promises (the daemon fell behind and took a
    /// cheaper path); a planner may weigh it down.
    pub const DEGRADED: LabelFlags = LabelFlags(1 << 0);
    /// Bit 1: this camera's map was computed without the other camera's semantics.
    pub const SHARING_SKIPPED: LabelFlags = LabelFlags(1 << 1);
    /// Bit 2: the frame pair was older than the daemon's staleness limit when inference started.
    pub const STALE_INPUT: LabelFlags = LabelFlags(1 << 2);

    /// Whether every bit of `other` is set.
    pub const fn contains(self, other: LabelFlags) -> bool {
        self.0 & other.0 == other.0
    }

    /// The union of both sets.
    pub const fn union(self, other: LabelFlags) -> LabelFlags {
        LabelFlags(self.0 | other.0)
    }
}

/// The user header of a labels service (96 bytes, align 8); the payload is `[u8]` of
/// `width·height` class indices, row-major, row stride = `width`.
///
/// The daemon's five stamps are non-decreasing: `receive ≤ inference_start ≤ branch_end ≤
/// join_end ≤ publish`, and in a sharing mode `join_end` is at or after both cameras'
/// `branch_end` of the pair.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("semshare.LabelMapHeader.v2")]
pub struct LabelMapHeader {
    /// [`LABEL_MAP_MAGIC`].
    pub magic: u32,
    /// [`LABEL_MAP_VERSION`].
    pub version: u32,
    /// `sequence` of the frame pair the map was computed from.
    pub sequence: u64,
    /// The image's capture time, copied from the frame pair, ns of `CLOCK_MONOTONIC`.
    pub capture_timestamp_ns: u64,
    /// When the daemon took the frame pair from the frames service, ns of `CLOCK_MONOTONIC`.
    pub receive_timestamp_ns: u64,
    /// When this camera's branch started on the frame pair, ns of `CLOCK_MONOTONIC`.
    pub inference_start_timestamp_ns: u64,
    /// When the daemon published this map, ns of `CLOCK_MONOTONIC` (just before `send`).
    pub publish_timestamp_ns: u64,
    /// Identifies the weights: the first 8 bytes, little-endian, of the SHA-256 of the weights file.
    pub model_id: u64,
    /// The [`CameraId`] code.
    pub camera_id: u32,
    /// Label map columns (the camera's image width).
    pub width: u32,
    /// Label map rows (the camera's image height).
    pub height: u32,
    /// The class table the indices refer to ([`CLASS_TABLE_ID`]).
    pub class_table_id: u32,
    /// The [`InferenceMode`] code.
    pub mode: u32,
    /// [`LabelFlags`] bits.
    pub flags: u32,
    /// When this camera's branch finished its own network on the frame pair, ns of
    /// `CLOCK_MONOTONIC`.
    pub branch_end_timestamp_ns: u64,
    /// When the join stage finished the pair's sharing and fusion (both final logit maps
    /// ready, before the label maps are written), ns of `CLOCK_MONOTONIC`; equal to
    /// `branch_end_timestamp_ns` in the baseline, which shares nothing.
    pub join_end_timestamp_ns: u64,
}

impl LabelMapHeader {
    /// Size in bytes of the wire form.
    pub const SIZE: usize = size_of::<LabelMapHeader>();

    /// The header whose wire form is `bytes`; `None` unless `bytes` is exactly
    /// [`LabelMapHeader::SIZE`] long.
    pub fn from_bytes(bytes: &[u8]) -> Option<LabelMapHeader> {
        if bytes.len() != Self::SIZE {
            return None;
        }
        Some(LabelMapHeader {
            magic: read_u32(bytes, offset_of!(LabelMapHeader, magic)),
            version: read_u32(bytes, offset_of!(LabelMapHeader, version)),
            sequence: read_u64(bytes, offset_of!(LabelMapHeader, sequence)),
            capture_timestamp_ns: read_u64(bytes, offset_of!(LabelMapHeader, capture_timestamp_ns)),
            receive_timestamp_ns: read_u64(bytes, offset_of!(LabelMapHeader, receive_timestamp_ns)),
            inference_start_timestamp_ns: read_u64(
                bytes,
                offset_of!(LabelMapHeader, inference_start_timestamp_ns),
            ),
            publish_timestamp_ns: read_u64(bytes, offset_of!(LabelMapHeader, publish_timestamp_ns)),
            model_id: read_u64(bytes, offset_of!(LabelMapHeader, model_id)),
            camera_id: read_u32(bytes, offset_of!(LabelMapHeader, camera_id)),
            width: read_u32(bytes, offset_of!(LabelMapHeader, width)),
            height: read_u32(bytes, offset_of!(LabelMapHeader, height)),
            class_table_id: read_u32(bytes, offset_of!(LabelMapHeader, class_table_id)),
            mode: read_u32(bytes, offset_of!(LabelMapHeader, mode)),
            flags: read_u32(bytes, offset_of!(LabelMapHeader, flags)),
            branch_end_timestamp_ns: read_u64(
                bytes,
                offset_of!(LabelMapHeader, branch_end_timestamp_ns),
            ),
            join_end_timestamp_ns: read_u64(
                bytes,
                offset_of!(LabelMapHeader, join_end_timestamp_ns),
            ),
        })
    }

    /// The wire form: little-endian fields at the documented offsets.
    pub fn to_bytes(&self) -> [u8; Self::SIZE] {
        let mut bytes = [0u8; Self::SIZE];
        let b = &mut bytes;
        write_u32(b, offset_of!(LabelMapHeader, magic), self.magic);
        write_u32(b, offset_of!(LabelMapHeader, version), self.version);
        write_u64(b, offset_of!(LabelMapHeader, sequence), self.sequence);
        write_u64(
            b,
            offset_of!(LabelMapHeader, capture_timestamp_ns),
            self.capture_timestamp_ns,
        );
        write_u64(
            b,
            offset_of!(LabelMapHeader, receive_timestamp_ns),
            self.receive_timestamp_ns,
        );
        write_u64(
            b,
            offset_of!(LabelMapHeader, inference_start_timestamp_ns),
            self.inference_start_timestamp_ns,
        );
        write_u64(
            b,
            offset_of!(LabelMapHeader, publish_timestamp_ns),
            self.publish_timestamp_ns,
        );
        write_u64(b, offset_of!(LabelMapHeader, model_id), self.model_id);
        write_u32(b, offset_of!(LabelMapHeader, camera_id), self.camera_id);
        write_u32(b, offset_of!(LabelMapHeader, width), self.width);
        write_u32(b, offset_of!(LabelMapHeader, height), self.height);
        write_u32(
            b,
            offset_of!(LabelMapHeader, class_table_id),
            self.class_table_id,
        );
        write_u32(b, offset_of!(LabelMapHeader, mode), self.mode);
        write_u32(b, offset_of!(LabelMapHeader, flags), self.flags);
        write_u64(
            b,
            offset_of!(LabelMapHeader, branch_end_timestamp_ns),
            self.branch_end_timestamp_ns,
        );
        write_u64(
            b,
            offset_of!(LabelMapHeader, join_end_timestamp_ns),
            self.join_end_timestamp_ns,
        );
        bytes
    }

    /// The flags as a set.
    pub fn label_flags(&self) -> LabelFlags {
        LabelFlags(self.flags)
    }

    /// Checks the header against the payload length, for clients: magic, version, camera id,
    /// dimensions, class table, mode and that the payload holds exactly `width·height` bytes.
    pub fn validate(
        &self,
        payload_len: usize,
    ) -> Result<LabelMapGeometry, LabelMapValidationError> {
        if self.magic != LABEL_MAP_MAGIC {
            return Err(LabelMapValidationError::BadMagic { found: self.magic });
        }
        if self.version != LABEL_MAP_VERSION {
            return Err(LabelMapValidationError::UnsupportedVersion {
                found: self.version,
                supported: LABEL_MAP_VERSION,
            });
        }
        let Some(camera) = CameraId::from_code(self.camera_id) else {
            return Err(LabelMapValidationError::UnknownCamera {
                code: self.camera_id,
            });
        };
        let (width, height) = (self.width, self.height);
        if width == 0 || height == 0 || width > MAX_IMAGE_DIMENSION || height > MAX_IMAGE_DIMENSION
        {
            return Err(LabelMapValidationError::BadDimensions { width, height });
        }
        if self.class_table_id != CLASS_TABLE_ID {
            return Err(LabelMapValidationError::UnknownClassTable {
                found: self.class_table_id,
            });
        }
        let Some(mode) = InferenceMode::from_code(self.mode) else {
            return Err(LabelMapValidationError::UnknownMode { code: self.mode });
        };
        // Both dimensions are at most 8192, so the product fits any usize of 32 bits or more.
        let expected_len = width as usize * height as usize;
        if payload_len != expected_len {
            return Err(LabelMapValidationError::PayloadLengthMismatch {
                payload_len,
                expected_len,
            });
        }
        Ok(LabelMapGeometry {
            camera,
            mode,
            width: width as usize,
            height: height as usize,
        })
    }
}

/// A label map header that passed [`LabelMapHeader::validate`]: the payload holds
/// `width·height` class indices, pixel `(x, y)` at `y·width + x`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LabelMapGeometry {
    /// The camera the map belongs to.
    pub camera: CameraId,
    /// The mode that computed it.
    pub mode: InferenceMode,
    /// Columns (also the row stride in bytes).
    pub width: usize,
    /// Rows.
    pub height: usize,
}

/// Why [`LabelMapHeader::validate`] rejected a label map.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum LabelMapValidationError {
    /// `magic` is not [`LABEL_MAP_MAGIC`].
    #[error("magic is {found:#010x}, expected {LABEL_MAP_MAGIC:#010x} (\"SSLM\")")]
    BadMagic {
        /// The value in the header.
        found: u32,
    },
    /// `version` is not [`LABEL_MAP_VERSION`].
    #[error("version is {found}, this client supports {supported}")]
    UnsupportedVersion {
        /// The value in the header.
        found: u32,
        /// The version this crate implements.
        supported: u32,
    },
    /// `camera_id` is no [`CameraId`] code.
    #[error("camera_id {code} is not a known camera")]
    UnknownCamera {
        /// The value in the header.
        code: u32,
    },
    /// `width` or `height` is zero or above [`MAX_IMAGE_DIMENSION`].
    #[error("label map {width}×{height} is empty or exceeds {MAX_IMAGE_DIMENSION}")]
    BadDimensions {
        /// `width` in the header.
        width: u32,
        /// `height` in the header.
        height: u32,
    },
    /// `class_table_id` is not [`CLASS_TABLE_ID`].
    #[error("class_table_id is {found}, this client knows {CLASS_TABLE_ID}")]
    UnknownClassTable {
        /// The value in the header.
        found: u32,
    },
    /// `mode` is no [`InferenceMode`] code.
    #[error("mode {code} is not a known inference mode")]
    UnknownMode {
        /// The value in the header.
        code: u32,
    },
    /// The payload does not hold exactly `width·height` bytes.
    #[error("payload has {payload_len} B, width·height is {expected_len} B")]
    PayloadLengthMismatch {
        /// Bytes in the payload.
        payload_len: usize,
        /// `width·height`.
        expected_len: usize,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    fn good_header() -> LabelMapHeader {
        LabelMapHeader {
            magic: LABEL_MAP_MAGIC,
            version: LABEL_MAP_VERSION,
            sequence: 7,
            capture_timestamp_ns: 10,
            receive_timestamp_ns: 20,
            inference_start_timestamp_ns: 30,
            publish_timestamp_ns: 40,
            model_id: 0xfeed,
            camera_id: CameraId::Cam60.code(),
            width: 8,
            height: 4,
            class_table_id: CLASS_TABLE_ID,
            mode: InferenceMode::TightlyCoupled.code(),
            flags: LabelFlags::DEGRADED.0,
            branch_end_timestamp_ns: 35,
            join_end_timestamp_ns: 38,
        }
    }

    #[test]
    fn class_table_matches_the_palette() {
        for (index, class) in CLASSES.into_iter().enumerate() {
            assert_eq!(class.index() as usize, index);
            assert_eq!(Class::from_index(index as u8), Some(class));
        }
        assert_eq!(Class::from_index(6), None);
        assert_eq!(Class::Road.color(), [128, 64, 128]);
        assert_eq!(Class::Cycle.name(), "cycle");
    }

    #[test]
    fn mode_codes_round_trip() {
        for mode in [
            InferenceMode::Baseline,
            InferenceMode::LooselyCoupled,
            InferenceMode::TightlyCoupled,
        ] {
            assert_eq!(InferenceMode::from_code(mode.code()), Some(mode));
        }
        assert_eq!(InferenceMode::from_code(0), None);
        assert_eq!(InferenceMode::TightlyCoupled.name(), "tightly");
    }

    #[test]
    fn accepts_a_good_label_map_and_round_trips_its_bytes() {
        let header = good_header();
        assert_eq!(LabelMapHeader::from_bytes(&header.to_bytes()), Some(header));
        assert_eq!(LabelMapHeader::from_bytes(&[0; 95]), None);
        let geometry = header.validate(32).unwrap();
        assert_eq!(geometry.camera, CameraId::Cam60);
        assert_eq!((geometry.width, geometry.height), (8, 4));
        assert!(header.label_flags().contains(LabelFlags::DEGRADED));
        assert!(!header.label_flags().contains(LabelFlags::SHARING_SKIPPED));
    }

    #[test]
    fn rejects_each_bad_label_map_field() {
        let check = |edit: fn(&mut LabelMapHeader), payload_len: usize| {
            let mut header = good_header();
            edit(&mut header);
            header.validate(payload_len).unwrap_err()
        };
        assert!(matches!(
            check(|h| h.magic = 0, 32),
            LabelMapValidationError::BadMagic { found: 0 }
        ));
        assert!(matches!(
            check(|h| h.version = 1, 32),
            LabelMapValidationError::UnsupportedVersion { found: 1, .. }
        ));
        assert!(matches!(
            check(|h| h.camera_id = 2, 32),
            LabelMapValidationError::UnknownCamera { code: 2 }
        ));
        assert!(matches!(
            check(|h| h.width = 0, 0),
            LabelMapValidationError::BadDimensions { .. }
        ));
        assert!(matches!(
            check(|h| h.height = 8193, 32),
            LabelMapValidationError::BadDimensions { .. }
        ));
        assert!(matches!(
            check(|h| h.class_table_id = 2, 32),
            LabelMapValidationError::UnknownClassTable { found: 2 }
        ));
        assert!(matches!(
            check(|h| h.mode = 9, 32),
            LabelMapValidationError::UnknownMode { code: 9 }
        ));
        assert_eq!(
            check(|_| (), 31),
            LabelMapValidationError::PayloadLengthMismatch {
                payload_len: 31,
                expected_len: 32
            }
        );
    }
}
