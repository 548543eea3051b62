"""The operator's console under mutual TLS and the generated access control (as production runs): `swab status`
sees every service, `swab run` starts and follows a run, `swab abort` ends it, as the `operator` identity."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator

import pytest

from .secure_util import SecureStack
from .test_cli_errors import SWAB, swab
from .test_cli_run import Lines

pytestmark = pytest.mark.integration
SERVICES = ["sim", "platform", "kinematics", "motors", "vision", "task"]


@pytest.fixture(scope="module")
def secure(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SecureStack]:
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv("SWAB_INSECURE", raising=False)
        st = SecureStack(tmp_path_factory.mktemp("cli-secure"), services=SERVICES)
        try:
            yield st
        finally:
            st.stop()


def test_status_run_and_abort_as_the_operator_over_mutual_tls(secure: SecureStack):
    env = {k: v for k, v in os.environ.items() if k != "SWAB_INSECURE"}
    bus = ["--connect", secure.endpoint, "--pki", str(secure.pki)]
    st = swab("status", *bus, env=env)
    assert st.returncode == 0, st.stderr
    assert "INSECURE" not in st.stderr and "state       idle" in st.stdout, st.stdout + st.stderr
    assert all(f"{s} up" in st.stdout for s in SERVICES), st.stdout
    run = subprocess.Popen([SWAB, "run", "nucleic-acid", "--sample", "SEC-1", "--patient", "P1", *bus], cwd="/tmp",
                           env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out = Lines(run)
        run_id = out.until("run ", 60.0).split()[1].rstrip(":")
        ab = swab("abort", *bus, env=env)
        assert ab.returncode == 0, ab.stderr
        out.until(f"run {run_id}: aborted in ", 180.0)
        assert run.wait(30.0) == 1
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    led = swab("ledger", "--config", str(secure.cfg), env=env)
    assert led.returncode == 0 and run_id in led.stdout and "aborted" in led.stdout, led.stdout + led.stderr
