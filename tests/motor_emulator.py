"""An emulated motor controller on a pseudo-terminal (a test fake): normal, silent and garbage modes.

`python -m tests.motor_emulator` serves one on a pty in its own process (as real firmware would be) and
prints the port; it runs until stdin closes. bench/motors.py uses that to measure exchange times.
"""

from __future__ import annotations

import contextlib
import os
import random
import select
import sys
import threading
import time
import tty
from dataclasses import dataclass
from pathlib import Path

from services.motors import protocol as pr
from services.robot_model.profile import shape


@dataclass
class Segment:
    p0: list[float]
    p1: list[float]
    t0: float
    T: float
    kind: str
    f: float

    def at(self, now: float) -> tuple[list[float], list[float]]:
        if self.T <= 0 or now >= self.t0 + self.T:
            return list(self.p1), [0.0] * len(self.p1)
        tau = max(0.0, (now - self.t0) / self.T)
        if self.kind == "L":
            s, v = tau, 1.0
        else:
            sa, va, _ = shape(tau, self.f, self.kind == "S")
            s, v = float(sa), float(va)
        pos = [a + (b - a) * s for a, b in zip(self.p0, self.p1, strict=True)]
        vel = [(b - a) * v / self.T for a, b in zip(self.p0, self.p1, strict=True)]
        return pos, vel


class MotorEmulator:
    """The controller of docs/motor-protocol.md, served on a pty from a thread.

    `mode`: "normal"; "silent" (executes commands but never answers, like a broken TX line); "garbage"
    (executes commands, answers noise and lines with bad checksums). `after` commands are answered
    normally before the mode applies. `link` is a symlink kept pointing at the current pty, so a test can
    unplug and replug the controller under a stable path.
    """

    def __init__(self, n: int = 8, mode: str = "normal", after: int = 0, link: Path | None = None,
                 home_time_s: float = 0.05) -> None:
        self.n = n
        self.mode = mode
        self.after = after
        self.link = link
        self.home_time_s = home_time_s
        self.lock = threading.Lock()
        self.seg = Segment([0.0] * n, [0.0] * n, 0.0, 0.0, "L", 0.0)
        self.enabled = False
        self.homing_until: float | None = None
        self.homed = False
        self.estop = False
        self.fault = "0"
        self.wdt_s = 0.2  # the documented default after a restart, until the host's WDT command
        self.last_cmd = time.monotonic()
        self.deadman_at: float | None = None  # when the link deadman last fired (monotonic)
        self.deadman_silence_s = 0.0  # how long the host had been silent then
        self.commands: list[str] = []
        self.answered = 0
        self._stop = threading.Event()
        self._rng = random.Random(1)
        self._open()
        self._thread = threading.Thread(target=self._run, name="motor-emulator", daemon=True)
        self._thread.start()

    # --- the pty ----------------------------------------------------------------------------------
    def _open(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo, no line discipline until the host configures it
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

    # --- what the motors do -----------------------------------------------------------------------
    def state(self, now: float | None = None) -> tuple[list[float], list[float]]:
        with self.lock:
            return self.seg.at(time.monotonic() if now is None else now)

    def moving(self) -> bool:
        return any(v != 0.0 for v in self.state()[1])

    def _freeze(self, now: float) -> None:
        pos, _ = self.seg.at(now)
        # A standing segment starts when the motors came to rest (the end of the old one, if it has ended).
        self.seg = Segment(pos, pos, min(now, self.seg.t0 + self.seg.T), 0.0, "L", 0.0)

    def _tick(self, now: float) -> None:
        if self.homing_until is not None and now >= self.homing_until:
            self.homing_until = None
            self.homed = True
            self.seg = Segment([0.0] * self.n, [0.0] * self.n, now, 0.0, "L", 0.0)
        if self.enabled and self.wdt_s > 0 and now - self.last_cmd > self.wdt_s and self.fault == "0":
            # The link deadman (docs/motor-protocol.md, "Deadman"): stop where the motors are, keep the
            # drives energised (holding torque), latch WDT until CLR.
            self._freeze(now)
            self.homing_until = None
            self.fault = "WDT"
            self.deadman_at, self.deadman_silence_s = now, now - self.last_cmd

    def stopped_since(self) -> float | None:
        """Since when every motor has been at rest (monotonic), or None while one moves."""
        with self.lock:
            now = time.monotonic()
            seg = self.seg
            if seg.T > 0 and now < seg.t0 + seg.T and seg.p0 != seg.p1:
                return None
            return seg.t0 + seg.T

    def _st(self, now: float) -> tuple[object, ...]:
        pos, vel = self.seg.at(now)
        flags = (pr.ENABLED if self.enabled else 0) | (pr.HOMED if self.homed else 0)
        flags |= pr.HOMING if self.homing_until is not None else 0
        flags |= pr.MOVING if any(v != 0 for v in vel) else 0
        flags |= pr.ESTOP if self.estop else 0
        flags |= pr.FAULT if self.fault != "0" else 0
        st = pr.ControllerState(flags, self.fault, tuple(round(p) for p in pos), tuple(round(v) for v in vel))
        return ("ST", *st.args())

    def _execute(self, line: pr.Line, now: float) -> tuple[object, ...]:
        c, a = line.cmd, line.args
        self.commands.append(c)
        self.last_cmd = now
        if c == "HELLO":
            return ("HI", pr.VERSION, self.n, "emulator-1")
        if c == "Q":
            return self._st(now)
        if c == "WDT":
            if len(a) != 1 or not _int(a[0]) or int(a[0]) < 0:
                return ("ERR", "ARGS")
            self.wdt_s = int(a[0]) / 1000.0
        elif c == "EN":
            if self.fault != "0":
                return ("ERR", "FAULT")
            self.enabled = True
            self._freeze(now)
        elif c == "DIS":
            self.enabled = False
            self.homing_until = None
            self._freeze(now)
        elif c in ("STOP", "ESTOP"):
            self.homing_until = None
            self._freeze(now)
            self.estop = self.estop or c == "ESTOP"
        elif c == "CLR":
            self.estop = False
            self.fault = "0"
            self.last_cmd = now
        elif c == "HOME":
            if not self.enabled:
                return ("ERR", "DISABLED")
            self.homed = False
            self.homing_until = now + self.home_time_s
        elif c == "MOVE":
            if len(a) != 3 + self.n or a[1] not in pr.SHAPES or not all(_int(x) for x in (a[0], a[2], *a[3:])):
                return ("ERR", "ARGS")
            for cond, code in ((not self.enabled, "DISABLED"), (self.estop, "ESTOP"),
                               (self.fault != "0", "FAULT"), (self.homing_until is not None, "BUSY")):
                if cond:
                    return ("ERR", code)
            pos, _ = self.seg.at(now)
            target = [float(int(x)) for x in a[3:]]
            self.seg = Segment(pos, target, now, int(a[0]) * 1e-6, a[1], int(a[2]) / 1000.0)
        else:
            return ("ERR", "UNKNOWN")
        return self._st(now)

    # --- the serving thread -----------------------------------------------------------------------
    def _reply(self, seq: int, fields: tuple[object, ...]) -> bytes:
        self.answered += 1
        line = pr.encode_line(seq, str(fields[0]), *fields[1:])
        if self.mode == "normal" or self.answered <= self.after:
            return line
        if self.mode == "silent":
            return b""
        # garbage: noise, a valid-looking line with a wrong checksum, a line of random printable bytes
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
                time.sleep(0.002)
                continue
            try:
                ready, _, _ = select.select([fd], [], [], 0.002)
                if not ready:
                    continue
                buf += os.read(fd, 4096)
            except OSError:
                time.sleep(0.002)  # unplugged, or no host has the port open
                continue
            while b"\n" in buf:
                raw, buf = buf.split(b"\n", 1)
                try:
                    line = pr.decode_line(raw)
                except pr.ProtocolError:
                    continue  # the protocol: a bad line is dropped without an answer
                with self.lock:
                    out = self._reply(line.seq, self._execute(line, time.monotonic()))
                if out:
                    with contextlib.suppress(OSError):  # unplugged meanwhile
                        os.write(fd, out)


def _int(tok: str) -> bool:
    try:
        int(tok)
    except ValueError:
        return False
    return True


def main() -> None:
    emu = MotorEmulator()
    print(emu.port, flush=True)
    try:
        sys.stdin.read()  # until the parent closes our stdin (or dies)
    finally:
        emu.close()


if __name__ == "__main__":
    main()
