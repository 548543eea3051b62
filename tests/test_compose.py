"""docker-compose.yml and the Dockerfile, validated without Docker (it does not run on the CI machines); starting
in any order, with real processes: tests/test_compose_start.py."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import yaml

from services.common import health
from services.common.bus import zenoh_config
from services.common.keys import SERVICES

from .conftest import ROOT

COMPOSE = ROOT / "docker-compose.yml"
ROUTER_SERVICE = "zenoh"
# Packages under services/ that are not stack services: shared code, `swab up`, CLI helpers and the bus tools.
NOT_SERVICES = {"common", "stack", "cli", "console", "bustools"}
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
        assert svc["depends_on"][ROUTER_SERVICE] == {"condition": "service_healthy"}, name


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
    # The gRPC port the README's `rerun rerun+http://127.0.0.1:PORT/proxy` names: the monitor config's, which
    # is not the viewer's own 9876 (a viewer finding 9876 taken hands over its URL and quits).
    port = tomllib.loads((ROOT / "configs/monitor.toml").read_text())["monitor"]["grpc_port"]
    assert port != 9876 and arg(mon["command"], "--grpc-port") == str(port)
    assert f"127.0.0.1:{port}:{port}" in mon["ports"]


def dockerfile_stages() -> dict[str, str]:
    """Stage name -> its instructions (from its FROM line to the next)."""
    text = (ROOT / "Dockerfile").read_text()
    parts = re.split(r"^(?=FROM )", text, flags=re.M)
    out = {}
    for part in parts[1:]:
        m = re.match(r"FROM (\S+) AS (\S+)", part)
        assert m, f"every stage is named: {part.splitlines()[0]}"
        out[m.group(2)] = part
    return out


def test_dockerfile():
    stages = dockerfile_stages()
    assert re.match(r"FROM python:3\.11-slim AS base\b", stages["base"])
    assert {"build", "build-viewer", "runtime", "monitor"} <= set(stages), sorted(stages)
    # The project's dependencies from pyproject.toml, without the test extras; the viewer only in its stage.
    assert re.search(r"^RUN pip install \. ", stages["build"], re.M), "installs the project from pyproject.toml"
    assert re.search(r'^RUN pip install "\.\[viewer\]"', stages["build-viewer"], re.M)
    text = (ROOT / "Dockerfile").read_text()
    assert "[test" not in text and text.count("[viewer]") == 1, "no test extras; the viewer in one stage"
    assert "COPY --from=build /opt/venv /opt/venv" in stages["runtime"]
    assert "COPY --from=build-viewer /opt/venv /opt/venv" in stages["monitor"]
    svc = stages["service"]
    assert "${SERVICE}" in svc and re.search(r"^CMD ", svc, re.M), "default command picks the service by $SERVICE"
    assert re.search(r"^USER (?!root)", svc, re.M), "runs unprivileged"
    # The readiness file the health check reads (services/common/health.py), in a directory any user may write.
    m = re.search(r"SWAB_HEALTH_FILE=(\S+)", svc)
    assert m and m.group(1).startswith("/tmp/"), "SWAB_HEALTH_FILE names the readiness file"
    # The code runs from /app (the project root's paths: configs/, .swab/secrets), not from the venv.
    assert "COPY services ./services" in svc and "pip uninstall --yes cruciswab" in stages["build"]


def test_only_the_monitor_has_the_viewer(compose):
    stages = dockerfile_stages()
    for name, svc in compose["services"].items():
        target = svc["build"]["target"]
        assert target in stages, f"{name}: no stage {target}"
        assert target == ("monitor" if name == "monitor" else "runtime"), f"{name}: target {target}"
        assert svc["image"] == f"cruciswab:{target}", name
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert not [d for d in pyproject["dependencies"] if d.startswith("rerun")], "rerun-sdk is the viewer extra"
    assert [d for d in pyproject["optional-dependencies"]["viewer"] if d.startswith("rerun-sdk")]
    assert "'.[test,viewer]'" in (ROOT / "Makefile").read_text(), "development installs the viewer"


# Only the monitor (and the replay's --to-rerun, imported when used) may import the Rerun SDK.
BLOCK_RERUN = """
import importlib, importlib.abc, sys
class NoRerun(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("rerun", "rerun_bindings", "rerun_cli"):
            raise ImportError(f"{name} is not in the runtime image")
sys.meta_path.insert(0, NoRerun())
for m in sys.argv[1:]:
    importlib.import_module(m)
"""


def test_no_service_but_the_monitor_imports_rerun(compose):
    mods = [f"services.{n}.__main__" for n in app_services(compose) if n != "monitor"]
    mods += ["services.stack.router", "services.common.health", "services.cli"]
    out = subprocess.run([sys.executable, "-c", BLOCK_RERUN, *mods], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]


def test_every_container_has_a_meaningful_healthcheck(compose):
    router_port = arg(compose["services"][ROUTER_SERVICE]["command"], "--listen").rsplit(":", 1)[1]
    for name, svc in compose["services"].items():
        hc = svc.get("healthcheck")
        assert hc and not hc.get("disable"), f"{name}: no health check"
        test = hc["test"]
        assert test[:4] == ["CMD", "python", "-m", "services.common.health"], f"{name}: {test}"
        if name == ROUTER_SERVICE:
            assert test[4:] == ["--listening", router_port], f"the router: its TLS port listens: {test}"
        else:
            assert test[4:] == [], f"{name}: the readiness file its node keeps fresh: {test}"
            assert "SWAB_HEALTH_FILE" not in svc.get("environment", {}), f"{name}: the Dockerfile names it"
        secs = {k: duration_s(hc[k]) for k in ("interval", "timeout", "start_period")}
        assert secs["timeout"] < secs["interval"] and hc["retries"] >= 2, f"{name}: {hc}"
        assert secs["start_period"] >= 30, f"{name}: a slow first start must not count as a failure"
    # A healthy file is one a running service refreshed lately: several refreshes fit in its age bound.
    assert health.MAX_AGE_S >= 2 * health.REFRESH_S


def duration_s(text: str) -> float:
    m = re.fullmatch(r"(\d+(?:\.\d+)?)(ms|s|m)", str(text))
    assert m, f"duration {text!r}"
    return float(m.group(1)) * {"ms": 0.001, "s": 1.0, "m": 60.0}[m.group(2)]


def test_depends_on_healthy_services(compose):
    services = compose["services"]
    for name, svc in services.items():
        for dep, cond in svc.get("depends_on", {}).items():
            assert cond == {"condition": "service_healthy"}, f"{name} -> {dep}: {cond}"
            assert "healthcheck" in services[dep], f"{name} waits for {dep}, which has no health check"
            assert "profiles" not in services[dep] or services[dep]["profiles"] == svc.get("profiles"), (
                f"{name} depends on {dep}, which runs only in a profile")
    # The runner comes up once the devices it drives are ready (and so is `docker compose up --wait`).
    assert set(services["task"]["depends_on"]) == {ROUTER_SERVICE, "kinematics", "motors", "platform", "vision"}
    # No cycle: compose would refuse to start.
    order: list[str] = []

    def visit(n: str, path: tuple[str, ...]) -> None:
        assert n not in path, f"depends_on cycle: {(*path, n)}"
        for d in services[n].get("depends_on", {}):
            visit(d, (*path, n))
        if n not in order:
            order.append(n)

    for n in services:
        visit(n, ())
    assert order[0] == ROUTER_SERVICE


def test_restart_on_failure(compose):
    for name, svc in app_services(compose).items():
        # A crashed service comes back (disabled, docs/safety.md); one stopped on purpose (exit 0) stays down.
        assert svc["restart"] == "on-failure", f"{name}: restart {svc['restart']}"
    assert compose["services"][ROUTER_SERVICE]["restart"] in ("unless-stopped", "on-failure")
    header = COMPOSE.read_text()
    assert "is not restarted" not in header and "restart: on-failure" in header


def test_client_config_retries_a_bounded_time():
    cfg = zenoh_config(ROOT / "configs/zenoh/client.json5", insecure=True)
    timeout_ms = json.loads(cfg.get_json("connect/timeout_ms"))
    # Bounded: a service that cannot reach its router says so in its log and exits, compose starts it again.
    assert 10_000 <= timeout_ms <= 120_000, timeout_ms
    retry = json.loads(cfg.get_json("connect/retry"))
    assert 100 <= retry["period_init_ms"] <= 1000 and retry["period_max_ms"] <= 5000, retry
    assert retry["period_increase_factor"] >= 1
