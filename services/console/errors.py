"""Exit codes of `swab` and the one-line error every command ends with (no traceback)."""

from __future__ import annotations

import re
import sys

OK = 0
FAILED = 1  # the operation failed or was refused (a rejected command, a failed run, a device that did not clear)
USAGE = 2  # a usage or configuration error (a typo, a bad value, a missing or invalid file)
NO_STACK = 3  # no stack answers: no router on the endpoint, or no task runner behind it
INTERRUPTED = 130  # Ctrl-C (128 + SIGINT); `swab run` detaches and the run goes on

EXIT_CODES = {
    OK: "ok",
    FAILED: "the operation failed or was refused",
    USAGE: "usage or configuration error",
    NO_STACK: "no stack answers (start it with 'swab up')",
    INTERRUPTED: "interrupted (Ctrl-C)",
}


def exit_codes_text() -> str:
    return "Exit codes: " + "; ".join(f"{c} {w}" for c, w in EXIT_CODES.items()) + "."


RUST_PATH = re.compile(r" at /\S+\.rs:\d+(:\d+)?")  # zenoh's errors end in "at /root/.cargo/...rs:388"


class CliError(Exception):
    """An error the operator can act on: one line (what went wrong — the fix) and the exit code."""

    def __init__(self, message: str, code: int = FAILED) -> None:
        super().__init__(message)
        self.message = " ".join(message.split())  # always one line
        self.code = code


def first_line(text: str) -> str:
    """The first line of a library's message, without zenoh's Rust source path."""
    line = text.strip().splitlines()[0] if text.strip() else ""
    return RUST_PATH.sub("", line).strip()


def say(text: str) -> None:
    """One line (or block) to the operator on stdout, flushed (a pipe or log sees it at once)."""
    sys.stdout.write(text + "\n")
    sys.stdout.flush()
