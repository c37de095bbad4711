"""Every error the server answers, as ``{"error": {"code", "message", "field"}}`` with a real status code.

Handlers here turn FastAPI's own failures (validation, unknown routes, wrong methods) into the same body, so a
client only ever parses one error shape. Nothing reaches the client as a bare 500 traceback.
"""

from __future__ import annotations

import logging
from typing import Any, Optional, Sequence

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from apivot_client.models import ErrorBody, ErrorDetail

log = logging.getLogger("apivot.server")

# Status codes the API documents, with the error codes each carries.
ERROR_CODES: dict[int, tuple[str, ...]] = {
    400: ("invalid_json", "invalid_image", "unsupported_image_format", "image_too_large", "unsupported_feature"),
    401: ("unauthorized",),
    404: ("not_found", "unknown_planner"),
    405: ("method_not_allowed",),
    408: ("header_timeout", "body_timeout"),
    413: ("body_too_large",),
    415: ("unsupported_media_type",),
    422: ("invalid_request", "unknown_field", "missing_field", "unrecognized_prompt", "prompt_too_long"),
    503: ("queue_full", "not_ready", "shutting_down"),
    504: ("deadline_exceeded",),
    500: ("internal_error",),
}

# HTTPException-compatible so that raising one while FastAPI reads the body (the body limit) is not rewrapped.
class ApiError(StarletteHTTPException):
    def __init__(
        self,
        status: int,
        code: str,
        message: str,
        field: Optional[str] = None,
        headers: Optional[dict[str, str]] = None,
    ):
        super().__init__(status_code=status, detail=message, headers=headers)
        self.code = code
        self.message = message
        self.field = field


def error_response(error: ApiError) -> JSONResponse:
    body = ErrorBody(error=ErrorDetail(code=error.code, message=error.message, field=error.field))
    return JSONResponse(body.model_dump(), status_code=error.status_code, headers=error.headers)


_STATUS_CODES = {404: "not_found", 405: "method_not_allowed", 413: "body_too_large"}


def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    if isinstance(exc, ApiError):
        return error_response(exc)
    if exc.status_code == 400:  # FastAPI: the body could not be read as JSON at all (e.g. a 5000-digit number)
        return error_response(ApiError(400, "invalid_json", "the request body is not valid JSON"))
    code = _STATUS_CODES.get(exc.status_code, "invalid_request" if exc.status_code < 500 else "internal_error")
    message = exc.detail if exc.status_code != 404 else f"no route {request.method} {request.url.path[:200]}"
    return error_response(ApiError(exc.status_code, code, str(message), headers=exc.headers))


def field_path(loc: Sequence[Any]) -> Optional[str]:
    """pydantic's error location as a dotted field path: ``("body", "objects", 0, "point")`` -> ``objects.0.point``."""
    parts = [str(p) for p in loc if p != "body"]
    return ".".join(parts) or None


def validation_error(errors: Sequence[dict]) -> ApiError:
    """One 422 naming the first offending field, with every problem listed in the message."""
    if not errors:
        return ApiError(422, "invalid_request", "the request is not valid")
    first = errors[0]
    code = {"extra_forbidden": "unknown_field", "missing": "missing_field"}.get(first["type"], "invalid_request")
    lines = []
    for err in errors[:8]:
        where = field_path(err["loc"]) or "body"
        lines.append(f"{where}: {'unknown field' if err['type'] == 'extra_forbidden' else err['msg']}")
    if len(errors) > 8:
        lines.append(f"... and {len(errors) - 8} more")
    return ApiError(422, code, "; ".join(lines), field=field_path(first["loc"]))


def _is_json(content_type: Optional[str]) -> bool:
    media = (content_type or "").split(";")[0].strip().lower()
    return media == "application/json" or (media.startswith("application/") and media.endswith("+json"))


def require_json(request: Request) -> None:
    """Dependency of the routes that take a JSON body: any other Content-Type (or none) is a 415, even when the
    bytes happen to parse as JSON (FastAPI would read them)."""
    if not _is_json(request.headers.get("content-type")):
        raise ApiError(415, "unsupported_media_type", "send the request body as JSON with Content-Type: application/json")


def _request_validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    # A body sent as anything but JSON never gets here: require_json answers it with a 415 first.
    errors = list(exc.errors())
    if errors and errors[0]["type"] == "json_invalid":
        return error_response(ApiError(400, "invalid_json", f"the request body is not valid JSON: {errors[0]['ctx']['error']}"))
    return error_response(validation_error(errors))


def _unexpected_error(request: Request, exc: Exception) -> JSONResponse:
    # A bug, never an input: log the traceback here, answer with the contract's shape.
    log.exception("unhandled error on %s %s", request.method, request.url.path)
    return error_response(ApiError(500, "internal_error", f"internal error ({type(exc).__name__}); see the server log"))


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(RequestValidationError, _request_validation_error)
    app.add_exception_handler(Exception, _unexpected_error)


# Any route may answer these: a bug (500, never an input), a server that is shutting down or at its connection cap.
EVERY_ROUTE = (500, 503)


def error_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses=`` entries for the given statuses and ``EVERY_ROUTE``'s, all with the error body."""
    return {
        status: {"model": ErrorBody, "description": "error codes: " + ", ".join(ERROR_CODES[status])}
        for status in sorted({*statuses, *EVERY_ROUTE})
    }
