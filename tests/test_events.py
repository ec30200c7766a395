"""Typed event records (telemetry.events): protobuf round trips, the readable text and its one fallback, the
per-topic schemas (hypothesis, derandomized)."""

from __future__ import annotations

import dataclasses
import math
import string

import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from telemetry import events, schema
from telemetry.events import Event

SETTINGS = settings(derandomize=True, max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SINT64 = st.integers(-(2**63), 2**63 - 1)
COUNT = st.integers(0, 2**63 - 1)
TIME = st.floats(0.0, 1e9, allow_nan=False, allow_infinity=False)
DOUBLE = st.floats(allow_nan=False)  # the infinities too
WORD = st.text(string.ascii_letters + string.digits + "_.-", max_size=12)
JOINT = st.integers(-1, 4096)  # a joint index (-1: none); rtctrl.Event.joint is sint32


@st.composite
def short_float(draw: st.DrawFn, digits: int = 6) -> float:
    """A float that `digits` significant digits render exactly (what the readable text holds)."""
    return float(f"{draw(st.integers(-(10**digits - 1), 10**digits - 1))}e{draw(st.integers(-8, 8))}")


def _record(cls: type[Event], floats: st.SearchStrategy, ints: st.SearchStrategy,
            texts: st.SearchStrategy) -> st.SearchStrategy:
    """Records of cls, every field drawn by type (t and tick always valid)."""
    by_type = {"float": floats, "int": ints, "bool": st.booleans(), "str": texts}
    args = {f.name: by_type[f.type if isinstance(f.type, str) else f.type.__name__] for f in dataclasses.fields(cls)}
    args.update(t=TIME, tick=COUNT)
    if "joint" in args:
        args["joint"] = JOINT
    if cls is events.BusCounters:
        args["side"] = st.sampled_from(["controller", "plant"])
    return st.builds(cls, **args)


ANY_RECORD = st.one_of([_record(cls, DOUBLE, SINT64, st.text(max_size=40)) for cls in events.RECORDS])


def _texts_hold(cls: type[Event]) -> st.SearchStrategy:
    """Records of cls whose text holds every field: the records the fallback must give back exactly."""
    base = _record(cls, short_float(), COUNT, WORD)
    if cls is events.Divergence:
        ratio = st.builds(events.Divergence, t=TIME, tick=COUNT, joint=JOINT,
                          reason=st.sampled_from(["ratio", "saturation"]), value=short_float(4),
                          limit=short_float(), ticks=COUNT, duration_ms=short_float(4))
        nonfinite = st.builds(events.Divergence, t=TIME, tick=COUNT, joint=JOINT,
                              reason=st.just("nonfinite"), value=st.sampled_from([math.inf, -math.inf]))
        return ratio | nonfinite
    if cls is events.Fault:
        return st.builds(lambda t, tick, m: events.Fault(t, tick, events.fault_cause(m), m), TIME, COUNT, st.text())
    if cls is events.ProducerEnd:
        return base.map(lambda e: e if e.stale else dataclasses.replace(e, stale_s=0.0))
    if cls is events.Note:
        return base.filter(lambda e: e.name not in events.KIND_RECORD)
    if cls is events.BusCounters:  # extra: counters without a field of their own, as name=value words
        word = st.tuples(st.sampled_from(["weird", "later_counter", "x1"]), COUNT).map(lambda kv: f"{kv[0]}={kv[1]}")
        extra = st.lists(word, max_size=3, unique_by=lambda w: w.split("=")[0]).map(" ".join)
        return st.builds(lambda e, x: dataclasses.replace(e, extra=x), base, extra)
    if cls is events.Clock:
        return _record(cls, short_float(), SINT64, WORD)  # a wall clock before 1970 is negative
    return base


def test_every_record_has_its_topic_schema_and_kinds() -> None:
    assert len({c.TOPIC for c in events.RECORDS}) == len(events.RECORDS) == len(events.BY_TOPIC)
    for cls in events.RECORDS:
        assert events.topic(cls) == f"/event/{cls.TOPIC}" and events.schema_name(cls) == f"rtctrl.event.{cls.__name__}"
        fds = descriptor_pb2.FileDescriptorSet.FromString(events.file_descriptor_set(cls))
        assert len(fds.file) == 1 and fds.file[0].package == "rtctrl.event"
        assert fds.file[0].name == f"rtctrl/event/{cls.TOPIC}.proto"
        (msg,) = fds.file[0].message_type
        assert msg.name == cls.__name__
        assert [f.name for f in msg.field] == [f.name for f in dataclasses.fields(cls)]
        assert [f.number for f in msg.field] == list(range(1, len(msg.field) + 1))
        assert msg.field[0].type == descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE  # t
        assert msg.field[1].type == descriptor_pb2.FieldDescriptorProto.TYPE_SINT64  # tick
    kinds = {k for k, c in events.KIND_RECORD.items()}
    assert {"shift_start", "shift_end", "singularity", "singularity_end", "fault", "overrun", "bus_counters",
            "plant_bus_counters", "producer_lost", "producer_stale", "telemetry_drop", "clock", "log_start"} <= kinds


@SETTINGS
@given(ANY_RECORD)
def test_encode_decode_gives_the_record_back(ev: Event) -> None:
    data = events.encode(ev)
    assert events.decode(events.topic(ev), data) == ev
    assert events.decode(ev.TOPIC, data) == ev  # the bare topic name too
    # any protobuf reader, from the schema alone (reflection on the embedded FileDescriptorSet)
    pool = descriptor_pool.DescriptorPool()
    for fdp in descriptor_pb2.FileDescriptorSet.FromString(events.file_descriptor_set(type(ev))).file:
        pool.Add(fdp)
    msg = message_factory.GetMessageClass(pool.FindMessageTypeByName(events.schema_name(ev))).FromString(data)
    assert {f.name: getattr(msg, f.name) for f in msg.DESCRIPTOR.fields} == dataclasses.asdict(ev)
    # and through rtctrl.Event with the record in it (the Zenoh frame)
    assert schema.decode_event(schema.encode_event(ev, typed=True)) == ev


@SETTINGS
@given(st.one_of([_texts_hold(cls) for cls in events.RECORDS]))
def test_the_text_gives_the_record_back(ev: Event) -> None:
    """from_text(detail) is the inverse of detail for every record whose text holds its fields."""
    assert KIND_OF(ev) is type(ev)
    back = events.from_text(ev.t, ev.tick, ev.kind, ev.joint, ev.detail)
    assert back == ev, (ev.kind, ev.detail)
    assert schema.decode_event(schema.encode_event(ev)) == ev  # through /events' rtctrl.Event


def KIND_OF(ev: Event) -> type[Event]:  # noqa: N802 (reads as a table)
    """The record type a kind name stands for (Note: every other name)."""
    return events.KIND_RECORD.get(ev.kind, events.Note)


def test_a_nonfinite_divergence_keeps_its_nan() -> None:
    ev = events.Divergence(1.0, 1000, joint=1, reason="nonfinite", value=math.nan)
    back = events.from_text(ev.t, ev.tick, ev.kind, ev.joint, ev.detail)
    assert back.reason == "nonfinite" and math.isnan(back.value) and back.joint == 1


@SETTINGS
@given(st.sampled_from([*events.KIND_RECORD, "other"]), st.integers(-1, 3), st.text(max_size=80))
def test_the_fallback_takes_any_text(kind: str, joint: int, detail: str) -> None:
    """An older log's text, whatever it says: a record, never an exception."""
    ev = events.from_text(0.5, 500, kind, joint, detail)
    assert isinstance(ev, Event) and (ev.t, ev.tick) == (0.5, 500)


def test_the_older_logs_texts() -> None:
    """Texts as rt-ctrl wrote them before typed events."""
    cases = {
        ("shift_start", 0, "s=0.0123 omega=0.05 window=2"): events.Shift(1.0, 1000, 0, 2, 0.0123, 0.05, True),
        ("singularity_end", 1, "s=-0.2 omega=0.2 psi=0.9"): events.Singularity(1.0, 1000, 1, -0.2, 0.2, 0.9, False),
        ("overrun", -1, "skipped to tick 1003; 2 skipped so far"): events.Overrun(1.0, 1000, 1003, 2),
        ("bus_counters", -1, "acc=999 gaps=1 corrupt=0 stale=3 bus_errors=2"):
            events.BusCounters(1.0, 1000, "controller", accepted=999, seq_gaps=1, stale=3, bus_errors=2),
        ("bus_counters", -1, "acc=10 gaps=0 corrupt=0 incomplete=3 orphan=2 ts_fallback=1 weird=4"):  # CAN's, and one
            events.BusCounters(1.0, 1000, "controller", accepted=10, incomplete=3, orphan=2, ts_fallback=1,  # unknown
                               extra="weird=4"),
        ("loop_summary", -1, "ticks=290"):  # an older summary without the other counts: unknown, not 0
            events.LoopSummary(1.0, 1000, -1, -1, -1, -1, 290, 0),
        ("producer_stale", -1, "producer pid 42 made no progress for 1.5 s; log ends here"):
            events.ProducerEnd(1.0, 1000, 42, True, 1.5),
        ("fault", -1, "state timeout: no new state for 21 ms"):
            events.Fault(1.0, 1000, events.CAUSE_STATE_TIMEOUT, "state timeout: no new state for 21 ms"),
        ("xi_spike", 1, "xi=1.02"): events.Note(1.0, 1000, "xi_spike", 1, "xi=1.02"),
    }
    for (kind, joint, detail), want in cases.items():
        assert events.from_text(1.0, 1000, kind, joint, detail) == want, detail


def test_decode_refuses_what_is_not_a_record() -> None:
    data = events.encode(events.Overrun(1.0, 1000, 1002, 1))
    with pytest.raises(ValueError, match="unknown event topic"):
        events.decode("/event/no_such", data)
    with pytest.raises(ValueError, match="undecodable"):
        events.decode("overrun", b"\xff\xff\xff")
    with pytest.raises(ValueError, match="t must be finite"):
        events.decode("overrun", events.encode(events.Overrun(-1.0, 0)))
    with pytest.raises(ValueError, match="tick"):
        events.decode("overrun", events.encode(events.Overrun(0.0, -5)))


@SETTINGS
@given(st.text(min_size=1, max_size=600), st.integers(40, 480))
def test_encode_within_cuts_the_longest_text_at_a_character(message: str, limit: int) -> None:
    ev = events.Fault(1.0, 1000, events.CAUSE_PLANT, message)
    rec, data = events.encode_within(ev, limit)
    assert len(data) <= limit and events.decode("fault", data) == rec
    if len(events.encode(ev)) <= limit:
        assert rec == ev
    else:
        assert rec.cause == ev.cause and (rec.message == "" or rec.message.endswith(events.ELLIPSIS))
        assert message.startswith(rec.message.removesuffix(events.ELLIPSIS))
        assert len(rec.message.encode()) > len(message.encode()) - (len(events.encode(ev)) - limit) - 8


def test_encode_within_refuses_numbers_that_cannot_fit() -> None:
    with pytest.raises(ValueError, match="does not fit"):
        events.encode_within(events.BusCounters.of(1.0, 1000, {"accepted": 2**62}), 8)


def test_a_hostile_text_frame_is_refused_or_bounded_never_raised_otherwise() -> None:
    """A text-only event frame (an older publisher's) with a time no record holds is a ValueError (counted by the
    receiver); numbers beyond sint64 are clamped or dropped, so the record always encodes again."""
    for t, tick in ((math.nan, 0), (-1.0, 0), (math.inf, 0), (0.0, 2**63), (0.0, 2**64 - 1)):  # tick: fixed64
        with pytest.raises(ValueError, match="t must be finite"):
            schema.decode_event(_text_frame(t, tick, "fault", "x"))
    huge = "9" * 25
    for kind, detail in (("loop_summary", f"ticks={huge} overruns=-{huge}"), ("overrun", f"skipped to tick {huge}; "
                         f"{huge} skipped so far"), ("bus_counters", f"acc={huge} weird={huge}"),
                         ("divergence", f"reason=ratio |s|/omega=1 > 2 for 3 ms ({huge} ticks)")):
        ev = events.from_text(1.0, 1, kind, -1, detail)
        assert events.decode(events.topic(ev), events.encode(ev)) == ev, detail
    surrogate = events.Fault(1.0, 1, events.CAUSE_BUS, "OSError: bad name \udcff")
    assert events.decode("/event/fault", events.encode(surrogate)).message == "OSError: bad name ?"


def _text_frame(t: float, tick: int, kind: str, detail: str) -> bytes:
    """An rtctrl.Event with text only (what a publisher wrote before typed events), built field by field."""
    msg = schema.event_class()()
    msg.t, msg.kind, msg.detail, msg.joint = t, kind, detail, -1
    msg.tick = tick
    return msg.SerializeToString()
