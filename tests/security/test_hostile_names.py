"""Hostile robot ids, prefixes and key expressions: refused by the config, the wire
keys and the ACL generator, which keeps its key expressions inside the prefix.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import zenoh
from security_fleet import FLEET, PREFIX, Pki, tls_fleet

from fleet.config import Robot, parse_config
from fleet.errors import ConfigError
from fleet.net.messages import Reason, WireError, robot_of_key, state_key
from fleet.security.acl import check_acl_names, fleet_acl

HOSTILE_IDS = ["*", "**", "$*", "r$*", "r*", "..", "r1/..", "../r1", "/r1", "r1/", "r1/r2",
               "", "R1", "r 1", "r1\n", "a" * 33, "r1#", "r1?"]
HOSTILE_PREFIXES = ["fleet/*", "fleet/**", "$*", "fleet/$*x", "fleet/../x", "/fleet",
                    "fleet/", "fleet//x", "fleet/.", "fleet/a b", "fleet/x?", "fleet/#"]


@pytest.mark.parametrize("bad", HOSTILE_IDS)
def test_hostile_robot_ids_are_refused_everywhere(bad: str) -> None:
    text = f'[[robots]]\nid = {json.dumps(bad)}\n'
    with pytest.raises(ConfigError) as info:
        parse_config(text)
    assert info.value.key == "robots[0].id"
    with pytest.raises(WireError) as wire:
        state_key(PREFIX, bad)
    assert wire.value.reason is Reason.BAD_ID
    assert robot_of_key(PREFIX, f"{PREFIX}/{bad}/state") is None
    zenoh_text = f"{FLEET}\n[zenoh]\noperators = [{json.dumps(bad)}]\n"
    with pytest.raises(ConfigError) as op:
        parse_config(zenoh_text)
    assert op.value.key == "zenoh.operators[0]"
    # a config that skipped validation still yields no rule for it
    cfg = parse_config(FLEET + '\n[zenoh]\nsecurity = "tls"\nca = "c"\ncert = "c"\nkey = "k"\n')
    forged = cfg.model_copy(update={"robots": (*cfg.robots, Robot.model_construct(id=bad))})
    with pytest.raises(ConfigError, match=r"robots\[3\]\.id"):
        fleet_acl(forged)


@pytest.mark.parametrize("bad", HOSTILE_PREFIXES)
def test_hostile_prefixes_are_refused(bad: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(f'[fleet]\nprefix = {json.dumps(bad)}\n[[robots]]\nid = "r1"\n')
    assert info.value.key == "fleet.prefix"
    cfg = tls_fleet(Path("/nonexistent"))
    forged = cfg.model_copy(
        update={"fleet": cfg.fleet.model_copy(update={"prefix": bad})}
    )
    with pytest.raises(ConfigError, match=r"fleet\.prefix"):
        check_acl_names(forged)


@pytest.mark.parametrize("key", [
    f"{PREFIX}/*/state", f"{PREFIX}/**/state", f"{PREFIX}/**", f"{PREFIX}/$*/state",
    f"{PREFIX}/r$*/state", f"{PREFIX}/../state", f"{PREFIX}/r1/../state",
    f"{PREFIX}//r1/state", f"{PREFIX}/r1/state/", f"{PREFIX}/r1//state", f"/{PREFIX}/r1/state",
    f"{PREFIX}x/r1/state", f"{PREFIX}/r1/state/x", f"{PREFIX}/R1/state", f"{PREFIX}/r1/cmd",
    "fleet/*/r1/state", f"{PREFIX}/r1",
])
def test_robot_of_key_refuses_wildcards_and_escapes(key: str) -> None:
    assert robot_of_key(PREFIX, key) is None


def test_generated_key_expressions_stay_in_the_prefix_with_only_the_planned_wildcards(
    pki: Pki,
) -> None:
    # ids that look like the generator's own separators and Zenoh's specials
    text = FLEET.replace('"r1"', '"-"').replace('"r2"', '"_x"').replace('"r3"', '"a-b"')
    cfg = parse_config(text + '\n[zenoh]\nsecurity = "tls"\nca = "c"\ncert = "c"\nkey = "k"\n'
                       'operators = ["ops"]\nrouters = ["hub"]\n')
    acl = fleet_acl(cfg)
    head = len(PREFIX.split("/"))
    ids = set(cfg.robot_ids)
    for rule in acl["rules"]:
        for ke in rule["key_exprs"]:
            assert str(zenoh.KeyExpr.autocanonize(ke)) == ke  # canonical, as Zenoh keeps it
            assert ke.startswith(PREFIX + "/"), ke
            chunks = ke.split("/")[head:]
            assert "$" not in ke and ".." not in ke and "" not in chunks
            if chunks == ["**"]:
                continue  # <prefix>/** for operators' recording and routers
            assert len(chunks) == 2, ke
            who, what = chunks
            assert who == "*" or who in ids, ke
            assert what in ("**", "state", "pose", "diag", "alive", "ping", "survey",
                            "verdict"), ke
            assert what != "**" or who in ids, ke
    assert len({r["id"] for r in acl["rules"]}) == len(acl["rules"])
    assert len({s["id"] for s in acl["subjects"]}) == len(acl["subjects"])
    zenoh.Config().insert_json5("access_control", json.dumps(acl))  # the schema Zenoh has
