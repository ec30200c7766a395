"""The performance function ω(t) (18), the shift function ψ(t) (7)/(10), and the literal
NF-PPC shift windows in the controller (trigger on s, docs/controllers.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rt_ctrl.envelope import omega, omega0_auto
from rt_ctrl.law import Controller
from rt_ctrl.safety import EV_SHIFT_END, EV_SHIFT_START, EV_SINGULAR
from rt_ctrl.shift import psi
from rt_ctrl.sim import EventTracker

W0, WTF, TF = 16.03, 0.03, 2.0


def w_of(t: float) -> float:
    return omega(t, W0, WTF, TF)[0]


def dw_of(t: float) -> float:
    return omega(t, W0, WTF, TF)[1]


def omega_by_hand(t: float) -> float:
    """Eq. (18) written out independently."""
    if t >= TF:
        return WTF
    return (W0 - WTF) * math.exp(-TF * t / (TF - t)) + WTF


# -- ω(t), eq. (18) ------------------------------------------------------------


def test_omega_at_zero_is_omega0() -> None:
    assert w_of(0.0) == W0
    # one-sided derivative at 0+ matches the returned ω̇(0) = -(ω0 - ω_Tf)
    h = 1e-7
    assert dw_of(0.0) == pytest.approx((w_of(h) - w_of(0.0)) / h, rel=1e-5)
    assert dw_of(0.0) == pytest.approx(-(W0 - WTF), rel=1e-12)


@pytest.mark.parametrize("t", [TF, TF + 1e-12, 2.5, 10.0, 1e6])
def test_omega_after_tf_is_omega_tf(t: float) -> None:
    w, dw = omega(t, W0, WTF, TF)
    assert w == WTF
    assert dw == 0.0


def test_omega_matches_eq18() -> None:
    for t in np.linspace(1e-4, TF - 1e-4, 501):
        assert w_of(float(t)) == pytest.approx(omega_by_hand(float(t)), rel=1e-13, abs=1e-300)


def test_omega_strictly_decreasing_on_open_interval() -> None:
    # In float64 ω reaches ω_Tf before T_f (exp underflows); strictness is checked where
    # ω - ω_Tf is resolvable, monotonicity everywhere.
    t = np.linspace(1e-6, TF - 1e-6, 20001)
    w = np.array([w_of(float(x)) for x in t])
    dw = np.array([dw_of(float(x)) for x in t])
    assert np.all(np.diff(w) <= 0.0)
    resolvable = (w - WTF) > 1e-9
    assert resolvable[: len(t) // 2].all()
    idx = np.flatnonzero(resolvable)
    assert np.all(np.diff(w[idx]) < 0.0)
    # ω̇ < 0 wherever exp(-T_f t/(T_f - t)) is still a normal float
    a = -TF * t / (TF - t)
    assert np.all(dw[a > -700.0] < 0.0)
    assert np.all(dw <= 0.0)
    assert np.all(w >= WTF) and np.all(w <= W0)


def test_omega_dot_matches_central_difference() -> None:
    # step scaled to the local time scale (T_f - t)²/T_f of the exponent; past t ~ 1.8 s
    # ω - ω_Tf is below 1e-13 and a difference quotient no longer resolves it
    for t in np.linspace(0.01, 1.8, 180):
        t = float(t)
        h = 1e-3 * (TF - t) ** 2 / TF
        num = (w_of(t + h) - w_of(t - h)) / (2 * h)
        assert dw_of(t) == pytest.approx(num, rel=2e-6), t


def test_omega_smooth_at_tf() -> None:
    # ω̇ -> 0 as t -> T_f from below, and ω -> ω_Tf: C¹ (indeed C^∞) at T_f
    prev = math.inf
    for delta in (0.5, 0.3, 0.2, 0.1, 0.05, 0.02, 0.01):
        d = abs(dw_of(TF - delta))
        assert d < prev
        prev = d
    assert abs(dw_of(TF - 0.1)) < 1e-12
    assert abs(dw_of(TF - 0.02)) < 1e-80
    assert w_of(TF - 0.05) - WTF < 1e-30
    assert dw_of(TF) == 0.0


def test_omega0_auto_rule() -> None:
    assert omega0_auto(-8.0, 0.03) == pytest.approx(16.03)
    assert omega0_auto(7.2, 0.03) == pytest.approx(14.43)
    assert omega0_auto(0.0, 0.03) == pytest.approx(0.03)
    # |ξ(0)| = |s(0)|/ω0 < 1/2
    for s0 in (-8.0, 7.2, 1e-3, 123.0):
        assert abs(s0) / omega0_auto(s0, 0.03) < 0.5


# -- ψ(t), eqs. (7), (10) --------------------------------------------------------

T1, TS = 3.0, 2.0
T2 = T1 + TS


def test_psi_is_one_at_and_outside_window() -> None:
    for t in (0.0, T1 - 1.0, T1, T2, T2 + 0.5, 100.0):
        p, dp = psi(t, T1, TS)
        assert p == 1.0
        assert dp == 0.0


def test_psi_matches_eq7_and_eq10() -> None:
    for t in np.linspace(T1 + 1e-3, T2 - 1e-3, 401):
        t = float(t)
        p, dp = psi(t, T1, TS)
        x = 2 * math.pi * (T2 - t) / (T2 - T1)
        assert p == pytest.approx(0.5 * math.cos(x) + 0.5, abs=1e-15)
        assert dp == pytest.approx(math.pi / (T2 - T1) * math.sin(x), abs=1e-14)


def test_psi_continuous_at_window_edges() -> None:
    for delta in (1e-3, 1e-5, 1e-7):
        for t in (T1 + delta, T2 - delta, T1 - delta, T2 + delta):
            assert abs(psi(t, T1, TS)[0] - 1.0) <= 0.5 * (2 * math.pi * delta / TS) ** 2 + 1e-15


def test_psi_reaches_zero_at_window_middle() -> None:
    """The printed (7) is 0 at t1 + T_s/2, although property (i) claims 0 < ψ < 1."""
    p, dp = psi(T1 + TS / 2, T1, TS)
    assert p == 0.0
    assert abs(dp) < 1e-15
    grid = np.linspace(T1 + 1e-6, T2 - 1e-6, 10001)
    vals = np.array([psi(float(t), T1, TS)[0] for t in grid])
    assert vals.min() < 1e-7  # property (i) "0 < ψ" fails in the limit
    assert np.all(vals >= 0.0) and np.all(vals < 1.0)


def test_psi_dot_matches_central_difference() -> None:
    h = 1e-6
    for t in np.linspace(T1 + 0.01, T2 - 0.01, 199):
        t = float(t)
        num = (psi(t + h, T1, TS)[0] - psi(t - h, T1, TS)[0]) / (2 * h)
        assert psi(t, T1, TS)[1] == pytest.approx(num, rel=1e-6, abs=1e-9)


def test_psi_dot_zero_at_t1_and_t2() -> None:
    assert psi(T1, T1, TS)[1] == 0.0
    assert psi(T2, T1, TS)[1] == 0.0
    # and the one-sided limits are 0 too (eqs. 8, 9): |ψ̇(t1 + δ)| ~ 2π²δ/T_s²
    for delta in (1e-4, 1e-6):
        assert abs(psi(T1 + delta, T1, TS)[1]) < 2 * math.pi**2 * delta / TS**2 * 1.01
        assert abs(psi(T2 - delta, T1, TS)[1]) < 2 * math.pi**2 * delta / TS**2 * 1.01
    # ψ falls in the first half, rises in the second
    assert psi(T1 + 0.25 * TS, T1, TS)[1] < 0.0
    assert psi(T1 + 0.75 * TS, T1, TS)[1] > 0.0


# -- shift windows in the literal NF-PPC controller -------------------------------

DT = 1.0 / 1024.0  # exact in binary
WIN = 0.5  # T_s, an exact multiple of DT (512 ticks)
W_END = 0.5  # ω after t_f
TAU = 0.2
T_START = 2.0  # past t_f: ω is the constant ω_Tf


def literal(kind: str = "nfppc") -> Controller:
    return Controller(kind, 2, k=2.0, lam=20.0, omega0=1.0, omega_tf=W_END, t_f=1.0, tau=TAU, t_s=WIN)


def drive(ctrl: Controller, t: float, s: tuple[float, float], via_velocity: bool = False) -> np.ndarray:
    """One step with q_ref = dq_ref = 0 and s_i as given (via e = s/Λ, or via ė = s)."""
    z = np.zeros(2)
    if via_velocity:
        q, dq = np.zeros(2), np.array(s, dtype=float)
    else:
        q, dq = np.array(s, dtype=float) / 20.0, np.zeros(2)
    out = np.zeros(2)
    ctrl.step(t, q, dq, z, z, out)
    return out


def test_window_opens_on_s_and_follows_psi() -> None:
    c = literal()
    # joint 0: |s| = 0.45 >= (1 - τ)ω = 0.4 -> opens; joint 1: |s| = 0.1 never opens
    drive(c, T_START, (0.45, 0.1))
    assert c.flags & EV_SHIFT_START
    assert list(c.shifting) == [1.0, 0.0]
    assert list(c.windows) == [1.0, 0.0]
    assert c.psi[0] == 1.0  # ψ(t1) = 1
    for k in range(1, 512):
        t = T_START + k * DT
        drive(c, t, (0.45, 0.1))
        assert not c.flags & EV_SHIFT_START, k
        assert not c.flags & EV_SHIFT_END, k
        assert c.shifting[0] == 1.0 and c.shifting[1] == 0.0
        assert c.windows[0] == 1.0
        assert c.psi[0] == pytest.approx(psi(t, T_START, WIN)[0], abs=1e-15)
        assert c.dpsi[0] == pytest.approx(psi(t, T_START, WIN)[1], abs=1e-12)
        assert c.psi[1] == 1.0
        assert c.xi[0] == pytest.approx(c.psi[0] * 0.45 / W_END, rel=1e-12, abs=1e-15)
    # the middle of the window: ψ = 0, so θ = 0 and the literal law commands no torque
    out = drive(c, T_START + 256 * DT, (0.45, 0.1))
    assert c.psi[0] == 0.0
    assert c.xi[0] == 0.0 and c.eps[0] == 0.0
    assert out[0] == 0.0


def test_trigger_is_on_s_not_on_e() -> None:
    c = literal()
    drive(c, T_START, (0.45, 0.0), via_velocity=True)  # e = 0, ė = s = 0.45
    assert c.e[0] == 0.0
    assert c.shifting[0] == 1.0 and c.flags & EV_SHIFT_START


def test_trigger_threshold() -> None:
    c = literal()
    drive(c, T_START, (0.39, -0.39))  # ω - |s| = 0.11 > τω = 0.1
    assert list(c.shifting) == [0.0, 0.0] and not c.flags & EV_SHIFT_START
    drive(c, T_START + DT, (0.39, -0.41))  # joint 1: ω - |s| = 0.09 <= 0.1, sign of s irrelevant
    assert list(c.shifting) == [0.0, 1.0] and c.flags & EV_SHIFT_START


def test_no_retrigger_inside_window_reopens_after() -> None:
    c = literal()
    for k in range(0, 512 + 3):
        drive(c, T_START + k * DT, (0.45, 0.1))
        if k == 512:
            # t = t1 + T_s: the window ends and, the condition still holding, re-opens now
            assert c.flags & EV_SHIFT_END and c.flags & EV_SHIFT_START
            assert c.windows[0] == 2.0
            assert c.psi[0] == 1.0 and c.dpsi[0] == 0.0
            assert c.shifting[0] == 1.0
        elif k > 512:
            assert c.windows[0] == 2.0
            assert c.psi[0] == pytest.approx(psi(T_START + k * DT, T_START + WIN, WIN)[0], abs=1e-15)
    assert c.windows[1] == 0.0


def test_window_lasts_ts_even_if_condition_clears() -> None:
    c = literal()
    drive(c, T_START, (0.45, 0.1))
    for k in range(1, 512):
        drive(c, T_START + k * DT, (0.05, 0.1))  # well inside: the clock-driven window goes on
        assert c.shifting[0] == 1.0
    drive(c, T_START + 512 * DT, (0.05, 0.1))
    assert c.flags & EV_SHIFT_END and not c.flags & EV_SHIFT_START
    assert c.shifting[0] == 0.0 and c.psi[0] == 1.0 and c.windows[0] == 1.0


def test_tppc_never_shifts() -> None:
    c = literal("tppc")
    for k in range(600):
        drive(c, T_START + k * DT, (0.45, -0.49))
        assert not c.flags & (EV_SHIFT_START | EV_SHIFT_END)
        assert list(c.psi) == [1.0, 1.0]
    assert list(c.windows) == [0.0, 0.0]


def test_event_tracker_logs_reopened_window() -> None:
    """A window that ends and re-opens on the same tick must appear in the event log as an end
    and a start (the controller counts 2 windows; the log must say so too)."""
    c = literal()
    tr = EventTracker(c)
    events = []
    for k in range(0, 512 + 3):
        t = T_START + k * DT
        drive(c, t, (0.45, 0.1))
        if c.flags:
            events += tr.events(t, k, c.flags)
    starts = [e for e in events if e.kind == "shift_start" and e.joint == 0]
    ends = [e for e in events if e.kind == "shift_end" and e.joint == 0]
    assert c.windows[0] == 2.0
    assert len(starts) == int(c.windows[0])
    assert len(ends) == 1 and ends[0].t == T_START + WIN


def test_window_does_not_prevent_singularity_literal() -> None:
    """With ψ back to 1 at t2 and s outside, the literal law hits |ξ| >= 1 (no NaN torque)."""
    c = literal()
    drive(c, T_START, (0.45, 0.1))
    out = drive(c, T_START + 256 * DT, (0.9, 0.1))  # ψ = 0 here: s may grow unopposed
    assert out[0] == 0.0
    out = drive(c, T_START + 512 * DT, (0.9, 0.1))  # ψ = 1 again: ξ = 1.8
    assert c.flags & EV_SINGULAR and c.singular[0] == 1.0
    assert np.isfinite(out).all()
