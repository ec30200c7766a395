"""The Rerun layout of a run: entity paths, timelines and the default blueprint (no sink, no I/O).

Entity paths, joints numbered from 0 as in the row arrays:

    /joint/{i}/s  /joint/{i}/omega (+ω, −ω)  /joint/{i}/psi  /joint/{i}/eps
    /joint/{i}/tau  /joint/{i}/q  /joint/{i}/q_ref
    /joint/{i}/theta (θ = ψ s, eq. 19: what the envelope bounds)  /joint/{i}/events/{kind}
    /loop/lateness_us  /loop/compute_us  /loop/state_age_us  /events  /config
    /arm/measured/...  /arm/reference/...   (a URDF robot: telemetry.arm3d)

A robot of a fleet (telemetry.fleet_view) has the same paths under its prefix
`/robot/{name}` (robot_prefix), plus `/robot/{name}/envelope_ratio` (max_i |s_i|/ω_i), and
the fleet has `/fleet/envelope_limit` (the 1.0 line).

Timelines: `sim_time` (duration, s) and `tick` (sequence). telemetry.rerun_sink writes these
paths; `blueprint()` lays them out, `fleet_blueprint()` a fleet's (public rerun-sdk 0.46 blueprint
API only).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from rerun.blueprint.encodings import TextLogColumn, TimelineColumn

from telemetry import schema

SIM_TIME = "sim_time"
TICK = "tick"
EVENTS_PATH = "/events"
CONFIG_PATH = "/config"
LOOP_PATHS = ("/loop/lateness_us", "/loop/compute_us", "/loop/state_age_us")
ARM_PATH = "/arm"
ARM_FRAME = "world"  # the 3D view's frame: both copies of the robot hang from it
ARM_COPIES = ("measured", "reference")  # q (solid) and q_ref (ghost)
ROBOT_PATH = "/robot"  # a fleet: each robot's entities under /robot/{name}
ENVELOPE_RATIO = "envelope_ratio"  # a fleet robot's max_i |s_i|/omega_i, under its prefix
FLEET_LIMIT_PATH = "/fleet/envelope_limit"  # the 1.0 line of the fleet overview
FLEET_TABS_ABOVE = 4  # more robots than this: one tab per robot instead of one column


def robot_prefix(robot: str) -> str:
    """Entity path prefix of a fleet robot, e.g. robot_prefix("left") == "/robot/left" (the name escaped)."""
    if not isinstance(robot, str) or not robot:
        raise ValueError(f"a robot name is a non-empty string, not {robot!r}")
    return f"{ROBOT_PATH}/{rr.escape_entity_path_part(robot)}"


def joint_path(i: int, name: str, prefix: str = "") -> str:
    """Entity path of a per-joint series, e.g. joint_path(0, "s") == "/joint/0/s"; prefix: a fleet robot's."""
    return f"{prefix}/joint/{i}/{name}"


def arm_path(copy: str, *parts: str) -> str:
    """Entity path under one copy of the robot ("measured" or "reference"), e.g. arm_path("measured", "joints")."""
    return "/".join((ARM_PATH, copy, *parts))


def time_columns(t: np.ndarray, tick: np.ndarray) -> list[rr.TimeColumn]:
    """sim_time (ns, rounded like the MCAP log times) and tick columns.

    rr.TimeColumn(duration=float seconds) truncates t * 1e9 (tick 1025 at 1 kHz lands on
    1024999999 ns); rounding here keeps sim_time equal to the MCAP log_time.
    """
    ns = np.rint(np.asarray(t, dtype=np.float64) * 1e9).astype(np.int64).astype("timedelta64[ns]")
    return [rr.TimeColumn(SIM_TIME, duration=ns), rr.TimeColumn(TICK, sequence=np.asarray(tick, dtype=np.int64))]


def arm_view(reach_m: float, prefix: str = "", title: str = "") -> rrb.Spatial3DView:
    """The 3D view of the robot: the measured arm solid, the reference pose as a ghost, seen from the front right.

    reach_m: the robot's size (m; telemetry.arm3d.Arm3D.reach_m), to place the eye. prefix: a fleet
    robot's (robot_prefix), title: put before the view's name.
    """
    r = max(float(reach_m), 0.1)
    return rrb.Spatial3DView(
        name=f"{title}arm: q (solid), q_ref (ghost)",
        origin=prefix + ARM_PATH,
        contents=[prefix + ARM_PATH + "/**"],
        spatial_information=rrb.SpatialInformation(target_frame=ARM_FRAME, axes=rr.ViewCoordinates.RIGHT_HAND_Z_UP),
        eye_controls=rrb.EyeControls3D(position=(0.75 * r, -0.75 * r, 0.5 * r), look_target=(0.0, 0.0, 0.3 * r),
                                       eye_up=(0.0, 0.0, 1.0)),
    )


def blueprint(n_joints: int, t_f: float | Sequence[float] | None = None, window_s: float | None = None,
              collapse_panels: bool = True, arm_reach_m: float | None = None) -> rrb.Blueprint:
    """The default layout: per joint s inside ±ω, ψ, ε and q vs q_ref; torques, loop timing, events.

    t_f: the envelope's settling time (controller.t_f; scalar or per joint); when given,
    each joint also gets a view of s inside ±ω from t_f on, whose y axis fits ω_tf.
    window_s: show only the last window_s seconds of sim_time (a live view); None shows
    the whole run. The time panel sits on sim_time; rerun-sdk 0.46 has no play state in
    the blueprint (a viewer fed live data follows the newest data by itself).
    arm_reach_m: a URDF robot's size (m); when given, the 3D view of the arm (arm_view)
    sits left of the joints. Three or more joints are tabs, the first an overview of every
    joint's s and θ inside ±ω.
    """
    n = schema._check_n(n_joints)
    t_fs = _per_joint(t_f, n)
    series = _Series(window_s)
    inside = _inside
    def envelope(i: int) -> rrb.Container | rrb.TimeSeriesView:
        contents = inside(i)
        full = series(f"joint {i}: s and θ = ψs inside ±ω", contents)
        tf = t_fs[i]
        if tf is None:
            return full
        after = rrb.VisibleTimeRange(SIM_TIME, start=rrb.TimeRangeBoundary.absolute(seconds=tf),
                                     end=rrb.TimeRangeBoundary.infinite())
        zoom = series(f"joint {i}: after t_f = {tf:g} s", contents, legend=False, ranges=after)
        return rrb.Horizontal(full, zoom)

    def joint_column(i: int) -> rrb.Vertical:
        return rrb.Vertical(
            envelope(i),
            series(f"joint {i}: ψ (shift, eq. 7)", [joint_path(i, "psi")], legend=False, y=(-0.05, 1.1)),
            series(f"joint {i}: ε (transformed error, eq. 22)", [joint_path(i, "eps")], legend=False),
            series(f"joint {i}: q vs q_ref (rad)", [joint_path(i, "q"), joint_path(i, "q_ref")]),
            row_shares=[2.6, 1.0, 1.0, 1.4],
            name=f"joint {i}",
        )

    joints: rrb.Container
    if n <= 2:
        joints = rrb.Horizontal(*(joint_column(i) for i in range(n)), name="joints")
    else:
        overview = rrb.Grid(*(series(f"joint {i}", inside(i), legend=False) for i in range(n)),
                            grid_columns=int(np.ceil(np.sqrt(n))), name="all joints: s, θ inside ±ω")
        joints = rrb.Tabs(overview, *(joint_column(i) for i in range(n)), name="joints")
    top: rrb.Container | rrb.View = joints
    if arm_reach_m is not None:
        top = rrb.Horizontal(arm_view(arm_reach_m), joints, column_shares=[1.0, 1.5])
    torques = series("torques τ (N m)", [joint_path(i, "tau") for i in range(n)])
    timing = rrb.Tabs(*_timing_views(series), rrb.TextDocumentView(name="config", origin=CONFIG_PATH), name="loop")
    bottom = rrb.Horizontal(torques, timing, _events_view(), column_shares=[1.0, 1.0, 1.4])
    root = rrb.Vertical(top, bottom, row_shares=[3.2, 1.0])
    return _wrap(root, collapse_panels)



@dataclass(frozen=True)
class FleetRobot:
    """One robot of a fleet layout.

    Attributes
    ----------
    name : str
        The robot's name (its bus.robot key chunk); its entities are under robot_prefix(name).
    n_joints : int
        Its joint count.
    arm_reach_m : float or None
        A URDF robot's size (m): its 3D view is a tab of its column; None without one.
    """

    name: str
    n_joints: int
    arm_reach_m: float | None = None


def fleet_blueprint(robots: Sequence[FleetRobot], window_s: float | None = None,
                    collapse_panels: bool = True) -> rrb.Blueprint:
    """A fleet's layout: an overview of every robot's max_i |s_i|/ω_i with the 1.0 line, then one column per robot.

    Each robot's column: its s and θ = ψs inside ±ω per joint (a grid for three joints or more),
    ψ and τ of all its joints, and tabs with its loop timing, state age, events, config (and its
    3D arm). Up to FLEET_TABS_ABOVE robots sit side by side; more are one tab each (the overview
    still has them all). window_s: as blueprint().
    """
    if not robots:
        raise ValueError("a fleet layout needs at least one robot")
    series = _Series(window_s)
    ratios = [robot_prefix(r.name) + "/" + ENVELOPE_RATIO for r in robots]
    # y to 2 at first: a burst far outside would otherwise squash the 1.0 line to the floor (zoom out for it)
    overview = series("fleet: max |s_i|/ω_i per robot (≥ 1: outside the envelope, eq. 17)",
                      [*ratios, FLEET_LIMIT_PATH], y=(0.0, 2.0))

    def column(r: FleetRobot) -> rrb.Vertical:
        n, pre, title = schema._check_n(r.n_joints), robot_prefix(r.name), f"{r.name}: "
        joints: list[rrb.TimeSeriesView] = [series(f"{title}joint {i}: s, θ inside ±ω", _inside(i, pre),
                                                   legend=False) for i in range(n)]
        env: rrb.Container = (rrb.Vertical(*joints) if n <= 2 else
                              rrb.Grid(*joints, grid_columns=int(np.ceil(np.sqrt(n)))))
        psi = series(f"{title}ψ (eq. 7)", [joint_path(i, "psi", pre) for i in range(n)], legend=n > 1,
                     y=(-0.05, 1.1))
        tau = series(f"{title}torques τ (N m)", [joint_path(i, "tau", pre) for i in range(n)])
        tabs: list[rrb.View] = [*_timing_views(series, pre, title), _events_view(pre, f"{title}events"),
                                rrb.TextDocumentView(name=f"{title}config", origin=pre + CONFIG_PATH)]
        if r.arm_reach_m is not None:
            tabs.insert(0, arm_view(r.arm_reach_m, pre, title))
        return rrb.Vertical(env, psi, tau, rrb.Tabs(*tabs), row_shares=[2.4, 0.8, 0.8, 1.0], name=r.name)

    cols = [column(r) for r in robots]
    body = rrb.Horizontal(*cols, name="robots") if len(cols) <= FLEET_TABS_ABOVE else rrb.Tabs(*cols, name="robots")
    return _wrap(rrb.Vertical(overview, body, row_shares=[1.0, 4.0]), collapse_panels)


def _wrap(root: rrb.Container, collapse_panels: bool) -> rrb.Blueprint:
    """A blueprint of root: time panel on sim_time, no automatic layout or views."""
    panel = "collapsed" if collapse_panels else "expanded"
    return rrb.Blueprint(
        root,
        rrb.TimePanel(timeline=SIM_TIME, state="collapsed"),
        rrb.BlueprintPanel(state=panel),
        rrb.SelectionPanel(state=panel),
        auto_layout=False,
        auto_views=False,
    )


def _per_joint(t_f: float | Sequence[float] | None, n: int) -> list[float | None]:
    """t_f (scalar, per joint, or None) as one value per joint (a short list repeats its last)."""
    if t_f is None:
        return [None] * n
    if isinstance(t_f, (int, float)):
        return [float(t_f)] * n
    vals = [float(x) for x in t_f]
    return [vals[i] if i < len(vals) else vals[-1] for i in range(n)] if vals else [None] * n


class _Series:
    """Builds the time series views of a layout, all over the same time window (None: the whole run)."""

    def __init__(self, window_s: float | None) -> None:
        self.window = self.axis = None
        if window_s is not None:
            last = rrb.TimeRange(start=rrb.TimeRangeBoundary.cursor_relative(seconds=-float(window_s)),
                                 end=rrb.TimeRangeBoundary.cursor_relative())
            self.window = rrb.VisibleTimeRange(SIM_TIME, range=last)  # the data queried
            self.axis = rrb.TimeAxis(view_range=last)  # the x axis shown (since 0.27 a separate setting)

    def __call__(self, name: str, contents: list[str], legend: bool = True, ranges: Any = None,
                 y: tuple[float, float] | None = None) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(
            name=name,
            origin="/",
            contents=contents,
            time_ranges=ranges if ranges is not None else self.window,
            axis_x=self.axis if ranges is None else None,
            plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.RightBottom, visible=legend),
            axis_y=rrb.ScalarAxis(range=y) if y is not None else None,
        )


def _inside(i: int, prefix: str = "") -> list[str]:
    """s and θ inside ±ω, with the event markers."""
    return [joint_path(i, "s", prefix), joint_path(i, "theta", prefix), joint_path(i, "omega", prefix),
            joint_path(i, "events", prefix) + "/**"]


def _timing_views(series: _Series, prefix: str = "", title: str = "") -> list[rrb.TimeSeriesView]:
    """Loop timing (lateness, compute) and state age (µs)."""
    paths = [prefix + p for p in LOOP_PATHS]
    return [series(f"{title}loop timing (µs)", paths[:2]), series(f"{title}state age (µs)", paths[2:], legend=False)]


def _events_view(prefix: str = "", name: str = "events") -> rrb.TextLogView:
    """The events text log (sim_time, level, text)."""
    return rrb.TextLogView(
        name=name,
        origin=prefix + EVENTS_PATH,
        columns=rrb.TextLogColumns(
            timeline_columns=[TimelineColumn(SIM_TIME), TimelineColumn(TICK, visible=False)],
            text_log_columns=[TextLogColumn("LogLevel"), TextLogColumn("Body"),
                              TextLogColumn("EntityPath", visible=False)],
        ),
    )


def config_t_f(config_toml: str) -> list[float] | None:
    """controller.t_f from a resolved config (per joint), or None."""
    try:
        import tomllib
    except ImportError:  # Python 3.10
        return None
    try:
        tf = tomllib.loads(config_toml).get("controller", {}).get("t_f")
    except (tomllib.TOMLDecodeError, AttributeError):
        return None
    if isinstance(tf, (int, float)) and not isinstance(tf, bool):
        return [float(tf)]
    if isinstance(tf, list) and tf and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in tf):
        return [float(x) for x in tf]
    return None
