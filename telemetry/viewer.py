"""The Rerun viewer and servers as processes: the binary, ports, displays, start and stop (no recording).

telemetry.rerun_sink starts a viewer (spawn), a web viewer server (web) or connects to one
(connect) with these; telemetry.replay renders a recording in a headless viewer. Every server
listens on the `bind` asked for (loopback by default).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from rt_link.rt import die_with_parent

DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
DEFAULT_VIEWER_PORT = 9876


class ViewerError(RuntimeError):
    """A Rerun viewer or server cannot start here (no display, the viewer died, a port in use).

    One line, naming what to use instead; the command line prints it as one line and exits 2.
    """


class PortInUseError(ViewerError):
    """A port asked for (--grpc-port / --web-port) is already in use."""


_NO_VIEWER_HINT = ("use --rerun save (a .rrd to open later) or --rerun web (a browser) instead "
                   "(rt-ctrl replay: --rrd or --web)")


def rerun_executable() -> str:
    """Path of the rerun viewer binary itself (not the Python wrapper script on PATH)."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).with_name("rerun")
        if exe.is_file() and os.access(exe, os.X_OK):
            return str(exe)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if not found:
        raise ViewerError("the rerun viewer is not installed (pip install rerun-sdk)")
    return found


def terminate(proc: subprocess.Popen, timeout: float = 5.0) -> None:
    """SIGTERM a child, SIGKILL it after `timeout`, and reap it."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def free_port(bind: str = "127.0.0.1") -> int:
    """A TCP port that is free on bind right now."""
    with socket.socket(socket.AF_INET6 if ":" in bind else socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((bind, 0))
        return int(s.getsockname()[1])


def check_port_free(bind: str, port: int, what: str = "port") -> int:
    """Raise PortInUseError unless a TCP server could listen on bind:port now; returns port."""
    port = int(port)
    if not 0 < port < 65536:
        raise PortInUseError(f"{what} {port} is not a TCP port (1-65535)")
    fam = socket.AF_INET6 if ":" in bind else socket.AF_INET
    with socket.socket(fam, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # what the servers do: TIME_WAIT is fine
        try:
            s.bind((bind, port))
        except OSError as exc:
            raise PortInUseError(f"{what} {port} on {bind} is in use ({exc.strerror or exc}); "
                                 "pick another or leave it out for a free one") from None
    return port


def check_display() -> None:
    """Raise ViewerError when a native viewer window cannot open here (Linux without DISPLAY/WAYLAND_DISPLAY)."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
                                                 or os.environ.get("WAYLAND_SOCKET")):
        raise ViewerError(f"cannot spawn the Rerun viewer: no display (DISPLAY and WAYLAND_DISPLAY are unset); "
                          f"{_NO_VIEWER_HINT}")


def _host(bind: str) -> str:
    """Address a local client uses to reach a server bound to bind."""
    if bind in ("0.0.0.0", ""):
        return "127.0.0.1"
    if bind == "::":
        return "[::1]"
    return f"[{bind}]" if ":" in bind else bind


def check_server(url: str, timeout: float = 1.0) -> None:
    """Raise ConnectionError unless something listens at a rerun+http(s):// URL's host and port."""
    parts = urlsplit(url)
    if not parts.scheme.startswith("rerun") or not parts.hostname:
        raise ValueError(f"not a Rerun gRPC URL: {url!r} (rerun+http://HOST:PORT/proxy)")
    port = parts.port or (443 if parts.scheme.endswith("https") else 9876 if parts.scheme == "rerun" else 80)
    try:
        with socket.create_connection((parts.hostname, port), timeout=timeout):
            pass
    except OSError as exc:
        raise ConnectionError(f"no Rerun viewer or server at {url} ({exc.strerror or exc}); "
                              "start a viewer with `rerun`, or use the spawn mode") from None


def _listens(host: str, port: int) -> bool:
    with contextlib.suppress(OSError), socket.create_connection((host.strip("[]"), port), timeout=0.2):
        return True
    return False


def _wait_port(host: str, port: int, timeout: float, proc: subprocess.Popen | None = None) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            return False
        if _listens(host, port):
            return True
        time.sleep(0.05)
    return False


def stderr_tail(proc: subprocess.Popen, log: Any) -> str:
    """The telling stderr line of an exited child whose stderr went to the file `log` (empty if it runs)."""
    if proc.poll() is None:
        return ""
    log.seek(0)
    text = re.sub(r"\x1b\[[0-9;]*m", "", log.read().decode(errors="replace"))
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and "XDG_RUNTIME_DIR" not in ln]
    for ln in lines:
        if "panicked" in ln or "No graphics adapter" in ln or ln.startswith("Error") or "ERROR" in ln:
            return ln[-300:]
    return lines[-1][-300:] if lines else f"exit code {proc.returncode}"


def start_viewer(args: Sequence[str], host: str, port: int, *, timeout: float = 15.0, settle_s: float = 0.5,
                 detach: bool = False, what: str = "the Rerun viewer", hint: str = _NO_VIEWER_HINT) -> subprocess.Popen:
    """Run the rerun binary with args and wait until it listens on host:port and stays up settle_s.

    The viewer opens its gRPC port before its window, and dies a few ms later when no
    window can open, hence the settle time. detach=False: the child gets SIGTERM when
    this process dies (even by SIGKILL); detach=True: it outlives this process (a native
    viewer to look at after the run). Raises ViewerError with the child's own error line.
    """
    log = tempfile.TemporaryFile()  # noqa: SIM115 (closed below; a pipe could fill and stall the child)
    env = dict(os.environ, RERUN_APP_ONLY="true")  # an app: no analytics opt-in prompt
    proc = subprocess.Popen([rerun_executable(), *args], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=log, env=env, start_new_session=True,
                            preexec_fn=None if detach else die_with_parent(os.getpid()))
    try:
        up = _wait_port(host, port, timeout, proc)
        if up:
            end = time.monotonic() + settle_s
            while up and time.monotonic() < end:
                time.sleep(0.05)
                up = proc.poll() is None
        if not up:
            if proc.poll() is None:
                terminate(proc)
                raise ViewerError(f"{what} did not listen on {host}:{port} within {timeout:g} s; {hint}")
            raise ViewerError(f"{what} exited at start ({stderr_tail(proc, log)}); {hint}")
    finally:
        log.close()
    return proc
