"""Several hosts on one machine (tools/_hostnet.hosts): network namespaces on one switched subnet.

Needs root and iproute2; each test skips with the reason otherwise. Checked: every host reaches every other
over TCP, none reaches the root namespace, a host's link can be cut and restored, a Zenoh message routes
from a client on h1 through a router on h1 and one on h3 (`rt-ctrl router`) to a client on h3, and at the end
no namespace and no process is left, also when the body raised; leftovers of a killed run are removed.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import _hostnet
import pytest
from _hostnet import NetnsUnavailableError, free_port, hosts
from _procs import rt_ctrl

HOSTS = ["h1", "h2", "h3"]
PORT = 5099  # the test servers' port inside the hosts (each namespace has its own ports)

# a TCP server that answers every connection with its host name (argv 1) and prints "ready" once listening
SERVER = """
import socket, sys
s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind(("0.0.0.0", int(sys.argv[2]))); s.listen(16)
print("ready", flush=True)
while True:
    c, _ = s.accept(); c.sendall(sys.argv[1].encode()); c.close()
"""
# connects to every HOST:PORT of argv and prints {endpoint: reply or the error's class name} as JSON
CLIENT = """
import json, socket, sys
out = {}
for ep in sys.argv[1:]:
    host, port = ep.rsplit(":", 1)
    try:
        with socket.create_connection((host, int(port)), timeout=1.0) as c:
            out[ep] = c.recv(64).decode()
    except OSError as e:
        out[ep] = type(e).__name__
print(json.dumps(out))
"""
ZENOH_SUB = """
import json, sys, threading
from rt_link.zenoh_bus import ZenohConfig, close_session, open_session
n, seen, done = int(sys.argv[2]), set(), threading.Event()
def on(sample):
    seen.add(int(bytes(sample.payload).decode()))
    if len(seen) >= n:
        done.set()
s = open_session(ZenohConfig(mode="client", listen=[], connect=[sys.argv[1]], auth="none"))
sub = s.declare_subscriber("rt/hostnet/test", on)
print("ready", flush=True)
done.wait(10.0)
print(json.dumps({"got": sorted(seen)}), flush=True)
close_session(s)
"""
ZENOH_PUB = """
import json, sys, time, zenoh
from rt_link.zenoh_bus import ZenohConfig, close_session, open_session
n = int(sys.argv[2])
s = open_session(ZenohConfig(mode="client", listen=[], connect=[sys.argv[1]], auth="none"))
pub = s.declare_publisher("rt/hostnet/test", congestion_control=zenoh.CongestionControl.BLOCK)
give_up = time.monotonic() + 10.0  # only against a hang: the subscriber's declaration crosses both routers
while not pub.matching_status.matching and time.monotonic() < give_up:
    time.sleep(0.01)
matched = bool(pub.matching_status.matching)
for i in range(n):
    pub.put(str(i).encode())
print(json.dumps({"matched": matched}), flush=True)
sys.stdin.read()  # until the test has the subscriber's count
close_session(s)
"""


@contextlib.contextmanager
def made(names: list[str], **kw) -> Iterator[_hostnet.Hosts]:
    """hosts(names), or a skip with the reason when they cannot be made here."""
    try:
        cm = hosts(names, **kw)
        net = cm.__enter__()
    except NetnsUnavailableError as e:
        pytest.skip(str(e))
    try:
        yield net
    except BaseException:
        if not cm.__exit__(*sys.exc_info()):
            raise
    else:
        cm.__exit__(None, None, None)


@pytest.fixture
def net() -> Iterator[_hostnet.Hosts]:
    with made(HOSTS) as n:
        yield n


def read_line(p: subprocess.Popen, timeout_s: float = 15.0) -> str:
    """One line of a child's stdout (binary pipe); fails when the child exits or says nothing in time."""
    assert p.stdout is not None
    fd, buf = p.stdout.fileno(), b""
    while not buf.endswith(b"\n"):
        ready, _, _ = select.select([fd], [], [], timeout_s)
        chunk = os.read(fd, 1) if ready else b""
        if not chunk:
            err = p.stderr.read1(4096).decode() if p.stderr is not None and p.poll() is not None else ""
            raise AssertionError(f"{p.args[-4:]}: no line (exit {p.poll()}): {buf.decode()}{err}")
        buf += chunk
    return buf.decode().strip()


def start_server(net: _hostnet.Hosts, name: str) -> subprocess.Popen:
    p = net.popen(name, [sys.executable, "-c", SERVER, name, str(PORT)], stdout=subprocess.PIPE)
    assert read_line(p) == "ready"
    return p


def connect_from(net: _hostnet.Hosts, name: str, endpoints: list[str]) -> dict[str, str]:
    r = net.run(name, [sys.executable, "-c", CLIENT, *endpoints], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def children() -> list[int]:
    """The live (not zombie) child processes of this process."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            with contextlib.suppress(OSError):
                stat = (d / "stat").read_text()
                fields = stat[stat.rindex(")") + 2:].split()
                if int(fields[1]) == os.getpid() and fields[0] != "Z":
                    out.append(int(d.name))
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return state[state.rindex(")") + 2] != "Z"


def root_view() -> tuple[str, str]:
    """The root namespace's interfaces and routes (what hosts() must never change)."""
    links = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
    routes = subprocess.run(["ip", "route", "show", "table", "all"], capture_output=True, text=True).stdout
    return "\n".join(sorted(line.split("link/")[0] for line in links.splitlines())), routes


def test_every_host_reaches_every_other(net: _hostnet.Hosts) -> None:
    addrs = {n: net.address(n) for n in HOSTS}
    assert len(set(addrs.values())) == 3 and all(a.startswith("10.231.0.") for a in addrs.values())
    for n in HOSTS:
        start_server(net, n)
    for n in HOSTS:
        others = [m for m in HOSTS if m != n]
        got = connect_from(net, n, [f"{addrs[m]}:{PORT}" for m in others])
        assert got == {f"{addrs[m]}:{PORT}": m for m in others}, n


def test_hosts_cannot_reach_the_root_namespace(net: _hostnet.Hosts) -> None:
    with socket.socket() as root_listener:
        root_listener.bind(("127.0.0.1", 0))
        root_listener.listen(1)
        port = root_listener.getsockname()[1]
        with socket.create_connection(("127.0.0.1", port), timeout=1.0):
            pass  # it does answer here, in the root namespace
        for n in HOSTS:
            assert connect_from(net, n, [f"127.0.0.1:{port}"]) == {f"127.0.0.1:{port}": "ConnectionRefusedError"}
            routes = net.run(n, ["ip", "-4", "route"], capture_output=True, text=True).stdout
            assert "default" not in routes and routes.strip(), routes  # only the subnet's own route


def test_link_down_partitions_one_host(net: _hostnet.Hosts) -> None:
    start_server(net, "h2")
    start_server(net, "h3")
    h2, h3 = f"{net.address('h2')}:{PORT}", f"{net.address('h3')}:{PORT}"
    assert connect_from(net, "h1", [h2, h3]) == {h2: "h2", h3: "h3"}
    net.link_down("h2")
    got = connect_from(net, "h1", [h2, h3])
    assert got[h3] == "h3" and got[h2] in ("TimeoutError", "OSError"), got  # h2 is cut off, h3 is not
    assert connect_from(net, "h3", [h2])[h2] in ("TimeoutError", "OSError")
    net.link_up("h2")
    assert connect_from(net, "h1", [h2, h3]) == {h2: "h2", h3: "h3"}


def test_delay_when_netem_exists(net: _hostnet.Hosts) -> None:
    try:
        net.delay("h1", 20)
    except NetnsUnavailableError as e:
        pytest.skip(str(e))
    shown = subprocess.run(["tc", "-n", net.netns("h1"), "qdisc", "show", "dev", net.interface("h1")],
                           capture_output=True, text=True).stdout
    assert "netem" in shown and "delay 20" in shown, shown
    net.delay("h1", 0)
    shown = subprocess.run(["tc", "-n", net.netns("h1"), "qdisc", "show", "dev", net.interface("h1")],
                           capture_output=True, text=True).stdout
    assert "netem" not in shown


def test_zenoh_routes_across_hosts(net: _hostnet.Hosts) -> None:
    """pub client (h1) -> router (h1) -> router (h3) -> sub client (h3): all N messages arrive."""
    n, r1 = 200, f"tcp/{net.address('h1')}:7447"
    local = "tcp/127.0.0.1:7447"  # each host's own router, on the host's own loopback
    plain = ["--set", 'bus.zenoh.auth="none"']
    merged = {"stdout": subprocess.PIPE, "stderr": subprocess.STDOUT}
    routers = [
        net.popen("h1", [rt_ctrl(), "router", "--listen", r1, "--listen", local, *plain], **merged),
        net.popen("h3", [rt_ctrl(), "router", "--listen", local, *plain, "--set", f'bus.zenoh.connect=["{r1}"]'],
                  **merged),
    ]
    for r in routers:  # a warning (plain bus), then "... listening on ..."
        while "listening on" not in (line := read_line(r)):
            assert "warning" in line, line
    sub = net.popen("h3", [sys.executable, "-c", ZENOH_SUB, local, str(n)], stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE)
    assert read_line(sub) == "ready"
    pub = net.popen("h1", [sys.executable, "-c", ZENOH_PUB, local, str(n)], stdin=subprocess.PIPE,
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert json.loads(read_line(pub)) == {"matched": True}
    assert json.loads(read_line(sub)) == {"got": list(range(n))}
    assert pub.stdin is not None
    pub.stdin.close()
    assert pub.wait(timeout=10) == 0 and sub.wait(timeout=10) == 0


def test_everything_is_gone_afterwards_also_after_an_error() -> None:
    before = root_view()
    others = set(children())  # children of other tests still ending (not this test's)
    pid_tag = f"rtctrl-h-{os.getpid()}-"
    with pytest.raises(RuntimeError, match="the body failed"), made(HOSTS) as n:
        names = [n.netns(h) for h in HOSTS]
        assert set(names) <= set(_hostnet.netns_list())
        assert root_view() == before  # nothing added to the root namespace
        procs = [start_server(n, h) for h in HOSTS]
        # one that ignores SIGTERM, and one outside every tracked process group (only the namespace knows it)
        procs.append(n.popen("h2", [sys.executable, "-c", "import signal, time\n"
                                    "signal.signal(signal.SIGTERM, signal.SIG_IGN); print('ready', flush=True)\n"
                                    "time.sleep(60)"], stdout=subprocess.PIPE))
        assert read_line(procs[-1]) == "ready"
        detached = n.run("h3", ["sh", "-c", "setsid sleep 60 >/dev/null 2>&1 & echo $!"], capture_output=True,
                         text=True)
        stray = int(detached.stdout)
        assert alive(stray)
        n.grace_s = 0.5
        raise RuntimeError("the body failed")
    assert not [ns for ns in _hostnet.netns_list() if ns.startswith(pid_tag)]
    assert all(p.returncode is not None for p in procs)
    assert procs[-1].returncode == -signal.SIGKILL  # it ignored SIGTERM
    assert not alive(stray)
    assert set(children()) <= others
    assert root_view() == before


def test_leftovers_of_a_killed_run_are_removed() -> None:
    dead = subprocess.Popen(["true"])
    dead.wait()
    assert not _hostnet._pid_alive(dead.pid)
    leftover = f"rtctrl-ht-{dead.pid}-0-h1"
    if os.geteuid() == 0:
        _hostnet.ip("netns", "add", leftover)
    with made(["a"], prefix="rtctrl-ht") as n:
        assert leftover not in _hostnet.netns_list()
        assert n.netns("a") in _hostnet.netns_list()


def test_refusals() -> None:
    with pytest.raises(ValueError, match="unique"):
        hosts(["h1", "h1"]).__enter__()
    with pytest.raises(ValueError, match="unique"):
        hosts(["a/b"]).__enter__()
    try:
        hosts(["h1"], subnet="127.0.0.0/24").__enter__()  # the root namespace routes 127/8 to its loopback
    except NetnsUnavailableError as e:
        if "routed" not in str(e):
            pytest.skip(str(e))
        assert "127.0.0.0/8" in str(e)
    else:
        raise AssertionError("a subnet the root namespace routes was accepted")
    assert free_port() not in _hostnet.DEFAULT_PORTS
