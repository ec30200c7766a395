"""The measurement model: what the controller sees of the plant's state, seeded and allocation-free.

Per joint i, once per control period (the sample at the period start, period dt):

- noise: z_q, z_dq ~ N(0, 1) from `numpy.random.Generator(PCG64(seed))`, drawn in blocks;
  position noise sigma_q = `plant.noise_q` (rad), velocity noise sigma_dq = `plant.noise_dq` (rad/s);
- without an encoder (`plant.encoder_bits = 0`): q_m = q + sigma_q·z_q, q̇_m = q̇ + sigma_dq·z_dq;
- with an encoder of b bits: the step is Δ = 2π / 2^b and q_m = Δ·floor((q + sigma_q·z_q)/Δ + ½)
  (the noise, if any, before the counter: q_m stays on the encoder grid); the velocity is the
  backward difference of q_m, v = (q_m,k − q_m,k−1)/dt, through a first-order low-pass filter of
  cutoff f_c = `plant.velocity_filter_hz`, discretised exactly for a held input:
  v_f,k = v_f,k−1 + a·(v − v_f,k−1), a = 1 − exp(−2π f_c dt) (f_c = 0: a = 1, the raw difference);
  the filter starts settled on the true q̇ at the first sample; then q̇_m = v_f + sigma_dq·z_dq.

The plant integrates the true state; only the measurement is affected.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numba import njit

BLOCK = 1024  # samples of noise drawn at a time


@njit(cache=True, nogil=True)
def measure_kernel(q: np.ndarray, dq: np.ndarray, Z: np.ndarray, j: int, sig_q: np.ndarray, sig_dq: np.ndarray,
                   step: float, a: float, inv_dt: float, first: bool, q_prev: np.ndarray, v_f: np.ndarray,
                   qm: np.ndarray, dqm: np.ndarray) -> None:
    """One sample of the measurement model (module docstring) into qm, dqm; Z[j] holds 2n normals."""
    n = q.shape[0]
    for i in range(n):
        x = q[i] + sig_q[i] * Z[j, i]
        if step > 0.0:
            x = math.floor(x / step + 0.5) * step
            if first:
                v_f[i] = dq[i]
            else:
                v_f[i] += a * ((x - q_prev[i]) * inv_dt - v_f[i])
            q_prev[i] = x
            v = v_f[i]
        else:
            v = dq[i]
        qm[i] = x
        dqm[i] = v + sig_dq[i] * Z[j, n + i]


def filter_gain(cutoff_hz: float, dt: float) -> float:
    """a = 1 − exp(−2π f_c dt) of the velocity filter; 1 (no filter) for f_c = 0."""
    return 1.0 if cutoff_hz <= 0.0 else 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt)


class Sensor:
    """Measured (q, q̇) of an n-joint plant, sampled every dt; `measure(q, dq)` fills `self.q`, `self.dq`."""

    def __init__(self, n: int, dt: float, noise_q: Sequence[float] | float = 0.0,
                 noise_dq: Sequence[float] | float = 0.0, encoder_bits: int = 0, velocity_filter_hz: float = 0.0,
                 seed: int = 0) -> None:
        self.n = n
        self.dt = float(dt)
        self.sig_q = np.broadcast_to(np.asarray(noise_q, dtype=np.float64), (n,)).copy()
        self.sig_dq = np.broadcast_to(np.asarray(noise_dq, dtype=np.float64), (n,)).copy()
        self.bits = int(encoder_bits)
        self.step = 2.0 * math.pi / 2.0 ** self.bits if self.bits > 0 else 0.0
        self.cutoff_hz = float(velocity_filter_hz)
        self.a = filter_gain(self.cutoff_hz, self.dt)
        self.inv_dt = 1.0 / self.dt
        self.seed = int(seed)
        self.noisy = bool((self.sig_q > 0).any() or (self.sig_dq > 0).any())
        self.Z = np.zeros((BLOCK if self.noisy else 1, 2 * n))
        self.q = np.zeros(n)
        self.dq = np.zeros(n)
        self._q_prev = np.zeros(n)
        self._v_f = np.zeros(n)
        self.reset()

    @property
    def active(self) -> bool:
        return self.noisy or self.bits > 0

    def reset(self) -> None:
        """Back to the first sample: the noise stream restarts from the seed, the filter unsettled."""
        self._rng = np.random.Generator(np.random.PCG64(self.seed))
        self._j = len(self.Z)  # the first measure() draws a block
        self._first = True
        self._q_prev[:] = 0.0
        self._v_f[:] = 0.0

    def measure(self, q: np.ndarray, dq: np.ndarray) -> None:
        j = self._j
        if j == len(self.Z):
            if self.noisy:
                self._rng.standard_normal(out=self.Z)
            j = 0
        measure_kernel(q, dq, self.Z, j, self.sig_q, self.sig_dq, self.step, self.a, self.inv_dt, self._first,
                       self._q_prev, self._v_f, self.q, self.dq)
        self._j = j + 1
        self._first = False
