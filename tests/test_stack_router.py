"""The router as its own process, and a stack that joins it instead of embedding one (and outlives its death)."""

from __future__ import annotations

from pathlib import Path

import pytest
import zenoh

from services.common.bus import wait_alive, zenoh_config
from services.common.launch import RouterProcess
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

