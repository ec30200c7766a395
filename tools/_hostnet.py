"""Loopback helpers shared by the tools and the tests: a free TCP port, a private network namespace."""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
from collections.abc import Iterator

DEFAULT_PORTS = (7447, 7448)  # bus.zenoh.listen and telemetry.publish_listen defaults: a real run may hold them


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


@contextlib.contextmanager
def private_netns(prefix: str = "rtctrl-netns") -> Iterator[str]:
    """A private network namespace with multicast on its loopback only (never a real interface); yields its
    name and deletes it afterwards. NetnsUnavailableError when none can be made (not root, no iproute2)."""
    if os.geteuid() != 0:
        raise NetnsUnavailableError("network namespaces need root")
    if shutil.which("ip") is None:
        raise NetnsUnavailableError("no `ip` (iproute2) to create a network namespace")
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
