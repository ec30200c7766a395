"""One control tick, the same for every driver: reference → law (and its safety layer) → tap → events.

`Tick.law(t, q, q̇)` evaluates the reference q_d(t), q̇_d(t) and runs the controller at t (the
time of the state it is given), writing the command τ into `Tick.tau`; `Tick.tap(t, tick, q, q̇, ...)`
writes the tick's telemetry row (into a RowBlock, or a shared-memory ring, or nowhere) and
returns the tick's event records (an empty tuple on a tick without event bits: an ordinary tick
allocates nothing). The drivers put what is theirs around it: the in-process simulation
(rt_ctrl.sim) integrates the plant between ticks, the nodes (rt_ctrl.node) send the command
between `law` and `tap` (the row then carries the tick's compute time).

The law runs on its own time t − t_origin (0 unless `restart` moved it: the real-time node after a
state loss), the reference on the run's time t. A restart also changes the controller's parameter block
(ω0, ctc's reference phase); a new Tick, and `warm_up`, give the run back the configured block.
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from rt_ctrl.envelope import omega0_auto
from rt_ctrl.law import Controller, Mem, Param, sliding_error
from rt_ctrl.reference import Ref, reference_kernel
from rt_ctrl.run import Run
from rt_ctrl.safety import (
    EV_DIVERGENCE,
    EV_FAULT,
    EV_SHIFT_END,
    EV_SHIFT_START,
    EV_SINGULAR,
    EV_SINGULAR_END,
    joint_limit_changes,
)
from rt_ctrl.tap import RowBlock, columns, tap_ring, tap_row
from telemetry import events
from telemetry.events import Event

NO_EVENTS: tuple[Event, ...] = ()
# the event bits that make records (EV_LIMITED, a torque at its limit, is counted by the law, not logged)
RECORD_BITS = EV_SINGULAR | EV_SINGULAR_END | EV_SHIFT_START | EV_SHIFT_END | EV_DIVERGENCE | EV_FAULT
# A restarted controller's configured parameter block P, kept by its first `restart` (on the controller, not the
# Tick: the next run's Tick may be a new one) and put back when a run starts (`Tick.__init__`, `Tick.warm_up`)
_CONFIGURED: weakref.WeakKeyDictionary[Controller, np.ndarray] = weakref.WeakKeyDictionary()


class RowOut(Protocol):
    """A telemetry ring (telemetry.ring.ShmRing): its header H and row block F/I, and its event queue."""

    H: np.ndarray
    F: np.ndarray
    I: np.ndarray

    def put_event(self, ev: Event) -> bool: ...  # False when the queue is full (the event is counted as dropped)


def set_wall_start(sink: Any, ns: int) -> None:
    """Give the wall-clock time of t = 0 (ns since the Unix epoch) to a sink that takes it (`set_wall_start_ns`)."""
    fn = getattr(sink, "set_wall_start_ns", None)
    if fn is not None:
        fn(ns)


class EventTracker:
    """Turns the controller's event bits into event records (only on ticks with bits set)."""

    def __init__(self, ctrl: Controller) -> None:
        self.ctrl = ctrl
        self.prev_sing = np.zeros(ctrl.n)
        self.prev_shift = np.zeros(ctrl.n)
        self.prev_windows = np.zeros(ctrl.n)

    def events(self, t: float, tick: int, flags: int) -> list[Event]:
        """The records of one tick at controller time t (s) whose event bits are `flags` (safety.EV_*)."""
        c = self.ctrl
        out: list[Event] = []
        if flags & (EV_SINGULAR | EV_SINGULAR_END):
            for i in range(c.n):
                if c.singular[i] != self.prev_sing[i]:
                    out.append(events.Singularity(t, tick, i, float(c.s[i]), float(c.omega[i]), float(c.psi[i]),
                                                  start=bool(c.singular[i])))
            self.prev_sing[:] = c.singular
        if flags & (EV_SHIFT_START | EV_SHIFT_END):
            for i in range(c.n):
                reopened = c.windows[i] != self.prev_windows[i]
                if self.prev_shift[i] and (not c.shifting[i] or reopened):  # the window that was open ends
                    out.append(events.Shift(t, tick, i, int(self.prev_windows[i]), float(c.s[i]), float(c.omega[i]),
                                            start=False))
                if reopened:
                    out.append(events.Shift(t, tick, i, int(c.windows[i]), float(c.s[i]), float(c.omega[i]),
                                            start=True))
            self.prev_shift[:] = c.shifting
            self.prev_windows[:] = c.windows
        if flags & EV_DIVERGENCE:
            out.append(events.Divergence(t, tick, **c.divergence_info()))
        if flags & EV_FAULT:
            why, cause = ("divergence", events.CAUSE_DIVERGENCE) if c.divergence else \
                ("singularity", events.CAUSE_SINGULARITY)
            out.append(events.Fault(t, tick, cause, f"{why}: safe torque latched for the rest of the run"))
        return out


class Tick:
    """One control tick of a run: the reference, the law with its safety layer, the telemetry tap, the events.

    Parameters
    ----------
    run : Run
        The run whose reference and controller the tick drives (its buffers q_d, q̇_d are the reference's).
    tau : ndarray, optional
        Where the command goes, N·m (length n; a node passes its command message's τ). Default: a new array.
    block : RowBlock, optional
        Rows go into this block, one per `tap`, from row `count` on (see `take`).
    ring : RowOut, optional
        Rows go into this shared-memory ring instead (a full ring drops and counts the row).
    """

    def __init__(self, run: Run, tau: np.ndarray | None = None, block: RowBlock | None = None,
                 ring: RowOut | None = None) -> None:
        n = run.cfg.n
        self.run = run
        self.ctrl = run.ctrl
        self.R, self.q_d, self.dq_d = run.ref.R, run.ref.q_d, run.ref.dq_d
        self.S = run.ctrl.S
        self.tau = np.zeros(n) if tau is None else tau
        self.tracker = EventTracker(run.ctrl)
        self.cols = columns(n)
        self.block, self.ring = block, ring
        self.count = 0  # rows in the block since the last take()
        self._step = run.ctrl.step
        # a URDF robot's joint position limits: a JointLimit record when a measured q crosses one
        self.limits = run.limits
        self.outside = np.zeros(n)
        self._was_outside = np.zeros(n)
        self.t_origin = 0.0  # the run time at which the law's own time is 0, s (moved by `restart`)
        self._configured()

    def law(self, t: float, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Reference and law at time t (s) for the state q (rad), q̇ (rad/s): the command τ (N·m) into `tau`.

        The reference is evaluated at t, the law (its envelope ω, shift ψ, windows) at t − t_origin.
        The controller's event bits of this tick are left in `ctrl.flags`.
        """
        reference_kernel(t, self.R, self.q_d, self.dq_d)
        return self._step(t - self.t_origin, q, dq, self.q_d, self.dq_d, self.tau)

    def restart(self, t: float, q: np.ndarray, dq: np.ndarray) -> None:
        """Restart the prescribed envelope at run time t (s) from the state q (rad), q̇ (rad/s): the law's time is
        0 at t and ω0 = 2|s| + ω_Tf (the `omega0 = "auto"` rule) from this state's s (16) against the reference at t.

        For a resume after a state loss: the arm drifted under the safe torque, so |s| is no longer inside
        the old ω. The reference stays on the run's time: ctc's copy of it (the controller's R block, for
        q̈_d at the law's time) is shifted in phase, and an open shift window of nfppc with it; the
        divergence watchdog's counts of consecutive ticks start again. The latched fault and the event
        counters stay. Once per resume, not an ordinary tick: it may allocate (a few temporaries; the first
        restart of a controller keeps a copy of its configured P, which `warm_up` and a new Tick put back).
        """
        c = self.ctrl
        P, S = c.P, c.S
        if c not in _CONFIGURED:
            _CONFIGURED[c] = P.copy()
        shift = t - self.t_origin
        reference_kernel(t, self.R, self.q_d, self.dq_d)
        for i in range(c.n):
            s = sliding_error(q[i], dq[i], self.q_d[i], self.dq_d[i], P[Param.LAMBDA, i])[2]  # (16)
            P[Param.OMEGA0, i] = omega0_auto(s, P[Param.OMEGA_TF, i])
        c.R[Ref.PHASE] += c.R[Ref.W] * shift  # w (t' + t_origin) + φ = w t' + (φ + w t_origin)
        S[Mem.T1] -= shift  # -inf (no window) stays -inf
        S[Mem.N_RATIO] = 0.0
        S[Mem.N_SAT] = 0.0
        self.t_origin = t

    def tap(self, t: float, tick: int, q: np.ndarray, dq: np.ndarray, lateness_ns: int = 0, compute_ns: int = 0,
            state_age_ns: int = 0) -> Sequence[Event]:
        """The row of this tick (controller time t, s; the state used) and the event records of the tick.

        Returns NO_EVENTS (the same empty tuple) on a tick without the event bits of a record.
        """
        b = self.block
        if b is not None:
            tap_row(b.F, b.I, self.count, self.cols, t, tick, q, dq, self.q_d, self.dq_d, self.S, self.tau,
                    lateness_ns, compute_ns, state_age_ns)
            self.count += 1
        elif self.ring is not None:
            r = self.ring
            tap_ring(r.H, r.F, r.I, self.cols, t, tick, q, dq, self.q_d, self.dq_d, self.S, self.tau,
                     lateness_ns, compute_ns, state_age_ns)
        flags = self.ctrl.flags
        out = self.tracker.events(t, tick, flags) if flags & RECORD_BITS else NO_EVENTS
        lim = self.limits
        if lim is not None and joint_limit_changes(q, lim[0], lim[1], self.outside):
            out = [*out, *self._limit_records(t, tick, q)]
        return out

    def _limit_records(self, t: float, tick: int, q: np.ndarray) -> list[Event]:
        """The JointLimit records of a tick on which some joint crossed its limits (`outside` is updated)."""
        lo, hi = self.limits  # type: ignore[misc]
        recs: list[Event] = []
        for i in range(q.shape[0]):
            if self.outside[i] != self._was_outside[i]:
                recs.append(events.JointLimit(t, tick, i, float(q[i]), float(lo[i]), float(hi[i]),
                                              start=bool(self.outside[i])))
        self._was_outside[:] = self.outside
        return recs

    def take(self) -> np.ndarray:
        """The rows tapped into the block since the last take (a view of the block); the next tap writes row 0."""
        assert self.block is not None
        rows = self.block.rows[:self.count]
        self.count = 0
        return rows

    def _configured(self) -> None:
        """Undo a `restart`: the controller's configured parameter block (bit for bit), the law's time origin 0."""
        P = _CONFIGURED.pop(self.ctrl, None)
        if P is not None:
            self.ctrl.P[:] = P
        self.t_origin = 0.0

    def warm_up(self) -> None:
        """Call every numba function of the tick once (cache load or compile), then reset the controller.

        The reference buffers and `tau` are scratch meanwhile; no row is published (the ring's tap
        runs on a copy of its header). A previous run's `restart` is undone (the configured P, t_origin = 0).
        """
        n = self.run.cfg.n
        q = np.zeros(n)
        reference_kernel(0.0, self.R, self.q_d, self.dq_d)
        self._step(0.0, self.q_d, self.dq_d, self.q_d, self.dq_d, self.tau)
        rb = RowBlock(n, 1)
        tap_row(rb.F, rb.I, 0, rb.cols, 0.0, 0, q, q, q, q, self.S, self.tau, 0, 0, 0)
        if self.ring is not None:
            events.prepare()  # every record's protobuf class, so that the run's first event costs no more than any
            H = self.ring.H.copy()
            tap_ring(H, self.ring.F, self.ring.I, rb.cols, 0.0, 0, q, q, q, q, self.S, self.tau, 0, 0, 0)
        if self.limits is not None:
            joint_limit_changes(q, self.limits[0], self.limits[1], q.copy())
        sliding_error(0.0, 0.0, 0.0, 0.0, 1.0)  # `restart`'s, from Python
        self.tau[:] = 0.0
        self._configured()
        self.ctrl.reset()
