"""The options every bus command shares (typer annotations), and building a validated command from them."""

from __future__ import annotations

import time
import uuid
from pathlib import Path
from typing import Annotated, Any, TypeVar

import msgspec
import typer

from .errors import USAGE, CliError
from .session import DEFAULT_CONFIGS, BusOpts

Connect = Annotated[list[str] | None, typer.Option(
    "--connect", metavar="ENDPOINT", show_default=False,
    help="router endpoint, e.g. tls/127.0.0.1:7447 (repeatable; default: the config set's zenoh/client.json5)")]
Prefix = Annotated[str, typer.Option(help="key-expression prefix of the robot")]
Timeout = Annotated[float, typer.Option(min=0.1, max=600.0, help="how long to wait for a reply, s")]
Config = Annotated[Path | None, typer.Option(
    "--config", metavar="DIR", help="configuration set (default: the installed project's configs/, "
    "whatever the working directory)", show_default=False)]
Pki = Annotated[str | None, typer.Option(
    metavar="DIR", help="the deployment's certificates (default .swab/pki in the project); the CLI's role is "
    "`operator`", show_default=False)]
Insecure = Annotated[bool, typer.Option(
    "--insecure", help="plain TCP, no authentication (development only; or SWAB_INSECURE=1)")]


def bus_opts(connect: list[str] | None, prefix: str, timeout: float, config: Path | None, pki: str | None,
             insecure: bool) -> BusOpts:
    return BusOpts(connect=list(connect or []), prefix=prefix, timeout_s=timeout,
                   configs=(config or DEFAULT_CONFIGS).resolve(), pki=pki, insecure=insecure)


def rid() -> str:
    return f"cli-{uuid.uuid4().hex[:12]}"


# The rules of the fields an operator types, in words (the types' regexes say the same).
RULES = {
    "sample_id": "1-64 characters: letters, digits and _ . : -",
    "patient_id": "1-64 characters: letters, digits and _ . : -",
    "confirmation": "3-256 characters",
    "reason": "at most 1024 characters",
}
T = TypeVar("T")


def build(cls: type[T], flags: dict[str, str], **fields: Any) -> T:
    """The command, validated here as the runner would (msgspec checks bounds only when decoding), so a bad
    value is one line naming the option and its rule, before anything is sent."""
    data = {"id": rid(), "stamp_ns": time.time_ns(), "seq": 0, **fields}
    try:
        return msgspec.convert(data, cls)
    except msgspec.ValidationError as exc:
        text = str(exc)
        field = text.rsplit("$.", 1)[-1].split("[", 1)[0].strip("`") if "$." in text else ""
        flag = flags.get(field, field or "value")
        rule = RULES.get(field) or text.split(" - at ", 1)[0]
        raise CliError(f"invalid {flag} {fields.get(field)!r}: {rule}", USAGE) from None
