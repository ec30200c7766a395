"""Property-based fuzzing of the frame codec on both ends of the link (hypothesis, deterministic).

Frames are built field by field (any magic, version, kind, joint count, flags, run id, seq, stamp,
ref_seq, t and payload bits, a valid or broken CRC, truncated, extended or bit-flipped, or plain
random bytes) and fed to the controller's state receiver and the plant's command receiver. Each is
compared with an independent model of the documented rules (docs/wire-format.md): the receiver
never raises, accepts exactly what the model accepts (so never an implausible, foreign or
out-of-window frame), names the model's rejection kind, counts every frame in exactly one counter,
and leaves the message untouched unless it accepts. The encoders get hostile message fields.
"""

from __future__ import annotations

import math
import struct
import zlib
from typing import Any

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rt_link import codec as wire
from rt_link.base import CmdMsg, Counters, FramePolicy, StateMsg
from rt_link.codec import CmdCodec, FrameChecker, Receiver, StateCodec
from rt_link.inproc import inproc_pair

FUZZ = settings(derandomize=True, database=None, deadline=None, max_examples=120,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
FUZZ_SMALL = settings(FUZZ, max_examples=50)
N = 2
RUN_ID = 0x5EED_0000_0000_0009
POLICY = FramePolicy(run_id=RUN_ID, max_seq_jump=50, max_abs_q=4.0, max_abs_dq=40.0, max_abs_tau=300.0)
DBL_MAX = 1.7976931348623157e308
SIDES = {  # receiving side -> (kind, magic, codec class, message class, payload bounds per group)
    "controller": (wire.KIND_STATE, wire.MAGIC_STATE, StateCodec, StateMsg, (POLICY.max_abs_q, POLICY.max_abs_dq)),
    "plant": (wire.KIND_CMD, wire.MAGIC_CMD, CmdCodec, CmdMsg, (POLICY.max_abs_tau,)),
}

U64_EDGES = [0, 1, 2, 49, 50, 51, 1000, 2**32, 2**53 + 1, 2**63 - 1, 2**63, 2**63 + 1, wire.U64_MAX - 1, wire.U64_MAX]
FLOAT_EDGES = [0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308, 1.0, -1.0, 4.0, -4.0, 40.0, 300.0,
               math.nextafter(4.0, math.inf), math.nextafter(40.0, math.inf), math.nextafter(300.0, math.inf),
               -math.nextafter(300.0, math.inf), 1e300, -1e300, DBL_MAX, -DBL_MAX, math.inf, -math.inf, math.nan]


def _f64(bits: int) -> float:
    return struct.unpack("<d", bits.to_bytes(8, "little"))[0]


u64 = st.one_of(st.sampled_from(U64_EDGES), st.integers(0, 120), st.integers(0, wire.U64_MAX))
RESYNC = 1_000_000  # the fuzzed receivers' resync_ns
gap_ns = st.sampled_from([0, 0, 0, 1_000, 100_000, RESYNC, RESYNC + 1, 3 * RESYNC, 10**12])  # receiver time steps
f64 = st.one_of(st.sampled_from(FLOAT_EDGES), st.floats(-5.0, 5.0),
                st.integers(0, wire.U64_MAX).map(_f64))  # every bit pattern: signalling NaNs, denormals, ...


def crc_ok(frame: bytes) -> bool:
    return zlib.crc32(frame) == wire.CRC_RESIDUE


def with_crc(body: bytes) -> bytes:
    return body + zlib.crc32(body).to_bytes(4, "little")


@st.composite
def frames(draw: Any, side: str) -> bytes:
    """A frame for `side` built field by field, mostly close to valid so the deep checks are reached."""
    kind, magic, _, _, _ = SIDES[side]
    other = "plant" if side == "controller" else "controller"
    other_kind, other_magic = SIDES[other][:2]
    shape = draw(st.sampled_from(["valid"] * 10 + ["random", "prefixed", "other_kind"]))
    if shape == "random":
        return draw(st.binary(max_size=200))
    if shape == "prefixed":  # our magic and version, then anything
        return magic + bytes([wire.VERSION]) + draw(st.binary(max_size=120))
    n = draw(st.sampled_from([N] * 12 + [0, 1, 3, 255]))
    m = (2 if (kind if shape == "valid" else other_kind) == wire.KIND_STATE else 1) * n
    payload = draw(st.lists(f64, min_size=m, max_size=m)) if m <= 16 else [0.0] * m
    body = wire.HEADER.pack(
        magic if shape == "valid" else other_magic,
        draw(st.sampled_from([wire.VERSION] * 12 + [0, 1, 3, 255])),
        kind if shape == "valid" else other_kind,
        n,
        draw(st.integers(0, 255)),
        draw(st.sampled_from([RUN_ID] * 12 + [0, RUN_ID + 1, RUN_ID ^ (1 << 63), wire.U64_MAX])),
        draw(u64), draw(u64), draw(u64), draw(f64),
    ) + struct.pack(f"<{m}d", *payload)
    frame = with_crc(body)
    mutation = draw(st.sampled_from(["none"] * 10 + ["truncate", "extend", "flip", "flip_recrc", "bad_crc"]))
    if mutation == "truncate":
        frame = frame[: draw(st.integers(0, len(frame) - 1))]
    elif mutation == "extend":
        frame = frame + draw(st.binary(min_size=1, max_size=40))
    elif mutation in ("flip", "flip_recrc"):
        raw = bytearray(frame)
        bit = draw(st.integers(0, 8 * (len(raw) - (4 if mutation == "flip_recrc" else 0)) - 1))
        raw[bit // 8] ^= 1 << (bit % 8)
        frame = with_crc(bytes(raw[:-4])) if mutation == "flip_recrc" else bytes(raw)
    elif mutation == "bad_crc":
        frame = frame[:-4] + (int.from_bytes(frame[-4:], "little") ^ 0xFFFFFFFF).to_bytes(4, "little")
    return frame


class Model:
    """The documented receive rules, written independently of the codec."""

    def __init__(self, side: str, n: int = N, policy: FramePolicy = POLICY) -> None:
        self.kind, self.magic, _, _, self.bounds = SIDES[side]
        self.n, self.policy = n, policy
        self.size = wire.frame_size(self.kind, n)
        self.rules = RulesModel(policy.max_seq_jump, None, RESYNC)

    def structural(self, f: bytes) -> tuple[str | None, dict[str, Any]]:
        if len(f) != self.size:
            if len(f) < 4 or f[:4] != self.magic:
                return wire.FOREIGN, {}
            if len(f) < 8:
                return "short", {}
            if f[4] != wire.VERSION:
                return "version", {}
            nb = f[6]
            if nb != self.n and f[5] == self.kind and len(f) == wire.frame_size(self.kind, nb) and crc_ok(f):
                return (wire.FOREIGN if int.from_bytes(f[8:16], "little") != self.policy.run_id else "joints"), {}
            return "short", {}
        if not crc_ok(f):
            return "corrupt", {}
        magic, version, kind, n, flags, run_id, seq, stamp, ref, t = wire.HEADER.unpack_from(f)
        if magic != self.magic or kind != self.kind:
            return "corrupt", {}
        if version != wire.VERSION:
            return "version", {}
        if run_id != self.policy.run_id:
            return wire.FOREIGN, {}
        if n != self.n:
            return "joints", {}
        vals = struct.unpack_from(f"<{(self.size - 52) // 8}d", f, 48)
        if not math.isfinite(t) or not all(math.isfinite(v) for v in vals):
            return "nonfinite", {}
        groups = [vals[i * self.n:(i + 1) * self.n] for i in range(len(self.bounds))]
        if any(abs(v) > b for g, b in zip(groups, self.bounds) for v in g):
            return "implausible", {}
        return None, dict(seq=seq, stamp_ns=stamp, ref=-1 if flags & wire.FLAG_NO_REF else ref, t=t,
                          flags=flags & 0x7F, groups=groups)

    def feed(self, f: bytes, now: int = 0) -> tuple[str | None, dict[str, Any]]:
        why, fields = self.structural(f)
        if why is None:
            why = self.rules.feed(fields["seq"], fields["stamp_ns"], now)
        return why, fields


class RulesModel:
    """The documented sequence and age rules (docs/wire-format.md), written independently of FrameChecker."""

    def __init__(self, max_jump: int, stale: int | None, resync: int) -> None:
        self.max_jump, self.stale, self.resync = max_jump, stale, resync
        self.last: int | None = None  # last accepted seq
        self.last_t = 0  # when it was accepted
        self.base: int | None = None  # lowest now - stamp of the accepted frames
        self.cand: tuple[int, int, int, bool] | None = None  # seq, now - stamp, now, ahead
        self.resyncs = 0

    def lowered(self, d: int) -> int:
        """The base after an accepted frame with now - stamp = d: down by at most stale // 8."""
        assert self.stale is not None and self.base is not None
        return max(min(self.base, d), self.base - self.stale // 8)

    def feed(self, seq: int, stamp: int, now: int) -> str | None:
        d = now - stamp
        ahead = False
        if self.stale is not None and self.base is not None:
            if d > self.base + self.stale:
                return "stale"
            ahead = d < self.base - self.stale
        if not ahead:
            fits = seq < wire.FIRST_SEQ_LIMIT if self.last is None else 1 <= seq - self.last <= self.max_jump
            if fits:
                if self.stale is not None:
                    self.base = d if self.base is None else self.lowered(d)
                self.last, self.last_t, self.cand = seq, now, None
                return None
            if seq == self.last:
                return "repeated"
        why = "stale" if ahead else "out_of_order" if self.last is not None and seq < self.last else "seq_jump"
        if self.last is not None and now - self.last_t > self.resync and seq < wire.FIRST_SEQ_LIMIT:
            c = self.cand
            if (c is not None and now - c[2] <= self.resync and 1 <= seq - c[0] <= self.max_jump
                    and (self.stale is None or abs(d - c[1]) <= self.stale)):
                if self.stale is not None:
                    self.base = min(d, c[1]) if ahead or c[3] else self.lowered(min(d, c[1]))
                self.last, self.last_t, self.cand = seq, now, None
                self.resyncs += 1
                return None
            self.cand = (seq, d, now, ahead)
        return why


def snapshot(msg: StateMsg | CmdMsg) -> tuple:
    arrays = (msg.q, msg.dq) if isinstance(msg, StateMsg) else (msg.tau,)
    ref = msg.cmd_seq if isinstance(msg, StateMsg) else msg.state_seq
    return tuple(a.tobytes() for a in arrays) + (msg.seq, msg.stamp_ns, ref, msg.t, msg.flags)


def one_counter_moved(before: dict[str, int], after: dict[str, int], accepted: bool) -> str:
    """The one counter (other than seq_gaps, and resyncs that goes with an accepted re-anchor) that moved, by 1."""
    moved = {k: after[k] - before[k] for k in after if k not in ("seq_gaps", "resyncs") and after[k] != before[k]}
    if after.get("resyncs", 0) != before.get("resyncs", 0):
        assert accepted and after["resyncs"] - before["resyncs"] == 1 and moved.get("accepted") == 1
    assert len(moved) == 1 and next(iter(moved.values())) == 1, moved
    if not accepted:
        assert after["seq_gaps"] == before["seq_gaps"]
    return next(iter(moved))


def check_feed(rx: Receiver, model: Model, out: StateMsg | CmdMsg, f: bytes, now: int = 0) -> None:
    before, snap = rx.counters.as_dict(), snapshot(out)
    rx.checker.now = lambda: now
    accepted = rx.feed(f, out)  # never raises
    want, fields = model.feed(f, now)
    assert accepted == (want is None), (want, f.hex())
    moved = one_counter_moved(before, rx.counters.as_dict(), accepted)
    assert moved == ("accepted" if accepted else want), (moved, want, f.hex())
    if not accepted:
        assert snapshot(out) == snap
        return
    arrays = (out.q, out.dq) if isinstance(out, StateMsg) else (out.tau,)
    for a, g in zip(arrays, fields["groups"]):
        assert a.tobytes() == struct.pack(f"<{len(g)}d", *g)
    ref = out.cmd_seq if isinstance(out, StateMsg) else out.state_seq
    assert (out.seq, out.stamp_ns, ref, out.flags) == (fields["seq"], fields["stamp_ns"], fields["ref"],
                                                       fields["flags"])
    assert out.t == fields["t"] or (out.t == 0.0 and fields["t"] == 0.0)
    for a, b in zip(arrays, model.bounds):  # what the node gets is always finite and bounded
        assert np.isfinite(a).all() and (np.abs(a) <= b).all()


def run_stream(side: str, stream: list[bytes], gaps: list[int] | None = None) -> Counters:
    """Feed the stream to a receiver and the model; gaps[i]: receiver time (ns) before frame i (default 0)."""
    _, _, codec_cls, msg_cls, _ = SIDES[side]
    rx = Receiver(codec_cls(N, POLICY), FrameChecker(N, None, policy=POLICY, resync_ns=RESYNC))
    model, out = Model(side), msg_cls(N)
    now = 10**15
    for i, f in enumerate(stream):
        now += gaps[i % len(gaps)] if gaps else 0
        check_feed(rx, model, out, f, now)
    c = rx.counters
    assert c.accepted + c.total_rejected() + c.foreign == len(stream) == c.frames()
    assert rx.checker.resyncs == model.rules.resyncs
    return c


# -- the receivers, frame by frame and in streams ------------------------------------------------------


@FUZZ
@given(st.lists(frames("controller"), min_size=1, max_size=10), st.lists(gap_ns, min_size=1, max_size=10))
def test_controller_state_receiver_matches_the_rules(stream: list[bytes], gaps: list[int]) -> None:
    run_stream("controller", stream, gaps)


@FUZZ
@given(st.lists(frames("plant"), min_size=1, max_size=10), st.lists(gap_ns, min_size=1, max_size=10))
def test_plant_command_receiver_matches_the_rules(stream: list[bytes], gaps: list[int]) -> None:
    run_stream("plant", stream, gaps)


@FUZZ
@given(side=st.sampled_from(sorted(SIDES)), data=st.binary(max_size=300))
def test_random_bytes_are_never_accepted(side: str, data: bytes) -> None:
    c = run_stream(side, [data, data[:50], data + data, b"\0" * len(data)])
    assert c.accepted == 0


@FUZZ
@given(side=st.sampled_from(sorted(SIDES)), seqs=st.lists(u64, min_size=1, max_size=30),
       gaps=st.lists(gap_ns, min_size=1, max_size=30))
def test_sequence_window_on_valid_frames(side: str, seqs: list[int], gaps: list[int]) -> None:
    # valid frames with extreme and near seqs: accepted exactly per the window, a jump only after a silence
    kind, magic, codec_cls, msg_cls, _ = SIDES[side]
    tx = codec_cls(N, POLICY)
    msg = msg_cls(N)
    stream = []
    for s in seqs:
        msg.seq = s
        stream.append(bytes(tx.encode(msg)))
    c = run_stream(side, stream, gaps)
    assert c.rejected["seq_jump"] + c.rejected["repeated"] + c.rejected["out_of_order"] + c.accepted == len(seqs)


@FUZZ
@given(seq=u64, stamp=u64, stamp2=u64, now=st.sampled_from([0, 10**12, 2**63 - 1, wire.U64_MAX]),
       stale=st.sampled_from([None, 0, 5_000_000]))
def test_checker_stale_window_at_the_extremes(seq: int, stamp: int, stamp2: int, now: int,
                                              stale: int | None) -> None:
    ck = FrameChecker(N, stale, policy=POLICY)
    why = ck.check(seq, stamp, now)
    if seq >= wire.FIRST_SEQ_LIMIT:  # the first frame is not age-checked: it sets the clock pairing
        assert why == "seq_jump" and ck.last_seq == -1 and ck.base_ns is None
        return
    assert why is None and ck.last_seq == seq
    why = ck.check(seq + 1, stamp2, now)
    if stale is not None and abs((now - stamp2) - (now - stamp)) > stale:
        assert why == "stale" and ck.last_seq == seq
    else:
        assert why is None and ck.last_seq == seq + 1
    assert ck.counters.frames() == 2


OFFSETS = [0, 5 * 3600 * 10**9, -5 * 3600 * 10**9, 10**6]  # clock offsets between the hosts
STALE = 5_000_000
DELTAS = [0, 1, 40_000, STALE // 8, STALE // 8 + 1, STALE, STALE + 1, -STALE, -STALE - 1, 3 * STALE, -3 * STALE,
          10**12, -(10**12)]


@FUZZ
@given(offset=st.sampled_from(OFFSETS),
       items=st.lists(st.tuples(st.one_of(st.sampled_from([0, 1, 2, 49, 50, 51, 120, 2**63, wire.U64_MAX]),
                                          st.integers(0, 200)),
                                st.one_of(st.sampled_from(DELTAS), st.integers(-2 * STALE, 2 * STALE)),
                                gap_ns), min_size=1, max_size=40))
def test_checker_sequence_and_age_rules_against_the_model(offset: int, items: list[tuple[int, int, int]]) -> None:
    # seq, transit (added to the hosts' clock offset) and receiver time step per frame, against the model
    ck = FrameChecker(N, STALE, policy=POLICY, resync_ns=RESYNC)
    model = RulesModel(POLICY.max_seq_jump, STALE, RESYNC)
    now = 10**18
    for seq, delta, gap in items:
        now += gap
        stamp = now - offset - delta
        before = ck.counters.as_dict()
        why = ck.check(seq, stamp, now)
        assert why == model.feed(seq, stamp, now), (seq, delta, gap)
        moved = one_counter_moved(before, ck.counters.as_dict(), why is None)
        assert moved == ("accepted" if why is None else why)
        assert ck.base_ns == model.base and ck.resyncs == model.resyncs
        assert ck.last_seq == (-1 if model.last is None else model.last)
        assert ck.last_seq < wire.FIRST_SEQ_LIMIT


@FUZZ_SMALL
@given(st.lists(st.tuples(st.sampled_from(["controller", "plant"]), frames("controller"), frames("plant")),
                min_size=1, max_size=6))
def test_inproc_ports_count_every_frame_on_both_ends(items: list[tuple[str, bytes, bytes]]) -> None:
    ctrl, plant = inproc_pair(N, POLICY, now=lambda: 0)  # no silence: the receivers' time stands still
    models = {"controller": Model("controller"), "plant": Model("plant")}
    outs = {"controller": StateMsg(N), "plant": CmdMsg(N)}
    fed = {"controller": 0, "plant": 0}
    for which, sf, cf in items:
        port, f = (ctrl, sf) if which == "controller" else (plant, cf)
        port.inject(f)
        got = port.poll_state(outs[which]) if which == "controller" else port.poll_cmd(outs[which])
        want, _ = models[which].feed(f)
        assert got == (want is None)
        fed[which] += 1
    assert ctrl.counters.frames() == fed["controller"] and plant.counters.frames() == fed["plant"]


# -- the encoders with hostile message fields ------------------------------------------------------------

any_int = st.one_of(st.sampled_from([-1, -(2**63), 2**63 - 1, 2**64 - 1, 2**64, -(2**64), 10**40, -(10**40)]),
                    st.integers(-(2**70), 2**70))
any_field = st.one_of(any_int, st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([None, "7", True]))


def clamp(v: Any, lo: int, hi: int) -> int:
    """The documented clamp of an integer field (model)."""
    if isinstance(v, int) or (isinstance(v, float) and math.isfinite(v)):
        i = int(v)
    elif isinstance(v, float) and not math.isnan(v):
        i = hi if v > 0 else lo
    else:
        return lo
    return min(max(i, lo), hi)


@FUZZ
@given(side=st.sampled_from(sorted(SIDES)), seq=any_field, stamp=any_field, ref=any_field,
       flags=st.one_of(any_int, st.sampled_from([None, 1.5])), t=st.one_of(f64, any_int),
       payload=st.one_of(st.lists(f64, min_size=2 * N, max_size=2 * N), st.sampled_from(["short", "text"])))
def test_encoders_never_raise_and_clamp_as_documented(side: str, seq: Any, stamp: Any, ref: Any, flags: Any,
                                                       t: Any, payload: Any) -> None:
    kind, _, codec_cls, msg_cls, bounds = SIDES[side]
    msg = msg_cls(N)
    arrays = ("q", "dq") if kind == wire.KIND_STATE else ("tau",)
    for i, name in enumerate(arrays):
        if payload == "short":
            setattr(msg, name, np.zeros(N + 1))
        elif payload == "text":
            setattr(msg, name, ["x"] * N)
        else:
            getattr(msg, name)[:] = payload[i * N:(i + 1) * N]
    msg.seq, msg.stamp_ns, msg.flags, msg.t = seq, stamp, flags, t
    setattr(msg, "cmd_seq" if kind == wire.KIND_STATE else "state_seq", ref)
    tx = codec_cls(N, POLICY)
    frame = bytes(tx.encode(msg))  # never raises
    assert len(frame) == tx.size and crc_ok(frame)
    why, fields = Model(side).structural(frame)
    try:
        tf = float(t)
    except OverflowError:
        tf = math.inf
    vals = [] if isinstance(payload, str) else payload[: N * len(arrays)]
    if isinstance(payload, str) or not math.isfinite(tf) or not all(math.isfinite(v) for v in vals):
        assert why == "nonfinite"
        return
    if any(abs(v) > bounds[i // N] for i, v in enumerate(vals)):
        assert why == "implausible"
        return
    assert why is None
    assert fields["seq"] == clamp(seq, 0, wire.U64_MAX) and fields["stamp_ns"] == clamp(stamp, 0, wire.U64_MAX)
    assert fields["ref"] == clamp(ref, -1, wire.U64_MAX)
    fl = int(flags) if isinstance(flags, int) or (isinstance(flags, float) and math.isfinite(flags)) else 0
    assert fields["flags"] == fl & 0x7F


@FUZZ
@given(seq=u64)
def test_the_controller_answers_any_state_it_decodes(seq: int) -> None:
    # a state's seq, whatever it is, goes back out in the command's ref_seq unchanged (issue 9: 2**64 - 1)
    st_tx, cmd_tx = StateCodec(N, POLICY), CmdCodec(N, POLICY)
    s = StateMsg(N)
    s.seq = seq
    st_rx, out = StateCodec(N, POLICY), StateMsg(N)
    assert st_rx.decode_into(bytes(st_tx.encode(s)), out) is None and out.seq == seq
    cmd = CmdMsg(N)
    cmd.seq, cmd.state_seq = 0, out.seq
    got = CmdMsg(N)
    assert CmdCodec(N, POLICY).decode_into(bytes(cmd_tx.encode(cmd)), got) is None
    assert got.state_seq == seq and cmd_tx.tx_fixed == 0
