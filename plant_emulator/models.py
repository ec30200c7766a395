"""Robot models behind one small interface: M(q), C(q, q̇)q̇, G(q), friction F(q̇).

A model is a `Model` (name, joint count, parameter vector, id). Its dynamics are a
numba function selected by id inside `accel` (and `terms`, for a model-based controller), so
the integrator stays generic: the paper's 2-DOF arm (eq. 44), or a tree of revolute joints read
from a URDF (plant_emulator.robots, stepped by plant_emulator.rigid).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from plant_emulator import rigid

MODEL_PAPER_2DOF = 0
MODEL_TREE = 1  # a URDF robot: parameters of plant_emulator.rigid.pack

# Parameter vector of the paper's arm (Section 4, eq. 44).
PAPER_2DOF_DEFAULTS = {"m": [0.5, 1.5], "l": [1.0, 0.8], "J": [5.0, 5.0], "g": 9.8, "friction": [0.5, 0.5]}
I_M1, I_M2, I_L1, I_L2, I_J1, I_J2, I_G, I_F1, I_F2 = range(9)


@dataclass(frozen=True)
class Model:
    """A plant model: `params` is the model's own parameter vector."""

    name: str
    model_id: int
    n: int
    params: np.ndarray

    def scratch(self) -> np.ndarray:
        """The scratch array `accel` and `terms` need for this model (shape (n, rigid.Z_ROWS))."""
        return np.zeros((self.n, rigid.Z_ROWS))


def tree(name: str, params: np.ndarray) -> Model:
    """A URDF robot's model from its rigid.pack parameter vector (plant_emulator.robots.params)."""
    return Model(name, MODEL_TREE, int(params[0]), np.asarray(params, dtype=np.float64))


def paper_2dof(m: list[float], l: list[float], J: list[float], g: float, friction: list[float]) -> Model:
    """The paper's 2-DOF arm (eq. 44) with masses m, lengths l, inertias J [kg·m²], Coulomb friction."""
    p = np.array([m[0], m[1], l[0], l[1], J[0], J[1], g, friction[0], friction[1]], dtype=np.float64)
    return Model("paper-2dof", MODEL_PAPER_2DOF, 2, p)


@njit(cache=True, nogil=True, error_model="numpy")
def paper_2dof_terms(p: np.ndarray, q: np.ndarray, dq: np.ndarray, M: np.ndarray, h: np.ndarray) -> None:
    """Fill M(q) and h = C(q, q̇)q̇ + G(q) + F(q̇) of eq. (44).

    g1 uses cos(q1) (the paper prints cos(q2); every 2-link model has cos(q1): docs/controllers.md).
    """
    m1, m2, l1, l2 = p[I_M1], p[I_M2], p[I_L1], p[I_L2]
    c2 = math.cos(q[1])
    s2 = math.sin(q[1])
    M[0, 0] = (m1 + m2) * l1 * l1 + m2 * l2 * l2 + 2.0 * m2 * l1 * l2 * c2 + p[I_J1]  # m11
    M[0, 1] = m2 * l2 * l2 + m2 * l1 * l2 * c2  # m12
    M[1, 0] = M[0, 1]  # m21
    M[1, 1] = m2 * l2 * l2 + p[I_J2]  # m22
    hc = m2 * l1 * l2 * s2
    c11 = -hc * dq[1]
    c12 = -hc * (dq[0] + dq[1])
    c21 = hc * dq[0]
    g = p[I_G]
    c12q = math.cos(q[0] + q[1])
    g1 = (m1 + m2) * l1 * g * math.cos(q[0]) + m2 * l2 * g * c12q
    g2 = m2 * l2 * g * c12q
    f1 = p[I_F1] * np.sign(dq[0])
    f2 = p[I_F2] * np.sign(dq[1])
    h[0] = c11 * dq[0] + c12 * dq[1] + g1 + f1
    h[1] = c21 * dq[0] + g2 + f2


@njit(cache=True, nogil=True, error_model="numpy")
def terms(model_id: int, p: np.ndarray, q: np.ndarray, dq: np.ndarray, M: np.ndarray, h: np.ndarray,
          Z: np.ndarray) -> None:
    """Fill M(q) and h = C(q, q̇)q̇ + G(q) + F(q̇) of the model (Z: its scratch array)."""
    if model_id == MODEL_PAPER_2DOF:
        paper_2dof_terms(p, q, dq, M, h)
    else:
        rigid.crba(p, q, Z, M)
        rigid.bias(p, q, dq, Z, h)


@njit(cache=True, nogil=True, error_model="numpy")
def actuate(model_id: int, p: np.ndarray, q: np.ndarray, tau: np.ndarray, h: np.ndarray, Z: np.ndarray) -> None:
    """The torque the actuators apply for the (clipped) command τ, in place: a URDF robot with gravity
    compensation adds its model's Ĝ(q) (rigid.add_gravity_comp); the paper arm applies τ as it is."""
    if model_id == MODEL_TREE:
        rigid.add_gravity_comp(p, q, Z, h, tau)


@njit(cache=True, nogil=True, error_model="numpy")
def accel(model_id: int, p: np.ndarray, q: np.ndarray, dq: np.ndarray, tau_net: np.ndarray,
          M: np.ndarray, h: np.ndarray, ddq: np.ndarray, Z: np.ndarray) -> None:
    """q̈ = M⁻¹(τ_net - C q̇ - G - F): eq. (1) with friction, τ_net = τ - d (Z: the model's scratch)."""
    if model_id == MODEL_TREE:
        rigid.forward(p, q, dq, tau_net, Z, h, ddq)
    elif model_id == MODEL_PAPER_2DOF:
        paper_2dof_terms(p, q, dq, M, h)
        r0 = tau_net[0] - h[0]
        r1 = tau_net[1] - h[1]
        det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
        ddq[0] = (M[1, 1] * r0 - M[0, 1] * r1) / det
        ddq[1] = (M[0, 0] * r1 - M[1, 0] * r0) / det


def mass_matrix(model: Model, q: np.ndarray) -> np.ndarray:
    """M(q) (for tests and analysis; allocates)."""
    M = np.zeros((model.n, model.n))
    h = np.zeros(model.n)
    terms(model.model_id, model.params, np.asarray(q, float), np.zeros(model.n), M, h, model.scratch())
    return M


def coriolis_matrix(model: Model, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """C(q, q̇) of eq. (44) as a matrix (for tests; allocates)."""
    p = model.params
    hc = p[I_M2] * p[I_L1] * p[I_L2] * math.sin(q[1])
    return np.array([[-hc * dq[1], -hc * (dq[0] + dq[1])], [hc * dq[0], 0.0]])


def energy(model: Model, q: np.ndarray, dq: np.ndarray) -> float:
    """Kinetic plus potential energy, the potential whose gradient is G(q)."""
    p = model.params
    M = mass_matrix(model, q)
    kin = 0.5 * float(dq @ M @ dq)
    pot = (p[I_M1] + p[I_M2]) * p[I_G] * p[I_L1] * math.sin(q[0]) + p[I_M2] * p[I_G] * p[I_L2] * math.sin(
        q[0] + q[1])
    return kin + pot
