"""Zenoh access control generated from ``fleet.toml``: each identity may do its own job.

Zenoh 1.x filters, per remote session (a *subject*: a certificate common name under
TLS, a user name under usrpwd), nine kinds of message in each direction (``ingress``:
what the remote sends us; ``egress``: what we send it) by key expression, allowing
only what a rule allows (``default_permission = "deny"``). A rule's key expression must
*include* the message's: a subscription to ``<prefix>/**`` passes only a rule on
``<prefix>/**``, not one on ``<prefix>/*/state`` (measured on the installed Zenoh).

The roles, for a fleet under ``<prefix>`` (DESIGN.md "Key expressions"):

robot ``rN``
    ingress: put only under ``<prefix>/rN/**`` (its state, pose, diag); declare its
    own liveliness token ``<prefix>/rN/alive`` and its own queryables
    ``<prefix>/rN/ping`` and ``/survey`` and reply on them; query the ping and
    survey of its in-neighbours (the robots whose States it uses:
    ``cfg.directed_links()`` with ``target == rN``) and of nobody else; subscribe to
    the fleet's states, poses, diags and verdicts, and to its liveliness.
    egress: the fleet's states, poses, diags and verdicts; our subscriptions; the queryables
    and replies of its in-neighbours; queries to its own queryables; liveliness.
operator (``[zenoh] operators``: ``fleet ping``, ``fleet monitor``, ``fleet record``)
    ingress: subscribe to anything under ``<prefix>/**`` (record), query any
    ``<prefix>/*/ping`` and ``<prefix>/*/survey`` (survey), watch liveliness.
    It publishes nothing.
    egress: everything under the prefix, the queryables and their replies.
router (``[zenoh] routers``)
    every message both ways under ``<prefix>/**``: a router relays everyone's
    messages, so a robot's session must take them from it; the router itself holds
    the same rules and is where they matter (every robot's link ends there).

Anything else, from anyone else, is dropped: a session whose identity is not listed
matches no subject, so it may do nothing. Zenoh's admin space (``@/...``) and every
key outside the prefix are closed too.

Entry points: :func:`fleet_acl` (the ``access_control`` value as a dict),
:func:`acl_document` (the text ``fleet acl`` prints) and :func:`check_acl_names`.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Sequence
from typing import Any, Final, Literal, get_args

from fleet.config import FleetConfig
from fleet.errors import ConfigError

__all__ = [
    "EGRESS",
    "INGRESS",
    "MESSAGES",
    "Message",
    "acl_document",
    "check_acl_names",
    "fleet_acl",
    "in_neighbours",
]

Message = Literal[
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]
MESSAGES: Final[tuple[Message, ...]] = get_args(Message)
"""The message kinds the installed Zenoh's ACL knows (its config parser lists them)."""
INGRESS: Final = "ingress"
EGRESS: Final = "egress"

_ID_RE: Final = re.compile(r"[a-z0-9_-]{1,32}")
_CHUNK_RE: Final = re.compile(r"[A-Za-z0-9_-]+")
_QUERYABLES: Final = ("ping", "survey")
_FLEET_TOPICS: Final = ("state", "pose", "diag", "verdict")


def in_neighbours(cfg: FleetConfig, robot_id: str) -> tuple[str, ...]:
    """The robots whose States ``robot_id`` uses (and so pings), in config order."""
    return tuple(
        dict.fromkeys(d.source for d in cfg.directed_links() if d.target == robot_id)
    )


def check_acl_names(cfg: FleetConfig, source: str | None = None) -> None:
    """Refuse, with one :class:`ConfigError`, anything that would make the generated key
    expressions or subjects ambiguous: an id or prefix that is not plain chunks (a
    config built without validation could carry ``*``, ``$*``, ``..`` or ``/``), or an
    operator or router named like a robot, who would get that robot's rights."""
    prefix = cfg.key_prefix
    if not prefix or not all(_CHUNK_RE.fullmatch(c) for c in prefix.split("/")):
        raise _error(source, "fleet.prefix", f"{prefix!r} is not slash-separated chunks of "
                     "A-Z, a-z, 0-9, '_' and '-'; fix the prefix")
    robots = cfg.robot_ids
    for i, rid in enumerate(robots):
        if not _ID_RE.fullmatch(rid):
            raise _error(source, f"robots[{i}].id", f"{rid!r} is not a robot id "
                         "([a-z0-9_-]{1,32}); fix the id")
    for where in ("operators", "routers"):
        for i, name in enumerate(getattr(cfg.zenoh, where)):
            if not _ID_RE.fullmatch(name):
                raise _error(source, f"zenoh.{where}[{i}]", f"{name!r} is not an identity "
                             "name ([a-z0-9_-]{1,32}); fix it")
            if name in robots:
                raise _error(source, f"zenoh.{where}[{i}]", f"{name!r} is also a robot id, "
                             "and a certificate or user name cannot hold two roles; "
                             "rename the operator or router")


def fleet_acl(
    cfg: FleetConfig,
    *,
    security: Literal["tls", "usrpwd"] | None = None,
    source: str | None = None,
) -> dict[str, Any]:
    """The ``access_control`` value for ``cfg`` (see the module docstring), with
    subjects matched by certificate common name (``security = "tls"``) or user name
    (``"usrpwd"``); ``security`` defaults to ``[zenoh] security``, and ``"none"``
    there raises :class:`ConfigError` (nothing would tell the robots apart)."""
    mode = security if security is not None else cfg.zenoh.security
    if mode not in ("tls", "usrpwd"):
        raise _error(source, "zenoh.security", f"is {mode!r}, so Zenoh cannot tell the "
                     "robots apart; set security = 'tls' (or 'usrpwd') in [zenoh], or pass "
                     "--security tls")
    check_acl_names(cfg, source)
    p = cfg.key_prefix
    match = "cert_common_names" if mode == "tls" else "usernames"
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def rule(rid: str, flow: str, messages: Sequence[Message], keys: Iterable[str]) -> str:
        key_exprs = list(dict.fromkeys(keys))
        rules.append({
            "id": rid,
            "messages": list(messages),
            "flows": [flow],
            "permission": "allow",
            "key_exprs": key_exprs,
        })
        return rid

    def queryables(robot: str) -> list[str]:
        return [f"{p}/{robot}/{q}" for q in _QUERYABLES]

    alive_all = [f"{p}/*/alive"]
    topics_all = [f"{p}/*/{t}" for t in _FLEET_TOPICS]
    robot_common = [
        rule("robots:subscribe-in", INGRESS, ["declare_subscriber"], topics_all),
        rule("robots:liveliness-in", INGRESS,
             ["declare_liveliness_subscriber", "liveliness_query"], alive_all),
        rule("robots:deliver-out", EGRESS, ["put"], topics_all),
        rule("robots:interest-out", EGRESS, ["declare_subscriber"], [f"{p}/**"]),
        rule("robots:liveliness-out", EGRESS,
             ["liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
             alive_all),
    ]
    for rid in cfg.robot_ids:
        sources = in_neighbours(cfg, rid)
        asked = [k for s in sources for k in queryables(s)]
        own = [
            rule(f"robot:{rid}:publish-in", INGRESS, ["put"], [f"{p}/{rid}/**"]),
            rule(f"robot:{rid}:token-in", INGRESS, ["liveliness_token"], [f"{p}/{rid}/alive"]),
            rule(f"robot:{rid}:serve-in", INGRESS, ["declare_queryable", "reply"], queryables(rid)),
            rule(f"robot:{rid}:serve-out", EGRESS, ["query"], queryables(rid)),
        ]
        if asked:
            own += [
                rule(f"robot:{rid}:ask-in", INGRESS, ["query"], asked),
                rule(f"robot:{rid}:ask-out", EGRESS, ["declare_queryable", "reply"], asked),
            ]
        subjects.append({"id": f"robot:{rid}", match: [rid]})
        policies.append({"id": f"robot:{rid}", "rules": robot_common + own,
                         "subjects": [f"robot:{rid}"]})

    surveyed = [f"{p}/*/{q}" for q in _QUERYABLES]
    if cfg.zenoh.operators:
        operator_rules = [
            rule("operators:record-in", INGRESS, ["declare_subscriber"], [f"{p}/**"]),
            rule("operators:survey-in", INGRESS, ["query"], surveyed),
            rule("operators:liveliness-in", INGRESS,
                 ["declare_liveliness_subscriber", "liveliness_query"], alive_all),
            rule("operators:record-out", EGRESS, ["put"], [f"{p}/**"]),
            rule("operators:survey-out", EGRESS, ["declare_queryable", "reply"], surveyed),
            rule("operators:liveliness-out", EGRESS, ["liveliness_token"], alive_all),
        ]
        names = [f"operator:{name}" for name in cfg.zenoh.operators]
        subjects += [{"id": f"operator:{n}", match: [n]} for n in cfg.zenoh.operators]
        policies.append({"id": "operators", "rules": operator_rules, "subjects": names})
    if cfg.zenoh.routers:
        router_rules = [
            rule("routers:relay-in", INGRESS, MESSAGES, [f"{p}/**"]),
            rule("routers:relay-out", EGRESS, MESSAGES, [f"{p}/**"]),
        ]
        names = [f"router:{name}" for name in cfg.zenoh.routers]
        subjects += [{"id": f"router:{n}", match: [n]} for n in cfg.zenoh.routers]
        policies.append({"id": "routers", "rules": router_rules, "subjects": names})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def acl_document(
    cfg: FleetConfig,
    *,
    security: Literal["tls", "usrpwd"] | None = None,
    source: str | None = None,
    comments: bool = True,
) -> str:
    """``{"access_control": ...}`` as text that Zenoh reads as a config file (``zenohd
    -c``, ``fleet ... -c``) or that pastes into one: JSON (valid JSON5), with
    ``comments`` a JSON5 header saying what it is and where it came from."""
    body = json.dumps({"access_control": fleet_acl(cfg, security=security, source=source)},
                      indent=2)
    if not comments:
        return body + "\n"
    mode = security if security is not None else cfg.zenoh.security
    by = "certificate common name" if mode == "tls" else "user name"
    head = [
        f"// Zenoh access control for the fleet under {cfg.key_prefix!r}"
        + (f", generated by fleet acl from {source}" if source else ", generated by fleet acl"),
        f"// Subjects are matched by {by}. Robots: {', '.join(cfg.robot_ids)}"
        + (f"; operators: {', '.join(cfg.zenoh.operators)}" if cfg.zenoh.operators else "")
        + (f"; routers: {', '.join(cfg.zenoh.routers)}" if cfg.zenoh.routers else "")
        + ".",
        "// Use as a Zenoh config file (-c) or paste the access_control entry into one;",
        "// regenerate after any change of robots, links, prefix, operators or routers.",
    ]
    return "\n".join(head) + "\n" + body + "\n"


def _error(source: str | None, key: str, reason: str) -> ConfigError:
    return ConfigError(source, key, reason) if source else ConfigError(key, "", reason)
