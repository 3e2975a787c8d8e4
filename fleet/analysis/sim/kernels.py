"""The simulator's numeric kernels: cubic Hermite weights of a delayed tap, the 2x2
matrix exponential, few-pass linear combinations and in-place prefix sums."""

from __future__ import annotations

import math

import numpy as np
import numpy.polynomial.polynomial as npoly

from fleet.analysis.sim.problem import FloatArray, IntArray

# Cubic Hermite basis on [0, 1] (ascending coefficients): value at 0, slope at 0,
# value at 1, slope at 1.
H00 = np.array([1.0, 0.0, -3.0, 2.0])
H10 = np.array([0.0, 1.0, -2.0, 1.0])
H01 = np.array([0.0, 0.0, 3.0, -2.0])
H11 = np.array([0.0, 0.0, -1.0, 1.0])
# 3-point Gauss-Legendre rule on [0, 1]
GAUSS_X = np.array([0.5 - math.sqrt(15.0) / 10.0, 0.5, 0.5 + math.sqrt(15.0) / 10.0])
GAUSS_W = np.array([5.0, 8.0, 5.0]) / 18.0


def hermite_weights(theta: FloatArray, h: float) -> tuple[list[FloatArray], ...]:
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
        k: npoly.polyval(theta, c) for k, c in (("00", H00), ("10", H10), ("01", H01), ("11", H11))
    }
    ia1: dict[str, FloatArray] = {}
    ib1: dict[str, FloatArray] = {}
    ia2: dict[str, FloatArray] = {}
    ib2: dict[str, FloatArray] = {}
    for key, c in (("00", H00), ("10", H10), ("01", H01), ("11", H11)):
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


def expm2(p: FloatArray, q: FloatArray, t: float) -> tuple[FloatArray, ...]:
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


def equal_runs(values: IntArray) -> list[tuple[int, int]]:
    """(start, stop) of each run of equal values in a sorted array."""
    bounds = np.flatnonzero(np.diff(values)) + 1
    return [
        (int(a), int(b)) for a, b in zip(np.r_[0, bounds], np.r_[bounds, values.size], strict=True)
    ]


def lincomb(terms: list[FloatArray], coefs: list[float]) -> FloatArray:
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


def prefix(a: FloatArray) -> None:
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
