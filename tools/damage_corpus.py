"""The damaged-log corpus: about 60 broken MCAP files made from one real log, each audited.

    python tools/damage_corpus.py [--out DIR] [--json] [--timeout S]

From a short real simulation log (paper-case1, 2 s, written by McapSink as `rt-ctrl sim` writes
it) this makes files in four classes:

- truncation: the file cut at many offsets (inside the magic, the header, the metadata, chunks,
  message indexes, the summary, the footer);
- flip: one byte changed in every chunk, in chunk header fields (length, opcode, declared size,
  CRC, compression), in a message index, the config / rtctrl / clock metadata, the header, the
  leading magic, the DataEnd record, the summary, the footer and the closing magic;
- bomb: chunks whose zstd or lz4 data expands to 1 GiB (a 32 KB zstd frame of RLE blocks),
  declaring more than the reader's cap, their real size, exactly the cap, the most the reader's
  ratio rule lets through (MAX_RATIO x compressed + RATIO_SLACK), or a 2 GiB window;
- multibomb: files of many small bomb chunks (100 and 1000 2 KB zstd frames declaring 64 MiB
  each, wrong CRC; 1000 zstd or lz4 frames declaring the most the ratio rule lets through, and
  40 chunks padded to declare 64 MiB within it, which spend the file's decompression budget);
  the intact log's chunks with 100 bombs before each but the first (every row must still be
  read), and with 600 bombs after its 6th chunk, which spend the budget (the chunks before them
  must be read, the rest is counted lost, never decompressed);
- foreign: someone else's MCAP, a PNG, text, random bytes, an empty file, the MCAP magic
  followed by garbage or zeros, a directory, a FIFO, a symlink to it, /dev/zero, a missing path,
  an rt-ctrl log with no rows.

Each file is audited in a child process (`telemetry.audit.run(path, json_out=True)`, the code
behind `rt-ctrl audit FILE --json`) under a timeout, and checked against what it should give
(the rows of a cut are a prefix of the intact rows; a flip inside a chunk loses exactly that
chunk's rows; a flip outside the chunks loses no row; foreign files exit 2 with one line). The
report gives per class: files, exit codes, expectation failures, tracebacks, hangs, the longest
audit (seconds, in the child) and the largest peak RSS (MiB, the child's ru_maxrss).

tests/test_mcap_damage.py builds the same corpus (build_corpus) and checks it in-process.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import random
import shutil
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from telemetry.mcap_read import MAX_CHUNK_BYTES, MAX_RATIO, RATIO_SLACK  # noqa: E402
from telemetry.mcap_sink import TELEMETRY_TOPIC, McapSink  # noqa: E402

CLASSES = ("truncation", "flip", "bomb", "multibomb", "foreign")
HANG_S = 20.0  # the hang guard: a child still auditing after this is a hang
RSS_LIMIT_MIB = 1024.0
GIB = 1 << 30
MAGIC = b"\x89MCAP0\r\n"


@dataclass
class ChunkInfo:
    """One chunk of the intact file."""

    offset: int
    length: int
    ticks: np.ndarray  # telemetry ticks in it
    events: int
    compression: str
    uncompressed_size: int
    records_offset: int  # where its compressed data starts
    index_offsets: list[int]  # its message index records


@dataclass
class Layout:
    """Where the records of the intact file are (read with the mcap library, not the reader under test)."""

    size: int
    header_length: int
    metadata: dict[str, tuple[int, int]]
    chunks: list[ChunkInfo]
    data_end: int
    summary_start: int
    summary_offset_start: int
    footer: int
    summary_records: dict[int, list[int]]  # opcode -> offsets in the summary section


@dataclass
class Case:
    """One damaged file and what auditing it must give."""

    name: str
    cls: str
    path: Path
    expect: str  # "prefix", "chunk", "damaged", "intact", "refused", "bombs"
    chunk: int | None = None  # "chunk": the index of the chunk hit
    keep: int | None = None  # "prefix", "bombs": rows that must survive (the first keep rows of the intact log)
    kinds: tuple[str, ...] = ()  # "chunk": the damage kinds allowed for the lost chunk; "bombs": for every loss
    words: str = ""  # "refused", "bombs": words in the one-line message
    chunks: int | None = None  # "bombs": the chunks that must be counted lost
    note: str = ""


# -- the intact log ----------------------------------------------------------------------------


# An arm at rest (no disturbance, no gravity or friction, a zero setpoint from zero): every value stays 0, the most
# compressible log a simulation writes.
AT_REST = ["disturbance.base=none", "reference.kind=setpoint", "reference.target=[0.0, 0.0]", "plant.q0=[0.0, 0.0]",
           "plant.g=0.0", "plant.friction=[0.0, 0.0]"]


def make_base(path: Path, duration: float = 2.0, overrides: list[str] | None = None,
              controller: str | None = None) -> Path:
    """A real lock-step simulation log (paper-case1), written as `rt-ctrl sim --duration D --out PATH` does."""
    from rt_ctrl.config import load_config
    from rt_ctrl.sim import build, simulate

    cfg = load_config("paper-case1", overrides=overrides, controller=controller, duration=duration)
    run = build(cfg)
    meta = {"controller": cfg.controller.kind, "source": "paper-case1", "mode": "sim"}
    with McapSink(path, cfg.n, cfg.to_toml(), metadata=meta, fsync=False) as sink:
        simulate(run, sink)
    return path


def layout(path: Path) -> Layout:
    """Offsets of every record that the corpus damages, from the mcap library's readers."""
    from mcap.reader import make_reader
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader, breakup_chunk

    data = path.read_bytes()
    with open(path, "rb") as fh:
        summ = make_reader(fh).get_summary()
    assert summ is not None
    tel = next(c.id for c in summ.channels.values() if c.topic == TELEMETRY_TOPIC)
    index = sorted(summ.chunk_indexes, key=lambda c: c.chunk_start_offset)
    chunks = []
    with open(path, "rb") as fh:
        recs = [r for r in StreamReader(fh, emit_chunks=True).records if isinstance(r, Chunk)]
    for ci, rec in zip(index, recs):
        msgs = [m for m in breakup_chunk(rec) if hasattr(m, "channel_id")]
        ticks = np.array([m.sequence for m in msgs if m.channel_id == tel], np.int64)
        clen = len(rec.compression)
        chunks.append(ChunkInfo(ci.chunk_start_offset, ci.chunk_length, ticks, len(msgs) - len(ticks),
                                rec.compression, rec.uncompressed_size, ci.chunk_start_offset + 9 + 32 + clen + 8,
                                sorted(ci.message_index_offsets.values())))
    size = len(data)
    footer = size - 8 - 29
    _, _, ss, sos, _ = struct.unpack("<BQQQI", data[footer:footer + 29])
    summary: dict[int, list[int]] = {}
    p = ss
    while p < footer:
        op, length = struct.unpack_from("<BQ", data, p)
        summary.setdefault(op, []).append(p)
        p += 9 + length
    return Layout(size=size, header_length=struct.unpack_from("<Q", data, 9)[0],
                  metadata={m.name: (m.offset, m.length) for m in summ.metadata_indexes}, chunks=chunks,
                  data_end=ss - 13, summary_start=ss, summary_offset_start=sos, footer=footer,
                  summary_records=summary)


# -- bombs -------------------------------------------------------------------------------------


def zstd_rle_bomb(total: int, window_exp: int = 7) -> bytes:
    """A zstd frame of RLE blocks: 4 bytes per 128 KiB of zeros (1 GiB in 32 KB); window 2^(10+window_exp)."""
    block = 128 * 1024
    n = total // block
    out = bytearray(struct.pack("<I", 0xFD2FB528)) + bytes([0x00, window_exp << 3])  # no content size
    for i in range(n):
        out += ((1 if i == n - 1 else 0) | (1 << 1) | (block << 3)).to_bytes(3, "little") + b"\x00"
    return bytes(out)


def lz4_bomb(total: int) -> bytes:
    """An lz4 frame of `total` zero bytes (about 1/255 of it)."""
    import lz4.frame

    return lz4.frame.compress(b"\x00" * total)


def skippable(n: int) -> bytes:
    """A skippable frame (zstd and lz4 both skip it) of exactly n >= 8 bytes."""
    return struct.pack("<II", 0x184D2A50, n - 8) + b"\x00" * (n - 8)


def chunk_record(compression: str, data: bytes, usize: int, t0: int = 0, t1: int = 0, crc: int = 0) -> bytes:
    """A whole chunk record."""
    c = compression.encode()
    body = struct.pack("<QQQI", t0, t1, usize, crc) + struct.pack("<I", len(c)) + c + struct.pack("<Q", len(data))
    body += data
    return struct.pack("<BQ", 0x06, len(body)) + body


def replace_chunk(data: bytes, ch: ChunkInfo, compression: str, payload: bytes, usize: int) -> bytes | None:
    """The file with chunk ch's record replaced by one of the same length holding payload (padded)."""
    head = len(chunk_record(compression, b"", 0))
    room = ch.length - head
    if len(payload) > room or (room - len(payload) and room - len(payload) < 8):
        return None
    padded = payload + (skippable(room - len(payload)) if room > len(payload) else b"")
    t0, t1 = struct.unpack_from("<QQ", data, ch.offset + 9)
    rec = chunk_record(compression, padded, usize, t0, t1, crc=0xDEADBEEF)
    assert len(rec) == ch.length
    return data[:ch.offset] + rec + data[ch.offset + ch.length:]


def at_ratio(n: int) -> int:
    """The most a compressed chunk with n bytes of data may declare uncompressed and still be decompressed."""
    return MAX_RATIO * n + RATIO_SLACK


def padded(payload: bytes, n: int) -> bytes:
    """payload followed by a skippable frame, n bytes in all (n >= len(payload) + 8)."""
    return payload + skippable(n - len(payload))


def closed(records: bytes) -> bytes:
    """A data section (from the leading magic) closed by DataEnd with its CRC and a footer without a summary."""
    return (records + struct.pack("<BQI", 0x0F, 4, zlib.crc32(records)) + struct.pack("<BQQQI", 0x02, 20, 0, 0, 0)
            + MAGIC)


def compression(path: Path) -> dict[str, Any]:
    """How much a log's chunks expand, against the reader's limits (read with the mcap library).

    file_ratio: bytes decompressed / file size; budget_used: bytes decompressed / the file's decompression
    budget; worst_chunk_ratio: the largest uncompressed / compressed size of a chunk; worst_chunk_limit: the
    largest declared size / what the ratio rule allows for that chunk (above 1 it would be refused)."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    from telemetry.mcap_read import decompression_budget

    size = path.stat().st_size
    total, worst, limit, n = 0, 0.0, 0.0, 0
    with open(path, "rb") as fh:
        for rec in StreamReader(fh, emit_chunks=True).records:
            if isinstance(rec, Chunk) and rec.compression:
                n += 1
                total += rec.uncompressed_size
                worst = max(worst, rec.uncompressed_size / max(1, len(rec.data)))
                limit = max(limit, rec.uncompressed_size / at_ratio(len(rec.data)))
    return {"path": str(path), "bytes": size, "chunks": n, "decompressed": total, "file_ratio": total / size,
            "budget_used": total / decompression_budget(size), "worst_chunk_ratio": worst,
            "worst_chunk_limit": limit}


def standalone(data: bytes, lay: Layout, chunk: bytes) -> bytes:
    """Magic, header and metadata of the intact file, then one chunk: nothing else."""
    first = lay.chunks[0].offset
    return data[:first] + chunk


# -- the corpus --------------------------------------------------------------------------------


def _flip(data: bytes, offset: int, mask: int = 0x01) -> bytes:
    b = bytearray(data)
    b[offset] ^= mask
    return bytes(b)


def build_corpus(base: Path, out: Path) -> tuple[list[Case], Layout]:
    """Write the damaged files into out; returns the cases and the intact file's layout."""
    out.mkdir(parents=True, exist_ok=True)
    data = base.read_bytes()
    lay = layout(base)
    C = lay.chunks
    n = len(C)
    assert n >= 8, f"the base log has {n} chunks; the corpus needs at least 8"
    cases: list[Case] = []

    def add(name: str, cls: str, content: bytes | None, expect: str, **kw: Any) -> None:
        path = out / f"{name}.mcap"
        if content is not None:
            path.write_bytes(content)
        cases.append(Case(name, cls, path, expect, **kw))

    def rows_before(cut: int) -> int:
        return int(sum(len(c.ticks) for c in C if c.offset + c.length <= cut))

    # truncation
    cuts = {
        "t_magic": 4, "t_magic_only": 8, "t_header": 8 + 9 + lay.header_length // 2,
        "t_config": lay.metadata["config"][0] + lay.metadata["config"][1] // 2, "t_before_chunk0": C[0].offset,
        "t_in_chunk0": C[0].offset + C[0].length // 2, "t_in_chunk1": C[1].offset + 100,
        "t_at_chunk2": C[2].offset, "t_in_index3": C[3].index_offsets[0] + 5,
        "t_in_chunk4": C[4].offset + C[4].length // 2, "t_half": lay.size // 2, "t_three_quarters": lay.size * 3 // 4,
        "t_in_last_chunk": C[-1].offset + C[-1].length // 3, "t_at_data_end": lay.data_end,
        "t_in_summary": lay.summary_start + 50, "t_in_footer": lay.footer + 10, "t_no_magic": lay.size - 8,
        "t_last_byte": lay.size - 1,
    }
    for name, cut in cuts.items():
        if cut < 8:
            add(name, "truncation", data[:cut], "refused", words="not an MCAP file")
        elif cut < sum(lay.metadata["rtctrl"]):  # the rtctrl metadata incomplete: nothing says it is ours
            add(name, "truncation", data[:cut], "refused", words="damaged MCAP file")
        elif rows_before(cut) == 0:
            add(name, "truncation", data[:cut], "refused", words="no telemetry rows")
        else:
            add(name, "truncation", data[:cut], "prefix", keep=rows_before(cut))

    # flips inside chunks: each loses that chunk only
    for i, c in enumerate(C):
        mid = c.records_offset + (c.offset + c.length - c.records_offset) // 2
        add(f"f_chunk{i}", "flip", _flip(data, mid, 0x10), "chunk", chunk=i, kinds=("chunk CRC", "decompression"))
    k = n // 2
    add("f_chunk_length", "flip", _flip(data, C[k].offset + 3), "chunk", chunk=k, kinds=("damaged record",),
        note="the chunk's length field: skipped to the next chunk that verifies")
    add("f_chunk_opcode", "flip", _flip(data, C[k + 1].offset), "chunk", chunk=k + 1, kinds=("damaged record",))
    add("f_chunk_size", "flip", _flip(data, C[2].offset + 9 + 16, 0x04), "chunk", chunk=2, kinds=("decompression",))
    add("f_chunk_crc", "flip", _flip(data, C[3].offset + 9 + 24), "chunk", chunk=3, kinds=("chunk CRC",))
    add("f_chunk_compression", "flip", _flip(data, C[1].offset + 9 + 32 + 1), "chunk", chunk=1,
        kinds=("compression",))
    add("f_index_body", "flip", _flip(data, C[2].index_offsets[0] + 9 + 6 + 3), "damaged")
    add("f_index_length", "flip", _flip(data, C[2].index_offsets[0] + 2), "damaged")
    toml_at = data.index(b"t_f = 2.0")
    add("f_config_t_f", "flip", _flip(data, toml_at + 6, 0x02), "damaged",
        note="t_f = 2.0 becomes t_f = 0.0: without the data CRC the verdict would turn violated")
    rt_off, rt_len = lay.metadata["rtctrl"]
    add("f_rtctrl", "flip", _flip(data, rt_off + rt_len - 3), "damaged")
    ck_off, ck_len = lay.metadata["clock"]
    add("f_clock", "flip", _flip(data, ck_off + ck_len // 2), "damaged")
    add("f_header_library", "flip", _flip(data, 8 + 9 + lay.header_length - 2), "damaged")
    add("f_header_length", "flip", _flip(data, 8 + 1), "damaged")
    add("f_magic_leading", "flip", _flip(data, 1), "refused", words="not an MCAP file")
    add("f_data_end_crc", "flip", _flip(data, lay.data_end + 9), "damaged")
    add("f_data_end_opcode", "flip", _flip(data, lay.data_end), "damaged")
    add("f_summary_statistics", "flip", _flip(data, lay.summary_records[0x0B][0] + 9 + 2), "intact")
    add("f_summary_chunk_index", "flip", _flip(data, lay.summary_records[0x08][0] + 9 + 20), "intact")
    add("f_summary_offsets", "flip", _flip(data, lay.summary_offset_start + 3), "intact")
    add("f_footer_summary_start", "flip", _flip(data, lay.footer + 9 + 1), "intact")
    add("f_footer_crc", "flip", _flip(data, lay.footer + 9 + 16 + 1), "intact")
    add("f_magic_closing", "flip", _flip(data, lay.size - 2), "intact")

    # bombs: chunk records of the same length, so every other record stays where it was
    zb = zstd_rle_bomb(GIB)
    b = 2
    u = C[b].uncompressed_size
    room = C[b].length - len(chunk_record("zstd", b"", 0))  # the bomb's compressed data, padded to the chunk
    for name, usize, kinds in (("b_zstd_above_cap", GIB, ("size cap",)), ("b_zstd_declared", u, ("decompression",)),
                               ("b_zstd_at_cap", MAX_CHUNK_BYTES, ("size ratio",)),
                               ("b_zstd_at_ratio", at_ratio(room), ("decompression",))):
        add(name, "bomb", replace_chunk(data, C[b], "zstd", zb, usize), "chunk", chunk=b, kinds=kinds)
    add("b_zstd_window", "bomb", replace_chunk(data, C[b + 1], "zstd", zstd_rle_bomb(1 << 24, window_exp=21),
                                               C[b + 1].uncompressed_size), "chunk", chunk=b + 1,
        kinds=("decompression",), note="a frame asking for a 2 GiB window")
    lb = lz4_bomb(8 << 20)
    for name, usize, kinds in (("b_lz4_above_cap", GIB, ("size cap",)), ("b_lz4_declared", u, ("decompression",))):
        content = replace_chunk(data, C[b], "lz4", lb, usize)
        assert content is not None, "the lz4 bomb does not fit in the chunk"
        add(name, "bomb", content, "chunk", chunk=b, kinds=kinds)
    add("b_zstd_alone", "bomb", standalone(data, lay, chunk_record("zstd", zb, 1 << 20, crc=1)), "refused",
        words="no telemetry rows", note="header, metadata and one 32 KB chunk that expands to 1 GiB")
    add("b_lz4_alone_at_cap", "bomb", standalone(data, lay, chunk_record("lz4", lz4_bomb(80 << 20),
                                                                         MAX_CHUNK_BYTES, crc=1)),
        "refused", words="no telemetry rows", note="an lz4 chunk declaring the cap, expanding past it")
    n_cap = -(-(MAX_CHUNK_BYTES - RATIO_SLACK) // MAX_RATIO)  # compressed bytes that may declare the cap
    add("b_zstd_alone_at_cap", "bomb", standalone(data, lay, chunk_record("zstd", padded(zb, n_cap), MAX_CHUNK_BYTES,
                                                                          crc=1)),
        "refused", words="no telemetry rows", note="a zstd chunk padded to declare the cap within the ratio rule")

    # many small bombs: the file's decompression budget
    head = data[:C[1].offset]  # magic, header, metadata, chunk 0 (schemas, channels, log_start) and its indexes
    zs = zstd_rle_bomb(MAX_CHUNK_BYTES)  # 2 KB expanding to 64 MiB
    ls = lz4_bomb(MAX_CHUNK_BYTES // 128)  # 2 KB expanding to 512 KiB
    big = chunk_record("zstd", zs, MAX_CHUNK_BYTES, crc=0xDEADBEEF)  # refused by the ratio rule
    near = chunk_record("zstd", zs, at_ratio(len(zs)), crc=0xDEADBEEF)  # decompressed, expands past what it declares
    lnear = chunk_record("lz4", ls, at_ratio(len(ls)), crc=0xDEADBEEF)  # decompressed, expands short of it
    for k in (100, 1000):
        add(f"m_zstd_{k}", "multibomb", closed(head + big * k), "refused", words="no telemetry rows",
            note=f"{k} 2 KB zstd frames declaring 64 MiB each, wrong CRC")
    add("m_zstd_1000_at_ratio", "multibomb", closed(head + near * 1000), "refused",
        words="decompression budget of this file spent", note="1000 2 KB zstd frames declaring the ratio limit")
    wide = chunk_record("zstd", padded(zs, n_cap), MAX_CHUNK_BYTES, crc=0xDEADBEEF)  # passes the ratio rule
    add("m_zstd_40_padded", "multibomb", closed(head + wide * 40), "refused",
        words="decompression budget of this file spent",
        note="40 chunks of 256 KiB, each a 2 KB frame of exactly the declared 64 MiB and padding, wrong CRC: "
             "the most output per byte of file (the budget)")
    add("m_lz4_1000_at_ratio", "multibomb", closed(head + lnear * 1000), "refused",
        words="decompression budget of this file spent", note="1000 2 KB lz4 frames declaring the ratio limit")

    def chunk_bytes(i: int) -> bytes:  # chunk i and its message indexes
        stop = C[i + 1].offset if i + 1 < n else lay.data_end
        return data[C[i].offset:stop]

    mixed = head + b"".join((big * 90 + near * 10) + chunk_bytes(i) for i in range(1, n))
    add("m_mix", "multibomb", closed(mixed), "bombs", keep=int(sum(len(c.ticks) for c in C)),
        kinds=("size ratio", "decompression"), chunks=100 * (n - 1), words="lost (size ratio",
        note="the intact chunks, 100 bombs before each but the first: 90 refused by the ratio rule, 10 decompressed")
    k = 5
    spend = 600  # more bombs at the ratio limit than the budget of a file this small lets through
    mixed = head + b"".join(chunk_bytes(i) + near * spend * (i == k) for i in range(1, n))
    add("m_mix_budget", "multibomb", closed(mixed), "bombs", keep=int(sum(len(c.ticks) for c in C[:k + 1])),
        kinds=("decompression", "decompression budget"), chunks=spend + n - 1 - k,
        words="decompression budget of this file spent",
        note=f"{spend} bombs at the ratio limit after chunk {k}: the chunks after them are counted, not decompressed")

    # foreign and garbage
    rng = random.Random(9)
    add("x_foreign_mcap", "foreign", _foreign_mcap("/pose"), "refused", words="not an rt-ctrl log")
    add("x_foreign_telemetry", "foreign", _foreign_mcap(TELEMETRY_TOPIC), "refused", words="not an rt-ctrl log")
    add("x_png", "foreign", _png(), "refused", words="not an MCAP file")
    add("x_text", "foreign", b"[run]\nduration = 2.0\n" * 50, "refused", words="not an MCAP file")
    add("x_random", "foreign", rng.randbytes(65536), "refused", words="not an MCAP file")
    add("x_empty", "foreign", b"", "refused", words="empty file")
    add("x_magic_random", "foreign", MAGIC + rng.randbytes(65536), "refused", words="damaged MCAP file")
    add("x_magic_zeros", "foreign", MAGIC + bytes(65536), "refused", words="damaged MCAP file")
    d = out / "x_directory.mcap"
    d.mkdir(exist_ok=True)
    add("x_directory", "foreign", None, "refused", words="directory")
    fifo = out / "x_fifo.mcap"
    if not fifo.exists():
        os.mkfifo(fifo)
    add("x_fifo", "foreign", None, "refused", words="FIFO")
    link = out / "x_symlink_fifo.mcap"
    if not link.is_symlink():
        link.symlink_to(fifo)
    add("x_symlink_fifo", "foreign", None, "refused", words="FIFO")
    cases.append(Case("x_dev_zero", "foreign", Path("/dev/zero"), "refused", words="character device"))
    cases.append(Case("x_missing", "foreign", out / "x_missing.mcap", "refused", words="cannot open"))
    no_rows = out / "x_no_rows.mcap"
    with McapSink(no_rows, 2, "[run]\nrate_hz = 1000.0\n", fsync=False):
        pass
    cases.append(Case("x_no_rows", "foreign", no_rows, "refused", words="no telemetry rows"))
    return cases, lay


def _foreign_mcap(topic: str) -> bytes:
    from mcap.writer import Writer

    buf = io.BytesIO()
    w = Writer(buf)
    w.start(profile="", library="someone-else")
    sid = w.register_schema("geometry.Pose", "jsonschema", b'{"type": "object"}')
    cid = w.register_channel(topic, "json", sid)
    for i in range(50):
        w.add_message(cid, i * 1000, json.dumps({"x": i}).encode(), i * 1000, i)
    w.finish()
    return buf.getvalue()


def _png() -> bytes:
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    raw = b"".join(b"\x00" + bytes(3 * 16) for _ in range(16))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 16, 16, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


# -- checking one result -----------------------------------------------------------------------


def expected_rows(case: Case, lay: Layout, base_rows: np.ndarray) -> np.ndarray | None:
    """The rows auditing the case must recover (None: no rows, the file is refused)."""
    if case.expect == "refused":
        return None
    if case.expect in ("prefix", "bombs"):
        return base_rows[:case.keep]
    if case.expect == "chunk":
        lost = set(lay.chunks[case.chunk].ticks.tolist())
        return base_rows[~np.isin(base_rows["tick"], list(lost))]
    return base_rows


def check(case: Case, code: int, stderr: str, rep: dict[str, Any] | None, base_verdict: str,
          rows: np.ndarray | None, lay: Layout, base_rows: np.ndarray) -> list[str]:
    """What is wrong with one result (empty when it is what the case expects)."""
    bad = []
    if "Traceback" in stderr:
        bad.append("traceback")
    if code not in (0, 1, 2):
        bad.append(f"exit {code}")
    if case.expect == "refused":
        if code != 2:
            bad.append(f"exit {code}, not 2")
        if stderr.count("\n") != 1 or case.words not in stderr:
            bad.append(f"stderr not one line with {case.words!r}: {stderr!r}")
        return bad
    if rep is None:
        return bad + [f"no report: {stderr.strip()}"]
    want = expected_rows(case, lay, base_rows)
    if rows is not None and want is not None:
        if len(rows) != len(want) or not np.array_equal(rows.view(np.int64), want.view(np.int64)):
            bad.append(f"rows: {len(rows)} recovered, {len(want)} expected")
    elif want is not None and rep.get("ticks") != len(want):
        bad.append(f"ticks: {rep.get('ticks')} recovered, {len(want)} expected")
    rec = rep.get("recovery", {})
    if case.expect == "prefix":
        if not rep.get("truncated"):
            bad.append("not reported truncated")
        if code != rep.get("exit_code"):
            bad.append(f"exit {code} against exit_code {rep.get('exit_code')}")
    elif case.expect == "chunk":
        lost = [d for d in rec.get("damage", []) if d.get("chunks_lost")]
        if rep.get("verdict") != "damaged" or code != 2:
            bad.append(f"verdict {rep.get('verdict')} exit {code}, not damaged / 2")
        if len(lost) != 1 or lost[0]["kind"] not in case.kinds:
            bad.append(f"lost chunks {[(d['kind'], d['rows_lost']) for d in lost]}, expected one of {case.kinds}")
        elif lost[0]["rows_lost"] != len(lay.chunks[case.chunk].ticks):
            bad.append(f"rows_lost {lost[0]['rows_lost']}, the chunk held {len(lay.chunks[case.chunk].ticks)}")
    elif case.expect == "bombs":
        lost = [d for d in rec.get("damage", []) if d.get("chunks_lost")]
        if rep.get("verdict") != "damaged" or code != 2:
            bad.append(f"verdict {rep.get('verdict')} exit {code}, not damaged / 2")
        if {d["kind"] for d in lost} - set(case.kinds):
            bad.append(f"lost chunks of kinds {sorted({d['kind'] for d in lost})}, expected only {case.kinds}")
        if rec.get("chunks_lost") != case.chunks:
            bad.append(f"chunks_lost {rec.get('chunks_lost')}, expected {case.chunks}")
        want = len(base_rows) - (case.keep or 0)  # None is right too where rows were lost: bombs have no index
        if rec.get("rows_lost") != want and not (rec.get("rows_lost") is None and want):
            bad.append(f"rows_lost {rec.get('rows_lost')}, expected {want}")
        if stderr.count("\n") != 1 or case.words not in stderr:
            bad.append(f"stderr not one line with {case.words!r}: {stderr[:300]!r}")
    elif case.expect == "damaged":
        if rep.get("verdict") != "damaged" or code != 2:
            bad.append(f"verdict {rep.get('verdict')} exit {code}, not damaged / 2")
        if rec.get("rows_lost") not in (0, None):
            bad.append(f"rows_lost {rec.get('rows_lost')}")
    elif case.expect == "intact" and (rep.get("verdict") != base_verdict or rep.get("damaged")):
        bad.append(f"verdict {rep.get('verdict')}, the intact file's is {base_verdict}")
    return bad


# -- running the audit in a child ---------------------------------------------------------------

RUNNER = r"""
import io, json, resource, sys, time, traceback
from telemetry import audit
res = []
for path in sys.argv[1:]:
    o, e = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    try:
        code = audit.run(path, json_out=True, stdout=o, stderr=e)
    except BaseException:
        code, e = -1, io.StringIO(traceback.format_exc())
    dt = time.perf_counter() - t0
    try:
        rep = json.loads(o.getvalue())
    except ValueError:
        rep = None
    if rep is not None and rep.get("verdict") != "unreadable":
        rep = {k: rep.get(k) for k in ("verdict", "exit_code", "ticks", "truncated", "damaged", "recovered_verdict")
               } | {"recovery": {k: rep["recovery"].get(k) for k in ("damage", "rows_lost", "chunks_lost")}}
    else:
        rep = None
    res.append({"path": path, "exit": code, "stderr": e.getvalue(), "seconds": dt, "report": rep})
hwm = None
try:
    with open("/proc/self/status") as fh:
        hwm = next((int(x.split()[1]) for x in fh if x.startswith("VmHWM:")), None)
except OSError:
    pass
print(json.dumps({"results": res, "maxrss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, "hwm_kib": hwm}))
"""


def audit_in_child(paths: list[Path], timeout: float = HANG_S) -> dict[str, Any]:
    """Audit paths in one child process: {"results": [...], "maxrss_kib", "hwm_kib"}, or {"hang": True}.

    maxrss_kib is the child's resource.getrusage ru_maxrss; on Linux it starts from the parent's RSS at
    the fork, so it bounds the child's peak from above. hwm_kib (VmHWM of /proc/self/status, None where
    there is none) is the peak of the child's own address space, which starts afresh at the exec."""
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    try:
        r = subprocess.run([sys.executable, "-c", RUNNER, *map(str, paths)], capture_output=True, text=True,
                           timeout=timeout, env=env, cwd=REPO)
    except subprocess.TimeoutExpired:
        return {"hang": True, "wall_s": time.perf_counter() - t0}
    try:
        out = json.loads(r.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {"crash": True, "stderr": r.stderr[-2000:], "wall_s": time.perf_counter() - t0}
    out["wall_s"] = time.perf_counter() - t0
    return out


def run_corpus(out: Path, timeout: float, legit: list[Path] | None = None) -> dict[str, Any]:
    """Build the corpus in out, audit each file in its own child, and summarise per class; measure how much
    real logs expand (the base, 20 s of paper-case1 and of an arm at rest, and the legit files) against the
    reader's limits."""
    from telemetry import audit
    from telemetry.mcap_read import read_log

    out.mkdir(parents=True, exist_ok=True)
    base = make_base(out / "base.mcap")
    real = [base, make_base(out / "paper-case1-20s.mcap", 20.0),
            make_base(out / "at-rest-20s.mcap", 20.0, AT_REST, "pd"), *(legit or [])]
    ratios = []
    for p in real:
        got = read_log(p)
        ratios.append(compression(p) | {"damaged": got.damaged, "chunks_verified": got.integrity["chunks_verified"]})
    cases, lay = build_corpus(base, out / "corpus")
    base_log = read_log(base)
    base_verdict = audit.audit_log(base_log)["verdict"]
    idle = audit_in_child([])
    per: list[dict[str, Any]] = []
    for case in cases:
        got = audit_in_child([case.path], timeout)
        entry: dict[str, Any] = {"name": case.name, "class": case.cls, "expect": case.expect, "note": case.note}
        if got.get("hang") or got.get("crash"):
            entry.update(exit=None, hang=bool(got.get("hang")), crash=bool(got.get("crash")), seconds=None,
                         maxrss_mib=None, peak_mib=None, problems=["hang" if got.get("hang") else "child crashed"])
        else:
            res = got["results"][0]
            rows = None
            if res["report"] is not None and case.expect != "refused":
                rows = read_log(case.path).rows
            entry.update(exit=res["exit"], hang=False, crash=False, seconds=res["seconds"],
                         maxrss_mib=got["maxrss_kib"] / 1024, peak_mib=_mib(got.get("hwm_kib")),
                         verdict=(res["report"] or {}).get("verdict"),
                         stderr=res["stderr"].strip(),
                         problems=check(case, res["exit"], res["stderr"], res["report"], base_verdict, rows, lay,
                                        base_log.rows))
        per.append(entry)
    summary = {}
    for cls in CLASSES:
        es = [e for e in per if e["class"] == cls]
        exits: dict[str, int] = {}
        for e in es:
            exits[str(e["exit"])] = exits.get(str(e["exit"]), 0) + 1
        summary[cls] = {
            "files": len(es), "exits": dict(sorted(exits.items())),
            "failed": sum(1 for e in es if e["problems"]),
            "tracebacks": sum(1 for e in es if "traceback" in e["problems"]),
            "hangs": sum(1 for e in es if e["hang"]),
            "max_seconds": max((e["seconds"] for e in es if e["seconds"] is not None), default=None),
            "max_rss_mib": max((e["maxrss_mib"] for e in es if e["maxrss_mib"] is not None), default=None),
            "max_peak_mib": max((e["peak_mib"] for e in es if e["peak_mib"] is not None), default=None),
        }
    return {"base": {"path": str(base), "bytes": lay.size, "chunks": len(lay.chunks), "rows": int(len(base_log.rows)),
                     "verdict": base_verdict},
            "idle_rss_mib": idle.get("maxrss_kib", 0) / 1024, "idle_peak_mib": _mib(idle.get("hwm_kib")),
            "hang_guard_s": timeout, "classes": summary, "real_logs": ratios,
            "files": per, "total": len(per), "failed": sum(1 for e in per if e["problems"])}


def _mib(kib: int | None) -> float | None:
    return None if kib is None else kib / 1024


def _table(res: dict[str, Any]) -> str:
    b = res["base"]

    def f(v: float | None, fmt: str) -> str:
        return "-" if v is None else fmt.format(v)

    lines = [f"base log: {b['rows']} rows in {b['chunks']} chunks, {b['bytes']} bytes, verdict {b['verdict']}; "
             f"a child that only imports the audit: peak {f(res['idle_peak_mib'], '{:.0f}')} MiB "
             f"(ru_maxrss {res['idle_rss_mib']:.0f} MiB, which counts this process's RSS at the fork)",
             f"{'class':<11} {'files':>5}  {'exit codes':<18} {'failed':>6} {'tracebacks':>10} {'hangs':>5} "
             f"{'max s':>7} {'peak MiB':>8} {'ru_maxrss MiB':>13}"]
    for cls, s in res["classes"].items():
        ex = ", ".join(f"{k}: {v}" for k, v in s["exits"].items())
        lines.append(f"{cls:<11} {s['files']:>5}  {ex:<18} {s['failed']:>6} {s['tracebacks']:>10} {s['hangs']:>5} "
                     f"{f(s['max_seconds'], '{:.3f}'):>7} {f(s['max_peak_mib'], '{:.0f}'):>8} "
                     f"{f(s['max_rss_mib'], '{:.0f}'):>13}")
    lines.append(f"total {res['total']} files, {res['failed']} not as expected")
    lines.append("real logs against the reader's limits (decompressed / file size; / the file's decompression budget; "
                 "the most a chunk expands; its declared size / what the ratio rule allows it):")
    for r in res["real_logs"]:
        lines.append(f"  {Path(r['path']).name}: {r['bytes']} bytes, {r['chunks']} chunks, {r['file_ratio']:.2f} x, "
                     f"{100 * r['budget_used']:.2f} % of the budget, worst chunk {r['worst_chunk_ratio']:.2f} x, "
                     f"{100 * r['worst_chunk_limit']:.1f} % of its limit"
                     + ("; DAMAGED" if r["damaged"] else f"; all {r['chunks_verified']} chunks verified"))
    for e in res["files"]:
        if e["problems"]:
            lines.append(f"  {e['name']}: {'; '.join(e['problems'])}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Build, audit and report; exit 1 if any file was not as expected."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, help="directory for the corpus (default: a temporary one, removed after)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--timeout", type=float, default=HANG_S, help=f"hang guard per file, s (default {HANG_S:g})")
    p.add_argument("--legit", type=Path, nargs="*", default=[], metavar="LOG.mcap",
                   help="real logs to measure against the reader's limits too (e.g. a 600 s rt-ctrl sim log)")
    a = p.parse_args(argv)
    for f in a.legit:
        if not f.is_file():
            print(f"damage_corpus: --legit {f}: not a file", file=sys.stderr)
            return 2
    tmp = None
    out = a.out
    if out is None:
        tmp = tempfile.mkdtemp(prefix="rtctrl-damage-")
        out = Path(tmp)
    try:
        res = run_corpus(out, a.timeout, a.legit)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps(res, indent=2) if a.json else _table(res))
    return 1 if res["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
