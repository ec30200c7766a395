"""Benchmark of `Controller.step`: per-call latency and allocation, beside a naive numpy law.

For n = 2 and n = 7 joints and each kind (tppc, nfppc, nfppc-ed): p50/p90/p99/max of
`perf_counter_ns` around each call over --steps calls (after a warm-up, gc off), and the
bytes allocated per call by tracemalloc over --alloc-steps calls (net: kept; peak: the
transient high-water mark inside one call). Inputs are states near the reference:
t = (i mod 20000)·1 ms (a 20 s run, controller reset at each start) and per joint
ξ = s/ω wandering inside |ξ| < 0.45 with bursts (0.3 s, about 15% of the time per joint)
up to the barrier (|ξ| < 0.99) or, for nfppc-ed, past it (|ξ| < 1.5), so that the interior,
the barrier, nfppc's shift windows and nfppc-ed's beyond-the-knee branch all occur; the
coverage is printed.

Beside it: a NAIVE allocating numpy formulation of the same law with ψ = 1 (TPPC),
written plainly below, checked against the project's tppc to 1e-12 on every input
first, with its own p50 and allocation and the ratio naive/project.

Targets: p50 <= 2 µs at n = 2, <= 4 µs at n = 7; 0 bytes per step.

    python tools/bench_step.py [--quick] [--json] [--steps N] [--cpu N]
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import _bench as bench  # noqa: E402

from rt_ctrl import law  # noqa: E402
from rt_ctrl.envelope import omega  # noqa: E402
from rt_ctrl.law import Controller, Sig, step_kernel  # noqa: E402
from rt_ctrl.reference import paper_circle  # noqa: E402

KINDS = ("tppc", "nfppc", "nfppc-ed")
JOINTS = (2, 7)
TARGET_P50_US = {2: 2.0, 7: 4.0}
TARGET_BYTES = 0.0
PARAMS = dict(k=2.0, lam=20.0, omega0=1.0, omega_tf=0.03, t_f=2.0, tau=0.2, t_s=2.0)
DT = 1e-3
RUN_TICKS = 20_000  # one 20 s run at 1 kHz; the controller is reset at each run start
AGREE_TOL = 1e-12


def make_controller(kind: str, n: int) -> Controller:
    return Controller(kind, n, **PARAMS)


# -- inputs -------------------------------------------------------------------------------------------

BURST_S = 0.3  # a burst: 0.3 s during which |ξ| reaches the barrier (and beyond, for nfppc-ed)
BURST_FRAC = 0.15  # about this fraction of the time, per joint
CALM_XI = 0.45  # outside bursts |ξ| < 0.45 (below nfppc's trigger 1 - τ = 0.8)
CORR_S = 0.02  # correlation time of the wander of ξ


@njit(cache=True, nogil=True)
def _ar1(a: float, eta: np.ndarray, z: np.ndarray) -> None:
    b = math.sqrt(1.0 - a * a)
    z[0] = eta[0]
    for i in range(1, z.shape[0]):
        z[i] = a * z[i - 1] + b * eta[i]


def make_inputs(n: int, steps: int, beyond: bool, seed: int) -> dict[str, np.ndarray]:
    """States near the reference; ξ = s/ω wanders (AR(1), 20 ms) inside |ξ| < 0.45 and in bursts reaches
    the barrier (|ξ| < 0.99) or, with `beyond` (nfppc-ed), past it (|ξ| < 1.5)."""
    rng = np.random.default_rng(seed)
    T = (np.arange(steps) % RUN_TICKS) * DT
    ref = paper_circle(n)
    QD = np.empty((steps, n))
    DQD = np.empty((steps, n))
    W = np.empty(steps)
    for i, t in enumerate(T):
        qd, dqd = ref.at(float(t))
        QD[i] = qd
        DQD[i] = dqd
        W[i] = omega(float(t), PARAMS["omega0"], PARAMS["omega_tf"], PARAMS["t_f"])[0]
    z = np.empty((steps, n))
    for j in range(n):
        _ar1(math.exp(-DT / CORR_S), rng.normal(0.0, 1.5, steps), z[:, j])
    length = int(round(BURST_S / DT))
    starts = rng.random((steps, n)) < BURST_FRAC / BURST_S * DT
    c = np.cumsum(starts, axis=0)
    burst = (c - np.vstack([np.zeros((length, n)), c[:-length]])) > 0
    amp = np.where(burst, 1.5 if beyond else 0.99, CALM_XI)
    xi = amp * np.tanh(z)
    s = xi * W[:, None]
    e = rng.normal(0.0, 0.5, (steps, n)) * W[:, None] / PARAMS["lam"]
    de = s - PARAMS["lam"] * e  # (16): s = ė + Λe
    return {"T": T, "Q": QD + e, "DQ": DQD + de, "QD": QD, "DQD": DQD, "xi": xi, "burst": burst}


@njit(cache=True, nogil=True)
def _load(i: int, Q: np.ndarray, DQ: np.ndarray, QD: np.ndarray, DQD: np.ndarray, q: np.ndarray,
          dq: np.ndarray, qd: np.ndarray, dqd: np.ndarray) -> None:
    for j in range(q.shape[0]):
        q[j] = Q[i, j]
        dq[j] = DQ[i, j]
        qd[j] = QD[i, j]
        dqd[j] = DQD[i, j]


class Feed:
    """prepare(i): row i of the inputs into fixed buffers; reset the controller at a run start."""

    def __init__(self, inp: dict[str, np.ndarray], n: int, ctrl: Controller | None) -> None:
        self.inp = inp
        self.T = inp["T"].tolist()
        self.q, self.dq, self.qd, self.dqd, self.out = (np.zeros(n) for _ in range(5))
        self.ctrl = ctrl
        self.extra: tuple = ()

    def __call__(self, i: int) -> tuple:
        d = self.inp
        _load(i, d["Q"], d["DQ"], d["QD"], d["DQD"], self.q, self.dq, self.qd, self.dqd)
        if self.ctrl is not None and i % RUN_TICKS == 0:
            self.ctrl.reset()
        return (self.T[i], self.q, self.dq, self.qd, self.dqd, self.out) + self.extra


# -- the naive formulation ------------------------------------------------------------------------------

def naive_tppc(t: float, q: np.ndarray, dq: np.ndarray, q_d: np.ndarray, dq_d: np.ndarray, out: np.ndarray,
               k: np.ndarray, lam: np.ndarray, w0: np.ndarray, w_tf: np.ndarray, t_f: np.ndarray) -> np.ndarray:
    """TPPC written plainly in allocating numpy: u = -k ψ L ε with ψ = 1 (`out` is ignored)."""
    e = q - q_d  # (16)
    s = (dq - dq_d) + lam * e  # (16)
    if t <= 0.0:
        w = w0.copy()
    elif np.all(t >= t_f):
        w = w_tf.copy()
    else:
        w = (w0 - w_tf) * np.exp(-t_f * t / (t_f - t)) + w_tf  # (18)
    xi = s / w  # (12), θ = ψ s with ψ = 1
    eps = 0.5 * np.log((1.0 + xi) / (1.0 - xi))  # (22)
    L = 1.0 / ((1.0 - xi**2) * w)  # (25)
    return -k * 1.0 * L * eps  # (28), ψ = 1


def naive_params(n: int) -> tuple:
    p = PARAMS
    return tuple(np.full(n, float(p[x])) for x in ("k", "lam", "omega0", "omega_tf", "t_f"))


def check_naive(n: int, inp: dict[str, np.ndarray], steps: int) -> dict[str, Any]:
    """Project tppc and naive_tppc on every input: worst |Δτ| / max(1, |τ|)."""
    ctrl = make_controller("tppc", n)
    feed = Feed(inp, n, ctrl)
    par = naive_params(n)
    worst = 0.0
    worst_abs = 0.0
    for i in range(steps):
        a = feed(i)
        ctrl.step(*a)
        u = naive_tppc(*a, *par)
        d = np.abs(u - a[5])
        worst = max(worst, float(np.max(d / np.maximum(1.0, np.abs(a[5])))))
        worst_abs = max(worst_abs, float(d.max()))
        if ctrl.fault:
            raise RuntimeError("tppc latched a fault on the benchmark inputs (|xi| >= 1?)")
    return {"steps": steps, "max_rel_err": worst, "max_abs_err": worst_abs, "tol": AGREE_TOL,
            "ok": bool(worst <= AGREE_TOL)}


# -- coverage and the kernel alone --------------------------------------------------------------------

def coverage(kind: str, n: int, inp: dict[str, np.ndarray], steps: int) -> dict[str, float]:
    """Which branches the inputs exercise (an untimed pass)."""
    ctrl = make_controller(kind, n)
    feed = Feed(inp, n, ctrl)
    shifting = 0
    sing = 0
    windows = 0.0
    faults = 0
    for i in range(steps):
        a = feed(i)
        ctrl.step(*a)
        shifting += int(np.count_nonzero(ctrl.S[Sig.SHIFTING]))
        sing += int(np.count_nonzero(ctrl.S[Sig.SINGULAR]))
        if i % RUN_TICKS == RUN_TICKS - 1 or i == steps - 1:
            windows += float(ctrl.windows.sum())
            faults += int(ctrl.fault)
    ts = inp["T"][:steps]
    t_f = PARAMS["t_f"]
    xi = np.abs(inp["xi"][:steps])
    return {
        "joint_ticks": steps * n,
        "frac_abs_xi_ge_0.9": float(np.mean(xi >= 0.9)),
        "frac_abs_xi_ge_1": float(np.mean(xi >= 1.0)),
        "frac_burst": float(np.mean(inp["burst"][:steps])),
        "frac_shifting": shifting / (steps * n),  # nfppc: in a window; nfppc-ed: beyond the knee
        "frac_singular": sing / (steps * n),
        "shift_windows": windows,
        "faults": faults,
        "frac_omega_moving": float(np.mean((ts > 0) & (ts < t_f))),  # nfppc-ed recomputes its knee
    }


@njit(cache=True, nogil=True)
def _kernel_loop(T: np.ndarray, Q: np.ndarray, DQ: np.ndarray, QD: np.ndarray, DQD: np.ndarray, out: np.ndarray,
                 P: np.ndarray, S: np.ndarray, F: np.ndarray) -> None:
    for i in range(T.shape[0]):
        step_kernel(T[i], Q[i], DQ[i], QD[i], DQD[i], out, P, S, F)


def dispatch_probe(n: int, inp: dict[str, np.ndarray], steps: int, alloc_steps: int, warmup: int) -> dict[str, Any]:
    """Time and trace an empty njit function called with the arguments Controller.step hands to its kernel."""
    ctrl = make_controller("tppc", n)
    feed = Feed(inp, n, ctrl)
    _, args = bench.capture_call(law, "step_kernel", lambda: ctrl.step(*feed(0)))
    empty = bench.empty_numba(args)

    def prep(i: int) -> tuple:
        return args  # the body is empty: the values do not matter, their types and number do

    n_arrays = sum(isinstance(x, np.ndarray) for x in args)
    return {"n": n, **bench.lat_stats(bench.time_calls(empty, prep, steps, warmup)),
            "alloc": bench.alloc_calls(empty, prep, alloc_steps), "args": len(args), "array_args": n_arrays}


def _guard(fn: Any, *args: Any) -> Any:
    """The figure, or NaN when the project's internals it looks at have changed."""
    try:
        return fn(*args)
    except Exception as exc:  # noqa: BLE001 (a diagnostic; the main figures do not depend on it)
        print(f"bench_step: {fn.__name__} unavailable: {exc}", file=sys.stderr)
        return math.nan


def kernel_body_us(kind: str, n: int, inp: dict[str, np.ndarray], reps: int = 5) -> float:
    """Mean µs of step_kernel alone, called from a numba loop over one run (no dispatch from Python)."""
    ctrl = make_controller(kind, n)
    m = min(RUN_TICKS, inp["T"].size)
    args = [np.ascontiguousarray(inp[x][:m]) for x in ("T", "Q", "DQ", "QD", "DQD")]
    out = np.zeros(n)
    best = math.inf
    for r in range(reps + 1):
        ctrl.reset()
        t0 = time.perf_counter_ns()
        _kernel_loop(*args, out, ctrl.P, ctrl.S, ctrl.F)
        dt = time.perf_counter_ns() - t0
        if r > 0:
            best = min(best, dt / m / 1e3)
    return best


# -- main -------------------------------------------------------------------------------------------------

def run(steps: int, alloc_steps: int, naive_steps: int, warmup: int) -> dict[str, Any]:
    doc: dict[str, Any] = {"machine": bench.machine(), "params": PARAMS, "steps": steps, "alloc_steps": alloc_steps,
                           "naive_steps": naive_steps, "timer_overhead_ns": bench.timer_overhead_ns(),
                           "targets": {"p50_us": TARGET_P50_US, "bytes_per_step": TARGET_BYTES}, "results": []}
    for n in JOINTS:
        inputs = {False: make_inputs(n, steps, beyond=False, seed=n),
                  True: make_inputs(n, steps, beyond=True, seed=100 + n)}
        tppc_p50 = math.nan
        for kind in KINDS:
            inp = inputs[kind == "nfppc-ed"]
            ctrl = make_controller(kind, n)
            feed = Feed(inp, n, ctrl)
            lat = bench.time_calls(ctrl.step, feed, steps, warmup)
            st = bench.lat_stats(lat)
            al = bench.alloc_calls(ctrl.step, feed, min(alloc_steps, steps))
            res = {"n": n, "kind": kind, "impl": "project", **st, "alloc": al,
                   "kernel_body_us": _guard(kernel_body_us, kind, n, inp),
                   "coverage": coverage(kind, n, inp, min(steps, 2 * RUN_TICKS)),
                   "target_p50_us": TARGET_P50_US[n],
                   "p50_verdict": bench.verdict(st["p50_us"], TARGET_P50_US[n]),
                   "net_bytes_verdict": bench.verdict(al["net_bytes"], TARGET_BYTES),
                   "peak_bytes_verdict": bench.verdict(al["peak_max_bytes"], TARGET_BYTES)}
            if kind == "tppc":
                tppc_p50 = st["p50_us"]
            doc["results"].append(res)
        probe = _guard(dispatch_probe, n, inputs[False], steps, min(alloc_steps, steps), warmup)
        if isinstance(probe, dict):
            doc.setdefault("dispatch_probe", []).append(probe)
        # The naive law against the project's tppc.
        inp = inputs[False]
        chk = check_naive(n, inp, min(steps, naive_steps))
        if not chk["ok"]:
            raise SystemExit(f"bench_step: naive TPPC disagrees with the project's tppc at n={n}: "
                             f"max rel err {chk['max_rel_err']:.3g} > {AGREE_TOL:g}")
        feed = Feed(inp, n, None)
        feed.extra = naive_params(n)
        m = min(steps, naive_steps)
        st = bench.lat_stats(bench.time_calls(naive_tppc, feed, m, min(warmup, m)))
        al = bench.alloc_calls(naive_tppc, feed, min(alloc_steps, m))
        doc["results"].append({"n": n, "kind": "tppc", "impl": "naive-numpy", **st, "alloc": al, "check": chk,
                               "ratio_p50_naive_over_project": bench.ratio(st["p50_us"], tppc_p50)})
    return doc


def report(doc: dict[str, Any]) -> str:
    lat_rows, mem_rows, cov_rows = [], [], []
    for r in doc["results"]:
        a = r["alloc"]
        naive = r["impl"] != "project"
        lat_rows.append([r["n"], r["kind"], r["impl"], r["p50_us"], r["p90_us"], r["p99_us"], r["max_us"],
                         r["over_100us"], r.get("kernel_body_us", math.nan),
                         "" if naive else f"<= {r['target_p50_us']:g} {r['p50_verdict']}",
                         f"{r['ratio_p50_naive_over_project']:.1f}x" if naive else ""])
        mem_rows.append([r["n"], r["kind"], r["impl"], a["net_bytes"], a["peak_p50_bytes"], a["peak_max_bytes"],
                         "" if naive else r["net_bytes_verdict"], "" if naive else r["peak_bytes_verdict"]])
        if not naive:
            c = r["coverage"]
            cov_rows.append([r["n"], r["kind"], c["frac_burst"], c["frac_abs_xi_ge_0.9"], c["frac_abs_xi_ge_1"],
                             c["frac_shifting"], c["frac_singular"], int(c["shift_windows"]), c["faults"],
                             c["frac_omega_moving"]])
    out = [f"Controller.step latency: {doc['steps']} calls per case after a warm-up, gc off; the perf_counter_ns "
           f"pair itself ({doc['timer_overhead_ns']:.0f} ns) is included",
           "", bench.table(["n", "kind", "impl", "p50 µs", "p90 µs", "p99 µs", "max µs", ">100µs", "body µs",
                            "target p50", "naive/project p50"], lat_rows), "",
           "body µs: mean of step_kernel alone, called from a numba loop (the step without the Python -> numba "
           "call).", "",
           f"Allocation per step: tracemalloc over {doc['alloc_steps']} calls, less the same loop around a no-op",
           "", bench.table(["n", "kind", "impl", "net B", "peak B p50", "peak B max", "net = 0", "peak = 0"],
                           mem_rows, nd=1), "",
           "net: bytes still held after the calls, per call; peak: the most allocated at once inside one call "
           "(freed by its end).", ""]
    for r in doc["results"]:
        if r["impl"] != "project":
            c = r["check"]
            out.append(f"naive TPPC, n={r['n']}: agrees with the project's tppc on {c['steps']} inputs: "
                       f"max |dtau|/max(1, |tau|) = {c['max_rel_err']:.2g} (tol {c['tol']:g}), "
                       f"max |dtau| = {c['max_abs_err']:.2g} N·m")
    out += ["", "Calling into numba alone: an empty njit function given the arguments Controller.step hands to "
            "step_kernel:"]
    for d in doc.get("dispatch_probe", []):
        out.append(f"  n={d['n']}: {d['args']} arguments, {d['array_args']} arrays: p50 {d['p50_us']:.2f} µs, "
                   f"p99 {d['p99_us']:.2f} µs, transient peak {d['alloc']['peak_p50_bytes']:.0f} B per call")
    out.append("  (numba's NRT allocates one 48 B MemInfo per array argument through PyMem_RawMalloc and frees it "
               "on return)")
    out += ["", "Coverage of the inputs (an untimed pass; fractions of joint-ticks):", "",
            bench.table(["n", "kind", "burst", "|xi|>=0.9", "|xi|>=1", "shifting", "singular", "windows",
                         "faults", "omega moving"], cov_rows),
            "", "shifting: nfppc = inside a shift window (psi < 1); nfppc-ed = beyond the knee (xi clamped to rho). "
            "omega moving: t < t_f (nfppc-ed recomputes its knee)."]
    return "\n".join(out)


COUNTS = bench.Counts("steps", timed=(100_000, 10_000), alloc=(10_000, 2_000), naive=(20_000, 5_000),
                      warmup=(5000, 1000), naive_what="law")


def main(argv: list[str] | None = None) -> int:
    return bench.counted_main(argv, __doc__, run, report, COUNTS)


if __name__ == "__main__":
    sys.exit(main())
