"""Frame codec, frame checker and the in-process link."""

from __future__ import annotations

import struct
import threading
import time
import tracemalloc
import zlib

import numpy as np
import pytest
from _sim_clock import SimTime

from rt_link.base import REJECT_KINDS, CmdMsg, FramePolicy, StateMsg
from rt_link.codec import (
    CRC_RESIDUE,
    FIRST_SEQ_LIMIT,
    FLAG_NO_REF,
    FOREIGN,
    HEADER_SIZE,
    KIND_CMD,
    KIND_STATE,
    MAGIC_CMD,
    MAGIC_STATE,
    U64_MAX,
    VERSION,
    CmdCodec,
    FrameChecker,
    Receiver,
    StateCodec,
    frame_size,
)
from rt_link.inproc import inproc_pair

DBL_MAX = 1.7976931348623157e308
MS = 1_000_000
# Bounds at DBL_MAX: only finiteness is checked (to test the codec over the whole float64 range).
ANY = FramePolicy(max_abs_q=float("inf"), max_abs_dq=float("inf"), max_abs_tau=float("inf"))


def state_msg(n: int, seq: int = 1, seed: int = 0, wide: bool = False) -> StateMsg:
    """A state with plausible values, or (wide) values spread over the whole float64 range."""
    rng = np.random.default_rng(seed)
    m = StateMsg(n)
    m.q[:] = rng.standard_normal(n) * (10.0 ** rng.integers(-200, 200, n) if wide else 1.0)
    m.dq[:] = rng.standard_normal(n)
    m.seq, m.stamp_ns, m.cmd_seq, m.t, m.flags = seq, time.monotonic_ns(), seq - 1, seq * 1e-3, 5
    return m


def cmd_msg(n: int, seq: int = 1, seed: int = 0) -> CmdMsg:
    rng = np.random.default_rng(seed)
    m = CmdMsg(n)
    m.tau[:] = rng.standard_normal(n) * 1e3
    m.seq, m.stamp_ns, m.state_seq, m.t, m.flags = seq, time.monotonic_ns(), -1, seq * 1e-3, 1
    return m


def with_crc(body: bytes | bytearray) -> bytes:
    """Replace the last 4 bytes by the CRC of the rest."""
    body = bytes(body[:-4])
    return body + zlib.crc32(body).to_bytes(4, "little")


# -- layout and round trips -------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 7])
def test_round_trip_state(n: int) -> None:
    codec = StateCodec(n, ANY)
    m = state_msg(n, seq=2**40 + 3, wide=True)
    frame = bytes(codec.encode(m))
    assert len(frame) == frame_size(KIND_STATE, n) == 52 + 16 * n == codec.size
    out = StateMsg(n)
    assert StateCodec(n, ANY).decode_into(frame, out) is None
    assert out.q.tobytes() == m.q.tobytes() and out.dq.tobytes() == m.dq.tobytes()
    assert (out.seq, out.stamp_ns, out.cmd_seq, out.t, out.flags) == (m.seq, m.stamp_ns, m.cmd_seq, m.t, m.flags)


@pytest.mark.parametrize("n", [1, 2, 7])
def test_round_trip_cmd(n: int) -> None:
    codec = CmdCodec(n)
    m = cmd_msg(n, seq=9)
    frame = bytes(codec.encode(m))
    assert len(frame) == frame_size(KIND_CMD, n) == 52 + 8 * n
    out = CmdMsg(n)
    assert CmdCodec(n).decode_into(frame, out) is None
    assert out.tau.tobytes() == m.tau.tobytes()
    assert (out.seq, out.stamp_ns, out.state_seq, out.t, out.flags) == (9, m.stamp_ns, -1, m.t, 1)


def test_layout_matches_the_documented_offsets() -> None:
    pol = FramePolicy(run_id=0x1122334455667788)
    m = state_msg(2, seq=0x0102030405060708)
    frame = bytes(StateCodec(2, pol).encode(m))
    assert len(frame) == 84 and HEADER_SIZE == 48
    assert frame[0:4] == MAGIC_STATE and frame[4] == VERSION == 2 and frame[5] == KIND_STATE and frame[6] == 2
    assert frame[7] == m.flags  # a ref_seq is present: bit 7 clear
    assert struct.unpack_from("<QQQQd", frame, 8) == (pol.run_id, m.seq, m.stamp_ns, m.cmd_seq, m.t)
    assert struct.unpack_from("<4d", frame, HEADER_SIZE) == (*m.q, *m.dq)
    assert struct.unpack_from("<I", frame, 80)[0] == zlib.crc32(frame[:80])
    assert zlib.crc32(frame) == CRC_RESIDUE
    c = bytes(CmdCodec(2, pol).encode(cmd_msg(2)))  # state_seq -1: nothing answered
    assert c[0:4] == MAGIC_CMD and c[5] == KIND_CMD and len(c) == 68
    assert c[7] == 1 | FLAG_NO_REF and struct.unpack_from("<Q", c, 32)[0] == 0


def test_ref_seq_carries_every_u64_and_none() -> None:
    # the controller answers whatever state seq it decoded: 2**64 - 1 must go back out unchanged
    for ref in (-1, 0, 1, 2**63 - 1, 2**63, U64_MAX):
        m = cmd_msg(2)
        m.state_seq = ref
        out = CmdMsg(2)
        assert CmdCodec(2).decode_into(bytes(CmdCodec(2).encode(m)), out) is None
        assert out.state_seq == ref
        s = state_msg(2)
        s.cmd_seq = ref
        so = StateMsg(2)
        assert StateCodec(2).decode_into(bytes(StateCodec(2).encode(s)), so) is None
        assert so.cmd_seq == ref


def test_encoders_clamp_fields_the_wire_cannot_carry_and_never_raise() -> None:
    for n in (0, 256):
        with pytest.raises(ValueError):
            StateCodec(n)  # construction with a bad joint count is the caller's error
    sc, out = StateCodec(2, ANY), StateMsg(2)
    m = StateMsg(2)  # seq -1 (nothing sent yet) -> 0
    assert sc.decode_into(bytes(sc.encode(m)), out) is None and out.seq == 0 and sc.tx_fixed == 1
    cases = [  # field, value, what the receiver gets
        ("seq", 2**64, U64_MAX), ("seq", 10**30, U64_MAX), ("seq", -(10**30), 0), ("seq", 7.9, 7),
        ("seq", float("inf"), U64_MAX), ("seq", float("nan"), 0), ("stamp_ns", -5, 0), ("stamp_ns", 2**70, U64_MAX),
        ("cmd_seq", 2**64, U64_MAX), ("cmd_seq", -(2**70), -1), ("flags", 256 | 5, 5), ("flags", -1, 0x7F),
        ("flags", 0x80, 0), ("t", 10**400, float("inf")),
    ]
    for field, value, got in cases:
        m = state_msg(2, seq=3)
        setattr(m, field, value)
        frame = bytes(StateCodec(2, ANY).encode(m))  # no exception, whatever the value
        why = StateCodec(2, ANY).decode_into(frame, out)
        if field == "t":
            assert why == "nonfinite"  # t = inf is sent and refused by the receiver
            continue
        assert why is None, (field, value)
        assert getattr(out, field) == got, (field, value)
    # a payload that is not n float64 values goes out as NaN: every receiver refuses it
    m = state_msg(2)
    m.q = np.zeros(5)
    cc = StateCodec(2)
    assert StateCodec(2).check(bytes(cc.encode(m))) == "nonfinite" and cc.tx_fixed == 1
    mc = cmd_msg(2)
    mc.tau = ["a", "b"]  # type: ignore[assignment]
    assert CmdCodec(2).check(bytes(CmdCodec(2).encode(mc))) == "nonfinite"
    mc = cmd_msg(2)
    mc.tau[0] = np.inf
    mc.seq, mc.t = -3, None  # type: ignore[assignment]
    assert CmdCodec(2).check(bytes(CmdCodec(2).encode(mc))) == "nonfinite"


# -- rejection kinds --------------------------------------------------------------------------


def test_every_flipped_bit_is_corrupt() -> None:
    frame = bytes(StateCodec(2).encode(state_msg(2)))
    codec, out = StateCodec(2), StateMsg(2)
    for bit in range(8 * len(frame)):  # header, payload and CRC
        raw = bytearray(frame)
        raw[bit // 8] ^= 1 << (bit % 8)
        assert codec.decode_into(bytes(raw), out) == "corrupt", bit
    assert out.seq == -1  # nothing was loaded


def test_short_long_and_foreign() -> None:
    codec = StateCodec(2)
    frame = bytes(StateCodec(2).encode(state_msg(2)))
    for k in (4, 7, 8, 47, 48, len(frame) - 1):
        assert codec.check(frame[:k]) == "short", k
    assert codec.check(frame + b"\0") == "short"
    assert codec.check(frame + bytes(16 * 2**20)) == "short"  # 16 MB: classified from its first bytes
    assert codec.check(b"") == FOREIGN
    assert codec.check(b"RTC") == FOREIGN
    assert codec.check(b"GET / HTTP/1.1\r\n\r\n") == FOREIGN
    assert codec.check(bytes(CmdCodec(2).encode(cmd_msg(2)))) == FOREIGN  # a command on the state key
    assert codec.check(None) == FOREIGN  # type: ignore[arg-type]  # not even bytes: still no exception
    assert codec.check(memoryview(frame)) is None
    # our length but not our magic: corrupt
    assert codec.check(b"XXXX" + frame[4:]) == "corrupt"
    assert codec.check(bytes(len(frame))) == "corrupt"
    # a command frame with the same length as a 1-joint state frame
    assert StateCodec(1).check(bytes(CmdCodec(2).encode(cmd_msg(2)))) == "corrupt"


def test_version_joints_kind_nonfinite() -> None:
    codec = StateCodec(2)
    frame = bytearray(StateCodec(2).encode(state_msg(2)))
    v3 = bytearray(frame)
    v3[4] = 3
    assert codec.check(with_crc(v3)) == "version"
    v3_long = bytearray(frame) + b"\0" * 8  # a future layout of another length
    v3_long[4] = 3
    assert codec.check(with_crc(v3_long)) == "version"
    # a version-1 frame (40-byte header, no run id): refused as "version", whatever its length
    v1 = struct.pack("<4sBBBBQQqd2d2d", MAGIC_STATE, 1, KIND_STATE, 2, 0, 5, 1, -1, 0.0, 0, 0, 0, 0)
    assert codec.check(v1 + zlib.crc32(v1).to_bytes(4, "little")) == "version"
    for other in (1, 3, 7):
        assert codec.check(bytes(StateCodec(other).encode(state_msg(other)))) == "joints"
    # joint count byte lies (same length): still "joints"
    lie = bytearray(frame)
    lie[6] = 3
    assert codec.check(with_crc(lie)) == "joints"
    wrong_kind = bytearray(frame)
    wrong_kind[5] = KIND_CMD
    assert codec.check(with_crc(wrong_kind)) == "corrupt"
    for bad in (np.nan, np.inf, -np.inf):
        for where in ("q", "dq", "t"):
            m = state_msg(2)
            if where == "t":
                m.t = bad
            else:
                getattr(m, where)[1] = bad
            assert codec.check(bytes(StateCodec(2).encode(m))) == "nonfinite", (bad, where)
    mc = cmd_msg(2)
    mc.tau[0] = np.nan
    assert CmdCodec(2).check(bytes(CmdCodec(2).encode(mc))) == "nonfinite"
    big = state_msg(2)
    big.q[:] = [DBL_MAX, -DBL_MAX]
    assert codec.check(bytes(StateCodec(2).encode(big))) == "implausible"
    assert StateCodec(2, ANY).check(bytes(StateCodec(2).encode(big))) is None  # finite: only the bounds refuse it


def test_run_id_mismatch_is_foreign() -> None:
    ours, theirs = FramePolicy(run_id=7), FramePolicy(run_id=8)
    m = state_msg(2)
    rx = Receiver(StateCodec(2, ours), FrameChecker(2, policy=ours))
    out = StateMsg(2)
    assert not rx.feed(bytes(StateCodec(2, theirs).encode(m)), out)
    assert not rx.feed(bytes(StateCodec(2).encode(m)), out)  # run id 0
    assert not rx.feed(bytes(StateCodec(3, theirs).encode(state_msg(3))), out)  # another run and joint count
    assert rx.counters.foreign == 3 and rx.counters.total_rejected() == 0 and out.seq == -1
    assert rx.feed(bytes(StateCodec(2, ours).encode(m)), out) and out.seq == m.seq
    # a command of a stale run on the plant's side
    assert CmdCodec(2, ours).check(bytes(CmdCodec(2, theirs).encode(cmd_msg(2)))) == FOREIGN
    big = FramePolicy(run_id=U64_MAX)
    assert CmdCodec(2, big).check(bytes(CmdCodec(2, big).encode(cmd_msg(2)))) is None
    with pytest.raises(ValueError, match="run_id"):
        FramePolicy(run_id=2**64)


@pytest.mark.parametrize("field,limit", [("q", 2.0), ("dq", 30.0), ("tau", 400.0)])
def test_each_bound_is_implausible_beyond_and_accepted_at_it(field: str, limit: float) -> None:
    pol = FramePolicy(max_abs_q=2.0, max_abs_dq=30.0, max_abs_tau=400.0)
    is_state = field != "tau"
    codec = StateCodec(2, pol) if is_state else CmdCodec(2, pol)
    for value, want in ((limit, None), (-limit, None), (np.nextafter(limit, np.inf), "implausible"),
                        (-np.nextafter(limit, np.inf), "implausible"), (1e300, "implausible"), (5e-324, None)):
        m = state_msg(2) if is_state else cmd_msg(2)
        for arr in ((m.q, m.dq) if is_state else (m.tau,)):
            arr[:] = 0.0
        getattr(m, field)[1] = value
        assert codec.check(bytes(codec.encode(m))) == want, (field, value)
    # an implausible value and a non-finite one in the same frame: "nonfinite" (checked first)
    m = state_msg(2) if is_state else cmd_msg(2)
    getattr(m, field)[0] = 1e300
    (m.dq if is_state else m.tau)[1] = np.nan
    assert codec.check(bytes(codec.encode(m))) == "nonfinite"
    # the bound of one group does not leak into the other: dq may exceed max_abs_q
    if field == "dq":
        m = state_msg(2)
        m.q[:], m.dq[:] = 1.0, 29.0
        assert codec.check(bytes(codec.encode(m))) is None


def test_default_bounds_are_the_policy_defaults() -> None:
    m = state_msg(2)
    m.q[0] = 1000.0
    m.dq[0] = 1e4
    assert StateCodec(2).check(bytes(StateCodec(2).encode(m))) is None
    m.q[0] = 1000.5
    assert StateCodec(2).check(bytes(StateCodec(2).encode(m))) == "implausible"
    c = cmd_msg(2)
    c.tau[:] = [1e6, -1e6]
    assert CmdCodec(2).check(bytes(CmdCodec(2).encode(c))) is None
    c.tau[1] = -2e6
    assert CmdCodec(2).check(bytes(CmdCodec(2).encode(c))) == "implausible"


def test_all_codec_kinds_are_base_kinds() -> None:
    assert {"short", "corrupt", "version", "joints", "nonfinite", "implausible", "seq_jump"} <= set(REJECT_KINDS)


# -- sequence and age ---------------------------------------------------------------------------


def test_checker_sequence_rules() -> None:
    ck = FrameChecker(2, stale_ns=None)
    assert ck.check(0, 0) is None
    assert ck.check(1, 0) is None
    assert ck.check(1, 0) == "repeated"
    assert ck.check(0, 0) == "out_of_order"
    assert ck.check(5, 0) is None  # 2, 3, 4 missing
    assert ck.check(6, 0) is None
    assert ck.check(4, 0) == "out_of_order"
    c = ck.counters
    assert (c.accepted, c.seq_gaps, c.rejected["repeated"], c.rejected["out_of_order"]) == (4, 3, 1, 2)
    ck.reset()
    assert ck.check(0, 0) is None and c.accepted == 5
    ck.reject(FOREIGN)
    ck.reject("short")
    assert c.foreign == 1 and c.rejected["short"] == 1 and c.total_rejected() == 4


def test_seq_jump_is_rejected_and_never_adopted() -> None:
    ck = FrameChecker(2, policy=FramePolicy(max_seq_jump=10))
    c = ck.counters
    assert ck.check(100, 0) is None
    assert ck.check(111, 0) == "seq_jump" and ck.last_seq == 100  # 11 ahead: beyond the window
    assert ck.check(U64_MAX, 0) == "seq_jump" and ck.last_seq == 100
    assert ck.check(101, 0) is None  # the real sender goes on as if nothing happened
    assert ck.check(111, 0) is None and c.seq_gaps == 9  # exactly 10 ahead: inside, a gap of 9
    assert (c.accepted, c.rejected["seq_jump"]) == (3, 2)
    # the default window is bus.max_seq_jump's default
    d = FrameChecker(2)
    assert d.check(0, 0) is None and d.check(1001, 0) == "seq_jump" and d.check(1000, 0) is None


def test_first_frame_sets_the_baseline_below_2_63() -> None:
    ck = FrameChecker(2, policy=FramePolicy(max_seq_jump=10))
    # a sender that started long before us: its first seq is adopted
    assert ck.check(FIRST_SEQ_LIMIT, 0) == "seq_jump" and ck.last_seq == -1
    assert ck.check(U64_MAX, 0) == "seq_jump" and ck.last_seq == -1
    assert ck.check(FIRST_SEQ_LIMIT - 1, 0) is None and ck.last_seq == 2**63 - 1
    ck.reset()
    assert ck.check(123_456_789, 0) is None and ck.check(123_456_790, 0) is None
    assert ck.counters.accepted == 3 and ck.counters.rejected["seq_jump"] == 2 and ck.counters.seq_gaps == 0


def test_codec_seq_extremes_through_the_receiver() -> None:
    # a state with seq 2**64 - 1 decodes (never raises), is refused, and the controller's answer encodes
    rx = Receiver(StateCodec(2), FrameChecker(2))
    out, m = StateMsg(2), state_msg(2)
    m.seq = U64_MAX
    assert not rx.feed(bytes(StateCodec(2).encode(m)), out) and rx.counters.rejected["seq_jump"] == 1
    m.seq = 5
    assert rx.feed(bytes(StateCodec(2).encode(m)), out) and out.seq == 5
    cmd = cmd_msg(2)
    cmd.state_seq = U64_MAX  # what a port that bypassed the checker could hand the loop
    assert CmdCodec(2).check(bytes(CmdCodec(2).encode(cmd))) is None


def test_checker_stale_is_relative_to_the_best_transit() -> None:
    ck = FrameChecker(2, stale_ns=1_000_000)
    now = 10**12
    assert ck.check(1, now - 50_000, now) is None and ck.base_ns == 50_000  # the first frame sets the pairing
    assert ck.check(2, now - 1_050_000, now) is None  # exactly stale_ns later than the best transit: fresh
    assert ck.check(3, now - 1_050_001, now) == "stale"
    assert ck.check(3, now + 950_001, now) == "stale"  # ahead of the pairing by more than stale_ns
    assert ck.check(3, U64_MAX, now) == "stale"
    assert ck.check(3, now + 950_000, now) is None  # exactly stale_ns ahead: fresh, base moves by stale_ns // 8
    assert ck.base_ns == 50_000 - 125_000
    assert ck.check(4, now - 50_000, now) is None and ck.base_ns == -75_000  # base only goes down
    assert ck.counters.rejected["stale"] == 3 and ck.counters.accepted == 4
    ck.reset()
    assert ck.base_ns is None and ck.check(0, 5, now) is None and ck.base_ns == now - 5


def test_checker_clock_is_monotonic_by_default_and_injectable() -> None:
    ck = FrameChecker(2, stale_ns=10**8)
    assert ck.check(0, time.monotonic_ns()) is None  # default now: CLOCK_MONOTONIC
    assert ck.check(1, time.monotonic_ns() - 10**9) == "stale"
    t = [10**15]
    ck = FrameChecker(2, stale_ns=10**6, now=lambda: t[0])
    assert ck.check(0, 10**15 - 7) is None and ck.base_ns == 7
    t[0] += 2 * 10**6  # a frame stamped 2 ms before its receipt is 2 ms later than the first
    assert ck.check(1, 10**15) == "stale"


def test_receiver_loads_only_accepted_frames() -> None:
    rx = Receiver(StateCodec(2), FrameChecker(2, None))
    out = StateMsg(2)
    f5 = bytes(StateCodec(2).encode(state_msg(2, seq=5, seed=1)))
    f4 = bytes(StateCodec(2).encode(state_msg(2, seq=4, seed=2)))
    assert rx.feed(f5, out) and out.seq == 5
    q5 = out.q.copy()
    assert not rx.feed(f4, out) and out.seq == 5 and np.array_equal(out.q, q5)
    assert not rx.feed(f5, out)
    assert not rx.feed(b"junk", out)
    assert rx.counters.as_dict()["out_of_order"] == 1 and rx.counters.rejected["repeated"] == 1
    assert rx.counters.foreign == 1


def test_encode_allocates_nothing() -> None:
    sc, cc = StateCodec(2), CmdCodec(2)
    sm, cm = state_msg(2, seq=2**40), cmd_msg(2)
    rx = Receiver(StateCodec(2), FrameChecker(2, None))
    out = StateMsg(2)
    frame = bytes(sc.encode(sm))

    def encode(k: int) -> None:
        for _ in range(k):
            sc.encode(sm)
            cc.encode(cm)

    bad = state_msg(2, seq=2**41)
    bad.q[0] = 1e9
    rejected = [bytes(sc.encode(bad)), bytes(StateCodec(2, FramePolicy(run_id=3)).encode(sm)), frame[:50],
                bytes(StateCodec(2, ANY).encode(bad))[:-1] + b"\0"]
    sm.seq = 2**42  # a seq jump
    rejected.append(bytes(sc.encode(sm)))

    def decode(k: int) -> None:
        for _ in range(k):
            rx.feed(frame, out)
            for r in rejected:
                rx.feed(r, out)

    encode(100)
    decode(100)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        encode(10000)
        after_encode = tracemalloc.get_traced_memory()[0]
        decode(10000)
        after_10k = tracemalloc.get_traced_memory()[0]
        decode(10000)
        after_20k = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert after_encode == before
    # decoding (accepted and each kind of rejection) keeps nothing per frame: 60,000 more frames, the
    # same memory but for the few int objects the counters and fields hold at the time (< 256 bytes)
    assert abs(after_20k - after_10k) < 256


# -- in-process link ----------------------------------------------------------------------------


def test_inproc_lock_step_in_one_thread() -> None:
    ctrl, plant = inproc_pair(2, stale_ns=10**9)
    assert ctrl.wait_matching() and plant.wait_matching()
    state, cmd = StateMsg(2), CmdMsg(2)
    got_s, got_c = StateMsg(2), CmdMsg(2)
    assert not ctrl.poll_state(got_s) and not plant.poll_cmd(got_c)
    for i in range(100):
        state.seq, state.cmd_seq = i, i - 1
        state.q[:] = [i, -i]
        plant.send_state(state)
        assert ctrl.poll_state(got_s) and got_s.seq == i and got_s.q.tolist() == [i, -i]
        assert not ctrl.poll_state(got_s)  # nothing new
        cmd.seq, cmd.state_seq = i, got_s.seq
        cmd.tau[:] = [0.5 * i, 1.5]
        ctrl.send_cmd(cmd)
        assert plant.poll_cmd(got_c) and got_c.seq == i and got_c.tau.tolist() == [0.5 * i, 1.5]
    assert ctrl.counters.accepted == 100 and plant.counters.accepted == 100
    assert ctrl.counters.total_rejected() == 0 and ctrl.counters.seq_gaps == 0
    # latest value: two sends, one poll -> the newest, one gap
    state.seq = 100
    plant.send_state(state)
    state.seq = 101
    plant.send_state(state)
    assert ctrl.poll_state(got_s) and got_s.seq == 101 and ctrl.counters.seq_gaps == 1
    # the same checks as any bus
    ctrl.inject(b"garbage")
    assert not ctrl.poll_state(got_s) and ctrl.counters.foreign == 1
    ctrl.inject(bytes(StateCodec(2).encode(state_msg(2, seq=3))))
    assert not ctrl.poll_state(got_s) and ctrl.counters.rejected["out_of_order"] == 1
    assert not ctrl.wait_state(got_s, 0.01)


def test_inproc_plant_in_a_thread() -> None:
    ctrl, plant = inproc_pair(3)
    rounds = 500

    def plant_loop() -> None:
        state, cmd = StateMsg(3), CmdMsg(3)
        state.seq = 0
        plant.send_state(state)
        while plant.wait_cmd(cmd, 2.0):
            state.seq += 1
            state.cmd_seq = cmd.seq
            state.q[:] = cmd.tau
            plant.send_state(state)
            if cmd.seq == rounds:
                return

    th = threading.Thread(target=plant_loop)
    th.start()
    state, cmd = StateMsg(3), CmdMsg(3)
    assert ctrl.wait_state(state, 2.0) and state.seq == 0
    for i in range(1, rounds + 1):
        cmd.seq = i
        cmd.tau[:] = [i, i + 0.25, -i]
        ctrl.send_cmd(cmd)
        assert ctrl.wait_state(state, 2.0)
        assert state.seq == i and state.cmd_seq == i and state.q.tolist() == [i, i + 0.25, -i]
    th.join(2.0)
    assert not th.is_alive()
    assert ctrl.counters.accepted == rounds + 1 and plant.counters.accepted == rounds
    assert ctrl.counters.total_rejected() == 0 and plant.counters.total_rejected() == 0


def test_inproc_wait_times_out_on_the_ports_clock() -> None:
    clock = SimTime(step=10 * MS)  # each read moves the ports' clock on by 10 ms
    ctrl, plant = inproc_pair(2, now=clock.read)
    start = clock.now
    assert not plant.wait_cmd(CmdMsg(2), 0.05)
    assert clock.now - start == 60 * MS and clock.reads == 6  # the deadline, then 5 readings up to it
    # a rejected frame does not end the wait early as a success
    plant.inject(b"\0" * CmdCodec(2).size)
    assert not plant.wait_cmd(CmdMsg(2), 0.02)
    assert plant.counters.rejected["corrupt"] == 1
    assert not plant.wait_cmd(CmdMsg(2), 0.0) and not plant.wait_cmd(CmdMsg(2), float("nan"))


def test_close_ends_a_wait_in_another_thread_and_every_later_receive() -> None:
    """close() while another thread is blocked in the port's wait ends that wait (False) and every later receive."""
    ctrl, plant = inproc_pair(2)
    cond = plant._end.slot.cond  # the incoming slot's condition: what the port's raw wait blocks on
    entered = threading.Event()
    real_wait = cond.wait

    def wait(timeout: float | None = None) -> bool:
        # set while the waiter still holds the slot's lock: close() (its wake-up takes that lock) can run only
        # once this wait has released it, i.e. once the waiter is blocked and will be notified
        entered.set()
        return real_wait(timeout)

    cond.wait = wait  # type: ignore[method-assign]
    got: list[bool] = []
    waiting = threading.Thread(target=lambda: got.append(plant.wait_cmd(CmdMsg(2), 600.0)))
    with plant:
        waiting.start()
        assert entered.wait(60.0)  # hang guard only: the thread is blocked in the port's wait
    waiting.join(60.0)  # hang guard only: far less than the wait's 600 s, which close() ended
    assert not waiting.is_alive() and got == [False] and plant.closed
    ctrl.send_cmd(cmd_msg(2, seq=0))
    assert not plant.poll_cmd(CmdMsg(2)) and not plant.wait_cmd(CmdMsg(2), 1.0)
    plant.close()  # twice is fine
    assert plant.counters.frames() == 0


def test_stamps_and_ages_on_the_ports_clock() -> None:
    clock = SimTime()
    ctrl, plant = inproc_pair(2, stale_ns=5 * MS, now=clock.read)
    st, got = state_msg(2, seq=0), StateMsg(2)
    plant.send_state(st)
    assert st.stamp_ns == clock.now and ctrl.poll_state(got) and got.stamp_ns == clock.now
    plant.send_state(state_msg(2, seq=1))  # stamped now, read 5 ms + 1 ns later: stale
    clock.work(5 * MS + 1)
    assert not ctrl.poll_state(got) and ctrl.counters.rejected["stale"] == 1
    plant.stamp_on_send = False
    late = state_msg(2, seq=2)
    late.stamp_ns = clock.now - 5 * MS  # exactly stale_ns late: fresh
    plant.send_state(late)
    assert ctrl.poll_state(got) and got.seq == 2 and got.stamp_ns == late.stamp_ns
    plant.stamp_on_send = True
    plant.send_state(state_msg(2, seq=0))  # the plant restarted: old until the port forgets the peer
    clock.work(50 * MS)
    assert not ctrl.poll_state(got) and ctrl.counters.rejected["stale"] == 2  # the old clock pairing, too
    ctrl.reset()
    plant.send_state(state_msg(2, seq=0))
    assert ctrl.poll_state(got) and got.seq == 0 and ctrl.counters.accepted == 3


def test_inproc_pair_gives_both_ends_the_policy() -> None:
    pol = FramePolicy(run_id=42, max_seq_jump=5, max_abs_tau=10.0, max_abs_q=3.0)
    ctrl, plant = inproc_pair(2, pol)
    assert ctrl.codec.run_id == plant.codec.run_id == 42
    st, cmd, got_s, got_c = state_msg(2, seq=0), cmd_msg(2, seq=0), StateMsg(2), CmdMsg(2)
    cmd.tau[:] = [1.0, -1.0]
    plant.send_state(st)
    assert ctrl.poll_state(got_s)
    ctrl.send_cmd(cmd)
    assert plant.poll_cmd(got_c)
    # frames of another run (run id 0) are foreign on both ends
    plant.inject(bytes(CmdCodec(2).encode(cmd_msg(2, seq=1))))
    ctrl.inject(bytes(StateCodec(2).encode(state_msg(2, seq=1))))
    assert not plant.poll_cmd(got_c) and not ctrl.poll_state(got_s)
    assert plant.counters.foreign == 1 and ctrl.counters.foreign == 1
    # the bounds and the window are the policy's on both ends
    cmd.seq, cmd.tau[:] = 1, [11.0, 0.0]
    ctrl.send_cmd(cmd)
    assert not plant.poll_cmd(got_c) and plant.counters.rejected["implausible"] == 1
    cmd.seq, cmd.tau[:] = 7, [1.0, 0.0]
    ctrl.send_cmd(cmd)
    assert not plant.poll_cmd(got_c) and plant.counters.rejected["seq_jump"] == 1
    st.seq, st.q[:] = 1, [3.5, 0.0]
    plant.send_state(st)
    assert not ctrl.poll_state(got_s) and ctrl.counters.rejected["implausible"] == 1
    # a 16 MB frame on the slot is counted from its length, never copied into the receiver's buffer
    ctrl.inject(MAGIC_STATE + bytes([VERSION]) + bytes(16 * 2**20))
    assert not ctrl.poll_state(got_s) and ctrl.counters.rejected["short"] == 1
    assert len(ctrl._end.copy) == StateCodec(2).size
    for c in (ctrl.counters, plant.counters):
        assert c.frames() == c.accepted + c.total_rejected() + c.foreign
    assert (ctrl.counters.frames(), plant.counters.frames()) == (4, 4)
    # the default policy: run id 0 on both ends
    a, b = inproc_pair(2)
    assert a.codec.run_id == b.codec.run_id == 0 and a._end.rx.checker.max_jump == 1000
