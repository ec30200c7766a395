"""The arm of a config: the paper's 2-DOF arm or a URDF robot (plant_emulator.robots), its limits,
and the gain rule's α computed from its mass matrix over the workspace.

For a URDF robot the config's plant keys that it does not set come from the robot: q0 its home
posture, torque limits its URDF effort limits, friction the `ROBOT_FRICTION` below.
"""

from __future__ import annotations

import functools

import numpy as np

from plant_emulator import models, rigid
from plant_emulator.robots import ROBOT_JOINTS, ROBOTS, Robot, RobotError, params, robot

# Joint friction of the URDF robots (their URDFs give none): Coulomb N·m and viscous N·m·s/rad per
# joint, of the order identified for the Panda's joints (docs/panda.md); the same for the UR5.
ROBOT_FRICTION = {"panda": (0.3, 0.1), "ur5": (0.3, 0.1)}
ALPHA_SAMPLES = 2048  # workspace samples of the α rule (seeded: the same α every run)


def is_robot(model: str) -> bool:
    """True for a URDF robot's model name (not the paper's arm)."""
    return model in ROBOT_JOINTS


def joints_of(model: str) -> int:
    """The joint count of a model name."""
    return 2 if model == "paper-2dof" else ROBOT_JOINTS[model]


def limits(model: str) -> Robot:
    """Robot `model` with its URDF's limits (`lower`, `upper` rad, `effort` N·m); RobotError (one line)
    without the robots extra."""
    return robot(model)


def home(model: str) -> list[float]:
    """The robot's home posture (rad), inside its limits."""
    return list(ROBOTS[model].home)


def robot_model(model: str, coulomb: list[float], viscous: list[float], g: float,
                mass_scale: list[float] | None = None, gravity_comp: bool = False) -> models.Model:
    """A URDF robot as a plant model: friction per joint, links' mass and inertia × mass_scale, gravity g (m/s²).

    gravity_comp: the robot's actuators add Ĝ(q) of the URDF's own (unscaled) model to every command,
    as the Panda's torque interface does (plant_emulator.rigid.with_gravity_comp).
    """
    c, v = np.asarray(coulomb, float), np.asarray(viscous, float)
    p = params(model, c, v, None if mass_scale is None else np.asarray(mass_scale, float), gravity=g)
    if gravity_comp:
        p = rigid.with_gravity_comp(p, params(model, c, v, gravity=g))
    return models.tree(model, p)


@functools.lru_cache(maxsize=8)
def alpha_auto(model: str) -> tuple[float, ...]:
    """α per joint for the gain rule: α_i = κ · max_q (M(q)⁻¹)_ii over the workspace.

    κ = max_q ρ(M(q)⁻¹ diag(1/α')) with α'_i the diagonal bound, so that the gains K_i = c/α_i keep
    the spectral radius of dt·M⁻¹K at most c·dt over the samples (the coupled loop, not only each
    joint's diagonal). The samples are `ALPHA_SAMPLES` postures uniform inside the joint limits
    (seeded), plus the home posture. For the scalar bound of the paper's Property 1 see
    `property1_alpha`.
    """
    Ms = _mass_samples(model)
    inv = np.linalg.inv(Ms)
    diag = np.max(np.einsum("kii->ki", inv), axis=0)
    scaled = inv / diag[None, None, :]
    kappa = float(np.max(np.abs(np.linalg.eigvals(scaled))))
    return tuple(float(a) for a in diag * max(kappa, 1.0))


def property1_alpha(model: str) -> float:
    """The scalar bound of Property 1 over the same samples: max_q ‖M(q)⁻¹‖ = 1 / min_q λ_min(M(q))."""
    return float(1.0 / np.min(np.linalg.eigvalsh(_mass_samples(model))))


@functools.lru_cache(maxsize=8)
def _mass_samples(model: str) -> np.ndarray:
    lim = limits(model)
    n = joints_of(model)
    rng = np.random.default_rng(0)
    qs = np.vstack([np.asarray(home(model))[None, :], rng.uniform(lim.lower, lim.upper, (ALPHA_SAMPLES, n))])
    m = robot_model(model, [0.0] * n, [0.0] * n, 9.81)
    return np.stack([models.mass_matrix(m, q) for q in qs])


__all__ = ["ROBOT_FRICTION", "Robot", "RobotError", "alpha_auto", "home", "is_robot", "joints_of", "limits",
           "property1_alpha", "robot", "robot_model"]
