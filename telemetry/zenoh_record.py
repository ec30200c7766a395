"""`rt-ctrl record`: subscribe to a run's live telemetry (telemetry.zenoh_sink publishes it) and write sinks.

Every event decodes back to its record (`schema.decode_event`: the record when the message carries
one, else its text through events.from_text, for an older publisher); a frame that does not decode
(row or event) is counted, never raised.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from rt_link import zenoh_bus
from rt_link.rt import StopFlag
from telemetry import events, schema
from telemetry.events import Event
from telemetry.sinks import FanSink, SinkSpec
from telemetry.sinks import make as make_sink


class TelemetrySubscriber:
    """`rt-ctrl record`'s side: subscribes to a run's telemetry and event records."""

    def __init__(self, robot: str, connect: list[str]) -> None:
        self.keys = zenoh_bus.Keys(robot)
        cfg = zenoh_bus.ZenohConfig(listen=[], connect=list(connect), robot=robot)
        self.session = zenoh_bus.open_session(cfg, "observer")
        self._lock = threading.Lock()
        self._msgs: list[bytes] = []
        self._events: list[Event] = []
        self.undecodable = 0  # event frames that did not decode (rows: see record())
        self.ended = threading.Event()
        self.end: events.StreamEnd | None = None
        self._subs = [self.session.declare_subscriber(self.keys.telemetry, self._on_row),
                      self.session.declare_subscriber(self.keys.event, self._on_event)]

    def _on_row(self, sample: Any) -> None:
        with self._lock:
            self._msgs.append(sample.payload.to_bytes())

    def _on_event(self, sample: Any) -> None:
        try:
            ev = schema.decode_event(sample.payload.to_bytes())
        except ValueError:
            with self._lock:
                self.undecodable += 1
            return
        if isinstance(ev, events.StreamEnd):
            self.end = ev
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

    def take(self) -> tuple[list[bytes], list[Event]]:
        """Everything received since the last call: row messages and event records."""
        with self._lock:
            msgs, evs = self._msgs, self._events
            self._msgs, self._events = [], []
        return msgs, evs

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        zenoh_bus.close_session(self.session)


def decode_rows(msgs: list[bytes], n: int) -> tuple[np.ndarray, int]:
    """Rows of rtctrl.Telemetry messages and how many did not decode (skipped)."""
    try:
        return schema.decode_telemetry(msgs, n), 0
    except ValueError:
        pass
    good, bad = [], 0
    for m in msgs:
        try:
            good.append(schema.decode_telemetry([m], n))
        except ValueError:
            bad += 1
    return (np.concatenate(good) if good else schema.empty_rows(0, n)), bad


def _joints(msg: bytes) -> int:
    """The joint count of a row message (0 if it does not say)."""
    try:
        return int(schema.telemetry_class().FromString(msg).n_joints)
    except Exception:
        return 0


def record(connect: list[str], robot: str, out: str | None, duration: float | None = None, *,
           sinks: Sequence[SinkSpec] = (), wait_s: float = 30.0, log: Callable[[str], None] = print,
           stop: StopFlag | None = None) -> dict[str, Any]:
    """Subscribe to a run's telemetry and write it to MCAP (and further sinks) until it ends.

    sinks: SinkSpecs built (telemetry.sinks.make) once the first row shows n. An events.Clock
    record goes to the sinks' set_wall_start_ns, every other record to write_event; `stop` ends it
    early (a StopFlag the caller's signal handlers set). Returns rows,
    n_joints, ended, the frames that did not decode (undecodable_rows, undecodable_events) and the
    sinks that failed (sink_faults: one line each; the others went on).
    """
    stop = stop or StopFlag()  # the caller installs the signal handlers (the command line does)
    sub = TelemetrySubscriber(robot, connect)
    fan = FanSink([], log=log, guard=True)  # a sink that fails is said once and left; the others go on
    n = 0
    rows_total = bad_rows = 0
    started = time.monotonic()
    first_row = None
    early: list[Event] = []  # records received before the first row (the sinks need n)
    try:
        toml = sub.config(timeout_s=min(wait_s, 5.0)) or ""
        meta = {"mode": "record", "robot": robot}
        while not stop.flag:
            time.sleep(0.05)
            msgs, evs = sub.take()
            if msgs and not n:
                n = next((k for k in map(_joints, msgs) if k > 0), 0)
                if n:
                    specs = ([SinkSpec("mcap", {"path": out})] if out else []) + list(sinks)
                    fan.sinks += [make_sink(s, n, toml, meta) for s in specs]
                    first_row = time.monotonic()
                    log(f"rt-ctrl record: receiving {n}-joint telemetry from rt/{robot}/telemetry")
                else:
                    bad_rows += len(msgs)
                    msgs = []
            if not n:
                early += evs
            else:
                if msgs:
                    rows, bad = decode_rows(msgs, n)
                    bad_rows += bad
                    fan.write_rows(rows)
                    rows_total += len(rows)
                for ev in [*early, *evs]:
                    if isinstance(ev, events.Clock):
                        fan.set_wall_start_ns(ev.wall_start_ns)
                    else:
                        fan.write_event(ev)
                early = []
            if sub.ended.is_set() and not msgs:
                break
            now = time.monotonic()
            if first_row is None and now - started > wait_s:
                raise TimeoutError(f"no telemetry on rt/{robot}/telemetry within {wait_s:g} s "
                                   f"(is a run publishing? telemetry.publish = true)")
            if duration is not None and first_row is not None and now - first_row > duration:
                break
    finally:
        fan.close()
        sub.close()
    return {"rows": rows_total, "n_joints": n, "ended": sub.ended.is_set(), "undecodable_rows": bad_rows,
            "undecodable_events": sub.undecodable, "sink_faults": list(fan.faults)}
