"""The link survey: each agent's ``<prefix>/<id>/survey`` queryable, and asking for it.

The paper's section 5 has an operator log into each robot, ping the robots it
listens to, and add the robot's processing time. Here every agent does that on
request, over the fleet's own Zenoh links, and reports raw timestamps so that the
asker (``fleet ping``, :mod:`fleet.ops.ping_report`) decides how to read them::

    request  {"samples": n, "warmup_s": s, "size": bytes, "rate_hz": pings/s per link}
    reply    {"id": "r2", "t_ns": .., "rate_hz": control rate,
              "processing_ms": {"p50", "p99", "max", "n"},    # the agent's step time
              "links": {"r1": {"times": [[t1, t2, t3, t4], ...], "lost": k,
                               "age_ms": .., "age_max_ms": ..,
                               "summary": {"rtt_ms": {min, median, p99, max},
                                           "one_way_stats_ms": .., "offset_ms": .., ...}}}}

``summary`` is :func:`fleet.net.link_delays.link_report` of the link in ``half_rtt`` mode
(the 4-timestamp method), for clients other than ``fleet ping``, which recomputes it
from ``times`` in the mode it was asked for.

Robot i surveys its *in*-neighbours j (the robots whose States it uses): i asks, j
answers, so the reply travels j -> i, the direction of the link's data. t1 and t4
are on i's clock, t2 and t3 on j's.

The survey is paced (``rate_hz`` pings per second per link, at most
:data:`MAX_RATE_HZ`, links in parallel) so that it cannot flood the fleet's links or
the agents' CPUs while they drive; one survey runs at a time per agent (a second
request meanwhile gets an error reply saying so).

Threads: the queryable callback only decodes the request and hands it to a worker
thread, which pings, replies and finalises the query (Zenoh lets a query be answered
from any thread; dropping it ends the asker's get).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import random
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Annotated, Any

import msgpack
import zenoh
from pydantic import BaseModel, ConfigDict, Field, Strict, ValidationError

from fleet.errors import FleetError
from fleet.net.bus import Bus, PingTimes
from fleet.net.link_delays import LinkSamples, link_report
from fleet.net.messages import MAX_MESSAGE_BYTES, survey_key

__all__ = [
    "FLEET_PINGS_PER_S",
    "MAX_RATE_HZ",
    "MAX_SIZE",
    "SurveyAnswer",
    "SurveyError",
    "SurveyRequest",
    "SurveyResponder",
    "decode_answer",
    "paced_rate",
    "request_surveys",
]

log = logging.getLogger(__name__)

MAX_RATE_HZ = 200.0
"""Pings per second per link at most: a survey must not disturb a driving fleet."""
FLEET_PINGS_PER_S = 200.0
"""The default pacing keeps the whole fleet's survey under this many pings a second (see
:func:`paced_rate`): on a 16-robot ring at 25 pings/s per link the survey tripled the
loops' jitter on a 2-core machine."""
MAX_SIZE = MAX_MESSAGE_BYTES - 64
"""Largest ping payload (``--size``): a ping must stay under the wire's size limit."""
MAX_SAMPLES = 1000
PING_TIMEOUT_S = 3.0
"""A ping not answered within this is lost (pings are pipelined, so a long timeout costs
nothing but the survey's end on a link that lost some)."""
MIN_GAP = 0.8  # of a period: the shortest gap between two pings of one link
_PING_OVERHEAD = 12  # msgpack bytes of {"t1_ns": int, "pad": b""} around the padding


def paced_rate(per_link_hz: float, links: int) -> float:
    """The pings per second per link for a survey of ``links`` links: ``per_link_hz``, but
    no more than :data:`FLEET_PINGS_PER_S` for the fleet in all."""
    return min(per_link_hz, FLEET_PINGS_PER_S / max(1, links))


class SurveyError(FleetError):
    """A survey that could not be asked for or answered."""


class SurveyRequest(BaseModel):
    """What ``fleet ping`` asks of each agent (validated on both sides)."""

    model_config = ConfigDict(extra="ignore", frozen=True)
    samples: Annotated[int, Strict(), Field(ge=1, le=MAX_SAMPLES)] = 20
    warmup_s: Annotated[float, Field(ge=0.0, le=10.0)] = 0.2
    size: Annotated[int, Strict(), Field(ge=0, le=MAX_SIZE)] = 0
    rate_hz: Annotated[float, Field(gt=0.0, le=MAX_RATE_HZ)] = 25.0

    def encode(self) -> bytes:
        packed: bytes = msgpack.packb(self.model_dump())
        return packed

    def duration_s(self) -> float:
        """How long the pinging takes at least (warm-up, then the paced samples)."""
        return self.warmup_s + self.samples / self.rate_hz

    def pad(self) -> bytes:
        return b"\0" * max(0, self.size - _PING_OVERHEAD)


@dataclass(frozen=True)
class SurveyAnswer:
    """One agent's survey reply."""

    robot: str
    rate_hz: float
    processing_ms: Mapping[str, float | None]
    links: Mapping[str, LinkSamples]


# -- the agent's side ---------------------------------------------------------------------


ProcessingSource = Callable[[], dict[str, Any]]
AgesSource = Callable[[], dict[str, tuple[float | None, float | None]]]


class SurveyResponder:
    """Answers ``<prefix>/<id>/survey`` for the agent on ``bus``.

    ``neighbours``: the robots whose States this one uses. ``processing()`` returns
    the agent's step-time percentiles (ms: ``p50``, ``p99``, ``max``, ``n``);
    ``ages()`` each neighbour's latest ``(mean, max)`` age at use (ms), or ``None``s.
    """

    def __init__(
        self,
        bus: Bus,
        neighbours: Sequence[str],
        *,
        control_rate_hz: float,
        processing: ProcessingSource,
        ages: AgesSource,
    ) -> None:
        if bus.robot_id is None:
            raise ValueError("a survey responder needs a robot's bus")
        self.bus = bus
        self.robot_id = bus.robot_id
        self.neighbours = tuple(neighbours)
        self.control_rate_hz = control_rate_hz
        self._processing = processing
        self._ages = ages
        self._busy = threading.Lock()
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self.refused = 0  # requests answered with an error (bad, or busy)

    def start(self) -> SurveyResponder:
        self.bus.declare_queryable(survey_key(self.bus.prefix, self.robot_id), self._on_query)
        return self

    def stop(self, wait: bool = True) -> None:
        """Abandon a running survey (its asker gets no reply); ``wait``: for the worker."""
        self._stop.set()
        worker = self._worker
        if worker is not None and wait:
            worker.join(timeout=5.0)

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            payload = query.payload
            body = msgpack.unpackb(payload.to_bytes()) if payload is not None else {}
            request = SurveyRequest.model_validate(body)
        except (ValidationError, ValueError, TypeError, msgpack.UnpackException) as exc:
            self.refused += 1
            query.reply_err(f"bad survey request: {str(exc).splitlines()[0]}")
            query.drop()  # type: ignore[no-untyped-call]  # unannotated in the stub
            return
        if self._stop.is_set() or not self._busy.acquire(blocking=False):
            self.refused += 1
            query.reply_err(f"{self.robot_id}: a survey is already running; ask again later")
            query.drop()  # type: ignore[no-untyped-call]  # unannotated in the stub
            return
        # Not a ThreadRunner: a short-lived worker per request, whose errors go to the asker.
        self._worker = threading.Thread(
            target=self._run, args=(query, request), name=f"survey-{self.robot_id}", daemon=True
        )
        self._worker.start()

    def _run(self, query: zenoh.Query, request: SurveyRequest) -> None:
        try:
            links = self.measure(request)
            if self._stop.is_set():
                return
            query.reply(query.key_expr, self._encode(links))
        except Exception as exc:  # an answer is owed whatever happens; the agent goes on
            log.exception("%s: survey failed", self.robot_id)
            with contextlib.suppress(zenoh.ZError):
                query.reply_err(f"{self.robot_id}: survey failed: {exc}")
        finally:
            query.drop()  # type: ignore[no-untyped-call]  # unannotated in the stub
            self._busy.release()

    def measure(self, request: SurveyRequest) -> dict[str, tuple[list[PingTimes], int]]:
        """Ping every in-neighbour (in parallel, each paced at ``rate_hz``)."""
        if not self.neighbours:
            return {}
        with ThreadPoolExecutor(len(self.neighbours), thread_name_prefix="survey") as pool:
            futures = {j: pool.submit(self._ping_link, j, request) for j in self.neighbours}
            return {j: f.result() for j, f in futures.items()}

    def _ping_link(self, peer: str, request: SurveyRequest) -> tuple[list[PingTimes], int]:
        """Pings sent every 1/rate_hz without waiting for the replies (a link's RTT may be
        longer than the pacing), then every reply awaited."""
        pad = request.pad()
        period = 1.0 / request.rate_hz
        timeout = PING_TIMEOUT_S
        lock = threading.Lock()
        all_done = threading.Event()
        times: list[PingTimes] = []
        state = {"sent": 0, "done": 0, "measuring": False}

        def on_done(got: PingTimes | None, *, measured: bool) -> None:
            with lock:
                if measured and got is not None:
                    times.append(got)
                state["done"] += 1
                if state["measuring"] and state["done"] == state["sent"]:
                    all_done.set()

        # a random phase, so that the agents asked at the same instant do not all ping
        # (and all answer) in the same millisecond, every period
        start = time.monotonic() + random.uniform(0.0, period)
        n_warm = round(request.warmup_s * request.rate_hz)
        for k in range(n_warm + request.samples):
            if self._stop.is_set():
                break
            measured = k >= n_warm
            with lock:
                state["sent"] += 1
            self.bus.ping_start(peer, timeout, pad, functools.partial(on_done, measured=measured))
            sent = time.monotonic()
            # on the schedule, but never a burst: a send that woke late (45 ms, once in
            # CI) would otherwise be followed at once by the next, which is already due
            due = max(start + (k + 1) * period, sent + MIN_GAP * period)
            self._stop.wait(max(0.0, due - sent))
        with lock:
            state["measuring"] = True
            if state["done"] == state["sent"]:
                all_done.set()
        all_done.wait(timeout + 1.0)
        with lock:
            got = sorted(times)
        return got, request.samples - len(got)

    def _encode(self, links: dict[str, tuple[list[PingTimes], int]]) -> bytes:
        ages = self._ages()
        processing = self._processing()
        proc_ms = processing.get("p99") or 0.0
        summaries = {
            j: link_report(
                LinkSamples(j, self.robot_id, tuple(times), lost, None, None),
                "half_rtt",
                1e3 / self.control_rate_hz,
                proc_ms,
            )
            for j, (times, lost) in links.items()
            if times
        }
        body = {
            "id": self.robot_id,
            "t_ns": self.bus.clock(),
            "rate_hz": self.control_rate_hz,
            "processing_ms": processing,
            "links": {
                j: {
                    "times": [list(t) for t in times],
                    "lost": lost,
                    "age_ms": ages.get(j, (None, None))[0],
                    "age_max_ms": ages.get(j, (None, None))[1],
                    # for any Zenoh client: RTT stats, the NTP one-way delay and offset
                    "summary": summaries.get(j),
                }
                for j, (times, lost) in links.items()
            },
        }
        packed: bytes = msgpack.packb(body)
        return packed


# -- the asker's side ---------------------------------------------------------------------

_Ns = Annotated[int, Strict(), Field(ge=0)]


class _LinkWire(BaseModel):
    model_config = ConfigDict(extra="ignore")
    times: list[tuple[_Ns, _Ns, _Ns, _Ns]]
    lost: Annotated[int, Strict(), Field(ge=0)] = 0
    age_ms: float | None = None
    age_max_ms: float | None = None


class _ProcessingWire(BaseModel):
    model_config = ConfigDict(extra="ignore")
    p50: float | None = None
    p99: float | None = None
    max: float | None = None
    n: int = 0


class _AnswerWire(BaseModel):
    model_config = ConfigDict(extra="ignore")
    id: str
    rate_hz: Annotated[float, Field(gt=0.0)]
    processing_ms: _ProcessingWire
    links: dict[str, _LinkWire]


def decode_answer(data: bytes) -> SurveyAnswer:
    """Check and unpack a survey reply; a bad one raises :class:`SurveyError`."""
    try:
        m = _AnswerWire.model_validate(msgpack.unpackb(data, strict_map_key=True))
    except (ValidationError, ValueError, TypeError, msgpack.UnpackException) as exc:
        raise SurveyError(
            f"a survey reply that does not decode: {str(exc).splitlines()[0]}"
        ) from None
    links = {
        j: LinkSamples(
            j, m.id, tuple(PingTimes(*t) for t in w.times), w.lost, w.age_ms, w.age_max_ms
        )
        for j, w in m.links.items()
    }
    return SurveyAnswer(m.id, m.rate_hz, m.processing_ms.model_dump(), links)


def request_surveys(
    bus: Bus,
    robots: Sequence[str],
    request: SurveyRequest,
    timeout_s: float,
    on_answer: Callable[[str], object] | None = None,
) -> tuple[dict[str, SurveyAnswer], dict[str, str]]:
    """Ask every robot for its survey at once; wait at most ``timeout_s`` for all.

    Returns the answers and, for each robot that gave none, why (no reply within the
    timeout, an error reply, or a reply that does not decode). ``on_answer(robot)`` is
    called (on a worker thread) as each robot's answer arrives.
    """
    answers: dict[str, SurveyAnswer] = {}
    failures: dict[str, str] = {}
    payload = request.encode()

    def ask(rid: str) -> None:
        replies = bus.query(survey_key(bus.prefix, rid), payload, timeout_s)
        if not replies:
            failures[rid] = f"{rid} did not answer within {timeout_s:g} s (is its agent running?)"
            return
        _, data, err = replies[0]
        if data is None:
            failures[rid] = f"{rid} refused: {err}"
            return
        try:
            answer = decode_answer(data)
        except SurveyError as exc:
            failures[rid] = f"{rid}: {exc}"
            return
        if answer.robot != rid:
            failures[rid] = f"{rid}: the reply names robot {answer.robot!r}"
            return
        answers[rid] = answer
        if on_answer is not None:
            on_answer(rid)

    with ThreadPoolExecutor(max(1, len(robots)), thread_name_prefix="ask") as pool:
        list(pool.map(ask, robots))
    return answers, failures
