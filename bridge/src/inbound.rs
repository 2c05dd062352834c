//! `semshare-bridge in`: samples from the network, checked and published into this host's
//! shared memory as if the daemon (label maps) or a sensor (frame pairs) were here, so that
//! `PlannerClient`, `semshare watch` or the daemon use them unchanged.
//!
//! Zenoh delivers samples on its own threads; each callback only parks the sample in its
//! stream's slot (one per stream: a newer sample replaces one not yet published, latest wins)
//! and wakes the publishing thread, which holds every iceoryx2 port (they are not `Send`).

use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::time::Duration;

use anyhow::{Context, Result};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use semshare_client::{IpcSetupError, termination_requested};
use semshare_proto::{
    BridgeDirection, BridgeStream, FRAMES_EVENT, FRAMES_SERVICE, FramePairHeader, LABELS_EVENT,
    LABELS_SERVICE, LabelMapHeader, PubSubSettings, RigName, WakeEvent, frames_event_service_name,
    labels_event_service_name, open_event, open_pub_sub_slice,
};
use zenoh::Wait;
use zenoh::bytes::Encoding;
use zenoh::sample::Sample;

use crate::heartbeat::start;
use crate::wire::{self, Decoded};

/// The longest the publishing thread sleeps without looking at the signal flag.
const SIGNAL_POLL: Duration = Duration::from_millis(100);

/// How many malformed samples per stream are logged one by one; after that every 100th.
const LOGGED_MALFORMED: u64 = 10;

/// The samples received and not yet published, one slot per stream.
#[derive(Default)]
struct Slots {
    waiting: Mutex<SlotState>,
    arrived: Condvar,
}

#[derive(Default)]
struct SlotState {
    samples: [Option<Sample>; 3],
    /// Samples replaced in their slot before they were published.
    replaced: [u64; 3],
}

impl Slots {
    fn put(&self, stream: BridgeStream, sample: Sample) {
        let mut state = self.waiting.lock().unwrap_or_else(PoisonError::into_inner);
        if state.samples[stream.index()].replace(sample).is_some() {
            state.replaced[stream.index()] += 1;
        }
        drop(state);
        self.arrived.notify_one();
    }

    /// Waits up to `timeout` for a sample, then takes every waiting one.
    fn take(&self, timeout: Duration) -> ([Option<Sample>; 3], [u64; 3]) {
        let state = self.waiting.lock().unwrap_or_else(PoisonError::into_inner);
        let (mut state, _) = self
            .arrived
            .wait_timeout_while(state, timeout, |state| {
                state.samples.iter().all(Option::is_none)
            })
            .unwrap_or_else(PoisonError::into_inner);
        (std::mem::take(&mut state.samples), state.replaced)
    }
}

/// A stream's publisher in shared memory.
enum Sink {
    Labels(Publisher<ipc::Service, [u8], LabelMapHeader>),
    Frames(Publisher<ipc::Service, [u8], FramePairHeader>),
}

/// One stream published into shared memory, and the encoding its samples carry.
struct Stream {
    stream: BridgeStream,
    sink: Sink,
    notifier: Notifier<ipc::Service>,
    encoding: Encoding,
}

fn publisher_error(name: &str, source: impl Into<IpcSetupError>) -> anyhow::Error {
    anyhow::Error::new(source.into()).context(format!(
        "cannot publish on {name:?}: the service has one publisher, so is a daemon, a sensor or \
         another `semshare-bridge in` already publishing it on this prefix?"
    ))
}

/// The publisher of the slice service `name` with user header `Header`. Sizes come from the
/// network: the data segment grows to the largest sample seen (`PowerOfTwo`).
fn publisher<Header: core::fmt::Debug + ZeroCopySend>(
    node: &Node<ipc::Service>,
    name: &str,
    settings: &PubSubSettings,
) -> Result<Publisher<ipc::Service, [u8], Header>> {
    open_pub_sub_slice::<u8, Header>(node, name, settings)
        .map_err(IpcSetupError::from)?
        .publisher_builder()
        .initial_max_slice_len(1)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .max_loaned_samples(settings.publisher_max_loaned_samples)
        .create()
        .map_err(|source| {
            publisher_error(
                name,
                IpcSetupError::Publisher {
                    service: name.to_owned(),
                    source,
                },
            )
        })
}

fn open_stream(node: &Node<ipc::Service>, rig: &RigName, stream: BridgeStream) -> Result<Stream> {
    let name = wire::key(rig, stream);
    let (sink, event_name, event_id, event_settings) = match stream {
        BridgeStream::Labels(camera) => (
            Sink::Labels(publisher(node, &name, &LABELS_SERVICE)?),
            labels_event_service_name(rig, camera),
            WakeEvent::LabelMapPublished,
            LABELS_EVENT,
        ),
        BridgeStream::Frames => (
            Sink::Frames(publisher(node, &name, &FRAMES_SERVICE)?),
            frames_event_service_name(rig),
            WakeEvent::FramePairPublished,
            FRAMES_EVENT,
        ),
    };
    let notifier = open_event(node, &event_name, &event_settings)
        .map_err(IpcSetupError::from)?
        .notifier_builder()
        .default_event_id(EventId::new(event_id.id()))
        .create()
        .map_err(|source| {
            publisher_error(
                &event_name,
                IpcSetupError::Notifier {
                    service: event_name.clone(),
                    source,
                },
            )
        })?;
    Ok(Stream {
        stream,
        sink,
        notifier,
        encoding: Encoding::APPLICATION_OCTET_STREAM.with_schema(wire::schema(stream)),
    })
}

/// Whether a sample with `encoding` may be one of `stream`: its own encoding, or none in
/// particular (Zenoh's default `zenoh/bytes`, or `application/octet-stream` without a schema),
/// so clients that do not set one are heard. The bytes are validated either way.
fn encoding_fits(stream: &Stream, encoding: &Encoding) -> bool {
    *encoding == stream.encoding
        || *encoding == Encoding::ZENOH_BYTES
        || *encoding == Encoding::APPLICATION_OCTET_STREAM
}

/// Why a sample was not published.
#[derive(Debug)]
enum Refusal {
    /// It failed validation: counted as malformed.
    Malformed(wire::WireError),
    /// Shared memory refused it (a loan, a send, a notify): counted as failed.
    Failed(String),
}

/// Loans a sample of `data`'s length from `publisher`, writes `header` and `data`, sends it.
fn send<Header: core::fmt::Debug + Default + ZeroCopySend>(
    publisher: &Publisher<ipc::Service, [u8], Header>,
    header: Header,
    data: &[u8],
) -> Result<(), String> {
    let mut sample = publisher
        .loan_slice_uninit(data.len())
        .map_err(|e| format!("loan failed: {e:?}"))?;
    *sample.user_header_mut() = header;
    sample
        .write_from_slice(data)
        .send()
        .map_err(|e| format!("send failed: {e:?}"))?;
    Ok(())
}

/// Checks `sample` and publishes it in shared memory; the bytes published.
fn publish(stream: &Stream, sample: &Sample) -> Result<usize, Refusal> {
    if !encoding_fits(stream, sample.encoding()) {
        return Err(Refusal::Malformed(wire::WireError::WrongSchema {
            stream: stream.stream,
            found: sample.encoding().to_string(),
            expected: wire::schema(stream.stream),
        }));
    }
    let bytes = sample.payload().to_bytes();
    let sent = match (&stream.sink, wire::decode(stream.stream, &bytes)) {
        (_, Err(error)) => return Err(Refusal::Malformed(error)),
        (Sink::Labels(publisher), Ok(Decoded::LabelMap { header, labels })) => {
            send(publisher, header, labels)
        }
        (
            Sink::Frames(publisher),
            Ok(Decoded::FramePair {
                header, payload, ..
            }),
        ) => send(publisher, header, payload),
        _ => unreachable!("decode returns the stream's kind"),
    };
    let failed = |reason: String| Refusal::Failed(format!("{}: {reason}", stream.stream));
    sent.map_err(failed)?;
    stream
        .notifier
        .notify()
        .map_err(|e| failed(format!("notify failed: {e:?}")))?;
    Ok(bytes.len())
}

/// Runs `in` for `streams` of `rig` under `prefix` until SIGINT or SIGTERM.
pub fn run(
    prefix: &str,
    rig: &RigName,
    streams: &[BridgeStream],
    session: &zenoh::Session,
) -> Result<()> {
    let (node, mut heartbeat) = start(prefix, session, rig, BridgeDirection::In, streams)?;
    let mut opened = Vec::with_capacity(streams.len());
    for &stream in streams {
        opened.push(
            open_stream(&node, rig, stream).with_context(|| format!("publishing the {stream}"))?,
        );
    }

    let slots = Arc::new(Slots::default());
    let mut subscribers = Vec::with_capacity(streams.len());
    for &stream in streams {
        let key = wire::key(rig, stream);
        let slots = Arc::clone(&slots);
        let subscriber = session
            .declare_subscriber(key.clone())
            .callback(move |sample| slots.put(stream, sample))
            .wait()
            .map_err(|error| anyhow::anyhow!("subscribing to {key:?} failed: {error}"))?;
        subscribers.push(subscriber);
    }
    let keys: Vec<String> = streams.iter().map(|&s| wire::key(rig, s)).collect();
    tracing::info!(prefix, rig = %rig, keys = ?keys, zid = %session.zid(), "bridge in ready");

    while termination_requested().is_none() {
        let timeout = heartbeat
            .due_in()
            .clamp(Duration::from_millis(1), SIGNAL_POLL);
        let (mut samples, replaced) = slots.take(timeout);
        heartbeat.counters.dropped = replaced;
        for stream in &opened {
            let index = stream.stream.index();
            let Some(sample) = samples[index].take() else {
                continue;
            };
            match publish(stream, &sample) {
                Ok(bytes) => heartbeat.forwarded(stream.stream, bytes),
                Err(Refusal::Malformed(error)) => {
                    let count = &mut heartbeat.counters.malformed[index];
                    *count += 1;
                    if *count <= LOGGED_MALFORMED || *count % 100 == 0 {
                        tracing::warn!(
                            key = %sample.key_expr(),
                            malformed = *count,
                            "dropped a malformed sample: {error}"
                        );
                    }
                }
                Err(Refusal::Failed(reason)) => {
                    heartbeat.counters.failed += 1;
                    tracing::warn!("{reason}");
                }
            }
        }
        heartbeat.tick();
    }
    drop(subscribers);
    heartbeat.log_progress();
    tracing::info!("bridge in stopped");
    Ok(())
}
