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


def router_config(compose: dict) -> tuple[Path, str]:
    """(host path, container path) of the router config mounted into the zenoh service."""
    svc = compose["services"][ROUTER_SERVICE]
    cmd = svc["command"]
    in_container = arg(cmd, "-c") or arg(cmd, "--config")
    assert in_container, f"the router must be started with its config: {cmd}"
    for vol in svc["volumes"]:
        host, target, *mode = vol.split(":")
        if target == in_container:
            assert mode == ["ro"], f"router config must be mounted read-only: {vol}"
            return ROOT / host, target
    raise AssertionError(f"{in_container} is not mounted into the router: {svc['volumes']}")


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


def test_services_connect_to_the_compose_router(compose):
    host_path, _ = router_config(compose)
    cfg = zenoh_config(host_path)  # the project's own checks: lease <= 1000 ms, no multicast scouting
    assert json.loads(cfg.get_json("mode")) == "router"
    listen = json.loads(cfg.get_json("listen/endpoints"))
    ports = {int(re.fullmatch(r"tcp/[^:]+:(\d+)", ep).group(1)) for ep in listen}  # type: ignore[union-attr]
    assert all(ep.startswith("tcp/0.0.0.0:") for ep in listen), f"the router must listen on all interfaces: {listen}"
    published = {int(p.split(":")[-1]) for p in compose["services"][ROUTER_SERVICE].get("ports", [])}
    assert ports <= published, f"router ports {ports} not published ({published})"
    for name, svc in app_services(compose).items():
        ep = arg(svc["command"], "--connect")
        m = re.fullmatch(r"tcp/([^:]+):(\d+)", ep or "")
        assert m, f"{name}: --connect {ep}"
        assert m.group(1) == ROUTER_SERVICE, f"{name} connects to {m.group(1)}, not the router service"
        assert int(m.group(2)) in ports, f"{name} connects to port {m.group(2)}, the router listens on {ports}"


def test_router_is_the_official_image_with_safe_settings(compose):
    image = compose["services"][ROUTER_SERVICE]["image"]
    assert image.split(":")[0] == "eclipse/zenoh", image
    host_path, _ = router_config(compose)
    cfg = zenoh_config(host_path)
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("transport/link/tx/lease")) <= 1000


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
