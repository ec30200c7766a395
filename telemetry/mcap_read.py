"""Read an rt-ctrl MCAP log back, recovering what it can from a truncated or damaged file.

The reader parses the MCAP records itself, in file order (docs/telemetry-format.md, "Reading a
truncated or damaged file"):

- a chunk whose CRC fails, whose decompression fails, whose declared uncompressed size is
  above MAX_CHUNK_BYTES or above what its compressed size could hold (MAX_RATIO), or that
  would take the file past its decompression budget (decompression_budget) is skipped and
  counted (a `Damage` with its offsets, time range and the rows it held), and reading goes on
  at the next record;
- a record whose opcode or length is damaged is skipped by scanning forward for the next record
  that proves itself: a chunk whose lengths fit and whose CRC verifies, a metadata record whose
  fields fill it exactly, or the DataEnd record;
- decompression never produces more than the chunk's declared uncompressed size (itself capped),
  and a whole file never more than its budget: once spent, no further chunk is decompressed;
- the data-section CRC (DataEnd), every chunk CRC and the summary CRC (Footer) are checked.

Events come back as typed records (telemetry.events), in file order: from the ``/event/<topic>``
topics when the log has any, else (a log written before typed events) from the text of
``/events`` through `events.from_text`, the one fallback. A typed message that does not decode is
counted (`RunLog.undecodable`), never raised, and its record is read from its ``/events`` copy (the
message right after it with its log_time and sequence, as McapSink writes them; `RunLog.from_copy`);
one without that copy is data damage (a Damage of kind "event record": the record is lost).

Only regular files are read: a directory, FIFO, device or socket is refused before any read.
"""

from __future__ import annotations

import os
import re
import stat
import struct
import sys
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from telemetry import events, schema
from telemetry.events import Event
from telemetry.mcap_sink import (
    CLOCK_METADATA,
    EVENTS_CHANNEL_ID,
    EVENTS_TOPIC,
    TELEMETRY_CHANNEL_ID,
    TELEMETRY_TOPIC,
)

MAGIC = b"\x89MCAP0\r\n"
# The most a chunk may declare uncompressed (bytes). A chunk above it is refused without being
# decompressed; below it, decompression stops at the declared size. McapSink writes 64 KiB chunks.
MAX_CHUNK_BYTES = 64 * 1024 * 1024
# The most a compressed chunk may declare uncompressed per byte of its compressed data, plus RATIO_SLACK bytes.
# A chunk above it is refused without being decompressed. Real rt-ctrl chunks compress 2.7x (paper-case1) to
# 16.4x (an arm at rest, every value 0); zstd's RLE blocks reach 32768x (64 MiB from a 2 KB frame). The slack
# lets any chunk up to 64 KiB (McapSink's chunk size) through whatever its ratio.
MAX_RATIO = 256
RATIO_SLACK = 64 * 1024
# The decompression budget of a file: output bytes, BUDGET_RATIO x its size, at least BUDGET_FLOOR. Whole rt-ctrl
# logs hold 2.2x (paper-case1) to 7.9x (an arm at rest) their size uncompressed; the floor lets a small file hold
# a few chunks at the cap.
BUDGET_RATIO = 64
BUDGET_FLOOR = 4 * MAX_CHUNK_BYTES
# The most any other record is read into memory (metadata, schema, channel, summary records).
MAX_RECORD_BYTES = 64 * 1024 * 1024
# Why rows or records were lost, as Damage.kind says it.
DAMAGE_KINDS = {
    "chunk CRC": "the chunk's records do not match its CRC-32",
    "decompression": "the chunk's compressed data does not decompress to its declared size",
    "size cap": f"the chunk declares more than {MAX_CHUNK_BYTES // 2**20} MiB uncompressed (not decompressed)",
    "size ratio": f"the chunk declares more than {MAX_RATIO} x its compressed size + {RATIO_SLACK // 1024} KiB "
                  "uncompressed, more than telemetry compresses (not decompressed)",
    "decompression budget": f"the decompression budget of this file spent ({BUDGET_RATIO} x its size, at least "
                            f"{BUDGET_FLOOR // 2**20} MiB, of output): the chunk is not decompressed",
    "compression": "the chunk names a compression this reader does not know",
    "chunk size": "an uncompressed chunk whose data is not its declared size, or compressed data larger "
                  "than any compressor makes",
    "chunk records": "the chunk's CRC holds but its records do not parse",
    "damaged record": "a record whose opcode, length or fields are damaged: skipped up to the next valid record",
    "data section CRC": "the DataEnd record's CRC-32 of the data section does not match",
    "summary CRC": "the footer's CRC-32 of the summary section does not match",
    "summary": "the summary section's records do not parse",
    "footer": "the footer or the closing magic is damaged",
    "event record": "an /event/<topic> message that does not decode and has no /events copy (the message after it "
                    "with its log_time and sequence), or an /events message that does not decode in a log without "
                    "/event/* topics: its record is lost",
}
_NAMES = {1: "header", 2: "footer", 3: "schema", 4: "channel", 5: "message", 6: "chunk", 7: "message index",
          8: "chunk index", 9: "attachment", 10: "attachment index", 11: "statistics", 12: "metadata",
          13: "metadata index", 14: "summary offset", 15: "data end"}
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_MSG_INDEX = 1, 2, 3, 4, 5, 6, 7
_OP_CHUNK_INDEX, _OP_ATTACHMENT, _OP_STATISTICS, _OP_METADATA, _OP_DATA_END = 8, 9, 11, 12, 15
_DATA_END = b"\x0f\x04\x00\x00\x00\x00\x00\x00\x00"
_FOOTER_LEN = 9 + 20
# Where a record may start after damage: a chunk (length < 2^40, uncompressed size < 2^32, a known
# compression), a metadata record (name < 64 KiB) or DataEnd. Each candidate is then validated.
# Three patterns, each with a literal first byte, search faster than one alternation.
_ANCHORS = (
    re.compile(rb"\x06[\x00-\xff]{5}\x00\x00\x00[\x00-\xff]{16}[\x00-\xff]{4}\x00\x00\x00\x00[\x00-\xff]{4}"
               rb"(?:\x04\x00\x00\x00zstd|\x03\x00\x00\x00lz4|\x00\x00\x00\x00)", re.DOTALL),
    re.compile(rb"\x0c[\x00-\xff]{5}\x00\x00\x00[\x00-\xff]{2}\x00\x00", re.DOTALL),
    re.compile(re.escape(_DATA_END)),
)
_WINDOW = 1 << 20


def decompression_budget(file_size: int) -> int:
    """The most bytes the reader decompresses from a file of file_size bytes, all chunks together."""
    return max(BUDGET_FLOOR, BUDGET_RATIO * file_size)


class LogError(Exception):
    """A file that is not a readable rt-ctrl MCAP log (message is one line)."""


@dataclass
class Damage:
    """One place where the file is not as written: what was lost there and why (kind: DAMAGE_KINDS)."""

    kind: str
    offset: int  # byte offset of the damaged record (0 for the data-section CRC)
    end: int  # where reading went on (the end of the section a CRC covers)
    detail: str  # one line
    section: str = "data"  # "data" (the run's records) or "summary" (indexes and copies only)
    chunks_lost: int = 0
    rows_lost: int | None = None  # telemetry rows in what was lost (None: not known)
    events_lost: int | None = None
    t_start: float | None = None  # time range of what was lost, s (None: not known)
    t_end: float | None = None
    note: str = ""  # what it means, where that needs saying
    _at: dict[int, int] = field(default_factory=dict, repr=False)  # messages per channel read before it
    _index: dict[int, int] = field(default_factory=dict, repr=False)  # message-index counts of a lost chunk

    def as_dict(self) -> dict[str, Any]:
        """JSON-safe view."""
        return {"kind": self.kind, "section": self.section, "offset": self.offset, "end": self.end,
                "chunks_lost": self.chunks_lost, "rows_lost": self.rows_lost, "events_lost": self.events_lost,
                "t_start": self.t_start, "t_end": self.t_end, "detail": self.detail, "note": self.note}


@dataclass
class RunLog:
    """Everything read from one log."""

    path: str
    rows: np.ndarray
    events: list[Event]  # typed records in file order (not the log's own LogStart)
    config_toml: str
    metadata: dict[str, dict[str, str]]
    truncated: bool  # the file ends early (no valid footer and closing magic)
    n_joints: int
    message_count: int
    truncation_detail: str = ""  # where and how it ends early
    bytes_read: int = 0  # end of the last whole, valid record of the data section
    file_size: int = 0
    library: str = ""
    extra_topics: dict[str, int] = field(default_factory=dict)
    damage: list[Damage] = field(default_factory=list)
    integrity: dict[str, Any] = field(default_factory=dict)
    rows_expected: int | None = None  # /telemetry messages the summary's statistics count (None: no summary)
    bytes_lost: int = 0  # bytes of records skipped in the data section
    undecodable: dict[str, int] = field(default_factory=dict)  # event messages that do not decode, by topic
    from_copy: dict[str, int] = field(default_factory=dict)  # of those, typed ones read from their /events copy

    @property
    def info(self) -> dict[str, str]:
        """The `rtctrl` metadata record."""
        return self.metadata.get("rtctrl", {})

    @property
    def wall_start_ns(self) -> int | None:
        """Wall-clock time of t = 0 (ns since the Unix epoch): the `clock` metadata, else a Clock record; None in
        older logs."""
        raw = self.metadata.get(CLOCK_METADATA, {}).get("wall_start_ns")
        try:
            if raw is not None:
                return int(raw)
        except ValueError:
            pass
        return next((e.wall_start_ns for e in self.events if isinstance(e, events.Clock)), None)

    @property
    def damaged(self) -> bool:
        """True when the data section is not as written (a lost chunk or record, or its CRC fails)."""
        return any(d.section == "data" for d in self.damage)

    @property
    def chunks_lost(self) -> int:
        """Chunks skipped as damaged."""
        return sum(d.chunks_lost for d in self.damage)

    @property
    def rows_lost(self) -> int | None:
        """Telemetry rows lost to damage (and, with the summary's statistics, to a cut): None if not known."""
        if self.rows_expected is not None:
            return max(0, self.rows_expected - len(self.rows))
        known = [d.rows_lost for d in self.damage if d.chunks_lost]
        return None if any(k is None for k in known) else sum(k for k in known if k is not None)

    @property
    def damage_detail(self) -> str:
        """One line: what was lost and why, and the event messages that do not decode; empty when neither."""
        text = describe_damage(self.damage)
        if self.undecodable:
            n = sum(self.undecodable.values())
            bad = (f"{n} event message{'s' if n != 1 else ''} do{'es' if n == 1 else ''} not decode ("
                   + ", ".join(f"{k} {v}" for k, v in self.undecodable.items()) + ")")
            k = sum(self.from_copy.values())
            if k:
                bad += f": {k} read from {'their' if k != 1 else 'its'} /events cop{'ies' if k != 1 else 'y'}"
            lost = sum(1 for d in self.damage if d.kind == "event record")
            if lost:
                bad += f"{', ' if k else ': '}{lost} lost (no /events copy)"
            text = f"{text}; {bad}" if text else bad
        return text


def describe_damage(damage: list[Damage]) -> str:
    """'2 chunks lost (chunk CRC 1, decompression 1; 480 rows); data section CRC mismatch (...)'."""
    parts = []
    lost = [d for d in damage if d.chunks_lost]
    if lost:
        by: dict[str, int] = {}
        for d in lost:
            by[d.kind] = by.get(d.kind, 0) + d.chunks_lost
        n = sum(by.values())
        rows = [d.rows_lost for d in lost]
        rows_txt = f"{sum(r for r in rows if r is not None)} rows" if None not in rows else "rows lost unknown"
        kinds = next(iter(by)) if len(by) == 1 else ", ".join(f"{k} {v}" for k, v in by.items())
        parts.append(f"{n} chunk{'s' if n != 1 else ''} lost ({kinds}; {rows_txt})")
    spent = [d for d in lost if d.kind == "decompression budget"]
    if spent:
        k = sum(d.chunks_lost for d in spent)
        parts.append(f"decompression budget of this file spent at offset {spent[0].offset} ({k} chunk"
                     f"{'s' if k != 1 else ''} from there not decompressed)")
    other = [d for d in damage if not d.chunks_lost and d.section == "data"
             and d.kind not in ("data section CRC", "event record")]  # an event record: RunLog.damage_detail
    if other:
        parts.append(f"{len(other)} damaged record{'s' if len(other) != 1 else ''} skipped")
    parts += [d.detail for d in damage if d.kind == "data section CRC"]
    parts += [d.detail for d in damage if d.section == "summary"]
    return "; ".join(parts)


class _RecordError(Exception):
    """A record that does not parse. trust: its length field is consistent, so reading goes on after it."""

    def __init__(self, kind: str, detail: str, trust: bool = False, t: tuple[int, int] | None = None) -> None:
        super().__init__(detail)
        self.kind, self.detail, self.trust, self.t = kind, detail, trust, t


def _bad(detail: str) -> _RecordError:
    """A damaged record whose length cannot be trusted (reading resynchronises after it)."""
    return _RecordError("damaged record", detail)


@dataclass
class _Schema:
    id: int
    name: str
    encoding: str


@dataclass
class _Channel:
    id: int
    schema_id: int
    topic: str
    message_encoding: str


def _u32(b: bytes, p: int) -> int:
    return struct.unpack_from("<I", b, p)[0]


def _str(b: bytes, p: int, end: int) -> tuple[str, int]:
    if p + 4 > end:
        raise _bad("string length past the record")
    n = _u32(b, p)
    p += 4
    if p + n > end:
        raise _bad("string past the record")
    try:
        return bytes(b[p:p + n]).decode("utf-8"), p + n
    except UnicodeDecodeError:
        raise _bad("string is not UTF-8") from None


def _map(b: bytes, p: int, end: int) -> tuple[dict[str, str], int]:
    if p + 4 > end:
        raise _bad("map length past the record")
    m = _u32(b, p)
    p += 4
    stop = p + m
    if stop > end:
        raise _bad("map past the record")
    out = {}
    while p < stop:
        k, p = _str(b, p, stop)
        v, p = _str(b, p, stop)
        out[k] = v
    return out, stop


def _metadata(b: bytes) -> tuple[str, dict[str, str]]:
    """A metadata record's body, which its fields must fill exactly."""
    name, p = _str(b, 0, len(b))
    data, p = _map(b, p, len(b))
    if p != len(b):
        raise _bad("metadata fields do not fill the record")
    return name, data


def _schema(b: bytes) -> _Schema:
    if len(b) < 2:
        raise _bad("schema record too short")
    sid = struct.unpack_from("<H", b, 0)[0]
    name, p = _str(b, 2, len(b))
    enc, p = _str(b, p, len(b))
    if p + 4 > len(b) or p + 4 + _u32(b, p) > len(b):
        raise _bad("schema data past the record")
    return _Schema(sid, name, enc)


def _channel(b: bytes) -> _Channel:
    if len(b) < 4:
        raise _bad("channel record too short")
    cid, sid = struct.unpack_from("<HH", b, 0)
    topic, p = _str(b, 4, len(b))
    enc, p = _str(b, p, len(b))
    _map(b, p, len(b))
    return _Channel(cid, sid, topic, enc)


def _table(op: int, b: bytes, schemas: dict[int, _Schema], channels: dict[int, _Channel]) -> None:
    """A schema or channel record into its table (by id)."""
    if op == _OP_SCHEMA:
        s = _schema(b)
        schemas[s.id] = s
    else:
        c = _channel(b)
        channels[c.id] = c


def _inflate(compression: str, data: bytes, size: int) -> memoryview:
    """Decompress at most `size` bytes (size <= MAX_CHUNK_BYTES) into one buffer of size + 1 bytes;
    _RecordError unless exactly `size` come out."""
    buf = bytearray(size + 1)
    view = memoryview(buf)
    n = 0
    try:
        if compression == "zstd":
            import zstandard

            dctx = zstandard.ZstdDecompressor(max_window_size=MAX_CHUNK_BYTES)
            reader = dctx.stream_reader(data, read_across_frames=True)
            while n <= size:
                k = reader.readinto(view[n:])
                if not k:
                    break
                n += k
        elif compression == "lz4":
            import lz4.frame

            dec = lz4.frame.LZ4FrameDecompressor()
            src: bytes = data
            while n <= size and not dec.eof:
                piece = dec.decompress(src, max_length=min(size + 1 - n, 1 << 20))  # pieces: no second buffer
                src = b""
                if not piece:
                    break
                view[n:n + len(piece)] = piece
                n += len(piece)
        else:
            raise _RecordError("compression", f"unknown compression {compression!r}", trust=True)
    except _RecordError:
        raise
    except Exception as exc:  # the decompressors' own errors on damaged data
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise _RecordError("decompression", f"{compression} decompression failed ({text})", trust=True) from None
    if n > size:
        raise _RecordError("decompression", f"{compression} data decompresses past the declared {size} bytes "
                           "(stopped there)", trust=True)
    if n != size:
        raise _RecordError("decompression", f"{compression} data decompresses to {n} bytes, {size} declared",
                           trust=True)
    return view[:size]


def _inner(raw: bytes | memoryview) -> tuple[list[_Schema], list[_Channel], list[tuple[int, bytes, tuple]]]:
    """A chunk's records: schemas, channels and (channel id, data, (sequence, log_time) or () for /telemetry's
    channel) of its messages."""
    schemas, channels, msgs = [], [], []
    p, n = 0, len(raw)
    unpack = struct.unpack_from
    while p < n:
        if n - p < 9:
            raise _RecordError("chunk records", "a record header cut short inside the chunk", trust=True)
        op, length = unpack("<BQ", raw, p)
        s = p + 9
        e = s + length
        if e > n:
            raise _RecordError("chunk records", f"a {_NAMES.get(op, 'record')} past the end of the chunk", trust=True)
        if op == _OP_MESSAGE:
            if length < 22:
                raise _RecordError("chunk records", "a message record too short", trust=True)
            cid = unpack("<H", raw, s)[0]
            key = unpack("<IQ", raw, s + 2) if cid != TELEMETRY_CHANNEL_ID else ()  # sequence, log_time
            msgs.append((cid, bytes(raw[s + 22:e]), key))
        elif op in (_OP_SCHEMA, _OP_CHANNEL):
            try:
                body = bytes(raw[s:e])
                rec = _schema(body) if op == _OP_SCHEMA else _channel(body)
            except (_RecordError, struct.error) as exc:
                raise _RecordError("chunk records", f"a {_NAMES[op]} record does not parse ({exc})",
                                   trust=True) from None
            (schemas if op == _OP_SCHEMA else channels).append(rec)
        else:
            what = _NAMES.get(op, f"0x{op:02x}")
            raise _RecordError("chunk records", f"a {what} record inside the chunk", trust=True)
        p = e
    return schemas, channels, msgs


class _Reader:
    """One pass over a file descriptor of a regular file (pread; nothing beyond `size` is read)."""

    def __init__(self, path: str, fd: int, size: int) -> None:
        self.path, self.fd, self.size = path, fd, size
        self.schemas: dict[int, _Schema] = {}
        self.channels: dict[int, _Channel] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.msgs: dict[int, list[bytes]] = {}
        # channels other than /telemetry's: each message's file-order index, log_time (ns), sequence and the offsets
        # of the record that holds it (a chunk or the message)
        self.order: dict[int, list[tuple[int, int, int, tuple[int, int]]]] = {}
        self.count = 0
        self.library = ""
        self.header = False
        self.damage: list[Damage] = []
        self.truncation = ""
        self.last_good = len(MAGIC)
        self.bytes_lost = 0
        self.chunks_ok = 0
        self.chunks_unverified = 0
        self.data_end: int | None = None
        self.data_end_hint: int | None = None
        self.footer: tuple[int, int, int, int] | None = None  # footer offset, summary start, offset start, crc
        self.lost: Damage | None = None  # the chunk just lost (its message indexes follow)
        self.cache: dict[int, tuple] = {}
        self.sum_schemas: dict[int, _Schema] = {}
        self.sum_channels: dict[int, _Channel] = {}
        self.sum_chunks: list[tuple[int, int, int, int]] = []  # offset, length, t_start, t_end (ns)
        self.sum_counts: dict[int, int] | None = None
        self.summary_ok = False
        self.integrity: dict[str, Any] = {}
        self.budget = decompression_budget(size)  # output bytes left to decompress, all chunks together
        self.inflated = 0  # output bytes decompressed so far (declared sizes of the chunks decompressed)
        self.spent_at: int | None = None  # the chunk that found the budget spent

    def read(self, pos: int, n: int) -> bytes:
        """Up to n bytes at pos, never past the size the file had when it was opened."""
        if pos >= self.size or n <= 0:
            return b""
        return os.pread(self.fd, min(n, self.size - pos), pos)

    # -- the tail: footer and closing magic --------------------------------------------

    def tail(self) -> None:
        """The footer (if whole) and where DataEnd must be; a damaged closing magic is noted."""
        if self.size < len(MAGIC) + _FOOTER_LEN + len(MAGIC):
            return
        pos = self.size - 8 - _FOOTER_LEN
        op, length, ss, sos, crc = struct.unpack("<BQQQI", self.read(pos, _FOOTER_LEN))
        if op != _OP_FOOTER or length != 20 or ss > pos or sos > pos or (sos and sos < ss):
            return
        if self.read(self.size - 8, 8) != MAGIC:  # the footer is whole: the closing magic was damaged
            self.damage.append(Damage("footer", self.size - 8, self.size, "the closing magic is damaged",
                                      section="summary"))
        self.footer = (pos, ss, sos, crc)
        de = (ss if ss else pos) - len(_DATA_END) - 4
        if de >= len(MAGIC) and self.read(de, 9) == _DATA_END:
            self.data_end_hint = de

    # -- the data section ------------------------------------------------------------------

    def data(self) -> None:
        """Read the data section in order, skipping damage, up to DataEnd (or the end of the file)."""
        pos = len(MAGIC)
        size = self.size
        while True:
            if pos >= size:
                self.truncation = f"the file ends at offset {pos}, after a whole record, with no DataEnd record"
                return
            hdr = self.read(pos, 9)
            if len(hdr) < 9:
                self.truncation = f"the file ends inside a record header at offset {pos}"
                return
            op, length = struct.unpack("<BQ", hdr)
            end = pos + 9 + length
            name = _NAMES.get(op, f"opcode 0x{op:02x}")
            if op not in _NAMES or (op == _OP_FOOTER and end + len(MAGIC) != size):
                if op == 0 and self.zeros(pos):
                    self.truncation = (f"the file ends in {size - pos} zero bytes from offset {pos} "
                                       "(space allocated, never written)")
                    return
                nxt = self.skip(pos, f"unknown opcode 0x{op:02x}" if op not in _NAMES else "a footer out of place")
                if nxt is None:
                    return
                pos = nxt
                continue
            if end > size:
                nxt = self.resync(pos + 1)
                if nxt is None:
                    self.truncation = (f"the file ends inside a {name} record at offset {pos} ({length} bytes "
                                       f"declared, {size - pos - 9} present)")
                    return
                self.lose(pos, nxt, "damaged record",
                          f"a {name} record at offset {pos} declares {length} bytes, past the end of the file")
                pos = nxt
                continue
            if op == _OP_FOOTER:
                self.last_good = pos
                return
            if op == _OP_DATA_END:
                if length != 4:
                    nxt = self.skip(pos, f"a data end record of {length} bytes")
                    if nxt is None:
                        return
                    pos = nxt
                    continue
                self.data_end = pos
                self.last_good = end
                return
            try:
                self.record(op, pos, length)
            except (_RecordError, struct.error) as exc:
                bad = exc if isinstance(exc, _RecordError) else _bad(f"fields past its end ({exc})")
                if bad.trust:
                    self.lose_chunk(pos, end, bad)
                    pos = end
                    continue
                nxt = self.skip(pos, f"a {name} record ({bad.detail})")
                if nxt is None:
                    return
                pos = nxt
                continue
            if op != _OP_MSG_INDEX:
                self.lost = None
            self.last_good = end
            pos = end

    def zeros(self, pos: int) -> bool:
        """True if every byte from pos to the end is zero."""
        while pos < self.size:
            block = self.read(pos, _WINDOW)
            if block.strip(b"\x00"):
                return False
            pos += len(block)
        return True

    def skip(self, pos: int, what: str) -> int | None:
        """Skip a damaged record at pos up to the next valid one; None (and the data section's rest lost)."""
        nxt = self.resync(pos + 1)
        stop = self.footer[1] if self.footer is not None and self.footer[1] > pos else self.size
        self.lose(pos, stop if nxt is None else nxt, "damaged record", f"{what} at offset {pos}", nxt is not None)
        return nxt

    def lose(self, pos: int, nxt: int, kind: str, what: str, found: bool = True) -> None:
        """Record the bytes [pos, nxt) as lost, with the chunks the summary places there."""
        self.lost = None
        self.bytes_lost += nxt - pos
        chunks = [c for c in self.sum_chunks if pos <= c[0] < nxt] if self.summary_ok else []
        span = (min(c[2] for c in chunks), max(c[3] for c in chunks)) if chunks else None
        where = f"offset {nxt}" if found else "none: the rest of the data section is lost"
        d = Damage(kind, pos, nxt, f"{what}: {nxt - pos} bytes skipped (next valid record: {where})",
                   chunks_lost=len(chunks), _at=self.at())
        if span:
            d.t_start, d.t_end = span[0] / 1e9, span[1] / 1e9
        self.damage.append(d)

    def lose_chunk(self, pos: int, end: int, bad: _RecordError) -> None:
        """Record the chunk [pos, end) as lost; its message indexes, which follow, will count its messages.

        Chunks skipped one after another for the spent budget (only message indexes between) are one Damage."""
        self.bytes_lost += end - pos
        prev = self.lost
        if bad.kind == "decompression budget" and prev is not None and prev.kind == bad.kind:
            prev.chunks_lost += 1
            prev.end = end
            prev.detail = f"{prev.chunks_lost} chunks from offset {prev.offset} to {end}: {bad.detail}"
            idx = [c for c in self.sum_chunks if c[0] == pos] if self.summary_ok else []
            t = (idx[0][2], idx[0][3]) if idx else bad.t
            if t and t[0] <= t[1]:
                prev.t_start = t[0] / 1e9 if prev.t_start is None else min(prev.t_start, t[0] / 1e9)
                prev.t_end = t[1] / 1e9 if prev.t_end is None else max(prev.t_end, t[1] / 1e9)
            return
        d = Damage(bad.kind, pos, end, f"chunk at offset {pos}: {bad.detail}", chunks_lost=1, _at=self.at())
        idx = [c for c in self.sum_chunks if c[0] == pos] if self.summary_ok else []
        t = (idx[0][2], idx[0][3]) if idx else bad.t
        if t and t[0] <= t[1]:
            d.t_start, d.t_end = t[0] / 1e9, t[1] / 1e9
        self.damage.append(d)
        self.lost = d

    def at(self) -> dict[int, int]:
        """Messages read so far per channel id."""
        return {cid: len(v) for cid, v in self.msgs.items()}

    def record(self, op: int, pos: int, length: int) -> None:
        """Parse one data-section record at pos whose length fits in the file."""
        if op == _OP_CHUNK:
            got = self.cache.pop(pos, None) or self.chunk(pos, length)
            schemas, channels, msgs, crc = got
            for s in schemas:
                self.schemas[s.id] = s
            for c in channels:
                self.channels[c.id] = c
            store, order, at, where = self.msgs, self.order, self.count, (pos, pos + 9 + length)
            for k, (cid, data, key) in enumerate(msgs):
                lst = store.get(cid)
                if lst is None:
                    lst = store[cid] = []
                lst.append(data)
                if key:
                    order.setdefault(cid, []).append((at + k, key[1], key[0], where))
            self.count += len(msgs)
            if crc:
                self.chunks_ok += 1
            else:
                self.chunks_unverified += 1
            return
        if op == _OP_MSG_INDEX:
            b = self.read(pos + 9, 6)
            if len(b) < 6:
                raise _bad("message index cut short")
            cid, nbytes = struct.unpack("<HI", b)
            if 6 + nbytes != length or nbytes % 16:
                raise _bad("message index fields do not fill the record")
            if self.lost is not None:
                self.lost._index[cid] = self.lost._index.get(cid, 0) + nbytes // 16
            return
        if op == _OP_ATTACHMENT:
            return  # allowed in the data section, not needed: skipped by its length
        if op not in (_OP_HEADER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_METADATA):
            raise _bad("a summary record inside the data section")
        if op == _OP_MESSAGE and (self.chunks_ok or self.chunks_unverified or self.damage):
            raise _bad("a message outside the chunks of a chunked file")
        if length > MAX_RECORD_BYTES:
            raise _bad(f"{length} bytes, above the {MAX_RECORD_BYTES // 2**20} MiB record cap")
        b = self.read(pos + 9, length)
        if op == _OP_HEADER:
            _, p = _str(b, 0, len(b))
            self.library, p = _str(b, p, len(b))
            if p != len(b):
                raise _bad("header fields do not fill the record")
            self.header = True
        elif op == _OP_METADATA:
            name, data = _metadata(b)
            self.metadata[name] = data
        elif op in (_OP_SCHEMA, _OP_CHANNEL):
            _table(op, b, self.schemas, self.channels)
        else:  # a message outside chunks
            if length < 22:
                raise _bad("message record too short")
            cid, seq, log_time = struct.unpack_from("<HIQ", b, 0)
            self.msgs.setdefault(cid, []).append(b[22:])
            if cid != TELEMETRY_CHANNEL_ID:
                self.order.setdefault(cid, []).append((self.count, log_time, seq, (pos, pos + 9 + length)))
            self.count += 1

    def chunk(self, pos: int, length: int) -> tuple:
        """A chunk's records (schemas, channels, messages, crc); _RecordError(trust=True) once its lengths add up."""
        if length < 40:
            raise _bad(f"a chunk of {length} bytes is too short")
        h = self.read(pos + 9, min(length, 28 + 4 + 16 + 8))
        t0, t1, usize, crc = struct.unpack_from("<QQQI", h, 0)
        clen = _u32(h, 28)
        if clen > 16 or 32 + clen + 8 > len(h):
            raise _bad("chunk compression name too long")
        comp_raw = h[32:32 + clen]
        rlen = struct.unpack_from("<Q", h, 32 + clen)[0]
        if 28 + 4 + clen + 8 + rlen != length:
            raise _bad("chunk fields do not fill its length")
        try:
            comp = comp_raw.decode("ascii")
        except UnicodeDecodeError:
            raise _RecordError("compression", f"compression name {comp_raw!r}", trust=True, t=(t0, t1)) from None
        if comp not in ("", "zstd", "lz4"):
            raise _RecordError("compression", f"unknown compression {comp!r}", trust=True, t=(t0, t1))
        t = (t0, t1)
        if usize > MAX_CHUNK_BYTES:
            raise _RecordError("size cap", f"declares {usize} bytes uncompressed, above the "
                               f"{MAX_CHUNK_BYTES // 2**20} MiB cap (not decompressed)", trust=True, t=t)
        if comp == "" and rlen != usize:
            raise _RecordError("chunk size", f"{rlen} bytes of uncompressed data, {usize} declared", trust=True, t=t)
        if comp and rlen > usize + usize // 8 + 1024:
            raise _RecordError("chunk size", f"{rlen} compressed bytes for {usize} uncompressed", trust=True, t=t)
        if comp and usize > MAX_RATIO * rlen + RATIO_SLACK:
            raise _RecordError("size ratio", f"declares {usize} bytes uncompressed from {rlen} compressed, above "
                               f"{MAX_RATIO} x + {RATIO_SLACK // 1024} KiB ({MAX_RATIO * rlen + RATIO_SLACK} bytes; "
                               "not decompressed)", trust=True, t=t)
        if comp and (self.spent_at is not None or self.inflated + usize > self.budget):
            if self.spent_at is None:
                self.spent_at = pos
            raise _RecordError("decompression budget", f"not decompressed: the decompression budget of this file "
                               f"spent ({self.budget} bytes: {BUDGET_RATIO} x its size, at least "
                               f"{BUDGET_FLOOR // 2**20} MiB; {self.inflated} decompressed before offset "
                               f"{self.spent_at})", trust=True, t=t)
        data = self.read(pos + 9 + 32 + clen + 8, rlen)
        if len(data) != rlen:
            raise _bad("chunk data cut short")
        if comp:
            self.inflated += usize  # charged whatever comes out: the buffer is the declared size
        try:
            raw = _inflate(comp, data, usize) if comp else data
        except _RecordError as exc:
            exc.t = (t0, t1)
            raise
        if crc:
            got = zlib.crc32(raw)
            if got != crc:
                raise _RecordError("chunk CRC", f"CRC mismatch (stored 0x{crc:08x}, computed 0x{got:08x})", trust=True,
                           t=(t0, t1))
        try:
            schemas, channels, msgs = _inner(raw)
        except _RecordError as exc:
            exc.t = (t0, t1)
            raise
        return schemas, channels, msgs, crc

    # -- resynchronisation -----------------------------------------------------------------

    def resync(self, start: int) -> int | None:
        """Offset of the first record at or after start that proves itself valid, or None."""
        p = start
        while p < self.size:
            buf = self.read(p, _WINDOW + 64)  # windows overlap by more than a candidate's pattern
            if not buf:
                return None
            limit = len(buf) if p + len(buf) >= self.size else _WINDOW
            nxt = [pat.search(buf, 0) for pat in _ANCHORS]
            while True:
                live = [(m.start(), i) for i, m in enumerate(nxt) if m is not None and m.start() < limit]
                if not live:
                    break
                at, i = min(live)
                if self.valid_anchor(p + at):
                    return p + at
                nxt[i] = _ANCHORS[i].search(buf, at + 1)
            p += _WINDOW
        return None

    def valid_anchor(self, off: int) -> bool:
        """Whether a record at off proves itself (a chunk is kept in the cache for the reading that follows)."""
        hdr = self.read(off, 9)
        op, length = struct.unpack("<BQ", hdr)
        if off + 9 + length > self.size:
            return False
        if op == _OP_DATA_END:
            if self.data_end_hint is not None:
                return off == self.data_end_hint
            nxt = self.read(off + 13, 9)
            if len(nxt) < 9:
                return False
            nop, nlen = struct.unpack("<BQ", nxt)
            return nop in (2, 3, 4, 8, 10, 11, 13, 14) and off + 13 + 9 + nlen <= self.size
        if op == _OP_METADATA:
            if length > MAX_RECORD_BYTES:
                return False
            try:
                _metadata(self.read(off + 9, length))
            except (_RecordError, struct.error):
                return False
            return True
        try:
            got = self.chunk(off, length)
        except _RecordError as exc:  # once the budget is spent, a chunk whose lengths add up is taken as one
            return exc.kind == "decompression budget"
        except struct.error:
            return False
        if not got[3]:
            return False  # a chunk without a CRC proves nothing
        self.cache = {off: got}
        return True

    # -- integrity and the summary ---------------------------------------------------------

    def crc_range(self, start: int, stop: int, tail: bytes = b"") -> int:
        """CRC-32 of the bytes [start, stop), then of tail."""
        crc, p = 0, start
        while p < stop:
            block = self.read(p, min(_WINDOW * 4, stop - p))
            if not block:
                break
            crc = zlib.crc32(block, crc)
            p += len(block)
        return zlib.crc32(tail, crc)

    def summary(self) -> None:
        """Check the summary CRC and read the summary's schemas, channels, statistics and chunk indexes."""
        if self.footer is None:
            self.integrity["summary_crc"] = "not checked (no footer: the file is truncated)"
            return
        fpos, ss, sos, crc = self.footer
        if not ss:
            self.integrity["summary_crc"] = "no summary section"
            return
        if crc:
            got = self.crc_range(ss, fpos, self.read(fpos, 25))
            if got != crc:
                self.integrity["summary_crc"] = "mismatch"
                self.damage.append(Damage("summary CRC", ss, fpos, f"summary section CRC mismatch (stored 0x{crc:08x}, "
                                          f"computed 0x{got:08x}; covers the summary: repeated schemas and channels, "
                                          "statistics and indexes, not used while the data section reads)",
                                          section="summary"))
                return
            self.integrity["summary_crc"] = "ok"
        else:
            self.integrity["summary_crc"] = "not written"
        pos, stop = ss, (sos or fpos)
        try:
            while pos < stop:
                op, length = struct.unpack("<BQ", self.read(pos, 9))
                end = pos + 9 + length
                if end > stop or length > MAX_RECORD_BYTES:
                    raise _RecordError("summary", f"a {_NAMES.get(op, 'record')} at offset {pos} runs past the summary")
                if op in (_OP_SCHEMA, _OP_CHANNEL, _OP_STATISTICS, _OP_CHUNK_INDEX):
                    b = self.read(pos + 9, length)
                    if op in (_OP_SCHEMA, _OP_CHANNEL):
                        _table(op, b, self.sum_schemas, self.sum_channels)
                    elif op == _OP_STATISTICS:
                        (m,) = struct.unpack_from("<I", b, 42)
                        counts = {}
                        for q in range(46, 46 + m, 10):
                            cid, k = struct.unpack_from("<HQ", b, q)
                            counts[cid] = k
                        self.sum_counts = counts
                    else:
                        t0, t1, off, clen = struct.unpack_from("<QQQQ", b, 0)
                        self.sum_chunks.append((off, clen, t0, t1))
                pos = end
        except (_RecordError, struct.error) as exc:
            self.damage.append(Damage("summary", pos, stop, f"summary record at offset {pos} does not parse ({exc})",
                                      section="summary"))
            return
        self.summary_ok = True

    def data_crc(self) -> None:
        """Check the DataEnd record's CRC-32 of the data section."""
        de = self.data_end
        if de is None:
            self.integrity["data_section_crc"] = ("not checked (the DataEnd record is damaged)"
                                                  if self.data_end_hint is not None or self.footer is not None
                                                  else "not checked (no DataEnd record: the file is truncated)")
            return
        (stored,) = struct.unpack("<I", self.read(de + 9, 4))
        if not stored:
            self.integrity["data_section_crc"] = "not written"
            return
        got = self.crc_range(0, de)
        if got == stored:
            self.integrity["data_section_crc"] = "ok"
            return
        self.integrity.update(data_section_crc="mismatch", data_section_crc_stored=f"0x{stored:08x}",
                              data_section_crc_computed=f"0x{got:08x}")
        names = ", ".join(self.metadata)
        n = self.chunks_ok + self.chunks_unverified + sum(d.chunks_lost for d in self.damage)
        lost = sum(1 for d in self.damage if d.section == "data")
        why = (f"stored 0x{stored:08x}, computed 0x{got:08x}; "
               + (f"explained at least by the {lost} damaged record{'s' if lost != 1 else ''} above, though not "
                  "necessarily only by them" if lost else
                  "every chunk passed its own CRC, so the change is in a record without one of its own: the "
                  "header, a metadata record (the config among them) or a message index"))
        self.damage.append(Damage(
            "data section CRC", 0, de,
            f"data section CRC mismatch (covers the header, the {names + ' ' if names else ''}metadata, the schemas, "
            f"channels and all {n} chunks)", note=why))


def _open(p: str) -> tuple[int, int]:
    """A read-only descriptor of a regular file and its size; LogError (one line) for anything else."""
    try:
        st = os.stat(p)
    except OSError as exc:
        raise LogError(f"{p}: cannot open: {exc.strerror or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise LogError(f"{p}: is a directory, not an MCAP log")
    if not stat.S_ISREG(st.st_mode):
        raise LogError(f"{p}: is {_file_kind(st.st_mode)}, not a regular file: refused (an MCAP log is a regular file)")
    try:  # non-blocking: if p became a FIFO after the stat, the open does not wait for a writer
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise LogError(f"{p}: cannot open: {exc.strerror or exc}") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise LogError(f"{p}: is {_file_kind(st.st_mode)}, not a regular file: refused (an MCAP log is a regular file)")
    return fd, st.st_size


def _file_kind(mode: int) -> str:
    for test, what in ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return what
    return "a special file"


def read_log(path: str | os.PathLike) -> RunLog:
    """Read an rt-ctrl MCAP log (a regular file), recovering what a cut or damage left; LogError if it is not one."""
    p = os.fspath(path)
    fd, size = _open(p)
    try:
        if size == 0:
            raise LogError(f"{p}: empty file, not an MCAP log")
        head = os.pread(fd, len(MAGIC), 0)
        if head != MAGIC:
            raise LogError(f"{p}: not an MCAP file (bad magic)")
        r = _Reader(p, fd, size)
        r.tail()
        r.summary()
        r.data()
        r.data_crc()
        return _finish(r)
    except OSError as exc:
        raise LogError(f"{p}: cannot read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)


def _finish(r: _Reader) -> RunLog:
    p = r.path
    schemas = {**(r.sum_schemas if r.summary_ok else {}), **r.schemas}
    channels = {**(r.sum_channels if r.summary_ok else {}), **r.channels}
    ours = "rtctrl" in r.metadata or any(
        s.name == schema.TELEMETRY_SCHEMA and s.encoding == schema.SCHEMA_ENCODING for s in schemas.values())
    detail = r.truncation or (r.damage[0].detail if r.damage else "")
    if not ours:
        if not r.header:
            raise LogError(f"{p}: damaged MCAP file, no header record{_sep(detail)}")
        if r.footer is not None and not r.damage:
            topics = sorted({c.topic for c in channels.values()}) or ["none"]
            raise LogError(f"{p}: MCAP file is not an rt-ctrl log (no {schema.TELEMETRY_SCHEMA} schema; "
                           f"topics: {', '.join(topics)})")
        raise LogError(f"{p}: damaged MCAP file with no rt-ctrl data{_sep(detail)}")
    assumed = False
    if (r.library.startswith("rt-ctrl/") or "rtctrl" in r.metadata) and any(c not in channels for c in r.msgs):
        for cid, topic, sname in ((TELEMETRY_CHANNEL_ID, TELEMETRY_TOPIC, schema.TELEMETRY_SCHEMA),
                                  (EVENTS_CHANNEL_ID, EVENTS_TOPIC, schema.EVENT_SCHEMA)):
            if cid not in channels and cid in r.msgs:
                channels[cid] = _Channel(cid, -cid, topic, schema.MESSAGE_ENCODING)
                schemas[-cid] = _Schema(-cid, sname, schema.SCHEMA_ENCODING)
                assumed = True
    tel_ids = [c for c in r.msgs if _is_ours(channels.get(c), schemas, TELEMETRY_TOPIC, schema.TELEMETRY_SCHEMA)]
    ev_ids = [c for c in r.msgs if _is_ours(channels.get(c), schemas, EVENTS_TOPIC, schema.EVENT_SCHEMA)]
    typed_ids = [c for c in r.msgs if _is_typed(channels.get(c), schemas)]
    tel_msgs = [m for c in tel_ids for m in r.msgs[c]]
    other: dict[str, int] = {}
    for cid, lst in r.msgs.items():
        if cid not in tel_ids and cid not in ev_ids and cid not in typed_ids:
            ch = channels.get(cid)
            topic = ch.topic if ch else f"<channel {cid}>"
            other[topic] = other.get(topic, 0) + len(lst)
    n = _n_joints(r.metadata, tel_msgs)
    try:
        rows = schema.decode_telemetry(tel_msgs, n) if tel_msgs else schema.empty_rows(0, max(n, 1))
    except ValueError as exc:
        raise LogError(f"{p}: bad telemetry message: {exc}") from None
    undecodable: dict[str, int] = {}
    from_copy: dict[str, int] = {}
    evs, lost = _events(r, channels, schemas, typed_ids, ev_ids, undecodable, from_copy)
    log_start = sum(1 for e in evs if isinstance(e, events.LogStart))
    evs = [e for e in evs if not isinstance(e, events.LogStart)]
    _count_lost(r.damage, rows, tel_ids, ev_ids)
    r.damage += lost  # after the counts: an event record lost holds no rows
    expected = None
    if r.summary_ok and r.sum_counts is not None and not r.truncation:
        expected = sum(r.sum_counts.get(c, 0) for c in tel_ids) if tel_ids else r.sum_counts.get(TELEMETRY_CHANNEL_ID)
    integrity = dict(r.integrity)
    integrity.update(chunks_verified=r.chunks_ok, chunks_unverified=r.chunks_unverified,
                     chunks_lost=sum(d.chunks_lost for d in r.damage), channels_assumed=assumed,
                     log_start_events=log_start, decompressed_bytes=r.inflated, decompression_budget=r.budget,
                     event_source="typed" if typed_ids else "text", undecodable_events=sum(undecodable.values()))
    truncated = r.footer is None
    return RunLog(
        path=p,
        rows=rows,
        events=evs,
        config_toml=r.metadata.get("config", {}).get("toml", ""),
        metadata=r.metadata,
        truncated=truncated,
        n_joints=n,
        message_count=r.count,
        truncation_detail=_truncation(r) if truncated else "",
        bytes_read=r.last_good if truncated else r.size,
        file_size=r.size,
        library=r.library,
        extra_topics=other,
        damage=r.damage,
        integrity=integrity,
        rows_expected=expected,
        bytes_lost=r.bytes_lost,
        undecodable=undecodable,
        from_copy=from_copy,
    )


_Msg = tuple[int, int, int, tuple[int, int], int, bytes]  # file index, log_time, sequence, offsets, channel, data


def _in_order(r: _Reader, ids: list[int]) -> list[_Msg]:
    """The messages of channels `ids`, in file order."""
    msgs: list[_Msg] = []
    for cid in ids:
        lst = r.msgs[cid]
        at = r.order.get(cid, [])
        if len(at) != len(lst):  # no file order kept for it (channel 1 of a foreign writer): after the others
            at = [(r.count + k, -1, -1, (0, 0)) for k in range(len(lst))]
        msgs += [(i, t, seq, where, cid, data) for (i, t, seq, where), data in zip(at, lst, strict=True)]
    msgs.sort(key=lambda m: m[0])
    return msgs


def _decode(ch: _Channel, schemas: dict[int, _Schema], data: bytes) -> Event | None:
    """The record of one message on /events or an /event/* topic; None if it does not decode (or its schema is not
    its topic's)."""
    try:
        if ch.topic == EVENTS_TOPIC:
            return schema.decode_event(data)
        cls = events.BY_TOPIC.get(ch.topic[len(events.TOPIC_PREFIX):])
        if cls is None or schemas[ch.schema_id].name != events.schema_name(cls):
            return None  # not a topic of this version, or not its schema
        return events.decode(ch.topic, data)
    except ValueError:
        return None


def _events(r: _Reader, channels: dict[int, _Channel], schemas: dict[int, _Schema], typed_ids: list[int],
            ev_ids: list[int], bad: dict[str, int], from_copy: dict[str, int]) -> tuple[list[Event], list[Damage]]:
    """The event records in file order: of the /event/* topics, else (no typed channel) of /events.

    A typed message that does not decode is read from its /events copy (McapSink writes it right after the typed
    message, with its log_time and sequence; schema.decode_event reads it through events.from_text) and counted in
    `from_copy`. One without that copy, or an /events message that does not decode in a log without typed channels,
    is lost: a Damage ("event record"). All that do not decode are counted in `bad` by topic."""
    msgs = _in_order(r, typed_ids + ev_ids)
    out: list[Event] = []
    lost: list[Damage] = []
    for k, m in enumerate(msgs):
        ch = channels[m[4]]
        text = ch.topic == EVENTS_TOPIC
        if text and typed_ids:
            continue  # a copy: read only for a typed message that does not decode
        ev = _decode(ch, schemas, m[5])
        if ev is not None:
            out.append(ev)
            continue
        bad[ch.topic] = bad.get(ch.topic, 0) + 1
        if not text:
            nxt = msgs[k + 1] if k + 1 < len(msgs) else None
            copy = (_decode(channels[nxt[4]], schemas, nxt[5]) if nxt is not None and nxt[4] in ev_ids
                    and nxt[0] == m[0] + 1 and nxt[1:3] == m[1:3] else None)
            cls = events.BY_TOPIC.get(ch.topic[len(events.TOPIC_PREFIX):])
            if copy is not None and (cls is None or isinstance(copy, cls)):
                out.append(copy)
                from_copy[ch.topic] = from_copy.get(ch.topic, 0) + 1
                continue
        t = m[1] / 1e9 if m[1] >= 0 else None
        lost.append(Damage("event record", m[3][0], m[3][1], f"a {ch.topic} message (log_time {m[1]} ns, sequence "
                           f"{m[2]}) does not decode{'' if text else ' and has no /events copy'}: its record is lost",
                           events_lost=1, t_start=t, t_end=t))
    return out, lost


def _truncation(r: _Reader) -> str:
    if r.truncation:
        return r.truncation
    if r.data_end is not None:
        return (f"the file ends inside the summary section, with no footer; the data section is complete "
                f"(DataEnd reached, data section CRC {r.integrity.get('data_section_crc', 'not checked')})")
    return "no footer"


def _count_lost(damage: list[Damage], rows: np.ndarray, tel_ids: list[int], ev_ids: list[int]) -> None:
    """Rows and events of each loss: from the lost chunk's message indexes, else from the tick gap it left."""
    ticks, t = rows["tick"], rows["t"]
    seen: set[int] = set()
    for d in damage:
        if d.section != "data" or d.kind == "data section CRC":
            continue
        k = sum(d._at.get(c, 0) for c in tel_ids)  # rows read before the loss
        if d._index:
            d.rows_lost = sum(d._index.get(c, 0) for c in tel_ids)
            d.events_lost = sum(d._index.get(c, 0) for c in ev_ids)
        elif k in seen:
            d.rows_lost = 0  # the gap at k is counted with the loss before
        elif 0 < k < len(rows):
            d.rows_lost = int(ticks[k] - ticks[k - 1] - 1)
        elif k == 0 and len(rows):
            d.rows_lost = int(ticks[0])
        seen.add(k)
        if d.rows_lost and not d.chunks_lost:
            d.chunks_lost = 1  # at least one (no summary to say how many)
        if d.rows_lost and d.t_start is None:
            d.t_start = float(t[k - 1]) if k else 0.0
            d.t_end = float(t[k]) if k < len(rows) else None


def _is_ours(ch: _Channel | None, schemas: dict[int, _Schema], topic: str, name: str) -> bool:
    if ch is None or ch.topic != topic or ch.message_encoding != schema.MESSAGE_ENCODING:
        return False
    s = schemas.get(ch.schema_id)
    return s is not None and s.name == name


def _is_typed(ch: _Channel | None, schemas: dict[int, _Schema]) -> bool:
    """A typed event channel: /event/<topic> in protobuf with an rtctrl.event schema (a topic this version does not
    know counts as undecodable)."""
    if ch is None or not ch.topic.startswith(events.TOPIC_PREFIX) or ch.message_encoding != schema.MESSAGE_ENCODING:
        return False
    s = schemas.get(ch.schema_id)
    return s is not None and s.name.startswith(events.PACKAGE + ".")


def _n_joints(metadata: dict[str, dict[str, str]], tel_msgs: list[bytes]) -> int:
    """The joint count: the first telemetry message's own (its chunk's CRC covers it), else the metadata's."""
    if tel_msgs:
        msg = schema.telemetry_class()()
        try:
            msg.ParseFromString(tel_msgs[0])
            n = int(msg.n_joints) or len(msg.q)
        except Exception:
            n = 0
        if n >= 1:
            return n
    raw = metadata.get("rtctrl", {}).get("n_joints", "")
    try:
        n = int(raw)
        if 1 <= n <= 1024:
            return n
    except ValueError:
        pass
    return 0


def _sep(detail: str) -> str:
    return f" ({detail})" if detail else ""


def log_robot(log: RunLog) -> str | None:
    """The robot a log is of, from its metadata and config; None when it does not say.

    In order: the `bus_robot` metadata key; `robot` in a log of `rt-ctrl record` (mode "record",
    where it is the bus robot, not a URDF preset); the config's bus.robot when the run went over a
    bus (metadata `bus`, or mode "run" / "sim --bus ..."). A lock-step sim has no bus robot.
    """
    info = log.info
    if info.get("bus_robot"):
        return str(info["bus_robot"])
    mode = str(info.get("mode", ""))
    if mode == "record" and info.get("robot"):
        return str(info["robot"])
    if info.get("bus") or mode == "run" or mode.startswith("sim --bus"):
        try:
            robot = tomllib.loads(log.config_toml).get("bus", {}).get("robot")
        except (tomllib.TOMLDecodeError, AttributeError):
            robot = None
        if isinstance(robot, str) and robot:
            return robot
    return None
