"""The fixed-rate loop clock: deadline arithmetic, overrun policy, stalls; real-time setup report."""

from __future__ import annotations

import gc
import os
import time

from _sim_clock import SimTime, rate_clock

from rt_link.rt import RateClock, restore_gc, setup_realtime


def sim_clock(rate_hz: float = 1000.0, stall_periods: int = 5) -> tuple[RateClock, SimTime]:
    s = SimTime()
    return rate_clock(rate_hz, s, stall_periods=stall_periods), s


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
    s.now = t0 + 5 * c.period_ns  # the host "paused" us for 5 periods past the deadline
    assert c.wait() == 5 * c.period_ns
    assert c.stalls == 1 and c.overruns == 0
    assert c.advance() == 5 and c.overruns == 1 and c.skipped == 5
    assert c.deadline_ns == t0 + 6 * c.period_ns
    s.now = t0 + 6 * c.period_ns + 2 * c.period_ns  # 2 periods late: late, but not a stall (limit 3)
    assert c.wait() == 2 * c.period_ns and c.stalls == 1


def test_spin_wakes_early_then_spins_to_the_deadline():
    s = SimTime(step=7_000)  # each reading of the clock 7 µs later
    slept: list[int] = []

    def sleep_abs(wake: int) -> None:
        slept.append(wake)
        s.sleep_abs(wake)

    c = RateClock(1000.0, spin_ns=80_000, now=s.read, sleep_abs=sleep_abs)
    t0 = c.start(s.now + 5_000_000)
    late = c.wait()
    assert slept == [t0 - 80_000]  # one sleep, ending spin_ns early ...
    # ... then the spin reads the clock until it is past the deadline: t0 - 80 µs + 12 × 7 µs = t0 + 4 µs
    assert late == 4_000 and s.reads == 2 + 12


def test_a_deadline_within_the_spin_is_spun_to_without_a_sleep():
    s = SimTime(step=7_000)
    slept: list[int] = []
    c = RateClock(1000.0, spin_ns=80_000, now=s.read, sleep_abs=slept.append)
    t0 = c.start(s.now + 50_000)
    assert c.wait() == 6_000 and slept == []  # read at t0 - 50 µs, t0 - 43 µs, ..., t0 + 6 µs
    assert s.now == t0 + 13_000  # one reading after the last


def test_the_host_clock_and_sleep_never_wake_before_the_deadline():
    c = RateClock(500.0, spin_ns=300_000)  # the defaults: CLOCK_MONOTONIC and clock_nanosleep(TIMER_ABSTIME)
    c.start()
    for _ in range(20):
        dl = c.deadline_ns
        late = c.wait()
        assert 0 <= late <= time.monotonic_ns() - dl  # the lateness is read on the clock of the deadlines
        c.advance()


def test_setup_realtime_reports_each_step():
    allowed = os.sched_getaffinity(0)
    cpu = min(allowed)
    try:
        r = setup_realtime(priority=None, cpu=cpu, lock_memory=False, freeze_gc=True)
        assert r.applied == [f"pinned to CPU {cpu}", "gc frozen and disabled"] and r.refused == []
        assert os.sched_getaffinity(0) == {cpu}
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        assert r.report() == f"rt setup: pinned to CPU {cpu}, gc frozen and disabled"
    finally:
        restore_gc()
        os.sched_setaffinity(0, allowed)


def test_setup_realtime_refusal_is_reported_not_raised():
    before = os.sched_getaffinity(0)
    r = setup_realtime(cpu=10_000)
    assert r.applied == [] and len(r.refused) == 1 and r.refused[0].startswith("CPU affinity 10000: ")
    assert os.sched_getaffinity(0) == before
    assert r.report().splitlines() == ["rt setup: nothing applied", f"  refused: {r.refused[0]}"]


def test_the_slow_setup_steps_come_before_sched_fifo(monkeypatch) -> None:
    """mlockall's page faults and the full collection run at the normal policy: at SCHED_FIFO they would starve
    another arm's loop of the same priority on the same CPU. The scheduler and gc calls are the real ones, their
    order recorded; mlockall is only recorded (locking the test runner's whole memory would outlive the test)."""
    import rt_link.rt as rt

    order: list[str] = []
    real_sched, real_collect = os.sched_setscheduler, gc.collect

    def sched(*a):  # noqa: ANN002, ANN202
        order.append("fifo")
        return real_sched(*a)

    def collect(*a):  # noqa: ANN002, ANN202
        order.append("gc")
        return real_collect(*a)

    class Libc:
        def mlockall(self, flags: int) -> int:
            order.append("mlockall")
            return 0

    monkeypatch.setattr(os, "sched_setscheduler", sched)
    monkeypatch.setattr(gc, "collect", collect)
    monkeypatch.setattr(rt, "_libc", Libc())
    try:
        setup = setup_realtime(priority=1, lock_memory=True, freeze_gc=True)
    finally:
        restore_gc()
        monkeypatch.undo()
        rt.leave_realtime()
    assert order == ["mlockall", "gc", "fifo"], order
    assert "mlockall" in setup.applied and "gc frozen and disabled" in setup.applied
    assert "SCHED_FIFO priority 1" in setup.applied or any(x.startswith("SCHED_FIFO 1") for x in setup.refused)
