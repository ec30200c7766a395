"""Plots of runs (matplotlib, headless): the reproduction figures and the audit report use these.

matplotlib is an optional extra (`pip install 'rt-ctrl[plots]'`): it is imported only when a figure
is drawn, and `require()` turns its absence into a one-line PlotsUnavailableError.
Joints are numbered from 0, as in the rows, the events and the JSON report.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from telemetry import metrics
from telemetry.events import Event, Fault

# How to get matplotlib, for the one-line error when it is missing.
INSTALL_HINT = "pip install 'rt-ctrl[plots]'"
# Saved resolution; figure sizes below are chosen so that every figure is at least 1000 px wide.
DPI = 110
# Behind the text of a marker (fault, singularity) drawn over the data.
LABEL_BOX = {"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.75}
COLORS = {"tppc": "#1f77b4", "nfppc": "#d62728", "nfppc-ed": "#2ca02c"}


@dataclass
class Series:
    """One run to plot: a label, its rows, its events."""

    label: str
    rows: np.ndarray
    events: list[Event]  # telemetry.events records

    @property
    def color(self) -> str:
        return COLORS.get(self.label, "k")

    @property
    def fault(self) -> tuple[float, str] | None:
        """(time, label) of the first failure: a singularity, else a Fault record."""
        sing = metrics.singularities(self.rows)
        if sing:
            return sing[0]["t"], "singularity"
        return next(((float(e.t), "fault") for e in self.events if isinstance(e, Fault)), None)

    @property
    def fault_t(self) -> float | None:
        f = self.fault
        return None if f is None else f[0]


class PlotsUnavailableError(RuntimeError):
    """matplotlib cannot be imported (the `plots` extra is not installed); the message is one line."""


def require(what: str = "the figures") -> Any:
    """matplotlib.pyplot on the headless Agg backend, or PlotsUnavailableError naming the extra.

    `what` says who needs it, as the start of the message: "the audit report's figures"."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        installed = getattr(exc, "name", None) != "matplotlib"  # it is there, but something it needs is not
        why = f" (importing it failed: {' '.join(str(exc).split())})" if installed else ""
        raise PlotsUnavailableError(f"{what} need matplotlib{why}: {INSTALL_HINT}") from None
    return plt


def available() -> bool:
    """True when matplotlib can be imported (checked without drawing anything)."""
    try:
        require()
    except PlotsUnavailableError:
        return False
    return True


def _plt() -> Any:
    return require()


def _mark_fault(ax: Any, s: Series) -> None:
    f = s.fault
    if f is not None:
        tf, label = f
        ax.axvline(tf, color="r", lw=0.8, ls=":")
        ax.annotate(f"{label}\nt = {tf:.3f} s", (tf, 0.97), xycoords=("data", "axes fraction"),
                    xytext=(3, 0), textcoords="offset points", fontsize=8, color="r", va="top", ha="left",
                    annotation_clip=True, bbox=LABEL_BOX)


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


def _figure_legend(fig: Any, series: Sequence[Series]) -> None:
    """One legend for the whole figure, below the panels: every labelled artist once, never over data.
    With several runs, a line drawn in a run's colour is shown in grey (the column titles give the colours)."""
    from matplotlib.lines import Line2D

    run_colors = {s.color for s in series} if len(series) > 1 else set()
    handles: dict[str, Any] = {}
    for ax in fig.axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab and not lab.startswith("_") and lab not in handles:
                if isinstance(h, Line2D) and h.get_color() in run_colors:
                    h = Line2D([], [], color="0.35", lw=h.get_linewidth(), ls=h.get_linestyle())
                handles[lab] = h
    if handles:
        fig.legend(list(handles.values()), list(handles), loc="outside lower center", ncols=min(len(handles), 6),
                   fontsize=9, frameon=False)


def grid(series: Sequence[Series], n: int, title: str, ylabel: str, draw, out: Path,
         window: tuple[float, float] | None = None) -> Path:
    """A figure with one row per joint (joint 0 on top) and one column per run; `draw(ax, series, joint)`
    fills a panel. Constrained layout (nothing clipped, twin axes included) and one legend below."""
    plt = _plt()
    cols = len(series)
    fig, axes = plt.subplots(n, cols, figsize=(max(10.0, 4.8 * cols), 2.7 * n + 1.1), squeeze=False,
                             sharex=True, layout="constrained")
    for c, s in enumerate(series):
        for j in range(n):
            ax = axes[j, c]
            draw(ax, s, j)
            _mark_fault(ax, s)
            if window:
                ax.set_xlim(*window)
                f = s.fault
                if f is not None and f[0] < window[0]:  # its marker is off to the left: say so
                    ax.annotate(f"{f[1]} at t = {f[0]:.3f} s, before this window", (0.01, 0.97),
                                xycoords="axes fraction", fontsize=8, color="r", va="top", ha="left", bbox=LABEL_BOX)
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_title(s.label, color=s.color, fontsize=11)
            if c == 0:
                ax.set_ylabel(f"joint {j}: {ylabel}")
            if j == n - 1:
                ax.set_xlabel("t [s]")
    fig.suptitle(title, fontsize=12)
    _figure_legend(fig, series)
    fig.savefig(out, dpi=DPI)
    plt.close(fig)
    return out


def draw_tracking(ax: Any, s: Series, j: int) -> None:
    r = s.rows
    ax.plot(r["t"], r["q_ref"][:, j], "k--", lw=1, label="q_d (reference)")
    ax.plot(r["t"], r["q"][:, j], color=s.color, lw=1.2, label="q")
    _limits(ax, np.concatenate([r["q"][:, j], r["q_ref"][:, j]]), np.concatenate([_good(s), _good(s)]))


_SYMLOG_TICKS = [-10, -1, -0.1, 0, 0.1, 1, 10]


def draw_envelope(ax: Any, s: Series, j: int) -> None:
    """s_j inside ±ω_j, with ψ on a twin axis when it moves."""
    r = s.rows
    ax.fill_between(r["t"], -r["omega"][:, j], r["omega"][:, j], color="0.85", label="±ω")
    ax.plot(r["t"], r["s"][:, j], color=s.color, lw=1, label="s")
    ax.set_yscale("symlog", linthresh=0.03)
    ax.set_ylim(-20, 20)
    ax.set_yticks(_SYMLOG_TICKS, [f"{v:g}".replace("-", "−") for v in _SYMLOG_TICKS])
    psi = r["psi"][:, j]
    if (psi < 1).any():
        ax2 = ax.twinx()
        ax2.plot(r["t"], psi, color="#9467bd", lw=0.8, alpha=0.8, label="ψ (right axis)")
        ax2.set_ylim(-0.05, 1.3)
        ax2.set_yticks([0.0, 0.5, 1.0])
        ax2.tick_params(axis="y", labelsize=8, colors="#9467bd")
        ax2.set_ylabel("ψ", color="#9467bd", fontsize=9)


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
    fig, ax = plt.subplots(figsize=(10, 4), layout="constrained")
    lat = rows["lateness_ns"] / 1e3
    ax.hist(lat, bins=100, color="#1f77b4")
    ax.set_yscale("log")
    ax.set_xlabel("wake-up lateness [µs]")
    ax.set_ylabel("ticks")
    ax.set_title("wake-up lateness of the control loop")
    ax.grid(alpha=0.3)
    fig.savefig(out, dpi=DPI)
    plt.close(fig)
    return out


def note_figure(text: str, out: Path) -> Path:
    """A figure that only holds a note (a plot that has nothing to show, e.g. an untimed run's lateness)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10, 2.5), layout="constrained")
    ax.text(0.5, 0.5, text, ha="center", va="center", fontsize=12)
    ax.set_axis_off()
    fig.savefig(out, dpi=DPI)
    plt.close(fig)
    return out


def mechanism(s: Series, joint: int, window: tuple[float, float], title: str, out: Path) -> Path:
    """One joint (0-based) over a window: |s| against ω (log), ψ and ξ, and the torque, stacked;
    the legends sit to the right of the panels."""
    plt = _plt()
    r = s.rows
    m = (r["t"] >= window[0]) & (r["t"] <= window[1])
    t = r["t"][m]
    fig, axes = plt.subplots(3, 1, figsize=(11, 7.5), sharex=True, layout="constrained")
    ax = axes[0]
    ax.semilogy(t, np.abs(r["s"][m, joint]), color=s.color, label="|s|")
    ax.semilogy(t, r["omega"][m, joint], "k--", label="ω")
    ax.set_ylabel("rad/s")
    ax = axes[1]
    ax.plot(t, r["psi"][m, joint], color="#9467bd", label="ψ (7)")
    xi = np.clip(r["xi"][m, joint], -3, 3)
    ax.plot(t, xi, color=s.color, label="ξ = ψs/ω (12),\nclipped to ±3")
    ax.axhline(1, color="r", lw=0.6, ls=":", label="ξ = ±1")
    ax.axhline(-1, color="r", lw=0.6, ls=":")
    ax.set_ylim(-3.2, 3.2)
    ax.set_ylabel("ψ, ξ")
    ax = axes[2]
    ax.plot(t, r["tau"][m, joint], color=s.color, label="τ (after the\nsafety layer)")
    ax.set_ylabel("N·m")
    ax.set_xlabel("t [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        _mark_fault(ax, s)
        ax.legend(fontsize=9, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, frameon=False)
    fig.suptitle(title, fontsize=11)
    fig.savefig(out, dpi=DPI)
    plt.close(fig)
    return out
