//! Clients of the semshare daemon over iceoryx2 shared memory.
//!
//! - [`SensorClient`]: a sensor driver publishes synchronized CAM-120 + CAM-60 frame pairs,
//!   written in place into loaned shared memory.
//! - [`PlannerClient`]: a planner receives the per-camera label maps zero-copy, one camera at a
//!   time or as pairs matched by sequence number; every header is validated first.
//! - [`StatusClient`]: a monitor reads the daemon's heartbeats and rejected-frame reports.
//! - [`FrameTap`]: a recorder or monitor takes the frames service's spare subscriber slot.
//! - [`request_reload`]: a monitor asks the daemon to reload its weights.
//!
//! Every service is opened (or created, whoever comes first) with the settings of
//! `semshare-proto`, so a client and the daemon always agree on sizes and overflow behaviour.
//! [`stats`] holds the latency statistics the `semshare` CLI reports, [`recording`] the MCAP
//! files of `semshare record` and `semshare publish --mcap`.
//!
//! Waits idle as a [`proto::WaitStrategy`] says (block, backoff, spin, predictive) and end with
//! an `Interrupted` error once SIGINT or SIGTERM has been received: [`termination_requested`]
//! is the one reader of iceoryx2's signal flag for the whole process.

mod control;
mod ipc;
mod planner;
pub mod recording;
mod sensor;
mod signal;
pub mod stats;
mod status;
mod tap;

pub use control::{ReloadRequestError, request_reload};
pub use ipc::{
    DEFAULT_PREFIX, IpcSetupError, create_node, create_waitset, remove_dead_nodes, subscribe,
};
pub use planner::{
    LabelMap, LabelMapWaitError, LabelPair, LabelPairWaitError, PlannerClient,
    PlannerClientCreateError,
};
pub use sensor::{
    FramePairPublishError, FramePairWriter, ImageGeometry, ImageWriteError, ImageWriter,
    PublishedPair, SensorClient, SensorClientCreateError, SensorGeometry, SensorGeometryError,
};
pub use signal::{
    TerminationSignal, catch_termination_signals, sleep_until, termination_requested,
};
pub use status::{StatusClient, StatusClientCreateError, StatusReceiveError};
pub use tap::{FrameTap, TappedPair};

pub use semshare_proto as proto;
