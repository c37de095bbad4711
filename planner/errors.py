"""Errors a planner raises when the request itself is at fault (the server answers 422 naming the field)."""

from __future__ import annotations


class PlanRequestError(ValueError):
    """The request cannot be planned for as written; ``field`` names the request field at fault, ``code`` is the
    error code the server answers with."""

    field: str | None = None
    code: str = "invalid_request"

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        if field is not None:
            self.field = field


class PromptTooLong(PlanRequestError):
    """The request's prompt has more tokens than the planner takes; refused before any model forward runs."""

    code = "prompt_too_long"
