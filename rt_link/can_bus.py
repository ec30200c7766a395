"""CAN transport: the controller-plant link over python-can, frames described by rtctrl.dbc.

Classic CAN (the default, 8-byte frames): one cycle of one direction is a HEAD frame (sequence,
time, ack, flags) followed by one frame per joint (state: q and dq as 24-bit integers; command:
tau as a 32-bit integer). Every frame carries a CRC-8 (SAE J1850) over a per-frame data ID, the
run id and the payload, and a 4-bit alive counter that ties the joint frames to their HEAD. A
message is delivered only when the HEAD and every joint frame of the same cycle arrived and passed
their checks. CAN FD (fd = true): one 64-byte frame per message, float64 values where they fit
(else float32), a CRC-32, a run tag and the sender's 64-bit stamp. SecOC (fd and secoc = true):
one 64-byte secured frame per message, authenticated by a truncated AES-128-CMAC over the data ID,
the run id, the frame and a time-based freshness value; nothing else is accepted on a secured port.

Every mode checks plausibility as well as integrity: physical bounds (FramePolicy), a bounded
sequence window that never adopts a forward jump beyond FramePolicy.max_seq_jump, lengths before
any unpacking. The decoders never raise. The layouts, scales and rules are in docs/can.md.

The hot path uses the precompiled integer codec below (cantools is far slower per frame); the
test suite checks it bit for bit against cantools reading rtctrl.dbc.
"""

from __future__ import annotations

import contextlib
import errno
import hmac
import ipaddress
import logging
import math
import os
import secrets
import socket
import stat
import struct
import time
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, TypeVar

import can

from rt_link.base import BusError, CmdMsg, ControllerPort, Counters, FramePolicy, PlantPort, StateMsg

DBC_PATH = Path(__file__).with_name("rtctrl.dbc")

MAX_JOINTS = 8  # frame IDs are reserved for joints 0..7 in each direction
WIRE_VERSION = 2  # goes into every data ID (classic, FD, SecOC) and the FD / SecOC version byte

# --- frame IDs (11-bit). Lower ID = higher arbitration priority: commands before states. ------
ID_CMD_HEAD = 0x100
ID_CMD_J0 = 0x101  # .. 0x108
ID_CMD_FD64 = 0x110
ID_CMD_FD32 = 0x111
ID_CMD_SEC64 = 0x120
ID_CMD_SEC32 = 0x121
ID_STATE_HEAD = 0x180
ID_STATE_J0 = 0x181  # .. 0x188
ID_STATE_FD64 = 0x190
ID_STATE_FD32 = 0x191
ID_STATE_SEC64 = 0x1A0
ID_STATE_SEC32 = 0x1A1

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
M32, M64 = (1 << 32) - 1, (1 << 64) - 1

# --- FD layout ---------------------------------------------------------------------------------
FD_LEN = 64
FD_HEADER = struct.Struct("<IBBBBIIQd")  # crc32, version, n, flags, run tag, seq, ack, stamp_ns, t
FD_ACK_NONE = 0xFFFFFFFF
FD_VALUES_BYTES = FD_LEN - FD_HEADER.size  # 32

# --- SecOC secured frame (CAN FD, 64 bytes): authentic part, truncated freshness value, MAC -----
SEC_HEADER = struct.Struct("<BBBBIId")  # version, n, flags, reserved (0), seq, ack, t
SEC_VALUES_OFF = SEC_HEADER.size  # 20
SEC_FV_OFF = SEC_VALUES_OFF + FD_VALUES_BYTES  # 52: low 32 bits of the freshness value
SEC_MAC_OFF = SEC_FV_OFF + 4  # 56
SEC_MAC_LEN = FD_LEN - SEC_MAC_OFF  # 8 bytes = a 64-bit truncated AES-128-CMAC
SEC_FV_BITS = 32  # freshness value bits sent (the full value is 64 bits)
SECOC_KEY_BYTES = 16  # AES-128
SECOC_KEY_MAX_FILE = 4096  # bytes read from a key file at most
SECOC_WINDOW_MS = 1000.0  # default freshness acceptance window (CanConfig.secoc_window_ms)

MAX_DRAIN = 64  # frames read by one poll at most (the rest wait for the next poll): a flood costs a tick at most
# about 64 checks (≤ 0.5 ms), and a legitimate tick needs n + 1 classic frames or one FD frame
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


def crc8_sae_j1850(data: bytes | bytearray | memoryview, state: int = 0xFF) -> int:
    """CRC-8/SAE-J1850 of `data` (continue from `state`, the register before the final xor)."""
    tab = CRC8_TABLE
    for b in data:
        state = tab[state ^ b]
    return state ^ 0xFF


def data_id(can_id: int) -> int:
    """The 16-bit E2E data ID of a frame: protocol version in bits 11..15, the CAN ID below."""
    return (WIRE_VERSION << 11) | can_id


def _id_prefix(can_id: int, run_id: int) -> bytes:
    """What every CRC and MAC starts with (not sent): the data ID (2 bytes) and the run id (8), little-endian."""
    return data_id(can_id).to_bytes(2, "little") + (run_id & M64).to_bytes(8, "little")


@lru_cache(maxsize=512)
def _crc8_start(can_id: int, run_id: int = 0) -> int:
    """CRC-8 register after the data ID and the run id: the per-ID, per-run start value of a frame CRC."""
    reg = 0xFF
    tab = CRC8_TABLE
    for b in _id_prefix(can_id, run_id):
        reg = tab[reg ^ b]
    return reg


@lru_cache(maxsize=64)
def _crc32_start(can_id: int, run_id: int = 0) -> int:
    return zlib.crc32(_id_prefix(can_id, run_id))


def run_tag(run_id: int) -> int:
    """The 8-bit run tag of an FD frame: tells a frame of another run from a damaged one."""
    return zlib.crc32((run_id & M64).to_bytes(8, "little")) & 0xFF


# =============================================================================================
# Classic codec: pure functions over ints and bytes (the DBC layout, precompiled)
# =============================================================================================


def _quantise(x: float, inv_scale: float, raw_max: int, nan_code: int) -> tuple[int, bool]:
    """Physical value -> raw integer (round half to even, like cantools); (raw, saturated)."""
    if not math.isfinite(x):
        return nan_code, False
    y = x * inv_scale
    if not math.isfinite(y):  # a finite value beyond the float range once scaled: saturated, never a raise
        return (raw_max, True) if y > 0 else (-raw_max, True)
    r = round(y)
    if r > raw_max:
        return raw_max, True
    if r < -raw_max:
        return -raw_max, True
    return r, False


def _sext(v: int, bits: int) -> int:
    sign = 1 << (bits - 1)
    return (v ^ sign) - sign


def pack_head(can_id: int, seq: int, t_us: int, ack: int, flags: int, run_id: int = 0) -> bytes:
    """A classic HEAD frame: seq (low 12 bits), time (low 32 bits of us), ack (low 8), flags (4)."""
    body = ((seq & 0xFFF) | ((flags & 0xF) << 12) | ((t_us % TIME_MOD_US) << 16)
            | ((ack & 0xFF) << 48)).to_bytes(7, "little")
    return bytes((crc8_sae_j1850(body, _crc8_start(can_id, run_id)),)) + body


def pack_state_joint(can_id: int, counter: int, joint: int, q_raw: int, dq_raw: int, run_id: int = 0) -> bytes:
    body = ((counter & 0xF) | ((joint & 0xF) << 4) | ((q_raw & 0xFFFFFF) << 8)
            | ((dq_raw & 0xFFFFFF) << 32)).to_bytes(7, "little")
    return bytes((crc8_sae_j1850(body, _crc8_start(can_id, run_id)),)) + body


def pack_cmd_joint(can_id: int, counter: int, joint: int, tau_raw: int, run_id: int = 0) -> bytes:
    body = ((counter & 0xF) | ((joint & 0xF) << 4) | ((tau_raw & 0xFFFFFFFF) << 8)).to_bytes(7, "little")
    return bytes((crc8_sae_j1850(body, _crc8_start(can_id, run_id)),)) + body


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


def fd_layout(kind: str, n: int, secoc: bool = False) -> tuple[int, str]:
    """(CAN ID, struct code of one value) of the FD (or SecOC) frame for n joints: float64 if it fits, else float32."""
    per_joint = 2 if kind == KIND_STATE else 1
    if secoc:
        ids = (ID_STATE_SEC64, ID_STATE_SEC32) if kind == KIND_STATE else (ID_CMD_SEC64, ID_CMD_SEC32)
    else:
        ids = (ID_STATE_FD64, ID_STATE_FD32) if kind == KIND_STATE else (ID_CMD_FD64, ID_CMD_FD32)
    if 8 * per_joint * n <= FD_VALUES_BYTES:
        return ids[0], "d"
    if 4 * per_joint * n <= FD_VALUES_BYTES:
        return ids[1], "f"
    raise ValueError(f"CAN FD: {n} joints do not fit one 64-byte {kind} frame (at most "
                     f"{FD_VALUES_BYTES // (4 * per_joint)}); use classic frames")


# =============================================================================================
# SecOC: key files and the authenticator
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
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK)  # a FIFO must not block: fstat refuses it below
    except OSError as e:
        raise CanBusError(f"CAN: cannot read the SecOC key file {p}: {e.strerror or e}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise CanBusError(f"CAN: the SecOC key file {p} is not a regular file")
        if st.st_mode & 0o077:
            raise CanBusError(f"CAN: the SecOC key file {p} has mode {stat.S_IMODE(st.st_mode):04o}; it must not "
                              f"be readable by group or others (chmod 600 {p})")
        if st.st_uid != os.geteuid():
            raise CanBusError(f"CAN: the SecOC key file {p} belongs to uid {st.st_uid}, not to this user "
                              f"(uid {os.geteuid()})")
        raw = os.read(fd, SECOC_KEY_MAX_FILE + 1)
    finally:
        os.close(fd)
    text = raw.decode("ascii", "replace").strip() if len(raw) <= SECOC_KEY_MAX_FILE else ""
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != SECOC_KEY_BYTES:
        raise CanBusError(f"CAN: the SecOC key file {p} must hold {2 * SECOC_KEY_BYTES} hex digits "
                          f"({SECOC_KEY_BYTES} bytes, AES-128); make one with can_bus.make_secoc_key")
    return key


class SecOCAuth:
    """AES-128-CMAC authenticator of one data ID (CAN ID, wire version) and run id.

    MAC = the first 8 bytes of CMAC(key, data ID (2) || run id (8) || authentic part || full freshness value (8)),
    the SecOC Data-To-Authenticator order. The prefix is absorbed once; each frame copies that state.
    """

    def __init__(self, key: bytes, can_id: int, run_id: int) -> None:
        from cryptography.hazmat.primitives import cmac
        from cryptography.hazmat.primitives.ciphers import algorithms

        if len(key) != SECOC_KEY_BYTES:
            raise ValueError(f"SecOC: the key must be {SECOC_KEY_BYTES} bytes, got {len(key)}")
        self._base = cmac.CMAC(algorithms.AES(key))
        self._base.update(_id_prefix(can_id, run_id))

    def mac(self, authentic: bytes | bytearray | memoryview, fv: int) -> bytes:
        """The truncated MAC of one frame's authentic part under the full freshness value `fv`."""
        c = self._base.copy()
        c.update(authentic)
        c.update((fv & M64).to_bytes(8, "little"))
        return c.finalize()[:SEC_MAC_LEN]


def _wall_clock_ns() -> int:
    return time.time_ns()


# =============================================================================================
# Sequence window: E2E rules for a short counter, with a bounded forward jump
# =============================================================================================


class SeqWindow:
    """Receiver side of a `bits`-bit wrapping sequence (the AUTOSAR E2E counter check, widened and bounded).

    delta = (raw - last) mod 2^bits. 0: "repeated". 1 .. max_jump: new (delta - 1 cycles lost, in
    `gap`). max_jump + 1 .. 2^(bits-1) - 1: "seq_jump"; the rest is behind: "out_of_order". Nothing
    outside 1 .. max_jump is ever adopted while frames keep being accepted. Only after `resync_ns`
    without an accepted frame (the sender restarted, a long outage) may the window re-anchor, and
    only on two frames that agree: a candidate, then a frame 0 .. max_jump ahead of it within
    `resync_ns` (the re-anchoring frame is accepted; `resyncs` counts them). The full sequence is
    rebuilt by accumulating deltas from the first frame, so it only grows.
    """

    def __init__(self, bits: int, resync_ns: int, max_jump: int | None = None) -> None:
        self.mod = 1 << bits
        self.half = 1 << (bits - 1)
        self.max_jump = self.half - 1 if max_jump is None else max(1, min(int(max_jump), self.half - 1))
        self.resync_ns = resync_ns
        self.last_raw = -1
        self.last_full = -1
        self.last_ns = 0
        self.gap = 0  # cycles lost before the frame last accepted
        self.resyncs = 0  # re-anchorings after a silence
        self._cand = -1  # resync candidate (raw) and when it came
        self._cand_ns = 0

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
        if delta <= self.max_jump:
            self.gap = delta - 1
            self._adopt(raw, delta, now_ns)
            return None
        why = "seq_jump" if delta < self.half else "out_of_order"
        if now_ns - self.last_ns > self.resync_ns:
            c = self._cand
            if c >= 0 and now_ns - self._cand_ns <= self.resync_ns and (raw - c) % self.mod <= self.max_jump:
                self.gap = 0
                self.resyncs += 1
                self._adopt(raw, delta, now_ns)
                return None
            self._cand, self._cand_ns = raw, now_ns
        return why

    def _adopt(self, raw: int, delta: int, now_ns: int) -> None:
        self.last_raw = raw
        self.last_full += delta
        self.last_ns = now_ns
        self._cand = -1

    def reset(self) -> None:
        self.last_raw = -1
        self.last_full = -1
        self._cand = -1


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
        if hasattr(cfg, "section"):
            cfg = cfg.section("bus.can")
        d = dict(cfg)
        known = {k: d.pop(k) for k in list(d) if k in cls.__dataclass_fields__ and k != "options"}
        opts = dict(d.pop("options", {}) or {})
        opts.update(d)  # unknown keys: interface-specific can.Bus() arguments
        c = cls(**known, options=opts)
        c.fd = bool(c.fd)
        c.secoc = bool(c.secoc)
        c.secoc_key = str(c.secoc_key)
        c.bitrate = int(c.bitrate)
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
    resyncs: int = 0  # sequence window re-anchored after a silence (the sender restarted)

    def as_dict(self) -> dict[str, int]:
        d = super().as_dict()
        d.update(incomplete=self.incomplete, orphan=self.orphan, ignored=self.ignored,
                 bus_errors=self.bus_errors, ts_fallback=self.ts_fallback, resyncs=self.resyncs)
        return d


# =============================================================================================
# Transmit side
# =============================================================================================


class _Tx:
    """Encoder of one direction into can.Message objects (never raises on a message field).

    Every send gets new Message objects: some python-can interfaces queue the object itself and
    transmit it later, so reusing one would corrupt frames still waiting (0.5 us per Message).
    With a key, frames are SecOC-secured; `clock` (CLOCK_REALTIME ns) gives the freshness value.
    """

    def __init__(self, kind: str, n: int, fd: bool, run_id: int = 0, key: bytes | None = None,
                 clock: Callable[[], int] = _wall_clock_ns) -> None:
        self.kind, self.n, self.fd = kind, n, fd
        self.secoc = key is not None
        self.run_id = run_id
        self.last_seq = -1  # the last sequence number sent (acks we receive are in this space)
        self.saturated = 0  # values clipped to the signal range (or a non-finite classic time)
        self.msgs: list[can.Message] = []  # the frames of the last message encoded
        self.last_fv = 0  # SecOC: the last freshness value sent (us of `clock`)
        self._clock = clock
        self._auth: SecOCAuth | None = None
        if self.secoc and not fd:
            raise ValueError("SecOC needs CAN FD frames")
        if fd:
            self.fd_id, code = fd_layout(kind, n, self.secoc)
            per = 2 if kind == KIND_STATE else 1
            self._fd_values = struct.Struct(f"<{FD_VALUES_BYTES // struct.calcsize(code)}{code}")
            self._fd_pad = [0.0] * (self._fd_values.size // struct.calcsize(code) - per * n)
            self._crc32 = _crc32_start(self.fd_id, run_id)
            self._tag = run_tag(run_id)
            self._buf = bytearray(FD_LEN)
            self._f32 = code == "f"
            if key is not None:
                self._auth = SecOCAuth(key, self.fd_id, run_id)
        else:
            head = ID_STATE_HEAD if kind == KIND_STATE else ID_CMD_HEAD
            j0 = ID_STATE_J0 if kind == KIND_STATE else ID_CMD_J0
            self.ids = [head] + [j0 + j for j in range(n)]

    def encode(self, seq: int, t: float, ack: int, flags: int, a: Any, b: Any, stamp_ns: int) -> list[can.Message]:
        """Fill the frames of one message (a = q or tau, b = dq or None) and return them."""
        if self.fd:
            if self._auth is not None:
                data = self._encode_sec(seq, t, ack, flags, a, b)
            else:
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
        us = t * 1e6
        if math.isfinite(us):
            t_us = max(0, round(us))
        else:  # nothing to send for it (nan, inf, or beyond float range in us): 0, counted
            t_us = 0
            self.saturated += 1
        rid = self.run_id
        out = [pack_head(self.ids[0], seq, t_us, ack, wflags, rid)]
        ctr = seq & 0xF
        sat = 0
        if self.kind == KIND_STATE:
            for j in range(self.n):
                qr, s1 = _quantise(float(a[j]), 1.0 / Q_SCALE, Q_RAW_MAX, Q_NAN)
                dr, s2 = _quantise(float(b[j]), 1.0 / DQ_SCALE, DQ_RAW_MAX, DQ_NAN)
                sat += s1 + s2
                out.append(pack_state_joint(self.ids[j + 1], ctr, j, qr, dr, rid))
        else:
            for j in range(self.n):
                tr, s1 = _quantise(float(a[j]), 1.0 / TAU_SCALE, TAU_RAW_MAX, TAU_NAN)
                sat += s1
                out.append(pack_cmd_joint(self.ids[j + 1], ctr, j, tr, rid))
        self.saturated += sat
        return out

    def _values(self, a: Any, b: Any) -> list[float]:
        vals = [float(x) for x in a]
        if b is not None:
            vals += [float(x) for x in b]
        if self._f32:  # float32 overflow would raise in struct: clip to its range (inf and nan pass)
            lim = 3.4028234663852886e38
            for i, v in enumerate(vals):
                if v > lim or v < -lim:
                    vals[i] = math.copysign(math.inf, v) if math.isinf(v) else math.copysign(lim, v)
                    self.saturated += not math.isinf(v)
        return vals

    def _encode_fd(self, seq: int, t: float, ack: int, flags: int, a: Any, b: Any, stamp_ns: int) -> bytes:
        buf = self._buf
        self._fd_values.pack_into(buf, FD_HEADER.size, *self._values(a, b), *self._fd_pad)
        FD_HEADER.pack_into(buf, 0, 0, WIRE_VERSION, self.n, flags & 0xFF, self._tag, seq & M32,
                            FD_ACK_NONE if ack < 0 else ack & M32, stamp_ns & M64, float(t))
        struct.pack_into("<I", buf, 0, zlib.crc32(memoryview(buf)[4:], self._crc32))
        return bytes(buf)

    def _encode_sec(self, seq: int, t: float, ack: int, flags: int, a: Any, b: Any) -> bytes:
        buf = self._buf
        SEC_HEADER.pack_into(buf, 0, WIRE_VERSION, self.n, flags & 0xFF, 0, seq & M32,
                             FD_ACK_NONE if ack < 0 else ack & M32, float(t))
        self._fd_values.pack_into(buf, SEC_VALUES_OFF, *self._values(a, b), *self._fd_pad)
        fv = self._clock() // 1000
        if fv <= self.last_fv:  # strictly increasing, even if the clock stood still or stepped back
            fv = self.last_fv + 1
        self.last_fv = fv
        struct.pack_into("<I", buf, SEC_FV_OFF, fv & M32)
        assert self._auth is not None
        buf[SEC_MAC_OFF:] = self._auth.mac(memoryview(buf)[:SEC_FV_OFF], fv)
        return bytes(buf)


# =============================================================================================
# Receive side
# =============================================================================================

_R_HEAD, _R_JOINT, _R_FD, _R_SEC, _R_WRONG_FORMAT, _R_UNAUTH, _R_OTHER_DIR = range(7)
_BAD = object()  # a receive that failed inside the interface
_FV_MOD, _FV_HALF = 1 << SEC_FV_BITS, 1 << (SEC_FV_BITS - 1)


def _own_ids(kind: str) -> tuple[list[int], list[int], list[int]]:
    """(classic IDs, FD IDs, SecOC IDs) of one direction."""
    if kind == KIND_STATE:
        return ([ID_STATE_HEAD, *range(ID_STATE_J0, ID_STATE_J0 + MAX_JOINTS)], [ID_STATE_FD64, ID_STATE_FD32],
                [ID_STATE_SEC64, ID_STATE_SEC32])
    return ([ID_CMD_HEAD, *range(ID_CMD_J0, ID_CMD_J0 + MAX_JOINTS)], [ID_CMD_FD64, ID_CMD_FD32],
            [ID_CMD_SEC64, ID_CMD_SEC32])


class _Rx:
    """Checks and assembles the frames of one receiving direction; counts every rejection; never raises."""

    def __init__(self, kind: str, n: int, stale_ns: int | None, fd: bool, resync_ns: int, tx: _Tx,
                 policy: FramePolicy | None = None, key: bytes | None = None,
                 window_ns: int = int(SECOC_WINDOW_MS * 1e6)) -> None:
        policy = FramePolicy() if policy is None else policy
        self.kind, self.n, self.fd = kind, n, fd
        self.secoc = key is not None
        self.stale_ns = None if stale_ns is None else int(stale_ns)
        self.counters = CanCounters()
        self._rej = self.counters.rejected
        self._tx = tx
        self.run_id = policy.run_id
        self.win = SeqWindow(32 if fd else SEQ_BITS, resync_ns, policy.max_seq_jump)
        self._fd_base: int | None = None  # FD stamps: the lowest (receive − stamp) accepted, ns (two hosts' clocks)
        self._last_t_us = -1
        self.last_fv = 0  # SecOC: the newest freshness value accepted (us)
        self._window_us = max(1, int(window_ns // 1000))
        # physical bounds: a = q or tau, b = dq
        if kind == KIND_STATE:
            self._lim_a, self._lim_b = float(policy.max_abs_q), float(policy.max_abs_dq)
            self._raw_a, self._raw_b = self._lim_a / Q_SCALE, self._lim_b / DQ_SCALE
        else:
            self._lim_a = self._lim_b = float(policy.max_abs_tau)
            self._raw_a = self._raw_b = self._lim_a / TAU_SCALE
        # routing table: CAN ID -> (role, joint)
        classic, fds, secs = _own_ids(kind)
        route: dict[int, tuple[int, int]] = {}
        for i in (x for group in _own_ids(KIND_CMD if kind == KIND_STATE else KIND_STATE) for x in group):
            route[i] = (_R_OTHER_DIR, 0)
        self._auth: SecOCAuth | None = None
        if fd:
            self.fd_id, code = fd_layout(kind, n, self.secoc)
            other = _R_UNAUTH if self.secoc else _R_WRONG_FORMAT  # a secured port takes nothing unauthenticated
            for i in (*classic, *fds, *secs):
                route[i] = (other, 0)
            route[self.fd_id] = (_R_SEC if self.secoc else _R_FD, 0)
            per = 2 if kind == KIND_STATE else 1
            self._fd_values = struct.Struct(f"<{FD_VALUES_BYTES // struct.calcsize(code)}{code}")
            self._fd_m = per * n
            self._crc32 = _crc32_start(self.fd_id, self.run_id)
            self._tag = run_tag(self.run_id)
            if key is not None:
                self._auth = SecOCAuth(key, self.fd_id, self.run_id)
        else:
            for i in (*fds, *secs):
                route[i] = (_R_WRONG_FORMAT, 0)
            route[classic[0]] = (_R_HEAD, 0)
            for j in range(MAX_JOINTS):
                route[classic[1 + j]] = (_R_JOINT, j)
            self._crc_start = {i: _crc8_start(i, self.run_id) for i in classic}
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
        """Take one received frame; True if it completed a message accepted into `out`.

        `now_ns` is CLOCK_MONOTONIC now; `wall_off_ns` = CLOCK_REALTIME - CLOCK_MONOTONIC.
        """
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
        if role == _R_SEC:
            return self._feed_sec(msg.data, out, now_ns, wall_off_ns)
        if role == _R_UNAUTH:
            self._rej["auth"] += 1
            return False
        if role == _R_WRONG_FORMAT:
            self._rej["version"] += 1
            return False
        if role == _R_FD:
            return self._feed_fd(msg.data, out, now_ns)
        data = msg.data
        if data is None or len(data) != 8:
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
        if a > self._raw_a or a < -self._raw_a or b > self._raw_b or b < -self._raw_b:
            self._rej["implausible"] += 1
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
        ts = msg.timestamp
        rx = int(ts * 1e9) - wall_off_ns if isinstance(ts, (int, float)) and math.isfinite(ts) else now_ns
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
        c.resyncs = self.win.resyncs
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

    # -- FD and SecOC -----------------------------------------------------------------------------

    def _bad_values(self, vals: tuple[float, ...], t: float) -> str | None:
        """'nonfinite' or 'implausible' for the first m values of an FD frame and its time, else None."""
        m, n = self._fd_m, self.n
        if not math.isfinite(t):
            return "nonfinite"
        la, lb = self._lim_a, self._lim_b
        bad = None
        for i in range(m):
            v = vals[i]
            if not math.isfinite(v):
                return "nonfinite"
            if v > (la if i < n else lb) or v < -(la if i < n else lb):
                bad = "implausible"
        return bad

    def _feed_fd(self, data: bytes | bytearray | None, out: Any, now_ns: int) -> bool:
        rej = self._rej
        if data is None or len(data) != FD_LEN:
            rej["short"] += 1
            return False
        crc, version, n, flags, tag, seq32, ack32, stamp, t = FD_HEADER.unpack_from(data)
        if zlib.crc32(memoryview(data)[4:], self._crc32) != crc:
            if version != WIRE_VERSION:
                rej["version"] += 1
            elif tag != self._tag:
                self.counters.foreign += 1  # a frame of another run (or another rt-ctrl link on this bus)
            else:
                rej["corrupt"] += 1
            return False
        if version != WIRE_VERSION:
            rej["version"] += 1
            return False
        if tag != self._tag:
            self.counters.foreign += 1
            return False
        if n != self.n:
            rej["joints"] += 1
            return False
        vals = self._fd_values.unpack_from(data, FD_HEADER.size)
        why = self._bad_values(vals, t)
        if why is not None:
            rej[why] += 1
            return False
        # The age is relative to the best transit seen (the sender's monotonic clock is another host's
        # on a real bus, as in codec.FrameChecker): late or ahead by more than stale_ns is stale.
        d = now_ns - stamp
        base = self._fd_base
        if self.stale_ns is not None and base is not None and not -self.stale_ns <= d - base <= self.stale_ns:
            rej["stale"] += 1
            return False
        why = self.win.check(seq32, now_ns)
        if why is not None:
            rej[why] += 1
            return False
        if base is None:
            self._fd_base = d
        elif d < base:  # one frame moves the base by at most 1/8 of the window (it cannot lock the sender out)
            step = (self.stale_ns or 0) // 8
            self._fd_base = d if d >= base - step else base - step
        self._load_fd(out, flags, ack32, stamp, t, vals)
        return True

    def _feed_sec(self, data: bytes | bytearray | None, out: Any, now_ns: int, wall_off_ns: int) -> bool:
        rej = self._rej
        if data is None or len(data) != FD_LEN:
            rej["short"] += 1
            return False
        # freshness value: the receiver's clock supplies the bits not sent (nearest value to now)
        now_us = (now_ns + wall_off_ns) // 1000
        age_us = (now_us - int.from_bytes(data[SEC_FV_OFF:SEC_MAC_OFF], "little")) % _FV_MOD
        if age_us >= _FV_HALF:
            age_us -= _FV_MOD
        if age_us > self._window_us or age_us < -self._window_us:
            rej["stale"] += 1
            return False
        fv = now_us - age_us
        assert self._auth is not None
        if not hmac.compare_digest(self._auth.mac(memoryview(data)[:SEC_FV_OFF], fv), bytes(data[SEC_MAC_OFF:])):
            rej["auth"] += 1
            return False
        version, n, flags, _, seq32, ack32, t = SEC_HEADER.unpack_from(data)
        if version != WIRE_VERSION:
            rej["version"] += 1
            return False
        if n != self.n:
            rej["joints"] += 1
            return False
        if fv <= self.last_fv:  # replayed: the same freshness value again, or an older one
            rej["repeated" if fv == self.last_fv else "out_of_order"] += 1
            return False
        vals = self._fd_values.unpack_from(data, SEC_VALUES_OFF)
        why = self._bad_values(vals, t)
        if why is not None:
            rej[why] += 1
            return False
        if self.stale_ns is not None and age_us * 1000 > self.stale_ns:
            rej["stale"] += 1
            return False
        why = self.win.check(seq32, now_ns)
        if why is not None:
            rej[why] += 1
            return False
        self.last_fv = fv
        self._load_fd(out, flags, ack32, now_ns - age_us * 1000, t, vals)
        return True

    def _load_fd(self, out: Any, flags: int, ack32: int, stamp: int, t: float, vals: tuple[float, ...]) -> None:
        c = self.counters
        c.accepted += 1
        c.seq_gaps += self.win.gap
        c.resyncs = self.win.resyncs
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

    def reset(self) -> None:
        """Forget the sequence and time anchors and any open cycle (counters and the SecOC freshness are kept)."""
        self.win.reset()
        self._fd_base = None
        self._last_t_us = -1
        self._open_ctr = -1


# =============================================================================================
# Ports
# =============================================================================================


_P = TypeVar("_P", bound="_CanPort")


class _CanPort:
    """What both sides share: the bus, one encoder, one receiver."""

    def __init__(self, cfg: Any, n: int, stale_ns: int | None, tx_kind: str, policy: FramePolicy | None,
                 bus: can.BusABC | None) -> None:
        self.cfg = CanConfig.coerce(cfg)
        if not 1 <= n <= MAX_JOINTS:
            raise ValueError(f"CAN: joint count must be 1..{MAX_JOINTS}, got {n}")
        self.policy = FramePolicy() if policy is None else policy
        if not (self.cfg.resync_ms >= 0 and self.cfg.secoc_window_ms > 0):  # NaN fails too
            raise CanBusError(f"CAN: resync_ms must be >= 0 and secoc_window_ms > 0 (got {self.cfg.resync_ms!r}, "
                              f"{self.cfg.secoc_window_ms!r})")
        key = None
        if self.cfg.secoc:
            if not self.cfg.fd:
                raise CanBusError("CAN: bus.can.secoc = true needs bus.can.fd = true (the freshness value and the "
                                  "MAC travel in 64-byte CAN FD frames; classic 8-byte frames have no room)")
            key = load_secoc_key(self.cfg.secoc_key)
        rx_kind = KIND_STATE if tx_kind == KIND_CMD else KIND_CMD
        self.n = n
        self._tx = _Tx(tx_kind, n, self.cfg.fd, self.policy.run_id, key)
        self._rx = _Rx(rx_kind, n, stale_ns, self.cfg.fd, int(self.cfg.resync_ms * 1e6), self._tx, self.policy, key,
                       int(self.cfg.secoc_window_ms * 1e6))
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
            if msg is not _BAD and feed(msg, out, mono(), off):  # type: ignore[arg-type]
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

    def __init__(self, cfg: Any, n: int, stale_ns: int | None = None, policy: FramePolicy | None = None,
                 bus: can.BusABC | None = None) -> None:
        super().__init__(cfg, n, stale_ns, KIND_CMD, policy, bus)

    def poll_state(self, out: StateMsg) -> bool:
        return self._poll(out)

    def wait_state(self, out: StateMsg, timeout_s: float) -> bool:
        return self._wait(out, timeout_s)

    def send_cmd(self, cmd: CmdMsg) -> None:
        self._send(cmd.seq, cmd.t, cmd.state_seq, cmd.flags, cmd.tau, None, cmd.stamp_ns)


class CanPlantPort(_CanPort, PlantPort):
    """The plant's side: receives commands, sends states."""

    def __init__(self, cfg: Any, n: int, stale_ns: int | None = None, policy: FramePolicy | None = None,
                 bus: can.BusABC | None = None) -> None:
        super().__init__(cfg, n, stale_ns, KIND_STATE, policy, bus)

    def poll_cmd(self, out: CmdMsg) -> bool:
        return self._poll(out)

    def wait_cmd(self, out: CmdMsg, timeout_s: float) -> bool:
        return self._wait(out, timeout_s)

    def send_state(self, state: StateMsg) -> None:
        self._send(state.seq, state.t, state.cmd_seq, state.flags, state.q, state.dq, state.stamp_ns)


def open_controller(cfg: Any, n: int, stale_ns: int | None = None, policy: FramePolicy | None = None,
                    bus: can.BusABC | None = None) -> CanControllerPort:
    """The controller's port on the CAN bus of `cfg` ([bus.can], a CanConfig or a mapping)."""
    return CanControllerPort(cfg, n, stale_ns, policy, bus)


def open_plant(cfg: Any, n: int, stale_ns: int | None = None, policy: FramePolicy | None = None,
               bus: can.BusABC | None = None) -> CanPlantPort:
    """The plant's port on the CAN bus of `cfg` ([bus.can], a CanConfig or a mapping)."""
    return CanPlantPort(cfg, n, stale_ns, policy, bus)


def load_dbc() -> Any:
    """rtctrl.dbc through cantools (for tools and tests; the ports do not need it)."""
    import cantools

    return cantools.database.load_file(str(DBC_PATH), strict=True)
