"""Disturbances d(t): the paper's base term and step / half-sine bursts."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

BASE_NONE, BASE_PAPER = 0, 1
BASES = {"none": BASE_NONE, "paper": BASE_PAPER}
SHAPE_STEP, SHAPE_HALF_SINE = 0, 1
SHAPES = {"step": SHAPE_STEP, "half-sine": SHAPE_HALF_SINE}


@dataclass
class Disturbance:
    """d(t) = base(t) + Σ bursts; it enters as M q̈ + C q̇ + G + F = τ - d (eq. 1)."""

    base: int = BASE_PAPER
    # bursts[b] = (t0, width, shape); amplitude[b, joint]
    bursts: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    amplitude: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    @classmethod
    def make(cls, base: str, n: int, bursts: list[dict] | None = None) -> Disturbance:
        b = bursts or []
        arr = np.zeros((len(b), 3))
        amp = np.zeros((len(b), n))
        for j, burst in enumerate(b):
            arr[j] = (burst["t0"], burst["width"], SHAPES[burst["shape"]])
            amp[j] = burst["amplitude"]
        return cls(BASES[base], arr, amp)


@njit(cache=True, nogil=True, error_model="numpy")
def disturbance(t: float, base: int, bursts: np.ndarray, amplitude: np.ndarray, d: np.ndarray) -> None:
    """Write d(t) for every joint into d."""
    n = d.shape[0]
    if base == BASE_PAPER:
        hf = 0.5 * math.sin(200.0 * math.pi * t)
        d[0] = math.sin(4.0 * t) + hf  # Section 4: d1 = sin(4t) + 0.5 sin(200πt)
        if n > 1:
            d[1] = math.cos(4.0 * t) + hf  # d2 = cos(4t) + 0.5 sin(200πt)
        for i in range(2, n):
            d[i] = hf
    else:
        for i in range(n):
            d[i] = 0.0
    for b in range(bursts.shape[0]):
        t0 = bursts[b, 0]
        w = bursts[b, 1]
        if t0 <= t < t0 + w:
            f = 1.0 if bursts[b, 2] == SHAPE_STEP else math.sin(math.pi * (t - t0) / w)
            for i in range(n):
                d[i] += f * amplitude[b, i]
