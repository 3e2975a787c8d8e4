"""The counters of one agent's run (:attr:`fleet.runtime.agent.Agent.stats`)."""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["AgentStats"]


@dataclass
class AgentStats:
    """Counters of one run; read from any thread (plain values, updated by the loop)."""

    loops: int = 0
    overruns: int = 0  # periods whose deadline had already passed when the step ended
    safety_stops: int = 0  # times the robot went from driving to holding
    stopped: bool = True  # the wheels are held at zero right now
    stop_reason: str = "starting"
    stop_why: str = ""  # stop_reason in words, as of the last diag (fleet.control.holds.describe)
    published: int = 0
    poses: int = 0  # of them also sent as poses (dead-reckoned, POSE_*)
    uwb_fixes: int = 0  # fixes fused into the estimator
    uwb_rejected: int = 0
    encoder_reports: int = 0
    motor_errors: int = 0  # writes that failed (board unplugged)
    reconfigures: int = 0  # the board was configured again after a reconnect
    estop_engaged: bool = False  # this agent engaged the e-stop on exit (the board confirmed)
    estop_unconfirmed: bool = False  # it sent the e-stop on exit, and no ACK came back
    reasons: dict[str, int] = field(default_factory=dict)  # holds by reason
    actions: dict[str, int] = field(default_factory=dict)  # guard actions (steps limited)
    seq_drops: dict[str, int] = field(default_factory=dict)  # old / duplicate States
    # time held by reason (the part before ":") since the loop began, the start's hold
    # included (fleet.runtime.waiting.HoldBook)
    held_s: dict[str, float] = field(default_factory=dict)
    hold_since: float = 0.0  # monotonic s: since when the present reason holds
    drove_after_s: float | None = None  # when it first drove, after the loop began
