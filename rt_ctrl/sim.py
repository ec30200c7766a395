"""Building a run from a Config, and the lock-step simulation (in one process, as fast as possible).

Sampling (docs/architecture.md, "One tick"): tick i has t = i·dt; the state is the plant's at t,
as its sensor measures it (`plant.noise_*`, `plant.encoder_bits`; off by default); the torque
computed at t is applied from t + (D + apply_phase)·dt (`plant.delay_periods` = D,
`plant.apply_phase`; the previous command holds until then, zero torque before the first) — with
both 0, over [t, t + dt) (ideal zero-order hold, the paper presets); row i holds t, the measured
state at t, the controller's internals at t and the torque computed at t.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from plant_emulator.disturbance import Disturbance
from plant_emulator.models import paper_2dof
from plant_emulator.plant import Plant
from plant_emulator.sensor import Sensor
from rt_ctrl import reference as refmod
from rt_ctrl.config import Config, ConfigError, load_config
from rt_ctrl.envelope import omega0_auto
from rt_ctrl.law import Controller, make_controller, sliding_error
from rt_ctrl.reference import reference_kernel
from rt_ctrl.safety import EV_DIVERGENCE, EV_FAULT, EV_SHIFT_END, EV_SHIFT_START, EV_SINGULAR, EV_SINGULAR_END
from rt_ctrl.tap import RowBlock, tap_row


class Sink(Protocol):
    def write_rows(self, rows: np.ndarray) -> None: ...
    def write_event(self, t: float, kind: str, joint: int = -1, detail: str = "", tick: int = 0) -> None: ...


def build_sensor(cfg: Config) -> Sensor:
    """The measurement model of cfg's `plant.noise_*`, `encoder_bits`, `velocity_filter_hz` (sampled every period)."""
    p = cfg.section("plant")
    return Sensor(cfg.n, 1.0 / cfg.rate_hz, cfg.joints("plant", "noise_q"), cfg.joints("plant", "noise_dq"),
                  int(p["encoder_bits"]), float(p["velocity_filter_hz"]), int(p["noise_seed"]))


def build_plant(cfg: Config) -> Plant:
    """The plant of cfg, with its lock-step timing (`apply_phase`, `delay_periods`) and its sensor."""
    p = cfg.section("plant")
    n = cfg.n
    # the arm's true masses: plant.m (the nominal, what a model-based controller knows) × plant.mass_scale
    true_m = [m * f for m, f in zip(cfg.joints("plant", "m"), cfg.joints("plant", "mass_scale"))]
    model = paper_2dof(m=true_m, l=cfg.joints("plant", "l"), J=cfg.joints("plant", "J"),
                       g=float(p["g"]), friction=cfg.joints("plant", "friction"))
    d = cfg.section("disturbance")
    bursts = [dict(b, amplitude=_bc(b["amplitude"], n)) for b in d["burst"]]
    dist = Disturbance.make(d["base"], n, bursts)
    lim = cfg.joints("plant", "torque_limit") if p["torque_limit"] != [] else None
    return Plant(model, dist, cfg.joints("plant", "q0"), cfg.joints("plant", "dq0"), int(p["substeps"]), lim,
                 apply_phase=float(p["apply_phase"]), delay_periods=int(p["delay_periods"]),
                 sensor=build_sensor(cfg))


def _bc(v: Any, n: int) -> list[float]:
    return [float(x) for x in (v if isinstance(v, list) else [v] * n)]


def build_reference(cfg: Config) -> refmod.Reference:
    r = cfg.section("reference")
    n = cfg.n
    if r["kind"] == "paper-circle":
        return refmod.paper_circle(n, float(r["radius"]))
    if r["kind"] == "setpoint":
        return refmod.setpoint(cfg.joints("reference", "target"))
    return refmod.sine(cfg.joints("reference", "offset"), cfg.joints("reference", "amplitude"),
                       cfg.joints("reference", "freq_hz"), cfg.joints("reference", "phase"))


def resolve(cfg: Config, plant: Plant, ref: refmod.Reference) -> None:
    """Resolve omega0 = "auto" from s(0) and refuse a start outside the envelope."""
    q_d, dq_d = ref.at(0.0)
    c = cfg.controller
    s0 = [sliding_error(plant.q0[i], plant.dq0[i], q_d[i], dq_d[i], c.lam[i])[2] for i in range(cfg.n)]
    if cfg.omega0_auto:
        c.omega0 = [omega0_auto(s0[i], c.omega_tf[i]) for i in range(cfg.n)]
        cfg.notes.append("omega0 = auto -> " + ", ".join(f"{w:.4g}" for w in c.omega0))
    assert isinstance(c.omega0, list)
    for i in range(cfg.n):
        if not abs(s0[i]) < c.omega0[i]:
            raise ConfigError(
                f"start outside the envelope on joint {i}: s(0) = {s0[i]:.4g} but omega(0) = "
                f"{c.omega0[i]:.4g} (Remark 5 needs |s(0)| < omega(0)); set controller.omega0 = \"auto\" "
                f"or start nearer the reference")
        if c.omega0[i] < c.omega_tf[i] or (c.omega0[i] == c.omega_tf[i] and not cfg.omega0_auto):
            raise ConfigError(f"config: controller.omega0 must exceed omega_tf on joint {i}")


@dataclass
class Run:
    """The parts of one run, built and resolved from a Config."""

    cfg: Config
    plant: Plant
    ref: refmod.Reference
    ctrl: Controller
    dt: float
    ticks: int


def build(cfg: Config) -> Run:
    """Plant, reference and a ready controller for cfg (omega0 = "auto" resolved from s(0))."""
    plant = build_plant(cfg)
    ref = build_reference(cfg)
    resolve(cfg, plant, ref)
    ctrl = make_controller(cfg.controller, cfg.n, cfg.safety)
    dt = 1.0 / cfg.rate_hz
    ticks = int(round(cfg.duration * cfg.rate_hz))
    return Run(cfg, plant, ref, ctrl, dt, ticks)


def build_controller(cfg: Config | str) -> Controller:
    """A ready Controller from a whole config (or a preset name or TOML path).

    omega0 = "auto" needs the start state: it is resolved from the plant's q(0), q̇(0) and the
    reference at t = 0, and a start outside the envelope raises ConfigError, as in `build`.
    """
    if isinstance(cfg, str):
        cfg = load_config(cfg)
    return build(cfg).ctrl


@dataclass
class SimResult:
    rows: np.ndarray | None
    events: list[dict[str, Any]] = field(default_factory=list)
    ticks: int = 0
    wall_s: float = 0.0
    fault: bool = False
    singular_ticks: int = 0


def set_wall_start(sink: Any, ns: int) -> None:
    """Give the wall-clock time of t = 0 (ns since the Unix epoch) to every sink that takes it.

    Calls `set_wall_start_ns(ns)` on the sink, or on each of `sink.sinks` (a FanSink) that has it.
    """
    fn = getattr(sink, "set_wall_start_ns", None)
    if fn is not None:
        fn(ns)
        return
    for s in getattr(sink, "sinks", ()):
        set_wall_start(s, ns)


class EventTracker:
    """Turns the controller's event bits into event records (only on ticks with bits set)."""

    def __init__(self, ctrl: Controller) -> None:
        self.ctrl = ctrl
        self.prev_sing = np.zeros(ctrl.n)
        self.prev_shift = np.zeros(ctrl.n)
        self.prev_windows = np.zeros(ctrl.n)

    def events(self, t: float, tick: int, flags: int) -> list[dict[str, Any]]:
        c = self.ctrl
        out: list[dict[str, Any]] = []
        if flags & (EV_SINGULAR | EV_SINGULAR_END):
            for i in range(c.n):
                if c.singular[i] != self.prev_sing[i]:
                    kind = "singularity" if c.singular[i] else "singularity_end"
                    out.append(dict(t=t, tick=tick, kind=kind, joint=i,
                                    detail=f"s={c.s[i]:.6g} omega={c.omega[i]:.6g} psi={c.psi[i]:.6g}"))
            self.prev_sing[:] = c.singular
        if flags & (EV_SHIFT_START | EV_SHIFT_END):
            for i in range(c.n):
                reopened = c.windows[i] != self.prev_windows[i]
                if self.prev_shift[i] and (not c.shifting[i] or reopened):
                    out.append(dict(t=t, tick=tick, kind="shift_end", joint=i,
                                    detail=f"s={c.s[i]:.6g} omega={c.omega[i]:.6g}"))
                if reopened:
                    out.append(dict(t=t, tick=tick, kind="shift_start", joint=i,
                                    detail=f"s={c.s[i]:.6g} omega={c.omega[i]:.6g} window={int(c.windows[i])}"))
            self.prev_shift[:] = c.shifting
            self.prev_windows[:] = c.windows
        if flags & EV_DIVERGENCE:
            out.append(dict(t=t, tick=tick, kind="divergence", joint=c.divergence_joint,
                            detail=c.divergence_detail()))
        if flags & EV_FAULT:
            why = "divergence" if c.divergence else "singularity"
            out.append(dict(t=t, tick=tick, kind="fault", joint=-1,
                            detail=f"{why}: safe torque latched for the rest of the run"))
        return out


def simulate(run: Run, sink: Sink | None = None, keep_rows: bool = True, block: int = 4096,
             progress: Callable[[int, int], None] | None = None, start: int = 0, stop: int | None = None,
             reset: bool = True, wall_clock: Callable[[], int] = time.time_ns) -> SimResult:
    """Run the lock-step simulation in this process over ticks [start, stop); rows go to `sink`.

    With reset=False the plant and controller continue from their current state (used to
    branch many runs from one snapshot; the plant's command path and sensor continue too).
    A run from tick 0 gives the sink its wall-clock start, wall_clock() when the simulation
    starts (see set_wall_start). The controller and the rows see the plant's measured state
    (`plant.q_meas`: the true state itself when the sensor is off).
    """
    plant, ref, ctrl, dt = run.plant, run.ref, run.ctrl, run.dt
    stop = run.ticks if stop is None else stop
    n_ticks = stop - start
    if reset:
        plant.reset()
        ctrl.reset()
    n = run.cfg.n
    rb = RowBlock(n, min(block, max(n_ticks, 1)))
    kept = np.zeros(n_ticks, dtype=rb.rows.dtype) if keep_rows else None
    tau = np.zeros(n)
    q, dq = plant.q_meas, plant.dq_meas
    measure = plant.measure if plant.sensor is not None else None
    advance = plant.step if plant.ideal_timing else plant.advance  # one call less per tick when ideal
    q_d, dq_d = ref.q_d, ref.dq_d
    R = ref.R
    S = ctrl.S
    Fb, Ib, cols = rb.F, rb.I, rb.cols
    tracker = EventTracker(ctrl)
    events: list[dict[str, Any]] = []
    step = ctrl.step
    if sink is not None and start == 0:
        set_wall_start(sink, wall_clock())
    t_wall = time.perf_counter()
    r = 0
    pos = 0
    for i in range(start, stop):
        t = i * dt
        if measure is not None:
            measure()
        reference_kernel(t, R, q_d, dq_d)
        step(t, q, dq, q_d, dq_d, tau)
        if ctrl.flags:
            for ev in tracker.events(t, i, ctrl.flags):
                events.append(ev)
                if sink is not None:
                    sink.write_event(ev["t"], ev["kind"], ev["joint"], ev["detail"], ev["tick"])
        tap_row(Fb, Ib, r, cols, t, i, q, dq, q_d, dq_d, S, tau, 0, 0, 0)
        r += 1
        advance(t, dt, tau)
        if r == rb.capacity or i == stop - 1:
            chunk = rb.rows[:r]
            if kept is not None:
                kept[pos:pos + r] = chunk
            if sink is not None:
                sink.write_rows(chunk)
            pos += r
            r = 0
            if progress is not None:
                progress(i + 1 - start, n_ticks)
    wall = time.perf_counter() - t_wall
    if not all(math.isfinite(x) for x in plant.q):
        events.append(dict(t=stop * dt, tick=stop, kind="plant_nonfinite", joint=-1,
                           detail="plant state is not finite"))
    return SimResult(kept, events, n_ticks, wall, ctrl.fault, ctrl.singular_ticks)
