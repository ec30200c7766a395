"""Benchmark of the telemetry path: the tap, the recorder, drops in real runs, and a power loss.

1. Tap cost per tick, in a Python loop as the real-time loop calls it: `tap_ring` (one
   fused numba call: reserve, write, commit) against the project's Python path
   (`ShmRing.try_reserve` + `tap_row` + `commit`) and a naive path (every field of the
   structured row assigned from Python; then the same plus per-tick `rr.log` of the
   scalars into a plain RecordingStream saving to a temp .rrd). Target: tap p50 <= 1 µs.
2. Recorder throughput: a ShmRing filled with rows at once, a recorder started on it
   (`start_recorder`), timed until the ring's tail reaches the head and until the
   recorder has closed its files and exited; MCAP alone, then MCAP + Rerun(save).
   Target: >= 50,000 MCAP messages/s.
3. Drops in real runs saving MCAP and Rerun at once: `rt-ctrl run --rerun save` at 1 kHz
   and at 5 kHz, with 1 s watchdogs (this VM's host pauses vCPUs for tens of ms); the
   MCAP's telemetry_drop event, and the rows in the .rrd. Target: 0 dropped.
4. SIGKILL. Power loss: every process of `rt-ctrl run --out M` (controller, plant,
   and the recorder, which runs in its own session) killed at once; the MCAP read back
   (truncated expected) and the plant time lost at its tail. Target: <= 0.25 s. Then
   the controller alone: the recorder must close the file itself (producer_lost,
   not truncated).

    python tools/bench_telemetry.py [--quick] [--json] [--cpu N]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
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

N = 2
TAP_TARGET_US = 1.0
MCAP_TARGET_RPS = 50_000.0
LOSS_TARGET_S = 0.25
RUN_ATTEMPTS = 3
WATCHDOGS = ["--set", "safety.state_timeout_ms=1000", "--set", "safety.command_timeout_ms=1000"]
CLI = [sys.executable, "-m", "rt_ctrl.cli", "run", "--quiet"]


# -- 1. the tap ------------------------------------------------------------------------------------------

def _inputs(n: int) -> dict[str, Any]:
    from rt_ctrl.law import Controller

    ctrl = Controller("nfppc-ed", n, k=2, lam=20, omega0=1, omega_tf=0.03, t_f=2, tau=0.2, t_s=2)
    rng = np.random.default_rng(1)
    ctrl.S[:] = rng.normal(size=ctrl.S.shape)
    return {"q": rng.normal(size=n), "dq": rng.normal(size=n), "q_d": rng.normal(size=n),
            "dq_d": rng.normal(size=n), "S": ctrl.S, "tau": rng.normal(size=n)}


def _naive_fields(ring: Any, t: float, tick: int, q: np.ndarray, dq: np.ndarray, q_d: np.ndarray,
                  dq_d: np.ndarray, S: np.ndarray, tau: np.ndarray, late: int, comp: int, age: int) -> None:
    from rt_ctrl.law import S_EPS, S_PSI, S_S, S_SHIFT, S_SING, S_W, S_XI

    r = ring.try_reserve()
    if r < 0:
        return
    row = ring.rows[r]
    row["t"] = t
    row["tick"] = tick
    row["q"] = q
    row["dq"] = dq
    row["q_ref"] = q_d
    row["dq_ref"] = dq_d
    row["s"] = S[S_S]
    row["omega"] = S[S_W]
    row["psi"] = S[S_PSI]
    row["xi"] = S[S_XI]
    row["eps"] = S[S_EPS]
    row["tau"] = tau
    row["singular"] = S[S_SING]
    row["shifting"] = S[S_SHIFT]
    row["lateness_ns"] = late
    row["compute_ns"] = comp
    row["state_age_ns"] = age
    ring.commit()


def tap_costs(quick: bool, tmp: Path) -> dict[str, Any]:
    import rerun as rr

    from rt_ctrl.law import S_EPS, S_PSI, S_S, S_W
    from rt_ctrl.tap import columns, tap_ring, tap_row
    from telemetry.ring import HEAD, TAIL, ShmRing

    calls = 20_000 if quick else 100_000
    rr_calls = 2_000 if quick else 10_000
    x = _inputs(N)
    q, dq, q_d, dq_d, S, tau = x["q"], x["dq"], x["q_d"], x["dq_d"], x["S"], x["tau"]
    cols = columns(N)
    ring = ShmRing.create(N, capacity=1024)
    hv = ring._hv  # the header's memoryview: the tail is freed outside the timed window
    H, F, I = ring.H, ring.F, ring.I
    try:
        def free() -> None:
            hv[TAIL] = hv[HEAD]

        def prep_fused(i: int) -> tuple:
            free()
            return (H, F, I, cols, i * 1e-3, i, q, dq, q_d, dq_d, S, tau, 1000, 20000, 300000)

        def py_path(rg: Any, cl: np.ndarray, t: float, tick: int, a: np.ndarray, b: np.ndarray, c: np.ndarray,
                    d: np.ndarray, s: np.ndarray, u: np.ndarray, late: int, comp: int, age: int) -> None:
            r = rg.try_reserve()
            if r >= 0:
                tap_row(rg.F, rg.I, r, cl, t, tick, a, b, c, d, s, u, late, comp, age)
                rg.commit()

        def prep_py(i: int) -> tuple:
            free()
            return (ring, cols, i * 1e-3, i, q, dq, q_d, dq_d, S, tau, 1000, 20000, 300000)

        def prep_naive(i: int) -> tuple:
            free()
            return (ring, i * 1e-3, i, q, dq, q_d, dq_d, S, tau, 1000, 20000, 300000)

        # The three paths must write the same row.
        got = []
        for fn, prep in ((tap_ring, prep_fused), (py_path, prep_py), (_naive_fields, prep_naive)):
            fn(*prep(7))
            got.append(ring.rows[(int(hv[HEAD]) - 1) % ring.capacity].tobytes())
        same = got[0] == got[1] == got[2]

        rec = rr.RecordingStream("bench-telemetry-naive")
        rec.save(str(tmp / "naive.rrd"))
        paths = ([f"/joint/{i}/{nm}" for i in range(N) for nm in ("s", "omega", "psi", "eps", "tau", "q", "q_ref")]
                 + ["/loop/lateness_us", "/loop/compute_us", "/loop/state_age_us"])

        def naive_rr(rg: Any, t: float, tick: int, a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray,
                     s: np.ndarray, u: np.ndarray, late: int, comp: int, age: int) -> None:
            _naive_fields(rg, t, tick, a, b, c, d, s, u, late, comp, age)
            rec.set_time("tick", sequence=tick)
            rec.set_time("sim_time", duration=t)
            for i in range(N):
                rec.log(paths[7 * i], rr.Scalars(s[S_S, i]))
                rec.log(paths[7 * i + 1], rr.Scalars(s[S_W, i]))
                rec.log(paths[7 * i + 2], rr.Scalars(s[S_PSI, i]))
                rec.log(paths[7 * i + 3], rr.Scalars(s[S_EPS, i]))
                rec.log(paths[7 * i + 4], rr.Scalars(u[i]))
                rec.log(paths[7 * i + 5], rr.Scalars(a[i]))
                rec.log(paths[7 * i + 6], rr.Scalars(c[i]))
            rec.log(paths[-3], rr.Scalars(late * 1e-3))
            rec.log(paths[-2], rr.Scalars(comp * 1e-3))
            rec.log(paths[-1], rr.Scalars(age * 1e-3))

        out: dict[str, Any] = {"rows_identical": same, "timer_overhead_ns": bench.timer_overhead_ns(),
                               "rr_log_calls_per_tick": len(paths)}
        out["fused_tap_ring"] = bench.lat_stats(bench.time_calls(tap_ring, prep_fused, calls))
        out["python_reserve_tap_row_commit"] = bench.lat_stats(bench.time_calls(py_path, prep_py, calls))
        out["naive_fields"] = bench.lat_stats(bench.time_calls(_naive_fields, prep_naive, calls))
        out["naive_fields_rr_log"] = bench.lat_stats(bench.time_calls(naive_rr, prep_naive, rr_calls, warmup=200))
        rec.flush()
        rec.disconnect()
        out["alloc_fused_tap_ring"] = bench.alloc_calls(tap_ring, prep_fused, 5000)
    finally:
        ring.close()
    return out


# -- 2. recorder throughput --------------------------------------------------------------------------------

def _synthetic_rows(count: int) -> np.ndarray:
    from telemetry.schema import empty_rows

    rows = empty_rows(count, N)
    k = np.arange(count)
    t = k * 1e-3
    rng = np.random.default_rng(2)
    rows["t"] = t
    rows["tick"] = k
    for name, f in (("q", 1.0), ("dq", 2.0), ("q_ref", 1.0), ("dq_ref", 2.0), ("s", 3.0), ("omega", 0.1),
                    ("psi", 0.2), ("xi", 0.5), ("eps", 0.7), ("tau", 1.5)):
        for j in range(N):
            rows[name][:, j] = np.sin(f * t + j) + 1e-4 * rng.normal(size=count)
    rows["lateness_ns"] = rng.integers(0, 50_000, count)
    rows["compute_ns"] = rng.integers(10_000, 40_000, count)
    rows["state_age_ns"] = rng.integers(200_000, 600_000, count)
    return rows


def recorder_throughput(quick: bool, tmp: Path) -> dict[str, Any]:
    from telemetry.recorder import start_recorder
    from telemetry.ring import HEAD, ShmRing
    from telemetry.sinks import SinkSpec

    count = 50_000 if quick else 200_000
    data = _synthetic_rows(count)
    out: dict[str, Any] = {"rows": count}
    for label, rerun in (("mcap", False), ("mcap_rerun", True)):
        ring = ShmRing.create(N, capacity=count)
        mcap = tmp / f"tp_{label}.mcap"
        rrd = tmp / f"tp_{label}.rrd"
        sinks = [SinkSpec("rerun", {"mode": "save", "path": str(rrd)})] if rerun else []
        try:
            h = start_recorder(ring.name, mcap, N, "", {"source": "bench_telemetry"}, sinks=sinks, stale_s=None)
            ring.rows[:] = data
            t0 = time.perf_counter()
            ring._hv[HEAD] = count  # every row committed at once
            while ring.tail < count:
                time.sleep(0.001)
            t_read = time.perf_counter() - t0
            ring.mark_closed()
            code = h.wait(120.0)
            t_done = time.perf_counter() - t0
            summ = h.summary or {}
        finally:
            ring.close()
        out[label] = {"read_all_s": t_read, "closed_s": t_done, "exit": code, "recorder_rows": summ.get("rows"),
                      "rows_per_s_read": count / t_read, "rows_per_s_closed": count / t_done,
                      "mcap_bytes": mcap.stat().st_size if mcap.exists() else 0,
                      "rrd_rows": rrd_rows(rrd) if rerun and rrd.exists() else None}
    return out


# -- 3. drops in real runs ---------------------------------------------------------------------------------

def rrd_rows(path: Path, entity: str = "/joint/0/s") -> int:
    from rerun.chunk import RrdReader

    return sum(c.num_rows for c in RrdReader(path).stream() if c.entity_path == entity and not c.is_static)


def _mcap_summary(path: Path) -> dict[str, Any]:
    from telemetry.mcap_read import read_log

    log = read_log(path)
    rows = log.rows
    drops = [e for e in log.events if e.kind == "telemetry_drop"]
    d: dict[str, Any] = {"rows": int(len(rows)), "truncated": bool(log.truncated),
                         "truncation_detail": log.truncation_detail, "drop_event": drops[-1].detail if drops else None,
                         "events": sorted({e.kind for e in log.events})}
    if len(rows):
        d.update(first_t=float(rows["t"][0]), last_t=float(rows["t"][-1]),
                 ticks_skipped=int(rows["tick"][-1] - rows["tick"][0] + 1 - len(rows)))
    dropped = None
    if drops:
        dropped = drops[-1].dropped_rows
    d["dropped_rows"] = dropped
    return d


def _one_run(tmp: Path, rate: int, dur: float) -> dict[str, Any]:
    mcap, rrd = tmp / f"run{rate}.mcap", tmp / f"run{rate}.rrd"
    for f in (mcap, rrd):
        f.unlink(missing_ok=True)
    cmd = CLI + ["--duration", str(dur), "--rerun", "save", "--rrd", str(rrd), "--out", str(mcap),
                 "--set", f"run.rate_hz={rate}", "--set", f"rt.phase_us={min(250.0, 0.25e6 / rate):g}"] + WATCHDOGS
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=dur + 120)
    d: dict[str, Any] = {"rate_hz": rate, "duration_s": dur, "exit": p.returncode,
                         "wall_s": time.perf_counter() - t0}
    faults = [ln.split("fault:", 1)[1].strip() for ln in p.stderr.splitlines() if ln.startswith("rt-ctrl: fault:")]
    d["fault"] = faults[-1] if faults else None
    sim = [ln for ln in p.stdout.splitlines() if ln.startswith("rt-ctrl run:")]
    d["summary_line"] = sim[-1] if sim else None
    if mcap.exists():
        d.update(_mcap_summary(mcap))
    else:
        d["stderr_tail"] = p.stderr[-400:]
    if rrd.exists():
        t1 = time.perf_counter()
        d["rrd_rows"] = rrd_rows(rrd)
        d["rrd_count_s"] = time.perf_counter() - t1
    return d


def real_runs(quick: bool, tmp: Path) -> list[dict[str, Any]]:
    plans = [(1000, 10.0 if quick else 60.0), (5000, 5.0 if quick else 30.0)]
    res = []
    for rate, dur in plans:
        faults: list[str] = []
        for attempt in range(1, RUN_ATTEMPTS + 1):  # a run that faults (see the docs) is retried
            d = _one_run(tmp, rate, dur)
            if not d.get("fault") or attempt == RUN_ATTEMPTS:
                break
            faults.append(d["fault"])
        d["faulted_attempts"] = faults
        res.append(d)
    return res


# -- 4. SIGKILL ----------------------------------------------------------------------------------------------

def _children(pid: int) -> list[int]:
    kids: list[int] = []
    with contextlib.suppress(OSError):
        for task in os.listdir(f"/proc/{pid}/task"):
            with contextlib.suppress(OSError):
                kids += [int(c) for c in Path(f"/proc/{pid}/task/{task}/children").read_text().split()]
    return kids


def _tree(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += _children(p)
    return out


def _find_ring(pid: int, before: set[str], deadline: float) -> Any:
    """Attach (read-only use) to the ring the controller pid created."""
    from telemetry.ring import ShmRing

    while time.perf_counter() < deadline:
        for name in sorted(set(os.listdir("/dev/shm")) - before):
            if not name.startswith("psm_"):
                continue
            with contextlib.suppress(Exception):
                ring = ShmRing.attach(name)
                if ring.producer_pid == pid:
                    return ring
                ring.close()
        time.sleep(0.02)
    return None


def _last_t(ring: Any) -> float:
    h = int(ring.head)
    return float(ring.rows["t"][(h - 1) % ring.capacity]) if h > 0 else float("nan")


def _mapped(names: set[str]) -> set[str]:
    """Which of these /dev/shm names a live process still maps."""
    seen: set[str] = set()
    for pid in filter(str.isdigit, os.listdir("/proc")):
        with contextlib.suppress(OSError):
            maps = Path(f"/proc/{pid}/maps").read_text()
            seen |= {n for n in names if f"/dev/shm/{n}" in maps}
    return seen


def _clean_shm(before: set[str]) -> list[str]:
    """Unlink the segments that appeared during a killed run and that nobody maps any more (SIGKILL leaks them)."""
    new = {n for n in set(os.listdir("/dev/shm")) - before if n.startswith("psm_") or n.endswith(".zenoh")}
    gone = sorted(new - _mapped(new))
    for n in gone:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(f"/dev/shm/{n}")
    return gone


def kill_run(tmp: Path, whole: bool, after_s: float) -> dict[str, Any]:
    mcap = tmp / ("kill_all.mcap" if whole else "kill_ctrl.mcap")
    before = set(os.listdir("/dev/shm"))
    cmd = CLI + ["--duration", "60", "--out", str(mcap)] + WATCHDOGS
    t_start = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    d: dict[str, Any] = {"kill": "every process (power loss)" if whole else "controller only"}
    ring = _find_ring(p.pid, before, t_start + 60)
    ring_name = ring.name if ring is not None else None
    try:
        if ring is None:
            raise RuntimeError("no ring found")
        while ring.head == 0 and p.poll() is None:
            time.sleep(0.0005)
        w_first = time.perf_counter()
        t_first = float(ring.rows["t"][0])
        while time.perf_counter() - w_first < after_s and p.poll() is None:
            time.sleep(0.01)
        pids = _tree(p.pid) if whole else [p.pid]
        t_ring = _last_t(ring)
        w_kill = time.perf_counter()
        if whole:
            for pid in pids[1:]:  # the recorder is in its own session: the group alone would spare it
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
        else:
            os.kill(p.pid, signal.SIGKILL)
        d.update(processes_killed=len(pids), kill_wall_since_start_s=w_kill - t_start,
                 kill_wall_since_first_row_s=w_kill - w_first, first_row_t=t_first,
                 t_at_kill_est=t_first + (w_kill - w_first), t_at_kill_ring=t_ring)
    finally:
        p.wait(30)
        if not whole:  # let the recorder finish by itself, then end what is left (the plant)
            t_end = time.perf_counter() + 15
            while time.perf_counter() < t_end and any(os.path.exists(f"/proc/{q}") for q in _tree(p.pid)[1:]):
                time.sleep(0.05)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(p.pid, signal.SIGKILL)
        if ring is not None:
            ring.close()
    if not whole:
        # the recorder (own session) may still be finishing; wait for the file's end
        t_end = time.perf_counter() + 15
        while time.perf_counter() < t_end:
            with contextlib.suppress(Exception):
                if not _mcap_summary(mcap)["truncated"]:
                    break
            time.sleep(0.1)
    time.sleep(0.5)
    d["leaked_shm_unlinked"] = _clean_shm(before)
    d["ring"] = ring_name
    d.update(_mcap_summary(mcap))
    if "last_t" in d and "t_at_kill_est" in d:
        d["lost_s_est"] = d["t_at_kill_est"] - d["last_t"]
        d["lost_s_ring"] = d["t_at_kill_ring"] - d["last_t"]
    return d


# -- report --------------------------------------------------------------------------------------------------

def report(doc: dict[str, Any]) -> str:
    f = bench.fmt
    tap = doc["tap"]
    lines = [f"Telemetry benchmark ({'quick' if doc['quick'] else 'full'}); n = {N} joints", "",
             f"1. Tap cost per tick (ns; timer overhead {tap['timer_overhead_ns']:.0f} ns included); "
             f"rows identical: {tap['rows_identical']}"]
    base = tap["python_reserve_tap_row_commit"]["p50_us"]
    rows = []
    for key, label in (("fused_tap_ring", "tap_ring (fused numba)"),
                       ("python_reserve_tap_row_commit", "try_reserve + tap_row + commit"),
                       ("naive_fields", "naive: fields from Python"),
                       ("naive_fields_rr_log", f"naive + rr.log x{tap['rr_log_calls_per_tick']}/tick")):
        s = tap[key]
        rows.append([label, round(s["p50_us"] * 1e3), round(s["p99_us"] * 1e3), round(s["max_us"] * 1e3),
                     s["calls"], f"{bench.ratio(s['p50_us'], base):.1f}x"])
    lines.append(bench.table(["path", "p50", "p99", "max", "calls", "p50 / python path"], rows))
    fu = tap["fused_tap_ring"]
    lines.append(f"tap_ring bytes/call: net {f(tap['alloc_fused_tap_ring']['net_bytes'], 0)}, "
                 f"peak {f(tap['alloc_fused_tap_ring']['peak_p50_bytes'], 0)}")
    nf = bench.ratio(tap["naive_fields"]["p50_us"], fu["p50_us"])
    nr = bench.ratio(tap["naive_fields_rr_log"]["p50_us"], fu["p50_us"])
    lines.append(f"naive/project (fused) p50: fields {f(nf, 1)}x, with rr.log {f(nr, 0)}x")
    lines.append(f"tap p50 <= {TAP_TARGET_US:g} us: {bench.verdict(fu['p50_us'], TAP_TARGET_US)} "
                 f"({f(fu['p50_us'])} us); python path {bench.verdict(base, TAP_TARGET_US)} ({f(base)} us)")
    tp = doc["throughput"]
    lines += ["", f"2. Recorder throughput, {tp['rows']} rows in the ring at once"]
    rows = [[k, round(v["rows_per_s_read"]), round(v["rows_per_s_closed"]), v["read_all_s"], v["closed_s"],
             v["recorder_rows"], v["exit"]] for k, v in ((k, tp[k]) for k in ("mcap", "mcap_rerun"))]
    lines.append(bench.table(["sinks", "rows/s to last read", "rows/s to closed", "read s", "closed s",
                              "rows", "exit"], rows))
    for k in ("mcap", "mcap_rerun"):
        lines.append(f"{k}: >= {MCAP_TARGET_RPS:,.0f} msg/s (to closed, conservative): "
                     f"{bench.verdict(-tp[k]['rows_per_s_closed'], -MCAP_TARGET_RPS)}")
    if tp["mcap_rerun"]["rrd_rows"] is not None:
        lines.append(f"rows in the .rrd (mcap_rerun): {tp['mcap_rerun']['rrd_rows']} of {tp['rows']}")
    lines += ["", "3. Real runs, MCAP + Rerun(save), 1 s watchdogs"]
    rows = []
    for r in doc["runs"]:
        rows.append([r["rate_hz"], r["duration_s"], len(r["faulted_attempts"]) + 1, r.get("first_t", float("nan")),
                     r.get("last_t", float("nan")), r.get("rows", 0),
                     r.get("rrd_rows", -1), r.get("ticks_skipped", -1), str(r.get("dropped_rows")), r["exit"],
                     r["wall_s"]])
    lines.append(bench.table(["Hz", "dur s", "attempt", "first row t", "last row t", "mcap rows", "rrd rows",
                              "ticks skipped", "dropped", "exit", "wall s"], rows))
    for r in doc["runs"]:
        ok = r.get("dropped_rows") == 0 and r.get("rrd_rows") == r.get("rows")
        lines.append(f"{r['rate_hz']} Hz: 0 dropped (and rrd rows = mcap rows): {'PASS' if ok else 'FAIL'} "
                     f"({r.get('drop_event')})")
        for i, flt in enumerate(r["faulted_attempts"], 1):
            lines.append(f"  attempt {i} faulted: {flt}")
        if r.get("fault"):
            lines.append(f"  the counted run faulted too (exit {r['exit']}): the check covers only its rows")
    if not doc["runs"]:
        return "\n".join(lines + ["", "3-4. skipped (--skip-runs)"])
    lines += ["", "4. SIGKILL"]
    for k in doc["kill"]:
        lines.append(f"{k['kill']}: killed {k.get('processes_killed')} processes "
                     f"{f(k.get('kill_wall_since_start_s', float('nan')))} s after start "
                     f"({f(k.get('kill_wall_since_first_row_s', float('nan')))} s after the first row); "
                     f"rows {k.get('rows')}, truncated {k.get('truncated')}, events {k.get('events')}; "
                     f"leaked shm unlinked: {len(k.get('leaked_shm_unlinked', []))}")
        lines.append(f"  t at kill: {f(k.get('t_at_kill_est', float('nan')), 3)} (wall estimate), "
                     f"{f(k.get('t_at_kill_ring', float('nan')), 3)} (ring head); last row t "
                     f"{f(k.get('last_t', float('nan')), 3)}; lost {f(k.get('lost_s_est', float('nan')), 3)} s "
                     f"(estimate), {f(k.get('lost_s_ring', float('nan')), 3)} s (ring)")
    pk, ck = doc["kill"]
    for key, how in (("lost_s_est", "wall-clock estimate"), ("lost_s_ring", "the ring's last row")):
        lost = pk.get(key, float("inf"))
        lines.append(f"power loss: truncated=True and lost <= {LOSS_TARGET_S:g} s ({how}): "
                     f"{'PASS' if pk.get('truncated') and lost <= LOSS_TARGET_S else 'FAIL'} ({f(lost, 3)} s)")
    ok = ck.get("truncated") is False and "producer_lost" in ck.get("events", [])
    lines.append(f"controller killed: producer_lost and truncated=False: {'PASS' if ok else 'FAIL'}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    bench.add_common_args(ap)
    ap.add_argument("--skip-runs", action="store_true", help="only parts 1 and 2 (no rt-ctrl runs)")
    a = ap.parse_args(argv)
    bench.setup(a)
    with tempfile.TemporaryDirectory(prefix="bench_telemetry_") as d:
        tmp = Path(d)
        doc: dict[str, Any] = {"machine": bench.machine(), "quick": a.quick, "n_joints": N,
                               "targets": {"tap_p50_us": TAP_TARGET_US, "mcap_rows_per_s": MCAP_TARGET_RPS,
                                           "dropped_rows": 0, "tail_loss_s": LOSS_TARGET_S}}
        doc["tap"] = tap_costs(a.quick, tmp)
        doc["throughput"] = recorder_throughput(a.quick, tmp)
        doc["runs"], doc["kill"] = [], []
        if not a.skip_runs:
            doc["runs"] = real_runs(a.quick, tmp)
            after = 2.0 if a.quick else 5.0
            doc["kill"] = [kill_run(tmp, True, after), kill_run(tmp, False, after)]
    bench.emit(doc, a.json, report(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
