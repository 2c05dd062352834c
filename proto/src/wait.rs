//! How a receiver idles while it waits for the next sample: the [`WaitStrategy`], its time
//! bounds ([`WaitTuning`]), and the decision between two polls ([`Idle::step`]), given the clock
//! and when the next sample is due ([`ArrivalPeriod`] learns that from the stream). Pure: the
//! caller passes every timestamp (ns of `CLOCK_MONOTONIC`, [`crate::monotonic_now_ns`]) and
//! does the polling, spinning, yielding and blocking itself, so clients and the daemon share
//! one rule.
//!
//! A waiter's loop, with `poll` taking a sample if there is one and `block(d)` sleeping on the
//! service's wake-up event (a notification ends it early) for at most `d`:
//! ```
//! # use semshare_proto::{ArrivalPeriod, Idle, WaitStep, WaitStrategy, WaitTuning, monotonic_now_ns};
//! # let mut polls = 0;
//! # let mut poll = || { polls += 1; (polls == 3).then_some(()) };
//! # let block = |_: Option<core::time::Duration>| {};
//! let mut period = ArrivalPeriod::new();
//! let idle = Idle::new(WaitStrategy::Backoff, WaitTuning::default(), monotonic_now_ns());
//! let sample = loop {
//!     if let Some(sample) = poll() {
//!         period.observe(monotonic_now_ns());
//!         break sample;
//!     }
//!     match idle.step(monotonic_now_ns(), period.next_due_ns()) {
//!         WaitStep::Spin => core::hint::spin_loop(),
//!         WaitStep::Yield => std::thread::yield_now(),
//!         WaitStep::Block(at_most) => block(at_most),
//!     }
//! };
//! ```

use core::fmt;
use core::str::FromStr;
use core::time::Duration;

/// How a receiver spends the time until the next sample arrives.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum WaitStrategy {
    /// Sleep on the wake-up event (an iceoryx2 WaitSet or listener) until a notification
    /// arrives: no CPU while idle, one kernel wake-up of latency per sample.
    #[default]
    Block,
    /// Busy-poll for [`WaitTuning::backoff_spin`], then poll and yield the core for
    /// [`WaitTuning::backoff_yield`], then block (Aeron's `BackoffIdleStrategy`, bounded by
    /// time): catches samples that follow closely (a pair's second map) without a wake-up.
    Backoff,
    /// Busy-poll without pause: the lowest latency, one core fully used; for a dedicated core.
    Spin,
    /// Block until [`WaitTuning::predictive_lead`] before the next sample is due, busy-poll from
    /// there until [`WaitTuning::predictive_late`] after it, then block: spin only around the
    /// expected arrival. With no due time (a stream not yet learned) or a sample later than the
    /// spin budget, it blocks.
    Predictive,
}

impl WaitStrategy {
    /// Every strategy, in the order the documentation lists them.
    pub const ALL: [WaitStrategy; 4] = [
        WaitStrategy::Block,
        WaitStrategy::Backoff,
        WaitStrategy::Spin,
        WaitStrategy::Predictive,
    ];

    /// The lowercase name used on command lines and in configuration files.
    pub fn name(self) -> &'static str {
        match self {
            WaitStrategy::Block => "block",
            WaitStrategy::Backoff => "backoff",
            WaitStrategy::Spin => "spin",
            WaitStrategy::Predictive => "predictive",
        }
    }
}

impl fmt::Display for WaitStrategy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A text is not the name of a [`WaitStrategy`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct WaitStrategyParseError {
    /// The text given.
    pub given: String,
}

impl fmt::Display for WaitStrategyParseError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "unknown wait strategy {:?}: expected one of ",
            self.given
        )?;
        for (i, strategy) in WaitStrategy::ALL.iter().enumerate() {
            let separator = if i == 0 { "" } else { ", " };
            write!(f, "{separator}{strategy}")?;
        }
        Ok(())
    }
}

impl std::error::Error for WaitStrategyParseError {}

impl FromStr for WaitStrategy {
    type Err = WaitStrategyParseError;

    /// The strategy named exactly (lowercase) as [`WaitStrategy::name`] writes it.
    fn from_str(text: &str) -> Result<WaitStrategy, WaitStrategyParseError> {
        WaitStrategy::ALL
            .into_iter()
            .find(|strategy| strategy.name() == text)
            .ok_or_else(|| WaitStrategyParseError {
                given: text.to_owned(),
            })
    }
}

/// The time bounds of the strategies that spin. Each spin phase is bounded, so a silent stream
/// costs at most `backoff_spin` (backoff) or `predictive_lead + predictive_late` (predictive)
/// of busy CPU per wait before the waiter blocks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WaitTuning {
    /// [`WaitStrategy::Backoff`]: busy-poll this long after the wait started.
    pub backoff_spin: Duration,
    /// [`WaitStrategy::Backoff`]: then poll and yield between polls this much longer, then block.
    pub backoff_yield: Duration,
    /// [`WaitStrategy::Predictive`]: start busy-polling this long before the sample is due; it
    /// covers the wake-up from the block and the stream's early jitter.
    pub predictive_lead: Duration,
    /// [`WaitStrategy::Predictive`]: busy-poll at most this long after the sample was due, then
    /// block.
    pub predictive_late: Duration,
}

impl WaitTuning {
    /// The defaults: backoff spins 50 µs and yields 200 µs more; predictive spins from 250 µs
    /// before the due time to 1 ms after it.
    pub const DEFAULT: WaitTuning = WaitTuning {
        backoff_spin: Duration::from_micros(50),
        backoff_yield: Duration::from_micros(200),
        predictive_lead: Duration::from_micros(250),
        predictive_late: Duration::from_millis(1),
    };
}

impl Default for WaitTuning {
    fn default() -> WaitTuning {
        WaitTuning::DEFAULT
    }
}

/// What a waiter does before it polls again.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WaitStep {
    /// Poll again at once (`core::hint::spin_loop()` in between).
    Spin,
    /// Yield the core (`sched_yield`), then poll again.
    Yield,
    /// Block on the wake-up event for at most this long (`None`: until a notification or the
    /// waiter's own deadline), then poll again. A notification ends the block early, so a
    /// sample that comes sooner than planned is not delayed.
    Block(Option<Duration>),
}

/// One wait for one sample: started at a time, with a strategy and its bounds. A new wait (after
/// a sample arrived, or when the caller starts waiting anew) is a new `Idle`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Idle {
    strategy: WaitStrategy,
    tuning: WaitTuning,
    started_ns: u64,
}

impl Idle {
    /// A wait that starts at `now_ns`.
    pub fn new(strategy: WaitStrategy, tuning: WaitTuning, now_ns: u64) -> Idle {
        Idle {
            strategy,
            tuning,
            started_ns: now_ns,
        }
    }

    /// The strategy.
    pub fn strategy(&self) -> WaitStrategy {
        self.strategy
    }

    /// What to do at `now_ns`, a poll having found nothing, when the next sample is due at
    /// `due_ns` (`None`: unknown). Only [`WaitStrategy::Predictive`] reads `due_ns`.
    pub fn step(&self, now_ns: u64, due_ns: Option<u64>) -> WaitStep {
        let tuning = &self.tuning;
        match self.strategy {
            WaitStrategy::Block => WaitStep::Block(None),
            WaitStrategy::Spin => WaitStep::Spin,
            WaitStrategy::Backoff => {
                let waited = Duration::from_nanos(now_ns.saturating_sub(self.started_ns));
                if waited < tuning.backoff_spin {
                    WaitStep::Spin
                } else if waited < tuning.backoff_spin + tuning.backoff_yield {
                    WaitStep::Yield
                } else {
                    WaitStep::Block(None)
                }
            }
            WaitStrategy::Predictive => {
                let Some(due_ns) = due_ns else {
                    return WaitStep::Block(None);
                };
                let spin_from_ns = due_ns.saturating_sub(nanos(tuning.predictive_lead));
                let spin_until_ns = due_ns.saturating_add(nanos(tuning.predictive_late));
                if now_ns < spin_from_ns {
                    WaitStep::Block(Some(Duration::from_nanos(spin_from_ns - now_ns)))
                } else if now_ns <= spin_until_ns {
                    WaitStep::Spin
                } else {
                    WaitStep::Block(None)
                }
            }
        }
    }
}

/// `duration` in ns, saturated at `u64::MAX` (584 years).
fn nanos(duration: Duration) -> u64 {
    u64::try_from(duration.as_nanos()).unwrap_or(u64::MAX)
}

/// A stream's period, learned from its arrival times: the shortest of the last
/// [`ArrivalPeriod::WINDOW`] intervals between arrivals. A dropped or late sample lengthens one
/// interval and is ignored; a faster stream is learned at its first short interval, a slower
/// one once the shorter intervals have left the window.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ArrivalPeriod {
    last_ns: Option<u64>,
    intervals_ns: [u64; ArrivalPeriod::WINDOW],
    len: usize,
    next: usize,
}

impl ArrivalPeriod {
    /// Intervals the period is the minimum of.
    pub const WINDOW: usize = 8;

    /// Nothing learned yet.
    pub fn new() -> ArrivalPeriod {
        ArrivalPeriod::default()
    }

    /// A sample arrived at `at_ns`. An arrival not after the last one is ignored.
    pub fn observe(&mut self, at_ns: u64) {
        if let Some(last_ns) = self.last_ns {
            if at_ns <= last_ns {
                return;
            }
            self.intervals_ns[self.next] = at_ns - last_ns;
            self.next = (self.next + 1) % ArrivalPeriod::WINDOW;
            self.len = (self.len + 1).min(ArrivalPeriod::WINDOW);
        }
        self.last_ns = Some(at_ns);
    }

    /// The learned period; `None` before the second arrival.
    pub fn period(&self) -> Option<Duration> {
        self.period_ns().map(Duration::from_nanos)
    }

    /// The last arrival.
    pub fn last_ns(&self) -> Option<u64> {
        self.last_ns
    }

    /// When the next sample is due: one period after the last arrival; `None` before the second
    /// arrival.
    pub fn next_due_ns(&self) -> Option<u64> {
        Some(self.last_ns?.saturating_add(self.period_ns()?))
    }

    fn period_ns(&self) -> Option<u64> {
        self.intervals_ns[..self.len].iter().copied().min()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const US: u64 = 1_000;
    const MS: u64 = 1_000_000;

    /// An arbitrary start of the synthetic clock, far from 0 so no subtraction saturates.
    const T0: u64 = 1_000_000 * MS;

    #[test]
    fn names_round_trip_and_a_bad_name_lists_the_good_ones() {
        for strategy in WaitStrategy::ALL {
            assert_eq!(strategy.name().parse::<WaitStrategy>(), Ok(strategy));
            assert_eq!(strategy.to_string(), strategy.name());
        }
        assert_eq!(WaitStrategy::default(), WaitStrategy::Block);
        let error = "Spin".parse::<WaitStrategy>().unwrap_err();
        assert_eq!(error.given, "Spin");
        assert_eq!(
            error.to_string(),
            "unknown wait strategy \"Spin\": expected one of block, backoff, spin, predictive"
        );
        assert!("".parse::<WaitStrategy>().is_err());
    }

    #[test]
    fn block_always_blocks_and_spin_always_spins() {
        let block = Idle::new(WaitStrategy::Block, WaitTuning::DEFAULT, T0);
        let spin = Idle::new(WaitStrategy::Spin, WaitTuning::DEFAULT, T0);
        for (now, due) in [
            (T0, None),
            (T0 + 5 * MS, Some(T0 + 5 * MS)),
            (T0 + 9 * MS, None),
        ] {
            assert_eq!(block.step(now, due), WaitStep::Block(None));
            assert_eq!(spin.step(now, due), WaitStep::Spin);
        }
    }

    #[test]
    fn backoff_spins_then_yields_then_blocks() {
        let tuning = WaitTuning {
            backoff_spin: Duration::from_micros(50),
            backoff_yield: Duration::from_micros(200),
            ..WaitTuning::DEFAULT
        };
        let idle = Idle::new(WaitStrategy::Backoff, tuning, T0);
        let due = Some(T0 + 10 * US); // ignored by backoff
        assert_eq!(idle.step(T0, due), WaitStep::Spin);
        assert_eq!(idle.step(T0 + 50 * US - 1, due), WaitStep::Spin);
        assert_eq!(idle.step(T0 + 50 * US, due), WaitStep::Yield);
        assert_eq!(idle.step(T0 + 250 * US - 1, due), WaitStep::Yield);
        assert_eq!(idle.step(T0 + 250 * US, due), WaitStep::Block(None));
        assert_eq!(idle.step(T0 + 10_000 * MS, due), WaitStep::Block(None));
        // A clock read before the start (another thread's stamp) counts as no time waited.
        assert_eq!(idle.step(T0 - MS, due), WaitStep::Spin);
    }

    #[test]
    fn predictive_blocks_until_the_lead_spins_through_the_late_budget_then_blocks() {
        let tuning = WaitTuning {
            predictive_lead: Duration::from_micros(250),
            predictive_late: Duration::from_millis(1),
            ..WaitTuning::DEFAULT
        };
        let idle = Idle::new(WaitStrategy::Predictive, tuning, T0);
        let due = T0 + 33 * MS;
        assert_eq!(
            idle.step(T0, Some(due)),
            WaitStep::Block(Some(Duration::from_nanos(33 * MS - 250 * US)))
        );
        assert_eq!(
            idle.step(due - 250 * US - 1, Some(due)),
            WaitStep::Block(Some(Duration::from_nanos(1)))
        );
        assert_eq!(idle.step(due - 250 * US, Some(due)), WaitStep::Spin);
        assert_eq!(idle.step(due, Some(due)), WaitStep::Spin);
        assert_eq!(idle.step(due + MS, Some(due)), WaitStep::Spin);
        assert_eq!(idle.step(due + MS + 1, Some(due)), WaitStep::Block(None));
        // Nothing learned: block.
        assert_eq!(idle.step(T0, None), WaitStep::Block(None));
        // A due time long past (an absent stream): block, no spinning at all.
        let late = Idle::new(WaitStrategy::Predictive, tuning, due + 5 * MS);
        assert_eq!(late.step(due + 5 * MS, Some(due)), WaitStep::Block(None));
        // A due time closer than the lead, and one near the clock's origin: spin at once.
        assert_eq!(idle.step(T0, Some(T0 + 100 * US)), WaitStep::Spin);
        assert_eq!(idle.step(10 * US, Some(20 * US)), WaitStep::Spin);
    }

    #[test]
    fn the_period_is_the_shortest_recent_interval() {
        let mut period = ArrivalPeriod::new();
        assert_eq!((period.period(), period.next_due_ns()), (None, None));
        period.observe(T0);
        assert_eq!(period.last_ns(), Some(T0));
        assert_eq!((period.period(), period.next_due_ns()), (None, None));
        period.observe(T0 + 34 * MS);
        assert_eq!(period.period(), Some(Duration::from_millis(34)));
        assert_eq!(period.next_due_ns(), Some(T0 + 68 * MS));
        period.observe(T0 + 67 * MS);
        assert_eq!(period.period(), Some(Duration::from_millis(33)));
        // A dropped sample: one interval of two periods, ignored.
        period.observe(T0 + 134 * MS);
        assert_eq!(period.period(), Some(Duration::from_millis(33)));
        assert_eq!(period.next_due_ns(), Some(T0 + 167 * MS));
        // Arrivals not after the last are ignored.
        period.observe(T0 + 134 * MS);
        period.observe(T0 + 100 * MS);
        assert_eq!(period.last_ns(), Some(T0 + 134 * MS));
        assert_eq!(period.period(), Some(Duration::from_millis(33)));
        // A slower stream (50 ms) is learned once the 33 ms interval has left the window.
        let mut at = T0 + 134 * MS;
        for i in 0..ArrivalPeriod::WINDOW {
            at += 50 * MS;
            period.observe(at);
            let expected = if i + 1 < ArrivalPeriod::WINDOW - 1 {
                33
            } else {
                50
            };
            assert_eq!(
                period.period(),
                Some(Duration::from_millis(expected)),
                "{i}"
            );
        }
        // A faster one at its first short interval.
        period.observe(at + 10 * MS);
        assert_eq!(period.period(), Some(Duration::from_millis(10)));
    }

    /// A 30 Hz stream with up to 100 µs of jitter, a dropped sample and a pause: the predictive
    /// waiter spins only inside each sample's window and never longer than lead + late per wait.
    #[test]
    fn predictive_spins_only_around_each_arrival_of_a_jittery_stream() {
        let tuning = WaitTuning::DEFAULT;
        let budget = nanos(tuning.predictive_lead + tuning.predictive_late);
        let jitter = [0, 80, 20, 100, 45, 5, 90, 30];
        let mut arrivals: Vec<u64> = (0..40u64)
            .map(|i| T0 + i * 33_333 * US + jitter[i as usize % 8] * US)
            .collect();
        arrivals.remove(20); // dropped
        for later in &mut arrivals[30..] {
            *later += 2_000 * MS; // the stream pauses for 2 s
        }
        let mut period = ArrivalPeriod::new();
        let mut caught_spinning = 0;
        let mut now = T0 - MS;
        for &arrival in &arrivals {
            let idle = Idle::new(WaitStrategy::Predictive, tuning, now);
            let (mut spun, mut spinning) = (0, false);
            // Step a 10 µs synthetic clock until the sample is there; a block ends at its
            // limit or at the arrival (the notification), whichever is first.
            while now < arrival {
                let step = idle.step(now, period.next_due_ns());
                spinning = step == WaitStep::Spin;
                match step {
                    WaitStep::Spin => {
                        spun += 10 * US;
                        now += 10 * US;
                    }
                    WaitStep::Block(Some(d)) => now = (now + nanos(d)).min(arrival),
                    WaitStep::Block(None) => now = arrival,
                    WaitStep::Yield => panic!("predictive never yields"),
                }
            }
            assert!(spun <= budget + 10 * US, "spun {spun} ns for {arrival}");
            caught_spinning += usize::from(spinning);
            period.observe(arrival);
        }
        // Caught without a wake-up: every sample but the first two (nothing learned yet), the
        // one after the drop and the one after the pause (both later than the spin budget).
        assert_eq!(caught_spinning, arrivals.len() - 4);
    }
}
