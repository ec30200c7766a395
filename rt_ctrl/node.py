"""The controller node: the law on a fixed-rate loop (real time) or in lock-step, over a port.

Real time: absolute deadlines (rt_link.rt.RateClock), aligned once to the arrival of the
plant's first state; each tick takes the newest state, runs the law, sends the command and
taps one telemetry row into a ring that another process drains (the loop never waits on it).
Tick k runs at the controller's time t = k·dt (dt = 1/rate_hz, from tick 0's deadline): the
command's t and the row's t are that. The reference and the law run at the time of the state
used: t, or t − n·dt when the state lags n plant periods behind the tick (none new for n ticks,
or a plant that fell behind); the state's stamp gives its age (`state_age_ns`). The wall-clock
time of tick 0's deadline goes to the recorder once, as a `clock` event
(telemetry.mcap_sink.CLOCK_EVENT), before the first tick.
A state older than `safety.state_timeout_ms` is a fault: the safe torque is commanded, a
`fault` event logged, and the node stops with a non-zero exit.

Lock-step: waits for state k, answers it, and repeats; deterministic (bit-identical to the
in-process simulation over a lossless float64 transport).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from rt_ctrl.reference import reference_kernel
from rt_ctrl.sim import EventTracker, Run, set_wall_start
from rt_ctrl.tap import columns, tap_ring, tap_row
from rt_link.base import (
    CTRL_FAULT,
    CTRL_STOPPING,
    PLANT_STOPPING,
    CmdMsg,
    ControllerPort,
    StateMsg,
)
from rt_link.rt import RateClock, StopFlag
from telemetry.mcap_sink import CLOCK_EVENT, clock_detail


class RowOut(Protocol):
    """Where the loop puts telemetry (telemetry.ring.ShmRing): header H and the row block F/I."""

    H: np.ndarray
    F: np.ndarray
    I: np.ndarray

    def try_reserve(self) -> int: ...  # row index, or -1 when full (the row is dropped and counted)
    def commit(self) -> None: ...
    def put_event(self, t: float, kind: str, joint: int = -1, detail: str = "", tick: int = 0) -> bool: ...


class NodeError(Exception):
    """The controller node stopped on a fault (no plant, or its port failed); message is one line."""


AGE_LIMIT_NS = 2**63 - 1  # a state age is kept in int64 columns: a hostile stamp cannot overflow them
# "stamp" alignment trusts the plant's stamp only when it reads as this host's recent CLOCK_MONOTONIC
STAMP_ALIGN_WINDOW_NS = 1_000_000_000


def one_line(exc: BaseException, limit: int = 200) -> str:
    """An exception as one short line: 'Type: message' (newlines folded, cut at `limit` characters)."""
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return text if len(text) <= limit else text[: limit - 1] + "…"


@dataclass
class CtrlReport:
    """What the controller node did (the loop's own counters)."""

    ticks: int = 0
    no_new_state: int = 0
    overruns: int = 0
    skipped: int = 0
    stalls: int = 0
    resends: int = 0
    bus_errors: int = 0  # exceptions raised by the port (each a fault: the node stops)
    fault: str = ""
    exit_reason: str = ""
    wall_start_ns: int | None = None  # wall-clock time (ns since the Unix epoch) of t = 0
    lateness_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    compute_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    state_age_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    events: list[dict[str, Any]] = field(default_factory=list)


def _emit(rep: CtrlReport, out: RowOut | None, evs: list[dict[str, Any]]) -> None:
    for ev in evs:
        rep.events.append(ev)
        if out is not None:
            out.put_event(ev["t"], ev["kind"], ev["joint"], ev["detail"], ev["tick"])


_SHORT = {"accepted": "acc", "seq_gaps": "gaps"}


def counters_detail(counters: dict[str, int]) -> str:
    """Bus counters as one short event detail: 'acc=20000 gaps=0 corrupt=0 ...' (other zeros left out)."""
    keep = ("accepted", "seq_gaps", "corrupt")
    return " ".join(f"{_SHORT.get(k, k)}={v}" for k, v in counters.items() if v or k in keep)


def summary_events(rep: CtrlReport, port: ControllerPort, t: float, tick: int) -> list[dict[str, Any]]:
    """The closing `bus_counters` and `loop_summary` events of a run (the audit reads them)."""
    errs = f" bus_errors={rep.bus_errors}" if rep.bus_errors else ""
    return [dict(t=t, tick=tick, kind="bus_counters", joint=-1, detail=counters_detail(port.counters.as_dict())),
            dict(t=t, tick=tick, kind="loop_summary", joint=-1,
                 detail=f"overruns={rep.overruns} skipped={rep.skipped} stalls={rep.stalls} "
                        f"no_new_state={rep.no_new_state} ticks={rep.ticks}{errs}")]


def send_safe_stop(port: ControllerPort, cmd: CmdMsg, safe: np.ndarray, seq: int, rep: CtrlReport) -> bool:
    """Command the safe torque with CTRL_FAULT | CTRL_STOPPING; False (counted) if the port raised."""
    cmd.tau[:] = safe
    cmd.flags = CTRL_FAULT | CTRL_STOPPING
    cmd.seq = seq
    cmd.stamp_ns = time.monotonic_ns()
    try:
        port.send_cmd(cmd)
    except Exception:  # noqa: BLE001 - the bus is gone: nothing more to do than say so
        rep.bus_errors += 1
        return False
    return True


def rejected_note(port: ControllerPort) -> str:
    """'; states arriving but rejected: seq_jump=5 ...' when the port rejected frames (for a timeout's message)."""
    c = port.counters
    bad = {k: v for k, v in c.rejected.items() if v}
    if c.foreign:
        bad["foreign"] = c.foreign
    return "; frames rejected so far: " + " ".join(f"{k}={v}" for k, v in bad.items()) if bad else ""


def bus_fault(rep: CtrlReport, port: ControllerPort, cmd: CmdMsg, safe: np.ndarray, seq: int, what: str,
              exc: BaseException, t: float) -> str:
    """A port call raised: count it, set rep.fault (one line) and try to command the safe torque."""
    rep.bus_errors += 1
    sent = send_safe_stop(port, cmd, safe, seq, rep)
    rep.fault = (f"bus error in {what} at t = {t:.3f} s: {one_line(exc)}; "
                 + ("safe torque commanded" if sent else "the safe-torque command could not be sent"))
    return rep.fault


def warm_up(run: Run, n: int, out: RowOut | None = None) -> None:
    """Call every numba function of the tick once (cache load or compile), then reset the controller."""
    from rt_ctrl.tap import RowBlock

    q = np.zeros(n)
    tau = np.zeros(n)
    reference_kernel(0.0, run.ref.R, run.ref.q_d, run.ref.dq_d)
    run.ctrl.step(0.0, run.ref.q_d, run.ref.dq_d, run.ref.q_d, run.ref.dq_d, tau)
    rb = RowBlock(n, 1)
    tap_row(rb.F, rb.I, 0, rb.cols, 0.0, 0, q, q, q, q, run.ctrl.S, tau, 0, 0, 0)
    if out is not None:  # the fused ring tap on a scratch copy of the header: the row is never published
        H = out.H.copy()
        tap_ring(H, out.F, out.I, rb.cols, 0.0, 0, q, q, q, q, run.ctrl.S, tau, 0, 0, 0)
    run.ctrl.reset()


def wall_offset_ns(wall: Callable[[], int] = time.time_ns, mono: Callable[[], int] = time.monotonic_ns,
                   tries: int = 5) -> tuple[int, int]:
    """wall − CLOCK_MONOTONIC now, ns, and its uncertainty (half the tightest bracket), ns.

    Each try reads mono, wall, mono; the wall reading is paired with the midpoint of the two
    monotonic ones, and the try with the narrowest bracket wins (a few µs unless preempted).
    """
    best, width = 0, -1
    for _ in range(max(1, tries)):
        m1 = mono()
        w = wall()
        m2 = mono()
        if width < 0 or m2 - m1 < width:
            best, width = w - (m1 + m2) // 2, m2 - m1
    return best, (width + 1) // 2


def state_time(tick: int, seq: int, seq0: int, dt: float) -> float:
    """The controller time of the state with plant seq `seq` at tick `tick`: tick·dt less the periods
    the state lags behind tick (tick 0 answers state seq0; a stale, late or stalled plant's state lags)."""
    lag = tick - (seq - seq0)
    return (tick - lag) * dt if lag > 0 else tick * dt


def wait_first_state(port: ControllerPort, st: StateMsg, timeout_s: float, stop: StopFlag) -> int:
    """Block until the plant's first state; return its arrival time (CLOCK_MONOTONIC ns).

    Raises NodeError (one line) when none comes in time or the port raises.
    """
    end = time.monotonic() + timeout_s
    while not stop.flag:
        try:
            got = port.wait_state(st, 0.05)
        except Exception as exc:  # noqa: BLE001 - any port failure is one line, not a traceback
            raise NodeError(f"bus error while waiting for the plant's first state: {one_line(exc)}") from None
        if got:
            return time.monotonic_ns()
        if time.monotonic() > end:
            raise NodeError(f"no state from the plant within {timeout_s:g} s (is the plant running on this bus?)")
    raise NodeError("stopped before the plant answered")


def run_realtime(run: Run, port: ControllerPort, out: RowOut | None, spin_ns: int = 30_000,
                 stall_periods: int = 5, phase_ns: int = 250_000, align: str = "stamp",
                 startup_timeout_s: float = 15.0, stop: StopFlag | None = None) -> CtrlReport:
    """The real-time loop for run.ticks ticks (run.cfg.duration of tick time), a stop signal, or a fault.

    Tick k logs t = k·dt and evaluates the reference and the law at the state's time (t less the
    periods the state is stale); skipped ticks (overruns) leave gaps in t, never repeats.
    """
    cfg, ctrl, ref = run.cfg, run.ctrl, run.ref
    dt = run.dt
    n = cfg.n
    stop = stop or StopFlag.install()
    rep = CtrlReport()
    st = StateMsg(n)
    cmd = CmdMsg(n)
    tracker = EventTracker(ctrl)
    timeout_ns = int(cfg.safety.state_timeout_ms * 1e6)
    safe = np.array(cfg.safety.safe_torque)
    warm_up(run, n, out)
    wait_first_state(port, st, startup_timeout_s, stop)
    # Align on a fresh state (the first may have waited in the receive buffer): tick k runs phase_ns
    # after the plant publishes state k ("stamp": the plant's send stamp, one host) or after its
    # arrival ("arrival": any hosts, but the arrival carries the bus latency of that one frame).
    first = wait_first_state(port, st, 1.0, stop)
    clock = RateClock(cfg.rate_hz, spin_ns, stall_periods)
    # The stamp is used only when it reads as this host's clock a moment ago (not another host's
    # clock, nor a value that would put tick 0 years away); otherwise the arrival.
    stamp_ok = align == "stamp" and 0 <= first - st.stamp_ns <= STAMP_ALIGN_WINDOW_NS
    t0 = (st.stamp_ns if stamp_ok else first) + phase_ns
    seq0 = st.seq  # the plant's state seq that tick 0 answers (one state per plant period)
    behind = time.monotonic_ns() + clock.period_ns // 4 - t0
    if behind > 0:  # whole periods up to the first deadline not yet passed
        m = -(-behind // clock.period_ns)
        t0 += m * clock.period_ns
        seq0 += m
    clock.start(t0)
    off, _ = wall_offset_ns()
    rep.wall_start_ns = t0 + off  # the wall time of tick 0's deadline, t = 0
    if out is not None:
        out.put_event(0.0, CLOCK_EVENT, -1, clock_detail(rep.wall_start_ns), 0)
    cap = run.ticks + 16
    lat = np.zeros(cap, np.int64)
    comp = np.zeros(cap, np.int64)
    age = np.zeros(cap, np.int64)
    cols = columns(n) if out is not None else None
    q_d, dq_d, R, S = ref.q_d, ref.dq_d, ref.R, ctrl.S
    tau = cmd.tau
    last_seq = st.seq
    # A fault needs both: the state is older than the timeout, and this loop has run that many
    # ticks without a new one (so a pause of the whole host is a stall, not a dead plant).
    quiet_ticks = max(1, timeout_ns // clock.period_ns)
    quiet = 0
    last_rx = first
    k = 0
    sent = 0  # commands sent: their seq (one per frame, whatever ticks were skipped: the plant's window)
    while not stop.flag:
        late = clock.wait()
        wake = time.monotonic_ns()
        try:
            port.poll_state(st)
        except Exception as exc:  # noqa: BLE001 - a bus error is a fault, never a traceback
            t = clock.tick * dt
            bus_fault(rep, port, cmd, safe, sent, "poll_state", exc, t)
            _emit(rep, out, [dict(t=t, tick=clock.tick, kind="fault", joint=-1, detail=rep.fault)])
            break
        if st.seq == last_seq:
            rep.no_new_state += 1
            quiet += 1
        else:
            quiet = 0
            last_rx = wake
        last_seq = st.seq
        a = wake - st.stamp_ns  # state age (sender's stamp: meaningful on one host)
        if not -AGE_LIMIT_NS <= a <= AGE_LIMIT_NS:  # a stamp near 2**64 must not overflow the int64 columns
            a = AGE_LIMIT_NS if a > 0 else -AGE_LIMIT_NS
        t = clock.tick * dt  # the controller's time of this tick
        if st.flags & PLANT_STOPPING:  # an accepted frame of this run: the plant ended before the run did
            rep.exit_reason = "plant stopped"
            rep.fault = (f"the plant stopped (its stopping frame, state seq {st.seq}) at t = {t:.3f} s, before "
                         f"the run's end")
            _emit(rep, out, [dict(t=t, tick=clock.tick, kind="fault", joint=-1, detail=rep.fault)])
            break
        if wake - last_rx > timeout_ns and quiet >= quiet_ticks:
            rep.fault = (f"plant state timeout: no new state for {(wake - last_rx) / 1e6:.1f} ms (limit "
                         f"{cfg.safety.state_timeout_ms:g} ms) at t = {t:.3f} s, last state seq {st.seq} "
                         f"(state t = {st.t:.3f} s){rejected_note(port)}")
            if not send_safe_stop(port, cmd, safe, sent, rep):
                rep.fault += "; the safe-torque command could not be sent"
            _emit(rep, out, [dict(t=t, tick=clock.tick, kind="fault", joint=-1, detail=rep.fault)])
            break
        if clock.tick >= run.ticks:
            rep.exit_reason = "duration reached"
            break
        # The law runs at the time of the state it has (an error against this tick's reference
        # would be off by about Λ·q̇_d·dt per period of staleness: half of ω_Tf on the paper's circle).
        t_state = state_time(clock.tick, st.seq, seq0, dt)
        reference_kernel(t_state, R, q_d, dq_d)
        ctrl.step(t_state, st.q, st.dq, q_d, dq_d, tau)
        cmd.seq = sent
        cmd.state_seq = st.seq  # any seq the codec decoded: the wire's ref_seq carries it (u64)
        cmd.t = t
        cmd.flags = CTRL_FAULT if ctrl.fault else 0
        cmd.stamp_ns = time.monotonic_ns()
        try:
            port.send_cmd(cmd)
        except Exception as exc:  # noqa: BLE001 - a bus error is a fault, never a traceback
            bus_fault(rep, port, cmd, safe, sent + 1, "send_cmd", exc, t)
            _emit(rep, out, [dict(t=t, tick=clock.tick, kind="fault", joint=-1, detail=rep.fault)])
            break
        sent += 1
        c = time.monotonic_ns() - wake
        if out is not None:
            tap_ring(out.H, out.F, out.I, cols, t, clock.tick, st.q, st.dq, q_d, dq_d, S, tau, late, c, a)
        if ctrl.flags:
            _emit(rep, out, tracker.events(t, clock.tick, ctrl.flags))
        if k < cap:
            lat[k] = late
            comp[k] = c
            age[k] = a
        k += 1
        missed = clock.advance()
        if missed:  # the event is the overrunning tick's (t, tick); the detail says where the clock went
            _emit(rep, out, [dict(t=t, tick=clock.tick - 1 - missed, kind="overrun", joint=-1,
                                  detail=f"skipped to tick {clock.tick}; {clock.skipped} skipped so far")])
    if not rep.exit_reason and not rep.fault:
        rep.exit_reason = "stopped by signal"
    if not rep.fault:
        cmd.flags = CTRL_STOPPING
        cmd.seq = sent
        tau[:] = safe
        cmd.stamp_ns = time.monotonic_ns()
        try:
            port.send_cmd(cmd)
        except Exception as exc:  # noqa: BLE001 - the last command could not go out: a fault
            rep.bus_errors += 1
            rep.fault = f"bus error in send_cmd (the stop command) at t = {clock.tick * dt:.3f} s: {one_line(exc)}"
            _emit(rep, out, [dict(t=clock.tick * dt, tick=clock.tick, kind="fault", joint=-1, detail=rep.fault)])
    rep.ticks = k
    rep.overruns, rep.skipped, rep.stalls = clock.overruns, clock.skipped, clock.stalls
    _emit(rep, out, summary_events(rep, port, clock.tick * dt, clock.tick))
    m = min(k, cap)
    rep.lateness_ns, rep.compute_ns, rep.state_age_ns = lat[:m], comp[:m], age[:m]
    return rep


def run_lockstep(run: Run, port: ControllerPort, sink: Any | None, resend_ms: float = 20.0,
                 startup_timeout_s: float = 15.0, idle_timeout_s: float = 5.0, stop: StopFlag | None = None,
                 progress: Callable[[int, int], None] | None = None) -> tuple[CtrlReport, np.ndarray]:
    """Lock-step over a port: state k in, command k out, for run.ticks ticks. Returns (report, rows)."""
    from rt_ctrl.tap import RowBlock

    cfg, ctrl, ref = run.cfg, run.ctrl, run.ref
    n = cfg.n
    stop = stop or StopFlag.install()
    rep = CtrlReport()
    st = StateMsg(n)
    cmd = CmdMsg(n)
    tracker = EventTracker(ctrl)
    warm_up(run, n)
    wait_first_state(port, st, startup_timeout_s, stop)
    rep.wall_start_ns = time.time_ns()  # the simulation starts: state 0 is here
    if sink is not None:
        set_wall_start(sink, rep.wall_start_ns)
    rb = RowBlock(n, max(run.ticks, 1))
    q_d, dq_d, R, S = ref.q_d, ref.dq_d, ref.R, ctrl.S
    tau = cmd.tau
    k = 0
    have = True  # st holds state 0 already
    last_heard = time.monotonic()
    safe = np.array(cfg.safety.safe_torque)
    bus_failed = False

    def emit(evs: list[dict[str, Any]]) -> None:
        rep.events.extend(evs)
        if sink is not None:
            for ev in evs:
                sink.write_event(ev["t"], ev["kind"], ev["joint"], ev["detail"], ev["tick"])

    def failed(what: str, exc: Exception) -> None:
        bus_fault(rep, port, cmd, safe, k + 1, what, exc, st.t)
        emit([dict(t=st.t, tick=k, kind="fault", joint=-1, detail=rep.fault)])

    while k < run.ticks and not stop.flag:
        if not have:
            try:
                got = port.wait_state(st, resend_ms * 1e-3)
                if not got and k > 0 and time.monotonic() - last_heard <= idle_timeout_s:
                    rep.resends += 1
                    port.send_cmd(cmd)
            except Exception as exc:  # noqa: BLE001 - a bus error is a fault, never a traceback
                failed("wait_state/send_cmd", exc)
                bus_failed = True
                break
            if not got:
                if time.monotonic() - last_heard > idle_timeout_s:
                    rep.fault = (f"no new state from the plant for {idle_timeout_s:g} s at tick {k} (lock-step)"
                                 f"{rejected_note(port)}")
                    if port.counters.rejected["repeated"]:
                        rep.fault += " (a plant that re-sends its state has not accepted our command: see its counters)"
                    break
                continue
            last_heard = time.monotonic()
        have = False
        if st.flags & PLANT_STOPPING:
            rep.fault = f"plant stopped at tick {k}"
            break
        if st.seq != k:
            continue
        t = st.t
        reference_kernel(t, R, q_d, dq_d)
        ctrl.step(t, st.q, st.dq, q_d, dq_d, tau)
        cmd.seq = k
        cmd.state_seq = st.seq
        cmd.t = t
        cmd.flags = 0
        cmd.stamp_ns = time.monotonic_ns()
        try:
            port.send_cmd(cmd)
        except Exception as exc:  # noqa: BLE001 - a bus error is a fault, never a traceback
            failed("send_cmd", exc)
            bus_failed = True
            break
        tap_row(rb.F, rb.I, k, rb.cols, t, k, st.q, st.dq, q_d, dq_d, S, tau, 0, 0, 0)
        if ctrl.flags:
            emit(tracker.events(t, k, ctrl.flags))
        k += 1
        if progress is not None and (k % 1000 == 0 or k == run.ticks):
            progress(k, run.ticks)
    if not bus_failed:  # (after a bus error the fault path already sent the safe stop, if it could)
        cmd.flags = CTRL_STOPPING
        cmd.seq = k  # a new seq, or the plant would drop it as a repeat
        cmd.stamp_ns = time.monotonic_ns()
        try:
            port.send_cmd(cmd)
        except Exception as exc:  # noqa: BLE001 - the last command could not go out: a fault
            rep.bus_errors += 1
            rep.fault = rep.fault or f"bus error in send_cmd (the stop command) at tick {k}: {one_line(exc)}"
            emit([dict(t=st.t, tick=k, kind="fault", joint=-1, detail=rep.fault)])
    rep.ticks = k
    rep.exit_reason = "done" if k == run.ticks and not rep.fault else (rep.fault or "stopped by signal")
    emit(summary_events(rep, port, st.t, k))
    rows = rb.rows[:k]
    if sink is not None and k:
        sink.write_rows(rows)
    return rep, rows
