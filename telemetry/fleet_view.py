"""One Rerun recording for a fleet: every robot side by side, each under /robot/{name}/...

A FleetView owns one RecordingStream and where it goes (telemetry.rerun_sink.RerunOutput: save,
spawn, connect, web, the same start-up code as a single robot's sink). `view.sink(robot, ...)`
returns that robot's sink, a telemetry.rerun_sink.RerunSink writing the single sink's entities
under telemetry.blueprint.robot_prefix(robot), in the same batches (one record batch per batch of
rows, no per-tick log calls), plus its max_i |s_i|/omega_i on /robot/{name}/envelope_ratio. Robots
join at any time, with any joint count; the fleet blueprint (telemetry.blueprint.fleet_blueprint)
is sent again each time one joins. Closing a robot's sink flushes it and leaves the recording
open; `view.close()` ends it.

Each robot's rows keep their own timelines: sim_time is the time since that robot's run began,
so robots started at different wall times line up by their own start, not by the wall clock.
The recording's start time is the earliest robot's wall start.
"""

from __future__ import annotations

import os
import sys
import threading
from typing import Any

import rerun as rr

from telemetry.blueprint import ENVELOPE_RATIO, FLEET_LIMIT_PATH, FleetRobot, fleet_blueprint, robot_prefix
from telemetry.rerun_sink import _JOINT_COLORS, APPLICATION_ID, RerunOutput, RerunSink, _OnOutput

__all__ = ["FleetView"]

_LIMIT_COLOR = (90, 90, 90)


class FleetView(_OnOutput):
    """One Rerun recording for many robots; `sink(robot, ...)` gives each robot its Sink.

    Parameters
    ----------
    mode : str
        "save" (rrd: the .rrd file), "spawn" (a native viewer on bind:port), "connect" (url),
        "web" (a gRPC server and a web viewer on bind; `url` is the page to open).
    rrd : path, optional
        The .rrd file of mode "save".
    url : str, optional
        The viewer or server of mode "connect" (default telemetry.viewer.DEFAULT_URL).
    bind : str
        Where servers and viewers listen (loopback by default).
    application_id, recording_id : str
        The recording's identity (recording_id: a fresh one when None).
    name : str
        The recording's name in the viewer ("rt-ctrl fleet" by default).
    window_s : float, optional
        Show only the last window_s seconds of sim_time (a live view); None: the whole run.
    output_options
        Keyword options of RerunOutput (port, grpc_port, web_port, headless, open_browser,
        memory_limit, server_memory_limit, require_server, flush_timeout_s).

    Each robot's sink is used from one thread; different robots' sinks may be used from
    different threads (the RecordingStream is thread-safe), and sink()/close() take a lock.
    Raises ViewerError / PortInUseError as the single sink does.
    """

    def __init__(self, mode: str = "save", rrd: str | os.PathLike | None = None, url: str | None = None, *,
                 bind: str = "127.0.0.1", application_id: str = APPLICATION_ID, recording_id: str | None = None,
                 name: str = "rt-ctrl fleet", window_s: float | None = None, announce: bool = False,
                 **output_options: Any) -> None:
        self.output = RerunOutput(mode, rrd, url, bind, recording_id, application_id, earliest_start=True,
                                  **output_options)
        self.window_s = window_s
        self._lock = threading.Lock()
        self._robots: dict[str, FleetRobot] = {}
        self._sinks: dict[str, RerunSink] = {}
        self.rec.send_recording_name(name)
        self.rec.log(FLEET_LIMIT_PATH, rr.SeriesLines(names="1 (|s| = ω)", colors=[_LIMIT_COLOR], widths=1.0),
                     static=True)
        if announce and mode == "web":
            print(f"rt-ctrl: {self.describe()}", file=sys.stderr, flush=True)

    @property
    def rec(self) -> rr.RecordingStream:
        return self.output.rec

    @property
    def robots(self) -> list[str]:
        """The robots that joined, in joining order."""
        return list(self._robots)

    def sink(self, robot: str, n_joints: int, config_toml: str = "", metadata: dict[str, str] | None = None,
             **sink_options: Any) -> RerunSink:
        """The Sink of one robot (write_rows, write_event(s), set_wall_start_ns, close), under /robot/{robot}.

        sink_options go to RerunSink (min_batch, max_delay_s, max_chunk, history_rows, arm_hz,
        flush_timeout_s, quiet). A robot's name is a key chunk (bus.robot); it is escaped for the
        entity paths. Raises ValueError for a robot whose sink is still open, or after close().
        The fleet blueprint is sent again with the new robot in it.
        """
        prefix = robot_prefix(robot)
        with self._lock:
            if self.output.closed:
                raise ValueError("the fleet view is closed")
            old = self._sinks.get(robot)
            if old is not None and not old._closed:
                raise ValueError(f"robot {robot!r} is already in the fleet view (its sink is open)")
            for k in ("mode", "path", "url", "output", "robot", "send_blueprint"):
                if k in sink_options:
                    raise TypeError(f"FleetView.sink() takes no {k!r}: the fleet's recording has it")
            sink = RerunSink(n_joints, config_toml, metadata, output=self.output, robot=robot, **sink_options)
            k = list(self._robots).index(robot) if robot in self._robots else len(self._robots)
            self.rec.log(f"{prefix}/{ENVELOPE_RATIO}",
                         rr.SeriesLines(names=robot, colors=[_JOINT_COLORS[k % len(_JOINT_COLORS)]], widths=1.5,
                                        aggregation_policy="MinMax"), static=True)
            self._sinks[robot] = sink
            self._robots[robot] = FleetRobot(robot, sink.n_joints,
                                             sink.arm.reach_m if sink.arm is not None else None)
            self.send_blueprint()
            return sink

    def send_blueprint(self) -> None:
        """Send the fleet blueprint of the robots so far (active and default)."""
        if self._robots:
            self.rec.send_blueprint(fleet_blueprint(list(self._robots.values()), self.window_s), make_active=True,
                                    make_default=True)

    def finish(self) -> None:
        """Send every open robot's buffered rows and pending markers, and flush the recording (it stays open)."""
        for s in list(self._sinks.values()):
            if not s._closed:
                s.finish()
        self.output.flush()

    flush = finish

    def close(self) -> None:
        """Close every robot's sink and end the recording (the .rrd footer; web mode: stop the servers)."""
        with self._lock:
            if self.output.closed:
                return
            errors: list[BaseException] = []
            for s in self._sinks.values():  # one robot's failure does not keep the others' rows out
                try:
                    s.close()
                except Exception as exc:
                    errors.append(exc)
            self.output.close()
            if errors:
                raise errors[0]

    def __enter__(self) -> FleetView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
