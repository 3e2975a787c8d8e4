"""Communication graph of the fleet: weighted Laplacian, delay classes, connectivity.

Conventions (paper section 2.1, DESIGN.md): a link ``from = j, to = i`` means robot
``i`` uses robot ``j``'s state, so ``a_ij = weight`` and ``L = D - A`` with ``D`` the
diagonal of in-degrees (row sums of ``A``). Every row of ``L`` sums to zero, so the
all-ones vector is a right eigenvector for eigenvalue 0 whatever the weights.

A *delay class* groups the links that share one delay value: ``L_d`` is the
Laplacian of those links alone and ``sum_d L_d = L`` (paper eq. 14).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from fleet.config import FleetConfig

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]

# Delays closer than this (seconds) are one class: a netem or ping figure is never
# finer than a microsecond, and merging keeps the characteristic equation small.
DELAY_CLASS_RESOLUTION = 1e-9


@dataclass(frozen=True)
class DelayClass:
    """Links sharing one delay: their adjacency ``A_d`` and Laplacian ``L_d``."""

    delay: float
    adjacency: FloatArray
    laplacian: FloatArray


@dataclass(frozen=True)
class Topology:
    """The weighted directed graph of who uses whose state, with per-link delays."""

    ids: tuple[str, ...]
    adjacency: FloatArray  # (n, n): adjacency[i, j] = a_ij, robot i uses robot j
    delays: FloatArray  # (n, n): delay of link j -> i in seconds (0 where no link)

    @classmethod
    def from_config(cls, cfg: FleetConfig) -> Topology:
        n = len(cfg.robots)
        index = cfg.index
        adjacency = np.zeros((n, n))
        delays = np.zeros((n, n))
        for link in cfg.directed_links():
            i, j = index[link.target], index[link.source]
            adjacency[i, j] = link.weight
            delays[i, j] = link.delay
        return cls(ids=cfg.robot_ids, adjacency=adjacency, delays=delays)

    @classmethod
    def from_matrices(
        cls, adjacency: FloatArray, delays: FloatArray | float, ids: tuple[str, ...] | None = None
    ) -> Topology:
        a = np.asarray(adjacency, dtype=float)
        n = a.shape[0]
        d = np.broadcast_to(np.asarray(delays, dtype=float), (n, n)).copy()
        d[a == 0] = 0.0
        return cls(ids=ids or tuple(f"r{k + 1}" for k in range(n)), adjacency=a, delays=d)

    @property
    def n(self) -> int:
        return len(self.ids)

    @property
    def laplacian(self) -> FloatArray:
        return laplacian_of(self.adjacency)

    @property
    def in_degrees(self) -> FloatArray:
        return np.asarray(self.adjacency.sum(axis=1), dtype=float)

    @property
    def directed(self) -> bool:
        """True unless every link has a reverse link of the same weight."""
        return not np.allclose(self.adjacency, self.adjacency.T, rtol=0.0, atol=1e-12)

    @property
    def links(self) -> list[tuple[int, int]]:
        """(target i, source j) pairs with a_ij > 0, row-major."""
        rows, cols = np.nonzero(self.adjacency)
        return list(zip(rows.tolist(), cols.tolist(), strict=True))

    def eigenvalues(self) -> ComplexArray:
        """Laplacian eigenvalues, sorted by modulus then by imaginary part."""
        lam = np.linalg.eigvals(self.laplacian).astype(np.complex128)
        scale = max(1.0, float(np.abs(lam).max(initial=0.0)))
        # Exact zeros and conjugate pairs come out with round-off; clean them so that
        # "is this eigenvalue complex" has a stable answer.
        lam.real[np.abs(lam.real) < 1e-12 * scale] = 0.0
        lam.imag[np.abs(lam.imag) < 1e-9 * scale] = 0.0
        order = np.lexsort((lam.imag, lam.real, np.round(np.abs(lam), 12)))
        return np.asarray(lam[order], dtype=np.complex128)

    def has_spanning_tree(self) -> bool:
        """Some robot reaches every other robot along links (paper section 2.1).

        A root r must reach i following "j is used by i", i.e. edges j -> i.
        """
        n = self.n
        if n <= 1:
            return True
        out: list[list[int]] = [[] for _ in range(n)]
        for i, j in self.links:
            out[j].append(i)
        return any(len(_reachable(out, root)) == n for root in range(n))

    def is_connected(self) -> bool:
        """Weakly connected: one piece when link directions are ignored."""
        n = self.n
        if n <= 1:
            return True
        nbrs: list[list[int]] = [[] for _ in range(n)]
        for i, j in self.links:
            nbrs[i].append(j)
            nbrs[j].append(i)
        return len(_reachable(nbrs, 0)) == n

    def delay_classes(self, scale: float = 1.0) -> list[DelayClass]:
        """Group links by delay (times ``scale``), smallest delay first."""
        classes: list[DelayClass] = []
        values = sorted({float(self.delays[i, j]) for i, j in self.links})
        merged: list[float] = []
        for v in values:
            if not merged or v - merged[-1] > DELAY_CLASS_RESOLUTION:
                merged.append(v)
        for v in merged:
            mask = (self.adjacency > 0) & (np.abs(self.delays - v) <= DELAY_CLASS_RESOLUTION)
            a_d = np.where(mask, self.adjacency, 0.0)
            classes.append(DelayClass(delay=v * scale, adjacency=a_d, laplacian=laplacian_of(a_d)))
        return classes

    def with_delays(self, delays: FloatArray | float) -> Topology:
        return Topology.from_matrices(self.adjacency, delays, self.ids)


def laplacian_of(adjacency: FloatArray) -> FloatArray:
    a = np.asarray(adjacency, dtype=float)
    return np.asarray(np.diag(a.sum(axis=1)) - a, dtype=float)


def _reachable(nbrs: list[list[int]], start: int) -> set[int]:
    seen = {start}
    queue = deque([start])
    while queue:
        k = queue.popleft()
        for m in nbrs[k]:
            if m not in seen:
                seen.add(m)
                queue.append(m)
    return seen
