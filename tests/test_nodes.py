"""The nodes across real processes: lock-step identity over Zenoh, faults, a short real-time run."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _hostnet import free_port

from rt_ctrl.config import load_config
from rt_ctrl.launch import lockstep_over_bus
from rt_ctrl.node import wall_offset_ns
from rt_ctrl.sim import build, simulate
from telemetry.mcap_read import read_log

FIELDS = ("t", "q", "dq", "q_ref", "dq_ref", "s", "omega", "psi", "xi", "eps", "tau", "singular", "shifting")
# Generous watchdogs for tests on a shared 2-core VM: they assert outcomes, not timing.
LOOSE = ["--set", "safety.state_timeout_ms=1000", "--set", "safety.command_timeout_ms=1000"]
# Separate nodes, or a third process on the bus, need the bus without per-run credentials.
OPEN_BUS = ["--set", 'bus.zenoh.auth="none"']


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
    # the exit status is the audit's verdict of the same rows (paper-case2's burst: violations, 1)
    assert r1.returncode in (0, 1) and not r1.stderr.strip(), r1.stderr
    assert r2.returncode == r1.returncode, r2.stderr
    la, lb = read_log(a), read_log(b)
    assert len(la.rows) == len(lb.rows) == 12200
    for f in FIELDS:
        assert np.array_equal(la.rows[f], lb.rows[f], equal_nan=True), f
    # the burst at 12 s is in the compared span, and the control events agree too (the bus run
    # adds its closing bus_counters / loop_summary records and the plant's own plant_* summaries)
    def bus_only(kind: str) -> bool:
        return kind in ("bus_counters", "loop_summary") or kind.startswith("plant_")

    assert la.events == [e for e in lb.events if not bus_only(e.kind)]  # the same records, field by field
    assert {"bus_counters", "loop_summary"} <= {e.kind for e in lb.events}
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
    # the exit status is the audit's verdict: 1 if this loaded host made the loop overrun
    assert p.returncode in (0, 1) and "rt-ctrl: fault" not in p.stderr, p.stdout + p.stderr
    assert "exit: duration reached" in p.stdout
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
    assert "clock" not in {e.kind for e in log.events}
    assert all(e.t == e.tick * (1 / 1000.0) for e in log.events), log.events


def _kill_the_plant_mid_run(out: Path) -> tuple[int, str, float]:
    """`rt-ctrl run` whose plant is killed (SIGKILL) 2 s into the run: (exit status, stderr, s from the kill to
    the controller's exit)."""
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
        rc = p.wait(timeout=60)
        return rc, p.stderr.read(), time.monotonic() - t_kill
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_plant_killed_controller_faults_with_one_line(tmp_path: Path):
    rc, err, _ = _kill_the_plant_mid_run(tmp_path / "kill.mcap")
    assert rc == 1, err
    lines = [ln for ln in err.splitlines() if ln.startswith("rt-ctrl: fault:")]
    assert len(lines) == 1 and "plant state timeout" in lines[0], err
    faults = [e for e in read_log(tmp_path / "kill.mcap").events if e.kind == "fault"]
    assert any(f.cause == "state_timeout" for f in faults), faults


@pytest.mark.perf
def test_plant_killed_the_controller_ends_within_seconds(tmp_path: Path):
    rc, err, took = _kill_the_plant_mid_run(tmp_path / "kill.mcap")
    assert rc == 1, err
    assert took < 10  # a 50 ms state timeout, then the teardown (the plant's end, the recorder, the audit)


def test_controller_killed_plant_holds_safe_torque():
    port = free_port()
    plant = subprocess.Popen(rtctrl("plant", *bus_args(port), *OPEN_BUS, "--set", "safety.command_timeout_ms=50"),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ctrl = subprocess.Popen(rtctrl("ctrl", "--duration", "60", "--no-log", *bus_args(port), *LOOSE, *OPEN_BUS),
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
    run = subprocess.Popen(rtctrl("run", "--duration", "4", "--out", str(out), *LOOSE, *OPEN_BUS, *bus_args(port)),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(2.0)
    inj = subprocess.run([sys.executable, str(Path(__file__).with_name("_zenoh_peer.py")), "inject",
                          f"tcp/127.0.0.1:{port}", "arm", "2"], capture_output=True, text=True, timeout=60)
    out_s, err = run.communicate(timeout=90)
    assert run.returncode in (0, 1) and "rt-ctrl: fault" not in err, out_s + err  # 1: overruns on a loaded host
    assert "exit: duration reached" in out_s, out_s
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


# -- one frame cannot stop or crash the controller; a bus error is a fault (all on simulated time) -------

from _sim_clock import SimTime, rate_clock  # noqa: E402

from rt_ctrl.node import NodeError, one_line, run_lockstep, run_realtime, wait_first_state  # noqa: E402
from rt_link.base import (  # noqa: E402
    CTRL_FAULT,
    CTRL_STOPPING,
    PLANT_STOPPING,
    CmdMsg,
    ControllerPort,
    Counters,
    FramePolicy,
    StateMsg,
)
from rt_link.codec import U64_MAX, CmdCodec, StateCodec  # noqa: E402
from rt_link.inproc import InprocControllerPort, inproc_pair  # noqa: E402
from rt_link.rt import StopFlag  # noqa: E402
from telemetry import events  # noqa: E402

N = 2
RT_SETS = ["safety.state_timeout_ms=1000", "safety.command_timeout_ms=1000"]


def _run(duration: float = 0.3, sets: tuple[str, ...] = ()):
    return build(load_config("paper-case1", [*RT_SETS, *sets], duration=duration))


def _realtime(run, port, sim: SimTime):
    """run_realtime with no ring, on the real RateClock over simulated time (every wait returns at once)."""
    return run_realtime(run, port, None, stop=StopFlag(), clock=rate_clock(run.cfg.rate_hz, sim))


class SyncPlant:
    """A plant on a real in-process port that follows the reference exactly: state k on the k-th call."""

    def __init__(self, port, ref) -> None:
        self.port, self.ref, self.st, self.k = port, ref, StateMsg(N), 0

    def send(self) -> None:
        st = self.st
        st.q[:], st.dq[:] = self.ref.at(self.k * 1e-3)
        st.seq, st.t = self.k, self.k * 1e-3
        self.port.send_state(st)
        self.k += 1


class HostilePort(InprocControllerPort):
    """The real in-process controller port, its plant answering each wait and poll with its next state; at
    chosen polls a forged frame goes through the port's receiver (the codec and the sequence rules) before
    the slot is polled, as if a third process had sent it just then."""

    def __init__(self, forge, stale_ns: int | None, pol: FramePolicy, sim: SimTime, ref) -> None:
        real, pport = inproc_pair(N, pol, stale_ns, now=lambda: sim.now)
        super().__init__(N, real._tx, real._end.slot, stale_ns, pol, lambda: sim.now)
        self.forge, self.polls, self.plant = forge, 0, SyncPlant(pport, ref)

    def wait_state(self, out: StateMsg, timeout_s: float) -> bool:
        self.plant.send()
        return super().wait_state(out, timeout_s)

    def poll_state(self, out: StateMsg) -> bool:
        self.plant.send()
        self.polls += 1
        frame = self.forge(self.polls, self._end.rx.checker.last_seq)
        if frame is not None and self._end.rx.feed(frame, out):
            return True
        return super().poll_state(out)


def test_forged_and_hostile_states_neither_stop_nor_crash_the_real_time_loop():
    pol = FramePolicy(run_id=77)
    sim = SimTime()
    theirs = StateCodec(N, FramePolicy(run_id=78))
    ours = StateCodec(N, pol)

    def frame(codec, seq, flags=PLANT_STOPPING, q=0.0, stamp=None):
        s = StateMsg(N)
        s.seq, s.flags, s.q[:], s.stamp_ns = seq, flags, q, sim.now if stamp is None else stamp
        return bytes(codec.encode(s))

    plan = {  # poll -> forged frame (given the controller's last accepted seq)
        50: lambda last: frame(theirs, last + 1),  # STOPPING from another run: foreign
        60: lambda last: frame(StateCodec(N), last + 1),  # run id 0: foreign
        70: lambda last: frame(ours, last + 10**6),  # STOPPING far ahead: seq_jump, never adopted
        80: lambda last: frame(ours, U64_MAX),  # the seq that crashed the loop in issue 9
        90: lambda last: frame(ours, max(0, last - 5)),  # a replay: out_of_order
        100: lambda last: frame(ours, last + 1, 0, 1e300),  # q = 1e300: implausible
        110: lambda last: frame(ours, last + 1, stamp=U64_MAX),  # from the future: stale
        120: lambda last: frame(ours, last + 1)[:-1] + bytes(16 * 2**20),  # 16 MB: short
        130: lambda last: b"\xff" * 64,  # garbage: foreign
    }
    run = _run(0.4)
    port = HostilePort(lambda k, last: plan[k](last) if k in plan else None, 10**9, pol, sim, _run(0.4).ref)
    rep = _realtime(run, port, sim)
    assert rep.exit_reason == "duration reached" and not rep.fault, (rep.exit_reason, rep.fault)
    assert rep.ticks == 400 and rep.no_new_state == 0 and rep.overruns == 0  # one fresh state per tick
    c = port.counters
    assert c.foreign == 3 and c.accepted > 100
    for kind in ("seq_jump", "out_of_order", "implausible", "stale", "short"):
        want = 2 if kind == "seq_jump" else 1
        assert c.rejected[kind] == want, (kind, c.as_dict())
    counted = [e for e in rep.events if isinstance(e, events.BusCounters)][0]
    assert counted.seq_jump == 2 and counted.implausible == 1 and counted.foreign == 3 and counted.side == "controller"
    assert counted.counters() == {k: v for k, v in c.as_dict().items() if k in counted.counters()}
    assert np.isfinite(rep.state_age_ns).all() and rep.state_age_ns.max() < 10**9


def test_only_a_stopping_state_that_passes_every_check_stops_the_loop():
    pol = FramePolicy(run_id=77)
    sim = SimTime()
    ours = StateCodec(N, pol)

    def forge(k: int, last: int) -> bytes | None:
        if k != 50:
            return None
        s = StateMsg(N)
        s.seq, s.flags, s.stamp_ns = last + 1, PLANT_STOPPING, sim.now
        return bytes(ours.encode(s))

    port = HostilePort(forge, None, pol, sim, _run(1.0).ref)
    rep = _realtime(_run(1.0), port, sim)
    assert rep.exit_reason == "plant stopped" and "the plant stopped" in rep.fault  # early: a fault (exit 1)
    assert port.polls == 50 and port.counters.total_rejected() == 0
    fault = [e for e in rep.events if isinstance(e, events.Fault)]
    assert len(fault) == 1 and fault[0].cause == events.CAUSE_PLANT_STOPPED and fault[0].message == rep.fault
    assert fault[0].tick == 49 and fault[0].t == 49 * 1e-3


class ScriptPort(ControllerPort):
    """A controller port that decodes each state with the real codec alone, without the sequence rules:
    whatever the codec can decode reaches the loop (seq and stamp up to 2**64 - 1). Each command is
    encoded by the real command codec and decoded back. `fail` = (method, call number) raises there;
    from poll `dead_at` on no new state comes. States are stamped on `sim`'s time."""

    def __init__(self, ref, sim: SimTime, hostile=None, fail=None, dead_at: int | None = None) -> None:
        self.ref, self.sim, self.hostile, self.fail, self.dead_at = ref, sim, hostile or {}, fail, dead_at
        self.tx, self.rx, self.cmd_tx, self.cmd_rx = StateCodec(N), StateCodec(N), CmdCodec(N), CmdCodec(N)
        self.counters = Counters()
        self.calls = {"poll_state": 0, "send_cmd": 0, "wait_state": 0}
        self.k = 0
        self.sent: list[CmdMsg] = []

    def _maybe_fail(self, what: str) -> None:
        self.calls[what] += 1
        if self.fail is not None and self.fail[0] == what and self.calls[what] >= self.fail[1]:
            raise OSError("link down:\nthe adapter went away")

    def _state(self, out: StateMsg) -> bool:
        s = StateMsg(N)
        s.q[:], s.dq[:] = self.ref.at(self.k * 1e-3)
        s.seq, s.t, s.stamp_ns = self.k, self.k * 1e-3, self.sim.now
        for name, value in self.hostile.get(self.calls["poll_state"], {}).items():
            setattr(s, name, value)
        self.k += 1
        self.counters.accepted += 1
        assert self.rx.decode_into(bytes(self.tx.encode(s)), out) is None
        return True

    def wait_state(self, out: StateMsg, timeout_s: float) -> bool:
        self._maybe_fail("wait_state")
        return self._state(out)

    def poll_state(self, out: StateMsg) -> bool:
        self._maybe_fail("poll_state")
        if self.dead_at is not None and self.calls["poll_state"] >= self.dead_at:
            return False
        return self._state(out)

    def send_cmd(self, cmd: CmdMsg) -> None:
        self._maybe_fail("send_cmd")
        got = CmdMsg(N)
        assert self.cmd_rx.decode_into(bytes(self.cmd_tx.encode(cmd)), got) is None
        self.sent.append(got)


def test_any_decoded_state_is_answered_and_the_loop_runs_on():
    hostile = {40: {"seq": U64_MAX}, 41: {"stamp_ns": U64_MAX}, 42: {"stamp_ns": 0}, 43: {"seq": 2**63},
               44: {"cmd_seq": U64_MAX, "t": 1e300}}
    sim = SimTime()
    run = _run(0.2)
    port = ScriptPort(_run(0.2).ref, sim, hostile)
    t_start = sim.now
    rep = _realtime(run, port, sim)
    assert rep.exit_reason == "duration reached" and not rep.fault and rep.bus_errors == 0
    answered = [c.state_seq for c in port.sent]
    assert U64_MAX in answered and 2**63 in answered  # cmd.state_seq = st.seq went out unchanged
    assert port.cmd_tx.tx_fixed == 0  # nothing had to be clamped
    seqs = [c.seq for c in port.sent]
    assert seqs == list(range(len(seqs)))  # one command seq per frame: the plant's window never sees a jump
    assert port.sent[-1].flags == CTRL_STOPPING
    ages = rep.state_age_ns
    assert ages.dtype == np.int64 and ages.min() == -(2**63 - 1)  # stamp 2**64 - 1: clamped, not overflowed
    assert ages.max() >= t_start  # stamp 0: as old as CLOCK_MONOTONIC


@pytest.mark.parametrize("what", ["poll_state", "send_cmd"])
def test_a_bus_error_in_the_loop_is_a_fault_with_one_line_and_the_safe_torque(what: str):
    sim = SimTime()
    run = _run(0.3)
    port = ScriptPort(_run(0.3).ref, sim, fail=(what, 60))
    rep = _realtime(run, port, sim)
    assert rep.fault.startswith(f"bus error in {what} at t = ") and "\n" not in rep.fault
    assert "OSError: link down: the adapter went away" in rep.fault
    faults = [e for e in rep.events if e.kind == "fault"]
    assert len(faults) == 1 and faults[0].message == rep.fault and faults[0].cause == events.CAUSE_BUS
    summary = [e for e in rep.events if isinstance(e, events.LoopSummary)][0]
    assert summary.ticks == rep.ticks and summary.bus_errors == rep.bus_errors
    if what == "poll_state":  # the safe stop still went out
        assert rep.bus_errors == 1 and "safe torque commanded" in rep.fault
        last = port.sent[-1]
        assert last.flags == CTRL_FAULT | CTRL_STOPPING
        assert np.array_equal(last.tau, np.array(run.cfg.safety.safe_torque, float) * np.ones(N))
    else:  # the send that failed and the safe stop after it
        assert rep.bus_errors == 2 and "could not be sent" in rep.fault
        assert all(not c.flags & CTRL_STOPPING for c in port.sent)


def test_the_state_timeout_trips_after_the_timeout_and_as_many_quiet_ticks_on_simulated_time():
    sim = SimTime()
    run = _run(1.0, ("safety.state_timeout_ms=50",))
    port = ScriptPort(_run(1.0).ref, sim, dead_at=101)  # polls 1..100 bring states, then none
    rep = _realtime(run, port, sim)
    # the last new state at tick 99; 51 quiet ticks later (51 ms > 50 ms, and >= 50 ticks) the fault, at tick 150
    assert rep.fault.startswith("plant state timeout: no new state for 51.0 ms (limit 50 ms) at t = 0.150 s"), \
        rep.fault
    assert rep.ticks == 150 and rep.no_new_state == 51
    fault = [e for e in rep.events if isinstance(e, events.Fault)]
    assert len(fault) == 1 and fault[0].cause == events.CAUSE_STATE_TIMEOUT and fault[0].tick == 150
    last = port.sent[-1]  # the safe torque went out, with the stop flag
    assert last.flags == CTRL_FAULT | CTRL_STOPPING
    assert np.array_equal(last.tau, np.array(run.cfg.safety.safe_torque, float) * np.ones(N))


class PausingPort(ScriptPort):
    """At poll `at` the whole host pauses for `pause_ns` (the simulated clock jumps; the state is the last one)."""

    def __init__(self, ref, sim: SimTime, at: int, pause_ns: int) -> None:
        super().__init__(ref, sim)
        self.at, self.pause_ns = at, pause_ns

    def poll_state(self, out: StateMsg) -> bool:
        if self.calls["poll_state"] + 1 == self.at:
            self.calls["poll_state"] += 1
            self.sim.now += self.pause_ns
            return False
        return super().poll_state(out)


def test_a_pause_of_the_whole_host_is_an_overrun_not_a_state_timeout():
    sim = SimTime()
    run = _run(2.0, ("safety.state_timeout_ms=50",))
    port = PausingPort(_run(2.0).ref, sim, at=100, pause_ns=500_000_000)  # 0.5 s: ten timeouts of wall time
    rep = _realtime(run, port, sim)
    assert not rep.fault and rep.exit_reason == "duration reached"
    assert rep.overruns == 1 and rep.skipped == 500 and rep.no_new_state == 1
    over = [e for e in rep.events if isinstance(e, events.Overrun)]
    assert len(over) == 1 and over[0].skipped_total == 500 and over[0].skipped_to == over[0].tick + 501


def test_a_bus_error_while_waiting_for_the_first_state_is_one_line():
    port = ScriptPort(_run(0.1).ref, SimTime(), fail=("wait_state", 1))
    with pytest.raises(NodeError) as ei:
        wait_first_state(port, StateMsg(N), 1.0, StopFlag())
    assert "\n" not in str(ei.value)
    assert str(ei.value).endswith("OSError: link down: the adapter went away")
    assert one_line(ValueError("a\n  b"), 5) == "Valu…"


class LockStepPort(ScriptPort):
    def wait_state(self, out: StateMsg, timeout_s: float) -> bool:
        self._maybe_fail("wait_state")
        self.k = len(self.sent)  # state k answers command k - 1
        return self._state(out)


def test_a_bus_error_in_lock_step_is_a_fault():
    run = _run(0.1)
    port = LockStepPort(_run(0.1).ref, SimTime(), fail=("send_cmd", 30))
    rep, rows = run_lockstep(run, port, None, stop=StopFlag())
    assert rep.fault.startswith("bus error in send_cmd") and rep.exit_reason == rep.fault
    assert rep.ticks == 29 and len(rows) == 29 and rep.bus_errors == 2
    faults = [e for e in rep.events if isinstance(e, events.Fault)]
    assert len(faults) == 1 and faults[0].cause == events.CAUSE_BUS and faults[0].tick == 29


def test_lock_step_answers_every_state_and_ends_with_its_summary_records():
    run = _run(0.1)
    port = LockStepPort(_run(0.1).ref, SimTime())
    rep, rows = run_lockstep(run, port, None, stop=StopFlag())
    assert rep.exit_reason == "done" and rep.ticks == 100 and port.sent[-1].flags == CTRL_STOPPING
    assert np.array_equal(rows["tick"], np.arange(100)) and [c.seq for c in port.sent] == list(range(101))
    kinds = [e.kind for e in rep.events]
    assert kinds[-2:] == ["bus_counters", "loop_summary"] and rep.events[-1].ticks == 100


def test_lock_step_says_when_the_plant_only_repeats_its_state():
    class RepeatingPort(ScriptPort):
        def wait_state(self, out: StateMsg, timeout_s: float) -> bool:
            if self.calls["wait_state"] == 0:
                self.calls["wait_state"] += 1
                return self._state(out)
            self.counters.rejected["repeated"] += 1  # what the checker counts when the plant re-sends state k
            self.sim.now += int(timeout_s * 1e9)  # the wait's whole timeout passes
            return False

    sim = SimTime()
    port = RepeatingPort(_run(0.1).ref, sim)
    rep, _ = run_lockstep(_run(0.1), port, None, resend_ms=10.0, idle_timeout_s=0.2, stop=StopFlag(),
                          now=lambda: sim.now)
    assert rep.fault.startswith("no new state from the plant for 0.2 s at tick 1 (lock-step)")
    assert "frames rejected so far: repeated=" in rep.fault and "has not accepted our command" in rep.fault
    assert rep.resends == 20 and rep.ticks == 1  # a re-send per 10 ms of silence up to 0.2 s, then the fault
    faults = [e for e in rep.events if isinstance(e, events.Fault)]  # ... logged as a record with its cause
    assert [(f.cause, f.message) for f in faults] == [(events.CAUSE_STATE_TIMEOUT, rep.fault)]


# --- the tick's phase after the publish --------------------------------------------------------


class LatePort(ControllerPort):
    """A plant on `sim`'s clock: state k is stamped at k·period (its publish) and reaches the port `latency_ns`
    later; polls return the newest state delivered by then."""

    def __init__(self, ref, sim: SimTime, period_ns: int, latency_ns: int) -> None:
        self.ref, self.sim, self.period, self.latency = ref, sim, period_ns, latency_ns
        self.base = sim.now
        self.counters = Counters()
        self.last = -1
        self.sent: list = []

    def _newest(self) -> int:
        return (self.sim.now - self.base - self.latency) // self.period

    def _load(self, k: int, out: StateMsg) -> bool:
        if k <= self.last:
            return False
        self.last = k
        out.q[:], out.dq[:] = self.ref.at(k * self.period * 1e-9)
        out.seq, out.t, out.stamp_ns = k, 0.0, self.base + k * self.period
        self.counters.accepted += 1
        return True

    def wait_state(self, out: StateMsg, timeout_s: float) -> bool:
        k = max(self._newest(), self.last + 1, 0)
        self.sim.now = max(self.sim.now, self.base + k * self.period + self.latency)
        return self._load(k, out)

    def poll_state(self, out: StateMsg) -> bool:
        return self._load(self._newest(), out)

    def send_cmd(self, cmd) -> None:
        self.sent.append(cmd.state_seq)


@pytest.mark.parametrize(("rate", "latency_us", "phase_us"), [(250.0, 400, 1000), (1000.0, 100, 250)])
def test_the_tick_runs_a_quarter_period_after_the_publish(rate: float, latency_us: int, phase_us: int) -> None:
    run = build(load_config("paper-case1", ["safety.state_timeout_ms=1000", f"run.rate_hz={rate}"], duration=0.4))
    sim = SimTime()
    period = int(round(1e9 / rate))
    port = LatePort(run.ref, sim, period, latency_us * 1000)
    rep = run_realtime(run, port, None, stop=StopFlag(), clock=rate_clock(rate, sim))
    assert rep.exit_reason == "duration reached"
    assert np.all(rep.state_age_ns == phase_us * 1000)  # every tick has the state published phase_us before it
    assert rep.no_new_state == 0
