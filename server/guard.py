"""What every HTTP request passes before it reaches a route: its id, the API key, and the body-size limit.

A pure ASGI middleware (no response buffering). The body limit checks the declared Content-Length first and then
counts the streamed body, so a chunked upload cannot slip past it. Answers are the contract's JSON errors.
"""

from __future__ import annotations

import hmac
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
        on_response: Callable[[Scope, int], None],
    ):
        self.app = app
        self.api_key = api_key
        self.max_body_bytes = max_body_bytes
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
        return ApiError(413, "body_too_large", f"request body is over the limit of {self.max_body_bytes} bytes")

    def _check_declared_length(self, headers: Headers) -> None:
        declared = headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_body_bytes:
            raise self._too_large()

    def _limited(self, receive: Receive) -> Receive:
        received = 0

        async def receive_limited() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_body_bytes:
                    raise self._too_large()
            return message

        return receive_limited
