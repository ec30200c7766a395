"""The transport interface: one port per side of the controller-plant link.

A port moves two messages: the joint state (plant -> controller) and the torque command
(controller -> plant). Receiving never blocks the real-time loop (`poll_*` returns the newest
valid message since the last call, or False); `wait_*` blocks, for lock-step runs. Every
received frame is checked; a bad one is dropped and counted by kind in `counters`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import numpy as np


class BusError(ConnectionError):
    """A bus could not be opened or used; the message says why and what to do (one line)."""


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


PLANT_WATCHDOG = 1  # the plant is holding the safe torque: commands stopped
PLANT_LIMITED = 2  # the actuator limit clipped the last command
PLANT_STOPPING = 4  # the plant is shutting down
CTRL_FAULT = 1  # the controller latched a fault; the command is the safe torque
CTRL_STOPPING = 4  # the controller is shutting down (last command)


class ControllerPort(ABC):
    """The controller's side: receives states, sends commands."""

    counters: Counters

    @abstractmethod
    def poll_state(self, out: StateMsg) -> bool:
        """Newest valid state since the last call into `out`; False if none (never blocks)."""

    @abstractmethod
    def wait_state(self, out: StateMsg, timeout_s: float) -> bool:
        """Block until a new valid state arrives (True) or the timeout passes (False)."""

    @abstractmethod
    def send_cmd(self, cmd: CmdMsg) -> None:
        """Send a command."""

    def close(self) -> None:  # noqa: B027 - optional
        """Release the port."""


class PlantPort(ABC):
    """The plant's side: receives commands, sends states."""

    counters: Counters

    @abstractmethod
    def poll_cmd(self, out: CmdMsg) -> bool:
        """Newest valid command since the last call into `out`; False if none (never blocks)."""

    @abstractmethod
    def wait_cmd(self, out: CmdMsg, timeout_s: float) -> bool:
        """Block until a new valid command arrives (True) or the timeout passes (False)."""

    @abstractmethod
    def send_state(self, state: StateMsg) -> None:
        """Send a state."""

    def close(self) -> None:  # noqa: B027 - optional
        """Release the port."""
