"""Real-time process setup (SCHED_FIFO, CPU affinity, mlockall, GC) and the fixed-rate loop clock.

Each setup step is optional and reported: what took effect and what was refused and why.
The clock uses absolute deadlines on CLOCK_MONOTONIC: libc clock_nanosleep(TIMER_ABSTIME) to a
little before the deadline, then a busy-spin to the deadline (docs/realtime.md).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1
MCL_CURRENT, MCL_FUTURE = 1, 2


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


_libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
_libc.clock_nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.c_void_p]
_libc.clock_nanosleep.restype = ctypes.c_int

PR_SET_PDEATHSIG = 1


def _resolve_prctl() -> Any:
    """libc's prctl, looked up now, in the parent: a forked child must not dlopen or dlsym."""
    try:
        fn = _libc.prctl
    except AttributeError:  # not Linux
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    fn.restype = ctypes.c_int
    return fn


_PRCTL = _resolve_prctl()


def die_with_parent(parent_pid: int, sig: int = signal.SIGTERM) -> Callable[[], None]:
    """A subprocess preexec_fn: the child gets `sig` when parent_pid dies, even by SIGKILL (Linux; else a no-op).

    PR_SET_PDEATHSIG fires when the thread that forked the child ends, so fork from the thread
    that lives as long as the process (the main thread). The child only calls the prctl resolved
    before the fork, then compares its parent with parent_pid (taken before the fork): when the
    parent died before prctl took effect, the child signals itself.
    """

    def preexec() -> None:
        if _PRCTL is None:
            return
        _PRCTL(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
        if os.getppid() != parent_pid:
            os.kill(os.getpid(), int(sig))

    return preexec


@dataclass
class RtSetup:
    """What the real-time setup asked for and what took effect."""

    applied: list[str] = field(default_factory=list)
    refused: list[str] = field(default_factory=list)

    def report(self) -> str:
        parts = [f"rt setup: {', '.join(self.applied) or 'nothing applied'}"]
        parts += [f"  refused: {r}" for r in self.refused]
        return "\n".join(parts)


_DMA_FD: list[int] = []


def setup_realtime(priority: int | None = None, cpu: int | None = None, lock_memory: bool = False,
                   freeze_gc: bool = False, dma_latency: bool = False) -> RtSetup:
    """Apply the requested real-time settings to this process; never raises for a refusal.

    dma_latency holds /dev/cpu_dma_latency at 0 µs while the process lives (as cyclictest does),
    which keeps the CPUs out of deep idle states and shortens wake-ups.
    """
    r = RtSetup()
    if dma_latency and not _DMA_FD:
        try:
            fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
            os.write(fd, (0).to_bytes(4, "little"))
            _DMA_FD.append(fd)
            r.applied.append("cpu_dma_latency 0 µs")
        except OSError as exc:
            r.refused.append(f"cpu_dma_latency: {exc.strerror or exc}")
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            r.applied.append(f"pinned to CPU {cpu}")
        except (OSError, ValueError) as exc:
            r.refused.append(f"CPU affinity {cpu}: {exc}")
    # The slow steps (mlockall faults in every mapped page, ~90 ms for a controller's 350 MB; a full
    # collection, ~60 ms) run before SCHED_FIFO: at a real-time priority they would hold the CPU that
    # other loops of the same priority share, and their watchdogs would fire (a second arm starting).
    after: list[tuple[bool, str]] = []
    if lock_memory:
        if _libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            after.append((True, "mlockall"))
        else:
            after.append((False, f"mlockall: {os.strerror(ctypes.get_errno())}"))
    if freeze_gc:
        gc.collect()
        gc.freeze()
        gc.disable()
        after.append((True, "gc frozen and disabled"))
    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            r.applied.append(f"SCHED_FIFO priority {priority}")
        except (OSError, ValueError) as exc:
            r.refused.append(f"SCHED_FIFO {priority}: {exc}")
    for ok, what in after:
        (r.applied if ok else r.refused).append(what)
    return r


def restore_gc() -> None:
    gc.enable()
    gc.unfreeze()


def leave_realtime() -> None:
    """After the loop: back to SCHED_OTHER, release /dev/cpu_dma_latency, GC on (never raises).

    A process's teardown (closing the bus, reading the log back, the audit) must not run at a
    real-time priority: it would starve the other processes finishing the same run.
    """
    restore_gc()
    with contextlib.suppress(AttributeError, OSError):
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    while _DMA_FD:
        with contextlib.suppress(OSError):
            os.close(_DMA_FD.pop())


class RateClock:
    """Absolute-deadline ticking at a fixed rate.

    Overrun policy: when a tick's work ends after the next deadline, the missed deadlines are
    skipped (counted in `skipped`) and the clock moves to the first deadline still ahead — no
    catch-up burst. A wake-up later than `stall_periods` periods counts as a host stall, apart
    from ordinary overruns.

    `now` (CLOCK_MONOTONIC ns) and `sleep_abs` (sleep until an absolute time of that clock) are
    injectable, so the deadline logic is tested on a simulated clock; the defaults are the host's
    clock and libc clock_nanosleep(TIMER_ABSTIME). The loops read their watchdogs' time from the
    same clock (`now()`), so their timeouts run on simulated time in the tests too.
    """

    def __init__(self, rate_hz: float, spin_ns: int = 30_000, stall_periods: int = 5,
                 now: Callable[[], int] = time.monotonic_ns, sleep_abs: Callable[[int], None] | None = None) -> None:
        if not rate_hz > 0:
            raise ValueError("rate_hz must be > 0")
        self.period_ns = int(round(1e9 / rate_hz))
        self.spin_ns = int(spin_ns)
        self.stall_ns = int(stall_periods) * self.period_ns
        self.t0_ns = 0
        self.deadline_ns = 0
        self.tick = 0
        self.overruns = 0
        self.skipped = 0
        self.stalls = 0
        self._ts = _Timespec()
        self._now = now
        self._sleep_abs = self._nanosleep_abs if sleep_abs is None else sleep_abs

    def now(self) -> int:
        """This clock's time now, ns (CLOCK_MONOTONIC by default): the clock of the loop's own timeouts too."""
        return self._now()

    def _nanosleep_abs(self, wake_ns: int) -> None:
        ts = self._ts
        ts.tv_sec, ts.tv_nsec = divmod(wake_ns, 1_000_000_000)
        while _libc.clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, ts, None) == 4:  # EINTR
            pass

    def start(self, t0_ns: int | None = None) -> int:
        """Set tick 0's deadline (default: one period from now) and return it."""
        self.t0_ns = self._now() + self.period_ns if t0_ns is None else int(t0_ns)
        self.deadline_ns = self.t0_ns
        self.tick = 0
        return self.t0_ns

    def sleep_until(self, deadline_ns: int) -> int:
        """Sleep (then spin) until deadline_ns on CLOCK_MONOTONIC; return the lateness in ns."""
        now_ns = self._now
        wake = deadline_ns - self.spin_ns
        if wake > now_ns():
            self._sleep_abs(wake)
        now = now_ns()
        while now < deadline_ns:
            now = now_ns()
        return now - deadline_ns

    def wait(self) -> int:
        """Wait for the current tick's deadline; return the wake-up lateness in ns."""
        late = self.sleep_until(self.deadline_ns)
        if late > self.stall_ns:
            self.stalls += 1
        return late

    def advance(self) -> int:
        """End the current tick: move to the next deadline, skipping any that already passed.

        Returns the number of deadlines skipped (0 on time).
        """
        nxt = self.deadline_ns + self.period_ns
        now = self._now()
        missed = 0
        if now > nxt:
            missed = (now - nxt) // self.period_ns + 1
            self.overruns += 1
            self.skipped += missed
            nxt += missed * self.period_ns
        self.deadline_ns = nxt
        self.tick += 1 + missed
        return missed

    @property
    def t_s(self) -> float:
        """Controller time of the current tick, s (tick · period)."""
        return self.tick * self.period_ns * 1e-9


class StopFlag:
    """Set by SIGTERM/SIGINT (once installed); loops poll `flag`; `signum` is the signal that set it (0: none)."""

    def __init__(self) -> None:
        self.flag = False
        self.signum = 0

    def __call__(self, signum: object = 0, *_: object) -> None:
        if isinstance(signum, int) and not self.signum:
            self.signum = signum
        self.flag = True

    @classmethod
    def install(cls) -> StopFlag:
        """A new flag as the process's SIGTERM and SIGINT handler (from the main thread; elsewhere not installed).

        For entry points only (the command line's commands, the plant's main): the loops take a
        StopFlag and never install one themselves.
        """
        stop = cls()
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(ValueError):  # not the main thread
                signal.signal(sig, stop)
        return stop
