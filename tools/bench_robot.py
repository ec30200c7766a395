"""Benchmark of the URDF robots: the plant period of the Panda and the UR5 beside the paper arm's, a
naive pinocchio RK4, `Controller.step` at n = 2 and n = 7, the α rule, and a 20 s Panda simulation.

1. Plant period, each preset in closed loop with its own controller (untimed, tools/bench_plant.py's
   loop; `Plant.step(t, dt, tau)` timed, gc off, after a warm-up): paper-case1 (the paper arm, eq. 44),
   panda and ur5 (rigid.aba inside the numba RK4 kernel, RK4 x 10 substeps a 1 ms period, the robot's
   gravity compensation once a period, Coulomb + viscous friction). Allocation per period by tracemalloc.
2. Beside them a NAIVE plant: the same RK4 written in Python calling pinocchio's `aba` at each of the
   40 stages a period (Ĝ by `computeGeneralizedGravity` once a period), the field's library used
   directly; checked first against the project's plant over 1000 periods under the same torques.
3. One ABA from Python: `pin.aba` and `rigid.aba`, and rigid.aba inside numba (no call from Python).
4. `Controller.step` for recommended (nfppc-ed), tppc and ctc at n = 2 (paper-case1, ctc on the
   paper arm's model) and n = 7 (panda, ctc on the Panda's URDF model: CRBA + RNEA each tick), on
   the states of a 20 s closed-loop run of the same kind (replayed; the torques are checked against
   the run's).
5. The α rule (`controller.alpha = "auto"`: M(q) at 2049 postures, inverses, eigenvalues), uncached.
6. `rt-ctrl sim --preset panda` (20 s) in this process, warm: load_config + build + simulate (no
   sink), the second of two runs; the paper arm's beside it.

Targets: the Panda's plant period p50 <= 100 µs; Controller.step at n = 7 p50 <= 4 µs.

    python tools/bench_robot.py [--quick] [--json] [--periods N] [--cpu N]
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import _bench as bench  # noqa: E402
from bench_plant import Loop, breakdown  # noqa: E402
from bench_step import Feed  # noqa: E402

from plant_emulator import rigid  # noqa: E402
from plant_emulator.robots import RobotError, pin_model  # noqa: E402
from rt_ctrl import arm  # noqa: E402
from rt_ctrl.config import Config, load_config  # noqa: E402
from rt_ctrl.sim import build, simulate  # noqa: E402

PRESETS = ("paper-case1", "panda", "ur5")
ROBOT_PRESETS = ("panda", "ur5")
KINDS = ("recommended", "tppc", "ctc")
STEP_PRESETS = {2: "paper-case1", 7: "panda"}
TARGET_PLANT_P50_US = 100.0  # the Panda's period
TARGET_STEP_P50_US = {2: 2.0, 7: 4.0}
AGREE_PERIODS = 1000
AGREE_TOL = 1e-9  # rad, rad/s: the naive pinocchio RK4 against the plant, absolute
ALPHA_ROUNDS = 3
SIM_SECONDS = 20.0


def _pin():  # type: ignore[no-untyped-def]
    try:
        import pinocchio
    except ImportError:
        raise SystemExit("bench_robot: needs the robots extra: pip install 'rt-ctrl[robots]'") from None
    return pinocchio


# -- the naive plant: RK4 in Python around pinocchio's ABA ------------------------------------------------

class PinPlant:
    """M q̈ + C q̇ + G + F(q̇) = τ + Ĝ(q_k) (eq. 1 with the robot's gravity compensation held over the period),
    classic RK4, pinocchio's aba for q̈ at every stage."""

    def __init__(self, cfg: Config) -> None:
        self.pin = _pin()
        p = cfg.section("plant")
        self.m = pin_model(p["model"])
        self.d = self.m.createData()
        self.fc = np.array(cfg.joints("plant", "friction"))
        self.fv = np.array(cfg.joints("plant", "viscous"))
        self.limit = np.array(cfg.joints("plant", "torque_limit"))
        self.comp = bool(p["gravity_comp"])
        self.substeps = int(p["substeps"])
        if float(p["g"]) != 9.81 or p["mass_scale"] != 1.0:
            raise SystemExit("bench_robot: the naive plant knows the URDF's own g and masses only")
        self.n = cfg.n
        self.x = np.zeros(2 * cfg.n)

    def f(self, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        n = self.n
        q, dq = x[:n], x[n:]
        ddq = self.pin.aba(self.m, self.d, q, dq, tau - self.fc * np.sign(dq) - self.fv * dq)
        return np.concatenate([dq, ddq])

    def step(self, t: float, dt: float, tau: np.ndarray) -> None:
        u = np.clip(tau, -self.limit, self.limit)
        if self.comp:
            u = u + self.pin.computeGeneralizedGravity(self.m, self.d, self.x[:self.n])
        h = dt / self.substeps
        x = self.x
        for _ in range(self.substeps):
            k1 = self.f(x, u)
            k2 = self.f(x + h / 2 * k1, u)
            k3 = self.f(x + h / 2 * k2, u)
            k4 = self.f(x + h * k3, u)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        self.x = x


def following(cfg: Config) -> tuple[Loop, PinPlant]:
    """The project's plant in its closed loop, and a PinPlant from the same start (it follows the loop's torques)."""
    loop = Loop(build(cfg))
    naive = PinPlant(cfg)
    naive.x = np.concatenate([loop.run.plant.q, loop.run.plant.dq])
    return loop, naive


def agreement(cfg: Config, periods: int) -> dict[str, Any]:
    """Plant vs PinPlant under the same closed-loop torques from the same start, over `periods`."""
    loop, naive = following(cfg)
    plant = loop.run.plant
    worst = 0.0
    for i in range(periods):
        t, dt, tau = loop(i)
        plant.step(t, dt, tau)
        naive.step(t, dt, tau)
        worst = max(worst, float(np.max(np.abs(naive.x - np.concatenate([plant.q, plant.dq])))))
    return {"periods": periods, "max_abs_diff": worst, "tol": AGREE_TOL, "ok": bool(worst <= AGREE_TOL)}


# -- 1, 2. plant periods ---------------------------------------------------------------------------------------

def plant_period(preset: str, periods: int, alloc_periods: int, warmup: int) -> dict[str, Any]:
    cfg = load_config(preset)
    run = build(cfg)
    loop = Loop(run)
    st = bench.lat_stats(bench.time_calls(run.plant.step, loop, periods, warmup))
    loop.reset()
    al = bench.alloc_calls(run.plant.step, loop, alloc_periods)
    doc = {"preset": preset, "n": cfg.n, "substeps": int(cfg.section("plant")["substeps"]), **st, "alloc": al}
    try:
        b = breakdown(cfg, min(periods, 5000), warmup)
        doc["kernel_alone_us"] = b["kernel_alone_us"]
        doc["per_stage_us"] = b["per_derivative_us"]
    except Exception as exc:  # noqa: BLE001 (a diagnostic over the plant's internals, which may change)
        doc["breakdown_error"] = str(exc)
    return doc


def naive_period(preset: str, periods: int, warmup: int) -> dict[str, Any]:
    loop, naive = following(load_config(preset))

    def prep(i: int) -> tuple:  # the project's plant carries the closed loop; the naive one follows its torques
        a = loop(i)
        loop.run.plant.step(*a)
        return a

    return {"preset": preset, **bench.lat_stats(bench.time_calls(naive.step, prep, periods, min(warmup, periods)))}


# -- 3. one ABA --------------------------------------------------------------------------------------------------

def one_aba(name: str, calls: int) -> dict[str, Any]:
    pin = _pin()
    m = pin_model(name)
    d = m.createData()
    n = m.nv
    model = arm.robot_model(name, [0.0] * n, [0.0] * n, 9.81)
    rng = np.random.default_rng(0)
    lim = arm.limits(name)
    qs = rng.uniform(lim.lower, lim.upper, (calls, n))
    vs = rng.uniform(-1.0, 1.0, (calls, n))
    taus = rng.uniform(-10.0, 10.0, (calls, n))
    Z, out = model.scratch(), np.zeros(n)
    q, v, tau = np.zeros(n), np.zeros(n), np.zeros(n)

    def prep_pin(i: int) -> tuple:
        q[:] = qs[i]
        v[:] = vs[i]
        tau[:] = taus[i]
        return (m, d, q, v, tau)

    def prep_rigid(i: int) -> tuple:
        prep_pin(i)
        return (model.params, q, v, tau, Z, out)

    p_pin = bench.lat_stats(bench.time_calls(pin.aba, prep_pin, calls, 1000))
    p_rig = bench.lat_stats(bench.time_calls(rigid.aba, prep_rigid, calls, 1000))
    alone = bench.kernel_alone_us(rigid.aba, prep_rigid(0), reps=20_000)
    return {"robot": name, "n": n, "pin_aba_p50_us": p_pin["p50_us"], "rigid_aba_p50_us": p_rig["p50_us"],
            "rigid_aba_in_numba_us": alone}


# -- 4. Controller.step -----------------------------------------------------------------------------------------

def step_case(n: int, kind: str, steps: int, alloc_steps: int, warmup: int) -> dict[str, Any]:
    """Controller.step of `kind` on the states of a 20 s closed-loop run of it (the preset STEP_PRESETS[n])."""
    cfg = load_config(STEP_PRESETS[n], controller=kind, duration=SIM_SECONDS)
    run = build(cfg)
    rows = simulate(run).rows
    assert rows is not None
    ticks = len(rows)
    idx = np.arange(max(steps, ticks)) % ticks
    inp = {"T": rows["t"][idx], "Q": rows["q"][idx], "DQ": rows["dq"][idx], "QD": rows["q_ref"][idx],
           "DQD": rows["dq_ref"][idx]}
    ctrl = run.ctrl
    feed = Feed(inp, n, ctrl)
    # the replay is the run: its torques, tick by tick, bit for bit
    same = True
    for i in range(ticks):
        a = feed(i)
        ctrl.step(*a)
        same = same and bool(np.array_equal(a[5], rows["tau"][i]))
    st = bench.lat_stats(bench.time_calls(ctrl.step, feed, steps, warmup))
    al = bench.alloc_calls(ctrl.step, feed, min(alloc_steps, steps))
    return {"n": n, "kind": kind, "preset": STEP_PRESETS[n], "canonical": ctrl.kind, **st, "alloc": al,
            "replay_is_the_run": same, "target_p50_us": TARGET_STEP_P50_US[n],
            "p50_verdict": bench.verdict(st["p50_us"], TARGET_STEP_P50_US[n])}


# -- 5, 6. the α rule, the whole simulation --------------------------------------------------------------------

def alpha_cost(name: str) -> dict[str, Any]:
    times = []
    for _ in range(ALPHA_ROUNDS):
        arm._mass_samples.cache_clear()
        arm.alpha_auto.cache_clear()
        t0 = time.perf_counter()
        arm.alpha_auto(name)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    arm.property1_alpha(name)  # on the cached samples
    p1 = time.perf_counter() - t0
    return {"robot": name, "samples": arm.ALPHA_SAMPLES + 1, "alpha_auto_s_min": min(times),
            "alpha_auto_s_median": statistics.median(times), "property1_cached_s": p1}


def sim_wall(preset: str, seconds: float) -> dict[str, Any]:
    """load_config + build + simulate (no sink) of `seconds`, twice; the second run's wall time."""
    out = {}
    for attempt in ("first", "second"):
        t0 = time.perf_counter()
        cfg = load_config(preset, duration=seconds)
        t1 = time.perf_counter()
        run = build(cfg)
        t2 = time.perf_counter()
        res = simulate(run, keep_rows=False)
        t3 = time.perf_counter()
        out[attempt] = {"load_config_s": t1 - t0, "build_s": t2 - t1, "simulate_s": t3 - t2, "total_s": t3 - t0}
    ticks = int(round(seconds * 1000.0))
    sec = out["second"]
    return {"preset": preset, "sim_s": seconds, "ticks": ticks, **out,
            "us_per_tick": sec["simulate_s"] / ticks * 1e6, "x_real_time": seconds / sec["total_s"],
            "ticks_simulated": res.ticks}


# -- main --------------------------------------------------------------------------------------------------------

def run_bench(periods: int, alloc_periods: int, naive_periods: int, warmup: int) -> dict[str, Any]:
    _pin()
    try:
        arm.limits("panda")
    except RobotError as exc:
        raise SystemExit(f"bench_robot: {exc}") from None
    doc: dict[str, Any] = {"machine": bench.machine(), "periods": periods, "alloc_periods": alloc_periods,
                           "naive_periods": naive_periods, "timer_overhead_ns": bench.timer_overhead_ns(),
                           "targets": {"panda_plant_p50_us": TARGET_PLANT_P50_US, "step_p50_us": TARGET_STEP_P50_US}}
    chk = {name: agreement(load_config(name), AGREE_PERIODS) for name in ROBOT_PRESETS}
    doc["agreement"] = chk
    for name, c in chk.items():
        if not c["ok"]:
            raise SystemExit(f"bench_robot: the naive pinocchio RK4 disagrees with the {name} plant: "
                             f"{c['max_abs_diff']:.3g} > {AGREE_TOL:g}")
    doc["plant"] = [plant_period(p, periods, alloc_periods, warmup) for p in PRESETS]
    paper = doc["plant"][0]["p50_us"]
    for r in doc["plant"]:
        r["ratio_to_paper"] = bench.ratio(r["p50_us"], paper)
    doc["naive"] = [naive_period(p, naive_periods, warmup) for p in ROBOT_PRESETS]
    for nv in doc["naive"]:
        proj = next(r for r in doc["plant"] if r["preset"] == nv["preset"])
        nv["ratio_to_project"] = bench.ratio(nv["p50_us"], proj["p50_us"])
    panda = next(r for r in doc["plant"] if r["preset"] == "panda")
    doc["panda_plant_verdict"] = bench.verdict(panda["p50_us"], TARGET_PLANT_P50_US)
    doc["aba"] = [one_aba(name, min(periods, 20_000)) for name in ROBOT_PRESETS]
    doc["step"] = [step_case(n, kind, max(periods, 20_000), alloc_periods, warmup) for n in STEP_PRESETS
                   for kind in KINDS]
    doc["alpha"] = [alpha_cost(name) for name in ROBOT_PRESETS]
    doc["sim"] = [sim_wall(p, SIM_SECONDS) for p in ("paper-case1", "panda")]
    return doc


def report(doc: dict[str, Any]) -> str:
    rows = []
    for r in doc["plant"]:
        verdict = f"<= {TARGET_PLANT_P50_US:g} {doc['panda_plant_verdict']}" if r["preset"] == "panda" else ""
        rows.append([f"{r['preset']} Plant.step", r["n"], r["p50_us"], r["p99_us"], r["max_us"],
                     r.get("per_stage_us", float("nan")), r["alloc"]["net_bytes"], r["alloc"]["peak_max_bytes"],
                     f"{r['ratio_to_paper']:.1f}x", "", verdict])
    for nv in doc["naive"]:
        n = next(r["n"] for r in doc["plant"] if r["preset"] == nv["preset"])
        rows.append([f"{nv['preset']} naive: RK4 in Python, pin.aba", n, nv["p50_us"], nv["p99_us"],
                     nv["max_us"], float("nan"), float("nan"), float("nan"),
                     f"{bench.ratio(nv['p50_us'], doc['plant'][0]['p50_us']):.0f}x",
                     f"{nv['ratio_to_project']:.1f}x", ""])
    agree = ", ".join(f"{k} {v['max_abs_diff']:.1g}" for k, v in doc["agreement"].items())
    out = [f"One plant period (RK4 x 10 substeps a 1 ms period), closed loop with the preset's controller (untimed); "
           f"gc off; perf_counter_ns pair ({doc['timer_overhead_ns']:.0f} ns) included; {doc['periods']} periods "
           f"(naive {doc['naive_periods']})", "",
           bench.table(["plant", "n", "p50 µs", "p99 µs", "max µs", "stage µs", "net B", "peak B", "/ paper",
                        "/ project", "target p50"], rows), "",
           "stage µs: one RK4 stage (q̈ by the model) inside the kernel, called from a numba loop.",
           f"naive vs project over {AGREE_PERIODS} periods under the same torques: max |dx| = {agree} "
           f"(tol {AGREE_TOL:g})", "", "One forward dynamics (ABA) call:", ""]
    out.append(bench.table(["robot", "pin.aba from Python µs", "rigid.aba from Python µs", "rigid.aba in numba µs"],
                           [[a["robot"], a["pin_aba_p50_us"], a["rigid_aba_p50_us"], a["rigid_aba_in_numba_us"]]
                            for a in doc["aba"]]))
    out += ["", "Controller.step on the states of a 20 s closed-loop run of the same kind (replayed):", ""]
    srows = [[s["n"], s["kind"], s["canonical"], s["preset"], s["p50_us"], s["p99_us"], s["max_us"],
              s["alloc"]["net_bytes"], s["alloc"]["peak_max_bytes"], "yes" if s["replay_is_the_run"] else "NO",
              f"<= {s['target_p50_us']:g} {s['p50_verdict']}"] for s in doc["step"]]
    out.append(bench.table(["n", "kind", "law", "preset", "p50 µs", "p99 µs", "max µs", "net B", "peak B",
                            "τ = run's", "target p50"], srows))
    out += ["", "The α rule (controller.alpha = \"auto\"), uncached:", ""]
    out.append(bench.table(["robot", "postures", "alpha_auto s (min)", "median", "property1_alpha s (cached M)"],
                           [[a["robot"], a["samples"], a["alpha_auto_s_min"], a["alpha_auto_s_median"],
                             a["property1_cached_s"]] for a in doc["alpha"]], nd=3))
    out += ["", f"A {SIM_SECONDS:g} s simulation in this process (load_config + build + simulate, no sink), "
            "the second of two runs:", ""]
    out.append(bench.table(["preset", "load s", "build s", "simulate s", "total s", "µs/tick", "x real time",
                            "first run total s"],
                           [[s["preset"], s["second"]["load_config_s"], s["second"]["build_s"],
                             s["second"]["simulate_s"], s["second"]["total_s"], s["us_per_tick"], s["x_real_time"],
                             s["first"]["total_s"]] for s in doc["sim"]], nd=3))
    return "\n".join(out)


# 20000 periods: one 20 s run; the Controller.step cases time at least that many steps
COUNTS = bench.Counts("periods", timed=(20_000, 4000), alloc=(5000, 1000), naive=(1000, 200),
                      warmup=(1000, 300), naive_what="pinocchio RK4")


def main(argv: list[str] | None = None) -> int:
    """The command line: the tables, or --json."""
    return bench.counted_main(argv, __doc__, run_bench, report, COUNTS)


if __name__ == "__main__":
    sys.exit(main())
