"""Telemetry: row layout, typed event records, the sinks (MCAP, Rerun, Zenoh) and the MCAP reader
(see docs/telemetry-format.md)."""

from telemetry.events import Event
from telemetry.mcap_read import LogError, RunLog, read_log
from telemetry.mcap_sink import EVENTS_TOPIC, TELEMETRY_TOPIC, McapSink
from telemetry.schema import (
    FIELD_NAMES,
    FIELDS,
    Field,
    decode_event,
    decode_telemetry,
    empty_rows,
    encode_event,
    encode_telemetry,
    row_dtype,
)
from telemetry.sinks import Sink, SinkSpec

__all__ = [
    "EVENTS_TOPIC",
    "Event",
    "FIELDS",
    "FIELD_NAMES",
    "TELEMETRY_TOPIC",
    "Field",
    "LogError",
    "McapSink",
    "RunLog",
    "Sink",
    "SinkSpec",
    "decode_event",
    "decode_telemetry",
    "empty_rows",
    "encode_event",
    "encode_telemetry",
    "read_log",
    "row_dtype",
]
