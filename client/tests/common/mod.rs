//! The daemon's side of the contract, reduced to what the tests need.
#![allow(dead_code)]

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use semshare_client::proto::{
    CLASS_TABLE_ID, CameraId, FRAMES_SERVICE, FramePairHeader, InferenceMode, LABEL_MAP_MAGIC,
    LABEL_MAP_VERSION, LABELS_EVENT, LABELS_SERVICE, LabelMapHeader, RigLimits, RigName, WakeEvent,
    frames_service_name, labels_event_service_name, labels_service_name, monotonic_now_ns,
    open_event, open_pub_sub_slice,
};

pub use semshare_test_support::{
    remove_shm_files as remove_leftovers, unique_prefix as isolated_prefix,
};

pub fn rig() -> RigName {
    RigName::new("client-test").unwrap()
}

/// The daemon's side, reduced to what the tests need.
pub struct Echo {
    frames: Subscriber<ipc::Service, [u8], FramePairHeader>,
    labels: [Publisher<ipc::Service, [u8], LabelMapHeader>; 2],
    notifiers: [iceoryx2::port::notifier::Notifier<ipc::Service>; 2],
    _node: Node<ipc::Service>,
}

impl Echo {
    pub fn new(prefix: &str, max_label_len: usize) -> Echo {
        let mut config = Config::default();
        config.global.prefix = FileName::new(prefix.as_bytes()).unwrap();
        let node = NodeBuilder::new()
            .config(&config)
            .create::<ipc::Service>()
            .unwrap();
        let frames = open_pub_sub_slice::<u8, FramePairHeader>(
            &node,
            &frames_service_name(&rig()),
            &FRAMES_SERVICE,
        )
        .unwrap()
        .subscriber_builder()
        .buffer_size(1)
        .create()
        .unwrap();
        let publisher = |camera: CameraId| {
            open_pub_sub_slice::<u8, LabelMapHeader>(
                &node,
                &labels_service_name(&rig(), camera),
                &LABELS_SERVICE,
            )
            .unwrap()
            .publisher_builder()
            .initial_max_slice_len(max_label_len)
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(1)
            .create()
            .unwrap()
        };
        let notifier = |camera: CameraId| {
            open_event(
                &node,
                &labels_event_service_name(&rig(), camera),
                &LABELS_EVENT,
            )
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
    pub fn receive(&self, rig: &RigLimits) -> Option<(FramePairHeader, Vec<Vec<u8>>)> {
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
    pub fn publish(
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
            branch_end_timestamp_ns: now,
            join_end_timestamp_ns: now,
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

impl Echo {
    /// Answers every frame pair with both label maps (class `sequence % 6`), copying the
    /// capture timestamps, until `done` says stop.
    pub fn serve_until(&self, mut done: impl FnMut() -> bool) {
        while !done() {
            let Some(sample) = self.frames.receive().unwrap() else {
                std::thread::sleep(std::time::Duration::from_micros(200));
                continue;
            };
            let received = monotonic_now_ns();
            let header = *sample.user_header();
            drop(sample);
            for camera in CameraId::ALL {
                let frame = header.camera(camera);
                self.publish(
                    camera,
                    header.sequence,
                    (frame.width, frame.height),
                    (header.sequence % 6) as u8,
                    |h| {
                        h.capture_timestamp_ns = frame.capture_timestamp_ns;
                        h.receive_timestamp_ns = received;
                        h.inference_start_timestamp_ns = received;
                    },
                );
            }
        }
    }
}
