"""Starting the nodes: ports from the config, the plant process, the recorder, and the runs.

A run over a bus (`realtime_run`, `lockstep_over_bus`) first removes what killed runs left
behind (shared-memory rings and temp dirs whose pid is dead), then makes one private temp dir
(mode 0700, `rtctrl-<pid>-*`) for the plant's config file and the run's credentials, and removes
it at the end on every path (normal end, exception, SIGINT/SIGTERM). The signal handling is the
caller's choice (`RunScope(signals=True)`, the command line's): then SIGTERM before the loop starts
ends the run like Ctrl-C, and during the loop SIGINT/SIGTERM stop it at its next tick; without it
no handler is touched. When it launches the plant it draws a per-run `bus.run_id`
(when the config's is 0), makes per-run Zenoh certificates (`bus.zenoh.auth = "auto"`, no
`tls_cert`) or a CAN SecOC key (`bus.can.secoc`, no `secoc_key`), and gives each node its own
role's files. Every port gets `FramePolicy.from_config` of its config.

The spawned plant dies with the controller (PR_SET_PDEATHSIG) and reports its end (one JSON
line on a pipe: status, counters); the launcher logs the plant's bus counters
(`plant_bus_counters`) and its summary before the telemetry ring closes. What went wrong outside
the controller's own loop (the plant's or the recorder's end, a full disk) is in
`BusRun.faults` (non-empty: the run failed) and `BusRun.warnings` (e.g. dropped telemetry rows).
Every sink is built from a `telemetry.sinks.SinkSpec`, here (`open_sinks`) or in the recorder process.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import secrets
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rt_ctrl.config import Config, ConfigError
from rt_ctrl.run import Run, build, build_plant, robot_metadata
from rt_link.base import ControllerPort, FramePolicy, PlantPort
from rt_link.rt import RateClock, RtSetup, StopFlag, die_with_parent, leave_realtime, setup_realtime
from telemetry import events
from telemetry.events import Event
from telemetry.sinks import FanSink, Sink, SinkSpec, make

PARENT_ENV = "RTCTRL_LAUNCHER_PID"  # set for a plant the launcher started: the launcher's pid
RUN_DIR_PREFIX = "rtctrl-"
_RUN_DIR_RE = re.compile(r"^rtctrl-(\d+)-")
PLANT_GRACE_S = 2.0  # after the controller's stop frame, before SIGTERM (then as long again before SIGKILL)

Log = Callable[[str], None]


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _stale_ns(ms: float) -> int:
    return int(ms * 1e6)


# --- ports and the bus's security ---------------------------------------------------------------

def _port(cfg: Config, bus: str, role: str) -> Any:
    """Open one side's port on a bus that reaches other processes (zenoh or can)."""
    timeout_ms = cfg.safety.state_timeout_ms if role == "controller" else cfg.safety.command_timeout_ms
    if bus == "zenoh":
        from rt_link import zenoh_bus as mod

        config_cls: Any = mod.ZenohConfig
    elif bus == "can":
        from rt_link import can_bus as mod

        config_cls = mod.CanConfig
    else:
        raise ConfigError(f"bus {bus!r} has no {role} port across processes (use zenoh or can)")
    opener = mod.open_controller if role == "controller" else mod.open_plant
    try:
        bus_cfg = config_cls.from_config(cfg)
        return opener(bus_cfg, cfg.n, _stale_ns(timeout_ms), policy=FramePolicy.from_config(cfg))
    except ValueError as exc:  # a bus setting the transport refuses (endpoint, key, interface option)
        raise ConfigError(f"bus.{bus}: {exc}") from None


def bus_load_warnings(cfg: Config, bus: str) -> list[str]:
    """A CAN bus's load warnings for this config (rt_link.can_bus.load_notes), as `rt-ctrl: warning:` lines;
    ConfigError (one line) when the bus cannot carry the joints at the rate. Nothing for other buses."""
    if bus != "can":
        return []
    from rt_link import can_bus

    try:
        return [f"rt-ctrl: warning: {note}" for note in can_bus.load_notes(cfg, cfg.n)]
    except can_bus.CanBusError as exc:
        raise ConfigError(str(exc)) from None


def controller_port(cfg: Config, bus: str) -> ControllerPort:
    """The controller's port on the configured bus (zenoh or can); the runs that open it have said its
    bus-load warnings (lockstep_over_bus, realtime_run), and a CAN port refuses a bus it overloads."""
    return _port(cfg, bus, "controller")


def plant_port(cfg: Config, bus: str) -> PlantPort:
    """The plant's port on the configured bus (zenoh or can); started by hand, it says when the bus is open."""
    by_hand = PARENT_ENV not in os.environ
    if by_hand:
        for note in security_notes(cfg, bus):
            _stderr(note)
    port = _port(cfg, bus, "plant")
    if by_hand:  # a CAN port's bus-load warnings (it refuses a bus it overloads itself)
        for note in getattr(port, "load_notes", ()):
            _stderr(f"rt-ctrl: warning: {note}")
    return port


def same_process_ports(cfg: Config, bus: str) -> tuple[ControllerPort, PlantPort]:
    """Both ports in this process (in-process link, or CAN on the `virtual` interface)."""
    policy = FramePolicy.from_config(cfg)
    if bus == "inproc":
        from rt_link.inproc import inproc_pair

        return inproc_pair(cfg.n, policy=policy)
    if bus == "can":
        from rt_link import can_bus

        cc = can_bus.CanConfig.from_config(cfg)
        return (can_bus.open_controller(cc, cfg.n, None, policy=policy),
                can_bus.open_plant(cc, cfg.n, None, policy=policy))
    raise ConfigError(f"bus {bus!r} cannot run both nodes in one process")


def plant_in_process(cfg: Config, bus: str) -> bool:
    """True when the plant must run in a thread of this process (inproc, or CAN `virtual`)."""
    return bus == "inproc" or (bus == "can" and cfg.section("bus.can")["interface"] == "virtual")


def security_notes(cfg: Config, bus: str) -> list[str]:
    """One line per way the configured bus is open to anyone who reaches it (empty when it is not)."""
    if bus == "zenoh" and cfg.section("bus.zenoh")["auth"] == "none":
        return ['rt-ctrl: warning: the Zenoh bus is not authenticated (bus.zenoh.auth = "none"): '
                "any process that reaches its endpoints can send states and commands"]
    return []


def make_zenoh_credentials(directory: Path) -> Any:
    """Per-run Zenoh certificates (CA, controller, plant, observer) in directory (rt_link.zenoh_security)."""
    try:
        from rt_link.zenoh_security import make_credentials
    except ImportError as exc:
        raise ConfigError(f'bus.zenoh.auth = "auto" needs per-run credentials, which this install cannot make '
                          f'({exc}); set bus.zenoh.auth = "none" or give bus.zenoh.tls_cert') from None
    return make_credentials(directory)


def make_can_key(path: Path) -> Path:
    """A per-run CAN SecOC key file at path (rt_link.can_bus.make_secoc_key); returns path."""
    from rt_link import can_bus

    fn = getattr(can_bus, "make_secoc_key", None)
    if fn is None:
        raise ConfigError("bus.can.secoc = true needs a key and this install cannot make one; "
                          "give bus.can.secoc_key")
    fn(path)
    return path


def draw_run_id() -> int:
    """A random per-run bus.run_id: odd, so never 0, and below 2**63."""
    return secrets.randbits(63) | 1


@dataclass
class RunConfigs:
    """One run's configs: `log` (what the log embeds: the run id, no credential paths) and one per node."""

    log: Config
    controller: Config
    plant: Config


def run_configs(cfg: Config, bus: str, run_dir: Path, launch_plant: bool, log: Log) -> RunConfigs:
    """Draw the run id and the per-run credentials when this run launches the plant (see the module doc)."""
    for note in security_notes(cfg, bus):
        log(note)
    if not launch_plant:  # the plant is started apart: it can only share what the config says
        return RunConfigs(cfg, cfg, cfg)
    base = cfg.with_values({"bus.run_id": draw_run_id()}) if int(cfg.section("bus")["run_id"]) == 0 else cfg
    ctrl = plant = base
    if bus == "zenoh" and not plant_in_process(cfg, bus):
        z = cfg.section("bus.zenoh")
        if z["auth"] == "auto":  # both nodes on this host: per-run credentials, one role each (the configured
            if z["tls_cert"]:  # tls_* files are one node's, for nodes started apart: the plant needs its own)
                log("rt-ctrl: note: this run launches its plant, so it uses per-run credentials; the configured "
                    "bus.zenoh.tls_* files are for nodes started apart (rt-ctrl ctrl / plant)")
            creds = make_zenoh_credentials(run_dir / "tls")
            ctrl, plant = (base.with_values({f"bus.zenoh.{k}": v for k, v in creds.for_role(role).items()})
                           for role in ("controller", "plant"))
    elif bus == "can":
        c = cfg.section("bus.can")
        if c["secoc"] and not c["secoc_key"]:
            ctrl = plant = base.with_values({"bus.can.secoc_key": str(make_can_key(run_dir / "secoc.key"))})
    return RunConfigs(base, ctrl, plant)


def rt_setup_for(cfg: Config, role: str) -> RtSetup:
    r = cfg.section("rt")
    if not r["enabled"]:
        return RtSetup(refused=["real-time setup disabled (rt.enabled = false)"])
    prio = r["priority"] if role == "ctrl" else r["plant_priority"]
    cpu = r["cpu"] if role == "ctrl" else r["plant_cpu"]
    if cpu >= (os.cpu_count() or 1):
        cpu = None
    return setup_realtime(priority=prio, cpu=cpu, lock_memory=r["lock_memory"], freeze_gc=r["freeze_gc"],
                          dma_latency=r["dma_latency"])


def clock_factory(cfg: Config):
    r = cfg.section("rt")
    return lambda rate: RateClock(rate, int(r["spin_us"] * 1e3), int(r["stall_periods"]))


# --- leftovers and the run's private directory ------------------------------------------------------

def stale_run_dirs(base: str | None = None) -> list[Path]:
    """Temp dirs rtctrl-<pid>-* of this user whose pid is dead (left by a killed run)."""
    from telemetry.ring import pid_alive

    root = Path(base or tempfile.gettempdir())
    out = []
    try:
        entries = list(os.scandir(root))
    except OSError:
        return []
    uid = os.getuid()
    for e in entries:
        m = _RUN_DIR_RE.match(e.name)
        if not m:
            continue
        try:
            if not e.is_dir(follow_symlinks=False) or e.stat(follow_symlinks=False).st_uid != uid:
                continue
        except OSError:
            continue
        if not pid_alive(int(m.group(1))):
            out.append(Path(e.path))
    return sorted(out)


def clean_stale(log: Log = _stderr, tmp_base: str | None = None) -> list[str]:
    """Remove rings and temp dirs of dead runs; say so in one line when there were any; returns what went."""
    from telemetry.ring import SHM_DIR, remove_stale_rings

    rings = remove_stale_rings()
    dirs = []
    for d in stale_run_dirs(tmp_base):
        shutil.rmtree(d, ignore_errors=True)
        if not d.exists():
            dirs.append(str(d))
    gone = [f"{SHM_DIR}/{r}" for r in rings] + dirs
    if gone:
        shown = ", ".join(gone[:4]) + (f" and {len(gone) - 4} more" if len(gone) > 4 else "")
        log(f"rt-ctrl: removed what killed runs left behind: {len(rings)} shared-memory ring(s), "
            f"{len(dirs)} temp dir(s) ({shown})")
    return gone


class _Interrupt(KeyboardInterrupt):
    """SIGTERM before the loop's own handler: ends the run as Ctrl-C does."""


class RunScope:
    """One run's private temp dir, its stop flag and, when the caller asks, its signal handling (a context manager).

    On entry: leftovers of dead runs are removed and the dir `rtctrl-<pid>-*` (0700) is made; on
    exit the dir is removed. `stop` is the flag the run's loops poll.

    With signals=True (the command line's runs; library callers leave it off and no handler is
    touched): on entry SIGTERM raises KeyboardInterrupt and SIGXFSZ is ignored; `arm()`, just
    before a loop, makes SIGINT/SIGTERM set `stop` (the loop ends at its next tick); `shield()`
    makes them only set `signalled`, so the teardown runs to its end; on exit the previous handlers
    come back.
    """

    def __init__(self, log: Log = _stderr, signals: bool = False) -> None:
        self.log = log
        self.signals = signals
        self.dir: Path = Path()
        self.stop = StopFlag()
        self.signalled = 0
        self._saved: dict[int, Any] = {}

    def __enter__(self) -> RunScope:
        clean_stale(self.log)
        self.dir = Path(tempfile.mkdtemp(prefix=f"{RUN_DIR_PREFIX}{os.getpid()}-"))
        os.chmod(self.dir, 0o700)
        self._set({signal.SIGTERM: self._raise})
        if hasattr(signal, "SIGXFSZ"):  # a file beyond RLIMIT_FSIZE: EFBIG (a disk-full fault), not death
            self._set({signal.SIGXFSZ: signal.SIG_IGN})
        return self

    def _set(self, handlers: dict[int, Any]) -> None:
        if not self.signals:
            return
        for sig, h in handlers.items():
            with contextlib.suppress(ValueError):  # not the main thread: leave signals alone
                old = signal.signal(sig, h)
                self._saved.setdefault(sig, old)

    def _raise(self, signum: int, _frame: Any) -> None:
        self.signalled = signum
        self.shield()
        raise _Interrupt()

    def _note(self, signum: int, _frame: Any) -> None:
        self.signalled = self.signalled or signum

    def arm(self) -> StopFlag:
        """From now on SIGINT/SIGTERM set `stop` (the loop about to start ends at its next tick); returns `stop`."""
        self._set({signal.SIGTERM: self.stop, signal.SIGINT: self.stop})
        return self.stop

    def shield(self) -> None:
        """From now on SIGINT/SIGTERM only note themselves (the teardown must finish)."""
        self._set({signal.SIGTERM: self._note, signal.SIGINT: self._note})

    def __exit__(self, *exc: object) -> None:
        try:
            shutil.rmtree(self.dir, ignore_errors=True)
        finally:
            for sig, h in self._saved.items():
                with contextlib.suppress(ValueError, TypeError):
                    signal.signal(sig, h)
            self._saved = {}


def _scope(scope: RunScope | None, log: Log) -> Any:
    """The caller's RunScope (entered by the caller), or a new one without signal handling."""
    return contextlib.nullcontext(scope) if scope is not None else RunScope(log)


def _write_private(path: Path, text: str) -> Path:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    return path


# --- the plant node -----------------------------------------------------------------------------

def plant_node(cfg: Config, port: PlantPort, mode: str, log=None, stop: StopFlag | None = None,
               rt: bool = True) -> Any:
    """Run the plant node on `port` until the controller stops it or is gone; returns the PlantReport.

    The report carries the port's bus counters. Launched by `rt-ctrl run` / `sim --bus` (the
    launcher's pid in RTCTRL_LAUNCHER_PID), a stop by the parent-death signal reads as
    "controller gone".
    """
    from plant_emulator import node

    log = log or _stderr
    plant = build_plant(cfg)
    startup_s = float(cfg.section("run")["startup_timeout_s"])
    if mode == "lockstep":
        rep = node.run_lockstep(plant, port, cfg.rate_hz, float(cfg.section("bus")["resend_ms"]),
                                idle_timeout_s=startup_s, log=log, stop=stop)
    else:
        # numba's cache loads before SCHED_FIFO: at a real-time priority they would starve another arm's
        # plant on the same CPU and priority (its controller's state watchdog fires)
        node.warm_up(plant, np.zeros(plant.n), float(cfg.section("rt")["apply_phase"]))
        setup = rt_setup_for(cfg, "plant") if rt else RtSetup()
        if rt:
            log("plant " + setup.report())
        try:
            rep = node.run_paced(plant, port, cfg.rate_hz, float(cfg.section("rt")["apply_phase"]),
                                 cfg.safety.command_timeout_ms, np.array(cfg.safety.safe_torque),
                                 clock_factory(cfg), log=log, stop=stop,
                                 orphan_hold_s=float(cfg.section("safety")["orphan_hold_s"]),
                                 startup_timeout_s=startup_s)
        finally:
            if rt:
                leave_realtime()  # the teardown at normal priority
    parent = os.environ.get(PARENT_ENV, "")
    if rep.status == node.SIGNALLED and rep.signum == signal.SIGTERM and parent.isdigit() and _parent_dies(int(parent)):
        rep.status, rep.exit_reason = node.ORPHANED, "controller gone: its process died (parent-death signal)"
    rep.counters = dict(port.counters.as_dict())
    return rep


def _parent_dies(parent: int, within_s: float = 0.5) -> bool:
    """True when the launcher `parent` is gone or goes within within_s (a dying process's threads end one
    by one: the parent-death signal can come while its pid still stands)."""
    from telemetry.ring import pid_alive

    end = time.monotonic() + within_s
    while True:
        if os.getppid() != parent or not pid_alive(parent):
            return True
        if time.monotonic() >= end:
            return False
        time.sleep(0.01)


@dataclass
class PlantProcess:
    """A plant the launcher started in its own process, and how it ended."""

    proc: subprocess.Popen
    report_fd: int
    report: dict[str, Any] | None = None  # its JSON report (None when it died before writing one)
    signalled: str = ""  # the signal the launcher had to send ("" when it ended by itself)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def wait(self, grace_s: float = PLANT_GRACE_S, beat: Callable[[], None] | None = None) -> int:
        """Let it end by itself for grace_s (calling beat between waits), then SIGTERM, then SIGKILL."""
        for sig in (None, signal.SIGTERM, signal.SIGKILL):
            if sig is not None and self.proc.poll() is None:
                self.signalled = signal.Signals(sig).name
                with contextlib.suppress(ProcessLookupError):
                    self.proc.send_signal(sig)
            end = time.monotonic() + grace_s
            while self.proc.poll() is None and time.monotonic() < end:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self.proc.wait(0.05)
                if beat is not None:
                    beat()
            if self.proc.poll() is not None:
                break
        code = self.proc.wait()
        self.report = self._read_report()
        return code

    def _read_report(self) -> dict[str, Any] | None:
        buf = b""
        end = time.monotonic() + 1.0
        try:
            while time.monotonic() < end:
                ready, _, _ = select.select([self.report_fd], [], [], max(end - time.monotonic(), 0.0))
                if not ready:
                    break
                chunk = os.read(self.report_fd, 65536)
                if not chunk:
                    break
                buf += chunk
        except OSError:
            pass
        finally:
            with contextlib.suppress(OSError):
                os.close(self.report_fd)
        for line in reversed(buf.decode("utf-8", "replace").splitlines()):
            with contextlib.suppress(ValueError):
                msg = json.loads(line)
                if isinstance(msg, dict) and isinstance(msg.get("plant"), dict):
                    return msg["plant"]
        return None


def spawn_plant(cfg: Config, bus: str, mode: str, run_dir: Path) -> PlantProcess:
    """Start `rt-ctrl plant` in its own process with this run's config (a 0600 file in run_dir).

    The plant gets SIGTERM when this process dies (PR_SET_PDEATHSIG; call from the main thread)
    and writes its JSON report to a pipe the launcher reads after it ends.
    """
    name = _write_private(run_dir / f"plant-{mode}.toml", cfg.to_toml(credentials=True))
    cmd = [sys.executable, "-m", "rt_ctrl.cli", "plant", "--config", str(name), "--bus", bus, "--mode", mode]
    from plant_emulator.node import REPORT_FD_ENV

    r, w = os.pipe()
    env = dict(os.environ)
    env[REPORT_FD_ENV] = str(w)
    env[PARENT_ENV] = str(os.getpid())
    try:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, env=env, pass_fds=(w,),
                                preexec_fn=die_with_parent(os.getpid()))
    except BaseException:
        os.close(r)
        raise
    finally:
        os.close(w)
    return PlantProcess(proc, r)


def stop_process(p: subprocess.Popen, timeout: float = 3.0) -> int:
    try:
        return p.wait(timeout)
    except subprocess.TimeoutExpired:
        p.terminate()
        try:
            return p.wait(2.0)
        except subprocess.TimeoutExpired:
            p.kill()
            return p.wait()


def _signame(code: int) -> str:
    sig = -code if code < 0 else code - 128
    try:
        return signal.Signals(sig).name
    except ValueError:
        return f"signal {sig}"


def plant_faults(code: int | None, report: dict[str, Any] | None, signalled: str = "",
                 run_signalled: bool = False) -> tuple[list[str], list[str]]:
    """Faults and warnings from how the plant ended (its exit code, its report, what the launcher sent).

    code None: a plant thread (its report only). A plant stopped by SIGINT/SIGTERM while the run
    itself was stopped by a signal (Ctrl-C reaches both) is no fault.
    """
    faults: list[str] = []
    warnings: list[str] = []
    rep = report or {}
    trips = int(rep.get("watchdog_trips", 0) or 0)
    if trips:
        faults.append(f"plant watchdog: {trips} trip(s), the safe torque held for "
                      f"{int(rep.get('watchdog_periods', 0) or 0)} periods (no command within "
                      "safety.command_timeout_ms)")
    reason = str(rep.get("exit_reason", "") or "")
    if signalled:
        warnings.append(f"the plant did not stop within {PLANT_GRACE_S:g} s of the controller's stop frame; "
                        f"the launcher sent {signalled}")
        return faults, warnings
    if code is None:
        status = rep.get("status", "stopped")
        if status not in ("stopped", "signal"):
            faults.append(f"plant: {reason or status}")
        return faults, warnings
    if code == 0:
        return faults, warnings
    if code < 0 or code > 128:
        name = _signame(code)
        if run_signalled and name in ("SIGINT", "SIGTERM"):
            return faults, warnings
        how = "killed" if code < 0 else "stopped"
        faults.append(f"plant process {how} by {name} (exit {code})" + (f": {reason}" if reason and code > 0 else ""))
        return faults, warnings
    faults.append(f"plant exited with status {code}: {reason or 'no report (see its messages above)'}")
    return faults, warnings


def recorder_faults(code: int | None, summary: dict[str, Any] | None, out: Path | None) -> tuple[list[str], list[str]]:
    """Faults and warnings from how the recorder ended (its exit code and its summary line)."""
    from telemetry.recorder import LOST_EVENT, STALE_EVENT

    faults: list[str] = []
    warnings: list[str] = []
    where = f"the log {out}" if out is not None else "the telemetry"
    if summary is None:
        if code is None:
            faults.append("recorder did not end")
        elif code < 0:
            faults.append(f"recorder killed by {_signame(code)}: {where} is cut where it stopped "
                          "(readable: read_log recovers it, the audit says truncated)")
        else:
            faults.append(f"recorder exited with status {code} before its summary: {where} may be cut")
        return faults, warnings
    faults += [f"recorder: {f}" for f in summary.get("faults", [])]
    end = str(summary.get("end", ""))
    if end in (LOST_EVENT, STALE_EVENT):
        faults.append(f"recorder ended early ({end}): {where} stops before the run's end")
    elif end.startswith("error"):
        faults.append(f"recorder: {end}")
    errors = int(summary.get("sink_errors", 0) or 0)
    if not faults and (errors or (code or 0) > 0):  # a signal after a clean summary is only how it was stopped
        faults.append(f"recorder exited with status {code}: {errors} sink error(s) (see its messages above)")
    rows, evs = int(summary.get("dropped_rows", 0) or 0), int(summary.get("dropped_events", 0) or 0)
    if rows or evs:
        warnings.append(f"telemetry: {rows} row(s) and {evs} event(s) dropped (the ring was full; "
                        "telemetry.ring_capacity)")
    return faults, warnings


def on_exit(pid: int, callback: Callable[[str], None]) -> bool:
    """Call callback(how) from a thread when the child pid exits ("was killed by SIGKILL", "exited with
    status 2"); the thread waits on the process's pidfd, so it costs nothing meanwhile. False if it cannot."""
    try:
        fd = os.pidfd_open(pid)
    except (AttributeError, OSError):
        return False

    def watch() -> None:
        try:
            select.select([fd], [], [])
        except (OSError, ValueError):
            return
        finally:
            with contextlib.suppress(OSError):
                os.close(fd)
        how = "exited"
        with contextlib.suppress(OSError, ChildProcessError):
            info = os.waitid(os.P_PID, pid, os.WEXITED | os.WNOWAIT | os.WNOHANG)  # peek, do not reap
            if info is not None:
                how = (f"was killed by {_signame(-info.si_status)}" if info.si_code in (os.CLD_KILLED, os.CLD_DUMPED)
                       else f"exited with status {info.si_status}")
        callback(how)

    threading.Thread(target=watch, name=f"watch-{pid}", daemon=True).start()
    return True


class _RecorderWatch:
    """Says at once (one line) when the recorder dies during the run; the control goes on.

    Set `ending` before stopping the recorder on purpose.
    """

    def __init__(self, rec: Any, ring: Any, log: Log) -> None:
        self.ending = False
        self.died = ""
        self._rec, self._ring, self._log = rec, ring, log
        on_exit(rec.pid, self._exited)

    def _exited(self, how: str) -> None:
        if self.ending:
            return
        self.died = how
        with contextlib.suppress(Exception):
            rows = int(self._ring.head)
            self._log(f"rt-ctrl: the recorder (pid {self._rec.pid}) {how} during the run, after about {rows} rows; "
                      "the control goes on to the end, the log stops there")


class _StartWatch:
    """Stops the controller's wait for the first state when the plant process ends before sending one."""

    def __init__(self, nodes: Any, stop: StopFlag) -> None:
        self.how = ""
        self._nodes, self._stop = nodes, stop
        if nodes.proc is not None:
            on_exit(nodes.proc.pid, self._exited)

    def _exited(self, how: str) -> None:
        port = self._nodes.cport
        if port is not None and port.counters.accepted == 0:
            self.how = how
            self._stop.flag = True

    def check(self, exc: BaseException) -> None:
        """Raise a NodeError that names the plant's end instead of exc, when the plant ended first."""
        if self.how:
            from rt_ctrl.node import NodeError

            raise NodeError(f"the plant process {self.how} before it sent a state (see its messages above)") from exc


@dataclass
class BusRun:
    """What a run over a bus produced.

    `faults`: one line each for what went wrong outside the controller's own loop (the plant's
    or the recorder's end, a full disk): non-empty means the run failed. The controller's own
    fault is `report.fault` (when the plant's end explains it, that line says so too).
    `warnings`: worth saying, not a failure (e.g. dropped telemetry rows).
    """

    run: Run
    report: Any
    rows: np.ndarray | None
    counters: dict[str, int]
    plant_exit: int | None
    setup: RtSetup | None
    wall_s: float
    out: Path | None
    recorder: Any = None  # realtime_run with a Rerun web sink: the recorder, still serving
    serving: str = ""  # ... and the web viewer's URL ("" when nothing serves)
    viewer: Any = None  # lockstep_over_bus with a Rerun web sink: the sink itself, still serving
    faults: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    plant_report: dict[str, Any] | None = None  # the plant's own report (status, exit_reason, counters, ...)
    plant_counters: dict[str, int] = field(default_factory=dict)  # the plant port's bus counters
    run_id: int = 0  # bus.run_id of the run (drawn per run when the config's is 0 and the plant was launched)

    def serve_until_stopped(self, stop: StopFlag | None = None, poll_s: float = 0.1) -> None:
        """Keep the web viewer up until `stop` is set (the command line installs it for SIGINT/SIGTERM), Ctrl-C,
        or the recorder ends; then stop it."""
        stop = StopFlag() if stop is None else stop
        rec, viewer, self.recorder, self.viewer, self.serving = self.recorder, self.viewer, None, None, ""
        if viewer is not None:  # in this process: the sink's own serve loop, then close
            try:
                viewer.serve(alive=lambda: not stop.flag)
            finally:
                viewer.close()
        if rec is None:
            return
        try:
            while not stop.flag and rec.alive:
                time.sleep(poll_s)
        except KeyboardInterrupt:
            pass
        finally:
            rec.stop(10.0, grace=0.0)


class _Nodes:
    """The plant side of a run (a process, a thread or nobody) and the controller's port; ends them in order."""

    def __init__(self) -> None:
        self.cport: ControllerPort | None = None
        self.pport: PlantPort | None = None
        self.proc: PlantProcess | None = None
        self.thread: threading.Thread | None = None
        self.stop_plant = StopFlag()
        self.thread_report: Any = None

    def start(self, cfgs: RunConfigs, bus: str, mode: str, spawn: bool, scope: RunScope) -> None:
        """Open the controller's port and start the plant (a process, or a thread on an in-process bus)."""
        if plant_in_process(cfgs.controller, bus):
            if not spawn:
                raise ConfigError(f"rt-ctrl ctrl needs a bus that reaches another process, not {bus}")
            self.cport, self.pport = same_process_ports(cfgs.controller, bus)
            self.thread = threading.Thread(target=self._plant_thread, args=(cfgs.plant, mode), daemon=True,
                                           name="plant")
            self.thread.start()
        else:
            self.cport = controller_port(cfgs.controller, bus)
            if spawn:
                self.proc = spawn_plant(cfgs.plant, bus, mode, scope.dir)

    def _plant_thread(self, cfg: Config, mode: str) -> None:
        self.thread_report = plant_node(cfg, self.pport, mode, stop=self.stop_plant, rt=False)

    def end(self, beat: Callable[[], None] | None, run_signalled: bool,
            sent_stop: bool = True) -> tuple[int | None, dict[str, Any] | None, list[str], list[str]]:
        """Stop the plant: it ends by itself on the controller's stop frame (sent_stop), else at once by SIGTERM.

        Returns (plant exit code, plant report, faults, warnings); the ports stay open (close()).
        """
        code: int | None = None
        report: dict[str, Any] | None = None
        faults: list[str] = []
        warnings: list[str] = []
        if self.proc is not None:
            code = self.proc.wait(PLANT_GRACE_S if sent_stop else 0.0, beat)
            report = self.proc.report
            if sent_stop:
                faults, warnings = plant_faults(code, report, self.proc.signalled, run_signalled)
        elif self.thread is not None:
            self.thread.join(0.5 if sent_stop else 0.0)
            self.stop_plant.flag = True
            self.thread.join(2.0)
            if self.thread_report is not None:
                report = self.thread_report.as_dict()
                faults, warnings = plant_faults(None, report, "", run_signalled)
        return code, report, faults, warnings

    def close(self) -> dict[str, int]:
        """Close both ports; the controller port's counters."""
        counters: dict[str, int] = {}
        if self.cport is not None:
            counters = self.cport.counters.as_dict()
            self.cport.close()
        if self.pport is not None:
            self.pport.close()
        return counters


def _count(report: dict[str, Any], key: str) -> int:
    try:
        return int(report.get(key) or 0)
    except (TypeError, ValueError):
        return 0


def _plant_events(t: float, tick: int, report: dict[str, Any] | None, counters: dict[str, int],
                  faults: list[str]) -> list[Event]:
    """The closing plant records: its bus counters, its summary (from its JSON report), a Fault per plant fault."""
    evs: list[Event] = []
    if counters:
        evs.append(events.BusCounters.of(t, tick, counters, "plant"))
    if report is not None:
        evs.append(events.PlantSummary(t, tick, str(report.get("status", "")), _count(report, "exit_code"),
                                       _count(report, "periods"), _count(report, "commands"),
                                       _count(report, "late_commands"), _count(report, "watchdog_trips")))
    evs += [events.Fault(t, tick, events.CAUSE_PLANT, f) for f in faults]
    return evs


def _last_tick(rep: Any) -> tuple[float, int]:
    """(t, tick) of the controller's LoopSummary, the run's last record; (0, 0) without one."""
    for ev in reversed(getattr(rep, "events", None) or []):
        if isinstance(ev, events.LoopSummary):
            return ev.t, ev.tick
    return 0.0, 0


def _merge_plant_faults(rep: Any, faults: list[str], into: list[str]) -> None:
    """The plant's faults: into the controller's own fault line when that fault is their effect, else `into`."""
    if not faults:
        return
    if rep is not None and getattr(rep, "fault", ""):
        rep.fault = f"{rep.fault}; {'; '.join(faults)}"
    else:
        into.extend(faults)


def run_metadata(cfg: Config, mode: str, **extra: str) -> dict[str, str]:
    """The `rtctrl` metadata of a run's log and sinks: controller, source, mode, bus_robot (the keys' robot
    name), the robot (a URDF arm's name, URDF path and joint names, for the 3D view) and `extra`."""
    return {"controller": cfg.controller.kind, "source": cfg.source, "mode": mode,
            "bus_robot": str(cfg.section("bus")["robot"]), **extra, **robot_metadata(cfg)}


def open_sinks(specs: Sequence[SinkSpec], n: int, config_toml: str, metadata: dict[str, str],
               log: Log | None = None, guard: bool = False) -> FanSink | None:
    """The sinks the specs name, as one FanSink (None for no spec); those opened are closed when one fails."""
    parts: list[Sink] = []
    try:
        for spec in specs:
            parts.append(make(spec, n, config_toml, metadata))
    except BaseException:
        for p in parts:
            with contextlib.suppress(Exception):
                p.close()
        raise
    return FanSink(parts, log, guard=guard) if parts else None


def mcap_spec(out: Path | None) -> list[SinkSpec]:
    """The MCAP log's sink spec, the recorder's (none without a path)."""
    from telemetry.recorder import mcap_spec as recorder_mcap_spec

    return [] if out is None else [recorder_mcap_spec(out)]


def _is_web(spec: SinkSpec) -> bool:
    return spec.kind == "rerun" and spec.options.get("mode") == "web"


def lockstep_over_bus(cfg: Config, bus: str, out: Path | None, progress=None, spawn: bool = True,
                      sinks: Sequence[SinkSpec] = (), log: Log | None = None,
                      scope: RunScope | None = None) -> BusRun:
    """`rt-ctrl sim --bus`: the plant in its own process (or a thread for inproc / CAN virtual), lock-step.

    The rows and records go to the MCAP log `out` (when given) and to `sinks`; a Rerun web sink
    keeps serving after the run (BusRun.serve_until_stopped). `scope`: the caller's RunScope
    (the command line's handles signals), else one without signal handling.
    """
    from rt_ctrl.node import NodeError, run_lockstep

    log = log or _stderr
    for note in bus_load_warnings(cfg, bus):
        log(note)
    t0 = time.perf_counter()
    with _scope(scope, log) as scope:
        cfgs = run_configs(cfg, bus, scope.dir, spawn or plant_in_process(cfg, bus), log)
        run = build(cfgs.log)
        meta = run_metadata(cfg, f"sim --bus {bus}", run_id=str(cfgs.log.section("bus")["run_id"]))
        specs = [*mcap_spec(out), *sinks]
        viewer = None
        sink: FanSink | None = None
        nodes: _Nodes | None = None
        rep = rows = None
        done = False
        faults: list[str] = []
        warnings: list[str] = []
        hook = threading.excepthook
        try:
            sink = open_sinks(specs, cfg.n, cfgs.log.to_toml(), meta, log, guard=True)
            if sink is not None:
                fan = sink
                threading.excepthook = lambda a: fan.thread_failed(a) or hook(a)
                # a web viewer is kept serving after the run (BusRun.serve_until_stopped), like `sim`
                viewer = next((s for s, spec in zip(sink.sinks, specs) if _is_web(spec)), None)
            nodes = _Nodes()
            nodes.start(cfgs, bus, "lockstep", spawn, scope)
            stop = scope.arm()
            started = _StartWatch(nodes, stop)
            try:
                rep, rows = run_lockstep(run, nodes.cport, sink, float(cfg.section("bus")["resend_ms"]),
                                         float(cfg.section("run")["startup_timeout_s"]), progress=progress, stop=stop)
            except NodeError as exc:
                started.check(exc)
                raise
            done = True
        finally:
            scope.shield()
            plant_exit = report = None
            counters: dict[str, int] = {}
            plant_counters: dict[str, int] = {}
            if nodes is not None:
                stopped = bool(scope.signalled) or (rep is not None and "signal" in rep.exit_reason)
                plant_exit, report, p_faults, p_warn = nodes.end(None, stopped, sent_stop=rep is not None)
                warnings += p_warn
                plant_counters = dict((report or {}).get("counters") or {})
                if sink is not None:
                    t, tick = _last_tick(rep)
                    for ev in _plant_events(t, tick, report, plant_counters, p_faults):
                        sink.write_event(ev)
                _merge_plant_faults(rep, p_faults, faults)
                counters = nodes.close()
            if sink is not None:
                sink.close(keep=viewer if done else None)
                faults += sink.faults
            threading.excepthook = hook
    br = BusRun(run, rep, rows, counters, plant_exit, None, time.perf_counter() - t0, out, faults=faults,
                warnings=warnings, plant_report=report, plant_counters=plant_counters,
                run_id=int(cfgs.log.section("bus")["run_id"]))
    if viewer is not None:
        br.viewer, br.serving = viewer, viewer.url
    return br


def recorder_sinks(cfg: Config, extra: Sequence[SinkSpec] = ()) -> list[SinkSpec]:
    """The recorder's extra sinks from the config: Zenoh publishing (telemetry.publish: listening on
    publish_listen, or dialling the routers of publish_connect), then `extra`."""
    specs: list[SinkSpec] = []
    t = cfg.section("telemetry")
    if t["publish"]:
        robot = cfg.section("bus")["robot"]
        history = int(round(float(t["history_s"]) * cfg.rate_hz))  # rows in Zenoh's publisher cache (late joiners)
        if t["publish_connect"]:  # through routers, in client mode, with this node's own credentials
            z = {**cfg.section("bus.zenoh"), "mode": "client", "listen": [], "connect": list(t["publish_connect"])}
            specs.append(SinkSpec("zenoh", {"robot": robot, "history": history, "zenoh": z}))
        else:
            specs.append(SinkSpec("zenoh", {"robot": robot, "listen": list(t["publish_listen"]), "history": history}))
    return specs + list(extra)


def realtime_run(cfg: Config, bus: str, out: Path | None, spawn: bool = True, log=None,
                 sinks: Sequence[SinkSpec] = (), scope: RunScope | None = None) -> BusRun:
    """`rt-ctrl run` / `rt-ctrl ctrl`: the real-time loop; with spawn, the plant in its own process (paced).

    The end, in order: the loop stops (and sends its stop frame), the plant ends (the ring's
    heartbeat goes on meanwhile), the plant's counters and summary go into the ring, the ring
    closes, the recorder finishes the log, the run's temp dir goes. A recorder that dies during
    the run is said at once and the control goes on to the end (a logging failure never stops
    the arm); it is a fault of the run, like a full disk or a plant that ended on its own.

    With a Rerun web sink among sinks, the recorder closes its files when the run ends and
    keeps the web viewer up: the BusRun then has `serving` (its URL) and `recorder`; call
    `serve_until_stopped()` or `recorder.stop()`. `scope`: the caller's RunScope (the command
    line's handles signals), else one without signal handling.
    """
    from rt_ctrl.node import NodeError, run_realtime
    from telemetry.recorder import start_recorder
    from telemetry.ring import ShmRing

    log = log or _stderr
    for note in bus_load_warnings(cfg, bus):
        log(note)
    t0 = time.perf_counter()
    faults: list[str] = []
    warnings: list[str] = []
    with _scope(scope, log) as scope:
        cfgs = run_configs(cfg, bus, scope.dir, spawn, log)
        run = build(cfgs.log)
        rec = watch = nodes = rep = None
        setup = None
        serving = ""
        plant_exit = report = None
        counters: dict[str, int] = {}
        plant_counters: dict[str, int] = {}
        ring = ShmRing.create(cfg.n, capacity=int(cfg.section("telemetry")["ring_capacity"]))
        try:
            extra = _serving_specs(recorder_sinks(cfg, sinks))
            serves = any(x.options.get("keep_serving") for x in extra)
            if out is not None or extra:  # the recorder always writes MCAP; keep it only when asked
                meta = run_metadata(cfg, "run", bus=bus, run_id=str(cfgs.log.section("bus")["run_id"]))
                try:
                    rec = start_recorder(ring.name, str(out or scope.dir / "scratch.mcap"), cfg.n,
                                         cfgs.log.to_toml(), meta, sinks=extra)
                except RuntimeError as exc:  # e.g. the Rerun viewer could not start: the recorder said why above
                    raise ConfigError(f"{exc} (see the recorder's message above)") from None
                watch = _RecorderWatch(rec, ring, log)
            nodes = _Nodes()
            nodes.start(cfgs, bus, "paced", spawn, scope)
            stop = scope.arm()
            started = _StartWatch(nodes, stop)
            from rt_ctrl.tick import Tick

            Tick(run, ring=ring).warm_up()  # numba's cache loads before SCHED_FIFO (as the plant's)
            setup = rt_setup_for(cfg, "ctrl")
            log("controller " + setup.report())
            r = cfg.section("rt")
            try:
                rep = run_realtime(run, nodes.cport, ring, spin_ns=int(r["spin_us"] * 1e3),
                                   stall_periods=int(r["stall_periods"]), phase_ns=int(r["phase_us"] * 1e3),
                                   align=r["align"], startup_timeout_s=float(cfg.section("run")["startup_timeout_s"]),
                                   stop=stop)
            except NodeError as exc:
                started.check(exc)
                raise
        finally:
            leave_realtime()  # the teardown, the read-back and the audit at normal priority
            scope.shield()
            if watch is not None:
                watch.ending = True
            stopped = bool(scope.signalled) or (rep is not None and "signal" in rep.exit_reason)
            try:
                if nodes is not None:
                    plant_exit, report, p_faults, p_warn = nodes.end(ring.beat, stopped, sent_stop=rep is not None)
                    warnings += p_warn
                    plant_counters = dict((report or {}).get("counters") or {})
                    t, tick = _last_tick(rep)
                    for ev in _plant_events(t, tick, report, plant_counters, p_faults):
                        ring.put_event(ev)
                    _merge_plant_faults(rep, p_faults, faults)
                    counters = nodes.close()
            finally:
                ring.close()
                if rec is not None:
                    if rep is not None and serves and not stopped:  # files closed, the viewer keeps serving
                        end = rec.wait_summary(30.0) or {}
                        serving = str((end.get("serving") or [""])[0])
                    code = None if serving else rec.stop(10.0, grace=5.0)  # it ends by itself once the ring closes
                    r_faults, r_warn = recorder_faults(code, rec.summary, out)
                    faults += r_faults
                    warnings += r_warn
    return BusRun(run, rep, None, counters, plant_exit, setup, time.perf_counter() - t0, out,
                  recorder=rec if serving else None, serving=serving, faults=faults, warnings=warnings,
                  plant_report=report, plant_counters=plant_counters, run_id=int(cfgs.log.section("bus")["run_id"]))


def _serving_specs(specs: list[SinkSpec]) -> list[SinkSpec]:
    """The recorder's Rerun web sinks keep serving after the run (BusRun.serve_until_stopped ends them)."""
    return [SinkSpec(x.kind, {**x.options, "keep_serving": True}) if _is_web(x) else x for x in specs]
