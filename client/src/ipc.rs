//! Node and service setup shared by the clients: config prefix, service names, the errors of
//! opening a service with the contract's settings.

use iceoryx2::node::NodeCreationFailure;
use iceoryx2::port::listener::ListenerCreateError;
use iceoryx2::port::notifier::NotifierCreateError;
use iceoryx2::port::publisher::PublisherCreateError;
use iceoryx2::port::subscriber::SubscriberCreateError;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::waitset::WaitSetCreateError;
use semshare_proto::PubSubSettings;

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
    /// A derived service name is invalid (cannot happen for a valid rig name).
    #[error("{name:?} is not a valid iceoryx2 service name")]
    InvalidServiceName {
        /// The service name.
        name: String,
    },
    /// The iceoryx2 node could not be created.
    #[error("creating the iceoryx2 node failed: {0:?}")]
    Node(NodeCreationFailure),
    /// A publish-subscribe service could not be opened or created, for example because it exists
    /// with other types or smaller limits than the contract's.
    #[error("opening service {service:?} failed: {source:?}")]
    PublishSubscribe {
        /// The service name.
        service: String,
        /// iceoryx2's reason.
        source: PublishSubscribeOpenOrCreateError,
    },
    /// An event service could not be opened or created.
    #[error("opening event service {service:?} failed: {source:?}")]
    Event {
        /// The service name.
        service: String,
        /// iceoryx2's reason.
        source: EventOpenOrCreateError,
    },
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
pub(crate) fn create_node(prefix: &str, name: &str) -> Result<Node<ipc::Service>, IpcSetupError> {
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

/// A WaitSet that leaves SIGINT/SIGTERM to [`crate::termination_requested`] (a signal during a
/// wait ends it with `WaitSetRunResult::Interrupt`).
pub(crate) fn create_waitset() -> Result<WaitSet<ipc::Service>, IpcSetupError> {
    WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(IpcSetupError::WaitSet)
}

/// `name` as an iceoryx2 service name.
pub(crate) fn service_name(name: &str) -> Result<ServiceName, IpcSetupError> {
    ServiceName::new(name).map_err(|_| IpcSetupError::InvalidServiceName {
        name: name.to_owned(),
    })
}

/// Applies the contract's publish-subscribe settings to a service builder, so that every port
/// of this crate opens its service with exactly the limits `proto/README.md` specifies.
pub(crate) fn with_pubsub_settings<Payload, UserHeader>(
    builder: publish_subscribe::Builder<Payload, UserHeader, ipc::Service>,
    settings: &PubSubSettings,
) -> publish_subscribe::Builder<Payload, UserHeader, ipc::Service>
where
    Payload: std::fmt::Debug + IceoryxSend + ?Sized,
    UserHeader: std::fmt::Debug + ZeroCopySend,
{
    builder
        .max_publishers(settings.max_publishers)
        .max_subscribers(settings.max_subscribers)
        .max_nodes(settings.max_nodes)
        .subscriber_max_buffer_size(settings.subscriber_max_buffer_size)
        .subscriber_max_borrowed_samples(settings.subscriber_max_borrowed_samples)
        .history_size(settings.history_size)
        .enable_safe_overflow(settings.enable_safe_overflow)
}
