"""One Rerun recording of a fleet (telemetry.fleet_view, replay_fleet), read back with rerun's own reader.

Real logs (tests/data: paper-case1 and paper-case2 with ctc, 2 s each), a robot joining late with
another joint count, the single-robot paths absent, the fleet blueprint in the recording, and one
headless render.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402
from test_rerun import png_stats, read_rrd, rerun_home  # noqa: E402, F401

from telemetry import events, schema  # noqa: E402
from telemetry.arm3d import example_robot_data_dirs  # noqa: E402
from telemetry.blueprint import FLEET_LIMIT_PATH, FleetRobot, fleet_blueprint, robot_prefix  # noqa: E402
from telemetry.fleet_view import FleetView  # noqa: E402
from telemetry.mcap_read import LogError, read_log  # noqa: E402
from telemetry.replay import fleet_names, log_robot, replay_fleet  # noqa: E402
from telemetry.rerun_sink import rerun_executable  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore:RRD file has no footer")

DATA = Path(__file__).parent / "data"
CASE1, CTC = DATA / "paper_case1_2s.mcap", DATA / "paper_case2_ctc_2s.mcap"
PER_JOINT = ("s", "theta", "omega", "psi", "eps", "tau", "q", "q_ref")
LOOP = ("lateness_us", "compute_us", "state_age_us")


def rows_of(n: int, count: int, start: int = 0, burst: float = 0.0) -> np.ndarray:
    """count rows of n joints from tick start at 1 kHz; s reaches burst * omega on joint n-1 at the middle."""
    r = schema.empty_rows(count, n)
    r["tick"] = np.arange(start, start + count)
    r["t"] = r["tick"] * 1e-3
    r["omega"] = 2.0
    r["s"] = 0.5 * np.sin(r["t"])[:, None] * np.ones(n)
    r["s"][count // 2, n - 1] = burst * 2.0
    r["psi"] = 1.0
    return r


def entities(path: Path) -> dict[str, int]:
    """Temporal rows per entity path (static-only entities: 0)."""
    out: dict[str, int] = {}
    for chunk in RrdReader(path).stream():
        out[chunk.entity_path] = out.get(chunk.entity_path, 0) + (0 if chunk.is_static else chunk.num_rows)
    return out


def blueprint_views(path: Path) -> list[set[str]]:
    """The view and container names of each blueprint sent (in no particular order)."""
    reader = RrdReader(path)
    out = []
    for store in reader.blueprints():
        names: set[str] = set()
        for chunk in reader.stream(store=store):
            batch = chunk.to_record_batch()
            for key in batch.schema.names:
                if key.endswith("display_name"):
                    names.update(v[0] if isinstance(v, list) else v for v in batch.column(key).to_pylist())
        out.append(names)
    return out


def assert_robot(ents: dict[str, int], robot: str, n: int, count: int) -> None:
    pre = robot_prefix(robot)
    want = {f"{pre}/joint/{i}/{f}" for i in range(n) for f in PER_JOINT} | {f"{pre}/loop/{f}" for f in LOOP}
    want.add(f"{pre}/envelope_ratio")
    assert {p: ents.get(p) for p in want} == dict.fromkeys(want, count)
    assert f"{pre}/joint/{n}/s" not in ents  # no more joints than it has
    assert f"{pre}/config" in ents


def assert_no_single_paths(ents: dict[str, int]) -> None:
    single = [p for p in ents if p.split("/")[1] in ("joint", "loop", "events", "config", "arm")]
    assert not single, single


def test_fleet_view_sinks_robots_joining_late_with_other_joint_counts(tmp_path: Path) -> None:
    rrd = tmp_path / "fleet.rrd"
    log = read_log(CASE1)
    with FleetView("save", rrd, recording_id="fleet-test") as view:
        a = view.sink("left", 2, log.config_toml, dict(log.info), min_batch=500)
        a.set_wall_start_ns(2_000)
        a.write_events(log.events)
        for k in range(0, 1000, 20):  # the recorder's 20-row drains
            a.write_rows(log.rows[k : k + 20])
        b = view.sink("right:7", 3, "", {"controller": "ctc"})  # joins late, 3 joints, a name to escape
        b.set_wall_start_ns(1_000)
        b.write_rows(rows_of(3, 700, burst=3.0))
        with pytest.raises(ValueError, match="already in the fleet view"):
            view.sink("left", 2)
        a.write_rows(log.rows[1000:])
        a.close()  # one robot ends: the recording goes on
        b.write_event(events.Shift(0.8, 800, joint=2, window=1, s=0.1, omega=2.0))
        b.write_rows(rows_of(3, 300, start=700))
        assert view.robots == ["left", "right:7"]
        with pytest.raises(ValueError, match="closed"):
            a.write_rows(log.rows[:1])
    with pytest.raises(ValueError, match="closed"):
        b.write_rows(rows_of(3, 1))
    with pytest.raises(ValueError, match="closed"):
        view.sink("late", 2)

    ents = entities(rrd)
    assert_robot(ents, "left", 2, len(log.rows))
    assert_robot(ents, "right:7", 3, 1000)
    assert "/robot/right\\:7/joint/0/s" in ents  # escaped as an entity path part
    assert_no_single_paths(ents)
    data = read_rrd(rrd)
    assert data["/robot/left/events"]["text"].size == len(log.events)
    (text,) = data["/robot/right\\:7/events"]["text"].tolist()
    assert text.startswith("shift") and "(joint 2)" in text
    assert "/robot/right\\:7/joint/2/events/shift_start" in data
    # the fleet overview: each robot's max_i |s_i|/omega_i, and the 1.0 line across every batch's ends
    want = np.max(np.abs(log.rows["s"]) / log.rows["omega"], axis=1)
    np.testing.assert_allclose(data["/robot/left/envelope_ratio"]["scalars"][:, 0], want)
    ratio_b = data["/robot/right\\:7/envelope_ratio"]["scalars"][:, 0]
    assert ratio_b.max() == pytest.approx(3.0) and np.argmax(ratio_b) == 350
    assert set(data[FLEET_LIMIT_PATH]["scalars"][:, 0]) == {1.0}
    reader = RrdReader(rrd)
    (rec,) = reader.recordings()
    assert rec.recording_id == "fleet-test"
    # the fleet blueprint, sent once per robot joining: the last one has both robots' columns
    views = blueprint_views(rrd)
    assert len(views) == 2
    assert {"left: ψ (eq. 7)", "right:7: ψ (eq. 7)", "right:7: joint 2: s, θ inside ±ω", "left", "right:7"} <= \
        max(views, key=len)
    props = {c.entity_path for c in reader.stream() if c.entity_path.startswith("/__properties/")}
    assert props == {"/__properties/rtctrl_left", "/__properties/rtctrl_right\\:7"}
    starts = [v[0] for c in reader.stream() if c.entity_path == "/__properties"
              for v in c.to_record_batch().to_pydict().get("RecordingInfo:start_time", [])]
    assert starts[-1] == 1_000  # the earliest robot's wall start


@pytest.fixture(scope="module")
def fleet_rrd(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    rrd = tmp_path_factory.mktemp("fleet") / "fleet.rrd"
    return rrd, replay_fleet([CASE1, CTC], rrd=rrd)


def test_replay_fleet_puts_each_log_under_its_robot(fleet_rrd: tuple[Path, dict]) -> None:
    rrd, summary = fleet_rrd
    names = ["paper_case1_2s", "paper_case2_ctc_2s"]  # lock-step sims: no bus robot, the file stems
    assert [r["robot"] for r in summary["robots"]] == names
    assert [r["rows"] for r in summary["robots"]] == [2000, 2000]
    assert summary["output"] == str(rrd) and summary["message"].endswith(f"2 robots -> Rerun recording: {rrd}")
    ents = entities(rrd)
    for name, path in zip(names, (CASE1, CTC), strict=True):
        log = read_log(path)
        assert_robot(ents, name, 2, len(log.rows))
        if log.events:
            assert ents[f"{robot_prefix(name)}/events"] == len(log.events)
    assert_no_single_paths(ents)
    views = max(blueprint_views(rrd), key=len)
    want = {f"{n}: {v}" for n in names for v in ("joint 0: s, θ inside ±ω", "joint 1: s, θ inside ±ω", "ψ (eq. 7)",
                                                 "torques τ (N m)", "loop timing (µs)", "state age (µs)", "events",
                                                 "config")}
    assert want | {"fleet: max |s_i|/ω_i per robot (≥ 1: outside the envelope, eq. 17)"} <= views, want - views


def test_robot_names_of_logs(tmp_path: Path) -> None:
    run = read_log(DATA / "old_run.mcap")  # `rt-ctrl run` over Zenoh: the config's bus.robot
    assert log_robot(run) == "arm" and log_robot(read_log(CASE1)) is None
    assert fleet_names([read_log(CASE1), run]) == ["paper_case1_2s", "arm"]
    assert fleet_names([run, run]) == ["old_run", "old_run-2"]  # a shared name gives way to the stems
    run.info.update(mode="record", robot="left")  # a log of `rt-ctrl record`
    assert log_robot(run) == "left"
    run.info["bus_robot"] = "right"
    assert log_robot(run) == "right"
    with pytest.raises(LogError):
        replay_fleet([CASE1, tmp_path / "missing.mcap"], rrd=tmp_path / "x.rrd")
    assert not (tmp_path / "x.rrd").exists()  # every log is read before anything starts
    with pytest.raises(ValueError, match="distinct"):
        replay_fleet([CASE1, CTC], rrd=tmp_path / "x.rrd", names=["a", "a"])


def test_fleet_blueprint_columns_then_tabs() -> None:
    for k in (1, 2, 4, 5, 8):
        bp = fleet_blueprint([FleetRobot(f"r{i}", 2 + i % 6, 1.0 if i == 1 else None) for i in range(k)])
        body = bp.root_container.contents[1]
        assert type(body).__name__ == ("Horizontal" if k <= 4 else "Tabs") and len(body.contents) == k
    with pytest.raises(ValueError):
        fleet_blueprint([])


def _panda_metadata() -> dict[str, str]:
    dirs = example_robot_data_dirs()
    if not dirs:
        pytest.skip("example-robot-data is not installed")
    urdf = dirs[0] / "robots" / "panda_description" / "urdf" / "panda.urdf"
    return {"robot": "panda", "robot_urdf": str(urdf), "robot_joints": json.dumps([f"panda_joint{i}"
            for i in range(1, 8)]), "robot_fixed": json.dumps({"panda_finger_joint1": 0.0,
                                                                "panda_finger_joint2": 0.0})}


def test_two_urdf_robots_keep_their_own_arm_and_frames(tmp_path: Path) -> None:
    meta = _panda_metadata()
    rrd = tmp_path / "pandas.rrd"
    with FleetView("save", rrd) as view:
        for name in ("p1", "p2"):
            s = view.sink(name, 7, "", meta, arm_hz=60.0)
            assert s.arm is not None, s.arm_note
            r = rows_of(7, 200)
            r["q"] = r["q_ref"] = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
            s.write_rows(r)
    frames: dict[str, set[str]] = {"p1": set(), "p2": set()}
    for chunk in RrdReader(rrd).stream():
        d = chunk.to_record_batch().to_pydict()
        for key in ("Transform3D:child_frame", "CoordinateFrame:frame"):
            for v in d.get(key, []):
                for name in frames:
                    if chunk.entity_path.startswith(f"/robot/{name}/arm/"):
                        frames[name].update(v if isinstance(v, list) else [v])
    ents = entities(rrd)
    for name in frames:
        assert ents[f"/robot/{name}/arm/measured/joints/panda_joint1"] == 13  # 60 Hz over 0.2 s, and the last row
        assert frames[name] and all(f.startswith(f"robot/{name}/") for f in frames[name]), frames[name]
    assert_no_single_paths(ents)


def test_fleet_recording_renders_headless(fleet_rrd: tuple[Path, dict], tmp_path: Path) -> None:
    """`rerun FILE --headless --screenshot-to` (on loopback, a window size given) makes a picture that is not blank."""
    png = tmp_path / "fleet.png"
    args = ["--headless", "--bind", "127.0.0.1", "--port", "0", "--window-size", "1600x1000", "--screenshot-to"]
    res = subprocess.run([rerun_executable(), str(fleet_rrd[0]), *args, str(png)], capture_output=True, text=True,
                         timeout=120)
    no_adapter = "No graphics adapter" in res.stderr or ("Vulkan" in res.stderr and not png.exists())
    if res.returncode and no_adapter:
        pytest.skip(f"the headless Rerun viewer cannot start here: {res.stderr.strip().splitlines()[-1]}")
    assert res.returncode == 0, res.stderr[-2000:]
    std, colours = png_stats(png)
    assert std > 10 and colours > 200, (std, colours)
