//! Requests to the daemon over its control service (`semshare/<rig>/control`).

use iceoryx2::port::notifier::NotifierNotifyError;
use iceoryx2::prelude::*;
use semshare_proto::{CONTROL_EVENT, RigName, WakeEvent, control_service_name, open_event};

use crate::ipc::{IpcSetupError, create_node};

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
    let notifier = open_event(&node, &name, &CONTROL_EVENT)
        .map_err(IpcSetupError::from)?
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
