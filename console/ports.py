"""Local TCP ports for the console's web server in checks, benchmarks and tests."""

import socket


def free_local_port() -> int:
    """A port on 127.0.0.1 that nothing listens on right now (the OS picks it; free until someone binds it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
