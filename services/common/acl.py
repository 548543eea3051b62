"""The router's access control, deny by default, derived from the topic registry: who may do what on each key.

Each topic's publisher (or queryable) and consumers in services/interfaces/topics.py are roles, which are
certificate common names (services/common/pki.py ROLES). From them, per role:
- a sample's publisher may `put` it (ingress) and hears of its subscribers (egress `declare_subscriber`:
  a declared publisher sends nothing until it knows of one); each consumer may declare a subscriber
  (ingress) and is sent its samples (egress `put`);
- a query's server may declare the queryable (ingress), is sent the queries (egress) and may reply
  (ingress); each consumer hears of the queryable (egress), may query (ingress) and is sent the replies;
- every role declares its own liveliness token `alive/<role>` and nobody else's; the consumers of `alive/*`
  may subscribe to and query the tokens;
- every identity may publish the e-stop; the recorder subscribes to everything and sees every query (it never
  replies); the operator's console may subscribe to every sample (`swab echo`, `swab hz`), read-only, and
  query the router's read-only admin space `@/**` (`swab topics`); the router (a router-to-router link, across
  hosts) is trusted with everything;
- the simulator's keys exist only in the `sim` profile: under `real`, nothing may touch `sim/**`.
`python -m services.common.acl --profile sim` prints the JSON5 `access_control` table.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from typing import Any

from services.interfaces import topics
from services.interfaces.topics import Kind

from .pki import ROLES

# Registry names that are not certificates: what they act as on the bus (or nothing: offline or via a role).
ALIASES = {"demo": "operator", "stack": "operator"}
OFF_BUS = frozenset({"tests", "bench", "lockstep replay"})
OBSERVERS = ("recorder", "operator")  # may subscribe to every sample (read-only)
EVERYONE = "anyone"
SELF = "every service"
PROFILES = ("sim", "real")
# Every message type Zenoh's ACL filters (1.x names).
MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
            "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")

Grants = dict[str, dict[tuple[str, str], set[str]]]  # role -> (message, flow) -> key expressions


def roles_of(name: str) -> tuple[str, ...]:
    """The roles a registry name stands for: `a,b` lists, `anyone`, aliases; () for off-bus consumers."""
    if name in (EVERYONE, SELF):
        return ROLES
    if name in OFF_BUS:
        return ()
    out = []
    for part in (p.strip() for p in name.split(",")):
        role = ALIASES.get(part, part)
        if role not in ROLES:
            raise ValueError(f"topic registry names {part!r}, which is not a role ({', '.join(ROLES)}) "
                             f"nor an alias ({', '.join(ALIASES)}) nor off the bus ({', '.join(sorted(OFF_BUS))})")
        out.append(role)
    return tuple(out)


def grants(prefix: str, profile: str) -> Grants:
    """What each role may do, from the registry, for one deployment profile."""
    if profile not in PROFILES:
        raise ValueError(f"profile {profile!r}: expected one of {', '.join(PROFILES)}")
    g: Grants = defaultdict(lambda: defaultdict(set))
    everything = f"{prefix}/**"
    for t in topics.TOPICS:
        if profile != "sim" and t.suffix.startswith("sim/"):
            continue
        key = t.key(prefix)
        servers = roles_of(t.publisher)
        consumers = {r for c in t.consumers for r in roles_of(c)}
        if t.kind is Kind.SAMPLE:
            for r in servers:
                g[r]["put", "ingress"].add(key)
                # A declared publisher sends only once it has heard of a subscriber (write-side filtering).
                g[r]["declare_subscriber", "egress"].add(key)
            # The recorder records everything; the operator's console may watch everything (swab echo, hz).
            for r in consumers | set(OBSERVERS):
                g[r]["declare_subscriber", "ingress"].add(key)
                g[r]["put", "egress"].add(key)
        elif t.kind is Kind.QUERY:
            for r in servers:
                g[r]["declare_queryable", "ingress"].add(key)
                g[r]["query", "egress"].add(key)
                g[r]["reply", "ingress"].add(key)
            for r in consumers:
                g[r]["query", "ingress"].add(key)
                g[r]["reply", "egress"].add(key)
                g[r]["declare_queryable", "egress"].add(key)
            # The recorder's wiretap: a queryable on everything that never replies (records the requests).
            g["recorder"]["query", "egress"].add(key)
        else:  # liveliness tokens: each role its own; the consumers watch all of them
            for r in ROLES:
                g[r]["liveliness_token", "ingress"].add(key.replace("*", r))
            for r in consumers:
                for m in ("declare_liveliness_subscriber", "liveliness_query"):
                    g[r][m, "ingress"].add(key)
                g[r]["liveliness_token", "egress"].add(key)
                g[r]["reply", "egress"].add(key)
    g["recorder"]["declare_subscriber", "ingress"].add(everything)
    g["recorder"]["declare_queryable", "ingress"].add(everything)
    # The recorder's `<prefix>/**` subscriber and queryable must reach every publisher and querier: a
    # publisher whose only subscriber is the recorder would otherwise never send (write-side filtering).
    for rules in list(g.values()):
        if rules.get(("put", "ingress")):
            rules["declare_subscriber", "egress"].add(everything)
        if rules.get(("query", "ingress")):
            rules["declare_queryable", "egress"].add(everything)
    # The router's admin space, read-only (configs/zenoh/router.json5): `swab topics` lists its sessions.
    g["operator"]["query", "ingress"].add("@/**")
    g["operator"]["reply", "egress"].add("@/**")
    if profile != "sim":
        # No simulator on a real cell: its identity keeps only what every identity has, the e-stop.
        estop = f"{prefix}/safety/estop"
        g["sim"] = defaultdict(set, {("put", "ingress"): {estop}, ("declare_subscriber", "egress"): {estop}})
    return g


def access_control(prefix: str = "swab", profile: str = "sim") -> dict[str, Any]:
    """The `access_control` table of the router's Zenoh config."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    g = grants(prefix, profile)
    for role in ROLES:
        ids = []
        if role == "router":
            rules.append({"id": "router-all", "messages": list(MESSAGES), "flows": ["ingress", "egress"],
                          "permission": "allow", "key_exprs": ["**"]})
            ids.append("router-all")
        for (message, flow), keys in sorted(g.get(role, {}).items() if role != "router" else ()):
            rid = f"{role}-{message}-{flow}"
            rules.append({"id": rid, "messages": [message], "flows": [flow], "permission": "allow",
                          "key_exprs": sorted(keys)})
            ids.append(rid)
        if not ids:
            continue
        subjects.append({"id": role, "cert_common_names": [role]})
        policies.append({"id": f"{role}-policy", "rules": ids, "subjects": [role]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def markdown_table(prefix: str = "swab", profile: str = "sim") -> str:
    """docs/security.md's table of what each role may do (a test checks the doc holds exactly this)."""
    g = grants(prefix, profile)
    cut = len(prefix) + 1

    def keys(role: str, message: str, flow: str) -> str:
        ks = sorted(k[cut:] if k.startswith(prefix + "/") else k for k in g.get(role, {}).get((message, flow), ()))
        return ", ".join(f"`{k}`" for k in ks) or "—"

    rows = ["| role | publishes | serves (queryable) | queries | subscribes to |", "|---|---|---|---|---|"]
    for role in ROLES:
        if role == "router":
            rows.append("| router | everything (a router-to-router link: the other router enforces its own "
                        "clients' rules) | | | |")
            continue
        rows.append(f"| {role} | {keys(role, 'put', 'ingress')} | {keys(role, 'declare_queryable', 'ingress')} | "
                    f"{keys(role, 'query', 'ingress')} | {keys(role, 'declare_subscriber', 'ingress')} |")
    return "\n".join(rows) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.common.acl", description="Print the router's ACL.")
    ap.add_argument("--prefix", default="swab")
    ap.add_argument("--profile", default="sim", choices=PROFILES)
    ap.add_argument("--markdown", action="store_true", help="the role table of docs/security.md instead")
    args = ap.parse_args(argv)
    if args.markdown:
        sys.stdout.write(markdown_table(args.prefix, args.profile))
        return 0
    sys.stdout.write(json.dumps(access_control(args.prefix, args.profile), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
