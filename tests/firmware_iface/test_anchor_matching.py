"""Positions from ranges with the fleet file's anchors: matched by address or position."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_iface.multilateration import (
    ConfiguredAnchor,
    MultilaterationError,
    multilaterate_configured,
    multilaterate_report,
)
from firmware_iface.uwb_tlv import AnchorRange, LocationReport, Position
from fleet.config import parse_config, to_toml
from fleet.errors import ConfigError

SURVEYED = ((0.0, 0.0, 2.0), (4.0, 0.0, 2.4), (4.0, 5.0, 2.0), (0.0, 5.0, 2.4))
TRUE = np.array([1.3, 2.1, 0.15])


def report(stored: tuple[tuple[float, float, float], ...], addresses: list[int]) -> LocationReport:
    """Exact ranges to the surveyed anchors; the tag carries ``stored`` positions."""
    ranges = tuple(
        AnchorRange(
            address=addr,
            distance_m=float(np.linalg.norm(np.array(real) - TRUE)),
            quality=100,
            anchor=Position(*s, quality=100),
        )
        for addr, real, s in zip(addresses, SURVEYED, stored, strict=True)
    )
    return LocationReport(position=None, ranges=ranges)


def test_configured_positions_beat_the_ones_stored_in_the_anchors() -> None:
    # the anchors were installed with rough positions (0.3 m off in height, 0.2 m in x)
    rough = tuple((x + 0.2, y, 2.0) for x, y, _ in SURVEYED)
    rep = report(rough, [0xA000, 0xA001, 0xA002, 0xA003])
    configured = [ConfiguredAnchor(p) for p in SURVEYED]  # matched by reported position
    fix = multilaterate_configured(rep, configured, z=0.15)
    assert np.linalg.norm(np.array(fix.position) - TRUE) < 1e-6
    naive = multilaterate_report(rep, z=0.15)
    assert np.linalg.norm(np.array(naive.position)[:2] - TRUE[:2]) > 0.05


def test_addresses_match_even_without_reported_positions() -> None:
    addresses = [0x1C4F, 0x22A0, 0x0B01, 0x7777]
    rep = report(SURVEYED, addresses)
    bare = LocationReport(
        position=None,
        ranges=tuple(AnchorRange(r.address, r.distance_m, 100, None) for r in rep.ranges),
    )
    # configured out of order: the addresses decide, not the order
    configured = [ConfiguredAnchor(p, a) for p, a in zip(SURVEYED, addresses, strict=True)][::-1]
    fix = multilaterate_configured(bare, configured, z=0.15)
    assert np.linalg.norm(np.array(fix.position) - TRUE) < 1e-6


def test_too_few_matches_is_a_clear_error() -> None:
    far = tuple((x + 3.0, y, z) for x, y, z in SURVEYED)  # nothing within 0.5 m
    with pytest.raises(MultilaterationError, match="0 of 4 ranges match a configured anchor"):
        multilaterate_configured(report(far, [1, 2, 3, 4]), [ConfiguredAnchor(p) for p in SURVEYED])


BASE = """
[[robots]]
id = "r1"
[[robots]]
id = "r2"
[[links]]
from = "r1"
to = "r2"
[uwb]
anchors = [{id = "a1", pos = [0.0, 0.0, 2.0], address = 0x1C4F},
           {id = "a2", pos = [4.0, 0.0, 2.0]}, {id = "a3", pos = [4.0, 5.0, 2.0], EXTRA}]
"""


def test_anchor_address_in_the_fleet_file() -> None:
    cfg = parse_config(BASE.replace("EXTRA", "address = 0xA002"), "fleet.toml")
    assert [a.address for a in cfg.uwb.anchors] == [0x1C4F, None, 0xA002]
    assert parse_config(to_toml(cfg), "again.toml").uwb == cfg.uwb


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        ("address = 0x1C4F", "duplicate anchor address 0x1C4F"),
        ("address = 70000", "at most 65535"),
        ("address = -1", "at least 0"),
        ('address = "a3"', "uwb.anchors[2].address"),
    ],
)
def test_bad_anchor_address_is_one_line(extra: str, needle: str) -> None:
    with pytest.raises(ConfigError, match=r"fleet\.toml: uwb\.anchors") as err:
        parse_config(BASE.replace("EXTRA", extra), "fleet.toml")
    assert needle in str(err.value) and "\n" not in str(err.value)
