"""CAN for n joints: 6 (UR5), 7 (Franka Panda) and 8 (the most) in every format, on real python-can buses; the DBC
for every joint count; the counters of a 7-joint link; the worst-case bus load and the check that refuses a bus
too slow for the configuration."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import _bus_helpers
import _can_peer
import can
import can_load
import numpy as np
import pytest
import test_can
from _sim_clock import SimTime
from test_can import Injector, vcfg

from rt_link import can_bus as cb
from rt_link import can_wire as cw
from rt_link.base import REJECT_KINDS, CmdMsg, FramePolicy, StateMsg

ROOT = Path(__file__).resolve().parents[1]
MS = 1_000_000
MODES = ("classic", "fd", "secoc")
F32_REL = 2.0**-24  # float32 round to nearest: |x - f32(x)| <= 2^-24 |x|
rng = np.random.default_rng(20250611)
db = test_can.db  # the fixture: rtctrl.dbc through cantools
netns = _bus_helpers.netns  # the fixture: a private network namespace


@pytest.fixture
def key(tmp_path: Path) -> Path:
    p = tmp_path / "secoc.key"
    cb.make_secoc_key(p)
    return p


def mode_cfg(mode: str, key: Path | None = None) -> cb.CanConfig:
    """A virtual-bus config of its own channel in one of MODES."""
    if mode == "secoc":
        return vcfg(fd=True, secoc=True, secoc_key=str(key))
    return vcfg(fd=mode == "fd")


def quantised(x: np.ndarray, mode: str, scale: float, raw_max: int, nan: int) -> np.ndarray:
    """What the documented quantisation makes of x for more than 4 joints: classic, raw = round half to even
    (x / LSB), clipped; FD and SecOC, the nearest float32."""
    if mode == "classic":
        return np.array([cw._quantise(float(v), 1.0 / scale, raw_max, nan)[0] * scale for v in x])
    return x.astype(np.float32).astype(float)


def bound(x: np.ndarray, mode: str, scale: float) -> np.ndarray:
    """The documented quantisation error: half an LSB (classic), 2^-24 |x| (float32)."""
    return np.full(len(x), scale / 2) if mode == "classic" else F32_REL * np.abs(x)


# ---------------------------------------------------------------------------------------------
# the DBC describes every frame of every joint count
# ---------------------------------------------------------------------------------------------


def _value_names(kind: str, n: int, frames: int, k: int) -> list[str]:
    """The DBC signal names of frame k's values (of `frames`) for n joints."""
    if kind == "cmd":
        return [f"Tau{j}" for j in range(n)]
    if frames == 2:
        return [f"{'Q' if k == 0 else 'DQ'}{j}" for j in range(n)]
    suffix = f"_N{n}" if n in (1, 3) else ""  # the layouts multiplexed on Joints
    return [f"Q{j}{suffix}" for j in range(n)] + [f"DQ{j}{suffix}" for j in range(n)]


@pytest.mark.parametrize("secoc", [False, True], ids=["fd", "secoc"])
@pytest.mark.parametrize("kind", ["state", "cmd"])
@pytest.mark.parametrize("n", range(1, cw.MAX_JOINTS + 1))
def test_dbc_decodes_every_fd_frame_of_every_joint_count(db, n, kind, secoc):
    run_id = 0x0DDF_0000_0000_0007
    tx = cb._Tx(kind, n, fd=True, run_id=run_id, key=os.urandom(16) if secoc else None)
    a, b = rng.normal(0, 3, n), rng.normal(0, 30, n)
    frames = tx.encode(77, 1.25, 40, 3, a, b if kind == "state" else None, 12345)
    assert [f.arbitration_id for f in frames] == list(tx.fd_ids) == list(cw.fd_frames(kind, n, secoc)[0])
    want_frames = 2 if kind == "state" and n > 4 else 1
    assert len(frames) == want_frames
    for k, f in enumerate(frames):
        m = db.get_message_by_frame_id(f.arbitration_id)
        data = bytes(f.data)
        dec = m.decode(data)
        assert (dec["Joints"], dec["Seq"], dec["Ack"], dec["Flags"], dec["Time"]) == (n, 77, 40, 3, 1.25)
        vals = (a if k == 0 else b) if want_frames == 2 else (np.concatenate([a, b]) if kind == "state" else a)
        want = vals if cw.fd_frames(kind, n, secoc)[1] == "d" else vals.astype(np.float32).astype(float)
        assert [dec[x] for x in _value_names(kind, n, want_frames, k)] == list(want)
        # what the DBC lists beyond the values is zero padding, and cantools re-encodes the very bytes
        rest = [v for x, v in dec.items() if x.startswith(("Q", "DQ", "Tau"))
                and x not in _value_names(kind, n, want_frames, k)]
        assert all(v == 0.0 for v in rest)
        assert m.encode(dec) == data


def test_classic_frames_of_eight_joints_are_the_dbc_joint_frames(db):
    tx = cb._Tx("state", 8, fd=False)
    q, dq = rng.uniform(-30, 30, 8), rng.uniform(-60, 60, 8)
    frames = tx.encode(5, 0.5, -1, 0, q, dq, 0)
    assert [f.arbitration_id for f in frames] == [cw.ID_STATE_HEAD] + [cw.ID_STATE_J0 + j for j in range(8)]
    for j, f in enumerate(frames[1:]):
        dec = db.get_message_by_frame_id(f.arbitration_id).decode(bytes(f.data))
        assert dec["Joint"] == j and dec["Counter"] == 5
        assert abs(dec["Q"] - q[j]) <= cw.Q_SCALE / 2 and abs(dec["DQ"] - dq[j]) <= cw.DQ_SCALE / 2


# ---------------------------------------------------------------------------------------------
# port pairs for 6, 7 and 8 joints on a real python-can bus
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [6, 7, cw.MAX_JOINTS])
@pytest.mark.parametrize("mode", MODES)
def test_port_pair_carries_n_joints_within_the_documented_resolution(mode, n, key):
    """Every value arrives as the documented quantiser makes it (exactly), so within its bound; acks, counters."""
    cfg = mode_cfg(mode, key)
    pol = FramePolicy(run_id=77)
    ctl, plant = cb.open_controller(cfg, n, None, pol), cb.open_plant(cfg, n, None, pol)
    st, rs, cmd, rc = StateMsg(n), StateMsg(n), CmdMsg(n), CmdMsg(n)
    rounds = 150
    worst = {"q": 0.0, "dq": 0.0, "tau": 0.0}
    try:
        for i in range(rounds):
            st.seq, st.t, st.cmd_seq = i, i * 1e-3, 1000 + i - 1 if i else -1  # the command applied last
            st.q[:], st.dq[:] = rng.uniform(-cw.Q_MAX, cw.Q_MAX, n), rng.uniform(-cw.DQ_MAX, cw.DQ_MAX, n)
            plant.send_state(st)
            assert ctl.wait_state(rs, 1.0), (i, ctl.counters.as_dict())
            assert (rs.seq, rs.cmd_seq) == (i, st.cmd_seq) and abs(rs.t - st.t) <= 0.5e-6
            for name, got, sent, sc, rmax, nan in (("q", rs.q, st.q, cw.Q_SCALE, cw.Q_RAW_MAX, cw.Q_NAN),
                                                   ("dq", rs.dq, st.dq, cw.DQ_SCALE, cw.DQ_RAW_MAX, cw.DQ_NAN)):
                assert list(got) == list(quantised(sent, mode, sc, rmax, nan)), name
                assert np.all(np.abs(got - sent) <= bound(sent, mode, sc)), name
                worst[name] = max(worst[name], float(np.abs(got - sent).max()))
            cmd.seq, cmd.state_seq, cmd.t = 1000 + i, rs.seq, rs.t
            cmd.tau[:] = rng.uniform(-300.0, 300.0, n)
            ctl.send_cmd(cmd)
            assert plant.wait_cmd(rc, 1.0), (i, plant.counters.as_dict())
            assert (rc.seq, rc.state_seq) == (1000 + i, i)
            assert list(rc.tau) == list(quantised(cmd.tau, mode, cw.TAU_SCALE, cw.TAU_RAW_MAX, cw.TAU_NAN))
            assert np.all(np.abs(rc.tau - cmd.tau) <= bound(cmd.tau, mode, cw.TAU_SCALE))
            worst["tau"] = max(worst["tau"], float(np.abs(rc.tau - cmd.tau).max()))
    finally:
        ctl.close()
        plant.close()
    for c in (ctl.counters.as_dict(), plant.counters.as_dict()):
        assert c["accepted"] == rounds and c["seq_gaps"] == 0 and c["incomplete"] == 0 and c["orphan"] == 0
        assert sum(c[k] for k in REJECT_KINDS) == 0 and c["foreign"] == 0
    print(f"\n{mode} n = {n}: worst quantisation error q {worst['q']:.2e} rad, dq {worst['dq']:.2e} rad/s, "
          f"tau {worst['tau']:.2e} N.m")


@pytest.mark.parametrize("mode", MODES)
def test_more_joints_than_any_format_carries_is_one_line(mode, key):
    for n in (0, cw.MAX_JOINTS + 1, 255):
        for opener in (cb.open_controller, cb.open_plant):
            with pytest.raises(ValueError) as ei:
                opener(mode_cfg(mode, key), n)
            assert str(ei.value) == (f"CAN: joint count must be 1..8 (classic, FD and SecOC frames carry at most 8 "
                                     f"joints), got {n}")


# across processes: udp_multicast inside a network namespace (tests/_can_peer.py, as test_can does)


@pytest.mark.parametrize("mode", MODES)
def test_seven_joints_across_processes(netns, mode, key):
    why = _can_peer.need_msgpack()
    if why:
        pytest.skip(why)
    n, rounds = 7, 500
    peers = _can_peer.Peers(netns)
    common = ["--interface", "udp_multicast", "--channel", cb.UDP_DEFAULT_GROUP, "--port", "43413", "--n", str(n),
              "--run-id", "4242"]
    if mode != "classic":
        common.append("--fd")
    if mode == "secoc":
        common += ["--secoc-key", str(key)]
    try:
        ctl = peers.start("ctrl", *common)
        plant = peers.start("plant", *common, "--rounds", str(rounds))
        peers.go(plant)
        pr, cr = peers.result(plant), peers.result(ctl)
    finally:
        peers.close()
    # UDP may drop a datagram when a receive buffer overflows on a busy host: a lost round is a timeout
    lost = pr["timeouts"]
    assert pr["replies"] + lost == rounds and lost <= rounds // 100 and pr["wrong_ack"] == 0
    assert cr["answered"] >= pr["replies"] and cr["bad_cmd_seq"] <= lost
    # the peer's values: |q| <= 1 rad, |dq| <= 20 rad/s, tau = 100 q - 7 dq (|tau| <= 240 N.m)
    if mode == "classic":
        assert cr["max_q_err"] <= cw.Q_SCALE / 2 and cr["max_dq_err"] <= cw.DQ_SCALE / 2
        assert pr["max_tau_err"] <= 100 * cw.Q_SCALE / 2 + 7 * cw.DQ_SCALE / 2 + cw.TAU_SCALE / 2
    else:
        assert cr["max_q_err"] <= F32_REL and cr["max_dq_err"] <= 20 * F32_REL
        assert pr["max_tau_err"] <= 100 * F32_REL + 7 * 20 * F32_REL + 240 * F32_REL
    pc, cc = pr["counters"], cr["counters"]
    assert pc["accepted"] == pr["replies"] and cc["accepted"] >= pr["replies"]
    assert pc["seq_gaps"] <= lost and cc["seq_gaps"] <= lost
    for c in (pc, cc):
        assert sum(c[k] for k in REJECT_KINDS) == 0 and c["foreign"] == 0 and c["orphan"] == 0
    print(f"\nudp_multicast {mode}, 7 joints across processes: round trip p50 {pr['rtt_p50_us']:.0f} us, "
          f"p99 {pr['rtt_p99_us']:.0f} us")


# ---------------------------------------------------------------------------------------------
# the counters of a 7-joint link
# ---------------------------------------------------------------------------------------------


class Delta:
    """What moved in a port's counters since the last call."""

    def __init__(self, port: cb.CanPort) -> None:
        self.c = port.counters
        self.before = dict(self.c.as_dict())

    def __call__(self) -> dict[str, int]:
        now = self.c.as_dict()
        d = {k: now[k] - self.before[k] for k in now if now[k] != self.before[k]}
        self.before = now
        return d


def test_classic_counters_at_seven_joints():
    cfg = vcfg()
    port = cb.open_controller(cfg, 7, stale_ns=1_000_000_000)
    inj = Injector(cfg.channel, n=7)
    out = StateMsg(7)
    delta = Delta(port)
    try:
        inj.send(*inj.state_frames(10))
        assert port.poll_state(out) and out.seq == 10 and list(out.q) == [0.25] * 7
        assert delta() == {"accepted": 1}
        # the last joint frame lost: the cycle is cut by the next HEAD, the message is a gap
        inj.send(*inj.state_frames(11)[:-1], *inj.state_frames(12))
        assert port.poll_state(out) and out.seq == 12
        assert delta() == {"incomplete": 1, "accepted": 1, "seq_gaps": 1}
        # joint 3 twice: repeated, the cycle still completes; a lost HEAD: its 7 joint frames are orphans
        f = inj.state_frames(13)
        inj.send(*f[:4], f[4], *f[4:], *inj.state_frames(14)[1:], *inj.state_frames(15))
        assert port.poll_state(out) and out.seq == 15
        assert delta() == {"repeated": 1, "accepted": 2, "orphan": 7, "seq_gaps": 1}
        # a sound frame of joint 7 (an 8th joint), a flipped bit in joint 5, a cycle that waited too long,
        # an older cycle
        j7 = cw.ID_STATE_J0 + 7
        f = inj.state_frames(16)
        bad = bytearray(f[6].data)
        bad[3] ^= 0x04
        f[6] = can.Message(arbitration_id=f[6].arbitration_id, data=bytes(bad), is_extended_id=False,
                           timestamp=time.time())
        inj.send(can.Message(arbitration_id=j7, data=cw.pack_state_joint(j7, 16, 7, 0, 0), is_extended_id=False,
                             timestamp=time.time()), *f)
        inj.send(*inj.state_frames(17, age_s=5.0), *inj.state_frames(14))
        assert not port.poll_state(out)
        assert delta() == {"joints": 1, "corrupt": 1, "incomplete": 1, "stale": 1, "out_of_order": 1}
        inj.send(*inj.state_frames(18))
        assert port.poll_state(out) and out.seq == 18 and delta() == {"accepted": 1, "seq_gaps": 2}
    finally:
        inj.close()
        port.close()


def test_fd_split_state_counters_at_seven_joints():
    """The two frames of a 7-joint FD state: lost, repeated, reordered, mixed, damaged, replayed, late, foreign n."""
    n, run_id = 7, 31
    clock = SimTime()
    cfg = vcfg(fd=True)
    port = cb.open_controller(cfg, n, stale_ns=50 * MS, policy=FramePolicy(run_id=run_id), now=clock.read)
    bus = can.Bus(interface="virtual", channel=cfg.channel)
    out = StateMsg(n)
    delta = Delta(port)
    q, dq = np.linspace(-1.5, 1.5, n), np.linspace(-20.0, 20.0, n)

    def msg(seq: int, ago_ns: int = 0, joints: int = n) -> list[can.Message]:
        tx = cb._Tx("state", joints, fd=True, run_id=run_id)
        return tx.encode(seq, seq * 1e-3, -1, 0, q[:joints], dq[:joints], clock.now - ago_ns)

    def send(*frames: can.Message) -> bool:
        for f in frames:
            bus.send(f)
        return port.poll_state(out)

    try:
        assert send(*msg(0)) and out.seq == 0
        assert list(out.q) == list(q.astype(np.float32)) and list(out.dq) == list(dq.astype(np.float32))
        assert delta() == {"accepted": 1}
        a, _ = msg(1)
        assert send(a, *msg(2)) and out.seq == 2  # the dq frame of 1 lost
        assert delta() == {"incomplete": 1, "accepted": 1, "seq_gaps": 1}
        a, b = msg(3)
        assert send(a, a, b) and out.seq == 3 and delta() == {"repeated": 1, "accepted": 1}
        a, b = msg(4)
        assert send(b, a) and out.seq == 4 and delta() == {"accepted": 1}  # dq first: either order completes
        a, b = msg(5)
        flipped = bytearray(a.data)
        flipped[40] ^= 0x01  # one bit of q2
        a5 = can.Message(arbitration_id=a.arbitration_id, data=bytes(flipped), is_fd=True, is_extended_id=False)
        assert send(a5, b, *msg(6)) and out.seq == 6  # the q frame damaged: 5 is lost
        assert delta() == {"corrupt": 1, "incomplete": 1, "accepted": 1, "seq_gaps": 1}
        assert not send(*msg(6)) and delta() == {"repeated": 1}  # the whole message again: the window says so
        a7, _ = msg(7)
        a8, b8 = msg(8)
        assert send(a7, b8, a8) and out.seq == 8  # frames of two messages mixed: 7 is dropped, 8 completes
        assert delta() == {"incomplete": 1, "accepted": 1, "seq_gaps": 1}
        for _ in range(3):
            clock.work(MS)
        assert not send(*msg(9, ago_ns=50 * MS + 1)) and delta() == {"stale": 2}  # both frames too late
        assert not send(*msg(10, joints=5)) and delta() == {"joints": 2}  # a 5-joint sender on our IDs
        assert not send(*msg(4)) and delta() == {"out_of_order": 1}
        assert send(*msg(11)) and out.seq == 11 and delta() == {"accepted": 1, "seq_gaps": 2}
    finally:
        bus.shutdown()
        port.close()


def test_secoc_split_state_counters_at_seven_joints(key):
    n, run_id = 7, 32
    k = cb.load_secoc_key(key)
    cfg = vcfg(fd=True, secoc=True, secoc_key=str(key))
    port = cb.open_controller(cfg, n, policy=FramePolicy(run_id=run_id))
    bus = can.Bus(interface="virtual", channel=cfg.channel)
    out = StateMsg(n)
    delta = Delta(port)
    q, dq = np.linspace(-1.0, 1.0, n), np.linspace(-9.0, 9.0, n)
    tx = cb._Tx("state", n, fd=True, run_id=run_id, key=k)

    def msg(seq: int, sender: cb._Tx = tx) -> list[can.Message]:
        return sender.encode(seq, seq * 1e-3, -1, 0, q, dq, 0)

    def send(*frames: can.Message) -> bool:
        for f in frames:
            bus.send(f)
        return port.poll_state(out)

    try:
        assert send(*msg(0)) and out.seq == 0 and delta() == {"accepted": 1}
        assert list(out.dq) == list(dq.astype(np.float32))
        fvs = [int.from_bytes(f.data[cw.SEC_FV_OFF:cw.SEC_MAC_OFF], "little") for f in tx.msgs]
        assert fvs[1] == (tx.last_fv & 0xFFFFFFFF) and fvs[0] != fvs[1]  # each frame its own freshness value
        forged = cb._Tx("state", n, fd=True, run_id=run_id, key=os.urandom(16))
        assert not send(*msg(1, forged)) and delta() == {"auth": 2}
        a, b = msg(2)
        assert send(a, *msg(3)) and out.seq == 3  # the dq frame of 2 lost
        assert delta() == {"incomplete": 1, "accepted": 1, "seq_gaps": 2}
        assert not send(a) and delta() == {"out_of_order": 1}  # an authentic frame replayed: its FV is old
        assert send(*msg(4), tx.msgs[1]) and out.seq == 4  # the dq frame twice: the same freshness value
        assert delta() == {"accepted": 1, "repeated": 1}
        late = cb._Tx("state", n, fd=True, run_id=run_id, key=k, clock=lambda: time.time_ns() - 5 * 10**9)
        assert not send(*msg(5, late)) and delta() == {"stale": 2}  # outside the freshness window
        assert send(*msg(6)) and out.seq == 6 and delta() == {"accepted": 1, "seq_gaps": 1}
    finally:
        bus.shutdown()
        port.close()


# ---------------------------------------------------------------------------------------------
# bus load
# ---------------------------------------------------------------------------------------------


def _crc15(bits: list[int]) -> list[int]:
    """CAN's CRC-15 (polynomial 0x4599) of a bit list, 15 bits, most significant first."""
    reg = 0
    for b in bits:
        fb = b ^ ((reg >> 14) & 1)
        reg = (reg << 1) & 0x7FFF
        if fb:
            reg ^= 0x4599
    return [(reg >> (14 - i)) & 1 for i in range(15)]


def _stuffed(bits: list[int]) -> int:
    """How many stuff bits a transmitter inserts into `bits` (one after every 5 equal bits, stuff bits counted)."""
    count, run, last = 0, 0, None
    for b in bits:
        run = run + 1 if b == last else 1
        last = b
        if run == 5:
            count += 1
            last, run = 1 - b, 1  # the stuff bit, of the other value, starts the next run
    return count


def test_classic_frame_bits_bound_every_real_frame():
    """The worst-case length holds for real frames (bit-stuffed SOF .. CRC, an independent frame builder), and
    without stuffing it is the standard's 47 + 8 L bits."""
    patterns = [bytes(8), b"\xff" * 8, b"\x0f\x0f\xf0\xf0\x0f\x0f\xf0\xf0", b"\x78\x3c\x1e\x0f" * 2]
    patterns += [rng.bytes(8) for _ in range(300)]
    worst = 0
    for k, data in enumerate(patterns):
        for length in (8, int(k % 9)):
            body = data[:length]
            can_id = [0x100, 0x181, 0x188, 0x000, 0x7FF][k % 5]
            bits = [0] + [(can_id >> (10 - i)) & 1 for i in range(11)] + [0, 0, 0]  # SOF, ID, RTR, IDE, r0
            bits += [(length >> (3 - i)) & 1 for i in range(4)]
            bits += [(byte >> (7 - i)) & 1 for byte in body for i in range(8)]
            bits += _crc15(bits)
            assert len(bits) == 34 + 8 * length
            total = len(bits) + _stuffed(bits) + 13  # + CRC delimiter, ACK slot and delimiter, EOF, IFS
            assert total <= cw.classic_frame_bits(length), (data.hex(), length)
            if length == 8:
                worst = max(worst, total)
    assert cw.classic_frame_bits(8) == 135 and cw.classic_frame_bits(0) - (34 - 1) // 4 == 47
    assert 111 < worst <= 135


def test_fd_frame_bits():
    arb, data = cw.fd_frame_bits(64)
    assert (arb, data) == (34, 678)
    # without stuffing: 17 + 13 at the arbitration rate; ESI, DLC, 512 data bits, stuff count, CRC-21 and its 7
    # fixed stuff bits at the data rate
    assert arb - 4 == 30 and data - ((22 + 512 - 1) // 4 - 4) == 1 + 4 + 512 + 4 + 21 + 7
    assert cw.fd_frame_bits(8) == (34, 5 + 64 + 4 + 17 + 6 + (22 + 64 - 1) // 4 - 4)


def test_bus_load_of_a_control_period():
    assert cw.frames_per_period(2) == (3, 3) and cw.frames_per_period(7) == (8, 8)
    for fmt in ("fd", "secoc"):
        assert [cw.frames_per_period(n, fmt) for n in (1, 4, 5, 7, 8)] == [(1, 1), (1, 1), (2, 1), (2, 1), (2, 1)]
    classic2 = cw.bus_load(2, 1000.0, 1_000_000)
    assert (classic2.frames, classic2.bits) == (6, 6 * 135) and classic2.load == pytest.approx(0.81)
    panda = cw.bus_load(7, 1000.0, 1_000_000)
    assert panda.load == pytest.approx(2.16) and int(panda.max_rate_hz) == 462
    fd = cw.bus_load(7, 1000.0, 1_000_000, "fd", 5_000_000)
    assert fd.frames == 3 and fd.busy_s == pytest.approx(3 * (34e-6 + 678 / 5e6))
    assert cw.bus_load(7, 1000.0, 1_000_000, "secoc", 5_000_000).busy_s == fd.busy_s  # the same 64-byte frames
    assert cw.bus_load(7, 1000.0, 1_000_000, "fd").busy_s == pytest.approx(3 * 712e-6)  # no bit-rate switch
    assert cw.bus_load(7, 500.0, 1_000_000).load == pytest.approx(panda.load / 2)
    loads = [cw.bus_load(n, 1000.0, 1_000_000).load for n in range(1, 9)]
    assert loads == sorted(loads)
    for bad in ((0, 1000.0, 1_000_000, "classic"), (9, 1000.0, 1_000_000, "fd"), (2, 0.0, 1_000_000, "classic"),
                (2, math.nan, 1_000_000, "classic"), (2, 1000.0, 0, "classic"), (2, 1000.0, 1_000_000, "flexray")):
        with pytest.raises(ValueError):
            cw.bus_load(*bad)


def test_check_bus_load_refuses_over_100_and_warns_over_80_percent():
    with pytest.raises(ValueError) as ei:
        cw.check_bus_load(7, 1000.0, 1_000_000, "classic")
    msg = str(ei.value)
    assert "\n" not in msg and msg.startswith("CAN: 7 joints at 1000 Hz over classic CAN at 1 Mbit/s need 216 %")
    assert "use CAN FD (bus.can.fd = true)" in msg and "at most 462 Hz" in msg
    with pytest.raises(ValueError, match=r"over CAN FD at 1/1 Mbit/s need 214 % .*bus.can.data_bitrate"):
        cw.check_bus_load(7, 1000.0, 1_000_000, "fd")
    with pytest.raises(ValueError, match="CAN FD SecOC at 1/5 Mbit/s need 102 %"):
        cw.check_bus_load(7, 2000.0, 1_000_000, "secoc", 5_000_000)
    warn = cw.check_bus_load(2, 1000.0, 1_000_000, "classic")
    assert warn.startswith("CAN: 2 joints at 1000 Hz over classic CAN at 1 Mbit/s need 81 %")
    assert cw.check_bus_load(7, 1000.0, 1_000_000, "fd", 5_000_000) == ""
    assert cw.check_bus_load(1, 1000.0, 1_000_000, "classic") == ""  # 54 %


def test_which_buses_are_checked_and_how(monkeypatch):
    """No bit rate, no check (virtual, udp_multicast, a vcan link); SocketCAN at the kernel's bit rates, else
    at the config's; an FD data bit rate that is not known is refused only when no data phase would do."""
    assert cb.load_notes(cb.CanConfig(interface="virtual", rate_hz=20_000.0), 8) == []
    assert cb.load_notes(cb.CanConfig(interface="udp_multicast", rate_hz=20_000.0), 8) == []
    assert cb.load_notes(cb.CanConfig(interface="pcan", rate_hz=0.0), 8) == []  # no rate: nothing to check
    classic = cb.CanConfig(interface="pcan", channel="PCAN_USBBUS1", rate_hz=1000.0)
    with pytest.raises(cb.CanBusError, match="7 joints at 1000 Hz over classic CAN at 1 Mbit/s need 216 %"):
        cb.load_notes(classic, 7)
    (note,) = cb.load_notes(classic, 7, rate_hz=400.0)
    assert note.startswith("CAN: 7 joints at 400 Hz over classic CAN at 1 Mbit/s need 86 %")
    fd = cb.CanConfig(interface="pcan", channel="PCAN_USBBUS1", fd=True, data_bitrate=5_000_000, rate_hz=1000.0)
    assert cb.load_notes(fd, 7) == []
    unknown = cb.CanConfig(interface="pcan", channel="PCAN_USBBUS1", fd=True, rate_hz=1000.0)
    (note,) = cb.load_notes(unknown, 7)
    assert note.startswith("CAN: the CAN FD data bit rate of pcan") and "not checked" in note
    with pytest.raises(cb.CanBusError, match="at 1/8 Mbit/s need 107 %"):
        cb.load_notes(unknown, 7, rate_hz=3000.0)  # no data phase up to 8 Mbit/s carries it
    # SocketCAN: what the kernel says of the link wins over the config
    sock = cb.CanConfig(interface="socketcan", channel="can0", fd=True, rate_hz=1000.0)
    monkeypatch.setattr(cb, "link_bitrates", lambda ch: (1_000_000, 2_000_000))
    (note,) = cb.load_notes(sock, 7, rate_hz=800.0)
    assert "7 joints at 800 Hz over CAN FD at 1/2 Mbit/s need 90 %" in note
    with pytest.raises(cb.CanBusError, match="at 1/2 Mbit/s need 112 %"):
        cb.load_notes(sock, 7)
    monkeypatch.setattr(cb, "link_bitrates", lambda ch: (0, 0))  # a vcan link
    assert cb.load_notes(sock, 8, rate_hz=20_000.0) == []
    monkeypatch.setattr(cb, "link_bitrates", lambda ch: None)  # unknown: the config's bit rates
    assert cb.load_notes(cb.CanConfig(interface="socketcan", channel="can0", rate_hz=1000.0), 2)[0].startswith(
        "CAN: 2 joints at 1000 Hz over classic CAN at 1 Mbit/s need 81 %")


def test_kernel_link_bitrates_from_ip_json():
    can0 = [{"ifname": "can0", "link_type": "can", "linkinfo": {"info_kind": "can", "info_data": {
        "ctrlmode": ["FD"], "state": "ERROR-ACTIVE", "restart_ms": 100,
        "bittiming": {"bitrate": 1000000, "sample_point": "0.800", "tq": 25},
        "data_bittiming": {"bitrate": 5000000, "sample_point": "0.750", "tq": 25}, "clock": 80000000}}}]
    assert cb.parse_link_bitrates(json.dumps(can0)) == (1_000_000, 5_000_000)
    del can0[0]["linkinfo"]["info_data"]["data_bittiming"]
    assert cb.parse_link_bitrates(json.dumps(can0)) == (1_000_000, 0)
    vcan = [{"ifname": "vcan0", "link_type": "can", "linkinfo": {"info_kind": "vcan"}}]
    assert cb.parse_link_bitrates(json.dumps(vcan)) == (0, 0)
    for bad in ("", "[]", "{}", "not json", json.dumps([{"ifname": "eth0"}]), json.dumps([{"linkinfo": 3}])):
        assert cb.parse_link_bitrates(bad) is None
    assert cb.link_bitrates("no-such-link-here") is None


def test_a_port_on_a_bus_too_slow_is_refused_before_it_opens():
    cfg = cb.CanConfig(interface="socketcan", channel="rtctrl-nope0", rate_hz=1000.0)
    with pytest.raises(cb.CanBusError) as ei:
        cb.open_controller(cfg, 7)
    assert str(ei.value).startswith("CAN: 7 joints at 1000 Hz over classic CAN at 1 Mbit/s need 216 % of the bus")
    with pytest.raises(cb.CanBusError, match="cannot open socketcan channel"):  # 2 joints pass the load check
        cb.open_controller(cfg, 2)
    port = cb.open_controller(vcfg(rate_hz=20_000.0), 8)  # virtual: no bit rate, nothing refused
    assert port.load_notes == []
    port.close()


def test_the_rate_comes_from_the_config():
    from rt_ctrl.config import load_config

    cfg = load_config("paper-case1")
    assert cb.CanConfig.from_config(cfg).rate_hz == float(cfg.section("run")["rate_hz"]) == 1000.0
    assert cb.CanConfig.coerce({"interface": "virtual"}).rate_hz == 0.0


def test_the_table_in_the_docs_is_the_functions():
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "can_load.py")], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    doc = (ROOT / "docs" / "can.md").read_text()
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 2 + len(can_load.BUSES) and all(line in doc for line in lines)
    assert "7-joint Franka Panda (and the 6-joint UR5) at 1 kHz need CAN FD on a real bus" in doc
    rows = {x["bus"]: x for x in json.loads(subprocess.run(
        [sys.executable, str(ROOT / "tools" / "can_load.py"), "--json"], capture_output=True, text=True,
        timeout=60, check=True).stdout)["buses"]}
    assert rows["classic CAN, 1 Mbit/s"]["most_joints"] == 2 and rows["CAN FD, 1/5 Mbit/s"]["most_joints"] == 8
    assert rows["CAN FD, 1/5 Mbit/s"]["load"]["7"] == pytest.approx(0.5088)


# ---------------------------------------------------------------------------------------------
# end to end: the 7-joint Franka Panda over CAN against the same run in one process
# ---------------------------------------------------------------------------------------------

PANDA_SETS = {"classic": [], "fd": ["bus.can.fd=true"], "secoc": ["bus.can.fd=true", "bus.can.secoc=true"]}
# max |q - q_in_process| over the run: classic q, dq and tau are quantised to 2^-18 rad, 2^-17 rad/s and 2^-16 N.m,
# FD and SecOC (7 joints) round them to float32; the closed loop carries that measurement noise along
PANDA_BOUND = {"classic": 1e-4, "fd": 1e-5, "secoc": 1e-5}


@pytest.fixture(scope="module")
def panda_in_process() -> np.ndarray:
    pytest.importorskip("pinocchio")
    from rt_ctrl.config import load_config
    from rt_ctrl.sim import build, simulate

    rows = simulate(build(load_config("panda", duration=1.0))).rows
    assert rows is not None and len(rows) == 1000
    return rows


@pytest.mark.parametrize("mode", MODES)
def test_panda_over_can_tracks_the_in_process_run(mode, panda_in_process):
    """rt-ctrl sim --preset panda --bus can (the virtual bus: the plant in a thread), every format."""
    from rt_ctrl.config import load_config
    from rt_ctrl.launch import lockstep_over_bus

    br = lockstep_over_bus(load_config("panda", PANDA_SETS[mode], duration=1.0), "can", None)
    ref = panda_in_process
    assert br.faults == [] and br.rows is not None and len(br.rows) == len(ref)
    # the rows hold what the controller received: q as the frames carried it, t to the microsecond (classic)
    assert np.array_equal(br.rows["tick"], ref["tick"]) and np.abs(br.rows["t"] - ref["t"]).max() <= 0.5e-6
    err = float(np.abs(br.rows["q"] - ref["q"]).max())
    assert 0.0 < err < PANDA_BOUND[mode]  # quantised (not float64), and close
    assert br.counters["accepted"] == 1000 and br.plant_counters["accepted"] >= 1000  # + the stop frame
    for c in (br.counters, br.plant_counters):
        assert sum(c.get(k, 0) for k in REJECT_KINDS) == 0 and c.get("incomplete", 0) == 0
    print(f"\npanda over CAN ({mode}): max |q - q_in_process| = {err:.2e} rad")


def test_panda_over_can_fd_across_processes(netns, tmp_path, panda_in_process):
    """The command line, the plant in its own process, CAN FD over udp_multicast; its log against the in-process
    run."""
    why = _can_peer.need_msgpack()
    if why:
        pytest.skip(why)
    from telemetry.mcap_read import read_log

    out = tmp_path / "panda-fd.mcap"
    r = subprocess.run(["ip", "netns", "exec", netns, sys.executable, "-m", "rt_ctrl.cli", "sim", "--preset", "panda",
                        "--bus", "can", "--set", "bus.can.interface=udp_multicast", "--set",
                        f"bus.can.channel={cb.UDP_DEFAULT_GROUP}", "--set", "bus.can.fd=true", "--duration", "1",
                        "--out", str(out), "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "bus: 1000 frames accepted, seq gaps 0, rejected 0" in r.stdout
    rows = read_log(out).rows
    assert len(rows) == len(panda_in_process)
    err = float(np.abs(rows["q"] - panda_in_process["q"]).max())
    assert 0.0 < err < PANDA_BOUND["fd"]


def test_the_panda_on_a_classic_bus_is_refused_where_the_port_opens():
    pytest.importorskip("pinocchio")
    from rt_ctrl.config import load_config
    from rt_ctrl.launch import controller_port, plant_port

    cfg = load_config("panda", ["bus.can.interface=socketcan", "bus.can.channel=rtctrl-nope0"])
    for opener in (controller_port, plant_port):
        with pytest.raises(cb.CanBusError) as ei:
            opener(cfg, "can")
        assert str(ei.value).startswith("CAN: 7 joints at 1000 Hz over classic CAN at 1 Mbit/s need 216 % of the bus")
