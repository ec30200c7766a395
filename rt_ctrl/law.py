"""The control laws: TPPC, the paper's NF-PPC as printed, the project's NF-PPC-ED, and two baselines,
PD on s (`pd`) and computed torque with the nominal model (`ctc`).

Each equation of the paper is one function named after its symbol, its number in a comment
(docs/controllers.md has the table and says where the paper needs care): `sliding_error` (16),
`envelope.omega` (18), `shift.psi` (7)/(10), `xi_of` (19)/(12), `eps_of_xi` (22), `L_of` (25),
`u_of` (26)/(28). Each law is one function of one joint (`ppc_u` with `nfppc_window`, `nfppc_ed`,
`pd_u`, `ctc_u`); `step_kernel` runs the `Law` of the controller (rt_ctrl.kinds) on every joint, then the
safety layer. The step allocates nothing.

A controller's numbers live in three float64 blocks, their rows named by the IntEnums below:
``P[Param.*, joint]`` the per-joint parameters; ``S[Sig.* | Mem.* | Work.*, joint]`` per joint what
telemetry and callers read (Sig), what the law carries from tick to tick (Mem) and ctc's per-tick
terms (Work); ``F[Run.* | Cfg.*]`` the scalars: the run's state (cleared by reset) and the
configuration. Three blocks keep the call into numba short (tools/bench_step.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import IntEnum
from typing import Any

import numpy as np
from numba import njit

from plant_emulator.models import MODEL_PAPER_2DOF, PAPER_2DOF_DEFAULTS, Model, paper_2dof, terms
from plant_emulator.rigid import Z_ROWS
from rt_ctrl.envelope import omega
from rt_ctrl.joints import broadcast
from rt_ctrl.kinds import KINDS, Law, canonical_kind
from rt_ctrl.reference import reference_accel, reference_block
from rt_ctrl.safety import (
    N_TRIP,
    ON_SINGULAR,
    DivReason,
    EventBit,
    Trip,
    apply_safety,
    divergence_watchdog,
)
from rt_ctrl.shift import psi, shift_trigger

__all__ = ["KINDS", "Controller", "Law", "canonical_kind", "make_controller", "step_kernel"]


class Param(IntEnum):
    """Rows of the parameter block P[row, joint]."""

    K = 0  # k, the barrier law's gain, N·m·rad/s
    LAMBDA = 1  # Λ of s = ė + Λe (16), 1/s
    OMEGA0 = 2  # ω(0) (18), rad/s
    OMEGA_TF = 3  # ω_Tf = ω(t >= T_f) (18), rad/s
    T_F = 4  # T_f (18), s
    TAU = 5  # τ of the literal NF-PPC's trigger, 1
    T_S = 6  # T_s, the length of its shift window (7), s
    GAIN_MAX = 7  # nfppc-ed's gain cap K_max, N·m per rad/s
    TORQUE_LIMIT = 8  # the safety layer's clip (inf: none), N·m
    SAFE_TORQUE = 9  # commanded on a fault, N·m
    PD_GAIN = 10  # pd's K, N·m per rad/s
    CTC_BANDWIDTH = 11  # ctc's K_c, rad/s
    MARGIN = 12  # nfppc-ed's margin m: its barrier's edge is (1 − m)ω
    REF = 13  # 4 rows from here: ctc's reference block (rt_ctrl.reference.Ref rows), for q̈_d


N_PARAMS = Param.REF + 4


class Sig(IntEnum):
    """Rows of S[row, joint] that telemetry (rt_ctrl.tap) and callers read: this tick's values."""

    E = 0  # e = q − q_d (16), rad
    DE = 1  # ė, rad/s
    S = 2  # s = ė + Λe (16), rad/s
    OMEGA = 3  # ω (18), rad/s
    DOMEGA = 4  # ω̇, rad/s²
    PSI = 5  # ψ (7)
    DPSI = 6  # ψ̇ (10), 1/s
    XI = 7  # ξ = θ/ω (12)
    EPS = 8  # ε (22)
    TAU_RAW = 9  # the law's torque before the safety layer, N·m
    SINGULAR = 10  # telemetry flag (schema kind "flag", 1.0 or 0.0): this joint is singular
    SHIFTING = 11  # telemetry flag: a shift window is open (nfppc), beyond the knee (nfppc-ed)
    WINDOWS = 12  # shift windows opened since the reset


class Mem(IntEnum):
    """Rows of S[row, joint] the law carries from tick to tick."""

    T1 = 13  # the start t1 of nfppc's open shift window, s; −inf while none is open
    RHO = 14  # nfppc-ed's knee ρ (the warm start of the next solve)
    W_KNEE = 15  # the inner envelope w_m the knee was solved for (NaN: solve on the next tick), rad/s
    N_RATIO = 16  # the divergence watchdog's counts of consecutive ticks with |s| > ratio·ω
    N_SAT = 17  # ... and with the law's torque beyond the limit


class Work(IntEnum):
    """Rows of S[row, joint] ctc computes each tick."""

    DDQ_D = 18  # q̈_d, rad/s²
    H = 19  # the nominal bias Ĉq̇ + Ĝ + F̂, N·m
    V = 20  # v = q̈_d − Λė − K_c s, rad/s²
    M = 21  # M̂(q): n rows from here, S[M + i, j] = M̂_ij, kg·m²; then, for a URDF model, its scratch
    # (plant_emulator.rigid.Z_ROWS rows, transposed)


N_STATE = Work.M + 2  # the rows of S for the paper's 2-DOF arm (state_rows in general)


def state_rows(n: int, model_id: int) -> int:
    """Rows of S for n joints and ctc's nominal model: Sig, Mem, Work and M̂ (n rows), and a URDF model's scratch."""
    return Work.M + n + (0 if model_id == MODEL_PAPER_2DOF else Z_ROWS)


class Run(IntEnum):
    """The run's state in the scalar block F (cleared by reset)."""

    FAULT = 0  # 1.0 once the safe torque is latched
    SINGULAR_TICKS = 1  # ticks with a singular joint
    LIMITED_TICKS = 2  # ticks the torque limit clipped
    STEPS = 3  # steps since the reset
    TRIP = 4  # N_TRIP slots from here: the divergence watchdog's trip (rt_ctrl.safety.Trip)


class Cfg(IntEnum):
    """The configuration in the scalar block F (set once)."""

    LAW = Run.TRIP + N_TRIP  # a Law
    ON_SINGULAR = LAW + 1  # a safety.OnSingular
    LATCH = LAW + 2  # 1.0: the first singular tick latches the fault
    DIV_RATIO = LAW + 3  # the watchdog's ratio limit on |s|/ω (0: off)
    DIV_TICKS = LAW + 4  # ... for this many ticks
    SAT_TICKS = LAW + 5  # ticks of a saturated torque before the watchdog fires (0: off)
    MODEL_ID = LAW + 6  # ctc's nominal model: a plant_emulator.models id ...
    MODEL = LAW + 7  # ... and its parameter vector from here to the end of F


N_MODEL = 9  # the paper arm's parameters (plant_emulator.models.paper_2dof)
N_SCALARS = Cfg.MODEL + N_MODEL  # F's length with the paper arm as ctc's model
# |ξ| is clipped to this for ε = atanh(ξ) in the baselines (which have no barrier): ε stays finite.
XI_CLIP = 1.0 - 1e-12

# The rows under their earlier names (tests/test_ring.py and tools/bench_telemetry.py import these).
S_S, S_W, S_PSI, S_XI, S_EPS, S_SING, S_SHIFT = Sig.S, Sig.OMEGA, Sig.PSI, Sig.XI, Sig.EPS, Sig.SINGULAR, Sig.SHIFTING


# -- the paper's equations --------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def sliding_error(q: float, dq: float, q_d: float, dq_d: float, lam: float) -> tuple[float, float, float]:
    """Return (e, ė, s) with e = q - q_d and s = ė + Λe: eq. (16)."""
    e = q - q_d
    de = dq - dq_d
    return e, de, de + lam * e  # (16)


@njit(cache=True, nogil=True)
def xi_of(p: float, s: float, w: float) -> float:
    """ξ = θ/ω with θ = ψ s: eqs. (19), (12)."""
    theta = p * s  # (19)
    return theta / w  # (12)


@njit(cache=True, nogil=True)
def eps_of_xi(xi: float) -> float:
    """ε(ξ) = ½ ln((1+ξ)/(1-ξ)), the inverse of R(ε) = tanh ε: eqs. (13), (21), (22)."""
    return math.atanh(xi)  # (22), same value, accurate near 0


@njit(cache=True, nogil=True)
def L_of(xi: float, w: float) -> float:
    """l = 1/((1 − ξ²) ω), a diagonal entry of L: eq. (25)."""
    return 1.0 / ((1.0 - xi * xi) * w)  # (25)


@njit(cache=True, nogil=True)
def u_of(k: float, p: float, l: float, eps: float) -> float:
    """u = −k P L ε with P = ψ, one joint: eqs. (26), (28)."""
    return -k * p * l * eps  # (28)


# -- the barrier's shape and its knee (nfppc-ed) ----------------------------------------------------------


@njit(cache=True, nogil=True)
def barrier_g(x: float) -> float:
    """g(ξ) = ε(ξ)/(1-ξ²) = ω L ε: the law (28) reads u = -(k ψ/ω) g(ξ)."""
    return eps_of_xi(x) / (1.0 - x * x)


@njit(cache=True, nogil=True)
def barrier_dg(x: float) -> float:
    """dg/dξ = (1 + 2ξε)/(1-ξ²)²: the law's local gain in units of k/ω²."""
    a = 1.0 - x * x
    return (1.0 + 2.0 * x * eps_of_xi(x)) / (a * a)


@njit(cache=True, nogil=True)
def barrier_d2g(x: float) -> float:
    """d²g/dξ², for the knee's Newton step."""
    a = 1.0 - x * x
    ep = eps_of_xi(x)
    return (2.0 * ep + 2.0 * x / a) / (a * a) + 4.0 * x * (1.0 + 2.0 * x * ep) / (a * a * a)


@njit(cache=True, nogil=True)
def knee(gamma: float, guess: float) -> float:
    """The ρ in [0, 1) where dg/dξ(ρ) = γ (0 when γ <= 1); Newton on ln(dg/dξ), bracketed."""
    if gamma <= 1.0:
        return 0.0
    lo, hi = 0.0, 1.0
    r = min(max(guess, 1e-6), 0.999999)
    lg = math.log(gamma)
    for _ in range(60):
        d1 = barrier_dg(r)
        h = math.log(d1) - lg
        if h > 0.0:
            hi = r
        else:
            lo = r
        if abs(h) < 1e-13:
            break
        d2 = barrier_d2g(r)
        rn = r - h * d1 / d2 if d2 > 0.0 else -1.0
        r = rn if lo < rn < hi else 0.5 * (lo + hi)
    return r


# -- the laws, one joint each -----------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def ppc_u(k: float, p: float, s: float, w: float) -> tuple[float, float, float, bool]:
    """The barrier law of tppc (ψ = 1) and of the literal nfppc on one joint: return (ξ, ε, u, singular).

    Singular when |ξ| >= 1 (or ξ is NaN): ε and u are then NaN, and the safety layer takes over.
    """
    xi = xi_of(p, s, w)  # (19), (12)
    if not (abs(xi) < 1.0):
        return xi, math.nan, math.nan, True
    eps = eps_of_xi(xi)  # (22)
    return xi, eps, u_of(k, p, L_of(xi, w), eps), False  # (25), (28)


@njit(cache=True, nogil=True)
def nfppc_window(t: float, s: float, w: float, tau: float, t_s: float, S: np.ndarray, i: int) -> int:
    """The literal NF-PPC's shift window on joint i; return event bits (EventBit).

    A window opens at t1 when the trigger holds (shift.shift_trigger) and lasts T_s; it cannot
    re-open inside itself, and re-opens at once after it while the trigger still holds.
    """
    ev = 0
    t1 = S[Mem.T1, i]
    if t1 != -math.inf and not t < t1 + t_s:  # the window [t1, t1 + T_s) is over
        t1 = -math.inf
        ev |= EventBit.SHIFT_END
    if t1 == -math.inf and shift_trigger(s, w, tau):
        t1 = t
        S[Sig.WINDOWS, i] += 1.0
        ev |= EventBit.SHIFT_START
    S[Mem.T1, i] = t1
    S[Sig.SHIFTING, i] = 0.0 if t1 == -math.inf else 1.0
    return ev


@njit(cache=True, nogil=True)
def nfppc_ed(k: float, s: float, w: float, margin: float, gain_max: float, S: np.ndarray,
             i: int) -> tuple[float, float, float, float, bool]:
    """NF-PPC-ED on joint i: return (ψ, ξ, ε, u, beyond the knee).

    The barrier on the inner envelope w_m = (1 − m)ω keeps a margin m·ω from the prescribed edge;
    beyond the knee ρ, where its local gain k g'(x)/w_m² reaches gain_max, s is shifted by
    ψ = ρ w_m/|s| (so x = |θ|/w_m = ρ) and the law continues on its tangent. ξ is the paper's θ/ω
    (12), |ξ| <= (1 − m)ρ; ε is the law's own, of θ/w_m.
    """
    wm = (1.0 - margin) * w
    gamma = gain_max * wm * wm / k  # the gain cap in units of g'
    if wm != S[Mem.W_KNEE, i]:
        S[Mem.RHO, i] = knee(gamma, S[Mem.RHO, i])
        S[Mem.W_KNEE, i] = wm
    rho = S[Mem.RHO, i]
    x = abs(s) / wm
    p = 1.0
    beyond = x > rho and (x >= 1.0 or barrier_dg(x) > gamma)
    if beyond:
        g = barrier_g(rho) + gamma * (x - rho)
        p = rho / x
        x = rho
    else:
        g = barrier_g(x)
    eps = eps_of_xi(x if s > 0.0 else -x)  # (22) of ξ_m = θ/w_m
    u = -k / wm * g if s > 0.0 else k / wm * g
    return p, xi_of(p, s, w), eps, u, beyond


@njit(cache=True, nogil=True)
def pd_u(kp: float, s: float) -> float:
    """The pd baseline: u = −K s."""
    return -kp * s


@njit(cache=True, nogil=True)
def ctc_terms(t: float, q: np.ndarray, dq: np.ndarray, q_d: np.ndarray, dq_d: np.ndarray, P: np.ndarray,
              S: np.ndarray, F: np.ndarray) -> None:
    """ctc's terms of this tick into the Work rows: q̈_d, M̂(q), the bias and v = q̈_d − Λė − K_c s."""
    reference_accel(t, P[Param.REF:Param.REF + 4], S[Work.DDQ_D])
    n = q.shape[0]
    terms(int(F[Cfg.MODEL_ID]), F[Cfg.MODEL:], q, dq, S[Work.M:Work.M + n], S[Work.H], S[Work.M + n:].T)
    for j in range(n):
        e, de, s = sliding_error(q[j], dq[j], q_d[j], dq_d[j], P[Param.LAMBDA, j])
        S[Work.V, j] = S[Work.DDQ_D, j] - P[Param.LAMBDA, j] * de - P[Param.CTC_BANDWIDTH, j] * s


@njit(cache=True, nogil=True)
def ctc_u(S: np.ndarray, i: int) -> float:
    """The ctc baseline on joint i: u = M̂(q) v + Ĉ(q, q̇)q̇ + Ĝ(q) + F̂(q̇), so nominally ṡ = −K_c s."""
    u = S[Work.H, i]
    for j in range(S.shape[1]):
        u += S[Work.M + i, j] * S[Work.V, j]
    return u


@njit(cache=True, nogil=True)
def eps_clipped(xi: float) -> float:
    """The baselines' ε for telemetry: of ξ clipped to ±XI_CLIP (they have no barrier), NaN for a NaN ξ."""
    return eps_of_xi(min(max(xi, -XI_CLIP), XI_CLIP)) if math.isfinite(xi) else math.nan


@njit(cache=True, nogil=True)
def flag_edge(was: float, now: bool, on: int, off: int) -> int:
    """`on` when a telemetry flag (was: last tick's 1.0 or 0.0) rises, `off` when it falls, else 0."""
    if now and was == 0.0:
        return on
    if not now and was != 0.0:
        return off
    return 0


# -- one step ---------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def step_kernel(t: float, q: np.ndarray, dq: np.ndarray, q_d: np.ndarray, dq_d: np.ndarray, out: np.ndarray,
                P: np.ndarray, S: np.ndarray, F: np.ndarray) -> int:
    """One control step of the law F[Cfg.LAW] for every joint; write the command into `out`, return EventBit bits."""
    law = int(F[Cfg.LAW])
    ev = 0
    if law == Law.CTC:
        ctc_terms(t, q, dq, q_d, dq_d, P, S, F)
    for i in range(q.shape[0]):
        k = P[Param.K, i]
        e, de, s = sliding_error(q[i], dq[i], q_d[i], dq_d[i], P[Param.LAMBDA, i])  # (16)
        w, dw = omega(t, P[Param.OMEGA0, i], P[Param.OMEGA_TF, i], P[Param.T_F, i])  # (18)
        p, dp = 1.0, 0.0
        if law == Law.TPPC:
            xi, eps, u, sing = ppc_u(k, p, s, w)
        elif law == Law.NFPPC:
            ev |= nfppc_window(t, s, w, P[Param.TAU, i], P[Param.T_S, i], S, i)
            if S[Mem.T1, i] != -math.inf:
                p, dp = psi(t, S[Mem.T1, i], P[Param.T_S, i])  # (7), (10)
            xi, eps, u, sing = ppc_u(k, p, s, w)
        elif law == Law.NFPPC_ED:
            p, xi, eps, u, beyond = nfppc_ed(k, s, w, P[Param.MARGIN, i], P[Param.GAIN_MAX, i], S, i)
            shift = flag_edge(S[Sig.SHIFTING, i], beyond, EventBit.SHIFT_START, EventBit.SHIFT_END)
            if shift == EventBit.SHIFT_START:
                S[Sig.WINDOWS, i] += 1.0
            ev |= shift
            S[Sig.SHIFTING, i] = 1.0 if beyond else 0.0
            sing = not math.isfinite(u)
        else:  # the baselines: no barrier, no shift; ξ = s/ω and a clipped ε for telemetry
            xi = xi_of(p, s, w)
            u = pd_u(P[Param.PD_GAIN, i], s) if law == Law.PD else ctc_u(S, i)
            eps = eps_clipped(xi)
            sing = not math.isfinite(u)  # only a non-finite input: there is no |ξ| < 1 to lose
        ev |= flag_edge(S[Sig.SINGULAR, i], sing, EventBit.SINGULAR, EventBit.SINGULAR_END)
        S[Sig.E, i] = e
        S[Sig.DE, i] = de
        S[Sig.S, i] = s
        S[Sig.OMEGA, i] = w
        S[Sig.DOMEGA, i] = dw
        S[Sig.PSI, i] = p
        S[Sig.DPSI, i] = dp
        S[Sig.XI, i] = xi
        S[Sig.EPS, i] = eps
        S[Sig.TAU_RAW, i] = u
        S[Sig.SINGULAR, i] = 1.0 if sing else 0.0
    fault = F[Run.FAULT:Run.FAULT + 1]
    ev |= divergence_watchdog(q, dq, S[Sig.S], S[Sig.OMEGA], S[Sig.TAU_RAW], P[Param.TORQUE_LIMIT],
                              F[Cfg.DIV_RATIO], int(F[Cfg.DIV_TICKS]), int(F[Cfg.SAT_TICKS]), S[Mem.N_RATIO],
                              S[Mem.N_SAT], fault, F[Run.TRIP:Run.TRIP + N_TRIP])
    ev |= apply_safety(S[Sig.TAU_RAW], S[Sig.SINGULAR], P[Param.TORQUE_LIMIT], P[Param.SAFE_TORQUE],
                       int(F[Cfg.ON_SINGULAR]), F[Cfg.LATCH] != 0.0, fault, out)
    for i in range(q.shape[0]):
        if S[Sig.SINGULAR, i] != 0.0:
            F[Run.SINGULAR_TICKS] += 1.0
            break
    if ev & EventBit.LIMITED:
        F[Run.LIMITED_TICKS] += 1.0
    F[Run.STEPS] += 1.0
    return ev


# -- the Python side --------------------------------------------------------------------------------------


def _per_joint(value: Any, n: int, name: str) -> np.ndarray:
    return np.asarray(broadcast(value, n, name))


class Controller:
    """One of the control laws for n joints, behind the safety layer.

    Parameters
    ----------
    kind : str
        "tppc", "nfppc", "nfppc-ed", "pd", "ctc" or "recommended" (rt_ctrl.kinds).
    n_joints : int
        Number of joints n.
    k : float or sequence of float
        The barrier laws' gain k, N·m·rad/s (per joint, or one for all; so are the others).
    lam : float or sequence of float
        Λ of s = ė + Λe (16), 1/s.
    omega0, omega_tf : float or sequence of float
        ω(0) and ω_Tf of the envelope (18), rad/s.
    t_f : float or sequence of float
        T_f of the envelope (18), s.
    tau : float or sequence of float
        τ of the literal NF-PPC's trigger ω − |s| <= τω (dimensionless, 0 < τ < 1).
    t_s : float or sequence of float
        T_s, the length of its shift window (7), s.
    gain_max : float or sequence of float
        NF-PPC-ED's gain cap K_max, N·m per rad/s (and pd's K by default).
    torque_limit : sequence of float, optional
        The safety layer's clip, N·m per joint (none: no clip).
    safe_torque : float or sequence of float
        The torque commanded on a fault, N·m.
    on_singular : {"zero", "hold"}
        A singular tick commands the safe torque, or holds the previous command.
    latch : bool
        The first singular tick latches the fault (safe torque from the next tick on).
    pd_gain : float or sequence of float, optional
        pd's K, N·m per rad/s (default `gain_max`).
    ctc_bandwidth : float or sequence of float
        ctc's K_c, rad/s.
    model : plant_emulator.models.Model or array_like, optional
        ctc's nominal model: a Model (the paper arm or a URDF robot with n joints), or the paper arm's
        parameter vector (plant_emulator.models.paper_2dof); default the paper's arm.
    reference : array_like, optional
        ctc's 4×n reference block (rt_ctrl.reference.Ref rows) for q̈_d (default none: q̈_d = 0).
    divergence_ratio : float
        The watchdog's limit on |s|/ω (0: off).
    divergence_ticks : int
        ... held for this many consecutive ticks (>= 1).
    saturation_ticks : int
        Ticks of a law's torque beyond `torque_limit` before the watchdog fires (0: off).
    period_ms : float
        The control period, ms: it only labels the watchdog's durations (it counts ticks).
    margin : float or sequence of float
        NF-PPC-ED's margin m: its barrier's edge is (1 − m)ω.

    Attributes
    ----------
    n : int
        Number of joints.
    kind : str
        The canonical kind name.
    e, de, s : ndarray, shape (n,)
        e = q − q_d (rad), ė (rad/s), s = ė + Λe (rad/s) of the last step (16).
    omega, domega : ndarray, shape (n,)
        ω (rad/s) and ω̇ (rad/s²) (18).
    psi, dpsi : ndarray, shape (n,)
        ψ (7) and ψ̇ (1/s) (10).
    xi, eps : ndarray, shape (n,)
        ξ = θ/ω (12) and ε (22), dimensionless.
    tau_raw : ndarray, shape (n,)
        The law's torque before the safety layer, N·m.
    singular, shifting : ndarray, shape (n,)
        Telemetry flags, 1.0 or 0.0: the joint is singular; a shift window is open (nfppc) or the
        joint is beyond its knee (nfppc-ed).
    windows : ndarray, shape (n,)
        Shift windows opened since the reset.
    flags : int
        The last step's safety.EventBit bits.
    P, S, F : ndarray
        The parameter, per-joint state and scalar blocks (rows: Param; Sig, Mem, Work; Run, Cfg).
        The arrays above are views of S: read them, never reassign them.
    model, R : ndarray
        Views of ctc's nominal model (in F) and reference block (in P).
    divergence_ratio, divergence_ticks, saturation_ticks, period_ms
        The watchdog's configuration, as given.
    """

    def __init__(self, kind: str, n_joints: int, k: Any, lam: Any, omega0: Any, omega_tf: Any, t_f: Any,
                 tau: Any, t_s: Any, gain_max: Any = 5000.0, torque_limit: Sequence[float] | None = None,
                 safe_torque: Any = 0.0, on_singular: str = "zero", latch: bool = True, pd_gain: Any = None,
                 ctc_bandwidth: Any = 100.0, model: Any = None, reference: Any = None,
                 divergence_ratio: float = 10.0, divergence_ticks: int = 50, saturation_ticks: int = 500,
                 period_ms: float = 1.0, margin: Any = 0.0) -> None:
        self.kind = canonical_kind(kind)
        self.n = int(n_joints)
        n = self.n
        P = np.zeros((N_PARAMS, n))
        for row, val in ((Param.K, k), (Param.LAMBDA, lam), (Param.OMEGA0, omega0), (Param.OMEGA_TF, omega_tf),
                         (Param.T_F, t_f), (Param.TAU, tau), (Param.T_S, t_s), (Param.GAIN_MAX, gain_max),
                         (Param.SAFE_TORQUE, safe_torque), (Param.PD_GAIN, gain_max if pd_gain is None else pd_gain),
                         (Param.CTC_BANDWIDTH, ctc_bandwidth), (Param.MARGIN, margin)):
            P[row] = _per_joint(val, n, _PARAM_NAMES[row])
        P[Param.TORQUE_LIMIT] = np.inf if not torque_limit else _per_joint(torque_limit, n, "torque_limit")
        if on_singular not in ON_SINGULAR:
            raise ValueError(f"on_singular must be one of {sorted(ON_SINGULAR)}")
        d = PAPER_2DOF_DEFAULTS
        if model is None:
            model = paper_2dof(d["m"], d["l"], d["J"], d["g"], d["friction"])
        elif not isinstance(model, Model):
            model = Model("paper-2dof", MODEL_PAPER_2DOF, 2, np.asarray(model, dtype=np.float64))
        if self.kind == "ctc" and model.n != n:
            raise ValueError(f"ctc: the nominal model {model.name} has {model.n} joints, the controller {n}")
        if int(divergence_ticks) < 1:
            raise ValueError("divergence_ticks must be >= 1")
        if reference is not None:
            P[Param.REF:Param.REF + 4] = np.array(reference, dtype=np.float64).reshape(4, n)
        self.divergence_ratio = float(divergence_ratio)
        self.divergence_ticks = int(divergence_ticks)
        self.saturation_ticks = int(saturation_ticks)
        self.period_ms = float(period_ms)
        F = np.zeros(Cfg.MODEL + model.params.shape[0])
        F[Cfg.LAW] = KINDS[self.kind]
        F[Cfg.ON_SINGULAR] = ON_SINGULAR[on_singular]
        F[Cfg.LATCH] = 1.0 if latch else 0.0
        F[Cfg.DIV_RATIO] = self.divergence_ratio
        F[Cfg.DIV_TICKS] = self.divergence_ticks
        F[Cfg.SAT_TICKS] = self.saturation_ticks
        F[Cfg.MODEL_ID] = model.model_id
        F[Cfg.MODEL:] = model.params
        self.P, self.S, self.F = P, np.zeros((state_rows(n, model.model_id), n)), F
        self.model = F[Cfg.MODEL:]  # views: ctc's nominal model and reference block
        self.R = P[Param.REF:Param.REF + 4]
        self.flags = 0
        S = self.S
        self.e, self.de, self.s = S[Sig.E], S[Sig.DE], S[Sig.S]
        self.omega, self.domega = S[Sig.OMEGA], S[Sig.DOMEGA]
        self.psi, self.dpsi, self.xi, self.eps = S[Sig.PSI], S[Sig.DPSI], S[Sig.XI], S[Sig.EPS]
        self.tau_raw, self.singular, self.shifting = S[Sig.TAU_RAW], S[Sig.SINGULAR], S[Sig.SHIFTING]
        self.windows = S[Sig.WINDOWS]
        self.reset()

    def reset(self) -> None:
        """Clear the run's state: shift windows, the knee's warm start, the fault latch, the counters.

        The configuration (P, the Cfg part of F) stays.
        """
        self.S[:] = 0.0
        self.S[Sig.PSI] = 1.0
        self.S[Mem.T1] = -np.inf
        self.S[Mem.RHO] = 0.5
        self.S[Mem.W_KNEE] = np.nan
        self.F[:Cfg.LAW] = 0.0
        self.flags = 0

    @property
    def fault(self) -> bool:
        """True once a singularity or the divergence watchdog latched the safe torque."""
        return self.F[Run.FAULT] != 0.0

    @property
    def divergence(self) -> str:
        """Why the divergence watchdog latched the fault ("ratio", "saturation", "nonfinite"), or ""."""
        reason = DivReason(int(self.F[Run.TRIP + Trip.REASON]))
        return "" if reason == DivReason.NONE else reason.name.lower()

    @property
    def divergence_joint(self) -> int:
        """The joint the divergence watchdog fired on, or -1."""
        return int(self.F[Run.TRIP + Trip.JOINT]) if self.divergence else -1

    def divergence_info(self) -> dict[str, Any]:
        """The divergence watchdog's trip, or {} while it has not fired.

        Returns
        -------
        dict
            reason (str): "ratio", "saturation" or "nonfinite"; joint (int); value (float): |s|/ω,
            the law's torque in N·m, or the non-finite q or q̇; limit (float): the ratio limit, the
            torque limit in N·m, or NaN (nonfinite); ticks (int): consecutive ticks (1 for nonfinite);
            duration_ms (float): ticks × period_ms.
        """
        reason = self.divergence
        if not reason:
            return {}
        trip = self.F[Run.TRIP:Run.TRIP + N_TRIP]
        ticks = int(trip[Trip.TICKS])
        return {"reason": reason, "joint": int(trip[Trip.JOINT]), "value": float(trip[Trip.VALUE]),
                "limit": float(trip[Trip.LIMIT]), "ticks": ticks, "duration_ms": ticks * self.period_ms}

    @property
    def singular_ticks(self) -> int:
        """Steps with a singular joint since the reset."""
        return int(self.F[Run.SINGULAR_TICKS])

    @property
    def limited_ticks(self) -> int:
        """Steps the torque limit clipped since the reset."""
        return int(self.F[Run.LIMITED_TICKS])

    @property
    def steps(self) -> int:
        """Steps since the reset."""
        return int(self.F[Run.STEPS])

    def step(self, t: float, q: np.ndarray, dq: np.ndarray, q_ref: np.ndarray, dq_ref: np.ndarray,
             out: np.ndarray) -> np.ndarray:
        """Compute the torque command of one tick; allocates nothing.

        Parameters
        ----------
        t : float
            Time since the start, s (the envelope (18) and the shift window run on it).
        q, dq : ndarray, shape (n,), float64
            Measured joint positions (rad) and velocities (rad/s).
        q_ref, dq_ref : ndarray, shape (n,), float64
            Reference q_d (rad) and q̇_d (rad/s).
        out : ndarray, shape (n,), float64
            Receives the torque command after the safety layer, N·m; holds the previous command
            (on_singular = "hold").

        Returns
        -------
        ndarray
            `out`. The tick's safety.EventBit bits are left in `flags`, its internals in the arrays.
        """
        self.flags = step_kernel(t, q, dq, q_ref, dq_ref, out, self.P, self.S, self.F)
        return out


_PARAM_NAMES = {Param.K: "k", Param.LAMBDA: "lambda", Param.OMEGA0: "omega0", Param.OMEGA_TF: "omega_tf",
                Param.T_F: "t_f", Param.TAU: "tau", Param.T_S: "t_s", Param.GAIN_MAX: "gain_max",
                Param.SAFE_TORQUE: "safe_torque", Param.PD_GAIN: "pd_gain", Param.CTC_BANDWIDTH: "ctc_bandwidth",
                Param.MARGIN: "margin"}


def make_controller(cfg: Any, n_joints: int, safety: Any = None) -> Controller:
    """Build a Controller from the config's controller section (and its safety section).

    Parameters
    ----------
    cfg : rt_ctrl.config.ControllerConfig
        kind, k, lam, omega0 (numbers: "auto" must be resolved first, rt_ctrl.sim.build_controller),
        omega_tf, t_f, tau, t_s, gain_max; optional pd_gain, ctc_bandwidth, margin, and ctc's `model`
        (the plant section's m, l, J, g, friction) and `reference` (the reference section).
    n_joints : int
        Number of joints.
    safety : rt_ctrl.config.SafetyConfig, optional
        torque_limit (N·m), safe_torque (N·m), on_singular, latch and the divergence watchdog's
        divergence_ratio, divergence_ticks, saturation_ticks, period_ms (ms); default the
        Controller's defaults.

    Returns
    -------
    Controller
    """
    omega0 = cfg.omega0
    if isinstance(omega0, str):
        raise ValueError("omega0 = 'auto' is resolved from the start state s(0): build the controller from the "
                         "whole config with rt_ctrl.sim.build_controller(cfg), or give controller.omega0 as numbers")
    kw: dict[str, Any] = {}
    if safety is not None:
        kw = dict(torque_limit=safety.torque_limit, safe_torque=safety.safe_torque,
                  on_singular=safety.on_singular, latch=safety.latch, divergence_ratio=safety.divergence_ratio,
                  divergence_ticks=safety.divergence_ticks, saturation_ticks=safety.saturation_ticks,
                  period_ms=safety.period_ms)
    # ctc: the nominal model is the plant section's arm, q̈_d comes from the reference section
    m = getattr(cfg, "model", None)
    if m is not None and "robot" in m:
        from plant_emulator.models import tree
        from plant_emulator.robots import params

        kw["model"] = tree(m["robot"], params(m["robot"], m["friction"], m["viscous"], gravity=m["g"]))
    elif m is not None:
        kw["model"] = paper_2dof(m["m"], m["l"], m["J"], m["g"], m["friction"]).params
    ref = getattr(cfg, "reference", None)
    if ref is not None:
        kw["reference"] = reference_block(ref, n_joints)
    for key in ("pd_gain", "ctc_bandwidth", "margin"):
        if getattr(cfg, key, None) is not None:
            kw[key] = getattr(cfg, key)
    return Controller(cfg.kind, n_joints, k=cfg.k, lam=cfg.lam, omega0=omega0, omega_tf=cfg.omega_tf,
                      t_f=cfg.t_f, tau=cfg.tau, t_s=cfg.t_s, gain_max=cfg.gain_max, **kw)
