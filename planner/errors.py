"""Errors a planner raises when the request itself is at fault (the server answers 422 naming the field).

The class belongs to the contract (``apivot_client.errors``), since the task language there raises it too."""

from __future__ import annotations

from apivot_client.errors import PlanRequestError

__all__ = ["PlanRequestError"]
