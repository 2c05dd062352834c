"""The wait strategies on a synthetic clock, and their names and bounds against
``proto/README.md`` ("Wait strategies"), which the Rust side (``semshare_proto::wait``) follows.

Run from the repository root: ``python3 -m unittest discover -s client/python/tests -v``.
"""

from __future__ import annotations

import sys
import unittest
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from semshare_client import __main__ as cli  # noqa: E402
from semshare_client.wait import ArrivalPeriod, Idle, WaitStrategy, WaitTuning  # noqa: E402
from test_proto import readme, table_after  # noqa: E402

US = 1_000
MS = 1_000_000
T0 = 1_000_000 * MS


class ContractTest(unittest.TestCase):
    def test_names_are_the_readmes(self) -> None:
        names = [row[0].strip("`") for row in table_after(readme(), "## Wait strategies")]
        self.assertEqual(names, [strategy.value for strategy in WaitStrategy])

    def test_default_bounds_are_the_readmes(self) -> None:
        rows = table_after(readme(), "A notification ends every block. Default bounds")
        bounds = {row[0].strip("`"): int(row[1].split()[0]) * US for row in rows}
        tuning = WaitTuning()
        self.assertEqual(
            bounds,
            {
                "backoff_spin": tuning.backoff_spin_ns,
                "backoff_yield": tuning.backoff_yield_ns,
                "predictive_lead": tuning.predictive_lead_ns,
                "predictive_late": tuning.predictive_late_ns,
            },
        )

    def test_a_bad_name_lists_the_good_ones(self) -> None:
        for strategy in WaitStrategy:
            self.assertIs(WaitStrategy.parse(strategy.value), strategy)
        with self.assertRaisesRegex(
            ValueError,
            r"unknown wait strategy 'Spin': expected one of block, backoff, spin, predictive",
        ):
            WaitStrategy.parse("Spin")
        args = cli.parser().parse_args(
            ["roundtrip", "--rig", "r", "--cam120", "a", "--cam60", "b", "--out", "o"]
        )
        self.assertIs(args.wait, WaitStrategy.BLOCK)


class IdleTest(unittest.TestCase):
    def test_block_and_spin(self) -> None:
        block = Idle(WaitStrategy.BLOCK, WaitTuning(), T0)
        spin = Idle(WaitStrategy.SPIN, WaitTuning(), T0)
        for now, due in [(T0, None), (T0 + 5 * MS, T0 + 5 * MS)]:
            self.assertEqual(block.step(now, due), ("block", None))
            self.assertEqual(spin.step(now, due), ("spin", None))

    def test_backoff_spins_then_yields_then_blocks(self) -> None:
        idle = Idle(WaitStrategy.BACKOFF, WaitTuning(), T0)
        self.assertEqual(idle.step(T0 + 50 * US - 1, None), ("spin", None))
        self.assertEqual(idle.step(T0 + 50 * US, None), ("yield", None))
        self.assertEqual(idle.step(T0 + 250 * US - 1, None), ("yield", None))
        self.assertEqual(idle.step(T0 + 250 * US, None), ("block", None))

    def test_predictive_blocks_spins_around_the_due_time_then_blocks(self) -> None:
        idle = Idle(WaitStrategy.PREDICTIVE, WaitTuning(), T0)
        due = T0 + 33 * MS
        self.assertEqual(idle.step(T0, None), ("block", None))
        self.assertEqual(idle.step(T0, due), ("block", 33 * MS - 250 * US))
        self.assertEqual(idle.step(due - 250 * US, due), ("spin", None))
        self.assertEqual(idle.step(due + MS, due), ("spin", None))
        self.assertEqual(idle.step(due + MS + 1, due), ("block", None))


class ArrivalPeriodTest(unittest.TestCase):
    def test_the_shortest_recent_interval(self) -> None:
        period = ArrivalPeriod()
        period.observe(T0)
        self.assertIsNone(period.next_due_ns())
        period.observe(T0 + 34 * MS)
        period.observe(T0 + 67 * MS)
        period.observe(T0 + 134 * MS)  # a dropped sample: ignored
        period.observe(T0 + 100 * MS)  # not after the last: ignored
        self.assertEqual(period.period_ns(), 33 * MS)
        self.assertEqual(period.next_due_ns(), T0 + 167 * MS)
        at = T0 + 134 * MS
        for _ in range(ArrivalPeriod.WINDOW):
            at += 50 * MS
            period.observe(at)
        self.assertEqual(period.period_ns(), 50 * MS)


if __name__ == "__main__":
    unittest.main()
