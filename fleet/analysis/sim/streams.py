"""The random streams of a run: zeta(t) per step and run, and the position-measurement
noise per step, robot, run and axis, both drawn in fixed-size chunks so that a seed
gives the same run whatever the block length."""

from __future__ import annotations

import numpy as np

from fleet.analysis.sim.problem import FloatArray, IntArray, NoiseSpec, fixed_zeta

_ZETA_CHUNK = 4096  # zeta drawn in fixed chunks so a seed gives the same run for any block


class ZetaStream:
    """zeta for step indices 0, 1, 2, ... (per run), drawn in fixed-size chunks."""

    def __init__(self, noise: NoiseSpec, runs: int, rng: np.random.Generator) -> None:
        self.noise = noise
        self.runs = runs
        self.rng = rng
        self.start = 0
        self.vals = np.empty((0, runs))
        self.const = fixed_zeta(noise)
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


class MeasurementNoise:
    """The noise on s = k1 (x - F) + k2 v for step indices 0, 1, 2, ..., (n, R, A) per
    step: drawn for both axes in chunks of ``chunk`` steps, the active ``axes`` kept."""

    def __init__(
        self,
        sigma_s: float,
        chunk: int,
        n: int,
        runs: int,
        axes: IntArray,
        rng: np.random.Generator,
    ) -> None:
        self.sigma_s = sigma_s
        self.chunk = chunk
        self.n = n
        self.runs = runs
        self.axes = axes
        self.rng = rng
        self.done = -1  # highest step index handed out
        self.cache = np.empty((0, n, runs, axes.size))
        self.cache_start = 0

    def next_rows(self, k_end: int) -> tuple[int, FloatArray]:
        """The steps after the last handed out, up to k_end or the end of the chunk:
        (first step index, rows)."""
        k = self.done + 1
        cache_end = self.cache_start + self.cache.shape[0]
        if k >= cache_end:
            draw = self.rng.standard_normal((self.chunk, self.n, self.runs, 2))
            self.cache = self.sigma_s * draw[..., self.axes]
            self.cache_start = cache_end
            cache_end += self.chunk
        stop = min(k_end + 1, cache_end)
        rows = self.cache[k - self.cache_start : stop - self.cache_start]
        self.done = stop - 1
        return k, rows
