//! SIGINT and SIGTERM: recorded once, seen by every wait of every client of the process.
//!
//! iceoryx2 catches both signals in a handler that stores the last one, and reading it clears it
//! (`SignalHandler::last_signal`). Two readers would race for one signal, so this module is the
//! only reader: the clients create their nodes and WaitSets with iceoryx2's signal handling
//! disabled (they never consume the signal themselves) and ask [`termination_requested`], which
//! keeps the first termination signal for good.

use core::fmt;
use core::sync::atomic::{AtomicU8, Ordering};
use core::time::Duration;
use std::time::Instant;

use iceoryx2_bb_posix::signal::{NonFatalFetchableSignal, SignalHandler};

/// How long [`sleep_until`] sleeps between two looks at the signal.
const SIGNAL_POLL: Duration = Duration::from_millis(50);

/// A signal asking the process to stop.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum TerminationSignal {
    /// `SIGINT` (Ctrl-C).
    Interrupt,
    /// `SIGTERM`.
    Terminate,
}

impl TerminationSignal {
    /// `SIGINT` or `SIGTERM`.
    pub fn name(self) -> &'static str {
        match self {
            TerminationSignal::Interrupt => "SIGINT",
            TerminationSignal::Terminate => "SIGTERM",
        }
    }
}

impl fmt::Display for TerminationSignal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// No signal yet; else the signal's number.
static RECEIVED: AtomicU8 = AtomicU8::new(0);

const SIGINT: u8 = 2;
const SIGTERM: u8 = 15;

/// Installs iceoryx2's handler of SIGINT and SIGTERM now (if it is not yet), so that from here
/// on both signals are caught and recorded instead of ending the process. Until then (or the
/// first wait of a client, which installs it too) they keep their default action.
pub fn catch_termination_signals() {
    // Reading installs the handler; what it reads is kept for every later reader.
    let _ = termination_requested();
}

/// The first SIGINT or SIGTERM this process received since the handler was installed
/// ([`catch_termination_signals`], or the first wait of a client); it stays requested (every
/// later call returns it).
///
/// Another reader of iceoryx2's last signal (an iceoryx2 `Node::wait` or `WaitSet` of your own
/// in the default `SignalHandlingMode::HandleTerminationRequests`) may take a signal first;
/// create such ports with `SignalHandlingMode::Disabled`.
pub fn termination_requested() -> Option<TerminationSignal> {
    let decode = |code: u8| match code {
        SIGINT => Some(TerminationSignal::Interrupt),
        SIGTERM => Some(TerminationSignal::Terminate),
        _ => None,
    };
    if let Some(signal) = decode(RECEIVED.load(Ordering::Relaxed)) {
        return Some(signal);
    }
    let code = match SignalHandler::last_signal() {
        Some(NonFatalFetchableSignal::Interrupt) => SIGINT,
        Some(NonFatalFetchableSignal::Terminate) => SIGTERM,
        _ => return None,
    };
    // The first one recorded wins when two threads see two signals.
    let first = match RECEIVED.compare_exchange(0, code, Ordering::Relaxed, Ordering::Relaxed) {
        Ok(_) => code,
        Err(earlier) => earlier,
    };
    decode(first)
}

/// Sleeps until `deadline`, or returns the termination signal within 50 ms of it arriving (at
/// once if one was requested before).
pub fn sleep_until(deadline: Instant) -> Result<(), TerminationSignal> {
    loop {
        if let Some(signal) = termination_requested() {
            return Err(signal);
        }
        let now = Instant::now();
        if now >= deadline {
            return Ok(());
        }
        std::thread::sleep((deadline - now).min(SIGNAL_POLL));
    }
}
