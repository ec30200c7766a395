"""The recommended law (NF-PPC-ED with a margin and a delay-derived gain cap) and its gain rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rt_ctrl.config import load_config
from rt_ctrl.gains import stable_gain_limit
from rt_ctrl.law import Controller
from rt_ctrl.sim import build, simulate
from telemetry import metrics


@pytest.mark.parametrize(("delay", "limit"), [(0.0, 2.0), (0.3, 1 / 0.3), (0.5, 2.0), (0.7, 1 / 0.7), (1.0, 1.0),
                                              (2.0, (math.sqrt(5) - 1) / 2)])
def test_stable_gain_limit_matches_the_closed_forms(delay: float, limit: float) -> None:
    assert stable_gain_limit(delay) == pytest.approx(limit, abs=1e-6)


@pytest.mark.parametrize("delay", [0.3, 0.7, 1.0, 1.7, 2.0, 2.5])
def test_the_delayed_loop_decays_below_the_limit_and_grows_above(delay: float) -> None:
    a_max = stable_gain_limit(delay)
    d = int(math.floor(delay))
    f = delay - d

    def final(a: float) -> float:
        s = [1.0] * (d + 2)  # s[k-d-1] ... s[k]
        for _ in range(4000):
            nxt = s[-1] - a * ((1 - f) * s[-1 - d] + f * s[-2 - d])
            s = s[1:] + [nxt]
        return abs(s[-1])

    assert final(0.97 * a_max) < 1e-6
    assert final(1.03 * a_max) > 1.0


def test_gain_max_auto_follows_the_rate_and_the_design_delay() -> None:
    c = load_config("paper-case1").controller
    assert c.gain_max[0] == pytest.approx(0.7 * stable_gain_limit(1.7) / (0.197 * 1e-3))
    assert c.gain_max[0] == pytest.approx(2612.3, abs=0.1)  # the figure the docs quote
    c2 = load_config("paper-case1", ["run.rate_hz=2000", "controller.design_delay=2.0",
                                     "controller.gain_margin=0.5"]).controller
    assert c2.gain_max[0] == pytest.approx(0.5 * stable_gain_limit(2.0) / (0.197 * 0.5e-3))
    c3 = load_config("paper-case1", ["rt.apply_phase=0.3"]).controller  # auto: the run's latch + 1
    assert c3.gain_max[0] == pytest.approx(0.7 * stable_gain_limit(1.3) / (0.197 * 1e-3))


def test_the_margin_is_the_barrier_on_the_inner_envelope() -> None:
    # NF-PPC-ED with margin m acts exactly as NF-PPC-ED without one on the envelope (1 - m)·ω,
    # while its telemetry keeps the prescribed ω
    m = 0.1
    common = dict(k=2.0, lam=20.0, t_f=2.0, tau=0.2, t_s=2.0, gain_max=2612.0)
    a = Controller("nfppc-ed", 2, omega0=[16.03, 14.43], omega_tf=0.03, margin=m, **common)
    b = Controller("nfppc-ed", 2, omega0=[16.03 * (1 - m), 14.43 * (1 - m)], omega_tf=0.03 * (1 - m), **common)
    rng = np.random.default_rng(3)
    ua, ub = np.zeros(2), np.zeros(2)
    for i in range(3000):
        t = i * 1e-3
        q, dq = rng.normal(0, 0.5, 2), rng.normal(0, 2.0, 2)
        q_ref, dq_ref = rng.normal(0, 0.5, 2), rng.normal(0, 2.0, 2)
        a.step(t, q, dq, q_ref, dq_ref, ua)
        b.step(t, q, dq, q_ref, dq_ref, ub)
        assert np.allclose(ua, ub, rtol=1e-9, atol=1e-9), (t, ua, ub)  # ω scaled inside vs outside: rounding
        assert np.allclose(a.omega * (1 - m), b.omega, rtol=1e-12)


@pytest.mark.parametrize(("phase", "delay"), [(0.0, 0), (0.7, 0), (0.7, 1), (0.0, 2)])
def test_recommended_keeps_case1_inside_with_the_loops_delay(phase: float, delay: int) -> None:
    cfg = load_config("paper-case1", [f"plant.apply_phase={phase}", f"plant.delay_periods={delay}"], duration=4.0)
    res = simulate(build(cfg))
    env = metrics.envelope(res.rows)
    assert max(env["max_ratio_s"]) <= 0.98, env["max_ratio_s"]
    assert not res.fault
    e = metrics.tracking(res.rows, 2.0)["max_abs_e_after_tf"]
    assert max(e) <= 0.03 / 20.0


def test_the_earlier_defaults_leave_case1_with_the_runs_latch() -> None:
    # what the margin and the lower cap fix: margin 0 and a cap of 1/(alpha dt) ride the edge
    cfg = load_config("paper-case1", ["plant.apply_phase=0.7", "controller.margin=0",
                                      f"controller.gain_max={1 / (0.197 * 1e-3)}"], duration=4.0)
    env = metrics.envelope(simulate(build(cfg)).rows)
    assert 1.0 < max(env["max_ratio_s"]) < 1.01
