"""A fleet's own certificate authority, for Zenoh TLS with mutual authentication.

``fleet certs init --dir D`` makes the CA (:func:`init_ca`), ``fleet certs issue --dir D
--robot r1`` (or ``--operator NAME``, ``--router NAME``) one identity signed by it
(:func:`issue`)::

    D/ca.pem        the fleet CA's self-signed certificate: every Zenoh instance of the
                    fleet trusts exactly this (``root_ca_certificate``)
    D/ca.key        its private key (0600): keep it off the robots
    D/<name>.pem    an identity's certificate, CN = the robot id or operator name, which
                    is what Zenoh's access control matches (``cert_common_names``)
    D/<name>.key    its private key (0600): only that robot (or operator) holds it

Why a CA of the fleet's own, not a public one: the fleet's peers must accept exactly
the fleet's members, and with mutual TLS a certificate from any other CA, however
valid, is refused. Why ECDSA P-256: rustls (Zenoh's TLS) and every TLS stack accept
it, and keys and handshakes are small and quick on a robot's CPU.

Identity certificates carry both server and client authentication, since a Zenoh peer
both listens and connects, and subject alternative names for ``localhost``,
``127.0.0.1`` and every ``--host``: Zenoh checks the listener's name against the
endpoint it connects to (``verify_name_on_connect``), and rustls reads only the SANs,
never the CN.

For labs without PKI, :func:`make_passwords` (``fleet certs passwords``) writes the
credentials of Zenoh's user/password authentication instead.

Nothing is overwritten unless ``force``; keys are created with mode 0600 from the
start (never written first and chmod-ed after), and a replaced file is swapped in
atomically. Errors::

    FleetError
     +-- ConfigError         a bad name or host, a file that exists (pass force), no CA
     +-- CertError           a CA that cannot be read or used, a file that cannot be
                             written
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import re
import secrets
import stat
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final, Literal

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from fleet.errors import ConfigError, FleetError

__all__ = [
    "CA_CERT",
    "CA_KEY",
    "CaFiles",
    "CertError",
    "IdentityFiles",
    "Kind",
    "PasswordFiles",
    "cert_common_name",
    "check_identity",
    "identity_paths",
    "init_ca",
    "issue",
    "make_passwords",
]

CA_CERT: Final = "ca.pem"
CA_KEY: Final = "ca.key"
USERS_FILE: Final = "users.txt"
CA_NAME: Final = "omnifleet fleet CA"
DEFAULT_HOSTS: Final = ("localhost", "127.0.0.1")
CA_DAYS: Final = 3650
IDENTITY_DAYS: Final = 825  # Apple's cap on TLS server certificates; rustls sets none
_NAME_RE: Final = re.compile(r"[a-z0-9_-]{1,32}")
_DNS_RE: Final = re.compile(
    r"(?=.{1,253}$)([a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?)(\.[a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?)*",
    re.IGNORECASE,
)

Kind = Literal["robot", "operator", "router"]


def _key_usage(*, ca: bool) -> x509.KeyUsage:
    """Signatures for everyone (ECDSA handshakes); certificate and CRL signing for the CA
    alone."""
    return x509.KeyUsage(
        digital_signature=True,
        key_cert_sign=ca,
        crl_sign=ca,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        encipher_only=False,
        decipher_only=False,
    )


class CertError(FleetError):
    """A CA or certificate file that cannot be read, used or written; ``key`` names
    which file of an identity is at fault (``"ca"``, ``"cert"``, ``"key"``) when known."""

    def __init__(self, message: str, key: str = "") -> None:
        super().__init__(message)
        self.key = key


@dataclass(frozen=True, slots=True)
class CaFiles:
    """Where :func:`init_ca` put the fleet CA."""

    cert: Path
    key: Path


@dataclass(frozen=True, slots=True)
class IdentityFiles:
    """Where :func:`issue` put one identity, and what it says."""

    name: str
    kind: Kind
    cert: Path
    key: Path
    hosts: tuple[str, ...]
    not_after: datetime.datetime


def identity_paths(directory: str | os.PathLike[str], name: str) -> tuple[Path, Path]:
    """``(certificate, key)`` of identity ``name`` in ``directory``: what
    ``cert = "D/{id}.pem"`` and ``key = "D/{id}.key"`` in ``[zenoh]`` point at."""
    d = Path(directory)
    return d / f"{name}.pem", d / f"{name}.key"


def init_ca(
    directory: str | os.PathLike[str],
    *,
    force: bool = False,
    days: int = CA_DAYS,
    name: str = CA_NAME,
) -> CaFiles:
    """Create the fleet CA in ``directory`` (made if missing): a new P-256 key and a
    self-signed CA certificate valid for ``days``. Refuses to replace an existing CA
    unless ``force``, since every certificate it issued stops being trusted when the
    fleet moves to the new one."""
    d = Path(directory)
    _check_days(days)
    cert_path, key_path = d / CA_CERT, d / CA_KEY
    if not force:
        _refuse_existing([cert_path, key_path], "pass --force to replace the fleet CA (every "
                         "certificate it issued then stops being trusted)")
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name(
        [x509.NameAttribute(NameOID.COMMON_NAME, name),
         x509.NameAttribute(NameOID.ORGANIZATION_NAME, "omnifleet")]
    )
    now = _now()
    public = key.public_key()
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(public)
        .serial_number(_serial())
        .not_valid_before(now - datetime.timedelta(minutes=5))  # robots' clocks drift
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage(ca=True), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(public), critical=False)
        .sign(key, hashes.SHA256())
    )
    _make_dir(d)
    _write(key_path, _key_pem(key), private=True, force=force)
    _write(cert_path, cert.public_bytes(serialization.Encoding.PEM), private=False, force=force)
    return CaFiles(cert=cert_path, key=key_path)


def issue(
    directory: str | os.PathLike[str],
    name: str,
    *,
    kind: Kind = "robot",
    hosts: Sequence[str] = (),
    force: bool = False,
    days: int = IDENTITY_DAYS,
) -> IdentityFiles:
    """Issue identity ``name`` (a robot id, an operator's or a router's name) from the CA in
    ``directory``: a new P-256 key and a certificate with CN = ``name``, for TLS server
    and client use, with SANs for localhost, 127.0.0.1 and ``hosts`` (DNS names or IP
    addresses where this identity listens). Refuses to replace its files unless
    ``force``."""
    what = f"--{kind}"
    _check_name(name, what)
    _check_days(days)
    d = Path(directory)
    sans = _sans([*DEFAULT_HOSTS, *hosts])
    cert_path, key_path = identity_paths(d, name)
    ca_key, ca_cert = _load_ca(d)
    if not force:
        _refuse_existing([cert_path, key_path], f"pass --force to issue a new key for {name!r}")
    key = ec.generate_private_key(ec.SECP256R1())
    public = key.public_key()
    now = _now()
    not_after = min(now + datetime.timedelta(days=days), ca_cert.not_valid_after_utc)
    ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    cert = (
        x509.CertificateBuilder()
        .subject_name(
            x509.Name(
                [x509.NameAttribute(NameOID.COMMON_NAME, name),
                 x509.NameAttribute(NameOID.ORGANIZATION_NAME, "omnifleet"),
                 x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, kind)]
            )
        )
        .issuer_name(ca_cert.subject)
        .public_key(public)
        .serial_number(_serial())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_key_usage(ca=False), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                   ExtendedKeyUsageOID.CLIENT_AUTH]),
            critical=False,
        )
        .add_extension(x509.SubjectAlternativeName([s for _, s in sans]), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(public), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    _write(key_path, _key_pem(key), private=True, force=force)
    _write(cert_path, cert.public_bytes(serialization.Encoding.PEM), private=False, force=force)
    return IdentityFiles(
        name=name,
        kind=kind,
        cert=cert_path,
        key=key_path,
        hosts=tuple(h for h, _ in sans),
        not_after=not_after,
    )


def check_identity(
    ca: str | os.PathLike[str],
    cert: str | os.PathLike[str],
    key: str | os.PathLike[str],
    name: str,
) -> None:
    """Check, before Zenoh tries, that ``cert`` is ``name``'s (its CN), signed by the CA
    certificate ``ca``, valid now, and that ``key`` is its private key: each mistake
    raises :class:`CertError` (``key`` = the file at fault) with the fix, where Zenoh
    would fail the handshake with a message naming none of them, or, worse, join the
    fleet under another robot's name."""
    ca_path, cert_path, key_path = Path(ca), Path(cert), Path(key)
    ca_cert = _read_cert(ca_path, "ca")
    leaf = _read_cert(cert_path, "cert")
    issue_again = f"issue it again with fleet certs issue --dir {cert_path.parent} --force"
    cn = _common_name(leaf)
    if cn != name:
        raise CertError(f"{cert_path} is the certificate of {cn!r}, not of {name!r}; point "
                        f"cert at {name}'s own (e.g. certs/{{id}}.pem)", "cert")
    try:
        leaf.verify_directly_issued_by(ca_cert)
    except (ValueError, TypeError, InvalidSignature):
        raise CertError(f"{cert_path} was not issued by the fleet CA {ca_path}; {issue_again}",
                        "cert") from None
    now = _now()
    if not leaf.not_valid_before_utc <= now < leaf.not_valid_after_utc:
        raise CertError(f"{cert_path} is valid only from {leaf.not_valid_before_utc:%Y-%m-%d} "
                        f"to {leaf.not_valid_after_utc:%Y-%m-%d} (check the clock); "
                        f"{issue_again}", "cert")
    try:
        private = serialization.load_pem_private_key(_read(key_path, "key"), password=None)
    except (ValueError, TypeError) as exc:
        raise CertError(f"{key_path}: not an unencrypted PEM private key ({exc}); "
                        f"{issue_again}", "key") from None
    if private.public_key() != leaf.public_key():
        raise CertError(f"{key_path} is not the key of {cert_path}; restore the pair or "
                        f"{issue_again}", "key")


def cert_common_name(path: str | os.PathLike[str]) -> str:
    """The CN of the first certificate in PEM file ``path``: the name Zenoh's access
    control will know its holder by."""
    return _common_name(_read_cert(Path(path), "cert"))


def _common_name(cert: x509.Certificate) -> str:
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    value = names[0].value if names else ""
    return value if isinstance(value, str) else value.decode(errors="replace")


@dataclass(frozen=True, slots=True)
class PasswordFiles:
    """Where :func:`make_passwords` put a fleet's usrpwd credentials."""

    dictionary: Path
    passwords: dict[str, Path]


def make_passwords(
    directory: str | os.PathLike[str],
    names: Sequence[str],
    *,
    force: bool = False,
    dictionary: str = USERS_FILE,
) -> PasswordFiles:
    """Credentials for Zenoh's usrpwd authentication: a random password per identity in
    ``directory/<name>.pw`` (what ``password_file = "DIR/{id}.pw"`` reads) and the
    dictionary ``directory/users.txt`` of ``name:password`` lines that accepting
    sessions check logins against; all 0600. 128 random bits each, so that a password
    is never the weak part. Refuses to replace any of them unless ``force``."""
    if not names:
        raise ConfigError("names", "", "no identities given; list the robots (and operators)")
    for name in names:
        _check_name(name, "identity", reserved=False)
    unique = list(dict.fromkeys(names))
    d = Path(directory)
    paths = {name: d / f"{name}.pw" for name in unique}
    users = d / dictionary
    if not force:
        _refuse_existing([users, *paths.values()], "pass --force to replace every password")
    _make_dir(d)
    secret = {name: secrets.token_urlsafe(16) for name in unique}  # no ':' in base64url
    for name, path in paths.items():
        _write(path, (secret[name] + "\n").encode(), private=True, force=force)
    body = "".join(f"{name}:{secret[name]}\n" for name in unique)
    _write(users, body.encode(), private=True, force=force)
    return PasswordFiles(dictionary=users, passwords=paths)


# -- helpers -----------------------------------------------------------------------------


def _now() -> datetime.datetime:
    return datetime.datetime.now(datetime.UTC).replace(microsecond=0)


def _serial() -> int:
    # RFC 5280: positive, at most 20 octets; random so that two CAs made by mistake with
    # the same name never issue look-alike certificates
    return secrets.randbits(159) | 1


def _check_name(name: str, what: str, *, reserved: bool = True) -> None:
    if not _NAME_RE.fullmatch(name):
        raise ConfigError(
            what, "", f"{name!r} is not an identity name; use 1-32 of a-z, 0-9, '_' and '-' "
            "(a robot's id as in fleet.toml), since it becomes the certificate's CN, "
            "a file name and a Zenoh access-control subject"
        )
    if reserved and name == Path(CA_CERT).stem:
        raise ConfigError(what, "", f"{name!r} names the fleet CA's own files ({CA_CERT}, "
                          f"{CA_KEY}); choose another name")


def _check_days(days: int) -> None:
    if not 1 <= days <= 36500:
        raise ConfigError("--days", "", f"{days!r} is out of range; give 1 to 36500 days")


def _sans(hosts: Sequence[str]) -> list[tuple[str, x509.GeneralName]]:
    out: dict[str, x509.GeneralName] = {}
    for host in hosts:
        text = host.strip()
        try:
            ip = ipaddress.ip_address(text.strip("[]"))
        except ValueError:
            if not _DNS_RE.fullmatch(text):
                raise ConfigError(
                    "--host", "", f"{host!r} is neither an IP address nor a DNS name; give "
                    "the address or name other robots connect to, e.g. 192.168.1.21 or "
                    "robot1.lab"
                ) from None
            key = text.lower()
            out.setdefault(key, x509.DNSName(key))
        else:
            out.setdefault(str(ip), x509.IPAddress(ip))
    return list(out.items())


def _refuse_existing(paths: Sequence[Path], hint: str) -> None:
    for path in paths:
        if path.exists() or path.is_symlink():
            raise ConfigError(str(path), "", f"already exists; {hint}")


def _make_dir(d: Path) -> None:
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CertError(f"{d}: cannot create the directory: {exc.strerror or exc}") from None
    if not d.is_dir():
        raise CertError(f"{d}: not a directory; give --dir a directory")


def _load_ca(d: Path) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    cert_path, key_path = d / CA_CERT, d / CA_KEY
    for path in (cert_path, key_path):
        if not path.exists():
            raise ConfigError(str(path), "", f"no fleet CA here; run fleet certs init --dir {d}")
    cert = _read_cert(cert_path)
    try:
        key = serialization.load_pem_private_key(_read(key_path), password=None)
    except (ValueError, TypeError) as exc:
        raise CertError(f"{key_path}: not an unencrypted PEM private key ({exc}); "
                        "recreate the CA with fleet certs init --force") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise CertError(f"{key_path}: not an EC key as fleet certs init makes; recreate the "
                        "CA with fleet certs init --force")
    if key.public_key() != cert.public_key():
        raise CertError(f"{key_path} does not belong to {cert_path}; restore the pair or "
                        "recreate the CA with fleet certs init --force")
    try:
        constraints = cert.extensions.get_extension_for_class(x509.BasicConstraints).value
        cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier)
    except x509.ExtensionNotFound:
        constraints = None
    if constraints is None or not constraints.ca:
        raise CertError(f"{cert_path}: not a CA certificate made by fleet certs init; "
                        "recreate it with fleet certs init --force")
    if cert.not_valid_after_utc <= _now():
        raise CertError(f"{cert_path}: the fleet CA expired on "
                        f"{cert.not_valid_after_utc:%Y-%m-%d}; make a new one with "
                        "fleet certs init --force and issue every identity again")
    return key, cert


def _read(path: Path, which: str = "") -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise CertError(f"{path}: cannot read: {exc.strerror or exc}", which) from None


def _read_cert(path: Path, which: str = "") -> x509.Certificate:
    data = _read(path, which)
    try:
        return x509.load_pem_x509_certificate(data)
    except ValueError:
        raise CertError(f"{path}: not a PEM certificate; give the .pem file fleet certs "
                        "made", which) from None


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    # PKCS#8, unencrypted: what rustls reads; the file's 0600 mode is the protection
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def _write(path: Path, data: bytes, *, private: bool, force: bool) -> None:
    """Write ``data`` to ``path``, 0600 if ``private`` else 0644. Without ``force`` the
    file is created exclusively (a file that appeared meanwhile is not clobbered); with
    it, a temporary file in the same directory replaces the old one atomically, so a
    reader never sees half a key."""
    mode = 0o600 if private else 0o644
    try:
        if not force:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.chmod(path, mode)  # in case the umask took bits away from a public file
            return
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
        try:
            os.fchmod(fd, mode)
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    except FileExistsError:
        raise ConfigError(str(path), "", "already exists; pass --force to replace it") from None
    except OSError as exc:
        raise CertError(f"{path}: cannot write: {exc.strerror or exc}") from None
    if private and stat.S_IMODE(path.stat().st_mode) != 0o600:
        raise CertError(f"{path}: could not make the key private (mode 0600); check the "
                        "file system")
