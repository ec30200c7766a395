"""Benchmark of the real-time loop: rt_ctrl.node.run_realtime on RateClock, against cyclictest, same run.

1. The loop. A child process with the real-time setup (SCHED_FIFO --priority, pinned to --cpu,
   mlockall, gc frozen and disabled: rt_link.rt.setup_realtime) runs the controller node's own
   loop, `rt_ctrl.node.run_realtime`, at 1 kHz for --duration seconds. Each tick is the real one:
   the newest state through the port (the codec's checks and decode), the reference, one
   `Controller.step` (paper-case1, nfppc-ed, n = 2), the command encoded, one telemetry row into
   a `telemetry.ring.ShmRing` (reserve / tap_row / commit) that a reader in ANOTHER process drains
   every 20 ms, as the recorder does (--drain none: nobody drains it; the ring is then made big
   enough for the whole run). Only the network is left out: the port replays the states of an
   in-process simulation of the same config, already encoded as frames (so the commands the loop
   computes must equal the simulation's bit for bit: checked). The bus is bench_bus.py's job.
   Reported: wake-up lateness (after the spin) p50/p99/p99.9/max; the kernel's own wake-up
   (clock_nanosleep's return minus the time asked for: what cyclictest measures; the spin hides
   up to rt.spin_us of it); compute (the node's figure, wake -> command sent) and the whole tick
   (poll -> end of tick) p50/p99; overruns per 10,000 ticks with the host stalls
   (lateness > rt.stall_periods periods, default 5) counted apart.
2. cyclictest (Debian rt-tests) with the same priority, CPU, interval and tick count
   (`cyclictest -m -p P -a CPU -t 1 -i INTERVAL -l TICKS -q -h 20000 --json=FILE`: the JSON has
   the 1 µs histogram; without -h it has only min/avg/max), parsed into the same percentiles;
   ratios loop/cyclictest per percentile. Missing cyclictest: the column is skipped, with why.
3. Highest sustainable rate: short runs of the same loop at --rates; the highest rate with at most
   0.1 % overruns (stalls apart). Aim: 5 kHz.

Targets: lateness p99 <= 10 µs, p99.9 <= 100 µs; overruns <= 1 per 10,000 ticks (stalls apart);
whole-tick compute p99 <= 50 µs.

    python tools/bench_loop.py [--quick] [--json] [--duration S] [--cpu N] [--priority P]

The machine's load average and the CPU's steal time over the run are printed with the figures:
other work on the host makes them noisy.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import _bench as bench  # noqa: E402

PRESET = "paper-case1"
KIND = "nfppc-ed"
DEFAULT_RATES = (1000, 2000, 3000, 5000, 8000, 10000, 15000, 20000)
QUICK_RATES = (1000, 2000, 3000, 5000, 8000, 10000)
TARGET_LATE_P99_US = 10.0
TARGET_LATE_P999_US = 100.0
TARGET_OVERRUNS_PER_10K = 1.0
TARGET_COMPUTE_P99_US = 50.0
SUSTAIN_MAX_FRACTION = 1e-3  # 0.1 % overruns (stalls apart)
SUSTAIN_AIM_HZ = 5000
HIST_MAX_US = 20000  # cyclictest histogram range; above it a sample counts as an overflow
PCTS = (50, 99, 99.9)


# ------------------------------------------------------------------------------------------------
# statistics


def pct_us(x_ns: np.ndarray) -> dict[str, float]:
    """p50/p99/p99.9/max in µs (NaN when empty)."""
    if x_ns.size == 0:
        return {"n": 0, "p50": float("nan"), "p99": float("nan"), "p99.9": float("nan"), "max": float("nan")}
    p = np.percentile(x_ns, PCTS) / 1e3
    return {"n": int(x_ns.size), "p50": float(p[0]), "p99": float(p[1]), "p99.9": float(p[2]),
            "max": float(x_ns.max()) / 1e3}


def host_noise() -> dict[str, Any]:
    """Load average and per-CPU steal/total jiffies (to difference over a run)."""
    d: dict[str, Any] = {}
    with contextlib.suppress(OSError):
        d["loadavg"] = Path("/proc/loadavg").read_text().split()[:3]
    with contextlib.suppress(OSError):
        for ln in Path("/proc/stat").read_text().splitlines():
            if ln.startswith("cpu") and ln[3:4].isdigit():
                f = [int(v) for v in ln.split()[1:]]
                d[ln.split()[0]] = {"steal": f[7] if len(f) > 7 else 0, "total": sum(f)}
    return d


def steal_pct(before: dict[str, Any], after: dict[str, Any], cpu: int) -> float:
    """Steal time of one CPU between two host_noise() readings, % of its time."""
    k = f"cpu{cpu}"
    if k not in before or k not in after:
        return float("nan")
    dt = after[k]["total"] - before[k]["total"]
    return 100.0 * (after[k]["steal"] - before[k]["steal"]) / dt if dt > 0 else float("nan")


def other_rt_threads(me: int) -> set[str]:
    """User-space SCHED_FIFO/RR threads on the host that are not this process's descendants."""
    stats: dict[int, list[str]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        with contextlib.suppress(OSError, IndexError):
            raw = Path(f"/proc/{d}/stat").read_text()
            stats[int(d)] = raw[raw.rfind(")") + 2:].split()
    found: set[str] = set()
    for pid, f in stats.items():
        ppid, chain = int(f[1]), pid
        if pid == 2 or ppid == 2:  # kernel threads
            continue
        while chain > 1 and chain != me:
            chain = int(stats[chain][1]) if chain in stats else 0
        if chain == me:
            continue
        with contextlib.suppress(OSError):
            for tid in os.listdir(f"/proc/{pid}/task"):
                with contextlib.suppress(OSError, IndexError):
                    raw = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
                    comm = raw[raw.find("(") + 1 : raw.rfind(")")]
                    t = raw[raw.rfind(")") + 2:].split()
                    if int(t[38]) in (1, 2):  # SCHED_FIFO, SCHED_RR
                        found.add(f"{comm} (pid {pid}, prio {t[37]}, cpu {t[36]})")
    return found


class RtWatch:
    """Samples, in a thread, the other real-time threads on the host while a phase runs."""

    def __init__(self, every_s: float = 1.0) -> None:
        import threading

        self.seen: set[str] = set()
        self._stop = threading.Event()
        self._every = every_s
        self._th = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        me = os.getpid()
        while not self._stop.is_set():
            self.seen |= other_rt_threads(me)
            self._stop.wait(self._every)

    def __enter__(self) -> RtWatch:
        self._th.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._th.join(5.0)


# ------------------------------------------------------------------------------------------------
# child: the ring reader (another process, as the recorder is)


def child_reader(ring_name: str) -> int:
    from telemetry.recorder import pid_alive
    from telemetry.ring import ShmRing

    ring = ShmRing.attach(ring_name)
    ring.set_consumer(os.getpid())
    rows = events = 0
    print(json.dumps({"ready": True}), flush=True)
    while True:
        closed = ring.closed
        rows += len(ring.read_available())
        events += len(ring.read_events())
        if closed or not pid_alive(int(ring.producer_pid)):
            break
        time.sleep(0.02)
    print(json.dumps({"rows": rows, "events": events}), flush=True)
    ring.close()
    return 0


# ------------------------------------------------------------------------------------------------
# child: the loop


class _LibcShim:
    """Stands in for rt_link.rt._libc: records when each clock_nanosleep returns against its target.

    The extra Python call happens before the spin, so the loop's lateness does not see it.
    """

    def __init__(self, real: Any, cap: int) -> None:
        self._real = real
        self.wake = np.zeros(cap, np.int64)
        self.i = 0
        self.clock_nanosleep = self._cns
        self._now = time.monotonic_ns

    def __getattr__(self, name: str) -> Any:
        return getattr(self._real, name)

    def _cns(self, clk: int, flags: int, ts: Any, rem: Any) -> int:
        r = self._real.clock_nanosleep(clk, flags, ts, rem)
        now = self._now()
        i = self.i
        if r == 0 and i < self.wake.shape[0]:
            self.wake[i] = now - (ts.tv_sec * 1_000_000_000 + ts.tv_nsec)
            self.i = i + 1
        return r


def _make_replay_port(frames: list[bytes], n: int) -> Any:
    from rt_link.base import CTRL_STOPPING, ControllerPort
    from rt_link.codec import CmdCodec, FrameChecker, Receiver, StateCodec

    class ReplayPort(ControllerPort):
        """A controller port that hands out pre-encoded state frames, one per poll, through the codec.

        Records the time of each poll and the torque of each command (bookkeeping, ~1 µs a tick).
        """

        def __init__(self) -> None:
            self.frames = frames
            self.k = 0
            self.rx = Receiver(StateCodec(n), FrameChecker(n, None))
            self.counters = self.rx.counters
            self.codec = CmdCodec(n)
            cap = len(frames) + 4
            self.t_poll = np.zeros(cap, np.int64)
            self.tau = np.zeros((cap, n))
            self._now = time.monotonic_ns

        def wait_state(self, out: Any, timeout_s: float) -> bool:
            c = self.rx.codec  # state 0 without consuming it: the loop's first tick steps state 0
            if c.check(self.frames[0]) is None:
                c.load(out)
                return True
            return False

        def poll_state(self, out: Any) -> bool:
            k = self.k
            self.t_poll[k] = self._now()
            if k >= len(self.frames):
                return False
            self.k = k + 1
            return self.rx.feed(self.frames[k], out)

        def send_cmd(self, cmd: Any) -> None:
            self.codec.encode(cmd)  # what a real port would put on the wire
            if not cmd.flags & CTRL_STOPPING:
                self.tau[self.k - 1] = cmd.tau

    return ReplayPort()


def _timed_clock_class(cap: int) -> type:
    """A RateClock that notes the end of each tick (the call to advance) and whether it overran."""
    from rt_link.rt import RateClock

    class TimedClock(RateClock):
        def __init__(self, *args: Any, **kw: Any) -> None:
            super().__init__(*args, **kw)
            self.t_end = np.zeros(cap, np.int64)
            self.over = np.zeros(cap, np.bool_)
            self.i = 0
            self._now = time.monotonic_ns
            TimedClock.last = self

        def advance(self) -> int:
            i = self.i
            self.t_end[i] = self._now()
            missed = super().advance()
            self.over[i] = missed > 0
            self.i = i + 1
            return missed

    return TimedClock


def _prepare(rate: float, duration: float) -> dict[str, Any]:
    """Build the run at `rate` and the state frames of its in-process simulation."""
    from rt_ctrl.config import load_config
    from rt_ctrl.sim import build, simulate
    from rt_link.base import StateMsg
    from rt_link.codec import StateCodec

    cfg = load_config(PRESET, [f"run.rate_hz={rate:g}"], KIND, duration, preset=True)
    run = build(cfg)
    res = simulate(run)
    rows = res.rows
    assert rows is not None
    n = cfg.n
    codec = StateCodec(n)
    st = StateMsg(n)
    frames: list[bytes] = []
    for k in range(len(rows)):
        st.q[:] = rows["q"][k]
        st.dq[:] = rows["dq"][k]
        st.seq, st.t, st.cmd_seq, st.flags, st.stamp_ns = k, float(rows["t"][k]), k - 1, 0, 0
        frames.append(bytes(codec.encode(st)))
    st.seq, st.t = len(rows), cfg.duration + 1.0  # past the end: the loop stops ("duration reached")
    frames.append(bytes(codec.encode(st)))
    return {"rate": rate, "duration": duration, "cfg": cfg, "run": run, "frames": frames,
            "tau_sim": np.array(rows["tau"]), "ticks": len(rows)}


def _one_run(p: dict[str, Any], ring: Any, shim: _LibcShim) -> dict[str, Any]:
    import rt_ctrl.node as node

    cfg, run, frames = p["cfg"], p["run"], p["frames"]
    r = cfg.section("rt")
    spin_ns, stall_periods = int(r["spin_us"] * 1e3), int(r["stall_periods"])
    port = _make_replay_port(frames, cfg.n)
    clock_cls = _timed_clock_class(len(frames) + 4)
    node.RateClock = clock_cls  # run_realtime makes its clock from this name
    shim.i = 0
    drop0 = int(ring.dropped)
    noise0 = host_noise()
    t0 = time.perf_counter()
    try:
        rep = node.run_realtime(run, port, ring, spin_ns=spin_ns, stall_periods=stall_periods, startup_timeout_s=5.0)
    finally:
        node.RateClock = clock_cls.__mro__[1]
    clock = clock_cls.last
    wall = time.perf_counter() - t0
    noise1 = host_noise()
    ticks = rep.ticks
    period_ns = int(round(1e9 / p["rate"]))
    stall_ns = stall_periods * period_ns
    lat = rep.lateness_ns
    m = min(ticks, clock.i)
    whole = clock.t_end[:m] - port.t_poll[:m]  # poll -> end of the tick (row in the ring, counters stored)
    over = clock.over[:m]
    stall_ticks = lat[:m] > stall_ns
    at_stall = int(np.count_nonzero(over & stall_ticks))
    # of the other overruns, those whose tick itself took over stall_periods periods (a pause mid-tick)
    mid_pause = int(np.count_nonzero(over & ~stall_ticks & (whole > stall_ns)))
    others = int(np.count_nonzero(over)) - at_stall
    n_cmp = min(ticks, p["ticks"])
    identical = bool(np.array_equal(port.tau[:n_cmp], p["tau_sim"][:n_cmp])) and n_cmp == p["ticks"]
    wake = shim.wake[: shim.i]
    return {
        "rate_hz": p["rate"], "duration_s": p["duration"], "ticks": ticks, "wall_s": wall,
        "exit": rep.fault or rep.exit_reason, "spin_us": r["spin_us"], "stall_periods": stall_periods,
        "lateness_us": pct_us(lat), "lateness_apart_from_stalls_us": pct_us(lat[:m][~stall_ticks]),
        "kernel_wake_us": pct_us(wake), "sleeps": int(wake.size),
        "compute_us": pct_us(rep.compute_ns), "whole_tick_us": pct_us(whole),
        "overruns": rep.overruns, "skipped": rep.skipped,
        "overruns_at_stalls": at_stall, "overruns_apart": others, "overruns_apart_mid_tick_pause": mid_pause,
        "overruns_apart_per_10k": 1e4 * others / max(ticks, 1),
        "overrun_fraction_apart": others / max(ticks, 1),
        "stalls": rep.stalls, "stall_max_ms": float(lat[stall_ticks].max()) / 1e6 if stall_ticks.any() else 0.0,
        "rows_dropped": int(ring.dropped) - drop0,
        "tau_identical_to_sim": identical, "steal_pct": steal_pct(noise0, noise1, cfg.section("rt")["cpu"]),
        "loadavg": noise1.get("loadavg"),
    }


def child_loop(spec: dict[str, Any]) -> int:
    import rt_link.rt as rtmod
    from rt_link.rt import restore_gc, setup_realtime
    from telemetry.ring import ShmRing

    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    runs = [_prepare(float(r), float(d)) for r, d in spec["runs"]]
    n = runs[0]["cfg"].n
    max_rate = max(p["rate"] for p in runs)
    # as rt-ctrl run sizes it when the reader drains it; room for a whole run when nobody does
    cap = max(4096, int(max_rate * 4)) if spec["drain"] == "reader" else max(p["ticks"] for p in runs) + 16
    ring = ShmRing.create(n, capacity=cap)
    reader = None
    if spec["drain"] == "reader":
        reader = subprocess.Popen([sys.executable, __file__, "--child", "reader", ring.name],
                                  stdout=subprocess.PIPE, text=True)
        assert reader.stdout is not None
        reader.stdout.readline()  # ready
    shim = _LibcShim(rtmod._libc, max(p["ticks"] for p in runs) + 16)
    rtmod._libc = shim  # type: ignore[assignment]
    setup = setup_realtime(priority=spec["priority"], cpu=spec["cpu"], lock_memory=True, freeze_gc=True)
    dma_fd = None
    if spec.get("dma_latency"):  # as cyclictest does: keep the CPUs out of deep idle states while it runs
        try:
            dma_fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
            os.write(dma_fd, (0).to_bytes(4, sys.byteorder))
            setup.applied.append("/dev/cpu_dma_latency = 0")
        except OSError as exc:
            setup.refused.append(f"/dev/cpu_dma_latency: {exc}")
    results = []
    try:
        for p in runs:
            if spec["drain"] == "none":  # start each run with an empty ring
                ring.read_available()
            results.append(_one_run(p, ring, shim))
    finally:
        restore_gc()
        rtmod._libc = shim._real
        ring.close()
        if dma_fd is not None:
            os.close(dma_fd)
    read = {}
    if reader is not None:
        try:
            line, _ = reader.communicate(timeout=10)
            read = json.loads(line.strip().splitlines()[-1]) if line.strip() else {}
        except (subprocess.TimeoutExpired, ValueError):
            reader.kill()
    doc = {"setup": {"applied": setup.applied, "refused": setup.refused}, "runs": results,
           "ring": {"capacity": cap, "drain": spec["drain"], "reader": read}}
    print(json.dumps(bench._plain(doc)), flush=True)
    return 0


def run_loop_child(spec: dict[str, Any], timeout: float) -> dict[str, Any]:
    p = subprocess.run([sys.executable, __file__, "--child", "loop", json.dumps(spec)], capture_output=True,
                       text=True, timeout=timeout)
    if p.returncode != 0 or not p.stdout.strip():
        raise RuntimeError(f"loop child failed (exit {p.returncode}): {p.stderr.strip()[-2000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------------------------
# cyclictest


def run_cyclictest(priority: int, cpu: int, rate: float, ticks: int, stall_periods: int) -> dict[str, Any]:
    """cyclictest with the loop's priority, CPU, interval and tick count; its histogram as percentiles."""
    exe = shutil.which("cyclictest")
    if exe is None:
        return {"skipped": "cyclictest not found (Debian: apt-get install rt-tests)"}
    interval_us = int(round(1e6 / rate))
    with tempfile.TemporaryDirectory(prefix="bench-loop-") as tmp:
        js, hf = Path(tmp) / "ct.json", Path(tmp) / "ct.hist"
        cmd = [exe, "-m", "-p", str(priority), "-a", str(cpu), "-t", "1", "-i", str(interval_us), "-l", str(ticks),
               "-q", "-h", str(HIST_MAX_US), f"--histfile={hf}", f"--json={js}"]
        noise0 = host_noise()
        try:
            p = subprocess.run(cmd, capture_output=True, text=True, timeout=ticks / rate + 60)
        except subprocess.TimeoutExpired:
            return {"skipped": "cyclictest did not finish in time", "cmd": " ".join(cmd)}
        noise1 = host_noise()
        if p.returncode != 0 or not js.exists():
            return {"skipped": f"cyclictest failed (exit {p.returncode}): {(p.stderr or p.stdout).strip()[-300:]}",
                    "cmd": " ".join(cmd)}
        doc = json.loads(js.read_text())
    th = doc["thread"]["0"]
    hist = {int(k): int(v) for k, v in th.get("histogram", {}).items()}
    cycles = int(th["cycles"])
    mx = int(th["max"])
    keys = np.array(sorted(hist), dtype=np.int64)
    counts = np.array([hist[k] for k in keys], dtype=np.int64)
    overflows = max(0, cycles - int(counts.sum()))
    # samples in µs; an overflow (> HIST_MAX_US) is taken at the max (an upper bound for its rank)
    samples = np.concatenate([np.repeat(keys, counts), np.full(overflows, mx, np.int64)]) * 1000
    stall_ns = stall_periods * interval_us * 1000
    return {
        "cmd": " ".join(cmd).replace(str(hf), "FILE").replace(str(js), "FILE.json"),
        "version": doc.get("rt_test_version:", doc.get("rt_test_version")), "cycles": cycles,
        "latency_us": pct_us(samples), "avg_us": float(th.get("avg", float("nan"))), "min_us": int(th["min"]),
        "histogram_overflows": overflows, "stalls": int(np.count_nonzero(samples > stall_ns)),
        "latency_apart_from_stalls_us": pct_us(samples[samples <= stall_ns]),
        "steal_pct": steal_pct(noise0, noise1, cpu), "loadavg": noise1.get("loadavg"),
        "note": "cyclictest holds /dev/cpu_dma_latency at 0 while it runs; the loop does not",
    }


# ------------------------------------------------------------------------------------------------
# report


def _pct_row(name: str, s: dict[str, float], extra: Any = "") -> list[Any]:
    return [name, s["p50"], s["p99"], s["p99.9"], s["max"], extra]


def report(doc: dict[str, Any]) -> str:
    m, main = doc["machine"], doc["loop"]
    ct = doc["cyclictest"]
    L = [f"bench_loop: rt_ctrl.node.run_realtime on RateClock (replay port, ShmRing tap, {doc['ring']['drain']} "
         f"drain) vs cyclictest",
         f"machine: {m['cpu']} x{m['cpus']}, Python {m['python']}, kernel {m['kernel']}; {m['time']}",
         f"loop child: {', '.join(doc['setup']['applied']) or 'no rt setup'}"
         + ("".join(f"; REFUSED {r}" for r in doc["setup"]["refused"]))]
    L.append(f"noise: load average {' '.join(main['loadavg'] or [])} after the loop run; steal time on CPU "
             f"{doc['cpu']}: {bench.fmt(main['steal_pct'], 1)} % (loop), "
             f"{bench.fmt(ct.get('steal_pct', float('nan')), 1)} % (cyclictest). Other work on the host moves "
             f"these figures.")
    for phase, seen in (("the loop runs", doc["other_rt_threads_during_loop"]),
                        ("cyclictest", ct.get("other_rt_threads"))):
        if seen is not None:
            L.append(f"other real-time threads on the host during {phase} (sampled once a second): "
                     + (", ".join(seen) if seen else "none seen"))
    L.append("")
    L.append(f"Wake-up at {main['rate_hz']:g} Hz, {main['duration_s']:g} s ({main['ticks']} ticks), "
             f"SCHED_FIFO {doc['priority']}, CPU {doc['cpu']}; µs; spin {main['spin_us']:g} µs")
    rows = [_pct_row("loop lateness (after the spin)", main["lateness_us"], main["stalls"]),
            _pct_row("loop kernel wake (clock_nanosleep)", main["kernel_wake_us"], "")]
    if "latency_us" in ct:
        c = ct["latency_us"]
        rows.append(_pct_row("cyclictest", c, ct["stalls"]))
        for name, s in (("ratio lateness / cyclictest", main["lateness_us"]),
                        ("ratio kernel wake / cyclictest", main["kernel_wake_us"])):
            rows.append([name] + [bench.ratio(s[k], c[k]) for k in ("p50", "p99", "p99.9", "max")] + [""])
    L.append(bench.table(["", "p50", "p99", "p99.9", "max", "stalls"], rows))
    if "latency_us" not in ct:
        L.append(f"cyclictest: skipped: {ct['skipped']}")
    else:
        L.append(f"cyclictest: {ct['cmd']}; {ct['cycles']} cycles, {ct['histogram_overflows']} over "
                 f"{HIST_MAX_US} µs; avg {ct['avg_us']:.1f} µs ({ct['note']})")
    L.append("")
    L.append("Tick, µs")
    L.append(bench.table(["", "p50", "p99", "p99.9", "max", ""],
                         [_pct_row("compute (node: wake -> command sent)", main["compute_us"]),
                          _pct_row("whole tick (poll -> end of tick)", main["whole_tick_us"])]))
    L.append(f"overruns: {main['overruns']} ({main['skipped']} deadlines skipped); {main['overruns_at_stalls']} at "
             f"host stalls, {main['overruns_apart']} apart = {main['overruns_apart_per_10k']:.2f} per 10,000 ticks"
             f" (of which {main['overruns_apart_mid_tick_pause']} ticks took > {main['stall_periods']} periods: "
             f"a pause mid-tick)")
    L.append(f"host stalls (lateness > {main['stall_periods']} periods): {main['stalls']}, worst "
             f"{main['stall_max_ms']:.1f} ms; lateness apart from stalls: p99.9 "
             f"{main['lateness_apart_from_stalls_us']['p99.9']:.2f}, max "
             f"{main['lateness_apart_from_stalls_us']['max']:.1f} µs")
    rd = doc["ring"]["reader"]
    L.append(f"telemetry ring: {main['rows_dropped']} rows dropped; reader process took {rd.get('rows', '-')} "
             f"rows in all runs; commands identical to the in-process sim: "
             f"{'yes' if main['tau_identical_to_sim'] else 'NO'}; exit: {main['exit']}")
    L.append("")
    L.append("Targets")
    for t in doc["targets"]:
        L.append(f"  {t['what']}: {bench.fmt(t['value'])} (limit {t['limit']:g}): {t['verdict']}")
    L.append("")
    sw = doc["sweep"]
    L.append(f"Highest sustainable rate ({sw['seconds']:g} s a rate; at most {100 * SUSTAIN_MAX_FRACTION:g} % "
             f"overruns, stalls apart)")
    srows = [[int(r["rate_hz"]), r["ticks"], r["overruns_apart"], 100 * r["overrun_fraction_apart"], r["stalls"],
              r["lateness_us"]["p99"], r["kernel_wake_us"]["p99"], r["whole_tick_us"]["p99"],
              bench.fmt(r["steal_pct"], 1), "ok" if r["ok"] else "no"] for r in sw["runs"]]
    L.append(bench.table(["rate Hz", "ticks", "overruns", "%", "stalls", "late p99 µs", "kernel p99 µs",
                          "tick p99 µs", "steal %", "sustained"], srows))
    hi = sw["highest_hz"]
    L.append(f"highest sustained: {f'{hi} Hz' if hi else 'none'} (aim {SUSTAIN_AIM_HZ} Hz: "
             f"{'PASS' if hi and hi >= SUSTAIN_AIM_HZ else 'FAIL'})"
             + (f"; not monotone: {', '.join(map(str, sw['failed_below']))} Hz failed below it (noise?); highest "
                f"with every lower rate sustained: {sw['highest_all_below_sustained_hz'] or 'none'}"
                if sw["failed_below"] else ""))
    return "\n".join(L)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    bench.add_common_args(ap)
    ap.set_defaults(cpu=1)
    ap.add_argument("--duration", type=float, help="seconds of the 1 kHz run (default 60; --quick 10)")
    ap.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority of the loop and cyclictest")
    ap.add_argument("--rates", help="rates of the sweep, Hz, comma-separated (default 1000,...,20000; --quick up "
                                    "to 10000)")
    ap.add_argument("--rate-seconds", type=float, help="seconds per sweep rate (default 5; --quick 0.5)")
    ap.add_argument("--drain", choices=["reader", "none"], default="reader",
                    help="who drains the telemetry ring: a reader process (default) or nobody")
    ap.add_argument("--no-cyclictest", action="store_true", help="skip the cyclictest column")
    ap.add_argument("--dma-latency", action="store_true",
                    help="hold /dev/cpu_dma_latency at 0 during the loop, as cyclictest does during its run")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        kind, arg = a.child
        return child_reader(arg) if kind == "reader" else child_loop(json.loads(arg))
    # --cpu here is the CPU of the loop and of cyclictest (this process stays unpinned)
    cpu = a.cpu if a.cpu < (os.cpu_count() or 1) else 0
    dur = a.duration or (10.0 if a.quick else 60.0)
    rsec = a.rate_seconds or (0.5 if a.quick else 5.0)
    rates = [float(r) for r in (a.rates or ",".join(map(str, QUICK_RATES if a.quick else DEFAULT_RATES))).split(",")
             if r.strip()]
    spec = {"runs": [(1000.0, dur)] + [(r, rsec) for r in rates], "priority": a.priority, "cpu": cpu,
            "drain": a.drain, "dma_latency": a.dma_latency}
    t0 = time.perf_counter()
    with RtWatch() as w_loop:
        child = run_loop_child(spec, timeout=dur + rsec * len(rates) + 300)
    main_run, sweep = child["runs"][0], child["runs"][1:]
    if a.no_cyclictest:
        ct: dict[str, Any] = {"skipped": "--no-cyclictest"}
    else:
        with RtWatch() as w_ct:
            ct = run_cyclictest(a.priority, cpu, 1000.0, main_run["ticks"], main_run["stall_periods"])
        ct["other_rt_threads"] = sorted(w_ct.seen)
    highest, failed_below = 0, []
    for r in sweep:
        r["ok"] = r["overrun_fraction_apart"] <= SUSTAIN_MAX_FRACTION and r["exit"] == "duration reached"
        if r["ok"]:
            highest = max(highest, int(r["rate_hz"]))
    failed_below = [int(r["rate_hz"]) for r in sweep if not r["ok"] and r["rate_hz"] < highest]
    contiguous = 0  # the highest rate with every lower rate of the sweep sustained too
    for r in sorted(sweep, key=lambda r: r["rate_hz"]):
        if not r["ok"]:
            break
        contiguous = int(r["rate_hz"])
    targets = [
        {"what": "lateness p99 µs", "value": main_run["lateness_us"]["p99"], "limit": TARGET_LATE_P99_US},
        {"what": "lateness p99.9 µs", "value": main_run["lateness_us"]["p99.9"], "limit": TARGET_LATE_P999_US},
        {"what": "overruns per 10,000 ticks (stalls apart)", "value": main_run["overruns_apart_per_10k"],
         "limit": TARGET_OVERRUNS_PER_10K},
        {"what": "whole-tick compute p99 µs", "value": main_run["whole_tick_us"]["p99"],
         "limit": TARGET_COMPUTE_P99_US},
    ]
    for t in targets:
        t["verdict"] = bench.verdict(t["value"], t["limit"])
    doc = {"bench": "loop", "machine": bench.machine(), "quick": a.quick, "cpu": cpu, "priority": a.priority,
           "preset": PRESET, "controller": KIND, "setup": child["setup"], "ring": child["ring"], "loop": main_run,
           "cyclictest": ct, "targets": targets, "other_rt_threads_during_loop": sorted(w_loop.seen),
           "ratios": ({k: bench.ratio(main_run["lateness_us"][k], ct["latency_us"][k])
                       for k in ("p50", "p99", "p99.9", "max")} if "latency_us" in ct else None),
           "sweep": {"seconds": rsec, "runs": sweep, "highest_hz": highest, "failed_below": failed_below,
                     "highest_all_below_sustained_hz": contiguous,
                     "aim_hz": SUSTAIN_AIM_HZ},
           "wall_s": time.perf_counter() - t0}
    bench.emit(doc, a.json, report(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
