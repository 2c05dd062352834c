//! Bad frame pairs are each rejected with the right reason on the status services, and the
//! daemon goes on serving valid pairs.

use crate::serve_support::*;
use semshare_proto::{
    CameraId, FrameValidationError, NO_CAMERA, PixelFormat, RejectReason, RigLimits, RigName,
};

/// Turns a valid pair into a bad one.
type Corruption = dyn Fn(&mut semshare_proto::FramePairHeader, &mut Vec<u8>);

#[test]
fn bad_frames_are_rejected_with_their_reason_and_valid_frames_still_served() {
    let prefix = unique_prefix("bad");
    let rig_name = "bad";
    let daemon = DaemonProcess::start(&prefix, rig_name, 5_000);
    let rig = RigName::new(rig_name).unwrap();
    let node = node(&prefix);
    let planner = Planner::new(&node, &rig);
    let monitor = Monitor::new(&node, &rig);
    let mut rng = Rng(0x2545_f491_4f6c_dd1d);
    let (_, probe) = valid_pair(0, &mut rng);
    let sensor = Sensor::new(&node, &rig, probe.len());
    // The daemon accepts every pixel format of the contract.
    let limits = RigLimits::new(CAM120, CAM60);
    let mut rejected_by_reason = [0u64; 16];
    let mut sequence = 0u64;

    // Publishes one pair and checks the daemon's answer against the local validation.
    let mut check = |header: semshare_proto::FramePairHeader, payload: &[u8]| match header
        .validate(payload.len(), &limits)
    {
        Ok(_) => {
            sensor.publish(header, payload);
            planner.receive(CameraId::Cam120, header.sequence);
            planner.receive(CameraId::Cam60, header.sequence);
            None
        }
        Err(error) => {
            sensor.publish(header, payload);
            let event = monitor.next_rejection();
            assert_eq!(event.sequence, header.sequence, "{error}");
            assert_eq!(event.reject_reason(), Some(error.reason()), "{error}");
            assert_eq!(
                event.camera,
                error.camera().map_or(NO_CAMERA, CameraId::code),
                "{error}"
            );
            assert_eq!((event.value, event.limit), error.value_and_limit());
            rejected_by_reason[error.reason().code() as usize] += 1;
            Some(error)
        }
    };
    let mut next = |rng: &mut Rng| {
        sequence += 1;
        valid_pair(sequence, rng)
    };

    let named: Vec<(RejectReason, Box<Corruption>)> = vec![
        (
            RejectReason::ImageOutOfBounds,
            Box::new(|_, payload| payload.truncate(payload.len() - 1)),
        ),
        (
            RejectReason::DimensionMismatch,
            Box::new(|header, _| header.cameras[0].width = 32),
        ),
        (
            RejectReason::UnknownPixelFormat,
            Box::new(|header, _| header.cameras[1].pixel_format = 0x1234_5678),
        ),
        (
            RejectReason::UnknownPixelFormat,
            Box::new(|header, _| header.cameras[0].pixel_format = u32::from_le_bytes(*b"YUYV")),
        ),
        (
            RejectReason::StrideTooSmall,
            Box::new(|header, _| {
                header.cameras[1].pixel_format = PixelFormat::Nv12.code();
                header.cameras[1].row_stride = CAM60.0 - 1;
            }),
        ),
        (
            RejectReason::ImageOutOfBounds,
            // An NV12 image with the RGB8 stride needs 1.5× the RGB8 image's bytes.
            Box::new(|header, _| header.cameras[1].pixel_format = PixelFormat::Nv12.code()),
        ),
        (
            RejectReason::BadMagic,
            Box::new(|header, _| header.magic = 0),
        ),
        (
            RejectReason::UnsupportedVersion,
            Box::new(|header, _| header.version = 2),
        ),
        (
            RejectReason::EmptyImage,
            Box::new(|header, _| header.cameras[1].height = 0),
        ),
        (
            RejectReason::DimensionTooLarge,
            Box::new(|header, _| header.cameras[0].width = 9000),
        ),
        (
            RejectReason::StrideTooSmall,
            Box::new(|header, _| header.cameras[0].row_stride = 3),
        ),
        (
            RejectReason::ImagesOverlap,
            Box::new(|header, _| header.cameras[1].image_offset = 0),
        ),
        (
            RejectReason::ImageOutOfBounds,
            Box::new(|header, _| header.cameras[1].image_offset = u64::MAX - 1),
        ),
    ];
    for (reason, corrupt) in &named {
        let (mut header, mut payload) = next(&mut rng);
        corrupt(&mut header, &mut payload);
        let error: FrameValidationError = check(header, &payload).expect("a bad pair");
        assert_eq!(error.reason(), *reason, "{error}");
    }
    let (header, payload) = next(&mut rng);
    assert!(
        check(header, &payload).is_none(),
        "a valid pair is served after bad ones"
    );
    // BGR8 and NV12 are served, not rejected.
    let (mut header, payload) = next(&mut rng);
    header.cameras[0].pixel_format = PixelFormat::Bgr8.code();
    header.cameras[1].pixel_format = PixelFormat::Nv12.code();
    header.cameras[1].row_stride = CAM60.0;
    assert!(check(header, &payload).is_none(), "BGR8 + NV12 are served");

    // A few hundred random corruptions of a valid pair.
    let formats = [
        PixelFormat::Rgb8.code(),
        PixelFormat::Bgr8.code(),
        PixelFormat::Nv12.code(),
    ];
    let mut rejected = 0;
    for _ in 0..300 {
        let (mut header, mut payload) = next(&mut rng);
        for _ in 0..1 + rng.next_u64() % 3 {
            let camera = (rng.next_u64() % 2) as usize;
            let value = rng.next_u64();
            let small = (value % 200) as u32;
            match rng.next_u64() % 10 {
                0 => header.magic = value as u32,
                1 => header.version = small % 3,
                2 => header.cameras[camera].width = small,
                3 => header.cameras[camera].height = small,
                4 => header.cameras[camera].row_stride = small,
                5 => header.cameras[camera].image_offset = value % (payload.len() as u64 + 10),
                6 => header.cameras[camera].pixel_format = formats[(value % 3) as usize],
                7 => header.cameras[camera].pixel_format = value as u32,
                8 => payload.truncate(1 + (value as usize % payload.len())),
                _ => header.cameras[camera].image_offset = value,
            }
        }
        if check(header, &payload).is_some() {
            rejected += 1;
        }
    }
    assert!(
        rejected > 250,
        "the corruptions mostly make bad pairs ({rejected})"
    );
    let (header, payload) = next(&mut rng);
    assert!(
        check(header, &payload).is_none(),
        "a valid pair is served after random ones"
    );

    let total: u64 = rejected_by_reason.iter().sum();
    let heartbeat = monitor.heartbeat_where(|heartbeat| {
        heartbeat.frames_rejected >= total
            && heartbeat.frames_received == sequence
            && heartbeat.frames_in_flight == 0
    });
    assert_eq!(heartbeat.frames_rejected, total);
    assert_eq!(heartbeat.frames_rejected_by_reason, rejected_by_reason);
    // The counters add up (proto/README.md): every pair sent was received (each was awaited),
    // and each received one was rejected or processed.
    assert_eq!(
        heartbeat.accounted(),
        heartbeat.frames_received,
        "{heartbeat:?}"
    );
    assert_eq!(heartbeat.frames_failed, 0, "{heartbeat:?}");
    assert_eq!(
        heartbeat.frames_processed,
        sequence - total,
        "{heartbeat:?}"
    );
    assert_eq!(
        heartbeat.frames_dropped_stale, 0,
        "the rejected pairs between valid ones are not stale: {heartbeat:?}"
    );
    drop((sensor, planner, monitor, node));
    drop(daemon);
}
