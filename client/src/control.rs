//! Requests to the daemon over its control service (`semshare/<rig>/control`).

use iceoryx2::port::notifier::NotifierNotifyError;
use iceoryx2::prelude::*;
use semshare_proto::{CONTROL_EVENT, RigName, WakeEvent, control_service_name};

use crate::ipc::{IpcSetupError, create_node, service_name};

/// A reload request could not be sent.
#[derive(Debug, thiserror::Error)]
pub enum ReloadRequestError {
    /// The node, the control service or the notifier could not be made.
    #[error(transparent)]
    Setup(#[from] IpcSetupError),
    /// The notification failed.
    #[error("notifying {service:?} failed: {source:?}")]
    Notify {
        /// The service name.
        service: String,
        /// iceoryx2's reason.
        source: NotifierNotifyError,
    },
}

/// Asks the daemon serving `rig` under `prefix` to reload the weights named in its config, as
/// `SIGHUP` does. The outcome shows in its heartbeats (`reloads`, `reload_failures`,
/// `model_id`): this only delivers the request (to no one, when no daemon listens).
pub fn request_reload(prefix: &str, rig: &RigName) -> Result<(), ReloadRequestError> {
    let node = create_node(prefix, "semshare-control")?;
    let name = control_service_name(rig);
    let settings = CONTROL_EVENT;
    let notifier = node
        .service_builder(&service_name(&name)?)
        .event()
        .max_notifiers(settings.max_notifiers)
        .max_listeners(settings.max_listeners)
        .max_nodes(settings.max_nodes)
        .event_id_max_value(settings.event_id_max_value)
        .notifier_dead_event(EventId::new(WakeEvent::NotifierDied.id()))
        .open_or_create()
        .map_err(|source| IpcSetupError::Event {
            service: name.clone(),
            source,
        })?
        .notifier_builder()
        .default_event_id(EventId::new(WakeEvent::ReloadRequested.id()))
        .create()
        .map_err(|source| IpcSetupError::Notifier {
            service: name.clone(),
            source,
        })?;
    notifier
        .notify()
        .map_err(|source| ReloadRequestError::Notify {
            service: name,
            source,
        })?;
    Ok(())
}
