"""The access control generated from the topic registry (who may do what), and the router audit's reading of
Zenoh's log lines (each attempt counted and named once; a key's cache computation is not an attempt)."""

from __future__ import annotations

import io
import json
import logging

import pytest
import zenoh

from services.common import acl
from services.common.pki import ROLES
from services.common.zenoh_log import RouterAudit
from services.interfaces import topics

P = "swab"


def may(g: acl.Grants, message: str, flow: str, key: str) -> set[str]:
    """The roles granted `message` (`flow`) on exactly `key` (or a key expression covering it, `swab/**`)."""
    return {r for r, rules in g.items() for k in rules.get((message, flow), ()) if k in (key, f"{P}/**")}


def exactly(g: acl.Grants, message: str, flow: str, key: str) -> set[str]:
    """The roles granted `message` (`flow`) on `key` itself."""
    return {r for r, rules in g.items() if key in rules.get((message, flow), ())}


@pytest.fixture(scope="module")
def sim() -> acl.Grants:
    return acl.grants(P, "sim")


@pytest.mark.parametrize("suffix, who", [
    ("task/cmd", {"operator"}),
    ("motors/cmd", {"task"}), ("base/cmd", {"task"}), ("tool/suction/cmd", {"task"}),
    ("safety/clear", {"operator"}),
    ("kinematics/plan", {"task", "operator"}), ("kinematics/ik", {"operator"}),
    ("sim/stage/cmd", {"platform"}), ("sim/tool/cmd", {"vision"}),
    ("monitor/stats", set()),  # consumed by tests only: nobody on a secure bus
])
def test_only_the_named_clients_may_query(sim: acl.Grants, suffix: str, who: set[str]) -> None:
    assert may(sim, "query", "ingress", f"{P}/{suffix}") == who


@pytest.mark.parametrize("suffix, who", [
    ("motors/state", {"motors"}), ("motors/events", {"motors"}), ("kinematics/state", {"kinematics"}),
    ("base/state", {"platform"}), ("tool/force", {"vision"}), ("tool/detections", {"vision"}),
    ("tool/suction/state", {"vision"}), ("tool/camera/frame", {"vision"}), ("sim/world", {"sim"}),
    ("task/state", {"task"}), ("task/events", {"task"}), ("safety/heartbeat", {"task"}),
    ("safety/estop", set(ROLES)),  # every authenticated identity, the router's too
])
def test_only_the_publisher_may_put(sim: acl.Grants, suffix: str, who: set[str]) -> None:
    assert may(sim, "put", "ingress", f"{P}/{suffix}") == who


def test_only_the_server_declares_and_answers_each_queryable(sim: acl.Grants) -> None:
    for t in topics.TOPICS:
        if t.kind is not topics.Kind.QUERY:
            continue
        servers = set(acl.roles_of(t.publisher))
        key = t.key(P)
        # The recorder's wiretap declares a queryable on everything; it may never answer.
        assert may(sim, "declare_queryable", "ingress", key) == servers | {"recorder"}, key
        assert may(sim, "reply", "ingress", key) == servers, key
        assert may(sim, "query", "egress", key) >= servers, key


def test_consumers_subscribe_and_are_sent_the_samples(sim: acl.Grants) -> None:
    for t in topics.TOPICS:
        if t.kind is not topics.Kind.SAMPLE:
            continue
        key = t.key(P)
        # The observers (the recorder, the operator's `swab echo`) may watch every sample, read-only.
        consumers = {r for c in t.consumers for r in acl.roles_of(c)} | set(acl.OBSERVERS)
        assert may(sim, "declare_subscriber", "ingress", key) == consumers, key
        assert may(sim, "put", "egress", key) == consumers, key
        # A declared publisher hears of its subscribers (else zenoh's write-side filter sends nothing).
        assert exactly(sim, "declare_subscriber", "egress", key) == set(acl.roles_of(t.publisher)), key


def test_the_wildcard_never_grants_a_write(sim: acl.Grants) -> None:
    """`swab/**` appears only where it lets a role hear of declarations (the recorder's subscriber and
    wiretap reach every publisher and querier) or lets the recorder declare them: never a put, query or reply."""
    wild = {(r, m, f) for r, rules in sim.items() for (m, f), ks in rules.items() if f"{P}/**" in ks}
    assert {(m, f) for _, m, f in wild} <= {("declare_subscriber", "egress"), ("declare_queryable", "egress"),
                                            ("declare_subscriber", "ingress"), ("declare_queryable", "ingress")}
    assert {r for r, _, f in wild if f == "ingress"} == {"recorder"}


def test_each_role_declares_its_own_token_only(sim: acl.Grants) -> None:
    for r in ROLES:
        if r == "router":
            continue
        assert sim[r][("liveliness_token", "ingress")] == {f"{P}/alive/{r}"}, r
    # The watchers: the task (its required services), the actuators (their client's token), the console.
    watchers = {r for r, rules in sim.items() if f"{P}/alive/*" in rules.get(("declare_liveliness_subscriber",
                                                                             "ingress"), ())}
    assert watchers == {"operator", "task", "motors", "platform", "vision", "recorder"}


def test_the_real_profile_has_no_simulator_keys() -> None:
    real = acl.grants(P, "real")
    # The sim identity keeps what every identity has, the e-stop, and nothing else.
    assert {m: ks for m, ks in real["sim"].items() if ks} == {("put", "ingress"): {f"{P}/safety/estop"},
                                                             ("declare_subscriber", "egress"): {f"{P}/safety/estop"}}
    assert not [(r, m, k) for r, rules in real.items() for m, ks in rules.items() for k in ks
                if k.startswith(f"{P}/sim/")]
    table = acl.access_control(P, "real")
    assert not [k for rule in table["rules"] for k in rule["key_exprs"] if k.startswith(f"{P}/sim/")]
    assert may(real, "query", "ingress", f"{P}/sim/stage/cmd") == set()


@pytest.mark.parametrize("profile", acl.PROFILES)
def test_the_table_is_deny_by_default_one_subject_per_role_and_zenoh_accepts_it(profile: str) -> None:
    t = acl.access_control("robot-2/swab", profile)
    assert t["enabled"] is True and t["default_permission"] == "deny"
    ids = [r["id"] for r in t["rules"]]
    assert len(ids) == len(set(ids))
    for s in t["subjects"]:
        assert s["cert_common_names"] == [s["id"]] and s["id"] in ROLES
    for p in t["policies"]:
        assert set(p["rules"]) <= set(ids) and len(p["subjects"]) == 1
    outside = {(r["id"], k) for r in t["rules"] for k in r["key_exprs"] if not k.startswith("robot-2/swab/")}
    # Off the prefix: the router's everything, and the operator's read of the router's admin space (`swab topics`).
    assert outside <= {("router-all", "**"), ("operator-query-ingress", "@/**"), ("operator-reply-egress", "@/**")}
    assert all(set(r["messages"]) <= set(acl.MESSAGES) for r in t["rules"])
    cfg = zenoh.Config()
    cfg.insert_json5("access_control", json.dumps(t))  # zenoh's own schema check
    assert json.loads(cfg.get_json("access_control/default_permission")) == "deny"


def test_bad_names_and_profiles_are_refused() -> None:
    with pytest.raises(ValueError, match="'nobody', which is not a role"):
        acl.roles_of("task, nobody")
    assert acl.roles_of("stack") == ("operator",) and acl.roles_of("tests") == ()
    with pytest.raises(ValueError, match="profile 'lab'"):
        acl.grants(P, "lab")


def test_cli_prints_the_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert acl.main(["--profile", "real", "--prefix", "x"]) == 0
    assert json.loads(capsys.readouterr().out) == acl.access_control("x", "real")


# --- RouterAudit: Zenoh's trace lines, as the router writes them (ANSI colours included) ---------------------------
ZID = "c79cc398dc2c738175701480b854a5ab"
SUBJ = f"Interface(lo)+CertCommonName(monitor)+Transport(Tls)+{ZID}"
HEAD = "\x1b[2m2026-12-15T07:54:03.869596Z\x1b[0m \x1b[35mTRACE\x1b[0m rx-0 ThreadId({t}) " \
       "\x1b[2mzenoh::net::routing::interceptor::access_control\x1b[0m\x1b[2m:\x1b[0m "
CACHE_ORDER = ["Query", "Reply", "Put", "Delete", "Declare/Undeclare Subscriber", "Declare/Undeclare Queryable",
               "Declare/Undeclare Liveliness Token", "Liveliness Query", "Declare Liveliness Subscriber"]


def line(text: str, thread: int = 9) -> bytes:
    return (HEAD.format(t=f"{thread:02d}") + text).encode()


def decision(action: str, key: str, allowed: bool = False, flow: str = "ingress", thread: int = 9) -> bytes:
    verdict = "authorized" if allowed else "unauthorized"
    return line(f"{ZID} on {SUBJ} is {verdict} to {action} ({flow}) on {key}", thread)


def cache_block(key: str, allowed: tuple[str, ...] = (), flow: str = "ingress", thread: int = 9) -> list[bytes]:
    return [line(f"ACL ({flow}): caching permissions for `{key}` ...", thread),
            *(decision(a, key, a in allowed, flow, thread) for a in CACHE_ORDER)]


@pytest.fixture
def audit(caplog: pytest.LogCaptureFixture) -> RouterAudit:
    caplog.set_level(logging.WARNING, logger="swab.router.audit")
    a = RouterAudit()
    a._out = io.BytesIO()  # type: ignore[assignment]  # what would go on to the real stdout
    return a


def denied_lines(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.getMessage().startswith("access denied")]


def test_a_direct_decision_is_an_attempt_logged_once_and_counted(audit: RouterAudit, caplog) -> None:
    """A put or query on a plain key (no declaration: what a forger's session.put sends) is decided there and
    then; each is counted, the first of each (role, action, flow, key) logged by name."""
    for _ in range(3):
        audit._line(decision("Put", "swab/tool/force"))
    audit._line(decision("Query", "swab/task/cmd"))
    audit._line(decision("Put", "swab/safety/estop", allowed=True))
    assert audit.denied == {("monitor", "put", "ingress", "swab/tool/force"): 3,
                            ("monitor", "query", "ingress", "swab/task/cmd"): 1}
    assert denied_lines(caplog) == ["access denied: monitor may not put (ingress) on swab/tool/force",
                                    "access denied: monitor may not query (ingress) on swab/task/cmd"]
    assert audit.total_denied() == 4


def test_a_cache_computation_is_not_an_attempt_but_the_cached_verdict_is(audit: RouterAudit, caplog) -> None:
    """Declaring a key computes every action's verdict first (ingress, then egress): no attempt. The
    declaration's own verdict follows as "Using cached result"; the name comes from the cache's lines."""
    for ln in cache_block("swab/kinematics/fk") + cache_block("swab/kinematics/fk", flow="egress"):
        audit._line(ln)
    assert audit.denied == {} and denied_lines(caplog) == []
    audit._line(line(f"Using cached result: {ZID} is unauthorized to Declare Queryable (ingress) on "
                     "swab/kinematics/fk"))
    audit._line(line(f"Using cached result: {ZID} is authorized to Declare Subscriber (ingress) on swab/task/state"))
    assert audit.denied == {("monitor", "declare queryable", "ingress", "swab/kinematics/fk"): 1}
    assert denied_lines(caplog) == ["access denied: monitor may not declare queryable (ingress) on swab/kinematics/fk"]


def test_a_direct_decision_between_a_cache_computation_on_another_thread_counts(audit: RouterAudit) -> None:
    block = cache_block("swab/alive/task", thread=8)
    lines = [*block[:4], decision("Put", "swab/tool/force", thread=10), *block[4:],
             # the same key and action again on the cache's thread, once its cache is done: an attempt
             decision("Put", "swab/alive/task", thread=8)]
    for ln in lines:
        audit._line(ln)
    assert audit.denied == {("monitor", "put", "ingress", "swab/tool/force"): 1,
                            ("monitor", "put", "ingress", "swab/alive/task"): 1}


def test_an_unknown_session_and_an_unknown_subject(audit: RouterAudit, caplog) -> None:
    audit._line(line("Using cached result: 0123456789abcdef0123456789abcdef is unauthorized to Put (ingress) on k"))
    assert denied_lines(caplog) == ["access denied: session 01234567 may not put (ingress) on k"]
    audit._line(line("0123456789abcdef did not match any configured ACL subject"))
    assert audit.unknown_subjects == 1
    assert any("has no role" in r.getMessage() for r in caplog.records)


def test_refused_handshakes_are_logged_and_other_lines_passed_on(audit: RouterAudit, caplog) -> None:
    tls_line = ("\x1b[2m2026-12-15T07:59:31.991088Z\x1b[0m \x1b[33m WARN\x1b[0m acc-0 ThreadId(06) "
                "\x1b[2mzenoh_link_tls::unicast\x1b[0m\x1b[2m:\x1b[0m invalid peer certificate: certificate expired: "
                "verification time 1797321571 (UNIX). Hint: increase the system open file limit.")
    audit._line(tls_line.encode())
    assert audit.refused == {"invalid peer certificate: certificate expired: verification time 1797321571 (UNIX).": 1}
    assert any(r.getMessage().startswith("TLS handshake refused: invalid peer certificate: certificate expired")
               for r in caplog.records)
    other = b"2026-12-15T07:54:04Z ERROR rx-1 ThreadId(10) zenoh::net::routing::hat::broker::queries: Unknown id"
    audit._line(other)
    assert audit._out.getvalue() == other + b"\n"  # type: ignore[union-attr]
    audit._line(decision("Put", "swab/tool/force"))
    audit.log_summary()
    assert caplog.records[-1].getMessage() == ("access control: 1 denied (monitor put (ingress) on swab/tool/force "
                                               "x1); 1 TLS handshakes refused")
