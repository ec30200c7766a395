"""CAN frames of the controller-plant link as bytes: pure code, no python-can, no I/O (docs/can.md).

The layouts of rtctrl.dbc precompiled into integer and struct code: the CRC-8 (SAE J1850) of classic
frames and the CRC-32 of FD frames over a per-frame data ID and the run id, the classic scales and
their quantisation, the HEAD and joint frames with their 4-bit alive counter, the FD and SecOC
64-byte frames (one per message; two for a state of 5..8 joints), the SecOC MAC (a truncated
AES-128-CMAC over bytes), the bounded sequence window, the acknowledgement rebuilt in the sender's
own sequence space, and the worst-case bus load of a control period (`bus_load`).

`Encoder` turns one message into frames and `Decoder` checks and assembles received frames into
messages; neither raises on any input. A frame is anything with the attributes of a can.Message
that they use (`WireFrame` here, can.Message in rt_link.can_bus, whose ports put them on a bus).
"""

from __future__ import annotations

import hmac
import math
import struct
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

from rt_link.base import Counters, FramePolicy

MAX_JOINTS = 8  # every format carries 1..8 joints: classic IDs for joints 0..7, 8 float32 slots in an FD frame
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
ID_STATE_FD32_Q = 0x192  # n = 5..8: a state is two FD frames, q (this ID) then dq (the next)
ID_STATE_FD32_DQ = 0x193
ID_STATE_SEC64 = 0x1A0
ID_STATE_SEC32 = 0x1A1
ID_STATE_SEC32_Q = 0x1A2  # n = 5..8, SecOC: two secured frames, q then dq
ID_STATE_SEC32_DQ = 0x1A3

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
SECOC_WINDOW_MS = 1000.0  # default freshness acceptance window (CanConfig.secoc_window_ms)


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


def check_joints(n: int) -> None:
    """ValueError (one line) unless 1 <= n <= MAX_JOINTS: the joint counts that every CAN format carries."""
    if not 1 <= n <= MAX_JOINTS:
        raise ValueError(f"CAN: joint count must be 1..{MAX_JOINTS} (classic, FD and SecOC frames carry at most "
                         f"{MAX_JOINTS} joints), got {n}")


def fd_frames(kind: str, n: int, secoc: bool = False) -> tuple[tuple[int, ...], str]:
    """(CAN IDs of the frames of one message, struct code of one value) in CAN FD (or SecOC) for n joints.

    One 64-byte frame, float64 values if they fit, else float32; a state of 5..8 joints is two float32
    frames, q then dq (8 slots each). ValueError (one line) for n outside 1..MAX_JOINTS.
    """
    check_joints(n)
    per_joint = 2 if kind == KIND_STATE else 1
    if kind == KIND_STATE:
        ids = ((ID_STATE_SEC64, ID_STATE_SEC32, ID_STATE_SEC32_Q, ID_STATE_SEC32_DQ) if secoc else
               (ID_STATE_FD64, ID_STATE_FD32, ID_STATE_FD32_Q, ID_STATE_FD32_DQ))
    else:
        ids = (ID_CMD_SEC64, ID_CMD_SEC32) if secoc else (ID_CMD_FD64, ID_CMD_FD32)
    if 8 * per_joint * n <= FD_VALUES_BYTES:
        return (ids[0],), "d"
    if 4 * per_joint * n <= FD_VALUES_BYTES:
        return (ids[1],), "f"
    return (ids[2], ids[3]), "f"  # a state of more than 4 joints: n float32 of q, then n of dq


# =============================================================================================
# Bus load: the worst-case bits of one control period (docs/can.md, "Bus load")
# =============================================================================================

FORMATS = ("classic", "fd", "secoc")
LOAD_WARN = 0.8  # a load above this (of a bus with a physical bitrate) is worth a warning; above 1.0 it is refused
CLASSIC_LEN = 8


def classic_frame_bits(data_bytes: int = CLASSIC_LEN) -> int:
    """Worst-case length of a classic frame with an 11-bit ID, bits (135 for 8 bytes).

    8 L + 47 + floor((34 + 8 L - 1) / 4): 47 bits of frame overhead and interframe space, and one stuff bit
    every 4 bits of the 34 + 8 L bits from SOF to the end of the CRC at worst (Davis et al., Real-Time
    Systems 35, 2007, eq. 1).
    """
    return 8 * data_bytes + 47 + (34 + 8 * data_bytes - 1) // 4


def fd_frame_bits(data_bytes: int = FD_LEN) -> tuple[int, int]:
    """Worst-case (arbitration-rate bits, data-rate bits) of a CAN FD frame with an 11-bit ID and bit-rate switch.

    Arbitration rate: SOF, 11-bit ID, RRS, IDE, FDF, res, BRS (17) and their stuff bits (4), then the CRC
    delimiter, ACK slot and delimiter, EOF and the interframe space (13). Data rate: ESI, DLC (5), the data,
    the stuff count (4), the CRC (17 bits up to 16 bytes, else 21) with its fixed stuff bits (6 or 7), and one
    dynamic stuff bit every 4 bits of SOF .. data at worst, less the 4 counted at the arbitration rate
    (ISO 11898-1:2015). A 64-byte frame: 34 + 678 bits.
    """
    crc, fixed = (17, 6) if data_bytes <= 16 else (21, 7)
    arbitration = 17
    stuff = (arbitration + 5 + 8 * data_bytes - 1) // 4
    stuff_arb = (arbitration - 1) // 4
    return arbitration + stuff_arb + 13, 5 + 8 * data_bytes + 4 + crc + fixed + stuff - stuff_arb


def frames_per_period(n: int, fmt: str = "classic") -> tuple[int, int]:
    """(state frames, command frames) of one control period for n joints in a format of FORMATS."""
    check_joints(n)
    if fmt == "classic":
        return 1 + n, 1 + n
    if fmt not in FORMATS:
        raise ValueError(f"CAN: frame format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    secoc = fmt == "secoc"
    return len(fd_frames(KIND_STATE, n, secoc)[0]), len(fd_frames(KIND_CMD, n, secoc)[0])


@dataclass(frozen=True)
class BusLoad:
    """The worst-case bus time of one control period: a state and a command, both ways (`bus_load`)."""

    n: int
    rate_hz: float
    fmt: str  # "classic", "fd" or "secoc"
    bitrate: int  # bit/s (FD: the arbitration rate)
    data_bitrate: int  # bit/s of the FD data phase (classic: = bitrate)
    frames: int  # frames per period, both directions
    bits: int  # worst-case bits per period (FD: arbitration + data phase)
    busy_s: float  # worst-case bus time per period, s
    load: float  # busy_s * rate_hz: 1.0 = the whole bus

    @property
    def max_rate_hz(self) -> float:
        """The highest control rate at which the bus could carry these frames at all (load 1.0), Hz."""
        return 1.0 / self.busy_s

    def bus_text(self) -> str:
        """The bus in words, e.g. 'CAN FD at 1/5 Mbit/s'."""
        name = {"classic": "classic CAN", "fd": "CAN FD", "secoc": "CAN FD SecOC"}[self.fmt]
        if self.fmt == "classic":
            return f"{name} at {_mbit(self.bitrate)} Mbit/s"
        return f"{name} at {_mbit(self.bitrate)}/{_mbit(self.data_bitrate)} Mbit/s"

    def text(self) -> str:
        """One line: joints, rate, bus, load, frames and the highest rate."""
        return (f"{self.n} joints at {self.rate_hz:g} Hz over {self.bus_text()} need {100 * self.load:.0f} % "
                f"of the bus ({self.frames} frames, {self.busy_s * 1e6:.0f} us a period at worst; at most "
                f"{int(self.max_rate_hz)} Hz)")


def _mbit(bps: int) -> str:
    return f"{bps / 1e6:g}"


def bus_load(n: int, rate_hz: float, bitrate: int, fmt: str = "classic", data_bitrate: int = 0) -> BusLoad:
    """Worst-case bits, bus time and load of one control period for n joints.

    Parameters
    ----------
    n : joints, 1..MAX_JOINTS.
    rate_hz : control rate, Hz (one state and one command per period).
    bitrate : bit rate, bit/s (FD: the arbitration rate).
    fmt : "classic", "fd" or "secoc" (SecOC frames are FD frames of the same length).
    data_bitrate : FD data-phase bit rate, bit/s; 0 = no bit-rate switch (the data phase at `bitrate`).
    """
    if not (bitrate > 0 and data_bitrate >= 0 and rate_hz > 0):  # NaN fails too
        raise ValueError(f"CAN: bit rates and the rate must be positive (got {bitrate!r}, {data_bitrate!r}, "
                         f"{rate_hz!r})")
    state, cmd = frames_per_period(n, fmt)
    frames = state + cmd
    if fmt == "classic":
        data_bitrate = bitrate
        bits = frames * classic_frame_bits()
        busy = bits / bitrate
    else:
        data_bitrate = data_bitrate or bitrate
        arb, data = fd_frame_bits()
        bits = frames * (arb + data)
        busy = frames * (arb / bitrate + data / data_bitrate)
    return BusLoad(n, float(rate_hz), fmt, int(bitrate), int(data_bitrate), frames, bits, busy, busy * rate_hz)


def check_bus_load(n: int, rate_hz: float, bitrate: int, fmt: str = "classic", data_bitrate: int = 0) -> str:
    """'' when n joints at rate_hz fit the bus well, a warning line above LOAD_WARN; ValueError (one line) above 1.

    For a bus with a physical bit rate (rt_link.can_bus.physical_bitrate says which).
    """
    ld = bus_load(n, rate_hz, bitrate, fmt, data_bitrate)
    if ld.load > 1.0:
        hint = "CAN FD (bus.can.fd = true)" if fmt == "classic" else "a faster CAN FD data phase (bus.can.data_bitrate)"
        raise ValueError(f"CAN: {ld.text()}: more than the bus carries; use {hint}, fewer joints or a lower "
                         "run.rate_hz")
    if ld.load > LOAD_WARN:
        return (f"CAN: {ld.text()}, above {100 * LOAD_WARN:.0f} %: little room for retransmissions and "
                "other traffic")
    return ""


# =============================================================================================
# SecOC: the authenticator (the key files are in rt_link.can_bus)
# =============================================================================================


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
# Transmit side: one message -> frames
# =============================================================================================


class WireFrame:
    """One CAN frame as the encoder makes it and the decoder reads it: the can.Message attributes they use."""

    __slots__ = ("arbitration_id", "data", "is_fd", "is_extended_id", "is_remote_frame", "is_error_frame",
                 "timestamp")

    def __init__(self, arbitration_id: int, data: bytes, is_fd: bool = False, timestamp: float | None = None) -> None:
        self.arbitration_id = arbitration_id
        self.data = data
        self.is_fd = is_fd
        self.is_extended_id = self.is_remote_frame = self.is_error_frame = False
        self.timestamp = timestamp  # CLOCK_REALTIME s when received (None: the receiver's now)


class Encoder:
    """Encoder of one direction into frames (never raises on a message field).

    Every message gets new frame objects (`make_frame(can_id, data, fd)`; rt_link.can_bus makes can.Message
    ones: some python-can interfaces queue the object itself and transmit it later, so reusing one would
    corrupt frames still waiting). With a key, frames are SecOC-secured; `clock` (CLOCK_REALTIME ns) gives
    the freshness value, `now` (CLOCK_MONOTONIC ns) the stamp of an FD frame whose message has none.
    """

    make_frame: Callable[[int, bytes, bool], Any] = WireFrame

    def __init__(self, kind: str, n: int, fd: bool, run_id: int = 0, key: bytes | None = None,
                 clock: Callable[[], int] = time.time_ns, now: Callable[[], int] = time.monotonic_ns) -> None:
        self.kind, self.n, self.fd = kind, n, fd
        self.secoc = key is not None
        self.run_id = run_id
        self.last_seq = -1  # the last sequence number sent (acks we receive are in this space)
        self.saturated = 0  # values clipped to the signal range (or a non-finite classic time)
        self.msgs: list[Any] = []  # the frames of the last message encoded
        self.last_fv = 0  # SecOC: the last freshness value sent (us of `clock`)
        self._clock = clock
        self._now = now
        self._auths: list[SecOCAuth] = []
        if self.secoc and not fd:
            raise ValueError("SecOC needs CAN FD frames")
        if fd:
            self.fd_ids, code = fd_frames(kind, n, self.secoc)
            self.fd_id = self.fd_ids[0]
            slots = FD_VALUES_BYTES // struct.calcsize(code)
            self._fd_values = struct.Struct(f"<{slots}{code}")
            per_frame = (2 if kind == KIND_STATE else 1) * n // len(self.fd_ids)  # values in each frame
            self._fd_pad = [0.0] * (slots - per_frame)
            self._fd_cut = per_frame if len(self.fd_ids) > 1 else 0  # the values of frame 0 (q), then frame 1 (dq)
            self._crc32s = [_crc32_start(i, run_id) for i in self.fd_ids]
            self._tag = run_tag(run_id)
            self._buf = bytearray(FD_LEN)
            self._f32 = code == "f"
            if key is not None:
                self._auths = [SecOCAuth(key, i, run_id) for i in self.fd_ids]
        else:
            check_joints(n)
            head = ID_STATE_HEAD if kind == KIND_STATE else ID_CMD_HEAD
            j0 = ID_STATE_J0 if kind == KIND_STATE else ID_CMD_J0
            self.ids = [head] + [j0 + j for j in range(n)]

    def encode(self, seq: int, t: float, ack: int, flags: int, a: Any, b: Any, stamp_ns: int) -> list[Any]:
        """Fill the frames of one message (a = q or tau, b = dq or None) and return them."""
        make = self.make_frame
        if self.fd:
            vals = self._values(a, b)
            if not self.secoc and stamp_ns <= 0:
                stamp_ns = self._now()
            enc = self._encode_sec if self.secoc else self._encode_fd
            cut = self._fd_cut
            if cut:  # two frames: q, then dq
                self.msgs = [make(self.fd_ids[0], enc(seq, t, ack, flags, vals[:cut], stamp_ns, 0), True),
                             make(self.fd_ids[1], enc(seq, t, ack, flags, vals[cut:], stamp_ns, 1), True)]
            else:
                self.msgs = [make(self.fd_id, enc(seq, t, ack, flags, vals, stamp_ns, 0), True)]
        else:
            self.msgs = [make(i, d, False) for i, d in zip(self.ids, self._encode_classic(seq, t, ack, flags, a, b))]
        self.last_seq = seq
        return self.msgs

    def encode_msg(self, msg: Any) -> list[Any]:
        """The frames of a StateMsg (state encoder) or CmdMsg (command encoder)."""
        if self.kind == KIND_STATE:
            return self.encode(msg.seq, msg.t, msg.cmd_seq, msg.flags, msg.q, msg.dq, msg.stamp_ns)
        return self.encode(msg.seq, msg.t, msg.state_seq, msg.flags, msg.tau, None, msg.stamp_ns)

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

    def _encode_fd(self, seq: int, t: float, ack: int, flags: int, vals: list[float], stamp_ns: int,
                   k: int) -> bytes:
        """Frame k of an FD message (its values `vals`)."""
        buf = self._buf
        self._fd_values.pack_into(buf, FD_HEADER.size, *vals, *self._fd_pad)
        FD_HEADER.pack_into(buf, 0, 0, WIRE_VERSION, self.n, flags & 0xFF, self._tag, seq & M32,
                            FD_ACK_NONE if ack < 0 else ack & M32, stamp_ns & M64, float(t))
        struct.pack_into("<I", buf, 0, zlib.crc32(memoryview(buf)[4:], self._crc32s[k]))
        return bytes(buf)

    def _encode_sec(self, seq: int, t: float, ack: int, flags: int, vals: list[float], stamp_ns: int,
                    k: int) -> bytes:
        """Frame k of a SecOC message (its values `vals`), with its own freshness value (no stamp is sent)."""
        buf = self._buf
        SEC_HEADER.pack_into(buf, 0, WIRE_VERSION, self.n, flags & 0xFF, 0, seq & M32,
                             FD_ACK_NONE if ack < 0 else ack & M32, float(t))
        self._fd_values.pack_into(buf, SEC_VALUES_OFF, *vals, *self._fd_pad)
        fv = self._clock() // 1000
        if fv <= self.last_fv:  # strictly increasing, even if the clock stood still or stepped back
            fv = self.last_fv + 1
        self.last_fv = fv
        struct.pack_into("<I", buf, SEC_FV_OFF, fv & M32)
        buf[SEC_MAC_OFF:] = self._auths[k].mac(memoryview(buf)[:SEC_FV_OFF], fv)
        return bytes(buf)


# =============================================================================================
# Receive side: frames -> one message
# =============================================================================================

_R_HEAD, _R_JOINT, _R_FD, _R_SEC, _R_WRONG_FORMAT, _R_UNAUTH, _R_OTHER_DIR = range(7)
_FV_MOD, _FV_HALF = 1 << SEC_FV_BITS, 1 << (SEC_FV_BITS - 1)


def _own_ids(kind: str) -> tuple[list[int], list[int], list[int]]:
    """(classic IDs, FD IDs, SecOC IDs) of one direction."""
    if kind == KIND_STATE:
        return ([ID_STATE_HEAD, *range(ID_STATE_J0, ID_STATE_J0 + MAX_JOINTS)],
                [ID_STATE_FD64, ID_STATE_FD32, ID_STATE_FD32_Q, ID_STATE_FD32_DQ],
                [ID_STATE_SEC64, ID_STATE_SEC32, ID_STATE_SEC32_Q, ID_STATE_SEC32_DQ])
    return ([ID_CMD_HEAD, *range(ID_CMD_J0, ID_CMD_J0 + MAX_JOINTS)], [ID_CMD_FD64, ID_CMD_FD32],
            [ID_CMD_SEC64, ID_CMD_SEC32])


class Decoder:
    """Checks and assembles the frames of one receiving direction; counts every rejection; never raises.

    `tx` is this side's encoder (the acks received are rebuilt in its sequence space).
    """

    def __init__(self, kind: str, n: int, stale_ns: int | None, fd: bool, resync_ns: int, tx: Encoder,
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
        self._auths: list[SecOCAuth] = []
        self._split = False  # FD: a message of two frames (a state of more than 4 joints: q, then dq)
        if fd:
            self.fd_ids, code = fd_frames(kind, n, self.secoc)
            self.fd_id = self.fd_ids[0]
            self._split = len(self.fd_ids) > 1
            other = _R_UNAUTH if self.secoc else _R_WRONG_FORMAT  # a secured port takes nothing unauthenticated
            for i in (*classic, *fds, *secs):
                route[i] = (other, 0)
            for k, i in enumerate(self.fd_ids):
                route[i] = (_R_SEC if self.secoc else _R_FD, k)
            self._fd_values = struct.Struct(f"<{FD_VALUES_BYTES // struct.calcsize(code)}{code}")
            # the bound of each value a frame carries (frame k's list; the slots beyond it are padding)
            if self._split:
                self._fd_lims = [(self._lim_a,) * n, (self._lim_b,) * n]
            else:
                self._fd_lims = [(self._lim_a,) * n + ((self._lim_b,) * n if kind == KIND_STATE else ())]
            self._crc32s = [_crc32_start(i, self.run_id) for i in self.fd_ids]
            self._tag = run_tag(self.run_id)
            if key is not None:
                self._auths = [SecOCAuth(key, i, self.run_id) for i in self.fd_ids]
        else:
            check_joints(n)
            for i in (*fds, *secs):
                route[i] = (_R_WRONG_FORMAT, 0)
            route[classic[0]] = (_R_HEAD, 0)
            for j in range(MAX_JOINTS):
                route[classic[1 + j]] = (_R_JOINT, j)
            self._crc_start = {i: _crc8_start(i, self.run_id) for i in classic}
        self.route = route
        # the open cycle: classic (HEAD and n joint frames) or a split FD state (two frames with one header)
        self._open_ctr = -1
        self._open_key: bytes | None = None  # split FD: the header bytes of the open cycle's frames
        self._parts: list[tuple[float, ...]] = [(), ()]
        self._part_stamp = 0
        self._mask = 0
        self._full = (1 << (len(self.fd_ids) if fd else n)) - 1
        self._head: tuple[int, int, int, int] = (0, 0, 0, 0)  # seq12, flags, t_us, ack8
        self._head_ns = 0
        self._a = [0] * n  # raw q or tau
        self._b = [0] * n  # raw dq

    # -- one frame -----------------------------------------------------------------------------

    def feed(self, msg: Any, out: Any, now_ns: int, wall_off_ns: int) -> bool:
        """Take one received frame (a can.Message or a WireFrame); True if it completed a message accepted into `out`.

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
            return self._feed_sec(msg.data, out, now_ns, wall_off_ns, r[1])
        if role == _R_UNAUTH:
            self._rej["auth"] += 1
            return False
        if role == _R_WRONG_FORMAT:
            self._rej["version"] += 1
            return False
        if role == _R_FD:
            return self._feed_fd(msg.data, out, now_ns, r[1])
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
        if not self._mark(j):
            return False
        self._a[j] = a
        self._b[j] = b
        if self._mask != self._full:
            return False
        self._open_ctr = -1
        return self._accept_classic(out, now_ns)

    def _mark(self, k: int) -> bool:
        """Frame k (a joint, or a split FD state's part) of the open cycle is in; False if it was already
        (counted `repeated`)."""
        bit = 1 << k
        if self._mask & bit:
            self._rej["repeated"] += 1
            return False
        self._mask |= bit
        return True

    def _rx_ns(self, msg: Any, now_ns: int, wall_off_ns: int) -> int:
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

    def _bad_values(self, vals: tuple[float, ...], t: float, k: int) -> str | None:
        """'nonfinite' or 'implausible' for the values of FD frame k (its slots beyond them are padding) and its
        time, else None."""
        if not math.isfinite(t):
            return "nonfinite"
        bad = None
        for v, lim in zip(vals, self._fd_lims[k]):
            if not math.isfinite(v):
                return "nonfinite"
            if v > lim or v < -lim:
                bad = "implausible"
        return bad

    def _passes(self, vals: tuple[float, ...], t: float, stale: bool, seq32: int, now_ns: int, k: int) -> bool:
        """The last checks of an FD or SecOC frame k, in order: its values, its age, the sequence window (a split
        state's: when both frames are in, `_complete`); a refusal is counted (the window sees only a frame that
        passed the others)."""
        why = (self._bad_values(vals, t, k) or ("stale" if stale else None)
               or (None if self._split else self.win.check(seq32, now_ns)))
        if why is not None:
            self._rej[why] += 1
            return False
        return True

    def _complete(self, k: int, head: bytes, vals: tuple[float, ...], stamp: int, seq32: int,
                  now_ns: int) -> tuple[float, ...] | None:
        """A split state's frame k (0: q, 1: dq) that passed its own checks: the message's values (q, then dq) once
        both frames of one header `head` are in and the sequence window takes it, else None (counted).

        As in a classic cycle: a frame of another header drops an open cycle (`incomplete`), a frame twice is
        `repeated`, and the window sees each message once. The stamp is frame 0's.
        """
        if head != self._open_key:
            if self._open_key is not None:
                self.counters.incomplete += 1
            self._open_key = head
            self._mask = 0
        if not self._mark(k):
            return None
        self._parts[k] = vals
        if k == 0:
            self._part_stamp = stamp
        if self._mask != self._full:
            return None
        self._open_key = None
        why = self.win.check(seq32, now_ns)
        if why is not None:
            self._rej[why] += 1
            return None
        n = self.n
        return self._parts[0][:n] + self._parts[1][:n]

    def _feed_fd(self, data: bytes | bytearray | None, out: Any, now_ns: int, k: int) -> bool:
        rej = self._rej
        if data is None or len(data) != FD_LEN:
            rej["short"] += 1
            return False
        crc, version, n, flags, tag, seq32, ack32, stamp, t = FD_HEADER.unpack_from(data)
        if zlib.crc32(memoryview(data)[4:], self._crc32s[k]) != crc:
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
        # The age is relative to the best transit seen (the sender's monotonic clock is another host's
        # on a real bus, as in codec.FrameChecker): late or ahead by more than stale_ns is stale.
        d = now_ns - stamp
        base = self._fd_base
        stale = self.stale_ns is not None and base is not None and not -self.stale_ns <= d - base <= self.stale_ns
        if not self._passes(vals, t, stale, seq32, now_ns, k):
            return False
        if base is None:
            self._fd_base = d
        elif d < base:  # one frame moves the base by at most 1/8 of the window (it cannot lock the sender out)
            step = (self.stale_ns or 0) // 8
            self._fd_base = d if d >= base - step else base - step
        if self._split:
            got = self._complete(k, bytes(data[4:FD_HEADER.size]), vals, stamp, seq32, now_ns)
            if got is None:
                return False
            vals = got
        self._load_fd(out, flags, ack32, stamp, t, vals)
        return True

    def _feed_sec(self, data: bytes | bytearray | None, out: Any, now_ns: int, wall_off_ns: int, k: int) -> bool:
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
        if not hmac.compare_digest(self._auths[k].mac(memoryview(data)[:SEC_FV_OFF], fv), bytes(data[SEC_MAC_OFF:])):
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
        if not self._passes(vals, t, self.stale_ns is not None and age_us * 1000 > self.stale_ns, seq32, now_ns, k):
            return False
        self.last_fv = fv
        stamp = now_ns - age_us * 1000
        if self._split:
            got = self._complete(k, bytes(data[:SEC_VALUES_OFF]), vals, stamp, seq32, now_ns)
            if got is None:
                return False
            vals, stamp = got, self._part_stamp
        self._load_fd(out, flags, ack32, stamp, t, vals)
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
        self._open_key = None
