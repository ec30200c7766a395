"""A URDF robot in 3D in a Rerun recording: its meshes once, its joint transforms batch by batch.

Two copies of the URDF, each loaded with rerun's own URDF loader (`rerun.urdf.UrdfTree`) under
its own entity path and frame prefix (telemetry.blueprint.arm_path):

    /arm/measured/...   the measured arm (q): the URDF's visual meshes, as they are
    /arm/reference/...  the reference pose (q_ref): a translucent blue ghost of the collision
                        meshes (a link without any: its visual ones); a second copy of the
                        visual meshes would double the recording's size
    /arm/{copy}/joints/{joint}   one Transform3D per URDF joint: static for fixed joints and the
                        locked ones (robot_fixed), temporal for the actuated ones (robot_joints)

Both copies hang from the frame "world" (telemetry.blueprint.ARM_FRAME), which the 3D view
looks from. The joint transforms come from rerun's kinematics
(`UrdfJoint.compute_transform_columns`, float32) and go out with `send_columns`, one call per
joint and copy for each batch of rows, down-sampled to `rate_hz` of sim time: the first row of
every 1/rate_hz bin, and the last row written at finish().

The robot comes from the sink's metadata (`robot_metadata`): `robot`, `robot_urdf`,
`robot_joints` (JSON list, the order of q[0..n-1]), `robot_fixed` (JSON object). A URDF that
is not at its path (a log from another host) is looked for in this machine's
example-robot-data (`find_urdf`). `package://PKG/...` mesh paths are resolved here, offline
(`resolve_package`), and the loader reads a copy of the URDF whose mesh paths are absolute:
rerun's loader itself only looks in ROS_PACKAGE_PATH / AMENT_PREFIX_PATH. Nothing here imports
pinocchio.
"""

from __future__ import annotations

import contextlib
import glob
import importlib.metadata
import importlib.util
import json
import math
import os
import re
import sys
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr

from telemetry.blueprint import ARM_COPIES, ARM_FRAME, arm_path, time_columns

_PLAIN = re.compile(r"[A-Za-z0-9_.-]{1,128}")

__all__ = ["DEFAULT_RATE_HZ", "GHOST_RGBA", "METADATA_KEYS", "Arm3D", "RobotSpec", "example_robot_data_dirs",
           "find_urdf", "open_arm", "reach_m", "resolve_package", "robot_metadata"]

DEFAULT_RATE_HZ = 60.0  # joint transforms per second of sim time (the rows come at the loop rate)
GHOST_RGBA = (90, 160, 255, 90)  # the reference pose: translucent blue
METADATA_KEYS = ("robot", "robot_urdf", "robot_joints", "robot_fixed")
_GHOST_ARCHETYPES = ("Boxes3D", "Cylinders3D", "Capsules3D", "Ellipsoids3D")  # URDF primitives: their colors


@dataclass(frozen=True)
class RobotSpec:
    """The robot a run used, from its metadata.

    Attributes
    ----------
    name : str
        The preset robot name ("panda", "ur5").
    urdf : str
        The URDF path at run time.
    joints : tuple of str
        The actuated joints, in the order of the telemetry arrays q[0..n-1].
    fixed : dict
        Joints locked at a constant value (rad or m), e.g. the Panda's fingers.
    """

    name: str
    urdf: str
    joints: tuple[str, ...]
    fixed: dict[str, float] = field(default_factory=dict)


def robot_metadata(metadata: Mapping[str, str]) -> RobotSpec | None:
    """The robot in a sink's metadata; None when there is none (the paper's 2-DOF arm).

    Raises ValueError (one line) for keys that are there but malformed.
    """
    name = str(metadata.get("robot", "") or "").strip()
    if not name:
        return None
    urdf = str(metadata.get("robot_urdf", "") or "")
    try:
        joints = json.loads(metadata.get("robot_joints", "") or "null")
        fixed = json.loads(metadata.get("robot_fixed", "") or "{}")
    except json.JSONDecodeError as exc:
        raise ValueError(f"robot {name!r}: robot_joints / robot_fixed are not JSON ({exc})") from None
    if not isinstance(joints, list) or not joints or not all(isinstance(j, str) for j in joints):
        raise ValueError(f"robot {name!r}: robot_joints is not a JSON list of joint names")
    if not isinstance(fixed, dict) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                              for v in fixed.values()):
        raise ValueError(f"robot {name!r}: robot_fixed is not a JSON object of joint values")
    return RobotSpec(name, urdf, tuple(joints), {str(k): float(v) for k, v in fixed.items()})


# -- finding files ------------------------------------------------------------------------------------


def _env_dirs(var: str, *tail: str) -> Iterator[Path]:
    for root in os.environ.get(var, "").split(os.pathsep):
        if root:
            yield Path(root, *tail)


def _share_dirs() -> Iterator[Path]:
    """Install prefixes' share/ directories: AMENT_PREFIX_PATH, cmeel's prefix on sys.path, sys.prefix, robotpkg."""
    yield from _env_dirs("AMENT_PREFIX_PATH", "share")
    for entry in sys.path:
        if entry:
            yield Path(entry, "cmeel.prefix", "share")
    yield Path(sys.prefix, "share")
    yield Path("/opt/openrobots/share")


def example_robot_data_dirs() -> list[Path]:
    """This machine's example-robot-data directories (holding robots/), found without importing it.

    From the installed distribution's file list (the cmeel wheel), a Python module
    `example_robot_data` (robotpkg), ROS_PACKAGE_PATH, and the share/ directories of
    AMENT_PREFIX_PATH, cmeel's prefix, sys.prefix and /opt/openrobots.
    """
    found: list[Path] = []
    with contextlib.suppress(importlib.metadata.PackageNotFoundError):
        dist = importlib.metadata.distribution("example-robot-data")
        for f in dist.files or ():
            if f.as_posix().endswith("share/example-robot-data/package.xml"):
                found.append(Path(str(dist.locate_file(f))).parent)
    with contextlib.suppress(ImportError, ValueError):
        spec = importlib.util.find_spec("example_robot_data")
        for loc in (spec.submodule_search_locations or []) if spec is not None else []:
            # robotpkg's module sits in lib/pythonX.Y/site-packages of the prefix whose share/ holds the data
            found += [Path(loc).parents[3] / "share" / "example-robot-data"]
    found += list(_env_dirs("ROS_PACKAGE_PATH", "example-robot-data"))
    found += [d / "example-robot-data" for d in _share_dirs()]
    out: list[Path] = []
    for d in found:
        with contextlib.suppress(OSError):
            d = d.resolve()
            if (d / "robots").is_dir() and d not in out:
                out.append(d)
    return out


def find_urdf(spec: RobotSpec) -> tuple[Path | None, str]:
    """The URDF file of spec, and a note: its own path, else the same robot in this machine's example-robot-data.

    Tried there: the path below the log's `robots/` (e.g. panda_description/urdf/panda.urdf),
    then a `*/urdf/` file of the same name, then `<robot>.urdf` / `<robot>_robot.urdf`.
    (None, why) when nothing is found.
    """
    given = Path(spec.urdf) if spec.urdf else None
    if given is not None and given.is_file():
        return given, ""
    names: list[str] = []
    if given is not None:
        parts = given.parts
        if "robots" in parts:
            below = parts[len(parts) - parts[::-1].index("robots"):]
            if below and all(_plain(x) for x in below):
                names.append("/".join(glob.escape(x) for x in below))
        if _plain(given.name):
            names.append(f"*/urdf/{glob.escape(given.name)}")
    if _plain(spec.name):  # a log's names are data: never a glob pattern or a path out of robots/
        names += [f"*/urdf/{glob.escape(spec.name)}.urdf", f"*/urdf/{glob.escape(spec.name)}_robot.urdf"]
    for base in example_robot_data_dirs():
        for pattern in names:
            hit = sorted(p for p in (base / "robots").glob(pattern) if p.is_file())
            if hit:
                where = f"{spec.urdf} is not here" if spec.urdf else "no robot_urdf"
                return hit[0], f"{where}; using {hit[0]}"
    what = f"{spec.urdf} not found" if spec.urdf else "no robot_urdf"
    return None, f"{what}, and no {spec.name!r} robot in this machine's example-robot-data"


def _plain(name: str) -> bool:
    """A plain file or package name: letters, digits, _ . - only, not . or .., at most 128 characters."""
    return bool(_PLAIN.fullmatch(name)) and name not in (".", "..")


def resolve_package(pkg: str, near: Path | None = None) -> Path | None:
    """The directory of ROS package pkg (what `package://pkg/` stands for), offline; None if not found.

    An ancestor directory of `near` (the URDF) named pkg, then ROS_PACKAGE_PATH/pkg,
    then <prefix>/share/pkg for the prefixes of AMENT_PREFIX_PATH, cmeel, sys.prefix and
    /opt/openrobots, then (for example-robot-data) example_robot_data_dirs().
    """
    if not _plain(pkg):  # package://../x or package://a/b is no package name
        return None
    cands: list[Path] = [a for a in (near.resolve().parents if near is not None else ()) if a.name == pkg]
    cands += list(_env_dirs("ROS_PACKAGE_PATH", pkg))
    cands += [d / pkg for d in _share_dirs()]
    for d in cands:
        if d.is_dir():
            return d
    if pkg == "example-robot-data":
        dirs = example_robot_data_dirs()
        return dirs[0] if dirs else None
    return None


def _localize(src: Path, dst: Path) -> list[str]:
    """Write src to dst with every mesh path absolute (package:// resolved, relative ones joined to src's
    directory); returns the mesh files that do not exist (rerun's loader skips them with a warning)."""
    tree = ET.parse(src)
    packages: dict[str, Path | None] = {}
    missing: list[str] = []
    for mesh in tree.iter("mesh"):
        name = mesh.get("filename", "")
        if name.startswith("package://"):
            pkg, _, rel = name[len("package://"):].partition("/")
            if pkg not in packages:
                packages[pkg] = resolve_package(pkg, src)
            root = packages[pkg]
            path = root / rel if root is not None else None
        elif name.startswith("file://"):
            path = Path(name[len("file://"):])
        elif "://" in name:
            path = None
        else:
            path = src.parent / name
        if path is None or not path.is_file():
            missing.append(name)
            continue
        mesh.set("filename", str(path.resolve()))
    tree.write(dst, encoding="utf-8", xml_declaration=True)
    return missing


# -- the arm -----------------------------------------------------------------------------------------


def _rest_values(joint: rr.urdf.UrdfJoint, value: float | None) -> np.ndarray:
    """A non-actuated joint's values: value, else zero (an identity quaternion for floating / spherical)."""
    vals = np.zeros(joint.num_values)
    if joint.joint_type in ("floating", "spherical"):
        vals[-1] = 1.0
    elif value is not None and joint.num_values == 1:
        vals[0] = value
    return vals


class Arm3D:
    """The robot of spec in the recording rec: the static model now, joint transforms on write().

    rate_hz: joint transforms per second of sim time (None or 0: every row). Raises
    ValueError when a joint of spec is not a one-value joint of the URDF, and whatever
    rerun's loader raises for an unreadable URDF. Not thread-safe.

    Attributes
    ----------
    urdf : Path
        The URDF file used.
    reach_m : float
        The longest chain of joint offsets from the root link (m): the robot's size.
    missing : list of str
        Mesh files of the URDF that were not found (those links show without them).
    samples_written : int
        Poses sent (each: every actuated joint of both copies).
    """

    def __init__(self, rec: rr.RecordingStream, spec: RobotSpec, urdf: str | os.PathLike,
                 rate_hz: float | None = DEFAULT_RATE_HZ, prefix: str = "") -> None:
        self.rec = rec
        self.prefix = prefix  # a fleet robot's entity path prefix (telemetry.blueprint.robot_prefix), else ""
        self.spec = spec
        self.urdf = Path(urdf)
        self.rate_hz = float(rate_hz) if rate_hz else 0.0
        self.samples_written = 0
        self._last_bin: int | None = None
        self._tail: np.ndarray | None = None  # the newest row written, when it was not sent
        with tempfile.TemporaryDirectory(prefix="rt-ctrl-urdf-") as tmp:
            local = Path(tmp) / self.urdf.name
            self.missing = _localize(self.urdf, local)
            # a fleet robot's frames carry its prefix too: frame names are one namespace per recording
            frames = prefix.strip("/") + "/" if prefix else ""
            self.trees = {c: rr.urdf.UrdfTree.from_file_path(local, self._path(c), frame_prefix=f"{frames}{c}/",
                                                             static_transform_entity_path=self._path(c, "tf_static"))
                          for c in ARM_COPIES}
            self._joints = {c: self._actuated(tree) for c, tree in self.trees.items()}
            unknown = sorted(set(spec.fixed) - {j.name for j in self.trees["measured"].joints()})
            if unknown:
                more = f" ... ({len(unknown) - 5} more)" if len(unknown) > 5 else ""
                raise ValueError(f"robot {spec.name[:64]!r}: robot_fixed names joints not in {self.urdf.name}: "
                                 f"{unknown[:5]}{more}")
            for copy in ARM_COPIES:
                self._log_model(copy)
        self.reach_m = reach_m(self.trees["measured"])

    def _actuated(self, tree: rr.urdf.UrdfTree) -> list[rr.urdf.UrdfJoint]:
        joints = []
        for name in self.spec.joints:
            j = tree.get_joint_by_name(name)
            if j is None or j.num_values != 1:
                what = "not a joint" if j is None else f"a {j.joint_type} joint"
                raise ValueError(f"robot {self.spec.name!r}: {name!r} is {what} of {self.urdf.name}")
            joints.append(j)
        return joints

    def _log_model(self, copy: str) -> None:
        """One copy's geometry (visual: measured; collision, tinted: reference), its root and its rest joints."""
        tree, rec = self.trees[copy], self.rec
        links = {tree.root_link().name} | {j.child_link for j in tree.joints()}
        collision = {p for link in links for p in tree.get_collision_geometry_paths(link)}
        if copy == "measured":
            drop = collision
        else:  # the ghost: collision geometry; a link without any keeps its visual geometry
            drop = {p for link in links if tree.get_collision_geometry_paths(link)
                    for p in tree.get_visual_geometry_paths(link)}
        tinted: dict[str, str] = {}
        chunks = []
        for chunk in tree.stream(include_joint_transforms=False):
            path = chunk.entity_path
            if path in drop:
                continue
            chunks.append(chunk)
            if copy == "reference":
                names = chunk.to_record_batch().schema.names
                arch = next((n.split(":", 1)[0] for n in names if n in ("Asset3D:blob", *(
                    f"{a}:colors" for a in _GHOST_ARCHETYPES))), None)
                if arch is not None:
                    tinted[path] = arch
        rec.send_chunks(chunks)
        for path, arch in tinted.items():
            if arch == "Asset3D":
                rec.log(path, rr.Asset3D.from_fields(albedo_factor=GHOST_RGBA), static=True)
            else:
                rec.log(path, getattr(rr, arch).from_fields(colors=[GHOST_RGBA]), static=True)
        prefix = tree.frame_prefix or ""
        rec.log(self._path(copy), rr.Transform3D(parent_frame=ARM_FRAME, child_frame=prefix + tree.root_link().name),
                static=True)
        actuated = set(self.spec.joints)
        for j in tree.joints():
            if j.name not in actuated:
                rec.log(self._joint_path(copy, j.name),
                        j.compute_transform(_rest_values(j, self.spec.fixed.get(j.name)), clamp=False), static=True)

    def _path(self, copy: str, *parts: str) -> str:
        return self.prefix + arm_path(copy, *parts)

    def _joint_path(self, copy: str, joint: str) -> str:
        return self._path(copy, "joints", rr.escape_entity_path_part(joint))

    def _pick(self, t: np.ndarray) -> np.ndarray:
        """Rows to send: the first of each 1/rate_hz bin of sim time (all rows when rate_hz is 0)."""
        if not self.rate_hz:
            return np.ones(len(t), dtype=bool)
        b = np.floor(np.asarray(t, dtype=np.float64) * self.rate_hz + 1e-9).astype(np.int64)
        prev = np.empty_like(b)
        prev[0] = b[0] - 1 if self._last_bin is None else self._last_bin
        prev[1:] = b[:-1]
        self._last_bin = int(b[-1])
        return b != prev

    def write(self, rows: np.ndarray) -> None:
        """Send the poses of a batch of row_dtype rows (q: measured, q_ref: reference), down-sampled."""
        if len(rows) == 0:
            return
        keep = self._pick(rows["t"])
        self._tail = None if keep[-1] else rows[-1:].copy()
        if keep.any():
            self._send(rows[keep])

    def finish(self) -> None:
        """Send the last row written if down-sampling left it out (the run's final pose)."""
        if self._tail is not None:
            tail, self._tail = self._tail, None
            self._send(tail)

    def _send(self, rows: np.ndarray) -> None:
        times = time_columns(rows["t"], rows["tick"])
        for copy, name in zip(ARM_COPIES, ("q", "q_ref"), strict=True):
            values = np.asarray(rows[name], dtype=np.float64)
            for k, joint in enumerate(self._joints[copy]):
                self.rec.send_columns(self._joint_path(copy, joint.name), times,
                                      joint.compute_transform_columns(values[:, k], clamp=False))
        self.samples_written += len(rows)


def reach_m(tree: rr.urdf.UrdfTree | str | os.PathLike) -> float:
    """The longest chain of joint offsets from the root link (m): a robot's size, to place the 3D view's eye."""
    if not isinstance(tree, rr.urdf.UrdfTree):
        tree = rr.urdf.UrdfTree.from_file_path(tree)
    parent = {j.child_link: (j.parent_link, math.dist((0.0, 0.0, 0.0), j.origin_xyz)) for j in tree.joints()}
    memo: dict[str, float] = {}

    def depth(link: str) -> float:
        if link not in memo:
            up = parent.get(link)
            memo[link] = 0.0 if up is None else depth(up[0]) + up[1]
        return memo[link]

    return max((depth(link) for link in parent), default=1.0)


def open_arm(rec: rr.RecordingStream, metadata: Mapping[str, str], n_joints: int,
             rate_hz: float | None = DEFAULT_RATE_HZ, prefix: str = "") -> tuple[Arm3D | None, str]:
    """The robot of metadata in rec, and a one-line note; never raises. prefix: a fleet robot's entity paths.

    (None, "") without a robot; (None, why) when the 3D view cannot be built (the caller
    warns and shows the plots alone); (arm, note) otherwise, the note saying what was
    substituted or missing ("" when nothing).
    """
    try:
        spec = robot_metadata(metadata)
    except ValueError as exc:
        return None, str(exc)
    if spec is None:
        return None, ""
    if len(spec.joints) != n_joints:
        return None, f"robot {spec.name!r}: {len(spec.joints)} robot_joints for {n_joints} joints in the rows"
    urdf, note = find_urdf(spec)
    if urdf is None:
        return None, f"robot {spec.name!r}: {note}"
    try:
        arm = Arm3D(rec, spec, urdf, rate_hz, prefix)
    except Exception as exc:  # the 3D view is an extra: a run or a replay goes on without it
        return None, f"robot {spec.name!r}: {urdf}: {type(exc).__name__}: {exc}"
    notes = [note] if note else []
    if arm.missing:
        notes.append(f"{len(arm.missing)} mesh files not found (e.g. {arm.missing[0]})")
    return arm, "; ".join(notes)
