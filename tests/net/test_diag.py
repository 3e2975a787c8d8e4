"""Tests of fleet.net.diag: the ring buffer, the percentile summary and the diag message codec."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from fleet.net.diag import RingStats, decode_diag, encode_diag, percentiles_ms


def test_ring_capacity_checked() -> None:
    with pytest.raises(ValueError, match="capacity must be >= 1"):
        RingStats(0)


def test_ring_before_full_keeps_everything() -> None:
    r = RingStats(5)
    assert len(r) == 0 and r.values().size == 0
    for x in (1.0, 2.0, 3.0):
        r.add(x)
    assert len(r) == 3
    assert sorted(r.values()) == [1.0, 2.0, 3.0]


def test_ring_keeps_only_the_last_capacity_values() -> None:
    r = RingStats(4)
    for x in range(1, 11):  # 1..10: the last four are 7, 8, 9, 10
        r.add(float(x))
    assert len(r) == 4
    assert sorted(r.values().tolist()) == [7.0, 8.0, 9.0, 10.0]
    r.add(11.0)
    assert sorted(r.values().tolist()) == [8.0, 9.0, 10.0, 11.0]


def test_ring_values_is_a_copy() -> None:
    r = RingStats(2)
    r.add(1.0)
    r.add(2.0)
    v = r.values()
    v[:] = -1.0
    assert sorted(r.values().tolist()) == [1.0, 2.0]


def test_ring_capacity_one() -> None:
    r = RingStats(1)
    r.add(3.0)
    r.add(4.0)
    assert r.values().tolist() == [4.0] and len(r) == 1


def test_percentiles_known_array() -> None:
    # 10, 20, 30, 40 ms. Linear interpolation: p50 at index 1.5 -> 25 ms; p99 at index
    # 0.99*3 = 2.97 -> 30 + 0.97*10 = 39.7 ms; max 40; mean 25.
    s = np.array([0.040, 0.010, 0.030, 0.020])
    assert percentiles_ms(s) == {"p50": 25.0, "p99": 39.7, "max": 40.0}
    assert percentiles_ms(s, mean=True) == {"mean": 25.0, "p50": 25.0, "p99": 39.7, "max": 40.0}
    assert list(percentiles_ms(s, mean=True)) == ["mean", "p50", "p99", "max"]


def test_percentiles_hundred_and_one_samples() -> None:
    # 0..100 ms: p50 = 50 ms, p99 at index 99 exactly = 99 ms, max 100, mean 50
    s = np.arange(101) / 1000.0
    assert percentiles_ms(s, mean=True) == {"mean": 50.0, "p50": 50.0, "p99": 99.0, "max": 100.0}


def test_percentiles_single_sample_and_rounding() -> None:
    # 1.23456789 ms -> rounded to 4 decimals of a millisecond
    assert percentiles_ms(np.array([0.00123456789])) == {
        "p50": 1.2346,
        "p99": 1.2346,
        "max": 1.2346,
    }


def test_percentiles_empty_is_none() -> None:
    assert percentiles_ms(np.array([])) == {"p50": None, "p99": None, "max": None}
    assert percentiles_ms(np.array([]), mean=True) == dict.fromkeys(("mean", "p50", "p99", "max"))


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # numpy's lerp of inf
def test_percentiles_non_finite_max_is_none() -> None:
    out = percentiles_ms(np.array([0.001, math.inf]))
    assert out["max"] is None


DIAG = {
    "id": "r1",
    "t_ns": 1_700_000_000_123_456_789,
    "seq": 42,
    "rate_hz": 50.0,
    "window_s": 60.0,
    "loop": {
        "loops": 3000,
        "overruns": 2,
        "period_ms": {"mean": 20.0, "p50": 20.0, "p99": 21.5, "max": 30.25},
        "jitter_ms": {"p50": 0.1, "p99": 1.5, "max": None},
    },
    "neighbours": {"r2": {"age_ms": 31.5, "latency_ms": None, "states": 10}},
    "drops": {"stale": 1},
    "safety": {"driving": True, "reason": "", "actions": {"fence": 3}},
}


def test_encode_decode_round_trip() -> None:
    payload = encode_diag(DIAG)
    assert isinstance(payload, bytes)
    assert decode_diag(payload) == DIAG


@pytest.mark.parametrize(
    "payload",
    [
        msgpack.packb([1, 2, 3]),  # not a map
        msgpack.packb("r1"),
        msgpack.packb({"t_ns": 1}),  # no id
        msgpack.packb({"id": 7}),  # id not a string
        msgpack.packb({"id": None}),
    ],
)
def test_decode_rejects_non_diag(payload: bytes) -> None:
    with pytest.raises(ValueError, match="map with a string 'id'"):
        decode_diag(payload)


@pytest.mark.parametrize(
    "payload",
    [
        b"\xc1",  # a never-used msgpack byte
        b"\x92\x01",  # truncated array
        b"\x81\xa2id\xa2r1\x00",  # extra bytes after the map
        msgpack.packb({1: "x"}),  # int keys rejected (strict_map_key)
        b"",
    ],
)
def test_decode_rejects_garbage_bytes(payload: bytes) -> None:
    with pytest.raises(ValueError, match="not msgpack"):
        decode_diag(payload)
