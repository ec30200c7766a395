"""The controller node: the law on a fixed-rate loop (real time) or in lock-step, over a port.

Both loops run the run's one tick (rt_ctrl.tick: reference, law, tap, events) and send the command
between the law and the tap.

Real time: absolute deadlines (rt_link.rt.RateClock), aligned once to the arrival of the
plant's first state; each tick takes the newest state, runs the law, sends the command and
taps one telemetry row into a ring that another process drains (the loop never waits on it).
Tick k runs at the controller's time t = k·dt (dt = 1/rate_hz, from tick 0's deadline): the
command's t and the row's t are that. The reference and the law run at the time of the state
used: t, or t − n·dt when the state lags n plant periods behind the tick (none new for n ticks,
or a plant that fell behind); the state's stamp gives its age (`state_age_ns`). The wall-clock
time of tick 0's deadline goes to the recorder once, as a `Clock` record (telemetry.events),
before the first tick. A state older than `safety.state_timeout_ms` is a fault: the safe torque
is commanded, a `Fault` logged, and the node stops with a non-zero exit. With
`safety.on_state_loss = "resume"` it is a state loss instead: the safe torque is commanded, a
`StateLoss` logged, and the clock runs on without the law or rows (those ticks are absent from the
log); a new state within `safety.resume_within_s` resumes the control there, the envelope
restarted from that state (`Tick.restart`), else the node stops with the state-timeout fault. The
timeouts read the loop clock's time (`RateClock.now`), so they run on a simulated clock as they do
on the host's.

Lock-step: waits for state k, answers it, and repeats; deterministic (bit-identical to the
in-process simulation over a lossless float64 transport).

Neither loop installs signal handlers: the caller gives the StopFlag (the command line installs it).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rt_ctrl.run import Run
from rt_ctrl.tap import RowBlock
from rt_ctrl.tick import RowOut, Tick, set_wall_start
from rt_link.base import (
    CTRL_FAULT,
    CTRL_STOPPING,
    PLANT_STOPPING,
    CmdMsg,
    ControllerPort,
    StateMsg,
)
from rt_link.rt import RateClock, StopFlag
from telemetry import events
from telemetry.events import Event
from telemetry.sinks import Sink

Now = Callable[[], int]  # a CLOCK_MONOTONIC reading, ns
Put = Callable[[Event], Any]  # where a node's event records go besides its report (the ring, the sink)


class NodeError(Exception):
    """The controller node stopped on a fault (no plant, or its port failed); message is one line."""


AGE_LIMIT_NS = 2**63 - 1  # a state age is kept in int64 columns: a hostile stamp cannot overflow them
# "stamp" alignment trusts the plant's stamp only when it reads as this host's recent CLOCK_MONOTONIC
STAMP_ALIGN_WINDOW_NS = 1_000_000_000
# The real-time run's last command (CTRL_STOPPING) goes out this many times, new seqs, STOP_GAP_S apart: through
# routers one plant in eight missed a single one (its cmd publisher drops under congestion) and was orphaned
STOP_REPEATS = 3
STOP_GAP_S = 0.002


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
    state_losses: int = 0  # states lost and waited for (safety.on_state_loss = "resume"), resumed or not
    lost_ticks: int = 0  # ticks without the law while the states were lost (absent from the log)
    fault: str = ""
    exit_reason: str = ""
    wall_start_ns: int | None = None  # wall-clock time (ns since the Unix epoch) of t = 0
    lateness_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    compute_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    state_age_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    events: list[Event] = field(default_factory=list)
    events_lost: int = 0  # records the ring could not take (an encoding failure; a full ring counts its own drops)


def _emit(rep: CtrlReport, put: Put | None, evs: Sequence[Event]) -> None:
    for ev in evs:
        rep.events.append(ev)
        if put is not None:
            try:
                put(ev)
            except Exception:  # noqa: BLE001 - telemetry never stops the loop: the record is dropped and counted
                rep.events_lost += 1


def _fault(rep: CtrlReport, put: Put | None, t: float, tick: int, cause: str) -> None:
    """Log rep.fault as a Fault record of this cause."""
    _emit(rep, put, [events.Fault(t, tick, cause, rep.fault)])


def summary_events(rep: CtrlReport, port: ControllerPort, t: float, tick: int) -> list[Event]:
    """The closing BusCounters and LoopSummary records of a run (the audit reads them)."""
    return [events.BusCounters.of(t, tick, port.counters.as_dict(), "controller"),
            events.LoopSummary(t, tick, rep.overruns, rep.skipped, rep.stalls, rep.no_new_state, rep.ticks,
                               rep.bus_errors)]


def send_safe_stop(port: ControllerPort, cmd: CmdMsg, safe: np.ndarray, seq: int, rep: CtrlReport,
                   now: Now = time.monotonic_ns, flags: int = CTRL_FAULT | CTRL_STOPPING) -> bool:
    """Command the safe torque with `flags` (default CTRL_FAULT | CTRL_STOPPING: the plant stops); False (counted)
    if the port raised."""
    cmd.tau[:] = safe
    cmd.flags = flags
    cmd.seq = seq
    cmd.stamp_ns = now()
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
              exc: BaseException, t: float, now: Now = time.monotonic_ns) -> str:
    """A port call raised: count it, set rep.fault (one line) and try to command the safe torque."""
    rep.bus_errors += 1
    sent = send_safe_stop(port, cmd, safe, seq, rep, now)
    rep.fault = (f"bus error in {what} at t = {t:.3f} s: {one_line(exc)}; "
                 + ("safe torque commanded" if sent else "the safe-torque command could not be sent"))
    return rep.fault


def _send_stop(port: ControllerPort, cmd: CmdMsg, seq: int, rep: CtrlReport, now: Now) -> str:
    """Send the run's last command (CTRL_STOPPING, a new seq: the plant drops a repeat); '' when it went out,
    else the error in one line (counted in rep.bus_errors)."""
    cmd.flags = CTRL_STOPPING
    cmd.seq = seq
    cmd.stamp_ns = now()
    try:
        port.send_cmd(cmd)
    except Exception as exc:  # noqa: BLE001 - the last command could not go out: a fault
        rep.bus_errors += 1
        return one_line(exc)
    return ""


def wall_offset_ns(wall: Callable[[], int] = time.time_ns, mono: Now = time.monotonic_ns,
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


class StateLossWatch:
    """safety.on_state_loss = "resume": the real-time loop's state while the plant's states are lost.

    `begin` at the state timeout; then each tick `back` (a new state: log the end, resume) or `expired`
    (none within resume_within_s, s, and as many ticks: a pause of the whole host is no lost state).
    """

    def __init__(self, resume_within_s: float, period_ns: int) -> None:
        self.limit_s = float(resume_within_s)
        self.limit_ns = int(self.limit_s * 1e9)
        self.limit_ticks = max(1, self.limit_ns // period_ns)
        self.tick = -1  # the tick the loss began (-1: states not lost)
        self.wake_ns = 0  # ... its wake time, and the arrival of the last new state before it
        self.rx_ns = 0
        self.seq = -1  # the last state seq before the loss

    @property
    def lost(self) -> bool:
        return self.tick >= 0

    def begin(self, t: float, tick: int, wake_ns: int, rx_ns: int, seq: int) -> events.StateLoss:
        self.tick, self.wake_ns, self.rx_ns, self.seq = tick, wake_ns, rx_ns, seq
        return events.StateLoss(t, tick, (wake_ns - rx_ns) / 1e6, seq)

    def expired(self, wake_ns: int, tick: int) -> bool:
        return wake_ns - self.wake_ns > self.limit_ns and tick - self.tick >= self.limit_ticks

    def back(self, t: float, tick: int, wake_ns: int, seq: int) -> events.StateLoss:
        rec = events.StateLoss(t, tick, (wake_ns - self.rx_ns) / 1e6, self.seq, seq, tick - self.tick, start=False)
        self.tick = -1
        return rec


def state_time(tick: int, seq: int, seq0: int, dt: float) -> float:
    """The controller time of the state with plant seq `seq` at tick `tick`: tick·dt less the periods
    the state lags behind tick (tick 0 answers state seq0; a stale, late or stalled plant's state lags)."""
    lag = tick - (seq - seq0)
    return (tick - lag) * dt if lag > 0 else tick * dt


def wait_first_state(port: ControllerPort, st: StateMsg, timeout_s: float, stop: StopFlag,
                     now: Now = time.monotonic_ns) -> int:
    """Block until the plant's first state; return its arrival time (`now`, CLOCK_MONOTONIC ns).

    Raises NodeError (one line) when none comes within timeout_s (s, on `now`) or the port raises.
    """
    end = now() + int(timeout_s * 1e9)
    while not stop.flag:
        try:
            got = port.wait_state(st, 0.05)
        except Exception as exc:  # noqa: BLE001 - any port failure is one line, not a traceback
            raise NodeError(f"bus error while waiting for the plant's first state: {one_line(exc)}") from None
        if got:
            return now()
        if now() > end:
            raise NodeError(f"no state from the plant within {timeout_s:g} s (is the plant running on this bus?)")
    raise NodeError("stopped before the plant answered")


def run_realtime(run: Run, port: ControllerPort, out: RowOut | None, spin_ns: int = 30_000,
                 stall_periods: int = 5, phase_ns: int = 250_000, align: str = "stamp",
                 startup_timeout_s: float = 15.0, stop: StopFlag | None = None,
                 clock: RateClock | None = None) -> CtrlReport:
    """The real-time loop, for run.ticks ticks (run.cfg.duration of tick time), until a stop, or a fault.

    With safety.on_state_loss = "resume", a state loss holds the safe torque until two consecutive ticks have a
    new state each: the control resumes on the second (a lone state may be a backlog one, flushed on a reconnect).

    Parameters
    ----------
    run : Run
        The run (`rt_ctrl.run.build`); its tick period dt = 1 / rate_hz, s.
    port : ControllerPort
        The controller's end of the bus.
    out : RowOut or None
        The telemetry ring the rows and event records go to (another process drains it), or none.
    spin_ns : int
        The clock's busy-spin before each deadline, ns (with `stall_periods`: the default clock's).
    stall_periods : int
        A wake-up later than this many periods counts as a host stall.
    phase_ns : int
        Tick k's deadline is phase_ns after the plant publishes state k, ns; at least a quarter period.
    align : str
        "stamp": align on the plant's send stamp (one host); "arrival": on the first state's arrival.
    startup_timeout_s : float
        How long to wait for the plant's first state, s.
    stop : StopFlag, optional
        Ends the loop when set (the caller installs it as a signal handler, or not); default: a new one.
    clock : RateClock, optional
        The loop's clock; its `now` (ns) is also the clock of the state timeout and the stamps.
        Default: RateClock(rate_hz, spin_ns, stall_periods) on CLOCK_MONOTONIC.

    Returns
    -------
    CtrlReport
        Tick k logs t = k·dt and evaluates the reference and the law at the state's time (t less the
        periods the state is stale); skipped ticks (overruns) leave gaps in t, never repeats.

    Raises
    ------
    NodeError
        No first state within startup_timeout_s, a port error before the loop, or a stop before the plant answered.
    """
    cfg, ctrl = run.cfg, run.ctrl
    dt = run.dt
    n = cfg.n
    stop = StopFlag() if stop is None else stop
    clock = RateClock(cfg.rate_hz, spin_ns, stall_periods) if clock is None else clock
    mono = clock.now
    rep = CtrlReport()
    st = StateMsg(n)
    cmd = CmdMsg(n)
    tick = Tick(run, cmd.tau, ring=out)
    put = out.put_event if out is not None else None
    timeout_ns = int(cfg.safety.state_timeout_ms * 1e6)
    safe = np.array(cfg.safety.safe_torque)
    sec = cfg.section("safety")
    resume = sec.get("on_state_loss", "stop") == "resume"
    loss = StateLossWatch(float(sec.get("resume_within_s", 2.0)), clock.period_ns)
    beat = getattr(out, "beat", None)  # the ring's heartbeat
    tick.warm_up()
    wait_first_state(port, st, startup_timeout_s, stop, mono)
    # Align on a fresh state (the first may have waited in the receive buffer): tick k runs phase_ns
    # after the plant publishes state k ("stamp": the plant's send stamp, one host) or after its
    # arrival ("arrival": any hosts, but the arrival carries the bus latency of that one frame).
    first = wait_first_state(port, st, 1.0, stop, mono)
    # The stamp is used only when it reads as this host's clock a moment ago (not another host's
    # clock, nor a value that would put tick 0 years away); otherwise the arrival.
    stamp_ok = align == "stamp" and 0 <= first - st.stamp_ns <= STAMP_ALIGN_WINDOW_NS
    # At least a quarter period after the publish: a tick the state has not reached yet answers the one
    # before (a period old, its command late at the plant), and the plant latches at rt.apply_phase (0.7)
    # whatever the phase, so a later tick costs nothing. A quarter period is 250 µs at 1 kHz; at 250 Hz a
    # 250 µs phase lost the race with the state's delivery on 25-57 % of the ticks (measured, one host).
    t0 = (st.stamp_ns if stamp_ok else first) + max(phase_ns, clock.period_ns // 4)
    seq0 = st.seq  # the plant's state seq that tick 0 answers (one state per plant period)
    behind = mono() + clock.period_ns // 4 - t0
    if behind > 0:  # whole periods up to the first deadline not yet passed
        m = -(-behind // clock.period_ns)
        t0 += m * clock.period_ns
        seq0 += m
    clock.start(t0)
    off, _ = wall_offset_ns(mono=mono)
    rep.wall_start_ns = t0 + off  # the wall time of tick 0's deadline, t = 0
    if put is not None:
        put(events.Clock(0.0, 0, rep.wall_start_ns))
    cap = run.ticks + 16
    lat = np.zeros(cap, np.int64)
    comp = np.zeros(cap, np.int64)
    age = np.zeros(cap, np.int64)
    law, tap = tick.law, tick.tap
    tau = cmd.tau
    last_seq = st.seq
    # A fault needs both: the state is older than the timeout, and this loop has run that many
    # ticks without a new one (so a pause of the whole host is a stall, not a dead plant).
    quiet_ticks = max(1, timeout_ns // clock.period_ns)
    quiet = 0
    fresh = False  # (while the states are lost) the last tick had a new state: a new one now resumes the control
    last_rx = first
    k = 0
    sent = 0  # commands sent: their seq (one per frame, whatever ticks were skipped: the plant's window)
    while not stop.flag:
        late = clock.wait()
        wake = mono()
        t = clock.tick * dt  # the controller's time of this tick
        try:
            port.poll_state(st)
        except Exception as exc:  # noqa: BLE001 - a bus error is a fault, never a traceback
            bus_fault(rep, port, cmd, safe, sent, "poll_state", exc, t, mono)
            _fault(rep, put, t, clock.tick, events.CAUSE_BUS)
            break
        if st.seq == last_seq:
            rep.no_new_state += not loss.lost
            quiet += 1
        else:
            quiet = 0
            last_rx = wake
        last_seq = st.seq
        a = wake - st.stamp_ns  # state age (sender's stamp: meaningful on one host)
        if not -AGE_LIMIT_NS <= a <= AGE_LIMIT_NS:  # a stamp near 2**64 must not overflow the int64 columns
            a = AGE_LIMIT_NS if a > 0 else -AGE_LIMIT_NS
        if st.flags & PLANT_STOPPING:  # an accepted frame of this run: the plant ended before the run did
            rep.exit_reason = "plant stopped"
            rep.fault = (f"the plant stopped (its stopping frame, state seq {st.seq}) at t = {t:.3f} s, before "
                         f"the run's end")
            _fault(rep, put, t, clock.tick, events.CAUSE_PLANT_STOPPED)
            break
        if fresh and quiet == 0:  # (lost) a second new state in a row, not a stopping one: resume here
            fresh = False
            rep.lost_ticks += clock.tick - loss.tick
            _emit(rep, put, [loss.back(t, clock.tick, wake, st.seq)])
            seq0 = st.seq - clock.tick  # this state is this tick's (the plant may have fallen behind meanwhile)
            tick.restart(t, st.q, st.dq)
        elif (wake - last_rx > timeout_ns and quiet >= quiet_ticks) or loss.lost:
            # A lone new state may be a backlog one (queued on the way during the outage, flushed on the reconnect):
            # the control resumes only on the next tick's new state, if it brings one (no stamps compared: any hosts)
            fresh = loss.lost and quiet == 0
            if resume and not loss.lost:  # the safe torque (the plant goes on), then wait for the states
                rep.state_losses += 1
                cmd.state_seq, cmd.t = st.seq, t
                if send_safe_stop(port, cmd, safe, sent, rep, mono, CTRL_FAULT):
                    sent += 1
                _emit(rep, put, [loss.begin(t, clock.tick, wake, last_rx, st.seq)])
            if resume and not loss.expired(wake, clock.tick) and clock.tick < run.ticks:
                if beat is not None:  # no rows meanwhile: the recorder must not take the loop for gone
                    beat()
                missed = clock.advance()
                if missed:  # (a host stall while waiting)
                    _emit(rep, put, [events.Overrun(t, clock.tick - 1 - missed, clock.tick, clock.skipped)])
                continue
            waited = (f", then {loss.limit_s:g} s on the safe torque (safety.resume_within_s)" if loss.lost and
                      clock.tick < run.ticks else ", and none until the run's end" if loss.lost else "")
            rep.fault = (f"plant state timeout: no new state for {(wake - last_rx) / 1e6:.1f} ms (limit "
                         f"{cfg.safety.state_timeout_ms:g} ms{waited}) at t = {t:.3f} s, last state seq {st.seq} "
                         f"(state t = {st.t:.3f} s){rejected_note(port)}")
            if loss.lost:
                rep.lost_ticks += clock.tick - loss.tick
            if not send_safe_stop(port, cmd, safe, sent, rep, mono):
                rep.fault += "; the safe-torque command could not be sent"
            _fault(rep, put, t, clock.tick, events.CAUSE_STATE_TIMEOUT)
            break
        if clock.tick >= run.ticks:
            rep.exit_reason = "duration reached"
            break
        # The law runs at the time of the state it has (an error against this tick's reference
        # would be off by about Λ·q̇_d·dt per period of staleness: half of ω_Tf on the paper's circle).
        law(state_time(clock.tick, st.seq, seq0, dt), st.q, st.dq)
        cmd.seq = sent
        cmd.state_seq = st.seq  # any seq the codec decoded: the wire's ref_seq carries it (u64)
        cmd.t = t
        cmd.flags = CTRL_FAULT if ctrl.fault else 0
        cmd.stamp_ns = mono()
        try:
            port.send_cmd(cmd)
        except Exception as exc:  # noqa: BLE001 - a bus error is a fault, never a traceback
            bus_fault(rep, port, cmd, safe, sent + 1, "send_cmd", exc, t, mono)
            _fault(rep, put, t, clock.tick, events.CAUSE_BUS)
            break
        sent += 1
        c = mono() - wake
        evs = tap(t, clock.tick, st.q, st.dq, late, c, a)
        if evs:
            _emit(rep, put, evs)
        if k < cap:
            lat[k] = late
            comp[k] = c
            age[k] = a
        k += 1
        missed = clock.advance()
        if missed:  # the record is the overrunning tick's (t, tick); skipped_to says where the clock went
            _emit(rep, put, [events.Overrun(t, clock.tick - 1 - missed, clock.tick, clock.skipped)])
    if not rep.exit_reason and not rep.fault:
        rep.exit_reason = "stopped by signal"
    if not rep.fault:
        tau[:] = safe
        for i in range(STOP_REPEATS):  # the last command, a few times: one frame may be dropped on the way
            err = _send_stop(port, cmd, sent + i, rep, mono)
            if err:
                rep.fault = f"bus error in send_cmd (the stop command) at t = {clock.tick * dt:.3f} s: {err}"
                _fault(rep, put, clock.tick * dt, clock.tick, events.CAUSE_BUS)
                break
            if i + 1 < STOP_REPEATS:
                time.sleep(STOP_GAP_S)
    rep.ticks = k
    rep.overruns, rep.skipped, rep.stalls = clock.overruns, clock.skipped, clock.stalls
    _emit(rep, put, summary_events(rep, port, clock.tick * dt, clock.tick))
    m = min(k, cap)
    rep.lateness_ns, rep.compute_ns, rep.state_age_ns = lat[:m], comp[:m], age[:m]
    return rep


def run_lockstep(run: Run, port: ControllerPort, sink: Sink | None, resend_ms: float = 20.0,
                 startup_timeout_s: float = 15.0, idle_timeout_s: float = 5.0, stop: StopFlag | None = None,
                 progress: Callable[[int, int], None] | None = None,
                 now: Now = time.monotonic_ns) -> tuple[CtrlReport, np.ndarray]:
    """Lock-step over a port: state k in, command k out, for run.ticks ticks.

    Parameters
    ----------
    run : Run
        The run (`rt_ctrl.run.build`).
    port : ControllerPort
        The controller's end of the bus.
    sink : Sink or None
        Takes the event records as they happen and the rows at the end (and the wall-clock start).
    resend_ms : float
        Re-send the last command when no state came for this long, ms (a lost frame does not stall the run).
    startup_timeout_s : float
        How long to wait for the plant's first state, s.
    idle_timeout_s : float
        No new state for this long ends the run with a fault, s.
    stop : StopFlag, optional
        Ends the loop when set (the caller installs it as a signal handler, or not); default: a new one.
    progress : callable, optional
        progress(ticks done, run.ticks), every 1000 ticks and at the end.
    now : callable
        The clock of the timeouts and the command stamps (CLOCK_MONOTONIC ns).

    Returns
    -------
    (CtrlReport, ndarray)
        The report, and one row per tick answered (bit-identical to `rt_ctrl.sim.simulate`'s over a
        lossless float64 transport).

    Raises
    ------
    NodeError
        No first state within startup_timeout_s, a port error before the loop, or a stop before the plant answered.
    """
    cfg = run.cfg
    n = cfg.n
    stop = StopFlag() if stop is None else stop
    rep = CtrlReport()
    st = StateMsg(n)
    cmd = CmdMsg(n)
    tick = Tick(run, cmd.tau, block=RowBlock(n, max(run.ticks, 1)))
    put = sink.write_event if sink is not None else None
    tick.warm_up()
    wait_first_state(port, st, startup_timeout_s, stop, now)
    rep.wall_start_ns = time.time_ns()  # the simulation starts: state 0 is here
    if sink is not None:
        set_wall_start(sink, rep.wall_start_ns)
    k = 0
    have = True  # st holds state 0 already
    idle_ns = idle_timeout_s * 1e9
    last_heard = now()
    safe = np.array(cfg.safety.safe_torque)
    bus_failed = False

    def failed(what: str, exc: Exception) -> None:
        bus_fault(rep, port, cmd, safe, k + 1, what, exc, st.t, now)
        _fault(rep, put, st.t, k, events.CAUSE_BUS)

    while k < run.ticks and not stop.flag:
        if not have:
            try:
                got = port.wait_state(st, resend_ms * 1e-3)
                if not got and k > 0 and now() - last_heard <= idle_ns:
                    rep.resends += 1
                    port.send_cmd(cmd)
            except Exception as exc:  # noqa: BLE001 - a bus error is a fault, never a traceback
                failed("wait_state/send_cmd", exc)
                bus_failed = True
                break
            if not got:
                if now() - last_heard > idle_ns:
                    rep.fault = (f"no new state from the plant for {idle_timeout_s:g} s at tick {k} (lock-step)"
                                 f"{rejected_note(port)}")
                    if port.counters.rejected["repeated"]:
                        rep.fault += " (a plant that re-sends its state has not accepted our command: see its counters)"
                    _fault(rep, put, st.t, k, events.CAUSE_STATE_TIMEOUT)
                    break
                continue
            last_heard = now()
        have = False
        if st.flags & PLANT_STOPPING:
            rep.fault = f"plant stopped at tick {k}"
            _fault(rep, put, st.t, k, events.CAUSE_PLANT_STOPPED)
            break
        if st.seq != k:
            continue
        t = st.t
        tick.law(t, st.q, st.dq)
        cmd.seq = k
        cmd.state_seq = st.seq
        cmd.t = t
        cmd.flags = 0
        cmd.stamp_ns = now()
        try:
            port.send_cmd(cmd)
        except Exception as exc:  # noqa: BLE001 - a bus error is a fault, never a traceback
            failed("send_cmd", exc)
            bus_failed = True
            break
        evs = tick.tap(t, k, st.q, st.dq)
        if evs:
            _emit(rep, put, evs)
        k += 1
        if progress is not None and (k % 1000 == 0 or k == run.ticks):
            progress(k, run.ticks)
    if not bus_failed:  # (after a bus error the fault path already sent the safe stop, if it could)
        err = _send_stop(port, cmd, k, rep, now)
        if err:
            rep.fault = rep.fault or f"bus error in send_cmd (the stop command) at tick {k}: {err}"
            _fault(rep, put, st.t, k, events.CAUSE_BUS)
    rep.ticks = k
    rep.exit_reason = "done" if k == run.ticks and not rep.fault else (rep.fault or "stopped by signal")
    _emit(rep, put, summary_events(rep, port, st.t, k))
    rows = tick.take()
    if sink is not None and k:
        sink.write_rows(rows)
    return rep, rows
