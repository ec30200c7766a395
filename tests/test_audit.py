"""`rt-ctrl audit`: verdicts and exit codes on real logs, truncated and unreadable files, the report directory."""

from __future__ import annotations

import argparse
import json
import math
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _procs import run_cli
from mcap.writer import Writer

from telemetry import audit, checks, events, report
from telemetry.events import (
    BusCounters,
    Divergence,
    Event,
    Fault,
    LoopSummary,
    Note,
    Overrun,
    ProducerEnd,
    TelemetryDrop,
)
from telemetry.mcap_read import RunLog, read_log
from telemetry.mcap_sink import McapSink

REPO = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data"


def _audit_cmd() -> list[str]:
    """`rt-ctrl audit` once the CLI has the command, else `python -m telemetry.audit`."""
    from rt_ctrl.cli import build_parser

    subs = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    exe = shutil.which("rt-ctrl")
    if exe and subs and "audit" in subs[0].choices:
        return [exe, "audit"]
    return [sys.executable, "-m", "telemetry.audit"]


AUDIT = _audit_cmd()


def run_audit(*args: str | Path) -> subprocess.CompletedProcess:
    return subprocess.run([*AUDIT, *map(str, args)], capture_output=True, text=True, timeout=60, cwd=REPO)


def sim(out: Path, *args: str) -> Path:
    exe = shutil.which("rt-ctrl")
    cmd = [exe] if exe else [sys.executable, "-m", "rt_ctrl.cli"]
    r = subprocess.run([*cmd, "sim", *args, "--out", str(out), "--quiet"], capture_output=True, text=True,
                       timeout=120)
    assert out.exists(), r.stderr
    return out


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("audit")
    return {
        "held": sim(d / "held.mcap", "--preset", "paper-case1", "--duration", "4"),
        "fail": sim(d / "fail.mcap", "--preset", "paper-case2", "--controller", "tppc", "--duration", "13"),
        "literal": sim(d / "literal.mcap", "--preset", "paper-case1", "--controller", "nfppc", "--duration", "4"),
    }


def rewrite(log: RunLog, path: Path, rows: np.ndarray | None = None, extra_events: list[Event] | None = None,
            chunk_size: int = 4 * 1024 * 1024, batch: int = 500) -> Path:
    """Write a log's rows and event records again with McapSink (small chunks: many recovery points)."""
    rows = log.rows if rows is None else rows
    info = {k: v for k, v in log.info.items() if k not in ("version", "format_version", "n_joints", "time")}
    evs = sorted([*log.events, *(extra_events or [])], key=lambda e: e.tick)
    with McapSink(path, log.n_joints, log.config_toml, info, chunk_size=chunk_size, fsync=False) as sink:
        k = 0
        for a in range(0, len(rows), batch):
            while k < len(evs) and evs[k].tick < a + batch:
                sink.write_event(evs[k])
                k += 1
            sink.write_rows(rows[a:a + batch])
        for e in evs[k:]:
            sink.write_event(e)
    return path


END = (3.999, 3999)  # t (s) and tick of the closing records of the 4 s logs


def get(rep: dict, dotted: str):
    node = rep
    for part in dotted.split("."):
        node = node[part]
    return node


CONTRACT_KEYS = ("ticks", "duration_s", "truncated", "envelope.held", "envelope.max_ratio", "envelope.violations",
               "singularities", "shift_windows", "loop.overruns", "loop.lateness_us.p50", "loop.lateness_us.p99",
               "loop.lateness_us.p999", "loop.lateness_us.max", "bus.seq_gaps", "bus.crc_errors",
               "tracking.max_abs_e_after_tf", "verdict", "problems")


# -- verdicts on real runs ---------------------------------------------------------


def test_held_run_exits_0_with_the_contract_keys(logs: dict[str, Path]) -> None:
    r = run_audit(logs["held"], "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    rep = json.loads(r.stdout)
    for key in CONTRACT_KEYS:
        get(rep, key)  # present (KeyError otherwise)
    assert rep["verdict"] == "held" and rep["problems"] == [] and rep["exit_code"] == 0
    assert rep["ticks"] == 4000 and math.isclose(rep["duration_s"], 4.0)
    assert rep["truncated"] is False
    env = rep["envelope"]
    assert env["held"] is True and env["xi_held"] is True and env["violations"] == []
    assert len(env["max_ratio"]) == 2 and all(0 < x < 1 for x in env["max_ratio"])
    assert all(x < 1 for x in env["max_ratio_s"])
    assert all(m <= x for m, x in zip(env["max_ratio"], env["max_ratio_s"]))  # |xi| = psi|s|/omega <= |s|/omega
    assert rep["singularities"] == [] and rep["faults"] == []
    assert rep["shift_windows_source"] == "events" and rep["shift_windows"]
    for w in rep["shift_windows"]:  # a window still open when the log ends has no end
        assert w["joint"] in (0, 1) and w["t_start"] < (rep["duration_s"] if w["t_end"] is None else w["t_end"])
    trk = rep["tracking"]
    assert trk["checked"] and trk["bound"] == [pytest.approx(0.03 / 20.0)] * 2
    assert all(0 < e <= b for e, b in zip(trk["max_abs_e_after_tf"], trk["bound"]))
    assert rep["loop"]["overruns"] == 0 and rep["loop"]["measured"] is False
    assert rep["bus"]["present"] is False and rep["bus"]["seq_gaps"] is None
    # the human report
    r = run_audit(logs["held"])
    assert r.returncode == 0 and "HELD (exit 0)" in r.stdout and "not timed" in r.stdout
    assert "Traceback" not in r.stderr


def test_tppc_burst_run_exits_1_with_singularities_at_12_s(logs: dict[str, Path]) -> None:
    r = run_audit(logs["fail"], "--json")
    assert r.returncode == 1, r.stdout + r.stderr
    rep = json.loads(r.stdout)
    assert rep["verdict"] == "violated" and rep["exit_code"] == 1
    assert rep["envelope"]["held"] is False and rep["envelope"]["xi_held"] is False
    sing = rep["singularities"]
    assert sing and all(12.0 <= s["t"] < 12.1 for s in sing)
    assert {s["joint"] for s in sing} == {0, 1}
    assert rep["envelope"]["violations"][0]["t_start"] == pytest.approx(sing[0]["t"])
    assert any(f["kind"] == "fault" for f in rep["faults"])
    assert any(p.startswith("singularity") for p in rep["problems"])
    assert any(p.startswith("envelope") for p in rep["problems"])
    r = run_audit(logs["fail"])
    assert r.returncode == 1 and "VIOLATED" in r.stdout and "12.01" in r.stdout
    # joints numbered from 0 in the text, as in the JSON: the first singularity is on joint 0
    assert sing[0]["joint"] == 0
    assert f"t = {sing[0]['t']:.4f} s  joint 0" in r.stdout and "on joint 0" in r.stdout
    header = next(line for line in r.stdout.splitlines() if line.startswith("envelope "))
    assert header.split()[1:] == ["joint", "0", "joint", "1"]
    assert "joint 2" not in r.stdout


def test_literal_nfppc_on_case1_exits_1(logs: dict[str, Path]) -> None:
    r = run_audit(logs["literal"])
    assert r.returncode == 1, r.stdout + r.stderr
    rep = audit.audit(logs["literal"])
    assert rep["run"]["controller"] == "nfppc"
    assert not rep["envelope"]["held"] and rep["singularity_count"] > 0
    assert rep["tracking"]["within_bound"] == [False, False]


def test_main_is_usable_in_process(logs: dict[str, Path], capsys: pytest.CaptureFixture) -> None:
    assert audit.main([str(logs["held"]), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["verdict"] == "held"
    assert audit.run(logs["fail"]) == 1
    assert "VERDICT     VIOLATED" in capsys.readouterr().out


# -- logs written before typed events: the same verdict as before -----------------------

OLD_LOGS = ("old_sim_case1", "old_sim_nfppc_250hz", "old_run")
# What this change adds to the report of an old log: keys under these paths (zero-valued counters
# that the old text left out; what the reader says of the file's events).
ADDED = {"": {"joint_limits"},  # a URDF robot's limit excursions (none in these logs: an empty list)
         "recovery.integrity": {"event_source", "undecodable_events"},
         "bus.counters": set(checks.BUS_REJECT_KINDS) | {"resyncs", "seq_gaps", "accepted"},
         "bus.plant.counters": set(checks.BUS_REJECT_KINDS) | {"resyncs", "seq_gaps", "accepted"}}


def same_but_added(old: object, new: object, where: str = "") -> list[str]:
    """Where new differs from old, other than the keys ADDED allows."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = [f"{where}.{k}: gone" for k in old if k not in new]
        out += [f"{where}.{k}: added" for k in new if k not in old and k not in ADDED.get(where.lstrip("."), ())]
        for k in old.keys() & new.keys():
            out += same_but_added(old[k], new[k], f"{where}.{k}")
        return out
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        return [d for i, (a, b) in enumerate(zip(old, new)) for d in same_but_added(a, b, f"{where}[{i}]")]
    return [] if old == new else [f"{where}: {old!r} -> {new!r}"]


@pytest.mark.parametrize("name", OLD_LOGS)
def test_old_logs_audit_as_before(name: str) -> None:
    """The report of a log written before typed events (its events only the text of /events) equals what the
    audit said of it before this change (tests/data/<name>.audit.json and .txt, saved then)."""
    path = DATA / f"{name}.mcap"
    want = json.loads((DATA / f"{name}.audit.json").read_text())
    rep = audit.audit(path)
    assert rep["recovery"]["integrity"]["event_source"] == "text"  # an old log: events read through from_text
    assert rep["verdict"] == want["verdict"] and rep["exit_code"] == want["exit_code"]
    assert same_but_added(want, {k: v for k, v in rep.items() if k != "file"}) == []
    text = audit.format_report(rep)
    assert text.split("\n", 1)[1] == (DATA / f"{name}.audit.txt").read_text()


def test_old_logs_key_numbers() -> None:
    """The numbers each old log is there for, said once more by hand (not from the saved reports)."""
    case1, nfppc, run = (audit.audit(DATA / f"{n}.mcap") for n in OLD_LOGS)
    assert case1["verdict"] == "held" and case1["ticks"] == 400 and case1["event_counts"] == {
        "shift_end": 1, "shift_start": 1}
    assert case1["shift_windows"] == [{"joint": 0, "t_start": 0.307, "t_end": 0.37, "open": False, "window": 1}]
    assert nfppc["verdict_detail"] == "control: 2 intervals; 2 other problems"
    assert [(s["t"], s["joint"]) for s in nfppc["singularities"]] == [(0.356, 0), (0.648, 1)]
    assert [(w["joint"], w["window"], w["open"]) for w in nfppc["shift_windows"]] == [(0, 1, True), (1, 1, True)]
    assert nfppc["faults"] == [{"t": 0.356, "tick": 89, "kind": "fault", "joint": -1,
                                "detail": "singularity: safe torque latched for the rest of the run"}]
    lp, bus = run["loop"], run["bus"]
    assert (lp["source"], lp["overruns"], lp["skipped"], lp["no_new_state"], lp["loop_ticks"]) == (
        "loop_summary", 1, 1, 72, 299)
    assert (bus["kind"], bus["accepted"], bus["seq_gaps"], bus["rejected"]) == ("zenoh", 296, 2, 0)
    assert (bus["plant"]["accepted"], bus["plant"]["seq_gaps"]) == (298, 2)
    assert run["telemetry"] == {"recorder": True, "dropped_rows": 0, "dropped_events": 0, "end": "closed"}
    assert run["problems"] == ["loop: 1 overrun(s), 1 tick(s) skipped, first at t = 0.0020 s"]
    assert run["verdict_detail"] == "envelope held; 1 other problem"


# -- the checks on records in memory, and the run summary -----------------------------------


def test_checks_in_memory_are_the_audits(logs: dict[str, Path]) -> None:
    """check_run on a run's rows and records (what sim/run hold in memory) gives the audit's verdict and problems."""
    for which in ("held", "fail"):
        log = read_log(logs[which])
        res = checks.check_run(log.rows, log.events, log.config_toml, info=log.info)
        rep = audit.audit_log(log)
        assert (res["verdict"], res["exit_code"]) == (rep["verdict"], rep["exit_code"]) == (
            ("held", 0) if which == "held" else ("violated", 1))
        assert res["problems"] == rep["problems"] and res["envelope"] == rep["envelope"]
        assert report.run_summary(res) == report.run_summary(rep)


def test_run_summary_of_a_sim_run(logs: dict[str, Path]) -> None:
    log = read_log(logs["held"])
    res = checks.check_run(log.rows, log.events, log.config_toml, info=log.info)
    env, trk = res["envelope"], res["tracking"]
    lines = report.run_summary(res).split("\n")
    assert lines[0] == ("  envelope |s| < omega: held; max |s|/omega per joint: "
                        f"{env['max_ratio_s'][0]:.5f} {env['max_ratio_s'][1]:.5f}; "
                        f"max |xi|: {env['max_ratio'][0]:.5f} {env['max_ratio'][1]:.5f}")
    assert lines[1:3] == ["  singularities: none", f"  shift windows: {len(res['shift_windows'])}"]
    assert res["shift_windows"] and lines[3] == (
        f"  tracking after t_f: max |e| = {trk['max_abs_e_after_tf'][0]:.5g} {trk['max_abs_e_after_tf'][1]:.5g} rad "
        "(bound omega_tf/lambda = 0.0015 0.0015)")
    tau = res["torque"]["max_abs"]
    assert lines[4:] == [f"  max |tau|: {tau[0]:.1f} {tau[1]:.1f} N·m"]
    failed = report.run_summary(audit.audit(DATA / "old_sim_nfppc_250hz.mcap")).split("\n")
    assert failed[1] == "  singularities: 2 (first at t = 0.356 s on joint 0); control FAILED"
    assert failed[3] == "  tracking after t_f: max |e| = n/a n/a rad (bound omega_tf/lambda = 0.0015 0.0015)"
    rt = report.run_summary(audit.audit(DATA / "old_run.mcap")).split("\n")
    assert rt[-1] == "  telemetry: dropped_rows=0 dropped_events=0"
    div = Divergence(1.165, 1165, joint=0, reason="ratio", value=13.94, limit=10.0, ticks=50, duration_ms=50.0)
    res = checks.check_run(log.rows, [*log.events, div], log.config_toml)
    assert ("  divergence at t = 1.165 s on joint 0: reason=ratio |s|/omega=13.94 > 10 for 50 ms (50 ticks); "
            "control FAILED") in report.run_summary(res).split("\n")


def test_every_fault_kind_is_a_fault_record() -> None:
    kinds = {Fault(0, 0).kind, events.PlantNonfinite(0, 0).kind, Divergence(0, 0).kind,
             ProducerEnd(0, 0).kind, ProducerEnd(0, 0, stale=True).kind}
    assert kinds == set(audit.FAULT_KINDS) == set(checks.FAULT_KINDS)
    assert all(isinstance(events.from_text(0, 0, k, -1, "x"), checks.FAULT_RECORDS) for k in audit.FAULT_KINDS)


# -- the rules, on real rows with events added ---------------------------------------


def test_bus_and_loop_counters_come_from_their_records(logs: dict[str, Path], tmp_path: Path) -> None:
    log = read_log(logs["held"])
    bus = BusCounters(*END, accepted=4000, seq_gaps=3, corrupt=2, stale=1, foreign=5, resyncs=1)
    ok = rewrite(log, tmp_path / "ok.mcap", extra_events=[
        bus, LoopSummary(*END, overruns=0, skipped=0, stalls=0, no_new_state=4, ticks=4000),
        TelemetryDrop(*END, dropped_rows=0, dropped_events=0)])
    rep = audit.audit(ok)
    assert rep["verdict"] == "held", rep["problems"]
    b = rep["bus"]
    assert b["present"] and b["seq_gaps"] == 3 and b["crc_errors"] == 2 and b["accepted"] == 4000
    assert b["rejected"] == 8 and b["counters"]["foreign"] == 5  # every rejection counts, foreign traffic too
    assert b["rejected_by_kind"] == {k: {"corrupt": 2, "stale": 1, "foreign": 5}.get(k, 0)
                                     for k in audit.BUS_REJECT_KINDS}
    assert b["counters"] == bus.counters() and b["counters"]["resyncs"] == 1  # a resync is an accepted frame
    assert b["plant"]["present"] is False and b["plant"]["rejected"] is None
    assert rep["loop"]["source"] == "loop_summary" and rep["loop"]["no_new_state"] == 4
    assert rep["telemetry"]["recorder"] and rep["telemetry"]["dropped_rows"] == 0
    assert "bus: seq_gaps=3, foreign=5, corrupt=2, stale=1 (dropped and counted, never applied)" in rep["warnings"]

    late = rewrite(log, tmp_path / "late.mcap", extra_events=[
        Overrun(1.0, 1000, skipped_to=1002, skipped_total=2),
        LoopSummary(*END, overruns=1, skipped=2, stalls=1, no_new_state=0, ticks=3998)])
    rep = audit.audit(late)
    assert rep["verdict"] == "violated" and rep["loop"]["overruns"] == 1 and rep["loop"]["skipped"] == 2
    assert rep["problems"] == ["loop: 1 overrun(s), 2 tick(s) skipped, first at t = 1.0000 s"]
    # without the summary (a cut run) the overrun events count
    cut = rewrite(log, tmp_path / "cut.mcap", extra_events=[Overrun(1.0, 1000, skipped_to=1002, skipped_total=2)])
    rep = audit.audit(cut)
    assert rep["loop"]["overruns"] == 1 and rep["loop"]["source"] == "overrun events" and rep["exit_code"] == 1
    assert rep["loop"]["skipped"] == 2  # Overrun.skipped_total of the last one


def test_rejections_by_kind_from_both_ends(logs: dict[str, Path], tmp_path: Path) -> None:
    """BusCounters of the controller's port and of the plant's, from the link layer's counters."""
    from rt_link.base import REJECT_KINDS, Counters

    assert set(audit.BUS_REJECT_KINDS) == {*REJECT_KINDS, "foreign"}  # the audit knows every kind the ports count
    ctrl, plant = Counters(), Counters()
    ctrl.accepted, ctrl.seq_gaps, ctrl.foreign = 3990, 1, 7
    ctrl.rejected.update(auth=12, implausible=3, seq_jump=2)
    plant.accepted = 3995
    plant.rejected.update(auth=40, corrupt=1, seq_jump=5, stale=2)
    log = read_log(logs["held"])
    p = rewrite(log, tmp_path / "both.mcap", extra_events=[BusCounters.of(*END, ctrl.as_dict(), "controller"),
                                                           BusCounters.of(*END, plant.as_dict(), "plant")])
    rep = audit.audit(p)
    assert rep["verdict"] == "held"  # rejections are informational: they were dropped, never applied
    b = rep["bus"]
    assert b["accepted"] == 3990 and b["seq_gaps"] == 1 and b["crc_errors"] == 0 and b["rejected"] == 24
    assert {k: v for k, v in b["rejected_by_kind"].items() if v} == {"auth": 12, "implausible": 3, "seq_jump": 2,
                                                                     "foreign": 7}
    pb = b["plant"]
    assert pb["present"] and pb["accepted"] == 3995 and pb["crc_errors"] == 1 and pb["rejected"] == 48
    assert {k: v for k, v in pb["rejected_by_kind"].items() if v} == {"auth": 40, "corrupt": 1, "seq_jump": 5,
                                                                      "stale": 2}
    assert set(pb["rejected_by_kind"]) == set(audit.BUS_REJECT_KINDS)
    assert any(w.startswith("plant bus: ") and "auth=40" in w for w in rep["warnings"])
    text = run_audit(p).stdout
    assert "rejected: auth 12, implausible 3, seq_jump 2, foreign 7" in text
    assert ("plant       accepted 3995, seq gaps 0, crc errors 1, rejected 48 "
            "(corrupt 1, auth 40, stale 2, seq_jump 5)") in text


def test_a_log_shorter_than_run_duration_is_said(logs: dict[str, Path], tmp_path: Path) -> None:
    log = read_log(logs["held"])  # run.duration = 4 s, 4000 rows
    rep = audit.audit(logs["held"])
    assert rep["expected_duration_s"] == 4.0 and rep["short_by_s"] == 0.0
    assert not any(w.startswith("log shorter") for w in rep["warnings"])
    short = rewrite(log, tmp_path / "short.mcap", rows=log.rows[:2500])  # a whole file: the recorder stopped early
    rep = audit.audit(short)
    assert rep["verdict"] == "held" and not rep["truncated"] and not rep["damaged"]  # informational
    assert rep["short_by_s"] == pytest.approx(1.5)
    assert ("log shorter than the run: its rows span 2.500 s of run.duration = 4 s, 1.500 s (37.5 %) short "
            "(the run ended early or its recorder stopped)") in rep["warnings"]
    assert "  short       1.500 s shorter than run.duration = 4 s" in audit.format_report(rep)
    lost = rewrite(log, tmp_path / "lost.mcap", rows=log.rows[:2500],
                   extra_events=[ProducerEnd(2.499, 2499, pid=1)])
    rep = audit.audit(lost)
    assert rep["verdict"] == "violated" and any("(the run stopped at a producer_lost event)" in w
                                                for w in rep["warnings"])
    no_duration = rewrite(RunLog(**{**log.__dict__, "config_toml": "[run]\nrate_hz = 1000.0\n"}),
                          tmp_path / "nodur.mcap", rows=log.rows[:2500])
    rep = audit.audit(no_duration)
    assert rep["expected_duration_s"] is None and rep["short_by_s"] is None


def test_a_damaged_chunk_makes_the_verdict_damaged(logs: dict[str, Path], tmp_path: Path) -> None:
    from mcap.reader import make_reader

    log = read_log(logs["held"])
    p = rewrite(log, tmp_path / "small.mcap", chunk_size=64 * 1024)
    with open(p, "rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    c = chunks[len(chunks) // 2]
    data = bytearray(p.read_bytes())
    data[c.chunk_start_offset + c.chunk_length // 2] ^= 0x20
    p.write_bytes(bytes(data))
    r = run_audit(p)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.startswith(f"rt-ctrl audit: {p}: damaged: 1 chunk lost (") and r.stderr.count("\n") == 1
    assert "VERDICT     DAMAGED (1 chunk lost (" in r.stdout and "on what was recovered: HELD" in r.stdout
    assert "data section CRC mismatch; summary CRC ok" in r.stdout
    rep = json.loads(run_audit(p, "--json").stdout)
    lost = rep["recovery"]["damage"][0]
    assert rep["verdict"] == "damaged" and rep["exit_code"] == 2 and rep["recovered_verdict"] == "held"
    assert rep["ticks"] == 4000 - lost["rows_lost"] and rep["tick_gaps"] == lost["rows_lost"] > 0
    assert lost["t_start"] == pytest.approx(c.message_start_time / 1e9)
    assert lost["t_end"] == pytest.approx(c.message_end_time / 1e9)


def test_drops_warn_and_faults_fail(logs: dict[str, Path], tmp_path: Path) -> None:
    log = read_log(logs["held"])
    rows = np.delete(log.rows, np.s_[1000:1100])
    p = rewrite(log, tmp_path / "drop.mcap", rows=rows,
                extra_events=[TelemetryDrop(*END, dropped_rows=100, dropped_events=0)])
    rep = audit.audit(p)
    assert rep["verdict"] == "held" and rep["tick_gaps"] == 100 and rep["telemetry"]["dropped_rows"] == 100
    assert any("dropped" in w for w in rep["warnings"])
    p = rewrite(log, tmp_path / "lost.mcap", extra_events=[ProducerEnd(*END, pid=1)])
    rep = audit.audit(p)
    assert rep["verdict"] == "violated" and rep["faults"][0]["kind"] == "producer_lost"


def test_singularity_events_cover_dropped_rows(logs: dict[str, Path], tmp_path: Path) -> None:
    log = read_log(logs["fail"])
    rows = log.rows[(log.rows["t"] < 12.0) | (log.rows["t"] > 12.1)]  # the ring dropped the burst's rows
    rep = audit.audit(rewrite(log, tmp_path / "gap.mcap", rows=rows,
                              extra_events=[TelemetryDrop(13.0, 13000, dropped_rows=100)]))
    first = rep["singularities"][0]
    assert first["source"] == "event" and first["t"] == pytest.approx(12.015)
    assert rep["verdict"] == "violated" and rep["tick_gaps"] == len(log.rows) - len(rows)


def test_nonfinite_values_are_violations_and_json_stays_strict(logs: dict[str, Path], tmp_path: Path) -> None:
    log = read_log(logs["held"])
    rows = log.rows.copy()
    rows["s"][2500, 1] = np.nan
    rows["xi"][2500, 1] = np.nan
    rows["tau"][2500, 1] = np.inf
    r = run_audit(rewrite(log, tmp_path / "nan.mcap", rows=rows), "--json")
    assert r.returncode == 1
    rep = json.loads(r.stdout, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert rep["envelope"]["held"] is False and rep["envelope"]["violation_ticks"] == [0, 1]
    assert rep["torque"]["nonfinite_ticks"] == [0, 1]
    assert any(p.startswith("torque") for p in rep["problems"])


def test_tracking_bound_is_checked_against_the_config(logs: dict[str, Path], tmp_path: Path) -> None:
    log = read_log(logs["held"])
    tight = log.config_toml.replace("omega_tf = 0.03", "omega_tf = 0.001")
    assert tight != log.config_toml
    log.config_toml = tight
    rep = audit.audit(rewrite(log, tmp_path / "tight.mcap"))
    assert rep["tracking"]["bound"] == [pytest.approx(0.001 / 20)] * 2
    assert rep["tracking"]["within_bound"] == [False, False] and rep["verdict"] == "violated"
    log.config_toml = ""
    rep = audit.audit(rewrite(log, tmp_path / "noconf.mcap"))
    assert rep["tracking"]["checked"] is False and rep["verdict"] == "held" and rep["notes"]


def test_back_to_back_shift_windows_come_from_events(logs: dict[str, Path]) -> None:
    rep = audit.audit(logs["literal"])  # the literal law reopens a window on the tick the last one ends
    assert rep["shift_windows_source"] == "events"
    j0 = [w for w in rep["shift_windows"] if w["joint"] == 0]
    assert len(j0) >= 2 and j0[0]["t_end"] == pytest.approx(j0[1]["t_start"])
    assert j0[-1]["open"] is True and j0[-1]["t_end"] is None
    from telemetry import metrics

    assert len(metrics.shift_windows(read_log(logs["literal"]).rows)) < len(rep["shift_windows"])


# -- truncated files ---------------------------------------------------------------


def test_truncated_logs_are_recovered_and_audited(logs: dict[str, Path], tmp_path: Path) -> None:
    multi = rewrite(read_log(logs["fail"]), tmp_path / "multi.mcap", chunk_size=32 * 1024)
    data = multi.read_bytes()
    seen = []
    for frac in (0.02, 0.1, 0.5, 0.9, 0.97, 0.999):
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        r = run_audit(cut, "--json")
        assert r.returncode in (0, 1), r.stderr
        rep = json.loads(r.stdout)
        assert rep["truncated"] is True and rep["recovery"]["detail"]
        rec = rep["recovery"]
        assert 0 < rec["rows_recovered"] == rep["ticks"] and 0 < rec["bytes_recovered"] <= rec["file_size"]
        assert rep["exit_code"] == (1 if rep["singularity_count"] or rep["tracking"]["within_bound"][0] is False
                                    else 0) == r.returncode
        assert any(w.startswith("log truncated") for w in rep["warnings"])
        seen.append((rep["ticks"], r.returncode))
    assert [t for t, _ in seen] == sorted(t for t, _ in seen)
    assert seen[0][0] < 1000 and seen[-1] == (13000, 1)
    assert seen[0][1] == 0  # the first 0.1 s of the run held
    r = run_audit(tmp_path / "cut.mcap")
    assert "TRUNCATED" in r.stdout


def test_a_cut_with_nothing_recoverable_exits_2(logs: dict[str, Path], tmp_path: Path) -> None:
    data = logs["held"].read_bytes()  # a cut inside the first chunk of rows leaves no rows
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:20_000])
    r = run_audit(cut)
    assert r.returncode == 2 and r.stdout == ""
    assert "no telemetry rows" in r.stderr and "nothing recoverable" in r.stderr
    assert r.stderr.count("\n") == 1


# -- unreadable ----------------------------------------------------------------------


def _foreign(path: Path) -> Path:
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("geometry.Pose", "jsonschema", b'{"type": "object"}')
        cid = w.register_channel("/pose", "json", sid)
        for i in range(20):
            w.add_message(cid, i, json.dumps({"x": i}).encode(), i, i)
        w.finish()
    return path


@pytest.mark.parametrize("kind, words", [
    ("empty", "empty file"), ("garbage", "not an MCAP"), ("foreign", "not an rt-ctrl log"),
    ("directory", "directory"), ("missing", "cannot open"), ("no_rows", "no telemetry rows"),
])
def test_unreadable_inputs_exit_2_with_one_line(tmp_path: Path, kind: str, words: str) -> None:
    path = tmp_path / f"{kind}.mcap"
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "garbage":
        path.write_bytes(bytes(range(256)) * 8)
    elif kind == "foreign":
        _foreign(path)
    elif kind == "directory":
        path.mkdir()
    elif kind == "no_rows":
        with McapSink(path, 2, "[run]\nrate_hz = 1000.0\n", fsync=False):
            pass
    r = run_audit(path)
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stdout == ""
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("rt-ctrl audit: ") and words in r.stderr
    assert "Traceback" not in r.stderr
    r = run_audit(path, "--json")
    assert r.returncode == 2 and json.loads(r.stdout)["verdict"] == "unreadable"


def test_bad_arguments_exit_2(tmp_path: Path) -> None:
    r = run_audit()
    assert r.returncode == 2 and "Traceback" not in r.stderr


# -- report directory -----------------------------------------------------------------


@pytest.mark.parametrize("which", ["held", "fail"])
def test_report_dir_has_markdown_and_figures(logs: dict[str, Path], tmp_path: Path, which: str) -> None:
    out = tmp_path / "report" / which
    r = run_audit(logs[which], "--report", out, "--json")
    assert r.returncode == (0 if which == "held" else 1), r.stderr
    rep = json.loads(r.stdout)
    names = {"audit.md", "envelope.png", "torque.png", "lateness.png"}
    assert {Path(p).name for p in rep["report_files"]} == names
    for name in names:
        f = out / name
        assert f.stat().st_size > 1000 or (name == "audit.md" and f.stat().st_size > 200), name
        if name.endswith(".png"):
            assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "audit.md").read_text()
    assert rep["verdict"].upper() in md and "![" in md and "envelope.png" in md


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) from the PNG's IHDR chunk."""
    data = path.read_bytes()[:24]
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR", path
    return struct.unpack(">II", data[16:24])


def test_report_figures_are_large_enough_to_read(logs: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "big"
    r = run_audit(logs["fail"], "--report", out)
    assert r.returncode == 1, r.stderr
    for name, min_h in (("envelope.png", 600), ("torque.png", 600), ("lateness.png", 200)):
        w, h = png_size(out / name)
        assert w >= 1000 and h >= min_h, (name, w, h)
    # and read back as an image (matplotlib is installed where this runs)
    image = pytest.importorskip("matplotlib.image")
    assert image.imread(out / "envelope.png").shape[:2] == png_size(out / "envelope.png")[::-1]
    md = (out / "audit.md").read_text()
    assert "joint 0" in md and "joint 2" not in md


NO_MATPLOTLIB = """
import sys
sys.modules["matplotlib"] = None  # `import matplotlib` now raises ImportError, as when it is not installed
from rt_ctrl.cli import main
code = main(sys.argv[1:])
assert sys.modules["matplotlib"] is None, "something imported matplotlib"
sys.exit(code)
"""


def run_without_matplotlib(*args: str | Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", NO_MATPLOTLIB, *map(str, args)], capture_output=True, text=True,
                          timeout=120, cwd=REPO)


def test_audit_without_matplotlib(logs: dict[str, Path], tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-c", "import sys; sys.modules['matplotlib'] = None; "
                        "import telemetry.audit, telemetry.plots; print('ok')"],
                       capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 0 and r.stdout == "ok\n", r.stderr
    # the audit alone does not need it
    r = run_without_matplotlib("audit", logs["fail"])
    assert r.returncode == 1 and "VERDICT     VIOLATED" in r.stdout and r.stderr == "", r.stderr
    r = run_without_matplotlib("audit", logs["held"], "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["verdict"] == "held", r.stderr
    # --report: the audit runs and audit.md is written, the figures are not; one line, exit 2
    out = tmp_path / "nomp"
    r = run_without_matplotlib("audit", logs["fail"], "--report", out)
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr == (f"rt-ctrl audit: error: the audit report's figures need matplotlib: "
                        f"pip install 'rt-ctrl[plots]' ({out / 'audit.md'} written without them)\n")
    assert "VERDICT     VIOLATED" in r.stdout and "Traceback" not in r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["audit.md"]
    md = (out / "audit.md").read_text()
    assert "**Verdict: VIOLATED**" in md and "rt-ctrl[plots]" in md and "![" not in md
    r = run_without_matplotlib("audit", logs["held"], "--report", tmp_path / "nomp-json", "--json")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "rt-ctrl[plots]" in r.stderr
    rep = json.loads(r.stdout)
    assert rep["verdict"] == "held" and rep["exit_code"] == 0 and "rt-ctrl[plots]" in rep["report_error"]
    assert [Path(p).name for p in rep["report_files"]] == ["audit.md"]


def test_tools_without_matplotlib_say_so_before_running(tmp_path: Path) -> None:
    for tool, what in (("reproduce.py", "the reproduction figures"), ("fragility.py", "the fragility maps")):
        code = ("import runpy, sys; sys.modules['matplotlib'] = None; "
                f"sys.argv = ['{tool}', '--out', {str(tmp_path)!r}]; "
                f"runpy.run_path({str(REPO / 'tools' / tool)!r}, run_name='__main__')")
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=REPO)
        assert r.returncode == 2, r.stderr
        assert r.stderr == f"{tool}: error: {what} need matplotlib: pip install 'rt-ctrl[plots]'\n"
    assert list(tmp_path.iterdir()) == []  # refused before running anything


def test_unwritable_report_dir_exits_2(logs: dict[str, Path], tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = run_audit(logs["held"], "--report", blocker / "sub")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr


def test_docs_list_every_violation_rule() -> None:
    text = (REPO / "docs" / "audit.md").read_text()
    assert "DESIGN" not in text  # the docs stand alone
    for rule in audit.VIOLATION_RULES:
        assert f"| `{rule}` |" in text, rule
    for kind in audit.FAULT_KINDS:
        assert f"`{kind}`" in text


@pytest.mark.slow
def test_real_time_run_has_loop_timing_and_bus_counters(tmp_path: Path) -> None:
    out = tmp_path / "rt.mcap"
    run = run_cli(["run", "--preset", "paper-case1", "--duration", "0.5", "--out", out, "--quiet"], cwd=tmp_path)
    # 0 held, 1 violated (host stalls can cause overruns); a crash (70, a signal, no log) fails the test
    assert run.returncode in (0, 1) and "  verdict: " in run.stdout, run.stdout + run.stderr
    assert out.exists() and "Traceback" not in run.stderr, run.stderr
    r = run_audit(out, "--json")
    rep = json.loads(r.stdout)
    assert r.returncode == rep["exit_code"] == run.returncode, r.stderr  # the run's verdict is the audit's
    assert rep["run"]["mode"] == "run" and rep["loop"]["measured"] is True
    assert rep["loop"]["source"] == "loop_summary" and rep["loop"]["lateness_us"]["max"] > 0
    assert rep["bus"]["present"] is True and rep["bus"]["accepted"] > 0 and rep["bus"]["seq_gaps"] is not None
    plant = rep["bus"]["plant"]  # the plant's own counters, from the launcher's plant_bus_counters event
    assert plant["present"] is True and plant["accepted"] > 0 and set(plant["rejected_by_kind"]) >= {"auth", "seq_jump"}
    assert rep["recovery"]["integrity"]["data_section_crc"] == "ok" and rep["expected_duration_s"] == 0.5
    assert rep["telemetry"]["recorder"] is True
    env = rep["envelope"]  # whatever this host did: every interval is attributed, and the counts add up
    assert env["control_violations"] + env["loop_violations"] == env["violations_total"]
    assert isinstance(env["held_by_control"], bool)
    for v in env["violations"]:
        assert v["cause"] in ("loop", "control")
        assert {"max_state_age_us", "skipped_ticks", "stall", "reasons", "window_ticks"} <= set(v["loop_evidence"])


# -- why the envelope was lost: the loop or the control --------------------------------


@pytest.fixture(scope="module")
def burst(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """NF-PPC-ED on case 2: s leaves the envelope during the 160 N·m burst (no singularity), lock-step."""
    return sim(tmp_path_factory.mktemp("cause") / "burst.mcap", "--preset", "paper-case2", "--duration", "13")


def _first_onset(log: RunLog) -> int:
    """Row index (= tick) of the first violation's first tick."""
    with np.errstate(invalid="ignore", divide="ignore"):
        bad = ~(np.abs(log.rows["s"]) / log.rows["omega"] < 1.0).all(axis=1)
    return int(np.flatnonzero(bad)[0])


def test_a_lock_step_violation_is_the_controls(burst: Path) -> None:
    r = run_audit(burst, "--json")
    assert r.returncode == 1, r.stdout + r.stderr
    rep = json.loads(r.stdout)
    env = rep["envelope"]
    assert rep["singularity_count"] == 0 and rep["loop"]["measured"] is False
    assert env["violations_total"] == 2 and all(12.0 < v["t_start"] < 12.05 for v in env["violations"])
    assert [v["cause"] for v in env["violations"]] == ["control", "control"]
    assert env["control_violations"] == 2 and env["loop_violations"] == 0 and env["held_by_control"] is False
    ev = env["violations"][0]["loop_evidence"]
    assert ev["skipped_ticks"] == 0 and ev["stall"] is False and ev["max_state_age_us"] is None
    assert ev["window_ticks"] == [env["violations"][0]["tick_start"] - audit.LOOP_WINDOW_PERIODS,
                                  env["violations"][0]["tick_start"]]
    # the two other problems: |e| after t_f above ω_Tf/Λ on both joints during the burst
    assert rep["verdict"] == "violated" and rep["verdict_detail"] == "control: 2 intervals; 2 other problems"
    assert sum(p.startswith("tracking:") for p in rep["problems"]) == 2
    assert any(p.startswith("envelope:") and "(control: 1)" in p for p in rep["problems"])
    r = run_audit(burst)
    assert r.returncode == 1 and "VERDICT     VIOLATED (control: 2 intervals; 2 other problems) (exit 1)" in r.stdout
    assert "held by the control" not in r.stdout


def test_tppc_singularity_is_the_controls(logs: dict[str, Path]) -> None:
    rep = audit.audit(logs["fail"])
    assert rep["envelope"]["violations"] and {v["cause"] for v in rep["envelope"]["violations"]} == {"control"}
    assert rep["envelope"]["held_by_control"] is False and rep["verdict_detail"].startswith("control: ")


def test_a_violation_after_a_state_age_gap_is_the_loops(burst: Path, tmp_path: Path) -> None:
    log = read_log(burst)
    a = _first_onset(log)
    rows = log.rows.copy()
    rows["state_age_ns"][a - 2] = 100_000_000  # the controller acted on a 100 ms old state two ticks before
    rep = audit.audit(rewrite(log, tmp_path / "stale.mcap", rows=rows))
    env = rep["envelope"]
    assert [v["cause"] for v in env["violations"]] == ["loop", "loop"]  # both joints start at tick a
    ev = env["violations"][0]["loop_evidence"]
    assert ev["max_state_age_us"] == pytest.approx(100_000.0) and ev["stale_ticks"] == 1
    assert ev["reasons"] == ["stale states"] and ev["stall"] is False and ev["skipped_ticks"] == 0
    assert env["loop_violations"] == 2 and env["control_violations"] == 0 and env["held_by_control"] is True
    # still exit 1 (the envelope was not held), but the verdict says whose it was
    assert rep["exit_code"] == 1  # the two other problems: tracking during the burst, as above
    assert rep["verdict_detail"] == "loop only: 2 intervals after stale states; 2 other problems"
    assert any("(all after loop faults)" in p for p in rep["problems"])


def test_a_violation_after_skipped_ticks_and_a_stall_is_the_loops(burst: Path, tmp_path: Path) -> None:
    log = read_log(burst)
    a = _first_onset(log)
    # ticks a-5 .. a-3 skipped (the overrunning tick a-6 is outside the window, its event too), then a
    # 6 ms late wake-up on tick a-2: a host stall (above rt.stall_periods = 5 periods at 1 kHz)
    rows = log.rows.copy()
    rows["lateness_ns"][a - 2] = 6_000_000
    rows = np.delete(rows, np.s_[a - 5:a - 2])
    overrun = Overrun((a - 6) / 1000, a - 6, skipped_to=a - 2, skipped_total=3)
    p = rewrite(log, tmp_path / "skip.mcap", rows=rows, extra_events=[overrun])
    r = run_audit(p, "--json")
    assert r.returncode == 1
    rep = json.loads(r.stdout)
    assert rep["tick_gaps"] == 3 and rep["loop"]["overruns"] == 1
    env = rep["envelope"]
    assert {v["cause"] for v in env["violations"]} == {"loop"}
    ev0 = env["violations"][0]["loop_evidence"]
    assert ev0["skipped_ticks"] == 3 and ev0["stall"] is True and ev0["events"] == []
    assert ev0["reasons"] == ["host stalls", "skipped ticks"] and ev0["max_lateness_us"] == pytest.approx(6000.0)
    assert env["held_by_control"] is True
    # other problems: the overrun, and tracking during the burst on both joints
    assert rep["verdict_detail"] == "loop only: 2 intervals after host stalls, skipped ticks; 3 other problems"
    r = run_audit(p)
    assert "VERDICT     VIOLATED (loop only: 2 intervals after host stalls, skipped ticks; 3 other problems) " \
           "(exit 1)" in r.stdout
    assert "the envelope was held by the control; lost only after loop faults" in r.stdout
    assert "loop (host stalls, skipped ticks; 3 tick(s) skipped" in r.stdout


LOOP_RECORDS = [  # (record at t, tick; the reason the evidence gives)
    (lambda t, k: Overrun(t, k, skipped_to=k + 2, skipped_total=1), "overruns"),
    (lambda t, k: ProducerEnd(t, k, pid=7, stale=True, stale_s=2.0), "a stalled controller"),
    (lambda t, k: Fault(t, k, events.CAUSE_STATE_TIMEOUT, "plant state timeout: no new state for 101.0 ms"),
     "a state timeout"),
    # kinds only older logs have: Note records, handled as before
    (lambda t, k: Note(t, k, "stale_state", -1, "state 120 ms old"), "stale states"),
    (lambda t, k: Note(t, k, "host_stall", -1, "woke 7 ms late"), "host stalls"),
    (lambda t, k: Note(t, k, "watchdog", -1, "no new state for 50 ms"), "a state timeout"),
]


@pytest.mark.parametrize("make, reason", LOOP_RECORDS)
def test_loop_events_in_the_window_make_it_the_loops(burst: Path, tmp_path: Path, make, reason: str) -> None:
    log = read_log(burst)
    a = _first_onset(log)
    rec = make((a - 1) / 1000, a - 1)
    rep = audit.audit(rewrite(log, tmp_path / "ev.mcap", extra_events=[rec]))
    v = rep["envelope"]["violations"][0]
    assert v["cause"] == "loop" and v["loop_evidence"]["events"] == [rec.kind]
    assert v["loop_evidence"]["reasons"] == [reason]


@pytest.mark.parametrize("rec", [Fault(0.0, 0, events.CAUSE_DIVERGENCE, "divergence: safe torque latched"),
                                 Fault(0.0, 0, events.CAUSE_BUS, "bus error in recv_state: gone"),
                                 Note(0.0, 0, "watchdog_trip", -1, "command timeout")])
def test_faults_that_are_not_a_stopped_state_leave_it_the_controls(burst: Path, rec: Event) -> None:
    """Only a state timeout (Fault.cause, or an older log's watchdog text) is loop evidence."""
    log = read_log(burst)
    a = _first_onset(log)
    import dataclasses

    rec = dataclasses.replace(rec, t=(a - 1) / 1000, tick=a - 1)
    res = checks.check_run(log.rows, [*log.events, rec], log.config_toml, info=log.info)
    assert res["envelope"]["violations"][0]["cause"] == "control"


def test_loop_problems_before_the_window_leave_it_the_controls(burst: Path, tmp_path: Path) -> None:
    log = read_log(burst)
    a = _first_onset(log)
    K = audit.LOOP_WINDOW_PERIODS
    rows = log.rows.copy()
    rows["state_age_ns"][a - K - 1] = 100_000_000  # one tick before the window
    rows["lateness_ns"][a - K - 1] = 100_000_000
    rows = np.delete(rows, np.s_[a - K - 4:a - K - 1])  # the first row after the gap is outside the window too
    ovr = Overrun((a - K - 5) / 1000, a - K - 5, skipped_to=a - K - 1, skipped_total=3)
    rep = audit.audit(rewrite(log, tmp_path / "early.mcap", rows=rows, extra_events=[ovr]))
    assert {v["cause"] for v in rep["envelope"]["violations"]} == {"control"}
    assert rep["envelope"]["held_by_control"] is False
    # the same gap ending on the window's first tick is in it
    rows = np.delete(log.rows, np.s_[a - K - 3:a - K])
    rep = audit.audit(rewrite(log, tmp_path / "edge.mcap", rows=rows))
    assert {v["cause"] for v in rep["envelope"]["violations"]} == {"loop"}
    assert rep["envelope"]["violations"][0]["loop_evidence"]["skipped_ticks"] == 3


def test_a_state_age_offset_is_not_staleness(burst: Path, tmp_path: Path) -> None:
    """Over a bus between hosts the plant's stamp is another clock: a constant age is a baseline."""
    log = read_log(burst)
    rows = log.rows.copy()
    rows["state_age_ns"] = 7_000_000_000 + 250_000
    rep = audit.audit(rewrite(log, tmp_path / "offset.mcap", rows=rows))
    assert rep["loop"]["measured"] is True
    assert {v["cause"] for v in rep["envelope"]["violations"]} == {"control"}
    a = _first_onset(log)
    rows["state_age_ns"][a] += 2_000_000  # two periods older than usual on the first tick: stale
    rep = audit.audit(rewrite(log, tmp_path / "offset2.mcap", rows=rows))
    assert {v["cause"] for v in rep["envelope"]["violations"]} == {"loop"}


def test_divergence_events_are_faults(logs: dict[str, Path], tmp_path: Path) -> None:
    log = read_log(logs["held"])
    div = Divergence(2.0, 2000, joint=1, reason="ratio", value=13.94, limit=10.0, ticks=50, duration_ms=50.0)
    detail = "reason=ratio |s|/omega=13.94 > 10 for 50 ms (50 ticks)"
    assert div.detail == detail
    p = rewrite(log, tmp_path / "div.mcap", extra_events=[div])
    r = run_audit(p, "--json")
    assert r.returncode == 1
    rep = json.loads(r.stdout)
    assert rep["faults"] == [{"t": 2.0, "tick": 2000, "kind": "divergence", "joint": 1, "detail": detail}]
    assert rep["problems"] == [f"divergence at t = 2.0000 s: {detail}"]
    assert rep["envelope"]["held_by_control"] is True and rep["verdict_detail"] == "envelope held; 1 other problem"
    assert f"divergence: {detail}" in run_audit(p).stdout
