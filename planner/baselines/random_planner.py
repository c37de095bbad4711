"""The Random planner: uniformly random well-formed actions over the request's objects — the floor of every table.

It is a real planner behind the same contract as the model: the plan is written as a text-style answer and read back
through the shared grammar, so what it returns is exactly what a model answering those lines would get. It spends no
tokens; its timing is real.

Determinism: the generator is seeded per request. A request without a seed gets one derived from its content (so
the same request always gets the same plan), and the seed used is returned in the response.
"""

from __future__ import annotations

import hashlib
import random
import threading
import time
from pathlib import Path
from typing import Callable, Optional

from PIL import Image

from apivot_client.models import PRIMITIVE_OPS, Action, PlannerInfo, PlanRequest, Usage
from planner.grammar import parse_output, render_trace
from planner.interface import Planner, PlanResult, check_deadline
from planner.manifest import Manifest, ManifestError, content_hash

DEFAULT_MAX_ACTIONS = 10
COORD_MAX = 1000


class RandomPlanner(Planner):
    kind = "random"

    def __init__(self, name: str, checkpoint_dir: Path, manifest: Manifest, *, max_actions: int = DEFAULT_MAX_ACTIONS):
        if max_actions < 1:
            raise ManifestError(f"{checkpoint_dir}: options.max_actions must be >= 1, got {max_actions}")
        self.name = name
        self.max_actions = max_actions
        self._info = PlannerInfo(
            name=name,
            kind=self.kind,
            checkpoint=manifest.name,
            hash=content_hash(checkpoint_dir),
        )

    @classmethod
    def from_checkpoint(cls, path: Path, manifest: Manifest, *, name: Optional[str] = None) -> "RandomPlanner":
        max_actions = manifest.options.get("max_actions", DEFAULT_MAX_ACTIONS)
        if not isinstance(max_actions, int) or isinstance(max_actions, bool):
            raise ManifestError(f"{path}: options.max_actions must be an integer, got {max_actions!r}")
        return cls(name or manifest.name, Path(path), manifest, max_actions=max_actions)

    def info(self) -> PlannerInfo:
        return self._info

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
        check_deadline(deadline, cancelled)
        started = time.perf_counter()
        seed = request.seed if request.seed is not None else request_seed(request)
        ops = request.actions or list(PRIMITIVE_OPS)
        names = [o.name for o in request.objects]
        plan = random_actions(random.Random(seed), ops, names, self.max_actions)
        trace = render_trace([], plan, style="text").lstrip("\n")
        parsed = parse_output(trace, names, style="text", allowed_ops=ops)
        return PlanResult(
            trace=trace,
            steps=parsed.steps,
            actions=parsed.actions,
            invalid_actions=parsed.invalid_actions,
            finish_reason="stop",
            usage=Usage(),
            decode_ms=(time.perf_counter() - started) * 1000.0,
            seed=seed,
        )


def request_seed(request: PlanRequest) -> int:
    """A seed derived from everything that describes the observation and the call, but not the caller's request id."""
    canonical = request.model_dump_json(exclude={"request_id", "seed"})
    return int.from_bytes(hashlib.sha256(canonical.encode()).digest()[:8], "big") >> 1


def random_actions(rng: random.Random, ops: list[str], names: list[str], max_actions: int) -> list[Action]:
    """Between 1 and max_actions actions, each a uniformly drawn op over uniformly drawn objects.

    place needs a target other than its object, so with a single object only open and pick are drawn; if place is
    then the only op allowed, no well-formed action exists and the plan is empty.
    """
    usable = [op for op in ops if op != "place" or len(names) >= 2]
    if not usable:
        return []
    plan = []
    for _ in range(rng.randint(1, max_actions)):
        op = rng.choice(usable)
        obj = rng.choice(names)
        if op != "place":
            plan.append(Action(op=op, object=obj))
            continue
        target = rng.choice([n for n in names if n != obj])
        point = (float(rng.randint(0, COORD_MAX)), float(rng.randint(0, COORD_MAX)))
        plan.append(Action(op="place", object=obj, target=target, point=point))
    return plan
