"""Numerical simulation of the paper's system (14): the MATLAB/Simulink part, in numpy.

Per axis (x and y are independent and run together as a trailing axis of size 2)::

    x_i' = v_i,   v_i' = u_i
    matched (eq. 14):  u_i(t) = -zeta(t) sum_j a_ij [k1 (x_i - x_j - (F_i - F_j)) + k2 (v_i - v_j)]
                                 with every state on the right taken at t - tau_ij
    none:              the same with the robot's own x_i(t), v_i(t) taken fresh

with a constant history (x0, v0) for t <= 0.

Method. The law only needs ``s = k1 (x - F) + k2 v`` of each robot, so the history is a
sliding buffer of ``s`` and its slope ``s' = k1 v + k2 u`` on the step grid, and ``s``
between grid points is their cubic Hermite interpolant. A *tap* is one robot's ``s``
seen through one delay. With ``m = floor(tau_min / dt)``, a block of ``m`` steps only
reads history (the method of steps, blocks of length tau_min), so a block is a few array
operations over all robots, runs and steps at once, with no loop over steps:

* taps whose delay is a whole number of steps are slices of the buffer; off-grid taps
  are grouped by their fraction of a step (same Hermite weights) and also read as
  slices, or, beyond 16 distinct fractions, gathered with precomputed indices; a
  ``scipy.sparse`` csr product sums them per robot, then the weights are applied;
* ``matched``: u over a step *is* the delayed interpolant, so v and s follow from the
  exact integrals of that piecewise cubic over each step (closed-form weights) and two
  prefix sums. The only approximation is the history interpolation: 4th order for a
  smooth history; the kinks a DDE carries (the solution's slope jumps at t = 0, its
  derivatives at tau, 2 tau, ...) fall inside a step when delays are off the grid and
  make it about 3rd order there (measured: 8e-9, 8e-10, 1.3e-10 m at dt = 4, 2, 1 ms on
  the paper's 4 robots, 10 s; on-grid delays: 1e-13 m at 1 ms). The slope jump at
  t = 0 is exact: that grid point keeps both one-sided slopes;
* ``none``: per robot a 2x2 linear ODE driven by the delayed neighbour terms, advanced
  with its exact matrix exponential (closed form, per distinct degree and zeta) and a
  3-point Gauss rule on a cubic that matches the forcing's end values and its first two
  moments over the step; the block's linear recurrence is solved by a log-depth
  parallel scan, also with a random zeta(t) (then one exponential per step and robot);
* ``sampled_rate_hz``: the digital controller; u is computed at t_k = k/f from the
  (delayed) states and held, and x, v integrate exactly under the held u. The step is
  shrunk so that 1/f is a whole number of steps. The sampled ``none`` model needs the
  fresh own state at each sample: a Python loop over samples, vectorised over steps;
* wherever u jumps at grid points (held samples, random zeta, held measurement noise)
  the buffer also keeps the slope from the left, so the interpolant stays exact;
* delays below dt shrink the step to the smallest delay; delays below dt/16 are treated
  as zero (logged). Zero delays make part of the law instantaneous: such runs fall back
  to classical RK4 per step, a Python loop over steps, with the delayed part still
  read from the history;
* an axis on which the robots start in consensus (and at rest for ``none``), without
  measurement noise, stays in exact consensus motion and is filled in, not simulated.

Noise: zeta(t) is held over each step (or sample); the Gaussian position measurement
noise is drawn fresh for every step and held over it; a delayed state carries the noise
of the sample that was broadcast (the latest at or before t - tau); the history before
t = 0 is noise-free. ``runs`` independent realisations run at once along a run axis.
A run whose |state| passes 1e100 is stopped (NaN from there on) and reported diverged.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.polynomial.polynomial as npoly
import scipy.sparse as sp
from numpy.typing import NDArray

from fleet.errors import SimulationError

try:  # scipy's csr x dense kernel, called directly: scipy's wrapper costs ~10 us per call
    from scipy.sparse._sparsetools import csr_matvecs as _csr_matvecs
except ImportError:  # pragma: no cover
    _csr_matvecs = None

if TYPE_CHECKING:
    from fleet.config import FleetConfig

__all__ = [
    "MAX_DT",
    "NoiseSpec",
    "SimProblem",
    "SimResult",
    "noise_from_config",
    "simulate",
    "spread",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]
SelfDelay = Literal["matched", "none"]
NoiseMode = Literal["none", "constant", "uniform", "gaussian"]

_log = logging.getLogger(__name__)

MAX_DT = 0.01
"""Largest step accepted (s): coarser steps would not resolve delays of tens of ms."""

_GRID_TOL = 1e-9  # a delay within this many steps of the grid counts as on the grid
_TINY_DELAY_STEPS = 1.0 / 16.0  # delays below dt/16 are treated as instantaneous
_DIVERGED = 1e100  # |state| beyond this is divergence: stop before overflow
_BLOCK_ELEMS = 1 << 16  # cap on the doubles of one per-block array: keeps a block in cache
_BUFFER_ELEMS = 1 << 19  # aim for the ring buffer's free space (amortises the shifts)
_MAX_BYTES = 4 << 30  # refuse runs whose arrays would exceed this
_ZETA_CHUNK = 4096  # zeta drawn in fixed chunks so a seed gives the same run for any block
_NOISE_CHUNK_ELEMS = 1 << 16
_FREEZE_CONSENSUS_AXES = True  # tests turn this off to run the integrator on such an axis

# Cubic Hermite basis on [0, 1] (ascending coefficients): value at 0, slope at 0,
# value at 1, slope at 1.
_H00 = np.array([1.0, 0.0, -3.0, 2.0])
_H10 = np.array([0.0, 1.0, -2.0, 1.0])
_H01 = np.array([0.0, 0.0, 3.0, -2.0])
_H11 = np.array([0.0, 0.0, -1.0, 1.0])
_GAUSS_X = np.array([0.5 - math.sqrt(15.0) / 10.0, 0.5, 0.5 + math.sqrt(15.0) / 10.0])
_GAUSS_W = np.array([5.0, 8.0, 5.0]) / 18.0


# ----------------------------------------------------------------------------- inputs


def _finite_number(value: object) -> bool:
    return (
        isinstance(value, int | float | np.integer | np.floating)
        and not isinstance(value, bool)
        and math.isfinite(float(value))
    )


def _float_array(value: Any, shape: tuple[int, ...], name: str, *, finite: bool) -> FloatArray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise SimulationError(f"{name}: not an array of numbers ({exc})") from None
    if arr.shape != shape:
        raise SimulationError(f"{name}: expected shape {shape}, got {arr.shape}")
    if finite and not np.all(np.isfinite(arr)):
        raise SimulationError(f"{name}: contains a non-finite number")
    return arr


def _frozen(arr: FloatArray) -> FloatArray:
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class SimProblem:
    """The system to simulate: graph with per-link delays, gains, initial state, formation.

    ``adjacency[i, j] = a_ij > 0``: robot i uses robot j's state, with delay
    ``delays[i, j]`` (seconds; ignored where there is no link). ``x0``, ``v0``,
    ``offsets`` are (n, 2): start position, start velocity, formation offset F_i.
    Arrays are copied to read-only float64 on construction; bad input raises
    :class:`~fleet.errors.SimulationError`.
    """

    ids: tuple[str, ...]
    adjacency: FloatArray
    delays: FloatArray
    k1: float
    k2: float
    x0: FloatArray
    v0: FloatArray
    offsets: FloatArray
    self_delay: SelfDelay = "matched"

    def __post_init__(self) -> None:
        ids = tuple(str(i) for i in self.ids)
        n = len(ids)
        if n == 0:
            raise SimulationError("a simulation needs at least one robot")
        if len(set(ids)) != n:
            raise SimulationError("robot ids must be unique")
        adj = _float_array(self.adjacency, (n, n), "adjacency", finite=True)
        if np.any(adj < 0):
            raise SimulationError("adjacency: weights must be >= 0")
        if np.any(np.diag(adj) != 0):
            raise SimulationError("adjacency: a robot cannot link to itself (diagonal must be 0)")
        link = adj > 0
        raw = _float_array(self.delays, (n, n), "delays", finite=False)
        delays = np.where(link, raw, 0.0)
        if not np.all(np.isfinite(delays)) or np.any(delays < 0):
            raise SimulationError("delays: every linked delay must be a finite number >= 0")
        for name in ("k1", "k2"):
            value = getattr(self, name)
            if not _finite_number(value):
                raise SimulationError(f"{name}: must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.self_delay not in ("matched", "none"):
            raise SimulationError(
                f"self_delay: must be 'matched' or 'none', got {self.self_delay!r}"
            )
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "adjacency", _frozen(adj))
        object.__setattr__(self, "delays", _frozen(delays))
        for name in ("x0", "v0", "offsets"):
            arr = _float_array(getattr(self, name), (n, 2), name, finite=True)
            object.__setattr__(self, name, _frozen(arr))

    @property
    def n(self) -> int:
        """Number of robots."""
        return len(self.ids)

    def edges(self) -> tuple[IntArray, IntArray, FloatArray, FloatArray]:
        """Directed links as arrays ``(targets, sources, weights, delays)``."""
        tg, src = np.nonzero(self.adjacency > 0)
        return (
            tg.astype(np.intp),
            src.astype(np.intp),
            self.adjacency[tg, src].copy(),
            self.delays[tg, src].copy(),
        )

    @classmethod
    def from_config(cls, cfg: FleetConfig, *, self_delay: SelfDelay | None = None) -> SimProblem:
        """The problem a ``fleet.toml`` describes (``self_delay`` overrides the file's)."""
        ids = tuple(cfg.robot_ids)
        index = cfg.index
        n = len(ids)
        adjacency = np.zeros((n, n))
        delays = np.zeros((n, n))
        for link in cfg.directed_links():
            i, j = index[link.target], index[link.source]
            adjacency[i, j] = float(link.weight)
            delays[i, j] = float(link.delay)
        robots = list(cfg.robots)
        return cls(
            ids=ids,
            adjacency=adjacency,
            delays=delays,
            k1=float(cfg.gains.k1),
            k2=float(cfg.gains.k2),
            x0=np.array([tuple(r.start) for r in robots], dtype=np.float64).reshape(n, 2),
            v0=np.array([tuple(r.start_vel) for r in robots], dtype=np.float64).reshape(n, 2),
            offsets=np.array([tuple(r.offset) for r in robots], dtype=np.float64).reshape(n, 2),
            self_delay=self_delay if self_delay is not None else cfg.fleet.self_delay,
        )


@dataclass(frozen=True)
class NoiseSpec:
    """Multiplicative link noise zeta(t) and additive position-measurement noise.

    ``none``: zeta = 1; ``constant``: zeta = ``constant``; ``uniform``: zeta ~
    U[zeta_min, zeta_max]; ``gaussian``: mean (min+max)/2, sigma (max-min)/6, clipped
    to [zeta_min, zeta_max]. Random zeta is drawn per run and held over each step.
    ``measurement_sigma`` (m) is the standard deviation of the Gaussian noise on every
    position a robot uses or broadcasts, fresh each step.
    """

    mode: NoiseMode = "none"
    zeta_min: float = 1.0
    zeta_max: float = 2.0
    constant: float = 2.0
    measurement_sigma: float = 0.0

    def __post_init__(self) -> None:
        if self.mode not in ("none", "constant", "uniform", "gaussian"):
            raise SimulationError(
                f"noise mode must be none, constant, uniform or gaussian, got {self.mode!r}"
            )
        for name in ("zeta_min", "zeta_max", "constant", "measurement_sigma"):
            value = getattr(self, name)
            if not _finite_number(value):
                raise SimulationError(f"noise {name}: must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.zeta_min > self.zeta_max:
            raise SimulationError(
                f"noise zeta_min ({self.zeta_min}) is greater than zeta_max ({self.zeta_max})"
            )
        if self.measurement_sigma < 0:
            raise SimulationError(
                f"measurement noise sigma must be >= 0, got {self.measurement_sigma}"
            )

    @property
    def random_zeta(self) -> bool:
        """Whether zeta(t) is random (varies from step to step)."""
        return self.mode in ("uniform", "gaussian")


def noise_from_config(
    cfg: FleetConfig, mode: NoiseMode = "none", measurement_sigma: float = 0.0
) -> NoiseSpec:
    """The CLI's noise: constant = ``noise_bound``, random within [noise_floor, noise_bound]."""
    return NoiseSpec(
        mode=mode,
        zeta_min=float(cfg.fleet.noise_floor),
        zeta_max=float(cfg.fleet.noise_bound),
        constant=float(cfg.fleet.noise_bound),
        measurement_sigma=float(measurement_sigma),
    )


# ----------------------------------------------------------------------------- results


def spread(p: FloatArray, offsets: FloatArray | None = None) -> FloatArray:
    """max_i |(p_i - F_i) - mean_j (p_j - F_j)| over the robot axis (-2) of ``p``."""
    q = p - offsets if offsets is not None else p
    dev = q - q.mean(axis=-2, keepdims=True)
    out: FloatArray = np.sqrt(np.sum(dev * dev, axis=-1)).max(axis=-1)
    return out


def _stats(values: FloatArray) -> dict[str, float]:
    return {
        "min": float(np.min(values)),
        "median": float(np.median(values)),
        "max": float(np.max(values)),
    }


def _json_float(value: float) -> float:
    # JSON has no inf/nan; a divergent value is reported as the largest double
    if math.isnan(value):
        return float(np.finfo(np.float64).max)
    return float(min(max(value, -np.finfo(np.float64).max), np.finfo(np.float64).max))


@dataclass(frozen=True, eq=False)
class SimResult:
    """Outputs of :func:`simulate`, decimated to the output grid ``t``.

    ``x``, ``v``: (runs, T, n, 2), positions include the formation offsets; after a
    run diverged its samples are NaN. ``zeta``: (runs, T), the noise gain in effect.
    ``diverged``: (runs,) bool; ``max_abs_state``: (runs,) largest finite |x| or |v|
    seen. ``dt`` is the internal step actually used (may be below the requested one).
    """

    problem: SimProblem
    t: FloatArray
    x: FloatArray
    v: FloatArray
    zeta: FloatArray
    dt: float
    duration: float
    noise: NoiseSpec
    seed: int | None
    sampled_rate_hz: float | None
    diverged: BoolArray
    max_abs_state: FloatArray
    method: str
    wall_time_s: float
    fast_forward_from_s: float | None = None

    @property
    def runs(self) -> int:
        return int(self.x.shape[0])

    def spreads(self) -> tuple[FloatArray, FloatArray]:
        """Position spread (after offsets) and velocity spread, each (runs, T)."""
        return spread(self.x, self.problem.offsets), spread(self.v)

    def summary(self) -> dict[str, Any]:
        """The JSON object of ``fleet sim --json`` (DESIGN.md "CLI contract").

        ``position_spread``, ``velocity_spread``, ``initial_position_spread`` and
        ``final`` are run 0's; ``converged`` is true only if every run converged;
        ``max_abs_state`` and ``diverged`` cover all runs. Convergence: the final
        position and velocity spreads are both below 1 % of the initial position spread
        (1e-9 if that is 0), and neither is growing: the max over the last 10 % of the
        samples is not above the max over the 10 % before, unless it stays below that
        threshold (a converged spread with measurement noise fluctuates at its floor).
        """
        ps, vs = self.spreads()
        complete = bool(self.t.size) and self.t[-1] >= self.duration - 1e-9
        verdicts = [
            _verdict(ps[r], vs[r], complete and not self.diverged[r]) for r in range(self.runs)
        ]
        v0 = verdicts[0]
        last0 = v0["last"]
        final: dict[str, dict[str, list[float]]] = {}
        for i, rid in enumerate(self.problem.ids):
            final[rid] = {
                "pos": [_json_float(float(c)) for c in self.x[0, last0, i]],
                "vel": [_json_float(float(c)) for c in self.v[0, last0, i]],
            }
        out: dict[str, Any] = {
            "converged": all(bool(v["converged"]) for v in verdicts),
            "position_spread": _json_float(v0["position_spread"]),
            "velocity_spread": _json_float(v0["velocity_spread"]),
            "initial_position_spread": _json_float(v0["initial_position_spread"]),
            "threshold": _json_float(v0["threshold"]),
            "max_abs_state": _json_float(float(np.max(self.max_abs_state))),
            "diverged": bool(np.any(self.diverged)),
            "final": final,
            "t_end": float(self.t[last0]) if self.t.size else 0.0,
            "duration": float(self.duration),
            "dt": float(self.dt),
            "self_delay": self.problem.self_delay,
            "noise": self.noise.mode,
            "measurement_sigma": float(self.noise.measurement_sigma),
            "sampled_rate_hz": self.sampled_rate_hz,
            "seed": self.seed,
            "method": self.method,
            "wall_time_s": float(self.wall_time_s),
            "runs": self.runs,
            "fast_forward_from_s": self.fast_forward_from_s,
        }
        if self.runs > 1:
            conv = np.array([bool(v["converged"]) for v in verdicts])
            out["runs_summary"] = {
                "converged_fraction": float(conv.mean()),
                "converged_runs": int(conv.sum()),
                "diverged_runs": int(np.sum(self.diverged)),
                "position_spread": _stats(np.array([v["position_spread"] for v in verdicts])),
                "velocity_spread": _stats(np.array([v["velocity_spread"] for v in verdicts])),
                "max_abs_state": _stats(self.max_abs_state),
            }
            for key in ("position_spread", "velocity_spread", "max_abs_state"):
                out["runs_summary"][key] = {
                    k: _json_float(val) for k, val in out["runs_summary"][key].items()
                }
        return out


def _verdict(ps: FloatArray, vs: FloatArray, complete: bool) -> dict[str, Any]:
    ok = np.isfinite(ps) & np.isfinite(vs)
    bad = np.flatnonzero(~ok)
    last = int(bad[0]) - 1 if bad.size else ps.size - 1
    last = max(last, 0)
    init = float(ps[0])
    thr = 0.01 * init if init > 0 else 1e-9
    pf, vf = float(ps[last]), float(vs[last])
    samples = last + 1
    k = max(1, round(0.1 * samples))
    growing = False
    if samples >= 2 * k:
        for sp_ in (ps, vs):
            recent = float(np.max(sp_[samples - k : samples]))
            before = float(np.max(sp_[samples - 2 * k : samples - k]))
            if recent > before and recent >= thr:
                growing = True
    converged = complete and bool(ok.all()) and pf < thr and vf < thr and not growing
    return {
        "converged": converged,
        "position_spread": pf,
        "velocity_spread": vf,
        "initial_position_spread": init,
        "threshold": thr,
        "last": last,
    }


# ----------------------------------------------------------------------------- math


def _hermite_weights(theta: FloatArray, h: float) -> tuple[list[FloatArray], ...]:
    """Weights of the delayed interpolant at a grid query and of its step integrals.

    A tap with delay ``(m + 1 - theta) dt`` (theta in (0, 1]) reads, for the step
    starting at grid index k, the history interval g = k - m - 1 from local position
    theta to 1, then interval g + 1 from 0 to theta. Returns, per theta:

    * ``ws``: value at the grid query, on (s_g, d_g, s_g+1, d_g+1);
    * ``w1``: integral over the step, and ``w2``: integral of (t_k+1 - t) times it, both on
      (s_g, s_g+1, s_g+2, dR_g, dL_g+1, dR_g+1, dL_g+2), where ``dR`` is a grid point's
      slope as the left end of an interval and ``dL`` as the right end (they differ only
      at t = 0, where the history's slope is 0 and the solution's is not).
    """
    val = {
        k: npoly.polyval(theta, c)
        for k, c in (("00", _H00), ("10", _H10), ("01", _H01), ("11", _H11))
    }
    ia1: dict[str, FloatArray] = {}
    ib1: dict[str, FloatArray] = {}
    ia2: dict[str, FloatArray] = {}
    ib2: dict[str, FloatArray] = {}
    for key, c in (("00", _H00), ("10", _H10), ("01", _H01), ("11", _H11)):
        f0 = npoly.polyint(c)
        f1 = npoly.polyint(npoly.polymulx(c))
        f0t, f01 = npoly.polyval(theta, f0), float(npoly.polyval(1.0, f0))
        f1t, f11 = npoly.polyval(theta, f1), float(npoly.polyval(1.0, f1))
        ia1[key] = np.asarray(f01 - f0t, dtype=np.float64)
        ib1[key] = np.asarray(f0t, dtype=np.float64)
        # piece A: t_k+1 - t = dt (1 + theta - lam); piece B: dt (theta - lam)
        ia2[key] = np.asarray((1.0 + theta) * (f01 - f0t) - (f11 - f1t), dtype=np.float64)
        ib2[key] = np.asarray(theta * f0t - f1t, dtype=np.float64)
    ws = [val["00"], h * val["10"], val["01"], h * val["11"]]
    h2, h3 = h * h, h * h * h
    w1 = [
        h * ia1["00"],
        h * (ia1["01"] + ib1["00"]),
        h * ib1["01"],
        h2 * ia1["10"],
        h2 * ia1["11"],
        h2 * ib1["10"],
        h2 * ib1["11"],
    ]
    w2 = [
        h2 * ia2["00"],
        h2 * (ia2["01"] + ib2["00"]),
        h2 * ib2["01"],
        h3 * ia2["10"],
        h3 * ia2["11"],
        h3 * ib2["10"],
        h3 * ib2["11"],
    ]
    return ws, w1, w2


def _expm2(p: FloatArray, q: FloatArray, t: float) -> tuple[FloatArray, ...]:
    """exp(M t) for M = [[0, 1], [-p, -q]] elementwise, as (e11, e12, e21, e22).

    Closed form exp(-q t/2) [C I + S (M + q/2 I)]; the hyperbolic branch is written
    with exp(+-r - q t/2) so that it neither overflows nor loses the small factor.
    """
    half = 0.5 * q * t
    x = (0.25 * q * q - p) * (t * t)
    r = np.sqrt(np.abs(x))
    small = np.abs(x) < 1e-4
    rs = np.where(small, 1.0, r)
    with np.errstate(over="ignore", invalid="ignore"):
        ep = np.exp(rs - half)
        em = np.exp(-rs - half)
        a = np.exp(-half)
        c_h = 0.5 * (ep + em)
        s_h = 0.5 * (ep - em) / rs
        c_t = a * np.cos(rs)
        s_t = a * np.sin(rs) / rs
    x2 = x * x
    c_s = a * (1.0 + x / 2.0 + x2 / 24.0 + x * x2 / 720.0)
    s_s = a * (1.0 + x / 6.0 + x2 / 120.0 + x * x2 / 5040.0)
    ca = np.where(small, c_s, np.where(x > 0, c_h, c_t))
    sa = np.where(small, s_s, np.where(x > 0, s_h, s_t)) * t  # exp(-qt/2) * sinh(r)/r * t
    e11 = ca + 0.5 * q * sa
    e12 = sa
    e21 = -p * sa
    e22 = ca - 0.5 * q * sa
    return e11, e12, e21, e22


def _runs(values: IntArray) -> list[tuple[int, int]]:
    """(start, stop) of each run of equal values in a sorted array."""
    bounds = np.flatnonzero(np.diff(values)) + 1
    return [
        (int(a), int(b)) for a, b in zip(np.r_[0, bounds], np.r_[bounds, values.size], strict=True)
    ]


def _lincomb(terms: list[FloatArray], coefs: list[float]) -> FloatArray:
    """sum of c * t over the terms whose coefficient is not 0, in few passes."""
    out: FloatArray | None = None
    tmp: FloatArray | None = None
    for t, c in zip(terms, coefs, strict=True):
        if c == 0.0:
            continue
        if out is None:
            out = t * c
            tmp = np.empty_like(out)
        else:
            assert tmp is not None
            np.multiply(t, c, out=tmp)
            out += tmp
    return np.zeros_like(terms[0]) if out is None else out


_TRI_MAX_COLS = 512  # up to this many columns (and rows) a prefix sum is a triangular
_TRI_MAX_ROWS = 256  # matmul (it costs rows^2 per column)
_TRI: dict[int, FloatArray] = {}


def _tri(B: int) -> FloatArray:
    """Lower-triangular (B, B) matrix of ones: ``_tri(B) @ a`` is the prefix sum of a."""
    t = _TRI.get(B)
    if t is None:
        t = np.tril(np.ones((B, B)))
        t.setflags(write=False)
        if len(_TRI) < 64:
            _TRI[B] = t
    return t


def _prefix(a: FloatArray) -> None:
    """In-place cumulative sum along axis 0.

    Short, narrow arrays: one product with a lower-triangular matrix of ones (BLAS, ~10
    us for 50 x 100, where numpy's accumulate costs about 5 ns per element). Long or
    wide ones: row additions over chunks of about sqrt(B) rows, then the chunk offsets
    (which also keeps the round-off of long sums down).
    """
    B = a.shape[0]
    if B < 2:
        return
    cols = a.size // B
    if B <= _TRI_MAX_ROWS and cols <= _TRI_MAX_COLS and a.flags.c_contiguous:
        flat = a.reshape(B, cols)
        flat[...] = _tri(B) @ flat
        return
    c = max(1, math.isqrt(B))
    nb = B // c
    if nb < 2 or c < 2:
        for j in range(1, B):
            np.add(a[j], a[j - 1], out=a[j])
        return
    head = a[: nb * c].reshape((nb, c, *a.shape[1:]))
    for j in range(1, c):
        np.add(head[:, j], head[:, j - 1], out=head[:, j])
    for i in range(1, nb):
        head[i] += head[i - 1, -1]
    for j in range(nb * c, B):
        np.add(a[j], a[j - 1], out=a[j])


# ----------------------------------------------------------------------------- streams


class _ZetaStream:
    """zeta for step indices 0, 1, 2, ... (per run), drawn in fixed-size chunks."""

    def __init__(self, noise: NoiseSpec, runs: int, rng: np.random.Generator) -> None:
        self.noise = noise
        self.runs = runs
        self.rng = rng
        self.start = 0
        self.vals = np.empty((0, runs))
        if noise.mode == "none":
            self.const: float | None = 1.0
        elif noise.mode == "constant":
            self.const = float(noise.constant)
        else:
            self.const = None
        self.const_rows = np.empty((0, runs))

    def take(self, a: int, b: int) -> FloatArray:
        """Values for indices a..b inclusive, (b - a + 1, runs); requests never go back."""
        if self.const is not None:
            rows = b - a + 1
            if self.const_rows.shape[0] < rows:
                self.const_rows = np.full((rows, self.runs), self.const)
            return self.const_rows[:rows]
        while self.start + self.vals.shape[0] <= b:
            self.vals = np.concatenate([self.vals, self._draw()], axis=0)
        drop = a - self.start
        if drop > 0:
            self.vals = self.vals[drop:]
            self.start = a
        return self.vals[a - self.start : b - self.start + 1]

    def _draw(self) -> FloatArray:
        lo, hi = self.noise.zeta_min, self.noise.zeta_max
        shape = (_ZETA_CHUNK, self.runs)
        if self.noise.mode == "uniform":
            return self.rng.uniform(lo, hi, size=shape)
        g = self.rng.normal(0.5 * (lo + hi), (hi - lo) / 6.0, size=shape)
        return np.clip(g, lo, hi)


# ----------------------------------------------------------------------------- engine


@dataclass
class _GridClass:
    """Taps on the step grid sharing one delay of m steps: slices of the buffer."""

    m: int
    rows: IntArray | None  # the tap robots, None = all robots in order
    off: int
    size: int
    k_cols: Any  # csr (n x size): this class's columns of the grid tap matrix


@dataclass
class _FracClass:
    """Taps between grid points sharing one fraction theta of a step: their delays are
    (m + 1 - theta) dt for a few m (``subs``, slices of the buffer), and they share
    Hermite weights, applied once after the sparse product on the robots it reaches."""

    subs: list[_GridClass]  # per m: tap robots, offset, size, columns for t = 0
    targets: IntArray | None  # robots with a nonzero coefficient, None = all
    size: int
    k: Any  # csr (targets x size)
    ws: list[float]
    w1: list[float]
    w2: list[float]


_MAX_FRAC_CLASSES = 16  # more distinct fractions: one vectorised gather instead


@dataclass
class _FracTaps:
    """Taps between grid points: gathered with per-tap indices and Hermite weights."""

    node: IntArray
    m: IntArray
    ws: list[FloatArray]
    w1: list[FloatArray]
    w2: list[FloatArray]
    k: Any  # csr (n x taps)


def _fast_matrix(
    theta: float, Bk: int, h: float, k1: float, k2: float, z: float
) -> tuple[FloatArray, FloatArray]:
    """Block map of one delay class on the fast path.

    Input rows (per robot, after the taps are summed with the link weights): v and s at
    the block start k0 (first class only; s0 itself and v0 in v are added afterwards),
    then, interleaved, the delayed
    s and s' on the Bk + 2 history rows the block reads (row r is grid index
    k0 - m - 1 + r for a tap of delay (m + 1 - theta) dt). Returns ``(msd, mv)``:
    ``msd`` (2 + 2 (Bk + 2), 2 Bk) gives s and s' (interleaved) at k0 + 1 .. k0 + Bk,
    ``mv`` (2 + 2 (Bk + 2), Bk) gives v there. This is _block_exact's arithmetic folded
    into matrices: the exact step integrals of the delayed Hermite interpolant, the two
    prefix sums, s' = k1 v + k2 u; with the constant zeta folded in.
    """
    ws_a, w1_a, w2_a = _hermite_weights(np.array([theta]), h)
    ws = [float(x[0]) for x in ws_a]
    rows = 2 + 2 * (Bk + 2)
    j = np.arange(Bk)
    c1 = np.zeros((rows, Bk))
    c2 = np.zeros((rows, Bk))
    cq = np.zeros((rows, Bk))

    def s_(r: IntArray) -> IntArray:
        out: IntArray = 2 + 2 * r
        return out

    def d_(r: IntArray) -> IntArray:
        out: IntArray = 3 + 2 * r
        return out

    for c, wk_a in ((c1, w1_a), (c2, w2_a)):
        wk = [float(x[0]) for x in wk_a]
        c[s_(j), j] += wk[0]
        c[s_(j + 1), j] += wk[1]
        c[s_(j + 2), j] += wk[2]
        c[d_(j), j] += wk[3]
        c[d_(j + 1), j] += wk[4] + wk[5]  # dL = dR away from t = 0
        c[d_(j + 2), j] += wk[6]
    # the delayed term at the step's end k0 + j + 1 (interval g + 1 = row j + 1)
    cq[s_(j + 1), j] += ws[0]
    cq[d_(j + 1), j] += ws[1]
    cq[s_(j + 2), j] += ws[2]
    cq[d_(j + 2), j] += ws[3]
    wm = -z * c1  # v increment of each step
    gm = -z * (k2 * c1 + k1 * c2)  # s increment of each step, without k1 h v_prev
    upper = np.triu(np.ones((Bk, Bk)))  # [l, j] = 1 for l <= j: prefix sum
    lag = j[None, :] - j[:, None]
    t2 = np.where(lag > 0, lag, 0).astype(np.float64)  # [l, j] = j - l for l < j
    mv = wm @ upper
    ms = gm @ upper + (k1 * h) * (wm @ t2)
    ms[0] += k1 * h * (j + 1.0)
    md = k1 * mv - (z * k2) * cq
    md[0] += k1
    # v0 and s0 themselves are added after the product (_FastExact.block): summed inside
    # it, each small increment would be rounded against them (an s' error of that order
    # is harmless: it enters the interpolant multiplied by a step)
    msd = np.empty((rows, 2 * Bk))
    msd[:, 0::2] = ms
    msd[:, 1::2] = md
    return msd, mv


@dataclass
class _FastSub:
    """Taps of one fast-path class sharing one delay of (m + 1 - theta) steps."""

    m: int
    nodes: IntArray | None  # None = all robots in order
    off: int
    size: int


@dataclass
class _FastLayout:
    """The fast path's work arrays for one block length Bk."""

    Bk: int
    X: FloatArray  # (taps + n, CA, 2 + 2 (Bk + 2)): v0, s0, then history windows
    wins: list[FloatArray]  # per sub: its rows of X as (size, CA, Bk + 2, 2)
    ident: FloatArray  # X's last n rows (v and s at the block start in the first 2 cols)
    res: FloatArray  # (classes * n, CA * (2 + 2 (Bk + 2))): the tap sums
    msd: list[FloatArray]  # per class: s, s' map (see _fast_matrix)
    mv: list[FloatArray]  # per class: v map
    pieces: list[tuple[int, int, int]]  # (first output, end output, input columns used)
    mv_rows: dict[tuple[int, ...], list[FloatArray]]  # v map at chosen steps, per class


_FAST_MAX_CLASSES = 8  # more distinct delay fractions: the general path
_FAST_MAX_ROWS = 256  # robots x runs x axes above this: the general path (as fast there)
_FAST_MAX_BLOCK = 64  # steps per fast-path block (its map is dense in time)
# the lifted block map (_FastExact._build_lift) has 3 n B rows and n (2 hist + 1)
# columns; up to this many entries one product beats the sparse and dense steps
_LIFT_MAX_ENTRIES = 1 << 15


def _lift_size(n: int, hist: int, B: int) -> int:
    return 3 * n * B * n * (2 * hist + 1)


@dataclass
class _Lift:
    """One fast-path block as a single matrix on the state (small fleets)."""

    Bk: int
    m: FloatArray  # (3 n Bk, n (2 hist + 1)): new s, s' rows, then v rows
    z: FloatArray  # (n (2 hist + 1), CA) work: the state
    out: FloatArray  # (3 n Bk, CA) work: the product


class _FastExact:
    """The matched law without instantaneous links, constant zeta, no noise, continuous
    control: a block is one sparse product (taps summed per robot with the link weights,
    on copies of the history windows) and a few dense products with a precomputed block
    map (``_fast_matrix``) that write s and s' straight into the history. The history is
    robot-major, (n, CA, time, [s, s']), so the windows are contiguous slices and
    nothing is transposed. The map is lower triangular in time (a step reads only the
    rows before it), so it is applied in a few pieces that skip the zero part.

    Grid point 0 keeps two slopes (the history's 0 from the left, the solution's from
    the right); blocks reading it run on the general path, so this one starts at the
    first block start >= m_max + 2.
    """

    def __init__(
        self,
        n: int,
        CA: int,
        h: float,
        k1: float,
        k2: float,
        z: float,
        taps: tuple[IntArray, IntArray, FloatArray, IntArray, FloatArray],
        hist: int,
        B: int,
        lift: bool = True,
    ) -> None:
        t_node, t_row, t_val, t_m, t_th = taps
        self.n, self.CA, self.h, self.k1, self.k2, self.z = n, CA, h, k1, k2, z
        self.hist = hist
        self.B = B
        self.thetas = [float(t) for t in np.unique(t_th)]
        self.subs: list[_FastSub] = []
        rows: list[IntArray] = []
        cols: list[IntArray] = []
        vals: list[FloatArray] = []
        off = 0
        for ci, th in enumerate(self.thetas):
            in_c = t_th == th
            for mm in np.unique(t_m[in_c]):
                sel = in_c & (t_m == mm)
                nodes = np.unique(t_node[sel])
                full = n <= 64 or 2 * nodes.size >= n
                size = n if full else int(nodes.size)
                pos = t_node[sel] if full else np.searchsorted(nodes, t_node[sel])
                self.subs.append(_FastSub(int(mm), None if full else nodes, off, size))
                rows.append(ci * n + t_row[sel])
                cols.append(off + pos)
                vals.append(t_val[sel])
                off += size
        self.ntaps = off
        # identity block: v and s at the block start pass through to the first class
        rows.append(np.arange(n))
        cols.append(off + np.arange(n))
        vals.append(np.ones(n))
        k = sp.coo_array(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(len(self.thetas) * n, off + n),
        ).tocsr()
        k.sum_duplicates()
        self.k = k
        chunk = max(4 * B, min(4096, 4 * _BUFFER_ELEMS // max(1, 2 * n * CA)))
        self.L = hist + chunk + 1
        self.hr = np.empty((n, CA, self.L, 2))
        self.base = 0  # global step index of hr's time column 0
        self.v0 = np.empty((n, CA))  # v and s at the current block start
        self.s0 = np.empty((n, CA))
        self._layouts: dict[int, _FastLayout] = {}
        # pieces skip the zero half of the triangular map; on short blocks or few rows
        # the extra products cost more than they skip (measured: 100-ring, dt 0.01)
        self._pieces = 1 if n * CA < 16 or B < 16 else (2 if n * CA < 64 else 4)
        # v at every step costs less than choosing the steps (few rows, or short blocks)
        self.all_v = n * CA < 64 or B < 16
        self._args = (h, k1, k2, z, taps)
        # small fleets: one dense product per block (_lift); it always gives every v
        self.lift: _Lift | None = None
        if lift and _lift_size(n, hist, B) <= _LIFT_MAX_ENTRIES:
            self.lift = self._build_lift(B)
            self.all_v = True

    def start(self, k0: int, sbuf: FloatArray, dbuf: FloatArray, pos0: int, v: FloatArray) -> None:
        """Take over the general path's history up to grid index k0 (at ``pos0``)."""
        n, CA, hist = self.n, self.CA, self.hist
        a = pos0 - hist + 1
        self.hr[:, :, :hist, 0] = sbuf[a : pos0 + 1].reshape(hist, n, CA).transpose(1, 2, 0)
        self.hr[:, :, :hist, 1] = dbuf[a : pos0 + 1].reshape(hist, n, CA).transpose(1, 2, 0)
        self.base = k0 - hist + 1
        self.v0[...] = v.reshape(n, CA)
        self.s0[...] = self.hr[:, :, hist - 1, 0]

    def layout(self, Bk: int) -> _FastLayout:
        lay = self._layouts.get(Bk)
        if lay is not None:
            return lay
        n, CA = self.n, self.CA
        wd = 2 + 2 * (Bk + 2)
        X = np.zeros((self.ntaps + n, CA, wd))
        xw = X[:, :, 2:].reshape(self.ntaps + n, CA, Bk + 2, 2)
        assert np.shares_memory(xw, X)
        msd: list[FloatArray] = []
        mv: list[FloatArray] = []
        for ci, th in enumerate(self.thetas):
            a, b = _fast_matrix(th, Bk, self.h, self.k1, self.k2, self.z)
            if ci:
                a[:2] = 0.0  # v0 and s0 enter once, through the first class
                b[:2] = 0.0
            msd.append(a)
            mv.append(b)
        # pieces of the output steps, each reading only the input rows it needs
        cuts = np.unique(np.linspace(0, Bk, min(self._pieces, Bk) + 1).round().astype(int))
        used = np.any(np.stack(msd) != 0.0, axis=0)  # (wd, 2 Bk)
        pieces = []
        for j0, j1 in itertools.pairwise(cuts):
            nz = np.flatnonzero(used[:, 2 * j0 : 2 * j1].any(axis=1))
            pieces.append((int(j0), int(j1), int(nz[-1]) + 1 if nz.size else 1))
        lay = _FastLayout(
            Bk=Bk,
            X=X,
            wins=[xw[sb.off : sb.off + sb.size] for sb in self.subs],
            ident=X[self.ntaps :],
            res=np.zeros((len(self.thetas) * n, CA * wd)),
            msd=msd,
            mv=mv,
            pieces=pieces,
            mv_rows={},
        )
        self._layouts[Bk] = lay
        return lay

    def block(self, k0: int, Bk: int, vrows: IntArray | None) -> tuple[FloatArray, FloatArray]:
        """Advance Bk steps from k0, writing s and s' at k0 + 1 .. k0 + Bk into the history.

        Returns that block of the history, (n, CA, Bk, 2), and v at the block steps
        ``vrows`` (0 = k0 + 1; the last must be Bk - 1; None = all), (n CA, len(vrows)).
        """
        n, CA, hr = self.n, self.CA, self.hr
        p0 = k0 - self.base
        if p0 + Bk >= self.L:
            a = p0 - (self.hist - 1)
            hr[:, :, : self.hist] = hr[:, :, a : a + self.hist]
            self.base += a
            p0 -= a
        if self.lift is not None and Bk == self.lift.Bk:
            return self._block_lifted(p0)
        lay = self._layouts.get(Bk) or self.layout(Bk)
        w = Bk + 2
        for sb, win in zip(self.subs, lay.wins, strict=True):
            q = p0 - sb.m - 1
            if sb.nodes is None:
                win[...] = hr[:, :, q : q + w]
            else:
                win[...] = hr[sb.nodes, :, q : q + w]
        lay.ident[:, :, 0] = self.v0
        res = lay.res
        k = self.k
        if _csr_matvecs is not None:
            res.fill(0.0)
            _csr_matvecs(
                k.shape[0],
                k.shape[1],
                res.shape[1],
                k.indptr,
                k.indices,
                k.data,
                lay.X.reshape(-1),
                res.reshape(-1),
            )
        else:  # pragma: no cover - scipy without the private kernel
            res[...] = k @ lay.X.reshape(lay.X.shape[0], -1)
        nca = n * CA
        wd = lay.msd[0].shape[0]
        r3 = res.reshape(-1, nca, wd)
        blk = hr[:, :, p0 + 1 : p0 + 1 + Bk]
        dst = blk.reshape(nca, 2 * Bk)
        for ci, m_sd in enumerate(lay.msd):
            rc = r3[ci]
            for j0, j1, c in lay.pieces:
                part = dst[:, 2 * j0 : 2 * j1]
                if ci == 0:
                    np.matmul(rc[:, :c], m_sd[:c, 2 * j0 : 2 * j1], out=part)
                else:
                    part += rc[:, :c] @ m_sd[:c, 2 * j0 : 2 * j1]
        if vrows is None:
            mvr = lay.mv
        else:
            key = tuple(vrows.tolist())
            mvr = lay.mv_rows.get(key)  # type: ignore[assignment]
            if mvr is None:
                mvr = [np.ascontiguousarray(mt[:, vrows]) for mt in lay.mv]
                if len(lay.mv_rows) < 256:
                    lay.mv_rows[key] = mvr
        vr = r3[0] @ mvr[0]
        for ci in range(1, len(mvr)):
            vr += r3[ci] @ mvr[ci]
        s_new = dst[:, 0::2]
        s_new += self.s0.reshape(nca, 1)
        vr += self.v0.reshape(nca, 1)
        self.s0[...] = blk[:, :, -1, 0]
        self.v0[...] = vr[:, -1].reshape(n, CA)
        return blk, vr

    def _build_lift(self, Bk: int) -> _Lift:
        """The block as one matrix: run it once on every unit vector of the state.

        The state of one column is the last ``hist`` rows of s, s' of every robot and v
        at the block start (s at the block start is the last row); the block is linear
        in it, so probing a copy of this path with one column per unit vector gives
        the exact matrix of this path's own arithmetic (up to summation order).
        """
        n, hist = self.n, self.hist
        d = n * (2 * hist + 1)
        probe = _FastExact(n, d, *self._args, hist, Bk, lift=False)
        eye = np.eye(d)
        w = eye[: 2 * n * hist].reshape(n, hist, 2, d)  # state index (i, r, j) -> column
        probe.hr.fill(0.0)  # a read past the state would show as a wrong map, not garbage
        probe.hr[:, :, :hist, :] = w.transpose(0, 3, 1, 2)
        probe.base = 0
        probe.v0[...] = eye[2 * n * hist :]
        probe.s0[...] = probe.hr[:, :, hist - 1, 0]
        blk, vr = probe.block(hist - 1, Bk, None)
        # rows: s, s' of every (robot, step) in hr order, then v of every (robot, step)
        m_sd = blk.transpose(0, 2, 3, 1).reshape(2 * n * Bk, d)
        m_v = vr.reshape(n, d, Bk).transpose(0, 2, 1).reshape(n * Bk, d)
        CA = self.CA
        return _Lift(
            Bk=Bk,
            m=np.ascontiguousarray(np.vstack([m_sd, m_v])),
            z=np.empty((d, CA)),
            out=np.empty((3 * n * Bk, CA)),
        )

    def _block_lifted(self, p0: int) -> tuple[FloatArray, FloatArray]:
        lift = self.lift
        assert lift is not None
        n, CA, hist, Bk, hr = self.n, self.CA, self.hist, lift.Bk, self.hr
        z = lift.z
        win = hr[:, :, p0 - hist + 1 : p0 + 1, :]  # (n, CA, hist, 2)
        z[: 2 * n * hist].reshape(n, hist, 2, CA)[...] = win.transpose(0, 2, 3, 1)
        z[2 * n * hist :] = self.v0
        out = lift.out
        np.matmul(lift.m, z, out=out)
        blk = hr[:, :, p0 + 1 : p0 + 1 + Bk]
        blk[...] = out[: 2 * n * Bk].reshape(n, Bk, 2, CA).transpose(0, 3, 1, 2)
        vr = out[2 * n * Bk :].reshape(n, Bk, CA).transpose(0, 2, 1).reshape(n * CA, Bk)
        self.s0[...] = blk[:, :, -1, 0]
        self.v0[...] = vr[:, -1].reshape(n, CA)
        return blk, vr

    def kill(self, runs: IntArray, R: int) -> None:
        """Runs that diverged: NaN from here on."""
        A = self.CA // R
        self.hr.reshape(self.n, R, A, self.L, 2)[:, runs] = np.nan
        self.v0.reshape(self.n, R, A)[:, runs] = np.nan
        self.s0.reshape(self.n, R, A)[:, runs] = np.nan


_FF_TOL = 1e-10  # fast-forward: disagreement below this times the run's length scale
_FF_MAX_N = 200  # larger fleets keep integrating (the stability check is O((n nodes)^3))
_FF_EIG_S = 5e-10  # seconds per (matrix size)^3 of the stability check, for its cost estimate


class _FastForward:
    """Detects when the rest of a run is the exact consensus motion.

    In consensus (every x_i - F_i equal, every v_i equal, over the whole history the law
    reads) the matched law applies no force, so x_i = F_i + c + w t from there on; the
    ``none`` model needs w = 0 too. A run within ``tol`` of that stays within ``tol``
    times the transient gain of it if the disagreement dynamics are stable, which is
    checked once (``fleet.analysis.stability``) when the tolerance is first met over the window.
    """

    def __init__(self, eng: _Engine, tol: float, window: int, z: float) -> None:
        self.eng = eng
        self.tol = tol
        self.window = window  # steps: tau_max + two grid points + one block
        self.static = eng.problem.self_delay == "none"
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
        eng = self.eng
        p = eng.problem
        if p.n > _FF_MAX_N:
            return False
        from fleet.analysis.stability import char_system
        from fleet.analysis.topology import Topology
        from fleet.errors import FleetError

        delays = np.where(p.delays < eng.h * _TINY_DELAY_STEPS, 0.0, p.delays)
        try:
            topo = Topology.from_matrices(p.adjacency, delays, p.ids)
            cs = char_system(topo, p.k1, p.k2, self.z, p.self_delay)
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


class _Engine:
    """One simulation run. Arrays are time-major: (time, robot, run, active axis)."""

    def __init__(
        self,
        problem: SimProblem,
        *,
        duration: float,
        dt: float,
        noise: NoiseSpec,
        runs: int,
        seed: int | None,
        sampled_rate_hz: float | None,
        n_out: int,
        output_dt: float | None,
        progress: Callable[[float], None] | None,
        fast_forward: bool = True,
    ) -> None:
        self.problem = problem
        self.noise = noise
        self.seed = seed
        self.rate = sampled_rate_hz
        self.progress = progress
        self.duration = duration
        n = problem.n
        self.n, self.R = n, runs
        self.k1, self.k2 = problem.k1, problem.k2
        matched = problem.self_delay == "matched"
        tg, src, w, tau = problem.edges()

        # --- the step: at most dt, at most the smallest (non-tiny) delay, and a whole
        # number of steps per controller period when sampled
        tiny = tau < dt * _TINY_DELAY_STEPS
        if np.any(tiny & (tau > 0)):
            _log.warning(
                "%d link delay(s) below dt/16 = %.3g s are treated as zero (error of the "
                "order of the delay)",
                int(np.sum(tiny & (tau > 0))),
                dt * _TINY_DELAY_STEPS,
            )
        slow = tau[~tiny]
        h_target = dt
        if slow.size and float(slow.min()) < dt:
            h_target = float(slow.min())
        if sampled_rate_hz is None:
            steps = max(1, math.ceil(duration / h_target - 1e-9))
            h = duration / steps
            self.r = 0
        else:
            period = 1.0 / sampled_rate_hz
            self.r = max(1, math.ceil(period / h_target - 1e-9))
            h = period / self.r
            steps = max(1, math.ceil(duration / h - 1e-9))
        self.h, self.N = h, steps
        self.sampled = sampled_rate_hz is not None

        # --- an axis whose robots start in consensus (same x - F, same v; at rest for
        # "none", whose fresh own state would lead a moving neighbour) stays in exact
        # consensus motion without measurement noise: no need to simulate it
        y0_all = problem.x0 - problem.offsets
        v0_all = problem.v0
        active = []
        for a in range(2):
            frozen = (
                _FREEZE_CONSENSUS_AXES
                and noise.measurement_sigma == 0
                and bool(np.all(y0_all[:, a] == y0_all[0, a]))
                and bool(np.all(v0_all[:, a] == v0_all[0, a]))
                and (matched or v0_all[0, a] == 0.0)
            )
            if not frozen:
                active.append(a)
        self.axes = np.array(active, dtype=np.intp)
        self.A = A = len(active)
        self.CA = runs * A

        # --- instantaneous part P: u / (-zeta) = P s(t) + delayed taps
        p_rows: list[IntArray] = []
        p_cols: list[IntArray] = []
        p_vals: list[FloatArray] = []
        ti, ts, tw = tg[tiny], src[tiny], w[tiny]
        if matched:
            p_rows += [ti, ti]
            p_cols += [ti, ts]
            p_vals += [tw, -tw]
        else:
            p_rows += [ti, tg]
            p_cols += [ts, tg]
            p_vals += [-tw, w]  # the own term of every link is fresh
        pm = sp.coo_array(
            (np.concatenate(p_vals), (np.concatenate(p_rows), np.concatenate(p_cols))),
            shape=(n, n),
        ).tocsr()
        pm.sum_duplicates()
        pm.eliminate_zeros()
        self.p_csr = pm
        coo = pm.tocoo()
        if pm.nnz == 0:
            self.p_kind = "zero"
        elif bool(np.all(coo.row == coo.col)):
            self.p_kind = "diag"
        else:
            self.p_kind = "sparse"
        self.p_diag = np.asarray(pm.diagonal(), dtype=np.float64)
        # scipy's per-call overhead dominates the per-step products of small fleets
        self.p_dense = pm.toarray() if self.p_kind == "sparse" and n <= 128 else None

        # --- delayed taps: column c of K holds tap c's coefficients (tap = one robot's
        # s seen through one delay) in every robot's u / (-zeta)
        dl = ~tiny
        dtg, dsrc, dw, dtau = tg[dl], src[dl], w[dl], tau[dl]
        ratio = dtau / h
        m = np.floor(ratio + _GRID_TOL).astype(np.intp)
        phi = ratio - m
        phi[np.abs(phi) < _GRID_TOL] = 0.0
        theta = np.round(1.0 - phi, 12)
        if matched:
            t_node = np.concatenate([dtg, dsrc])
            t_row = np.concatenate([dtg, dtg])
            t_val = np.concatenate([dw, -dw])
            t_m = np.concatenate([m, m])
            t_th = np.concatenate([theta, theta])
        else:
            t_node, t_row, t_val, t_m, t_th = dsrc, dtg, -dw, m, theta
        taps = (t_node, t_row, t_val, t_m, t_th)
        self.m_min = int(t_m.min()) if t_m.size else 0
        self.m_max = int(t_m.max()) if t_m.size else 0
        self.grid: list[_GridClass] = []
        self.k_grid: Any = None
        self.n_grid = 0
        self.frac: _FracTaps | None = None
        self.frac_classes: list[_FracClass] = []
        if t_node.size:
            keys = np.stack(
                [
                    (t_th < 1.0).astype(np.float64),
                    t_m.astype(np.float64),
                    t_th,
                    t_node.astype(np.float64),
                ],
                axis=1,
            )
            uniq, inv = np.unique(keys, axis=0, return_inverse=True)
            kall = sp.coo_array((t_val, (t_row, inv.reshape(-1))), shape=(n, uniq.shape[0])).tocsc()
            n_grid = int(np.sum(uniq[:, 0] == 0))
            self.n_grid = n_grid
            u_m = uniq[:, 1].astype(np.intp)
            u_node = uniq[:, 3].astype(np.intp)
            if n_grid:
                self.k_grid = kall[:, :n_grid].tocsr()
                for a, b in _runs(u_m[:n_grid]):
                    nodes = u_node[a:b]
                    self.grid.append(
                        _GridClass(
                            m=int(u_m[a]),
                            rows=None if nodes.size == n else nodes,
                            off=int(a),
                            size=int(b - a),
                            k_cols=kall[:, a:b].tocsr(),
                        )
                    )
            thetas: FloatArray = (
                np.unique(uniq[n_grid:, 2]) if n_grid < uniq.shape[0] else uniq[:0, 2]
            )
            if 0 < len(thetas) <= _MAX_FRAC_CLASSES:
                for th_c in thetas:
                    sel = np.flatnonzero((uniq[:, 0] > 0) & (uniq[:, 2] == th_c))
                    kc = kall[:, sel].tocsr()
                    hit = np.flatnonzero(np.diff(kc.indptr) > 0)
                    sm = u_m[sel]
                    subs = []
                    for a, b in _runs(sm):
                        nodes = u_node[sel[a:b]]
                        cols = kall[:, sel[a:b]].tocsr()
                        subs.append(
                            _GridClass(
                                m=int(sm[a]),
                                rows=None if nodes.size == n else nodes,
                                off=int(a),
                                size=int(b - a),
                                k_cols=cols if hit.size == n else cols[hit],
                            )
                        )
                    ws, w1, w2 = _hermite_weights(np.array([th_c]), h)
                    self.frac_classes.append(
                        _FracClass(
                            subs=subs,
                            targets=None if hit.size == n else hit,
                            size=int(sel.size),
                            k=kc if hit.size == n else kc[hit],
                            ws=[float(x[0]) for x in ws],
                            w1=[float(x[0]) for x in w1],
                            w2=[float(x[0]) for x in w2],
                        )
                    )
            elif n_grid < uniq.shape[0]:
                ws, w1, w2 = _hermite_weights(uniq[n_grid:, 2], h)
                shape = (-1, 1, 1)
                self.frac = _FracTaps(
                    node=u_node[n_grid:],
                    m=u_m[n_grid:],
                    ws=[np.asarray(x, dtype=np.float64).reshape(shape) for x in ws],
                    w1=[np.asarray(x, dtype=np.float64).reshape(shape) for x in w1],
                    w2=[np.asarray(x, dtype=np.float64).reshape(shape) for x in w2],
                    k=kall[:, n_grid:].tocsr(),
                )
        n_taps = int(uniq.shape[0]) if t_node.size else 0

        # --- block length: a block of B steps reads only history if B <= m_min; small
        # enough that a block's arrays stay in cache
        per_step = n * max(self.CA, 1)
        b_cap = max(4, _BLOCK_ELEMS // per_step)
        if self.A == 0:
            self.B = steps
        elif self.m_min > 0:
            self.B = max(1, min(self.m_min, b_cap))
        else:
            self.B = b_cap
        self.hist = self.m_max + 2
        chunk = max(self.B, min(4096, _BUFFER_ELEMS // per_step))
        self.L = self.hist + chunk + 1

        # --- outputs
        if output_dt is not None:
            stride = max(1, round(output_dt / h))
            idx = np.arange(0, steps + 1, stride, dtype=np.intp)
            if idx[-1] != steps:
                idx = np.append(idx, steps)
        else:
            idx = np.unique(np.round(np.linspace(0.0, steps, max(2, n_out))).astype(np.intp))
        self.out_idx = idx
        need = (
            3 * self.L * per_step * 8
            + 2 * idx.size * n * runs * 2 * 8
            + 40 * self.B * max(n, n_taps) * max(self.CA, 1) * 8
        )
        if need > _MAX_BYTES:
            raise SimulationError(
                f"this run would need about {need / 2**30:.1f} GB of memory; "
                "use fewer runs, fewer output samples (n_out) or a shorter largest delay"
            )

        # --- state, history, noise
        rng = np.random.default_rng(seed)
        zrng, erng = rng.spawn(2)
        self.zeta = _ZetaStream(noise, runs, zrng)
        self.erng = erng
        self.sigma_s = self.k1 * noise.measurement_sigma  # noise on s = k1 (x - F) + k2 v
        ax = self.axes
        self.y = np.repeat(y0_all[:, None, ax], runs, axis=1)  # (n, R, A)
        self.v = np.repeat(v0_all[:, None, ax], runs, axis=1)
        self.s0 = self.k1 * self.y + self.k2 * self.v
        self.base = -(self.hist - 1)  # global step index of buffer position 0
        self.sbuf = np.empty((self.L, n, runs, A))
        self.dbuf = np.empty((self.L, n, runs, A))
        self.sbuf[: self.hist] = self.s0
        self.dbuf[: self.hist] = 0.0
        self.ebuf: FloatArray | None = None
        if self.sigma_s > 0 and A:
            self.ebuf = np.zeros((self.L, n, runs, A))
            self.e_chunk = max(1, _NOISE_CHUNK_ELEMS // per_step)
            self.e_done = -1  # highest step index whose noise is in ebuf
            self.e_cache = np.empty((0, n, runs, A))
            self.e_cache_start = 0
        # where u jumps at grid points (held samples, random zeta, held measurement
        # noise), a grid point read as the right end of an interval needs the slope from
        # the left: keep those too (0 before and at t = 0, the history's slope)
        self.dlbuf: FloatArray | None = None
        if A and (self.sampled or noise.random_zeta or self.sigma_s > 0):
            self.dlbuf = np.zeros((self.L, n, runs, A))
        self.u_held = np.zeros((n, runs, A))
        self.z_held = np.ones(runs)
        self.alive = np.ones(runs, dtype=bool)
        self.const_zeta = not noise.random_zeta
        self._cache: dict[str, tuple[FloatArray, ...]] = {}
        # divergence (and fast-forward) checks every few blocks, about every 0.5 s: an
        # unstable mode would need a growth rate of ~1000/s to overflow in between
        self.check_every = max(1, min(16, int(0.5 / max(self.B * h, 1e-12))))
        z_const = self.zeta.const

        # --- the fast path: matched, no instantaneous link, constant zeta, no noise
        self.fast: _FastExact | None = None
        self.fast_start = 0
        if (
            A
            and matched
            and self.p_kind == "zero"
            and not self.sampled
            and z_const is not None
            and self.ebuf is None
            and self.dlbuf is None
            and t_node.size
            and np.unique(t_th).size <= _FAST_MAX_CLASSES
            and n * self.CA <= _FAST_MAX_ROWS
        ):
            self.fast_start = -(-(self.m_max + 2) // self.B) * self.B
            if self.fast_start < steps:
                # the block map costs O(block^2) per robot: blocks of at most 64 steps
                self.fast = _FastExact(
                    n,
                    self.CA,
                    h,
                    self.k1,
                    self.k2,
                    z_const,
                    taps,
                    self.hist,
                    min(self.B, _FAST_MAX_BLOCK),
                )

        # --- fast-forward once in consensus (deterministic continuous runs only)
        self.ff: _FastForward | None = None
        if (
            fast_forward
            and A
            and z_const is not None
            and noise.measurement_sigma == 0
            and not self.sampled
        ):
            y0s = problem.x0 - problem.offsets
            spread0 = float(spread(y0s[None])[0])
            scale = max(1.0, spread0, float(np.abs(y0s).max()))
            window = self.hist + (self.B if self.fast is None else self.fast.B)
            self.ff = _FastForward(self, _FF_TOL * scale, window, z_const)

        if self.A == 0:
            path = "analytic"
        elif self.sampled:
            path = "sampled-held" if self.p_kind == "zero" else "sampled-loop"
        elif self.p_kind == "zero":
            if self.fast is None:
                path = "blocked-exact"
            else:
                path = "blocked-exact-lifted" if self.fast.lift else "blocked-exact-fast"
        elif self.p_kind == "diag":
            path = "blocked-expm-scan"
        else:
            path = "rk4-loop"
        self.path = path
        self.method = (
            f"{problem.self_delay}/{path}: dt={h:.6g} s, "
            f"block={self.B if self.fast is None else self.fast.B} steps, "
            f"{len(self.grid)} on-grid delay class(es), "
            f"{len(self.frac_classes)} off-grid delay class(es), "
            f"{0 if self.frac is None else self.frac.node.size} gathered off-grid tap(s), "
            f"{A} active axis(es)"
        )
        _log.debug("simulate: %s", self.method)

    # ------------------------------------------------------------------ buffers

    def _pos(self, k: int) -> int:
        return k - self.base

    def _ensure_capacity(self, k0: int, k_end: int) -> None:
        if k_end - self.base < self.L:
            return
        new_base = k0 - self.hist + 1
        a = new_base - self.base
        keep = self.hist
        self.sbuf[:keep] = self.sbuf[a : a + keep]
        self.dbuf[:keep] = self.dbuf[a : a + keep]
        if self.dlbuf is not None:
            self.dlbuf[:keep] = self.dlbuf[a : a + keep]
        if self.ebuf is not None:
            self.ebuf[:keep] = self.ebuf[a : a + keep]
        self.base = new_base

    def _fill_noise(self, k_end: int) -> None:
        assert self.ebuf is not None
        while self.e_done < k_end:
            k = self.e_done + 1
            cache_end = self.e_cache_start + self.e_cache.shape[0]
            if k >= cache_end:
                draw = self.erng.standard_normal((self.e_chunk, self.n, self.R, 2))
                self.e_cache = self.sigma_s * draw[..., self.axes]
                self.e_cache_start = cache_end
                cache_end += self.e_chunk
            stop = min(k_end + 1, cache_end)
            a, b = k - self.e_cache_start, stop - self.e_cache_start
            self.ebuf[self._pos(k) : self._pos(stop)] = self.e_cache[a:b]
            self.e_done = stop - 1

    def _apply_p(self, s: FloatArray) -> FloatArray:
        """P s for s (..., n, R, A) (time-major) or (n, R, A)."""
        if self.p_kind == "diag":
            shape = (self.n, 1, 1)
            out: FloatArray = self.p_diag.reshape(shape) * s
            return out
        if s.ndim == 3:
            if self.p_dense is not None:
                dense: FloatArray = (self.p_dense @ s.reshape(self.n, -1)).reshape(s.shape)
                return dense
            res = self.p_csr @ s.reshape(self.n, -1)
            return np.asarray(res, dtype=np.float64).reshape(s.shape)
        t = s.shape[0]
        xt = np.ascontiguousarray(s.reshape(t, self.n, -1).transpose(1, 0, 2)).reshape(self.n, -1)
        res = np.asarray(self.p_csr @ xt, dtype=np.float64).reshape(self.n, t, -1)
        return np.ascontiguousarray(res.transpose(1, 0, 2)).reshape(s.shape)

    # ------------------------------------------------------------------ delayed taps

    def _to_time_major(self, out: Any, parts: int, cnt: int) -> FloatArray:
        """(n, parts * cnt * CA) from a sparse product -> (parts, cnt, n, R, A)."""
        arr = np.asarray(out, dtype=np.float64).reshape(self.n, parts, cnt, self.CA)
        tm = np.ascontiguousarray(arr.transpose(1, 2, 0, 3))
        return tm.reshape(parts, cnt, self.n, self.R, self.A)

    def _delayed(
        self,
        ks: int,
        cnt: int,
        r: int,
        combos: list[tuple[float, float]] | None,
        outs: list[FloatArray] | None = None,
    ) -> tuple[FloatArray, list[FloatArray], FloatArray | None]:
        """Delayed terms at query indices ks + r i (i < cnt), summed per robot.

        Returns Q (cnt, n, R, A) = sum over taps of K s_tap(t - tau); for r = 1, per
        (a, b) in ``combos``, a KJ1 + b KJ2 with the exact step integrals KJ1 = int Q dt
        and KJ2 = int (t_end - t) Q dt (cnt - 1, n, R, A); and the measurement noise
        of the taps plus the fresh own/instantaneous part (cnt, n, R, A) or None.
        ``outs`` optionally gives the arrays to write the combinations into.
        """
        n, R, A, CA, h = self.n, self.R, self.A, self.CA, self.h
        noisy = self.ebuf is not None
        need_j = combos is not None
        Q: FloatArray | None = None
        mom: list[FloatArray] = []
        nt: FloatArray | None = None
        last = r * (cnt - 1) + 1
        if self.grid:
            bufs = [self.sbuf]
            if need_j:
                bufs.append(self.dbuf)
                if self.dlbuf is not None:
                    bufs.append(self.dlbuf)
            if noisy:
                assert self.ebuf is not None
                bufs.append(self.ebuf)
            comps = len(bufs)
            X = np.empty((self.n_grid, comps, cnt, CA))
            for c in self.grid:
                p = self._pos(ks - c.m)
                sl = slice(p, p + last, r)
                dst = X[c.off : c.off + c.size]
                for ci, buf in enumerate(bufs):
                    src = buf[sl].reshape(cnt, n, CA)
                    if c.rows is not None:
                        src = src[:, c.rows]
                    dst[:, ci] = src.transpose(1, 0, 2)
            tm = self._to_time_major(self.k_grid @ X.reshape(self.n_grid, -1), comps, cnt)
            Q = tm[0]
            if noisy:
                nt = tm[comps - 1]
            if combos is not None:
                left = tm[2] if self.dlbuf is not None else tm[1]
                mom = self._grid_moments(Q, tm[1], left, combos, outs)
                for c in self.grid if self.dlbuf is None else []:
                    # the step ending where t - tau = 0 must see the history's slope (0)
                    i0 = c.m - ks
                    if 1 <= i0 <= cnt - 1:
                        d0 = self.dbuf[self._pos(0)].reshape(n, CA)
                        if c.rows is not None:
                            d0 = d0[c.rows]
                        corr = np.asarray(c.k_cols @ np.ascontiguousarray(d0), dtype=np.float64)
                        corr = corr.reshape(n, R, A)
                        for mk, (ca, cb) in zip(mom, combos, strict=True):
                            mk[i0 - 1] += (ca * h * h / 12.0 + cb * h**3 / 30.0) * corr
        for fc in self.frac_classes:
            Q, mom, nt = self._frac_class(fc, ks, cnt, r, combos, outs, Q, mom, nt)
        if self.frac is not None:
            fr = self.frac
            g0 = ks - fr.m - 1  # history interval of each tap's first query
            flat_s = self.sbuf.reshape(self.L * n, CA)
            flat_d = self.dbuf.reshape(self.L * n, CA)
            start = (g0 - self.base) * n + fr.node
            ntap = fr.node.size
            parts: list[FloatArray] = []
            if need_j:
                steps = cnt - 1
                idx = start[:, None] + n * np.arange(cnt + 1)[None, :]
                sb = np.take(flat_s, idx, axis=0)
                db = np.take(flat_d, idx, axis=0)
                o0 = -g0
                hit = (o0 >= 0) & (o0 <= cnt)
                dlft = db
                if self.dlbuf is not None:
                    dlft = np.take(self.dlbuf.reshape(self.L * n, CA), idx, axis=0)
                elif np.any(hit):
                    dlft = db.copy()
                    dlft[np.flatnonzero(hit), o0[hit]] = 0.0
                ws, w1, w2 = fr.ws, fr.w1, fr.w2
                parts.append(
                    ws[0] * sb[:, :-1]
                    + ws[1] * db[:, :-1]
                    + ws[2] * sb[:, 1:]
                    + ws[3] * dlft[:, 1:]
                )
                for wk in (w1, w2):
                    parts.append(
                        wk[0] * sb[:, :steps]
                        + wk[1] * sb[:, 1 : steps + 1]
                        + wk[2] * sb[:, 2:]
                        + wk[3] * db[:, :steps]
                        + wk[4] * dlft[:, 1 : steps + 1]
                        + wk[5] * db[:, 1 : steps + 1]
                        + wk[6] * dlft[:, 2:]
                    )
            else:
                il = start[:, None] + (n * r) * np.arange(cnt)[None, :]
                s_l = np.take(flat_s, il, axis=0)
                s_r = np.take(flat_s, il + n, axis=0)
                d_l = np.take(flat_d, il, axis=0)
                if self.dlbuf is not None:
                    d_r = np.take(self.dlbuf.reshape(self.L * n, CA), il + n, axis=0)
                else:
                    d_r = np.take(flat_d, il + n, axis=0)
                right0 = (g0[:, None] + r * np.arange(cnt)[None, :] + 1) == 0
                if self.dlbuf is None and np.any(right0):
                    d_r = np.where(right0[:, :, None], 0.0, d_r)
                ws = fr.ws
                parts.append(ws[0] * s_l + ws[1] * d_l + ws[2] * s_r + ws[3] * d_r)
            if noisy:
                assert self.ebuf is not None
                flat_e = self.ebuf.reshape(self.L * n, CA)
                # zero-order hold: the latest sample at or before t - tau, interval g's left end
                ie = start[:, None] + (n * r) * np.arange(cnt)[None, :]
                parts.append(np.take(flat_e, ie, axis=0))
            rows = sum(part.shape[1] for part in parts)
            X2 = np.concatenate(parts, axis=1).reshape(ntap, -1)
            tm2 = self._to_time_major(fr.k @ X2, 1, rows)[0]
            Q = tm2[:cnt] if Q is None else Q + tm2[:cnt]
            pos = cnt
            if combos is not None:
                j1, j2 = tm2[pos : pos + cnt - 1], tm2[pos + cnt - 1 : pos + 2 * cnt - 2]
                for i, (ca, cb) in enumerate(combos):
                    mix = ca * j1 + cb * j2
                    if i < len(mom):
                        mom[i] += mix
                    elif outs is not None:
                        outs[i][...] = mix
                        mom.append(outs[i])
                    else:
                        mom.append(mix)
                pos += 2 * cnt - 2
            if noisy:
                e2 = tm2[pos : pos + cnt]
                nt = e2 if nt is None else nt + e2
        if Q is None:
            Q = np.zeros((cnt, n, R, A))
            if combos is not None:
                mom = [np.zeros((cnt - 1, n, R, A)) for _ in combos]
                if outs is not None:
                    for o in outs:
                        o[...] = 0.0
                    mom = list(outs)
        if noisy and self.p_kind != "zero":
            assert self.ebuf is not None
            p = self._pos(ks)
            own = self._apply_p(self.ebuf[p : p + last : r])
            nt = own if nt is None else nt + own
        return Q, mom, nt

    def _frac_class(
        self,
        fc: _FracClass,
        ks: int,
        cnt: int,
        r: int,
        combos: list[tuple[float, float]] | None,
        outs: list[FloatArray] | None,
        Q: FloatArray | None,
        mom: list[FloatArray],
        nt: FloatArray | None,
    ) -> tuple[FloatArray, list[FloatArray], FloatArray | None]:
        """Off-grid taps sharing one fraction: K applied to the raw history rows, then
        the Hermite weights (the same for all of them) on the robots it reaches."""
        n, R, A, CA = self.n, self.R, self.A, self.CA
        noisy = self.ebuf is not None
        nrows = cnt + 1 if combos is not None else cnt
        ncomp = (2 + int(self.dlbuf is not None) if combos is not None else 4) + int(noisy)
        X = np.empty((fc.size, ncomp, nrows, CA))
        if noisy and nrows > cnt:
            X[:, -1, cnt:] = 0.0  # the noise has one row fewer
        for sub in fc.subs:
            p = self._pos(ks - sub.m - 1)  # history interval of the first query
            last = r * (cnt - 1) + 1
            dl = self.dbuf if self.dlbuf is None else self.dlbuf
            if combos is not None:
                comps = [(self.sbuf, slice(p, p + nrows)), (self.dbuf, slice(p, p + nrows))]
                if self.dlbuf is not None:
                    comps.append((self.dlbuf, slice(p, p + nrows)))
            else:
                left, right = slice(p, p + last, r), slice(p + 1, p + last + 1, r)
                comps = [(self.sbuf, left), (self.sbuf, right), (self.dbuf, left), (dl, right)]
            if noisy:
                assert self.ebuf is not None
                comps.append((self.ebuf, slice(p, p + last, r)))  # ZOH: interval g's left end
            dst = X[sub.off : sub.off + sub.size]
            for ci, (buf, sl) in enumerate(comps):
                src = buf[sl].reshape(-1, n, CA)
                if sub.rows is not None:
                    src = src[:, sub.rows]
                dst[:, ci, : src.shape[0]] = src.transpose(1, 0, 2)
        nt_rows = fc.k.shape[0]
        out = np.asarray(fc.k @ X.reshape(fc.size, -1), dtype=np.float64)
        tm = np.ascontiguousarray(out.reshape(nt_rows, ncomp, nrows, CA).transpose(1, 2, 0, 3))
        tm = tm.reshape(ncomp, nrows, nt_rows, R, A)

        def slope_at_zero_removed(
            pd: FloatArray, rows_of_zero: list[tuple[int, Any]]
        ) -> FloatArray:
            # a grid point read as the right end of an interval has the left slope, which
            # differs only at t = 0 (history slope 0): take that tap class's d_0 out again
            if not rows_of_zero:
                return pd
            pdl = pd.copy()
            d0 = self.dbuf[self._pos(0)].reshape(n, CA)
            for row, sub in rows_of_zero:
                d0s = d0 if sub.rows is None else d0[sub.rows]
                corr = np.asarray(sub.k_cols @ np.ascontiguousarray(d0s), dtype=np.float64)
                pdl[row] -= corr.reshape(nt_rows, R, A)
            return pdl

        ws = fc.ws
        if combos is not None:
            ps, pd = tm[0], tm[1]
            if self.dlbuf is not None:
                pdl = tm[2]
            else:
                hits = [(-(ks - sb.m - 1), sb) for sb in fc.subs if 0 <= -(ks - sb.m - 1) <= cnt]
                pdl = slope_at_zero_removed(pd, hits)
            sq = _lincomb([ps[:-1], pd[:-1], ps[1:], pdl[1:]], ws)
            steps = cnt - 1
            terms = [
                ps[:steps],
                ps[1 : steps + 1],
                ps[2:],
                pd[:steps],
                pdl[1 : steps + 1],
                pd[1 : steps + 1],
                pdl[2:],
            ]
            mixes = [
                _lincomb(terms, [a * w1 + b * w2 for w1, w2 in zip(fc.w1, fc.w2, strict=True)])
                for a, b in combos
            ]
        else:
            s_l, s_r, d_l, d_r = tm[0], tm[1], tm[2], tm[3]
            hits = []
            for sb in fc.subs if self.dlbuf is None else []:
                i = -(ks - sb.m - 1) - 1  # query whose interval ends at t = 0
                if i >= 0 and i % r == 0 and i // r < cnt:
                    hits.append((i // r, sb))
            d_r = slope_at_zero_removed(d_r, hits)
            sq = _lincomb([s_l, d_l, s_r, d_r], ws)
            mixes = []
        en = tm[ncomp - 1][:cnt] if noisy else None
        tg = fc.targets
        if Q is None:
            Q = np.zeros((cnt, n, R, A))
            if combos is not None:
                mom = (
                    list(outs)
                    if outs is not None
                    else [np.zeros((cnt - 1, n, R, A)) for _ in combos]
                )
                for mk in mom:
                    mk[...] = 0.0
        if en is not None and nt is None:
            nt = np.zeros((cnt, n, R, A))
        if tg is None:
            Q += sq
            for mk, mix in zip(mom, mixes, strict=False):
                mk += mix
            if en is not None and nt is not None:
                nt += en
        else:
            Q[:, tg] += sq
            for mk, mix in zip(mom, mixes, strict=False):
                mk[:, tg] += mix
            if en is not None and nt is not None:
                nt[:, tg] += en
        return Q, mom, nt

    def _grid_moments(
        self,
        Q: FloatArray,
        QD: FloatArray,
        QDL: FloatArray,
        combos: list[tuple[float, float]],
        outs: list[FloatArray] | None = None,
    ) -> list[FloatArray]:
        """a KJ1 + b KJ2 per (a, b): step integrals of the Hermite cubic (values Q, slopes
        QD at each step's start, QDL at its end).

        KJ1 = h/2 (q0 + q1) + h^2/12 (d0 - d1), KJ2 = h^2 (7 q0 + 3 q1)/20 + h^3 (d0/20 - d1/30).
        """
        h = self.h
        qa, qb, da, db = Q[:-1], Q[1:], QD[:-1], QDL[1:]
        res = []
        tmp = np.empty_like(qa)
        for i, (a, b) in enumerate(combos):
            m = np.empty_like(qa) if outs is None else outs[i]
            if b == 0.0:
                np.add(qa, qb, out=m)
                m *= 0.5 * h * a
                np.subtract(da, db, out=tmp)
                tmp *= h * h * a / 12.0
            else:
                np.multiply(qa, 0.5 * h * a + 0.35 * h * h * b, out=m)
                np.multiply(qb, 0.5 * h * a + 0.15 * h * h * b, out=tmp)
                m += tmp
                np.multiply(da, h * h * a / 12.0 + h**3 * b / 20.0, out=tmp)
                m += tmp
                np.multiply(db, -(h * h * a / 12.0 + h**3 * b / 30.0), out=tmp)
            m += tmp
            res.append(m)
        return res

    # ------------------------------------------------------------------ blocks

    def _zeta_scale(self, arr: FloatArray, Z: FloatArray) -> None:
        """arr *= -zeta, zeta per step (rows of Z) and run."""
        if self.const_zeta:
            arr *= -float(Z[0, 0])
        else:
            arr *= -Z[: arr.shape[0], None, :, None]

    def _write_history(
        self, k0: int, Y: FloatArray, V: FloatArray, U: FloatArray, UL: FloatArray | None
    ) -> None:
        """s = k1 y + k2 v and s' = k1 v + k2 u for steps k0 + 1 .. k0 + B: u is the
        control starting at each grid point (``U``) and, where kept, ending there (``UL``)."""
        B = Y.shape[0]
        p = self._pos(k0 + 1)
        tmp = np.multiply(V, self.k2)
        s_dst = self.sbuf[p : p + B]
        np.multiply(Y, self.k1, out=s_dst)
        s_dst += tmp
        d_dst = self.dbuf[p : p + B]
        np.multiply(V, self.k1, out=d_dst)
        np.multiply(U, self.k2, out=tmp)
        d_dst += tmp
        self._write_left(p, V, UL)

    def _write_left(self, p: int, V: FloatArray, UL: FloatArray | None) -> None:
        if self.dlbuf is None or UL is None:
            return
        dl = self.dlbuf[p : p + V.shape[0]]
        np.multiply(V, self.k1, out=dl)
        dl += self.k2 * UL

    def _set_d0(self, u0: FloatArray) -> None:
        self.dbuf[self._pos(0)] = self.k1 * self.v + self.k2 * u0

    def _block_continuous(
        self, k0: int, B: int, Z: FloatArray, rows: IntArray
    ) -> tuple[FloatArray, FloatArray]:
        """Advance B steps; returns y, v at block rows ``rows`` (the last is B - 1)."""
        k1, k2 = self.k1, self.k2
        if self.p_kind == "zero":
            return self._block_exact(k0, B, Z, rows)
        Q, (kj1, kj2), nt = self._delayed(k0, B + 1, 1, [(1.0, 0.0), (0.0, 1.0)])
        qn = Q[1:] if nt is None else Q[1:] + nt[1:]
        nh = None if nt is None else nt[:B]
        if k0 == 0:
            q0 = Q[0] if nt is None else Q[0] + nt[0]
            q0 = q0 + self._apply_p(self.s0)
            self._set_d0(-Z[0][None, :, None] * q0)
        if self.p_kind == "diag":
            Y, V = self._scan_block(B, Q, kj1, kj2, nh, Z)
        else:
            Y, V = self._rk4_block(B, Q, kj1, kj2, nh, Z)
        own = self._apply_p(k1 * Y + k2 * V)
        U = own + qn
        self._zeta_scale_next(U, Z)
        UL = None
        if self.dlbuf is not None:
            # u at the end of each step: that step's zeta and held noise
            UL = own + (Q[1:] if nh is None else Q[1:] + nh)
            self._zeta_scale(UL, Z)
        self._write_history(k0, Y, V, U, UL)
        return Y[rows], V[rows]

    def _block_exact(
        self, k0: int, B: int, Z: FloatArray, rows: IntArray
    ) -> tuple[FloatArray, FloatArray]:
        """Matched model, no instantaneous link: u on each step is the delayed history's
        interpolant, so v and s = k1 y + k2 v follow from its exact step integrals
        I1 = int u and G = k1 int (t_end - t) u + k2 int u, and two prefix sums."""
        h, k1, k2 = self.h, self.k1, self.k2
        const = self.const_zeta
        z = float(Z[0, 0]) if const else 1.0
        p = self._pos(k0 + 1)
        s_dst = self.sbuf[p : p + B]  # G is built in place, then summed into s
        d_dst = self.dbuf[p : p + B]
        W = np.empty_like(s_dst)
        Q, _, nt = self._delayed(k0, B + 1, 1, [(-z, 0.0), (-z * k2, -z * k1)], outs=[W, s_dst])
        if k0 == 0:
            q0 = Q[0] if nt is None else Q[0] + nt[0]
            self._set_d0(-Z[0][None, :, None] * q0)
        if nt is not None:
            nh = nt[:B]
            W += (-z * h) * nh
            s_dst += (-z * (0.5 * k1 * h * h + k2 * h)) * nh
        if not const:
            # the combinations above carry -1; the random zeta of each step comes here
            zs = Z[:B, None, :, None]
            W *= zs
            s_dst *= zs
        v0 = self.v
        _prefix(W)
        W += v0  # now v at k0 + 1 .. k0 + B
        tmp = np.multiply(W[:-1], k1 * h)
        s_dst[1:] += tmp
        s_dst[0] += self.sbuf[p - 1] + (k1 * h) * v0
        _prefix(s_dst)
        np.multiply(W, k1, out=d_dst)
        if self.dlbuf is not None:
            # u at the end of each step: that step's zeta and held noise
            ul = Q[1:] if nt is None else Q[1:] + nt[:B]
            self._write_left(p, W, ul * (-z if const else -Z[:B, None, :, None]))
        u = Q[1:] if nt is None else Q[1:] + nt[1:]
        if const:
            u *= -z * k2
        else:
            u *= -k2 * Z[1 : B + 1, None, :, None]
        d_dst += u
        Vr = W[rows]
        Yr = s_dst[rows] - k2 * Vr
        Yr /= k1
        return Yr, Vr

    def _ramp(self, B: int) -> FloatArray:
        key = f"ramp{B}"
        if key not in self._cache:
            self._cache[key] = (np.arange(1, B + 1, dtype=np.float64).reshape(B, 1, 1, 1),)
        return self._cache[key][0]

    def _zeta_scale_next(self, arr: FloatArray, Z: FloatArray) -> None:
        """arr *= -zeta of the step starting at each row's index (rows 1.. of Z)."""
        if self.const_zeta:
            arr *= -float(Z[0, 0])
        else:
            arr *= -Z[1 : arr.shape[0] + 1, None, :, None]

    @staticmethod
    def _moment_cubic(
        Q: FloatArray, kj1: FloatArray, kj2: FloatArray, h: float
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Per step, the cubic with the step's end values and exact first two moments.

        Returns (c0, c1, alpha, beta): end values and Hermite slopes (times h). Matching
        the moments rather than slopes keeps the step's integrals exact even when a
        kink of the delayed history falls inside the step.
        """
        c0, c1 = Q[:-1], Q[1:]
        a = kj1 / h - 0.5 * (c0 + c1)
        b = kj2 / (h * h) - 0.35 * c0 - 0.15 * c1
        beta = 60.0 * b - 36.0 * a
        alpha = 60.0 * b - 24.0 * a
        return c0, c1, alpha, beta

    def _own_coeffs(self, Z: FloatArray, B: int) -> tuple[FloatArray, FloatArray]:
        d = self.p_diag.reshape(self.n, 1, 1)
        if self.const_zeta:
            z = float(Z[0, 0])
            return z * self.k1 * d, z * self.k2 * d
        zz = Z[:B, None, :, None]
        return d * zz * self.k1, d * zz * self.k2

    def _scan_block(
        self,
        B: int,
        Q: FloatArray,
        kj1: FloatArray,
        kj2: FloatArray,
        nh: FloatArray | None,
        Z: FloatArray,
    ) -> tuple[FloatArray, FloatArray]:
        """``none`` model: exact 2x2 exponential per robot, block solved by a parallel scan."""
        h = self.h
        cached = self._cache.get("scan") if self.const_zeta else None
        if cached is None:
            p, q = self._own_coeffs(Z, B)
            mats = list(_expm2(p, q, h))
            for xg in _GAUSS_X:
                _, e12, _, e22 = _expm2(p, q, h * (1.0 - float(xg)))
                mats += [e12, e22]
            cached = tuple(mats)
            if self.const_zeta:
                self._cache["scan"] = cached
        a11, a12, a21, a22 = cached[:4]
        kern = cached[4:]
        c0, c1, alpha, beta = self._moment_cubic(Q, kj1, kj2, h)
        b1 = np.zeros_like(c0)
        b2 = np.zeros_like(c0)
        for gi, xg in enumerate(_GAUSS_X):
            t = float(xg)
            f = (
                float(npoly.polyval(t, _H00)) * c0
                + float(npoly.polyval(t, _H10)) * alpha
                + float(npoly.polyval(t, _H01)) * c1
                + float(npoly.polyval(t, _H11)) * beta
            )
            if nh is not None:
                f += nh
            wgt = h * float(_GAUSS_W[gi])
            b1 += (wgt * kern[2 * gi]) * f
            b2 += (wgt * kern[2 * gi + 1]) * f
        self._zeta_scale(b1, Z)
        self._zeta_scale(b2, Z)
        y0, v0 = self.y, self.v
        mats4 = [a11, a12, a21, a22]
        varying = a11.ndim == 4
        m0 = [x[0] for x in mats4] if varying else mats4
        b1[0] += m0[0] * y0 + m0[1] * v0
        b2[0] += m0[2] * y0 + m0[3] * v0
        # log-depth scan of z_j+1 = A_j z_j + b_j (Hillis-Steele on affine maps)
        d = 1
        while d < B:
            hi = [x[d:] for x in mats4] if varying else mats4
            y_prev, v_prev = b1[:-d], b2[:-d]
            t1 = hi[0] * y_prev + hi[1] * v_prev
            t2 = hi[2] * y_prev + hi[3] * v_prev
            b1[d:] += t1
            b2[d:] += t2
            if varying:
                lo = [x[:-d] for x in mats4]
                new = [
                    hi[0] * lo[0] + hi[1] * lo[2],
                    hi[0] * lo[1] + hi[1] * lo[3],
                    hi[2] * lo[0] + hi[3] * lo[2],
                    hi[2] * lo[1] + hi[3] * lo[3],
                ]
                mats4 = [x.copy() for x in mats4]
                for x, nw in zip(mats4, new, strict=True):
                    x[d:] = nw
            else:
                e11, e12, e21, e22 = mats4
                mats4 = [
                    e11 * e11 + e12 * e21,
                    e11 * e12 + e12 * e22,
                    e21 * e11 + e22 * e21,
                    e21 * e12 + e22 * e22,
                ]
            d *= 2
        return b1, b2

    def _rk4_block(
        self,
        B: int,
        Q: FloatArray,
        kj1: FloatArray,
        kj2: FloatArray,
        nh: FloatArray | None,
        Z: FloatArray,
    ) -> tuple[FloatArray, FloatArray]:
        """Instantaneous links: classical RK4 per step (a Python loop over steps)."""
        h, k1, k2 = self.h, self.k1, self.k2
        c0, c1, alpha, beta = self._moment_cubic(Q, kj1, kj2, h)
        cm = 0.5 * (c0 + c1) + 0.125 * (alpha - beta)
        if nh is not None:
            c0 = c0 + nh
            c1 = c1 + nh
            cm = cm + nh
        Y = np.empty_like(c0)
        V = np.empty_like(c0)
        y, v = self.y.copy(), self.v.copy()
        for j in range(B):
            z = -Z[j][None, :, None]

            def acc(yy: FloatArray, vv: FloatArray, f: FloatArray, z: FloatArray = z) -> FloatArray:
                return z * (self._apply_p(k1 * yy + k2 * vv) + f)

            a1y, a1v = v, acc(y, v, c0[j])
            a2y = v + 0.5 * h * a1v
            a2v = acc(y + 0.5 * h * a1y, a2y, cm[j])
            a3y = v + 0.5 * h * a2v
            a3v = acc(y + 0.5 * h * a2y, a3y, cm[j])
            a4y = v + h * a3v
            a4v = acc(y + h * a3y, a4y, c1[j])
            y = y + (h / 6.0) * (a1y + 2.0 * a2y + 2.0 * a3y + a4y)
            v = v + (h / 6.0) * (a1v + 2.0 * a2v + 2.0 * a3v + a4v)
            Y[j] = y
            V[j] = v
        return Y, V

    def _block_sampled(
        self, k0: int, B: int, Z: FloatArray, rows: IntArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Digital controller: u from the (delayed) states at each sample, held."""
        h, r, k1, k2 = self.h, self.r, self.k1, self.k2
        n, R, A = self.n, self.R, self.A
        ks = -(-k0 // r) * r
        cnt = (k0 + B - ks) // r + 1 if ks <= k0 + B else 0
        if cnt:
            Q, _, nt = self._delayed(ks, cnt, r, None)
            if nt is not None:
                Q = Q + nt
            zsamp = Z[(ks - k0) + r * np.arange(cnt)]
        else:
            Q = np.zeros((0, n, R, A))
            zsamp = np.zeros((0, R))
        gl = np.arange(k0, k0 + B + 1)
        slot = (gl // r) * r
        uidx = np.where(slot >= ks, (slot - ks) // r + 1, 0)  # 0 = held from before
        z_ext = np.concatenate([self.z_held[None, :], zsamp], axis=0)
        zstep = z_ext[uidx]  # zeta in effect on steps k0 .. k0 + B
        if self.p_kind == "zero":
            u_s = -zsamp[:, None, :, None] * Q
            u_ext = np.concatenate([self.u_held[None], u_s], axis=0)
            ustep = u_ext[uidx]  # u on steps k0 .. k0 + B
            if k0 == 0:
                self._set_d0(ustep[0])
            ub = ustep[:B]
            W = h * ub
            _prefix(W)
            i2 = (0.5 * h * h) * ub
            i2[1:] += h * W[:-1]
            _prefix(i2)
            Y = i2
            Y += self.y
            Y += (h * np.arange(1, B + 1)).reshape(B, 1, 1, 1) * self.v
            V = W
            V += self.v
            U = ustep[1:]
            UL = ustep[:B]
            self.u_held = ustep[B].copy()
        else:
            Y = np.empty((B, n, R, A))
            V = np.empty((B, n, R, A))
            U = np.empty((B, n, R, A))
            y, v, u = self.y, self.v, self.u_held
            k = k0
            end = k0 + B
            UL = np.empty((B, n, R, A))
            while True:
                if k % r == 0:
                    i = (k - ks) // r
                    u = -zsamp[i][None, :, None] * (self._apply_p(k1 * y + k2 * v) + Q[i])
                    if k == 0:
                        self._set_d0(u)
                if k == end:
                    U[B - 1] = u  # the step starting at k0 + B
                    break
                e = min((k // r + 1) * r, end)
                # u holds on steps k .. e - 1; U's row j is the step starting at k0 + 1 + j
                U[max(k, k0 + 1) - k0 - 1 : e - k0 - 1] = u
                tt = (h * np.arange(1, e - k + 1)).reshape(-1, 1, 1, 1)
                Y[k - k0 : e - k0] = y + tt * v + (0.5 * tt * tt) * u
                V[k - k0 : e - k0] = v + tt * u
                UL[k - k0 : e - k0] = u  # the steps ending at k + 1 .. e
                y, v = Y[e - k0 - 1], V[e - k0 - 1]
                k = e
            self.u_held = u.copy()
        self.z_held = zstep[B].copy()
        self._write_history(k0, Y, V, U, UL)
        return Y[rows], V[rows], zstep

    # ------------------------------------------------------------------ main loop

    def run(self) -> SimResult:
        t_start = time.perf_counter()
        n, R, N, h, A = self.n, self.R, self.N, self.h, self.A
        ax = self.axes
        F = self.problem.offsets
        Fa = F[:, None, ax]  # (n, 1, A)
        T = self.out_idx.size
        x = np.empty((R, T, n, 2))
        v = np.empty((R, T, n, 2))
        zo = np.empty((T, R))
        zo[0] = self.zeta.take(0, 0)[0]
        x[:, 0] = self.problem.x0
        v[:, 0] = self.problem.v0
        filled = 1
        self.max_abs = np.full(
            R, max(float(np.abs(self.problem.x0).max()), float(np.abs(self.problem.v0).max()))
        )
        ff = self.ff
        self._t_start = t_start
        if A:
            self._next_report = 0.01
            k0 = 0
            blocks = 0
            with np.errstate(over="ignore", invalid="ignore"):
                while k0 < N:
                    if self.fast is not None and k0 >= self.fast_start:
                        filled = self._run_fast(k0, filled, x, v, zo, Fa)
                        break
                    B = min(self.B, N - k0)
                    self._ensure_capacity(k0, k0 + B)
                    if self.ebuf is not None:
                        self._fill_noise(k0 + B)
                    Z = self.zeta.take(k0, k0 + B)
                    lo = int(np.searchsorted(self.out_idx, k0 + 1))
                    hi = int(np.searchsorted(self.out_idx, k0 + B, side="right"))
                    rows_out = self.out_idx[lo:hi] - (k0 + 1)
                    watching = ff is not None and ff.watching
                    # while watching for fast-forward, every step's state is needed
                    rows = np.arange(B) if watching else np.append(rows_out, B - 1)
                    if self.sampled:
                        Yr, Vr, zstep = self._block_sampled(k0, B, Z, rows)
                    else:
                        Yr, Vr = self._block_continuous(k0, B, Z, rows)
                        zstep = Z
                    if hi > lo:
                        Yo = Yr[rows_out] if watching else Yr[:-1]
                        Vo = Vr[rows_out] if watching else Vr[:-1]
                        for ia, a in enumerate(ax):
                            x[:, lo:hi, :, a] = (Yo[:, :, :, ia] + F[:, a, None]).transpose(2, 0, 1)
                            v[:, lo:hi, :, a] = Vo[:, :, :, ia].transpose(2, 0, 1)
                        zo[lo:hi] = zstep[rows_out + 1]
                        filled = hi
                    self.y = Yr[-1].copy()
                    self.v = Vr[-1].copy()
                    k0 += B
                    blocks += 1
                    due = blocks % self.check_every == 0 or k0 >= N
                    if due and not self._check(Fa):
                        break
                    if ff is not None and ff.update(
                        k0, self.y, self.v, Yr if watching else None, Vr, 1, due, self._left
                    ):
                        filled = self._fill_consensus(k0, filled, x, v, zo, self.y, self.v)
                        break
                    self._report(k0)
        else:
            filled = T
            zo[:] = zo[0]
        if self.progress is not None:
            self.progress(1.0)
        keep = max(filled, 1)
        t = (self.out_idx[:keep] * h).astype(np.float64)
        if keep < T:
            x, v, zo = x[:, :keep].copy(), v[:, :keep].copy(), zo[:keep]
        x0, v0 = self.problem.x0, self.problem.v0
        for a in range(2):
            if a not in ax:
                # an axis left out moves in exact consensus: x = x0 + v0 t
                x[..., a] = x0[None, None, :, a] + t[None, :, None] * v0[None, None, :, a]
                v[..., a] = v0[None, None, :, a]
                peak = float(np.abs(x[:, -1, :, a]).max()) if keep else 0.0
                self.max_abs = np.maximum(self.max_abs, peak)
        for r in np.flatnonzero(~self.alive):
            # samples after the divergence are not a state: blank them
            xr = x[r]
            ok = np.isfinite(xr).all(axis=(1, 2)) & (np.abs(xr).max(axis=(1, 2)) <= _DIVERGED)
            if not ok.all():
                first = int(np.argmin(ok))
                x[r, first:] = np.nan
                v[r, first:] = np.nan
        ff_from = None if ff is None or ff.at is None else ff.at * h
        method = self.method
        if ff_from is not None:
            method += f", fast-forward from t={ff_from:.6g} s"
        return SimResult(
            problem=self.problem,
            t=t,
            x=x,
            v=v,
            zeta=np.ascontiguousarray(zo.T),
            dt=h,
            duration=self.duration,
            noise=self.noise,
            seed=self.seed,
            sampled_rate_hz=self.rate,
            diverged=~self.alive,
            max_abs_state=self.max_abs,
            method=method,
            wall_time_s=time.perf_counter() - t_start,
            fast_forward_from_s=ff_from,
        )

    def _report(self, k0: int) -> None:
        if self.progress is not None and k0 / self.N >= self._next_report:
            self.progress(k0 / self.N)
            self._next_report = k0 / self.N + 0.01

    def _left(self, k_end: int) -> float:
        """Estimated seconds of integration left after grid index k_end."""
        spent = time.perf_counter() - self._t_start
        return spent * (self.N - k_end) / max(k_end, 1)

    def _run_fast(
        self,
        k0: int,
        filled: int,
        x: FloatArray,
        v: FloatArray,
        zo: FloatArray,
        Fa: FloatArray,
    ) -> int:
        """The rest of the run on the fast path (``_FastExact``); returns outputs filled."""
        fast = self.fast
        assert fast is not None
        n, R, A, N, B = self.n, self.R, self.A, self.N, fast.B
        k1, k2 = self.k1, self.k2
        ff = self.ff
        fast.start(k0, self.sbuf, self.dbuf, self._pos(k0), self.v)
        idx = self.out_idx
        lo0 = filled
        # output j (>= lo0) falls in the block starting at k_b = k0 + B q, at row rel
        q = (idx[lo0:] - k0 - 1) // B
        rel = (idx[lo0:] - k0 - 1 - B * q).astype(np.intp)
        ends = np.minimum(np.arange(k0 + B, N + B, B), N)
        his = (np.searchsorted(idx, ends, side="right") - lo0).tolist()
        so = np.empty((n, fast.CA, 2, idx.size - lo0))  # s and v at the output times
        lo = 0
        k_done = k0
        all_v = fast.all_v
        every = self.check_every
        countdown = every
        report = self.progress is not None
        for hi in his:
            Bk = B if k0 + B <= N else N - k0
            watching = ff is not None and ff.watch_from is not None
            full = all_v or watching
            if full:
                vrows = None
            elif hi > lo:
                vrows = np.append(rel[lo:hi], Bk - 1)
            else:
                vrows = np.array([Bk - 1])
            blk, vr = fast.block(k0, Bk, vrows)
            if hi > lo:
                r_o = rel[lo:hi]
                so[:, :, 0, lo:hi] = blk[:, :, r_o, 0]
                so[:, :, 1, lo:hi] = (vr[:, r_o] if full else vr[:, :-1]).reshape(n, -1, hi - lo)
            lo = hi
            k0 += Bk
            k_done = k0
            countdown -= 1
            due = countdown == 0 or k0 >= N
            if not (due or watching):
                continue
            if due:
                countdown = every
            y_end = ((fast.s0 - k2 * fast.v0) / k1).reshape(n, R, A)
            v_end = fast.v0.reshape(n, R, A)
            if due:
                bad = self._check_state(y_end, v_end, Fa)
                if bad.size:
                    fast.kill(bad, R)
                    if not np.any(self.alive):
                        break
            if ff is not None:
                y_all: FloatArray | None = None
                v_all: FloatArray = v_end
                if watching:
                    v_all = vr.reshape(n, -1, Bk)
                    y_all = (blk[:, :, :, 0] - k2 * v_all) / k1
                if ff.update(k0, y_end, v_end, y_all, v_all, 0, due, self._left):
                    break
            if report:
                self._report(k0)
        m = lo
        s_o, v_o = so[:, :, 0, :m], so[:, :, 1, :m]
        y_o = ((s_o - k2 * v_o) / k1).reshape(n, R, A, m)
        v_o = v_o.reshape(n, R, A, m)
        F = self.problem.offsets
        for ia, a in enumerate(self.axes):
            x[:, lo0 : lo0 + m, :, a] = y_o[:, :, ia].transpose(1, 2, 0) + F[:, a]
            v[:, lo0 : lo0 + m, :, a] = v_o[:, :, ia].transpose(1, 2, 0)
        zo[lo0 : lo0 + m] = fast.z
        filled = lo0 + m
        self.y = ((fast.s0 - k2 * fast.v0) / k1).reshape(n, R, A)
        self.v = fast.v0.reshape(n, R, A).copy()
        if ff is not None and ff.at == k_done:
            filled = self._fill_consensus(k_done, filled, x, v, zo, self.y, self.v)
        return filled

    def _fill_consensus(
        self,
        k_ff: int,
        filled: int,
        x: FloatArray,
        v: FloatArray,
        zo: FloatArray,
        y_end: FloatArray,
        v_end: FloatArray,
    ) -> int:
        """Fast-forward: outputs after grid index k_ff follow the exact consensus motion
        x_i = F_i + c + w (t - t_ff), v_i = w (w = 0 for the "none" model)."""
        c = y_end.mean(axis=0)  # (R, A)
        w = v_end.mean(axis=0) if self.problem.self_delay == "matched" else np.zeros_like(c)
        dt_rest = (self.out_idx[filled:] - k_ff) * self.h
        F = self.problem.offsets
        for ia, a in enumerate(self.axes):
            ci, wi = c[:, ia, None, None], w[:, ia, None, None]
            x[:, filled:, :, a] = F[None, None, :, a] + (ci + wi * dt_rest[None, :, None])
            v[:, filled:, :, a] = wi
        zo[filled:] = zo[filled - 1]
        if filled < x.shape[1]:
            xa, va = x[:, filled:][..., self.axes], v[:, filled:][..., self.axes]
            peak = np.maximum(np.abs(xa).max(axis=(1, 2, 3)), np.abs(va).max(axis=(1, 2, 3)))
            self.max_abs = np.maximum(self.max_abs, peak)
        return int(x.shape[1])

    def _check_state(self, y: FloatArray, v: FloatArray, Fa: FloatArray) -> IntArray:
        """Track |state| at a block end; returns the runs that have just diverged."""
        if self.R == 1:
            mx = np.array([max(float(np.abs(y + Fa).max()), float(np.abs(v).max()))])
        else:
            mx = np.maximum(np.abs(y + Fa).max(axis=(0, 2)), np.abs(v).max(axis=(0, 2)))
        bad = ~np.isfinite(mx) | (mx > _DIVERGED)
        good = self.alive & ~bad
        self.max_abs[good] = np.maximum(self.max_abs[good], mx[good])
        newly = self.alive & bad
        runs: IntArray = np.flatnonzero(newly)
        if runs.size:
            _log.info("simulate: run(s) %s diverged", runs.tolist())
            self.alive[runs] = False
        return runs

    def _check(self, Fa: FloatArray) -> bool:
        """Track |state| at block ends; freeze diverged runs as NaN. False when none is left."""
        runs = self._check_state(self.y, self.v, Fa)
        if runs.size:
            self.y[:, runs] = np.nan
            self.v[:, runs] = np.nan
            self.sbuf[:, :, runs] = np.nan
            self.dbuf[:, :, runs] = np.nan
            if self.dlbuf is not None:
                self.dlbuf[:, :, runs] = np.nan
        return bool(np.any(self.alive))


# ----------------------------------------------------------------------------- API


def simulate(
    problem: SimProblem,
    *,
    duration: float,
    dt: float = 1e-3,
    noise: NoiseSpec = NoiseSpec(),  # frozen, so one shared default is safe
    runs: int = 1,
    seed: int | None = 0,
    sampled_rate_hz: float | None = None,
    n_out: int = 2000,
    output_dt: float | None = None,
    progress: Callable[[float], None] | None = None,
    fast_forward: bool = True,
) -> SimResult:
    """Simulate ``problem`` for ``duration`` seconds (see the module docstring).

    ``dt`` is the largest step (s, at most 0.01 for accuracy); the step actually used
    may be smaller (a delay below dt, a sampled rate). ``runs`` noise realisations run
    at once from the same initial state; ``seed`` seeds numpy's ``default_rng``.
    ``sampled_rate_hz``: simulate the digital controller (zero-order hold) instead of
    the continuous law. Outputs: ``n_out`` samples evenly spread over the run (or one
    every ``output_dt`` seconds). ``progress`` is called with the fraction done.
    Bad arguments raise :class:`~fleet.errors.SimulationError`.
    """
    if not isinstance(problem, SimProblem):
        raise SimulationError("problem must be a SimProblem")
    if not isinstance(noise, NoiseSpec):
        raise SimulationError("noise must be a NoiseSpec")
    if not _finite_number(duration) or duration <= 0:
        raise SimulationError(f"duration must be a finite number > 0 s, got {duration!r}")
    if not _finite_number(dt) or dt <= 0:
        raise SimulationError(f"dt must be a finite number > 0 s, got {dt!r}")
    if dt > MAX_DT:
        raise SimulationError(
            f"dt = {dt:g} s is too coarse; use dt <= {MAX_DT:g} s (delays are tens of ms)"
        )
    if isinstance(runs, bool) or not isinstance(runs, int | np.integer) or runs < 1:
        raise SimulationError(f"runs must be an integer >= 1, got {runs!r}")
    if sampled_rate_hz is not None and (
        not _finite_number(sampled_rate_hz) or sampled_rate_hz <= 0
    ):
        raise SimulationError(f"sampled rate must be a number > 0 Hz, got {sampled_rate_hz!r}")
    if isinstance(n_out, bool) or not isinstance(n_out, int | np.integer) or n_out < 2:
        raise SimulationError(f"n_out must be an integer >= 2, got {n_out!r}")
    if output_dt is not None and (not _finite_number(output_dt) or output_dt <= 0):
        raise SimulationError(f"output_dt must be a number > 0 s, got {output_dt!r}")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int | np.integer)):
        raise SimulationError(f"seed must be an integer or None, got {seed!r}")
    if duration / dt > 1e9:
        raise SimulationError(f"{duration / dt:.3g} steps is too many; raise dt or shorten the run")
    engine = _Engine(
        problem,
        duration=float(duration),
        dt=float(dt),
        noise=noise,
        runs=int(runs),
        seed=None if seed is None else int(seed),
        sampled_rate_hz=None if sampled_rate_hz is None else float(sampled_rate_hz),
        n_out=int(n_out),
        output_dt=None if output_dt is None else float(output_dt),
        progress=progress,
        fast_forward=bool(fast_forward),
    )
    return engine.run()
