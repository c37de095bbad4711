"""Reference placements with room to spare: each place point of the expert's plan moved, within a small window, to
the point with the widest margin of success.

The expert packs every region at once and pushes each object to one side (``geometry.pack``), which keeps room for
what comes later but leaves its spots at the edge of feasibility: measured on containment/id and sorting/id, moving
an expert point by 10 units (1 % of the image) in a random direction fails 21-31 % of the time, on a rim, an edge or a
neighbour. A planner that learns from these points has to reproduce them to within a few units. Here each point is
moved instead to the point of a window around it whose nearest failing point (on a grid of the window, as the
simulator judges a place there) is farthest away; the expert then plans the rest of the episode from the state that
placement leaves, so the plan stays feasible, and a candidate after which the expert finds no plan is passed over.
The result is still an expert plan that succeeds when executed; its places are only as tight as the scene demands.

Units are the contract's: image points in 0-1000.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

from apivot_client.models import Action

from sim_harness.expert import NoPlanFound


@dataclass(frozen=True)
class ClearanceSearch:
    half_width: float = 40.0  # the window: +/- this many units around the expert's point, on both axes
    step: float = 8.0  # grid spacing of the window
    enough: float = 24.0  # a margin this wide is enough: among such points the one nearest the expert's is taken
    candidates: int = 4  # best-ranked points tried in turn until the expert can still finish from one

    def offsets(self) -> list[tuple[float, float]]:
        n = int(round(self.half_width / self.step))
        return [(i * self.step, j * self.step) for i in range(-n, n + 1) for j in range(-n, n + 1)]


def _point(action: Action, offset: tuple[float, float]) -> tuple[float, float]:
    u, v = action.point  # type: ignore[misc]
    return (min(1000.0, max(0.0, round(u + offset[0]))), min(1000.0, max(0.0, round(v + offset[1]))))


def _outcome(env, action: Action) -> Optional[tuple]:
    """Where the object ends up (its container and its support) when the place succeeds; None when it fails."""
    with env.snapshot():
        if not env.step(action).ok:
            return None
        return (env.container_of(action.object), env.parent(action.object))


def margins(env, action: Action, search: ClearanceSearch) -> dict[tuple[float, float], float]:
    """For every grid point of the window where the place succeeds with the expert's outcome (the same container
    and support: a point that lands on a rim instead of inside is a failure here), the distance (units) to the
    nearest grid point where it does not, or to the window's edge, whichever is nearer."""
    wanted = _outcome(env, action)
    ok = {}
    for offset in search.offsets():
        placed = Action(op="place", object=action.object, target=action.target, point=_point(action, offset))
        ok[offset] = wanted is not None and _outcome(env, placed) == wanted
    failing = [o for o, good in ok.items() if not good]
    out = {}
    for offset, good in ok.items():
        if not good:
            continue
        edge = search.half_width + search.step - max(abs(offset[0]), abs(offset[1]))
        nearest = min((math.dist(offset, f) for f in failing), default=math.inf)
        out[offset] = min(edge, nearest)
    return out


def ranked(margin_of: dict[tuple[float, float], float], search: ClearanceSearch) -> list[tuple[float, float]]:
    """Window offsets best first: the widest margin (capped at ``enough``), then the nearest to the expert's point."""
    return sorted(margin_of, key=lambda o: (-min(margin_of[o], search.enough), math.hypot(*o), o))


def widened_plan(env, expert, search: ClearanceSearch = ClearanceSearch(), *, max_actions: int = 64) -> list[Action]:
    """The expert's plan from the env's state with each place point widened; the env is left as it was.

    ``expert`` is an ``ExpertPlanner``. Each place is widened in the state the earlier (widened) actions leave, and
    the expert replans the rest whenever a point moved, so every returned plan executes and reaches the goal.
    """
    out: list[Action] = []
    with env.snapshot():
        plan = list(expert.plan(env))
        while plan:
            if len(out) >= max_actions:
                raise RuntimeError(f"widening did not converge within {max_actions} actions")
            action = plan.pop(0)
            if action.op == "place":
                action, replanned = _widen_one(env, expert, action, search)
                if replanned is not None:
                    plan = replanned
            result = env.step(action)
            if not result.ok:  # cannot happen for a point that was just checked; guard the invariant anyway
                raise RuntimeError(f"widened {action} failed: {result.reason}")
            out.append(action)
        if not env.success():
            raise RuntimeError("the widened plan does not reach the goal")
    return out


def _widen_one(env, expert, action: Action, search: ClearanceSearch) -> tuple[Action, Optional[list[Action]]]:
    """The widened place and the expert's plan after it (None: the point did not move, the old plan stands)."""
    margin_of = margins(env, action, search)
    for offset in ranked(margin_of, search)[: search.candidates]:
        if offset == (0.0, 0.0):
            return action, None
        moved = Action(op="place", object=action.object, target=action.target, point=_point(action, offset))
        with env.snapshot():
            env.step(moved)
            try:
                rest = list(expert.plan(env))
            except NoPlanFound:  # the expert finds no way to finish from there: try the next point
                continue
        return moved, rest
    return action, None
