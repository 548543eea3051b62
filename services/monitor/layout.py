"""The monitor's layout: the blueprint (built in code) and the static scene (axes, station objects)."""

from __future__ import annotations

from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from .handlers import set_base_pose
from .scene import log_station

AXIS_MM = 20.0


def blueprint() -> rrb.Blueprint:
    """3D scene and tip camera on the left; cables, following error, tool head and the task on the right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin="world", name="Robot and station"),
                rrb.Spatial2DView(origin="camera", name="Tip camera"),
                row_shares=[3, 2],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="plots/cable_mm", name="Cable lengths [mm]"),
                rrb.TimeSeriesView(origin="plots/following_error_mm", name="Following error [mm]"),
                rrb.Horizontal(
                    rrb.TimeSeriesView(origin="plots/suction", name="Suction [kPa]"),
                    rrb.TimeSeriesView(origin="plots/force", name="Tip force [N]"),
                    rrb.TimeSeriesView(origin="plots/alpha_deg", name="Bending angles [deg]"),
                ),
                rrb.StateTimelineView(origin="/", contents=["task/state", "motors/status", "tool/status"],
                                      name="Task state"),
                rrb.TextLogView(origin="/", name="Events", contents=[
                    "task/events", "motors/events", "tool/events", "sim/events", "monitor/log"]),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def static_scene(rec: rr.RecordingStream, station: str | Path | None) -> None:
    """What never changes: world axes (z up, mm), frame axes on tip and tool, the robot base, the station."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world/robot/base", rr.Boxes3D(centers=[[0, 0, -5]], half_sizes=[[30, 30, 5]], colors=[[90, 90, 90]]),
            static=True)
    for frame in ("world/robot/tip", "world/robot/tool"):
        rec.log(frame, rr.TransformAxes3D(AXIS_MM), static=True)
    cables = [f"c{i}" for i in range(1, 9)]
    colors = [[230, 80, 60], [240, 150, 50], [220, 200, 40], [120, 200, 60],
              [50, 180, 160], [60, 130, 230], [140, 90, 220], [220, 80, 180]]
    rec.log("plots/cable_mm", rr.SeriesLines(names=cables, colors=colors), static=True)
    rec.log("plots/following_error_mm", rr.SeriesLines(names=cables, colors=colors), static=True)
    rec.log("plots/alpha_deg", rr.SeriesLines(names=["s1", "s2", "s3", "s4"], colors=colors[::2]), static=True)
    if station:
        base = log_station(rec, station)
        if base is not None:
            set_base_pose(rec, base)
