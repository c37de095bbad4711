"""Modality labels: which reasoning steps of a reference trace carry a visual thought.

Four strategies over the same annotated steps (seed §3.3 and appendix B.5):
- ``always``: every step (training stages 1 and 2);
- ``adaptive``: geometric steps whose tightness reaches a threshold; symbolic and unconstrained steps stay text (their
  text says no placement needs checking). The threshold is either given or searched so that a target share of all
  steps gets a visual thought (0.75 in the seed, also 0.5, 0.25), capped at the share of constrained steps;
- ``random``: each step independently with probability p (the seed's random baseline);
- ``text``: none, written in the text-only prompt's format.
"""

from __future__ import annotations

import math
import random
import zlib
from dataclasses import dataclass
from typing import Literal, Optional, Sequence

from .skeleton import ConstraintType

Strategy = Literal["always", "adaptive", "random", "text"]
STRATEGIES: tuple[Strategy, ...] = ("always", "adaptive", "random", "text")


@dataclass(frozen=True)
class ModalityPolicy:
    strategy: Strategy = "adaptive"
    share: float = 0.75  # adaptive: target share of all steps that get a visual thought
    threshold: Optional[float] = None  # adaptive: a fixed tightness threshold instead of searching one for `share`
    p: float = 0.75  # random: probability that a step gets a visual thought
    seed: int = 0  # random: the draws are a function of (seed, example id, step)

    def __post_init__(self) -> None:
        if self.strategy not in STRATEGIES:
            raise ValueError(f"unknown modality strategy {self.strategy!r}; known: {', '.join(STRATEGIES)}")
        if not 0.0 <= self.share <= 1.0:
            raise ValueError(f"share must be in [0, 1], got {self.share}")
        if not 0.0 <= self.p <= 1.0:
            raise ValueError(f"p must be in [0, 1], got {self.p}")
        if self.threshold is not None and not math.isfinite(self.threshold):
            raise ValueError(f"threshold must be a finite number, got {self.threshold}")


def eligible(constraint_type: ConstraintType) -> bool:
    """Under the adaptive strategy symbolic and unconstrained steps are always text; a placement whose trace names a
    geometric constraint may get a visual thought."""
    return constraint_type not in ("symbolic_precondition", "unconstrained")


def threshold_for_share(eligible_tightness: Sequence[float], n_steps: int, share: float) -> float:
    """The tightness threshold (a step gets a visual thought when its tightness >= threshold) that gives the share of
    all ``n_steps`` closest to ``share``. Only eligible steps can reach it, so a share above their fraction is capped.

    Steps of equal tightness fall on the same side, so the cut is placed between distinct values, halfway."""
    if n_steps <= 0:
        raise ValueError("cannot choose a threshold for a set without steps")
    values = sorted(eligible_tightness, reverse=True)
    want = share * n_steps
    # Candidate cuts: after the i-th largest value, for every i where the next value is strictly smaller.
    cuts = [0] + [i for i in range(1, len(values)) if values[i] < values[i - 1]] + ([len(values)] if values else [])
    best = min(cuts, key=lambda i: (abs(i - want), i))
    if best == 0:
        return math.nextafter(values[0], math.inf) if values else 1.0
    if best == len(values):
        return min(0.0, values[-1])
    return (values[best - 1] + values[best]) / 2.0


def random_draws(seed: int, example_id: str, n: int, p: float) -> list[bool]:
    """Independent Bernoulli(p) draws for the steps of one example, stable across runs and processes."""
    rng = random.Random(zlib.crc32(f"{seed}:{example_id}".encode()))
    return [rng.random() < p for _ in range(n)]


def assign(
    policy: ModalityPolicy,
    example_id: str,
    constraint_types: Sequence[ConstraintType],
    tightness: Sequence[float],
    threshold: Optional[float],
) -> list[bool]:
    """Whether each step of one example gets a visual thought. ``threshold`` is the adaptive threshold in force."""
    n = len(constraint_types)
    if policy.strategy == "always":
        return [True] * n
    if policy.strategy == "text":
        return [False] * n
    if policy.strategy == "random":
        return random_draws(policy.seed, example_id, n, policy.p)
    if threshold is None:
        raise ValueError("the adaptive strategy needs a threshold")
    return [eligible(c) and t >= threshold for c, t in zip(constraint_types, tightness)]
