"""What every benchmark script shares: a free loopback port for its own router, a config copy with overlays."""

from __future__ import annotations

import copy
import shutil
import socket
import tomllib
from pathlib import Path
from typing import Any


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def merge(base: dict[str, Any], over: dict[str, Any]) -> None:
    """`over` merged into `base`, table by table (the value of a key both hold: `over`'s)."""
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            merge(base[k], v)
        else:
            base[k] = copy.deepcopy(v)


def config_copy(root: Path, tmp: Path, *overlays: dict[str, dict[str, Any]]) -> Path:
    """`root`/configs copied to `tmp`/configs with each overlay (file -> nested table) merged in, in order; the
    files that name other files point into the copy, the ledger and the pseudonym key live in `tmp`."""
    import tomli_w

    d = tmp / "configs"
    shutil.copytree(root / "configs", d)
    ov: dict[str, dict[str, Any]] = {
        "task.toml": {"task": {"ledger": str(tmp / "ledger.sqlite"), "procedure": str(d / "procedure.toml"),
                               "pseudonym_key": str(tmp / "secrets/pseudonym.key")}},
        "sim.toml": {"sim": {"station": str(d / "station.toml"), "robot": str(d / "robot.toml")}},
    }
    for o in overlays:
        for f, t in o.items():
            merge(ov.setdefault(f, {}), t)
    for f, t in ov.items():
        data = tomllib.loads((d / f).read_text())
        merge(data, t)
        (d / f).write_text(tomli_w.dumps(data))
    return d
