"""The baselines `pd` and `ctc`, the reference acceleration q̈_d, the divergence watchdog of the safety
layer (ratio, saturation, non-finite state) and the presets' torque limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant_emulator.models import mass_matrix, paper_2dof, paper_2dof_terms
from rt_ctrl.config import PRESET_HELP, load_config
from rt_ctrl.launch import lockstep_over_bus
from rt_ctrl.law import Controller, Param, make_controller
from rt_ctrl.reference import Reference, paper_circle, reference_accel, reference_kernel, sine
from rt_ctrl.safety import EV_DIVERGENCE, EV_FAULT, EV_SINGULAR
from rt_ctrl.sim import EventTracker, build, simulate

K, LAM, W0, WTF, TF, TAU, TS, GMAX = 2.0, 20.0, 1.0, 0.03, 2.0, 0.2, 2.0, 5000.0
T_POST = 5.0  # after t_f: ω = ω_Tf
NO_LIMITS = ["plant.torque_limit=[]", "safety.torque_limit=[]"]


def ctrl_of(kind: str, **kw) -> Controller:
    args = dict(k=K, lam=LAM, omega0=W0, omega_tf=WTF, t_f=TF, tau=TAU, t_s=TS, gain_max=GMAX)
    args.update(kw)
    return Controller(kind, 2, **args)


def step(c: Controller, t: float, q, dq=(0.0, 0.0), q_ref=(0.0, 0.0), dq_ref=(0.0, 0.0),
         out: np.ndarray | None = None) -> np.ndarray:
    out = np.zeros(2) if out is None else out
    c.step(t, np.array(q, float), np.array(dq, float), np.array(q_ref, float), np.array(dq_ref, float), out)
    return out


def step_s(c: Controller, t: float, s: tuple[float, float], out: np.ndarray | None = None) -> np.ndarray:
    """e = s/Λ, ė = 0: the sliding variable is s."""
    return step(c, t, (s[0] / LAM, s[1] / LAM), out=out)


# -- q̈_d -------------------------------------------------------------------------------


@pytest.mark.parametrize("ref", [paper_circle(2), sine([0.1, -0.2], [0.3, 0.05], [0.5, 2.0], [0.3, 1.1]),
                                 Reference([0.2, 0.1], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0])])
def test_reference_acceleration_is_the_derivative_of_the_velocity(ref: Reference) -> None:
    h = 1e-5
    dq = np.zeros(2)
    q = np.zeros(2)
    for t in (0.0, 0.37, 1.0, 4.2, 11.9):
        reference_kernel(t + h, ref.R, q, dq)
        up = dq.copy()
        reference_kernel(t - h, ref.R, q, dq)
        fd = (up - dq) / (2 * h)
        np.testing.assert_allclose(ref.accel(t), fd, rtol=1e-7, atol=1e-9)


def test_reference_position_and_velocity_unchanged() -> None:
    ref = paper_circle(2)
    for t in (0.0, 0.5, 3.0):
        q_d, dq_d = ref.at(t)
        assert list(q_d) == [0.8 * math.sin(t + math.pi / 2), 0.8 * math.sin(t)]
        assert list(dq_d) == [0.8 * math.cos(t + math.pi / 2), 0.8 * math.cos(t)]
        ddq = np.zeros(2)
        reference_accel(t, ref.R, ddq)
        assert list(ddq) == [-0.8 * math.sin(t + math.pi / 2), -0.8 * math.sin(t)]


# -- pd ------------------------------------------------------------------------------------


def test_pd_is_minus_k_s_exactly() -> None:
    kp = [300.0, 700.0]
    c = ctrl_of("pd", pd_gain=kp, divergence_ratio=0.0)  # random states far outside the envelope
    rng = np.random.default_rng(3)
    for i in range(200):
        t = i * 0.05
        q, dq, qr, dqr = rng.normal(scale=0.5, size=(4, 2))
        out = step(c, t, q, dq, qr, dqr)
        s = (dq - dqr) + LAM * (q - qr)
        assert list(c.s) == list(s)
        assert list(out) == [-kp[0] * c.s[0], -kp[1] * c.s[1]]
        assert list(c.psi) == [1.0, 1.0] and list(c.xi) == list(c.s / c.omega)
        assert np.isfinite(c.eps).all() and not c.singular.any() and not c.shifting.any()
    assert not c.fault


def test_pd_telemetry_internals_far_outside_the_envelope() -> None:
    c = ctrl_of("pd", divergence_ticks=1000)
    out = step_s(c, T_POST, (0.3, -0.09))  # |s|/ω = 10, 3: no barrier, no singularity
    assert out[0] == -GMAX * c.s[0] and out[1] == -GMAX * c.s[1]
    assert c.xi[0] == pytest.approx(10.0) and c.xi[1] == pytest.approx(-3.0)
    assert np.isfinite(c.eps).all() and abs(c.eps[0]) > 13.0  # ε of the clipped ξ
    assert not c.singular.any() and not c.fault and not c.flags & EV_SINGULAR


def test_pd_gain_auto_is_the_resolved_gain_max() -> None:
    cfg = load_config("paper-case1", controller="pd")
    from rt_ctrl.gains import stable_gain_limit

    # gain_max auto: gain_margin 0.7 × a_max(D = rt.apply_phase 0.7 + 1) / (alpha · dt)
    assert cfg.controller.pd_gain == cfg.controller.gain_max == [0.7 * stable_gain_limit(1.7) * 1000.0 / 0.197] * 2
    cfg = load_config("paper-case1", ["run.rate_hz=500", "controller.pd_gain=[100, 200]"], controller="pd")
    assert cfg.controller.pd_gain == [100.0, 200.0]
    assert cfg.controller.ctc_bandwidth == [50.0, 50.0]  # auto: 0.1 · rate_hz
    assert "pd_gain = [100.0, 200.0]" in cfg.to_toml()


# -- ctc ------------------------------------------------------------------------------------


def test_ctc_is_the_nominal_inverse_dynamics() -> None:
    model = paper_2dof([0.5, 1.5], [1.0, 0.8], [5.0, 5.0], 9.8, [0.5, 0.5])
    ref = paper_circle(2)
    c = ctrl_of("ctc", ctc_bandwidth=[80.0, 120.0], reference=ref.R, model=model.params)
    q, dq = np.array([0.3, -0.4]), np.array([0.2, 0.7])
    t = 0.8
    q_d, dq_d = ref.at(t)
    out = step(c, t, q, dq, q_d, dq_d)
    e, de = q - q_d, dq - dq_d
    s = de + LAM * e
    v = ref.accel(t) - LAM * de - np.array([80.0, 120.0]) * s
    M, h = np.zeros((2, 2)), np.zeros(2)
    paper_2dof_terms(model.params, q, dq, M, h)
    np.testing.assert_allclose(M, mass_matrix(model, q))
    np.testing.assert_allclose(out, M @ v + h, rtol=1e-13)
    assert list(c.psi) == [1.0, 1.0] and not c.singular.any()
    np.testing.assert_allclose(c.xi, s / c.omega, rtol=1e-15)
    with pytest.raises(ValueError, match="2 joints"):
        Controller("ctc", 3, k=K, lam=LAM, omega0=W0, omega_tf=WTF, t_f=TF, tau=TAU, t_s=TS)


@pytest.mark.parametrize("kc", [50.0, 100.0])
def test_ctc_exact_model_decays_at_the_designed_rate(kc: float) -> None:
    """Exact model, no disturbance (the friction is in the model): ṡ = −K_c s. The torque is held
    over each period, so one tick multiplies s by 1 − K_c·dt (= e^{−K_c dt} to first order)."""
    cfg = load_config("paper-case1", ["disturbance.base=none", *NO_LIMITS, f"controller.ctc_bandwidth={kc}",
                                      "run.duration=0.3"], controller="ctc")
    res = simulate(build(cfg))
    s = res.rows["s"]
    dt = 1e-3
    k = int(round(3.0 / (kc * dt)))  # three time constants
    ratio = s[1:k + 1] / s[:k]
    np.testing.assert_allclose(ratio, 1.0 - kc * dt, atol=0.05 * kc * dt)  # within 5 % of the decrement
    np.testing.assert_allclose(s[k] / s[0], math.exp(-3.0), rtol=0.2)
    assert np.abs(s[-1]).max() < 1e-3 and not res.fault and not res.events


def test_make_controller_takes_the_plant_model_and_reference() -> None:
    cfg = load_config("paper-case1", ["plant.m=[0.7, 1.2]", "reference.radius=0.5"], controller="ctc")
    cfg.controller.omega0 = [20.0, 20.0]
    c = make_controller(cfg.controller, 2, cfg.safety)
    np.testing.assert_array_equal(c.model, paper_2dof([0.7, 1.2], [1.0, 0.8], [5.0, 5.0], 9.8, [0.5, 0.5]).params)
    np.testing.assert_array_equal(c.R, paper_circle(2, 0.5).R)
    assert list(c.P[Param.CTC_BANDWIDTH]) == [100.0, 100.0]  # auto at 1 kHz


# -- the divergence watchdog -------------------------------------------------------------------


@pytest.mark.parametrize("joint", [0, 1])
def test_ratio_fires_on_the_nth_consecutive_tick(joint: int) -> None:
    n = 7
    c = ctrl_of("pd", divergence_ratio=10.0, divergence_ticks=n, safe_torque=[1.5, -2.5])
    tracker = EventTracker(c)
    bad = [0.001, 0.001]
    bad[joint] = 11.0 * WTF  # |s|/ω = 11 > 10
    out = step_s(c, T_POST, (0.001, 0.001))
    # n - 1 ticks beyond the ratio, then one inside: the count starts again
    for k in range(1, n):
        step_s(c, T_POST + k * 1e-3, tuple(bad), out=out)
        assert not c.fault and not c.flags
    step_s(c, T_POST + n * 1e-3, (0.001, 0.001), out=out)
    assert not c.fault
    assert c.divergence_info() == {}
    for k in range(1, n + 1):
        t = T_POST + (n + k) * 1e-3
        out = step_s(c, t, tuple(bad), out=out)
        if k < n:
            assert not c.fault and not c.flags & EV_DIVERGENCE, k
            assert out[joint] == -GMAX * c.s[joint]
    assert c.flags & EV_DIVERGENCE and c.flags & EV_FAULT and c.fault
    assert list(out) == [1.5, -2.5]  # the safe torque on the firing tick already
    assert c.divergence == "ratio" and c.divergence_joint == joint
    info = c.divergence_info()
    assert info == {"reason": "ratio", "joint": joint, "value": pytest.approx(11.0), "limit": 10.0, "ticks": n,
                    "duration_ms": 7.0}
    assert isinstance(info["joint"], int) and isinstance(info["ticks"], int) and isinstance(info["value"], float)
    evs = tracker.events(t, 2 * n + 1, c.flags)
    assert [e.kind for e in evs] == ["divergence", "fault"]
    assert evs[0].joint == joint
    assert evs[0].detail == "reason=ratio |s|/omega=11 > 10 for 7 ms (7 ticks)"
    assert evs[1].detail.startswith("divergence:")
    # latched: safe torque from now on, and the watchdog stays quiet
    for k in range(3):
        out = step_s(c, t + (k + 1) * 1e-3, (0.001, 0.001), out=out)
        assert list(out) == [1.5, -2.5] and not c.flags
    c.reset()
    assert c.divergence_info() == {} and c.divergence == "" and c.divergence_joint == -1


def test_saturation_fires_after_its_ticks_only_with_a_limit() -> None:
    n = 12
    c = ctrl_of("pd", torque_limit=[10.0, 10.0], saturation_ticks=n, divergence_ticks=1000)
    tracker = EventTracker(c)
    out = np.zeros(2)
    for k in range(1, n + 1):
        out = step_s(c, 0.0, (0.0, 0.5), out=out)  # ω = 1: inside the envelope, but |K s| = 2500 N·m
        if k < n:
            assert list(out) == [0.0, -10.0] and not c.fault, k
    assert c.flags & EV_DIVERGENCE and c.fault and list(out) == [0.0, 0.0]
    ev = tracker.events(0.0, n, c.flags)[0]
    assert ev.kind == "divergence" and ev.joint == 1
    assert ev.detail == "reason=saturation tau_raw=-2500 beyond the limit 10 N·m for 12 ms (12 ticks)"
    assert c.divergence_info() == {"reason": "saturation", "joint": 1, "value": pytest.approx(-2500.0), "limit": 10.0,
                                   "ticks": n, "duration_ms": 12.0}
    # no limit: the same torque never counts as saturated
    c2 = ctrl_of("pd", saturation_ticks=n, divergence_ticks=1000)
    for _ in range(3 * n):
        step_s(c2, 0.0, (0.0, 0.5))
    assert not c2.fault
    # saturation_ticks = 0: that criterion is off
    c3 = ctrl_of("pd", torque_limit=[10.0, 10.0], saturation_ticks=0, divergence_ticks=1000)
    for _ in range(3 * n):
        step_s(c3, 0.0, (0.0, 0.5))
    assert not c3.fault


@pytest.mark.parametrize("kind", ["pd", "ctc", "tppc", "nfppc-ed"])
@pytest.mark.parametrize("where,joint,value", [("q", 0, math.nan), ("dq", 1, math.inf), ("dq", 0, -math.inf)])
def test_nonfinite_state_fires_at_once_even_without_latch(kind: str, where: str, joint: int, value: float) -> None:
    c = ctrl_of(kind, latch=False, safe_torque=0.5)
    tracker = EventTracker(c)
    step(c, 1.0, (0.01, 0.01))
    assert not c.fault
    args = {"q": [0.01, 0.01], "dq": [0.0, 0.0]}
    args[where][joint] = value
    out = step(c, 1.001, args["q"], args["dq"])
    assert c.flags & EV_DIVERGENCE and c.fault and list(out) == [0.5, 0.5]
    assert c.divergence == "nonfinite" and c.divergence_joint == joint
    info = c.divergence_info()
    assert (info["reason"], info["joint"], info["ticks"], info["duration_ms"]) == ("nonfinite", joint, 1, 1.0)
    assert math.isnan(info["limit"]) and (math.isnan(info["value"]) if math.isnan(value) else info["value"] == value)
    ev = [e for e in tracker.events(1.001, 1, c.flags) if e.kind == "divergence"][0]
    assert ev.detail.startswith("reason=nonfinite") and f"joint {joint}" in ev.detail
    out = step(c, 1.002, (0.01, 0.01), out=out)
    assert list(out) == [0.5, 0.5]  # latched (the divergence watchdog latches whatever safety.latch says)


def test_watchdog_keys_become_ticks_of_the_rate() -> None:
    cfg = load_config("paper-case1")
    sc = cfg.safety
    assert (sc.divergence_ratio, sc.divergence_ticks, sc.saturation_ticks) == (10.0, 50, 500)
    sc = load_config("paper-case1", ["run.rate_hz=500", "safety.divergence_ms=30", "safety.saturation_ms=0"]).safety
    assert (sc.divergence_ticks, sc.saturation_ticks, sc.period_ms) == (15, 0, 2.0)
    c = make_controller(load_config("paper-case1", ["controller.omega0=20.0", "safety.divergence_ms=7"]).controller,
                        2, load_config("paper-case1", ["safety.divergence_ms=7"]).safety)
    assert c.divergence_ticks == 7 and c.saturation_ticks == 500 and c.divergence_ratio == 10.0


# -- presets: torque limits on, results unchanged ------------------------------------------------


@pytest.mark.parametrize("preset", sorted(PRESET_HELP))
def test_every_preset_sets_the_torque_limits(preset: str) -> None:
    cfg = load_config(preset)
    # the paper cases: 1000 N·m; the URDF robots: their URDF's effort limits (the Panda's 87 and 12 N·m)
    want = {"panda": [87.0] * 4 + [12.0] * 3, "ur5": [150.0] * 3 + [28.0] * 3}.get(preset, [1000.0, 1000.0])
    assert cfg.joints("plant", "torque_limit") == want
    assert cfg.safety.torque_limit == want


@pytest.mark.parametrize("preset", ["paper-case1", "paper-case2"])
@pytest.mark.parametrize("kind", ["tppc", "nfppc-ed"])
def test_the_limits_leave_the_paper_runs_unchanged(preset: str, kind: str) -> None:
    a = simulate(build(load_config(preset, controller=kind)))
    b = simulate(build(load_config(preset, NO_LIMITS, controller=kind)))
    for f in ("q", "dq", "s", "xi", "tau"):
        assert np.array_equal(a.rows[f], b.rows[f], equal_nan=True), f
    assert [(e.tick, e.kind) for e in a.events] == [(e.tick, e.kind) for e in b.events]
    assert not any(e.kind == "divergence" for e in a.events)
    assert np.nanmax(np.abs(a.rows["tau"])) < 1000.0


# -- the watchdog doing its job -------------------------------------------------------------------


def _first_run(flag: np.ndarray, n: int) -> int:
    """The tick on which `flag` has held for n consecutive ticks for the first time (-1: never)."""
    count = 0
    for i, f in enumerate(flag):
        count = count + 1 if f else 0
        if count == n:
            return i
    return -1


def test_unstable_pd_is_caught_by_the_ratio_criterion() -> None:
    """K·dt·α = 11000 · 1e-3 · 0.197 ≈ 2.2 > 2: the sampled s-loop is unstable; unwatched it runs away."""
    sets = [*NO_LIMITS, "controller.pd_gain=11000", "run.duration=1.0"]
    off = simulate(build(load_config("paper-case1", [*sets, "safety.divergence_ratio=0"], controller="pd")))
    ratio_off = np.abs(off.rows["s"]) / off.rows["omega"]
    assert not off.fault and ratio_off[-200:].min() > 100.0  # far outside, for good
    assert (np.abs(off.rows["tau"][-200:]) > 1000.0).all()
    res = simulate(build(load_config("paper-case1", sets, controller="pd")))
    div = [e for e in res.events if e.kind == "divergence"]
    assert len(div) == 1 and res.fault
    tick = div[0].tick
    assert tick == _first_run((ratio_off > 10.0).any(axis=1), 50)  # the 50th tick beyond 10·ω, not before
    assert div[0].detail.startswith("reason=ratio |s|/omega=") and div[0].detail.endswith("> 10 for 50 ms "
                                                                                                 "(50 ticks)")
    assert [e.kind for e in res.events if e.tick == tick] == ["divergence", "fault"]
    assert np.array_equal(res.rows["tau"][:tick], off.rows["tau"][:tick])
    assert (res.rows["tau"][tick:] == 0.0).all() and np.isfinite(res.rows["q"]).all()


def test_a_pd_that_blows_up_within_ms_is_caught_on_the_first_nonfinite_state() -> None:
    sets = [*NO_LIMITS, "controller.pd_gain=14000", "run.duration=0.2"]
    off = simulate(build(load_config("paper-case1", [*sets, "safety.divergence_ratio=0"], controller="pd")))
    bad = int(np.argmax(~np.isfinite(off.rows["q"]).all(axis=1)))
    assert 0 < bad < 50  # faster than the ratio criterion's 50 ms
    res = simulate(build(load_config("paper-case1", sets, controller="pd")))
    div = [e for e in res.events if e.kind == "divergence"]
    assert len(div) == 1 and div[0].tick == bad and div[0].detail.startswith("reason=nonfinite")
    assert np.isfinite(res.rows["tau"]).all() and (res.rows["tau"][bad:] == 0.0).all()


def test_saturated_pd_is_caught_by_the_saturation_criterion_with_the_presets_limits() -> None:
    res = simulate(build(load_config("paper-case1", ["controller.pd_gain=100000", "run.duration=1.5"],
                                     controller="pd")))
    div = [e for e in res.events if e.kind == "divergence"]
    assert len(div) == 1 and res.fault and np.isfinite(res.rows["q"]).all()
    assert div[0].detail.startswith("reason=saturation") and "for 500 ms (500 ticks)" in div[0].detail
    sat = np.abs(res.rows["s"] * 100000.0) > 1000.0  # the law's torque beyond the limit
    assert div[0].tick == _first_run(sat[:, div[0].joint], 500)


def test_the_node_lockstep_path_emits_the_divergence_event() -> None:
    """The controller node (rt_ctrl.node) logs the same events through the same EventTracker."""
    sets = [*NO_LIMITS, "controller.pd_gain=11000", "safety.max_abs_tau=1e12"]
    ref = simulate(build(load_config("paper-case1", sets, controller="pd", duration=0.2)))
    br = lockstep_over_bus(load_config("paper-case1", sets, controller="pd", duration=0.2), "inproc", None)
    kinds = ("divergence", "fault")
    want = [(e.tick, e.kind, e.joint, e.detail) for e in ref.events if e.kind in kinds]
    got = [(e.tick, e.kind, e.joint, e.detail) for e in br.report.events if e.kind in kinds]
    assert want and got == want
