"""The emulated world's ground truth, sampled to a JSON-lines file.

The agents only know their estimates (UWB noise, filter lag); a demo or a test that
judges the formation wants where the robots really are. :class:`TruthLog` samples
``World.states()`` at ``rate_hz`` on a thread of its own and writes one line per
sample::

    {"t_ns": <wall clock ns>, "world_s": <world time s>,
     "robots": {"r1": [x, y, theta, vx, vy], ...}}

Lines are flushed every sample, so a reader may follow the file while it grows; a
reader must skip a last line that is not complete yet.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Self

from sim_hw.world import World

__all__ = ["TruthLog"]


class TruthLog:
    """Sample ``world`` into ``path`` until :meth:`stop`; ``ids`` name its robots in order."""

    def __init__(
        self, world: World, ids: Sequence[str], path: str | Path, rate_hz: float = 20.0
    ) -> None:
        if len(ids) != world.n_robots:
            raise ValueError(f"{len(ids)} ids for {world.n_robots} robots")
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self.world = world
        self.ids = tuple(ids)
        self.path = Path(path)
        self.period_s = 1.0 / rate_hz
        self._stop = threading.Event()
        self._file: IO[str] | None = None
        self._thread: threading.Thread | None = None
        self.lines = 0

    def start(self) -> Self:
        self._file = open(self.path, "w", encoding="utf-8")  # noqa: SIM115  # closed by stop()
        self._thread = threading.Thread(target=self._run, name="truth-log", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        if self._file is not None:
            self._file.close()
            self._file = None

    def sample(self) -> None:
        """Write one line now."""
        assert self._file is not None
        t_ns = time.time_ns()
        states = self.world.states()
        line = {
            "t_ns": t_ns,
            "world_s": round(self.world.time_s, 6),
            "robots": {
                rid: [round(s.x, 5), round(s.y, 5), round(s.theta, 5), round(s.vx, 5),
                      round(s.vy, 5)]
                for rid, s in zip(self.ids, states, strict=True)
            },
        }
        self._file.write(json.dumps(line, separators=(",", ":")) + "\n")
        self._file.flush()
        self.lines += 1

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            self.sample()
            next_t += self.period_s
            self._stop.wait(max(0.0, next_t - time.monotonic()))
