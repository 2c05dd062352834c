"""How a wait spends the time between polls: the strategies of ``proto/README.md`` ("Wait
strategies"), the same rule as ``semshare_proto::wait``. Pure: every time is passed in (ns of
CLOCK_MONOTONIC, ``time.monotonic_ns()``)."""

from __future__ import annotations

import enum
from dataclasses import dataclass


class WaitStrategy(enum.Enum):
    """How a receiver idles until the next sample (names as ``--wait`` takes them)."""

    #: Block on the service's event until a notification (the default).
    BLOCK = "block"
    #: Busy-poll ``backoff_spin``, then poll and yield ``backoff_yield`` more, then block.
    BACKOFF = "backoff"
    #: Busy-poll.
    SPIN = "spin"
    #: Block until ``predictive_lead`` before the next sample is due, busy-poll until
    #: ``predictive_late`` after it, then block; block while nothing is due.
    PREDICTIVE = "predictive"

    @classmethod
    def parse(cls, text: str) -> WaitStrategy:
        """The strategy named ``text``; ``ValueError`` naming it and the allowed names."""
        for strategy in cls:
            if strategy.value == text:
                return strategy
        allowed = ", ".join(strategy.value for strategy in cls)
        raise ValueError(f"unknown wait strategy {text!r}: expected one of {allowed}")


@dataclass(frozen=True)
class WaitTuning:
    """The spin bounds, in ns (``WaitTuning::DEFAULT`` of the Rust side)."""

    backoff_spin_ns: int = 50_000
    backoff_yield_ns: int = 200_000
    predictive_lead_ns: int = 250_000
    predictive_late_ns: int = 1_000_000


#: What to do before the next poll: ``("spin", None)``, ``("yield", None)``, or
#: ``("block", ns)`` (``ns`` None: until a notification or the caller's deadline).
Step = tuple[str, int | None]


@dataclass(frozen=True)
class Idle:
    """One wait for one sample, started at ``started_ns``."""

    strategy: WaitStrategy
    tuning: WaitTuning
    started_ns: int

    def step(self, now_ns: int, due_ns: int | None) -> Step:
        """What to do at ``now_ns`` after a poll found nothing, the next sample due at
        ``due_ns`` (None: unknown; only ``PREDICTIVE`` reads it)."""
        tuning = self.tuning
        if self.strategy is WaitStrategy.BLOCK:
            return ("block", None)
        if self.strategy is WaitStrategy.SPIN:
            return ("spin", None)
        if self.strategy is WaitStrategy.BACKOFF:
            waited = max(now_ns - self.started_ns, 0)
            if waited < tuning.backoff_spin_ns:
                return ("spin", None)
            if waited < tuning.backoff_spin_ns + tuning.backoff_yield_ns:
                return ("yield", None)
            return ("block", None)
        if due_ns is None:
            return ("block", None)
        spin_from = max(due_ns - tuning.predictive_lead_ns, 0)
        if now_ns < spin_from:
            return ("block", spin_from - now_ns)
        if now_ns <= due_ns + tuning.predictive_late_ns:
            return ("spin", None)
        return ("block", None)


class ArrivalPeriod:
    """A stream's period: the shortest of the last ``WINDOW`` intervals between arrivals."""

    WINDOW = 8

    def __init__(self) -> None:
        self.last_ns: int | None = None
        self._intervals: list[int] = []

    def observe(self, at_ns: int) -> None:
        """A sample arrived at ``at_ns``; an arrival not after the last is ignored."""
        if self.last_ns is not None:
            if at_ns <= self.last_ns:
                return
            self._intervals = [*self._intervals, at_ns - self.last_ns][-self.WINDOW :]
        self.last_ns = at_ns

    def period_ns(self) -> int | None:
        """The learned period; None before the second arrival."""
        return min(self._intervals) if self._intervals else None

    def next_due_ns(self) -> int | None:
        """One period after the last arrival; None before the second arrival."""
        period = self.period_ns()
        if self.last_ns is None or period is None:
            return None
        return self.last_ns + period
