"""Fragility map: which controllers survive a sudden burst at t = 12 s on case 1, with a command delay.

For step and half-sine bursts of each width and amplitude (the same on both joints), and for each
command timing (`plant.delay_periods` = 0, 1, 2 whole periods, and the real-time run's latch
`plant.apply_phase` = 0.7), a controller survives when no fault latches (a singularity, or the
divergence watchdog) and |s| < ω holds again within 1 s after the burst ends
(telemetry.metrics.survives). The map is made without a torque limit (`plant.torque_limit = []`,
`safety.torque_limit = []`), so it measures the law, not the actuator; the recommended law's
breaking amplitude with the presets' 1000 N·m limit is reported beside it. Each cell branches
from one snapshot of the nominal run (everything that carries state between ticks: the plant's
state, its command ring and sensor, the controller's state), so a cell is bit-identical to a full
run with the same burst (tests/test_fragility.py). Writes a heatmap PNG per controller under
docs/, and docs/fragility.md with the breaking amplitudes.

    python tools/fragility.py [--quick] [--json] [--out docs] [--from-json FILE]
"""

from __future__ import annotations

import copy
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import _script  # noqa: E402

from plant_emulator.disturbance import SHAPES  # noqa: E402
from rt_ctrl.config import load_config  # noqa: E402
from rt_ctrl.law import knee  # noqa: E402
from rt_ctrl.sim import Run, build, simulate  # noqa: E402
from telemetry import plots as _plots  # noqa: E402  (matplotlib itself only when plotting)
from telemetry.metrics import survives  # noqa: E402

KINDS = ("tppc", "nfppc", "nfppc-ed", "pd", "ctc")
RECOMMENDED = "nfppc-ed"
WIDTHS = (0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5)
AMPLITUDES = tuple(float(a) for a in range(25, 1001, 25))
# command timings: label (the delay in periods from the state to the command's effect), apply_phase, D
TIMINGS = (("0", 0.0, 0), ("0.7", 0.7, 0), ("1", 0.0, 1), ("2", 0.0, 2))
T0 = 12.0
HORIZON = 1.0
HI = 4000.0  # the bisection's upper end, N·m
NO_LIMIT = ["plant.torque_limit=[]", "safety.torque_limit=[]"]
CASE2 = ("half-sine", 0.05, 160.0)  # paper-case2's burst
# breaking amplitudes beside the map (bisection only): name -> (kind, extra overrides, no limit, warm, what)
EXTRAS = {
    "tppc-warm": ("tppc", [], True, True, "tppc, delay from 12 s on"),
    "nfppc-ed-limit": (RECOMMENDED, [], False, False, "nfppc-ed, 1000 N·m limit"),
    "nfppc-ed-nowd": (RECOMMENDED, ["safety.divergence_ratio=0"], True, False, "nfppc-ed, ratio watchdog off"),
    "pd-nowd": ("pd", ["safety.divergence_ratio=0"], True, False, "pd, ratio watchdog off"),
}
# why a trial broke, in the tables
WHY = {"singularity": "S", "divergence": "W", "envelope": "E"}
WHAT = {"divergence": "divergence-watchdog fault"}


# -- snapshot of a run: everything that carries state from one tick to the next ------------------------


def snapshot(run: Run) -> dict[str, Any]:
    """A copy of the run's tick-to-tick state: plant (q, q̇, command ring, the held command, its
    counter, the integrator's work block), sensor (noise stream, filter) and controller (S, F)."""
    p, c = run.plant, run.ctrl
    snap: dict[str, Any] = {"q": p.q.copy(), "dq": p.dq.copy(), "ring": p._ring.copy(), "before": p._before.copy(),
                            "k": p._k, "W": p._W.copy(), "S": c.S.copy(), "F": c.F.copy(), "flags": c.flags}
    s = p.sensor
    if s is not None:
        snap["sensor"] = {"rng": copy.deepcopy(s._rng.bit_generator.state), "j": s._j, "first": s._first,
                          "Z": s.Z.copy(), "q_prev": s._q_prev.copy(), "v_f": s._v_f.copy(), "q": s.q.copy(),
                          "dq": s.dq.copy()}
    return snap


def restore(run: Run, snap: dict[str, Any]) -> None:
    """Put a snapshot back (in place: the arrays the simulation holds views of stay the same objects)."""
    p, c = run.plant, run.ctrl
    p.q[:] = snap["q"]
    p.dq[:] = snap["dq"]
    p._ring[:] = snap["ring"]
    p._before[:] = snap["before"]
    p._k = snap["k"]
    p._W[:] = snap["W"]
    c.S[:] = snap["S"]
    c.F[:] = snap["F"]
    c.flags = snap["flags"]
    s = p.sensor
    if s is not None:
        ss = snap["sensor"]
        s._rng.bit_generator.state = copy.deepcopy(ss["rng"])
        s._j, s._first = ss["j"], ss["first"]
        s.Z[:] = ss["Z"]
        s._q_prev[:] = ss["q_prev"]
        s._v_f[:] = ss["v_f"]
        s.q[:] = ss["q"]
        s.dq[:] = ss["dq"]


class Brancher:
    """Runs bursts from a snapshot of one controller's nominal run, taken one period before T0
    (the last RK4 stage of the period before T0 already sees a burst that starts at T0)."""

    def __init__(self, kind: str, preset: str = "paper-case1", overrides: list[str] | None = None,
                 warm: bool = False) -> None:
        """warm=True: the nominal run up to the snapshot has the ideal timing, the configured command delay
        acts from the snapshot on (its command path filled with the last command); for a controller that
        cannot get through case 1's transient with the delay (TPPC). Not a run from t = 0."""
        self.run: Run = build(load_config(preset, list(overrides or []), controller=kind))
        rate = self.run.cfg.rate_hz
        self.i0 = int(round(T0 * rate)) - 1
        p = self.run.plant
        ideal = p._ideal
        if warm:
            p._ideal = True  # advance() is then step(): the ideal zero-order hold
        res = simulate(self.run, keep_rows=False, stop=self.i0 - 1)
        last = simulate(self.run, stop=self.i0, start=self.i0 - 1, reset=False)
        assert last.rows is not None
        if warm:
            p._ideal = ideal
            p._ring[:] = last.rows["tau"][-1]
            p._before[:] = last.rows["tau"][-1]
            p._k = 0
        self.snap = snapshot(self.run)
        self.nominal_fault = self.run.ctrl.fault
        faults = [e for e in res.events + last.events if e.kind in ("singularity", "divergence")]
        self.nominal_fault_t = faults[0].t if faults else None
        self.nominal_why = (faults[0].kind if faults else "")

    def branch(self, shape: str, width: float, amplitude: float, ticks: int | None = None,
               early_stop: bool = True) -> tuple[np.ndarray, bool, str]:
        """Rows of the branched run with one burst from the snapshot, its fault flag and the fault's reason.

        With early_stop a run whose fault latched by 0.1 s after the burst stops there (it is broken:
        the latched safe torque never brings s back)."""
        r = self.run
        restore(r, self.snap)
        d = r.plant.dist
        d.bursts = np.array([[T0, width, SHAPES[shape]]])
        d.amplitude = np.full((1, r.cfg.n), amplitude)
        rate = r.cfg.rate_hz
        stop = self.i0 + (int(round((width + HORIZON + 0.5) * rate)) if ticks is None else ticks)
        mid = min(stop, self.i0 + int(round((width + 0.1) * rate))) if early_stop else stop
        res = simulate(r, stop=mid, start=self.i0, reset=False)
        rows = res.rows
        assert rows is not None
        if mid < stop and not r.ctrl.fault:
            more = simulate(r, stop=stop, start=mid, reset=False).rows
            assert more is not None
            rows = np.concatenate([rows, more])
        why = ""
        if r.ctrl.fault:
            why = "divergence" if r.ctrl.divergence else "singularity"
        return rows, r.ctrl.fault, why

    def trial(self, shape: str, width: float, amplitude: float) -> tuple[bool, float, str]:
        """(survived, recovery time after the burst [s], why it broke: '' / singularity / divergence / envelope)."""
        rows, fault, why = self.branch(shape, width, amplitude)
        ok, rec, sing = survives(rows, T0, T0 + width, HORIZON)
        if fault or sing:
            return False, float("inf"), why or "singularity"
        return ok, rec, "" if ok else "envelope"


def breaking_amplitude(b: Brancher, shape: str, width: float, hi: float = HI, tol: float = 1.0) -> tuple[float, str]:
    """Smallest amplitude (bisection to `tol` N·m, up to `hi`) that breaks the controller, and why it
    broke there; (0, why) if it had failed before the burst, (inf, '') if none up to `hi`."""
    ok, _, why = b.trial(shape, width, 0.0)
    if not ok:
        return 0.0, why
    ok, _, why = b.trial(shape, width, hi)
    if ok:
        return float("inf"), ""
    lo = 0.0
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        ok, _, w = b.trial(shape, width, mid)
        if ok:
            lo = mid
        else:
            hi, why = mid, w
    return hi, why


def timing_overrides(phase: float, delay: int) -> list[str]:
    return [f"plant.apply_phase={phase}", f"plant.delay_periods={delay}"]


def run_map(widths: tuple[float, ...], amps: tuple[float, ...], timings: tuple = TIMINGS,
            kinds: tuple[str, ...] = KINDS, progress: bool = True) -> dict:
    out: dict = {"t0": T0, "horizon_s": HORIZON, "hi": HI, "widths": list(widths), "amplitudes": list(amps),
                 "kinds": list(kinds), "timings": [t[0] for t in timings], "maps": {}, "break": {}, "why": {},
                 "recovery": {}, "extra": {}, "nominal": {}, "case2": {}, "gain_max": None}
    total = (len(kinds) + len(EXTRAS)) * len(timings) * len(SHAPES) * len(widths) \
        - sum(1 for t in timings if t[1] == 0.0 and t[2] == 0) * len(SHAPES) * len(widths)
    done = 0
    t_start = time.time()

    def tick(what: str) -> None:
        nonlocal done
        done += 1
        if progress:
            el = time.time() - t_start
            eta = el / done * (total - done)
            print(f"\r  {done}/{total} rows  {el:6.1f} s  (eta {eta:5.0f} s; {what})          ",
                  end="", file=sys.stderr, flush=True)

    for label, phase, delay in timings:
        for kind in kinds:
            b = Brancher(kind, overrides=NO_LIMIT + timing_overrides(phase, delay))
            if kind == RECOMMENDED:
                out["gain_max"] = b.run.cfg.controller.gain_max
            out["nominal"][f"{kind}/{label}"] = {"fault": bool(b.nominal_fault), "t": b.nominal_fault_t,
                                                 "why": b.nominal_why}
            for shape in SHAPES:
                key = f"{kind}/{shape}/{label}"
                grid = np.zeros((len(widths), len(amps)), dtype=bool)
                rec = np.full((len(widths), len(amps)), np.nan)
                brk, why = [], []
                for wi, w in enumerate(widths):
                    if b.nominal_fault:  # failed before the burst: every cell breaks
                        brk.append(0.0)
                        why.append(b.nominal_why)
                    else:
                        for ai, a in enumerate(amps):
                            ok, tr, _ = b.trial(shape, w, a)
                            grid[wi, ai] = ok
                            rec[wi, ai] = tr if ok else np.nan
                        x, y = breaking_amplitude(b, shape, w)
                        brk.append(x)
                        why.append(y)
                    tick(f"delay {label}, {kind}, {shape}, width {w}")
                out["maps"][key] = grid.tolist()
                out["recovery"][key] = [[None if not np.isfinite(x) else float(x) for x in row] for row in rec]
                out["break"][key] = brk
                out["why"][key] = why
        for name, (kind, extra, no_limit, warm, _) in EXTRAS.items():
            if warm and delay == 0 and phase == 0.0:
                continue  # the same as the map's own run
            b = Brancher(kind, overrides=(NO_LIMIT if no_limit else []) + timing_overrides(phase, delay) + extra,
                         warm=warm)
            for shape in SHAPES:
                key = f"{name}/{shape}/{label}"
                out["extra"][key] = []
                for w in widths:
                    out["extra"][key].append(list(breaking_amplitude(b, shape, w)))
                    tick(f"delay {label}, {name}, {shape}, width {w}")
        out["case2"][label] = case2(phase, delay)
    if progress:
        print(file=sys.stderr)
    return out


def case2(phase: float, delay: int) -> dict[str, Any]:
    """The recommended law on paper-case2 (160 N·m, 50 ms half-sine at 12 s, the preset's 1000 N·m limit)
    with this timing, a full run from t = 0: recovery after the burst, max |s|/ω, fault."""
    run = build(load_config("paper-case2", timing_overrides(phase, delay), controller=RECOMMENDED))
    res = simulate(run)
    rows = res.rows
    assert rows is not None
    shape, width, _ = CASE2
    ok, rec, sing = survives(rows, T0, T0 + width, HORIZON)
    m = rows["t"] >= T0
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.abs(rows["s"][m]) / rows["omega"][m]
    out_t = rows["t"][m][~(ratio < 1.0).all(axis=1)]
    return {"survived": bool(ok and not res.fault), "recovery_s": float(rec), "fault": bool(res.fault),
            "last_outside_ms_after_t0": float((out_t[-1] - T0) * 1000 + 1000 / run.cfg.rate_hz) if out_t.size
            else 0.0,
            "max_s_over_omega_after_t0": [float(np.nanmax(ratio[:, i])) for i in range(ratio.shape[1])],
            "max_abs_tau": float(np.nanmax(np.abs(rows["tau"][m])))}


# -- output ---------------------------------------------------------------------------------------------


def _cell(v: float, why: str, hi: float) -> str:
    if v == float("inf"):
        return f">{hi:.0f}"
    return f"{v:.0f}" + (f" {WHY[why]}" if why in WHY else "")


def _ratio(e: float, t: float) -> tuple[str, float]:
    if t <= 0:
        return "n/a", float("nan")
    if e == float("inf"):
        return f">{HI / t:.0f}×", float("inf")
    return f"{e / t:.1f}×", e / t


def plot(res: dict, outdir: Path) -> list[Path]:
    plt = _plots.require("the fragility maps")
    from matplotlib.colors import ListedColormap

    paths = []
    widths, amps, timings = res["widths"], res["amplitudes"], res["timings"]
    step = amps[1] - amps[0] if len(amps) > 1 else 25.0
    for kind in res["kinds"]:
        fig, axes = plt.subplots(len(timings), 2, figsize=(11, 1.0 + 2.0 * len(timings)), sharex=True,
                                 sharey=True, squeeze=False)
        for ti, label in enumerate(timings):
            for si, shape in enumerate(SHAPES):
                ax = axes[ti, si]
                key = f"{kind}/{shape}/{label}"
                grid = np.array(res["maps"][key], dtype=float)
                ax.imshow(grid, aspect="auto", origin="lower", cmap=ListedColormap(["#d62728", "#2ca02c"]),
                          vmin=0, vmax=1, interpolation="nearest",
                          extent=(amps[0] - step / 2, amps[-1] + step / 2, -0.5, len(widths) - 0.5))
                ax.set_yticks(range(len(widths)), [f"{w:g}" for w in widths])
                brk = res["break"][key]
                right = amps[-1] + step / 2
                inside = [(b, wi) for wi, b in enumerate(brk) if 0 < b <= right]
                if inside:
                    ax.plot([b for b, _ in inside], [wi for _, wi in inside], "k|", ms=11, mew=2)
                for wi, b in enumerate(brk):
                    if b > right:  # beyond the plotted range: its value at the right edge
                        txt = f">{res['hi']:.0f}" if b == float("inf") else f"{b:.0f}"
                        ax.annotate(f"{txt} ▸", (right, wi), xytext=(-3, 0), textcoords="offset points",
                                    ha="right", va="center", fontsize=8, bbox=_plots.LABEL_BOX)
                nom = res["nominal"].get(f"{kind}/{label}", {})
                if nom.get("fault"):
                    what = WHAT.get(nom["why"], nom["why"])
                    ax.text(0.5, 0.5, f"failed before the burst: {what} at t = {nom['t']:.3f} s",
                            transform=ax.transAxes, ha="center", va="center", fontsize=9, bbox=_plots.LABEL_BOX)
                ax.set_xlim(amps[0] - step / 2, right)
                ax.set_title(f"{shape} burst, command delay {label} period{'s' if label != '1' else ''}",
                             fontsize=9)
                if si == 0:
                    ax.set_ylabel("width [s]")
                if ti == len(timings) - 1:
                    ax.set_xlabel("burst amplitude [N·m] (both joints)")
        fig.suptitle(f"{kind}: burst at t = {res['t0']:g} s on case 1, no torque limit — green: survives "
                     "(no fault, back inside ±ω within 1 s); red: breaks; | = breaking amplitude",
                     fontsize=10)
        fig.tight_layout()
        p = outdir / f"fragility_{kind}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


def _tppc_ref(res: dict, shape: str, label: str, wi: int) -> tuple[float, bool]:
    """TPPC's breaking amplitude to compare with: its own, or (when it failed before the burst) the one
    with the delay from 12 s on; True when it is the latter."""
    t = res["break"][f"tppc/{shape}/{label}"][wi]
    warm = res["extra"].get(f"tppc-warm/{shape}/{label}")
    if t <= 0 and warm is not None:
        return warm[wi][0], True
    return t, False


def verdict(res: dict) -> tuple[list[str], dict[str, float]]:
    """Where the target (recommended ≥ 4× TPPC at every width) holds, per timing; and the smallest ratios."""
    lines, worst = [], {}
    for label in res["timings"]:
        fails, ratios, warm_used = [], [], False
        for shape in SHAPES:
            for wi, w in enumerate(res["widths"]):
                t, warm = _tppc_ref(res, shape, label, wi)
                warm_used |= warm
                e = res["break"][f"{RECOMMENDED}/{shape}/{label}"][wi]
                txt, r = _ratio(e, t)
                ratios.append(r)
                if not r >= 4.0:
                    fails.append(f"{shape} {w:g} s ({txt})")
        worst[label] = min(ratios) if ratios else float("nan")
        s = "s" if label != "1" else ""
        nom = res["nominal"].get(f"tppc/{label}", {})
        pre = ""
        if nom.get("fault"):
            pre = (f"TPPC itself fails in case 1's transient with this delay ({nom['why']} at t = {nom['t']:.3f} s, "
                   "before any burst), so against it the ratio is unbounded; against TPPC with the delay from 12 s "
                   "on: ")
        if not fails:
            lines.append(f"- delay {label} period{s}: {pre}**holds** at every width and both shapes "
                         f"(smallest ratio {_fmt_ratio(worst[label])}).")
        else:
            lines.append(f"- delay {label} period{s}: {pre}**does not hold** at " + ", ".join(fails)
                         + f" (smallest ratio {_fmt_ratio(worst[label])}).")
    return lines, worst


def _fmt_ratio(r: float) -> str:
    return "∞" if r == float("inf") else ("n/a" if not np.isfinite(r) else f"{r:.1f}×")


def _failed_before(res: dict) -> str:
    parts = []
    for kind in res["kinds"]:
        bad = [(label, res["nominal"][f"{kind}/{label}"]) for label in res["timings"]
               if res["nominal"].get(f"{kind}/{label}", {}).get("fault")]
        if bad:
            parts.append(f"`{kind}` with delay " + ", ".join(
                f"{label} ({WHAT.get(n['why'], n['why'])} at {n['t']:.3f} s)" for label, n in bad))
    return "; ".join(parts) if parts else "none did"


def _same_as_pd(res: dict) -> str:
    """How often the recommended law and `pd` break at the same amplitude (beyond its knee it is PD)."""
    if "pd" not in res["kinds"]:
        return ""
    pairs = [(a, b) for label in res["timings"] for shape in SHAPES
             for a, b in zip(res["break"][f"{RECOMMENDED}/{shape}/{label}"], res["break"][f"pd/{shape}/{label}"])]
    same = sum(a == b for a, b in pairs)
    c = load_config("paper-case1", controller=RECOMMENDED).controller
    gm, k, wtf, m = res["gain_max"][0], c.k[0], c.omega_tf[0], c.margin
    gamma = gm * ((1 - m) * wtf) ** 2 / k
    rho = knee(gamma, 0.5)
    why = (f"after t_f its knee is at ρ = {rho:.3g}: γ = K·((1 − m)ω_Tf)²/k = {gamma:.3g} ≤ 1, i.e. the "
           f"barrier's smallest local gain k/((1 − m)ω_Tf)² = {k / ((1 - m) * wtf) ** 2:.0f} is already above the "
           f"cap K = {gm:.0f}, so at t = 12 s the recommended law is u = −K s exactly, the `pd` baseline "
           "(ψ = 0, ξ = 0), and the barrier plays no part" if rho == 0.0 else
           f"under a burst that large it is beyond its knee (ρ = {rho:.3g} after t_f), where it is the PD law "
           "u = −K s + const, and the barrier plays no part")
    return f"`nfppc-ed` and `pd` break at the same amplitude in {same} of the {len(pairs)} cells: {why}."


def write_md(res: dict, outdir: Path, cmd: str) -> Path:
    kinds, hi = res["kinds"], res["hi"]
    gm = res["gain_max"]
    gm_txt = f"{gm[0]:.0f}" if isinstance(gm, list) else str(gm)
    extras = [n for n in EXTRAS if any(k.startswith(n + "/") for k in res["extra"])]
    lines = ["# Fragility map", "", f"Generated by `{cmd}`.", "",
             f"Case 1 (`paper-case1`), one burst at t0 = {res['t0']:g} s on both joints with the same amplitude, "
             "for each command timing: the command computed from the state at t_k acts from "
             "t_k + (D + apply_phase)·dt — `plant.delay_periods` D = 0, 1, 2 with `plant.apply_phase = 0` "
             "(delay 0, 1, 2 periods), and the real-time run's latch `plant.apply_phase = 0.7` with D = 0 "
             "(delay 0.7). The delay acts from t = 0 (a full run with that timing), except in the column "
             "*tppc, delay from 12 s on*. Kinds: `tppc`, the literal `nfppc`, `nfppc-ed` (the recommended law, "
             f"margin 0.1, gain cap `gain_max = \"auto\"` = {gm_txt} N·m·s/rad at 1 kHz), the baselines `pd` "
             "(u = −K s with K the same cap) and `ctc` (computed torque with the exact nominal model: "
             "model-based).",
             "",
             "**Broken** means any of: a singularity (|ξ| ≥ 1 or a non-finite torque); a divergence-watchdog "
             "fault (|s| > 10ω on a joint for 50 ms, or a non-finite state; the saturation criterion needs a "
             "torque limit) — a latched fault commands the safe torque for the rest of the run, so the "
             "controller never comes back inside the envelope; or |s_i| < ω_i not holding again within "
             f"{res['horizon_s']:g} s after the burst ends (`telemetry.metrics.survives`, plus the controller's "
             "fault latch). Breaking amplitude: bisection to 1 N·m, searched up to "
             f"{hi:.0f} N·m; `>{hi:.0f}` = it survives the whole range. After the amplitude, why it broke there: "
             "S = singularity, W = divergence-watchdog fault, E = not back inside the envelope within the "
             "horizon. 0 means the controller had already failed before the burst: " + _failed_before(res) + ".",
             "",
             "Method: each cell branches from a snapshot of the nominal run one period before 12 s — everything "
             "that carries state from one tick to the next: q, q̇, the plant's command ring and held command, "
             "the sensor's noise stream and filter, the controller's state — so a cell is bit-identical to a "
             "full run from t = 0 with the same burst (`tests/test_fragility.py`). *tppc, delay from 12 s on*: "
             "the nominal run with ideal timing up to the snapshot, then the delay, its command path filled with "
             "the last command (not a run from t = 0; there only so that TPPC has a breaking amplitude to "
             "compare with at all).",
             "",
             "**No torque limit**: the presets set `plant.torque_limit` and `safety.torque_limit` to 1000 N·m; the "
             "map overrides both with `[]` (`--set plant.torque_limit=[] --set safety.torque_limit=[]`), so "
             "it measures the control law, not the actuator, and stays comparable with the map made before the "
             "limit existed. With the limit kept, no law can reject a burst much beyond 1000 N·m: breaking there "
             "is the actuator, not the law. The column *nfppc-ed, 1000 N·m limit* is the recommended law with "
             "the presets' limit kept (there the saturation watchdog, 500 ms at the limit, counts too).",
             "",
             "The columns *… ratio watchdog off* repeat the bisection with `safety.divergence_ratio = 0`: they "
             "tell a break of the law from the watchdog's verdict that |s| stayed above 10ω for 50 ms. Beyond "
             "its knee the recommended law is a PD law with the gain cap K, so a step of amplitude A holds s "
             "near A/K: the ratio criterion fires once A/K > 10·ω_Tf, i.e. A > 10 · 0.03 · "
             f"{gm_txt} ≈ {10 * 0.03 * (gm[0] if isinstance(gm, list) else 0):.0f} N·m, about where "
             "`nfppc-ed` and `pd` break in the map under bursts of 0.1 s and longer (a shorter burst must be "
             "larger to hold s there for the 50 ms). With the watchdog's ratio criterion off neither breaks up "
             f"to {hi:.0f} N·m: the law itself comes back every time. " + _same_as_pd(res),
             ""]
    head = (["delay [periods]", "width [s]"] + list(kinds) + ["nfppc-ed / tppc"]
            + [EXTRAS[n][4] for n in extras])
    for shape in SHAPES:
        lines += [f"## {shape} burst", "", "| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
        for label in res["timings"]:
            for wi, w in enumerate(res["widths"]):
                cells = [_cell(res["break"][f"{k}/{shape}/{label}"][wi], res["why"][f"{k}/{shape}/{label}"][wi], hi)
                         for k in kinds]
                t, warm = _tppc_ref(res, shape, label, wi)
                e = res["break"][f"{RECOMMENDED}/{shape}/{label}"][wi]
                ratio = _ratio(e, t)[0] + ("*" if warm else "")
                ext = []
                for n in extras:
                    v = res["extra"].get(f"{n}/{shape}/{label}")
                    ext.append("—" if v is None else _cell(v[wi][0], v[wi][1], hi))
                lines.append(f"| {label} | {w:g} | " + " | ".join(cells) + f" | {ratio} | " + " | ".join(ext) + " |")
        lines += ["", "\\* against *tppc, delay from 12 s on* (TPPC with the delay from t = 0 has failed before "
                  "the burst).", ""]
    vlines, _ = verdict(res)
    lines += ["## The target: the recommended law's breaking amplitude ≥ 4× TPPC's", "",
              "At every width and both shapes (`>N×`: the recommended law survived the whole range, so the ratio "
              "is at least that):", ""] + vlines + [""]
    lines += ["## Recovery of the recommended law after the burst", "",
              "Recovery time: from the burst's end until |s| < ω holds on both joints for good (0 when s is back "
              "inside before the burst ends).", ""]
    for label in res["timings"]:
        rec = [(x, shape, res["widths"][wi], res["amplitudes"][ai]) for shape in SHAPES
               for wi, row in enumerate(res["recovery"][f"{RECOMMENDED}/{shape}/{label}"])
               for ai, x in enumerate(row) if x is not None]
        if rec:
            x, shape, w, a = max(rec)
            lines.append(f"- delay {label}: worst recovery time over the surviving cells of the map "
                         f"(amplitudes {res['amplitudes'][0]:g}–{res['amplitudes'][-1]:g} N·m, no limit): "
                         f"{x * 1000:.0f} ms after the burst ends ({shape}, {w:g} s, {a:g} N·m).")
    lines += ["", f"Case 2 as the preset has it (`paper-case2`: {CASE2[2]:g} N·m, {CASE2[1] * 1000:g} ms half-sine "
              "at 12 s, the 1000 N·m limit kept), a full run from t = 0 with each timing; the target is back "
              "inside ±ω within 10 ms after the burst:", "",
              "| delay [periods] | survived | recovery after the burst [ms] | back inside for good [ms after 12 s] "
              "| max \\|s\\|/ω after 12 s | max \\|τ\\| after 12 s [N·m] | target ≤ 10 ms |",
              "|---|---|---|---|---|---|---|"]
    for label in res["timings"]:
        c = res["case2"].get(label)
        if c is None:
            continue
        rec = c["recovery_s"]
        peak = ", ".join(f"{x:.3g}" for x in c["max_s_over_omega_after_t0"])
        met = "met" if c["survived"] and rec <= 0.010 else "**missed**"
        lines.append(f"| {label} | {'yes' if c['survived'] else '**no**'} | {rec * 1000:.1f} | "
                     f"{c['last_outside_ms_after_t0']:.0f} | {peak} | {c['max_abs_tau']:.0f} | {met} |")
    lines.append("")
    return _script.write_page(outdir / "fragility.md", lines, [(kind, f"fragility_{kind}.png") for kind in kinds])


def main(argv: list[str] | None = None) -> int:
    ap = _script.parser(__doc__, out="the PNGs and fragility.md", quick="coarse grid (for a smoke run)")
    ap.add_argument("--from-json", metavar="FILE", help="redraw the PNGs and fragility.md from the output of --json")
    a = ap.parse_args(argv)
    if _script.plots_missing("fragility.py", "the fragility maps"):  # before the long sweep, not after it
        return 2
    widths = (0.05, 0.2, 0.5) if a.quick else WIDTHS
    amps = tuple(float(x) for x in range(100, 1001, 300)) if a.quick else AMPLITUDES
    if a.from_json:
        res = json.loads(Path(a.from_json).read_text(), parse_constant=lambda c: float(c))
        for d in (res["break"],):
            for k, v in d.items():
                d[k] = [float(x) for x in v]
        for k, v in res["extra"].items():
            res["extra"][k] = [[float(x), y] for x, y in v]
        quick = len(res["widths"]) < len(WIDTHS)
    else:
        res = run_map(widths, amps)  # progress on stderr
        quick = a.quick
    outdir = Path(a.out)
    outdir.mkdir(parents=True, exist_ok=True)
    plot(res, outdir)
    write_md(res, outdir, "python tools/fragility.py" + (" --quick" if quick else ""))
    if a.json:
        print(json.dumps(res, indent=1, default=str))
    else:
        for key, brk in res["break"].items():
            print(f"{key:28s} break at " + ", ".join(f"{w:g}s:{b:.0f}" for w, b in zip(res["widths"], brk)))
        for label, c in res["case2"].items():
            print(f"case 2, delay {label}: survived={c['survived']} recovery={c['recovery_s'] * 1000:.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
