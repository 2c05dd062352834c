"""Node and service setup: the shared-memory prefix and the contract's service settings."""

from __future__ import annotations

import ctypes
from typing import Any

import iceoryx2 as iox2

from .proto import EventSettings, PubSubSettings, WakeEvent

#: iceoryx2's default prefix of shared-memory files: the prefix of a daemon started without one.
DEFAULT_PREFIX = "iox2_"

#: Every exception type the iceoryx2 binding raises (node, service, port, loan, send errors).
IPC_ERRORS: tuple[type[Exception], ...] = tuple(
    value
    for value in vars(iox2).values()
    if isinstance(value, type) and issubclass(value, Exception)
)


def create_node(prefix: str, name: str) -> Any:
    """An iceoryx2 node whose shared-memory files start with ``prefix`` (the daemon's
    ``ipc.prefix``), shown as ``name`` in iceoryx2's tools.

    Signal handling is left to Python: a SIGINT raises ``KeyboardInterrupt`` as usual.
    """
    config = iox2.config.default()
    config.global_cfg.prefix = iox2.FileName.new(prefix)
    return (
        iox2.NodeBuilder.new()
        .config(config)
        .name(iox2.NodeName.new(name))
        .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
        .create(iox2.ServiceType.Ipc)
    )


def open_byte_slice_service(
    node: Any, name: str, user_header: type[ctypes.Structure], settings: PubSubSettings
) -> Any:
    """Opens (or creates) publish-subscribe service ``name`` with payload ``[u8]`` (type name
    ``u8``), ``user_header`` (its ``type_name()``) and every limit of ``settings``, so that
    iceoryx2 refuses a service created with smaller limits or another overflow mode."""
    return (
        node.service_builder(iox2.ServiceName.new(name))
        .publish_subscribe(iox2.Slice[ctypes.c_uint8])
        .user_header(user_header)
        .max_publishers(settings.max_publishers)
        .max_subscribers(settings.max_subscribers)
        .max_nodes(settings.max_nodes)
        .subscriber_max_buffer_size(settings.subscriber_max_buffer_size)
        .subscriber_max_borrowed_samples(settings.subscriber_max_borrowed_samples)
        .history_size(settings.history_size)
        .enable_safe_overflow(settings.enable_safe_overflow)
        .open_or_create()
    )


def open_event_service(node: Any, name: str, settings: EventSettings) -> Any:
    """Opens (or creates) event service ``name`` with ``settings`` and the contract's
    ``notifier_dead_event``; iceoryx2 refuses to open a service whose dead-notifier id differs."""
    return (
        node.service_builder(iox2.ServiceName.new(name))
        .event()
        .max_notifiers(settings.max_notifiers)
        .max_listeners(settings.max_listeners)
        .max_nodes(settings.max_nodes)
        .event_id_max_value(settings.event_id_max_value)
        .notifier_dead_event(iox2.EventId.new(WakeEvent.NOTIFIER_DIED))
        .open_or_create()
    )
