"""The paper's shift function ψ(t), eq. (7), its derivative, eq. (10), and the trigger of a shift window."""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True, nogil=True)
def psi(t: float, t1: float, t_s: float) -> tuple[float, float]:
    """Return (ψ(t), ψ̇(t)) for a shift window opened at t1 of length T_s: eqs. (7), (10).

    Outside the open window (t1, t2 = t1 + T_s) ψ = 1 and ψ̇ = 0.
    """
    t2 = t1 + t_s
    if t <= t1 or t >= t2:
        return 1.0, 0.0
    phase = 2.0 * math.pi * (t2 - t) / (t2 - t1)
    p = 0.5 * math.cos(phase) + 0.5  # (7)
    dp = math.pi / (t2 - t1) * math.sin(phase)  # (10)
    return p, dp


@njit(cache=True, nogil=True)
def shift_trigger(s: float, w: float, tau: float) -> bool:
    """The literal NF-PPC opens a shift window when ω − |s| <= τω (Theorem 1, stated on s: it is what ω bounds)."""
    return w - abs(s) <= tau * w
