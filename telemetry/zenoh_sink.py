"""Telemetry over Zenoh: the recorder sink that publishes rows and events (telemetry.zenoh_record receives them).

The publishing side runs in the recorder process (never in the control loop): each row goes out
as one rtctrl.Telemetry protobuf message on `rt/{robot}/telemetry`, each event record as one
rtctrl.Event on `rt/{robot}/event` with the record itself in it (fields `topic` and `record`: the
record's topic and its protobuf message, telemetry.events; `t`, `kind`, `joint`, `detail` and
`tick` as on MCAP's /events, for readers that do not know records); the run's resolved config
answers queries on `rt/{robot}/config`. The stream ends with an events.StreamEnd record that says how
many rows went out. Without a `zenoh` section the publisher listens on its own endpoints
(`telemetry.publish_listen`), since Zenoh peers do not forward for each other: `rt-ctrl record` dials
them; with one (a fleet: `[bus.zenoh]` in client mode with the controller's certificate) it goes through
the routers.

Both keys use zenoh.ext's advanced publisher (rt_link.zenoh_bus.AdvancedBytesPublisher): with
`history` > 0 the last `history` rows and up to EVENT_HISTORY events stay in Zenoh's publisher cache,
which a recorder that joins late or restarts queries; every subscriber detects what it missed (the
publisher's heartbeat).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from rt_link import zenoh_bus
from rt_link.zenoh_config import NO_CREDENTIALS
from telemetry import events, schema
from telemetry.events import Event

EVENT_HISTORY = 10_000  # events kept in the cache when rows are (a run has few: a late joiner gets them all)


class ZenohTelemetrySink:
    """Publishes telemetry rows and event records (a recorder sink: SinkSpec("zenoh", {"robot", "listen", "zenoh",
    "history", "wait_s"})).

    Parameters
    ----------
    robot : str
        The keys' robot name: rt/{robot}/telemetry, rt/{robot}/event, rt/{robot}/config.
    listen : list of str, optional
        Without `zenoh`: the endpoints this publisher listens on (default tcp/127.0.0.1:7448), plain.
    zenoh : dict, optional
        A `[bus.zenoh]` section (mode, listen, connect, tls_root_ca, tls_cert, tls_key, auth), opened with
        the controller's role; `listen` is then unused.
    history : int
        Rows kept in the publisher's cache for late joiners (0: no cache, no events cached either).
    wait_s : float
        How long rows and events are held for a first subscriber (s).
    """

    def __init__(self, n_joints: int, config_toml: str = "", metadata: dict[str, str] | None = None,
                 robot: str = "arm", listen: list[str] | None = None, wait_s: float = 5.0,
                 zenoh: dict[str, Any] | None = None, history: int = 0) -> None:
        self.n = n_joints
        # Until a subscriber matches (or wait_s passes) rows and events are held back, so that a
        # recorder that dials in after the start still gets the run from its first row.
        self.wait_s = wait_s
        self.opened = time.monotonic()
        self.live = False
        self._held: list[np.ndarray] = []
        self._held_events: list[Event] = []
        self.keys = zenoh_bus.Keys(robot)
        if int(history) < 0:
            raise ValueError(f"history must be >= 0 rows, got {history}")
        if zenoh is None:
            cfg = zenoh_bus.ZenohConfig(listen=list(listen or ["tcp/127.0.0.1:7448"]), robot=robot)
        else:
            cfg = zenoh_bus.ZenohConfig.from_section(dict(zenoh), robot)
            if cfg.auth == "auto" and not cfg.tls_cert:
                raise ValueError(NO_CREDENTIALS)
        self.session = zenoh_bus.open_session(cfg, "controller")
        self.tel = zenoh_bus.AdvancedBytesPublisher(self.session, self.keys.telemetry, cache=int(history))
        self.ev = zenoh_bus.AdvancedBytesPublisher(self.session, self.keys.event,
                                                   cache=EVENT_HISTORY if history else 0)
        toml = config_toml
        # the config: put once on its key with a cache of one (an advanced subscriber gets it whenever it joins),
        # and answered to queries (recorders of earlier versions)
        self.cfg = zenoh_bus.AdvancedBytesPublisher(self.session, self.keys.key("config"), cache=1)
        if toml:
            self.cfg.put(toml.encode())
        self._queryable = self.session.declare_queryable(
            f"rt/{robot}/config", lambda q: q.reply(q.key_expr, toml.encode()))
        self.rows = 0
        self.events = 0
        self._last = (0.0, 0)  # t, tick of the last row published

    def _ready(self, force: bool = False) -> bool:
        """Go live once a subscriber matches (or wait_s has passed, or force): publish what was held, rows first."""
        if self.live:
            return True
        if not (force or self.tel.matching() or time.monotonic() - self.opened > self.wait_s):
            return False
        self.live = True
        rows, evs = self._held, self._held_events
        self._held, self._held_events = [], []
        if rows:
            self._publish_rows(np.concatenate(rows))
        for ev in evs:
            self._publish_event(ev)
        return True

    def _publish_rows(self, rows: np.ndarray) -> None:
        buf, size = schema.encode_telemetry(rows)
        for k in range(len(rows)):
            self.tel.put(buf[k * size:(k + 1) * size])
        self.rows += len(rows)
        self._last = (float(rows["t"][-1]), int(rows["tick"][-1]))

    def _publish_event(self, ev: Event) -> None:
        self.ev.put(schema.encode_event(ev, typed=True))
        self.events += 1

    def write_rows(self, rows: np.ndarray) -> None:
        """Publish a batch of rows (held until a subscriber matches, see __init__)."""
        if len(rows) == 0:
            return
        if self.live:
            self._publish_rows(rows)
            return
        self._held.append(rows.copy())
        self._ready()

    def write_event(self, ev: Event) -> None:
        """Publish one event record (held, in order, until the rows go live)."""
        if not isinstance(ev, Event):
            raise TypeError(f"write_event takes a telemetry.events record, not {type(ev).__name__}")
        if self._ready():
            self._publish_event(ev)
        else:
            self._held_events.append(ev)

    def set_wall_start_ns(self, ns: int) -> None:
        """Publish the wall-clock start as an events.Clock record (the receiver's set_wall_start_ns)."""
        self.write_event(events.Clock(0.0, 0, int(ns)))

    def close(self) -> None:
        """Publish what is held if a subscriber matches, then the StreamEnd record; close the session."""
        if self._held or self._held_events:
            self._ready(force=self.tel.matching())
        t, tick = self._last
        self.ev.put(schema.encode_event(events.StreamEnd(t, tick, rows=self.rows), typed=True))
        time.sleep(0.05)
        for p in (self.tel, self.ev, self.cfg):
            p.close()
        self._queryable.undeclare()
        zenoh_bus.close_session(self.session)
