"""An emulated 3-axis stage controller on a pseudo-terminal (a test fake): normal, silent, garbage and unplug."""

from __future__ import annotations

import contextlib
import math
import os
import random
import select
import threading
import time
import tty
from dataclasses import dataclass
from pathlib import Path

from services.common import lineproto as lp
from services.platform import protocol as sp


@dataclass
class Segment:
    """Straight-line motion from p0 (um): at constant speed for `length`, or decelerating to rest."""

    p0: tuple[float, float, float]
    unit: tuple[float, float, float]
    v0: float  # um/s
    t0: float
    length: float  # um
    decel: float = 0.0  # um/s^2; > 0: a stopping ramp

    def at(self, now: float) -> tuple[list[float], list[float]]:
        t = max(0.0, now - self.t0)
        if self.v0 <= 0 or self.length <= 0:
            return list(self.p0), [0.0, 0.0, 0.0]
        if self.decel > 0:
            t_end = self.v0 / self.decel
            tt = min(t, t_end)
            s, v = self.v0 * tt - 0.5 * self.decel * tt * tt, self.v0 - self.decel * tt
        else:
            t_end = self.length / self.v0
            s, v = min(t, t_end) * self.v0, self.v0
        if t >= t_end:
            s, v = (self.length if self.decel <= 0 else s), 0.0
        pos = [p + u * s for p, u in zip(self.p0, self.unit, strict=True)]
        return pos, [u * v for u in self.unit]


def rest(p: list[float] | tuple[float, ...], now: float) -> Segment:
    return Segment((p[0], p[1], p[2]), (0.0, 0.0, 0.0), 0.0, now, 0.0)


class StageEmulator:
    """The stage controller of docs/motor-protocol.md ("Stage controller"), served on a pty from a thread.

    Modes as tests/motor_emulator.py: "normal"; "silent" (executes, never answers); "garbage" (executes,
    answers noise and bad checksums); `after` replies are normal first. `link` is a symlink kept pointing
    at the current pty, so a test can unplug and replug the controller under a stable path. `stopped_at`
    and `last_cmd` (monotonic) let a test measure the controller's side of the deadman.
    """

    def __init__(self, mode: str = "normal", after: int = 0, link: Path | None = None,
                 decel_mm_s2: float = 1000.0, start_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        self.mode = mode
        self.after = after
        self.link = link
        self.decel = decel_mm_s2 * 1000.0
        self.lock = threading.Lock()
        self.seg = rest([v * 1000.0 for v in start_mm], time.monotonic())
        self.enabled = False
        self.estop = False
        self.fault = "0"
        self.wdt_s = 0.2  # the default after restart
        self.last_cmd = time.monotonic()
        self.stopped_at: float | None = None  # when the watchdog stopped the stage
        self.commands: list[str] = []
        self.answered = 0
        self._stop = threading.Event()
        self._rng = random.Random(1)
        self._open()
        self._thread = threading.Thread(target=self._run, name="stage-emulator", daemon=True)
        self._thread.start()

    # --- the pty ----------------------------------------------------------------------------------
    def _open(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        if self.link is not None:
            tmp = self.link.with_suffix(".new")
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(self.path)
            tmp.replace(self.link)

    @property
    def port(self) -> str:
        return str(self.link) if self.link is not None else self.path

    def unplug(self) -> None:
        with self.lock:
            os.close(self.master)
            os.close(self.slave)
            self.master = -1
            if self.link is not None:
                self.link.unlink(missing_ok=True)

    def replug(self) -> None:
        with self.lock:
            self._open()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        if self.master >= 0:
            os.close(self.master)
            os.close(self.slave)
        if self.link is not None:
            self.link.unlink(missing_ok=True)

    # --- what the stage does ----------------------------------------------------------------------
    def state(self) -> tuple[list[float], list[float]]:
        """Position (mm) and velocity (mm/s) now."""
        with self.lock:
            p, v = self.seg.at(time.monotonic())
        return [x / 1000.0 for x in p], [x / 1000.0 for x in v]

    def moving(self) -> bool:
        return any(v != 0.0 for v in self.state()[1])

    def _ramp_down(self, now: float, factor: float = 1.0) -> None:
        """Controlled stop: decelerate along the path at the configured rate (x factor), then hold."""
        pos, vel = self.seg.at(now)
        speed = math.sqrt(sum(v * v for v in vel))
        if speed == 0.0:
            self.seg = rest(pos, now)
            return
        unit = tuple(v / speed for v in vel)
        self.seg = Segment((pos[0], pos[1], pos[2]), (unit[0], unit[1], unit[2]), speed, now,
                           speed * speed / (2 * self.decel * factor), self.decel * factor)

    def _tick(self, now: float) -> None:
        moving = any(v != 0.0 for v in self.seg.at(now)[1])
        if moving and self.wdt_s > 0 and now - self.last_cmd > self.wdt_s and self.fault == "0":
            self._ramp_down(now)
            self.fault = "WDT"
            self.stopped_at = now

    def _ss(self, now: float) -> tuple[object, ...]:
        pos, vel = self.seg.at(now)
        flags = (sp.ENABLED if self.enabled else 0) | (sp.MOVING if any(v != 0 for v in vel) else 0)
        flags |= (sp.ESTOP if self.estop else 0) | (sp.FAULT if self.fault != "0" else 0)
        st = sp.StageState(flags, self.fault, (round(pos[0]), round(pos[1]), round(pos[2])),
                           (round(vel[0]), round(vel[1]), round(vel[2])))
        return ("SS", *st.args())

    def _execute(self, line: lp.Line, now: float) -> tuple[object, ...]:
        c, a = line.cmd, line.args
        self.commands.append(c)
        self.last_cmd = now
        if c == "HELLO":
            return ("HI", sp.VERSION, sp.AXES, "stage-emulator-1")
        if c == "Q":
            return self._ss(now)
        if c == "WDT":
            if len(a) != 1 or not a[0].isdigit():
                return ("ERR", "ARGS")
            self.wdt_s = int(a[0]) / 1000.0
        elif c == "EN":
            if self.fault != "0":
                return ("ERR", "FAULT")
            self.enabled = True
        elif c == "DIS":
            self._ramp_down(now)
            self.enabled = False
        elif c == "STOP":
            self._ramp_down(now)
        elif c == "ESTOP":
            self._ramp_down(now, factor=4.0)  # the maximum deceleration, drives stay energised
            self.estop = True
        elif c == "CLR":
            self.estop = False
            self.fault = "0"
        elif c == "GOTO":
            try:
                x, y, z, v = (int(t) for t in a)
            except ValueError:
                return ("ERR", "ARGS")
            if v <= 0:
                return ("ERR", "ARGS")
            for cond, code in ((not self.enabled, "DISABLED"), (self.estop, "ESTOP"), (self.fault != "0", "FAULT")):
                if cond:
                    return ("ERR", code)
            pos, _ = self.seg.at(now)
            d = [x - pos[0], y - pos[1], z - pos[2]]
            n = math.sqrt(sum(e * e for e in d))
            self.seg = rest(pos, now) if n == 0 else Segment(
                (pos[0], pos[1], pos[2]), (d[0] / n, d[1] / n, d[2] / n), float(v), now, n)
        else:
            return ("ERR", "UNKNOWN")
        return self._ss(now)

    # --- the serving thread -----------------------------------------------------------------------
    def _reply(self, seq: int, fields: tuple[object, ...]) -> bytes:
        self.answered += 1
        line = lp.encode_line(seq, str(fields[0]), *fields[1:])
        if self.mode == "normal" or self.answered <= self.after:
            return line
        if self.mode == "silent":
            return b""
        noise = bytes(self._rng.randrange(1, 256) for _ in range(self._rng.randrange(1, 40)))
        broken = line[:-3] + (b"00\n" if not line.endswith(b"00\n") else b"11\n")
        return [noise, broken, noise + b"\n"][self.answered % 3]

    def _run(self) -> None:
        buf = b""
        while not self._stop.is_set():
            with self.lock:
                fd = self.master
                self._tick(time.monotonic())
            if fd < 0:
                self._stop.wait(0.002)
                continue
            try:
                ready, _, _ = select.select([fd], [], [], 0.002)
                if not ready:
                    continue
                buf += os.read(fd, 4096)
            except OSError:
                self._stop.wait(0.002)  # unplugged, or no host has the port open
                continue
            while b"\n" in buf:
                raw, buf = buf.split(b"\n", 1)
                try:
                    line = lp.decode_line(raw)
                except lp.ProtocolError:
                    continue  # a bad line is dropped without an answer
                with self.lock:
                    out = self._reply(line.seq, self._execute(line, time.monotonic()))
                if out:
                    with contextlib.suppress(OSError):
                        os.write(fd, out)
