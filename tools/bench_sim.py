"""Benchmark of `rt-ctrl sim --preset paper-case1 --out <tmp>.mcap --quiet`, whole and in parts.

1. The command as a subprocess: wall time of the whole command, warm (one untimed run
   first, so numba's on-disk caches are filled), then --runs timed runs: min and median.
2. The same work in phases, in a fresh interpreter each time (N runs, median per phase):
   interpreter start, `import rt_ctrl.cli`, the imports `rt-ctrl sim` adds (rt_ctrl.sim,
   telemetry.mcap_sink), loading the config, scipy.linalg (which numba imports at its first
   dispatch when scipy is installed; timed apart), build (the first njit call), the first
   tick (numba loads the rest of its cached machine code), the loop without a sink, the
   MCAP write of the same rows (open, write, close), the summary, and what is left
   (interpreter exit: about 0.1 s once numba has compiled or loaded anything).
3. In this process: build and simulate with an McapSink (as the CLI does), per tick,
   beside the loop without a sink and the MCAP write alone.
4. `python -X importtime` of the CLI's imports: the top-level packages by cumulative time.

Target: <= 1 s wall for the warm command.

    python tools/bench_sim.py [--quick] [--json] [--runs N] [--cpu N]
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import _bench as bench  # noqa: E402

PRESET = "paper-case1"
TARGET_WALL_S = 1.0
BLOCK = 4096  # rows per write_rows call, as simulate() does

# Run in a fresh interpreter: the phases of `rt-ctrl sim` (cli.cmd_sim), each timed, as JSON on stdout.
# The loop runs without a sink and the same rows are then written to MCAP, so the two are told apart.
PHASES = r"""
import json, sys, time
T = [("start", time.perf_counter())]
def mark(name):
    T.append((name, time.perf_counter()))
import rt_ctrl.cli as cli
mark("import rt_ctrl.cli")
from rt_ctrl.sim import build, simulate
from telemetry.mcap_sink import McapSink
mark("import rt_ctrl.sim + telemetry.mcap_sink")
cfg = cli.load_config(sys.argv[2])
mark("load config")
try:  # numba's first dispatch imports scipy.linalg (its BLAS check) when scipy is installed: timed apart here
    import scipy.linalg
except ImportError:
    pass
mark("import scipy.linalg (numba's BLAS check at the first njit call)")
run = build(cfg)
mark("build (first njit call: numba sets up its target, loads cached code)")
simulate(run, keep_rows=False, stop=1)
mark("first tick (numba cache loads)")
res = simulate(run)
mark("loop (no sink)")
sink = McapSink(sys.argv[1], cfg.n, cfg.to_toml(), metadata={"controller": cfg.controller.kind,
                                                           "source": cfg.source, "mode": "sim"})
mark("MCAP open")
for ev in res.events:
    sink.write_event(ev)
rows = res.rows
for i in range(0, len(rows), int(sys.argv[3])):
    sink.write_rows(rows[i:i + int(sys.argv[3])])
mark("MCAP write rows")
sink.close()
mark("MCAP close (finish + fsync)")
text = cli._summary(cfg, res.rows, res.events, res.wall_s, None, "sim")
mark("summary")
out = {"phases": [[T[k][0], T[k][1] - T[k - 1][1]] for k in range(1, len(T))], "ticks": res.ticks,
       "loop_wall_s": res.wall_s}
print(json.dumps(out))
"""


def rt_ctrl_cmd() -> list[str]:
    """The `rt-ctrl` console script of this interpreter's environment (else python -m rt_ctrl.cli)."""
    exe = Path(sys.executable).parent / "rt-ctrl"
    if exe.exists():
        return [str(exe)]
    found = shutil.which("rt-ctrl")
    return [found] if found else [sys.executable, "-m", "rt_ctrl.cli"]


def _run(cmd: list[str], **kw: Any) -> tuple[float, subprocess.CompletedProcess]:
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, **kw)
    el = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"bench_sim: {' '.join(cmd)} failed ({p.returncode}):\n{p.stderr[-2000:]}")
    return el, p


def command_wall(tmp: Path, runs: int) -> dict[str, Any]:
    cmd = rt_ctrl_cmd() + ["sim", "--preset", PRESET, "--out", str(tmp / "bench.mcap"), "--force", "--quiet"]
    cold, _ = _run(cmd)  # warms numba's caches (cold only if they were empty)
    walls, loops = [], []
    for _ in range(runs):
        el, p = _run(cmd)
        walls.append(el)
        m = re.search(r"in ([0-9.]+) s wall", p.stdout)
        if m:
            loops.append(float(m.group(1)))
    med = statistics.median(walls)
    return {"cmd": " ".join(["rt-ctrl"] + cmd[len(rt_ctrl_cmd()):]), "first_s": cold, "walls_s": walls,
            "min_s": min(walls), "median_s": med, "mcap_bytes": (tmp / "bench.mcap").stat().st_size,
            "reported_sim_wall_s": statistics.median(loops) if loops else None,
            "verdict": bench.verdict(min(walls), TARGET_WALL_S), "median_verdict": bench.verdict(med, TARGET_WALL_S)}


def phases(tmp: Path, runs: int) -> dict[str, Any]:
    """Median seconds per phase over `runs` fresh interpreters, with interpreter start and exit."""
    starts = []
    for _ in range(runs):
        el, _ = _run([sys.executable, "-c", "pass"])
        starts.append(el)
    per: dict[str, list[float]] = {}
    walls, exits = [], []
    ticks = 0
    for _ in range(runs):
        el, p = _run([sys.executable, "-c", PHASES, str(tmp / "phases.mcap"), PRESET, str(BLOCK)])
        d = json.loads(p.stdout.strip().splitlines()[-1])
        ticks = d["ticks"]
        inside = 0.0
        for name, s in d["phases"]:
            per.setdefault(name, []).append(s)
            inside += s
        walls.append(el)
        exits.append(el - inside)
    start = statistics.median(starts)
    rows = [("interpreter start (python -c pass)", start)]
    rows += [(k, statistics.median(v)) for k, v in per.items()]
    rows.append(("interpreter exit and the rest (wall - start - phases)", statistics.median(exits) - start))
    return {"runs": runs, "ticks": ticks, "wall_median_s": statistics.median(walls),
            "phases_s": [[k, v] for k, v in rows]}


def in_process(tmp: Path, runs: int) -> dict[str, Any]:
    from rt_ctrl.config import load_config
    from rt_ctrl.sim import build, simulate
    from telemetry.mcap_sink import McapSink

    cfg = load_config(PRESET)
    run = build(cfg)
    simulate(run, keep_rows=False, stop=1)
    with_sink, loop_only, write_only = [], [], []
    for r in range(runs + 1):
        path = tmp / f"inproc{r}.mcap"
        sink = McapSink(path, cfg.n, cfg.to_toml(), metadata={"controller": cfg.controller.kind})
        t0 = time.perf_counter()
        res = simulate(run, sink=sink)
        sink.close()
        with_sink.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        res = simulate(run)
        loop_only.append(time.perf_counter() - t0)
        rows = res.rows
        assert rows is not None
        sink = McapSink(tmp / "inproc_w.mcap", cfg.n, cfg.to_toml())
        t0 = time.perf_counter()
        for i in range(0, len(rows), BLOCK):
            sink.write_rows(rows[i:i + BLOCK])
        sink.close()
        write_only.append(time.perf_counter() - t0)
        path.unlink()
    ticks = run.ticks

    def med(v: list[float]) -> float:
        return statistics.median(v[1:])  # the first round is a warm-up

    return {"runs": runs, "ticks": ticks, "with_sink_s": med(with_sink), "loop_only_s": med(loop_only),
            "mcap_write_s": med(write_only), "with_sink_us_per_tick": med(with_sink) / ticks * 1e6,
            "loop_only_us_per_tick": med(loop_only) / ticks * 1e6,
            "mcap_write_us_per_row": med(write_only) / ticks * 1e6}


def import_times() -> dict[str, Any]:
    """-X importtime of the CLI's imports: top-level packages (and rt_ctrl/telemetry modules) by cumulative µs."""
    code = "import rt_ctrl.cli, rt_ctrl.sim, telemetry.mcap_sink, telemetry.metrics"
    p = subprocess.run([sys.executable, "-X", "importtime", "-c", code], capture_output=True, text=True, check=True)
    top: dict[str, int] = {}
    ours: dict[str, int] = {}
    for ln in p.stderr.splitlines():
        m = re.match(r"import time:\s+(\d+) \|\s+(\d+) \|( *)(\S+)", ln)
        if not m:
            continue
        cum, depth, name = int(m.group(2)), len(m.group(3)), m.group(4)
        root = name.split(".")[0]
        if root in ("rt_ctrl", "telemetry", "plant_emulator"):
            ours[name] = max(ours.get(name, 0), cum)
        elif depth >= 1:
            top[root] = max(top.get(root, 0), cum)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import rt_ctrl.cli"], check=True)
    cli_wall = time.perf_counter() - t0
    return {"code": code, "top_packages_us": sorted(top.items(), key=lambda kv: -kv[1])[:10],
            "ours_us": sorted(ours.items(), key=lambda kv: -kv[1])[:10],
            "python_c_import_rt_ctrl_cli_wall_s": cli_wall}


def report(doc: dict[str, Any]) -> str:
    c = doc["command"]
    out = [f"`{c['cmd']}` as a subprocess, warm ({len(c['walls_s'])} timed runs after one untimed; first run "
           f"{c['first_s']:.2f} s; log {c['mcap_bytes'] / 1e6:.1f} MB):",
           "", bench.table(["wall min s", "wall median s", "sim wall printed s", "target", "verdict (min)",
                            "verdict (median)"],
                           [[c["min_s"], c["median_s"], c["reported_sim_wall_s"] or float("nan"),
                             f"<= {TARGET_WALL_S:g} s", c["verdict"], c["median_verdict"]]], nd=3), ""]
    p = doc["phases"]
    total = sum(v for _, v in p["phases_s"])
    out += [f"The same work in phases, fresh interpreter, median of {p['runs']} (sum {total:.3f} s; "
            f"whole wall {p['wall_median_s']:.3f} s):", "",
            bench.table(["phase", "s", "share"], [[k, v, f"{100 * v / total:.0f}%"] for k, v in p["phases_s"]],
                        nd=3), ""]
    ip = doc["in_process"]
    out += [f"In this process ({ip['ticks']} ticks, median of {ip['runs']} after a warm-up):", "",
            bench.table(["what", "s", "µs per tick"],
                        [["simulate with McapSink (+ close)", ip["with_sink_s"], ip["with_sink_us_per_tick"]],
                         ["simulate, no sink", ip["loop_only_s"], ip["loop_only_us_per_tick"]],
                         ["McapSink.write_rows of the same rows (+ close)", ip["mcap_write_s"],
                          ip["mcap_write_us_per_row"]]], nd=3), ""]
    it = doc["imports"]
    out += [f"Import time (python -X importtime -c '{it['code']}'), cumulative ms:",
            "  packages: " + ", ".join(f"{k} {v / 1e3:.0f}" for k, v in it["top_packages_us"]),
            "  project:  " + ", ".join(f"{k} {v / 1e3:.0f}" for k, v in it["ours_us"]),
            f"  wall of `python -c 'import rt_ctrl.cli'`: {it['python_c_import_rt_ctrl_cli_wall_s']:.3f} s"]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    bench.add_common_args(ap)
    ap.add_argument("--runs", type=int, help="timed runs of each kind (default 5; --quick 2)")
    a = ap.parse_args(argv)
    bench.setup(a)
    runs = a.runs or (2 if a.quick else 5)
    with tempfile.TemporaryDirectory(prefix="bench_sim_") as d:
        tmp = Path(d)
        doc: dict[str, Any] = {"machine": bench.machine(), "preset": PRESET, "target_wall_s": TARGET_WALL_S}
        doc["command"] = command_wall(tmp, runs)
        doc["phases"] = phases(tmp, runs)
        doc["in_process"] = in_process(tmp, runs)
        doc["imports"] = import_times()
    bench.emit(doc, a.json, report(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
