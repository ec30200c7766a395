"""The audit's text: the report `rt-ctrl audit` prints, audit.md's words, and the short run summary.

    format_report(rep) -> str      the human report of an audit (telemetry.audit's result)
    run_summary(res) -> str        the few lines `rt-ctrl sim/run` print after a run (from checks.check_run)
    markdown(rep, figures, ...)    the text of audit.md

Text only: every number comes from the result dict (telemetry.checks, telemetry.audit); nothing here
reads a file or an event. Joints are numbered from 0, as in the JSON, /events and the figures.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import PurePath
from typing import Any

from telemetry.checks import fmt as _g


def _joints(vals: Sequence[Any], spec: str = "{:.5g}") -> str:
    return "  ".join(f"{_g(v, spec):>10}" for v in vals)


def _us(p: Mapping[str, Any]) -> str:
    return (f"p50 {_g(p['p50'], '{:.1f}')}, p99 {_g(p['p99'], '{:.1f}')}, p99.9 {_g(p['p999'], '{:.1f}')}, "
            f"max {_g(p['max'], '{:.1f}')} µs")


def _span(a: float | None, b: float | None) -> str:
    return f"{_g(a, '{:.3f}') if a is not None else '?'}–{_g(b, '{:.3f}') if b is not None else 'end'} s"


def _verdict_line(rep: Mapping[str, Any]) -> str:
    """`VIOLATED (control: 2 intervals) (exit 1)`, `VIOLATED (loop only: 3 intervals after host stalls) (exit 1)`."""
    d = rep.get("verdict_detail") or ""
    return f"{rep['verdict'].upper()}{f' ({d})' if d else ''} (exit {rep['exit_code']})"


def _lost_only_after_loop(rep: Mapping[str, Any]) -> bool:
    env = rep["envelope"]
    return bool(env.get("loop_violations")) and env.get("held_by_control") is True


def _cause(v: Mapping[str, Any]) -> str:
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


def format_report(rep: Mapping[str, Any], limit: int = 6) -> str:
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




def markdown(rep: Mapping[str, Any], figures: Sequence[str], *, not_drawn: str = "",
             thinned_to: int | None = None) -> str:
    """The text of audit.md: the verdict, problems, warnings, the text report, then the figures.

    figures: file names beside audit.md (envelope.png, torque.png, lateness.png); not_drawn: why
    there are none (said in the figures section); thinned_to: the plots' row budget when they were thinned.
    """
    name = PurePath(rep["file"]).name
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
    if not_drawn:
        md += [f"Not drawn: {not_drawn}.", ""]
    if thinned_to is not None and figures:
        md += [f"Plots thinned to about {thinned_to} rows (every tick outside the envelope kept).", ""]
    for f in figures:
        md += [f"![{CAPTIONS[f]}]({f})", "", f"*{CAPTIONS[f]}*", ""]
    return "\n".join(md)


CAPTIONS = {"envelope.png": "s_i inside ±ω_i per joint (joint 0 on top), ψ_i on the right axis; red bands: |s| ≥ ω",
            "torque.png": "torque commands τ_i per joint (joint 0 on top), after the safety layer",
            "lateness.png": "wake-up lateness histogram"}


def run_summary(res: Mapping[str, Any]) -> str:
    """The short summary of a run, from its checks: what `rt-ctrl sim` and `rt-ctrl run` print after the run.

    res is telemetry.checks.check_run's result (or telemetry.audit's report, which holds the same keys).
    Lines, each indented by two spaces: the envelope (held, max |s|/ω, max |ξ| per joint), the
    singularities, each divergence, the shift windows, tracking after t_f against ω_tf/λ, max |τ| and,
    for a run through the recorder, what it dropped. No verdict line: the caller says it.
    """
    def js(vals: Sequence[Any], spec: str = "{:.5g}") -> str:
        return " ".join(_g(v, spec) for v in vals)

    env, trk = res["envelope"], res["tracking"]
    held = {True: "held", False: "VIOLATED", None: "no rows"}[env["held"]]
    lines = [f"  envelope |s| < omega: {held}; max |s|/omega per joint: {js(env['max_ratio_s'], '{:.5f}')}; "
             f"max |xi|: {js(env['max_ratio'], '{:.5f}')}"]
    failed = any(f["kind"] == "fault" for f in res["faults"])
    sing, count = res["singularities"], res["singularity_count"]
    if count:
        lines.append(f"  singularities: {count} (first at t = {sing[0]['t']:.3f} s on joint {sing[0]['joint']})"
                     + ("; control FAILED" if failed else ""))
    else:
        lines.append("  singularities: none")
    for d in (f for f in res["faults"] if f["kind"] == "divergence"):  # the watchdog: a failure without a singularity
        lines.append(f"  divergence at t = {d['t']:.3f} s on joint {d['joint']}: {d['detail']}; control FAILED")
    lines.append(f"  shift windows: {len(res['shift_windows'])}")
    if any(b is not None for b in trk["bound"]):
        lines.append(f"  tracking after t_f: max |e| = {js(trk['max_abs_e_after_tf'])} rad "
                     f"(bound omega_tf/lambda = {js(trk['bound'])})")
    else:
        lines.append("  tracking after t_f: not checked")
    lines.append(f"  max |tau|: {js(res['torque']['max_abs'], '{:.1f}')} N·m")
    tel = res["telemetry"]
    if tel["recorder"]:
        lines.append(f"  telemetry: dropped_rows={tel['dropped_rows'] or 0} "
                     f"dropped_events={tel['dropped_events'] or 0}")
    return "\n".join(lines)
