"""The plant: a model, its disturbance, actuator limits and RK4 stepping, allocation-free.

Besides the bare period step (`step`, `step_latched`) the plant carries the timing of the loop it
stands for in lock-step (`advance`: the command applied `delay_periods` whole periods and then
`apply_phase` of a period after the state it answers) and its sensors (`measure`: the state the
controller sees, plant_emulator/sensor.py).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from plant_emulator.disturbance import Disturbance
from plant_emulator.integrator import N_WORK, rk4_period
from plant_emulator.models import Model
from plant_emulator.sensor import Sensor


class Plant:
    """State (q, q̇) advanced one control period at a time under a held torque.

    `apply_phase` (in [0, 1)) and `delay_periods` (D ≥ 0) are the lock-step timing used by
    `advance`; `sensor` (or None: the controller sees the true state) is used by `measure`.
    """

    def __init__(self, model: Model, disturbance: Disturbance, q0: Sequence[float], dq0: Sequence[float],
                 substeps: int = 10, torque_limit: Sequence[float] | None = None, apply_phase: float = 0.0,
                 delay_periods: int = 0, sensor: Sensor | None = None) -> None:
        n = model.n
        self.model = model
        self.n = n
        self.dist = disturbance
        self.substeps = int(substeps)
        self.q0 = np.array(q0, dtype=np.float64)
        self.dq0 = np.array(dq0, dtype=np.float64)
        self.q = self.q0.copy()
        self.dq = self.dq0.copy()
        self.limit = np.full(n, np.inf) if not torque_limit else np.array(torque_limit, dtype=np.float64)
        self._W = np.zeros((N_WORK, n))
        self.tau_applied = self._W[11]
        self._M = np.zeros((n, n))
        self._Z = model.scratch()
        if not 0.0 <= apply_phase < 1.0:
            raise ValueError(f"apply_phase must be in [0, 1), got {apply_phase!r}")
        if int(delay_periods) != delay_periods or delay_periods < 0:
            raise ValueError(f"delay_periods must be an integer >= 0, got {delay_periods!r}")
        self.apply_phase = float(apply_phase)
        self.delay_periods = int(delay_periods)
        # the command path of `advance`: a ring of D + 1 commands (τ_{k-D} … τ_k) and the one before
        self._ring = np.zeros((self.delay_periods + 1, n))
        self._slots = [self._ring[j] for j in range(self.delay_periods + 1)]
        self._before = np.zeros(n)
        self._k = 0
        self._ideal = self.apply_phase == 0.0 and self.delay_periods == 0
        self.sensor = sensor if sensor is not None and sensor.active else None
        # what the controller sees: the sensor's output, or the true state itself (same arrays)
        self.q_meas = self.sensor.q if self.sensor is not None else self.q
        self.dq_meas = self.sensor.dq if self.sensor is not None else self.dq

    def reset(self) -> None:
        """Initial state, empty command path (zero torque until the first command arrives), sensor restarted."""
        self.q[:] = self.q0
        self.dq[:] = self.dq0
        self._ring[:] = 0.0
        self._before[:] = 0.0
        self._k = 0
        if self.sensor is not None:
            self.sensor.reset()

    def measure(self) -> None:
        """Sample the sensor at the current (true) state into `q_meas`, `dq_meas` (no-op without one)."""
        if self.sensor is not None:
            self.sensor.measure(self.q, self.dq)

    @property
    def ideal_timing(self) -> bool:
        """True when each command acts at once (apply_phase 0, no delay): `advance` is then `step`."""
        return self._ideal

    def advance(self, t: float, dt: float, tau: np.ndarray) -> bool:
        """Lock-step: give the plant τ computed at t (tick k) and integrate [t, t + dt).

        The command computed at tick k is applied from t_{k+D} + apply_phase·dt; until then the
        one before holds (zero torque before the first command arrives). With apply_phase = 0 and
        D = 0 this is `step(t, dt, tau)` exactly. True if the actuator limit clipped.
        """
        if self._ideal:
            return self.step(t, dt, tau)
        slots = self._slots
        m = len(slots)
        k = self._k
        cur = slots[k % m]
        np.copyto(self._before, cur)  # τ_{k-D-1}: held until the latch in this period
        np.copyto(cur, tau)
        self._k = k + 1
        return self.step_latched(t, dt, self._before, slots[(k + 1) % m], self.apply_phase)

    def step(self, t: float, dt: float, tau: np.ndarray) -> bool:
        """Integrate [t, t + dt) with τ (clipped to the actuator limit) held; True if it was clipped."""
        d = self.dist
        return rk4_period(self.model.model_id, self.model.params, t, dt, self.substeps, self.q, self.dq, tau,
                   self.limit, d.base, d.bursts, d.amplitude, self._W, self._M, self._Z)

    def step_latched(self, t: float, dt: float, tau_before: np.ndarray, tau_after: np.ndarray,
                     phase: float) -> bool:
        """Integrate [t, t + dt) holding `tau_before` until t + phase·dt, then `tau_after`.

        This is the paced plant's zero-order hold with a command latched inside the period;
        the RK4 substeps are split between the two parts (at least one each).
        """
        if phase <= 0.0:
            return self.step(t, dt, tau_after)
        k1 = max(int(round(self.substeps * phase)), 1)
        k1 = min(k1, self.substeps - 1) if self.substeps > 1 else 1
        k2 = max(self.substeps - k1, 1)
        d = self.dist
        t1 = phase * dt
        mid = self.model.model_id, self.model.params
        c1 = rk4_period(mid[0], mid[1], t, t1, k1, self.q, self.dq, tau_before, self.limit, d.base, d.bursts,
                        d.amplitude, self._W, self._M, self._Z)
        c2 = rk4_period(mid[0], mid[1], t + t1, dt - t1, k2, self.q, self.dq, tau_after, self.limit, d.base,
                        d.bursts, d.amplitude, self._W, self._M, self._Z)
        return c1 or c2
