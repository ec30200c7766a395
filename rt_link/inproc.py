"""In-process link: latest-value slots carrying encoded frames through the same codec and checks.

Each direction is one slot holding the newest frame sent (older unread frames are overwritten,
so the receiver counts them as seq gaps). A threading.Condition makes the slots safe for a plant
in another thread and lets wait_* block; lock-step in one thread works too (send, then poll).
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from rt_link.base import CmdMsg, ControllerPort, FramePolicy, PlantPort, Port, StateMsg
from rt_link.codec import CmdCodec, Receiver, StateCodec, link_codecs


class _Slot:
    """The newest frame of one direction, with a write counter."""

    def __init__(self, size: int) -> None:
        self.cond = threading.Condition(threading.Lock())
        self.buf = bytearray(size)
        self.version = 0  # frames written so far

    def put(self, frame: bytes | bytearray) -> None:
        with self.cond:
            self.buf[:] = frame
            self.version += 1
            self.cond.notify_all()


class _End:
    """Receiving end of one slot: copies out the newest frame for its receiver to check."""

    def __init__(self, slot: _Slot, rx: Receiver) -> None:
        self.slot = slot
        self.rx = rx
        self.copy = bytearray(len(slot.buf))
        self.seen = 0
        self.closed = False  # set under the slot's lock: a wait that has not blocked yet does not block

    def _take(self) -> bool:
        """True when a new frame of our length was copied out; a frame of another length (injected) is
        checked and counted in place, from its first bytes only, and never copied."""
        # caller holds slot.cond
        slot = self.slot
        if slot.version == self.seen:
            return False
        self.seen = slot.version
        if len(slot.buf) != len(self.copy):
            self.rx.feed(slot.buf, None)  # type: ignore[arg-type]  # never accepted: the length is not a frame's
            return False
        self.copy[:] = slot.buf
        return True

    def recv_nowait(self) -> bytearray | None:
        with self.slot.cond:
            return self.copy if self._take() else None

    def recv_wait(self, timeout_s: float) -> bytearray | None:
        cond = self.slot.cond
        with cond:
            if not self._take():
                if self.closed:
                    return None
                cond.wait(timeout_s)
                if not self._take():
                    return None
            return self.copy

    def close(self) -> None:
        """End a wait on this end now or later (the flag is set under the lock the wait holds until it blocks)."""
        with self.slot.cond:
            self.closed = True
            self.slot.cond.notify_all()


class _InprocPort(Port):
    """One end of an in-process link: sends into `tx`, receives from `rx`."""

    def __init__(self, n: int, tx: _Slot, rx: _Slot, stale_ns: int | None, policy: FramePolicy | None = None,
                 now: Callable[[], int] | None = None) -> None:
        self.n = n
        if now is not None:
            self.now = now
        self.codec, receiver = link_codecs(self.role, n, policy, stale_ns, self.now)
        self._tx = tx
        self._end = _End(rx, receiver)
        self._rx = receiver
        self.counters = receiver.counters
        self.stamp_on_send = True  # write now() into the message's stamp_ns at send
        # the raw receive, bound straight to the slot's end and the receiver (no extra call per poll)
        self._recv_nowait = self._end.recv_nowait
        self._recv_wait = self._end.recv_wait
        self._take = receiver.feed  # type: ignore[assignment]

    def _send_frame(self, msg: StateMsg | CmdMsg) -> None:
        self._tx.put(self.codec.encode(msg))  # type: ignore[arg-type]

    def _release(self) -> None:
        self._end.close()

    def inject(self, frame: bytes | bytearray) -> None:
        """Put raw bytes on the incoming slot, as if the other end sent them (tests)."""
        self._end.slot.put(frame)


class InprocControllerPort(_InprocPort, ControllerPort):
    """Controller side of an in-process link."""


class InprocPlantPort(_InprocPort, PlantPort):
    """Plant side of an in-process link."""


def inproc_pair(n: int, policy: FramePolicy | None = None, stale_ns: int | None = None,
                now: Callable[[], int] | None = None) -> tuple[InprocControllerPort, InprocPlantPort]:
    """A connected (controller port, plant port) pair for n joints; both ends use `policy` (None: the defaults).

    `now` (CLOCK_MONOTONIC ns by default): both ends' clock, for the stamps they send and the ages they check.
    """
    policy = FramePolicy() if policy is None else policy
    state = _Slot(StateCodec(n).size)
    cmd = _Slot(CmdCodec(n).size)
    return (InprocControllerPort(n, cmd, state, stale_ns, policy, now),
            InprocPlantPort(n, state, cmd, stale_ns, policy, now))
