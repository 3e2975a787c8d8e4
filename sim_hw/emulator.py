"""The whole emulated fleet: one world, and a motor board and a UWB tag per robot.

:class:`FleetEmulator` puts every robot in one :class:`~sim_hw.world.World`, steps it in
real time, and gives each robot an :class:`~sim_hw.motor_board.EmulatedMotorBoard`
(wheel setpoints in, encoders out) and an :class:`~sim_hw.uwb_tag.EmulatedUwbTag` that
measures the robot's true world position at the tag's height. By default
(``serving="loop"``) one :class:`~sim_hw.device_loop.DeviceLoop` thread serves every
device and steps the world; ``serving="grid"`` is that loop serving the devices only at
the world's steps, as a board's fixed-rate firmware loop would (no wake-up at the
instant a client writes; replies wait up to a step; :mod:`sim_hw.device_loop`);
``serving="threads"`` gives each device a thread of its own
and the world a :class:`~sim_hw.world.WorldClock` (the same bytes and timing, at more
CPU for a fleet: ``tools/bench/bench_emulator.py``). Each device sits behind its own
pseudo-terminal; clients open the stable symlinks ``<dir>/<id>-motor`` and
``<dir>/<id>-uwb``, all in one temporary directory made by :meth:`FleetEmulator.start`
and removed by :meth:`FleetEmulator.stop`.

Like the rest of ``sim_hw`` this knows nothing of the fleet's configuration: it takes
plain :class:`EmulatedRobot` records and anchor tuples, so ``fleet`` can build it from a
``fleet.toml`` and tests can build it by hand.

Determinism: every random source is seeded from the one fleet ``seed`` by
:func:`derive_seed` (the world's wheel-gain draw, each tag's range noise), so the same
seed and the same robots give the same noise streams. Which request sees which
measurement still depends on wall-clock timing, as for a single tag.

Time: the world runs ``speed`` times faster than the wall clock; the boards' watchdogs,
status timers and the tags' update intervals always run on the wall clock, as a real
board's would.

Errors: bad parameters raise ``ValueError`` from the constructor, before any pty, thread
or directory exists; :meth:`FleetEmulator.start` cleans up after itself if it fails.
"""

from __future__ import annotations

import logging
import math
import re
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from enum import IntEnum
from pathlib import Path
from types import MappingProxyType, TracebackType
from typing import Self

import numpy as np

from sim_hw.device_loop import DeviceLoop
from sim_hw.motor_board import EmulatedMotorBoard
from sim_hw.uwb_tag import EmulatedUwbTag, PositionSource
from sim_hw.world import World, WorldClock, WorldConfig

__all__ = [
    "SERVING_MODES",
    "DeviceKind",
    "EmulatedRobot",
    "FleetEmulator",
    "derive_seed",
    "shift_into_room",
]

_log = logging.getLogger(__name__)

SERVING_MODES = ("loop", "grid", "threads")

# Ids become file names in the device directory: no separators, no hidden files.
_ID_RE = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,63}")


class DeviceKind(IntEnum):
    """What a derived seed is for; part of the seed's entropy, so never renumber."""

    WORLD = 0
    UWB = 1


def derive_seed(seed: int, index: int, kind: DeviceKind) -> int:
    """A 32-bit seed for device ``kind`` of robot ``index``, fixed by the fleet ``seed``.

    numpy's ``SeedSequence`` mixes the three numbers, so neighbouring robots (or
    neighbouring fleet seeds) get unrelated streams rather than shifted copies.
    """
    if seed < 0 or index < 0:
        raise ValueError(f"seed and index must be >= 0, got {seed}, {index}")
    state = np.random.SeedSequence((seed, index, int(kind))).generate_state(1, dtype=np.uint32)
    return int(state[0])


@dataclass(frozen=True)
class EmulatedRobot:
    """One robot of the emulated fleet: its id, start pose and which devices it has.

    ``start_xy`` is in metres in the world frame, ``heading`` in radians. ``motor`` and
    ``uwb`` say whether the robot gets an emulated motor board and tag (a robot on real
    hardware for one of them is still simulated for the other).
    """

    id: str
    start_xy: tuple[float, float]
    heading: float = 0.0
    motor: bool = True
    uwb: bool = True


def shift_into_room(
    starts: Sequence[tuple[float, float]], config: WorldConfig
) -> tuple[tuple[tuple[float, float], ...], tuple[float, float]]:
    """Translate all ``starts`` together so every robot's disc lies inside the room.

    Returns the shifted starts and the shift ``(dx, dy)``, ``(0, 0)`` when they already
    fit. One common translation keeps the formation's shape, which is all the consensus
    law sees; the smallest one that fits is taken. Raises ``ValueError`` when the spread
    of the starts is wider than the room.
    """
    if not starts:
        return (), (0.0, 0.0)
    r = config.body_radius_m
    shift: list[float] = []
    for axis, size, name in ((0, config.room_width_m, "x"), (1, config.room_length_m, "y")):
        values = [s[axis] for s in starts]
        lo, hi = min(values), max(values)
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"start {name} coordinates must be finite, got {values}")
        if hi - lo > size - 2.0 * r:
            raise ValueError(
                f"the starts span {hi - lo:g} m in {name}, more than the {size:g} m room holds "
                f"with robots of radius {r:g} m"
            )
        shift.append(max(0.0, r - lo) + min(0.0, (size - r) - hi))
    dx, dy = shift
    return tuple((x + dx, y + dy) for x, y in starts), (dx, dy)


class FleetEmulator:
    """Every robot's world, boards and tags; start once, stop any number of times.

    ``anchors`` are ``(id, (x, y, z))`` pairs; ``None`` takes ``world_config.anchors``
    (ids ``a1``, ``a2``, ...). The anchors given here replace the world config's, so the
    world's true ranges and the tags' measurements use the same ones. ``rate_hz`` is the
    world clock's step rate, ``speed`` its speed-up over the wall clock. The ``uwb_*``
    options are the tags' noise model (:class:`~sim_hw.uwb_tag.EmulatedUwbTag`).
    ``serving`` is one of :data:`SERVING_MODES` (the module docstring).
    """

    def __init__(
        self,
        robots: Sequence[EmulatedRobot],
        anchors: Sequence[tuple[str, tuple[float, float, float]]] | None = None,
        *,
        world_config: WorldConfig | None = None,
        seed: int = 0,
        speed: float = 1.0,
        rate_hz: float = 1000.0,
        uwb_sigma_m: float = 0.07,
        uwb_nlos_probability: float = 0.0,
        uwb_nlos_bias_m: tuple[float, float] = (0.3, 1.0),
        serving: str = "loop",
    ) -> None:
        if serving not in SERVING_MODES:
            raise ValueError(f"serving must be one of {', '.join(SERVING_MODES)}, got {serving!r}")
        if not robots:
            raise ValueError("FleetEmulator needs at least one robot")
        seen: set[str] = set()
        for robot in robots:
            if not _ID_RE.fullmatch(robot.id):
                raise ValueError(
                    f"robot id {robot.id!r} cannot name a device file; use letters, digits, "
                    "'_', '-' and '.' (not first), at most 64 characters"
                )
            if robot.id in seen:
                raise ValueError(f"duplicate robot id {robot.id!r}")
            seen.add(robot.id)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be an int >= 0, got {seed!r}")
        base = world_config if world_config is not None else WorldConfig()
        if anchors is None:
            anchor_list = [(f"a{k + 1}", _xyz(pos)) for k, pos in enumerate(base.anchors)]
        else:
            anchor_list = [(str(a_id), _xyz(pos)) for a_id, pos in anchors]
        if any(r.uwb for r in robots) and len(anchor_list) < 3:
            raise ValueError(f"UWB tags need at least 3 anchors, got {len(anchor_list)}")
        config = replace(base, anchors=tuple(pos for _, pos in anchor_list))

        self.robots: tuple[EmulatedRobot, ...] = tuple(robots)
        self.anchors: tuple[tuple[str, tuple[float, float, float]], ...] = tuple(anchor_list)
        self.seed = seed
        self._uwb_options = (uwb_sigma_m, uwb_nlos_probability, uwb_nlos_bias_m)
        # World and clock are built now so that bad starts or rates fail here, before
        # anything needs cleaning up; neither holds an OS resource until start().
        self.world = World(
            config,
            starts=[(*r.start_xy, r.heading) for r in robots],
            seed=derive_seed(seed, 0, DeviceKind.WORLD),
        )
        self.serving = serving
        self.clock: DeviceLoop | WorldClock = (
            DeviceLoop(
                self.world, rate_hz=rate_hz, speed=speed, name="sim_hw-emulator",
                on_grid=serving == "grid",
            )
            if serving in ("loop", "grid")
            else WorldClock(self.world, rate_hz=rate_hz, speed=speed)
        )
        self._index = {r.id: i for i, r in enumerate(robots)}
        self._boards: dict[str, EmulatedMotorBoard] = {}
        self._tags: dict[str, EmulatedUwbTag] = {}
        self._dir: Path | None = None
        self._started = False
        self._stopped = False

    # ------------------------------------------------------------- lifecycle

    def start(self) -> Self:
        """Make the device directory, start every board and tag, then the world clock."""
        if self._started:
            raise RuntimeError("FleetEmulator runs once; make a new one to run again")
        self._started = True
        try:
            self._dir = Path(tempfile.mkdtemp(prefix="omnifleet-emu-"))
            for i, robot in enumerate(self.robots):
                if robot.motor:
                    board = EmulatedMotorBoard(
                        self.world, i, link_dir=self._dir, name=f"{robot.id}-motor"
                    )
                    # Registered before starting, so stop() also cleans a half-started one.
                    self._boards[robot.id] = board
                    self._serve(board)
                if robot.uwb:
                    tag = self._make_tag(i, robot)
                    self._tags[robot.id] = tag
                    self._serve(tag)
            self.clock.start()
        except BaseException:
            self.stop()
            raise
        _log.debug("emulating %d robots in %s", len(self.robots), self._dir)
        return self

    def stop(self) -> None:
        """Stop every board, tag and the clock, remove the device directory (idempotent).

        Everything is stopped even if one part fails; the first failure is raised at the
        end (a world clock that crashed while running re-raises its error here).
        """
        if self._stopped:
            return
        self._stopped = True
        errors: list[BaseException] = []
        devices: list[EmulatedMotorBoard | EmulatedUwbTag] = [
            *self._boards.values(),
            *self._tags.values(),
        ]
        for device in devices:
            try:
                device.stop()
            except Exception as exc:  # keep going: the other devices still need stopping
                _log.exception("stopping an emulated device failed")
                errors.append(exc)
        try:
            self.clock.stop()
        except Exception as exc:
            errors.append(exc)
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
        if errors:
            raise errors[0]

    def _serve(self, device: EmulatedMotorBoard | EmulatedUwbTag) -> None:
        if isinstance(self.clock, DeviceLoop):
            device.serve_on(self.clock)
        device.start()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # --------------------------------------------------------------- access

    @property
    def running(self) -> bool:
        """True between a successful :meth:`start` and :meth:`stop`, while the clock runs."""
        return self._started and not self._stopped and self.clock.running

    @property
    def device_dir(self) -> Path | None:
        """The directory holding every device symlink (None before start, after stop)."""
        return None if self._stopped else self._dir

    @property
    def boards(self) -> Mapping[str, EmulatedMotorBoard]:
        """Robot id -> its emulated motor board (robots with ``motor=True``; after start)."""
        return MappingProxyType(self._boards)

    @property
    def tags(self) -> Mapping[str, EmulatedUwbTag]:
        """Robot id -> its emulated UWB tag (robots with ``uwb=True``; after start)."""
        return MappingProxyType(self._tags)

    def index(self, robot_id: str) -> int:
        """The world's robot index of ``robot_id``."""
        try:
            return self._index[robot_id]
        except KeyError:
            raise KeyError(f"no robot {robot_id!r} in the emulator") from None

    def devices(self) -> dict[str, dict[str, str]]:
        """``{id: {"motor": path, "uwb": path}}``: the stable symlinks clients open.

        A robot lists only the devices it has emulated; robots with none are left out.
        """
        self._require_running()
        out: dict[str, dict[str, str]] = {}
        for robot in self.robots:
            entry: dict[str, str] = {}
            if robot.id in self._boards:
                entry["motor"] = self._boards[robot.id].path
            if robot.id in self._tags:
                entry["uwb"] = self._tags[robot.id].path
            if entry:
                out[robot.id] = entry
        return out

    def pty_paths(self) -> dict[str, dict[str, str]]:
        """As :meth:`devices`, with the ``/dev/pts/N`` each symlink points to right now."""
        self._require_running()
        out: dict[str, dict[str, str]] = {}
        for robot_id, entry in self.devices().items():
            ptys: dict[str, str] = {}
            board, tag = self._boards.get(robot_id), self._tags.get(robot_id)
            if "motor" in entry and board is not None and board.pty_path is not None:
                ptys["motor"] = board.pty_path
            if "uwb" in entry and tag is not None and tag.pty_path is not None:
                ptys["uwb"] = tag.pty_path
            out[robot_id] = ptys
        return out

    # ------------------------------------------------------------ internals

    def _require_running(self) -> None:
        if not self._started or self._stopped or self._dir is None:
            raise RuntimeError("the fleet emulator has no devices before start() or after stop()")

    def _make_tag(self, i: int, robot: EmulatedRobot) -> EmulatedUwbTag:
        sigma, nlos_p, nlos_bias = self._uwb_options
        assert self._dir is not None
        return EmulatedUwbTag(
            self._tag_source(i),
            [pos for _, pos in self.anchors],
            sigma_m=sigma,
            nlos_probability=nlos_p,
            nlos_bias_m=nlos_bias,
            seed=derive_seed(self.seed, i, DeviceKind.UWB),
            link_dir=self._dir,
            name=f"{robot.id}-uwb",
        )

    def _tag_source(self, i: int) -> PositionSource:
        world, height = self.world, self.world.config.tag_height_m

        def source() -> tuple[float, float, float]:
            x, y = world.xy(i)
            return (x, y, height)

        return source


def _xyz(pos: Sequence[float]) -> tuple[float, float, float]:
    if len(pos) != 3:
        raise ValueError(f"an anchor position is (x, y, z), got {tuple(pos)!r}")
    return (float(pos[0]), float(pos[1]), float(pos[2]))
