"""The simulators: :func:`simulate_ticks`, the loop as built (the agents' ticks,
controller, limits, wheels and filter: :mod:`fleet.analysis.sim.ticks`), and
:func:`simulate`, the paper's system (14) under delay and noise.

The paper's system may import `fleet.config`, `fleet.errors` and
`fleet.analysis.stability`/`topology` only; the loop as built also the control code it
drives (`fleet.control`) and the as-built model it shares its plant with
(`fleet.analysis.loop_model`, `asbuilt`).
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
from fleet.analysis.sim.ticks import LoopSpec, RobotTiming, robot_timings, simulate_ticks

__all__ = [
    "MAX_DT",
    "LoopSpec",
    "NoiseMode",
    "NoiseSpec",
    "RobotTiming",
    "SelfDelay",
    "SimProblem",
    "SimResult",
    "noise_from_config",
    "robot_timings",
    "simulate",
    "simulate_ticks",
    "spread",
]
