"""The Rerun layout of a run: entity paths, timelines and the default blueprint (no sink, no I/O).

Entity paths, joints numbered from 0 as in the row arrays:

    /joint/{i}/s  /joint/{i}/omega (+ω, −ω)  /joint/{i}/psi  /joint/{i}/eps
    /joint/{i}/tau  /joint/{i}/q  /joint/{i}/q_ref
    /joint/{i}/theta (θ = ψ s, eq. 19: what the envelope bounds)  /joint/{i}/events/{kind}
    /loop/lateness_us  /loop/compute_us  /loop/state_age_us  /events  /config

Timelines: `sim_time` (duration, s) and `tick` (sequence). telemetry.rerun_sink writes these
paths; `blueprint()` lays them out (public rerun-sdk 0.46 blueprint API only).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import rerun.blueprint as rrb
from rerun.blueprint.encodings import TextLogColumn, TimelineColumn

from telemetry import schema

SIM_TIME = "sim_time"
TICK = "tick"
EVENTS_PATH = "/events"
CONFIG_PATH = "/config"
LOOP_PATHS = ("/loop/lateness_us", "/loop/compute_us", "/loop/state_age_us")


def joint_path(i: int, name: str) -> str:
    """Entity path of a per-joint series, e.g. joint_path(0, "s") == "/joint/0/s"."""
    return f"/joint/{i}/{name}"



def blueprint(n_joints: int, t_f: float | Sequence[float] | None = None, window_s: float | None = None,
              collapse_panels: bool = True) -> rrb.Blueprint:
    """The default layout: per joint s inside ±ω, ψ, ε and q vs q_ref; torques, loop timing, events.

    t_f: the envelope's settling time (controller.t_f; scalar or per joint); when given,
    each joint also gets a view of s inside ±ω from t_f on, whose y axis fits ω_tf.
    window_s: show only the last window_s seconds of sim_time (a live view); None shows
    the whole run. The time panel sits on sim_time; rerun-sdk 0.46 has no play state in
    the blueprint (a viewer fed live data follows the newest data by itself).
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

    def envelope(i: int) -> rrb.Container | rrb.TimeSeriesView:
        contents = [joint_path(i, "s"), joint_path(i, "theta"), joint_path(i, "omega"),
                    joint_path(i, "events") + "/**"]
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
        joints = rrb.Tabs(*(joint_column(i) for i in range(n)), name="joints")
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
    root = rrb.Vertical(joints, bottom, row_shares=[3.2, 1.0])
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
