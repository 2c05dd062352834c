//! `semshare-bridge out`: what the rig publishes in this host's shared memory, put on the
//! network. One thread holds every iceoryx2 port (they are not `Send`), sleeps on one WaitSet
//! over the streams' events, takes the newest sample of each stream (latest wins, as for every
//! subscriber), checks it, and puts header and data as one Zenoh sample.

use std::time::Duration;

use anyhow::{Context, Result};
use iceoryx2::port::ReceiveError;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use semshare_client::{IpcSetupError, create_waitset, subscribe, termination_requested};
use semshare_proto::{
    BridgeDirection, BridgeStream, FRAMES_EVENT, FRAMES_SERVICE, FramePairHeader, LABELS_EVENT,
    LABELS_SERVICE, LabelMapHeader, RigName, frames_event_service_name, labels_event_service_name,
    open_event, open_pub_sub_slice,
};
use zenoh::Wait;
use zenoh::qos::{CongestionControl, Priority};

use crate::heartbeat::{Heartbeat, start};
use crate::wire;

/// The longest the bridge sleeps without looking at its subscribers: a publisher that sends
/// without notifying is still forwarded, this much later.
const POLL_FALLBACK: Duration = Duration::from_millis(50);

/// A stream's subscriber in shared memory.
enum Source {
    Labels(Subscriber<ipc::Service, [u8], LabelMapHeader>),
    Frames(Subscriber<ipc::Service, [u8], FramePairHeader>),
}

/// One forwarded stream: where it is taken from, where it is put, the last sequence seen
/// (its listener is kept apart: the WaitSet borrows it for the whole run).
struct Stream {
    stream: BridgeStream,
    source: Source,
    network: zenoh::pubsub::Publisher<'static>,
    last_sequence: Option<u64>,
}

/// The Zenoh publisher of `stream`: label maps with congestion control `Block` (the
/// shared-memory buffer before the bridge is latest-wins, so a slow link makes the bridge take
/// the newest map when it is ready, and no map is cut short on the wire), frame pairs with
/// `Drop` (a congested link drops a pair rather than delay the next ones).
fn network_publisher(
    session: &zenoh::Session,
    rig: &RigName,
    stream: BridgeStream,
) -> Result<zenoh::pubsub::Publisher<'static>> {
    let key = wire::key(rig, stream);
    let (congestion, priority) = match stream {
        BridgeStream::Labels(_) => (CongestionControl::Block, Priority::DataHigh),
        BridgeStream::Frames => (CongestionControl::Drop, Priority::Data),
    };
    session
        .declare_publisher(key.clone())
        .encoding(
            zenoh::bytes::Encoding::APPLICATION_OCTET_STREAM.with_schema(wire::schema(stream)),
        )
        .congestion_control(congestion)
        .priority(priority)
        .express(true)
        .wait()
        .map_err(|error| anyhow::anyhow!("declaring the Zenoh publisher {key:?} failed: {error}"))
}

fn open_stream(
    node: &Node<ipc::Service>,
    session: &zenoh::Session,
    rig: &RigName,
    stream: BridgeStream,
) -> Result<(Stream, Listener<ipc::Service>)> {
    let name = wire::key(rig, stream);
    let (source, event_name, event_settings) = match stream {
        BridgeStream::Labels(camera) => {
            let factory = open_pub_sub_slice::<u8, LabelMapHeader>(node, &name, &LABELS_SERVICE)
                .map_err(IpcSetupError::from)?;
            let subscriber = subscribe(&factory, &name, &LABELS_SERVICE)?;
            (
                Source::Labels(subscriber),
                labels_event_service_name(rig, camera),
                LABELS_EVENT,
            )
        }
        BridgeStream::Frames => {
            let factory = open_pub_sub_slice::<u8, FramePairHeader>(node, &name, &FRAMES_SERVICE)
                .map_err(IpcSetupError::from)?;
            let subscriber = subscribe(&factory, &name, &FRAMES_SERVICE).with_context(|| {
                "the frames service has two subscribers, the daemon and one spare: \
                 is `semshare record --frames` or another bridge using the spare?"
            })?;
            (
                Source::Frames(subscriber),
                frames_event_service_name(rig),
                FRAMES_EVENT,
            )
        }
    };
    let listener = open_event(node, &event_name, &event_settings)
        .map_err(IpcSetupError::from)?
        .listener_builder()
        .create()
        .map_err(|source| IpcSetupError::Listener {
            service: event_name.clone(),
            source,
        })?;
    let stream = Stream {
        stream,
        source,
        network: network_publisher(session, rig, stream)?,
        last_sequence: None,
    };
    Ok((stream, listener))
}

/// Counts the sequence gap before `sequence` as dropped (latest wins); a sequence that goes
/// back (a restarted sensor) starts a new count.
fn count_gap(heartbeat: &mut Heartbeat, stream: &mut Stream, sequence: u64) {
    if let Some(last) = stream.last_sequence
        && sequence > last
    {
        heartbeat.counters.dropped[stream.stream.index()] += sequence - last - 1;
    }
    stream.last_sequence = Some(sequence);
}

/// The newest sample of `subscriber`, if one is waiting: its sequence and wire form (the
/// header's bytes from `header`, then the payload).
fn take<Header: core::fmt::Debug + ZeroCopySend, const N: usize>(
    subscriber: &Subscriber<ipc::Service, [u8], Header>,
    header: impl Fn(&Header) -> (u64, [u8; N]),
) -> Result<Option<(u64, Vec<u8>)>, ReceiveError> {
    Ok(subscriber.receive()?.map(|sample| {
        let (sequence, bytes) = header(sample.user_header());
        (sequence, wire::encode(&bytes, sample.payload()))
    }))
}

/// Takes the newest sample of `stream`, if one is waiting, and puts it on the network.
fn forward(stream: &mut Stream, heartbeat: &mut Heartbeat) {
    let index = stream.stream.index();
    let taken = match &stream.source {
        Source::Labels(subscriber) => {
            take(subscriber, |h: &LabelMapHeader| (h.sequence, h.to_bytes()))
        }
        Source::Frames(subscriber) => {
            take(subscriber, |h: &FramePairHeader| (h.sequence, h.to_bytes()))
        }
    };
    let (sequence, bytes) = match taken {
        Ok(Some(taken)) => taken,
        Ok(None) => return,
        Err(error) => {
            heartbeat.counters.failed += 1;
            tracing::warn!(stream = %stream.stream, ?error, "receiving failed");
            return;
        }
    };
    // What leaves the host is checked as what arrives is: a malformed sample in shared memory
    // (a misbehaving publisher) is not spread to other hosts.
    if let Err(error) = wire::decode(stream.stream, &bytes) {
        heartbeat.counters.malformed[index] += 1;
        tracing::warn!(%error, "not forwarded");
        return;
    }
    count_gap(heartbeat, stream, sequence);
    let len = bytes.len();
    match stream.network.put(bytes).wait() {
        Ok(()) => heartbeat.forwarded(stream.stream, len),
        Err(error) => {
            heartbeat.counters.failed += 1;
            tracing::warn!(stream = %stream.stream, sequence, %error, "put failed");
        }
    }
}

/// Runs `out` for `streams` of `rig` under `prefix` until SIGINT or SIGTERM.
pub fn run(
    prefix: &str,
    rig: &RigName,
    streams: &[BridgeStream],
    session: &zenoh::Session,
) -> Result<()> {
    let (node, mut heartbeat) = start(prefix, session, rig, BridgeDirection::Out, streams)?;
    let mut opened = Vec::with_capacity(streams.len());
    let mut listeners = Vec::with_capacity(streams.len());
    for &stream in streams {
        let (stream, listener) = open_stream(&node, session, rig, stream)
            .with_context(|| format!("forwarding the {stream}"))?;
        opened.push(stream);
        listeners.push(listener);
    }
    let waitset = create_waitset()?;
    let mut guards = Vec::with_capacity(listeners.len());
    for listener in &listeners {
        guards.push(
            waitset
                .attach_notification(listener)
                .map_err(|error| anyhow::anyhow!("attaching to a WaitSet failed: {error:?}"))?,
        );
    }
    let keys: Vec<String> = opened.iter().map(|s| wire::key(rig, s.stream)).collect();
    tracing::info!(prefix, rig = %rig, keys = ?keys, zid = %session.zid(), "bridge out ready");

    while termination_requested().is_none() {
        let timeout = heartbeat
            .due_in()
            .clamp(Duration::from_millis(1), POLL_FALLBACK);
        let waited = waitset.wait_and_process_once_with_timeout(
            |_| {
                // Consume every listener's ids: the samples are looked at below.
                for listener in &listeners {
                    let _ = listener.try_wait(|_| {});
                }
                CallbackProgression::Continue
            },
            timeout,
        );
        if let Err(error) = waited {
            tracing::warn!(?error, "waiting on the events failed");
            std::thread::sleep(POLL_FALLBACK);
        }
        for stream in &mut opened {
            forward(stream, &mut heartbeat);
        }
        heartbeat.tick();
    }
    drop(guards);
    heartbeat.log_progress();
    tracing::info!("bridge out stopped");
    Ok(())
}
