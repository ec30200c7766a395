"""The nodes across real processes: lock-step identity over Zenoh, faults, a short real-time run."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from rt_ctrl.config import load_config
from rt_ctrl.launch import lockstep_over_bus
from rt_ctrl.node import wall_offset_ns
from rt_ctrl.sim import build, simulate
from telemetry.mcap_read import read_log

FIELDS = ("t", "q", "dq", "q_ref", "dq_ref", "s", "omega", "psi", "xi", "eps", "tau", "singular", "shifting")
# Generous watchdogs for tests on a shared 2-core VM: they assert outcomes, not timing.
LOOSE = ["--set", "safety.state_timeout_ms=1000", "--set", "safety.command_timeout_ms=1000"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bus_args(port: int) -> list[str]:
    return ["--set", f'bus.zenoh.listen=["tcp/127.0.0.1:{port}"]']


def rtctrl(*args: str) -> list[str]:
    return [sys.executable, "-m", "rt_ctrl.cli", *args]


def test_lockstep_over_zenoh_is_bit_identical_to_in_process(tmp_path: Path):
    port = free_port()
    a, b = tmp_path / "inproc.mcap", tmp_path / "zenoh.mcap"
    common = ["--preset", "paper-case2", "--set", "run.duration=12.2", "--quiet", *bus_args(port)]
    r1 = subprocess.run(rtctrl("sim", *common, "--out", str(a)), capture_output=True, text=True, timeout=60)
    r2 = subprocess.run(rtctrl("sim", "--bus", "zenoh", *common, "--out", str(b)), capture_output=True, text=True,
                        timeout=120)
    assert r1.returncode == 0, r1.stderr
    assert r2.returncode == 0, r2.stderr
    la, lb = read_log(a), read_log(b)
    assert len(la.rows) == len(lb.rows) == 12200
    for f in FIELDS:
        assert np.array_equal(la.rows[f], lb.rows[f], equal_nan=True), f
    # the burst at 12 s is in the compared span, and the control events agree too (the bus run
    # adds its closing bus_counters / loop_summary records)
    bus_only = {"bus_counters", "loop_summary"}
    assert [(e["tick"], e["kind"], e["joint"]) for e in la.events] == \
           [(e["tick"], e["kind"], e["joint"]) for e in lb.events if e["kind"] not in bus_only]
    assert {"bus_counters", "loop_summary"} <= {e["kind"] for e in lb.events}
    assert la.wall_start_ns is not None and lb.wall_start_ns is not None  # both record when they started


def test_lockstep_over_the_inproc_port_matches_simulate():
    cfg = load_config("paper-case1", duration=1.0)
    br = lockstep_over_bus(cfg, "inproc", None)
    ref = simulate(build(load_config("paper-case1", duration=1.0))).rows
    assert br.rows is not None and len(br.rows) == len(ref) == 1000
    for f in FIELDS:
        assert np.array_equal(br.rows[f], ref[f]), f
    assert br.counters["accepted"] == 1000


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()
    return [int(x) for x in out]


def _plant_child(pid: int) -> int:
    for c in _children(pid):
        try:
            cmd = Path(f"/proc/{c}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"plant" in cmd:
            return c
    raise AssertionError("no plant child process")


def test_wall_offset_pairs_the_wall_reading_with_the_tightest_monotonic_bracket():
    # mono, wall, mono per try: brackets 10, 4 (the winner) and 6 ns wide
    mono = iter([100, 110, 200, 204, 300, 306]).__next__
    wall = iter([1_000_105, 1_000_203, 1_000_304]).__next__
    assert wall_offset_ns(wall, mono, tries=3) == (1_000_203 - 202, 2)


def test_short_realtime_run_end_to_end(tmp_path: Path):
    out = tmp_path / "rt.mcap"
    before = time.time_ns()
    p = subprocess.run(rtctrl("run", "--duration", "2", "--out", str(out), *LOOSE, *bus_args(free_port())),
                       capture_output=True, text=True, timeout=90)
    after = time.time_ns()
    assert p.returncode == 0, p.stdout + p.stderr
    assert "loop: wake-up lateness" in p.stdout and "bus:" in p.stdout
    log = read_log(out)
    assert not log.truncated
    # the loop ran to the duration; every executed tick is logged unless dropped
    assert log.rows["t"][-1] > 1.9
    assert len(log.rows) > 1000
    assert np.isfinite(log.rows["tau"]).all()
    assert (log.rows["lateness_ns"] >= 0).all()
    # t is the controller's tick time, exactly tick·dt (skipped ticks leave gaps, never repeats)
    tick = log.rows["tick"]
    assert np.array_equal(log.rows["t"], tick * (1 / 1000.0))
    assert (np.diff(tick) > 0).all()
    assert tick[-1] < 2000  # ends at run.ticks (the last ticks may have been skipped)
    # the wall-clock time of tick 0 (the loop started inside the command's run)
    assert log.wall_start_ns is not None and before < log.wall_start_ns < after
    assert "clock" not in {e["kind"] for e in log.events}
    assert all(e["t"] == e["tick"] * (1 / 1000.0) for e in log.events), log.events


def test_plant_killed_controller_faults_with_one_line(tmp_path: Path):
    out = tmp_path / "kill.mcap"
    p = subprocess.Popen(rtctrl("run", "--duration", "60", "--out", str(out), *bus_args(free_port()),
                                "--set", "safety.state_timeout_ms=50"),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        plant = None
        while time.monotonic() < deadline and plant is None:
            time.sleep(0.5)
            with contextlib.suppress(AssertionError):
                plant = _plant_child(p.pid)
        assert plant is not None
        time.sleep(2.0)  # running
        t_kill = time.monotonic()
        os.kill(plant, signal.SIGKILL)
        rc = p.wait(timeout=20)
        took = time.monotonic() - t_kill
        err = p.stderr.read()
    finally:
        if p.poll() is None:
            p.kill()
    assert rc == 1, err
    lines = [ln for ln in err.splitlines() if ln.startswith("rt-ctrl: fault:")]
    assert len(lines) == 1 and "plant state timeout" in lines[0], err
    assert took < 10
    log = read_log(out)
    assert any(e["kind"] == "fault" for e in log.events)


def test_controller_killed_plant_holds_safe_torque():
    port = free_port()
    plant = subprocess.Popen(rtctrl("plant", *bus_args(port), "--set", "safety.command_timeout_ms=50"),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ctrl = subprocess.Popen(rtctrl("ctrl", "--duration", "60", "--no-log", *bus_args(port), *LOOSE),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(6.0)
        assert ctrl.poll() is None and plant.poll() is None
        ctrl.kill()
        ctrl.wait(10)
        time.sleep(1.5)
        plant.send_signal(signal.SIGTERM)
        plant.wait(10)
        err = plant.stderr.read()
    finally:
        for proc in (plant, ctrl):
            if proc.poll() is None:
                proc.kill()
    assert "holding the safe torque" in err, err
    assert "watchdog trips" in err


def test_garbage_from_a_third_process_is_counted_and_the_run_goes_on(tmp_path: Path):
    port = free_port()
    out = tmp_path / "g.mcap"
    run = subprocess.Popen(rtctrl("run", "--duration", "4", "--out", str(out), *LOOSE, *bus_args(port)),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(2.0)
    inj = subprocess.run([sys.executable, str(Path(__file__).with_name("_zenoh_peer.py")), "inject",
                          f"tcp/127.0.0.1:{port}", "arm", "2"], capture_output=True, text=True, timeout=60)
    out_s, err = run.communicate(timeout=90)
    assert run.returncode == 0, out_s + err
    assert inj.returncode == 0, inj.stderr
    bus = [ln for ln in out_s.splitlines() if ln.strip().startswith("bus:")][0]
    assert "rejected 0 " not in bus, bus


def test_a_stale_or_lagging_state_is_used_at_its_own_time() -> None:
    from rt_ctrl.node import state_time

    dt = 1e-3
    assert state_time(10, 110, 100, dt) == 10 * dt  # fresh: state 110 answers tick 10
    assert state_time(10, 109, 100, dt) == 9 * dt  # one period stale
    assert state_time(10, 105, 100, dt) == 5 * dt  # a plant that fell 5 periods behind
    assert state_time(10, 111, 100, dt) == 10 * dt  # never ahead of the tick
    assert state_time(0, 100, 100, dt) == 0.0
