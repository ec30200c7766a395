"""`rt-ctrl audit`: check a run from its MCAP log alone (docs/audit.md).

    audit(path) -> dict            the report (JSON-safe: no NaN or inf; joints are 0-based)
    main(argv) -> int              the command line: FILE [--json] [--report DIR]
    run(path, json_out, report_dir) -> int   the same without argv parsing (for rt_ctrl.cli)

Exit codes: 0 held, 1 violations or faults found, 2 not auditable: missing, not a regular file,
empty, garbage, foreign, nothing recoverable (one line on stderr), or damaged (a chunk or record
lost, or the data-section CRC fails: the whole report is printed, with the verdict "damaged", and
one line on stderr). The rules that decide between 0 and 1 are VIOLATION_RULES below; everything
else in the report is informational.

matplotlib is optional (the `plots` extra) and imported only to draw the --report figures.
Without it, --report still audits, prints the report and writes audit.md without figures,
then says so in one line on stderr and exits 2 (docs/audit.md, "Without matplotlib").
Joints are numbered from 0 in the text report, audit.md and the figures, as in the JSON.
"""

from __future__ import annotations

import argparse
import bisect
import json
import math
import os
import re
import sys
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from telemetry import metrics
from telemetry.mcap_read import LogError, RunLog, read_log

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

EXIT_HELD, EXIT_VIOLATED, EXIT_UNREADABLE = 0, 1, 2

# Event kinds that are faults of the run (each one is a violation). `divergence` is the safety
# watchdog's: the control diverged.
FAULT_KINDS = ("fault", "plant_nonfinite", "producer_lost", "producer_stale", "divergence")

# -- why an envelope violation happened (docs/audit.md, "Loop or control") ------------------
# A violation interval is the loop's when a loop problem shows within the K periods before its
# first tick, or on that tick: a host stall, a missed deadline, skipped ticks, a stale state, or a
# loop event. K = 5 from the s-loop's response time: per joint, ds/dt = (M^-1)_ii (tau - ...), and
# the law's local gain g makes s contract by g·dt·(M^-1)_ii per tick: 0.26-0.47 beyond the
# NF-PPC-ED knee at the auto gain (2612 at 1 kHz), 0.23-0.4 for the TPPC barrier at omega_tf
# (k/omega^2), for the paper's arm ((M^-1)_ii = 0.10-0.18). That is a time constant of 2-4 periods, and a
# command is held one more period by the plant. A loop fault therefore shows in s within those
# 5 periods, and after them the control has had a whole time constant to correct what the fault left.
LOOP_WINDOW_PERIODS = 5
# A state older than this many periods above the run's median state age is stale (one missing
# state, 1 period, is ordinary jitter on a bus; two in a row are not). The median is the
# baseline because the plant's stamp is on another clock over a bus between hosts.
STALE_STATE_PERIODS = 1.5
# A wake-up later than this many periods is a missed deadline (the clock then skips ticks).
LATE_PERIODS = 1.0
# rt.stall_periods when the config does not say (rt_link.rt.RateClock counts a stall above it).
STALL_PERIODS_DEFAULT = 5
# Events that are loop problems, and fault/watchdog events whose detail says the state stopped.
LOOP_EVENT_KINDS = ("overrun", "stall", "host_stall", "stale_state", "producer_stale")
_STATE_FAULT = re.compile(r"state timeout|no new state|stale state", re.IGNORECASE)
_STATE_FAULT_KINDS = ("fault", "watchdog", "watchdog_trip")

# The checks that make the verdict "violated" (exit 1). Keep in step with docs/audit.md.
VIOLATION_RULES = {
    "envelope": "a tick with |s_i| >= omega_i (or s, omega not finite) on any joint: the paper's goal (17)",
    "xi": "a tick with |xi_i| = |theta_i|/omega_i >= 1, or a singularity (row flag or event): the transform's domain",
    "torque": "a tick with a non-finite torque command",
    "fault": f"an event of kind {', '.join(FAULT_KINDS)}",
    "tracking": "max |e_i| over t >= t_f,i above omega_tf,i / lambda_i (only for joints whose t_f is inside the log)",
    "overruns": "a loop overrun (deadline missed, ticks skipped), from loop_summary or overrun events",
}

# Lists longer than this are cut in the JSON report (the totals are kept beside them).
LIST_LIMIT = 1000
# Rows beyond this are thinned for the plots (violation and singular ticks are always kept).
PLOT_ROWS = 200_000

_SHORT_BUS = {"acc": "accepted", "gaps": "seq_gaps"}
# The rejection kinds of a `bus_counters` / `plant_bus_counters` detail (rt_link.base.REJECT_KINDS
# and `foreign`); any other key but accepted and seq_gaps is counted as a rejection too.
BUS_REJECT_KINDS = ("short", "corrupt", "version", "joints", "auth", "nonfinite", "implausible", "stale", "repeated",
                    "out_of_order", "seq_jump", "foreign")
# The events that carry the counters: the controller's port, and the plant's own.
BUS_EVENTS = {"controller": "bus_counters", "plant": "plant_bus_counters"}


class AuditError(Exception):
    """A readable MCAP log that cannot be audited (message is one line)."""


# ---------------------------------------------------------------------------
# The report


def audit(path: str | os.PathLike) -> dict[str, Any]:
    """Read and check one log; raises LogError or AuditError (one line) if it cannot be audited."""
    return _audit(path)[0]


def _audit(path: str | os.PathLike) -> tuple[dict[str, Any], RunLog]:
    log = read_log(path)  # refuses directories, FIFOs, devices and sockets before reading
    return audit_log(log), log


def audit_log(log: RunLog) -> dict[str, Any]:
    """The report of an already-read log."""
    rows, events = log.rows, log.events
    n = int(log.n_joints) if log.n_joints else (rows["q"].shape[1] if len(rows) else 0)
    faults = [_ev(e) for e in events if e["kind"] in FAULT_KINDS]
    if len(rows) == 0 and not faults:
        what = ("nothing recoverable" + (" before the cut" if log.truncated else "") if log.truncated or log.damaged
                else "the log has no telemetry rows")
        why = "; ".join(x for x in (log.truncation_detail, log.damage_detail) if x)
        raise AuditError(f"{log.path}: no telemetry rows to audit ({what}{'; ' + why if why else ''})")
    info = log.info
    params, notes = _params(log.config_toml, n)
    dt = _dt(rows, params)
    problems: list[str] = []
    warnings: list[str] = []

    rep: dict[str, Any] = {
        "file": log.path,
        "verdict": "",
        "exit_code": 0,
        "ticks": int(len(rows)),
        "duration_s": float(rows["t"][-1] - rows["t"][0] + dt) if len(rows) else 0.0,
        "truncated": bool(log.truncated),
        "damaged": bool(log.damaged),
        "recovery": {
            "detail": log.truncation_detail,
            "rows_recovered": int(len(rows)),
            "events_recovered": int(len(events)),
            "bytes_recovered": int(log.bytes_read - log.bytes_lost),
            "bytes_lost": int(log.bytes_lost),
            "file_size": int(log.file_size),
            "damaged": bool(log.damaged),
            "damage_detail": log.damage_detail,
            "chunks_lost": int(log.chunks_lost),
            "rows_lost": log.rows_lost,
            "rows_expected": log.rows_expected,
            "damage": [d.as_dict() for d in log.damage[:LIST_LIMIT]],
            "damage_total": len(log.damage),
            "integrity": dict(log.integrity),
        },
        "run": {
            "mode": info.get("mode", ""),
            "controller": info.get("controller", "") or (params or {}).get("kind", ""),
            "source": info.get("source", ""),
            "bus": info.get("bus", ""),
            "version": info.get("version", ""),
            "n_joints": n,
            "rate_hz": 1.0 / dt if dt > 0 else None,
            "t_first": float(rows["t"][0]) if len(rows) else None,
            "t_last": float(rows["t"][-1]) if len(rows) else None,
        },
    }
    if log.truncated:
        warnings.append(f"log truncated ({log.truncation_detail}): recovered {len(rows)} rows and {len(events)} "
                        f"events from the first {log.bytes_read} of {log.file_size} bytes; the checks cover "
                        "what was recovered")
    _damage_warnings(log, warnings)
    rep["expected_duration_s"], rep["short_by_s"] = _short(log, rep["duration_s"], dt, faults, warnings)
    if log.extra_topics:
        warnings.append("other topics in the log (ignored): "
                        + ", ".join(f"{k} ({v})" for k, v in sorted(log.extra_topics.items())))

    # -- ticks present ---------------------------------------------------------------
    if len(rows):
        ticks = rows["tick"]
        expected = int(ticks[-1] - ticks[0] + 1)
        rep["tick_first"], rep["tick_last"] = int(ticks[0]), int(ticks[-1])
        rep["tick_gaps"] = max(0, expected - len(rows))
    else:
        rep["tick_first"] = rep["tick_last"] = None
        rep["tick_gaps"] = 0

    # -- envelope and the transform ----------------------------------------------------
    rep["envelope"] = env = _envelope(rows, n, problems, events, dt, _stall_periods(log.config_toml))
    sing, sing_total = _singularities(rows, events, dt)
    rep["singularities"] = sing
    rep["singularity_count"] = sing_total
    if sing_total:
        first = sing[0]
        problems.append(f"singularity: |xi| >= 1, {sing_total} onset(s), first at t = {first['t']:.4f} s on "
                        f"joint {first['joint']}")
    elif env["xi_held"] is False:
        problems.append("xi: |xi| >= 1 on joint(s) "
                        + ", ".join(str(i) for i, r in enumerate(env["max_ratio"]) if r is None or r >= 1.0))
    nonfinite_tau = [int((~np.isfinite(rows["tau"][:, i])).sum()) for i in range(n)] if len(rows) else [0] * n
    rep["torque"] = {
        "max_abs": [_f(np.nanmax(np.abs(rows["tau"][:, i]))) if len(rows) and np.isfinite(rows["tau"][:, i]).any()
                    else None for i in range(n)],
        "nonfinite_ticks": nonfinite_tau,
    }
    for i, k in enumerate(nonfinite_tau):
        if k:
            problems.append(f"torque: {k} tick(s) with a non-finite command on joint {i}")

    rep["shift_windows"], rep["shift_windows_source"] = _shift_windows(rows, events)
    rep["tracking"] = _tracking(rows, params, n, problems, notes)
    rep["loop"] = _loop(rows, events, info, problems, warnings)
    rep["bus"] = _bus(events, info, warnings, notes)
    rep["telemetry"] = _telemetry(log, events, rep, warnings)

    rep["faults"] = faults
    for f in faults:
        problems.append(f"{f['kind']} at t = {f['t']:.4f} s: {f['detail']}" if f["detail"]
                        else f"{f['kind']} at t = {f['t']:.4f} s")
    counts: dict[str, int] = {}
    for e in events:
        counts[e["kind"]] = counts.get(e["kind"], 0) + 1
    rep["event_counts"] = dict(sorted(counts.items()))

    rep["problems"] = problems
    rep["warnings"] = warnings
    rep["notes"] = notes
    rep["recovered_verdict"] = "violated" if problems else "held"
    rep["recovered_verdict_detail"] = _verdict_detail(env, problems)
    if log.damaged:  # the checks ran on what was recovered, but the file is not what was written
        rep["verdict"], rep["exit_code"] = "damaged", EXIT_UNREADABLE
        rep["verdict_detail"] = log.damage_detail
    else:
        rep["verdict"] = rep["recovered_verdict"]
        rep["exit_code"] = EXIT_VIOLATED if problems else EXIT_HELD
        rep["verdict_detail"] = rep["recovered_verdict_detail"]
    return _clean(rep)


def _damage_warnings(log: RunLog, warnings: list[str]) -> None:
    """One warning per damage found (data section and summary), then what was lost with it."""
    for d in log.damage[:LIST_LIMIT]:
        if d.section == "summary":
            warnings.append(f"summary: {d.detail} (the checks do not use it)")
            continue
        span = (f" (t = {_g(d.t_start, '{:.3f}')}–{_g(d.t_end, '{:.3f}') if d.t_end is not None else 'end'} s)"
                if d.t_start is not None else "")
        lost = ""
        if d.chunks_lost:
            rows = "an unknown number of rows" if d.rows_lost is None else _n(d.rows_lost, "row")
            lost = f"; lost: {_n(d.chunks_lost, 'chunk')}, {rows}"
            if d.events_lost:
                lost += f", {_n(d.events_lost, 'event')} (a fault among them is not seen)"
        warnings.append(f"damaged ({d.kind}){span}: {d.detail}{lost}{'; ' + d.note if d.note else ''}")


def _config_duration(text: str) -> float | None:
    """run.duration from the log's config, if it is a positive finite number."""
    try:
        run = tomllib.loads(text).get("run", {}) if text.strip() else {}
    except tomllib.TOMLDecodeError:
        return None
    v = run.get("duration") if isinstance(run, dict) else None
    if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0:
        return float(v)
    return None


def _short(log: RunLog, span: float, dt: float, faults: list[dict[str, Any]],
           warnings: list[str]) -> tuple[float | None, float | None]:
    """(run.duration, how much shorter the log's span is); a warning when it is short by a tick or more."""
    want = _config_duration(log.config_toml)
    if want is None:
        return None, None
    short = max(0.0, want - span)
    if short < max(dt, 1e-9) / 2:
        return want, 0.0
    if log.truncated:
        why = "the file is cut"
    elif log.damaged:
        why = "damaged chunks were lost"
    elif faults:
        why = f"the run stopped at a {faults[0]['kind']} event"
    else:
        why = "the run ended early or its recorder stopped"
    warnings.append(f"log shorter than the run: its rows span {span:.3f} s of run.duration = {want:g} s, "
                    f"{short:.3f} s ({100 * short / want:.1f} %) short ({why})")
    return want, short


def _verdict_detail(env: dict[str, Any], problems: list[str]) -> str:
    """What the verdict line says after VIOLATED: whose the envelope violations are, then the rest."""
    if not problems:
        return ""
    c, lp = env.get("control_violations", 0), env.get("loop_violations", 0)
    others = sum(1 for p in problems if not p.startswith("envelope:"))
    parts = []
    if c:
        parts.append(f"control: {_n(c, 'interval')}"
                     + (f"; loop: {_n(lp, 'interval')} after {env['loop_causes']}" if lp else ""))
    elif lp:
        parts.append(f"loop only: {_n(lp, 'interval')} after {env['loop_causes']}")
    else:
        parts.append("envelope held")
    if others:
        parts.append(f"{_n(others, 'other problem')}")
    return "; ".join(parts)


def _n(k: int, what: str) -> str:
    return f"{k} {what}{'' if k == 1 else 's'}"


def _ev(e: dict[str, Any]) -> dict[str, Any]:
    return {"t": float(e["t"]), "tick": int(e["tick"]), "kind": e["kind"], "joint": int(e["joint"]),
            "detail": e["detail"]}


def _f(x: Any) -> float | None:
    """A finite float, or None (JSON has no NaN or inf)."""
    v = float(x)
    return v if math.isfinite(v) else None


def _clean(obj: Any) -> Any:
    """Recursively make a report JSON-safe: numpy scalars to Python, NaN/inf to None."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return _f(obj)
    return obj


# -- config ----------------------------------------------------------------------------


def _per_joint(v: Any, n: int) -> list[float] | None:
    vals = v if isinstance(v, list) else [v]
    if len(vals) == 1:
        vals = vals * n
    if len(vals) != n or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in vals):
        return None
    return [float(x) for x in vals]


def _params(text: str, n: int) -> tuple[dict[str, Any] | None, list[str]]:
    """omega_tf, lambda, t_f per joint (and rate_hz, kind) from the log's `config` record."""
    if not text.strip():
        return None, ["no config record in the log: tracking after t_f not checked"]
    try:
        tree = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        return None, [f"config record is not valid TOML ({str(exc).splitlines()[0]}): tracking not checked"]
    c = tree.get("controller", {}) if isinstance(tree.get("controller"), dict) else {}
    out: dict[str, Any] = {"kind": str(c.get("kind", ""))}
    for key in ("omega_tf", "lambda", "t_f"):
        vals = _per_joint(c.get(key), n) if key in c else None
        if vals is None:
            return None, [f"config has no usable controller.{key}: tracking after t_f not checked"]
        out[key] = vals
    run = tree.get("run", {}) if isinstance(tree.get("run"), dict) else {}
    rate = run.get("rate_hz")
    out["rate_hz"] = float(rate) if isinstance(rate, (int, float)) and not isinstance(rate, bool) and rate > 0 else None
    out["duration"] = run.get("duration")
    return out, []


def _dt(rows: np.ndarray, params: dict[str, Any] | None) -> float:
    if params and params.get("rate_hz"):
        return 1.0 / params["rate_hz"]
    if len(rows) > 1:
        d = np.diff(rows["t"])
        d = d[np.isfinite(d) & (d > 0)]
        if d.size:
            return float(np.median(d))
    return 0.0


# -- checks ------------------------------------------------------------------------------


def _stall_periods(text: str) -> int:
    """rt.stall_periods from the log's config (the loop's own stall threshold), else the default."""
    try:
        v = tomllib.loads(text).get("rt", {}).get("stall_periods") if text.strip() else None
    except (tomllib.TOMLDecodeError, AttributeError):
        v = None
    return int(v) if isinstance(v, int) and not isinstance(v, bool) and v > 0 else STALL_PERIODS_DEFAULT


def _onset_rows(rows: np.ndarray) -> list[int]:
    """Row index of each violation interval's first tick, in metrics.envelope's order (joint, then time)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        bad = ~(np.abs(rows["s"]) / rows["omega"] < 1.0)
    out: list[int] = []
    for i in range(bad.shape[1]):
        f = bad[:, i]
        out += np.flatnonzero(f & ~np.concatenate(([False], f[:-1]))).tolist()
    return out


_REASONS = {"stall": "host stalls", "late": "missed deadlines", "skipped": "skipped ticks",
            "stale": "stale states", "overrun": "overruns", "producer_stale": "a stalled controller",
            "state_timeout": "a state timeout"}


def _attribute(rows: np.ndarray, events: list[dict], violations: list[dict[str, Any]], dt: float,
               stall_periods: int) -> None:
    """Set `tick_start`, `cause` ("loop" or "control") and `loop_evidence` on each violation interval.

    The window is the LOOP_WINDOW_PERIODS ticks before the interval's first tick and that tick.
    Untimed rows (all timing columns zero: lock-step, in-process, or a log without them) give no
    timing evidence; tick gaps and loop events still count."""
    ticks = rows["tick"].astype(np.int64)
    timed = any(bool(np.any(rows[c] != 0)) for c in ("lateness_ns", "compute_ns", "state_age_ns")) and dt > 0
    period_ns = dt * 1e9
    gaps = np.zeros(len(rows), np.int64)
    if len(rows) > 1:
        gaps[1:] = np.maximum(np.diff(ticks) - 1, 0)
    age = rows["state_age_ns"].astype(np.float64)
    late = rows["lateness_ns"].astype(np.float64)
    stale_above = float(np.median(age)) + STALE_STATE_PERIODS * period_ns if timed else math.inf
    loop_evs = sorted((int(e["tick"]), e["kind"]) for e in events if e["kind"] in LOOP_EVENT_KINDS
                      or (e["kind"] in _STATE_FAULT_KINDS and _STATE_FAULT.search(e["detail"] or "")))
    ev_ticks = [k for k, _ in loop_evs]
    monotonic = bool(np.all(np.diff(ticks) > 0)) if len(ticks) > 1 else True
    for v, a in zip(violations, _onset_rows(rows)):
        hi = int(ticks[a])
        lo = hi - LOOP_WINDOW_PERIODS
        if monotonic:
            w = np.arange(int(np.searchsorted(ticks, lo, "left")), a + 1)
        else:
            w = np.flatnonzero((ticks >= lo) & (ticks <= hi))
        skipped = int(gaps[w].sum())
        kinds = [kind for k, kind in loop_evs[bisect.bisect_left(ev_ticks, lo):] if k <= hi]
        reasons = []
        ev: dict[str, Any] = {"window_ticks": [lo, hi], "skipped_ticks": skipped}
        if timed:
            mx_age, mx_late = float(age[w].max()), float(late[w].max())
            stall = bool(mx_late > stall_periods * period_ns)
            stale = int((age[w] > stale_above).sum())
            ev.update(max_state_age_us=mx_age / 1e3, stale_ticks=stale, max_lateness_us=mx_late / 1e3, stall=stall)
            reasons += ["stall"] * stall + ["late"] * (not stall and mx_late > LATE_PERIODS * period_ns)
            reasons += ["stale"] * bool(stale)
        else:
            ev.update(max_state_age_us=None, stale_ticks=0, max_lateness_us=None, stall=False)
        reasons += ["skipped"] * bool(skipped)
        ev["events"] = sorted(set(kinds))
        reasons += [k for k in ("overrun", "producer_stale") if k in kinds]
        reasons += ["state_timeout"] * any(k in _STATE_FAULT_KINDS for k in kinds)
        if ("stall" in kinds or "host_stall" in kinds) and "stall" not in reasons:
            ev["stall"] = True
            reasons.insert(0, "stall")
        if "stale_state" in kinds and "stale" not in reasons:
            reasons.append("stale")
        ev["reasons"] = [_REASONS[r] for r in dict.fromkeys(reasons)]
        v["tick_start"] = hi
        v["cause"] = "loop" if reasons else "control"
        v["loop_evidence"] = ev


def _envelope(rows: np.ndarray, n: int, problems: list[str], events: list[dict] | None = None, dt: float = 0.0,
              stall_periods: int = STALL_PERIODS_DEFAULT) -> dict[str, Any]:
    if len(rows) == 0:
        return {"held": None, "xi_held": None, "max_ratio": [None] * n, "max_ratio_s": [None] * n,
                "violation_ticks": [0] * n, "violations": [], "violations_total": 0,
                "control_violations": 0, "loop_violations": 0, "held_by_control": None, "loop_causes": "",
                "loop_window_periods": LOOP_WINDOW_PERIODS}
    env = metrics.envelope(rows)
    _attribute(rows, events or [], env["violations"], dt, stall_periods)
    n_loop = sum(1 for v in env["violations"] if v["cause"] == "loop")
    causes = [r for v in env["violations"] if v["cause"] == "loop" for r in v["loop_evidence"]["reasons"]]
    xi = np.abs(rows["xi"])
    xi_bad = ~(xi < 1.0)
    out = {
        "held": env["held"],  # |s| < omega on every tick and joint
        "xi_held": not bool(xi_bad.any()),  # |xi| < 1 on every tick and joint
        "max_ratio": env["max_ratio"],  # max |theta|/omega = max |xi|, per joint
        "max_ratio_s": env["max_ratio_s"],  # max |s|/omega, per joint
        "violation_ticks": env["violation_ticks"],  # ticks with |s| >= omega, per joint
        "xi_violation_ticks": [int(xi_bad[:, i].sum()) for i in range(n)],
        "violations": env["violations"][:LIST_LIMIT],
        "violations_total": len(env["violations"]),
        "control_violations": len(env["violations"]) - n_loop,  # intervals the control let happen
        "loop_violations": n_loop,  # intervals that followed a loop problem
        "held_by_control": n_loop == len(env["violations"]),  # no control-caused interval
        "loop_causes": ", ".join(sorted(set(causes), key=causes.index)),
        "loop_window_periods": LOOP_WINDOW_PERIODS,
    }
    if not env["held"]:
        for i in range(n):
            iv = [v for v in env["violations"] if v["joint"] == i]
            if iv:
                worst = max((v["max_ratio"] for v in iv), default=float("inf"))
                k_loop = sum(1 for v in iv if v["cause"] == "loop")
                whose = (f"control: {len(iv) - k_loop}" + (f", after loop faults: {k_loop}" if k_loop else "")
                         if len(iv) > k_loop else "all after loop faults")
                problems.append(f"envelope: |s| >= omega on joint {i} for {env['violation_ticks'][i]} tick(s) in "
                                f"{len(iv)} interval(s) ({whose}), first at t = {iv[0]['t_start']:.4f} s, "
                                f"max |s|/omega = {_g(worst)}")
    return out


def _singularities(rows: np.ndarray, events: list[dict], dt: float) -> tuple[list[dict[str, Any]], int]:
    """Onsets from the rows' singular flag, plus `singularity` events at times the rows do not cover."""
    out = metrics.singularities(rows) if len(rows) else []
    for d in out:
        d["source"] = "rows"
    t = rows["t"] if len(rows) else np.zeros(0)
    tol = 1.5 * dt if dt > 0 else 1e-9
    for e in events:
        if e["kind"] != "singularity":
            continue
        k = int(np.searchsorted(t, e["t"]))
        near = any(0 <= j < len(t) and abs(t[j] - e["t"]) <= tol for j in (k - 1, k))
        if not near:
            out.append({"t": float(e["t"]), "joint": int(e["joint"]), "source": "event"})
    out.sort(key=lambda d: (d["t"], d["joint"]))
    return out[:LIST_LIMIT], len(out)


_WINDOW = re.compile(r"window=(\d+)")


def _shift_windows(rows: np.ndarray, events: list[dict]) -> tuple[list[dict[str, Any]], str]:
    """Windows from shift_start/shift_end events when the log has any (rows cannot separate
    back-to-back windows), else from the rows' `shifting` flag. t_end None: still open at the end."""
    evs = [e for e in events if e["kind"] in ("shift_start", "shift_end")]
    if not evs:
        if len(rows) == 0:
            return [], "none"
        wins = metrics.shift_windows(rows)
        last = rows["shifting"][-1]
        for w in wins:
            w["open"] = bool(last[w["joint"]] != 0 and w["t_end"] == float(rows["t"][-1]))
            if w["open"]:
                w["t_end"] = None
        return wins[:LIST_LIMIT], "rows"
    out: list[dict[str, Any]] = []
    open_: dict[int, dict[str, Any]] = {}
    for e in evs:
        j = int(e["joint"])
        if e["kind"] == "shift_start":
            if j in open_:  # a start without an end: the end event was lost
                out.append(open_.pop(j))
            m = _WINDOW.search(e["detail"])
            open_[j] = {"joint": j, "t_start": float(e["t"]), "t_end": None, "open": True,
                        "window": int(m.group(1)) if m else None}
        else:
            w = open_.pop(j, None) or {"joint": j, "t_start": None, "t_end": None, "window": None}
            w["t_end"] = float(e["t"])
            w["open"] = False
            out.append(w)
    out.extend(open_.values())
    out.sort(key=lambda d: (d["t_start"] if d["t_start"] is not None else -1.0, d["joint"]))
    return out[:LIST_LIMIT], "events"


def _tracking(rows: np.ndarray, params: dict[str, Any] | None, n: int, problems: list[str],
              notes: list[str]) -> dict[str, Any]:
    if params is None or len(rows) == 0:
        return {"checked": False, "max_abs_e_after_tf": [None] * n, "rms_e_after_tf": [None] * n,
                "bound": [None] * n, "t_f": [None] * n, "within_bound": [None] * n}
    tfs = params["t_f"]
    trk = metrics.tracking(rows, tfs)
    bound = [w / lam for w, lam in zip(params["omega_tf"], params["lambda"])]
    within: list[bool | None] = []
    for i in range(n):
        mx = trk["max_abs_e_after_tf"][i]
        if not math.isfinite(mx) and not (rows["t"] >= tfs[i]).any():
            within.append(None)
            notes.append(f"joint {i}: the log ends before t_f = {tfs[i]:g} s: tracking not checked")
        elif math.isfinite(mx) and mx <= bound[i] * (1 + 1e-9):
            within.append(True)
        else:
            within.append(False)
            problems.append(f"tracking: max |e| after t_f = {tfs[i]:g} s is {_g(mx)} rad on joint {i}, above "
                            f"the bound omega_tf/lambda = {_g(bound[i])} rad")
    return {"checked": any(w is not None for w in within), "max_abs_e_after_tf": trk["max_abs_e_after_tf"],
            "rms_e_after_tf": trk["rms_e_after_tf"], "bound": bound, "t_f": tfs, "within_bound": within}


def _kv(detail: str) -> dict[str, int]:
    out = {}
    for tok in detail.split():
        k, sep, v = tok.partition("=")
        if sep:
            try:
                out[k] = int(v)
            except ValueError:
                continue
    return out


def _pct(ns: np.ndarray) -> dict[str, float | None]:
    if ns.size == 0:
        return {"p50": None, "p99": None, "p999": None, "max": None}
    us = ns.astype(np.float64) / 1e3
    p = np.percentile(us, [50, 99, 99.9])
    return {"p50": float(p[0]), "p99": float(p[1]), "p999": float(p[2]), "max": float(us.max())}


_SKIPPED = re.compile(r"(\d+) skipped so far")


def _loop(rows: np.ndarray, events: list[dict], info: dict[str, str], problems: list[str],
          warnings: list[str]) -> dict[str, Any]:
    cols = ("lateness_ns", "compute_ns", "state_age_ns")
    measured = bool(len(rows)) and any(bool(np.any(rows[c] != 0)) for c in cols)
    none = np.zeros(0, np.int64)  # not timed (lock-step or in-process): the zeros in the rows mean nothing
    out: dict[str, Any] = {
        "measured": measured,
        "lateness_us": _pct(rows["lateness_ns"] if measured else none),
        "compute_us": _pct(rows["compute_ns"] if measured else none),
        "state_age_us": _pct(rows["state_age_ns"] if measured else none),
    }
    summ = [e for e in events if e["kind"] == "loop_summary"]
    overrun_evs = [e for e in events if e["kind"] == "overrun"]
    if summ:
        kv = _kv(summ[-1]["detail"])
        out.update(source="loop_summary", overruns=kv.get("overruns", len(overrun_evs)), skipped=kv.get("skipped"),
                   stalls=kv.get("stalls"), no_new_state=kv.get("no_new_state"), loop_ticks=kv.get("ticks"))
    else:
        skipped = None
        for e in overrun_evs:
            m = _SKIPPED.search(e["detail"])
            if m:
                skipped = int(m.group(1))
        out.update(source="overrun events" if overrun_evs else "none", overruns=len(overrun_evs), skipped=skipped,
                   stalls=None, no_new_state=None, loop_ticks=None)
        if measured or info.get("mode") == "run":
            warnings.append("no loop_summary event (run cut short?): overruns counted from overrun events")
    out["overrun_events"] = len(overrun_evs)
    if out["overruns"]:
        sk = f", {out['skipped']} tick(s) skipped" if out["skipped"] is not None else ""
        first = f", first at t = {overrun_evs[0]['t']:.4f} s" if overrun_evs else ""
        problems.append(f"loop: {out['overruns']} overrun(s){sk}{first}")
    if out["stalls"]:
        warnings.append(f"loop: {out['stalls']} host stall(s) (wake-ups later than rt.stall_periods periods)")
    if out["no_new_state"]:
        warnings.append(f"loop: {out['no_new_state']} tick(s) ran without a new joint state")
    return out


def _counters(detail: str) -> dict[str, Any]:
    """Counters from a `k=v ...` detail (rt_ctrl.node.counters_detail): totals and every rejection by kind."""
    counters = {_SHORT_BUS.get(k, k): v for k, v in _kv(detail).items()}
    by_kind = {k: counters.get(k, 0) for k in BUS_REJECT_KINDS}
    by_kind.update({k: v for k, v in counters.items() if k not in by_kind and k not in ("accepted", "seq_gaps")})
    return {"present": True, "seq_gaps": counters.get("seq_gaps", 0), "crc_errors": counters.get("corrupt", 0),
            "accepted": counters.get("accepted"), "rejected": sum(by_kind.values()), "rejected_by_kind": by_kind,
            "counters": counters}


def _no_counters() -> dict[str, Any]:
    return {"present": False, "seq_gaps": None, "crc_errors": None, "accepted": None, "rejected": None,
            "rejected_by_kind": {}, "counters": {}}


def _bus(events: list[dict], info: dict[str, str], warnings: list[str], notes: list[str]) -> dict[str, Any]:
    """The controller's bus counters (the `bus_counters` event) and, under `plant`, the plant's own."""
    last = {who: next((e for e in reversed(events) if e["kind"] == kind), None) for who, kind in BUS_EVENTS.items()}
    out: dict[str, Any] = {"kind": info.get("bus", "") or ("" if last["controller"] else "in-process")}
    out.update(_counters(last["controller"]["detail"]) if last["controller"] else _no_counters())
    out["plant"] = _counters(last["plant"]["detail"]) if last["plant"] else _no_counters()
    if not last["controller"] and info.get("bus"):
        warnings.append(f"bus {info['bus']}: no bus_counters event in the log (run cut short?)")
    if info.get("bus") and not last["plant"]:
        notes.append(f"bus {info['bus']}: no plant_bus_counters event: the plant's own rejections are not in the log")
    for who, label in (("controller", "bus"), ("plant", "plant bus")):
        c = out if who == "controller" else out["plant"]
        bad = {k: v for k, v in c["counters"].items() if k != "accepted" and v}
        if bad:
            warnings.append(f"{label}: " + ", ".join(f"{k}={v}" for k, v in bad.items())
                            + " (dropped and counted, never applied)")
    return out


def _telemetry(log: RunLog, events: list[dict], rep: dict[str, Any], warnings: list[str]) -> dict[str, Any]:
    meta = log.metadata.get("telemetry", {})
    drop_evs = [e for e in events if e["kind"] == "telemetry_drop"]
    kv = _kv(drop_evs[-1]["detail"]) if drop_evs else {}

    def num(key: str) -> int | None:
        if key in meta:
            try:
                return int(meta[key])
            except ValueError:
                pass
        return kv.get(key)

    out = {"recorder": bool(meta or drop_evs), "dropped_rows": num("dropped_rows"),
           "dropped_events": num("dropped_events"), "end": meta.get("end", "")}
    if out["dropped_rows"] or out["dropped_events"]:
        warnings.append(f"telemetry: {out['dropped_rows'] or 0} row(s) and {out['dropped_events'] or 0} event(s) "
                        "dropped by a full ring; the checks cover the recorded ticks only")
    unexplained = rep["tick_gaps"] - (out["dropped_rows"] or 0) - (rep["loop"]["skipped"] or 0)
    if rep["tick_gaps"] and unexplained > 0:
        warnings.append(f"telemetry: {rep['tick_gaps']} tick number(s) missing between the first and last row")
    if out["end"] and out["end"] not in ("closed", ""):
        warnings.append(f"telemetry: the recorder ended with '{out['end']}'")
    return out


# ---------------------------------------------------------------------------
# Text report


def _g(v: Any, fmt: str = "{:.5g}") -> str:
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)


def _joints(vals: list[Any], fmt: str = "{:.5g}") -> str:
    return "  ".join(f"{_g(v, fmt):>10}" for v in vals)


def _us(p: dict[str, Any]) -> str:
    return (f"p50 {_g(p['p50'], '{:.1f}')}, p99 {_g(p['p99'], '{:.1f}')}, p99.9 {_g(p['p999'], '{:.1f}')}, "
            f"max {_g(p['max'], '{:.1f}')} µs")


def _span(a: float | None, b: float | None) -> str:
    return f"{_g(a, '{:.3f}') if a is not None else '?'}–{_g(b, '{:.3f}') if b is not None else 'end'} s"


def _verdict_line(rep: dict[str, Any]) -> str:
    """`VIOLATED (control: 2 intervals) (exit 1)`, `VIOLATED (loop only: 3 intervals after host stalls) (exit 1)`."""
    d = rep.get("verdict_detail") or ""
    return f"{rep['verdict'].upper()}{f' ({d})' if d else ''} (exit {rep['exit_code']})"


def _lost_only_after_loop(rep: dict[str, Any]) -> bool:
    env = rep["envelope"]
    return bool(env.get("loop_violations")) and env.get("held_by_control") is True


def _cause(v: dict[str, Any]) -> str:
    if v.get("cause") != "loop":
        return "control"
    ev = v["loop_evidence"]
    bits = [", ".join(ev["reasons"])]
    if ev.get("skipped_ticks"):
        bits.append(f"{ev['skipped_ticks']} tick(s) skipped")
    if ev.get("max_state_age_us") is not None:
        bits.append(f"state age max {ev['max_state_age_us']:.0f} µs")
    if ev.get("max_lateness_us") is not None:
        bits.append(f"lateness max {ev['max_lateness_us']:.0f} µs")
    return f"loop ({'; '.join(bits)})"


def format_report(rep: dict[str, Any], limit: int = 6) -> str:
    """The human report (short, sections, units; joints numbered from 0, as in the JSON and /events)."""
    r, n = rep["run"], rep["run"]["n_joints"]
    rec = rep["recovery"]
    L: list[str] = []
    desc = ", ".join(x for x in (r["mode"] or "?", f"controller {r['controller'] or '?'}",
                                 f"preset {r['source']}" if r["source"] else "",
                                 f"bus {r['bus']}" if r["bus"] else "") if x)
    rate = f"{r['rate_hz']:g} Hz" if r["rate_hz"] else "rate unknown"
    L.append(f"rt-ctrl audit: {rep['file']}")
    L.append(f"  run         {desc}; {n} joints, {rate}")
    L.append(f"  log         {rep['ticks']} ticks, {rep['duration_s']:.3f} s"
             + (f" (t = {r['t_first']:.3f}–{r['t_last']:.3f} s)" if r["t_first"] not in (None, 0.0) else "")
             + f"; {rec['file_size']} bytes"
             + (f"; TRUNCATED ({rec['detail']}): recovered {rec['rows_recovered']} rows, "
                f"{rec['events_recovered']} events, the first {rec['bytes_recovered']} bytes" if rep["truncated"] else
                ("; DAMAGED" if rep.get("damaged") else "; complete")))
    if rep.get("expected_duration_s") is not None and rep.get("short_by_s"):
        L.append(f"  short       {rep['short_by_s']:.3f} s shorter than run.duration = "
                 f"{rep['expected_duration_s']:g} s")
    integ = rec.get("integrity", {})
    if integ:
        L.append(f"  integrity   data section CRC {integ.get('data_section_crc', '?')}; summary CRC "
                 f"{integ.get('summary_crc', '?')}; chunks: {integ.get('chunks_verified', 0)} verified"
                 + (f", {integ['chunks_unverified']} without a CRC" if integ.get("chunks_unverified") else "")
                 + (f", {integ['chunks_lost']} lost" if integ.get("chunks_lost") else ""))
    if rec.get("damaged"):
        lost = rec["rows_lost"]
        L.append(f"  damage      {rec['damage_detail']}" + (f"; {lost} rows lost in all" if lost else ""))
    L.append(f"  VERDICT     {_verdict_line(rep)}")
    if rep["verdict"] == "damaged":
        d = rep.get("recovered_verdict_detail") or ""
        L.append(f"              on what was recovered: {rep['recovered_verdict'].upper()}{f' ({d})' if d else ''}")
    if _lost_only_after_loop(rep):
        L.append("              the envelope was held by the control; lost only after loop faults")
    L.append("")
    env = rep["envelope"]
    hdr = "  ".join(f"{'joint ' + str(i):>10}" for i in range(n))
    L.append(f"envelope                          {hdr}")
    L.append(f"  |s| < omega   {'held' if env['held'] else 'VIOLATED':<10}max |s|/omega   "
             f"{_joints(env['max_ratio_s'], '{:.5f}')}")
    L.append(f"  |xi| < 1      {'held' if env['xi_held'] else 'VIOLATED':<10}max |xi|        "
             f"{_joints(env['max_ratio'], '{:.5f}')}")
    if env["violations_total"]:
        L.append(f"  violations: {env['violations_total']} interval(s), "
                 f"{' + '.join(str(k) for k in env['violation_ticks'])} tick(s)")
        L.append(f"    cause: control {env['control_violations']}, loop {env['loop_violations']} (loop: a loop "
                 f"problem within {env['loop_window_periods']} periods before the start)")
        for v in env["violations"][:limit]:
            L.append(f"    joint {v['joint']}  {_span(v['t_start'], v['t_end'])}  max |s|/omega "
                     f"{_g(v['max_ratio'], '{:.5f}')}  {_cause(v)}")
        if env["violations_total"] > limit:
            L.append(f"    ... {env['violations_total'] - limit} more (--json lists them)")
    sing = rep["singularities"]
    L.append(f"singularities   {rep['singularity_count'] or 'none'}")
    for s in sing[:limit]:
        src = "  (from an event; no row there)" if s.get("source") == "event" else ""
        L.append(f"    t = {s['t']:.4f} s  joint {s['joint']}{src}")
    if rep["singularity_count"] > limit:
        L.append(f"    ... {rep['singularity_count'] - limit} more")
    wins = rep["shift_windows"]
    L.append(f"shift windows   {len(wins) or 'none'}" + (f" (from {rep['shift_windows_source']})" if wins else ""))
    for w in wins[:limit]:
        L.append(f"    joint {w['joint']}  {_span(w['t_start'], w['t_end'])}")
    if len(wins) > limit:
        L.append(f"    ... {len(wins) - limit} more")
    trk = rep["tracking"]
    if trk["checked"]:
        L.append(f"tracking after t_f                {hdr}")
        L.append(f"  t_f [s]                         {_joints(trk['t_f'], '{:g}')}")
        L.append(f"  max |e| [rad]                   {_joints(trk['max_abs_e_after_tf'])}")
        L.append(f"  bound omega_tf/lambda [rad]     {_joints(trk['bound'])}")
        verdicts = ["ok" if w else ("n/a" if w is None else "EXCEEDED") for w in trk["within_bound"]]
        L.append(f"                                  {'  '.join(f'{v:>10}' for v in verdicts)}")
    else:
        L.append("tracking after t_f   not checked")
    tq = rep["torque"]
    L.append(f"max |tau| [N·m]                   {_joints(tq['max_abs'], '{:.4g}')}")
    lp = rep["loop"]
    L.append("loop" + ("" if lp["measured"] else "            not timed (lock-step or in-process simulation)"))
    if lp["measured"]:
        L.append(f"  wake-up lateness  {_us(lp['lateness_us'])}")
        L.append(f"  compute           {_us(lp['compute_us'])}")
        L.append(f"  state age         {_us(lp['state_age_us'])}")
    extra = ", ".join(f"{k.replace('_', ' ')} {lp[k]}" for k in ("skipped", "stalls", "no_new_state")
                      if lp[k] is not None)
    L.append(f"  overruns          {lp['overruns']}" + (f" ({extra})" if extra else "")
             + (f"  [from {lp['source']}]" if lp["source"] != "none" else ""))
    b = rep["bus"]
    if b["present"]:
        L.append(f"bus {b['kind'] or ''}".rstrip() + f"  accepted {b['accepted']}, seq gaps {b['seq_gaps']}, "
                 f"crc errors {b['crc_errors']}, rejected {b['rejected']}")
        others = {k: v for k, v in b["rejected_by_kind"].items() if k != "corrupt" and v}
        if others:
            L.append("  rejected: " + ", ".join(f"{k} {v}" for k, v in others.items()))
    else:
        L.append(f"bus             no counters ({b['kind']})")
    pb = b.get("plant", {})
    if pb.get("present"):
        others = {k: v for k, v in pb["rejected_by_kind"].items() if v}
        L.append(f"  plant       accepted {pb['accepted']}, seq gaps {pb['seq_gaps']}, crc errors {pb['crc_errors']}, "
                 f"rejected {pb['rejected']}" + (f" ({', '.join(f'{k} {v}' for k, v in others.items())})"
                                                 if others else ""))
    t = rep["telemetry"]
    L.append("telemetry       " + (f"dropped rows {t['dropped_rows']}, dropped events {t['dropped_events']}"
                                   if t["recorder"] else "written directly (no ring, nothing dropped)"))
    L.append(f"faults          {len(rep['faults']) or 'none'}")
    for f in rep["faults"][:limit]:
        L.append(f"    t = {f['t']:.4f} s  {f['kind']}: {f['detail']}")
    L.append("")
    if rep["problems"]:
        L.append("problems (each one makes the verdict VIOLATED):")
        L += [f"  - {p}" for p in rep["problems"]]
    else:
        L.append("problems: none")
    if rep["warnings"]:
        L.append("warnings (informational):")
        L += [f"  - {w}" for w in rep["warnings"]]
    if rep["notes"]:
        L.append("notes:")
        L += [f"  - {x}" for x in rep["notes"]]
    return "\n".join(L) + "\n"


# ---------------------------------------------------------------------------
# Report directory: audit.md and PNGs


def _plot_rows(rows: np.ndarray, limit: int = PLOT_ROWS) -> tuple[np.ndarray, bool]:
    """Rows for plotting: all of them, or a stride sample plus every bad tick when there are too many."""
    if len(rows) <= limit:
        return rows, False
    keep = np.zeros(len(rows), bool)
    keep[:: max(1, len(rows) // limit)] = True
    with np.errstate(invalid="ignore", divide="ignore"):
        keep |= ~(np.abs(rows["s"]) / rows["omega"] < 1.0).all(axis=1)
    keep |= (rows["singular"] != 0).any(axis=1)
    keep[-1] = True
    return rows[keep], True


def _series(label: str, rows: np.ndarray, events: list[dict[str, Any]]) -> Any:
    """A plots.Series whose red marker is only put at a singularity: plots marks the first `fault`
    event too, and a watchdog fault is not one (_mark_other_faults marks the other faults, orange)."""
    from telemetry import plots

    class _Series(plots.Series):
        @property
        def fault(self) -> tuple[float, str] | None:
            sing = metrics.singularities(self.rows) if len(self.rows) else []
            t_ev = [float(e["t"]) for e in self.events if e["kind"] == "fault" and "singular" in e["detail"]]
            ts = [d["t"] for d in sing[:1]] + t_ev[:1]
            return (min(ts), "singularity") if ts else None

    return _Series(label, rows, events)


def _mark_other_faults(ax: Any, s: Any) -> None:
    from telemetry import plots

    for e in s.events:
        if e["kind"] in FAULT_KINDS and not (e["kind"] == "fault" and "singular" in e["detail"]):
            ax.axvline(e["t"], color="#ff7f0e", lw=0.9, ls="--")
            ax.annotate(f"{e['kind']}\nt = {e['t']:.3f} s", (e["t"], 0.03), xycoords=("data", "axes fraction"),
                        xytext=(-3, 0), textcoords="offset points", fontsize=8, color="#ff7f0e", va="bottom",
                        ha="right", annotation_clip=True, bbox=plots.LABEL_BOX)
            break  # the first one: the run stops there


def _draw_envelope_marked(ax: Any, s: Any, j: int) -> None:
    """plots.draw_envelope, with the ticks where |s_j| >= ω_j shaded red and non-singular faults marked."""
    from telemetry import plots

    plots.draw_envelope(ax, s, j)
    r = s.rows
    with np.errstate(invalid="ignore", divide="ignore"):
        bad = ~(np.abs(r["s"][:, j]) / r["omega"][:, j] < 1.0)
    if bad.any():
        ax.fill_between(r["t"], 0, 1, where=bad, color="r", alpha=0.2, lw=0, step="mid",
                        transform=ax.get_xaxis_transform(), label="|s| ≥ ω")
    _mark_other_faults(ax, s)


def _draw_torque_marked(ax: Any, s: Any, j: int) -> None:
    from telemetry import plots

    plots.draw_torque(ax, s, j)
    _mark_other_faults(ax, s)


# Who needs matplotlib, for the one-line error when it is missing.
FIGURES_NEED = "the audit report's figures"


def write_report(rep: dict[str, Any], log: RunLog, out_dir: str | os.PathLike, figures: bool = True) -> list[Path]:
    """Write out_dir/audit.md with envelope.png, torque.png and lateness.png; returns the paths.

    figures=False writes audit.md alone, saying that the figures need the `plots` extra. With
    figures=True and no matplotlib, plots.PlotsUnavailableError is raised before anything is written."""
    from telemetry import plots

    d = Path(out_dir)
    if figures:
        plots.require(FIGURES_NEED)
    d.mkdir(parents=True, exist_ok=True)
    n = rep["run"]["n_joints"]
    rows, thinned = _plot_rows(log.rows)
    label = rep["run"]["controller"] or "run"
    name = Path(rep["file"]).name
    paths = []
    if figures:
        series = [_series(label, rows, log.events)]
        if len(rows) and n:
            paths.append(plots.grid(series, n, f"{name}: s inside ±ω, ψ", "s [rad/s]",
                                    _draw_envelope_marked, d / "envelope.png"))
            paths.append(plots.grid(series, n, f"{name}: torque commands", "τ [N·m]", _draw_torque_marked,
                                    d / "torque.png"))
        if rep["loop"]["measured"]:
            paths.append(plots.lateness_histogram(log.rows, d / "lateness.png"))
        else:
            paths.append(plots.note_figure("wake-up lateness: not timed\n(lock-step or in-process simulation)",
                                           d / "lateness.png"))
    md = [f"# Audit of `{name}`", "",
          f"**Verdict: {rep['verdict'].upper()}**"
          + (f" ({rep['verdict_detail']})" if rep.get("verdict_detail") else "") + f" (exit {rep['exit_code']})", ""]
    if _lost_only_after_loop(rep):
        md += ["The envelope was held by the control; it was lost only after loop faults "
               "(`envelope.held_by_control: true`).", ""]
    if rep["problems"]:
        md += ["## Problems (each makes the verdict violated)", ""] + [f"- {p}" for p in rep["problems"]] + [""]
    if rep["warnings"]:
        md += ["## Warnings (informational)", ""] + [f"- {w}" for w in rep["warnings"]] + [""]
    md += ["## Report", "", "```text", format_report(rep).rstrip(), "```", ""]
    md += ["## Figures", ""]
    if not figures:
        md += [f"Not drawn: {FIGURES_NEED} need matplotlib, which is not installed here "
               f"(`{plots.INSTALL_HINT}`, then run the audit again).", ""]
    if thinned and paths:
        md += [f"Plots thinned to about {PLOT_ROWS} rows (every tick outside the envelope kept).", ""]
    captions = {"envelope.png": "s_i inside ±ω_i per joint (joint 0 on top), ψ_i on the right axis; "
                                "red bands: |s| ≥ ω",
                "torque.png": "torque commands τ_i per joint (joint 0 on top), after the safety layer",
                "lateness.png": "wake-up lateness histogram"}
    for p in paths:
        md += [f"![{captions[p.name]}]({p.name})", "", f"*{captions[p.name]}*", ""]
    (d / "audit.md").write_text("\n".join(md), encoding="utf-8")
    return [d / "audit.md", *paths]


# ---------------------------------------------------------------------------
# Command line


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The audit's arguments (for `rt-ctrl audit` and `python -m telemetry.audit`)."""
    p.add_argument("file", metavar="FILE.mcap", help="an rt-ctrl MCAP log")
    p.add_argument("--json", dest="json_out", action="store_true", help="print the report as JSON")
    p.add_argument("--report", dest="report_dir", metavar="DIR", help="write DIR/audit.md and PNG figures")


def run(path: str | os.PathLike, json_out: bool = False, report_dir: str | os.PathLike | None = None,
        stdout: TextIO | None = None, stderr: TextIO | None = None) -> int:
    """Audit one log and print the report; returns the exit code (0 held, 1 violated, 2 unreadable,
    or a report directory that cannot be written or whose figures need matplotlib)."""
    out = sys.stdout if stdout is None else stdout
    err = sys.stderr if stderr is None else stderr
    try:
        rep, log = _audit(path)
    except (LogError, AuditError) as exc:
        return _unreadable(str(exc), json_out, out, err)
    except Exception as exc:  # a log we read but could not check: still one line, no traceback
        return _unreadable(f"{os.fspath(path)}: cannot audit: {type(exc).__name__}: {exc}".splitlines()[0],
                           json_out, out, err)
    figures_error = None
    if report_dir is not None:
        from telemetry import plots

        try:
            plots.require(FIGURES_NEED)
        except plots.PlotsUnavailableError as exc:  # still audit and write audit.md: the verdict is what matters
            figures_error = f"{exc} ({Path(report_dir) / 'audit.md'} written without them)"
        try:
            written = write_report(rep, log, report_dir, figures=figures_error is None)
        except OSError as exc:
            print(f"rt-ctrl audit: cannot write the report to {report_dir}: {exc.strerror or exc}", file=err)
            return EXIT_UNREADABLE
        rep["report_files"] = [str(p) for p in written]
        if figures_error:
            rep["report_error"] = figures_error
    if json_out:
        out.write(json.dumps(rep, indent=2, allow_nan=False) + "\n")
    else:
        out.write(format_report(rep))
        if report_dir is not None:
            out.write(f"report: {Path(report_dir) / 'audit.md'}\n")
    out.flush()
    if rep["verdict"] == "damaged":
        print(f"rt-ctrl audit: {rep['file']}: damaged: {' '.join(rep['verdict_detail'].split())}", file=err)
    if figures_error:
        print(f"rt-ctrl audit: error: {figures_error}", file=err)
        return EXIT_UNREADABLE
    return int(rep["exit_code"])


def _unreadable(msg: str, json_out: bool, out: TextIO, err: TextIO) -> int:
    msg = " ".join(msg.split())
    print(f"rt-ctrl audit: {msg}", file=err)
    if json_out:
        out.write(json.dumps({"verdict": "unreadable", "exit_code": EXIT_UNREADABLE, "error": msg}) + "\n")
    return EXIT_UNREADABLE


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> Any:
        self.exit(2, f"rt-ctrl audit: error: {message} (see '{self.prog} --help')\n")


def main(argv: list[str] | None = None) -> int:
    """`rt-ctrl audit FILE.mcap [--json] [--report DIR]`; returns the exit code."""
    p = _Parser(prog="rt-ctrl audit", description="Check an rt-ctrl MCAP log: exit 0 held, 1 violations or "
                "faults found, 2 unreadable.")
    add_arguments(p)
    a = p.parse_args(argv)
    return run(a.file, json_out=a.json_out, report_dir=a.report_dir)


if __name__ == "__main__":
    sys.exit(main())
