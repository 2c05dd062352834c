//! Freezes the wire layout documented in `README.md`: a change here is a new `.vN` type name.

use core::mem::{align_of, offset_of, size_of};

use iceoryx2::prelude::ZeroCopySend;
use semshare_proto::{
    CameraFrame, FramePairHeader, LabelMapHeader, REJECT_REASON_SLOTS, RejectedFrameEvent,
    StatusHeartbeat,
};

#[test]
fn camera_frame_layout() {
    assert_eq!(
        (size_of::<CameraFrame>(), align_of::<CameraFrame>()),
        (32, 8)
    );
    assert_eq!(offset_of!(CameraFrame, capture_timestamp_ns), 0);
    assert_eq!(offset_of!(CameraFrame, image_offset), 8);
    assert_eq!(offset_of!(CameraFrame, width), 16);
    assert_eq!(offset_of!(CameraFrame, height), 20);
    assert_eq!(offset_of!(CameraFrame, row_stride), 24);
    assert_eq!(offset_of!(CameraFrame, pixel_format), 28);
}

#[test]
fn frame_pair_header_layout() {
    assert_eq!(
        (size_of::<FramePairHeader>(), align_of::<FramePairHeader>()),
        (88, 8)
    );
    assert_eq!(offset_of!(FramePairHeader, magic), 0);
    assert_eq!(offset_of!(FramePairHeader, version), 4);
    assert_eq!(offset_of!(FramePairHeader, sequence), 8);
    assert_eq!(offset_of!(FramePairHeader, calibration_id), 16);
    assert_eq!(offset_of!(FramePairHeader, cameras), 24);
    // cameras[1] (CAM-60) starts at 24 + 32 = 56.
    assert_eq!(size_of::<[CameraFrame; 2]>(), 64);
}

#[test]
fn label_map_header_layout() {
    assert_eq!(
        (size_of::<LabelMapHeader>(), align_of::<LabelMapHeader>()),
        (96, 8)
    );
    assert_eq!(offset_of!(LabelMapHeader, magic), 0);
    assert_eq!(offset_of!(LabelMapHeader, version), 4);
    assert_eq!(offset_of!(LabelMapHeader, sequence), 8);
    assert_eq!(offset_of!(LabelMapHeader, capture_timestamp_ns), 16);
    assert_eq!(offset_of!(LabelMapHeader, receive_timestamp_ns), 24);
    assert_eq!(offset_of!(LabelMapHeader, inference_start_timestamp_ns), 32);
    assert_eq!(offset_of!(LabelMapHeader, publish_timestamp_ns), 40);
    assert_eq!(offset_of!(LabelMapHeader, model_id), 48);
    assert_eq!(offset_of!(LabelMapHeader, camera_id), 56);
    assert_eq!(offset_of!(LabelMapHeader, width), 60);
    assert_eq!(offset_of!(LabelMapHeader, height), 64);
    assert_eq!(offset_of!(LabelMapHeader, class_table_id), 68);
    assert_eq!(offset_of!(LabelMapHeader, mode), 72);
    assert_eq!(offset_of!(LabelMapHeader, flags), 76);
    assert_eq!(offset_of!(LabelMapHeader, branch_end_timestamp_ns), 80);
    assert_eq!(offset_of!(LabelMapHeader, join_end_timestamp_ns), 88);
}

#[test]
fn status_heartbeat_layout() {
    assert_eq!(
        (size_of::<StatusHeartbeat>(), align_of::<StatusHeartbeat>()),
        (240, 8)
    );
    assert_eq!(REJECT_REASON_SLOTS, 16);
    assert_eq!(offset_of!(StatusHeartbeat, magic), 0);
    assert_eq!(offset_of!(StatusHeartbeat, version), 4);
    assert_eq!(offset_of!(StatusHeartbeat, daemon_start_timestamp_ns), 8);
    assert_eq!(offset_of!(StatusHeartbeat, publish_timestamp_ns), 16);
    assert_eq!(offset_of!(StatusHeartbeat, uptime_ns), 24);
    assert_eq!(offset_of!(StatusHeartbeat, frames_received), 32);
    assert_eq!(offset_of!(StatusHeartbeat, frames_processed), 40);
    assert_eq!(offset_of!(StatusHeartbeat, frames_dropped_stale), 48);
    assert_eq!(offset_of!(StatusHeartbeat, frames_rejected), 56);
    assert_eq!(offset_of!(StatusHeartbeat, frames_rejected_by_reason), 64);
    assert_eq!(offset_of!(StatusHeartbeat, last_sequence), 192);
    assert_eq!(offset_of!(StatusHeartbeat, sensor_silent), 200);
    assert_eq!(offset_of!(StatusHeartbeat, mode), 204);
    assert_eq!(offset_of!(StatusHeartbeat, frames_failed), 208);
    assert_eq!(offset_of!(StatusHeartbeat, frames_in_flight), 216);
    assert_eq!(offset_of!(StatusHeartbeat, reloads), 220);
    assert_eq!(offset_of!(StatusHeartbeat, model_id), 224);
    assert_eq!(offset_of!(StatusHeartbeat, reload_failures), 232);
    assert_eq!(offset_of!(StatusHeartbeat, reserved), 236);
}

#[test]
fn rejected_frame_event_layout() {
    assert_eq!(
        (
            size_of::<RejectedFrameEvent>(),
            align_of::<RejectedFrameEvent>()
        ),
        (48, 8)
    );
    assert_eq!(offset_of!(RejectedFrameEvent, magic), 0);
    assert_eq!(offset_of!(RejectedFrameEvent, version), 4);
    assert_eq!(offset_of!(RejectedFrameEvent, sequence), 8);
    assert_eq!(offset_of!(RejectedFrameEvent, timestamp_ns), 16);
    assert_eq!(offset_of!(RejectedFrameEvent, reason), 24);
    assert_eq!(offset_of!(RejectedFrameEvent, camera), 28);
    assert_eq!(offset_of!(RejectedFrameEvent, value), 32);
    assert_eq!(offset_of!(RejectedFrameEvent, limit), 40);
}

fn type_name_of<T: ZeroCopySend>() -> &'static str {
    // SAFETY: `type_name` only returns the string given to `#[type_name]`; it is `unsafe` in
    // iceoryx2 because implementers must keep it unique, which this test checks.
    unsafe { <T as ZeroCopySend>::type_name() }
}

#[test]
fn type_names_carry_the_version() {
    assert_eq!(
        type_name_of::<FramePairHeader>(),
        "semshare.FramePairHeader.v1"
    );
    assert_eq!(type_name_of::<CameraFrame>(), "semshare.CameraFrame.v1");
    assert_eq!(
        type_name_of::<LabelMapHeader>(),
        "semshare.LabelMapHeader.v2"
    );
    assert_eq!(
        type_name_of::<StatusHeartbeat>(),
        "semshare.StatusHeartbeat.v3"
    );
    assert_eq!(
        type_name_of::<RejectedFrameEvent>(),
        "semshare.RejectedFrameEvent.v1"
    );
    // The payload of the frames and labels services is `[u8]`, whose element type name is this.
    assert_eq!(type_name_of::<u8>(), "u8");
}

#[test]
fn bridge_heartbeat_layout() {
    use semshare_proto::BridgeHeartbeat;
    assert_eq!(
        (size_of::<BridgeHeartbeat>(), align_of::<BridgeHeartbeat>()),
        (128, 8)
    );
    assert_eq!(offset_of!(BridgeHeartbeat, magic), 0);
    assert_eq!(offset_of!(BridgeHeartbeat, version), 4);
    assert_eq!(offset_of!(BridgeHeartbeat, bridge_start_timestamp_ns), 8);
    assert_eq!(offset_of!(BridgeHeartbeat, publish_timestamp_ns), 16);
    assert_eq!(offset_of!(BridgeHeartbeat, direction), 24);
    assert_eq!(offset_of!(BridgeHeartbeat, streams), 28);
    assert_eq!(offset_of!(BridgeHeartbeat, forwarded), 32);
    assert_eq!(offset_of!(BridgeHeartbeat, dropped), 56);
    assert_eq!(offset_of!(BridgeHeartbeat, malformed), 80);
    assert_eq!(offset_of!(BridgeHeartbeat, forwarded_bytes), 104);
    assert_eq!(offset_of!(BridgeHeartbeat, failed), 112);
    assert_eq!(offset_of!(BridgeHeartbeat, last_forward_timestamp_ns), 120);
    assert_eq!(
        type_name_of::<BridgeHeartbeat>(),
        "semshare.BridgeHeartbeat.v1"
    );
}
