"""Where the recording goes: an .rrd file, a gRPC server for remote viewers, a local viewer; never a stall."""

from __future__ import annotations

import logging
import os
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from .config import MonitorParams

log = logging.getLogger(__name__)


def viewer_executable(configured: str) -> str | None:
    """The `rerun` viewer binary: the configured one, the one inside rerun-sdk, or `rerun` on PATH."""
    if configured:
        return configured
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).parent / "rerun"
        if exe.is_file():
            return str(exe)
    except ImportError:
        pass
    return shutil.which("rerun")


def compact(path: Path, exe: str | None, timeout_s: float = 60.0) -> bool:
    """Rewrite a closed .rrd with its chunks merged (`rerun rrd optimize`, object-store profile), in place.

    The SDK can only batch what it holds at one tick; the file as a whole can be merged to the lower
    bound `rerun rrd stats` reports. The original stays untouched until the merged file is complete.
    """
    if exe is None or not path.is_file():
        return False
    tmp = path.with_name(path.name + ".compacting")
    t0 = time.monotonic()
    try:
        done = subprocess.run([exe, "rrd", "optimize", "-o", str(tmp), str(path)], stdin=subprocess.DEVNULL,
                              capture_output=True, timeout=timeout_s, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        log.warning("monitor: %s not compacted (%s): kept as written", path, exc)
        tmp.unlink(missing_ok=True)
        return False
    if done.returncode != 0 or not tmp.is_file():
        err = done.stderr.decode(errors="replace").strip().splitlines()
        log.warning("monitor: %s not compacted (%s): kept as written", path, err[-1] if err else done.returncode)
        tmp.unlink(missing_ok=True)
        return False
    rows = _rows(path), _rows(tmp)
    if rows[0] is None or rows[0] != rows[1]:  # e.g. a file without its footer reads as empty
        log.warning("monitor: %s not compacted (rows %s -> %s): kept as written", path, *rows)
        tmp.unlink(missing_ok=True)
        return False
    before = path.stat().st_size
    os.replace(tmp, path)
    log.info("monitor: %s compacted in %.1f s (%d -> %d bytes)", path, time.monotonic() - t0, before,
             path.stat().st_size)
    return True


def _rows(path: Path) -> int | None:
    """Rows in the first recording of an .rrd, from its footer's manifest (no chunk is read); None if unreadable."""
    try:
        summary = RrdReader(path).store().summary()
    except (OSError, ValueError, RuntimeError):
        return None
    return sum(int(n) for n in re.findall(r"\brows=(\d+)", summary))


class Sinks:
    """One RecordingStream with every configured sink.

    Rerun's client sink (`GrpcSink`, what `rr.connect_grpc`/`rr.spawn` use) blocks `set_sinks` and the
    final disconnect for about 5 s each when no viewer listens (measured with rerun 0.41). The monitor
    therefore never connects out: it writes a file and/or hosts a gRPC server, and viewers (the spawned
    native one, the web viewer, a remote `rerun rerun+http://HOST:PORT/proxy`) connect to it. Logging and
    shutdown cost the same whether or not a viewer is there.
    """

    def __init__(self, p: MonitorParams, bp: rrb.Blueprint | None = None) -> None:
        self.params = p
        self.children: list[subprocess.Popen[bytes]] = []
        self.uri: str | None = None
        sinks: list[rr.FileSink | rr.GrpcServerSink] = []
        if p.save:
            Path(p.save).parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(p.save))
        if p.serve or p.spawn:
            server = rr.GrpcServerSink(bind_ip=p.bind, port=p.grpc_port, server_memory_limit=p.server_memory_limit)
            sinks.append(server)
            host = "127.0.0.1" if p.bind in ("0.0.0.0", "::") else p.bind
            self.uri = f"rerun+http://{host}:{p.grpc_port}/proxy"
        # With no sink a recording buffers in memory forever: a sink-less monitor logs nothing instead.
        # Rows go out in one chunk per entity per tick: Rerun's 200 ms default made ~90 chunks per entity
        # in a 20 s run (`rerun rrd stats`: 57x over the lower bound). The viewer merges live chunks anyway.
        batcher = rr.ChunkBatcherConfig(flush_tick=p.batch_tick_s, flush_num_bytes=p.batch_max_bytes)
        self.rec = rr.RecordingStream(p.application_id, recording_id=p.recording_id or None,
                                      default_enabled=bool(sinks), batcher_config=batcher)
        if sinks:
            self.rec.set_sinks(*sinks, default_blueprint=bp)
        else:
            log.warning("monitor: no sink configured (--save, --serve or --spawn): nothing is recorded")
        if p.save:
            log.info("monitor: recording to %s", p.save)
        if self.uri:
            log.info("monitor: gRPC server on %s:%d; connect a viewer with `rerun %s`", p.bind, p.grpc_port, self.uri)
        if p.serve and p.web_viewer:
            self._web_viewer()
        if p.spawn:
            self._spawn_viewer()

    def _start(self, what: str, args: list[str], detach: bool) -> subprocess.Popen[bytes] | None:
        exe = viewer_executable(self.params.viewer_executable)
        if exe is None:
            log.warning("monitor: no `rerun` executable found: %s not started", what)
            return None
        env = dict(os.environ, RERUN_APP_ONLY="true")
        try:
            proc = subprocess.Popen([exe, *args], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                    stderr=subprocess.DEVNULL, env=env, start_new_session=detach)
        except OSError as exc:
            log.warning("monitor: %s not started (%s): the recording continues without it", what, exc)
            return None
        log.info("monitor: %s started (pid %d)", what, proc.pid)
        return proc

    def _web_viewer(self) -> None:
        # rr.serve_web_viewer() always binds 0.0.0.0 in rerun 0.41; the CLI's --bind is honoured.
        p = self.params
        proc = self._start("web viewer", ["--serve-web", "--bind", p.bind, "--web-viewer-port", str(p.web_port),
                                          str(self.uri)], detach=False)
        if proc is not None:
            self.children.append(proc)
            host = "127.0.0.1" if p.bind in ("0.0.0.0", "::") else p.bind
            log.info("monitor: web viewer on http://%s:%d/?url=%s", host, p.web_port, self.uri)

    def _spawn_viewer(self) -> None:
        # The native viewer is the user's window: it is detached and outlives the monitor with its data.
        self._start("native viewer", [str(self.uri)], detach=True)

    def close(self) -> None:
        """Flush and close the recording (the .rrd gets its footer), then stop the web viewer."""
        try:
            self.rec.flush(timeout_sec=self.params.flush_timeout_s)
        except RuntimeError as exc:
            log.warning("monitor: flush incomplete: %s", exc)
        self.rec.disconnect()
        p, out = self.params, Path(self.params.save)
        if p.save and p.compact_on_close and out.is_file():
            if out.stat().st_size <= p.compact_max_bytes:
                compact(out, viewer_executable(p.viewer_executable), p.compact_timeout_s)
            else:
                log.info("monitor: %s left as written (over %d bytes): `rerun rrd optimize` merges its chunks",
                         out, p.compact_max_bytes)
        for proc in self.children:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(3.0)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
        self.children.clear()
