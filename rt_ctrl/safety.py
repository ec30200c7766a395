"""Safety layer: finite check, singularity policy, divergence watchdog, fault latch and torque limit (no I/O)."""

from __future__ import annotations

import math
from enum import IntEnum

import numpy as np
from numba import njit


class OnSingular(IntEnum):
    """What a singular tick commands (`safety.on_singular`)."""

    ZERO = 0  # the safe torque
    HOLD = 1  # the previous command


ON_SINGULAR = {"zero": OnSingular.ZERO, "hold": OnSingular.HOLD}


class EventBit(IntEnum):
    """Bits of the flag word one controller step returns (law.Controller.flags)."""

    SINGULAR = 1  # a joint entered a singularity (|ξ| >= 1 or a non-finite value)
    SHIFT_START = 2  # a shift window opened on some joint
    SHIFT_END = 4  # a shift window closed on some joint
    FAULT = 8  # the fault latched this tick (safe torque from now on)
    LIMITED = 16  # the torque limit clipped some joint
    SINGULAR_END = 32  # a joint left a singularity
    DIVERGENCE = 64  # the divergence watchdog fired this tick (the fault latched with it)


# The bits under the names the drivers and tests import.
EV_SINGULAR, EV_SHIFT_START, EV_SHIFT_END = EventBit.SINGULAR, EventBit.SHIFT_START, EventBit.SHIFT_END
EV_FAULT = EventBit.FAULT
EV_LIMITED, EV_SINGULAR_END, EV_DIVERGENCE = EventBit.LIMITED, EventBit.SINGULAR_END, EventBit.DIVERGENCE


class DivReason(IntEnum):
    """Why the divergence watchdog fired (trip[Trip.REASON]); NONE while it has not."""

    NONE = 0
    RATIO = 1  # |s| > ratio·ω for ratio_ticks ticks
    SATURATION = 2  # the law's torque beyond the limit for sat_ticks ticks
    NONFINITE = 3  # q or q̇ not finite


class Trip(IntEnum):
    """Layout of the divergence watchdog's trip record: what fired, on which joint, by how much, how long."""

    REASON = 0  # a DivReason
    JOINT = 1  # the joint
    VALUE = 2  # |s|/ω (ratio), the law's torque in N·m (saturation), the non-finite q or q̇ (nonfinite)
    LIMIT = 3  # the ratio limit, the torque limit in N·m, NaN (nonfinite)
    TICKS = 4  # for how many consecutive ticks (1 for nonfinite)


N_TRIP = len(Trip)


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
    trip: np.ndarray,
) -> int:
    """Catch a control failure that is not a singularity; return event bits (EventBit).

    Fires (latches `fault[0]`, fills `trip` (Trip layout), returns DIVERGENCE | FAULT) on the tick when
    (c) q or q̇ of a joint is not finite, at once; or (a) |s| > ratio·ω on a joint for `ratio_ticks`
    consecutive ticks (it fires on the ratio_ticks-th); or (b) the law's torque is beyond the
    torque limit on a joint for `sat_ticks` consecutive ticks. ratio <= 0 or sat_ticks <= 0 turns
    that criterion off; an infinite limit never saturates. `n_ratio`, `n_sat` are the per-joint
    counters. Once the fault is latched it watches nothing (the safe torque is already commanded).
    """
    if fault[0] != 0.0:
        return 0
    n = q.shape[0]
    reason = DivReason.NONE
    joint = -1
    value = 0.0
    bound = math.nan
    ticks = 0
    for i in range(n):
        if not math.isfinite(q[i]) or not math.isfinite(dq[i]):
            reason = DivReason.NONFINITE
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
        if reason == DivReason.NONE and n_ratio[i] >= ratio_ticks:
            reason = DivReason.RATIO
            joint = i
            value = abs(s[i]) / w[i]
            bound = ratio
            ticks = int(n_ratio[i])
        if reason == DivReason.NONE and sat_ticks > 0 and n_sat[i] >= sat_ticks:
            reason = DivReason.SATURATION
            joint = i
            value = tau_raw[i]
            bound = limit[i]
            ticks = int(n_sat[i])
    if reason == DivReason.NONE:
        return 0
    fault[0] = 1.0
    trip[Trip.REASON] = reason.value
    trip[Trip.JOINT] = joint
    trip[Trip.VALUE] = value
    trip[Trip.LIMIT] = bound
    trip[Trip.TICKS] = ticks
    return EventBit.DIVERGENCE | EventBit.FAULT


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
    """Decide the torque written to `out` from the law's `tau_raw`; return event bits (EventBit).

    A singular (`singular[i]` != 0) or non-finite joint makes the whole command unsafe: `policy`
    OnSingular.ZERO writes the safe torque, HOLD holds the previous command. With `latch`, the first
    such tick latches `fault[0]` and every later tick writes the safe torque.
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
        ev |= EventBit.FAULT
    if latched or (bad and policy == OnSingular.ZERO):
        for i in range(n):
            out[i] = safe[i]
    elif not bad:
        for i in range(n):
            out[i] = tau_raw[i]
    # OnSingular.HOLD leaves out[] as the previous command
    for i in range(n):
        lim = limit[i]
        if out[i] > lim:
            out[i] = lim
            ev |= EventBit.LIMITED
        elif out[i] < -lim:
            out[i] = -lim
            ev |= EventBit.LIMITED
    return ev


@njit(cache=True, nogil=True)
def joint_limit_changes(q: np.ndarray, lower: np.ndarray, upper: np.ndarray, outside: np.ndarray) -> int:
    """Update `outside[i]` (1.0: q_i is beyond its position limits [lower_i, upper_i]) and return how many
    joints crossed a limit this tick (in or out). Allocates nothing."""
    changes = 0
    for i in range(q.shape[0]):
        out = 1.0 if (q[i] < lower[i] or q[i] > upper[i]) else 0.0
        if out != outside[i]:
            outside[i] = out
            changes += 1
    return changes
