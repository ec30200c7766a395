"""The `rt-ctrl` command line.

Exit status (docs/cli.md): 0 held; 1 violations or faults (the audit's verdict on the run's log,
a fault of the loop, the plant or the recorder); 2 bad input (one line on stderr, nothing run);
130 stopped by SIGINT or SIGTERM; 141 the output pipe closed; 70 an internal error (a bug).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import socket
import stat
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from rt_ctrl import __version__
from rt_ctrl.config import (
    Config,
    ConfigError,
    check_key_chunk,
    check_realtime,
    list_presets,
    load_config,
    parse_endpoint,
)
from rt_link.base import BusError
from rt_link.rt import StopFlag

EXIT_HELD, EXIT_FAULT, EXIT_BAD_INPUT = 0, 1, 2
EXIT_INTERNAL = 70  # EX_SOFTWARE: a bug; RTCTRL_TRACEBACK=1 prints the traceback
EXIT_INTERRUPTED = 128 + signal.SIGINT  # 130, also for SIGTERM (the loops stop on either)
EXIT_PIPE = 128 + signal.SIGPIPE  # 141


class FaultError(Exception):
    """A fault found by the command line (one line; exit 1)."""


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
    p.add_argument("--out", metavar="FILE.mcap", help="MCAP log path (default runs/<time>-<preset>-<kind>.mcap); "
                                                     "an existing file is refused unless --force")
    p.add_argument("--force", action="store_true", help="replace an existing --out file (once every check passed)")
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
                   help="endpoint to listen on (repeatable), default bus.zenoh.listen (tcp/127.0.0.1:7447)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--config", metavar="FILE.toml",
                     help="the router config: bus.robot, bus.zenoh.auth, the router tls_* files (docs/security.md)")
    src.add_argument("--preset", metavar="NAME", help="a preset (see 'rt-ctrl presets')")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set 'bus.zenoh.auth=\"none\"' for a plain router")
    p.add_argument("--robot", dest="robots", action="append", default=[], metavar="NAME",
                   help="a robot of the fleet this router serves (repeatable): its access control covers every "
                        "robot's keys (docs/fleet.md); default bus.robot alone")
    p = command("fleet", "run a fleet of robots from one file: routers, every controller-plant pair, one recorder",
                "With hosts in the file, --host NAME runs that host's part and --print prints every host's "
                "commands (docs/fleet.md).")
    p.add_argument("file", metavar="FLEET.toml", help="the fleet file ([fleet], [[host]], [[robot]])")
    p.add_argument("--duration", type=float, metavar="S", help="every robot's run.duration (default: the file's)")
    p.add_argument("--out-dir", metavar="DIR", help="the logs: DIR/{robot}.mcap (default: the file's fleet.out_dir)")
    p.add_argument("--host", metavar="NAME", help="run only this host's processes")
    p.add_argument("--run", dest="run_tag", metavar="TAG",
                   help="several hosts: the run's tag, the same on every host (the run ids come from it; --print "
                        "draws one)")
    p.add_argument("--print", dest="print_only", action="store_true", help="print the commands, run nothing")
    p.add_argument("--force", action="store_true", help="replace logs already in the output directory")
    p.add_argument("--quiet", action="store_true", help="do not echo the processes' output")
    p = command("record", "record (or view) a run's telemetry over Zenoh from another process or host")
    p.add_argument("--from", dest="endpoints", action="append", default=[], metavar="ENDPOINT",
                   help="the run's telemetry endpoint (telemetry.publish_listen), default tcp/127.0.0.1:7448")
    p.add_argument("--robot", dest="robots", action="append", default=[], metavar="NAME",
                   help="robot name in the keys rt/{robot}/... (repeatable: a fleet, one file per robot in "
                        "--out-dir; default arm)")
    p.add_argument("--out-dir", metavar="DIR", help="with several robots: DIR/{robot}.mcap")
    p.add_argument("--tls-dir", metavar="DIR", help="dial --from in client mode with TLS, as the observer of a "
                                                   "certificate set (DIR/ca.pem, observer.pem, observer.key)")
    p.add_argument("--out", metavar="FILE.mcap", help="MCAP path (default runs/<time>-record.mcap); an existing "
                                                     "file is refused unless --force")
    p.add_argument("--force", action="store_true", help="replace an existing --out file")
    p.add_argument("--no-log", action="store_true", help="write no MCAP (view only)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after this long (default: until the run ends)")
    p.add_argument("--wait", type=float, default=30.0, metavar="S", help="give up after S s without telemetry")
    _rerun_args(p)
    p = command("replay", "an MCAP log to Rerun, with the live run's paths and blueprint")
    p.add_argument("file", metavar="FILE.mcap", nargs="+",
                   help="an rt-ctrl MCAP log (a cut file is recovered); several: one recording, one robot each")
    p.add_argument("--rrd", metavar="OUT.rrd", help="save a .rrd (the default: FILE.rrd beside the log, fleet.rrd "
                                                   "for several)")
    p.add_argument("--spawn", action="store_true", help="open the Rerun viewer")
    p.add_argument("--web", action="store_true", help="serve the web viewer on loopback (until Ctrl-C)")
    p.add_argument("--connect", dest="rerun_url", metavar="URL", help="stream to a viewer's gRPC URL")
    p.add_argument("--grpc-port", type=int, metavar="N",
                   help="with --web: the gRPC server's port; with --spawn: the viewer's (default 9876)")
    p.add_argument("--web-port", type=int, metavar="N", help="with --web: the web viewer's HTTP port")
    p = command("audit", "check a log: exit 0 held, 1 violations or faults, 2 unreadable or damaged")
    # the same arguments as telemetry.audit.add_arguments (not imported here: keeps start-up fast)
    p.add_argument("file", metavar="FILE.mcap", nargs="+",
                   help="an rt-ctrl MCAP log; several logs or a directory: a fleet, one line per robot")
    p.add_argument("--json", dest="json_out", action="store_true", help="print the report as JSON")
    p.add_argument("--report", dest="report_dir", metavar="DIR", help="write DIR/audit.md and PNG figures")
    command("presets", "list presets and controller kinds")
    p = command("certs", "make TLS certificates for a two-host Zenoh bus (a CA, then one certificate per role)",
                "Writes ca.pem and <role>.pem / <role>.key for the controller, plant, observer and router "
                "into DIR (mode 0700, keys 0600); point bus.zenoh.tls_root_ca / tls_cert / tls_key at them "
                "(docs/security.md). rt-ctrl run needs none: it makes its own for each run.")
    p.add_argument("dir", metavar="DIR", help="a new or empty directory")
    p.add_argument("--force", action="store_true", help="replace the certificates already in DIR")
    p.add_argument("--days", type=int, default=365, metavar="N", help="validity in days (default 365)")
    p.add_argument("--host", dest="hosts", action="append", default=[], metavar="H",
                   help="a host name or address the certificates are valid for (repeatable)")
    p.add_argument("--robot", dest="robots", action="append", default=[], metavar="NAME",
                   help="per-robot certificates NAME-controller and NAME-plant (repeatable: a fleet)")
    p.add_argument("--fleet", metavar="FLEET.toml", help="the robots and host addresses of a fleet file")
    return ap


def _load(a: argparse.Namespace, realtime: bool = False) -> Config:
    """The command's config; realtime=True adds the checks against one period (run, ctrl, plant --mode paced)."""
    if a.duration is not None and not (math.isfinite(a.duration) and a.duration > 0):
        raise ConfigError(f"--duration must be a positive number of seconds, got {a.duration}")
    _not_empty(a, "config", "--config needs a file name")
    _not_empty(a, "out", "--out needs a file name")
    cfg = load_config(a.config or a.preset, a.overrides, a.controller, a.duration, preset=a.preset is not None)
    if realtime:
        check_realtime(cfg)
    return cfg


def _not_empty(a: argparse.Namespace, attr: str, message: str) -> None:
    if getattr(a, attr, None) == "":
        raise ConfigError(message)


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


def _summary(cfg: Config, rows: np.ndarray, events: list[Any], wall: float, out: Path | None, mode: str,
             checked: dict[str, Any] | None = None) -> str:
    """The run's summary: what ran, the config's notes, the checks' lines (telemetry.report.run_summary), the log.

    `checked`: the audit's report of the run (the checks of its rows and event records); made here when not given.
    """
    from telemetry.checks import check_run
    from telemetry.report import run_summary

    if checked is None:
        checked = check_run(rows, events, cfg.to_toml())
    sim_t = len(rows) / cfg.rate_hz
    lines = [
        f"rt-ctrl {mode}: {cfg.source}, controller {cfg.controller.kind}, {cfg.n} joints, "
        f"{cfg.rate_hz:g} Hz, {len(rows)} ticks ({sim_t:g} s simulated) in {wall:.2f} s wall "
        f"({sim_t / wall if wall > 0 else float('inf'):.0f}x real time)",
    ]
    lines += [f"  note: {x}" for x in cfg.notes]
    lines.append(run_summary(checked))
    if out is not None:
        lines.append(f"  log: {out}")
    return "\n".join(lines)


_FILE_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
               (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def _file_kind(mode: int) -> str:
    return next((what for test, what in _FILE_KINDS if test(mode)), "not a regular file")


class LogTarget:
    """An output log (--out): refused when it exists unless --force; taken only when the run starts.

    `check()` runs with the other checks, before anything runs. Entering the context takes the
    path: a new file is reserved (O_EXCL), and with --force the old file is first moved aside in
    the same directory. On leaving, the new file is kept when it holds a row or an event; when the
    command failed before writing any (bad input found late, a bus that cannot open, no plant),
    it is removed and the old file put back. So no log already written is lost on a failure path.
    """

    def __init__(self, path: Path | None, force: bool, flag: str = "--out") -> None:
        self.path = path
        self.force = force
        self.flag = flag
        self.backup: Path | None = None
        self.taken = False
        self.keep: bool | None = None  # set by the command when it knows (None: look at the file)

    def check(self) -> None:
        """Refuse an existing path (unless --force onto a regular file) and make the directory."""
        p = self.path
        if p is None:
            return
        try:
            st: os.stat_result | None = os.stat(p)
        except FileNotFoundError:
            st = None
        except OSError as exc:
            raise ConfigError(f"cannot write the log {p}: {exc.strerror or exc}") from None
        if st is not None:
            if not stat.S_ISREG(st.st_mode):
                raise ConfigError(f"cannot write the log {p}: it is {_file_kind(st.st_mode)}, not a file")
            if not self.force:
                raise ConfigError(f"{self.flag} {p} exists ({st.st_size} bytes); pass --force to replace it, "
                                  "or choose another path")
            return
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cannot write the log {p}: {exc.strerror or exc}") from None

    def __enter__(self) -> LogTarget:
        p = self.path
        if p is None:
            return self
        if self.force and p.is_file():
            self.backup = p.with_name(f".{p.name}.{os.getpid()}.replaced")
            try:
                os.replace(p, self.backup)
            except OSError as exc:
                self.backup = None
                raise ConfigError(f"cannot replace the log {p}: {exc.strerror or exc}") from None
        try:
            os.close(os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o644))
        except OSError as exc:
            self._restore()
            if isinstance(exc, FileExistsError):
                raise ConfigError(f"{self.flag} {p} appeared meanwhile; pass --force to replace it") from None
            raise ConfigError(f"cannot write the log {p}: {exc.strerror or exc}") from None
        self.taken = True
        return self

    def __exit__(self, *exc: object) -> None:
        if not self.taken:
            return
        keep = self.keep if self.keep is not None else _has_data(self.path)
        self.taken = False
        if keep:
            if self.backup is not None:
                self.backup.unlink(missing_ok=True)
                self.backup = None
            return
        assert self.path is not None
        self.path.unlink(missing_ok=True)
        self._restore()

    def _restore(self) -> None:
        if self.backup is not None and self.path is not None:
            with contextlib.suppress(OSError):
                os.replace(self.backup, self.path)
            self.backup = None


# Events a recorder writes for any run, even one that never ticked: not data worth keeping a log for.
_BOOKKEEPING = ("telemetry_drop", "clock", "bus_counters", "loop_summary")


def _has_data(path: Path | None) -> bool:
    """True when the log at path holds a row or an event of the run (what a failed start never writes)."""
    if path is None or not path.is_file() or path.stat().st_size == 0:
        return False
    from telemetry.mcap_read import LogError, read_log

    try:
        log = read_log(path)
    except LogError:
        return path.stat().st_size > 65536  # unreadable but more than a start's header: keep it to look at
    except Exception:  # noqa: BLE001 - a reader bug must not lose a log
        return True
    return bool(len(log.rows)) or any(e.kind not in _BOOKKEEPING for e in log.events)


def _fresh(path: Path) -> Path:
    """path, or path with -2, -3, ... before its suffix when that exists (the default log path of a run)."""
    k = 1
    out = path
    while os.path.lexists(out):
        k += 1
        out = path.with_name(f"{path.stem}-{k}{path.suffix}")
    return out


def _out_target(a: argparse.Namespace, cfg: Config) -> LogTarget:
    """--out (refused when it exists, unless --force), or a new default path, or None for --no-log."""
    t = LogTarget(None if a.no_log else Path(a.out) if a.out else _fresh(_default_out(cfg)), a.force)
    t.check()
    return t


# -- checks that need no run: ports in use, interfaces that do not exist ----------------------------

def _check_listen_free(ep: str, name: str) -> None:
    """A listen endpoint (host:port) that this host can bind now; ConfigError if in use or not local."""
    import errno

    proto, host, port = parse_endpoint(ep, name)
    if port is None:
        return
    kind = socket.SOCK_DGRAM if proto in ("udp", "quic") else socket.SOCK_STREAM
    try:
        infos = socket.getaddrinfo(host, port, type=kind, flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as exc:
        raise ConfigError(f"{name}: {ep}: cannot resolve {host}: {getattr(exc, 'strerror', None) or exc}") from None
    fam, typ, _, _, addr = infos[0]
    with socket.socket(fam, typ) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the listeners do: TIME_WAIT is no conflict
        try:
            s.bind(addr)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                hint = f"; choose another with --set '{name}=[...]'" if "." in name else ""
                raise ConfigError(f"{name}: {ep}: port {port} is already in use (another rt-ctrl run or "
                                  f"router?){hint}") from None
            raise ConfigError(f"{name}: {ep}: cannot listen there: {exc.strerror or exc}") from None


def _check_can_interface(cfg: Config) -> None:
    import can

    iface = cfg.section("bus.can")["interface"]
    if iface not in can.VALID_INTERFACES:
        known = ", ".join(sorted(can.VALID_INTERFACES))
        raise ConfigError(f"CAN: unknown interface {iface!r} (python-can has: {known})")


def _preflight(cfg: Config, bus: str, role: str, publish: bool = False) -> None:
    """What can be checked before a node starts: the controller's listen ports free (and the telemetry
    publisher's with publish=True), a CAN interface python-can knows."""
    if bus == "zenoh" and role == "controller" and cfg.section("bus.zenoh")["mode"] != "client":
        for ep in cfg.section("bus.zenoh")["listen"]:
            _check_listen_free(ep, "bus.zenoh.listen")
    if bus == "can":
        _check_can_interface(cfg)
    if publish and cfg.section("telemetry")["publish"]:
        for ep in cfg.section("telemetry")["publish_listen"]:
            _check_listen_free(ep, "telemetry.publish_listen")


def _special_file(path: str) -> str:
    """'' for a regular file, a directory or nothing there; else what it is (a FIFO, a device, a socket)."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return ""
    return "" if stat.S_ISREG(mode) or stat.S_ISDIR(mode) else _file_kind(mode)


# -- the verdict ----------------------------------------------------------------------------------

def _audit_of(log: Any) -> dict[str, Any] | None:
    """The audit's report of a log read back (or built in memory); None when it has no rows to audit."""
    from telemetry.audit import AuditError, audit_log

    try:
        return audit_log(log)
    except AuditError:
        return None


def _memory_log(cfg: Config, rows: np.ndarray, events: list[Any], mode: str, bus: str = "") -> Any:
    """The run's rows and event records as a RunLog, for the audit's rules when no log was written (--no-log)."""
    from rt_ctrl.launch import run_metadata
    from telemetry.mcap_read import RunLog

    info = run_metadata(cfg, mode, bus=bus)
    return RunLog(path="(no log)", rows=rows, events=list(events), config_toml=cfg.to_toml(),
                  metadata={"rtctrl": info}, truncated=False, n_joints=cfg.n, message_count=len(rows))


def _read_back(out: Path | None, faults: list[str]) -> Any:
    """The run's log read back, or None (no log; an unreadable one is a fault)."""
    if out is None or not out.exists():
        return None
    from telemetry.mcap_read import LogError, read_log

    try:
        return read_log(out)
    except LogError as exc:
        faults.append(f"the log cannot be read back: {exc}")
        return None


def _loop_problems(rep: Any) -> list[str]:
    """Without rows (run --no-log): the audit's rules that the loop's own report can still apply."""
    from telemetry.audit import FAULT_KINDS

    probs = [f"{e.kind} at t = {e.t:.4f} s" for e in rep.events if e.kind in (*FAULT_KINDS, "singularity")]
    if rep.overruns:
        probs.append(f"loop: {rep.overruns} overrun(s)")
    return probs


PROBLEM_LINES = 3  # the audit's problems shown above the verdict


def verdict(audit: dict[str, Any] | None, faults: list[str], interrupted: bool = False,
            loop_only: list[str] | None = None) -> tuple[int, str]:
    """(exit status, the summary's last lines: the first problems, then the verdict) of a run.

    `audit`: the audit's report of the run's log (the same rules as `rt-ctrl audit` on that file), None when
    nothing was logged; `faults`: what failed outside the log (the loop's fault, the plant's or the
    recorder's end); `loop_only`: with no log at all, the problems the loop's own report shows.
    """
    if audit is not None:
        word, detail = audit["verdict"].upper(), audit.get("verdict_detail") or ""
        violated = audit["exit_code"] != 0  # 1 violated, 2 damaged
    elif loop_only is not None:
        violated = bool(loop_only)
        word = "VIOLATED" if violated else "HELD"
        detail = (f"{len(loop_only)} problem{'s' * (len(loop_only) != 1)} in the loop's report; " if violated
                  else "") + "no log: the envelope is not checked"
    else:
        word, detail, violated = "EMPTY", "no rows to audit", False
    if faults:
        more = f"{len(faults)} run fault{'s' * (len(faults) != 1)}"
        if violated:
            detail = f"{detail}; {more}" if detail else more
        else:
            detail = more + ("; the log alone audits HELD" if word == "HELD" else "")
            word = "FAULT"
    code = EXIT_FAULT if violated or faults or audit is None and loop_only is None else EXIT_HELD
    if interrupted:
        code = EXIT_INTERRUPTED
        detail = f"what ran: {word}" + (f", {detail}" if detail else "")
        word = "INTERRUPTED"
    probs = list(audit["problems"]) if audit is not None else list(loop_only or [])
    lines = [f"  problem: {x}" for x in probs[:PROBLEM_LINES]]
    if len(probs) > PROBLEM_LINES:
        lines.append(f"  problem: ... and {len(probs) - PROBLEM_LINES} more (`rt-ctrl audit` of the log lists all)")
    lines.append(f"  verdict: {word}{f' ({detail})' if detail else ''} (exit {code})")
    return code, "\n".join(lines)


def _say_faults(faults: list[str], warnings: list[str] | None = None) -> None:
    for w in warnings or []:
        print(f"rt-ctrl: warning: {w}", file=sys.stderr)
    for f in faults:
        print(f"rt-ctrl: fault: {f}", file=sys.stderr)
    sys.stderr.flush()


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
    for port, name in ((grpc_port, "--grpc-port"), (web_port, "--web-port")):
        if port is not None and not 0 < port < 65536:
            raise ConfigError(f"{name} {port} is not a TCP port (1-65535)")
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
    """The options of a SinkSpec("rerun", ...) from --rerun/--rrd/--connect, or None for off."""
    if a.rerun == "off":
        return None
    from telemetry.rerun_sink import sink_options

    rrd = a.rrd
    if a.rerun == "save" and rrd is None:
        rrd = str(out.with_suffix(".rrd")) if out else str(Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}.rrd")
        Path(rrd).parent.mkdir(parents=True, exist_ok=True)
    if a.rerun == "save" and Path(rrd).exists() and not getattr(a, "force", False):
        raise ConfigError(f"--rrd {rrd} exists; pass --force to replace it, or choose another path")
    extra: dict[str, Any] = {}
    if a.grpc_port is not None:
        extra["port" if a.rerun == "spawn" else "grpc_port"] = a.grpc_port
    if a.web_port is not None:
        extra["web_port"] = a.web_port
    if a.rerun == "web" and not (a.cmd == "sim" and (getattr(a, "bus", None) or "inproc") == "inproc"):
        extra["announce"] = True  # the sink prints its URL where it opens (recorder, bus run); `sim` prints it here
    return sink_options(a.rerun, rrd=rrd, url=a.rerun_url, **extra)


def _rerun_specs(a: argparse.Namespace, out: Path | None) -> list[Any]:
    """The Rerun sink's spec from --rerun/--rrd/--connect (none for off)."""
    ro = _rerun_options(a, out)
    if ro is None:
        return []
    from telemetry.sinks import SinkSpec

    return [SinkSpec("rerun", ro)]


def _open_sinks(a: argparse.Namespace, cfg: Config, out: Path | None, mode: str) -> Any:
    """The in-process run's sinks (the MCAP log, Rerun) as one FanSink, or None."""
    from rt_ctrl.launch import mcap_spec, open_sinks, run_metadata

    sink = open_sinks(mcap_spec(out) + _rerun_specs(a, out), cfg.n, cfg.to_toml(), run_metadata(cfg, mode))
    for s_ in sink.sinks if sink is not None else []:
        if hasattr(s_, "describe"):
            print(f"rt-ctrl: {s_.describe()}", file=sys.stderr)
    return sink


def cmd_sim(a: argparse.Namespace, mode: str) -> int:
    from rt_ctrl.sim import build, simulate

    _check_rerun(a)
    cfg = _load(a)
    bus = a.bus or "inproc"
    if bus != "inproc":
        return cmd_sim_bus(a, cfg, bus)
    run = build(cfg)
    target = _out_target(a, cfg)
    out = target.path
    with target:
        sink = _open_sinks(a, cfg, out, mode)
        open_sinks = list(sink.sinks) if sink is not None else []
        try:
            t0 = time.perf_counter()
            try:
                res = simulate(run, sink=sink, progress=_Progress(not a.quiet, run.dt))
            except OSError as exc:  # the log's disk is full or gone
                raise FaultError(f"cannot write the log {out}: {exc.strerror or exc}") from None
            wall = time.perf_counter() - t0
            assert res.rows is not None
            target.keep = True
            serving = [s_ for s_ in open_sinks if a.rerun == "web" and hasattr(s_, "serve")]
            for s_ in [s_ for s_ in open_sinks if s_ not in serving]:  # the log is closed before it is audited
                open_sinks.remove(s_)
                s_.close()
            faults: list[str] = []
            log = _read_back(out, faults)
            audit = _audit_of(log if log is not None else _memory_log(cfg, res.rows, res.events, mode))
            code, line = verdict(audit, faults)
            print(_summary(cfg, res.rows, res.events, wall, out, mode, audit) + "\n" + line, flush=True)
            _say_faults(faults)
            if serving:  # keep the web viewer up after the run
                print("rt-ctrl: serving the web viewer (URL above) until Ctrl-C or SIGTERM", file=sys.stderr,
                      flush=True)
                stop = StopFlag.install()
                for s_ in serving:
                    s_.serve(alive=lambda: not stop.flag)
        finally:
            lost = None
            for s_ in open_sinks:
                try:
                    s_.close()
                except OSError as exc:  # the last chunk could not be written (the disk is full or gone)
                    lost = lost or exc
            if lost is not None:
                raise FaultError(f"cannot write the log {out}: {lost.strerror or lost}; the log holds what was "
                                 "written before (rt-ctrl audit reads it)") from None
    return code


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


def _bus_lines(br: Any) -> list[str]:
    from rt_link.base import REJECT_KINDS

    c = br.counters
    rej = {k: v for k, v in c.items() if k in REJECT_KINDS and v}
    return [f"  bus: {c.get('accepted', 0)} frames accepted, seq gaps {c.get('seq_gaps', 0)}, "
            f"rejected {sum(rej.values())}{f' {rej}' if rej else ''}, foreign {c.get('foreign', 0)}"]


def _serve(br: Any) -> None:
    """--rerun web over a bus: keep the web viewer up after the run (and its summary), like `sim`."""
    if br.serving:
        sys.stdout.flush()
        print("rt-ctrl: serving the web viewer (URL above) until Ctrl-C or SIGTERM", file=sys.stderr, flush=True)

        br.serve_until_stopped(StopFlag.install())


def _run_faults(br: Any) -> tuple[list[str], list[str], list[str]]:
    """(every fault line to say, the faults the log does not show, warnings) of a run over a bus.

    The loop's own fault is in its events (a `fault` event the audit counts) when it logged one; the
    launcher's (`BusRun.faults`: the plant's or the recorder's end, a full disk) never are.
    """
    rep = br.report
    launcher = [f for f in getattr(br, "faults", []) if f]
    said = ([rep.fault] if rep.fault else []) + [f for f in launcher if f != rep.fault]
    logged = any(e.kind == "fault" and e.detail == rep.fault for e in rep.events)
    unlogged = ([rep.fault] if rep.fault and not logged else []) + [f for f in launcher if f != rep.fault]
    return said, unlogged, list(getattr(br, "warnings", []))


def _in_run_scope(run: Callable[[Any], Any]) -> Any:
    """run(scope) in a RunScope with the command line's signal handling (SIGTERM before the loop ends the run as
    Ctrl-C does; during it SIGINT/SIGTERM stop the loop): a stop while the controller waits for the plant
    is an interruption (exit 130), not a fault."""
    from rt_ctrl.launch import RunScope
    from rt_ctrl.node import NodeError

    with RunScope(signals=True) as scope:
        try:
            return run(scope)
        except NodeError:
            if scope.stop.signum:
                raise KeyboardInterrupt from None
            raise


def cmd_sim_bus(a: argparse.Namespace, cfg: Config, bus: str, spawn: bool = True) -> int:
    from rt_ctrl.launch import lockstep_over_bus

    _preflight(cfg, bus, "controller")
    target = _out_target(a, cfg)
    out = target.path
    with target:
        specs = _rerun_specs(a, out)
        br = _in_run_scope(lambda scope: lockstep_over_bus(
            cfg, bus, out, progress=_Progress(not a.quiet, 1.0 / cfg.rate_hz), spawn=spawn, sinks=specs, scope=scope))
        rep = br.report
        said, faults, warnings = _run_faults(br)
        if br.rows is not None:
            rows = br.rows
        else:
            from telemetry.schema import empty_rows

            rows = empty_rows(0, cfg.n)
        log = _read_back(out, faults)
        audit = _audit_of(log if log is not None else _memory_log(cfg, rows, rep.events, f"sim --bus {bus}"))
        target.keep = True
        code, line = verdict(audit, faults, interrupted="signal" in rep.exit_reason)
        if len(rows):
            print(_summary(cfg, rows, rep.events, br.wall_s, out, f"sim --bus {bus}", audit))
        print("\n".join(_bus_lines(br) + [f"  lock-step re-sends: {rep.resends}; plant exit: {br.plant_exit}", line]),
              flush=True)
        _say_faults(said + [f for f in faults if f not in said], warnings)
    _serve(br)
    return code


def cmd_realtime(a: argparse.Namespace, spawn: bool) -> int:
    from rt_ctrl.launch import realtime_run

    _check_rerun(a)
    cfg = _load(a, realtime=True)
    bus = a.bus or cfg.section("bus")["kind"]
    _preflight(cfg, bus, "controller", publish=True)
    target = _out_target(a, cfg)
    out = target.path
    specs = _rerun_specs(a, out)
    with target:
        br = _in_run_scope(lambda scope: realtime_run(cfg, bus, out, spawn=spawn, sinks=specs, scope=scope))
        rep = br.report
        said, faults, warnings = _run_faults(br)
        log = _read_back(out, faults)
        rows, events = (log.rows, log.events) if log is not None else (None, rep.events)
        audit = _audit_of(log) if log is not None else None
        target.keep = True  # the run ran: its log is the record, whatever it holds
        code, line = verdict(audit, faults, interrupted="signal" in rep.exit_reason,
                             loop_only=_loop_problems(rep) if out is None else None)
        mode = "run" if spawn else "ctrl"
        if rows is not None and len(rows):
            print(_summary(cfg, rows, events, br.wall_s, out, mode, audit))  # with what the telemetry dropped
        else:
            print(f"rt-ctrl {mode}: {rep.ticks} ticks in {br.wall_s:.2f} s" + ("" if out is not None else " (no log)"))
        print(f"  loop: wake-up lateness {_pct(rep.lateness_ns)}")
        print(f"  loop: compute {_pct(rep.compute_ns)}; state age {_pct(rep.state_age_ns)}")
        print(f"  loop: {rep.overruns} overruns ({rep.skipped} ticks skipped), {rep.stalls} host stalls, "
              f"{rep.no_new_state} ticks without a new state; exit: {rep.fault or rep.exit_reason}")
        print("\n".join(_bus_lines(br) + [f"  plant exit: {br.plant_exit}", line]), flush=True)
        _say_faults(said + [f for f in faults if f not in said], warnings)
    _serve(br)
    return code


def cmd_plant(a: argparse.Namespace) -> int:
    from plant_emulator.node import main_exit
    from rt_ctrl.launch import plant_node, plant_port

    cfg = _load(a, realtime=a.mode == "paced")
    bus = a.bus or cfg.section("bus")["kind"]
    _preflight(cfg, bus, "plant")
    port = plant_port(cfg, bus)
    try:
        rep = plant_node(cfg, port, a.mode, stop=StopFlag.install())
    finally:
        port.close()
    return main_exit(rep)


def _positive_s(value: float | None, flag: str) -> None:
    if value is not None and not (math.isfinite(value) and 0 < value <= 1e9):
        raise ConfigError(f"{flag} must be a positive number of seconds, got {value}")


def cmd_record(a: argparse.Namespace) -> int:
    from telemetry.zenoh_record import record

    _check_rerun(a)
    _positive_s(a.duration, "--duration")
    _positive_s(a.wait, "--wait")
    robots = a.robots or ["arm"]
    for r in robots:
        check_key_chunk(r, "--robot")
    endpoints = a.endpoints or ["tcp/127.0.0.1:7448"]
    for ep in endpoints:
        parse_endpoint(ep, "--from")
    if len(robots) > 1 or a.out_dir or a.tls_dir:
        return _record_fleet(a, robots, endpoints)
    _not_empty(a, "out", "--out needs a file name")
    target = LogTarget(None if a.no_log else Path(a.out) if a.out else
                       _fresh(Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-record.mcap"), a.force)
    target.check()
    out = target.path
    specs = _rerun_specs(a, out)
    with target:
        try:
            res = record(endpoints, robots[0], str(out) if out else None, a.duration, sinks=specs, wait_s=a.wait,
                         log=lambda m: print(m, file=sys.stderr, flush=True), stop=StopFlag.install())
        except (TimeoutError, ConnectionError) as exc:
            raise ConfigError(str(exc)) from None
        target.keep = bool(res["rows"]) or None
    bad = res["undecodable_rows"] + res["undecodable_events"]
    print(f"rt-ctrl record: {res['rows']} rows, {res['n_joints']} joints"
          + (f", log {out}" if out else "") + ("" if res["ended"] else " (the run had not ended)")
          + (f"; {bad} frame(s) did not decode (dropped and counted)" if bad else ""))
    return EXIT_FAULT if res["sink_faults"] else 0


def _record_zenoh(a: argparse.Namespace, endpoints: list[str]) -> dict[str, Any]:
    """The recorder's [bus.zenoh] section: plain, dialling the publishers; with --tls-dir, the observer's
    certificate in client mode through routers."""
    if not a.tls_dir:
        return {"mode": "peer", "listen": [], "connect": endpoints, "auth": "none"}
    d = Path(a.tls_dir)
    files = {"tls_root_ca": d / "ca.pem", "tls_cert": d / "observer.pem", "tls_key": d / "observer.key"}
    for key, f in files.items():
        if not f.is_file():
            raise ConfigError(f"record: --tls-dir {d}: no {f.name} (make the set with `rt-ctrl certs DIR`; {key})")
    return {"mode": "client", "listen": [], "connect": endpoints, "auth": "auto",
            **{k: str(v) for k, v in files.items()}}


def _record_fleet(a: argparse.Namespace, robots: list[str], endpoints: list[str]) -> int:
    """`rt-ctrl record --robot A --robot B --out-dir DIR`: one log per robot, DIR/{robot}.mcap (cmd_record
    checked the common options)."""
    from telemetry.zenoh_record import record_fleet

    if a.out and (len(robots) > 1 or a.out_dir):
        raise ConfigError("record: several robots write one file each: give --out-dir DIR, not --out")
    if len(set(robots)) != len(robots):
        raise ConfigError("record: a robot is named twice")
    name = Path(a.out).name if a.out else "{robot}.mcap"
    out_dir = None if a.no_log else Path(a.out).parent if a.out else Path(
        a.out_dir or Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-fleet")
    if out_dir is not None:
        there = [str(out_dir / name.format(robot=r)) for r in robots if (out_dir / name.format(robot=r)).exists()]
        if there and not a.force:
            raise ConfigError(f"record: {', '.join(there[:3])} already there: use --force to replace")
        out_dir.mkdir(parents=True, exist_ok=True)
    view = _fleet_view(a, out_dir)
    try:
        res = record_fleet(_record_zenoh(a, endpoints), robots, str(out_dir) if out_dir else None, a.duration,
                           file_name=name,
                           sinks_for=(lambda r, n, t, m: [view.sink(r, n, t, m)]) if view is not None else None,
                           wait_s=a.wait,
                           log=lambda m: print(m, file=sys.stderr, flush=True), stop=StopFlag.install())
    except (TimeoutError, ConnectionError) as exc:
        raise ConfigError(str(exc)) from None
    finally:
        if view is not None:
            view.close()
    bad = 0
    for r in robots:
        x = res["robots"][r]
        undecodable = x["undecodable_rows"] + x["undecodable_events"]
        print(f"rt-ctrl record: {r}: {x['rows']} rows" + (f" ({x['from_history']} from the publisher's history)"
                                                          if x.get("from_history") else "")
              + (f", missed {x['missed']}" if x.get("missed") else "")
              + (f", {undecodable} frame(s) did not decode" if undecodable else "")
              + ("" if x["ended"] else " (its run had not ended)"))
        # a copy that is not the whole run is a fault of the recording: said, and the exit status
        bad += bool(x.get("sink_faults") or x.get("missed") or not x["ended"] or undecodable)
    return EXIT_FAULT if bad else 0


def _fleet_view(a: argparse.Namespace, out_dir: Path | None) -> Any:
    """The fleet's one Rerun recording (--rerun), or None."""
    if a.rerun == "off":
        return None
    from telemetry.fleet_view import FleetView

    rrd = a.rrd or (str(out_dir / "fleet.rrd") if out_dir else None)
    opts = {k: v for k, v in (("grpc_port", a.grpc_port), ("web_port", a.web_port)) if v is not None}
    return FleetView(a.rerun, rrd=rrd, url=a.rerun_url, **opts)


def cmd_replay(a: argparse.Namespace) -> int:
    from telemetry.mcap_read import LogError
    from telemetry.replay import replay, replay_fleet

    for f in a.file:
        what = _special_file(f)
        if what:
            raise ConfigError(f"replay: {f} is {what}, not an MCAP log")
    files: Any = a.file[0] if len(a.file) == 1 else list(a.file)
    send = replay if len(a.file) == 1 else replay_fleet  # several logs: one recording, one robot each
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

    if mode == "web":  # serve until Ctrl-C or SIGTERM
        stop = StopFlag.install()
        opts["wait"] = lambda: not stop.flag
    try:
        res = send(files, mode, rrd=a.rrd, url=a.rerun_url, on_ready=ready, **opts)
    except LogError as exc:
        raise ConfigError(str(exc)) from None
    except ConnectionError as exc:
        raise ConfigError(f"replay: {exc}") from None
    if mode == "web":
        print("rt-ctrl replay: stopped serving", file=sys.stderr)
    else:
        print(f"rt-ctrl replay: {res.get('message') or res.get('output', '')}")
    return 0


def cmd_audit(a: argparse.Namespace) -> int:
    from telemetry import audit

    if len(a.file) > 1 or Path(a.file[0]).is_dir():  # a fleet: one line per robot
        if a.report_dir:
            raise ConfigError("audit: --report takes one log (audit a fleet's logs one by one for their reports)")
        return audit.run_fleet(a.file, json_out=a.json_out)
    a.file = a.file[0]
    what = _special_file(a.file)
    if what:  # refused before the audit opens it (a FIFO would block)
        msg = f"{a.file}: is {what}, not a regular file: refused (an MCAP log is a regular file)"
        print(f"rt-ctrl audit: {msg}", file=sys.stderr)
        if a.json_out:
            print(json.dumps({"verdict": "unreadable", "exit_code": EXIT_BAD_INPUT, "error": msg}))
        return EXIT_BAD_INPUT
    return audit.run(a.file, json_out=a.json_out, report_dir=a.report_dir)


def cmd_router(a: argparse.Namespace) -> int:
    from rt_ctrl.launch import security_notes
    from rt_link import zenoh_bus

    cfg = load_config(a.config or a.preset, a.overrides, preset=a.preset is not None)
    listen = a.listen or list(cfg.section("bus.zenoh")["listen"])
    for ep in listen:
        _check_listen_free(ep, "--listen")
    for r in a.robots:
        check_key_chunk(r, "--robot")
    try:  # auth "auto" needs the router's certificate (rtctrl-router): it enforces the access control
        base = zenoh_bus.ZenohConfig.from_config(cfg)
        base.fleet = list(dict.fromkeys(a.robots))
        base.validate()
    except ValueError as exc:
        raise ConfigError(f"router: {exc}") from None
    for note in security_notes(cfg, "zenoh"):
        print(note, file=sys.stderr)
    import dataclasses

    # the router's session: its listen endpoints, the routers it dials, its credentials and the fleet's ACL
    router = zenoh_bus.open_session(dataclasses.replace(base, mode="router", listen=list(listen)), "router")
    kind = "authenticated (TLS, access control)" if base.authenticated else "plain"
    print(f"rt-ctrl router: {kind} Zenoh router listening on {', '.join(listen)} (Ctrl-C to stop)", file=sys.stderr)

    stop = StopFlag.install()
    try:
        while not stop.flag:
            time.sleep(0.2)
    finally:
        router.close()
    return 0


def cmd_fleet(a: argparse.Namespace) -> int:
    from rt_ctrl import fleet as fl

    _positive_s(a.duration, "--duration")
    f = fl.load_fleet(a.file)
    if a.host is not None and a.host not in {h.name for h in f.hosts}:
        raise ConfigError(f"fleet: --host {a.host!r} is not one of the file's hosts "
                          f"({', '.join(h.name for h in f.hosts)})")
    fl.check_robots(f, a.duration)
    out_dir = Path(a.out_dir) if a.out_dir else f.out_dir
    with contextlib.ExitStack() as stack:
        if f.local:
            f = fl.with_local_port(f)
            if f.certs is not None:
                certs = f.certs
            elif a.print_only:  # what a user would make by hand: rt-ctrl certs fleet-certs --fleet FILE
                certs = Path("fleet-certs")
            else:
                certs = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="rtctrl-fleet-"))) / "certs"
            ids = fl.run_ids(f)
        else:
            assert f.certs is not None
            printing = a.print_only or a.host is None
            if a.run_tag is None and not printing:
                raise ConfigError("fleet: a fleet on several hosts needs the same --run TAG on every host (the run "
                                  "ids come from it; `rt-ctrl fleet FILE --print` draws one and prints each "
                                  "host's command)")
            tag = a.run_tag if a.run_tag is not None else fl.run_tag()
            certs, ids = f.certs, fl.shared_run_ids(f, tag)
        procs = fl.plan(f, certs, ids, out_dir, a.duration)
        if a.print_only or (not f.local and a.host is None):
            if not f.local and a.host is None and not a.print_only:
                print("rt-ctrl fleet: the fleet spans several hosts: run `rt-ctrl fleet FILE --host NAME --run TAG` "
                      "on each (or these commands)", file=sys.stderr)
            fl.print_plan(f, procs, certs, None if f.local else tag)
            return 0
        host = a.host or f.hosts[0].name
        fl.check_outputs(f, procs, host, out_dir, a.force)
        if f.local and f.certs is None:
            fl.make_certs(f, certs)
        stop = StopFlag.install()
        echo = None if a.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
        kids = fl.run_host(f, procs, host, out_dir, echo, stop, fl.deadline_s(f, a.duration))
        res = fl.summarize(f, kids, out_dir)
    print(fl.format_summary(res))
    return 0 if res["ok"] else EXIT_FAULT


def cmd_certs(a: argparse.Namespace) -> int:
    _not_empty(a, "dir", "certs needs a directory name")
    from rt_link.zenoh_security import MAX_DAYS, write_certs_command

    if not 1 <= a.days <= MAX_DAYS:
        raise ConfigError(f"--days must be 1-{MAX_DAYS}, got {a.days}")
    robots, hosts = list(a.robots), list(a.hosts)
    if a.fleet:
        from rt_ctrl.fleet import load_fleet

        f = load_fleet(a.fleet)
        robots += [r.name for r in f.robots]
        hosts += [h.address for h in f.hosts]
    for r in robots:
        check_key_chunk(r, "--robot")
    try:
        files = write_certs_command(Path(a.dir), a.force, a.days, list(dict.fromkeys(hosts)),
                                    robots=list(dict.fromkeys(robots)))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    except OSError as exc:
        raise ConfigError(f"certs: cannot write {exc.filename or a.dir}: {exc.strerror or exc}") from None
    print(f"rt-ctrl certs: {len(files)} files in {a.dir}: " + ", ".join(Path(f).name for f in files))
    return 0


def _dispatch(ap: argparse.ArgumentParser, a: argparse.Namespace, argv: list[str] | None) -> int:
    if a.cmd in (None, "run"):
        if a.cmd is None:
            a = ap.parse_args(["run", *(argv if argv is not None else sys.argv[1:])])
        return cmd_realtime(a, spawn=True)
    if a.cmd == "sim":
        return cmd_sim(a, "sim")
    if a.cmd == "ctrl":
        if a.mode == "lockstep":
            _check_rerun(a)
            cfg = _load(a)
            return cmd_sim_bus(a, cfg, a.bus or cfg.section("bus")["kind"], spawn=False)
        return cmd_realtime(a, spawn=False)
    handlers = {"plant": cmd_plant, "router": cmd_router, "record": cmd_record, "replay": cmd_replay,
                "audit": cmd_audit, "certs": cmd_certs, "fleet": cmd_fleet}
    if a.cmd in handlers:
        return handlers[a.cmd](a)
    if a.cmd == "presets":
        print(list_presets())
        return 0
    ap.error(f"unknown command {a.cmd}")


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def main(argv: list[str] | None = None) -> int:
    """The command line; returns the exit status (docs/cli.md)."""
    _skip_numba_blas_probe()
    ap = build_parser()
    a = ap.parse_args(argv)
    try:
        return _dispatch(ap, a, argv)
    except KeyboardInterrupt:
        print("rt-ctrl: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        raise
    except Exception as exc:  # noqa: BLE001 - one line, never a traceback (unless asked for)
        code, line = failure(exc)
        if code == EXIT_INTERNAL and os.environ.get("RTCTRL_TRACEBACK"):
            traceback.print_exc()
        print(line, file=sys.stderr)
        return code


def _is_viewer_error(exc: BaseException) -> bool:
    """A Rerun viewer that cannot start here: bad input (the sink module is loaded when one was tried)."""
    rs = sys.modules.get("telemetry.rerun_sink")
    return rs is not None and isinstance(exc, rs.ViewerError)


def failure(exc: BaseException) -> tuple[int, str]:
    """(exit status, the one line on stderr) of a command that raised exc."""
    node = sys.modules.get("rt_ctrl.node")
    if node is not None and isinstance(exc, node.NodeError):  # the controller node stopped on a fault (no plant)
        return EXIT_FAULT, f"rt-ctrl: fault: {_one_line(exc)}"
    if isinstance(exc, (ConfigError, BusError)) or _is_viewer_error(exc):
        return EXIT_BAD_INPUT, f"rt-ctrl: error: {_one_line(exc)}"
    if isinstance(exc, FaultError):
        return EXIT_FAULT, f"rt-ctrl: fault: {_one_line(exc)}"
    if isinstance(exc, OSError):  # the disk full or gone under a running command
        where = f" ({exc.filename})" if exc.filename else ""
        return EXIT_FAULT, f"rt-ctrl: fault: {exc.strerror or _one_line(exc)}{where}"
    return EXIT_INTERNAL, (f"rt-ctrl: internal error: {type(exc).__name__}: {_one_line(exc)} (a bug; "
                           "RTCTRL_TRACEBACK=1 prints the traceback)")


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
        rc = EXIT_PIPE
    with contextlib.suppress(BrokenPipeError):
        sys.stderr.flush()
    os._exit(rc)


if __name__ == "__main__":
    entry()
