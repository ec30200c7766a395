"""URDF robots (plant_emulator.robots, rigid, models; rt_ctrl.arm): the numba ABA/RNEA/CRBA against
pinocchio, energy of the free Panda and UR5, M(q) along the presets' references and the α rule's
bounds, the paper arm bit-identical to a log written before the robots came, the Panda in
lock-step over Zenoh bit-identical to one process, and the config's edges (a missing extra too)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _hostnet import free_port
from _procs import REPO

from plant_emulator import models, rigid
from plant_emulator.disturbance import Disturbance
from plant_emulator.plant import Plant
from rt_ctrl import arm
from rt_ctrl.config import ConfigError, load_config
from rt_ctrl.launch import lockstep_over_bus
from rt_ctrl.run import build_reference
from rt_ctrl.sim import build, simulate
from telemetry.mcap_read import read_log
from telemetry.schema import FIELD_NAMES

try:
    import pinocchio as pin
except ImportError:  # the robots extra is missing: only the paper arm's tests run
    pin = None

needs_robots = pytest.mark.skipif(pin is None, reason="the robots extra (pinocchio, example-robot-data) is missing")
ROBOTS = ("panda", "ur5")
DATA = Path(__file__).resolve().parent / "data"
TIMING = ("lateness_ns", "compute_ns", "state_age_ns")  # wall-clock fields of a row (0 in lock-step)
SAME = tuple(f for f in FIELD_NAMES if f not in TIMING)
DT = 1e-3


def joints(name: str) -> int:
    return arm.joints_of(name)


def states(name: str, count: int, seed: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """`count` random (q, q̇, q̈, τ): q uniform inside the URDF's limits, |q̇| <= 2 rad/s, |q̈| <= 10 rad/s²,
    |τ| <= 20 N·m."""
    lim = arm.limits(name)
    n = joints(name)
    rng = np.random.default_rng(seed)
    return [(rng.uniform(lim.lower, lim.upper), rng.uniform(-2, 2, n), rng.uniform(-10, 10, n),
             rng.uniform(-20, 20, n)) for _ in range(count)]


def close(got: np.ndarray, want: np.ndarray, tol: float) -> float:
    """max |got − want| / max(1, |want|) (≤ tol asserted)."""
    err = float(np.max(np.abs(got - want) / np.maximum(1.0, np.abs(want))))
    assert err <= tol, err
    return err


def pin_model(name: str, armature: np.ndarray | None = None, mass_scale: float = 1.0):  # type: ignore[no-untyped-def]
    """pinocchio's model of the robot (a copy), with an armature and the links' mass and inertia × mass_scale."""
    from plant_emulator.robots import pin_model as cached

    m = pin.Model(cached(name))
    if armature is not None:
        m.armature = armature
    for j in range(1, m.njoints):
        inertia = m.inertias[j]
        m.inertias[j] = pin.Inertia(inertia.mass * mass_scale, inertia.lever, inertia.inertia * mass_scale)
    return m


def full(M: np.ndarray) -> np.ndarray:
    """pinocchio's crba fills the upper triangle: the symmetric matrix."""
    return np.triu(M) + np.triu(M, 1).T


# -- 1. the dynamics against pinocchio ------------------------------------------------------------------


@needs_robots
@pytest.mark.parametrize("name", ROBOTS)
def test_pinocchio_aba_inverts_its_own_rnea(name: str) -> None:
    m = pin_model(name)
    d = m.createData()
    for q, v, a, _ in states(name, 200, seed=1):
        close(pin.aba(m, d, q, v, pin.rnea(m, d, q, v, a).copy()), a, 1e-9)


@needs_robots
@pytest.mark.parametrize("name", ROBOTS)
@pytest.mark.parametrize("with_armature", [False, True])
def test_rigid_aba_rnea_crba_are_pinocchios(name: str, with_armature: bool) -> None:
    """rigid.aba, rnea, crba (friction zero; the URDFs' armature zero, or one per joint) against pinocchio's."""
    n = joints(name)
    armature = np.linspace(0.1, 0.7, n) if with_armature else np.zeros(n)
    m = pin_model(name, armature)
    d = m.createData()
    p = arm.robot_model(name, [0.0] * n, [0.0] * n, 9.81).params.copy()
    for j in range(n):
        p[rigid.HEAD + rigid.BLOCK * j + rigid.B_ARMATURE] = armature[j]
    Z = np.zeros((n, rigid.Z_ROWS))
    out, M = np.zeros(n), np.zeros((n, n))
    for q, v, a, tau in states(name, 200, seed=2):
        rigid.rnea(p, q, v, a, Z, out)
        close(out, pin.rnea(m, d, q, v, a), 1e-10)
        rigid.aba(p, q, v, tau, Z, out)
        close(out, pin.aba(m, d, q, v, tau), 1e-10)
        rigid.crba(p, q, Z, M)
        close(M, full(pin.crba(m, d, q)), 1e-10)


@needs_robots
@pytest.mark.parametrize("name", ROBOTS)
def test_the_plant_and_ctc_terms_with_friction_are_pinocchios(name: str) -> None:
    """models.accel (the plant's RK4 stage) = pinocchio's ABA of τ − F(q̇); models.terms (ctc's nominal model)
    gives M = crba and h = rnea(q, q̇, 0) + F(q̇), with Coulomb and viscous friction."""
    n = joints(name)
    fc, fv = np.linspace(0.2, 0.5, n), np.linspace(0.05, 0.3, n)
    model = arm.robot_model(name, list(fc), list(fv), 9.81)
    m = pin_model(name)
    d = m.createData()
    Z = model.scratch()
    M, h, ddq = np.zeros((n, n)), np.zeros(n), np.zeros(n)
    for q, v, _, tau in states(name, 100, seed=3):
        friction = fc * np.sign(v) + fv * v
        models.accel(model.model_id, model.params, q, v, tau, M, h, ddq, Z)
        close(ddq, pin.aba(m, d, q, v, tau - friction), 1e-10)
        models.terms(model.model_id, model.params, q, v, M, h, Z)
        close(M, full(pin.crba(m, d, q)), 1e-10)
        close(h, pin.rnea(m, d, q, v, np.zeros(n)) + friction, 1e-10)


@needs_robots
@pytest.mark.parametrize("name", ROBOTS)
def test_gravity_compensation_holds_the_arm_at_rest_and_without_it_the_arm_falls(name: str) -> None:
    """models.actuate adds the robot's Ĝ(q) (pinocchio's generalized gravity of the unscaled URDF) to the command;
    with it rigid.forward at rest gives q̈ = 0, with a payload q̈ = pinocchio's ABA of the heavier arm under Ĝ,
    and without it the arm falls as pinocchio's does."""
    n = joints(name)
    c, v = [0.3] * n, [0.1] * n
    comp = arm.robot_model(name, c, v, 9.81, gravity_comp=True)
    bare = arm.robot_model(name, c, v, 9.81)
    payload = arm.robot_model(name, c, v, 9.81, mass_scale=[1.25] * n, gravity_comp=True)  # Ĝ of the unscaled arm
    m, heavy = pin_model(name), pin_model(name, mass_scale=1.25)
    d, dh = m.createData(), heavy.createData()
    Z, tmp, ddq, zero = np.zeros((n, rigid.Z_ROWS)), np.zeros(n), np.zeros(n), np.zeros(n)
    fall = 0.0
    for q, _, _, _ in states(name, 50, seed=4):
        G = pin.computeGeneralizedGravity(m, d, q).copy()
        for model, want in ((comp, np.zeros(n)), (payload, pin.aba(heavy, dh, q, zero, G))):
            tau = np.zeros(n)
            models.actuate(model.model_id, model.params, q, tau, tmp, Z)
            close(tau, G, 1e-10)
            rigid.forward(model.params, q, zero, tau, Z, tmp, ddq)
            assert np.abs(ddq - want).max() < 1e-10 * max(1.0, np.abs(want).max())
        tau = np.zeros(n)
        models.actuate(bare.model_id, bare.params, q, tau, tmp, Z)
        assert not tau.any()
        rigid.forward(bare.params, q, zero, zero, Z, tmp, ddq)
        close(ddq, pin.aba(m, d, q, zero, zero), 1e-10)
        fall = max(fall, float(np.abs(ddq).max()))
    assert fall > 10.0  # rad/s²: it really falls


@needs_robots
def test_the_compensated_plant_stays_at_rest_and_the_bare_one_falls() -> None:
    """The Panda's plant at home, zero command, 1 s: still with gravity_comp, gone without (viscous friction only:
    Coulomb's sign(q̇) would kick the joints about q̇ = 0 by F_c/M_ii per substep, 1e-5 rad in 1 s at 0.3 N·m)."""
    n = 7
    moved = {}
    for comp in (True, False):
        plant = Plant(arm.robot_model("panda", [0.0] * n, [0.1] * n, 9.81, gravity_comp=comp),
                      Disturbance.make("none", n), arm.home("panda"), [0.0] * n, 10)
        for i in range(1000):
            plant.step(i * DT, DT, np.zeros(n))
        moved[comp] = float(np.abs(plant.q - plant.q0).max())
    assert moved[True] < 1e-12 and moved[False] > 0.1


# -- 2. energy -------------------------------------------------------------------------------------------

# RK4 at h = 0.1 ms (10 substeps a 1 ms period) over 2 s: the Panda's total energy moved by 1.7e-11 of its
# largest kinetic energy (83 J), the UR5's by 2.7e-12; 2 substeps gave 1.0e-8 (5⁴ = 625 times more, RK4's
# order). The bound sits 60 times above the first figure and 10 times below the second.
ENERGY_REL = 1e-9


def energy_run(name: str, friction: float, substeps: int = 10, seconds: float = 2.0) -> tuple[np.ndarray, np.ndarray,
                                                                                                np.ndarray]:
    """The free robot (no torque, no disturbance) from home with q̇(0) from +1 to −1 rad/s over the joints:
    total and kinetic energy by pinocchio, and the friction's power −F(q̇)·q̇, at every period."""
    n = joints(name)
    fc, fv = 0.3 * friction, 0.1 * friction
    plant = Plant(arm.robot_model(name, [fc] * n, [fv] * n, 9.81), Disturbance.make("none", n), arm.home(name),
                  np.linspace(1.0, -1.0, n), substeps)
    m = pin_model(name)
    d = m.createData()
    tau = np.zeros(n)
    periods = int(round(seconds / DT))
    E, K, P = np.zeros(periods + 1), np.zeros(periods + 1), np.zeros(periods + 1)
    for i in range(periods + 1):
        if i:
            plant.step((i - 1) * DT, DT, tau)
        K[i] = pin.computeKineticEnergy(m, d, plant.q, plant.dq)
        E[i] = K[i] + pin.computePotentialEnergy(m, d, plant.q)
        P[i] = -float(np.sum(fc * np.abs(plant.dq) + fv * plant.dq**2))
    return E, K, P


@needs_robots
@pytest.mark.parametrize("name", ROBOTS)
def test_energy_of_the_free_robot_is_conserved(name: str) -> None:
    E, K, _ = energy_run(name, friction=0.0)
    assert K.max() > 50.0  # J: it swings hard under gravity
    assert np.abs(E - E[0]).max() < ENERGY_REL * K.max()
    if name == "panda":  # the bound sees a coarser step: 2 substeps a period break it
        E2, K2, _ = energy_run(name, friction=0.0, substeps=2)
        assert np.abs(E2 - E2[0]).max() > ENERGY_REL * K2.max()


@needs_robots
@pytest.mark.parametrize("name", ROBOTS)
def test_friction_only_takes_energy_and_takes_what_it_dissipates(name: str) -> None:
    E, K, P = energy_run(name, friction=1.0)
    lost = E[0] - E[-1]
    assert lost > 10.0  # J
    assert np.diff(E).max() < 0.0  # every period loses energy
    # E(t) − E(0) = ∫ −F(q̇)·q̇ dt (trapezoid over the 1 ms samples; measured 3e-4 J of 60 J for the Panda)
    work = np.concatenate([[0.0], np.cumsum(0.5 * (P[1:] + P[:-1]) * DT)])
    assert np.abs(E - E[0] - work).max() < 1e-4 * lost


# -- 3. M(q) along the presets' references, and the α rule ------------------------------------------------


@needs_robots
@pytest.mark.parametrize("name", ROBOTS)
def test_mass_matrix_along_the_reference_is_spd_and_inside_the_alpha_bounds(name: str) -> None:
    """At 100 samples of the preset's 20 s reference: M(q) = pinocchio's crba, symmetric, positive definite;
    the workspace samples' bounds hold there too: 1/λ_min(M) <= property1_alpha (Property 1),
    (M⁻¹)_ii <= α_i and ρ(M⁻¹ diag(1/α)) <= 1 with α = alpha_auto (the coupled gain rule)."""
    cfg = load_config(name)
    ref = build_reference(cfg)
    n = cfg.n
    model = arm.robot_model(name, [0.0] * n, [0.0] * n, 9.81)
    m = pin_model(name)
    d = m.createData()
    p1 = arm.property1_alpha(name)
    alpha = np.array(arm.alpha_auto(name))
    assert cfg.controller.gain_max == pytest.approx(
        [0.7 * 1000.0 * arm_gain_limit(cfg) / a for a in alpha], rel=1e-12)  # controller.alpha = "auto" is this α
    worst_inv, worst_diag, worst_rho = 0.0, np.zeros(n), 0.0
    for t in np.linspace(0.0, 20.0, 100):
        q, _ = ref.at(float(t))
        M = models.mass_matrix(model, q)
        close(M, full(pin.crba(m, d, q)), 1e-10)
        assert np.abs(M - M.T).max() <= 1e-12
        lam = np.linalg.eigvalsh(M)
        assert lam.min() > 0.0
        inv = np.linalg.inv(M)
        worst_inv = max(worst_inv, 1.0 / lam.min())
        worst_diag = np.maximum(worst_diag, np.diag(inv))
        worst_rho = max(worst_rho, float(np.max(np.abs(np.linalg.eigvals(inv / alpha[None, :])))))
    assert worst_inv <= p1  # Panda 164 <= 227, UR5 60.5 <= 63.2 (1/(kg·m²))
    assert np.all(worst_diag <= alpha)
    assert worst_rho <= 1.0
    # and the bound is the samples' own: 1/λ_min over them is property1_alpha
    assert p1 == pytest.approx(1.0 / np.linalg.eigvalsh(arm._mass_samples(name)).min(), rel=1e-15)


def arm_gain_limit(cfg) -> float:  # type: ignore[no-untyped-def]
    """a_max(D) of the gain rule at the config's design delay (rt_ctrl.gains)."""
    from rt_ctrl.config import design_delay_rule
    from rt_ctrl.gains import stable_gain_limit

    return stable_gain_limit(design_delay_rule(cfg.raw["controller"], cfg.raw["rt"]["apply_phase"]))


# -- 4. the paper arm, bit for bit as before the robots ---------------------------------------------------

OLD_PAPER = {"paper_case1_2s": dict(source="paper-case1", duration=2.0),
             "paper_case2_ctc_2s": dict(source="paper-case2", controller="ctc", duration=2.0)}


@pytest.mark.parametrize("log_name", sorted(OLD_PAPER))
def test_the_paper_arm_is_bit_identical_to_its_log_before_the_robots(log_name: str, tmp_path: Path) -> None:
    """tests/data/<log_name>.mcap was written at commit 133842d (tests/data/README.md): today's simulate() gives
    every row field (the timing ones are 0 in a simulation, both then and now) and every event record the same,
    from the preset and from the config the log holds."""
    log = read_log(DATA / f"{log_name}.mcap")
    assert len(log.rows) == 2000
    toml = tmp_path / "config.toml"
    toml.write_text(log.config_toml)
    for cfg in (load_config(**OLD_PAPER[log_name]), load_config(str(toml))):
        res = simulate(build(cfg))
        assert res.rows.dtype == log.rows.dtype
        for f in FIELD_NAMES:
            assert np.array_equal(res.rows[f], log.rows[f]), f
        assert res.events == log.events
    assert any(log.rows["shifting"].ravel()) == (log_name == "paper_case1_2s")  # case 1 shifts, ctc never


# -- 5. the Panda in lock-step over Zenoh ------------------------------------------------------------------


def assert_same_rows(got: np.ndarray, want: np.ndarray, count: int) -> None:
    """`count` rows each, every field but the timing ones bit-identical."""
    assert len(got) == len(want) == count
    for f in SAME:
        assert np.array_equal(got[f], want[f], equal_nan=True), f


@needs_robots
def test_the_panda_in_lock_step_over_zenoh_is_bit_identical_to_one_process(tmp_path: Path) -> None:
    port = free_port()
    a, b = tmp_path / "inproc.mcap", tmp_path / "zenoh.mcap"
    common = ["--preset", "panda", "--duration", "1", "--quiet", "--set", f'bus.zenoh.listen=["tcp/127.0.0.1:{port}"]']
    cli = [sys.executable, "-m", "rt_ctrl.cli", "sim"]
    r1 = subprocess.run([*cli, *common, "--out", str(a)], capture_output=True, text=True, timeout=120)
    r2 = subprocess.run([*cli, "--bus", "zenoh", *common, "--out", str(b)], capture_output=True, text=True,
                        timeout=120)
    assert r1.returncode == 0 and not r1.stderr.strip(), r1.stderr
    assert r2.returncode == 0, r2.stderr
    la, lb = read_log(a), read_log(b)
    assert la.n_joints == lb.n_joints == 7
    assert_same_rows(lb.rows, la.rows, 1000)
    assert np.abs(la.rows["q"] - la.rows["q"][0]).max() > 0.01  # it moves
    bus_only = {"bus_counters", "loop_summary", "plant_bus_counters", "plant_summary"}
    assert la.events == [e for e in lb.events if e.kind not in bus_only]
    assert any(e.kind == "shift_start" for e in la.events)


@needs_robots
def test_the_ur5_over_the_inproc_port_is_simulate() -> None:
    br = lockstep_over_bus(load_config("ur5", duration=0.5), "inproc", None)
    assert br.rows is not None and br.counters["accepted"] == 500
    assert_same_rows(br.rows, simulate(build(load_config("ur5", duration=0.5))).rows, 500)


# -- 6. the config's edges ---------------------------------------------------------------------------------


@needs_robots
@pytest.mark.parametrize("name", ROBOTS)
def test_the_preset_loads_with_the_robots_values(name: str) -> None:
    cfg = load_config(name)
    lim = arm.limits(name)
    n = joints(name)
    p = cfg.raw["plant"]
    assert cfg.n == n and p["model"] == name and p["gravity_comp"] is True
    assert p["q0"] == arm.home(name) and p["g"] == 9.81
    assert p["torque_limit"] == cfg.raw["safety"]["torque_limit"] == list(lim.effort)
    coulomb, viscous = arm.ROBOT_FRICTION[name]
    assert (p["friction"], p["viscous"]) == (coulomb, viscous)
    assert cfg.controller.model["robot"] == name and cfg.controller.model["g"] == 0.0  # the robot adds Ĝ itself
    run = build(cfg)
    assert run.plant.n == n and run.plant.model.model_id == models.MODEL_TREE
    assert np.array_equal(run.plant.q0, arm.home(name)) and np.array_equal(run.plant.limit, lim.effort)


@needs_robots
def test_a_config_of_the_robot_without_q0_starts_at_home(tmp_path: Path) -> None:
    """A TOML setting plant.model and no q0 gets the robot's home, effort limits, friction and g; keys it sets stay."""
    f = tmp_path / "panda.toml"
    f.write_text('[plant]\nmodel = "panda"\n[reference]\nkind = "setpoint"\ntarget = [0.0, -0.785, 0.0, -2.356, 0.0, '
                 '1.571, 0.785]\n')
    p = load_config(str(f)).raw["plant"]
    assert p["q0"] == arm.home("panda") and p["dq0"] == 0.0 and p["g"] == 9.81
    assert p["torque_limit"] == list(arm.limits("panda").effort)
    assert (p["friction"], p["viscous"]) == arm.ROBOT_FRICTION["panda"]
    given = load_config(str(f), ["plant.q0=[0.1, -0.5, 0.0, -2.0, 0.0, 1.5, 0.5]", "plant.g=9.0"]).raw["plant"]
    assert given["q0"] == [0.1, -0.5, 0.0, -2.0, 0.0, 1.5, 0.5] and given["g"] == 9.0


def one_line(err: str, *words: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for w in words:
        assert w in lines[0], (w, err)


@needs_robots
def test_switching_the_paper_preset_to_the_panda_keeps_the_presets_q0_and_is_refused() -> None:
    """paper-case1 sets q0 = (0.4, 0.4): a robot fills only what the config leaves out, so two values for
    seven joints, one line."""
    with pytest.raises(ConfigError) as e:
        load_config("paper-case1", ['plant.model="panda"'])
    one_line(str(e.value), "plant.q0", "7", "got 2")


@needs_robots
def test_a_reference_beyond_a_joint_limit_is_refused_naming_the_joint() -> None:
    amp = [0.4, 0.3, 0.4, 0.4, 0.5, 0.4, 2.2]  # joint 6 about 0.785: up to 2.985 > 2.8973
    with pytest.raises(ConfigError) as e:
        load_config("panda", [f"reference.amplitude={amp}"])
    one_line(str(e.value), "joint 6", "2.897", "panda", "2.985")
    with pytest.raises(ConfigError) as e:  # a start outside: joint 3's upper limit is -0.0698
        load_config("panda", ["plant.q0=[0.0, -0.785, 0.0, 0.1, 0.0, 1.571, 0.785]"])
    one_line(str(e.value), "plant.q0", "joint 3")


@pytest.mark.parametrize("override, words", [
    ("plant.viscous=0.1", ["plant.viscous", "URDF robots"]),
    ("plant.gravity_comp=true", ["plant.gravity_comp", "URDF robots"]),
    ('controller.alpha="auto"', ["controller.alpha", "URDF robot", "0.197"]),
])
def test_robot_keys_on_the_paper_arm_are_refused(override: str, words: list[str]) -> None:
    with pytest.raises(ConfigError) as e:
        load_config("paper-case1", [override])
    one_line(str(e.value), *words)


def _site_packages() -> Path:
    return Path(np.__file__).resolve().parents[1]


def _without_extra(tmp_path: Path, keep_pinocchio: bool) -> dict[str, str]:
    """An environment for `python -S` (no .pth files: the robots extra's cmeel paths are not added) that sees
    this tree and the venv's packages, without example-robot-data's files (a tree of links to every entry of
    site-packages but cmeel.prefix), and pinocchio's own directory if keep_pinocchio."""
    site = _site_packages()
    farm = tmp_path / "site"
    farm.mkdir()
    for entry in site.iterdir():
        if entry.name != "cmeel.prefix" and entry.suffix != ".pth":
            (farm / entry.name).symlink_to(entry)
    path = [str(REPO), str(farm)]
    if keep_pinocchio:
        assert pin is not None
        path.append(str(Path(pin.__file__).resolve().parents[1]))
    return dict(os.environ, PYTHONPATH=os.pathsep.join(path))


# what the child sees: pinocchio importable, example-robot-data's files found
PROBE = ("import importlib.util as u\nfrom plant_emulator import robots\ntry:\n    robots.data_dir()\n    erd = True\n"
         "except robots.RobotError:\n    erd = False\nprint(u.find_spec('pinocchio') is not None, erd)")


@pytest.mark.parametrize("keep_pinocchio", [False, True])
def test_without_the_robots_extra_a_robot_is_one_line_with_the_pip_hint(tmp_path: Path, keep_pinocchio: bool) -> None:
    if keep_pinocchio and pin is None:
        pytest.skip("pinocchio is not installed here")
    env = _without_extra(tmp_path, keep_pinocchio)
    probe = subprocess.run([sys.executable, "-S", "-c", PROBE], env=env, capture_output=True, text=True, timeout=60)
    seen = probe.stdout.split()
    assert seen[0] == str(keep_pinocchio), probe.stderr
    if seen[1] == "True":
        pytest.skip("this interpreter's own site-packages holds example-robot-data: it cannot be hidden")
    cli = [sys.executable, "-S", "-m", "rt_ctrl.cli", "sim"]
    r = subprocess.run([*cli, "--preset", "panda", "--duration", "0.01", "--quiet"], env=env, capture_output=True,
                       text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 2
    missing = "example-robot-data is not installed" if keep_pinocchio else "pinocchio is not installed"
    one_line(r.stderr, "plant.model = panda", missing, "pip install 'rt-ctrl[robots]'")
    # the paper arm needs neither
    r = subprocess.run([*cli, "--preset", "paper-case1", "--duration", "0.05", "--quiet", "--out",
                        str(tmp_path / "paper.mcap")], env=env, capture_output=True, text=True, timeout=120,
                       cwd=tmp_path)
    assert r.returncode == 0 and not r.stderr.strip(), r.stderr
    assert len(read_log(tmp_path / "paper.mcap").rows) == 50


def test_the_paper_arms_link_keys_are_refused_on_a_robot_but_not_at_their_defaults() -> None:
    with pytest.raises(ConfigError, match=r"plant\.m is the paper arm's; a URDF robot \(panda\)"):
        load_config("panda", ["plant.m=[1.0, 2.0]"])
    # a resolved config (what the plant node reads) carries them at their defaults: accepted
    cfg = load_config("panda")
    assert load_config("panda", [f"plant.m={cfg.raw['plant']['m']}", f"plant.J={cfg.raw['plant']['J']}"]).n == 7
