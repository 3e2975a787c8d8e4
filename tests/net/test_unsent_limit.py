"""fleet.net.unsent_limit on real loopback sockets of this process."""

from __future__ import annotations

import socket

from fleet.net.unsent_limit import TCP_NOTSENT_LOWAT, limit_unsent, sockets_on_port


def _lowat(s: socket.socket) -> int:
    return s.getsockopt(socket.IPPROTO_TCP, TCP_NOTSENT_LOWAT)


def test_the_listener_and_its_connections_take_the_limit() -> None:
    with socket.create_server(("127.0.0.1", 0)) as listener:
        port = listener.getsockname()[1]
        with socket.create_connection(("127.0.0.1", port)) as early:
            accepted_early, _ = listener.accept()
            with accepted_early:
                # found by port: the listener and the server's end, not the client's
                states = sorted(state for _, state in sockets_on_port(port))
                assert states == ["established", "listen"]
                assert limit_unsent(port, 8192) == 2
                assert _lowat(listener) == 8192 and _lowat(accepted_early) == 8192
                assert _lowat(early) != 8192  # the client's socket is not on that port
                # a connection accepted afterwards inherits it from the listener
                with socket.create_connection(("127.0.0.1", port)):
                    later, _ = listener.accept()
                    with later:
                        assert _lowat(later) == 8192
    assert limit_unsent(port, 8192) == 0  # nothing listens there now
