"""Reproduce the 7-DOF case: the Franka Panda preset (and the UR5's) under every controller.

Runs the preset, a burst, sensor noise and the robot's gravity compensation switched off, in the
ideal timing of the presets (`plant.apply_phase = 0`) and in the real-time run's
(`plant.apply_phase = 0.7`, when `rt-ctrl run`'s paced plant latches a command), with the
recommended law, TPPC (the paper's k = 2, and k = K_max·ω_Tf² per joint), the literal NF-PPC, pd
and ctc, through the lock-step simulation (rt_ctrl.sim). Prints one line per run, draws
docs/panda_*.png and writes docs/panda.md with the results tables.

    python tools/reproduce_panda.py [--duration S] [--out-dir docs] [--quick] [--json]

Needs the robots extra (`pip install 'rt-ctrl[robots]'`) and matplotlib (`pip install
'rt-ctrl[plots]'`); without matplotlib it says so in one line and exits 2 before running anything.
Joints are numbered from 0, as everywhere in rt-ctrl.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import _script  # noqa: E402

from plant_emulator import rigid, robots  # noqa: E402
from rt_ctrl import arm  # noqa: E402
from rt_ctrl.config import Config, load_config  # noqa: E402
from rt_ctrl.gains import stable_gain_limit  # noqa: E402
from rt_ctrl.run import build, build_reference  # noqa: E402
from rt_ctrl.sim import simulate  # noqa: E402
from telemetry import metrics  # noqa: E402

RUN_PHASE = 0.7  # rt.apply_phase: the paced plant of `rt-ctrl run` latches a command 0.7 of a period late
# ideal: the presets' zero-order hold; run: `rt-ctrl run`'s latch; late: every command misses that latch by one
# period (D = 1.7, the delay the gain cap is designed for: controller.design_delay = "auto")
TIMINGS = {"ideal": ["plant.apply_phase=0.0"], "run": [f"plant.apply_phase={RUN_PHASE}"],
           "late": [f"plant.apply_phase={RUN_PHASE}", "plant.delay_periods=1"]}
NOISE = ["plant.noise_q=1e-4", "plant.noise_dq=1e-3"]  # rad, rad/s: as tools/robustness.py's noise plane
BURST_AMPLITUDE = {"panda": [5.0, 5.0, 5.0, 5.0, 1.0, 1.0, 1.0]}  # N·m per joint (docs/panda.md, "Cases")
BURST_WIDTH = 0.05  # s, a half-sine as paper-case2's
BURST_AT = 0.6  # of the duration: t0 = 12 s in a 20 s run, as paper-case2
# label -> (controller kind, k from the rule K_max·ω_Tf² instead of the preset's k = 2)
CONTROLLERS = {"recommended": ("recommended", False), "tppc k=2": ("tppc", False),
               "tppc k=rule": ("tppc", True), "nfppc": ("nfppc", False), "pd": ("pd", False), "ctc": ("ctc", False)}
ALL = tuple(CONTROLLERS)
BOUNDED = ("recommended", "tppc k=rule", "pd", "ctc")  # those that hold the preset: the others already diverge
COLORS = {"recommended": "#2ca02c", "tppc k=2": "#1f77b4", "tppc k=rule": "#17becf", "nfppc": "#d62728",
          "pd": "#ff7f0e", "ctc": "#9467bd"}
STYLES = {"pd": "--"}  # pd is the recommended law after t_f: dashed, so that both show
DPI = 100


@dataclass(frozen=True)
class Case:
    """One situation of a robot: its name, the timing, the config overrides and the controllers run in it."""

    robot: str
    name: str
    timing: str
    overrides: tuple[str, ...]
    labels: tuple[str, ...]

    @property
    def key(self) -> str:
        return f"{self.robot}/{self.name}/{self.timing}"


def burst_override(robot: str, duration: float) -> str:
    """The burst case's `disturbance.burst` (a half-sine of BURST_AMPLITUDE, BURST_WIDTH wide, at BURST_AT)."""
    amp = ", ".join(f"{a:g}" for a in BURST_AMPLITUDE[robot])
    return (f"disturbance.burst=[{{t0={BURST_AT * duration:g}, width={BURST_WIDTH:g}, shape=\"half-sine\", "
            f"amplitude=[{amp}]}}]")


def cases(duration: float, quick: bool) -> list[Case]:
    """Every case: the Panda's, then the UR5's (with --quick only the Panda preset in both timings)."""
    out = [Case("panda", "preset", t, tuple(TIMINGS[t]), ALL) for t in ("ideal", "run")]
    if quick:
        return out
    out.append(Case("panda", "preset", "late", tuple(TIMINGS["late"]), BOUNDED))
    out.append(Case("panda", "noise", "run", (*TIMINGS["run"], *NOISE), BOUNDED))
    out += [Case("panda", "burst", t, (*TIMINGS[t], burst_override("panda", duration)), BOUNDED) for t in TIMINGS]
    out.append(Case("panda", "no gravity comp", "run", (*TIMINGS["run"], "plant.gravity_comp=false"),
                    ("recommended", "pd", "ctc")))
    out += [Case("ur5", "preset", t, tuple(TIMINGS[t]), ALL) for t in ("ideal", "run")]
    return out


def k_rule(robot: str) -> list[float]:
    """TPPC's k per joint with the recommended law's cap: k_i = K_max,i·ω_Tf,i², so that the barrier's
    smallest local gain after t_f, k/ω_Tf², is the cap."""
    c = load_config(robot).controller
    return [g * w * w for g, w in zip(c.gain_max, c.omega_tf)]


def load_estimate(cfg: Config) -> dict[str, list[float]]:
    """Per joint, the largest torque the reference asks of the law (N·m), over its first 20 s: the inertial
    load |M(q_d)q̈_d + C(q_d, q̇_d)q̇_d| plus friction, sampled every 2 ms; and the largest gravity torque
    (what the robot compensates)."""
    robot, n = cfg.section("plant")["model"], cfg.n
    ref = build_reference(cfg)
    coulomb, viscous = np.array(cfg.joints("plant", "friction")), np.array(cfg.joints("plant", "viscous"))
    p_free = robots.params(robot, np.zeros(n), np.zeros(n), gravity=0.0)
    p_grav = robots.params(robot, np.zeros(n), np.zeros(n))
    Z, tau, g, zero = np.zeros((n, rigid.Z_ROWS)), np.zeros(n), np.zeros(n), np.zeros(n)
    load, grav = np.zeros(n), np.zeros(n)
    for t in np.arange(0.0, 20.0, 0.002):
        q, dq = (x.copy() for x in ref.at(float(t)))
        rigid.rnea(p_free, q, dq, ref.accel(float(t)).copy(), Z, tau)
        load = np.maximum(load, np.abs(tau) + coulomb + viscous * np.abs(dq))
        rigid.rnea(p_grav, q, zero, zero, Z, g)
        grav = np.maximum(grav, np.abs(g))
    return {"load": load.tolist(), "gravity": grav.tolist()}


def robot_params(robot: str) -> dict[str, Any]:
    """What the page says of a robot's preset: limits, the α rule, the gain caps, ω_Tf and the load behind it."""
    cfg = load_config(robot)
    c = cfg.controller
    lim = arm.limits(robot)
    alpha = list(arm.alpha_auto(robot))
    diag = np.max(np.einsum("kii->ki", np.linalg.inv(arm._mass_samples(robot))), axis=0)
    p1 = arm.property1_alpha(robot)
    a_max = stable_gain_limit(1.0 + float(cfg.section("rt")["apply_phase"]))
    margin = float(cfg.section("controller")["gain_margin"])
    ref = cfg.section("reference")
    off, amp = cfg.joints("reference", "offset"), cfg.joints("reference", "amplitude")
    est = load_estimate(cfg)
    k_scalar = margin * a_max * cfg.rate_hz / p1
    return {
        "robot": robot, "label": robots.ROBOTS[robot].label, "joints": cfg.n, "urdf": robots.ROBOTS[robot].urdf,
        "effort": lim.effort.tolist(), "lower": lim.lower.tolist(), "upper": lim.upper.tolist(),
        "velocity_limit": arm.robot(robot).velocity.tolist(),
        "ref_offset": off, "ref_amplitude": amp, "ref_freq_hz": cfg.joints("reference", "freq_hz"),
        "ref_kind": ref["kind"], "friction": cfg.joints("plant", "friction"), "viscous": cfg.joints("plant", "viscous"),
        "alpha": alpha, "alpha_diag": diag.tolist(), "kappa": alpha[0] / float(diag[0]), "property1_alpha": p1,
        "a_max": a_max, "gain_margin": margin, "design_delay": 1.0 + float(cfg.section("rt")["apply_phase"]),
        "gain_max": c.gain_max, "omega_tf": c.omega_tf, "lam": c.lam, "t_f": c.t_f,
        "bound_e": [w / lam for w, lam in zip(c.omega_tf, c.lam)], "k_rule": k_rule(robot), "k": c.k,
        "gamma": [g * ((1 - c.margin) * w) ** 2 / k for g, w, k in zip(c.gain_max, c.omega_tf, c.k)],
        "load": est["load"], "gravity": est["gravity"],
        "load_ratio": [x / (g * w) for x, g, w in zip(est["load"], c.gain_max, c.omega_tf)],
        "k_scalar": k_scalar, "omega_tf_scalar": [x / k_scalar for x in est["load"]],
        "ctc_bandwidth": c.ctc_bandwidth,
    }


def run_one(case: Case, label: str, duration: float) -> tuple[dict[str, Any], np.ndarray]:
    """One run: its figures (JSON-ready) and its rows."""
    kind, rule = CONTROLLERS[label]
    over = list(case.overrides)
    if rule:
        over.append("controller.k=[" + ", ".join(repr(k) for k in k_rule(case.robot)) + "]")
    cfg = load_config(case.robot, overrides=over, controller=kind, duration=duration)
    run = build(cfg)
    t0 = time.perf_counter()
    res = simulate(run)
    wall = time.perf_counter() - t0
    rows = res.rows
    assert rows is not None
    c = cfg.controller
    env = metrics.envelope(rows)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.abs(rows["s"]) / rows["omega"]
    trk = metrics.tracking(rows, c.t_f)
    sing = metrics.singularities(rows)
    bound = [w / lam for w, lam in zip(c.omega_tf, c.lam)]
    effort = cfg.joints("plant", "torque_limit")
    tau = np.abs(rows["tau"])
    after = rows["t"] >= max(c.t_f)
    faults = [e for e in res.events if e.kind == "fault"]
    div = [e for e in res.events if e.kind == "divergence"]
    worst = int(np.argmax(env["max_ratio_s"]))
    worst_tick = int(np.nanargmax(ratio[:, worst])) if np.isfinite(ratio[:, worst]).any() else 0
    peak_tick = int(np.nanargmax(tau.max(axis=1)))
    out: dict[str, Any] = {
        "robot": case.robot, "case": case.name, "timing": case.timing, "controller": label, "kind": kind,
        "k": c.k, "ticks": res.ticks, "wall_s": round(wall, 3),
        "envelope_held": env["held"], "max_s_over_omega": env["max_ratio_s"],
        "max_s_over_omega_after_tf": [float(np.nanmax(ratio[after, i])) for i in range(cfg.n)],
        "worst_joint": worst, "worst_ratio": env["max_ratio_s"][worst], "worst_t": float(rows["t"][worst_tick]),
        "worst_dq": float(rows["dq"][worst_tick, worst]),
        "violation_ticks": env["violation_ticks"],
        "max_abs_e_after_tf": trk["max_abs_e_after_tf"], "rms_e_after_tf": trk["rms_e_after_tf"], "bound_e": bound,
        "e_within_bound": all(e <= b for e, b in zip(trk["max_abs_e_after_tf"], bound)),
        "max_abs_tau": [float(np.nanmax(tau[:, i])) for i in range(cfg.n)],
        "max_abs_tau_after_tf": [float(np.nanmax(tau[after, i])) for i in range(cfg.n)],
        "peak_tau_t": float(rows["t"][peak_tick]), "effort": effort,
        "saturated_ms": [float((tau[:, i] >= 0.999 * effort[i]).sum() * 1000.0 / cfg.rate_hz) for i in range(cfg.n)],
        "nan_torques": int((~np.isfinite(rows["tau"])).sum()),
        "first_singularity_t": sing[0]["t"] if sing else None, "singular_ticks": res.singular_ticks,
        "fault_t": faults[0].t if faults else None, "fault_cause": faults[0].cause if faults else None,
        "divergence": div[0].detail if div else None, "divergence_joint": div[0].joint if div else None,
        "joint_limit_events": sum(e.kind == "joint_limit" for e in res.events),
        "plant_nonfinite": any(e.kind == "plant_nonfinite" for e in res.events),
    }
    bursts = cfg.section("disturbance")["burst"]
    if bursts:
        b0, b_end = bursts[0]["t0"], bursts[0]["t0"] + bursts[0]["width"]
        ok, rec, singular = metrics.survives(rows, b0, b_end)
        win = (rows["t"] >= b0) & (rows["t"] <= b_end + 1.0)
        e = np.abs(rows["q"] - rows["q_ref"])
        out["burst"] = {"t0": b0, "t_end": b_end, "amplitude": bursts[0]["amplitude"], "survived": ok,
                        "recovery_s": rec, "singular": singular,
                        "max_s_over_omega": [float(np.nanmax(ratio[win, i])) for i in range(cfg.n)],
                        "max_abs_e": [float(np.nanmax(e[win, i])) for i in range(cfg.n)],
                        "max_abs_tau": [float(np.nanmax(tau[win, i])) for i in range(cfg.n)]}
    return out, rows


# ---------------------------------------------------------------- figures

def _plt() -> Any:
    from telemetry import plots

    return plots.require("the Panda figures")


def _joint_grid(n: int, title: str) -> tuple[Any, list[Any], Any]:
    """A figure of n small joint panels in two rows, the spare panel kept for the legend."""
    plt = _plt()
    cols = (n + 2) // 2
    fig, axes = plt.subplots(2, cols, figsize=(3.6 * cols, 6.6), layout="constrained")
    flat = list(axes.ravel())
    for ax in flat[n:]:
        ax.set_axis_off()
    fig.suptitle(title, fontsize=12)
    return fig, flat[:n], flat[n] if len(flat) > n else None


def _finish(fig: Any, axes: list[Any], spare: Any, out: Path, xlabel: str = "t [s]") -> Path:
    handles: dict[str, Any] = {}
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab and not lab.startswith("_"):
                handles.setdefault(lab, h)
    for ax in axes[-(len(axes) + 1) // 2:]:
        ax.set_xlabel(xlabel, fontsize=9)
    if spare is not None and handles:
        spare.legend(list(handles.values()), list(handles), loc="center", fontsize=9, frameon=False)
    fig.savefig(out, dpi=DPI)
    _plt().close(fig)
    return out


def fig_tracking(rows: np.ndarray, out: Path) -> Path:
    n = rows["q"].shape[1]
    fig, axes, spare = _joint_grid(n, "Panda, run timing: tracking q against q_d, recommended")
    for j, ax in enumerate(axes):
        ax.plot(rows["t"], rows["q_ref"][:, j], "k--", lw=1, label="q_d (reference)")
        ax.plot(rows["t"], rows["q"][:, j], color=COLORS["recommended"], lw=1.1, label="q (recommended)")
        ax.set_title(f"joint {j} [rad]", fontsize=10)
    return _finish(fig, axes, spare, out)


def fig_error(runs: dict[str, np.ndarray], bound: list[float], out: Path, title: str, after: float | None) -> Path:
    """e per joint against ±ω_Tf/Λ; with `after` (s) the panels are scaled to t ≥ after (the transient runs off)."""
    n = len(bound)
    fig, axes, spare = _joint_grid(n, title)
    for j, ax in enumerate(axes):
        top = bound[j]
        for label, rows in runs.items():
            e = rows["q"][:, j] - rows["q_ref"][:, j]
            ax.plot(rows["t"], e * 1e3, color=COLORS[label], ls=STYLES.get(label, "-"), lw=0.9, label=label)
            top = max(top, float(np.nanmax(np.abs(e[rows["t"] >= (after or 0.0)]))))
        ax.axhline(bound[j] * 1e3, color="k", ls=":", lw=1, label="±ω_Tf/Λ")
        ax.axhline(-bound[j] * 1e3, color="k", ls=":", lw=1)
        if after is not None:
            ax.set_ylim(-1.5 * top * 1e3, 1.5 * top * 1e3)
        ax.set_title(f"joint {j}: e [mrad]", fontsize=10)
    return _finish(fig, axes, spare, out)


def fig_envelope(runs: dict[str, np.ndarray], omega_tf: list[float], out: Path) -> Path:
    n = len(omega_tf)
    fig, axes, spare = _joint_grid(n, "Panda, run timing: s inside ±ω (symlog: linear within ±ω_Tf)")
    first = next(iter(runs.values()))
    for j, ax in enumerate(axes):
        ax.fill_between(first["t"], -first["omega"][:, j], first["omega"][:, j], color="0.85", label="±ω")
        for label, rows in runs.items():
            ax.plot(rows["t"], rows["s"][:, j], color=COLORS[label], lw=0.8, label=f"s ({label})")
        ax.set_yscale("symlog", linthresh=omega_tf[j])
        w0 = float(first["omega"][0, j])
        ax.set_ylim(-1.3 * w0, 1.3 * w0)
        ax.set_title(f"joint {j}: s [rad/s], ω_Tf = {omega_tf[j]:g}", fontsize=10)
    return _finish(fig, axes, spare, out)


def fig_torque(runs: dict[str, np.ndarray], effort: list[float], out: Path) -> Path:
    n = len(effort)
    fig, axes, spare = _joint_grid(n, "Panda, run timing: torque τ against the URDF effort limit (symlog)")
    for j, ax in enumerate(axes):
        for label, rows in runs.items():
            ax.plot(rows["t"], rows["tau"][:, j], color=COLORS[label], ls=STYLES.get(label, "-"), lw=0.7, label=label)
        ax.axhline(effort[j], color="r", ls="--", lw=1, label="effort limit")
        ax.axhline(-effort[j], color="r", ls="--", lw=1)
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_ylim(-1.4 * effort[j], 1.4 * effort[j])
        ax.set_title(f"joint {j}: τ [N·m], limit {effort[j]:g}", fontsize=10)
    return _finish(fig, axes, spare, out)


def fig_burst(runs: dict[str, np.ndarray], burst: dict[str, Any], omega_tf: list[float], out: Path) -> Path:
    n = len(omega_tf)
    t0, t1 = burst["t0"], burst["t_end"]
    amp = ", ".join(f"{a:g}" for a in burst["amplitude"])
    fig, axes, spare = _joint_grid(n, f"Panda, run timing: s against ±ω around the burst (half-sine, "
                                      f"{(t1 - t0) * 1e3:.0f} ms, [{amp}] N·m)")
    for j, ax in enumerate(axes):
        top = omega_tf[j]
        for label, rows in runs.items():
            m = (rows["t"] >= t0 - 0.1) & (rows["t"] <= t1 + 0.5)
            ax.plot(rows["t"][m], rows["s"][m, j], color=COLORS[label], ls=STYLES.get(label, "-"), lw=1, label=label)
            if not rows["singular"][m].any():
                top = max(top, float(np.nanmax(np.abs(rows["s"][m, j]))))
        first = next(iter(runs.values()))
        ax.fill_between(first["t"], -first["omega"][:, j], first["omega"][:, j], color="0.85", label="±ω", zorder=0)
        ax.axvspan(t0, t1, color="#ffdd99", alpha=0.5, label="burst")
        ax.set_xlim(t0 - 0.1, t1 + 0.5)
        ax.set_ylim(-1.15 * top, 1.15 * top)
        ax.set_title(f"joint {j}: s [rad/s]", fontsize=10)
    return _finish(fig, axes, spare, out)


def fig_tppc(runs: dict[str, np.ndarray], bound: list[float], out: Path) -> Path:
    """TPPC (k = 2, k by the rule) beside the recommended law: |s|/ω and |e|/(ω_Tf/Λ) of every joint."""
    plt = _plt()
    fig, axes = plt.subplots(2, len(runs), figsize=(4.8 * len(runs), 6.6), sharex=True, sharey="row",
                             layout="constrained", squeeze=False)
    cmap = plt.get_cmap("tab10")
    for c, (label, rows) in enumerate(runs.items()):
        with np.errstate(invalid="ignore", divide="ignore"):
            r = np.abs(rows["s"]) / rows["omega"]
        e = np.abs(rows["q"] - rows["q_ref"]) / np.asarray(bound)
        for j in range(r.shape[1]):
            axes[0, c].semilogy(rows["t"], np.maximum(r[:, j], 1e-4), color=cmap(j), lw=0.7, label=f"joint {j}")
            axes[1, c].semilogy(rows["t"], np.maximum(e[:, j], 1e-4), color=cmap(j), lw=0.7)
        axes[0, c].axhline(1.0, color="k", ls="--", lw=1)
        axes[1, c].axhline(1.0, color="k", ls="--", lw=1)
        axes[0, c].set_title(label, color=COLORS[label], fontsize=11)
        axes[1, c].set_xlabel("t [s]")
        for ax in axes[:, c]:
            ax.grid(alpha=0.3)
            ax.set_ylim(1e-3, 1e3)
    axes[0, 0].set_ylabel("|s|/ω  (> 1: outside the envelope)")
    axes[1, 0].set_ylabel("|e|/(ω_Tf/Λ)  (the bound after t_f: 1)")
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="outside lower center", ncols=7, fontsize=9,
               frameon=False)
    fig.suptitle("Panda, run timing: TPPC with the paper's k = 2 and with k = K_max·ω_Tf², and the recommended law",
                 fontsize=12)
    fig.savefig(out, dpi=DPI)
    plt.close(fig)
    return out


def figures(kept: dict[tuple[str, str], np.ndarray], results: list[dict[str, Any]], par: dict[str, Any],
            out: Path) -> list[Path]:
    """The PNGs of the Panda's run-timing cases that ran (all of them without --quick)."""
    def pick(case: str, labels: Iterable[str]) -> dict[str, np.ndarray]:
        return {lab: kept[(f"panda/{case}/run", lab)] for lab in labels if (f"panda/{case}/run", lab) in kept}

    figs = []
    pre = pick("preset", ALL)
    if "recommended" in pre:
        figs.append(fig_tracking(pre["recommended"], out / "panda_tracking.png"))
        figs.append(fig_error(pick("preset", ("pd", "ctc", "tppc k=rule", "recommended")), par["bound_e"],
                              out / "panda_error.png", "Panda, run timing: error e = q − q_d against ±ω_Tf/Λ "
                              "(scaled to t ≥ t_f)", max(par["t_f"])))
        figs.append(fig_envelope(pick("preset", ("tppc k=rule", "recommended")), par["omega_tf"],
                                 out / "panda_envelope.png"))
        figs.append(fig_torque(pick("preset", ("ctc", "pd", "recommended")), par["effort"], out / "panda_torque.png"))
        figs.append(fig_tppc(pick("preset", ("tppc k=2", "tppc k=rule", "recommended")), par["bound_e"],
                             out / "panda_tppc_vs_recommended.png"))
    bur = pick("burst", ("pd", "ctc", "tppc k=rule", "recommended"))
    if bur:
        burst = next(r["burst"] for r in results if r["case"] == "burst" and r["timing"] == "run")
        figs.append(fig_burst(bur, burst, par["omega_tf"], out / "panda_burst.png"))
    grav = pick("no gravity comp", ("pd", "ctc", "recommended"))
    if grav:
        figs.append(fig_error(grav, par["bound_e"], out / "panda_no_gravity_comp.png",
                              "Panda, run timing, no gravity compensation by the robot: e = q − q_d", None))
    return figs


# ---------------------------------------------------------------- the page

def _g(v: float | None, digits: int = 3) -> str:
    if v is None:
        return "—"
    if not np.isfinite(v):
        return "inf"
    return "0" if abs(v) < 1e-9 else f"{v:.{digits}g}"


def _list(v: Iterable[float], digits: int = 3) -> str:
    return ", ".join(_g(x, digits) for x in v)


def _worst(values: list[float], scale: list[float] | None = None) -> tuple[int, float]:
    r = [v / s for v, s in zip(values, scale)] if scale else list(values)
    j = int(np.nanargmax(r))
    return j, r[j]


def _status(r: dict[str, Any]) -> str:
    bits = []
    if r["first_singularity_t"] is not None:
        bits.append(f"singular {r['first_singularity_t']:.3f}")
    if r["fault_t"] is not None:
        bits.append(f"fault {r['fault_t']:.3f} ({r['fault_cause']})")
    if r["joint_limit_events"]:
        bits.append(f"{r['joint_limit_events']} joint-limit exits")
    if r["plant_nonfinite"] or r["nan_torques"]:
        bits.append("NON-FINITE")
    return "; ".join(bits) or "—"


def results_table(results: list[dict[str, Any]]) -> list[str]:
    """One line per run: envelope, tracking, torque, failures (the worst joint of each, its index in brackets)."""
    lines = ["| case | timing | controller | \\|s\\| < ω held | max \\|s\\|/ω, worst joint | max \\|e\\| after t_f "
             "÷ ω_Tf/Λ, worst | RMS e after t_f [mrad], worst | max \\|τ\\| of the limit [N·m], worst share "
             "| at the limit [ms] | singularity / fault [s] | burst |", "|" + "---|" * 11]
    for r in results:
        js, vs = r["worst_joint"], r["worst_ratio"]
        je, ve = _worst(r["max_abs_e_after_tf"], r["bound_e"])
        jr, vr = _worst(r["rms_e_after_tf"])
        jt, _ = _worst(r["max_abs_tau"], r["effort"])
        b = r.get("burst")
        rec = "—" if b is None else _burst_state(r).replace("back inside ±ω ", "").replace(" after the burst", "")
        lines.append(f"| {r['case']} | {r['timing']} | {r['controller']} | {'yes' if r['envelope_held'] else '**no**'} "
                     f"| {_g(vs)} ({js}) | {_g(ve)} ({je}) | {_g(vr * 1e3)} ({jr}) | {_g(r['max_abs_tau'][jt])} of "
                     f"{_g(r['effort'][jt])} ({jt}) | {_g(sum(r['saturated_ms']))} "
                     f"| {_status(r)} | {rec} |")
    return lines


def params_table(p: dict[str, Any]) -> list[str]:
    n = p["joints"]
    rows = [("URDF limits [rad]", [f"{lo:.3g} … {hi:.3g}" for lo, hi in zip(p["lower"], p["upper"])]),
            ("reference q_d [rad]",
             [f"{o - a:.3g} … {o + a:.3g}" for o, a in zip(p["ref_offset"], p["ref_amplitude"])]),
            ("reference f [Hz]", [f"{f:g}" for f in p["ref_freq_hz"]]),
            ("effort limit [N·m]", [f"{x:g}" for x in p["effort"]]),
            ("max gravity torque [N·m] (compensated)", [_g(x) for x in p["gravity"]]),
            ("α_i [1/(kg·m²)]", [_g(x) for x in p["alpha"]]),
            ("K_max,i [N·m·s/rad]", [_g(x) for x in p["gain_max"]]),
            ("load: max \\|M q̈_d + C q̇_d + F\\| [N·m]", [_g(x) for x in p["load"]]),
            ("ω_Tf,i [rad/s]", [f"{x:g}" for x in p["omega_tf"]]),
            ("load ÷ (K_max,i·ω_Tf,i)", [_g(x, 2) for x in p["load_ratio"]]),
            ("ω_Tf,i/Λ [mrad]", [_g(x * 1e3) for x in p["bound_e"]]),
            ("TPPC k by the rule, K_max,i·ω_Tf,i²", [_g(x) for x in p["k_rule"]])]
    out = ["| joint | " + " | ".join(str(j) for j in range(n)) + " |", "|---|" + "---|" * n]
    out += [f"| {name} | " + " | ".join(v) + " |" for name, v in rows]
    return out


def per_joint_table(results: list[dict[str, Any]], robot: str, case: str, timing: str,
                    labels: Iterable[str]) -> list[str]:
    got = [r for r in results
           if (r["robot"], r["case"], r["timing"]) == (robot, case, timing) and r["controller"] in labels]
    if not got:
        return []
    n = len(got[0]["effort"])
    out = ["| quantity | controller | " + " | ".join(str(j) for j in range(n)) + " |", "|---|---|" + "---|" * n]
    for key, name, scale in (("max_s_over_omega", "max \\|s\\|/ω", 1.0),
                             ("max_s_over_omega_after_tf", "max \\|s\\|/ω after t_f", 1.0),
                             ("max_abs_e_after_tf", "max \\|e\\| after t_f [mrad]", 1e3),
                             ("max_abs_tau", "max \\|τ\\| [N·m]", 1.0),
                             ("max_abs_tau_after_tf", "max \\|τ\\| after t_f [N·m]", 1.0)):
        for r in got:
            out.append(f"| {name} | {r['controller']} | " + " | ".join(_g(v * scale) for v in r[key]) + " |")
    return out


def _get(results: list[dict[str, Any]], robot: str, case: str, timing: str, label: str) -> dict[str, Any] | None:
    return next((r for r in results if (r["robot"], r["case"], r["timing"], r["controller"]) ==
                 (robot, case, timing, label)), None)


def _burst_state(r: dict[str, Any]) -> str:
    b = r["burst"]
    if r["first_singularity_t"] is not None and r["first_singularity_t"] < b["t0"]:
        return f"singular at {r['first_singularity_t']:.3f} s, before the burst"
    if b["singular"]:
        return "a singularity"
    if max(b["max_s_over_omega"]) < 1.0:
        return "stays inside ±ω"
    if not np.isfinite(b["recovery_s"]):
        return "not back inside ±ω"
    if b["recovery_s"] == 0.0:
        return "back inside ±ω before the burst ends"
    return f"back inside ±ω {b['recovery_s'] * 1e3:.0f} ms after the burst"


def _runs(results: list[dict[str, Any]], robot: str, pairs: Iterable[tuple[str, str]], label: str) -> list[dict]:
    return [r for r in (_get(results, robot, c, t, label) for c, t in pairs) if r is not None]


def _held(r: dict[str, Any]) -> str:
    return (f"{r['case']}/{r['timing']}: {'held' if r['envelope_held'] else 'NOT held'}, max |s|/ω "
            f"{_g(r['worst_ratio'])} (joint {r['worst_joint']})"
            + ("" if r["e_within_bound"] else ", |e| after t_f BEYOND ω_Tf/Λ")
            + ("" if _status(r) == "—" else f", {_status(r)}"))


def findings(results: list[dict[str, Any]], p: dict[str, Any]) -> list[str]:
    """The prose under the Panda's tables, from this run's numbers."""
    out = []
    plain = [("preset", "ideal"), ("preset", "run"), ("preset", "late"), ("noise", "run")]
    rec = _runs(results, "panda", plain, "recommended")
    ok = all(r["envelope_held"] and r["e_within_bound"] for r in rec)
    rec_run = _get(results, "panda", "preset", "run", "recommended")
    out.append("- **The recommended law (NF-PPC-ED) — " + ("holds" if ok else "does NOT hold everywhere")
               + " without a burst, |e| within ω_Tf/Λ after t_f" * ok + ".** " + "; ".join(_held(r) for r in rec)
               + (". After t_f its knee is at 0 on every joint (γ = K_max·((1 − m)ω_Tf)²/k = "
                  f"[{_list(p['gamma'], 2)}] ≤ 1), so it is exactly the `pd` law with K = K_max: their rows agree "
                  "after t_f, and the barrier only shapes the first t_f = 2 s." if max(p["gamma"]) <= 1 else
                  f". After t_f γ = [{_list(p['gamma'], 2)}]: where it exceeds 1 the knee is above 0.")
               + (" The steady |s|/ω after t_f (run timing: "
                  f"[{_list(rec_run['max_s_over_omega_after_tf'], 2)}]) is of the order the load estimate "
                  f"predicts ([{_list(p['load_ratio'], 2)}]); it is an estimate, not a bound." if rec_run else ""))
    over = [2.0 / w ** 2 / (g / p["gain_margin"]) for w, g in zip(p["omega_tf"], p["gain_max"])]
    bad = _runs(results, "panda", [("preset", t) for t in TIMINGS], "tppc k=2") + _runs(
        results, "panda", [("preset", t) for t in TIMINGS], "nfppc")
    if bad:
        fails = all(not r["envelope_held"] for r in bad)
        out.append("- **TPPC and the literal NF-PPC with the paper's k = 2 — " + ("fail" if fails else
                                                                                 "do not always fail") + ".** "
                   + "; ".join(f"{r['controller']}, {_held(r)}" for r in bad)
                   + ". The mechanism is the gain, not the envelope: the barrier's local gain at ξ = 0 is k/ω², "
                   "which grows as ω shrinks; at ω_Tf it would be [" + _list(over) + "] × the largest gain the "
                   "sampled loop with this delay takes, a_max/(α_i·dt) = K_max,i/gain_margin"
                   + (" — above it on every joint" if min(over) > 1 else "") + ". So before t_f each period "
                   "overshoots, s grows and ξ jumps past ±1 between samples. k = 2 was sized for the paper's arm "
                   "(link inertias of 5 kg·m²), not for the Panda's links; the literal NF-PPC has TPPC's law until a "
                   "shift window opens, so it fails the same way.")
    rule = _runs(results, "panda", plain, "tppc k=rule")
    if rule:
        held = [r for r in rule if r["envelope_held"]]
        late = [r for r in rule if r["timing"] == "late"]
        out.append("- **TPPC with k_i = K_max,i·ω_Tf,i² — " + ("holds" if len(held) == len(rule) else
                                                                "holds only in some timings") + ".** "
                   + "; ".join(_held(r) for r in rule)
                   + ". Its gain at ξ = 0 after t_f is the cap, and above it wherever ξ ≠ 0 (the barrier's gain "
                   "grows like 1/(1 − ξ²)²): tighter than the recommended law after t_f (max |s|/ω after t_f "
                   f"{_g(max(rule[0]['max_s_over_omega_after_tf']))} against "
                   f"{_g(max(rec[0]['max_s_over_omega_after_tf']))}, ideal timing), closer to the edge in the "
                   "transient, where its gain k/ω² is small while ω is large."
                   + (" With one more period of delay (`late`: every command misses its latch, the delay the cap is "
                      f"designed for) it fails at t = {_g(late[0]['first_singularity_t'] or late[0]['fault_t'], 3)} s: "
                      "in the transient it rides near the edge, where its barrier's gain is many times the cap, and "
                      "this loop no longer takes it." if late and not late[0]["envelope_held"] else ""))
    ctc = _runs(results, "panda", [("preset", "run")], "ctc")
    if ctc and rec_run:
        r = ctc[0]
        js, share = _worst(r["max_abs_tau"], r["effort"])
        out.append(f"- **ctc (computed torque with the URDF model, K_c = {_g(p['ctc_bandwidth'][0])} rad/s)** tracks "
                   f"tightest (RMS e after t_f ≤ {_g(max(r['rms_e_after_tf']) * 1e3)} mrad against "
                   f"{_g(max(rec_run['rms_e_after_tf']) * 1e3)} for the recommended law, run timing) but starts with "
                   f"the largest torques, [{_list(r['max_abs_tau'], 2)}] N·m per joint, the largest at "
                   f"t = {r['peak_tau_t']:.3f} s (it answers the initial s(0) = −q̇_d(0) at once, τ ≈ M·K_c·s), "
                   f"against at most {_g(max(rec_run['max_abs_tau']))} N·m for the recommended law. Its largest share "
                   f"of a limit is {_g(share, 2)} (joint {js}'s {_g(r['effort'][js])} N·m). Its largest |s|/ω, "
                   f"{_g(r['worst_ratio'])} on joint {r['worst_joint']}, is at t = {r['worst_t']:.3f} s"
                   + (", where that joint has stopped (q̇ ≈ 0) at a reversal of the reference: Coulomb friction holds "
                      "it until ctc's friction term, which follows the measured q̇'s sign, turns over. Its margin "
                      "rests on its friction model." if r["worst_t"] > max(p["t_f"]) and abs(r["worst_dq"]) < 0.01
                      else ".") + " It needs the model; the others do not.")
    bur = [r for t in TIMINGS for lab in BOUNDED for r in _runs(results, "panda", [("burst", t)], lab)]
    if bur:
        amp = bur[0]["burst"]["amplitude"]
        parts = [f"{r['controller']} ({r['timing']}): max |s|/ω {_g(max(r['burst']['max_s_over_omega']))} "
                 f"(joint {int(np.argmax(r['burst']['max_s_over_omega']))}), {_burst_state(r)}"
                 for r in bur]
        sing = [r for r in bur if r["burst"]["singular"]]
        left = [r for r in bur if not r["burst"]["singular"] and max(r["burst"]["max_s_over_omega"]) >= 1.0
                and np.isfinite(r["burst"]["recovery_s"])]
        out.append(f"- **The burst ([{_list(amp, 2)}] N·m, half-sine, {BURST_WIDTH * 1e3:.0f} ms).** "
                   + "; ".join(parts) + ". A law whose gain is capped cannot hold ±ω_Tf against a disturbance "
                   f"above K_max·ω_Tf ([{_list([g * w for g, w in zip(p['gain_max'], p['omega_tf'])], 2)}] N·m "
                   "here). Out of the envelope during the burst, without a singularity, and back: "
                   + (", ".join(sorted({r["controller"] for r in left})) or "none") + "; singular: "
                   + (", ".join(sorted({f"{r['controller']} ({r['timing']})" for r in sing})) or "none")
                   + ". The recommended law's guarantee is the first, in every timing. TPPC with the rule's k "
                   "rejects the burst better where the loop still takes its barrier's gain above the cap; the price "
                   "is that the loop must take it (its `late` rows).")
    gpair = [("no gravity comp", "run")]
    grav = [r for lab in ("recommended", "pd", "ctc") for r in _runs(results, "panda", gpair, lab)]
    if grav:
        parts = []
        for r in grav:
            je, ve = _worst(r["max_abs_e_after_tf"], r["bound_e"])
            parts.append(f"{r['controller']}, {_held(r)} (max |e| after t_f {_g(ve)} × ω_Tf/Λ, joint {je})")
        load = [gr / (g * w) for gr, g, w in zip(p["gravity"], p["gain_max"], p["omega_tf"])]
        out.append("- **No gravity compensation by the robot (`plant.gravity_comp = false`).** " + "; ".join(parts)
                   + f". Gravity asks up to [{_list(p['gravity'], 2)}] N·m of the joints along the reference; a "
                   "model-free law with its gain capped at K_max holds that only with |s| ≈ G/K_max, "
                   f"[{_list(load, 2)}] × ω_Tf. The torque is far from the limits (at most "
                   f"{_g(max(grav[0]['max_abs_tau']))} N·m): it is the gain cap, not the actuator, that leaves the "
                   "error. The envelopes were chosen for a compensated robot, and "
                   "no choice of ω_Tf makes the capped law both tight and gravity-proof. ctc, whose model then "
                   "includes gravity (the config gives it plant.g when the robot does not compensate), "
                   + ("is unaffected." if grav[-1]["controller"] == "ctc" and grav[-1]["envelope_held"] else
                      "is affected too."))
    return out


def ur5_findings(ur5: list[dict[str, Any]]) -> list[str]:
    """One line per UR5 controller: where it holds."""
    out = []
    for label in ALL:
        got = [r for r in ur5 if r["controller"] == label]
        if got:
            timing = {r["timing"]: r["envelope_held"] for r in got}
            only = " — **only in ideal timing**" if timing.get("ideal") and timing.get("run") is False else ""
            out.append(f"- {label}{only}: " + "; ".join(_held(r) for r in got) + ".")
    return out + [""]


def write_md(results: list[dict[str, Any]], params: dict[str, dict[str, Any]], out: Path, cmd: str,
             duration: float) -> Path:
    p = params["panda"]
    panda = [r for r in results if r["robot"] == "panda"]
    ur5 = [r for r in results if r["robot"] == "ur5"]
    lines = [
        "# The 7-DOF case: the Franka Panda (and the UR5)",
        "",
        f"Generated by `{cmd}` ({duration:g} s runs through the lock-step simulation, all figures from this run; "
        "`--json` prints them). The paper's 2-DOF case is in `docs/reproduction.md`.",
        "",
        "## The presets",
        "",
        f"`panda` is the {p['label']}; `ur5` the Universal Robots UR5, 6 joints (`rt-ctrl presets` lists them; "
        "`rt-ctrl sim --preset panda`). Both come from the URDFs of the `example-robot-data` package, read by "
        "pinocchio (the Panda's from `panda_description/urdf/panda.urdf`, its two finger joints locked and "
        "their links' inertia lumped into the hand). They need the robots extra: `pip install 'rt-ctrl[robots]'`. "
        "The plant steps the URDF's rigid-body model (ABA inside the RK4 kernel, 10 substeps per 1 ms period; "
        "ABA, RNEA and CRBA are checked against pinocchio's in the tests).",
        "",
        "- **Gravity is compensated by the robot** (`plant.gravity_comp = true`), as the Panda's torque interface "
        "does: libfranka's commanded torque excludes gravity, the robot adds its own model's G(q). So the "
        "controller commands torque on top of that, and ctc's nominal model leaves gravity out. The robot's "
        "model is the URDF's own: with an unknown payload (`plant.mass_scale`) the compensation is off by the "
        f"payload's share. Without it (the case below) gravity asks up to {_g(max(p['gravity']))} N·m of joint "
        f"{int(np.argmax(p['gravity']))}.",
        f"- **Friction is assumed**: the URDF gives none. Each joint has Coulomb {_g(p['friction'][0])} N·m and "
        f"viscous {_g(p['viscous'][0])} N·m·s/rad (`plant.friction`, `plant.viscous`), of the order published "
        "identifications of the Panda's joints report (up to about 1 N·m of Coulomb friction); the model-free laws "
        "do not know it, ctc's model does (it is the config's).",
        "- **Effort limits** are the URDF's: " + ", ".join(f"{x:g}" for x in p["effort"]) + " N·m, both the "
        "actuator's limit in the plant and the controller's clip (`plant.torque_limit`, `safety.torque_limit`).",
        "- **The reference** is a sinusoid per joint about the home posture, its offset ± amplitude inside the URDF's "
        "joint limits (the config is refused otherwise); q(0) is the home posture, so e(0) = 0 but s(0) = −q̇_d(0).",
        "",
        "Per joint (Panda):",
        "",
        *params_table(p),
        "",
        "**The α rule and the gain cap.** The recommended law caps its local gain at "
        "K_max,i = gain_margin·a_max(D)/(α_i·dt) (`controller.gain_max = \"auto\"`, docs/controllers.md): "
        f"here {_g(p['gain_margin'])} · {_g(p['a_max'])} / (α_i · 1 ms), a_max for the designed delay "
        f"D = {_g(p['design_delay'])} periods (the run's 0.7-period latch plus one period for a missed latch). "
        "The paper's Property 1 bounds ‖M⁻¹‖ by one scalar; over the Panda's workspace (2048 postures inside the "
        "limits plus home) that is 1/min λ_min(M) = "
        f"`rt_ctrl.arm.property1_alpha(\"panda\")` = {_g(p['property1_alpha'])} 1/(kg·m²), which would give every "
        f"joint K = {_g(p['k_scalar'])} N·m·s/rad and force ω_Tf,i ≥ load/K = "
        f"[{_list(p['omega_tf_scalar'], 2)}] rad/s. With `alpha = \"auto\"` each joint gets its own "
        "α_i = κ·max_q (M⁻¹)_ii over the same samples, where κ = max_q ρ(M⁻¹ diag(1/max (M⁻¹)_ii)) = "
        f"{_g(p['kappa'])} keeps the coupled loop's spectral radius of dt·M⁻¹K within the same bound as each "
        f"diagonal (without κ the gains K_i = c/max (M⁻¹)_ii would together be {_g(p['kappa'])} × too stiff). The "
        f"caps are then [{_list([g / p['k_scalar'] for g in p['gain_max']], 2)}] × the scalar bound's; where "
        "α_i exceeds the scalar bound (joints "
        f"{', '.join(str(j) for j, x in enumerate(p['alpha']) if x > p['property1_alpha']) or 'none'}) it is κ "
        "that does: the per-joint rule is stricter there.",
        "",
        "**Why ω_Tf differs per joint.** A model-free law's torque is bounded by about K_max·|s|: the recommended "
        "law's local gain never exceeds K_max (and after t_f it is exactly a PD with K_max on every joint here), "
        "TPPC with the rule's k is at K_max at ξ = 0. To keep |s| < ω_Tf the joint's load — friction plus "
        "the inertial torque the reference asks, gravity being compensated — must be below K_max,i·ω_Tf,i: "
        "ω_Tf,i > load_i/K_max,i. The row \"load ÷ (K_max,i·ω_Tf,i)\" is that ratio for the preset's ω_Tf "
        "(below 1 on every joint: the steady |s|/ω the choice predicts, measured below); its tracking bound is "
        f"|e| ≤ ω_Tf,i/Λ after t_f. Joint {int(np.argmax(p['gain_max']))} has the largest cap and gets the "
        f"tightest envelope, joint {int(np.argmin(p['gain_max']))} the smallest cap and the widest.",
        "",
        "## Cases and controllers",
        "",
        "Timings: **ideal** (`plant.apply_phase = 0`, the preset's, as the paper's zero-order hold); **run** "
        f"(`plant.apply_phase = {RUN_PHASE}`: a command acts 0.7 of a period after the state it answers, which is "
        "what the paced plant of `rt-ctrl run` does, `rt.apply_phase`; docs/config.md, \"Timing and sensors\"); "
        "and **late** (`plant.apply_phase = 0.7, plant.delay_periods = 1`: every command misses that latch and acts "
        "a period later, D = 1.7 periods, the worst case the gain cap is designed for). A claim below holds in run "
        "timing or it is not claimed.",
        "",
        "- **preset**: the `panda` preset, no disturbance (ideal, run; late for the controllers that hold it).",
        "- **noise** (run timing): measurement noise σ_q = 10⁻⁴ rad, σ_q̇ = 10⁻³ rad/s (`plant.noise_q`, "
        "`plant.noise_dq`), as the robustness map's noise plane.",
        f"- **burst**: a half-sine of [{_list(BURST_AMPLITUDE['panda'], 2)}] N·m, {BURST_WIDTH * 1e3:.0f} ms wide, "
        f"at t = {BURST_AT * duration:g} s (as `paper-case2`'s). The amplitudes are a light knock on the arm: "
        f"{100 * 5 / p['effort'][0]:.0f} % of the big joints' limit and {100 * 1 / p['effort'][4]:.0f} % of the "
        "wrist's, so it is not the actuators' limit that is tested. They are above what the capped gain applies at "
        f"the envelope's edge, K_max,i·ω_Tf,i = [{_list([g * w for g, w in zip(p['gain_max'], p['omega_tf'])], 2)}] "
        "N·m, on most joints: as in the paper's case 2, the question is whether a law survives a burst it cannot "
        "hold inside ±ω, without a singularity, and comes back.",
        "- **no gravity comp** (run timing): `plant.gravity_comp = false`, gravity acting with nobody compensating "
        "it (ctc's model then includes gravity: the config gives it plant.g).",
        "",
        "Controllers: `recommended` (NF-PPC-ED, the preset's), `tppc` with the paper's k = 2 (`tppc k=2`) and with "
        "k_i = K_max,i·ω_Tf,i² (`tppc k=rule`: "
        f"k = [{_list(p['k_rule'])}]), the literal `nfppc` (k = 2), and the baselines `pd` (K = K_max) and `ctc` "
        f"(computed torque with the URDF model, K_c = {_g(p['ctc_bandwidth'][0])} rad/s). The burst and noise cases "
        "leave out TPPC and "
        "NF-PPC at k = 2, which fail without them.",
        "",
        "## Results (Panda)",
        "",
        "Worst joint in brackets (joints from 0); \"at the limit\" sums the time each joint's torque sat at its "
        "effort limit; a fault is the divergence watchdog's or a singularity's latch (then the safe torque, 0, "
        "on top of the robot's gravity compensation).",
        "",
        *results_table(panda),
        "",
        "Per joint, run timing, preset:",
        "",
        *per_joint_table(results, "panda", "preset", "run", ("recommended", "tppc k=rule", "pd", "ctc")),
        "",
        "## What holds and what fails",
        "",
        *findings(results, p),
        "",
        "## Figures (run timing)",
        "",
    ]
    for png, caption in (("panda_tracking", "Tracking: q against q_d per joint (the recommended law)."),
                         ("panda_error", "The error against the bound ω_Tf/Λ (dotted)."),
                         ("panda_envelope", "s inside ±ω (grey), the recommended law and TPPC with the rule's k."),
                         ("panda_torque", "Torques against the URDF effort limits (dashed)."),
                         ("panda_tppc_vs_recommended", "TPPC (k = 2; k by the rule) beside the recommended law: "
                                                       "|s|/ω and |e|/(ω_Tf/Λ) of every joint, log scale."),
                         ("panda_burst", "The burst case, zoomed (pd, dashed, lies on the recommended law: after t_f "
                                         "they are the same law). Where TPPC's s chatters during the burst, its "
                                         "barrier's gain has reached what the sampled loop takes."),
                         ("panda_no_gravity_comp", "No gravity compensation by the robot.")):
        if (out / f"{png}.png").exists():
            lines += [f"![{png}]({png}.png)", "", f"*{caption}*", ""]
    if ur5:
        pu = params["ur5"]
        lines += [
            "## UR5",
            "",
            "The `ur5` preset: the same construction (example-robot-data's `ur_description/urdf/ur5_robot.urdf`, "
            "gravity compensated by the robot, friction assumed as for the Panda, the URDF's effort limits "
            f"{', '.join(f'{x:g}' for x in pu['effort'])} N·m). Property 1's scalar bound is "
            f"{_g(pu['property1_alpha'])}; κ = {_g(pu['kappa'])}.",
            "",
            *params_table(pu),
            "",
            *results_table(ur5),
            "",
            *ur5_findings(ur5),
        ]
    lines += [
        "## Real-time run",
        "",
        "The same preset over Zenoh at 1 kHz, the controller and the plant in their own processes:",
        "",
        "```bash",
        "rt-ctrl run --preset panda --duration 10",
        "```",
        "",
        "Measured here (docs/benchmarks.md, \"URDF robots\"): the envelope held on every joint with zero "
        "dropped telemetry rows; 13.5 % of the commands missed their latch (the `late` timing above); the run "
        "exits 1 for the VM's loop overruns, not for the control.",
        "",
        "## The arm in 3D",
        "",
        "A log of a Panda or UR5 run carries the robot in its metadata, and the Rerun view draws the arm and the "
        "reference pose as a ghost beside the joints: `docs/rerun.md`, \"The arm in 3D (URDF robots)\" "
        "(`docs/rerun_panda.png`).",
        "",
    ]
    return _script.write_page(out / "panda.md", lines)


def main(argv: list[str] | None = None) -> int:
    ap = _script.parser(__doc__, quick="only the Panda preset, both timings (no noise, burst, gravity or UR5 cases)",
                        json="print every run's figures as JSON")
    ap.add_argument("--out-dir", "--out", dest="out", default="docs", help="folder for the PNGs and panda.md "
                    "(default docs)")
    ap.add_argument("--duration", type=float, default=20.0, help="seconds of each run (default 20, the presets')")
    a = ap.parse_args(argv)
    if _script.plots_missing("reproduce_panda.py", "the Panda figures"):
        return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    todo = cases(a.duration, a.quick)
    robots_used = list(dict.fromkeys(c.robot for c in todo))
    params = {r: robot_params(r) for r in robots_used}
    results: list[dict[str, Any]] = []
    kept: dict[tuple[str, str], np.ndarray] = {}
    total = sum(len(c.labels) for c in todo)
    for case in todo:
        for label in case.labels:
            res, rows = run_one(case, label, a.duration)
            results.append(res)
            if case.robot == "panda" and case.timing == "run":
                kept[(case.key, label)] = rows
            print(f"  [{len(results)}/{total}] {case.key:28s} {label:12s} held={res['envelope_held']!s:5s} "
                  f"max|s|/w={_g(res['worst_ratio'])} (j{res['worst_joint']}) {_status(res)}  "
                  f"({res['wall_s']:.1f} s)", file=sys.stderr, flush=True)
    for f in figures(kept, results, params["panda"], out):
        print(f"  wrote {f}", file=sys.stderr)
    cmd = "python tools/reproduce_panda.py" + (f" --duration {a.duration:g}" if a.duration != 20.0 else "") + (
        " --quick" if a.quick else "")
    md = write_md(results, params, out, cmd, a.duration)
    print(f"  wrote {md}", file=sys.stderr)
    if a.json:
        print(json.dumps({"duration": a.duration, "robots": params, "runs": results}, indent=1))
    else:
        for line in results_table(results):
            print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
