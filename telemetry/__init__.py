"""Telemetry: row layout, typed event records, the sinks (MCAP, Rerun, Zenoh) and the MCAP reader
(see docs/telemetry-format.md).

The names below load their module on first use, so that importing one part (the event records,
the ring) does not load the MCAP or protobuf libraries.
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "Event": "events",
    "LogError": "mcap_read", "RunLog": "mcap_read", "read_log": "mcap_read",
    "EVENTS_TOPIC": "mcap_sink", "TELEMETRY_TOPIC": "mcap_sink", "McapSink": "mcap_sink",
    "FIELD_NAMES": "schema", "FIELDS": "schema", "Field": "schema", "decode_event": "schema",
    "decode_telemetry": "schema", "empty_rows": "schema", "encode_event": "schema", "encode_telemetry": "schema",
    "row_dtype": "schema",
    "Sink": "sinks", "SinkSpec": "sinks",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'telemetry' has no attribute {name!r}")
    return getattr(importlib.import_module(f"telemetry.{module}"), name)
