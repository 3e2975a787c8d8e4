"""``fleet certs`` and ``fleet acl``: setting up a fleet's security, once per fleet, not
per run; the work is in :mod:`fleet.security.certs` (CA, certificates, passwords) and
:mod:`fleet.security.acl` (Zenoh's access control). How the pieces fit together is
``docs/security.md``.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from fleet.cli.common import EXIT_OK, add_config, load, positive

__all__ = ["add_parsers", "cmd_acl", "cmd_certs_init", "cmd_certs_issue", "cmd_certs_passwords"]

# fleet.security.certs's CA_DAYS and IDENTITY_DAYS, for the --days defaults and help
# texts: importing that module here would load cryptography on every start of `fleet`,
# --help included. tests/cli/test_startup.py checks that the two agree.
CA_DAYS = 3650
IDENTITY_DAYS = 825


def add_parsers(sub: Any) -> None:
    """Register ``certs`` (``init``, ``issue``, ``passwords``) and ``acl`` on ``sub``,
    the subparsers action of the ``fleet`` parser."""
    certs = sub.add_parser(
        "certs",
        help="a fleet CA and per-robot certificates for Zenoh TLS (or usrpwd passwords)",
        description="Make the fleet's own certificate authority and one certificate per "
        "robot, operator or router, for Zenoh TLS with mutual authentication ([zenoh] "
        "security = \"tls\"); or the passwords of Zenoh's user/password authentication "
        "(security = \"usrpwd\"). Keys and passwords are written with mode 0600 and "
        "nothing is overwritten without --force. See docs/security.md.",
    )
    actions = certs.add_subparsers(dest="certs_command", metavar="ACTION", required=True)

    init = actions.add_parser(
        "init",
        help="create the fleet CA (ca.pem, ca.key) in --dir",
        description="Create the fleet CA in DIR: a new ECDSA P-256 key (ca.key, 0600) and a "
        "self-signed CA certificate (ca.pem) that every Zenoh session of the fleet will "
        "trust, and nothing else. Keep ca.key off the robots: whoever holds it can "
        "make certificates for any robot. Exit 2 if a CA is there already (--force "
        "replaces it, and every certificate it issued stops being trusted).",
    )
    init.add_argument("--dir", "-d", required=True, metavar="DIR",
                      help="directory for the CA's files (created if missing)")
    init.add_argument("--days", type=positive(int), default=CA_DAYS, metavar="N",
                      help=f"validity in days (default {CA_DAYS})")
    init.add_argument("--force", action="store_true", help="replace an existing CA")
    init.set_defaults(func=cmd_certs_init)

    iss = actions.add_parser(
        "issue",
        help="create one identity's key and certificate, signed by the fleet CA",
        description="Create DIR/NAME.key (0600) and DIR/NAME.pem, signed by the CA in DIR: "
        "CN = the robot id (or the operator's or router's name), which is the identity "
        "Zenoh's access control matches; subject alternative names for localhost, "
        "127.0.0.1 and every --host, since a session checks the name of the one it "
        "connects to. Copy NAME.key to that robot only. Exit 2 if the files exist "
        "(--force issues a new key).",
    )
    iss.add_argument("--dir", "-d", required=True, metavar="DIR",
                     help="the directory of the fleet CA (fleet certs init)")
    who = iss.add_mutually_exclusive_group(required=True)
    who.add_argument("--robot", metavar="ID", help="a robot's id, as in fleet.toml")
    who.add_argument("--operator", metavar="NAME",
                     help="a tool's identity (fleet ping, monitor, record); list it in "
                     "[zenoh] operators")
    who.add_argument("--router", metavar="NAME",
                     help="a router's identity (fleet router); list it in [zenoh] routers")
    iss.add_argument("--host", action="append", default=[], metavar="HOST",
                     help="another DNS name or IP address this identity listens on, as "
                     "others write it in their tls/HOST:PORT endpoints (repeatable)")
    iss.add_argument("--days", type=positive(int), default=IDENTITY_DAYS, metavar="N",
                     help=f"validity in days (default {IDENTITY_DAYS}, at most the CA's)")
    iss.add_argument("--force", action="store_true", help="replace an existing key and "
                     "certificate of this identity")
    iss.set_defaults(func=cmd_certs_issue)

    pw = actions.add_parser(
        "passwords",
        help="usrpwd credentials: a password per robot and operator, and the dictionary",
        description="For security = \"usrpwd\": write a random password for every robot, "
        "operator and router of the fleet into DIR/ID.pw ([zenoh] password_file = "
        "\"DIR/{id}.pw\") and the dictionary DIR/users.txt of user:password lines that "
        "accepting sessions check logins against ([zenoh] dictionary), all 0600. Give "
        "each robot its own .pw file; only the sessions that accept connections (a "
        "router, listening peers) need users.txt. Exit 2 if any exists (--force "
        "replaces them all).",
    )
    pw.add_argument("--config", "-C", required=True, metavar="F",
                    help="fleet.toml whose robots, operators and routers get passwords")
    pw.add_argument("--dir", "-d", required=True, metavar="DIR",
                    help="directory for the files (created if missing)")
    pw.add_argument("--force", action="store_true", help="replace existing passwords")
    pw.set_defaults(func=cmd_certs_passwords)

    acl = sub.add_parser(
        "acl",
        help="print the Zenoh access control generated from fleet.toml",
        description="Print the Zenoh access_control block for the fleet: each robot may "
        "publish only under <prefix>/<id>/**, declare only its own liveliness token and "
        "ping/survey queryables, query only its in-neighbours' ping and survey, and "
        "subscribe to the fleet's states, poses, diags and liveliness; operators may "
        "survey and record; routers relay; anyone else may do nothing. Subjects are "
        "certificate common names (tls) or user names (usrpwd). The output is a Zenoh "
        "config file (JSON5; with --json plain JSON) to give a router with -c or to "
        "paste into one; [zenoh] acl = true applies the same rules in every session.",
    )
    add_config(acl)
    acl.add_argument("--security", choices=["tls", "usrpwd"],
                     help="match subjects as under this security mode (default: [zenoh] "
                     "security)")
    acl.set_defaults(func=cmd_acl)


def cmd_certs_init(args: argparse.Namespace) -> int:
    from fleet.security.certs import init_ca

    ca = init_ca(args.dir, force=args.force, days=args.days)
    print(f"fleet CA: {ca.cert} (trusted by every session: [zenoh] ca), key {ca.key} "
          "(mode 0600; keep it off the robots)")
    print(f"next: fleet certs issue --dir {args.dir} --robot ID, for every robot")
    return EXIT_OK


def cmd_certs_issue(args: argparse.Namespace) -> int:
    from fleet.security.certs import Kind, issue

    kinds: tuple[Kind, ...] = ("robot", "operator", "router")
    kind = next(k for k in kinds if getattr(args, k) is not None)  # argparse demands one
    got = issue(args.dir, getattr(args, kind), kind=kind, hosts=args.host, force=args.force,
                days=args.days)
    print(f"{got.kind} {got.name}: certificate {got.cert}, key {got.key} (mode 0600; copy "
          f"it to {got.name} only); names {', '.join(got.hosts)}; valid to "
          f"{got.not_after:%Y-%m-%d}")
    return EXIT_OK


def cmd_certs_passwords(args: argparse.Namespace) -> int:
    from fleet.security.certs import make_passwords

    cfg = load(args)
    names = [*cfg.robot_ids, *cfg.zenoh.operators, *cfg.zenoh.routers]
    got = make_passwords(args.dir, names, force=args.force)
    print(f"passwords for {', '.join(got.passwords)} in {args.dir}/<id>.pw, the dictionary "
          f"in {got.dictionary} (all mode 0600)")
    print(f'[zenoh]: security = "usrpwd", password_file = "{args.dir}/{{id}}.pw", '
          f'dictionary = "{got.dictionary}"')
    return EXIT_OK


def cmd_acl(args: argparse.Namespace) -> int:
    from fleet.security.acl import acl_document, fleet_acl

    cfg = load(args)
    source = str(args.config)
    if args.json:
        acl = fleet_acl(cfg, security=args.security, source=source)
        print(json.dumps({"access_control": acl}, indent=2))
    else:
        print(acl_document(cfg, security=args.security, source=source), end="")
    return EXIT_OK
