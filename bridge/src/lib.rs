//! The semshare bridge: label maps and frame pairs between this host's iceoryx2 shared memory
//! and a Zenoh network, so that planners, loggers and sensors on other hosts take part.
//!
//! - [`out::run`] (`semshare-bridge out`): subscribes to the rig's label maps (and frame
//!   pairs) and puts each as one Zenoh sample under the key of the same name
//!   (`semshare/<rig>/labels/cam120`, …), payload = the contract's header bytes followed by the
//!   data bytes ([`wire`]).
//! - [`inbound::run`] (`semshare-bridge in`): subscribes to those keys, validates every
//!   sample as the daemon does (a network peer is untrusted), and publishes it into this host's
//!   services, so `PlannerClient` and the daemon work unchanged on the other side.
//!
//! Both publish their own heartbeat ([`semshare_proto::BridgeHeartbeat`]) once a second, in
//! shared memory and on the network. This crate is the only one that links Zenoh: the daemon
//! and the core clients do not.

mod heartbeat;
pub mod inbound;
pub mod network;
pub mod out;
pub mod wire;

pub use heartbeat::HeartbeatError;
