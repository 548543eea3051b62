"""Simulated backends, driven by the world simulator: the rendered tip camera and the pneumatics/force board."""

from __future__ import annotations

import collections
import logging
from typing import Any

import numpy as np
import zenoh

from services.common.bus import RequestError, request
from services.common.messages import CodecError, decode
from services.interfaces.sim import PneumaticsReply, PneumaticsRequest, WorldState
from services.interfaces.toolhead import SuctionCmd
from services.station import geometry as g

from ..config import Intrinsics, SimCameraConfig, SimSensorConfig
from ..render import MarkerRenderer, MarkerView
from .base import Applied, BackendContext, Camera, CameraError, Frame, SensorError, ToolReading, ToolSensor, valves

log = logging.getLogger(__name__)


class _WorldFeed:
    """The latest `sim/world` sample; the Zenoh callback only appends to a one-slot deque."""

    def __init__(self, ctx: BackendContext) -> None:
        self.ctx = ctx
        self._latest: collections.deque[bytes] = collections.deque(maxlen=1)
        self._sub: Any = None
        self._last_stamp = -1

    def open(self) -> None:
        if self._sub is None:
            self._sub = self.ctx.session.declare_subscriber(
                self.ctx.keys.sim_world, lambda s: self._latest.append(s.payload.to_bytes()))

    def close(self) -> None:
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except zenoh.ZError as exc:
                log.debug("undeclare failed: %s", exc)
            self._sub = None

    def arrived(self) -> bool:
        """Whether a sample arrived since the last call, without decoding it (the feed is alive)."""
        try:
            self._latest.pop()
        except IndexError:
            return False
        return True

    def newest(self) -> WorldState | None:
        """A world state newer than the last one returned, or None."""
        try:
            data = self._latest.pop()
        except IndexError:
            return None
        try:
            w = decode(data, WorldState)
        except CodecError as exc:
            raise RuntimeError(f"undecodable sim/world: {exc}") from exc
        if w.stamp_ns <= self._last_stamp:
            return None
        self._last_stamp = w.stamp_ns
        return w


class SimCamera(Camera):
    """Renders the tip camera from the simulator's true camera and marker poses, as grey frames.

    The rendered scene is grey, so the frame is its one channel (what the detector reads): the tool head
    makes the three-channel image only for the JPEG frames it publishes.

    A static scene (camera and marker poses exactly as in the last rendered frame) is not rendered again
    for `static_refresh_s`: the frame keeps the last image (the same array, so the tool head's detector and
    JPEG encoder reuse their results too) with the new world stamp. Only the lighting drift and the
    sensor noise, which nothing under test reads off a still scene, then change less often.
    """

    def __init__(self, cfg: SimCameraConfig, intr: Intrinsics, dictionary: str, ctx: BackendContext) -> None:
        self.renderer = MarkerRenderer(intr, dictionary, cfg.render)
        self.feed = _WorldFeed(ctx)
        self.refresh_ns = int(cfg.static_refresh_s * 1e9)
        self._seq = 0
        self._image: Any = None
        self._scene: tuple[Any, ...] | None = None
        self._rendered_ns = 0
        self.renders = 0  # frames actually rendered (the rest reused a still scene's image)

    def keep_alive(self) -> bool:
        return self.feed.arrived()

    def connect(self) -> None:
        self.feed.open()

    def disconnect(self) -> None:
        self.feed.close()

    def read(self) -> Frame | None:
        try:
            w = self.feed.newest()
        except RuntimeError as exc:
            raise CameraError(str(exc)) from exc
        if w is None:
            return None
        scene = (tuple(w.robot.camera_pose_world), tuple((mk.id, mk.size_mm, tuple(mk.pose_world)) for mk in w.markers))
        if (self._image is None or scene != self._scene or self.refresh_ns == 0
                or not 0 <= w.stamp_ns - self._rendered_ns < self.refresh_ns):
            to_cam = g.inv(g.unflat(w.robot.camera_pose_world))
            views = [MarkerView(mk.id, mk.size_mm, to_cam @ g.unflat(mk.pose_world)) for mk in w.markers]
            self._image = self.renderer.render_gray(views, w.stamp_ns * 1e-9)
            self._scene, self._rendered_ns = scene, w.stamp_ns
            self.renders += 1
        image = self._image
        self._seq += 1
        return Frame(image=image, stamp_ns=w.stamp_ns, seq=self._seq)


class SimToolSensor(ToolSensor):
    """Pump and vent are `sim/tool/cmd` queries; pressure and force come from `sim/world`, plus noise."""

    def __init__(self, cfg: SimSensorConfig, ctx: BackendContext) -> None:
        self.cfg = cfg
        self.ctx = ctx
        self.feed = _WorldFeed(ctx)
        self._rng = np.random.default_rng(cfg.seed)
        self._n = 0
        self._last: ToolReading | None = None

    def connect(self) -> None:
        self.feed.open()

    def disconnect(self) -> None:
        self.feed.close()

    def read(self) -> ToolReading | None:
        try:
            w = self.feed.newest()
        except RuntimeError as exc:
            raise SensorError(str(exc)) from exc
        if w is None:
            return None
        t = w.tool
        self._last = ToolReading(
            pressure_kpa=float(t.pressure_kpa + self.cfg.noise_kpa * self._rng.standard_normal()),
            # The simulator's load cell (bias, bandwidth, sample rate) when it models one, else the true force.
            force_n=float((t.force_n if t.sensor_force_n is None else t.sensor_force_n)
                          + self.cfg.noise_n * self._rng.standard_normal()),
            pump_on=t.pump_on, vent_open=t.vent_open, stamp_ns=w.stamp_ns,
        )
        return self._last

    def send(self, cmd: SuctionCmd) -> Applied:
        pump, vent = valves(cmd)
        self._n += 1
        req = PneumaticsRequest(id=f"vision-{self._n}", stamp_ns=self.ctx.clock.now_ns(), seq=self._n,
                                pump_on=pump, vent_open=vent)
        try:
            rep = request(self.ctx.session, self.ctx.keys.sim_tool_cmd, req, PneumaticsReply,
                          timeout_s=self.cfg.reply_timeout_s)
        except RequestError as exc:
            raise SensorError(f"simulated pneumatics: {exc}") from exc
        # The valves as the simulator applied them; pressure and force from its newest world state.
        return Applied(rep.pump_on, rep.vent_open, self._last)
