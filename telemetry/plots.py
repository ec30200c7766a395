"""Plots of runs (matplotlib, headless): the reproduction figures and the audit report use these."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from telemetry import metrics

COLORS = {"tppc": "#1f77b4", "nfppc": "#d62728", "nfppc-ed": "#2ca02c"}


@dataclass
class Series:
    """One run to plot: a label, its rows, its events."""

    label: str
    rows: np.ndarray
    events: list[dict[str, Any]]

    @property
    def color(self) -> str:
        return COLORS.get(self.label, "k")

    @property
    def fault(self) -> tuple[float, str] | None:
        """(time, label) of the first failure: a singularity, else a fault event."""
        sing = metrics.singularities(self.rows)
        if sing:
            return sing[0]["t"], "singularity"
        for e in self.events:
            if e["kind"] == "fault":
                return float(e["t"]), "fault"
        return None

    @property
    def fault_t(self) -> float | None:
        f = self.fault
        return None if f is None else f[0]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _mark_fault(ax: Any, s: Series) -> None:
    f = s.fault
    if f is not None:
        tf, label = f
        ax.axvline(tf, color="r", lw=0.8, ls=":")
        ax.annotate(f"{label}\nt = {tf:.3f} s", (tf, 0.98), xycoords=("data", "axes fraction"),
                    fontsize=7, color="r", va="top", ha="left")


def _limits(ax: Any, vals: np.ndarray, good: np.ndarray, pad: float = 0.15) -> None:
    """y-limits from the values before any failure, so a divergent tail does not flatten the plot."""
    v = vals[good] if good.any() else vals
    v = v[np.isfinite(v)]
    if v.size:
        lo, hi = float(v.min()), float(v.max())
        span = hi - lo or max(abs(hi), 1e-3)
        ax.set_ylim(lo - pad * span, hi + pad * span)


def _good(s: Series) -> np.ndarray:
    tf = s.fault_t
    return np.ones(len(s.rows), bool) if tf is None else s.rows["t"] < tf + 0.05


def grid(series: Sequence[Series], n: int, title: str, ylabel: str, draw, out: Path,
         window: tuple[float, float] | None = None) -> Path:
    """A figure with one row per joint and one column per run; `draw(ax, series, joint)` fills a panel."""
    plt = _plt()
    fig, axes = plt.subplots(n, len(series), figsize=(4.2 * len(series), 2.6 * n), squeeze=False, sharex=True)
    for c, s in enumerate(series):
        for j in range(n):
            ax = axes[j, c]
            draw(ax, s, j)
            _mark_fault(ax, s)
            if window:
                ax.set_xlim(*window)
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_title(s.label, color=s.color, fontsize=10)
            if c == 0:
                ax.set_ylabel(f"joint {j + 1}: {ylabel}")
            if j == n - 1:
                ax.set_xlabel("t [s]")
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def draw_tracking(ax: Any, s: Series, j: int) -> None:
    r = s.rows
    ax.plot(r["t"], r["q_ref"][:, j], "k--", lw=1, label="q_d")
    ax.plot(r["t"], r["q"][:, j], color=s.color, lw=1.2, label="q")
    _limits(ax, np.concatenate([r["q"][:, j], r["q_ref"][:, j]]), np.concatenate([_good(s), _good(s)]))
    ax.legend(fontsize=7, loc="lower left")


def draw_envelope(ax: Any, s: Series, j: int) -> None:
    """s_j inside ±ω_j, with ψ on a twin axis when it moves."""
    r = s.rows
    ax.fill_between(r["t"], -r["omega"][:, j], r["omega"][:, j], color="0.85", label="±ω")
    ax.plot(r["t"], r["s"][:, j], color=s.color, lw=1, label="s")
    ax.set_yscale("symlog", linthresh=0.03)
    ax.set_ylim(-20, 20)
    ax.set_yticks([-10, -1, -0.1, 0, 0.1, 1, 10])
    psi = r["psi"][:, j]
    if (psi < 1).any():
        ax2 = ax.twinx()
        ax2.plot(r["t"], psi, color="#9467bd", lw=0.8, alpha=0.8)
        ax2.set_ylim(-0.05, 1.3)
        ax2.set_yticks([0.0, 0.5, 1.0])
        ax2.tick_params(axis="y", labelsize=7, colors="#9467bd")
        ax2.set_ylabel("ψ", color="#9467bd", fontsize=8)
    ax.legend(fontsize=7, loc="lower right")


def draw_error(ax: Any, s: Series, j: int) -> None:
    r = s.rows
    e = r["q"][:, j] - r["q_ref"][:, j]
    ax.plot(r["t"], e, color=s.color, lw=1)
    _limits(ax, e, _good(s))


def draw_torque(ax: Any, s: Series, j: int) -> None:
    r = s.rows
    ax.plot(r["t"], r["tau"][:, j], color=s.color, lw=0.8)
    _limits(ax, r["tau"][:, j], _good(s), pad=0.05)


def draw_eps(ax: Any, s: Series, j: int) -> None:
    r = s.rows
    ax.plot(r["t"], r["eps"][:, j], color=s.color, lw=1)
    _limits(ax, r["eps"][:, j], _good(s))


def lateness_histogram(rows: np.ndarray, out: Path) -> Path:
    """Histogram of wake-up lateness (µs), log count axis."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3))
    lat = rows["lateness_ns"] / 1e3
    ax.hist(lat, bins=100, color="#1f77b4")
    ax.set_yscale("log")
    ax.set_xlabel("wake-up lateness [µs]")
    ax.set_ylabel("ticks")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def mechanism(s: Series, joint: int, window: tuple[float, float], title: str, out: Path) -> Path:
    """One joint over a window: |s| against ω (log), ψ and ξ, and the torque, stacked."""
    plt = _plt()
    r = s.rows
    m = (r["t"] >= window[0]) & (r["t"] <= window[1])
    t = r["t"][m]
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    ax = axes[0]
    ax.semilogy(t, np.abs(r["s"][m, joint]), color=s.color, label="|s|")
    ax.semilogy(t, r["omega"][m, joint], "k--", label="ω")
    ax.set_ylabel("rad/s")
    ax.legend(fontsize=8)
    ax = axes[1]
    ax.plot(t, r["psi"][m, joint], color="#9467bd", label="ψ (7)")
    xi = np.clip(r["xi"][m, joint], -3, 3)
    ax.plot(t, xi, color=s.color, label="ξ = ψs/ω (12), clipped to ±3")
    ax.axhline(1, color="r", lw=0.6, ls=":")
    ax.axhline(-1, color="r", lw=0.6, ls=":")
    ax.set_ylim(-3.2, 3.2)
    ax.legend(fontsize=8)
    ax = axes[2]
    ax.plot(t, r["tau"][m, joint], color=s.color, label="τ (after the safety layer)")
    ax.set_ylabel("N·m")
    ax.set_xlabel("t [s]")
    ax.legend(fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
        _mark_fault(ax, s)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
