"""Telemetry wire format, MCAP sink and reader."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from mcap.writer import Writer

from telemetry import events, schema
from telemetry.mcap_read import LogError, read_log
from telemetry.mcap_sink import EVENT_TOPICS, EVENTS_TOPIC, TELEMETRY_TOPIC, McapSink

REPO = Path(__file__).resolve().parents[1]
CONFIG = '[run]\nduration = 1.0\nrate_hz = 1000.0\n\n[controller]\nkind = "nfppc"\n'


def make_rows(count: int, n: int, seed: int = 0) -> np.ndarray:
    """Rows with varied values, specials and flags."""
    rng = np.random.default_rng(seed)
    rows = schema.empty_rows(count, n)
    flat = rows.view(np.float64).reshape(count, -1)
    flat[:] = rng.normal(scale=3.0, size=flat.shape)
    rows["tick"] = np.arange(count)
    rows["t"] = rows["tick"] * 1e-3
    for name in ("lateness_ns", "compute_ns", "state_age_ns"):
        rows[name] = rng.integers(-(2**62), 2**62, size=count)
    rows["singular"] = rng.random((count, n)) < 0.3
    rows["shifting"] = rng.random((count, n)) < 0.5
    if count > 3:
        rows["q"][1, 0] = np.nan
        rows["dq"][2, -1] = np.inf
        rows["s"][3, 0] = -np.inf
        rows["eps"][0, 0] = -0.0
        rows["tau"][0, -1] = 5e-324
    return rows


def same_bits(a: np.ndarray, b: np.ndarray) -> None:
    """Rows equal bit for bit (NaN-safe)."""
    assert a.dtype == b.dtype
    np.testing.assert_array_equal(a.view(np.int64), b.view(np.int64))


def check_message(msg, row: np.void, n: int) -> None:
    """A decoded protobuf Telemetry message equals one row."""
    assert msg.n_joints == n
    assert msg.tick == int(row["tick"])
    for f in schema.FIELDS:
        got = getattr(msg, f.name)
        if f.proto == "bool":
            assert list(got) == [bool(x) for x in row[f.name]], f.name
        elif f.per_joint:
            np.testing.assert_array_equal(
                np.array(list(got), dtype=np.float64).view(np.int64),
                np.asarray(row[f.name]).view(np.int64),
                err_msg=f.name,
            )
        elif f.kind == "f8":
            assert np.float64(got).view(np.int64) == np.float64(row[f.name]).view(np.int64), f.name
        else:
            assert got == int(row[f.name]), f.name


# -- schema and codec ----------------------------------------------------------


def test_row_dtype_is_all_8_byte_columns() -> None:
    for n in (1, 2, 7):
        dt = schema.row_dtype(n)
        assert dt is schema.row_dtype(n)
        assert dt.names == schema.FIELD_NAMES
        assert dt.itemsize == 8 * (5 + 12 * n) == 8 * schema.row_width(n)
        rows = schema.empty_rows(3, n)
        assert rows.view(np.float64).reshape(3, -1).shape == (3, schema.row_width(n))
    with pytest.raises(ValueError):
        schema.row_dtype(0)


@pytest.mark.parametrize("n", [1, 2, 7])
def test_encoder_matches_protobuf(n: int) -> None:
    rows = make_rows(40, n, seed=n)
    buf, size = schema.encode_telemetry(rows)
    assert size == schema.telemetry_message_size(n)
    assert len(buf) == size * len(rows)
    cls = schema.telemetry_class()
    for k, row in enumerate(rows):
        msg = cls.FromString(buf[k * size : (k + 1) * size])
        check_message(msg, row, n)
        # protobuf re-serialises to the same message
        assert cls.FromString(msg.SerializeToString()) == msg
    # fast decode is exact
    same_bits(schema.decode_telemetry(buf, n), rows)


@pytest.mark.parametrize("n", [1, 2, 7])
def test_decoder_falls_back_to_protobuf(n: int) -> None:
    rows = make_rows(12, n, seed=10 + n)
    rows["t"][0] = 0.0  # proto3 omits zero scalars: a different layout
    buf, size = schema.encode_telemetry(rows)
    cls = schema.telemetry_class()
    msgs = [cls.FromString(buf[k * size : (k + 1) * size]).SerializeToString() for k in range(len(rows))]
    assert len(msgs[0]) != size
    # mix canonical protobuf encodings with our fixed layout
    mixed = [m if k % 2 else buf[k * size : (k + 1) * size] for k, m in enumerate(msgs)]
    same_bits(schema.decode_telemetry(mixed, n), rows)
    same_bits(schema.decode_telemetry(msgs, n), rows)


def test_decoder_rejects_wrong_joint_count() -> None:
    buf, _ = schema.encode_telemetry(make_rows(2, 3))
    with pytest.raises(ValueError):
        schema.decode_telemetry(buf, 2)
    with pytest.raises(ValueError):
        schema.decode_telemetry([b"\xff\xff\xff"], 2)


def test_encoder_rejects_foreign_arrays() -> None:
    with pytest.raises(TypeError):
        schema.encode_telemetry(np.zeros(3))


def test_event_round_trip() -> None:
    ev = events.Singularity(1.25, 1250, joint=1, s=0.5, omega=0.25, psi=1.0)
    msg = schema.event_class().FromString(schema.encode_event(ev))
    assert (msg.t, msg.kind, msg.joint, msg.detail, msg.tick) == (1.25, "singularity", 1, "s=0.5 omega=0.25 psi=1",
                                                                   1250)
    assert (msg.topic, msg.record) == ("", b"")  # the readable form only (MCAP's /events)
    assert schema.decode_event(schema.encode_event(ev)) == ev  # through the text
    typed = schema.event_class().FromString(schema.encode_event(ev, typed=True))
    assert typed.topic == "singularity" and events.decode(typed.topic, typed.record) == ev
    odd = events.Fault(0.5, 500, events.CAUSE_OTHER, "x " * 3 + "1/3 = 0.333333333333")
    assert schema.decode_event(schema.encode_event(odd, typed=True)) == odd  # the record, not the text
    with pytest.raises(ValueError):
        schema.decode_event(b"\xff\xff")


def test_docs_carry_the_proto_text() -> None:
    doc = (REPO / "docs" / "telemetry-format.md").read_text()
    assert schema.proto_source().strip() in doc
    for f in schema.FIELDS:
        assert f"`{f.name}`" in doc


# -- writing files -------------------------------------------------------------


def SHIFT(t: float, tick: int) -> events.Shift:  # noqa: N802 (a record maker)
    """The shift window record write_log puts after each batch."""
    return events.Shift(t, tick, joint=0, window=tick // 7, s=0.125 * tick, omega=2.5, start=True)


def write_log(path: Path, rows: np.ndarray, batches: int = 4, events: bool = True) -> None:
    """A log with rows in several flushed chunks and a few events."""
    n = rows.dtype["q"].shape[0]
    with McapSink(path, n, CONFIG, {"controller": "nfppc", "preset": "test"}) as sink:
        for part in np.array_split(rows, batches):
            sink.write_rows(part)
            if events and len(part):
                k = int(part["tick"][-1])
                sink.write_event(SHIFT(float(part["t"][-1]), k))
            sink.flush()


def classes_from_file_schema(data: bytes, name: str):
    """Message class built only from the schema bytes stored in the file."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(data)
    pool = descriptor_pool.DescriptorPool()
    for fdp in fds.file:
        pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def test_plain_mcap_reader_decodes_with_embedded_schema(tmp_path: Path) -> None:
    n = 2
    rows = make_rows(500, n)
    path = tmp_path / "run.mcap"
    write_log(path, rows)
    got_rows = []
    evs = []
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {TELEMETRY_TOPIC, EVENTS_TOPIC, *EVENT_TOPICS}
        for ch in topics.values():
            assert ch.message_encoding == "protobuf"
            sch = summary.schemas[ch.schema_id]
            assert sch.encoding == "protobuf"
        assert summary.schemas[topics[TELEMETRY_TOPIC].schema_id].name == "rtctrl.Telemetry"
        assert summary.schemas[topics[EVENTS_TOPIC].schema_id].name == "rtctrl.Event"
        assert summary.schemas[topics["/event/shift"].schema_id].name == "rtctrl.event.Shift"
        shifts = []
        for sch, ch, msg in reader.iter_messages():
            cls = classes_from_file_schema(sch.data, sch.name)  # by reflection, from the file's own schema
            decoded = cls.FromString(msg.data)
            if ch.topic == TELEMETRY_TOPIC:
                got_rows.append(decoded)
                assert msg.log_time == msg.publish_time == round(decoded.t * 1e9)
                assert msg.sequence == decoded.tick
            elif ch.topic == EVENTS_TOPIC:
                evs.append(decoded)
            elif ch.topic == "/event/shift":
                shifts.append({f.name: getattr(decoded, f.name) for f in decoded.DESCRIPTOR.fields})
                assert msg.sequence == decoded.tick
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert len(got_rows) == len(rows)
    for msg, row in zip(got_rows, rows, strict=True):
        check_message(msg, row, n)
    kinds = [e.kind for e in evs]
    assert kinds[0] == "log_start"
    assert kinds[1:] == ["shift_start"] * 4
    ticks = [int(p["tick"][-1]) for p in np.array_split(rows, 4)]
    assert [(s["t"], s["tick"], s["joint"], s["window"], s["s"], s["omega"]) for s in shifts] == [
        (k * 1e-3, k, 0, k // 7, 0.125 * k, 2.5) for k in ticks]
    assert meta["config"] == {"toml": CONFIG}
    assert meta["rtctrl"]["n_joints"] == "2"
    assert meta["rtctrl"]["controller"] == "nfppc"
    assert meta["rtctrl"]["format_version"] == schema.FORMAT_VERSION


@pytest.mark.parametrize("n", [1, 7])
def test_read_log_round_trip(tmp_path: Path, n: int) -> None:
    rows = make_rows(300, n, seed=3)
    path = tmp_path / "run.mcap"
    write_log(path, rows)
    log = read_log(path)
    assert not log.truncated
    assert log.n_joints == n
    same_bits(log.rows, rows)
    assert log.config_toml == CONFIG
    assert log.metadata["rtctrl"]["preset"] == "test"
    ticks = [int(p["tick"][-1]) for p in np.array_split(rows, 4)]
    assert log.events == [SHIFT(k * 1e-3, k) for k in ticks]
    assert log.integrity["event_source"] == "typed" and log.undecodable == {}
    assert log.message_count == 300 + 2 * (4 + 1)  # each event twice: its record and its /events copy


def test_sink_validates_input(tmp_path: Path) -> None:
    with McapSink(tmp_path / "v.mcap", 2, CONFIG) as sink:
        with pytest.raises(TypeError):
            sink.write_rows(schema.empty_rows(3, 3))
        bad = schema.empty_rows(2, 2)
        bad["t"][1] = np.nan
        with pytest.raises(ValueError):
            sink.write_rows(bad)
        bad["t"][1] = -1.0
        with pytest.raises(ValueError):
            sink.write_rows(bad)
        sink.write_rows(schema.empty_rows(0, 2))
    assert sink.closed
    sink.close()  # idempotent
    with pytest.raises(ValueError):
        sink.write_event(events.Note(0.0, 0, "late"))
    with McapSink(tmp_path / "w.mcap", 2, CONFIG) as sink:
        with pytest.raises(TypeError):
            sink.write_event(0.0, "overrun", -1, "", 0)  # records only
        with pytest.raises(ValueError):
            sink.write_event(events.Overrun(-1.0, 0))
    assert read_log(tmp_path / "v.mcap").rows.shape == (0,)


def test_sink_flushes_on_wall_time_without_close(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    rows = make_rows(50, 2)
    sink = McapSink(path, 2, CONFIG, flush_period_s=0.05)
    try:
        sink.write_rows(rows)  # then no more writes: the background flusher must act
        deadline = time.monotonic() + 5.0
        while True:
            snap = tmp_path / "snap.mcap"
            shutil.copyfile(path, snap)
            log = read_log(snap)
            if len(log.rows) == len(rows) or time.monotonic() > deadline:
                break
            time.sleep(0.02)
        assert log.truncated
        same_bits(log.rows, rows)
    finally:
        sink.close()


_CHILD = """
import sys, time
import numpy as np
from telemetry import McapSink, empty_rows
sink = McapSink(sys.argv[1], 2, "x = 1\\n", flush_period_s=0.05)
tick = 0
while True:
    rows = empty_rows(10, 2)
    rows["tick"] = np.arange(tick, tick + 10)
    rows["t"] = rows["tick"] * 1e-3
    rows["q"] = rows["t"][:, None]
    sink.write_rows(rows)
    tick += 10
    if tick == 500:
        print("ready", flush=True)
    time.sleep(0.001)
"""


def test_log_survives_sigkill(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path)], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.3)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    log = read_log(path)
    assert log.truncated
    assert len(log.rows) >= 500
    np.testing.assert_array_equal(log.rows["tick"], np.arange(len(log.rows)))
    np.testing.assert_array_equal(log.rows["q"][:, 1], log.rows["t"])


# -- truncated, damaged and foreign files ----------------------------------------


def test_truncated_file_recovers_a_prefix(tmp_path: Path) -> None:
    rows = make_rows(400, 2, seed=5)
    path = tmp_path / "full.mcap"
    write_log(path, rows, batches=8)
    data = path.read_bytes()
    full = read_log(path)
    assert not full.truncated
    counts, n_events = [], []
    cuts = sorted({int(len(data) * f) for f in np.linspace(0.15, 0.98, 23)} | {len(data) - 1})
    for cut in cuts:
        part = tmp_path / f"cut{cut}.mcap"
        part.write_bytes(data[:cut])
        log = read_log(part)
        assert log.truncated, cut
        assert log.truncation_detail
        assert log.config_toml == CONFIG
        same_bits(log.rows, rows[: len(log.rows)])
        assert log.events == full.events[:len(log.events)] and log.undecodable == {}  # typed records, a prefix
        counts.append(len(log.rows))
        n_events.append(len(log.events))
    assert counts == sorted(counts)
    assert 0 < counts[len(counts) // 2] < len(rows)
    assert counts[-1] == len(rows)  # only the final magic byte missing
    assert 0 < n_events[len(cuts) // 2] < len(full.events) == 8 and n_events[-1] == 8


def test_cut_before_first_chunk_is_an_empty_truncated_log(tmp_path: Path) -> None:
    path = tmp_path / "early.mcap"
    write_log(path, make_rows(10, 2), batches=1)
    data = path.read_bytes()
    with open(path, "rb") as fh:
        first_chunk = min(c.chunk_start_offset for c in make_reader(fh).get_summary().chunk_indexes)
    cut = tmp_path / "c.mcap"
    for k in (first_chunk, first_chunk + 50):
        cut.write_bytes(data[:k])
        log = read_log(cut)
        assert log.truncated and len(log.rows) == 0


def test_corrupt_chunk_loses_only_its_rows(tmp_path: Path) -> None:
    rows = make_rows(200, 2)
    path = tmp_path / "c.mcap"
    write_log(path, rows, batches=4)
    with open(path, "rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    target = chunks[2]  # chunk 0 holds the log_start event; chunk 2 the second batch of rows
    data = bytearray(path.read_bytes())
    data[target.chunk_start_offset + target.chunk_length // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    log = read_log(path)
    assert not log.truncated and log.damaged  # the file is whole; one chunk in it is not
    same_bits(log.rows, np.concatenate([rows[:50], rows[100:]]))  # reading went on after the chunk
    kinds = [d.kind for d in log.damage]
    assert kinds == ["chunk CRC", "data section CRC"], log.damage
    lost = log.damage[0]
    assert (lost.offset, lost.end) == (target.chunk_start_offset, target.chunk_start_offset + target.chunk_length)
    assert lost.chunks_lost == 1 and lost.rows_lost == 50 and lost.events_lost == 1  # its message indexes say so
    assert (lost.t_start, lost.t_end) == (0.05, 0.099) and log.rows_lost == 50 and log.rows_expected == 200
    assert "chunk CRC" in log.damage_detail and "50 rows" in log.damage_detail
    assert log.integrity["data_section_crc"] == "mismatch" and log.integrity["summary_crc"] == "ok"


def test_sink_writes_the_data_section_crc(tmp_path: Path) -> None:
    """The DataEnd record's CRC-32 covers every byte from the magic up to it (the mcap Writer writes 0)."""
    import zlib

    path = tmp_path / "crc.mcap"
    write_log(path, make_rows(100, 2))
    data = path.read_bytes()
    footer = data[-8 - 29:-8]
    assert footer[0] == 0x02
    ss = int.from_bytes(footer[9:17], "little")
    data_end = ss - 13
    assert data[data_end] == 0x0F and int.from_bytes(data[data_end + 1:data_end + 9], "little") == 4
    stored = int.from_bytes(data[data_end + 9:data_end + 13], "little")
    assert stored != 0 and stored == zlib.crc32(data[:data_end])
    log = read_log(path)
    assert log.integrity["data_section_crc"] == "ok" and log.integrity["summary_crc"] == "ok"
    assert log.integrity["chunks_verified"] >= 4 and not log.damage


@pytest.mark.parametrize(
    "content, words",
    [
        (b"", "empty"),
        (b"hello, this is not an mcap file at all" * 10, "not an MCAP"),
        (bytes(range(256)) * 4, "not an MCAP"),
        (b"\x89MCAP0\r\n", "damaged MCAP file"),
    ],
)
def test_unreadable_files_raise_log_error(tmp_path: Path, content: bytes, words: str) -> None:
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    with pytest.raises(LogError) as err:
        read_log(path)
    msg = str(err.value)
    assert words in msg and "\n" not in msg


def test_missing_file_raises_log_error(tmp_path: Path) -> None:
    with pytest.raises(LogError, match="cannot open"):
        read_log(tmp_path / "nope.mcap")


def test_foreign_mcap_raises_log_error(tmp_path: Path) -> None:
    import damage_corpus  # tools/: its foreign file (JSON poses), here on our topic name

    path = tmp_path / "foreign.mcap"
    path.write_bytes(damage_corpus._foreign_mcap("/telemetry"))
    with pytest.raises(LogError, match="not an rt-ctrl log") as err:
        read_log(path)
    assert "/telemetry" in str(err.value)


# -- independent validators ------------------------------------------------------


@pytest.fixture(scope="module")
def sample_logs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """A normal log, a 7-joint log and a log with no rows."""
    d = tmp_path_factory.mktemp("logs")
    paths = [d / "two.mcap", d / "seven.mcap", d / "empty.mcap"]
    write_log(paths[0], make_rows(600, 2), batches=5)
    write_log(paths[1], make_rows(100, 7), batches=2)
    with McapSink(paths[2], 2, CONFIG):
        pass
    return paths


def test_pymcap_cli_doctor_is_clean(sample_logs: list[Path]) -> None:
    exe = shutil.which("pymcap-cli")
    if exe is None:
        pytest.skip("pymcap-cli console script not installed (pip install pymcap-cli)")
    for path in sample_logs:
        res = subprocess.run(
            [exe, "doctor", "--format", "jsonl", str(path)], capture_output=True, text=True, timeout=120
        )
        lines = [json.loads(x) for x in res.stdout.splitlines() if x.startswith("{")]
        bad = [x for x in lines if x.get("type") == "finding" and x["severity"] in ("error", "warning")]
        summary = [x for x in lines if x.get("type") == "summary"]
        assert res.returncode == 0, res.stdout + res.stderr
        assert not bad, bad
        assert summary and summary[0]["errors"] == 0 and summary[0]["warnings"] == 0


def test_rerun_mcap_check_is_clean(sample_logs: list[Path], tmp_path: Path) -> None:
    exe = shutil.which("rerun")
    if exe is None:
        pytest.skip("rerun console script (rerun-sdk) not installed")
    # isolated config with analytics off before any other rerun command
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path / "cfg"), XDG_DATA_HOME=str(tmp_path / "data"))
    subprocess.run([exe, "analytics", "disable"], env=env, capture_output=True, timeout=60, check=True)
    for path in sample_logs:
        res = subprocess.run(
            [exe, "mcap", "check", str(path)], env=env, capture_output=True, text=True, timeout=120
        )
        assert res.returncode == 0, res.stdout + res.stderr
        rows = [
            ln.split() for ln in res.stdout.splitlines() if ln.strip().startswith(("ok", "warn", "error"))
        ]
        topics = {r[3]: r[0] for r in rows if len(r) >= 4}
        if path.name != "empty.mcap":
            assert topics.get(TELEMETRY_TOPIC) == "ok", res.stdout
        assert all(status == "ok" for status in topics.values()), res.stdout


# -- clocks: monotonic log times, the wall-clock start -----------------------------


def log_times_in_file_order(path: Path) -> list[tuple[int, int, int]]:
    """(channel_id, log_time, publish_time) of every message, in file order (chunks broken up)."""
    from mcap.records import Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    out = []
    with open(path, "rb") as fh:
        for rec in StreamReader(fh, emit_chunks=True).records:
            inner = breakup_chunk(rec) if isinstance(rec, Chunk) else [rec]
            out += [(m.channel_id, m.log_time, m.publish_time) for m in inner if isinstance(m, Message)]
    return out


def doctor(path: Path) -> tuple[list[dict], dict]:
    """`pymcap-cli doctor --strict-message-order` (out-of-order log times are errors): findings, summary."""
    exe = shutil.which("pymcap-cli")
    if exe is None:
        pytest.skip("pymcap-cli console script not installed (pip install pymcap-cli)")
    res = subprocess.run([exe, "doctor", "--strict-message-order", "--format", "jsonl", str(path)],
                         capture_output=True, text=True, timeout=120)
    lines = [json.loads(x) for x in res.stdout.splitlines() if x.startswith("{")]
    summary = [x for x in lines if x.get("type") == "summary"]
    assert res.returncode == 0, res.stdout + res.stderr
    assert summary, res.stdout
    return [x for x in lines if x.get("type") == "finding"], summary[0]


def test_sink_keeps_log_times_monotonic_and_events_at_their_rows(tmp_path: Path) -> None:
    path = tmp_path / "order.mcap"
    rows = make_rows(300, 2)
    with McapSink(path, 2, CONFIG) as sink:
        sink.write_event(events.Note(0.050, 50, "ahead", 1, "before its row is written"))  # as simulate() does
        sink.write_rows(rows[:100])  # ticks 0..99: the tick-50 event goes after row 50
        sink.write_event(events.Note(0.020, 20, "late", -1, "older than the rows written"))  # as the recorder may
        sink.write_event(events.Note(0.150, 150, "ahead", 0))
        sink.write_event(events.Note(0.400, 400, "past_the_end"))  # no row this late: written at close
        sink.write_rows(rows[100:])
    times = log_times_in_file_order(path)
    logs = [lt for _, lt, _ in times]
    assert logs == sorted(logs)
    assert all(pt <= lt for _, lt, pt in times)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        evs = [(m.log_time, m.publish_time, m.sequence) for _, ch, m in reader.iter_messages(log_time_order=False)
               if ch.topic == EVENTS_TOPIC]
        order = [m.sequence for _, ch, m in reader.iter_messages(log_time_order=False)]
    # log_start, then the events in file order: each held one right after its row, the late one
    # at the latest log time (row 99), its publish_time its own t
    assert evs == [(0, 0, 0), (50_000_000, 50_000_000, 50), (99_000_000, 20_000_000, 20),
                   (150_000_000, 150_000_000, 150), (400_000_000, 400_000_000, 400)]
    assert order[order.index(50) + 1: order.index(50) + 3] == [50, 50]  # row 50 then its event (record, copy)
    log = read_log(path)
    same_bits(log.rows, rows)
    assert [(e.kind, e.tick, e.t) for e in log.events] == [
        ("ahead", 50, 0.050), ("late", 20, 0.020), ("ahead", 150, 0.150), ("past_the_end", 400, 0.400)]
    assert log.wall_start_ns is None  # no clock record: None, as for logs from before it existed
    findings, summary = doctor(path)
    assert summary["errors"] == 0 and summary["warnings"] == 0, findings
    assert not [f for f in findings if f["code"] == "NON_MONOTONIC_LOG_TIME"]


def test_sim_log_is_clean_under_doctor_and_carries_the_wall_start(tmp_path: Path) -> None:
    """The real CLI: `rt-ctrl sim --preset paper-case2` (shift windows: events mid-block)."""
    out = tmp_path / "case2.mcap"
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    before = time.time_ns()
    res = subprocess.run([sys.executable, "-m", "rt_ctrl.cli", "sim", "--preset", "paper-case2", "--quiet",
                          "--out", str(out)], capture_output=True, text=True, timeout=120, env=env)
    after = time.time_ns()
    # the exit status follows the verdict (paper-case2's burst breaks the envelope: 1); the log is whole either way
    assert res.returncode in (0, 1) and out.exists(), res.stdout + res.stderr
    findings, summary = doctor(out)
    assert not [f for f in findings if f["code"] == "NON_MONOTONIC_LOG_TIME"], findings
    assert summary["errors"] == 0 and summary["warnings"] == 0, findings
    assert {f["code"] for f in findings} <= {"NO_ATTACHMENTS"}, findings
    times = log_times_in_file_order(out)
    logs = [lt for _, lt, _ in times]
    assert logs == sorted(logs)  # across all topics, in file order
    assert all(lt == pt for _, lt, pt in times)  # in a simulation every event reaches the sink in time
    with open(out, "rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    wall = int(meta["clock"]["wall_start_ns"])
    assert before < wall < after
    assert "time.time_ns()" in meta["clock"]["time_base"]
    log = read_log(out)
    assert log.wall_start_ns == wall
    assert {e.kind for e in log.events} >= {"shift_start", "shift_end"}
    assert all(isinstance(e, events.Event) for e in log.events) and log.integrity["event_source"] == "typed"
    assert np.array_equal(log.rows["t"], log.rows["tick"] * 1e-3)


def test_wall_start_from_an_injected_clock_through_a_fan_sink(tmp_path: Path) -> None:
    from rt_ctrl.config import load_config
    from rt_ctrl.sim import build, simulate
    from telemetry.sinks import FanSink

    path = tmp_path / "fan.mcap"
    run = build(load_config("paper-case1", duration=0.2))
    with McapSink(path, 2, CONFIG) as sink:
        simulate(run, FanSink([sink]), wall_clock=lambda: 1_765_000_000_123_456_789)
        sink.set_wall_start_ns(5)  # the first call wins: one `clock` record
    log = read_log(path)
    assert log.wall_start_ns == 1_765_000_000_123_456_789
    assert len(log.rows) == 200
    findings, summary = doctor(path)
    assert summary["errors"] == 0 and summary["warnings"] == 0, findings


def test_recorder_turns_the_clock_record_into_metadata(tmp_path: Path) -> None:
    import io

    from telemetry.recorder import Recorder
    from telemetry.ring import ShmRing

    path = tmp_path / "rec.mcap"
    rows = make_rows(40, 2)
    with ShmRing.create(2, 64) as ring:
        ring.put_event(events.Clock(0.0, 0, 1_765_000_000_987_654_321))
        for r in rows:
            ring.push(r)
        ring.put_event(events.Overrun(0.010, 10, skipped_to=12, skipped_total=1))
        ring.mark_closed()
        rec = Recorder(ShmRing.attach(ring.name), [McapSink(path, 2, CONFIG)], poll_s=0.001, log=io.StringIO())
        assert rec.run() == "closed"
        rec.ring.close()
    assert rec.sink_errors == 0
    log = read_log(path)
    assert log.wall_start_ns == 1_765_000_000_987_654_321
    assert log.events[0] == events.Overrun(0.010, 10, skipped_to=12, skipped_total=1)
    assert [e.kind for e in log.events] == ["overrun", "telemetry_drop"]  # the clock record is not logged
    logs = [lt for _, lt, _ in log_times_in_file_order(path)]
    assert logs == sorted(logs)


# -- typed events and logs written before them ----------------------------------------

# Records whose text renders every field exactly (6 significant digits), so the text gives them back.
RECORDS = [
    events.Shift(0.05, 50, joint=1, window=2, s=0.125, omega=0.5, start=True),
    events.Singularity(0.06, 60, joint=0, s=-0.25, omega=0.75, psi=1.5, start=True),
    events.Shift(0.07, 70, joint=1, window=2, s=0.0625, omega=0.5, start=False),
    events.Divergence(0.08, 80, joint=1, reason="ratio", value=3.5, limit=3.0, ticks=12, duration_ms=12.0),
    events.Overrun(0.09, 90, skipped_to=93, skipped_total=3),
    events.Fault(0.095, 95, events.CAUSE_BUS, "bus error: send failed (ENOBUFS)"),
    events.BusCounters.of(0.099, 99, {"accepted": 99, "seq_gaps": 1, "corrupt": 2, "stale": 4}, bus_errors=1),
    events.LoopSummary(0.099, 99, overruns=1, skipped=3, stalls=0, no_new_state=2, ticks=100),
    events.TelemetryDrop(0.099, 99, dropped_rows=0, dropped_events=0),
]


def write_old_log(path: Path, rows: np.ndarray, evs: list[events.Event]) -> None:
    """A log as rt-ctrl wrote it before typed events, with the mcap library alone: /telemetry and /events only,
    the old rtctrl.Event schema (five fields), each event as (t, kind, joint, detail, tick) text."""
    fdp = descriptor_pb2.FileDescriptorProto()
    fdp.CopyFrom(schema.file_descriptor_proto())
    old = next(m for m in fdp.message_type if m.name == "Event")
    del old.field[5:]  # topic and record came with typed events
    fds = descriptor_pb2.FileDescriptorSet(file=[fdp]).SerializeToString()
    ev_cls = classes_from_file_schema(fds, "rtctrl.Event")
    buf, size = schema.encode_telemetry(rows)
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(library="rt-ctrl/0.9")
        tel = w.register_channel(TELEMETRY_TOPIC, "protobuf", w.register_schema("rtctrl.Telemetry", "protobuf", fds))
        evc = w.register_channel(EVENTS_TOPIC, "protobuf", w.register_schema("rtctrl.Event", "protobuf", fds))
        w.add_metadata("config", {"toml": CONFIG})
        w.add_metadata("rtctrl", {"version": "0.9", "format_version": "1", "n_joints": "2", "time": "tick"})
        w.add_message(evc, 0, ev_cls(t=0.0, kind="log_start", joint=-1, detail="rt-ctrl 0.9").SerializeToString(), 0)
        pending = sorted(evs, key=lambda e: e.tick)
        for k, row in enumerate(rows):
            stamp = round(float(row["t"]) * 1e9)
            w.add_message(tel, stamp, buf[k * size:(k + 1) * size], stamp, k)
            while pending and pending[0].tick <= int(row["tick"]):
                e = pending.pop(0)
                msg = ev_cls(t=e.t, kind=e.kind, joint=e.joint, detail=e.detail, tick=e.tick)
                w.add_message(evc, stamp, msg.SerializeToString(), round(e.t * 1e9), e.tick)
        w.finish()


def test_an_old_log_reads_back_to_the_records_of_its_text(tmp_path: Path) -> None:
    rows = make_rows(100, 2, seed=9)
    old, new = tmp_path / "old.mcap", tmp_path / "new.mcap"
    write_old_log(old, rows, RECORDS)
    with McapSink(new, 2, CONFIG) as sink:
        for e in RECORDS:
            sink.write_event(e)
        sink.write_rows(rows)
    a, b = read_log(old), read_log(new)
    same_bits(a.rows, rows)
    same_bits(b.rows, rows)
    assert a.integrity["event_source"] == "text" and b.integrity["event_source"] == "typed"
    assert a.events == [events.from_text(e.t, e.tick, e.kind, e.joint, e.detail) for e in RECORDS]
    assert a.events == RECORDS == b.events  # these records' text holds every field
    assert a.integrity["log_start_events"] == b.integrity["log_start_events"] == 1
    assert a.undecodable == b.undecodable == {} and a.extra_topics == b.extra_topics == {}


def test_event_messages_that_do_not_decode_are_counted(tmp_path: Path) -> None:
    """A typed message that does not parse, one on a topic this version does not know, one under the wrong schema,
    none with an /events copy: counted by topic and said in damage_detail, each a lost record (the log is damaged);
    the others read. (With their copies: tests/test_mcap_damage.py.)"""
    path = tmp_path / "bad_events.mcap"
    good = events.Overrun(0.001, 1, skipped_to=3, skipped_total=2)
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(library="rt-ctrl/test")
        tel = w.register_channel(TELEMETRY_TOPIC, "protobuf",
                                 w.register_schema("rtctrl.Telemetry", "protobuf", schema.file_descriptor_set()))

        def typed(topic: str, cls: type[events.Event]) -> int:
            sid = w.register_schema(events.schema_name(cls), "protobuf", events.file_descriptor_set(cls))
            return w.register_channel(topic, "protobuf", sid)

        over, shift = typed("/event/overrun", events.Overrun), typed("/event/shift", events.Shift)
        future, wrong = typed("/event/from_the_future", events.Note), typed("/event/fault", events.Shift)
        buf, _ = schema.encode_telemetry(make_rows(1, 2))
        w.add_message(tel, 0, buf, 0, 0)
        w.add_message(shift, 0, b"\xff\xff\xff", 0, 0)
        w.add_message(over, 0, events.encode(good), 0, 0)
        w.add_message(future, 0, events.encode(events.Note(0.0, 0, "x")), 0, 0)
        w.add_message(wrong, 0, events.encode(events.Shift(0.0, 0)), 0, 0)
        w.finish()
    log = read_log(path)
    assert log.events == [good]
    assert log.undecodable == {"/event/shift": 1, "/event/from_the_future": 1, "/event/fault": 1}
    assert "3 event messages do not decode" in log.damage_detail and "3 lost (no /events copy)" in log.damage_detail
    assert log.damaged and [d.kind for d in log.damage] == ["event record"] * 3 and log.from_copy == {}
    assert log.integrity["undecodable_events"] == 3


def test_docs_carry_every_event_schema() -> None:
    doc = (REPO / "docs" / "telemetry-format.md").read_text()
    for cls in events.RECORDS:
        assert events.proto_source(cls) in doc, cls.__name__
