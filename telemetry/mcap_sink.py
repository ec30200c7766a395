"""MCAP writer for telemetry rows and events (protobuf encoding)."""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from types import TracebackType

import numpy as np
from mcap.writer import CompressionType, IndexType, Writer

from telemetry import schema

TELEMETRY_TOPIC = "/telemetry"
EVENTS_TOPIC = "/events"
LOG_START_EVENT = "log_start"

_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
    "": CompressionType.NONE,
    None: CompressionType.NONE,
}


def _package_version() -> str:
    try:
        from importlib.metadata import version

        return version("rt-ctrl")
    except Exception:
        pass
    try:
        from rt_ctrl import __version__

        return str(__version__)
    except Exception:
        return "unknown"


class McapSink:
    """Writes telemetry rows and events to an MCAP file.

    Timestamps: log_time = publish_time = round(t * 1e9) ns of SIM time (not
    wall time); sequence = tick mod 2**32. Open chunks are closed and flushed
    to the OS at least every flush_period_s of wall time (by the writing call or,
    when writes pause, by a background thread), and fsynced when fsync is set;
    a crash loses at most that much. close() writes the summary and index.
    Thread-safe; normally one drain thread writes.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        n_joints: int,
        config_toml: str,
        metadata: dict[str, str] | None = None,
        flush_period_s: float = 0.25,
        compression: str | None = "zstd",
        fsync: bool = True,
        chunk_size: int = 256 * 1024,
    ) -> None:
        if compression not in _COMPRESSION:
            raise ValueError(f"unknown compression {compression!r} (zstd, lz4 or none)")
        if not flush_period_s > 0:
            raise ValueError("flush_period_s must be > 0")
        self.path = os.fspath(path)
        self.n_joints = schema._check_n(n_joints)
        self.flush_period_s = float(flush_period_s)
        self.rows_written = 0
        self.events_written = 0
        self.flushes = 0
        self._fsync = fsync
        self._lock = threading.Lock()
        self._pending_since: float | None = None
        self._need_sync = False
        self._closed = False
        self._file = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        try:
            self._writer = Writer(
                self._file,
                chunk_size=chunk_size,
                compression=_COMPRESSION[compression],
                # No attachments: an empty attachment-index group is flagged by validators.
                index_types=IndexType.ALL & ~IndexType.ATTACHMENT,
            )
            self._writer.start(profile="", library=f"rt-ctrl/{_package_version()}")
            fds = schema.file_descriptor_set()
            tel_schema = self._writer.register_schema(schema.TELEMETRY_SCHEMA, schema.SCHEMA_ENCODING, fds)
            ev_schema = self._writer.register_schema(schema.EVENT_SCHEMA, schema.SCHEMA_ENCODING, fds)
            self._tel = self._writer.register_channel(
                TELEMETRY_TOPIC, schema.MESSAGE_ENCODING, tel_schema, {"n_joints": str(self.n_joints)}
            )
            self._ev = self._writer.register_channel(EVENTS_TOPIC, schema.MESSAGE_ENCODING, ev_schema)
            self._writer.add_metadata("config", {"toml": config_toml})
            info = {
                "version": _package_version(),
                "format_version": schema.FORMAT_VERSION,
                "n_joints": str(self.n_joints),
                "time": "sim",
            }
            info.update({str(k): str(v) for k, v in (metadata or {}).items()})
            self._writer.add_metadata("rtctrl", info)
            # One message now, so schemas and channels reach the data section in the
            # first chunk (readable after a crash; no summary-only schemas).
            self._write_event(0.0, LOG_START_EVENT, -1, f"rt-ctrl {info['version']}", 0)
            self._flush_locked()
        except BaseException:
            self._file.close()
            raise
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._flusher, name="mcap-flush", daemon=True)
        self._thread.start()

    # -- writing ---------------------------------------------------------------

    def write_rows(self, rows: np.ndarray) -> None:
        """Append a batch of row_dtype rows, one /telemetry message each."""
        rows = schema.check_rows(rows, self.n_joints)
        if rows.size == 0:
            return
        if (rows["tick"] < 0).any():
            raise ValueError("telemetry tick must be >= 0")
        buf, size = schema.encode_telemetry(rows)
        stamps = np.rint(rows["t"] * 1e9).astype(np.int64).tolist()
        seqs = (rows["tick"] & 0xFFFFFFFF).tolist()
        with self._lock:
            self._check_open()
            add = self._writer.add_message
            ch = self._tel
            off = 0
            for stamp, seq in zip(stamps, seqs, strict=True):
                add(ch, stamp, buf[off : off + size], stamp, seq)
                off += size
            self.rows_written += len(stamps)
            self._after_write()

    def write_event(self, t: float, kind: str, joint: int = -1, detail: str = "", tick: int = 0) -> None:
        """Append one /events message (joint -1 = none)."""
        with self._lock:
            self._check_open()
            self._write_event(t, kind, joint, detail, tick)
            self._after_write()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write an extra metadata record (e.g. run statistics at the end)."""
        with self._lock:
            self._check_open()
            self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def _write_event(self, t: float, kind: str, joint: int, detail: str, tick: int) -> None:
        t = float(t)
        if not (math.isfinite(t) and t >= 0.0):
            raise ValueError("event t must be finite and >= 0")
        if tick < 0:
            raise ValueError("event tick must be >= 0")
        stamp = round(t * 1e9)
        data = schema.encode_event(t, kind, joint, detail, tick)
        self._writer.add_message(self._ev, stamp, data, stamp, tick & 0xFFFFFFFF)
        self.events_written += 1

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"McapSink for {self.path} is closed")

    def _after_write(self) -> None:
        now = time.monotonic()
        if self._pending_since is None:
            self._pending_since = now
        elif now - self._pending_since >= self.flush_period_s:
            self._flush_locked()

    # -- flushing --------------------------------------------------------------

    def flush(self) -> None:
        """Close the open chunk and hand everything to the OS now."""
        with self._lock:
            self._check_open()
            self._flush_locked()

    def _flush_locked(self) -> None:
        self._writer.flush()  # closes the open chunk, flushes the Python buffer
        self._pending_since = None
        self._need_sync = True
        self.flushes += 1

    def _flusher(self) -> None:
        period = self.flush_period_s
        while not self._stop.wait(period / 4):
            with self._lock:
                if self._closed:
                    return
                since = self._pending_since
                if since is not None and time.monotonic() - since >= 0.75 * period:
                    self._flush_locked()
                sync, self._need_sync = self._need_sync, False
                fd = self._file.fileno()
            if sync and self._fsync:
                with contextlib.suppress(OSError):
                    os.fsync(fd)  # outside the lock: writers are not held up

    # -- closing ---------------------------------------------------------------

    def close(self) -> None:
        """Finish the file (summary, indexes, footer) and close it. Idempotent."""
        if self._closed:
            return
        self._stop.set()
        self._thread.join()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
                self._file.flush()
                if self._fsync:
                    os.fsync(self._file.fileno())
            finally:
                self._file.close()

    @property
    def closed(self) -> bool:
        """True once close() has run."""
        return self._closed

    def __enter__(self) -> McapSink:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
