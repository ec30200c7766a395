"""CAN transport: codec against cantools and the DBC, E2E rules, real python-can buses."""

from __future__ import annotations

import json
import math
import struct
import subprocess
import sys
import threading
import time
import uuid
import zlib
from pathlib import Path
from typing import Any

import _bus_helpers
import _can_peer
import can
import numpy as np
import pytest
from _sim_clock import SimTime
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from rt_link import can_bus as cb
from rt_link import can_wire as cw
from rt_link.base import (
    PLANT_LIMITED,
    REJECT_KINDS,
    BusError,
    CmdMsg,
    ControllerPort,
    FramePolicy,
    PlantPort,
    StateMsg,
)

rng = np.random.default_rng(20240607)
MS = 1_000_000


@pytest.fixture(scope="module")
def db():
    return cb.load_dbc()


def vcfg(**kw) -> cb.CanConfig:
    """A virtual-bus config on a channel of its own."""
    return cb.CanConfig(channel=f"t-{uuid.uuid4().hex[:8]}", **kw)


# ---------------------------------------------------------------------------------------------
# codec, DBC, resolution
# ---------------------------------------------------------------------------------------------


def _crc8_bitwise(data: bytes) -> int:
    """CRC-8/SAE-J1850 bit by bit (an implementation independent of the codec's table)."""
    reg = 0xFF
    for byte in data:
        reg ^= byte
        for _ in range(8):
            reg = ((reg << 1) ^ 0x1D) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
    return reg ^ 0xFF


def test_crc8_is_sae_j1850():
    assert cw.crc8_sae_j1850(b"123456789") == 0x4B == _crc8_bitwise(b"123456789")  # the catalogued check value
    assert cw.crc8_sae_j1850(b"") == 0x00


def test_classic_crc_covers_data_id_and_run_id():
    """Byte 0 = CRC-8 over the data ID (version 2 | CAN ID), the 64-bit run id, then bytes 1..7."""
    for run_id in (0, 1, 2**63 - 1, int(rng.integers(1, 2**63))):
        for aid, frame in ((cw.ID_STATE_HEAD, cw.pack_head(cw.ID_STATE_HEAD, 77, 123456, 9, 3, run_id)),
                           (cw.ID_STATE_J0 + 1, cw.pack_state_joint(cw.ID_STATE_J0 + 1, 5, 1, -3, 4, run_id)),
                           (cw.ID_CMD_J0, cw.pack_cmd_joint(cw.ID_CMD_J0, 5, 0, 1000, run_id))):
            prefix = (0x1000 | aid).to_bytes(2, "little") + run_id.to_bytes(8, "little")
            assert frame[0] == _crc8_bitwise(prefix + frame[1:])
    assert cw.data_id(0x181) == 0x1181 and cw.WIRE_VERSION == 2


def test_dbc_describes_every_frame_the_codec_uses(db):
    ids = {m.frame_id: m for m in db.messages}
    for head in (cw.ID_CMD_HEAD, cw.ID_STATE_HEAD):
        m = ids[head]
        assert (m.length, m.is_fd) == (8, False)
        lay = {s.name: (s.start, s.length, s.is_signed) for s in m.signals}
        assert lay == {"CRC": (0, 8, False), "Seq": (8, 12, False), "Flags": (20, 4, False),
                       "TimeUs": (24, 32, False), "Ack": (56, 8, False)}
    for j in range(cw.MAX_JOINTS):
        s = {x.name: x for x in ids[cw.ID_STATE_J0 + j].signals}
        assert (s["Q"].start, s["Q"].length, s["Q"].is_signed, s["Q"].scale) == (16, 24, True, cw.Q_SCALE)
        assert (s["DQ"].start, s["DQ"].length, s["DQ"].is_signed, s["DQ"].scale) == (40, 24, True, cw.DQ_SCALE)
        assert s["Q"].choices[cw.Q_NAN] == "NotANumber"
        c = {x.name: x for x in ids[cw.ID_CMD_J0 + j].signals}
        assert (c["Tau"].start, c["Tau"].length, c["Tau"].is_signed, c["Tau"].scale) == (16, 32, True, cw.TAU_SCALE)
        for sig in (s, c):
            assert (sig["CRC"].start, sig["Counter"].start, sig["Joint"].start) == (0, 8, 12)
    for fid in (cw.ID_CMD_FD64, cw.ID_CMD_FD32, cw.ID_STATE_FD64, cw.ID_STATE_FD32):
        assert (ids[fid].length, ids[fid].is_fd) == (64, True)
        s = {x.name: (x.start, x.length) for x in ids[fid].signals}
        assert (s["CRC"], s["Version"], s["Joints"], s["Flags"], s["RunTag"], s["Seq"], s["StampNs"]) == (
            (0, 32), (32, 8), (40, 8), (48, 8), (56, 8), (64, 32), (128, 64))
    for fid in (cw.ID_CMD_SEC64, cw.ID_CMD_SEC32, cw.ID_STATE_SEC64, cw.ID_STATE_SEC32):
        assert (ids[fid].length, ids[fid].is_fd) == (64, True)
        s = {x.name: (x.start, x.length) for x in ids[fid].signals}
        assert (s["Version"], s["Seq"], s["Ack"], s["Time"]) == ((0, 8), (32, 32), (64, 32), (96, 64))
        assert s["FreshnessValue"] == (8 * cw.SEC_FV_OFF, cw.SEC_FV_BITS)
        assert s["MAC"] == (8 * cw.SEC_MAC_OFF, 8 * cw.SEC_MAC_LEN)
    assert len(ids) == 2 * (1 + cw.MAX_JOINTS + 2 + 2) + 4  # + the two frames of a 5..8-joint state, FD and SecOC


def test_classic_codec_matches_cantools_bit_for_bit(db):
    mh = db.get_message_by_frame_id(cw.ID_STATE_HEAD)
    ms = db.get_message_by_frame_id(cw.ID_STATE_J0 + 1)
    mc = db.get_message_by_frame_id(cw.ID_CMD_J0 + 3)
    for _ in range(2000):
        seq, t_us, ack, flags = (int(rng.integers(0, 1 << 40)), int(rng.integers(0, 1 << 33)),
                                 int(rng.integers(0, 1 << 20)), int(rng.integers(0, 16)))
        ours = cw.pack_head(cw.ID_STATE_HEAD, seq, t_us, ack, flags)
        theirs = mh.encode({"CRC": ours[0], "Seq": seq & 0xFFF, "Flags": flags, "TimeUs": t_us % 2**32,
                            "Ack": ack & 0xFF})
        assert ours == theirs
        assert mh.decode(ours) == {"CRC": ours[0], "Seq": seq & 0xFFF, "Flags": flags, "TimeUs": t_us % 2**32,
                                   "Ack": ack & 0xFF}
        q, dq, tau = rng.uniform(-cw.Q_MAX, cw.Q_MAX), rng.uniform(-cw.DQ_MAX, cw.DQ_MAX), rng.uniform(-1e4, 1e4)
        ctr = seq & 0xF
        qr, _ = cw._quantise(q, 1 / cw.Q_SCALE, cw.Q_RAW_MAX, cw.Q_NAN)
        dr, _ = cw._quantise(dq, 1 / cw.DQ_SCALE, cw.DQ_RAW_MAX, cw.DQ_NAN)
        tr, _ = cw._quantise(tau, 1 / cw.TAU_SCALE, cw.TAU_RAW_MAX, cw.TAU_NAN)
        ours = cw.pack_state_joint(ms.frame_id, ctr, 1, qr, dr)
        theirs = ms.encode({"CRC": ours[0], "Counter": ctr, "Joint": 1, "Q": q, "DQ": dq})  # physical, strict
        assert ours == theirs
        dec = ms.decode(ours, decode_choices=False)
        _, c2, j2, qr2, dr2 = cw.unpack_state_joint(ours)
        assert (c2, j2) == (dec["Counter"], dec["Joint"]) == (ctr, 1)
        assert qr2 * cw.Q_SCALE == dec["Q"] and dr2 * cw.DQ_SCALE == dec["DQ"]
        ours = cw.pack_cmd_joint(mc.frame_id, ctr, 3, tr)
        assert ours == mc.encode({"CRC": ours[0], "Counter": ctr, "Joint": 3, "Tau": tau, "Reserved": 0})
        assert cw.unpack_cmd_joint(ours)[3] * cw.TAU_SCALE == mc.decode(ours)["Tau"]
    # and our decoder on arbitrary bytes agrees with cantools' raw decoding
    for _ in range(2000):
        data = rng.bytes(8)
        raw = ms.decode(data, scaling=False, decode_choices=False)
        assert cw.unpack_state_joint(data) == (raw["CRC"], raw["Counter"], raw["Joint"], raw["Q"], raw["DQ"])
        raw = mc.decode(data, scaling=False, decode_choices=False)
        assert cw.unpack_cmd_joint(data) == (raw["CRC"], raw["Counter"], raw["Joint"], raw["Tau"])
        raw = mh.decode(data, scaling=False)
        assert cw.unpack_head(data) == (raw["CRC"], raw["Seq"], raw["Flags"], raw["TimeUs"], raw["Ack"])


@pytest.mark.parametrize(("kind", "n", "fid"), [("state", 2, cw.ID_STATE_FD64), ("state", 4, cw.ID_STATE_FD32),
                                                ("cmd", 4, cw.ID_CMD_FD64), ("cmd", 8, cw.ID_CMD_FD32)])
def test_fd_codec_matches_cantools(db, kind, n, fid):
    m = db.get_message_by_frame_id(fid)
    run_id = int(rng.integers(1, 2**63))
    tx = cb._Tx(kind, n, fd=True, run_id=run_id)
    assert tx.fd_id == fid
    f32 = fid in (cw.ID_STATE_FD32, cw.ID_CMD_FD32)
    for _ in range(300):
        a, b = rng.normal(0, 10, n), rng.normal(0, 10, n)
        seq, ack = int(rng.integers(0, 2**32)), int(rng.integers(0, 2**32 - 1))
        stamp, t = int(rng.integers(1, 2**63)), float(rng.uniform(0, 1e5))
        data = bytes(tx.encode(seq, t, ack, 5, a, b if kind == "state" else None, stamp)[0].data)
        dec = m.decode(data)
        assert (dec["Version"], dec["Joints"], dec["Flags"], dec["Seq"], dec["Ack"], dec["StampNs"], dec["Time"]) == (
            cw.WIRE_VERSION, n, 5, seq, ack, stamp, t)
        assert dec["RunTag"] == cw.run_tag(run_id)
        # the CRC covers the data ID and the run id, neither of which is sent
        prefix = ((cw.WIRE_VERSION << 11) | fid).to_bytes(2, "little") + run_id.to_bytes(8, "little")
        assert dec["CRC"] == zlib.crc32(prefix + data[4:])
        slots = len([s for s in m.signals if s.name.startswith(("Q", "Tau"))])
        names = ([f"Q{k}" for k in range(n)] + [f"DQ{k}" for k in range(n)]) if kind == "state" else [
            f"Tau{k}" for k in range(n)]
        vals = np.concatenate([a, b]) if kind == "state" else a
        want = vals.astype(np.float32).astype(float) if f32 else vals
        assert [dec[x] for x in names] == list(want)
        assert slots >= n
        assert m.encode(dec) == data  # cantools re-encodes the very same bytes (CRC included)


def test_resolution_and_saturation():
    """Quantisation error is at most half an LSB in range; out of range saturates and is counted."""
    for scale, raw_max, nan in ((cw.Q_SCALE, cw.Q_RAW_MAX, cw.Q_NAN), (cw.DQ_SCALE, cw.DQ_RAW_MAX, cw.DQ_NAN),
                                (cw.TAU_SCALE, cw.TAU_RAW_MAX, cw.TAU_NAN)):
        x = rng.uniform(-raw_max * scale, raw_max * scale, 20000)
        err = [abs(cw._quantise(float(v), 1 / scale, raw_max, nan)[0] * scale - v) for v in x]
        assert max(err) <= scale / 2
        assert cw._quantise(1e9, 1 / scale, raw_max, nan) == (raw_max, True)
        assert cw._quantise(-1e9, 1 / scale, raw_max, nan) == (-raw_max, True)
        assert cw._quantise(math.nan, 1 / scale, raw_max, nan) == (nan, False)
        assert cw._quantise(-math.inf, 1 / scale, raw_max, nan) == (nan, False)
    # the claims in docs/can.md
    assert 10 * math.pi < cw.Q_MAX and cw.Q_SCALE / 2 < 2e-6
    assert cw.DQ_MAX > 50 and cw.DQ_SCALE / 2 < 4e-6
    assert cw.TAU_MAX > 5000 and cw.TAU_SCALE / 2 < 1e-5
    tx = cb._Tx("state", 2, fd=False)
    tx.encode(0, 0.0, -1, 0, [100.0, 0.0], [0.0, -80.0], 0)
    assert tx.saturated == 2


def test_every_format_refuses_more_joints_than_it_carries():
    for fd, key in ((False, None), (True, None), (True, bytes(16))):
        for bad in (0, cw.MAX_JOINTS + 1):
            with pytest.raises(ValueError, match=r"joint count must be 1\.\.8 .* got"):
                cb._Tx("state", bad, fd=fd, key=key)
    with pytest.raises(ValueError, match="joint count"):
        cb.open_controller(vcfg(), cw.MAX_JOINTS + 1)


# ---------------------------------------------------------------------------------------------
# E2E rules: every rejection kind, on a real virtual bus
# ---------------------------------------------------------------------------------------------


class Injector:
    """Sends hand-made frames onto a virtual channel, with the timestamps we choose."""

    def __init__(self, channel: str, n: int = 2) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        self.n = n

    def state_frames(self, seq: int, q=None, dq=None, t: float | None = None, ack: int = -1,
                     flags: int = 0, age_s: float = 0.0) -> list[can.Message]:
        q = np.full(self.n, 0.25) if q is None else np.asarray(q, float)
        dq = np.full(self.n, -1.5) if dq is None else np.asarray(dq, float)
        tx = cb._Tx("state", self.n, fd=False)
        msgs = tx.encode(seq, seq * 1e-3 if t is None else t, ack, flags, q, dq, 0)
        ts = time.time() - age_s
        return [can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=False,
                            timestamp=ts) for m in msgs]

    def send(self, *frames: can.Message) -> None:
        for f in frames:
            if not f.timestamp:
                f.timestamp = time.time()
            self.bus.send(f)

    def close(self) -> None:
        self.bus.shutdown()


def _raw(aid: int, data: bytes, **kw) -> can.Message:
    return can.Message(arbitration_id=aid, data=data, timestamp=time.time(), **{"is_extended_id": False, **kw})


def test_every_rejection_kind_is_counted_apart():
    cfg = vcfg()
    port = cb.open_controller(cfg, 2, stale_ns=1_000_000_000)
    inj = Injector(cfg.channel)
    out = StateMsg(2)
    c = port.counters
    try:
        assert not port.poll_state(out)
        inj.send(*inj.state_frames(10, q=[0.5, -0.25], dq=[3.0, -4.0], flags=PLANT_LIMITED))
        assert port.poll_state(out)
        assert (out.seq, out.flags, out.cmd_seq) == (10, PLANT_LIMITED, -1)
        assert list(out.q) == [0.5, -0.25] and list(out.dq) == [3.0, -4.0] and out.t == 0.01
        before = dict(c.as_dict())

        def delta() -> dict[str, int]:
            now = c.as_dict()
            return {k: now[k] - before[k] for k in now if now[k] != before[k]}

        head, j0, j1 = inj.state_frames(11)
        # short: a joint frame cut to 6 bytes -> the cycle stays incomplete
        inj.send(head, j0, _raw(j1.arbitration_id, bytes(j1.data[:6])))
        # corrupt: one bit flipped in a payload byte
        flipped = bytearray(j1.data)
        flipped[4] ^= 0x10
        inj.send(head, j0, _raw(j1.arbitration_id, bytes(flipped)))
        # joints: a sound frame for joint 5 of a 2-joint arm, and joint 0's frame saying it is joint 1
        inj.send(_raw(cw.ID_STATE_J0 + 5, cw.pack_state_joint(cw.ID_STATE_J0 + 5, 11, 5, 0, 0)),
                 _raw(cw.ID_STATE_J0, cw.pack_state_joint(cw.ID_STATE_J0, 11, 1, 0, 0)))
        # nonfinite: a NaN position travels as the reserved raw code
        inj.send(*inj.state_frames(11, q=[math.nan, 0.0]))
        assert not port.poll_state(out)
        assert delta() == {"short": 1, "corrupt": 1, "joints": 2, "nonfinite": 1, "incomplete": 2}
        before = dict(c.as_dict())
        # the same cycle again, complete and sound: accepted once, then repeated
        inj.send(*inj.state_frames(11), *inj.state_frames(11))
        assert port.poll_state(out) and out.seq == 11
        # an older cycle: out of order
        inj.send(*inj.state_frames(7))
        # a cycle that sat in the queue too long: stale
        inj.send(*inj.state_frames(12, age_s=5.0))
        # a duplicated joint frame inside a cycle: repeated (the cycle still completes)
        h, a0, a1 = inj.state_frames(13)
        inj.send(h, a0, a0, a1)
        assert port.poll_state(out) and out.seq == 13
        # three lost cycles: seq_gaps
        inj.send(*inj.state_frames(17))
        assert port.poll_state(out) and out.seq == 17
        assert delta() == {"accepted": 3, "repeated": 2, "out_of_order": 1, "stale": 1, "seq_gaps": 4,
                           "incomplete": 1}  # the NaN cycle above, cut by the next HEAD
        before = dict(c.as_dict())
        # a lost HEAD: its joint frames are orphans; then the next cycle is fine
        _, o0, o1 = inj.state_frames(18)
        inj.send(o0, o1, *inj.state_frames(19))
        assert port.poll_state(out) and out.seq == 19
        # foreign: unknown IDs, an extended ID that looks like ours, a remote frame
        inj.send(_raw(0x7FF, bytes(8)), _raw(cw.ID_STATE_HEAD, bytes(8), is_extended_id=True),
                 _raw(cw.ID_STATE_HEAD, b"", is_remote_frame=True, dlc=8))
        # version: an FD frame reaching a classic port; ignored: a command frame (other direction)
        fd = cb._Tx("state", 2, fd=True).encode(20, 0.0, -1, 0, [0, 0], [0, 0], 1)[0]
        inj.send(_raw(fd.arbitration_id, bytes(fd.data), is_fd=True),
                 _raw(cw.ID_CMD_HEAD, cw.pack_head(cw.ID_CMD_HEAD, 1, 0, 0, 0)))
        # an error frame
        inj.send(can.Message(is_error_frame=True, timestamp=time.time()))
        assert not port.poll_state(out)
        assert delta() == {"accepted": 1, "seq_gaps": 1, "orphan": 2, "foreign": 3, "version": 1,
                           "ignored": 1, "bus_errors": 1}
        assert set(REJECT_KINDS) <= set(c.as_dict())
        assert c.total_rejected() == sum(c.rejected.values())
    finally:
        inj.close()
        port.close()


def test_counter_wraparound_and_time_extension():
    """12-bit sequence, 4-bit alive counter, 8-bit ack and 32-bit microsecond time all wrap cleanly."""
    cfg = vcfg()
    port = cb.open_plant(cfg, 1, stale_ns=None)
    ctl = cb.open_controller(cfg, 1, stale_ns=None)
    out = CmdMsg(1)
    st = StateMsg(1)
    cmd = CmdMsg(1)
    t0 = 2**32 * 1e-6 - 2.0  # 2 s before the microsecond field wraps
    try:
        for i in range(5000):  # > 4096: the sequence field wraps once, the counter 312 times
            st.seq = i
            st.t = t0 + i * 1e-3
            port.send_state(st)  # the plant's own sequence space, for the acks below
            cmd.seq = 100_000 + i
            cmd.state_seq = i
            cmd.t = st.t
            cmd.tau[0] = (i % 997) * 0.5 - 200.0
            ctl.send_cmd(cmd)
            assert port.poll_cmd(out), i
            assert out.seq == 100_000 % 4096 + i  # first contact anchors the low 12 bits
            assert out.state_seq == i  # the 8-bit ack rebuilt in the plant's own sequence
            assert abs(out.t - st.t) < 1e-6 and out.tau[0] == cmd.tau[0]
        assert port.counters.accepted == 5000 and port.counters.seq_gaps == 0
        assert port.counters.total_rejected() == 0
        assert out.t > 2**32 * 1e-6  # past the wrap of the time field
    finally:
        ctl.close()
        port.close()


def test_seq_window_rules():
    w = cw.SeqWindow(4, resync_ns=1000)  # max_jump defaults to half the window - 1 = 7
    assert w.check(14, 0) is None and w.last_full == 14
    assert w.check(15, 1) is None and w.check(0, 2) is None and w.last_full == 16  # wrapped
    assert w.check(0, 3) == "repeated"
    assert w.check(3, 4) is None and w.gap == 2 and w.last_full == 19
    assert w.check(1, 5) == "out_of_order"  # behind by 2
    assert w.check(12, 6) == "out_of_order"  # ahead by 9 = behind by 7 in a 16-window: taken as old
    # after a silence longer than resync_ns one frame is not enough: it becomes a candidate ...
    assert w.check(12, 6 + 1001) == "out_of_order" and w.last_full == 19
    # ... and the window re-anchors on the next frame 0..max_jump ahead of it (counted, no gap)
    assert w.check(13, 6 + 1002) is None and w.last_full == 29 and w.gap == 0 and w.resyncs == 1
    fd = cw.SeqWindow(32, resync_ns=10**9)
    assert fd.check(2**32 - 2, 0) is None and fd.check(1, 1) is None
    assert fd.last_full == 2**32 + 1 and fd.gap == 2
    assert cw.extend_own(0x02, 8, 0x1_0003) == 0x1_0002
    assert cw.extend_own(0xFF, 8, 0x1_0003) == 0x1_0003 - 4
    assert cw.extend_own(5, 8, 3) == -1  # acks something we never sent
    assert cw.extend_own(0, 8, -1) == -1


def test_seq_window_never_adopts_a_jump_beyond_max_seq_jump():
    for bits in (12, 32):
        w = cw.SeqWindow(bits, resync_ns=1000, max_jump=100)
        assert w.check(0, 0) is None
        assert w.check(100, 1) is None and w.gap == 99  # the largest jump taken
        assert w.check(201, 2) == "seq_jump"  # 101 ahead
        assert w.check((100 - 5) % w.mod, 3) == "out_of_order"
        assert w.check(101, 4) is None and w.last_full == 101 and w.gap == 0  # the real sender goes on
        # a forged huge sequence number while the sender is alive: rejected every time, never adopted
        for k in range(50):
            assert w.check(101 + k + 1500, 5 + k) == "seq_jump"
            assert w.check(102 + k, 5 + k) is None
        assert w.last_full == 151 and w.resyncs == 0
        # after a silence: two frames that agree re-anchor, a lone one does not, a stale candidate expires
        t = 5000
        assert w.check(3000, t) is not None
        assert w.check(3001, t + 1001) is not None  # the candidate 3000 came more than resync_ns ago
        assert w.check(3001, t + 1002) is None and w.resyncs == 1  # the same frame again confirms (lock-step resend)
        assert w.last_full == 151 + (3001 - 151) % w.mod


def test_peer_restart_resyncs_after_silence():
    """A restarted plant is taken only after more than resync_ms without an accepted cycle (on the port's clock)."""
    cfg = vcfg(resync_ms=50.0)
    clock = SimTime()
    port = cb.open_controller(cfg, 2, now=clock.read)
    inj = Injector(cfg.channel)
    out = StateMsg(2)
    c = port.counters
    try:
        inj.send(*inj.state_frames(1000))
        assert port.poll_state(out) and out.seq == 1000
        inj.send(*inj.state_frames(0))  # the plant restarted: looks old
        assert not port.poll_state(out) and c.rejected["out_of_order"] == 1
        clock.work(50 * MS)  # exactly resync_ms of silence: no candidate yet, so no pair agrees
        inj.send(*inj.state_frames(1), *inj.state_frames(2))
        assert not port.poll_state(out) and c.rejected["out_of_order"] == 3
        clock.work(1)  # longer than resync_ms: a candidate, not yet taken
        inj.send(*inj.state_frames(3))
        assert not port.poll_state(out) and c.rejected["out_of_order"] == 4
        inj.send(*inj.state_frames(4))  # it agrees with the candidate: re-anchored; the reported seq stays monotonic
        assert port.poll_state(out) and c.accepted == 2 and out.seq == 1000 + (4 - 1000) % 4096
        assert c.resyncs == 1 and c.seq_gaps == 0
        port.reset()
        inj.send(*inj.state_frames(0))
        assert port.poll_state(out) and out.seq == 0
    finally:
        inj.close()
        port.close()


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_physical_bounds_seq_jumps_and_run_identity(fd):
    """FramePolicy on CAN: values beyond the bounds are implausible, far jumps are not adopted, other runs are out."""
    cfg = vcfg(fd=fd)
    pol = FramePolicy(run_id=42, max_seq_jump=50, max_abs_q=2.0, max_abs_dq=20.0, max_abs_tau=100.0)
    ctl, plant = cb.open_controller(cfg, 2, None, pol), cb.open_plant(cfg, 2, None, pol)
    stranger = cb.open_plant(cfg, 2, None, FramePolicy(run_id=43))  # a stale plant of another run
    st, rs, cmd, rc = StateMsg(2), StateMsg(2), CmdMsg(2), CmdMsg(2)
    c, pc = ctl.counters, plant.counters

    def state(seq: int, q=(1.0, -1.0), dq=(10.0, -10.0), port=plant) -> bool:
        st.seq, st.t = seq, seq * 1e-3
        st.q[:], st.dq[:] = q, dq
        port.send_state(st)
        return ctl.poll_state(rs)

    try:
        assert state(0) and rs.seq == 0
        assert not state(1, q=(2.5, 0.0)) and not state(2, dq=(0.0, -30.0)) and not state(3, q=(-1e3, 0.0))
        assert c.rejected["implausible"] == 3 and c.accepted == 1 and list(rs.q) == [1.0, -1.0]
        assert state(4) and rs.seq == 4 and c.seq_gaps == 3  # the three rejected ones are gaps
        assert not state(4 + 51) and c.rejected["seq_jump"] == 1  # 51 ahead: never adopted
        assert state(5) and rs.seq == 5
        assert state(5 + 50) and rs.seq == 55  # 50 ahead: the largest jump taken
        # a stale plant of another run on the same bus: nothing of it is taken
        before = c.accepted
        assert not any(state(56 + k, port=stranger) for k in range(20))
        assert c.accepted == before
        if fd:
            assert cw.run_tag(42) != cw.run_tag(43) and c.foreign == 20
        else:  # classic frames have no room for the run id: it is in the CRC, the frames fail it
            assert c.rejected["corrupt"] == 3 * 20
        # commands: tau beyond max_abs_tau is implausible at the plant
        for seq, tau in enumerate(((99.0, -99.0), (150.0, 0.0), (0.0, -100.5), (1.0, 2.0))):
            cmd.seq, cmd.tau[:] = seq, tau
            ctl.send_cmd(cmd)
            plant.poll_cmd(rc)
        assert pc.rejected["implausible"] == 2 and pc.accepted == 2 and list(rc.tau) == [1.0, 2.0]
        assert c.total_rejected() + c.foreign > 0 and ctl.counters.as_dict()["implausible"] == 3
    finally:
        for p in (ctl, plant, stranger):
            p.close()


def test_fd_age_is_relative_to_the_best_transit_across_hosts():
    """Another host's monotonic clock (5 h ahead here) is no reason to reject; a frame late by more than
    stale_ns against the best transit seen is stale (the controller's clock is simulated: the transit is 0)."""
    cfg = vcfg(fd=True)
    clock = SimTime()
    ctl = cb.open_controller(cfg, 2, stale_ns=50 * MS, now=clock.read)
    plant = cb.open_plant(cfg, 2)
    try:
        st, got = StateMsg(2), StateMsg(2)
        offset = 5 * 3600 * 10**9

        def send(seq: int, ago_ns: int = 0) -> bool:
            st.seq, st.stamp_ns = seq, clock.now + offset - ago_ns
            plant.send_state(st)
            return ctl.poll_state(got)  # the virtual bus delivers within send

        for k in range(5):
            assert send(k) and got.seq == k and got.stamp_ns == clock.now + offset
            clock.work(MS)
        assert not send(5, 50 * MS + 1) and ctl.counters.rejected["stale"] == 1  # sent 50 ms + 1 ns "ago"
        assert send(6, 50 * MS) and got.seq == 6  # exactly stale_ns late: fresh
        assert not send(7, -50 * MS - 1) and ctl.counters.rejected["stale"] == 2  # ahead of the pairing
        assert send(8) and got.seq == 8 and ctl.counters.accepted == 7
    finally:
        ctl.close()
        plant.close()


def test_poll_is_bounded_on_a_flooded_or_failing_bus():
    cfg = vcfg()
    port = cb.open_controller(cfg, 2)
    inj = Injector(cfg.channel)
    try:
        inj.send(*[_raw(0x7F0, bytes(8)) for _ in range(cb.MAX_DRAIN + 10)])
        assert not port.poll_state(StateMsg(2))
        assert port.counters.foreign == cb.MAX_DRAIN  # the rest waits for the next poll
        port.poll_state(StateMsg(2))
        assert port.counters.foreign == cb.MAX_DRAIN + 10
    finally:
        inj.close()
        port.close()

    class Broken(can.BusABC):
        def __init__(self) -> None:
            super().__init__(channel="broken")

        def _recv_internal(self, timeout):
            raise can.CanOperationError("interface went away")

        def send(self, msg, timeout=None):
            raise can.CanOperationError("bus-off")

    bus = Broken()
    clock = SimTime(step=MS)  # each read of the port's clock moves it on by 1 ms
    port = cb.open_plant(cb.CanConfig(), 2, bus=bus, now=clock.read)
    assert not port.poll_cmd(CmdMsg(2))
    assert port.counters.bus_errors == cb.MAX_DRAIN  # one poll reads at most MAX_DRAIN times
    assert not port.wait_cmd(CmdMsg(2), 0.05)
    # the wait: one poll, then one read per reading of the clock before the 50 ms deadline (49)
    assert port.counters.bus_errors == 2 * cb.MAX_DRAIN + 49 and clock.reads == 51
    st = StateMsg(2)
    st.seq = 0
    port.send_state(st)  # counted, not raised: the peer's watchdog sees the silence
    assert port.tx_errors == 1 and "bus-off" in port.last_tx_error
    port.close()
    bus.shutdown()


# ---------------------------------------------------------------------------------------------
# lock-step over the virtual bus
# ---------------------------------------------------------------------------------------------


def _lockstep_threaded(cfg: cb.CanConfig, n: int, rounds: int,
                       tol: float | None = None) -> tuple[list[float], dict, dict]:
    ctl = cb.open_controller(cfg, n, stale_ns=2_000_000_000)
    plant = cb.open_plant(cfg, n, stale_ns=2_000_000_000)
    assert isinstance(ctl, ControllerPort) and isinstance(plant, PlantPort)
    errors: list[str] = []
    if tol is None:
        tol = 1e-12 if cfg.fd else 10 * cw.Q_SCALE / 2 + cw.DQ_SCALE / 2 + cw.TAU_SCALE / 2

    def controller() -> None:
        st, cmd = StateMsg(n), CmdMsg(n)
        for k in range(rounds):
            if not ctl.wait_state(st, 2.0):
                errors.append(f"controller: no state {k}")
                return
            cmd.seq, cmd.state_seq, cmd.t = k, st.seq, st.t
            cmd.tau[:] = 10.0 * st.q - st.dq
            ctl.send_cmd(cmd)

    th = threading.Thread(target=controller)
    th.start()
    st, cmd = StateMsg(n), CmdMsg(n)
    rtt = []
    try:
        for i in range(rounds):
            st.seq, st.t, st.cmd_seq = i, i * 1e-3, cmd.seq
            st.q[:] = np.sin(0.02 * i + np.arange(n))
            st.dq[:] = 30.0 * np.cos(0.02 * i + np.arange(n))
            t0 = time.perf_counter()
            plant.send_state(st)
            assert plant.wait_cmd(cmd, 2.0), (i, errors)
            rtt.append(time.perf_counter() - t0)
            assert cmd.state_seq == i and cmd.seq == i
            assert np.abs(cmd.tau - (10.0 * st.q - st.dq)).max() <= tol
    finally:
        th.join(5)
        ctl.close()
        plant.close()
    assert not errors
    return rtt, ctl.counters.as_dict(), plant.counters.as_dict()


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_virtual_lockstep_200_round_trips_plant_in_thread(fd):
    rtt, cc, pc = _lockstep_threaded(vcfg(fd=fd), 2, 200)
    for c in (cc, pc):
        assert c["accepted"] == 200 and c["seq_gaps"] == 0
        assert sum(c[k] for k in REJECT_KINDS) == 0 and c["foreign"] == 0 and c["incomplete"] == 0
    us = np.array(rtt) * 1e6
    print(f"\nvirtual {'fd' if fd else 'classic'} round trip: p50 {np.percentile(us, 50):.0f} us, "
          f"p99 {np.percentile(us, 99):.0f} us")


def test_virtual_fd_float32_layout_for_four_joints():
    rtt, cc, pc = _lockstep_threaded(vcfg(fd=True), 4, 50, tol=1e-4)  # float32: 6e-8 relative, twice
    assert cc["accepted"] == pc["accepted"] == 50


def _closed_loop(port_pair, seconds: float):
    """The paper's case 1 in lock-step, the plant and controller talking through `port_pair`."""
    from rt_ctrl.config import load_config
    from rt_ctrl.reference import reference_kernel
    from rt_ctrl.sim import build

    cfg = load_config("paper-case1")
    cfg.raw["run"]["duration"] = seconds
    r = build(cfg)
    plant, ref, ctrl, dt, n = r.plant, r.ref, r.ctrl, r.dt, cfg.n
    plant.reset()
    ctrl.reset()
    qs = np.zeros((r.ticks, n))
    tau = np.zeros(n)
    st, rs, cmd, rc = StateMsg(n), StateMsg(n), CmdMsg(n), CmdMsg(n)
    for i in range(r.ticks):
        t = i * dt
        qs[i] = plant.q
        if port_pair is None:
            reference_kernel(t, ref.R, ref.q_d, ref.dq_d)
            ctrl.step(t, plant.q, plant.dq, ref.q_d, ref.dq_d, tau)
            plant.step(t, dt, tau)
            continue
        ctl_port, plant_port = port_pair
        st.seq, st.t = i, t
        st.q[:] = plant.q
        st.dq[:] = plant.dq
        plant_port.send_state(st)
        assert ctl_port.wait_state(rs, 1.0)
        reference_kernel(rs.t, ref.R, ref.q_d, ref.dq_d)
        ctrl.step(rs.t, rs.q, rs.dq, ref.q_d, ref.dq_d, cmd.tau)
        cmd.seq, cmd.state_seq, cmd.t = i, rs.seq, rs.t
        ctl_port.send_cmd(cmd)
        assert plant_port.wait_cmd(rc, 1.0) and rc.state_seq == i
        plant.step(t, dt, rc.tau)
    return qs


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_closed_loop_over_can_tracks_float64_run(fd):
    seconds = 3.0
    ref = _closed_loop(None, seconds)
    cfg = vcfg(fd=fd)
    ctl, plant = cb.open_controller(cfg, 2, None), cb.open_plant(cfg, 2, None)  # no age check: host pauses
    try:
        qs = _closed_loop((ctl, plant), seconds)
    finally:
        ctl.close()
        plant.close()
    err = float(np.abs(qs - ref).max())
    print(f"\nclosed loop over CAN ({'fd' if fd else 'classic'}): max |q - q_float64| = {err:.2e} rad")
    assert err < 1e-4
    if fd:
        assert err == 0.0  # float64 values and the float64 time travel exactly


# ---------------------------------------------------------------------------------------------
# configuration and the bus itself
# ---------------------------------------------------------------------------------------------


def test_config_from_project_config_and_mappings():
    from rt_ctrl.config import load_config

    c = cb.CanConfig.coerce(load_config("paper-case1"))
    assert (c.interface, c.channel, c.fd, c.bitrate) == ("virtual", "rtctrl", False, 1_000_000)
    c = cb.CanConfig.coerce({"interface": "udp_multicast", "channel": "239.1.2.3", "fd": True, "hop_limit": 1})
    assert c.fd and c.options == {"hop_limit": 1}
    assert cb.CanConfig.coerce(c) is c
    assert cb.CanConfig.from_config(load_config("paper-case1")).interface == "virtual"
    cfg = vcfg()
    with cb.open_controller(cfg, 2) as ctl, cb.open_plant(cfg, 2) as plant:
        st = StateMsg(2)
        st.seq = 0
        plant.send_state(st)
        assert ctl.wait_state(StateMsg(2), 1.0)
    assert ctl.closed and plant.closed


def _one_line_error(cfg: cb.CanConfig) -> str:
    with pytest.raises(cb.CanBusError) as ei:
        cb.open_bus(cfg)
    assert isinstance(ei.value, BusError)
    msg = str(ei.value)
    assert "\n" not in msg and msg.startswith("CAN: ")
    return msg


def test_open_failures_are_one_clear_error():
    msg = _one_line_error(cb.CanConfig(interface="no_such_interface"))
    assert "unknown interface 'no_such_interface'" in msg and "socketcan" in msg and "virtual" in msg
    # a SocketCAN channel that does not exist: the reason and the channels this host has
    msg = _one_line_error(cb.CanConfig(interface="socketcan", channel="rtctrl-nope9"))
    assert "cannot open socketcan channel 'rtctrl-nope9'" in msg and "available socketcan channels: " in msg
    links = cb.socketcan_links()
    assert (", ".join(links) if links else "none (no SocketCAN netdev on this host)") in msg
    msg = _one_line_error(cb.CanConfig(interface="udp_multicast", channel="10.1.2.3"))
    assert "'10.1.2.3' is not a multicast group" in msg
    # a backend that fails with something that is not a CanError (kvaser without its library: NameError here)
    try:
        msg = _one_line_error(cb.CanConfig(interface="kvaser", channel="0"))
    except pytest.fail.Exception:
        pytest.skip("a kvaser channel opened here")
    assert "cannot open kvaser channel" in msg and "available kvaser channels:" in msg


def test_unknown_interface_from_the_command_line_is_one_line_and_exit_2():
    for extra in (["bus.can.interface=no_such_interface"], ["bus.can.interface=socketcan", "bus.can.channel=nope9"],
                  ["bus.can.secoc=true"]):
        args = [sys.executable, "-m", "rt_ctrl.cli", "sim", "--bus", "can", "--duration", "0.01"]
        for kv in extra:
            args += ["--set", kv]
        r = subprocess.run(args, capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
        lines = [ln for ln in r.stderr.splitlines() if ln.startswith("rt-ctrl: error:")]
        assert r.returncode == 2, r.stderr
        assert "Traceback" not in r.stderr and len(lines) == 1, r.stderr
        assert ("CAN: unknown interface" in lines[0] or "cannot open socketcan channel 'nope9'" in lines[0]
                or "needs bus.can.fd = true" in lines[0]), lines[0]


def test_socketcan_path_present_or_skipped():
    """The socketcan code path needs a CAN netdev; this kernel has none (no vcan module)."""
    net = Path("/sys/class/net")
    can_links = [d.name for d in net.iterdir() if (d / "type").exists()
                 and (d / "type").read_text().strip() == "280"] if net.exists() else []  # 280 = ARPHRD_CAN
    if not can_links:
        pytest.skip("no SocketCAN interface here (no can*/vcan* netdev; see docs/can.md for ip link setup); "
                    "the netns test below also tries to create a vcan")
    name = can_links[0]
    bus = cb.open_bus(cb.CanConfig(interface="socketcan", channel=name))
    bus.shutdown()


# ---------------------------------------------------------------------------------------------
# across processes: udp_multicast (and socketcan if the kernel had vcan) inside a network namespace
# ---------------------------------------------------------------------------------------------


_ip = _can_peer.ip
Peers = _can_peer.Peers


netns = _bus_helpers.netns  # the fixture


def _need_msgpack() -> None:
    why = _can_peer.need_msgpack()
    if why:
        pytest.skip(why)


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_udp_multicast_lockstep_across_processes_with_garbage(netns, fd):
    _need_msgpack()
    peers = Peers(netns)
    common = ["--interface", "udp_multicast", "--channel", cb.UDP_DEFAULT_GROUP, "--port", "43213"]
    if fd:
        common.append("--fd")
    rounds = 2000
    try:
        ctl = peers.start("ctrl", *common)
        plant = peers.start("plant", *common, "--rounds", str(rounds))
        garbage = peers.start("garbage", *common, "--seconds", "0.3") if not fd else None
        peers.go(*(p for p in (garbage, plant) if p is not None))
        g = peers.result(garbage) if garbage is not None else None
        pr, cr = peers.result(plant), peers.result(ctl)
    finally:
        peers.close()
    assert pr["replies"] == rounds and pr["timeouts"] == 0 and pr["wrong_ack"] == 0
    assert cr["answered"] == rounds and cr["bad_cmd_seq"] == 0
    if fd:
        assert cr["max_q_err"] == 0.0 and cr["max_dq_err"] == 0.0 and pr["max_tau_err"] < 1e-9
    else:
        assert cr["max_q_err"] <= cw.Q_SCALE / 2 and cr["max_dq_err"] <= cw.DQ_SCALE / 2
        assert pr["max_tau_err"] <= 100 * cw.Q_SCALE / 2 + 7 * cw.DQ_SCALE / 2 + cw.TAU_SCALE / 2
    pc, cc = pr["counters"], cr["counters"]
    assert pc["accepted"] == rounds and cc["accepted"] >= rounds  # + the plant's stop message
    assert pc["seq_gaps"] == cc["seq_gaps"] == 0
    assert pc["ignored"] >= 3 * rounds if not fd else pc["ignored"] >= rounds  # our own frames, looped back
    if g is not None:
        sent = g["sent"]
        # every garbage frame is counted, none is applied; each side sees its own direction's share
        # (UDP may drop a datagram when a receive buffer overflows, hence the 5% slack)
        def near(got: int, want: int) -> bool:
            return 0.95 * want <= got <= want

        assert near(pc["corrupt"] + cc["corrupt"], sent["corrupt"])
        assert near(pc["short"] + cc["short"], sent["short"])
        assert near(pc["foreign"], sent["foreign"]) and near(cc["foreign"], sent["foreign"])
        assert near(pc["joints"] + cc["joints"], sent["joints"])
        assert near(pc["bus_errors"], sent["undecodable"]) and near(cc["bus_errors"], sent["undecodable"])
        assert pc["incomplete"] == cc["incomplete"] == 0
    print(f"\nudp_multicast {'fd' if fd else 'classic'} across processes: round trip p50 "
          f"{pr['rtt_p50_us']:.0f} us, p99 {pr['rtt_p99_us']:.0f} us")


def test_socketcan_vcan_in_namespace_or_skip(netns):
    r = _ip("netns", "exec", netns, "ip", "link", "add", "dev", "vcan0", "type", "vcan")
    if r.returncode != 0:
        pytest.skip(f"this kernel has no SocketCAN vcan ({r.stderr.strip()}); the socketcan path is "
                    "documented in docs/can.md")
    _ip("netns", "exec", netns, "ip", "link", "set", "vcan0", "up")
    peers = Peers(netns)
    common = ["--interface", "socketcan", "--channel", "vcan0"]
    try:
        ctl = peers.start("ctrl", *common)
        plant = peers.start("plant", *common, "--rounds", "500")
        peers.go(plant)
        pr, cr = peers.result(plant), peers.result(ctl)
    finally:
        peers.close()
    assert pr["replies"] == 500 and cr["answered"] == 500


def test_udp_multicast_stays_on_loopback_even_with_a_route_out(netns):
    """Like a host with a default route: without the guard the frames would leave through veth0."""
    _need_msgpack()
    for cmd in (("link", "add", "veth0", "type", "veth", "peer", "name", "veth1"),
                ("addr", "add", "10.231.0.1/24", "dev", "veth0"), ("link", "set", "veth0", "up"),
                ("link", "set", "veth1", "up"), ("route", "del", "224.0.0.0/4"),
                ("route", "add", "default", "via", "10.231.0.2", "dev", "veth0")):
        r = _ip("netns", "exec", netns, "ip", *cmd)
        if r.returncode != 0:
            pytest.skip(f"cannot build the veth setup ({' '.join(cmd)}): {r.stderr.strip()}")
    r = subprocess.run(["ip", "netns", "exec", netns, sys.executable, _can_peer.__file__, "leakcheck",
                        "--rounds", "200", "--port", "43214", "--dev", "veth0"], capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["received"] == 200
    # python-can's own group join may send an IGMP report or two through the routed interface;
    # none of the 200 data frames may
    assert res["dev_tx_packets"] <= 3, res


# ---------------------------------------------------------------------------------------------
# property-based: the decoders never raise and follow the documented rules; the encoders never raise
# ---------------------------------------------------------------------------------------------

FUZZ = settings(derandomize=True, database=None, deadline=None, max_examples=150,
                suppress_health_check=[HealthCheck.too_slow])
FUZZ_POLICY = FramePolicy(run_id=0x5EED_0000_0000_0009, max_seq_jump=50, max_abs_q=4.0, max_abs_dq=40.0,
                          max_abs_tau=300.0)
FUZZ_KEY = bytes(range(16))
NOW_NS, WALL_OFF_NS, WINDOW_US = 10**12, 1_700_000_000 * 10**9, 1_000_000
FLOAT_EDGES = [0.0, -0.0, 5e-324, 1.0, -1.0, 4.0, -4.0, math.nextafter(4.0, math.inf), 40.0,
               math.nextafter(40.0, math.inf), 300.0, -math.nextafter(300.0, math.inf), 3.4028234663852886e38,
               1e300, -1.7976931348623157e308, math.inf, -math.inf, math.nan]
floats = st.one_of(st.sampled_from(FLOAT_EDGES), st.floats(allow_nan=True, allow_infinity=True))
S0 = 1000  # the sequence number of the sound frame each example starts from


def _window_verdict(seq: int) -> str | None:
    d = (seq - S0) % 2**32
    if d == 0:
        return "repeated"
    if d <= FUZZ_POLICY.max_seq_jump:
        return None
    return "seq_jump" if d < 2**31 else "out_of_order"


def _values_verdict(kind: str, t: float, vals: list[float]) -> str | None:
    if not all(math.isfinite(v) for v in (t, *vals)):
        return "nonfinite"
    lims = ([FUZZ_POLICY.max_abs_q] * 2 + [FUZZ_POLICY.max_abs_dq] * 2 if kind == "state"
            else [FUZZ_POLICY.max_abs_tau] * 2)
    return "implausible" if any(abs(v) > lim for v, lim in zip(vals, lims)) else None


def _fuzz_rx(kind: str, secoc: bool) -> tuple[cw.Decoder, Any]:
    rx = cw.Decoder(kind, 2, None, True, 10**9, cb._Tx("cmd" if kind == "state" else "state", 2, True), FUZZ_POLICY,
                FUZZ_KEY if secoc else None, WINDOW_US * 1000)
    out = StateMsg(2) if kind == "state" else CmdMsg(2)
    now_us = (NOW_NS + WALL_OFF_NS) // 1000
    tx = cb._Tx(kind, 2, True, FUZZ_POLICY.run_id, FUZZ_KEY if secoc else None, clock=lambda: (now_us - 100) * 1000)
    m = tx.encode(S0, 0.5, -1, 0, [0.25, -0.25], [1.0, -1.0] if kind == "state" else None, NOW_NS - 1)[0]
    assert rx.feed(m, out, NOW_NS, WALL_OFF_NS) and rx.counters.accepted == 1
    return rx, out


def _frame_fields():
    """Fields of one frame: mostly sound, with at most one structural defect, hostile values and numbers often."""
    inbound = st.lists(st.floats(-3.9, 3.9), min_size=4, max_size=4)
    hostile = st.lists(floats, min_size=4, max_size=4)
    return st.fixed_dictionaries({
        "kind": st.sampled_from(["state", "cmd"]),
        "defect": st.sampled_from(["none"] * 8 + ["length", "good", "version", "n", "tag"]),
        "version": st.sampled_from([1, 0, 3, 255]),
        "n": st.sampled_from([1, 3, 0, 255]),
        "length": st.sampled_from([63, 65, 8, 0]),
        "flags": st.integers(0, 255),
        "seq": st.one_of(st.integers(S0 + 1, S0 + 50), st.integers(S0 + 1, S0 + 50),
                         st.sampled_from([S0, S0 + 51, S0 - 1, S0 + 2**31, S0 + 2**31 - 1, 2**32 - 1, 0]),
                         st.integers(0, 2**32 - 1)),
        "ack": st.integers(0, 2**32 - 1),
        "t": st.one_of(st.floats(0, 1e6), floats),
        "vals": st.one_of(inbound, inbound, hostile),
        "age_us": st.one_of(st.integers(-WINDOW_US, 99), st.integers(-WINDOW_US, 99),
                            st.sampled_from([99, 100, 101, WINDOW_US, WINDOW_US + 1, -WINDOW_US - 1, 2**31,
                                             2**32 + 5, -(2**32) + 5]), st.integers(-(2**40), 2**40)),
        "stamp": st.integers(0, 2**64 - 1),
    })


def _apply_defect(f: dict) -> dict:
    d = f["defect"]
    return {**f, "version": f["version"] if d == "version" else 2, "n": f["n"] if d == "n" else 2,
            "length": f["length"] if d == "length" else 64, "good": d != "good", "tag_ok": d != "tag"}


def _fuzz_start(f: dict, secoc: bool) -> tuple[dict, cw.Decoder, Any, list[float], bytearray]:
    """The example's fields with its defect applied, a receiver that has accepted one sound frame, its message,
    the four payload values to send and an empty 64-byte frame."""
    f = _apply_defect(f)
    rx, out = _fuzz_rx(f["kind"], secoc)
    vals = f["vals"] if f["kind"] == "state" else f["vals"][:2] + [0.0, 0.0]
    return f, rx, out, vals, bytearray(64)


def _fuzz_feed(f: dict, rx: cw.Decoder, out: Any, buf: bytearray, wall_off_ns: int, want: str | None) -> None:
    """Feed `buf` cut or padded to f["length"]: exactly one counter moves, `want`'s (None: accepted), and a refused
    frame leaves the message as it was."""
    data = bytes(buf[:f["length"]]) + bytes(max(0, f["length"] - 64))
    before, snapshot = dict(rx.counters.as_dict()), (out.seq, out.flags, out.t)
    got = rx.feed(can.Message(arbitration_id=rx.fd_id, data=data, is_fd=True, is_extended_id=False), out, NOW_NS,
                  wall_off_ns)
    event(f"verdict {want}")
    after = rx.counters.as_dict()
    assert sum(after[k] - before[k] for k in ("accepted", "foreign", "ignored", "bus_errors", *REJECT_KINDS)) == 1
    moved = want or "accepted"
    assert got == (want is None) and after[moved] == before[moved] + 1, (want, {k: after[k] - before[k] for k in after})
    if want is not None:
        assert (out.seq, out.flags, out.t) == snapshot
    else:
        assert out.flags == f["flags"]


@FUZZ
@given(_frame_fields())
def test_fd_decoder_follows_the_rules_on_any_fields(f):
    f, rx, out, vals, buf = _fuzz_start(f, secoc=False)
    tag = cw.run_tag(FUZZ_POLICY.run_id) if f["tag_ok"] else cw.run_tag(FUZZ_POLICY.run_id) ^ 0x5A
    cw.FD_HEADER.pack_into(buf, 0, 0, f["version"], f["n"], f["flags"], tag, f["seq"], f["ack"], f["stamp"], f["t"])
    struct.pack_into("<4d", buf, cw.FD_HEADER.size, *vals)
    crc = zlib.crc32(bytes(buf[4:]), cw._crc32_start(rx.fd_id, FUZZ_POLICY.run_id))
    struct.pack_into("<I", buf, 0, crc if f["good"] else crc ^ 0x00010000)
    if f["length"] != 64:
        want = "short"
    elif not f["good"]:
        want = "version" if f["version"] != 2 else ("foreign" if not f["tag_ok"] else "corrupt")
    elif f["version"] != 2:
        want = "version"
    elif not f["tag_ok"]:
        want = "foreign"
    elif f["n"] != 2:
        want = "joints"
    else:
        want = _values_verdict(f["kind"], f["t"], vals[:4 if f["kind"] == "state" else 2]) or _window_verdict(f["seq"])
    _fuzz_feed(f, rx, out, buf, 0, want)
    if want is None:
        assert out.seq == S0 + (f["seq"] - S0) % 2**32


@settings(FUZZ, max_examples=300)
@given(_frame_fields())
def test_secoc_decoder_follows_the_rules_on_any_fields(f):
    """Frames authentic (under the right key and run id) or not, with hostile fields and freshness values."""
    f, rx, out, vals, buf = _fuzz_start(f, secoc=True)
    now_us = (NOW_NS + WALL_OFF_NS) // 1000
    fv = now_us - f["age_us"]
    cw.SEC_HEADER.pack_into(buf, 0, f["version"], f["n"], f["flags"], 0, f["seq"], f["ack"], f["t"])
    struct.pack_into("<4d", buf, cw.SEC_VALUES_OFF, *vals)
    struct.pack_into("<I", buf, cw.SEC_FV_OFF, fv % 2**32)
    mac = cw.SecOCAuth(FUZZ_KEY if f["good"] else bytes(16), rx.fd_id, FUZZ_POLICY.run_id).mac(bytes(buf[:52]), fv)
    buf[cw.SEC_MAC_OFF:] = mac
    seen_age = (f["age_us"] + 2**31) % 2**32 - 2**31  # what the receiver rebuilds from the 32 bits sent
    if f["length"] != 64:
        want = "short"
    elif abs(seen_age) > WINDOW_US:
        want = "stale"
    elif not f["good"] or seen_age != f["age_us"]:
        want = "auth"
    elif f["version"] != 2:
        want = "version"
    elif f["n"] != 2:
        want = "joints"
    elif f["age_us"] >= 100:  # not newer than the sound frame accepted first
        want = "repeated" if f["age_us"] == 100 else "out_of_order"
    else:
        want = _values_verdict(f["kind"], f["t"], vals[:4 if f["kind"] == "state" else 2]) or _window_verdict(f["seq"])
    _fuzz_feed(f, rx, out, buf, WALL_OFF_NS, want)
    if want is None:
        assert out.stamp_ns == NOW_NS - f["age_us"] * 1000 and rx.last_fv == fv


@FUZZ
@given(st.sampled_from([cw.ID_STATE_HEAD, cw.ID_STATE_J0, cw.ID_STATE_J0 + 1, cw.ID_STATE_J0 + 7, cw.ID_CMD_HEAD,
                        cw.ID_STATE_FD64, cw.ID_STATE_SEC64, 0x7FF, 0]) | st.integers(0, 2**29 + 5),
       st.binary(max_size=70), st.booleans(), st.booleans(), st.booleans(),
       st.one_of(st.sampled_from([math.nan, math.inf, -1.0, 0.0, 1e300]), st.floats()),
       st.sampled_from(["classic", "fd", "secoc"]))
def test_any_frame_on_any_port_is_counted_and_never_raises(aid, data, ext, remote, err, ts, mode):
    rx = cw.Decoder("state", 2, 10**9, mode != "classic", 10**9, cb._Tx("cmd", 2, mode != "classic"), FUZZ_POLICY,
                FUZZ_KEY if mode == "secoc" else None)
    out = StateMsg(2)
    msg = can.Message(arbitration_id=aid, data=data, is_extended_id=ext or aid > 0x7FF, is_remote_frame=remote,
                      is_error_frame=err, is_fd=len(data) > 8, timestamp=ts, check=False)
    for _ in range(2):
        c0 = dict(rx.counters.as_dict())
        got = rx.feed(msg, out, NOW_NS, WALL_OFF_NS)
        c1 = rx.counters.as_dict()
        assert not got or c1["accepted"] == c0["accepted"] + 1
        assert all(c1[k] >= c0[k] for k in c1)
        if got:  # whatever was accepted is within the bounds
            assert np.all(np.abs(out.q) <= FUZZ_POLICY.max_abs_q) and np.all(np.abs(out.dq) <= FUZZ_POLICY.max_abs_dq)


def test_classic_quantisation_saturates_a_value_beyond_the_float_range_once_scaled():
    # found by the fuzz below (a random, not a derandomized, run): 1.37e303 / DQ_SCALE is inf
    assert cw._quantise(1.3715310171984222e303, 1.0 / cw.DQ_SCALE, cw.DQ_RAW_MAX, cw.DQ_NAN) == (cw.DQ_RAW_MAX, True)
    assert cw._quantise(-1.7e308, 1.0 / cw.Q_SCALE, cw.Q_RAW_MAX, cw.Q_NAN)[0] == -cw.Q_RAW_MAX
    tx = cb._Tx("state", 2, False, FUZZ_POLICY.run_id, None)
    assert len(tx.encode(0, 0.0, 0, 0, [0.0, 0.0], [0.0, 1.3715310171984222e303], 0)) == 3


@FUZZ
@given(st.sampled_from(["classic", "fd", "secoc"]), st.sampled_from(["state", "cmd"]),
       st.integers(-(2**80), 2**80), floats, st.integers(-(2**80), 2**80), st.integers(-(2**80), 2**80),
       st.lists(floats, min_size=8, max_size=8), st.integers(-(2**80), 2**80))
def test_encoders_never_raise_on_any_message_field(mode, kind, seq, t, ack, flags, vals, stamp):
    for n in (2, 4):
        tx = cb._Tx(kind, n, mode != "classic", FUZZ_POLICY.run_id, FUZZ_KEY if mode == "secoc" else None)
        msgs = tx.encode(seq, t, ack, flags, vals[:n], vals[n:2 * n] if kind == "state" else None, stamp)
        assert msgs and all(len(m.data) == (8 if mode == "classic" else 64) for m in msgs)


def test_the_wire_module_has_no_bus_and_no_io():
    """rt_link.can_wire (and rt_link.zenoh_config) import neither python-can, zenoh nor socket."""
    code = ("import sys, rt_link.can_wire, rt_link.zenoh_config; "
            "print(sorted(m for m in ('can', 'cantools', 'zenoh', 'socket') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "[]", (r.stdout, r.stderr)


@pytest.mark.parametrize("mode", ["classic", "fd", "secoc"])
def test_encoder_frames_decode_without_a_bus(mode):
    """The pure encoder's frames (WireFrame) through the pure decoder: the message, acks and stamps come back."""
    fd, key = mode != "classic", FUZZ_KEY if mode == "secoc" else None
    now = [NOW_NS]  # the receiver's CLOCK_MONOTONIC; the sender's CLOCK_REALTIME is WALL_OFF_NS ahead of it
    tx = cw.Encoder("state", 2, fd, FUZZ_POLICY.run_id, key, clock=lambda: now[0] + WALL_OFF_NS, now=lambda: 7)
    back = cw.Encoder("cmd", 2, fd, FUZZ_POLICY.run_id, key)
    rx = cw.Decoder("state", 2, None, fd, 10**9, back, FUZZ_POLICY, key)
    back.last_seq = 40  # the commands this side sent (the acks below are in their space)
    st, out = StateMsg(2), StateMsg(2)
    for seq in range(5):
        st.seq, st.t, st.cmd_seq, st.flags = 100 + seq, 0.25 * seq, 36 + seq, PLANT_LIMITED
        st.q[:], st.dq[:] = [0.5, -1.25], [3.0, 0.125 * seq]
        frames = tx.encode_msg(st)
        assert all(isinstance(f, cw.WireFrame) and f.is_fd == fd for f in frames) and len(frames) == (1 if fd else 3)
        got = [rx.feed(f, out, now[0], WALL_OFF_NS) for f in frames]
        assert got == [False] * (len(frames) - 1) + [True]
        assert (out.seq, out.t, out.cmd_seq, out.flags) == (st.seq, st.t, st.cmd_seq, st.flags)
        assert list(out.q) == list(st.q) and list(out.dq) == list(st.dq)  # all exact in every layout
        # classic: the receive time (no interface timestamp: now); FD: the sender's stamp; SecOC: its freshness
        assert out.stamp_ns == (7 if mode == "fd" else now[0])
        now[0] += 1000
    assert rx.counters.accepted == 5 and rx.counters.total_rejected() == 0
