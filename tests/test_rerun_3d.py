"""A URDF robot in 3D in Rerun (telemetry.arm3d): meshes, joint transforms against pinocchio, replay, headless render.

The Franka Panda of example-robot-data (7 actuated joints, its two fingers locked). Every recording is
read back from its .rrd with rerun.chunk.RrdReader; the render goes through the real headless viewer.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

rr = pytest.importorskip("rerun")
pin = pytest.importorskip("pinocchio")
from rerun.chunk import RrdReader  # noqa: E402
from test_rerun import assert_rrd_holds, png_stats, read_rrd, rerun_home, viewer_or_skip  # noqa: E402, F401

from telemetry import schema  # noqa: E402
from telemetry.arm3d import GHOST_RGBA, example_robot_data_dirs, find_urdf, reach_m, robot_metadata  # noqa: E402
from telemetry.blueprint import ARM_FRAME, blueprint, config_t_f  # noqa: E402
from telemetry.mcap_sink import McapSink  # noqa: E402
from telemetry.replay import render_png, replay  # noqa: E402
from telemetry.rerun_sink import RerunSink  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore:RRD file has no footer")

N = 7
RATE_HZ = 60.0
CONFIG = '[run]\nrate_hz = 1000.0\n\n[controller]\nkind = "nfppc"\nt_f = 1.0\n'
JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
FINGERS = {"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0}
LOWER = np.array([-2.9, -1.76, -2.9, -3.07, -2.9, -0.02, -2.9])
UPPER = np.array([2.9, 1.76, 2.9, -0.07, 2.9, 3.75, 2.9])
HOME = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
LINKS = [f"panda_link{i}" for i in range(8)] + ["panda_hand", "panda_leftfinger", "panda_rightfinger"]
SIZE = (1600, 1000)


def panda_urdf() -> Path:
    dirs = example_robot_data_dirs()
    if not dirs:
        pytest.skip("example-robot-data is not installed")
    return dirs[0] / "robots" / "panda_description" / "urdf" / "panda.urdf"


def panda_metadata(urdf: str | Path, robot: str = "panda") -> dict[str, str]:
    return {"controller": "nfppc", "source": "test", "robot": robot, "robot_urdf": str(urdf),
            "robot_joints": json.dumps(JOINTS), "robot_fixed": json.dumps(FINGERS)}


@pytest.fixture(scope="module")
def rows() -> np.ndarray:
    """2 s at 1 kHz: q_ref a sinusoid about the home pose, q the same 0.25 s late, both inside the joint limits."""
    count = 2000
    r = schema.empty_rows(count, N)
    r["tick"] = np.arange(count)
    r["t"] = r["tick"] * 1e-3
    amp = 0.45 * np.minimum(HOME - LOWER, UPPER - HOME)
    t = r["t"][:, None]
    r["q_ref"] = HOME + amp * np.sin(2 * np.pi * 0.5 * t + np.arange(N))
    r["q"] = HOME + amp * np.sin(2 * np.pi * 0.5 * (t - 0.25) + np.arange(N))
    assert (r["q"] > LOWER).all() and (r["q"] < UPPER).all() and (r["q_ref"] > LOWER).all()
    r["s"] = r["q"] - r["q_ref"]
    r["omega"] = 1.0
    r["psi"] = 1.0
    return r


def write_panda(path: Path, rows: np.ndarray, metadata: dict[str, str]) -> RerunSink:
    """The rows through a save-mode sink in 20-row drains (the recorder's pattern), sent every 500 rows."""
    with RerunSink(N, CONFIG, metadata, mode="save", path=path, min_batch=500, arm_hz=RATE_HZ) as sink:
        for k in range(0, len(rows), 20):
            sink.write_rows(rows[k : k + 20])
    return sink


@pytest.fixture(scope="module")
def panda_rrd(rows: np.ndarray, tmp_path_factory: pytest.TempPathFactory) -> Path:
    rrd = tmp_path_factory.mktemp("panda") / "panda.rrd"
    sink = write_panda(rrd, rows, panda_metadata(panda_urdf()))
    assert sink.arm is None or sink.arm_note == ""
    return rrd


def expected_ticks(rows: np.ndarray) -> list[int]:
    """The first row of every 1/60 s of sim time, and the last row."""
    bins = np.floor(rows["t"] * RATE_HZ + 1e-9)
    first = np.unique(bins, return_index=True)[1]
    return sorted({int(rows["tick"][k]) for k in first} | {int(rows["tick"][-1])})


# -- reading transforms back -------------------------------------------------------------------------


def read_transforms(rrd: Path) -> tuple[dict[str, tuple], dict[str, dict[str, np.ndarray]]]:
    """Transform3D rows under /arm: static ones by child frame (parent, translation, xyzw), temporal ones by child
    frame (entity, parent, tick, ns, translation, quaternion xyzw), sorted by tick."""
    static: dict[str, tuple] = {}
    parts: dict[str, list[dict]] = {}
    for chunk in RrdReader(rrd).stream():
        if not chunk.entity_path.startswith("/arm/"):
            continue
        d = chunk.to_record_batch().to_pydict()
        if "Transform3D:child_frame" not in d:
            continue
        for k, child in enumerate(d["Transform3D:child_frame"]):
            tr = (d.get("Transform3D:translation") or [None] * (k + 1))[k]
            qu = (d.get("Transform3D:quaternion") or [None] * (k + 1))[k]
            row = {"entity": chunk.entity_path, "parent": d["Transform3D:parent_frame"][k][0],
                   "t": np.array(tr[0] if tr else (0.0, 0.0, 0.0)), "q": np.array(qu[0] if qu else (0, 0, 0, 1.0))}
            if chunk.is_static:
                static[child[0]] = (row["parent"], row["t"], row["q"])
            else:
                row["tick"] = d["tick"][k]
                row["ns"] = int(np.asarray(d["sim_time"][k], dtype="timedelta64[ns]").astype(np.int64))
                parts.setdefault(child[0], []).append(row)
    temporal: dict[str, dict[str, np.ndarray]] = {}
    for child, got in parts.items():
        got.sort(key=lambda r: r["tick"])
        temporal[child] = {"entity": got[0]["entity"], "parent": got[0]["parent"],
                           "tick": np.array([r["tick"] for r in got]), "ns": np.array([r["ns"] for r in got]),
                           "t": np.array([r["t"] for r in got]), "q": np.array([r["q"] for r in got])}
    return static, temporal


def rotation(xyzw: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(xyzw, dtype=np.float64) / np.linalg.norm(xyzw)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def pose_in_world(frame: str, tick: int, static: dict, temporal: dict) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and position (m) of frame in ARM_FRAME at tick, composed from the recorded transforms."""
    R, p = np.eye(3), np.zeros(3)
    hops = 0
    while frame != ARM_FRAME:
        if frame in temporal:
            rec = temporal[frame]
            k = int(np.searchsorted(rec["tick"], tick, side="right")) - 1  # latest at tick
            assert k >= 0, f"{frame}: no transform at tick {tick}"
            parent, t, q = rec["parent"], rec["t"][k], rec["q"][k]
        else:
            parent, t, q = static[frame]
        Rj = rotation(q)
        R, p = Rj @ R, Rj @ p + np.asarray(t, dtype=np.float64)
        frame = parent
        hops += 1
        assert hops < 64, "a cycle in the recorded frames"
    return R, p


# -- the recording -----------------------------------------------------------------------------------


def test_meshes_measured_solid_reference_ghost(panda_rrd: Path) -> None:
    assets: dict[str, dict] = {}
    for chunk in RrdReader(panda_rrd).stream():
        if chunk.is_static and chunk.entity_path.startswith("/arm/"):
            d = chunk.to_record_batch().to_pydict()
            got = assets.setdefault(chunk.entity_path, {})
            for key in ("Asset3D:blob", "Asset3D:media_type", "Asset3D:albedo_factor", "Boxes3D:colors"):
                if key in d:
                    got[key] = d[key][-1]
    for link in LINKS:  # the measured arm: every link's visual mesh (Collada), with its own materials
        path = f"/arm/measured/panda/visual_geometries/{link}/visual_0"
        assert path in assets and len(assets[path]["Asset3D:blob"][0]) > 10_000, path
        assert assets[path]["Asset3D:media_type"] == ["model/vnd.collada+xml"]
        assert "Asset3D:albedo_factor" not in assets[path]
    assert not [p for p in assets if p.startswith("/arm/measured/panda/collision_geometries/")]
    ghost = {p: a for p, a in assets.items() if p.startswith("/arm/reference/panda/")}
    meshes = [p for p, a in ghost.items() if "Asset3D:blob" in a]
    assert len(meshes) == 9  # link0..7 and the hand: their collision meshes (STL) ...
    assert all("/collision_geometries/mesh/" in p and ghost[p]["Asset3D:media_type"] == ["model/stl"] for p in meshes)
    for p in meshes:  # ... tinted translucent: 0xRRGGBBAA
        r, g, b, a = GHOST_RGBA
        assert ghost[p]["Asset3D:albedo_factor"] == [(r << 24) | (g << 16) | (b << 8) | a], p
    boxes = [p for p, a in ghost.items() if "Boxes3D:colors" in a]
    assert len(boxes) == 8 and all(ghost[p]["Boxes3D:colors"] == [(r << 24) | (g << 16) | (b << 8) | a]
                                   for p in boxes)  # the fingers' collision boxes
    assert not [p for p in ghost if "/visual_geometries/" in p]  # every Panda link has collision geometry


def test_joint_transforms_at_the_expected_times_match_pinocchio(panda_rrd: Path, rows: np.ndarray) -> None:
    static, temporal = read_transforms(panda_rrd)
    want = expected_ticks(rows)
    assert len(want) == 121  # 2 s at 60 Hz, and the last row
    for copy in ("measured", "reference"):
        for i, name in enumerate(JOINTS):
            rec = temporal[f"{copy}/panda_link{i + 1}"]
            assert rec["entity"] == f"/arm/{copy}/joints/{name}" and rec["parent"] == f"{copy}/panda_link{i}"
            assert rec["tick"].tolist() == want, (copy, name)
            np.testing.assert_array_equal(rec["ns"], np.rint(rows["t"][want] * 1e9).astype(np.int64))
        assert static[f"{copy}/panda_link0"][0] == ARM_FRAME  # both copies hang from the view's frame
        for finger in ("leftfinger", "rightfinger"):  # locked (robot_fixed): static
            assert static[f"{copy}/panda_{finger}"][0] == f"{copy}/panda_hand"
    assert set(temporal) == {f"{c}/panda_link{i}" for c in ("measured", "reference") for i in range(1, 8)}

    model = pin.buildModelFromUrdf(str(panda_urdf()))
    data = model.createData()
    tcp = model.getFrameId("panda_hand_tcp")
    for tick in want[:: len(want) // 6] + [want[-1]]:
        for copy, field in (("measured", "q"), ("reference", "q_ref")):
            q = pin.neutral(model)
            for i, name in enumerate(JOINTS):
                q[model.joints[model.getJointId(name)].idx_q] = rows[field][tick, i]
            pin.framesForwardKinematics(model, data, q)
            M = data.oMf[tcp]
            R, p = pose_in_world(f"{copy}/panda_hand_tcp", tick, static, temporal)
            np.testing.assert_allclose(p, M.translation, rtol=0, atol=1e-6)
            np.testing.assert_allclose(R, M.rotation, rtol=0, atol=1e-6)
    # the ghost is the reference pose, not the measured one
    Rm, pm = pose_in_world("measured/panda_hand_tcp", want[30], static, temporal)
    Rr, pr = pose_in_world("reference/panda_hand_tcp", want[30], static, temporal)
    assert np.linalg.norm(pm - pr) > 0.05


def test_rows_and_plots_are_as_without_a_robot(panda_rrd: Path, rows: np.ndarray) -> None:
    data = read_rrd(panda_rrd)
    assert_rrd_holds(data, rows, n=N)
    assert "/events" not in data  # nothing to warn about
    props = {c.entity_path: c.to_record_batch().to_pydict() for c in RrdReader(panda_rrd).stream() if c.is_static}
    info = props["/__properties/rtctrl"]
    assert info["arm3d"][0][0] == str(panda_urdf()) and info["robot"][0][0] == "panda"


def test_no_robot_no_3d(tmp_path: Path) -> None:
    rrd = tmp_path / "two.rrd"
    with RerunSink(2, CONFIG, {"controller": "nfppc"}, mode="save", path=rrd) as sink:
        sink.write_rows(schema.empty_rows(10, 2))
    assert sink.arm is None and sink.arm_note == ""
    assert not [c for c in RrdReader(rrd).stream() if c.entity_path.startswith("/arm")]


@pytest.mark.parametrize("change, why", [
    ({"robot_joints": json.dumps(JOINTS[:6])}, "6 robot_joints for 7 joints"),
    ({"robot_joints": "[not json"}, "not JSON"),
    ({"robot_joints": json.dumps(JOINTS[:6] + ["elbow"])}, "'elbow' is not a joint of panda.urdf"),
    ({"robot_joints": json.dumps(JOINTS[:6] + ["panda_joint8"])}, "'panda_joint8' is a fixed joint"),
    ({"robot_fixed": json.dumps({"gripper": 0.0})}, "robot_fixed names joints not in panda.urdf"),
    ({"robot": "nosuchbot", "robot_urdf": "/nowhere/nosuchbot.urdf"}, "no 'nosuchbot' robot in this machine"),
])
def test_a_robot_that_cannot_be_drawn_warns_and_keeps_the_plots(tmp_path: Path, rows: np.ndarray, change: dict,
                                                                 why: str) -> None:
    rrd = tmp_path / "bad.rrd"
    sink = write_panda(rrd, rows[:100], {**panda_metadata(panda_urdf()), **change})
    assert sink.arm is None and why in sink.arm_note
    data = read_rrd(rrd)
    assert_rrd_holds(data, rows[:100], n=N)
    assert data["/events"]["level"].tolist() == ["WARN"] and data["/events"]["tick"].tolist() == [0]
    assert data["/events"]["text"][0].startswith("arm3d: no 3D view: ") and why in data["/events"]["text"][0]
    assert not [c for c in RrdReader(rrd).stream() if c.entity_path.startswith("/arm")]


def test_find_urdf_elsewhere_and_metadata() -> None:
    here = panda_urdf()
    assert robot_metadata({}) is None and robot_metadata({"robot": ""}) is None
    elsewhere = "/other/host/share/example-robot-data/robots/panda_description/urdf/panda.urdf"
    spec = robot_metadata(panda_metadata(elsewhere))
    assert spec is not None and spec.joints == tuple(JOINTS) and spec.fixed == FINGERS
    got, note = find_urdf(spec)
    assert got == here and "is not here; using" in note
    spec = robot_metadata({**panda_metadata(""), "robot": "panda"})
    assert spec is not None and find_urdf(spec)[0] == here  # by the robot's name
    assert find_urdf(robot_metadata(panda_metadata(here)))[0] == here


# -- replay and the picture --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def replayed(rows: np.ndarray, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """An MCAP log of the Panda run, written on 'another host' (its URDF path does not exist here), replayed."""
    d = tmp_path_factory.mktemp("replay")
    log = d / "panda.mcap"
    sink = McapSink(log, N, CONFIG, panda_metadata("/other/host/robots/panda_description/urdf/panda.urdf"),
                    fsync=False)
    for k in range(0, len(rows), 500):
        sink.write_rows(rows[k : k + 500])
    sink.close()
    summary = replay(log, rrd=d / "panda.rrd", arm_hz=RATE_HZ)
    return d / "panda.rrd", summary


def test_replay_of_a_log_from_another_host_shows_the_arm(replayed: tuple[Path, dict], panda_rrd: Path,
                                                         rows: np.ndarray) -> None:
    rrd, summary = replayed
    assert summary["arm3d"] == str(panda_urdf()) and "3D view: /other/host/" in summary["message"]
    assert summary["n_joints"] == N and summary["rows"] == len(rows)
    assert_rrd_holds(read_rrd(rrd), rows, n=N)
    static, temporal = read_transforms(rrd)
    static0, temporal0 = read_transforms(panda_rrd)  # the same poses as the live sink's
    assert set(temporal) == set(temporal0) and set(static) == set(static0)
    for child, rec in temporal.items():
        assert rec["tick"].tolist() == temporal0[child]["tick"].tolist()
        np.testing.assert_array_equal(rec["q"], temporal0[child]["q"])
    events = read_rrd(rrd)["/events"]
    assert events["level"].tolist() == ["INFO"] and "is not here; using" in events["text"][0]


def without_the_arm(rrd: Path, out: Path) -> Path:
    """The same recording and blueprint without the /arm entities (what the 3D view shows with no robot in it)."""
    reader = RrdReader(rrd)
    (info,) = reader.recordings()
    rec = rr.RecordingStream(info.application_id, recording_id=info.recording_id + "-bare")
    rec.save(out)
    rec.send_blueprint(blueprint(N, config_t_f(CONFIG), arm_reach_m=reach_m(panda_urdf())), make_active=True,
                       make_default=True)  # what the sink sent
    rec.send_chunks(reader.stream().drop(content="/arm/**"))
    rec.flush()
    rec.disconnect()
    return out


def test_rendered_arm_is_visible_beside_the_plots(replayed: tuple[Path, dict], tmp_path: Path) -> None:
    rrd, _ = replayed
    png, bare_png = tmp_path / "panda.png", tmp_path / "bare.png"
    try:
        got = render_png(rrd, png, size=SIZE)
    except Exception as exc:
        viewer_or_skip(exc)
    views = got["views"]
    assert "arm: q (solid), q_ref (ghost)" in views
    assert {f"joint {i}" for i in range(N)} | {f"joint {i}: q vs q_ref (rad)" for i in range(N)} <= set(views)
    assert not any(views.values()), {k: v for k, v in views.items() if v}
    std, colours = png_stats(png)
    assert std > 10 and colours > 1000, (std, colours)
    render_png(without_the_arm(rrd, tmp_path / "bare.rrd"), bare_png, size=SIZE)
    from PIL import Image

    a = np.asarray(Image.open(png).convert("RGB")).astype(np.int32)
    b = np.asarray(Image.open(bare_png).convert("RGB")).astype(np.int32)
    w, h = SIZE
    box = (slice(int(0.08 * h), int(0.7 * h)), slice(int(0.02 * w), int(0.36 * w)))  # inside the 3D view
    changed = (np.abs(a[box] - b[box]).max(axis=2) > 40).mean()
    assert changed > 0.05, changed  # the arm covers part of the view

    def blue(img: np.ndarray) -> float:  # the share of the ghost's tint
        return float(((img[..., 2] - img[..., 0] > 60) & (img[..., 2] > 150)).mean())

    assert blue(a[box]) > 0.005 and blue(b[box]) < 0.001, (blue(a[box]), blue(b[box]))  # the ghost's tint
    plots = (slice(int(0.1 * h), int(0.7 * h)), slice(int(0.45 * w), w))  # the joints' plots: the same in both
    assert (np.abs(a[plots] - b[plots]).max(axis=2) > 40).mean() < 0.01


def test_a_logs_robot_names_are_never_glob_patterns_or_paths_out_of_the_package() -> None:
    from telemetry.arm3d import RobotSpec, resolve_package

    hostile = RobotSpec("../../../../../../../../**/nothing", "/nonexistent/robots/../../**/x.urdf", ("a",))
    path, note = find_urdf(hostile)
    assert path is None and "not found" in note
    assert resolve_package("..", Path("/tmp/x.urdf")) is None and resolve_package("a/b") is None
    # a plain name still finds this machine's copy of a log from elsewhere
    path, note = find_urdf(RobotSpec("panda", "/elsewhere/robots/panda_description/urdf/panda.urdf", ("a",)))
    assert path is not None and path.name == "panda.urdf" and "using" in note
