"""`swab topics|echo|hz|call` against real services over Zenoh, the encodings that name every payload's type,
and queryables that ignore wildcard queries."""

from __future__ import annotations

import json
import subprocess
import sys
import threading

import pytest
import zenoh

from services.bustools.session import ToolError, resolve
from services.bustools.watch import period_stats
from services.common import pki
from services.common.bus import publisher_options
from services.common.launch import RouterProcess
from services.common.messages import ErrorReply, decode, encode
from services.interfaces import topics
from services.interfaces.kinematics import FkReply, FkRequest
from services.interfaces.motors import MotorState
from services.interfaces.toolhead import FrameHeader

from .conftest import ROOT, free_port

pytestmark = pytest.mark.integration

NOMINAL_HZ = topics.BY_SUFFIX["motors/state"].rate_hz
assert NOMINAL_HZ is not None


def swab(endpoint: str, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    """One bus tool as the operator runs it (insecure: conftest's SWAB_INSECURE=1), to the end."""
    return subprocess.run([sys.executable, "-m", "services.bustools", *args, "--connect", endpoint], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def errors(p: subprocess.CompletedProcess[str]) -> list[str]:
    """stderr without the insecure-session warning every test session logs."""
    return [ln for ln in p.stderr.splitlines() if ln.strip() and "INSECURE" not in ln]


def first_json(text: str) -> dict:
    return json.loads(text[text.index("{"):])


def test_topics_echo_hz_and_encodings_on_a_running_service(start_service, endpoint, session, keys, tmp_path):
    # At rest the motors publish a 10 Hz keepalive; here every cycle's state, so the rate is the nominal one.
    cfg = tmp_path / "motors.toml"
    text = (ROOT / "configs/motors.toml").read_text().replace("idle_state_hz = 10.0", f"idle_state_hz = {NOMINAL_HZ}")
    cfg.write_text(text.replace('"configs/robot.toml"', f'"{ROOT / "configs/robot.toml"}"'))
    start_service("motors", cfg)

    # Every registry key, its type and publisher; a live rate for the publishing service's stream.
    p = swab(endpoint, "topics", "--json", "--window", "1.5")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    rows = {r["key"]: r for r in doc["topics"]}
    assert list(rows) == [t.key("swab") for t in topics.TOPICS]
    state = rows[keys.motors_state]
    assert state["type"] == "cruciswab.motors.MotorState" and state["publisher"] == "motors"
    assert state["rate_hz"] == NOMINAL_HZ and state["live"].endswith(" Hz")
    assert 0.5 * NOMINAL_HZ <= float(state["live"].split()[0]) <= 2 * NOMINAL_HZ, state
    assert rows[keys.motors_cmd]["live"] == "serving" and rows[keys.task_cmd]["live"] == ""
    assert rows[keys.task_state]["live"] == ""  # nothing publishes it here
    assert keys.alive("motors") in doc["alive"]
    # The router's admin space names the sessions: the service's by its token, the tool's own.
    names = {s["name"] for s in doc["sessions"]}
    assert {"motors", "this console"} <= names, doc["sessions"]

    p = swab(endpoint, "topics", "--window", "0.5")
    assert p.returncode == 0, p.stderr
    for t in topics.TOPICS:
        assert t.key("swab") in p.stdout, t.suffix
    assert "motors.MotorState" in p.stdout and "alive: motors" in p.stdout

    # echo: one sample decoded with the registry's type, its encoding naming that type; --raw as received.
    p = swab(endpoint, "echo", "motors/state", "-n", "1", "--timeout", "20")
    assert p.returncode == 0, p.stderr
    head, _, body = p.stdout.partition("\n")
    assert head.split() == ["──", keys.motors_state, "application/json;cruciswab.motors.MotorState"]
    assert decode(json.dumps(first_json(body)).encode(), MotorState).motors
    p = swab(endpoint, "echo", keys.motors_state, "--raw", "--count", "2", "--timeout", "20")
    lines = p.stdout.splitlines()
    assert p.returncode == 0 and len(lines) == 2, p.stderr
    a, b = (decode(ln.encode(), MotorState) for ln in lines)
    assert b.seq > a.seq

    # hz: the known-rate stream measured within a generous bound of its nominal rate (correctness, not timing).
    p = swab(endpoint, "hz", "motors/state", "--window", "2", "--count", "1", "--json")
    assert p.returncode == 0, p.stderr
    hz = json.loads(p.stdout)
    assert hz["key"] == keys.motors_state and hz["nominal_hz"] == NOMINAL_HZ
    assert 0.5 * NOMINAL_HZ <= hz["rate_hz"] <= 2 * NOMINAL_HZ, hz
    assert hz["n"] >= NOMINAL_HZ * 2 * 0.5 and hz["min_s"] <= hz["mean_s"] <= hz["max_s"] and hz["std_s"] >= 0
    p = swab(endpoint, "hz", "motors/state", "--window", "0.5", "--count", "2")
    assert p.returncode == 0 and len(p.stdout.splitlines()) == 2 and "(nominal 100 Hz)" in p.stdout, p.stderr

    # Any Zenoh client sees what a sample is: the encoding carries the type's schema name.
    got: list[zenoh.Sample] = []
    done = threading.Event()
    sub = session.declare_subscriber(keys.motors_state, lambda s: (got.append(s), done.set()))
    try:
        assert done.wait(20), "no motor state"
    finally:
        sub.undeclare()
    assert str(got[0].encoding) == "application/json;cruciswab.motors.MotorState"


def test_call_replies_validates_and_wildcard_gets_draw_no_errors(start_service, endpoint, session, keys):
    start_service("kinematics")
    start_service("motors")

    # A reply, decoded; id, stamp_ns and seq filled in; the replier named from its liveliness token.
    p = swab(endpoint, "call", "kinematics/fk", '{"alpha_rad": [0.1, -0.2, 0.3, 0.0]}')
    assert p.returncode == 0, p.stderr
    assert p.stdout.splitlines()[0] == "── reply from kinematics"
    rep = decode(json.dumps(first_json(p.stdout)).encode(), FkReply)
    assert rep.id.startswith("call-") and rep.alpha_rad == [0.1, -0.2, 0.3, 0.0]

    # Validation before sending: one line naming the field, usage exit code, nothing sent.
    p = swab(endpoint, "call", "kinematics/fk", '{"alpha_rad": [0.1, "x", 0.3, 0.0]}')
    assert p.returncode == 2 and p.stdout == ""
    (line,) = errors(p)
    assert line.startswith("swab call: invalid kinematics.FkRequest:") and "$.alpha_rad[1]" in line, line
    p = swab(endpoint, "call", "kinematics/fk", '{"alpha_rad": [0, 0, 0, 0], "speed": 3}')
    (line,) = errors(p)
    assert p.returncode == 2 and "unknown field `speed`" in line, line
    p = swab(endpoint, "call", "kinematics/fk", '{"alpha_rad": [0, 0')
    (line,) = errors(p)
    assert p.returncode == 2 and "not JSON" in line, line
    p = swab(endpoint, "call", "kinematic/fk", "{}")
    (line,) = errors(p)
    assert p.returncode == 2 and "did you mean 'kinematics/fk'?" in line, line

    # The server's error reply is printed, one line, exit 1; a queryable nobody serves: "no reply".
    p = swab(endpoint, "call", "kinematics/fk", "{}")
    (line,) = errors(p)
    assert p.returncode == 1 and "error reply from kinematics: bad_request: give exactly one" in line, line
    p = swab(endpoint, "call", "record/status", "--timeout", "0.5")
    (line,) = errors(p)
    assert p.returncode == 1 and line.startswith("swab call: no reply from swab/record/status within 0.5 s"), line

    # A wildcard get reaches every queryable (fk, ik, plan, motors/cmd, safety/clear) and draws no reply.
    replies = list(session.get(f"{keys.prefix}/**", timeout=3.0))
    assert [r for r in replies if r.err is not None] == [] and replies == []
    replies = list(session.get(f"{keys.prefix}/kinematics/*", payload=b"{", timeout=3.0))
    assert replies == []
    # ...while a bad payload on the exact key is still answered with the error naming the problem.
    (bad,) = list(session.get(keys.kinematics_fk, payload=b"{", timeout=5.0))
    assert bad.err is not None and str(bad.err.encoding) == "application/json;cruciswab.common.ErrorReply"
    assert decode(bad.err.payload.to_bytes(), ErrorReply).error.code == "malformed"
    # Replies name their type too.
    req = FkRequest(id="enc-1", stamp_ns=1, seq=0, alpha_rad=[0.0, 0.0, 0.0, 0.0])
    (ok,) = list(session.get(keys.kinematics_fk, payload=encode(req), timeout=5.0))
    assert ok.ok is not None and str(ok.ok.encoding) == "application/json;cruciswab.kinematics.FkReply"


def test_echo_shows_a_camera_frames_header_and_size(endpoint, session, keys):
    key = keys.tool_camera_frame
    pub = session.declare_publisher(key, **publisher_options(key, keys.prefix))
    header = FrameHeader(stamp_ns=5, seq=1, frame_seq=7, width_px=64, height_px=48, camera="tip")
    jpeg = b"\xff\xd8\xff\xe0" + bytes(1000) + b"\xff\xd9"
    proc = subprocess.Popen([sys.executable, "-m", "services.bustools", "echo", "tool/camera/frame", "-n", "1",
                             "--timeout", "30", "--connect", endpoint], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    pace = threading.Event()
    try:
        # A camera's stream, until the tool has subscribed and printed one frame.
        while proc.poll() is None:
            pub.put(jpeg, attachment=encode(header))
            pace.wait(0.05)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        pub.undeclare()
    assert proc.returncode == 0, err
    assert out.splitlines()[0].split() == ["──", key, "image/jpeg;cruciswab.toolhead.FrameHeader"]
    assert '"frame_seq": 7' in out and '"camera": "tip"' in out
    assert f"payload {len(jpeg)} bytes jpeg" in " ".join(out.split())


def test_period_stats_and_key_resolution():
    st = period_stats([0, 10_000_000, 20_000_000, 40_000_000])
    assert st is not None and st.n == 4
    assert st.rate_hz == pytest.approx(1 / (0.04 / 3)) and st.min_s == 0.01 and st.max_s == 0.02
    assert period_stats([5]) is None
    assert resolve("motors/state", "swab").key == "swab/motors/state"
    assert resolve("swab/motors/state", "swab").topic is topics.BY_SUFFIX["motors/state"]
    assert resolve("alive/*", "swab").topic is topics.BY_SUFFIX["alive/*"]
    assert resolve("tool/*", "swab").topic is None
    with pytest.raises(ToolError, match="did you mean 'motors/state'"):
        resolve("motor/state", "swab")
    with pytest.raises(ToolError, match="matches no key"):
        resolve("nothing/*", "swab")
    with pytest.raises(ToolError, match="invalid key expression"):
        resolve("motors/st**", "swab")


def test_under_mutual_tls_a_call_that_is_not_the_operators_says_so(tmp_path, monkeypatch):
    # The secure router (mutual TLS, the ACL generated from the registry): the operator may read its admin
    # space, and a query it may not make is dropped by the router without a word, which the tool explains.
    monkeypatch.delenv("SWAB_INSECURE")
    certs = tmp_path / "pki"
    pki.init(certs)
    ep = f"tls/127.0.0.1:{free_port()}"
    router = RouterProcess(ep, tmp_path / "logs", extra=["--pki", str(certs)])
    try:
        router.wait_ready()
        p = swab(ep, "call", "motors/cmd", '{"cmd": "enable", "client": "op"}', "--timeout", "1", "--pki", str(certs))
        (line,) = errors(p)
        assert p.returncode == 1
        assert line == ("swab call: no reply: swab/motors/cmd is not the operator's to query (docs/security.md) "
                        "or its service is down"), line
        p = swab(ep, "topics", "--json", "--window", "0.5", "--pki", str(certs))
        assert p.returncode == 0, p.stderr
        assert [s["name"] for s in json.loads(p.stdout)["sessions"]] == ["this console"]
    finally:
        router.stop()
