"""Zenoh's own log on a router: access-control denials and refused TLS handshakes, counted and logged by name.

A denied put or query is dropped silently: the sender is not told (by design), so the router must say it.
Zenoh writes its decisions only as trace lines of its Rust logger to standard output (file descriptor 1),
with no Python hook. `RouterAudit.start()` therefore points fd 1 at a pipe read by one thread: it keeps the
ACL's denial lines (and the identity behind each session id), drops the ACL's "authorized" chatter, logs
every refused TLS handshake, and passes every other line on to the real stdout unchanged. Python's own
`sys.stdout` is moved to the real stdout first, so only Zenoh writes into the pipe.
"""

from __future__ import annotations

import contextlib
import fcntl
import io
import logging
import os
import re
import sys
import threading
import time
from collections import Counter
from typing import IO

log = logging.getLogger("swab.router.audit")

FD = 1  # tracing-subscriber's default writer
F_SETPIPE_SZ = 1031  # fcntl.F_SETPIPE_SZ (Linux), named in the fcntl module only from Python 3.10 on some builds
PIPE_BYTES = 1 << 20
BATCH_BYTES = 16384
BATCH_PAUSE_S = 0.005
ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
# The broker logs "Unknown interest" at ERROR each time a client that declared interests disconnects (every
# shutdown of the stack, zenoh 1.10): noise that would read as a fault on the operator's console.
# Query timeouts are warnings of the dispatcher; the querier handles its own timeout and says so.
RUST_LOG = (f"warn,{ACL_TARGET}=trace,zenoh::net::routing::hat::broker::interests=off,"
            "zenoh::net::routing::dispatcher::queries=error")
_ANSI = re.compile(rb"\x1b\[[0-9;]*m")
_WHO = re.compile(rb"([0-9a-f]{16,32}) on [^ ]*CertCommonName\(([^)]*)\)")
# A decision: a message on a declared key expression logs the cached verdict of its action ("Using cached
# result: ..."); one on a plain key (a session.put or get without a declaration: what a forger sends) is
# decided there and then ("<zid> on <subject> is unauthorized to ..."). Both are attempts. But declaring a
# key first computes its cache: one such line for every action, in _CACHE_ORDER, on the declaring thread,
# after a "caching permissions" line: those are not attempts.
_DENIED = re.compile(rb"(?:Using cached result: |ThreadId\(\d+\) \S+: )([0-9a-f]{16,32})(?: on \S+)? is unauthorized "
                     rb"to (.+?) \((ingress|egress)\) on (\S+)")
_DECISION = re.compile(rb"ThreadId\((\d+)\) \S+: [0-9a-f]{16,32} on \S+ is (?:un)?authorized to (.+?) "
                       rb"\((?:ingress|egress)\) on (\S+)")
_CACHING = re.compile(rb"ThreadId\((\d+)\) \S+: ACL \((?:ingress|egress)\): caching permissions for `([^`]*)`")
_CACHE_ORDER = (b"Query", b"Reply", b"Put", b"Delete", b"Declare/Undeclare Subscriber", b"Declare/Undeclare Queryable",
                b"Declare/Undeclare Liveliness Token", b"Liveliness Query", b"Declare Liveliness Subscriber")
_NO_SUBJECT = re.compile(rb"([0-9a-f]{16,32}) did not match any configured ACL subject")
_TLS = re.compile(rb"zenoh_link_tls\S*: (.*?)(?: Hint:.*)?$")


class RouterAudit:
    """Counts of denied actions per (identity, action, flow, key) and refused handshakes; see the module doc."""

    def __init__(self, summary_every_s: float = 10.0) -> None:
        self.denied: Counter[tuple[str, str, str, str]] = Counter()
        self.refused: Counter[str] = Counter()
        self.unknown_subjects = 0
        self.summary_every_s = summary_every_s
        self._who: dict[bytes, str] = {}
        self._caching: dict[bytes, tuple[bytes, int]] = {}  # thread -> (key, next action) of a cache computation
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._out: IO[bytes] | None = None
        self._saved_fd: int | None = None
        self._read_fd: int | None = None
        self._text: IO[str] | None = None
        self._old_stdout: IO[str] | None = None

    def start(self) -> RouterAudit:
        """Before the router's session opens (Zenoh's logger is initialised here, once per process)."""
        import zenoh

        os.environ["RUST_LOG"] = RUST_LOG
        sys.stdout.flush()
        self._saved_fd = os.dup(FD)
        self._out = os.fdopen(os.dup(self._saved_fd), "wb", buffering=0)
        # Python's prints and log handlers keep the real stdout: only Zenoh's Rust logger writes into the pipe.
        self._text = io.TextIOWrapper(os.fdopen(os.dup(self._saved_fd), "wb"), line_buffering=True)
        for h in logging.getLogger().handlers:
            if isinstance(h, logging.StreamHandler) and h.stream in (sys.stdout, sys.__stdout__):
                h.setStream(self._text)
        self._old_stdout = sys.stdout
        sys.stdout = self._text
        r, w = os.pipe()
        with contextlib.suppress(OSError):
            # Zenoh's routing threads write these lines synchronously: a full pipe would stall the bus (the
            # e-stop included) while this thread is descheduled. 1 MiB holds ~2 s of the stack's traffic.
            fcntl.fcntl(w, F_SETPIPE_SZ, PIPE_BYTES)
        os.dup2(w, FD)
        os.close(w)
        self._read_fd = r
        self._thread = threading.Thread(target=self._run, name="router-audit", daemon=True)
        self._thread.start()
        zenoh.try_init_log_from_env()
        return self

    def stop(self) -> None:
        """Give fd 1 back (the reader sees EOF once no one else holds the pipe) and log the totals."""
        if self._saved_fd is None:
            return
        sys.stdout.flush()
        os.dup2(self._saved_fd, FD)
        os.close(self._saved_fd)
        self._saved_fd = None
        if self._thread is not None:
            self._thread.join(2.0)
        self.log_summary(final=True)

    def total_denied(self) -> int:
        with self._lock:
            return sum(self.denied.values())

    def log_summary(self, final: bool = False) -> None:
        with self._lock:
            if not self.denied and not self.refused and not final:
                return
            n, m = sum(self.denied.values()), sum(self.refused.values())
            top = ", ".join(f"{who} {act} ({flow}) on {key} x{c}" for (who, act, flow, key), c
                            in self.denied.most_common(5))
        log.warning("access control: %d denied%s; %d TLS handshakes refused%s", n, f" ({top})" if top else "",
                    m, " (totals at exit)" if final else "")

    # --- the reader thread ------------------------------------------------------------------------------
    def _run(self) -> None:
        assert self._read_fd is not None
        buf = b""
        last = time.monotonic()
        with os.fdopen(self._read_fd, "rb", buffering=0) as pipe:
            while True:
                chunk = pipe.read(PIPE_BYTES)
                if not chunk:
                    break
                if len(chunk) < BATCH_BYTES:
                    # A line per routed message: let a few ms of them gather rather than wake per line (the
                    # pipe holds seconds; denials are logged a few ms later, nothing waits on them).
                    time.sleep(BATCH_PAUSE_S)
                buf += chunk
                *lines, buf = buf.split(b"\n")
                for line in lines:
                    self._line(line)
                if time.monotonic() - last > self.summary_every_s:
                    last = time.monotonic()
                    self.log_summary()
        if buf:
            self._line(buf)

    def _line(self, raw: bytes) -> None:
        if b"is authorized to" in raw and b"Using cached result" in raw:
            return  # the common case: one allowed message
        if ACL_TARGET.encode() not in raw:
            tls = _TLS.search(_ANSI.sub(b"", raw))
            if tls:
                why = tls.group(1).decode(errors="replace")
                with self._lock:
                    self.refused[why] += 1
                log.warning("TLS handshake refused: %s", why)
                return
            self._forward(raw + b"\n")
            return
        line = _ANSI.sub(b"", raw)
        who = _WHO.search(line)
        if who:
            self._who[who.group(1)] = who.group(2).decode(errors="replace")
        if self._cache_line(line):
            return
        d = _DENIED.search(line)
        if d:
            zid, action, flow, key = (g.decode(errors="replace") for g in d.groups())
            name = self._who.get(d.group(1), f"session {zid[:8]}")
            k = (name, action.lower(), flow, key)
            with self._lock:
                self.denied[k] += 1
                first = self.denied[k] == 1
            if first:
                log.warning("access denied: %s may not %s (%s) on %s", name, action.lower(), flow, key)
            return
        ns = _NO_SUBJECT.search(line)
        if ns:
            self.unknown_subjects += 1
            log.warning("access control: session %s has no role (its certificate's name is not a role): "
                        "everything it sends is dropped", ns.group(1).decode()[:8])

    def _cache_line(self, line: bytes) -> bool:
        """Whether `line` is part of a key's cache computation (every action's verdict, not an attempt)."""
        c = _CACHING.search(line)
        if c:
            self._caching[c.group(1)] = (c.group(2), 0)
            return True
        d = _DECISION.search(line)
        if d is None:
            return False
        thread, action, key = d.groups()
        key_next = self._caching.pop(thread, None)
        if key_next is None or key_next[0] != key or _CACHE_ORDER[key_next[1]] != action:
            return False  # a decision of its own: an attempt
        if key_next[1] + 1 < len(_CACHE_ORDER):
            self._caching[thread] = (key, key_next[1] + 1)
        return True

    def _forward(self, data: bytes) -> None:
        if self._out is not None:
            with contextlib.suppress(OSError):
                self._out.write(data)
