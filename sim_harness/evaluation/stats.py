"""The numbers a run is judged by: success with a Wilson interval, token and visual-thought means.

Everything here is a pure function of episode (or step) records, so the live summary, the final summary and the
report all compute the same figures the same way.
"""

from __future__ import annotations

import math
from collections import Counter
from statistics import fmean
from typing import Iterable, Optional, Sequence

from .records import EpisodeRecord, StepRecord

# Two-sided 95 %: the 0.975 quantile of the standard normal.
Z_95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z_95) -> Optional[tuple[float, float]]:
    """The Wilson score interval for a binomial proportion; None when there are no trials.

    Unlike the normal approximation it stays inside [0, 1] and is not degenerate at 0 or n successes, which is
    where small planner runs usually are.
    """
    if n < 0 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n, got successes={successes}, n={n}")
    if n == 0:
        return None
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # At 0 or n successes the bound is exactly 0 or 1; say so rather than leave rounding residue.
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


def sign_test_p(only_a: int, only_b: int) -> float:
    """Exact two-sided sign test over the discordant pairs of a paired comparison (1.0 when there are none).

    Two planners run on the same instances differ only where one solves an instance the other does not; under
    "neither is better" each such instance is a fair coin, so the p-value is a binomial tail at 1/2, doubled.
    """
    if only_a < 0 or only_b < 0:
        raise ValueError(f"need non-negative counts, got only_a={only_a}, only_b={only_b}")
    n = only_a + only_b
    tail = sum(math.comb(n, k) for k in range(min(only_a, only_b) + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def _mean(values: Iterable[float]) -> Optional[float]:
    values = list(values)
    return fmean(values) if values else None


def _count(values: Iterable[str]) -> dict[str, int]:
    return dict(sorted(Counter(values).items()))


def visual_thought_rate(episodes: Sequence[EpisodeRecord]) -> Optional[float]:
    """Share of reasoning-trace steps (over all planner calls) that carry a visual thought; None without traces."""
    steps = sum(e.trace_steps for e in episodes)
    return sum(e.trace_steps_with_visual_thought for e in episodes) / steps if steps else None


def place_outcomes(steps: Sequence[StepRecord]) -> list[bool]:
    """Whether each executed place action landed, in the order they ran."""
    return [bool(s.result and s.result.ok) for s in steps if s.executed_action and s.executed_action.startswith("place(")]


def success_by_goal_objects(episodes: Sequence[EpisodeRecord]) -> dict[int, tuple[int, int]]:
    """{number of goal objects: (successes, episodes)} over the episodes that record it."""
    out: dict[int, list[int]] = {}
    for e in episodes:
        if e.n_goal_objects is not None:
            cell = out.setdefault(e.n_goal_objects, [0, 0])
            cell[0] += e.success
            cell[1] += 1
    return {n: (s, t) for n, (s, t) in sorted(out.items())}


def place_landing_by_order(episodes: Sequence[EpisodeRecord]) -> list[tuple[int, int]]:
    """Entry k: (places that landed, places tried) among those an episode tried after k of its places had landed.

    A multi-object task needs one landed place per object; where this falls from k = 0 to k = 1 the planner
    places into an empty target but not beside what it already put there.
    """
    tally: list[list[int]] = []
    for e in episodes:
        landed = 0
        for ok in e.places or ():
            while len(tally) <= landed:
                tally.append([0, 0])
            tally[landed][0] += ok
            tally[landed][1] += 1
            landed += ok
    return [(ok, tried) for ok, tried in tally]


def summarize(episodes: Sequence[EpisodeRecord]) -> dict:
    """The summary.json figures of a set of finished episodes (any order; one suite or several)."""
    n = len(episodes)
    successes = sum(e.success for e in episodes)
    calls = sum(e.planner_calls for e in episodes)
    ci = wilson_interval(successes, n)
    return {
        "episodes": n,
        "successes": successes,
        "success_rate": successes / n if n else None,
        "ci95": list(ci) if ci else None,
        "mean_steps": _mean(e.steps for e in episodes),
        "mean_steps_successful": _mean(e.steps for e in episodes if e.success),
        "planner_calls": calls,
        # Token usage as in the seed (§4.1): tokens of one reasoning trace, i.e. per planner call.
        "mean_completion_tokens": sum(e.completion_tokens for e in episodes) / calls if calls else None,
        "mean_reasoning_tokens": sum(e.reasoning_tokens for e in episodes) / calls if calls else None,
        "mean_completion_tokens_per_episode": _mean(e.completion_tokens for e in episodes),
        "visual_thought_rate": visual_thought_rate(episodes),
        "mean_visual_thoughts_per_call": sum(e.visual_thoughts for e in episodes) / calls if calls else None,
        "failed_steps": sum(e.failed_steps for e in episodes),
        "invalid_responses": sum(e.invalid_responses for e in episodes),
        "server_errors": sum(e.server_errors for e in episodes),
        "failure_reasons": _count(e.failure_reason or "unknown" for e in episodes if not e.success),
        # Counted apart: goals reached that physics did not hold, and episodes cut short by a repeated request.
        "unsettled": sum(e.failure_reason == "unsettled" for e in episodes),
        "repeated_failures": sum(e.failure_reason == "repeated_failure" for e in episodes),
        "mean_planner_ms_per_call": sum(e.planner_ms for e in episodes) / calls if calls else None,
        "mean_episode_wall_s": _mean(e.wall_s for e in episodes),
        "success_by_goal_objects": {str(n): {"successes": s, "episodes": t}
                                    for n, (s, t) in success_by_goal_objects(episodes).items()},
        "place_landing_by_order": [{"landed_before": k, "landed": ok, "tried": tried}
                                   for k, (ok, tried) in enumerate(place_landing_by_order(episodes))],
    }
