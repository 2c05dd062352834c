//! Opening the contract's services with its settings: the one place the iceoryx2 builder
//! chains live, for the daemon, the clients and every test harness. A service opened here has
//! exactly the limits `README.md` specifies, so iceoryx2 refuses a service created with
//! smaller ones or another overflow mode, whoever created it first.

use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::service::port_factory::{event, publish_subscribe};

use crate::{EventSettings, PubSubSettings, WakeEvent};

/// A service of the contract could not be opened or created.
#[derive(Debug, thiserror::Error)]
pub enum ServiceOpenError {
    /// The name is no valid iceoryx2 service name (cannot happen for a valid rig name).
    #[error("{name:?} is not a valid iceoryx2 service name")]
    InvalidName {
        /// The service name.
        name: String,
    },
    /// A publish-subscribe service could not be opened or created, for example because it
    /// exists with other types or smaller limits than the contract's.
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
}

impl ServiceOpenError {
    /// The service the error is about.
    pub fn service(&self) -> &str {
        match self {
            ServiceOpenError::InvalidName { name } => name,
            ServiceOpenError::PublishSubscribe { service, .. }
            | ServiceOpenError::Event { service, .. } => service,
        }
    }
}

fn service_name(name: &str) -> Result<ServiceName, ServiceOpenError> {
    ServiceName::new(name).map_err(|_| ServiceOpenError::InvalidName {
        name: name.to_owned(),
    })
}

/// `settings` applied to a publish-subscribe service builder.
fn with_settings<Payload, UserHeader>(
    builder: iceoryx2::service::builder::publish_subscribe::Builder<
        Payload,
        UserHeader,
        ipc::Service,
    >,
    settings: &PubSubSettings,
) -> iceoryx2::service::builder::publish_subscribe::Builder<Payload, UserHeader, ipc::Service>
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

/// Opens or creates the publish-subscribe service `name` of fixed-size payload `Payload`
/// (heartbeats, rejections) and user header `UserHeader` (`()` for none), with `settings`.
pub fn open_pub_sub<Payload, UserHeader>(
    node: &Node<ipc::Service>,
    name: &str,
    settings: &PubSubSettings,
) -> Result<publish_subscribe::PortFactory<ipc::Service, Payload, UserHeader>, ServiceOpenError>
where
    Payload: std::fmt::Debug + IceoryxSend,
    UserHeader: std::fmt::Debug + ZeroCopySend,
{
    let builder = node
        .service_builder(&service_name(name)?)
        .publish_subscribe::<Payload>()
        .user_header::<UserHeader>();
    with_settings(builder, settings)
        .open_or_create()
        .map_err(|source| ServiceOpenError::PublishSubscribe {
            service: name.to_owned(),
            source,
        })
}

/// Opens or creates the publish-subscribe service `name` of slice payload `[Element]` (the
/// frames and labels services: `[u8]`) and user header `UserHeader`, with `settings`.
pub fn open_pub_sub_slice<Element, UserHeader>(
    node: &Node<ipc::Service>,
    name: &str,
    settings: &PubSubSettings,
) -> Result<publish_subscribe::PortFactory<ipc::Service, [Element], UserHeader>, ServiceOpenError>
where
    Element: std::fmt::Debug + IceoryxSend + ZeroCopySend,
    UserHeader: std::fmt::Debug + ZeroCopySend,
{
    let builder = node
        .service_builder(&service_name(name)?)
        .publish_subscribe::<[Element]>()
        .user_header::<UserHeader>();
    with_settings(builder, settings)
        .open_or_create()
        .map_err(|source| ServiceOpenError::PublishSubscribe {
            service: name.to_owned(),
            source,
        })
}

/// Opens or creates the event service `name` with `settings` and the contract's
/// notifier-dead event ([`WakeEvent::NotifierDied`], which every creator must set alike).
pub fn open_event(
    node: &Node<ipc::Service>,
    name: &str,
    settings: &EventSettings,
) -> Result<event::PortFactory<ipc::Service>, ServiceOpenError> {
    node.service_builder(&service_name(name)?)
        .event()
        .max_notifiers(settings.max_notifiers)
        .max_listeners(settings.max_listeners)
        .max_nodes(settings.max_nodes)
        .event_id_max_value(settings.event_id_max_value)
        .notifier_dead_event(EventId::new(WakeEvent::NotifierDied.id()))
        .open_or_create()
        .map_err(|source| ServiceOpenError::Event {
            service: name.to_owned(),
            source,
        })
}
