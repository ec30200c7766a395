"""Recorder: a separate process that drains a ShmRing into MCAP (and other sinks).

The controller loop only writes rows into shared memory; all encoding and file I/O
happen here, in another interpreter, so they never take the loop's GIL.

Run by `start_recorder(...)` (the controller node's API) or by hand:

    python -m telemetry.recorder --ring NAME --out FILE.mcap [--config FILE.toml] [--meta k=v ...]

The recorder drains the ring every `poll` seconds and ends when the producer marks
the ring closed, on SIGTERM/SIGINT/SIGHUP, or when the producer is gone (its pid is
dead or a zombie, or it stopped making progress for `stale` seconds after it had
started; a producer stopped by SIGSTOP is not stale). At the end it drains what is left,
writes a `telemetry_drop` event and a `telemetry` metadata record with the dropped counts,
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
import errno
import importlib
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
from typing import Any, Protocol

import numpy as np

from telemetry.mcap_sink import CLOCK_EVENT, McapSink, wall_start_from_detail
from telemetry.ring import ShmRing, pid_alive, pid_state

__all__ = ["Recorder", "RecorderHandle", "pid_alive", "start_recorder", "main"]

DROP_EVENT = "telemetry_drop"
LOST_EVENT = "producer_lost"
STALE_EVENT = "producer_stale"
STATS_METADATA = "telemetry"

EXIT_OK = 0
EXIT_SINK_FAILED = 1
EXIT_START_FAILED = 2
EXIT_DISK_FULL = 3

DISK_FULL_ERRNOS = {errno.ENOSPC: "ENOSPC", errno.EFBIG: "EFBIG", errno.EDQUOT: "EDQUOT"}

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


class Sink(Protocol):
    """What the recorder writes to (McapSink is one; a Rerun sink can be another)."""

    def write_rows(self, rows: np.ndarray) -> None: ...

    def write_event(self, t: float, kind: str, joint: int = -1, detail: str = "", tick: int = 0) -> None: ...

    def close(self) -> None: ...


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
        self._dead: set[int] = set()  # sinks on a full disk: not written any more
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
                self._fan("write_rows", rows)
                total += rows.size
                self.rows += rows.size
                last = rows[-1]
                self.last_t, self.last_tick = float(last["t"]), int(last["tick"])
            if rows.size < self.batch or (limit is not None and total >= limit):
                break
        for ev in self.ring.read_events():
            if ev["kind"] == CLOCK_EVENT:
                self._clock(ev["detail"])
                continue
            self._event(ev["t"], ev["kind"], ev["joint"], ev["detail"], ev["tick"])
        return total

    def _clock(self, detail: str) -> None:
        """The producer's wall-clock start (a `clock` event): to each sink with set_wall_start_ns, not logged."""
        ns = wall_start_from_detail(detail)
        if ns is None:
            return
        for i, sink in enumerate(self.sinks):
            fn = getattr(sink, "set_wall_start_ns", None)
            if fn is None:
                continue
            if i in self._dead:
                continue
            try:
                fn(ns)
            except Exception as exc:
                self.sink_error(i, "set_wall_start_ns", exc)

    def _event(self, t: float, kind: str, joint: int, detail: str, tick: int) -> None:
        self._fan("write_event", t, kind, joint, detail, tick)
        self.events += 1

    def _fan(self, method: str, *args: Any) -> None:
        for i, sink in enumerate(self.sinks):
            if i in self._dead:
                continue
            try:
                getattr(sink, method)(*args)
            except Exception as exc:  # a failing sink never stops the others
                self.sink_error(i, method, exc)

    def sink_error(self, i: int, method: str, exc: BaseException) -> None:
        """Count a sink's failure; a full disk is a fault and ends that sink's writing (said once)."""
        self.sink_errors += 1
        sink = self.sinks[i]
        code = DISK_FULL_ERRNOS.get(getattr(exc, "errno", None) or 0)
        if code is not None and i not in self._dead:
            self._dead.add(i)
            self._failed.add(i)
            where = getattr(sink, "path", None) or type(sink).__name__
            why = getattr(exc, "strerror", None) or exc
            fault = f"disk full: writing {where}: {why} ({code}) after about {self.rows} rows; the log ends there"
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
            how = "is gone" if reason == LOST_EVENT else f"made no progress for {self.stale_s:g} s"
            self._event(self.last_t, reason, -1, f"producer pid {self.producer_pid} {how}; log ends here",
                        self.last_tick)
        self._event(self.last_t, DROP_EVENT, -1, f"dropped_rows={dropped} dropped_events={ev_dropped}",
                    self.last_tick)
        stats = self.stats()
        for i, sink in enumerate(self.sinks):
            add = getattr(sink, "add_metadata", None)
            if add is not None and i not in self._dead:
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
                if i in self._dead:  # its disk is full: closing fails again, already said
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


SinkSpec = str | tuple[str, dict[str, Any]]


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

    sinks: extra sinks built in the recorder, each "module:factory" or ("module:factory",
    options); the factory is called as factory(n_joints=, config_toml=, metadata=, **options).
    Call it before the real-time setup if possible; the recorder leaves SCHED_FIFO and the
    loop's CPUs anyway.
    """
    name = ring_name.name if isinstance(ring_name, ShmRing) else str(ring_name)
    out = os.fspath(out_path)
    spec = {
        "n_joints": int(n),
        "config_toml": config_toml,
        "metadata": {str(k): str(v) for k, v in (metadata or {}).items()},
        "sinks": [[s, {}] if isinstance(s, str) else [s[0], dict(s[1])] for s in sinks],
        "compression": compression,
        "flush_period_s": float(flush_period_s),
        "fsync": bool(fsync),
    }
    args = [sys.executable, "-c", _BOOT, "--ring", name, "--out", out, "--spec", "-",
            "--poll-ms", repr(poll_s * 1e3), "--stale-s", repr(float(stale_s or 0.0))]
    if cpus is not None:
        args += ["--cpus", ",".join(str(int(c)) for c in cpus)]
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.Popen(
        args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env,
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


def _make_sink(spec: str, options: dict[str, Any], n: int, config_toml: str, metadata: dict[str, str]) -> Sink:
    mod_name, _, attr = spec.partition(":")
    if not mod_name or not attr:
        raise ValueError(f"sink {spec!r} is not 'module:factory'")
    factory = getattr(importlib.import_module(mod_name), attr)
    return factory(n_joints=n, config_toml=config_toml, metadata=metadata, **options)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m telemetry.recorder", description=__doc__.splitlines()[0])
    p.add_argument("--ring", required=True, help="shared memory name of the ring")
    p.add_argument("--out", required=True, help="MCAP file to write")
    p.add_argument("--config", help="resolved config TOML file to embed")
    p.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE", help="extra rtctrl metadata")
    p.add_argument("--sink", action="append", default=[], metavar="MODULE:FACTORY", help="extra sink")
    p.add_argument("--spec", help="'-': read a JSON spec (config_toml, metadata, sinks, ...) from stdin")
    p.add_argument("--poll-ms", type=float, default=20.0)
    p.add_argument("--stale-s", type=float, default=1.0, help="0 = never end on a stalled producer")
    p.add_argument("--compression", default=None, choices=["zstd", "lz4", "none"])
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
        sink_specs = [(s, o) for s, o in spec.get("sinks", [])] + [(s, {}) for s in args.sink]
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
    sinks: list[Sink] = []
    try:
        sinks.append(McapSink(
            args.out, n, config_toml, metadata,
            flush_period_s=float(spec.get("flush_period_s", 0.25)),
            compression=args.compression or spec.get("compression", "zstd"),
            fsync=bool(spec.get("fsync", True)),
        ))
        for s, opts in sink_specs:
            sinks.append(_make_sink(s, opts, n, config_toml, metadata))
    except Exception as exc:
        print(f"recorder: cannot open sinks: {exc}", file=sys.stderr)
        for s in sinks:
            with contextlib.suppress(Exception):
                s.close()
        ring.close()
        return EXIT_START_FAILED

    rec = Recorder(ring, sinks, poll_s=args.poll_ms * 1e-3, stale_s=args.stale_s or None)
    threading.excepthook = rec.thread_error  # a sink thread's failure: one line and a fault, no traceback
    for reason in pending:
        rec.request_stop(reason)
    ring.set_consumer(os.getpid())
    _say({"ready": True, "pid": os.getpid(), "ring": ring.name, "out": args.out})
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
