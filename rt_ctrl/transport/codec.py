"""Binary frames of the controller-plant link, and their checks (docs/wire-format.md).

A frame is a fixed little-endian layout: a 40-byte header, the float64 payload, a CRC32.
Encoders write into one preallocated buffer; decoders copy the received bytes into their own
preallocated buffer and check them there, so the hot path allocates (almost) nothing.

Checking runs in two stages. `FrameCodec.check` looks at the bytes alone (length, magic, CRC,
version, kind, joint count, finiteness); `FrameChecker.check` applies the sequence and age rules.
Only a frame that passes both is loaded into the caller's message (`Receiver.feed` does all three).
"""

from __future__ import annotations

import struct
import time
import zlib
from math import isfinite

import numpy as np

from rt_ctrl.transport.base import CmdMsg, Counters, StateMsg

VERSION = 1
KIND_STATE = 1
KIND_CMD = 2
MAGIC_STATE = b"RTCS"
MAGIC_CMD = b"RTCC"
MAX_JOINTS = 255

# magic, version, kind, n_joints, flags, seq, stamp_ns, ref_seq, t
HEADER = struct.Struct("<4sBBBBQQqd")
HEADER_SIZE = HEADER.size  # 40
CRC = struct.Struct("<I")
CRC_SIZE = CRC.size  # 4
# zlib.crc32 over a frame including its own little-endian CRC always gives this constant.
CRC_RESIDUE = 0x2144DF1C
FOREIGN = "foreign"  # not one of REJECT_KINDS: counted in Counters.foreign


def frame_size(kind: int, n: int) -> int:
    """Bytes of a frame of `kind` (KIND_STATE or KIND_CMD) with n joints."""
    per_joint = 2 if kind == KIND_STATE else 1
    return HEADER_SIZE + 8 * per_joint * n + CRC_SIZE


class FrameCodec:
    """Encoder and structural checker of one frame kind with n joints (use StateCodec/CmdCodec)."""

    kind: int = 0
    magic: bytes = b""
    per_joint: int = 0

    def __init__(self, n: int) -> None:
        if not 1 <= n <= MAX_JOINTS:
            raise ValueError(f"joint count must be 1..{MAX_JOINTS}, got {n}")
        self.n = n
        self.size = frame_size(self.kind, n)
        self._m = self.per_joint * n  # float64 payload values
        self._body = self.size - CRC_SIZE
        # transmit side
        self.tx = bytearray(self.size)
        self._tx_body = memoryview(self.tx)[: self._body]
        self._tx_pay = np.frombuffer(self.tx, dtype="<f8", count=self._m, offset=HEADER_SIZE)
        # receive side
        self.rx = bytearray(self.size)
        self._rx_pay = np.frombuffer(self.rx, dtype="<f8", count=self._m, offset=HEADER_SIZE)
        self._rx_vals = struct.Struct(f"<{self._m}d")  # for the finite check (no FP warnings)
        self._tx_a, self._tx_b = self._tx_pay[:n], self._tx_pay[n:]  # q, dq (state) or tau, empty (cmd)
        self._rx_a, self._rx_b = self._rx_pay[:n], self._rx_pay[n:]
        # fields of the last frame that passed check()
        self.seq = -1
        self.stamp_ns = 0
        self.ref_seq = -1
        self.t = 0.0
        self.flags = 0
        self.n_rx = 0  # joint count in the last frame looked at (for "joints" diagnostics)

    # -- encode -------------------------------------------------------------------------------

    def _pack(self, flags: int, seq: int, stamp_ns: int, ref_seq: int, t: float) -> bytearray:
        try:
            HEADER.pack_into(self.tx, 0, self.magic, VERSION, self.kind, self.n, flags, seq, stamp_ns, ref_seq, t)
        except struct.error:
            raise ValueError(f"cannot encode: seq {seq} and stamp_ns {stamp_ns} must be 0..2**64-1, ref_seq "
                             f"{ref_seq} >= -1, flags {flags} 0..255") from None
        CRC.pack_into(self.tx, self._body, zlib.crc32(self._tx_body))
        return self.tx

    # -- decode -------------------------------------------------------------------------------

    def check(self, buf: bytes | bytearray) -> str | None:
        """Check a received frame; None if sound (fields kept in self, payload in self.rx), else why not.

        Returns one of REJECT_KINDS "short", "corrupt", "version", "joints", "nonfinite", or
        FOREIGN for bytes that are not an rt-ctrl frame of this kind at all.
        """
        size = len(buf)
        if size != self.size:
            return self._misfit(buf, size)
        self.rx[:] = buf
        if zlib.crc32(self.rx) != CRC_RESIDUE:
            return "corrupt"
        magic, version, kind, n, flags, seq, stamp_ns, ref_seq, t = HEADER.unpack_from(self.rx)
        self.n_rx = n
        if magic != self.magic or kind != self.kind:
            return "corrupt"
        if version != VERSION:
            return "version"
        if n != self.n:
            return "joints"
        if not isfinite(t):
            return "nonfinite"
        for v in self._rx_vals.unpack_from(self.rx, HEADER_SIZE):
            if not isfinite(v):
                return "nonfinite"
        self.seq = seq
        self.stamp_ns = stamp_ns
        self.ref_seq = ref_seq
        self.t = t
        self.flags = flags
        return None

    def _misfit(self, buf: bytes | bytearray, size: int) -> str:
        """Classify a frame whose length is not ours."""
        if buf[:4] != self.magic:
            return FOREIGN
        if size < 8:
            return "short"
        self.n_rx = n = buf[6]
        if buf[4] != VERSION:
            return "version"
        if (n != self.n and buf[5] == self.kind and size == frame_size(self.kind, n)
                and zlib.crc32(buf) == CRC_RESIDUE):
            return "joints"
        return "short"


class StateCodec(FrameCodec):
    """State frames (plant -> controller): payload q[n], dq[n]; ref_seq = the last applied cmd seq."""

    kind = KIND_STATE
    magic = MAGIC_STATE
    per_joint = 2

    def encode(self, msg: StateMsg) -> bytearray:
        """Encode into the preallocated buffer and return it (valid until the next encode)."""
        self._tx_a[...] = msg.q
        self._tx_b[...] = msg.dq
        return self._pack(msg.flags, msg.seq, msg.stamp_ns, msg.cmd_seq, msg.t)

    def load(self, out: StateMsg) -> None:
        """Copy the last checked frame into `out`."""
        out.q[...] = self._rx_a
        out.dq[...] = self._rx_b
        out.seq = self.seq
        out.stamp_ns = self.stamp_ns
        out.cmd_seq = self.ref_seq
        out.t = self.t
        out.flags = self.flags

    def decode_into(self, buf: bytes | bytearray, out: StateMsg) -> str | None:
        """Check `buf` and, if sound, load it into `out`; returns None or the rejection kind."""
        why = self.check(buf)
        if why is None:
            self.load(out)
        return why


class CmdCodec(FrameCodec):
    """Command frames (controller -> plant): payload tau[n]; ref_seq = the state seq answered."""

    kind = KIND_CMD
    magic = MAGIC_CMD
    per_joint = 1

    def encode(self, msg: CmdMsg) -> bytearray:
        """Encode into the preallocated buffer and return it (valid until the next encode)."""
        self._tx_a[...] = msg.tau
        return self._pack(msg.flags, msg.seq, msg.stamp_ns, msg.state_seq, msg.t)

    def load(self, out: CmdMsg) -> None:
        """Copy the last checked frame into `out`."""
        out.tau[...] = self._rx_a
        out.seq = self.seq
        out.stamp_ns = self.stamp_ns
        out.state_seq = self.ref_seq
        out.t = self.t
        out.flags = self.flags

    def decode_into(self, buf: bytes | bytearray, out: CmdMsg) -> str | None:
        """Check `buf` and, if sound, load it into `out`; returns None or the rejection kind."""
        why = self.check(buf)
        if why is None:
            self.load(out)
        return why


class FrameChecker:
    """Sequence and age rules for one receiving direction; counts everything in `counters`.

    Accepts only seq > the last accepted seq (== is "repeated", < is "out_of_order"); with
    `stale_ns` set, a frame whose stamp is more than stale_ns behind now (CLOCK_MONOTONIC, so
    only meaningful on one host) is "stale". A jump of k > 1 adds k - 1 to seq_gaps.
    """

    def __init__(self, n: int, stale_ns: int | None = None, counters: Counters | None = None) -> None:
        self.n = n
        self.stale_ns = None if stale_ns is None else int(stale_ns)
        self.counters = Counters() if counters is None else counters
        self._rejected = self.counters.rejected
        self.last_seq = -1

    def check(self, seq: int, stamp_ns: int, now_ns: int | None = None) -> str | None:
        """Apply the rules to a structurally sound frame; None = accepted (and counted)."""
        if self.stale_ns is not None:
            if now_ns is None:
                now_ns = time.monotonic_ns()
            if now_ns - stamp_ns > self.stale_ns:
                self._rejected["stale"] += 1
                return "stale"
        last = self.last_seq
        if seq <= last:
            why = "repeated" if seq == last else "out_of_order"
            self._rejected[why] += 1
            return why
        if last >= 0 and seq > last + 1:
            self.counters.seq_gaps += seq - last - 1
        self.last_seq = seq
        self.counters.accepted += 1
        return None

    def reject(self, why: str) -> None:
        """Count a frame rejected before the sequence rules (a REJECT_KINDS entry or FOREIGN)."""
        if why == FOREIGN:
            self.counters.foreign += 1
        else:
            self._rejected[why] += 1

    def reset(self) -> None:
        """Forget the last accepted seq (the sender restarted); counters are kept."""
        self.last_seq = -1


class Receiver:
    """One receiving direction: codec check, then the checker, then load into the message."""

    def __init__(self, codec: StateCodec | CmdCodec, checker: FrameChecker) -> None:
        self.codec = codec
        self.checker = checker
        self.counters = checker.counters

    def feed(self, buf: bytes | bytearray, out: StateMsg | CmdMsg) -> bool:
        """Check one received frame; load it into `out` and return True if accepted."""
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



