//! The clients against themselves, with no daemon: a `SensorClient` publishes, a test "echo"
//! reads the frames service with iceoryx2 and publishes label maps, a `PlannerClient` consumes
//! them.

use core::time::Duration;

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use semshare_client::proto::{
    CLASS_TABLE_ID, CameraId, FRAMES_SERVICE, FramePairHeader, InferenceMode, LABEL_MAP_MAGIC,
    LABEL_MAP_VERSION, LABELS_EVENT, LABELS_SERVICE, LabelMapHeader, LabelMapValidationError,
    PixelFormat, RigLimits, RigName, WakeEvent, frames_service_name, labels_event_service_name,
    labels_service_name, monotonic_now_ns,
};
use semshare_client::{
    FramePairPublishError, ImageGeometry, LabelMapWaitError, LabelPairWaitError, PlannerClient,
    SensorClient, SensorGeometry,
};

/// A shared-memory prefix no other test or process uses.
fn isolated_prefix(test: &str) -> String {
    format!("semshare_client_{test}_{}_", std::process::id())
}

/// Removes the per-prefix files iceoryx2 leaves once every node of the prefix is gone.
fn remove_leftovers(prefix: &str) {
    let Ok(entries) = std::fs::read_dir("/dev/shm") else {
        return;
    };
    for entry in entries.flatten() {
        if entry.file_name().to_string_lossy().starts_with(prefix) {
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

fn rig() -> RigName {
    RigName::new("client-test").unwrap()
}

/// The daemon's side, reduced to what the tests need.
struct Echo {
    frames: Subscriber<ipc::Service, [u8], FramePairHeader>,
    labels: [Publisher<ipc::Service, [u8], LabelMapHeader>; 2],
    notifiers: [iceoryx2::port::notifier::Notifier<ipc::Service>; 2],
    _node: Node<ipc::Service>,
}

impl Echo {
    fn new(prefix: &str, max_label_len: usize) -> Echo {
        let mut config = Config::default();
        config.global.prefix = FileName::new(prefix.as_bytes()).unwrap();
        let node = NodeBuilder::new()
            .config(&config)
            .create::<ipc::Service>()
            .unwrap();
        let settings = FRAMES_SERVICE;
        let frames = node
            .service_builder(&ServiceName::new(&frames_service_name(&rig())).unwrap())
            .publish_subscribe::<[u8]>()
            .user_header::<FramePairHeader>()
            .max_publishers(settings.max_publishers)
            .max_subscribers(settings.max_subscribers)
            .max_nodes(settings.max_nodes)
            .subscriber_max_buffer_size(settings.subscriber_max_buffer_size)
            .subscriber_max_borrowed_samples(settings.subscriber_max_borrowed_samples)
            .history_size(settings.history_size)
            .enable_safe_overflow(settings.enable_safe_overflow)
            .open_or_create()
            .unwrap()
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .unwrap();
        let publisher = |camera: CameraId| {
            let settings = LABELS_SERVICE;
            node.service_builder(&ServiceName::new(&labels_service_name(&rig(), camera)).unwrap())
                .publish_subscribe::<[u8]>()
                .user_header::<LabelMapHeader>()
                .max_publishers(settings.max_publishers)
                .max_subscribers(settings.max_subscribers)
                .max_nodes(settings.max_nodes)
                .subscriber_max_buffer_size(settings.subscriber_max_buffer_size)
                .subscriber_max_borrowed_samples(settings.subscriber_max_borrowed_samples)
                .history_size(settings.history_size)
                .enable_safe_overflow(settings.enable_safe_overflow)
                .open_or_create()
                .unwrap()
                .publisher_builder()
                .initial_max_slice_len(max_label_len)
                .allocation_strategy(AllocationStrategy::Static)
                .max_loaned_samples(1)
                .create()
                .unwrap()
        };
        let notifier = |camera: CameraId| {
            let settings = LABELS_EVENT;
            node.service_builder(
                &ServiceName::new(&labels_event_service_name(&rig(), camera)).unwrap(),
            )
            .event()
            .max_notifiers(settings.max_notifiers)
            .max_listeners(settings.max_listeners)
            .max_nodes(settings.max_nodes)
            .event_id_max_value(settings.event_id_max_value)
            .notifier_dead_event(EventId::new(WakeEvent::NotifierDied.id()))
            .open_or_create()
            .unwrap()
            .notifier_builder()
            .default_event_id(EventId::new(WakeEvent::LabelMapPublished.id()))
            .create()
            .unwrap()
        };
        Echo {
            frames,
            labels: [publisher(CameraId::Cam120), publisher(CameraId::Cam60)],
            notifiers: [notifier(CameraId::Cam120), notifier(CameraId::Cam60)],
            _node: node,
        }
    }

    /// Receives one frame pair and checks it against `rig`.
    fn receive(&self, rig: &RigLimits) -> Option<(FramePairHeader, Vec<Vec<u8>>)> {
        let sample = self.frames.receive().unwrap()?;
        let header = *sample.user_header();
        let pair = header.validate(sample.payload().len(), rig).unwrap();
        let images = CameraId::ALL
            .map(|camera| pair.image(camera).bytes(sample.payload()).to_vec())
            .to_vec();
        Some((header, images))
    }

    /// Publishes a label map of `camera` for frame `sequence`: every pixel `fill`, with the header
    /// passed through `edit` before sending.
    fn publish(
        &self,
        camera: CameraId,
        sequence: u64,
        (width, height): (u32, u32),
        fill: u8,
        edit: impl FnOnce(&mut LabelMapHeader),
    ) {
        let now = monotonic_now_ns();
        let mut header = LabelMapHeader {
            magic: LABEL_MAP_MAGIC,
            version: LABEL_MAP_VERSION,
            sequence,
            capture_timestamp_ns: now,
            receive_timestamp_ns: now,
            inference_start_timestamp_ns: now,
            publish_timestamp_ns: now,
            model_id: 0,
            camera_id: camera.code(),
            width,
            height,
            class_table_id: CLASS_TABLE_ID,
            mode: InferenceMode::Baseline.code(),
            flags: 0,
        };
        edit(&mut header);
        let mut sample = self.labels[camera.index()]
            .loan_slice_uninit((width * height) as usize)
            .unwrap();
        *sample.user_header_mut() = header;
        sample.write_from_fn(|_| fill).send().unwrap();
        self.notifiers[camera.index()].notify().unwrap();
    }
}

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
