"""Replay an rt-ctrl MCAP log into Rerun (same entity paths, timelines and blueprint as the live sink)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from telemetry.mcap_read import LogError, RunLog, read_log
from telemetry.rerun_sink import MODES, RerunSink

__all__ = ["LogError", "default_rrd_path", "replay", "replay_log"]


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
    wait: bool = False,
    **sink_options: Any,
) -> dict[str, Any]:
    """Read mcap_path (recovering a truncated file) and send it to Rerun; returns a summary dict.

    mode "save" writes rrd (default FILE.rrd), "spawn" opens a viewer, "connect" streams
    to url, "web" serves a web viewer on bind (with wait=True it blocks until Ctrl-C,
    since the servers live in this process). Raises LogError for an unreadable,
    empty or foreign file.
    """
    if mode not in MODES:
        raise ValueError(f"unknown Rerun mode {mode!r} (one of {', '.join(MODES)})")
    log = read_log(mcap_path)
    return replay_log(log, mode, rrd=rrd, url=url, bind=bind, batch=batch, wait=wait, **sink_options)


def replay_log(
    log: RunLog,
    mode: str = "save",
    rrd: str | os.PathLike | None = None,
    url: str | None = None,
    *,
    bind: str = "127.0.0.1",
    batch: int = 8192,
    wait: bool = False,
    **sink_options: Any,
) -> dict[str, Any]:
    """Send an already read RunLog to Rerun; see replay()."""
    n = log.n_joints or (log.rows.dtype["q"].shape[0] if log.rows.dtype["q"].shape else 1)
    if n < 1:
        raise LogError(f"{log.path}: no joint count in the log, nothing to replay")
    if mode == "save":
        rrd = default_rrd_path(log.path) if rrd is None else rrd
        sink_options["path"] = rrd
    if url is not None:
        sink_options["url"] = url
    metadata = dict(log.info)
    metadata["replay_of"] = os.path.basename(log.path)
    if log.truncated:
        metadata["truncated"] = log.truncation_detail or "yes"
    sink = RerunSink(n, log.config_toml, metadata, mode=mode, bind=bind, min_batch=batch, max_chunk=batch,
                     **sink_options)
    try:
        # Events first: their markers wait for the rows of their tick, which come next.
        sink.write_events(log.events)
        rows = log.rows
        for k in range(0, len(rows), batch):
            sink.write_rows(rows[k : k + batch])
        sink.flush()
        if wait:
            sink.serve()
    finally:
        sink.close()
    return summary(log, sink)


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
        "bytes_read": int(log.bytes_read),
        "file_size": int(log.file_size),
        "recording_id": sink.recording_id,
    }
    if log.truncated:
        out["message"] = (f"{log.path}: truncated log ({log.truncation_detail}); recovered {len(rows)} rows "
                          f"({duration:.3f} s) and {len(log.events)} events from {log.bytes_read} of "
                          f"{log.file_size} bytes")
    else:
        out["message"] = f"{log.path}: {len(rows)} rows ({duration:.3f} s), {len(log.events)} events"
    out["message"] += f" -> {sink.describe()}"
    return out
