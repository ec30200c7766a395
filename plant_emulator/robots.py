"""Robot arms from their URDF descriptions: pinocchio reads them, plant_emulator.rigid steps them.

The descriptions are those of the `example-robot-data` package (PyPI; URDFs and meshes are in
the wheel, nothing is downloaded). Both packages are the `[robots]` extra:
``pip install 'rt-ctrl[robots]'``. A robot here is a fixed-base tree of revolute joints; joints
that the robot has but the controller does not drive (the Panda's fingers) are locked at a value
and their links' inertia joins the link they hang from (pinocchio.buildReducedModel).
"""

from __future__ import annotations

import functools
import json
import os
import sys
import sysconfig
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from plant_emulator import rigid

EXTRA_HINT = "install the robots extra: pip install 'rt-ctrl[robots]' (pinocchio and example-robot-data)"
DATA_SUBDIR = Path("cmeel.prefix") / "share" / "example-robot-data" / "robots"


@dataclass(frozen=True)
class RobotSpec:
    """A robot of example-robot-data: its URDF (relative to the package's robots directory), the
    joints locked at a value, and a home posture inside its limits (rad)."""

    name: str
    urdf: str
    home: tuple[float, ...]
    locked: dict[str, float] = field(default_factory=dict)
    label: str = ""


ROBOTS: dict[str, RobotSpec] = {
    "panda": RobotSpec("panda", "panda_description/urdf/panda.urdf",
                       (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785),
                       {"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0}, "Franka Emika Panda, 7 joints"),
    "ur5": RobotSpec("ur5", "ur_description/urdf/ur5_robot.urdf",
                     (0.0, -1.571, 1.571, -1.571, -1.571, 0.0), {}, "Universal Robots UR5, 6 joints"),
}
ROBOT_JOINTS = {"panda": 7, "ur5": 6}


class RobotError(ValueError):
    """A robot that cannot be loaded (the extra is missing, a file is unreadable), in one line."""


def data_dir() -> Path:
    """example-robot-data's robots directory (its URDFs and meshes); RobotError if it is not installed."""
    roots = [sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"], *sys.path]
    for root in dict.fromkeys(roots):
        d = Path(root) / DATA_SUBDIR
        if d.is_dir():
            return d
    raise RobotError(f"example-robot-data is not installed: {EXTRA_HINT}")


def urdf_path(name: str) -> Path:
    """The URDF file of a robot in ROBOTS."""
    path = data_dir() / ROBOTS[name].urdf
    if not path.is_file():
        raise RobotError(f"robot {name}: {path.name} is missing from example-robot-data ({EXTRA_HINT})")
    return path


def _pin():  # type: ignore[no-untyped-def]
    try:
        import pinocchio
    except ImportError:
        raise RobotError(f"pinocchio is not installed: {EXTRA_HINT}") from None
    return pinocchio


@functools.lru_cache(maxsize=8)
def pin_model(name: str):  # type: ignore[no-untyped-def]
    """The robot's pinocchio Model with its locked joints removed (cached; do not modify it)."""
    pin = _pin()
    spec = ROBOTS[name]
    path = urdf_path(name)
    try:
        full = pin.buildModelFromUrdf(os.fspath(path))
    except (RuntimeError, ValueError, OSError) as exc:
        raise RobotError(f"robot {name}: pinocchio cannot read {path.name}: {exc}") from None
    if not spec.locked:
        model = full
    else:
        q_lock = pin.neutral(full)
        ids = []
        for joint, value in spec.locked.items():
            jid = full.getJointId(joint)
            ids.append(jid)
            q_lock[full.idx_qs[jid]] = value
        model = pin.buildReducedModel(full, ids, q_lock)
    if model.nq != model.nv or model.nv != ROBOT_JOINTS[name]:
        raise RobotError(f"robot {name}: expected {ROBOT_JOINTS[name]} revolute joints, the URDF gives "
                         f"nq = {model.nq}, nv = {model.nv}")
    return model


@dataclass(frozen=True)
class Robot:
    """A robot ready for the plant: its rigid-body parameter vector and what the URDF says of its limits."""

    name: str
    joints: tuple[str, ...]
    lower: np.ndarray  # joint position limits, rad
    upper: np.ndarray
    effort: np.ndarray  # actuator torque limits, N·m
    velocity: np.ndarray  # joint velocity limits, rad/s
    home: np.ndarray
    urdf: Path
    locked: dict[str, float]

    def metadata(self) -> dict[str, str]:
        """What a log records of the robot (the `rtctrl` metadata record: a viewer rebuilds the arm from it)."""
        return {"robot": self.name, "robot_urdf": os.fspath(self.urdf), "robot_joints": json.dumps(list(self.joints)),
                "robot_fixed": json.dumps(self.locked)}


@functools.lru_cache(maxsize=8)
def robot(name: str) -> Robot:
    """The robot `name` of ROBOTS (cached)."""
    m = pin_model(name)
    spec = ROBOTS[name]
    return Robot(name, tuple(m.names[j] for j in range(1, m.njoints)), np.array(m.lowerPositionLimit),
                 np.array(m.upperPositionLimit), np.array(m.effortLimit), np.array(m.velocityLimit),
                 np.array(spec.home), urdf_path(name), dict(spec.locked))


def params(name: str, coulomb: np.ndarray, viscous: np.ndarray, mass_scale: np.ndarray | None = None,
           gravity: float | None = None) -> np.ndarray:
    """The rigid.pack parameter vector of robot `name`, with friction per joint (Coulomb N·m, viscous
    N·m·s/rad), each link's mass and rotational inertia scaled by `mass_scale` (default 1), and
    gravity's magnitude (m/s², default the URDF model's 9.81 downwards)."""
    pin = _pin()
    m = pin_model(name)
    n = m.nv
    data = m.createData()
    pin.forwardKinematics(m, data, pin.neutral(m))
    scale = np.ones(n) if mass_scale is None else np.asarray(mass_scale, float)
    parents, axes, rots, pos, masses, coms, inertias = [], [], [], [], [], [], []
    for j in range(1, m.njoints):
        S = np.array(data.joints[j].S).reshape(6)
        if np.linalg.norm(S[:3]) > 0.0 or not np.isclose(np.linalg.norm(S[3:]), 1.0):
            raise RobotError(f"robot {name}: joint {m.names[j]} is not revolute ({m.joints[j].shortname()})")
        parents.append(int(m.parents[j]) - 1)
        axes.append(S[3:])
        placement = m.jointPlacements[j]
        rots.append(np.array(placement.rotation))
        pos.append(np.array(placement.translation))
        inertia = m.inertias[j]
        masses.append(inertia.mass * scale[j - 1])
        coms.append(np.array(inertia.lever))
        inertias.append(np.array(inertia.inertia) * scale[j - 1])
    g = np.array(m.gravity.linear)
    if gravity is not None:
        g = g / np.linalg.norm(g) * gravity if np.linalg.norm(g) > 0 else np.array([0.0, 0.0, -gravity])
    return rigid.pack(parents, np.array(axes), np.array(rots), np.array(pos), np.array(masses), np.array(coms),
                      np.array(inertias), g, np.asarray(coulomb, float), np.asarray(viscous, float),
                      np.array(m.armature))
