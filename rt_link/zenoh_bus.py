"""Zenoh transport: the controller and plant ports over Eclipse Zenoh (docs/wire-format.md).

Keys: rt/{robot}/state (plant -> controller), rt/{robot}/cmd (controller -> plant),
rt/{robot}/telemetry and rt/{robot}/event. Frames are the codec's (docs/wire-format.md).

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
import json
import os
import re
import stat
import threading
import time
from dataclasses import dataclass, field
from typing import Any, TypeVar

import zenoh

from rt_link.base import BusError, CmdMsg, ControllerPort, Counters, FramePolicy, PlantPort, StateMsg
from rt_link.codec import (
    FOREIGN,
    KIND_STATE,
    MAX_JOINTS,
    CmdCodec,
    FrameChecker,
    Receiver,
    StateCodec,
    frame_size,
)
from rt_link.zenoh_security import acl_config

ROLES = ("controller", "plant", "observer", "router")
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
AUTHS = ("auto", "none")
# no rt-ctrl frame of any joint count is longer: a longer payload is foreign, and never copied
MAX_FRAME = frame_size(KIND_STATE, MAX_JOINTS)
NO_CREDENTIALS = ("bus.zenoh.auth = \"auto\" needs certificates: run `rt-ctrl certs DIR` and set "
                  "bus.zenoh.tls_root_ca, tls_cert and tls_key to this node's files (docs/security.md), "
                  "or set bus.zenoh.auth = \"none\" for an unauthenticated bus")


@dataclass
class Keys:
    """The key expressions of one robot."""

    robot: str

    @property
    def state(self) -> str:
        return f"rt/{self.robot}/state"

    @property
    def cmd(self) -> str:
        return f"rt/{self.robot}/cmd"

    @property
    def telemetry(self) -> str:
        return f"rt/{self.robot}/telemetry"

    @property
    def event(self) -> str:
        return f"rt/{self.robot}/event"


@dataclass
class ZenohConfig:
    """The `[bus.zenoh]` section (plus `bus.robot`) and a few settings for code and tests."""

    mode: str = "peer"  # peer | client | router
    listen: list[str] = field(default_factory=lambda: [DEFAULT_LISTEN])
    connect: list[str] = field(default_factory=list)
    tls_root_ca: str = ""  # paths; passed to transport/link/tls/...
    tls_cert: str = ""
    tls_key: str = ""
    auth: str = "auto"  # "auto": TLS + mTLS + access control when the three tls_* files are set; "none": plain
    robot: str = "arm"
    ring: int = 16  # RingChannel capacity of the state/cmd subscribers
    multicast_scouting: bool = False
    gossip: bool = False
    overrides: dict[str, str] = field(default_factory=dict)  # raw JSON5 values by config path, applied last

    @classmethod
    def from_section(cls, section: dict[str, Any], robot: str = "arm") -> ZenohConfig:
        """From a `[bus.zenoh]` table (missing keys take the defaults)."""
        known = {"mode", "listen", "connect", "tls_root_ca", "tls_cert", "tls_key", "auth"}
        extra = set(section) - known
        if extra:
            raise ValueError(f"bus.zenoh: unknown key(s) {', '.join(sorted(extra))}")
        cfg = cls(robot=robot, **{k: (list(v) if isinstance(v, list) else v) for k, v in section.items()})
        cfg.validate()
        return cfg

    @classmethod
    def from_config(cls, config: Any) -> ZenohConfig:
        """From an rt_ctrl.config.Config; auth "auto" without credentials is a ValueError (NO_CREDENTIALS).

        `rt-ctrl run` and `sim --bus zenoh` give each node per-run credentials before they get here.
        """
        bus = config.section("bus")
        cfg = cls.from_section(dict(bus.get("zenoh", {})), robot=str(bus.get("robot", "arm")))
        if cfg.auth == "auto" and not cfg.tls_cert:
            raise ValueError(NO_CREDENTIALS)
        return cfg

    @property
    def keys(self) -> Keys:
        return Keys(self.robot)

    @property
    def authenticated(self) -> bool:
        """True when sessions use TLS with mutual authentication and the access control (auth "auto" with
        credentials). False means plain TCP that anyone who can reach the endpoint can drive."""
        return self.auth == "auto" and bool(self.tls_cert)

    def link_endpoints(self, role: str) -> tuple[list[str], list[str]]:
        """(listen, connect) as sessions use them: when authenticated, tcp/ endpoints become tls/ ones."""
        listen, connect = self.endpoints(role)
        if self.authenticated:
            listen, connect = [_as_tls(e) for e in listen], [_as_tls(e) for e in connect]
        return listen, connect

    def validate(self) -> None:
        """Raise ValueError naming the first bad setting."""
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"bus.zenoh.mode = {self.mode!r} is not one of peer, client, router")
        if not self.robot or any(c in self.robot for c in "/*$?#"):
            raise ValueError(f"bus.robot = {self.robot!r} must be a non-empty key chunk (no / * $ ? #)")
        for name in ("listen", "connect"):
            eps = getattr(self, name)
            if not isinstance(eps, list) or not all(isinstance(e, str) and "/" in e for e in eps):
                raise ValueError(f"bus.zenoh.{name} must be a list of endpoints like {DEFAULT_LISTEN!r}")
        if self.ring < 1:
            raise ValueError("ring capacity must be >= 1")
        if bool(self.tls_cert) != bool(self.tls_key):
            raise ValueError("bus.zenoh: tls_cert and tls_key go together")
        if self.auth not in AUTHS:
            raise ValueError(f"bus.zenoh.auth = {self.auth!r} is not one of {', '.join(AUTHS)}")
        if self.authenticated:
            if not self.tls_root_ca:
                raise ValueError("bus.zenoh: tls_cert needs tls_root_ca (the CA that signed every node's certificate)")
            for name in ("listen", "connect"):
                for e in getattr(self, name):
                    if not e.startswith(("tcp/", "tls/")):
                        raise ValueError(f"bus.zenoh.{name}: {e!r}: with credentials only tls/ (or tcp/, used as "
                                         "tls/) endpoints are allowed")

    def endpoints(self, role: str) -> tuple[list[str], list[str]]:
        """(listen, connect) endpoints of a node with this role."""
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}")
        if role in ("controller", "router"):
            listen = [] if self.mode == "client" else list(self.listen)
            connect = list(self.connect)
        else:
            listen = []
            connect = list(self.connect or self.listen)
        if self.mode == "client" and not connect:
            raise ValueError("bus.zenoh: mode 'client' needs a router in bus.zenoh.connect")
        return listen, connect

    def zenoh_config(self, role: str) -> zenoh.Config:
        """The zenoh.Config of a node with this role."""
        conf = zenoh.Config()
        for key, value in self.zenoh_values(role).items():
            try:
                conf.insert_json5(key, value)
            except Exception as exc:  # zenoh raises ZError, whose text names the key
                raise ValueError(f"zenoh config {key} = {value}: {_short(exc)}") from None
        return conf

    def zenoh_values(self, role: str) -> dict[str, str]:
        """The JSON5 values by config path that zenoh_config inserts (for docs, tests and debugging)."""
        self.validate()
        listen, connect = self.link_endpoints(role)
        mode = "router" if role == "router" else self.mode
        values: dict[str, str] = {
            "mode": json.dumps(mode),
            "listen/endpoints": json.dumps(listen),
            "connect/endpoints": json.dumps(connect),
            "scouting/multicast/enabled": json.dumps(self.multicast_scouting),
            "scouting/gossip/enabled": json.dumps(self.gossip),
            # dial again soon when the other side is not up yet (the default starts at 1 s)
            "connect/retry": json.dumps({"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}),
        }
        tls = "transport/link/tls/"
        if self.tls_root_ca:
            values[tls + "root_ca_certificate"] = json.dumps(self.tls_root_ca)
        if self.tls_cert:
            for side in ("listen", "connect"):
                values[f"{tls}{side}_certificate"] = json.dumps(self.tls_cert)
                values[f"{tls}{side}_private_key"] = json.dumps(self.tls_key)
            if self.tls_root_ca:
                values[tls + "enable_mtls"] = "true"
        if self.authenticated:
            values[tls + "verify_name_on_connect"] = "true"  # the dialled name must be in the peer's certificate
            values["transport/link/protocols"] = json.dumps(["tls"])  # no plain link, in or out
            # clients trust their router to carry the data; the router checks who put what (same ACL)
            trust_router = self.mode == "client" and role != "router"
            values["access_control"] = json.dumps(acl_config(self.robot, trust_router=trust_router))
        values.update(self.overrides)
        return values


def _as_tls(endpoint: str) -> str:
    return "tls/" + endpoint[4:] if endpoint.startswith("tcp/") else endpoint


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
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise BusError(f"bus.zenoh.{name}: cannot read {path}: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise BusError(f"bus.zenoh.{name}: cannot read {path}: not a regular file")
        if not os.read(fd, 1 << 20):
            raise BusError(f"bus.zenoh.{name}: cannot read {path}: empty file")
        if name == "tls_key" and (st.st_mode & 0o077 or st.st_uid != os.geteuid()):
            raise BusError(f"bus.zenoh.tls_key: {path} is readable by others (mode "
                           f"{stat.S_IMODE(st.st_mode):04o}, owner uid {st.st_uid}); make it private: chmod 600 {path}")
    except OSError as exc:
        raise BusError(f"bus.zenoh.{name}: cannot read {path}: {exc.strerror or exc}") from None
    finally:
        os.close(fd)


def _short(exc: BaseException) -> str:
    """Zenoh's error text without the Rust source locations."""
    return re.sub(r" at /\S+?\.rs:\d+\.?", "", str(exc)).strip()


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


def _matching(pub: zenoh.Publisher) -> bool:
    # matching_status is a MatchingStatus object, truthy even when nothing matches (eclipse-zenoh 1.10)
    return bool(pub.matching_status.matching)


def _undeclare(entity: Any) -> None:
    with contextlib.suppress(zenoh.ZError, RuntimeError):  # already gone, or in use by a blocked recv()
        entity.undeclare()


def _nothing() -> None:
    return None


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


class _ZenohEnd:
    """One side's session: a frame publisher and a ring subscriber with its receiver."""

    def __init__(self, cfg: ZenohConfig, role: str, tx_key: str, rx_key: str, tx_codec: StateCodec | CmdCodec,
                 rx: Receiver) -> None:
        self.cfg = cfg
        self.keys = cfg.keys
        self.session = open_session(cfg, role)
        try:
            self._declare(cfg, tx_key, rx_key)
        except BaseException:
            self.session.close()
            raise
        self.codec = tx_codec
        self.rx = rx
        self._size = rx.codec.size  # the only payload length that can be a frame
        self.counters: Counters = rx.counters
        self.stamp_on_send = True  # write CLOCK_MONOTONIC into the message's stamp_ns at send
        self._drain = range(2 * cfg.ring)
        self._try_recv = self._sub.try_recv
        self._waiting = False
        self._closed = False
        self._extra: list[BytesPublisher] = []

    def _declare(self, cfg: ZenohConfig, tx_key: str, rx_key: str) -> None:
        self._pub = self.session.declare_publisher(
            tx_key, congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.REAL_TIME,
            express=True)
        self._sub = self.session.declare_subscriber(rx_key, zenoh.handlers.RingChannel(cfg.ring))
        # made now, so that its thread does not inherit a real-time policy or pinning set up later
        self._waker = _Waker(self.session, rx_key)

    # -- receive ------------------------------------------------------------------------------

    def poll(self, out: StateMsg | CmdMsg) -> bool:
        """Drain the ring: count every bad frame, load each accepted one (so the newest wins).

        At most 2 * ring samples per call, so a flood cannot hold the loop.
        """
        got = False
        try_recv = self._try_recv
        feed = self.rx.feed
        size = self._size
        for _ in self._drain:
            sample = try_recv()
            if sample is None:
                break
            payload = sample.payload
            if len(payload) == size:  # the length first: only a frame-sized payload is copied
                try:
                    if feed(payload.to_bytes(), out):
                        got = True
                except Exception:  # noqa: BLE001 - no sample may stop a node
                    self._unreadable()
            elif payload:  # empty: a delete or our own wake-up, not a frame
                self._misfit(payload, out)
        return got

    def take(self, sample: zenoh.Sample, out: StateMsg | CmdMsg) -> bool:
        """Check one sample (its length before any copy) and load it into `out` if accepted."""
        payload = sample.payload
        n = len(payload)
        if not n:  # a delete or our own wake-up, not a frame
            return False
        if n != self._size:
            self._misfit(payload, out)
            return False
        try:
            return self.rx.feed(payload.to_bytes(), out)
        except Exception:  # noqa: BLE001 - no sample may stop a node
            self._unreadable()
            return False

    def _misfit(self, payload: zenoh.ZBytes, out: StateMsg | CmdMsg) -> None:
        """A payload of the wrong length: longer than any rt-ctrl frame is foreign (never copied); a short
        or other-joint-count one is copied (at most MAX_FRAME bytes) for the codec to classify."""
        try:
            if len(payload) > MAX_FRAME:
                self.rx.checker.reject(FOREIGN)
            else:
                self.rx.feed(payload.to_bytes(), out)  # rejected: its length is not ours
        except Exception:  # noqa: BLE001 - no sample may stop a node
            self._unreadable()

    def _unreadable(self) -> None:
        with contextlib.suppress(Exception):
            self.rx.checker.reject(FOREIGN)

    def wait(self, out: StateMsg | CmdMsg, timeout_s: float) -> bool:
        """Block in recv() until a valid frame arrives or the deadline passes."""
        if self._closed:
            return False
        if self.poll(out):
            return True
        if timeout_s <= 0:
            return False
        deadline = time.monotonic() + timeout_s
        self._waker.arm(deadline)
        self._waiting = True
        recv = self._sub.recv
        take = self.take
        try:
            while True:
                try:
                    sample = recv()
                except zenoh.ZError:  # the session was closed under us
                    return False
                if take(sample, out):
                    self.poll(out)  # anything newer already queued
                    return True
                if time.monotonic() >= deadline:
                    return False
        finally:
            self._waiting = False
            self._waker.disarm()

    # -- send ---------------------------------------------------------------------------------

    def send(self, msg: StateMsg | CmdMsg) -> None:
        if self.stamp_on_send:
            msg.stamp_ns = time.monotonic_ns()
        self._pub.put(self.codec.encode(msg))  # type: ignore[arg-type]

    def wait_matching(self, timeout_s: float) -> bool:
        """Wait until a subscriber on the other side matches our publisher; False on timeout."""
        deadline = time.monotonic() + timeout_s
        while not _matching(self._pub):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.001)
        return True

    def publisher(self, what: str) -> BytesPublisher:
        """A publisher on rt/{robot}/{what} (e.g. "telemetry", "event") from this session."""
        if not what or any(c in what for c in "*$?#"):
            raise ValueError(f"bad key suffix {what!r}")
        prio = zenoh.Priority.DATA_LOW if what == "telemetry" else zenoh.Priority.DATA
        pub = BytesPublisher(self.session, f"rt/{self.keys.robot}/{what}", prio)
        self._extra.append(pub)
        return pub

    def publish_raw(self, key: str, payload: bytes | bytearray) -> None:
        """One put on any key from this session (not for the hot path)."""
        self.session.put(key, payload)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._waiting:  # a recv() in another thread: closing the session ends it
            self.session.close()
        self._waker.close()
        for pub in self._extra:
            pub.close()
        _undeclare(self._sub)
        _undeclare(self._pub)
        self._try_recv = _nothing  # poll after close: False
        if not self.session.is_closed():
            self.session.close()


_P = TypeVar("_P", bound="_ZenohPort")


class _ZenohPort:
    """What both Zenoh ports share: start-up matching, extra publishers, stamping, closing."""

    end: _ZenohEnd

    @property
    def session(self) -> zenoh.Session:
        return self.end.session

    @property
    def stamp_on_send(self) -> bool:
        """True (default): send() writes CLOCK_MONOTONIC into the message's stamp_ns."""
        return self.end.stamp_on_send

    @stamp_on_send.setter
    def stamp_on_send(self, value: bool) -> None:
        self.end.stamp_on_send = value

    def wait_matching(self, timeout_s: float) -> bool:
        """Wait until the other side's subscriber matches this port's publisher; False on timeout."""
        return self.end.wait_matching(timeout_s)

    def publisher(self, what: str) -> BytesPublisher:
        """A publisher on rt/{robot}/{what}, e.g. publisher("telemetry").put(payload); closed with the port."""
        return self.end.publisher(what)

    def publish_raw(self, key: str, payload: bytes | bytearray) -> None:
        """One put on any key from this port's session (not for the hot path)."""
        self.end.publish_raw(key, payload)

    def close(self) -> None:
        self.end.close()

    def __enter__(self: _P) -> _P:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ZenohControllerPort(_ZenohPort, ControllerPort):
    """The controller's port: subscribes rt/{robot}/state, publishes rt/{robot}/cmd."""

    def __init__(self, cfg: ZenohConfig, n: int, stale_ns: int | None = None,
                 policy: FramePolicy | None = None) -> None:
        self.n = n
        self.policy = policy or FramePolicy()
        k = cfg.keys
        pol = self.policy
        self.end = _ZenohEnd(cfg, "controller", k.cmd, k.state, CmdCodec(n, policy=pol),
                             Receiver(StateCodec(n, policy=pol), FrameChecker(n, stale_ns, policy=pol)))
        self.counters = self.end.counters

    def poll_state(self, out: StateMsg) -> bool:
        return self.end.poll(out)

    def wait_state(self, out: StateMsg, timeout_s: float) -> bool:
        return self.end.wait(out, timeout_s)

    def send_cmd(self, cmd: CmdMsg) -> None:
        self.end.send(cmd)


class ZenohPlantPort(_ZenohPort, PlantPort):
    """The plant's port: subscribes rt/{robot}/cmd, publishes rt/{robot}/state."""

    def __init__(self, cfg: ZenohConfig, n: int, stale_ns: int | None = None,
                 policy: FramePolicy | None = None) -> None:
        self.n = n
        self.policy = policy or FramePolicy()
        k = cfg.keys
        pol = self.policy
        self.end = _ZenohEnd(cfg, "plant", k.state, k.cmd, StateCodec(n, policy=pol),
                             Receiver(CmdCodec(n, policy=pol), FrameChecker(n, stale_ns, policy=pol)))
        self.counters = self.end.counters

    def poll_cmd(self, out: CmdMsg) -> bool:
        return self.end.poll(out)

    def wait_cmd(self, out: CmdMsg, timeout_s: float) -> bool:
        return self.end.wait(out, timeout_s)

    def send_state(self, state: StateMsg) -> None:
        self.end.send(state)


def open_controller(cfg: ZenohConfig, n: int, stale_ns: int | None = None,
                    policy: FramePolicy | None = None) -> ZenohControllerPort:
    """The controller's port (listens on cfg.listen by default); `policy` None: FramePolicy() defaults."""
    return ZenohControllerPort(cfg, n, stale_ns, policy)


def open_plant(cfg: ZenohConfig, n: int, stale_ns: int | None = None,
               policy: FramePolicy | None = None) -> ZenohPlantPort:
    """The plant's port (dials cfg.connect, or the controller's cfg.listen); `policy` None: FramePolicy()."""
    return ZenohPlantPort(cfg, n, stale_ns, policy)
