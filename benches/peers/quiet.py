"""Is the machine quiet? The CPU that other processes use while a block is timed.

A block is timed inside `CpuWatch`: it reads the machine's busy time from /proc/stat and this
process's own CPU time, children included (the engine runs as a child), before and after, and
gives the difference as cores used by others over the block's wall time. Steal time (the
hypervisor running someone else on our cores) is kept apart.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

TICK = os.sysconf("SC_CLK_TCK")


def _machine_ticks() -> tuple[int, int]:
    """(busy, steal) jiffies of all CPUs: user + nice + system + irq + softirq, and steal."""
    with open("/proc/stat") as f:
        fields = [int(x) for x in f.readline().split()[1:]]
    user, nice, system, _idle, _iowait, irq, softirq = fields[:7]
    steal = fields[7] if len(fields) > 7 else 0
    return user + nice + system + irq + softirq, steal


def _own_ticks() -> int:
    """utime + stime + cutime + cstime of this process (children counted once they are waited)."""
    with open("/proc/self/stat") as f:
        after_comm = f.read().rsplit(")", 1)[1].split()
    # after_comm[0] is field 3 (state); utime..cstime are fields 14..17.
    return sum(int(x) for x in after_comm[11:15])


def loadavg() -> list[float]:
    with open("/proc/loadavg") as f:
        return [float(x) for x in f.read().split()[:3]]


@dataclass
class Watch:
    other_cores: float = 0.0
    steal_cores: float = 0.0
    wall_s: float = 0.0
    loadavg: tuple[float, ...] = ()


class CpuWatch:
    """`with CpuWatch() as w: ...` then `w.result` holds the others' cores over the block."""

    def __enter__(self) -> "CpuWatch":
        self._t = time.perf_counter()
        self._busy, self._steal = _machine_ticks()
        self._own = _own_ticks()
        return self

    def __exit__(self, *exc: object) -> bool:
        wall = max(time.perf_counter() - self._t, 1e-3)
        busy, steal = _machine_ticks()
        own = _own_ticks()
        others = ((busy - self._busy) - (own - self._own)) / TICK / wall
        self.result = Watch(
            other_cores=round(max(0.0, others), 3),
            steal_cores=round((steal - self._steal) / TICK / wall, 3),
            wall_s=round(wall, 3),
            loadavg=tuple(loadavg()),
        )
        return False


def wait_quiet(max_cores: float, timeout_s: float, log) -> float:
    """Sample others' CPU over 1 s until it is below `max_cores`, or `timeout_s` passed."""
    deadline = time.monotonic() + timeout_s
    while True:
        with CpuWatch() as w:
            time.sleep(1.0)
        others = w.result.other_cores
        if others < max_cores:
            return others
        if time.monotonic() > deadline:
            log(f"  [busy] others still use {others:.2f} cores after {timeout_s:.0f} s: going on")
            return others
        log(f"  [busy] others use {others:.2f} cores (load {w.result.loadavg[0]:.2f}), waiting")
        time.sleep(4.0)
