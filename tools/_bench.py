"""Shared helpers of the benchmarks in tools/: per-call timing, allocation, tables, verdicts.

Timing: `time_calls` puts `time.perf_counter_ns()` around each call (so the figures
include about one timer read, see `timer_overhead_ns`), with the garbage collector
off, after a warm-up. Allocation: `alloc_calls` reads `tracemalloc` around each call;
`net` is what stays allocated after the calls (per call), `peak` the most that was
allocated at once during one call and freed again by its end (transient), both less
the same loop around a no-op. tracemalloc sees the Python allocators (objects, numpy
data, numba's NRT, which allocates through PyMem_RawMalloc), not a bare C malloc.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import os
import platform
import sys
import time
import tracemalloc
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

# prepare(i) puts the inputs of call i in place (outside the timed window) and returns
# the argument tuple of the call.
Prepare = Callable[[int], tuple]


def add_common_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--json", action="store_true", help="print one JSON document instead of the tables")
    ap.add_argument("--quick", action="store_true", help="fewer iterations (a smoke run; figures are rougher)")
    ap.add_argument("--cpu", type=int, metavar="N", help="pin this process to CPU N first")


def setup(a: argparse.Namespace) -> None:
    """Apply the common options (CPU pinning)."""
    if a.cpu is not None:
        os.sched_setaffinity(0, {a.cpu})


@contextlib.contextmanager
def gc_off() -> Iterator[None]:
    """Collect once, then keep the garbage collector off (as the real-time loop does)."""
    was = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


# The timed and traced loops are generated per argument count so that the call inside the window
# is a plain positional call `fn(a0, a1, ...)`, as in the real loop: `fn(*args)` costs a little
# more, and on a bound method with more than four arguments CPython mallocs an argument array.
_LOOP_SRC = """
def loop(fn, prepare, lo, hi, pc, lat):
    for i in range(lo, hi):
        {names} = prepare(i)
        t0 = pc()
        fn({names})
        t1 = pc()
        lat[i] = t1 - t0

def traced(fn, prepare, lo, hi, get, reset_peak, peaks):
    for i in range(lo, hi):
        {names} = prepare(i)
        before = get()[0]
        reset_peak()
        fn({names})
        peaks[i] = get()[1] - before
"""
_LOOPS: dict[int, dict[str, Any]] = {}


def _loops(nargs: int) -> dict[str, Any]:
    if nargs not in _LOOPS:
        names = ", ".join(f"a{k}" for k in range(nargs)) + ("," if nargs == 1 else "")
        ns: dict[str, Any] = {}
        exec(_LOOP_SRC.format(names=names), ns)  # noqa: S102 (a fixed template)
        _LOOPS[nargs] = ns
    return _LOOPS[nargs]


def time_calls(fn: Callable[..., Any], prepare: Prepare, n: int, warmup: int = 1000) -> np.ndarray:
    """Latency in ns of each of `n` calls fn(*prepare(i)), after up to `warmup` untimed calls."""
    loop = _loops(len(prepare(0)))["loop"]
    pc = time.perf_counter_ns
    lat = np.zeros(n, dtype=np.int64)
    with gc_off():
        loop(fn, prepare, 0, min(warmup, n), pc, lat)  # warm-up on the first inputs, discarded
        loop(fn, prepare, 0, n, pc, lat)
    return lat


def timer_overhead_ns(n: int = 100_000) -> float:
    """p50 in ns of two back-to-back perf_counter_ns() reads (the floor of any figure here)."""
    pc = time.perf_counter_ns
    lat = np.zeros(n, dtype=np.int64)
    with gc_off():
        for i in range(n):
            t0 = pc()
            t1 = pc()
            lat[i] = t1 - t0
    return float(np.median(lat))


def _noop(*_args: Any) -> None:
    return None


def _alloc_raw(fn: Callable[..., Any], prepare: Prepare, n: int) -> tuple[int, np.ndarray]:
    traced = _loops(len(prepare(0)))["traced"]
    get = tracemalloc.get_traced_memory
    peaks = np.zeros(n, dtype=np.int64)
    with gc_off():
        tracemalloc.start()
        try:
            # A first pass under tracing takes the one-time allocations (caches, first-call state).
            traced(fn, prepare, 0, min(n, 1000), get, tracemalloc.reset_peak, peaks)
            start = get()[0]
            traced(fn, prepare, 0, n, get, tracemalloc.reset_peak, peaks)
            end = get()[0]
        finally:
            tracemalloc.stop()
    return end - start, peaks


def alloc_calls(fn: Callable[..., Any], prepare: Prepare, n: int = 10_000) -> dict[str, float]:
    """Bytes allocated per call of fn(*prepare(i)) over n calls, less the same loop around a no-op.

    net_bytes: still allocated at the end, per call; peak_p50/peak_max: the transient
    peak of one call (allocated during it, freed by its end), median and worst.
    """
    base_net, base_peaks = _alloc_raw(_noop, prepare, n)
    net, peaks = _alloc_raw(fn, prepare, n)
    return {
        "calls": n,
        "net_bytes": max(0.0, (net - base_net) / n),
        "peak_p50_bytes": max(0.0, float(np.median(peaks)) - float(np.median(base_peaks))),
        "peak_max_bytes": max(0.0, float(np.median(peaks)) - float(np.median(base_peaks)),
                              float(peaks.max()) - float(base_peaks.max())),
    }


def lat_stats(lat_ns: np.ndarray) -> dict[str, float]:
    """p50/p90/p99/max (and mean, and how many calls took over 100 µs) of latencies in ns, as µs."""
    p50, p90, p99 = np.percentile(lat_ns, [50, 90, 99])
    return {"calls": int(lat_ns.size), "p50_us": p50 / 1e3, "p90_us": p90 / 1e3, "p99_us": p99 / 1e3,
            "max_us": float(lat_ns.max()) / 1e3, "mean_us": float(lat_ns.mean()) / 1e3,
            "over_100us": int(np.count_nonzero(lat_ns > 100_000))}


def verdict(value: float, limit: float) -> str:
    return "PASS" if value <= limit else "FAIL"


def ratio(a: float, b: float) -> float:
    return a / b if b > 0 else float("inf")


def fmt(x: Any, nd: int = 2) -> str:
    if isinstance(x, float):
        if x != x or x in (float("inf"), float("-inf")):
            return str(x)
        return f"{x:.{nd}f}"
    return str(x)


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]], nd: int = 2) -> str:
    """A plain aligned text table (numbers right-aligned)."""
    cells = [[fmt(c, nd) for c in r] for r in rows]
    widths = [max(len(h), *(len(r[j]) for r in cells)) if cells else len(h) for j, h in enumerate(headers)]
    num = [all(isinstance(r[j], (int, float)) for r in rows) for j in range(len(headers))]

    def line(vals: Sequence[str]) -> str:
        return "  ".join(v.rjust(w) if nm else v.ljust(w) for v, w, nm in zip(vals, widths, num)).rstrip()

    out = [line(headers), line(["-" * w for w in widths])]
    out += [line(r) for r in cells]
    return "\n".join(out)


def machine() -> dict[str, Any]:
    """What the figures were measured on."""
    import numba

    model = ""
    with contextlib.suppress(OSError):
        for ln in Path("/proc/cpuinfo").read_text().splitlines():
            if ln.startswith("model name"):
                model = ln.split(":", 1)[1].strip()
                break
    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "cpu": model,
        "cpus": os.cpu_count(),
        "affinity": sorted(os.sched_getaffinity(0)),
        "kernel": platform.release(),
        "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE"),
        "time": time.strftime("%Y-%m-%d %H:%M:%S"),
    }


def _plain(x: Any) -> Any:
    """JSON-ready: numpy scalars to Python, NaN and infinities to null."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def emit(doc: dict[str, Any], as_json: bool, text: str) -> None:
    """Print the JSON document or the text report."""
    if as_json:
        json.dump(_plain(doc), sys.stdout, indent=2, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(text)


@dataclass(frozen=True)
class Counts:
    """The iteration counts of a bench that times one call, traces its allocation and runs a naive version of it.

    Each pair is (default, with --quick). The options are --<unit>, --alloc-<unit> and --naive-<unit>; a
    --<unit> given wins over --quick, --quick caps --alloc-<unit> and --naive-<unit>.
    """

    unit: str  # "steps", "periods": what one timed call is
    timed: tuple[int, int]
    alloc: tuple[int, int]
    naive: tuple[int, int]
    warmup: tuple[int, int]
    naive_what: str = "version"  # what the naive version is, for --help


def counted_main(argv: list[str] | None, doc: str, run: Callable[..., dict[str, Any]],
                 report: Callable[[dict[str, Any]], str], c: Counts) -> int:
    """The main() of such a bench: parse the common options and the counts, run(timed, alloc, naive,
    warmup=...), print the report or the JSON document."""
    u = c.unit
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    add_common_args(ap)
    ap.add_argument(f"--{u}", type=int, help=f"timed {u} (default {c.timed[0]}; --quick {c.timed[1]})")
    ap.add_argument(f"--alloc-{u}", type=int, default=c.alloc[0],
                    help=f"{u} under tracemalloc (default {c.alloc[0]}; --quick at most {c.alloc[1]})")
    ap.add_argument(f"--naive-{u}", type=int, default=c.naive[0],
                    help=f"{u} of the naive {c.naive_what} (default {c.naive[0]}; --quick at most {c.naive[1]})")
    a = ap.parse_args(argv)
    setup(a)
    q = int(a.quick)
    alloc, naive = getattr(a, f"alloc_{u}"), getattr(a, f"naive_{u}")
    if a.quick:
        alloc, naive = min(alloc, c.alloc[1]), min(naive, c.naive[1])
    res = run(getattr(a, u) or c.timed[q], alloc, naive, warmup=c.warmup[q])
    emit(res, a.json, report(res))
    return 0


# -- looking inside one call: the numba kernel it makes, and what calling into numba costs ---------------

def capture_call(module: Any, name: str, call: Callable[[], Any]) -> tuple[Any, tuple]:
    """Run call() once with module.<name> wrapped; return (the original, the arguments it was called with).

    Used to find the kernel a wrapper (Plant.step, Controller.step) hands its arguments to,
    without depending on that kernel's signature.
    """
    orig = getattr(module, name)
    seen: list[tuple] = []

    def spy(*args: Any) -> Any:
        seen.append(args)
        return orig(*args)

    setattr(module, name, spy)
    try:
        call()
    finally:
        setattr(module, name, orig)
    if not seen:
        raise RuntimeError(f"{module.__name__}.{name} was not called")
    return orig, seen[-1]


def _numba_src(kind: str, nargs: int) -> str:
    names = ", ".join(f"a{k}" for k in range(nargs))
    if kind == "loop":
        return f"def loop(reps, {names}):\n    for _ in range(reps):\n        kern({names})\n"
    return f"def empty({names}):\n    return 0\n"


def kernel_alone_us(kern: Any, args: tuple, reps: int = 2000, rounds: int = 5) -> float:
    """Mean µs of kern(*args) called `reps` times from a numba loop (no Python -> numba call), best of rounds.

    Array arguments are copied first, so the caller's state is left alone.
    """
    from numba import njit

    ns: dict[str, Any] = {"kern": kern}
    exec(_numba_src("loop", len(args)), ns)  # noqa: S102 (a fixed template)
    loop = njit(ns["loop"])
    best = float("inf")
    for r in range(rounds + 1):
        a = tuple(x.copy() if isinstance(x, np.ndarray) else x for x in args)
        t0 = time.perf_counter_ns()
        loop(reps, *a)
        el = time.perf_counter_ns() - t0
        if r > 0:  # round 0 compiles
            best = min(best, el / reps / 1e3)
    return best


def empty_numba(args: tuple) -> Callable[..., Any]:
    """An njit function with an empty body taking arguments like `args` (compiled for them)."""
    from numba import njit

    ns: dict[str, Any] = {}
    exec(_numba_src("empty", len(args)), ns)  # noqa: S102 (a fixed template)
    fn = njit(ns["empty"])
    fn(*args)
    return fn
