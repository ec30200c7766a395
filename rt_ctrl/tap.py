"""The telemetry tap: one row per tick into a preallocated block of telemetry rows.

The block is a `telemetry.schema.row_dtype(n)` array seen as 2-D float64 and int64
arrays over the same memory; one numba call writes the whole row. Every field is
found BY NAME: `Col` has one member per `telemetry.schema.FIELDS` name, `columns(n)`
looks each one's word offset up in the row dtype, and `tap_row` writes each from its
named source (an argument, or a `law.Sig` row of the controller's S). Reordering the
schema's fields moves the offsets, never a value into another field; adding, removing,
renaming or retyping one fails at import until `Col` and `tap_row` follow.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np
from numba import njit

from rt_ctrl.law import Sig
from telemetry.ring import ring_commit, ring_reserve
from telemetry.schema import FIELDS, row_dtype


class Col(IntEnum):
    """The telemetry fields, named as in telemetry.schema (lower case): cols[Col.X] is field x's word offset."""

    T = 0  # argument t (float)
    TICK = 1  # argument tick (integer)
    LATENESS_NS = 2  # argument lateness_ns (integer)
    COMPUTE_NS = 3  # argument compute_ns (integer)
    STATE_AGE_NS = 4  # argument state_age_ns (integer)
    Q = 5  # argument q, per joint
    DQ = 6  # argument dq
    Q_REF = 7  # argument q_d
    DQ_REF = 8  # argument dq_d
    TAU = 9  # argument tau
    S = 10  # S[Sig.S], per joint
    OMEGA = 11  # S[Sig.OMEGA]
    PSI = 12  # S[Sig.PSI]
    XI = 13  # S[Sig.XI]
    EPS = 14  # S[Sig.EPS]
    SINGULAR = 15  # S[Sig.SINGULAR] (a flag)
    SHIFTING = 16  # S[Sig.SHIFTING] (a flag)


# How tap_row writes each field: as an integer (through the int64 view) or a float, once or per joint.
_INT_COLS = {Col.TICK, Col.LATENESS_NS, Col.COMPUTE_NS, Col.STATE_AGE_NS}
_SCALAR_COLS = {Col.T} | _INT_COLS


def _check_schema() -> None:
    """The schema's fields are exactly Col's, each of the kind and shape tap_row writes it as."""
    names = {f.name for f in FIELDS}
    ours = {c.name.lower() for c in Col}
    if names != ours:
        raise ImportError(f"rt_ctrl.tap: telemetry.schema has fields {sorted(names - ours)} the tap does not write "
                          f"and lacks {sorted(ours - names)}: update rt_ctrl.tap.Col and tap_row")
    for f in FIELDS:
        c = Col[f.name.upper()]
        if (f.kind == "i8") != (c in _INT_COLS) or f.per_joint == (c in _SCALAR_COLS):
            raise ImportError(f"rt_ctrl.tap: telemetry field {f.name!r} ({f.kind}, per_joint={f.per_joint}) "
                              "is not what tap_row writes: update rt_ctrl.tap")


_check_schema()


def columns(n: int) -> np.ndarray:
    """Word (8-byte) offsets of the fields in a row of n joints, indexed by Col, found by name."""
    fields = row_dtype(n).fields
    return np.array([fields[c.name.lower()][1] // 8 for c in Col], dtype=np.int64)


@njit(cache=True, nogil=True)
def tap_row(F: np.ndarray, I: np.ndarray, r: int, cols: np.ndarray, t: float, tick: int,
            q: np.ndarray, dq: np.ndarray, q_d: np.ndarray, dq_d: np.ndarray, S: np.ndarray,
            tau: np.ndarray, lateness_ns: int, compute_ns: int, state_age_ns: int) -> None:
    """Write one telemetry row r (F and I view the same block as float64 and int64; cols = columns(n))."""
    F[r, cols[Col.T]] = t
    I[r, cols[Col.TICK]] = tick
    I[r, cols[Col.LATENESS_NS]] = lateness_ns
    I[r, cols[Col.COMPUTE_NS]] = compute_ns
    I[r, cols[Col.STATE_AGE_NS]] = state_age_ns
    for i in range(q.shape[0]):
        F[r, cols[Col.Q] + i] = q[i]
        F[r, cols[Col.DQ] + i] = dq[i]
        F[r, cols[Col.Q_REF] + i] = q_d[i]
        F[r, cols[Col.DQ_REF] + i] = dq_d[i]
        F[r, cols[Col.TAU] + i] = tau[i]
        F[r, cols[Col.S] + i] = S[Sig.S, i]
        F[r, cols[Col.OMEGA] + i] = S[Sig.OMEGA, i]
        F[r, cols[Col.PSI] + i] = S[Sig.PSI, i]
        F[r, cols[Col.XI] + i] = S[Sig.XI, i]
        F[r, cols[Col.EPS] + i] = S[Sig.EPS, i]
        F[r, cols[Col.SINGULAR] + i] = S[Sig.SINGULAR, i]
        F[r, cols[Col.SHIFTING] + i] = S[Sig.SHIFTING, i]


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
