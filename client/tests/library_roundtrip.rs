//! The clients against themselves, with no daemon: a `SensorClient` publishes, a test "echo"
//! reads the frames service with iceoryx2 and publishes label maps, a `PlannerClient` consumes
//! them.

use core::time::Duration;

use semshare_client::proto::{
    CameraId, LabelMapValidationError, PixelFormat, RigLimits, WaitStrategy, monotonic_now_ns,
};
use semshare_client::{
    FramePairPublishError, ImageGeometry, LabelMapWaitError, LabelPairWaitError, PlannerClient,
    SensorClient, SensorGeometry,
};

mod common;
use common::{Echo, isolated_prefix, remove_leftovers, rig};

#[test]
fn published_pairs_arrive_with_their_header_and_pixels() {
    let prefix = isolated_prefix("publish");
    {
        let mut geometry = SensorGeometry::new(
            ImageGeometry::rgb(6, 4),
            ImageGeometry::packed(4, 2, PixelFormat::Nv12),
        );
        geometry.cameras[0].row_stride = 20;
        geometry.calibration_id = 0xCA11B;
        let echo = Echo::new(&prefix, 1);
        let mut sensor = SensorClient::new(&prefix, &rig(), geometry).unwrap();
        let rig_limits = RigLimits::new((6, 4), (4, 2));

        let cam120: Vec<u8> = (0..6 * 4 * 3).map(|i| i as u8).collect();
        let cam60 = vec![7u8; 4 * 3];
        let before = monotonic_now_ns();
        let sent = sensor.publish_slices(&cam120, &cam60, None).unwrap();
        assert_eq!(sent.sequence, 1);
        assert_eq!(sent.delivered_to, 1);
        assert!(sent.capture_timestamps_ns[0] >= before);
        let (header, images) = echo.receive(&rig_limits).expect("a frame pair");
        assert_eq!(header.sequence, 1);
        assert_eq!(header.calibration_id, 0xCA11B);
        assert_eq!(header.cameras[0].row_stride, 20);
        assert_eq!(header.cameras[1].pixel_format, PixelFormat::Nv12.code());
        assert_eq!(header.cameras[1].image_offset % 64, 0);
        // Packed rows are spread to the 20-byte stride with zero padding.
        for (y, row) in images[0].chunks(20).enumerate() {
            assert_eq!(&row[..18], &cam120[y * 18..(y + 1) * 18]);
            assert_eq!(&row[18..], &[0, 0]);
        }
        assert_eq!(images[1], cam60);

        // In place, with given timestamps.
        let sent = sensor
            .publish_with(|pair| {
                let (cam120, cam60) = pair.images();
                cam120.set_capture_timestamp_ns(11);
                cam60.set_capture_timestamp_ns(12);
                for y in 0..4 {
                    cam120.write_row_from_fn(|x| (x + y) as u8)?;
                }
                cam60.write_image(&[9; 12])
            })
            .unwrap();
        assert_eq!(sent.sequence, 2);
        let (header, images) = echo.receive(&rig_limits).unwrap();
        assert_eq!(header.sequence, 2);
        assert_eq!(
            [
                header.cameras[0].capture_timestamp_ns,
                header.cameras[1].capture_timestamp_ns
            ],
            [11, 12]
        );
        assert_eq!(images[0][20 + 3], 4);
        assert_eq!(images[1], [9; 12]);

        // Incomplete or wrongly sized images are refused and not sent; the sequence is kept.
        let incomplete =
            sensor.publish_with(|pair| pair.image(CameraId::Cam60).write_image(&[1; 12]));
        assert!(matches!(
            incomplete,
            Err(FramePairPublishError::ImageIncomplete {
                camera: CameraId::Cam120,
                rows_written: 0,
                rows: 4
            })
        ));
        assert!(matches!(
            sensor.publish_slices(&cam120[1..], &cam60, None),
            Err(FramePairPublishError::ImageLength {
                camera: CameraId::Cam120,
                ..
            })
        ));
        assert!(echo.receive(&rig_limits).is_none());
        assert_eq!(sensor.next_sequence(), 3);

        // Latest frame wins.
        sensor
            .publish_slices(&cam120, &cam60, Some([1, 2]))
            .unwrap();
        sensor
            .publish_slices(&cam120, &cam60, Some([3, 4]))
            .unwrap();
        assert_eq!(echo.receive(&rig_limits).unwrap().0.sequence, 4);
        assert!(echo.receive(&rig_limits).is_none());
    }
    remove_leftovers(&prefix);
}

#[test]
fn planner_matches_label_maps_by_sequence() {
    let prefix = isolated_prefix("pair");
    {
        let echo = Echo::new(&prefix, 64);
        let mut planner = PlannerClient::new(&prefix, &rig()).unwrap();
        let size = (8, 4);

        echo.publish(CameraId::Cam120, 5, size, 1, |_| {});
        {
            let map = planner
                .wait_label_map(CameraId::Cam120, Duration::from_secs(5))
                .unwrap()
                .expect("a map");
            assert_eq!((map.sequence(), map.width(), map.height()), (5, 8, 4));
            assert_eq!(map.camera(), CameraId::Cam120);
            assert_eq!(map.labels(), [1; 32]);
            assert!(map.received_timestamp_ns() >= map.header().publish_timestamp_ns);
        }

        // Latest wins: CAM-120 frame 6 is overwritten by 7, which matches CAM-60 frame 7.
        echo.publish(CameraId::Cam120, 6, size, 1, |_| {});
        echo.publish(CameraId::Cam60, 7, size, 2, |_| {});
        echo.publish(CameraId::Cam120, 7, size, 3, |_| {});
        let pair = planner
            .wait_pair(Duration::from_secs(5))
            .unwrap()
            .expect("a pair");
        assert_eq!(pair.sequence(), 7);
        assert_eq!(pair.cam120.labels(), [3; 32]);
        assert_eq!(pair.get(CameraId::Cam60).labels(), [2; 32]);
    }
    remove_leftovers(&prefix);
}

#[test]
fn planner_waits_across_threads_for_a_pair() {
    let prefix = isolated_prefix("thread");
    {
        let mut planner = PlannerClient::new(&prefix, &rig()).unwrap();
        let echo_prefix = prefix.clone();
        let echo = std::thread::spawn(move || {
            let echo = Echo::new(&echo_prefix, 64);
            std::thread::sleep(Duration::from_millis(100));
            echo.publish(CameraId::Cam60, 1, (2, 2), 4, |_| {});
            std::thread::sleep(Duration::from_millis(50));
            echo.publish(CameraId::Cam120, 1, (2, 2), 5, |_| {});
            // Keep the publishers alive until the planner has the pair.
            std::thread::sleep(Duration::from_millis(500));
        });
        let pair = planner
            .wait_pair(Duration::from_secs(10))
            .unwrap()
            .expect("a pair");
        assert_eq!(pair.sequence(), 1);
        assert_eq!(pair.cam60.labels(), [4; 4]);
        drop(pair);
        echo.join().unwrap();
    }
    remove_leftovers(&prefix);
}

#[test]
fn waits_time_out_without_maps_and_on_unmatched_maps() {
    let prefix = isolated_prefix("timeout");
    {
        let echo = Echo::new(&prefix, 64);
        let mut planner = PlannerClient::new(&prefix, &rig()).unwrap();
        assert!(
            planner
                .wait_label_map(CameraId::Cam60, Duration::from_millis(30))
                .unwrap()
                .is_none()
        );
        assert!(planner.try_label_map(CameraId::Cam120).unwrap().is_none());
        echo.publish(CameraId::Cam120, 1, (2, 2), 0, |_| {});
        assert!(
            planner
                .wait_pair(Duration::from_millis(30))
                .unwrap()
                .is_none()
        );
    }
    remove_leftovers(&prefix);
}

/// A `wait_pair` that times out between a pair's two maps keeps the first: the next call
/// returns the pair (a planner polling with short timeouts lost such pairs before).
#[test]
fn a_pair_whose_maps_straddle_a_timeout_is_not_lost() {
    let prefix = isolated_prefix("straddle");
    {
        let echo = Echo::new(&prefix, 64);
        let mut planner = PlannerClient::new(&prefix, &rig()).unwrap();
        echo.publish(CameraId::Cam120, 3, (2, 2), 7, |_| {});
        assert!(
            planner
                .wait_pair(Duration::from_millis(30))
                .unwrap()
                .is_none()
        );
        echo.publish(CameraId::Cam60, 3, (2, 2), 8, |_| {});
        let pair = planner
            .wait_pair(Duration::from_secs(5))
            .unwrap()
            .expect("the pair whose CAM-120 map came before the timeout");
        assert_eq!(pair.sequence(), 3);
        assert_eq!(pair.cam120.labels(), [7; 4]);
        assert_eq!(pair.cam60.labels(), [8; 4]);
        drop(pair);
        // A held map is also what a single-camera wait gets first.
        echo.publish(CameraId::Cam60, 4, (2, 2), 9, |_| {});
        assert!(
            planner
                .wait_pair(Duration::from_millis(30))
                .unwrap()
                .is_none()
        );
        let map = planner
            .wait_label_map(CameraId::Cam60, Duration::from_secs(5))
            .unwrap()
            .expect("the held map");
        assert_eq!((map.sequence(), map.labels()), (4, &[9u8; 4][..]));
    }
    remove_leftovers(&prefix);
}

#[test]
fn malformed_label_maps_are_errors_not_panics() {
    let prefix = isolated_prefix("malformed");
    {
        let echo = Echo::new(&prefix, 64);
        let mut planner = PlannerClient::new(&prefix, &rig()).unwrap();
        let timeout = Duration::from_secs(5);

        echo.publish(CameraId::Cam120, 1, (4, 4), 0, |h| h.magic = 0xDEAD);
        assert!(matches!(
            planner.wait_label_map(CameraId::Cam120, timeout),
            Err(LabelMapWaitError::Invalid {
                camera: CameraId::Cam120,
                sequence: 1,
                error: LabelMapValidationError::BadMagic { found: 0xDEAD }
            })
        ));
        // A header claiming more pixels than the payload holds.
        echo.publish(CameraId::Cam60, 2, (4, 4), 0, |h| h.height = 8);
        assert!(matches!(
            planner.wait_label_map(CameraId::Cam60, timeout),
            Err(LabelMapWaitError::Invalid {
                error: LabelMapValidationError::PayloadLengthMismatch {
                    payload_len: 16,
                    expected_len: 32
                },
                ..
            })
        ));
        echo.publish(CameraId::Cam60, 3, (4, 4), 0, |h| h.camera_id = 0);
        assert!(matches!(
            planner.wait_label_map(CameraId::Cam60, timeout),
            Err(LabelMapWaitError::WrongCamera {
                camera: CameraId::Cam60,
                found: CameraId::Cam120
            })
        ));
        echo.publish(CameraId::Cam120, 4, (4, 4), 0, |h| h.mode = 0);
        assert!(matches!(
            planner.wait_pair(timeout),
            Err(LabelPairWaitError::LabelMap(LabelMapWaitError::Invalid {
                error: LabelMapValidationError::UnknownMode { code: 0 },
                ..
            }))
        ));
        // The client keeps working after bad data.
        echo.publish(CameraId::Cam120, 5, (4, 4), 1, |_| {});
        echo.publish(CameraId::Cam60, 5, (4, 4), 1, |_| {});
        assert_eq!(planner.wait_pair(timeout).unwrap().unwrap().sequence(), 5);
    }
    remove_leftovers(&prefix);
}

#[test]
fn a_sensor_refuses_geometry_the_daemon_would_reject() {
    let prefix = isolated_prefix("geometry");
    let odd_nv12 = SensorGeometry::new(
        ImageGeometry::packed(5, 3, PixelFormat::Nv12),
        ImageGeometry::rgb(4, 4),
    );
    assert!(SensorClient::new(&prefix, &rig(), odd_nv12).is_err());
    assert!(SensorClient::new("bad/prefix", &rig(), SensorGeometry::rgb((4, 4), (4, 4))).is_err());
    remove_leftovers(&prefix);
}

#[test]
fn wait_any_takes_maps_of_either_camera_as_they_come() {
    let prefix = isolated_prefix("any");
    {
        let echo = Echo::new(&prefix, 64);
        let mut planner = PlannerClient::new(&prefix, &rig()).unwrap();
        assert!(
            planner
                .wait_any(Duration::from_millis(20))
                .unwrap()
                .is_none()
        );
        echo.publish(CameraId::Cam60, 3, (2, 1), 1, |_| {});
        let map = planner.wait_any(Duration::from_secs(5)).unwrap().unwrap();
        assert_eq!((map.camera(), map.sequence()), (CameraId::Cam60, 3));
        drop(map);
        echo.publish(CameraId::Cam120, 4, (2, 1), 1, |_| {});
        let map = planner.wait_any(Duration::from_secs(5)).unwrap().unwrap();
        assert_eq!((map.camera(), map.sequence()), (CameraId::Cam120, 4));
    }
    remove_leftovers(&prefix);
}

/// Each strategy receives every pair of a stream paced by the planner's acknowledgements (so
/// latest-wins never drops one), the echo pausing between pairs so that each wait idles: spins,
/// yields and blocks are all taken, and the predictive wait learns the stream's period.
#[test]
fn every_wait_strategy_receives_every_pair() {
    for strategy in WaitStrategy::ALL {
        let prefix = isolated_prefix(&format!("strategy_{strategy}"));
        {
            let mut planner = PlannerClient::new(&prefix, &rig()).unwrap();
            planner.set_wait(strategy);
            assert_eq!(planner.wait_strategy(), strategy);
            let (ack, acks) = std::sync::mpsc::channel::<u64>();
            let echo_prefix = prefix.clone();
            let echo = std::thread::spawn(move || {
                let echo = Echo::new(&echo_prefix, 64);
                std::thread::sleep(Duration::from_millis(50));
                for sequence in 1..=24u64 {
                    // Alternate the pause: a short gap ends inside backoff's spin, a long one
                    // in its block; the maps of a pair come 0.3 ms apart.
                    std::thread::sleep(Duration::from_micros(if sequence % 2 == 0 {
                        20
                    } else {
                        3_000
                    }));
                    echo.publish(CameraId::Cam120, sequence, (2, 2), 1, |_| {});
                    std::thread::sleep(Duration::from_micros(300));
                    echo.publish(CameraId::Cam60, sequence, (2, 2), 2, |_| {});
                    let acked = acks.recv_timeout(Duration::from_secs(10)).unwrap();
                    assert_eq!(acked, sequence);
                }
            });
            for sequence in 1..=24u64 {
                // Three ways to wait: matched pairs, one camera after the other, either camera.
                let got = match sequence % 3 {
                    0 => planner
                        .wait_pair(Duration::from_secs(10))
                        .unwrap()
                        .expect("a pair")
                        .sequence(),
                    1 => {
                        let cam120 = planner
                            .wait_label_map(CameraId::Cam120, Duration::from_secs(10))
                            .unwrap()
                            .expect("a CAM-120 map")
                            .sequence();
                        let cam60 = planner
                            .wait_label_map(CameraId::Cam60, Duration::from_secs(10))
                            .unwrap()
                            .expect("a CAM-60 map")
                            .sequence();
                        assert_eq!(cam120, cam60, "{strategy}");
                        cam60
                    }
                    _ => {
                        let first = planner
                            .wait_any(Duration::from_secs(10))
                            .unwrap()
                            .expect("a map");
                        let (camera, first_sequence) = (first.camera(), first.sequence());
                        drop(first);
                        let second = planner
                            .wait_any(Duration::from_secs(10))
                            .unwrap()
                            .expect("its partner");
                        assert_ne!(second.camera(), camera, "{strategy}");
                        assert_eq!(second.sequence(), first_sequence, "{strategy}");
                        first_sequence
                    }
                };
                assert_eq!(got, sequence, "{strategy}");
                ack.send(sequence).unwrap();
            }
            echo.join().unwrap();
        }
        remove_leftovers(&prefix);
    }
}

#[test]
fn a_caller_given_due_time_is_only_a_hint() {
    let prefix = isolated_prefix("expected");
    {
        let echo = Echo::new(&prefix, 64);
        let mut planner = PlannerClient::new(&prefix, &rig()).unwrap();
        planner.set_wait(WaitStrategy::Predictive);
        // Due in an hour: the wait blocks, and a map that comes sooner still ends it.
        planner.expect_next_map_at(monotonic_now_ns() + 3_600_000_000_000);
        echo.publish(CameraId::Cam60, 1, (2, 2), 3, |_| {});
        let map = planner
            .wait_label_map(CameraId::Cam60, Duration::from_secs(10))
            .unwrap()
            .expect("a map");
        assert_eq!(map.labels(), [3; 4]);
        drop(map);
        // Due long ago: past the spin budget, the wait blocks and times out.
        planner.expect_next_map_at(1);
        assert!(
            planner
                .wait_any(Duration::from_millis(30))
                .unwrap()
                .is_none()
        );
    }
    remove_leftovers(&prefix);
}
