"""Replay an rt-ctrl MCAP log into Rerun (same entity paths, timelines and blueprint as the live sink).

Several logs, one per robot, replay into one fleet recording (replay_fleet: telemetry.fleet_view).

A log of a URDF robot (its `robot*` metadata) replays with the arm in 3D, the URDF looked for in
this machine's example-robot-data when the log's path is not here (telemetry.arm3d); the summary
says which file was used, or why there is no 3D view.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from telemetry.fleet_view import FleetView
from telemetry.mcap_read import LogError, RunLog, log_robot, read_log
from telemetry.rerun_sink import MODES, RerunSink
from telemetry.viewer import ViewerError, _host, free_port, start_viewer, terminate

__all__ = ["LogError", "ViewerError", "ViewerUnavailableError", "default_rrd_path", "fleet_names", "log_robot",
           "render_png", "replay", "replay_fleet", "replay_log"]


class ViewerUnavailableError(ViewerError):
    """The headless viewer could not start here (no graphics adapter, no binary)."""


def default_rrd_path(mcap_path: str | os.PathLike) -> Path:
    """FILE.mcap -> FILE.rrd beside it."""
    return Path(mcap_path).with_suffix(".rrd")


def replay(
    mcap_path: str | os.PathLike,
    mode: str = "save",
    rrd: str | os.PathLike | None = None,
    url: str | None = None,
    *,
    bind: str = "127.0.0.1",
    batch: int = 8192,
    wait: bool | float | Callable[[], bool] | None = None,
    on_ready: Callable[[dict[str, Any]], None] | None = None,
    **sink_options: Any,
) -> dict[str, Any]:
    """Read mcap_path (recovering a truncated or damaged file) and send it to Rerun; returns a summary dict.

    mode "save" writes rrd (default FILE.rrd), "spawn" opens a viewer, "connect" streams
    to url, "web" serves a web viewer on bind; the servers live in this process, so
    wait (default: True for web) blocks until Ctrl-C (KeyboardInterrupt; no signal handler is
    installed: a caller that should end on SIGTERM passes a callable), for wait seconds when it
    is a number, or while wait() returns True when it is a callable (checked a few times a
    second). sink_options go to RerunSink (e.g. grpc_port, web_port for "web"; port for
    "spawn"). Raises LogError for an unreadable, empty or foreign file;
    ConnectionError when nothing listens at url; ViewerError (one line) when the viewer
    or a server cannot start, PortInUseError (a ViewerError) for a port in use. Only regular files are
    read: a FIFO, a device or a directory is a LogError before anything is read or started.
    on_ready(summary) is called before blocking (to print the web viewer's URL).
    """
    if mode not in MODES:
        raise ValueError(f"unknown Rerun mode {mode!r} (one of {', '.join(MODES)})")
    log = read_log(mcap_path)
    return replay_log(log, mode, rrd=rrd, url=url, bind=bind, batch=batch, wait=wait, on_ready=on_ready,
                      **sink_options)


def replay_log(
    log: RunLog,
    mode: str = "save",
    rrd: str | os.PathLike | None = None,
    url: str | None = None,
    *,
    on_ready: Callable[[dict[str, Any]], None] | None = None,
    bind: str = "127.0.0.1",
    batch: int = 8192,
    wait: bool | float | Callable[[], bool] | None = None,
    **sink_options: Any,
) -> dict[str, Any]:
    """Send an already read RunLog to Rerun; see replay()."""
    if mode == "save":
        rrd = default_rrd_path(log.path) if rrd is None else rrd
        sink_options["path"] = rrd
    if url is not None:
        sink_options["url"] = url
    sink = RerunSink(_n_joints(log), log.config_toml, _metadata(log), mode=mode, bind=bind, min_batch=batch,
                     max_chunk=batch, **sink_options)
    try:
        _send(log, sink, batch)
        if mode == "web" and wait is not False:
            if on_ready is not None:
                on_ready(summary(log, sink))
            _serve(sink, wait)
    finally:
        sink.close()
    return summary(log, sink)


def _n_joints(log: RunLog) -> int:
    return log.n_joints or (log.rows.dtype["q"].shape[0] if log.rows.dtype["q"].shape else 1)


def _metadata(log: RunLog) -> dict[str, str]:
    """The sink's metadata of a replay: the log's, what it replays, and whether it was cut or damaged."""
    metadata = dict(log.info)
    metadata["replay_of"] = os.path.basename(log.path)
    if log.truncated:
        metadata["truncated"] = log.truncation_detail or "yes"
    if log.damaged:
        metadata["damaged"] = log.damage_detail
    return metadata


def _send(log: RunLog, sink: RerunSink, batch: int) -> None:
    """Event records first (their markers wait for the rows of their tick, which come next), then the rows."""
    sink.write_events(log.events)
    rows = log.rows
    for k in range(0, len(rows), batch):
        sink.write_rows(rows[k : k + batch])
    sink.flush()


def _serve(server: RerunSink | FleetView, wait: bool | float | Callable[[], bool] | None) -> None:
    if callable(wait):
        server.serve(alive=wait)
    else:
        server.serve(None if wait is None or wait is True else float(wait))


def fleet_names(logs: Sequence[RunLog]) -> list[str]:
    """One robot name per log: log_robot(log), else the file's stem; a name two logs share gives way to
    their stems, and a stem already taken gets -2, -3, ..."""
    names = [log_robot(log) or Path(log.path).stem for log in logs]
    shared = {n for n in names if names.count(n) > 1}
    names = [Path(log.path).stem if n in shared else n for n, log in zip(names, logs, strict=True)]
    out: list[str] = []
    for n in names:
        name, k = n or "robot", 1
        while name in out:
            k += 1
            name = f"{n}-{k}"
        out.append(name)
    return out


def replay_fleet(
    files: Sequence[str | os.PathLike],
    mode: str = "save",
    rrd: str | os.PathLike | None = None,
    url: str | None = None,
    *,
    names: Sequence[str] | None = None,
    bind: str = "127.0.0.1",
    batch: int = 8192,
    wait: bool | float | Callable[[], bool] | None = None,
    on_ready: Callable[[dict[str, Any]], None] | None = None,
    **view_options: Any,
) -> dict[str, Any]:
    """Replay several MCAP logs, one robot each, into ONE Rerun recording with the fleet blueprint.

    Each log's robot is named by fleet_names (its metadata or config, else the file's stem)
    unless names gives them; its entities go under /robot/{name}/... (telemetry.fleet_view).
    mode, url, bind, wait and on_ready as replay(); "save" writes rrd (default: fleet.rrd beside
    the first log). view_options go to FleetView (grpc_port, web_port, port, headless, ...).
    Every log is read before anything starts: LogError (one line, naming the file) for an
    unreadable one. Returns {"mode", "output", "recording_id", "robots": [per log: replay()'s
    summary and "robot"], "message"}.
    """
    if mode not in MODES:
        raise ValueError(f"unknown Rerun mode {mode!r} (one of {', '.join(MODES)})")
    if not files:
        raise ValueError("replay_fleet needs at least one log")
    logs = [read_log(f) for f in files]
    robots = list(names) if names is not None else fleet_names(logs)
    if len(robots) != len(logs) or len(set(robots)) != len(robots):
        raise ValueError(f"replay_fleet: {len(logs)} logs need {len(logs)} distinct robot names, not {robots}")
    if mode == "save" and rrd is None:
        rrd = Path(files[0]).with_name("fleet.rrd")
    view = FleetView(mode, rrd, url, bind=bind, **view_options)
    done: list[dict[str, Any]] = []

    def report() -> dict[str, Any]:
        lines = [f"{r['robot']}: {r['message']}" for r in done]
        return {"mode": view.mode, "output": view.url, "recording_id": view.recording_id, "robots": list(done),
                "message": "\n".join([*lines, f"{len(done)} robots -> {view.describe()}"])}

    try:
        for robot, log in zip(robots, logs, strict=True):
            sink = view.sink(robot, _n_joints(log), log.config_toml, _metadata(log), min_batch=batch,
                             max_chunk=batch)
            _send(log, sink, batch)
            sink.close()
            done.append({"robot": robot, **summary(log, sink)})
        view.flush()
        if mode == "web" and wait is not False:
            if on_ready is not None:
                on_ready(report())
            _serve(view, wait)
    finally:
        view.close()
    return report()


def summary(log: RunLog, sink: RerunSink) -> dict[str, Any]:
    """What was replayed, and where it went."""
    rows = log.rows
    duration = float(rows["t"][-1] - rows["t"][0]) if len(rows) else 0.0
    out: dict[str, Any] = {
        "path": log.path,
        "mode": sink.mode,
        "output": sink.url,
        "rows": int(len(rows)),
        "events": len(log.events),
        "n_joints": sink.n_joints,
        "duration_s": duration,
        "truncated": bool(log.truncated),
        "truncation_detail": log.truncation_detail,
        "damaged": bool(log.damaged),
        "damage_detail": log.damage_detail,
        "bytes_read": int(log.bytes_read),
        "file_size": int(log.file_size),
        "recording_id": sink.recording_id,
    }
    if log.truncated or log.damaged:
        what = "; ".join([f"truncated log ({log.truncation_detail})"] * log.truncated
                         + [f"damaged log ({log.damage_detail})"] * log.damaged)
        out["message"] = (f"{log.path}: {what}; recovered {len(rows)} rows ({duration:.3f} s) and "
                          f"{len(log.events)} events from {log.bytes_read - log.bytes_lost} of {log.file_size} bytes")
    else:
        out["message"] = f"{log.path}: {len(rows)} rows ({duration:.3f} s), {len(log.events)} events"
    out["message"] += f" -> {sink.describe()}"
    # A URDF robot: the file its 3D view was built from, or why there is none (the plots are there either way)
    out["arm3d"] = str(sink.arm.urdf) if sink.arm is not None else ""
    out["arm3d_note"] = sink.arm_note
    if sink.arm_note:
        out["message"] += f" ({'3D view: ' if sink.arm is not None else 'no 3D view: '}{sink.arm_note})"
    return out


def render_png(
    rrd: str | os.PathLike,
    png: str | os.PathLike,
    *,
    size: tuple[int, int] = (1600, 1000),
    bind: str = "127.0.0.1",
    timeout_s: float = 60.0,
    settle_s: float = 1.0,
) -> dict[str, Any]:
    """Render rrd with its blueprint in a headless viewer on bind into png; returns what the viewer reported.

    Unlike `rerun FILE.rrd --headless --screenshot-to`, which shoots before the lazily
    fetched chunks have arrived, this waits until two screenshots settle_s apart agree.
    The result has "views" (name -> list of warnings/errors) and "seconds". Raises
    ViewerUnavailableError when the viewer cannot start (e.g. no Vulkan adapter: install
    mesa-vulkan-drivers).
    """
    import rerun as rr

    src = Path(rrd).resolve()
    if not src.is_file():
        raise FileNotFoundError(f"{src}: no such .rrd file")
    port = free_port(bind)
    w, h = size
    args = ["--headless", "--hide-welcome-screen", "--bind", bind, "--port", str(port),
            "--window-size", f"{int(w)}x{int(h)}"]
    t0 = time.monotonic()
    try:
        proc = start_viewer(args, _host(bind), port, timeout=min(timeout_s, 30.0), what="the headless Rerun viewer",
                            hint="install mesa-vulkan-drivers for a software Vulkan adapter")
    except ViewerError as exc:
        raise ViewerUnavailableError(str(exc)) from None
    try:
        client = rr.Viewer.connect(f"rerun+http://{_host(bind)}:{port}/proxy")
        client.open(str(src))
        deadline = t0 + timeout_s
        state = client.get_state()
        while state.loading or not any(r.timelines for r in state.recordings):
            if time.monotonic() > deadline:
                raise TimeoutError(f"{src}: still loading after {timeout_s:g} s")
            time.sleep(0.1)
            state = client.get_state()
        prev = b""
        while True:
            time.sleep(settle_s)
            shot = client.take_screenshot()
            if shot and shot == prev:
                break
            if time.monotonic() > deadline:
                break  # keep the newest picture
            prev = shot
        Path(png).parent.mkdir(parents=True, exist_ok=True)
        Path(png).write_bytes(shot)
        state = client.get_state()
        views = {v.name: [f"{r.severity}: {r.summary}" for r in v.reports] for v in state.views}
        return {"png": os.fspath(png), "views": views, "seconds": time.monotonic() - t0}
    finally:
        terminate(proc)
