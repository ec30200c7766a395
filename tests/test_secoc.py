"""CAN SecOC: key files, the authenticator, secured runs, and a third party on the bus that gets nothing in."""

from __future__ import annotations

import math
import os
import stat
import time
import uuid
from pathlib import Path

import _bus_helpers
import _can_peer
import can
import numpy as np
import pytest
from _sim_clock import SimTime
from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms
from test_can import _closed_loop, _lockstep_threaded

from rt_link import can_bus as cb
from rt_link import can_wire as cw
from rt_link.base import (
    CTRL_STOPPING,
    PLANT_STOPPING,
    REJECT_KINDS,
    BusError,
    CmdMsg,
    FramePolicy,
    StateMsg,
)


@pytest.fixture
def key(tmp_path: Path) -> Path:
    p = tmp_path / "secoc.key"
    cb.make_secoc_key(p)
    return p


def scfg(key: Path, **kw) -> cb.CanConfig:
    """A secured virtual-bus config on a channel of its own."""
    return cb.CanConfig(channel=f"s-{uuid.uuid4().hex[:8]}", fd=True, secoc=True, secoc_key=str(key), **kw)


def _refused(path: Path | str, match: str) -> str:
    with pytest.raises(cb.CanBusError, match=match) as ei:
        cb.load_secoc_key(path)
    assert isinstance(ei.value, BusError) and "\n" not in str(ei.value)
    return str(ei.value)


# ---------------------------------------------------------------------------------------------
# keys
# ---------------------------------------------------------------------------------------------


def test_make_secoc_key_writes_a_private_random_key(tmp_path):
    p = tmp_path / "k"
    old = os.umask(0)  # a permissive umask must not widen the file
    try:
        cb.make_secoc_key(p)
    finally:
        os.umask(old)
    assert stat.S_IMODE(p.stat().st_mode) == 0o600
    text = p.read_text()
    assert len(text.strip()) == 32 and text.endswith("\n")
    k1 = cb.load_secoc_key(p)
    assert k1 == bytes.fromhex(text.strip()) and len(k1) == 16
    p.chmod(0o644)
    cb.make_secoc_key(p)  # replaces the file: new key, private again
    assert stat.S_IMODE(p.stat().st_mode) == 0o600 and cb.load_secoc_key(p) != k1
    assert sorted(x.name for x in tmp_path.iterdir()) == ["k"]  # no temporary file left behind
    p.chmod(0o400)
    assert cb.load_secoc_key(p)  # read-only for its owner is fine


def test_key_files_that_are_refused(tmp_path):
    p = tmp_path / "k"
    cb.make_secoc_key(p)
    for mode in (0o640, 0o604, 0o660):
        p.chmod(mode)
        _refused(p, f"has mode {mode:04o}; it must not be readable by group or others")
    p.chmod(0o600)
    _refused("", "secoc_key is empty")
    _refused(tmp_path / "missing", "cannot read the SecOC key file")
    _refused(tmp_path, "not a regular file")
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo, 0o600)
    _refused(fifo, "not a regular file")  # refused at once, not waited on
    for text in ("00" * 15, "00" * 17, "zz" * 16, "", "00" * 3000):
        p.write_text(text)
        _refused(p, "must hold 32 hex digits")
    p.write_text(" 00112233445566778899aabbccddeeff \n")
    assert cb.load_secoc_key(p) == bytes(range(0, 256, 17))
    if os.geteuid() == 0:
        os.chown(p, 65534, -1)
        _refused(p, "belongs to uid 65534")


def test_secoc_needs_fd_and_a_key(key):
    with pytest.raises(cb.CanBusError, match="needs bus.can.fd = true"):
        cb.open_controller(cb.CanConfig(secoc=True, secoc_key=str(key)), 2)
    with pytest.raises(cb.CanBusError, match="secoc_key is empty"):
        cb.open_plant(cb.CanConfig(fd=True, secoc=True), 2)
    c = cb.CanConfig.coerce({"fd": True, "secoc": True, "secoc_key": str(key)})
    assert c.secoc and c.secoc_key == str(key) and c.options == {}
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(cb.CanBusError, match="secoc_window_ms > 0"):
            cb.open_plant(scfg(key, secoc_window_ms=bad), 2)


# ---------------------------------------------------------------------------------------------
# the frame and its MAC
# ---------------------------------------------------------------------------------------------


def test_cmac_primitive_is_aes128_cmac():
    """RFC 4493, example 2 (16-byte message): the primitive the authenticator uses."""
    c = cmac.CMAC(algorithms.AES(bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")))
    c.update(bytes.fromhex("6bc1bee22e409f96e93d7e117393172a"))
    assert c.finalize().hex() == "070a16b46b4d4144f79bdd9dd04a287c"


@pytest.mark.parametrize(("kind", "n", "fid"), [("state", 2, cw.ID_STATE_SEC64), ("state", 4, cw.ID_STATE_SEC32),
                                                ("cmd", 4, cw.ID_CMD_SEC64), ("cmd", 8, cw.ID_CMD_SEC32)])
def test_secured_frame_layout_and_mac(kind, n, fid):
    k = os.urandom(16)
    run_id = 0x1234_5678_9ABC_DEF1
    now = [1_700_000_000_123_456_789]
    tx = cb._Tx(kind, n, fd=True, run_id=run_id, key=k, clock=lambda: now[0])
    assert tx.fd_id == fid
    m = cb.load_dbc().get_message_by_frame_id(fid)
    rng = np.random.default_rng(5)
    last_fv = 0
    for i in range(50):
        a, b = rng.normal(0, 3, n), rng.normal(0, 3, n)
        data = bytes(tx.encode(1000 + i, 0.25 * i, 7 + i, CTRL_STOPPING if i == 3 else 0, a,
                               b if kind == "state" else None, 0)[0].data)
        fv = max(now[0] // 1000, last_fv + 1)  # when the clock stands still the freshness value still goes up
        last_fv = fv
        assert tx.last_fv == fv
        # MAC = CMAC(key, data ID || run id || bytes 0..51 || full 64-bit freshness value), first 8 bytes
        c = cmac.CMAC(algorithms.AES(k))
        c.update(((cw.WIRE_VERSION << 11) | fid).to_bytes(2, "little") + run_id.to_bytes(8, "little")
                 + data[:52] + fv.to_bytes(8, "little"))
        assert data[56:] == c.finalize()[:8]
        dec = m.decode(data)
        assert (dec["Version"], dec["Joints"], dec["Flags"], dec["Reserved"], dec["Seq"], dec["Ack"], dec["Time"]) == (
            2, n, CTRL_STOPPING if i == 3 else 0, 0, 1000 + i, 7 + i, 0.25 * i)
        assert dec["FreshnessValue"] == fv % 2**32 and dec["MAC"] == int.from_bytes(data[56:], "little")
        names = ([f"Q{j}" for j in range(n)] + [f"DQ{j}" for j in range(n)]) if kind == "state" else [
            f"Tau{j}" for j in range(n)]
        vals = np.concatenate([a, b]) if kind == "state" else a
        want = vals if "64" in m.name else vals.astype(np.float32).astype(float)
        assert [dec[x] for x in names] == list(want)
        assert m.encode(dec) == data
        if i % 2:
            now[0] += 1_000_000  # 1 ms


# ---------------------------------------------------------------------------------------------
# secured runs on the virtual bus
# ---------------------------------------------------------------------------------------------


def test_secured_lockstep_200_round_trips(key):
    rtt, cc, pc = _lockstep_threaded(scfg(key), 2, 200)
    for c in (cc, pc):
        assert c["accepted"] == 200 and c["seq_gaps"] == 0
        assert sum(c[k] for k in REJECT_KINDS) == 0 and c["foreign"] == 0
    us = np.array(rtt) * 1e6
    print(f"\nvirtual SecOC round trip: p50 {np.percentile(us, 50):.0f} us, p99 {np.percentile(us, 99):.0f} us")


def test_secured_closed_loop_tracks_the_float64_run_exactly(key):
    seconds = 1.0
    ref = _closed_loop(None, seconds)
    cfg = scfg(key)
    pol = FramePolicy(run_id=99)
    ctl, plant = cb.open_controller(cfg, 2, None, pol), cb.open_plant(cfg, 2, None, pol)
    try:
        qs = _closed_loop((ctl, plant), seconds)
    finally:
        ctl.close()
        plant.close()
    assert float(np.abs(qs - ref).max()) == 0.0  # float64 values and time travel exactly, authenticated
    assert ctl.counters.accepted == plant.counters.accepted == len(qs)


# ---------------------------------------------------------------------------------------------
# every rejection on a secured port (deterministic clocks on the sending side)
# ---------------------------------------------------------------------------------------------


class Sender:
    """Frames onto a virtual channel from a made-up sender: our key or another, any run id, any clock offset."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)

    def frame(self, kind: str, key: bytes | None, seq: int, q=(0.5, -0.5), dq=(1.0, -1.0), flags: int = 0,
              run_id: int = 7, n: int = 2, shift_s: float = 0.0) -> can.Message:
        tx = cb._Tx(kind, n, fd=True, run_id=run_id, key=key if key is not None else os.urandom(16),
                    clock=lambda: time.time_ns() + int(shift_s * 1e9))
        a = list(q)[:n]  # q, or tau for a command
        b = list(dq)[:n] if kind == "state" else None
        return tx.encode(seq, seq * 1e-3, -1, flags, a, b, 0)[0]

    def send(self, *msgs: can.Message) -> None:
        for m in msgs:
            self.bus.send(m)

    def close(self) -> None:
        self.bus.shutdown()


def test_every_rejection_on_a_secured_port(key):
    k = cb.load_secoc_key(key)
    cfg = scfg(key)
    pol = FramePolicy(run_id=7, max_seq_jump=100, max_abs_q=10.0)
    clock = SimTime()
    port = cb.open_controller(cfg, 2, stale_ns=300_000_000, policy=pol, now=clock.read)
    inj = Sender(cfg.channel)
    out = StateMsg(2)
    c = port.counters
    before = dict(c.as_dict())

    def delta() -> dict[str, int]:
        now = c.as_dict()
        d = {x: now[x] - before[x] for x in now if now[x] != before[x]}
        before.update(now)
        return d

    def raw(aid: int, data: bytes, fd: bool = True) -> can.Message:
        return can.Message(arbitration_id=aid, data=data, is_extended_id=False, is_fd=fd)

    try:
        # authentic, within the freshness window, but older than stale_ns
        inj.send(inj.frame("state", k, 0, shift_s=-0.5))
        assert not port.poll_state(out)
        assert delta() == {"stale": 1}
        good = inj.frame("state", k, 0)
        inj.send(good)
        assert port.poll_state(out) and out.seq == 0 and list(out.q) == [0.5, -0.5]
        assert delta() == {"accepted": 1}
        # forged: another key, one flipped bit, a forged stop, the right key but another run, no MAC at all
        flipped = bytearray(inj.frame("state", k, 1).data)
        flipped[30] ^= 0x04
        stop = bytearray(inj.frame("state", k, 2).data)
        stop[2] |= PLANT_STOPPING
        plain = cb._Tx("state", 2, fd=True, run_id=7).encode(3, 0.0, -1, PLANT_STOPPING, [0, 0], [0, 0], 1)[0]
        classic = cb._Tx("state", 2, fd=False, run_id=7).encode(3, 0.0, -1, PLANT_STOPPING, [0, 0], [0, 0], 1)
        inj.send(inj.frame("state", None, 1), raw(cw.ID_STATE_SEC64, bytes(flipped)),
                 inj.frame("state", None, 2, flags=PLANT_STOPPING), raw(cw.ID_STATE_SEC64, bytes(stop)),
                 inj.frame("state", k, 3, run_id=8), raw(plain.arbitration_id, bytes(plain.data)),
                 *(raw(m.arbitration_id, bytes(m.data), fd=False) for m in classic),
                 inj.frame("state", None, 2**32 - 1), inj.frame("state", None, 4, q=(1e300, 0.0)))
        assert not port.poll_state(out)
        assert delta() == {"auth": 11}
        # freshness values outside the window, older or newer (checked before the MAC)
        inj.send(inj.frame("state", k, 5, shift_s=-5.0), inj.frame("state", None, 5, shift_s=-5.0),
                 inj.frame("state", k, 5, shift_s=+5.0))
        assert not port.poll_state(out)
        assert delta() == {"stale": 3}
        # replays of authentic frames: the last one accepted again, the same one twice, an older one after a newer
        f6, f7 = inj.frame("state", k, 6, shift_s=-0.001), inj.frame("state", k, 7)
        inj.send(good, f7, f7, f6)
        assert port.poll_state(out) and out.seq == 7
        assert delta() == {"accepted": 1, "seq_gaps": 6, "repeated": 2, "out_of_order": 1}
        # authentic but implausible, non-finite, wrong joint count, wrong length
        inj.send(inj.frame("state", k, 8, q=(10.5, 0.0)), inj.frame("state", k, 8, dq=(0.0, 1e5)),
                 inj.frame("state", k, 8, q=(math.nan, 0.0)), inj.frame("state", k, 8, n=1),
                 raw(cw.ID_STATE_SEC64, bytes(f7.data[:63])), raw(cw.ID_STATE_SEC64, b""))
        assert not port.poll_state(out)
        assert delta() == {"implausible": 2, "nonfinite": 1, "joints": 1, "short": 2}
        # authentic sequence numbers far ahead: never adopted; the real sender goes on
        inj.send(inj.frame("state", k, 7 + 101), inj.frame("state", k, 7 + 2**31 + 5), inj.frame("state", k, 8))
        assert port.poll_state(out) and out.seq == 8
        assert delta() == {"seq_jump": 1, "out_of_order": 1, "accepted": 1}
        assert out.flags == 0  # no stop flag ever reached the port
        # an authentic stop frame is taken, flag and all (control frames are authenticated like data)
        inj.send(inj.frame("state", k, 9, flags=PLANT_STOPPING))
        assert port.poll_state(out) and out.flags == PLANT_STOPPING and out.seq == 9
        assert c.accepted == 4 and c.resyncs == 0
        # the stamp is the sender's send time (its freshness value) on the port's monotonic clock, within stale_ns
        assert clock.now - 300_000_000 <= out.stamp_ns <= clock.now
    finally:
        inj.close()
        port.close()


def test_forged_ctrl_stopping_never_reaches_the_plant(key):
    k = cb.load_secoc_key(key)
    cfg = scfg(key)
    plant = cb.open_plant(cfg, 2, stale_ns=None, policy=FramePolicy(run_id=7))
    inj = Sender(cfg.channel)
    out = CmdMsg(2)
    try:
        inj.send(inj.frame("cmd", None, 0, flags=CTRL_STOPPING), inj.frame("cmd", k, 0, run_id=1, flags=CTRL_STOPPING),
                 inj.frame("state", k, 0))  # a state frame (other direction) is ignored
        assert not plant.poll_cmd(out)
        assert plant.counters.rejected["auth"] == 2 and plant.counters.ignored == 1
        inj.send(inj.frame("cmd", k, 1, q=(3.0, 4.0)))
        assert plant.poll_cmd(out) and list(out.tau) == [3.0, 4.0] and out.flags == 0
        # an authentic state put on the command ID fails: the MAC covers the CAN ID (data ID)
        m = inj.frame("state", k, 2, q=(1.0, 1.0), dq=(1.0, 1.0))
        inj.send(can.Message(arbitration_id=cw.ID_CMD_SEC64, data=bytes(m.data), is_fd=True, is_extended_id=False))
        assert not plant.poll_cmd(out) and plant.counters.rejected["auth"] == 3
        inj.send(inj.frame("cmd", k, 2, flags=CTRL_STOPPING))  # the controller's own stop: taken
        assert plant.poll_cmd(out) and out.seq == 2 and out.flags == CTRL_STOPPING
    finally:
        inj.close()
        plant.close()


def test_secured_peer_restart_is_taken_after_the_silence(key):
    """A sender restarted with the same key: new freshness values, seq from 0; re-anchored on two agreeing frames."""
    k = cb.load_secoc_key(key)
    cfg = scfg(key, resync_ms=50.0)
    clock = SimTime()  # the port's monotonic clock (the freshness values stay on the real wall clock)
    port = cb.open_controller(cfg, 2, policy=FramePolicy(run_id=7), now=clock.read)
    inj = Sender(cfg.channel)
    out = StateMsg(2)
    try:
        inj.send(inj.frame("state", k, 5000))
        assert port.poll_state(out) and out.seq == 5000
        clock.work(50 * 10**6)  # exactly resync_ms: not yet a silence
        inj.send(inj.frame("state", k, 0), inj.frame("state", k, 1))
        assert not port.poll_state(out) and port.counters.rejected["out_of_order"] == 2
        clock.work(1)
        inj.send(inj.frame("state", k, 0))
        assert not port.poll_state(out)
        inj.send(inj.frame("state", k, 1))
        assert port.poll_state(out) and port.counters.resyncs == 1 and port.counters.accepted == 2
        assert out.seq == 5000 + (1 - 5000) % 2**32
    finally:
        inj.close()
        port.close()


# ---------------------------------------------------------------------------------------------
# across processes: a secured lock-step run with a third party on the bus
# ---------------------------------------------------------------------------------------------


netns = _bus_helpers.netns  # the fixture


def test_secured_run_across_processes_with_a_third_party(netns, key):
    why = _can_peer.need_msgpack()
    if why:
        pytest.skip(why)
    peers = _can_peer.Peers(netns)
    window_ms = 200.0
    common = ["--interface", "udp_multicast", "--channel", cb.UDP_DEFAULT_GROUP, "--port", "43313", "--fd",
              "--run-id", "123456789", "--secoc-window-ms", str(window_ms)]
    secured = [*common, "--secoc-key", str(key)]
    try:
        ctl = peers.start("ctrl", *secured)
        plant = peers.start("plant", *secured, "--rounds", "300", "--until-stdin")
        attack = peers.start("attack", *common, "--seconds", "0.6")
        peers.go(attack, plant)
        att = peers.result(attack)
        assert plant.stdin is not None
        plant.stdin.write("stop\n")
        plant.stdin.flush()
        pr, cr = peers.result(plant), peers.result(ctl)
    finally:
        peers.close()
    rounds, lost = pr["rounds"], pr["timeouts"]
    # the run itself: every round answered, exactly, no forged stop taken on either side. UDP may drop a
    # datagram when a receive buffer overflows on a busy host: a lost round is a timeout, never a wrong value
    assert rounds >= 300 and pr["replies"] + lost == rounds and lost <= rounds // 100 and pr["wrong_ack"] == 0
    assert pr["stop_seen"] == 0 and pr["replies"] <= cr["answered"] <= rounds and cr["bad_cmd_seq"] <= lost
    assert cr["max_q_err"] == 0.0 and cr["max_dq_err"] == 0.0 and pr["max_tau_err"] < 1e-9
    pc, cc = pr["counters"], cr["counters"]
    assert pc["accepted"] == pr["replies"]
    assert cr["answered"] + 1 <= cc["accepted"] <= cr["answered"] + 3  # + the plant's stop message
    assert att["sniffed"] == ["cmd", "state"]
    # the third party: 0 accepted; everything counted by kind (each side sees its direction's share;
    # UDP may drop a datagram when a receive buffer overflows, hence the 5% slack)
    for got, want in ((cc, att["want"]["state"]), (pc, att["want"]["cmd"])):
        assert min(want.values()) > 0, want

        def near(g: int, w: int) -> bool:
            return 0.95 * w <= g <= w

        assert near(got["auth"], want["auth"]), (got, want)
        assert near(got["stale"], want["stale"]), (got, want)
        assert near(got["repeated"] + got["out_of_order"], want["replay"]), (got, want)
        assert near(got["short"], want["short"]), (got, want)
        for kind in ("corrupt", "version", "joints", "nonfinite", "implausible", "seq_jump"):
            assert got[kind] == 0, (kind, got)
        assert got["seq_gaps"] <= lost and got["resyncs"] == 0
    print(f"\nSecOC over udp_multicast with a third party: {rounds} rounds, p50 {pr['rtt_p50_us']:.0f} us, "
          f"p99 {pr['rtt_p99_us']:.0f} us; rejected at the controller {sum(cc[k] for k in REJECT_KINDS)}, "
          f"at the plant {sum(pc[k] for k in REJECT_KINDS)}")
