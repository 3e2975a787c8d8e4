"""Tag position from ranges to anchors at known positions (least squares).

Method, in three steps:

1. **Linear start.** Subtracting the mean of the sphere equations
   ``|p - a_i|^2 = r_i^2`` removes ``|p|^2`` and leaves a linear system. When the
   anchors are coplanar (always with three, and in the usual room with every anchor
   on the ceiling) the out-of-plane coordinate drops out of that system; it is then
   recovered from the mean squared range, and of the two mirror solutions the one
   *below* the anchors is taken (``below_anchors``), since that is where robots are.
   With a known tag height (``z=...``) only x and y are unknown; that is better
   conditioned and what a ground robot should use.
2. **Gauss-Newton refinement** of the unsquared residuals ``r_i - |p - a_i|``, with
   a backtracking step so that a poor start cannot diverge. Noise-free ranges are
   reproduced to round-off.
3. **One-outlier rejection.** A non-line-of-sight range is too long, by tens of cm
   or more. If the residual RMS exceeds ``outlier_rms_m`` and enough anchors remain
   for the fit to stay over-determined without one (5+ in 3-D, 4+ with a known
   height), every leave-one-out fit is computed; the one with the smallest RMS is
   kept if it at least halves the RMS and the range it left out is *longer* than
   its fitted distance (NLOS never shortens a range). Only one range is ever
   dropped. Not done in 3-D with coplanar anchors: there the free height absorbs a
   bias well enough that the wrong range is often dropped, and the tail got worse.

   Measured (7 cm noise, one range +0.3..1.0 m, 400 seeds, horizontal error):
   6 anchors at mixed heights, 3-D: median 0.07 m (0.24 m without rejection), 95 %
   0.20 m (0.47 m). The 4 ceiling anchors with a known tag height: median 0.10 m
   (0.39 m), but the 95 % stays about 0.7 m either way: with 3 ranges left for 2
   unknowns a wrong subset can fit as well as the right one.

Cost: what the linear start derives from the anchors alone (their spread's rank and
plane, the linear system's matrix) is kept per anchor set, and each accepted step's
distances serve the next Jacobian; both give the same bits as computing them afresh
(``tests/sim_hw/test_same_outputs.py`` holds the plain form), in fewer numpy calls.

Inputs are plain sequences or numpy arrays in metres; this module knows nothing of
``fleet.toml`` (pass ``[a.pos for a in config.uwb.anchors]``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from firmware_iface.errors import FirmwareError
from firmware_iface.uwb_tlv import LocationReport

__all__ = [
    "ConfiguredAnchor",
    "Fix",
    "MultilaterationError",
    "multilaterate",
    "multilaterate_configured",
    "multilaterate_report",
]

FloatArray = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]

DEFAULT_OUTLIER_RMS_M: Final = 0.1
# Relative singular value under which anchor geometry counts as flat (coplanar) or
# as a line: a 1 cm sag over a 5 m room gives no usable height information.
_FLAT: Final = 2e-3


class MultilaterationError(FirmwareError, ValueError):
    """The ranges and anchors cannot give a position (too few, degenerate geometry, bad input)."""


@dataclass(frozen=True, slots=True)
class Fix:
    """A solved position.

    ``residuals_m`` (measured minus fitted range) has one entry per given anchor,
    dropped ones included; ``residual_rms_m`` is over the ``used`` anchors only.
    """

    position: Vec3
    residual_rms_m: float
    residuals_m: tuple[float, ...]
    used: tuple[int, ...]
    dropped: tuple[int, ...]
    iterations: int


def _as_inputs(
    anchors: Sequence[Sequence[float]] | FloatArray, ranges: Sequence[float] | FloatArray
) -> tuple[FloatArray, FloatArray]:
    a = np.asarray(anchors, dtype=np.float64)
    r = np.asarray(ranges, dtype=np.float64).reshape(-1)
    if a.ndim != 2 or a.shape[1] != 3:
        raise MultilaterationError(f"anchors must be N x 3 positions, got shape {a.shape}")
    if a.shape[0] != r.shape[0]:
        raise MultilaterationError(f"{a.shape[0]} anchors but {r.shape[0]} ranges")
    if a.shape[0] < 3:
        raise MultilaterationError(
            f"{a.shape[0]} range(s) given; at least 3 anchors are needed to locate a tag"
        )
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(r))):
        raise MultilaterationError("anchor positions and ranges must be finite")
    if np.any(r < 0):
        raise MultilaterationError("ranges must not be negative")
    return a, r


def _rank(centred: FloatArray) -> tuple[int, FloatArray]:
    """Rank of the anchor spread (0-3) and the right singular vectors (rows)."""
    _, s, vt = np.linalg.svd(centred, full_matrices=True)
    scale = max(float(s[0]) if s.size else 0.0, 1e-12)
    return int(np.sum(s > _FLAT * scale)), vt


@dataclass(frozen=True, slots=True)
class _Geometry:
    """What the linear start needs of the anchors alone, worked out once per anchor set.

    An emulated tag solves ten fixes a second against the same four anchors; these are
    the very arrays the start would compute each time, so caching them changes no bit
    of the answer. ``rank`` is of the anchors' spread in 3-D (of their x, y with a known
    height); ``matrix`` the linear system's (``-2`` times the centred coordinates);
    ``sq_centred`` their centred squared norms; ``basis`` and ``normal`` the plane of
    coplanar anchors (``normal`` pointing down), else None.
    """

    mean: FloatArray
    rank: int
    matrix: FloatArray | None
    sq_centred: FloatArray | None
    q: FloatArray | None
    basis: FloatArray | None
    normal: FloatArray | None


_GEOMETRY_CACHE: dict[tuple[bytes, tuple[int, ...], bool], _Geometry] = {}
_GEOMETRY_CACHE_MAX: Final = 512


def _geometry(a: FloatArray, known_z: bool) -> _Geometry:
    key = (a.tobytes(), a.shape, known_z)
    geometry = _GEOMETRY_CACHE.get(key)
    if geometry is None:
        geometry = _make_geometry(a, known_z)
        if len(_GEOMETRY_CACHE) >= _GEOMETRY_CACHE_MAX:
            _GEOMETRY_CACHE.clear()  # a caller cycling through many anchor sets
        _GEOMETRY_CACHE[key] = geometry
    return geometry


def _make_geometry(a: FloatArray, known_z: bool) -> _Geometry:
    if known_z:
        q = a[:, :2]
        mean = q.mean(axis=0)
        c = q - mean
        rank, _ = _rank(c)
        if rank < 2:
            return _Geometry(mean, rank, None, None, None, None, None)
        qq = np.sum(q**2, axis=1)
        return _Geometry(mean, rank, -2.0 * c, qq - qq.mean(), None, None, None)
    mean = a.mean(axis=0)
    c = a - mean
    rank, vt = _rank(c)
    if rank == 3:
        aa = np.sum(c**2, axis=1)
        return _Geometry(mean, rank, -2.0 * c, aa - aa.mean(), None, None, None)
    if rank < 2:
        return _Geometry(mean, rank, None, None, None, None, None)
    basis = vt[:2]
    normal = vt[2]
    q = c @ basis.T
    qq = np.sum(q**2, axis=1)
    if normal[2] > 0:
        normal = -normal
    return _Geometry(
        mean, rank, -2.0 * (q - q.mean(axis=0)), qq - qq.mean(), q, basis, normal
    )


def _linear_start(a: FloatArray, r: FloatArray, z: float | None, below: bool) -> FloatArray:
    g = _geometry(a, z is not None)
    if z is not None:
        # Known height: reduce to horizontal ranges, solve x, y only.
        if g.rank < 2:
            raise MultilaterationError("the anchors are collinear seen from above; x, y unknown")
        assert g.matrix is not None and g.sq_centred is not None
        h2 = r**2 - (z - a[:, 2]) ** 2
        rhs = (h2 - h2.mean()) - g.sq_centred
        xy, *_ = np.linalg.lstsq(g.matrix, rhs, rcond=None)
        return np.array([xy[0], xy[1], z])

    rr = r**2
    if g.rank == 3:
        assert g.matrix is not None and g.sq_centred is not None
        rhs = (rr - rr.mean()) - g.sq_centred
        p, *_ = np.linalg.lstsq(g.matrix, rhs, rcond=None)
        return np.asarray(p + g.mean, dtype=np.float64)
    if g.rank < 2:
        raise MultilaterationError("the anchors are collinear; the position is not determined")
    # Coplanar anchors: in-plane coordinates linearly, the offset from the mean range.
    assert g.matrix is not None and g.sq_centred is not None
    assert g.q is not None and g.basis is not None and g.normal is not None
    rhs = (rr - rr.mean()) - g.sq_centred
    uv, *_ = np.linalg.lstsq(g.matrix, rhs, rcond=None)
    offset2 = float(np.mean(rr - np.sum((g.q - uv) ** 2, axis=1)))
    h = math.sqrt(max(offset2, 0.0))
    side = 1.0 if below else -1.0
    if abs(g.normal[2]) < 1e-12:
        side = 1.0
    return np.asarray(g.mean + uv @ g.basis + side * h * g.normal, dtype=np.float64)


# Gauss-Newton stops once a step moves the tag less than this: a nanometre is far below
# the tags' millimetre ranges, and iterating on to round-off only costs time (the
# emulated tags solve 10 fixes a second each).
_STEP_TOL_M = 1e-9


def _distances(p: FloatArray, a: FloatArray) -> FloatArray:
    d = p - a
    out: FloatArray = np.sqrt(np.einsum("ij,ij->i", d, d))
    return out


def _gauss_newton_step(unit: FloatArray, residual: FloatArray) -> FloatArray:
    # ``unit`` is minus the Jacobian: negating both factors of each product changes no
    # bit, so J^T J and J^T (-residual) are computed from it as they are.
    # The normal equations are a third of lstsq's cost for these 3- or 2-column systems;
    # lstsq (SVD) only where they are singular, as with a tag at the anchors' height.
    ut = unit.T
    try:
        return np.asarray(np.linalg.solve(ut @ unit, ut @ residual), dtype=np.float64)
    except np.linalg.LinAlgError:
        step, *_ = np.linalg.lstsq(-unit, -residual, rcond=None)
        return np.asarray(step, dtype=np.float64)


def _refine(
    a: FloatArray, r: FloatArray, p0: FloatArray, fixed_z: bool, max_iterations: int
) -> tuple[FloatArray, FloatArray, int]:
    """The refined position, the distances from it to the anchors, the iterations.

    Each accepted trial's distances serve the next iteration's Jacobian, rather than
    being computed again from the same position.
    """
    p = p0.copy()
    d = p - a
    dist = np.sqrt(np.einsum("ij,ij->i", d, d))
    e = r - dist
    current = float(e @ e)
    iterations = 0
    for iterations in range(1, max_iterations + 1):  # noqa: B007 - reported to the caller
        safe = np.maximum(dist, 1e-12)
        residual = r - safe
        unit = d / safe[:, None]
        # A fresh C-ordered array, as the plain form's sliced Jacobian was.
        step = _gauss_newton_step(unit[:, :2].copy() if fixed_z else unit, residual)
        components = step.tolist()
        if not all(math.isfinite(x) for x in components):
            break
        full = np.array([components[0], components[1], 0.0]) if fixed_z else step
        size = math.sqrt(float(full @ full))
        if size < max(_STEP_TOL_M, 1e-12 * math.sqrt(float(p @ p))):
            break  # converged: the line search would only halve a round-off step
        t = 1.0
        while t > 1e-6:
            trial = p + full if t == 1.0 else p + t * full
            trial_d = trial - a
            trial_dist = np.sqrt(np.einsum("ij,ij->i", trial_d, trial_d))
            trial_e = r - trial_dist
            trial_cost = float(trial_e @ trial_e)
            if trial_cost <= current:
                break
            t *= 0.5
        else:
            break  # no descent left: at the minimum to round-off
        p, previous, current = trial, current, trial_cost
        d, dist = trial_d, trial_dist
        if t * size < max(_STEP_TOL_M, 1e-12 * math.sqrt(float(p @ p))):
            break
        if previous - current <= 1e-30:
            break
    return p, dist, iterations


def _solve(
    a: FloatArray, r: FloatArray, z: float | None, below: bool, max_iterations: int
) -> tuple[FloatArray, float, int]:
    p0 = _linear_start(a, r, z, below)
    p, dist, iterations = _refine(a, r, p0, z is not None, max_iterations)
    residual = r - dist
    return p, float(np.sqrt(np.mean(residual**2))), iterations


def multilaterate(
    anchors: Sequence[Sequence[float]] | FloatArray,
    ranges: Sequence[float] | FloatArray,
    *,
    z: float | None = None,
    below_anchors: bool = True,
    outlier_rms_m: float | None = DEFAULT_OUTLIER_RMS_M,
    max_iterations: int = 50,
) -> Fix:
    """Least-squares position from ``ranges[i]`` to ``anchors[i]`` (metres).

    ``z`` fixes the tag height and solves x, y only. ``below_anchors`` picks the mirror
    solution under coplanar anchors. ``outlier_rms_m=None`` turns off rejection.
    Raises :class:`MultilaterationError` with fewer than 3 anchors or degenerate geometry.
    """
    a, r = _as_inputs(anchors, ranges)
    if z is not None and not np.isfinite(z):
        raise MultilaterationError(f"known height z must be finite, got {z}")
    n = a.shape[0]
    unknowns = 2 if z is not None else 3
    p, rms, iterations = _solve(a, r, z, below_anchors, max_iterations)
    used = tuple(range(n))
    dropped: tuple[int, ...] = ()
    flat_3d = z is None and _geometry(a, False).rank < 3
    if outlier_rms_m is not None and rms > outlier_rms_m and n >= unknowns + 2 and not flat_3d:
        best: tuple[float, int, FloatArray, int] | None = None
        for k in range(n):
            keep = np.arange(n) != k
            try:
                pk, rk, ik = _solve(a[keep], r[keep], z, below_anchors, max_iterations)
            except MultilaterationError:
                continue  # that subset is degenerate; the others may not be
            if r[k] - np.linalg.norm(pk - a[k]) <= 0.0:
                continue  # left-out range is short of the fit: not what NLOS does
            if best is None or rk < best[0]:
                best = (rk, k, pk, ik)
        if best is not None and best[0] <= 0.5 * rms:
            rms, k, p, iterations = best
            used = tuple(i for i in range(n) if i != k)
            dropped = (k,)
    residuals = r - np.linalg.norm(p - a, axis=1)
    return Fix(
        position=(float(p[0]), float(p[1]), float(p[2])),
        residual_rms_m=rms,
        residuals_m=tuple(float(x) for x in residuals),
        used=used,
        dropped=dropped,
        iterations=iterations,
    )


def multilaterate_report(
    report: LocationReport,
    *,
    z: float | None = None,
    below_anchors: bool = True,
    outlier_rms_m: float | None = DEFAULT_OUTLIER_RMS_M,
) -> Fix:
    """Solve from a tag-mode ``dwm_loc_get`` report, using the anchor positions it carries."""
    anchors: list[Vec3] = []
    for rng in report.ranges:
        if rng.anchor is None:
            raise MultilaterationError(
                f"range to 0x{rng.address:04X} carries no anchor position (anchor-mode report)"
            )
        anchors.append((rng.anchor.x_m, rng.anchor.y_m, rng.anchor.z_m))
    return multilaterate(
        anchors,
        [rng.distance_m for rng in report.ranges],
        z=z,
        below_anchors=below_anchors,
        outlier_rms_m=outlier_rms_m,
    )


@dataclass(frozen=True, slots=True)
class ConfiguredAnchor:
    """An anchor as the fleet file knows it: surveyed position, UWB address if given."""

    position: Vec3
    address: int | None = None


def multilaterate_configured(
    report: LocationReport,
    anchors: Sequence[ConfiguredAnchor],
    *,
    match_radius_m: float = 0.5,
    z: float | None = None,
    below_anchors: bool = True,
    outlier_rms_m: float | None = DEFAULT_OUTLIER_RMS_M,
) -> Fix:
    """Solve a ``dwm_loc_get`` report from the *configured* anchor positions.

    The positions stored in the anchors themselves are often the installer's rough
    guess; the fleet file holds the surveyed ones. Each range is matched to a
    configured anchor by UWB address when the file gives addresses, otherwise by the
    anchor position the tag reports (the nearest configured anchor within
    ``match_radius_m``). Ranges that match no configured anchor are left out.
    """
    by_address = {a.address: a for a in anchors if a.address is not None}
    known = np.array([a.position for a in anchors], dtype=np.float64).reshape(-1, 3)
    chosen: list[Vec3] = []
    ranges: list[float] = []
    for rng in report.ranges:
        match = by_address.get(rng.address)
        if match is None and rng.anchor is not None and known.size:
            reported = np.array([rng.anchor.x_m, rng.anchor.y_m, rng.anchor.z_m])
            gaps = np.linalg.norm(known - reported, axis=1)
            best = int(np.argmin(gaps))
            if gaps[best] <= match_radius_m:
                match = anchors[best]
        if match is not None:
            chosen.append(match.position)
            ranges.append(rng.distance_m)
    if len(chosen) < 3:
        raise MultilaterationError(
            f"{len(chosen)} of {len(report.ranges)} ranges match a configured anchor (by "
            f"address, or within {match_radius_m:g} m of the position the tag reports); "
            "at least 3 are needed: check the [uwb] anchors of the fleet file"
        )
    return multilaterate(
        chosen, ranges, z=z, below_anchors=below_anchors, outlier_rms_m=outlier_rms_m
    )
