"""Fast-forward: detect that the rest of a run is the exact consensus motion, so that it
can be filled in instead of integrated."""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np

from fleet.analysis.sim.law import TINY_DELAY_STEPS
from fleet.analysis.sim.problem import FloatArray, SimProblem

_log = logging.getLogger(__name__)

_FF_MAX_N = 200  # larger fleets keep integrating (the stability check is O((n nodes)^3))
_FF_EIG_S = 5e-10  # seconds per (matrix size)^3 of the stability check, for its cost estimate


class FastForward:
    """Detects when the rest of a run is the exact consensus motion.

    In consensus (every x_i - F_i equal, every v_i equal, over the whole history the law
    reads) the matched law applies no force but its damping ``-k3 v``, so x_i = F_i + c +
    w t from there on (with k3 > 0 the common velocity decays:
    :func:`~fleet.analysis.sim.engine.consensus_motion`); the ``none`` model needs w = 0
    too. A run within ``tol`` of that stays within ``tol``
    times the transient gain of it if the disagreement dynamics are stable, which is
    checked once (``fleet.analysis.stability``) when the tolerance is first met over the
    window.
    """

    def __init__(self, problem: SimProblem, h: float, tol: float, window: int, z: float) -> None:
        self.problem = problem
        self.h = h
        self.tol = tol
        self.window = window  # steps: tau_max + two grid points + one block
        self.static = problem.self_delay == "none"
        self.z = z
        self.watch_from: int | None = None
        self.verdict: bool | None = None
        self.at: int | None = None  # grid index the run was fast-forwarded from

    @property
    def watching(self) -> bool:
        return self.watch_from is not None

    def quiet(self, y: FloatArray, v: FloatArray, axis: int) -> bool:
        """Disagreement of y and v (and |v| for ``none``) below tol along the robot axis."""
        tol = self.tol
        # written as not (a < tol) so that NaN is never quiet
        if not float(np.ptp(y, axis=axis).max()) < tol:
            return False
        if not float(np.ptp(v, axis=axis).max()) < tol:
            return False
        return not (self.static and not float(np.abs(v).max()) < tol)

    def update(
        self,
        k_end: int,
        y_end: FloatArray,
        v_end: FloatArray,
        y_all: FloatArray | None,
        v_all: FloatArray,
        axis: int,
        due: bool,
        left: Callable[[int], float],
    ) -> bool:
        """After the block ending at k_end: True to fast-forward from there.

        ``y_end``, ``v_end``: state at k_end (robots on axis 0); ``y_all``, ``v_all``:
        every step of the block (robots on ``axis``), given while watching.
        """
        if self.verdict is False:
            return False
        if self.watch_from is None:
            if due and self.quiet(y_end, v_end, 0):
                self.watch_from = k_end
            return False
        assert y_all is not None
        if not self.quiet(y_all, v_all, axis):
            self.watch_from = None
            return False
        if k_end - self.watch_from < self.window:
            return False
        if self.verdict is None:
            self.verdict = self.stable(left(k_end))
        if not self.verdict:
            self.watch_from = None
            return False
        self.at = k_end
        return True

    def stable(self, budget_s: float) -> bool:
        """Rightmost root of the disagreement dynamics in the left half-plane (only if
        that check costs less than the integration it would save)."""
        p = self.problem
        if p.n > _FF_MAX_N:
            return False
        from fleet.analysis.stability import char_system
        from fleet.analysis.topology import Topology
        from fleet.errors import FleetError

        delays = np.where(p.delays < self.h * TINY_DELAY_STEPS, 0.0, p.delays)
        try:
            topo = Topology.from_matrices(p.adjacency, delays, p.ids)
            cs = char_system(topo, p.k1, p.k2, self.z, p.self_delay, k3=p.k3)
            size = (cs.default_nodes() + 2) * cs.m if cs.taus else 2 * cs.m
            if _FF_EIG_S * size**3 > budget_s:
                _log.debug("simulate: stability check (size %d) dearer than integrating", size)
                return False
            real = cs.rightmost().real
        except (FleetError, ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            _log.debug("simulate: no fast-forward, stability check failed: %s", exc)
            return False
        _log.debug("simulate: rightmost root real part %.6g", real)
        return bool(real < 0.0)
