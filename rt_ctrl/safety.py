"""Safety layer: finite check, singularity policy, divergence watchdog, fault latch and torque limit (no I/O)."""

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
EV_DIVERGENCE = 64  # the divergence watchdog fired this tick (the fault latched with it)

# Why the divergence watchdog fired (info[DIV_REASON]).
DIV_RATIO, DIV_SATURATION, DIV_NONFINITE = 1, 2, 3
DIV_NAMES = {DIV_RATIO: "ratio", DIV_SATURATION: "saturation", DIV_NONFINITE: "nonfinite"}
# Layout of the watchdog's info block: reason, joint, the value that tripped it, for how many ticks.
DIV_REASON, DIV_JOINT, DIV_VALUE, DIV_TICKS = range(4)


@njit(cache=True, nogil=True)
def divergence_watchdog(
    q: np.ndarray,
    dq: np.ndarray,
    s: np.ndarray,
    w: np.ndarray,
    tau_raw: np.ndarray,
    limit: np.ndarray,
    ratio: float,
    ratio_ticks: int,
    sat_ticks: int,
    n_ratio: np.ndarray,
    n_sat: np.ndarray,
    fault: np.ndarray,
    info: np.ndarray,
) -> int:
    """Catch a control failure that is not a singularity; return event bits.

    Fires (latches `fault[0]`, fills `info`, returns EV_DIVERGENCE | EV_FAULT) on the tick when
    (c) q or q̇ of a joint is not finite, at once; or (a) |s| > ratio·ω on a joint for `ratio_ticks`
    consecutive ticks (it fires on the ratio_ticks-th); or (b) the law's torque is beyond the
    torque limit on a joint for `sat_ticks` consecutive ticks. ratio <= 0 or sat_ticks <= 0 turns
    that criterion off; an infinite limit never saturates. `n_ratio`, `n_sat` are the per-joint
    counters. Once the fault is latched it watches nothing (the safe torque is already commanded).
    """
    if fault[0] != 0.0:
        return 0
    n = q.shape[0]
    reason = 0
    joint = -1
    value = 0.0
    ticks = 0
    for i in range(n):
        if not math.isfinite(q[i]) or not math.isfinite(dq[i]):
            reason = DIV_NONFINITE
            joint = i
            value = q[i] if not math.isfinite(q[i]) else dq[i]
            ticks = 1
            break
    for i in range(n):
        if ratio > 0.0 and abs(s[i]) > ratio * w[i]:
            n_ratio[i] += 1.0
        else:
            n_ratio[i] = 0.0
        if sat_ticks > 0 and abs(tau_raw[i]) > limit[i]:
            n_sat[i] += 1.0
        else:
            n_sat[i] = 0.0
        if reason == 0 and n_ratio[i] >= ratio_ticks:
            reason = DIV_RATIO
            joint = i
            value = abs(s[i]) / w[i]
            ticks = int(n_ratio[i])
        if reason == 0 and sat_ticks > 0 and n_sat[i] >= sat_ticks:
            reason = DIV_SATURATION
            joint = i
            value = tau_raw[i]
            ticks = int(n_sat[i])
    if reason == 0:
        return 0
    fault[0] = 1.0
    info[DIV_REASON] = reason
    info[DIV_JOINT] = joint
    info[DIV_VALUE] = value
    info[DIV_TICKS] = ticks
    return EV_DIVERGENCE | EV_FAULT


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
