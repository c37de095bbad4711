"""The one interface every hosted planner implements, model or not.

The server is thin over this: it validates the request, decodes the image, queues, and calls ``plan``. Everything
a planner returns is already in the contract's wire types; the server adds only the id and the queue/total times.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Optional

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

__all__ = ["DeadlineExceeded", "Planner", "PlanRequestError", "PlanResult", "check_deadline"]


class DeadlineExceeded(Exception):
    """The request's deadline passed before the planner finished; the server answers 504."""


def check_deadline(deadline: Optional[float]) -> None:
    """Raise DeadlineExceeded once time.monotonic() is past the deadline (None: no deadline)."""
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

    @abstractmethod
    def info(self) -> PlannerInfo: ...

    def identity(self) -> CheckpointIdentity:
        info = self.info()
        return CheckpointIdentity(name=info.checkpoint, hash=info.hash)

    def warmup(self) -> None:
        """Run once before /ready turns true (compile, allocate, touch weights)."""

    @abstractmethod
    def plan(self, request: PlanRequest, image: Image.Image, *, deadline: Optional[float] = None,
             oracle_images: Optional[list[Image.Image]] = None) -> PlanResult:
        """Plan for one observation. Must be deterministic for a given request and seed.

        ``oracle_images``: mode ``oracle``'s decoded future images (only model planners take that mode)."""
