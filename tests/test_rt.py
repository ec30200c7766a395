"""The fixed-rate loop clock: deadline arithmetic, overrun policy, stalls; real-time setup report."""

from __future__ import annotations

import time

from rt_link.rt import RateClock, restore_gc, setup_realtime


class SimTime:
    """A simulated CLOCK_MONOTONIC: sleeping moves it to the wake time, `work` moves it on."""

    def __init__(self, t: int = 10**12) -> None:
        self.t = t

    def now(self) -> int:
        return self.t

    def sleep_abs(self, wake_ns: int) -> None:
        self.t = max(self.t, wake_ns)

    def work(self, ns: int) -> None:
        self.t += ns


def sim_clock(rate_hz: float = 1000.0, stall_periods: int = 5) -> tuple[RateClock, SimTime]:
    s = SimTime()
    return RateClock(rate_hz, spin_ns=0, stall_periods=stall_periods, now=s.now, sleep_abs=s.sleep_abs), s


def test_deadlines_are_absolute_and_do_not_drift():
    c, s = sim_clock()
    t0 = c.start()
    lat = []
    for _ in range(200):
        lat.append(c.wait())
        s.work(100_000 + 137)  # 10 % of the period, and an odd few ns that a relative sleep would accumulate
        assert c.advance() == 0
    assert c.deadline_ns == t0 + 200 * c.period_ns and c.tick == 200  # on the t0 + k·period grid
    assert lat == [0] * 200 and c.overruns == c.skipped == c.stalls == 0


def test_overrun_skips_missed_ticks_without_catch_up():
    c, s = sim_clock()
    t0 = c.start()
    c.wait()
    s.work(3_500_000)  # the tick's work takes 3.5 periods: deadlines t0+1, +2, +3 ms passed
    assert c.advance() == 3
    assert c.overruns == 1 and c.skipped == 3 and c.tick == 4
    assert c.deadline_ns == t0 + 4 * c.period_ns  # the first deadline still ahead
    assert c.wait() == 0  # and it is waited for: no catch-up burst
    assert c.advance() == 0 and c.overruns == 1 and c.tick == 5


def test_a_late_wake_beyond_stall_periods_counts_as_a_stall_not_an_overrun():
    c, s = sim_clock(stall_periods=3)
    t0 = c.start()
    s.t = t0 + 5 * c.period_ns  # the host "paused" us for 5 periods past the deadline
    assert c.wait() == 5 * c.period_ns
    assert c.stalls == 1 and c.overruns == 0
    assert c.advance() == 5 and c.overruns == 1 and c.skipped == 5
    assert c.deadline_ns == t0 + 6 * c.period_ns
    s.t = t0 + 6 * c.period_ns + 2 * c.period_ns  # 2 periods late: late, but not a stall (limit 3)
    assert c.wait() == 2 * c.period_ns and c.stalls == 1


def test_spin_wakes_early_then_spins_to_the_deadline():
    slept = []
    s = SimTime()

    def sleep_abs(wake: int) -> None:
        slept.append(wake)
        s.sleep_abs(wake)

    ticks = iter(range(10**12, 10**13, 7_000))  # each reading of the clock 7 µs later

    def now() -> int:
        s.t = max(s.t, next(ticks))
        return s.t

    c = RateClock(1000.0, spin_ns=80_000, now=now, sleep_abs=sleep_abs)
    t0 = c.start(10**12 + 5_000_000)
    late = c.wait()
    assert slept == [t0 - 80_000]  # the sleep ends spin_ns early ...
    assert 0 <= late < 7_000  # ... and the spin reads the clock until the deadline


def test_the_host_clock_wakes_after_the_deadline():
    c = RateClock(500.0, spin_ns=300_000)
    c.start()
    for _ in range(20):
        dl = c.deadline_ns
        assert c.wait() >= 0 and time.monotonic_ns() >= dl
        c.advance()


def test_setup_realtime_reports_each_step():
    r = setup_realtime(priority=None, cpu=0, lock_memory=False, freeze_gc=True)
    try:
        assert any("CPU 0" in a for a in r.applied) or any("affinity" in x for x in r.refused)
        assert "gc frozen and disabled" in r.applied
        rep = r.report()
        assert rep.startswith("rt setup:")
    finally:
        restore_gc()
        import os
        os.sched_setaffinity(0, range(os.cpu_count() or 1))


def test_setup_realtime_refusal_is_reported_not_raised():
    r = setup_realtime(cpu=10_000)
    assert r.refused and "10000" in r.refused[0]
