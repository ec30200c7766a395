"""Gain limits of the sampled s-loop with a delayed command (numpy only; used by the config's "auto" rules).

With the gain K (N·m per rad/s) and ‖M⁻¹‖ ≤ α (the paper's Property 1), one control period dt
changes s by about −a·s with a = K·dt·α. A command that acts D = d + f periods after the state
it answers (d whole periods, then f of the next one) gives the sampled loop

    s[k+1] = s[k] − a·((1 − f)·s[k−d] + f·s[k−d−1]),

which is stable for a < a_max(D): 2 for D = 0 (and D = 0.5), more in between (3.33 at D = 0.3: a
command that arrives early in the period helps), 1.43 for D = 0.7, 1 for D = 1, 0.735 for D = 1.7,
0.618 for D = 2 (the golden ratio's inverse).
"""

from __future__ import annotations

import math

import numpy as np


def loop_poly(a: float, delay: float) -> np.ndarray:
    """Characteristic polynomial (highest power first) of the delayed sampled s-loop above."""
    d = int(math.floor(delay))
    f = delay - d
    c = np.zeros(d + 3)
    c[0], c[1] = 1.0, -1.0
    c[1 + d] += a * (1.0 - f)
    c[2 + d] += a * f
    return c


def stable_gain_limit(delay: float, tol: float = 1e-9) -> float:
    """a_max(D): the largest a = K·dt·α for which the loop with a command delay of D periods is stable."""
    if not (math.isfinite(delay) and delay >= 0.0):
        raise ValueError(f"delay must be a number of periods >= 0, got {delay}")
    lo, hi = 0.0, 10.0  # the stable gains are one interval (0, a_max), and a_max <= 1/f < 10 here
    if np.abs(np.roots(loop_poly(hi, delay))).max() < 1.0:
        return hi
    while hi - lo > tol:
        a = 0.5 * (lo + hi)
        if np.abs(np.roots(loop_poly(a, delay))).max() < 1.0:
            lo = a
        else:
            hi = a
    return lo
