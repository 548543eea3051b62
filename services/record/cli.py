"""`swab record` and `swab replay`: record the bus to MCAP, replay a recording, check a file."""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from services.common import tls
from services.common.bus import BusConfig, BusError, open_session
from services.common.config import setup_logging
from services.common.runtime import stop_on_signals
from services.console.errors import first_line

from .schemas import suffix_of

if TYPE_CHECKING:
    from .result import ReadResult

DEFAULT_ZENOH = str(tls.ROOT / "configs/zenoh/client.json5")  # the project's, from any working directory


def _bus_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="zenoh endpoint to connect to (overrides the zenoh file)")
    ap.add_argument("--zenoh", default=DEFAULT_ZENOH, help=f"zenoh session config (default {DEFAULT_ZENOH})")
    ap.add_argument("--pki", default=".swab/pki", metavar="DIR",
                    help="the deployment's certificates (default .swab/pki); the recorder's identity is `recorder`")
    ap.add_argument("--insecure", action="store_true",
                    help="plain TCP without authentication or access control (development only)")
    ap.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                    help="log verbosity")


def _open_failed(cmd: str, exc: BusError, connect: list[str]) -> int:
    """One line and the exit code of `swab` (services/console/errors.py): 3 when no router answers, else 2."""
    text = first_line(str(exc))
    if "Unable to connect" in text:
        where = ", ".join(connect) or "the zenoh file's endpoint"
        sys.stderr.write(f"swab {cmd}: no stack answers on {where} — start it with 'swab up'\n")
        return 3
    sys.stderr.write(f"swab {cmd}: {text}\n")
    return 2


def record_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="swab record", description=(
        "Record every sample, liveliness change and query under the prefix to an MCAP file. "
        "Stops on Ctrl-C / SIGTERM (or after --duration) and finishes the file; a killed recorder's "
        "file is still readable up to its last chunk (`swab replay FILE --check`)."))
    ap.add_argument("-o", "--output", required=True, metavar="FILE.mcap", help="the MCAP file to write")
    ap.add_argument("keys", nargs="*", metavar="KEYS",
                    help="key expressions to record, absolute or relative to the prefix (default <prefix>/**)")
    ap.add_argument("--prefix", default="swab", help="key-expression prefix (default swab)")
    ap.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    ap.add_argument("--chunk-size", type=int, default=64 * 1024, metavar="BYTES",
                    help="close (and flush) a chunk every BYTES (default 65536); at most one is lost on kill -9")
    ap.add_argument("--flush-interval", type=float, default=0.25, metavar="S",
                    help="close a chunk at least every S seconds (default 0.25)")
    ap.add_argument("--no-queries", action="store_true", help="do not record query bodies")
    ap.add_argument("--no-liveliness", action="store_true", help="do not record liveliness tokens")
    _bus_args(ap)
    return ap


def record_main(argv: list[str]) -> int:
    args = record_parser().parse_args(argv)
    setup_logging(args.log_level)

    from .recorder import Recorder

    bus = BusConfig(prefix=args.prefix, zenoh=args.zenoh, connect=list(args.connect), pki=args.pki,
                    insecure=args.insecure)
    try:
        session = open_session(bus, "recorder")  # one attempt: no stack is said at once
    except BusError as exc:
        return _open_failed("record", exc, args.connect)
    except ValueError as exc:
        sys.stderr.write(f"swab record: {exc}\n")
        return 2
    stop = threading.Event()
    stop_on_signals(stop)
    try:
        keys = [k if k.startswith(args.prefix + "/") or k.startswith("**") else f"{args.prefix}/{k.strip('/')}"
                for k in args.keys]
        rec = Recorder(session, args.output, prefix=args.prefix, keys=keys or None,
                       chunk_size=args.chunk_size, flush_interval_s=args.flush_interval,
                       queries=not args.no_queries, liveliness=not args.no_liveliness)
        rec.start()
        sys.stdout.write(f"recording {', '.join(rec.exprs)} to {args.output} (Ctrl-C to stop)\n")
        sys.stdout.flush()
        t0 = time.monotonic()
        while not stop.wait(0.2):
            if args.duration is not None and time.monotonic() - t0 >= args.duration:
                break
        st = rec.stop()
    except (OSError, ValueError, RuntimeError) as exc:
        sys.stderr.write(f"swab record: {exc}\n")
        return 1
    finally:
        session.close()
    sys.stdout.write(f"{st.written} messages ({st.chunks} chunks, {st.bytes} bytes) written to {args.output}\n")
    for topic, n in sorted(st.per_topic.items()):
        sys.stdout.write(f"  {n:8d}  {topic}\n")
    return 0


def check_main(path: str, as_json: bool) -> int:
    from .reader import read_recording, stats_of

    res = read_recording(path)
    if as_json:
        sys.stdout.write(json.dumps(stats_of(res), indent=2) + "\n")
    else:
        sys.stdout.write(res.summary() + "\n")
        for topic, n in sorted(stats_of(res)["per_topic"].items()):
            sys.stdout.write(f"  {n:8d}  {topic}\n")
    for e in res.errors:
        sys.stderr.write(f"swab replay: {path}: {e}\n")
    if res.not_mcap:
        return 2
    return 0 if res.ok else 1


def main(argv: list[str] | None = None) -> int:
    """`main(["record", ...])` or `main(["replay", ...])`; returns the exit code."""
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] not in ("record", "replay"):
        sys.stderr.write("usage: swab record -o FILE.mcap [KEYS...] | swab replay FILE.mcap [options]\n")
        return 2
    if args[0] == "record":
        return record_main(args[1:])
    return replay_main(args[1:])


def replay_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="swab replay", description=(
        "Republish a recording with its original timing (scaled by --speed) or as fast as possible "
        "(--fast). Publishers block rather than drop, so every message arrives, in order. Liveliness "
        "tokens are declared and undeclared as recorded. A truncated or corrupted file is replayed as far "
        "as it can be recovered, and the exit code is 1."))
    ap.add_argument("file", metavar="FILE.mcap", help="the recording to replay")
    speed = ap.add_mutually_exclusive_group()
    speed.add_argument("--speed", type=float, default=1.0, metavar="X", help="time scale (2 = twice as fast)")
    speed.add_argument("--fast", action="store_true", help="no waits: as fast as flow control allows")
    ap.add_argument("--only", nargs="+", action="extend", default=[], metavar="KEYS",
                    help="replay only these key expressions (absolute, or relative to the recorded prefix)")
    ap.add_argument("--exclude", nargs="+", action="extend", default=[], metavar="KEYS",
                    help="do not replay these key expressions")
    ap.add_argument("--to-rerun", metavar="OUT.rrd", help="convert to a Rerun recording instead of publishing")
    ap.add_argument("--check", action="store_true", help="only read the file and report (no bus)")
    ap.add_argument("--json", action="store_true", help="with --check: print the report as JSON")
    ap.add_argument("--queries", action="store_true",
                    help="also replay recorded queries (commands: motors/cmd moves motors!) and await replies")
    ap.add_argument("--no-liveliness", action="store_true", help="do not replay liveliness tokens")
    ap.add_argument("--skip-invalid", action="store_true", help="skip messages that do not decode into their type")
    ap.add_argument("--prefix", default=None, help="replay under this prefix instead of the recorded one")
    ap.add_argument("--timebase", choices=["log", "publish"], default="log",
                    help="timing from receive times (log, default) or from source stamps (publish)")
    ap.add_argument("--wait-subscribers", type=float, default=2.0, metavar="S",
                    help="wait up to S s for every key to have a subscriber before starting (default 2)")
    _bus_args(ap)
    return ap


def replay_main(argv: list[str]) -> int:
    args = replay_parser().parse_args(argv)
    setup_logging(args.log_level)
    if args.check:
        return check_main(args.file, args.json)
    from .reader import read_recording

    res = read_recording(args.file)
    for e in res.errors:
        sys.stderr.write(f"swab replay: {args.file}: {e}\n")
    if res.not_mcap or not res.messages:
        sys.stderr.write(f"swab replay: {args.file}: nothing to replay\n")
        return 2
    if args.to_rerun:
        return to_rerun(res, args)

    from .replay import Replayer

    if not tls.insecure_requested(args.insecure):
        # Replaying republishes every recorded key as its publisher: the access control rightly forbids
        # that to any one identity, and a live robot must never receive recorded commands.
        sys.stderr.write("swab replay: replaying onto a bus impersonates every publisher; only onto a "
                         "development bus in plain TCP (--insecure), never onto the robot's\n")
        return 2
    try:
        session = open_session(BusConfig(zenoh=args.zenoh, connect=list(args.connect), insecure=True))
    except BusError as exc:
        return _open_failed("replay", exc, args.connect)
    stop = threading.Event()
    stop_on_signals(stop)
    try:
        with Replayer(res, session, speed=args.speed, fast=args.fast, only=args.only, exclude=args.exclude,
                      prefix=args.prefix, timebase=args.timebase, liveliness=not args.no_liveliness,
                      queries=args.queries, skip_invalid=args.skip_invalid) as rp:
            missing = rp.wait_matching(args.wait_subscribers)
            if missing:
                sys.stderr.write(f"swab replay: no subscriber yet on {', '.join(missing)} (replaying anyway)\n")
            st = rp.run(stop)
            time.sleep(0.2)  # let the last samples leave the session before it closes
    except ValueError as exc:
        sys.stderr.write(f"swab replay: {exc}\n")
        return 2
    finally:
        session.close()
    t = st.timing()
    sys.stdout.write(
        f"replayed {st.published} samples, {st.tokens_declared} tokens, {st.queries} queries "
        f"({st.query_replies} replies) in {st.duration_s:.3f} s; lateness mean {t['mean_ms']:.3f} ms, "
        f"p99 {t['p99_ms']:.3f} ms, max {t['max_ms']:.3f} ms\n")
    return 0 if res.ok else 1


def _monitor_logger() -> tuple[Callable[..., bool], Any] | None:
    """The live monitor's `log_sample(rec, key_suffix, payload, stamp_ns)` and its layout module, if present."""
    import importlib

    for name in ("services.monitor.handlers", "services.monitor"):
        try:
            mod = importlib.import_module(name)
        except ImportError:
            continue
        fn = getattr(mod, "log_sample", None)
        if callable(fn):
            try:
                layout = importlib.import_module("services.monitor.layout")
            except ImportError:
                layout = None
            return fn, layout
    return None


def to_rerun(res: ReadResult, args: argparse.Namespace) -> int:
    """`--to-rerun OUT.rrd`: every sample through the live monitor's `log_sample`, with its blueprint and scene."""
    found = _monitor_logger()
    if found is None:
        sys.stderr.write("swab replay: --to-rerun needs services.monitor's log_sample, which is not available\n")
        return 2
    log_sample, layout = found
    import rerun as rr

    from .replay import Replayer

    out = Path(args.to_rerun)
    out.parent.mkdir(parents=True, exist_ok=True)
    run_id = res.recorder.get("run_id") or None
    rec = rr.RecordingStream("cruciswab", recording_id=run_id)
    bp = layout.blueprint() if layout is not None and hasattr(layout, "blueprint") else None
    rec.set_sinks(rr.FileSink(str(out)), default_blueprint=bp)
    if layout is not None and hasattr(layout, "static_scene"):
        station = Path("configs/station.toml")
        layout.static_scene(rec, station if station.is_file() else None)
    sel = Replayer(res, None, only=args.only, exclude=args.exclude, liveliness=False).messages  # filters only
    logged = skipped = 0
    for m in sel:
        rec.set_time("log_time", timestamp=m.log_time * 1e-9)  # the recorded receive time, not now
        if log_sample(rec, suffix_of(m.topic, res.prefix), m.data, m.log_time):
            logged += 1
        else:
            skipped += 1
    rec.flush()
    rec.disconnect()
    sys.stdout.write(f"wrote {out}: {logged} samples logged, {skipped} without a monitor handler or invalid\n")
    return 0 if res.ok else 1


if __name__ == "__main__":
    sys.exit(main())
