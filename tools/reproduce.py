"""Reproduce the paper's Section 4 (Figures 1-7) for TPPC, the literal NF-PPC and NF-PPC-ED.

Runs every case and controller through the lock-step simulation, logs each run to MCAP,
reads the logs back (telemetry.mcap_read) and plots from them (telemetry.plots), then
writes docs/reproduction.md with the results table.

    python tools/reproduce.py [--out docs] [--logs DIR] [--json]

The figures need matplotlib (`pip install 'rt-ctrl[plots]'`); without it the tool says so in one
line and exits 2 before running anything. Joints are numbered from 0, as everywhere in rt-ctrl.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import _script  # noqa: E402

from rt_ctrl.config import ConfigError, load_config  # noqa: E402
from rt_ctrl.law import knee  # noqa: E402
from rt_ctrl.sim import build, simulate  # noqa: E402
from telemetry import events, metrics, plots  # noqa: E402
from telemetry.mcap_read import read_log  # noqa: E402
from telemetry.mcap_sink import McapSink  # noqa: E402

KINDS = ("tppc", "nfppc", "nfppc-ed")
CASES = ("paper-case1", "paper-case2")



def _why(d: events.Divergence) -> str:
    """A divergence's criterion in a few words, from the record's fields."""
    if d.reason == "ratio":
        return f"ratio |s|/omega={d.value:.4g} > {d.limit:g}"
    if d.reason == "saturation":
        return f"saturation tau_raw={d.value:.4g} beyond the limit {d.limit:g} N·m"
    return f"{d.reason} state"

def run_case(case: str, kind: str, logdir: Path) -> tuple[plots.Series, dict[str, Any]]:
    cfg = load_config(case, controller=kind)
    run = build(cfg)
    path = logdir / f"{case}-{kind}.mcap"
    t0 = time.perf_counter()
    with McapSink(path, cfg.n, cfg.to_toml(), metadata={"controller": kind, "source": case}) as sink:
        simulate(run, sink=sink, keep_rows=False)
    wall = time.perf_counter() - t0
    log = read_log(path)
    s = plots.Series(kind, log.rows, log.events)
    env = metrics.envelope(log.rows)
    trk = metrics.tracking(log.rows, cfg.controller.t_f)
    sing = metrics.singularities(log.rows)
    res: dict[str, Any] = {
        "case": case, "controller": kind, "log": path.name, "ticks": len(log.rows), "wall_s": round(wall, 3),
        "omega0": cfg.controller.omega0, "envelope_held": env["held"], "max_s_over_omega": env["max_ratio_s"],
        "max_abs_xi": env["max_ratio"], "first_singularity_t": sing[0]["t"] if sing else None,
        "fault": any(e.kind == "fault" for e in log.events),
        "shift_windows": sum(e.kind == "shift_start" for e in log.events),  # events: rows merge re-opened ones
        "max_abs_e_after_tf": trk["max_abs_e_after_tf"], "rms_e_after_tf": trk["rms_e_after_tf"],
        "max_abs_tau": [float(np.nanmax(np.abs(log.rows["tau"][:, i]))) for i in range(cfg.n)],
        "nan_torques": int((~np.isfinite(log.rows["tau"])).sum()),
    }
    faults = [e for e in log.events if e.kind == "fault"]
    res["fault_t"] = faults[0].t if faults else None
    res["fault_reason"] = faults[0].cause if faults else None
    div = [e for e in log.events if e.kind == "divergence"]
    res["divergence_detail"] = div[0].detail if div else None
    res["gain_max"] = cfg.controller.gain_max
    res["margin"] = getattr(cfg.controller, "margin", None)
    res["k"], res["omega_tf"] = cfg.controller.k[0], cfg.controller.omega_tf[0]
    res["bound_e"] = [w / lam for w, lam in zip(cfg.controller.omega_tf, cfg.controller.lam)]
    bursts = cfg.section("disturbance")["burst"]
    if bursts:
        t_end = max(b["t0"] + b["width"] for b in bursts)
        t_start = min(b["t0"] for b in bursts)
        ok, rec, _ = metrics.survives(log.rows, t_start, t_end)
        res["burst_survived"] = ok
        res["recovery_s"] = rec
        with np.errstate(invalid="ignore", divide="ignore"):
            after = log.rows["t"] >= t_start
            out = ~(np.abs(log.rows["s"][after]) / log.rows["omega"][after] < 1.0).all(axis=1)
        t_out = log.rows["t"][after][out]
        res["burst_t0"], res["burst_t_end"] = t_start, t_end
        res["last_outside_t"] = float(t_out[-1]) if t_out.size else None
    return s, res


def figures(case: str, series: list[plots.Series], out: Path) -> list[Path]:
    n = series[0].rows["q"].shape[1]
    tag = "case 1" if case.endswith("1") else "case 2"
    figs = []
    if tag == "case 1":
        figs.append(plots.grid(series, n, f"Fig. 1 — tracking, {tag}", "q [rad]", plots.draw_tracking,
                               out / "fig1_tracking_case1.png"))
        figs.append(plots.grid(series, n, f"Fig. 2 — s inside ±ω (symlog) and ψ, {tag}", "s [rad/s]",
                               plots.draw_envelope, out / "fig2_envelope_case1.png"))
        figs.append(plots.grid(series, n, f"Fig. 2b — position error e = q − q_d, {tag}", "e [rad]",
                               plots.draw_error, out / "fig2b_error_case1.png"))
        figs.append(plots.grid(series, n, f"Fig. 3 — control input, {tag}", "τ [N·m]", plots.draw_torque,
                               out / "fig3_torque_case1.png"))
        figs.append(plots.grid(series, n, f"Fig. 4 — transformed error ε, {tag}", "ε", plots.draw_eps,
                               out / "fig4_eps_case1.png"))
        lit = [s for s in series if s.label == "nfppc"]
        div = [e for e in lit[0].events if e.kind == "divergence"]
        wd = (f" (the divergence watchdog had latched\nthe safe torque at t = {div[0].t:.3f} s, "
              f"joint {div[0].joint}: {_why(div[0])})"
              if div else "")
        figs.append(plots.mechanism(lit[0], 0, (0.0, 2.0), "Literal NF-PPC, case 1, joint 0: the window "
                                    "opens and ψ → 0 takes the torque with it;\n|s| leaves ω and keeps growing "
                                    f"while ω shrinks, so ξ = ψs/ω crosses −1{wd}", out / "fig_literal_mechanism.png"))
    else:
        figs.append(plots.grid(series, n, f"Fig. 5 — tracking, {tag}", "q [rad]", plots.draw_tracking,
                               out / "fig5_tracking_case2.png"))
        figs.append(plots.grid(series, n, f"Fig. 6 — position error, {tag}", "e [rad]", plots.draw_error,
                               out / "fig6_error_case2.png"))
        figs.append(plots.grid(series, n, f"Fig. 6b — s inside ±ω around the burst, {tag}", "s [rad/s]",
                               plots.draw_envelope, out / "fig6b_envelope_case2_zoom.png", window=(11.8, 13.0)))
        figs.append(plots.grid(series, n, f"Fig. 7 — control input, {tag}", "τ [N·m]", plots.draw_torque,
                               out / "fig7_torque_case2.png"))
    return figs


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "**no**"
    if isinstance(v, list):
        return ", ".join(_fmt(x) for x in v)
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _get(results: list[dict[str, Any]], case: str, kind: str) -> dict[str, Any]:
    return next(r for r in results if r["case"] == case and r["controller"] == kind)


def _joints(v: list[float], fmt: str = "{:.4g}") -> str:
    return ", ".join(fmt.format(x) for x in v)


def fragility_check() -> dict[str, Any]:
    """Breaking amplitudes of TPPC and NF-PPC-ED for two bursts of the fragility map (no torque limit,
    ideal timing; tools/fragility.py), so that the text quotes numbers this run computed."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import fragility

    out: dict[str, Any] = {}
    for kind in ("tppc", "nfppc-ed"):
        b = fragility.Brancher(kind, overrides=fragility.NO_LIMIT)
        for shape, width in (("half-sine", 0.05), ("step", 0.5)):
            out[f"{kind}/{shape}/{width:g}"] = fragility.breaking_amplitude(b, shape, width)
    return out


def _amp(x: tuple[float, str]) -> str:
    v, why = x
    if v == float("inf"):
        return "above 4000 N·m (it survives the map's whole range)"
    return f"{v:.0f} N·m" + {"divergence": " (the divergence watchdog)", "singularity": " (a singularity)",
                             "envelope": " (not back inside ±ω within 1 s)"}.get(why, "")


def _findings(results: list[dict[str, Any]], frag: dict[str, Any]) -> list[str]:
    """The prose under the table, from this run's numbers."""
    t1, t2 = _get(results, "paper-case1", "tppc"), _get(results, "paper-case2", "tppc")
    l1 = _get(results, "paper-case1", "nfppc")
    e1, e2 = _get(results, "paper-case1", "nfppc-ed"), _get(results, "paper-case2", "nfppc-ed")
    bound = e1["bound_e"][0]
    out = []
    ok1 = t1["envelope_held"] and t1["first_singularity_t"] is None
    out.append(f"- **TPPC, case 1 — {'reproduces' if ok1 else 'does NOT reproduce'}.** "
               + (f"The envelope holds and the tracking error after t_f is {_joints(t1['max_abs_e_after_tf'])} rad "
                  f"(ω_Tf/Λ = {bound:.4g}), as the paper shows. Note how close it comes: during the transient "
                  f"|ξ| reaches {_joints(t1['max_abs_xi'])}, a hair from the singularity, because the large initial "
                  "ω makes the law's gain k/ω tiny until the barrier catches the falling arm."
                  if ok1 else f"max |s|/ω = {_joints(t1['max_s_over_omega'])}."))
    sing2 = t2["first_singularity_t"]
    out.append(f"- **TPPC, case 2 — {'reproduces' if sing2 is not None else 'does NOT reproduce'}.** "
               + (f"The burst drives it into a singularity (|ξ| ≥ 1) at t = {sing2:.3f} s, as the paper reports "
                  "(it says about 12.8 s for its unstated burst). The mechanism here is sampling: the barrier's "
                  "local gain k g'(ξ)/ω² grows like 1/(1−ξ²)², and above about |ξ| ≈ 0.6 it exceeds what a 1 kHz "
                  "loop can apply without overshoot, so ξ jumps past 1 between samples. In continuous time the "
                  "barrier would hold; a sampled controller cannot." if sing2 is not None else
                  "No singularity in this run."))
    lit = (f"the divergence watchdog latches the fault at t = {l1['fault_t']:.3f} s ({l1['divergence_detail']}) "
           "and the safe torque (zero) takes over; the singularity the printed law was heading for follows at "
           f"t = {l1['first_singularity_t']:.3f} s" if l1["fault_reason"] == "divergence" and
           l1["first_singularity_t"] is not None else
           f"a singularity at t = {l1['first_singularity_t']}, the fault latches and the safe torque (zero) takes over")
    out.append("- **The literal NF-PPC (as printed) — does NOT reproduce; it fails already in case 1.** The shift "
               "window opens when |s| nears ω; the printed ψ (7) then falls to 0 at mid-window, and because the "
               "law carries P = ψ (26), the torque u = −kψLε falls with it. The arm is left nearly uncontrolled "
               "under gravity, s leaves the envelope while θ = ψs stays inside for a while, but ω keeps shrinking "
               f"(18) and ψ climbs back, so ξ = ψs/ω heads for ±1: {lit} (`fig_literal_mechanism.png`). The "
               "stability proof misses this because it needs ‖LPε‖² ≥ z‖ε‖² with z > 0, which fails when P = ψ "
               "reaches 0 (property (i) claims 0 < ψ < 1, but (7) reaches 0). The failure is logged as events "
               "and never yields a NaN torque.")
    gm = e1["gain_max"]
    held1 = e1["envelope_held"] and all(x <= b for x, b in zip(e1["max_abs_e_after_tf"], e1["bound_e"]))
    case1 = (f"the envelope holds throughout (max |s|/ω = {_joints(e1['max_s_over_omega'])}: the barrier sits "
             f"on the inner envelope (1 − {e1['margin']:g})ω, so about {e1['margin']:g}·ω stays free at the edge) "
             f"and |e| ≤ ω_Tf/Λ after t_f (max {_joints(e1['max_abs_e_after_tf'])} rad)" if held1 else
             f"the envelope is **not** held (max |s|/ω = {_joints(e1['max_s_over_omega'])}, max |e| after t_f = "
             f"{_joints(e1['max_abs_e_after_tf'])} rad against ω_Tf/Λ = {bound:.4g})")
    back = e2.get("last_outside_t")
    back_txt = ("" if back is None else
                f"; it is back inside ±ω for good at t = {back + 0.001:.3f} s, "
                + (f"{(e2['burst_t_end'] - back - 0.001) * 1000:.0f} ms before the burst ends"
                   if back + 0.001 <= e2["burst_t_end"] else
                   f"{(back + 0.001 - e2['burst_t_end']) * 1000:.0f} ms after the burst ends"))
    case2 = (f"no singularity; s leaves ±ω during the burst, up to {_joints(e2['max_s_over_omega'], '{:.3g}')} ω "
             "(no bounded-gain sampled controller can hold a 160 N·m burst inside a 0.03 rad/s envelope)"
             + back_txt if e2["first_singularity_t"] is None and not e2["fault"] else
             f"**fails** (singularity at {e2['first_singularity_t']}, fault {e2['fault_t']})")
    k, wtf, m = e1["k"], e1["omega_tf"], e1["margin"]
    gamma = gm[0] * ((1 - m) * wtf) ** 2 / k
    rho = knee(gamma, 0.5)
    after_tf = (f" After t_f its knee is at ρ = 0 (γ = gain_max·((1 − m)ω_Tf)²/k = {gamma:.3g} ≤ 1: the barrier's "
                f"smallest local gain k/((1 − m)ω_Tf)² = {k / ((1 - m) * wtf) ** 2:.0f} N·m·s/rad is above the cap), "
                "so from then on the law is u = −gain_max·s, exactly the `pd` baseline: ψ = 0 and ξ = 0 in Fig. 2 "
                "and Fig. 6b, and the barrier only acts in the transient while ω is large." if rho == 0.0 else
                f" After t_f its knee is at ρ = {rho:.4g}.")
    out.append(f"- **NF-PPC-ED (the project's variant, `recommended`; gain cap {gm[0]:.0f} N·m·s/rad, margin "
               f"{e1['margin']:g}).** Case 1: {case1}. Case 2: {case2}. In the fragility map "
               "(`docs/fragility.md`, no torque limit, ideal timing; there also with 0.7, 1 and 2 periods of command "
               "delay) its breaking amplitude is "
               f"{_amp(frag['nfppc-ed/half-sine/0.05'])} for a 50 ms half-sine and "
               f"{_amp(frag['nfppc-ed/step/0.5'])} for a 0.5 s step; TPPC's is {_amp(frag['tppc/half-sine/0.05'])} "
               f"and {_amp(frag['tppc/step/0.5'])}." + after_tf)
    return out


def write_md(results: list[dict[str, Any]], literal_msg: str, out: Path, cmd: str, frag: dict[str, Any]) -> Path:
    cols = [("case", "case"), ("controller", "controller"), ("envelope_held", "|s| < ω held"),
            ("max_s_over_omega", "max |s|/ω"), ("max_abs_xi", "max |ξ|"),
            ("first_singularity_t", "first singularity [s]"), ("fault_t", "fault latched [s]"),
            ("shift_windows", "shift windows"),
            ("max_abs_e_after_tf", "max |e| after t_f [rad]"), ("max_abs_tau", "max |τ| [N·m]"),
            ("burst_survived", "burst survived"), ("recovery_s", "recovery after burst [s]")]
    lines = [
        "# Reproduction of the paper's Section 4",
        "",
        f"Generated by `{cmd}` (every figure is plotted from the MCAP log of its run, read back).",
        "",
        "Plant: the paper's 2-DOF arm (eq. 44) with g1 using cos(q1), Coulomb friction 0.5 sign(q̇), "
        "the paper's d(t); RK4 with 10 substeps per 1 ms control period; controller parameters as printed "
        "(k = 2, Λ = 20, ω_Tf = 0.03, T_f = 2 s, τ = 0.2, T_s = 2 s). See `docs/controllers.md` for the "
        "three laws and `docs/config.md` for the presets.",
        "",
        "Choices where the paper is silent or inconsistent:",
        "",
        "- The printed start q(0) = (0.4, 0.4) gives s(0) = (−8, 7.2), outside ω(0) = 1. Exactly as "
        "printed (`paper-case1-literal`) the run is refused:",
        "",
        f"  > {literal_msg}",
        "",
        "  The reproduction uses `omega0 = \"auto\"` (ω0 = 2|s(0)| + ω_Tf, here "
        f"{_fmt(results[0]['omega0'])}).",
        "- Case 2's sudden disturbance is not given; `paper-case2` adds a half-sine burst of 160 N·m on both "
        "joints, 50 ms wide, at t = 12 s. The fragility map (`docs/fragility.md`) sweeps the whole family.",
        "",
        "## Results",
        "",
        "| " + " | ".join(c[1] for c in cols) + " |",
        "|" + "---|" * len(cols),
    ]
    for r in results:
        lines.append("| " + " | ".join(_fmt(r.get(k)) for k, _ in cols) + " |")
    peak = max(max(r["max_abs_tau"]) for r in results)
    lines += ["", "No run produced a NaN or infinite torque: "
              + ("true" if all(r["nan_torques"] == 0 for r in results) else "FALSE") + ". Every preset limits the "
              f"torque to 1000 N·m per joint (plant and safety layer); the largest torque of these runs is "
              f"{peak:.0f} N·m, so the limit " + ("never acts here." if peak < 1000.0 else "**acts** in some of them.")
              + " A fault is latched by a singularity or by the divergence watchdog (`docs/controllers.md`).", ""]
    lines += ["## What reproduces and what does not", ""] + _findings(results, frag) + ["", ]
    lines += [
        "## Figures",
        "",
    ]
    names = ("fig1_tracking_case1", "fig2_envelope_case1", "fig2b_error_case1", "fig3_torque_case1", "fig4_eps_case1",
             "fig_literal_mechanism", "fig5_tracking_case2", "fig6_error_case2", "fig6b_envelope_case2_zoom",
             "fig7_torque_case2")
    return _script.write_page(out / "reproduction.md", lines, [(name, f"{name}.png") for name in names])


def main(argv: list[str] | None = None) -> int:
    ap = _script.parser(__doc__, out="the PNGs and reproduction.md", json="print the results table as JSON")
    ap.add_argument("--logs", help="folder to keep the MCAP logs (default: a temporary folder)")
    a = ap.parse_args(argv)
    if _script.plots_missing("reproduce.py", "the reproduction figures"):
        return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = None
    if a.logs:
        logdir = Path(a.logs)
        logdir.mkdir(parents=True, exist_ok=True)
    else:
        tmp = tempfile.TemporaryDirectory()
        logdir = Path(tmp.name)
    try:
        build(load_config("paper-case1-literal"))
        literal_msg = "(unexpectedly accepted)"
    except ConfigError as exc:
        literal_msg = str(exc)
    results = []
    for case in CASES:
        series = []
        for kind in KINDS:
            print(f"  running {case} / {kind} ...", file=sys.stderr, flush=True)
            s, res = run_case(case, kind, logdir)
            series.append(s)
            results.append(res)
        for f in figures(case, series, out):
            print(f"  wrote {f}", file=sys.stderr)
    print("  fragility check (tools/fragility.py: breaking amplitudes of two bursts) ...", file=sys.stderr, flush=True)
    frag = fragility_check()
    md = write_md(results, literal_msg, out, "python tools/reproduce.py", frag)
    print(f"  wrote {md}", file=sys.stderr)
    if a.json:
        print(json.dumps(results, indent=1))
    else:
        for r in results:
            print(f"{r['case']:12s} {r['controller']:9s} held={r['envelope_held']!s:5s} "
                  f"sing={_fmt(r['first_singularity_t']):6s} max|e|tf={_fmt(r['max_abs_e_after_tf'])}")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
