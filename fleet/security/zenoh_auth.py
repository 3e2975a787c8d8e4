"""The security part of a Zenoh session's config: TLS with mutual authentication, or
usrpwd, and the access control generated from fleet.toml (``docs/security.md``).

:func:`apply_security` writes the ``[zenoh]`` section's ``security`` (and ``acl``) into a
``zenoh.Config`` whose mode and endpoints are final (:func:`fleet.net.bus.zenoh_config`
builds those); every file it needs is checked first, so that a setting that cannot work
(a missing or readable-by-others key file, a certificate of another identity or CA, an
unencrypted endpoint under TLS) raises :class:`~fleet.errors.ConfigError` naming the
``[zenoh]`` key and the fix, where Zenoh's own error at open names neither.
"""

from __future__ import annotations

import json
import os
import re
import stat
from pathlib import Path
from typing import Any

import zenoh

from fleet.config import FleetConfig, ZenohSection
from fleet.errors import ConfigError
from fleet.security.acl import fleet_acl

__all__ = ["apply_security", "session_identity"]

_IDENTITY_RE = re.compile(r"[a-z0-9_-]{1,32}")
_ENCRYPTED = ("tls", "quic")


def _mode_of(conf: zenoh.Config) -> str:
    mode = json.loads(conf.get_json("mode"))
    return mode if isinstance(mode, str) else "peer"  # null: Zenoh's default, a peer


def _endpoints_of(conf: zenoh.Config, key: str, mode: str) -> list[str]:
    """The endpoints a session of ``mode`` will use: Zenoh keeps either one list or one
    per mode (``{"router": [...], "peer": [...]}``)."""
    value = json.loads(conf.get_json(f"{key}/endpoints"))
    if isinstance(value, dict):
        value = value.get(mode) or []
    return [e for e in value if isinstance(e, str)] if isinstance(value, list) else []


def session_identity(section: ZenohSection, identity: str | None, mode: str) -> str:
    """Who a session is: ``identity`` if given, else a router's (first of ``routers``,
    router mode) or a tool's (first of ``operators``); a bad or missing name raises
    :class:`~fleet.errors.ConfigError`."""
    if identity is None:
        if mode == "router" and section.routers:
            return section.routers[0]
        if section.operators:
            return section.operators[0]
        fix = (
            "fleet certs issue --dir DIR --operator ops"
            if section.security == "tls"
            else "its password file, and a dictionary line ops:PASSWORD"
        )
        raise ConfigError(
            "zenoh.operators", "", f"a tool's session under security = {section.security!r} "
            f"needs an identity; add operators = [\"ops\"] to [zenoh] and give it {fix}"
        )
    if not _IDENTITY_RE.fullmatch(identity):
        raise ConfigError("identity", "", f"{identity!r} is not a robot id or identity name "
                          "([a-z0-9_-]{1,32}); give the robot's id from fleet.toml")
    return identity


def _path(section: ZenohSection, key: str, ident: str) -> Path:
    pattern = getattr(section, key)
    assert isinstance(pattern, str)  # the section's validator demands it for this mode
    return Path(pattern.format(id=ident))


def _require_file(key: str, path: Path, what: str, fix: str, *, private: bool) -> None:
    """A file the session needs, checked now so that the error names the ``[zenoh]`` key
    (Zenoh's own, at open, names neither). ``private`` files (keys, passwords) must not
    be readable by other users, as ssh insists for its keys."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise ConfigError(f"zenoh.{key}", "", f"{str(path)!r} ({what}) does not exist; {fix}"
                          ) from None
    except OSError as exc:
        raise ConfigError(f"zenoh.{key}", "", f"{str(path)!r} ({what}): "
                          f"{exc.strerror or exc}; check the path") from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"zenoh.{key}", "", f"{str(path)!r} ({what}) is not a file; {fix}")
    if not os.access(path, os.R_OK):
        raise ConfigError(f"zenoh.{key}", "", f"{str(path)!r} ({what}) is not readable by "
                          "this user; fix its owner or mode")
    if private and stat.S_IMODE(st.st_mode) & 0o077:
        raise ConfigError(
            f"zenoh.{key}", "", f"{str(path)!r} ({what}) can be read by other users (mode "
            f"{stat.S_IMODE(st.st_mode):04o}); run chmod 600 {path}"
        )


def apply_security(
    conf: zenoh.Config,
    section: ZenohSection,
    *,
    identity: str | None,
    fleet: FleetConfig | None = None,
    default_listen: bool = False,
) -> str:
    """Apply ``section.security`` (and ``acl``) to ``conf`` for ``identity`` (see
    :func:`session_identity`), after its mode and endpoints are final; returns the
    identity the session will hold. ``default_listen``: nobody chose the listen
    endpoints, so Zenoh's default (``tcp/[::]:0`` for a peer, ``tcp/[::]:7447`` for a
    router) becomes the same address over TLS instead of an error."""
    mode = _mode_of(conf)
    ident = session_identity(section, identity, mode)
    if section.security == "tls":
        _apply_tls(conf, section, ident, mode, default_listen)
    else:
        _apply_usrpwd(conf, section, ident)
    if section.acl:
        _apply_acl(conf, section, ident, mode, fleet)
    return ident


def _apply_tls(
    conf: zenoh.Config, section: ZenohSection, ident: str, mode: str, default_listen: bool
) -> None:
    # lazily: cryptography takes ~0.1 s to import, and only a TLS session needs it
    from fleet.security.certs import CertError, check_identity

    ca, cert, key = (_path(section, k, ident) for k in ("ca", "cert", "key"))
    d = cert.parent
    _require_file("ca", ca, "the fleet CA certificate", f"run fleet certs init --dir {d}",
                  private=False)
    issue = f"run fleet certs issue --dir {d} --robot {ident} (or --operator {ident})"
    _require_file("cert", cert, f"{ident}'s certificate", issue, private=False)
    _require_file("key", key, f"{ident}'s private key", issue, private=True)
    try:
        check_identity(ca, cert, key, ident)
    except CertError as err:
        raise ConfigError(f"zenoh.{err.key or 'cert'}", "", str(err)) from None
    if default_listen:
        conf.insert_json5("listen/endpoints", json.dumps(_over_tls(
            json.loads(conf.get_json("listen/endpoints")))))
    listen = _endpoints_of(conf, "listen", mode)
    for where, endpoints in (("connect", _endpoints_of(conf, "connect", mode)),
                             ("listen", listen)):
        for e in endpoints:
            proto, _, rest = e.partition("/")
            if proto not in _ENCRYPTED:
                raise ConfigError(
                    f"zenoh.{where}", "", f"{e!r} (from [zenoh], -e/-l or the Zenoh file) "
                    f"is not encrypted, and security = 'tls' refuses other protocols; "
                    f"write 'tls/{rest}'"
                )
    tls = {
        "root_ca_certificate": str(ca),
        "listen_certificate": str(cert),
        "listen_private_key": str(key),
        "connect_certificate": str(cert),
        "connect_private_key": str(key),
        "enable_mtls": True,  # both ends show a certificate of the fleet's CA
    }
    for name, value in tls.items():
        conf.insert_json5(f"transport/link/tls/{name}", json.dumps(value))
    # Nothing else may carry the fleet: a tcp endpoint from a Zenoh file or from
    # scouting is refused by Zenoh instead of opening an unauthenticated link.
    conf.insert_json5("transport/link/protocols", json.dumps(list(_ENCRYPTED)))


def _over_tls(value: Any) -> Any:
    """Zenoh's default listen endpoints (one list, or one per mode) with ``tcp/`` made
    ``tls/``: the same addresses, encrypted."""
    if isinstance(value, dict):
        return {mode: _over_tls(v) for mode, v in value.items()}
    if isinstance(value, list):
        return [
            "tls/" + e[len("tcp/"):] if isinstance(e, str) and e.startswith("tcp/") else e
            for e in value
        ]
    return value


def _apply_usrpwd(conf: zenoh.Config, section: ZenohSection, ident: str) -> None:
    pw_path = _path(section, "password_file", ident)
    _require_file("password_file", pw_path, f"{ident}'s password",
                  f"write {ident}'s password into it (one line, chmod 600)", private=True)
    try:
        text = pw_path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError("zenoh.password_file", "", f"{str(pw_path)!r}: cannot read it "
                          f"({exc}); write the password as one line of UTF-8") from None
    lines = text.splitlines()
    password = lines[0] if lines else ""
    if not password or any(line.strip() for line in lines[1:]):
        raise ConfigError("zenoh.password_file", "", f"{str(pw_path)!r} must hold "
                          f"{ident}'s password alone on one line; rewrite it so")
    conf.insert_json5("transport/auth/usrpwd/user", json.dumps(ident))
    conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    if section.dictionary is not None:
        dictionary = _path(section, "dictionary", ident)
        _require_file("dictionary", dictionary, "the user:password lines of the fleet",
                      "create it with one user:password line per identity", private=True)
        conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(dictionary)))


def _apply_acl(
    conf: zenoh.Config, section: ZenohSection, ident: str, mode: str, fleet: FleetConfig | None
) -> None:
    if fleet is None:
        raise ValueError("zenoh_config: [zenoh] acl = true needs fleet=<the FleetConfig>")
    fleet = fleet.model_copy(update={"zenoh": section})  # the rules of the section given
    members = {*fleet.robot_ids, *section.operators, *section.routers}
    if ident not in members:
        raise ConfigError(
            "zenoh.acl", "", f"{ident!r} is not a robot, operator or router of this fleet, "
            "so the access control would let it do nothing; give a robot's id, or add it "
            "to operators"
        )
    if section.security == "usrpwd":
        # Zenoh tells a user name only to the side that accepts a connection (measured):
        # on a session's own outgoing links no subject would match, and "deny" by default
        # would cut them. Only a router that connects nowhere sees every name.
        if mode == "client":
            return  # its only link is to the router, which holds and enforces the ACL
        if mode != "router" or _endpoints_of(conf, "connect", mode):
            raise ConfigError(
                "zenoh.acl", "", "with security = 'usrpwd' only a router that accepts every "
                "connection can apply the access control (Zenoh tells a user name to the "
                "accepting side only); run the robots as clients of a router, or use "
                "security = 'tls'"
            )
    elif mode == "client" and not section.routers:
        raise ConfigError(
            "zenoh.routers", "", "a client's only link is to its router, which the access "
            "control must know to let anything through; add routers = [\"hub\"] and issue "
            "its certificate (fleet certs issue --dir DIR --router hub)"
        )
    conf.insert_json5("access_control", json.dumps(fleet_acl(fleet)))
