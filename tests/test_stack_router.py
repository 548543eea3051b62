"""The router as its own process, and a stack that joins it instead of embedding one (and outlives its death)."""

from __future__ import annotations

import contextlib
import threading
import time
from pathlib import Path

import pytest
import zenoh

from services.common.bus import wait_alive, zenoh_config
from services.common.launch import RouterProcess
from services.common.messages import encode
from services.interfaces.task import TaskState, TaskStateName
from services.stack.config import load_stack
from services.stack.launcher import Stack, StackError

from .conftest import ROOT, free_port
from .stack_util import config_dir

pytestmark = pytest.mark.integration


def _client(ep: str) -> zenoh.Session:
    return zenoh.open(zenoh_config(ROOT / "configs/zenoh/client.json5", connect=[ep]))


def test_router_process_serves_until_sigterm(tmp_path: Path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = RouterProcess(ep, tmp_path)
    try:
        router.wait_ready()
        # Two clients meet through it: a token declared by one is seen by the other.
        a, b = _client(ep), _client(ep)
        try:
            tok = a.liveliness().declare_token("swab/alive/probe")
            assert wait_alive(b, ["swab/alive/probe"], 10.0) == []
            tok.undeclare()
        finally:
            a.close()
            b.close()
    finally:
        rc = router.stop()
    assert rc == 0, router.output()
    assert "router stopped" in router.output()


def _thread_names(pid: int) -> set[str]:
    names = set()
    for t in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):  # a thread that just ended
            names.add((t / "comm").read_text().strip())
    return names


def test_router_process_runs_two_zenoh_runtimes_and_no_shared_memory(tmp_path: Path):
    """Zenoh's threads are the receive and transmit runtimes only (services/common/session.RUNTIME: no acc,
    net or app threads), and a sample above zenoh's 3 kB shared-memory threshold crosses the router without
    any shared-memory segment mapped (configs/zenoh: shared_memory off)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = RouterProcess(ep, tmp_path)
    try:
        router.wait_ready()
        a, b = _client(ep), _client(ep)
        got = threading.Event()
        sub = b.declare_subscriber("swab/probe/big", lambda _s: got.set())
        try:
            pub = a.declare_publisher("swab/probe/big")
            deadline = time.monotonic() + 10.0
            while not got.is_set() and time.monotonic() < deadline:
                pub.put(b"x" * 20_000)  # until the subscription has reached the router
                got.wait(0.05)
            assert got.is_set(), "the sample never crossed the router"
            pid = router.proc.pid
            names = _thread_names(pid)
            assert any(n.startswith("rx-") for n in names) and any(n.startswith("tx-") for n in names), names
            assert not any(n.startswith(("acc-", "net-", "app-")) for n in names), names
            maps = Path(f"/proc/{pid}/maps").read_text()
            assert ".zenoh" not in maps, [ln for ln in maps.splitlines() if ".zenoh" in ln]
            pub.undeclare()
        finally:
            sub.undeclare()
            a.close()
            b.close()
    finally:
        rc = router.stop()
    assert rc == 0, router.output()


def test_router_process_that_cannot_listen_says_why(tmp_path: Path):
    router = RouterProcess("tcp/10.255.255.1:7447", tmp_path)  # an address this host does not have
    with pytest.raises(RuntimeError, match="exited with code 1"):
        router.wait_ready()
    assert "cannot start the router on tcp/10.255.255.1:7447" in router.output()
    assert router.stop() == 1


def test_stack_on_an_external_router_survives_its_restart(tmp_path: Path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    d = config_dir(tmp_path, services=["kinematics"])
    router = RouterProcess(ep, tmp_path / "r1")
    router.wait_ready()
    st = Stack(load_stack(d), d, "sim", tmp_path / "logs", ep, router="external")
    failed: list[str] = []
    try:
        st.start()
        st.supervise(failed.append)
        assert st.router is None  # not ours
        router.kill()  # what a benchmark does: the stack's services lose their router
        with st.cv:
            assert st.cv.wait_for(lambda: "kinematics" not in st.alive, 10), "the token outlived the router"
        router = RouterProcess(ep, tmp_path / "r2")
        router.wait_ready()
        # The clients reconnect on their own; nothing was restarted (the process never died).
        with st.cv:
            assert st.cv.wait_for(lambda: "kinematics" in st.alive, 30), "no reconnection to the new router"
        assert st.status("kinematics") == "up" and not failed
    finally:
        codes = st.stop()
        assert router.stop() == 0, router.output()
    assert codes == {"kinematics": 0}, {n: p.output()[-2000:] for n, p in st.procs.items()}


def test_external_router_missing_is_a_clear_error(tmp_path: Path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    d = config_dir(tmp_path, services=["kinematics"])
    st = Stack(load_stack(d), d, "sim", tmp_path / "logs", ep, router="external")
    try:
        with pytest.raises(StackError, match=f"cannot reach the external router at {ep}"):
            st.start()
        assert st.procs == {}  # no service started without a router
    finally:
        st.stop()



def test_stack_takes_tokens_and_the_runner_state_from_channels(tmp_path: Path):
    """The operator session hands tokens and task states to channels, never to Python on Zenoh's threads: a
    service's token comes and goes in `alive` (waking the condition), `task_state` is the latest published."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    d = config_dir(tmp_path, services=["kinematics"])
    st = Stack(load_stack(d), d, "sim", tmp_path / "logs", ep)
    try:
        st.start()  # returns once the token reader has seen kinematics' token
        assert "kinematics" in st.alive
        assert st.task_state is None
        client = _client(ep)
        try:
            for step in (2, 3):
                client.put(st.keys.task_state, encode(TaskState(
                    stamp_ns=1, seq=step, state=TaskStateName.SAMPLE, step=step, n_steps=8, progress=0.4)))
            deadline = time.monotonic() + 10.0
            tick = threading.Event()
            while (ts := st.task_state) is None or ts.step != 3:
                assert time.monotonic() < deadline, ts
                tick.wait(0.02)
            assert ts.state is TaskStateName.SAMPLE and st.task_state == ts  # read again: the same, kept
        finally:
            client.close()
        st.procs["kinematics"].proc.kill()
        with st.cv:
            assert st.cv.wait_for(lambda: "kinematics" not in st.alive, 10.0), st.alive
    finally:
        st.stop()
