"""The `rt-ctrl` command line."""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from rt_ctrl import __version__
from rt_ctrl.config import Config, ConfigError, list_presets, load_config


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"rt-ctrl: error: {message} (see '{self.prog} --help')\n")


def _common(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group()
    src.add_argument("--config", metavar="FILE.toml", help="configuration file")
    src.add_argument("--preset", metavar="NAME", help="a preset (see 'rt-ctrl presets'); default paper-case1")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key (dotted, repeatable), e.g. --set controller.k=3")
    p.add_argument("--controller", metavar="KIND", help="controller kind: tppc, nfppc, nfppc-ed, recommended")
    p.add_argument("--duration", type=float, metavar="S", help="run length in seconds")
    p.add_argument("--out", metavar="FILE.mcap", help="MCAP log path (default runs/<time>-<preset>-<kind>.mcap)")
    p.add_argument("--no-log", action="store_true", help="write no MCAP log")
    p.add_argument("--bus", choices=["inproc", "zenoh", "can"], help="bus between controller and plant")
    p.add_argument("--rerun", choices=["off", "save", "spawn", "connect", "web"], default="off",
                   help="live view in Rerun (not yet available: off)")
    p.add_argument("--quiet", action="store_true", help="no progress display")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="rt-ctrl", description="Non-fragile prescribed performance control of a robot arm.")
    ap.add_argument("--version", action="version", version=f"rt-ctrl {__version__}")
    sub = ap.add_subparsers(dest="cmd", metavar="COMMAND", parser_class=_Parser)
    p = sub.add_parser("run", help="the main job (for now: the lock-step simulation, see README)")
    _common(p)
    p = sub.add_parser("sim", help="lock-step simulation, as fast as possible, logged to MCAP")
    _common(p)
    sub.add_parser("presets", help="list presets and controller kinds")
    return ap


def _load(a: argparse.Namespace) -> Config:
    if a.duration is not None and not (math.isfinite(a.duration) and a.duration > 0):
        raise ConfigError(f"--duration must be a positive number of seconds, got {a.duration}")
    return load_config(a.config or a.preset, a.overrides, a.controller, a.duration, preset=a.preset is not None)


def _default_out(cfg: Config) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    name = Path(cfg.source).stem
    return Path("runs") / f"{stamp}-{name}-{cfg.controller.kind}.mcap"


class _Progress:
    """A one-line progress display on a terminal (nothing otherwise)."""

    def __init__(self, enabled: bool, dt: float) -> None:
        self.enabled = enabled and sys.stderr.isatty()
        self.dt = dt
        self.t0 = time.perf_counter()
        self.last = 0.0

    def __call__(self, done: int, total: int) -> None:
        now = time.perf_counter()
        if not self.enabled or (now - self.last < 0.2 and done < total):
            return
        self.last = now
        frac = done / max(total, 1)
        bar = "#" * int(30 * frac)
        sys.stderr.write(f"\r  [{bar:30s}] {100 * frac:5.1f}%  t = {done * self.dt:7.2f} s  "
                         f"wall {now - self.t0:5.1f} s")
        if done >= total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def _summary(cfg: Config, rows: np.ndarray, events: list[dict[str, Any]], wall: float, out: Path | None,
             mode: str) -> str:
    from telemetry import metrics

    env = metrics.envelope(rows)
    sing = metrics.singularities(rows)
    windows = metrics.shift_windows(rows)
    trk = metrics.tracking(rows, cfg.controller.t_f)
    n = cfg.n
    sim_t = len(rows) / cfg.rate_hz

    def js(vals: list[float], fmt: str = "{:.5g}") -> str:
        return " ".join(fmt.format(v) for v in vals)

    lines = [
        f"rt-ctrl {mode}: {cfg.source}, controller {cfg.controller.kind}, {n} joints, "
        f"{cfg.rate_hz:g} Hz, {len(rows)} ticks ({sim_t:g} s simulated) in {wall:.2f} s wall "
        f"({sim_t / wall if wall > 0 else float('inf'):.0f}x real time)",
    ]
    lines += [f"  note: {x}" for x in cfg.notes]
    held = "held" if env["held"] else "VIOLATED"
    lines.append(f"  envelope |s| < omega: {held}; max |s|/omega per joint: {js(env['max_ratio_s'], '{:.5f}')}; "
                 f"max |xi|: {js(env['max_ratio'], '{:.5f}')}")
    if sing:
        lines.append(f"  singularities: {len(sing)} (first at t = {sing[0]['t']:.3f} s on joint "
                     f"{sing[0]['joint'] + 1}); control FAILED" if any(e["kind"] == "fault" for e in events)
                     else f"  singularities: {len(sing)}")
    else:
        lines.append("  singularities: none")
    lines.append(f"  shift windows: {len(windows)}")
    bound = [w / lam for w, lam in zip(cfg.controller.omega_tf, cfg.controller.lam)]
    lines.append(f"  tracking after t_f: max |e| = {js(trk['max_abs_e_after_tf'])} rad "
                 f"(bound omega_tf/lambda = {js(bound)})")
    lines.append(f"  max |tau|: {js([float(np.nanmax(np.abs(rows['tau'][:, i]))) for i in range(n)], '{:.1f}')} N·m")
    if out is not None:
        lines.append(f"  log: {out}")
    return "\n".join(lines)


def cmd_sim(a: argparse.Namespace, mode: str) -> int:
    from rt_ctrl.sim import build, simulate

    if a.bus not in (None, "inproc"):
        raise ConfigError(f"--bus {a.bus}: the bus transports are not built yet; only 'inproc' runs")
    if a.rerun != "off":
        raise ConfigError(f"--rerun {a.rerun}: the Rerun sink is not built yet; only 'off' runs")
    cfg = _load(a)
    run = build(cfg)
    if mode == "run":
        print("rt-ctrl run: the real-time run over a bus is not built yet; running the lock-step "
              "simulation in this process", file=sys.stderr)
    out = None if a.no_log else Path(a.out) if a.out else _default_out(cfg)
    sink = None
    if out is not None:
        from telemetry.mcap_sink import McapSink

        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            sink = McapSink(out, cfg.n, cfg.to_toml(), metadata={"controller": cfg.controller.kind,
                                                                  "source": cfg.source, "mode": mode})
        except OSError as exc:
            raise ConfigError(f"cannot write the log {out}: {exc.strerror or exc}") from None
    prog = _Progress(not a.quiet, run.dt)
    t0 = time.perf_counter()
    try:
        res = simulate(run, sink=sink, progress=prog)
    finally:
        if sink is not None:
            sink.close()
    wall = time.perf_counter() - t0
    assert res.rows is not None
    print(_summary(cfg, res.rows, res.events, wall, out, mode))
    return 0


def _skip_numba_blas_probe() -> None:
    """Numba probes scipy's BLAS on its first compile or cache load (importing scipy.linalg,
    about 0.3 s here) when scipy is installed. The control path uses no BLAS, so the command
    line blocks that probe; library users are unaffected."""
    sys.modules.setdefault("scipy.linalg.cython_blas", None)  # type: ignore[assignment]


def main(argv: list[str] | None = None) -> int:
    _skip_numba_blas_probe()
    ap = build_parser()
    a = ap.parse_args(argv)
    try:
        if a.cmd in (None, "run"):
            if a.cmd is None:
                a = ap.parse_args(["run", *(argv if argv is not None else sys.argv[1:])])
            return cmd_sim(a, "run")
        if a.cmd == "sim":
            return cmd_sim(a, "sim")
        if a.cmd == "presets":
            print(list_presets())
            return 0
    except ConfigError as exc:
        print(f"rt-ctrl: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rt-ctrl: interrupted", file=sys.stderr)
        return 130
    ap.error(f"unknown command {a.cmd}")


def entry() -> None:
    """Console entry point: flush and leave without module teardown (about 0.1 s with numba loaded)."""
    rc = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


if __name__ == "__main__":
    entry()
