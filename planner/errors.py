"""Errors a planner raises when the request itself is at fault (the server answers 422 naming the field).

``PlanRequestError`` belongs to the contract (``apivot_client.errors``), since the task language there raises it
too; ``PromptTooLong`` is the runtime's own."""

from __future__ import annotations

from apivot_client.errors import PlanRequestError


class PromptTooLong(PlanRequestError):
    """The request's prompt has more tokens than the planner takes; refused before any model forward runs."""

    code = "prompt_too_long"


__all__ = ["PlanRequestError", "PromptTooLong"]
