"""Telemetry over Zenoh: a recorder sink that publishes rows and events, and `rt-ctrl record`'s side.

The publishing side runs in the recorder process (never in the control loop): each row goes out
as one rtctrl.Telemetry protobuf message on `rt/{robot}/telemetry`, each event as an rtctrl.Event
on `rt/{robot}/event`; the run's resolved config answers queries on `rt/{robot}/config`. The
publisher listens on its own endpoints (`telemetry.publish_listen`), since Zenoh peers do not
forward for each other: `rt-ctrl record` dials them.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from rt_ctrl.transport import zenoh_bus
from telemetry import schema

END_EVENT = "stream_end"


class ZenohTelemetrySink:
    """Publishes telemetry rows and events (a recorder sink)."""

    def __init__(self, n_joints: int, config_toml: str = "", metadata: dict[str, str] | None = None,
                 robot: str = "arm", listen: list[str] | None = None) -> None:
        self.n = n_joints
        self.keys = zenoh_bus.Keys(robot)
        cfg = zenoh_bus.ZenohConfig(listen=list(listen or ["tcp/127.0.0.1:7448"]), robot=robot)
        self.session = zenoh_bus.open_session(cfg, "controller")
        self.tel = zenoh_bus.BytesPublisher(self.session, self.keys.telemetry)
        self.ev = zenoh_bus.BytesPublisher(self.session, self.keys.event)
        toml = config_toml
        self._queryable = self.session.declare_queryable(
            f"rt/{robot}/config", lambda q: q.reply(q.key_expr, toml.encode()))
        self.rows = 0
        self.events = 0

    def write_rows(self, rows: np.ndarray) -> None:
        if len(rows) == 0:
            return
        buf, size = schema.encode_telemetry(rows)
        for k in range(len(rows)):
            self.tel.put(buf[k * size:(k + 1) * size])
        self.rows += len(rows)

    def write_event(self, t: float, kind: str, joint: int = -1, detail: str = "", tick: int = 0) -> None:
        self.ev.put(schema.encode_event(t, kind, joint, detail, tick))
        self.events += 1

    def close(self) -> None:
        self.write_event(0.0, END_EVENT, -1, f"rows={self.rows}")
        time.sleep(0.05)
        for p in (self.tel, self.ev):
            p.close()
        self._queryable.undeclare()
        self.session.close()


def make_sink(n_joints: int, config_toml: str, metadata: dict[str, str], robot: str = "arm",
              listen: list[str] | None = None) -> ZenohTelemetrySink:
    """Factory for the recorder's `sinks` hook."""
    return ZenohTelemetrySink(n_joints, config_toml, metadata, robot, listen)


class TelemetrySubscriber:
    """`rt-ctrl record`'s side: subscribes to a run's telemetry and events."""

    def __init__(self, robot: str, connect: list[str]) -> None:
        self.keys = zenoh_bus.Keys(robot)
        cfg = zenoh_bus.ZenohConfig(listen=[], connect=list(connect), robot=robot)
        self.session = zenoh_bus.open_session(cfg, "observer")
        self._lock = threading.Lock()
        self._msgs: list[bytes] = []
        self._events: list[dict[str, Any]] = []
        self.ended = threading.Event()
        self._subs = [self.session.declare_subscriber(self.keys.telemetry, self._on_row),
                      self.session.declare_subscriber(self.keys.event, self._on_event)]

    def _on_row(self, sample: Any) -> None:
        with self._lock:
            self._msgs.append(sample.payload.to_bytes())

    def _on_event(self, sample: Any) -> None:
        ev = schema.decode_event(sample.payload.to_bytes())
        if ev["kind"] == END_EVENT:
            self.ended.set()
            return
        with self._lock:
            self._events.append(ev)

    def config(self, timeout_s: float = 5.0) -> str | None:
        """The run's resolved config TOML (queried from the publisher), or None."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for reply in self.session.get(f"rt/{self.keys.robot}/config", timeout=1.0):
                if reply.ok is not None:
                    return reply.ok.payload.to_bytes().decode()
            time.sleep(0.2)
        return None

    def take(self) -> tuple[list[bytes], list[dict[str, Any]]]:
        """Everything received since the last call."""
        with self._lock:
            msgs, evs = self._msgs, self._events
            self._msgs, self._events = [], []
        return msgs, evs

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()
