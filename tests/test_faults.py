"""Faults leave nothing behind and are never silent (issue 9, item 3).

Process tests: `rt-ctrl run` (real Zenoh, real plant and recorder processes, real MCAP) with kill -9
of the controller, the plant, the recorder and the whole process group, SIGSTOP/SIGCONT of each,
and a full disk (a tiny tmpfs in a private mount namespace, and RLIMIT_FSIZE). Each checks: no
process of the run left 5 s after it ended (by pid and by process group), no silent end (the
fault is named and the status is non-zero), the log readable afterwards. Unit tests: the plant's
timeouts on an injected clock, the fault assessment, leftovers of dead runs, the run's private dir,
the per-run security wiring.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import resource
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from _hostnet import free_port
from _sim_clock import SimClock

from plant_emulator.node import (
    BUS_ERROR,
    NO_CONTROLLER,
    ORPHANED,
    PERIOD_LIMIT,
    REPORT_FD_ENV,
    SIGNALLED,
    STOPPED,
    PlantReport,
    main_exit,
    run_paced,
    write_report,
)
from rt_ctrl.config import load_config
from rt_ctrl.launch import (
    RunScope,
    clean_stale,
    lockstep_over_bus,
    plant_faults,
    recorder_faults,
    run_configs,
    stale_run_dirs,
)
from rt_ctrl.run import build_plant
from rt_link.base import CTRL_STOPPING, CmdMsg, FramePolicy
from rt_link.rt import StopFlag
from telemetry import events
from telemetry.mcap_read import read_log
from telemetry.ring import MAGIC, SHM_DIR, W_PRODUCER_PID, ShmRing, ring_name, stale_rings
from telemetry.sinks import FanSink

REPO = Path(__file__).resolve().parents[1]
DUR = "2"
HANG_S = 90  # hang protection only; nothing below asserts a duration


def run_args(out: Path, *sets: str, duration: str = DUR) -> list[str]:
    args = [sys.executable, "-m", "rt_ctrl.cli", "run", "--duration", duration, "--out", str(out),
            "--set", "rt.enabled=false", "--set", f'bus.zenoh.listen=["tcp/127.0.0.1:{free_port()}"]',
            "--set", "safety.state_timeout_ms=1000", "--set", "safety.command_timeout_ms=1000"]
    for s in sets:
        args += ["--set", s]
    return args


def dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def gone(pid: int) -> bool:
    """True when pid no longer runs (no such process, or a zombie nobody reaped yet)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            st = fh.read()
    except FileNotFoundError:
        return True
    return st[st.rfind(b")") + 2:][:1] in (b"Z", b"X")


def children(pid: int) -> list[int]:
    out: list[int] = []
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{tid}/children") as fh:
                out += [int(x) for x in fh.read().split()]
    except OSError:
        pass
    return out


def cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return fh.read().replace(b"\0", b" ").decode("utf-8", "replace")
    except OSError:
        return ""


def group_members(pgids: set[int]) -> list[int]:
    """Live processes whose process group is one of pgids."""
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat", "rb") as fh:
                st = fh.read()
        except OSError:
            continue
        rest = st[st.rfind(b")") + 2:].split()
        if rest[0] not in (b"Z", b"X") and int(rest[2]) in pgids:
            out.append(int(d))
    return out


class Run:
    """One `rt-ctrl run` in its own session (process group = its pid), with its children found by pid."""

    def __init__(self, out: Path, *sets: str, env: dict[str, str] | None = None, preexec=None,
                 duration: str = DUR) -> None:
        self.out = out
        self.p = subprocess.Popen(run_args(out, *sets, duration=duration), stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True, start_new_session=True, env=env,
                                  preexec_fn=preexec)
        self.plant = self.recorder = 0
        self.pids: set[int] = {self.p.pid}
        self.output = ""

    def wait_running(self, size: int = 30_000) -> None:
        """Until the log has rows and both children are up (hang guard only)."""
        end = time.monotonic() + HANG_S
        while time.monotonic() < end:
            kids = children(self.p.pid)
            self.pids.update(kids)
            for k in kids:
                c = cmdline(k)
                if "rt_ctrl.cli plant" in c:
                    self.plant = k
                elif "telemetry.recorder" in c:
                    self.recorder = k
            if self.plant and self.recorder and self.out.exists() and self.out.stat().st_size > size:
                return
            if self.p.poll() is not None:
                raise AssertionError(f"the run ended early: {self.p.communicate()}")
            time.sleep(0.05)
        raise AssertionError("the run did not start")

    def finish(self) -> int:
        o, e = self.p.communicate(timeout=HANG_S)
        self.output = o + e
        return self.p.returncode

    def assert_nothing_left(self) -> None:
        """Every process of the run gone within 5 s: by pid, and by process group (its own and the recorder's)."""
        groups = {self.p.pid} | ({self.recorder} if self.recorder else set())
        end = time.monotonic() + 5.0
        while time.monotonic() < end:
            left = [p for p in self.pids if not gone(p)] + group_members(groups)
            if not left:
                return
            time.sleep(0.05)
        raise AssertionError(f"processes left 5 s after the run: {sorted(set(left))} {[cmdline(p) for p in left]}")

    def kill_all(self) -> None:
        for p in self.pids:
            if not gone(p):
                os.kill(p, signal.SIGKILL)


@pytest.fixture
def runs():
    made: list[Run] = []
    yield made
    for r in made:
        r.kill_all()
        if r.p.poll() is None:
            r.p.wait(10)


def start(runs: list[Run], out: Path, *sets: str, **kw) -> Run:
    r = Run(out, *sets, **kw)
    runs.append(r)
    r.wait_running()
    return r


def leftovers(pid: int, tmp: str) -> tuple[list[str], list[str]]:
    rings = [n for n in os.listdir(SHM_DIR) if n.startswith(f"rtctrl-{pid}-")]
    dirs = [n for n in os.listdir(tmp) if n.startswith(f"rtctrl-{pid}-")]
    return rings, dirs


# -- kill -9 -----------------------------------------------------------------------------------


def test_kill9_controller_the_plant_follows_and_the_recorder_closes_the_log(tmp_path: Path, runs) -> None:
    r = start(runs, tmp_path / "c.mcap")
    os.kill(r.p.pid, signal.SIGKILL)
    assert r.finish() == -signal.SIGKILL
    r.assert_nothing_left()  # the plant by its parent-death signal, the recorder on its own
    assert "plant: controller gone: its process died (parent-death signal)" in r.output, r.output
    log = read_log(r.out)
    assert not log.truncated and len(log.rows) > 100
    assert "producer_lost" in {e.kind for e in log.events}


def test_kill9_plant_is_a_fault_named_in_one_line(tmp_path: Path, runs) -> None:
    r = start(runs, tmp_path / "p.mcap")
    os.kill(r.plant, signal.SIGKILL)
    assert r.finish() == 1, r.output
    r.assert_nothing_left()
    lines = [ln for ln in r.output.splitlines() if ln.startswith("rt-ctrl: fault:")]
    assert len(lines) == 1, r.output
    assert "plant state timeout" in lines[0] and "plant process killed by SIGKILL" in lines[0], lines
    log = read_log(r.out)
    assert not log.truncated
    faults = [e for e in log.events if isinstance(e, events.Fault)]
    assert any(f.cause == events.CAUSE_STATE_TIMEOUT for f in faults), faults
    assert any(f.cause == events.CAUSE_PLANT and "SIGKILL" in f.message for f in faults), faults


def test_kill9_recorder_the_control_goes_on_and_the_run_fails(tmp_path: Path, runs) -> None:
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    r = start(runs, tmp_path / "r.mcap", env=dict(os.environ, TMPDIR=str(tmp)))
    os.kill(r.recorder, signal.SIGKILL)
    assert r.finish() == 1, r.output
    r.assert_nothing_left()
    assert "the control goes on to the end" in r.output  # said during the run
    assert "recorder killed by SIGKILL" in r.output, r.output  # and as the run's fault
    assert "duration reached" in r.output  # the loop ran to its end
    log = read_log(r.out)  # cut where the recorder died, recovered
    assert log.truncated and len(log.rows) > 100
    assert leftovers(r.p.pid, str(tmp)) == ([], [])  # the controller still cleaned up


def test_kill9_process_group_leaves_what_the_next_start_removes(tmp_path: Path, runs) -> None:
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = dict(os.environ, TMPDIR=str(tmp))
    r = start(runs, tmp_path / "g.mcap", env=env)
    os.killpg(r.p.pid, signal.SIGKILL)  # controller, plant and resource tracker; the recorder has its own session
    rings, dirs = leftovers(r.p.pid, str(tmp))
    assert r.finish() == -signal.SIGKILL
    r.assert_nothing_left()
    assert len(rings) == 1 and len(dirs) == 1, (rings, dirs)  # SIGKILL runs no cleanup
    log = read_log(r.out)  # the recorder saw its producer go and finished the file
    assert not log.truncated and "producer_lost" in {e.kind for e in log.events}
    nxt = subprocess.run([sys.executable, "-m", "rt_ctrl.cli", "sim", "--bus", "can", "--duration", "0.05",
                          "--no-log"], capture_output=True, text=True, timeout=HANG_S, env=env)
    assert "Traceback" not in nxt.stderr, nxt.stderr
    said = [ln for ln in nxt.stderr.splitlines() if "removed what killed runs left behind" in ln]
    assert len(said) == 1, nxt.stderr
    assert leftovers(r.p.pid, str(tmp)) == ([], [])


# -- SIGSTOP / SIGCONT ----------------------------------------------------------------------------


def pause(pid: int, seconds: float) -> None:
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(pid, signal.SIGCONT)


def test_sigstop_controller_trips_the_plants_watchdog_a_fault(tmp_path: Path, runs) -> None:
    r = start(runs, tmp_path / "sc.mcap", "safety.command_timeout_ms=200", "safety.orphan_hold_s=30")
    pause(r.p.pid, 1.5)
    assert r.finish() == 1, r.output
    r.assert_nothing_left()
    assert "holding the safe torque" in r.output and "plant watchdog: 1 trip(s)" in r.output, r.output
    # the watchdog, not a sequence lockout: after the stall both receivers take the senders' new seqs (within
    # the window, or by re-anchoring, whose first frame is counted as a seq_jump: one per re-anchoring at most)
    assert "commands are back" in r.output and "state timeout" not in r.output, r.output
    log = read_log(r.out)
    assert not log.truncated
    kinds = [e.kind for e in log.events]
    assert "plant_summary" in kinds and any(isinstance(e, events.Fault) and e.cause == events.CAUSE_PLANT
                                            and "plant watchdog" in e.message for e in log.events), kinds
    counters = [e for e in log.events if isinstance(e, events.BusCounters)]
    assert sorted(c.side for c in counters) == ["controller", "plant"], counters
    assert all(c.seq_jump <= c.resyncs for c in counters), counters


def test_sigstop_controller_beyond_the_hold_the_plant_leaves_by_itself(tmp_path: Path, runs) -> None:
    r = start(runs, tmp_path / "so.mcap", "safety.command_timeout_ms=200", "safety.orphan_hold_s=0.5")
    os.kill(r.p.pid, signal.SIGSTOP)
    try:
        end = time.monotonic() + 20  # the plant ends after 0.2 s + 0.5 s of silence (hang guard only)
        while not gone(r.plant) and time.monotonic() < end:
            time.sleep(0.05)
        assert gone(r.plant), "the plant outlived a stopped controller"
    finally:
        os.kill(r.p.pid, signal.SIGCONT)
    assert r.finish() == 1, r.output
    r.assert_nothing_left()
    assert "plant: controller gone: no command for" in r.output, r.output
    lines = [ln for ln in r.output.splitlines() if ln.startswith("rt-ctrl: fault:")]
    assert any("plant exited with status 1: controller gone" in ln for ln in lines), r.output
    assert not read_log(r.out).truncated


def test_sigstop_plant_the_controller_faults_on_the_state_timeout(tmp_path: Path, runs) -> None:
    r = start(runs, tmp_path / "sp.mcap", "safety.state_timeout_ms=200")
    pause(r.plant, 1.5)
    assert r.finish() == 1, r.output
    r.assert_nothing_left()
    assert "plant state timeout" in r.output, r.output
    log = read_log(r.out)
    assert not log.truncated and any(e.kind == "fault" for e in log.events)


def test_sigstop_recorder_loses_nothing(tmp_path: Path, runs) -> None:
    r = start(runs, tmp_path / "sr.mcap")
    pause(r.recorder, 1.5)
    r.finish()
    r.assert_nothing_left()
    assert "recorder" not in "\n".join(ln for ln in r.output.splitlines() if "fault" in ln), r.output
    log = read_log(r.out)
    assert not log.truncated
    ticks = log.rows["tick"]
    summary = [e for e in log.events if isinstance(e, events.LoopSummary)][-1]
    assert len(ticks) == summary.ticks  # every tick the loop ran
    drops = [e for e in log.events if isinstance(e, events.TelemetryDrop)]
    assert [(d.dropped_rows, d.dropped_events) for d in drops] == [(0, 0)]
    kinds = {e.kind for e in log.events}
    assert {"plant_bus_counters", "plant_summary"} <= kinds


# -- a full disk -----------------------------------------------------------------------------------


@pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("unshare"), reason="mounting a tmpfs needs root and unshare")
def test_disk_full_on_a_tiny_tmpfs_is_a_fault_and_the_log_reads_back(tmp_path: Path) -> None:
    mnt, copy = tmp_path / "mnt", tmp_path / "copy.mcap"
    mnt.mkdir()
    args = " ".join(f"'{a}'" for a in run_args(mnt / "log.mcap"))
    script = (f"mount -t tmpfs -o size=128k tmpfs '{mnt}' || exit 99; {args}; rc=$?; "
              f"cp '{mnt}/log.mcap' '{copy}'; exit $rc")
    p = subprocess.run(["unshare", "-m", "--propagation", "private", "sh", "-c", script], capture_output=True,
                       text=True, timeout=HANG_S)
    if p.returncode == 99:
        pytest.skip(f"cannot mount a tmpfs here: {p.stderr.strip()}")
    out = p.stdout + p.stderr
    assert p.returncode == 1, out
    assert "disk full" in out and "ENOSPC" in out, out
    assert "Traceback" not in out
    log = read_log(copy)
    assert log.truncated and len(log.rows) > 0


def test_disk_full_by_rlimit_fsize_is_a_fault_and_the_log_reads_back(tmp_path: Path, runs) -> None:
    # 128 kB above the ring's shared memory (64 rows and the event queue), well below an 8 s log (about
    # 175 kB a second): the log hits it after about 4 s of rows, so a busy host that skips ticks still fills it
    ring = ShmRing.create(2, capacity=64)
    try:
        limit = os.stat(f"{SHM_DIR}/{ring.name}").st_size + 128_000
    finally:
        ring.close()

    def small_files() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    r = Run(tmp_path / "f.mcap", "telemetry.ring_capacity=64", preexec=small_files, duration="8")
    runs.append(r)
    assert r.finish() == 1, r.output
    r.assert_nothing_left()
    assert "disk full" in r.output and "EFBIG" in r.output, r.output
    assert "Traceback" not in r.output
    log = read_log(r.out)
    assert log.truncated and len(log.rows) > 0


# -- the plant alone -------------------------------------------------------------------------------


def test_a_plant_without_a_controller_leaves_after_the_startup_timeout() -> None:
    p = subprocess.run([sys.executable, "-m", "rt_ctrl.cli", "plant", "--set", "rt.enabled=false",
                        "--set", "bus.zenoh.auth=none", "--set", "run.startup_timeout_s=1",
                        "--set", f'bus.zenoh.listen=["tcp/127.0.0.1:{free_port()}"]'],
                       capture_output=True, text=True, timeout=HANG_S)
    assert p.returncode == 1, p.stderr
    assert "no command within 1 s of the start" in p.stderr, p.stderr
    assert "not authenticated" in p.stderr  # auth = "none" is said once
    assert "Traceback" not in p.stderr


class _Sim:
    """Simulated CLOCK_MONOTONIC and a plant port whose controller answers for `answer` periods."""

    def __init__(self, answer: int = 0, stop_at: int | None = None, jump_at: int | None = None) -> None:
        self.now = 10**12
        self.answer, self.stop_at, self.jump_at = answer, stop_at, jump_at
        self.k = 0
        self.states = 0
        self.counters = None

    def send_state(self, st) -> None:
        self.states += 1
        self.k = st.seq
        if self.jump_at is not None and st.seq == self.jump_at:
            self.now += 10 * 10**9  # the whole host paused 10 s

    def poll_cmd(self, out: CmdMsg) -> bool:
        if self.stop_at is not None and self.k >= self.stop_at:
            out.flags = CTRL_STOPPING
            return True
        if self.k < self.answer:
            out.tau[:] = 0.0
            out.seq = out.state_seq = self.k
            out.flags = 0
            return True
        return False


def paced(sim: _Sim, **kw) -> PlantReport:
    cfg = load_config("paper-case1", [], duration=1.0)
    # the real RateClock on simulated time: its now() is also the clock of the watchdog and the timeouts
    return run_paced(build_plant(cfg), sim, 1000.0, 0.7, 50.0, np.zeros(2), lambda rate: SimClock(rate, sim),
                     max_periods=kw.pop("max_periods", 100_000), log=lambda m: None, stop=StopFlag(), **kw)


def test_plant_leaves_after_the_orphan_hold() -> None:
    rep = paced(_Sim(answer=100), orphan_hold_s=0.2, startup_timeout_s=5.0)
    assert rep.status == ORPHANED and rep.exit_code() == 1
    # exact on simulated time: 100 answered (periods 0-99), the watchdog trips at period 150 (51 ms and 50 quiet
    # periods after the last command), holds the safe torque for 0.2 s and leaves at period 350
    assert rep.watchdog_trips == 1 and rep.watchdog_periods == 201 and rep.periods == 350
    assert "held the safe torque for 0.2 s" in rep.exit_reason


def test_plant_leaves_when_no_first_command_comes() -> None:
    rep = paced(_Sim(answer=0), orphan_hold_s=0.2, startup_timeout_s=0.5)
    assert rep.status == NO_CONTROLLER and rep.exit_code() == 1 and rep.commands == 0
    assert rep.periods == 500 and "no command within 0.5 s" in rep.exit_reason  # 0.5 s and 500 periods


def test_a_host_pause_alone_is_not_a_missing_controller() -> None:
    # 10 s of wall time pass in one period: the timeouts also need as many periods of the loop
    rep = paced(_Sim(answer=0, jump_at=5), startup_timeout_s=0.5)
    assert rep.status == NO_CONTROLLER and rep.periods == 500
    rep = paced(_Sim(answer=100, jump_at=110), orphan_hold_s=0.2)
    assert rep.status == ORPHANED and rep.watchdog_trips == 1
    assert rep.periods - rep.watchdog_periods == 148  # tripped after 50 quiet periods (at 149), not at the jump
    assert rep.watchdog_periods == 201


def test_plant_exit_status_and_its_report_line() -> None:
    rep = paced(_Sim(answer=10**9, stop_at=30), orphan_hold_s=0.2, startup_timeout_s=0.5)
    assert rep.status == STOPPED and rep.exit_code() == 0 and rep.commands == 30
    rep.counters = {"accepted": 30, "seq_gaps": 0}
    r, w = os.pipe()
    assert write_report(rep, w)
    with os.fdopen(r) as fh:
        got = json.loads(fh.read())["plant"]
    assert got["status"] == "stopped" and got["exit_code"] == 0 and got["counters"]["accepted"] == 30
    assert "lateness_ns" not in got
    sig = PlantReport(status=SIGNALLED, signum=int(signal.SIGTERM))
    assert sig.exit_code() == 143
    assert PlantReport(status="period_limit").exit_code() == 1


@pytest.mark.parametrize("status,signum,code", [
    (STOPPED, 0, 0), (ORPHANED, 0, 1), (NO_CONTROLLER, 0, 1), (BUS_ERROR, 0, 1), (PERIOD_LIMIT, 0, 1),
    (SIGNALLED, int(signal.SIGTERM), 143), (SIGNALLED, int(signal.SIGINT), 130), (SIGNALLED, 0, 1), ("", 0, 1),
])
def test_main_exit_returns_the_reports_exit_status_and_sends_it_to_the_launcher(
        status: str, signum: int, code: int, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    r, w = os.pipe()
    monkeypatch.setenv(REPORT_FD_ENV, str(w))
    rep = PlantReport(status=status, signum=signum, exit_reason="why", periods=7)
    assert main_exit(rep) == code
    with os.fdopen(r) as fh:
        got = json.loads(fh.read())["plant"]
    assert got["exit_code"] == code and got["status"] == status
    line = capsys.readouterr().err.strip()
    assert line.startswith("plant: why; 7 periods") and line.endswith("re-sends" if code == 0 else f"; exit {code}")


def test_the_plant_command_exits_128_plus_the_signal() -> None:
    p = subprocess.Popen([sys.executable, "-m", "rt_ctrl.cli", "plant", "--set", "rt.enabled=false",
                          "--set", "bus.zenoh.auth=none", "--set", "run.startup_timeout_s=60",
                          "--set", f'bus.zenoh.listen=["tcp/127.0.0.1:{free_port()}"]'],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert p.stderr is not None
        for line in p.stderr:  # the command installed its handlers before the node says its set-up
            if line.startswith("plant rt setup"):
                break
        p.send_signal(signal.SIGTERM)
        err = p.communicate(timeout=HANG_S)[1]
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 143, err
    assert "plant: stopped by SIGTERM" in err and "; exit 143" in err and "Traceback" not in err


# -- how faults are judged ----------------------------------------------------------------------------


@pytest.mark.parametrize("code,report,sent,run_sig,faults,warnings", [
    (0, {"status": "stopped"}, "", False, [], []),
    (-9, None, "", False, ["plant process killed by SIGKILL (exit -9)"], []),
    (143, {"exit_reason": "stopped by SIGTERM"}, "", False, ["plant process stopped by SIGTERM (exit 143): "
                                                             "stopped by SIGTERM"], []),
    (130, None, "", True, [], []),  # Ctrl-C reached both
    (1, {"exit_reason": "controller gone: x"}, "", False, ["plant exited with status 1: controller gone: x"], []),
    (0, {"watchdog_trips": 2, "watchdog_periods": 150}, "", False,
     ["plant watchdog: 2 trip(s), the safe torque held for 150 periods (no command within "
      "safety.command_timeout_ms)"], []),
    (-15, None, "SIGTERM", False, [], ["the plant did not stop within 2 s of the controller's stop frame; "
                                       "the launcher sent SIGTERM"]),
    (None, {"status": "orphaned", "exit_reason": "controller gone: y"}, "", False, ["plant: controller gone: y"], []),
    (None, {"status": "stopped"}, "", False, [], []),
])
def test_plant_faults(code, report, sent, run_sig, faults, warnings) -> None:
    assert plant_faults(code, report, sent, run_sig) == (faults, warnings)


def test_recorder_faults() -> None:
    ok = {"end": "closed", "dropped_rows": 0, "dropped_events": 0, "faults": [], "sink_errors": 0}
    assert recorder_faults(0, ok, Path("x.mcap")) == ([], [])
    f, w = recorder_faults(-9, None, Path("x.mcap"))
    assert f == ["recorder killed by SIGKILL: the log x.mcap is cut where it stopped (readable: read_log "
                 "recovers it, the audit says truncated)"] and w == []
    f, _ = recorder_faults(3, {**ok, "faults": ["disk full: writing x.mcap: No space left on device (ENOSPC)"]},
                           Path("x.mcap"))
    assert f == ["recorder: disk full: writing x.mcap: No space left on device (ENOSPC)"]
    f, _ = recorder_faults(0, {**ok, "end": "producer_stale"}, None)
    assert f and "ended early (producer_stale)" in f[0]
    f, _ = recorder_faults(1, {**ok, "sink_errors": 4}, None)
    assert f == ["recorder exited with status 1: 4 sink error(s) (see its messages above)"]
    f, w = recorder_faults(0, {**ok, "dropped_rows": 12}, None)
    assert f == [] and w == ["telemetry: 12 row(s) and 0 event(s) dropped (the ring was full; "
                             "telemetry.ring_capacity)"]


class _Sink:
    def __init__(self, err: int | None = None) -> None:
        self.err, self.calls, self.closed = err, 0, False

    def write_rows(self, rows) -> None:
        self.calls += 1
        if self.err is not None:
            raise OSError(self.err, os.strerror(self.err))

    def write_event(self, ev) -> None:
        assert isinstance(ev, events.Event)
        self.calls += 1

    def close(self) -> None:
        self.closed = True


def test_fan_sink_a_full_disk_is_a_fault_and_that_sink_is_left_alone() -> None:
    said: list[str] = []
    full, good = _Sink(errno.ENOSPC), _Sink()
    with pytest.raises(OSError):  # unguarded (the CLI's `sim`): the caller sees the error
        FanSink([_Sink(errno.ENOSPC)]).write_rows(np.zeros(1))
    fan = FanSink([full, good], log=said.append, guard=True)
    rows = np.zeros(3)
    for _ in range(3):
        fan.write_rows(rows)
    fan.write_event(events.Note(0.0, 0, "x"))
    fan.close()
    assert full.calls == 1 and good.calls == 4 and full.closed and good.closed
    assert len(fan.faults) == 1 and "disk full" in fan.faults[0] and "ENOSPC" in fan.faults[0]
    assert said == [f"rt-ctrl: {fan.faults[0]}"]


# -- leftovers and the private dir ------------------------------------------------------------------


def _shm(name: str, data: bytes = b"") -> None:
    fd = os.open(f"{SHM_DIR}/{name}", os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o600)
    try:
        os.write(fd, data or b"\0" * 64)
    finally:
        os.close(fd)


def test_leftovers_of_dead_runs_are_found_and_removed_live_ones_kept(tmp_path: Path) -> None:
    dead = dead_pid()
    header = np.zeros(W_PRODUCER_PID + 1, "<i8")
    header[0], header[W_PRODUCER_PID] = MAGIC, dead
    names = {"dead": ring_name(dead), "live": ring_name(), "legacy": f"psm_t{os.getpid()}",
             "foreign": f"psm_f{os.getpid()}"}
    _shm(names["dead"])
    _shm(names["live"])
    _shm(names["legacy"], header.tobytes())
    _shm(names["foreign"])  # no ring magic: not ours
    (tmp_path / f"rtctrl-{dead}-abc").mkdir()
    (tmp_path / f"rtctrl-{dead}-abc" / "plant.toml").write_text("x")
    (tmp_path / f"rtctrl-{os.getpid()}-def").mkdir()
    try:
        assert {names["dead"], names["legacy"]} <= set(stale_rings())
        assert names["live"] not in stale_rings() and names["foreign"] not in stale_rings()
        assert stale_run_dirs(str(tmp_path)) == [tmp_path / f"rtctrl-{dead}-abc"]
        said: list[str] = []
        gone_ = clean_stale(said.append, str(tmp_path))
        assert len(said) == 1 and said[0].startswith("rt-ctrl: removed what killed runs left behind:"), said
        assert f"{SHM_DIR}/{names['dead']}" in gone_ and str(tmp_path / f"rtctrl-{dead}-abc") in gone_
        left = set(os.listdir(SHM_DIR))
        assert names["dead"] not in left and names["legacy"] not in left
        assert names["live"] in left and names["foreign"] in left
        assert sorted(p.name for p in tmp_path.iterdir()) == [f"rtctrl-{os.getpid()}-def"]
        said.clear()
        clean_stale(said.append, str(tmp_path))
        assert not any(names["live"] in s for s in said)
    finally:
        for n in names.values():
            with_missing_ok(f"{SHM_DIR}/{n}")


def with_missing_ok(path: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)


SCOPE_CHILD = """
import os, signal, sys
from rt_ctrl.launch import RunScope
made = []
try:
    with RunScope(lambda m: None, signals=True) as s:
        made.append(s.dir)
        print(s.dir, oct(os.stat(s.dir).st_mode & 0o777), os.getpid(), flush=True)
        os.kill(os.getpid(), signal.SIGTERM)  # before any loop: ends like Ctrl-C
        print("not reached", flush=True)
except KeyboardInterrupt:
    print("interrupted", os.path.exists(made[0]), signal.getsignal(signal.SIGTERM) == signal.SIG_DFL, flush=True)
"""


def test_the_run_dir_is_private_named_by_pid_and_removed_on_sigterm(tmp_path: Path) -> None:
    p = subprocess.run([sys.executable, "-c", SCOPE_CHILD], capture_output=True, text=True, timeout=HANG_S,
                       cwd=REPO, env=dict(os.environ, TMPDIR=str(tmp_path)))
    lines = p.stdout.splitlines()
    assert len(lines) == 2, p.stdout + p.stderr
    path, mode, pid = lines[0].split()
    assert Path(path).parent == tmp_path and mode == "0o700"
    assert Path(path).name.startswith(f"rtctrl-{pid}-")
    assert lines[1] == "interrupted False True"
    assert list(tmp_path.iterdir()) == []


def test_the_run_dir_goes_on_an_exception_too() -> None:
    with pytest.raises(RuntimeError), RunScope(lambda m: None) as s:
        d = s.dir
        assert d.name.startswith(f"rtctrl-{os.getpid()}-") and stat.S_IMODE(d.stat().st_mode) == 0o700
        raise RuntimeError("boom")
    assert not d.exists()


# -- per-run identity and credentials ----------------------------------------------------------------


def test_run_configs_draw_one_run_id_and_give_each_node_its_own_certificate(tmp_path: Path) -> None:
    cfg = load_config("paper-case1", [], duration=1.0)
    said: list[str] = []
    c = run_configs(cfg, "zenoh", tmp_path, True, said.append)
    rid = c.log.section("bus")["run_id"]
    assert rid % 2 == 1 and 0 < rid < 2**63
    assert c.controller.section("bus")["run_id"] == c.plant.section("bus")["run_id"] == rid
    assert FramePolicy.from_config(c.plant).run_id == rid
    zc, zp, zl = (x.section("bus.zenoh") for x in (c.controller, c.plant, c.log))
    assert zl["tls_cert"] == "" and zc["tls_root_ca"] == zp["tls_root_ca"]
    assert zc["tls_cert"] != zp["tls_cert"] and zc["tls_key"] != zp["tls_key"]
    for f in (zc["tls_cert"], zc["tls_key"], zp["tls_cert"], zp["tls_key"]):
        assert Path(f).parent.parent == tmp_path and stat.S_IMODE(os.stat(f).st_mode) == 0o600
    assert said == []
    assert run_configs(cfg, "zenoh", tmp_path / "b", True, said.append).log.section("bus")["run_id"] != rid
    apart = run_configs(cfg, "zenoh", tmp_path / "c", False, said.append)  # `rt-ctrl ctrl`: the config as given
    assert apart.controller is cfg and not (tmp_path / "c").exists()


def test_auth_none_is_said_and_makes_no_credentials(tmp_path: Path) -> None:
    cfg = load_config("paper-case1", ["bus.zenoh.auth=none"], duration=1.0)
    said: list[str] = []
    c = run_configs(cfg, "zenoh", tmp_path, True, said.append)
    assert len(said) == 1 and "not authenticated" in said[0]
    assert c.plant.section("bus.zenoh")["tls_cert"] == "" and list(tmp_path.iterdir()) == []


def test_can_secoc_gets_a_per_run_key(tmp_path: Path) -> None:
    cfg = load_config("paper-case1", ["bus.can.secoc=true", "bus.can.fd=true"], duration=1.0)
    c = run_configs(cfg, "can", tmp_path, True, lambda m: None)
    key = c.controller.section("bus.can")["secoc_key"]
    assert key == c.plant.section("bus.can")["secoc_key"] == str(tmp_path / "secoc.key")
    assert stat.S_IMODE(os.stat(key).st_mode) == 0o600


def test_lockstep_over_bus_logs_the_plants_counters_before_the_log_closes(tmp_path: Path) -> None:
    cfg = load_config("paper-case1", [], duration=0.05)
    out = tmp_path / "l.mcap"
    before = set(os.listdir(tempfile.gettempdir()))
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    br = lockstep_over_bus(cfg, "inproc", out)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers  # Ctrl-C works again
    assert br.faults == [] and br.plant_report["status"] == "stopped"
    # 50 commands and the stop frame (the in-process slot keeps the newest: the stop may overwrite the last)
    assert br.plant_counters["accepted"] in (50, 51) and br.run_id % 2 == 1
    log = read_log(out)
    plant = [e for e in log.events if isinstance(e, events.BusCounters) and e.side == "plant"]
    assert len(plant) == 1 and plant[0].kind == "plant_bus_counters"
    assert {k: v for k, v in plant[0].counters().items() if k in br.plant_counters} == br.plant_counters
    summary = [e for e in log.events if isinstance(e, events.PlantSummary)]
    assert len(summary) == 1 and summary[0].status == "stopped" and summary[0].exit_code == 0
    assert summary[0].commands == summary[0].periods in (49, 50)  # (as the counters: the stop may overwrite one)
    loop = [e for e in log.events if isinstance(e, events.LoopSummary)]
    assert (summary[0].t, summary[0].tick) == (plant[0].t, plant[0].tick) == (loop[0].t, loop[0].tick)  # the end
    assert f"run_id = {br.run_id}" in log.config_toml
    made = {n for n in set(os.listdir(tempfile.gettempdir())) - before if n.startswith(f"rtctrl-{os.getpid()}-")}
    assert made == set()
