"""Rerun sink: telemetry rows and event records into a Rerun recording, with a ready blueprint.

The entity paths, timelines and layout are telemetry.blueprint's; starting viewers and servers is
telemetry.viewer's (both re-exported here). Rows are buffered and each batch goes out as one
Arrow record batch holding every row entity (`RecordingStream.send_record_batch`, which splits
it into one chunk per entity); styles are static. Event records (telemetry.events) become a
text-log line on /events, with a level from the record's fields, and a marker on the joint's
s plot at the s of their tick. A URDF robot in the metadata (`robot`, `robot_urdf`, `robot_joints`,
`robot_fixed`) is also drawn in 3D, measured and reference pose (telemetry.arm3d), with its
view in the blueprint; when it cannot be, a WARN line on /events says why and the plots stay.
Public rerun-sdk 0.46 API only. The sink uses its own
RecordingStream, never the global one, and never turns analytics on. Every server it starts
listens on `bind` (loopback by default).
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
import pyarrow as pa
import rerun as rr

from telemetry import arm3d, events, schema
from telemetry.blueprint import (
    CONFIG_PATH,
    ENVELOPE_RATIO,
    EVENTS_PATH,
    FLEET_LIMIT_PATH,
    LOOP_PATHS,
    SIM_TIME,
    TICK,
    blueprint,
    config_t_f,
    joint_path,
    robot_prefix,
    time_columns,
)
from telemetry.events import Event
from telemetry.viewer import (
    DEFAULT_URL,
    DEFAULT_VIEWER_PORT,
    PortInUseError,
    ViewerError,
    _host,
    _listens,
    _wait_port,
    check_display,
    check_port_free,
    check_server,
    die_with_parent,
    free_port,
    rerun_executable,
    start_viewer,
    stderr_tail,
    terminate,
)

MODES = ("save", "spawn", "connect", "web")
APPLICATION_ID = "rt-ctrl"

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

# Text-log levels by record (event_level), and the marker drawn on the joint's s plot.
_ERROR_RECORDS = (events.Fault, events.PlantNonfinite, events.Divergence)
_DEBUG_RECORDS = (events.LogStart, events.StreamEnd, events.Clock)
# kind -> (series name, colour, marker shape, size)
_MARKS: dict[str, tuple[str, tuple[int, int, int], str, float]] = {
    "singularity": ("singularity", _RED, "Cross", 6.0),
    "fault": ("fault", (120, 0, 0), "Asterisk", 7.0),
    "shift_start": ("shift start", _ORANGE, "Down", 5.0),
    "shift_end": ("shift end", _ORANGE, "Up", 5.0),
}
_OTHER_MARK = ("event", _GREY, "Circle", 4.0)


def event_level(ev: Event) -> str:
    """Text-log level of an event record: ERROR for a fault, a divergence, a lost producer or a singularity's
    onset; WARN for an overrun, a stalled producer, drops, bus rejections or loop overruns; DEBUG for bookkeeping."""
    if isinstance(ev, _ERROR_RECORDS) or (isinstance(ev, events.Singularity) and ev.start) \
            or (isinstance(ev, events.ProducerEnd) and not ev.stale):
        return "ERROR"
    if isinstance(ev, (events.Overrun, events.ProducerEnd)):
        return "WARN"
    if isinstance(ev, events.TelemetryDrop):
        return "WARN" if ev.dropped_rows or ev.dropped_events else "INFO"
    if isinstance(ev, events.BusCounters):
        bad = ev.seq_gaps or ev.foreign or ev.bus_errors or any(ev.rejected.values())
        return "WARN" if bad else "DEBUG"
    if isinstance(ev, events.LoopSummary):
        return "WARN" if ev.overruns or ev.stalls or ev.bus_errors else "DEBUG"
    if isinstance(ev, events.Note):  # kinds of older logs, by name
        k = ev.name.lower()
        if "fault" in k or "error" in k:
            return "ERROR"
        return "WARN" if any(w in k for w in ("watchdog", "stale", "stall", "overrun")) else "INFO"
    if isinstance(ev, _DEBUG_RECORDS):
        return "DEBUG"
    return "INFO"


def event_text(ev: Event) -> str:
    """One line for the events text log: 'kind (joint j): detail'."""
    where = f" (joint {ev.joint})" if ev.joint >= 0 else ""
    detail = ev.detail
    return f"{ev.kind}{where}: {detail}" if detail else f"{ev.kind}{where}"


def mark_slug(kind: str) -> str:
    """Last path element of an event's marker entity: the kind, or "other"."""
    return kind if kind in _MARKS else "other"


def _s_of(ev: Event) -> float | None:
    """The s a record carries (Shift, Singularity), else None."""
    return float(ev.s) if isinstance(ev, (events.Shift, events.Singularity)) else None


_PLAIN = ("psi", "eps", "tau", "q", "q_ref")
_LOOP_FIELDS = ("lateness_ns", "compute_ns", "state_age_ns")


def _row_schema(n: int, prefix: str = "", ratio: bool = False) -> tuple[list[str], pa.Schema]:
    """Entity paths of the row columns, in send order, and the record batch schema that carries them.

    Each column is a Scalars:scalars component, tagged with its entity path in the
    `rerun:*` field metadata that Chunk.from_record_batch reads. prefix: a fleet robot's; ratio:
    its max_i |s_i|/omega_i column last.
    """
    desc = next(iter(rr.Scalars.columns(scalars=np.zeros(1)))).component_descriptor()
    paths: list[str] = []
    for i in range(n):
        paths += [joint_path(i, "s", prefix), joint_path(i, "theta", prefix), joint_path(i, "omega", prefix)]
        paths += [joint_path(i, name, prefix) for name in _PLAIN]
    paths += [prefix + p for p in LOOP_PATHS]
    if ratio:
        paths.append(f"{prefix}/{ENVELOPE_RATIO}")
    tag = {b"rerun:archetype": str(desc.archetype).encode(), b"rerun:component": str(desc.component).encode(),
           b"rerun:component_type": str(desc.component_type).encode()}
    fields = [pa.field(SIM_TIME, pa.duration("ns"), nullable=False), pa.field(TICK, pa.int64(), nullable=False)]
    fields += [pa.field(f"{p}:{desc.component}", pa.list_(pa.float64()),
                        metadata={**tag, b"rerun:entity_path": p.encode()}) for p in paths]
    return paths, pa.schema(fields)


# ---------------------------------------------------------------------------------
# The output: one recording and where it goes


class RerunOutput:
    """One Rerun recording (its own RecordingStream) and where it goes: a .rrd file, a viewer, a URL, a web viewer.

    mode "save" writes path (.rrd); "spawn" starts a native viewer listening on bind:port
    (default 9876; a viewer already listening there is used as it is) and streams to it;
    "connect" streams to url (default DEFAULT_URL); "web" hosts a gRPC server on
    bind:grpc_port and a web viewer on bind:web_port (free ports when not given), both
    loopback by default, and `url` is the page to open. Raises ViewerError (one line)
    when the viewer or a server cannot start, PortInUseError when a port asked for is
    taken. A RerunSink opens its own; a telemetry.fleet_view.FleetView opens one for all
    its robots' sinks. earliest_start: set_start_ns keeps the earliest start (a fleet)
    instead of the last one. viewer: port, grpc_port, web_port, memory_limit,
    server_memory_limit, open_browser, headless (as RerunSink's).
    """

    def __init__(self, mode: str = "save", path: str | os.PathLike | None = None, url: str | None = None,
                 bind: str = "127.0.0.1", recording_id: str | None = None, application_id: str = APPLICATION_ID, *,
                 require_server: bool = True, flush_timeout_s: float = 10.0, earliest_start: bool = False,
                 **viewer: Any) -> None:
        if mode not in MODES:
            raise ValueError(f"unknown Rerun mode {mode!r} (one of {', '.join(MODES)})")
        if mode == "save" and path is None:
            raise ValueError("Rerun mode 'save' needs a path (.rrd)")
        self.mode = mode
        self.bind = bind
        self.path = os.fspath(path) if path is not None else None
        self.url = ""  # where to look: the .rrd path, the gRPC URL, or the web viewer page
        self.grpc_url = ""
        self.flush_timeout_s = float(flush_timeout_s)
        self.closed = False
        self.start_ns: int | None = None
        self._earliest = bool(earliest_start)
        self._web_proc: subprocess.Popen | None = None
        self._viewer_proc: subprocess.Popen | None = None
        self._viewer_pid: int | None = None
        self._require_server = require_server
        self._stop_serving = False  # a plain flag: set from signal handlers and other threads
        rid = str(recording_id) if recording_id is not None else uuid.uuid4().hex
        self.recording_id = rid
        self.rec = rr.RecordingStream(application_id, recording_id=rid)
        self.rec.set_log_tick_enabled(False)
        self.rec.set_log_time_enabled(False)
        try:
            self._open(url, **viewer)
        except BaseException:
            self.close()
            raise

    def _open(self, url: str | None, port: int | None = None, grpc_port: int | None = None,
              web_port: int | None = None, memory_limit: str = "75%", server_memory_limit: str = "1GiB",
              open_browser: bool = False, headless: bool = False) -> None:
        """Set the recording's sinks for the mode: the file, the viewer started or found, the servers."""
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

    def set_start_ns(self, ns: int) -> None:
        """The recording's wall-clock start (ns since the Unix epoch): the last call, or the earliest (a fleet)."""
        ns = int(ns)
        if self._earliest and self.start_ns is not None and ns >= self.start_ns:
            return
        self.start_ns = ns
        self.rec.send_recording_start_time_nanos(ns)

    def flush(self) -> None:
        """Block until everything sent has reached the sink (up to flush_timeout_s)."""
        self.rec.flush(timeout_sec=self.flush_timeout_s)

    def serve(self, timeout: float | None = None, alive: Callable[[], bool] | None = None) -> None:
        """Web mode: keep the servers up until stop(), timeout seconds (None: forever), the web viewer
        server exiting, alive() turning False (checked a few times a second), or KeyboardInterrupt."""
        if self.mode != "web":
            return
        self._stop_serving = False
        deadline = None if timeout is None else time.monotonic() + float(timeout)
        try:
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

    def stop(self) -> None:
        """End serve() (from another thread or a signal handler: it only sets a flag)."""
        self._stop_serving = True

    def close(self) -> None:
        """Disconnect (finishes the .rrd footer / drops the gRPC client or server) and stop the servers; idempotent."""
        self.closed = True
        with contextlib.suppress(Exception):
            self.rec.disconnect()
        proc, self._web_proc = self._web_proc, None
        if proc is not None:
            terminate(proc)

    def describe(self) -> str:
        """One line saying where the recording goes."""
        return {
            "save": f"Rerun recording: {self.url}",
            "connect": f"Rerun: streaming to {self.url}",
            "spawn": f"Rerun viewer: {self.url}",
            "web": f"Rerun web viewer: {self.url}",
        }[self.mode]


class _OnOutput:
    """What writes into a RerunOutput (a sink, a fleet view): where its recording goes is the output's."""

    output: RerunOutput
    mode = property(lambda self: self.output.mode, doc="save, spawn, connect or web")
    bind = property(lambda self: self.output.bind, doc="where servers and viewers listen")
    path = property(lambda self: self.output.path, doc="the .rrd file (save mode)")
    url = property(lambda self: self.output.url, doc="where to look: the .rrd path, the gRPC URL or the page")
    grpc_url = property(lambda self: self.output.grpc_url, doc="the gRPC URL (live modes)")
    recording_id = property(lambda self: self.output.recording_id, doc="the recording's id")

    def describe(self) -> str:
        """One line saying where the recording goes."""
        return self.output.describe()

    def finish(self) -> None:
        """Send everything and flush, leaving the recording open."""
        raise NotImplementedError

    def serve(self, timeout: float | None = None, alive: Callable[[], bool] | None = None) -> None:
        """Web mode: finish(), then keep the servers up until stop(), timeout seconds (None: forever), the web
        viewer server exiting, alive() turning False (checked a few times a second), or KeyboardInterrupt.

        Installs no signal handlers: a command that should end on SIGTERM passes
        alive=lambda: not stop.flag with its own rt_link.rt.StopFlag.
        """
        if self.mode != "web":
            return
        try:
            self.finish()
        except KeyboardInterrupt:
            return
        self.output.serve(timeout, alive)

    def stop(self) -> None:
        """End serve() (from another thread or a signal handler: it only sets a flag)."""
        self.output.stop()


# ---------------------------------------------------------------------------------
# The sink


class RerunSink(_OnOutput):
    """Writes telemetry rows and events to Rerun: a .rrd file, a spawned viewer, a gRPC URL or a web viewer.

    mode "save" writes path (.rrd); "spawn" starts a native viewer listening on bind:port
    (default 9876; a viewer already listening there is used as it is) and streams to it;
    "connect" streams to url (default DEFAULT_URL); "web" hosts a gRPC server on
    bind:grpc_port and a web viewer on bind:web_port (free ports when not given), both
    loopback by default, and `url` is the page to open (RerunOutput). Raises ViewerError (one line)
    when the viewer or a server cannot start, PortInUseError when a port asked for is
    taken. keep_serving (web mode): the owner (the recorder) keeps the servers up after
    the end, until SIGTERM/SIGINT. arm_hz: joint transforms of a URDF robot per second of
    sim time (0: every row); `arm` is its telemetry.arm3d.Arm3D (None without one) and
    `arm_note` what was substituted, missing or why there is no 3D view. Not thread-safe.

    A robot of a fleet (telemetry.fleet_view): `output` is the fleet's RerunOutput (the mode,
    path, url, ports and viewer options are then its own, not these) and `robot` its name; the
    entities go under robot_prefix(robot), plus its max_i |s_i|/omega_i and the fleet's 1.0 line;
    its metadata is the recording property `rtctrl_{robot}`; no blueprint (the fleet sends one);
    close() sends and flushes what is left but leaves the recording open.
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
        arm_hz: float = arm3d.DEFAULT_RATE_HZ,
        output: RerunOutput | None = None,
        robot: str | None = None,
    ) -> None:
        self.n_joints = schema._check_n(n_joints)
        self.robot = robot
        self.prefix = robot_prefix(robot) if robot is not None else ""
        self._owns = output is None
        if output is None:
            output = RerunOutput(mode, path, url, bind, recording_id, application_id, port=port, grpc_port=grpc_port,
                                 web_port=web_port, memory_limit=memory_limit,
                                 server_memory_limit=server_memory_limit, open_browser=open_browser,
                                 headless=headless, require_server=require_server, flush_timeout_s=flush_timeout_s)
        elif output.closed:
            raise ValueError("the Rerun recording is closed")
        self.output = output
        self.rec = output.rec
        self.rows_written = 0
        self.events_written = 0
        self.flush_timeout_s = float(flush_timeout_s)
        self.keep_serving = bool(keep_serving) and self.mode == "web"
        # Each send has a fixed cost whatever its length, so rows are sent in batches:
        # big ones to a file, about 10 per second to a live viewer.
        live = self.mode != "save"
        self.min_batch = max(int(min_batch if min_batch is not None else (500 if live else 4096)), 1)
        self.max_delay_s = float(max_delay_s if max_delay_s is not None else (0.1 if live else 1.0))
        self.max_chunk = max(int(max_chunk), 1)
        self._dtype = schema.row_dtype(self.n_joints)
        self._buf = np.zeros(self.min_batch, dtype=self._dtype)
        self._buffered = 0
        self._buf_since = 0.0
        self._offset_cache: dict[tuple[int, int], pa.Array] = {}
        self._closed = False
        self._styled: set[str] = set()
        self._pending: list[tuple[int, float, str, int, float | None]] = []  # tick, t, kind, joint, the record's s
        self._history: deque[tuple[np.ndarray, np.ndarray]] = deque()  # (ticks, s) of recent batches
        self._history_rows = 0
        self._history_cap = max(int(history_rows), 1)
        self._last_s = np.zeros(self.n_joints)
        self._quiet = quiet
        self._row_schema = _row_schema(self.n_joints, self.prefix, ratio=robot is not None)
        self.arm: arm3d.Arm3D | None = None
        self.arm_note = ""
        try:
            meta = metadata or {}
            self.arm, self.arm_note = arm3d.open_arm(self.rec, meta, self.n_joints, rate_hz=arm_hz,
                                                     prefix=self.prefix)
            if send_blueprint and robot is None:
                bp = blueprint(self.n_joints, config_t_f(config_toml), window_s,
                               arm_reach_m=self.arm.reach_m if self.arm is not None else None)
                self.rec.send_blueprint(bp, make_active=True, make_default=True)
            self._log_static(config_toml, meta)
            if self.arm_note and self.arm is not None:  # what was substituted or missing
                self._arm_note(self.arm_note, "INFO")
            elif self.arm_note:
                self._arm_note(f"no 3D view: {self.arm_note}", "WARN")
            with contextlib.suppress(KeyError, TypeError, ValueError):
                self.set_wall_start_ns(int(meta["wall_start_ns"]))
        except BaseException:
            self._teardown()
            raise
        if announce and self.mode == "web":
            print(f"rt-ctrl: {self.describe()}", file=sys.stderr, flush=True)

    # -- where it goes (the output's) ----------------------------------------------

    @property
    def _web_proc(self) -> subprocess.Popen | None:
        return self.output._web_proc

    @property
    def _viewer_pid(self) -> int | None:
        return self.output._viewer_pid

    # -- setup ---------------------------------------------------------------------

    def set_wall_start_ns(self, ns: int) -> None:
        """Record the run's wall-clock start (ns since the Unix epoch) as the recording's start time
        (a fleet's: the earliest of its robots')."""
        self._check_open()
        self.output.set_start_ns(ns)

    def _log_static(self, config_toml: str, metadata: dict[str, str]) -> None:
        rec, pre = self.rec, self.prefix
        for i in range(self.n_joints):
            c = _JOINT_COLORS[i % len(_JOINT_COLORS)]
            spiky = "MinMax"  # keep spikes when many ticks share a pixel (the default averages them away)
            styles = {
                "s": rr.SeriesLines(names="s", colors=[_BLUE], widths=2.2, aggregation_policy=spiky),
                "theta": rr.SeriesLines(names="θ = ψs", colors=[_CYAN], widths=1.0, aggregation_policy=spiky),
                "omega": rr.SeriesLines(names=["+ω", "−ω"], colors=[_ENVELOPE, _ENVELOPE], widths=[1.0, 1.0]),
                # a fleet robot shows all its joints' ψ in one plot: a colour and name per joint
                "psi": rr.SeriesLines(names=f"ψ{i}" if pre else "ψ", colors=[c if pre else _PURPLE], widths=1.5,
                                      aggregation_policy=spiky),
                "eps": rr.SeriesLines(names="ε", colors=[_GREEN], widths=1.5, aggregation_policy=spiky),
                "tau": rr.SeriesLines(names=f"τ{i}", colors=[c], widths=1.2, aggregation_policy=spiky),
                "q": rr.SeriesLines(names="q", colors=[c], widths=1.5),
                "q_ref": rr.SeriesLines(names="q_ref", colors=[_GREY], widths=1.0),
            }
            for name, style in styles.items():
                rec.log(joint_path(i, name, pre), style, static=True)
        for path, label, color in zip(LOOP_PATHS, ("wake-up lateness", "compute", "state age"),
                                      (_RED, _BLUE, _BROWN), strict=True):
            rec.log(pre + path, rr.SeriesLines(names=label, colors=[color], widths=1.0, aggregation_policy="MinMax"),
                    static=True)
        text = "```toml\n" + config_toml.rstrip() + "\n```\n" if config_toml.strip() else "(no config recorded)"
        rec.log(pre + CONFIG_PATH, rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)
        info = {str(k): str(v) for k, v in metadata.items()}
        info["n_joints"] = str(self.n_joints)
        if self.arm is not None:
            info["arm3d"] = str(self.arm.urdf)
        elif self.arm_note:
            info["arm3d"] = f"none: {self.arm_note}"
        if self.robot is not None:  # a fleet: one property per robot; the fleet names the recording
            self.add_metadata(f"rtctrl_{self.robot}", info)
            return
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
            if self.robot is not None:  # a fleet robot: max_i |s_i|/omega_i (the audit's envelope check, eq. 17)
                with np.errstate(divide="ignore", invalid="ignore"):
                    cols.append(scalars(np.max(np.abs(part["s"]) / part["omega"], axis=1)))
            self.rec.send_record_batch(pa.RecordBatch.from_arrays(cols, schema=schema_), index=[SIM_TIME, TICK])
            if self.robot is not None:  # the fleet overview's 1.0 line spans every robot's time
                ends = np.array([0, count - 1])
                self.rec.send_columns(FLEET_LIMIT_PATH, time_columns(part["t"][ends], part["tick"][ends]),
                                      rr.Scalars.columns(scalars=np.ones(2)), strict=True)
            self.rows_written += int(count)
            if self.arm is not None:
                self._arm_do(self.arm.write, part)
            self._remember(part["tick"], part["s"])
        if self._pending:
            self._resolve_marks(final=False)

    def _arm_do(self, fn: Callable[..., None], *args: Any) -> None:
        """Run an Arm3D step; an error ends the 3D view (with a WARN line), never the run."""
        try:
            fn(*args)
        except Exception as exc:
            self.arm, self.arm_note = None, f"3D view stopped: {type(exc).__name__}: {exc}"
            self._arm_note(self.arm_note, "WARN")

    def _arm_note(self, text: str, level: str) -> None:
        """A line about the 3D view on /events at the run's start (tick 0), and on stderr unless quiet."""
        self.rec.send_columns(self.prefix + EVENTS_PATH, time_columns(np.zeros(1), np.zeros(1, dtype=np.int64)),
                              rr.TextLog.columns(text=[f"arm3d: {text}"], level=[level]))
        if not self._quiet:
            print(f"rt-ctrl: Rerun: {text}", file=sys.stderr, flush=True)

    def _offsets(self, count: int, width: int) -> pa.Array:
        key = (count, width)
        off = self._offset_cache.get(key)
        if off is None:
            if len(self._offset_cache) > 64:
                self._offset_cache.clear()
            off = self._offset_cache[key] = pa.array(np.arange(0, count * width + 1, width, dtype=np.int32))
        return off

    def write_event(self, ev: Event) -> None:
        """Append one event record: a text-log line on /events and a marker on the joint's s plot."""
        self.write_events([ev])

    def write_events(self, evs: Iterable[Event]) -> None:
        """Append many event records (telemetry.events) in one text-log batch."""
        self._check_open()
        evs = list(evs)
        if not evs:
            return
        bad = next((e for e in evs if not isinstance(e, Event)), None)
        if bad is not None:
            raise TypeError(f"write_events takes telemetry.events records, not {type(bad).__name__}")
        t = np.array([float(e.t) for e in evs])
        tick = np.array([int(e.tick) for e in evs], dtype=np.int64)
        levels = [event_level(e) for e in evs]
        self.rec.send_columns(self.prefix + EVENTS_PATH, time_columns(t, tick),
                              rr.TextLog.columns(text=[event_text(e) for e in evs], level=levels), strict=True)
        self.events_written += len(evs)
        for e, level in zip(evs, levels, strict=True):
            j = int(e.joint)
            if 0 <= j < self.n_joints:
                self._pending.append((int(e.tick), float(e.t), e.kind, j, _s_of(e)))
            elif j < 0 and level == "ERROR":  # a fault of the whole run: a marker on every joint
                self._pending.extend((int(e.tick), float(e.t), e.kind, jj, None) for jj in range(self.n_joints))
        self._resolve_marks(final=False)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Record a named string map as a recording property (shown in the viewer)."""
        clean = {"".join(c if c.isalnum() or c == "_" else "_" for c in str(k)) or "_": str(v)
                 for k, v in data.items()}
        if clean:
            self.rec.send_property(name, rr.AnyValues(**clean))

    # -- event markers -------------------------------------------------------------

    def _remember(self, ticks: np.ndarray, s: np.ndarray) -> None:
        self._history.append((np.array(ticks, dtype=np.int64), np.array(s, dtype=np.float64)))
        self._history_rows += len(ticks)
        while len(self._history) > 1 and self._history_rows - len(self._history[0][0]) >= self._history_cap:
            self._history_rows -= len(self._history.popleft()[0])
        self._last_s = self._history[-1][1][-1].copy()

    def _s_at(self, tick: int, joint: int, s_ev: float | None) -> float | None:
        """s of joint at tick from the recent rows; None if that tick has not been written yet. A tick
        older than the rows kept: the s the record carries (Shift, Singularity), else 0."""
        if not self._history or tick > int(self._history[-1][0][-1]):
            return None
        for ticks, s in reversed(self._history):
            if tick >= int(ticks[0]):
                k = int(np.searchsorted(ticks, tick))
                k = min(k, len(ticks) - 1)
                return float(s[k, joint])
        return 0.0 if s_ev is None else s_ev

    def _resolve_marks(self, final: bool) -> None:
        """Send the markers whose tick has been written (all of them when final: at the record's s, else the
        last row's)."""
        ready: dict[str, list[tuple[int, float, float]]] = {}
        keep: list[tuple[int, float, str, int, float | None]] = []
        for tk, tt, kind, j, s_ev in self._pending:
            v = self._s_at(tk, j, s_ev)
            if v is None and final:
                v = float(self._last_s[j]) if s_ev is None else s_ev
            if v is None:
                keep.append((tk, tt, kind, j, s_ev))
                continue
            ready.setdefault(joint_path(j, "events/" + mark_slug(kind), self.prefix), []).append((tk, tt, v))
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
            self.rec.send_columns(path, time_columns(tt, tk), rr.Scalars.columns(scalars=vals), strict=True)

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
        if self.arm is not None:
            self._arm_do(self.arm.finish)
        if self._pending:
            self._resolve_marks(final=True)
        self.rec.flush(timeout_sec=self.flush_timeout_s)

    def close(self) -> None:
        """Send the pending markers, flush and disconnect (web mode: also stop the servers); a fleet robot's
        sink leaves the recording open."""
        if self._closed:
            return
        try:
            if not self.output.closed:
                self.finish()
        finally:
            self._teardown()

    def _teardown(self) -> None:
        self._closed = True
        if self._owns:
            self.output.close()

    def _check_open(self) -> None:
        if self._closed or self.output.closed:
            raise ValueError("RerunSink is closed")

    def __enter__(self) -> RerunSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

def sink_options(mode: str, rrd: str | os.PathLike | None = None, url: str | None = None,
                 **extra: Any) -> dict[str, Any]:
    """JSON-ready options of a SinkSpec("rerun", ...) from the CLI's --rerun MODE, --rrd FILE, --connect URL."""
    opts: dict[str, Any] = {"mode": mode, **extra}
    if rrd is not None:
        opts["path"] = os.fspath(rrd)
    if url is not None:
        opts["url"] = url
    return opts


__all__: Sequence[str] = (
    "APPLICATION_ID", "CONFIG_PATH", "DEFAULT_URL", "DEFAULT_VIEWER_PORT", "EVENTS_PATH", "LOOP_PATHS", "MODES",
    "PortInUseError", "RerunOutput", "RerunSink", "SIM_TIME", "TICK", "ViewerError", "blueprint", "check_display",
    "check_port_free", "check_server", "config_t_f", "die_with_parent", "event_level", "event_text", "free_port",
    "joint_path", "mark_slug", "rerun_executable", "sink_options", "start_viewer", "stderr_tail", "terminate",
)
