"""Network helpers shared by the tools and the tests: a free TCP port, a private network namespace, and
several "hosts" on this one machine.

`hosts(names)` makes one network namespace per host name and joins them on one private IPv4 subnet
(10.231.0.0/24 by default; host i of `names` is 10.231.0.(i+1)). Every host reaches every other; none
reaches the root namespace (its own 127.0.0.1 is its own loopback, and it has no default route). The
topology is a switch: a further namespace holding a Linux bridge, and one veth link per host from the
host to the bridge. The root namespace's interfaces and routes are never touched (the veth ends are made
directly inside their namespaces). A switch rather than a veth per pair of hosts: one address per host
(what `.address` gives), n links instead of n(n-1)/2, and `link_down(host)` pulls exactly one host's
cable, partitioning it from all the others at once.

Tests use it like this (root and iproute2 are needed; NetnsUnavailableError says why not, so a test
skips with that reason)::

    with hosts(["h1", "h2", "h3"]) as net:
        router = net.popen("h1", [rt_ctrl(), "router", "--listen", f"tcp/{net.address('h1')}:7447",
                                  "--set", 'bus.zenoh.auth="none"'], stdout=subprocess.PIPE)
        net.popen("h3", [sys.executable, "-c", CODE, f"tcp/{net.address('h1')}:7447"])
        net.link_down("h1")          # h1 is cut off from h2 and h3 (packets vanish, nothing is reset)
        net.link_up("h1")
    # every process started by net.popen is killed (SIGTERM, SIGKILL after a grace), every process still
    # inside a namespace too, and every namespace (with its links) is deleted: also after an exception,
    # Ctrl-C or SIGTERM

`net.exec_argv(host, argv)` is the argv that runs argv inside a host (`ip netns exec NS ...`), for code
that starts processes itself; `net.run(host, argv, **kw)` is subprocess.run inside a host. By hand, an
rt-ctrl command runs inside a host as `ip netns exec NS rt-ctrl ...`, NS being `net.netns(host)`.
Namespaces are named `{prefix}-{pid}-{k}-{host}` (the switch `{prefix}-{pid}-{k}.sw`); namespaces of a
killed earlier run (with the prefix, whose pid is gone) are removed when `hosts` starts.
"""

from __future__ import annotations

import contextlib
import ipaddress
import itertools
import os
import re
import shutil
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterable, Iterator
from typing import Any

DEFAULT_PORTS = (7447, 7448)  # bus.zenoh.listen and telemetry.publish_listen defaults: a real run may hold them
DEFAULT_SUBNET = "10.231.0.0/24"  # the hosts' subnet: private, and far from the usual 10.0/10.1/10.10 ones
HOST_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,31}")
IFNAMSIZ = 15  # the longest interface name (without its NUL)
_SEQ = itertools.count()  # several hosts() in one process get different names
ROUTE_TYPES = {"unicast", "local", "broadcast", "multicast", "anycast", "blackhole", "unreachable", "prohibit",
               "throw", "nat"}


class NetnsUnavailableError(RuntimeError):
    """No private network namespace can be made here (the reason is the message)."""


def free_port() -> int:
    """A free TCP port on loopback, never one of rt-ctrl's default ports."""
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
        if port not in DEFAULT_PORTS:
            return port


def ip(*args: str) -> subprocess.CompletedProcess:
    """`ip ARGS` (iproute2), output captured."""
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)


def _check_netns_possible() -> None:
    if os.geteuid() != 0:
        raise NetnsUnavailableError("network namespaces need root")
    if shutil.which("ip") is None:
        raise NetnsUnavailableError("no `ip` (iproute2) to create a network namespace")


@contextlib.contextmanager
def private_netns(prefix: str = "rtctrl-netns") -> Iterator[str]:
    """A private network namespace with multicast on its loopback only (never a real interface); yields its
    name and deletes it afterwards. NetnsUnavailableError when none can be made (not root, no iproute2)."""
    _check_netns_possible()
    name = f"{prefix}-{os.getpid()}"
    ip("netns", "del", name)
    r = ip("netns", "add", name)
    if r.returncode != 0:
        raise NetnsUnavailableError(f"cannot create a network namespace: {r.stderr.strip()}")
    try:
        for cmd in (("link", "set", "lo", "up"), ("link", "set", "lo", "multicast", "on"),
                    ("route", "add", "224.0.0.0/4", "dev", "lo")):
            r = ip("netns", "exec", name, "ip", *cmd)
            if r.returncode != 0:
                raise NetnsUnavailableError(f"cannot set up the namespace (ip {' '.join(cmd)}): {r.stderr.strip()}")
        yield name
    finally:
        ip("netns", "del", name)


# --- several hosts -------------------------------------------------------------------------------------------


def netns_list() -> list[str]:
    """The names of all named network namespaces (`ip netns list`)."""
    return [line.split()[0] for line in ip("netns", "list").stdout.splitlines() if line.strip()]


def netns_pids(ns: str) -> list[int]:
    """The processes inside a namespace (`ip netns pids`)."""
    return [int(p) for p in ip("netns", "pids", ns).stdout.split() if p.isdigit()]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_leftovers(prefix: str) -> list[str]:
    """Delete the namespaces `{prefix}-{pid}-...` whose pid is gone (a killed earlier run), killing what still
    runs inside them; returns their names. Those of live processes (another run now) are left alone."""
    pattern = re.compile(rf"{re.escape(prefix)}-(\d+)-")
    removed = []
    for ns in netns_list():
        m = pattern.match(ns)
        if m and not _pid_alive(int(m.group(1))):
            _signal_pids(netns_pids(ns), signal.SIGKILL)
            ip("netns", "del", ns)
            removed.append(ns)
    return removed


def routed_overlap(subnet: str) -> str:
    """The first route of the root namespace (any table; the default route aside) that overlaps `subnet`,
    as `ip route` prints it, or "" when none does."""
    net = ipaddress.ip_network(subnet)
    out = subprocess.run(["ip", "-4", "route", "show", "table", "all"], capture_output=True, text=True,
                         timeout=10).stdout
    for line in out.splitlines():
        words = line.split()
        if words and words[0] in ROUTE_TYPES:
            words = words[1:]
        if not words or words[0] == "default":
            continue
        with contextlib.suppress(ValueError):
            if ipaddress.ip_network(words[0], strict=False).overlaps(net):
                return line.strip()
    return ""


def _signal_pids(pids: Iterable[int], sig: int) -> None:
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, sig)


class Hosts:
    """Hosts as network namespaces on one switched subnet (made by `hosts`; see the module docstring)."""

    def __init__(self, names: list[str], prefix: str, subnet: str, grace_s: float) -> None:
        self.names = list(names)
        self.subnet = ipaddress.ip_network(subnet)
        self.grace_s = grace_s
        self.procs: list[subprocess.Popen] = []
        pid, k = os.getpid(), next(_SEQ) % 100
        self._base = f"{prefix}-{pid}-{k}"
        self.switch = f"{self._base}.sw"
        self._ns = {n: f"{self._base}-{n}" for n in self.names}
        # the veth ends: host side in the host's namespace, switch side on the bridge
        self._dev = {n: (f"v{pid}-{k}h{i}", f"v{pid}-{k}s{i}") for i, n in enumerate(self.names)}
        hosts_ = list(self.subnet.hosts())
        self._addr = {n: str(hosts_[i]) for i, n in enumerate(self.names)}
        too_long = [d for pair in self._dev.values() for d in pair if len(d) > IFNAMSIZ]
        if too_long:
            raise ValueError(f"interface names longer than IFNAMSIZ ({IFNAMSIZ}): {too_long}")
        self._made: list[str] = []

    # --- queries ---

    def address(self, name: str) -> str:
        """The host's IPv4 address on the subnet."""
        return self._addr[name]

    def netns(self, name: str) -> str:
        """The name of the host's network namespace."""
        return self._ns[name]

    def interface(self, name: str) -> str:
        """The host's interface on the subnet (inside its namespace)."""
        return self._dev[name][0]

    def exec_argv(self, name: str, argv: list[str]) -> list[str]:
        """The argv that runs `argv` inside the host's namespace."""
        return ["ip", "netns", "exec", self._ns[name], *map(str, argv)]

    # --- processes ---

    def popen(self, name: str, argv: list[str], **kw: Any) -> subprocess.Popen:
        """subprocess.Popen of argv inside the host, in its own session and process group; killed at exit."""
        kw.setdefault("start_new_session", True)
        p = subprocess.Popen(self.exec_argv(name, argv), **kw)
        self.procs.append(p)
        return p

    def run(self, name: str, argv: list[str], **kw: Any) -> subprocess.CompletedProcess:
        """subprocess.run of argv inside the host (kw as for subprocess.run; a 30 s timeout unless given)."""
        kw.setdefault("timeout", 30)
        return subprocess.run(self.exec_argv(name, argv), **kw)

    # --- faults ---

    def link_down(self, name: str) -> None:
        """Cut the host's link at the switch: it keeps its address and routes, its packets vanish (no reset)."""
        self._ip_ok("-n", self.switch, "link", "set", self._dev[name][1], "down")

    def link_up(self, name: str) -> None:
        """Restore the host's link."""
        self._ip_ok("-n", self.switch, "link", "set", self._dev[name][1], "up")

    def delay(self, name: str, delay_ms: float) -> None:
        """Delay every packet to and from the host by delay_ms each way (tc netem on both veth ends); 0 removes
        it. NetnsUnavailableError when there is no `tc` or the kernel has no netem."""
        if shutil.which("tc") is None:
            raise NetnsUnavailableError("no `tc` (iproute2) for a delay")
        host_dev, sw_dev = self._dev[name]
        for ns, dev in ((self._ns[name], host_dev), (self.switch, sw_dev)):
            if delay_ms > 0:
                cmd = ["tc", "-n", ns, "qdisc", "replace", "dev", dev, "root", "netem", "delay", f"{delay_ms}ms"]
            else:
                cmd = ["tc", "-n", ns, "qdisc", "del", "dev", dev, "root"]
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=10)
            if r.returncode != 0 and delay_ms > 0:
                raise NetnsUnavailableError(f"cannot delay {name}'s link ({' '.join(cmd[3:])}): {r.stderr.strip()}")

    # --- setup and teardown (by hosts()) ---

    def _ip_ok(self, *args: str) -> None:
        r = ip(*args)
        if r.returncode != 0:
            raise NetnsUnavailableError(f"ip {' '.join(args)}: {r.stderr.strip()}")

    def _add_ns(self, ns: str) -> None:
        ip("netns", "del", ns)  # a stale one of a reused pid
        self._ip_ok("netns", "add", ns)
        self._made.append(ns)
        self._ip_ok("-n", ns, "link", "set", "lo", "up")

    def _build(self) -> None:
        self._add_ns(self.switch)
        self._ip_ok("-n", self.switch, "link", "add", "br0", "type", "bridge", "stp_state", "0")
        self._ip_ok("-n", self.switch, "link", "set", "br0", "up")
        for n in self.names:
            ns, (host_dev, sw_dev) = self._ns[n], self._dev[n]
            self._add_ns(ns)
            # both ends are made inside their namespaces: nothing appears in the root namespace
            self._ip_ok("link", "add", host_dev, "netns", ns, "type", "veth", "peer", "name", sw_dev,
                        "netns", self.switch)
            self._ip_ok("-n", self.switch, "link", "set", sw_dev, "master", "br0", "up")
            self._ip_ok("-n", ns, "addr", "add", f"{self._addr[n]}/{self.subnet.prefixlen}", "dev", host_dev)
            self._ip_ok("-n", ns, "link", "set", host_dev, "up")

    def close(self) -> None:
        """Kill every process started here and every process inside the namespaces, delete the namespaces."""
        inside = [pid for ns in self._made for pid in netns_pids(ns)]
        live = [p for p in self.procs if p.poll() is None]
        for p in live:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.pid, signal.SIGTERM)
        _signal_pids(inside, signal.SIGTERM)
        deadline = time.monotonic() + self.grace_s
        for p in live:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
        for p in live:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(p.pid, signal.SIGKILL)
        _signal_pids([pid for ns in self._made for pid in netns_pids(ns)], signal.SIGKILL)
        for p in live:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=5)
        for ns in reversed(self._made):  # deleting a namespace deletes its veth ends, and so their peers
            ip("netns", "del", ns)
        self._made.clear()


@contextlib.contextmanager
def _sigterm_as_exit() -> Iterator[None]:
    """Within the block, SIGTERM raises SystemExit (so the cleanup runs), when its handler was the default."""
    main = threading.current_thread() is threading.main_thread()
    if not main or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        yield
        return

    def _exit(signum: int, _frame: Any) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, _exit)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


@contextlib.contextmanager
def hosts(names: Iterable[str], prefix: str = "rtctrl-h", subnet: str = DEFAULT_SUBNET,
          grace_s: float = 2.0) -> Iterator[Hosts]:
    """Hosts as network namespaces joined by a switch on `subnet` (see the module docstring).

    Parameters
    ----------
    names : host names (letters, digits, _ and -; unique); host i gets the subnet's (i+1)-th address
    prefix : the namespaces' name prefix
    subnet : the hosts' IPv4 subnet; refused when the root namespace routes any part of it
    grace_s : s, how long the processes get between SIGTERM and SIGKILL at the end

    Raises NetnsUnavailableError (the reason) when the hosts cannot be made: not root, no iproute2, the subnet
    in use, a namespace or link refused.
    """
    names = list(names)
    if not names or len(set(names)) != len(names) or not all(HOST_NAME.fullmatch(n) for n in names):
        raise ValueError(f"host names must be unique, non-empty and match {HOST_NAME.pattern}: {names}")
    _check_netns_possible()
    net = ipaddress.ip_network(subnet)
    if net.version != 4 or net.num_addresses - 2 < len(names):
        raise ValueError(f"subnet {subnet} is not an IPv4 subnet with room for {len(names)} hosts")
    clash = routed_overlap(subnet)
    if clash:
        raise NetnsUnavailableError(f"subnet {subnet} is already routed in the root namespace: {clash}")
    if len(names) > 200:
        raise ValueError("at most 200 hosts (interface names must stay within IFNAMSIZ)")
    remove_leftovers(prefix)
    net_ = Hosts(names, prefix, subnet, grace_s)
    with _sigterm_as_exit():
        try:
            net_._build()
            yield net_
        finally:
            net_.close()
