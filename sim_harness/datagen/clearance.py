"""Reference placements a planner can learn: each place of the expert's plan moved to the comfortable spot nearest
the target's listed point.

The expert packs every region at once and pushes each object to one side (``geometry.pack``). That keeps room for
what comes later, but its spots are an intricate function of the scene and sit at the edge of feasibility: measured
on containment/id and sorting/id, moving an expert point by 10 units (1 % of the image) in a random direction fails
21-31 % of the time, on a rim, an edge or a neighbour, and a tiny planner trained on them learns the hundreds digit
of a coordinate and guesses the rest. A reference spot is chosen here instead as a planner can reason about it from
what it is given: starting at the target's own point in the object list and moving outwards, the first spot where
the object lands as the expert's does (same container, same support) with ``enough`` units of room on every side
(every grid point that near succeeds too), and from which the expert can still finish the task. An empty
container gets its object at its listed point; later objects go to the nearest free spot around it, and a
placement that would block a later one is passed over for the next. Where no spot has that much room, the spot with
the widest margin is taken; where none lets the expert finish, the expert's own spot stays. The expert replans the
rest after every moved place, so the plan still executes and reaches the goal.

Units are the contract's image points, 0-1000.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Optional

from apivot_client.models import Action

from sim_harness.expert import NoPlanFound

Point = tuple[float, float]


@dataclass(frozen=True)
class ClearanceSearch:
    radius: float = 128.0  # how far from the target's point the search goes
    step: float = 8.0  # grid spacing of the search around the target's point
    enough: float = 36.0  # room (units) on every side that makes a spot comfortable
    tries: int = 8  # comfortable spots checked for feasibility of the rest before settling for the widest margin

    @cached_property
    def grid(self) -> list[Point]:
        """Offsets of the search grid, nearest first."""
        n = int(self.radius // self.step)
        cells = [(i * self.step, j * self.step) for i in range(-n, n + 1) for j in range(-n, n + 1)]
        cells = [c for c in cells if math.hypot(*c) <= self.radius]
        return sorted(cells, key=lambda c: (math.hypot(*c), c))

    @cached_property
    def neighbourhood(self) -> list[tuple[float, Point]]:
        """(distance, offset) of the grid points within ``enough`` of a spot (the spot itself excluded), nearest
        first: the first failing one gives a spot's margin, so the farther ones need no simulated place."""
        n = int(math.ceil(self.enough / self.step))
        cells = [(math.hypot(i * self.step, j * self.step), (i * self.step, j * self.step))
                 for i in range(-n, n + 1) for j in range(-n, n + 1)]
        return sorted(c for c in cells if 0 < c[0] <= self.enough)


class _Landing:
    """Whether a place of the held object at a point lands as the expert's does; memoised per point."""

    def __init__(self, env, action: Action):
        self.env, self.action = env, action
        self.wanted = self._outcome(action.point)
        self._cache: dict[Point, bool] = {}

    def _outcome(self, point) -> Optional[tuple]:
        with self.env.snapshot():
            placed = Action(op="place", object=self.action.object, target=self.action.target, point=point)
            if not self.env.step(placed).ok:
                return None
            return (self.env.container_of(self.action.object), self.env.parent(self.action.object))

    def ok(self, point: Point) -> bool:
        if point not in self._cache:  # (a point outside the image fails in env.step at no cost)
            self._cache[point] = self.wanted is not None and self._outcome(point) == self.wanted
        return self._cache[point]

    def margin(self, point: Point, search: ClearanceSearch) -> float:
        """Distance to the nearest failing grid point within ``enough`` (``enough`` when there is none)."""
        for distance, (du, dv) in search.neighbourhood:
            if not self.ok((point[0] + du, point[1] + dv)):
                return distance
        return search.enough


def comfortable_spot(env, action: Action, search: ClearanceSearch, feasible) -> Optional[Point]:
    """The spot for ``action`` (a place of the held object): the comfortable spot nearest the target's listed point
    for which ``feasible(point)`` holds, else the feasible spot of widest margin; None when none is feasible."""
    landing = _Landing(env, action)
    if landing.wanted is None:
        return None
    anchor_u, anchor_v = env.label_point(action.target)
    tried = 0
    best: Optional[tuple[float, Point]] = None  # (margin, point) of the widest spot not yet rejected
    for du, dv in search.grid:
        point = (float(round(anchor_u + du)), float(round(anchor_v + dv)))
        if not landing.ok(point):
            continue
        margin = landing.margin(point, search)
        if margin >= search.enough:
            if tried >= search.tries:
                continue
            tried += 1
            if feasible(point):
                return point
        elif best is None or margin > best[0]:
            best = (margin, point)
    if best is not None and feasible(best[1]):
        return best[1]
    return None


def widened_plan(env, expert, search: ClearanceSearch = ClearanceSearch(), *, max_actions: int = 64) -> list[Action]:
    """The expert's plan from the env's state with each place moved to its comfortable spot; the env is left as
    it was. ``expert`` is an ``ExpertPlanner``; it replans the rest whenever a place moved, so every returned plan
    executes and reaches the goal."""
    out: list[Action] = []
    with env.snapshot():
        plan = list(expert.plan(env))
        while plan:
            if len(out) >= max_actions:
                raise RuntimeError(f"widening did not converge within {max_actions} actions")
            action = plan.pop(0)
            if action.op == "place":
                action, replanned = _move_place(env, expert, action, search)
                if replanned is not None:
                    plan = replanned
            result = env.step(action)
            if not result.ok:  # cannot happen for a point that was just checked; guard the invariant anyway
                raise RuntimeError(f"widened {action} failed: {result.reason}")
            out.append(action)
        if not env.success():
            raise RuntimeError("the widened plan does not reach the goal")
    return out


def _move_place(env, expert, action: Action, search: ClearanceSearch) -> tuple[Action, Optional[list[Action]]]:
    """The moved place and the expert's plan after it (None: the place did not move, the old plan stands)."""
    rests: dict[Point, list[Action]] = {}

    def feasible(point: Point) -> bool:
        moved = Action(op="place", object=action.object, target=action.target, point=point)
        with env.snapshot():
            env.step(moved)
            try:
                rests[point] = list(expert.plan(env))
            except NoPlanFound:  # the expert finds no way to finish from there
                return False
        return True

    point = comfortable_spot(env, action, search, feasible)
    if point is None or point == tuple(action.point):  # type: ignore[arg-type]
        return action, None
    return Action(op="place", object=action.object, target=action.target, point=point), rests[point]
