"""The transport interface: one port per side of the controller-plant link.

A port moves two messages: the joint state (plant -> controller) and the torque command
(controller -> plant). Receiving never blocks the real-time loop (`poll_*` returns the newest
valid message since the last call, or False); `wait_*` blocks, for lock-step runs. Every
received frame is checked; a bad one is dropped and counted by kind in `counters`.

`Port` holds what every backend shares (the receive loop, stamping, closing, `with`);
`ControllerPort` and `PlantPort` name its methods for each side; a backend (rt_link.inproc,
zenoh_bus, can_bus) implements only its raw receive and send.
"""

from __future__ import annotations

import errno
import os
import stat
import time
from abc import ABC
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

MAX_WAIT_S = 1e6  # a longer wait is this long (the deadline is an int of ns)


class BusError(ConnectionError):
    """A bus could not be opened or used; the message says why and what to do (one line)."""


def read_regular_file(path: str, limit: int) -> tuple[os.stat_result, bytes]:
    """(its stat, at most `limit` bytes) of a key or certificate file, opened without blocking: a FIFO or a
    device is refused (OSError "not a regular file"), never waited on; OSError if it cannot be read."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise OSError(errno.EINVAL, "not a regular file")
        return st, os.read(fd, limit)
    finally:
        os.close(fd)


# Rejection kinds, in the order they are checked. "auth": a MAC that does not verify (CAN SecOC);
# "implausible": a value outside FramePolicy's physical bounds; "seq_jump": a forward sequence jump
# beyond FramePolicy.max_seq_jump (rejected, never adopted).
REJECT_KINDS = ("short", "corrupt", "version", "joints", "auth", "nonfinite", "implausible", "stale", "repeated",
                "out_of_order", "seq_jump")


@dataclass(frozen=True)
class FramePolicy:
    """What a receiver accepts beyond integrity: the run's identity, a sequence window, physical bounds.

    A frame whose run id is not `run_id` is foreign; |q|, |q̇| or |τ| above the bounds is "implausible";
    a sequence number more than `max_seq_jump` ahead of the last accepted one is "seq_jump".
    """

    run_id: int = 0  # bus.run_id: `rt-ctrl run` draws one per run; separate nodes share the configured one
    max_seq_jump: int = 1000  # bus.max_seq_jump, frames
    max_abs_q: float = 1e3  # safety.max_abs_q, rad
    max_abs_dq: float = 1e4  # safety.max_abs_dq, rad/s
    max_abs_tau: float = 1e6  # safety.max_abs_tau, N·m

    def __post_init__(self) -> None:
        if isinstance(self.run_id, bool) or not isinstance(self.run_id, int) or not 0 <= self.run_id < 2**64:
            raise ValueError(f"run_id must be an integer 0..2**64-1, got {self.run_id!r}")
        if isinstance(self.max_seq_jump, bool) or not isinstance(self.max_seq_jump, int) or self.max_seq_jump < 1:
            raise ValueError(f"max_seq_jump must be an integer >= 1, got {self.max_seq_jump!r}")
        for name in ("max_abs_q", "max_abs_dq", "max_abs_tau"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:  # NaN fails too; inf = no bound
                raise ValueError(f"{name} must be a number > 0, got {v!r}")

    @classmethod
    def from_config(cls, cfg: Any) -> FramePolicy:
        """From an rt_ctrl.config.Config (bus.run_id, bus.max_seq_jump, safety.max_abs_*)."""
        b, s = cfg.section("bus"), cfg.section("safety")
        return cls(run_id=int(b["run_id"]), max_seq_jump=int(b["max_seq_jump"]), max_abs_q=float(s["max_abs_q"]),
                   max_abs_dq=float(s["max_abs_dq"]), max_abs_tau=float(s["max_abs_tau"]))


@dataclass
class Counters:
    """Frame counters of one receiving direction."""

    accepted: int = 0
    seq_gaps: int = 0  # frames missing between accepted ones (seq jumped by more than 1)
    rejected: dict[str, int] = field(default_factory=lambda: {k: 0 for k in REJECT_KINDS})
    foreign: int = 0  # traffic on our keys/IDs that is not an rt-ctrl frame at all
    resyncs: int = 0  # the sequence window re-anchored after a silence (two agreeing fresh frames)

    def total_rejected(self) -> int:
        return sum(self.rejected.values())

    def frames(self) -> int:
        """Every frame counted: accepted + rejected (any kind) + foreign."""
        return self.accepted + self.total_rejected() + self.foreign

    def as_dict(self) -> dict[str, int]:
        return {"accepted": self.accepted, "seq_gaps": self.seq_gaps, "foreign": self.foreign, "resyncs": self.resyncs,
                **self.rejected}


class StateMsg:
    """A joint state: preallocated arrays, filled in place by a port."""

    __slots__ = ("q", "dq", "seq", "stamp_ns", "cmd_seq", "t", "flags")

    def __init__(self, n: int) -> None:
        self.q = np.zeros(n)
        self.dq = np.zeros(n)
        self.seq = -1  # -1: nothing received yet
        self.stamp_ns = 0  # CLOCK_MONOTONIC of the sender at send time
        self.cmd_seq = -1  # the last command the plant applied
        self.t = 0.0  # the plant's simulated time of this state, s
        self.flags = 0  # plant flags (PLANT_* below)


class CmdMsg:
    """A torque command: preallocated, filled in place by a port."""

    __slots__ = ("tau", "seq", "stamp_ns", "state_seq", "t", "flags")

    def __init__(self, n: int) -> None:
        self.tau = np.zeros(n)
        self.seq = -1
        self.stamp_ns = 0
        self.state_seq = -1  # the state this command answers
        self.t = 0.0  # the controller time of the tick, s
        self.flags = 0  # controller flags (CTRL_* below)


_P = TypeVar("_P", bound="Port")

PLANT_WATCHDOG = 1  # the plant is holding the safe torque: commands stopped
PLANT_LIMITED = 2  # the actuator limit clipped the last command
PLANT_STOPPING = 4  # the plant is shutting down
CTRL_FAULT = 1  # the controller latched a fault; the command is the safe torque
CTRL_STOPPING = 4  # the controller is shutting down (last command)


class Port(ABC):
    """What every port shares: the receive loop, stamping, the counters, closing and `with`.

    A backend implements only its raw side: `_recv_nowait()` (a received frame, or None when nothing
    is waiting), `_recv_wait(timeout_s)` (block up to timeout_s for one frame; None if none came),
    `_take(frame, out)` (check, count and, if accepted, load the frame into `out`: True), and
    `_send_frame(msg)` (encode and send), plus `_release()` for what close() frees. Receiving reads at
    most len(`_drain`) frames per poll and loads each accepted one, so the newest wins; `counters`
    counts every frame. `now` (CLOCK_MONOTONIC ns) gives the deadlines of wait and, with
    `stamp_on_send`, the stamp written into each message sent (on a simulated clock, a wait ends
    when that clock passes its deadline: the backend still blocks in real time for each try).
    """

    counters: Counters
    _rx: Any  # the receiving direction (its reset() forgets the peer's sequence)
    role = ""  # "controller" or "plant"
    stamp_on_send = False
    now: Callable[[], int] = time.monotonic_ns
    _drain = range(1)
    _closed = False

    # -- what a backend implements --------------------------------------------------------------

    def _recv_nowait(self) -> Any:
        raise NotImplementedError

    def _recv_wait(self, timeout_s: float) -> Any:
        raise NotImplementedError

    def _take(self, frame: Any, out: Any) -> bool:
        raise NotImplementedError

    def _send_frame(self, msg: Any) -> None:
        raise NotImplementedError

    def _release(self) -> None:  # noqa: B027 - optional: a port may hold nothing
        """Free what the port holds (once, from close())."""

    # -- the shared behaviour -------------------------------------------------------------------

    def _poll(self, out: Any) -> bool:
        """Newest valid message since the last call into `out`; False if none (never blocks)."""
        if self._closed:
            return False
        got = False
        recv, take = self._recv_nowait, self._take
        for _ in self._drain:  # bounded: a flood or a failing interface cannot hold the loop
            frame = recv()
            if frame is None:
                break
            if take(frame, out):
                got = True
        return got

    def _wait(self, out: Any, timeout_s: float) -> bool:
        """Block until a new valid message arrives (True) or timeout_s passes (False); False once closed."""
        if self._poll(out):
            return True
        if not timeout_s > 0:  # NaN too
            return False
        now = self.now
        deadline = now() + int(min(timeout_s, MAX_WAIT_S) * 1e9)
        recv, take = self._recv_wait, self._take
        while not self._closed:
            left = deadline - now()
            if left <= 0:
                return False
            frame = recv(left * 1e-9)
            if frame is not None and take(frame, out):
                self._poll(out)  # anything newer already queued
                return True
        return False

    def _send(self, msg: Any) -> None:
        """Send a message (with stamp_on_send, its stamp_ns is set to now() first)."""
        if self.stamp_on_send:
            msg.stamp_ns = self.now()
        self._send_frame(msg)

    def wait_matching(self, timeout_s: float = 0.0) -> bool:
        """True once the other side can receive what this port sends (here at once; Zenoh waits for it)."""
        return True

    def reset(self) -> None:
        """Forget the peer's sequence and clock pairing (it restarted); counters are kept."""
        self._rx.reset()

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Release the port (a second call does nothing); a wait in another thread ends, polls return False."""
        if not self._closed:
            self._closed = True
            self._release()

    def __enter__(self: _P) -> _P:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ControllerPort(Port):
    """The controller's side: receives states, sends commands."""

    role = "controller"
    poll_state = Port._poll  # (out: StateMsg) -> bool
    wait_state = Port._wait  # (out: StateMsg, timeout_s) -> bool
    send_cmd = Port._send  # (cmd: CmdMsg) -> None


class PlantPort(Port):
    """The plant's side: receives commands, sends states."""

    role = "plant"
    poll_cmd = Port._poll  # (out: CmdMsg) -> bool
    wait_cmd = Port._wait  # (out: CmdMsg, timeout_s) -> bool
    send_state = Port._send  # (state: StateMsg) -> None
