"""Binary frames of the controller-plant link, and their checks (docs/wire-format.md).

A frame is a fixed little-endian layout: a 48-byte header, the float64 payload, a CRC32.
Encoders write into one preallocated buffer; decoders copy the received bytes into their own
preallocated buffer and check them there, so the hot path allocates (almost) nothing.

Checking runs in two stages. `FrameCodec.check` looks at the bytes alone (length, magic, CRC,
version, run id, joint count, finiteness, physical bounds); `FrameChecker.check` applies the
sequence and age rules. Only a frame that passes both is loaded into the caller's message
(`Receiver.feed` does all three). Neither the encoders nor the decoders raise on any input:
an encoder clamps what the wire cannot carry, a decoder returns why it refused.
"""

from __future__ import annotations

import numbers
import operator
import struct
import sys
import time
import zlib
from collections.abc import Callable
from math import isfinite
from typing import Any

import numpy as np

from rt_link.base import CmdMsg, Counters, FramePolicy, StateMsg

VERSION = 2
KIND_STATE = 1
KIND_CMD = 2
MAGIC_STATE = b"RTCS"
MAGIC_CMD = b"RTCC"
MAX_JOINTS = 255

# magic, version, kind, n_joints, flags, run_id, seq, stamp_ns, ref_seq, t
HEADER = struct.Struct("<4sBBBBQQQQd")
HEADER_SIZE = HEADER.size  # 48
# The same 48 bytes as six words: the first holds magic, version, kind, n_joints and (top byte) flags.
HEADER_WORDS = struct.Struct("<QQQQQd")
_W0_FIXED = (1 << 56) - 1  # the first word without its flags byte
CRC = struct.Struct("<I")
CRC_SIZE = CRC.size  # 4
# zlib.crc32 over a frame including its own little-endian CRC always gives this constant.
CRC_RESIDUE = 0x2144DF1C
FOREIGN = "foreign"  # not one of REJECT_KINDS: counted in Counters.foreign

U64_MAX = 2**64 - 1
FLAGS_MASK = 0x7F  # bits 0-6 of the flags byte: the sender's flags (PLANT_* / CTRL_*)
FLAG_NO_REF = 0x80  # bit 7: the frame answers nothing (the message's ref -1); the ref_seq field is 0
# The first frame after start or reset() may carry any seq below this (a sender that started
# earlier is fine); no sender counting from 0 gets there, and every accepted seq stays an int64.
FIRST_SEQ_LIMIT = 2**63
# After this long without an accepted frame (or stale_ns, when longer) the checker may re-anchor its
# sequence window (and its clock pairing) on two frames that agree (FrameChecker).
RESYNC_NS = 1_000_000_000
# One accepted frame moves the age baseline down by at most stale_ns // BASE_STEP_DIV.
BASE_STEP_DIV = 8
_DBL_MAX = sys.float_info.max
_NO_GROUP = object()  # a command frame has no second value group
_NDBL_MAX = -_DBL_MAX


def frame_size(kind: int, n: int) -> int:
    """Bytes of a frame of `kind` (KIND_STATE or KIND_CMD) with n joints."""
    per_joint = 2 if kind == KIND_STATE else 1
    return HEADER_SIZE + 8 * per_joint * n + CRC_SIZE


def _clamp_int(v: Any, lo: int, hi: int) -> int:
    """v as an int in lo..hi: clamped; a real number is truncated (±inf to the ends); anything else (NaN,
    a string, None) is lo."""
    try:
        i = operator.index(v)
    except Exception:  # noqa: BLE001 - not an integer: a real number, or nothing
        if not isinstance(v, numbers.Real):
            return lo
        try:
            f = float(v)
        except Exception:  # noqa: BLE001
            return lo
        if f != f:
            return lo
        if not isfinite(f):
            return hi if f > 0 else lo
        i = int(f)
    return lo if i < lo else hi if i > hi else i


def _flag_bits(v: Any) -> int:
    """The bits of `flags` the wire carries: the low 7 of the integer (a real truncated first; else 0)."""
    try:
        return operator.index(v) & FLAGS_MASK
    except Exception:  # noqa: BLE001 - not an integer
        if isinstance(v, numbers.Real) and isfinite(v):
            return int(v) & FLAGS_MASK
        return 0


def _as_float(v: Any) -> float:
    """v as a float: a real too large for a double becomes ±inf, anything else NaN (receivers reject both)."""
    if not isinstance(v, numbers.Real):
        return float("nan")
    try:
        return float(v)
    except OverflowError:
        return float("inf") if v > 0 else float("-inf")
    except Exception:  # noqa: BLE001
        return float("nan")


def _bounds(x: float) -> tuple[float, float]:
    """A policy bound as (-b, b) for the checks, b at most DBL_MAX so that ±inf and NaN always fail."""
    b = min(float(x), _DBL_MAX)
    return -b, b


class FrameCodec:
    """Encoder and checker of one frame kind with n joints (use StateCodec/CmdCodec)."""

    kind: int = 0
    magic: bytes = b""
    per_joint: int = 0
    bounds: tuple[str, ...] = ()  # the FramePolicy bound of each value group (q, dq or tau)

    def __init__(self, n: int, policy: FramePolicy | None = None) -> None:
        if not 1 <= n <= MAX_JOINTS:
            raise ValueError(f"joint count must be 1..{MAX_JOINTS}, got {n}")
        self.policy = policy = FramePolicy() if policy is None else policy
        self.run_id = policy.run_id
        self.n = n
        self.size = frame_size(self.kind, n)
        self._m = self.per_joint * n  # float64 payload values
        self._body = self.size - CRC_SIZE
        # transmit side
        self.tx = bytearray(self.size)
        self._tx_body = memoryview(self.tx)[: self._body]
        self._tx_pay = np.frombuffer(self.tx, dtype="<f8", count=self._m, offset=HEADER_SIZE)
        self.tx_fixed = 0  # encodes that had to clamp or replace a field the wire cannot carry as given
        # receive side
        self.rx = bytearray(self.size)
        self._rx_pay = np.frombuffer(self.rx, dtype="<f8", count=self._m, offset=HEADER_SIZE)
        self._rx_vals = struct.Struct(f"<{self._m}d")  # the whole payload (classifying a refusal)
        self._rx_group = struct.Struct(f"<{n}d")  # one n-value group: q, dq or tau
        self._off_b = HEADER_SIZE + 8 * n  # dq (state frames only)
        self._tx_a, self._tx_b = self._tx_pay[:n], self._tx_pay[n:]  # q, dq (state) or tau, empty (cmd)
        self._rx_a, self._rx_b = self._rx_pay[:n], self._rx_pay[n:]
        # (lo, hi) of the first value group (q or tau) and the second (dq; None for a command)
        lims = [_bounds(getattr(policy, b)) for b in self.bounds]
        self._lim_a: tuple[float, float] = lims[0] if lims else (_NDBL_MAX, _DBL_MAX)
        self._lim_b: tuple[float, float] | None = lims[1] if len(lims) > 1 else None
        # fields of the last frame that passed check()
        self.seq = -1
        self.stamp_ns = 0
        self.ref_seq = -1
        self.t = 0.0
        self.flags = 0
        self.n_rx = 0  # joint count byte of the last frame refused after its header was read (diagnostics)
        # what the first word of a sound frame holds, flags aside (one comparison for four fields)
        self._w0 = int.from_bytes(self.magic + bytes([VERSION, self.kind, n]), "little")

    # -- encode -------------------------------------------------------------------------------

    def _pack(self, flags: Any, seq: Any, stamp_ns: Any, ref_seq: Any, t: Any, a: Any, b: Any = _NO_GROUP) -> bytearray:
        """The frame of one message into the preallocated buffer (a = q or tau, b = dq); never raises."""
        try:
            self._tx_a[...] = a
            if b is not _NO_GROUP:
                self._tx_b[...] = b
        except Exception:  # noqa: BLE001 - not n float64 values: refuse the payload
            self._poison()
        try:
            if ref_seq >= 0:
                f, ref = flags & FLAGS_MASK, ref_seq
            else:
                f, ref = (flags & FLAGS_MASK) | FLAG_NO_REF, 0
            HEADER_WORDS.pack_into(self.tx, 0, self._w0 | f << 56, self.run_id, seq, stamp_ns, ref, t)
        except Exception:  # noqa: BLE001 - a field the wire cannot carry as given: clamp it
            self._pack_clamped(flags, seq, stamp_ns, ref_seq, t)
        CRC.pack_into(self.tx, self._body, zlib.crc32(self._tx_body))
        return self.tx

    def _pack_clamped(self, flags: Any, seq: Any, stamp_ns: Any, ref_seq: Any, t: Any) -> None:
        """The slow path of _pack: every field brought into its wire range (docs/wire-format.md)."""
        self.tx_fixed += 1
        ref = _clamp_int(ref_seq, -1, U64_MAX)
        f = _flag_bits(flags)
        if ref < 0:
            f, ref = f | FLAG_NO_REF, 0
        HEADER.pack_into(self.tx, 0, self.magic, VERSION, self.kind, self.n, f, self.run_id,
                         _clamp_int(seq, 0, U64_MAX), _clamp_int(stamp_ns, 0, U64_MAX), ref, _as_float(t))

    def _poison(self) -> None:
        """A payload that cannot be written as float64[n] is sent as NaN: every receiver rejects it."""
        self.tx_fixed += 1
        self._tx_pay.fill(np.nan)

    # -- decode -------------------------------------------------------------------------------

    def check(self, buf: bytes | bytearray | memoryview) -> str | None:
        """Check a received frame; None if sound (fields kept in self, payload in self.rx), else why not.

        Returns one of REJECT_KINDS "short", "corrupt", "version", "joints", "nonfinite",
        "implausible", or FOREIGN for bytes that are not an rt-ctrl frame of this kind and this
        run at all. Never raises.
        """
        try:
            size = len(buf)
            if size != self.size:  # before any copy: a 16 MB payload costs no more than a short one
                return self._misfit(buf, size)
            rx = self.rx
            rx[:] = buf
        except Exception:  # noqa: BLE001 - not a bytes-like object
            return FOREIGN
        if zlib.crc32(rx) != CRC_RESIDUE:
            return "corrupt"
        w0, run_id, seq, stamp_ns, ref_seq, t = HEADER_WORDS.unpack_from(rx)
        if w0 & _W0_FIXED != self._w0 or run_id != self.run_id:
            return self._header_refusal()
        flags = w0 >> 56
        # One comparison per value is both checks: NaN and ±inf fail it as well (the bounds are finite).
        if not _NDBL_MAX <= t <= _DBL_MAX:
            return "nonfinite"
        lo, hi = self._lim_a
        for v in self._rx_group.unpack_from(rx, HEADER_SIZE):
            if not lo <= v <= hi:
                return self._refusal()
        if self._lim_b is not None:
            lo, hi = self._lim_b
            for v in self._rx_group.unpack_from(rx, self._off_b):
                if not lo <= v <= hi:
                    return self._refusal()
        self.seq = seq
        self.stamp_ns = stamp_ns
        self.ref_seq = -1 if flags & FLAG_NO_REF else ref_seq
        self.t = t
        self.flags = flags & FLAGS_MASK
        return None

    def _header_refusal(self) -> str:
        """Why a CRC-sound header is not ours, in the documented order."""
        magic, version, kind, n, _, run_id = HEADER.unpack_from(self.rx)[:6]
        self.n_rx = n
        if magic != self.magic or kind != self.kind:
            return "corrupt"
        if version != VERSION:
            return "version"
        if run_id != self.run_id:
            return FOREIGN
        return "joints"

    def _refusal(self) -> str:
        """A payload value failed its bound: "nonfinite" if any value is NaN or ±inf, else "implausible"."""
        for v in self._rx_vals.unpack_from(self.rx, HEADER_SIZE):
            if not isfinite(v):
                return "nonfinite"
        return "implausible"

    def load(self, out: Any) -> None:
        """Copy the last checked frame into `out` (StateCodec: a StateMsg, CmdCodec: a CmdMsg)."""
        raise NotImplementedError

    def decode_into(self, buf: bytes | bytearray | memoryview, out: Any) -> str | None:
        """Check `buf` and, if sound, load it into `out`; returns None or the rejection kind."""
        why = self.check(buf)
        if why is None:
            self.load(out)
        return why

    def _misfit(self, buf: bytes | bytearray | memoryview, size: int) -> str:
        """Classify a frame whose length is not ours (only its first bytes are read, nothing is copied)."""
        if size < 4 or bytes(buf[:4]) != self.magic:
            return FOREIGN
        if size < 8:
            return "short"
        self.n_rx = n = buf[6]
        if buf[4] != VERSION:
            return "version"
        if n != self.n and buf[5] == self.kind and size == frame_size(self.kind, n) and zlib.crc32(buf) == CRC_RESIDUE:
            return FOREIGN if int.from_bytes(buf[8:16], "little") != self.run_id else "joints"
        return "short"


class StateCodec(FrameCodec):
    """State frames (plant -> controller): payload q[n], dq[n]; ref_seq = the last applied cmd seq."""

    kind, magic, per_joint = KIND_STATE, MAGIC_STATE, 2
    bounds = ("max_abs_q", "max_abs_dq")

    def encode(self, msg: StateMsg) -> bytearray:
        """Encode into the preallocated buffer and return it (valid until the next encode). Never raises."""
        return self._pack(msg.flags, msg.seq, msg.stamp_ns, msg.cmd_seq, msg.t, msg.q, msg.dq)

    def load(self, out: StateMsg) -> None:
        out.q[...] = self._rx_a
        out.dq[...] = self._rx_b
        out.seq, out.stamp_ns = self.seq, self.stamp_ns  # (groups of 2 and 3: no tuple is built)
        out.cmd_seq, out.t, out.flags = self.ref_seq, self.t, self.flags


class CmdCodec(FrameCodec):
    """Command frames (controller -> plant): payload tau[n]; ref_seq = the state seq answered."""

    kind, magic, per_joint = KIND_CMD, MAGIC_CMD, 1
    bounds = ("max_abs_tau",)

    def encode(self, msg: CmdMsg) -> bytearray:
        """Encode into the preallocated buffer and return it (valid until the next encode). Never raises."""
        return self._pack(msg.flags, msg.seq, msg.stamp_ns, msg.state_seq, msg.t, msg.tau)

    def load(self, out: CmdMsg) -> None:
        out.tau[...] = self._rx_a
        out.seq, out.stamp_ns, out.state_seq = self.seq, self.stamp_ns, self.ref_seq
        out.t, out.flags = self.t, self.flags


class FrameChecker:
    """Sequence and age rules for one receiving direction; counts everything in `counters`.

    Sequence: accepts only seq > the last accepted seq (== is "repeated", < is "out_of_order") and
    at most `policy.max_seq_jump` ahead of it (further is "seq_jump": rejected, not adopted, so one
    forged or corrupt-but-valid huge seq cannot lock the real sender out). The first frame (after
    start or reset()) sets the baseline with any seq below FIRST_SEQ_LIMIT (2**63). A jump of k > 1
    adds k - 1 to seq_gaps. After `resync_ns` without an accepted frame (the receiver stalled, the
    sender restarted or was cut off) the window may re-anchor, as CAN's SeqWindow does: on two
    frames in a row that agree (0 < seq2 - seq1 <= max_seq_jump, within resync_ns of each other)
    and are fresh; the second is accepted and counted in `resyncs`.

    Age (`stale_ns` set): the sender's and the receiver's CLOCK_MONOTONIC differ by any offset across
    hosts, so the age is relative: `base` is the lowest (now - stamp) of the accepted frames (the
    best transit plus the clock offset) and a frame is "stale" when its (now - stamp) is more than
    stale_ns above base (late) or below it (ahead of the clock pairing). One accepted frame moves
    base down by at most stale_ns // 8, so no single frame can make the real sender's frames
    stale. Frames ahead of base can re-anchor it like the sequence, after the silence, on two
    that agree within stale_ns; late frames never do (a backlog is never adopted). The first frame
    sets base. docs/wire-format.md has the rules and what they do not catch.

    `now` (CLOCK_MONOTONIC ns by default) gives the receiver's time when check() is not given one.
    """

    def __init__(self, n: int, stale_ns: int | None = None, counters: Counters | None = None,
                 policy: FramePolicy | None = None, resync_ns: int | None = None,
                 now: Callable[[], int] | None = None) -> None:
        self.n = n
        self.policy = FramePolicy() if policy is None else policy
        self.max_jump = self.policy.max_seq_jump
        self.stale_ns = None if stale_ns is None else int(stale_ns)
        if resync_ns is None:
            resync_ns = max(RESYNC_NS, self.stale_ns or 0)
        self.resync_ns = int(resync_ns)
        self._step = 0 if self.stale_ns is None else self.stale_ns // BASE_STEP_DIV
        self.now: Callable[[], int] = time.monotonic_ns if now is None else now
        self.counters = Counters() if counters is None else counters
        self._rejected = self.counters.rejected
        self.resyncs = 0  # re-anchorings after a silence (also in counters.resyncs)
        self.last_seq = -1
        self.last_ns = 0  # the receiver's now at the last accepted frame
        self.base_ns: int | None = None  # lowest (now - stamp) of the accepted frames (with stale_ns set)
        self._cand_seq = -1  # re-anchoring candidate: seq, (now - stamp), now, and whether it was ahead
        self._cand_d = 0
        self._cand_ns = 0
        self._cand_ahead = False

    def check(self, seq: int, stamp_ns: int, now_ns: int | None = None) -> str | None:
        """Apply the rules to a structurally sound frame; None = accepted (and counted)."""
        if now_ns is None:
            now_ns = self.now()
        d = now_ns - stamp_ns
        stale = self.stale_ns
        base = self.base_ns
        ahead = False
        if stale is not None and base is not None:
            age = d - base
            if age > stale:  # late: never adopted, never a candidate
                self._rejected["stale"] += 1
                return "stale"
            ahead = age < -stale
        last = self.last_seq
        if ahead:
            why = "stale"
        elif last < seq <= last + self.max_jump or (last < 0 and seq < FIRST_SEQ_LIMIT):
            if last >= 0 and seq > last + 1:
                self.counters.seq_gaps += seq - last - 1
            self.last_seq = seq
            self.last_ns = now_ns
            self._cand_seq = -1
            if stale is not None:
                if base is None:
                    self.base_ns = d
                elif d < base:
                    self.base_ns = d if d >= base - self._step else base - self._step
            self.counters.accepted += 1
            return None
        elif seq == last:
            self._rejected["repeated"] += 1
            return "repeated"
        else:
            why = "out_of_order" if seq < last else "seq_jump"
        if last >= 0 and now_ns - self.last_ns > self.resync_ns and seq < FIRST_SEQ_LIMIT:
            if self._agrees(seq, d, now_ns):
                self._reanchor(seq, d, now_ns, ahead)
                return None
            self._cand_seq, self._cand_d, self._cand_ns, self._cand_ahead = seq, d, now_ns, ahead
        self._rejected[why] += 1
        return why

    def _agrees(self, seq: int, d: int, now_ns: int) -> bool:
        """Does this frame confirm the candidate (seq 1..max_jump ahead, within resync_ns, same clock pairing)?"""
        c = self._cand_seq
        if c < 0 or now_ns - self._cand_ns > self.resync_ns or not 0 < seq - c <= self.max_jump:
            return False
        return self.stale_ns is None or abs(d - self._cand_d) <= self.stale_ns

    def _reanchor(self, seq: int, d: int, now_ns: int, ahead: bool) -> None:
        """Adopt seq after a silence (and, when either frame was ahead of base, their clock pairing)."""
        if self.stale_ns is not None and self.base_ns is not None:
            lo = min(d, self._cand_d)
            base = self.base_ns
            if ahead or self._cand_ahead:
                self.base_ns = lo
            elif lo < base:
                self.base_ns = lo if lo >= base - self._step else base - self._step
        self.last_seq = seq
        self.last_ns = now_ns
        self._cand_seq = -1
        self.resyncs += 1
        self.counters.resyncs += 1
        self.counters.accepted += 1

    def reject(self, why: str) -> None:
        """Count a frame rejected before the sequence rules (a REJECT_KINDS entry or FOREIGN)."""
        if why == FOREIGN:
            self.counters.foreign += 1
        else:
            self._rejected[why] += 1

    def reset(self) -> None:
        """Forget the last accepted seq and the clock pairing (the sender restarted); counters are kept."""
        self.last_seq = -1
        self.base_ns = None
        self._cand_seq = -1


class Receiver:
    """One receiving direction: codec check, then the checker, then load into the message."""

    def __init__(self, codec: StateCodec | CmdCodec, checker: FrameChecker) -> None:
        self.codec = codec
        self.checker = checker
        self.counters = checker.counters

    def feed(self, buf: bytes | bytearray | memoryview, out: StateMsg | CmdMsg) -> bool:
        """Check one received frame; load it into `out` and return True if accepted (counted either way)."""
        codec = self.codec
        why = codec.check(buf)
        if why is None:
            why = self.checker.check(codec.seq, codec.stamp_ns)
            if why is None:
                codec.load(out)  # type: ignore[arg-type]
                return True
            return False
        self.checker.reject(why)
        return False

    def reset(self) -> None:
        """Forget the peer's sequence and clock pairing (FrameChecker.reset)."""
        self.checker.reset()


def link_codecs(role: str, n: int, policy: FramePolicy | None = None, stale_ns: int | None = None,
                now: Callable[[], int] | None = None) -> tuple[StateCodec | CmdCodec, Receiver]:
    """One side's (encoder, receiver): the controller sends commands and receives states, the plant the reverse."""
    tx, rx = (CmdCodec, StateCodec) if role == "controller" else (StateCodec, CmdCodec)
    return tx(n, policy), Receiver(rx(n, policy), FrameChecker(n, stale_ns, policy=policy, now=now))
