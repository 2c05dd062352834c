//! [`FrameTap`]: a second subscriber of the frames service, beside the daemon's, for recorders
//! and monitors that want the images the sensor sent.

use iceoryx2::port::ReceiveError;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use semshare_proto::{
    FRAMES_SERVICE, FramePairHeader, RigName, frames_service_name, open_pub_sub_slice,
};

use crate::ipc::{IpcSetupError, create_node, subscribe};

/// The frames service's spare subscriber slot (the contract has two: the daemon and one tap).
///
/// Latest pair wins here as for the daemon: a tap that does not take a pair before the next
/// one is published misses it (the sequence numbers show the gap). Ports are not `Send`: create
/// and use the tap on one thread.
#[derive(Debug)]
pub struct FrameTap {
    subscriber: Subscriber<ipc::Service, [u8], FramePairHeader>,
    _node: Node<ipc::Service>,
}

/// A frame pair taken from the frames service, read in place from shared memory.
#[derive(Debug)]
pub struct TappedPair {
    sample: Sample<ipc::Service, [u8], FramePairHeader>,
    header: FramePairHeader,
}

impl TappedPair {
    /// A copy of the header as the sensor wrote it, taken at receipt; not validated.
    pub fn header(&self) -> &FramePairHeader {
        &self.header
    }

    /// The payload holding both images.
    pub fn payload(&self) -> &[u8] {
        self.sample.payload()
    }
}

impl FrameTap {
    /// Opens (or creates) `semshare/<rig>/frames` with the contract's settings under `prefix`
    /// and takes its spare subscriber slot; fails when another tap holds it.
    pub fn new(prefix: &str, rig: &RigName) -> Result<FrameTap, IpcSetupError> {
        let node = create_node(prefix, "semshare-tap")?;
        let name = frames_service_name(rig);
        let settings = FRAMES_SERVICE;
        let service = open_pub_sub_slice::<u8, FramePairHeader>(&node, &name, &settings)?;
        let subscriber = subscribe(&service, &name, &settings)?;
        Ok(FrameTap {
            subscriber,
            _node: node,
        })
    }

    /// The waiting pair, if one is.
    pub fn try_receive(&self) -> Result<Option<TappedPair>, ReceiveError> {
        Ok(self.subscriber.receive()?.map(|sample| TappedPair {
            header: *sample.user_header(),
            sample,
        }))
    }
}
