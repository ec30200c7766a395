"""Fixed-step RK4 over one control period, with the command held (zero-order hold).

The disturbance d(t) is evaluated at each RK4 stage time (stages 2 and 3 share t + h/2),
and friction at each stage's velocity.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from plant_emulator.disturbance import disturbance
from plant_emulator.models import accel, actuate

N_WORK = 13


@njit(cache=True, nogil=True, error_model="numpy")
def rk4_period(model_id: int, p: np.ndarray, t: float, dt: float, substeps: int, q: np.ndarray,
               dq: np.ndarray, tau_cmd: np.ndarray, limit: np.ndarray, base: int, bursts: np.ndarray,
               amp: np.ndarray, W: np.ndarray, M: np.ndarray, Z: np.ndarray) -> bool:
    """Advance (q, q̇) in place from t to t + dt by `substeps` classic RK4 steps.

    The command (plus a robot's own gravity compensation, models.actuate, computed at the start) is clipped
    to the actuator limit and held; the applied torque is left in W[11].
    M and Z are the model's scratch (models.accel).
    Returns True when the limit clipped the command.
    """
    n = q.shape[0]
    h = dt / substeps
    qs, vs, d, tn, hh = W[0], W[1], W[2], W[3], W[4]
    k1v, k2q, k2v, k3q, k3v, k4v = W[5], W[6], W[7], W[8], W[9], W[10]
    tau = W[11]
    clipped = False
    for i in range(n):
        tau[i] = tau_cmd[i]
    actuate(model_id, p, q, tau, hh, Z)  # a robot's own gravity compensation, held over the period
    for i in range(n):  # the actuator's limit bounds what the motor applies (with the compensation)
        want = tau[i]
        tau[i] = min(max(want, -limit[i]), limit[i])
        if tau[i] != want:
            clipped = True
    for k in range(substeps):
        ts = t + k * h
        # stage 1 at ts: k1 = (q̇, q̈(q, q̇))
        disturbance(ts, base, bursts, amp, d)
        for i in range(n):
            tn[i] = tau[i] - d[i]
        accel(model_id, p, q, dq, tn, M, hh, k1v, Z)
        for i in range(n):
            qs[i] = q[i] + 0.5 * h * dq[i]
            vs[i] = dq[i] + 0.5 * h * k1v[i]
        # stage 2 at ts + h/2
        disturbance(ts + 0.5 * h, base, bursts, amp, d)
        for i in range(n):
            tn[i] = tau[i] - d[i]
        accel(model_id, p, qs, vs, tn, M, hh, k2v, Z)
        for i in range(n):
            k2q[i] = vs[i]
            qs[i] = q[i] + 0.5 * h * k2q[i]
            vs[i] = dq[i] + 0.5 * h * k2v[i]
        # stage 3 at ts + h/2 (same d)
        accel(model_id, p, qs, vs, tn, M, hh, k3v, Z)
        for i in range(n):
            k3q[i] = vs[i]
            qs[i] = q[i] + h * k3q[i]
            vs[i] = dq[i] + h * k3v[i]
        # stage 4 at ts + h
        disturbance(ts + h, base, bursts, amp, d)
        for i in range(n):
            tn[i] = tau[i] - d[i]
        accel(model_id, p, qs, vs, tn, M, hh, k4v, Z)
        for i in range(n):
            q[i] += h / 6.0 * (dq[i] + 2.0 * k2q[i] + 2.0 * k3q[i] + vs[i])
            dq[i] += h / 6.0 * (k1v[i] + 2.0 * k2v[i] + 2.0 * k3v[i] + k4v[i])
    return clipped
