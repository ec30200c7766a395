"""Typed events: one record per event kind, with named, typed fields (the single definition).

Every record has `t` (s, the run's time) and `tick`; its other fields are the kind's numbers.
On MCAP each record type has its own topic ``/event/<topic>`` and its own protobuf schema
(``rtctrl.event.<Name>``, fields named as the record's); ``/events`` keeps a readable copy
(`kind`, `joint`, `detail` text) for people and for generic MCAP tools.

`detail` renders the text a record had before typed events existed, and `from_text` reads that
text back into the record: the one fallback for logs that carry only ``/events`` (it splits
``key=value`` words; nothing else parses event text).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, ClassVar

if TYPE_CHECKING:  # protobuf loads on first use: importing the records stays light (the tick imports them)
    from google.protobuf import descriptor_pb2
    from google.protobuf.message import Message


PACKAGE = "rtctrl.event"
TOPIC_PREFIX = "/event/"

# The rejection kinds a receiver counts (the link layer's Counters.rejected, in its order).
REJECT_KINDS = ("short", "corrupt", "version", "joints", "auth", "nonfinite", "implausible", "stale", "repeated",
                "out_of_order", "seq_jump")
# Short names the bus-counter text uses.
_SHORT = {"accepted": "acc", "seq_gaps": "gaps"}
_LONG = {v: k for k, v in _SHORT.items()}

# Fault causes (Fault.cause).
CAUSE_DIVERGENCE = "divergence"  # the divergence watchdog latched the safe torque
CAUSE_SINGULARITY = "singularity"  # |ξ| >= 1 with the "fault" policy
CAUSE_STATE_TIMEOUT = "state_timeout"  # no new plant state within safety.state_timeout_ms (or lock-step idle)
CAUSE_BUS = "bus_error"  # a port call raised
CAUSE_PLANT_STOPPED = "plant_stopped"  # the plant ended before the run did
CAUSE_PLANT = "plant"  # the plant process reported a fault
CAUSE_OTHER = "other"
CAUSES = (CAUSE_DIVERGENCE, CAUSE_SINGULARITY, CAUSE_STATE_TIMEOUT, CAUSE_BUS, CAUSE_PLANT_STOPPED, CAUSE_PLANT,
          CAUSE_OTHER)


@dataclass(frozen=True, slots=True)
class Event:
    """Base of every event record: the run time `t` (s) and the controller `tick`."""

    t: float
    tick: int

    TOPIC: ClassVar[str] = ""

    @property
    def kind(self) -> str:
        """The event's kind name on ``/events``: its topic's name, unless the record says otherwise."""
        return self.TOPIC

    @property
    def joint(self) -> int:
        """The joint the event concerns, -1 for none."""
        return -1

    @property
    def detail(self) -> str:
        """The readable text of ``/events``."""
        return ""

    def as_dict(self) -> dict[str, Any]:
        """The record's fields, with its kind (for JSON)."""
        out: dict[str, Any] = {"kind": self.kind}
        out.update(dataclasses.asdict(self))
        out.setdefault("joint", self.joint)
        return out


def _g(x: float) -> str:
    return f"{x:.6g}"


@dataclass(frozen=True, slots=True)
class Singularity(Event):
    """|ξ| reached 1 on a joint (`start`), or came back below it."""

    joint: int = -1
    s: float = 0.0  # filtered error s (16)
    omega: float = 0.0  # envelope ω (18)
    psi: float = 0.0  # shift ψ (7)
    start: bool = True
    TOPIC: ClassVar[str] = "singularity"

    @property
    def kind(self) -> str:
        return "singularity" if self.start else "singularity_end"

    @property
    def detail(self) -> str:
        return f"s={_g(self.s)} omega={_g(self.omega)} psi={_g(self.psi)}"


@dataclass(frozen=True, slots=True)
class Shift(Event):
    """A shift window opened (`start`) or closed on a joint; `window` counts the joint's windows (-1 unknown)."""

    joint: int = -1
    window: int = -1
    s: float = 0.0
    omega: float = 0.0
    start: bool = True
    TOPIC: ClassVar[str] = "shift"

    @property
    def kind(self) -> str:
        return "shift_start" if self.start else "shift_end"

    @property
    def detail(self) -> str:
        text = f"s={_g(self.s)} omega={_g(self.omega)}"
        return f"{text} window={self.window}" if self.window >= 0 else text  # an older log's end has none


@dataclass(frozen=True, slots=True)
class Divergence(Event):
    """The divergence watchdog tripped: `reason` ratio (|s|/ω > limit), saturation (|τ_raw| > limit) or nonfinite."""

    joint: int = -1
    reason: str = ""
    value: float = 0.0  # |s|/ω, τ_raw (N·m) or the non-finite state value
    limit: float = 0.0  # the ratio limit, or the torque limit (N·m)
    ticks: int = 0  # how long the criterion held, ticks
    duration_ms: float = 0.0  # ... and in ms
    TOPIC: ClassVar[str] = "divergence"

    @property
    def detail(self) -> str:
        span = f"for {self.duration_ms:.4g} ms ({self.ticks} ticks)"
        if self.reason == "ratio":
            return f"reason=ratio |s|/omega={self.value:.4g} > {self.limit:g} {span}"
        if self.reason == "saturation":
            return f"reason=saturation tau_raw={self.value:.4g} beyond the limit {self.limit:g} N·m {span}"
        return f"reason=nonfinite state (q or dq = {self.value}) on joint {self.joint}"


@dataclass(frozen=True, slots=True)
class Fault(Event):
    """The run stopped being controlled: `cause` (one of CAUSES) and a one-line `message`."""

    cause: str = CAUSE_OTHER
    message: str = ""
    TOPIC: ClassVar[str] = "fault"

    @property
    def detail(self) -> str:
        return self.message


@dataclass(frozen=True, slots=True)
class JointLimit(Event):
    """A joint's measured position left its URDF limits [lower, upper] (`start`), or came back inside."""

    joint: int = -1
    q: float = 0.0  # rad
    lower: float = 0.0  # rad
    upper: float = 0.0  # rad
    start: bool = True
    TOPIC: ClassVar[str] = "joint_limit"

    @property
    def kind(self) -> str:
        return "joint_limit" if self.start else "joint_limit_end"

    @property
    def detail(self) -> str:
        return f"q={_g(self.q)} lower={_g(self.lower)} upper={_g(self.upper)}"


@dataclass(frozen=True, slots=True)
class StateLoss(Event):
    """No new plant state for safety.state_timeout_ms with safety.on_state_loss = "resume" (`start`: the safe
    torque commanded, the law paused: its ticks are absent from the log), or new states back (the end: the law
    runs again from this tick, its envelope restarted).

    A loss not resumed within safety.resume_within_s ends the run with a state-timeout `Fault` instead of an end.
    """

    gap_ms: float = 0.0  # time since the last new state, ms (the end: the whole outage)
    last_seq: int = -1  # the last state seq before the loss
    seq: int = -1  # the end: the seq of the state the control resumed on (-1 at the start)
    lost_ticks: int = 0  # the end: ticks the law did not run (absent from the log)
    start: bool = True
    TOPIC: ClassVar[str] = "state_loss"

    @property
    def kind(self) -> str:
        return "state_loss" if self.start else "state_loss_end"

    @property
    def detail(self) -> str:
        return f"gap_ms={_g(self.gap_ms)} last_seq={self.last_seq} seq={self.seq} lost_ticks={self.lost_ticks}"


@dataclass(frozen=True, slots=True)
class PlantNonfinite(Event):
    """The plant's state became non-finite (the in-process simulation's end check)."""

    TOPIC: ClassVar[str] = "plant_nonfinite"

    @property
    def detail(self) -> str:
        return "plant state is not finite"


@dataclass(frozen=True, slots=True)
class Overrun(Event):
    """A tick overran its deadline (this record's t and tick); the clock went on at `skipped_to`."""

    skipped_to: int = 0  # the next tick run
    skipped_total: int = 0  # ticks skipped in the run so far
    TOPIC: ClassVar[str] = "overrun"

    @property
    def detail(self) -> str:
        return f"skipped to tick {self.skipped_to}; {self.skipped_total} skipped so far"


# The CAN ports' own counters (the link layer's CanCounters, beside the common ones).
CAN_COUNTERS = ("incomplete", "orphan", "ignored", "bus_errors", "ts_fallback")


def _counter_fields() -> tuple[str, ...]:
    return ("accepted", "seq_gaps", "foreign", "resyncs", *REJECT_KINDS, *CAN_COUNTERS)


@dataclass(frozen=True, slots=True)
class BusCounters(Event):
    """One receiving side's frame counters at the end of a run (`side`: controller or plant).

    `extra` keeps counters this version has no field for, as `name=value` words (a newer port's, or an
    older log's), so that none is lost.
    """

    side: str = "controller"
    accepted: int = 0
    seq_gaps: int = 0
    foreign: int = 0
    resyncs: int = 0
    short: int = 0
    corrupt: int = 0
    version: int = 0
    joints: int = 0
    auth: int = 0
    nonfinite: int = 0
    implausible: int = 0
    stale: int = 0
    repeated: int = 0
    out_of_order: int = 0
    seq_jump: int = 0
    incomplete: int = 0  # CAN: cycles dropped because a joint frame never came
    orphan: int = 0  # CAN: joint frames with no open cycle
    ignored: int = 0  # CAN: frames of the other direction (our own, looped back)
    bus_errors: int = 0  # CAN: error frames and datagrams the interface could not unpack
    ts_fallback: int = 0  # CAN: frames without a wall-clock interface timestamp
    extra: str = ""
    TOPIC: ClassVar[str] = "bus_counters"

    @property
    def kind(self) -> str:
        return "plant_bus_counters" if self.side == "plant" else "bus_counters"

    @property
    def rejected(self) -> dict[str, int]:
        """Rejections by kind."""
        return {k: getattr(self, k) for k in REJECT_KINDS}

    def counters(self) -> dict[str, int]:
        """accepted, seq_gaps, foreign, resyncs, each rejection kind, and the CAN and extra counters that are not 0."""
        out = {k: getattr(self, k) for k in _counter_fields() if k not in CAN_COUNTERS or getattr(self, k)}
        for word in self.extra.split():
            key, _, value = word.partition("=")
            if key and key not in out:
                out[key] = _bounded_int(value, 0)
        return out

    @classmethod
    def of(cls, t: float, tick: int, counters: dict[str, int], side: str = "controller",
           bus_errors: int | None = None) -> BusCounters:
        """From a counters dict (the link layer's Counters.as_dict()); keys without a field go to `extra`.

        bus_errors, when given, is the interface's error count (a CAN port's; it overrides the dict's).
        """
        fields_ = _counter_fields()
        known = {k: _clamp(int(v)) for k, v in counters.items() if k in fields_}
        if bus_errors is not None:
            known["bus_errors"] = _clamp(int(bus_errors))
        extra = " ".join(f"{k}={_clamp(int(v))}" for k, v in counters.items() if k not in fields_ and k != "side")
        return cls(t, tick, side=side, extra=extra, **known)

    @property
    def detail(self) -> str:
        keep = ("accepted", "seq_gaps", "corrupt")
        return " ".join(f"{_SHORT.get(k, k)}={v}" for k, v in self.counters().items() if v or k in keep)


@dataclass(frozen=True, slots=True)
class LoopSummary(Event):
    """The controller loop's own counters at the end of a run (UNKNOWN, -1: a count an older log does not give)."""

    overruns: int = 0
    skipped: int = 0
    stalls: int = 0
    no_new_state: int = 0
    ticks: int = 0
    bus_errors: int = 0
    TOPIC: ClassVar[str] = "loop_summary"

    @property
    def detail(self) -> str:
        words = [f"{k}={v}" for k, v in (("overruns", self.overruns), ("skipped", self.skipped),
                                          ("stalls", self.stalls), ("no_new_state", self.no_new_state),
                                          ("ticks", self.ticks)) if v != UNKNOWN]
        if self.bus_errors:
            words.append(f"bus_errors={self.bus_errors}")
        return " ".join(words)


@dataclass(frozen=True, slots=True)
class PlantSummary(Event):
    """The plant process's report at its exit."""

    status: str = ""
    exit_code: int = 0
    periods: int = 0
    commands: int = 0
    late_commands: int = 0
    watchdog_trips: int = 0
    TOPIC: ClassVar[str] = "plant_summary"

    @property
    def detail(self) -> str:
        return (f"status={self.status} exit={self.exit_code} periods={self.periods} commands={self.commands} "
                f"late={self.late_commands} watchdog_trips={self.watchdog_trips}")


@dataclass(frozen=True, slots=True)
class Clock(Event):
    """The wall-clock time of t = 0 (ns since the Unix epoch)."""

    wall_start_ns: int = 0
    TOPIC: ClassVar[str] = "clock"

    @property
    def detail(self) -> str:
        return f"wall_start_ns={int(self.wall_start_ns)}"


@dataclass(frozen=True, slots=True)
class TelemetryDrop(Event):
    """What the telemetry path dropped over the run (rows and events the ring could not hold)."""

    dropped_rows: int = 0
    dropped_events: int = 0
    TOPIC: ClassVar[str] = "telemetry_drop"

    @property
    def detail(self) -> str:
        return f"dropped_rows={self.dropped_rows} dropped_events={self.dropped_events}"


@dataclass(frozen=True, slots=True)
class LogStart(Event):
    """The log's first event: which rt-ctrl wrote it."""

    version: str = ""
    TOPIC: ClassVar[str] = "log_start"

    @property
    def detail(self) -> str:
        return f"rt-ctrl {self.version}"


@dataclass(frozen=True, slots=True)
class ProducerEnd(Event):
    """The recorder lost its producer (`stale`: alive but no progress; else gone); the log ends here."""

    pid: int = 0
    stale: bool = False
    stale_s: float = 0.0  # the no-progress limit, s (stale only)

    TOPIC: ClassVar[str] = "producer_end"

    @property
    def kind(self) -> str:
        return "producer_stale" if self.stale else "producer_lost"

    @property
    def detail(self) -> str:
        how = f"made no progress for {self.stale_s:g} s" if self.stale else "is gone"
        return f"producer pid {self.pid} {how}; log ends here"


@dataclass(frozen=True, slots=True)
class StreamEnd(Event):
    """A live telemetry stream's last message: how many rows it published."""

    rows: int = 0
    TOPIC: ClassVar[str] = "stream_end"

    @property
    def detail(self) -> str:
        return f"rows={self.rows}"


@dataclass(frozen=True, slots=True)
class Note(Event):
    """An event of a kind without a record of its own (from an older log, or free text)."""

    name: str = ""  # the kind
    joint: int = -1
    text: str = ""
    TOPIC: ClassVar[str] = "note"

    @property
    def kind(self) -> str:
        return self.name

    @property
    def detail(self) -> str:
        return self.text


RECORDS: tuple[type[Event], ...] = (Singularity, Shift, Divergence, Fault, PlantNonfinite, Overrun, BusCounters,
                                    LoopSummary, PlantSummary, Clock, TelemetryDrop, LogStart, ProducerEnd,
                                    StreamEnd, JointLimit, StateLoss, Note)
BY_TOPIC: dict[str, type[Event]] = {r.TOPIC: r for r in RECORDS}
# kind name on /events -> record type
KIND_RECORD: dict[str, type[Event]] = {
    "singularity": Singularity, "singularity_end": Singularity, "shift_start": Shift, "shift_end": Shift,
    "joint_limit": JointLimit, "joint_limit_end": JointLimit, "state_loss": StateLoss, "state_loss_end": StateLoss,
    "plant_bus_counters": BusCounters,
    "bus_counters": BusCounters, "producer_lost": ProducerEnd,
    "producer_stale": ProducerEnd,
    **{r.TOPIC: r for r in RECORDS if r.kind is Event.kind},  # the records whose kind is their topic
}
FAULT_KINDS = ("fault", "plant_nonfinite", "producer_lost", "producer_stale", "divergence")


def topic(rec: Event | type[Event]) -> str:
    """The MCAP topic of a record (type): ``/event/<TOPIC>``."""
    return TOPIC_PREFIX + rec.TOPIC


def schema_name(rec: Event | type[Event]) -> str:
    """The protobuf message name of a record (type): ``rtctrl.event.<Name>``."""
    cls = rec if isinstance(rec, type) else type(rec)
    return f"{PACKAGE}.{cls.__name__}"


# ---------------------------------------------------------------------------
# Protobuf: one message per record type, its fields the record's, in its own .proto file

# field types: Python -> protobuf (FieldDescriptorProto.Type numbers) and their .proto names
_PROTO = {float: 1, int: 18, bool: 8, str: 9}  # TYPE_DOUBLE, TYPE_SINT64, TYPE_BOOL, TYPE_STRING
_PROTO_NAME = {1: "double", 18: "sint64", 8: "bool", 9: "string"}
_PY = {"float": float, "int": int, "bool": bool, "str": str}


@functools.cache
def _fields(cls: type[Event]) -> tuple[tuple[str, type], ...]:
    return tuple((f.name, _PY[f.type if isinstance(f.type, str) else f.type.__name__]) for f in fields(cls))


@functools.cache
def file_descriptor_proto(cls: type[Event]) -> descriptor_pb2.FileDescriptorProto:
    """The FileDescriptorProto of one record type's schema (rtctrl/event/<topic>.proto)."""
    from google.protobuf import descriptor_pb2

    fdp = descriptor_pb2.FileDescriptorProto()
    fdp.name = f"rtctrl/event/{cls.TOPIC}.proto"
    fdp.package = PACKAGE
    fdp.syntax = "proto3"
    msg = fdp.message_type.add()
    msg.name = cls.__name__
    for number, (name, py) in enumerate(_fields(cls), start=1):
        fd = msg.field.add()
        fd.name = name
        fd.number = number
        fd.type = _PROTO[py]
        fd.label = descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL
    return fdp


@functools.cache
def file_descriptor_set(cls: type[Event]) -> bytes:
    """Serialized FileDescriptorSet: the data of a record type's MCAP schema record."""
    from google.protobuf import descriptor_pb2

    fds = descriptor_pb2.FileDescriptorSet()
    fds.file.append(file_descriptor_proto(cls))
    return fds.SerializeToString()


@functools.cache
def decode_error() -> type[Exception]:
    """protobuf's DecodeError (imported on first use)."""
    from google.protobuf.message import DecodeError

    return DecodeError


@functools.cache
def _message_class(cls: type[Event]) -> type[Message]:
    from google.protobuf import descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()  # private pool per record type: no clash with other code
    pool.Add(file_descriptor_proto(cls))
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name(cls)))


def proto_source(cls: type[Event]) -> str:
    """A record type's schema as .proto text (for docs)."""
    lines = [f"message {cls.__name__} {{  // {topic(cls)}"]
    for fd in file_descriptor_proto(cls).message_type[0].field:
        lines.append(f"  {_PROTO_NAME[fd.type]} {fd.name} = {fd.number};")
    lines.append("}")
    return "\n".join(lines)


def encode(rec: Event) -> bytes:
    """Serialize a record as its topic's protobuf message (text that is not valid UTF-8 is replaced, never raised)."""
    cls = type(rec)
    msg = _message_class(cls)()
    for name, py in _fields(cls):
        v = getattr(rec, name)
        if py is str:
            v = str(v).encode("utf-8", "replace").decode("utf-8")  # e.g. a lone surrogate from an OS error text
        elif py is int:
            v = _clamp(int(v))
        setattr(msg, name, v)
    return msg.SerializeToString()


def prepare() -> None:
    """Build every record type's protobuf message class now (the first encode of a type costs tens of µs)."""
    for cls in RECORDS:
        _message_class(cls)


ELLIPSIS = "…"


def encode_within(rec: Event, limit: int) -> tuple[Event, bytes]:
    """A record and its message in at most `limit` bytes: while too long, its longest text is cut at a UTF-8
    boundary and ends in "…" (a Fault's message, a Note's text). ValueError if the numbers alone do not fit."""
    data = encode(rec)
    while len(data) > limit:
        texts = [(len(getattr(rec, n).encode("utf-8")), n) for n, py in _fields(type(rec)) if py is str]
        size, name = max(texts, default=(0, ""))
        if not size:
            raise ValueError(f"a {schema_name(rec)} message of {len(data)} bytes does not fit in {limit}")
        raw = getattr(rec, name).encode("utf-8")
        keep = size - (len(data) - limit) - len(ELLIPSIS.encode("utf-8"))
        cut = raw[:max(keep, 0)].decode("utf-8", "ignore")
        text = cut + ELLIPSIS if cut else ""
        rec = dataclasses.replace(rec, **{name: text})
        data = encode(rec)
    return rec, data


def decode(topic_name: str, data: bytes) -> Event:
    """Parse one message of ``/event/<topic>`` (or of a bare topic name) into its record; ValueError if it cannot."""
    key = topic_name[len(TOPIC_PREFIX):] if topic_name.startswith(TOPIC_PREFIX) else topic_name
    cls = BY_TOPIC.get(key)
    if cls is None:
        raise ValueError(f"unknown event topic {topic_name!r}")
    msg = _message_class(cls)()
    try:
        msg.ParseFromString(bytes(data))
    except decode_error() as exc:
        raise ValueError(f"undecodable {schema_name(cls)} message: {exc}") from None
    values = {name: getattr(msg, name) for name, _ in _fields(cls)}
    if not math.isfinite(values["t"]) or values["t"] < 0.0 or values["tick"] < 0:
        raise ValueError(f"{schema_name(cls)}: t must be finite and >= 0 and tick >= 0")
    return cls(**values)


# ---------------------------------------------------------------------------
# The fallback: a record from the text of /events (logs written before typed events)


def _words(detail: str) -> dict[str, str]:
    """The `key=value` words of a text."""
    out: dict[str, str] = {}
    for word in detail.split():
        key, eq, value = word.partition("=")
        if eq:
            out[key] = value
    return out


def _num(words: dict[str, str], key: str, default: float = 0.0) -> float:
    try:
        return float(words.get(key, default))
    except ValueError:
        return default


INT_MIN, INT_MAX = -(2**63), 2**63 - 1  # the range of the records' integers (sint64 on the wire)
UNKNOWN = -1  # a count an older log's text does not give


def _clamp(v: int) -> int:
    return min(max(v, INT_MIN), INT_MAX)


def _bounded_int(text: str, default: int) -> int:
    """An integer from text, clamped to sint64; `default` for anything else (or an absurdly long number)."""
    text = text.strip("();,")
    if not 0 < len(text) <= 24 or not (text.isascii() and text.lstrip("+-").isdigit()):
        return default
    return _clamp(int(text))


def _int(words: dict[str, str], key: str, default: int = 0) -> int:
    return _bounded_int(words[key], default) if key in words else default


def _after(tokens: list[str], word: str, default: float = 0.0) -> float:
    """The number that follows `word` among tokens."""
    try:
        return float(tokens[tokens.index(word) + 1].strip("();,"))
    except (ValueError, IndexError):
        return default


def _int_after(tokens: list[str], word: str, default: int = 0) -> int:
    """The integer that follows `word` among tokens (exact, clamped to sint64)."""
    try:
        return _bounded_int(tokens[tokens.index(word) + 1], default)
    except (ValueError, IndexError):
        return default


def fault_cause(message: str) -> str:
    """The cause of a fault from its text (logs written before typed events)."""
    low = message.lower()
    if low.startswith("divergence"):
        return CAUSE_DIVERGENCE
    if low.startswith("singularity"):
        return CAUSE_SINGULARITY
    if any(w in low for w in ("state timeout", "no new state", "stale state")):
        return CAUSE_STATE_TIMEOUT
    if "bus error" in low:
        return CAUSE_BUS
    if "plant stopped" in low:
        return CAUSE_PLANT_STOPPED
    if low.startswith("plant"):
        return CAUSE_PLANT
    return CAUSE_OTHER


def from_text(t: float, tick: int, kind: str, joint: int, detail: str) -> Event:
    """The record of one ``/events`` message (the fallback for logs without ``/event/*`` topics).

    Raises ValueError when t is not finite and >= 0 or tick is not in 0..2**63-1 (what every record holds).
    """
    t, tick, joint = float(t), int(tick), _clamp(int(joint))
    if not (math.isfinite(t) and t >= 0.0 and 0 <= tick <= INT_MAX):
        raise ValueError(f"event {kind!r}: t must be finite and >= 0 and tick in 0..2**63-1")
    w = _words(detail)
    tokens = detail.split()
    if kind in ("singularity", "singularity_end"):
        return Singularity(t, tick, joint, _num(w, "s"), _num(w, "omega"), _num(w, "psi"), kind == "singularity")
    if kind in ("shift_start", "shift_end"):
        return Shift(t, tick, joint, _int(w, "window", -1), _num(w, "s"), _num(w, "omega"), kind == "shift_start")
    if kind == "divergence":
        reason = w.get("reason", "")
        ms = _after(tokens, "for")
        ticks = _int_after(tokens, "ms")
        if reason == "ratio":
            return Divergence(t, tick, joint, reason, _num(w, "|s|/omega"), _after(tokens, ">"), ticks, ms)
        if reason == "saturation":
            return Divergence(t, tick, joint, reason, _num(w, "tau_raw"), _after(tokens, "limit"), ticks, ms)
        return Divergence(t, tick, joint, "nonfinite", _after(tokens, "=", math.nan), 0.0, 0, 0.0)
    if kind == "fault":
        return Fault(t, tick, fault_cause(detail), detail)
    if kind == "plant_nonfinite":
        return PlantNonfinite(t, tick)
    if kind in ("joint_limit", "joint_limit_end"):
        return JointLimit(t, tick, joint, _num(w, "q"), _num(w, "lower"), _num(w, "upper"), kind == "joint_limit")
    if kind in ("state_loss", "state_loss_end"):
        return StateLoss(t, tick, _num(w, "gap_ms"), _int(w, "last_seq", -1), _int(w, "seq", -1), _int(w, "lost_ticks"),
                         kind == "state_loss")
    if kind == "overrun":
        total = next((_bounded_int(tokens[i - 1], 0) for i in range(1, len(tokens))
                      if tokens[i] == "skipped" and tokens[i - 1].isdecimal()), 0)
        return Overrun(t, tick, _int_after(tokens, "tick"), total)
    if kind in ("bus_counters", "plant_bus_counters"):
        counters = {_LONG.get(k, k): _int(w, k) for k in w}
        return BusCounters.of(t, tick, counters, "plant" if kind == "plant_bus_counters" else "controller")
    if kind == "loop_summary":
        return LoopSummary(t, tick, _int(w, "overruns", UNKNOWN), _int(w, "skipped", UNKNOWN),
                           _int(w, "stalls", UNKNOWN), _int(w, "no_new_state", UNKNOWN), _int(w, "ticks", UNKNOWN),
                           _int(w, "bus_errors"))
    if kind == "plant_summary":
        return PlantSummary(t, tick, w.get("status", ""), _int(w, "exit"), _int(w, "periods"), _int(w, "commands"),
                            _int(w, "late"), _int(w, "watchdog_trips"))
    if kind == "clock" and "wall_start_ns" in w:
        return Clock(t, tick, _int(w, "wall_start_ns"))
    if kind == "telemetry_drop":
        return TelemetryDrop(t, tick, _int(w, "dropped_rows"), _int(w, "dropped_events"))
    if kind == "log_start":
        return LogStart(t, tick, tokens[1] if len(tokens) > 1 else "")
    if kind in ("producer_lost", "producer_stale"):
        return ProducerEnd(t, tick, _int_after(tokens, "pid"), kind == "producer_stale", _after(tokens, "for"))
    if kind == "stream_end":
        return StreamEnd(t, tick, _int(w, "rows"))
    return Note(t, tick, kind, joint, detail)
