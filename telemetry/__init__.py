"""Telemetry: record layout, MCAP sink and reader (see docs/telemetry-format.md)."""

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

__all__ = [
    "EVENTS_TOPIC",
    "FIELDS",
    "FIELD_NAMES",
    "TELEMETRY_TOPIC",
    "Field",
    "LogError",
    "McapSink",
    "RunLog",
    "decode_event",
    "decode_telemetry",
    "empty_rows",
    "encode_event",
    "encode_telemetry",
    "read_log",
    "row_dtype",
]
