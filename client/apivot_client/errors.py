"""Typed errors of the /plan contract: one class per status, each carrying the server's code, message and field."""

from __future__ import annotations

from typing import Optional


class PlanRequestError(ValueError):
    """A request that cannot be planned for as written (a planner raises it; the server answers 422 naming
    ``field``, the request field at fault, with ``code`` as the error code)."""

    field: Optional[str] = None
    code: str = "invalid_request"

    def __init__(self, message: str, field: Optional[str] = None):
        super().__init__(message)
        if field is not None:
            self.field = field


class PlannerError(Exception):
    """Anything that kept a call from returning a response."""


class PlannerConnectionError(PlannerError):
    """The server could not be reached, or did not answer within the client's timeout."""


class APIStatusError(PlannerError):
    """The server answered with an error status and the contract's error body."""

    status: int = 0

    def __init__(
        self,
        status: int,
        code: str,
        message: str,
        field: Optional[str] = None,
        *,
        request_id: Optional[str] = None,
        retry_after: Optional[float] = None,
    ):
        super().__init__(f"{status} {code}: {message}" + (f" (field: {field})" if field else ""))
        self.status = status
        self.code = code
        self.message = message
        self.field = field
        self.request_id = request_id
        self.retry_after = retry_after


class ClientError(APIStatusError):
    """4xx: the request was wrong; sending it again will not help."""


class BadRequestError(ClientError):
    """400: JSON that does not parse, or an image that is undecodable, unsupported or over the limits."""


class AuthenticationError(ClientError):
    """401: the server has an API key and the bearer token is missing or wrong."""


class NotFoundError(ClientError):
    """404: no such planner (``field == "planner"``) or route."""


class PayloadTooLargeError(ClientError):
    """413: the request body is over the server's limit."""


class UnsupportedMediaTypeError(ClientError):
    """415: the body was not sent as JSON."""


class UnprocessableRequestError(ClientError):
    """422: the request broke the schema; ``field`` names where."""


class ServerError(APIStatusError):
    """5xx: the server could not answer this time."""


class ServiceUnavailableError(ServerError):
    """503: the planner's queue is full or the planners are still loading (raised once retries are spent)."""


class GatewayTimeoutError(ServerError):
    """504: no plan within the server's request timeout."""


_BY_STATUS: dict[int, type[APIStatusError]] = {
    400: BadRequestError,
    401: AuthenticationError,
    404: NotFoundError,
    413: PayloadTooLargeError,
    415: UnsupportedMediaTypeError,
    422: UnprocessableRequestError,
    503: ServiceUnavailableError,
    504: GatewayTimeoutError,
}


def error_class(status: int) -> type[APIStatusError]:
    return _BY_STATUS.get(status, ClientError if status < 500 else ServerError)
