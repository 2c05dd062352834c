//! The semshare shared-memory contract: the `#[repr(C)]` types exchanged over iceoryx2 between
//! sensor drivers, the `semshared` daemon and planners, the service names derived from a rig
//! name, pixel formats, the class table, and the validation of untrusted frame headers.
//!
//! `README.md` next to this crate documents every byte of it for clients in other languages.
//! This crate holds no iceoryx2 port code: it only names, sizes and checks what travels, opens
//! the services with the contract's settings ([`open_pub_sub`], [`open_event`]: the one
//! builder chain of the daemon, the clients and the test harnesses), and the rule of how a
//! receiver waits for it ([`WaitStrategy`], shared by clients and daemon).

#[cfg(not(target_endian = "little"))]
compile_error!(
    "the semshare shared-memory contract is little-endian; big-endian targets are unsupported"
);

mod bridge;
mod camera;
mod clock;
mod frame;
mod labels;
mod names;
mod open;
mod status;
mod wait;

pub use bridge::{
    BRIDGE_HEARTBEAT_MAGIC, BRIDGE_HEARTBEAT_VERSION, BridgeDirection, BridgeHeartbeat,
    BridgeStream,
};
pub use camera::CameraId;
pub use clock::{monotonic_now_ns, thread_cpu_time_ns};
pub use frame::{
    CameraFrame, CameraLimits, FRAME_PAIR_MAGIC, FRAME_PAIR_VERSION, FramePairHeader,
    FrameValidationError, MAX_IMAGE_DIMENSION, PixelFormat, PixelFormatSet, RigLimits,
    ValidatedFramePair, ValidatedImage,
};
pub use labels::{
    CLASS_TABLE_ID, CLASSES, Class, InferenceMode, LABEL_MAP_MAGIC, LABEL_MAP_VERSION, LabelFlags,
    LabelMapGeometry, LabelMapHeader, LabelMapValidationError,
};
pub use names::{
    BRIDGE_HEARTBEAT_SERVICE, CONTROL_EVENT, DEFAULT_RIG_NAME, EventSettings, FRAMES_EVENT,
    FRAMES_SERVICE, HEARTBEAT_SERVICE, LABELS_EVENT, LABELS_SERVICE, PubSubSettings,
    REJECTED_FRAMES_SERVICE, RigName, RigNameError, STATUS_EVENT, WakeEvent,
    bridge_status_service_name, control_service_name, frames_event_service_name,
    frames_service_name, labels_event_service_name, labels_service_name,
    rejected_frames_service_name, status_event_service_name, status_service_name,
};
pub use open::{ServiceOpenError, open_event, open_pub_sub, open_pub_sub_slice};
/// The colour matrix of NV12 images (`semshare-image`, one definition with the engine).
pub use semshare_image::color;
pub use status::{
    HEARTBEAT_INTERVAL_NS, NO_CAMERA, REJECT_REASON_SLOTS, REJECTED_FRAME_MAGIC,
    REJECTED_FRAME_VERSION, RejectReason, RejectedFrameEvent, STATUS_HEARTBEAT_MAGIC,
    STATUS_HEARTBEAT_VERSION, StatusHeartbeat,
};
pub use wait::{ArrivalPeriod, Idle, WaitStep, WaitStrategy, WaitStrategyParseError, WaitTuning};

/// Reads the little-endian `u32` at `offset` of `bytes` (callers checked the length).
fn read_u32(bytes: &[u8], offset: usize) -> u32 {
    let mut field = [0u8; 4];
    field.copy_from_slice(&bytes[offset..offset + 4]);
    u32::from_le_bytes(field)
}

/// Reads the little-endian `u64` at `offset` of `bytes` (callers checked the length).
fn read_u64(bytes: &[u8], offset: usize) -> u64 {
    let mut field = [0u8; 8];
    field.copy_from_slice(&bytes[offset..offset + 8]);
    u64::from_le_bytes(field)
}

/// Writes `value` little-endian at `offset` of `bytes`.
fn write_u32(bytes: &mut [u8], offset: usize, value: u32) {
    bytes[offset..offset + 4].copy_from_slice(&value.to_le_bytes());
}

/// Writes `value` little-endian at `offset` of `bytes`.
fn write_u64(bytes: &mut [u8], offset: usize, value: u64) {
    bytes[offset..offset + 8].copy_from_slice(&value.to_le_bytes());
}
