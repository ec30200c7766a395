"""Damaged MCAP logs: the corpus of tools/damage_corpus.py (about 80 files from one real 2 s sim log).

Truncations, one-byte flips in every part of the file, zstd and lz4 bombs, files of up to 1000 bomb
chunks (alone and between the intact chunks), foreign files and special files. Every case: no
traceback, exit 0/1/2 with one line on stderr for 2, and the rows it must give (a cut keeps a
prefix, a flip in a chunk loses that chunk's rows and no other, a flip elsewhere loses none, good
chunks between bombs are read). Most cases run in-process; the peak memory of the bombs is measured
in a child process, and a handful go through the `rt-ctrl` command line with a 60 s timeout as the
hang guard.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import damage_corpus as dc
import numpy as np
import pytest
from _procs import REPO, run_cli

from telemetry import audit, events, schema
from telemetry.mcap_read import (
    BUDGET_FLOOR,
    BUDGET_RATIO,
    MAX_CHUNK_BYTES,
    LogError,
    decompression_budget,
    read_log,
)
from telemetry.mcap_sink import EVENTS_TOPIC, McapSink

HANG_S = 60.0  # the hang guard of every child process: they take about a second, so only a hang reaches it


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    d = tmp_path_factory.mktemp("damage")
    base = dc.make_base(d / "base.mcap")
    cases, lay = dc.build_corpus(base, d / "corpus")
    log = read_log(base)
    return {"dir": d, "base": base, "log": log, "report": audit.audit_log(log), "cases": {c.name: c for c in cases},
            "layout": lay}


def in_process(path: Path) -> tuple[int, str, dict[str, Any] | None, np.ndarray | None]:
    """audit.run(path, json_out=True) as `rt-ctrl audit PATH --json` runs it: exit code, stderr, report, rows."""
    o, e = io.StringIO(), io.StringIO()
    code = audit.run(path, json_out=True, stdout=o, stderr=e)
    rep = json.loads(o.getvalue())
    if rep.get("verdict") == "unreadable":
        return code, e.getvalue(), None, None
    return code, e.getvalue(), rep, read_log(path).rows


def check_class(corpus: dict[str, Any], cls: str) -> dict[str, tuple]:
    """Audit every case of a class in-process; assert each is as expected; return the results by name."""
    out, bad = {}, {}
    for name, case in corpus["cases"].items():
        if case.cls != cls:
            continue
        code, err, rep, rows = in_process(case.path)
        problems = dc.check(case, code, err, rep, corpus["report"]["verdict"], rows, corpus["layout"],
                            corpus["log"].rows)
        if problems:
            bad[name] = problems
        out[name] = (code, err, rep, rows)
    assert not bad, bad
    assert out
    return out


def test_the_base_log_is_whole_and_held(corpus: dict[str, Any]) -> None:
    log, lay = corpus["log"], corpus["layout"]
    assert corpus["report"]["verdict"] == "held" and len(log.rows) == 2000
    assert log.integrity["data_section_crc"] == "ok" and log.integrity["summary_crc"] == "ok"
    assert log.integrity["chunks_verified"] == len(lay.chunks) >= 8 and not log.damage
    assert sum(len(c.ticks) for c in lay.chunks) == 2000 and len(lay.chunks[0].ticks) == 0  # chunk 0: log_start
    assert len(corpus["cases"]) >= 60 and {c.cls for c in corpus["cases"].values()} == set(dc.CLASSES)


def test_truncations_keep_a_prefix(corpus: dict[str, Any]) -> None:
    res = check_class(corpus, "truncation")
    kept = [len(rows) for code, _, rep, rows in res.values() if rows is not None]
    assert len(kept) >= 10 and min(kept) < 1000 and max(kept) == 2000
    code, err, rep, _ = res["t_half"]
    assert code == 0 and err == "" and rep["truncated"] and not rep["damaged"]
    assert rep["recovery"]["detail"].startswith("the file ends inside")
    assert rep["expected_duration_s"] == 2.0 and 0.5 < rep["short_by_s"] < 1.5  # the audit says how much is missing
    assert any(w.startswith("log shorter than the run") and "(the file is cut)" in w for w in rep["warnings"])
    _, _, rep, rows = res["t_in_summary"]  # the data section is whole: every row, the truncation still said
    assert len(rows) == 2000 and rep["truncated"] and "the data section is complete" in rep["recovery"]["detail"]
    assert rep["short_by_s"] == 0.0
    assert "no telemetry rows" in res["t_in_chunk1"][1] and res["t_in_chunk1"][1].count("\n") == 1


def test_a_flip_loses_only_the_chunk_it_hit(corpus: dict[str, Any]) -> None:
    res = check_class(corpus, "flip")
    lay = corpus["layout"]
    for i, c in enumerate(lay.chunks):
        code, err, rep, rows = res[f"f_chunk{i}"]
        assert code == 2 and rep["verdict"] == "damaged" and rep["recovered_verdict"] == "held"
        assert len(rows) == 2000 - len(c.ticks)
        lost = rep["recovery"]["damage"][0]
        assert (lost["offset"], lost["end"]) == (c.offset, c.offset + c.length)
        if len(c.ticks):  # the time range lost is the chunk's own
            assert lost["t_start"] == pytest.approx(c.ticks[0] * 1e-3) and lost["t_end"] == pytest.approx(
                c.ticks[-1] * 1e-3)
        assert err.startswith("rt-ctrl audit: ") and ": damaged: 1 chunk lost (" in err and err.count("\n") == 1
    # the damaged length or opcode of a chunk: reading resynchronises on the next chunk whose CRC verifies
    for name in ("f_chunk_length", "f_chunk_opcode"):
        rep = res[name][2]
        lost = [d for d in rep["recovery"]["damage"] if d["chunks_lost"]]
        nxt = lay.chunks[corpus["cases"][name].chunk + 1]
        assert lost[0]["kind"] == "damaged record" and lost[0]["end"] == nxt.offset


def test_one_byte_in_the_config_is_caught_by_the_data_section_crc(corpus: dict[str, Any]) -> None:
    """t_f = 2.0 becomes t_f = 0.0: the checks alone would call the run violated; the CRC says damaged."""
    code, err, rep, rows = in_process(corpus["cases"]["f_config_t_f"].path)
    assert code == 2 and rep["verdict"] == "damaged" and len(rows) == 2000
    assert rep["recovered_verdict"] == "violated" and any(p.startswith("tracking:") for p in rep["problems"])
    assert rep["verdict_detail"].startswith("data section CRC mismatch (covers the header, the config, rtctrl")
    assert f"all {len(corpus['layout'].chunks)} chunks" in rep["verdict_detail"]
    note = rep["recovery"]["damage"][0]["note"]
    assert "every chunk passed its own CRC" in note and "the config" in note
    assert err == f"rt-ctrl audit: {corpus['cases']['f_config_t_f'].path}: damaged: {rep['verdict_detail']}\n"
    integ = rep["recovery"]["integrity"]
    assert integ["data_section_crc"] == "mismatch" and integ["summary_crc"] == "ok" and integ["chunks_lost"] == 0


def test_damage_outside_the_data_section_keeps_the_verdict(corpus: dict[str, Any]) -> None:
    for name in ("f_summary_statistics", "f_summary_chunk_index", "f_summary_offsets", "f_footer_crc",
                 "f_magic_closing"):
        code, err, rep, rows = in_process(corpus["cases"][name].path)
        assert code == 0 and err == "" and rep["verdict"] == "held" and len(rows) == 2000, name
        assert rep["recovery"]["integrity"]["data_section_crc"] == "ok", name
        assert any(w.startswith("summary: ") for w in rep["warnings"]), (name, rep["warnings"])


def test_a_bomb_is_refused_or_stopped_at_its_declared_size(corpus: dict[str, Any]) -> None:
    res = check_class(corpus, "bomb")
    lost = {n: r[2]["recovery"]["damage"][0] for n, r in res.items() if r[2] is not None}
    assert lost["b_zstd_above_cap"]["kind"] == "size cap" and "64 MiB cap" in lost["b_zstd_above_cap"]["detail"]
    assert "past the declared" in lost["b_zstd_declared"]["detail"]
    # 64 MiB from a 32 KB chunk is more than telemetry compresses: refused before any decompression
    assert lost["b_zstd_at_cap"]["kind"] == "size ratio" and "not decompressed" in lost["b_zstd_at_cap"]["detail"]
    room = corpus["layout"].chunks[2].length - len(dc.chunk_record("zstd", b"", 0))
    assert f"past the declared {dc.at_ratio(room)} bytes" in lost["b_zstd_at_ratio"]["detail"]
    assert "memory" in lost["b_zstd_window"]["detail"]  # the decompressor refuses a 2 GiB window
    assert "1 chunk lost (decompression" in res["b_zstd_alone"][1]
    assert "1 chunk lost (decompression" in res["b_zstd_alone_at_cap"][1]  # padded to declare the cap: stopped there


def test_many_bombs_spend_the_files_budget_and_no_more(corpus: dict[str, Any]) -> None:
    """Bomb chunks by the thousand: refused by the ratio rule, or decompressed until the file's budget is
    spent; the chunks after that are counted, never decompressed, and good chunks between bombs are read."""
    res = check_class(corpus, "multibomb")
    cases, lay, rows = corpus["cases"], corpus["layout"], corpus["log"].rows
    for name in ("m_zstd_100", "m_zstd_1000"):  # the reviewer's file: 2 KB frames declaring 64 MiB each
        log = read_log(cases[name].path)
        assert {d.kind for d in log.damage} == {"size ratio"} and log.chunks_lost == int(name.split("_")[-1])
        assert log.integrity["decompressed_bytes"] < 65536  # chunk 0 only: no bomb was decompressed
    for name in ("m_zstd_1000_at_ratio", "m_lz4_1000_at_ratio", "m_zstd_40_padded", "m_mix_budget"):
        log = read_log(cases[name].path)
        budget = decompression_budget(log.file_size)
        assert budget == max(BUDGET_FLOOR, 64 * log.file_size)
        assert log.integrity["decompression_budget"] == budget
        assert budget - MAX_CHUNK_BYTES < log.integrity["decompressed_bytes"] <= budget, name
        spent = [d for d in log.damage if d.kind == "decompression budget"]
        assert len(spent) == 1 and spent[0].chunks_lost > 0, name  # one Damage for the chunks after the budget
        assert "decompression budget of this file spent" in spent[0].detail
        assert f"decompression budget of this file spent at offset {spent[0].offset}" in log.damage_detail
        after = [d for d in log.damage if d.offset >= spent[0].offset and d is not spent[0]]
        assert not after, (name, after[:2])  # every chunk after it is in it: none was decompressed
    assert read_log(cases["m_zstd_40_padded"].path).integrity["decompression_budget"] > BUDGET_FLOOR
    # every good chunk between 900 bombs is read: all the rows, as written
    code, err, rep, got = res["m_mix"]
    np.testing.assert_array_equal(got.view(np.int64), rows.view(np.int64))
    assert rep["recovery"]["chunks_lost"] == 900 and rep["recovered_verdict"] == "held"
    assert rep["recovery"]["integrity"]["chunks_verified"] == len(lay.chunks)
    # the budget spent after chunk 5: chunks 0-5 read, chunks 6-9 counted lost with their rows, not decompressed
    log = read_log(cases["m_mix_budget"].path)
    np.testing.assert_array_equal(log.rows.view(np.int64), rows[:cases["m_mix_budget"].keep].view(np.int64))
    spent = next(d for d in log.damage if d.kind == "decompression budget")
    assert spent.rows_lost == sum(len(c.ticks) for c in lay.chunks[6:])  # from the chunks' message indexes
    assert log.integrity["chunks_verified"] == 6


def test_a_thousand_bomb_chunks_in_one_child(corpus: dict[str, Any]) -> None:
    """The files of many bombs audited in one child process, inside the hang guard, well under 1 GiB."""
    names = ["m_zstd_1000", "m_zstd_1000_at_ratio", "m_lz4_1000_at_ratio", "m_zstd_40_padded", "m_mix",
             "m_mix_budget"]
    got = dc.audit_in_child([corpus["cases"][n].path for n in names], timeout=HANG_S)
    assert not got.get("hang") and not got.get("crash"), got
    assert [r["exit"] for r in got["results"]] == [2] * len(names)
    for name, r in zip(names, got["results"]):
        assert "Traceback" not in r["stderr"] and r["stderr"].count("\n") == 1, (name, r["stderr"][:300])
    assert "decompression budget of this file spent" in got["results"][1]["stderr"]
    assert got["results"][4]["report"]["ticks"] == 2000  # m_mix: every row
    assert got["hwm_kib"] is not None and got["hwm_kib"] <= 512 * 1024  # VmHWM: Linux has it


@pytest.mark.parametrize("kind", ["paper-case1", "at-rest", "zeros-7"])
def test_real_logs_are_far_inside_the_ratio_rule_and_the_budget(tmp_path: Path, kind: str) -> None:
    """A 20 s sim log, one of an arm at rest (every value 0, the most compressible a sim writes), and 20 000
    all-zero rows of 7 joints through McapSink (wider rows compress more): nothing refused, their chunks and
    the whole file well inside the limits (tools/damage_corpus.py --legit measures 600 s logs)."""
    p = tmp_path / f"{kind}.mcap"
    if kind == "at-rest":
        dc.make_base(p, 20.0, dc.AT_REST, "pd")
    elif kind == "zeros-7":
        rows = schema.empty_rows(20000, 7)
        rows["tick"] = np.arange(20000)
        rows["t"] = rows["tick"] * 1e-3
        with McapSink(p, 7, "[run]\nrate_hz = 1000.0\n", fsync=False) as sink:
            for k in range(0, 20000, 1000):
                sink.write_rows(rows[k:k + 1000])
    else:
        dc.make_base(p, 20.0)
    log = read_log(p)
    assert not log.damage and len(log.rows) == 20000
    assert log.integrity["chunks_verified"] == len(dc.layout(p).chunks) >= 80
    r = dc.compression(p)
    assert r["decompressed"] == log.integrity["decompressed_bytes"]
    # the ratio rule and the budget with room to spare, the budget's floor aside (a long log of the same rows
    # has the same file ratio): 2.1 x, 7.9 x and 17.7 x the file, 2.7 x, 16 x and 36 x the worst chunk
    assert r["worst_chunk_limit"] < 0.2 and r["file_ratio"] < BUDGET_RATIO / 3
    assert r["worst_chunk_ratio"] > {"paper-case1": 2, "at-rest": 10, "zeros-7": 25}[kind]


def test_foreign_and_special_files_are_refused_in_one_line(corpus: dict[str, Any]) -> None:
    res = check_class(corpus, "foreign")
    assert "is a FIFO, not a regular file" in res["x_fifo"][1]
    assert "is a character device" in res["x_dev_zero"][1]
    for name in ("x_fifo", "x_dev_zero", "x_directory"):
        with pytest.raises(LogError):
            read_log(corpus["cases"][name].path)


def test_the_command_line_never_blocks_or_traces_back(corpus: dict[str, Any], tmp_path: Path) -> None:
    cases = corpus["cases"]
    runs = [
        (["audit", cases["x_fifo"].path], 2, "FIFO"),
        (["audit", cases["x_dev_zero"].path, "--json"], 2, "character device"),
        (["audit", cases["x_directory"].path], 2, "directory"),
        (["audit", cases["b_zstd_at_ratio"].path], 2, "damaged: 1 chunk lost (decompression"),
        (["audit", cases["m_zstd_1000_at_ratio"].path], 2, "decompression budget of this file spent"),
        (["audit", cases["f_chunk3"].path, "--json"], 2, "damaged: 1 chunk lost"),
        (["audit", cases["t_half"].path], 0, ""),
        (["replay", cases["x_fifo"].path, "--rrd", tmp_path / "fifo.rrd"], 2, "FIFO"),
        (["replay", cases["x_dev_zero"].path, "--rrd", tmp_path / "zero.rrd"], 2, "character device"),
    ]
    for args, code, words in runs:
        r = run_cli(args, REPO, timeout=HANG_S)
        assert r.returncode == code, (args, r.stdout[-500:], r.stderr)
        assert "Traceback" not in r.stderr, (args, r.stderr)
        if words:
            assert r.stderr.count("\n") == 1 and words in r.stderr, (args, r.stderr)
    assert not (tmp_path / "fifo.rrd").exists() and not (tmp_path / "zero.rrd").exists()


def test_a_damaged_length_without_a_summary_is_counted_from_the_tick_gap(corpus: dict[str, Any],
                                                                           tmp_path: Path) -> None:
    """A chunk's length field damaged in a file that is also cut: no summary, no message index to count with."""
    lay, data = corpus["layout"], corpus["base"].read_bytes()
    c = lay.chunks[4]
    d = bytearray(data[:lay.chunks[-2].offset])  # cut before the last two chunks
    d[c.offset + 3] ^= 0x01
    p = tmp_path / "len_cut.mcap"
    p.write_bytes(bytes(d))
    log = read_log(p)
    lost = [x for x in log.damage if x.chunks_lost]
    keep = np.concatenate([x.ticks for x in lay.chunks[:-2] if x is not c])
    np.testing.assert_array_equal(log.rows["tick"], keep)
    assert log.truncated and log.damaged and len(lost) == 1 and lost[0].kind == "damaged record"
    assert lost[0].rows_lost == len(c.ticks) and lost[0].end == lay.chunks[5].offset
    assert lost[0].t_start == pytest.approx((c.ticks[0] - 1) * 1e-3)  # the rows around the gap bound it


def test_lost_channel_records_fall_back_to_the_sinks_ids(corpus: dict[str, Any], tmp_path: Path) -> None:
    """Chunk 0 (schemas, channels) damaged and no summary: the rows still decode, on McapSink's channel ids."""
    lay, data = corpus["layout"], corpus["base"].read_bytes()
    c0 = lay.chunks[0]
    d = bytearray(data[:lay.data_end])
    d[c0.records_offset + 10] ^= 0x10
    p = tmp_path / "no_channels.mcap"
    p.write_bytes(bytes(d))
    log = read_log(p)
    assert log.integrity["channels_assumed"] is True and len(log.rows) == 2000
    np.testing.assert_array_equal(log.rows.view(np.int64), corpus["log"].rows.view(np.int64))


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_other_compressions_read_back_and_lose_only_the_damaged_chunk(corpus: dict[str, Any], tmp_path: Path,
                                                                       compression: str) -> None:
    rows = corpus["log"].rows
    p = tmp_path / f"{compression}.mcap"
    with McapSink(p, 2, corpus["log"].config_toml, compression=compression, fsync=False,
                  chunk_size=1 << 20) as sink:  # one chunk per flush
        for k in range(0, len(rows), 500):
            sink.write_rows(rows[k:k + 500])
            sink.flush()
    log = read_log(p)
    assert not log.damage and log.integrity["chunks_verified"] == 5
    np.testing.assert_array_equal(log.rows.view(np.int64), rows.view(np.int64))
    lay = dc.layout(p)
    c = lay.chunks[2]
    data = bytearray(p.read_bytes())
    data[c.records_offset + 200] ^= 0x04
    p.write_bytes(bytes(data))
    log = read_log(p)
    np.testing.assert_array_equal(log.rows["tick"], np.concatenate([rows["tick"][:500], rows["tick"][1000:]]))
    assert [d.kind for d in log.damage][-1] == "data section CRC" and log.damage[0].rows_lost == 500


# -- typed event messages that do not decode ---------------------------------------------


def rewrite(src: Path, dst: Path, data_of: Any) -> None:
    """Write src again, record by record in file order, with the mcap Writer (McapSink's CRCs); each message's data is
    data_of(topic, index on its topic, data): bytes, or None to leave the message out."""
    from mcap.records import Channel, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer

    schema_ids: dict[int, int] = {}
    channels: dict[int, tuple[int, str]] = {}
    seen: dict[str, int] = {}
    with open(src, "rb") as fh, open(dst, "wb") as out:
        w = Writer(out, chunk_size=64 * 1024, enable_data_crcs=True)
        for rec in StreamReader(fh).records:
            if isinstance(rec, Header):
                w.start(rec.profile, rec.library)
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, rec.metadata)
            elif isinstance(rec, Schema):
                schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                cid = w.register_channel(rec.topic, rec.message_encoding, schema_ids[rec.schema_id], rec.metadata)
                channels[rec.id] = (cid, rec.topic)
            elif isinstance(rec, Message):
                cid, topic = channels[rec.channel_id]
                k = seen[topic] = seen.get(topic, -1) + 1
                data = data_of(topic, k, rec.data)
                if data is not None:
                    w.add_message(cid, rec.log_time, data, rec.publish_time, rec.sequence)
        w.finish()


@pytest.fixture(scope="module")
def faulted(corpus: dict[str, Any], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, events.Fault]:
    """A McapSink log of the base run's rows with a Fault record at t = 1 s (and a shift record on either side)."""
    log, d = corpus["log"], tmp_path_factory.mktemp("faulted")
    rows, n = log.rows, log.n_joints
    fault = events.Fault(1.0, 1000, events.CAUSE_STATE_TIMEOUT, "state timeout: no new state for 5 ms")
    path = d / "faulted.mcap"
    with McapSink(path, n, log.config_toml, {k: log.info[k] for k in ("controller", "source", "mode")},
                  fsync=False) as sink:
        sink.write_rows(rows[:1000])
        sink.write_event(events.Shift(0.999, 999, joint=0, window=0, s=0.1, omega=0.2, start=True))
        sink.write_event(fault)
        sink.write_event(events.Shift(1.0, 1000, joint=0, window=0, s=0.1, omega=0.2, start=False))
        sink.write_rows(rows[1000:])
    return path, fault


def garbage_fault(topic: str, k: int, data: bytes) -> bytes:
    """The /event/fault message as bytes that do not parse as rtctrl.event.Fault."""
    return b"\xff\xff\xff" if topic == events.topic(events.Fault) else data


def test_an_undecodable_typed_event_is_read_from_its_events_copy(faulted: tuple[Path, events.Fault],
                                                                 tmp_path: Path) -> None:
    """The /event/fault message does not decode: the Fault comes from its /events copy, in its place among the
    records; the verdict is the intact log's (violated, exit 1), and the audit says so in a warning."""
    path, fault = faulted
    whole = read_log(path)
    assert fault in whole.events and not whole.damaged and whole.undecodable == {}
    p = tmp_path / "bad_fault.mcap"
    rewrite(path, p, garbage_fault)
    log = read_log(p)
    assert log.undecodable == {"/event/fault": 1} and log.from_copy == {"/event/fault": 1} and not log.damaged
    copy = events.from_text(fault.t, fault.tick, fault.kind, fault.joint, fault.detail)
    assert log.events == [copy if e == fault else e for e in whole.events] and copy == fault  # this text holds it all
    assert "read from its /events copy" in log.damage_detail
    code, err, rep, _ = in_process(p)
    want = audit.audit(path)
    assert want["verdict"] == "violated" and code == want["exit_code"] == audit.EXIT_VIOLATED and not err
    assert rep is not None and rep["verdict"] == "violated" and rep["faults"] == want["faults"]
    assert "1 /event/fault message(s) did not decode: read from their /events copy" in rep["warnings"]
    assert [w for w in rep["warnings"] if w not in want["warnings"]] == [
        "1 /event/fault message(s) did not decode: read from their /events copy"]


@pytest.mark.parametrize("copy", ["left out", "another record's"])
def test_an_undecodable_typed_event_without_its_copy_is_damage(faulted: tuple[Path, events.Fault], tmp_path: Path,
                                                               copy: str) -> None:
    """The /event/fault message does not decode and has no /events copy (left out, or the one after it is another
    record's): the record is lost, so the log is damaged (exit 2) whatever the rest says."""
    path, fault = faulted
    whole = read_log(path)
    copy_k = whole.events.index(fault) + 1  # its /events message: the log's LogStart first, then the records
    other = schema.encode_event(events.Note(fault.t, fault.tick, "note", -1, "not the fault"))

    def data_of(topic: str, k: int, data: bytes) -> bytes | None:
        if topic == EVENTS_TOPIC and k == copy_k:
            return None if copy == "left out" else other
        return garbage_fault(topic, k, data)

    p = tmp_path / "no_copy.mcap"
    rewrite(path, p, data_of)
    log = read_log(p)
    assert log.undecodable == {"/event/fault": 1} and log.from_copy == {} and log.damaged
    assert log.events == [e for e in whole.events if e != fault]
    lost = [d for d in log.damage if d.kind == "event record"]
    assert len(lost) == 1 == len(log.damage) and lost[0].events_lost == 1 and lost[0].t_start == fault.t
    assert "1 lost (no /events copy)" in log.damage_detail
    code, err, rep, _ = in_process(p)
    assert code == audit.EXIT_UNREADABLE and rep is not None and rep["verdict"] == "damaged"
    assert rep["recovered_verdict"] == "held" and rep["faults"] == []  # what the rest says: the fault is not seen
    assert "damaged:" in err and "/event/fault" in err
    assert "1 /event/fault message(s) did not decode and have no /events copy: their records are lost" \
        in rep["warnings"]


def test_an_events_message_that_does_not_decode_in_a_text_log_is_a_lost_record(faulted: tuple[Path, events.Fault],
                                                                             tmp_path: Path) -> None:
    """A log without /event/* messages (events from /events' text) whose fault message does not decode: the record is
    lost (damage, exit 2), not skipped."""
    path, fault = faulted
    whole = read_log(path)
    fault_k = whole.events.index(fault) + 1

    def data_of(topic: str, k: int, data: bytes) -> bytes | None:
        if topic.startswith(events.TOPIC_PREFIX):
            return None
        return b"\xff\xff\xff" if topic == EVENTS_TOPIC and k == fault_k else data

    p = tmp_path / "text_only.mcap"
    rewrite(path, p, data_of)
    log = read_log(p)
    assert log.integrity["event_source"] == "text" and log.events == [e for e in whole.events if e != fault]
    assert log.undecodable == {EVENTS_TOPIC: 1} and log.damaged
    assert [(d.kind, d.events_lost, d.t_start) for d in log.damage] == [("event record", 1, fault.t)]
    code, _, rep, _ = in_process(p)
    assert code == audit.EXIT_UNREADABLE and rep is not None and rep["verdict"] == "damaged"
    assert "1 /events message(s) did not decode: their records are lost" in rep["warnings"]
