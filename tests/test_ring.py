"""Shared-memory telemetry ring and the recorder process (real shared memory, real processes)."""

from __future__ import annotations

import errno
import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
import tracemalloc
from multiprocessing.shared_memory import SharedMemory
from pathlib import Path

import numpy as np
import pytest

from rt_ctrl.law import N_STATE, S_SHIFT, S_SING
from rt_ctrl.tap import RowBlock, columns, tap_ring, tap_row  # tap_ring: the fused ring_reserve + tap + ring_commit
from telemetry import events
from telemetry.mcap_read import read_log
from telemetry.recorder import (
    EXIT_DISK_FULL,
    LOST_EVENT,
    STALE_EVENT,
    Recorder,
    pid_alive,
    start_recorder,
)
from telemetry.ring import (
    EVENT_DTYPE,
    HEAD,
    PAYLOAD_BYTES,
    TAIL,
    ShmRing,
    pid_state,
    ring_pid,
    stale_rings,
)
from telemetry.schema import row_dtype
from telemetry.sinks import SinkSpec

REPO = Path(__file__).resolve().parents[1]
DROP = events.TelemetryDrop.TOPIC
SING = events.Singularity(0.5, 500, joint=1, s=0.25, omega=0.5, psi=1.0)  # the PRODUCER's event
CONFIG = '[run]\nduration = 20.0\nrate_hz = 1000.0\n\n[controller]\nkind = "nfppc"\n'
N = 2

# A consumer process: attaches, reads (max_rows at a time, sleeping between reads)
# until the ring is closed and empty, saves what it got.
CONSUMER = """
import sys, time
import numpy as np
from telemetry.ring import ShmRing
name, out, max_rows, sleep_s = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
ring = ShmRing.attach(name)
print("ready", flush=True)
parts = []
while True:
    closed = ring.closed
    rows = ring.read_available(max_rows)
    if rows.size:
        parts.append(rows)
    elif closed:
        break
    if sleep_s:
        time.sleep(sleep_s)
np.save(out, np.concatenate(parts) if parts else ring.rows[:0].copy())
ring.close()
"""

# A producer process: creates a ring (and, given an output path, starts its own
# recorder, as the controller node does), prints the ring name, waits for "go", writes
# rows and an event, prints "written" and then hangs (to be killed).
PRODUCER = """
import os, sys
import numpy as np
from rt_ctrl.law import N_STATE
from rt_ctrl.tap import columns, tap_row
from telemetry import events
from telemetry.recorder import start_recorder
from telemetry.ring import ShmRing
count, out = int(sys.argv[1]), sys.argv[2]
ring = ShmRing.create(2, 1 << 14)
if out:
    h = start_recorder(ring, out, 2, "", {}, poll_s=0.01)
    print(ring.name, h.pid, flush=True)
else:
    print(ring.name, 0, flush=True)
sys.stdin.readline()
cols = columns(2)
q = np.zeros(2)
S = np.zeros((N_STATE, 2))
for i in range(count):
    r = ring.try_reserve()
    if r >= 0:
        q[0] = i
        tap_row(ring.F, ring.I, r, cols, i * 1e-3, i, q, q, q, q, S, q, i, 0, 0)
        ring.commit()
ring.put_event(events.Singularity(0.5, 500, joint=1, s=0.25, omega=0.5, psi=1.0))
print("written", flush=True)
if sys.stdin.readline().strip() == "close-and-exit":
    ring.mark_closed()
    os._exit(0)  # at once, without unlinking (the resource tracker does that)
"""


class Inputs:
    """Per-tick tap inputs with distinct values, and the rows they make."""

    def __init__(self, count: int, n: int = N, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.count, self.n = count, n
        self.t = np.arange(count) * 1e-3
        self.q, self.dq, self.qd, self.dqd, self.tau = rng.normal(size=(5, count, n))
        self.S = rng.normal(size=(count, N_STATE, n))
        for k in (S_SING, S_SHIFT):  # flags are 0.0 / 1.0 (bool on the wire)
            self.S[:, k, :] = rng.random((count, n)) < 0.3
        self.lat = rng.integers(-(10**6), 10**9, size=count)
        self.cols = columns(n)
        block = RowBlock(n, count)
        for i in range(count):
            self.tap(block.F, block.I, i, i)
        self.rows = block.rows

    def tap(self, F: np.ndarray, I: np.ndarray, r: int, i: int) -> None:
        """Write tick i's row into slot r."""
        tap_row(F, I, r, self.cols, self.t[i], i, self.q[i], self.dq[i], self.qd[i], self.dqd[i],
                self.S[i], self.tau[i], int(self.lat[i]), 2 * i, 3 * i)


def same_bits(a: np.ndarray, b: np.ndarray) -> None:
    """Rows equal bit for bit."""
    assert a.dtype == b.dtype
    assert a.shape == b.shape
    np.testing.assert_array_equal(a.view(np.int64), b.view(np.int64))


def spawn(code: str, *args: object) -> subprocess.Popen:
    """A Python child running code in this interpreter (its packages import as here), with pipes."""
    return subprocess.Popen([sys.executable, "-c", code, *map(str, args)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def push_ticks(ring: ShmRing, count: int) -> None:
    """Push `count` zero rows with ticks 0, 1, ... (what a test's producer needs, not the hot path)."""
    for k in range(count):
        row = np.zeros((), dtype=row_dtype(ring.n_joints))
        row["tick"] = k
        ring.push(row)


@pytest.fixture
def ring():
    r = ShmRing.create(N, 64)
    yield r
    r.close()


# -- the ring in one process ------------------------------------------------------------


def test_layout_views_and_attach(ring: ShmRing) -> None:
    c = ShmRing.attach(ring.name)
    try:
        assert (c.n_joints, c.capacity, c.owner) == (N, 64, False)
        assert ring.rows.dtype == row_dtype(N)
        assert ring.F.shape == ring.I.shape == (64, row_dtype(N).itemsize // 8)
        assert np.shares_memory(ring.F, ring.rows) and np.shares_memory(ring.I, ring.rows)
        assert ring.rows.ctypes.data % 64 == 0
        assert ring.producer_pid == os.getpid()
        ring.rows[0]["tick"] = 7  # same memory on the other side
        assert c.rows[0]["tick"] == 7
        assert not c.closed
        ring.mark_closed()
        assert c.closed
    finally:
        c.close()
    assert os.path.exists(f"/dev/shm/{ring.name}")  # a consumer never unlinks


def test_attach_refuses_missing_and_foreign_segments() -> None:
    with pytest.raises(FileNotFoundError):
        ShmRing.attach("rtctrl_no_such_ring")
    shm = SharedMemory(create=True, size=4096)
    try:
        with pytest.raises(ValueError, match="not an rt-ctrl telemetry ring"):
            ShmRing.attach(shm.name)
    finally:
        shm.close()
        shm.unlink()


def test_the_name_holds_the_creating_pid(ring: ShmRing) -> None:
    assert ring.name.startswith(f"rtctrl-{os.getpid()}-") and ring_pid(ring.name) == os.getpid()
    assert ring_pid("psm_1234") is None and ring_pid("rtctrl-12-zz") is None
    assert ring.name not in stale_rings()  # this process lives


def test_close_unlinks_and_is_idempotent() -> None:
    r = ShmRing.create(1, 4)
    F = r.F  # a view still held: unmapping waits for process exit, unlinking does not
    r.close()
    r.close()
    assert not os.path.exists(f"/dev/shm/{r.name}")
    del F


def test_wrap_around_keeps_order(ring: ShmRing) -> None:
    src = Inputs(1000)
    c = ShmRing.attach(ring.name)
    try:
        got = []
        i = k = 0
        sizes = [1, 7, 63, 64, 5, 30]
        while i < src.count:
            for _ in range(min(sizes[k % len(sizes)], ring.capacity - ring.available, src.count - i)):
                r = ring.try_reserve()
                assert r == i % ring.capacity
                src.tap(ring.F, ring.I, r, i)
                ring.commit()
                i += 1
            got.append(c.read_available(max_rows=(k % 5) * 13 + 1))
            k += 1
        got.append(c.read_available())
        same_bits(np.concatenate(got), src.rows)
        assert ring.dropped == 0 and c.available == 0 and ring.tail == src.count
    finally:
        c.close()


def test_full_ring_drops_and_counts(ring: ShmRing) -> None:
    for _ in range(64):
        assert ring.try_reserve() >= 0
        ring.commit()
    assert [ring.try_reserve() for _ in range(10)] == [-1] * 10
    assert ring.dropped == 10 and ring.head == 64
    assert ring.read_available(3).shape == (3,)
    assert ring.try_reserve() == 64 % 64


def test_events_carry_records_drop_when_full_and_cut_long_text() -> None:
    assert EVENT_DTYPE.itemsize == 512
    r = ShmRing.create(N, 8, ev_capacity=4)
    c = ShmRing.attach(r.name)
    try:
        long = events.Fault(0.0, 100, events.CAUSE_PLANT, "é" * 400)  # 800 bytes of text
        sent = [long, events.Shift(0.1, 101, joint=1, window=3, s=0.1, omega=0.2),
                events.BusCounters.of(0.2, 102, {"accepted": 2**40, "corrupt": 7}, side="plant", bus_errors=1),
                events.Note(0.3, 103, "free", 0, "text")]
        assert [r.put_event(e) for e in sent] == [True] * 4
        assert not r.put_event(events.Overrun(0.4, 104)) and r.events_dropped == 1
        got = c.read_events()  # the consumer's side: records, oldest first
        assert got[1:] == sent[1:]
        assert type(got[0]) is events.Fault and (got[0].t, got[0].tick, got[0].cause) == (0.0, 100, "plant")
        cut = got[0].message
        assert cut.endswith("…") and set(cut[:-1]) == {"é"} and len(events.encode(got[0])) <= PAYLOAD_BYTES
        assert len(cut[:-1]) > 200  # cut at the end, not emptied
        assert r.put_event(events.Overrun(2.0, 2000, skipped_to=2003, skipped_total=3))
        assert c.read_events(max_events=5) == [events.Overrun(2.0, 2000, skipped_to=2003, skipped_total=3)]
        assert c.read_events() == [] and c.bad_events == 0
        with pytest.raises(TypeError):
            r.put_event(0.0, "overrun", -1, "", 0)  # records only
    finally:
        c.close()
        r.close()


def test_a_slot_that_does_not_decode_is_skipped_and_counted() -> None:
    with ShmRing.create(N, 8, ev_capacity=4) as r:
        r.put_event(events.Overrun(0.1, 1))
        r.put_event(events.Overrun(0.2, 2))
        r.events["topic"][0] = b"no_such_topic"
        r.events["size"][1] = PAYLOAD_BYTES + 1
        r.put_event(events.Overrun(0.3, 3))
        assert r.read_events() == [events.Overrun(0.3, 3)] and r.bad_events == 2


def test_producer_allocates_nothing() -> None:
    r = ShmRing.create(N, 16384)
    try:
        cols = columns(N)
        q, S = np.ones(N), np.ones((N_STATE, N))
        F, I = r.F, r.I
        reserve, commit = r.try_reserve, r.commit

        def loop(count: int, t0: int) -> None:
            for i in range(t0, t0 + count):
                slot = reserve()
                if slot >= 0:
                    tap_row(F, I, slot, cols, 1e-3 * i, i, q, q, q, q, S, q, i, i, i)
                    commit()

        loop(200, 0)  # warm up (numba load, first-call caches)
        tracemalloc.start()
        try:
            before = tracemalloc.get_traced_memory()[0]
            loop(10_000, 200)  # all committed
            mid = tracemalloc.get_traced_memory()[0]
            loop(10_000, 10_200)  # ring full: every row dropped
            after = tracemalloc.get_traced_memory()[0]
        finally:
            tracemalloc.stop()
        assert r.head == 16384 and r.dropped == 20_200 - 16384
        assert mid - before < 1024, f"{mid - before} bytes over 10,000 committed rows"
        assert after - mid < 1024, f"{after - mid} bytes over 10,000 dropped rows"
    finally:
        r.close()


def test_numba_kernels_match_python_path() -> None:
    src = Inputs(40)
    a, b = ShmRing.create(N, 32), ShmRing.create(N, 32)
    try:
        for i in range(src.count):
            ok = tap_ring(b.H, b.F, b.I, src.cols, src.t[i], i, src.q[i], src.dq[i], src.qd[i], src.dqd[i],
                           src.S[i], src.tau[i], int(src.lat[i]), 2 * i, 3 * i)
            assert ok == (i < 32)
            r = a.try_reserve()
            if r >= 0:
                src.tap(a.F, a.I, r, i)
                a.commit()
        assert (a.head, a.dropped) == (b.head, b.dropped) == (32, 8)
        same_bits(b.read_available(), src.rows[:32])
        same_bits(a.read_available(), src.rows[:32])
    finally:
        a.close()
        b.close()


@pytest.mark.perf
def test_producer_cost_per_row() -> None:
    """reserve + commit costs well under 1 us (min over repeats; about 0.2 us here)."""
    r = ShmRing.create(N, 1 << 14)
    try:
        reserve, commit = r.try_reserve, r.commit
        best = float("inf")
        for _ in range(5):
            r.H[TAIL] = r.H[HEAD]  # consume everything
            t0 = time.perf_counter_ns()
            for _ in range(10_000):
                if reserve() >= 0:
                    commit()
            best = min(best, (time.perf_counter_ns() - t0) / 10_000)
        assert r.dropped == 0
        assert best < 1000, f"reserve+commit {best:.0f} ns per row"
    finally:
        r.close()


# -- the ring across processes ----------------------------------------------------------


def _consume(ring: ShmRing, out: Path, max_rows: int, sleep_s: float) -> subprocess.Popen:
    p = spawn(CONSUMER, ring.name, out, max_rows, sleep_s)
    assert p.stdout.readline().strip() == "ready", p.stderr.read()
    return p


def test_wrap_across_processes_none_lost(tmp_path: Path) -> None:
    src = Inputs(20_000)
    ring = ShmRing.create(N, 8)
    try:
        p = _consume(ring, tmp_path / "got.npy", 3, 0.0)
        deadline = time.monotonic() + 20
        for i in range(src.count):
            while ring.available >= ring.capacity:  # test-only backpressure: wait for room
                assert time.monotonic() < deadline and p.poll() is None, "consumer stalled"
            r = ring.try_reserve()
            src.tap(ring.F, ring.I, r, i)
            ring.commit()
        ring.mark_closed()
        assert p.wait(20) == 0, p.stderr.read()
        assert ring.dropped == 0
        same_bits(np.load(tmp_path / "got.npy"), src.rows)
    finally:
        ring.close()


def test_slow_consumer_gets_exactly_the_rows_not_dropped(tmp_path: Path) -> None:
    src = Inputs(3000)
    ring = ShmRing.create(N, 16)
    try:
        p = _consume(ring, tmp_path / "got.npy", 4, 0.0005)
        committed = []
        for i in range(src.count):
            r = ring.try_reserve()
            if r >= 0:
                src.tap(ring.F, ring.I, r, i)
                ring.commit()
                committed.append(i)
            if i % 16 == 0:
                time.sleep(0)  # let the consumer in now and then
        ring.mark_closed()
        assert p.wait(20) == 0, p.stderr.read()
        got = np.load(tmp_path / "got.npy")
        assert ring.dropped > 0
        assert ring.dropped + len(got) == src.count
        assert got["tick"].tolist() == committed
        same_bits(got, src.rows[committed])
    finally:
        ring.close()


# -- the recorder -------------------------------------------------------------------


@pytest.mark.parametrize("capacity", [1 << 15, 512])
def test_recorder_writes_every_row_or_counts_the_drops(tmp_path: Path, capacity: int) -> None:
    src = Inputs(20_000, seed=3)
    out = tmp_path / "run.mcap"
    ring = ShmRing.create(N, capacity)
    try:
        h = start_recorder(ring.name, out, N, CONFIG, {"controller": "nfppc"})
        assert h.alive and ring.consumer_pid == h.pid
        committed = []
        for i in range(src.count):  # full speed, never waits
            r = ring.try_reserve()
            if r >= 0:
                src.tap(ring.F, ring.I, r, i)
                ring.commit()
                committed.append(i)
        ring.put_event(events.Singularity(12.0, 12000, joint=1, s=0.5, omega=0.5, psi=1.0))
        ring.mark_closed()
        assert h.wait(10) == 0  # ends by itself on `closed`
        assert not h.alive
    finally:
        ring.close()
    assert h.summary is not None and h.summary["end"] == "closed"
    log = read_log(out)
    assert not log.truncated
    assert log.config_toml == CONFIG and log.info["controller"] == "nfppc"
    assert log.rows["tick"].tolist() == committed
    same_bits(log.rows, src.rows[committed])
    dropped = src.count - len(committed)
    if capacity > src.count:
        assert dropped == 0
    else:
        assert dropped > 0
    assert h.summary["rows"] == len(committed) and h.summary["dropped_rows"] == dropped
    last = committed[-1]
    assert log.events == [events.Singularity(12.0, 12000, joint=1, s=0.5, omega=0.5, psi=1.0),
                          events.TelemetryDrop(last * 1e-3, last, dropped_rows=dropped, dropped_events=0)]
    stats = log.metadata["telemetry"]
    assert stats["dropped_rows"] == str(dropped) and stats["end"] == "closed" and stats["rows"] == str(len(committed))


@pytest.mark.parametrize("how", ["sibling-reaped", "sibling-zombie", "parent"])
def test_recorder_finishes_the_file_when_the_producer_is_killed(tmp_path: Path, how: str) -> None:
    """SIGKILL of the producer: the recorder notices (pid gone or zombie) and finishes the MCAP."""
    out = tmp_path / "killed.mcap"
    own = how == "parent"  # the producer started the recorder itself (the controller node's way)
    prod = spawn(PRODUCER, 5000, out if own else "")
    h = None
    try:
        name, rec_pid = prod.stdout.readline().split()
        if not own:
            h = start_recorder(name, out, N, CONFIG, {}, poll_s=0.01)
        prod.stdin.write("go\n")
        prod.stdin.flush()
        assert prod.stdout.readline().strip() == "written"
        prod.send_signal(signal.SIGKILL)
        t0 = time.monotonic()
        if how == "sibling-zombie":
            time.sleep(0.05)
            assert pid_alive(prod.pid) is False  # not reaped yet: a zombie counts as gone
        else:
            prod.wait(5)
        if h is not None:
            assert h.wait(5) == 0
            assert h.summary["end"] == LOST_EVENT
        else:  # not our child: wait for it to go away
            while pid_alive(int(rec_pid)):
                assert time.monotonic() - t0 < 5, "recorder did not finish"  # the hang guard
                time.sleep(0.01)
    finally:
        prod.kill()
        prod.wait(5)
    log = read_log(out)
    assert not log.truncated
    assert log.rows["tick"].tolist() == list(range(5000))
    np.testing.assert_array_equal(log.rows["q"][:, 0], np.arange(5000.0))
    assert [e.kind for e in log.events] == ["singularity", LOST_EVENT, DROP]
    assert log.events[0] == SING
    lost = log.events[1]
    assert isinstance(lost, events.ProducerEnd) and lost.pid == prod.pid and not lost.stale and lost.tick == 4999
    assert lost.t == 4999 * 1e-3 and log.events[-1] == events.TelemetryDrop(lost.t, 4999)
    assert log.metadata["telemetry"]["end"] == LOST_EVENT


def test_producer_that_closes_and_exits_at_once_ends_as_closed(tmp_path: Path) -> None:
    out = tmp_path / "exit.mcap"
    prod = spawn(PRODUCER, 10_000, "")
    try:
        name, _ = prod.stdout.readline().split()
        h = start_recorder(name, out, N, CONFIG, {}, poll_s=0.01)
        prod.stdin.write("go\n")
        prod.stdin.flush()
        assert prod.stdout.readline().strip() == "written"
        prod.stdin.write("close-and-exit\n")
        prod.stdin.flush()
        assert prod.wait(5) == 0
        assert h.wait(5) == 0
    finally:
        prod.kill()
        prod.wait(5)
    assert h.summary["end"] == "closed"
    assert len(read_log(out).rows) == 10_000


def test_a_long_drain_is_not_a_stale_producer(tmp_path: Path) -> None:
    """Rows that arrive during a long drain count as progress; closing then ends as closed."""
    out = tmp_path / "long.mcap"
    with ShmRing.create(N, 1 << 15) as ring:
        push_ticks(ring, 30_000)
        h = start_recorder(ring, out, N, CONFIG, stale_s=0.05, poll_s=0.005)
        ring.mark_closed()
        assert h.wait(10) == 0
    assert h.summary["end"] == "closed" and h.summary["rows"] == 30_000


def test_recorder_stop_drains_and_finishes(tmp_path: Path) -> None:
    src = Inputs(3000, seed=5)
    out = tmp_path / "stopped.mcap"
    with ShmRing.create(N, 4096) as ring:
        h = start_recorder(ring, out, N, CONFIG)
        for i in range(src.count):
            r = ring.try_reserve()
            src.tap(ring.F, ring.I, r, i)
            ring.commit()
        code = h.stop(10, grace=0)  # the ring is still open: SIGTERM, drain what is there, finish
        assert code == 0 and not h.alive
    assert h.summary["end"] == "signal SIGTERM"
    log = read_log(out)
    assert not log.truncated
    same_bits(log.rows, src.rows)


def test_close_then_stop_ends_as_closed(tmp_path: Path) -> None:
    """The controller node's order: close the ring, then stop the recorder."""
    out = tmp_path / "closed.mcap"
    ring = ShmRing.create(N, 256)
    h = start_recorder(ring, out, N, CONFIG)
    for _ in range(100):
        ring.push(np.zeros((), dtype=row_dtype(N)))
    ring.close()  # marks closed and unlinks; the attached recorder still drains it
    assert h.stop(10) == 0
    assert h.summary["end"] == "closed" and h.summary["rows"] == 100
    assert len(read_log(out).rows) == 100


def test_recorder_command_line(tmp_path: Path) -> None:
    out, cfg = tmp_path / "cli.mcap", tmp_path / "run.toml"
    cfg.write_text(CONFIG)
    with ShmRing.create(N, 256) as ring:
        p = subprocess.Popen([sys.executable, "-m", "telemetry.recorder", "--ring", ring.name, "--out", str(out),
                              "--config", str(cfg), "--meta", "preset=paper-case1", "--compression", "lz4"],
                             stdout=subprocess.PIPE, text=True, cwd=REPO)
        assert json.loads(p.stdout.readline())["ready"] is True
        for _ in range(10):
            ring.push(np.zeros((), dtype=row_dtype(N)))
    assert p.wait(10) == 0
    assert json.loads(p.stdout.read())["end"] == "closed"
    log = read_log(out)
    assert len(log.rows) == 10 and log.config_toml == CONFIG and log.info["preset"] == "paper-case1"


def test_recorder_ends_on_a_stale_heartbeat_only_after_the_producer_started(tmp_path: Path) -> None:
    out = tmp_path / "stale.mcap"
    with ShmRing.create(N, 64) as ring:
        h = start_recorder(ring, out, N, CONFIG, stale_s=0.3, poll_s=0.01)
        time.sleep(0.5)  # no progress yet (e.g. waiting for the plant): keep waiting
        assert h.alive
        ring.beat()
        for _ in range(10):
            ring.push(np.zeros((), dtype=row_dtype(N)))
        t0 = time.monotonic()
        assert h.wait(5) == 0
        assert time.monotonic() - t0 > 0.25  # not before stale_s of silence (h.wait is the hang guard)
    assert h.summary["end"] == STALE_EVENT
    log = read_log(out)
    assert len(log.rows) == 10 and not log.truncated
    assert [e.kind for e in log.events] == [STALE_EVENT, DROP]
    assert log.events[0] == events.ProducerEnd(0.0, 0, pid=os.getpid(), stale=True, stale_s=0.3)


FIFO_PARENT = """
import json, os, sys
from telemetry.recorder import start_recorder
from telemetry.ring import ShmRing
os.sched_setaffinity(0, {1})
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
ring = ShmRing.create(2, 64)
h = start_recorder(ring, sys.argv[1], 2, "")
print(json.dumps([os.sched_getscheduler(h.pid), sorted(os.sched_getaffinity(h.pid))]), flush=True)
ring.close()
sys.exit(h.stop(10))
"""


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs two CPUs")
def test_recorder_leaves_the_loops_class_and_cpu(tmp_path: Path) -> None:
    """Started from a SCHED_FIFO process pinned to CPU 1, the recorder runs SCHED_OTHER elsewhere."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except PermissionError:
        pytest.skip("SCHED_FIFO not permitted here")
    p = spawn(FIFO_PARENT, tmp_path / "x.mcap")
    out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    policy, cpus = json.loads(out)
    assert policy == os.SCHED_OTHER
    assert 1 not in cpus and cpus


def test_recorder_start_failure_is_reported(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="exited with code 2"):
        start_recorder("rtctrl_no_such_ring", tmp_path / "x.mcap", N, CONFIG)
    with ShmRing.create(N, 8) as ring, pytest.raises(RuntimeError, match="exited with code 2"):
        start_recorder(ring, tmp_path / "missing_dir" / "x.mcap", N, CONFIG)


def test_further_sinks_are_specs_built_in_the_recorder_process(tmp_path: Path) -> None:
    """A second MCAP file from a SinkSpec (lz4): the same rows and records as the main one."""
    second = tmp_path / "second.mcap"
    with ShmRing.create(N, 256) as ring:
        h = start_recorder(ring, tmp_path / "x.mcap", N, CONFIG, {"controller": "nfppc"},
                           sinks=[SinkSpec("mcap", {"path": str(second), "compression": "lz4"})])
        push_ticks(ring, 100)
        ring.put_event(SING)
        ring.mark_closed()
        assert h.wait(10) == 0
    a, b = read_log(tmp_path / "x.mcap"), read_log(second)
    same_bits(a.rows, b.rows)
    assert len(a.rows) == 100 and a.events == b.events and [e.kind for e in b.events] == ["singularity", DROP]
    assert b.info["controller"] == "nfppc" and b.config_toml == CONFIG


def test_an_unknown_sink_kind_fails_the_start(tmp_path: Path) -> None:
    with ShmRing.create(N, 8) as ring, pytest.raises(RuntimeError, match="exited with code 2"):
        start_recorder(ring, tmp_path / "x.mcap", N, CONFIG, sinks=[SinkSpec("count_sink:make", {})])


class _ListSink:
    def __init__(self, fail: bool = False) -> None:
        self.rows: list[np.ndarray] = []
        self.events: list[events.Event] = []
        self.fail = fail
        self.closed = False

    def write_rows(self, rows: np.ndarray) -> None:
        if self.fail:
            raise OSError("disk full")
        self.rows.append(rows)

    def write_event(self, ev: events.Event) -> None:
        self.events.append(ev)

    def close(self) -> None:
        self.closed = True


def test_a_failing_sink_does_not_stop_the_others() -> None:
    with ShmRing.create(N, 64) as ring:
        good, bad = _ListSink(), _ListSink(fail=True)
        rec = Recorder(ShmRing.attach(ring.name), [bad, good], poll_s=0.001, log=io.StringIO())
        push_ticks(ring, 50)
        ring.mark_closed()
        assert rec.run() == "closed"
        rec.ring.close()
    assert np.concatenate(good.rows)["tick"].tolist() == list(range(50))
    assert good.closed and bad.closed and rec.sink_errors >= 1
    assert good.events[-1] == events.TelemetryDrop(0.0, 49, dropped_rows=0, dropped_events=0)


class _FullDisk(_ListSink):
    """A sink whose disk fills after `ok` row batches (ENOSPC), and whose close fails the same way."""

    def __init__(self, ok: int, err: int = errno.ENOSPC) -> None:
        super().__init__()
        self.ok, self.err, self.path = ok, err, "/mnt/full/log.mcap"
        self.writes = 0

    def write_rows(self, rows: np.ndarray) -> None:
        self.writes += 1
        if self.writes > self.ok:
            raise OSError(self.err, os.strerror(self.err))
        self.rows.append(rows)

    def close(self) -> None:
        self.closed = True
        raise OSError(self.err, os.strerror(self.err))


@pytest.mark.parametrize("err,code", [(errno.ENOSPC, "ENOSPC"), (errno.EFBIG, "EFBIG")])
def test_a_full_disk_is_a_fault_said_once_and_that_sink_is_left_alone(err: int, code: str) -> None:
    said = io.StringIO()
    with ShmRing.create(N, 64) as ring:
        full, good = _FullDisk(ok=1, err=err), _ListSink()
        rec = Recorder(ShmRing.attach(ring.name), [full, good], poll_s=0.001, batch=10, log=said)
        push_ticks(ring, 50)
        ring.mark_closed()
        assert rec.run() == "closed"
        rec.ring.close()
    assert full.writes == 2  # one batch written, one refused, then never called again
    assert np.concatenate(good.rows)["tick"].tolist() == list(range(50))
    assert rec.faults == [f"disk full: writing /mnt/full/log.mcap: {os.strerror(err)} ({code}) after about 10 rows; "
                          "the log ends there"]
    assert said.getvalue().splitlines() == [f"recorder: {rec.faults[0]}"]  # the failing close is not said again
    assert rec.stats()["faults"] == rec.faults and rec.exit_code() == EXIT_DISK_FULL
    assert good.events[-1].kind == DROP and not any(e.kind == DROP for e in full.events)


def test_a_sink_threads_failure_is_the_sinks_fault_not_a_traceback() -> None:
    said = io.StringIO()
    with ShmRing.create(N, 8) as ring:
        sink = _ListSink()
        sink._thread = threading.Thread(target=lambda: None, name="mcap-flush")
        rec = Recorder(ShmRing.attach(ring.name), [sink], log=said)
        args = threading.ExceptHookArgs((OSError, OSError(errno.ENOSPC, "No space left on device"), None,
                                         sink._thread))
        rec.thread_error(args)
        rec.ring.close()
    assert len(rec.faults) == 1 and "ENOSPC" in rec.faults[0] and "Traceback" not in said.getvalue()


def test_a_stopped_producer_is_not_stale() -> None:
    """SIGSTOP of the producer (state T) holds the stale clock; after SIGCONT a silent producer is stale again."""
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        with ShmRing.create(N, 64) as ring:
            rec = Recorder(ShmRing.attach(ring.name), [_ListSink()], poll_s=0.005, stale_s=0.1,
                           producer_pid=sleeper.pid, log=io.StringIO())
            ring.push(np.zeros((), dtype=row_dtype(N)))  # it has started: silence can now be stale
            os.kill(sleeper.pid, signal.SIGSTOP)
            while pid_state(sleeper.pid) != "T":
                time.sleep(0.005)
            th = threading.Thread(target=rec.run)
            th.start()
            th.join(0.5)  # five times stale_s while stopped
            assert th.is_alive()
            os.kill(sleeper.pid, signal.SIGCONT)
            th.join(30)
            assert not th.is_alive() and rec.end == STALE_EVENT
            rec.ring.close()
    finally:
        sleeper.kill()
        sleeper.wait()
