"""Run a set of netem proxies and their control server as a process of its own.

The demo keeps its proxies out of its own process: rendering a live view or decoding
the fleet's traffic there would hold the GIL and add milliseconds to the delays the
proxies are meant to make exact. ``python -m sim_hw.netem_serve --spec S --ready R``
reads ``S``::

    {"seed": 0,
     "links": {"r1-r2": {"target": ["127.0.0.1", 7447],
                         "forward": {"delay_ms": 77.0}, "backward": {"delay_ms": 82.0}}}}

(``forward``/``backward`` take :class:`~sim_hw.netem.Impairment`'s fields; each
proxy listens on a free loopback port), starts every proxy and a
:class:`~sim_hw.netem_control.ControlServer`, then writes ``R`` atomically::

    {"links": {"r1-r2": "tcp/127.0.0.1:PORT"}, "netem_control": "127.0.0.1:PORT"}

which is also a control file for ``python -m sim_hw.netem_control --control-file R``.
It serves until SIGINT or SIGTERM, then stops everything (exit 0). Bad spec: exit 2
with one line on stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path

from sim_hw.netem import Impairment, Proxy
from sim_hw.netem_control import CONTROL_FILE_KEY, ControlServer, write_json_atomic

__all__ = ["load_spec", "main"]


class SpecError(ValueError):
    """The spec file is not what this module reads; the message says what to fix."""


def _impairment(where: str, fields: object) -> Impairment:
    if fields is None:
        return Impairment()
    if not isinstance(fields, Mapping):
        raise SpecError(f"{where} must be an object of Impairment fields")
    try:
        return Impairment(**fields)
    except (TypeError, ValueError) as exc:
        raise SpecError(f"{where}: {exc}") from None


def load_spec(path: str | os.PathLike[str]) -> tuple[dict[str, Proxy], int | None]:
    """The proxies (not started) that the spec at ``path`` describes, and its seed."""
    try:
        spec = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise SpecError(f"cannot read the spec {os.fspath(path)}: {exc}") from None
    if not isinstance(spec, dict) or not isinstance(spec.get("links"), dict):
        raise SpecError(f'{os.fspath(path)}: expected {{"links": {{NAME: {{...}}}}}}')
    seed = spec.get("seed")
    if seed is not None and not isinstance(seed, int):
        raise SpecError(f"{os.fspath(path)}: seed must be an integer")
    proxies: dict[str, Proxy] = {}
    for k, (name, link) in enumerate(spec["links"].items()):
        where = f"links.{name}"
        if not isinstance(link, dict):
            raise SpecError(f"{where} must be an object")
        target = link.get("target")
        if (
            not isinstance(target, list)
            or len(target) != 2
            or not isinstance(target[0], str)
            or not isinstance(target[1], int)
        ):
            raise SpecError(f'{where}.target must be ["HOST", PORT]')
        proxies[name] = Proxy(
            target[0],
            target[1],
            forward=_impairment(f"{where}.forward", link.get("forward")),
            backward=_impairment(f"{where}.backward", link.get("backward")),
            seed=None if seed is None else seed + k,
        )
    return proxies, seed


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sim_hw.netem_serve",
        description="Run the netem proxies of a spec file and their control server until "
        "SIGINT or SIGTERM (see the module doc for the file formats).",
    )
    parser.add_argument("--spec", required=True, metavar="FILE", help="the links to proxy")
    parser.add_argument(
        "--ready", required=True, metavar="FILE", help="written once every proxy listens"
    )
    args = parser.parse_args(argv)
    try:
        proxies, _seed = load_spec(args.spec)
    except SpecError as exc:
        print(f"netem_serve: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop.set())
    server: ControlServer | None = None
    try:
        for proxy in proxies.values():
            proxy.start()
        server = ControlServer(proxies).start()
        write_json_atomic(
            Path(args.ready),
            {
                "links": {name: p.endpoint for name, p in proxies.items()},
                CONTROL_FILE_KEY: f"{server.address[0]}:{server.address[1]}",
            },
        )
        while not stop.wait(1.0):
            pass
    except OSError as exc:
        print(f"netem_serve: {exc}", file=sys.stderr)
        return 1
    finally:
        if server is not None:
            server.stop()
        for proxy in proxies.values():
            proxy.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
