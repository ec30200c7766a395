"""CAN transport: the controller-plant link over python-can, frames described by rtctrl.dbc.

Classic CAN (the default, 8-byte frames): one cycle of one direction is a HEAD frame (sequence,
time, ack, flags) followed by one frame per joint (state: q and dq as 24-bit integers; command:
tau as a 32-bit integer). Every frame carries a CRC-8 (SAE J1850) over a per-frame data ID, the
run id and the payload, and a 4-bit alive counter that ties the joint frames to their HEAD. A
message is delivered only when the HEAD and every joint frame of the same cycle arrived and passed
their checks. CAN FD (fd = true): one 64-byte frame per message, float64 values where they fit
(else float32), a CRC-32, a run tag and the sender's 64-bit stamp; a state of 5..8 joints is two
frames (q, then dq). SecOC (fd and secoc = true): the same frames secured, each authenticated by a
truncated AES-128-CMAC over the data ID, the run id, the frame and a time-based freshness value;
nothing else is accepted on a secured port. Every format carries 1..8 joints; `load_notes` checks
that a bus with a physical bit rate can carry them at the control rate.

Every mode checks plausibility as well as integrity: physical bounds (FramePolicy), a bounded
sequence window that never adopts a forward jump beyond FramePolicy.max_seq_jump, lengths before
any unpacking. The decoders never raise. The layouts, scales and rules are in docs/can.md.

The frames themselves (layouts, CRCs, scales, the MAC, the sequence window, the encoder and the
decoder) are pure code in rt_link.can_wire: a precompiled integer codec (cantools is far slower per
frame) that the test suite checks bit for bit against cantools reading rtctrl.dbc. This module has
the SecOC key files, the configuration, opening the python-can bus and the ports.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import ipaddress
import json
import logging
import os
import secrets
import shutil
import socket
import stat
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from rt_link.base import BusError, CmdMsg, ControllerPort, FramePolicy, PlantPort, Port, StateMsg, read_regular_file
from rt_link.can_wire import (
    KIND_CMD,
    KIND_STATE,
    SECOC_KEY_BYTES,
    SECOC_WINDOW_MS,
    CanCounters,
    Decoder,
    Encoder,
    check_bus_load,
    check_joints,
)

DBC_PATH = Path(__file__).with_name("rtctrl.dbc")
SECOC_KEY_MAX_FILE = 4096  # bytes read from a key file at most
MAX_DRAIN = 64  # frames read by one poll at most (the rest wait for the next poll): a flood costs a tick at most
# about 64 checks (≤ 0.5 ms), and a legitimate tick needs n + 1 classic frames or one FD frame
UDP_DEFAULT_GROUP = "239.74.163.2"  # python-can's IPv4 group; its IPv6 default needs an IPv6 mcast route
NO_BITRATE_INTERFACES = ("virtual", "udp_multicast")  # python-can interfaces without a physical bit rate
FD_MAX_DATA_BITRATE = 8_000_000  # the fastest usual CAN FD data phase (bit/s): what no bit rate can beat


class CanBusError(BusError):
    """The CAN bus could not be opened or used; the message says why and what to do."""


# =============================================================================================
# SecOC key files (the authenticator is rt_link.can_wire.SecOCAuth)
# =============================================================================================


def make_secoc_key(path: Path) -> None:
    """Write a fresh random 128-bit key to `path` as 32 hex digits, file mode 0600 (replaces an old file)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    try:
        os.fchmod(fd, 0o600)  # whatever the umask
        os.write(fd, (secrets.token_bytes(SECOC_KEY_BYTES).hex() + "\n").encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    try:
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)
        raise


def load_secoc_key(path: str | Path) -> bytes:
    """The 16-byte key in a key file (32 hex digits); CanBusError (one line) if it is missing, open to others or bad.

    The file must be a regular file of this user with no access for group or others (mode 0600 or 0400).
    """
    p = str(path)
    if not p:
        raise CanBusError("CAN: bus.can.secoc = true needs a key: bus.can.secoc_key is empty (rt-ctrl run makes "
                          "a per-run key; separate nodes share a key file, docs/can.md)")
    try:
        st, raw = read_regular_file(p, SECOC_KEY_MAX_FILE + 1)
    except OSError as e:
        if e.errno == errno.EINVAL:
            raise CanBusError(f"CAN: the SecOC key file {p} is not a regular file") from None
        raise CanBusError(f"CAN: cannot read the SecOC key file {p}: {e.strerror or e}") from None
    if st.st_mode & 0o077:
        raise CanBusError(f"CAN: the SecOC key file {p} has mode {stat.S_IMODE(st.st_mode):04o}; it must not "
                          f"be readable by group or others (chmod 600 {p})")
    if st.st_uid != os.geteuid():
        raise CanBusError(f"CAN: the SecOC key file {p} belongs to uid {st.st_uid}, not to this user "
                          f"(uid {os.geteuid()})")
    text = raw.decode("ascii", "replace").strip() if len(raw) <= SECOC_KEY_MAX_FILE else ""
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != SECOC_KEY_BYTES:
        raise CanBusError(f"CAN: the SecOC key file {p} must hold {2 * SECOC_KEY_BYTES} hex digits "
                          f"({SECOC_KEY_BYTES} bytes, AES-128); make one with can_bus.make_secoc_key")
    return key



# =============================================================================================
# Configuration and bus
# =============================================================================================


@dataclass
class CanConfig:
    """[bus.can]: any python-can interface. Extra keys go to can.Bus() through `options`."""

    interface: str = "virtual"
    channel: str = "rtctrl"
    fd: bool = False
    bitrate: int = 1_000_000
    data_bitrate: int = 0  # CAN FD data phase, bit/s (python-can's name); 0 = not known
    rate_hz: float = 0.0  # the control rate (run.rate_hz of a Config), for the bus-load check; 0 = no check
    port: int = 43113  # udp_multicast only
    loopback_only: bool = True  # udp_multicast: send through lo only, never out of a real interface
    resync_ms: float = 1000.0  # silence after which the receiver may re-anchor its sequence window
    secoc: bool = False  # SecOC-style authentication (truncated MAC + freshness value; CAN FD)
    secoc_key: str = ""  # path of the key file ("" = the per-run key that `rt-ctrl run` makes)
    secoc_window_ms: float = SECOC_WINDOW_MS  # freshness: |receiver's clock - sender's freshness value| at most
    options: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def coerce(cls, cfg: Any) -> CanConfig:
        """A CanConfig from a CanConfig, a rt_ctrl Config (its [bus.can]) or a mapping."""
        if isinstance(cfg, CanConfig):
            return cfg
        if cfg is None:
            return cls()
        rate = None
        if hasattr(cfg, "section"):
            rate = cfg.section("run").get("rate_hz")
            cfg = cfg.section("bus.can")
        d = dict(cfg)
        if rate is not None:
            d.setdefault("rate_hz", rate)
        known = {k: d.pop(k) for k in list(d) if k in cls.__dataclass_fields__ and k != "options"}
        opts = dict(d.pop("options", {}) or {})
        opts.update(d)  # unknown keys: interface-specific can.Bus() arguments
        c = cls(**known, options=opts)
        c.fd = bool(c.fd)
        c.secoc = bool(c.secoc)
        c.secoc_key = str(c.secoc_key)
        c.bitrate = int(c.bitrate)
        c.data_bitrate = int(c.data_bitrate)
        c.rate_hz = float(c.rate_hz)
        c.secoc_window_ms = float(c.secoc_window_ms)
        return c

    @classmethod
    def from_config(cls, config: Any) -> CanConfig:
        """The [bus.can] section of a rt_ctrl Config (same as `coerce`)."""
        return cls.coerce(config)


def _is_ip(s: str) -> bool:
    try:
        ipaddress.ip_address(s)
    except ValueError:
        return False
    return True


def socketcan_links() -> list[str]:
    """The SocketCAN netdevs of this host (can*, vcan*, ...: link type 280), by name."""
    net = Path("/sys/class/net")
    out = []
    with contextlib.suppress(OSError):
        for d in sorted(net.iterdir()):
            with contextlib.suppress(OSError):
                if (d / "type").read_text().strip() == "280":  # ARPHRD_CAN
                    out.append(d.name)
    return out


def _available_channels(iface: str) -> str:
    """What channels `iface` offers here, as text for an error message."""
    if iface == "socketcan":
        links = socketcan_links()
        return ", ".join(links) if links else "none (no SocketCAN netdev on this host)"
    if iface == "virtual":
        return "any name"
    if iface == "udp_multicast":
        return f"an IPv4 multicast group, e.g. {UDP_DEFAULT_GROUP}"
    try:
        with _quiet_can_logging():
            found = can.detect_available_configs(interfaces=[iface])
    except Exception:  # noqa: BLE001 - a backend's detection may fail in any way: then nothing is known
        found = []
    chans = sorted({str(c.get("channel")) for c in found if c.get("channel") is not None})
    return ", ".join(chans) if chans else "none detected"


@contextlib.contextmanager
def _quiet_can_logging() -> Iterator[list[logging.LogRecord]]:
    """Hold python-can's log records (backend import warnings) back while a bus opens; re-emitted on success."""
    lg = logging.getLogger("can")
    records: list[logging.LogRecord] = []

    class _Hold(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record)

    h = _Hold()
    propagate = lg.propagate
    lg.addHandler(h)
    lg.propagate = False
    try:
        yield records
    finally:
        lg.removeHandler(h)
        lg.propagate = propagate


def _one_line(x: object) -> str:
    return " ".join(str(x).split())


def open_bus(cfg: CanConfig) -> can.BusABC:
    """Open the python-can bus for `cfg`; CanBusError (one line: the interface, the reason, what exists) if not."""
    kw = dict(cfg.options)
    iface = cfg.interface
    channel: Any = cfg.channel
    if iface not in can.VALID_INTERFACES:
        known = ", ".join(sorted(can.VALID_INTERFACES))
        raise CanBusError(f"CAN: unknown interface {iface!r} (python-can has: {known})")
    if iface == "udp_multicast":
        if _is_ip(cfg.channel) and not ipaddress.ip_address(cfg.channel).is_multicast:
            raise CanBusError(f"CAN: udp_multicast channel {cfg.channel!r} is not a multicast group (use an IPv4 "
                              f"address in 224.0.0.0/4, e.g. {UDP_DEFAULT_GROUP})")
        channel = cfg.channel if _is_ip(cfg.channel) else UDP_DEFAULT_GROUP
        kw.setdefault("port", cfg.port)
        kw.setdefault("fd", cfg.fd)
    elif iface == "virtual":
        kw.setdefault("receive_own_messages", False)
    elif iface == "socketcan":
        kw.setdefault("fd", cfg.fd)
    else:
        kw.setdefault("bitrate", cfg.bitrate)
        if cfg.fd:
            kw.setdefault("fd", True)
            if cfg.data_bitrate:
                kw.setdefault("data_bitrate", cfg.data_bitrate)
    try:
        with _quiet_can_logging() as held:
            bus = can.Bus(interface=iface, channel=channel, **kw)
    except Exception as e:  # noqa: BLE001 - python-can backends raise anything (OSError, NameError, ...)
        hint = {"socketcan": "; is the link up? (docs/can.md: ip link add/set ... type vcan|can)",
                "udp_multicast": "; needs msgpack and an IPv4 multicast route (docs/can.md)"}.get(iface, "")
        cause = e.__cause__ if e.__cause__ is not None else e
        raise CanBusError(f"CAN: cannot open {iface} channel {channel!r}: {_one_line(cause) or type(cause).__name__}"
                          f" (available {iface} channels: {_available_channels(iface)}){hint}") from None
    for r in held:  # opened: the backend's warnings go where they would have gone
        logging.getLogger(r.name).handle(r)
    if iface == "udp_multicast" and cfg.loopback_only:
        _udp_loopback_only(bus, channel)
    return bus


def _udp_loopback_only(bus: can.BusABC, channel: str) -> None:
    """Keep udp_multicast traffic on the loopback interface (python-can has no option for it).

    python-can joins the group on the interface of the route to it; we send through lo and join
    the group on lo as well, so two processes on one host (or one network namespace) talk whatever
    the routes say, and no data frame leaves through a real interface.
    """
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if sock is None or ipaddress.ip_address(channel).version != 4:
        return
    lo = socket.inet_aton("127.0.0.1")
    try:
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, lo)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    except OSError as e:
        bus.shutdown()
        raise CanBusError(f"CAN: udp_multicast cannot be kept on loopback: {e}") from None
    try:
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton(channel) + lo)
    except OSError as e:
        if e.errno != errno.EADDRINUSE:  # EADDRINUSE: the route to the group is lo, already joined there
            bus.shutdown()
            raise CanBusError(f"CAN: udp_multicast cannot join {channel} on loopback: {e}") from None



# =============================================================================================
# Bus load (the frames' worst-case bits: rt_link.can_wire.bus_load)
# =============================================================================================


def parse_link_bitrates(ip_json: str) -> tuple[int, int] | None:
    """(bitrate, data bitrate or 0) of a SocketCAN link from `ip -details -json link show dev X`; (0, 0) for a
    link without bit timing (vcan, vxcan: no physical bus); None if the text says neither."""
    try:
        info = json.loads(ip_json)[0]["linkinfo"]
    except (ValueError, LookupError, TypeError):
        return None
    if not isinstance(info, dict):
        return None
    data = info.get("info_data")
    bt = data.get("bittiming") if isinstance(data, dict) else None
    if not isinstance(bt, dict):
        return (0, 0) if info.get("info_kind") in ("vcan", "vxcan") else None
    dbt = data.get("data_bittiming") if isinstance(data, dict) else None
    try:
        return int(bt["bitrate"]), int(dbt["bitrate"]) if isinstance(dbt, dict) else 0
    except (KeyError, TypeError, ValueError):
        return None


def link_bitrates(channel: str) -> tuple[int, int] | None:
    """What `parse_link_bitrates` finds for a SocketCAN link of this host (None: no `ip`, no such link, unknown)."""
    ip = shutil.which("ip")
    if ip is None:
        return None
    try:
        r = subprocess.run([ip, "-details", "-json", "link", "show", "dev", channel], capture_output=True,
                           text=True, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return parse_link_bitrates(r.stdout) if r.returncode == 0 else None


def physical_bitrates(cfg: CanConfig) -> tuple[int, int] | None:
    """(bitrate, data bitrate; 0 = not known) of the bus `cfg` opens, or None for a bus without a physical bit
    rate (python-can `virtual` and `udp_multicast`, a vcan link). SocketCAN: what the kernel says of the link
    (set with `ip link`), else bus.can.bitrate and bus.can.data_bitrate."""
    if cfg.interface in NO_BITRATE_INTERFACES:
        return None
    if cfg.interface == "socketcan":
        got = link_bitrates(cfg.channel)
        if got == (0, 0):
            return None
        if got is not None:
            return got
    return cfg.bitrate, cfg.data_bitrate


def load_notes(cfg: Any, n: int, rate_hz: float | None = None) -> list[str]:
    """Warning lines about the bus load of n joints at rate_hz (default: `cfg.rate_hz`, the config's run.rate_hz);
    CanBusError (one line) when the bus cannot carry them. Nothing for a bus without a physical bit rate or an
    unknown rate (0).

    Classic frames, and FD with a known data bit rate, are refused above 100 % of the worst-case bus time and
    warned about above 80 % (can_wire.check_bus_load). FD with an unknown data bit rate is refused only if no
    data bit rate up to FD_MAX_DATA_BITRATE fits, and warned about as unchecked.
    """
    cfg = CanConfig.coerce(cfg)
    rate = cfg.rate_hz if rate_hz is None else float(rate_hz)
    rates = physical_bitrates(cfg)
    if rates is None or not rate > 0:
        return []
    bitrate, data_bitrate = rates
    fmt = "secoc" if cfg.secoc else "fd" if cfg.fd else "classic"
    try:
        if fmt == "classic" or data_bitrate:
            note = check_bus_load(n, rate, bitrate, fmt, data_bitrate)
            return [note] if note else []
        check_bus_load(n, rate, bitrate, fmt, FD_MAX_DATA_BITRATE)
    except ValueError as exc:
        raise CanBusError(str(exc)) from None
    return [f"CAN: the CAN FD data bit rate of {cfg.interface} {cfg.channel!r} is not known, so the bus "
            f"load of {n} joints at {rate:g} Hz is not checked; set bus.can.data_bitrate (docs/can.md)"]



# =============================================================================================
# Ports
# =============================================================================================


def _message(can_id: int, data: bytes, fd: bool) -> can.Message:
    return can.Message(arbitration_id=can_id, is_extended_id=False, is_fd=fd, bitrate_switch=fd, data=data,
                       check=False)


class _Tx(Encoder):
    """The encoder of rt_link.can_wire making can.Message frames (new objects for every message sent)."""

    make_frame = staticmethod(_message)


_BAD = object()  # a receive that failed inside the interface


class CanPort(Port):
    """One side on a python-can bus: one encoder, one decoder (role from the class)."""

    def __init__(self, cfg: Any, n: int, stale_ns: int | None = None, policy: FramePolicy | None = None,
                 bus: can.BusABC | None = None, now: Callable[[], int] | None = None) -> None:
        self.cfg = CanConfig.coerce(cfg)
        check_joints(n)
        self.policy = FramePolicy() if policy is None else policy
        if now is not None:
            self.now = now
        if not (self.cfg.resync_ms >= 0 and self.cfg.secoc_window_ms > 0):  # NaN fails too
            raise CanBusError(f"CAN: resync_ms must be >= 0 and secoc_window_ms > 0 (got {self.cfg.resync_ms!r}, "
                              f"{self.cfg.secoc_window_ms!r})")
        key = None
        if self.cfg.secoc:
            if not self.cfg.fd:
                raise CanBusError("CAN: bus.can.secoc = true needs bus.can.fd = true (the freshness value and the "
                                  "MAC travel in 64-byte CAN FD frames; classic 8-byte frames have no room)")
            key = load_secoc_key(self.cfg.secoc_key)
        self.load_notes = load_notes(self.cfg, n) if bus is None else []  # CanBusError when the bus is too slow
        tx_kind, rx_kind = (KIND_CMD, KIND_STATE) if self.role == "controller" else (KIND_STATE, KIND_CMD)
        self.n = n
        self._tx = _Tx(tx_kind, n, self.cfg.fd, self.policy.run_id, key, now=self.now)
        self._rx = Decoder(rx_kind, n, stale_ns, self.cfg.fd, int(self.cfg.resync_ms * 1e6), self._tx, self.policy,
                           key, int(self.cfg.secoc_window_ms * 1e6))
        self.counters: CanCounters = self._rx.counters
        self.tx_errors = 0
        self.last_tx_error = ""
        self._drain = range(MAX_DRAIN)
        self._recv_nowait = functools.partial(self._recv_wait, 0.0)  # type: ignore[method-assign]
        self.bus = open_bus(self.cfg) if bus is None else bus
        self._own_bus = bus is None

    @property
    def tx_saturated(self) -> int:
        return self._tx.saturated

    def _send_frame(self, msg: StateMsg | CmdMsg) -> None:
        send = self.bus.send
        for m in self._tx.encode_msg(msg):
            try:
                send(m)
            except can.CanError as e:  # a full queue or a bus-off must not kill the loop: count it
                self.tx_errors += 1
                self.last_tx_error = str(e)
                return

    def _recv_wait(self, timeout_s: float) -> can.Message | None | object:
        """A frame, None (nothing within timeout_s), or _BAD (the interface could not read a frame)."""
        try:
            return self.bus.recv(timeout_s)
        except can.CanOperationError:  # e.g. udp_multicast: a datagram that is not a python-can frame
            self.counters.bus_errors += 1
            return _BAD

    def _take(self, msg: can.Message | object, out: StateMsg | CmdMsg) -> bool:
        if msg is _BAD:
            return False
        now = self.now()
        return self._rx.feed(msg, out, now, time.time_ns() - now)

    def _release(self) -> None:
        if self._own_bus:
            self.bus.shutdown()


class CanControllerPort(CanPort, ControllerPort):
    """The controller's side: receives states, sends commands."""


class CanPlantPort(CanPort, PlantPort):
    """The plant's side: receives commands, sends states."""


def open_controller(cfg: Any, n: int, stale_ns: int | None = None, policy: FramePolicy | None = None,
                    bus: can.BusABC | None = None, now: Callable[[], int] | None = None) -> CanControllerPort:
    """The controller's port on the CAN bus of `cfg` ([bus.can], a CanConfig or a mapping); `now`: its clock."""
    return CanControllerPort(cfg, n, stale_ns, policy, bus, now)


def open_plant(cfg: Any, n: int, stale_ns: int | None = None, policy: FramePolicy | None = None,
               bus: can.BusABC | None = None, now: Callable[[], int] | None = None) -> CanPlantPort:
    """The plant's port on the CAN bus of `cfg` ([bus.can], a CanConfig or a mapping); `now`: its clock."""
    return CanPlantPort(cfg, n, stale_ns, policy, bus, now)


def load_dbc() -> Any:
    """rtctrl.dbc through cantools (for tools and tests; the ports do not need it)."""
    import cantools

    return cantools.database.load_file(str(DBC_PATH), strict=True)
