"""tools/attack.py: its frame classes against the real decoders, and a few real attacked runs (short).

The first tests feed every class the attacker sends to the real receivers (the Zenoh codec and
checker, the CAN FD and SecOC receivers) and check the counter each frame lands in. The others
start real `rt-ctrl run` processes with the attacker as a third process, as the tool does, for a
representative few scenarios: 0 accepted, no crash, no early stop, the envelope held when the
baseline held; the sniffing forger taken on the unauthenticated bus and not connecting to the
default one. The full suite and its table: `python tools/attack.py` (docs/security.md).
"""

from __future__ import annotations

import struct
import sys
import zlib
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

import _bus_helpers  # noqa: E402
import attack  # noqa: E402

from rt_link import can_bus as cb  # noqa: E402
from rt_link import can_wire as cw  # noqa: E402
from rt_link.base import CmdMsg, FramePolicy, StateMsg  # noqa: E402
from rt_link.codec import CmdCodec, FrameChecker, Receiver, StateCodec  # noqa: E402

N = 2
RUN_ID = 0x1234_5678_9ABC_DEF1
POLICY = FramePolicy(run_id=RUN_ID)
T0 = 10**12  # a fixed CLOCK_MONOTONIC origin for the offline tests (ns)

# what each class must be counted as by a receiver of this run (keys of Counters.as_dict / CanCounters)
ZENOH_KINDS = {
    "garbage": {"foreign", "corrupt"}, "truncated": {"short", "foreign"}, "bitflip": {"corrupt"},
    "replay": {"repeated", "out_of_order", "stale"}, "version": {"version"}, "joints": {"joints"},
    "nonfinite": {"nonfinite"}, "implausible": {"implausible"}, "stale": {"stale"}, "hugeseq": {"seq_jump"},
    "forged": {"foreign"}, "stop": {"foreign", "stale", "out_of_order", "seq_jump"}, "flood": {"repeated"},
    "big": {"foreign"},
}
CAN_FD_KINDS = {**ZENOH_KINDS, "truncated": {"short"}, "bitflip": {"corrupt", "foreign", "version"}}
CAN_SEC_KINDS = {
    "truncated": {"short"}, "bitflip": {"auth", "stale"}, "replay": {"repeated", "out_of_order", "stale"},
    "version": {"auth"}, "joints": {"auth"}, "nonfinite": {"auth"}, "implausible": {"auth"}, "stale": {"stale"},
    "hugeseq": {"auth"}, "forged": {"auth"}, "stop": {"auth", "stale"}, "flood": {"repeated"},
    "sniff-forge": {"auth"}, "sniff-stop": {"auth"},
}


def _zenoh_legit(kind: str, seq: int, stamp: int) -> bytes:
    if kind == "state":
        m: Any = StateMsg(N)
        m.q[:], m.dq[:], m.cmd_seq = [0.3, -0.2], [1.0, 2.0], seq - 1
        codec: Any = StateCodec(N, POLICY)
    else:
        m = CmdMsg(N)
        m.tau[:], m.state_seq = [10.0, -5.0], seq
        codec = CmdCodec(N, POLICY)
    m.seq, m.stamp_ns, m.t = seq, stamp, seq * 1e-3
    return bytes(codec.encode(m))


def _zenoh_counts(cls: str, kind: str) -> dict[str, int]:
    """What a receiver of this run counts of one class's frames (after 2.5 s of real frames sniffed)."""
    codec: Any = StateCodec(N, POLICY) if kind == "state" else CmdCodec(N, POLICY)
    now = [T0]
    checker = FrameChecker(N, stale_ns=10**8, policy=POLICY)
    rx = Receiver(codec, checker)
    real_check = checker.check
    checker.check = lambda seq, stamp, now_ns=None: real_check(seq, stamp, now[0])  # type: ignore[method-assign]
    out: Any = StateMsg(N) if kind == "state" else CmdMsg(N)
    sniff = attack.Sniff()
    forge = attack.ZenohForge(N, sniff.forged, clock=lambda: now[0])
    gen = attack.Gen(cls, forge, sniff, N, "zenoh", np.random.default_rng(3))
    for s in range(2500):  # one real frame per ms; the receiver saw the last ones
        now[0] = T0 + s * 10**6
        raw = _zenoh_legit(kind, s, now[0])
        f = attack.zparse(kind, raw, N)
        assert f is not None
        sniff.take(f, now[0])
        if s >= 2490:
            assert rx.feed(raw, out)
    before = dict(rx.counters.as_dict())
    for r in range(30):
        gen.round = r
        for payload in gen.frames(kind, sniff.latest[kind], now[0]):
            if len(payload) > 4132:  # the port's own rule: longer than any frame is foreign, never copied
                checker.reject("foreign")
            else:
                rx.feed(payload, out)
    after = rx.counters.as_dict()
    return {k: after[k] - before[k] for k in after if after[k] != before[k] and k != "seq_gaps"}


@pytest.mark.parametrize("cls", sorted(ZENOH_KINDS))
def test_every_zenoh_class_lands_in_its_counter(cls: str) -> None:
    for kind in attack.KINDS:
        got = _zenoh_counts(cls, kind)
        assert got and set(got) <= ZENOH_KINDS[cls], (cls, kind, got)
        assert "accepted" not in got


def test_the_sniffing_forger_is_taken_by_a_bus_without_authentication() -> None:
    for cls in ("sniff-forge", "sniff-stop"):
        for kind in attack.KINDS:
            assert _zenoh_counts(cls, kind) == {"accepted": 1}, (cls, kind)  # the weakness auth = "none" has


def _can_counts(cls: str, kind: str, secoc: bool) -> tuple[dict[str, int], attack.Frame]:
    key = bytes(range(16)) if secoc else None
    wall = [1_700_000_000 * 10**9]
    tx = cb._Tx(kind, N, fd=True, run_id=RUN_ID, key=key, clock=lambda: wall[0])
    back = cb._Tx("cmd" if kind == "state" else "state", N, fd=True, run_id=RUN_ID, key=key)
    rx = cw.Decoder(kind, N, 10**8, True, 10**9, back, POLICY, key)
    out: Any = StateMsg(N) if kind == "state" else CmdMsg(N)
    lay = attack._can_layout()
    sniff = attack.Sniff()
    off = wall[0] - T0  # CLOCK_REALTIME - CLOCK_MONOTONIC of this made-up host
    now = [T0]
    forge = attack.CanForge(N, lay, sniff.forged, clock=lambda: now[0], wall=lambda: wall[0])
    gen = attack.Gen(cls, forge, sniff, N, "can", np.random.default_rng(3))
    for s in range(2500):
        now[0], wall[0] = T0 + s * 10**6, T0 + off + s * 10**6
        m = tx.encode(s, s * 1e-3, s - 1, 0, [0.3, -0.2], [1.0, 2.0] if kind == "state" else None, now[0])[0]
        f = attack.canparse(m.arbitration_id, bytes(m.data), N, lay)
        assert f is not None and f.fmt == ("sec" if secoc else "fd")
        sniff.take(f, now[0])
        if s >= 2490:
            m.timestamp = wall[0] / 1e9
            assert rx.feed(m, out, now[0], off)
    before = dict(rx.counters.as_dict())
    base = sniff.latest[kind]
    for r in range(30):
        gen.round = r
        for data in gen.frames(kind, base, now[0]):
            m = can.Message(arbitration_id=base.can_id, data=data, is_fd=True, is_extended_id=False, check=False)
            m.timestamp = wall[0] / 1e9
            rx.feed(m, out, now[0], off)
    after = rx.counters.as_dict()
    return {k: after[k] - before[k] for k in after if after[k] != before[k] and k != "seq_gaps"}, base


@pytest.mark.parametrize("secoc", [False, True], ids=["fd", "secoc"])
def test_every_can_class_lands_in_its_counter(secoc: bool) -> None:
    kinds = CAN_SEC_KINDS if secoc else {k: v for k, v in CAN_FD_KINDS.items() if k not in ("garbage", "big")}
    for cls, want in kinds.items():
        for kind in attack.KINDS:
            got, _ = _can_counts(cls, kind, secoc)
            assert got and set(got) <= want, (cls, kind, got)
    if not secoc:  # without SecOC a sniffed frame is all a forger needs (the CRC is affine)
        for kind in attack.KINDS:
            assert _can_counts("sniff-forge", kind, False)[0] == {"accepted": 1}


def test_a_forged_fd_crc_is_the_one_the_run_would_compute() -> None:
    lay = attack._can_layout()
    tx = cb._Tx("state", N, fd=True, run_id=RUN_ID)
    m = tx.encode(7, 0.007, 6, 0, [0.3, -0.2], [1.0, 2.0], T0)[0]
    base = attack.canparse(m.arbitration_id, bytes(m.data), N, lay)
    assert base is not None
    forged = attack.CanForge(N, lay).make("state", base, seq=9, stamp=T0 + 5, vals=[1.5, 2.5, 3.5, 4.5])
    assert forged[4:] != bytes(m.data)[4:]
    body = forged[4:]
    want = zlib.crc32(body, zlib.crc32(cw._id_prefix(cw.ID_STATE_FD64, RUN_ID)))  # what the receiver checks
    assert struct.unpack_from("<I", forged)[0] == want


def test_markers_are_found_only_where_they_were_put() -> None:
    rng = np.random.default_rng(5)
    q, dq = rng.normal(size=(1000, N)), rng.normal(size=(1000, N))
    assert not attack.marked_rows(q, dq).any()
    q[17] = [attack.mark(v) for v in q[17]]
    assert not attack.marked_rows(q, dq).any()  # q alone is not a forged state
    dq[17] = [attack.mark(v) for v in dq[17]]
    assert attack.marked_rows(q, dq).nonzero()[0].tolist() == [17]
    assert abs(attack.mark(0.3) - 0.3) <= 0.3 * 2**-36 and attack.is_marked(attack.mark(-123.456))


def test_scenarios_cover_the_issue_classes_on_every_bus() -> None:
    names = {s.name for s in attack.scenarios()}
    for setup in ("zenoh:none", "can:secoc", "can:fd"):
        assert {f"{setup}:{c}" for c in attack.CLASSES} <= names
    for creds in ("tcp", "nocert", "rogue-plant", "rogue-controller"):
        assert {f"zenoh:secured:{creds}:peer", f"zenoh:secured:{creds}:client"} <= names
    assert [s.name for s in attack.select("zenoh:none:sniff-*", "all")] == ["zenoh:none:sniff-forge",
                                                                             "zenoh:none:sniff-stop"]
    assert all(s.bus == "can" for s in attack.select("", "can"))
    assert {s.name for s in attack.scenarios() if s.weakness} == {
        f"{b}:{c}" for b in ("zenoh:none", "can:fd") for c in ("sniff-forge", "sniff-stop")}


def test_bad_arguments_are_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert attack.main(["--only", "no-such-scenario"]) == 2
    assert attack.main(["--duration", "nan"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 2 and "Traceback" not in err


# --- real runs, the attacker in a third process ---------------------------------------------------------

DURATION = 1.5


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> attack.Env:
    return attack.Env(tmp_path_factory.mktemp("attack"))


def attacked(scn: attack.Scenario, env: attack.Env, baseline: dict[str, Any] | None = None) -> dict[str, Any]:
    """The scenario's result; a pair that failed is run again once with a new baseline (a busy host stalls a
    run now and then with no attacker at all). Nothing may be accepted in any attempt."""
    for attempt in range(2):
        r = attack.run_scenario(scn, env, DURATION, baseline=baseline if attempt == 0 else None)
        assert r["accepted_ctrl"] == 0 and r["accepted_plant"] == 0, r
        assert not r["marked_rows"] and not r["hijacked_cmds"], r
        assert r["exit"][1] in (0, 1) and not any("traceback" in c for c in r["crashes"]), r
        if r["result"] in ("ok", "timing worse"):
            break
    assert not r["crashes"] and not r["early_stop"], r
    held_b, held_a = r["envelope_held"]
    # held stays held, but for what host stalls or overruns cost (the audit's loop cause; the tool, not this test,
    # compares the timing): the control never loses the envelope because of an attacker
    assert held_a or not held_b or r["control_held"][1], r
    assert r["verdict"][1] in ("held", "violated"), r
    return r


def test_the_default_run_lets_no_outsider_in(env: attack.Env) -> None:
    forger_scn = attack.Scenario("zenoh:secured:sniff-forge", "zenoh", "secured", "sniff-forge", "both",
                                 "rogue-plant")
    base = attack.one_run(forger_scn, env, DURATION, attacked=False)
    forger = attacked(forger_scn, env, base)
    peer = attacked(attack.Scenario("zenoh:secured:nocert:peer", "zenoh", "secured", "outsider", "peer", "nocert"),
                    env, base)
    for r in (forger, peer):
        assert not any(r["attacker_connected"].values()), r  # nothing connects
        assert not r["rejected_ctrl"] and not r["rejected_plant"], r  # nothing reached the frame checks
    assert forger["attacker_attempts"]["client"] >= 2 and forger["attacker_sniffed"] == {"state": 0, "cmd": 0}
    assert sum(peer["attacker_sent"].values()) > 100  # it did put its forgeries (to nobody)


def test_without_authentication_every_rejected_class_is_counted_and_the_forger_gets_in(env: attack.Env) -> None:
    mix = attack.Scenario("zenoh:none:mix", "zenoh", "none", "mix", "both")
    base = attack.one_run(mix, env, DURATION, attacked=False)
    r = attacked(mix, env, base)
    assert r["attacker_connected"] == {"peer": 1, "client": 1}
    assert len(r["rejected_ctrl"]) >= 6 and len(r["rejected_plant"]) >= 6, r  # many kinds on both sides
    assert sum(r["rejected_plant"].values()) > 100
    forger = attack.run_scenario(attack.Scenario("zenoh:none:sniff-forge", "zenoh", "none", "sniff-forge", "both",
                                                 weakness=True), env, DURATION, baseline=base)
    assert forger["result"] == "weakness shown", forger
    # the documented weakness of auth = "none": its forged states are in the log, the plant applied its commands
    assert forger["marked_rows"] > 0 or forger["hijacked_cmds"] > 0, forger


netns = _bus_helpers.netns  # the fixture


def test_a_third_node_on_a_secoc_bus_gets_nothing_in(env: attack.Env, netns: str) -> None:
    env.netns = netns
    try:
        r = attacked(attack.Scenario("can:secoc:mix", "can", "secoc", "mix"), env)
    finally:
        env.netns = None
    assert r["attacker_sniffed"]["state"] > 100 and r["attacker_sniffed"]["cmd"] > 100
    assert r["rejected_ctrl"].get("auth", 0) > 0 and r["rejected_plant"].get("auth", 0) > 0, r
