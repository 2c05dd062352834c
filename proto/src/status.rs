//! The status services: a periodic heartbeat with counters, and one event per rejected frame.

use core::mem::size_of;

use iceoryx2::prelude::ZeroCopySend;

use crate::camera::CameraId;
use crate::frame::FrameValidationError;

/// [`StatusHeartbeat::magic`]: the ASCII bytes `SSHB` read as a little-endian `u32`.
pub const STATUS_HEARTBEAT_MAGIC: u32 = u32::from_le_bytes(*b"SSHB");
/// [`StatusHeartbeat::version`] of this layout; it is also the `.v2` of the type name.
pub const STATUS_HEARTBEAT_VERSION: u32 = 3;
/// [`RejectedFrameEvent::magic`]: the ASCII bytes `SSRJ` read as a little-endian `u32`.
pub const REJECTED_FRAME_MAGIC: u32 = u32::from_le_bytes(*b"SSRJ");
/// [`RejectedFrameEvent::version`] of this layout.
pub const REJECTED_FRAME_VERSION: u32 = 1;
/// The daemon publishes a heartbeat every this many ns (1 s).
pub const HEARTBEAT_INTERVAL_NS: u64 = 1_000_000_000;
/// Length of [`StatusHeartbeat::frames_rejected_by_reason`]: reason codes are below this, so
/// new codes up to it can be added without changing the layout.
pub const REJECT_REASON_SLOTS: usize = 16;
/// [`RejectedFrameEvent::camera`] when the reason concerns the whole pair.
pub const NO_CAMERA: u32 = u32::MAX;

/// Why the daemon dropped a frame pair unread. The codes are stable; `0` is never a reason.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum RejectReason {
    /// The header's magic is wrong.
    BadMagic = 1,
    /// The header's version is not supported.
    UnsupportedVersion = 2,
    /// The calibration id differs from the daemon's calibration.
    CalibrationMismatch = 3,
    /// A pixel-format code is unknown.
    UnknownPixelFormat = 4,
    /// A pixel format is known but not accepted by the daemon.
    PixelFormatNotAccepted = 5,
    /// An image has zero width or height.
    EmptyImage = 6,
    /// An image is wider or taller than the absolute maximum.
    DimensionTooLarge = 7,
    /// An image's dimensions differ from the rig's.
    DimensionMismatch = 8,
    /// An NV12 image has odd dimensions.
    OddNv12Dimensions = 9,
    /// A row stride is shorter than a row.
    StrideTooSmall = 10,
    /// An image's bytes are not inside the payload.
    ImageOutOfBounds = 11,
    /// The two images share bytes.
    ImagesOverlap = 12,
    /// The capture timestamps are too far apart.
    CaptureSkewTooLarge = 13,
}

impl RejectReason {
    /// Every reason, in code order.
    pub const ALL: [RejectReason; 13] = [
        RejectReason::BadMagic,
        RejectReason::UnsupportedVersion,
        RejectReason::CalibrationMismatch,
        RejectReason::UnknownPixelFormat,
        RejectReason::PixelFormatNotAccepted,
        RejectReason::EmptyImage,
        RejectReason::DimensionTooLarge,
        RejectReason::DimensionMismatch,
        RejectReason::OddNv12Dimensions,
        RejectReason::StrideTooSmall,
        RejectReason::ImageOutOfBounds,
        RejectReason::ImagesOverlap,
        RejectReason::CaptureSkewTooLarge,
    ];

    /// The stable wire code, also the index into
    /// [`StatusHeartbeat::frames_rejected_by_reason`].
    pub const fn code(self) -> u32 {
        self as u32
    }

    /// The reason with wire code `code`, if any.
    pub const fn from_code(code: u32) -> Option<RejectReason> {
        if code == 0 || code as usize > RejectReason::ALL.len() {
            return None;
        }
        Some(RejectReason::ALL[code as usize - 1])
    }

    /// A stable snake_case name for logs and metrics.
    pub const fn name(self) -> &'static str {
        match self {
            RejectReason::BadMagic => "bad_magic",
            RejectReason::UnsupportedVersion => "unsupported_version",
            RejectReason::CalibrationMismatch => "calibration_mismatch",
            RejectReason::UnknownPixelFormat => "unknown_pixel_format",
            RejectReason::PixelFormatNotAccepted => "pixel_format_not_accepted",
            RejectReason::EmptyImage => "empty_image",
            RejectReason::DimensionTooLarge => "dimension_too_large",
            RejectReason::DimensionMismatch => "dimension_mismatch",
            RejectReason::OddNv12Dimensions => "odd_nv12_dimensions",
            RejectReason::StrideTooSmall => "stride_too_small",
            RejectReason::ImageOutOfBounds => "image_out_of_bounds",
            RejectReason::ImagesOverlap => "images_overlap",
            RejectReason::CaptureSkewTooLarge => "capture_skew_too_large",
        }
    }
}

impl core::fmt::Display for RejectReason {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

/// The payload of the heartbeat service (224 bytes, align 8), published every
/// [`HEARTBEAT_INTERVAL_NS`]. Counters count since the daemon started and never decrease.
///
/// The frame counters add up in every heartbeat (`proto/README.md`, [`Self::accounted`]):
/// `frames_received = frames_rejected + frames_processed + frames_failed + frames_in_flight`,
/// and for a sensor that numbers its pairs 1, 2, 3, … without restarting, the pairs it sent
/// up to `last_sequence` are `frames_received + frames_dropped_stale`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("semshare.StatusHeartbeat.v3")]
pub struct StatusHeartbeat {
    /// [`STATUS_HEARTBEAT_MAGIC`].
    pub magic: u32,
    /// [`STATUS_HEARTBEAT_VERSION`].
    pub version: u32,
    /// When the daemon started, ns of `CLOCK_MONOTONIC` (changes when the daemon restarts).
    pub daemon_start_timestamp_ns: u64,
    /// When this heartbeat was published, ns of `CLOCK_MONOTONIC`.
    pub publish_timestamp_ns: u64,
    /// `publish_timestamp_ns − daemon_start_timestamp_ns`.
    pub uptime_ns: u64,
    /// Frame pairs taken from the frames service, valid or not.
    pub frames_received: u64,
    /// Received pairs whose two label maps were both published.
    pub frames_processed: u64,
    /// Pairs the sensor published that the daemon never took: a newer pair replaced them in
    /// the latest-wins buffer while the daemon was busy. Counted from the sequence gap between
    /// two valid pairs taken one after the other, less the pairs taken (and rejected) between
    /// them.
    pub frames_dropped_stale: u64,
    /// Received pairs rejected by validation; the sum of `frames_rejected_by_reason`.
    pub frames_rejected: u64,
    /// Rejected frame pairs per [`RejectReason`] code (index = code; index 0 stays 0).
    pub frames_rejected_by_reason: [u64; REJECT_REASON_SLOTS],
    /// `sequence` of the last frame pair received, valid or not.
    pub last_sequence: u64,
    /// `1` when no frame pair arrived for longer than the daemon's sensor timeout, else `0`.
    pub sensor_silent: u32,
    /// The daemon's [`InferenceMode`](crate::InferenceMode) code.
    pub mode: u32,
    /// Received valid pairs that ended without both label maps published: an engine failure in
    /// a branch or the join, no label sample to loan, or a send that failed (each logged).
    pub frames_failed: u64,
    /// Received valid pairs in the pipeline now: taken, not yet processed or failed.
    pub frames_in_flight: u32,
    /// Model reloads that swapped in a new model (or found the file unchanged).
    pub reloads: u32,
    /// The `model_id` of the model serving now (the label maps of new pairs carry it).
    pub model_id: u64,
    /// Model reloads refused (the file did not load, or its mode, class table or sizes did not
    /// fit): the model before kept serving. The daemon's log says why.
    pub reload_failures: u32,
    /// Zero; keeps the size a multiple of 8.
    pub reserved: u32,
}

impl StatusHeartbeat {
    /// Size in bytes of the wire form.
    pub const SIZE: usize = size_of::<StatusHeartbeat>();

    /// A heartbeat of a daemon started at `daemon_start_timestamp_ns` with every counter zero.
    pub const fn new(daemon_start_timestamp_ns: u64, mode: u32, model_id: u64) -> StatusHeartbeat {
        StatusHeartbeat {
            magic: STATUS_HEARTBEAT_MAGIC,
            version: STATUS_HEARTBEAT_VERSION,
            daemon_start_timestamp_ns,
            publish_timestamp_ns: daemon_start_timestamp_ns,
            uptime_ns: 0,
            frames_received: 0,
            frames_processed: 0,
            frames_dropped_stale: 0,
            frames_rejected: 0,
            frames_rejected_by_reason: [0; REJECT_REASON_SLOTS],
            last_sequence: 0,
            sensor_silent: 0,
            mode,
            frames_failed: 0,
            frames_in_flight: 0,
            reloads: 0,
            model_id,
            reload_failures: 0,
            reserved: 0,
        }
    }

    /// `frames_rejected + frames_processed + frames_failed + frames_in_flight`, which equals
    /// `frames_received` in every heartbeat the daemon publishes.
    pub fn accounted(&self) -> u64 {
        self.frames_rejected
            .saturating_add(self.frames_processed)
            .saturating_add(self.frames_failed)
            .saturating_add(u64::from(self.frames_in_flight))
    }

    /// Counts one rejection for `reason` (saturating).
    pub fn count_rejection(&mut self, reason: RejectReason) {
        self.frames_rejected = self.frames_rejected.saturating_add(1);
        let slot = &mut self.frames_rejected_by_reason[reason.code() as usize];
        *slot = slot.saturating_add(1);
    }

    /// The rejections counted for `reason`.
    pub fn rejections(&self, reason: RejectReason) -> u64 {
        self.frames_rejected_by_reason[reason.code() as usize]
    }

    /// Stamps the heartbeat as published at `now_ns` (`CLOCK_MONOTONIC`), updating the uptime.
    pub fn stamp(&mut self, now_ns: u64) {
        self.publish_timestamp_ns = now_ns;
        self.uptime_ns = now_ns.saturating_sub(self.daemon_start_timestamp_ns);
    }
}

/// The payload of the rejected-frames service (48 bytes, align 8): one per frame pair rejected
/// by validation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("semshare.RejectedFrameEvent.v1")]
pub struct RejectedFrameEvent {
    /// [`REJECTED_FRAME_MAGIC`].
    pub magic: u32,
    /// [`REJECTED_FRAME_VERSION`].
    pub version: u32,
    /// `sequence` of the rejected frame pair header (untrusted: as the sensor wrote it).
    pub sequence: u64,
    /// When the daemon rejected it, ns of `CLOCK_MONOTONIC`.
    pub timestamp_ns: u64,
    /// The [`RejectReason`] code.
    pub reason: u32,
    /// The [`CameraId`] code of the offending image, or [`NO_CAMERA`] for a whole-pair reason.
    pub camera: u32,
    /// The offending value (per reason, see `README.md`).
    pub value: u64,
    /// The limit or expected value it broke (per reason, see `README.md`).
    pub limit: u64,
}

impl RejectedFrameEvent {
    /// Size in bytes of the wire form.
    pub const SIZE: usize = size_of::<RejectedFrameEvent>();

    /// The event reporting that the frame pair `sequence` failed validation with `error` at
    /// `timestamp_ns`.
    pub fn new(sequence: u64, timestamp_ns: u64, error: &FrameValidationError) -> Self {
        let (value, limit) = error.value_and_limit();
        RejectedFrameEvent {
            magic: REJECTED_FRAME_MAGIC,
            version: REJECTED_FRAME_VERSION,
            sequence,
            timestamp_ns,
            reason: error.reason().code(),
            camera: error.camera().map_or(NO_CAMERA, CameraId::code),
            value,
            limit,
        }
    }

    /// The reason, if the code is one this crate knows.
    pub fn reject_reason(&self) -> Option<RejectReason> {
        RejectReason::from_code(self.reason)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reason_codes_are_stable_and_round_trip() {
        for (index, reason) in RejectReason::ALL.into_iter().enumerate() {
            assert_eq!(reason.code() as usize, index + 1);
            assert!((reason.code() as usize) < REJECT_REASON_SLOTS);
            assert_eq!(RejectReason::from_code(reason.code()), Some(reason));
        }
        assert_eq!(RejectReason::from_code(0), None);
        assert_eq!(RejectReason::from_code(14), None);
        assert_eq!(RejectReason::from_code(u32::MAX), None);
        assert_eq!(RejectReason::ImagesOverlap.name(), "images_overlap");
        assert_eq!(RejectReason::StrideTooSmall.code(), 10);
    }

    #[test]
    fn heartbeat_counts_rejections_per_reason() {
        let mut heartbeat = StatusHeartbeat::new(1_000, 1, 0);
        heartbeat.count_rejection(RejectReason::BadMagic);
        heartbeat.count_rejection(RejectReason::BadMagic);
        heartbeat.count_rejection(RejectReason::ImagesOverlap);
        heartbeat.stamp(5_000);
        assert_eq!(heartbeat.frames_rejected, 3);
        assert_eq!(heartbeat.rejections(RejectReason::BadMagic), 2);
        assert_eq!(heartbeat.frames_rejected_by_reason[12], 1);
        assert_eq!(heartbeat.frames_rejected_by_reason[0], 0);
        assert_eq!(heartbeat.uptime_ns, 4_000);
    }
}
