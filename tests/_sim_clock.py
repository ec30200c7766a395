"""Simulated time for the loop tests (test_rt, test_faults, test_seq_window): the real RateClock on a simulated
CLOCK_MONOTONIC, where every sleep returns at once and moves the time to its wake-up."""

from __future__ import annotations

from typing import Any

from rt_link.rt import RateClock


class SimTime:
    """A simulated CLOCK_MONOTONIC, ns: `sleep_abs` moves it to the wake time, `work` moves it on, and each
    `read` moves it on by `step` after returning it (the clock a busy-spin sees advance)."""

    def __init__(self, now: int = 10**12, step: int = 0) -> None:
        self.now = now
        self.step = step
        self.reads = 0

    def read(self) -> int:
        t = self.now
        self.now += self.step
        self.reads += 1
        return t

    def sleep_abs(self, wake_ns: int) -> None:
        self.now = max(self.now, wake_ns)

    def work(self, ns: int) -> None:
        self.now += ns


def rate_clock(rate_hz: float, sim: Any, spin_ns: int = 0, stall_periods: int = 5) -> RateClock:
    """The real RateClock on simulated time: it reads `sim.now` (ns) and its sleeps move `sim.now` on."""

    def sleep_abs(wake_ns: int) -> None:
        sim.now = max(sim.now, wake_ns)

    return RateClock(rate_hz, spin_ns=spin_ns, stall_periods=stall_periods, now=lambda: sim.now, sleep_abs=sleep_abs)


SimClock = rate_clock  # the name the plant-loop tests call it by: SimClock(rate_hz, sim)
