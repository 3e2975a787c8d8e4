"""Fixtures of the security tests: the fleet's PKI, one per test module, and the check
that no test leaves an identity behind in it.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from security_fleet import IDS, Pki

from fleet.security.certs import init_ca, issue


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    fleet_dir = tmp_path_factory.mktemp("pki")
    init_ca(fleet_dir)
    for rid in sorted(IDS):
        issue(fleet_dir, rid)
    issue(fleet_dir, "ops", kind="operator")
    issue(fleet_dir, "hub", kind="router")
    other = tmp_path_factory.mktemp("other-ca")
    init_ca(other)
    issue(other, "r2")
    return Pki(ca=fleet_dir, other=other)


@pytest.fixture(autouse=True)
def _no_stray_identity(pki: Pki) -> Iterator[None]:
    """Tests share the module's PKI: none may leave an identity behind in it."""
    before = sorted(p.name for p in pki.ca.iterdir())
    yield
    assert sorted(p.name for p in pki.ca.iterdir()) == before
