"""Tests of fleet.net.clock_sync: the NTP-style clock filter and the ping thread.

No Zenoh here: ``Bus.ping`` is stood in for by plain *fake pinger functions* that build the
four NTP timestamps of a simulated exchange and reduce them with the same formula as
``fleet.net.messages.ping_delay_offset_ns``.
"""

from __future__ import annotations

import random
import threading
import time

import pytest

from fleet.net.clock_sync import ClockSync, OffsetEstimate, OffsetFilter
from fleet.net.messages import PingReply, ping_delay_offset_ns

MS = 1_000_000  # ns
PEER_OFFSET_NS = 5_000_000_000  # the simulated peer's clock runs +5 s ahead of ours


def exchange(
    t1: int,
    forward_ns: int,
    backward_ns: int,
    offset_ns: int = PEER_OFFSET_NS,
    turnaround_ns: int = 50_000,
) -> tuple[float, float]:
    """One simulated ping: our t1, the peer's t2/t3 (its clock), our t4."""
    t2 = t1 + forward_ns + offset_ns
    t3 = t2 + turnaround_ns
    t4 = t1 + forward_ns + turnaround_ns + backward_ns
    return ping_delay_offset_ns(PingReply(t1, t2, t3), t4)


def test_exchange_formula_sanity() -> None:
    # forward 10 ms, backward 2 ms: delay (10+2)/2 = 6 ms, offset 5 s + (10-2)/2 ms
    delay, offset = exchange(0, 10 * MS, 2 * MS)
    assert delay == 6 * MS
    assert offset == PEER_OFFSET_NS + 4 * MS


# -- OffsetFilter -------------------------------------------------------------------------


def test_filter_empty_is_none_and_window_checked() -> None:
    assert OffsetFilter().estimate() is None
    with pytest.raises(ValueError, match="window must be >= 1"):
        OffsetFilter(0)


def test_filter_takes_offset_of_min_delay_sample() -> None:
    f = OffsetFilter(window=4)
    for delay, offset in [(9.0, 100.0), (3.0, 7.4), (5.0, -50.0), (4.0, 20.0)]:
        f.add(delay, offset)
    # min delay 3.0 -> its offset 7.4, rounded to 7 ns
    assert f.estimate() == OffsetEstimate(offset_ns=7, delay_ns=3.0, samples=4)


def test_filter_old_low_delay_sample_falls_out_of_the_window() -> None:
    f = OffsetFilter(window=3)
    f.add(1.0, 111.0)  # the best sample ever ...
    f.add(5.0, 555.0)
    f.add(4.0, 444.0)
    assert f.estimate().offset_ns == 111
    f.add(6.0, 666.0)  # ... pushed out: window is now delays 5, 4, 6 -> 4 wins
    est = f.estimate()
    assert (est.offset_ns, est.delay_ns, est.samples) == (444, 4.0, 4)
    f.add(7.0, 777.0)  # window 4, 6, 7
    assert f.estimate().offset_ns == 444
    f.add(8.0, 888.0)  # window 6, 7, 8
    assert f.estimate().offset_ns == 666


# -- ClockSync.poll_once with fake pingers -----------------------------------------------


class FakePeer:
    """A fake pinger function's state: a peer whose clock is +5 s, random delays."""

    def __init__(self, seed: int, *, symmetric: bool) -> None:
        self.rng = random.Random(seed)
        self.symmetric = symmetric
        self.now = 1_000_000_000_000
        self.sent: list[tuple[int, int, float, float]] = []  # (fwd, back, delay, offset)

    def pinger(self, peer: str, timeout_s: float) -> tuple[float, float]:
        # delays whole microseconds in [1, 20] ms: (fwd - back)/2 is a whole number of ns
        fwd = self.rng.randint(1000, 20000) * 1000
        back = fwd if self.symmetric else self.rng.randint(1000, 20000) * 1000
        self.now += 10 * MS
        got = exchange(self.now, fwd, back)
        self.sent.append((fwd, back, *got))
        return got


def test_poll_once_symmetric_delays_exact() -> None:
    fake = FakePeer(1, symmetric=True)
    cs = ClockSync(fake.pinger, ["r2"])
    for _ in range(20):
        cs.poll_once()
    # every sample is symmetric: offset exactly 5 s whichever sample the filter picks
    assert cs.offset_ns("r2") == PEER_OFFSET_NS
    est = cs.estimate("r2")
    assert est.samples == 20
    assert est.delay_ns == min(s[2] for s in fake.sent[-8:])  # default window 8
    assert cs.failures == {"r2": 0}


@pytest.mark.parametrize("seed", range(5))
def test_poll_once_random_delays_error_bounded_by_asymmetry(seed: int) -> None:
    fake = FakePeer(seed, symmetric=False)
    cs = ClockSync(fake.pinger, ["r2"])
    for _ in range(30):
        cs.poll_once()
    window = fake.sent[-8:]
    fwd, back, delay, _offset = min(window, key=lambda s: s[2])
    est = cs.estimate("r2")
    assert est.delay_ns == delay == (fwd + back) / 2
    error = est.offset_ns - PEER_OFFSET_NS
    # the chosen sample's error is exactly half its asymmetry: (fwd - back)/2
    assert error == (fwd - back) // 2
    assert abs(error) <= abs(fwd - back) / 2
    # and, both directions >= 1 ms, |fwd - back|/2 <= delay - 1 ms: within the min delay
    assert abs(error) <= delay - 1 * MS


def test_asymmetric_delays_are_the_ntp_blind_spot() -> None:
    # Inherent limitation, not a bug: a two-way exchange cannot tell a clock offset from
    # a forward/backward delay difference. Forward 10 ms, backward 2 ms -> the estimate
    # is off by (10 - 2)/2 = 4 ms exactly, however many samples.
    def asymmetric_pinger(peer: str, timeout_s: float) -> tuple[float, float]:
        return exchange(0, 10 * MS, 2 * MS)

    cs = ClockSync(asymmetric_pinger, ["r2"])
    for _ in range(10):
        cs.poll_once()
    assert cs.offset_ns("r2") - PEER_OFFSET_NS == 4 * MS
    assert cs.estimate("r2").delay_ns == 6 * MS


def test_failures_counted_and_failing_pinger_does_not_kill_poll_once() -> None:
    calls: list[str] = []

    def flaky_pinger(peer: str, timeout_s: float) -> tuple[float, float] | None:
        calls.append(peer)
        if peer == "r2":
            return None  # timed out
        if peer == "r3":
            raise RuntimeError("session closing")
        return exchange(0, 2 * MS, 2 * MS)

    cs = ClockSync(flaky_pinger, ["r2", "r3", "r4"], timeout_s=0.25)
    for _ in range(3):
        cs.poll_once()  # must not raise
    assert calls == ["r2", "r3", "r4"] * 3  # r4 still pinged after r3 raised
    assert cs.failures == {"r2": 3, "r3": 3, "r4": 0}
    assert cs.offset_ns("r2") is None and cs.offset_ns("r3") is None
    assert cs.offset_ns("r4") == PEER_OFFSET_NS
    assert cs.offset_ns("nobody") is None


def test_pinger_gets_its_timeout() -> None:
    seen: list[tuple[str, float]] = []

    def recording_pinger(peer: str, timeout_s: float) -> None:
        seen.append((peer, timeout_s))
        return None

    ClockSync(recording_pinger, ["a"], timeout_s=0.125).poll_once()
    assert seen == [("a", 0.125)]


# -- the thread(s) -------------------------------------------------------------------------
# Only public behaviour: the implementation may run one thread for all peers or one per
# peer, so the threads are found as those that start() added.


def started_threads(cs: ClockSync) -> list[threading.Thread]:
    before = set(threading.enumerate())
    cs.start()
    return [t for t in threading.enumerate() if t not in before]


@pytest.mark.timeout(10)
def test_thread_warms_up_then_stops_promptly() -> None:
    lock = threading.Lock()
    count = [0]

    def counting_pinger(peer: str, timeout_s: float) -> tuple[float, float]:
        with lock:
            count[0] += 1
        return exchange(0, 1 * MS, 1 * MS)

    # interval 5 s, warmup 4: the first 4 polls come every 0.05 s, then it waits 5 s
    cs = ClockSync(counting_pinger, ["r2"], interval_s=5.0, warmup=4, timeout_s=0.1)
    threads = started_threads(cs)
    assert threads and all(t.daemon for t in threads)
    deadline = time.monotonic() + 5.0
    while (est := cs.estimate("r2")) is None or est.samples < 4:
        assert time.monotonic() < deadline, "warm-up pings did not arrive"
        time.sleep(0.01)
    time.sleep(0.1)  # now in the 5 s wait
    t0 = time.monotonic()
    cs.stop()
    took = time.monotonic() - t0
    assert not any(t.is_alive() for t in threads)
    assert took < 1.0  # the wait is interruptible, not a 5 s sleep
    assert cs.offset_ns("r2") == PEER_OFFSET_NS
    # warm-up is 4 samples and then one per 5 s: at most 5 pings in this ~0.3 s run
    assert 4 <= count[0] <= 5
    n = count[0]
    time.sleep(0.1)
    assert count[0] == n  # no pings after stop


@pytest.mark.timeout(10)
def test_stop_while_a_ping_blocks_joins_within_timeout() -> None:
    started = threading.Event()

    def slow_pinger(peer: str, timeout_s: float) -> None:
        started.set()
        time.sleep(timeout_s)  # a ping that times out
        return None

    cs = ClockSync(slow_pinger, ["r2", "r3"], timeout_s=0.3)
    threads = started_threads(cs)
    assert started.wait(5.0)
    t0 = time.monotonic()
    cs.stop()
    # each blocked ping ends after <= 0.3 s and the loop then sees the stop flag;
    # stop() waits for that (join bound timeout_s + 1)
    assert time.monotonic() - t0 < 1.3
    assert not any(t.is_alive() for t in threads)
    assert cs.failures["r2"] >= 1  # the timed-out ping was counted


@pytest.mark.timeout(10)
def test_poll_once_after_stop_does_nothing() -> None:
    calls: list[str] = []

    def recording_pinger(peer: str, timeout_s: float) -> None:
        calls.append(peer)

    cs = ClockSync(recording_pinger, ["r2"])
    cs.stop()
    cs.poll_once()
    assert calls == []


def test_no_peers_no_thread() -> None:
    cs = ClockSync(lambda peer, timeout_s: None, [])
    assert started_threads(cs) == []
    cs.stop()  # harmless


def test_a_step_of_the_peers_clock_restarts_the_filter_at_once() -> None:
    """Noise within the samples' delay bounds is filtered; a jump beyond them is taken at
    the next sample, not after the old minimum-delay sample leaves the window."""
    f = OffsetFilter(window=8)
    f.add(1e6, 10e6)  # best sample: offset 10 ms, within 1 ms
    f.add(3e6, 12e6)  # within its 3 ms bound: noise, kept
    assert not f.steps
    est = f.estimate()
    assert est is not None and est.offset_ns == 10_000_000
    assert f.add(2e6, 5_010e6)  # +5 s: outside 1 + 2 + 2 ms
    est = f.estimate()
    assert est is not None and est.offset_ns == 5_010_000_000 and f.steps == 1
    assert f.add(1e6, 10e6)  # and back
    est = f.estimate()
    assert est is not None and est.offset_ns == 10_000_000 and f.steps == 2


def test_forget_drops_a_peers_offset_until_the_next_exchange() -> None:
    answers = iter([(1e6, 7e6), (1e6, -3_000e6)])
    sync = ClockSync(lambda peer, timeout: next(answers), ["r2"])
    sync.poll_once()
    assert sync.offset_ns("r2") == 7_000_000
    sync.forget("r2")
    assert sync.offset_ns("r2") is None
    sync.poll_once()
    assert sync.offset_ns("r2") == -3_000_000_000
    assert sync.steps("r2") == 0  # forgotten, so the new clock is not a step
