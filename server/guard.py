"""What every HTTP request passes before it reaches a route: its id, the API key, the body-size limit and the body
read timeout.

A pure ASGI middleware (no response buffering). The body limit checks the declared Content-Length first and then
counts the streamed body, so a chunked upload cannot slip past it; the whole body must arrive within
``body_timeout_s`` of the request's headers (a ``Content-Length: 1000`` followed by 10 bytes is a 408, not a
connection held open). Answers are the contract's JSON errors.
"""

from __future__ import annotations

import asyncio
import hmac
import time
import re
import uuid
from typing import Callable, Optional

from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .errors import ApiError, error_response

REQUEST_ID_HEADER = "x-request-id"
OPEN_PATHS = frozenset({"/health"})
_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")


def _unauthorized(message: str) -> ApiError:
    return ApiError(401, "unauthorized", message, headers={"WWW-Authenticate": "Bearer"})


async def disconnected(receive: Receive) -> None:
    """Return once the client has gone away. For a route that has read its body: each later receive waits for the
    disconnect (uvicorn answers ``http.disconnect`` once the connection is closed)."""
    while (await receive())["type"] != "http.disconnect":
        pass


def request_state(scope: Scope) -> dict:
    """The per-request dict Starlette exposes as ``request.state`` (routes put the planner name and id here)."""
    return scope.setdefault("state", {})


class Guard:
    def __init__(
        self,
        app: ASGIApp,
        *,
        api_key: Optional[str],
        max_body_bytes: int,
        body_timeout_s: float,
        on_response: Callable[[Scope, int], None],
    ):
        self.app = app
        self.api_key = api_key
        self.max_body_bytes = max_body_bytes
        self.body_timeout_s = body_timeout_s
        self.on_response = on_response

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        state = request_state(scope)
        given_id = headers.get(REQUEST_ID_HEADER, "")
        state["request_id"] = given_id if _REQUEST_ID.match(given_id) else uuid.uuid4().hex
        started = False

        async def send_with_id(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
                # A route may have replaced the id (the body's request_id); the header always matches the response.
                id_header = (REQUEST_ID_HEADER.encode(), state["request_id"].encode())
                message["headers"] = [*message.get("headers", []), id_header]
                self.on_response(scope, message["status"])
            await send(message)

        try:
            self._check_auth(scope, headers)
            self._check_declared_length(headers)
            await self.app(scope, self._limited(receive), send_with_id)
        except ApiError as error:
            if started:
                raise
            await error_response(error)(scope, receive, send_with_id)

    def _check_auth(self, scope: Scope, headers: Headers) -> None:
        if self.api_key is None or scope["path"] in OPEN_PATHS:
            return
        scheme, _, token = headers.get("authorization", "").partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            raise _unauthorized("missing bearer token: send 'Authorization: Bearer <key>'")
        if not hmac.compare_digest(token.strip().encode(), self.api_key.encode()):
            raise _unauthorized("wrong API key")

    def _too_large(self) -> ApiError:
        # The rest of the body is never read, so the connection cannot serve another request.
        return ApiError(413, "body_too_large", f"request body is over the limit of {self.max_body_bytes} bytes",
                        headers={"Connection": "close"})

    def _too_slow(self) -> ApiError:
        return ApiError(408, "body_timeout", f"the request body did not arrive within {self.body_timeout_s:g} s",
                        headers={"Connection": "close"})

    def _check_declared_length(self, headers: Headers) -> None:
        declared = headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_body_bytes:
            raise self._too_large()

    def _limited(self, receive: Receive) -> Receive:
        received = 0
        complete = False
        deadline = time.monotonic() + self.body_timeout_s

        async def receive_limited() -> Message:
            nonlocal received, complete
            if complete:  # after the body, a receive waits for the disconnect: no limit applies
                return await receive()
            try:
                message = await asyncio.wait_for(receive(), timeout=max(0.0, deadline - time.monotonic()))
            except asyncio.TimeoutError:
                raise self._too_slow() from None
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_body_bytes:
                    raise self._too_large()
                complete = not message.get("more_body", False)
            return message

        return receive_limited
