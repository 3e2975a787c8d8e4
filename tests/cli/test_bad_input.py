"""Bad input refused at once, in one line (issue 20): values no robot could have, output
paths that cannot be written, a fleet.toml and a Zenoh config swapped; and the warnings
a valid but doubtful fleet.toml gets at load.

In-process (``fleet.cli.main.main``) with the work itself replaced by a spy, so that
"refused before any work" is checked as "the work was never called", not by the clock.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from fleet.cli.common import check_output, looks_like_fleet_toml, looks_like_zenoh_config
from fleet.cli.main import build_parser, main
from fleet.config import load_config, parse_config
from fleet.config.warnings import config_warnings
from fleet.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = sorted([*ROOT.glob("examples/*.toml"), *ROOT.glob("fleet/examples/*.toml")])

PAIR = """\
[[robots]]
id = "r1"
start = [1.0, 1.0]
[[robots]]
id = "r2"
start = [2.0, 1.5]
[[links]]
from = "r1"
to = "r2"
delay = 0.05
both_ways = true
"""
ZENOH_JSON5 = """\
// a Zenoh config, as zenohd and z_sub read with -c
{
  mode: "peer",
  connect: { endpoints: ["tcp/127.0.0.1:7447"] },
}
"""


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """``fleet ARGV`` in this process: exit status, stdout, stderr. NumPy's
    RuntimeWarnings (what k1 = 1e308 printed) are errors here."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse's usage errors
            code = int(exc.code or 0)
    got = capsys.readouterr()
    return code, got.out, got.err


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "internal error" not in lines[0] and "Traceback" not in err, err
    return lines[0]


@pytest.fixture
def no_work(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[str]]:
    """The simulator, the demo, the analysis and the recorder replaced by spies that
    note their call; the list stays empty when a command refused before any work."""
    import fleet.analysis.analyze
    import fleet.analysis.sim
    import fleet.ops.demo
    import fleet.recording.recorder

    called: list[str] = []

    def spy(name: str) -> Any:
        def fake(*args: Any, **kwargs: Any) -> Any:
            called.append(name)
            raise AssertionError(f"{name} ran")

        return fake

    monkeypatch.setattr(fleet.analysis.sim, "simulate", spy("simulate"))
    monkeypatch.setattr(fleet.analysis.analyze, "analyze", spy("analyze"))
    monkeypatch.setattr(fleet.ops.demo, "run_demo", spy("run_demo"))
    monkeypatch.setattr(fleet.recording.recorder, "Recorder", spy("Recorder"))
    yield called


def write(tmp_path: Path, text: str, name: str = "fleet.toml") -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


# -- values no robot could have -------------------------------------------------------

# (the file, the key named, the range named): each was once an overflow, a hang, a
# RuntimeWarning or "about 4.5 GB" deep inside a command
OUT_OF_RANGE = [
    ("[gains]\nk1 = 1e308\n" + PAIR, "gains.k1", "(0, 1000] 1/s²"),
    ("[gains]\nk2 = 5000\n" + PAIR, "gains.k2", "(0, 1000] 1/s"),
    (PAIR.replace("delay = 0.05", "delay = 1e300"), "links[0].delay", "[0, 10] s"),
    (PAIR.replace("delay = 0.05", "delay = 1e5"), "links[0].delay", "[0, 10] s"),
    (PAIR.replace("delay = 0.05", "delay = 0.05\nweight = 1e6"), "links[0].weight",
     "(0, 1000]"),
    ("[fleet]\nrate_hz = 1e-300\n" + PAIR, "fleet.rate_hz", "[1, 1000] Hz"),
    ("[fleet]\nnoise_bound = 1e9\n" + PAIR, "fleet.noise_bound", "(0, 100]"),
    (PAIR.replace("start = [2.0, 1.5]", "start = [2.0, 1.5e6]"), "robots[1].start[1]",
     "[-1000, 1000] m"),
    (PAIR.replace("start = [1.0, 1.0]", "start = [1.0, 1.0]\noffset = [-5000, 0]"),
     "robots[0].offset[0]", "[-1000, 1000] m"),
    (PAIR.replace("start = [1.0, 1.0]", "start = [1.0, 1.0]\nstart_vel = [0, 300]"),
     "robots[0].start_vel[1]", "[-10, 10] m/s"),
    ("[safety]\nroom = [[0, 0], [4, 5e4]]\n" + PAIR, "safety.room[1][1]", "[-1000, 1000] m"),
    ('[uwb]\nanchors = [{id = "a", pos = [0, 0, 2]}, {id = "b", pos = [4, 0, 2]}, '
     '{id = "c", pos = [4, 5, 2e9]}]\n' + PAIR, "uwb.anchors[2].pos[2]", "[-1000, 1000] m"),
    ("[survey]\nrate_hz = 0.001\n" + PAIR, "survey.rate_hz", "[1, 200] Hz"),
]


@pytest.mark.parametrize("command", [["analyze"], ["sim", "--duration", "1"], ["demo"]])
@pytest.mark.parametrize(("text", "key", "allowed"), OUT_OF_RANGE)
def test_a_value_no_robot_could_have_is_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], no_work: list[str],
    command: list[str], text: str, key: str, allowed: str,
) -> None:
    path = write(tmp_path, text)
    code, out, err = run([*command, "--config", path], capsys)
    line = one_line(err)
    assert code == 2, err
    assert line.startswith(f"fleet {command[0]}: {path}: {key}: "), line
    assert f"(allowed: {allowed})" in line, line
    assert out == "" and no_work == []


def test_the_ends_of_each_range_are_allowed() -> None:
    cfg = parse_config(
        "[fleet]\nrate_hz = 1\nnoise_bound = 100\nnoise_floor = 100\n"
        "[gains]\nk1 = 1000\nk2 = 1000\n[survey]\nrate_hz = 1\n"
        + PAIR.replace("delay = 0.05", "delay = 10\nweight = 1000")
        .replace("start = [1.0, 1.0]", "start = [-1000, 1000]\noffset = [1000, -1000]\n"
                 "start_vel = [10, -10]"),
        "ends.toml",
    )
    assert cfg.gains.k1 == 1000 and cfg.links[0].delay == 10 and cfg.fleet.rate_hz == 1


def test_the_gain_search_may_step_past_the_files_ceiling() -> None:
    # fleet analyze --suggest searches up to 4x around the gains: a candidate above
    # 1000 is judged, not refused (a file with it would be)
    cfg = parse_config("[gains]\nk1 = 400\nk2 = 300\n" + PAIR)
    assert cfg.with_gains(1600.0, 1200.0).gains.k1 == 1600.0
    with pytest.raises(ConfigError, match=r"gains\.k1: must be greater than 0"):
        cfg.with_gains(0.0, 1.0)


# -- unwritable outputs, refused before any work -----------------------------------


def unwritable(tmp_path: Path) -> list[tuple[str, str]]:
    """Paths no command can write, each with what the message says."""
    (tmp_path / "afile").write_text("a file, not a directory")
    out = [
        (str(tmp_path / "missing" / "dir" / "x"), "does not exist"),
        (str(tmp_path / "afile" / "x"), "is a file, not a directory"),
    ]
    if Path("/proc/self").exists():
        out.append(("/proc/x", "no files can be made there"))
    return out


def test_sim_plot_into_a_missing_directory_is_refused_before_simulating(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], no_work: list[str]
) -> None:
    cfg = write(tmp_path, PAIR)
    for target, why in unwritable(tmp_path):
        png = target + ".png"
        code, out, err = run(["sim", "--config", cfg, "--plot", png], capsys)
        line = one_line(err)
        assert code == 2 and line.startswith(f"fleet sim: --plot: {png}: ") and why in line
        assert out == ""
    code, _, err = run(["sim", "--config", cfg, "--plot", str(tmp_path)], capsys)
    assert code == 2 and "is a directory" in one_line(err)
    assert no_work == []  # no simulation ran


def test_demo_out_that_cannot_be_made_is_refused_before_the_launch(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], no_work: list[str]
) -> None:
    # the demo makes its directory with the parents (runs/<date-time> by default), so
    # only a directory that cannot be made at all is refused
    for target, why in unwritable(tmp_path)[1:]:
        code, _, err = run(["demo", "--out", target], capsys)
        line = one_line(err)
        assert code == 2 and line.startswith(f"fleet demo: --out: {target}: ") and why in line
    code, _, err = run(["demo", "--out", str(tmp_path / "afile")], capsys)
    assert code == 2 and "not a directory" in one_line(err)
    assert no_work == []  # no emulator, no agent
    code, _, err = run(["demo", "--out", str(tmp_path / "missing" / "dir")], capsys)
    assert no_work == ["run_demo"]  # the spy's AssertionError: the launch was reached


def test_record_output_that_cannot_be_written_is_refused_before_joining(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], no_work: list[str]
) -> None:
    cfg = write(tmp_path, PAIR)
    for target, why in unwritable(tmp_path):
        mcap = target + ".mcap"
        code, _, err = run(["record", "--config", cfg, "-o", mcap, "--duration", "1",
                              "--no-multicast-scouting"], capsys)
        line = one_line(err)
        assert code == 2 and line.startswith(f"fleet record: -o/--output: {mcap}: "), line
        assert why in line, line
    assert no_work == []  # no recorder, so no Zenoh session


def test_record_without_config_needs_endpoints_or_a_prefix(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], no_work: list[str]
) -> None:
    code, _, err = run(["record", "-o", str(tmp_path / "r.mcap")], capsys)
    line = one_line(err)
    assert code == 2 and "--endpoints" in line and "--prefix" in line
    code, _, err = run(["record", "--prefix", "a//b", "-o", str(tmp_path / "r.mcap")], capsys)
    assert code == 2 and one_line(err).startswith("fleet record: --prefix: ")
    assert no_work == []


def test_check_output_leaves_nothing_behind(tmp_path: Path) -> None:
    new = tmp_path / "new.png"
    assert check_output(new, "--plot") == new
    assert not new.exists()  # the probe file is gone
    kept = tmp_path / "kept.png"
    kept.write_bytes(b"precious")
    check_output(kept, "--plot")
    assert kept.read_bytes() == b"precious"
    run_dir = tmp_path / "runs" / "one"  # made with its parents by the demo
    assert check_output(run_dir, "--out", directory=True) == run_dir
    assert set(tmp_path.iterdir()) == {kept}  # nor made the run directory


# -- a fleet.toml and a Zenoh config swapped ---------------------------------------


@pytest.fixture
def files(tmp_path: Path) -> dict[str, str]:
    return {"fleet": write(tmp_path, PAIR), "zenoh": write(tmp_path, ZENOH_JSON5, "z.json5"),
            "zenoh_no_suffix": write(tmp_path, ZENOH_JSON5, "zenoh-conf")}


def test_the_two_kinds_of_file_are_told_apart(files: dict[str, str], tmp_path: Path) -> None:
    assert looks_like_fleet_toml(files["fleet"])
    assert not looks_like_fleet_toml(files["zenoh"])
    assert looks_like_zenoh_config(files["zenoh_no_suffix"])
    assert not looks_like_zenoh_config(files["fleet"])
    toml_zenoh = write(tmp_path, 'mode = "client"\n[connect]\nendpoints = ["tcp/h:1"]\n',
                       "zenoh.toml")
    assert looks_like_zenoh_config(toml_zenoh) and not looks_like_fleet_toml(toml_zenoh)
    assert not looks_like_fleet_toml(tmp_path / "nothing-here")


@pytest.mark.parametrize("argv", [
    ["monitor", "-c", "{fleet}"],  # Zenoh's habit, without -C
    ["monitor", "-C", "{fleet}", "-c", "{fleet}"],
    ["record", "--zenoh-config={fleet}"],
    ["router", "-C", "{fleet}", "-c", "{fleet}"],  # fleet router's own -c
])
def test_a_fleet_toml_given_to_c_names_the_right_flag(
    argv: list[str], files: dict[str, str], capsys: pytest.CaptureFixture[str],
    no_work: list[str],
) -> None:
    code, _, err = run([a.format(**files) for a in argv], capsys)
    line = one_line(err)
    assert code == 2 and line.startswith(f"fleet {argv[0]}: error: "), line
    assert "-c takes a Zenoh config file" in line and "fleet.toml goes to --config/-C" in line
    assert len(line) < 400  # not Zenoh's 3 KB error echoing the file


@pytest.mark.parametrize("argv", [
    ["analyze", "-c", "{fleet}"],
    ["analyze", "-C", "{fleet}", "-c", "{fleet}"],
    ["sim", "-c{fleet}"],
])
def test_c_on_a_command_without_it_suggests_config(
    argv: list[str], files: dict[str, str], capsys: pytest.CaptureFixture[str],
    no_work: list[str],
) -> None:
    code, _, err = run([a.format(**files) for a in argv], capsys)
    line = one_line(err)
    assert code == 2 and line.startswith(f"fleet {argv[0]}: error: "), line
    assert f"the fleet.toml goes to --config/-C (-C {files['fleet']})" in line, line


@pytest.mark.parametrize(("command", "names"), [
    (["analyze"], "fleet analyze reads no Zenoh config"),
    (["monitor", "--once"], "a Zenoh config goes to -c/--zenoh-config"),
])
def test_a_zenoh_config_given_to_config_names_the_right_flag(
    command: list[str], names: str, files: dict[str, str],
    capsys: pytest.CaptureFixture[str], no_work: list[str],
) -> None:
    for which in ("zenoh", "zenoh_no_suffix"):
        code, _, err = run([*command, "--config", files[which]], capsys)
        line = one_line(err)
        assert code == 2, err
        assert line == (f"fleet {command[0]}: {files[which]}: is a Zenoh config file, not a "
                        "fleet.toml: --config/-C takes the fleet.toml (see examples/); "
                        f"{names}")


def test_a_zenoh_config_given_to_c_is_left_to_zenoh(files: dict[str, str]) -> None:
    args = build_parser().parse_args(["monitor", "-C", files["fleet"], "-c", files["zenoh"]])
    assert args.zenoh_config == files["zenoh"]


# -- warnings at load ----------------------------------------------------------------


def test_a_doubtful_file_warns_one_line_each_and_goes_on(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    single = write(tmp_path, '[[robots]]\nid = "solo"\nstart = [1.0, 1.0]\n')
    code, out, err = run(["analyze", "--config", single, "--json"], capsys)
    assert code == 0 and out.startswith("{")  # the command went on, its JSON intact
    line = one_line(err)
    assert line.startswith(f"fleet analyze: warning: {single}: robots: only one robot (solo)")

    text = (
        "[safety]\nmin_separation = 0.3\n"
        + PAIR.replace("start = [2.0, 1.5]", "start = [1.1, 1.0]")
        + '[[robots]]\nid = "r3"\nstart = [9.0, 1.0]\n'
    )
    doubtful = write(tmp_path, text, "doubtful.toml")
    code, out, err = run(["analyze", "--config", doubtful, "--json"], capsys)
    assert code in (0, 3) and out.startswith("{")
    lines = err.strip().splitlines()
    assert len(lines) == 2, err
    assert all(x.startswith(f"fleet analyze: warning: {doubtful}: robots: ") for x in lines)
    assert "r1 and r2 (0.1 m) start closer than [safety] min_separation (0.3 m)" in lines[0]
    assert "r3 [9, 1] start outside the room [0, 4] x [0, 5] (the anchors' footprint)" in lines[1]


def test_config_warnings() -> None:
    same = parse_config('[[robots]]\nid = "a"\n[[robots]]\nid = "b"\n')  # both at [0, 0]
    (w,) = config_warnings(same)
    assert "a and b (0 m)" in w and "at the same point not at all" in w
    # the guard off (min_separation = 0) still warns of two robots at one point
    off = parse_config('[safety]\nmin_separation = 0\n[[robots]]\nid = "a"\n'
                       '[[robots]]\nid = "b"\nstart = [0.1, 0]\n')
    assert config_warnings(off) == []
    many = parse_config("".join(f'[[robots]]\nid = "r{i}"\nstart = [50.0, {i}]\n'
                                for i in range(8)))
    (outside,) = config_warnings(many)
    assert "r0 [50, 0], r1 [50, 1], r2 [50, 2], r3 [50, 3] and 4 more start outside" in outside
    room = parse_config("[safety]\nroom = [[0, 0], [100, 100]]\n" + "".join(
        f'[[robots]]\nid = "r{i}"\nstart = [50.0, {i}]\n' for i in range(8)))
    assert config_warnings(room) == []


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: str(p.relative_to(ROOT)))
def test_the_examples_warn_of_nothing(path: Path) -> None:
    assert config_warnings(load_config(path)) == []


@pytest.mark.parametrize("value", ["0", "-0.001", "fast"])
def test_a_switch_interval_that_is_not_a_positive_time_is_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], value: str,
) -> None:
    """Refused by the parser, before the config is read or any device opened."""
    code, out, err = run(["agent", "--config", write(tmp_path, PAIR), "--robot", "r1,r2",
                          "--switch-interval", value], capsys)
    line = one_line(err)
    assert code == 2 and line.startswith("fleet agent: error: argument --switch-interval"), line
    assert out == ""
