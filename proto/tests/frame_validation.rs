//! `FramePairHeader::validate`: one named test per rejection reason, and property tests that it
//! never panics and only accepts byte ranges inside the payload.

use proptest::prelude::*;
use semshare_proto::{
    CameraFrame, CameraId, FramePairHeader, FrameValidationError, NO_CAMERA, PixelFormat,
    PixelFormatSet, RejectReason, RejectedFrameEvent, RigLimits,
};

const CAM120: (u32, u32) = (64, 40);
const CAM60: (u32, u32) = (32, 20);

fn rig() -> RigLimits {
    RigLimits::new(CAM120, CAM60)
}

/// A good RGB8 pair, CAM-120 packed at offset 0, CAM-60 packed right after it.
fn good_header() -> (FramePairHeader, usize) {
    let cam120 = CameraFrame {
        capture_timestamp_ns: 1_000,
        image_offset: 0,
        width: CAM120.0,
        height: CAM120.1,
        row_stride: 3 * CAM120.0,
        pixel_format: PixelFormat::Rgb8.code(),
    };
    let cam60_offset = u64::from(3 * CAM120.0 * CAM120.1);
    let cam60 = CameraFrame {
        capture_timestamp_ns: 1_200,
        image_offset: cam60_offset,
        width: CAM60.0,
        height: CAM60.1,
        row_stride: 3 * CAM60.0,
        pixel_format: PixelFormat::Rgb8.code(),
    };
    let payload_len = (cam60_offset + u64::from(3 * CAM60.0 * CAM60.1)) as usize;
    (FramePairHeader::new(42, 7, [cam120, cam60]), payload_len)
}

fn rejection(edit: impl FnOnce(&mut FramePairHeader)) -> FrameValidationError {
    let (mut header, payload_len) = good_header();
    edit(&mut header);
    header.validate(payload_len, &rig()).unwrap_err()
}

#[test]
fn accepts_a_packed_rgb_pair_and_exposes_its_geometry() {
    let (header, payload_len) = good_header();
    let pair = header.validate(payload_len, &rig()).unwrap();
    assert_eq!(pair.sequence(), 42);
    assert_eq!(pair.calibration_id(), 7);
    let cam120 = pair.image(CameraId::Cam120);
    assert_eq!(
        (cam120.width(), cam120.height(), cam120.row_stride()),
        (64, 40, 192)
    );
    assert_eq!(cam120.byte_range(), 0..7680);
    assert_eq!(cam120.format(), PixelFormat::Rgb8);
    let cam60 = pair.image(CameraId::Cam60);
    assert_eq!(cam60.byte_range(), 7680..7680 + 1920);
    assert_eq!(cam60.capture_timestamp_ns(), 1_200);
    let payload = vec![0u8; payload_len];
    assert_eq!(cam60.bytes(&payload).len(), 1920);
    assert_eq!(cam60.nv12_planes(), None);
}

#[test]
fn accepts_a_padded_nv12_and_bgr_pair() {
    let (mut header, _) = good_header();
    header.cameras[0].pixel_format = PixelFormat::Nv12.code();
    header.cameras[0].row_stride = 128;
    header.cameras[0].image_offset = 64;
    let cam120_end = 64 + 128 * 60;
    header.cameras[1].pixel_format = PixelFormat::Bgr8.code();
    header.cameras[1].row_stride = 100;
    header.cameras[1].image_offset = cam120_end;
    let payload_len = (cam120_end + 100 * 20) as usize;
    let pair = header.validate(payload_len, &rig()).unwrap();
    let cam120 = pair.image(CameraId::Cam120);
    assert_eq!(cam120.byte_range(), 64..64 + 128 * 60);
    assert_eq!(
        cam120.nv12_planes(),
        Some((64..64 + 128 * 40, 64 + 128 * 40..64 + 128 * 60))
    );
    assert_eq!(pair.image(CameraId::Cam60).format(), PixelFormat::Bgr8);
}

#[test]
fn rejects_bad_magic() {
    let error = rejection(|h| h.magic = 0);
    assert_eq!(error, FrameValidationError::BadMagic { found: 0 });
    assert_eq!(error.reason(), RejectReason::BadMagic);
    assert!(error.to_string().contains("magic is 0x00000000"), "{error}");
}

#[test]
fn rejects_unsupported_version() {
    let error = rejection(|h| h.version = 2);
    assert_eq!(
        error,
        FrameValidationError::UnsupportedVersion {
            found: 2,
            supported: 1
        }
    );
    assert_eq!(error.reason(), RejectReason::UnsupportedVersion);
}

#[test]
fn rejects_calibration_mismatch() {
    let (header, payload_len) = good_header();
    let rig = RigLimits {
        calibration_id: Some(8),
        ..rig()
    };
    let error = header.validate(payload_len, &rig).unwrap_err();
    assert_eq!(
        error,
        FrameValidationError::CalibrationMismatch {
            found: 7,
            expected: 8
        }
    );
    assert_eq!(error.reason(), RejectReason::CalibrationMismatch);
}

#[test]
fn rejects_unknown_pixel_format() {
    let error = rejection(|h| h.cameras[1].pixel_format = 0);
    assert_eq!(
        error,
        FrameValidationError::UnknownPixelFormat {
            camera: CameraId::Cam60,
            code: 0
        }
    );
    assert_eq!(error.reason(), RejectReason::UnknownPixelFormat);
    assert!(
        error.to_string().starts_with("cam60 pixel_format"),
        "{error}"
    );
}

#[test]
fn rejects_pixel_format_not_accepted() {
    let (header, payload_len) = good_header();
    let rig = RigLimits {
        accepted_formats: PixelFormatSet::only(PixelFormat::Nv12).with(PixelFormat::Bgr8),
        ..rig()
    };
    let error = header.validate(payload_len, &rig).unwrap_err();
    assert_eq!(
        error,
        FrameValidationError::PixelFormatNotAccepted {
            camera: CameraId::Cam120,
            format: PixelFormat::Rgb8
        }
    );
    assert_eq!(error.reason(), RejectReason::PixelFormatNotAccepted);
}

#[test]
fn rejects_empty_image() {
    let error = rejection(|h| h.cameras[0].height = 0);
    assert_eq!(
        error,
        FrameValidationError::EmptyImage {
            camera: CameraId::Cam120,
            width: 64,
            height: 0
        }
    );
    assert_eq!(error.reason(), RejectReason::EmptyImage);
}

#[test]
fn rejects_dimension_too_large() {
    let error = rejection(|h| h.cameras[0].width = 8193);
    assert_eq!(
        error,
        FrameValidationError::DimensionTooLarge {
            camera: CameraId::Cam120,
            width: 8193,
            height: 40,
            max: 8192
        }
    );
    assert_eq!(error.reason(), RejectReason::DimensionTooLarge);
}

#[test]
fn rejects_dimension_mismatch() {
    let error = rejection(|h| h.cameras[1].width = 30);
    assert_eq!(
        error,
        FrameValidationError::DimensionMismatch {
            camera: CameraId::Cam60,
            width: 30,
            height: 20,
            expected_width: 32,
            expected_height: 20
        }
    );
    assert_eq!(error.reason(), RejectReason::DimensionMismatch);
    assert!(error.to_string().contains("30×20"), "{error}");
}

#[test]
fn rejects_odd_nv12_dimensions() {
    let (header, payload_len) = good_header();
    let mut header = header;
    header.cameras[1].pixel_format = PixelFormat::Nv12.code();
    header.cameras[1].height = 21;
    let rig = RigLimits::new(CAM120, (32, 21));
    let error = header.validate(payload_len, &rig).unwrap_err();
    assert_eq!(
        error,
        FrameValidationError::OddNv12Dimensions {
            camera: CameraId::Cam60,
            width: 32,
            height: 21
        }
    );
    assert_eq!(error.reason(), RejectReason::OddNv12Dimensions);
}

#[test]
fn rejects_stride_too_small() {
    let error = rejection(|h| h.cameras[0].row_stride = 191);
    assert_eq!(
        error,
        FrameValidationError::StrideTooSmall {
            camera: CameraId::Cam120,
            format: PixelFormat::Rgb8,
            row_stride: 191,
            min_row_stride: 192
        }
    );
    assert_eq!(error.reason(), RejectReason::StrideTooSmall);
    // NV12 rows need only `width` bytes.
    let error = rejection(|h| {
        h.cameras[0].pixel_format = PixelFormat::Nv12.code();
        h.cameras[0].row_stride = 63;
    });
    assert!(matches!(
        error,
        FrameValidationError::StrideTooSmall {
            min_row_stride: 64,
            ..
        }
    ));
}

#[test]
fn rejects_image_out_of_bounds() {
    let (header, payload_len) = good_header();
    let error = header.validate(payload_len - 1, &rig()).unwrap_err();
    assert_eq!(
        error,
        FrameValidationError::ImageOutOfBounds {
            camera: CameraId::Cam60,
            image_offset: 7680,
            image_len: 1920,
            payload_len: payload_len - 1
        }
    );
    assert_eq!(error.reason(), RejectReason::ImageOutOfBounds);
}

#[test]
fn rejects_an_offset_that_would_overflow() {
    let error = rejection(|h| h.cameras[1].image_offset = u64::MAX - 10);
    assert!(matches!(
        error,
        FrameValidationError::ImageOutOfBounds {
            camera: CameraId::Cam60,
            image_offset,
            ..
        } if image_offset == u64::MAX - 10
    ));
    let error = rejection(|h| {
        h.cameras[0].row_stride = u32::MAX;
    });
    assert_eq!(error.reason(), RejectReason::ImageOutOfBounds);
}

#[test]
fn rejects_images_overlap() {
    let error = rejection(|h| h.cameras[1].image_offset = 7679);
    // Still inside a payload large enough for the shifted CAM-60 image.
    let (mut header, payload_len) = good_header();
    header.cameras[1].image_offset = 7679;
    assert_eq!(header.validate(payload_len, &rig()).unwrap_err(), error);
    assert_eq!(
        error,
        FrameValidationError::ImagesOverlap {
            cam120: 0..7680,
            cam60: 7679..9599
        }
    );
    assert_eq!(error.reason(), RejectReason::ImagesOverlap);
    // Identical offsets overlap too.
    let (mut header, payload_len) = good_header();
    header.cameras[0].image_offset = 7680;
    header.cameras[1].image_offset = 7680;
    assert_eq!(
        header
            .validate(payload_len + 7680, &rig())
            .unwrap_err()
            .reason(),
        RejectReason::ImagesOverlap
    );
}

#[test]
fn rejects_capture_skew_too_large() {
    let (header, payload_len) = good_header();
    let rig = RigLimits {
        max_capture_skew_ns: Some(199),
        ..rig()
    };
    let error = header.validate(payload_len, &rig).unwrap_err();
    assert_eq!(
        error,
        FrameValidationError::CaptureSkewTooLarge {
            skew_ns: 200,
            max_skew_ns: 199
        }
    );
    assert_eq!(error.reason(), RejectReason::CaptureSkewTooLarge);
    let rig = RigLimits {
        max_capture_skew_ns: Some(200),
        ..rig
    };
    assert!(header.validate(payload_len, &rig).is_ok());
}

#[test]
fn every_reason_is_reachable_and_reported_with_its_camera() {
    let error = rejection(|h| h.cameras[1].row_stride = 1);
    let event = RejectedFrameEvent::new(42, 99, &error);
    assert_eq!(event.reject_reason(), Some(RejectReason::StrideTooSmall));
    assert_eq!(event.camera, CameraId::Cam60.code());
    assert_eq!((event.value, event.limit), (1, 96));
    assert_eq!((event.sequence, event.timestamp_ns), (42, 99));
    let event = RejectedFrameEvent::new(1, 2, &rejection(|h| h.magic = 5));
    assert_eq!(event.camera, NO_CAMERA);
    assert_eq!(event.value, 5);
}

#[test]
fn header_bytes_round_trip() {
    let (header, _) = good_header();
    let bytes = header.to_bytes();
    assert_eq!(&bytes[0..4], b"SSFP");
    assert_eq!(FramePairHeader::from_bytes(&bytes), Some(header));
    assert_eq!(FramePairHeader::from_bytes(&bytes[1..]), None);
    // CAM-60's image_offset lives at 24 + 32 + 8.
    assert_eq!(u64::from_le_bytes(bytes[64..72].try_into().unwrap()), 7680);
}

/// Headers near the valid region: each field is either the good value or an arbitrary one.
fn nearly_valid_header() -> impl Strategy<Value = (FramePairHeader, usize)> {
    let (good, good_len) = good_header();
    let formats = prop_oneof![
        Just(PixelFormat::Rgb8.code()),
        Just(PixelFormat::Bgr8.code()),
        Just(PixelFormat::Nv12.code()),
        any::<u32>(),
    ];
    let camera = move |frame: CameraFrame| {
        (
            prop_oneof![Just(frame.image_offset), 0u64..20_000, any::<u64>()],
            prop_oneof![Just(frame.row_stride), 0u32..400, any::<u32>()],
            formats.clone(),
            prop_oneof![
                4 => Just((frame.width, frame.height)),
                1 => (0u32..70, 0u32..70),
                1 => (any::<u32>(), any::<u32>()),
            ],
        )
            .prop_map(
                move |(image_offset, row_stride, pixel_format, (width, height))| CameraFrame {
                    image_offset,
                    row_stride,
                    pixel_format,
                    width,
                    height,
                    ..frame
                },
            )
    };
    (
        camera(good.cameras[0]),
        camera(good.cameras[1]),
        prop_oneof![Just(good_len), 0usize..40_000, any::<usize>()],
    )
        .prop_map(move |(cam120, cam60, payload_len)| {
            (
                FramePairHeader {
                    cameras: [cam120, cam60],
                    ..good
                },
                payload_len,
            )
        })
}

fn assert_accepted_ranges_are_sound(header: &FramePairHeader, payload_len: usize) {
    if let Ok(pair) = header.validate(payload_len, &rig()) {
        let a = pair.image(CameraId::Cam120).byte_range();
        let b = pair.image(CameraId::Cam60).byte_range();
        for (camera, range) in [(CameraId::Cam120, &a), (CameraId::Cam60, &b)] {
            let image = pair.image(camera);
            assert!(range.start <= range.end && range.end <= payload_len);
            assert!(
                image.row_stride() >= image.format().min_row_stride(image.width() as u32) as usize
            );
            let rows = image.format().stored_rows(image.height() as u32) as usize;
            assert_eq!(range.len(), rows * image.row_stride());
        }
        assert!(a.end <= b.start || b.end <= a.start, "{a:?} overlaps {b:?}");
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(4096))]

    #[test]
    fn validate_never_panics_on_arbitrary_bytes(
        bytes in proptest::collection::vec(any::<u8>(), FramePairHeader::SIZE),
        payload_len in any::<usize>(),
        magic_ok in any::<bool>(),
    ) {
        let mut header = FramePairHeader::from_bytes(&bytes).unwrap();
        if magic_ok {
            header.magic = semshare_proto::FRAME_PAIR_MAGIC;
            header.version = semshare_proto::FRAME_PAIR_VERSION;
        }
        let _ = header.validate(payload_len, &rig());
        let _ = header.validate(payload_len, &RigLimits::new((8192, 8192), (8192, 8192)));
        assert_accepted_ranges_are_sound(&header, payload_len);
    }

    #[test]
    fn accepted_headers_lie_inside_the_payload((header, payload_len) in nearly_valid_header()) {
        assert_accepted_ranges_are_sound(&header, payload_len);
        if let Err(error) = header.validate(payload_len, &rig()) {
            let event = RejectedFrameEvent::new(header.sequence, 0, &error);
            prop_assert_eq!(RejectReason::from_code(event.reason), Some(error.reason()));
            prop_assert!(!error.to_string().is_empty());
        }
    }
}

#[test]
fn the_nearly_valid_strategy_exercises_both_outcomes() {
    use proptest::strategy::ValueTree;
    let mut runner = proptest::test_runner::TestRunner::deterministic();
    let strategy = nearly_valid_header();
    let mut reasons = std::collections::HashSet::new();
    let mut accepted = 0;
    for _ in 0..4096 {
        let (header, payload_len) = strategy.new_tree(&mut runner).unwrap().current();
        match header.validate(payload_len, &rig()) {
            Ok(_) => accepted += 1,
            Err(error) => {
                reasons.insert(error.reason());
            }
        }
    }
    assert!(accepted > 40, "only {accepted} accepted");
    assert!(reasons.len() >= 7, "only {reasons:?}");
}
