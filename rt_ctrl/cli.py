"""The `rt-ctrl` command line."""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from rt_ctrl import __version__
from rt_ctrl.config import Config, ConfigError, list_presets, load_config
from rt_ctrl.transport.base import BusError


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"rt-ctrl: error: {message} (see '{self.prog} --help')\n")


def _common(p: argparse.ArgumentParser, controller: bool = True) -> None:
    """The options of the commands that run a config; controller=False for the plant node alone."""
    src = p.add_mutually_exclusive_group()
    src.add_argument("--config", metavar="FILE.toml", help="configuration file")
    src.add_argument("--preset", metavar="NAME", help="a preset (see 'rt-ctrl presets'); default paper-case1")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key (dotted, repeatable), e.g. --set controller.k=3")
    p.add_argument("--duration", type=float, metavar="S", help="run length in seconds")
    p.add_argument("--bus", choices=["inproc", "zenoh", "can"], help="bus between controller and plant")
    if not controller:  # the plant logs nothing and shows nothing: the controller side does
        p.set_defaults(controller=None)
        return
    p.add_argument("--controller", metavar="KIND", help="controller kind: tppc, nfppc, nfppc-ed, recommended, pd, ctc")
    p.add_argument("--out", metavar="FILE.mcap", help="MCAP log path (default runs/<time>-<preset>-<kind>.mcap)")
    p.add_argument("--no-log", action="store_true", help="write no MCAP log")
    _rerun_args(p)
    p.add_argument("--quiet", action="store_true", help="no progress display")


def _rerun_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rerun", choices=["off", "save", "spawn", "connect", "web"], default="off",
                   help="also send the run to Rerun: save a .rrd, spawn the viewer, connect to a gRPC URL, "
                        "or serve the web viewer (loopback)")
    p.add_argument("--rrd", metavar="FILE.rrd", help="with --rerun save: the .rrd path (default beside the log)")
    p.add_argument("--connect", dest="rerun_url", metavar="URL",
                   help="with --rerun connect: the viewer's gRPC URL (default rerun+http://127.0.0.1:9876/proxy)")
    p.add_argument("--grpc-port", type=int, metavar="N",
                   help="with --rerun web: the gRPC server's port; with --rerun spawn: the viewer's (default 9876)")
    p.add_argument("--web-port", type=int, metavar="N", help="with --rerun web: the web viewer's HTTP port")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="rt-ctrl", description="Non-fragile prescribed performance control of a robot arm.")
    ap.add_argument("--version", action="version", version=f"rt-ctrl {__version__}")
    sub = ap.add_subparsers(dest="cmd", metavar="COMMAND", parser_class=_Parser)

    def command(name: str, summary: str, more: str = "") -> argparse.ArgumentParser:
        """A subcommand whose --help starts with its one-line summary (and more, when given)."""
        text = summary[0].upper() + summary[1:] + "." + (f" {more}" if more else "")
        return sub.add_parser(name, help=summary, description=text)

    p = command("run", "the main job: real-time run, plant emulator in its own process over the bus")
    _common(p)
    p = command("sim", "lock-step simulation, as fast as possible, logged to MCAP")
    _common(p)
    p = command("plant", "the plant emulator node alone (for two processes or two hosts)",
                "It logs nothing: the controller node (rt-ctrl ctrl) records the run.")
    _common(p, controller=False)
    p.add_argument("--mode", choices=["paced", "lockstep"], default="paced", help="paced (real time) or lock-step")
    p = command("ctrl", "the controller node alone (real time; the plant runs elsewhere)")
    _common(p)
    p.add_argument("--mode", choices=["paced", "lockstep"], default="paced",
                   help="paced: the real-time loop; lockstep: answer the plant's states one by one")
    p = command("router", "a Zenoh router session, for deployments without zenohd")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable), default tcp/127.0.0.1:7447")
    p = command("record", "record (or view) a run's telemetry over Zenoh from another process or host")
    p.add_argument("--from", dest="endpoints", action="append", default=[], metavar="ENDPOINT",
                   help="the run's telemetry endpoint (telemetry.publish_listen), default tcp/127.0.0.1:7448")
    p.add_argument("--robot", default="arm", help="robot name in the keys rt/{robot}/... (default arm)")
    p.add_argument("--out", metavar="FILE.mcap", help="MCAP path (default runs/<time>-record.mcap)")
    p.add_argument("--no-log", action="store_true", help="write no MCAP (view only)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after this long (default: until the run ends)")
    p.add_argument("--wait", type=float, default=30.0, metavar="S", help="give up after S s without telemetry")
    _rerun_args(p)
    p = command("replay", "an MCAP log to Rerun, with the live run's paths and blueprint")
    p.add_argument("file", metavar="FILE.mcap", help="an rt-ctrl MCAP log (a cut file is recovered)")
    p.add_argument("--rrd", metavar="OUT.rrd", help="save a .rrd (the default: FILE.rrd beside the log)")
    p.add_argument("--spawn", action="store_true", help="open the Rerun viewer")
    p.add_argument("--web", action="store_true", help="serve the web viewer on loopback (until Ctrl-C)")
    p.add_argument("--connect", dest="rerun_url", metavar="URL", help="stream to a viewer's gRPC URL")
    p.add_argument("--grpc-port", type=int, metavar="N",
                   help="with --web: the gRPC server's port; with --spawn: the viewer's (default 9876)")
    p.add_argument("--web-port", type=int, metavar="N", help="with --web: the web viewer's HTTP port")
    p = command("audit", "check a log: exit 0 held, 1 violations or faults, 2 unreadable")
    # the same arguments as telemetry.audit.add_arguments (not imported here: keeps start-up fast)
    p.add_argument("file", metavar="FILE.mcap", help="an rt-ctrl MCAP log")
    p.add_argument("--json", dest="json_out", action="store_true", help="print the report as JSON")
    p.add_argument("--report", dest="report_dir", metavar="DIR", help="write DIR/audit.md and PNG figures")
    command("presets", "list presets and controller kinds")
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
                     f"{sing[0]['joint']}); control FAILED" if any(e["kind"] == "fault" for e in events)
                     else f"  singularities: {len(sing)}")
    else:
        lines.append("  singularities: none")
    for d in (e for e in events if e["kind"] == "divergence"):  # the watchdog: a failure without a singularity
        lines.append(f"  divergence at t = {d['t']:.3f} s on joint {d['joint']}: {d['detail']}; control FAILED")
    lines.append(f"  shift windows: {len(windows)}")
    bound = [w / lam for w, lam in zip(cfg.controller.omega_tf, cfg.controller.lam)]
    lines.append(f"  tracking after t_f: max |e| = {js(trk['max_abs_e_after_tf'])} rad "
                 f"(bound omega_tf/lambda = {js(bound)})")
    lines.append(f"  max |tau|: {js([float(np.nanmax(np.abs(rows['tau'][:, i]))) for i in range(n)], '{:.1f}')} N·m")
    if out is not None:
        lines.append(f"  log: {out}")
    return "\n".join(lines)


def _out_path(a: argparse.Namespace, cfg: Config) -> Path | None:
    out = None if a.no_log else Path(a.out) if a.out else _default_out(cfg)
    if out is not None:
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            with open(out, "ab"):
                pass
        except OSError as exc:
            raise ConfigError(f"cannot write the log {out}: {exc.strerror or exc}") from None
    return out


def _check_rerun(a: argparse.Namespace) -> None:
    if a.rrd and a.rerun != "save":
        raise ConfigError("--rrd goes with --rerun save")
    if a.rerun_url and a.rerun != "connect":
        raise ConfigError("--connect URL goes with --rerun connect")
    _check_ports(a.rerun, a.grpc_port, a.web_port, "--rerun ")


def _check_ports(mode: str, grpc_port: int | None, web_port: int | None, flag: str) -> None:
    """--grpc-port / --web-port go with web (and spawn); a port in use, or spawn without a display, fails here."""
    if web_port is not None and mode != "web":
        raise ConfigError(f"--web-port goes with {flag}web")
    if grpc_port is not None and mode not in ("web", "spawn"):
        raise ConfigError(f"--grpc-port goes with {flag}web or {flag}spawn")
    if mode not in ("web", "spawn"):
        return
    from telemetry.rerun_sink import DEFAULT_VIEWER_PORT, _listens, check_display, check_port_free

    if mode == "spawn":
        if not _listens("127.0.0.1", grpc_port or DEFAULT_VIEWER_PORT):  # else that viewer is used
            check_display()
        return
    if grpc_port is not None and grpc_port == web_port:
        raise ConfigError(f"--grpc-port and --web-port are both {grpc_port}; they need two ports")
    for port, name in ((grpc_port, "--grpc-port"), (web_port, "--web-port")):
        if port is not None:
            check_port_free("127.0.0.1", port, name)


def _rerun_options(a: argparse.Namespace, out: Path | None) -> dict[str, Any] | None:
    """Options for telemetry.rerun_sink.make_sink from --rerun/--rrd/--connect, or None for off."""
    if a.rerun == "off":
        return None
    from telemetry.rerun_sink import sink_options

    rrd = a.rrd
    if a.rerun == "save" and rrd is None:
        rrd = str(out.with_suffix(".rrd")) if out else str(Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}.rrd")
        Path(rrd).parent.mkdir(parents=True, exist_ok=True)
    extra: dict[str, Any] = {}
    if a.grpc_port is not None:
        extra["port" if a.rerun == "spawn" else "grpc_port"] = a.grpc_port
    if a.web_port is not None:
        extra["web_port"] = a.web_port
    if a.rerun == "web" and not (a.cmd == "sim" and (getattr(a, "bus", None) or "inproc") == "inproc"):
        extra["announce"] = True  # the sink prints its URL where it opens (recorder, bus run); `sim` prints it here
    return sink_options(a.rerun, rrd=rrd, url=a.rerun_url, **extra)


def _open_sinks(a: argparse.Namespace, cfg: Config, out: Path | None, mode: str) -> Any:
    from rt_ctrl.launch import FanSink

    sinks: list[Any] = []
    if out is not None:
        from telemetry.mcap_sink import McapSink

        sinks.append(McapSink(out, cfg.n, cfg.to_toml(), metadata={"controller": cfg.controller.kind,
                                                                    "source": cfg.source, "mode": mode}))
    ro = _rerun_options(a, out)
    if ro is not None:
        from telemetry.rerun_sink import make_sink

        rs = make_sink(cfg.n, cfg.to_toml(), {"controller": cfg.controller.kind, "mode": mode}, **ro)
        print(f"rt-ctrl: {rs.describe()}", file=sys.stderr)
        sinks.append(rs)
    return FanSink(sinks) if sinks else None


def cmd_sim(a: argparse.Namespace, mode: str) -> int:
    from rt_ctrl.sim import build, simulate

    _check_rerun(a)
    cfg = _load(a)
    bus = a.bus or "inproc"
    if bus != "inproc":
        return cmd_sim_bus(a, cfg, bus)
    run = build(cfg)
    out = _out_path(a, cfg)
    sink = _open_sinks(a, cfg, out, mode)
    prog = _Progress(not a.quiet, run.dt)
    t0 = time.perf_counter()
    try:
        res = simulate(run, sink=sink, progress=prog)
        wall = time.perf_counter() - t0
        assert res.rows is not None
        print(_summary(cfg, res.rows, res.events, wall, out, mode), flush=True)
        if a.rerun == "web" and sink is not None:  # keep the web viewer up after the run
            print("rt-ctrl: serving the web viewer (URL above) until Ctrl-C or SIGTERM", file=sys.stderr, flush=True)
            for s_ in sink.sinks:
                if hasattr(s_, "serve"):
                    s_.serve()
    finally:
        if sink is not None:
            sink.close()
    return 0


def _skip_numba_blas_probe() -> None:
    """Numba probes scipy's BLAS on its first compile or cache load (importing scipy.linalg,
    about 0.3 s here) when scipy is installed. The control path uses no BLAS, so the command
    line blocks that probe; library users are unaffected."""
    sys.modules.setdefault("scipy.linalg.cython_blas", None)  # type: ignore[assignment]


def _pct(x: np.ndarray, scale: float = 1e-3) -> str:
    if x.size == 0:
        return "n/a"
    p = np.percentile(x, [50, 99, 99.9]) * scale
    return f"p50 {p[0]:.1f}, p99 {p[1]:.1f}, p99.9 {p[2]:.1f}, max {x.max() * scale:.1f} µs"


def _bus_lines(br) -> list[str]:
    from rt_ctrl.transport.base import REJECT_KINDS

    c = br.counters
    rej = {k: v for k, v in c.items() if k in REJECT_KINDS and v}
    return [f"  bus: {c.get('accepted', 0)} frames accepted, seq gaps {c.get('seq_gaps', 0)}, "
            f"rejected {sum(rej.values())} {rej if rej else ''}, foreign {c.get('foreign', 0)}"]


def _serve(br: Any) -> None:
    """--rerun web over a bus: keep the web viewer up after the run (and its summary), like `sim`."""
    if br.serving:
        sys.stdout.flush()
        print("rt-ctrl: serving the web viewer (URL above) until Ctrl-C or SIGTERM", file=sys.stderr, flush=True)
        br.serve_until_stopped()


def cmd_sim_bus(a: argparse.Namespace, cfg: Config, bus: str, spawn: bool = True) -> int:
    from rt_ctrl.launch import lockstep_over_bus

    out = _out_path(a, cfg)
    br = lockstep_over_bus(cfg, bus, out, progress=_Progress(not a.quiet, 1.0 / cfg.rate_hz), spawn=spawn,
                           rerun=_rerun_options(a, out))
    rep = br.report
    if br.rows is not None and len(br.rows):
        print(_summary(cfg, br.rows, rep.events, br.wall_s, out, f"sim --bus {bus}"))
    print("\n".join(_bus_lines(br) + [f"  lock-step re-sends: {rep.resends}; plant exit: {br.plant_exit}"]))
    _serve(br)
    if rep.fault:
        print(f"rt-ctrl: fault: {rep.fault}", file=sys.stderr)
        return 1
    return 0


def cmd_realtime(a: argparse.Namespace, spawn: bool) -> int:
    from rt_ctrl.launch import realtime_run

    _check_rerun(a)
    cfg = _load(a)
    bus = a.bus or cfg.section("bus")["kind"]
    out = _out_path(a, cfg)
    ro = _rerun_options(a, out)
    br = realtime_run(cfg, bus, out, spawn=spawn,
                      sinks=[("telemetry.rerun_sink:make_sink", ro)] if ro is not None else None)
    rep = br.report
    rows, events = None, rep.events
    if out is not None and out.exists():
        from telemetry.mcap_read import LogError, read_log

        try:
            log = read_log(out)
            rows, events = log.rows, log.events
        except LogError as exc:
            print(f"rt-ctrl: warning: could not read the log back: {exc}", file=sys.stderr)
    mode = "run" if spawn else "ctrl"
    if rows is not None and len(rows):
        print(_summary(cfg, rows, events, br.wall_s, out, mode))
        drops = [e for e in events if e["kind"] == "telemetry_drop"]
        if drops:
            print(f"  telemetry: {drops[-1]['detail']}")
    else:
        print(f"rt-ctrl {mode}: {rep.ticks} ticks in {br.wall_s:.2f} s (no log)")
    print(f"  loop: wake-up lateness {_pct(rep.lateness_ns)}")
    print(f"  loop: compute {_pct(rep.compute_ns)}; state age {_pct(rep.state_age_ns)}")
    print(f"  loop: {rep.overruns} overruns ({rep.skipped} ticks skipped), {rep.stalls} host stalls, "
          f"{rep.no_new_state} ticks without a new state; exit: {rep.fault or rep.exit_reason}")
    print("\n".join(_bus_lines(br) + [f"  plant exit: {br.plant_exit}"]))
    _serve(br)
    if rep.fault:
        print(f"rt-ctrl: fault: {rep.fault}", file=sys.stderr)
        return 1
    return 0


def cmd_plant(a: argparse.Namespace) -> int:
    from plant_emulator.node import main_exit
    from rt_ctrl.launch import plant_node, plant_port

    cfg = _load(a)
    bus = a.bus or cfg.section("bus")["kind"]
    port = plant_port(cfg, bus)
    try:
        rep = plant_node(cfg, port, a.mode)
    finally:
        port.close()
    return main_exit(rep)


def cmd_record(a: argparse.Namespace) -> int:
    from telemetry.zenoh_sink import record

    _check_rerun(a)
    if a.duration is not None and not (math.isfinite(a.duration) and a.duration > 0):
        raise ConfigError(f"--duration must be a positive number of seconds, got {a.duration}")
    out = None
    if not a.no_log:
        out = Path(a.out) if a.out else Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-record.mcap"
        out.parent.mkdir(parents=True, exist_ok=True)
    ro = _rerun_options(a, out)
    extra = []
    if ro is not None:
        from telemetry.rerun_sink import RerunSink

        extra.append(lambda n, toml: RerunSink(n, toml, {"mode": "record"}, **ro))
    try:
        res = record(a.endpoints or ["tcp/127.0.0.1:7448"], a.robot, str(out) if out else None, a.duration,
                     extra_sinks=extra, wait_s=a.wait, log=lambda m: print(m, file=sys.stderr, flush=True))
    except (TimeoutError, ConnectionError) as exc:
        raise ConfigError(str(exc)) from None
    print(f"rt-ctrl record: {res['rows']} rows, {res['n_joints']} joints"
          + (f", log {out}" if out else "") + ("" if res["ended"] else " (the run had not ended)"))
    return 0


def cmd_replay(a: argparse.Namespace) -> int:
    from telemetry.mcap_read import LogError
    from telemetry.replay import replay

    modes = [m for m, on in (("spawn", a.spawn), ("web", a.web), ("connect", a.rerun_url is not None)) if on]
    if len(modes) > 1:
        raise ConfigError("choose one of --spawn, --web, --connect")
    mode = modes[0] if modes else "save"
    if a.rrd and mode != "save":
        raise ConfigError("--rrd saves a file; it does not go with --spawn, --web or --connect")
    _check_ports(mode, a.grpc_port, a.web_port, "--")
    opts: dict[str, Any] = {}
    if a.grpc_port is not None:
        opts["port" if mode == "spawn" else "grpc_port"] = a.grpc_port
    if a.web_port is not None:
        opts["web_port"] = a.web_port

    def ready(summary: dict[str, Any]) -> None:  # web: the one line with the URL, before serving
        print(f"rt-ctrl replay: {summary.get('message') or summary.get('output', '')}; serving until Ctrl-C",
              flush=True)

    try:
        res = replay(a.file, mode, rrd=a.rrd, url=a.rerun_url, on_ready=ready, **opts)
    except LogError as exc:
        raise ConfigError(str(exc)) from None
    except ConnectionError as exc:
        raise ConfigError(f"replay: {exc}") from None
    if mode == "web":
        print("rt-ctrl replay: stopped serving", file=sys.stderr)
    else:
        print(f"rt-ctrl replay: {res.get('message') or res.get('output', '')}")
    return 0


def cmd_router(a: argparse.Namespace) -> int:
    from rt_ctrl.transport import zenoh_bus

    listen = a.listen or ["tcp/127.0.0.1:7447"]
    router = zenoh_bus.open_router(listen)
    print(f"rt-ctrl router: Zenoh router listening on {', '.join(listen)} (Ctrl-C to stop)", file=sys.stderr)
    from rt_ctrl.rt import StopFlag

    stop = StopFlag.install()
    try:
        while not stop.flag:
            time.sleep(0.2)
    finally:
        router.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    _skip_numba_blas_probe()
    ap = build_parser()
    a = ap.parse_args(argv)
    try:
        if a.cmd in (None, "run"):
            if a.cmd is None:
                a = ap.parse_args(["run", *(argv if argv is not None else sys.argv[1:])])
            return cmd_realtime(a, spawn=True)
        if a.cmd == "sim":
            return cmd_sim(a, "sim")
        if a.cmd == "ctrl":
            if a.mode == "lockstep":
                cfg = _load(a)
                return cmd_sim_bus(a, cfg, a.bus or cfg.section("bus")["kind"], spawn=False)
            return cmd_realtime(a, spawn=False)
        if a.cmd == "plant":
            return cmd_plant(a)
        if a.cmd == "router":
            return cmd_router(a)
        if a.cmd == "record":
            return cmd_record(a)
        if a.cmd == "replay":
            return cmd_replay(a)
        if a.cmd == "audit":
            from telemetry import audit

            return audit.run(a.file, json_out=a.json_out, report_dir=a.report_dir)
        if a.cmd == "presets":
            print(list_presets())
            return 0
    except (ConfigError, BusError) as exc:
        print(f"rt-ctrl: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rt-ctrl: interrupted", file=sys.stderr)
        return 130
    ap.error(f"unknown command {a.cmd}")


def entry() -> None:
    """Console entry point: flush and leave without module teardown (about 0.1 s with numba loaded).

    A reader that goes away (`rt-ctrl ... | head`) ends the output quietly, with the exit status
    of a process killed by SIGPIPE (141), as other command-line tools do; the run and its log are
    not affected, since output is printed after them.
    """
    try:
        rc = main()
        sys.stdout.flush()
    except BrokenPipeError:
        rc = 128 + signal.SIGPIPE
    with contextlib.suppress(BrokenPipeError):
        sys.stderr.flush()
    os._exit(rc)


if __name__ == "__main__":
    entry()
