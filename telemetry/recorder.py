"""Recorder: a separate process that drains a ShmRing into MCAP (and other sinks).

The controller loop only writes rows and event records into shared memory; all encoding and
file I/O happen here, in another interpreter, so they never take the loop's GIL.

Run by `start_recorder(...)` (the controller node's API) or by hand:

    python -m telemetry.recorder --ring NAME --out FILE.mcap [--config FILE.toml] [--meta k=v ...]
                                 [--sink '{"kind": "rerun", "options": {"mode": "save", "path": "x.rrd"}}']

Its sinks are telemetry.sinks.SinkSpec (plain JSON: a kind in telemetry.sinks.REGISTRY and its
options), built here with telemetry.sinks.make: the --out MCAP file, the specs of the JSON read on
stdin (`--spec -`: {"n_joints", "config_toml", "metadata", "sinks": [spec.to_json(), ...]}) and
each --sink. The child is `python -c` in the same interpreter (sys.executable), so its packages
import as in the parent: no PYTHONPATH is set.

The recorder drains the ring every `poll` seconds and ends when the producer marks
the ring closed, on SIGTERM/SIGINT/SIGHUP, or when the producer is gone (its pid is
dead or a zombie, or it stopped making progress for `stale` seconds after it had
started; a producer stopped by SIGSTOP is not stale). Every event record of the ring goes to
every sink's write_event, except events.Clock, which goes to set_wall_start_ns. At the end it
drains what is left, writes an events.ProducerEnd record if the producer was lost or stale, an
events.TelemetryDrop record and a `telemetry` metadata record with the dropped counts,
closes every sink and exits 0 (1 if a sink failed, 2 if it could not start, 3 if the disk was
full). A sink that hits a full disk (ENOSPC, EFBIG from RLIMIT_FSIZE, EDQUOT) is a fault: the
recorder says so once on stderr, stops writing to that sink (its file ends at the last
complete chunk; `telemetry.mcap_read.read_log` recovers it), keeps draining the ring into the
others, and names the fault in its summary (`"faults": [...]`). On stdout it prints one JSON line
`{"ready": ...}` once it is recording and one JSON summary line at the end. A Rerun web
sink made with keep_serving is only flushed then (the summary says `"serving": [URL]`)
and keeps serving until SIGTERM/SIGINT/SIGHUP or the producer is gone.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from telemetry import events
from telemetry.events import Event
from telemetry.ring import ShmRing, pid_alive, pid_state
from telemetry.sinks import FanSink, Sink, SinkSpec, disk_full_fault
from telemetry.sinks import make as make_sink

__all__ = ["Recorder", "RecorderHandle", "pid_alive", "start_recorder", "main"]

# Why a recording ended when the producer went away (Recorder.end, the summary's "end"): the
# kinds of the events.ProducerEnd record written then.
LOST_EVENT = "producer_lost"
STALE_EVENT = "producer_stale"
STATS_METADATA = "telemetry"

EXIT_OK = 0
EXIT_SINK_FAILED = 1
EXIT_START_FAILED = 2
EXIT_DISK_FULL = 3

# Runs first in the child: leave SCHED_FIFO before any import does real work, so a
# recorder started from a real-time process never competes with the loop's class.
_BOOT = (
    "import os\n"
    "try:\n"
    "    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))\n"
    "except (AttributeError, OSError):\n"
    "    pass\n"
    "import runpy\n"
    "runpy.run_module('telemetry.recorder', run_name='__main__', alter_sys=True)\n"
)


class Recorder:
    """Drains one ring into sinks until the ring closes, a stop is asked, or the producer is gone."""

    def __init__(
        self,
        ring: ShmRing,
        sinks: Sequence[Sink],
        poll_s: float = 0.02,
        stale_s: float | None = 1.0,
        batch: int = 8192,
        producer_pid: int | None = None,
        log: Any = None,
    ) -> None:
        if not poll_s > 0:
            raise ValueError("poll_s must be > 0")
        self.ring = ring
        self.sinks = list(sinks)
        # a failing sink never stops the others; one on a full disk is not written any more (fan.dead)
        self.fan = FanSink(self.sinks, on_failure=self.sink_error)
        self.poll_s = float(poll_s)
        self.stale_s = float(stale_s) if stale_s else None
        self.batch = max(int(batch), 1)
        self.producer_pid = ring.producer_pid if producer_pid is None else int(producer_pid)
        self.log = log if log is not None else sys.stderr
        self.rows = 0
        self.events = 0
        self.last_t = 0.0
        self.last_tick = 0
        self.end = ""
        self.dropped_rows = 0
        self.dropped_events = 0
        self.sink_errors = 0
        self._failed: set[int] = set()
        self.faults: list[str] = []
        self._stop = ""
        self.serving: list[Any] = []  # sinks finish() left serving (keep_serving web viewers)

    # -- control -------------------------------------------------------------------

    def request_stop(self, reason: str = "signal") -> None:
        """Ask run() to drain what is there and finish (safe from a signal handler)."""
        self._stop = self._stop or reason

    # -- draining ------------------------------------------------------------------

    def drain(self, limit: int | None = None) -> int:
        """Move available rows (up to about limit) and events to the sinks; returns rows moved."""
        total = 0
        while True:
            rows = self.ring.read_available(self.batch)
            if rows.size:
                self.fan.write_rows(rows)
                total += rows.size
                self.rows += rows.size
                last = rows[-1]
                self.last_t, self.last_tick = float(last["t"]), int(last["tick"])
            if rows.size < self.batch or (limit is not None and total >= limit):
                break
        for ev in self.ring.read_events():
            if isinstance(ev, events.Clock):  # the producer's wall-clock start: not logged
                self.fan.set_wall_start_ns(ev.wall_start_ns)
            else:
                self._event(ev)
        return total

    def _event(self, ev: Event) -> None:
        self.fan.write_event(ev)
        self.events += 1

    def sink_error(self, i: int, method: str, exc: BaseException) -> None:
        """Count a sink's failure; a full disk is a fault and ends that sink's writing (said once)."""
        self.sink_errors += 1
        sink = self.sinks[i]
        fault = disk_full_fault(sink, exc, f" after about {self.rows} rows")
        if fault is not None and i not in self.fan.dead:
            self.fan.dead.add(i)
            self._failed.add(i)
            self.faults.append(fault)
            print(f"recorder: {fault}", file=self.log, flush=True)
        elif i not in self._failed:
            self._failed.add(i)
            print(f"recorder: {type(sink).__name__}.{method} failed: {exc}", file=self.log, flush=True)

    def thread_error(self, args: Any) -> None:
        """threading.excepthook: a sink's own thread (e.g. McapSink's flusher) failed: count it, no traceback."""
        name = args.thread.name if args.thread is not None else "?"
        for i, sink in enumerate(self.sinks):
            if args.thread is not None and getattr(sink, "_thread", None) is args.thread:
                self.sink_error(i, f"thread {name}", args.exc_value)
                return
        self.sink_errors += 1
        print(f"recorder: thread {name} failed: {args.exc_value}", file=self.log, flush=True)

    # -- main loop -----------------------------------------------------------------

    def run(self) -> str:
        """Drain until the end; finish the sinks; return why it ended."""
        ring = self.ring
        last_prog = ring.progress
        last_change = time.monotonic()
        moving = last_prog > 0
        reason = ""
        try:
            while not reason:
                closed = ring.closed  # read before draining: everything below it is committed
                got = self.drain(limit=ring.capacity)
                now = time.monotonic()
                prog = ring.progress
                if prog != last_prog or got:
                    last_prog, last_change, moving = prog, now, True
                if closed:
                    reason = "closed"
                elif self._stop:
                    reason = self._stop
                elif ring.closed:
                    continue  # closed while draining: drain again and end as "closed"
                elif not pid_alive(self.producer_pid):
                    reason = LOST_EVENT
                elif self.stale_s is not None and moving and now - last_change > self.stale_s:
                    if pid_state(self.producer_pid) in ("T", "t"):  # stopped (SIGSTOP) or traced: it may go on
                        last_change = now
                    else:
                        reason = STALE_EVENT
                elif got < self.batch:
                    time.sleep(self.poll_s)
        except Exception as exc:  # e.g. a corrupt ring: still finish the files
            reason = f"error: {exc}"
            self.sink_errors += 1
            print(f"recorder: {reason}", file=self.log, flush=True)
        self.finish(reason)
        return reason

    def finish(self, reason: str) -> None:
        """Drain what is left, write the drop count, close the sinks."""
        if not reason.startswith("error"):
            try:
                self.drain(limit=self.ring.capacity)
            except Exception as exc:
                reason = f"error: {exc}"
                self.sink_errors += 1
                print(f"recorder: {reason}", file=self.log, flush=True)
        self.end = reason
        self.dropped_rows = dropped = self.ring.dropped
        self.dropped_events = ev_dropped = self.ring.events_dropped
        if reason in (LOST_EVENT, STALE_EVENT):
            stale = reason == STALE_EVENT
            self._event(events.ProducerEnd(self.last_t, self.last_tick, pid=self.producer_pid, stale=stale,
                                           stale_s=float(self.stale_s or 0.0) if stale else 0.0))
        self._event(events.TelemetryDrop(self.last_t, self.last_tick, dropped_rows=dropped,
                                         dropped_events=ev_dropped))
        stats = self.stats()
        for i, sink in enumerate(self.sinks):
            add = getattr(sink, "add_metadata", None)
            if add is not None and i not in self.fan.dead:
                try:
                    add(STATS_METADATA, {k: str(v) for k, v in stats.items() if k != "faults"})
                except Exception as exc:
                    self.sink_error(i, "add_metadata", exc)
            try:
                if getattr(sink, "keep_serving", False) and not reason.startswith(("error", "signal")):
                    sink.finish()  # a web viewer: everything sent, still serving (see serve())
                    self.serving.append(sink)
                else:
                    sink.close()
            except Exception as exc:
                if i in self.fan.dead:  # its disk is full: closing fails again, already said
                    continue
                self.sink_error(i, "close", exc)

    def serve(self) -> None:
        """Keep the sinks left serving by finish() (web viewers) up until SIGTERM/SIGINT/SIGHUP or the
        producer is gone, then close them."""
        try:
            for sink in self.serving:
                sink.serve(alive=lambda: not self._stop and pid_alive(self.producer_pid))
        finally:
            for sink in self.serving:
                try:
                    sink.close()
                except Exception as exc:
                    self.sink_errors += 1
                    print(f"recorder: {type(sink).__name__}.close failed: {exc}", file=self.log, flush=True)
            self.serving = []

    def stats(self) -> dict[str, Any]:
        """Counts (rows, events, drops as of finish, end reason)."""
        return {
            "rows": self.rows,
            "events": self.events,
            "dropped_rows": self.dropped_rows,
            "dropped_events": self.dropped_events,
            "end": self.end,
            "ring_capacity": self.ring.capacity,
            "sink_errors": self.sink_errors,
            "bad_events": self.ring.bad_events,
            "faults": list(self.faults),
        }

    def exit_code(self) -> int:
        """EXIT_DISK_FULL after a full disk, EXIT_SINK_FAILED after another sink error, else EXIT_OK."""
        if self.faults:
            return EXIT_DISK_FULL
        return EXIT_SINK_FAILED if self.sink_errors else EXIT_OK


# ---------------------------------------------------------------------------
# Launching from the controller process


class RecorderHandle:
    """A running recorder subprocess."""

    def __init__(self, proc: subprocess.Popen, out_path: str) -> None:
        self.proc = proc
        self.out_path = out_path
        self.summary: dict[str, Any] | None = None
        self._buf = b""
        self._eof = False
        self._fd = proc.stdout.fileno() if proc.stdout is not None else -1

    @property
    def pid(self) -> int:
        """The recorder's pid."""
        return self.proc.pid

    @property
    def alive(self) -> bool:
        """True while the recorder process runs."""
        return self.proc.poll() is None

    def _read_line(self, timeout: float) -> dict[str, Any] | None:
        """Next JSON line from the recorder's stdout within timeout (None on EOF or timeout)."""
        deadline = time.monotonic() + timeout
        while b"\n" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0 or self._fd < 0 or self._eof:
                return None
            ready, _, _ = select.select([self._fd], [], [], left)
            if not ready:
                return None
            chunk = os.read(self._fd, 65536)
            if not chunk:
                self._eof = True
                return None
            self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        try:
            return json.loads(line)
        except ValueError:
            return {}

    def wait_ready(self, timeout: float) -> None:
        """Wait for the recorder's ready line; raise RuntimeError if it exits or times out."""
        msg = self._read_line(timeout)
        while msg is not None and "ready" not in msg:
            msg = self._read_line(timeout)
        if msg is None:
            code = self.proc.poll()
            if code is None and self._eof:  # stdout closed: it is exiting
                with contextlib.suppress(subprocess.TimeoutExpired):
                    code = self.proc.wait(5.0)
            if code is None:
                self.stop(1.0)
                raise RuntimeError(f"recorder for {self.out_path} not ready after {timeout:g} s")
            raise RuntimeError(f"recorder for {self.out_path} exited with code {code} before it was ready")

    def wait(self, timeout: float | None = None) -> int | None:
        """Wait for the recorder to end by itself (e.g. after the ring is closed); its exit code or None."""
        try:
            code = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None
        self._collect()
        return code

    def stop(self, timeout: float = 10.0, grace: float = 0.5) -> int:
        """End the recorder; its exit code.

        Waits up to grace for it to end by itself (it does once the ring is closed), then
        sends SIGTERM (drain what is there, finish the file, exit 0), waits up to timeout,
        then SIGKILLs.
        """
        if grace > 0 and self.proc.poll() is None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(grace)
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._collect()
        return self.proc.returncode

    def wait_summary(self, timeout: float) -> dict[str, Any] | None:
        """Wait up to timeout for the end summary line (the files are closed by then); None if none came.

        A recorder with a web viewer sends it, with "serving": [URL], and keeps serving until stop().
        """
        deadline = time.monotonic() + timeout
        while self.summary is None and self._fd >= 0:
            msg = self._read_line(max(deadline - time.monotonic(), 0.0))
            if msg is None:
                break
            if "end" in msg:
                self.summary = msg
        return self.summary

    def _collect(self) -> None:
        """Read the summary line once the process has exited."""
        if self._fd < 0:
            return
        while True:
            msg = self._read_line(0.5)
            if msg is None:
                break
            if "end" in msg:
                self.summary = msg
        with contextlib.suppress(Exception):
            self.proc.stdout.close()  # type: ignore[union-attr]
        self._fd = -1


def mcap_spec(out_path: str | os.PathLike, compression: str = "zstd", flush_period_s: float = 0.25,
              fsync: bool = True) -> SinkSpec:
    """The spec of the recorder's MCAP file."""
    return SinkSpec("mcap", {"path": os.fspath(out_path), "compression": compression,
                             "flush_period_s": float(flush_period_s), "fsync": bool(fsync)})


def start_recorder(
    ring_name: str | ShmRing,
    out_path: str | os.PathLike,
    n: int,
    config_toml: str,
    metadata: dict[str, str] | None = None,
    *,
    sinks: Sequence[SinkSpec] = (),
    poll_s: float = 0.02,
    stale_s: float | None = 1.0,
    compression: str = "zstd",
    flush_period_s: float = 0.25,
    fsync: bool = True,
    cpus: Sequence[int] | None = None,
    ready_timeout: float = 30.0,
    wait_ready: bool = True,
) -> RecorderHandle:
    """Start a recorder process on the ring; returns once it records (unless wait_ready=False).

    Parameters
    ----------
    ring_name : str or ShmRing
        The ring to drain.
    out_path : path
        The MCAP file (written with compression, flush_period_s (s) and fsync).
    n : int
        Joints (the ring's).
    config_toml, metadata
        The run's resolved config and the `rtctrl` metadata of every sink.
    sinks : sequence of SinkSpec
        Further sinks, built in the recorder by telemetry.sinks.make (e.g. SinkSpec("rerun", {...}),
        SinkSpec("zenoh", {"robot": "arm", "listen": [...]})).
    poll_s, stale_s : float
        The drain period (s) and the no-progress limit of the producer (s; None: never stale).

    Call it before the real-time setup if possible; the recorder leaves SCHED_FIFO and the
    loop's CPUs anyway.
    """
    name = ring_name.name if isinstance(ring_name, ShmRing) else str(ring_name)
    out = os.fspath(out_path)
    every = [mcap_spec(out, compression, flush_period_s, fsync), *sinks]
    spec = {
        "n_joints": int(n),
        "config_toml": config_toml,
        "metadata": {str(k): str(v) for k, v in (metadata or {}).items()},
        "sinks": [s.to_json() for s in every],
    }
    args = [sys.executable, "-c", _BOOT, "--ring", name, "--spec", "-",
            "--poll-ms", repr(poll_s * 1e3), "--stale-s", repr(float(stale_s or 0.0))]
    if cpus is not None:
        args += ["--cpus", ",".join(str(int(c)) for c in cpus)]
    proc = subprocess.Popen(
        args, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
        start_new_session=True,  # a terminal's Ctrl-C goes to the controller, which closes the ring
    )
    try:
        assert proc.stdin is not None
        proc.stdin.write(json.dumps(spec).encode())
        proc.stdin.close()
    except BrokenPipeError:
        pass
    handle = RecorderHandle(proc, out)
    if wait_ready:
        handle.wait_ready(ready_timeout)
    return handle


# ---------------------------------------------------------------------------
# The recorder process


def leave_cpus(cpus: Sequence[int] | None = None) -> set[int]:
    """Move off the loop's CPUs: to cpus, or, if pinned by the parent, to the other CPUs."""
    try:
        if cpus:
            os.sched_setaffinity(0, set(cpus))
        else:
            mine = os.sched_getaffinity(0)
            every = set(range(os.cpu_count() or 1))
            others = every - mine
            if others and mine < every:
                with contextlib.suppress(OSError):
                    os.sched_setaffinity(0, others)
        return set(os.sched_getaffinity(0))
    except (AttributeError, OSError, ValueError):
        return set()


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m telemetry.recorder", description=__doc__.splitlines()[0])
    p.add_argument("--ring", required=True, help="shared memory name of the ring")
    p.add_argument("--out", help="MCAP file to write")
    p.add_argument("--config", help="resolved config TOML file to embed")
    p.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE", help="extra rtctrl metadata")
    p.add_argument("--sink", action="append", default=[], metavar="JSON",
                   help='extra sink: a SinkSpec as JSON, {"kind": "mcap|rerun|zenoh", "options": {...}}')
    p.add_argument("--spec", help="'-': read a JSON spec (n_joints, config_toml, metadata, sinks) from stdin")
    p.add_argument("--poll-ms", type=float, default=20.0)
    p.add_argument("--stale-s", type=float, default=1.0, help="0 = never end on a stalled producer")
    p.add_argument("--compression", default=None, choices=["zstd", "lz4", "none"], help="of the --out file")
    p.add_argument("--cpus", help="comma-separated CPUs to run on")
    return p


def _say(msg: dict[str, Any]) -> None:
    """One JSON line on stdout (nobody may be reading any more: the parent can be gone)."""
    with contextlib.suppress(OSError, ValueError):
        print(json.dumps(msg), flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the recorder process; returns the exit code."""
    args = _parser().parse_args(argv)
    rec: Recorder | None = None
    pending: list[str] = []

    def on_signal(signum: int, _frame: object) -> None:
        reason = f"signal {signal.Signals(signum).name}"
        if rec is None:
            pending.append(reason)
        else:
            rec.request_stop(reason)

    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, on_signal)
    # A file over RLIMIT_FSIZE: EFBIG from write() (a disk-full fault), not death by SIGXFSZ.
    with contextlib.suppress(AttributeError, ValueError, OSError):
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    with contextlib.suppress(AttributeError, OSError):
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    try:
        cpus = [int(c) for c in args.cpus.split(",") if c.strip()] if args.cpus else None
    except ValueError:
        print(f"recorder: bad --cpus {args.cpus!r}", file=sys.stderr)
        return EXIT_START_FAILED
    leave_cpus(cpus)

    spec: dict[str, Any] = {}
    try:
        if args.spec == "-":
            spec = json.loads(sys.stdin.read() or "{}")
        config_toml = spec.get("config_toml", "")
        if args.config:
            config_toml = Path(args.config).read_text()
        metadata = dict(spec.get("metadata", {}))
        for kv in args.meta:
            key, sep, value = kv.partition("=")
            if not sep:
                raise ValueError(f"--meta {kv!r} is not KEY=VALUE")
            metadata[key] = value
        specs = [mcap_spec(args.out, args.compression or "zstd")] if args.out else []
        specs += [SinkSpec.from_json(s) for s in spec.get("sinks", [])]
        specs += [SinkSpec.from_json(json.loads(s)) for s in args.sink]
        if not specs:
            raise ValueError("no sink: give --out, --sink or a spec with sinks")
    except (OSError, ValueError, TypeError) as exc:
        print(f"recorder: bad input: {exc}", file=sys.stderr)
        return EXIT_START_FAILED

    try:
        ring = ShmRing.attach(args.ring)
    except (OSError, ValueError) as exc:
        print(f"recorder: cannot attach ring {args.ring!r}: {exc}", file=sys.stderr)
        return EXIT_START_FAILED
    n = ring.n_joints
    if int(spec.get("n_joints", n)) != n:
        print(f"recorder: ring {args.ring!r} has {n} joints, expected {spec['n_joints']}", file=sys.stderr)
        ring.close()
        return EXIT_START_FAILED
    made: list[Sink] = []
    try:
        for s in specs:
            made.append(make_sink(s, n, config_toml, metadata))
    except Exception as exc:
        print(f"recorder: cannot open sinks: {exc}", file=sys.stderr)
        for m in made:
            with contextlib.suppress(Exception):
                m.close()
        ring.close()
        return EXIT_START_FAILED

    rec = Recorder(ring, made, poll_s=args.poll_ms * 1e-3, stale_s=args.stale_s or None)
    threading.excepthook = rec.thread_error  # a sink thread's failure: one line and a fault, no traceback
    for reason in pending:
        rec.request_stop(reason)
    ring.set_consumer(os.getpid())
    out = next((s.options.get("path") for s in specs if s.kind == "mcap"), None)
    _say({"ready": True, "pid": os.getpid(), "ring": ring.name, "out": out})
    try:
        rec.run()
    finally:
        ring.close()
    end = rec.stats()
    if rec.serving:  # the files are closed; web viewers keep serving until SIGTERM (RecorderHandle.stop)
        end["serving"] = [getattr(s, "url", "") for s in rec.serving]
    _say(end)
    rec.serve()
    return rec.exit_code()


if __name__ == "__main__":
    sys.exit(main())
