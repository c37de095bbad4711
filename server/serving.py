"""How the app is put on a socket: uvicorn with the connection limits and the drain the server's settings ask for.

``python -m server`` and ``BackgroundServer`` (tests, benchmarks) both serve through ``build_server``, so they behave
alike. What comes from uvicorn's own settings: the connection cap (``limit_concurrency``: beyond it uvicorn answers
its own plain-text 503 and closes), the idle keep-alive timeout, the cut-off of tasks still running after the drain.
What uvicorn has no setting for is added here:

- a header read timeout (``HeaderTimeoutProtocol``): uvicorn's keep-alive timer covers only an idle connection
  between two requests and any byte cancels it, so a client trickling header bytes, or one that connects and sends
  nothing, held its connection for ever;
- the drain (``DrainingServer``): on SIGTERM/SIGINT (or ``should_exit``) the service refuses new calls and gives the
  admitted ones ``shutdown_grace_s`` to finish, then answers those left with a JSON 503 ``shutting_down`` itself, so
  uvicorn's cancel (a plain-text 500) never has to run.

The body read timeout is the Guard's (an ASGI concern: it answers 408 ``body_timeout`` in the contract's shape).
"""

from __future__ import annotations

import asyncio
import functools
import json
from typing import Optional

import uvicorn
from starlette.applications import Starlette
from uvicorn.protocols.http.h11_impl import H11Protocol

from apivot_client.models import ErrorBody, ErrorDetail

from .config import ServerConfig

# uvicorn cancels what is still running this long after the grace period; the service has answered them by then.
CANCEL_MARGIN_S = 5.0


def _raw_response(status: int, reason: str, code: str, message: str) -> bytes:
    """A complete HTTP/1.1 error response in the contract's shape, for the protocol layer (no request was parsed)."""
    body = json.dumps(ErrorBody(error=ErrorDetail(code=code, message=message)).model_dump()).encode()
    head = (
        f"HTTP/1.1 {status} {reason}\r\ncontent-type: application/json\r\ncontent-length: {len(body)}\r\n"
        "connection: close\r\n\r\n"
    )
    return head.encode() + body


class HeaderTimeoutProtocol(H11Protocol):
    """uvicorn's h11 protocol with a limit on the time a request's headers may take to arrive: from the connection's
    start, or from the first byte of a later request on a kept-alive connection. Past it the client gets a 408
    ``header_timeout`` and the connection is closed."""

    def __init__(self, *args, header_timeout_s: float, **kwargs):
        super().__init__(*args, **kwargs)
        self.header_timeout_s = header_timeout_s
        self._header_timer: Optional[asyncio.TimerHandle] = None

    def connection_made(self, transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_header_timer()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        if self._awaiting_headers():
            self._arm_header_timer()
        else:
            self._disarm_header_timer()

    def connection_lost(self, exc: Optional[Exception]) -> None:
        self._disarm_header_timer()
        super().connection_lost(exc)

    def _awaiting_headers(self) -> bool:
        return self.cycle is None or self.cycle.response_complete

    def _arm_header_timer(self) -> None:
        if self._header_timer is None:
            self._header_timer = self.loop.call_later(self.header_timeout_s, self._header_timeout)

    def _disarm_header_timer(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _header_timeout(self) -> None:
        self._header_timer = None
        if self.transport.is_closing() or not self._awaiting_headers():
            return
        message = f"the request headers did not arrive within {self.header_timeout_s:g} s"
        self.transport.write(_raw_response(408, "Request Timeout", "header_timeout", message))
        self.transport.close()


class DrainingServer(uvicorn.Server):
    """uvicorn's server, which tells the service to drain before it closes the listening sockets."""

    def __init__(self, config: uvicorn.Config, app: Starlette, grace_s: float):
        super().__init__(config)
        self.service = app.state.service
        self.grace_s = grace_s

    async def shutdown(self, sockets=None) -> None:
        self.service.begin_drain(self.grace_s)
        await super().shutdown(sockets)


def build_server(app: Starlette, config: ServerConfig, *, log_level: Optional[str] = None, **uvicorn_options) -> DrainingServer:
    """The uvicorn server for ``app`` with ``config``'s connection limits; ``uvicorn_options`` go to uvicorn.Config."""
    uv_config = uvicorn.Config(
        app,
        host=config.host,
        port=config.port,
        log_level=log_level or config.log_level,
        http=functools.partial(HeaderTimeoutProtocol, header_timeout_s=config.header_timeout_s),
        limit_concurrency=config.max_connections,
        timeout_keep_alive=config.keep_alive_s,
        timeout_graceful_shutdown=config.shutdown_grace_s + CANCEL_MARGIN_S,
        **uvicorn_options,
    )
    return DrainingServer(uv_config, app, config.shutdown_grace_s)
