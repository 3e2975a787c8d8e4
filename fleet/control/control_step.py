"""One control tick as a pure function of its logged inputs: what ``--check`` re-runs.

The agent's step splits in two. The sensing side (devices, clocks, the fleet's start,
the margin; :mod:`fleet.runtime.loop`, its reasons :mod:`fleet.control.holds`) decides
whether the robot may move and gathers a :class:`TickInput`; :class:`ControlCore`, built
from the robot's :class:`~fleet.control.robot_view.RobotView`, turns it into a
:class:`TickOutput`::

    TickInput  t, own estimate (x, v), heading, the in-neighbours' States on this
               robot's clock, the other robots' predicted positions, the hold reason
        |
        |  hold (or no estimate): the controller re-seeded, wheels at zero
        |  else: consensus law, its k3 damping + limits (fleet.control.controller)
        |        -> v_cmd
        |        -> guard (fleet.control.safety: geofence, separation, keep-right slide)
        |        -> heading hold -> inverse kinematics -> wheel-speed limit
        v
    TickOutput driving, reason, u_law, u, v_cmd, guard actions, guarded v, omega, wheels

The core keeps the controller's state (own-state history, velocity command) and
nothing else; it reads no clock and does no I/O, so the same inputs in the same order
give the same outputs, float for float. ``fleet agent --log`` writes both sides of
every tick (:mod:`fleet.recording.agent_log`) and ``fleet replay --check`` feeds the inputs to a
new core and compares (:mod:`fleet.recording.replay_check`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Final

from fleet.config import FleetConfig
from fleet.control.controller import ConsensusController, TimedState
from fleet.control.kinematics import OmniGeometry, limit_wheel_speeds3, world_to_wheels_xy
from fleet.control.robot_view import RobotView
from fleet.control.safety import guard_velocity

__all__ = [
    "K_HEADING",
    "MAX_LINEAR_SPEED_MPS",
    "MAX_OMEGA",
    "NO_POSITION",
    "SLIDE",
    "WHEEL_LIMIT_FRACTION",
    "ControlCore",
    "TickInput",
    "TickOutput",
]

WHEEL_LIMIT_FRACTION: Final = 0.9  # of the board's speed limit, which NACKs anything above
MAX_LINEAR_SPEED_MPS: Final = 1.2  # the robot's top speed in its slowest direction
K_HEADING: Final = 2.0  # 1/s: heading-hold gain
MAX_OMEGA: Final = 1.0  # rad/s
SLIDE: Final = 1.0  # the safety module's keep-right rule, so that robots in each other's way pass
NO_POSITION: Final = "no_position"

Five = tuple[float, float, float, float, float]


@dataclass(frozen=True, slots=True)
class TickInput:
    """One tick's inputs. ``t`` and the neighbours' times are seconds on the robot's
    monotonic clock; ``est`` is ``(x0, x1, v0, v1)`` or None before the first fix;
    ``neighbours`` maps an in-neighbour to ``(t, x0, x1, v0, v1)``; ``others`` are the
    other robots' positions (for the separation rule); ``hold`` is the sensing side's
    reason to hold ("" if none)."""

    tick: int
    t: float
    est: tuple[float, float, float, float] | None
    heading: float
    neighbours: dict[str, Five]
    others: tuple[tuple[float, float], ...]
    hold: str

    def to_json(self) -> dict[str, Any]:
        return {
            "tick": self.tick,
            "t": self.t,
            "est": None if self.est is None else list(self.est),
            "heading": self.heading,
            "neighbours": {j: list(v) for j, v in self.neighbours.items()},
            "others": [list(p) for p in self.others],
            "hold": self.hold,
        }


@dataclass(frozen=True, slots=True)
class TickOutput:
    """One tick's outputs; the vectors are None while holding."""

    tick: int
    driving: bool
    reason: str
    u_law: tuple[float, float] | None
    u: tuple[float, float] | None
    v_cmd: tuple[float, float] | None
    used: tuple[str, ...]
    clamped: tuple[str, ...]
    guard: tuple[str, ...]
    nearest_m: float | None
    v: tuple[float, float]
    omega: float
    wheels: tuple[float, float, float]

    def to_json(self) -> dict[str, Any]:
        def pair(p: tuple[float, float] | None) -> list[float] | None:
            return None if p is None else [p[0], p[1]]

        return {
            "tick": self.tick,
            "driving": self.driving,
            "reason": self.reason,
            "u_law": pair(self.u_law),
            "u": pair(self.u),
            "v_cmd": pair(self.v_cmd),
            "used": list(self.used),
            "clamped": list(self.clamped),
            "guard": list(self.guard),
            "nearest_m": self.nearest_m,
            "v": [self.v[0], self.v[1]],
            "omega": self.omega,
            "wheels": list(self.wheels),
        }


def _pair(a: Any) -> tuple[float, float]:
    return float(a[0]), float(a[1])


class ControlCore:
    """The controller, guard and wheel mapping (module doc) of the robot of ``view``, on
    a board of ``geometry`` (its INFO reply's wheel and base radius); the wheel-speed
    limit (rad/s) follows from the wheel radius."""

    def __init__(self, view: RobotView, geometry: OmniGeometry) -> None:
        self.view = view
        self.robot_id = view.robot_id
        self.geometry = geometry
        self.wheel_limit = WHEEL_LIMIT_FRACTION * MAX_LINEAR_SPEED_MPS / geometry.wheel_radius_m
        self.controller = ConsensusController(view.params, view.in_links)

    @classmethod
    def from_board(
        cls, cfg: FleetConfig, robot_id: str, wheel_radius_m: float, base_radius_m: float
    ) -> ControlCore:
        """The core of robot ``robot_id`` of ``cfg`` (:meth:`RobotView.of
        <fleet.control.robot_view.RobotView.of>`) for a board of this wheel and base
        radius: what ``fleet replay --check`` rebuilds from a log's config."""
        return cls(RobotView.of(cfg, robot_id), OmniGeometry(wheel_radius_m, base_radius_m))

    def tick(self, inp: TickInput) -> TickOutput:
        if inp.hold or inp.est is None:
            self.controller.reset()
            return TickOutput(
                inp.tick, False, inp.hold or NO_POSITION, None, None, None, (), (), (), None,
                (0.0, 0.0), 0.0, (0.0, 0.0, 0.0),
            )
        x0, x1, v0, v1 = inp.est
        neighbours = {j: TimedState.of_floats(*s) for j, s in inp.neighbours.items()}
        out = self.controller.step(inp.t, (x0, x1), (v0, v1), neighbours)
        view = self.view
        sf = view.safety
        guarded = guard_velocity(
            out.v_cmd, (x0, x1), view.fence, inp.others, sf.min_separation, sf.max_accel,
            slide=SLIDE,
        )
        if guarded.actions:
            # The command actually sent is the controller's state from here on (else it
            # winds up against the wall or the other robot and the robots chatter in a
            # jam). The price: what the guard takes away or adds (its keep-right slide)
            # changes the fleet's total momentum, which the consensus part conserves on a
            # symmetric graph, so a fleet that had to dodge would end up drifting slowly;
            # the law's k3 term ([gains] k3) damps that drift away.
            self.controller.v_cmd = guarded.v.copy()
        omega = max(-MAX_OMEGA, min(MAX_OMEGA, -K_HEADING * inp.heading))
        gv0, gv1 = _pair(guarded.v)
        w0, w1, w2 = world_to_wheels_xy(gv0, gv1, inp.heading, omega, self.geometry)
        return TickOutput(
            inp.tick,
            True,
            "",
            _pair(out.u_law),
            _pair(out.u),
            _pair(out.v_cmd),
            out.used,
            out.clamped,
            tuple(sorted(guarded.actions)),
            guarded.nearest_m if math.isfinite(guarded.nearest_m) else None,
            (gv0, gv1),
            omega,
            limit_wheel_speeds3(w0, w1, w2, self.wheel_limit),
        )
