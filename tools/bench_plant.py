"""Benchmark of one control period of the plant, beside a naive allocating RK4 of the same model.

The plant of the paper-case1 preset (the paper's 2-DOF arm, eq. 44, with friction and the
paper's d(t); RK4 with 10 substeps per 1 ms period) is stepped in closed loop with the
preset's controller: the controller tick runs outside the timed window, `Plant.step(t, dt,
tau)` inside it (perf_counter_ns around each call, gc off, after a warm-up). The run is
restarted every 20 s of simulated time. Allocation per period by tracemalloc.

Beside it: a NAIVE RK4 written plainly below in pure Python + numpy (M, C, G, F and d(t)
typed from the paper, np.linalg.solve, new arrays everywhere), checked against the plant
over 1000 periods under the same torques (both the whole trajectory, and each period
alone from the plant's state), with its own p50 and the ratio naive/project.

A breakdown shows where one period goes: the Python wrapper, calling into numba, and the
RK4 kernel alone (called from a numba loop).

Target: p50 <= 20 µs per period.

    python tools/bench_plant.py [--quick] [--json] [--periods N] [--cpu N]
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import _bench as bench  # noqa: E402

import plant_emulator.plant as plant_mod  # noqa: E402
from rt_ctrl.config import Config, load_config  # noqa: E402
from rt_ctrl.reference import reference_kernel  # noqa: E402
from rt_ctrl.sim import Run, build  # noqa: E402

PRESET = "paper-case1"
TARGET_P50_US = 20.0
AGREE_PERIODS = 1000
AGREE_TOL = 1e-9  # on q (rad) and q̇ (rad/s), absolute


# -- the naive formulation ------------------------------------------------------------------------------

class NaivePlant:
    """The paper's 2-DOF arm (eq. 44, g1 with cos q1, Coulomb friction), d(t) of Section 4, classic RK4."""

    def __init__(self, m: list[float], l: list[float], J: list[float], g: float, friction: list[float],
                 substeps: int) -> None:
        self.m1, self.m2 = m
        self.l1, self.l2 = l
        self.J1, self.J2 = J
        self.g = g
        self.fric = np.array(friction, dtype=float)
        self.substeps = substeps
        self.x = np.zeros(4)  # (q1, q2, q̇1, q̇2)

    def M(self, q: np.ndarray) -> np.ndarray:
        m1, m2, l1, l2 = self.m1, self.m2, self.l1, self.l2
        c2 = math.cos(q[1])
        m11 = (m1 + m2) * l1**2 + m2 * l2**2 + 2 * m2 * l1 * l2 * c2 + self.J1
        m12 = m2 * l2**2 + m2 * l1 * l2 * c2
        m22 = m2 * l2**2 + self.J2
        return np.array([[m11, m12], [m12, m22]])

    def C(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        hc = self.m2 * self.l1 * self.l2 * math.sin(q[1])
        return np.array([[-hc * dq[1], -hc * (dq[0] + dq[1])], [hc * dq[0], 0.0]])

    def G(self, q: np.ndarray) -> np.ndarray:
        m1, m2, l1, l2, g = self.m1, self.m2, self.l1, self.l2, self.g
        c12 = math.cos(q[0] + q[1])
        return np.array([(m1 + m2) * l1 * g * math.cos(q[0]) + m2 * l2 * g * c12, m2 * l2 * g * c12])

    def F(self, dq: np.ndarray) -> np.ndarray:
        return self.fric * np.sign(dq)

    @staticmethod
    def d(t: float) -> np.ndarray:
        hf = 0.5 * math.sin(200 * math.pi * t)
        return np.array([math.sin(4 * t) + hf, math.cos(4 * t) + hf])

    def f(self, t: float, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """ẋ for M q̈ + C q̇ + G + F = τ - d (eq. 1)."""
        q, dq = x[:2], x[2:]
        rhs = tau - self.d(t) - self.C(q, dq) @ dq - self.G(q) - self.F(dq)
        return np.concatenate([dq, np.linalg.solve(self.M(q), rhs)])

    def step(self, t: float, dt: float, tau: np.ndarray) -> None:
        h = dt / self.substeps
        x = self.x
        for k in range(self.substeps):
            ts = t + k * h
            k1 = self.f(ts, x, tau)
            k2 = self.f(ts + h / 2, x + h / 2 * k1, tau)
            k3 = self.f(ts + h / 2, x + h / 2 * k2, tau)
            k4 = self.f(ts + h, x + h * k3, tau)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        self.x = x


def naive_from(cfg: Config) -> NaivePlant:
    p = cfg.section("plant")
    return NaivePlant(cfg.joints("plant", "m"), cfg.joints("plant", "l"), cfg.joints("plant", "J"), float(p["g"]),
                      cfg.joints("plant", "friction"), int(p["substeps"]))


# -- the closed loop that feeds the plant ---------------------------------------------------------------

class Loop:
    """prepare(i): run the controller tick i on the plant's state (untimed); return Plant.step's arguments."""

    def __init__(self, run: Run) -> None:
        self.run = run
        self.tau = np.zeros(run.cfg.n)
        self.reset()

    def reset(self) -> None:
        self.run.plant.reset()
        self.run.ctrl.reset()

    def __call__(self, i: int) -> tuple:
        r = self.run
        k = i % r.ticks
        if k == 0 and i > 0:
            self.reset()
        t = k * r.dt
        reference_kernel(t, r.ref.R, r.ref.q_d, r.ref.dq_d)
        r.ctrl.step(t, r.plant.q, r.plant.dq, r.ref.q_d, r.ref.dq_d, self.tau)
        return (t, r.dt, self.tau)


def agreement(cfg: Config, periods: int) -> dict[str, Any]:
    """Plant vs NaivePlant under the same closed-loop torques, from the same start."""
    run = build(cfg)
    loop = Loop(run)
    naive = naive_from(cfg)
    plant = run.plant
    naive.x = np.concatenate([plant.q, plant.dq])
    traj = 0.0
    one = 0.0
    for i in range(periods):
        t, dt, tau = loop(i)
        x0 = np.concatenate([plant.q, plant.dq])
        plant.step(t, dt, tau)
        naive.step(t, dt, tau)  # the whole trajectory
        traj = max(traj, float(np.max(np.abs(naive.x - np.concatenate([plant.q, plant.dq])))))
        alone = naive_from(cfg)  # this period alone, from the plant's state
        alone.x = x0
        alone.step(t, dt, tau)
        one = max(one, float(np.max(np.abs(alone.x - np.concatenate([plant.q, plant.dq])))))
    scale = float(np.max(np.abs(np.concatenate([plant.q, plant.dq]))))
    return {"periods": periods, "max_abs_diff_trajectory": traj, "max_abs_diff_one_period": one,
            "state_scale": scale, "tol": AGREE_TOL, "ok": bool(traj <= AGREE_TOL and one <= AGREE_TOL)}


# -- breakdown ------------------------------------------------------------------------------------------------

def breakdown(cfg: Config, periods: int, warmup: int) -> dict[str, Any]:
    """Where one period goes: Plant.step vs its kernel called from Python vs the kernel alone."""
    run = build(cfg)
    loop = Loop(run)
    for i in range(2000):  # into the run, on a realistic state
        run.plant.step(*loop(i))
    t, dt, tau = loop(2000)
    kern, args = bench.capture_call(plant_mod, "rk4_period", lambda: run.plant.step(t, dt, tau))
    q_at = next(k for k, x in enumerate(args) if x is run.plant.q)
    dq_at = next(k for k, x in enumerate(args) if x is run.plant.dq)
    q0, dq0 = run.plant.q.copy(), run.plant.dq.copy()

    def prep(i: int) -> tuple:  # the same period each time, from the same state
        args[q_at][:] = q0
        args[dq_at][:] = dq0
        return args

    def prep_step(i: int) -> tuple:
        run.plant.q[:] = q0
        run.plant.dq[:] = dq0
        return (t, dt, tau)

    empty = bench.empty_numba(args)
    m = min(periods, 20_000)
    wrap = bench.lat_stats(bench.time_calls(run.plant.step, prep_step, m, warmup))
    direct = bench.lat_stats(bench.time_calls(kern, prep, m, warmup))
    disp = bench.lat_stats(bench.time_calls(empty, prep, m, warmup))
    alone = bench.kernel_alone_us(kern, args, reps=2000)
    n_arrays = sum(isinstance(x, np.ndarray) for x in args)
    substeps = int(cfg.section("plant")["substeps"])
    return {"kernel": f"{kern.__module__}.{kern.__name__}", "args": len(args), "array_args": n_arrays,
            "plant_step_p50_us": wrap["p50_us"], "kernel_from_python_p50_us": direct["p50_us"],
            "empty_numba_call_p50_us": disp["p50_us"], "kernel_alone_us": alone,
            "per_derivative_us": alone / (4 * substeps), "empty_numba_call_alloc": bench.alloc_calls(empty, prep, 2000)}


# -- main -------------------------------------------------------------------------------------------------

def run_bench(periods: int, alloc_periods: int, naive_periods: int, warmup: int) -> dict[str, Any]:
    cfg = load_config(PRESET)
    p = cfg.section("plant")
    doc: dict[str, Any] = {"machine": bench.machine(), "preset": PRESET, "n": cfg.n, "substeps": int(p["substeps"]),
                           "rate_hz": cfg.rate_hz, "disturbance": cfg.section("disturbance")["base"],
                           "periods": periods, "alloc_periods": alloc_periods, "naive_periods": naive_periods,
                           "timer_overhead_ns": bench.timer_overhead_ns(), "target_p50_us": TARGET_P50_US}
    chk = agreement(cfg, AGREE_PERIODS)
    doc["agreement"] = chk
    if not chk["ok"]:
        raise SystemExit(f"bench_plant: the naive RK4 disagrees with the plant: trajectory "
                         f"{chk['max_abs_diff_trajectory']:.3g}, one period {chk['max_abs_diff_one_period']:.3g} "
                         f"> {AGREE_TOL:g}")
    run = build(cfg)
    loop = Loop(run)
    st = bench.lat_stats(bench.time_calls(run.plant.step, loop, periods, warmup))
    loop.reset()
    al = bench.alloc_calls(run.plant.step, loop, alloc_periods)
    doc["project"] = {**st, "alloc": al, "p50_verdict": bench.verdict(st["p50_us"], TARGET_P50_US),
                      "net_bytes_verdict": bench.verdict(al["net_bytes"], 0.0),
                      "peak_bytes_verdict": bench.verdict(al["peak_max_bytes"], 0.0)}
    # The naive plant in the same closed loop (the controller reads the project plant's state; the naive plant
    # integrates the same torques from the same start, so the two stay together, as checked above).
    run = build(cfg)
    loop = Loop(run)
    naive = naive_from(cfg)
    naive.x = np.concatenate([run.plant.q, run.plant.dq])

    def prep_naive(i: int) -> tuple:
        a = loop(i)
        run.plant.step(*a)
        return a

    nst = bench.lat_stats(bench.time_calls(naive.step, prep_naive, naive_periods, min(warmup, naive_periods)))
    nal = bench.alloc_calls(naive.step, prep_naive, min(alloc_periods, naive_periods))
    doc["naive"] = {**nst, "alloc": nal, "ratio_p50_naive_over_project": bench.ratio(nst["p50_us"], st["p50_us"])}
    try:
        doc["breakdown"] = breakdown(cfg, periods, warmup)
    except Exception as exc:  # noqa: BLE001 (a diagnostic over the plant's internals, which may change)
        doc["breakdown"] = {"error": str(exc)}
    return doc


def report(doc: dict[str, Any]) -> str:
    pr, nv = doc["project"], doc["naive"]
    rows = []
    for name, r in (("project Plant.step", pr), ("naive numpy RK4", nv)):
        a = r["alloc"]
        proj = r is pr
        rows.append([name, r["calls"], r["p50_us"], r["p90_us"], r["p99_us"], r["max_us"], r["over_100us"],
                     a["net_bytes"],
                     a["peak_p50_bytes"], f"<= {doc['target_p50_us']:g} {pr['p50_verdict']}" if proj else "",
                     "" if proj else f"{nv['ratio_p50_naive_over_project']:.0f}x"])
    c = doc["agreement"]
    out = [f"One plant period ({doc['preset']}: n = {doc['n']}, RK4 x {doc['substeps']} substeps per "
           f"{1e3 / doc['rate_hz']:g} ms, d(t) = {doc['disturbance']}), closed loop with the preset's controller "
           f"(untimed); gc off; perf_counter_ns pair ({doc['timer_overhead_ns']:.0f} ns) included",
           "", bench.table(["impl", "periods", "p50 µs", "p90 µs", "p99 µs", "max µs", ">100µs", "net B",
                            "peak B",
                            "target p50", "naive/project"], rows), "",
           f"agreement over {c['periods']} periods under the same torques: max |dx| = "
           f"{c['max_abs_diff_trajectory']:.2g} over the trajectory, {c['max_abs_diff_one_period']:.2g} for one "
           f"period from the same state (tol {c['tol']:g}; |x| up to {c['state_scale']:.2g})",
           f"allocation: Plant.step net {pr['alloc']['net_bytes']:.1f} B/period ({pr['net_bytes_verdict']}), "
           f"transient peak {pr['alloc']['peak_max_bytes']:.0f} B ({pr['peak_bytes_verdict']} against 0)"]
    b = doc.get("breakdown", {})
    if "error" in b:
        out += ["", f"breakdown unavailable: {b['error']}"]
    elif b:
        rows = [["Plant.step", b["plant_step_p50_us"], "p50"],
                [f"{b['kernel']} called from Python", b["kernel_from_python_p50_us"], "p50"],
                ["  the kernel alone, from a numba loop", b["kernel_alone_us"],
                 f"mean; {b['per_derivative_us'] * 1e3:.0f} ns per RK4 stage"],
                [f"  calling into numba ({b['args']} args, {b['array_args']} arrays), empty njit function",
                 b["empty_numba_call_p50_us"],
                 f"p50; transient {b['empty_numba_call_alloc']['peak_p50_bytes']:.0f} B per call"]]
        out += ["", "Breakdown of one period (the same period from one state, repeated):", "",
                bench.table(["part", "µs", "how"], rows)]
    return "\n".join(out)


COUNTS = bench.Counts("periods", timed=(40_000, 5000), alloc=(10_000, 2000), naive=(2000, 300), warmup=(2000, 500),
                      naive_what="RK4")  # 40000 periods: two 20 s runs


def main(argv: list[str] | None = None) -> int:
    return bench.counted_main(argv, __doc__, run_bench, report, COUNTS)


if __name__ == "__main__":
    sys.exit(main())
