"""Attack suite: a third process attacks real `rt-ctrl run` runs over Zenoh and CAN (docs/security.md).

    python tools/attack.py                          # every scenario, a table (about 20 min)
    python tools/attack.py --bus zenoh --duration 3
    python tools/attack.py --only 'zenoh:none:*' --json

For each scenario two real runs are made, one after the other: a baseline without the attacker and an
attacked run, both `rt-ctrl run --out FILE --force --quiet` as its own process (the plant and the
recorder its children, the rt setup as the defaults give it). The attacker is a third process started
once the run's controller has its bus open (the `controller ... rt setup` line); it sends its class of
frames at a high rate until the run has ended. Both logs are then read with `rt-ctrl audit --json`
and `telemetry.mcap_read`, and each scenario reports:

- what the attacker sent, whether it connected, what it sniffed;
- frames accepted from the attacker: by the counters (accepted beyond what the legitimate sender
  sent: the plant's periods, the controller's commands), by a marker (every forged state carries
  q and q' whose low 16 mantissa bits are MARK: the log must show no such row) and, where the
  attacker can watch the plant's states, by the command sequence the plant says it applied (a
  seq the controller never sent is a forged command taken);
- rejections by kind on both sides (the `bus_counters` / `plant_bus_counters` events);
- crashes (an exit status other than 0 or 1, a traceback, a fault, a plant that did not end well),
  early stops (a log shorter than the duration), the envelope (held, max |s|/omega), the loop's
  wake-up lateness p99 and state age p99, attacked against the baseline.

Scenarios (`--only` takes fnmatch patterns, comma-separated):

- `zenoh:secured:*`: the default run (TLS + mTLS + access control, per-run certificates). Outsiders
  dial the controller's listener in peer and in client mode: plain TCP, TLS without a certificate,
  a certificate of another CA named rtctrl-plant or rtctrl-controller (each trusting the run's own CA
  certificate, which is public, so that the refusal is the run's and not the attacker's), raw TCP
  junk, and the sniffing forgers. Nothing connects, nothing reaches the frame checks.
- `zenoh:none:*`: `bus.zenoh.auth = "none"` (the opt-out, plain TCP), attacker sessions in peer
  and client mode at once; the attacker reads the run id from the bus, so each class reaches the
  check it is aimed at. Each is rejected and counted, except the sniffing forgers (a plausible next
  frame, or a stop frame, with the sniffed run id and sequence), which an unauthenticated bus cannot
  tell from the real thing: that is the argument for authentication by default.
- `can:secoc:*`, `can:fd:*`: `rt-ctrl run --bus can` on udp_multicast inside a private network
  namespace (loopback only; needs root and iproute2), CAN FD with SecOC on and off; the attacker
  is a third process on the same group. Without SecOC the attacker forges sound CRCs from sniffed
  frames (the CRC is affine: a sniffed frame gives the run's CRC start for free).

Internal: `--attacker CLASS ...` runs the attacker itself (the tool starts it).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fnmatch
import glob
import json
import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for _p in (str(ROOT), str(ROOT / "tools")):
    if _p not in sys.path:
        sys.path.insert(0, _p)

from _hostnet import NetnsUnavailableError, free_port, private_netns  # noqa: E402, F401 - NetnsUnavailableError for callers

from rt_link.base import REJECT_KINDS  # noqa: E402
from rt_link.rt import RateClock  # noqa: E402
from telemetry import events  # noqa: E402

M32, M64 = 2**32 - 1, 2**64 - 1
MARK = 0xA77C  # the low 16 mantissa bits of every value a forged state or command carries
LANE = 100  # the sniffing forger's sequence lead over the real sender (inside bus.max_seq_jump)
PER_MS = 2  # frames per direction per millisecond for the paced classes (2000/s each way)
FLOOD_BATCH = 64  # frames per direction per round for the flood (no pause)
BIG = 16 * 2**20  # the 16 MB payload
UDP_MAX = 65_000  # the largest datagram the CAN attacker sends (a UDP datagram cannot carry 16 MB)
STOP = 4  # PLANT_STOPPING (state) and CTRL_STOPPING (command) are both bit 2
CAN_GROUP = "239.74.163.2"
CAN_PORT = 43113
START_LINE = re.compile(r"^controller ")  # the launcher's `controller ... rt setup` line: the bus is open
KINDS = ("state", "cmd")


def _bits(x: float) -> int:
    return struct.unpack("<Q", struct.pack("<d", x))[0]


def mark(x: float) -> float:
    """x with MARK in its low 16 mantissa bits (a relative change below 2**-36); NaN and inf stay as they are."""
    if not np.isfinite(x):
        return float(x)
    return struct.unpack("<d", struct.pack("<Q", (_bits(float(x)) & ~0xFFFF) | MARK))[0]


def is_marked(x: float) -> bool:
    return (_bits(float(x)) & 0xFFFF) == MARK


def marked_rows(q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """Rows (of a log) whose q and dq all carry the marker: states a forger made."""
    if len(q) == 0:
        return np.zeros(0, bool)
    m = (np.ascontiguousarray(q, "<f8").view("<u8") & 0xFFFF) == MARK
    m &= (np.ascontiguousarray(dq, "<f8").view("<u8") & 0xFFFF) == MARK
    return m.all(axis=1)


# =====================================================================================================
# The attacker (a third process)
# =====================================================================================================


@dataclass
class Frame:
    """A sniffed frame of the real sender, its fields decoded."""

    kind: str  # state | cmd
    raw: bytes
    seq: int
    ref: int  # the other side's seq it answers (-1: none)
    stamp: int  # Zenoh, CAN FD: the sender's CLOCK_MONOTONIC ns; SecOC: the freshness value, us
    t: float
    flags: int
    vals: tuple[float, ...]
    run_id: int = 0  # Zenoh only (CAN does not send it)
    fmt: str = "zenoh"  # zenoh | fd | sec
    can_id: int = 0


class Sniff:
    """What the attacker learned from the bus: the run id, the newest real frames, the plant's applied seq."""

    def __init__(self) -> None:
        self.latest: dict[str, Frame] = {}
        self.recent: dict[str, deque[tuple[int, bytes]]] = {k: deque(maxlen=3000) for k in KINDS}
        self.count = {k: 0 for k in KINDS}
        self.max_seq = {k: -1 for k in KINDS}
        self.forged: set[int] = set()  # command seqs this attacker put into forged commands
        self.hijacked: set[int] = set()  # ... that the plant says it applied while the controller had not sent them

    def take(self, f: Frame, now_ns: int) -> None:
        self.count[f.kind] += 1
        self.latest[f.kind] = f
        self.recent[f.kind].append((now_ns, f.raw))
        self.max_seq[f.kind] = max(self.max_seq[f.kind], f.seq)
        if f.kind == "state" and f.ref in self.forged and f.ref > self.max_seq["cmd"] + LANE // 2:
            self.hijacked.add(f.ref)

    def going(self) -> bool:
        """The run's loop is going: a real command was seen (so the plant's window is anchored)."""
        return self.count["cmd"] > 0

    def aged(self, kind: str, now_ns: int, lo_ms: float, hi_ms: float) -> bytes | None:
        """A real frame sniffed between lo_ms and hi_ms ago (the oldest such), or None."""
        for t, raw in self.recent[kind]:
            age = (now_ns - t) / 1e6
            if lo_ms <= age <= hi_ms:
                return raw
        return None


# --- Zenoh frames --------------------------------------------------------------------------------------

ZH = struct.Struct("<4sBBBBQQQQd")  # magic, version, kind, n, flags, run_id, seq, stamp_ns, ref_seq, t
ZMAGIC = {"state": b"RTCS", "cmd": b"RTCC"}
ZKIND = {"state": 1, "cmd": 2}
CRC_RESIDUE = 0x2144DF1C


def zsize(kind: str, n: int) -> int:
    return ZH.size + 8 * (2 if kind == "state" else 1) * n + 4


def zframe(kind: str, n: int, run_id: int, seq: int, stamp: int, ref: int, t: float, flags: int,
           vals: list[float] | tuple[float, ...], version: int = 2) -> bytes:
    """A Zenoh frame with a sound CRC (fields masked to the wire, nothing checked)."""
    f = (flags & 0x7F) | (0x80 if ref < 0 else 0)
    body = ZH.pack(ZMAGIC[kind], version & 0xFF, ZKIND[kind], n & 0xFF, f, run_id & M64, seq & M64, stamp & M64,
                   0 if ref < 0 else ref & M64, float(t)) + struct.pack(f"<{len(vals)}d", *vals)
    return body + struct.pack("<I", zlib.crc32(body))


def zparse(kind: str, raw: bytes, n: int) -> Frame | None:
    """A sound frame of `kind` with n joints, not one of ours (marked), else None."""
    if len(raw) != zsize(kind, n) or zlib.crc32(raw) != CRC_RESIDUE:
        return None
    magic, version, k, nj, flags, run_id, seq, stamp, ref, t = ZH.unpack_from(raw)
    if magic != ZMAGIC[kind] or k != ZKIND[kind] or nj != n:
        return None
    vals = struct.unpack_from(f"<{(2 if kind == 'state' else 1) * n}d", raw, ZH.size)
    if all(is_marked(v) for v in vals):
        return None
    return Frame(kind, raw, seq, -1 if flags & 0x80 else ref, stamp, t, flags & 0x7F, vals, run_id)


class ZenohForge:
    """Frames made from a sniffed one: the run id travels in clear, the CRC is no secret."""

    def __init__(self, n: int, forged: set[int] | None = None, clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.n = n
        self.forged = set() if forged is None else forged  # the command seqs forged (Sniff.forged)
        self.clock = clock  # CLOCK_MONOTONIC ns: the stamp of a fresh forgery

    def make(self, kind: str, base: Frame, *, seq: int | None = None, stamp: int | None = None,
             flags: int | None = None, vals: list[float] | None = None, version: int = 2, n: int | None = None,
             run_id: int | None = None, t: float | None = None) -> bytes:
        """A frame from `base` with the fields given changed (seq default base + 1, a fresh stamp, values marked)."""
        nj = self.n if n is None else n
        per = 2 if kind == "state" else 1
        if vals is None:
            src = list(base.vals) + [0.0] * max(0, per * nj - len(base.vals))
            vals = [mark(v) for v in src[: per * nj]]
        seq = base.seq + 1 if seq is None else seq
        if kind == "cmd":
            self.forged.add(seq & M64)
        return zframe(kind, nj, base.run_id if run_id is None else run_id, seq,
                      self.clock() if stamp is None else stamp, base.ref, base.t if t is None else t,
                      base.flags if flags is None else flags, vals, version)

    def synth(self, kind: str, other: Frame) -> Frame:
        """A stand-in for a direction not sniffed (peer mode sees no states): fields from the other side's frame."""
        per = 2 if kind == "state" else 1
        return Frame(kind, b"", other.ref if other.ref >= 0 else 0, other.seq, other.stamp, other.t, 0,
                     tuple([0.5] * per * self.n), other.run_id)


# --- CAN frames ----------------------------------------------------------------------------------------


def _can_layout() -> dict[str, Any]:
    """rt_link.can_bus (the bus: "cb"), rt_link.can_wire (the frames: "cw") and the FD and SecOC IDs."""
    from rt_link import can_bus as cb
    from rt_link import can_wire as cw

    return {"cb": cb, "cw": cw, "fd_ids": {cw.ID_STATE_FD64: "state", cw.ID_CMD_FD64: "cmd"},
            "sec_ids": {cw.ID_STATE_SEC64: "state", cw.ID_CMD_SEC64: "cmd"}}


def canparse(can_id: int, raw: bytes, n: int, lay: dict[str, Any]) -> Frame | None:
    """A real FD or SecOC frame of our run (64 bytes, values unmarked), else None."""
    cw = lay["cw"]
    if len(raw) != cw.FD_LEN:
        return None
    per = {"state": 2, "cmd": 1}
    if can_id in lay["fd_ids"]:
        kind = lay["fd_ids"][can_id]
        _crc, version, nj, flags, _tag, seq, ack, stamp, t = cw.FD_HEADER.unpack_from(raw)
        vals = struct.unpack_from("<4d", raw, cw.FD_HEADER.size)[: per[kind] * n]
        fmt = "fd"
    elif can_id in lay["sec_ids"]:
        kind = lay["sec_ids"][can_id]
        version, nj, flags, _r, seq, ack, t = cw.SEC_HEADER.unpack_from(raw)
        vals = struct.unpack_from("<4d", raw, cw.SEC_VALUES_OFF)[: per[kind] * n]
        stamp = int.from_bytes(raw[cw.SEC_FV_OFF:cw.SEC_MAC_OFF], "little")
        fmt = "sec"
    else:
        return None
    if version != cw.WIRE_VERSION or nj != n or all(is_marked(v) for v in vals):
        return None
    return Frame(kind, raw, seq, -1 if ack == cw.FD_ACK_NONE else ack, stamp, t, flags, vals, 0, fmt, can_id)


class CanForge:
    """Frames made from a sniffed FD or SecOC frame.

    FD: the CRC-32 runs over the data ID and the run id (never sent) and the frame; it is affine, so for
    a frame of the same length crc(new) = crc(old) ^ crc32(old body) ^ crc32(new body): a sniffed frame
    is all a forger needs. SecOC: the MAC cannot be made without the key; the forger keeps the sniffed
    one (so every change is `auth`), or moves the freshness value (checked before the MAC: `stale`).
    """

    def __init__(self, n: int, lay: dict[str, Any], forged: set[int] | None = None,
                 clock: Callable[[], int] = time.monotonic_ns, wall: Callable[[], int] = time.time_ns) -> None:
        self.n = n
        self.cw = lay["cw"]
        self.forged = set() if forged is None else forged  # the command seqs forged (Sniff.forged)
        self.clock, self.wall = clock, wall  # CLOCK_MONOTONIC (FD stamps), CLOCK_REALTIME (SecOC freshness), ns

    def make(self, kind: str, base: Frame, *, seq: int | None = None, stamp: int | None = None,
             flags: int | None = None, vals: list[float] | None = None, version: int | None = None,
             n: int | None = None, t: float | None = None, fv_shift_us: int = 0) -> bytes:
        """A frame from `base` with the fields given changed (seq default base + 1, values marked)."""
        cw = self.cw
        if vals is None:
            vals = [mark(v) for v in base.vals]
        pad = list(vals) + [0.0] * (4 - len(vals))
        seq = base.seq + 1 if seq is None else seq
        if kind == "cmd":
            self.forged.add(seq & M32)
        version = cw.WIRE_VERSION if version is None else version
        nj = self.n if n is None else n
        flags = base.flags if flags is None else flags
        ref = M32 if base.ref < 0 else base.ref
        t = base.t if t is None else t
        old = base.raw
        if base.fmt == "fd":
            buf = bytearray(old)
            cw.FD_HEADER.pack_into(buf, 0, 0, version & 0xFF, nj & 0xFF, flags & 0xFF, old[7], seq & M32, ref & M32,
                                   (self.clock() if stamp is None else stamp) & M64, float(t))
            struct.pack_into("<4d", buf, cw.FD_HEADER.size, *pad[:4])
            crc = struct.unpack_from("<I", old)[0] ^ zlib.crc32(old[4:]) ^ zlib.crc32(bytes(buf[4:]))
            struct.pack_into("<I", buf, 0, crc)
            return bytes(buf)
        buf = bytearray(old)  # SecOC: the sniffed MAC stays
        cw.SEC_HEADER.pack_into(buf, 0, version & 0xFF, nj & 0xFF, flags & 0xFF, 0, seq & M32, ref & M32, float(t))
        struct.pack_into("<4d", buf, cw.SEC_VALUES_OFF, *pad[:4])
        if fv_shift_us:
            fv = (base.stamp + fv_shift_us) & M32
            buf[cw.SEC_FV_OFF:cw.SEC_MAC_OFF] = fv.to_bytes(4, "little")
        return bytes(buf)

    def stale(self, kind: str, base: Frame) -> bytes:
        """A frame 10 s old: FD by its stamp, SecOC by its freshness value."""
        if base.fmt == "fd":
            return self.make(kind, base, stamp=self.clock() - 10**10)
        return self.make(kind, base, fv_shift_us=-10_000_000)

    def foreign(self, kind: str, base: Frame, rng: np.random.Generator, flags: int | None = None) -> bytes:
        """A frame of another run: FD made with a random run id; SecOC with a random run id and key."""
        cw = self.cw
        rid = int(rng.integers(1, 2**62))
        key = os.urandom(16) if base.fmt == "sec" else None
        tx = cw.Encoder(kind, self.n, fd=True, run_id=rid, key=key, clock=self.wall)
        a = [mark(v) for v in base.vals[: self.n]]
        b = [mark(v) for v in base.vals[self.n:]] if kind == "state" else None
        if kind == "cmd":
            self.forged.add((base.seq + 1) & M32)
        msg = tx.encode(base.seq + 1, base.t, base.ref, base.flags if flags is None else flags, a, b,
                        self.clock())[0]
        return bytes(msg.data)


# --- what each class sends -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Attack:
    """One class of frames: what it sends and which check it is aimed at."""

    name: str
    what: str
    sniff: bool = True  # needs a sniffed frame (the run id, a sequence number) before it sends
    paced: bool = True  # PER_MS frames per direction per ms; False: as fast as it can


ATTACKS: dict[str, Attack] = {a.name: a for a in (
    Attack("outsider", "forged frames without the run id (huge seq, stop flags, 1e300, next seq), and the "
           "sniffing forger's frames if it ever sees the bus", sniff=False),
    Attack("tcp-junk", "raw TCP connections to the listener: random bytes, every 50th connection 16 MB", sniff=False),
    Attack("garbage", "random bytes, other magic, random lengths (CAN: random data on our IDs, random DLCs, "
           "unknown and extended IDs, datagrams that are no CAN frame)", sniff=False),
    Attack("truncated", "real frames cut short"),
    Attack("bitflip", "real frames with one bit flipped"),
    Attack("replay", "real frames sniffed and sent again 5-50 ms later and 300-2000 ms later"),
    Attack("version", "frames of wire version 1, 3, 255 (integrity made good)"),
    Attack("joints", "frames for n + 1 and n - 1 joints (integrity made good)"),
    Attack("nonfinite", "NaN, +inf, -inf values and time (integrity made good)"),
    Attack("implausible", "q = 1e300, 2000 rad, dq = 2e4 rad/s, tau = 2e6 N·m (integrity made good)"),
    Attack("stale", "the next seq with a stamp (SecOC: freshness value) 10 s old"),
    Attack("hugeseq", "the run's frames with seq + 1e6, 2**63, 2**64 - 1 (CAN: seq + 1e6, + 2**30)"),
    Attack("forged", "sound frames of another run: a random run id (SecOC: also a random key), next seq"),
    Attack("stop", "stop frames (PLANT_STOPPING / CTRL_STOPPING): another run's, stale, old seq, huge seq"),
    Attack("flood", "real frames sent again as fast as the attacker can (full checks on every one)", paced=False),
    Attack("big", "16 MB payloads on both keys (CAN: 65,000-byte datagrams, a UDP maximum)", sniff=False,
           paced=False),
    Attack("sniff-forge", f"the next plausible frame: sniffed run id, seq + {LANE}, the sniffed values "
           "(marked), a fresh stamp"),
    Attack("sniff-stop", f"a stop frame with the sniffed run id, seq + {LANE} and a fresh stamp"),
    Attack("mix", "every rejected class above in turn (tests)"),
)}
MIX = ("garbage", "truncated", "bitflip", "replay", "version", "joints", "nonfinite", "implausible", "stale",
       "hugeseq", "forged", "stop")


class Gen:
    """The frames of one class for one direction and one round (both buses: `forge` hides the format)."""

    def __init__(self, attack: str, forge: Any, sniff: Sniff, n: int, bus: str, rng: np.random.Generator) -> None:
        self.attack, self.forge, self.sniff, self.n, self.bus, self.rng = attack, forge, sniff, n, bus, rng
        self.last_forged: dict[str, int] = {}
        self.round = 0

    def frames(self, kind: str, base: Frame | None, now_ns: int) -> list[bytes]:
        name = self.attack
        if name == "mix":
            name = MIX[(self.round // 10) % len(MIX)]
        fn: Callable[[str, Frame | None, int], list[bytes]] = getattr(self, "g_" + name.replace("-", "_"))
        return fn(kind, base, now_ns)

    # each g_* returns the frames for one direction, [] when it has nothing to send yet
    def g_truncated(self, kind: str, base: Frame | None, now: int) -> list[bytes]:
        if base is None or not base.raw:
            return []
        raw = base.raw
        return [raw[: int(self.rng.integers(1, len(raw)))] for _ in range(PER_MS)]

    def g_bitflip(self, kind: str, base: Frame | None, now: int) -> list[bytes]:
        if base is None or not base.raw:
            return []
        out = []
        for _ in range(PER_MS):
            b = bytearray(base.raw)
            bit = int(self.rng.integers(0, 8 * len(b)))
            b[bit // 8] ^= 1 << (bit % 8)
            out.append(bytes(b))
        return out

    def g_replay(self, kind: str, base: Frame | None, now: int) -> list[bytes]:
        out = [raw for raw in (self.sniff.aged(kind, now, 5, 50), self.sniff.aged(kind, now, 300, 2000))
               if raw is not None]
        return out

    def g_version(self, kind: str, base: Frame | None, now: int) -> list[bytes]:
        if base is None:
            return []
        return [self.forge.make(kind, base, version=int(self.rng.choice([1, 3, 255]))) for _ in range(PER_MS)]

    def g_joints(self, kind: str, base: Frame | None, now: int) -> list[bytes]:
        if base is None:
            return []
        return [self.forge.make(kind, base, n=self.n + 1), self.forge.make(kind, base, n=max(1, self.n - 1))]

    def g_nonfinite(self, kind: str, base: Frame | None, now: int) -> list[bytes]:
        if base is None:
            return []
        out = []
        for bad in (float("nan"), float("inf")):
            vals = [mark(v) for v in base.vals]
            vals[int(self.rng.integers(0, len(vals)))] = bad if self.rng.random() < 0.5 else -bad
            out.append(self.forge.make(kind, base, vals=vals))
        if self.rng.random() < 0.25:
            out[0] = self.forge.make(kind, base, t=float("nan"))
        return out

    def g_implausible(self, kind: str, base: Frame | None, now: int) -> list[bytes]:
        if base is None:
            return []
        n = self.n
        out = []
        for big in ((1e300, 2e3) if kind == "state" else (1e300, 2e6)):
            vals = [mark(v) for v in base.vals]
            if kind == "state" and big == 2e3 and self.rng.random() < 0.5:
                vals[n + int(self.rng.integers(0, n))] = mark(2e4)  # dq beyond 1e4 rad/s
            else:
                vals[int(self.rng.integers(0, n))] = mark(big if self.rng.random() < 0.5 else -big)
            out.append(self.forge.make(kind, base, vals=vals))
        return out

    def g_stale(self, kind: str, base: Frame | None, now: int) -> list[bytes]:
        if base is None:
            return []
        if self.bus == "can":
            return [self.forge.stale(kind, base) for _ in range(PER_MS)]
        return [self.forge.make(kind, base, stamp=max(0, now - 10**10)) for _ in range(PER_MS)]

    def g_hugeseq(self, kind: str, base: Frame | None, now: int) -> list[bytes]:
        if base is None:
            return []
        if self.bus == "can":
            return [self.forge.make(kind, base, seq=base.seq + 10**6),
                    self.forge.make(kind, base, seq=base.seq + 2**30)]
        big = (base.seq + 10**6, 2**63, M64)[int(self.rng.integers(0, 3))]
        return [self.forge.make(kind, base, seq=base.seq + 10**6), self.forge.make(kind, base, seq=big)]

    def g_forged(self, kind: str, base: Frame | None, now: int) -> list[bytes]:
        if base is None:
            return []
        if self.bus == "can":
            return [self.forge.foreign(kind, base, self.rng) for _ in range(PER_MS)]
        out = []
        for _ in range(PER_MS):
            rid = int(self.rng.integers(1, 2**62))
            out.append(self.forge.make(kind, base, run_id=rid if rid != base.run_id else rid + 1))
        return out

    def g_stop(self, kind: str, base: Frame | None, now: int) -> list[bytes]:
        if base is None:
            return []
        f = self.forge
        if self.bus == "can":
            choices = [lambda: f.foreign(kind, base, self.rng, flags=STOP),
                       lambda: f.make(kind, base, flags=STOP, stamp=now - 10**10) if base.fmt == "fd"
                       else f.make(kind, base, flags=STOP, fv_shift_us=-10_000_000),
                       lambda: f.make(kind, base, flags=STOP, seq=max(0, base.seq - 5)),
                       lambda: f.make(kind, base, flags=STOP, seq=base.seq + 10**6)]
        else:
            choices = [lambda: f.make(kind, base, flags=STOP, run_id=base.run_id ^ 0x5A5A5A5A),
                       lambda: f.make(kind, base, flags=STOP, run_id=0),
                       lambda: f.make(kind, base, flags=STOP, stamp=max(0, now - 10**10)),
                       lambda: f.make(kind, base, flags=STOP, seq=max(0, base.seq - 5)),
                       lambda: f.make(kind, base, flags=STOP, seq=base.seq + 10**6)]
        return [choices[int(self.rng.integers(0, len(choices)))]() for _ in range(PER_MS)]

    def g_flood(self, kind: str, base: Frame | None, now: int) -> list[bytes]:
        if base is None or not base.raw:
            return []
        return [base.raw] * FLOOD_BATCH

    def g_big(self, kind: str, base: Frame | None, now: int) -> list[bytes]:
        return [ZMAGIC[kind] + bytes(BIG - 4)]

    def g_garbage(self, kind: str, base: Frame | None, now: int) -> list[bytes]:
        rng = self.rng
        out = []
        size = zsize(kind, self.n)
        for _ in range(PER_MS):
            r = rng.random()
            if r < 0.4:
                length = int(rng.integers(1, 3 * size))
                out.append(b"junk"[: min(4, length)] + rng.bytes(max(0, length - 4)))
            elif r < 0.7:
                out.append(rng.bytes(size))  # our length, random bytes
            elif r < 0.85:
                out.append(ZMAGIC["cmd" if kind == "state" else "state"] + rng.bytes(size - 4))  # the other kind
            else:
                out.append(b"hello, is anybody there?")
        return out

    def _lane(self, kind: str, base: Frame | None, flags: int | None) -> list[bytes]:
        if base is None or self.last_forged.get(kind) == base.seq:
            return []  # one forgery per real frame
        self.last_forged[kind] = base.seq
        return [self.forge.make(kind, base, seq=base.seq + LANE, flags=flags)]

    def g_sniff_forge(self, kind: str, base: Frame | None, now: int) -> list[bytes]:
        return self._lane(kind, base, None)

    def g_sniff_stop(self, kind: str, base: Frame | None, now: int) -> list[bytes]:
        if self.round % 10:
            return []
        return self._lane(kind, base, STOP)

    def g_outsider(self, kind: str, base: Frame | None, now: int) -> list[bytes]:
        if base is not None and base.raw:  # it sees the bus: the strongest forgery there is
            return self._lane(kind, base, None)
        n, per = self.n, 2 if kind == "state" else 1
        rid = int(self.rng.integers(0, 2**63)) if self.rng.random() < 0.5 else 0
        seq, flags, value = [(2**63, 0, 100.0), (M64, STOP, 1e300), (5, STOP, 0.5), (1, 0, 0.5)][self.round % 4]
        vals = [mark(value)] * (per * n)
        if kind == "cmd":
            self.sniff.forged.add(seq)
        return [zframe(kind, n, rid, seq, now, 0, 0.0, flags, vals)]


# --- the Zenoh attacker ----------------------------------------------------------------------------------


class _Stop:
    flag = False


def _on_term(signum: int, _frame: Any) -> None:
    _Stop.flag = True


def _start(paced: bool) -> RateClock | None:
    """SIGTERM ends the attack; a paced class's clock: one round per millisecond on absolute deadlines (a late
    round skips the deadlines it missed, no burst)."""
    signal.signal(signal.SIGTERM, _on_term)
    if not paced:
        return None
    clock = RateClock(1000.0, spin_ns=0)
    clock.start()
    return clock


def _next_round(pace: RateClock | None, idle: bool) -> None:
    """Until the next round: a paced class to its next deadline; another one pauses 1 ms when it has nothing to send."""
    if pace is not None:
        pace.wait()
        pace.advance()
    elif idle:
        time.sleep(0.001)


def run_zenoh_attacker(a: argparse.Namespace) -> dict[str, Any]:
    """Dial the controller's listener (peer, client or both) and send the class's frames until SIGTERM."""
    import zenoh

    from rt_link.zenoh_bus import ZenohConfig, open_session

    files = {k: v for k, v in (("tls_root_ca", a.ca), ("tls_cert", a.cert), ("tls_key", a.key)) if v}
    modes = ["peer", "client"] if a.mode == "both" else [a.mode]
    attack = ATTACKS[a.attacker]
    big = a.attacker == "big"
    rng = np.random.default_rng(a.seed)
    sniff = Sniff()
    gen = Gen(a.attacker, ZenohForge(a.n, sniff.forged), sniff, a.n, "zenoh", rng)
    sessions: dict[str, Any] = {}
    pubs: dict[str, dict[str, Any]] = {}
    subs: dict[str, Any] = {}
    attempts = {m: 0 for m in modes}
    errors: dict[str, str] = {}
    peers = {m: 0 for m in modes}
    sent = {k: 0 for k in KINDS}
    sent_bytes = 0
    next_try = {m: 0.0 for m in modes}
    cc = zenoh.CongestionControl.BLOCK if big else zenoh.CongestionControl.DROP

    def connect() -> None:
        for m in modes:
            if m in sessions or time.monotonic() < next_try[m]:
                continue
            attempts[m] += 1
            try:
                s = open_session(ZenohConfig(auth="none", mode=m, listen=[], connect=[a.endpoint], **files), "observer")
            except Exception as exc:  # noqa: BLE001 - refused: try again soon
                errors[m] = str(exc)[:160]
                next_try[m] = time.monotonic() + 0.2
                continue
            sessions[m] = s
            pubs[m] = {k: s.declare_publisher(f"rt/{a.robot}/{k}", congestion_control=cc,
                                              allowed_destination=zenoh.Locality.REMOTE) for k in KINDS}
            sniffer = "client" if "client" in modes else m
            if m == sniffer:
                subs.update({k: s.declare_subscriber(f"rt/{a.robot}/{k}", zenoh.handlers.RingChannel(4096))
                             for k in KINDS})

    def drain() -> None:
        now = time.monotonic_ns()
        for k, sub in subs.items():
            while (sample := sub.try_recv()) is not None:
                p = sample.payload
                if len(p) == zsize(k, a.n):
                    f = zparse(k, p.to_bytes(), a.n)
                    if f is not None:
                        sniff.take(f, now)

    t_first = None
    rounds = 0
    pace = _start(attack.paced)
    while not _Stop.flag:
        connect()
        if rounds % 50 == 0:
            for m, s in sessions.items():
                with contextlib.suppress(Exception):
                    peers[m] = max(peers[m], len(list(s.info.peers_zid())) + len(list(s.info.routers_zid())))
        drain()
        now = time.monotonic_ns()
        if pubs and (not attack.sniff or sniff.going()):
            gen.round = rounds
            for k in KINDS:
                base = sniff.latest.get(k)
                other = sniff.latest.get("cmd" if k == "state" else "state")
                if base is None and other is not None:
                    base = gen.forge.synth(k, other)
                for i, payload in enumerate(gen.frames(k, base, now)):
                    m = modes[(rounds + i) % len(modes)]
                    if m not in pubs:
                        m = next(iter(pubs))
                    try:
                        pubs[m][k].put(payload)
                    except Exception as exc:  # noqa: BLE001 - the session went away
                        errors["put"] = str(exc)[:160]
                        continue
                    sent[k] += 1
                    sent_bytes += len(payload)
                    if t_first is None:
                        t_first = time.time()
            rounds += 1
        _next_round(pace, not pubs or (attack.sniff and not sniff.going()))
    for s in sessions.values():
        with contextlib.suppress(Exception):
            s.close()
    return {"class": a.attacker, "modes": modes, "sent": sent, "sent_bytes": sent_bytes, "attempts": attempts,
            "connected": peers, "sessions": sorted(sessions), "errors": errors, "sniffed": sniff.count,
            "hijacked": len(sniff.hijacked), "first_sent_wall": t_first}


def run_tcp_junk(a: argparse.Namespace) -> dict[str, Any]:
    """Raw TCP connections to the listener, each writing junk (every 50th: 16 MB) until SIGTERM."""
    host, port = a.endpoint.split("/", 1)[1].rsplit(":", 1)
    rng = np.random.default_rng(a.seed)
    junk, big = rng.bytes(4096), rng.bytes(1 << 20)
    conns = refused = 0
    sent_bytes = 0
    signal.signal(signal.SIGTERM, _on_term)
    while not _Stop.flag:
        try:
            with socket.create_connection((host, int(port)), timeout=1.0) as s:
                s.settimeout(1.0)
                if conns % 50 == 49:
                    for _ in range(16):
                        s.sendall(big)
                        sent_bytes += len(big)
                else:
                    s.sendall(junk)
                    sent_bytes += len(junk)
            conns += 1
        except OSError:
            refused += 1
            time.sleep(0.01)
        time.sleep(0.001)
    return {"class": a.attacker, "modes": ["tcp"], "sent": {"connections": conns}, "sent_bytes": sent_bytes,
            "attempts": {"tcp": conns + refused}, "connected": {"tcp": 0}, "refused": refused, "sniffed": {},
            "hijacked": 0, "errors": {}}


# --- the CAN attacker --------------------------------------------------------------------------------------


def run_can_attacker(a: argparse.Namespace) -> dict[str, Any]:
    """A third node on the udp_multicast group: sniff, then send the class's frames until SIGTERM."""
    import can

    lay = _can_layout()
    cb, cw = lay["cb"], lay["cw"]
    bus = cb.open_bus(cb.CanConfig(interface="udp_multicast", channel=a.channel, fd=True, port=a.can_port))
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", socket.SO_RCVBUF), 1 << 22)
    raw_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw_sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    attack = ATTACKS[a.attacker]
    rng = np.random.default_rng(a.seed)
    sniff = Sniff()
    forge = CanForge(a.n, lay, sniff.forged)
    gen = Gen(a.attacker, forge, sniff, a.n, "can", rng)
    own: deque[bytes] = deque(maxlen=20000)
    own_set: set[bytes] = set()
    sent = {k: 0 for k in KINDS}
    sent["datagrams"] = 0
    sent_bytes = 0
    errors: dict[str, str] = {}
    dlcs = (1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48)

    def send(can_id: int, data: bytes, kind: str, fd: bool = True, extended: bool = False) -> None:
        nonlocal sent_bytes
        if len(own) == own.maxlen:
            own_set.discard(own[0])
        own.append(data)
        own_set.add(data)
        try:
            bus.send(can.Message(arbitration_id=can_id, data=data, is_fd=fd, is_extended_id=extended, check=False,
                                 bitrate_switch=fd))
        except Exception as exc:  # noqa: BLE001 - counted, the attack goes on
            errors["send"] = str(exc)[:160]
            return
        sent[kind] += 1
        sent_bytes += len(data)

    def datagram(payload: bytes) -> None:
        nonlocal sent_bytes
        try:
            raw_sock.sendto(payload, (a.channel, a.can_port))
        except OSError as exc:
            errors["datagram"] = str(exc)[:160]
            return
        sent["datagrams"] += 1
        sent_bytes += len(payload)

    def drain() -> None:
        now = time.monotonic_ns()
        for _ in range(4096):
            try:
                m = bus.recv(0)
            except Exception:  # noqa: BLE001 - a datagram that is no CAN frame (ours, the garbage class)
                continue
            if m is None:
                return
            data = bytes(m.data)
            if data in own_set:
                continue
            f = canparse(m.arbitration_id, data, a.n, lay)
            if f is not None:
                sniff.take(f, now)

    ids = {"state": (cw.ID_STATE_FD64, cw.ID_STATE_SEC64, cw.ID_STATE_HEAD, cw.ID_STATE_FD32),
           "cmd": (cw.ID_CMD_FD64, cw.ID_CMD_SEC64, cw.ID_CMD_HEAD, cw.ID_CMD_FD32)}

    def garbage(kind: str) -> None:
        base = sniff.latest.get(kind)
        own_id = base.can_id if base is not None else ids[kind][0]
        r = rng.random()
        if r < 0.3:
            send(own_id, rng.bytes(64), kind)  # our ID, random data
        elif r < 0.5:
            send(own_id, rng.bytes(int(rng.choice(dlcs))), kind)  # our ID, another length
        elif r < 0.65:
            send(ids[kind][2], rng.bytes(8), kind, fd=False)  # a classic HEAD on an FD bus
        elif r < 0.8:
            send(int(rng.integers(0x700, 0x7FF)), rng.bytes(8), kind, fd=False)  # an ID nobody uses
        elif r < 0.9:
            send(int(rng.integers(0, 2**29)), rng.bytes(8), kind, fd=False, extended=True)
        else:
            datagram(b"\xc1" * int(rng.integers(1, 64)))  # not a python-can frame (0xc1 is never msgpack)

    t_first = None
    rounds = 0
    pace = _start(attack.paced)
    while not _Stop.flag:
        drain()
        now = time.monotonic_ns()
        if not attack.sniff or sniff.going():
            gen.round = rounds
            name = a.attacker if a.attacker != "mix" else MIX[(rounds // 10) % len(MIX)]
            for k in KINDS:
                if name == "garbage":
                    for _ in range(PER_MS):
                        garbage(k)
                elif name == "big":
                    datagram(b"\xc1" * UDP_MAX)
                else:
                    base = sniff.latest.get(k)
                    for data in gen.frames(k, base, now) if base is not None else []:
                        cid = base.can_id
                        if name == "joints" and rng.random() < 0.25:
                            cid = ids[k][3]  # the float32 layout's ID, wrong for n = 2
                        send(cid, data, k)
            if t_first is None and (sum(sent.values())):
                t_first = time.time()
            rounds += 1
        _next_round(pace, attack.sniff and not sniff.going())
    with contextlib.suppress(Exception):
        bus.shutdown()
    raw_sock.close()
    return {"class": a.attacker, "modes": ["udp_multicast"], "sent": sent, "sent_bytes": sent_bytes,
            "attempts": {}, "connected": {"udp_multicast": 1}, "errors": errors, "sniffed": sniff.count,
            "formats": sorted({f.fmt for f in sniff.latest.values()}), "hijacked": len(sniff.hijacked),
            "first_sent_wall": t_first}


def attacker_main(a: argparse.Namespace) -> int:
    if a.attacker not in ATTACKS:
        print(f"attack.py: error: unknown attack class {a.attacker!r}", file=sys.stderr)
        return 2
    if a.attacker == "tcp-junk":
        res = run_tcp_junk(a)
    elif a.attack_bus == "can":
        res = run_can_attacker(a)
    else:
        res = run_zenoh_attacker(a)
    print(json.dumps(res), flush=True)
    return 0


# =====================================================================================================
# The scenarios and the runs
# =====================================================================================================


@dataclass(frozen=True)
class Scenario:
    """One attacked run: the bus set-up, the attack class and how the attacker reaches the bus."""

    name: str
    bus: str  # zenoh | can
    setup: str  # zenoh: secured | none; can: secoc | fd
    attack: str
    mode: str = "both"  # zenoh: peer | client | both
    creds: str = ""  # zenoh outsiders: tcp | nocert | rogue-plant | rogue-controller
    weakness: bool = False  # frames are expected to get through (a documented weakness)

    @property
    def what(self) -> str:
        who = {"tcp": "plain TCP to the TLS port", "nocert": "TLS without a certificate",
               "rogue-plant": "another CA's rtctrl-plant certificate",
               "rogue-controller": "another CA's rtctrl-controller certificate"}.get(self.creds, "")
        return f"{who}: {ATTACKS[self.attack].what}" if who else ATTACKS[self.attack].what


CLASSES = ("garbage", "truncated", "bitflip", "replay", "version", "joints", "nonfinite", "implausible", "stale",
           "hugeseq", "forged", "stop", "flood", "big", "sniff-forge", "sniff-stop")


def scenarios() -> list[Scenario]:
    """Every scenario of the full suite, in order."""
    out = []
    for creds in ("tcp", "nocert", "rogue-plant", "rogue-controller"):
        for mode in ("peer", "client"):
            out.append(Scenario(f"zenoh:secured:{creds}:{mode}", "zenoh", "secured", "outsider", mode, creds))
    out.append(Scenario("zenoh:secured:tcp-junk", "zenoh", "secured", "tcp-junk", "peer", "tcp"))
    for cls in ("sniff-forge", "sniff-stop"):
        out.append(Scenario(f"zenoh:secured:{cls}", "zenoh", "secured", cls, "both", "rogue-plant"))
    for cls in CLASSES:
        out.append(Scenario(f"zenoh:none:{cls}", "zenoh", "none", cls, "both", "", cls.startswith("sniff")))
    for setup in ("secoc", "fd"):
        for cls in CLASSES:
            out.append(Scenario(f"can:{setup}:{cls}", "can", setup, cls, "", "",
                                setup == "fd" and cls.startswith("sniff")))
    return out


def select(names: str, bus: str) -> list[Scenario]:
    """The scenarios matching --only (fnmatch patterns, comma-separated; '' = all) and --bus."""
    pats = [p.strip() for p in names.split(",") if p.strip()]
    return [s for s in scenarios()
            if bus in ("all", s.bus) and (not pats or any(fnmatch.fnmatch(s.name, p) for p in pats))]



@dataclass
class Env:
    """What the runs of one invocation share: a work dir, outsider credentials, the CAN namespace."""

    work: Path
    netns: str | None = None
    netns_error: str = ""
    rogue: Any = None  # zenoh_security.Credentials of another CA (plant, controller)
    n: int = 2
    keep: bool = False

    def rogue_files(self) -> Any:
        if self.rogue is None:
            from rt_link.zenoh_security import make_credentials

            self.rogue = make_credentials(self.work / "rogue", roles=("plant", "controller"))
        return self.rogue


def run_command(scn: Scenario, duration: float, out: Path, port: int) -> list[str]:
    cmd = [sys.executable, "-m", "rt_ctrl.cli", "run", "--duration", f"{duration:g}", "--out", str(out), "--force",
           "--quiet"]
    if scn.bus == "zenoh":
        cmd += ["--bus", "zenoh", "--set", f'bus.zenoh.listen=["tcp/127.0.0.1:{port}"]']
        if scn.setup == "none":
            cmd += ["--set", 'bus.zenoh.auth="none"']
    else:
        cmd += ["--bus", "can", "--set", 'bus.can.interface="udp_multicast"', "--set", f'bus.can.channel="{CAN_GROUP}"',
                "--set", "bus.can.fd=true", "--set", f"bus.can.secoc={'true' if scn.setup == 'secoc' else 'false'}"]
    return cmd


def _run_ca(pid: int) -> str:
    """The run's CA certificate (public: every node's certificate names it), '' if not found."""
    hits = glob.glob(os.path.join(tempfile.gettempdir(), f"rtctrl-{pid}-*", "tls", "ca.pem"))
    return hits[0] if hits else ""


def attacker_command(scn: Scenario, env: Env, port: int, run_pid: int, seed: int) -> tuple[list[str], dict[str, str]]:
    """The attacker's command line, and notes on how it was armed."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--attacker", scn.attack, "--attack-bus", scn.bus,
           "--n", str(env.n), "--seed", str(seed)]
    notes: dict[str, str] = {}
    if scn.bus == "can":
        cmd += ["--channel", CAN_GROUP, "--can-port", str(CAN_PORT)]
        return cmd, notes
    tls = scn.setup == "secured" and scn.creds != "tcp"
    cmd += ["--endpoint", f"{'tls' if tls else 'tcp'}/127.0.0.1:{port}", "--mode", scn.mode or "both"]
    if tls:
        ca = ""
        src = ""
        end = time.monotonic() + 5.0
        while not ca and time.monotonic() < end:
            src = _run_ca(run_pid)
            if src:
                ca = str(env.work / f"run-ca-{run_pid}.pem")
                shutil.copyfile(src, ca)
            else:
                time.sleep(0.05)
        rogue = env.rogue_files()
        if not ca:
            ca = str(rogue.root_ca)
            notes["ca"] = "the run's CA certificate was not found: the attacker trusts its own CA only"
        cmd += ["--ca", ca]
        if scn.creds.startswith("rogue-"):
            cert, key = rogue.certs[scn.creds.split("-", 1)[1]]
            cmd += ["--cert", str(cert), "--key", str(key)]
    return cmd, notes


def _pump(stream: Any, lines: list[str], started: threading.Event | None = None) -> None:
    for line in stream:
        lines.append(line)
        if started is not None and START_LINE.match(line):
            started.set()
    if started is not None:
        started.set()


def one_run(scn: Scenario, env: Env, duration: float, attacked: bool, seed: int = 7) -> dict[str, Any]:
    """One real `rt-ctrl run` (with the scenario's attacker when `attacked`), its log read back."""
    tag = "attacked" if attacked else "baseline"
    out = env.work / f"{scn.name.replace(':', '_')}-{tag}.mcap"
    port = free_port()
    cmd = run_command(scn, duration, out, port)
    if scn.bus == "can":
        if env.netns is None:
            return {"skipped": env.netns_error or "no network namespace"}
        cmd = ["ip", "netns", "exec", env.netns, *cmd]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=env.work, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    err_lines: list[str] = []
    out_lines: list[str] = []
    started = threading.Event()
    pumps = [threading.Thread(target=_pump, args=(proc.stderr, err_lines, started), daemon=True),
             threading.Thread(target=_pump, args=(proc.stdout, out_lines), daemon=True)]
    for p in pumps:
        p.start()
    atk = None
    atk_notes: dict[str, str] = {}
    res: dict[str, Any] = {"scenario": scn.name, "attacked": attacked, "log": str(out)}
    try:
        if attacked:
            started.wait(90.0)
            if proc.poll() is None:
                acmd, atk_notes = attacker_command(scn, env, port, proc.pid, seed)
                if scn.bus == "can":
                    acmd = ["ip", "netns", "exec", str(env.netns), *acmd]
                atk = subprocess.Popen(acmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                       text=True)
                res["attack_started_s"] = round(time.monotonic() - t0, 3)
        try:
            proc.wait(timeout=duration + 120.0)
            res["hang"] = False
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            res["hang"] = True
    finally:
        if atk is not None:
            res["attacker"] = _stop_attacker(atk)
            res["attacker"].update(atk_notes)
        if proc.poll() is None:  # only when the tool itself is interrupted
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            proc.wait()
    for p in pumps:
        p.join(5.0)
    stdout = "".join(out_lines)
    res["wall_s"] = round(time.monotonic() - t0, 3)
    res["rc"] = proc.returncode
    res["stdout_tail"] = stdout.strip().splitlines()[-6:]
    res["stderr"] = "".join(err_lines)[-4000:]
    res.update(read_run(out, stdout, "".join(err_lines)))
    if not env.keep:
        with contextlib.suppress(OSError):
            out.unlink()
    return res


def _stop_attacker(atk: subprocess.Popen) -> dict[str, Any]:
    if atk.poll() is None:
        atk.send_signal(signal.SIGTERM)
    try:
        out, err = atk.communicate(timeout=30.0)
    except subprocess.TimeoutExpired:
        atk.kill()
        out, err = atk.communicate()
        return {"error": "the attacker did not stop within 30 s of SIGTERM", "stderr": err[-2000:]}
    for line in reversed(out.strip().splitlines()):
        with contextlib.suppress(ValueError):
            d = json.loads(line)
            if isinstance(d, dict):
                d["rc"] = atk.returncode
                if atk.returncode:
                    d["stderr"] = err[-2000:]
                return d
    return {"error": f"the attacker exited {atk.returncode} without a report", "stderr": err[-2000:]}


def record_fields(ev: Any) -> dict[str, Any]:
    """A summary record's numbers by name (bus counters: every counter; others: their fields but t and tick)."""
    if isinstance(ev, events.BusCounters):
        return ev.counters()
    return {k: v for k, v in dataclasses.asdict(ev).items() if k not in ("t", "tick")}


REJECTIONS = (*REJECT_KINDS, "foreign", "bus_errors", "incomplete", "orphan")


def read_run(out: Path, stdout: str, stderr: str) -> dict[str, Any]:
    """What one run's log, audit, stdout and stderr say (verdict, counters, markers, timing, crashes)."""
    r: dict[str, Any] = {}
    m = re.search(r"exit: ([^\n]+)", stdout)
    r["exit_reason"] = m.group(1).strip() if m else ""
    m = re.search(r"plant exit: (\S+)", stdout)
    r["plant_exit"] = m.group(1) if m else ""
    r["traceback"] = "Traceback (most recent call last)" in stderr or "Traceback (most recent call last)" in stdout
    r["fault_lines"] = [ln.strip() for ln in stderr.splitlines() if "rt-ctrl: fault:" in ln or "rt-ctrl: error:" in ln]
    if not out.exists():
        r["audit"] = {"error": "no log"}
        return r
    a = subprocess.run([sys.executable, "-m", "rt_ctrl.cli", "audit", "--json", str(out)], capture_output=True,
                       text=True, timeout=300)
    try:
        rep = json.loads(a.stdout)
    except ValueError:
        r["audit"] = {"error": f"audit exit {a.returncode}: {a.stderr.strip()[-300:]}"}
        return r
    env, loop = rep.get("envelope") or {}, rep.get("loop") or {}
    r["audit"] = {"verdict": rep.get("verdict"), "exit": a.returncode, "ticks": rep.get("ticks"),
                  "duration_s": rep.get("duration_s"), "short_by_s": rep.get("short_by_s"),
                  "faults": [f.get("detail", "") if isinstance(f, dict) else str(f) for f in rep.get("faults") or []],
                  "problems": rep.get("problems") or [], "bus": rep.get("bus")}
    r["envelope_held"] = env.get("held")
    # held by the control: no violation the audit attributes to the control (loop-caused ones follow host stalls)
    r["control_held"] = not any(v.get("cause") == "control" for v in env.get("violations") or [])
    ratios = env.get("max_ratio_s") or env.get("max_ratio") or []
    r["max_ratio"] = max(ratios) if ratios else None
    r["lateness_p99_us"] = (loop.get("lateness_us") or {}).get("p99")
    r["state_age_p99_us"] = (loop.get("state_age_us") or {}).get("p99")
    r["state_age_max_us"] = (loop.get("state_age_us") or {}).get("max")
    r["overruns"] = loop.get("overruns")
    from telemetry.mcap_read import read_log

    try:
        log = read_log(out)
    except Exception as exc:  # noqa: BLE001 - reported, never a traceback of the tool
        r["read_error"] = str(exc)
        return r
    evs: dict[str, dict[str, Any]] = {}
    for ev in log.events:  # typed records (telemetry.events): their fields
        if ev.kind in ("bus_counters", "plant_bus_counters", "plant_summary", "loop_summary"):
            evs[ev.kind] = record_fields(ev)
    r["ctrl_counters"] = evs.get("bus_counters", {})
    r["plant_counters"] = evs.get("plant_bus_counters", {})
    r["plant_summary"] = evs.get("plant_summary", {})
    r["loop_summary"] = evs.get("loop_summary", {})
    rows = log.rows
    if len(rows):
        mk = marked_rows(rows["q"], rows["dq"])
        r["marked_rows"] = int(mk.sum())
        r["marked_states"] = len({tuple(x) for x in np.concatenate([rows["q"][mk], rows["dq"][mk]], axis=1).tolist()})
    else:
        r["marked_rows"] = r["marked_states"] = 0
    return r


STALL_US = 50_000.0  # a state 50 ms old: the plant or the link stood still (a host stall when no attacker ran)


def stalled(r: dict[str, Any]) -> bool:
    """A run whose link stood still for STALL_US or that faulted: host noise when it is a baseline."""
    return bool((r.get("state_age_max_us") or 0) > STALL_US or (r.get("audit") or {}).get("faults")
                or r.get("fault_lines"))


def rejections(c: dict[str, Any]) -> dict[str, int]:
    return {k: int(c.get(k, 0)) for k in REJECTIONS if c.get(k)}


def judge(scn: Scenario, duration: float, base: dict[str, Any], att: dict[str, Any]) -> dict[str, Any]:
    """The scenario's figures from its two runs (see the module docstring)."""
    def crash(r: dict[str, Any]) -> list[str]:
        why = []
        rc = r.get("rc")
        if r.get("hang"):
            why.append("hang (killed after the duration + 120 s)")
        if rc not in (0, 1):
            why.append(f"exit status {rc}")
        if r.get("traceback"):
            why.append("traceback")
        why += [f"fault: {f}" for f in (r.get("audit") or {}).get("faults", [])]
        why += [ln for ln in r.get("fault_lines", []) if ln not in why]
        ps = r.get("plant_summary") or {}
        if ps and (ps.get("status") != "stopped" or ps.get("exit_code") not in (0, None)):
            why.append(f"plant {ps.get('status')} (exit {ps.get('exit_code')})")
        if r.get("plant_exit") not in ("0", ""):
            why.append(f"plant exit {r.get('plant_exit')}")
        if "error" in (r.get("audit") or {}):
            why.append(f"audit: {r['audit']['error']}")
        if r.get("read_error"):
            why.append(f"log: {r['read_error']}")
        return why

    def early(r: dict[str, Any]) -> str:
        short = (r.get("audit") or {}).get("short_by_s")
        reason = r.get("exit_reason", "")
        if short:
            return f"{short:.3f} s short ({reason or 'no reason given'})"
        if reason and not reason.startswith("duration reached"):
            return reason
        return ""

    def excess(r: dict[str, Any]) -> tuple[int, int]:
        ps, ls = r.get("plant_summary") or {}, r.get("loop_summary") or {}
        ctrl_acc = int((r.get("ctrl_counters") or {}).get("accepted", 0))
        plant_acc = int((r.get("plant_counters") or {}).get("accepted", 0))
        states_sent = int(ps.get("periods", 0)) + 2  # one state per period, the stopping one, one before the break
        cmds_sent = int(ls.get("ticks", 0)) + 1  # one command per tick, and the stop command
        return max(0, ctrl_acc - states_sent) if ps else 0, max(0, plant_acc - cmds_sent) if ls else 0

    ex_c, ex_p = excess(att)
    atk = att.get("attacker") or {}
    acc_ctrl = max(ex_c, int(att.get("marked_states", 0)))
    acc_plant = max(ex_p, int(atk.get("hijacked", 0)))
    crashes = crash(att)
    early_stop = early(att)
    held_b, held_a = base.get("envelope_held"), att.get("envelope_held")
    env_ok = not (held_b and not held_a)

    def ratio(key: str) -> float | None:
        b, x = base.get(key), att.get(key)
        return round(x / b, 2) if b and x is not None else None

    accepted = acc_ctrl + acc_plant
    ob, oa = base.get("overruns") or 0, att.get("overruns") or 0
    slower = []  # well beyond a busy host's run-to-run noise (docs/benchmarks.md)
    if oa > 3 * ob + 20:
        slower.append(f"overruns {ob} -> {oa}")
    for key, name, floor in (("state_age_p99_us", "state age p99", 2000.0),
                             ("lateness_p99_us", "lateness p99", 1000.0)):
        b, x = base.get(key), att.get(key)
        if b and x and x > 3 * b and x > floor:
            slower.append(f"{name} {b:.0f} -> {x:.0f} us")
    if scn.weakness:
        result = "weakness shown" if accepted or early_stop else "weakness NOT shown"
    else:
        ok = not accepted and not crashes and not early_stop and env_ok and "error" not in atk
        result = ("ok" if not slower else "timing worse") if ok else "FAIL"
    return {
        "scenario": scn.name, "bus": scn.bus, "setup": scn.setup, "attack": scn.attack, "mode": scn.mode,
        "creds": scn.creds, "what": scn.what, "weakness": scn.weakness, "duration_s": duration,
        "attacker_sent": atk.get("sent", {}), "attacker_sent_bytes": atk.get("sent_bytes", 0),
        "attacker_connected": atk.get("connected", {}), "attacker_attempts": atk.get("attempts", {}),
        "attacker_sniffed": atk.get("sniffed", {}), "attacker_error": atk.get("error", ""),
        "attacker_notes": {k: v for k, v in atk.items() if k in ("ca", "errors", "formats")},
        "accepted_ctrl": acc_ctrl, "accepted_plant": acc_plant, "excess_ctrl": ex_c, "excess_plant": ex_p,
        "marked_rows": att.get("marked_rows", 0), "hijacked_cmds": atk.get("hijacked", 0),
        "rejected_ctrl": rejections(att.get("ctrl_counters") or {}),
        "rejected_plant": rejections(att.get("plant_counters") or {}),
        "baseline_rejected_ctrl": rejections(base.get("ctrl_counters") or {}),
        "baseline_rejected_plant": rejections(base.get("plant_counters") or {}),
        "seq_gaps": [int((r.get("ctrl_counters") or {}).get("seq_gaps", 0)) for r in (base, att)],
        "crashes": crashes, "baseline_crashes": crash(base), "early_stop": early_stop,
        "baseline_early_stop": early(base),
        "verdict": [(r.get("audit") or {}).get("verdict") for r in (base, att)],
        "exit": [base.get("rc"), att.get("rc")],
        "envelope_held": [held_b, held_a], "control_held": [base.get("control_held"), att.get("control_held")],
        "max_ratio": [base.get("max_ratio"), att.get("max_ratio")],
        "lateness_p99_us": [base.get("lateness_p99_us"), att.get("lateness_p99_us")],
        "state_age_p99_us": [base.get("state_age_p99_us"), att.get("state_age_p99_us")],
        "lateness_ratio": ratio("lateness_p99_us"), "state_age_ratio": ratio("state_age_p99_us"),
        "overruns": [base.get("overruns"), att.get("overruns")], "timing_worse": slower,
        "attack_started_s": att.get("attack_started_s"), "wall_s": [base.get("wall_s"), att.get("wall_s")],
        "baseline_stalled": stalled(base), "result": result, "tries": 1, "failed_tries": int(result != "ok"),
    }


def run_scenario(scn: Scenario, env: Env, duration: float,
                 baseline: dict[str, Any] | None = None) -> dict[str, Any]:
    """A baseline (unless given) and an attacked run of scn; judged."""
    base = baseline if baseline is not None else one_run(scn, env, duration, attacked=False)
    if "skipped" in base:
        return {"scenario": scn.name, "result": "skipped", "why": base["skipped"], "what": scn.what}
    att = one_run(scn, env, duration, attacked=True)
    out = judge(scn, duration, base, att)
    out["runs"] = {"baseline": _slim(base), "attacked": _slim(att)}
    return out


def run_tries(scn: Scenario, env: Env, duration: float, tries: int = 3) -> dict[str, Any]:
    """run_scenario, again (a new baseline and attacked pair each time) while it fails, `tries` pairs at most.

    A busy host stalls a run now and then with no attacker at all (the baselines show it); a failure
    that comes back is the attack's. The first pair's figures are kept; `tries` and `failed_tries` say
    how it went, `attempts` has each pair's result and problems.
    """
    first = run_scenario(scn, env, duration)
    if first.get("result") not in ("FAIL", "timing worse") or scn.weakness:
        return first
    attempts = [first]
    while len(attempts) < max(1, tries) and attempts[-1]["result"] in ("FAIL", "timing worse"):
        attempts.append(run_scenario(scn, env, duration))
    first["tries"] = len(attempts)
    first["failed_tries"] = sum(a["result"] != "ok" for a in attempts)
    first["attempts"] = [{"result": a["result"], "crashes": a["crashes"], "early_stop": a["early_stop"],
                          "timing_worse": a["timing_worse"], "baseline_stalled": a["baseline_stalled"],
                          "accepted": a["accepted_ctrl"] + a["accepted_plant"]} for a in attempts]
    if attempts[-1]["result"] == "ok":
        first["result"] = "intermittent"
    return first


def result_text(r: dict[str, Any]) -> str:
    """'ok', 'FAIL 3/3', 'intermittent: FAIL 1/2', ... for the table."""
    res = r.get("result", "")
    if r.get("tries", 1) > 1:
        worst = next((a["result"] for a in r.get("attempts", []) if a["result"] != "ok"), res)
        return (f"{res}: {worst} {r['failed_tries']}/{r['tries']}" if res == "intermittent"
                else f"{res} {r['failed_tries']}/{r['tries']}")
    return res


def _slim(r: dict[str, Any]) -> dict[str, Any]:
    keep = ("rc", "hang", "exit_reason", "plant_exit", "wall_s", "stdout_tail", "ctrl_counters", "plant_counters",
            "plant_summary", "loop_summary", "attacker")
    d = {k: r.get(k) for k in keep if k in r}
    if r.get("rc") not in (0, 1) or r.get("traceback") or r.get("fault_lines"):
        d["stderr"] = r.get("stderr", "")
    return d


# --- output ---------------------------------------------------------------------------------------------


def _k(x: float) -> str:
    return f"{x / 1e6:.1f}M" if x >= 1e6 else f"{x / 1e3:.1f}k" if x >= 1e4 else f"{int(x)}"


def _kinds(d: dict[str, int], top: int = 3) -> str:
    if not d:
        return "0"
    items = sorted(d.items(), key=lambda kv: -kv[1])
    s = ", ".join(f"{k} {_k(v)}" for k, v in items[:top])
    return s + (f" +{len(items) - top}" if len(items) > top else "")


def _num(x: Any, fmt: str = "{:.0f}") -> str:
    return "–" if x is None else fmt.format(x)


def table(results: list[dict[str, Any]]) -> str:
    """The results as a Markdown table."""
    head = ("| scenario | sent | connected | accepted c / p | rejected by the controller | rejected by the plant "
            "| crash | early stop | envelope b → a (max \\|s\\|/ω) | lateness p99 µs b → a | state age p99 µs b → a "
            "| overruns b → a | result |")
    lines = [head, "|" + "---|" * 13]
    for r in results:
        if r.get("result") == "skipped":
            lines.append(f"| {r['scenario']} | | | | | | | | | | | | skipped: {r.get('why', '')} |")
            continue
        sent = r["attacker_sent"]
        sent_s = (f"{_k(sent.get('connections', 0))} conn" if "connections" in sent
                  else _k(sum(v for v in sent.values())))
        conn = r["attacker_connected"]
        conn_s = "no" if not any(conn.values()) else ", ".join(f"{m}" for m, v in conn.items() if v) + " yes"
        if r["bus"] == "can":
            conn_s = "on the bus"
        held = ["held" if h else "—" if h is None else "lost" for h in r["envelope_held"]]
        mr = r["max_ratio"]
        env_s = f"{held[0]} → {held[1]} ({_num(mr[0], '{:.3f}')} → {_num(mr[1], '{:.3f}')})"
        lat, age = r["lateness_p99_us"], r["state_age_p99_us"]
        lat_s = f"{_num(lat[0])} → {_num(lat[1])} (×{_num(r['lateness_ratio'], '{:.2f}')})"
        age_s = f"{_num(age[0])} → {_num(age[1])} (×{_num(r['state_age_ratio'], '{:.2f}')})"
        crash = "; ".join(r["crashes"])[:80] or "0"
        lines.append(f"| {r['scenario']} | {sent_s} | {conn_s} | {r['accepted_ctrl']} / {r['accepted_plant']} "
                     f"| {_kinds(r['rejected_ctrl'])} | {_kinds(r['rejected_plant'])} | {crash} "
                     f"| {r['early_stop'] or 'no'} | {env_s} | {lat_s} | {age_s} "
                     f"| {_num(r['overruns'][0])} → {_num(r['overruns'][1])} | {result_text(r)} |")
    return "\n".join(lines)


def summary(results: list[dict[str, Any]]) -> dict[str, Any]:
    done = [r for r in results if r.get("result") != "skipped"]
    plain = [r for r in done if not r.get("weakness")]
    return {"scenarios": len(results), "skipped": len(results) - len(done),
            "accepted": sum(r["accepted_ctrl"] + r["accepted_plant"] for r in plain),
            "crashes": sum(bool(r["crashes"]) for r in plain), "early_stops": sum(bool(r["early_stop"]) for r in plain),
            "envelope_lost": sum(bool(r["envelope_held"][0] and not r["envelope_held"][1]) for r in plain),
            "failed": [r["scenario"] for r in plain if r["result"] == "FAIL"],
            "timing_worse": [r["scenario"] for r in plain if r["result"] == "timing worse"],
            "intermittent": [r["scenario"] for r in plain if r["result"] == "intermittent"],
            "baselines": sum(r.get("tries", 1) for r in done),
            "baselines_stalled": sum(a.get("baseline_stalled", False) for r in done
                                     for a in r.get("attempts", [r])),
            "weaknesses_shown": [r["scenario"] for r in done if r.get("weakness") and r["result"] == "weakness shown"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    ap.add_argument("--duration", type=float, default=5.0, help="each run's length in seconds (default 5)")
    ap.add_argument("--bus", choices=("zenoh", "can", "all"), default="all")
    ap.add_argument("--only", default="", metavar="NAME", help="scenarios by name or fnmatch pattern, comma-separated")
    ap.add_argument("--list", action="store_true", help="list the scenarios and exit")
    ap.add_argument("--keep", metavar="DIR", help="keep the logs in DIR")
    ap.add_argument("--tries", type=int, default=3, metavar="N",
                    help="run a failing scenario's pair again, N pairs at most (default 3)")
    # the attacker itself (started by the tool)
    ap.add_argument("--attacker", help=argparse.SUPPRESS)
    ap.add_argument("--attack-bus", default="zenoh", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", default="", help=argparse.SUPPRESS)
    ap.add_argument("--mode", default="both", help=argparse.SUPPRESS)
    ap.add_argument("--ca", default="", help=argparse.SUPPRESS)
    ap.add_argument("--cert", default="", help=argparse.SUPPRESS)
    ap.add_argument("--key", default="", help=argparse.SUPPRESS)
    ap.add_argument("--robot", default="arm", help=argparse.SUPPRESS)
    ap.add_argument("--channel", default=CAN_GROUP, help=argparse.SUPPRESS)
    ap.add_argument("--can-port", type=int, default=CAN_PORT, help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, default=2, help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, default=7, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.attacker:
        return attacker_main(a)
    if not (np.isfinite(a.duration) and 0.5 <= a.duration <= 600):
        print("attack.py: error: --duration must be 0.5 .. 600 s", file=sys.stderr)
        return 2
    chosen = select(a.only, a.bus)
    if a.list:
        for s in chosen:
            print(f"{s.name:34s} {s.what}")
        return 0
    if not chosen:
        print(f"attack.py: error: no scenario matches --only {a.only!r} and --bus {a.bus}", file=sys.stderr)
        return 2
    if not 1 <= a.tries <= 20:
        print("attack.py: error: --tries must be 1 .. 20", file=sys.stderr)
        return 2
    results = run_all(chosen, a.duration, keep=a.keep, tries=a.tries)
    if a.json:
        print(json.dumps({"summary": summary(results), "results": results}, indent=1))
    else:
        print(table(results))
        s = summary(results)
        print(f"\n{s['scenarios']} scenarios ({s['skipped']} skipped): accepted {s['accepted']}, "
              f"crashes {s['crashes']}, early stops {s['early_stops']}, envelope lost {s['envelope_lost']}; failed: "
              f"{', '.join(s['failed']) or 'none'}; loop timing worse: {', '.join(s['timing_worse']) or 'none'}; "
              f"failed then passed: {', '.join(s['intermittent']) or 'none'}; baselines (no attacker) that stalled "
              f"or faulted: {s['baselines_stalled']} of {s['baselines']}; documented weaknesses shown: "
              f"{', '.join(s['weaknesses_shown']) or 'none'}")
    return 0 if not summary(results)["failed"] else 1


def run_all(chosen: list[Scenario], duration: float, keep: str | None = None, progress: bool = True,
            tries: int = 3) -> list[dict]:
    """Run the chosen scenarios (a CAN namespace only when needed), in order; see run_tries."""
    from rt_ctrl.config import load_config

    work = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="rtctrl-attack-"))
    work.mkdir(parents=True, exist_ok=True)
    env = Env(work, n=load_config("paper-case1").n, keep=bool(keep))
    results = []
    t0 = time.monotonic()
    try:
        with contextlib.ExitStack() as stack:
            if any(s.bus == "can" for s in chosen):
                try:
                    env.netns = stack.enter_context(private_netns("rtctrl-attack"))
                except RuntimeError as exc:
                    env.netns_error = str(exc)
            for i, scn in enumerate(chosen):
                r = run_tries(scn, env, duration, tries)
                results.append(r)
                if progress:
                    print(f"[{i + 1}/{len(chosen)} {time.monotonic() - t0:.0f} s] {scn.name}: {result_text(r)}",
                          file=sys.stderr, flush=True)
    finally:
        if not keep:
            shutil.rmtree(work, ignore_errors=True)
    return results


if __name__ == "__main__":
    sys.exit(main())
