"""Add the derived Foxglove channels to a recording made without them (`python -m services.record.foxglove_convert`).

Every raw message is copied as recorded (channel, payload, log and publish time, in file order), then the
same deriver the recorder runs adds the Foxglove view. Older recordings kept no camera attachments, so their
images are stamped with the receive time; derived channels already in the source are rebuilt, not copied.
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

from .foxglove_derive import FoxgloveDeriver
from .reader import read_recording
from .recorder import CHUNK_SIZE
from .schemas import DERIVED, SAMPLE
from .sink import McapSink

log = logging.getLogger(__name__)


@dataclass
class Converted:
    copied: int
    derived: int
    errors: list[str]  # what the reader could not recover in the source (the copy has the rest)


def add_foxglove(src: str | Path, dst: str | Path, deriver: FoxgloveDeriver | None = None,
                 compression: str = "zstd") -> Converted:
    """Write `dst`: the raw messages of `src` and their derived Foxglove channels."""
    if Path(src).resolve() == Path(dst).resolve():
        raise ValueError(f"{dst}: the output must be another file than the recording")
    res = read_recording(src, check=False)
    if res.not_mcap:
        raise ValueError("; ".join(res.errors) or f"{src} is not an MCAP file")
    d = deriver or FoxgloveDeriver.from_configs(res.prefix)
    meta = {k: v for k, v in res.recorder.items() if k not in ("start_ns", "prefix")}
    sink = McapSink(dst, res.prefix, {**meta, "foxglove": "true", "converted_from": str(src)}, compression)
    copied = derived = 0
    try:
        for m in res.messages:
            if m.kind == DERIVED:
                continue
            sink.write(m.kind, m.topic, m.data, m.zenoh_encoding, m.log_time, m.publish_time)
            copied += 1
            if m.kind == SAMPLE:
                for x in d.derive(m.topic, m.data, None, m.log_time):
                    sink.write_derived(x.topic, x.schema_name, x.data, m.log_time, x.publish_ns)
                    derived += 1
            if sink.pending >= CHUNK_SIZE:
                sink.flush()
    finally:
        sink.close({"received": str(copied), "written": str(copied), "dropped": "0"})
    return Converted(copied, derived, list(res.errors))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.record.foxglove_convert", description=(
        "Copy a recording and add the Foxglove channels (camera, frames, scene) the recorder now writes."))
    ap.add_argument("src", metavar="IN.mcap")
    ap.add_argument("dst", metavar="OUT.mcap")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        out = add_foxglove(args.src, args.dst)
    except (OSError, ValueError) as exc:
        sys.stderr.write(f"foxglove_convert: {exc}\n")
        return 2
    for e in out.errors:
        sys.stderr.write(f"foxglove_convert: {args.src}: {e}\n")
    sys.stdout.write(f"{args.dst}: {out.copied} messages copied, {out.derived} Foxglove messages added\n")
    return 1 if out.errors else 0


if __name__ == "__main__":
    sys.exit(main())
