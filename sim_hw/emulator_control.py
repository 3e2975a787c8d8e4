"""Run-time faults on a running :class:`~sim_hw.emulator.FleetEmulator`: a socket and a CLI.

Why: ``fleet emulate`` runs the boards and tags in a process of its own (the demo's, the
end-to-end tests'), and their fault hooks (:meth:`~sim_hw.pty_device.PtyDevice.unplug`,
``freeze``, corrupted output) exist only in that process. :class:`EmulatorControlServer`
serves them on a loopback TCP port, :func:`control` is the client and ``python -m
sim_hw.emulator_control`` the command line on top of it, as :mod:`sim_hw.netem_control`
does for the links (the same transport: :mod:`sim_hw.jsonl_control`).

Protocol: one JSON object per line in, one out (see :mod:`sim_hw.jsonl_control`).
A device is named by its robot id and ``"device": "motor"`` (the motor board) or
``"uwb"`` (the tag).

- ``{"cmd": "list"}`` -> ``{"ok": true, "robots": {ID: {"motor": DEV, "uwb": DEV}}}``
  (a robot lists the devices it has emulated), where ``DEV`` is ``{"path": the stable
  device path, "pty": the /dev/pts/N behind it or null while unplugged, "plugged":
  bool, "frozen": bool, "garbage_every": N, "sent": n, "dropped": n, "corrupted": n}``
  plus, for a board, ``"watchdog_tripped"``, ``"estopped"`` and
  ``"reversed_encoders"`` (the wheels' numbers), and for a tag,
  ``"requests"``.
- ``{"cmd": "unplug", "robot": ID, "device": D}``: the pty goes away and the device
  path with it, as when the USB cable is pulled (a board keeps running, so its
  watchdog trips and the wheels stop). ``{"cmd": "replug", ...}``: a new pty behind the
  same path.
- ``{"cmd": "freeze", ...}``: a hung firmware, silent while it reads and throws away
  what it is sent. ``{"cmd": "thaw", ...}``: it answers again.
- ``{"cmd": "garbage", "robot": ID, "device": D, "every": N}``: from now on every
  N-th answer of a tag, or frame of a board, is corrupted so that no client can take
  it for a valid one (:class:`~sim_hw.uwb_tag.AnswerFaults`,
  :class:`~sim_hw.motor_board.OutputFaults`); ``"every": 1`` is nothing but garbage,
  ``0`` stops it. Any other byte faults set on the device are replaced.
- ``{"cmd": "reverse", "robot": ID, "device": "motor", "wheels": [N, ...]}``: from now on
  the encoders of wheels ``N`` (0, 1, 2: the board's M1, M2, M3) count backwards, as
  an encoder with its A and B channels swapped does; each count goes on from where it
  was (:meth:`~sim_hw.motor_board.EmulatedMotorBoard.reverse_encoders`). The wheels
  still turn as commanded. ``"wheels": []`` puts every encoder the right way round;
  the list replaces the one before. Only a motor board has encoders.

Every command but ``list`` replies like ``list`` with the one device it touched, and is
idempotent (unplugging an unplugged board changes nothing). A bad request gets
``{"ok": false, "error": "..."}`` naming the input and the fix.

The server listens on loopback only (no authentication: anyone who reaches it can
unplug the fleet's boards). ``fleet emulate --control-file FILE`` writes its address
there (``{"emulator_control": "127.0.0.1:PORT"}``), which ``--control-file`` here reads.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any

from sim_hw.emulator import FleetEmulator
from sim_hw.jsonl_control import (
    JsonLinesServer,
    JsonObject,
    RequestError,
    add_target_options,
    command_of,
    read_address_file,
    run_cli,
    short,
    write_address_file,
)
from sim_hw.jsonl_control import request as send_request
from sim_hw.motor_board import EmulatedMotorBoard
from sim_hw.uwb_tag import EmulatedUwbTag

__all__ = [
    "CONTROL_FILE_KEY",
    "DEVICES",
    "EmulatorControlServer",
    "control",
    "main",
    "read_control_file",
    "write_control_file",
]

CONTROL_FILE_KEY = "emulator_control"
DEVICES = ("motor", "uwb")
_DEVICE_COMMANDS = ("unplug", "replug", "freeze", "thaw", "garbage", "reverse")
_DEVICE_KEYS = frozenset({"cmd", "robot", "device"})
_KEYS: dict[str, frozenset[str]] = {
    "list": frozenset({"cmd"}),
    **{c: _DEVICE_KEYS for c in _DEVICE_COMMANDS if c not in ("garbage", "reverse")},
    "garbage": _DEVICE_KEYS | {"every"},
    "reverse": _DEVICE_KEYS | {"wheels"},
}
_WHEELS = (0, 1, 2)
# Far beyond any use (1 in a million); keeps the counter arithmetic of the faults sane.
_MAX_EVERY = 1_000_000

Device = EmulatedMotorBoard | EmulatedUwbTag


class EmulatorControlServer(JsonLinesServer):
    """Serve the fault hooks of ``emulator``'s boards and tags (module doc) on
    ``host``:``port``, loopback only; ``port=0`` picks a free one.

    The emulator must be started first and is not stopped here. The server keeps the
    frozen state it set itself (the devices do not report it), so a device frozen by
    someone else in the same process is shown as not frozen.
    """

    def __init__(self, emulator: FleetEmulator, host: str = "127.0.0.1", port: int = 0) -> None:
        super().__init__(self.handle, name="emulator_control", host=host, port=port)
        self._emulator = emulator
        self._frozen: set[tuple[str, str]] = set()
        self._state_lock = threading.Lock()

    def handle(self, request: object) -> JsonObject:
        """Carry out one decoded request; returns the reply without ``"ok"``.

        Raises :class:`~sim_hw.jsonl_control.RequestError` for a bad request (nothing
        changed then). Called on the server thread; exposed for in-process callers.
        """
        cmd = command_of(request, _KEYS)
        assert isinstance(request, dict)
        if cmd == "list":
            return {"robots": self._list()}
        robot, kind, device = self._device(cmd, request.get("robot"), request.get("device"))
        if cmd == "garbage":
            every = request.get("every")
            if isinstance(every, bool) or not isinstance(every, int) or not (
                0 <= every <= _MAX_EVERY
            ):
                raise RequestError(
                    f"garbage: every must be an integer from 0 (off) to {_MAX_EVERY}, got "
                    f"{short(every)}; 1 corrupts every answer"
                )
            self._garbage(device, every)
        elif cmd == "reverse":
            self._reverse(robot, device, request.get("wheels"))
        else:
            try:
                getattr(device, cmd)()
            except RuntimeError as exc:  # the device's thread is gone (emulator stopping)
                raise RequestError(f"{cmd} {robot} {kind}: {exc}") from None
            with self._state_lock:
                if cmd == "freeze":
                    self._frozen.add((robot, kind))
                elif cmd == "thaw":
                    self._frozen.discard((robot, kind))
        return {"robots": {robot: {kind: self._describe(robot, kind, device)}}}

    # ------------------------------------------------------------ internals

    def _devices(self) -> dict[str, dict[str, Device]]:
        out: dict[str, dict[str, Device]] = {}
        for robot in self._emulator.robots:
            entry: dict[str, Device] = {}
            board = self._emulator.boards.get(robot.id)
            tag = self._emulator.tags.get(robot.id)
            if board is not None:
                entry["motor"] = board
            if tag is not None:
                entry["uwb"] = tag
            if entry:
                out[robot.id] = entry
        return out

    def _list(self) -> dict[str, dict[str, JsonObject]]:
        return {
            robot: {kind: self._describe(robot, kind, dev) for kind, dev in entry.items()}
            for robot, entry in self._devices().items()
        }

    def _device(self, cmd: str, robot: object, kind: object) -> tuple[str, str, Device]:
        devices = self._devices()
        if not isinstance(robot, str) or robot not in devices:
            known = ", ".join(devices) or "(none)"
            raise RequestError(
                f'{cmd}: unknown robot {short(robot)}; give "robot": one of {known}'
            )
        if kind not in DEVICES:
            raise RequestError(
                f'{cmd}: unknown device {short(kind)}; give "device": "motor" or "uwb"'
            )
        assert isinstance(kind, str)
        device = devices[robot].get(kind)
        if device is None:
            raise RequestError(
                f"{cmd}: robot {robot} has no emulated {kind} device (it is on real hardware)"
            )
        return robot, kind, device

    @staticmethod
    def _reverse(robot: str, device: Device, wheels: object) -> None:
        if not isinstance(device, EmulatedMotorBoard):
            raise RequestError(
                f'reverse: robot {robot}\'s tag has no encoders; give "device": "motor"'
            )
        if not isinstance(wheels, list) or not all(
            isinstance(w, int) and not isinstance(w, bool) and w in _WHEELS for w in wheels
        ):
            raise RequestError(
                f"reverse: wheels must be a list of wheel numbers 0, 1, 2, got "
                f"{short(wheels)}; [] puts every encoder the right way round"
            )
        try:
            device.reverse_encoders(wheels)
        except RuntimeError as exc:  # the board's thread is gone (emulator stopping)
            raise RequestError(f"reverse {robot} motor: {exc}") from None

    @staticmethod
    def _garbage(device: Device, every: int) -> None:
        if isinstance(device, EmulatedMotorBoard):
            device.output_faults = replace(device.output_faults, corrupt_every=every)
        else:
            device.answer_faults = replace(device.answer_faults, corrupt_every=every)

    def _describe(self, robot: str, kind: str, device: Device) -> JsonObject:
        with self._state_lock:
            frozen = (robot, kind) in self._frozen
        pty = device.pty_path
        out: JsonObject = {"path": device.path, "pty": pty, "plugged": pty is not None,
                           "frozen": frozen}
        if isinstance(device, EmulatedMotorBoard):
            out |= {
                "garbage_every": device.output_faults.corrupt_every,
                "sent": device.frames_sent,
                "dropped": device.frames_dropped,
                "corrupted": device.frames_corrupted,
                "watchdog_tripped": device.watchdog_tripped,
                "estopped": device.estopped,
                "reversed_encoders": sorted(device.reversed_encoders),
            }
        else:
            out |= {
                "garbage_every": device.answer_faults.corrupt_every,
                "sent": device.answers_sent,
                "dropped": device.answers_dropped,
                "corrupted": device.answers_corrupted,
                "requests": device.requests,
            }
        return out


# --------------------------------------------------------------------- client


def control(
    address: tuple[str, int], request_obj: Mapping[str, Any], timeout_s: float = 5.0
) -> JsonObject:
    """Send one request to the server at ``address`` and return its reply (``"ok":
    false`` is returned, not raised). Raises :class:`OSError` when the server cannot
    be reached or does not answer within ``timeout_s`` (a device operation waits up to
    2 s for the device's thread), :class:`~sim_hw.jsonl_control.ControlError` when
    the answer is not a JSON object."""
    return send_request(address, request_obj, timeout_s, what="an emulator control server")


def write_control_file(path: str | os.PathLike[str], address: tuple[str, int]) -> None:
    """Write ``{"emulator_control": "HOST:PORT"}`` to ``path`` (atomically)."""
    write_address_file(path, CONTROL_FILE_KEY, address)


def read_control_file(path: str | os.PathLike[str]) -> tuple[str, int]:
    """The ``(host, port)`` in a control file; ControlError saying what is wrong."""
    return read_address_file(path, CONTROL_FILE_KEY, "emulator_control.json")


# ------------------------------------------------------------------------ CLI


def _add_target_options(parser: argparse.ArgumentParser, default: Any) -> None:
    add_target_options(
        parser, default, timeout_s=5.0,
        file_help='a JSON file {"emulator_control": "HOST:PORT"}, e.g. a run\'s '
        "DIR/emulator_control.json (fleet emulate --control-file)",
    )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m sim_hw.emulator_control",
        description="Show the emulated boards and tags of a running fleet emulate, and "
        "inject their faults: unplug/replug, freeze/thaw, garbage output, reversed "
        "encoders.",
    )
    _add_target_options(parser, None)
    sub = parser.add_subparsers(dest="cmd", metavar="COMMAND", required=True)

    def command(name: str, help_text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text, description=help_text)
        _add_target_options(p, argparse.SUPPRESS)
        if name != "list":
            p.add_argument("robot", metavar="ROBOT", help="robot id, e.g. r1")
            p.add_argument("device", metavar="DEVICE", choices=DEVICES,
                           help="motor (the motor board) or uwb (the tag)")
        return p

    command("list", "show every emulated device: plugged, frozen, garbage, counters")
    command("unplug", "take the device's pty away, as a pulled USB cable does")
    command("replug", "a new pty behind the same device path")
    command("freeze", "a hung firmware: it reads and never answers")
    command("thaw", "answer again after freeze")
    p = command("garbage", "corrupt the device's output (every N-th answer or frame)")
    how = p.add_mutually_exclusive_group(required=True)
    how.add_argument("--every", type=int, metavar="N",
                     help="corrupt every N-th answer (1: all of them)")
    how.add_argument("--off", action="store_true", help="stop corrupting")
    p = command("reverse", "a board's encoders counting backwards (A and B swapped)")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--wheel", type=int, action="append", choices=_WHEELS, metavar="N",
                       help="reverse wheel N's encoder (0, 1, 2: M1, M2, M3; repeatable); "
                       "the other wheels' are put the right way round")
    which.add_argument("--off", action="store_true",
                       help="every encoder the right way round again")
    return parser


def _request(args: argparse.Namespace) -> JsonObject:
    if args.cmd == "list":
        return {"cmd": "list"}
    out: JsonObject = {"cmd": args.cmd, "robot": args.robot, "device": args.device}
    if args.cmd == "garbage":
        out["every"] = 0 if args.off else args.every
    elif args.cmd == "reverse":
        out["wheels"] = [] if args.off else sorted(set(args.wheel))
    return out


def _describe_line(robot: str, kind: str, dev: Mapping[str, Any]) -> str:
    state = "plugged" if dev.get("plugged") else "UNPLUGGED"
    if dev.get("frozen"):
        state += ", FROZEN"
    every = dev.get("garbage_every") or 0
    if every:
        state += ", garbage " + ("on every answer" if every == 1 else f"1 in {every}")
    reversed_ = dev.get("reversed_encoders") or []
    if reversed_:
        state += ", REVERSED encoder " + ", ".join(str(w) for w in reversed_)
    counts = f"sent {dev.get('sent', 0)}, corrupted {dev.get('corrupted', 0)}"
    return f"{robot} {kind}: {state}; {counts}; {dev.get('path')} -> {dev.get('pty') or '-'}"


def _show(args: argparse.Namespace, reply: JsonObject) -> None:
    robots = reply.get("robots", {})
    lines = [
        _describe_line(robot, kind, dev)
        for robot, entry in robots.items()
        for kind, dev in entry.items()
    ]
    print("\n".join(lines) if lines else "no emulated devices")


def main(argv: Sequence[str] | None = None) -> int:
    """The CLI; returns the exit status (0 ok, 1 server error or unreachable, 2 usage)."""
    return run_cli(_parser(), argv, _request, read_control_file, 5.0, _show)


if __name__ == "__main__":
    sys.exit(main())
