"""Tests of fleet.config.write: the TOML written for a config loads back to an equal
config, and the same config always gives the same bytes."""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, reject, settings
from hypothesis import strategies as st

from fleet.config import (
    Anchor,
    FleetConfig,
    FleetSection,
    Gains,
    Link,
    Robot,
    UwbSection,
    ZenohSection,
    load_config,
    parse_config,
    to_toml,
)

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = sorted([*ROOT.glob("examples/*.toml"), *ROOT.glob("fleet/examples/*.toml")])

MINIMAL = """\
[[robots]]
id = "r1"
[[robots]]
id = "r2"

[[links]]
from = "r1"
to = "r2"
"""


def assert_round_trip(cfg: FleetConfig, source: str) -> None:
    text = to_toml(cfg)
    back = parse_config(text, source)
    assert back == cfg
    assert to_toml(back) == text  # byte-stable: writing what was read gives the same bytes
    assert to_toml(cfg) == text


AWKWARD_STRINGS = [
    "sim",
    "/dev/ttyUSB0",
    'socket://h:1?q="x"',
    "C:\\ports\\COM3",
    "ümlaut ✓",
    "a\tb\x7f",
]
# within the positions' range (±1000 m), with long and tiny reprs
AWKWARD_FLOATS = [0.0, -0.0, 0.1, 1e-300, 5e-324, 999.9999999999999, -123.456789, -2.5, 1 / 3]


def random_config(rng: random.Random) -> FleetConfig:
    n = rng.randint(1, 6)
    ids = rng.sample(["r1", "r2", "bot_3", "x-4", "a", "zz9", "robot-long_name-12345678"], n)
    robots = tuple(
        Robot(
            id=rid,
            offset=(rng.choice(AWKWARD_FLOATS), rng.uniform(-5, 5)),
            start=(rng.uniform(-5, 5), rng.choice(AWKWARD_FLOATS)),
            start_vel=(rng.uniform(-1, 1), 0.0),
            motor=rng.choice(AWKWARD_STRINGS),
            uwb=rng.choice(AWKWARD_STRINGS),
        )
        for rid in ids
    )
    pairs = [(a, b) for a in ids for b in ids if a != b]
    rng.shuffle(pairs)
    used: set[tuple[str, str]] = set()
    links = []
    for a, b in pairs[: rng.randint(0, len(pairs))]:
        both = rng.random() < 0.3 and (b, a) not in used
        if (a, b) in used:
            continue
        used.add((a, b))
        if both:
            used.add((b, a))
        links.append(
            Link(
                from_=a,
                to=b,
                weight=rng.choice([1.0, 0.5, 2.0, rng.uniform(0.01, 10)]),
                delay=rng.choice([0.0, 0.077, 1e-9, rng.uniform(0, 2)]),
                both_ways=both,
            )
        )
    bound = rng.uniform(1.0, 5.0)
    return FleetConfig(
        fleet=FleetSection(
            name=rng.choice(["lab", "yard-2", "f_1"]),
            prefix=rng.choice([None, "site/a", "Fleet_X/b-2/c"]),
            rate_hz=rng.choice([50.0, 100.0, 1000.0, rng.uniform(1.0, 999)]),
            noise_bound=bound,
            noise_floor=rng.uniform(0.01, bound),
            self_delay=rng.choice(["matched", "none"]),
        ),
        gains=Gains(k1=rng.uniform(0.01, 5), k2=rng.uniform(0.01, 5)),
        robots=robots,
        links=tuple(links),
        uwb=UwbSection(
            anchors=tuple(
                Anchor(id=rng.choice(AWKWARD_STRINGS) + str(i), pos=(i, rng.uniform(0, 9), 2.5))
                for i in range(rng.randint(3, 6))
            )
        ),
        zenoh=ZenohSection(
            mode=rng.choice(["peer", "client", "router"]),
            connect=tuple(rng.sample(["tcp/127.0.0.1:7447", "udp/[::1]:7000", "tcp/h:1"], 2)),
            listen=rng.choice([(), ("tcp/0.0.0.0:0",)]),
        ),
    )


@pytest.mark.parametrize("seed", range(25))
def test_to_toml_round_trips_generated_configs(seed: int) -> None:
    cfg = random_config(random.Random(seed))
    text = to_toml(cfg)
    back = parse_config(text, f"seed{seed}.toml")
    assert back == cfg
    assert to_toml(back) == text


def test_to_toml_of_minimal_config_lists_every_key() -> None:
    text = to_toml(parse_config(MINIMAL))
    for key in ("rate_hz", "noise_floor", "self_delay", "k2", "start_vel", "both_ways", "a4"):
        assert key in text
    assert "prefix" not in text


def test_to_toml_leaves_out_absent_values_and_keeps_the_others() -> None:
    text = MINIMAL + (
        '\n[uwb]\nanchors = [{id = "a1", pos = [0, 0, 2], address = 0x1C4F},\n'
        '  {id = "a2", pos = [4, 0, 2]}, {id = "a3", pos = [4, 5, 2]}]\n'
        "\n[safety]\nroom = [[0, 0], [4, 5]]\n"
    )
    cfg = parse_config(text)
    written = to_toml(cfg)
    assert written.count("address = ") == 1  # a2 and a3 have none, and none is written
    assert "room = " in written and "prefix" not in written and "ca = " not in written
    assert_round_trip(cfg, "anchors.toml")


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_example_file_round_trips(path: Path) -> None:
    assert_round_trip(load_config(path), str(path))


def test_the_examples_are_there() -> None:
    assert {p.name for p in EXAMPLES} >= {"paper_exp1.toml", "paper_physical.toml"}
    assert any(p.parent.name == "examples" and p.parent.parent.name == "fleet" for p in EXAMPLES)


# -- any valid config (hypothesis) ----------------------------------------------------------

# Every character but surrogates, which no TOML text can hold.
TEXT = st.text(st.characters(exclude_categories=("Cs",)), min_size=1, max_size=12)
IDS = st.from_regex(r"[a-z0-9_-]{1,32}", fullmatch=True)
POSITIVE = st.floats(min_value=0.0, exclude_min=True, allow_infinity=False)
NON_NEGATIVE = st.floats(min_value=0.0, allow_infinity=False)
PATH_TEXT = st.text(
    st.characters(exclude_categories=("Cs",), exclude_characters="{}\0"), min_size=1
).filter(str.strip)


def bounded(high: float) -> st.SearchStrategy[float]:
    return st.floats(min_value=0.0, max_value=high, exclude_min=True)


def between(low: float, high: float) -> st.SearchStrategy[float]:
    return st.floats(min_value=low, max_value=high)


# the models' physical ranges (fleet.config.model: GAIN_MAX, COORD_MAX_M, ...)
COORD = between(-1000.0, 1000.0)
GAIN = bounded(1000.0)


def vec(n: int, coord: st.SearchStrategy[float] = COORD) -> st.SearchStrategy[tuple[float, ...]]:
    return st.tuples(*[coord] * n)


@st.composite
def fleet_sections(draw: st.DrawFn) -> dict[str, Any]:
    floor, bound = sorted((draw(bounded(100.0)), draw(bounded(100.0))))
    return {
        "name": draw(IDS),
        "prefix": draw(st.none() | st.sampled_from(["site/a", "Fleet_X/b-2/c", "p"])),
        "rate_hz": draw(between(1.0, 1000.0)),
        "noise_bound": bound,
        "noise_floor": floor,
        "self_delay": draw(st.sampled_from(["matched", "none"])),
    }


@st.composite
def links_between(draw: st.DrawFn, ids: list[str]) -> list[dict[str, Any]]:
    pairs = [(a, b) for a in ids for b in ids if a != b]
    chosen = draw(st.lists(st.sampled_from(pairs), unique=True, max_size=8)) if pairs else []
    used: set[tuple[str, str]] = set()
    out = []
    for a, b in chosen:
        if (a, b) in used:
            continue
        both = draw(st.booleans()) and (b, a) not in used
        used.update([(a, b), (b, a)] if both else [(a, b)])
        out.append(
            {
                "from": a,
                "to": b,
                "weight": draw(GAIN),
                "delay": draw(between(0.0, 10.0)),
                "both_ways": both,
            }
        )
    return out


@st.composite
def zenoh_sections(draw: st.DrawFn) -> dict[str, Any]:
    security = draw(st.sampled_from(["none", "tls", "usrpwd"]))
    proto = (
        st.sampled_from(["tls", "quic"])
        if security == "tls"
        else st.from_regex(r"[a-z][a-z0-9-]{0,5}", fullmatch=True)
    )
    endpoint = st.builds(lambda p, a: f"{p}/{a}", proto, TEXT)
    names = draw(st.lists(IDS, unique=True, max_size=4))
    split = draw(st.integers(0, len(names)))
    section: dict[str, Any] = {
        "mode": draw(st.sampled_from(["peer", "client", "router"])),
        "connect": draw(st.lists(endpoint, max_size=3)),
        "listen": draw(st.lists(endpoint, max_size=2)),
        "security": security,
        "acl": security != "none" and draw(st.booleans()),
        "operators": names[:split],
        "routers": names[split:],
    }
    with_id = st.builds(lambda a, b: f"{a}{{id}}{b}", PATH_TEXT, st.just("") | PATH_TEXT)
    if security == "tls":
        section |= {"ca": draw(PATH_TEXT), "cert": draw(with_id), "key": draw(with_id)}
    elif security == "usrpwd":
        section["password_file"] = draw(with_id)
        if draw(st.booleans()):
            section["dictionary"] = draw(PATH_TEXT)
    return section


@st.composite
def safety_sections(draw: st.DrawFn) -> dict[str, Any]:
    section: dict[str, Any] = {
        "max_speed": draw(bounded(1.2)),
        "max_accel": draw(POSITIVE),
        "neighbour_stale_s": draw(POSITIVE),
        "uwb_stale_s": draw(POSITIVE),
        "motor_stale_s": draw(POSITIVE),
        "min_separation": draw(NON_NEGATIVE),
        "fence_margin": draw(st.floats(min_value=0.0, max_value=1.0)),
        "start_together": draw(st.booleans()),
        "arming": draw(st.sampled_from(["strict", "warn", "off"])),
    }
    if draw(st.booleans()):
        x0, y0 = draw(st.floats(-100, 100)), draw(st.floats(-100, 100))
        section["room"] = ((x0, y0), (x0 + draw(st.floats(2.5, 50)), y0 + draw(st.floats(2.5, 50))))
    return section


@st.composite
def configs(draw: st.DrawFn) -> FleetConfig:
    ids = draw(st.lists(IDS, min_size=1, max_size=5, unique=True))
    robots = [
        {
            "id": rid,
            "offset": draw(vec(2)),
            "start": draw(vec(2)),
            "start_vel": draw(vec(2, between(-10.0, 10.0))),
            "motor": draw(TEXT.filter(str.strip)),
            "uwb": draw(st.just("sim") | TEXT.filter(str.strip)),
        }
        for rid in ids
    ]
    anchor_ids = draw(st.lists(TEXT.filter(str.strip), min_size=3, max_size=6, unique=True))
    addresses = draw(
        st.lists(
            st.integers(0, 0xFFFF), min_size=len(anchor_ids), max_size=len(anchor_ids), unique=True
        )
    )
    anchors = []
    for aid, address in zip(anchor_ids, addresses, strict=True):
        anchor: dict[str, Any] = {"id": aid, "pos": draw(vec(3))}
        if draw(st.booleans()):
            anchor["address"] = address
        anchors.append(anchor)
    data = {
        "fleet": draw(fleet_sections()),
        "gains": {"k1": draw(GAIN), "k2": draw(GAIN)},
        "robots": robots,
        "links": draw(links_between(ids)),
        "uwb": {"anchors": anchors},
        "zenoh": draw(zenoh_sections()),
        "safety": draw(safety_sections()),
        "survey": {
            "delay_estimate": draw(st.sampled_from(["rtt", "half_rtt", "clock"])),
            "samples": draw(st.integers(1, 1000)),
            "rate_hz": draw(between(1.0, 200.0)),
        },
    }
    try:
        return FleetConfig.model_validate(data)
    except ValueError:
        # the one thing drawn without regard to the rest: anchors whose footprint the
        # fence margin leaves empty (when no room is given)
        reject()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(configs())
def test_any_valid_config_round_trips(cfg: FleetConfig) -> None:
    assert_round_trip(cfg, "drawn.toml")
