"""CAN transport: the controller-plant link over python-can, frames described by rtctrl.dbc.

Classic CAN (the default, 8-byte frames): one cycle of one direction is a HEAD frame (sequence,
time, ack, flags) followed by one frame per joint (state: q and dq as 24-bit integers; command:
tau as a 32-bit integer). Every frame carries a CRC-8 (SAE J1850) over a per-frame data ID and the
payload, and a 4-bit alive counter that ties the joint frames to their HEAD. A message is delivered
only when the HEAD and every joint frame of the same cycle arrived and passed their checks.
CAN FD (fd = true): one 64-byte frame per message, float64 values where they fit (else float32),
a CRC-32 and the sender's 64-bit stamp. The layouts, scales and the E2E rules are in docs/can.md.

The hot path uses the precompiled integer codec below (cantools is far slower per frame); the
test suite checks it bit for bit against cantools reading rtctrl.dbc.
"""

from __future__ import annotations

import errno
import ipaddress
import math
import socket
import struct
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import can

from rt_ctrl.transport.base import BusError, CmdMsg, ControllerPort, Counters, PlantPort, StateMsg

DBC_PATH = Path(__file__).with_name("rtctrl.dbc")

MAX_JOINTS = 8  # frame IDs are reserved for joints 0..7 in each direction
WIRE_VERSION = 1  # goes into every data ID (classic) and the FD version byte

# --- frame IDs (11-bit). Lower ID = higher arbitration priority: commands before states. ------
ID_CMD_HEAD = 0x100
ID_CMD_J0 = 0x101  # .. 0x108
ID_CMD_FD64 = 0x110
ID_CMD_FD32 = 0x111
ID_STATE_HEAD = 0x180
ID_STATE_J0 = 0x181  # .. 0x188
ID_STATE_FD64 = 0x190
ID_STATE_FD32 = 0x191

KIND_STATE = "state"
KIND_CMD = "cmd"

# --- classic scales: powers of two, so raw * scale is exact in float64 -----------------------
Q_BITS, Q_SCALE = 24, 2.0**-18  # 3.81e-6 rad LSB, range +-32 rad (+-10.19 pi)
DQ_BITS, DQ_SCALE = 24, 2.0**-17  # 7.63e-6 rad/s LSB, range +-64 rad/s
TAU_BITS, TAU_SCALE = 32, 2.0**-16  # 1.53e-5 N.m LSB, range +-32768 N.m
Q_NAN = -(1 << (Q_BITS - 1))  # the most negative raw value is reserved: "not a number"
DQ_NAN = -(1 << (DQ_BITS - 1))
TAU_NAN = -(1 << (TAU_BITS - 1))
Q_RAW_MAX = (1 << (Q_BITS - 1)) - 1
DQ_RAW_MAX = (1 << (DQ_BITS - 1)) - 1
TAU_RAW_MAX = (1 << (TAU_BITS - 1)) - 1
Q_MAX, DQ_MAX, TAU_MAX = Q_RAW_MAX * Q_SCALE, DQ_RAW_MAX * DQ_SCALE, TAU_RAW_MAX * TAU_SCALE

SEQ_BITS = 12  # sequence bits in a classic HEAD (bits 0..3 = the alive counter)
ACK_BITS = 8  # ack bits in a classic HEAD (extended in the receiver's own sequence space)
FLAG_BITS_CARRIED = 0x7  # classic: message flags bits 0..2 travel; bit 3 of the field is ACK_NONE
ACK_NONE = 0x8
TIME_MOD_US = 1 << 32

# --- FD layout ---------------------------------------------------------------------------------
FD_LEN = 64
FD_HEADER = struct.Struct("<IBBBBIIQd")  # crc32, version, n, flags, counter, seq, ack, stamp_ns, t
FD_ACK_NONE = 0xFFFFFFFF
FD_VALUES_BYTES = FD_LEN - FD_HEADER.size  # 32

MAX_DRAIN = 1024  # frames read by one poll at most (the rest wait for the next poll)
UDP_DEFAULT_GROUP = "239.74.163.2"  # python-can's IPv4 group; its IPv6 default needs an IPv6 mcast route


class CanBusError(BusError):
    """The CAN bus could not be opened or used; the message says why and what to do."""


# =============================================================================================
# CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF; check("123456789") = 0x4B)
# =============================================================================================


def _crc8_table() -> tuple[int, ...]:
    tab = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ 0x1D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        tab.append(c)
    return tuple(tab)


CRC8_TABLE = _crc8_table()


def crc8_sae_j1850(data: bytes | bytearray, state: int = 0xFF) -> int:
    """CRC-8/SAE-J1850 of `data` (continue from `state`, the register before the final xor)."""
    tab = CRC8_TABLE
    for b in data:
        state = tab[state ^ b]
    return state ^ 0xFF


def data_id(can_id: int) -> int:
    """The 16-bit E2E data ID of a frame: protocol version in bits 11..15, the CAN ID below."""
    return (WIRE_VERSION << 11) | can_id


def _crc8_start(can_id: int) -> int:
    """CRC-8 register after the data ID (low byte first): the per-ID start value of a frame CRC."""
    did = data_id(can_id)
    tab = CRC8_TABLE
    return tab[tab[0xFF ^ (did & 0xFF)] ^ (did >> 8)]


def _crc32_start(can_id: int) -> int:
    did = data_id(can_id)
    return zlib.crc32(bytes((did & 0xFF, did >> 8)))


# =============================================================================================
# Classic codec: pure functions over ints and bytes (the DBC layout, precompiled)
# =============================================================================================


def _quantise(x: float, inv_scale: float, raw_max: int, nan_code: int) -> tuple[int, bool]:
    """Physical value -> raw integer (round half to even, like cantools); (raw, saturated)."""
    if not math.isfinite(x):
        return nan_code, False
    r = round(x * inv_scale)
    if r > raw_max:
        return raw_max, True
    if r < -raw_max:
        return -raw_max, True
    return r, False


def _sext(v: int, bits: int) -> int:
    sign = 1 << (bits - 1)
    return (v ^ sign) - sign


def pack_head(can_id: int, seq: int, t_us: int, ack: int, flags: int) -> bytes:
    """A classic HEAD frame: seq (low 12 bits), time (low 32 bits of us), ack (low 8), flags (4)."""
    body = ((seq & 0xFFF) | ((flags & 0xF) << 12) | ((t_us % TIME_MOD_US) << 16)
            | ((ack & 0xFF) << 48)).to_bytes(7, "little")
    return bytes((crc8_sae_j1850(body, _crc8_start(can_id)),)) + body


def pack_state_joint(can_id: int, counter: int, joint: int, q_raw: int, dq_raw: int) -> bytes:
    body = ((counter & 0xF) | ((joint & 0xF) << 4) | ((q_raw & 0xFFFFFF) << 8)
            | ((dq_raw & 0xFFFFFF) << 32)).to_bytes(7, "little")
    return bytes((crc8_sae_j1850(body, _crc8_start(can_id)),)) + body


def pack_cmd_joint(can_id: int, counter: int, joint: int, tau_raw: int) -> bytes:
    body = ((counter & 0xF) | ((joint & 0xF) << 4) | ((tau_raw & 0xFFFFFFFF) << 8)).to_bytes(7, "little")
    return bytes((crc8_sae_j1850(body, _crc8_start(can_id)),)) + body


def unpack_head(data: bytes | bytearray) -> tuple[int, int, int, int, int]:
    """(crc, seq12, flags, t_us32, ack8) of a classic HEAD frame (no checks)."""
    v = int.from_bytes(data, "little")
    return v & 0xFF, (v >> 8) & 0xFFF, (v >> 20) & 0xF, (v >> 24) & 0xFFFFFFFF, v >> 56


def unpack_state_joint(data: bytes | bytearray) -> tuple[int, int, int, int, int]:
    """(crc, counter, joint, q_raw, dq_raw) of a classic state joint frame (no checks)."""
    v = int.from_bytes(data, "little")
    return (v & 0xFF, (v >> 8) & 0xF, (v >> 12) & 0xF, _sext((v >> 16) & 0xFFFFFF, 24),
            _sext((v >> 40) & 0xFFFFFF, 24))


def unpack_cmd_joint(data: bytes | bytearray) -> tuple[int, int, int, int]:
    """(crc, counter, joint, tau_raw) of a classic command joint frame (no checks)."""
    v = int.from_bytes(data, "little")
    return v & 0xFF, (v >> 8) & 0xF, (v >> 12) & 0xF, _sext((v >> 16) & 0xFFFFFFFF, 32)


def fd_layout(kind: str, n: int) -> tuple[int, str]:
    """(CAN ID, struct code of one value) of the FD frame for n joints: float64 if it fits, else float32."""
    per_joint = 2 if kind == KIND_STATE else 1
    ids = (ID_STATE_FD64, ID_STATE_FD32) if kind == KIND_STATE else (ID_CMD_FD64, ID_CMD_FD32)
    if 8 * per_joint * n <= FD_VALUES_BYTES:
        return ids[0], "d"
    if 4 * per_joint * n <= FD_VALUES_BYTES:
        return ids[1], "f"
    raise ValueError(f"CAN FD: {n} joints do not fit one 64-byte {kind} frame (at most "
                     f"{FD_VALUES_BYTES // (4 * per_joint)}); use classic frames")


# =============================================================================================
# Sequence window: E2E rules for a short counter
# =============================================================================================


class SeqWindow:
    """Receiver side of a `bits`-bit wrapping sequence (the AUTOSAR E2E counter check, widened).

    delta = (raw - last) mod 2^bits. 0: "repeated". 1 .. 2^(bits-1) - 1: new (delta - 1 cycles
    lost, added to seq_gaps). Otherwise the frame is behind the last accepted one: "out_of_order".
    After `resync_ns` without an accepted frame (sender restarted, long outage) any delta but 0 is
    taken as new. The full sequence is rebuilt by accumulating deltas from the first frame.
    """

    def __init__(self, bits: int, resync_ns: int) -> None:
        self.mod = 1 << bits
        self.half = 1 << (bits - 1)
        self.resync_ns = resync_ns
        self.last_raw = -1
        self.last_full = -1
        self.last_ns = 0
        self.gap = 0  # cycles lost before the frame last accepted

    def check(self, raw: int, now_ns: int) -> str | None:
        """None if `raw` is new (then `self.last_full` is its full sequence), else the rejection kind."""
        if self.last_raw < 0:
            self.last_raw = raw
            self.last_full = raw
            self.last_ns = now_ns
            self.gap = 0
            return None
        delta = (raw - self.last_raw) % self.mod
        if delta == 0:
            return "repeated"
        if delta >= self.half and now_ns - self.last_ns <= self.resync_ns:
            return "out_of_order"
        self.gap = delta - 1
        self.last_raw = raw
        self.last_full += delta
        self.last_ns = now_ns
        return None

    def reset(self) -> None:
        self.last_raw = -1
        self.last_full = -1


def extend_own(raw: int, bits: int, own_last: int) -> int:
    """Rebuild a full sequence number of ours from its low `bits` bits (-1 if we never sent it)."""
    if own_last < 0:
        return -1
    full = own_last - ((own_last - raw) % (1 << bits))
    return full if full >= 0 else -1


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
    port: int = 43113  # udp_multicast only
    loopback_only: bool = True  # udp_multicast: send through lo only, never out of a real interface
    resync_ms: float = 1000.0  # silence after which the receiver re-anchors its sequence window
    secoc: bool = False  # SecOC-style authentication (truncated MAC + freshness value; CAN FD)
    secoc_key: str = ""  # path of the key file ("" = the per-run key that `rt-ctrl run` makes)
    options: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def coerce(cls, cfg: Any) -> CanConfig:
        """A CanConfig from a CanConfig, a rt_ctrl Config (its [bus.can]) or a mapping."""
        if isinstance(cfg, CanConfig):
            return cfg
        if cfg is None:
            return cls()
        if hasattr(cfg, "section"):
            cfg = cfg.section("bus.can")
        d = dict(cfg)
        known = {k: d.pop(k) for k in list(d) if k in cls.__dataclass_fields__ and k != "options"}
        opts = dict(d.pop("options", {}) or {})
        opts.update(d)  # unknown keys: interface-specific can.Bus() arguments
        c = cls(**known, options=opts)
        c.fd = bool(c.fd)
        c.bitrate = int(c.bitrate)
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


def open_bus(cfg: CanConfig) -> can.BusABC:
    """Open the python-can bus for `cfg`; CanBusError with the reason and the fix if it fails."""
    kw = dict(cfg.options)
    iface = cfg.interface
    channel: Any = cfg.channel
    if iface == "udp_multicast":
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
    try:
        bus = can.Bus(interface=iface, channel=channel, **kw)
    except (can.CanError, OSError, ImportError, ValueError, TypeError) as e:
        hint = {"socketcan": " (is the link up? docs/can.md: ip link add/set ... type vcan|can)",
                "udp_multicast": " (needs msgpack and an IPv4 multicast route, docs/can.md)"}.get(iface, "")
        cause = e.__cause__ if e.__cause__ is not None else e
        raise CanBusError(f"CAN: cannot open {iface} channel {channel!r}: {cause}{hint}") from e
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
        raise CanBusError(f"CAN: udp_multicast cannot be kept on loopback: {e}") from e
    try:
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton(channel) + lo)
    except OSError as e:
        if e.errno != errno.EADDRINUSE:  # EADDRINUSE: the route to the group is lo, already joined there
            bus.shutdown()
            raise CanBusError(f"CAN: udp_multicast cannot join {channel} on loopback: {e}") from e


# =============================================================================================
# Counters
# =============================================================================================


@dataclass
class CanCounters(Counters):
    """base.Counters plus what is particular to multi-frame CAN messages."""

    incomplete: int = 0  # cycles dropped because a joint frame never came (also seen in seq_gaps)
    orphan: int = 0  # joint frames with no open cycle of their counter (their HEAD was lost)
    ignored: int = 0  # frames of the other direction (on udp_multicast: our own, looped back)
    bus_errors: int = 0  # error frames, and datagrams the interface could not unpack
    ts_fallback: int = 0  # frames whose interface timestamp was not wall-clock (local time used)

    def as_dict(self) -> dict[str, int]:
        d = super().as_dict()
        d.update(incomplete=self.incomplete, orphan=self.orphan, ignored=self.ignored,
                 bus_errors=self.bus_errors, ts_fallback=self.ts_fallback)
        return d


# =============================================================================================
# Transmit side
# =============================================================================================


def _t_us(t: float) -> int:
    if not math.isfinite(t):
        raise ValueError(f"CAN: message time t must be finite, got {t!r}")
    return max(0, round(t * 1e6))


class _Tx:
    """Encoder of one direction into can.Message objects.

    Every send gets new Message objects: some python-can interfaces queue the object itself and
    transmit it later, so reusing one would corrupt frames still waiting (0.5 us per Message).
    """

    def __init__(self, kind: str, n: int, fd: bool) -> None:
        self.kind, self.n, self.fd = kind, n, fd
        self.last_seq = -1  # the last sequence number sent (acks we receive are in this space)
        self.saturated = 0  # values clipped to the signal range
        self.msgs: list[can.Message] = []  # the frames of the last message encoded
        if fd:
            self.fd_id, code = fd_layout(kind, n)
            per = 2 if kind == KIND_STATE else 1
            self._fd_values = struct.Struct(f"<{FD_VALUES_BYTES // struct.calcsize(code)}{code}")
            self._fd_pad = [0.0] * (self._fd_values.size // struct.calcsize(code) - per * n)
            self._crc32 = _crc32_start(self.fd_id)
            self._buf = bytearray(FD_LEN)
            self._f32 = code == "f"
        else:
            head = ID_STATE_HEAD if kind == KIND_STATE else ID_CMD_HEAD
            j0 = ID_STATE_J0 if kind == KIND_STATE else ID_CMD_J0
            self.ids = [head] + [j0 + j for j in range(n)]

    def _check_seq(self, seq: int) -> None:
        if seq < 0:
            raise ValueError(f"CAN: a sent message needs seq >= 0, got {seq}")

    def encode(self, seq: int, t: float, ack: int, flags: int, a: Any, b: Any, stamp_ns: int) -> list[can.Message]:
        """Fill the frames of one message (a = q or tau, b = dq or None) and return them."""
        self._check_seq(seq)
        if self.fd:
            data = self._encode_fd(seq, t, ack, flags, a, b, stamp_ns if stamp_ns > 0 else time.monotonic_ns())
            self.msgs = [can.Message(arbitration_id=self.fd_id, is_extended_id=False, is_fd=True,
                                     bitrate_switch=True, data=data, check=False)]
        else:
            self.msgs = [can.Message(arbitration_id=i, is_extended_id=False, data=d, check=False)
                         for i, d in zip(self.ids, self._encode_classic(seq, t, ack, flags, a, b))]
        self.last_seq = seq
        return self.msgs

    def _encode_classic(self, seq: int, t: float, ack: int, flags: int, a: Any, b: Any) -> list[bytes]:
        wflags = flags & FLAG_BITS_CARRIED
        if ack < 0:
            wflags |= ACK_NONE
            ack = 0
        out = [pack_head(self.ids[0], seq, _t_us(t), ack, wflags)]
        ctr = seq & 0xF
        sat = 0
        if self.kind == KIND_STATE:
            for j in range(self.n):
                qr, s1 = _quantise(float(a[j]), 1.0 / Q_SCALE, Q_RAW_MAX, Q_NAN)
                dr, s2 = _quantise(float(b[j]), 1.0 / DQ_SCALE, DQ_RAW_MAX, DQ_NAN)
                sat += s1 + s2
                out.append(pack_state_joint(self.ids[j + 1], ctr, j, qr, dr))
        else:
            for j in range(self.n):
                tr, s1 = _quantise(float(a[j]), 1.0 / TAU_SCALE, TAU_RAW_MAX, TAU_NAN)
                sat += s1
                out.append(pack_cmd_joint(self.ids[j + 1], ctr, j, tr))
        self.saturated += sat
        return out

    def _encode_fd(self, seq: int, t: float, ack: int, flags: int, a: Any, b: Any, stamp_ns: int) -> bytes:
        buf = self._buf
        vals = [float(x) for x in a]
        if b is not None:
            vals += [float(x) for x in b]
        if self._f32:  # float32 overflow would raise in struct: clip to its range (inf and nan pass)
            lim = 3.4028234663852886e38
            for i, v in enumerate(vals):
                if v > lim or v < -lim:
                    vals[i] = math.copysign(math.inf, v) if math.isinf(v) else math.copysign(lim, v)
                    self.saturated += not math.isinf(v)
        self._fd_values.pack_into(buf, FD_HEADER.size, *vals, *self._fd_pad)
        FD_HEADER.pack_into(buf, 0, 0, WIRE_VERSION, self.n, flags & 0xFF, seq & 0xFF, seq & 0xFFFFFFFF,
                            FD_ACK_NONE if ack < 0 else ack & 0xFFFFFFFF, stamp_ns & 0xFFFFFFFFFFFFFFFF, t)
        struct.pack_into("<I", buf, 0, zlib.crc32(memoryview(buf)[4:], self._crc32))
        return bytes(buf)


# =============================================================================================
# Receive side
# =============================================================================================

_R_HEAD, _R_JOINT, _R_FD, _R_WRONG_FORMAT, _R_OTHER_DIR = range(5)
_BAD = object()  # a receive that failed inside the interface


class _Rx:
    """Checks and assembles the frames of one receiving direction; counts every rejection."""

    def __init__(self, kind: str, n: int, stale_ns: int | None, fd: bool, resync_ns: int, tx: _Tx) -> None:
        self.kind, self.n, self.fd = kind, n, fd
        self.stale_ns = None if stale_ns is None else int(stale_ns)
        self.counters = CanCounters()
        self._rej = self.counters.rejected
        self._tx = tx
        self.win = SeqWindow(32 if fd else SEQ_BITS, resync_ns)
        self._last_t_us = -1
        # routing table: CAN ID -> (role, joint)
        mine_head, mine_j0, mine_fd = ((ID_STATE_HEAD, ID_STATE_J0, (ID_STATE_FD64, ID_STATE_FD32))
                                       if kind == KIND_STATE else (ID_CMD_HEAD, ID_CMD_J0, (ID_CMD_FD64, ID_CMD_FD32)))
        other = ((ID_CMD_HEAD, ID_CMD_J0, (ID_CMD_FD64, ID_CMD_FD32)) if kind == KIND_STATE
                 else (ID_STATE_HEAD, ID_STATE_J0, (ID_STATE_FD64, ID_STATE_FD32)))
        route: dict[int, tuple[int, int]] = {}
        for i in (other[0], *range(other[1], other[1] + MAX_JOINTS), *other[2]):
            route[i] = (_R_OTHER_DIR, 0)
        if fd:
            self.fd_id, code = fd_layout(kind, n)
            for i in (mine_head, *range(mine_j0, mine_j0 + MAX_JOINTS), *mine_fd):
                route[i] = (_R_WRONG_FORMAT, 0)
            route[self.fd_id] = (_R_FD, 0)
            per = 2 if kind == KIND_STATE else 1
            self._fd_values = struct.Struct(f"<{FD_VALUES_BYTES // struct.calcsize(code)}{code}")
            self._fd_m = per * n
            self._crc32 = _crc32_start(self.fd_id)
        else:
            for i in mine_fd:
                route[i] = (_R_WRONG_FORMAT, 0)
            route[mine_head] = (_R_HEAD, 0)
            for j in range(MAX_JOINTS):
                route[mine_j0 + j] = (_R_JOINT, j)
            self._crc_start = {i: _crc8_start(i) for i in (mine_head, *range(mine_j0, mine_j0 + MAX_JOINTS))}
        self.route = route
        # the open classic cycle
        self._open_ctr = -1
        self._mask = 0
        self._full = (1 << n) - 1
        self._head: tuple[int, int, int, int] = (0, 0, 0, 0)  # seq12, flags, t_us, ack8
        self._head_ns = 0
        self._a = [0] * n  # raw q or tau
        self._b = [0] * n  # raw dq

    # -- one frame -----------------------------------------------------------------------------

    def feed(self, msg: can.Message, out: Any, now_ns: int, wall_off_ns: int) -> bool:
        """Take one received frame; True if it completed a message accepted into `out`."""
        c = self.counters
        if msg.is_error_frame:
            c.bus_errors += 1
            return False
        r = None if msg.is_extended_id or msg.is_remote_frame else self.route.get(msg.arbitration_id)
        if r is None:
            c.foreign += 1
            return False
        role = r[0]
        if role == _R_OTHER_DIR:
            c.ignored += 1
            return False
        if role == _R_WRONG_FORMAT:
            self._rej["version"] += 1
            return False
        if role == _R_FD:
            return self._feed_fd(msg.data, out, now_ns)
        data = msg.data
        if len(data) != 8:
            self._rej["short"] += 1
            return False
        aid = msg.arbitration_id
        if crc8_sae_j1850(memoryview(data)[1:], self._crc_start[aid]) != data[0]:
            self._rej["corrupt"] += 1
            return False
        if role == _R_HEAD:
            _, seq12, flags, t_us, ack8 = unpack_head(data)
            if self._open_ctr >= 0:
                c.incomplete += 1
            self._open_ctr = seq12 & 0xF
            self._mask = 0
            self._head = (seq12, flags, t_us, ack8)
            self._head_ns = self._rx_ns(msg, now_ns, wall_off_ns)
            return False
        j = r[1]
        if self.kind == KIND_STATE:
            _, ctr, jj, a, b = unpack_state_joint(data)
            bad = a == Q_NAN or b == DQ_NAN
        else:
            _, ctr, jj, a = unpack_cmd_joint(data)
            b = 0
            bad = a == TAU_NAN
        if jj != j or j >= self.n:
            self._rej["joints"] += 1
            return False
        if bad:
            self._rej["nonfinite"] += 1
            return False
        if ctr != self._open_ctr:
            c.orphan += 1
            return False
        bit = 1 << j
        if self._mask & bit:
            self._rej["repeated"] += 1
            return False
        self._mask |= bit
        self._a[j] = a
        self._b[j] = b
        if self._mask != self._full:
            return False
        self._open_ctr = -1
        return self._accept_classic(out, now_ns)

    def _rx_ns(self, msg: can.Message, now_ns: int, wall_off_ns: int) -> int:
        """The frame's receive time on CLOCK_MONOTONIC, from the interface's wall-clock timestamp."""
        rx = int(msg.timestamp * 1e9) - wall_off_ns
        if rx > now_ns + 1_000_000 or rx < now_ns - 60_000_000_000:
            self.counters.ts_fallback += 1
            return now_ns
        return rx

    # -- a complete classic cycle ---------------------------------------------------------------

    def _accept_classic(self, out: Any, now_ns: int) -> bool:
        seq12, flags, t_us, ack8 = self._head
        if self.stale_ns is not None and now_ns - self._head_ns > self.stale_ns:
            self._rej["stale"] += 1
            return False
        why = self.win.check(seq12, now_ns)
        if why is not None:
            self._rej[why] += 1
            return False
        c = self.counters
        c.accepted += 1
        c.seq_gaps += self.win.gap
        # time: low 32 bits of microseconds, extended against the last accepted time
        last = self._last_t_us
        if last < 0:
            t_full = t_us
        else:
            d = (t_us - last) % TIME_MOD_US
            if d >= TIME_MOD_US // 2:
                d -= TIME_MOD_US
            t_full = last + d
        self._last_t_us = t_full
        ack = -1 if flags & ACK_NONE else extend_own(ack8, ACK_BITS, self._tx.last_seq)
        out.seq = self.win.last_full
        out.stamp_ns = self._head_ns
        out.t = t_full / 1e6
        out.flags = flags & FLAG_BITS_CARRIED
        a, b, n = self._a, self._b, self.n
        if self.kind == KIND_STATE:
            out.cmd_seq = ack
            q, dq = out.q, out.dq
            for j in range(n):
                q[j] = a[j] * Q_SCALE
                dq[j] = b[j] * DQ_SCALE
        else:
            out.state_seq = ack
            tau = out.tau
            for j in range(n):
                tau[j] = a[j] * TAU_SCALE
        return True

    # -- FD --------------------------------------------------------------------------------------

    def _feed_fd(self, data: bytes | bytearray, out: Any, now_ns: int) -> bool:
        rej = self._rej
        if len(data) != FD_LEN:
            rej["short"] += 1
            return False
        crc, version, n, flags, ctr, seq32, ack32, stamp, t = FD_HEADER.unpack_from(data)
        if zlib.crc32(memoryview(data)[4:], self._crc32) != crc or ctr != seq32 & 0xFF:
            rej["corrupt"] += 1
            return False
        if version != WIRE_VERSION:
            rej["version"] += 1
            return False
        if n != self.n:
            rej["joints"] += 1
            return False
        vals = self._fd_values.unpack_from(data, FD_HEADER.size)
        m = self._fd_m
        if not math.isfinite(t) or not all(math.isfinite(v) for v in vals[:m]):
            rej["nonfinite"] += 1
            return False
        if self.stale_ns is not None and now_ns - stamp > self.stale_ns:
            rej["stale"] += 1
            return False
        why = self.win.check(seq32, now_ns)
        if why is not None:
            rej[why] += 1
            return False
        c = self.counters
        c.accepted += 1
        c.seq_gaps += self.win.gap
        ack = -1 if ack32 == FD_ACK_NONE else extend_own(ack32, 32, self._tx.last_seq)
        out.seq = self.win.last_full
        out.stamp_ns = stamp
        out.t = t
        out.flags = flags
        n = self.n
        if self.kind == KIND_STATE:
            out.cmd_seq = ack
            out.q[:] = vals[:n]
            out.dq[:] = vals[n:2 * n]
        else:
            out.state_seq = ack
            out.tau[:] = vals[:n]
        return True

    def reset(self) -> None:
        """Forget the sequence and time anchors and any open cycle (counters are kept)."""
        self.win.reset()
        self._last_t_us = -1
        self._open_ctr = -1


# =============================================================================================
# Ports
# =============================================================================================


_P = TypeVar("_P", bound="_CanPort")


class _CanPort:
    """What both sides share: the bus, one encoder, one receiver."""

    def __init__(self, cfg: Any, n: int, stale_ns: int | None, tx_kind: str, bus: can.BusABC | None) -> None:
        self.cfg = CanConfig.coerce(cfg)
        if not 1 <= n <= MAX_JOINTS:
            raise ValueError(f"CAN: joint count must be 1..{MAX_JOINTS}, got {n}")
        rx_kind = KIND_STATE if tx_kind == KIND_CMD else KIND_CMD
        self.n = n
        self._tx = _Tx(tx_kind, n, self.cfg.fd)
        self._rx = _Rx(rx_kind, n, stale_ns, self.cfg.fd, int(self.cfg.resync_ms * 1e6), self._tx)
        self.counters: CanCounters = self._rx.counters
        self.tx_errors = 0
        self.last_tx_error = ""
        self.bus = open_bus(self.cfg) if bus is None else bus
        self._own_bus = bus is None
        self._closed = False

    @property
    def tx_saturated(self) -> int:
        return self._tx.saturated

    def _send(self, seq: int, t: float, ack: int, flags: int, a: Any, b: Any, stamp_ns: int) -> None:
        send = self.bus.send
        for m in self._tx.encode(seq, t, ack, flags, a, b, stamp_ns):
            try:
                send(m)
            except can.CanError as e:  # a full queue or a bus-off must not kill the loop: count it
                self.tx_errors += 1
                self.last_tx_error = str(e)
                return

    def _recv(self, timeout: float | None) -> can.Message | None | object:
        """A frame, None (nothing within `timeout`), or _BAD (the interface could not read a frame)."""
        try:
            return self.bus.recv(timeout)
        except can.CanOperationError:  # e.g. udp_multicast: a datagram that is not a python-can frame
            self.counters.bus_errors += 1
            return _BAD

    def _poll(self, out: Any) -> bool:
        got = False
        recv, feed, mono = self._recv, self._rx.feed, time.monotonic_ns
        off = time.time_ns() - mono()
        for _ in range(MAX_DRAIN):  # bounded: a flooded bus or a failing interface cannot hold the loop
            msg = recv(0.0)
            if msg is None:
                break
            if msg is not _BAD and feed(msg, out, mono(), off):
                got = True
        return got

    def _wait(self, out: Any, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        if self._poll(out):
            return True
        feed, mono = self._rx.feed, time.monotonic_ns
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            msg = self._recv(left)
            if msg is None or msg is _BAD:
                continue
            now = mono()
            if feed(msg, out, now, time.time_ns() - now):  # type: ignore[arg-type]
                self._poll(out)  # anything newer already queued
                return True

    def reset(self) -> None:
        """Forget the peer's sequence (it restarted); counters are kept."""
        self._rx.reset()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            if self._own_bus:
                self.bus.shutdown()

    def __enter__(self: _P) -> _P:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class CanControllerPort(_CanPort, ControllerPort):
    """The controller's side: receives states, sends commands."""

    def __init__(self, cfg: Any, n: int, stale_ns: int | None = None, bus: can.BusABC | None = None) -> None:
        super().__init__(cfg, n, stale_ns, KIND_CMD, bus)

    def poll_state(self, out: StateMsg) -> bool:
        return self._poll(out)

    def wait_state(self, out: StateMsg, timeout_s: float) -> bool:
        return self._wait(out, timeout_s)

    def send_cmd(self, cmd: CmdMsg) -> None:
        self._send(cmd.seq, cmd.t, cmd.state_seq, cmd.flags, cmd.tau, None, cmd.stamp_ns)


class CanPlantPort(_CanPort, PlantPort):
    """The plant's side: receives commands, sends states."""

    def __init__(self, cfg: Any, n: int, stale_ns: int | None = None, bus: can.BusABC | None = None) -> None:
        super().__init__(cfg, n, stale_ns, KIND_STATE, bus)

    def poll_cmd(self, out: CmdMsg) -> bool:
        return self._poll(out)

    def wait_cmd(self, out: CmdMsg, timeout_s: float) -> bool:
        return self._wait(out, timeout_s)

    def send_state(self, state: StateMsg) -> None:
        self._send(state.seq, state.t, state.cmd_seq, state.flags, state.q, state.dq, state.stamp_ns)


def open_controller(cfg: Any, n: int, stale_ns: int | None = None, bus: can.BusABC | None = None) -> CanControllerPort:
    """The controller's port on the CAN bus of `cfg` ([bus.can], a CanConfig or a mapping)."""
    return CanControllerPort(cfg, n, stale_ns, bus)


def open_plant(cfg: Any, n: int, stale_ns: int | None = None, bus: can.BusABC | None = None) -> CanPlantPort:
    """The plant's port on the CAN bus of `cfg` ([bus.can], a CanConfig or a mapping)."""
    return CanPlantPort(cfg, n, stale_ns, bus)


def load_dbc() -> Any:
    """rtctrl.dbc through cantools (for tools and tests; the ports do not need it)."""
    import cantools

    return cantools.database.load_file(str(DBC_PATH), strict=True)
