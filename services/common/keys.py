"""Every key expression of the system, under one configurable prefix so two robots can share a network."""

from __future__ import annotations

import re
from dataclasses import dataclass

_PREFIX_RE = re.compile(r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")

SERVICES = ("kinematics", "motors", "vision", "task", "sim")


@dataclass(frozen=True)
class Keys:
    """Key expressions for one robot. Build with `Keys("swab")`; each attribute is a full key."""

    prefix: str = "swab"

    def __post_init__(self) -> None:
        if not _PREFIX_RE.match(self.prefix):
            raise ValueError(
                f"invalid key prefix {self.prefix!r}: use letters, digits, '_' or '-' in '/'-separated chunks"
            )

    def _k(self, suffix: str) -> str:
        return f"{self.prefix}/{suffix}"

    # Liveliness: one token per running service (and per commanding client).
    def alive(self, service: str) -> str:
        return self._k(f"alive/{service}")

    @property
    def alive_all(self) -> str:
        # One chunk, as the registry's `alive/*`: the router's access control allows watching exactly that
        # (a subscriber on `alive/**` is denied, and an actuator would never hear its client's token go).
        return self._k("alive/*")

    # kinematics
    @property
    def kinematics_fk(self) -> str:
        return self._k("kinematics/fk")

    @property
    def kinematics_ik(self) -> str:
        return self._k("kinematics/ik")

    @property
    def kinematics_plan(self) -> str:
        return self._k("kinematics/plan")

    @property
    def kinematics_state(self) -> str:
        return self._k("kinematics/state")

    # motors
    @property
    def motors_cmd(self) -> str:
        return self._k("motors/cmd")

    @property
    def motors_state(self) -> str:
        return self._k("motors/state")

    @property
    def motors_events(self) -> str:
        return self._k("motors/events")

    @property
    def safety_heartbeat(self) -> str:
        return self._k("safety/heartbeat")

    # safety
    @property
    def safety_estop(self) -> str:
        return self._k("safety/estop")

    @property
    def safety_clear(self) -> str:
        """The operator's clear of every actuator's latch (a query each actuator answers)."""
        return self._k("safety/clear")

    # tool head
    @property
    def tool_detections(self) -> str:
        return self._k("tool/detections")

    @property
    def tool_detections_view(self) -> str:
        """The viewers' copy of the detections (at most [vision] view_hz), never a control input."""
        return self._k("tool/detections/view")

    @property
    def tool_track(self) -> str:
        """The tool head's filtered, latency-compensated pose per tracked object ([vision.tracking])."""
        return self._k("tool/track")

    @property
    def tool_camera_frame(self) -> str:
        return self._k("tool/camera/frame")

    @property
    def tool_suction_cmd(self) -> str:
        return self._k("tool/suction/cmd")

    @property
    def tool_suction_state(self) -> str:
        return self._k("tool/suction/state")

    @property
    def tool_force(self) -> str:
        return self._k("tool/force")

    @property
    def tool_status(self) -> str:
        return self._k("tool/status")

    # simulator ground truth (simulated backends and tests only)
    @property
    def sim_world(self) -> str:
        return self._k("sim/world")

    @property
    def sim_tool_cmd(self) -> str:
        """The simulated pneumatics that the vision `sim` sensor backend drives."""
        return self._k("sim/tool/cmd")

    # mobile platform (base stage): the platform service
    @property
    def base_cmd(self) -> str:
        return self._k("base/cmd")

    @property
    def base_state(self) -> str:
        return self._k("base/state")

    @property
    def base_events(self) -> str:
        return self._k("base/events")

    @property
    def base_servo(self) -> str:
        """Setpoints of a running servo motion (BaseServo), task -> platform."""
        return self._k("base/servo")

    @property
    def sim_stage_cmd(self) -> str:
        """The simulated stage controller's link, polled by the platform's `sim` backend every cycle."""
        return self._k("sim/stage/cmd")

    # task
    @property
    def task_cmd(self) -> str:
        return self._k("task/cmd")

    @property
    def task_state(self) -> str:
        return self._k("task/state")

    @property
    def task_events(self) -> str:
        return self._k("task/events")

    # monitor
    @property
    def monitor_stats(self) -> str:
        return self._k("monitor/stats")

    # recorder
    @property
    def record_status(self) -> str:
        return self._k("record/status")

    @property
    def everything(self) -> str:
        return self._k("**")
