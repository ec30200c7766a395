"""`rt-ctrl audit`: check a run from its MCAP log alone (docs/audit.md).

    audit(path) -> dict            the report (JSON-safe: no NaN or inf; joints are 0-based)
    audit_log(log) -> dict         the report of an already-read log (telemetry.mcap_read.RunLog)
    main(argv) -> int              the command line: FILE [--json] [--report DIR]
    run(path, json_out, report_dir) -> int   the same without argv parsing (for rt_ctrl.cli)
    run_fleet(paths, json_out) -> int        several logs (a fleet: a directory or files), one line per robot

The checks themselves are telemetry.checks (rows and event records in, a result out); the text is
telemetry.report. This module reads the file, adds what the file says about itself (truncation,
damage, integrity), writes the report directory and is the command line.

Exit codes: 0 held, 1 violations or faults found, 2 not auditable: missing, not a regular file,
empty, garbage, foreign, nothing recoverable (one line on stderr), or damaged (a chunk or record
lost, or the data-section CRC fails: the whole report is printed, with the verdict "damaged", and
one line on stderr). The rules that decide between 0 and 1 are VIOLATION_RULES; everything
else in the report is informational.

matplotlib is optional (the `plots` extra) and imported only to draw the --report figures.
Without it, --report still audits, prints the report and writes audit.md without figures,
then says so in one line on stderr and exits 2 (docs/audit.md, "Without matplotlib").
Joints are numbered from 0 in the text report, audit.md and the figures, as in the JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from telemetry import metrics
from telemetry.checks import (
    BUS_REJECT_KINDS,
    FAULT_KINDS,
    FAULT_RECORDS,
    LIST_LIMIT,
    LOOP_WINDOW_PERIODS,
    VIOLATION_RULES,
    check_run,
    clean,
    config_duration,
    plural,
)
from telemetry.checks import fmt as _g
from telemetry.events import CAUSE_SINGULARITY, Event, Fault
from telemetry.mcap_read import LogError, RunLog, log_robot, read_log
from telemetry.mcap_sink import EVENTS_TOPIC
from telemetry.report import format_report, markdown

__all__ = ["AuditError", "BUS_REJECT_KINDS", "EXIT_HELD", "EXIT_UNREADABLE", "EXIT_VIOLATED", "FAULT_KINDS",
           "LOOP_WINDOW_PERIODS", "VIOLATION_RULES", "add_arguments", "audit", "audit_log", "fleet_files",
           "format_fleet", "format_report", "main", "run", "run_fleet", "write_report"]

EXIT_HELD, EXIT_VIOLATED, EXIT_UNREADABLE = 0, 1, 2
# Rows beyond this are thinned for the plots (violation and singular ticks are always kept).
PLOT_ROWS = 200_000
# The report's keys in the order the JSON lists them (check_run's and the file's).
_ORDER = ("file", "verdict", "exit_code", "ticks", "duration_s", "truncated", "damaged", "recovery", "run",
          "expected_duration_s", "short_by_s", "tick_first", "tick_last", "tick_gaps", "envelope", "singularities",
          "singularity_count", "torque", "shift_windows", "shift_windows_source", "tracking", "loop", "bus",
          "telemetry", "joint_limits", "faults", "event_counts", "problems", "warnings", "notes", "recovered_verdict",
          "recovered_verdict_detail", "verdict_detail")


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
    """The report of an already-read log: check_run on its rows and records, and what the file says of itself."""
    rows, evs = log.rows, log.events
    if len(rows) == 0 and not any(isinstance(e, FAULT_RECORDS) for e in evs):
        what = ("nothing recoverable" + (" before the cut" if log.truncated else "") if log.truncated or log.damaged
                else "the log has no telemetry rows")
        why = "; ".join(x for x in (log.truncation_detail, log.damage_detail) if x)
        raise AuditError(f"{log.path}: no telemetry rows to audit ({what}{'; ' + why if why else ''})")
    res = check_run(rows, evs, log.config_toml, n_joints=log.n_joints or None, info=log.info,
                    telemetry_meta=log.metadata.get("telemetry", {}))
    warnings: list[str] = []
    if log.truncated:
        warnings.append(f"log truncated ({log.truncation_detail}): recovered {len(rows)} rows and {len(evs)} "
                        f"events from the first {log.bytes_read} of {log.file_size} bytes; the checks cover "
                        "what was recovered")
    _damage_warnings(log, warnings)
    _event_warnings(log, warnings)
    rate = res["run"]["rate_hz"]
    expected, short = _short(log, res["duration_s"], 1.0 / rate if rate else 0.0, res["faults"], warnings)
    if log.extra_topics:
        warnings.append("other topics in the log (ignored): "
                        + ", ".join(f"{k} ({v})" for k, v in sorted(log.extra_topics.items())))
    rep: dict[str, Any] = dict(res)
    rep.update(
        file=log.path,
        truncated=bool(log.truncated),
        damaged=bool(log.damaged),
        recovery={
            "detail": log.truncation_detail,
            "rows_recovered": int(len(rows)),
            "events_recovered": int(len(evs)),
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
        expected_duration_s=expected,
        short_by_s=short,
        warnings=warnings + res["warnings"],
        recovered_verdict=res["verdict"],
        recovered_verdict_detail=res["verdict_detail"],
    )
    if log.damaged:  # the checks ran on what was recovered, but the file is not what was written
        rep.update(verdict="damaged", exit_code=EXIT_UNREADABLE, verdict_detail=log.damage_detail)
    return clean({k: rep[k] for k in _ORDER})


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
            rows = "an unknown number of rows" if d.rows_lost is None else plural(d.rows_lost, "row")
            lost = f"; lost: {plural(d.chunks_lost, 'chunk')}, {rows}"
            if d.events_lost:
                lost += f", {plural(d.events_lost, 'event')} (a fault among them is not seen)"
        warnings.append(f"damaged ({d.kind}){span}: {d.detail}{lost}{'; ' + d.note if d.note else ''}")



def _event_warnings(log: RunLog, warnings: list[str]) -> None:
    """One warning per event topic whose messages did not all decode: read from their /events copy, or lost."""
    for topic, n in log.undecodable.items():
        copied = log.from_copy.get(topic, 0)
        if copied:
            warnings.append(f"{copied} {topic} message(s) did not decode: read from their /events copy")
        if n > copied:
            warnings.append(f"{n - copied} {topic} message(s) did not decode"
                            f"{'' if topic == EVENTS_TOPIC else ' and have no /events copy'}: their records are lost")


def _short(log: RunLog, span: float, dt: float, faults: list[dict[str, Any]],
           warnings: list[str]) -> tuple[float | None, float | None]:
    """(run.duration, how much shorter the log's span is); a warning when it is short by a tick or more."""
    want = config_duration(log.config_toml)
    if want is None:
        return None, None
    short = max(0.0, want - span)
    if short < max(dt, 1e-9) / 2:
        return want, 0.0
    if log.truncated:
        why = "the file is cut"
    elif log.damaged:
        why = "damaged chunks were lost"
    elif faults:  # the last fault ended it (an earlier one, e.g. a resumed state loss, did not)
        why = f"the run stopped at a {faults[-1]['kind']} event"
    else:
        why = "the run ended early or its recorder stopped"
    warnings.append(f"log shorter than the run: its rows span {span:.3f} s of run.duration = {want:g} s, "
                    f"{short:.3f} s ({100 * short / want:.1f} %) short ({why})")
    return want, short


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


def _singular_fault(e: Event) -> bool:
    """A fault that latched the safe torque at a singularity (marked red, with the singularities)."""
    return isinstance(e, Fault) and e.cause == CAUSE_SINGULARITY


def _series(label: str, rows: np.ndarray, evs: list[Event]) -> Any:
    """A plots.Series whose red marker is only put at a singularity: plots marks the first Fault
    record too, and a watchdog fault is not one (_mark_other_faults marks the other faults, orange)."""
    from telemetry import plots

    class _Series(plots.Series):
        @property
        def fault(self) -> tuple[float, str] | None:
            sing = metrics.singularities(self.rows) if len(self.rows) else []
            t_ev = [float(e.t) for e in self.events if _singular_fault(e)]
            ts = [d["t"] for d in sing[:1]] + t_ev[:1]
            return (min(ts), "singularity") if ts else None

    return _Series(label, rows, evs)


def _mark_other_faults(ax: Any, s: Any) -> None:
    from telemetry import plots

    for e in s.events:
        if isinstance(e, FAULT_RECORDS) and not _singular_fault(e):
            ax.axvline(e.t, color="#ff7f0e", lw=0.9, ls="--")
            ax.annotate(f"{e.kind}\nt = {e.t:.3f} s", (e.t, 0.03), xycoords=("data", "axes fraction"),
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
    not_drawn = "" if figures else (f"{FIGURES_NEED} need matplotlib, which is not installed here "
                                    f"(`{plots.INSTALL_HINT}`, then run the audit again)")
    md = markdown(rep, [p.name for p in paths], not_drawn=not_drawn, thinned_to=PLOT_ROWS if thinned else None)
    (d / "audit.md").write_text(md, encoding="utf-8")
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


def fleet_files(paths: list[str]) -> list[str]:
    """The logs of a fleet audit: files as given, a directory's *.mcap (sorted; not its subdirectories)."""
    out: list[str] = []
    for p in paths:
        out += sorted(str(x) for x in Path(p).glob("*.mcap")) if Path(p).is_dir() else [p]
    return out


def run_fleet(paths: list[str], json_out: bool = False, stdout: TextIO | None = None,
              stderr: TextIO | None = None) -> int:
    """Audit several logs (a fleet: one per robot) and print one line per robot, or with json_out
    {"robots": {name: report}, "verdict", "exit_code"}; the exit code is the worst of the logs'."""
    out = sys.stdout if stdout is None else stdout
    err = sys.stderr if stderr is None else stderr
    files = fleet_files(paths)
    if not files:
        return _unreadable(f"{', '.join(paths)}: no MCAP logs to audit", json_out, out, err)
    reps: dict[str, dict[str, Any]] = {}
    for f in files:
        try:
            rep, log = _audit(f)
            name = log_robot(log) or Path(f).stem
        except (LogError, AuditError) as exc:
            name = Path(f).stem
            rep = {"file": f, "verdict": "unreadable", "exit_code": EXIT_UNREADABLE,
                   "error": " ".join(str(exc).split())}
            print(f"rt-ctrl audit: {rep['error']}", file=err)
        key, k = name, 2
        while key in reps:  # two logs of one robot (e.g. a run and its recorder's copy): both are kept
            key, k = f"{name}#{k}", k + 1
        reps[key] = rep
    code = max(int(r["exit_code"]) for r in reps.values())
    verdict = {EXIT_HELD: "held", EXIT_VIOLATED: "violated"}.get(code, "unreadable")
    if json_out:
        out.write(json.dumps({"robots": reps, "verdict": verdict, "exit_code": code}, indent=2, allow_nan=False)
                  + "\n")
    else:
        out.write(format_fleet(reps))
    out.flush()
    return code


def format_fleet(reps: dict[str, dict[str, Any]]) -> str:
    """One line per robot: verdict, ticks, max |s|/ω, state age p99, faults and the file."""
    w = max(5, *(len(k if k.isprintable() else repr(k)) for k in reps))
    lines = [f"rt-ctrl audit: {len(reps)} logs",
             f"  {'robot':<{w}}  verdict     ticks   max|s|/ω  age p99 µs  faults  file"]
    for key, r in reps.items():
        name = key if key.isprintable() else repr(key)  # a name from a log is data: no terminal escapes
        if r["verdict"] == "unreadable":
            lines.append(f"  {name:<{w}}  unreadable  {r.get('error', '')}")
            continue
        ratio = max((x for x in r["envelope"]["max_ratio_s"] if x is not None), default=None)
        age = r["loop"]["state_age_us"]["p99"]
        lines.append(f"  {name:<{w}}  {r['verdict']:<10}  {r['ticks']:>6}  {_g(ratio) if ratio is not None else '-':>9}"
                     f"  {_g(age) if age is not None else '-':>10}  {len(r['faults']):>6}  {r['file']}")
    return "\n".join(lines) + "\n"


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
