"""A real-time run killed with SIGKILL: the log is recovered, audited and replayed; no process is left."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from _hostnet import free_port

from telemetry.events import ProducerEnd
from telemetry.mcap_read import read_log

LOOSE = ["--set", "safety.state_timeout_ms=1000", "--set", "safety.command_timeout_ms=1000"]


def start_run(out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "rt_ctrl.cli", "run", "--duration", "60", "--out", str(out),
                             "--set", f'bus.zenoh.listen=["tcp/127.0.0.1:{free_port()}"]', *LOOSE],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)


def wait_rows(out: Path, timeout: float = 40.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if out.exists() and out.stat().st_size > 200_000:
            return
        time.sleep(0.2)
    raise AssertionError("the run wrote no rows")


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rt_ctrl.cli", *args], capture_output=True, text=True, timeout=120)


def test_sigkill_of_every_process_loses_only_the_tail(tmp_path: Path):
    out = tmp_path / "killed.mcap"
    p = start_run(out)
    try:
        wait_rows(out)
        time.sleep(1.0)
        # controller, plant and recorder (its own session) at once: a power cut
        kids = [int(x) for x in subprocess.run(["pgrep", "-P", str(p.pid)], capture_output=True,
                                               text=True).stdout.split()]
        for sig in (signal.SIGSTOP, signal.SIGKILL):  # frozen first: none can finish its file meanwhile
            for pid in [p.pid, *kids]:
                os.kill(pid, sig)
        p.wait(10)
    finally:
        subprocess.run(["pkill", "-KILL", "-s", str(p.pid)], capture_output=True)
    log = read_log(out)
    assert log.truncated
    assert len(log.rows) > 500 and log.rows["t"][-1] > 0.5
    a = cli("audit", str(out), "--json")
    rep = json.loads(a.stdout)
    assert a.returncode == rep["exit_code"] in (0, 1), a.stderr  # audited (not 2, unreadable), by its verdict
    assert rep["truncated"] is True and rep["ticks"] == len(log.rows)
    r = cli("replay", str(out), "--rrd", str(tmp_path / "killed.rrd"))
    assert r.returncode == 0, r.stderr
    assert "truncated" in r.stdout and (tmp_path / "killed.rrd").stat().st_size > 0


def test_sigkill_of_the_controller_the_recorder_closes_the_log(tmp_path: Path):
    out = tmp_path / "ctrl_killed.mcap"
    p = start_run(out)
    try:
        wait_rows(out)
        os.kill(p.pid, signal.SIGKILL)  # the controller only: the recorder notices and finishes the file
        p.wait(10)
        # the plant (same session) follows by its parent-death signal; nothing of the session is left after 5 s
        end = time.monotonic() + 5
        alive = ["?"]
        while time.monotonic() < end and alive:
            alive = subprocess.run(["pgrep", "-s", str(p.pid)], capture_output=True, text=True).stdout.split()
            time.sleep(0.1)
        assert not alive, alive
    finally:
        subprocess.run(["pkill", "-KILL", "-s", str(p.pid)], capture_output=True)
    log = read_log(out)
    assert not log.truncated
    ends = [e for e in log.events if isinstance(e, ProducerEnd)]  # the recorder's record: producer_lost or _stale
    assert ends, [e.kind for e in log.events]
    a = cli("audit", str(out), "--json")
    assert a.returncode == 1, a.stdout + a.stderr  # a lost producer is a fault
    assert ends[0].kind in {f["kind"] for f in json.loads(a.stdout)["faults"]}
