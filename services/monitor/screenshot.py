"""`python -m services.monitor.screenshot RUN.rrd OUT.png`: the viewer's own screenshot of a recording at a moment.

Used for docs/img/rerun-demo.png. The recording is cut after `--at-s` seconds of its `source` timeline and
opened with the monitor's blueprint following the end, so the picture shows that moment. Without a display
it runs the viewer under `xvfb-run` (apt: xvfb; a software Vulkan/GL driver such as Mesa's llvmpipe renders).
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import rerun.blueprint as rrb
from rerun.chunk import Chunk, LazyChunkStream, RrdReader

from .layout import blueprint
from .sinks import viewer_executable

log = logging.getLogger(__name__)


def cut(src: Path, dst: Path, at_s: float | None) -> tuple[str, str]:
    """Copy the first recording of `src` into `dst`, without rows later than `at_s` after its first `source` stamp."""
    reader = RrdReader(src)
    entry = reader.recordings()[0]
    chunks = list(reader.stream().to_chunks())
    if at_s is not None:
        starts = [pc.min(c.to_record_batch().column("source").cast(pa.int64())).as_py()
                  for c in chunks if not c.is_static and "source" in c.timeline_names]
        limit = min(s for s in starts if s is not None) + int(at_s * 1e9)

        def keep(c: Chunk) -> list[Chunk]:
            if c.is_static or "source" not in c.timeline_names:
                return [c]
            batch = c.to_record_batch()
            mask = pc.less_equal(batch.column("source").cast(pa.int64()), limit)
            kept = batch.filter(mask)
            return Chunk.from_record_batch(kept, entity_path=str(c.entity_path)) if kept.num_rows else []

        chunks = [k for c in chunks for k in keep(c)]
    LazyChunkStream.from_iter(chunks).write_rrd(dst, application_id=entry.application_id,
                                                recording_id=entry.recording_id)
    return entry.application_id, entry.recording_id


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.monitor.screenshot", description=__doc__.splitlines()[0])
    ap.add_argument("rrd", type=Path, help="a monitor recording (runs/<id>/monitor.rrd)")
    ap.add_argument("out", type=Path, help="the PNG to write")
    ap.add_argument("--at-s", type=float, default=None, help="seconds into the run (default: the end)")
    ap.add_argument("--size", default="1600x1000", help="window size in points (default 1600x1000)")
    ap.add_argument("--timeout-s", type=float, default=300.0, help="give up after this long (software rendering)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    exe = viewer_executable("")
    if exe is None:
        log.error("screenshot: no `rerun` viewer found (it ships with rerun-sdk)")
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        rrd, rbl = Path(tmp) / "cut.rrd", Path(tmp) / "view.rbl"
        app_id, _ = cut(args.rrd, rrd, args.at_s)
        blueprint(rrb.TimePanel(timeline="source", play_state="following", state="collapsed")).save(app_id, str(rbl))
        # --port auto: never hand the files to another viewer that holds the default port.
        cmd = [exe, "--port", "auto", str(rrd), str(rbl), "--screenshot-to", str(args.out.resolve()),
               "--window-size", args.size]
        if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
            xvfb = shutil.which("xvfb-run")
            if xvfb is None:
                log.error("screenshot: no display and no xvfb-run (apt-get install xvfb): the viewer cannot render")
                return 2
            cmd = [xvfb, "-a", "-s", "-screen 0 3840x2160x24", *cmd]
        args.out.parent.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, XDG_RUNTIME_DIR=os.environ.get("XDG_RUNTIME_DIR") or tmp)
        done = subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, timeout=args.timeout_s, check=False)
        if done.returncode != 0 or not args.out.is_file():
            sys.stderr.write(done.stderr.decode(errors="replace")[-3000:])
            log.error("screenshot: the viewer exited with %d and wrote no %s", done.returncode, args.out)
            return 1
    log.info("screenshot: wrote %s", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
