"""The plant emulator node: the arm in its own process, on a bus.

Paced mode (hardware-in-the-loop style): a fixed-rate loop on the wall clock. Until the first
command arrives the arm holds its initial state (brakes on) and its time stays 0. Each period it
publishes the state sampled at the period start (as its sensor measures it, `plant.noise_*`,
`plant.encoder_bits`), latches the newest valid command at `rt.apply_phase` of the period
(zero-order hold; the previous command holds until then), and integrates the period. A command
that answers a state older than the watchdog's quiet window (more than `safety.command_timeout_ms`
of periods ago) is not applied and does not feed the watchdog (`stale_commands`): it was computed
from a world that is gone (a controller that was stopped and resumed). A command
older than `safety.command_timeout_ms` trips the watchdog: the safe torque is held until
commands come back, or for at most `safety.orphan_hold_s`: then the controller is taken for
gone and the node ends (exit 1). With no first command within `run.startup_timeout_s` it ends
too (exit 1). Both timeouts need the wall time and as many loop periods (a pause of the whole
host is not a missing controller).

Lock-step mode: publishes state k (measured), waits for the command answering it, integrates one
period with the plant's lock-step timing (`Plant.advance`: `plant.delay_periods`,
`plant.apply_phase`, as `rt-ctrl sim` in one process), publishes state k + 1. Each side re-sends
its last message when the other is silent for `bus.resend_ms`, so a lost frame does not stall
the run (a re-sent state is the same measurement, not a new sample); no command for
`run.startup_timeout_s` ends it (exit 1).

An exception from the port (`send_state`, `poll_cmd`, `wait_cmd`) ends either loop with status
`bus_error` and one line naming the call, never a traceback.

Exit status (`main_exit`): 0 only when the controller stopped the plant (its STOPPING frame);
1 when the controller is gone or never came (watchdog hold over, no first command, parent
gone) or the port failed, 128 + the signal for SIGTERM/SIGINT, 1 for anything else. The process also writes one
JSON line with its report and its bus counters to the file descriptor named by the
environment variable RTCTRL_REPORT_FD, when set (the launcher reads it after the plant exits).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from plant_emulator.plant import Plant
from rt_link.base import (
    CTRL_STOPPING,
    PLANT_LIMITED,
    PLANT_STOPPING,
    PLANT_WATCHDOG,
    CmdMsg,
    PlantPort,
    StateMsg,
)
from rt_link.rt import StopFlag

REPORT_FD_ENV = "RTCTRL_REPORT_FD"

# PlantReport.status values
STOPPED = "stopped"  # the controller's STOPPING frame: the only clean end
ORPHANED = "orphaned"  # the controller went away (watchdog hold over, lock-step silence, parent gone)
NO_CONTROLLER = "no_controller"  # no first command within the startup timeout
SIGNALLED = "signal"  # SIGTERM / SIGINT
PERIOD_LIMIT = "period_limit"  # max_periods reached (tests)
BUS_ERROR = "bus_error"  # the port raised (send_state, poll_cmd, wait_cmd)


@dataclass
class PlantReport:
    """What the plant node did."""

    periods: int = 0
    commands: int = 0
    late_commands: int = 0  # arrived after the latch point (used one period later)
    stale_commands: int = 0  # answered a state older than the watchdog's quiet window: not applied
    watchdog_trips: int = 0
    watchdog_periods: int = 0
    resends: int = 0
    exit_reason: str = ""
    status: str = ""  # one of STOPPED, ORPHANED, NO_CONTROLLER, SIGNALLED, PERIOD_LIMIT, BUS_ERROR
    signum: int = 0  # the signal that stopped it (status SIGNALLED)
    counters: dict[str, int] = field(default_factory=dict)  # the plant port's bus counters (set by the launcher)
    messages: list[str] = field(default_factory=list)
    lateness_ns: list[int] = field(default_factory=list)

    def exit_code(self) -> int:
        """0 only for STOPPED; 128 + signum for a signal; 1 otherwise."""
        if self.status == STOPPED:
            return 0
        if self.status == SIGNALLED and self.signum:
            return 128 + self.signum
        return 1

    def as_dict(self) -> dict:
        """The report without the per-period lateness list (for the JSON report line)."""
        d = asdict(self)
        d.pop("lateness_ns")
        d["exit_code"] = self.exit_code()
        return d


def _signalled(rep: PlantReport, stop: StopFlag) -> None:
    rep.status, rep.signum = SIGNALLED, stop.signum
    name = signal.Signals(stop.signum).name if stop.signum else "a signal"
    rep.exit_reason = f"stopped by {name}"


def _bus_error(rep: PlantReport, call: str, exc: Exception, t: float) -> None:
    """End the loop on an exception from the port: status BUS_ERROR and one line that names the call."""
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    rep.status = BUS_ERROR
    rep.exit_reason = f"bus error in {call} at t = {t:.3f} s: {text[:200]}"


def _send_last(port: PlantPort, st: StateMsg, rep: PlantReport) -> None:
    """Send the PLANT_STOPPING state; a port that fails now is noted, the status stays as it is."""
    try:
        port.send_state(st)
    except Exception as exc:  # noqa: BLE001 - the port is broken: nothing more to tell the controller
        rep.messages.append(" ".join(f"bus error in send_state (the stopping state): {type(exc).__name__}: {exc}"
                                     .split())[:240])


def warm_up(plant: Plant, tau: np.ndarray, apply_phase: float) -> None:
    """Run the integrator and the sensor once (numba cache load or compile) and restore the state."""
    q, dq = plant.q.copy(), plant.dq.copy()
    plant.step_latched(0.0, 1e-3, tau, tau, apply_phase)
    plant.step(0.0, 1e-3, tau)
    plant.q[:] = q
    plant.dq[:] = dq
    if plant.sensor is not None:
        plant.measure()
        plant.sensor.reset()


def run_paced(plant: Plant, port: PlantPort, rate_hz: float, apply_phase: float, command_timeout_ms: float,
              safe_torque: np.ndarray, clock_factory: Callable, max_periods: int | None = None,
              log: Callable[[str], None] = print, stop: StopFlag | None = None,
              orphan_hold_s: float | None = None, startup_timeout_s: float | None = None,
              mono: Callable[[], int] | None = None) -> PlantReport:
    """The paced plant loop; returns when the controller says stop, when `stop` is set, after max_periods,
    after the watchdog held the safe torque for orphan_hold_s, or with no first command within
    startup_timeout_s (None: no limit).

    `clock_factory(rate_hz)` makes the loop's clock (a rt_link.rt.RateClock); `mono` is the clock of
    the command watchdog and the orphan and startup timeouts (ns), by default the loop clock's own
    `now`, so that a simulated clock runs them on simulated time. `stop` is the caller's (the
    command line installs it as the SIGTERM/SIGINT handler); default: a new flag, no handler.
    `apply_phase` is the latch point (`rt.apply_phase`); the plant's own lock-step timing
    (`plant.apply_phase`, `plant.delay_periods`) is not used here: the bus gives the real one.
    """
    n = plant.n
    rep = PlantReport()
    stop = StopFlag() if stop is None else stop
    clock = clock_factory(rate_hz)
    mono = clock.now if mono is None else mono
    dt = clock.period_ns * 1e-9
    latch_ns = int(apply_phase * clock.period_ns)
    timeout_ns = int(command_timeout_ms * 1e6)
    st = StateMsg(n)
    cmd = CmdMsg(n)
    tau_hold = safe_torque.copy()
    tau_prev = safe_torque.copy()
    last_cmd_ns = 0
    applied_seq = -1
    tripped = False
    k = 0
    # The watchdog trips when the newest command is older than the timeout AND this loop has run
    # that many periods without a new one (a pause of the whole host is not a dead controller).
    quiet_periods = max(1, timeout_ns // clock.period_ns)
    quiet = 0
    limited = False
    # The controller is gone after orphan_hold_s on the safe torque; it never came after startup_timeout_s.
    # Each needs the wall time and as many periods of this loop.
    hold_ns = None if orphan_hold_s is None else int(orphan_hold_s * 1e9)
    hold_periods = 0 if hold_ns is None else max(1, hold_ns // clock.period_ns)
    start_ns = None if startup_timeout_s is None else int(startup_timeout_s * 1e9)
    start_periods = 0 if start_ns is None else max(1, start_ns // clock.period_ns)
    trip_ns = trip_k = 0
    warm_up(plant, tau_hold, apply_phase)
    # The arm holds its initial state (brakes on) until the first command; its time starts then.
    k0: int | None = None
    clock.start()
    begin_ns = mono()
    while not stop.flag and (max_periods is None or k < max_periods):
        late = clock.wait()
        now = mono()
        t = 0.0 if k0 is None else (k - k0) * dt
        plant.measure()
        st.q[:] = plant.q_meas
        st.dq[:] = plant.dq_meas
        st.seq = k
        st.stamp_ns = now
        st.cmd_seq = applied_seq
        st.t = t
        st.flags = (PLANT_WATCHDOG if tripped else 0) | (PLANT_LIMITED if limited else 0)
        try:
            port.send_state(st)
        except Exception as exc:  # noqa: BLE001 - any port failure ends the loop with one line
            _bus_error(rep, "send_state", exc, t)
            break
        if len(rep.lateness_ns) < 10_000_000:
            rep.lateness_ns.append(late)
        # latch the newest command at the latch point of this period
        clock.sleep_until(clock.deadline_ns + latch_ns)
        tau_prev[:] = tau_hold
        quiet += 1
        try:
            got = port.poll_cmd(cmd)
        except Exception as exc:  # noqa: BLE001
            _bus_error(rep, "poll_cmd", exc, t)
            break
        if got and cmd.flags & CTRL_STOPPING:  # the controller's last word ends the run, whatever it answers
            rep.exit_reason, rep.status = "controller stopped", STOPPED
            break
        if got and 0 <= cmd.state_seq < k - quiet_periods:
            # computed from a state older than the quiet window (a controller stopped and resumed, a
            # backlog): not applied, and it does not feed the watchdog
            got = False
            rep.stale_commands += 1
        if got:
            quiet = 0
            tau_hold[:] = cmd.tau
            applied_seq = cmd.seq
            if k0 is None:
                k0 = k
            last_cmd_ns = mono()  # local receive time (the sender's clock may differ)
            rep.commands += 1
            if cmd.state_seq < k:
                rep.late_commands += 1
            if tripped:
                tripped = False
                log(f"plant: commands are back at t = {t:.3f} s (seq {cmd.seq}); watchdog cleared")
        now = mono()
        if last_cmd_ns and now - last_cmd_ns > timeout_ns and quiet >= quiet_periods:
            if not tripped:
                tripped = True
                trip_ns, trip_k = now, k
                rep.watchdog_trips += 1
                log(f"plant: no command for {(now - last_cmd_ns) / 1e6:.1f} ms (limit {command_timeout_ms:g} ms) "
                    f"at t = {t:.3f} s: holding the safe torque")
            tau_hold[:] = safe_torque
        if tripped:
            rep.watchdog_periods += 1
            if hold_ns is not None and now - trip_ns >= hold_ns and k - trip_k >= hold_periods:
                rep.status = ORPHANED
                rep.exit_reason = (f"controller gone: no command for {(now - last_cmd_ns) / 1e6:.0f} ms; "
                                   f"held the safe torque for {orphan_hold_s:g} s (safety.orphan_hold_s)")
                break
        elif k0 is None and start_ns is not None and now - begin_ns >= start_ns and k >= start_periods:
            rep.status = NO_CONTROLLER
            rep.exit_reason = (f"no command within {startup_timeout_s:g} s of the start (run.startup_timeout_s; "
                               "is the controller running on this bus?)")
            break
        if k0 is not None:
            limited = plant.step_latched(t, dt, tau_prev, tau_hold, apply_phase)
        k += 1
        clock.advance()
    rep.periods = k
    if not rep.status:
        if stop.flag:
            _signalled(rep, stop)
        else:
            rep.status, rep.exit_reason = PERIOD_LIMIT, "period limit"
    st.flags = PLANT_STOPPING
    st.seq = k
    st.stamp_ns = mono()
    if rep.status != BUS_ERROR:
        _send_last(port, st, rep)
    return rep


def run_lockstep(plant: Plant, port: PlantPort, rate_hz: float, resend_ms: float, idle_timeout_s: float,
                 log: Callable[[str], None] = print, stop: StopFlag | None = None,
                 now: Callable[[], int] = time.monotonic_ns) -> PlantReport:
    """The lock-step plant loop: state k out, command k in, integrate, repeat.

    `now` is the clock of the idle timeout and the state stamps (ns); `stop` as in `run_paced`.
    """
    n = plant.n
    rep = PlantReport()
    stop = StopFlag() if stop is None else stop
    dt = 1.0 / rate_hz
    idle_ns = idle_timeout_s * 1e9
    st = StateMsg(n)
    cmd = CmdMsg(n)
    k = 0
    last_heard = now()
    applied_seq = -1

    def publish() -> None:
        st.q[:] = plant.q_meas
        st.dq[:] = plant.dq_meas
        st.seq = k
        st.stamp_ns = now()
        st.cmd_seq = applied_seq
        st.t = k * dt
        port.send_state(st)

    plant.measure()
    try:
        publish()
    except Exception as exc:  # noqa: BLE001 - any port failure ends the loop with one line
        _bus_error(rep, "send_state", exc, 0.0)
        return rep
    while not stop.flag:
        try:
            got = port.wait_cmd(cmd, resend_ms * 1e-3)
        except Exception as exc:  # noqa: BLE001
            _bus_error(rep, "wait_cmd", exc, k * dt)
            break
        if not got:
            if now() - last_heard > idle_ns:
                if rep.commands:
                    rep.status = ORPHANED
                    rep.exit_reason = f"controller gone: no command for {idle_timeout_s:g} s"
                else:
                    rep.status = NO_CONTROLLER
                    rep.exit_reason = (f"no command within {idle_timeout_s:g} s of the start "
                                       "(is the controller running on this bus?)")
                log(f"plant: {rep.exit_reason}; stopping")
                break
            rep.resends += 1
            try:
                publish()
            except Exception as exc:  # noqa: BLE001
                _bus_error(rep, "send_state", exc, k * dt)
                break
            continue
        last_heard = now()
        if cmd.flags & CTRL_STOPPING:
            rep.exit_reason, rep.status = "controller stopped", STOPPED
            break
        if cmd.state_seq != k:
            continue  # an answer to an older state (a re-send crossed ours): ignore
        rep.commands += 1
        applied_seq = cmd.seq
        plant.advance(k * dt, dt, cmd.tau)
        k += 1
        plant.measure()
        try:
            publish()
        except Exception as exc:  # noqa: BLE001
            _bus_error(rep, "send_state", exc, k * dt)
            break
    rep.periods = k
    if not rep.status:
        _signalled(rep, stop)
    return rep


def write_report(rep: PlantReport, fd: int | None = None) -> bool:
    """One JSON line {"plant": report} to fd (default: $RTCTRL_REPORT_FD); False when there is none."""
    if fd is None:
        raw = os.environ.get(REPORT_FD_ENV, "")
        if not raw.isdigit():
            return False
        fd = int(raw)
    data = (json.dumps({"plant": rep.as_dict()}) + "\n").encode()
    try:
        while data:
            data = data[os.write(fd, data):]
    except OSError:  # the launcher is gone or never asked: the stderr line still says it
        return False
    finally:
        with contextlib.suppress(OSError):
            os.close(fd)
    return True


def main_exit(rep: PlantReport) -> int:
    """Say how the plant ended (one line on stderr, the JSON report to the launcher); the exit status."""
    code = rep.exit_code()
    print(f"plant: {rep.exit_reason}; {rep.periods} periods, {rep.commands} commands, "
          f"{rep.late_commands} late, " + (f"{rep.stale_commands} stale (not applied), " if rep.stale_commands else "")
          + f"{rep.watchdog_trips} watchdog trips, {rep.resends} re-sends"
          + ("" if code == 0 else f"; exit {code}"), file=sys.stderr, flush=True)
    write_report(rep)
    return code
