"""Read an rt-ctrl MCAP log back, recovering what it can from a truncated file."""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field

import numpy as np
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from telemetry import schema
from telemetry.mcap_sink import CLOCK_METADATA, EVENTS_TOPIC, TELEMETRY_TOPIC

_MAGIC = b"\x89MCAP0\r\n"


class LogError(Exception):
    """A file that is not a readable rt-ctrl MCAP log (message is one line)."""


@dataclass
class RunLog:
    """Everything read from one log."""

    path: str
    rows: np.ndarray
    events: list[dict]
    config_toml: str
    metadata: dict[str, dict[str, str]]
    truncated: bool
    n_joints: int
    message_count: int
    truncation_detail: str = ""
    bytes_read: int = 0
    file_size: int = 0
    library: str = ""
    extra_topics: dict[str, int] = field(default_factory=dict)

    @property
    def info(self) -> dict[str, str]:
        """The `rtctrl` metadata record."""
        return self.metadata.get("rtctrl", {})

    @property
    def wall_start_ns(self) -> int | None:
        """Wall-clock time of t = 0 (ns since the Unix epoch, `clock` metadata); None in older logs."""
        raw = self.metadata.get(CLOCK_METADATA, {}).get("wall_start_ns")
        try:
            return int(raw) if raw is not None else None
        except ValueError:
            return None


def _records(stream: StreamReader):
    """Records in file order, chunks broken up with their CRCs checked."""
    for rec in stream.records:
        if isinstance(rec, Chunk):
            if rec.compression == "" and len(rec.data) != rec.uncompressed_size:
                raise ValueError("chunk shorter than its declared size")
            yield from breakup_chunk(rec, validate_crc=True)
        else:
            yield rec


def read_log(path: str | os.PathLike) -> RunLog:
    """Read an rt-ctrl MCAP log; raises LogError if it is not one."""
    p = os.fspath(path)
    try:
        size = os.path.getsize(p)
        fh = open(p, "rb")  # noqa: SIM115
    except OSError as exc:
        raise LogError(f"{p}: cannot open: {exc.strerror or exc}") from None
    with fh:
        head = fh.read(len(_MAGIC))
        if not head:
            raise LogError(f"{p}: empty file, not an MCAP log")
        if head != _MAGIC:
            raise LogError(f"{p}: not an MCAP file (bad magic)")
        fh.seek(0)
        return _read(p, fh, size)


def _read(p: str, fh, size: int) -> RunLog:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    metadata: dict[str, dict[str, str]] = {}
    tel_msgs: list[bytes] = []
    ev_msgs: list[bytes] = []
    other: dict[str, int] = {}
    library = ""
    seen_header = False
    footer = False
    detail = ""
    count = 0
    reader = StreamReader(fh, emit_chunks=True)
    try:
        for rec in _records(reader):
            if isinstance(rec, Message):
                count += 1
                ch = channels.get(rec.channel_id)
                topic = ch.topic if ch else f"<channel {rec.channel_id}>"
                if topic == TELEMETRY_TOPIC and _is_ours(ch, schemas, schema.TELEMETRY_SCHEMA):
                    tel_msgs.append(rec.data)
                elif topic == EVENTS_TOPIC and _is_ours(ch, schemas, schema.EVENT_SCHEMA):
                    ev_msgs.append(rec.data)
                else:
                    other[topic] = other.get(topic, 0) + 1
            elif isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Metadata):
                metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Header):
                seen_header = True
                library = rec.library
            elif isinstance(rec, Footer):
                footer = True
    except Exception as exc:  # any read error after the magic: keep what came before
        detail = _describe(exc)
    if not seen_header:
        raise LogError(f"{p}: damaged MCAP file, no header record{_sep(detail)}")
    ours = "rtctrl" in metadata or any(
        s.name == schema.TELEMETRY_SCHEMA and s.encoding == schema.SCHEMA_ENCODING for s in schemas.values()
    )
    if not ours:
        if footer:
            topics = sorted({c.topic for c in channels.values()}) or ["none"]
            raise LogError(
                f"{p}: MCAP file is not an rt-ctrl log (no {schema.TELEMETRY_SCHEMA} schema; "
                f"topics: {', '.join(topics)})"
            )
        raise LogError(f"{p}: damaged MCAP file with no rt-ctrl data{_sep(detail)}")

    n = _n_joints(metadata, tel_msgs)
    try:
        rows = schema.decode_telemetry(tel_msgs, n) if tel_msgs else schema.empty_rows(0, max(n, 1))
        events = [schema.decode_event(m) for m in ev_msgs]
    except ValueError as exc:
        raise LogError(f"{p}: bad telemetry message: {exc}") from None
    events = [e for e in events if e["kind"] != "log_start"]
    truncated = not footer or bool(detail)
    if truncated and not detail:
        detail = "no footer"
    return RunLog(
        path=p,
        rows=rows,
        events=events,
        config_toml=metadata.get("config", {}).get("toml", ""),
        metadata=metadata,
        truncated=truncated,
        n_joints=n,
        message_count=count,
        truncation_detail=detail if truncated else "",
        bytes_read=fh.tell() if not fh.closed else size,
        file_size=size,
        library=library,
        extra_topics=other,
    )


def _is_ours(ch: Channel | None, schemas: dict[int, Schema], name: str) -> bool:
    if ch is None or ch.message_encoding != schema.MESSAGE_ENCODING:
        return False
    s = schemas.get(ch.schema_id)
    return s is not None and s.name == name


def _n_joints(metadata: dict[str, dict[str, str]], tel_msgs: list[bytes]) -> int:
    raw = metadata.get("rtctrl", {}).get("n_joints", "")
    try:
        n = int(raw)
        if n >= 1:
            return n
    except ValueError:
        pass
    if tel_msgs:
        msg = schema.telemetry_class()()
        try:
            msg.ParseFromString(tel_msgs[0])
        except Exception:
            return 0
        return int(msg.n_joints) or len(msg.q)
    return 0


def _describe(exc: Exception) -> str:
    if isinstance(exc, struct.error) or type(exc).__name__ == "EndOfFile":
        return "file ends inside a record"
    text = str(exc).splitlines()[0] if str(exc) else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _sep(detail: str) -> str:
    return f" ({detail})" if detail else ""
