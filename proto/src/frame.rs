//! The frames service: a synchronized CAM-120 + CAM-60 image pair published by a sensor driver,
//! and its validation by the daemon before any pixel is read.

use core::mem::{offset_of, size_of};
use core::ops::Range;

use iceoryx2::prelude::ZeroCopySend;

pub use semshare_image::PixelFormat;

use crate::camera::CameraId;
use crate::status::RejectReason;
use crate::{read_u32, read_u64, write_u32, write_u64};

/// [`FramePairHeader::magic`]: the ASCII bytes `SSFP` read as a little-endian `u32`.
pub const FRAME_PAIR_MAGIC: u32 = u32::from_le_bytes(*b"SSFP");
/// [`FramePairHeader::version`] of this layout; it is also the `.v1` of the type name.
pub const FRAME_PAIR_VERSION: u32 = 1;
/// No image may be wider or taller than this many pixels, whatever the rig says.
pub const MAX_IMAGE_DIMENSION: u32 = 8192;

/// The bit of `format` in a [`PixelFormatSet`].
const fn bit(format: PixelFormat) -> u32 {
    1 << format.index()
}

/// A set of pixel formats (the formats a daemon accepts).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct PixelFormatSet(u32);

impl PixelFormatSet {
    /// Every defined format.
    pub const ALL: PixelFormatSet = PixelFormatSet(0b111);

    /// The set holding only `format`.
    pub const fn only(format: PixelFormat) -> PixelFormatSet {
        PixelFormatSet(bit(format))
    }

    /// This set with `format` added.
    pub const fn with(self, format: PixelFormat) -> PixelFormatSet {
        PixelFormatSet(self.0 | bit(format))
    }

    /// Whether `format` is in the set.
    pub const fn contains(self, format: PixelFormat) -> bool {
        self.0 & bit(format) != 0
    }
}

/// One camera's image within a frame pair (32 bytes, align 8).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("semshare.CameraFrame.v1")]
pub struct CameraFrame {
    /// When the sensor exposed the image: ns of `CLOCK_MONOTONIC` on this host (drivers convert
    /// a hardware timestamp to it), the middle of the exposure where the sensor can tell.
    pub capture_timestamp_ns: u64,
    /// Byte offset of the image's first byte from the start of the `[u8]` payload.
    pub image_offset: u64,
    /// Pixel columns.
    pub width: u32,
    /// Pixel rows.
    pub height: u32,
    /// Bytes between the starts of consecutive rows (of every plane, for NV12).
    pub row_stride: u32,
    /// A [`PixelFormat`] code.
    pub pixel_format: u32,
}

impl CameraFrame {
    /// Size in bytes of the wire form.
    pub const SIZE: usize = size_of::<CameraFrame>();

    fn from_bytes(bytes: &[u8]) -> CameraFrame {
        CameraFrame {
            capture_timestamp_ns: read_u64(bytes, offset_of!(CameraFrame, capture_timestamp_ns)),
            image_offset: read_u64(bytes, offset_of!(CameraFrame, image_offset)),
            width: read_u32(bytes, offset_of!(CameraFrame, width)),
            height: read_u32(bytes, offset_of!(CameraFrame, height)),
            row_stride: read_u32(bytes, offset_of!(CameraFrame, row_stride)),
            pixel_format: read_u32(bytes, offset_of!(CameraFrame, pixel_format)),
        }
    }

    fn write_bytes(&self, bytes: &mut [u8]) {
        write_u64(
            bytes,
            offset_of!(CameraFrame, capture_timestamp_ns),
            self.capture_timestamp_ns,
        );
        write_u64(
            bytes,
            offset_of!(CameraFrame, image_offset),
            self.image_offset,
        );
        write_u32(bytes, offset_of!(CameraFrame, width), self.width);
        write_u32(bytes, offset_of!(CameraFrame, height), self.height);
        write_u32(bytes, offset_of!(CameraFrame, row_stride), self.row_stride);
        write_u32(
            bytes,
            offset_of!(CameraFrame, pixel_format),
            self.pixel_format,
        );
    }
}

/// The user header of the frames service (88 bytes, align 8); the payload is `[u8]` holding both
/// images where [`CameraFrame::image_offset`] says.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("semshare.FramePairHeader.v1")]
pub struct FramePairHeader {
    /// [`FRAME_PAIR_MAGIC`]; anything else is rejected (catches an unwritten header).
    pub magic: u32,
    /// [`FRAME_PAIR_VERSION`].
    pub version: u32,
    /// Frame pair counter of the sensor driver, +1 per published pair.
    pub sequence: u64,
    /// Identifies the rig calibration the images were taken with (e.g. a hash of the calibration
    /// file); `0` when the driver does not know it.
    pub calibration_id: u64,
    /// The images, indexed by [`CameraId::index`]: CAM-120 then CAM-60.
    pub cameras: [CameraFrame; 2],
}

impl FramePairHeader {
    /// Size in bytes of the wire form.
    pub const SIZE: usize = size_of::<FramePairHeader>();

    /// A header with the magic and version filled in.
    pub const fn new(sequence: u64, calibration_id: u64, cameras: [CameraFrame; 2]) -> Self {
        FramePairHeader {
            magic: FRAME_PAIR_MAGIC,
            version: FRAME_PAIR_VERSION,
            sequence,
            calibration_id,
            cameras,
        }
    }

    /// The header whose wire form is `bytes` (little-endian fields at the documented offsets);
    /// `None` unless `bytes` is exactly [`FramePairHeader::SIZE`] long. Any bit pattern is a
    /// header: only [`FramePairHeader::validate`] says whether it is a good one.
    pub fn from_bytes(bytes: &[u8]) -> Option<FramePairHeader> {
        if bytes.len() != Self::SIZE {
            return None;
        }
        let camera = |camera: CameraId| {
            let start = offset_of!(FramePairHeader, cameras) + camera.index() * CameraFrame::SIZE;
            CameraFrame::from_bytes(&bytes[start..start + CameraFrame::SIZE])
        };
        Some(FramePairHeader {
            magic: read_u32(bytes, offset_of!(FramePairHeader, magic)),
            version: read_u32(bytes, offset_of!(FramePairHeader, version)),
            sequence: read_u64(bytes, offset_of!(FramePairHeader, sequence)),
            calibration_id: read_u64(bytes, offset_of!(FramePairHeader, calibration_id)),
            cameras: [camera(CameraId::Cam120), camera(CameraId::Cam60)],
        })
    }

    /// The wire form: little-endian fields at the documented offsets.
    pub fn to_bytes(&self) -> [u8; Self::SIZE] {
        let mut bytes = [0u8; Self::SIZE];
        write_u32(&mut bytes, offset_of!(FramePairHeader, magic), self.magic);
        write_u32(
            &mut bytes,
            offset_of!(FramePairHeader, version),
            self.version,
        );
        write_u64(
            &mut bytes,
            offset_of!(FramePairHeader, sequence),
            self.sequence,
        );
        write_u64(
            &mut bytes,
            offset_of!(FramePairHeader, calibration_id),
            self.calibration_id,
        );
        for camera in CameraId::ALL {
            let start = offset_of!(FramePairHeader, cameras) + camera.index() * CameraFrame::SIZE;
            self.cameras[camera.index()].write_bytes(&mut bytes[start..start + CameraFrame::SIZE]);
        }
        bytes
    }

    /// The image of `camera`.
    pub fn camera(&self, camera: CameraId) -> &CameraFrame {
        &self.cameras[camera.index()]
    }

    /// Checks this untrusted header against the payload length and the rig, reading no pixel.
    ///
    /// Checks, in this order: magic, version, calibration id; then for CAM-120 and then CAM-60:
    /// pixel-format code, accepted format, non-zero dimensions, [`MAX_IMAGE_DIMENSION`], the rig's
    /// dimensions, even NV12 dimensions, row stride, the image's byte range inside the payload
    /// (all arithmetic checked); then that the two images do not overlap and, if the rig sets a
    /// limit, the capture-time skew. The first failed check is returned.
    pub fn validate(
        &self,
        payload_len: usize,
        rig: &RigLimits,
    ) -> Result<ValidatedFramePair, FrameValidationError> {
        if self.magic != FRAME_PAIR_MAGIC {
            return Err(FrameValidationError::BadMagic { found: self.magic });
        }
        if self.version != FRAME_PAIR_VERSION {
            return Err(FrameValidationError::UnsupportedVersion {
                found: self.version,
                supported: FRAME_PAIR_VERSION,
            });
        }
        if let Some(expected) = rig.calibration_id
            && self.calibration_id != expected
        {
            return Err(FrameValidationError::CalibrationMismatch {
                found: self.calibration_id,
                expected,
            });
        }
        let cam120 = validate_camera(
            CameraId::Cam120,
            self.camera(CameraId::Cam120),
            payload_len,
            rig,
        )?;
        let cam60 = validate_camera(
            CameraId::Cam60,
            self.camera(CameraId::Cam60),
            payload_len,
            rig,
        )?;
        if cam120.byte_range.start < cam60.byte_range.end
            && cam60.byte_range.start < cam120.byte_range.end
        {
            return Err(FrameValidationError::ImagesOverlap {
                cam120: cam120.byte_range.clone(),
                cam60: cam60.byte_range.clone(),
            });
        }
        if let Some(max_skew_ns) = rig.max_capture_skew_ns {
            let skew_ns = cam120
                .capture_timestamp_ns
                .abs_diff(cam60.capture_timestamp_ns);
            if skew_ns > max_skew_ns {
                return Err(FrameValidationError::CaptureSkewTooLarge {
                    skew_ns,
                    max_skew_ns,
                });
            }
        }
        Ok(ValidatedFramePair {
            sequence: self.sequence,
            calibration_id: self.calibration_id,
            images: [cam120, cam60],
        })
    }
}

fn validate_camera(
    camera: CameraId,
    frame: &CameraFrame,
    payload_len: usize,
    rig: &RigLimits,
) -> Result<ValidatedImage, FrameValidationError> {
    let Some(format) = PixelFormat::from_code(frame.pixel_format) else {
        return Err(FrameValidationError::UnknownPixelFormat {
            camera,
            code: frame.pixel_format,
        });
    };
    if !rig.accepted_formats.contains(format) {
        return Err(FrameValidationError::PixelFormatNotAccepted { camera, format });
    }
    let (width, height) = (frame.width, frame.height);
    if width == 0 || height == 0 {
        return Err(FrameValidationError::EmptyImage {
            camera,
            width,
            height,
        });
    }
    if width > MAX_IMAGE_DIMENSION || height > MAX_IMAGE_DIMENSION {
        return Err(FrameValidationError::DimensionTooLarge {
            camera,
            width,
            height,
            max: MAX_IMAGE_DIMENSION,
        });
    }
    let expected = rig.camera(camera);
    if (width, height) != (expected.width, expected.height) {
        return Err(FrameValidationError::DimensionMismatch {
            camera,
            width,
            height,
            expected_width: expected.width,
            expected_height: expected.height,
        });
    }
    if format == PixelFormat::Nv12 && (width % 2 != 0 || height % 2 != 0) {
        return Err(FrameValidationError::OddNv12Dimensions {
            camera,
            width,
            height,
        });
    }
    let min_row_stride = format.min_row_stride(width);
    if u64::from(frame.row_stride) < min_row_stride {
        return Err(FrameValidationError::StrideTooSmall {
            camera,
            format,
            row_stride: frame.row_stride,
            min_row_stride,
        });
    }
    // Both factors are below 2^32, so the product fits a u64; only the offset can overflow.
    let image_len = format.stored_rows(height) * u64::from(frame.row_stride);
    let end = frame.image_offset.checked_add(image_len);
    let in_payload = end
        .filter(|&end| end <= payload_len as u64)
        .and_then(|end| {
            Some(usize::try_from(frame.image_offset).ok()?..usize::try_from(end).ok()?)
        });
    let Some(byte_range) = in_payload else {
        return Err(FrameValidationError::ImageOutOfBounds {
            camera,
            image_offset: frame.image_offset,
            image_len,
            payload_len,
        });
    };
    Ok(ValidatedImage {
        camera,
        format,
        width: width as usize,
        height: height as usize,
        row_stride: frame.row_stride as usize,
        byte_range,
        capture_timestamp_ns: frame.capture_timestamp_ns,
    })
}

/// The image dimensions configured for one camera of the rig.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CameraLimits {
    /// Pixel columns every frame of this camera must have.
    pub width: u32,
    /// Pixel rows every frame of this camera must have.
    pub height: u32,
}

/// What the daemon's rig configuration lets into the pipeline.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RigLimits {
    /// Per camera, indexed by [`CameraId::index`].
    pub cameras: [CameraLimits; 2],
    /// The formats the daemon can convert; others are rejected.
    pub accepted_formats: PixelFormatSet,
    /// When set, [`FramePairHeader::calibration_id`] must equal it.
    pub calibration_id: Option<u64>,
    /// When set, the two capture timestamps may differ by at most this many ns.
    pub max_capture_skew_ns: Option<u64>,
}

impl RigLimits {
    /// Limits for a rig whose cameras deliver `cam120` and `cam60` (width, height), accepting
    /// every format, any calibration id and any skew.
    pub const fn new(cam120: (u32, u32), cam60: (u32, u32)) -> RigLimits {
        RigLimits {
            cameras: [
                CameraLimits {
                    width: cam120.0,
                    height: cam120.1,
                },
                CameraLimits {
                    width: cam60.0,
                    height: cam60.1,
                },
            ],
            accepted_formats: PixelFormatSet::ALL,
            calibration_id: None,
            max_capture_skew_ns: None,
        }
    }

    /// The limits of `camera`.
    pub fn camera(&self, camera: CameraId) -> &CameraLimits {
        &self.cameras[camera.index()]
    }
}

/// Why [`FramePairHeader::validate`] rejected a frame pair. Each variant maps to one
/// [`RejectReason`] code (see [`FrameValidationError::reason`]).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum FrameValidationError {
    /// `magic` is not [`FRAME_PAIR_MAGIC`]: the header was not written by a semshare sensor.
    #[error("magic is {found:#010x}, expected {FRAME_PAIR_MAGIC:#010x} (\"SSFP\")")]
    BadMagic {
        /// The value in the header.
        found: u32,
    },
    /// `version` is not [`FRAME_PAIR_VERSION`].
    #[error("version is {found}, this daemon supports {supported}")]
    UnsupportedVersion {
        /// The value in the header.
        found: u32,
        /// The version this crate implements.
        supported: u32,
    },
    /// `calibration_id` differs from the calibration the daemon loaded.
    #[error("calibration_id is {found:#018x}, the daemon runs calibration {expected:#018x}")]
    CalibrationMismatch {
        /// The value in the header.
        found: u64,
        /// The loaded calibration's id.
        expected: u64,
    },
    /// `pixel_format` is no [`PixelFormat`] code.
    #[error("{camera} pixel_format {code:#010x} is not a known format")]
    UnknownPixelFormat {
        /// The camera whose image is bad.
        camera: CameraId,
        /// The value in the header.
        code: u32,
    },
    /// `pixel_format` is valid but not one the daemon is configured to accept.
    #[error("{camera} pixel_format {format} is not accepted by this daemon")]
    PixelFormatNotAccepted {
        /// The camera whose image is bad.
        camera: CameraId,
        /// The format in the header.
        format: PixelFormat,
    },
    /// `width` or `height` is zero.
    #[error("{camera} image is empty ({width}×{height})")]
    EmptyImage {
        /// The camera whose image is bad.
        camera: CameraId,
        /// `width` in the header.
        width: u32,
        /// `height` in the header.
        height: u32,
    },
    /// `width` or `height` exceeds [`MAX_IMAGE_DIMENSION`].
    #[error("{camera} image {width}×{height} exceeds the maximum dimension {max}")]
    DimensionTooLarge {
        /// The camera whose image is bad.
        camera: CameraId,
        /// `width` in the header.
        width: u32,
        /// `height` in the header.
        height: u32,
        /// [`MAX_IMAGE_DIMENSION`].
        max: u32,
    },
    /// `width`×`height` differs from the rig's configuration for this camera.
    #[error(
        "{camera} image is {width}×{height}, the rig is configured for {expected_width}×{expected_height}"
    )]
    DimensionMismatch {
        /// The camera whose image is bad.
        camera: CameraId,
        /// `width` in the header.
        width: u32,
        /// `height` in the header.
        height: u32,
        /// The rig's width for this camera.
        expected_width: u32,
        /// The rig's height for this camera.
        expected_height: u32,
    },
    /// An NV12 image has an odd width or height (its chroma is subsampled 2×2).
    #[error("{camera} NV12 image {width}×{height} needs even width and height")]
    OddNv12Dimensions {
        /// The camera whose image is bad.
        camera: CameraId,
        /// `width` in the header.
        width: u32,
        /// `height` in the header.
        height: u32,
    },
    /// `row_stride` is shorter than a row of pixels in the format.
    #[error(
        "{camera} row_stride {row_stride} B is less than the {min_row_stride} B a {format} row needs"
    )]
    StrideTooSmall {
        /// The camera whose image is bad.
        camera: CameraId,
        /// The format in the header.
        format: PixelFormat,
        /// `row_stride` in the header.
        row_stride: u32,
        /// Bytes one row needs.
        min_row_stride: u64,
    },
    /// The image's bytes `[image_offset, image_offset + image_len)` do not lie in the payload
    /// (including an end beyond `u64::MAX`).
    #[error(
        "{camera} image at image_offset {image_offset} with {image_len} B ends beyond the {payload_len} B payload"
    )]
    ImageOutOfBounds {
        /// The camera whose image is bad.
        camera: CameraId,
        /// `image_offset` in the header.
        image_offset: u64,
        /// Bytes the image occupies: stored rows × `row_stride`.
        image_len: u64,
        /// Bytes in the payload.
        payload_len: usize,
    },
    /// The byte ranges of the two images intersect.
    #[error("cam120 image bytes {cam120:?} overlap cam60 image bytes {cam60:?}")]
    ImagesOverlap {
        /// CAM-120's byte range in the payload.
        cam120: Range<usize>,
        /// CAM-60's byte range in the payload.
        cam60: Range<usize>,
    },
    /// The two capture timestamps are further apart than the rig allows: not a synchronized pair.
    #[error("capture timestamps differ by {skew_ns} ns, the rig allows {max_skew_ns} ns")]
    CaptureSkewTooLarge {
        /// `|cam120.capture_timestamp_ns − cam60.capture_timestamp_ns|`.
        skew_ns: u64,
        /// The rig's limit.
        max_skew_ns: u64,
    },
}

impl FrameValidationError {
    /// The stable reason code reported on the status services.
    pub const fn reason(&self) -> RejectReason {
        match self {
            FrameValidationError::BadMagic { .. } => RejectReason::BadMagic,
            FrameValidationError::UnsupportedVersion { .. } => RejectReason::UnsupportedVersion,
            FrameValidationError::CalibrationMismatch { .. } => RejectReason::CalibrationMismatch,
            FrameValidationError::UnknownPixelFormat { .. } => RejectReason::UnknownPixelFormat,
            FrameValidationError::PixelFormatNotAccepted { .. } => {
                RejectReason::PixelFormatNotAccepted
            }
            FrameValidationError::EmptyImage { .. } => RejectReason::EmptyImage,
            FrameValidationError::DimensionTooLarge { .. } => RejectReason::DimensionTooLarge,
            FrameValidationError::DimensionMismatch { .. } => RejectReason::DimensionMismatch,
            FrameValidationError::OddNv12Dimensions { .. } => RejectReason::OddNv12Dimensions,
            FrameValidationError::StrideTooSmall { .. } => RejectReason::StrideTooSmall,
            FrameValidationError::ImageOutOfBounds { .. } => RejectReason::ImageOutOfBounds,
            FrameValidationError::ImagesOverlap { .. } => RejectReason::ImagesOverlap,
            FrameValidationError::CaptureSkewTooLarge { .. } => RejectReason::CaptureSkewTooLarge,
        }
    }

    /// The camera the failed check concerns, `None` for checks of the whole pair.
    pub const fn camera(&self) -> Option<CameraId> {
        match *self {
            FrameValidationError::UnknownPixelFormat { camera, .. }
            | FrameValidationError::PixelFormatNotAccepted { camera, .. }
            | FrameValidationError::EmptyImage { camera, .. }
            | FrameValidationError::DimensionTooLarge { camera, .. }
            | FrameValidationError::DimensionMismatch { camera, .. }
            | FrameValidationError::OddNv12Dimensions { camera, .. }
            | FrameValidationError::StrideTooSmall { camera, .. }
            | FrameValidationError::ImageOutOfBounds { camera, .. } => Some(camera),
            FrameValidationError::BadMagic { .. }
            | FrameValidationError::UnsupportedVersion { .. }
            | FrameValidationError::CalibrationMismatch { .. }
            | FrameValidationError::ImagesOverlap { .. }
            | FrameValidationError::CaptureSkewTooLarge { .. } => None,
        }
    }

    /// The offending value and the limit it broke, as reported in
    /// [`RejectedFrameEvent`](crate::RejectedFrameEvent) (the table in `README.md` says which
    /// fields each reason reports).
    pub fn value_and_limit(&self) -> (u64, u64) {
        match *self {
            FrameValidationError::BadMagic { found } => (found.into(), FRAME_PAIR_MAGIC.into()),
            FrameValidationError::UnsupportedVersion { found, supported } => {
                (found.into(), supported.into())
            }
            FrameValidationError::CalibrationMismatch { found, expected } => (found, expected),
            FrameValidationError::UnknownPixelFormat { code, .. } => (code.into(), 0),
            FrameValidationError::PixelFormatNotAccepted { format, .. } => {
                (format.code().into(), 0)
            }
            FrameValidationError::EmptyImage { width, height, .. }
            | FrameValidationError::OddNv12Dimensions { width, height, .. } => {
                (width.into(), height.into())
            }
            FrameValidationError::DimensionTooLarge {
                width, height, max, ..
            } => (width.max(height).into(), max.into()),
            FrameValidationError::DimensionMismatch {
                width,
                height,
                expected_width,
                expected_height,
                ..
            } => (
                pack_dimensions(width, height),
                pack_dimensions(expected_width, expected_height),
            ),
            FrameValidationError::StrideTooSmall {
                row_stride,
                min_row_stride,
                ..
            } => (row_stride.into(), min_row_stride),
            FrameValidationError::ImageOutOfBounds {
                image_offset,
                image_len,
                payload_len,
                ..
            } => (image_offset.saturating_add(image_len), payload_len as u64),
            FrameValidationError::ImagesOverlap {
                ref cam120,
                ref cam60,
            } => (cam60.start as u64, cam120.end as u64),
            FrameValidationError::CaptureSkewTooLarge {
                skew_ns,
                max_skew_ns,
            } => (skew_ns, max_skew_ns),
        }
    }
}

/// `width` in the high 32 bits, `height` in the low 32 bits.
const fn pack_dimensions(width: u32, height: u32) -> u64 {
    ((width as u64) << 32) | height as u64
}

/// One camera's image after validation: its geometry is consistent and its bytes lie in the
/// payload it was validated against, so it can be cut out without rechecking.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ValidatedImage {
    camera: CameraId,
    format: PixelFormat,
    width: usize,
    height: usize,
    row_stride: usize,
    byte_range: Range<usize>,
    capture_timestamp_ns: u64,
}

impl ValidatedImage {
    /// Which camera took it.
    pub fn camera(&self) -> CameraId {
        self.camera
    }

    /// Its pixel format.
    pub fn format(&self) -> PixelFormat {
        self.format
    }

    /// Pixel columns.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Pixel rows.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Bytes between the starts of consecutive rows.
    pub fn row_stride(&self) -> usize {
        self.row_stride
    }

    /// Where the image's bytes lie in the payload: stored rows × row stride bytes from
    /// `image_offset`.
    pub fn byte_range(&self) -> Range<usize> {
        self.byte_range.clone()
    }

    /// For NV12, the Y plane's and the UV plane's byte ranges in the payload; `None` for other
    /// formats.
    pub fn nv12_planes(&self) -> Option<(Range<usize>, Range<usize>)> {
        (self.format == PixelFormat::Nv12).then(|| {
            let uv_start = self.byte_range.start + self.height * self.row_stride;
            (
                self.byte_range.start..uv_start,
                uv_start..self.byte_range.end,
            )
        })
    }

    /// Capture time, ns of `CLOCK_MONOTONIC`.
    pub fn capture_timestamp_ns(&self) -> u64 {
        self.capture_timestamp_ns
    }

    /// The image's bytes within `payload`.
    ///
    /// # Panics
    /// If `payload` is shorter than the payload length the header was validated against.
    pub fn bytes<'a>(&self, payload: &'a [u8]) -> &'a [u8] {
        &payload[self.byte_range.clone()]
    }
}

/// A frame pair header that passed [`FramePairHeader::validate`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ValidatedFramePair {
    sequence: u64,
    calibration_id: u64,
    images: [ValidatedImage; 2],
}

impl ValidatedFramePair {
    /// The sensor's frame pair counter.
    pub fn sequence(&self) -> u64 {
        self.sequence
    }

    /// The calibration id in the header.
    pub fn calibration_id(&self) -> u64 {
        self.calibration_id
    }

    /// The validated image of `camera`.
    pub fn image(&self, camera: CameraId) -> &ValidatedImage {
        &self.images[camera.index()]
    }
}
