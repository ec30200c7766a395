"""The plant: a model, its disturbance, actuator limits and RK4 stepping, allocation-free."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from plant_emulator.disturbance import Disturbance
from plant_emulator.integrator import N_WORK, rk4_period
from plant_emulator.models import Model


class Plant:
    """State (q, q̇) advanced one control period at a time under a held torque."""

    def __init__(self, model: Model, disturbance: Disturbance, q0: Sequence[float], dq0: Sequence[float],
                 substeps: int = 10, torque_limit: Sequence[float] | None = None) -> None:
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

    def reset(self) -> None:
        self.q[:] = self.q0
        self.dq[:] = self.dq0

    def step(self, t: float, dt: float, tau: np.ndarray) -> bool:
        """Integrate [t, t + dt) with τ (clipped to the actuator limit) held; True if it was clipped."""
        d = self.dist
        return rk4_period(self.model.model_id, self.model.params, t, dt, self.substeps, self.q, self.dq, tau,
                   self.limit, d.base, d.bursts, d.amplitude, self._W, self._M)

    def step_latched(self, t: float, dt: float, tau_before: np.ndarray, tau_after: np.ndarray,
                     phase: float) -> bool:
        """Integrate [t, t + dt) holding `tau_before` until t + phase·dt, then `tau_after`.

        This is the paced plant's zero-order hold with a command latched inside the period;
        the RK4 substeps are split between the two parts (at least one each).
        """
        k1 = int(round(self.substeps * phase))
        if k1 <= 0 or phase <= 0.0:
            return self.step(t, dt, tau_after)
        k1 = min(k1, self.substeps - 1) if self.substeps > 1 else 1
        k2 = max(self.substeps - k1, 1)
        d = self.dist
        t1 = phase * dt
        mid = self.model.model_id, self.model.params
        c1 = rk4_period(mid[0], mid[1], t, t1, k1, self.q, self.dq, tau_before, self.limit, d.base, d.bursts,
                        d.amplitude, self._W, self._M)
        c2 = rk4_period(mid[0], mid[1], t + t1, dt - t1, k2, self.q, self.dq, tau_after, self.limit, d.base,
                        d.bursts, d.amplitude, self._W, self._M)
        return c1 or c2
