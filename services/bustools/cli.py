"""`swab topics | echo | hz | call`: live inspection of the bus, every key, type and rate from the topic registry."""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.text import Text

from services.interfaces import topics
from services.interfaces.topics import Kind

from . import admin
from .call import build_request, call
from .session import ROOT, USAGE, Opts, ToolError, operator_session, resolve, topic_of
from .show import Row, decoded, hz_line, live_rate, raw_line, topics_table
from .watch import Tap, period_stats

log = logging.getLogger(__name__)

app = typer.Typer(help="Live inspection of the bus: every key, type, publisher and rate from the topic registry "
                       "(services/interfaces/topics.py). Exit codes: 0 ok; 1 failed or refused; 2 usage; "
                       "3 no stack answers.",
                  no_args_is_help=True, add_completion=False, context_settings={"help_option_names": ["-h", "--help"]})

Prefix = Annotated[str, typer.Option("--prefix", help="the robot's key-expression prefix")]
Connect = Annotated[list[str] | None, typer.Option("--connect", metavar="ENDPOINT",
                                                   help="router endpoint (repeatable; default the zenoh config's)")]
Config = Annotated[Path, typer.Option("--config", metavar="DIR", help="configuration set holding zenoh/client.json5")]
Pki = Annotated[Path, typer.Option("--pki", metavar="DIR", help="the deployment's certificates (role `operator`)")]
Insecure = Annotated[bool, typer.Option("--insecure", help="plain TCP, no authentication (development only)")]
Window = Annotated[float, typer.Option("--window", metavar="S", min=0.05, max=3600.0,
                                       help="measurement window in seconds")]
JsonOut = Annotated[bool, typer.Option("--json", help="machine-readable output (one JSON document or line)")]


def _opts(prefix: str, connect: list[str] | None, config: Path, pki: Path, insecure: bool) -> Opts:
    return Opts(prefix=prefix, connect=list(connect or []), configs=config, pki=pki, insecure=insecure)


def _out() -> Console:
    # Not a terminal (a pipe, a log, a test): wide enough that no key or type is wrapped.
    return Console(highlight=False) if sys.stdout.isatty() else Console(width=200, highlight=False, soft_wrap=True)


@contextmanager
def _one_line(cmd: str) -> Iterator[None]:
    """Every error ends the command with one line on stderr and its exit code; Ctrl-C ends it quietly."""
    try:
        yield
    except ToolError as exc:
        sys.stderr.write(f"swab {cmd}: {exc}\n")
        raise typer.Exit(exc.code) from None
    except KeyboardInterrupt:
        raise typer.Exit(0) from None


def _wait(seconds: float) -> None:
    """The measurement window (not a synchronisation: the samples are what is measured)."""
    threading.Event().wait(seconds)


@app.command("topics")
def topics_cmd(window: Window = 1.0, json_out: JsonOut = False, prefix: Prefix = "swab", connect: Connect = None,
               config: Config = ROOT / "configs", pki: Pki = ROOT / ".swab/pki", insecure: Insecure = False) -> None:
    """Every key of the registry: kind, type (-> reply), publisher, consumers, nominal and live rate; the
    liveliness tokens; the router's sessions (from its admin space, when the operator may read it)."""
    with _one_line("topics"):
        o = _opts(prefix, connect, config, pki, insecure)
        keys = o.keys()
        with operator_session(o) as s:
            # Started first, answered during the window: the router's sessions and its queryables.
            router = admin.ask(s, admin.ROUTER, window)
            queryables = admin.ask(s, admin.queryables_key(prefix), window)
            holders = admin.ask(s, admin.tokens_key(prefix), window)
            samples = [t.key(prefix) for t in topics.TOPICS if t.kind is Kind.SAMPLE]
            with Tap(s, samples, payloads=False) as tap:
                _wait(window)
                got = tap.drain()
            alive = sorted({str(r.ok.key_expr) for r in s.liveliness().get(keys.alive_all, timeout=min(window, 2.0))
                            if r.ok is not None})
            sessions = admin.sessions(router)
            serving = admin.served(queryables)
            names = admin.token_names(holders)
            names[str(s.info.zid())] = "this console"
        for se in sessions or []:
            se["name"] = names.get(se["zid"], "")
        arrivals: dict[str, list[int]] = {}
        for r in got:
            arrivals.setdefault(r.key, []).append(r.rx_ns)
        rows = []
        for t in topics.TOPICS:
            k = t.key(prefix)
            if t.kind is Kind.SAMPLE:
                live = live_rate(period_stats(arrivals.get(k, [])), len(arrivals.get(k, [])))
            elif t.kind is Kind.QUERY:
                live = "serving" if k in serving else ("" if sessions is not None else "?")
            else:
                live = f"{len(alive)} alive" if alive else ""
            rows.append(Row(t, k, live))
        if json_out:
            doc = {"window_s": window, "topics": [r.as_dict() for r in rows], "alive": alive, "sessions": sessions}
            sys.stdout.write(json.dumps(doc) + "\n")
            return
        out = _out()
        out.print(topics_table(rows, window))
        out.print(Text("alive: ", style="bold") + Text(", ".join(a.rsplit("/", 1)[-1] for a in alive) or "none"))
        if sessions is None:
            out.print(Text("sessions: the router's admin space did not answer (adminspace off in its config, or "
                           "not the operator's to read)", style="dim"))
        else:
            who = [f"{se['name'] or se['zid'][:8]} ({se['whatami']}, {', '.join(se['links'])})" for se in sessions]
            out.print(Text(f"sessions ({len(sessions)}): ", style="bold") + Text("; ".join(who) or "none"))


Key = Annotated[str, typer.Argument(help="a registry key, relative to the prefix (motors/state) or absolute; "
                                         "echo and hz also take wildcards (motors/*)")]


@app.command("echo")
def echo_cmd(key: Key,
             raw: Annotated[bool, typer.Option("--raw", help="the payload as received, one per line")] = False,
             count: Annotated[int, typer.Option("--count", "-n", min=0, help="stop after N samples (0: never)")] = 0,
             timeout: Annotated[float | None, typer.Option("--timeout", metavar="S", min=0.0,
                                                           help="fail when no sample arrives within S s")] = None,
             prefix: Prefix = "swab", connect: Connect = None, config: Config = ROOT / "configs",
             pki: Pki = ROOT / ".swab/pki", insecure: Insecure = False) -> None:
    """Print the samples of KEY, decoded with the registry's type and pretty-printed (camera frames: the
    header from the attachment and the payload's size)."""
    with _one_line("echo"):
        o = _opts(prefix, connect, config, pki, insecure)
        t = resolve(key, prefix)
        _refuse_query(t.topic, t.suffix, "echo")
        tokens = t.topic is not None and t.topic.kind is Kind.TOKEN
        out = _out()
        with operator_session(o) as s, Tap(s, [t.key], liveliness=tokens) as tap:
            n = 0
            deadline = None if timeout is None else time.monotonic() + timeout
            while count == 0 or n < count:
                left = 0.5 if deadline is None else deadline - time.monotonic()
                r = tap.get(max(0.0, min(left, 0.5)))
                if r is None:
                    if deadline is not None and time.monotonic() >= deadline:
                        raise ToolError(f"no sample on {t.key} within {timeout:g} s (`swab topics` shows what is live)")
                    continue
                n += 1
                topic = topic_of(r.key, prefix)
                if raw:
                    sys.stdout.write(raw_line(r, topic) + "\n")
                    sys.stdout.flush()
                    continue
                body, note = decoded(r, topic)
                if not tokens:
                    out.print(Text(f"── {r.key}  {r.encoding}", style="dim"))
                if note:
                    out.print(Text(f"! {note}", style="yellow"))
                out.print(body)


def _refuse_query(topic: topics.Topic | None, suffix: str, cmd: str) -> None:
    if topic is not None and topic.kind is Kind.QUERY:
        raise ToolError(f"{suffix} is a queryable, not a stream — `swab call {suffix} JSON`", USAGE)
    if cmd == "hz" and topic is not None and topic.kind is Kind.TOKEN:
        raise ToolError(f"{suffix} is a liveliness token, not a stream — `swab echo {suffix}`", USAGE)


@app.command("hz")
def hz_cmd(key: Key, window: Window = 1.0, json_out: JsonOut = False,
           count: Annotated[int, typer.Option("--count", "-n", min=0, help="stop after N reports (0: never)")] = 0,
           prefix: Prefix = "swab", connect: Connect = None, config: Config = ROOT / "configs",
           pki: Pki = ROOT / ".swab/pki", insecure: Insecure = False) -> None:
    """Measure KEY's rate every window: mean rate, min/max/std of the period (as `ros2 topic hz`), arrival times."""
    with _one_line("hz"):
        o = _opts(prefix, connect, config, pki, insecure)
        t = resolve(key, prefix)
        _refuse_query(t.topic, t.suffix, "hz")
        with operator_session(o) as s, Tap(s, [t.key], payloads=False) as tap:
            last: dict[str, int] = {}  # each stream's last arrival: the first period of a window spans its start
            reports = 0
            while count == 0 or reports < count:
                end = time.monotonic() + window
                got: dict[str, list[int]] = {}
                while (left := end - time.monotonic()) > 0:
                    r = tap.get(left)
                    if r is not None:
                        got.setdefault(r.key, [last[r.key]] if r.key in last else []).append(r.rx_ns)
                for k in sorted(got.keys() | ({t.key} if not t.wildcard else set())):
                    _report(k, got.get(k, []), prefix, window, json_out)
                    if got.get(k):
                        last[k] = got[k][-1]
                reports += 1


def _report(key: str, arrivals: list[int], prefix: str, window: float, json_out: bool) -> None:
    topic = topic_of(key, prefix)
    nominal = topic.rate_hz if topic is not None else None
    stats = period_stats(arrivals)
    if json_out:
        doc: dict[str, Any] = {"key": key, "nominal_hz": nominal, "window_s": window}
        doc.update(stats.as_dict() if stats is not None else {"n": len(arrivals), "rate_hz": None})
        sys.stdout.write(json.dumps(doc) + "\n")
    else:
        sys.stdout.write(hz_line(key, stats, nominal, window) + "\n")
    sys.stdout.flush()


@app.command("call")
def call_cmd(key: Annotated[str, typer.Argument(help="a queryable's key (task/cmd, kinematics/fk, ...)")],
             request: Annotated[str | None, typer.Argument(
                 help="the request as JSON; id, stamp_ns and seq are filled in when absent")] = None,
             params: Annotated[str, typer.Option(
                 "--params", metavar="K=V;..", help="selector parameters (record/status: received=N;timeout=S)")] = "",
             timeout: Annotated[float, typer.Option("--timeout", metavar="S", min=0.1, max=600.0,
                                                    help="how long to wait for replies")] = 5.0,
             raw: Annotated[bool, typer.Option("--raw", help="replies as received, one per line")] = False,
             prefix: Prefix = "swab", connect: Connect = None, config: Config = ROOT / "configs",
             pki: Pki = ROOT / ".swab/pki", insecure: Insecure = False) -> None:
    """Query KEY with a request built from the registry's type, validated before it is sent; print every reply
    (decoded) or error reply. Exit 1 on an error reply or no reply."""
    with _one_line("call"):
        o = _opts(prefix, connect, config, pki, insecure)
        t = resolve(key, prefix)
        if t.topic is None:
            raise ToolError("swab call needs one exact key: no service answers a wildcard query", USAGE)
        if t.topic.kind is not Kind.QUERY:
            raise ToolError(f"{t.suffix} is a {t.topic.kind.value} stream, not a queryable — `swab echo {t.suffix}`",
                            USAGE)
        payload = build_request(t.topic, request)  # a bad request fails here, before any session
        with operator_session(o) as s:
            answers = call(s, t.key, prefix, t.topic, payload, params, timeout)
        if not answers:
            if o.secure:
                raise ToolError(f"no reply: {t.key} is not the operator's to query (docs/security.md) or its service "
                                "is down")
            raise ToolError(f"no reply from {t.key} within {timeout:g} s — is its service running? "
                            "(`swab topics` shows what serves)")
        out = _out()
        failed = False
        for a in answers:
            if raw:
                sys.stdout.write(("" if a.ok else "error\t") + a.text + "\n")
            elif a.ok:
                out.print(Text(f"── reply from {a.replier}", style="dim"))
                if a.note:
                    out.print(Text(f"! {a.note}", style="yellow"))
                _print_json(out, a.text)
            else:
                sys.stderr.write(f"swab call: {t.suffix}: error reply from {a.replier}: {a.code}: {a.message}\n")
            failed = failed or not a.ok
        if failed:
            raise typer.Exit(1)


def _print_json(out: Console, text: str) -> None:
    from rich.json import JSON

    try:
        out.print(JSON(text))
    except ValueError:
        out.print(text)


def main(argv: list[str] | None = None) -> int:
    """Run the app as `swab <command>` (the route until the typer CLI mounts `app`); returns the exit code."""
    try:
        app(args=argv, prog_name="swab", standalone_mode=True)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    return 0
