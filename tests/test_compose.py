"""docker-compose.yml and the Dockerfile, validated without Docker (it does not run on the CI machines)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import yaml

from services.common.bus import zenoh_config
from services.common.keys import SERVICES

from .conftest import ROOT

COMPOSE = ROOT / "docker-compose.yml"
ROUTER_SERVICE = "zenoh"
# Packages under services/ that are not stack services: shared code, `swab up`, CLI helpers.
NOT_SERVICES = {"common", "stack", "cli"}
SIM_ONLY = {"sim"}


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def stack_services() -> set[str]:
    """Every package in services/ with a __main__.py, i.e. everything `python -m services.<name>` runs."""
    return {
        p.parent.name for p in (ROOT / "services").glob("*/__main__.py") if p.parent.name not in NOT_SERVICES
    }


def app_services(compose: dict) -> dict[str, dict]:
    return {n: s for n, s in compose["services"].items() if n != ROUTER_SERVICE}


def arg(command: list[str], flag: str) -> str | None:
    return command[command.index(flag) + 1] if flag in command else None


def router_config(compose: dict) -> Path:
    """The router session config the zenoh service starts with (under the read-only ./configs mount)."""
    svc = compose["services"][ROUTER_SERVICE]
    cmd = svc["command"]
    in_container = arg(cmd, "--config")
    assert in_container and in_container.startswith("configs/"), f"the router must be started with its config: {cmd}"
    assert "./configs:/app/configs:ro" in svc["volumes"]
    return ROOT / in_container


def pki_mounts(svc: dict) -> dict[str, str]:
    """Container path -> host path of the certificate files mounted into a service."""
    out = {}
    for vol in svc.get("volumes", []):
        host, target, *mode = vol.split(":")
        if target.startswith("/app/pki/"):
            assert mode == ["ro"], f"certificates must be mounted read-only: {vol}"
            out[target] = host
    return out


def test_every_stack_service_has_a_container(compose):
    containers = set(app_services(compose))
    missing = (stack_services() | set(SERVICES)) - containers
    assert not missing, f"services without a container in docker-compose.yml: {sorted(missing)}"
    # Every container runs a service package (or one the stack expects from services/common/keys.py).
    unknown = containers - stack_services() - set(SERVICES) - {"monitor"}
    assert not unknown, f"containers for no service: {sorted(unknown)}"


def test_containers_build_from_the_dockerfile_and_run_their_service(compose):
    for name, svc in app_services(compose).items():
        assert svc["build"]["context"] == "." and (ROOT / svc["build"]["dockerfile"]).is_file(), name
        cmd = svc["command"]
        assert cmd[:3] == ["python", "-m", f"services.{name}"], f"{name}: {cmd}"
        assert svc["environment"]["SERVICE"] == name
        assert svc.get("init") is True, f"{name}: init reaps children and forwards SIGTERM"
        assert ROUTER_SERVICE in svc["depends_on"], name


def test_sim_only_in_the_sim_profile(compose):
    for name, svc in app_services(compose).items():
        if name in SIM_ONLY:
            assert svc.get("profiles") == ["sim"], f"{name} must run only with --profile sim"
        else:
            assert "profiles" not in svc, f"{name} must run without a profile"


def test_configs_are_mounted_read_only_and_exist(compose):
    for name, svc in compose["services"].items():
        for vol in svc.get("volumes", []):
            host, _, *mode = vol.split(":")
            if host.startswith("./configs"):
                assert (ROOT / host).exists(), f"{name}: mounted {host} does not exist"
                assert mode == ["ro"], f"{name}: configs must be mounted read-only: {vol}"
        if name == ROUTER_SERVICE:
            continue
        assert "./configs:/app/configs:ro" in svc["volumes"], name
        config = arg(svc["command"], "--config")
        assert config and config.startswith("configs/"), f"{name}: --config {config}"
        # A service that exists must find its config; one still to be written gets checked when it lands.
        if name in stack_services():
            assert (ROOT / config).is_file(), f"{name}: {config} does not exist"


def test_services_connect_to_the_compose_router_over_mutual_tls(compose):
    cfg = zenoh_config(router_config(compose), role="router", insecure=True)  # lease, scouting checks only
    assert json.loads(cfg.get_json("mode")) == "router"
    cmd = compose["services"][ROUTER_SERVICE]["command"]
    listen = arg(cmd, "--listen")
    m = re.fullmatch(r"tls/0\.0\.0\.0:(\d+)", listen or "")
    assert m, f"the router listens on TLS only, on every interface of its container: {listen}"
    port = int(m.group(1))
    published = compose["services"][ROUTER_SERVICE].get("ports", [])
    assert published == [f"${{SWAB_ROUTER_BIND:-127.0.0.1}}:{port}:{port}"], (
        f"only the TLS port, on the host's loopback unless SWAB_ROUTER_BIND says otherwise: {published}")
    for name, svc in app_services(compose).items():
        ep = arg(svc["command"], "--connect")
        m2 = re.fullmatch(r"tls/([^:]+):(\d+)", ep or "")
        assert m2, f"{name}: --connect {ep} must be tls/"
        assert m2.group(1) == ROUTER_SERVICE, f"{name} connects to {m2.group(1)}, not the router service"
        assert int(m2.group(2)) == port, f"{name} connects to port {m2.group(2)}, the router listens on {port}"
        assert "--insecure" not in svc["command"], name


def test_router_is_the_projects_with_the_generated_access_control(compose):
    svc = compose["services"][ROUTER_SERVICE]
    cmd = svc["command"]
    assert cmd[:3] == ["python", "-m", "services.stack.router"], cmd
    assert arg(cmd, "--pki") == "/app/pki" and "--insecure" not in cmd
    assert arg(cmd, "--profile") == "${SWAB_PROFILE:-real}", "the real profile (no sim/**) unless asked"
    assert arg(cmd, "--prefix") == "swab"
    cfg = zenoh_config(router_config(compose), role="router", insecure=True)
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("transport/link/tx/lease")) <= 1000


def test_every_container_holds_only_its_own_key(compose):
    for name, svc in compose["services"].items():
        role = "router" if name == ROUTER_SERVICE else name
        mounts = pki_mounts(svc)
        assert mounts == {
            "/app/pki/ca.pem": "./.swab/pki/ca.pem",
            f"/app/pki/{role}.pem": f"./.swab/pki/{role}.pem",
            f"/app/pki/{role}.key": f"./.swab/pki/{role}.key",
        }, f"{name}: {mounts}"
        if name != ROUTER_SERVICE:
            assert arg(svc["command"], "--pki") == "/app/pki", name
        # The keys are 0600, written by the user who ran `swab certs init`: the container runs as that user.
        assert svc["user"] == "${SWAB_UID:-1000}:${SWAB_GID:-1000}", name


def test_only_the_task_runner_holds_the_ledger_and_the_pseudonym_key(compose):
    for name, svc in compose["services"].items():
        secrets = [v for v in svc.get("volumes", []) if ".swab/secrets" in v]
        assert bool(secrets) == (name == "task"), f"{name}: {secrets}"


def test_monitor_serves_on_host_loopback_only(compose):
    mon = compose["services"]["monitor"]
    assert arg(mon["command"], "--save"), "the compose monitor records to a file"
    for p in mon.get("ports", []):
        assert p.startswith("127.0.0.1:"), f"monitor port {p} must be published on loopback only"


def test_dockerfile():
    text = (ROOT / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim\b", text, re.M)
    assert re.search(r"^RUN pip install \.", text, re.M), "installs the project from pyproject.toml"
    assert "${SERVICE}" in text and re.search(r"^CMD ", text, re.M), "default command picks the service by $SERVICE"
    assert re.search(r"^USER (?!root)", text, re.M), "runs unprivileged"
