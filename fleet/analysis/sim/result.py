"""A simulation's outputs (:class:`SimResult`), the spread of a formation and the
convergence verdict of ``fleet sim --json``."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from fleet.analysis.sim.problem import BoolArray, FloatArray, NoiseSpec, SimProblem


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
    """Outputs of :func:`~fleet.analysis.sim.simulate`, decimated to the output grid ``t``.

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
