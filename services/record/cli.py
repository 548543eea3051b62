"""`swab record` and `swab replay`: record the bus to MCAP, replay a recording, check a file."""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

from services.common.bus import BusError, zenoh_config
from services.common.config import setup_logging
from services.common.runtime import stop_on_signals

DEFAULT_ZENOH = "configs/zenoh/client.json5"


def _bus_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="zenoh endpoint to connect to (overrides the zenoh file)")
    ap.add_argument("--zenoh", default=DEFAULT_ZENOH, help=f"zenoh session config (default {DEFAULT_ZENOH})")
    ap.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])


def record_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="swab record", description=(
        "Record every sample, liveliness change and query under the prefix to an MCAP file. "
        "Stops on Ctrl-C / SIGTERM (or after --duration) and finishes the file; a killed recorder's "
        "file is still readable up to its last chunk (`swab replay FILE --check`)."))
    ap.add_argument("-o", "--output", required=True, metavar="FILE.mcap")
    ap.add_argument("keys", nargs="*", metavar="KEYS",
                    help="key expressions to record (default <prefix>/**)")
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
    import zenoh

    from .recorder import Recorder

    try:
        session = zenoh.open(zenoh_config(args.zenoh, args.connect or None))
    except (BusError, ValueError) as exc:
        sys.stderr.write(f"swab record: {exc}\n")
        return 2
    except Exception as exc:  # zenoh.ZError: cannot connect
        sys.stderr.write(f"swab record: cannot open zenoh session: {exc}\n")
        return 2
    stop = threading.Event()
    stop_on_signals(stop)
    try:
        rec = Recorder(session, args.output, prefix=args.prefix, keys=args.keys or None,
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


def replay_main(argv: list[str]) -> int:
    if "--check" in argv:
        rest = [a for a in argv if a not in ("--check", "--json")]
        return check_main(rest[0], "--json" in argv)
    sys.stderr.write("swab replay: not implemented yet\n")
    return 2


if __name__ == "__main__":
    sys.exit(main())
