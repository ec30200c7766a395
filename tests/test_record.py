"""`rt-ctrl record`: a second process records a run's telemetry over Zenoh, row for row."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from _hostnet import free_port

from telemetry.mcap_read import read_log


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
    assert {e["kind"] for e in a.events} <= {e["kind"] for e in b.events} | {"log_start"}


def test_record_without_a_run_gives_one_line_and_exit_2():
    p = subprocess.run([sys.executable, "-m", "rt_ctrl.cli", "record", "--from", f"tcp/127.0.0.1:{free_port()}",
                        "--no-log", "--wait", "2"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert lines[-1].startswith("rt-ctrl: error:") and "no telemetry" in lines[-1], p.stderr
    assert "Traceback" not in p.stderr
