"""Loopback TCP servers for the netem tests: a thread per connection, joined on close."""

from __future__ import annotations

import contextlib
import socket
import threading
from collections.abc import Callable

LOCALHOST = "127.0.0.1"


class TcpServer:
    """A loopback TCP server running ``handler(conn)`` on a thread per connection."""

    def __init__(self, handler: Callable[[socket.socket], None]) -> None:
        self._handler = handler
        self._sock = socket.create_server((LOCALHOST, 0))
        self.port: int = self._sock.getsockname()[1]
        self._conns: list[socket.socket] = []
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()
        self._acceptor = threading.Thread(target=self._accept, name="test-server", daemon=True)
        self._acceptor.start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._sock.accept()
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            t = threading.Thread(target=self._serve, args=(conn,), daemon=True)
            with self._lock:
                self._conns.append(conn)
                self._threads.append(t)
            t.start()

    def _serve(self, conn: socket.socket) -> None:
        # The test closing the server resets connections still being served.
        with contextlib.suppress(OSError):
            self._handler(conn)

    def close(self) -> None:
        # shutdown() wakes accept()/recv() blocked on other threads; close() alone may not.
        for sock in [self._sock, *self._conns]:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
        self._acceptor.join(5)
        with self._lock:
            threads = list(self._threads)
        for t in threads:
            t.join(5)
        for sock in [self._sock, *self._conns]:
            sock.close()


def echo(conn: socket.socket) -> None:
    while data := conn.recv(65536):
        conn.sendall(data)
