"""Tests of fleet.config: the fleet.toml models, their checks and the errors of loading."""

from __future__ import annotations

import os
from pathlib import Path

import pydantic
import pytest

from fleet.config import (
    DirectedLink,
    FleetSection,
    Gains,
    Link,
    UwbSection,
    ZenohSection,
    config_from_dict,
    load_config,
    parse_config,
    to_toml,
)
from fleet.errors import ConfigError, FleetError

# Verbatim from DESIGN.md, section "fleet.toml".
DESIGN_EXAMPLE = """\
[fleet]
name = "lab"
rate_hz = 50           # controller rate
noise_bound = 2.0      # zeta: the noise's maximum amplitude (Theorems 1-2)
noise_floor = 1.0      # smallest coupling gain zeta considered (nominal gain, no noise);
                       # verdicts hold for every constant zeta in [noise_floor, noise_bound]
self_delay = "matched" # or "none": see the consensus law below

[gains]
k1 = 1.0
k2 = 1.4

[[robots]]
id = "r1"
offset = [0.0, 0.0]    # formation parameter F_p (m)
start = [0.83, 2.20]   # initial position in the emulator / simulator
start_vel = [0.0, 0.0]
motor = "sim"          # a serial device or pyserial URL; "sim" = emulator
uwb = "sim"

[[links]]              # r2 uses r1's state: a_(r2,r1) = weight
from = "r1"
to = "r2"
weight = 1.0
delay = 0.077          # seconds; used by sim/analysis/netem, measured by fleet ping
both_ways = false      # true adds the reverse link with the same weight and delay

[uwb]                  # anchors of the UWB system (default: corners of a 4 m x 5 m room)
anchors = [{id = "a1", pos = [0.0, 0.0, 2.0]}, {id = "a2", pos = [4.0, 0.0, 2.0]},
           {id = "a3", pos = [4.0, 5.0, 2.0]}, {id = "a4", pos = [0.0, 5.0, 2.0]}]

[zenoh]                # how agents and tools join; empty lists = the embedded defaults
mode = "peer"
connect = []
listen = []
"""

# The DESIGN.md example names r2 in its link but lists only r1; a file needs both.
DESIGN_FILE = DESIGN_EXAMPLE.replace(
    "[[links]]", '[[robots]]\nid = "r2"\nstart = [1.5, 0.5]\n\n[[links]]', 1
)

FOUR = """\
[[robots]]
id = "r1"
[[robots]]
id = "r2"
[[robots]]
id = "r3"
[[robots]]
id = "r4"
"""

MINIMAL = """\
[[robots]]
id = "r1"
[[robots]]
id = "r2"

[[links]]
from = "r1"
to = "r2"
"""


def write(tmp_path: Path, text: str, name: str = "fleet.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def load_error(tmp_path: Path, text: str) -> tuple[Path, ConfigError]:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    return path, info.value


def link(a: str, b: str, extra: str = "") -> str:
    return f'\n[[links]]\nfrom = "{a}"\nto = "{b}"\n{extra}\n'


# -- accepted files -------------------------------------------------------------------


def test_design_example_loads_and_round_trips(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, DESIGN_FILE))
    assert cfg.fleet == FleetSection()
    assert cfg.fleet.rate_hz == 50.0 and isinstance(cfg.fleet.rate_hz, float)
    assert cfg.gains == Gains(k1=1.0, k2=1.4)
    assert cfg.robot_ids == ("r1", "r2")
    assert cfg.robots[0].start == (0.83, 2.20)
    assert cfg.links == (Link(from_="r1", to="r2", weight=1.0, delay=0.077),)
    assert cfg.uwb == UwbSection()
    assert cfg.zenoh == ZenohSection(mode="peer")
    assert cfg.key_prefix == "fleet/lab"
    assert parse_config(to_toml(cfg)) == cfg
    again = load_config(write(tmp_path, to_toml(cfg), "again.toml"))
    assert again == cfg


def test_design_example_as_printed_names_the_missing_robot() -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(DESIGN_EXAMPLE, "design.toml")
    assert str(info.value).startswith("design.toml: links[0].to: unknown robot id 'r2'")
    assert "the robots are r1" in str(info.value)


def test_minimal_file_gets_every_default(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, MINIMAL))
    assert cfg.fleet == FleetSection(
        name="lab", prefix=None, rate_hz=50.0, noise_bound=2.0, noise_floor=1.0
    )
    assert cfg.fleet.self_delay == "matched"
    assert (cfg.gains.k1, cfg.gains.k2) == (1.0, 1.4)
    r1 = cfg.robots[0]
    assert (r1.offset, r1.start, r1.start_vel, r1.motor, r1.uwb) == (
        (0.0, 0.0),
        (0.0, 0.0),
        (0.0, 0.0),
        "sim",
        "sim",
    )
    assert cfg.links[0] == Link(from_="r1", to="r2", weight=1.0, delay=0.0, both_ways=False)
    assert [(a.id, a.pos) for a in cfg.uwb.anchors] == [
        ("a1", (0.0, 0.0, 2.0)),
        ("a2", (4.0, 0.0, 2.0)),
        ("a3", (4.0, 5.0, 2.0)),
        ("a4", (0.0, 5.0, 2.0)),
    ]
    assert cfg.zenoh == ZenohSection(mode="peer", connect=(), listen=())
    assert cfg.index == {"r1": 0, "r2": 1}


def test_robots_alone_is_enough() -> None:
    cfg = parse_config('[[robots]]\nid = "solo"\n')
    assert cfg.links == () and cfg.directed_links() == ()


def test_prefix_and_key_prefix() -> None:
    cfg = parse_config('[fleet]\nname = "yard-2"\n' + MINIMAL)
    assert cfg.key_prefix == "fleet/yard-2"
    cfg = parse_config('[fleet]\nprefix = "site_A/fleet-7"\n' + MINIMAL)
    assert cfg.key_prefix == cfg.fleet.key_prefix == "site_A/fleet-7"


def test_models_are_frozen_and_link_accepts_both_spellings() -> None:
    cfg = parse_config(MINIMAL)
    with pytest.raises(pydantic.ValidationError):
        cfg.gains.k1 = 3.0
    assert Link(from_="a", to="b") == Link.model_validate({"from": "a", "to": "b"})


def test_directed_links_expands_both_ways() -> None:
    cfg = parse_config(
        FOUR
        + link("r1", "r2", "weight = 2.5\ndelay = 0.1\nboth_ways = true")
        + link("r3", "r2", "delay = 0.3")
        + link("r4", "r3", "both_ways = true")
    )
    assert cfg.directed_links() == (
        DirectedLink("r1", "r2", 2.5, 0.1),
        DirectedLink("r2", "r1", 2.5, 0.1),
        DirectedLink("r3", "r2", 1.0, 0.3),
        DirectedLink("r4", "r3", 1.0, 0.0),
        DirectedLink("r3", "r4", 1.0, 0.0),
    )


def test_scaled_delays_and_with_gains() -> None:
    cfg = parse_config(FOUR + link("r1", "r2", "delay = 0.1") + link("r2", "r3", "delay = 0.25"))
    doubled = cfg.scaled_delays(2.0)
    assert [lk.delay for lk in doubled.links] == [0.2, 0.5]
    assert [lk.delay for lk in cfg.links] == [0.1, 0.25]  # the original is untouched
    assert doubled.robots == cfg.robots and doubled.gains == cfg.gains
    assert [lk.delay for lk in cfg.scaled_delays(0).links] == [0.0, 0.0]
    tuned = cfg.with_gains(0.5, 2)
    assert tuned.gains == Gains(k1=0.5, k2=2.0) and isinstance(tuned.gains.k2, float)
    assert tuned.links == cfg.links and cfg.gains == Gains()
    assert parse_config(to_toml(tuned)) == tuned
    with pytest.raises(ConfigError, match=r"gains\.k1: must be greater than 0"):
        cfg.with_gains(-1.0, 1.0)
    with pytest.raises(ConfigError, match=r"gains\.k2: must be a finite number"):
        cfg.with_gains(1.0, float("nan"))
    for bad in (-1.0, float("inf"), float("nan")):
        with pytest.raises(ConfigError, match="scaled_delays: s: must be a finite number >= 0"):
            cfg.scaled_delays(bad)


# -- rejected files --------------------------------------------------------------------

REJECTIONS = [
    # unknown keys at every level
    ("colour = 1\n" + MINIMAL, "colour", ["unknown key 'colour'", "fleet, gains, robots"]),
    ("[fleet]\nnmae = 'x'\n" + MINIMAL, "fleet.nmae", ["unknown key", "did you mean 'name'?"]),
    ("[gains]\nk4 = 1\n" + MINIMAL, "gains.k4", ["unknown key 'k4'", "k1, k2, k3"]),
    ("[gains]\nk3 = -0.5\n" + MINIMAL, "gains.k3", ["at least 0", "[0, 1000]"]),
    (MINIMAL + "[zenoh]\nmodes = 'peer'\n", "zenoh.modes", ["unknown key", "'mode'"]),
    (FOUR + '[[robots]]\nid = "r5"\ncolor = "red"\n', "robots[4].color", ["unknown key"]),
    (MINIMAL + "wieght = 2\n", "links[0].wieght", ["unknown key", "did you mean 'weight'?"]),
    (
        MINIMAL + '[uwb]\nanchors = [{id = "a", pos = [0, 0, 0], x = 1}]\n',
        "uwb.anchors[0].x",
        ["unknown key 'x'", "id, pos"],
    ),
    # robot ids
    (FOUR + link("r1", "r9"), "links[0].to", ["unknown robot id 'r9'", "r1, r2, r3, r4"]),
    (FOUR + link("r2", "r3") + link("rr1", "r3"), "links[1].from", ["unknown robot id 'rr1'"]),
    (FOUR + '[[robots]]\nid = "r2"\n', "robots[4].id", ["duplicate robot id 'r2'", "robots[1]"]),
    ('[[robots]]\nid = "R1"\n', "robots[0].id", ["'R1'", "lowercase", "'r1'"]),
    ('[[robots]]\nid = "' + "a" * 33 + '"\n', "robots[0].id", ["33 characters", "at most 32"]),
    ('[[robots]]\nid = "r*"\n', "robots[0].id", ["'r*'", "'*'"]),
    ('[[robots]]\nid = "r/1"\n', "robots[0].id", ["'/'", "key expressions"]),
    ('[[robots]]\nid = ""\n', "robots[0].id", ["must not be empty"]),
    ("[[robots]]\nid = 7\n", "robots[0].id", ["expected a string", "integer 7"]),
    ("[[robots]]\nstart = [1, 2]\n", "robots[0].id", ["required key 'id' is missing"]),
    ("[fleet]\nname = 'lab'\n", "robots", ["missing", "[[robots]]"]),
    ("robots = []\n", "robots", ["no robots", "[[robots]]"]),
    ('[fleet]\nname = "Lab"\n' + MINIMAL, "fleet.name", ["fleet name 'Lab'"]),
    # links
    (MINIMAL + "weight = -1.0\n", "links[0].weight", ["greater than 0"]),
    (MINIMAL + "weight = 0\n", "links[0].weight", ["must be greater than 0, got 0"]),
    (MINIMAL + "delay = -0.01\n", "links[0].delay", ["must be at least 0", "-0.01"]),
    (MINIMAL + "delay = nan\n", "links[0].delay", ["finite number", "nan"]),
    (MINIMAL + "delay = inf\n", "links[0].delay", ["finite number", "inf"]),
    (MINIMAL + "weight = -inf\n", "links[0].weight", ["finite number", "-inf"]),
    (MINIMAL + 'delay = "0.1"\n', "links[0].delay", ["expected a number", "string"]),
    (MINIMAL + "both_ways = 1\n", "links[0].both_ways", ["expected true or false"]),
    (FOUR + link("r3", "r3"), "links[0].to", ["'r3' to itself"]),
    (
        FOUR + link("r1", "r2") + link("r3", "r4") + link("r1", "r2"),
        "links[2]",
        ["duplicate link r1 -> r2", "also links[0]"],
    ),
    (
        FOUR + link("r1", "r2", "both_ways = true") + link("r2", "r1"),
        "links[1]",
        ["duplicate link r2 -> r1", "links[0] with both_ways = true"],
    ),
    (
        FOUR + link("r2", "r1") + link("r1", "r2", "both_ways = true"),
        "links[1]",
        ["duplicate link r2 -> r1", "also links[0]"],
    ),
    (MINIMAL.replace('to = "r2"', ""), "links[0].to", ["required key 'to' is missing"]),
    # gains and the fleet section
    ("[gains]\nk1 = -1.0\n" + MINIMAL, "gains.k1", ["must be greater than 0, got -1.0"]),
    ("[gains]\nk2 = 0\n" + MINIMAL, "gains.k2", ["greater than 0"]),
    ("[gains]\nk1 = nan\n" + MINIMAL, "gains.k1", ["finite number, got nan"]),
    ("[gains]\nk2 = inf\n" + MINIMAL, "gains.k2", ["finite number, got inf"]),
    ("[gains]\nk1 = true\n" + MINIMAL, "gains.k1", ["expected a number", "boolean"]),
    (
        "[fleet]\nnoise_bound = 1.5\nnoise_floor = 2.5\n" + MINIMAL,
        "fleet.noise_floor",
        ["noise_floor (2.5)", "noise_bound (1.5)"],
    ),
    ("[fleet]\nnoise_floor = 0\n" + MINIMAL, "fleet.noise_floor", ["greater than 0"]),
    ("[fleet]\nrate_hz = 0\n" + MINIMAL, "fleet.rate_hz", ["at least 1", "[1, 1000] Hz"]),
    ("[fleet]\nrate_hz = 5000\n" + MINIMAL, "fleet.rate_hz", ["at most 1000, got 5000"]),
    ("[fleet]\nrate_hz = nan\n" + MINIMAL, "fleet.rate_hz", ["finite number"]),
    ("[fleet]\nself_delay = 'fresh'\n" + MINIMAL, "fleet.self_delay", ["'matched' or 'none'"]),
    ("[[fleet]]\nname = 'x'\n" + MINIMAL, "fleet", ["expected a table", "array"]),
    ('[fleet]\nprefix = "a/*"\n' + MINIMAL, "fleet.prefix", ["'*'"]),
    ('[fleet]\nprefix = "a/$b"\n' + MINIMAL, "fleet.prefix", ["'$'"]),
    ('[fleet]\nprefix = "a?"\n' + MINIMAL, "fleet.prefix", ["'?'"]),
    ('[fleet]\nprefix = "a/#"\n' + MINIMAL, "fleet.prefix", ["'#'"]),
    ('[fleet]\nprefix = "a//b"\n' + MINIMAL, "fleet.prefix", ["empty chunk"]),
    ('[fleet]\nprefix = "/a/b"\n' + MINIMAL, "fleet.prefix", ["start or end with '/'"]),
    ('[fleet]\nprefix = "a/b/"\n' + MINIMAL, "fleet.prefix", ["start or end with '/'"]),
    ('[fleet]\nprefix = "a b"\n' + MINIMAL, "fleet.prefix", ["' '"]),
    ('[fleet]\nprefix = ""\n' + MINIMAL, "fleet.prefix", ["must not be empty"]),
    # robot vectors and devices
    (MINIMAL + "[[robots]]\nid = 'r3'\noffset = [1.0]\n", "robots[2].offset", ["[x, y]"]),
    ("[[robots]]\nid = 'r1'\nstart = [0.0, nan]\n", "robots[0].start[1]", ["finite"]),
    ("[[robots]]\nid = 'r1'\nstart_vel = [inf, 0]\n", "robots[0].start_vel[0]", ["finite"]),
    ("[[robots]]\nid = 'r1'\nmotor = ''\n", "robots[0].motor", ["must not be empty"]),
    # uwb and zenoh
    (
        MINIMAL + '[uwb]\nanchors = [{id = "a", pos = [0, 0, 2]}, {id = "b", pos = [1, 0, 2]}]\n',
        "uwb.anchors",
        ["2 anchor(s)", "at least 3"],
    ),
    (
        MINIMAL
        + '[uwb]\nanchors = [{id = "a", pos = [0, 0, 2]}, {id = "b", pos = [1, 0, 2]},'
        + ' {id = "a", pos = [1, 1, 2]}]\n',
        "uwb.anchors[2].id",
        ["duplicate anchor id 'a'", "uwb.anchors[0]"],
    ),
    (
        MINIMAL + '[uwb]\nanchors = [{id = "a", pos = [0, 0]}]\n',
        "uwb.anchors[0].pos",
        ["[x, y, z]"],
    ),
    (
        MINIMAL + '[uwb]\nanchors = [{id = "a", pos = [0, 0, nan]}]\n',
        "uwb.anchors[0].pos[2]",
        ["finite"],
    ),
    (MINIMAL + "[zenoh]\nmode = 'server'\n", "zenoh.mode", ["'peer', 'client' or 'router'"]),
    (MINIMAL + "[zenoh]\nconnect = 'tcp/h:1'\n", "zenoh.connect", ["expected an array"]),
    (
        MINIMAL + "[zenoh]\nlisten = ['tcp/0.0.0.0:7447', 'localhost']\n",
        "zenoh.listen[1]",
        ["not a Zenoh endpoint", "tcp/127.0.0.1:7447"],
    ),
    # safety
    (MINIMAL + "[safety]\nmax_speed = 3.0\n", "safety.max_speed", ["1.2"]),
    (MINIMAL + "[safety]\nmin_separation = -0.1\n", "safety.min_separation", ["0"]),
    (MINIMAL + "[safety]\nbrake = 1.0\n", "safety.brake", []),
    (MINIMAL + "[safety]\nstart_together = 1\n", "safety.start_together", []),
    (MINIMAL + "[safety]\nroom = [[2, 0], [1, 5]]\n", "safety.room", ["is empty"]),
    (
        MINIMAL + "[safety]\nroom = [[0, 0], [1, 5]]\nfence_margin = 0.5\n",
        "safety.fence_margin",
        ["leaves nothing of the [safety] room", "fence_margin smaller"],
    ),
    (
        MINIMAL
        + '[uwb]\nanchors = [{id = "a", pos = [0, 0, 2]}, {id = "b", pos = [0, 3, 2]},'
        + ' {id = "c", pos = [0, 5, 2]}]\n',
        "safety.fence_margin",
        ["anchors' footprint", "give [safety] room"],
    ),
]


@pytest.mark.parametrize(("text", "key", "parts"), REJECTIONS)
def test_rejections_name_file_key_and_reason(
    tmp_path: Path, text: str, key: str, parts: list[str]
) -> None:
    path, err = load_error(tmp_path, text)
    message = str(err)
    assert (err.source, err.key) == (str(path), key), message
    assert message.startswith(f"{path}: {key}: "), message
    for part in parts:
        assert part in message, message
    assert "\n" not in message and "pydantic" not in message, message
    assert isinstance(err, FleetError)


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(info.value).startswith(f"{path}: no such file")
    assert (info.value.source, info.value.key) == (str(path), "")


def test_directory_instead_of_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="is a directory"):
        load_config(tmp_path)


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="needs file permissions")
def test_unreadable_file(tmp_path: Path) -> None:
    path = write(tmp_path, MINIMAL)
    path.chmod(0)
    with pytest.raises(ConfigError, match="permission denied"):
        load_config(path)


def test_toml_syntax_error_names_the_line(tmp_path: Path) -> None:
    path = write(tmp_path, '[[robots]]\nid = "r1"\nspeed 3\n', "bad.toml")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(info.value) == (
        f"{path}: line 3: TOML syntax error: "
        "Expected '=' after a key in a key/value pair (column 7)"
    )
    assert info.value.key == "line 3"


def test_toml_syntax_error_at_end_and_bad_utf8(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"^x\.toml: TOML syntax error: .*end of document"):
        parse_config("a = [1,", "x.toml")
    path = tmp_path / "latin1.toml"
    path.write_bytes(b'[[robots]]\nid = "r\xe9"\n')
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_config(path)


def test_config_from_dict() -> None:
    cfg = config_from_dict({"robots": [{"id": "a"}, {"id": "b"}]}, "api")
    assert cfg.robot_ids == ("a", "b")
    with pytest.raises(ConfigError, match=r"^api: robots\[1\]\.id: duplicate robot id 'a'"):
        config_from_dict({"robots": [{"id": "a"}, {"id": "a"}]}, "api")
    with pytest.raises(ConfigError, match="expected a table"):
        config_from_dict([1, 2], "api")  # type: ignore[arg-type]


def test_parse_config_default_source() -> None:
    with pytest.raises(ConfigError, match=r"^<string>: robots: missing"):
        parse_config("")


def test_plant_defaults_and_a_robots_override() -> None:
    from fleet.analysis.asbuilt import plants_of

    cfg = parse_config(
        """
[plant]
dead_time_s = 0.002
[[robots]]
id = "r1"
[[robots]]
id = "r2"
plant = { actuator_tau_s = 0.08, estimator = "exact" }
""",
        "plant.toml",
    )
    assert cfg.plant_of("r1").actuator_tau_s == 0.05  # the emulator's motor
    assert cfg.plant_of("r1").dead_time_s == 0.002
    assert cfg.plant_of("r2").actuator_tau_s == 0.08
    assert cfg.plant_of("r2").dead_time_s == 0.002  # not overridden: [plant]'s
    r1, r2 = plants_of(cfg)
    assert r1.estimator is not None and r2.estimator is None
    assert r2.actuator_tau_s == 0.08 and r1.rate_hz == 50.0


@pytest.mark.parametrize(
    ("text", "where"),
    [
        ("[plant]\nactuator_tau_s = -0.1", "plant.actuator_tau_s"),
        ("[plant]\nestimator = \"magic\"", "plant.estimator"),
        ("[plant]\nlag = 0.05", "plant.lag"),
    ],
)
def test_impossible_plant_values_name_the_key(text: str, where: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_config(text + '\n[[robots]]\nid = "r1"\n', "bad.toml")
    assert where in str(err.value) and "\n" not in str(err.value)
