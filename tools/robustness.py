"""Robustness map: how each controller fares when the loop, its gains or the arm are not as designed.

Every cell is two lock-step simulations of the paper's arm with the real-time run's timing
(each command applied 0.7 of a period after the state it answers) unless the axis says
otherwise: case 1 (the paper's start and reference, envelope and tracking) and the same with
a half-sine burst of 160 N·m, 50 ms wide, on both joints at t0 = 4 s (burst peak |e|, recovery,
torque). Metrics come from the telemetry rows (telemetry.metrics). Axes: delay 0–2 periods ×
gain scale 0.25–4, rate, torque limit, measurement noise and quantization, payload on link 2.

    python tools/robustness.py [--quick] [--json] [--out docs]
"""

from __future__ import annotations

import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import _script  # noqa: E402

from rt_ctrl.config import ConfigError, load_config  # noqa: E402
from rt_ctrl.sim import build, simulate  # noqa: E402
from telemetry import metrics  # noqa: E402
from telemetry import plots as _plots  # noqa: E402  (matplotlib itself only when plotting)

KINDS = ("tppc", "nfppc", "recommended", "pd", "ctc")
RUN_TIMING = ["plant.apply_phase=0.7"]  # what `rt-ctrl run` has (rt.apply_phase)
DURATION = 6.0
T0, WIDTH, AMP = 4.0, 0.05, 160.0
BURST = f'disturbance.burst=[{{t0={T0}, width={WIDTH}, shape="half-sine", amplitude={AMP}}}]'
# (apply_phase, delay_periods): the command acts (delay_periods + apply_phase) periods after its state
DELAYS = ((0.0, 0), (0.5, 0), (0.0, 1), (0.5, 1), (0.0, 2))
GAIN_SCALES = (0.25, 0.5, 1.0, 2.0, 4.0)
RATES = (250.0, 500.0, 1000.0, 2000.0, 5000.0)
LIMITS = (50.0, 100.0, 200.0, 500.0, None)
NOISES = ((0.0, 0.0, 0), (1e-5, 1e-4, 0), (1e-4, 1e-3, 0), (3e-4, 3e-3, 0), (0.0, 0.0, 20), (0.0, 0.0, 16))
PAYLOADS = (0.5, 0.75, 1.0, 1.5, 2.0)
LAMBDAS = (0.5, 1.0, 2.0)  # Λ × the preset's 20
# The recommended law's targets: each perturbation alone (with the run's latch), and with one more period
TARGETS = (("k × 0.25", ["controller.k=0.5"]), ("k × 4", ["controller.k=8.0"]),
           ("Λ × 0.5", ["controller.lambda=10.0"]), ("Λ × 2", ["controller.lambda=40.0"]),
           ("torque limit 200 N·m", ["plant.torque_limit=200.0", "safety.torque_limit=200.0"]),
           ("500 Hz", ["run.rate_hz=500.0"]), ("5000 Hz", ["run.rate_hz=5000.0"]),
           ("delay 2 periods", ["plant.apply_phase=0.0", "plant.delay_periods=2"]))
PD_CURVE = (0.1, 0.2, 0.3, 0.5, 0.7, 1.0)  # PD gains as fractions of the recommended law's cap
NOISE_PLANE = ["plant.noise_q=1e-4", "plant.noise_dq=1e-3"]


def gain_set(kind: str, scale: float) -> list[str]:
    """The overrides that scale a controller's own gain: k for the PPC laws, K for pd, the bandwidth for ctc."""
    if scale == 1.0:
        return []
    base = load_config("paper-case1", controller=kind)
    c = base.raw["controller"]
    if kind == "pd":
        return [f"controller.pd_gain={[g * scale for g in base.controller.pd_gain]}"]
    if kind == "ctc":
        return [f"controller.ctc_bandwidth={[g * scale for g in base.controller.ctc_bandwidth]}"]
    k = c["k"] if isinstance(c["k"], list) else [c["k"]]
    return [f"controller.k={[float(x) * scale for x in k]}"]


def evaluate(kind: str, sets: list[str]) -> dict[str, Any]:
    """Case 1 and the burst case for one controller under `sets`; the cell's metrics."""
    out: dict[str, Any] = {}
    for case, extra in (("case1", []), ("burst", [BURST])):
        try:
            cfg = load_config("paper-case1", [*sets, *extra], kind, DURATION)
            run = build(cfg)
        except ConfigError as exc:
            return {"error": str(exc)}
        res = simulate(run)
        rows = res.rows
        assert rows is not None
        kinds = {e.kind for e in res.events}
        env = metrics.envelope(rows)
        sing = bool(metrics.singularities(rows))
        div = "divergence" in kinds or "plant_nonfinite" in kinds
        if case == "case1":
            trk = metrics.tracking(rows, cfg.controller.t_f)
            bound = [w / lam for w, lam in zip(cfg.controller.omega_tf, cfg.controller.lam)]
            out.update(margin=max(env["max_ratio_s"]), singular=sing, divergence=div,
                       e_after_tf=max(trk["max_abs_e_after_tf"]),
                       e_bound_ok=all(e <= b for e, b in zip(trk["max_abs_e_after_tf"], bound)))
        else:
            m = rows["t"] >= T0
            e = np.abs(rows["q"][m] - rows["q_ref"][m])
            w = rows["t"][m] <= T0 + 0.5
            tau = rows["tau"]
            fin = np.isfinite(tau).all()
            out.update(
                burst_singular=sing, burst_divergence=div,
                burst_peak_e=float(np.nanmax(e[w])) if e.size else math.nan,
                recovery_s=metrics.recovery_time(rows[m], T0 + WIDTH),
                tau_rms=float(np.sqrt(np.mean(tau * tau))) if fin else math.inf,
                tau_tv=float(np.abs(np.diff(tau, axis=0)).sum()) if fin else math.inf,
            )
    return out


def _job(args: tuple[str, str, list[str]]) -> tuple[str, str, dict[str, Any]]:
    kind, label, sets = args
    return kind, label, evaluate(kind, sets)


def jobs(quick: bool) -> list[tuple[str, str, list[str]]]:
    """Every (kind, cell label, overrides) of the map."""
    out = []
    delays = DELAYS[::2] if quick else DELAYS
    scales = GAIN_SCALES[::2] if quick else GAIN_SCALES
    for kind in KINDS:
        for ph, d in delays:
            for g in scales:
                out.append((kind, f"delay:{ph + d:g}|gain:{g:g}",
                            [f"plant.apply_phase={ph}", f"plant.delay_periods={d}", *gain_set(kind, g)]))
        for rate in (RATES[::2] if quick else RATES):
            out.append((kind, f"rate:{rate:g}", [*RUN_TIMING, f"run.rate_hz={rate}"]))
        for lim in (LIMITS[::2] if quick else LIMITS):
            sets = [] if lim is None else [f"plant.torque_limit={lim}", f"safety.torque_limit={lim}"]
            if lim is None:
                sets = ["plant.torque_limit=[]", "safety.torque_limit=[]"]
            out.append((kind, f"limit:{'none' if lim is None else f'{lim:g}'}", [*RUN_TIMING, *sets]))
        for nq, ndq, bits in (NOISES[::2] if quick else NOISES):
            out.append((kind, f"noise:{nq:g}/{ndq:g}/{bits}",
                        [*RUN_TIMING, f"plant.noise_q={nq}", f"plant.noise_dq={ndq}", f"plant.encoder_bits={bits}"]))
        for p in (PAYLOADS[::2] if quick else PAYLOADS):
            out.append((kind, f"payload:{p:g}", [*RUN_TIMING, f"plant.mass_scale=[1.0, {p}]"]))
        for lam in (LAMBDAS[::2] if quick else LAMBDAS):
            out.append((kind, f"lambda:{lam:g}", [*RUN_TIMING, f"controller.lambda={20.0 * lam}"]))
    for name, sets in TARGETS:
        own_timing = any(x.startswith("plant.apply_phase=") for x in sets)
        for extra in ((0,) if own_timing else (0, 1)):
            timing = [] if own_timing else [*RUN_TIMING, f"plant.delay_periods={extra}"]
            out.append(("recommended", f"target:{name}{' + 1 period' if extra else ''}", [*timing, *sets]))
    base = load_config("paper-case1", controller="recommended")
    cap = base.controller.gain_max
    for f in PD_CURVE:
        out.append(("pd", f"plane:pd{f:g}", [*RUN_TIMING, *NOISE_PLANE, f"controller.pd_gain={[g * f for g in cap]}"]))
    for kind in ("recommended", "tppc", "ctc"):
        out.append((kind, "plane", [*RUN_TIMING, *NOISE_PLANE]))
    return out


def run_map(quick: bool, workers: int, progress: bool = True) -> dict[str, Any]:
    todo = jobs(quick)
    res: dict[str, Any] = {"kinds": list(KINDS), "duration_s": DURATION, "burst": {"t0": T0, "width": WIDTH,
                           "amplitude": AMP}, "cells": {k: {} for k in KINDS}}
    t_start = time.time()
    with ProcessPoolExecutor(max(1, workers)) as ex:
        for i, (kind, label, cell) in enumerate(ex.map(_job, todo, chunksize=4), 1):
            res["cells"][kind][label] = cell
            if progress:
                print(f"\r  {i}/{len(todo)} cells  {time.time() - t_start:5.1f} s  ({kind}, {label})        ",
                      end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    res["wall_s"] = round(time.time() - t_start, 1)
    return res


def _axis(res: dict[str, Any], kind: str, prefix: str) -> list[tuple[str, dict[str, Any]]]:
    return [(k.split(":", 1)[1], v) for k, v in res["cells"][kind].items() if k.startswith(prefix + ":")]


def _fmt(v: Any, key: str) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "∞"
        if key in ("margin",):
            return f"{v:.3f}"
        if key in ("tau_tv", "tau_rms"):
            return f"{v:.3g}"
        return f"{v:.3g}"
    return str(v)


def _verdict(c: dict[str, Any]) -> str:
    if "error" in c:
        return "refused"
    bad = []
    if c["singular"] or c["burst_singular"]:
        bad.append("singular")
    if c["divergence"] or c["burst_divergence"]:
        bad.append("diverged")
    if c["margin"] >= 1.0:
        bad.append("left ±ω")
    return ", ".join(bad) or "held"


def plot(res: dict[str, Any], outdir: Path, delays: list[str], scales: list[str]) -> list[Path]:
    plt = _plots.require("the robustness maps")
    paths = []
    fig, axes = plt.subplots(1, len(KINDS), figsize=(3.0 * len(KINDS) + 1.5, 3.6), sharey=True,
                             layout="constrained")
    im = None
    for ax, kind in zip(axes, KINDS):
        grid = np.full((len(delays), len(scales)), np.nan)
        for di, d in enumerate(delays):
            for gi, g in enumerate(scales):
                c = res["cells"][kind].get(f"delay:{d}|gain:{g}", {})
                v = c.get("margin", np.nan)
                if c.get("singular") or c.get("divergence"):
                    v = 10.0
                grid[di, gi] = min(v, 10.0) if np.isfinite(v) else 10.0
        im = ax.imshow(np.log10(grid), origin="lower", aspect="auto", cmap="RdYlGn_r", vmin=-1, vmax=1)
        for di in range(len(delays)):
            for gi in range(len(scales)):
                v = grid[di, gi]
                ax.text(gi, di, "✗" if v >= 10 else f"{v:.2f}", ha="center", va="center", fontsize=7)
        ax.set_xticks(range(len(scales)), scales)
        ax.set_yticks(range(len(delays)), delays)
        ax.set_title(kind)
        ax.set_xlabel("gain scale")
    axes[0].set_ylabel("command delay [periods]")
    fig.suptitle("case 1: max |s|/ω (< 1 holds the envelope; ✗ singular or diverged)", fontsize=10)
    fig.colorbar(im, ax=axes, label="log10 max |s|/ω", shrink=0.8)
    p = outdir / "robustness_delay_gain.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    fig, axes = plt.subplots(1, 5, figsize=(19, 3.8), layout="constrained")
    for ax, (prefix, xlabel) in zip(axes, (("rate", "rate [Hz]"), ("limit", "torque limit [N·m]"),
                                           ("noise", "noise q/q̇ [rad, rad/s] / encoder bits"),
                                           ("payload", "link-2 mass × nominal"), ("lambda", "Λ × 20"))):
        for kind in KINDS:
            pts = _axis(res, kind, prefix)
            ys = [min(c.get("margin", 10.0), 10.0) if not (c.get("singular") or c.get("divergence")) else 10.0
                  for _, c in pts]
            ax.plot(range(len(pts)), ys, "o-", label=kind)
            ax.set_xticks(range(len(pts)), [x for x, _ in pts], rotation=30 if prefix == "noise" else 0,
                          fontsize=7)
        ax.axhline(1.0, color="k", lw=0.8, ls="--")
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("case 1: max |s|/ω (10 = failed)")
    axes[-1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0))
    p = outdir / "robustness_axes.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    fig, ax = plt.subplots(figsize=(7, 4.5), layout="constrained")
    pd_pts = sorted((float(k.split("pd", 1)[1]), c) for k, c in res["cells"]["pd"].items()
                    if k.startswith("plane:pd"))
    ax.plot([c["burst_peak_e"] * 1e3 for _, c in pd_pts], [c["tau_tv"] for _, c in pd_pts], "o-", color="grey",
            label="pd, K = 0.1 … 1 × cap")
    for f, c in pd_pts:
        ax.annotate(f"{f:g}×", (c["burst_peak_e"] * 1e3, c["tau_tv"]), fontsize=7, xytext=(3, 3),
                    textcoords="offset points")
    for kind, mk in (("recommended", "*"), ("tppc", "s"), ("ctc", "D")):
        c = res["cells"][kind].get("plane")
        if c and math.isfinite(c.get("tau_tv", math.inf)):
            ax.plot([c["burst_peak_e"] * 1e3], [c["tau_tv"]], mk, ms=11 if mk == "*" else 7, label=kind)
    ax.set_xlabel("burst peak |e| [mrad]")
    ax.set_ylabel("torque total variation [N·m] (noise 1e-4 rad, 1e-3 rad/s)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_title("burst rejection against torque activity under noise (lower left is better)")
    ax.legend()
    p = outdir / "robustness_pd_plane.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def write_md(res: dict[str, Any], outdir: Path, cmd: str, delays: list[str], scales: list[str]) -> Path:
    L = ["# Robustness map", "", f"Generated by `{cmd}` ({res['wall_s']:g} s on this machine).", "",
         "Each cell runs two lock-step simulations of `paper-case1` for "
         f"{res['duration_s']:g} s: case 1 itself, and case 1 with a half-sine burst of {AMP:g} N·m, {WIDTH:g} s "
         f"wide, on both joints at t0 = {T0:g} s. Unless the axis says otherwise the command acts 0.7 of a "
         "period after the state it answers (`plant.apply_phase = 0.7`, the real-time run's latch), the torque "
         "limit is the presets' 1000 N·m, and there is no noise. `recommended` is the project's law with its "
         "defaults; `pd` is u = −K s with K = the recommended law's gain cap; `ctc` is computed torque with the "
         "nominal model (it knows the arm; the others do not). Columns: max |s|/ω in case 1 (the envelope margin; "
         "< 1 holds), |e| after t_f within ω_Tf/Λ, singularity or divergence (either case), the burst's peak |e|, "
         "the time back inside ±ω after the burst ends, and the burst run's torque RMS and total variation.", ""]
    keys = ("margin", "e_bound_ok", "burst_peak_e", "recovery_s", "tau_rms", "tau_tv")
    heads = ("max \\|s\\|/ω", "\\|e\\| ≤ ω_Tf/Λ", "burst peak \\|e\\| [rad]", "recovery [s]", "τ RMS", "τ TV")
    for prefix, title in (("rate", "Rate [Hz]"), ("limit", "Torque limit [N·m]"),
                          ("noise", "Noise (σ_q rad / σ_q̇ rad/s / encoder bits)"),
                          ("payload", "Link-2 mass × nominal (`plant.mass_scale`; ctc's model stays nominal)"),
                          ("lambda", "Λ × 20")):
        L += [f"## {title}", "", "| value | controller | verdict | " + " | ".join(heads) + " |",
              "|---" * (len(heads) + 3) + "|"]
        for kind in KINDS:
            for x, c in _axis(res, kind, prefix):
                if "error" in c:
                    L.append(f"| {x} | {kind} | refused: {c['error']} |" + " |" * len(heads))
                    continue
                L.append(f"| {x} | {kind} | {_verdict(c)} | " + " | ".join(_fmt(c.get(k), k) for k in keys) + " |")
        L.append("")
    L += ["## The recommended law's targets", "",
          "Case 1 at 1 kHz with the run's latch (0.7 period), each perturbation alone and with one more period "
          "of delay (1.7 in all). Target: max |s|/ω ≤ 0.98 on every joint and |e| ≤ ω_Tf/Λ after t_f.", "",
          "| perturbation | max \\|s\\|/ω | \\|e\\| ≤ ω_Tf/Λ | target |", "|---|---|---|---|"]
    for k, c in res["cells"]["recommended"].items():
        if k.startswith("target:"):
            ok = "error" not in c and c["margin"] <= 0.98 and c["e_bound_ok"] and _verdict(c) == "held"
            L.append(f"| {k.split(':', 1)[1]} | {_fmt(c.get('margin'), 'margin')} | {_fmt(c.get('e_bound_ok'), '')} | "
                     f"{'met' if ok else 'MISSED'} |")
    L += ["", "## Delay × gain scale (case 1, max |s|/ω)", "",
          "| controller | delay [periods] | " + " | ".join(f"gain × {g}" for g in scales) + " |",
          "|---" * (len(scales) + 2) + "|"]
    for kind in KINDS:
        for d in delays:
            cells = []
            for g in scales:
                c = res["cells"][kind].get(f"delay:{d}|gain:{g}", {})
                cells.append("refused" if "error" in c else ("✗ " + _verdict(c)) if _verdict(c) not in
                             ("held", "left ±ω") else f"{c['margin']:.3f}")
            L.append(f"| {kind} | {d} | " + " | ".join(cells) + " |")
    L += ["", "![delay × gain](robustness_delay_gain.png)", "", "![axes](robustness_axes.png)", ""]
    L += ["## Burst rejection against torque activity under noise", "",
          "Noise σ_q = 1e-4 rad, σ_q̇ = 1e-3 rad/s, the run's timing, the burst case. A point is dominated when "
          "another is no worse on both axes and better on one.", "",
          "| controller | burst peak \\|e\\| [rad] | τ TV [N·m] | τ RMS [N·m] |", "|---|---|---|---|"]
    for k, c in sorted(res["cells"]["pd"].items()):
        if k.startswith("plane:pd"):
            L.append(f"| pd, K = {k.split('pd', 1)[1]} × cap | {_fmt(c['burst_peak_e'], '')} | "
                     f"{_fmt(c['tau_tv'], 'tau_tv')} | {_fmt(c['tau_rms'], 'tau_rms')} |")
    for kind in ("recommended", "tppc", "ctc"):
        c = res["cells"][kind].get("plane")
        if c:
            L.append(f"| {kind} | {_fmt(c['burst_peak_e'], '')} | {_fmt(c['tau_tv'], 'tau_tv')} | "
                     f"{_fmt(c['tau_rms'], 'tau_rms')} |")
    return _script.write_page(outdir / "robustness.md", L + [""], [("plane", "robustness_pd_plane.png")])


def main(argv: list[str] | None = None) -> int:
    ap = _script.parser(__doc__, out="the PNGs and robustness.md", quick="every other value of each axis (a smoke run)")
    ap.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    ap.add_argument("--no-plots", action="store_true", help="write no PNGs and no robustness.md")
    a = ap.parse_args(argv)
    if not a.no_plots and _script.plots_missing("robustness.py", "the robustness maps"):
        return 2
    res = run_map(a.quick, a.workers, progress=not a.json and sys.stderr.isatty())
    delays = [f"{ph + d:g}" for ph, d in (DELAYS[::2] if a.quick else DELAYS)]
    scales = [f"{g:g}" for g in (GAIN_SCALES[::2] if a.quick else GAIN_SCALES)]
    if not a.no_plots:
        outdir = Path(a.out)
        outdir.mkdir(parents=True, exist_ok=True)
        plot(res, outdir, delays, scales)
        write_md(res, outdir, "python tools/robustness.py" + (" --quick" if a.quick else ""), delays, scales)
    if a.json:
        print(json.dumps(res, indent=1, default=lambda x: None if isinstance(x, float) and not math.isfinite(x)
                         else str(x)))
    else:
        for kind in KINDS:
            held = sum(_verdict(c) == "held" for c in res["cells"][kind].values())
            print(f"{kind:12s} held in {held} of {len(res['cells'][kind])} cells")
    return 0


if __name__ == "__main__":
    sys.exit(main())
