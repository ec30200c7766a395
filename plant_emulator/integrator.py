"""Fixed-step RK4 over one control period, with the command held (zero-order hold)."""

from __future__ import annotations

import numpy as np
from numba import njit

from plant_emulator.disturbance import disturbance
from plant_emulator.models import accel

# Rows of the work block W[row, joint].
_K1Q, _K1V, _K2Q, _K2V, _K3Q, _K3V, _K4Q, _K4V, _QS, _VS, _D, _TN, _H = range(13)
N_WORK = 13


@njit(cache=True, nogil=True)
def _deriv(model_id: int, p: np.ndarray, t: float, q: np.ndarray, dq: np.ndarray, tau: np.ndarray,
           base: int, bursts: np.ndarray, amp: np.ndarray, W: np.ndarray, M: np.ndarray,
           kq: np.ndarray, kv: np.ndarray) -> None:
    """kq = q̇, kv = q̈ at (t, q, q̇) with d(t) evaluated at this stage time."""
    n = q.shape[0]
    d = W[_D]
    tn = W[_TN]
    disturbance(t, base, bursts, amp, d)
    for i in range(n):
        tn[i] = tau[i] - d[i]
        kq[i] = dq[i]
    accel(model_id, p, q, dq, tn, M, W[_H], kv)


@njit(cache=True, nogil=True)
def rk4_period(model_id: int, p: np.ndarray, t: float, dt: float, substeps: int, q: np.ndarray,
               dq: np.ndarray, tau: np.ndarray, base: int, bursts: np.ndarray, amp: np.ndarray,
               W: np.ndarray, M: np.ndarray) -> None:
    """Advance (q, q̇) in place from t to t + dt by `substeps` classic RK4 steps, τ held."""
    n = q.shape[0]
    h = dt / substeps
    qs, vs = W[_QS], W[_VS]
    for k in range(substeps):
        ts = t + k * h
        _deriv(model_id, p, ts, q, dq, tau, base, bursts, amp, W, M, W[_K1Q], W[_K1V])
        for i in range(n):
            qs[i] = q[i] + 0.5 * h * W[_K1Q, i]
            vs[i] = dq[i] + 0.5 * h * W[_K1V, i]
        _deriv(model_id, p, ts + 0.5 * h, qs, vs, tau, base, bursts, amp, W, M, W[_K2Q], W[_K2V])
        for i in range(n):
            qs[i] = q[i] + 0.5 * h * W[_K2Q, i]
            vs[i] = dq[i] + 0.5 * h * W[_K2V, i]
        _deriv(model_id, p, ts + 0.5 * h, qs, vs, tau, base, bursts, amp, W, M, W[_K3Q], W[_K3V])
        for i in range(n):
            qs[i] = q[i] + h * W[_K3Q, i]
            vs[i] = dq[i] + h * W[_K3V, i]
        _deriv(model_id, p, ts + h, qs, vs, tau, base, bursts, amp, W, M, W[_K4Q], W[_K4V])
        for i in range(n):
            q[i] += h / 6.0 * (W[_K1Q, i] + 2.0 * W[_K2Q, i] + 2.0 * W[_K3Q, i] + W[_K4Q, i])
            dq[i] += h / 6.0 * (W[_K1V, i] + 2.0 * W[_K2V, i] + 2.0 * W[_K3V, i] + W[_K4V, i])
