"""The plan of a simulation: everything the engine needs that follows from the problem
and the options alone (the step, the axes to integrate, the law's tables, block and
buffer lengths, the output grid, which path runs), worked out by pure functions."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleet.analysis.sim.law import (
    TINY_DELAY_STEPS,
    DelayedTaps,
    InstantPart,
    delayed_taps,
    instant_part,
    tap_list,
)
from fleet.analysis.sim.problem import (
    FloatArray,
    IntArray,
    NoiseSpec,
    SimOptions,
    SimProblem,
    fixed_zeta,
)
from fleet.analysis.sim.result import spread

BUFFER_ELEMS = 1 << 19  # aim for the ring buffer's free space (amortises the shifts)
_BLOCK_ELEMS = 1 << 16  # cap on the doubles of one per-block array: keeps a block in cache
_NOISE_CHUNK_ELEMS = 1 << 16
_FAST_MAX_CLASSES = 8  # more distinct delay fractions: the general path
_FAST_MAX_ROWS = 256  # robots x runs x axes above this: the general path (as fast there)
_FAST_MAX_BLOCK = 64  # steps per fast-path block (its map is dense in time)
# the lifted block map (FastExact's) has 3 n B rows and n (2 hist + 1) columns; up to
# this many entries one product beats the sparse and dense steps
_LIFT_MAX_ENTRIES = 1 << 15
_FF_TOL = 1e-10  # fast-forward: disagreement below this times the run's length scale


@dataclass(frozen=True)
class FastPlan:
    """The fast exact path, taking over from grid index ``start``."""

    start: int
    block: int  # steps per block: the block map costs O(block^2) per robot
    lifted: bool  # each block as one product with the lifted map (small fleets)
    z: float  # the constant zeta


@dataclass(frozen=True)
class FastForwardPlan:
    """When to stop integrating: disagreement below ``tol`` over ``window`` steps."""

    tol: float
    window: int
    z: float  # the constant zeta (for the stability check)


@dataclass(frozen=True, eq=False)
class SimPlan:
    """How one simulation runs.

    ``axes``: the axes integrated (the others start, and stay, in consensus motion).
    ``sample_every``: steps per controller period (0: continuous control). ``block``:
    steps advanced at once (a block reads only history); ``hist``: history rows a block
    reads; ``buffer_len``: rows of the ring buffers. ``out_idx``: the grid indices
    output. ``noisy``: measurement noise is drawn; ``left_slopes``: u jumps at grid
    points, so the history also keeps each grid point's slope from the left.
    ``zeroed_delays``: link delays below dt/16, treated as zero.
    """

    problem: SimProblem
    options: SimOptions
    h: float  # the step used (at most dt)
    steps: int  # steps to the end of the run
    sample_every: int
    axes: IntArray
    instant: InstantPart
    taps: DelayedTaps
    block: int
    hist: int
    buffer_len: int
    out_idx: IntArray
    memory_bytes: int  # estimated size of the run's arrays
    sigma_s: float  # measurement noise on s = k1 (x - F) + k2 v
    noisy: bool
    noise_chunk: int  # steps of measurement noise drawn at once
    left_slopes: bool
    fixed_zeta: float | None  # zeta of every step; None when random
    check_every: int  # blocks between divergence (and fast-forward) checks
    fast: FastPlan | None
    fast_forward: FastForwardPlan | None
    zeroed_delays: int
    method: str  # SimResult.method before any fast-forward

    @property
    def n(self) -> int:
        return self.problem.n

    @property
    def runs(self) -> int:
        return self.options.runs

    @property
    def n_axes(self) -> int:
        return int(self.axes.size)

    @property
    def cols(self) -> int:
        """Runs times active axes: the columns of one robot's state."""
        return self.options.runs * int(self.axes.size)

    @property
    def sampled(self) -> bool:
        return self.options.sampled_rate_hz is not None

    @property
    def const_zeta(self) -> bool:
        return self.fixed_zeta is not None


def axes_to_integrate(problem: SimProblem, noise: NoiseSpec) -> tuple[int, ...]:
    """The axes on which the robots do not start in consensus motion.

    On the others (same x - F, same v; at rest for "none", whose fresh own state would
    lead a moving neighbour) the fleet stays in exact consensus motion without
    measurement noise (the common velocity decaying at the rate k3): no need to
    simulate them.
    """
    y0_all = problem.x0 - problem.offsets
    v0_all = problem.v0
    matched = problem.self_delay == "matched"
    active = []
    for a in range(2):
        frozen = (
            noise.measurement_sigma == 0
            and bool(np.all(y0_all[:, a] == y0_all[0, a]))
            and bool(np.all(v0_all[:, a] == v0_all[0, a]))
            and (matched or v0_all[0, a] == 0.0)
        )
        if not frozen:
            active.append(a)
    return tuple(active)


def build_plan(problem: SimProblem, options: SimOptions, axes: tuple[int, ...]) -> SimPlan:
    """The plan of ``problem`` under ``options``, integrating ``axes`` (normally
    :func:`axes_to_integrate`'s)."""
    n = problem.n
    matched = problem.self_delay == "matched"
    noise = options.noise
    tg, src, w, tau = problem.edges()
    tiny = tau < options.dt * TINY_DELAY_STEPS
    h, steps, sample_every = _step(tau[~tiny], options)
    instant = instant_part(n, matched, (tg, src, w), tiny)
    dl = ~tiny
    taps = delayed_taps(n, tap_list(matched, (tg[dl], src[dl], w[dl], tau[dl]), h), h)
    A = len(axes)
    CA = options.runs * A
    per_step = n * max(CA, 1)
    block, hist, buffer_len = _block_and_buffer(per_step, A, steps, taps)
    out_idx = _output_grid(options, h, steps)
    memory = (
        3 * buffer_len * per_step * 8
        + 2 * out_idx.size * n * options.runs * 2 * 8
        + 40 * block * max(n, taps.n_taps) * max(CA, 1) * 8
    )
    sampled = options.sampled_rate_hz is not None
    sigma_s = problem.k1 * noise.measurement_sigma
    noisy = bool(sigma_s > 0 and A)
    left_slopes = bool(A and (sampled or noise.random_zeta or sigma_s > 0))
    z_const = fixed_zeta(noise)
    fast = None
    if (
        A
        and matched
        and instant.kind == "zero"
        and problem.k3 == 0.0
        and not sampled
        and z_const is not None
        and not noisy
        and not left_slopes
        and _fast_fits(n * CA, taps)
    ):
        fast = _fast_plan(n, taps, block, hist, steps, z_const)
    ff = None
    if (
        options.fast_forward
        and A
        and z_const is not None
        and noise.measurement_sigma == 0
        and not sampled
    ):
        ff = _fast_forward_plan(problem, hist + (block if fast is None else fast.block), z_const)
    path = _path(A, sampled, instant.kind, fast, problem.k3 != 0.0)
    return SimPlan(
        problem=problem,
        options=options,
        h=h,
        steps=steps,
        sample_every=sample_every,
        axes=np.array(axes, dtype=np.intp),
        instant=instant,
        taps=taps,
        block=block,
        hist=hist,
        buffer_len=buffer_len,
        out_idx=out_idx,
        memory_bytes=memory,
        sigma_s=sigma_s,
        noisy=noisy,
        noise_chunk=max(1, _NOISE_CHUNK_ELEMS // per_step),
        left_slopes=left_slopes,
        fixed_zeta=z_const,
        # divergence (and fast-forward) checks every few blocks, about every 0.5 s: an
        # unstable mode would need a growth rate of ~1000/s to overflow in between
        check_every=max(1, min(16, int(0.5 / max(block * h, 1e-12)))),
        fast=fast,
        fast_forward=ff,
        zeroed_delays=int(np.sum(tiny & (tau > 0))),
        method=_method(problem, path, h, block if fast is None else fast.block, taps, A),
    )


def _step(slow: FloatArray, options: SimOptions) -> tuple[float, int, int]:
    """(h, steps, steps per controller period or 0): at most dt, at most the smallest
    (non-tiny) delay ``slow``, and a whole number of steps per period when sampled."""
    dt, duration = options.dt, options.duration
    h_target = dt
    if slow.size and float(slow.min()) < dt:
        h_target = float(slow.min())
    if options.sampled_rate_hz is None:
        steps = max(1, math.ceil(duration / h_target - 1e-9))
        return duration / steps, steps, 0
    period = 1.0 / options.sampled_rate_hz
    r = max(1, math.ceil(period / h_target - 1e-9))
    h = period / r
    return h, max(1, math.ceil(duration / h - 1e-9)), r


def _block_and_buffer(
    per_step: int, n_axes: int, steps: int, taps: DelayedTaps
) -> tuple[int, int, int]:
    """(block, history rows, buffer rows): a block of B steps reads only history if
    B <= m_min; small enough that a block's arrays stay in cache."""
    b_cap = max(4, _BLOCK_ELEMS // per_step)
    if n_axes == 0:
        block = steps
    elif taps.m_min > 0:
        block = max(1, min(taps.m_min, b_cap))
    else:
        block = b_cap
    hist = taps.m_max + 2
    chunk = max(block, min(4096, BUFFER_ELEMS // per_step))
    return block, hist, hist + chunk + 1


def _output_grid(options: SimOptions, h: float, steps: int) -> IntArray:
    """The grid indices output: one every ``output_dt``, else ``n_out`` evenly spread."""
    if options.output_dt is not None:
        stride = max(1, round(options.output_dt / h))
        idx = np.arange(0, steps + 1, stride, dtype=np.intp)
        if idx[-1] != steps:
            idx = np.append(idx, steps)
        return idx
    return np.unique(np.round(np.linspace(0.0, steps, max(2, options.n_out))).astype(np.intp))


def _lift_size(n: int, hist: int, B: int) -> int:
    return 3 * n * B * n * (2 * hist + 1)


def _fast_fits(rows: int, taps: DelayedTaps) -> bool:
    """Whether the fast path suits ``rows`` (robots x runs x axes) and these taps."""
    t_node, t_th = taps.taps[0], taps.taps[4]
    return bool(
        t_node.size and np.unique(t_th).size <= _FAST_MAX_CLASSES and rows <= _FAST_MAX_ROWS
    )


def _fast_plan(
    n: int, taps: DelayedTaps, block: int, hist: int, steps: int, z: float
) -> FastPlan | None:
    """The fast path, from the first block start >= m_max + 2 (the blocks before read
    grid point 0, which keeps two slopes), if that is before the end."""
    start = -(-(taps.m_max + 2) // block) * block
    if start >= steps:
        return None
    fast_block = min(block, _FAST_MAX_BLOCK)
    lifted = _lift_size(n, hist, fast_block) <= _LIFT_MAX_ENTRIES
    return FastPlan(start=start, block=fast_block, lifted=lifted, z=z)


def _fast_forward_plan(problem: SimProblem, window: int, z: float) -> FastForwardPlan:
    """Fast-forward once in consensus, with a tolerance scaled to the run."""
    y0s = problem.x0 - problem.offsets
    spread0 = float(spread(y0s[None])[0])
    scale = max(1.0, spread0, float(np.abs(y0s).max()))
    return FastForwardPlan(tol=_FF_TOL * scale, window=window, z=z)


def _path(n_axes: int, sampled: bool, p_kind: str, fast: FastPlan | None,
          damped: bool = False) -> str:
    """The name of the integration path (in ``SimResult.method``). ``damped`` (k3 > 0):
    the own velocity is a fresh term of the law, which the paths for delayed terms only
    (``sampled-held``, ``blocked-exact``) do not have; it takes the paths of a fresh own
    state, where it joins the 2x2 exponential's damping (``blocked-expm-scan``)."""
    if n_axes == 0:
        return "analytic"
    if sampled:
        return "sampled-held" if p_kind == "zero" and not damped else "sampled-loop"
    if p_kind == "zero" and not damped:
        if fast is None:
            return "blocked-exact"
        return "blocked-exact-lifted" if fast.lifted else "blocked-exact-fast"
    if p_kind in ("zero", "diag"):
        return "blocked-expm-scan"
    return "rk4-loop"


def _method(
    problem: SimProblem, path: str, h: float, block: int, taps: DelayedTaps, n_axes: int
) -> str:
    """``SimResult.method``: the path and the numbers that explain its speed."""
    return (
        f"{problem.self_delay}/{path}: dt={h:.6g} s, "
        f"block={block} steps, "
        f"{len(taps.grid)} on-grid delay class(es), "
        f"{len(taps.frac_classes)} off-grid delay class(es), "
        f"{0 if taps.frac is None else taps.frac.node.size} gathered off-grid tap(s), "
        f"{n_axes} active axis(es)"
    )
