"""The telemetry tap: one row per tick into a preallocated block of telemetry rows.

The block is a `telemetry.schema.row_dtype(n)` array seen as 2-D float64 and int64
arrays over the same memory; one numba call writes the whole row.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from rt_ctrl.law import S_EPS, S_PSI, S_S, S_SHIFT, S_SING, S_W, S_XI
from telemetry.ring import ring_commit, ring_reserve
from telemetry.schema import row_dtype

# Order of the per-joint column starts passed to tap_row.
_JOINT_FIELDS = ("q", "dq", "q_ref", "dq_ref", "s", "omega", "psi", "xi", "eps", "tau", "singular", "shifting")
_SCALAR_FIELDS = ("t", "tick", "lateness_ns", "compute_ns", "state_age_ns")
# Rows of the controller internals block S, in the order of _JOINT_FIELDS[4:11].
_S_ROWS = np.array([S_S, S_W, S_PSI, S_XI, S_EPS, -1, S_SING, S_SHIFT], dtype=np.int64)


def columns(n: int) -> np.ndarray:
    """Column (8-byte word) offsets of each field in a row, in tap order."""
    dt = row_dtype(n)
    names = _SCALAR_FIELDS + _JOINT_FIELDS
    return np.array([dt.fields[f][1] // 8 for f in names], dtype=np.int64)


@njit(cache=True, nogil=True)
def tap_row(F: np.ndarray, I: np.ndarray, r: int, cols: np.ndarray, t: float, tick: int,
            q: np.ndarray, dq: np.ndarray, q_d: np.ndarray, dq_d: np.ndarray, S: np.ndarray,
            tau: np.ndarray, lateness_ns: int, compute_ns: int, state_age_ns: int) -> None:
    """Write one telemetry row r (F and I view the same block as float64 and int64)."""
    n = q.shape[0]
    F[r, cols[0]] = t
    I[r, cols[1]] = tick
    I[r, cols[2]] = lateness_ns
    I[r, cols[3]] = compute_ns
    I[r, cols[4]] = state_age_ns
    for i in range(n):
        F[r, cols[5] + i] = q[i]
        F[r, cols[6] + i] = dq[i]
        F[r, cols[7] + i] = q_d[i]
        F[r, cols[8] + i] = dq_d[i]
        F[r, cols[14] + i] = tau[i]
    for k in range(_S_ROWS.shape[0]):
        row = _S_ROWS[k]
        if row >= 0:
            c = cols[9 + k]
            for i in range(n):
                F[r, c + i] = S[row, i]


class RowBlock:
    """A block of telemetry rows filled one tick at a time."""

    def __init__(self, n: int, capacity: int) -> None:
        self.rows = np.zeros(capacity, dtype=row_dtype(n))
        width = self.rows.dtype.itemsize // 8
        self.F = self.rows.view(np.float64).reshape(capacity, width)
        self.I = self.rows.view(np.int64).reshape(capacity, width)
        self.cols = columns(n)
        self.capacity = capacity
        self.count = 0


@njit(cache=True, nogil=True)
def tap_ring(H: np.ndarray, F: np.ndarray, I: np.ndarray, cols: np.ndarray, t: float, tick: int,
             q: np.ndarray, dq: np.ndarray, q_d: np.ndarray, dq_d: np.ndarray, S: np.ndarray, tau: np.ndarray,
             lateness_ns: int, compute_ns: int, state_age_ns: int) -> bool:
    """Reserve a slot in a telemetry.ring.ShmRing (header H), write the row, commit; False if dropped."""
    r = ring_reserve(H)
    if r < 0:
        return False
    tap_row(F, I, r, cols, t, tick, q, dq, q_d, dq_d, S, tau, lateness_ns, compute_ns, state_age_ns)
    ring_commit(H)
    return True
