"""A fleet: many robots from one TOML file, each an ordinary controller–plant pair behind Zenoh routers (docs/fleet.md).

The fleet file names the robots (each its `bus.robot` name, preset or config, controller, the host of its
controller and of its plant, extra `--set` keys) and, optionally, the hosts (a name, the address the other hosts
dial, the port of the host's router). `plan` turns it into the exact `rt-ctrl` command lines of every process on
every host — routers, plants, controllers, the fleet recorder — and `run_host` starts one host's part here and
supervises it. Every node runs in Zenoh client mode behind a router (peer mode would bypass the routers and
their access control); each robot has its own keys `rt/{robot}/…`, its own `bus.run_id`, its own certificates
(`rtctrl-{robot}-controller`, `rtctrl-{robot}-plant`), watchdogs and log `OUT/{robot}.mcap`.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import json
import math
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rt_ctrl.config import ConfigError, check_key_chunk, load_config, tomllib
from rt_ctrl.launch import draw_run_id, stop_process

LOCAL = "local"
LOCAL_ADDRESS = "127.0.0.1"
ROLES = ("router", "recorder", "plant", "controller")  # the start order on a host
FLEET_KEYS = {"duration", "out_dir", "record", "record_host", "certs", "rerun"}
HOST_KEYS = {"name", "address", "router_port"}
ROBOT_KEYS = {"name", "preset", "config", "controller", "host", "plant_host", "set"}
MAX_ROBOTS = 256
# keys the plan sets for every node; a robot's `set` may not change them (peer mode would bypass the routers)
PLAN_KEYS = ("bus.kind", "bus.robot", "bus.run_id", "bus.zenoh", "telemetry.publish", "telemetry.publish_connect",
             "telemetry.publish_listen")
RECORD_WAIT_MARGIN_S = 15.0  # the recorder waits for a robot's first row: its start-up timeout and this
CERT_DAYS = 1  # certificates made for a run on one host (a multi-host fleet brings its own: `rt-ctrl certs`)
END_GRACE_S = 30.0  # after the last controller: the plants, the recorder and the routers end within this
PR_SET_PDEATHSIG = 1
ROUTER_READY = "Zenoh router listening on"  # rt-ctrl router's line once its session is open


@dataclass(frozen=True)
class Host:
    """One host of the fleet: its name, the address the others dial, its router's port (0: no router)."""

    name: str
    address: str = LOCAL_ADDRESS
    router_port: int = 0

    @property
    def router(self) -> str:
        return f"tcp/{_bracket(self.address)}:{self.router_port}"


@dataclass(frozen=True)
class Robot:
    """One robot: its name (bus.robot), its config source, controller kind, hosts and extra --set keys."""

    name: str
    source: str  # a preset name, or a config file (source_is_file)
    source_is_file: bool
    controller: str | None
    host: str
    plant_host: str
    sets: tuple[str, ...] = ()


@dataclass
class Fleet:
    """A loaded fleet file (`load_fleet`)."""

    path: Path
    robots: list[Robot]
    hosts: list[Host]
    duration: float | None = None
    out_dir: Path = Path("runs/fleet")
    record: bool = True
    record_host: str = ""
    certs: Path | None = None
    rerun: str = "off"

    def host(self, name: str) -> Host:
        return next(h for h in self.hosts if h.name == name)

    @property
    def local(self) -> bool:
        """Every process on this host (no hosts named, or only the local one)."""
        return all(h.name == LOCAL for h in self.hosts)

    def router_for(self, host: str) -> Host:
        """The router a node on `host` dials: its own host's, else the first host's that has one."""
        h = self.host(host)
        return h if h.router_port else next(x for x in self.hosts if x.router_port)


@dataclass
class Proc:
    """One process of the plan: its role, robot (or ""), host, and the rt-ctrl arguments (after `rt-ctrl`)."""

    role: str
    robot: str
    host: str
    args: list[str]

    @property
    def label(self) -> str:
        return f"{self.robot} {self.role}" if self.robot else self.role

    def command(self) -> str:
        return shlex.join(["rt-ctrl", *self.args])

    def argv(self) -> list[str]:
        return [sys.executable, "-m", "rt_ctrl.cli", *self.args]


# --- the fleet file --------------------------------------------------------------------------------

def _bad(path: Path, msg: str) -> ConfigError:
    return ConfigError(f"fleet {path}: {msg}")


def _bracket(address: str) -> str:
    return f"[{address}]" if ":" in address else address


def _table(path: Path, raw: Any, where: str, keys: set[str]) -> dict[str, Any]:
    if not isinstance(raw, dict):
        raise _bad(path, f"{where} must be a table")
    extra = sorted(set(raw) - keys)
    if extra:
        raise _bad(path, f"{where}: unknown key(s) {', '.join(extra)} (known: {', '.join(sorted(keys))})")
    return raw


def _str(path: Path, raw: dict[str, Any], key: str, where: str, default: str | None = None) -> str | None:
    v = raw.get(key, default)
    if v is not None and (not isinstance(v, str) or not v.strip()):
        raise _bad(path, f"{where}.{key} must be a non-empty string, got {v!r}")
    return v


def load_fleet(path: str | os.PathLike) -> Fleet:
    """Read and check a fleet file; every robot's config is loaded once here, so a bad one is refused before
    anything starts (ConfigError, one line naming the robot)."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"fleet: no such file: {p}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"fleet {p}: cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise _bad(p, f"not valid TOML: {exc}") from None
    extra = sorted(set(data) - {"fleet", "host", "robot"})
    if extra:
        raise _bad(p, f"unknown table(s) {', '.join(extra)} (a fleet file has [fleet], [[host]] and [[robot]])")
    top = _table(p, data.get("fleet", {}), "[fleet]", FLEET_KEYS)
    hosts = _hosts(p, data.get("host", []))
    robots = _robots(p, data.get("robot", []), hosts)
    fleet = Fleet(path=p, robots=robots, hosts=hosts)
    if "duration" in top:
        d = top["duration"]
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not (math.isfinite(d) and d > 0):
            raise _bad(p, f"fleet.duration must be a positive number of seconds, got {d!r}")
        fleet.duration = float(d)
    fleet.out_dir = Path(_str(p, top, "out_dir", "fleet", "runs/fleet") or "runs/fleet")
    rec = top.get("record", True)
    if not isinstance(rec, bool):
        raise _bad(p, f"fleet.record must be true or false, got {rec!r}")
    fleet.record = rec
    fleet.record_host = _str(p, top, "record_host", "fleet", hosts[0].name) or hosts[0].name
    if fleet.record_host not in {h.name for h in hosts}:
        raise _bad(p, f"fleet.record_host = {fleet.record_host!r} is not one of the hosts")
    certs = _str(p, top, "certs", "fleet")
    fleet.certs = (p.parent / certs) if certs else None
    fleet.rerun = _str(p, top, "rerun", "fleet", "off") or "off"
    if fleet.rerun not in ("off", "save"):
        raise _bad(p, f"fleet.rerun = {fleet.rerun!r} is not one of off, save (the fleet view: docs/fleet.md)")
    if not fleet.local and fleet.certs is None:
        raise _bad(p, "a fleet on several hosts needs fleet.certs, a directory made by "
                      f"`rt-ctrl certs DIR --fleet {p}` and copied to every host")
    return fleet


def _name(p: Path, t: dict[str, Any], where: str, what: str) -> str:
    """A host's or robot's name: given, and a key chunk (it goes into keys, file names and paths)."""
    name = _str(p, t, "name", where)
    if name is None:
        raise _bad(p, f"{where} needs a name" + (" (its bus.robot)" if what == "robot" else ""))
    check_key_chunk(name, f"fleet {p}: {what} name")
    return name


def _hosts(p: Path, raw: Any) -> list[Host]:
    if not isinstance(raw, list):
        raise _bad(p, "host must be an array of tables ([[host]])")
    if not raw:  # one host, this one, with a router on a port chosen at start
        return [Host(LOCAL, LOCAL_ADDRESS, 0)]
    out: list[Host] = []
    for i, h in enumerate(raw):
        t = _table(p, h, f"host {i + 1}", HOST_KEYS)
        name = _name(p, t, f"host {i + 1}", "host")
        addr = _str(p, t, "address", f"host {name}", LOCAL_ADDRESS if name == LOCAL else None)
        if addr is None:
            raise _bad(p, f"host {name} needs an address (the one the other hosts dial)")
        port = t.get("router_port", 0)
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise _bad(p, f"host {name}: router_port must be a port 1-65535 (0: no router), got {port!r}")
        out.append(Host(name, addr, port))
    names = [h.name for h in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise _bad(p, f"host name(s) given twice: {', '.join(dup)}")
    if not any(h.router_port for h in out):
        raise _bad(p, "no host has a router (give at least one host a router_port)")
    return out


def _robots(p: Path, raw: Any, hosts: list[Host]) -> list[Robot]:
    if not isinstance(raw, list) or not raw:
        raise _bad(p, "a fleet needs at least one [[robot]]")
    if len(raw) > MAX_ROBOTS:
        raise _bad(p, f"at most {MAX_ROBOTS} robots per fleet file, got {len(raw)}")
    names = {h.name for h in hosts}
    out: list[Robot] = []
    for i, r in enumerate(raw):
        t = _table(p, r, f"robot {i + 1}", ROBOT_KEYS)
        name = _name(p, t, f"robot {i + 1}", "robot")
        if "-" in name and name.rsplit("-", 1)[-1] in ("controller", "plant"):
            raise _bad(p, f"robot {name!r}: a name ending in -controller or -plant would read as a certificate role")
        preset, config = _str(p, t, "preset", f"robot {name}"), _str(p, t, "config", f"robot {name}")
        if (preset is None) == (config is None):
            raise _bad(p, f"robot {name}: give one of preset or config")
        host = _str(p, t, "host", f"robot {name}", hosts[0].name) or hosts[0].name
        plant_host = _str(p, t, "plant_host", f"robot {name}", host) or host
        for key, h in (("host", host), ("plant_host", plant_host)):
            if h not in names:
                raise _bad(p, f"robot {name}: {key} = {h!r} is not one of the hosts ({', '.join(sorted(names))})")
        sets = t.get("set", [])
        if not isinstance(sets, list) or not all(isinstance(s, str) and "=" in s for s in sets):
            raise _bad(p, f"robot {name}: set must be a list of \"key=value\" strings")
        for x in sets:
            key = x.split("=", 1)[0].strip()
            if key in PLAN_KEYS or key.startswith("bus.zenoh."):
                raise _bad(p, f"robot {name}: set {key}: the fleet sets it (each robot's keys, run id, router, "
                              "certificates and client mode: docs/fleet.md)")
        src = preset if preset is not None else str((p.parent / config) if config else "")
        out.append(Robot(name, src, preset is None, _str(p, t, "controller", f"robot {name}"), host, plant_host,
                         tuple(sets)))
    dup = sorted({r.name for r in out if [x.name for x in out].count(r.name) > 1})
    if dup:
        raise _bad(p, f"robot name(s) given twice: {', '.join(dup)} (each robot needs its own keys)")
    return out


# --- the plan ---------------------------------------------------------------------------------------

def _tv(value: Any) -> str:
    """A TOML value for --set (strings and string lists as JSON, which TOML reads the same)."""
    return json.dumps(value)


def _source_args(r: Robot, role: str) -> list[str]:
    args = ["--config", r.source] if r.source_is_file else ["--preset", r.source]
    if r.controller and role == "controller":  # the plant's config needs no controller
        args += ["--controller", r.controller]
    return args


def _tls(certs: Path, role: str, robot: str = "") -> list[str]:
    stem = f"{robot}-{role}" if robot else role
    files = {"tls_root_ca": "ca.pem", "tls_cert": f"{stem}.pem", "tls_key": f"{stem}.key"}
    return [f"bus.zenoh.{k}={_tv(str(certs / v))}" for k, v in files.items()]


def _sets(keys: list[str]) -> list[str]:
    out: list[str] = []
    for k in keys:
        out += ["--set", k]
    return out


def plan(fleet: Fleet, certs: Path, run_ids: dict[str, int], out_dir: Path | None = None,
         duration: float | None = None) -> list[Proc]:
    """Every process of the fleet, host by host, in start order (routers, the recorder, plants, controllers)."""
    out = Path(out_dir or fleet.out_dir)
    dur = duration if duration is not None else fleet.duration
    procs: list[Proc] = []
    routers = [h for h in fleet.hosts if h.router_port]
    robots = [x for r in fleet.robots for x in ("--robot", r.name)]
    for i, h in enumerate(routers):
        # router i dials the routers before it (each link once); a router that comes back is dialled again
        peers = [x.router for x in routers[:i]]
        procs.append(Proc("router", "", h.name, ["router", "--listen", h.router, *robots,
                                                 *_sets([f"bus.zenoh.connect={_tv(peers)}", *_tls(certs, "router")])]))
    if fleet.record:
        rh = fleet.router_for(fleet.record_host)
        wait = max(_startup_s(r) for r in fleet.robots) + RECORD_WAIT_MARGIN_S
        rec = ["record", *robots, "--from", rh.router, "--out-dir", str(out / "recorder"), "--tls-dir", str(certs),
               "--wait", f"{wait:g}", "--force"]
        if fleet.rerun == "save":
            rec += ["--rerun", "save", "--rrd", str(out / "fleet.rrd")]
        procs.append(Proc("recorder", "", fleet.record_host, rec))
    for role in ("plant", "controller"):
        for r in fleet.robots:
            host = r.plant_host if role == "plant" else r.host
            router = fleet.router_for(host).router
            keys = [f"bus.kind={_tv('zenoh')}", f"bus.robot={_tv(r.name)}", f"bus.run_id={run_ids[r.name]}",
                    f"bus.zenoh.mode={_tv('client')}", f"bus.zenoh.listen={_tv([])}",
                    f"bus.zenoh.connect={_tv([router])}", *_tls(certs, role, r.name), *r.sets]
            if dur is not None:
                keys.append(f"run.duration={dur!r}")
            if role == "plant":
                args = ["plant", "--mode", "paced", *_source_args(r, role), *_sets(keys)]
            else:
                if fleet.record:  # the recorder process of the controller publishes through the router
                    keys += [f"telemetry.publish={_tv(True)}", f"telemetry.publish_connect={_tv([router])}"]
                args = ["ctrl", *_source_args(r, role), *_sets(keys), "--out", str(out / f"{r.name}.mcap"), "--force"]
            procs.append(Proc(role, r.name, host, args))
    order = {h.name: i for i, h in enumerate(fleet.hosts)}
    return sorted(procs, key=lambda x: (order[x.host], ROLES.index(x.role)))


@functools.lru_cache(maxsize=MAX_ROBOTS)
def _run_section(r: Robot) -> dict[str, Any]:
    """A robot's [run] section, its config as its nodes load it (read once per robot)."""
    return dict(load_config(r.source, list(r.sets), preset=not r.source_is_file).section("run"))


def _startup_s(r: Robot) -> float:
    """A robot's run.startup_timeout_s."""
    return float(_run_section(r)["startup_timeout_s"])


def check_robots(fleet: Fleet, duration: float | None = None) -> None:
    """Load every robot's config as its nodes will (a bad preset, key or value is refused now, naming the robot)."""
    for r in fleet.robots:
        sets = list(r.sets) + ([f"run.duration={duration!r}"] if duration is not None else [])
        if r.controller:
            sets.append(f"controller.kind={_tv(r.controller)}")
        try:
            cfg = load_config(r.source, sets, preset=not r.source_is_file)
        except ConfigError as exc:
            raise ConfigError(f"fleet {fleet.path}: robot {r.name}: {exc}") from None
        if cfg.section("bus")["kind"] != "zenoh":
            raise ConfigError(f"fleet {fleet.path}: robot {r.name}: a fleet runs over Zenoh (bus.kind = "
                              f"{cfg.section('bus')['kind']!r})")


def run_ids(fleet: Fleet) -> dict[str, int]:
    """A fresh bus.run_id per robot, all distinct (a frame of one robot is refused by another's checks)."""
    ids: dict[str, int] = {}
    for r in fleet.robots:
        while (x := draw_run_id()) in ids.values():
            pass
        ids[r.name] = x
    return ids


def make_certs(fleet: Fleet, directory: Path) -> Path:
    """Certificates for a fleet on this host: one CA, per-robot controller and plant certificates, the router's
    and the observer's (a multi-host fleet makes its own with `rt-ctrl certs DIR --fleet FILE`)."""
    from rt_link.zenoh_security import make_credentials

    make_credentials(directory, days=CERT_DAYS,
                     hosts=sorted({h.address for h in fleet.hosts}), robots=[r.name for r in fleet.robots])
    return directory


def host_files(procs: list[Proc], host: str) -> list[str]:
    """The certificate files a host needs: the CA, and the certificate and key of each of its processes only
    (a host holds no other robot's key)."""
    stems: list[str] = []
    for x in procs:
        if x.host == host:
            stem = {"router": "router", "recorder": "observer"}.get(x.role, f"{x.robot}-{x.role}")
            if stem not in stems:
                stems.append(stem)
    return ["ca.pem"] + [f"{s}.{e}" for s in stems for e in ("pem", "key")]


def print_plan(fleet: Fleet, procs: list[Proc], certs: Path, tag: str | None,
               out: Callable[[str], None] = print) -> None:
    """The exact commands, host by host (what `rt-ctrl fleet FILE --host NAME` runs there), each host's files."""
    out(f"# the fleet's certificates, once, on one host (private keys, mode 0600){'' if fleet.local else ':'}")
    out(shlex.join(["rt-ctrl", "certs", str(certs), "--fleet", str(fleet.path)]))
    for h in fleet.hosts:
        mine = [x for x in procs if x.host == h.name]
        if not mine:
            continue
        like = f"rt-ctrl fleet {shlex.quote(str(fleet.path))} --host {h.name}" + (f" --run {tag}" if tag else "")
        out(f"# host {h.name} ({h.address}): what `{like}` runs (it also supervises them and stops the router)")
        if not fleet.local:
            out(f"#   copy from {certs} to {certs} on {h.name} only: {' '.join(host_files(procs, h.name))}")
        for x in mine:
            out(x.command() + " &")


# --- running one host's part ------------------------------------------------------------------------

def _die_with(parent: int) -> Callable[[], None]:
    """In the child, before exec: SIGTERM when the fleet process dies (and at once if it is already gone)."""

    def setup() -> None:
        with contextlib.suppress(Exception):
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent:  # it died between the fork and the prctl
            os._exit(1)
        os.setpgrp()  # its own process group: a Ctrl-C reaches the fleet process, which stops the children in order

    return setup


@dataclass
class Child:
    """A started process of the plan, its output pumped to a log file (and, prefixed, to stderr)."""

    proc: Proc
    popen: subprocess.Popen
    log_path: Path
    pump: threading.Thread | None = None
    exit_code: int | None = None
    lines: list[str] = field(default_factory=list)


def start(proc: Proc, log_dir: Path, echo: Callable[[str], None] | None, prefix: list[str] | None = None,
          env: dict[str, str] | None = None) -> Child:
    """Start one process of the plan (argv under `prefix`, e.g. `ip netns exec NS`), its output to a file."""
    log_dir.mkdir(parents=True, exist_ok=True)
    name = f"{proc.robot}-{proc.role}" if proc.robot else proc.role
    log_path = log_dir / f"{name}.log"
    p = subprocess.Popen([*(prefix or []), *proc.argv()], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         stdin=subprocess.DEVNULL, preexec_fn=_die_with(os.getpid()), env=env)
    child = Child(proc, p, log_path)

    def pump() -> None:
        assert p.stdout is not None
        with open(log_path, "wb") as f:
            for raw in p.stdout:
                f.write(raw)
                f.flush()
                line = raw.decode(errors="replace").rstrip()
                child.lines.append(line)
                if len(child.lines) > 200:
                    del child.lines[:100]
                if echo is not None:
                    echo(f"[{proc.label}] {line}")

    child.pump = threading.Thread(target=pump, daemon=True)
    child.pump.start()
    return child


def stop_child(c: Child, timeout_s: float = 5.0) -> int:
    """SIGTERM, then SIGKILL after timeout_s; the exit status."""
    if c.popen.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            c.popen.send_signal(signal.SIGTERM)
        stop_process(c.popen, timeout_s)  # then SIGTERM again and SIGKILL, if it did not end
    c.exit_code = c.popen.returncode
    if c.pump is not None:
        c.pump.join(2.0)
    return int(c.exit_code)


def wait_listening(endpoint: str, child: Child, timeout_s: float = 15.0) -> None:
    """Block until a router says it listens (its one line on stderr, once its session is open), else
    ConfigError with its last output. (A probe connection would cost the router a failed TLS handshake.)"""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if any(ROUTER_READY in line for line in list(child.lines)):
            return
        if child.popen.poll() is not None:
            break
        time.sleep(0.05)
    tail = " | ".join(child.lines[-3:])
    raise ConfigError(f"fleet: the router on {endpoint} did not come up{': ' + tail if tail else ''}")


@contextlib.contextmanager
def _children() -> Iterator[list[Child]]:
    kids: list[Child] = []
    try:
        yield kids
    finally:
        for c in reversed(kids):
            stop_child(c, 3.0)


def run_host(fleet: Fleet, procs: list[Proc], host: str, out_dir: Path, echo: Callable[[str], None] | None,
             stop: Any, deadline_s: float, prefix: list[str] | None = None) -> list[Child]:
    """Start `host`'s processes in order and supervise them until its controllers have ended (then the plants,
    the recorder and the router), or `stop` is set; returns the children with their exit codes."""
    mine = [x for x in procs if x.host == host]
    log_dir = out_dir / "logs"
    with _children() as kids:
        for x in mine:
            c = start(x, log_dir, echo, prefix)
            kids.append(c)
            if x.role == "router":
                wait_listening(x.args[2], c)
        ctrls = [c for c in kids if c.proc.role == "controller"]
        workers = [c for c in kids if c.proc.role in ("plant", "recorder")]
        end = time.monotonic() + deadline_s
        # until this host's controllers ended, else its plants and recorder; a host with only a router serves
        # the others until the deadline (the longest run, its start-up and a margin) or Ctrl-C
        while not stop.flag and time.monotonic() < end:
            if ctrls and all(c.popen.poll() is not None for c in ctrls):
                break
            if not ctrls and workers and all(c.popen.poll() is not None for c in workers):
                break
            time.sleep(0.1)
        # the controllers stop their plants; give the plants and the recorder time to end on their own
        grace = time.monotonic() + END_GRACE_S
        for role in ("controller", "plant", "recorder"):
            for c in (k for k in kids if k.proc.role == role):
                left = max(0.0, grace - time.monotonic()) if not stop.flag else 0.0
                with contextlib.suppress(subprocess.TimeoutExpired):
                    c.popen.wait(left)
                stop_child(c)
        for c in kids:
            if c.exit_code is None:
                stop_child(c)
        return list(kids)


def free_port() -> int:
    """A free TCP port on loopback (for the router of a fleet on this host)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOCAL_ADDRESS, 0))
        return int(s.getsockname()[1])


def with_local_port(fleet: Fleet) -> Fleet:
    """The local fleet with its router on a free port when the file gives none."""
    if fleet.hosts[0].router_port:
        return fleet
    h = fleet.hosts[0]
    fleet.hosts = [Host(h.name, h.address, free_port()), *fleet.hosts[1:]]
    return fleet


def run_tag() -> str:
    """A fresh tag for one run of a multi-host fleet (`--run TAG`, the same on every host)."""
    return os.urandom(8).hex()


def shared_run_ids(fleet: Fleet, tag: str) -> dict[str, int]:
    """Run ids every host of a multi-host fleet derives alike: from the fleet file's bytes, the run's tag and the
    robot's name (odd, below 2**63). A new tag per run: a plant left from the last run is refused by its id."""
    import hashlib

    data = fleet.path.read_bytes()
    out: dict[str, int] = {}
    for r in fleet.robots:
        h = hashlib.sha256(data + b"\0" + tag.encode() + b"\0" + r.name.encode()).digest()
        out[r.name] = (int.from_bytes(h[:8], "little") & (2**63 - 1)) | 1
    return out


def deadline_s(fleet: Fleet, duration: float | None) -> float:
    """How long a host waits for its controllers: the longest run, its start-up and a margin."""
    longest = 0.0
    for r in fleet.robots:
        run = _run_section(r)
        d = duration if duration is not None else fleet.duration if fleet.duration is not None else run["duration"]
        longest = max(longest, float(d) + _startup_s(r))
    return longest + END_GRACE_S


def check_outputs(fleet: Fleet, procs: list[Proc], host: str, out_dir: Path, force: bool) -> None:
    """Refuse to start over logs already there (no data already logged is lost), unless force."""
    mine = [x for x in procs if x.host == host]
    paths = [out_dir / f"{x.robot}.mcap" for x in mine if x.role == "controller"]
    if any(x.role == "recorder" for x in mine):
        paths += [out_dir / "recorder" / f"{r.name}.mcap" for r in fleet.robots]
    there = [str(p) for p in paths if p.exists()]
    if there and not force:
        raise ConfigError(f"fleet: {len(there)} log(s) already in {out_dir} ({', '.join(there[:3])}"
                          f"{', …' if len(there) > 3 else ''}): choose another --out-dir or use --force")
    out_dir.mkdir(parents=True, exist_ok=True)


def summarize(fleet: Fleet, kids: list[Child], out_dir: Path) -> dict[str, Any]:
    """Per robot: its nodes' exit codes, the audit of its log and of the recorder's copy; written to
    OUT/fleet.json. ok: every node ended well and every log held."""
    from telemetry.audit import AuditError, audit
    from telemetry.mcap_read import LogError

    def aud(path: Path) -> dict[str, Any] | None:
        if not path.exists():
            return None
        try:
            r = audit(path)
        except (LogError, AuditError) as exc:
            return {"verdict": "unreadable", "exit_code": 2, "error": str(exc)}
        ratio = max((x for x in r["envelope"]["max_ratio_s"] if x is not None), default=None)
        return {"verdict": r["verdict"], "exit_code": r["exit_code"], "ticks": r["ticks"],
                "tick_gaps": r.get("tick_gaps"), "max_ratio": ratio,
                "control_violations": r["envelope"]["control_violations"],
                "loop_violations": r["envelope"]["loop_violations"],
                "dropped_rows": r["telemetry"]["dropped_rows"],
                "state_age_p99_us": r["loop"]["state_age_us"]["p99"], "overruns": r["loop"]["overruns"],
                "faults": [f.get("kind", "") + (": " + f.get("detail", "") if f.get("detail") else "")
                           for f in r["faults"]][:5],
                "problems": [str(x) for x in r.get("problems", [])][:5],
                "verdict_detail": r.get("verdict_detail", "")}

    codes = {(c.proc.role, c.proc.robot): c.exit_code for c in kids}
    robots: dict[str, Any] = {}
    ok = True
    for r in fleet.robots:
        ctrl, plant = codes.get(("controller", r.name)), codes.get(("plant", r.name))
        if ctrl is None and plant is None:
            continue  # another host's robot
        log = aud(out_dir / f"{r.name}.mcap") if ctrl is not None else None
        rec = aud(out_dir / "recorder" / f"{r.name}.mcap") if ("recorder", "") in codes else None
        complete = None
        if ("recorder", "") in codes:  # recorded here: a copy missing or unreadable is not complete
            complete = rec is not None and "ticks" in rec and (log is None or rec["ticks"] == log.get("ticks"))
        robots[r.name] = {"controller_exit": ctrl, "plant_exit": plant, "log": log, "recorder": rec,
                          "recorder_complete": complete}
        ok = ok and ctrl in (0, None) and plant in (0, None) and (log is None or log["exit_code"] == 0) \
            and complete is not False
    others = {c.proc.label: c.exit_code for c in kids if c.proc.role in ("router", "recorder")}
    ok = ok and all(v == 0 for v in others.values())
    res = {"fleet": str(fleet.path), "out_dir": str(out_dir), "ok": ok, "robots": robots, "services": others,
           "pids": {c.proc.label: c.popen.pid for c in kids}}
    (out_dir / "fleet.json").write_text(json.dumps(res, indent=2, default=str) + "\n")
    return res


def format_summary(res: dict[str, Any]) -> str:
    """The fleet's end: one line per robot (exit codes, verdict, ticks, the recorder's copy, max |s|/ω, age)."""
    robots = res["robots"]
    w = max([5, *(len(k) for k in robots)])
    lines = [f"rt-ctrl fleet: {len(robots)} robot(s), logs in {res['out_dir']}",
             f"  {'robot':<{w}}  ctrl plant  verdict     ticks  recorder  max|s|/ω  age p99 µs  faults, problems"]
    for name, r in robots.items():
        log, rec = r["log"] or {}, r["recorder"] or {}
        ratio, age = log.get("max_ratio"), log.get("state_age_p99_us")
        recs = "-" if not rec else ("complete" if r["recorder_complete"] else f"{rec.get('ticks', '?')} ticks")
        faults = "; ".join((log.get("faults") or []) + (log.get("problems") or [])) or "-"
        lines.append(f"  {name:<{w}}  {_code(r['controller_exit']):>4} {_code(r['plant_exit']):>5}  "
                     f"{log.get('verdict', '-'):<10}  {log.get('ticks', '-'):>5}  {recs:<8}  "
                     f"{f'{ratio:.3f}' if ratio is not None else '-':>8}  "
                     f"{f'{age:.0f}' if age is not None else '-':>10}  {faults}")
    for label, code in res["services"].items():
        lines.append(f"  {label}: exit {_code(code)}")
    lines.append("rt-ctrl fleet: " + ("every robot held, every node ended well" if res["ok"] else
                                      "NOT all well (see the lines above, OUT/logs/ and OUT/fleet.json)"))
    return "\n".join(lines)


def _code(c: int | None) -> str:
    return "-" if c is None else str(c)
