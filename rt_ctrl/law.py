"""The control laws: TPPC, the paper's NF-PPC as printed, the project's NF-PPC-ED, and two baselines,
PD on s (`pd`) and computed torque with the nominal model (`ctc`).

All share one kernel; the per-tick step allocates nothing. Equation numbers are
the paper's (docs/controllers.md says where the paper needs care).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numba import njit

from plant_emulator.models import PAPER_2DOF_DEFAULTS, paper_2dof, paper_2dof_terms
from rt_ctrl.envelope import omega
from rt_ctrl.kinds import KINDS, canonical_kind
from rt_ctrl.reference import reference_accel, reference_block
from rt_ctrl.safety import (
    DIV_JOINT,
    DIV_NAMES,
    DIV_REASON,
    DIV_SATURATION,
    DIV_TICKS,
    DIV_VALUE,
    EV_LIMITED,
    EV_SHIFT_END,
    EV_SHIFT_START,
    EV_SINGULAR,
    EV_SINGULAR_END,
    ON_SINGULAR,
    apply_safety,
    divergence_watchdog,
)
from rt_ctrl.shift import psi

# Rows of the parameter block P[row, joint].
# P_PD: pd's K; P_KC: ctc's K_c; P_MARGIN: nfppc-ed's margin m (its barrier's edge is (1 - m)ω);
# P[P_REF:P_REF + 4] is ctc's reference block (rt_ctrl.reference R rows).
P_K, P_LAM, P_W0, P_WTF, P_TF, P_TAU, P_TS, P_GMAX, P_LIMIT, P_SAFE, P_PD, P_KC, P_MARGIN, P_REF = range(14)
N_PARAMS = P_REF + 4
# Rows of the internals block S[row, joint] (telemetry reads these).
# S_NRATIO, S_NSAT: the divergence watchdog's counters; ctc's work rows: S_DDQD q̈_d, S_H the nominal
# bias Ĉq̇ + Ĝ + F̂, S_V v = q̈_d − Λė − K_c s, and S[S_M:S_M + 2] M̂(q) (2 joints).
(S_E, S_DE, S_S, S_W, S_DW, S_PSI, S_DPSI, S_XI, S_EPS, S_TAURAW, S_SING, S_SHIFT, S_T1, S_RHO,
 S_WCACHE, S_WINDOWS, S_NRATIO, S_NSAT, S_DDQD, S_H, S_V, S_M) = range(22)
N_STATE = S_M + 2
# Scalar block F[...]: run state up to F_CFG (cleared by reset; F[F_DIV:F_DIV + 4] is the divergence
# watchdog's info, safety.DIV_*), then configuration: the watchdog's ratio and tick counts and
# ctc's nominal model (the plant_emulator.models.paper_2dof parameter vector).
F_FAULT, F_SING_TICKS, F_LIMIT_TICKS, F_STEPS, F_DIV = 0, 1, 2, 3, 4
F_CFG = F_DIV + 4
F_DIV_RATIO, F_DIV_TICKS, F_SAT_TICKS, F_MODEL = F_CFG, F_CFG + 1, F_CFG + 2, F_CFG + 3
N_MODEL = 9
N_SCALARS = F_MODEL + N_MODEL
# |ξ| is clipped to this for ε = atanh(ξ) in the baselines (which have no barrier): ε stays finite.
XI_CLIP = 1.0 - 1e-12
KIND_PD, KIND_CTC = KINDS["pd"], KINDS["ctc"]


@njit(cache=True, nogil=True)
def sliding_error(q: float, dq: float, q_d: float, dq_d: float, lam: float) -> tuple[float, float, float]:
    """Return (e, ė, s) with e = q - q_d and s = ė + Λe: eq. (16)."""
    e = q - q_d
    de = dq - dq_d
    return e, de, de + lam * e  # (16)


@njit(cache=True, nogil=True)
def eps_of_xi(xi: float) -> float:
    """ε(ξ) = ½ ln((1+ξ)/(1-ξ)), the inverse of R(ε) = tanh ε: eqs. (13), (21), (22)."""
    return math.atanh(xi)  # (22), same value, accurate near 0


@njit(cache=True, nogil=True)
def barrier_g(x: float) -> float:
    """g(ξ) = ε(ξ)/(1-ξ²): the law (25), (28) reads u = -(k ψ/ω) g(ξ) with P = ψ."""
    return math.atanh(x) / (1.0 - x * x)


@njit(cache=True, nogil=True)
def barrier_dg(x: float) -> float:
    """dg/dξ = (1 + 2ξε)/(1-ξ²)²: the law's local gain in units of k/ω²."""
    a = 1.0 - x * x
    return (1.0 + 2.0 * x * math.atanh(x)) / (a * a)


@njit(cache=True, nogil=True)
def knee(gamma: float, guess: float) -> float:
    """The ρ in [0, 1) where dg/dξ(ρ) = γ (0 when γ <= 1); Newton on ln(dg/dξ), bracketed."""
    if gamma <= 1.0:
        return 0.0
    lo, hi = 0.0, 1.0
    r = min(max(guess, 1e-6), 0.999999)
    lg = math.log(gamma)
    for _ in range(60):
        a = 1.0 - r * r
        ep = math.atanh(r)
        num = 1.0 + 2.0 * r * ep
        d1 = num / (a * a)
        h = math.log(d1) - lg
        if h > 0.0:
            hi = r
        else:
            lo = r
        if abs(h) < 1e-13:
            break
        d2 = (2.0 * ep + 2.0 * r / a) / (a * a) + 4.0 * r * num / (a * a * a)
        rn = r - h * d1 / d2 if d2 > 0.0 else -1.0
        r = rn if lo < rn < hi else 0.5 * (lo + hi)
    return r


@njit(cache=True, nogil=True)
def step_kernel(kind: int, policy: int, latch: bool, t: float, q: np.ndarray, dq: np.ndarray,
                q_d: np.ndarray, dq_d: np.ndarray, out: np.ndarray, P: np.ndarray, S: np.ndarray,
                F: np.ndarray) -> int:
    """One control step for every joint; writes the command into `out`, returns event bits."""
    n = q.shape[0]
    ev = 0
    if kind == KIND_CTC:
        # u = M̂(q) v + Ĉ(q, q̇)q̇ + Ĝ(q) + F̂(q̇), v = q̈_d − Λė − K_c s: nominally q̈ = v, so ṡ = −K_c s.
        reference_accel(t, P[P_REF:P_REF + 4], S[S_DDQD])
        paper_2dof_terms(F[F_MODEL:F_MODEL + N_MODEL], q, dq, S[S_M:S_M + 2], S[S_H])
        for j in range(n):
            e, de, s = sliding_error(q[j], dq[j], q_d[j], dq_d[j], P[P_LAM, j])
            S[S_V, j] = S[S_DDQD, j] - P[P_LAM, j] * de - P[P_KC, j] * s
    for i in range(n):
        k = P[P_K, i]
        e, de, s = sliding_error(q[i], dq[i], q_d[i], dq_d[i], P[P_LAM, i])
        w, dw = omega(t, P[P_W0, i], P[P_WTF, i], P[P_TF, i])  # (18)
        S[S_E, i] = e
        S[S_DE, i] = de
        S[S_S, i] = s
        S[S_W, i] = w
        S[S_DW, i] = dw
        p = 1.0
        dp = 0.0
        shifting = 0.0
        if kind == 1:
            # Paper's trigger on s: a window opens at t1 when ω - |s| <= τω; lasts T_s.
            t_s = P[P_TS, i]
            in_window = S[S_SHIFT, i] != 0.0 and t < S[S_T1, i] + t_s
            if S[S_SHIFT, i] != 0.0 and not in_window:
                S[S_SHIFT, i] = 0.0
                ev |= EV_SHIFT_END
            if not in_window and w - abs(s) <= P[P_TAU, i] * w:
                S[S_T1, i] = t
                S[S_SHIFT, i] = 1.0
                S[S_WINDOWS, i] += 1.0
                ev |= EV_SHIFT_START
            if S[S_SHIFT, i] != 0.0:
                p, dp = psi(t, S[S_T1, i], t_s)  # (7), (10)
                shifting = 1.0
        theta = p * s  # (19)
        xi = theta / w  # (12)
        if kind >= KIND_PD:  # pd, ctc
            # Baselines: no barrier, no shift (ψ = 1); ξ = s/ω and a clipped ε only for telemetry.
            if kind == KIND_PD:
                u = -P[P_PD, i] * s  # u = −K s
            else:
                u = S[S_H, i]
                for j in range(n):
                    u += S[S_M + i, j] * S[S_V, j]
            eps = eps_of_xi(min(max(xi, -XI_CLIP), XI_CLIP)) if math.isfinite(xi) else math.nan
            sing = not math.isfinite(u)  # only a non-finite input: there is no |ξ| < 1 to lose
        elif kind == 2:
            # NF-PPC-ED: the barrier on the inner envelope w_m = (1 - m)ω, which keeps a margin m·ω
            # from the prescribed edge; beyond the knee ρ where its local gain k g'(x)/w_m² reaches
            # gain_max, shift s by ψ = ρ w_m/|s| (so x = |θ|/w_m = ρ) and continue the law on its tangent.
            wm = (1.0 - P[P_MARGIN, i]) * w
            gamma = P[P_GMAX, i] * wm * wm / k
            if wm != S[S_WCACHE, i]:
                S[S_RHO, i] = knee(gamma, S[S_RHO, i])
                S[S_WCACHE, i] = wm
            rho = S[S_RHO, i]
            x = abs(s) / wm
            if x > rho and (x >= 1.0 or barrier_dg(x) > gamma):
                g = barrier_g(rho) + gamma * (x - rho)
                p = rho / x
                x = rho
                shifting = 1.0
            else:
                g = barrier_g(x)
            eps = eps_of_xi(x if s > 0.0 else -x)  # (22) of the law's own ξ_m = θ/w_m
            u = -k / wm * g if s > 0.0 else k / wm * g
            xi = p * s / w  # telemetry keeps the paper's ξ = θ/ω (12): |ξ| <= (1 - m)ρ
            was = S[S_SHIFT, i]
            if shifting != was:
                ev |= EV_SHIFT_START if shifting != 0.0 else EV_SHIFT_END
                if shifting != 0.0:
                    S[S_WINDOWS, i] += 1.0
            S[S_SHIFT, i] = shifting
            sing = not math.isfinite(u)
        else:
            sing = not (abs(xi) < 1.0)  # |ξ| >= 1, or NaN
            if sing:
                eps = math.nan
                u = math.nan
            else:
                eps = eps_of_xi(xi)  # (22)
                l_i = 1.0 / ((1.0 - xi * xi) * w)  # (25)
                u = -k * p * l_i * eps  # (26), (28) with P = ψ
        if sing and S[S_SING, i] == 0.0:
            ev |= EV_SINGULAR
        elif not sing and S[S_SING, i] != 0.0:
            ev |= EV_SINGULAR_END
        S[S_SING, i] = 1.0 if sing else 0.0
        S[S_PSI, i] = p
        S[S_DPSI, i] = dp
        S[S_XI, i] = xi
        S[S_EPS, i] = eps
        S[S_TAURAW, i] = u
    ev |= divergence_watchdog(q, dq, S[S_S], S[S_W], S[S_TAURAW], P[P_LIMIT], F[F_DIV_RATIO], int(F[F_DIV_TICKS]),
                              int(F[F_SAT_TICKS]), S[S_NRATIO], S[S_NSAT], F, F[F_DIV:F_DIV + 4])
    ev |= apply_safety(S[S_TAURAW], S[S_SING], P[P_LIMIT], P[P_SAFE], policy, latch, F, out)
    for i in range(n):
        if S[S_SING, i] != 0.0:
            F[F_SING_TICKS] += 1.0
            break
    if ev & EV_LIMITED:
        F[F_LIMIT_TICKS] += 1.0
    F[F_STEPS] += 1.0
    return ev


def _per_joint(value: Any, n: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.size == 1:
        arr = np.full(n, float(arr[0]))
    if arr.size != n:
        raise ValueError(f"{name}: expected 1 or {n} values, got {arr.size}")
    return arr


class Controller:
    """A controller for n joints; `step` allocates nothing and fills the internals arrays.

    `pd_gain` (default: gain_max) is the `pd` baseline's K; `ctc_bandwidth` K_c, `model` (the
    paper_2dof parameter vector of the nominal arm, default the paper's) and `reference` (the
    4×n block of rt_ctrl.reference, for q̈_d; default none, q̈_d = 0) serve `ctc`. The divergence
    watchdog (safety.divergence_watchdog) counts in ticks; `period_ms` only labels its events.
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
        for row, name, val in ((P_K, "k", k), (P_LAM, "lambda", lam), (P_W0, "omega0", omega0),
                               (P_WTF, "omega_tf", omega_tf), (P_TF, "t_f", t_f), (P_TAU, "tau", tau),
                               (P_TS, "t_s", t_s), (P_GMAX, "gain_max", gain_max),
                               (P_SAFE, "safe_torque", safe_torque),
                               (P_PD, "pd_gain", gain_max if pd_gain is None else pd_gain),
                               (P_KC, "ctc_bandwidth", ctc_bandwidth), (P_MARGIN, "margin", margin)):
            P[row] = _per_joint(val, n, name)
        P[P_LIMIT] = np.inf if not torque_limit else _per_joint(torque_limit, n, "torque_limit")
        if on_singular not in ON_SINGULAR:
            raise ValueError(f"on_singular must be one of {sorted(ON_SINGULAR)}")
        if self.kind == "ctc" and n != 2:
            raise ValueError("ctc: the nominal model is the paper's 2-DOF arm (2 joints)")
        if int(divergence_ticks) < 1:
            raise ValueError("divergence_ticks must be >= 1")
        if reference is not None:
            P[P_REF:P_REF + 4] = np.array(reference, dtype=np.float64).reshape(4, n)
        d = PAPER_2DOF_DEFAULTS
        self.divergence_ratio = float(divergence_ratio)
        self.divergence_ticks = int(divergence_ticks)
        self.saturation_ticks = int(saturation_ticks)
        self.period_ms = float(period_ms)
        self.F = np.zeros(N_SCALARS)
        self.F[F_DIV_RATIO] = self.divergence_ratio
        self.F[F_DIV_TICKS] = self.divergence_ticks
        self.F[F_SAT_TICKS] = self.saturation_ticks
        self.F[F_MODEL:] = (paper_2dof(d["m"], d["l"], d["J"], d["g"], d["friction"]).params if model is None
                            else np.asarray(model, dtype=np.float64))
        self.model = self.F[F_MODEL:]  # views: ctc's nominal model and reference block
        self.R = P[P_REF:P_REF + 4]
        self.P = P
        self.S = np.zeros((N_STATE, n))
        self._kind_id = KINDS[self.kind]
        self._policy = ON_SINGULAR[on_singular]
        self._latch = bool(latch)
        self.flags = 0
        # Named views for telemetry and tests (they alias S; never reassign them).
        self.e, self.de, self.s = self.S[S_E], self.S[S_DE], self.S[S_S]
        self.omega, self.domega = self.S[S_W], self.S[S_DW]
        self.psi, self.dpsi, self.xi, self.eps = self.S[S_PSI], self.S[S_DPSI], self.S[S_XI], self.S[S_EPS]
        self.tau_raw, self.singular, self.shifting = self.S[S_TAURAW], self.S[S_SING], self.S[S_SHIFT]
        self.windows = self.S[S_WINDOWS]
        self.reset()

    def reset(self) -> None:
        """Clear all state (shift windows, fault latch, counters)."""
        self.S[:] = 0.0
        self.S[S_PSI] = 1.0
        self.S[S_T1] = -np.inf
        self.S[S_RHO] = 0.5
        self.S[S_WCACHE] = np.nan
        self.F[:F_CFG] = 0.0
        self.flags = 0

    @property
    def fault(self) -> bool:
        """True once a singularity or the divergence watchdog latched the safe torque."""
        return self.F[F_FAULT] != 0.0

    @property
    def divergence(self) -> str:
        """Why the divergence watchdog latched the fault ("ratio", "saturation", "nonfinite"), or ""."""
        return DIV_NAMES.get(int(self.F[F_DIV + DIV_REASON]), "")

    @property
    def divergence_joint(self) -> int:
        return int(self.F[F_DIV + DIV_JOINT]) if self.divergence else -1

    def divergence_detail(self) -> str:
        """The divergence event's detail: which criterion fired, with its numbers."""
        why = self.divergence
        if not why:
            return ""
        v = self.F[F_DIV + DIV_VALUE]
        ticks = int(self.F[F_DIV + DIV_TICKS])
        j = self.divergence_joint
        span = f"for {ticks * self.period_ms:.4g} ms ({ticks} ticks)"
        if why == "ratio":
            return f"reason=ratio |s|/omega={v:.4g} > {self.divergence_ratio:g} {span}"
        if int(self.F[F_DIV + DIV_REASON]) == DIV_SATURATION:
            return f"reason=saturation tau_raw={v:.4g} beyond the limit {self.P[P_LIMIT, j]:g} N·m {span}"
        return f"reason=nonfinite state (q or dq = {v}) on joint {j}"

    @property
    def singular_ticks(self) -> int:
        return int(self.F[F_SING_TICKS])

    @property
    def limited_ticks(self) -> int:
        return int(self.F[F_LIMIT_TICKS])

    def step(self, t: float, q: np.ndarray, dq: np.ndarray, q_ref: np.ndarray, dq_ref: np.ndarray,
             out: np.ndarray) -> np.ndarray:
        """Compute the torque at time t into `out` (float64, length n) and return `out`.

        The event bits of this tick (safety.EV_*) are left in `self.flags`.
        """
        self.flags = step_kernel(self._kind_id, self._policy, self._latch, t, q, dq, q_ref, dq_ref, out,
                                 self.P, self.S, self.F)
        return out


def make_controller(cfg: Any, n_joints: int, safety: Any = None) -> Controller:
    """Build a Controller from a controller config (and optional safety config)."""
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
    if m is not None:
        kw["model"] = paper_2dof(m["m"], m["l"], m["J"], m["g"], m["friction"]).params
    ref = getattr(cfg, "reference", None)
    if ref is not None:
        kw["reference"] = reference_block(ref, n_joints)
    for key in ("pd_gain", "ctc_bandwidth", "margin"):
        if getattr(cfg, key, None) is not None:
            kw[key] = getattr(cfg, key)
    return Controller(cfg.kind, n_joints, k=cfg.k, lam=cfg.lam, omega0=omega0, omega_tf=cfg.omega_tf,
                      t_f=cfg.t_f, tau=cfg.tau, t_s=cfg.t_s, gain_max=cfg.gain_max, **kw)
