"""A TCP proxy whose wire can be cut silently: bytes stop flowing both ways, no socket is closed (as when a
cable is pulled or Wi-Fi drops: neither end is told)."""

from __future__ import annotations

import contextlib
import socket
import threading
import time


class CuttableProxy:
    """Forwards 127.0.0.1:`port` to 127.0.0.1:`target_port` until cut()."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self._cut = threading.Event()
        self._sockets: list[socket.socket] = []
        threading.Thread(target=self._accept, name="proxy-accept", daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            server = socket.create_connection(("127.0.0.1", self.target_port))
            self._sockets += [client, server]
            for a, b in ((client, server), (server, client)):
                threading.Thread(target=self._pump, args=(a, b), name="proxy-pump", daemon=True).start()

    def _pump(self, source: socket.socket, sink: socket.socket) -> None:
        while not self._cut.is_set():
            try:
                data = source.recv(65536)
            except OSError:
                return
            if not data or self._cut.is_set():
                return  # cut: what arrived now is swallowed, and nothing is closed
            try:
                sink.sendall(data)
            except OSError:
                return

    def cut(self) -> float:
        """Cut the wire; returns the monotonic time of the cut."""
        self._cut.set()
        return time.monotonic()

    def close(self) -> None:
        self._cut.set()
        for sock in [self._listener, *self._sockets]:
            with contextlib.suppress(OSError):
                sock.close()
