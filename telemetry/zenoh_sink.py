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

from rt_link import zenoh_bus
from telemetry import schema

END_EVENT = "stream_end"


class ZenohTelemetrySink:
    """Publishes telemetry rows and events (a recorder sink)."""

    def __init__(self, n_joints: int, config_toml: str = "", metadata: dict[str, str] | None = None,
                 robot: str = "arm", listen: list[str] | None = None, wait_s: float = 5.0) -> None:
        self.n = n_joints
        # Until a subscriber matches (or wait_s passes) rows are held back, so that a recorder
        # that dials in after the start still gets the run from its first row.
        self.wait_s = wait_s
        self.opened = time.monotonic()
        self.live = False
        self._held: list[np.ndarray] = []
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
        if not self.live:
            self._held.append(rows.copy())
            if not (self.tel.matching() or time.monotonic() - self.opened > self.wait_s):
                return
            self.live = True
            rows = np.concatenate(self._held)
            self._held = []
        buf, size = schema.encode_telemetry(rows)
        for k in range(len(rows)):
            self.tel.put(buf[k * size:(k + 1) * size])
        self.rows += len(rows)

    def write_event(self, t: float, kind: str, joint: int = -1, detail: str = "", tick: int = 0) -> None:
        self.ev.put(schema.encode_event(t, kind, joint, detail, tick))
        self.events += 1

    def close(self) -> None:
        if self._held and self.tel.matching():
            rows = np.concatenate(self._held)
            self._held = []
            self.live = True
            self.write_rows(rows)
        self.write_event(0.0, END_EVENT, -1, f"rows={self.rows}")
        time.sleep(0.05)
        for p in (self.tel, self.ev):
            p.close()
        self._queryable.undeclare()
        self.session.close()


def make_sink(n_joints: int, config_toml: str, metadata: dict[str, str], robot: str = "arm",
              listen: list[str] | None = None, wait_s: float = 5.0) -> ZenohTelemetrySink:
    """Factory for the recorder's `sinks` hook."""
    return ZenohTelemetrySink(n_joints, config_toml, metadata, robot, listen, wait_s)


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


def record(connect: list[str], robot: str, out: str | None, duration: float | None = None,
           extra_sinks: list[Any] | None = None, wait_s: float = 30.0, log=print) -> dict[str, Any]:
    """Subscribe to a run's telemetry and write it to MCAP (and extra sinks) until it ends.

    extra_sinks: factories called as f(n_joints, config_toml) once the first row shows n.
    """
    from rt_link.rt import StopFlag
    from telemetry.mcap_sink import McapSink

    stop = StopFlag.install()
    sub = TelemetrySubscriber(robot, connect)
    sinks: list[Any] = []
    n = 0
    rows_total = 0
    started = time.monotonic()
    first_row = None
    try:
        toml = sub.config(timeout_s=min(wait_s, 5.0)) or ""
        while not stop.flag:
            time.sleep(0.05)
            msgs, evs = sub.take()
            if msgs and not sinks:
                n = int(schema.telemetry_class().FromString(msgs[0]).n_joints)
                if out:
                    sinks.append(McapSink(out, n, toml, metadata={"mode": "record", "robot": robot}))
                sinks += [f(n, toml) for f in (extra_sinks or [])]  # factories (n_joints, config_toml)
                first_row = time.monotonic()
                log(f"rt-ctrl record: receiving {n}-joint telemetry from rt/{robot}/telemetry")
            if sinks:
                if msgs:
                    rows = schema.decode_telemetry(msgs, n)
                    for s in sinks:
                        s.write_rows(rows)
                    rows_total += len(rows)
                for ev in evs:
                    for s in sinks:
                        s.write_event(ev["t"], ev["kind"], ev["joint"], ev["detail"], ev["tick"])
            if sub.ended.is_set() and not msgs:
                break
            now = time.monotonic()
            if first_row is None and now - started > wait_s:
                raise TimeoutError(f"no telemetry on rt/{robot}/telemetry within {wait_s:g} s "
                                   f"(is a run publishing? telemetry.publish = true)")
            if duration is not None and first_row is not None and now - first_row > duration:
                break
    finally:
        for s in sinks:
            s.close()
        sub.close()
    return {"rows": rows_total, "n_joints": n, "ended": sub.ended.is_set()}
