"""Telemetry row layout and its protobuf wire format (the single definition).

A telemetry row is a packed numpy record in which every field is 8 bytes per
element, so a ring of rows can also be viewed as a 2-D float64 or int64 array.
On the wire (MCAP, topic ``/telemetry``) each row is one ``rtctrl.Telemetry``
protobuf message. With a fixed joint count every message has the same byte
layout, which lets a whole batch be encoded and decoded with numpy alone.

An event's readable form is one ``rtctrl.Event`` (t, kind, joint, detail, tick: MCAP's
``/events``); on the Zenoh event stream it also carries the typed record itself (`topic` and
`record`: telemetry.events' topic and protobuf bytes).
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, NamedTuple

if TYPE_CHECKING:  # protobuf loads on first use: the row layout alone (the tap, the ring) does not need it
    from google.protobuf import descriptor_pb2, descriptor_pool
    from google.protobuf.message import Message

import numpy as np

from telemetry import events
from telemetry.events import Event

PACKAGE = "rtctrl"
PROTO_FILE = "rtctrl/telemetry.proto"
TELEMETRY_SCHEMA = "rtctrl.Telemetry"
EVENT_SCHEMA = "rtctrl.Event"
SCHEMA_ENCODING = "protobuf"
MESSAGE_ENCODING = "protobuf"
FORMAT_VERSION = "1"

# Protobuf number of the message-only field `n_joints` (not a row field).
N_JOINTS_FIELD = 3


class Field(NamedTuple):
    """One telemetry row field."""

    name: str
    kind: str  # "f8" float, "i8" integer, "flag" 0.0/1.0 stored as f8
    per_joint: bool
    number: int  # protobuf field number in rtctrl.Telemetry
    proto: str  # protobuf type: double, fixed64, sfixed64, bool
    doc: str


FIELDS: tuple[Field, ...] = (
    Field("t", "f8", False, 1, "double", "sim time of the tick, s (t = tick * dt)"),
    Field("tick", "i8", False, 2, "fixed64", "tick index, >= 0"),
    Field("q", "f8", True, 4, "double", "joint position, rad"),
    Field("dq", "f8", True, 5, "double", "joint velocity, rad/s"),
    Field("q_ref", "f8", True, 6, "double", "reference position q_d, rad"),
    Field("dq_ref", "f8", True, 7, "double", "reference velocity dq_d, rad/s"),
    Field("s", "f8", True, 8, "double", "filtered error s = de + lambda e (16)"),
    Field("omega", "f8", True, 9, "double", "performance envelope omega (18)"),
    Field("psi", "f8", True, 10, "double", "shift function psi (7)"),
    Field("xi", "f8", True, 11, "double", "normalised error xi = theta / omega (12)"),
    Field("eps", "f8", True, 12, "double", "transformed error epsilon (22)"),
    Field("tau", "f8", True, 13, "double", "torque command after the safety layer, N m"),
    Field("singular", "flag", True, 14, "bool", "1.0 when |xi| >= 1 this tick"),
    Field("shifting", "flag", True, 15, "bool", "1.0 while a shift window is active"),
    Field("lateness_ns", "i8", False, 16, "sfixed64", "wake-up lateness vs the deadline, ns"),
    Field("compute_ns", "i8", False, 17, "sfixed64", "compute time of the tick, ns"),
    Field("state_age_ns", "i8", False, 18, "sfixed64", "age of the joint state used, ns"),
)

FIELD_NAMES: tuple[str, ...] = tuple(f.name for f in FIELDS)

EVENT_FIELDS: tuple[tuple[str, int, str], ...] = (
    ("t", 1, "double"),
    ("kind", 2, "string"),
    ("joint", 3, "sint32"),
    ("detail", 4, "string"),
    ("tick", 5, "fixed64"),
    ("topic", 6, "string"),  # the record's topic (telemetry.events: "shift", "fault", ...); empty on MCAP
    ("record", 7, "bytes"),  # the record as its topic's protobuf message; empty on MCAP
)


# ---------------------------------------------------------------------------
# Row dtype


@functools.cache
def row_dtype(n_joints: int) -> np.dtype:
    """Packed structured dtype of one telemetry row for n_joints joints."""
    n = _check_n(n_joints)
    parts = []
    for f in FIELDS:
        base = "<i8" if f.kind == "i8" else "<f8"
        parts.append((f.name, base, (n,)) if f.per_joint else (f.name, base))
    return np.dtype(parts)


def row_width(n_joints: int) -> int:
    """Number of 8-byte columns in a row (its width as a 2-D float64 view)."""
    return row_dtype(n_joints).itemsize // 8


def empty_rows(count: int, n_joints: int) -> np.ndarray:
    """A zero-filled array of count rows."""
    return np.zeros(count, dtype=row_dtype(n_joints))


def check_rows(rows: np.ndarray, n_joints: int) -> np.ndarray:
    """A flat batch of row_dtype(n_joints) rows with finite t >= 0 (what every sink accepts)."""
    rows = np.asarray(rows).reshape(-1)
    if rows.dtype != row_dtype(n_joints):
        raise TypeError(f"rows have dtype {rows.dtype}, expected row_dtype({n_joints})")
    t = rows["t"]
    if rows.size and not (np.isfinite(t).all() and (t >= 0.0).all()):
        raise ValueError("telemetry t must be finite and >= 0")
    return rows


def _check_n(n_joints: int) -> int:
    n = int(n_joints)
    if n < 1 or n != n_joints:
        raise ValueError(f"n_joints must be a positive integer, got {n_joints!r}")
    return n


# ---------------------------------------------------------------------------
# Protobuf schema (built programmatically; no protoc)

# protobuf field types (FieldDescriptorProto.Type numbers) and labels
_PROTO_TYPES = {"double": 1, "fixed64": 6, "sfixed64": 16, "bool": 8, "uint32": 13, "string": 9, "sint32": 17,
                "bytes": 12}
_LABEL_OPTIONAL, _LABEL_REPEATED = 1, 3


def _telemetry_fields() -> list[tuple[str, int, str, bool]]:
    """(name, number, proto type, repeated) of rtctrl.Telemetry, by field number."""
    out = [(f.name, f.number, f.proto, f.per_joint) for f in FIELDS]
    out.append(("n_joints", N_JOINTS_FIELD, "uint32", False))
    return sorted(out, key=lambda x: x[1])


def _add_message(fdp: descriptor_pb2.FileDescriptorProto, name: str, fields) -> None:
    msg = fdp.message_type.add()
    msg.name = name
    for fname, number, ptype, repeated in fields:
        fd = msg.field.add()
        fd.name = fname
        fd.number = number
        fd.type = _PROTO_TYPES[ptype]
        fd.label = _LABEL_REPEATED if repeated else _LABEL_OPTIONAL
        if repeated:
            fd.options.packed = True


@functools.lru_cache(maxsize=1)
def file_descriptor_proto() -> descriptor_pb2.FileDescriptorProto:
    """The FileDescriptorProto of rtctrl/telemetry.proto."""
    from google.protobuf import descriptor_pb2

    fdp = descriptor_pb2.FileDescriptorProto()
    fdp.name = PROTO_FILE
    fdp.package = PACKAGE
    fdp.syntax = "proto3"
    _add_message(fdp, "Telemetry", _telemetry_fields())
    _add_message(fdp, "Event", [(n, k, p, False) for n, k, p in EVENT_FIELDS])
    return fdp


@functools.lru_cache(maxsize=1)
def file_descriptor_set() -> bytes:
    """Serialized FileDescriptorSet: the data of both MCAP schema records."""
    from google.protobuf import descriptor_pb2

    fds = descriptor_pb2.FileDescriptorSet()
    fds.file.append(file_descriptor_proto())
    return fds.SerializeToString()


@functools.lru_cache(maxsize=1)
def _pool() -> descriptor_pool.DescriptorPool:
    from google.protobuf import descriptor_pool

    pool = descriptor_pool.DescriptorPool()  # private pool: no clash with other code
    pool.Add(file_descriptor_proto())
    return pool


def message_class(full_name: str) -> type[Message]:
    """Generated message class for "rtctrl.Telemetry" or "rtctrl.Event"."""
    from google.protobuf import message_factory

    return message_factory.GetMessageClass(_pool().FindMessageTypeByName(full_name))


def telemetry_class() -> type[Message]:
    """The rtctrl.Telemetry message class."""
    return message_class(TELEMETRY_SCHEMA)


def event_class() -> type[Message]:
    """The rtctrl.Event message class."""
    return message_class(EVENT_SCHEMA)


def proto_source() -> str:
    """The schema as .proto text (for docs)."""
    lines = ['syntax = "proto3";', "", f"package {PACKAGE};", ""]
    for name, fields in (
        ("Telemetry", _telemetry_fields()),
        ("Event", [(n, k, p, False) for n, k, p in EVENT_FIELDS]),
    ):
        lines.append(f"message {name} {{")
        for fname, number, ptype, repeated in fields:
            if repeated:
                lines.append(f"  repeated {ptype} {fname} = {number} [packed = true];")
            else:
                lines.append(f"  {ptype} {fname} = {number};")
        lines.append("}")
        lines.append("")
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# Fixed-layout batch encoder / decoder


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        b = value & 0x7F
        value >>= 7
        if value:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


class _Wire(NamedTuple):
    dtype: np.dtype
    template: np.ndarray  # uint8[size]: every constant byte, zero value slots
    const_idx: np.ndarray  # byte offsets of constant bytes
    flag_idx: np.ndarray  # byte offsets of bool value bytes
    size: int


_WIRE_BASE = {"double": "<f8", "fixed64": "<u8", "sfixed64": "<i8", "bool": "u1"}


@functools.cache
def _wire(n_joints: int) -> _Wire:
    """Wire layout of one rtctrl.Telemetry message with every field present."""
    n = _check_n(n_joints)
    parts: list[tuple] = []
    consts: list[tuple[str, bytes]] = []

    def const(data: bytes) -> None:
        name = f"_c{len(consts)}"
        parts.append((name, "u1", (len(data),)))
        consts.append((name, data))

    for fname, number, ptype, repeated in _telemetry_fields():
        if fname == "n_joints":
            const(_varint(number << 3 | 0) + _varint(n))
            continue
        base = _WIRE_BASE[ptype]
        width = np.dtype(base).itemsize
        if repeated:
            const(_varint(number << 3 | 2) + _varint(width * n))
            parts.append((fname, base, (n,)))
        else:
            const(_varint(number << 3 | 1))  # 64-bit wire type
            parts.append((fname, base))
    dt = np.dtype(parts)
    tmpl = np.zeros(1, dtype=dt)
    mask = np.zeros(dt.itemsize, dtype=bool)
    flags = np.zeros(dt.itemsize, dtype=bool)
    for name, data in consts:
        tmpl[name] = np.frombuffer(data, dtype=np.uint8)
        off = dt.fields[name][1]
        mask[off : off + len(data)] = True
    for f in FIELDS:
        if f.proto == "bool":
            off = dt.fields[f.name][1]
            flags[off : off + n] = True
    template = tmpl.view(np.uint8).copy()
    return _Wire(dt, template, np.flatnonzero(mask), np.flatnonzero(flags), dt.itemsize)


def telemetry_message_size(n_joints: int) -> int:
    """Byte size of every rtctrl.Telemetry message for n_joints."""
    return _wire(n_joints).size


def encode_telemetry(rows: np.ndarray) -> tuple[bytes, int]:
    """Encode row_dtype rows; returns (buffer, size), message k = buffer[k*size:(k+1)*size]."""
    rows = np.asarray(rows)
    n = _n_from_rows(rows)
    w = _wire(n)
    rows = rows.reshape(-1)
    out = np.empty(rows.shape[0], dtype=w.dtype)
    out.view(np.uint8).reshape(-1, w.size)[:] = w.template
    for f in FIELDS:
        if f.proto == "bool":
            out[f.name] = rows[f.name] != 0.0
        else:
            out[f.name] = rows[f.name]
    return out.tobytes(), w.size


def _n_from_rows(rows: np.ndarray) -> int:
    fields = rows.dtype.fields
    if fields is None or "q" not in fields:
        raise TypeError("expected a telemetry row array (row_dtype)")
    n = fields["q"][0].shape[0] if fields["q"][0].shape else 1
    if rows.dtype != row_dtype(n):
        raise TypeError(f"rows have dtype {rows.dtype}, expected row_dtype({n})")
    return n


def decode_telemetry(data: bytes | bytearray | memoryview | list, n_joints: int) -> np.ndarray:
    """Decode rtctrl.Telemetry messages into rows.

    data is either one buffer of back-to-back fixed-size messages (as from
    encode_telemetry) or a list of single messages. Messages in our fixed layout
    are decoded by numpy; any other valid encoding is parsed with protobuf.
    Raises ValueError for a message that cannot be parsed or has the wrong joint count.
    """
    w = _wire(n_joints)
    if isinstance(data, (bytes, bytearray, memoryview)):
        buf = bytes(data)
        if len(buf) % w.size:
            raise ValueError(f"buffer of {len(buf)} bytes is not a whole number of {w.size}-byte messages")
        msgs: list[bytes] | None = None
        count = len(buf) // w.size
        fixed = np.arange(count)
    else:
        msgs = [bytes(m) for m in data]
        count = len(msgs)
        fixed = np.array([i for i, m in enumerate(msgs) if len(m) == w.size], dtype=np.intp)
        buf = b"".join(msgs[i] for i in fixed)
    rows = np.zeros(count, dtype=row_dtype(n_joints))
    done = np.zeros(count, dtype=bool)
    if fixed.size:
        raw = np.frombuffer(buf, dtype=np.uint8).reshape(-1, w.size)
        ok = (raw[:, w.const_idx] == w.template[w.const_idx]).all(axis=1)
        ok &= (raw[:, w.flag_idx] <= 1).all(axis=1)
        wire = raw.view(w.dtype).reshape(-1)
        good = fixed[ok]
        for f in FIELDS:
            rows[f.name][good] = wire[f.name][ok]
        done[good] = True
    for i in np.flatnonzero(~done).tolist():
        m = msgs[i] if msgs is not None else buf[i * w.size : (i + 1) * w.size]
        rows[i] = _parse_one(m, n_joints)
    return rows


def _parse_one(data: bytes, n_joints: int) -> tuple:
    """Parse one message with protobuf into a row tuple."""
    msg = telemetry_class()()
    try:
        msg.ParseFromString(data)
    except events.decode_error() as exc:
        raise ValueError(f"undecodable rtctrl.Telemetry message: {exc}") from None
    if msg.n_joints not in (0, n_joints):
        raise ValueError(f"message has n_joints={msg.n_joints}, expected {n_joints}")
    out = []
    for f in FIELDS:
        v = getattr(msg, f.name)
        if f.per_joint:
            if len(v) == 0:
                v = [0.0] * n_joints
            elif len(v) != n_joints:
                raise ValueError(f"field {f.name} has {len(v)} values, expected {n_joints}")
            out.append([float(x) for x in v])
        else:
            out.append(v)
    return tuple(out)


def encode_event(ev: Event, typed: bool = False) -> bytes:
    """Serialize one record as rtctrl.Event: its readable form, and with `typed` the record itself too."""
    msg = event_class()(t=ev.t, kind=ev.kind, joint=ev.joint, detail=ev.detail, tick=ev.tick)
    if typed:
        msg.topic = ev.TOPIC
        msg.record = events.encode(ev)
    return msg.SerializeToString()


def decode_event(data: bytes) -> Event:
    """The record of one rtctrl.Event: its `record` field when it has one, else its text (events.from_text).

    Raises ValueError for a message that does not parse or whose record does not decode.
    """
    msg = event_class()()
    try:
        msg.ParseFromString(bytes(data))
    except events.decode_error() as exc:
        raise ValueError(f"undecodable rtctrl.Event message: {exc}") from None
    if msg.topic or msg.record:
        return events.decode(msg.topic, msg.record)
    return events.from_text(msg.t, msg.tick, msg.kind, msg.joint, msg.detail)
