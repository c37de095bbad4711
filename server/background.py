"""Run the real server in a background thread on a free loopback port (tests, benchmarks, the harness).

The socket is bound before uvicorn starts (port 0: the kernel picks a free one), so there is no race for the port.
"""

from __future__ import annotations

import socket
import threading
import time
from typing import Optional

from .app import create_app
from .config import ServerConfig
from .serving import DrainingServer, build_server


class BackgroundServer:
    def __init__(self, config: ServerConfig, *, start_timeout_s: float = 30.0):
        self.config = config
        self.app = create_app(config)
        self.start_timeout_s = start_timeout_s
        self._socket: Optional[socket.socket] = None
        self._server: Optional[DrainingServer] = None
        self._thread: Optional[threading.Thread] = None

    @property
    def url(self) -> str:
        assert self._socket is not None, "not started"
        host, port = self._socket.getsockname()[:2]
        return f"http://{host}:{port}"

    def start(self) -> "BackgroundServer":
        # proto=IPPROTO_TCP, as getaddrinfo gives it: asyncio sets TCP_NODELAY on accepted connections only when the
        # listening socket says TCP, and without it each response waits ~40 ms for the client's delayed ACK.
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
        self._socket.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._socket.bind((self.config.host, 0))
        self._server = build_server(self.app, self.config, log_level="warning", lifespan="on")
        self._thread = threading.Thread(
            target=self._server.run, kwargs={"sockets": [self._socket]}, name="apivot-server", daemon=True
        )
        self._thread.start()
        deadline = time.monotonic() + self.start_timeout_s
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the server did not start")
            time.sleep(0.01)
        return self

    def stop(self) -> None:
        """Shut down as SIGTERM does: drain (``shutdown_grace_s``), then stop."""
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=30 + self.config.shutdown_grace_s)
        if self._socket is not None:
            self._socket.close()

    def __enter__(self) -> "BackgroundServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
