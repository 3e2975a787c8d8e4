"""One robot's part of the fleet config, worked out once.

The agent (:mod:`fleet.runtime.agent`) and the control core
(:class:`~fleet.control.control_step.ControlCore`, also rebuilt offline by ``fleet replay
--check``) read the same things from ``fleet.toml`` for a robot: its table, its in-links
(weight and the neighbour's formation offset), the geofence, the period, the controller's
gains and limits. :meth:`RobotView.of` checks and builds them in one place, so the two
cannot drift apart, and a config the robot cannot run on fails before any device opens.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from fleet.config import FleetConfig, Robot, SafetySection
from fleet.control.controller import ControllerParams, Link
from fleet.control.safety import Fence
from fleet.errors import FleetError

__all__ = ["RobotView"]


@dataclass(frozen=True, slots=True)
class RobotView:
    """Robot ``robot.id`` of a fleet config: ``in_links`` maps each in-neighbour j (a
    link j -> this robot) to its :class:`~fleet.control.controller.Link`; ``fence`` is
    the room shrunk by ``[safety] fence_margin``; ``params`` the consensus controller's
    gains, offset, period and limits; ``safety`` the ``[safety]`` section."""

    robot: Robot
    in_links: Mapping[str, Link]
    fence: Fence
    rate_hz: float
    period_s: float
    params: ControllerParams
    safety: SafetySection

    @property
    def robot_id(self) -> str:
        return self.robot.id

    @classmethod
    def of(cls, cfg: FleetConfig, robot_id: str) -> RobotView:
        """The view of robot ``robot_id``; :class:`~fleet.errors.FleetError` when the
        config has no such robot or its fence margin leaves nothing of the room."""
        robots = {r.id: r for r in cfg.robots}
        if robot_id not in robots:
            raise FleetError(f"no robot {robot_id!r} in the config; robots: {', '.join(robots)}")
        sf = cfg.safety
        try:
            fence = Fence.from_room(cfg.room, sf.fence_margin)
        except ValueError as exc:
            raise FleetError(f"[safety]: {exc}") from None
        in_links = {
            d.source: Link(d.weight, np.array(robots[d.source].offset))
            for d in cfg.directed_links()
            if d.target == robot_id
        }
        period_s = 1.0 / cfg.fleet.rate_hz
        params = ControllerParams(
            k1=cfg.gains.k1,
            k2=cfg.gains.k2,
            k3=cfg.gains.k3,
            offset=np.array(robots[robot_id].offset),
            period_s=period_s,
            self_delay=cfg.fleet.self_delay,
            max_speed=sf.max_speed,
            max_accel=sf.max_accel,
            max_age_s=sf.neighbour_stale_s,
            history_s=max(1.0, 2 * sf.neighbour_stale_s),
        )
        return cls(
            robots[robot_id], MappingProxyType(in_links), fence, cfg.fleet.rate_hz, period_s,
            params, sf,
        )
