"""The one interface every hosted planner implements, model or not.

The server is thin over this: it validates the request, decodes the image, queues, and calls ``plan``. Everything
a planner returns is already in the contract's wire types; the server adds only the id and the queue/total times.
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Callable, Optional

from PIL import Image

from apivot_client.models import (
    Action,
    CheckpointIdentity,
    InvalidAction,
    Latent,
    PlannerInfo,
    PlanRequest,
    TraceStep,
    Usage,
)

from .errors import PlanRequestError

__all__ = ["Cancelled", "DeadlineExceeded", "Planner", "PlanRequestError", "PlanResult", "check_deadline"]


class DeadlineExceeded(Exception):
    """The request's deadline passed before the planner finished; the server answers 504."""


class Cancelled(Exception):
    """The caller gave up on the call (its client went away, the server is shutting down); nobody reads a result."""


def check_deadline(deadline: Optional[float], cancelled: Optional[threading.Event] = None) -> None:
    """Raise Cancelled once ``cancelled`` is set, DeadlineExceeded once time.monotonic() is past the deadline (None:
    no deadline). Planners call it between units of work, so a call the server abandons frees its worker there."""
    if cancelled is not None and cancelled.is_set():
        raise Cancelled()
    if deadline is not None and time.monotonic() > deadline:
        raise DeadlineExceeded()


@dataclass
class PlanResult:
    trace: str
    steps: list[TraceStep]
    actions: list[Action]
    invalid_actions: list[InvalidAction]
    finish_reason: str  # "stop" | "length"
    usage: Usage
    preprocess_ms: float = 0.0
    prefill_ms: float = 0.0
    decode_ms: float = 0.0
    seed: Optional[int] = None
    latents: Optional[list[Latent]] = None
    extra: dict = field(default_factory=dict)


class Planner(ABC):
    """A planner hosted behind POST /plan."""

    name: str
    kind: str
    # How many calls the server runs at once on this planner: 1, one at a time, unless it batches them
    # (``ModelPlanner`` with ``max_batch_size``).
    concurrency: int = 1

    @abstractmethod
    def info(self) -> PlannerInfo: ...

    def close(self) -> None:
        """Give back what the planner holds beyond its weights (threads); called once the server stops."""

    def identity(self) -> CheckpointIdentity:
        info = self.info()
        return CheckpointIdentity(name=info.checkpoint, hash=info.hash)

    def warmup(self) -> None:
        """Run once before /ready turns true (compile, allocate, touch weights)."""

    @abstractmethod
    def plan(
        self,
        request: PlanRequest,
        image: Image.Image,
        *,
        deadline: Optional[float] = None,
        cancelled: Optional[threading.Event] = None,
        oracle_images: Optional[list[Image.Image]] = None,
        on_event: Optional[Callable[[str, dict], None]] = None,
    ) -> PlanResult:
        """Plan for one observation. Must be deterministic for a given request and seed. ``deadline`` (monotonic
        seconds) and ``cancelled`` are checked with ``check_deadline`` between units of work.

        ``oracle_images``: mode ``oracle``'s decoded future images (only model planners take that mode).
        ``on_event(name, data)``: a planner that writes its trace token by token calls it, on its own thread, as the
        trace grows (``planner.decoding``: ``trace`` and ``visual_thought`` events; a streamed /plan sends them on);
        one that plans in one piece may ignore it."""
