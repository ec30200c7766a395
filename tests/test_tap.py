"""The telemetry tap writes every schema field from its own source, found by name (rt_ctrl.tap)."""

from __future__ import annotations

import numpy as np
import pytest

import rt_ctrl.tap as tap
from rt_ctrl.law import Controller, Sig
from rt_ctrl.tap import Col, RowBlock, columns, tap_row
from telemetry.schema import FIELD_NAMES, FIELDS, row_dtype

N = 3


def tapped(block: RowBlock, r: int, seed: int) -> dict[str, np.ndarray | float | int]:
    """Tap row r from a real controller's S and distinct inputs; return what each field must hold."""
    rng = np.random.default_rng(seed)
    q, dq, q_d, dq_d, tau = rng.normal(size=(5, N))
    ctrl = Controller("nfppc", N, k=2.0, lam=20.0, omega0=1.0, omega_tf=0.03, t_f=2.0, tau=0.2, t_s=0.5)
    ctrl.step(0.25, q, dq, q_d, dq_d, np.zeros(N))
    S = ctrl.S
    S[Sig.SHIFTING] = [1.0, 0.0, 1.0]  # flags that differ per joint and from the singular ones
    S[Sig.SINGULAR] = [0.0, 1.0, 1.0]
    t, tick, late, comp, age = 0.125 + seed, 7 + seed, -11 - seed, 13 + seed, 17 + seed
    tap_row(block.F, block.I, r, block.cols, t, tick, q, dq, q_d, dq_d, S, tau, late, comp, age)
    return {"t": t, "tick": tick, "lateness_ns": late, "compute_ns": comp, "state_age_ns": age,
            "q": q, "dq": dq, "q_ref": q_d, "dq_ref": dq_d, "tau": tau,
            "s": ctrl.s.copy(), "omega": ctrl.omega.copy(), "psi": ctrl.psi.copy(), "xi": ctrl.xi.copy(),
            "eps": ctrl.eps.copy(), "singular": S[Sig.SINGULAR].copy(), "shifting": S[Sig.SHIFTING].copy()}


def check_row(row: np.void, want: dict) -> None:
    assert set(want) == set(FIELD_NAMES)
    for name, value in want.items():
        np.testing.assert_array_equal(row[name], value, err_msg=name)
    # no two per-joint fields hold the same values: a misplaced column would have shown above
    per_joint = [want[f.name] for f in FIELDS if f.per_joint and f.kind == "f8"]
    assert len({tuple(v) for v in per_joint}) == len(per_joint)


def test_every_field_lands_in_its_named_column() -> None:
    block = RowBlock(N, 4)
    wants = [tapped(block, r, seed=r) for r in (2, 0)]
    check_row(block.rows[2], wants[0])
    check_row(block.rows[0], wants[1])
    assert not block.rows[1].tobytes().strip(b"\0")  # untouched rows stay zero


@pytest.mark.parametrize("order", ["reversed", "shuffled"])
def test_a_reordered_schema_moves_the_offsets_not_the_values(order: str, monkeypatch: pytest.MonkeyPatch) -> None:
    base = row_dtype(N)
    names = list(base.names)[::-1] if order == "reversed" else list(np.random.default_rng(5).permutation(base.names))
    assert names != list(base.names)
    moved = np.dtype([(name, base.fields[name][0]) for name in names])
    before = columns(N)
    monkeypatch.setattr(tap, "row_dtype", lambda n: moved)
    block = RowBlock(N, 2)
    assert block.rows.dtype == moved
    assert list(block.cols) != list(before)  # the same tap, other offsets
    want = tapped(block, 1, seed=3)
    check_row(block.rows[1], want)


def test_columns_are_the_schema_offsets_by_name() -> None:
    dt = row_dtype(N)
    cols = columns(N)
    assert len(cols) == len(Col) == len(FIELDS)
    for c in Col:
        assert cols[c] * 8 == dt.fields[c.name.lower()][1]


@pytest.mark.parametrize("change", ["renamed", "retyped", "added"])
def test_a_schema_the_tap_does_not_write_fails_loudly(change: str, monkeypatch: pytest.MonkeyPatch) -> None:
    fields = list(FIELDS)
    i = FIELD_NAMES.index("tau")
    if change == "renamed":
        fields[i] = fields[i]._replace(name="torque")
    elif change == "retyped":
        fields[i] = fields[i]._replace(kind="i8")
    else:
        fields.append(fields[i]._replace(name="tau_raw", number=99))
    monkeypatch.setattr(tap, "FIELDS", tuple(fields))
    with pytest.raises(ImportError, match="rt_ctrl.tap"):
        tap._check_schema()
