"""Frame codec, frame checker and the in-process link."""

from __future__ import annotations

import struct
import threading
import time
import tracemalloc
import zlib

import numpy as np
import pytest

from rt_ctrl.transport.base import REJECT_KINDS, CmdMsg, StateMsg
from rt_ctrl.transport.codec import (
    CRC_RESIDUE,
    FOREIGN,
    HEADER_SIZE,
    KIND_CMD,
    KIND_STATE,
    MAGIC_CMD,
    MAGIC_STATE,
    CmdCodec,
    FrameChecker,
    Receiver,
    StateCodec,
    frame_size,
)
from rt_ctrl.transport.inproc import inproc_pair


def state_msg(n: int, seq: int = 1, seed: int = 0) -> StateMsg:
    rng = np.random.default_rng(seed)
    m = StateMsg(n)
    m.q[:] = rng.standard_normal(n) * 10.0 ** rng.integers(-200, 200, n)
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
    codec = StateCodec(n)
    m = state_msg(n, seq=2**40 + 3)
    frame = bytes(codec.encode(m))
    assert len(frame) == frame_size(KIND_STATE, n) == 44 + 16 * n == codec.size
    out = StateMsg(n)
    assert StateCodec(n).decode_into(frame, out) is None
    assert out.q.tobytes() == m.q.tobytes() and out.dq.tobytes() == m.dq.tobytes()
    assert (out.seq, out.stamp_ns, out.cmd_seq, out.t, out.flags) == (m.seq, m.stamp_ns, m.cmd_seq, m.t, m.flags)


@pytest.mark.parametrize("n", [1, 2, 7])
def test_round_trip_cmd(n: int) -> None:
    codec = CmdCodec(n)
    m = cmd_msg(n, seq=9)
    frame = bytes(codec.encode(m))
    assert len(frame) == frame_size(KIND_CMD, n) == 44 + 8 * n
    out = CmdMsg(n)
    assert CmdCodec(n).decode_into(frame, out) is None
    assert out.tau.tobytes() == m.tau.tobytes()
    assert (out.seq, out.stamp_ns, out.state_seq, out.t, out.flags) == (9, m.stamp_ns, -1, m.t, 1)


def test_layout_matches_the_documented_offsets() -> None:
    m = state_msg(2, seq=0x0102030405060708)
    frame = bytes(StateCodec(2).encode(m))
    assert frame[0:4] == MAGIC_STATE and frame[4] == 1 and frame[5] == KIND_STATE and frame[6] == 2
    assert frame[7] == m.flags
    assert struct.unpack_from("<QQqd", frame, 8) == (m.seq, m.stamp_ns, m.cmd_seq, m.t)
    assert struct.unpack_from("<4d", frame, HEADER_SIZE) == (*m.q, *m.dq)
    assert struct.unpack_from("<I", frame, 72)[0] == zlib.crc32(frame[:72])
    assert zlib.crc32(frame) == CRC_RESIDUE
    c = bytes(CmdCodec(2).encode(cmd_msg(2)))
    assert c[0:4] == MAGIC_CMD and c[5] == KIND_CMD and len(c) == 60


def test_bad_joint_counts_and_fields_are_refused() -> None:
    for n in (0, 256):
        with pytest.raises(ValueError):
            StateCodec(n)
    with pytest.raises(ValueError, match="seq -1"):
        StateCodec(2).encode(StateMsg(2))  # seq -1: nothing to send yet
    m = cmd_msg(2)
    m.flags = 256
    with pytest.raises(ValueError, match="flags"):
        CmdCodec(2).encode(m)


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
    for k in (4, 7, 8, 39, 40, len(frame) - 1):
        assert codec.check(frame[:k]) == "short", k
    assert codec.check(frame + b"\0") == "short"
    assert codec.check(b"") == FOREIGN
    assert codec.check(b"GET / HTTP/1.1\r\n\r\n") == FOREIGN
    assert codec.check(bytes(CmdCodec(2).encode(cmd_msg(2)))) == FOREIGN  # a command on the state key
    # our length but not our magic: corrupt
    assert codec.check(b"XXXX" + frame[4:]) == "corrupt"
    assert codec.check(bytes(len(frame))) == "corrupt"
    # a command frame with the same length as a 1-joint state frame
    assert StateCodec(1).check(bytes(CmdCodec(2).encode(cmd_msg(2)))) == "corrupt"


def test_version_joints_kind_nonfinite() -> None:
    codec = StateCodec(2)
    frame = bytearray(StateCodec(2).encode(state_msg(2)))
    v2 = bytearray(frame)
    v2[4] = 2
    assert codec.check(with_crc(v2)) == "version"
    v2_long = bytearray(frame) + b"\0" * 8  # a future layout of another length
    v2_long[4] = 2
    assert codec.check(with_crc(v2_long)) == "version"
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
    big.q[:] = [1.7976931348623157e308, -1.7976931348623157e308]
    assert codec.check(bytes(StateCodec(2).encode(big))) is None


def test_all_codec_kinds_are_base_kinds() -> None:
    assert {"short", "corrupt", "version", "joints", "nonfinite"} <= set(REJECT_KINDS)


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


def test_checker_stale() -> None:
    ck = FrameChecker(2, stale_ns=1_000_000)
    now = 10**12
    assert ck.check(1, now - 1_000_000, now) is None  # exactly at the limit: fresh
    assert ck.check(2, now - 1_000_001, now) == "stale"
    assert ck.check(2, now, now) is None
    assert ck.check(3, time.monotonic_ns()) is None  # default now: CLOCK_MONOTONIC
    assert ck.check(4, time.monotonic_ns() - 10**9) == "stale"
    assert ck.counters.rejected["stale"] == 2 and ck.counters.accepted == 3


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


def test_decode_and_check_are_fast() -> None:
    codec, m = StateCodec(2), state_msg(2)
    rx = Receiver(StateCodec(2), FrameChecker(2, 10**9))
    out = StateMsg(2)
    k = 20000
    frames = []
    for i in range(k):
        m.seq = i
        frames.append(bytes(codec.encode(m)))
    t0 = time.perf_counter_ns()
    for f in frames:
        rx.feed(f, out)
    per = (time.perf_counter_ns() - t0) / k / 1e3
    t0 = time.perf_counter_ns()
    for _ in range(k):
        codec.encode(m)
    enc = (time.perf_counter_ns() - t0) / k / 1e3
    print(f"decode+check+load {per:.2f} us, encode {enc:.2f} us (n=2)")
    assert rx.counters.accepted == k
    assert per < 50  # generous: only catches a pathological slowdown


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

    def decode(k: int) -> None:
        for _ in range(k):
            rx.feed(frame, out)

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
    assert after_20k == after_10k  # decoding does not grow either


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
    t0 = time.perf_counter()
    for i in range(1, rounds + 1):
        cmd.seq = i
        cmd.tau[:] = [i, i + 0.25, -i]
        ctrl.send_cmd(cmd)
        assert ctrl.wait_state(state, 2.0)
        assert state.seq == i and state.cmd_seq == i and state.q.tolist() == [i, i + 0.25, -i]
    per = (time.perf_counter() - t0) / rounds * 1e6
    th.join(2.0)
    assert not th.is_alive()
    print(f"inproc thread round trip {per:.1f} us")
    assert ctrl.counters.accepted == rounds + 1 and plant.counters.accepted == rounds
    assert ctrl.counters.total_rejected() == 0 and plant.counters.total_rejected() == 0


def test_inproc_wait_times_out() -> None:
    ctrl, plant = inproc_pair(2)
    t0 = time.monotonic()
    assert not plant.wait_cmd(CmdMsg(2), 0.05)
    assert 0.05 <= time.monotonic() - t0 < 1.0
    # a rejected frame does not end the wait early as a success
    plant.inject(b"\0" * 60)
    assert not plant.wait_cmd(CmdMsg(2), 0.02)
    assert plant.counters.rejected["corrupt"] == 1
