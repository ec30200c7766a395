"""The Rerun layout of a run: entity paths, timelines and the default blueprint (no sink, no I/O).

Entity paths, joints numbered from 0 as in the row arrays:

    /joint/{i}/s  /joint/{i}/omega (+ω, −ω)  /joint/{i}/psi  /joint/{i}/eps
    /joint/{i}/tau  /joint/{i}/q  /joint/{i}/q_ref
    /joint/{i}/theta (θ = ψ s, eq. 19: what the envelope bounds)  /joint/{i}/events/{kind}
    /loop/lateness_us  /loop/compute_us  /loop/state_age_us  /events  /config
    /arm/measured/...  /arm/reference/...   (a URDF robot: telemetry.arm3d)

Timelines: `sim_time` (duration, s) and `tick` (sequence). telemetry.rerun_sink writes these
paths; `blueprint()` lays them out (public rerun-sdk 0.46 blueprint API only).
"""

from __future__ import annotations

from collections.abc import Sequence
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


def joint_path(i: int, name: str) -> str:
    """Entity path of a per-joint series, e.g. joint_path(0, "s") == "/joint/0/s"."""
    return f"/joint/{i}/{name}"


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


def arm_view(reach_m: float) -> rrb.Spatial3DView:
    """The 3D view of the robot: the measured arm solid, the reference pose as a ghost, seen from the front right.

    reach_m: the robot's size (m; telemetry.arm3d.Arm3D.reach_m), to place the eye.
    """
    r = max(float(reach_m), 0.1)
    return rrb.Spatial3DView(
        name="arm: q (solid), q_ref (ghost)",
        origin=ARM_PATH,
        contents=[ARM_PATH + "/**"],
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
    t_fs: list[float | None]
    if t_f is None:
        t_fs = [None] * n
    elif isinstance(t_f, (int, float)):
        t_fs = [float(t_f)] * n
    else:
        vals = [float(x) for x in t_f]
        t_fs = [vals[i] if i < len(vals) else vals[-1] for i in range(n)] if vals else [None] * n
    window = axis = None
    if window_s is not None:
        last = rrb.TimeRange(start=rrb.TimeRangeBoundary.cursor_relative(seconds=-float(window_s)),
                             end=rrb.TimeRangeBoundary.cursor_relative())
        window = rrb.VisibleTimeRange(SIM_TIME, range=last)  # the data queried
        axis = rrb.TimeAxis(view_range=last)  # the x axis shown (since 0.27 a separate setting)

    def series(name: str, contents: list[str], legend: bool = True, ranges: Any = None,
               y: tuple[float, float] | None = None) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(
            name=name,
            origin="/",
            contents=contents,
            time_ranges=ranges if ranges is not None else window,
            axis_x=axis if ranges is None else None,
            plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.RightBottom, visible=legend),
            axis_y=rrb.ScalarAxis(range=y) if y is not None else None,
        )

    def inside(i: int) -> list[str]:  # s and θ inside ±ω, with the event markers
        return [joint_path(i, "s"), joint_path(i, "theta"), joint_path(i, "omega"), joint_path(i, "events") + "/**"]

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
    timing = rrb.Tabs(
        series("loop timing (µs)", [LOOP_PATHS[0], LOOP_PATHS[1]]),
        series("state age (µs)", [LOOP_PATHS[2]], legend=False),
        rrb.TextDocumentView(name="config", origin=CONFIG_PATH),
        name="loop",
    )
    events = rrb.TextLogView(
        name="events",
        origin=EVENTS_PATH,
        columns=rrb.TextLogColumns(
            timeline_columns=[TimelineColumn(SIM_TIME), TimelineColumn(TICK, visible=False)],
            text_log_columns=[TextLogColumn("LogLevel"), TextLogColumn("Body"),
                              TextLogColumn("EntityPath", visible=False)],
        ),
    )
    bottom = rrb.Horizontal(torques, timing, events, column_shares=[1.0, 1.0, 1.4])
    root = rrb.Vertical(top, bottom, row_shares=[3.2, 1.0])
    panel = "collapsed" if collapse_panels else "expanded"
    return rrb.Blueprint(
        root,
        rrb.TimePanel(timeline=SIM_TIME, state="collapsed"),
        rrb.BlueprintPanel(state=panel),
        rrb.SelectionPanel(state=panel),
        auto_layout=False,
        auto_views=False,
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
