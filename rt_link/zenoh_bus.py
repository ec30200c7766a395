"""Zenoh transport: the controller and plant ports over Eclipse Zenoh (docs/wire-format.md).

Keys: rt/{robot}/state (plant -> controller), rt/{robot}/cmd (controller -> plant),
rt/{robot}/telemetry and rt/{robot}/event. Frames are the codec's (docs/wire-format.md). The
settings, the keys and the zenoh.Config values are plain data in rt_link.zenoh_config; this module
opens the sessions.

Receiving uses a subscriber with a RingChannel polled by try_recv(): no Python callback runs on
the hot path. Each poll drains the ring, counts every bad frame and keeps the newest valid one.
wait_* blocks in Handler.recv() (the GIL is released); since recv() has no timeout in the
Python API, a small waker thread ends the wait at its deadline by a session-local delete on the
same key (an empty sample, ignored by the receiver).

Endpoints by role (ZenohConfig.endpoints): the controller listens on `listen` and dials
`connect`; the plant and observers listen nowhere and dial `connect`, or the controller's
`listen` endpoints when `connect` is empty. Multicast and gossip scouting are off by default.

Security (docs/security.md): with credentials (tls_root_ca, tls_cert, tls_key) and auth "auto", every
link is Zenoh's TLS with mutual authentication, `tcp/` endpoints are used as `tls/` ones, no other link
protocol is accepted, and Zenoh's access control (rt_link.zenoh_security.acl_config) lets only
the holder of the plant's certificate put states and only the controller's put commands.
ZenohConfig.from_config refuses auth "auto" without credentials; auth "none" is plain TCP.

A received payload's length is checked before it is copied: only a payload of the frame's exact size
is copied out of Zenoh; one larger than any rt-ctrl frame is counted as foreign without a copy.
"""

from __future__ import annotations

import contextlib
import os
import stat
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh
from zenoh import ext

from rt_link.base import BusError, CmdMsg, ControllerPort, FramePolicy, PlantPort, Port, StateMsg, read_regular_file
from rt_link.codec import FOREIGN, KIND_STATE, MAX_JOINTS, frame_size, link_codecs
from rt_link.zenoh_config import Keys, ZenohConfig, _short  # Keys, ZenohConfig: also for the importers of this module

# no rt-ctrl frame of any joint count is longer: a longer payload is foreign, and never copied
MAX_FRAME = frame_size(KIND_STATE, MAX_JOINTS)
HEARTBEAT_S = 0.5  # an advanced publisher's heartbeat period (s): how soon a subscriber notices a lost sample


def open_session(cfg: ZenohConfig, role: str = "observer") -> zenoh.Session:
    """A Zenoh session for a node with this role (see ZenohConfig.endpoints).

    The certificate files are read first: a dialling session would otherwise retry for ever in silence.
    """
    conf = cfg.zenoh_config(role)
    for name in ("tls_root_ca", "tls_cert", "tls_key"):
        path = getattr(cfg, name)
        if path:
            _check_credential_file(name, path)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise BusError(f"zenoh: cannot open a {role} session: {_short(exc)}") from None


def _check_credential_file(name: str, path: str) -> None:
    """A readable, non-empty regular file (opened without blocking: a FIFO is refused, never waited on);
    the private key also private: owned by this user, no access for group or others."""
    try:
        st, data = read_regular_file(path, 1 << 20)
    except OSError as exc:
        raise BusError(f"bus.zenoh.{name}: cannot read {path}: {exc.strerror or exc}") from None
    if not data:
        raise BusError(f"bus.zenoh.{name}: cannot read {path}: empty file")
    if name == "tls_key" and (st.st_mode & 0o077 or st.st_uid != os.geteuid()):
        raise BusError(f"bus.zenoh.tls_key: {path} is readable by others (mode "
                       f"{stat.S_IMODE(st.st_mode):04o}, owner uid {st.st_uid}); make it private: chmod 600 {path}")


def open_router(listen: list[str], connect: list[str] | None = None, base: ZenohConfig | None = None) -> zenoh.Session:
    """A Zenoh session in router mode listening on `listen` (for `rt-ctrl router`); close() it when done.

    `base` gives the robot, auth and the router's credentials (ZenohConfig.from_config of the router's
    config, with the router's certificate): an authenticated router enforces the access control for its
    clients. Without `base`, a plain router.
    """
    b = base or ZenohConfig(auth="none")
    cfg = ZenohConfig(mode="router", listen=list(listen), connect=list(connect or []), robot=b.robot, auth=b.auth,
                      tls_root_ca=b.tls_root_ca, tls_cert=b.tls_cert, tls_key=b.tls_key,
                      multicast_scouting=b.multicast_scouting, gossip=b.gossip, overrides=dict(b.overrides))
    return open_session(cfg, "router")


class BytesPublisher:
    """A publisher of opaque payloads (telemetry, events): put() never blocks (drops when congested)."""

    def __init__(self, session: zenoh.Session, key: str, priority: zenoh.Priority = zenoh.Priority.DATA) -> None:
        self.key = key
        self._pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                              priority=priority)

    def put(self, payload: bytes | bytearray | memoryview) -> None:
        """Publish one payload."""
        self._pub.put(payload if isinstance(payload, (bytes, bytearray)) else bytes(payload))

    def matching(self) -> bool:
        """True if a subscriber matches the key now."""
        return _matching(self._pub)

    def close(self) -> None:
        _undeclare(self._pub)


class AdvancedBytesPublisher:
    """A BytesPublisher through zenoh.ext's advanced publisher: subscribers that join late or restart get the
    last `cache` samples (0: no cache), and they detect what they missed (publisher detection, a heartbeat).

    Every put carries this session's timestamp, so that a subscriber can tell the samples put before it
    subscribed (a late joiner's history) from the live ones. matching() asks a plain publisher declared on
    the same key, which puts nothing (the advanced publisher has no matching status).
    """

    def __init__(self, session: zenoh.Session, key: str, cache: int = 0, priority: zenoh.Priority = zenoh.Priority.DATA,
                 heartbeat_s: float = HEARTBEAT_S) -> None:
        if cache < 0:
            raise ValueError(f"cache must be >= 0 samples, got {cache}")
        self.key = key
        self._pub = ext.declare_advanced_publisher(
            session, key, congestion_control=zenoh.CongestionControl.DROP, priority=priority,
            cache=ext.CacheConfig(cache) if cache else None, publisher_detection=True,
            sample_miss_detection=ext.MissDetectionConfig(heartbeat=heartbeat_s))
        self._probe = session.declare_publisher(key)
        self._stamp = session.new_timestamp

    def put(self, payload: bytes | bytearray | memoryview) -> None:
        """Publish one payload (kept in the cache)."""
        self._pub.put(payload if isinstance(payload, (bytes, bytearray)) else bytes(payload), timestamp=self._stamp())

    def matching(self) -> bool:
        """True if a subscriber matches the key now."""
        return _matching(self._probe)

    def close(self) -> None:
        _undeclare(self._probe)
        _undeclare(self._pub)


class AdvancedSubscription:
    """zenoh.ext's advanced subscriber on one key, calling `callback(sample, before)` for each sample.

    It asks every publisher it detects (late ones too) for its cache, recovers samples a heartbeat shows
    missing while the cache still holds them, and counts the ones it could not get (`missed`, Zenoh's sample
    miss listener). `before` is True for a sample put before this subscriber was declared (by the sample's
    timestamp against this session's clock: a history sample; across hosts as exact as their clocks agree).
    """

    def __init__(self, session: zenoh.Session, key: str, callback: Callable[[zenoh.Sample, bool], None]) -> None:
        self.key = key
        self.missed = 0  # samples Zenoh reported lost for good
        self._lock = threading.Lock()
        joined = session.new_timestamp()

        def on_sample(sample: zenoh.Sample) -> None:
            ts = sample.timestamp
            callback(sample, ts is not None and ts.get_time_as_ntp64() < joined.get_time_as_ntp64())

        self._sub = ext.declare_advanced_subscriber(
            session, key, on_sample, history=ext.HistoryConfig(detect_late_publishers=True),
            recovery=ext.RecoveryConfig(heartbeat=True), subscriber_detection=True)
        self._miss = self._sub.sample_miss_listener(self._on_miss)

    def _on_miss(self, miss: Any) -> None:
        with self._lock:
            self.missed += int(miss.nb)

    def close(self) -> None:
        _undeclare(self._miss)
        _undeclare(self._sub)


def _matching(pub: zenoh.Publisher) -> bool:
    # matching_status is a MatchingStatus object, truthy even when nothing matches (eclipse-zenoh 1.10)
    return bool(pub.matching_status.matching)


def _undeclare(entity: Any) -> None:
    with contextlib.suppress(zenoh.ZError, RuntimeError):  # already gone, or in use by a blocked recv()
        entity.undeclare()


def close_session(session: zenoh.Session) -> None:
    """Close a session; a close that times out (a peer stopped mid-handshake, SIGSTOP) is not an error at the end."""
    with contextlib.suppress(zenoh.ZError):
        session.close()


class _Waker:
    """Ends a blocked Handler.recv() at a deadline by a session-local delete on the watched key."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._pub = session.declare_publisher(key, allowed_destination=zenoh.Locality.SESSION_LOCAL)
        self._cond = threading.Condition(threading.Lock())
        self.deadline: float | None = None  # time.monotonic() seconds
        self._until: float | None = None  # what the thread sleeps towards
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"zenoh-waker {key}", daemon=True)
        self._thread.start()

    def arm(self, deadline: float) -> None:
        with self._cond:
            self.deadline = deadline
            if self._until is None or deadline < self._until:
                self._cond.notify()

    def disarm(self) -> None:
        self.deadline = None  # a wake already on its way is harmless: the receiver ignores it

    def _run(self) -> None:
        cond = self._cond
        with cond:
            while not self._closed:
                d = self.deadline
                if d is None:
                    self._until = None
                    cond.wait()
                    continue
                left = d - time.monotonic()
                if left > 0:
                    self._until = d
                    cond.wait(left)
                    continue
                self.deadline = None
                try:
                    self._pub.delete()
                except zenoh.ZError:
                    return

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout=1.0)
        _undeclare(self._pub)


class ZenohPort(Port):
    """One side's session: a frame publisher, a ring subscriber and its receiver (role from the class).

    Receiving drains the ring, at most 2 * ring samples per poll (a flood cannot hold the loop); a wait
    blocks in recv() with the waker armed at its deadline.
    """

    def __init__(self, cfg: ZenohConfig, n: int, stale_ns: int | None = None, policy: FramePolicy | None = None,
                 now: Callable[[], int] | None = None) -> None:
        self.n = n
        self.policy = policy or FramePolicy()
        if now is not None:
            self.now = now
        self.cfg = cfg
        self.keys: Keys = cfg.keys
        k = self.keys
        tx_key, rx_key = (k.cmd, k.state) if self.role == "controller" else (k.state, k.cmd)
        self.codec, self._rx = link_codecs(self.role, n, self.policy, stale_ns, self.now)
        self._size = self._rx.codec.size  # the only payload length that can be a frame
        self.counters = self._rx.counters
        self.stamp_on_send = True  # write now() into the message's stamp_ns at send
        self._drain = range(2 * cfg.ring)
        self._waiting = False
        self._extra: list[BytesPublisher] = []
        self.session = open_session(cfg, self.role)
        try:
            self._pub = self.session.declare_publisher(
                tx_key, congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.REAL_TIME,
                express=True)
            self._sub = self.session.declare_subscriber(rx_key, zenoh.handlers.RingChannel(cfg.ring))
            # made now, so that its thread does not inherit a real-time policy or pinning set up later
            self._waker = _Waker(self.session, rx_key)
        except BaseException:
            self.session.close()
            raise
        self._recv_nowait = self._sub.try_recv  # a sample or None, straight from the ring (no extra call per poll)

    # -- receive ------------------------------------------------------------------------------

    def _recv_wait(self, timeout_s: float) -> zenoh.Sample | None:
        """One sample, or the waker's empty one at the deadline; None once the session is closed under us."""
        self._waker.arm(time.monotonic() + timeout_s)
        self._waiting = True
        try:
            return self._sub.recv()
        except zenoh.ZError:  # the session was closed under us
            return None
        finally:
            self._waiting = False
            self._waker.disarm()

    def _take(self, sample: zenoh.Sample, out: StateMsg | CmdMsg) -> bool:
        """Check one sample (its length before any copy) and load it into `out` if accepted."""
        payload = sample.payload
        n = len(payload)
        if n == self._size:  # the length first: only a frame-sized payload is copied
            try:
                return self._rx.feed(payload.to_bytes(), out)
            except Exception:  # noqa: BLE001 - no sample may stop a node
                self._unreadable()
        elif n:  # empty: a delete or our own wake-up, not a frame
            self._misfit(payload, out)
        return False

    def _misfit(self, payload: zenoh.ZBytes, out: StateMsg | CmdMsg) -> None:
        """A payload of the wrong length: longer than any rt-ctrl frame is foreign (never copied); a short
        or other-joint-count one is copied (at most MAX_FRAME bytes) for the codec to classify."""
        try:
            if len(payload) > MAX_FRAME:
                self._rx.checker.reject(FOREIGN)
            else:
                self._rx.feed(payload.to_bytes(), out)  # rejected: its length is not ours
        except Exception:  # noqa: BLE001 - no sample may stop a node
            self._unreadable()

    def _unreadable(self) -> None:
        with contextlib.suppress(Exception):
            self._rx.checker.reject(FOREIGN)

    # -- send, and the other publishers ---------------------------------------------------------

    def _send_frame(self, msg: StateMsg | CmdMsg) -> None:
        self._pub.put(self.codec.encode(msg))  # type: ignore[arg-type]

    def wait_matching(self, timeout_s: float = 0.0) -> bool:
        """Wait until the other side's subscriber matches this port's publisher; False on timeout."""
        deadline = time.monotonic() + timeout_s
        while not _matching(self._pub):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.001)
        return True

    def publisher(self, what: str) -> BytesPublisher:
        """A publisher on rt/{robot}/{what}, e.g. publisher("telemetry").put(payload); closed with the port."""
        if not what or any(c in what for c in "*$?#"):
            raise ValueError(f"bad key suffix {what!r}")
        prio = zenoh.Priority.DATA_LOW if what == "telemetry" else zenoh.Priority.DATA
        pub = BytesPublisher(self.session, self.keys.key(what), prio)
        self._extra.append(pub)
        return pub

    def publish_raw(self, key: str, payload: bytes | bytearray) -> None:
        """One put on any key from this port's session (not for the hot path)."""
        self.session.put(key, payload)

    def _release(self) -> None:
        if self._waiting:  # a recv() in another thread: closing the session ends it
            close_session(self.session)
        self._waker.close()
        for pub in self._extra:
            pub.close()
        _undeclare(self._sub)
        _undeclare(self._pub)
        if not self.session.is_closed():
            close_session(self.session)


class ZenohControllerPort(ZenohPort, ControllerPort):
    """The controller's port: subscribes rt/{robot}/state, publishes rt/{robot}/cmd."""


class ZenohPlantPort(ZenohPort, PlantPort):
    """The plant's port: subscribes rt/{robot}/cmd, publishes rt/{robot}/state."""


def open_controller(cfg: ZenohConfig, n: int, stale_ns: int | None = None,
                    policy: FramePolicy | None = None) -> ZenohControllerPort:
    """The controller's port (listens on cfg.listen by default); `policy` None: FramePolicy() defaults."""
    return ZenohControllerPort(cfg, n, stale_ns, policy)


def open_plant(cfg: ZenohConfig, n: int, stale_ns: int | None = None,
               policy: FramePolicy | None = None) -> ZenohPlantPort:
    """The plant's port (dials cfg.connect, or the controller's cfg.listen); `policy` None: FramePolicy()."""
    return ZenohPlantPort(cfg, n, stale_ns, policy)
