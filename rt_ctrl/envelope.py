"""The prescribed performance function ω(t) of the paper, eq. (18)."""

from __future__ import annotations

import math

from numba import njit

# exp() below this argument is zero in float64; past it ω(t) = ω_Tf exactly.
_EXP_FLOOR = -745.0


@njit(cache=True, nogil=True)
def omega(t: float, omega0: float, omega_tf: float, t_f: float) -> tuple[float, float]:
    """Return (ω(t), ω̇(t)) for one joint: eq. (18) and its time derivative."""
    if t <= 0.0:
        # Eq. (18) at t -> 0+: ω = ω0, ω̇ = -(ω0 - ω_Tf)
        return omega0, -(omega0 - omega_tf)
    if t >= t_f:
        return omega_tf, 0.0
    a = -t_f * t / (t_f - t)
    if a < _EXP_FLOOR:
        return omega_tf, 0.0
    ex = math.exp(a)
    w = (omega0 - omega_tf) * ex + omega_tf  # (18)
    dw = -(omega0 - omega_tf) * ex * t_f * t_f / ((t_f - t) * (t_f - t))  # d/dt of (18)
    return w, dw


def omega0_auto(s0: float, omega_tf: float) -> float:
    """The `omega0 = "auto"` rule: ω0 = 2|s(0)| + ω_Tf, so that |ξ(0)| < ½ (Remark 5)."""
    return 2.0 * abs(s0) + omega_tf
