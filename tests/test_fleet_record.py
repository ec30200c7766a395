"""The fleet recorder: one recorder, several robots' publishers, one router; late joiners and restarts.

Real processes and Zenoh sessions on loopback: a router, one ZenohTelemetrySink per robot in its own process
(client mode, driven line by line from here: put K rows, wait for a subscriber, end), and record_fleet in its
own process. The files are read back with the `mcap` package's reader and the file's own protobuf schema.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from _hostnet import free_port
from _procs import python_env
from mcap.reader import make_reader
from test_mcap import classes_from_file_schema

PUBLISHER = r"""
import json, sys, time
import numpy as np
from telemetry import events, schema
from telemetry.zenoh_sink import ZenohTelemetrySink

ep, robot, history, wait_s = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
scale = {"A": 1.0, "B": -2.0}[robot[0]]
sink = ZenohTelemetrySink(2, f"robot = {robot!r}\n", robot=robot, history=history, wait_s=wait_s,
                          zenoh={"mode": "client", "listen": [], "connect": [ep], "auth": "none"})
sink.set_wall_start_ns(1_765_000_000_000_000_000)
tick = 0
print("ready", flush=True)
for line in sys.stdin:
    cmd, *arg = line.split()
    if cmd == "put":  # K rows from the next tick on
        k = int(arg[0])
        rows = schema.empty_rows(k, 2)
        rows["tick"] = np.arange(tick, tick + k)
        rows["t"] = rows["tick"] * 1e-3
        rows["q"] = rows["tick"][:, None] * [scale, 0.5 * scale]
        sink.write_rows(rows)
        tick += k
    elif cmd == "overrun":  # the clock skips G ticks after the last row, as the loop's Overrun record says
        g = int(arg[0])
        sink.write_event(events.Overrun((tick - 1) * 1e-3, tick - 1, skipped_to=tick + g, skipped_total=g))
        tick += g
    elif cmd in ("match", "unmatch"):  # until a subscriber matches both keys (or none does)
        while (sink.tel.matching() and sink.ev.matching()) != (cmd == "match"):
            time.sleep(0.01)
    elif cmd == "end":
        sink.close()
        print(f"ok {sink.rows}", flush=True)
        break
    print("ok", flush=True)
"""

RECORDER = r"""
import json, sys
from telemetry.zenoh_record import record_fleet
ep, out_dir, name, robots = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4:]
res = record_fleet({"mode": "client", "listen": [], "connect": [ep], "auth": "none"}, robots, out_dir,
                   file_name=name, wait_s=20, log=lambda m: print(m, file=sys.stderr, flush=True))
print(json.dumps(res), flush=True)
"""

ROUTER = r"""
import sys
from rt_link import zenoh_bus
r = zenoh_bus.open_router([sys.argv[1]])
print("ready", flush=True)
sys.stdin.read()
zenoh_bus.close_session(r)
"""


def _child(code: str, *args: object) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", code, *map(str, args)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=python_env())


class Publisher:
    """One robot's ZenohTelemetrySink in its own process."""

    def __init__(self, ep: str, robot: str, history: int, wait_s: float) -> None:
        self.robot = robot
        self.proc = _child(PUBLISHER, ep, robot, history, wait_s)
        self.put_total = 0

    def ready(self) -> None:
        assert self.proc.stdout.readline().strip() == "ready", self.proc.stderr.read()

    def do(self, line: str) -> str:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        reply = self.proc.stdout.readline().strip()
        assert reply.startswith("ok"), f"{self.robot}: {line!r} -> {reply!r}: {self.proc.stderr.read()}"
        if line.startswith("put"):
            self.put_total += int(line.split()[1])
        return reply

    def end(self) -> int:
        rows = int(self.do("end").split()[1])
        assert self.proc.wait(timeout=20) == 0
        return rows


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    p = _child(ROUTER, ep)
    try:
        assert p.stdout.readline().strip() == "ready", p.stderr.read()
        yield ep
    finally:
        p.stdin.close()
        p.wait(timeout=10)


@contextmanager
def publishers(ep: str, robots: list[str], history: int, wait_s: float) -> Iterator[list[Publisher]]:
    pubs = [Publisher(ep, r, history, wait_s) for r in robots]
    try:
        for p in pubs:
            p.ready()
        yield pubs
    finally:
        for p in pubs:
            if p.proc.poll() is None:
                p.proc.kill()
                p.proc.wait()


def finish(rec: subprocess.Popen) -> dict:
    out, err = rec.communicate(timeout=30)
    assert rec.returncode == 0, err
    return json.loads(out.splitlines()[-1])


def read_rows(path: Path) -> tuple[np.ndarray, np.ndarray, dict[str, dict[str, str]]]:
    """Ticks and q of every /telemetry message, in file order, and the metadata, by an independent reader."""
    ticks, qs = [], []
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for sch, _ch, msg in reader.iter_messages(topics=["/telemetry"]):
            m = classes_from_file_schema(sch.data, sch.name).FromString(msg.data)
            ticks.append(m.tick)
            qs.append(list(m.q))
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return np.array(ticks, np.int64), np.array(qs).reshape(-1, 2), meta


def check_file(path: Path, robot: str, ticks: np.ndarray) -> None:
    """The file holds exactly these ticks' rows of this robot, in order, with its config and name."""
    got, q, meta = read_rows(path)
    assert np.array_equal(got, ticks)
    scale = {"A": 1.0, "B": -2.0}[robot[0]]
    assert np.array_equal(q, ticks[:, None] * [scale, 0.5 * scale])
    assert meta["rtctrl"]["bus_robot"] == robot
    # the config comes on its key from the publisher's cache (a query through the router sometimes got no
    # reply for seconds on a loaded host: about one run in four, when the query was all there was)
    assert meta["config"]["toml"] == f"robot = {robot!r}\n"


def test_one_recorder_writes_each_robots_rows_to_its_own_file(router: str, tmp_path: Path):
    """Recorder first, publishers after: each file has exactly its robot's rows; an overrun's gap is explained."""
    rec = _child(RECORDER, router, tmp_path, "{robot}.mcap", "A1", "B1")
    with publishers(router, ["A1", "B1"], history=0, wait_s=30) as (a, b):
        for p in (a, b):
            p.do("match")
        a.do("put 150")
        b.do("put 120")
        a.do("overrun 2")  # ticks 150 and 151 are never run: not missing rows
        a.do("put 150")
        b.do("put 80")
        assert (a.end(), b.end()) == (300, 200)
    res = finish(rec)
    ra, rb = res["robots"]["A1"], res["robots"]["B1"]
    for r, n in ((ra, 300), (rb, 200)):
        assert (r["rows"], r["published"], r["missed"], r["ended"]) == (n, n, 0, True)
        assert (r["from_history"], r["zenoh_missed"], r["tick_gaps"], r["sink_faults"]) == (0, 0, 0, [])
    assert (res["rows"], res["missed"], res["ended"]) == (500, 0, True)
    check_file(tmp_path / "A1.mcap", "A1", np.r_[0:150, 152:302])
    check_file(tmp_path / "B1.mcap", "B1", np.arange(200))


def test_a_late_recorder_gets_the_rows_put_before_it_from_the_publishers_cache(router: str, tmp_path: Path):
    with publishers(router, ["A2", "B2"], history=1000, wait_s=0) as (a, b):
        a.do("put 400")  # no subscriber yet: the rows go to the cache only
        b.do("put 250")
        rec = _child(RECORDER, router, tmp_path, "{robot}.mcap", "A2", "B2")
        for p in (a, b):
            p.do("match")
        a.do("put 100")
        b.do("put 50")
        a.end()
        b.end()
    res = finish(rec)
    for robot, before, total in (("A2", 400, 500), ("B2", 250, 300)):
        r = res["robots"][robot]
        assert (r["rows"], r["from_history"], r["published"], r["missed"]) == (total, before, total, 0)
        check_file(tmp_path / f"{robot}.mcap", robot, np.arange(total))


def test_a_restarted_recorder_says_what_it_missed(router: str, tmp_path: Path):
    """Killed mid-stream and started again on the same directory, the recorder gets the cache's last 100 rows and
    says it missed every row published before them."""
    with publishers(router, ["A3", "B3"], history=100, wait_s=0) as (a, b):
        first = _child(RECORDER, router, tmp_path, "{robot}.mcap", "A3", "B3")
        for p in (a, b):
            p.do("match")
            p.do("put 200")
        os.kill(first.pid, signal.SIGKILL)
        first.communicate(timeout=10)
        for p in (a, b):
            p.do("unmatch")
            p.do("put 300")  # while no recorder runs: only the last 100 stay in the cache
        second = _child(RECORDER, router, tmp_path, "{robot}-2.mcap", "A3", "B3")
        for p in (a, b):
            p.do("match")
            p.do("put 50")
            p.end()
    res = finish(second)
    for robot in ("A3", "B3"):
        r = res["robots"][robot]
        # 200 + 300 published before it joined, of which the cache held 100; then 50 live
        assert (r["published"], r["rows"], r["from_history"]) == (550, 150, 100)
        assert r["missed"] == 400 == 200 + 300 - 100  # what the first recorder got + the down time - the cache
        assert r["tick_gaps"] == 0 and r["zenoh_missed"] == 0  # it missed the start, nothing in between
        check_file(tmp_path / f"{robot}-2.mcap", robot, np.arange(400, 550))
    assert res["missed"] == 800
