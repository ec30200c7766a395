"""The plant: the paper's 2-DOF arm (44) with cos(q1) gravity, disturbances, and the RK4 integrator
(stage-time disturbance, zero-order-hold torque, actuator limit, allocation-free)."""

from __future__ import annotations

import gc
import math
import tracemalloc

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from plant_emulator.disturbance import SHAPE_HALF_SINE, SHAPE_STEP, Disturbance, disturbance
from plant_emulator.models import (
    PAPER_2DOF_DEFAULTS,
    accel,
    coriolis_matrix,
    energy,
    mass_matrix,
    paper_2dof,
    paper_2dof_terms,
)
from plant_emulator.plant import Plant

M1, M2, L1, L2, J1, J2, G = 0.5, 1.5, 1.0, 0.8, 5.0, 5.0, 9.8


def model(friction: float = 0.5):
    return paper_2dof(m=[M1, M2], l=[L1, L2], J=[J1, J2], g=G, friction=[friction, friction])


# -- an independent implementation of eq. (44), gravity with cos(q1) ------------------------


def M_ref(q) -> np.ndarray:
    c2 = math.cos(q[1])
    m11 = (M1 + M2) * L1**2 + M2 * L2**2 + 2 * M2 * L1 * L2 * c2 + J1
    m12 = M2 * L2**2 + M2 * L1 * L2 * c2
    m22 = M2 * L2**2 + J2
    return np.array([[m11, m12], [m12, m22]])


def C_ref(q, dq) -> np.ndarray:
    h = M2 * L1 * L2 * math.sin(q[1])
    return np.array([[-h * dq[1], -h * (dq[0] + dq[1])], [h * dq[0], 0.0]])


def G_ref(q) -> np.ndarray:
    g1 = (M1 + M2) * L1 * G * math.cos(q[0]) + M2 * L2 * G * math.cos(q[0] + q[1])
    g2 = M2 * L2 * G * math.cos(q[0] + q[1])
    return np.array([g1, g2])


def d_ref(t: float, base: str, bursts=()) -> np.ndarray:
    if base == "paper":
        hf = 0.5 * math.sin(200 * math.pi * t)
        d = np.array([math.sin(4 * t) + hf, math.cos(4 * t) + hf])
    else:
        d = np.zeros(2)
    for t0, w, shape, amp in bursts:
        if t0 <= t < t0 + w:
            f = 1.0 if shape == "step" else math.sin(math.pi * (t - t0) / w)
            d = d + f * np.asarray(amp, float)
    return d


def f_ref(t, x, tau, base="none", bursts=(), fr=0.0) -> np.ndarray:
    q, dq = x[:2], x[2:]
    rhs = np.asarray(tau, float) - d_ref(t, base, bursts) - C_ref(q, dq) @ dq - G_ref(q) - fr * np.sign(dq)
    return np.concatenate([dq, np.linalg.solve(M_ref(q), rhs)])


def rk4_ref(t, x, dt, substeps, tau, base="none", bursts=(), fr=0.0) -> np.ndarray:
    h = dt / substeps
    for k in range(substeps):
        ts = t + k * h
        k1 = f_ref(ts, x, tau, base, bursts, fr)
        k2 = f_ref(ts + h / 2, x + h / 2 * k1, tau, base, bursts, fr)
        k3 = f_ref(ts + h / 2, x + h / 2 * k2, tau, base, bursts, fr)
        k4 = f_ref(ts + h, x + h * k3, tau, base, bursts, fr)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def plant_of(
    base: str = "none", bursts=(), friction: float = 0.0, q0=(0.3, -0.2), dq0=(0.0, 0.0), substeps: int = 10, limit=None
) -> Plant:
    b = [dict(t0=t0, width=w, shape=shape, amplitude=list(amp)) for t0, w, shape, amp in bursts]
    return Plant(model(friction), Disturbance.make(base, 2, b), q0, dq0, substeps, limit)


def run_plant(p: Plant, t_end: float, dt: float, tau=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    tau = np.array(tau, float)
    n = int(round(t_end / dt))
    qs, dqs = np.zeros((n + 1, 2)), np.zeros((n + 1, 2))
    qs[0], dqs[0] = p.q, p.dq
    for i in range(n):
        p.step(i * dt, dt, tau)
        qs[i + 1], dqs[i + 1] = p.q, p.dq
    return qs, dqs


# -- M, C, G, F ---------------------------------------------------------------------------


def test_defaults_are_the_papers() -> None:
    assert PAPER_2DOF_DEFAULTS == {"m": [M1, M2], "l": [L1, L2], "J": [J1, J2], "g": G, "friction": [0.5, 0.5]}


def test_mass_matrix_symmetric_positive_definite() -> None:
    m = model()
    for q1 in (-2.0, 0.0, 1.3):
        for q2 in np.linspace(-2 * math.pi, 2 * math.pi, 73):
            M = mass_matrix(m, np.array([q1, float(q2)]))
            assert M[0, 1] == M[1, 0]
            assert np.linalg.eigvalsh(M).min() > 4.0  # J = 5 kg m² keeps it well away from 0
            np.testing.assert_allclose(M, M_ref([q1, q2]), rtol=1e-15)


def test_mdot_minus_2c_skew_symmetric() -> None:
    m = model()
    rng = np.random.default_rng(7)
    h = 1e-6
    for _ in range(50):
        q = rng.uniform(-math.pi, math.pi, 2)
        dq = rng.normal(scale=2.0, size=2)
        Mdot = (mass_matrix(m, q + h * dq) - mass_matrix(m, q - h * dq)) / (2 * h)  # along the motion
        N = Mdot - 2 * coriolis_matrix(m, q, dq)
        scale = np.abs(Mdot).max() + np.abs(coriolis_matrix(m, q, dq)).max() + 1e-12
        assert np.abs(N + N.T).max() < 1e-7 * scale
        x = rng.normal(size=2)
        assert abs(x @ N @ x) < 1e-7 * scale * (x @ x)
        np.testing.assert_allclose(coriolis_matrix(m, q, dq), C_ref(q, dq), rtol=1e-14, atol=1e-14)


def terms(q, dq, friction: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    M, h = np.zeros((2, 2)), np.zeros(2)
    paper_2dof_terms(model(friction).params, np.array(q, float), np.array(dq, float), M, h)
    return M, h


def test_h_is_c_qdot_plus_g_plus_friction() -> None:
    rng = np.random.default_rng(3)
    for _ in range(30):
        q = rng.uniform(-3, 3, 2)
        dq = rng.normal(size=2)
        _, h = terms(q, dq)
        np.testing.assert_allclose(h, C_ref(q, dq) @ dq + G_ref(q) + 0.5 * np.sign(dq), rtol=1e-13, atol=1e-13)


def test_gravity_uses_cos_q1() -> None:
    np.testing.assert_allclose(terms((math.pi / 2, 0.0), (0, 0))[1], [0.0, 0.0], atol=1e-13)
    np.testing.assert_allclose(
        terms((0.0, 0.0), (0, 0))[1], [(M1 + M2) * L1 * G + M2 * L2 * G, M2 * L2 * G], rtol=1e-15
    )
    # with the printed cos(q2), g1 at (0, π/2) would be 0; physically the first link is horizontal
    np.testing.assert_allclose(terms((0.0, math.pi / 2), (0, 0))[1], [(M1 + M2) * L1 * G, 0.0], atol=1e-13)
    np.testing.assert_allclose(terms((math.pi / 2, -math.pi / 2), (0, 0))[1], [M2 * L2 * G, M2 * L2 * G], rtol=1e-13)


def test_gravity_is_gradient_of_potential_in_energy() -> None:
    m = model()
    h = 1e-6
    for q in ([0.3, -0.2], [1.0, 2.0], [-2.5, 0.7]):
        q = np.array(q)
        grad = [(energy(m, q + h * e, np.zeros(2)) - energy(m, q - h * e, np.zeros(2))) / (2 * h) for e in np.eye(2)]
        np.testing.assert_allclose(grad, G_ref(q), rtol=1e-7)
        np.testing.assert_allclose(terms(q, (0, 0))[1], G_ref(q), rtol=1e-14, atol=1e-14)


def test_friction_is_coulomb_half_newton_metre() -> None:
    q = (0.2, 0.1)
    g = G_ref(q)
    C_free = terms(q, (1e-3, -2.0), 0.0)[1]
    C_fric = terms(q, (1e-3, -2.0), 0.5)[1]
    np.testing.assert_allclose(C_fric - C_free, [0.5, -0.5], rtol=1e-12)
    np.testing.assert_allclose(terms(q, (0.0, 0.0))[1], g, rtol=1e-15)  # sign(0) = 0


def test_accel_solves_eq1() -> None:
    m = model()
    rng = np.random.default_rng(5)
    M, h, ddq = np.zeros((2, 2)), np.zeros(2), np.zeros(2)
    for _ in range(30):
        q, dq, tn = rng.uniform(-3, 3, 2), rng.normal(size=2), rng.normal(scale=20, size=2)
        accel(m.model_id, m.params, q, dq, tn, M, h, ddq, m.scratch())
        np.testing.assert_allclose(
            M_ref(q) @ ddq + C_ref(q, dq) @ dq + G_ref(q) + 0.5 * np.sign(dq), tn, rtol=1e-12, atol=1e-11
        )


# -- the disturbance ----------------------------------------------------------------------------


def d_of(dist: Disturbance, t: float) -> np.ndarray:
    d = np.zeros(2)
    disturbance(t, dist.base, dist.bursts, dist.amplitude, d)
    return d


def test_paper_disturbance_values() -> None:
    dist = Disturbance.make("paper", 2)
    for t in (0.0, 0.0025, 0.1, 1.234, 12.0, 19.999):
        hf = 0.5 * math.sin(200 * math.pi * t)
        np.testing.assert_allclose(d_of(dist, t), [math.sin(4 * t) + hf, math.cos(4 * t) + hf], atol=1e-15)
    np.testing.assert_allclose(d_of(dist, 0.0), [0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(d_of(dist, 0.0025), [math.sin(0.01) + 0.5, math.cos(0.01) + 0.5], rtol=1e-14)
    assert list(d_of(Disturbance.make("none", 2), 0.0025)) == [0.0, 0.0]


def test_step_and_half_sine_bursts() -> None:
    dist = Disturbance.make(
        "none",
        2,
        [
            dict(t0=1.0, width=0.5, shape="step", amplitude=[10.0, -20.0]),
            dict(t0=3.0, width=0.2, shape="half-sine", amplitude=[160.0, 80.0]),
        ],
    )
    assert dist.bursts.shape == (2, 3) and list(dist.bursts[:, 2]) == [SHAPE_STEP, SHAPE_HALF_SINE]
    assert list(d_of(dist, 0.999)) == [0.0, 0.0]
    assert list(d_of(dist, 1.0)) == [10.0, -20.0]
    assert list(d_of(dist, 1.25)) == [10.0, -20.0]
    assert list(d_of(dist, 1.4999)) == [10.0, -20.0]
    assert list(d_of(dist, 1.5)) == [0.0, 0.0]  # [t0, t0 + width)
    assert list(d_of(dist, 3.0)) == [0.0, 0.0]  # half-sine starts at 0
    np.testing.assert_allclose(d_of(dist, 3.1), [160.0, 80.0], rtol=1e-15)  # peak mid-burst
    np.testing.assert_allclose(
        d_of(dist, 3.05), [160.0 * math.sin(math.pi / 4), 80.0 * math.sin(math.pi / 4)], rtol=1e-14
    )
    assert list(d_of(dist, 3.2)) == [0.0, 0.0]
    # bursts add onto the base
    both = Disturbance.make("paper", 2, [dict(t0=1.0, width=0.5, shape="step", amplitude=[10.0, -20.0])])
    np.testing.assert_allclose(d_of(both, 1.2) - d_of(Disturbance.make("paper", 2), 1.2), [10.0, -20.0], rtol=1e-13)
    overlap = Disturbance.make("none", 2, [dict(t0=0.0, width=1.0, shape="step", amplitude=[1.0, 2.0])] * 2)
    assert list(d_of(overlap, 0.5)) == [2.0, 4.0]


def test_disturbance_enters_as_tau_minus_d() -> None:
    """A constant step d on the whole interval acts exactly like the torque -d."""
    a = plant_of("none", [(0.0, 10.0, "step", (3.0, -4.0))])
    b = plant_of("none")
    for i in range(20):
        a.step(i * 1e-3, 1e-3, np.zeros(2))
        b.step(i * 1e-3, 1e-3, np.array([-3.0, 4.0]))
    assert list(a.q) == list(b.q) and list(a.dq) == list(b.dq)


# -- the integrator ------------------------------------------------------------------------------


@pytest.mark.parametrize("substeps", [1, 2])
def test_burst_seen_at_stage_times(substeps: int) -> None:
    """RK4 stage times for one 1 ms period with 1 substep: 0, 0.5, 0.5, 1 ms (2 substeps: 0, .25,
    .25, .5, .5, .75, .75, 1 ms). A burst narrower than a substep acts only through the stages
    whose time falls in it."""
    dt = 1e-3
    x0 = np.array([0.3, -0.2, 0.5, -0.1])
    amp = (500.0, -300.0)
    quiet = plant_of("none", q0=x0[:2], dq0=x0[2:], substeps=substeps)
    quiet.step(0.0, dt, np.zeros(2))
    cases = {
        "between stages": (0.1e-3, 0.1e-3),  # [0.1, 0.2) ms: no stage time inside
        "mid stages": (0.45e-3, 0.1e-3),  # holds 0.5 ms
        "last stage": (0.95e-3, 0.1e-3),  # holds 1.0 ms
    }
    for name, (t0, w) in cases.items():
        bursts = [(t0, w, "step", amp)]
        p = plant_of("none", bursts, q0=x0[:2], dq0=x0[2:], substeps=substeps)
        p.step(0.0, dt, np.zeros(2))
        ref = rk4_ref(0.0, x0, dt, substeps, (0.0, 0.0), "none", bursts)
        np.testing.assert_allclose(np.concatenate([p.q, p.dq]), ref, rtol=1e-13, atol=1e-15, err_msg=name)
        if name == "between stages" and substeps == 1:
            assert list(p.q) == list(quiet.q) and list(p.dq) == list(quiet.dq)
        elif name != "between stages":
            assert abs(p.dq[0] - quiet.dq[0]) > 1e-6, name
    # 1 substep, burst holding only 0.5 ms: stages 2 and 3 see -d, i.e. Δq̇ = (h/6)(2+2)·M⁻¹(-d)
    if substeps == 1:
        p = plant_of("none", [(0.45e-3, 0.1e-3, "step", amp)], q0=x0[:2], dq0=x0[2:], substeps=1)
        p.step(0.0, dt, np.zeros(2))
        expect = dt * 4 / 6 * np.linalg.solve(M_ref(x0[:2]), -np.array(amp))
        np.testing.assert_allclose(p.dq - quiet.dq, expect, rtol=2e-3)


def test_plant_matches_reference_rk4_with_friction_and_bursts() -> None:
    bursts = [(0.013, 0.004, "half-sine", (40.0, -25.0)), (0.031, 0.0005, "step", (15.0, 5.0))]
    p = plant_of("paper", bursts, friction=0.5, q0=(0.4, 0.4), dq0=(0.0, 0.2), substeps=10)
    x = np.array([0.4, 0.4, 0.0, 0.2])
    dt = 1e-3
    rng = np.random.default_rng(11)
    for i in range(60):
        tau = rng.normal(scale=30.0, size=2)
        p.step(i * dt, dt, tau)
        x = rk4_ref(i * dt, x, dt, 10, tau, "paper", bursts, fr=0.5)
        np.testing.assert_allclose(np.concatenate([p.q, p.dq]), x, rtol=1e-12, atol=1e-13)


def total_energy(m, q, dq) -> float:
    return energy(m, np.asarray(q), np.asarray(dq))


def test_energy_conserved_without_friction_and_disturbance() -> None:
    p = plant_of("none", friction=0.0, q0=(0.3, -0.2), dq0=(1.0, -0.5), substeps=10)
    qs, dqs = run_plant(p, 3.0, 1e-3)
    m = p.model
    E = np.array([total_energy(m, q, dq) for q, dq in zip(qs, dqs)])
    kin = E - np.array([total_energy(m, q, np.zeros(2)) for q in qs])
    assert kin.max() > 10.0  # it really swings
    assert np.abs(E - E[0]).max() < 1e-11 * kin.max()


def test_work_energy_with_constant_torque_and_disturbance() -> None:
    """With τ and d constant: E(t) - (τ - d)ᵀq(t) is conserved (the sign of both inputs)."""
    tau, d = np.array([12.0, -3.0]), np.array([2.0, 5.0])
    p = plant_of("none", [(0.0, 100.0, "step", tuple(d))], friction=0.0, q0=(0.3, -0.2), substeps=10)
    qs, dqs = run_plant(p, 2.0, 1e-3, tau)
    m = p.model
    inv = np.array([total_energy(m, q, dq) - (tau - d) @ q for q, dq in zip(qs, dqs)])
    assert np.abs(qs[-1] - qs[0]).max() > 0.1
    assert np.abs(inv - inv[0]).max() < 1e-9


def test_friction_dissipates() -> None:
    p = plant_of("none", friction=0.5, q0=(0.3, -0.2), dq0=(1.0, -0.5), substeps=10)
    qs, dqs = run_plant(p, 2.0, 1e-3)
    E = np.array([total_energy(p.model, q, dq) for q, dq in zip(qs, dqs)])
    assert E[-1] < E[0] - 0.1
    assert np.diff(E).max() < 1e-9  # never gains energy


def test_rk4_fourth_order() -> None:
    x0 = dict(q0=(0.3, -0.2), dq0=(1.0, -0.5))
    t_end, dt = 1.0, 0.1

    def final(substeps: int) -> np.ndarray:
        p = plant_of("none", friction=0.0, substeps=substeps, **x0)
        run_plant(p, t_end, dt)
        return np.concatenate([p.q, p.dq])

    ref = final(512)
    errs = [np.abs(final(s) - ref).max() for s in (2, 4, 8, 16)]
    ratios = [a / b for a, b in zip(errs, errs[1:])]
    assert errs[0] > 1e-6  # the coarse step has a real error to shrink
    for r in ratios:
        assert 13.0 < r < 19.0, (errs, ratios)


def test_agrees_with_solve_ivp() -> None:
    tau = (8.0, -2.0)
    p = plant_of("paper", friction=0.0, q0=(0.4, 0.4), dq0=(0.0, 0.0), substeps=10)
    qs, dqs = run_plant(p, 1.0, 1e-3, tau)
    t_eval = np.arange(0, 1001) * 1e-3
    sol = solve_ivp(
        f_ref,
        (0.0, 1.0),
        [0.4, 0.4, 0.0, 0.0],
        method="DOP853",
        rtol=1e-10,
        atol=1e-12,
        t_eval=t_eval,
        args=(tau, "paper"),
        max_step=2e-3,
    )
    assert sol.success
    np.testing.assert_allclose(qs, sol.y[:2].T, atol=1e-9)
    np.testing.assert_allclose(dqs, sol.y[2:].T, atol=1e-8)
    assert np.abs(qs[-1] - qs[0]).max() > 0.05


def test_torque_limit_clips() -> None:
    lim = plant_of(limit=[5.0, 7.0])
    free = plant_of()
    cmd = np.array([100.0, -100.0])
    lim.step(0.0, 1e-3, cmd)
    free.step(0.0, 1e-3, np.array([5.0, -7.0]))
    assert list(lim.tau_applied) == [5.0, -7.0]
    assert list(cmd) == [100.0, -100.0]  # the command itself is not touched
    assert list(lim.q) == list(free.q) and list(lim.dq) == list(free.dq)
    lim.step(1e-3, 1e-3, np.array([-4.0, 6.5]))
    assert list(lim.tau_applied) == [-4.0, 6.5]
    unl = plant_of()
    unl.step(0.0, 1e-3, cmd)
    assert list(unl.tau_applied) == [100.0, -100.0]


def test_reset_restores_initial_state() -> None:
    p = plant_of(q0=(0.1, 0.2), dq0=(0.3, 0.4))
    p.step(0.0, 1e-3, np.array([50.0, 50.0]))
    assert list(p.q) != [0.1, 0.2]
    q_obj = p.q
    p.reset()
    assert list(p.q) == [0.1, 0.2] and list(p.dq) == [0.3, 0.4]
    assert p.q is q_obj  # in place: the controller's views stay valid


def test_plant_step_allocates_nothing() -> None:
    p = plant_of("paper", [(0.5, 0.1, "half-sine", (100.0, 100.0))], friction=0.5, limit=[30.0, 30.0])
    tau = np.array([10.0, -40.0])
    ts = (np.arange(10_200) * 1e-3).tolist()
    step = p.step
    for t in ts[:200]:
        step(t, 1e-3, tau)
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for t in ts[200:]:
            step(t, 1e-3, tau)
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert after - before < 1024, f"{after - before} bytes over 10,000 steps"
    assert np.isfinite(p.q).all()
