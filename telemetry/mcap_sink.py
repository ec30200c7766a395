"""MCAP writer for telemetry rows and typed event records (protobuf encoding)."""

from __future__ import annotations

import bisect
import contextlib
import math
import os
import threading
import time
from collections import deque
from types import TracebackType

import numpy as np
from mcap.writer import CompressionType, IndexType, Writer

from telemetry import events, schema
from telemetry.events import Event

TELEMETRY_TOPIC = "/telemetry"
EVENTS_TOPIC = "/events"
# The channel ids the sink gives its two topics (registered first, in this order). A reader that
# lost a damaged file's channel records, with no summary to fall back on, assumes them.
TELEMETRY_CHANNEL_ID = 1
EVENTS_CHANNEL_ID = 2
# Default chunk size (uncompressed bytes): about 240 rows of 2 joints. A damaged chunk loses
# its rows only, so smaller chunks lose less; below this the files grow (0.6 % at 64 KiB
# against 256 KiB on a 20 s paper-case2 log).
CHUNK_SIZE = 64 * 1024
# The wall-clock start: the metadata record's name (an events.Clock record carries it from the
# real-time loop to the sink; it is never written as a message).
CLOCK_METADATA = "clock"
TIME_BASE = ("t and log_time count from t = 0 at tick 0 (t = tick * dt, s; log_time = round(t * 1e9) ns); "
             "wall_start_ns is time.time_ns() (ns since the Unix epoch) at t = 0")
# The typed event topics, registered up front after /telemetry and /events, in events.RECORDS order
# (channel ids 3, 4, ...): every schema and channel is in the first chunk.
EVENT_TOPICS = tuple(events.topic(cls) for cls in events.RECORDS)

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
        return "unknown"


class McapSink:
    """Writes telemetry rows and typed event records to an MCAP file.

    Every event record is two messages, written one after the other with the same times: the
    record on its own topic ``/event/<topic>`` (its own protobuf schema ``rtctrl.event.<Name>``,
    telemetry.events) and a readable copy on ``/events`` (rtctrl.Event: t, kind, joint, detail,
    tick). The channels of every record type are registered at the start, so every schema and
    channel is in the first chunk. An events.Clock record is not a message: it sets the `clock`
    metadata (set_wall_start_ns).

    Timestamps: a row's log_time = publish_time = round(t * 1e9) ns of the tick time
    t = tick * dt (simulated or controller time, not wall time); sequence = tick mod
    2**32. Rows are expected in tick order. Integrity: every chunk carries the CRC-32 of its
    uncompressed records, the DataEnd record the CRC-32 of the whole data section (from the
    leading magic up to DataEnd: header, metadata, chunks, message indexes) and the footer the
    CRC-32 of the summary; telemetry.mcap_read checks all three. log_time never goes backwards in the file,
    and events keep the order they were written in: an event whose t is ahead of the
    rows written so far (or that follows one still waiting) waits in memory and is
    written right after the row of its time (or at close); an event older than the rows
    already written (it reached the sink late) gets the latest log_time so far. An
    event's publish_time and `t` field are always its own time. The wall-clock time of t = 0
    is a `clock` metadata record (set_wall_start_ns). Open chunks are closed and flushed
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
        chunk_size: int = CHUNK_SIZE,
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
        self._last_log = 0  # latest log_time written, ns
        # events waiting for their rows: (stamp, sequence, typed channel, typed data, /events data)
        self._held: deque[tuple[int, int, int, bytes, bytes]] = deque()
        self.wall_start_ns: int | None = None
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
                enable_crcs=True,  # chunk and summary CRCs
                enable_data_crcs=True,  # the DataEnd record's data-section CRC (0 otherwise)
            )
            self._writer.start(profile="", library=f"rt-ctrl/{_package_version()}")
            fds = schema.file_descriptor_set()
            tel_schema = self._writer.register_schema(schema.TELEMETRY_SCHEMA, schema.SCHEMA_ENCODING, fds)
            ev_schema = self._writer.register_schema(schema.EVENT_SCHEMA, schema.SCHEMA_ENCODING, fds)
            self._tel = self._writer.register_channel(
                TELEMETRY_TOPIC, schema.MESSAGE_ENCODING, tel_schema, {"n_joints": str(self.n_joints)}
            )
            self._ev = self._writer.register_channel(EVENTS_TOPIC, schema.MESSAGE_ENCODING, ev_schema)
            if (self._tel, self._ev) != (TELEMETRY_CHANNEL_ID, EVENTS_CHANNEL_ID):  # the reader's fallback
                raise RuntimeError(f"mcap Writer numbered the channels {self._tel}, {self._ev}")
            self._typed: dict[type[Event], int] = {}
            for cls in events.RECORDS:
                sid = self._writer.register_schema(events.schema_name(cls), schema.SCHEMA_ENCODING,
                                                   events.file_descriptor_set(cls))
                self._typed[cls] = self._writer.register_channel(events.topic(cls), schema.MESSAGE_ENCODING, sid)
            self._writer.add_metadata("config", {"toml": config_toml})
            info = {
                "version": _package_version(),
                "format_version": schema.FORMAT_VERSION,
                "n_joints": str(self.n_joints),
                "time": "tick",
            }
            info.update({str(k): str(v) for k, v in (metadata or {}).items()})
            self._writer.add_metadata("rtctrl", info)
            # One message now, so schemas and channels reach the data section in the
            # first chunk (readable after a crash; no summary-only schemas).
            self._write_event(events.LogStart(0.0, 0, info["version"]))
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
            held = self._held
            last = stamps[-1]
            i = 0
            # held events due within this batch go right after the last row at or before their time
            while held and held[0][0] <= last:
                stamp = held[0][0]
                j = bisect.bisect_right(stamps, stamp, lo=i)
                for k in range(i, j):
                    add(ch, stamps[k], buf[k * size : (k + 1) * size], stamps[k], seqs[k])
                if j > i:
                    self._last_log = max(self._last_log, stamps[j - 1])
                i = j
                self._emit_held(stamp)
            for k in range(i, len(stamps)):
                add(ch, stamps[k], buf[k * size : (k + 1) * size], stamps[k], seqs[k])
            self._last_log = max(self._last_log, last)
            self.rows_written += len(stamps)
            self._after_write()

    def write_event(self, ev: Event) -> None:
        """Append one event record: on /event/<topic>, and its readable copy on /events.

        An events.Clock record sets the wall-clock start instead (set_wall_start_ns).
        """
        if not isinstance(ev, Event):
            raise TypeError(f"write_event takes a telemetry.events record, not {type(ev).__name__}")
        if isinstance(ev, events.Clock):
            self.set_wall_start_ns(ev.wall_start_ns)
            return
        with self._lock:
            self._check_open()
            self._write_event(ev)
            self._after_write()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write an extra metadata record (e.g. run statistics at the end)."""
        with self._lock:
            self._check_open()
            self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def set_wall_start_ns(self, ns: int) -> None:
        """Record the wall-clock time of t = 0 (time.time_ns(), ns since the Unix epoch).

        Written at once as the `clock` metadata record (MCAP allows metadata anywhere in
        the data section); the first call wins, later ones are ignored (one record per name).
        """
        ns = int(ns)
        with self._lock:
            self._check_open()
            if self.wall_start_ns is not None:
                return
            self.wall_start_ns = ns
            self._writer.add_metadata(CLOCK_METADATA, {"wall_start_ns": str(ns), "time_base": TIME_BASE})

    def _write_event(self, ev: Event) -> None:
        t = float(ev.t)
        if not (math.isfinite(t) and t >= 0.0):
            raise ValueError("event t must be finite and >= 0")
        if ev.tick < 0:
            raise ValueError("event tick must be >= 0")
        stamp = round(t * 1e9)
        item = (stamp, ev.tick & 0xFFFFFFFF, self._typed[type(ev)], events.encode(ev), schema.encode_event(ev))
        if self._held or stamp > self._last_log:  # ahead of the rows (or behind one that is): wait
            self._held.append(item)
            return
        # late (older than rows already written): log_time is the latest so far, publish_time its own
        self._add_event(self._last_log, item)

    def _add_event(self, log: int, item: tuple[int, int, int, bytes, bytes]) -> None:
        """Write one event's two messages at log_time `log`: the record, then its /events copy."""
        stamp, seq, channel, typed, text = item
        self._writer.add_message(channel, log, typed, stamp, seq)
        self._writer.add_message(self._ev, log, text, stamp, seq)
        self.events_written += 1

    def _emit_held(self, upto: int) -> None:
        """Write the waiting events from the first, while their stamp <= upto (log_time never decreasing)."""
        held = self._held
        while held and held[0][0] <= upto:
            item = held.popleft()
            log = max(item[0], self._last_log)
            self._add_event(log, item)
            self._last_log = log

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
                self._emit_held(math.inf)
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
