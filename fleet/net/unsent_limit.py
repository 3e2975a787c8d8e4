"""Keep a server's unsent bytes in its own queue, not in the kernel's send buffer.

A TCP server that writes to a client who stopped reading first fills the kernel's send
buffer, which Linux grows to megabytes on its own; only then does the server's writer
see the socket as full and use its own queue (where a live server can drop the oldest).
For a live view that is many seconds of stale data in front of the fresh. Linux's
``TCP_NOTSENT_LOWAT`` bounds the bytes a socket holds that were not yet sent: beyond it
the socket reads as not writable and the data stays with the server.

:func:`limit_unsent` sets it on the sockets of this process that have a given local TCP
port: the listening socket (a connection it accepts inherits the option) and any
connection already accepted. It finds them through ``/proc/self`` because the server
that owns them (the Foxglove SDK's, in its own runtime) gives no handle to them.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Final

__all__ = ["TCP_NOTSENT_LOWAT", "limit_unsent", "sockets_on_port"]

# from <linux/tcp.h>; Python's socket module names it only on some builds
TCP_NOTSENT_LOWAT: Final = getattr(socket, "TCP_NOTSENT_LOWAT", 25)
_TABLES: Final = (Path("/proc/self/net/tcp"), Path("/proc/self/net/tcp6"))
_LISTEN: Final = "0A"
_ESTABLISHED: Final = "01"


def _inodes_on_port(port: int) -> dict[str, str]:
    """Socket inode -> TCP state, for this network namespace's sockets bound to ``port``."""
    found: dict[str, str] = {}
    for table in _TABLES:
        try:
            lines = table.read_text().splitlines()[1:]
        except OSError:  # no IPv6, or not Linux
            continue
        for line in lines:
            fields = line.split()
            if int(fields[1].rsplit(":", 1)[1], 16) == port:
                found[fields[9]] = fields[3]
    return found


def sockets_on_port(port: int) -> list[tuple[int, str]]:
    """This process's file descriptors of TCP sockets with local ``port``, with their
    state ("listen", "established" or the kernel's hex code for another)."""
    inodes = _inodes_on_port(port)
    if not inodes:
        return []
    out: list[tuple[int, str]] = []
    names = {_LISTEN: "listen", _ESTABLISHED: "established"}
    for entry in os.scandir("/proc/self/fd"):
        try:
            target = os.readlink(entry.path)
        except OSError:  # closed since the listing
            continue
        if target.startswith("socket:[") and (state := inodes.get(target[8:-1])):
            out.append((int(entry.name), names.get(state, state)))
    return out


def limit_unsent(port: int, limit_bytes: int) -> int:
    """Set ``TCP_NOTSENT_LOWAT`` to ``limit_bytes`` on this process's listening and
    established sockets on ``port``; returns how many took it (0 where the platform has
    no such sockets or option: the caller says so)."""
    done = 0
    for fd, state in sockets_on_port(port):
        if state not in ("listen", "established"):
            continue
        try:
            # a second socket object on a duplicate of the descriptor: closing it leaves
            # the owner's socket open
            with socket.socket(fileno=os.dup(fd)) as s:
                if s.getsockopt(socket.IPPROTO_TCP, TCP_NOTSENT_LOWAT) != limit_bytes:
                    s.setsockopt(socket.IPPROTO_TCP, TCP_NOTSENT_LOWAT, limit_bytes)
                done += 1
        except OSError:  # closed meanwhile, or the option is not known here
            continue
    return done
