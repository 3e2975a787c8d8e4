"""The simulator of the paper's system (14) under delay and noise: :func:`simulate`.

May import `fleet.config`, `fleet.errors` and `fleet.analysis.stability`/`topology` only.
"""

from fleet.analysis.sim.engine import simulate
from fleet.analysis.sim.problem import (
    MAX_DT,
    NoiseMode,
    NoiseSpec,
    SelfDelay,
    SimProblem,
    noise_from_config,
)
from fleet.analysis.sim.result import SimResult, spread

__all__ = [
    "MAX_DT",
    "NoiseMode",
    "NoiseSpec",
    "SelfDelay",
    "SimProblem",
    "SimResult",
    "noise_from_config",
    "simulate",
    "spread",
]
