"""Rerun sink, replay and blueprint, against the real Rerun SDK and viewer (analytics off, loopback only)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

rr = pytest.importorskip("rerun")
from mcap.reader import make_reader  # noqa: E402
from mcap.writer import Writer  # noqa: E402
from rerun.chunk import RrdReader  # noqa: E402

from telemetry import events, schema  # noqa: E402
from telemetry.events import (  # noqa: E402
    BusCounters,
    Divergence,
    Fault,
    LogStart,
    LoopSummary,
    Note,
    Overrun,
    PlantNonfinite,
    PlantSummary,
    ProducerEnd,
    Shift,
    Singularity,
    TelemetryDrop,
)
from telemetry.mcap_read import LogError, read_log  # noqa: E402
from telemetry.mcap_sink import McapSink  # noqa: E402
from telemetry.recorder import start_recorder  # noqa: E402
from telemetry.replay import ViewerUnavailableError, render_png, replay  # noqa: E402
from telemetry.rerun_sink import (  # noqa: E402
    LOOP_PATHS,
    PortInUseError,
    RerunSink,
    ViewerError,
    blueprint,
    config_t_f,
    event_level,
    event_text,
    free_port,
    joint_path,
    rerun_executable,
)
from telemetry.ring import ShmRing  # noqa: E402
from telemetry.sinks import SinkSpec, make  # noqa: E402

N = 2
CONFIG = '[run]\nrate_hz = 1000.0\n\n[controller]\nkind = "nfppc"\nt_f = 2.0\n'
PER_JOINT = ("s", "psi", "eps", "tau", "q", "q_ref")
LOOP_FIELDS = ("lateness_ns", "compute_ns", "state_age_ns")
SIZE = "1600x1000"


# -- environment: the viewer's analytics off in an isolated config dir -------------------------------


pytestmark = pytest.mark.filterwarnings("ignore:RRD file has no footer")  # what `rerun --save` writes


@pytest.fixture(scope="module", autouse=True)
def rerun_home(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """XDG dirs with analytics disabled, so no viewer started here ever turns analytics on.

    Rerun reads $XDG_CONFIG_HOME/rerun/analytics.json; a file missing a field is replaced
    by a fresh one with analytics enabled, so every field is written.
    """
    home = tmp_path_factory.mktemp("rerun-home")
    cfg, data = home / "config", home / "data"
    (cfg / "rerun").mkdir(parents=True)
    (cfg / "rerun" / "analytics.json").write_text(json.dumps({
        "analytics_enabled": False,
        "analytics_id": "00000000000000000000000000000000",
        "metadata": {},
        "config_file_path": str(cfg / "rerun" / "analytics.json"),
        "data_dir_path": str(data / "rerun" / "analytics"),
    }))
    saved = {k: os.environ.get(k) for k in ("XDG_CONFIG_HOME", "XDG_DATA_HOME")}
    os.environ["XDG_CONFIG_HOME"], os.environ["XDG_DATA_HOME"] = str(cfg), str(data)
    yield home
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    info = json.loads((cfg / "rerun" / "analytics.json").read_text())
    assert info["analytics_enabled"] is False


# -- helpers -------------------------------------------------------------------------------------------


def make_rows(count: int, n: int = N, seed: int = 0, start: int = 0) -> np.ndarray:
    """Rows with varied values on every field."""
    rng = np.random.default_rng(seed)
    rows = schema.empty_rows(count, n)
    flat = rows.view(np.float64).reshape(count, -1)
    flat[:] = rng.normal(scale=3.0, size=flat.shape) * 10.0 ** rng.integers(-6, 4, size=flat.shape)
    rows["tick"] = np.arange(start, start + count)
    rows["t"] = rows["tick"] * 1e-3
    for name in LOOP_FIELDS:
        rows[name] = rng.integers(-(10**9), 10**12, size=count)
    rows["psi"] = rng.random((count, n))
    return rows


def read_rrd(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """Temporal data per entity, sorted by tick: tick, ns (sim_time), scalars (rows x series), text, level."""
    import pyarrow as pa

    parts: dict[str, list[pa.RecordBatch]] = {}
    for chunk in RrdReader(path).stream():
        if not chunk.is_static and not chunk.is_empty:
            parts.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    out: dict[str, dict[str, np.ndarray]] = {}
    for ent, batches in parts.items():
        tick = np.concatenate([b.column("tick").to_numpy() for b in batches])
        ns = np.concatenate([b.column("sim_time").cast(pa.int64()).to_numpy() for b in batches])
        order = np.argsort(tick, kind="stable")
        rec: dict[str, np.ndarray] = {"tick": tick[order], "ns": ns[order]}
        names = batches[0].schema.names
        if "Scalars:scalars" in names:
            vals = np.concatenate([np.array(b.column("Scalars:scalars").to_pylist(), dtype=np.float64)
                                   for b in batches])
            rec["scalars"] = vals[order]
        if "TextLog:text" in names:
            for key, col in (("text", "TextLog:text"), ("level", "TextLog:level")):
                vals = [v[0] if isinstance(v, list) else v for b in batches for v in b.column(col).to_pylist()]
                rec[key] = np.array(vals, dtype=object)[order]
        out[ent] = rec
    return out


def static_names(path: Path) -> dict[str, list[str]]:
    """Series names logged statically per entity (SeriesLines / SeriesPoints)."""
    names: dict[str, list[str]] = {}
    for chunk in RrdReader(path).stream():
        if chunk.is_static:
            d = chunk.to_record_batch().to_pydict()
            for key in ("SeriesLines:names", "SeriesPoints:names"):
                if key in d:
                    names[chunk.entity_path] = d[key][-1]
    return names


def assert_rrd_holds(data: dict[str, dict[str, np.ndarray]], rows: np.ndarray, n: int = N) -> None:
    """Every row's values on the right entity paths and timelines, bit for bit."""
    ticks = rows["tick"].astype(np.int64)
    want_ns = np.rint(rows["t"] * 1e9).astype(np.int64)
    for i in range(n):
        for name in PER_JOINT:
            rec = data[joint_path(i, name)]
            assert rec["tick"].tolist() == ticks.tolist(), name
            np.testing.assert_array_equal(rec["ns"], want_ns)
            np.testing.assert_array_equal(rec["scalars"][:, 0], rows[name][:, i])
        om = data[joint_path(i, "omega")]["scalars"]
        np.testing.assert_array_equal(om[:, 0], rows["omega"][:, i])
        np.testing.assert_array_equal(om[:, 1], -rows["omega"][:, i])
        theta = data[joint_path(i, "theta")]["scalars"][:, 0]
        np.testing.assert_array_equal(theta, rows["s"][:, i] * rows["psi"][:, i])
    for path, field in zip(LOOP_PATHS, LOOP_FIELDS, strict=True):
        assert data[path]["tick"].tolist() == ticks.tolist()
        np.testing.assert_array_equal(data[path]["ns"], want_ns)
        np.testing.assert_array_equal(data[path]["scalars"][:, 0], rows[field] * 1e-3)


def viewer_or_skip(exc: BaseException) -> None:
    """Skip (with the reason) only when the viewer cannot start on this host."""
    msg = str(exc)
    if isinstance(exc, ViewerUnavailableError) or "No graphics adapter" in msg or "Vulkan" in msg:
        pytest.skip(f"the headless Rerun viewer cannot start here ({msg}); install mesa-vulkan-drivers")
    raise exc


def png_stats(path: Path) -> tuple[float, int]:
    """(pixel standard deviation, number of distinct colours)."""
    from PIL import Image

    a = np.asarray(Image.open(path).convert("RGB"))
    packed = (a[..., 0].astype(np.uint32) << 16) | (a[..., 1].astype(np.uint32) << 8) | a[..., 2]
    return float(a.std()), len(np.unique(packed))


@pytest.fixture(scope="module")
def case2_mcap(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real log: `rt-ctrl sim --preset paper-case2 --duration 13`."""
    out = tmp_path_factory.mktemp("case2") / "case2.mcap"
    exe = shutil.which("rt-ctrl")
    cmd = [exe] if exe else [sys.executable, "-m", "rt_ctrl.cli"]
    res = subprocess.run([*cmd, "sim", "--preset", "paper-case2", "--duration", "13", "--out", str(out)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 1, res.stderr  # paper-case2's burst violates the envelope: exit 1 (the verdict)
    return out


# -- the sink -----------------------------------------------------------------------------------------


def test_save_then_read_back_every_value(tmp_path: Path) -> None:
    rows = make_rows(3001, seed=1)
    rrd = tmp_path / "run.rrd"
    sink = RerunSink(N, CONFIG, {"controller": "nfppc", "source": "test"}, mode="save", path=rrd)
    k = 0
    for size in (1, 37, 499, 500, 1200, 764):  # buffered and direct batches, uneven sizes
        sink.write_rows(rows[k : k + size])
        k += size
    assert k == len(rows)
    sink.write_event(Singularity(0.5, 500, joint=1, s=1.5, omega=1.2, psi=1.0))
    sink.write_events([Shift(1.0, 1000, joint=0, window=1, s=0.2, omega=0.3),
                       Fault(2.0, 2000, events.CAUSE_OTHER, "latched"),
                       Overrun(3.5, 3500, skipped_to=3502, skipped_total=2)])  # tick never written: placed at close
    with pytest.raises(TypeError, match="telemetry.events records"):
        sink.write_event({"t": 1.0, "kind": "fault", "joint": -1, "detail": "a dict", "tick": 1000})
    sink.close()
    sink.close()  # idempotent
    with pytest.raises(ValueError, match="closed"):
        sink.write_rows(rows[:1])

    data = read_rrd(rrd)
    assert_rrd_holds(data, rows)
    ev = data["/events"]
    assert ev["tick"].tolist() == [500, 1000, 2000, 3500]
    np.testing.assert_array_equal(ev["ns"], [500_000_000, 1_000_000_000, 2_000_000_000, 3_500_000_000])
    assert ev["level"].tolist() == ["ERROR", "INFO", "ERROR", "WARN"]
    assert ev["text"][0] == "singularity (joint 1): s=1.5 omega=1.2 psi=1"
    # Markers sit on the s curve at the event's tick; a joint-less fault marks every joint.
    mark = data[joint_path(1, "events/singularity")]
    assert mark["tick"].tolist() == [500] and mark["scalars"][0, 0] == rows["s"][500, 1]
    assert data[joint_path(0, "events/shift_start")]["scalars"][0, 0] == rows["s"][1000, 0]
    for i in range(N):
        assert data[joint_path(i, "events/fault")]["scalars"][0, 0] == rows["s"][2000, i]
    assert not any("overrun" in e for e in data)  # not a joint event, not an error: text only

    names = static_names(rrd)
    assert names[joint_path(0, "omega")] == ["+ω", "−ω"]
    assert names[joint_path(1, "tau")] == ["τ1"]
    assert names[joint_path(1, "events/singularity")] == ["singularity"]
    reader = RrdReader(rrd)
    (rec,) = reader.recordings()
    assert rec.application_id == "rt-ctrl" and rec.recording_id == sink.recording_id
    assert len(reader.blueprints()) == 1
    timelines = {t for c in reader.stream() if not c.is_static for t in c.timeline_names}
    assert timelines == {"sim_time", "tick"}  # no log_time / log_tick
    props = {c.entity_path: c.to_record_batch().to_pydict() for c in reader.stream() if c.is_static}
    assert "/__properties/rtctrl" in props and "/config" in props
    assert "t_f = 2.0" in props["/config"]["TextDocument:text"][0][0]


def test_markers_sit_at_the_s_of_their_tick_or_the_records_own(tmp_path: Path) -> None:
    rows = make_rows(3000, seed=3)
    rrd = tmp_path / "marks.rrd"
    with RerunSink(N, CONFIG, {}, mode="save", path=rrd, history_rows=100, min_batch=500) as sink:
        for k in range(0, len(rows), 500):  # batches of 500: only the last one is kept to place markers
            sink.write_rows(rows[k : k + 500])
        sink.write_events([
            Shift(0.01, 10, joint=1, window=1, s=0.25, omega=0.5),  # its rows are gone: the s the record carries
            Divergence(0.02, 20, joint=0, reason="ratio", value=12.0, limit=10.0),  # gone, and no s in it: 0
            Shift(2.9, 2900, joint=0, window=2, s=-7.0, omega=9.0),  # kept: the row's s, not the record's
            Singularity(5.0, 5000, joint=0, s=1.5, omega=1.2, psi=1.0),  # never written: the record's s at close
            Divergence(5.0, 5000, joint=1, reason="saturation", value=900.0, limit=800.0),  # never: the last row's
        ])
    data = read_rrd(rrd)
    assert data["/events"]["level"].tolist() == ["INFO", "ERROR", "INFO", "ERROR", "ERROR"]
    assert data[joint_path(1, "events/shift_start")]["scalars"][:, 0].tolist() == [0.25]
    assert data[joint_path(0, "events/shift_start")]["scalars"][:, 0].tolist() == [rows["s"][2900, 0]]
    assert data[joint_path(0, "events/singularity")]["scalars"][:, 0].tolist() == [1.5]
    other0, other1 = data[joint_path(0, "events/other")], data[joint_path(1, "events/other")]
    assert other0["tick"].tolist() == [20] and other0["scalars"][:, 0].tolist() == [0.0]
    assert other1["tick"].tolist() == [5000] and other1["scalars"][:, 0].tolist() == [rows["s"][2999, 1]]


OLD_LOGS = sorted((Path(__file__).resolve().parent / "data").glob("old_*.mcap"))


@pytest.mark.parametrize("path", OLD_LOGS, ids=lambda p: p.stem)
def test_old_logs_replay_as_they_were_written(path: Path, tmp_path: Path) -> None:
    """A log written before typed events (only /events text) replays with its own text, and its markers on s."""
    log = read_log(path)
    assert log.integrity["event_source"] == "text" and log.events
    with open(path, "rb") as fh:  # the text as written, read with the mcap library itself
        raw = []
        for _, _, msg in make_reader(fh).iter_messages(topics=["/events"]):
            m = schema.event_class()()
            m.ParseFromString(msg.data)
            if m.kind != "log_start":
                raw.append((m.tick, m.kind + (f" (joint {m.joint})" if m.joint >= 0 else "") + f": {m.detail}"))
    raw.sort(key=lambda r: r[0])  # file order, then by tick as the recording is read back (stable)
    rrd = tmp_path / "old.rrd"
    summary = replay(path, rrd=rrd)
    assert summary["events"] == len(raw) and not summary["truncated"] and not summary["damaged"]
    data = read_rrd(rrd)
    assert_rrd_holds(data, log.rows)
    # telemetry.events renders a shift end's unknown window as "window=-1", which the old text left out
    got = [(int(k), t.replace(" window=-1", "")) for k, t in zip(data["/events"]["tick"], data["/events"]["text"])]
    assert got == raw
    marked = 0
    for e in log.events:
        row = int(np.searchsorted(log.rows["tick"], e.tick))
        if row == len(log.rows) or log.rows["tick"][row] != e.tick:
            continue  # the closing records come after the last row
        joints = range(N) if isinstance(e, Fault) else [e.joint] if e.joint >= 0 else []  # a run's fault: every joint
        for i in joints:
            mark = data[joint_path(i, "events/" + (e.kind if e.kind in MARK_KINDS else "other"))]
            assert log.rows["s"][row, i] in mark["scalars"][mark["tick"] == e.tick, 0]
            marked += 1
    assert marked == sum(len(v["tick"]) for k, v in data.items() if "/events/" in k)


MARK_KINDS = ("singularity", "fault", "shift_start", "shift_end")


def test_bad_input_and_options(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown Rerun mode"):
        RerunSink(N, mode="bogus")
    with pytest.raises(ValueError, match="needs a path"):
        RerunSink(N, mode="save")
    with RerunSink(N, mode="save", path=tmp_path / "x.rrd") as sink:
        with pytest.raises(TypeError, match="row_dtype"):
            sink.write_rows(schema.empty_rows(3, N + 1))
        sink.write_rows(schema.empty_rows(0, N))
    assert (tmp_path / "x.rrd").stat().st_size > 0


def test_connect_without_a_server_fails_fast() -> None:
    # the sink checks the server first: the gRPC sink itself would not raise, it would block for seconds
    with pytest.raises(ConnectionError, match="no Rerun viewer or server"):
        RerunSink(N, mode="connect", url=f"rerun+http://127.0.0.1:{free_port()}/proxy")
    with pytest.raises(ValueError, match="not a Rerun gRPC URL"):
        RerunSink(N, mode="connect", url="http://127.0.0.1:1/x")


LEVELS = [  # (record, its text-log level): from the record's fields
    (Singularity(0, 0, joint=0, s=1.0, omega=0.9), "ERROR"), (Singularity(0, 0, joint=0, start=False), "INFO"),
    (Fault(0, 0, events.CAUSE_SINGULARITY, "latched"), "ERROR"), (PlantNonfinite(0, 0), "ERROR"),
    (Divergence(0, 0, joint=1, reason="ratio", value=12.0, limit=10.0), "ERROR"),
    (ProducerEnd(0, 0, pid=1), "ERROR"), (ProducerEnd(0, 0, pid=1, stale=True, stale_s=2.0), "WARN"),
    (Overrun(0, 0, skipped_to=3, skipped_total=1), "WARN"),
    (Shift(0, 0, joint=0, window=1), "INFO"), (Shift(0, 0, joint=0, window=1, start=False), "INFO"),
    (TelemetryDrop(0, 0), "INFO"), (TelemetryDrop(0, 0, dropped_rows=12), "WARN"),
    (TelemetryDrop(0, 0, dropped_events=1), "WARN"),
    (BusCounters(0, 0, accepted=100), "DEBUG"), (BusCounters(0, 0, side="plant", accepted=100), "DEBUG"),
    (BusCounters(0, 0, accepted=100, seq_gaps=2), "WARN"), (BusCounters(0, 0, accepted=100, auth=1), "WARN"),
    (LoopSummary(0, 0, ticks=100), "DEBUG"), (LoopSummary(0, 0, overruns=1, skipped=1, ticks=100), "WARN"),
    (PlantSummary(0, 0, status="stopped"), "INFO"), (LogStart(0, 0, "0.1.0"), "DEBUG"),
    # kinds only older logs have arrive as Note records: by their name
    (Note(0, 0, "stale_state", -1, "state 120 ms old"), "WARN"), (Note(0, 0, "watchdog_trip"), "WARN"),
    (Note(0, 0, "host_stall"), "WARN"), (Note(0, 0, "bus_error"), "ERROR"), (Note(0, 0, "hello"), "INFO"),
]


@pytest.mark.parametrize("rec, level", LEVELS)
def test_event_levels(rec: events.Event, level: str) -> None:
    assert event_level(rec) == level


def test_event_text_and_config() -> None:
    assert event_text(Shift(1.0, 1000, joint=0, window=3, s=0.1, omega=0.2)) == \
        "shift_start (joint 0): s=0.1 omega=0.2 window=3"
    assert event_text(Fault(2.0, 2000, events.CAUSE_OTHER, "")) == "fault"
    assert config_t_f(CONFIG) == [2.0]
    assert config_t_f("[controller]\nt_f = [1.0, 3]\n") == [1.0, 3.0]
    assert config_t_f("") is None and config_t_f("not toml [") is None
    for n in (1, 2, 3, 6):
        blueprint(n, t_f=[1.0] * n, window_s=5.0)  # builds for tabs and side-by-side layouts
    with pytest.raises(ValueError):
        blueprint(0)


# -- replay -------------------------------------------------------------------------------------------


def test_replay_real_log_holds_its_values(case2_mcap: Path, tmp_path: Path) -> None:
    rrd = tmp_path / "case2.rrd"
    summary = replay(case2_mcap, rrd=rrd)
    log = read_log(case2_mcap)
    assert summary["rows"] == len(log.rows) == 13000 and summary["output"] == str(rrd)
    assert not summary["truncated"] and summary["events"] == len(log.events) > 0
    data = read_rrd(rrd)
    assert_rrd_holds(data, log.rows)
    assert data["/events"]["tick"].tolist() == [e.tick for e in log.events]
    assert data["/events"]["text"].tolist() == [event_text(e) for e in log.events]
    shifts = [e for e in log.events if isinstance(e, Shift) and e.start]
    assert shifts
    for e in shifts:
        mark = data[joint_path(e.joint, "events/shift_start")]
        k = mark["tick"].tolist().index(e.tick)
        assert mark["scalars"][k, 0] == log.rows["s"][e.tick, e.joint]
    assert replay(case2_mcap)["output"] == str(case2_mcap.with_suffix(".rrd"))  # default: beside the log


def test_replay_recovers_a_truncated_log(case2_mcap: Path, tmp_path: Path) -> None:
    full = read_log(case2_mcap)
    chunked = tmp_path / "chunked.mcap"  # the same run in many small chunks, as a long live run writes it
    sink = McapSink(chunked, N, full.config_toml, full.info, chunk_size=64 * 1024, fsync=False)
    for k in range(0, len(full.rows), 500):
        sink.write_rows(full.rows[k : k + 500])
    sink.close()
    raw = chunked.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[: int(len(raw) * 0.6)])
    rrd = tmp_path / "cut.rrd"
    summary = replay(cut, rrd=rrd)
    log = read_log(cut)
    assert summary["truncated"] and 0 < summary["rows"] == len(log.rows) < 13000
    assert "truncated" in summary["message"] and "recovered" in summary["message"]
    np.testing.assert_array_equal(log.rows["s"], full.rows["s"][: len(log.rows)])  # the prefix, unchanged
    assert_rrd_holds(read_rrd(rrd), log.rows)
    # Cut inside the first chunk of rows: nothing recovered, still replayed (an empty recording) and said so.
    with open(chunked, "rb") as fh:
        starts = sorted(c.chunk_start_offset for c in make_reader(fh).get_summary().chunk_indexes)
    cut.write_bytes(raw[: starts[1] + 50])  # chunk 0 holds only the log_start event
    summary = replay(cut, rrd=rrd)
    assert summary["truncated"] and summary["rows"] == 0 and "recovered 0 rows" in summary["message"]


def test_replay_refuses_bad_files(tmp_path: Path) -> None:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(os.urandom(4096))
    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="someone-else")
        sid = w.register_schema("pose", "jsonschema", b"{}")
        ch = w.register_channel("/pose", "json", sid)
        w.add_message(ch, log_time=1, publish_time=1, data=b'{"x": 1}')
        w.finish()
    cases = {
        empty: "empty file",
        garbage: "not an MCAP file",
        foreign: "not an rt-ctrl log",
        tmp_path / "missing.mcap": "cannot open",
    }
    for path, words in cases.items():
        with pytest.raises(LogError, match=words) as info:
            replay(path, rrd=tmp_path / "out.rrd")
        assert "\n" not in str(info.value) and str(path) in str(info.value)
    assert not (tmp_path / "out.rrd").exists()
    with pytest.raises(ValueError, match="unknown Rerun mode"):
        replay(garbage, mode="nope")


# -- the recorder hook --------------------------------------------------------------------------------


def test_recorder_builds_the_sink_from_its_hook(tmp_path: Path) -> None:
    rows = make_rows(2500, seed=4)
    out, rrd = tmp_path / "run.mcap", tmp_path / "run.rrd"
    ring = ShmRing.create(N, 1 << 13)
    try:
        h = start_recorder(ring.name, out, N, CONFIG, {"controller": "nfppc"}, poll_s=0.01,
                           sinks=[SinkSpec("rerun", {"mode": "save", "path": str(rrd)})])
        for k in range(len(rows)):
            while not ring.push(rows[k]):
                time.sleep(0.001)
        assert ring.put_event(Singularity(1.0, 1000, joint=0, s=2.0, omega=1.5, psi=1.0))
        ring.mark_closed()
        assert h.wait(30) == 0
    finally:
        ring.close()
    assert h.summary is not None and h.summary["rows"] == len(rows) and h.summary["sink_errors"] == 0
    data = read_rrd(rrd)
    assert_rrd_holds(data, rows)
    kinds = [t.split(" ")[0].rstrip(":") for t in data["/events"]["text"]]
    assert kinds == ["singularity", "telemetry_drop"]
    sink = make(SinkSpec("rerun", {"mode": "save", "path": str(tmp_path / "direct.rrd")}), N, CONFIG, {})
    assert isinstance(sink, RerunSink)
    sink.close()


# -- live: gRPC, web, spawn ----------------------------------------------------------------------------


def _listening(port: int) -> list[str]:
    """Local addresses (hex, /proc/net/tcp*) listening on port."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            f = ln.split()
            addr, state = f[1], f[3]
            if state == "0A" and int(addr.rsplit(":", 1)[1], 16) == port:
                found.append(addr.rsplit(":", 1)[0])
    return found


LOOPBACK4 = "0100007F"


def _receiver(out: Path, extra: list[str] | None = None) -> tuple[subprocess.Popen, int]:
    """A headless `rerun --save` process on loopback that writes what it receives."""
    port = free_port()
    proc = subprocess.Popen([rerun_executable(), "--save", str(out), "--bind", "127.0.0.1", "--port", str(port),
                             *(extra or [])], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    return proc, port


def _wait_rows(out: Path, count: int, timeout: float = 20.0) -> None:
    """Wait until the receiver has written count rows on every row entity (its file grows as data arrives)."""
    paths = [joint_path(i, x) for i in range(N) for x in (*PER_JOINT, "omega", "theta")] + list(LOOP_PATHS)
    deadline = time.monotonic() + timeout
    have = 0
    while time.monotonic() < deadline:
        try:
            got = dict.fromkeys(paths, 0)
            for c in RrdReader(out).stream():
                if c.entity_path in got and not c.is_static:
                    got[c.entity_path] += c.num_rows
            have = min(got.values())
        except (RuntimeError, ValueError, OSError):  # not there yet, or a frame still being written
            have = 0
        if have >= count:
            return
        time.sleep(0.1)
    raise AssertionError(f"{out}: {have} of {count} rows after {timeout:g} s")


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)  # `rerun --save` finishes the file on Ctrl-C
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _wait_listen(port: int, proc: subprocess.Popen, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not _listening(port):
        assert proc.poll() is None, "the rerun receiver exited"
        assert time.monotonic() < deadline, "the rerun receiver is not listening"
        time.sleep(0.05)


def test_live_grpc_connection_receives_every_row(tmp_path: Path) -> None:
    out = tmp_path / "received.rrd"
    proc, port = _receiver(out)
    try:
        _wait_listen(port, proc)
        assert set(_listening(port)) == {LOOPBACK4}
        rows = make_rows(4000, seed=2)
        sink = RerunSink(N, CONFIG, {}, mode="connect", url=f"rerun+http://127.0.0.1:{port}/proxy")
        for k in range(0, len(rows), 20):  # the recorder's small batches
            sink.write_rows(rows[k : k + 20])
        sink.write_event(Singularity(2.0, 2000, joint=0, s=1.0, omega=0.9, psi=1.0))
        sink.close()  # flushes: everything has left this process
        _wait_rows(out, len(rows))  # stopping `rerun --save` early can cut its last frame
    finally:
        _stop(proc)
    data = read_rrd(out)
    assert_rrd_holds(data, rows)
    assert data["/events"]["level"].tolist() == ["ERROR"]


def test_web_mode_serves_viewer_and_data_on_loopback(tmp_path: Path) -> None:
    rows = make_rows(1500, seed=5)
    sink = RerunSink(N, CONFIG, {}, mode="web")
    try:
        gport = int(sink.grpc_url.rsplit(":", 1)[1].split("/")[0])
        wport = int(sink.url.split("://", 1)[1].split("/")[0].rsplit(":", 1)[1])
        assert sink.url.startswith(f"http://127.0.0.1:{wport}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{gport}")
        assert set(_listening(gport)) == {LOOPBACK4} and set(_listening(wport)) == {LOOPBACK4}
        page = urllib.request.urlopen(sink.url, timeout=10).read().decode()
        assert "Rerun" in page
        sink.write_rows(rows)
        sink.flush()
        # A late client gets the buffered data from the sink's gRPC server.
        out = tmp_path / "from-server.rrd"
        proc, port = _receiver(out, [sink.grpc_url])
        try:
            _wait_listen(port, proc)
            _wait_rows(out, len(rows))
        finally:
            _stop(proc)
    finally:
        sink.close()
    assert not _listening(gport) and not _listening(wport)  # close() stops both servers
    data = read_rrd(out)
    assert_rrd_holds(data, rows)


def test_replay_to_the_web_serves_while_asked(case2_mcap: Path) -> None:
    seen: dict[str, str] = {}

    def ready(summary: dict) -> None:
        seen["page"] = urllib.request.urlopen(summary["output"], timeout=10).read().decode()
        seen["url"] = summary["output"]

    def serving() -> bool:  # replay serves while this is true: asked twice, so it checked the page in between
        seen["checks"] = seen.get("checks", 0) + 1
        seen["while_serving"] = urllib.request.urlopen(seen["url"], timeout=10).read().decode()
        return seen["checks"] < 2

    summary = replay(case2_mcap, mode="web", wait=serving, on_ready=ready)  # wait=None: until Ctrl-C / SIGTERM
    assert "Rerun" in seen["page"] and summary["output"] == seen["url"] and summary["rows"] == 13000
    assert seen["checks"] == 2 and "Rerun" in seen["while_serving"]
    port = int(seen["url"].split("://", 1)[1].split("/")[0].rsplit(":", 1)[1])
    assert not _listening(port)
    sink = RerunSink(N, mode="web")
    calls: list[int] = []

    def alive() -> bool:  # the first check stops serving from another thread; alive itself never says stop
        calls.append(1)
        if len(calls) == 1:
            t = threading.Thread(target=sink.stop)
            t.start()
            t.join()
        return True

    try:
        sink.serve(alive=alive)  # ended by stop() from another thread
    finally:
        sink.close()
    assert calls == [1]


def test_spawn_mode_streams_to_a_viewer_on_loopback(tmp_path: Path) -> None:
    port = free_port()
    rows = make_rows(2000, seed=6)
    try:
        sink = RerunSink(N, CONFIG, {}, mode="spawn", port=port, headless=True)
    except Exception as exc:  # pragma: no cover - depends on the host's graphics
        viewer_or_skip(exc)
    pid = sink._viewer_pid
    try:
        assert sink.url == f"rerun+http://127.0.0.1:{port}/proxy"
        assert set(_listening(port)) == {LOOPBACK4}
        sink.write_rows(rows)
        sink.close()
        client = rr.Viewer.connect(sink.url)
        deadline = time.monotonic() + 10
        while True:
            recs = [r for r in client.get_state().recordings if r.timelines]
            ends = {t.name: t.end for r in recs for t in r.timelines}
            if ends.get("tick") == 1999 or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        assert ends.get("tick") == 1999 and ends.get("sim_time") == 1_999_000_000
        # No play state in the 0.46 blueprint: a live viewer follows the newest data by itself,
        # on the blueprint's timeline.
        assert _until(lambda: [(r.current_timeline, r.current_time) for r in client.get_state().recordings
                               if r.timelines] == [("sim_time", 1_999_000_000)], 10.0)
    finally:
        if pid:
            _end_viewer(pid)


def _end_viewer(pid: int) -> None:
    """End the viewer this test spawned (by its pid) and reap it if it is our child."""
    try:
        os.kill(pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        try:
            done, _ = os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:
            done = pid if not Path(f"/proc/{pid}").exists() else 0
        if done:
            return
        time.sleep(0.05)
    try:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
    except (ProcessLookupError, ChildProcessError):
        pass


# -- the blueprint, rendered headless --------------------------------------------------------------------


@pytest.fixture(scope="module")
def case2_rrd(case2_mcap: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    rrd = tmp_path_factory.mktemp("render") / "case2.rrd"
    replay(case2_mcap, rrd=rrd)
    return rrd


def test_headless_cli_screenshot_is_not_blank(case2_rrd: Path, tmp_path: Path) -> None:
    png = tmp_path / "cli.png"
    # --window-size is required (without it 0.41 panics allocating the screenshot buffer);
    # --bind/--port keep its own server on loopback instead of 0.0.0.0:9876.
    res = subprocess.run([rerun_executable(), str(case2_rrd), "--headless", "--bind", "127.0.0.1", "--port", "0",
                          "--window-size", SIZE, "--screenshot-to", str(png)],
                         capture_output=True, text=True, timeout=120)
    if res.returncode != 0 and ("No graphics adapter" in res.stderr or "Vulkan" in res.stderr and not png.exists()):
        pytest.skip(f"the headless Rerun viewer cannot start here: {res.stderr.strip().splitlines()[-1]}")
    assert res.returncode == 0, res.stderr[-2000:]
    std, colours = png_stats(png)
    assert std > 10 and colours > 200, (std, colours)


def test_rendered_blueprint_has_every_view_and_no_view_errors(case2_rrd: Path, tmp_path: Path) -> None:
    png = tmp_path / "settled.png"
    try:
        got = render_png(case2_rrd, png, size=(1600, 1000))
    except Exception as exc:
        viewer_or_skip(exc)
    views = got["views"]
    want = {f"joint {i}: {what}" for i in range(N) for what in (
        "s and θ = ψs inside ±ω", "after t_f = 2 s", "ψ (shift, eq. 7)", "ε (transformed error, eq. 22)",
        "q vs q_ref (rad)")}
    want |= {"torques τ (N m)", "loop timing (µs)", "state age (µs)", "config", "events"}
    assert want <= set(views), want - set(views)
    assert not any(views.values()), {k: v for k, v in views.items() if v}
    std, colours = png_stats(png)
    assert std > 10 and colours > 1000, (std, colours)


# -- spawn and web from the command line: errors, ports, signals --------------------------------------


CLI = [shutil.which("rt-ctrl")] if shutil.which("rt-ctrl") else [sys.executable, "-m", "rt_ctrl.cli"]


def _procs_with(word: str) -> list[int]:
    """Pids of live (not zombie) processes whose command line contains word."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (d / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if word in cmd and state != "Z":
            pids.append(int(d.name))
    return pids


def _until(cond, timeout: float, step: float = 0.1) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step)
    return bool(cond())


def _serving_cli(tmp_path: Path, args: list[str], wait_for: str = "serving the web viewer",
                 timeout: float = 90.0) -> tuple[subprocess.Popen, Path, Path]:
    """Start `rt-ctrl ARGS` with stdout/stderr in files; return once stderr says wait_for."""
    out, err = tmp_path / "stdout.txt", tmp_path / "stderr.txt"
    with open(out, "wb") as fo, open(err, "wb") as fe:
        proc = subprocess.Popen([*CLI, *args], stdin=subprocess.DEVNULL, stdout=fo, stderr=fe)
    if not _until(lambda: wait_for in err.read_text(errors="replace") or proc.poll() is not None, timeout):
        proc.kill()
        proc.wait()
        raise AssertionError(f"no {wait_for!r} after {timeout:g} s: {err.read_text()[-2000:]}")
    assert proc.poll() is None, err.read_text()[-2000:]
    return proc, out, err


def test_spawn_without_a_display_fails_at_once(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    for var in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(var, raising=False)
    port = free_port()
    with pytest.raises(ViewerError, match="no display") as info:
        RerunSink(N, mode="spawn", port=port)
    assert "--rerun save" in str(info.value) and "--rerun web" in str(info.value)
    assert not _listening(port)  # no viewer was started
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")}
    res = subprocess.run([*CLI, "sim", "--duration", "0.5", "--no-log", "--quiet", "--rerun", "spawn",
                          "--grpc-port", str(port)], capture_output=True, text=True, timeout=60, env=env)
    assert res.returncode == 2 and res.stdout == ""
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "no display" in lines[0] and "--rerun save" in lines[0], res.stderr


def test_spawn_when_the_viewer_dies_at_start_says_why() -> None:
    # A display that does not exist: the viewer opens its port, then dies (no X server).
    # The sink waits a moment after the port opens and reports the viewer's own error.
    env = {"DISPLAY": ":947", "WAYLAND_DISPLAY": ""}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        port = free_port()
        with pytest.raises(ViewerError, match="exited at start") as info:
            RerunSink(N, mode="spawn", port=port)
        assert "--rerun save" in str(info.value)
        assert not _listening(port)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def test_web_ports_asked_for_and_ports_in_use(tmp_path: Path) -> None:
    gport, wport = free_port(), free_port()
    sink = RerunSink(N, mode="web", grpc_port=gport, web_port=wport)
    try:
        assert sink.grpc_url == f"rerun+http://127.0.0.1:{gport}/proxy"
        assert sink.url.startswith(f"http://127.0.0.1:{wport}/?url=")
        assert set(_listening(gport)) == {LOOPBACK4} and set(_listening(wport)) == {LOOPBACK4}
        with pytest.raises(PortInUseError, match=f"--web-port {wport} on 127.0.0.1 is in use"):
            RerunSink(N, mode="web", web_port=wport)
        res = subprocess.run([*CLI, "sim", "--duration", "0.5", "--no-log", "--quiet", "--rerun", "web",
                              "--grpc-port", str(gport)], capture_output=True, text=True, timeout=60)
        assert res.returncode == 2 and res.stderr.count("\n") == 1 and f"--grpc-port {gport}" in res.stderr
        res = subprocess.run([*CLI, "sim", "--no-log", "--rerun", "save", "--web-port", str(wport)],
                             capture_output=True, text=True, timeout=60)
        assert res.returncode == 2 and "--web-port goes with --rerun web" in res.stderr
        res = subprocess.run([*CLI, "replay", str(tmp_path / "none.mcap"), "--web-port", str(wport)],
                             capture_output=True, text=True, timeout=60)
        assert res.returncode == 2 and "--web-port goes with --web" in res.stderr
    finally:
        sink.close()
    assert not _listening(gport) and not _listening(wport)


@pytest.mark.parametrize("bus", [[], ["--bus", "zenoh"]], ids=["in-process", "over-zenoh"])
def test_sim_web_serves_on_the_ports_asked_until_sigterm(tmp_path: Path, bus: list[str]) -> None:
    gport, wport = free_port(), free_port()
    proc, out, err = _serving_cli(tmp_path, ["sim", *bus, "--duration", "1", "--no-log", "--quiet", "--rerun", "web",
                                             "--grpc-port", str(gport), "--web-port", str(wport)])
    try:
        text = err.read_text() + out.read_text()
        page = f"http://127.0.0.1:{wport}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{gport}%2Fproxy"
        assert text.count(f"http://127.0.0.1:{wport}") == 1 and page in text  # the URL, printed once
        assert f"rt-ctrl sim{' --bus zenoh' if bus else ''}:" in out.read_text()  # the summary came first
        assert set(_listening(gport)) == {LOOPBACK4} and set(_listening(wport)) == {LOOPBACK4}
        assert "Rerun" in urllib.request.urlopen(page, timeout=10).read().decode()
        (child,) = _procs_with(f"--web-viewer-port {wport}")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert _until(lambda: not _procs_with(f"--web-viewer-port {wport}"), 5.0), "the web viewer server is left"
        assert not Path(f"/proc/{child}").exists() or child not in _procs_with("serve-web")
        assert not _listening(gport) and not _listening(wport)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_sigkill_of_a_web_run_leaves_no_web_viewer_server(tmp_path: Path) -> None:
    wport = free_port()
    proc, _out, _err = _serving_cli(tmp_path, ["sim", "--duration", "0.5", "--no-log", "--quiet", "--rerun", "web",
                                               "--web-port", str(wport)])
    assert len(_procs_with(f"--web-viewer-port {wport}")) == 1
    proc.kill()  # SIGKILL: no handler runs; the child gets SIGTERM from the kernel (PR_SET_PDEATHSIG)
    proc.wait()
    assert _until(lambda: not _procs_with(f"--web-viewer-port {wport}"), 5.0), "orphaned rerun --serve-web"
    assert _until(lambda: not _listening(wport), 5.0)


def test_run_web_keeps_serving_after_the_run_until_sigterm(tmp_path: Path) -> None:
    wport = free_port()
    proc, out, err = _serving_cli(tmp_path, ["run", "--duration", "0.5", "--no-log", "--quiet", "--rerun", "web",
                                             "--web-port", str(wport), "--set", "rt.enabled=false"])
    try:
        assert "rt-ctrl run:" in out.read_text()  # the summary printed when the run ended
        text = err.read_text() + out.read_text()
        assert text.count(f"http://127.0.0.1:{wport}") == 1
        page = text.split("Rerun web viewer: ", 1)[1].split()[0]
        assert "Rerun" in urllib.request.urlopen(page, timeout=10).read().decode()
        assert len(_procs_with(f"--web-viewer-port {wport}")) == 1  # the recorder's child, still up
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) in (0, 1)  # the run's verdict (a loop overrun on a busy host is 1)
        assert _until(lambda: not _procs_with(f"--web-viewer-port {wport}"), 5.0)
        assert not _listening(wport)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_wall_start_time_is_the_recording_start(tmp_path: Path) -> None:
    def start_times(path: Path) -> list[int]:
        return [v[0] for c in RrdReader(path).stream() if c.entity_path == "/__properties"
                for v in c.to_record_batch().to_pydict().get("RecordingInfo:start_time", [])]

    a = tmp_path / "a.rrd"
    with RerunSink(N, mode="save", path=a) as sink:
        sink.set_wall_start_ns(1_700_000_000_123_456_789)
    assert start_times(a)[-1] == 1_700_000_000_123_456_789  # the last one wins
    b = tmp_path / "b.rrd"
    RerunSink(N, metadata={"wall_start_ns": "1700000000000000001"}, mode="save", path=b).close()
    assert start_times(b)[-1] == 1_700_000_000_000_000_001
