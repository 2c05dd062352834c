//! Node and service setup shared by the clients: config prefix, service names, the errors of
//! opening a service with the contract's settings.

use iceoryx2::node::NodeCreationFailure;
use iceoryx2::port::listener::ListenerCreateError;
use iceoryx2::port::notifier::NotifierCreateError;
use iceoryx2::port::publisher::PublisherCreateError;
use iceoryx2::port::subscriber::SubscriberCreateError;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetCreateError;
use semshare_proto::ServiceOpenError;

/// iceoryx2's default prefix of shared-memory files: the prefix of a daemon started without one.
pub const DEFAULT_PREFIX: &str = "iox2_";

/// Connecting a client to the daemon's services failed.
#[derive(Debug, thiserror::Error)]
pub enum IpcSetupError {
    /// The prefix is no valid file name prefix (empty, too long, or holds `/` or NUL).
    #[error("{prefix:?} is not a valid iceoryx2 prefix")]
    InvalidPrefix {
        /// The prefix given.
        prefix: String,
    },
    /// The iceoryx2 node could not be created.
    #[error("creating the iceoryx2 node failed: {0:?}")]
    Node(NodeCreationFailure),
    /// A service could not be opened or created with the contract's settings, for example
    /// because it exists with other types or smaller limits.
    #[error(transparent)]
    Open(#[from] ServiceOpenError),
    /// A publisher port could not be created (e.g. the service already has its one publisher).
    #[error("creating a publisher on {service:?} failed: {source:?}")]
    Publisher {
        /// The service name.
        service: String,
        /// iceoryx2's reason.
        source: PublisherCreateError,
    },
    /// A subscriber port could not be created (e.g. the service has all its subscribers).
    #[error("creating a subscriber on {service:?} failed: {source:?}")]
    Subscriber {
        /// The service name.
        service: String,
        /// iceoryx2's reason.
        source: SubscriberCreateError,
    },
    /// A notifier port could not be created.
    #[error("creating a notifier on {service:?} failed: {source:?}")]
    Notifier {
        /// The service name.
        service: String,
        /// iceoryx2's reason.
        source: NotifierCreateError,
    },
    /// A listener port could not be created.
    #[error("creating a listener on {service:?} failed: {source:?}")]
    Listener {
        /// The service name.
        service: String,
        /// iceoryx2's reason.
        source: ListenerCreateError,
    },
    /// The WaitSet could not be created.
    #[error("creating a WaitSet failed: {0:?}")]
    WaitSet(WaitSetCreateError),
}

/// A node whose shared-memory files start with `prefix`, named `name` in iceoryx2's tools.
///
/// Its signal handling is off: its `wait` must not consume SIGINT/SIGTERM, which
/// [`crate::termination_requested`] reads for every client.
pub fn create_node(prefix: &str, name: &str) -> Result<Node<ipc::Service>, IpcSetupError> {
    let invalid_prefix = || IpcSetupError::InvalidPrefix {
        prefix: prefix.to_owned(),
    };
    let mut config = Config::default();
    config.global.prefix = FileName::new(prefix.as_bytes()).map_err(|_| invalid_prefix())?;
    let node_name = NodeName::new(name).map_err(|_| invalid_prefix())?;
    NodeBuilder::new()
        .config(&config)
        .name(&node_name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(IpcSetupError::Node)
}

/// Removes what the iceoryx2 nodes under `prefix` whose processes died left behind (their
/// ports, so a restarted publisher finds its service's one publisher slot free); returns how
/// many. A node that cannot be cleaned up is skipped (its owner may still be shutting down).
pub fn remove_dead_nodes(prefix: &str) -> Result<usize, IpcSetupError> {
    let mut config = Config::default();
    config.global.prefix =
        FileName::new(prefix.as_bytes()).map_err(|_| IpcSetupError::InvalidPrefix {
            prefix: prefix.to_owned(),
        })?;
    let mut removed = 0;
    // A failed listing leaves nothing to remove; the caller's own ports report real trouble.
    let _ = Node::<ipc::Service>::list(&config, |state| {
        if let NodeState::Dead(view) = state
            && view.try_remove_stale_resources().is_ok()
        {
            removed += 1;
        }
        CallbackProgression::Continue
    });
    Ok(removed)
}

/// A WaitSet that leaves SIGINT/SIGTERM to [`crate::termination_requested`] (a signal during a
/// wait ends it with `WaitSetRunResult::Interrupt`).
pub fn create_waitset() -> Result<WaitSet<ipc::Service>, IpcSetupError> {
    WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(IpcSetupError::WaitSet)
}

/// A subscriber of `factory` (the service `name`) with the contract's buffer size.
pub fn subscribe<Payload, UserHeader>(
    factory: &iceoryx2::service::port_factory::publish_subscribe::PortFactory<
        ipc::Service,
        Payload,
        UserHeader,
    >,
    name: &str,
    settings: &semshare_proto::PubSubSettings,
) -> Result<iceoryx2::port::subscriber::Subscriber<ipc::Service, Payload, UserHeader>, IpcSetupError>
where
    Payload: IceoryxSend + std::fmt::Debug + ?Sized,
    UserHeader: std::fmt::Debug + ZeroCopySend,
{
    factory
        .subscriber_builder()
        .buffer_size(settings.subscriber_max_buffer_size)
        .create()
        .map_err(|source| IpcSetupError::Subscriber {
            service: name.to_owned(),
            source,
        })
}
