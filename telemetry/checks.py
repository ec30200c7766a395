"""The audit's checks: telemetry rows, typed event records and the run's config in, a result dict out.

    check_run(rows, events, config_toml, ...) -> dict   the checks of one run (no I/O, no report text)

Every event is read from its record's fields (telemetry.events): shift windows from Shift.window,
overruns from Overrun and LoopSummary, state-timeout faults from Fault.cause, bus counters from
BusCounters, drops from TelemetryDrop. Kinds that only older logs have ("stall", "host_stall",
"stale_state", "watchdog", "watchdog_trip") arrive as Note records and count as before.
The rules that decide between held and violated are VIOLATION_RULES; the rest is informational.
A state loss (StateLoss, safety.on_state_loss = "resume") is a fault of the loop or the bus: its
ticks are absent (not counted as missing rows), the rows after the resume are checked against the
logged (restarted) ω, and the tracking bound waits for the restarted envelope's t_f.
The result is JSON-safe (no NaN or inf; joints are 0-based). `telemetry.audit` adds what comes
from the file (recovery, damage, truncation) and `telemetry.report` renders it as text.
"""

from __future__ import annotations

import bisect
import math
import sys
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from telemetry import events, metrics
from telemetry.events import Event

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

# Event kinds that are faults of the run (each one is a violation). `divergence` is the safety
# watchdog's: the control diverged.
FAULT_KINDS = events.FAULT_KINDS
FAULT_RECORDS = (events.Fault, events.PlantNonfinite, events.ProducerEnd, events.Divergence)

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
# Event kinds that are loop problems (the last three only in older logs, as events.Note records).
LOOP_EVENT_KINDS = ("overrun", "producer_stale", "stall", "host_stall", "stale_state")
# Older logs' watchdog kinds (events.Note): a loop problem when their text says the state stopped.
OLD_WATCHDOG_KINDS = ("watchdog", "watchdog_trip")

# The checks that make the verdict "violated" (exit 1). Keep in step with docs/audit.md.
VIOLATION_RULES = {
    "envelope": "a tick with |s_i| >= omega_i (or s, omega not finite) on any joint: the paper's goal (17)",
    "xi": "a tick with |xi_i| = |theta_i|/omega_i >= 1, or a singularity (row flag or event): the transform's domain",
    "torque": "a tick with a non-finite torque command",
    "fault": f"an event of kind {', '.join(FAULT_KINDS)}, or a state loss (state_loss, resumed or not)",
    "tracking": "max |e_i| over t >= t_f,i above omega_tf,i / lambda_i (only for joints whose t_f is inside the log)",
    "overruns": "a loop overrun (deadline missed, ticks skipped), from loop_summary or overrun events",
}

# Lists longer than this are cut in the result (the totals are kept beside them).
LIST_LIMIT = 1000

# The rejection kinds of a receiver's counters (events.REJECT_KINDS) and foreign traffic.
BUS_REJECT_KINDS = (*events.REJECT_KINDS, "foreign")
# BusCounters.side of the controller's port and of the plant's own.
BUS_SIDES = ("controller", "plant")


# ---------------------------------------------------------------------------
# The checks of one run


def check_run(rows: np.ndarray, evs: Sequence[Event], config_toml: str = "", *, n_joints: int | None = None,
              info: Mapping[str, str] | None = None,
              telemetry_meta: Mapping[str, str] | None = None) -> dict[str, Any]:
    """The checks of one run's rows and event records.

    Parameters
    ----------
    rows : np.ndarray
        Telemetry rows (telemetry.schema.row_dtype), in tick order.
    evs : sequence of telemetry.events.Event
        The run's event records, in order.
    config_toml : str
        The run's resolved config (TOML text): rate, t_f, omega_tf, lambda, rt.stall_periods.
    n_joints : int, optional
        Joint count (default: the rows' width).
    info : mapping, optional
        The log's `rtctrl` metadata (mode, controller, source, bus, version).
    telemetry_meta : mapping, optional
        The recorder's `telemetry` metadata (dropped_rows, dropped_events, end).

    Returns
    -------
    dict
        JSON-safe: ticks, duration_s, run, tick_first/last/gaps, envelope, singularities, torque,
        shift_windows, tracking, loop, bus, telemetry, faults, event_counts, problems, warnings,
        notes, and the verdict ("held" or "violated") with verdict_detail and exit_code (0 or 1).
    """
    info = dict(info or {})
    evs = list(evs)
    n = int(n_joints) if n_joints else (rows["q"].shape[1] if len(rows) else 0)
    params, notes = params_of(config_toml, n)
    dt = period(rows, params)
    problems: list[str] = []
    warnings: list[str] = []
    res: dict[str, Any] = {
        "ticks": int(len(rows)),
        "duration_s": float(rows["t"][-1] - rows["t"][0] + dt) if len(rows) else 0.0,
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
    if len(rows):
        ticks = rows["tick"]
        res["tick_first"], res["tick_last"] = int(ticks[0]), int(ticks[-1])
        res["tick_gaps"] = max(0, int(ticks[-1] - ticks[0] + 1) - len(rows))
    else:
        res["tick_first"] = res["tick_last"] = None
        res["tick_gaps"] = 0

    # -- envelope and the transform ----------------------------------------------------
    res["envelope"] = env = _envelope(rows, n, problems, evs, dt, stall_periods(config_toml))
    sing, sing_total = _singularities(rows, evs, dt)
    res["singularities"] = sing
    res["singularity_count"] = sing_total
    if sing_total:
        first = sing[0]
        problems.append(f"singularity: |xi| >= 1, {sing_total} onset(s), first at t = {first['t']:.4f} s on "
                        f"joint {first['joint']}")
    elif env["xi_held"] is False:
        problems.append("xi: |xi| >= 1 on joint(s) "
                        + ", ".join(str(i) for i, r in enumerate(env["max_ratio"]) if r is None or r >= 1.0))
    res["torque"] = _torque(rows, n, problems)
    res["shift_windows"], res["shift_windows_source"] = _shift_windows(rows, evs)
    res["tracking"] = _tracking(rows, params, n, problems, notes, resumes(evs))
    res["loop"] = _loop(rows, evs, info, problems, warnings)
    res["bus"] = _bus(evs, info, warnings, notes)
    res["telemetry"] = _telemetry(telemetry_meta or {}, evs, res, warnings)

    res["joint_limits"] = lims = [{"t": e.t, "joint": e.joint, "q": finite(e.q), "lower": finite(e.lower),
                                   "upper": finite(e.upper)}
                                  for e in evs if isinstance(e, events.JointLimit) and e.start]
    if lims:  # a URDF robot's joint beyond its position limits: a real arm's reflexes would have stopped it
        first = lims[0]
        problems.append(f"joint limits: {plural(len(lims), 'excursion')} beyond the URDF's position limits, first at "
                        f"t = {first['t']:.4f} s on joint {first['joint']} (q = {fmt(first['q'])} rad, limits "
                        f"[{fmt(first['lower'])}, {fmt(first['upper'])}])")
    res["faults"] = faults = fault_dicts(evs)
    for f in faults:
        problems.append(f"{f['kind']} at t = {f['t']:.4f} s: {f['detail']}" if f["detail"]
                        else f"{f['kind']} at t = {f['t']:.4f} s")
    counts: dict[str, int] = {}
    for e in evs:
        counts[e.kind] = counts.get(e.kind, 0) + 1
    res["event_counts"] = dict(sorted(counts.items()))
    res["problems"] = problems
    res["warnings"] = warnings
    res["notes"] = notes
    res["verdict"] = "violated" if problems else "held"
    res["verdict_detail"] = verdict_detail(env, problems)
    res["exit_code"] = 1 if problems else 0
    return clean(res)


def verdict_detail(env: Mapping[str, Any], problems: Sequence[str]) -> str:
    """What the verdict says after VIOLATED: whose the envelope violations are, then the rest."""
    if not problems:
        return ""
    c, lp = env.get("control_violations", 0), env.get("loop_violations", 0)
    others = sum(1 for p in problems if not p.startswith("envelope:"))
    parts = []
    if c:
        parts.append(f"control: {plural(c, 'interval')}"
                     + (f"; loop: {plural(lp, 'interval')} after {env['loop_causes']}" if lp else ""))
    elif lp:
        parts.append(f"loop only: {plural(lp, 'interval')} after {env['loop_causes']}")
    else:
        parts.append("envelope held")
    if others:
        parts.append(plural(others, "other problem"))
    return "; ".join(parts)


def plural(k: int, what: str) -> str:
    """'1 interval', '2 intervals'."""
    return f"{k} {what}{'' if k == 1 else 's'}"


def fmt(v: Any, spec: str = "{:.5g}") -> str:
    """A number for a message; "n/a" for None, NaN or inf."""
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else spec.format(v)


def fault_dicts(evs: Sequence[Event]) -> list[dict[str, Any]]:
    """The run's faults in order: every FAULT_RECORDS record, and each state loss with what became of it."""
    out: list[dict[str, Any]] = []
    for k, e in enumerate(evs):
        if isinstance(e, FAULT_RECORDS):
            out.append(event_dict(e))
        elif isinstance(e, events.StateLoss) and e.start:
            end = next((x for x in evs[k + 1:] if isinstance(x, events.StateLoss)), None)
            d = event_dict(e)
            d["detail"] = (f"no new state for {fmt(e.gap_ms)} ms after state seq {e.last_seq}; the safe torque "
                           "commanded, the law paused; "
                           + (f"resumed at t = {end.t:.4f} s after {fmt(end.gap_ms)} ms (state seq {end.seq}; "
                              f"{plural(end.lost_ticks, 'tick')} without the law, absent from the log; the envelope "
                              "restarted)" if end is not None and not end.start else "not resumed"))
            out.append(d)
    return out


def resumes(evs: Sequence[Event]) -> list[float]:
    """The run times (s) at which the control resumed after a state loss (its envelope restarted there)."""
    return [float(e.t) for e in evs if isinstance(e, events.StateLoss) and not e.start]


def event_dict(e: Event) -> dict[str, Any]:
    """The {t, tick, kind, joint, detail} of a record (the result's `faults` entries)."""
    return {"t": float(e.t), "tick": int(e.tick), "kind": e.kind, "joint": int(e.joint), "detail": e.detail}


def finite(x: Any) -> float | None:
    """A finite float, or None (JSON has no NaN or inf)."""
    v = float(x)
    return v if math.isfinite(v) else None


def clean(obj: Any) -> Any:
    """Recursively make a result JSON-safe: numpy scalars to Python, NaN/inf to None."""
    if isinstance(obj, dict):
        return {str(k): clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return finite(obj)
    return obj


# -- config ----------------------------------------------------------------------------


def _toml(text: str) -> dict[str, Any] | None:
    """The config's tree; {} when empty, None when it is not valid TOML."""
    try:
        return tomllib.loads(text) if text.strip() else {}
    except tomllib.TOMLDecodeError:
        return None


def _section(tree: Mapping[str, Any] | None, name: str) -> dict[str, Any]:
    sec = (tree or {}).get(name)
    return sec if isinstance(sec, dict) else {}


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _per_joint(v: Any, n: int) -> list[float] | None:
    vals = v if isinstance(v, list) else [v]
    if len(vals) == 1:
        vals = vals * n
    if len(vals) != n or not all(_number(x) for x in vals):
        return None
    return [float(x) for x in vals]


def params_of(text: str, n: int) -> tuple[dict[str, Any] | None, list[str]]:
    """omega_tf, lambda, t_f per joint (and rate_hz, kind, duration) from the run's config; None and a note if not."""
    if not text.strip():
        return None, ["no config record in the log: tracking after t_f not checked"]
    try:
        tree = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        return None, [f"config record is not valid TOML ({str(exc).splitlines()[0]}): tracking not checked"]
    c = _section(tree, "controller")
    out: dict[str, Any] = {"kind": str(c.get("kind", ""))}
    for key in ("omega_tf", "lambda", "t_f"):
        vals = _per_joint(c.get(key), n) if key in c else None
        if vals is None:
            return None, [f"config has no usable controller.{key}: tracking after t_f not checked"]
        out[key] = vals
    run = _section(tree, "run")
    rate = run.get("rate_hz")
    out["rate_hz"] = float(rate) if _number(rate) and rate > 0 else None
    out["duration"] = run.get("duration")
    return out, []


def config_duration(text: str) -> float | None:
    """run.duration from the run's config, if it is a positive finite number."""
    v = _section(_toml(text), "run").get("duration")
    return float(v) if _number(v) and math.isfinite(v) and v > 0 else None


def stall_periods(text: str) -> int:
    """rt.stall_periods from the run's config (the loop's own stall threshold), else the default."""
    v = _section(_toml(text), "rt").get("stall_periods")
    return int(v) if isinstance(v, int) and not isinstance(v, bool) and v > 0 else STALL_PERIODS_DEFAULT


def period(rows: np.ndarray, params: Mapping[str, Any] | None) -> float:
    """The tick period (s): 1 / run.rate_hz, else the rows' median time step; 0 if neither."""
    if params and params.get("rate_hz"):
        return 1.0 / params["rate_hz"]
    if len(rows) > 1:
        d = np.diff(rows["t"])
        d = d[np.isfinite(d) & (d > 0)]
        if d.size:
            return float(np.median(d))
    return 0.0


# -- envelope: whose was each violation --------------------------------------------------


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
            "state_timeout": "a state timeout", "state_loss": "a state loss"}


def loop_problem(e: Event) -> str | None:
    """The loop problem an event record says (overrun, producer_stale, state_timeout, state_loss, stall, stale), or
    None."""
    if isinstance(e, events.Overrun):
        return "overrun"
    if isinstance(e, events.StateLoss):
        return "state_loss"
    if isinstance(e, events.ProducerEnd):
        return "producer_stale" if e.stale else None
    if isinstance(e, events.Fault):
        return "state_timeout" if e.cause == events.CAUSE_STATE_TIMEOUT else None
    if isinstance(e, events.Note):  # kinds of older logs
        if e.name in ("stall", "host_stall"):
            return "stall"
        if e.name == "stale_state":
            return "stale"
        if e.name in OLD_WATCHDOG_KINDS and events.fault_cause(e.text) == events.CAUSE_STATE_TIMEOUT:
            return "state_timeout"
    return None


def _attribute(rows: np.ndarray, evs: Iterable[Event], violations: list[dict[str, Any]], dt: float,
               stall_after: int) -> None:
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
    loop_evs = sorted((int(e.tick), e.kind, what) for e in evs if (what := loop_problem(e)) is not None)
    ev_ticks = [k for k, _, _ in loop_evs]
    monotonic = bool(np.all(np.diff(ticks) > 0)) if len(ticks) > 1 else True
    for v, a in zip(violations, _onset_rows(rows)):
        hi = int(ticks[a])
        lo = hi - LOOP_WINDOW_PERIODS
        if monotonic:
            w = np.arange(int(np.searchsorted(ticks, lo, "left")), a + 1)
        else:
            w = np.flatnonzero((ticks >= lo) & (ticks <= hi))
        skipped = int(gaps[w].sum())
        near = [(kind, what) for k, kind, what in loop_evs[bisect.bisect_left(ev_ticks, lo):] if k <= hi]
        said = {what for _, what in near}
        reasons = []
        ev: dict[str, Any] = {"window_ticks": [lo, hi], "skipped_ticks": skipped}
        if timed:
            mx_age, mx_late = float(age[w].max()), float(late[w].max())
            stall = bool(mx_late > stall_after * period_ns)
            stale = int((age[w] > stale_above).sum())
            ev.update(max_state_age_us=mx_age / 1e3, stale_ticks=stale, max_lateness_us=mx_late / 1e3, stall=stall)
            reasons += ["stall"] * stall + ["late"] * (not stall and mx_late > LATE_PERIODS * period_ns)
            reasons += ["stale"] * bool(stale)
        else:
            ev.update(max_state_age_us=None, stale_ticks=0, max_lateness_us=None, stall=False)
        reasons += ["skipped"] * bool(skipped)
        ev["events"] = sorted({kind for kind, _ in near})
        reasons += [k for k in ("overrun", "producer_stale", "state_timeout", "state_loss") if k in said]
        if "stall" in said and "stall" not in reasons:
            ev["stall"] = True
            reasons.insert(0, "stall")
        if "stale" in said and "stale" not in reasons:
            reasons.append("stale")
        ev["reasons"] = [_REASONS[r] for r in dict.fromkeys(reasons)]
        v["tick_start"] = hi
        v["cause"] = "loop" if reasons else "control"
        v["loop_evidence"] = ev


def _envelope(rows: np.ndarray, n: int, problems: list[str], evs: Sequence[Event], dt: float,
              stall_after: int) -> dict[str, Any]:
    if len(rows) == 0:
        return {"held": None, "xi_held": None, "max_ratio": [None] * n, "max_ratio_s": [None] * n,
                "violation_ticks": [0] * n, "violations": [], "violations_total": 0,
                "control_violations": 0, "loop_violations": 0, "held_by_control": None, "loop_causes": "",
                "loop_window_periods": LOOP_WINDOW_PERIODS}
    env = metrics.envelope(rows)
    _attribute(rows, evs, env["violations"], dt, stall_after)
    n_loop = sum(1 for v in env["violations"] if v["cause"] == "loop")
    causes = [r for v in env["violations"] if v["cause"] == "loop" for r in v["loop_evidence"]["reasons"]]
    xi_bad = ~(np.abs(rows["xi"]) < 1.0)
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
    for i in range(n):
        iv = [v for v in env["violations"] if v["joint"] == i]
        if iv:
            worst = max((v["max_ratio"] for v in iv), default=float("inf"))
            k_loop = sum(1 for v in iv if v["cause"] == "loop")
            whose = (f"control: {len(iv) - k_loop}" + (f", after loop faults: {k_loop}" if k_loop else "")
                     if len(iv) > k_loop else "all after loop faults")
            problems.append(f"envelope: |s| >= omega on joint {i} for {env['violation_ticks'][i]} tick(s) in "
                            f"{len(iv)} interval(s) ({whose}), first at t = {iv[0]['t_start']:.4f} s, "
                            f"max |s|/omega = {fmt(worst)}")
    return out


def _singularities(rows: np.ndarray, evs: Sequence[Event], dt: float) -> tuple[list[dict[str, Any]], int]:
    """Onsets from the rows' singular flag, plus events.Singularity records at times the rows do not cover."""
    out = metrics.singularities(rows) if len(rows) else []
    for d in out:
        d["source"] = "rows"
    t = rows["t"] if len(rows) else np.zeros(0)
    tol = 1.5 * dt if dt > 0 else 1e-9
    for e in evs:
        if not (isinstance(e, events.Singularity) and e.start):
            continue
        k = int(np.searchsorted(t, e.t))
        if not any(0 <= j < len(t) and abs(t[j] - e.t) <= tol for j in (k - 1, k)):
            out.append({"t": float(e.t), "joint": int(e.joint), "source": "event"})
    out.sort(key=lambda d: (d["t"], d["joint"]))
    return out[:LIST_LIMIT], len(out)


def _torque(rows: np.ndarray, n: int, problems: list[str]) -> dict[str, Any]:
    tau = rows["tau"]
    nonfinite = [int((~np.isfinite(tau[:, i])).sum()) for i in range(n)] if len(rows) else [0] * n
    for i, k in enumerate(nonfinite):
        if k:
            problems.append(f"torque: {k} tick(s) with a non-finite command on joint {i}")
    return {"max_abs": [finite(np.nanmax(np.abs(tau[:, i]))) if len(rows) and np.isfinite(tau[:, i]).any()
                        else None for i in range(n)],
            "nonfinite_ticks": nonfinite}


def _shift_windows(rows: np.ndarray, evs: Sequence[Event]) -> tuple[list[dict[str, Any]], str]:
    """Windows from Shift records when the log has any (rows cannot separate back-to-back windows), else
    from the rows' `shifting` flag. t_end None: still open at the end."""
    shifts = [e for e in evs if isinstance(e, events.Shift)]
    if not shifts:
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
    for e in shifts:
        j = int(e.joint)
        if e.start:
            if j in open_:  # a start without an end: the end record was lost
                out.append(open_.pop(j))
            open_[j] = {"joint": j, "t_start": float(e.t), "t_end": None, "open": True,
                        "window": e.window if e.window >= 0 else None}
        else:
            w = open_.pop(j, None) or {"joint": j, "t_start": None, "t_end": None, "window": None}
            w["t_end"] = float(e.t)
            w["open"] = False
            out.append(w)
    out.extend(open_.values())
    out.sort(key=lambda d: (d["t_start"] if d["t_start"] is not None else -1.0, d["joint"]))
    return out[:LIST_LIMIT], "events"


def _tracking(rows: np.ndarray, params: Mapping[str, Any] | None, n: int, problems: list[str],
              notes: list[str], restarts: Sequence[float] = ()) -> dict[str, Any]:
    if params is None or len(rows) == 0:
        return {"checked": False, "max_abs_e_after_tf": [None] * n, "rms_e_after_tf": [None] * n,
                "bound": [None] * n, "t_f": [None] * n, "within_bound": [None] * n}
    tfs = params["t_f"]
    trk = metrics.tracking(rows, tfs)
    t = rows["t"]
    covered = [bool((t >= tfs[i]).any()) for i in range(n)]  # rows the bound applies to
    if restarts:  # the envelope restarted at each resume: joint i's bound holds again t_f,i after it
        for i in range(n):
            keep = np.ones(len(rows), bool)
            for r in restarts:
                keep &= ~((t >= r) & (t < r + tfs[i]))
            covered[i] = bool((keep & (t >= tfs[i])).any())
            one = metrics.tracking(rows[keep], tfs)
            trk["max_abs_e_after_tf"][i], trk["rms_e_after_tf"][i] = (one["max_abs_e_after_tf"][i],
                                                                        one["rms_e_after_tf"][i])
        notes.append(f"tracking after t_f: not checked within t_f of the {plural(len(restarts), 'resume')} after a "
                     "state loss (the envelope restarted there)")
    bound = [w / lam for w, lam in zip(params["omega_tf"], params["lambda"])]
    within: list[bool | None] = []
    for i in range(n):
        mx = trk["max_abs_e_after_tf"][i]
        if not math.isfinite(mx) and not covered[i]:
            within.append(None)
            notes.append(f"joint {i}: the log ends before t_f = {tfs[i]:g} s"
                         + (" (after the last resume)" if restarts else "") + ": tracking not checked")
        elif math.isfinite(mx) and mx <= bound[i] * (1 + 1e-9):
            within.append(True)
        else:
            within.append(False)
            problems.append(f"tracking: max |e| after t_f = {tfs[i]:g} s is {fmt(mx)} rad on joint {i}, above "
                            f"the bound omega_tf/lambda = {fmt(bound[i])} rad")
    return {"checked": any(w is not None for w in within), "max_abs_e_after_tf": trk["max_abs_e_after_tf"],
            "rms_e_after_tf": trk["rms_e_after_tf"], "bound": bound, "t_f": tfs, "within_bound": within}


# -- loop, bus, telemetry ------------------------------------------------------------------


def _pct(ns: np.ndarray) -> dict[str, float | None]:
    if ns.size == 0:
        return {"p50": None, "p99": None, "p999": None, "max": None}
    us = ns.astype(np.float64) / 1e3
    p = np.percentile(us, [50, 99, 99.9])
    return {"p50": float(p[0]), "p99": float(p[1]), "p999": float(p[2]), "max": float(us.max())}


def _last(evs: Sequence[Event], cls: type[Event]) -> Any:
    return next((e for e in reversed(evs) if isinstance(e, cls)), None)


def _loop(rows: np.ndarray, evs: Sequence[Event], info: Mapping[str, str], problems: list[str],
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
    summ: events.LoopSummary | None = _last(evs, events.LoopSummary)
    overruns = [e for e in evs if isinstance(e, events.Overrun)]
    if summ is not None:  # a count an older log's summary does not give is unknown (overruns: the Overrun records)

        def known(v: int) -> int | None:
            return None if v == events.UNKNOWN else v

        out.update(source="loop_summary", overruns=len(overruns) if summ.overruns == events.UNKNOWN else summ.overruns,
                   skipped=known(summ.skipped), stalls=known(summ.stalls), no_new_state=known(summ.no_new_state),
                   loop_ticks=known(summ.ticks))
    else:
        out.update(source="overrun events" if overruns else "none", overruns=len(overruns),
                   skipped=overruns[-1].skipped_total if overruns else None, stalls=None, no_new_state=None,
                   loop_ticks=None)
        if measured or info.get("mode") == "run":
            warnings.append("no loop_summary event (run cut short?): overruns counted from overrun events")
    out["overrun_events"] = len(overruns)
    if out["overruns"]:
        sk = f", {out['skipped']} tick(s) skipped" if out["skipped"] is not None else ""
        first = f", first at t = {overruns[0].t:.4f} s" if overruns else ""
        problems.append(f"loop: {out['overruns']} overrun(s){sk}{first}")
    if out["stalls"]:
        warnings.append(f"loop: {out['stalls']} host stall(s) (wake-ups later than rt.stall_periods periods)")
    if out["no_new_state"]:
        warnings.append(f"loop: {out['no_new_state']} tick(s) ran without a new joint state")
    return out


def _counters(c: events.BusCounters | None) -> dict[str, Any]:
    """One side's counters: totals and every rejection by kind (foreign traffic counted as one)."""
    if c is None:
        return {"present": False, "seq_gaps": None, "crc_errors": None, "accepted": None, "rejected": None,
                "rejected_by_kind": {}, "counters": {}}
    counters = c.counters()
    by_kind = {k: counters[k] for k in BUS_REJECT_KINDS}
    # every other counter (CAN's incomplete, orphan, ignored, bus_errors, ts_fallback; unknown ones) is a frame
    # dropped and counted too; resyncs are accepted frames
    by_kind.update({k: v for k, v in counters.items() if k not in by_kind and k not in ("accepted", "seq_gaps",
                                                                                         "resyncs")})
    return {"present": True, "seq_gaps": c.seq_gaps, "crc_errors": c.corrupt, "accepted": c.accepted,
            "rejected": sum(by_kind.values()), "rejected_by_kind": by_kind, "counters": counters}


def _bus(evs: Sequence[Event], info: Mapping[str, str], warnings: list[str], notes: list[str]) -> dict[str, Any]:
    """The controller's bus counters (BusCounters, side controller) and, under `plant`, the plant's own."""
    last = {side: next((e for e in reversed(evs) if isinstance(e, events.BusCounters) and e.side == side), None)
            for side in BUS_SIDES}
    out: dict[str, Any] = {"kind": info.get("bus", "") or ("" if last["controller"] else "in-process")}
    out.update(_counters(last["controller"]))
    out["plant"] = _counters(last["plant"])
    if not last["controller"] and info.get("bus"):
        warnings.append(f"bus {info['bus']}: no bus_counters event in the log (run cut short?)")
    if info.get("bus") and not last["plant"]:
        notes.append(f"bus {info['bus']}: no plant_bus_counters event: the plant's own rejections are not in the log")
    for c, label in ((out, "bus"), (out["plant"], "plant bus")):
        bad = {k: v for k, v in c["counters"].items() if k not in ("accepted", "resyncs") and v}
        if bad:
            warnings.append(f"{label}: " + ", ".join(f"{k}={v}" for k, v in bad.items())
                            + " (dropped and counted, never applied)")
    return out


def _telemetry(meta: Mapping[str, str], evs: Sequence[Event], res: Mapping[str, Any],
               warnings: list[str]) -> dict[str, Any]:
    drop: events.TelemetryDrop | None = _last(evs, events.TelemetryDrop)

    def num(key: str) -> int | None:
        if key in meta:
            try:
                return int(meta[key])
            except ValueError:
                pass
        return getattr(drop, key) if drop is not None else None

    out = {"recorder": bool(meta or drop is not None), "dropped_rows": num("dropped_rows"),
           "dropped_events": num("dropped_events"), "end": meta.get("end", "")}
    if out["dropped_rows"] or out["dropped_events"]:
        warnings.append(f"telemetry: {out['dropped_rows'] or 0} row(s) and {out['dropped_events'] or 0} event(s) "
                        "dropped by a full ring; the checks cover the recorded ticks only")
    lost = sum(e.lost_ticks for e in evs if isinstance(e, events.StateLoss) and not e.start)  # a resumed loss's
    unexplained = res["tick_gaps"] - (out["dropped_rows"] or 0) - (res["loop"]["skipped"] or 0) - lost
    if res["tick_gaps"] and unexplained > 0:
        warnings.append(f"telemetry: {res['tick_gaps']} tick number(s) missing between the first and last row")
    if out["end"] and out["end"] not in ("closed", ""):
        warnings.append(f"telemetry: the recorder ended with '{out['end']}'")
    return out
