"""Benchmark of the controller-plant transports, side by side in one run.

1. Bus round trip, per transport: the controller's send_cmd -> the plant side receives it
   (wait_cmd) -> answers with send_state -> the controller receives the state answering that
   command (wait_state; state.cmd_seq = the command's seq). Timed at the controller with
   CLOCK_MONOTONIC, paced at --rate (1 kHz), after a warm-up. Transports:
   - inproc: the in-process link, the plant echo in a thread (GIL hand-offs included);
   - Zenoh: two processes on loopback, the controller listening on a free TCP port; and the same
     with the bus secured as `rt-ctrl run` does it (per-run certificates: TLS with mTLS and the
     access control, docs/security.md);
   - CAN virtual (python-can, one process, echo in a thread), classic frames and CAN FD;
   - CAN udp_multicast across two processes inside a private network namespace (root and
     iproute2 needed; skipped with the reason otherwise), classic and FD.
2. Zenoh state age at the controller during a real `rt-ctrl run --bus zenoh --duration D
   --out X.mcap` (its own port): p50/p99 of the log's state_age_ns column (read back with
   telemetry.mcap_read.read_log), with the log's lateness and compute columns and the run's own
   summary lines. Target: state age p99 <= 1 ms at 1 kHz.
3. Lock-step: `rt-ctrl sim --bus zenoh` against `rt-ctrl sim` (in-process) on the same config:
   np.array_equal per telemetry field (bit identity) and the wall-time ratio; `rt-ctrl sim --bus
   can` (virtual, classic frames): max |q_can - q_float64| (target <= 1e-4 rad); CAN FD (float64
   frames): bit identity.

    python tools/bench_bus.py [--quick] [--json] [--rtt N] [--duration S] [--sim-duration S]
    python tools/bench_bus.py --tls-vs-tcp [--json] [--rtt N]   # only Zenoh: plain TCP, TLS + mTLS,
                                                                 # TLS + mTLS + ACL, interleaved

The machine is shared: the load average and other real-time threads seen are printed with the figures.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import _bench as bench  # noqa: E402
from _hostnet import NetnsUnavailableError, free_port, private_netns  # noqa: E402

PRESET = "paper-case1"
N = 2
TARGET_AGE_P99_MS = 1.0
TARGET_CAN_DQ_RAD = 1e-4
UDP_GROUP = "239.74.163.2"


def pct_us(x_ns: np.ndarray) -> dict[str, float]:
    if x_ns.size == 0:
        return {"n": 0, "p50": float("nan"), "p99": float("nan"), "p99.9": float("nan"), "max": float("nan")}
    p = np.percentile(x_ns, [50, 99, 99.9]) / 1e3
    return {"n": int(x_ns.size), "p50": float(p[0]), "p99": float(p[1]), "p99.9": float(p[2]),
            "max": float(x_ns.max()) / 1e3}


def loadavg() -> str:
    with contextlib.suppress(OSError):
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    return "?"


def rt_cmd() -> list[str]:
    exe = shutil.which("rt-ctrl", path=str(Path(sys.executable).parent)) or shutil.which("rt-ctrl")
    return [exe] if exe else [sys.executable, "-m", "rt_ctrl.cli"]


# ------------------------------------------------------------------------------------------------
# the round trip: controller side and the plant's echo


def echo(pport: Any, stop: threading.Event | None = None, idle_s: float = 10.0) -> int:
    """The plant side: answer each command with a state (cmd_seq = its seq) until CTRL_STOPPING."""
    from rt_link.base import CTRL_STOPPING, CmdMsg, StateMsg

    cmd, st = CmdMsg(N), StateMsg(N)
    last = time.monotonic()
    answered = 0
    while stop is None or not stop.is_set():
        if not pport.wait_cmd(cmd, 0.2):
            if time.monotonic() - last > idle_s:
                break
            continue
        last = time.monotonic()
        if cmd.flags & CTRL_STOPPING:
            break
        st.seq += 1
        st.cmd_seq = cmd.seq
        st.t = cmd.t
        st.q[:] = cmd.tau
        pport.send_state(st)
        answered += 1
    return answered


class RoundTrip:
    """One command and the state answering it (state.cmd_seq = its seq), timed at the controller with
    CLOCK_MONOTONIC; one sequence of commands for every port it is used on."""

    def __init__(self) -> None:
        from rt_link.base import CmdMsg, StateMsg

        self.cmd, self.st = CmdMsg(N), StateMsg(N)
        self.seq = 0

    def __call__(self, port: Any, timeout_s: float) -> int:
        """ns from send_cmd to the answering state; -1 if none came within timeout_s."""
        cmd, st = self.cmd, self.st
        self.seq = seq = self.seq + 1
        cmd.seq, cmd.state_seq, cmd.t, cmd.flags = seq, seq, seq * 1e-3, 0
        cmd.tau[:] = (seq % 1000) * 0.01
        t0 = time.monotonic_ns()
        port.send_cmd(cmd)
        end = time.monotonic() + timeout_s
        while True:
            left = end - time.monotonic()
            if left <= 0 or not port.wait_state(st, left):
                return -1
            if st.cmd_seq == seq:
                return time.monotonic_ns() - t0

    def first(self, port: Any, what: str, timeout_s: float = 15.0) -> None:
        """Until the other side answers (subscriptions and routes take a moment); RuntimeError after timeout_s."""
        end = time.monotonic() + timeout_s
        while self(port, 0.1) < 0:
            if time.monotonic() > end:
                raise RuntimeError(f"no answer from the {what} within {timeout_s:g} s")

    def stop(self, ports: list[Any]) -> None:
        """CTRL_STOPPING to each port, three times 10 ms apart (the echoes end)."""
        from rt_link.base import CTRL_STOPPING

        self.cmd.flags = CTRL_STOPPING
        for _ in range(3):
            for port in ports:
                self.seq += 1
                self.cmd.seq = self.seq
                port.send_cmd(self.cmd)
            time.sleep(0.01)


def paced(rounds: int, rate: float) -> Iterator[int]:
    """range(rounds), one item per 1/rate s on absolute deadlines (rt_link.rt.RateClock, no spin: a late
    round skips the deadlines it missed, no burst)."""
    from rt_link.rt import RateClock

    clock = RateClock(rate, spin_ns=0)
    clock.start()
    for i in range(rounds):
        yield i
        clock.wait()
        clock.advance()


def serve_echo(pport: Any) -> int:
    """A child's echo: say it is ready, answer until CTRL_STOPPING (or 10 s idle), close the port; exit status 0."""
    print(json.dumps({"ready": True}), flush=True)
    with pport:
        echo(pport)
    return 0


def round_trips(cport: Any, count: int, rate: float, warm: int, first_timeout_s: float = 15.0) -> dict[str, Any]:
    """count timed round trips (after warm untimed ones), one per 1/rate s; lost = no answer in 100 ms."""
    one = RoundTrip()
    one.first(cport, "plant echo", first_timeout_s)
    lat = np.zeros(count, np.int64)
    lost = bad = 0
    j = 0
    for i in paced(warm + count, rate):
        r = one(cport, 0.1)
        if i >= warm:
            if r < 0:
                lost += 1
            else:
                lat[j] = r
                j += 1
    one.stop([cport])
    lat = lat[:j]
    if np.any(lat <= 0):
        bad = int(np.count_nonzero(lat <= 0))
    return {"rtt_us": pct_us(lat), "count": count, "lost": lost, "bad": bad, "rate_hz": rate,
            "counters": cport.counters.as_dict()}


def rtt_threaded(make_pair: Any, count: int, rate: float, warm: int) -> dict[str, Any]:
    cport, pport = make_pair()
    stop = threading.Event()
    th = threading.Thread(target=echo, args=(pport, stop), daemon=True)
    th.start()
    try:
        return round_trips(cport, count, rate, warm)
    finally:
        stop.set()
        th.join(2.0)
        cport.close()
        pport.close()


def rtt_inproc(count: int, rate: float, warm: int) -> dict[str, Any]:
    from rt_link.inproc import inproc_pair

    return rtt_threaded(lambda: inproc_pair(N), count, rate, warm)


def rtt_can_virtual(count: int, rate: float, warm: int, fd: bool) -> dict[str, Any]:
    from rt_link import can_bus as cb

    cfg = cb.CanConfig(interface="virtual", channel=f"bench-bus-{os.getpid()}-{int(fd)}", fd=fd)
    return rtt_threaded(lambda: (cb.open_controller(cfg, N), cb.open_plant(cfg, N)), count, rate, warm)


NO_ACL = {"access_control/enabled": "false"}


def rtt_zenoh(count: int, rate: float, warm: int, secure: bool = False, acl: bool = True) -> dict[str, Any]:
    """The Zenoh round trip across two processes; `secure`: per-run credentials, TLS with mTLS and (with
    `acl`, as `rt-ctrl run` has it) the access control."""
    from rt_link import zenoh_bus as zb
    from rt_link.zenoh_security import make_credentials

    ep = f"tcp/127.0.0.1:{free_port()}"  # used as tls/ when secure
    with contextlib.ExitStack() as stack:
        creds = ""
        files: dict[str, str] = {}
        if secure:
            creds = str(Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench-bus-creds-"))) / "c")
            files = make_credentials(Path(creds)).for_role("controller")
        cfg = zb.ZenohConfig(listen=[ep], **files, overrides={} if acl else dict(NO_ACL))
        r = _rtt_zenoh(cfg, json.dumps([ep, creds, acl]), count, rate, warm)
        r["authenticated"] = secure
        r["acl"] = secure and acl
        return r


def _rtt_zenoh(cfg: Any, spec: str, count: int, rate: float, warm: int) -> dict[str, Any]:
    from rt_link import zenoh_bus as zb

    cport = zb.open_controller(cfg, N)
    with echo_child(cport, "zenoh", "echo-zenoh", spec):
        cport.wait_matching(10.0)
        r = round_trips(cport, count, rate, warm)
    r["endpoint"] = cfg.link_endpoints("controller")[0][0]
    return r


def _reap(p: subprocess.Popen) -> None:
    try:
        p.wait(5)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()


@contextlib.contextmanager
def echo_child(cport: Any, what: str, *child: str) -> Iterator[None]:
    """The plant echo in a child process (this file with --child CHILD) while the block runs against cport;
    afterwards cport is closed and the child waited for (killed after 5 s)."""
    p = subprocess.Popen([sys.executable, __file__, "--child", *child], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        assert p.stdout is not None
        if not p.stdout.readline():
            raise RuntimeError(f"{what} echo died: {p.stderr.read() if p.stderr else ''}")
        yield
    finally:
        cport.close()
        _reap(p)


def child_echo_zenoh(spec: str) -> int:
    from rt_link import zenoh_bus as zb
    from rt_link.zenoh_security import load_credentials

    ep, creds, acl = json.loads(spec)
    files = load_credentials(Path(creds)).for_role("plant") if creds else {}
    return serve_echo(zb.open_plant(zb.ZenohConfig(listen=[ep], **files, overrides={} if acl else dict(NO_ACL)), N))


def _udp_cfg(fd: bool) -> Any:
    from rt_link import can_bus as cb

    return cb.CanConfig(interface="udp_multicast", channel=UDP_GROUP, fd=fd)


def child_echo_can_udp(fd: str) -> int:
    from rt_link import can_bus as cb

    return serve_echo(cb.open_plant(_udp_cfg(fd == "1"), N))


def child_rtt_can_udp(spec: str) -> int:
    """Inside the namespace: the controller here, the echo in another process."""
    from rt_link import can_bus as cb

    s = json.loads(spec)
    cport = cb.open_controller(_udp_cfg(s["fd"]), N)
    with echo_child(cport, "CAN", "echo-can-udp", "1" if s["fd"] else "0"):
        r = round_trips(cport, s["count"], s["rate"], s["warm"])
    print(json.dumps(bench._plain(r)), flush=True)
    return 0


@contextlib.contextmanager
def netns() -> Any:
    """A private network namespace with multicast on its loopback only (yields its name, or why not)."""
    try:
        with private_netns("rtctrl-bench") as name:
            yield name, ""
    except NetnsUnavailableError as exc:
        yield None, str(exc)


def rtt_can_udp(ns: str, count: int, rate: float, warm: int, fd: bool) -> dict[str, Any]:
    spec = json.dumps({"fd": fd, "count": count, "rate": rate, "warm": warm})
    p = subprocess.run(["ip", "netns", "exec", ns, sys.executable, __file__, "--child", "rtt-can-udp", spec],
                       capture_output=True, text=True, timeout=count / rate * 3 + 60)
    if p.returncode != 0 or not p.stdout.strip():
        raise RuntimeError(f"exit {p.returncode}: {p.stderr.strip()[-500:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def can_available() -> str:
    """'' if rt_link.can_bus imports, else why not."""
    try:
        from rt_link import can_bus  # noqa: F401
    except Exception as exc:  # noqa: BLE001 - any failure: skip with the reason
        return f"rt_link.can_bus unavailable: {exc}"
    return ""


def udp_available() -> str:
    try:
        import msgpack  # noqa: F401
    except ImportError:
        return "python-can's udp_multicast needs msgpack (pip install 'python-can[multicast]')"
    return ""


# ------------------------------------------------------------------------------------------------
# the real-time run and the lock-step runs, as commands


def run_cmd(args: list[str], timeout: float) -> dict[str, Any]:
    t0 = time.perf_counter()
    p = subprocess.run(args, capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - t0
    m = re.search(r" in ([0-9.]+) s wall", p.stdout)
    return {"cmd": " ".join(args), "exit": p.returncode, "wall_s": wall,
            "run_wall_s": float(m.group(1)) if m else float("nan"),
            "stdout": p.stdout.strip().splitlines(), "stderr": p.stderr.strip().splitlines()[-20:]}


LOOSE_WATCHDOGS = ["--set", "safety.state_timeout_ms=1000", "--set", "safety.command_timeout_ms=1000"]


def zenoh_run_once(tmp: Path, duration: float, extra: list[str], tag: str) -> dict[str, Any]:
    from telemetry.mcap_read import read_log

    out = tmp / f"run-zenoh-{tag}.mcap"
    ep = f"tcp/127.0.0.1:{free_port()}"
    args = rt_cmd() + ["run", "--preset", PRESET, "--bus", "zenoh", "--duration", f"{duration:g}", "--out", str(out),
                       "--quiet", "--set", f'bus.zenoh.listen=["{ep}"]', *extra]
    r = run_cmd(args, timeout=duration + 120)
    r["cmd"] = r["cmd"].replace(str(out), "X.mcap")
    r["fault"] = next((ln for ln in r["stderr"] if ln.startswith("rt-ctrl: fault")), "")
    r["expected_ticks"] = int(round(duration * 1000))
    m = re.search(r"(\d+) commands, (\d+) late", " ".join(r["stderr"]))
    if m:
        r["plant_commands"], r["plant_late_commands"] = int(m.group(1)), int(m.group(2))
    m = re.search(r"(\d+) ticks without a new state", " ".join(r["stdout"]))
    if m:
        r["ticks_without_new_state"] = int(m.group(1))
    if not out.exists():
        r["error"] = f"exit {r['exit']}, no log"
        return r
    try:
        log = read_log(out)
    except Exception as exc:  # noqa: BLE001 - report it
        r["error"] = f"exit {r['exit']}, log unreadable: {exc}"
        return r
    rows = log.rows
    if not len(rows):
        r["error"] = f"exit {r['exit']}, empty log"
        return r
    age = np.asarray(rows["state_age_ns"], np.int64)
    r.update({
        "ticks": int(len(rows)), "state_age_us": pct_us(age),
        "lateness_us": pct_us(np.asarray(rows["lateness_ns"], np.int64)),
        "compute_us": pct_us(np.asarray(rows["compute_ns"], np.int64)),
        "age_over_1ms": int(np.count_nonzero(age > 1_000_000)),
        "age_p1_us": float(np.percentile(age, 1)) / 1e3, "age_p10_us": float(np.percentile(age, 10)) / 1e3,
        "log_truncated": bool(log.truncated),
    })
    r["completed"] = r["exit"] in (0, 1) and r["ticks"] >= r["expected_ticks"] - 1
    return r


def zenoh_runs(tmp: Path, duration: float) -> list[dict[str, Any]]:
    """The run with the config's watchdogs; if it does not complete, once more with 1 s watchdogs."""
    runs = [zenoh_run_once(tmp, duration, [], "config")]
    runs[0]["watchdogs"] = "of the config (safety.state_timeout_ms, command_timeout_ms)"
    runs[0]["wd"] = "config"
    if not runs[0].get("completed"):
        r = zenoh_run_once(tmp, duration, LOOSE_WATCHDOGS, "loose")
        r["watchdogs"] = "1000 ms (a rerun: the first did not complete)"
        r["wd"] = "1 s"
        runs.append(r)
    return runs


def compare_rows(a: np.ndarray, b: np.ndarray) -> dict[str, Any]:
    """np.array_equal per field (NaN equal to NaN in float fields) and the max |difference| of those that differ."""
    out: dict[str, Any] = {"rows": [int(len(a)), int(len(b))], "fields": {}}
    same_len = len(a) == len(b)
    for f in a.dtype.names or ():
        x, y = a[f], b[f]
        if not same_len:
            out["fields"][f] = {"equal": False}
            continue
        fl = np.issubdtype(x.dtype, np.floating)
        eq = bool(np.array_equal(x, y, equal_nan=fl))
        d: dict[str, Any] = {"equal": eq}
        if not eq:
            with np.errstate(invalid="ignore"):
                d["max_abs_diff"] = float(np.nanmax(np.abs(x.astype(np.float64) - y.astype(np.float64))))
        out["fields"][f] = d
    out["identical"] = same_len and all(v["equal"] for v in out["fields"].values())
    return out


def lockstep(tmp: Path, duration: float, can_ok: bool) -> dict[str, Any]:
    from telemetry.mcap_read import read_log

    base = rt_cmd() + ["sim", "--preset", PRESET, "--duration", f"{duration:g}", "--quiet"]
    run_cmd(rt_cmd() + ["sim", "--preset", PRESET, "--duration", "0.05", "--no-log", "--quiet"], 120)  # warm caches
    variants: list[tuple[str, list[str]]] = [
        ("inproc", []),
        ("zenoh", ["--bus", "zenoh", "--set", f'bus.zenoh.listen=["tcp/127.0.0.1:{free_port()}"]']),
    ]
    if can_ok:
        ch = f"bench-sim-{os.getpid()}"
        variants += [("can", ["--bus", "can", "--set", f"bus.can.channel={ch}"]),
                     ("can-fd", ["--bus", "can", "--set", f"bus.can.channel={ch}-fd", "--set", "bus.can.fd=true"])]
    res: dict[str, Any] = {"duration_s": duration, "runs": {}}
    rows: dict[str, np.ndarray] = {}
    for name, extra in variants:
        out = tmp / f"sim-{name}.mcap"
        r = run_cmd(base + ["--out", str(out)] + extra, timeout=duration * 20 + 120)
        r["cmd"] = r["cmd"].replace(str(out), f"{name}.mcap")
        if r["exit"] in (0, 1) and out.exists():  # 1: a violation (the verdict), still a run
            rows[name] = read_log(out).rows
        res["runs"][name] = r
    if "inproc" not in rows:
        res["error"] = "the in-process sim failed"
        return res
    ref = rows["inproc"]
    for name in ("zenoh", "can-fd"):
        if name in rows:
            res["runs"][name]["compare"] = compare_rows(ref, rows[name])
    if "can" in rows:
        c = rows["can"]
        m = min(len(c), len(ref))
        res["runs"]["can"]["rows"] = [int(len(ref)), int(len(c))]
        res["runs"]["can"]["max_abs_dq_rad"] = float(np.max(np.abs(c["q"][:m] - ref["q"][:m]))) if m else float("nan")
    w0 = res["runs"]["inproc"]["wall_s"]
    for r in res["runs"].values():
        r["wall_ratio"] = bench.ratio(r["wall_s"], w0)
        r["run_wall_ratio"] = bench.ratio(r["run_wall_s"], res["runs"]["inproc"]["run_wall_s"])
    return res


LINKS = {"tcp": "tcp (plain)", "tls": "tls + mTLS", "tls+acl": "tls + mTLS + ACL (as rt-ctrl run)"}


def tls_vs_tcp(count: int, rate: float, warm: int) -> dict[str, Any]:
    """Zenoh over plain TCP, TLS + mTLS, and TLS + mTLS + ACL, side by side: three controller/plant pairs
    (the plants in their own processes) alive at once, one round trip on each in turn, the order rotated
    every round, so that the shared host's noise falls on all three alike."""
    from rt_link import zenoh_bus as zb
    from rt_link.zenoh_security import make_credentials

    links = list(LINKS)
    ports: dict[str, Any] = {}
    kids: list[subprocess.Popen] = []
    with tempfile.TemporaryDirectory(prefix="bench-bus-creds-") as tmpd:
        creds = Path(tmpd) / "c"
        files = make_credentials(creds).for_role("controller")
        try:
            for link in links:
                ep = f"tcp/127.0.0.1:{free_port()}"
                secure, acl = link != "tcp", link == "tls+acl"
                cfg = zb.ZenohConfig(listen=[ep], **(files if secure else {}), overrides={} if acl else dict(NO_ACL))
                ports[link] = zb.open_controller(cfg, N)
                spec = json.dumps([ep, str(creds) if secure else "", acl])
                kids.append(subprocess.Popen([sys.executable, __file__, "--child", "echo-zenoh", spec],
                                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
            for k in kids:
                assert k.stdout is not None
                if not k.stdout.readline():
                    raise RuntimeError(f"zenoh echo died: {k.stderr.read() if k.stderr else ''}")
            one = RoundTrip()
            for link in links:  # until each plant answers
                one.first(ports[link], f"{link} echo")
            lat = {link: np.zeros(count, np.int64) for link in links}
            got = dict.fromkeys(links, 0)
            lost = dict.fromkeys(links, 0)
            # one round trip per 1/rate s on the whole: each link at rate / 3
            for i in paced(warm + count, rate / len(links)):
                k = i % len(links)
                for link in links[k:] + links[:k]:
                    r = one(ports[link], 0.1)
                    if i >= warm:
                        if r < 0:
                            lost[link] += 1
                        else:
                            lat[link][got[link]] = r
                            got[link] += 1
            one.stop(list(ports.values()))
        finally:
            for port in ports.values():
                port.close()
            for kid in kids:
                _reap(kid)
    out: dict[str, Any] = {"method": "interleaved", "count": count, "rate_hz": rate, "warm": warm, "links": {}}
    for link in links:
        out["links"][link] = {"name": LINKS[link], "rtt_us": pct_us(lat[link][:got[link]]), "lost": lost[link]}
    base = out["links"]["tcp"]["rtt_us"]
    for link in ("tls", "tls+acl"):
        r = out["links"][link]["rtt_us"]
        out["links"][link]["minus_tcp_us"] = {q: r[q] - base[q] for q in ("p50", "p99")}
    return out


def report_tls(tv: dict[str, Any]) -> list[str]:
    L = [f"Zenoh round trip, 2 processes per link, µs: {tv['count']} round trips per link after {tv['warm']} "
         f"warm-up, {tv['rate_hz']:g} round trips per second in all, the three links in turn (order rotated)"]
    rows = []
    for r in tv["links"].values():
        s = r["rtt_us"]
        d = r.get("minus_tcp_us", {})
        rows.append([r["name"], s["p50"], s["p99"], s["p99.9"], s["max"], r["lost"],
                     f"{d['p50']:+.1f}" if d else "", f"{d['p99']:+.1f}" if d else ""])
    L.append(bench.table(["zenoh link", "p50", "p99", "p99.9", "max", "lost", "p50 - tcp", "p99 - tcp"], rows))
    return L


# ------------------------------------------------------------------------------------------------
# report


def report(doc: dict[str, Any]) -> str:
    m = doc["machine"]
    L = [f"bench_bus: transports side by side, n = {N}",
         f"machine: {m['cpu']} x{m['cpus']}, Python {m['python']}, kernel {m['kernel']}; {m['time']}",
         f"noise: load average {doc['loadavg_start']} at the start, {doc['loadavg_end']} at the end; other "
         f"real-time threads seen: {', '.join(doc['other_rt_threads']) or 'none'}"]
    hc = doc["host_check"]
    if "latency_us" in hc:
        c = hc["latency_us"]
        L.append(f"host check, cyclictest 2 s at 1 kHz on CPU 1 (FIFO 80): p50 {c['p50']:.0f}, p99 {c['p99']:.0f}, max "
                 f"{c['max']:.0f} µs, {hc['stalls']} wake-ups over 5 ms (a quiet host: p99 of tens of µs, none)")
    else:
        L.append(f"host check: skipped: {hc['skipped']}")
    L.append("")
    rt = doc["rtt"]
    L.append(f"Round trip send_cmd -> plant -> send_state -> controller, µs ({doc['rtt_count']} round trips at "
             f"{doc['rtt_rate']:g} Hz after {doc['rtt_warm']} warm-up)")
    rows, skipped = [], []
    base = next((r["rtt_us"]["p50"] for k, r in rt.items() if k.startswith("inproc") and "rtt_us" in r), float("nan"))
    for name, r in rt.items():
        if "rtt_us" in r:
            s = r["rtt_us"]
            rows.append([name, s["p50"], s["p99"], s["p99.9"], s["max"], r["lost"], bench.ratio(s["p50"], base)])
        else:
            skipped.append(f"  {name}: skipped: {r.get('skipped') or r.get('error')}")
    L.append(bench.table(["transport", "p50", "p99", "p99.9", "max", "lost", "p50 / inproc"], rows))
    L += skipped
    L.append("")
    if "tls_vs_tcp" in doc:
        L += report_tls(doc["tls_vs_tcp"])
        L.append("")
    for zr in doc["zenoh_run"]:
        L.append(f"Zenoh real-time run, watchdogs {zr['watchdogs']}: {zr['cmd']}")
        if not zr.get("completed"):
            L.append(f"  the run did not complete: exit {zr['exit']}, {zr.get('ticks', 0)} of {zr['expected_ticks']} "
                     f"ticks; {zr.get('fault') or ' | '.join(zr.get('stderr', [])[-3:])}")
        if "state_age_us" in zr:
            age = zr["state_age_us"]
            L.append(bench.table(["from the log, µs", "p50", "p99", "p99.9", "max"],
                                 [["state age at the controller", age["p50"], age["p99"], age["p99.9"], age["max"]],
                                  ["wake-up lateness"] + [zr["lateness_us"][k] for k in ("p50", "p99", "p99.9", "max")],
                                  ["compute"] + [zr["compute_us"][k] for k in ("p50", "p99", "p99.9", "max")]]))
            L.append(f"  state age p99 <= {TARGET_AGE_P99_MS:g} ms: {age['p99'] / 1e3:.3f} ms: "
                     f"{bench.verdict(age['p99'] / 1e3, TARGET_AGE_P99_MS)}; {zr['age_over_1ms']} of {zr['ticks']} "
                     f"ticks over 1 ms; age p1 {zr['age_p1_us']:.0f} µs, p10 {zr['age_p10_us']:.0f} µs (the floor: "
                     f"the phase the loop locked to at start, plus the one-way latency)")
            if "plant_late_commands" in zr:
                L.append(f"  plant: {zr['plant_late_commands']} of {zr['plant_commands']} commands arrived after its "
                         f"latch point (apply_phase); controller: {zr.get('ticks_without_new_state', '?')} ticks "
                         f"without a new state")
        else:
            L.append(f"  FAILED: {zr.get('error')}: {' | '.join(zr.get('stderr', [])[-5:])}")
        L.append("  the run's summary (stdout) and messages (stderr):")
        L += [f"    {ln}" for ln in zr.get("stdout", []) + zr.get("stderr", []) if not ln.startswith("  note:")]
        L.append("")
    ls = doc["lockstep"]
    L.append(f"Lock-step, {ls['duration_s']:g} s of plant time (rt-ctrl sim; wall = the whole command)")
    rows = []
    for name, r in ls["runs"].items():
        if "compare" in r:
            c = r["compare"]
            diff = [f for f, v in c["fields"].items() if not v["equal"]]
            check = "bit-identical" if c["identical"] else f"DIFFERS: {', '.join(diff)}"
        elif "max_abs_dq_rad" in r:
            d = r["max_abs_dq_rad"]
            check = f"max |q - q_float64| {d:.2e} rad ({bench.verdict(d, TARGET_CAN_DQ_RAD)} <= 1e-4)"
        else:
            check = "reference" if name == "inproc" else ""
        if r["exit"] not in (0, 1):
            check = f"FAILED (exit {r['exit']}): {' | '.join(r['stderr'][-3:])}"
        rows.append([name, r["wall_s"], r["run_wall_s"], r["wall_ratio"], r["run_wall_ratio"], check])
    L.append(bench.table(["bus", "wall s", "summary wall s", "wall / inproc", "summary / inproc", "check"], rows))
    L.append("  wall = the whole command; summary wall = the run's own figure (for --bus, it includes starting "
             "the plant)")
    for s in ls.get("skipped", []):
        L.append(f"  {s}")
    L.append("")
    L.append("Targets")
    for t in doc["targets"]:
        L.append(f"  {t['what']}: {t['value']} (limit {t['limit']}): {t['verdict']}")
    return "\n".join(L)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    bench.add_common_args(ap)
    ap.add_argument("--rtt", type=int, help="timed round trips per transport (default 10000; --quick 500)")
    ap.add_argument("--rate", type=float, default=1000.0, help="round trips per second")
    ap.add_argument("--duration", type=float, help="seconds of the Zenoh real-time run (default 20; --quick 2)")
    ap.add_argument("--sim-duration", type=float, help="seconds of plant time of the lock-step runs "
                                                        "(default 20; --quick 2)")
    ap.add_argument("--no-netns", action="store_true", help="skip CAN udp_multicast in a network namespace")
    ap.add_argument("--no-host-check", action="store_true", help="skip the 2 s cyclictest noise check at the start")
    ap.add_argument("--tls-vs-tcp", action="store_true", help="only the Zenoh round trip over plain TCP, TLS + mTLS "
                    "and TLS + mTLS + access control, side by side (interleaved)")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        kind, arg = a.child
        return {"echo-zenoh": child_echo_zenoh, "echo-can-udp": child_echo_can_udp,
                "rtt-can-udp": child_rtt_can_udp}[kind](arg)
    bench.setup(a)
    count = a.rtt or (500 if a.quick else 10000)
    warm = 100 if a.quick else 500
    if a.tls_vs_tcp:
        t0 = time.perf_counter()
        doc = {"bench": "bus-tls-vs-tcp", "machine": bench.machine(), "loadavg_start": loadavg(), "rtt_count": count,
               "rtt_rate": a.rate, "rtt_warm": warm, "tls_vs_tcp": tls_vs_tcp(count, a.rate, warm),
               "loadavg_end": loadavg()}
        doc["wall_s"] = time.perf_counter() - t0
        m = doc["machine"]
        head = [f"bench_bus --tls-vs-tcp: n = {N}",
                f"machine: {m['cpu']} x{m['cpus']}, Python {m['python']}, kernel {m['kernel']}; {m['time']}",
                f"load average {doc['loadavg_start']} at the start, {doc['loadavg_end']} at the end", ""]
        bench.emit(doc, a.json, "\n".join(head + report_tls(doc["tls_vs_tcp"])))
        return 0
    dur = a.duration or (2.0 if a.quick else 20.0)
    sdur = a.sim_duration or (2.0 if a.quick else 20.0)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_loop import RtWatch, run_cyclictest  # the sampler of other real-time threads; cyclictest

    t0 = time.perf_counter()
    doc: dict[str, Any] = {"bench": "bus", "machine": bench.machine(), "quick": a.quick, "loadavg_start": loadavg(),
                           "rtt_count": count, "rtt_rate": a.rate, "rtt_warm": warm}
    # a 2 s cyclictest first: how much the host itself delays a C loop right now (a noise flag)
    doc["host_check"] = (run_cyclictest(80, min(1, (os.cpu_count() or 1) - 1), 1000.0, 2000, 5)
                         if not a.no_host_check else {"skipped": "--no-host-check"})
    can_why = can_available()
    udp_why = can_why or udp_available()
    rtt: dict[str, Any] = {}

    def attempt(name: str, fn: Any, *args: Any) -> None:
        try:
            rtt[name] = fn(*args)
        except Exception as exc:  # noqa: BLE001 - a transport that fails is reported, the others go on
            rtt[name] = {"error": f"{type(exc).__name__}: {exc}"}

    with RtWatch() as watch, tempfile.TemporaryDirectory(prefix="bench-bus-") as tmpd:
        tmp = Path(tmpd)
        attempt("inproc (thread)", rtt_inproc, count, a.rate, warm)
        attempt("zenoh (2 processes, tcp loopback)", rtt_zenoh, count, a.rate, warm)
        attempt("zenoh (2 processes, tls + mTLS + ACL loopback)", rtt_zenoh, count, a.rate, warm, True)
        for fd in (False, True):
            name = f"CAN virtual {'FD' if fd else 'classic'} (thread)"
            if can_why:
                rtt[name] = {"skipped": can_why}
            else:
                attempt(name, rtt_can_virtual, count, a.rate, warm, fd)
        udp_names = [f"CAN udp_multicast {'FD' if fd else 'classic'} (2 processes, netns)" for fd in (False, True)]
        if a.no_netns or udp_why:
            for nm in udp_names:
                rtt[nm] = {"skipped": "--no-netns" if a.no_netns else udp_why}
        else:
            with netns() as (ns, why):
                for fd, nm in zip((False, True), udp_names):
                    if ns is None:
                        rtt[nm] = {"skipped": why}
                    else:
                        attempt(nm, rtt_can_udp, ns, count, a.rate, warm, fd)
        doc["rtt"] = rtt
        doc["zenoh_run"] = zenoh_runs(tmp, dur)
        doc["lockstep"] = lockstep(tmp, sdur, not can_why)
        if can_why:
            doc["lockstep"]["skipped"] = [f"CAN: {can_why}"]
    doc["other_rt_threads"] = sorted(watch.seen)
    doc["loadavg_end"] = loadavg()
    targets = []
    zr0 = doc["zenoh_run"][0]
    done = bool(zr0.get("completed"))
    targets.append({"what": "Zenoh real-time run completed with the config's watchdogs",
                    "value": done if done else f"no: {zr0.get('fault') or 'exit ' + str(zr0['exit'])}",
                    "limit": True, "verdict": "PASS" if done else "FAIL"})
    zr = next((r for r in doc["zenoh_run"] if r.get("completed")), None)
    if zr is not None and "state_age_us" in zr:
        v = zr["state_age_us"]["p99"] / 1e3
        targets.append({"what": f"Zenoh state age p99 ms (real-time run, 1 kHz, watchdogs {zr['wd']})",
                        "value": round(v, 4), "limit": TARGET_AGE_P99_MS,
                        "verdict": bench.verdict(v, TARGET_AGE_P99_MS)})
    zc = doc["lockstep"]["runs"].get("zenoh", {}).get("compare")
    if zc:
        targets.append({"what": "lock-step over Zenoh bit-identical to in-process", "value": zc["identical"],
                        "limit": True, "verdict": "PASS" if zc["identical"] else "FAIL"})
    cr = doc["lockstep"]["runs"].get("can", {})
    if "max_abs_dq_rad" in cr:
        v = cr["max_abs_dq_rad"]
        targets.append({"what": "lock-step over CAN max |q_can - q_float64| rad", "value": f"{v:.3g}",
                        "limit": TARGET_CAN_DQ_RAD, "verdict": bench.verdict(v, TARGET_CAN_DQ_RAD)})
    doc["targets"] = targets
    doc["wall_s"] = time.perf_counter() - t0
    bench.emit(doc, a.json, report(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
