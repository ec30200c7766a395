"""The control law: ε(ξ) (21)/(22), u = -k ψ L ε (25)/(26)/(28) for TPPC and the literal NF-PPC,
the NF-PPC-ED knee, the safety layer (singularity, fault latch, torque limit) and the
allocation-free step."""

from __future__ import annotations

import gc
import math
import tracemalloc

import numpy as np
import pytest

from rt_ctrl.config import load_config
from rt_ctrl.envelope import omega
from rt_ctrl.law import (
    KINDS,
    Controller,
    barrier_dg,
    barrier_g,
    canonical_kind,
    eps_of_xi,
    knee,
    make_controller,
)
from rt_ctrl.safety import EV_FAULT, EV_LIMITED, EV_SINGULAR, EV_SINGULAR_END
from rt_ctrl.shift import psi

K, LAM, W0, WTF, TF, TAU, TS, GMAX = 2.0, 20.0, 1.0, 0.03, 2.0, 0.2, 2.0, 5000.0
PPC_KINDS = ["nfppc", "nfppc-ed", "tppc"]  # the prescribed performance laws (pd, ctc: tests/test_baselines.py)
Z2 = np.zeros(2)


def ctrl_of(kind: str, **kw) -> Controller:
    args = dict(k=K, lam=LAM, omega0=W0, omega_tf=WTF, t_f=TF, tau=TAU, t_s=TS, gain_max=GMAX)
    args.update(kw)
    return Controller(kind, 2, **args)


def step(
    c: Controller, t: float, q, dq=(0.0, 0.0), q_ref=(0.0, 0.0), dq_ref=(0.0, 0.0), out: np.ndarray | None = None
) -> np.ndarray:
    out = np.zeros(2) if out is None else out
    c.step(t, np.array(q, float), np.array(dq, float), np.array(q_ref, float), np.array(dq_ref, float), out)
    return out


def step_s(c: Controller, t: float, s: tuple[float, float], out: np.ndarray | None = None) -> np.ndarray:
    """Step with e = s/Λ, ė = 0, so the sliding variable is exactly-ish s."""
    return step(c, t, (s[0] / LAM, s[1] / LAM), out=out)


def omega_hand(t: float, w0: float = W0) -> float:
    return WTF if t >= TF else (w0 - WTF) * math.exp(-TF * t / (TF - t)) + WTF


def u_hand(k: float, p: float, s: float, w: float) -> float:
    """Eqs. (19), (12), (22), (25), (26), (28) by hand, one joint."""
    theta = p * s
    xi = theta / w
    eps = 0.5 * math.log((xi + 1.0) / (1.0 - xi))
    l_i = 1.0 / ((1.0 - xi * xi) * w)
    return -k * p * l_i * eps


# -- ε(ξ) ---------------------------------------------------------------------------


def test_eps_is_inverse_of_tanh() -> None:
    for e in np.linspace(-6.0, 6.0, 241):
        assert eps_of_xi(math.tanh(float(e))) == pytest.approx(float(e), rel=1e-12, abs=1e-14)
    for x in np.linspace(-0.999, 0.999, 199):
        x = float(x)
        assert math.tanh(eps_of_xi(x)) == pytest.approx(x, rel=1e-15, abs=1e-16)
        assert eps_of_xi(x) == pytest.approx(0.5 * math.log((x + 1.0) / (1.0 - x)), rel=1e-12, abs=1e-15)
    assert eps_of_xi(0.0) == 0.0


@pytest.mark.parametrize("gap", [1e-3, 1e-6, 1e-9, 1e-12, 1e-15, 2.0**-53])
def test_eps_near_plus_minus_one(gap: float) -> None:
    for x in (1.0 - gap, -(1.0 - gap)):
        e = eps_of_xi(x)
        assert math.isfinite(e)
        assert math.copysign(1.0, e) == math.copysign(1.0, x)
        # accurate against the log1p form (well conditioned in the same input x)
        ref = 0.5 * (math.log1p(x) - math.log1p(-x))
        assert e == pytest.approx(ref, rel=1e-14)
        # R(ε) = tanh ε gives ξ back to the last bit or so
        assert abs(math.tanh(e) - x) <= 2 * math.ulp(x)
        assert eps_of_xi(-x) == -e


def test_eps_diverges_at_one() -> None:
    assert eps_of_xi(1.0) == math.inf
    assert eps_of_xi(-1.0) == -math.inf
    assert eps_of_xi(np.nextafter(1.0, 0.0)) == pytest.approx(18.714973875118524, rel=1e-14)


def test_barrier_dg_is_derivative_of_barrier_g() -> None:
    h = 1e-7
    for x in np.linspace(-0.95, 0.95, 77):
        x = float(x)
        num = (barrier_g(x + h) - barrier_g(x - h)) / (2 * h)
        assert barrier_dg(x) == pytest.approx(num, rel=1e-6)
    assert barrier_dg(0.0) == 1.0
    assert barrier_g(0.3) == pytest.approx(math.atanh(0.3) / (1 - 0.09), rel=1e-15)


@pytest.mark.parametrize("gamma", [1.0 + 1e-9, 1.5, 2.25, 10.0, 1e3, 1e6, 1e12])
def test_knee_solves_dg_equals_gamma(gamma: float) -> None:
    for guess in (1e-12, 0.3, 0.5, 0.999, 0.9999999):
        r = knee(gamma, guess)
        assert 0.0 < r < 1.0
        assert barrier_dg(r) == pytest.approx(gamma, rel=1e-9)


@pytest.mark.parametrize("gamma", [1.5, 2.25, 1e3])
def test_knee_accepts_guess_zero(gamma: float) -> None:
    """knee() clamps its guess into [0, 1): a guess of 0 (what the controller stores as ρ when
    γ <= 1) must work too. At r = 0 the Newton derivative is 0."""
    r = knee(gamma, 0.0)
    assert barrier_dg(r) == pytest.approx(gamma, rel=1e-9)


def test_knee_below_one_is_zero_and_monotone() -> None:
    assert knee(1.0, 0.5) == 0.0
    assert knee(0.3, 0.5) == 0.0
    rs = [knee(g, 0.5) for g in (1.1, 2.0, 5.0, 50.0, 5e3)]
    assert all(a < b for a, b in zip(rs, rs[1:]))


# -- the law, by hand ------------------------------------------------------------------


def test_sliding_variable_and_units() -> None:
    c = ctrl_of("tppc")
    step(c, 0.3, q=(0.11, -0.2), dq=(0.5, 0.1), q_ref=(0.1, -0.25), dq_ref=(0.45, 0.3))
    e = np.array([0.11 - 0.1, -0.2 + 0.25])
    de = np.array([0.5 - 0.45, 0.1 - 0.3])
    np.testing.assert_allclose(c.e, e, rtol=1e-14)
    np.testing.assert_allclose(c.de, de, rtol=1e-14)
    np.testing.assert_allclose(c.s, de + LAM * e, rtol=1e-13)  # (16)
    np.testing.assert_allclose(c.omega, omega_hand(0.3), rtol=1e-14)


@pytest.mark.parametrize("t", [0.0, 0.25, 1.0, 2.0, 7.5])
def test_tppc_matches_hand_computation(t: float) -> None:
    c = ctrl_of("tppc")
    q, dq, q_ref, dq_ref = (0.0105, -0.3), (0.021, 0.025), (0.01, -0.3004), (0.02, 0.03)
    out = step(c, t, q, dq, q_ref, dq_ref)
    w = omega_hand(t)
    for i in range(2):
        s = (dq[i] - dq_ref[i]) + LAM * (q[i] - q_ref[i])
        assert c.s[i] == pytest.approx(s, rel=1e-12)
        assert c.omega[i] == pytest.approx(w, rel=1e-14)
        assert c.psi[i] == 1.0
        assert c.xi[i] == pytest.approx(s / w, rel=1e-12)
        assert c.eps[i] == pytest.approx(0.5 * math.log((1 + s / w) / (1 - s / w)), rel=1e-11)
        assert out[i] == pytest.approx(u_hand(K, 1.0, s, w), rel=1e-11)
        assert c.tau_raw[i] == out[i]
    assert not c.fault and c.flags == 0


def test_nfppc_inside_window_matches_hand_computation() -> None:
    c = ctrl_of("nfppc")
    t1 = 3.0
    # open a window on joint 0: ω - |s| <= τω at ω = 0.03 needs |s| >= 0.024
    step_s(c, t1, (0.026, 0.001))
    assert c.shifting[0] == 1.0 and c.shifting[1] == 0.0
    for frac, s in ((0.1, 0.02), (0.25, -0.025), (0.4, 0.029), (0.8, -0.01)):
        t = t1 + frac * TS
        out = step(c, t, q=(s / LAM, 0.001 / LAM))
        p = 0.5 * math.cos(2 * math.pi * (t1 + TS - t) / TS) + 0.5  # (7)
        assert c.psi[0] == pytest.approx(p, rel=1e-12, abs=1e-15)
        assert c.xi[0] == pytest.approx(p * s / WTF, rel=1e-10)
        assert out[0] == pytest.approx(u_hand(K, p, c.s[0], WTF), rel=1e-10)
        assert out[1] == pytest.approx(u_hand(K, 1.0, c.s[1], WTF), rel=1e-10)
        assert psi(t, t1, TS)[0] == pytest.approx(p, abs=1e-15)


@pytest.mark.parametrize("kind", PPC_KINDS + ["pd"])
def test_torque_opposes_s(kind: str) -> None:
    for t in (0.0, 0.5, 3.0):
        w = omega(t, W0, WTF, TF)[0]
        lim = 3.0 if kind == "nfppc-ed" else 0.75  # nfppc-ed is defined beyond the envelope too
        for frac in np.linspace(-lim, lim, 25):
            c = ctrl_of(kind)
            s = float(frac) * w
            out = step_s(c, t, (s, -s))
            if s == 0.0:
                assert out[0] == 0.0 and out[1] == 0.0
            else:
                assert np.sign(out[0]) == -np.sign(c.s[0]) != 0.0
                assert np.sign(out[1]) == -np.sign(c.s[1]) != 0.0


@pytest.mark.parametrize("kind", PPC_KINDS)
def test_doubling_k_doubles_u(kind: str) -> None:
    # inside the envelope and, for nfppc-ed, inside its knee
    for t, s in ((0.1, 0.3), (3.0, 0.004), (3.0, -0.003)):
        a, b = ctrl_of(kind), ctrl_of(kind, k=2 * K)
        ua, ub = step_s(a, t, (s, 0.5 * s)), step_s(b, t, (s, 0.5 * s))
        w = a.omega[0]
        assert abs(s) / w < knee(GMAX * w * w / (2 * K), 0.5)  # inside both knees
        np.testing.assert_allclose(ub, 2.0 * ua, rtol=1e-12)
        assert np.all(np.abs(ua) > 0)


def test_torque_in_newton_metres_small_error() -> None:
    # near ξ = 0: u ≈ -k s/ω² (ε ≈ ξ, L ≈ 1/ω): N·m = gain * rad/s with gain k/ω²
    c = ctrl_of("tppc")
    s = 1e-6
    out = step_s(c, 5.0, (s, -s))
    assert out[0] == pytest.approx(-K * s / WTF**2, rel=1e-6)
    assert out[1] == pytest.approx(K * s / WTF**2, rel=1e-6)


# -- NF-PPC-ED ----------------------------------------------------------------------

T_POST = 5.0  # ω = ω_Tf, γ = gain_max ω²/k = 2.25, knee ρ ≈ 0.449


def rho_post() -> float:
    return knee(GMAX * WTF**2 / K, 0.5)


def test_nfppc_ed_equals_tppc_inside_knee() -> None:
    rho = rho_post()
    assert 0.3 < rho < 0.6
    for frac in np.linspace(-0.999, 0.999, 41):
        s = float(frac) * rho * WTF
        a, b = ctrl_of("tppc"), ctrl_of("nfppc-ed")
        ua, ub = step_s(a, T_POST, (s, -s)), step_s(b, T_POST, (s, -s))
        np.testing.assert_allclose(ub, ua, rtol=1e-12, atol=1e-12)
        assert list(b.psi) == [1.0, 1.0] and list(b.shifting) == [0.0, 0.0]
    # and at t = 0, where ω0 = 1 makes the knee close to 1
    for frac in (-0.9, -0.3, 0.2, 0.95):
        a, b = ctrl_of("tppc"), ctrl_of("nfppc-ed")
        np.testing.assert_allclose(step_s(b, 0.0, (frac, frac)), step_s(a, 0.0, (frac, frac)), rtol=1e-12)


def test_nfppc_ed_linear_beyond_knee_with_slope_gain_max() -> None:
    rho = rho_post()
    s_knee = rho * WTF
    ss = [s_knee * f for f in (1.01, 1.5, 3.0, 10.0, 1e3)]
    us, s_seen = [], []
    for s in ss:
        c = ctrl_of("nfppc-ed")
        out = step_s(c, T_POST, (s, -s))
        us.append(out[0])
        s_seen.append(c.s[0])
        assert out[1] == pytest.approx(-out[0], rel=1e-12)
        assert c.shifting[0] == 1.0
        assert c.xi[0] == pytest.approx(rho, rel=1e-12)  # the shifted ξ sits at the knee
        assert c.psi[0] == pytest.approx(s_knee / c.s[0], rel=1e-9)
        assert not c.singular.any() and not c.fault
    slopes = np.diff(us) / np.diff(s_seen)
    np.testing.assert_allclose(slopes, -GMAX, rtol=1e-6)  # N·m per rad/s
    # the linear branch is the tangent of the law at the knee
    u_knee = u_hand(K, 1.0, s_knee, WTF)
    for s, u in zip(s_seen, us):
        assert u == pytest.approx(u_knee - GMAX * (s - s_knee), rel=1e-9)


def test_nfppc_ed_continuous_and_c1_at_knee() -> None:
    rho = rho_post()
    s_knee = rho * WTF
    d = 1e-9 * s_knee
    lo = step_s(ctrl_of("nfppc-ed"), T_POST, (s_knee - d, 0.0))[0]
    hi = step_s(ctrl_of("nfppc-ed"), T_POST, (s_knee + d, 0.0))[0]
    assert abs(hi - lo) < 1e-5 * abs(lo)
    # the TPPC law's slope at the knee is -gain_max (the knee's definition: k g'(ρ)/ω² = gain_max)
    h = 1e-6 * s_knee
    slope = (u_hand(K, 1.0, s_knee + h, WTF) - u_hand(K, 1.0, s_knee - h, WTF)) / (2 * h)
    assert slope == pytest.approx(-GMAX, rel=1e-6)


def test_nfppc_ed_outside_envelope_is_not_singular() -> None:
    c = ctrl_of("nfppc-ed")
    for s in (WTF, 1.0001 * WTF, 5.0, -1e6):
        out = step_s(c, T_POST, (s, 0.0))
        assert np.isfinite(out).all()
        assert not c.singular.any() and not c.fault
        assert not c.flags & (EV_SINGULAR | EV_FAULT)
        assert abs(c.xi[0]) < 1.0


# -- singularity and the safety layer ------------------------------------------------------


@pytest.mark.parametrize("kind", ["tppc", "nfppc"])
@pytest.mark.parametrize("s_bad", [0.03, 0.031, -0.5, 1e300])
def test_singularity_zero_policy_latches(kind: str, s_bad: float) -> None:
    c = ctrl_of(kind)
    out = step_s(c, T_POST, (0.01, -0.01))
    assert not c.fault and np.all(out != 0.0)
    out = step_s(c, T_POST + 1e-3, (s_bad, -0.01), out=out)  # |ξ| >= 1 on joint 0
    assert np.isfinite(out).all()
    assert list(out) == [0.0, 0.0]
    assert c.flags & EV_SINGULAR and c.flags & EV_FAULT
    assert c.singular[0] == 1.0 and c.singular[1] == 0.0
    assert c.fault and c.singular_ticks == 1
    # latched: a good state later still gets the safe torque, no new fault bit
    out = step_s(c, T_POST + 2e-3, (0.01, -0.01), out=out)
    assert list(out) == [0.0, 0.0]
    assert c.flags & EV_SINGULAR_END and not c.flags & EV_FAULT
    assert c.fault and not c.singular.any()
    assert np.isfinite(c.tau_raw).all()  # the law itself is fine again
    c.reset()
    assert not c.fault
    out = step_s(c, T_POST + 3e-3, (0.01, -0.01), out=out)
    assert np.all(out != 0.0)


def test_xi_exactly_one_is_singular() -> None:
    c = ctrl_of("tppc")
    out = step(c, T_POST, q=(0.0, 0.0), dq=(WTF, 0.0))  # s = ω exactly
    assert c.xi[0] == 1.0
    assert c.singular[0] == 1.0 and c.fault and list(out) == [0.0, 0.0]


@pytest.mark.parametrize("kind", sorted(KINDS))
@pytest.mark.parametrize("where", ["q", "dq", "q_ref", "dq_ref"])
def test_nan_input_is_singular_never_nan_out(kind: str, where: str) -> None:
    c = ctrl_of(kind, safe_torque=[1.5, -2.5])
    args = {"q": [0.0, 0.0], "dq": [0.0, 0.0], "q_ref": [0.0, 0.0], "dq_ref": [0.0, 0.0]}
    args[where][1] = math.nan
    out = np.full(2, 7.0)
    step(c, 1.0, out=out, **args)
    assert list(out) == [1.5, -2.5]
    assert c.singular[1] == 1.0
    assert c.flags & EV_SINGULAR and c.flags & EV_FAULT and c.fault


@pytest.mark.parametrize("kind", ["tppc", "nfppc"])
def test_hold_policy_without_latch(kind: str) -> None:
    c = ctrl_of(kind, on_singular="hold", latch=False)
    out = step_s(c, T_POST, (0.01, -0.02))
    good = out.copy()
    assert np.all(good != 0.0)
    for k in range(3):
        step_s(c, T_POST + (k + 1) * 1e-3, (0.05, 0.0), out=out)  # joint 0 singular
        assert list(out) == list(good)  # previous command held
        assert not c.fault and not c.flags & EV_FAULT
        assert c.singular[0] == 1.0
    assert c.singular_ticks == 3
    t = T_POST + 0.01
    out = step_s(c, t, (0.002, 0.001), out=out)
    assert c.flags & EV_SINGULAR_END
    # nfppc: the window opened on the first singular tick (t1 = T_POST + 1 ms)
    p = psi(t, T_POST + 1e-3, TS)[0] if kind == "nfppc" else 1.0
    assert c.psi[0] == pytest.approx(p, abs=1e-15)
    assert out[0] == pytest.approx(u_hand(K, p, c.s[0], WTF), rel=1e-10)


def test_zero_policy_without_latch_recovers() -> None:
    c = ctrl_of("tppc", on_singular="zero", latch=False, safe_torque=0.25)
    out = step_s(c, T_POST, (0.05, 0.0))
    assert list(out) == [0.25, 0.25] and not c.fault
    out = step_s(c, T_POST + 1e-3, (0.002, 0.0), out=out)
    assert out[0] == pytest.approx(u_hand(K, 1.0, c.s[0], WTF), rel=1e-10)


def test_hold_with_latch_holds_on_the_fault_tick_then_safe() -> None:
    """safety.apply_safety's contract: the policy decides the singular tick; with the latch,
    every LATER tick writes the safe torque. So "hold" + latch holds once, then goes safe."""
    c = ctrl_of("tppc", on_singular="hold", latch=True, safe_torque=0.0)
    out = step_s(c, T_POST, (0.01, -0.02))
    good = out.copy()
    step_s(c, T_POST + 1e-3, (0.05, 0.0), out=out)
    assert c.fault and c.flags & EV_FAULT
    assert list(out) == list(good)
    step_s(c, T_POST + 2e-3, (0.01, -0.02), out=out)
    assert list(out) == [0.0, 0.0]


def test_torque_limit_clips_and_flags() -> None:
    c = ctrl_of("tppc", torque_limit=[10.0, 20.0])
    out = step_s(c, T_POST, (0.029, -0.029))  # near the boundary: a huge raw torque
    assert abs(c.tau_raw[0]) > 10.0 and abs(c.tau_raw[1]) > 20.0
    assert list(out) == [-10.0, 20.0]
    assert c.flags & EV_LIMITED and c.limited_ticks == 1
    out = step_s(c, T_POST + 1e-3, (1e-5, -1e-5), out=out)
    assert not c.flags & EV_LIMITED and c.limited_ticks == 1
    assert out[0] == c.tau_raw[0]
    # the safe torque goes through the limit too
    c2 = ctrl_of("tppc", torque_limit=[1.0, 1.0], safe_torque=[5.0, -5.0])
    out = step_s(c2, T_POST, (0.05, 0.0))
    assert list(out) == [1.0, -1.0] and c2.flags & EV_LIMITED and c2.flags & EV_FAULT


def test_kinds_and_make_controller() -> None:
    assert canonical_kind("recommended") == "nfppc-ed"
    for k in KINDS:
        assert canonical_kind(k) == k
    with pytest.raises(ValueError, match="unknown controller kind"):
        canonical_kind("ppc")
    cfg = load_config("paper-case1")
    with pytest.raises(ValueError, match="auto"):
        make_controller(cfg.controller, 2)  # omega0 = "auto" is not resolved yet
    cfg.controller.omega0 = [1.0, 2.0]
    c = make_controller(cfg.controller, 2, cfg.safety)
    assert c.kind == "nfppc-ed"
    step(c, 0.0, (0.0, 0.0))
    assert list(c.omega) == [1.0, 2.0]
    with pytest.raises(ValueError, match="on_singular"):
        ctrl_of("tppc", on_singular="explode")
    with pytest.raises(ValueError, match="needs 1 or 2 values"):
        ctrl_of("tppc", k=[1.0, 2.0, 3.0])


# -- allocation-free step ---------------------------------------------------------


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_step_allocates_nothing(kind: str) -> None:
    c = ctrl_of(kind, torque_limit=[50.0, 50.0])
    rng = np.random.default_rng(1)
    n = 10_000
    # inputs that visit every branch: inside, shifting / beyond the knee, clipping, singular
    qs = rng.normal(scale=0.02, size=(n, 2))
    qs[n // 2 :] *= 0.02
    ts = np.arange(n) * 1e-3
    q, dq = np.zeros(2), np.zeros(2)
    q_ref, dq_ref = np.zeros(2), np.zeros(2)
    out = np.zeros(2)
    t_list = ts.tolist()

    def loop(lo: int, hi: int) -> None:
        for i in range(lo, hi):
            q[0] = qs[i, 0]
            q[1] = qs[i, 1]
            c.step(t_list[i], q, dq, q_ref, dq_ref, out)

    loop(0, 200)  # warm-up (compiles / loads the numba cache)
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        loop(200, n)
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    # a fixed few hundred bytes is tracemalloc's own bookkeeping (the same for 10 steps);
    # one object per step would be >= 24 bytes x 9,800
    assert after - before < 1024, f"{after - before} bytes over {n - 200} steps"
    assert c.steps == n  # the kernel ran every step
