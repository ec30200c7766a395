"""`rt-ctrl record`: a second process records a run's telemetry over Zenoh, row for row, records for records."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from _hostnet import free_port

from telemetry import events, schema
from telemetry.mcap_read import read_log
from telemetry.zenoh_sink import ZenohTelemetrySink


def test_record_over_zenoh_matches_the_runs_own_log(tmp_path: Path):
    ctrl_port, tel_port = free_port(), free_port()
    rec_out, run_out = tmp_path / "rec.mcap", tmp_path / "run.mcap"
    rec = subprocess.Popen([sys.executable, "-m", "rt_ctrl.cli", "record", "--from", f"tcp/127.0.0.1:{tel_port}",
                            "--out", str(rec_out), "--wait", "60"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    time.sleep(1.0)
    run = subprocess.run([sys.executable, "-m", "rt_ctrl.cli", "run", "--duration", "2", "--out", str(run_out),
                          "--set", f'bus.zenoh.listen=["tcp/127.0.0.1:{ctrl_port}"]',
                          "--set", "telemetry.publish=true",
                          "--set", f'telemetry.publish_listen=["tcp/127.0.0.1:{tel_port}"]',
                          "--set", "safety.state_timeout_ms=1000", "--set", "safety.command_timeout_ms=1000"],
                         capture_output=True, text=True, timeout=90)
    out, err = rec.communicate(timeout=60)
    # the verdict (0 held, 1 violations: a loop overrun on a busy VM counts) is the audit's; no fault, no traceback
    assert run.returncode in (0, 1) and "rt-ctrl: fault" not in run.stderr, run.stdout + run.stderr
    assert "Traceback" not in run.stderr
    assert rec.returncode == 0, out + err
    a, b = read_log(run_out), read_log(rec_out)
    assert len(a.rows) > 1000
    assert len(b.rows) == len(a.rows)
    for f in ("t", "tick", "q", "tau", "s", "omega", "lateness_ns"):
        assert np.array_equal(a.rows[f], b.rows[f]), f
    assert b.config_toml == a.config_toml
    assert a.events == b.events  # the same records (the recorder's TelemetryDrop comes after the stream's end)


def test_record_without_a_run_gives_one_line_and_exit_2():
    p = subprocess.run([sys.executable, "-m", "rt_ctrl.cli", "record", "--from", f"tcp/127.0.0.1:{free_port()}",
                        "--no-log", "--wait", "2"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert lines[-1].startswith("rt-ctrl: error:") and "no telemetry" in lines[-1], p.stderr
    assert "Traceback" not in p.stderr


RECORD = """
import json, sys
from telemetry.zenoh_record import record
print(json.dumps(record([sys.argv[1]], "arm", sys.argv[2], wait_s=30, log=lambda m: None)), flush=True)
"""


def test_the_stream_carries_records_and_counts_frames_that_do_not_decode(tmp_path: Path):
    """Rows, records (typed frames, and an older publisher's text-only frame) and a wall-clock start go over Zenoh to
    `record`'s MCAP; a frame that does not decode is counted, and recording goes on."""
    ep, out = f"tcp/127.0.0.1:{free_port()}", tmp_path / "rec.mcap"
    rows = schema.empty_rows(500, 2)
    rows["tick"] = np.arange(500)
    rows["t"] = rows["tick"] * 1e-3
    rows["q"] = rows["t"][:, None] * [1.0, -1.0]
    sent = [events.Shift(0.1, 100, joint=1, window=1, s=0.5, omega=0.75),
            events.Fault(0.2, 200, events.CAUSE_STATE_TIMEOUT, "state timeout: no new state for 21 ms"),
            events.BusCounters.of(0.499, 499, {"accepted": 499, "seq_gaps": 1, "stale": 2})]
    old = events.Overrun(0.3, 300, skipped_to=302, skipped_total=2)  # sent as text only, as before records
    sink = ZenohTelemetrySink(2, "x = 1\n", listen=[ep], wait_s=60.0)
    child = subprocess.Popen([sys.executable, "-c", RECORD, ep, str(out)], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not (sink.tel.matching() and sink.ev.matching()):
            assert time.monotonic() < deadline and child.poll() is None, "the recorder did not subscribe"
            time.sleep(0.05)
        sink.set_wall_start_ns(1_765_000_000_000_000_001)
        sink.write_rows(rows[:250])
        sink.write_event(sent[0])
        sink.write_event(sent[1])
        sink.ev.put(b"\xff\xff\xff")  # not an rtctrl.Event
        bad = schema.event_class()(t=0.25, kind="shift_start", tick=250, topic="shift", record=b"\xff\xff")
        sink.ev.put(bad.SerializeToString())  # a typed frame whose record does not decode
        sink.ev.put(schema.encode_event(old))
        sink.write_rows(rows[250:])
        sink.write_event(sent[2])
        time.sleep(0.5)  # the rows' lower priority: let them land before the stream's end
    finally:
        sink.close()
    res, err = child.communicate(timeout=60)
    assert child.returncode == 0, err
    got = json.loads(res.splitlines()[-1])
    assert got == {"rows": 500, "n_joints": 2, "ended": True, "undecodable_rows": 0, "undecodable_events": 2,
                   "sink_faults": []}
    log = read_log(out)
    assert np.array_equal(log.rows["q"], rows["q"]) and log.config_toml == "x = 1\n"
    assert log.events == [sent[0], sent[1], old, sent[2]]
    assert log.wall_start_ns == 1_765_000_000_000_000_001
