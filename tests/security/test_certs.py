"""The fleet CA and its certificates (:mod:`fleet.security.certs`): files, modes,
names, the chain, overwriting, and the identity check.
"""

from __future__ import annotations

import datetime
import stat
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from security_fleet import Pki

from fleet.errors import ConfigError
from fleet.security.certs import CertError, check_identity, init_ca, issue


def test_certs_files_modes_names_and_chain(tmp_path: Path) -> None:
    ca = init_ca(tmp_path / "pki")
    got = issue(tmp_path / "pki", "r1", hosts=["192.168.1.21", "Robot1.Lab", "127.0.0.1"])
    assert stat.S_IMODE(ca.key.stat().st_mode) == 0o600
    assert stat.S_IMODE(got.key.stat().st_mode) == 0o600
    assert stat.S_IMODE(got.cert.stat().st_mode) == 0o644
    cert = x509.load_pem_x509_certificate(got.cert.read_bytes())
    root = x509.load_pem_x509_certificate(ca.cert.read_bytes())
    cert.verify_directly_issued_by(root)
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "r1"
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert set(sans.get_values_for_type(x509.DNSName)) == {"localhost", "robot1.lab"}
    assert {str(ip) for ip in sans.get_values_for_type(x509.IPAddress)} == {
        "127.0.0.1", "192.168.1.21"}
    eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert set(eku) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
    assert cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is False
    assert root.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is True
    assert cert.not_valid_after_utc - datetime.datetime.now(datetime.UTC) > datetime.timedelta(
        days=800)
    key = serialization.load_pem_private_key(got.key.read_bytes(), password=None)
    assert key.public_key() == cert.public_key()
    check_identity(ca.cert, got.cert, got.key, "r1")


def test_certs_refuse_to_overwrite_and_force_replaces(tmp_path: Path) -> None:
    d = tmp_path / "pki"
    init_ca(d)
    first = issue(d, "r1")
    old_key = first.key.read_bytes()
    with pytest.raises(ConfigError, match=r"r1\.pem: already exists; pass --force"):
        issue(d, "r1")
    with pytest.raises(ConfigError, match=r"ca\.pem: already exists; pass --force"):
        init_ca(d)
    assert first.key.read_bytes() == old_key
    again = issue(d, "r1", force=True)
    assert again.key.read_bytes() != old_key
    assert stat.S_IMODE(again.key.stat().st_mode) == 0o600
    assert [p.name for p in d.iterdir() if p.name.startswith(".")] == []  # no temp files
    with pytest.raises(ConfigError, match=r"--robot: 'R1' is not an identity name"):
        issue(d, "R1")
    with pytest.raises(ConfigError, match=r"--robot: 'ca' names the fleet CA"):
        issue(d, "ca")
    with pytest.raises(ConfigError, match=r"--host: 'a b' is neither"):
        issue(d, "r2", hosts=["a b"])
    with pytest.raises(ConfigError, match=r"no fleet CA here; run fleet certs init --dir"):
        issue(tmp_path / "empty", "r1")


def test_check_identity_names_the_mistake(pki: Pki) -> None:
    d, o = pki.ca, pki.other
    with pytest.raises(CertError, match=r"r2\.pem is the certificate of 'r2', not of 'r1'") as info:
        check_identity(d / "ca.pem", d / "r2.pem", d / "r2.key", "r1")
    assert info.value.key == "cert"
    with pytest.raises(CertError, match=r"was not issued by the fleet CA") as info:
        check_identity(d / "ca.pem", o / "r2.pem", o / "r2.key", "r2")
    assert info.value.key == "cert"
    with pytest.raises(CertError, match=r"r1\.key is not the key of") as info:
        check_identity(d / "ca.pem", d / "r2.pem", d / "r1.key", "r2")
    assert info.value.key == "key"
