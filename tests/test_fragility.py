"""The fragility map's branching (tools/fragility.py): a branched run is bit-identical to a full run."""

from __future__ import annotations

import fragility
import numpy as np
import pytest

from rt_ctrl.config import load_config
from rt_ctrl.sim import build, simulate

TICKS = 300  # the burst and a little after it: enough to compare, short to run


def _full(kind: str, overrides: list[str], shape: str, width: float, amp: float, stop: int) -> tuple[np.ndarray, bool]:
    burst = f'disturbance.burst=[{{t0={fragility.T0}, width={width}, shape="{shape}", amplitude={amp}}}]'
    run = build(load_config("paper-case1", overrides + [burst], controller=kind))
    res = simulate(run, stop=stop)
    assert res.rows is not None
    return res.rows, res.fault


@pytest.mark.parametrize("kind, overrides", [
    ("nfppc-ed", fragility.NO_LIMIT + ["plant.delay_periods=2"]),
    ("nfppc-ed", ["plant.apply_phase=0.7", "plant.delay_periods=1", "plant.noise_q=1e-5", "plant.noise_dq=1e-3",
                  "plant.encoder_bits=20"]),
    ("tppc", fragility.NO_LIMIT + ["plant.delay_periods=1"]),
])
def test_a_branched_run_is_bit_identical_to_a_full_run(kind: str, overrides: list[str]) -> None:
    b = fragility.Brancher(kind, overrides=overrides)
    # another burst first, so that the one compared starts from a restored snapshot, not a fresh one
    b.branch("step", 0.1, 900.0, ticks=TICKS, early_stop=False)
    rows, fault, _ = b.branch("half-sine", 0.05, 160.0, ticks=TICKS, early_stop=False)
    full, full_fault = _full(kind, overrides, "half-sine", 0.05, 160.0, b.i0 + TICKS)
    assert len(rows) == TICKS
    ref = full[b.i0:]
    for name in ref.dtype.names:
        if name in ("lateness_ns", "compute_ns", "state_age_ns"):  # loop timing, not the run
            continue
        np.testing.assert_array_equal(rows[name], ref[name], err_msg=f"column {name}")
    assert fault == full_fault


def test_trial_counts_a_latched_fault_as_broken() -> None:
    # TPPC with no limit: a 1000 N·m step is a singularity; the trial reports it as broken, with its reason
    b = fragility.Brancher("tppc", overrides=fragility.NO_LIMIT)
    ok, rec, why = b.trial("step", 0.05, 1000.0)
    assert not ok and rec == float("inf") and why in ("singularity", "divergence")
    ok, rec, why = b.trial("step", 0.05, 10.0)
    assert ok and why == ""
