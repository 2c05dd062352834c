//! What a `semshare-bridge` reports about itself: a heartbeat with the counters of the samples
//! it forwarded between shared memory and the network, dropped, or refused.

use core::mem::{offset_of, size_of};

use iceoryx2::prelude::ZeroCopySend;

use crate::camera::CameraId;
use crate::{read_u32, read_u64, write_u32, write_u64};

/// [`BridgeHeartbeat::magic`]: the ASCII bytes `SSBR` read as a little-endian `u32`.
pub const BRIDGE_HEARTBEAT_MAGIC: u32 = u32::from_le_bytes(*b"SSBR");
/// [`BridgeHeartbeat::version`] of this layout; it is also the `.v1` of the type name.
pub const BRIDGE_HEARTBEAT_VERSION: u32 = 1;

/// Which way a bridge forwards.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum BridgeDirection {
    /// `semshare-bridge out`: from this host's shared memory to the network.
    Out = 1,
    /// `semshare-bridge in`: from the network into this host's shared memory.
    In = 2,
}

impl BridgeDirection {
    /// Both directions.
    pub const ALL: [BridgeDirection; 2] = [BridgeDirection::Out, BridgeDirection::In];

    /// The code in [`BridgeHeartbeat::direction`].
    pub const fn code(self) -> u32 {
        self as u32
    }

    /// The direction with code `code`, if any.
    pub const fn from_code(code: u32) -> Option<BridgeDirection> {
        match code {
            1 => Some(BridgeDirection::Out),
            2 => Some(BridgeDirection::In),
            _ => None,
        }
    }

    /// `out` or `in`, as in the service name and on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            BridgeDirection::Out => "out",
            BridgeDirection::In => "in",
        }
    }
}

impl core::fmt::Display for BridgeDirection {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

/// The streams a bridge carries; the index of the per-stream counters of [`BridgeHeartbeat`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum BridgeStream {
    /// The label maps of one camera.
    Labels(CameraId),
    /// The frame pairs.
    Frames,
}

impl BridgeStream {
    /// Every stream, in counter order: CAM-120 labels, CAM-60 labels, frames.
    pub const ALL: [BridgeStream; 3] = [
        BridgeStream::Labels(CameraId::Cam120),
        BridgeStream::Labels(CameraId::Cam60),
        BridgeStream::Frames,
    ];

    /// The stream's index in the counter arrays.
    pub const fn index(self) -> usize {
        match self {
            BridgeStream::Labels(CameraId::Cam120) => 0,
            BridgeStream::Labels(CameraId::Cam60) => 1,
            BridgeStream::Frames => 2,
        }
    }

    /// The bit of the stream in [`BridgeHeartbeat::streams`].
    pub const fn bit(self) -> u32 {
        1 << self.index()
    }
}

impl core::fmt::Display for BridgeStream {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            BridgeStream::Labels(camera) => write!(f, "{camera} labels"),
            BridgeStream::Frames => f.write_str("frames"),
        }
    }
}

/// The payload of `semshare/<rig>/bridge/<direction>/status` (128 bytes, align 8), published
/// every second by a bridge, in shared memory and on the network under the same name.
/// Counters count since the bridge started and never decrease; arrays are indexed by
/// [`BridgeStream::index`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("semshare.BridgeHeartbeat.v1")]
pub struct BridgeHeartbeat {
    /// [`BRIDGE_HEARTBEAT_MAGIC`].
    pub magic: u32,
    /// [`BRIDGE_HEARTBEAT_VERSION`].
    pub version: u32,
    /// When the bridge started, ns of `CLOCK_MONOTONIC` of the bridge's host.
    pub bridge_start_timestamp_ns: u64,
    /// When this heartbeat was published, same clock.
    pub publish_timestamp_ns: u64,
    /// The [`BridgeDirection`] code.
    pub direction: u32,
    /// The streams the bridge carries: the OR of their [`BridgeStream::bit`]s.
    pub streams: u32,
    /// Samples forwarded: sent on the network (`out`) or published in shared memory (`in`).
    pub forwarded: [u64; 3],
    /// Samples that never reached the other side of the bridge because a newer one replaced
    /// them (latest wins): sequence gaps in what `out` took from shared memory; samples `in`
    /// received while the one before was still waiting to be published.
    pub dropped: [u64; 3],
    /// Samples refused because they failed validation (`in`: from the network, untrusted;
    /// `out`: from shared memory).
    pub malformed: [u64; 3],
    /// Bytes forwarded (the wire form: header and data), all streams.
    pub forwarded_bytes: u64,
    /// Forwards that failed (a network put or a shared-memory loan or send refused; each
    /// logged), all streams.
    pub failed: u64,
    /// When the last sample was forwarded, same clock; `0` before the first.
    pub last_forward_timestamp_ns: u64,
}

impl BridgeHeartbeat {
    /// Size in bytes of the wire form.
    pub const SIZE: usize = size_of::<BridgeHeartbeat>();

    /// The heartbeat of a bridge started at `start_ns` with every counter zero.
    pub const fn new(direction: BridgeDirection, streams: u32, start_ns: u64) -> BridgeHeartbeat {
        BridgeHeartbeat {
            magic: BRIDGE_HEARTBEAT_MAGIC,
            version: BRIDGE_HEARTBEAT_VERSION,
            bridge_start_timestamp_ns: start_ns,
            publish_timestamp_ns: start_ns,
            direction: direction.code(),
            streams,
            forwarded: [0; 3],
            dropped: [0; 3],
            malformed: [0; 3],
            forwarded_bytes: 0,
            failed: 0,
            last_forward_timestamp_ns: 0,
        }
    }

    /// Whether magic and version are this layout's and the direction is known.
    pub fn is_valid(&self) -> bool {
        self.magic == BRIDGE_HEARTBEAT_MAGIC
            && self.version == BRIDGE_HEARTBEAT_VERSION
            && BridgeDirection::from_code(self.direction).is_some()
    }

    /// The heartbeat whose wire form is `bytes`; `None` unless `bytes` is exactly
    /// [`BridgeHeartbeat::SIZE`] long. Any bit pattern is a heartbeat: check
    /// [`BridgeHeartbeat::is_valid`].
    pub fn from_bytes(bytes: &[u8]) -> Option<BridgeHeartbeat> {
        if bytes.len() != Self::SIZE {
            return None;
        }
        let u64s = |offset: usize| [0, 1, 2].map(|i| read_u64(bytes, offset + 8 * i));
        Some(BridgeHeartbeat {
            magic: read_u32(bytes, offset_of!(BridgeHeartbeat, magic)),
            version: read_u32(bytes, offset_of!(BridgeHeartbeat, version)),
            bridge_start_timestamp_ns: read_u64(
                bytes,
                offset_of!(BridgeHeartbeat, bridge_start_timestamp_ns),
            ),
            publish_timestamp_ns: read_u64(
                bytes,
                offset_of!(BridgeHeartbeat, publish_timestamp_ns),
            ),
            direction: read_u32(bytes, offset_of!(BridgeHeartbeat, direction)),
            streams: read_u32(bytes, offset_of!(BridgeHeartbeat, streams)),
            forwarded: u64s(offset_of!(BridgeHeartbeat, forwarded)),
            dropped: u64s(offset_of!(BridgeHeartbeat, dropped)),
            malformed: u64s(offset_of!(BridgeHeartbeat, malformed)),
            forwarded_bytes: read_u64(bytes, offset_of!(BridgeHeartbeat, forwarded_bytes)),
            failed: read_u64(bytes, offset_of!(BridgeHeartbeat, failed)),
            last_forward_timestamp_ns: read_u64(
                bytes,
                offset_of!(BridgeHeartbeat, last_forward_timestamp_ns),
            ),
        })
    }

    /// The wire form: little-endian fields at the documented offsets.
    pub fn to_bytes(&self) -> [u8; Self::SIZE] {
        let mut bytes = [0u8; Self::SIZE];
        let b = &mut bytes;
        write_u32(b, offset_of!(BridgeHeartbeat, magic), self.magic);
        write_u32(b, offset_of!(BridgeHeartbeat, version), self.version);
        write_u64(
            b,
            offset_of!(BridgeHeartbeat, bridge_start_timestamp_ns),
            self.bridge_start_timestamp_ns,
        );
        write_u64(
            b,
            offset_of!(BridgeHeartbeat, publish_timestamp_ns),
            self.publish_timestamp_ns,
        );
        write_u32(b, offset_of!(BridgeHeartbeat, direction), self.direction);
        write_u32(b, offset_of!(BridgeHeartbeat, streams), self.streams);
        for (field, values) in [
            (offset_of!(BridgeHeartbeat, forwarded), &self.forwarded),
            (offset_of!(BridgeHeartbeat, dropped), &self.dropped),
            (offset_of!(BridgeHeartbeat, malformed), &self.malformed),
        ] {
            for (i, &value) in values.iter().enumerate() {
                write_u64(b, field + 8 * i, value);
            }
        }
        write_u64(
            b,
            offset_of!(BridgeHeartbeat, forwarded_bytes),
            self.forwarded_bytes,
        );
        write_u64(b, offset_of!(BridgeHeartbeat, failed), self.failed);
        write_u64(
            b,
            offset_of!(BridgeHeartbeat, last_forward_timestamp_ns),
            self.last_forward_timestamp_ns,
        );
        bytes
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_wire_form_round_trips_and_is_little_endian() {
        let mut heartbeat = BridgeHeartbeat::new(BridgeDirection::In, 0b011, 7);
        heartbeat.forwarded = [1, 2, 3];
        heartbeat.dropped = [4, 5, 6];
        heartbeat.malformed = [7, 8, 9];
        heartbeat.forwarded_bytes = 10;
        heartbeat.failed = 11;
        heartbeat.last_forward_timestamp_ns = 12;
        let bytes = heartbeat.to_bytes();
        assert_eq!(&bytes[0..4], b"SSBR");
        assert_eq!(bytes[24], 2, "direction");
        assert_eq!(bytes[32 + 8], 2, "forwarded[1]");
        assert_eq!(BridgeHeartbeat::from_bytes(&bytes), Some(heartbeat));
        assert!(heartbeat.is_valid());
        assert_eq!(BridgeHeartbeat::from_bytes(&bytes[1..]), None);
        let mut unknown = heartbeat;
        unknown.direction = 3;
        assert!(!unknown.is_valid());
    }

    #[test]
    fn streams_have_distinct_indices_and_bits() {
        for (i, stream) in BridgeStream::ALL.into_iter().enumerate() {
            assert_eq!(stream.index(), i);
            assert_eq!(stream.bit(), 1 << i);
        }
        for direction in BridgeDirection::ALL {
            assert_eq!(
                BridgeDirection::from_code(direction.code()),
                Some(direction)
            );
        }
    }
}
