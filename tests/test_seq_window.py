"""The frame checker's relative age and its sequence re-anchoring, and the plant's stale answers (issue 9).

All time comes from injected clocks (`now_ns`, the plant loop's `mono` and a simulated rate clock),
so every test is deterministic and runs in milliseconds.
"""

from __future__ import annotations

import numpy as np
import pytest
from _sim_clock import SimClock

from plant_emulator.node import BUS_ERROR, ORPHANED, PlantReport, main_exit, run_lockstep, run_paced
from rt_ctrl.config import load_config
from rt_ctrl.sim import build_plant
from rt_link.base import BusError, CmdMsg, FramePolicy, StateMsg
from rt_link.codec import BASE_STEP_DIV, RESYNC_NS, U64_MAX, CmdCodec, FrameChecker, Receiver, StateCodec
from rt_link.rt import StopFlag

MS = 1_000_000
HOURS_5 = 5 * 3600 * 10**9
STALE = 100 * MS  # safety.state_timeout_ms / command_timeout_ms default
T0 = 10**18  # the receiver's CLOCK_MONOTONIC at the start


def stream(ck: FrameChecker, seqs: range, offset: int, transit: int = 80_000, t0: int = T0,
           period: int = MS) -> list[str | None]:
    """Feed frames seqs at `period` from a sender whose clock is `offset` behind ours; the results."""
    out = []
    for i, seq in enumerate(seqs):
        now = t0 + i * period
        out.append(ck.check(seq, now - offset - transit, now))
    return out


# -- the age, relative to the best transit ------------------------------------------------------------


@pytest.mark.parametrize("offset", [HOURS_5, -HOURS_5, 0])
def test_cross_host_clock_offsets_are_accepted(offset: int) -> None:
    ck = FrameChecker(2, STALE)
    got = stream(ck, range(100), offset)
    assert got == [None] * 100 and ck.counters.accepted == 100
    assert ck.base_ns == offset + 80_000  # the clock offset plus the transit
    # jitter of a few ms either way is fresh; a frame delayed by more than stale_ns over the best transit is not
    now = T0 + 200 * MS
    assert ck.check(100, now - offset - 80_000 - 5 * MS, now) is None
    assert ck.check(101, now - offset - 80_000 - STALE, now) is None  # exactly stale_ns late: fresh
    assert ck.check(102, now - offset - 80_000 - STALE - 1, now) == "stale"
    assert ck.check(102, now - offset - 80_000 - 2 * STALE, now) == "stale"
    assert ck.counters.rejected["stale"] == 2 and ck.last_seq == 101


def test_the_old_absolute_rule_would_reject_every_cross_host_frame() -> None:
    # what the issue saw: a stamp hours away from our clock; relative, only the first frame's pairing counts
    ck = FrameChecker(2, STALE)
    assert ck.check(0, T0 - HOURS_5, T0) is None and ck.check(1, T0 + MS - HOURS_5, T0 + MS) is None


def test_one_hostile_stamp_moves_the_base_by_at_most_an_eighth_of_stale_ns() -> None:
    ck = FrameChecker(2, STALE)
    assert stream(ck, range(10), HOURS_5) == [None] * 10
    base = ck.base_ns
    now = T0 + 20 * MS
    # a frame stamped as far in the future as is still fresh (an authenticated sender gone wrong)
    assert ck.check(10, now - (base - STALE), now) is None
    assert ck.base_ns == base - STALE // BASE_STEP_DIV
    # further ahead is stale and does not move the base at all
    assert ck.check(11, now - (base - 10 * STALE), now) == "stale" and ck.base_ns == base - STALE // BASE_STEP_DIV
    assert ck.check(11, U64_MAX, now) == "stale"
    # the real sender's frames are still fresh, with 7/8 of the window left for their jitter
    got = stream(ck, range(11, 111), HOURS_5, transit=80_000 + STALE * 3 // 4, t0=now + MS)
    assert got == [None] * 100
    assert ck.base_ns == base - STALE // BASE_STEP_DIV  # legitimate frames never move it up or down


def test_a_late_first_frame_does_not_lock_the_sender_out() -> None:
    # the first frame sets the pairing; delayed by 10 s, every real frame after it looks 10 s ahead of it
    ck = FrameChecker(2, STALE)
    assert ck.check(0, T0 - 10 * 10**9, T0) is None
    got = stream(ck, range(1, 1300), 0, t0=T0 + MS)
    assert got[:1000] == ["stale"] * 1000  # until a silence of resync_ns (1 s here) with nothing accepted
    assert None in got
    first = got.index(None)
    assert all(g is None for g in got[first:])
    assert ck.resyncs == 1 and ck.base_ns == 80_000  # re-anchored on the real pairing
    assert first == 1001  # seq 1001 (1 s after the first frame) is the candidate, seq 1002 agrees


# -- the sequence window after a stall ------------------------------------------------------------------


def test_default_resync_is_one_second_or_stale_ns_when_longer() -> None:
    assert RESYNC_NS == 10**9
    assert FrameChecker(2).resync_ns == 10**9 and FrameChecker(2, STALE).resync_ns == 10**9
    assert FrameChecker(2, 3 * 10**9).resync_ns == 3 * 10**9
    assert FrameChecker(2, STALE, resync_ns=5 * MS).resync_ns == 5 * MS


def test_a_stalled_receiver_re_anchors_on_two_agreeing_frames() -> None:
    # a controller SIGSTOPped for 1.5 s at 1 kHz: the states jump by 1500 > max_seq_jump (1000)
    ck = FrameChecker(2, STALE)
    assert stream(ck, range(100), HOURS_5) == [None] * 100
    t = T0 + 99 * MS + 1500 * MS
    assert ck.check(1600, t - HOURS_5 - 80_000, t) == "seq_jump"  # the candidate
    assert ck.last_seq == 99 and ck.resyncs == 0
    t += MS
    assert ck.check(1601, t - HOURS_5 - 80_000, t) is None  # agrees with it: re-anchored
    assert ck.last_seq == 1601 and ck.resyncs == 1 and ck.counters.rejected["seq_jump"] == 1
    assert ck.counters.seq_gaps == 0  # a re-anchoring is not a gap count over the silence
    t += MS
    assert ck.check(1602, t - HOURS_5 - 80_000, t) is None and ck.counters.accepted == 102


def test_no_re_anchoring_without_the_silence() -> None:
    ck = FrameChecker(2, STALE)
    assert stream(ck, range(100), 0) == [None] * 100
    t = T0 + 99 * MS + 900 * MS  # 0.9 s: less than resync_ns
    assert ck.check(5000, t - 80_000, t) == "seq_jump"
    assert ck.check(5001, t + MS - 80_000, t + MS) == "seq_jump" and ck.last_seq == 99
    assert ck.check(100, t + 2 * MS - 80_000, t + 2 * MS) is None  # the real sender goes on


def test_a_forged_huge_seq_is_never_adopted() -> None:
    ck = FrameChecker(2, STALE)
    assert stream(ck, range(100), 0) == [None] * 100
    t = T0 + 2 * 10**9  # long silent: re-anchoring is allowed
    for forged in (10**6, 2**63 - 1, 2**63, U64_MAX):
        assert ck.check(forged, t - 80_000, t) in ("seq_jump",)
        assert ck.check(forged, t + 1 - 80_000, t + 1) == "seq_jump"  # the same frame again does not agree
        t += 2
    assert ck.last_seq == 99
    # one forged frame between the real sender's frames: the real ones re-anchor, the forged one never
    assert ck.check(1_000_000_000, t - 80_000, t) == "seq_jump"
    assert ck.check(2100, t + MS - 80_000, t + MS) == "seq_jump"  # behind the forged one: a new candidate
    assert ck.check(2101, t + 2 * MS - 80_000, t + 2 * MS) is None and ck.last_seq == 2101
    assert ck.check(1_000_000_001, t + 3 * MS - 80_000, t + 3 * MS) == "seq_jump" and ck.last_seq == 2101
    assert ck.resyncs == 1


def test_candidates_must_agree_in_time_and_clock() -> None:
    ck = FrameChecker(2, STALE)
    assert stream(ck, range(10), 0) == [None] * 10
    t = T0 + 3 * 10**9
    assert ck.check(5000, t - 80_000, t) == "seq_jump"
    t += 10**9 + 1  # the next one more than resync_ns later: not a pair
    assert ck.check(5001, t - 80_000, t) == "seq_jump" and ck.resyncs == 0
    t += MS
    assert ck.check(5002, t - 80_000 - 2 * STALE, t) == "stale"  # late: never a candidate
    t += MS
    assert ck.check(5003, t - 80_000, t) is None  # pairs with 5001 (within resync_ns of it, same pairing)
    assert ck.resyncs == 1


def test_a_stale_backlog_after_a_stall_is_never_adopted() -> None:
    # the receiver stalled 1.5 s; the transport hands over the queued frames first, then fresh ones
    ck = FrameChecker(2, STALE)
    assert stream(ck, range(100), HOURS_5) == [None] * 100
    resume = T0 + 99 * MS + 1500 * MS
    got = []
    for i, seq in enumerate(range(100, 1600)):  # the backlog, drained at 1 frame per µs
        now = resume + i * 1000
        got.append(ck.check(seq, T0 + seq * MS - HOURS_5 - 80_000, now))
    # only the frames younger than stale_ns over the best transit pass; nothing older is adopted
    accepted = [seq for seq, g in zip(range(100, 1600), got) if g is None]
    assert accepted and min(accepted) >= 1500 - 2 and ck.resyncs <= 1
    assert all(g == "stale" for g in got[: 1390])


def test_a_restarted_sender_is_re_adopted_after_the_silence() -> None:
    ck = FrameChecker(2, STALE)
    assert stream(ck, range(5000, 5100), 0) == [None] * 100
    # the sender restarts at once, counting from 0: out of order until resync_ns without an accepted frame
    t1 = T0 + 100 * MS
    got = stream(ck, range(0, 1200), 0, t0=t1)
    first = got.index(None)
    assert set(got[:first]) == {"out_of_order"} and all(g is None for g in got[first:])
    assert first == 1001 and ck.resyncs == 1 and ck.last_seq == 1199  # 1 s after the last accepted frame, + 1
    # reset() (a port that knows its sender restarted) needs no silence
    ck.reset()
    assert ck.check(0, t1 + 2 * 10**9 - 80_000, t1 + 2 * 10**9) is None


def test_re_anchoring_without_stale_ns_and_through_a_receiver() -> None:
    t = [T0]
    rx = Receiver(CmdCodec(2, FramePolicy(max_seq_jump=10)),
                  FrameChecker(2, None, policy=FramePolicy(max_seq_jump=10), now=lambda: t[0]))
    tx, c, out = CmdCodec(2, FramePolicy(max_seq_jump=10)), CmdMsg(2), CmdMsg(2)

    def feed(seq: int) -> bool:
        c.seq = seq
        return rx.feed(bytes(tx.encode(c)), out)

    assert feed(0) and feed(1) and not feed(50)
    t[0] += RESYNC_NS + 1
    assert not feed(500) and feed(505) and out.seq == 505 and rx.checker.resyncs == 1
    assert not feed(600) and feed(506)


def test_the_state_codec_path_is_unchanged_for_one_host() -> None:
    # same host: base is the transit, so the age check is today's within it
    t = [T0]
    tx, rx = StateCodec(2), Receiver(StateCodec(2), FrameChecker(2, STALE, now=lambda: t[0]))
    s, out = StateMsg(2), StateMsg(2)
    s.seq, s.stamp_ns = 0, T0 - 50_000
    assert rx.feed(bytes(tx.encode(s)), out)
    s.seq, s.stamp_ns = 1, T0 - 50_000 - STALE - 1
    assert not rx.feed(bytes(tx.encode(s)), out) and rx.counters.rejected["stale"] == 1


# -- the plant: stale answers, port failures --------------------------------------------------------------


class _Sim:
    """Simulated CLOCK_MONOTONIC, a paced clock on it, and a plant port whose controller answers per `answer`."""

    def __init__(self, answer, raise_in: str = "", raise_at: int = -1) -> None:
        self.now = 10**12
        self.answer = answer  # k -> the state_seq the command answers (None: no command this period)
        self.raise_in, self.raise_at = raise_in, raise_at
        self.k = 0
        self.cmd_seqs: list[int] = []  # the cmd_seq of each state sent: the last applied command
        self.seq = 0
        self.counters = None

    def mono(self) -> int:
        return self.now

    def send_state(self, st: StateMsg) -> None:
        if self.raise_in == "send_state" and st.seq == self.raise_at:
            raise BusError("zenoh session closed")
        self.k = st.seq
        self.cmd_seqs.append(st.cmd_seq)

    def poll_cmd(self, out: CmdMsg) -> bool:
        if self.raise_in == "poll_cmd" and self.k == self.raise_at:
            raise RuntimeError("boom\nsecond line")
        ref = self.answer(self.k)
        if ref is None:
            return False
        self.seq += 1
        out.tau[:] = 0.0
        out.seq, out.state_seq, out.flags = self.seq, ref, 0
        return True


def paced(sim: _Sim, logs: list[str] | None = None, **kw) -> PlantReport:
    cfg = load_config("paper-case1", [], duration=1.0)
    logs = [] if logs is None else logs
    return run_paced(build_plant(cfg), sim, 1000.0, 0.7, 50.0, np.zeros(2), lambda rate: SimClock(rate, sim),
                     max_periods=kw.pop("max_periods", 2000), log=logs.append, stop=StopFlag(), mono=sim.mono,
                     orphan_hold_s=kw.pop("orphan_hold_s", 30.0), **kw)


def test_the_plant_ignores_answers_to_stale_states() -> None:
    # 50 ms timeout at 1 kHz: a quiet window of 50 periods. The controller answers until k = 100, stops,
    # and from k = 400 answers the old state 99 for 20 periods (it was stopped and resumed), then fresh ones.
    def answer(k: int) -> int | None:
        if k < 100 or k >= 420:
            return k
        return 99 if k >= 400 else None

    sim, logs = _Sim(answer), []
    rep = paced(sim, logs, max_periods=500)
    assert rep.stale_commands == 20 and rep.commands == 100 + 80
    assert rep.watchdog_trips == 1
    # the stale answers were not applied (the state's cmd_seq stays the last fresh one) and did not clear it
    assert sim.cmd_seqs[401:421] == [100] * 20
    back = [m for m in logs if "commands are back" in m]
    assert len(back) == 1 and "t = 0.420 s" in back[0], logs
    assert rep.as_dict()["stale_commands"] == 20


def test_the_stale_answer_boundary_is_the_quiet_window() -> None:
    # state_seq == k - 50 is the oldest state still answered; k - 51 is stale
    for lag, stale in ((50, 0), (51, 1)):
        sim = _Sim(lambda k, lag=lag: k if k < 200 else (k - lag if k == 200 else None))
        rep = paced(sim, max_periods=210)
        assert rep.stale_commands == stale and rep.commands == 201 - stale


def test_stale_answers_alone_leave_the_plant_orphaned() -> None:
    # a controller that only ever answers states from long ago is no controller: the hold ends the plant
    sim = _Sim(lambda k: k if k < 100 else 50)
    rep = paced(sim, max_periods=100_000, orphan_hold_s=0.2)
    assert rep.status == ORPHANED and rep.watchdog_trips == 1 and rep.stale_commands > 200


@pytest.mark.parametrize("where", ["send_state", "poll_cmd"])
def test_a_port_exception_ends_the_paced_loop_with_one_line(where: str, capsys) -> None:
    sim = _Sim(lambda k: k, raise_in=where, raise_at=30)
    rep = paced(sim, max_periods=100)
    assert rep.status == BUS_ERROR and rep.exit_code() == 1 and 29 <= rep.periods <= 30
    assert rep.exit_reason.startswith(f"bus error in {where} at t = ") and "\n" not in rep.exit_reason
    assert main_exit(rep) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"plant: bus error in {where}" in err and "exit 1" in err
    assert "Traceback" not in err


class _LockstepPort:
    def __init__(self, fail: str, at: int) -> None:
        self.fail, self.at, self.sent = fail, at, 0
        self.counters = None
        self.k = 0

    def send_state(self, st: StateMsg) -> None:
        if self.fail == "send_state" and st.seq == self.at:
            raise OSError("network is down")
        self.k = st.seq
        self.sent += 1

    def wait_cmd(self, out: CmdMsg, timeout_s: float) -> bool:
        if self.fail == "wait_cmd" and self.k == self.at:
            raise BusError("session closed")
        out.seq, out.state_seq, out.flags = self.k, self.k, 0
        out.tau[:] = 0.0
        return True

    def poll_cmd(self, out: CmdMsg) -> bool:  # pragma: no cover - not used in lock-step
        return False


@pytest.mark.parametrize("where,at", [("send_state", 0), ("send_state", 7), ("wait_cmd", 5)])
def test_a_port_exception_ends_the_lockstep_loop(where: str, at: int) -> None:
    cfg = load_config("paper-case1", [], duration=1.0)
    rep = run_lockstep(build_plant(cfg), _LockstepPort(where, at), 1000.0, 20.0, 1.0, log=lambda m: None,
                       stop=StopFlag())
    assert rep.status == BUS_ERROR and rep.exit_code() == 1 and f"bus error in {where}" in rep.exit_reason
    assert rep.periods == at
