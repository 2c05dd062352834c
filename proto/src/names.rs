//! Service names derived from the rig name, and the iceoryx2 settings every party must use.

use crate::camera::CameraId;

/// The rig name of the shipped config (`models/default.toml`, `[rig] name`): what a daemon
/// started without a config serves, and what the clients use without `--rig`.
pub const DEFAULT_RIG_NAME: &str = "default";

/// The longest rig name: every derived service name stays far below iceoryx2's 255 bytes.
const MAX_RIG_NAME_LEN: usize = 64;

/// A rig's name, the root of its service names: 1 to 64 ASCII letters, digits, `-` or `_`.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct RigName(String);

/// A string is not a valid [`RigName`].
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum RigNameError {
    /// The name is empty.
    #[error("rig name is empty")]
    Empty,
    /// The name is longer than 64 bytes.
    #[error("rig name has {len} bytes, at most {MAX_RIG_NAME_LEN} are allowed")]
    TooLong {
        /// Bytes in the name.
        len: usize,
    },
    /// The name holds a character other than ASCII letters, digits, `-` and `_`.
    #[error("rig name holds {character:?}; only ASCII letters, digits, '-' and '_' are allowed")]
    InvalidCharacter {
        /// The first offending character.
        character: char,
    },
}

impl RigName {
    /// Checks `name` and wraps it.
    pub fn new(name: &str) -> Result<RigName, RigNameError> {
        if name.is_empty() {
            return Err(RigNameError::Empty);
        }
        if name.len() > MAX_RIG_NAME_LEN {
            return Err(RigNameError::TooLong { len: name.len() });
        }
        if let Some(character) = name
            .chars()
            .find(|c| !(c.is_ascii_alphanumeric() || *c == '-' || *c == '_'))
        {
            return Err(RigNameError::InvalidCharacter { character });
        }
        Ok(RigName(name.to_owned()))
    }

    /// The name.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl core::fmt::Display for RigName {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(&self.0)
    }
}

/// `semshare/<rig>/frames`: publish-subscribe, user header
/// [`FramePairHeader`](crate::FramePairHeader), payload `[u8]`; sensor → daemon.
pub fn frames_service_name(rig: &RigName) -> String {
    format!("semshare/{rig}/frames")
}

/// `semshare/<rig>/frames/event`: event service the sensor notifies with
/// [`WakeEvent::FramePairPublished`] after each send.
pub fn frames_event_service_name(rig: &RigName) -> String {
    format!("semshare/{rig}/frames/event")
}

/// `semshare/<rig>/labels/<camera>` (`cam120`, `cam60`): publish-subscribe, user header
/// [`LabelMapHeader`](crate::LabelMapHeader), payload `[u8]`; daemon → planners.
pub fn labels_service_name(rig: &RigName, camera: CameraId) -> String {
    format!("semshare/{rig}/labels/{camera}")
}

/// `semshare/<rig>/labels/<camera>/event`: event service the daemon notifies with
/// [`WakeEvent::LabelMapPublished`] after each send on that camera's labels service.
pub fn labels_event_service_name(rig: &RigName, camera: CameraId) -> String {
    format!("semshare/{rig}/labels/{camera}/event")
}

/// `semshare/<rig>/status`: publish-subscribe, payload
/// [`StatusHeartbeat`](crate::StatusHeartbeat), no user header; daemon → monitors.
pub fn status_service_name(rig: &RigName) -> String {
    format!("semshare/{rig}/status")
}

/// `semshare/<rig>/status/rejected`: publish-subscribe, payload
/// [`RejectedFrameEvent`](crate::RejectedFrameEvent), no user header; daemon → monitors.
pub fn rejected_frames_service_name(rig: &RigName) -> String {
    format!("semshare/{rig}/status/rejected")
}

/// `semshare/<rig>/status/event`: event service the daemon notifies with
/// [`WakeEvent::HeartbeatPublished`] and [`WakeEvent::FrameRejected`].
pub fn status_event_service_name(rig: &RigName) -> String {
    format!("semshare/{rig}/status/event")
}

/// `semshare/<rig>/control`: event service monitors notify with
/// [`WakeEvent::ReloadRequested`] to make the daemon reload its weights (as `SIGHUP` does).
pub fn control_service_name(rig: &RigName) -> String {
    format!("semshare/{rig}/control")
}

/// `semshare/<rig>/bridge/<direction>/status` (`out`, `in`): publish-subscribe, payload
/// [`BridgeHeartbeat`](crate::BridgeHeartbeat), no user header; a `semshare-bridge` →
/// monitors. The bridge puts the same heartbeat on the network under the same name.
pub fn bridge_status_service_name(rig: &RigName, direction: crate::BridgeDirection) -> String {
    format!("semshare/{rig}/bridge/{direction}/status")
}

/// The event ids sent on the event services. Listeners ignore ids they do not know.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(usize)]
pub enum WakeEvent {
    /// A frame pair was sent on the frames service.
    FramePairPublished = 1,
    /// A label map was sent on the camera's labels service.
    LabelMapPublished = 2,
    /// A heartbeat was sent on the status service.
    HeartbeatPublished = 3,
    /// A rejection was sent on the rejected-frames service.
    FrameRejected = 4,
    /// iceoryx2 found a notifier's process dead (configured as the service's notifier-dead event):
    /// the sensor, for the frames event; the daemon, for the others.
    NotifierDied = 5,
    /// A monitor asks the daemon to reload the weights named in its config (control service).
    ReloadRequested = 6,
}

impl WakeEvent {
    /// The iceoryx2 event id value.
    pub const fn id(self) -> usize {
        self as usize
    }

    /// The event with id value `id`, if any.
    pub const fn from_id(id: usize) -> Option<WakeEvent> {
        match id {
            1 => Some(WakeEvent::FramePairPublished),
            2 => Some(WakeEvent::LabelMapPublished),
            3 => Some(WakeEvent::HeartbeatPublished),
            4 => Some(WakeEvent::FrameRejected),
            5 => Some(WakeEvent::NotifierDied),
            6 => Some(WakeEvent::ReloadRequested),
            _ => None,
        }
    }
}

/// The settings of a publish-subscribe service. The creator sets all of them; an opener sets
/// them too so iceoryx2 refuses a service created with smaller limits or another overflow mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PubSubSettings {
    /// `max_publishers`.
    pub max_publishers: usize,
    /// `max_subscribers`.
    pub max_subscribers: usize,
    /// `max_nodes`.
    pub max_nodes: usize,
    /// `subscriber_max_buffer_size`, and the buffer size of every subscriber port.
    pub subscriber_max_buffer_size: usize,
    /// `subscriber_max_borrowed_samples`.
    pub subscriber_max_borrowed_samples: usize,
    /// `history_size`.
    pub history_size: usize,
    /// `enable_safe_overflow`: a full subscriber buffer drops its oldest sample.
    pub enable_safe_overflow: bool,
    /// The publisher port's `max_loaned_samples`.
    pub publisher_max_loaned_samples: usize,
}

impl PubSubSettings {
    /// How many samples each publisher preallocates in its data segment (iceoryx2 0.10:
    /// `max_subscribers·(buffer + borrowed) + history + loaned`); times the sample size, that is
    /// the shared memory the publisher reserves.
    pub const fn preallocated_samples(&self) -> usize {
        self.max_subscribers
            * (self.subscriber_max_buffer_size + self.subscriber_max_borrowed_samples)
            + self.history_size
            + self.publisher_max_loaned_samples
    }
}

/// The settings of an event service.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EventSettings {
    /// `max_notifiers`.
    pub max_notifiers: usize,
    /// `max_listeners`.
    pub max_listeners: usize,
    /// `max_nodes`.
    pub max_nodes: usize,
    /// `event_id_max_value`.
    pub event_id_max_value: usize,
}

/// Frames: one sensor, the daemon, and one spare subscriber (a recorder); latest frame wins;
/// the daemon's two branch threads may hold two frame pairs at once.
pub const FRAMES_SERVICE: PubSubSettings = PubSubSettings {
    max_publishers: 1,
    max_subscribers: 2,
    max_nodes: 4,
    subscriber_max_buffer_size: 1,
    subscriber_max_borrowed_samples: 2,
    history_size: 0,
    enable_safe_overflow: true,
    publisher_max_loaned_samples: 1,
};

/// Each labels service: the daemon and up to four planners or monitors; latest map wins.
pub const LABELS_SERVICE: PubSubSettings = PubSubSettings {
    max_publishers: 1,
    max_subscribers: 4,
    max_nodes: 6,
    subscriber_max_buffer_size: 1,
    subscriber_max_borrowed_samples: 1,
    history_size: 0,
    enable_safe_overflow: true,
    publisher_max_loaned_samples: 1,
};

/// Heartbeats: a late subscriber gets the latest one at once (history 1).
pub const HEARTBEAT_SERVICE: PubSubSettings = PubSubSettings {
    max_publishers: 1,
    max_subscribers: 8,
    max_nodes: 10,
    subscriber_max_buffer_size: 1,
    subscriber_max_borrowed_samples: 1,
    history_size: 1,
    enable_safe_overflow: true,
    publisher_max_loaned_samples: 1,
};

/// Rejections: a monitor sees up to the last 16; the daemon never blocks on them.
pub const REJECTED_FRAMES_SERVICE: PubSubSettings = PubSubSettings {
    max_publishers: 1,
    max_subscribers: 8,
    max_nodes: 10,
    subscriber_max_buffer_size: 16,
    subscriber_max_borrowed_samples: 2,
    history_size: 0,
    enable_safe_overflow: true,
    publisher_max_loaned_samples: 1,
};

/// A bridge's heartbeat service (per direction): as the daemon's status service, one
/// publisher (the bridge), history 1 so a new monitor gets the latest at once.
pub const BRIDGE_HEARTBEAT_SERVICE: PubSubSettings = HEARTBEAT_SERVICE;

/// The frames event service: the sensor notifies, the daemon (and a recorder) listen.
pub const FRAMES_EVENT: EventSettings = EventSettings {
    max_notifiers: 1,
    max_listeners: 2,
    max_nodes: 4,
    event_id_max_value: 15,
};

/// Each labels event service: the daemon notifies, planners listen.
pub const LABELS_EVENT: EventSettings = EventSettings {
    max_notifiers: 1,
    max_listeners: 4,
    max_nodes: 6,
    event_id_max_value: 15,
};

/// The status event service: the daemon notifies, monitors listen.
pub const STATUS_EVENT: EventSettings = EventSettings {
    max_notifiers: 1,
    max_listeners: 8,
    max_nodes: 10,
    event_id_max_value: 15,
};

/// The control event service: monitors (`semshare reload`) notify, the daemon listens.
pub const CONTROL_EVENT: EventSettings = EventSettings {
    max_notifiers: 4,
    max_listeners: 1,
    max_nodes: 6,
    event_id_max_value: 15,
};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rig_names_are_checked() {
        assert_eq!(RigName::new("test-rig_01").unwrap().as_str(), "test-rig_01");
        assert_eq!(RigName::new(""), Err(RigNameError::Empty));
        assert_eq!(
            RigName::new(&"a".repeat(65)),
            Err(RigNameError::TooLong { len: 65 })
        );
        assert_eq!(
            RigName::new("a/b"),
            Err(RigNameError::InvalidCharacter { character: '/' })
        );
        assert!(RigName::new("rig ü").is_err());
    }

    #[test]
    fn service_names_are_distinct_valid_iceoryx2_names() {
        let rig = RigName::new(&"r".repeat(64)).unwrap();
        let names = [
            frames_service_name(&rig),
            frames_event_service_name(&rig),
            labels_service_name(&rig, CameraId::Cam120),
            labels_service_name(&rig, CameraId::Cam60),
            labels_event_service_name(&rig, CameraId::Cam120),
            labels_event_service_name(&rig, CameraId::Cam60),
            status_service_name(&rig),
            rejected_frames_service_name(&rig),
            status_event_service_name(&rig),
            bridge_status_service_name(&rig, crate::BridgeDirection::Out),
            bridge_status_service_name(&rig, crate::BridgeDirection::In),
        ];
        for (i, name) in names.iter().enumerate() {
            assert!(iceoryx2::prelude::ServiceName::new(name).is_ok(), "{name}");
            assert!(
                names[i + 1..].iter().all(|other| other != name),
                "{name} twice"
            );
        }
        let rig = RigName::new("test").unwrap();
        assert_eq!(frames_service_name(&rig), "semshare/test/frames");
        assert_eq!(
            labels_service_name(&rig, CameraId::Cam60),
            "semshare/test/labels/cam60"
        );
        assert_eq!(
            labels_event_service_name(&rig, CameraId::Cam120),
            "semshare/test/labels/cam120/event"
        );
        assert_eq!(status_service_name(&rig), "semshare/test/status");
    }

    #[test]
    fn wake_events_round_trip_below_the_max_id() {
        for id in 0..=FRAMES_EVENT.event_id_max_value {
            if let Some(event) = WakeEvent::from_id(id) {
                assert_eq!(event.id(), id);
            }
        }
        assert_eq!(WakeEvent::from_id(5), Some(WakeEvent::NotifierDied));
        assert_eq!(WakeEvent::from_id(0), None);
    }

    #[test]
    fn a_full_hd_frame_pair_reserves_under_a_hundred_megabytes() {
        let pair_bytes = 2 * 1920 * 1208 * 3;
        assert_eq!(FRAMES_SERVICE.preallocated_samples(), 7);
        assert!(FRAMES_SERVICE.preallocated_samples() * pair_bytes < 100_000_000);
        assert_eq!(LABELS_SERVICE.preallocated_samples(), 9);
        assert_eq!(HEARTBEAT_SERVICE.preallocated_samples(), 18);
    }
}
