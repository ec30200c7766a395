"""Run metrics from telemetry rows: envelope, singularities, shift windows, tracking, recovery.

The fragility map, the reproduction and `rt-ctrl audit` all use these (one definition).
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _onsets(flag: np.ndarray) -> np.ndarray:
    """Indices where a 0/1 column goes from 0 to 1 (index 0 counts if it starts at 1)."""
    f = flag != 0
    prev = np.concatenate(([False], f[:-1]))
    return np.flatnonzero(f & ~prev)


def envelope(rows: np.ndarray) -> dict[str, Any]:
    """Prescribed performance (17): |s_i| < ω_i. Also max |θ_i|/ω_i = max |ξ_i| (the transformed variable)."""
    s, w = rows["s"], rows["omega"]
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.abs(s) / w
    bad = ~(ratio < 1.0)  # NaN counts as a violation
    n = s.shape[1]
    violations = []
    for i in range(n):
        for a in _onsets(bad[:, i]):
            b = a + int(np.argmax(~bad[a:, i])) if (~bad[a:, i]).any() else len(rows)
            violations.append({"joint": i, "t_start": float(rows["t"][a]), "t_end": float(rows["t"][b - 1]),
                               "max_ratio": float(np.nanmax(ratio[a:b, i])) if np.isfinite(ratio[a:b, i]).any()
                               else float("inf")})
    xi = np.abs(rows["xi"])
    return {
        "held": not bool(bad.any()),
        "max_ratio_s": [float(np.nanmax(ratio[:, i])) if np.isfinite(ratio[:, i]).any() else float("inf")
                        for i in range(n)],
        "max_ratio": [float(np.nanmax(xi[:, i])) if np.isfinite(xi[:, i]).any() else float("inf")
                      for i in range(n)],
        "violation_ticks": [int(bad[:, i].sum()) for i in range(n)],
        "violations": violations,
    }


def singularities(rows: np.ndarray) -> list[dict[str, Any]]:
    """Singularity onsets (|ξ| >= 1 or non-finite), as {t, joint}."""
    out = []
    for i in range(rows["singular"].shape[1]):
        out += [{"t": float(rows["t"][a]), "joint": i} for a in _onsets(rows["singular"][:, i])]
    return sorted(out, key=lambda d: (d["t"], d["joint"]))


def shift_windows(rows: np.ndarray) -> list[dict[str, Any]]:
    """Shift windows (ψ active) per joint as {joint, t_start, t_end}."""
    out = []
    sh = rows["shifting"]
    for i in range(sh.shape[1]):
        on = sh[:, i] != 0
        for a in _onsets(on):
            rest = ~on[a:]
            b = a + int(np.argmax(rest)) if rest.any() else len(rows)
            out.append({"joint": i, "t_start": float(rows["t"][a]), "t_end": float(rows["t"][b - 1])})
    return sorted(out, key=lambda d: (d["t_start"], d["joint"]))


def tracking(rows: np.ndarray, t_f: list[float] | float) -> dict[str, Any]:
    """max |e_i| and RMS e_i after the prescribed convergence time t_f (per joint)."""
    e = rows["q"] - rows["q_ref"]
    n = e.shape[1]
    tfs = t_f if isinstance(t_f, list) else [t_f] * n
    mx, rms = [], []
    for i in range(n):
        m = rows["t"] >= tfs[i]
        ei = np.abs(e[m, i])
        mx.append(float(ei.max()) if ei.size else float("nan"))
        rms.append(float(np.sqrt(np.mean(ei * ei))) if ei.size else float("nan"))
    return {"max_abs_e_after_tf": mx, "rms_e_after_tf": rms}


def recovery_time(rows: np.ndarray, t_end: float) -> float:
    """Time after t_end until |s| < ω holds on every joint to the end of rows (inf if never)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        inside = (np.abs(rows["s"]) / rows["omega"] < 1.0).all(axis=1)
    if not inside[-1]:
        return float("inf")
    outside = np.flatnonzero(~inside)
    if outside.size == 0:
        return 0.0
    t_last = float(rows["t"][outside[-1]]) + float(rows["t"][1] - rows["t"][0] if len(rows) > 1 else 0.0)
    return max(0.0, t_last - t_end)


def survives(rows: np.ndarray, t0: float, t_end: float, horizon: float = 1.0) -> tuple[bool, float, bool]:
    """Fragility criterion: no singularity from t0 on, and back inside the envelope within `horizon`
    after the burst ends. Returns (survived, recovery time, singular)."""
    m = rows["t"] >= t0
    sing = bool(np.asarray(rows["singular"][m]).any()) or not np.isfinite(rows["tau"][m]).all()
    rec = recovery_time(rows[m], t_end)
    return (not sing) and rec <= horizon, rec, sing
