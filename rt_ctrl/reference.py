"""Reference trajectories q_d(t), q̇_d(t), q̈_d(t): the paper's circle, a set-point, per-joint sinusoids.

Every kind is q_d,i = offset_i + A_i sin(w_i t + φ_i), so one kernel serves them all; q̈_d,i = −A_i w_i² sin(w_i t + φ_i)
(`reference_accel`, used by the computed-torque baseline `ctc`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import IntEnum

import numpy as np
from numba import njit

from rt_ctrl.joints import broadcast


class Ref(IntEnum):
    """Rows of a reference's parameter block R[row, joint]: q_d = offset + A sin(w t + φ)."""

    OFFSET = 0  # rad
    AMP = 1  # A, rad
    W = 2  # w, rad/s
    PHASE = 3  # φ, rad


@njit(cache=True, nogil=True)
def angle(t: float, R: np.ndarray, i: int) -> float:
    """w_i t + φ_i, the argument of joint i's sinusoid."""
    return R[Ref.W, i] * t + R[Ref.PHASE, i]


@njit(cache=True, nogil=True)
def reference_kernel(t: float, R: np.ndarray, q_d: np.ndarray, dq_d: np.ndarray) -> None:
    """Write q_d(t) and q̇_d(t) for every joint."""
    for i in range(q_d.shape[0]):
        a = angle(t, R, i)
        q_d[i] = R[Ref.OFFSET, i] + R[Ref.AMP, i] * math.sin(a)
        dq_d[i] = R[Ref.AMP, i] * R[Ref.W, i] * math.cos(a)


@njit(cache=True, nogil=True)
def reference_accel(t: float, R: np.ndarray, ddq_d: np.ndarray) -> None:
    """Write q̈_d(t) = −A w² sin(w t + φ) for every joint (the derivative of reference_kernel's q̇_d)."""
    for i in range(ddq_d.shape[0]):
        w = R[Ref.W, i]
        ddq_d[i] = -R[Ref.AMP, i] * w * w * math.sin(angle(t, R, i))


class Reference:
    """A reference: `at(t)` fills the preallocated `q_d`, `dq_d` (and returns them); `accel(t)` fills `ddq_d`."""

    def __init__(self, offset: Sequence[float], amplitude: Sequence[float], w: Sequence[float],
                 phase: Sequence[float]) -> None:
        self.R = np.array([offset, amplitude, w, phase], dtype=np.float64)
        n = self.R.shape[1]
        self.q_d = np.zeros(n)
        self.dq_d = np.zeros(n)
        self.ddq_d = np.zeros(n)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        reference_kernel(t, self.R, self.q_d, self.dq_d)
        return self.q_d, self.dq_d

    def accel(self, t: float) -> np.ndarray:
        reference_accel(t, self.R, self.ddq_d)
        return self.ddq_d


def reference_block(section: dict, n: int) -> np.ndarray:
    """The 4×n parameter block R of a `[reference]` config section (what rt_ctrl.sim.build_reference builds)."""
    def joints(key: str) -> list[float]:
        return broadcast(section[key], n, f"reference.{key}")

    kind = section["kind"]
    if kind == "paper-circle":
        return paper_circle(n, float(section["radius"])).R
    if kind == "setpoint":
        return setpoint(joints("target")).R
    return sine(joints("offset"), joints("amplitude"), joints("freq_hz"), joints("phase")).R


def paper_circle(n: int, radius: float = 0.8) -> Reference:
    """q_d = (0.8 cos t, 0.8 sin t) (Section 4); joint i > 1 continues the phase pattern."""
    phase = [math.pi / 2 - i * math.pi / 2 for i in range(n)]
    return Reference([0.0] * n, [radius] * n, [1.0] * n, phase)


def setpoint(target: Sequence[float]) -> Reference:
    """A constant q_d = target."""
    n = len(target)
    return Reference(list(target), [0.0] * n, [0.0] * n, [0.0] * n)


def sine(offset: Sequence[float], amplitude: Sequence[float], freq_hz: Sequence[float],
         phase: Sequence[float]) -> Reference:
    """Per-joint q_d,i = offset_i + amplitude_i sin(2π f_i t + phase_i)."""
    return Reference(offset, amplitude, [2 * math.pi * f for f in freq_hz], phase)
