"""The as-built verdict for large fleets: the same question as :mod:`fleet.analysis.asbuilt`,
answered in the tick-index domain without dense products of the whole state at every piece.

:func:`asbuilt_verdict` (and :func:`config_verdict`) take the inputs and return the
:class:`~fleet.analysis.asbuilt.AsBuiltVerdict` of their namesakes in ``asbuilt``: the
spectral radius at the configured delays and the delay-scale margin, each the worst
over the same zeta samples and timing draws, the margin's walk over the same pieces,
each draw's walk ending at the least margin found before it.

The model. Per robot ``x_i[k+1] = A_{i,s} x_i[k] + b_{i,s} u_i[k]`` with the law reading
published estimates at fixed tick offsets (:mod:`fleet.analysis.tick_model`; its steps
multiply to ``loop_model``'s monodromy exactly). A Floquet multiplier ``mu`` of the
hyperperiod is a root of the small characteristic matrix ``F(mu) = I - W(mu) H(mu)``
(``n P`` unknowns, a few per cent full, however long the delay lines), which Newton's
method refines to machine precision (:func:`fleet.analysis.tick_roots.refine`; on the
pencil without the robots' poles near them). Between two pieces a link's State moves
one tick and the receiver's own-history read with it: a few entries of ``W``, so a root
moves by ``v^H dW Y / D`` to first order, a gather per piece.

The walk of one draw and zeta:

1. At scale 1 (the configured delays: the verdict reports their radius anyway) the whole
   spectrum is taken densely, on the period map (:mod:`fleet.analysis.period_map`: the
   monodromy's non-zero eigenvalues on fewer states).
   Tracked: the roots off the consensus modes with modulus at least ``TRACK_MIN``, none
   within ``NEAR_ONE`` of 1 (the common velocity's mode, exactly 1 or moved by the clock
   sync's error in proportion to the scale, so of one sign at every scale) and none
   with another root within ``GAP_MIN`` (the clusters: the filter's error modes near
   0.985, the real roots near ``exp(-k1/k2 P T)`` of the well coupled modes), each
   refined with its null vectors. A root whose first-order reach over all the walk's
   pieces, tripled, leaves it inside is dropped (``_Walk._prune``).
2. The walk goes down from the piece of scale 1 to scale 0, then up to its end. At each
   piece every tracked root is predicted; the piece passes when ``|mu_pred| +
   min(L, SECOND L^2 / gap) < 1`` for all of them (``L``: the summed moduli of the
   first-order contributions; ``gap``: the distance to the nearest other root), the
   error allowance the tests measure; elsewhere the root is refined at that piece
   (exact), its new anchor. A root Newton does not come back to (or that lands on a
   neighbour or the translation's 1) sends the walk to the whole spectrum there, and
   every root is tracked anew. Above scale 1 the whole spectrum is taken again every
   ``REFRESH`` of scale.
3. The first piece with a refined root on or outside the unit circle is the margin; the
   whole spectrum at the piece before it must be stable, else a root this walk did not
   track is the culprit, and the walk goes down again from there with it tracked.

What this takes on trust beyond ``asbuilt``: that a root not tracked (or dropped by
the prune) does not leave the unit disk and come back in between two whole spectra; the
check before the margin catches one that leaves and stays out. On the fleets ``asbuilt``
finishes, verdicts agree to the last digit of the margin
(``tests/analysis/test_asbuilt_sparse.py``, ``tools/bench/bench_asbuilt_large.py``).
The whole spectrum stays dense: a fleet whose period map exceeds ``DENSE_GLOBAL`` states
(a ring of 200 robots at 50 Hz is within, one of 1000 has 12,000) is refused with
AnalysisError.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection

import numpy as np
from numpy.typing import NDArray

from fleet.analysis.asbuilt import (
    UNIT_TOL,
    AsBuiltVerdict,
    LoopRadius,
    MarginResult,
    TimingDraw,
    _breakpoints,
    _cap,
    _quotient,
    _zetas,
    plants_of,
    timing_draws,
    verdict_of,
    with_timing,
)
from fleet.analysis.loop_model import LoopPlant, ntp_clock_errors
from fleet.analysis.period_map import period_map
from fleet.analysis.stability import one_blas_thread
from fleet.analysis.tick_model import (
    CharMatrix,
    Law,
    Lifted,
    Pencil,
    RobotBlocks,
    char_matrix,
    law_reads,
    lifted,
    pencil,
    robot_blocks,
)
from fleet.analysis.tick_roots import Root, changes, first_order, predict, predict_path, refine
from fleet.analysis.topology import Topology
from fleet.config import FleetConfig
from fleet.errors import AnalysisError

__all__ = ["SPARSE_FROM_ROBOTS", "asbuilt_verdict", "config_verdict", "fleet_config_verdict"]

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]
IntArray = NDArray[np.int64]

# Roots at scale 1 with a smaller modulus are not tracked (module doc).
TRACK_MIN = 0.8
# Roots this close to 1 are not tracked: the common velocity's mode (exactly 1, or
# moved by the clock sync's error in proportion to the scale, so of one sign at every
# scale), next to the translation's fixed 1 (module doc).
NEAR_ONE = 1e-3
# Tracked roots above this modulus are kept on every walk (others: _Walk._prune).
KEEP = 0.95
# A root with another this near (relative) is not tracked: in a cluster (the filter's
# error modes, the real roots near exp(-k1/k2 P T) of the well coupled modes) Newton and
# the first-order step cannot tell one root from the next.
GAP_MIN = 2e-3
# Newton runs on the pencil (no poles) within this distance of a robot's own pole.
POLE_NEAR = 1e-2
# Above scale 1 the whole spectrum is taken again every REFRESH of scale.
REFRESH = 0.75
# The first-order error is taken as at most SECOND reach^2 / gap (module doc).
SECOND = 8.0
# The whole spectrum is taken densely (measured, one core: 0.1 s at 590 states, 0.3 s
# at 860); above this many states the verdict is refused (module doc).
DENSE_GLOBAL = 3000
# Pieces predicted per call.
BLOCK = 64


# --------------------------------------------------------------------------- one draw


class _Draw:
    """One timing draw of a fleet: the robots' blocks and the links' timing."""

    def __init__(self, topo: Topology, k1: float, k2: float, plants: Sequence[LoopPlant],
                 draw: TimingDraw, self_delay: str, k3: float) -> None:
        self.topo, self.k1, self.k2, self.k3 = topo, k1, k2, k3
        self.self_delay = self_delay
        self.draw = draw
        self.plants = with_timing(plants, draw)
        self.period_s = self.plants[0].period_s
        self.clock_error = ntp_clock_errors(topo)
        self.blocks: RobotBlocks = robot_blocks(self.plants)
        self.lift: Lifted = lifted(self.blocks)
        poles = np.linalg.eigvals(self.lift.Abar).ravel()
        poles = poles[np.abs(poles) > 1e-6]
        self.poles = np.unique(np.round(poles, 12))
        self.span = self.blocks.ticks * self.period_s
        # the common velocity is neutral (its eigenvalue 1 set aside) only without damping
        self.neutral = self_delay == "matched" and k3 == 0.0

    def law(self, scales: Sequence[float] | FloatArray, zeta: float) -> Law:
        return law_reads(self.topo, self.draw.phases, self.period_s, self.clock_error,
                         scales, self.k1, self.k2, zeta, self.self_delay, self.k3)

    def spectrum(self, law: Law) -> tuple[ComplexArray, LoopRadius]:
        """Every non-zero eigenvalue of the monodromy off the consensus subspace, by
        ``asbuilt``'s rules, taken on the period map (the same ones, on fewer states),
        and the verdict on them (AnalysisError above DENSE_GLOBAL states)."""
        pm = period_map(char_matrix(self.lift, law), self.blocks.pos)
        if pm.size > DENSE_GLOBAL:
            raise AnalysisError(
                f"the as-built verdict of {self.topo.n} robots needs whole spectra of "
                f"{pm.size} states (robots and the reads owed from earlier periods), above "
                f"the {DENSE_GLOBAL} this analysis takes; judge the fleet with --plant "
                "ideal, or a part of it")
        eigs: ComplexArray = np.linalg.eigvals(
            _live(_quotient(pm.matrix, pm.translation))).astype(complex)
        if self.neutral and eigs.size:
            k = int(np.argmin(np.abs(eigs - 1.0)))
            if abs(eigs[k] - 1.0) < UNIT_TOL:
                eigs = np.delete(eigs, k)
        return eigs, self.radius(eigs, law)

    def states(self, law: Law) -> int:
        """The monodromy's size on the live slots (``asbuilt``'s ``states``)."""
        need = np.zeros(self.topo.n, dtype=np.int64)
        used = law.weight[0] != 0.0
        np.maximum.at(need, law.robot[used], law.back[0][used])
        return int(self.blocks.size.sum() + 2 * need.sum())

    def radius(self, eigs: ComplexArray, law: Law) -> LoopRadius:
        """The verdict on these roots (the largest modulus), as ``asbuilt._radius``."""
        states = self.states(law)
        if not eigs.size:
            return LoopRadius(0.0, 0j, -math.inf, 0.0, states)
        k = int(np.argmax(np.abs(eigs)))
        lam = complex(eigs[k])
        radius = abs(lam)
        real = math.log(radius) / self.span if radius > 0 else -math.inf
        return LoopRadius(radius, lam, real, abs(math.atan2(lam.imag, lam.real)) / self.span,
                          states)

    def system(self, cm: CharMatrix, mu: complex) -> CharMatrix | Pencil:
        """The characteristic matrix, or its pencil near a robot's own pole."""
        if np.min(np.abs(self.poles - mu)) < POLE_NEAR:
            return pencil(cm)
        return cm


def _live(phi: FloatArray) -> FloatArray:
    """``phi`` without the slots whose column is zero (a command no dead time reads, a
    sample overwritten before use): each such slot only adds the eigenvalue 0, and its
    row then no longer matters."""
    keep = np.any(phi != 0.0, axis=0)
    if keep.all():
        return phi
    out: FloatArray = phi[np.ix_(keep, keep)]
    return out


# --------------------------------------------------------------------------- tracking


@dataclass
class _Track:
    """A tracked root and its anchor: the law it was refined at, and its table."""

    root: Root
    back: IntArray
    weight: FloatArray
    K: ComplexArray
    gap: float  # distance to the nearest other root when last seen whole


def _select(eigs: ComplexArray) -> list[tuple[complex, float]]:
    """The roots to track (module doc) and each one's distance to the nearest other:
    one of each conjugate pair, modulus at least TRACK_MIN, none with another within
    GAP_MIN."""
    cand = eigs[(np.abs(eigs) >= TRACK_MIN) & (eigs.imag >= -1e-12)
                & (np.abs(eigs - 1.0) >= NEAR_ONE)]
    out: list[tuple[complex, float]] = []
    for mu in cand:
        dist = np.abs(eigs - mu)
        # itself, and its conjugate when that is near (a root close to the real axis)
        others = dist[(dist > 1e-12 * abs(mu)) & (np.abs(eigs - np.conj(mu)) > 1e-12 * abs(mu))]
        gap = float(others.min()) if others.size else 1.0
        if gap < GAP_MIN * abs(mu):
            continue
        out.append((complex(mu), gap))
    return out


class _Walk:
    """The margin walk of one draw at one zeta."""

    def __init__(self, d: _Draw, zeta: float) -> None:
        self.d, self.zeta = d, zeta
        self.tracks: list[_Track] = []
        self.max_back = 0
        # what the walk cost (for benches): whole spectra taken, roots refined
        self.global_evals = 0
        self.refines = 0

    # -- roots

    def _track(self, law: Law, mus: Sequence[complex], u0: Sequence[ComplexArray | None],
               reach: Sequence[float]) -> list[Root | None]:
        out: list[Root | None] = []
        cm = char_matrix(self.d.lift, law) if mus else None
        for mu, u, rch in zip(mus, u0, reach, strict=True):
            self.refines += 1
            assert cm is not None
            system = self.d.system(cm, mu)
            guess = u if u is not None and u.size == system.dim else None
            root = refine(system, mu, guess, reach=rch)
            out.append(root)
        return out

    def _anchor(self, law: Law, root: Root, gap: float) -> _Track:
        return _Track(root, law.back[0].copy(), law.weight[0].copy(),
                      first_order(root, law, self.max_back), gap)

    def start(self, law: Law, max_back: int) -> LoopRadius:
        """The whole spectrum at ``law`` (scale 1): the radius, and the tracked roots."""
        self.max_back = max_back
        eigs, radius = self.d.spectrum(law)
        self.global_evals += 1
        self._reselect(law, eigs)
        return radius

    def _reselect(self, law: Law, eigs: ComplexArray) -> None:
        chosen = _select(eigs)
        mus = [m for m, _ in chosen]
        roots = self._track(law, mus, [None] * len(mus),
                            [1e-6 * max(1.0, abs(m)) + 1e-9 for m in mus])
        self.tracks = [self._anchor(law, r, g) for r, (_, g) in zip(roots, chosen, strict=True)
                       if r is not None]

    # -- the walk

    def _pieces(self, cap: float) -> tuple[FloatArray, FloatArray]:
        d = self.d
        points = _breakpoints(d.topo, d.draw.phases, d.period_s, cap)
        starts = np.concatenate([[0.0], points])
        ends = np.concatenate([points, [cap]])
        probes = np.where(np.arange(len(starts)) > 0,
                          starts + 1e-9 * np.maximum(1.0, ends - starts),
                          np.minimum(1e-6, 0.5 * ends))
        return starts, probes

    def _exact_at(self, law: Law, hits: list[int], mu_hat: ComplexArray,
                  reach: FloatArray) -> LoopRadius | None:
        """Refine the roots ``hits`` at ``law`` from their predictions and re-anchor
        them: the verdict on the refined ones (the others are inside by their
        predictions); None when a root was lost (Newton did not come back to it)."""
        roots = self._track(law, [complex(mu_hat[c]) for c in hits],
                            [self.tracks[c].root.u for c in hits],
                            [4.0 * float(reach[c]) + 0.5 * self.tracks[c].gap for c in hits])
        if any(root is None for root in roots):
            return None
        # Newton may come to another root than the one meant: its neighbour, tracked too,
        # or the translation's 1 (a root of F, not of the quotient): then the one meant
        # is no longer followed
        others = [t.root.mu for k, t in enumerate(self.tracks) if k not in hits]
        found = [r.mu for r in roots if r is not None]
        for k, m in enumerate(found):
            near = [*others, *found[:k], 1.0]
            if any(abs(m - x) < 1e-9 * max(1.0, abs(x)) for x in near):
                return None
        for c, root in zip(hits, roots, strict=True):
            assert root is not None
            gap = self.tracks[c].gap
            apart = [float(abs(root.mu - t.root.mu)) for k, t in enumerate(self.tracks)
                     if k != c]
            self.tracks[c] = self._anchor(law, root, min([gap, *apart]))
        return self.d.radius(np.array([r.mu for r in roots if r is not None]), law)

    def _judge(self, probes: FloatArray, order: IntArray, stop_first: bool
               ) -> list[tuple[int, LoopRadius]]:
        """Walk the pieces in ``order``; the ones found not stable, each with the
        verdict there (all of them, or up to the first with ``stop_first``)."""
        unstable: list[tuple[int, LoopRadius]] = []
        pos = 0
        while pos < len(order):
            blk = order[pos:pos + BLOCK]
            law = self.d.law(probes[blk], self.zeta)
            ch = changes(law.back, law.weight)
            need = np.zeros((len(self.tracks), len(blk)), dtype=bool)
            preds = []
            for c, tr in enumerate(self.tracks):
                dmu, reach = predict_path(tr.K, tr.back, tr.weight, law.back, law.weight, ch)
                mu_hat = tr.root.mu + dmu
                # second order: about reach^2 / gap (measured on the bench fleets: at
                # most half of that), never more than the reach itself
                bound = np.abs(mu_hat) + np.minimum(reach, SECOND * reach**2 / tr.gap)
                need[c] = bound >= 1.0 - 1e-9
                preds.append((mu_hat, reach))
            hit = np.flatnonzero(need.any(axis=0))
            if not hit.size:
                pos += len(blk)
                continue
            k = int(hit[0])
            row = law.row(k)
            cs = [c for c in range(len(need)) if need[c, k]]
            here = self._exact_at(row, cs,
                                  np.array([preds[c][0][k] for c in range(len(preds))]),
                                  np.array([preds[c][1][k] for c in range(len(preds))]))
            if here is None:
                here = self._respread(row)
            if not here.stable:
                unstable.append((int(blk[k]), here))
                if stop_first:
                    return unstable
            pos += k + 1
        return unstable

    def _respread(self, law: Law) -> LoopRadius:
        """The whole spectrum at this piece, every root tracked anew from it (a root lost
        between anchors, or a refresh); the verdict there."""
        eigs, here = self.d.spectrum(law)
        self.global_evals += 1
        self._reselect(law, eigs)
        return here

    def margin(self, cap: float, anchor_scale: float) -> MarginResult:
        """The first piece up to ``cap`` that is not stable (``asbuilt``'s walk)."""
        starts, probes = self._pieces(cap)
        n = len(starts)
        first = int(np.searchsorted(starts, anchor_scale, side="right")) - 1
        first = min(max(first, 0), n - 1)
        self._prune(probes)
        saved = list(self.tracks)
        down = self._judge(probes, np.arange(first, -1, -1), stop_first=False)
        self.tracks = saved
        if down:
            found = min(down, key=lambda kr: kr[0])
        else:
            up = self._up(probes, first + 1, anchor_scale)
            if up is None:
                return MarginResult(math.inf, None, None, n)
            found = up
        return self._confirm(starts, probes, *found)

    def _up(self, probes: FloatArray, first: int, scale: float
            ) -> tuple[int, LoopRadius] | None:
        """The first unstable piece from ``first`` up, the whole spectrum taken anew
        every REFRESH of scale (roots deep inside at scale 1 may come out far above it)."""
        k = first
        n = len(probes)
        while k < n:
            end = int(np.searchsorted(probes, scale + REFRESH, side="right"))
            end = min(max(end, k + 1), n)
            up = self._judge(probes, np.arange(k, end), stop_first=True)
            if up:
                return up[0]
            if end >= n:
                return None
            here = self._respread(self.d.law(probes[end:end + 1], self.zeta))
            if not here.stable:
                return end, here
            self._prune(probes[end:])
            k, scale = end + 1, float(probes[end])
        return None

    def _prune(self, probes: FloatArray) -> None:
        """Drop the tracked roots that cannot come near the circle on this walk: their
        first-order reach over all its pieces, tripled, leaves them inside."""
        if not self.tracks:
            return
        most = np.zeros(len(self.tracks))
        for pos in range(0, len(probes), 4 * BLOCK):
            law = self.d.law(probes[pos:pos + 4 * BLOCK], self.zeta)
            for c, tr in enumerate(self.tracks):
                _, reach = predict(tr.K, tr.back, tr.weight, law.back, law.weight)
                most[c] = max(most[c], float(reach.max()))
        self.tracks = [tr for c, tr in enumerate(self.tracks)
                       if abs(tr.root.mu) >= KEEP or abs(tr.root.mu) + 3.0 * most[c] >= 1.0]

    def _confirm(self, starts: FloatArray, probes: FloatArray, k: int, at: LoopRadius
                 ) -> MarginResult:
        """The margin at piece k, checked: the whole spectrum at the piece before must
        be stable; if it is not, a root no one tracked is out already, and the walk goes
        down again from there with it tracked."""
        for _ in range(8):
            if k == 0:
                return MarginResult(float(starts[0]), None, at, 1)
            law_b = self.d.law(probes[k - 1:k], self.zeta)
            eigs_b, before = self.d.spectrum(law_b)
            self.global_evals += 1
            if before.stable:
                return MarginResult(float(starts[k]), None, at, k + 1)
            self._reselect(law_b, eigs_b)
            down = self._judge(probes, np.arange(k - 2, -1, -1), stop_first=False)
            k, at = min(down, key=lambda kr: kr[0]) if down else (k - 1, before)
        raise AssertionError("the margin walk did not settle")


# --------------------------------------------------------------------------- verdict


def asbuilt_verdict(
    topo: Topology,
    k1: float,
    k2: float,
    zeta_range: tuple[float, float],
    plants: Sequence[LoopPlant],
    self_delay: str = "matched",
    *,
    timing: TimingDraw | None = None,
    draws: int = 6,
    scale_cap: float = 20.0,
    k3: float = 0.0,
    workers: int = 1,
) -> AsBuiltVerdict:
    """:func:`fleet.analysis.asbuilt.asbuilt_verdict`, judged as the module doc says.

    The draws are walked in :data:`CHAINS` chains (every other draw), each stopping its
    walks at the least margin of its own chain so far; the verdict is then put together
    as ``asbuilt``'s one chain would have found it (:func:`_as_one_chain`), so it does
    not depend on ``workers``: with 2 or more, the second chain runs in a child
    process beside the first."""
    candidates = [timing] if timing is not None else timing_draws(topo.n, plants[0].period_s,
                                                                 draws)
    job = _Job(topo, k1, k2, zeta_range, tuple(plants), self_delay, scale_cap, k3,
               timing is not None)
    chains = [list(enumerate(candidates))[c::CHAINS] for c in range(CHAINS)]
    chains = [c for c in chains if c]
    judged = _walk_chains(job, chains, workers)
    return _as_one_chain(judged, candidates, zeta_range, scale_cap, timing is not None)


# The draws are walked in this many chains (asbuilt_verdict); two, for the two cores of
# the machines the fleet is run from.
CHAINS = 2


@dataclass(frozen=True)
class _Job:
    """What every chain walks: the fleet, its gains and plants, and where walks end."""

    topo: Topology
    k1: float
    k2: float
    zeta_range: tuple[float, float]
    plants: tuple[LoopPlant, ...]
    self_delay: str
    scale_cap: float
    k3: float
    fixed: bool  # one given timing: no walk stops at another's margin


@dataclass(frozen=True)
class _Judged:
    """One draw at one zeta: the radius at the configured delays, and the margin its
    walk found below its cap (inf: none) with the frequency lost there."""

    draw: int
    zeta_index: int
    zeta: float
    now: LoopRadius
    margin: float
    frequency: float


def _walk_chain(job: _Job, chain: Sequence[tuple[int, TimingDraw]]) -> list[_Judged]:
    """Walk a chain's draws in order, each draw's zetas from the largest (whose margin
    is the least, as a rule: the walks after it stop early). A walk stops a hair
    (:data:`TIE`) past the least margin of the chain's earlier draws and of its own
    draw so far, so that it still finds a margin equal to it (:func:`_as_one_chain`
    needs the ties)."""
    with one_blas_thread():
        out: list[_Judged] = []
        best = math.inf
        s_max = max(1.0, job.scale_cap)
        zetas = _zetas(*job.zeta_range)
        for index, draw in chain:
            d = _Draw(job.topo, job.k1, job.k2, job.plants, draw, job.self_delay, job.k3)
            for zi in reversed(range(len(zetas))):
                zeta = zetas[zi]
                walk = _Walk(d, zeta)
                deepest = d.law([s_max], zeta).back.max(initial=0)
                now = walk.start(d.law([1.0], zeta), int(deepest) + 2)
                cap = job.scale_cap if job.fixed else min(job.scale_cap, best * (1.0 + TIE))
                res = walk.margin(min(cap, s_max), 1.0)
                best = min(best, res.scale)
                out.append(_Judged(index, zi, zeta, now, res.scale,
                                   res.at.frequency if res.at is not None else 0.0))
        return out


# A walk's cap lies this far (relative) past the least margin it knows of (_walk_chain).
TIE = 1e-6


def _walk_chains(job: _Job, chains: list[list[tuple[int, TimingDraw]]],
                 workers: int) -> list[_Judged]:
    """With ``workers`` of 2 or more, every chain but the first in a forked child
    process each and the first here; else, or where processes cannot be forked (a
    spawned child would import the caller's main module again, which a script without a
    main guard does not allow), one after the other. The children ignore Ctrl-C: the
    caller ends them when it leaves early."""
    import multiprocessing as mp

    if workers < 2 or len(chains) < 2 or "fork" not in mp.get_all_start_methods():
        return [w for chain in chains for w in _walk_chain(job, chain)]
    ctx = mp.get_context("fork")
    children = []
    try:
        for chain in chains[1:]:
            recv, send = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_child, args=(job, chain, send), daemon=True,
                               name="asbuilt-chain")
            proc.start()
            send.close()
            children.append((proc, recv))
        out = _walk_chain(job, chains[0])
        for proc, recv in children:
            try:
                ok, got = recv.recv()
            except EOFError:
                proc.join()
                raise AnalysisError(
                    f"the as-built verdict's second walk ended without its result (exit "
                    f"{proc.exitcode}); run it again, or with one process") from None
            if not ok:
                raise got
            out += got
        for proc, _ in children:
            proc.join()
        return out
    finally:
        for proc, recv in children:
            if proc.exitcode is None:  # left early (Ctrl-C, an error here)
                proc.terminate()
                proc.join()
            recv.close()


def _child(job: _Job, chain: Sequence[tuple[int, TimingDraw]], conn: Connection) -> None:
    import os
    import signal
    import threading

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()

    def orphaned() -> None:
        # a caller killed outright (SIGTERM, SIGKILL) cannot end its child: it ends itself
        while os.getppid() == parent:
            time.sleep(0.2)
        os._exit(1)

    threading.Thread(target=orphaned, name="parent-watch", daemon=True).start()
    try:
        conn.send((True, _walk_chain(job, chain)))
    except Exception as exc:  # the caller raises it
        conn.send((False, exc))
    finally:
        conn.close()


def _as_one_chain(judged: list[_Judged], candidates: Sequence[TimingDraw],
                  zeta_range: tuple[float, float], scale_cap: float, fixed: bool
                  ) -> AsBuiltVerdict:
    """The verdict of ``asbuilt``'s walk: one chain over every draw in order, each
    draw's zetas from the least, every walk stopped at the least margin before it.

    A walk stopped at a cap is the same walk as one stopped higher, cut short: it finds
    the same margin when that lies below the lower cap, and none otherwise. So a walk
    whose cap was at least the one chain's gives what the one chain's would. A walk
    whose cap was lower and found none stopped past a margin of its own draw (a larger
    zeta's, walked first): its own margin lies above that one, so it can be neither its
    draw's least nor the verdict's, and counts as none."""
    worst_now: tuple[LoopRadius, float, str] | None = None
    margin_best: tuple[float, float, str] = (math.inf, zeta_range[0], candidates[0].name)
    frequency = 0.0
    per_draw = [math.inf] * len(candidates)
    for w in sorted(judged, key=lambda j: (j.draw, j.zeta_index)):
        name = candidates[w.draw].name
        if worst_now is None or w.now.radius > worst_now[0].radius:
            worst_now = (w.now, w.zeta, name)
        cap = scale_cap if fixed else min(scale_cap, margin_best[0])
        margin = w.margin if w.margin < cap else math.inf
        per_draw[w.draw] = min(per_draw[w.draw], margin)
        if margin < margin_best[0]:
            margin_best = (margin, w.zeta, name)
            frequency = w.frequency
    return verdict_of(worst_now, per_draw, margin_best, frequency, scale_cap, len(candidates))


def config_verdict(cfg: FleetConfig, topo: Topology | None = None,
                   ideal_margin: float = math.inf,
                   margin_cap: float | None = None, workers: int = 1) -> AsBuiltVerdict:
    """:func:`fleet.analysis.asbuilt.config_verdict` on this module's walk."""
    topo = topo or Topology.from_config(cfg)
    cap = _cap(ideal_margin, margin_cap)
    return asbuilt_verdict(
        topo, cfg.gains.k1, cfg.gains.k2, (cfg.fleet.noise_floor, cfg.fleet.noise_bound),
        plants_of(cfg), cfg.fleet.self_delay, scale_cap=cap, k3=cfg.gains.k3,
        workers=workers,
    )


# From this many robots the walk above beats asbuilt.py's dense one (digraph5: 0.75-2 s
# against 6.3 s; the physical experiment's four robots: about even, so they keep the
# dense walk, the one the emulator bisections were judged against).
SPARSE_FROM_ROBOTS = 5


def fleet_config_verdict(cfg: FleetConfig, topo: Topology | None = None,
                         ideal_margin: float = math.inf,
                         margin_cap: float | None = None, workers: int = 1) -> AsBuiltVerdict:
    """The as-built verdict on ``cfg``'s delays by the walk that suits its size: this
    module's from :data:`SPARSE_FROM_ROBOTS` robots (``workers`` processes at most),
    :mod:`fleet.analysis.asbuilt`'s below. Both give the same verdict
    (tests/analysis/test_asbuilt_sparse.py)."""
    from fleet.analysis import asbuilt

    topo = topo or Topology.from_config(cfg)
    if topo.n >= SPARSE_FROM_ROBOTS:
        return config_verdict(cfg, topo, ideal_margin, margin_cap, workers)
    return asbuilt.config_verdict(cfg, topo, ideal_margin, margin_cap)
