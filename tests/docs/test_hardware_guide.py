"""docs/hardware.md followed on the emulator, so that the bring-up guide cannot rot.

The shell blocks marked ``<!-- guide-test: on=HOST run|background [ready=port|alive]
[exit=N] -->`` are run in the order of the page, as written, with only what differs
between a lab and this machine substituted: each computer of the guide (``router``,
``r1``, ``r2``) is a working directory holding its own ``fleet.toml``, the guide's
``examples/real_fleet.toml`` with the robot's serial ports (``/dev/ttyUSB0``,
``/dev/ttyACM0``) replaced by the paths `fleet emulate` gives that robot's emulated
board and tag, the router's address by a free loopback port, and the fleet's name by a
unique one (no other run on this machine is heard). ``run`` blocks must exit 0 (or N)
within a bound; ``background`` ones (the router, the agents) are started, waited for
(their port open, their liveliness token on the router) and stopped with SIGINT at the
end, which must end them with 0.

Besides: every ``fleet`` command in any shell block of the page, and the systemd unit's
``ExecStart``, parses with the real parser (so every flag named exists), and every TOML
block of the page loads as a fleet file (every key named exists).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
import tomllib
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from fleet.cli.main import build_parser
from fleet.config import ZenohSection, parse_config
from fleet.net.bus import Bus, zenoh_config

ROOT = Path(__file__).resolve().parents[2]
GUIDE = ROOT / "docs" / "hardware.md"
EXAMPLE = ROOT / "examples" / "real_fleet.toml"
UNIT = ROOT / "examples" / "omnifleet-agent@.service"
MOTOR, UWB = "/dev/ttyUSB0", "/dev/ttyACM0"
ROUTER_LISTEN, ROUTER_ADDRESS = "tcp/0.0.0.0:7447", "tcp/192.168.1.10:7447"
RUN_S = 90.0  # one command's bound (fleet ping's verdict is seconds of CPU on a busy CI)
READY_S = 60.0  # a loaded 2-core machine was seen taking 15 s to start the emulator

_MARK = re.compile(r"<!-- guide-test: (.*?) -->")
_BLOCK = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)


@dataclass(frozen=True)
class Step:
    host: str  # "router", or the robot id whose computer runs it
    kind: str  # "run" or "background"
    ready: str | None
    exit: int
    commands: tuple[str, ...]


def blocks(text: str) -> list[tuple[str, str, int]]:
    """Every fenced block: (language, body, offset in the page)."""
    return [(m[1], m[2], m.start()) for m in _BLOCK.finditer(text)]


def commands(body: str) -> list[str]:
    """The command lines of a shell block (comments and blank lines left out)."""
    out = []
    for line in body.splitlines():
        words = shlex.split(line, comments=True)
        if words:
            out.append(shlex.join(words))
    return out


def steps(text: str) -> list[Step]:
    """The marked blocks, in order: each marker must be followed by a sh block."""
    out = []
    for mark in _MARK.finditer(text):
        fence = _BLOCK.search(text, mark.end())
        assert fence is not None and text[mark.end():fence.start()].strip() == "", \
            f"marker {mark[0]} is not followed by a code block"
        assert fence[1] == "sh", f"marker {mark[0]} marks a {fence[1] or 'plain'} block"
        words = dict(w.partition("=")[::2] for w in mark[1].split())
        kind = "background" if "background" in words else "run"
        assert kind == "background" or "run" in words, mark[0]
        out.append(Step(words["on"], kind, words.get("ready"), int(words.get("exit", "0")),
                        tuple(commands(fence[2]))))
    return out


TEXT = GUIDE.read_text(encoding="utf-8")
STEPS = steps(TEXT)


# --------------------------------------------------------------------------- static


def test_the_guide_marks_its_bring_up_commands() -> None:
    marked = [c for s in STEPS for c in s.commands]
    for needle in ("fleet router", "fleet doctor", "--move", "fleet agent", "fleet ping",
                   "fleet analyze", "set_update_rate"):
        assert any(needle in c for c in marked), needle
    assert {s.host for s in STEPS} == {"router", "r1", "r2"}


def test_every_fleet_command_and_the_units_parse() -> None:
    """Every ``fleet ...`` line of every shell block (marked or not) and the unit's
    ExecStart parse with the real parser: no flag named in the guide is missing."""
    parser = build_parser()
    lines = [c for lang, body, _ in blocks(TEXT) if lang == "sh" for c in commands(body)]
    fleet_lines = [c for c in lines if c.startswith("fleet ")]
    assert len(fleet_lines) >= 8
    exec_start = next(line.split("=", 1)[1] for line in UNIT.read_text().splitlines()
                      if line.startswith("ExecStart="))
    words = shlex.split(exec_start.replace("%i", "r1"))
    assert Path(words[0]).name == "fleet"
    for argv in [shlex.split(c)[1:] for c in fleet_lines] + [words[1:]]:
        try:
            args, extra = parser.parse_known_args(argv)
        except SystemExit as exc:  # argparse's usage error
            raise AssertionError(f"fleet {shlex.join(argv)} does not parse") from exc
        assert not extra and getattr(args, "func", None), argv
    unit = UNIT.read_text()
    for key in ("KillSignal=SIGINT", "Restart=on-failure", "--robot %i"):
        assert key in unit
    assert "--release-estop" not in exec_start


def test_every_toml_block_is_a_fleet_file_and_the_example_loads() -> None:
    tomls = [body for lang, body, _ in blocks(TEXT) if lang == "toml"]
    assert tomls
    for body in tomls:
        tomllib.loads(body)
        head = "" if "[[robots]]" in body else '[[robots]]\nid = "r1"\n'
        parse_config(head + body, "docs/hardware.md")
    cfg = parse_config(EXAMPLE.read_text(), str(EXAMPLE))
    assert all(r.motor == MOTOR and r.uwb == UWB for r in cfg.robots)
    assert cfg.zenoh.mode == "client" and cfg.zenoh.connect == (ROUTER_ADDRESS,)
    assert len(cfg.uwb.anchors) >= 3


# ----------------------------------------------------------------------- on the emulator


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _argv(command: str, devices: dict[str, str], router: str) -> list[str]:
    text = (command.replace(MOTOR, devices["motor"]).replace(UWB, devices["uwb"])
            .replace(ROUTER_LISTEN, router))
    words = shlex.split(text)
    if words[0] == "fleet":
        return [sys.executable, "-m", "fleet.cli", *words[1:]]
    if words[0] == "python":
        return [sys.executable, *words[1:]]
    raise AssertionError(f"the guide's command {command!r} is neither fleet nor python")


def _stop(proc: subprocess.Popen[bytes], sig: int) -> int | None:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(15.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5.0)
        return None


def _log(path: Path) -> str:
    return path.read_text(errors="replace")[-3000:] if path.exists() else ""


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[tuple[Path, dict[str, dict[str, str]], str, str]]:
    """`fleet emulate` for the example's robots; yields the base directory, each
    robot's emulated devices, the router's loopback endpoint and the fleet's name."""
    name = f"guide-{uuid.uuid4().hex[:8]}"
    example = EXAMPLE.read_text().replace('name = "lab"', f'name = "{name}"')
    assert name in example
    sim = example.replace(f'"{MOTOR}"', '"sim"').replace(f'"{UWB}"', '"sim"')
    (tmp_path / "emulate.toml").write_text(sim)
    devices_json, log = tmp_path / "devices.json", tmp_path / "emulate.log"
    with open(log, "wb") as out:
        emu = subprocess.Popen(
            [sys.executable, "-m", "fleet.cli", "emulate", "--config", "emulate.toml",
             "--devices-json", str(devices_json), "--duration", "600"],
            stdout=out, stderr=subprocess.STDOUT, cwd=tmp_path)
    paths: list[str] = []
    try:
        deadline = time.monotonic() + READY_S
        while not devices_json.exists():
            assert emu.poll() is None, _log(log)
            assert time.monotonic() < deadline, _log(log)
            time.sleep(0.05)
        devices = json.loads(devices_json.read_text())
        paths = [p for entry in devices.values() for p in entry.values()]
        router = f"tcp/127.0.0.1:{_free_port()}"
        for host in ("router", *devices):
            own = devices["r1" if host == "router" else host]
            here = tmp_path / host
            here.mkdir()
            # this computer's fleet.toml: its own serial ports, the router on loopback
            (here / "fleet.toml").write_text(
                example.replace(MOTOR, own["motor"]).replace(UWB, own["uwb"])
                .replace(ROUTER_ADDRESS, router))
        yield tmp_path, devices, router, name
    finally:
        assert _stop(emu, signal.SIGTERM) == 0, _log(log)
        assert not [p for p in paths if os.path.lexists(p)]


@pytest.mark.timeout(300)
def test_the_guide_brings_up_the_emulated_fleet(
    lab: tuple[Path, dict[str, dict[str, str]], str, str],
) -> None:
    base, devices, router, name = lab
    assert set(devices) == {"r1", "r2"}, "the guide's robots are the example's"
    background: list[tuple[str, subprocess.Popen[bytes], Path]] = []
    took: list[str] = []
    try:
        for n, step in enumerate(STEPS):
            own = devices["r1" if step.host == "router" else step.host]
            for k, command in enumerate(step.commands):
                argv = _argv(command, own, router)
                log = base / f"step{n}-{k}-{step.host}.log"
                started = time.monotonic()
                if step.kind == "run":
                    with open(log, "wb") as out:
                        done = subprocess.run(argv, cwd=base / step.host, stdout=out,
                                              stderr=subprocess.STDOUT, timeout=RUN_S,
                                              check=False)
                    assert done.returncode == step.exit, \
                        f"on {step.host}: {command} exited {done.returncode}: {_log(log)}"
                    took.append(f"{command} {time.monotonic() - started:.1f} s")
                    continue
                with open(log, "wb") as out:
                    proc = subprocess.Popen(argv, cwd=base / step.host, stdout=out,
                                            stderr=subprocess.STDOUT)
                background.append((command, proc, log))
                if step.ready == "port":
                    port = int(router.rsplit(":", 1)[1])
                    _wait_port(port, command, proc, log)
                elif step.ready == "alive":
                    _wait_alive(f"fleet/{name}", router, step.host, command, proc, log)
                took.append(f"{command} (up) {time.monotonic() - started:.1f} s")
    finally:
        codes = [(command, _stop(proc, signal.SIGINT), log)
                 for command, proc, log in reversed(background)]
    print("; ".join(took))
    for command, code, log in codes:
        assert code == 0, f"{command} ended with {code}: {_log(log)}"


def _wait_port(port: int, what: str, proc: subprocess.Popen[bytes], log: Path) -> None:
    deadline = time.monotonic() + READY_S
    while True:
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.2):
            return
        assert proc.poll() is None, f"{what} exited with {proc.returncode}: {_log(log)}"
        assert time.monotonic() < deadline, f"{what} not listening in {READY_S:g} s"
        time.sleep(0.05)


def _wait_alive(prefix: str, router: str, robot: str, what: str,
                proc: subprocess.Popen[bytes], log: Path) -> None:
    """Until ``robot``'s liveliness token is on the router (as a client of it)."""
    zconf = zenoh_config(ZenohSection(mode="client", connect=(router,)))
    with Bus(prefix, None, zconf) as bus:
        deadline = time.monotonic() + READY_S
        while robot not in bus.alive_peers(0.5):
            assert proc.poll() is None, f"{what} exited with {proc.returncode}: {_log(log)}"
            assert time.monotonic() < deadline, f"{what} not up in {READY_S:g} s: {_log(log)}"
            time.sleep(0.1)
