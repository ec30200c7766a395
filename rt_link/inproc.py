"""In-process link: latest-value slots carrying encoded frames through the same codec and checks.

Each direction is one slot holding the newest frame sent (older unread frames are overwritten,
so the receiver counts them as seq gaps). A threading.Condition makes the slots safe for a plant
in another thread and lets wait_* block; lock-step in one thread works too (send, then poll).
"""

from __future__ import annotations

import threading
import time

from rt_link.base import CmdMsg, ControllerPort, Counters, FramePolicy, PlantPort, StateMsg
from rt_link.codec import CmdCodec, FrameChecker, Receiver, StateCodec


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
    """Receiving end of one slot: copies out the newest frame, then checks it."""

    def __init__(self, slot: _Slot, rx: Receiver) -> None:
        self.slot = slot
        self.rx = rx
        self.copy = bytearray(len(slot.buf))
        self.seen = 0

    def _take(self, out: StateMsg | CmdMsg) -> bool:
        """True when a new frame of our length was copied out; a frame of another length (injected) is
        checked and counted in place, from its first bytes only, and never copied."""
        # caller holds slot.cond
        slot = self.slot
        if slot.version == self.seen:
            return False
        self.seen = slot.version
        if len(slot.buf) != len(self.copy):
            self.rx.feed(slot.buf, out)  # never accepted: the length is not a frame's
            return False
        self.copy[:] = slot.buf
        return True

    def poll(self, out: StateMsg | CmdMsg) -> bool:
        with self.slot.cond:
            fresh = self._take(out)
        return fresh and self.rx.feed(self.copy, out)

    def wait(self, out: StateMsg | CmdMsg, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        cond = self.slot.cond
        while True:
            with cond:
                while not self._take(out):
                    left = deadline - time.monotonic()
                    if left <= 0 or not cond.wait(left):
                        if not self._take(out):
                            return False
                        break
            if self.rx.feed(self.copy, out):
                return True


class InprocControllerPort(ControllerPort):
    """Controller side of an in-process link."""

    def __init__(self, n: int, tx: _Slot, rx: _Slot, stale_ns: int | None, policy: FramePolicy | None = None) -> None:
        self.n = n
        self.codec = CmdCodec(n, policy)
        self._tx = tx
        self._end = _End(rx, Receiver(StateCodec(n, policy), FrameChecker(n, stale_ns, policy=policy)))
        self.counters: Counters = self._end.rx.counters
        self.stamp_on_send = True  # write CLOCK_MONOTONIC into cmd.stamp_ns at send

    def poll_state(self, out: StateMsg) -> bool:
        return self._end.poll(out)

    def wait_state(self, out: StateMsg, timeout_s: float) -> bool:
        return self._end.wait(out, timeout_s)

    def send_cmd(self, cmd: CmdMsg) -> None:
        if self.stamp_on_send:
            cmd.stamp_ns = time.monotonic_ns()
        self._tx.put(self.codec.encode(cmd))

    def wait_matching(self, timeout_s: float = 0.0) -> bool:
        """Always True: the other end exists from the start."""
        return True

    def inject(self, frame: bytes | bytearray) -> None:
        """Put raw bytes on the incoming (state) slot, as if the plant sent them (tests)."""
        self._end.slot.put(frame)


class InprocPlantPort(PlantPort):
    """Plant side of an in-process link."""

    def __init__(self, n: int, tx: _Slot, rx: _Slot, stale_ns: int | None, policy: FramePolicy | None = None) -> None:
        self.n = n
        self.codec = StateCodec(n, policy)
        self._tx = tx
        self._end = _End(rx, Receiver(CmdCodec(n, policy), FrameChecker(n, stale_ns, policy=policy)))
        self.counters: Counters = self._end.rx.counters
        self.stamp_on_send = True  # write CLOCK_MONOTONIC into state.stamp_ns at send

    def poll_cmd(self, out: CmdMsg) -> bool:
        return self._end.poll(out)

    def wait_cmd(self, out: CmdMsg, timeout_s: float) -> bool:
        return self._end.wait(out, timeout_s)

    def send_state(self, state: StateMsg) -> None:
        if self.stamp_on_send:
            state.stamp_ns = time.monotonic_ns()
        self._tx.put(self.codec.encode(state))

    def wait_matching(self, timeout_s: float = 0.0) -> bool:
        """Always True: the other end exists from the start."""
        return True

    def inject(self, frame: bytes | bytearray) -> None:
        """Put raw bytes on the incoming (command) slot, as if the controller sent them (tests)."""
        self._end.slot.put(frame)


def inproc_pair(n: int, policy: FramePolicy | None = None,
                stale_ns: int | None = None) -> tuple[InprocControllerPort, InprocPlantPort]:
    """A connected (controller port, plant port) pair for n joints; both ends use `policy` (None: the defaults)."""
    policy = FramePolicy() if policy is None else policy
    state = _Slot(StateCodec(n).size)
    cmd = _Slot(CmdCodec(n).size)
    return (InprocControllerPort(n, cmd, state, stale_ns, policy),
            InprocPlantPort(n, state, cmd, stale_ns, policy))
