"""An agent's diagnostics: loop timing statistics and the ``<prefix>/<id>/diag`` message.

The agent publishes one diag message a second (a msgpack map, like the State)::

    {"id": "r1", "t_ns": ..., "seq": n, "rate_hz": 50.0, "window_s": 60.0,
     "loop": {"loops", "overruns", "period_ms": {"mean", "p50", "p99", "max"},
              "jitter_ms": {"p50", "p99", "max"},
              "gc": {"count": [g0, g1, g2], "max_ms": [..], "total_ms", "frozen"}},
     "neighbours": {"r2": {"age_ms": .., "age_max_ms": .., "tau_ms": .., "latency_ms": ..,
                           "offset_ms": .., "rtt_ms": .., "states": n}},
     "processing_ms": {"p50", "p99", "max", "n"},
     "margin": {"arming", "stable", "delay_scale_margin", "reason", "verdicts", "elected",
                "computed_by", "basis", "verdict_age_s"},
     "drops": {"<reason>": n, ...},
     "safety": {"driving": bool, "reason": str, "why": str, "for_s": s, "drove": bool,
                "drove_after_s": s, "held_s": {"<reason>": s, ...}, "stops": n,
                "reasons": {...}, "actions": {"fence": n, "separation": n, ...}},
     "uwb": {"fixes", "rejected", "age_ms"}, "motor": {"reconnects", "errors", "age_ms"}}

``period_ms`` is the time between the starts of consecutive control steps; ``jitter_ms``
is ``|period - 1/rate_hz|``. Both are over the last ``window_s`` seconds of loops (a
ring buffer, so a long run stays bounded); ``gc`` the garbage collections of the process
in that window, which stop every thread of it (:mod:`fleet.runtime.gc_pauses`). ``age_ms`` is
how old neighbour j's State was when the controller used it, averaged over the last
second: the effective delay tau_ij the loop actually saw (transport + waiting for the
next step), the quantity the stability verdict is about; ``latency_ms`` is
publish-to-receipt on the receiver's clock after the clock offset is applied; ``tau_ms``
is ``age_max_ms`` plus the step time's p99, the link's effective delay (``fleet ping``'s
tau). ``margin`` is the verdict this agent goes by (:mod:`fleet.runtime.arming`: the one
the elected agent computes on every link's ``age_ms`` and sends on
``<prefix>/<id>/verdict``). ``processing_ms`` is the step time, sensing
to wheel command, over the last 10 s.

``safety``: ``reason`` is why the robot holds now (a code of :mod:`fleet.control.holds`,
``""`` while it drives) and ``why`` the same in words, with what the agent knows beside
it (which robots the fleet waits for, the tag's failed polls); ``for_s`` how long that
reason has held (null while driving); ``drove`` whether it has driven at all since its
loop began, ``drove_after_s`` when it first did; ``held_s`` the seconds held by reason
(the part before ``:``) since the loop began, the start's wait included, while
``reasons`` counts only the holds that began while it drove, and ``stops`` those holds.
Values that were never measured are ``None``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np

__all__ = ["RingStats", "decode_diag", "encode_diag", "percentiles_ms"]


class RingStats:
    """The last ``capacity`` samples of a float series, for percentiles."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self._buf = np.zeros(capacity)
        self._n = 0
        self._i = 0

    def add(self, value: float) -> None:
        self._buf[self._i] = value
        self._i = (self._i + 1) % self._buf.size
        self._n = min(self._n + 1, self._buf.size)

    def __len__(self) -> int:
        return self._n

    def clear(self) -> None:
        self._n = 0
        self._i = 0

    def values(self) -> np.ndarray:
        return self._buf[: self._n].copy() if self._n < self._buf.size else self._buf.copy()


def _ms(x: float) -> float | None:
    return None if not math.isfinite(x) else round(x * 1e3, 4)


def percentiles_ms(samples_s: np.ndarray, *, mean: bool = False) -> dict[str, float | None]:
    """p50/p99/max (and the mean) of seconds, in milliseconds; ``None`` without samples."""
    keys = ("mean", "p50", "p99", "max") if mean else ("p50", "p99", "max")
    if samples_s.size == 0:
        return dict.fromkeys(keys, None)
    p50, p99 = np.percentile(samples_s, [50, 99])
    out = {"p50": _ms(float(p50)), "p99": _ms(float(p99)), "max": _ms(float(samples_s.max()))}
    if mean:
        out = {"mean": _ms(float(samples_s.mean())), **out}
    return out


def encode_diag(diag: Mapping[str, Any]) -> bytes:
    return bytes(msgpack.packb(dict(diag), use_bin_type=True))


def decode_diag(payload: bytes) -> dict[str, Any]:
    """A diag map, or ``ValueError`` for anything that is not a map with an ``id``."""
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise ValueError(f"not msgpack: {exc}") from None
    if not isinstance(obj, dict) or not isinstance(obj.get("id"), str):
        raise ValueError("a diag message is a map with a string 'id'")
    return obj
