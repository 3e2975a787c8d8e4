"""Tests of fleet.ops.launch.plan_links: who connects to whom, and each direction's delay.

No processes are started here; plan_links is pure.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from fleet.config import load_config, parse_config
from fleet.ops.launch import PairLink, plan_links

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def by_name(links: list[PairLink]) -> dict[str, PairLink]:
    return {p.name: p for p in links}


def test_paper_physical_pairs() -> None:
    cfg = load_config(EXAMPLES / "paper_physical.toml")
    links = plan_links(cfg)
    # 4 robots -> 6 pairs, in config order (r1 before r2 before ...)
    assert [p.name for p in links] == ["r1-r2", "r1-r3", "r1-r4", "r2-r3", "r2-r4", "r3-r4"]
    for p in links:
        a, b = p.name.split("-")
        assert (p.server, p.client) == (a, b)  # the earlier robot in config order serves
        assert not p.direct  # every pair of this graph has a link in some direction


# Directed links of paper_physical.toml (source -> target, target uses source's State):
#   r1->r2 0.077, r2->r3 0.063, r3->r4 0.068, r4->r1 0.082, r2->r1 0.082, r1->r3 0.063,
#   r4->r2 0.077.
# to_server_s delays client -> server (link client->server), to_client_s server -> client.
@pytest.mark.parametrize(
    ("name", "to_server", "to_client"),
    [
        ("r1-r2", 0.082, 0.077),  # both directions linked: r2->r1 0.082, r1->r2 0.077
        ("r1-r3", 0.063, 0.063),  # only r1->r3 (to client); r3->r1 takes its 0.063
        ("r1-r4", 0.082, 0.082),  # only r4->r1 (to server); r1->r4 takes its 0.082
        ("r2-r3", 0.063, 0.063),  # only r2->r3
        ("r2-r4", 0.077, 0.077),  # only r4->r2
        ("r3-r4", 0.068, 0.068),  # only r3->r4
    ],
)
def test_paper_physical_delays(name: str, to_server: float, to_client: float) -> None:
    p = by_name(plan_links(load_config(EXAMPLES / "paper_physical.toml")))[name]
    assert p.to_server_s == to_server
    assert p.to_client_s == to_client


SMALL = """
[[robots]]
id = "b"
start = [1.0, 1.0]
[[robots]]
id = "a"
start = [2.0, 1.0]
[[robots]]
id = "c"
start = [3.0, 1.0]

[[links]]
from = "a"
to = "b"
delay = 0.02
both_ways = true

[[links]]
from = "c"
to = "a"
delay = 0.0
"""


def test_unlinked_pair_is_direct_and_order_is_config_order() -> None:
    links = by_name(plan_links(parse_config(SMALL)))
    # config order b, a, c (not alphabetical): pairs b-a, b-c, a-c
    assert set(links) == {"b-a", "b-c", "a-c"}
    ba = links["b-a"]
    assert (ba.server, ba.client, ba.direct) == ("b", "a", False)
    assert (ba.to_server_s, ba.to_client_s) == (0.02, 0.02)  # both_ways: same each way
    # b and c share no link: a direct connection, no delay either way
    assert links["b-c"] == PairLink("b-c", "b", "c", 0.0, 0.0, True)
    # c -> a with delay 0: still a link (through a proxy), zero delay both ways
    assert links["a-c"] == PairLink("a-c", "a", "c", 0.0, 0.0, False)


def test_one_way_link_delay_mirrored() -> None:
    cfg = parse_config(
        """
[[robots]]
id = "r1"
start = [1.0, 1.0]
[[robots]]
id = "r2"
start = [2.0, 1.0]
[[links]]
from = "r2"
to = "r1"
delay = 0.125
"""
    )
    # r2 -> r1 is client -> server: to_server 0.125; the unused direction mirrors it
    assert plan_links(cfg) == [PairLink("r1-r2", "r1", "r2", 0.125, 0.125, False)]


def test_single_robot_has_no_pairs() -> None:
    cfg = parse_config('[[robots]]\nid = "solo"\nstart = [1.0, 1.0]\n')
    assert plan_links(cfg) == []
