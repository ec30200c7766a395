"""Run a fleet file on network namespaces of this machine, one namespace per host, with optional faults.

    python tools/fleet_net.py FLEET.toml [--duration S] [--out-dir DIR] [--json] [--set KEY=VALUE ...]
        [--record | --no-record] [--kill-router HOST --at S --for S] [--kill-controller ROBOT --at S]
    python tools/fleet_net.py --arms N --preset NAME ...   # N robots generated on one host (the scale runs)
    python tools/fleet_net.py --plot PNG RUN.json ...       # the scale figure from --json reports

The file's hosts become namespaces (tools/_hostnet.hosts: host i of the file is 10.231.0.(i+1); a file whose
addresses differ is refused in one line). The tool writes a copy of the fleet file into its private temp dir
with `fleet.certs` pointing at that dir (the file's own `certs` is relative to the file, and the tool must
neither write next to it nor reuse old keys), robot `config` paths made absolute and `--set` keys appended to
every robot's `set`; then `rt-ctrl certs DIR --fleet COPY` makes the certificates, and every host runs
`rt-ctrl fleet COPY --host NAME --quiet --out-dir OUT/NAME` inside its namespace, all at once. Every host
derives the same run ids from the copy's bytes, as hosts of a real fleet do from one file.

Faults (`--at` is seconds of the victim host's controllers' own time: after the latest t = 0 of their logs):
`--kill-router HOST` SIGKILLs the host's router and, `--for` s later, starts it again with the exact command of
the fleet's plan (rt_ctrl.fleet.plan); `--kill-controller ROBOT` SIGKILLs that robot's controller.

The report, per robot: controller and plant exit, the audit of its log (ticks, tick gaps, envelope, control and
loop violations, state age p50/p99 in µs and periods, dropped rows), the recorder's copy complete or not, the
plant's watchdog trips and how long it went without a command before the safe torque (its log's "no command
for X ms" line), the StateLoss and fault records of the controller's log, and per-arm bytes on the wire (each
host's veth rx+tx, read inside its namespace while every controller ran, divided by the arms on that host).
"""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import _hostnet
from _hostnet import DEFAULT_SUBNET, NetnsUnavailableError

from rt_ctrl import fleet as fl
from rt_ctrl.config import ConfigError, dumps_toml, tomllib

REPO = Path(__file__).resolve().parents[1]
ROUTER_PORT = 7450
TRIP = re.compile(r"plant: no command for ([0-9.]+) ms \(limit ([0-9.]+) ms\) at t = ([0-9.]+) s")
BACK = re.compile(r"plant: commands are back at t = ([0-9.]+) s")
PLANT_END = re.compile(r"plant: (.*?); (\d+) periods, (\d+) commands, (\d+) late, .*?(\d+) watchdog trips")
STARTED = "rt setup:"  # a controller's real-time loop is about to start (rt_link/rt.py)
ENDED = "rt-ctrl ctrl:"  # its summary line


def say(msg: str) -> None:
    print(f"fleet_net: {msg}", file=sys.stderr, flush=True)


# --- the fleet file's copy ---------------------------------------------------------------------------

def fleet_copy(data: dict[str, Any], base: Path, work: Path, sets: list[str], record: bool | None) -> Path:
    """Write the fleet file's copy into work: certs at work/certs, configs absolute, sets appended."""
    data = json.loads(json.dumps(data))
    top = data.setdefault("fleet", {})
    top["certs"] = str(work / "certs")
    if record is not None:
        top["record"] = record
    for r in data.get("robot", []):
        if "config" in r:
            r["config"] = str((base / r["config"]).resolve())
        r["set"] = [*r.get("set", []), *sets]
    path = work / "fleet.toml"
    path.write_text(dumps_toml(data), encoding="utf-8")
    return path


def generated(n: int, preset: str, duration: float) -> dict[str, Any]:
    """N robots arm1..armN of one preset, every node on one host with one router (the scale runs)."""
    return {"fleet": {"duration": duration, "record": False},
            "host": [{"name": "h1", "address": _addresses(["h1"])["h1"], "router_port": ROUTER_PORT}],
            "robot": [{"name": f"arm{i}", "preset": preset} for i in range(1, n + 1)]}


def _addresses(names: list[str], subnet: str = DEFAULT_SUBNET) -> dict[str, str]:
    hosts_ = list(ipaddress.ip_network(subnet).hosts())
    return {n: str(hosts_[i]) for i, n in enumerate(names)}


def check_addresses(fleet: fl.Fleet) -> str:
    """"" when host i of the file has tools/_hostnet's address i, else the one line saying which does not."""
    want = _addresses([h.name for h in fleet.hosts])
    bad = [f"{h.name} = {h.address} (here {want[h.name]})" for h in fleet.hosts if h.address != want[h.name]]
    if fleet.local:
        return "the fleet names no hosts: run it with `rt-ctrl fleet FILE` (nothing to put in namespaces)"
    if bad:
        return (f"the hosts' addresses must be {DEFAULT_SUBNET}'s in file order: " + ", ".join(bad))
    return ""


# --- watching the run ---------------------------------------------------------------------------------

@dataclass
class Watch:
    """Per controller: when its loop started and ended (wall s, from its log); the veth byte counters."""

    logs: dict[str, Path]
    mcaps: dict[str, Path]
    started: dict[str, float] = field(default_factory=dict)
    wall0: dict[str, float] = field(default_factory=dict)  # time.time() at the log's t = 0
    ended: dict[str, float] = field(default_factory=dict)
    samples: list[tuple[float, dict[str, tuple[int, int]]]] = field(default_factory=list)

    def poll(self, now: float) -> None:
        for robot, p in self.logs.items():
            if robot in self.ended or not p.exists():
                continue
            text = p.read_text(errors="replace")
            if robot not in self.started and STARTED in text:
                self.started[robot] = now
            if ENDED in text or "error:" in text:
                self.ended[robot] = now
        for robot, p in self.mcaps.items():
            if robot not in self.wall0 and (ns := wall_start_ns(p)) is not None:
                self.wall0[robot] = ns / 1e9


def wall_start_ns(path: Path) -> int | None:
    """The `clock` metadata of a log being written (wall time of its t = 0), once it is in the file."""
    with contextlib.suppress(OSError):
        data = path.read_bytes()
        k = data.find(b"wall_start_ns")
        if k >= 0:
            m = re.match(rb"\d+", data[k + len(b"wall_start_ns") + 4:])
            if m:
                return int(m.group())
    return None


def veth_bytes(net: _hostnet.Hosts, host: str) -> tuple[int, int]:
    """The host's veth rx and tx bytes, read inside its namespace."""
    base = f"/sys/class/net/{net.interface(host)}/statistics"
    r = net.run(host, ["cat", f"{base}/rx_bytes", f"{base}/tx_bytes"], capture_output=True, text=True, timeout=10)
    rx, tx = (int(x) for x in r.stdout.split())
    return rx, tx


def lo_bytes(net: _hostnet.Hosts, host: str) -> tuple[int, int]:
    """The host's loopback rx and tx bytes (inside its namespace: every node of a one-host fleet)."""
    r = net.run(host, ["cat", "/sys/class/net/lo/statistics/rx_bytes", "/sys/class/net/lo/statistics/tx_bytes"],
                capture_output=True, text=True, timeout=10)
    rx, tx = (int(x) for x in r.stdout.split())
    return rx, tx


def find_pid(net: _hostnet.Hosts, host: str, *words: str) -> int | None:
    """The process inside the host's namespace whose command line holds every word (the oldest)."""
    for pid in sorted(_hostnet.netns_pids(net.netns(host))):
        with contextlib.suppress(OSError):
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
            if "rt_ctrl.cli" in argv and all(w in argv for w in words):
                return pid
    return None


# --- the report -------------------------------------------------------------------------------------

def plant_log(path: Path) -> dict[str, Any]:
    """What a plant's log says: its watchdog trips (no-command ms before the safe torque), recoveries, its end."""
    out: dict[str, Any] = {"log": str(path), "trips": [], "back_t": [], "end": None}
    if not path.exists():
        return out
    for line in path.read_text(errors="replace").splitlines():
        if m := TRIP.search(line):
            out["trips"].append({"no_command_ms": float(m.group(1)), "limit_ms": float(m.group(2)),
                                 "t": float(m.group(3))})
        elif m := BACK.search(line):
            out["back_t"].append(float(m.group(1)))
        elif m := PLANT_END.search(line):
            out["end"] = m.group(1)
            out.update(periods=int(m.group(2)), commands=int(m.group(3)), late=int(m.group(4)),
                       watchdog_trips=int(m.group(5)))
    return out


def log_report(path: Path, cut_ns: int | None, window_s: float = 2.0) -> dict[str, Any] | None:
    """The audit of one log, its StateLoss and fault records, the cut in its own time, its tick gaps (t, ticks
    missing) and the ticks missing within window_s after the cut (a state loss's own ticks are absent too)."""
    import numpy as np

    from telemetry import events
    from telemetry.audit import AuditError, audit
    from telemetry.mcap_read import LogError, read_log

    if not path.exists():
        return None
    try:
        a = audit(path)
        log = read_log(path)
    except (LogError, AuditError) as exc:
        return {"error": str(exc)}
    rate = float(a["run"].get("rate_hz") or 0.0)
    age = a["loop"]["state_age_us"]
    env = a["envelope"]
    losses = [{"t": e.t, "start": e.start, "gap_ms": e.gap_ms, "lost_ticks": e.lost_ticks}
              for e in log.events if isinstance(e, events.StateLoss)]
    faults = [{"t": e.t, "kind": e.kind, "detail": e.detail} for e in log.events
              if isinstance(e, events.Fault)]
    wall0 = log.wall_start_ns
    cut_t = (cut_ns - wall0) / 1e9 if cut_ns is not None and wall0 is not None else None
    ratio = max((x for x in env["max_ratio"] if x is not None), default=None)
    tick, t = log.rows["tick"], log.rows["t"]
    jumps = np.nonzero(np.diff(tick) > 1)[0]
    gaps = [(round(float(t[k]), 3), int(tick[k + 1] - tick[k] - 1)) for k in jumps]
    near = sum(n for g, n in gaps if cut_t is not None and cut_t - 0.01 <= g <= cut_t + window_s)
    return {"gaps": gaps[:50], "missing_after_cut": near if cut_t is not None else None,
            "t_last": float(t[-1]) if len(t) else None,
            "verdict": a["verdict"], "ticks": a["ticks"], "tick_gaps": a.get("tick_gaps"),
            "held": env["held"], "max_ratio": ratio, "control_violations": env["control_violations"],
            "loop_violations": env["loop_violations"], "dropped_rows": a["telemetry"]["dropped_rows"],
            "state_age_p50_us": age["p50"], "state_age_p99_us": age["p99"],
            "state_age_p99_periods": age["p99"] * rate / 1e6 if age["p99"] is not None and rate else None,
            "state_age_p50_periods": age["p50"] * rate / 1e6 if age["p50"] is not None and rate else None,
            "rate_hz": rate, "overruns": a["loop"]["overruns"], "state_losses": losses, "faults": faults,
            "cut_t": cut_t, "problems": [str(x) for x in a.get("problems", [])][:4],
            "violations": [{"t": v["t_start"], "joint": v["joint"], "cause": v["cause"], "max_ratio": v["max_ratio"]}
                           for v in env["violations"]][:50]}


def report(fleet: fl.Fleet, out: Path, cut_ns: int | None, victims: set[str], bw: dict[str, Any],
           host_exit: dict[str, int], window_s: float = 2.0) -> dict[str, Any]:
    """Per robot: exits, its log's audit, the recorder's copy, its plant's watchdog; per host: bytes; ok."""
    summaries: dict[str, Any] = {}
    for h in fleet.hosts:
        with contextlib.suppress(OSError, ValueError):
            summaries[h.name] = json.loads((out / h.name / "fleet.json").read_text())["robots"]
    robots: dict[str, Any] = {}
    for r in fleet.robots:
        log = log_report(out / r.host / f"{r.name}.mcap", cut_ns, window_s)
        rec_path = out / fleet.record_host / "recorder" / f"{r.name}.mcap"
        rec = log_report(rec_path, None) if fleet.record else None
        complete = None
        if log and rec and "ticks" in log and "ticks" in rec:
            complete = rec["ticks"] == log["ticks"]
        robots[r.name] = {
            "host": r.host, "plant_host": r.plant_host, "victim": r.name in victims,
            "controller_exit": summaries.get(r.host, {}).get(r.name, {}).get("controller_exit"),
            "plant_exit": summaries.get(r.plant_host, {}).get(r.name, {}).get("plant_exit"),
            "log": log, "recorder": rec, "recorder_complete": complete,
            "plant": plant_log(out / r.plant_host / "logs" / f"{r.name}-plant.log")}
    said = {h: _last_line(out / h / "fleet.out") for h, c in host_exit.items() if c == 2}
    return {"fleet": str(fleet.path), "out_dir": str(out), "hosts": host_exit, "host_errors": said,
            "robots": robots, "bandwidth": bw}


def _last_line(path: Path) -> str:
    with contextlib.suppress(OSError):
        lines = [x for x in path.read_text(errors="replace").splitlines() if x.strip()]
        return lines[-1] if lines else ""
    return ""


def _f(x: Any, fmt: str = ".0f") -> str:
    return "-" if x is None else format(x, fmt)


def format_report(res: dict[str, Any]) -> str:
    rows = [f"fleet_net: {len(res['robots'])} robot(s), out {res['out_dir']}; host exits "
            + ", ".join(f"{h} {c}" for h, c in res["hosts"].items()),
            f"  {'robot':<6} {'c/p exit':>8} {'ticks':>6} {'gaps':>5} held {'ctl/loop':>8} "
            f"{'age p50/p99 µs':>15} {'p99 per':>7} drop {'rec':>4} trips {'no-cmd ms':>9} {'late':>5}  "
            "state losses / faults"]
    for name, r in res["robots"].items():
        lg, pl = r["log"] or {}, r["plant"]
        losses = lg.get("state_losses") or []
        lost = ", ".join(f"{'start' if x['start'] else 'end'} t={x['t']:.2f} gap={x['gap_ms']:.0f}ms"
                         for x in losses)
        faults = ", ".join(f"{x['kind']} t={x['t']:.2f}" for x in lg.get("faults") or [])
        trips = pl["trips"]
        nocmd = ",".join(f"{t['no_command_ms']:.0f}" for t in trips) or "-"
        late = f"{pl['late'] / pl['commands']:.0%}" if pl.get("commands") else "-"
        miss = lg.get("missing_after_cut")
        if miss is not None and not r["victim"]:
            lost = f"{miss} ticks missing after the cut" + (f"; {lost}" if lost else "")
        rows.append(
            f"  {name:<6} {_f(r['controller_exit'], 'd') + '/' + _f(r['plant_exit'], 'd'):>8} "
            f"{_f(lg.get('ticks'), 'd'):>6} {_f(lg.get('tick_gaps'), 'd'):>5} "
            f"{'yes' if lg.get('held') else 'NO' if lg else '-':<4} "
            f"{_f(lg.get('control_violations'), 'd') + '/' + _f(lg.get('loop_violations'), 'd'):>8} "
            f"{_f(lg.get('state_age_p50_us')) + '/' + _f(lg.get('state_age_p99_us')):>15} "
            f"{_f(lg.get('state_age_p99_periods'), '.2f'):>7} {_f(lg.get('dropped_rows'), 'd'):>4} "
            f"{'-' if r['recorder_complete'] is None else 'yes' if r['recorder_complete'] else 'NO':>4} "
            f"{len(trips):>5} {nocmd:>9} {late:>5}  "
            f"{'; '.join(x for x in (lost, faults) if x) or '-'}")
    for h, line in res.get("host_errors", {}).items():
        rows.append(f"  host {h}: {line}")
    for h, b in res["bandwidth"].get("hosts", {}).items():
        rows.append(f"  wire {h}: {b['what']} rx {b['rx_kBps']:.1f} kB/s, tx {b['tx_kBps']:.1f} kB/s over "
                    f"{b['window_s']:.1f} s; {b['arms']} arm(s): {_f(b['per_arm_kBps'], '.1f')} kB/s per arm")
    return "\n".join(rows)


def bandwidth(fleet: fl.Fleet, w: Watch, duration: float | None) -> dict[str, Any]:
    """Per host: veth (or, one host, loopback) bytes per second while every controller ran, and per arm."""
    t0 = max(w.started.values(), default=None)
    t1 = min(w.ended.values(), default=None)
    if t0 is not None and t1 is not None and duration:
        t1 = min(t1, t0 + duration)  # its summary line comes after the log is closed
    s = w.samples
    if t0 is not None and t1 is not None and t1 - t0 > 3.0:
        inside = [x for x in s if t0 + 1.0 <= x[0] <= t1 - 1.0]
        s = inside if len(inside) >= 2 else s
    if len(s) < 2:
        return {"hosts": {}}
    (ta, a), (tb, b) = s[0], s[-1]
    out: dict[str, Any] = {}
    for h in fleet.hosts:
        arms = len({r.name for r in fleet.robots if h.name in (r.host, r.plant_host)})
        rx, tx = (b[h.name][i] - a[h.name][i] for i in (0, 1))
        dt = tb - ta
        # one host: every message crosses loopback twice (node -> router -> node) and lo's rx is its tx, so one
        # arm's bytes on a wire between two hosts are rx / 2; on a veth they are rx + tx (both directions)
        wire = rx / 2 if len(fleet.hosts) == 1 else rx + tx
        out[h.name] = {"what": "loopback" if len(fleet.hosts) == 1 else "veth", "rx_kBps": rx / dt / 1e3,
                       "tx_kBps": tx / dt / 1e3, "window_s": dt, "arms": arms,
                       "per_arm_kBps": wire / dt / 1e3 / arms if arms else None}
    return {"hosts": out}


# --- the run ------------------------------------------------------------------------------------------

def run(data: dict[str, Any], base: Path, a: argparse.Namespace) -> dict[str, Any]:
    """Build the hosts, make the certificates, run every host's part (with the faults), report."""
    work = Path(tempfile.mkdtemp(prefix="fleet_net-"))
    try:
        copy = fleet_copy(data, base, work, list(a.set or []), a.record)
        fleet = fl.load_fleet(copy)
        if err := check_addresses(fleet):
            raise ConfigError(err)
        for name in (a.kill_router,):
            if name is not None and not any(h.name == name and h.router_port for h in fleet.hosts):
                raise ConfigError(f"--kill-router {name}: not a host with a router")
        if a.kill_controller is not None and a.kill_controller not in {r.name for r in fleet.robots}:
            raise ConfigError(f"--kill-controller {a.kill_controller}: not a robot of the fleet")
        out = Path(a.out_dir or work / "out").resolve()
        say(f"certificates: rt-ctrl certs {work / 'certs'} --fleet {copy}")
        r = subprocess.run([sys.executable, "-m", "rt_ctrl.cli", "certs", str(work / "certs"), "--fleet", str(copy)],
                           capture_output=True, text=True, timeout=120)
        if r.returncode != 0:
            raise ConfigError(f"rt-ctrl certs failed: {(r.stderr or r.stdout).strip()}")
        names = [h.name for h in fleet.hosts]
        say(f"hosts {', '.join(f'{n} {h.address}' for n, h in zip(names, fleet.hosts))}: making the namespaces")
        with _hostnet.hosts(names) as net:
            return _run_hosts(net, fleet, copy, out, a)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _run_hosts(net: _hostnet.Hosts, fleet: fl.Fleet, copy: Path, out: Path, a: argparse.Namespace) -> dict[str, Any]:
    one = len(fleet.hosts) == 1
    counters = lo_bytes if one else veth_bytes
    dur = a.duration
    kids: dict[str, subprocess.Popen] = {}
    tag = fl.run_tag()  # one run: the same tag on every host (the run ids come from it)
    for h in fleet.hosts:
        (out / h.name).mkdir(parents=True, exist_ok=True)
        argv = [sys.executable, "-m", "rt_ctrl.cli", "fleet", str(copy), "--host", h.name, "--run", tag, "--quiet",
                "--out-dir", str(out / h.name), "--force", *(["--duration", str(dur)] if dur else [])]
        with open(out / h.name / "fleet.out", "wb") as f:
            kids[h.name] = net.popen(h.name, argv, stdout=f, stderr=subprocess.STDOUT, cwd=REPO)
    say(f"started `rt-ctrl fleet {copy.name} --host NAME` on {len(kids)} host(s); logs under {out}")
    w = Watch({r.name: out / r.host / "logs" / f"{r.name}-controller.log" for r in fleet.robots},
              {r.name: out / r.host / f"{r.name}.mcap" for r in fleet.robots})
    victims: set[str] = set()
    cut_ns: int | None = None
    restarted: subprocess.Popen | None = None
    fault_host = a.kill_router or (next(r.host for r in fleet.robots if r.name == a.kill_controller)
                                   if a.kill_controller else None)
    fault_done = fault_host is None
    restart_at: float | None = None
    said_running = False
    while any(p.poll() is None for p in kids.values()):
        now = time.monotonic()
        w.poll(now)
        w.samples.append((now, {h.name: counters(net, h.name) for h in fleet.hosts}))
        if not said_running and len(w.started) == len(fleet.robots):
            said_running = True
            say(f"every controller's loop started ({len(w.started)})")
        mine = [r.name for r in fleet.robots if r.host == fault_host]
        if not fault_done and mine and all(x in w.wall0 for x in mine) \
                and time.time() - max(w.wall0[x] for x in mine) >= a.at:
            fault_done = True
            if a.kill_router:
                pid = find_pid(net, a.kill_router, "router")
                victims = {r.name for r in fleet.robots if fleet.router_for(r.host).name == a.kill_router
                           or fleet.router_for(r.plant_host).name == a.kill_router}
                if pid is None:
                    say(f"no router process found on {a.kill_router}")
                else:
                    cut_ns = time.time_ns()
                    os.kill(pid, signal.SIGKILL)
                    restart_at = now + a.for_s
                    say(f"killed the router of {a.kill_router} (pid {pid}); back in {a.for_s:g} s")
            else:
                robot = a.kill_controller
                pid = find_pid(net, fault_host, "ctrl", f'bus.robot="{robot}"')
                victims = {robot}
                if pid is None:
                    say(f"no controller process found for {robot}")
                else:
                    cut_ns = time.time_ns()
                    os.kill(pid, signal.SIGKILL)
                    say(f"killed the controller of {robot} (pid {pid}) on {fault_host}")
        if restart_at is not None and now >= restart_at:
            restart_at = None
            procs = fl.plan(fleet, fleet.certs or Path("certs"), fl.shared_run_ids(fleet, tag), out / a.kill_router,
                            dur)
            router = next(x for x in procs if x.role == "router" and x.host == a.kill_router)
            log = out / a.kill_router / "logs" / "router-restarted.log"
            with open(log, "wb") as f:
                restarted = net.popen(a.kill_router, router.argv(), stdout=f, stderr=subprocess.STDOUT, cwd=REPO)
            say(f"router of {a.kill_router} started again: {router.command()[:120]}…")
        if restarted is not None and kids[a.kill_router].poll() is not None:
            restarted.send_signal(signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                restarted.wait(5)
            restarted = None
        time.sleep(0.25)
    if restarted is not None:
        restarted.send_signal(signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            restarted.wait(5)
    codes = {h: int(p.returncode) for h, p in kids.items()}
    say(f"every host ended ({', '.join(f'{h} exit {c}' for h, c in codes.items())}); auditing the logs")
    return report(fleet, out, cut_ns, victims, bandwidth(fleet, w, dur or fleet.duration), codes,
                  a.for_s + 1.0 if a.kill_router else 1.0)


def plot_scale(runs: list[dict[str, Any]], png: Path) -> Path:
    """State age p99 (periods) and the plants' late-command fraction against the number of arms, one line per
    rate (from `--json` reports of one-host runs); the worst arm and the mean of the arms."""
    from telemetry.plots import require

    plt = require("the scale figure")
    by_rate: dict[float, list[tuple[int, float, float, float, float]]] = {}
    for res in runs:
        arms = list(res["robots"].values())
        logs = [a["log"] for a in arms if a["log"] and a["log"].get("state_age_p99_periods") is not None]
        late = [a["plant"]["late"] / a["plant"]["commands"] for a in arms if a["plant"].get("commands")]
        if not logs or not late:
            continue
        ages = [x["state_age_p99_periods"] for x in logs]
        by_rate.setdefault(logs[0]["rate_hz"], []).append(
            (len(arms), max(ages), sum(ages) / len(ages), max(late), sum(late) / len(late)))
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    for rate, pts in sorted(by_rate.items()):
        pts.sort()
        n = [p[0] for p in pts]
        line = ax1.plot(n, [p[1] for p in pts], "o-", label=f"{rate:g} Hz, worst arm")[0]
        ax1.plot(n, [p[2] for p in pts], "o--", color=line.get_color(), alpha=0.6, label=f"{rate:g} Hz, mean")
        ax2.plot(n, [100 * p[3] for p in pts], "o-", color=line.get_color(), label=f"{rate:g} Hz, worst arm")
        ax2.plot(n, [100 * p[4] for p in pts], "o--", color=line.get_color(), alpha=0.6, label=f"{rate:g} Hz, mean")
    ax1.axhline(2.0, color="k", lw=0.8, ls=":", label="target 2 periods")
    ax1.set(xlabel="arms on one host", ylabel="state age p99 (periods)", title="state age p99", yscale="log")
    ax2.set(xlabel="arms on one host", ylabel="late commands at the plant (%)", title="late commands")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("file", nargs="?", metavar="FLEET.toml", help="the fleet file (its hosts become namespaces)")
    ap.add_argument("--arms", type=int, help="instead of a file: N robots arm1..armN on one host (--preset)")
    ap.add_argument("--preset", default="fleet-250", help="the generated robots' preset (default fleet-250)")
    ap.add_argument("--duration", type=float, help="s, every robot's run (default the file's)")
    ap.add_argument("--out-dir", help="the logs: DIR/{host}/... (default a temp dir, removed at the end)")
    ap.add_argument("--json", action="store_true", help="print the report as JSON")
    ap.add_argument("--set", action="append", metavar="KEY=VALUE", help="appended to every robot's set (repeatable)")
    rec = ap.add_mutually_exclusive_group()
    rec.add_argument("--record", dest="record", action="store_true", default=None, help="fleet.record = true")
    rec.add_argument("--no-record", dest="record", action="store_false", help="fleet.record = false")
    ap.add_argument("--kill-router", metavar="HOST", help="SIGKILL this host's router at --at for --for s")
    ap.add_argument("--kill-controller", metavar="ROBOT", help="SIGKILL this robot's controller at --at")
    ap.add_argument("--at", type=float, default=5.0,
                    help="s of the victim host's controllers' time (after t = 0 of their logs; default 5)")
    ap.add_argument("--for", dest="for_s", type=float, default=1.0, help="s the router stays down (default 1)")
    ap.add_argument("--plot", nargs="+", metavar=("PNG", "RUN.json"),
                    help="draw the scale figure from --json reports instead of running (PNG, then the reports)")
    a = ap.parse_args(argv)
    if a.plot:
        runs = [json.loads(Path(x).read_text()) for x in a.plot[1:]]
        print(plot_scale(runs, Path(a.plot[0])))
        return 0
    if (a.file is None) == (a.arms is None):
        ap.error("give a fleet file or --arms N")
    if a.kill_router and a.kill_controller:
        ap.error("one fault per run: --kill-router or --kill-controller")
    try:
        if a.arms is not None:
            if not 1 <= a.arms <= fl.MAX_ROBOTS:
                raise ConfigError(f"--arms must be 1-{fl.MAX_ROBOTS}")
            data, base = generated(a.arms, a.preset, a.duration or 10.0), REPO
        else:
            path = Path(a.file)
            try:
                data = tomllib.loads(path.read_text(encoding="utf-8"))
            except (OSError, tomllib.TOMLDecodeError) as exc:
                raise ConfigError(f"{path}: {exc}") from None
            fl.load_fleet(path)  # the file itself must be a good fleet file
            base = path.parent
        res = run(data, base, a)
    except (ConfigError, NetnsUnavailableError, ValueError) as exc:
        print(f"fleet_net: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(res, indent=2, default=str) if a.json else format_report(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
