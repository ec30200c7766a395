"""Fragility map: which controllers survive a sudden burst at t = 12 s on case 1.

For step and half-sine bursts of each width and amplitude (the same on both joints), a
controller survives when no singularity occurs and |s| < ω holds again within 1 s after
the burst ends (telemetry.metrics.survives). Each cell branches from one snapshot of
the nominal run at t0, so the map is exact and fast. Writes a heatmap PNG per
controller and shape under docs/, and docs/fragility.md with the breaking amplitudes.

    python tools/fragility.py [--quick] [--json] [--out docs]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from plant_emulator.disturbance import SHAPES  # noqa: E402
from rt_ctrl.config import load_config  # noqa: E402
from rt_ctrl.sim import Run, build, simulate  # noqa: E402
from telemetry import plots as _plots  # noqa: E402  (matplotlib itself only when plotting)
from telemetry.metrics import survives  # noqa: E402

KINDS = ("tppc", "nfppc", "nfppc-ed")
WIDTHS = (0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5)
AMPLITUDES = tuple(float(a) for a in range(25, 1001, 25))
T0 = 12.0
HORIZON = 1.0


class Brancher:
    """Runs bursts from a snapshot of one controller's nominal run at T0."""

    def __init__(self, kind: str, preset: str = "paper-case1") -> None:
        self.run: Run = build(load_config(preset, controller=kind))
        self.i0 = int(round(T0 * self.run.cfg.rate_hz))
        simulate(self.run, keep_rows=False, stop=self.i0)
        r = self.run
        self.snap = (r.plant.q.copy(), r.plant.dq.copy(), r.ctrl.S.copy(), r.ctrl.F.copy())
        self.nominal_fault = r.ctrl.fault

    def trial(self, shape: str, width: float, amplitude: float) -> tuple[bool, float, bool]:
        r = self.run
        q, dq, S, F = self.snap
        r.plant.q[:] = q
        r.plant.dq[:] = dq
        r.ctrl.S[:] = S
        r.ctrl.F[:] = F
        d = r.plant.dist
        d.bursts = np.array([[T0, width, SHAPES[shape]]])
        d.amplitude = np.full((1, r.cfg.n), amplitude)
        stop = self.i0 + int(round((width + HORIZON + 0.5) * r.cfg.rate_hz))
        res = simulate(r, stop=stop, start=self.i0, reset=False)
        return survives(res.rows, T0, T0 + width, HORIZON)


def breaking_amplitude(b: Brancher, shape: str, width: float, hi: float = 4000.0, tol: float = 1.0) -> float:
    """Smallest amplitude (bisection to `tol` N·m, up to `hi`) that breaks the controller; inf if none."""
    if b.trial(shape, width, 0.0)[0] is False:
        return 0.0
    if b.trial(shape, width, hi)[0]:
        return float("inf")
    lo = 0.0
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if b.trial(shape, width, mid)[0]:
            lo = mid
        else:
            hi = mid
    return hi


def run_map(widths: tuple[float, ...], amps: tuple[float, ...], progress: bool = True) -> dict:
    out: dict = {"t0": T0, "horizon_s": HORIZON, "widths": list(widths), "amplitudes": list(amps), "maps": {},
                 "break": {}, "recovery": {}}
    total = len(KINDS) * len(SHAPES) * len(widths)
    done = 0
    t_start = time.time()
    for kind in KINDS:
        b = Brancher(kind)
        for shape in SHAPES:
            grid = np.zeros((len(widths), len(amps)), dtype=bool)
            rec = np.full((len(widths), len(amps)), np.nan)
            brk = []
            for wi, w in enumerate(widths):
                for ai, a in enumerate(amps):
                    ok, tr, _ = b.trial(shape, w, a)
                    grid[wi, ai] = ok
                    rec[wi, ai] = tr
                brk.append(breaking_amplitude(b, shape, w))
                done += 1
                if progress:
                    el = time.time() - t_start
                    print(f"\r  {done}/{total} rows  {el:5.1f} s  ({kind}, {shape}, width {w})   ",
                          end="", file=sys.stderr, flush=True)
            out["maps"][f"{kind}/{shape}"] = grid.tolist()
            out["recovery"][f"{kind}/{shape}"] = [[None if not np.isfinite(x) else float(x) for x in row]
                                                  for row in rec]
            out["break"][f"{kind}/{shape}"] = brk
    if progress:
        print(file=sys.stderr)
    return out


def plot(res: dict, outdir: Path) -> list[Path]:
    plt = _plots.require("the fragility maps")
    from matplotlib.colors import ListedColormap

    paths = []
    widths, amps = res["widths"], res["amplitudes"]
    for kind in KINDS:
        fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), sharey=True)
        for ax, shape in zip(axes, SHAPES):
            grid = np.array(res["maps"][f"{kind}/{shape}"], dtype=float)
            ax.imshow(grid, aspect="auto", origin="lower", cmap=ListedColormap(["#d62728", "#2ca02c"]),
                      vmin=0, vmax=1, extent=(amps[0] - 12.5, amps[-1] + 12.5, -0.5, len(widths) - 0.5))
            ax.set_yticks(range(len(widths)), [f"{w:g}" for w in widths])
            brk = res["break"][f"{kind}/{shape}"]
            ax.plot([min(b, amps[-1] + 12.5) for b in brk], range(len(widths)), "k|", ms=14, mew=2)
            ax.set_title(f"{kind}: {shape} burst at t = {res['t0']:g} s")
            ax.set_xlabel("burst amplitude [N·m] (both joints)")
        axes[0].set_ylabel("burst width [s]")
        fig.suptitle("green: survives (no singularity, back inside ±ω within 1 s); red: breaks; | = break",
                     fontsize=9)
        fig.tight_layout()
        p = outdir / f"fragility_{kind}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


def write_md(res: dict, outdir: Path, cmd: str) -> Path:
    lines = ["# Fragility map", "", f"Generated by `{cmd}`.", "",
             f"Case 1 (`paper-case1`), one burst at t0 = {res['t0']:g} s on both joints with the same amplitude. "
             "A controller survives when no singularity occurs (|ξ| >= 1 or a non-finite torque) and "
             f"|s_i| < ω_i holds again within {res['horizon_s']:g} s after the burst ends "
             "(`telemetry.metrics.survives`). Breaking amplitude: bisection to 1 N·m, searched up to 4000 N·m. "
             "A breaking amplitude of 0 means the controller had already failed before the burst (the literal "
             "NF-PPC's singularity at 1.34 s in case 1, `docs/reproduction.md`). No torque limit is applied "
             "(`plant.torque_limit` empty): with one, every controller breaks near the limit.",
             ""]
    for shape in SHAPES:
        lines += [f"## {shape}", "", "| width [s] | " + " | ".join(KINDS) + " | nfppc-ed / tppc |",
                  "|---" * (len(KINDS) + 2) + "|"]
        for wi, w in enumerate(res["widths"]):
            vals = [res["break"][f"{k}/{shape}"][wi] for k in KINDS]
            t, e = vals[0], vals[2]
            ratio = "∞" if e == float("inf") and t > 0 else (f"{e / t:.1f}×" if t > 0 else "n/a")
            cells = [">4000" if v == float("inf") else f"{v:.0f}" for v in vals]
            lines.append(f"| {w:g} | " + " | ".join(cells) + f" | {ratio} |")
        lines.append("")
    rec = [x for row in res["recovery"]["nfppc-ed/half-sine"] + res["recovery"]["nfppc-ed/step"]
           for x in row if x is not None]
    lines += [f"Worst recovery time of nfppc-ed over the whole grid: {max(rec):.3f} s after the burst ends.", "",
              "![tppc](fragility_tppc.png)", "", "![nfppc](fragility_nfppc.png)", "",
              "![nfppc-ed](fragility_nfppc-ed.png)", ""]
    p = outdir / "fragility.md"
    p.write_text("\n".join(lines))
    return p


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="coarse grid (for a smoke run)")
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    ap.add_argument("--out", default="docs", help="output folder for PNGs and fragility.md")
    a = ap.parse_args(argv)
    try:  # before the long sweep, not after it
        _plots.require("the fragility maps")
    except _plots.PlotsUnavailableError as exc:
        print(f"fragility.py: error: {exc}", file=sys.stderr)
        return 2
    widths = (0.05, 0.2, 0.5) if a.quick else WIDTHS
    amps = tuple(float(x) for x in range(100, 1001, 300)) if a.quick else AMPLITUDES
    res = run_map(widths, amps, progress=not a.json)
    outdir = Path(a.out)
    outdir.mkdir(parents=True, exist_ok=True)
    plot(res, outdir)
    write_md(res, outdir, "python tools/fragility.py" + (" --quick" if a.quick else ""))
    if a.json:
        print(json.dumps({k: res[k] for k in ("t0", "widths", "break")}, indent=1, default=str))
    else:
        for key, brk in res["break"].items():
            print(f"{key:22s} break at " + ", ".join(f"{w:g}s:{b:.0f}" for w, b in zip(widths, brk)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
