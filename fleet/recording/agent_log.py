"""``fleet agent --log run-r1.mcap``: every control tick's inputs and outputs, in MCAP.

The loop hands each tick's :class:`~fleet.control.control_step.TickInput` and
:class:`~fleet.control.control_step.TickOutput` to :meth:`AgentLog.write`, which only appends
them to a list (the objects are immutable); a writer thread turns them into JSON on
the ``agent/<id>/input`` and ``agent/<id>/output`` channels (:mod:`fleet.recording.mcap_layout`),
so the encoding and the chunk compression stay off the control loop's path.

The list is bounded: a tick that finds it full is dropped and counted
(:attr:`AgentLog.drops`, and the ``agent_log`` metadata at the end), since the loop must
never wait for a disk. A log with dropped ticks cannot be checked past the first gap
(``fleet replay --check`` says so).

Metadata ``agent``: the fleet.toml, the robot id and the motor board's geometry, which
is what :class:`~fleet.control.control_step.ControlCore` is built from.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any, Final

from firmware_iface.threads import ThreadRunner
from fleet import __version__
from fleet.config import FleetConfig, to_toml
from fleet.control.control_step import TickInput, TickOutput
from fleet.recording.mcap_layout import JSON, agent_topics, json_bytes
from fleet.recording.mcap_sink import FLUSH_S, McapSink, RecordError, free_split, make_parent

__all__ = ["AgentLog", "agent_metadata"]

log = logging.getLogger(__name__)

MAX_PENDING: Final = 30_000  # ticks: five minutes at 100 Hz of a stalled disk
BATCH_S: Final = 0.05


def agent_metadata(
    cfg: FleetConfig, robot_id: str, wheel_radius_m: float, base_radius_m: float
) -> dict[str, Any]:
    return {
        "config_toml": to_toml(cfg),
        "robot": robot_id,
        "wheel_radius_m": wheel_radius_m,
        "base_radius_m": base_radius_m,
        "rate_hz": cfg.fleet.rate_hz,
        "omnifleet": __version__,
    }


class AgentLog:
    """The log of robot ``robot_id`` at ``path``; :meth:`close` finishes the file.
    Raises :class:`~fleet.recording.mcap_sink.RecordError` if it cannot be created."""

    def __init__(
        self, path: str | Path, metadata: dict[str, Any], *, flush_s: float = FLUSH_S
    ) -> None:
        self.path = Path(path)
        if self.path.exists() and self.path.stat().st_size > 0:
            # a restarted agent (a supervisor, the same command line) keeps the log of
            # the run before, which may be the one that shows why it went down
            self.path = free_split(self.path)
            log.info("agent log: %s exists; logging into %s", path, self.path)
        make_parent(self.path)
        self._sink = McapSink(self.path, metadata={"agent": metadata}, flush_s=flush_s)
        robot = str(metadata["robot"])
        topic_in, topic_out = agent_topics(robot)
        self._in = self._sink.channel(topic_in, JSON, "omnifleet.TickInput")
        self._out = self._sink.channel(topic_out, JSON, "omnifleet.TickOutput")
        self.written = 0
        self.drops = 0
        self.error: RecordError | None = None
        self._lock = threading.Lock()
        self._pending: list[tuple[TickInput, TickOutput, int]] = []
        self._runner = ThreadRunner(
            f"log-{robot}", self._run, what=f"agent log writer of {robot}", logger=log
        )
        self._runner.start()  # after the assignment: the thread reads its stop event

    def write(self, inp: TickInput, out: TickOutput, log_ns: int) -> None:
        """Queue one tick (called by the loop; never blocks on the disk)."""
        with self._lock:
            if len(self._pending) >= MAX_PENDING or self.error is not None:
                self.drops += 1
                return
            self._pending.append((inp, out, log_ns))

    def close(self) -> None:
        """Write what is queued, then the summary; logs (does not raise) a write error,
        since the agent is stopping the robot when this runs; a crash of the writer is
        re-raised once the file is finished."""
        try:
            self._runner.stop(timeout=None)
        finally:
            if self.error is None:
                try:
                    self._sink.close({"agent_log": {"ticks": self.written, "drops": self.drops}})
                except RecordError as exc:
                    self.error = exc
            if self.error is not None:
                log.error("agent log: %s", self.error)

    def _run(self) -> None:
        sink = self._sink
        while True:
            stopping = self._runner.stop_event.is_set()
            with self._lock:
                batch, self._pending = self._pending, []
            try:
                for inp, out, t in batch:
                    sink.write(self._in, t, t, inp.tick, json_bytes(inp.to_json()))
                    sink.write(self._out, t, t, out.tick, json_bytes(out.to_json()))
                    self.written += 1
                sink.maybe_flush()
            except RecordError as exc:
                self.error = exc
                log.error("agent log: %s; logging stopped, the robot goes on", exc)
                return
            if stopping:
                return
            self._runner.stop_event.wait(BATCH_S)
