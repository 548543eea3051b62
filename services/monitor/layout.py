"""The monitor's layout: the blueprint (built in code) and the static scene (axes, station objects)."""

from __future__ import annotations

from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from .body import RobotView, load_view, static_body
from .camera import CAMERA, static_camera
from .handlers import set_base_pose, set_view
from .scene import log_station
from .sinks import compact, viewer_executable

AXIS_MM = 20.0


def blueprint(*extra: rrb.BlueprintPart) -> rrb.Blueprint:
    """3D scene and tip camera on the left; cables, following error, tool head and the task on the right.

    `extra`: more parts (e.g. an rrb.TimePanel) for a particular use such as a screenshot.
    """
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                # From above the robot's right, over the robot toward the patient, the holder and the rack.
                rrb.Spatial3DView(origin="world", name="Robot and station", eye_controls=rrb.EyeControls3D(
                    position=[220.0, -330.0, 1420.0], look_target=[600.0, 250.0, 1000.0], eye_up=[0, 0, 1])),
                rrb.Spatial2DView(origin=CAMERA, name="Tip camera (detections outlined)",
                                  visual_bounds=rrb.VisualBounds2D(x_range=[0, 640], y_range=[0, 480])),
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
        *extra,
        collapse_panels=True,
    )


def static_scene(rec: rr.RecordingStream, station: str | Path | None, view: RobotView | None = None) -> None:
    """What never changes: world axes (z up, mm), the robot base, cup and camera on the tip, the station.

    `view` (the robot model, body and camera) is what the recording's samples are drawn with too.
    """
    view = view or load_view()
    set_view(rec, view)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    static_body(rec, view.model, view.body)
    static_camera(rec, view.model, view.intrinsics)
    for frame in ("world/robot/tip", "world/robot/tool"):
        rec.log(frame, rr.TransformAxes3D(AXIS_MM), static=True)
    cables = [f"c{i}" for i in range(1, 9)]
    colors = [[230, 80, 60], [240, 150, 50], [220, 200, 40], [120, 200, 60],
              [50, 180, 160], [60, 130, 230], [140, 90, 220], [220, 80, 180]]
    rec.log("plots/cable_mm", rr.SeriesLines(names=cables, colors=colors), static=True)
    rec.log("plots/following_error_mm", rr.SeriesLines(names=cables, colors=colors), static=True)
    rec.log("plots/alpha_deg", rr.SeriesLines(names=list(view.model.section_names), colors=colors[::2]),
            static=True)
    if station:
        base = log_station(rec, station)
        if base is not None:
            set_base_pose(rec, base)


def compact_rrd(path: str | Path) -> bool:
    """Merge a closed .rrd's chunks in place, as the live monitor does on close (for the replay converter)."""
    return compact(Path(path), viewer_executable(""))
