"""Shared-memory single-producer single-consumer rings: telemetry rows and typed event records.

The controller loop (producer) writes rows into a block of shared memory and the
recorder process (consumer) copies them out. The producer never waits, allocates,
locks or makes a system call: a full ring drops the row and counts it.

Layout of the segment (all words int64, little-endian):

- header, 512 bytes: constants (magic, version, capacity, n_joints, ...), then the
  producer-written words (head, dropped, heartbeat, event head, events dropped) on
  their own cache lines, then the consumer-written words (tail, event tail), so the
  two sides never write the same cache line;
- `capacity` rows of `telemetry.schema.row_dtype(n)`, seen as 2-D float64 F and
  int64 I arrays for `rt_ctrl.tap.tap_row`;
- `ev_capacity` event slots of EVENT_DTYPE (512 bytes each): `size` (uint32, bytes used in
  `payload`), `topic` (28 bytes, the record's topic, telemetry.events: "shift", "fault", ..., NUL
  padded) and `payload` (480 bytes: the record as its topic's protobuf message,
  events.encode). A record whose message is longer (a long Fault message) has its longest text
  cut at a UTF-8 boundary, ending in "…" (events.encode_within).

head and tail count rows ever written and consumed; slot = index % capacity.

Names and leftovers. A ring's name is `rtctrl-<pid>-<random>` (the creating pid), so a ring
left by a killed run (SIGKILL runs no cleanup) is recognised by its dead pid: `stale_rings()`
lists them and `remove_stale_rings()` unlinks them (the launcher does at every start).

Memory ordering. The producer writes a row, then stores head + 1; the consumer
loads head, then copies the rows below it, then stores the new tail. Each index is
one aligned 8-byte store, which is atomic on x86-64, and x86-64 (TSO) keeps stores
in program order, loads in program order and a store after earlier loads, so a
reader on another core that sees the new head also sees the row, and the producer
that sees the new tail never overwrites a row still being copied. The Python methods rely on that (the interpreter
cannot reorder across the numba call that writes the row). On a weakly ordered CPU
(ARM, POWER) the Python path would need a release fence before the head store and
an acquire fence after the head load; the numba kernels `ring_reserve` and
`ring_commit` use acquire loads and release stores and are correct everywhere.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import re
import secrets
import sys
from multiprocessing.shared_memory import SharedMemory

import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from telemetry import events
from telemetry.events import Event
from telemetry.schema import _check_n, row_dtype

MAGIC = int.from_bytes(b"RTCRING\x00", "little")
VERSION = 2  # 2: event slots carry typed records (1: kind and detail text)

# Header words (index into the int64 header view H).
W_MAGIC = 0
W_VERSION = 1
W_CAPACITY = 2
W_N_JOINTS = 3
W_ROW_WORDS = 4
W_EV_CAPACITY = 5
W_EV_SIZE = 6
W_PRODUCER_PID = 7
W_CLOSED = 8
W_CONSUMER_PID = 9
W_ROWS_OFFSET = 10
W_EV_OFFSET = 11
# Written by the producer only (byte 128: own cache line pair).
HEAD = 16
DROPPED = 17
HEARTBEAT = 18
EV_HEAD = 19
EV_DROPPED = 20
# Written by the consumer only (byte 256).
TAIL = 32
EV_TAIL = 33
HEADER_WORDS = 64
HEADER_BYTES = HEADER_WORDS * 8

TOPIC_BYTES = 28
PAYLOAD_BYTES = 480
EVENT_DTYPE = np.dtype([("size", "<u4"), ("topic", f"S{TOPIC_BYTES}"), ("payload", "u1", (PAYLOAD_BYTES,))])
assert EVENT_DTYPE.itemsize == 512
assert max(len(cls.TOPIC) for cls in events.RECORDS) <= TOPIC_BYTES

NAME_PREFIX = "rtctrl-"
SHM_DIR = "/dev/shm"
_NAME_RE = re.compile(r"^rtctrl-(\d+)-[0-9a-f]+$")

DEFAULT_CAPACITY = 1 << 15  # 32.8 s of rows at 1 kHz
DEFAULT_EV_CAPACITY = 1024


# ---------------------------------------------------------------------------
# numba kernels (for a numba-compiled producer; H is the int64 header view)


def _item_ptr(context, builder, signature, args):
    aryty = signature.args[0]
    ary = context.make_array(aryty)(context, builder, args[0])
    idx = context.cast(builder, args[1], signature.args[1], types.intp)
    return cgutils.get_item_pointer(context, builder, aryty, ary, [idx])


@intrinsic
def load_acquire(typingctx, arr, idx):
    """Atomic acquire load of the int64 arr[idx]."""
    if not (isinstance(arr, types.Array) and arr.dtype == types.int64 and isinstance(idx, types.Integer)):
        return None

    def codegen(context, builder, signature, args):
        return builder.load_atomic(_item_ptr(context, builder, signature, args), "acquire", 8)

    return types.int64(arr, idx), codegen


@intrinsic
def store_release(typingctx, arr, idx, value):
    """Atomic release store of value into the int64 arr[idx]."""
    if not (isinstance(arr, types.Array) and arr.dtype == types.int64 and isinstance(idx, types.Integer)
            and isinstance(value, types.Integer)):
        return None

    def codegen(context, builder, signature, args):
        v = context.cast(builder, args[2], signature.args[2], types.int64)
        builder.store_atomic(v, _item_ptr(context, builder, signature, args), "release", 8)
        return context.get_dummy_value()

    return types.void(arr, idx, value), codegen


@njit(cache=True, nogil=True)
def ring_reserve(H: np.ndarray) -> int:
    """Slot for the next row, or -1 when the ring is full (the row is counted as dropped)."""
    head = H[HEAD]
    cap = H[W_CAPACITY]
    if head - load_acquire(H, TAIL) >= cap:
        H[DROPPED] += 1
        return -1
    return head % cap


@njit(cache=True, nogil=True)
def ring_commit(H: np.ndarray) -> None:
    """Publish the row written into the reserved slot."""
    store_release(H, HEAD, H[HEAD] + 1)


# ---------------------------------------------------------------------------


def _align(n: int, a: int = 64) -> int:
    return (n + a - 1) // a * a


def pid_alive(pid: int) -> bool:
    """False when pid is gone or a zombie; True when alive or unknown (pid <= 0)."""
    if pid <= 0:
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    return pid_state(pid) not in ("Z", "X", "")


def pid_state(pid: int) -> str:
    """The process state letter from /proc (R, S, T, Z, ...); "" when the process is gone, "?" if unknown."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            stat = fh.read()
    except FileNotFoundError:
        return "" if os.path.isdir("/proc/self") else "?"
    except OSError:
        return "?"
    return stat[stat.rfind(b")") + 2 :][:1].decode("ascii", "replace") or "?"


def ring_name(pid: int | None = None) -> str:
    """A fresh ring name holding the creating pid: rtctrl-<pid>-<8 hex digits>."""
    return f"{NAME_PREFIX}{os.getpid() if pid is None else int(pid)}-{secrets.token_hex(4)}"


def ring_pid(name: str) -> int | None:
    """The creating pid in a ring name made by ring_name, or None."""
    m = _NAME_RE.match(name.lstrip("/"))
    return int(m.group(1)) if m else None


def stale_rings(directory: str = SHM_DIR) -> list[str]:
    """Names of rings left by dead processes: rtctrl-<pid>-* whose pid is gone, owned by this user.

    Also rings with the old default names (psm_*) whose header says they are rt-ctrl rings of a
    dead producer. Never a ring of a live process.
    """
    try:
        entries = list(os.scandir(directory))
    except OSError:
        return []
    uid = os.getuid()
    out: list[str] = []
    for e in entries:
        try:
            if not e.is_file(follow_symlinks=False) or e.stat(follow_symlinks=False).st_uid != uid:
                continue
        except OSError:
            continue
        pid = ring_pid(e.name)
        if pid is None and e.name.startswith("psm_"):
            pid = _legacy_producer(e.path)
        if pid is not None and pid > 0 and not pid_alive(pid):
            out.append(e.name)
    return sorted(out)


def _legacy_producer(path: str) -> int | None:
    """The producer pid in the header of an rt-ctrl ring at path (None when it is not one)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0))
    except OSError:
        return None
    try:
        head = os.pread(fd, 8 * (W_PRODUCER_PID + 1), 0)
    except OSError:
        return None
    finally:
        os.close(fd)
    if len(head) < 8 * (W_PRODUCER_PID + 1):
        return None
    words = np.frombuffer(head, dtype="<i8")
    return int(words[W_PRODUCER_PID]) if int(words[W_MAGIC]) == MAGIC else None


def remove_stale_rings(directory: str = SHM_DIR) -> list[str]:
    """Unlink the rings stale_rings finds; returns the names removed."""
    removed = []
    for name in stale_rings(directory):
        try:
            if directory == SHM_DIR:
                import _posixshmem

                _posixshmem.shm_unlink("/" + name)
            else:
                os.unlink(os.path.join(directory, name))
        except (ImportError, OSError):
            continue
        removed.append(name)
    return removed


class _Mapping:
    """An existing POSIX shared memory segment mapped without the resource tracker."""

    def __init__(self, name: str) -> None:
        import _posixshmem

        self.name = name.lstrip("/")
        fd = _posixshmem.shm_open("/" + self.name, os.O_RDWR, mode=0o600)
        try:
            size = os.fstat(fd).st_size
            if size == 0:
                raise ValueError(f"shared memory {self.name!r} is empty, not an rt-ctrl telemetry ring")
            self._mmap = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        self.buf = memoryview(self._mmap)

    def close(self) -> None:
        self.buf.release()
        self._mmap.close()

    def unlink(self) -> None:
        raise RuntimeError("a consumer never unlinks the ring")


def _attach_untracked(name: str) -> SharedMemory | _Mapping:
    """Map an existing segment so that this process's exit never unlinks it.

    Before Python 3.13, SharedMemory registers even an attached segment with the
    resource tracker, which unlinks it (the producer's) when this process exits.
    """
    if sys.version_info >= (3, 13):
        return SharedMemory(name=name, create=False, track=False)
    try:
        import _posixshmem  # noqa: F401
    except ImportError:  # not POSIX: no resource tracker involved
        return SharedMemory(name=name, create=False)
    return _Mapping(name)


def _word(index: int, doc: str) -> property:
    """A read-only property: header word `index` (an int)."""
    return property(lambda self: self._hv[index], doc=doc)


class ShmRing:
    """SPSC ring of telemetry rows (and a small ring of events) in shared memory.

    Producer: `ShmRing.create(n, capacity)`; per tick `r = try_reserve()`, and if
    r >= 0 write row r (e.g. `tap_row(ring.F, ring.I, r, ...)`) then `commit()`.
    `put_event(record)` for rare events (telemetry.events records), `beat()` while idle,
    `close()` at the end (marks the ring closed, unmaps and unlinks). Consumer:
    `ShmRing.attach(name)`, `read_available()`, `read_events()` (the records), `close()` (unmaps only).
    One producer thread and one consumer thread; neither ever waits on the other.
    """

    def __init__(self, shm: SharedMemory | _Mapping, owner: bool) -> None:
        self._shm = shm
        self.owner = owner
        self.name = shm.name
        buf = shm.buf
        if len(buf) < HEADER_BYTES:
            raise ValueError(f"shared memory {shm.name!r} is too small for a ring header")
        self._hv = buf[:HEADER_BYTES].cast("q")
        self.H = np.ndarray((HEADER_WORDS,), dtype=np.int64, buffer=buf)
        H = self.H
        if H[W_MAGIC] != MAGIC:
            raise ValueError(f"shared memory {shm.name!r} is not an rt-ctrl telemetry ring (bad magic)")
        if H[W_VERSION] != VERSION:
            raise ValueError(f"ring {shm.name!r} has version {int(H[W_VERSION])}, expected {VERSION}")
        self.capacity = int(H[W_CAPACITY])
        self.n_joints = int(H[W_N_JOINTS])
        self.ev_capacity = int(H[W_EV_CAPACITY])
        dt = row_dtype(self.n_joints)
        rows_off, ev_off = int(H[W_ROWS_OFFSET]), int(H[W_EV_OFFSET])
        if (
            self.capacity < 1
            or self.ev_capacity < 1
            or H[W_ROW_WORDS] * 8 != dt.itemsize
            or H[W_EV_SIZE] != EVENT_DTYPE.itemsize
            or rows_off < HEADER_BYTES
            or ev_off < rows_off + self.capacity * dt.itemsize
            or len(buf) < ev_off + self.ev_capacity * EVENT_DTYPE.itemsize
        ):
            raise ValueError(f"ring {shm.name!r} has an inconsistent header")
        self.rows = np.ndarray((self.capacity,), dtype=dt, buffer=buf, offset=rows_off)
        width = dt.itemsize // 8
        self.F = self.rows.view(np.float64).reshape(self.capacity, width)
        self.I = self.rows.view(np.int64).reshape(self.capacity, width)
        self.events = np.ndarray((self.ev_capacity,), dtype=EVENT_DTYPE, buffer=buf, offset=ev_off)
        self._released = False
        self.bad_events = 0  # consumer: slots whose record did not decode (skipped)

    # -- construction ------------------------------------------------------------

    @classmethod
    def create(
        cls, n_joints: int, capacity: int = DEFAULT_CAPACITY, name: str | None = None,
        ev_capacity: int = DEFAULT_EV_CAPACITY,
    ) -> ShmRing:
        """Create a ring (producer side; this object unlinks it on close). The default name holds this pid."""
        n = _check_n(n_joints)
        capacity, ev_capacity = int(capacity), int(ev_capacity)
        if capacity < 1 or ev_capacity < 1:
            raise ValueError("capacity and ev_capacity must be >= 1")
        dt = row_dtype(n)
        rows_off = HEADER_BYTES
        ev_off = _align(rows_off + capacity * dt.itemsize)
        size = ev_off + ev_capacity * EVENT_DTYPE.itemsize
        shm = SharedMemory(name=name or ring_name(), create=True, size=size)
        try:
            H = np.ndarray((HEADER_WORDS,), dtype=np.int64, buffer=shm.buf)
            # Touch every page now, so the loop never takes a first-touch page fault.
            np.ndarray((size,), dtype=np.uint8, buffer=shm.buf)[:] = 0
            H[W_VERSION] = VERSION
            H[W_CAPACITY] = capacity
            H[W_N_JOINTS] = n
            H[W_ROW_WORDS] = dt.itemsize // 8
            H[W_EV_CAPACITY] = ev_capacity
            H[W_EV_SIZE] = EVENT_DTYPE.itemsize
            H[W_PRODUCER_PID] = os.getpid()
            H[W_ROWS_OFFSET] = rows_off
            H[W_EV_OFFSET] = ev_off
            H[W_MAGIC] = MAGIC  # last: a reader seeing the magic sees a complete header
            del H
            ring = cls(shm, owner=True)
        except BaseException:
            with contextlib.suppress(Exception):
                shm.close()
            shm.unlink()
            raise
        return ring

    @classmethod
    def attach(cls, name: str) -> ShmRing:
        """Attach to an existing ring by name (consumer side; never unlinks it)."""
        shm = _attach_untracked(name)
        try:
            return cls(shm, owner=False)
        except BaseException:
            with contextlib.suppress(Exception):
                shm.close()
            raise

    # -- producer ----------------------------------------------------------------

    def try_reserve(self) -> int:
        """Slot for the next row, or -1 when the ring is full (the row is counted as dropped)."""
        h = self._hv
        head = h[HEAD]
        if head - h[TAIL] >= self.capacity:
            h[DROPPED] += 1
            return -1
        return head % self.capacity

    def commit(self) -> None:
        """Publish the row written into the slot try_reserve returned."""
        h = self._hv
        h[HEAD] += 1  # one aligned 8-byte store, after the row's stores (see the module doc)

    def push(self, row: np.void | np.ndarray) -> bool:
        """Copy one row_dtype row in (convenience, not for the hot path); False if dropped."""
        r = self.try_reserve()
        if r < 0:
            return False
        self.rows[r] = row
        self.commit()
        return True

    def beat(self) -> None:
        """Heartbeat while no rows flow (rows and drops count as beats too)."""
        self._hv[HEARTBEAT] += 1

    def put_event(self, ev: Event) -> bool:
        """Queue one event record (its longest text cut to fit the slot, see the module doc); False if dropped."""
        if not isinstance(ev, Event):
            raise TypeError(f"put_event takes a telemetry.events record, not {type(ev).__name__}")
        h = self._hv
        head = h[EV_HEAD]
        if head - h[EV_TAIL] >= self.ev_capacity:
            h[EV_DROPPED] += 1
            return False
        _, data = events.encode_within(ev, PAYLOAD_BYTES)
        slot = head % self.ev_capacity
        slots = self.events
        slots["size"][slot] = len(data)
        slots["topic"][slot] = ev.TOPIC.encode("ascii")
        slots["payload"][slot, :len(data)] = np.frombuffer(data, dtype=np.uint8)
        h[EV_HEAD] = head + 1  # after the slot's stores (see the module doc)
        return True

    def mark_closed(self) -> None:
        """Tell the consumer that no more rows will come."""
        self._hv[W_CLOSED] = 1

    # -- consumer ----------------------------------------------------------------

    def _pending(self, head_w: int, tail_w: int, capacity: int, most: int | None, what: str) -> tuple[int, int]:
        """(tail, count) of what there is to take, at most `most` (head loaded first, see the module doc)."""
        h = self._hv
        head = h[head_w]
        tail = h[tail_w]
        k = head - tail
        if not 0 <= k <= capacity:
            raise RuntimeError(f"ring {self.name!r} {what} is corrupt: head {head}, tail {tail}")
        if most is not None:
            k = min(k, max(int(most), 0))
        return tail, k

    def read_available(self, max_rows: int | None = None) -> np.ndarray:
        """Copy out up to max_rows committed rows, oldest first, and free their slots."""
        h = self._hv
        tail, k = self._pending(HEAD, TAIL, self.capacity, max_rows, "row queue")
        out = np.empty(k, dtype=self.rows.dtype)
        if k:
            start = tail % self.capacity
            first = min(k, self.capacity - start)
            out[:first] = self.rows[start : start + first]
            out[first:] = self.rows[: k - first]
            h[TAIL] = tail + k  # after the copy: the producer may now reuse the slots
        return out

    def read_events(self, max_events: int | None = None) -> list[Event]:
        """Take up to max_events queued event records, oldest first; a slot that does not decode is skipped and
        counted (bad_events)."""
        tail, k = self._pending(EV_HEAD, EV_TAIL, self.ev_capacity, max_events, "event queue")
        slots = self.events[(tail + np.arange(k)) % self.ev_capacity]  # fancy indexing copies
        self._hv[EV_TAIL] = tail + k
        out: list[Event] = []
        for size, topic, payload in zip(slots["size"].tolist(), slots["topic"].tolist(), slots["payload"],
                                        strict=True):
            try:
                if size > PAYLOAD_BYTES:
                    raise ValueError(f"slot size {size}")
                out.append(events.decode(topic.decode("ascii"), payload[:size].tobytes()))
            except (ValueError, UnicodeDecodeError):
                self.bad_events += 1
        return out

    def set_consumer(self, pid: int) -> None:
        """Record the consumer's pid in the header (informational)."""
        self._hv[W_CONSUMER_PID] = int(pid)

    # -- state -------------------------------------------------------------------

    head = _word(HEAD, "Rows committed so far.")
    tail = _word(TAIL, "Rows consumed so far.")
    dropped = _word(DROPPED, "Rows dropped because the ring was full.")
    events_dropped = _word(EV_DROPPED, "Events dropped because the event ring was full.")
    producer_pid = _word(W_PRODUCER_PID, "Pid of the process that created the ring.")
    consumer_pid = _word(W_CONSUMER_PID, "Pid the consumer recorded with set_consumer (0 if none).")

    @property
    def available(self) -> int:
        """Rows committed and not yet consumed."""
        return self._hv[HEAD] - self._hv[TAIL]

    @property
    def progress(self) -> int:
        """A counter that grows whenever the producer does anything (rows, drops, events, beats)."""
        h = self._hv
        return h[HEAD] + h[DROPPED] + h[HEARTBEAT] + h[EV_HEAD] + h[EV_DROPPED]

    @property
    def closed(self) -> bool:
        """True once the producer has marked the ring closed."""
        return bool(self._hv[W_CLOSED])

    # -- teardown ------------------------------------------------------------------

    def close(self) -> None:
        """Producer: mark closed, unmap, unlink. Consumer: unmap. Idempotent.

        Unmapping is skipped (left to process exit) while outside code still holds
        views such as F or I.
        """
        if self._released:
            return
        self._released = True
        if self.owner:
            self.mark_closed()
        self._hv.release()
        for attr in ("H", "rows", "F", "I", "events"):
            setattr(self, attr, None)
        with contextlib.suppress(BufferError):
            self._shm.close()
        if self.owner:
            with contextlib.suppress(FileNotFoundError):
                self._shm.unlink()

    def __enter__(self) -> ShmRing:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        side = "producer" if self.owner else "consumer"
        return f"ShmRing({self.name!r}, n_joints={self.n_joints}, capacity={self.capacity}, {side})"
