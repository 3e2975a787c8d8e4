"""What to simulate and how: the problem (graph, delays, gains, start, formation), the
noise, and the checked options of one :func:`~fleet.analysis.sim.simulate` call."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from fleet.errors import SimulationError

if TYPE_CHECKING:
    from fleet.config import FleetConfig

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]
SelfDelay = Literal["matched", "none"]
NoiseMode = Literal["none", "constant", "uniform", "gaussian"]

MAX_DT = 0.01
"""Largest step accepted (s): coarser steps would not resolve delays of tens of ms."""


def finite_number(value: object) -> bool:
    """Whether ``value`` is a finite int or float (numpy's included, bool not)."""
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
    ``k3`` (1/s, >= 0) is the law's absolute velocity damping ``-k3 v_i`` (the own
    velocity, undelayed, not scaled by zeta; 0: the paper's system).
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
    k3: float = 0.0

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
        for name in ("k1", "k2", "k3"):
            value = getattr(self, name)
            if not finite_number(value):
                raise SimulationError(f"{name}: must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.k3 < 0:
            raise SimulationError(f"k3: must be >= 0 (0: the paper's law), got {self.k3!r}")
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
            k3=float(cfg.gains.k3),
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
            if not finite_number(value):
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


NO_NOISE = NoiseSpec()
"""The default noise: zeta = 1, no measurement noise."""


def fixed_zeta(noise: NoiseSpec) -> float | None:
    """zeta of every step when it is not random (1 without noise), else None."""
    if noise.mode == "none":
        return 1.0
    if noise.mode == "constant":
        return float(noise.constant)
    return None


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


@dataclass(frozen=True)
class SimOptions:
    """The checked options of one simulation (see :func:`sim_options`)."""

    duration: float
    dt: float
    noise: NoiseSpec
    runs: int
    seed: int | None
    sampled_rate_hz: float | None
    n_out: int
    output_dt: float | None
    fast_forward: bool


def sim_options(
    *,
    duration: float,
    dt: float = 1e-3,
    noise: NoiseSpec = NO_NOISE,
    runs: int = 1,
    seed: int | None = 0,
    sampled_rate_hz: float | None = None,
    n_out: int = 2000,
    output_dt: float | None = None,
    fast_forward: bool = True,
) -> SimOptions:
    """:func:`~fleet.analysis.sim.simulate`'s options, checked and normalised (same
    defaults). Bad arguments raise :class:`~fleet.errors.SimulationError`."""
    if not isinstance(noise, NoiseSpec):
        raise SimulationError("noise must be a NoiseSpec")
    if not finite_number(duration) or duration <= 0:
        raise SimulationError(f"duration must be a finite number > 0 s, got {duration!r}")
    if not finite_number(dt) or dt <= 0:
        raise SimulationError(f"dt must be a finite number > 0 s, got {dt!r}")
    if dt > MAX_DT:
        raise SimulationError(
            f"dt = {dt:g} s is too coarse; use dt <= {MAX_DT:g} s (delays are tens of ms)"
        )
    if isinstance(runs, bool) or not isinstance(runs, int | np.integer) or runs < 1:
        raise SimulationError(f"runs must be an integer >= 1, got {runs!r}")
    if sampled_rate_hz is not None and (not finite_number(sampled_rate_hz) or sampled_rate_hz <= 0):
        raise SimulationError(f"sampled rate must be a number > 0 Hz, got {sampled_rate_hz!r}")
    if isinstance(n_out, bool) or not isinstance(n_out, int | np.integer) or n_out < 2:
        raise SimulationError(f"n_out must be an integer >= 2, got {n_out!r}")
    if output_dt is not None and (not finite_number(output_dt) or output_dt <= 0):
        raise SimulationError(f"output_dt must be a number > 0 s, got {output_dt!r}")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int | np.integer)):
        raise SimulationError(f"seed must be an integer or None, got {seed!r}")
    if duration / dt > 1e9:
        raise SimulationError(f"{duration / dt:.3g} steps is too many; raise dt or shorten the run")
    return SimOptions(
        duration=float(duration),
        dt=float(dt),
        noise=noise,
        runs=int(runs),
        seed=None if seed is None else int(seed),
        sampled_rate_hz=None if sampled_rate_hz is None else float(sampled_rate_hz),
        n_out=int(n_out),
        output_dt=None if output_dt is None else float(output_dt),
        fast_forward=bool(fast_forward),
    )
