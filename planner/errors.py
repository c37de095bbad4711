"""Errors a planner raises when the request itself is at fault (the server answers 422 naming the field)."""

from __future__ import annotations


class PlanRequestError(ValueError):
    """The request cannot be planned for as written; ``field`` names the request field at fault."""

    field: str | None = None

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        if field is not None:
            self.field = field
