"""A secured local run (``fleet demo --secure``): a fleet CA, certificates and the ACL made
for one run, in its directory.

:func:`secure_fleet` makes, in ``<run>/pki/`` (mode 0700)::

    ca.pem              a new fleet CA, trusted by every session of this run and by no other
    <id>.pem, <id>.key  one identity per robot, CN = its id (keys 0600)
    <op>.pem, <op>.key  the run's operator: the demo's observer, its recorder, the live
                        view, and any ``fleet monitor --config <run>/fleet.toml
                        --endpoints <run>/endpoints.json`` joining the run
    acl.json5           the access control every session holds (``fleet acl``'s text, 0600)

and returns the config with its ``[zenoh]`` section set to TLS with mutual
authentication and ``acl = true`` over those files, which :class:`~fleet.ops.launch.
LocalFleet` writes into ``<run>/fleet.toml`` for every process it starts. The work is
:mod:`fleet.security.certs` (:func:`~fleet.security.certs.init_ca`,
:func:`~fleet.security.certs.issue`) and :mod:`fleet.security.acl`, the same code as
``fleet certs`` and ``fleet acl``.

Why a CA per run, and why its key is deleted once the run's identities are issued: a
certificate of an earlier run (or of another fleet) is not trusted by this one, and
nobody, not even whoever can read the run directory later, can issue a further identity
for it. The demo's processes are all on loopback, so every identity names
``127.0.0.1`` and ``localhost``, the addresses the sessions connect to (rustls checks
them against the certificate's names); the netem proxies in between forward the TLS
bytes as they forward any others.
"""

from __future__ import annotations

import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fleet.config import FleetConfig, ZenohSection
from fleet.errors import FleetError

__all__ = ["PKI_DIR", "SecureRun", "secure_fleet"]

PKI_DIR = "pki"
ACL_FILE = "acl.json5"
OPERATOR = "ops"  # the run's operator, unless the config names its own operators


@dataclass(frozen=True, slots=True)
class SecureRun:
    """Where a secured run's files are: ``directory`` holds the CA certificate ``ca``,
    each identity's ``<name>.pem``/``<name>.key`` and the ACL document ``acl``;
    ``operator`` is the identity of the run's own tools."""

    directory: Path
    ca: Path
    acl: Path
    robots: tuple[str, ...]
    operator: str

    def cert(self, name: str) -> Path:
        """Identity ``name``'s certificate (its key is beside it, ``<name>.key``)."""
        return self.directory / f"{name}.pem"

    def key(self, name: str) -> Path:
        """Identity ``name``'s private key (0600)."""
        return self.directory / f"{name}.key"

    def report(self) -> dict[str, Any]:
        """The summary's ``security`` entry."""
        return {
            "mode": "tls",
            "acl": True,
            "ca": str(self.ca),
            "certs": str(self.directory),
            "acl_file": str(self.acl),
            "identities": [*self.robots, self.operator],
            "operator": self.operator,
        }


def secure_fleet(cfg: FleetConfig, run_dir: Path) -> tuple[FleetConfig, SecureRun]:
    """Make the run's PKI and ACL in ``run_dir/pki`` (module doc) and return ``cfg`` with
    the ``[zenoh]`` section that uses them, and where they are. Files of an earlier run
    there are replaced. Raises :class:`~fleet.errors.FleetError` (a ``ConfigError`` or
    ``CertError``) naming the file when one cannot be written."""
    # lazily: cryptography takes a while to import, and only a secured run needs it
    from fleet.security.acl import acl_document, check_acl_names
    from fleet.security.certs import CA_KEY, init_ca, issue

    check_acl_names(cfg)
    d = Path(run_dir).resolve() / PKI_DIR
    try:
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(d, 0o700)  # an existing directory too: it holds keys
        # An earlier run's identities: signed by its CA, which this run does not trust;
        # gone, so that the directory holds this run's files alone.
        for old in [*d.glob("*.pem"), *d.glob("*.key"), d / ACL_FILE]:
            old.unlink(missing_ok=True)
    except OSError as exc:
        raise FleetError(f"{d}: cannot prepare the run's certificate directory: "
                         f"{exc.strerror or exc}; check the permissions of {run_dir}") from None
    operators = cfg.zenoh.operators or (_operator_name(cfg),)
    init_ca(d)
    for rid in cfg.robot_ids:
        issue(d, rid)
    for name in operators:
        issue(d, name, kind="operator")
    (d / CA_KEY).unlink()  # no further identity can be made for this run
    pattern = str(d).replace("{", "{{").replace("}", "}}")
    section = ZenohSection(
        security="tls",
        ca=f"{pattern}/ca.pem",
        cert=f"{pattern}/{{id}}.pem",
        key=f"{pattern}/{{id}}.key",
        acl=True,
        operators=operators,
    )
    secured = cfg.model_copy(update={"zenoh": section})
    acl = d / ACL_FILE
    _write_private(acl, acl_document(secured, source=str(run_dir / "fleet.toml")))
    return secured, SecureRun(d, d / "ca.pem", acl, tuple(cfg.robot_ids), operators[0])


def _operator_name(cfg: FleetConfig) -> str:
    """:data:`OPERATOR`, or ``ops1``, ``ops2``... when a robot is called so."""
    taken = set(cfg.robot_ids)
    name, n = OPERATOR, 0
    while name in taken:
        n += 1
        name = f"{OPERATOR}{n}"
    return name


def _write_private(path: Path, text: str) -> None:
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
    except OSError as exc:
        raise FleetError(f"{path}: cannot write: {exc.strerror or exc}") from None
    if stat.S_IMODE(path.stat().st_mode) != 0o600:
        raise FleetError(f"{path}: could not make it private (mode 0600); check the file "
                         "system")
