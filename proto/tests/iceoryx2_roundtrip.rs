//! The contract types travel through real iceoryx2 services configured as `README.md` says.

use iceoryx2::port::event_id::EventId;
use iceoryx2::prelude::*;
use semshare_proto::{
    CameraFrame, CameraId, FRAMES_EVENT, FRAMES_SERVICE, FramePairHeader, PixelFormat, RigLimits,
    RigName, WakeEvent, frames_event_service_name, frames_service_name, open_event,
    open_pub_sub_slice,
};

/// A prefix for the shared-memory files of `test` that no other test or process uses.
fn isolated_prefix(test: &str) -> String {
    format!("semshare_proto_{test}_{}_", std::process::id())
}

fn isolated_config(prefix: &str) -> Config {
    let mut config = Config::default();
    config.global.prefix = FileName::new(prefix.as_bytes()).unwrap();
    config
}

/// Removes what iceoryx2 leaves behind for a prefix once all its nodes are gone (the small
/// per-prefix global management segment).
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

#[test]
fn a_frame_pair_travels_through_an_exactly_sized_service() {
    let prefix = isolated_prefix("frames");
    let config = isolated_config(&prefix);
    let node = NodeBuilder::new()
        .config(&config)
        .create::<ipc::Service>()
        .unwrap();
    let rig = RigName::new("proto-test").unwrap();
    let settings = FRAMES_SERVICE;
    let service =
        open_pub_sub_slice::<u8, FramePairHeader>(&node, &frames_service_name(&rig), &settings)
            .unwrap();

    let (width, height) = (16u32, 8u32);
    let image_len = (3 * width * height) as usize;
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(2 * image_len)
        .allocation_strategy(AllocationStrategy::Static)
        .max_loaned_samples(settings.publisher_max_loaned_samples)
        .create()
        .unwrap();
    let subscriber = service
        .subscriber_builder()
        .buffer_size(settings.subscriber_max_buffer_size)
        .create()
        .unwrap();

    // Latest frame wins: with buffer 1 and safe overflow, only sequence 2 is delivered.
    for sequence in 1..=2u64 {
        let mut sample = publisher.loan_slice_uninit(2 * image_len).unwrap();
        let frame = |offset: usize| CameraFrame {
            capture_timestamp_ns: 100 * sequence,
            image_offset: offset as u64,
            width,
            height,
            row_stride: 3 * width,
            pixel_format: PixelFormat::Rgb8.code(),
        };
        *sample.user_header_mut() = FramePairHeader::new(sequence, 0, [frame(0), frame(image_len)]);
        let sample = sample.write_from_fn(|i| (i / image_len) as u8 + 1);
        sample.send().unwrap();
    }

    let sample = subscriber.receive().unwrap().expect("a frame pair");
    assert!(subscriber.receive().unwrap().is_none());
    let header = *sample.user_header();
    assert_eq!(header.sequence, 2);
    let payload = sample.payload();
    let pair = header
        .validate(
            payload.len(),
            &RigLimits::new((width, height), (width, height)),
        )
        .unwrap();
    assert!(
        pair.image(CameraId::Cam120)
            .bytes(payload)
            .iter()
            .all(|&b| b == 1)
    );
    assert!(
        pair.image(CameraId::Cam60)
            .bytes(payload)
            .iter()
            .all(|&b| b == 2)
    );

    drop((sample, subscriber, publisher, service, node));
    remove_leftovers(&prefix);
}

#[test]
fn a_frame_pair_notification_wakes_a_waitset() {
    let prefix = isolated_prefix("event");
    let config = isolated_config(&prefix);
    {
        let node = NodeBuilder::new()
            .config(&config)
            .create::<ipc::Service>()
            .unwrap();
        let rig = RigName::new("proto-test").unwrap();
        let event = open_event(&node, &frames_event_service_name(&rig), &FRAMES_EVENT).unwrap();
        let listener = event.listener_builder().create().unwrap();
        let notifier = event
            .notifier_builder()
            .default_event_id(EventId::new(WakeEvent::FramePairPublished.id()))
            .create()
            .unwrap();

        let waitset = WaitSetBuilder::new().create::<ipc::Service>().unwrap();
        let guard = waitset.attach_notification(&listener).unwrap();
        notifier.notify().unwrap();

        let mut woken_by = Vec::new();
        waitset
            .wait_and_process_once_with_timeout(
                |attachment| {
                    if attachment.has_event_from(&guard) {
                        listener
                            .try_wait(|activation| woken_by.push(activation.id.as_value()))
                            .unwrap();
                    }
                    CallbackProgression::Continue
                },
                core::time::Duration::from_secs(5),
            )
            .unwrap();
        assert_eq!(woken_by, [WakeEvent::FramePairPublished.id()]);
    }
    remove_leftovers(&prefix);
}
