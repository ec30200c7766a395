"""The fleet-250 preset: paper-case1 retuned for 250 Hz holds the envelope where paper-case1 at 250 Hz does not."""

from __future__ import annotations

from importlib import resources
from typing import Any

import pytest

from rt_ctrl.config import Config, load_config
from rt_ctrl.sim import build, simulate
from telemetry.checks import check_run

# 4 s: paper-case1 at 250 Hz leaves the envelope at t = 1.58 s and stays out; t_f = 2 s, so tracking is checked too
RUN_TIMING = ["plant.apply_phase=0.7"]  # the real-time run's latch (rt.apply_phase)
DURATION = 4.0


def fleet_250(overrides: list[str]) -> Config:
    path = resources.files("rt_ctrl").joinpath("presets/fleet-250.toml")
    with resources.as_file(path) as p:
        return load_config(str(p), overrides, duration=DURATION)


def checked(cfg: Config) -> dict[str, Any]:
    res = simulate(build(cfg))
    assert res.rows is not None
    return check_run(res.rows, res.events, cfg.to_toml())


def test_fleet_250_scales_the_1khz_law() -> None:
    """The gain cap is 1/4 of paper-case1's; ω_Tf × 4 and k × 4 keep γ = K_max((1 − m)ω_Tf)²/k (the knee)."""
    fast, slow = load_config("paper-case1").controller, fleet_250([]).controller
    assert fleet_250([]).rate_hz == 250.0
    for j in range(2):
        assert slow.gain_max[j] == pytest.approx(fast.gain_max[j] / 4.0)
        assert slow.omega_tf[j] == pytest.approx(4.0 * fast.omega_tf[j])

        def gamma(c: Any, j: int = j) -> float:
            return c.gain_max[j] * ((1.0 - c.margin) * c.omega_tf[j]) ** 2 / c.k[j]

        assert gamma(slow) == pytest.approx(gamma(fast))


@pytest.mark.parametrize("extra", [[], ["plant.delay_periods=1"]], ids=["latch", "latch+1period"])
def test_fleet_250_holds_the_envelope(extra: list[str]) -> None:
    rep = checked(fleet_250(RUN_TIMING + extra))
    env = rep["envelope"]
    assert rep["verdict"] == "held", rep["problems"]
    assert env["held"] and env["control_violations"] == 0
    assert max(env["max_ratio_s"]) < 0.95
    assert rep["tracking"]["within_bound"] == [True, True]


def test_paper_case1_at_250hz_does_not() -> None:
    cfg = load_config("paper-case1", [*RUN_TIMING, "run.rate_hz=250"], duration=DURATION)
    env = checked(cfg)["envelope"]
    assert env["held"] is False and env["control_violations"] >= 1
    assert max(env["max_ratio_s"]) > 1.5
