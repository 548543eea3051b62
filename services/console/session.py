"""The operator's session on the bus: configs from the project (not the working directory), and every way of
finding no stack (no router, or no task runner behind it) turned into one line with the fix."""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import zenoh

from services.common import tls
from services.common.bus import BusConfig, BusError, RequestError, open_session, request
from services.common.keys import Keys
from services.interfaces.task import TaskReply

from .errors import NO_STACK, USAGE, CliError, first_line

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[2]  # the project (services/common/launch.py's ROOT, without its imports)
DEFAULT_CONFIGS = ROOT / "configs"
ROLE = "operator"  # the CLI's certificate (services/common/pki.py ROLES)


def project_path(p: str | Path) -> Path:
    """A path from a config: relative ones are the project's (the services run in the project root)."""
    q = Path(p)
    return q if q.is_absolute() else ROOT / q


@dataclass
class BusOpts:
    """What every bus command takes: --connect, --prefix, --timeout, --config, --pki, --insecure."""

    connect: list[str] = field(default_factory=list)
    prefix: str = "swab"
    timeout_s: float = 5.0
    configs: Path = DEFAULT_CONFIGS
    pki: str | None = None
    insecure: bool = False

    @property
    def zenoh_file(self) -> Path:
        return self.configs / "zenoh" / "client.json5"

    def endpoint(self) -> str:
        """Where the stack is looked for, as the messages name it."""
        if self.connect:
            return ", ".join(self.connect)
        try:
            eps = json.loads(zenoh.Config.from_file(str(self.zenoh_file)).get_json("connect/endpoints"))
        except Exception:
            return str(self.zenoh_file)
        return ", ".join(tls.endpoint_for(str(e), self.insecure) for e in eps) or str(self.zenoh_file)

    def bus(self) -> BusConfig:
        if not self.configs.is_dir():
            raise CliError(f"no configuration set at {self.configs} — pass --config DIR (default {DEFAULT_CONFIGS})",
                           USAGE)
        if not self.zenoh_file.is_file():
            raise CliError(f"no zenoh client config at {self.zenoh_file} — pass --config DIR with zenoh/client.json5",
                           USAGE)
        return BusConfig(prefix=self.prefix, zenoh=str(self.zenoh_file), connect=list(self.connect),
                         pki=self.pki or ".swab/pki", insecure=self.insecure)


def no_stack(opts: BusOpts, what: str = "no stack answers") -> CliError:
    return CliError(f"{what} on {opts.endpoint()} — start it with 'swab up'", NO_STACK)


def keys_of(opts: BusOpts) -> Keys:
    try:
        return Keys(opts.prefix)
    except ValueError as exc:
        raise CliError(f"{exc} (--prefix)", USAGE) from None


@contextmanager
def operator_session(opts: BusOpts) -> Iterator[tuple[zenoh.Session, Keys]]:
    """The operator's session (closed on exit); CliError when it cannot be had."""
    keys = keys_of(opts)
    bus = opts.bus()
    try:
        session = open_session(bus, ROLE)
    except BusError as exc:
        raise _open_error(opts, first_line(str(exc))) from None
    try:
        yield session, keys
    finally:
        session.close()


def _open_error(opts: BusOpts, text: str) -> CliError:
    if "Unable to connect" not in text:
        return CliError(text, USAGE)  # a bad zenoh file, a missing PKI: the message names the file and the fix
    _, _, why = text.partition("; ")  # open_session's TLS verdict, when secure
    if not why or why.startswith("cannot reach") or why.startswith("no answer"):
        return no_stack(opts)
    return CliError(f"cannot connect to {opts.endpoint()}: {why}", USAGE)


def alive_services(session: zenoh.Session, keys: Keys, timeout_s: float = 1.0) -> list[str]:
    """The names under alive/* (services and commanding clients), from the router's liveliness table."""
    names = []
    for rep in session.liveliness().get(keys.alive_all, timeout=timeout_s):
        if rep.ok is not None:
            names.append(str(rep.ok.key_expr).rsplit("/", 1)[-1])
    return sorted(set(names))


def task_command(session: zenoh.Session, keys: Keys, opts: BusOpts, cmd: msgspec.Struct, name: str) -> TaskReply:
    """Send a task command; a timeout without the runner's alive/task token is "no stack", not a failure."""
    try:
        return request(session, keys.task_cmd, cmd, TaskReply, timeout_s=opts.timeout_s)  # type: ignore[arg-type]
    except RequestError as exc:
        if exc.code == "timeout":
            if "task" not in alive_services(session, keys, min(opts.timeout_s, 1.0)):
                raise no_stack(opts) from None
            raise CliError(f"swab {name}: the task runner did not answer within {opts.timeout_s:g} s — "
                           "is the machine overloaded? retry with a longer --timeout") from None
        if exc.code in ("invalid_message", "decode", "validation"):
            raise CliError(f"swab {name}: the task runner refused the command: {exc.message}", USAGE) from None
        raise CliError(f"swab {name}: {exc.code}: {exc.message}") from None
