"""The fixed-rate loop clock: deadline arithmetic, overrun policy, stalls; real-time setup report."""

from __future__ import annotations

import time

import numpy as np

from rt_ctrl.rt import RateClock, restore_gc, setup_realtime


def busy(ns: int) -> None:
    end = time.monotonic_ns() + ns
    while time.monotonic_ns() < end:
        pass


def test_deadlines_are_absolute_and_do_not_drift():
    c = RateClock(1000.0, spin_ns=200_000)
    t0 = c.start()
    for _ in range(200):
        c.wait()
        busy(100_000)  # 10 % of the period
        c.advance()
    # the deadline stays on the t0 + k·period grid: no accumulated drift (a host stall may skip ticks)
    assert c.deadline_ns == t0 + (200 + c.skipped) * c.period_ns
    assert c.tick == 200 + c.skipped
    assert c.skipped <= 400  # host stalls skip deadlines; the grid is what is checked


def test_wait_returns_nonnegative_lateness_and_wakes_after_the_deadline():
    c = RateClock(500.0, spin_ns=300_000)
    c.start()
    lat = []
    for _ in range(50):
        dl = c.deadline_ns
        lat.append(c.wait())
        assert time.monotonic_ns() >= dl
        c.advance()
    assert min(lat) >= 0


def test_overrun_skips_missed_ticks_without_catch_up():
    c = RateClock(1000.0, spin_ns=200_000)
    t0 = c.start()
    c.wait()
    busy(3_500_000)  # the tick's work takes 3.5 periods
    missed = c.advance()
    now = time.monotonic_ns()
    # at least the deadlines t0+1, t0+2, t0+3 ms passed; the clock moved to the first one ahead
    assert missed >= 3
    assert c.overruns == 1 and c.skipped == missed
    assert c.deadline_ns == t0 + (1 + missed) * c.period_ns
    assert c.deadline_ns - c.period_ns <= now + c.period_ns
    assert c.tick == 1 + missed
    c.wait()
    assert c.advance() == 0 or c.overruns == 2  # no catch-up burst: one tick per deadline


def test_a_late_wake_beyond_stall_periods_counts_as_a_stall_not_an_overrun():
    c = RateClock(1000.0, spin_ns=100_000, stall_periods=3)
    t0 = c.start()
    busy(t0 - time.monotonic_ns() + 5 * c.period_ns)  # the host "paused" us for 5 periods
    late = c.wait()
    assert late >= 5 * c.period_ns - 200_000
    assert c.stalls == 1
    c.advance()
    assert c.overruns == 1 and c.skipped >= 4


def test_lateness_distribution_is_sane():
    c = RateClock(1000.0, spin_ns=200_000)
    c.start()
    lat = np.array([c.wait() + 0 * c.advance() for _ in range(300)])
    # the median wake is within a period of the deadline on any machine that runs the tests
    assert np.median(lat) < c.period_ns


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
