"""Each common mistake driven through the real `swab` CLI (a subprocess): one line with the fix, no traceback,
the documented exit code (services/console/errors.py). Without a stack: no router, no task runner, a bad sample
id, a typo, the help of the passthrough commands. The run-time ones share one simulated stack: see
tests/test_cli_run.py."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import free_port

SWAB = str(Path(sys.executable).parent / "swab")
NO_STACK, USAGE = 3, 2


def swab(*args: str, cwd: str | Path = "/tmp", timeout: float = 60.0,
         env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """The installed `swab` entry point, run from elsewhere than the project (configs come from the project)."""
    return subprocess.run([SWAB, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)


def error_line(p: subprocess.CompletedProcess[str]) -> str:
    """The one error line: stderr holds it and, in this insecure suite, the loud INSECURE warning only."""
    text = p.stdout + p.stderr
    assert "Traceback" not in text, text
    lines = [ln for ln in p.stderr.splitlines() if ln.strip() and not ln.startswith("INSECURE:")]
    assert len(lines) == 1, p.stderr
    return lines[0]


def test_no_stack_up_is_one_line_naming_the_endpoint_and_swab_up():
    ep = f"tcp/127.0.0.1:{free_port()}"
    for cmd in (["run", "nucleic-acid", "--sample", "S1", "--patient", "P1"], ["status"], ["pause"], ["follow"]):
        p = swab(*cmd, "--connect", ep)
        assert p.returncode == NO_STACK, (cmd, p.stderr)
        assert error_line(p) == f"no stack answers on {ep} — start it with 'swab up'", cmd


def test_a_router_without_a_task_runner_is_no_stack_too(endpoint: str):
    p = swab("status", "--connect", endpoint)
    assert p.returncode == NO_STACK, p.stderr
    assert error_line(p) == f"no task runner answers on {endpoint} — start it with 'swab up'"
    # A command's query times out with no alive/task token behind it: no stack, not "the runner failed".
    p = swab("confirm", "--connect", endpoint, "--timeout", "0.5")
    assert p.returncode == NO_STACK, p.stderr
    assert error_line(p) == f"no stack answers on {endpoint} — start it with 'swab up'"


def test_the_default_endpoint_comes_from_the_project_not_the_working_directory(tmp_path: Path):
    # From an empty directory: the project's configs/zenoh/client.json5 is found (its tls/ endpoint, made tcp/
    # by the insecure suite); before, this was "zenoh config configs/zenoh/client.json5 does not exist".
    p = swab("status", cwd=tmp_path, timeout=30.0)
    assert p.returncode == NO_STACK, p.stderr
    assert error_line(p) == "no stack answers on tcp/127.0.0.1:7447 — start it with 'swab up'"
    p = swab("status", "--config", str(tmp_path / "nowhere"), cwd=tmp_path)
    assert p.returncode == USAGE
    assert error_line(p).startswith(f"no configuration set at {tmp_path / 'nowhere'} — pass --config DIR")


def test_secure_without_certificates_or_with_a_plain_endpoint_is_one_line_with_the_fix(tmp_path: Path):
    secure = {k: v for k, v in os.environ.items() if k != "SWAB_INSECURE"}
    p = swab("status", "--pki", str(tmp_path / "nopki"), env=secure)
    assert p.returncode == USAGE
    assert error_line(p) == (f"no PKI at {tmp_path / 'nopki'} (ca.pem missing): run `swab certs init "
                             f"{tmp_path / 'nopki'}` or point [bus].pki at the deployment's certificates "
                             "(docs/security.md)")
    p = swab("status", "--connect", "tcp/127.0.0.1:7447", env=secure)
    assert p.returncode == USAGE
    assert error_line(p).startswith("connect endpoint 'tcp/127.0.0.1:7447' is not TLS: use tls/HOST:PORT")


@pytest.mark.parametrize(("flag", "value", "rule"), [
    ("--sample", "bad id", "1-64 characters: letters, digits and _ . : -"),
    ("--sample", "x" * 65, "1-64 characters: letters, digits and _ . : -"),
    ("--patient", "P/1", "1-64 characters: letters, digits and _ . : -"),
])
def test_an_invalid_id_names_the_option_and_its_rule_before_anything_is_sent(flag: str, value: str, rule: str):
    args = {"--sample": "S1", "--patient": "P1", flag: value}
    # No stack on this port: the value is refused first (exit 2), it never gets as far as "no stack" (3).
    p = swab("run", "nucleic-acid", *[x for kv in args.items() for x in kv], "--connect",
             f"tcp/127.0.0.1:{free_port()}")
    assert p.returncode == USAGE, p.stderr
    assert error_line(p) == f"invalid {flag} {value!r}: {rule}"


def test_a_typo_suggests_the_command():
    p = swab("runn")
    assert p.returncode == USAGE
    assert error_line(p) == "swab: No such command 'runn'. Did you mean 'run'? — see 'swab --help'"
    p = swab("statsu")
    assert "Did you mean 'status'" in error_line(p)


def test_usage_errors_are_one_line_in_typer_and_argparse_commands():
    p = swab("run", "--sample", "S1")
    assert p.returncode == USAGE and error_line(p) == "swab run: Missing argument 'procedure' — see 'swab run --help'"
    p = swab("up", "--bogus")
    assert p.returncode == USAGE and error_line(p) == "swab up: unrecognized arguments: --bogus — see 'swab up --help'"


def test_every_command_has_its_own_single_help():
    top = swab("--help")
    assert top.returncode == 0
    for word in ("run", "follow", "status", "rearm", "ledger", "up", "record", "workspace", "Exit codes: 0 ok",
                 "3 no stack answers", "130 interrupted"):
        assert word in " ".join(top.stdout.split()), word  # rich wraps the help at the terminal's width
    ws = swab("workspace", "--help")
    assert ws.returncode == 0 and "Usage: swab workspace" in ws.stdout and "--samples" in ws.stdout, ws.stdout
    mon = swab("monitor", "--help")
    assert mon.returncode == 0, mon.stderr
    assert mon.stdout.count("usage: swab monitor") == 1, mon.stdout  # one screen, not two
    assert mon.stdout.count("--config") >= 1 and "--save OUT.rrd" in mon.stdout
    for cmd in ("run", "follow", "status", "ledger", "rearm", "estop"):
        h = swab(cmd, "--help")
        assert h.returncode == 0 and f"Usage: swab {cmd}" in h.stdout, (cmd, h.stdout)
