"""`rt-ctrl record`: subscribe to runs' live telemetry (telemetry.zenoh_sink publishes it) and write sinks.

One Zenoh session (an observer) for every robot recorded, one advanced subscriber per robot and key
(rt_link.zenoh_bus.AdvancedSubscription): it gets the publisher's cache when it joins late or
restarts, recovers samples a heartbeat shows missing while the cache holds them, and counts the ones
Zenoh could not get. Each robot has its own sinks (`record_fleet`: out_dir/{robot}.mcap, an ordinary
rt-ctrl log with the run's config, plus the caller's `sinks_for`), its own counters, and its own end:
its events.StreamEnd record, which says how many rows were published. At the end each robot's line
says what it missed: rows published and not received, what Zenoh reported lost, and tick gaps that no
Overrun record explains.

Every event decodes back to its record (`schema.decode_event`: the record when the message carries
one, else its text through events.from_text, for an older publisher); a frame that does not decode
(row or event) is counted, never raised.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rt_link import zenoh_bus
from rt_link.rt import StopFlag
from rt_link.zenoh_config import NO_CREDENTIALS
from telemetry import events, schema
from telemetry.events import Event
from telemetry.sinks import FanSink, Sink, SinkSpec
from telemetry.sinks import make as make_sink

# sinks_for(robot, n_joints, config_toml, metadata): a robot's extra sinks, built at its first row
SinksFor = Callable[[str, int, str, dict[str, str]], list[Sink]]
POLL_S = 0.05  # how often the received frames go to the sinks (s)
END_GRACE_S = 1.0  # after a StreamEnd, how long rows still in flight are waited for (s), unless all are in


class TelemetrySubscriber:
    """One robot's telemetry and event records, on a session the caller owns (`session`) or its own."""

    def __init__(self, robot: str, connect: list[str] | None = None, *, session: Any = None) -> None:
        self.keys = zenoh_bus.Keys(robot)
        self._own = session is None
        if session is None:
            session = zenoh_bus.open_session(zenoh_bus.ZenohConfig(listen=[], connect=list(connect or []),
                                                                   robot=robot), "observer")
        self.session = session
        self._lock = threading.Lock()
        self._msgs: list[bytes] = []
        self._events: list[Event] = []
        self.undecodable = 0  # event frames that did not decode (rows: see record())
        self.from_history = 0  # rows put before this subscriber was declared (the publisher's cache)
        self.ended = threading.Event()
        self.end: events.StreamEnd | None = None
        self._config: str | None = None
        self._got_config = threading.Event()
        self._closed = threading.Event()
        self._query = threading.Thread(target=self._fetch_config, name=f"config rt/{robot}", daemon=True)
        self._query.start()
        self._subs = [zenoh_bus.AdvancedSubscription(session, self.keys.telemetry, self._on_row),
                      zenoh_bus.AdvancedSubscription(session, self.keys.event, self._on_event),
                      zenoh_bus.AdvancedSubscription(session, self.keys.key("config"), self._on_config)]

    @property
    def zenoh_missed(self) -> int:
        """Samples (rows and events) Zenoh reported lost for good: gone from the publisher's cache, or no cache."""
        return sum(s.missed for s in self._subs)

    def _on_row(self, sample: Any, before: bool) -> None:
        with self._lock:
            self._msgs.append(sample.payload.to_bytes())
            self.from_history += before

    def _on_event(self, sample: Any, before: bool) -> None:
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

    def _on_config(self, sample: Any, _before: bool) -> None:
        """The config the publisher put (from its cache when we joined late)."""
        if not self._got_config.is_set():
            self._config = sample.payload.to_bytes().decode(errors="replace")
            self._got_config.set()

    def _fetch_config(self) -> None:
        """Query the config until a publisher answers (or the subscriber closes, or the config came on its key);
        started with the subscriber, for publishers of earlier versions that only answer queries. (Through a
        router on a loaded host a query sometimes got no reply for seconds, eclipse-zenoh 1.10.2: the put on the
        key is what a recorder relies on.)"""
        while not self._closed.is_set() and not self._got_config.is_set():
            try:
                replies = list(self.session.get(f"rt/{self.keys.robot}/config", timeout=1.0))
            except Exception:  # noqa: BLE001 - the session closed under us
                return
            for reply in replies:
                if reply.ok is not None and not self._got_config.is_set():
                    self._config = reply.ok.payload.to_bytes().decode(errors="replace")
                    self._got_config.set()
                    return
            self._closed.wait(0.2)

    def config(self, timeout_s: float = 5.0) -> str | None:
        """The run's resolved config TOML (queried from the publisher), or None."""
        self._got_config.wait(timeout_s)
        return self._config

    def take(self) -> tuple[list[bytes], list[Event]]:
        """Everything received since the last call: row messages and event records."""
        with self._lock:
            msgs, evs = self._msgs, self._events
            self._msgs, self._events = [], []
        return msgs, evs

    def close(self) -> None:
        self._closed.set()
        self._query.join(timeout=2.0)
        for s in self._subs:
            s.close()
        if self._own:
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


class _Stream:
    """One robot being recorded: its subscriber, its sinks (built at the first row, which shows n), its counters."""

    def __init__(self, robot: str, session: Any, path: str | None, sinks_for: SinksFor | None,
                 log: Callable[[str], None], config_wait_s: float, silence_s: float = 30.0) -> None:
        self.robot, self.path, self.sinks_for, self.log = robot, path, sinks_for, log
        self.config_wait_s = config_wait_s
        self.sub = TelemetrySubscriber(robot, session=session)
        self.fan = FanSink([], log=log, guard=True)  # a sink that fails is said once and left; the others go on
        self.n = self.rows = self.bad_rows = 0
        self.first_row: float | None = None
        self.gave_up = False
        self.early: list[Event] = []  # records received before the first row (the sinks need n)
        self.last_tick: int | None = None
        self.first_tick: int | None = None
        self.tick_gaps = 0  # ticks between consecutive rows received
        self.skips: list[tuple[int, int]] = []  # the Overrun records' (tick, skipped_to)
        self.ended_at: float | None = None
        self.last_row_at: float | None = None
        self.silence_s = silence_s
        self.silent = False  # its rows stopped for silence_s with no StreamEnd: taken as ended (its run died)

    def _open(self, n: int) -> None:
        self.n = n
        toml = self.sub.config(timeout_s=self.config_wait_s) or ""
        meta = {"mode": "record", "bus_robot": self.robot}
        if self.path:
            self.fan.sinks.append(make_sink(SinkSpec("mcap", {"path": self.path}), n, toml, meta))
        if self.sinks_for is not None:
            try:
                self.fan.sinks += list(self.sinks_for(self.robot, n, toml, meta))
            except Exception as exc:  # noqa: BLE001 - one robot's view must not stop the recording
                self.fan.faults.append(f"{self.robot}: its sinks could not be made: {exc}")
                self.log(f"rt-ctrl: {self.fan.faults[-1]}")
        self.first_row = time.monotonic()
        self.log(f"rt-ctrl record: receiving {n}-joint telemetry from rt/{self.robot}/telemetry")

    def poll(self) -> bool:
        """Hand what arrived to the sinks; True if rows arrived."""
        msgs, evs = self.sub.take()
        if msgs and not self.n:
            n = next((k for k in map(_joints, msgs) if k > 0), 0)
            if n:
                self._open(n)
            else:
                self.bad_rows += len(msgs)
                msgs = []
        if not self.n:
            self.early += evs
            return False
        if msgs:
            rows, bad = decode_rows(msgs, self.n)
            self.bad_rows += bad
            self._ticks(rows["tick"])
            self.fan.write_rows(rows)
            self.rows += len(rows)
        for ev in [*self.early, *evs]:
            if isinstance(ev, events.Overrun):
                self.skips.append((int(ev.tick), int(ev.skipped_to)))
            if isinstance(ev, events.Clock):
                self.fan.set_wall_start_ns(ev.wall_start_ns)
            else:
                self.fan.write_event(ev)
        self.early = []
        return bool(msgs)

    def _ticks(self, ticks: np.ndarray) -> None:
        if not len(ticks):
            return
        t = ticks.astype(np.int64)
        if self.last_tick is not None:
            t = np.concatenate([[self.last_tick], t])
        else:
            self.first_tick = int(t[0])
        self.tick_gaps += int(np.maximum(np.diff(t) - 1, 0).sum())
        self.last_tick = int(t[-1])

    def done(self, now: float, got_rows: bool) -> bool:
        """Ended: the StreamEnd came and every row it counts (or, for END_GRACE_S, nothing more); or given up;
        or silent for silence_s after its rows began (a run that died without its StreamEnd)."""
        if self.gave_up:
            return True
        if got_rows or self.last_row_at is None and self.first_row is not None:
            self.last_row_at = now
        end = self.sub.end
        if end is None:
            if self.last_row_at is not None and now - self.last_row_at > self.silence_s:
                self.silent = True
                return True
            return False
        if self.ended_at is None or got_rows:
            self.ended_at = now
        return self.rows + self.bad_rows >= end.rows or now - self.ended_at > END_GRACE_S

    def result(self) -> dict[str, Any]:
        """This robot's counts (see record_fleet)."""
        end = self.sub.end
        published = None if end is None else int(end.rows)
        skipped = sum(to - k - 1 for k, to in self.skips
                      if self.first_tick is not None and self.last_tick is not None
                      and k >= self.first_tick and to <= self.last_tick)
        return {"rows": self.rows, "n_joints": self.n, "ended": self.sub.ended.is_set(), "published": published,
                "missed": None if published is None else max(0, published - self.rows),
                "from_history": self.sub.from_history, "zenoh_missed": self.sub.zenoh_missed,
                "tick_gaps": max(0, self.tick_gaps - skipped), "undecodable_rows": self.bad_rows,
                "undecodable_events": self.sub.undecodable, "sink_faults": list(self.fan.faults), "path": self.path}

    def line(self) -> str:
        """The end's line: what it got and what it missed."""
        r = self.result()
        if r["published"] is None:
            why = (f"no row for {self.silence_s:g} s and no end of its stream: its run died?" if self.silent else
                   "its stream had not ended")
            got = f"{r['rows']} rows ({why}: published unknown)"
        else:
            got = f"{r['rows']} of {r['published']} rows published, missed {r['missed']}"
        return (f"rt-ctrl record: {self.robot}: {got}; {r['from_history']} from the publisher's cache; Zenoh "
                f"reported {r['zenoh_missed']} lost; {r['tick_gaps']} tick(s) missing that no overrun explains"
                + (f"; log {self.path}" if self.path else ""))

    def close(self) -> None:
        try:
            self.fan.close()
        finally:
            self.sub.close()


def _observer_session(source: dict[str, Any] | Sequence[str], robots: list[str]) -> Any:
    """The recorder's one session: from a [bus.zenoh] section (the fleet's routers and the observer's certificate),
    or plain, dialling these endpoints."""
    if isinstance(source, dict):
        cfg = zenoh_bus.ZenohConfig.from_section(dict(source), robots[0])
        if cfg.auth == "auto" and not cfg.tls_cert:
            raise ValueError(NO_CREDENTIALS)
        cfg.fleet = list(robots)  # the observer's ACL: every robot's keys, with the @adv rules of the history
    else:
        cfg = zenoh_bus.ZenohConfig(listen=[], connect=list(source), robot=robots[0])
    return zenoh_bus.open_session(cfg, "observer")


def _record(source: dict[str, Any] | Sequence[str], plans: list[tuple[str, str | None, SinksFor | None]],
            duration: float | None, wait_s: float, log: Callable[[str], None], stop: StopFlag | None) -> list[_Stream]:
    """Record each (robot, MCAP path or None, sinks_for) until every robot ended, or duration, or stop."""
    stop = stop or StopFlag()  # the caller installs the signal handlers (the command line does)
    session = _observer_session(source, [robot for robot, _, _ in plans])
    streams: list[_Stream] = []
    started = time.monotonic()
    try:
        for robot, path, sinks_for in plans:
            streams.append(_Stream(robot, session, path, sinks_for, log, min(wait_s, 5.0), silence_s=wait_s))
        while not stop.flag:
            time.sleep(POLL_S)
            now = time.monotonic()
            finished = [st.done(now, st.poll()) for st in streams]
            if all(finished):
                break
            if now - started > wait_s:
                for st in streams:
                    if st.first_row is None and not st.gave_up:
                        st.gave_up = True
                        if len(streams) > 1:
                            log(f"rt-ctrl record: no telemetry on rt/{st.robot}/telemetry within {wait_s:g} s")
                if all(st.gave_up for st in streams):
                    names = ", ".join(f"rt/{st.robot}/telemetry" for st in streams)
                    raise TimeoutError(f"no telemetry on {names} within {wait_s:g} s "
                                       f"(is a run publishing? telemetry.publish = true)")
            first = min((st.first_row for st in streams if st.first_row is not None), default=None)
            if duration is not None and first is not None and now - first > duration:
                break
    finally:
        for st in streams:
            st.close()
        zenoh_bus.close_session(session)
    for st in streams:
        if st.first_row is not None:
            log(st.line())
    return streams


def record_fleet(source: dict[str, Any] | Sequence[str], robots: Sequence[str], out_dir: str | None,
                 duration: float | None = None, *, sinks_for: SinksFor | None = None,
                 file_name: str = "{robot}.mcap", wait_s: float = 30.0, log: Callable[[str], None] = print,
                 stop: StopFlag | None = None) -> dict[str, Any]:
    """Record several robots' telemetry, one ordinary rt-ctrl log each, until every robot's run ended.

    Parameters
    ----------
    source : dict or list of str
        A `[bus.zenoh]` section (mode, connect, tls_*, auth: a fleet's routers and the observer's certificate),
        or endpoints to dial, plain.
    robots : list of str
        The robots, keys rt/{robot}/telemetry, rt/{robot}/event, rt/{robot}/config.
    out_dir : str or None
        Each robot's MCAP goes to out_dir/file_name (file_name's {robot} replaced); None: no MCAP. An existing
        file is replaced (the caller refuses one, as the command line does).
    duration : float, optional
        Stop this long (s) after the first row of any robot.
    sinks_for : callable, optional
        sinks_for(robot, n_joints, config_toml, metadata) -> list of sinks: a robot's further sinks, built at
        its first row (the fleet's Rerun view). A sink that fails is a fault of that robot only.
    wait_s : float
        A robot with no row within wait_s (s) is given up (the others go on); all of them: TimeoutError.
    stop : StopFlag, optional
        Ends it early (the caller's signal handlers set it).

    Returns
    -------
    dict
        "robots": per robot rows, n_joints, ended, published (its StreamEnd's rows; None: not ended), missed
        (published - rows), from_history (rows put before the recorder subscribed: the publisher's cache),
        zenoh_missed (samples Zenoh reported lost), tick_gaps (ticks missing between the rows received that
        no Overrun record explains), undecodable_rows, undecodable_events, sink_faults, path; and the totals
        rows, missed (None if a robot had not ended), ended (all), sink_faults.
    """
    robots = list(robots)
    if not robots:
        raise ValueError("record_fleet needs at least one robot")
    if len(set(robots)) != len(robots):
        raise ValueError("a robot is named twice")
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
    plans = [(r, None if out_dir is None else str(Path(out_dir) / file_name.format(robot=r)), sinks_for)
             for r in robots]
    per = {st.robot: st.result() for st in _record(source, plans, duration, wait_s, log, stop)}
    missed = [x["missed"] for x in per.values()]
    return {"robots": per, "rows": sum(x["rows"] for x in per.values()),
            "missed": None if None in missed else sum(missed), "ended": all(x["ended"] for x in per.values()),
            "sink_faults": [f for x in per.values() for f in x["sink_faults"]]}


def record(connect: list[str], robot: str, out: str | None, duration: float | None = None, *,
           sinks: Sequence[SinkSpec] = (), wait_s: float = 30.0, log: Callable[[str], None] = print,
           stop: StopFlag | None = None) -> dict[str, Any]:
    """Subscribe to one run's telemetry and write it to MCAP (and further sinks) until it ends.

    The one-robot case of record_fleet, dialling `connect`, plain. sinks: SinkSpecs built
    (telemetry.sinks.make) once the first row shows n. An events.Clock record goes to the sinks'
    set_wall_start_ns, every other record to write_event; `stop` ends it early (a StopFlag the caller's
    signal handlers set). Returns rows, n_joints, ended, the frames that did not decode
    (undecodable_rows, undecodable_events) and the sinks that failed (sink_faults: one line each; the
    others went on). TimeoutError when no row came within wait_s.
    """
    specs = list(sinks)

    def made(_robot: str, n: int, toml: str, meta: dict[str, str]) -> list[Sink]:
        return [make_sink(s, n, toml, meta) for s in specs]

    (st,) = _record(connect, [(robot, out, made if specs else None)], duration, wait_s, log, stop)
    res = st.result()
    return {k: res[k] for k in ("rows", "n_joints", "ended", "undecodable_rows", "undecodable_events", "sink_faults")}
