"""Rerun sink: telemetry rows and events into a Rerun recording, with a ready blueprint.

Entity paths, joints numbered from 0 as in the row arrays:

    /joint/{i}/s  /joint/{i}/omega (+ω, −ω)  /joint/{i}/psi  /joint/{i}/eps
    /joint/{i}/tau  /joint/{i}/q  /joint/{i}/q_ref
    /joint/{i}/theta (θ = ψ s, eq. 19: what the envelope bounds)  /joint/{i}/events/{kind}
    /loop/lateness_us  /loop/compute_us  /loop/state_age_us  /events  /config

Timelines: `sim_time` (duration, s) and `tick` (sequence). Rows are buffered and each
batch goes out as one Arrow record batch holding every row entity
(`RecordingStream.send_record_batch`, which splits it into one chunk per entity);
styles are static. Public rerun-sdk 0.46 API only. The sink uses its own
RecordingStream, never the global one, and never turns analytics on. Every server it
starts listens on `bind` (loopback by default).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlsplit

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from rerun.blueprint.encodings import TextLogColumn, TimelineColumn

from telemetry import schema

MODES = ("save", "spawn", "connect", "web")
APPLICATION_ID = "rt-ctrl"
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
DEFAULT_VIEWER_PORT = 9876
SIM_TIME = "sim_time"
TICK = "tick"
EVENTS_PATH = "/events"
CONFIG_PATH = "/config"
LOOP_PATHS = ("/loop/lateness_us", "/loop/compute_us", "/loop/state_age_us")

# Colours (tab10) -----------------------------------------------------------------
_BLUE = (31, 119, 180)
_ORANGE = (255, 127, 14)
_GREEN = (44, 160, 44)
_RED = (214, 39, 40)
_PURPLE = (148, 103, 189)
_BROWN = (140, 86, 75)
_PINK = (227, 119, 194)
_GREY = (127, 127, 127)
_OLIVE = (188, 189, 34)
_CYAN = (23, 190, 207)
_ENVELOPE = (90, 90, 90)
_JOINT_COLORS = (_BLUE, _ORANGE, _GREEN, _RED, _PURPLE, _BROWN, _PINK, _OLIVE, _CYAN, _GREY)

# Event kinds: text-log level, and the marker drawn on the joint's s plot.
_ERROR_KINDS = {"singularity", "fault", "plant_nonfinite", "producer_lost"}
_WARN_KINDS = {"overrun", "producer_stale", "watchdog", "watchdog_trip", "bus_error", "stale_state"}
_DEBUG_KINDS = {"log_start", "stream_end", "bus_counters", "loop_summary"}
# kind -> (series name, colour, marker shape, size)
_MARKS: dict[str, tuple[str, tuple[int, int, int], str, float]] = {
    "singularity": ("singularity", _RED, "Cross", 6.0),
    "fault": ("fault", (120, 0, 0), "Asterisk", 7.0),
    "shift_start": ("shift start", _ORANGE, "Down", 5.0),
    "shift_end": ("shift end", _ORANGE, "Up", 5.0),
}
_OTHER_MARK = ("event", _GREY, "Circle", 4.0)
_S_IN_DETAIL = re.compile(r"\bs=([-+0-9.eEinfa]+)")


def joint_path(i: int, name: str) -> str:
    """Entity path of a per-joint series, e.g. joint_path(0, "s") == "/joint/0/s"."""
    return f"/joint/{i}/{name}"


def event_level(kind: str, detail: str = "") -> str:
    """Text-log level of an event kind (singularity and fault are errors)."""
    k = kind.lower()
    if k in _ERROR_KINDS or "fault" in k or "error" in k:
        return "ERROR"
    if k == "telemetry_drop":
        return "WARN" if re.search(r"=[1-9]", detail) else "INFO"
    if k in _WARN_KINDS or "watchdog" in k or "stale" in k or "overrun" in k:
        return "WARN"
    if k in _DEBUG_KINDS:
        return "DEBUG"
    return "INFO"


def event_text(kind: str, joint: int = -1, detail: str = "") -> str:
    """One line for the events text log."""
    where = f" (joint {joint})" if joint >= 0 else ""
    return f"{kind}{where}: {detail}" if detail else f"{kind}{where}"


def mark_slug(kind: str) -> str:
    """Last path element of an event's marker entity: the kind, or "other"."""
    return kind if kind in _MARKS else "other"


# ---------------------------------------------------------------------------------
# Blueprint


def blueprint(n_joints: int, t_f: float | Sequence[float] | None = None, window_s: float | None = None,
              collapse_panels: bool = True) -> rrb.Blueprint:
    """The default layout: per joint s inside ±ω, ψ, ε and q vs q_ref; torques, loop timing, events.

    t_f: the envelope's settling time (controller.t_f; scalar or per joint); when given,
    each joint also gets a view of s inside ±ω from t_f on, whose y axis fits ω_tf.
    window_s: show only the last window_s seconds of sim_time (a live view); None shows
    the whole run. The time panel sits on sim_time; rerun-sdk 0.46 has no play state in
    the blueprint (a viewer fed live data follows the newest data by itself).
    """
    n = schema._check_n(n_joints)
    t_fs: list[float | None]
    if t_f is None:
        t_fs = [None] * n
    elif isinstance(t_f, (int, float)):
        t_fs = [float(t_f)] * n
    else:
        vals = [float(x) for x in t_f]
        t_fs = [vals[i] if i < len(vals) else vals[-1] for i in range(n)] if vals else [None] * n
    window = axis = None
    if window_s is not None:
        last = rrb.TimeRange(start=rrb.TimeRangeBoundary.cursor_relative(seconds=-float(window_s)),
                             end=rrb.TimeRangeBoundary.cursor_relative())
        window = rrb.VisibleTimeRange(SIM_TIME, range=last)  # the data queried
        axis = rrb.TimeAxis(view_range=last)  # the x axis shown (since 0.27 a separate setting)

    def series(name: str, contents: list[str], legend: bool = True, ranges: Any = None,
               y: tuple[float, float] | None = None) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(
            name=name,
            origin="/",
            contents=contents,
            time_ranges=ranges if ranges is not None else window,
            axis_x=axis if ranges is None else None,
            plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.RightBottom, visible=legend),
            axis_y=rrb.ScalarAxis(range=y) if y is not None else None,
        )

    def envelope(i: int) -> rrb.Container | rrb.TimeSeriesView:
        contents = [joint_path(i, "s"), joint_path(i, "theta"), joint_path(i, "omega"),
                    joint_path(i, "events") + "/**"]
        full = series(f"joint {i}: s and θ = ψs inside ±ω", contents)
        tf = t_fs[i]
        if tf is None:
            return full
        after = rrb.VisibleTimeRange(SIM_TIME, start=rrb.TimeRangeBoundary.absolute(seconds=tf),
                                     end=rrb.TimeRangeBoundary.infinite())
        zoom = series(f"joint {i}: after t_f = {tf:g} s", contents, legend=False, ranges=after)
        return rrb.Horizontal(full, zoom)

    def joint_column(i: int) -> rrb.Vertical:
        return rrb.Vertical(
            envelope(i),
            series(f"joint {i}: ψ (shift, eq. 7)", [joint_path(i, "psi")], legend=False, y=(-0.05, 1.1)),
            series(f"joint {i}: ε (transformed error, eq. 22)", [joint_path(i, "eps")], legend=False),
            series(f"joint {i}: q vs q_ref (rad)", [joint_path(i, "q"), joint_path(i, "q_ref")]),
            row_shares=[2.6, 1.0, 1.0, 1.4],
            name=f"joint {i}",
        )

    joints: rrb.Container
    if n <= 2:
        joints = rrb.Horizontal(*(joint_column(i) for i in range(n)), name="joints")
    else:
        joints = rrb.Tabs(*(joint_column(i) for i in range(n)), name="joints")
    torques = series("torques τ (N m)", [joint_path(i, "tau") for i in range(n)])
    timing = rrb.Tabs(
        series("loop timing (µs)", [LOOP_PATHS[0], LOOP_PATHS[1]]),
        series("state age (µs)", [LOOP_PATHS[2]], legend=False),
        rrb.TextDocumentView(name="config", origin=CONFIG_PATH),
        name="loop",
    )
    events = rrb.TextLogView(
        name="events",
        origin=EVENTS_PATH,
        columns=rrb.TextLogColumns(
            timeline_columns=[TimelineColumn(SIM_TIME), TimelineColumn(TICK, visible=False)],
            text_log_columns=[TextLogColumn("LogLevel"), TextLogColumn("Body"),
                              TextLogColumn("EntityPath", visible=False)],
        ),
    )
    bottom = rrb.Horizontal(torques, timing, events, column_shares=[1.0, 1.0, 1.4])
    root = rrb.Vertical(joints, bottom, row_shares=[3.2, 1.0])
    panel = "collapsed" if collapse_panels else "expanded"
    return rrb.Blueprint(
        root,
        rrb.TimePanel(timeline=SIM_TIME, state="collapsed"),
        rrb.BlueprintPanel(state=panel),
        rrb.SelectionPanel(state=panel),
        auto_layout=False,
        auto_views=False,
    )


def config_t_f(config_toml: str) -> list[float] | None:
    """controller.t_f from a resolved config (per joint), or None."""
    try:
        import tomllib
    except ImportError:  # Python 3.10
        return None
    try:
        tf = tomllib.loads(config_toml).get("controller", {}).get("t_f")
    except (tomllib.TOMLDecodeError, AttributeError):
        return None
    if isinstance(tf, (int, float)) and not isinstance(tf, bool):
        return [float(tf)]
    if isinstance(tf, list) and tf and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in tf):
        return [float(x) for x in tf]
    return None


# ---------------------------------------------------------------------------------
# Helpers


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


_PR_SET_PDEATHSIG = 1


def _resolve_prctl() -> Any:
    """libc's prctl, looked up once in this (the parent) process: the forked child must not dlopen."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


_PRCTL = _resolve_prctl()


def die_with_parent(parent_pid: int) -> Callable[[], None]:
    """A preexec_fn: the child gets SIGTERM when parent_pid dies, even by SIGKILL (Linux; elsewhere a no-op).

    The child only calls the prctl resolved before the fork, and compares its parent with the pid
    taken before the fork (a subreaper, not only init, may adopt it if the parent died first).
    """

    def preexec() -> None:
        if _PRCTL is None:
            return
        _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        if os.getppid() != parent_pid:  # the parent died before prctl took effect
            os.kill(os.getpid(), signal.SIGTERM)

    return preexec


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


_PLAIN = ("psi", "eps", "tau", "q", "q_ref")
_LOOP_FIELDS = ("lateness_ns", "compute_ns", "state_age_ns")


def _row_schema(n: int) -> tuple[list[str], pa.Schema]:
    """Entity paths of the row columns, in send order, and the record batch schema that carries them.

    Each column is a Scalars:scalars component, tagged with its entity path in the
    `rerun:*` field metadata that Chunk.from_record_batch reads.
    """
    desc = next(iter(rr.Scalars.columns(scalars=np.zeros(1)))).component_descriptor()
    paths: list[str] = []
    for i in range(n):
        paths += [joint_path(i, "s"), joint_path(i, "theta"), joint_path(i, "omega")]
        paths += [joint_path(i, name) for name in _PLAIN]
    paths += list(LOOP_PATHS)
    tag = {b"rerun:archetype": str(desc.archetype).encode(), b"rerun:component": str(desc.component).encode(),
           b"rerun:component_type": str(desc.component_type).encode()}
    fields = [pa.field(SIM_TIME, pa.duration("ns"), nullable=False), pa.field(TICK, pa.int64(), nullable=False)]
    fields += [pa.field(f"{p}:{desc.component}", pa.list_(pa.float64()),
                        metadata={**tag, b"rerun:entity_path": p.encode()}) for p in paths]
    return paths, pa.schema(fields)


def _time_columns(t: np.ndarray, tick: np.ndarray) -> list[rr.TimeColumn]:
    """sim_time (ns, rounded like the MCAP log times) and tick columns.

    rr.TimeColumn(duration=float seconds) truncates t * 1e9 (tick 1025 at 1 kHz lands on
    1024999999 ns); rounding here keeps sim_time equal to the MCAP log_time.
    """
    ns = np.rint(np.asarray(t, dtype=np.float64) * 1e9).astype(np.int64).astype("timedelta64[ns]")
    return [rr.TimeColumn(SIM_TIME, duration=ns), rr.TimeColumn(TICK, sequence=np.asarray(tick, dtype=np.int64))]


# ---------------------------------------------------------------------------------
# The sink


class RerunSink:
    """Writes telemetry rows and events to Rerun: a .rrd file, a spawned viewer, a gRPC URL or a web viewer.

    mode "save" writes path (.rrd); "spawn" starts a native viewer listening on bind:port
    (default 9876; a viewer already listening there is used as it is) and streams to it;
    "connect" streams to url (default DEFAULT_URL); "web" hosts a gRPC server on
    bind:grpc_port and a web viewer on bind:web_port (free ports when not given), both
    loopback by default, and `url` is the page to open. Raises ViewerError (one line)
    when the viewer or a server cannot start, PortInUseError when a port asked for is
    taken. keep_serving (web mode): the owner (the recorder) keeps the servers up after
    the end, until SIGTERM/SIGINT. Not thread-safe.
    """

    def __init__(
        self,
        n_joints: int,
        config_toml: str = "",
        metadata: dict[str, str] | None = None,
        mode: str = "save",
        path: str | os.PathLike | None = None,
        url: str | None = None,
        bind: str = "127.0.0.1",
        recording_id: str | None = None,
        application_id: str = APPLICATION_ID,
        *,
        port: int | None = None,
        grpc_port: int | None = None,
        web_port: int | None = None,
        window_s: float | None = None,
        memory_limit: str = "75%",
        server_memory_limit: str = "1GiB",
        open_browser: bool = False,
        headless: bool = False,
        require_server: bool = True,
        send_blueprint: bool = True,
        flush_timeout_s: float = 10.0,
        min_batch: int | None = None,
        max_delay_s: float | None = None,
        max_chunk: int = 8192,
        history_rows: int = 1 << 16,
        quiet: bool = True,
        keep_serving: bool = False,
        announce: bool = False,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"unknown Rerun mode {mode!r} (one of {', '.join(MODES)})")
        if mode == "save" and path is None:
            raise ValueError("Rerun mode 'save' needs a path (.rrd)")
        self.n_joints = schema._check_n(n_joints)
        self.mode = mode
        self.bind = bind
        self.path = os.fspath(path) if path is not None else None
        self.url = ""  # where to look: the .rrd path, the gRPC URL, or the web viewer page
        self.grpc_url = ""
        self.rows_written = 0
        self.events_written = 0
        self.flush_timeout_s = float(flush_timeout_s)
        self.keep_serving = bool(keep_serving) and mode == "web"
        # Each send has a fixed cost whatever its length, so rows are sent in batches:
        # big ones to a file, about 10 per second to a live viewer.
        live = mode != "save"
        self.min_batch = max(int(min_batch if min_batch is not None else (500 if live else 4096)), 1)
        self.max_delay_s = float(max_delay_s if max_delay_s is not None else (0.1 if live else 1.0))
        self.max_chunk = max(int(max_chunk), 1)
        self._dtype = schema.row_dtype(self.n_joints)
        self._buf = np.zeros(self.min_batch, dtype=self._dtype)
        self._buffered = 0
        self._buf_since = 0.0
        self._offset_cache: dict[tuple[int, int], pa.Array] = {}
        self._closed = False
        self._web_proc: subprocess.Popen | None = None
        self._viewer_proc: subprocess.Popen | None = None
        self._viewer_pid: int | None = None
        self._styled: set[str] = set()
        self._pending: list[tuple[int, float, str, int, str]] = []  # tick, t, kind, joint, detail
        self._history: deque[tuple[np.ndarray, np.ndarray]] = deque()  # (ticks, s) of recent batches
        self._history_rows = 0
        self._history_cap = max(int(history_rows), 1)
        self._last_s = np.zeros(self.n_joints)
        self._quiet = quiet
        self._require_server = require_server
        self._stop_serving = False  # a plain flag: set from signal handlers and other threads
        self._row_schema = _row_schema(self.n_joints)

        rid = str(recording_id) if recording_id is not None else uuid.uuid4().hex
        self.recording_id = rid
        self.rec = rr.RecordingStream(application_id, recording_id=rid)
        self.rec.set_log_tick_enabled(False)
        self.rec.set_log_time_enabled(False)
        try:
            self._open_sinks(url, port, grpc_port, web_port, memory_limit, server_memory_limit, open_browser, headless)
            if send_blueprint:
                bp = blueprint(self.n_joints, config_t_f(config_toml), window_s)
                self.rec.send_blueprint(bp, make_active=True, make_default=True)
            meta = metadata or {}
            self._log_static(config_toml, meta)
            with contextlib.suppress(KeyError, TypeError, ValueError):
                self.set_wall_start_ns(int(meta["wall_start_ns"]))
        except BaseException:
            self._teardown()
            raise
        if announce and mode == "web":
            print(f"rt-ctrl: {self.describe()}", file=sys.stderr, flush=True)

    # -- setup ---------------------------------------------------------------------

    def _open_sinks(self, url: str | None, port: int | None, grpc_port: int | None, web_port: int | None,
                    memory_limit: str, server_memory_limit: str, open_browser: bool, headless: bool) -> None:
        rec = self.rec
        host = _host(self.bind)
        if self.mode == "save":
            assert self.path is not None
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            rec.set_sinks(rr.FileSink(self.path))
            self.url = self.path
        elif self.mode == "connect":
            self.grpc_url = self.url = url or DEFAULT_URL
            if self._require_server:
                check_server(self.grpc_url)  # else set_sinks blocks ~5 s and close() fails later
            rec.set_sinks(rr.GrpcSink(self.grpc_url))
        elif self.mode == "spawn":
            p = int(port or DEFAULT_VIEWER_PORT)
            if not _listens(host, p):  # else a viewer already listens there: use it (as rr.spawn does)
                if not headless:
                    check_display()
                args = ["--port", str(p), "--bind", self.bind, "--memory-limit", memory_limit,
                        "--server-memory-limit", server_memory_limit, "--hide-welcome-screen", "--expect-data-soon"]
                if headless:
                    args.append("--headless")
                # A window is for looking at after the run: it outlives this process. A headless
                # viewer (tests, CI) dies with it.
                self._viewer_proc = start_viewer(args, host, p, detach=not headless)
                self._viewer_pid = self._viewer_proc.pid
            self.grpc_url = self.url = f"rerun+http://{host}:{p}/proxy"
            rec.set_sinks(rr.GrpcSink(self.grpc_url))
        else:  # web
            gp = check_port_free(self.bind, grpc_port, "--grpc-port") if grpc_port else free_port(self.bind)
            wp = check_port_free(self.bind, web_port, "--web-port") if web_port else free_port(self.bind)
            if gp == wp:
                raise PortInUseError(f"--grpc-port and --web-port are both {gp}; they need two ports")
            server = rr.GrpcServerSink(bind_ip=self.bind, port=gp, server_memory_limit=server_memory_limit)
            rec.set_sinks(server)
            # server.uri echoes the requested port; build the URL ourselves.
            self.grpc_url = f"rerun+http://{host}:{gp}/proxy"
            if not _wait_port(host, gp, 5.0):
                raise PortInUseError(f"the Rerun gRPC server did not listen on {self.bind}:{gp} (port taken?)")
            # rr.serve_web_viewer listens on every interface; the CLI honours --bind. The child
            # dies with this process, even when it is SIGKILLed.
            self._web_proc = start_viewer(
                ["--serve-web", "--bind", self.bind, "--web-viewer-port", str(wp), self.grpc_url], host, wp,
                settle_s=0.2, what="the Rerun web viewer server", hint="use --rerun save instead",
            )
            self.url = f"http://{host}:{wp}/?url={quote(self.grpc_url, safe='')}"
            if open_browser:
                import webbrowser

                webbrowser.open(self.url)

    def set_wall_start_ns(self, ns: int) -> None:
        """Record the run's wall-clock start (ns since the Unix epoch) as the recording's start time."""
        self._check_open()
        self.rec.send_recording_start_time_nanos(int(ns))

    def _log_static(self, config_toml: str, metadata: dict[str, str]) -> None:
        rec = self.rec
        for i in range(self.n_joints):
            c = _JOINT_COLORS[i % len(_JOINT_COLORS)]
            spiky = "MinMax"  # keep spikes when many ticks share a pixel (the default averages them away)
            styles = {
                "s": rr.SeriesLines(names="s", colors=[_BLUE], widths=2.2, aggregation_policy=spiky),
                "theta": rr.SeriesLines(names="θ = ψs", colors=[_CYAN], widths=1.0, aggregation_policy=spiky),
                "omega": rr.SeriesLines(names=["+ω", "−ω"], colors=[_ENVELOPE, _ENVELOPE], widths=[1.0, 1.0]),
                "psi": rr.SeriesLines(names="ψ", colors=[_PURPLE], widths=1.5, aggregation_policy=spiky),
                "eps": rr.SeriesLines(names="ε", colors=[_GREEN], widths=1.5, aggregation_policy=spiky),
                "tau": rr.SeriesLines(names=f"τ{i}", colors=[c], widths=1.2, aggregation_policy=spiky),
                "q": rr.SeriesLines(names="q", colors=[c], widths=1.5),
                "q_ref": rr.SeriesLines(names="q_ref", colors=[_GREY], widths=1.0),
            }
            for name, style in styles.items():
                rec.log(joint_path(i, name), style, static=True)
        for path, label, color in zip(LOOP_PATHS, ("wake-up lateness", "compute", "state age"),
                                      (_RED, _BLUE, _BROWN), strict=True):
            rec.log(path, rr.SeriesLines(names=label, colors=[color], widths=1.0, aggregation_policy="MinMax"),
                    static=True)
        text = "```toml\n" + config_toml.rstrip() + "\n```\n" if config_toml.strip() else "(no config recorded)"
        rec.log(CONFIG_PATH, rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)
        info = {str(k): str(v) for k, v in metadata.items()}
        info["n_joints"] = str(self.n_joints)
        self.add_metadata("rtctrl", info)
        name = " ".join(v for v in (info.get("controller", ""), info.get("source", ""), info.get("mode", "")) if v)
        if name:
            rec.send_recording_name(f"rt-ctrl {name}")

    # -- writing -------------------------------------------------------------------

    def write_rows(self, rows: np.ndarray) -> None:
        """Append a batch of row_dtype rows; sent once min_batch rows or max_delay_s have piled up."""
        self._check_open()
        rows = schema.check_rows(rows, self.n_joints)
        if rows.size == 0:
            return
        if not self._buffered:
            self._buf_since = time.monotonic()
        if self._buffered == 0 and rows.size >= self.min_batch:
            self._send_rows(rows)
            return
        need = self._buffered + rows.size
        if need > len(self._buf):
            grown = np.zeros(max(need, 2 * len(self._buf)), dtype=self._dtype)
            grown[: self._buffered] = self._buf[: self._buffered]
            self._buf = grown
        # As bytes: a structured-array assignment costs about 4 times more.
        self._buf.view(np.uint8)[self._buffered * self._dtype.itemsize : need * self._dtype.itemsize] = (
            np.ascontiguousarray(rows).view(np.uint8))
        self._buffered = need
        if need >= self.min_batch or time.monotonic() - self._buf_since >= self.max_delay_s:
            self._flush_rows()

    def _flush_rows(self) -> None:
        """Send the buffered rows."""
        if self._buffered:
            rows, self._buffered = self._buf[: self._buffered].copy(), 0
            self._send_rows(rows)

    def _send_rows(self, rows: np.ndarray) -> None:
        """Send rows now: one record batch per max_chunk rows, one column (chunk) per entity."""
        names, schema_ = self._row_schema
        for k in range(0, rows.size, self.max_chunk):
            part = rows[k : k + self.max_chunk]
            count = part.size
            one = self._offsets(count, 1)
            ns = np.rint(np.asarray(part["t"], dtype=np.float64) * 1e9).astype(np.int64)
            cols: list[pa.Array] = [pa.array(ns.view("timedelta64[ns]"), pa.duration("ns")),
                                    pa.array(np.ascontiguousarray(part["tick"], dtype=np.int64), pa.int64())]

            def scalars(values: np.ndarray, offsets: pa.Array = one) -> pa.Array:
                return pa.ListArray.from_arrays(offsets, pa.array(values, pa.float64()))

            for i in range(self.n_joints):
                s = np.ascontiguousarray(part["s"][:, i])
                om = part["omega"][:, i]
                pm = np.empty(2 * count)
                pm[0::2] = om
                pm[1::2] = -om
                cols.append(scalars(s))
                cols.append(scalars(s * part["psi"][:, i]))
                cols.append(scalars(pm, self._offsets(count, 2)))
                cols.extend(scalars(np.ascontiguousarray(part[name][:, i])) for name in _PLAIN)
            cols.extend(scalars(part[field] * 1e-3) for field in _LOOP_FIELDS)
            self.rec.send_record_batch(pa.RecordBatch.from_arrays(cols, schema=schema_), index=[SIM_TIME, TICK])
            self.rows_written += int(count)
            self._remember(part["tick"], part["s"])
        if self._pending:
            self._resolve_marks(final=False)

    def _offsets(self, count: int, width: int) -> pa.Array:
        key = (count, width)
        off = self._offset_cache.get(key)
        if off is None:
            if len(self._offset_cache) > 64:
                self._offset_cache.clear()
            off = self._offset_cache[key] = pa.array(np.arange(0, count * width + 1, width, dtype=np.int32))
        return off

    def write_event(self, t: float, kind: str, joint: int = -1, detail: str = "", tick: int = 0) -> None:
        """Append one event: a text-log line on /events and a marker on the joint's s plot."""
        self.write_events([{"t": t, "kind": kind, "joint": joint, "detail": detail, "tick": tick}])

    def write_events(self, events: Iterable[dict[str, Any]]) -> None:
        """Append many events (dicts with t, kind, joint, detail, tick) in one text-log batch."""
        self._check_open()
        evs = list(events)
        if not evs:
            return
        t = np.array([float(e["t"]) for e in evs])
        tick = np.array([int(e.get("tick", 0)) for e in evs], dtype=np.int64)
        kinds = [str(e["kind"]) for e in evs]
        joints = [int(e.get("joint", -1)) for e in evs]
        details = [str(e.get("detail", "")) for e in evs]
        self.rec.send_columns(
            EVENTS_PATH, _time_columns(t, tick),
            rr.TextLog.columns(text=[event_text(k, j, d) for k, j, d in zip(kinds, joints, details, strict=True)],
                               level=[event_level(k, d) for k, d in zip(kinds, details, strict=True)]),
            strict=True,
        )
        self.events_written += len(evs)
        for tk, tt, k, j, d in zip(tick.tolist(), t.tolist(), kinds, joints, details, strict=True):
            if 0 <= j < self.n_joints:
                self._pending.append((tk, tt, k, j, d))
            elif j < 0 and event_level(k, d) == "ERROR":
                self._pending.extend((tk, tt, k, jj, "") for jj in range(self.n_joints))
        self._resolve_marks(final=False)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Record a named string map as a recording property (shown in the viewer)."""
        clean = {re.sub(r"\W", "_", str(k)) or "_": str(v) for k, v in data.items()}
        if clean:
            self.rec.send_property(name, rr.AnyValues(**clean))

    # -- event markers -------------------------------------------------------------

    def _remember(self, ticks: np.ndarray, s: np.ndarray) -> None:
        self._history.append((np.array(ticks, dtype=np.int64), np.array(s, dtype=np.float64)))
        self._history_rows += len(ticks)
        while len(self._history) > 1 and self._history_rows - len(self._history[0][0]) >= self._history_cap:
            self._history_rows -= len(self._history.popleft()[0])
        self._last_s = self._history[-1][1][-1].copy()

    def _s_at(self, tick: int, joint: int, detail: str) -> float | None:
        """s of joint at tick from the recent rows; None if that tick has not been written yet."""
        if not self._history or tick > int(self._history[-1][0][-1]):
            return None
        for ticks, s in reversed(self._history):
            if tick >= int(ticks[0]):
                k = int(np.searchsorted(ticks, tick))
                k = min(k, len(ticks) - 1)
                return float(s[k, joint])
        m = _S_IN_DETAIL.search(detail)
        if m:
            with contextlib.suppress(ValueError):
                return float(m.group(1))
        return 0.0

    def _resolve_marks(self, final: bool) -> None:
        """Send the markers whose tick has been written (all of them when final)."""
        ready: dict[str, list[tuple[int, float, float]]] = {}
        keep: list[tuple[int, float, str, int, str]] = []
        for tk, tt, kind, j, detail in self._pending:
            v = self._s_at(tk, j, detail)
            if v is None and final:
                m = _S_IN_DETAIL.search(detail)
                v = float(m.group(1)) if m else float(self._last_s[j])
            if v is None:
                keep.append((tk, tt, kind, j, detail))
                continue
            ready.setdefault(joint_path(j, "events/" + mark_slug(kind)), []).append((tk, tt, v))
        self._pending = keep
        for path, marks in ready.items():
            if path not in self._styled:
                label, color, shape, size = _MARKS.get(path.rsplit("/", 1)[1], _OTHER_MARK)
                self.rec.log(path, rr.SeriesPoints(names=label, colors=[color], markers=[shape],
                                                   marker_sizes=[size]), static=True)
                self._styled.add(path)
            tk = np.array([m[0] for m in marks], dtype=np.int64)
            tt = np.array([m[1] for m in marks])
            vals = np.array([m[2] for m in marks])
            self.rec.send_columns(path, _time_columns(tt, tk), rr.Scalars.columns(scalars=vals), strict=True)

    # -- ending --------------------------------------------------------------------

    def flush(self) -> None:
        """Send the buffered rows and block until everything has reached the sink (up to flush_timeout_s)."""
        self._check_open()
        self._flush_rows()
        self.rec.flush(timeout_sec=self.flush_timeout_s)

    def finish(self) -> None:
        """Send everything, the pending markers too, and flush; the sink stays open (a web sink keeps serving)."""
        self._check_open()
        self._flush_rows()
        if self._pending:
            self._resolve_marks(final=True)
        self.rec.flush(timeout_sec=self.flush_timeout_s)

    def serve(self, timeout: float | None = None, alive: Callable[[], bool] | None = None) -> None:
        """Web mode: keep the servers up until Ctrl-C, SIGTERM, stop(), timeout seconds (None: forever),
        the web viewer server exiting, or alive() turning False (checked a few times a second).

        The signal handlers only set a flag, and the loop sleeps in short steps, so a signal
        ends it within about 0.1 s; the caller's handlers are put back afterwards.
        """
        if self.mode != "web":
            return
        self._stop_serving = False

        def on_signal(_signum: int, _frame: object) -> None:
            self._stop_serving = True

        saved: dict[int, Any] = {}
        for sig in (signal.SIGINT, signal.SIGTERM):  # whatever handlers the caller has, these end serving
            with contextlib.suppress(ValueError):  # not the main thread: no handlers, stop() still works
                saved[sig] = signal.signal(sig, on_signal)
        deadline = None if timeout is None else time.monotonic() + float(timeout)
        try:
            self.finish()
            while not self._stop_serving:
                if deadline is not None and time.monotonic() >= deadline:
                    break
                if self._web_proc is not None and self._web_proc.poll() is not None:
                    break
                if alive is not None and not alive():
                    break
                time.sleep(0.1 if deadline is None else max(0.0, min(0.1, deadline - time.monotonic())))
        except KeyboardInterrupt:
            pass
        finally:
            for sig, handler in saved.items():
                with contextlib.suppress(ValueError, TypeError):
                    signal.signal(sig, handler)

    def stop(self) -> None:
        """End serve() (from another thread or a signal handler: it only sets a flag)."""
        self._stop_serving = True

    def close(self) -> None:
        """Send the pending markers, flush and disconnect (web mode: also stop the servers)."""
        if self._closed:
            return
        try:
            self.finish()
        finally:
            self._teardown()

    def _teardown(self) -> None:
        self._closed = True
        with contextlib.suppress(Exception):
            self.rec.disconnect()  # finishes the .rrd footer / drops the gRPC client or server
        proc, self._web_proc = self._web_proc, None
        if proc is not None:
            terminate(proc)

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError("RerunSink is closed")

    def __enter__(self) -> RerunSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def describe(self) -> str:
        """One line saying where the recording goes."""
        return {
            "save": f"Rerun recording: {self.url}",
            "connect": f"Rerun: streaming to {self.url}",
            "spawn": f"Rerun viewer: {self.url}",
            "web": f"Rerun web viewer: {self.url}",
        }[self.mode]


def make_sink(n_joints: int, config_toml: str = "", metadata: dict[str, str] | None = None,
              **options: Any) -> RerunSink:
    """Factory for the recorder's `sinks` hook ("telemetry.rerun_sink:make_sink", options).

    options are RerunSink's; announce=True prints the web viewer's URL on stderr once it serves.
    """
    return RerunSink(n_joints, config_toml, metadata, **options)


def sink_options(mode: str, rrd: str | os.PathLike | None = None, url: str | None = None,
                 **extra: Any) -> dict[str, Any]:
    """JSON-ready options for make_sink from the CLI's --rerun MODE, --rrd FILE, --connect URL."""
    opts: dict[str, Any] = {"mode": mode, **extra}
    if rrd is not None:
        opts["path"] = os.fspath(rrd)
    if url is not None:
        opts["url"] = url
    return opts


__all__: Sequence[str] = (
    "APPLICATION_ID", "DEFAULT_URL", "MODES", "PortInUseError", "RerunSink", "SIM_TIME", "TICK", "ViewerError",
    "blueprint", "check_display", "check_port_free", "event_level", "event_text", "joint_path", "make_sink",
    "sink_options",
)
