"""Safety layer: finite check, singularity policy, fault latch and torque limit (no I/O)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

ON_SINGULAR = {"zero": 0, "hold": 1}

# Bits of the flag word returned by one controller step (see law.Controller.step).
EV_SINGULAR = 1  # a joint entered a singularity (|ξ| >= 1 or a non-finite value)
EV_SHIFT_START = 2  # a shift window opened on some joint
EV_SHIFT_END = 4  # a shift window closed on some joint
EV_FAULT = 8  # the fault latched this tick (safe torque from now on)
EV_LIMITED = 16  # the torque limit clipped some joint
EV_SINGULAR_END = 32  # a joint left a singularity


@njit(cache=True, nogil=True)
def apply_safety(
    tau_raw: np.ndarray,
    singular: np.ndarray,
    limit: np.ndarray,
    safe: np.ndarray,
    policy: int,
    latch: bool,
    fault: np.ndarray,
    out: np.ndarray,
) -> int:
    """Decide the torque written to `out` from the law's `tau_raw`; return event bits.

    A singular or non-finite joint makes the whole command unsafe: `policy` 0 writes
    the safe torque, 1 holds the previous command. With `latch`, the first such tick
    latches `fault[0]` and every later tick writes the safe torque.
    """
    n = tau_raw.shape[0]
    bad = False
    for i in range(n):
        if singular[i] != 0.0 or not math.isfinite(tau_raw[i]):
            bad = True
    ev = 0
    latched = fault[0] != 0.0  # the latch applies from the tick after the fault
    if bad and latch and not latched:
        fault[0] = 1.0
        ev |= EV_FAULT
    if latched or (bad and policy == 0):
        for i in range(n):
            out[i] = safe[i]
    elif not bad:
        for i in range(n):
            out[i] = tau_raw[i]
    # policy 1 (hold) leaves out[] as the previous command
    for i in range(n):
        lim = limit[i]
        if out[i] > lim:
            out[i] = lim
            ev |= EV_LIMITED
        elif out[i] < -lim:
            out[i] = -lim
            ev |= EV_LIMITED
    return ev
