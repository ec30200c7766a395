"""Lost states (safety.on_state_loss): the real controller loop and the real plant node in one process over the
real in-process link, both on one simulated clock, the link cut for a while (a router killed); and one
`rt-ctrl run` over Zenoh whose plant process is stopped (SIGSTOP) and continued.

"stop" ends the run with the state-timeout fault and the safe torque; "resume" holds, and takes the control
back when new states come within safety.resume_within_s, the envelope restarted from the state it resumes
on; the audit lists the loss as a fault and no control violation.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from test_faults import pause, runs, start  # noqa: F401 (runs: the fixture that reaps the processes)

from plant_emulator.node import ORPHANED, STOPPED, PlantReport, run_paced
from rt_ctrl.config import load_config
from rt_ctrl.envelope import omega, omega0_auto
from rt_ctrl.law import Mem, Param
from rt_ctrl.node import CtrlReport, run_realtime
from rt_ctrl.reference import reference_accel
from rt_ctrl.run import build
from rt_ctrl.tick import Tick
from rt_link.base import CTRL_FAULT, CTRL_STOPPING, PLANT_WATCHDOG, CmdMsg, FramePolicy, StateMsg
from rt_link.inproc import InprocControllerPort, InprocPlantPort, inproc_pair
from rt_link.rt import RateClock, StopFlag
from telemetry import checks, events
from telemetry.audit import audit
from telemetry.mcap_read import read_log
from telemetry.ring import ShmRing

N = 2
HANG_S = 60.0  # hang guard of a hand-over only; nothing asserts a duration
START_NS = 10**12
CUT_AT_S, BACK_AT_S = 0.3, 0.4  # the link is down over [0.3 s, 0.4 s) of simulated time from the start


class CoSim:
    """Two loops in two threads on one simulated CLOCK_MONOTONIC, one running at a time: each sleep hands the time
    to the loop whose wake-up is earliest (the plant's first on a tie), so a run is the same on every host."""

    ORDER = ("plant", "ctrl")

    def __init__(self) -> None:
        self.now = START_NS
        self.cond = threading.Condition()
        self.live = set(self.ORDER)
        self.wake: dict[str, int] = {}
        self.turn = ""

    def sleep_abs(self, name: str, wake_ns: int) -> None:
        with self.cond:
            self.turn = ""
            self.wake[name] = max(wake_ns, self.now)
            self._hand_over()
            if not self.cond.wait_for(lambda: self.turn == name, HANG_S):
                raise RuntimeError(f"{name}: no hand-over")
            del self.wake[name]

    def done(self, name: str) -> None:
        with self.cond:
            self.live.discard(name)
            self.wake.pop(name, None)
            self.turn = ""
            self._hand_over()

    def _hand_over(self) -> None:
        if self.wake and len(self.wake) == len(self.live):  # every live loop sleeps: the earliest runs
            name = min(self.wake, key=lambda k: (self.wake[k], self.ORDER.index(k)))
            self.now = max(self.now, self.wake[name])
            self.turn = name
            self.cond.notify_all()

    def clock(self, name: str, rate_hz: float) -> RateClock:
        return RateClock(rate_hz, spin_ns=0, now=lambda: self.now, sleep_abs=lambda w: self.sleep_abs(name, w))


@dataclass
class Link:
    """The link's outage: every frame sent over [cut, back) (ns of the simulated clock) is lost, both ways."""

    sim: CoSim
    cut: int
    back: int

    def down(self) -> bool:
        return self.cut <= self.sim.now < self.back


class CtrlEnd(InprocControllerPort):
    """The real in-process controller port; its blocking wait runs on simulated time (a poll each 0.1 ms)."""

    def __init__(self, link: Link, pport: InprocPlantPort, real: InprocControllerPort, pol: FramePolicy) -> None:
        super().__init__(N, real._tx, real._end.slot, None, pol, lambda: link.sim.now)
        self.link = link
        self.sent: list[tuple[int, int, np.ndarray]] = []  # every command sent: (flags, seq, tau)
        self.polled: list[tuple[int, int]] = []  # every new state the loop polled: (simulated ns, seq)

    def poll_state(self, out: StateMsg) -> bool:  # type: ignore[override]
        got = super().poll_state(out)
        if got:
            self.polled.append((self.link.sim.now, out.seq))
        return got

    def wait_state(self, out: StateMsg, timeout_s: float) -> bool:
        sim = self.link.sim
        end = sim.now + int(timeout_s * 1e9)
        while not self.poll_state(out):
            if sim.now >= end:
                return False
            sim.sleep_abs("ctrl", min(end, sim.now + 100_000))
        return True

    def _send_frame(self, msg: CmdMsg) -> None:  # type: ignore[override]
        self.sent.append((msg.flags, msg.seq, msg.tau.copy()))
        if not self.link.down():
            super()._send_frame(msg)


class PlantEnd(InprocPlantPort):
    """The real in-process plant port, its frames lost while the link is down; it notes the states' flags.

    With `backlog_ns`: the outage's first state is held on the way and delivered alone at the first send from
    backlog_ns on (a backlog frame flushed by a reconnecting router), the rest of the outage still lost.
    """

    def __init__(self, link: Link, pport: InprocPlantPort, pol: FramePolicy, backlog_ns: int | None = None) -> None:
        super().__init__(N, pport._tx, pport._end.slot, None, pol, lambda: link.sim.now)
        self.link = link
        self.watchdog_seqs: list[int] = []
        self.backlog_ns = backlog_ns
        self.held: tuple[int, bytes] | None = None  # the held state: (seq, frame)
        self.sent_at: list[tuple[int, int]] = []  # every state that reached the link: (simulated ns, seq)

    def _send_frame(self, msg: StateMsg) -> None:  # type: ignore[override]
        if msg.flags & PLANT_WATCHDOG:
            self.watchdog_seqs.append(msg.seq)
        now = self.link.sim.now
        if not self.link.down():
            self.sent_at.append((now, msg.seq))
            super()._send_frame(msg)
        elif self.backlog_ns is not None and self.held is None:
            self.held = (msg.seq, bytes(self.codec.encode(msg)))
        elif self.backlog_ns is not None and now >= self.backlog_ns:
            self.backlog_ns = None  # once
            self._tx.put(self.held[1])  # type: ignore[index]


@dataclass
class Outcome:
    rep: CtrlReport
    plant: PlantReport
    rows: np.ndarray
    evs: list[events.Event]
    config: str
    sent: list[tuple[int, int, np.ndarray]]
    plant_log: list[str] = field(default_factory=list)
    watchdog_seqs: list[int] = field(default_factory=list)
    ctrl_port: CtrlEnd | None = None
    plant_port: PlantEnd | None = None


def cut_link(*sets: str, duration: float = 1.0, cut: float = CUT_AT_S, back: float = BACK_AT_S,
             backlog: float | None = None) -> Outcome:
    """The real controller loop and the real paced plant over the in-process link, cut over [cut, back) s (with
    `backlog`, s: the outage's first state delivered alone at that time, see PlantEnd)."""
    cfg = load_config("paper-case1", ["safety.state_timeout_ms=20", "safety.command_timeout_ms=20", *sets],
                      duration=duration)
    run = build(cfg)
    sim = CoSim()
    link = Link(sim, START_NS + int(cut * 1e9), START_NS + int(back * 1e9))
    pol = FramePolicy.from_config(cfg)
    real, pport = inproc_pair(N, pol)
    backlog_ns = None if backlog is None else START_NS + int(backlog * 1e9)
    ctrl_port, plant_port = CtrlEnd(link, pport, real, pol), PlantEnd(link, pport, pol, backlog_ns)
    safety = cfg.section("safety")
    log: list[str] = []
    got: dict[str, PlantReport | BaseException] = {}

    def plant() -> None:
        try:
            sim.sleep_abs("plant", sim.now)
            got["plant"] = run_paced(run.plant, plant_port, cfg.rate_hz, 0.7, float(safety["command_timeout_ms"]),
                                     np.zeros(N), lambda rate: sim.clock("plant", rate), log=log.append,
                                     stop=StopFlag(), orphan_hold_s=float(safety["orphan_hold_s"]),
                                     startup_timeout_s=5.0)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the test's thread
            got["plant"] = exc
        finally:
            sim.done("plant")

    th = threading.Thread(target=plant, daemon=True)
    th.start()
    with ShmRing.create(N, capacity=run.ticks + 64, ev_capacity=256) as ring:
        try:
            sim.sleep_abs("ctrl", sim.now)
            rep = run_realtime(run, ctrl_port, ring, stop=StopFlag(), clock=sim.clock("ctrl", cfg.rate_hz))
        finally:
            sim.done("ctrl")
        th.join(HANG_S)
        rows, evs = ring.read_available(), ring.read_events()
    assert not th.is_alive() and isinstance(got["plant"], PlantReport), got
    return Outcome(rep, got["plant"], rows, evs, cfg.to_toml(), ctrl_port.sent, log, plant_port.watchdog_seqs,
                   ctrl_port, plant_port)


def losses(o: Outcome) -> list[events.StateLoss]:
    return [e for e in o.evs if isinstance(e, events.StateLoss)]


def test_stop_ends_the_run_on_the_state_timeout_with_the_safe_torque() -> None:
    o = cut_link("safety.on_state_loss=\"stop\"", "safety.orphan_hold_s=0.2")
    assert o.rep.fault.startswith("plant state timeout: no new state for 21.0 ms (limit 20 ms) at t = "), o.rep.fault
    faults = [e for e in o.evs if isinstance(e, events.Fault)]
    assert [f.cause for f in faults] == [events.CAUSE_STATE_TIMEOUT] and not losses(o)
    flags, _, tau = o.sent[-1]  # the last command: the safe torque with the stop flag (lost on the cut link)
    assert flags == CTRL_FAULT | CTRL_STOPPING and np.array_equal(tau, np.zeros(N))
    assert o.rows["t"][-1] < BACK_AT_S
    # the plant held the safe torque from its watchdog on (21 ms: the timeout and one period), then left alone
    assert o.plant.status == ORPHANED and o.plant.watchdog_trips == 1
    assert any("no command for 21.0 ms (limit 20 ms)" in m for m in o.plant_log), o.plant_log


def test_resume_takes_the_control_back_with_the_envelope_restarted() -> None:
    o = cut_link("safety.on_state_loss=\"resume\"", "controller.t_f=1.0", duration=1.6)
    rep, rows = o.rep, o.rows
    assert rep.exit_reason == "duration reached" and not rep.fault, rep.fault
    start, end = losses(o)
    assert start.start and not end.start and rep.state_losses == 1
    # lost after the timeout's 21 quiet ticks, back on the second state after the cut (from 0.4 s, as the plant
    # sends: two consecutive ticks with a new state each)
    assert end.gap_ms > start.gap_ms == 21.0 and end.last_seq == start.last_seq and end.seq > start.last_seq
    assert end.lost_ticks == end.tick - start.tick == rep.lost_ticks > 0
    # (the controller's t = 0 is its tick 0, a few periods after the plant's start, where the cut is counted from)
    assert abs(start.t - (CUT_AT_S + 0.021)) < 0.005 and abs(end.t - BACK_AT_S) < 0.005
    # the ticks of the outage are absent from the log (no fake rows), the rest is there
    ticks = rows["tick"]
    assert not ((ticks >= start.tick) & (ticks < end.tick)).any()
    assert ticks[-1] == 1599 and len(rows) == rep.ticks == ticks[-1] + 1 - end.lost_ticks
    # the safe torque went out when the states were lost, without the stop flag (the plant goes on)
    safe = [c for c in o.sent if c[0] == CTRL_FAULT]
    assert len(safe) == 1 and np.array_equal(safe[0][2], np.zeros(N)) and o.sent[-1][0] == CTRL_STOPPING
    # the envelope restarts at the resume: ω0 = 2|s| + ω_Tf from the state resumed on, then |s| < ω in every row
    first = rows[ticks >= end.tick][0]
    assert first["tick"] == end.tick
    want = [omega0_auto(first["s"][i], 0.03) for i in range(N)]
    np.testing.assert_allclose(first["omega"], want, rtol=1e-12)
    old = [omega(end.t, rows["omega"][0][i], 0.03, 1.0)[0] for i in range(N)]  # the envelope from t = 0
    assert (np.abs(first["s"]) > old).any()  # the arm drifted out of it under the safe torque
    assert (np.abs(rows["s"]) < rows["omega"]).all()
    # the plant held the safe torque 21 ms (the timeout and one period) after the last command, then took the
    # commands again
    assert o.plant.status == STOPPED and o.plant.watchdog_trips == 1 and o.watchdog_seqs
    assert any("no command for 21.0 ms (limit 20 ms)" in m for m in o.plant_log), o.plant_log
    assert any("commands are back" in m for m in o.plant_log), o.plant_log
    # the audit: the envelope held, the loss a fault (exit 1), no control violation, the tracking after the
    # restarted t_f
    res = checks.check_run(rows, o.evs, o.config)
    assert res["envelope"]["held"] and res["envelope"]["control_violations"] == 0
    assert [f["kind"] for f in res["faults"]] == ["state_loss"] and res["exit_code"] == 1
    assert f"resumed at t = {end.t:.4f} s after 102 ms" in res["faults"][0]["detail"], res["faults"][0]
    assert res["verdict_detail"] == "envelope held; 1 other problem", res["verdict_detail"]
    assert res["tracking"]["checked"] and all(res["tracking"]["within_bound"]), res["tracking"]
    assert not any("missing" in w for w in res["warnings"]), res["warnings"]


def test_resume_is_not_on_a_lone_backlog_state_but_on_the_fresh_ones() -> None:
    """A state held on the way during the outage and delivered alone 5 ms before the link is back (a reconnect's
    backlog, 95 ms old), then nothing until the fresh states: the control resumes on the fresh ones."""
    o = cut_link("safety.on_state_loss=\"resume\"", "controller.t_f=1.0", duration=1.0, backlog=BACK_AT_S - 0.005)
    assert o.rep.exit_reason == "duration reached" and not o.rep.fault, o.rep.fault
    assert o.ctrl_port is not None and o.plant_port is not None and o.plant_port.held is not None
    back_ns = START_NS + int(BACK_AT_S * 1e9)
    held_seq = o.plant_port.held[0]
    fresh = [seq for ns, seq in o.plant_port.sent_at if ns >= back_ns]  # the states sent once the link is back
    start, end = losses(o)
    # the loop did poll the backlog state (a new seq) while the states were lost, and did not resume on it
    polled = dict((seq, ns) for ns, seq in o.ctrl_port.polled)
    assert held_seq > start.last_seq and polled[held_seq] < back_ns
    assert start.start and not end.start and o.rep.state_losses == 1
    # resumed on the second fresh state (the first fresh one's tick came after quiet ticks: it was alone too)
    assert end.seq == fresh[1] and end.last_seq == start.last_seq, (end, fresh[:3])
    assert abs(end.t - (BACK_AT_S + 0.001)) < 0.005
    # the log starts again at the resume tick, the envelope restarted from the fresh state, and it held
    rows = o.rows
    first = rows[rows["tick"] >= end.tick][0]
    assert first["tick"] == end.tick
    np.testing.assert_allclose(first["omega"], [omega0_auto(first["s"][i], 0.03) for i in range(N)], rtol=1e-12)
    assert (np.abs(rows["s"]) < rows["omega"]).all()


def test_resume_not_within_resume_within_s_stops_on_the_state_timeout() -> None:
    o = cut_link("safety.on_state_loss=\"resume\"", "safety.resume_within_s=0.05", "safety.orphan_hold_s=0.2")
    assert "safety.resume_within_s" in o.rep.fault and o.rep.fault.startswith("plant state timeout: no new state for")
    (start,) = losses(o)
    assert start.start
    fault = [e for e in o.evs if isinstance(e, events.Fault)]
    assert [f.cause for f in fault] == [events.CAUSE_STATE_TIMEOUT] and fault[0].tick - start.tick == 51
    assert o.sent[-1][0] == CTRL_FAULT | CTRL_STOPPING
    res = checks.check_run(o.rows, o.evs, o.config)
    kinds = [f["kind"] for f in res["faults"]]
    assert kinds == ["state_loss", "fault"] and "not resumed" in res["faults"][0]["detail"]
    assert res["envelope"]["control_violations"] == 0


def test_a_plant_stopped_for_half_a_second_over_zenoh_the_run_resumes(tmp_path: Path, runs) -> None:  # noqa: F811
    r = start(runs, tmp_path / "resume.mcap", "safety.on_state_loss=\"resume\"", "safety.state_timeout_ms=100",
              "safety.command_timeout_ms=100", duration="3")
    pause(r.plant, 0.5)
    code = r.finish()
    r.assert_nothing_left()
    assert "exit: duration reached" in r.output and "rt-ctrl: fault" not in r.output, r.output
    assert code == 1, r.output  # the audit's verdict: the run lost its states
    lost = [e for e in read_log(r.out).events if isinstance(e, events.StateLoss)]
    assert [e.start for e in lost] == [True, False] and lost[1].lost_ticks > 0, lost
    rep = audit(r.out)  # (what the loaded host's stalls did to the envelope is the in-process tests' to check)
    assert [f["kind"] for f in rep["faults"]] == ["state_loss"], rep["faults"]
    assert "resumed at t = " in rep["faults"][0]["detail"], rep["faults"]


@pytest.mark.parametrize("start_", [True, False])
def test_the_record_and_its_text(start_: bool) -> None:
    ev = events.StateLoss(0.5, 500, 120.5, 480, 601 if not start_ else -1, 0 if start_ else 120, start_)
    assert ev.kind == ("state_loss" if start_ else "state_loss_end")
    assert events.from_text(ev.t, ev.tick, ev.kind, -1, ev.detail) == ev
    assert events.decode(events.topic(ev), events.encode(ev)) == ev


def test_restart_moves_the_laws_time_not_the_references() -> None:
    """Tick.restart: the law runs at t − t_origin with ω0 from the state's s; ctc's q̈_d and nfppc's open window stay
    on the run's time."""
    run = build(load_config("paper-case1", ["controller.kind=\"ctc\""], duration=1.0))
    tick = Tick(run, ring=None)
    c = tick.ctrl
    before = np.zeros(N)
    reference_accel(0.7, c.R, before)
    c.S[Mem.T1] = [0.3, -np.inf]  # a window open on joint 0 since t = 0.3 s, none on joint 1
    q, dq = np.array([0.1, -0.2]), np.array([0.5, 0.0])
    tick.restart(0.5, q, dq)
    assert tick.t_origin == 0.5 and c.S[Mem.T1][0] == pytest.approx(-0.2) and c.S[Mem.T1][1] == -np.inf
    after = np.zeros(N)
    reference_accel(0.7 - tick.t_origin, c.R, after)
    np.testing.assert_allclose(after, before, rtol=0, atol=1e-12)
    q_d, dq_d = run.ref.at(0.5)
    s = dq - dq_d + 20.0 * (q - q_d)  # (16), Λ = 20
    np.testing.assert_allclose(c.P[Param.OMEGA0], 2 * np.abs(s) + 0.03, rtol=1e-12)
    tick.law(0.5, q, dq)  # the law's time is 0 here: ω = ω0 and |ξ| = |s|/ω0 < ½
    np.testing.assert_allclose(c.omega, c.P[Param.OMEGA0], rtol=1e-15)
    assert (np.abs(c.xi) < 0.5).all()


@pytest.mark.parametrize("kind", ["ctc", "nfppc"])
def test_the_next_run_starts_from_the_configured_parameters_not_the_restarted_ones(kind: str) -> None:
    """A restart changes P (ω0, ctc's reference phase) and t_origin; the run's next start (warm_up, or a new Tick
    on the same Run) gives back the configured block bit for bit and t_origin = 0."""
    run = build(load_config("paper-case1", [f"controller.kind=\"{kind}\""], duration=1.0))
    c = run.ctrl
    configured = c.P.copy()
    tick = Tick(run, ring=None)
    q, dq = np.array([0.1, -0.2]), np.array([0.5, 0.0])
    tick.restart(0.5, q, dq)
    tick.restart(0.8, q, dq)  # a second loss in the same run: the configured block is still the one kept
    assert not np.array_equal(c.P[Param.OMEGA0], configured[Param.OMEGA0])
    if kind == "ctc":
        assert not np.array_equal(c.R, configured[Param.REF:])
    tick.warm_up()
    assert tick.t_origin == 0.0 and c.P.tobytes() == configured.tobytes()
    tick.restart(0.5, q, dq)
    again = Tick(run, ring=None)  # a driver's next run builds its own Tick on the same Run
    assert again.t_origin == 0.0 and c.P.tobytes() == configured.tobytes()
    # and the law of the next run is the configured one: the same τ as a fresh build's at the same state
    fresh = build(load_config("paper-case1", [f"controller.kind=\"{kind}\""], duration=1.0))
    want = Tick(fresh, ring=None).law(0.3, q, dq).copy()
    np.testing.assert_array_equal(again.law(0.3, q, dq), want)
