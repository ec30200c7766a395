"""The lock-step simulation: the run's plant and controller in one process, as fast as possible.

Sampling (docs/architecture.md, "One tick"): tick i has t = i·dt; the state is the plant's at t,
as its sensor measures it (`plant.noise_*`, `plant.encoder_bits`; off by default); the torque
computed at t is applied from t + (D + apply_phase)·dt (`plant.delay_periods` = D,
`plant.apply_phase`; the previous command holds until then, zero torque before the first) — with
both 0, over [t, t + dt) (ideal zero-order hold, the paper presets); row i holds t, the measured
state at t, the controller's internals at t and the torque computed at t.

The tick itself (reference, law, tap, events) is rt_ctrl.tick's, the same as the nodes'. Building
a run from a config is rt_ctrl.run's (`build`, `Run`, ...; also importable from here).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from rt_ctrl.run import Run, build, build_controller, build_plant, build_reference, build_sensor, resolve
from rt_ctrl.tap import RowBlock
from rt_ctrl.tick import EventTracker, Tick, set_wall_start
from telemetry import events
from telemetry.events import Event
from telemetry.sinks import Sink

__all__ = ["EventTracker", "Run", "SimResult", "build", "build_controller", "build_plant", "build_reference",
           "build_sensor", "resolve", "simulate"]


@dataclass
class SimResult:
    """What a simulation produced.

    Attributes
    ----------
    rows : ndarray or None
        One telemetry row per tick (telemetry.schema.row_dtype(n)); None with keep_rows=False.
    events : list of telemetry.events.Event
        The event records, in tick order (and a PlantNonfinite at the end when the plant's state is not finite).
    ticks : int
        Ticks simulated.
    wall_s : float
        Wall time of the loop, s.
    fault : bool
        The controller latched the safe torque (a singularity or the divergence watchdog).
    singular_ticks : int
        Ticks with |ξ| >= 1 on some joint.
    """

    rows: np.ndarray | None
    events: list[Event] = field(default_factory=list)
    ticks: int = 0
    wall_s: float = 0.0
    fault: bool = False
    singular_ticks: int = 0


def simulate(run: Run, sink: Sink | None = None, keep_rows: bool = True, block: int = 4096,
             progress: Callable[[int, int], None] | None = None, start: int = 0, stop: int | None = None,
             reset: bool = True, wall_clock: Callable[[], int] = time.time_ns) -> SimResult:
    """Run the lock-step simulation in this process over ticks [start, stop).

    Parameters
    ----------
    run : Run
        The plant, reference and controller (`build`).
    sink : Sink, optional
        Takes the rows (in blocks of `block` rows) and every event record as it happens.
    keep_rows : bool
        Keep every row in the result (else rows only go to the sink).
    block : int
        Rows per block handed to the sink and to `progress`.
    progress : callable, optional
        progress(ticks done, ticks in all), after each block.
    start, stop : int
        The ticks simulated, [start, stop); stop defaults to run.ticks.
    reset : bool
        Reset the plant and the controller first. With reset=False they continue from their current
        state (to branch many runs from one snapshot; the plant's command path and sensor continue too).
    wall_clock : callable
        The wall-clock time now, ns since the Unix epoch: a run from tick 0 gives it to the sink as
        its start (`set_wall_start_ns`) when the simulation starts.

    Returns
    -------
    SimResult
        The controller and the rows see the plant's measured state (`plant.q_meas`: the true state
        itself when the sensor is off).
    """
    plant, dt = run.plant, run.dt
    stop = run.ticks if stop is None else stop
    n_ticks = stop - start
    if reset:
        plant.reset()
        run.ctrl.reset()
    rb = RowBlock(run.cfg.n, min(block, max(n_ticks, 1)))
    kept = np.zeros(n_ticks, dtype=rb.rows.dtype) if keep_rows else None
    tick = Tick(run, block=rb)
    tau = tick.tau
    q, dq = plant.q_meas, plant.dq_meas
    measure = plant.measure if plant.sensor is not None else None
    advance = plant.step if plant.ideal_timing else plant.advance  # one call less per tick when ideal
    law, tap = tick.law, tick.tap
    out: list[Event] = []
    if sink is not None and start == 0:
        set_wall_start(sink, wall_clock())
    t_wall = time.perf_counter()
    pos = 0
    for i in range(start, stop):
        t = i * dt
        if measure is not None:
            measure()
        law(t, q, dq)
        evs = tap(t, i, q, dq)
        if evs:
            out += evs
            if sink is not None:
                for ev in evs:
                    sink.write_event(ev)
        advance(t, dt, tau)
        if tick.count == rb.capacity or i == stop - 1:
            chunk = tick.take()
            if kept is not None:
                kept[pos:pos + len(chunk)] = chunk
            if sink is not None:
                sink.write_rows(chunk)
            pos += len(chunk)
            if progress is not None:
                progress(i + 1 - start, n_ticks)
    wall = time.perf_counter() - t_wall
    if not all(math.isfinite(x) for x in plant.q):
        out.append(events.PlantNonfinite(stop * dt, stop))
    return SimResult(kept, out, n_ticks, wall, run.ctrl.fault, run.ctrl.singular_ticks)
