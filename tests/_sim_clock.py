"""A paced-loop clock on simulated time, for the plant loop tests (test_faults, test_seq_window)."""

from __future__ import annotations

from typing import Any


class SimClock:
    """A paced-loop clock on simulated time: every wait returns at once and moves `now` to the deadline."""

    def __init__(self, rate_hz: float, sim: Any) -> None:
        self.period_ns = int(round(1e9 / rate_hz))
        self.deadline_ns = 0
        self.sim = sim

    def start(self) -> None:
        self.deadline_ns = self.sim.now + self.period_ns

    def wait(self) -> int:
        self.sim.now = max(self.sim.now, self.deadline_ns)
        return 0

    def sleep_until(self, ns: int) -> int:
        self.sim.now = max(self.sim.now, ns)
        return 0

    def advance(self) -> None:  # as RateClock: deadlines already past are skipped
        nxt = self.deadline_ns + self.period_ns
        if self.sim.now > nxt:
            nxt += ((self.sim.now - nxt) // self.period_ns + 1) * self.period_ns
        self.deadline_ns = nxt
