"""The one Sink protocol, the registry of sinks, and FanSink (several sinks as one).

Every telemetry consumer (MCAP file, Rerun, the Zenoh publisher) is a Sink: it takes row
batches (`telemetry.schema.row_dtype`) and typed event records (`telemetry.events`). Sinks are
built by name from a `SinkSpec` through `make(spec)`; a spec is plain data (JSON-able), so the
recorder process builds the very same sinks from the spec it reads on stdin.
"""

from __future__ import annotations

import errno
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from telemetry.events import Event

Log = Callable[[str], None]

# errno -> name of the "disk full" family: a sink that hits one stops, and the run says so
DISK_FULL_ERRNOS = {errno.ENOSPC: "ENOSPC", errno.EFBIG: "EFBIG", errno.EDQUOT: "EDQUOT"}


def disk_full_fault(sink: Any, exc: BaseException, after: str = "") -> str | None:
    """The one-line fault of a sink whose disk is full (exc's errno in DISK_FULL_ERRNOS), else None.

    'disk full: writing <path>: <strerror> (<ENOSPC>)<after>; the log ends there'.
    """
    code = DISK_FULL_ERRNOS.get(getattr(exc, "errno", None) or 0)
    if code is None:
        return None
    where = getattr(sink, "path", None) or type(sink).__name__
    why = getattr(exc, "strerror", None) or exc
    return f"disk full: writing {where}: {why} ({code}){after}; the log ends there"


@runtime_checkable
class Sink(Protocol):
    """Where telemetry goes. Optional methods: set_wall_start_ns(ns), add_metadata(name, data), finish()."""

    def write_rows(self, rows: np.ndarray) -> None:
        """Take a batch of rows (row_dtype(n)), in tick order."""

    def write_event(self, ev: Event) -> None:
        """Take one event record."""

    def close(self) -> None:
        """Flush and release everything; idempotent."""


@dataclass
class SinkSpec:
    """A sink by name with its options: plain data, the same in this process and in the recorder.

    Parameters
    ----------
    kind : str
        A name in `REGISTRY`: "mcap", "rerun", "zenoh".
    options : dict
        Keyword arguments of the sink's constructor (path, mode, ...), JSON-able.
    """

    kind: str
    options: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: Any) -> SinkSpec:
        """A spec from its JSON form; ValueError (one line) if it is not one."""
        if not isinstance(data, dict) or not isinstance(data.get("kind"), str) \
                or not isinstance(data.get("options", {}), dict):
            raise ValueError(f"not a sink spec: {data!r:.80}")
        return cls(data["kind"], dict(data.get("options", {})))


Factory = Callable[[int, str, dict[str, str], dict[str, Any]], Sink]


def _mcap(n: int, config_toml: str, metadata: dict[str, str], options: dict[str, Any]) -> Sink:
    from telemetry.mcap_sink import McapSink

    return McapSink(options.pop("path"), n, config_toml, metadata=metadata, **options)


def _rerun(n: int, config_toml: str, metadata: dict[str, str], options: dict[str, Any]) -> Sink:
    from telemetry.rerun_sink import RerunSink

    return RerunSink(n, config_toml, metadata, **options)


def _zenoh(n: int, config_toml: str, metadata: dict[str, str], options: dict[str, Any]) -> Sink:
    from telemetry.zenoh_sink import ZenohTelemetrySink

    return ZenohTelemetrySink(n, config_toml, metadata, **options)


REGISTRY: dict[str, Factory] = {"mcap": _mcap, "rerun": _rerun, "zenoh": _zenoh}


def make(spec: SinkSpec, n_joints: int, config_toml: str = "", metadata: dict[str, str] | None = None) -> Sink:
    """Build the sink a spec names (its options as keyword arguments); ValueError (one line) for an unknown kind."""
    factory = REGISTRY.get(spec.kind)
    if factory is None:
        raise ValueError(f"unknown sink {spec.kind!r} (known: {', '.join(REGISTRY)})")
    return factory(n_joints, config_toml, dict(metadata or {}), dict(spec.options))


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class FanSink:
    """Several sinks as one (MCAP and Rerun in the same run).

    With guard, a sink that fails is not called again and the others go on: a full disk (ENOSPC,
    EFBIG, EDQUOT) or any other failure is a fault (`faults`), said once on stderr; with
    on_failure, on_failure(i, method, exc) is called instead, which decides (`dead`: the sinks not
    called any more). Without either, a sink's exception reaches the caller. A sink without a
    method is not called for it.
    """

    def __init__(self, sinks: list[Any], log: Log | None = None, guard: bool = False,
                 on_failure: Callable[[int, str, BaseException], None] | None = None) -> None:
        self.sinks = sinks
        self.faults: list[str] = []
        self.log = log or _stderr
        self.guard = guard or on_failure is not None
        self.on_failure = on_failure or self.failed
        self.dead: set[int] = set()

    def each(self, method: str, *args: Any) -> None:
        """Call method(*args) on every sink that has it and is not dead."""
        for i, s in enumerate(self.sinks):
            fn = getattr(s, method, None)
            if i in self.dead or fn is None:
                continue
            try:
                fn(*args)
            except Exception as exc:
                if not self.guard:
                    raise
                self.on_failure(i, method, exc)

    def failed(self, i: int, method: str, exc: BaseException) -> None:
        """Sink i failed: stop using it; record the fault once."""
        self.dead.add(i)
        sink = self.sinks[i]
        fault = disk_full_fault(sink, exc) or f"{type(sink).__name__}.{method} failed: {exc}"
        self.faults.append(fault)
        self.log(f"rt-ctrl: {fault}")

    def thread_failed(self, args: Any) -> bool:
        """A sink's own thread (McapSink's flusher) raised: handled as that sink's failure; False if not ours."""
        for i, s in enumerate(self.sinks):
            if args.thread is not None and getattr(s, "_thread", None) is args.thread:
                if i not in self.dead:
                    self.failed(i, "flush", args.exc_value)
                return True
        return False

    def write_rows(self, rows: np.ndarray) -> None:
        self.each("write_rows", rows)

    def write_event(self, ev: Event) -> None:
        self.each("write_event", ev)

    def set_wall_start_ns(self, ns: int) -> None:
        self.each("set_wall_start_ns", ns)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self.each("add_metadata", name, data)

    def close(self, keep: Any = None) -> None:
        """Close every sink (`keep`: finish() it instead, a web viewer that goes on serving)."""
        for i, s in enumerate(self.sinks):
            try:
                if s is keep:
                    s.finish()
                else:
                    s.close()
            except Exception as exc:
                if not self.guard:
                    raise
                if i not in self.dead:
                    self.failed(i, "close", exc)
