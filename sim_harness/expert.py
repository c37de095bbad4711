"""The expert planner: reference plans in the contract's action form (in place of the seed's PDDLStream).

Task level: the families' symbolic structure is small and fixed (open a closed fridge before reaching into it;
clear obstacles out of a region that is too full; one pick-place per object to move; containers after their
contents), so the search enumerates the few task-level choices that matter -- which sorting assignment, which
obstacles to clear -- instead of calling a general classical planner.

Geometry: for each region, all objects still to come are packed at once (``geometry.pack``: largest first, each
pushed to one side), which keeps room for later objects; if nothing fits, obstacles are cleared onto the counter,
fewest first. Objects are then placed farthest-from-the-camera first, so earlier placements never hide the spot
of a later one. Every candidate plan is executed in a snapshot of the environment and kept only if every step
succeeds and the goal holds and survives settling under simulation, so a returned plan succeeds when executed.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Optional, Sequence

from apivot_client.models import Action

from apivot_client.task_language import category

from . import geometry
from .env import KitchenEnv
from .scene import ObjectSpec, inner_radius, longest_extent, shape_area

SPOT_TOLERANCE = 0.004  # metres a landed object may end up from its packed spot


class NoPlanFound(RuntimeError):
    """The expert found no plan (the instance is resampled)."""


@dataclass
class Solution:
    actions: list[Action]
    n_prerequisites: int  # doors opened + obstacles cleared
    occupancy_ratio: float
    regime: Optional[str]  # sorting: "both_valid" | "one_valid"
    assignment: dict[str, str] = field(default_factory=dict)  # food type -> container


class ExpertPlanner:
    def __init__(self, margin: float = geometry.DEFAULT_MARGIN, max_cleared: int = 3):
        self.margin = margin
        self.max_cleared = max_cleared

    def plan(self, env: KitchenEnv) -> list[Action]:
        """A plan from the env's current state that reaches the goal; raises NoPlanFound."""
        return self.search(env).actions

    def solve(self, instance) -> Solution:
        """Plan an instance from its start, with its metadata (occupancy ratio, prerequisites, regime)."""
        with KitchenEnv(instance, image_size=64) as env:
            solution = self.search(env)
            solution.occupancy_ratio = occupancy_ratio(env)
            if env.goal.family != "containment":
                solution.regime = sorting_regime(env, self.margin)
            return solution

    # -- task level ----------------------------------------------------------------------------------------------

    def search(self, env: KitchenEnv) -> Solution:
        if env.success():
            return Solution([], 0, 0.0, None)
        best: Optional[Solution] = None
        for assignment in _assignments(env):
            with env.snapshot():
                solution = self._plan_assignment(env, assignment)
            if solution is not None and (best is None or len(solution.actions) < len(best.actions)):
                best = solution
        if best is None and any(h is not None for h in env.hands):
            with env.snapshot():  # put everything down first, then plan from there
                put_down = self.clear_to_counter(env, [h for h in env.hands if h is not None])
                if put_down is not None:
                    rest = self.search(env)
                    best = Solution(put_down + rest.actions, rest.n_prerequisites, 0.0, None, rest.assignment)
        if best is None:
            raise NoPlanFound(f"no plan for: {env.goal.sentence()}")
        return best

    def _plan_assignment(self, env: KitchenEnv, assignment: dict[str, str]) -> Optional[Solution]:
        g = env.goal
        actions: list[Action] = []
        prerequisites = 0
        stages: list[dict[str, list[str]]] = []
        if g.family == "containment":
            stages.append({g.region: [o for o in g.objects if not env.inside(o, g.region)]})
        else:
            stage: dict[str, list[str]] = {}
            for o in g.objects:
                target = assignment[category(o)]
                if not env.inside(o, target):
                    stage.setdefault(target, []).append(o)
            stages.append(stage)
            if g.family == "storing_leftovers":
                stages.append({g.region: [c for c in g.containers if not env.inside(c, g.region)]})
        to_move = {o for st in stages for objs in st.values() for o in objs}
        fridges = {r for st in stages for r in st if env.spec(r).door is not None and st[r]}
        fridges |= {f for o in to_move if (f := env.shut_in(o)) is not None}
        closed = [f for f in sorted(fridges) if not env.door_open(f)]
        for held in [h for h in env.hands if h is not None]:
            # A held object that is not going anywhere, or a full hand that a door needs, goes onto the counter.
            if held not in to_move or (closed and all(h is not None for h in env.hands)):
                step = self.clear_to_counter(env, [held])
                if step is None:
                    return None
                actions += step
        for fridge in closed:
            if not env.door_open(fridge):
                a = Action(op="open", object=fridge)
                if not env.step(a).ok:
                    return None
                actions.append(a)
                prerequisites += 1
        for stage in stages:
            for region, objs in stage.items():
                if not objs:
                    continue
                moves = self.fill_region(env, region, objs)
                if moves is None:
                    return None
                plan, cleared = moves
                actions += plan
                prerequisites += cleared
        if not env.settled_success()[0]:
            return None
        return Solution(actions, prerequisites, 0.0, None, dict(assignment))

    # -- geometry (public: the VLM-TAMP-style baseline refines its subgoals with these two) ----------------------

    def fill_region(self, env: KitchenEnv, region_name: str, objs: list[str]) -> Optional[tuple[list[Action], int]]:
        """Move ``objs`` into the region (clearing obstacles out of it if it must); the env is left after it."""
        region = env.region(region_name)
        footprints = [env.footprint(o) for o in objs]
        occupants = [o for o in env.occupants(region_name) if o not in objs]
        obstacles = sorted((o for o in occupants if env.spec(o).movable and o not in env.goal.objects
                            and o not in env.goal.containers), key=lambda o: -env.footprint(o).area)
        for n_clear in range(0, min(len(obstacles), self.max_cleared) + 1):
            for cleared in itertools.combinations(obstacles, n_clear):
                kept = [env.footprint(o) for o in occupants if o not in cleared]
                for spots in geometry.packings(footprints, region, kept, self.margin):
                    state = env.save_state()
                    plan = self.clear_to_counter(env, list(cleared))
                    if plan is not None:
                        placed = self._place_all(env, region, spots)
                        if placed is not None:
                            return plan + placed, len(cleared)
                    env.restore_state(state)
        return None

    def clear_to_counter(self, env: KitchenEnv, obstacles: list[str]) -> Optional[list[Action]]:
        """Move each obstacle to a free spot on the counter; None when one has nowhere to go."""
        counter = next(n for n in env.names if env.spec(n).category == "counter")
        actions: list[Action] = []
        for o in obstacles:
            region = env.region(counter)
            occupants = [env.footprint(n) for n in env.occupants(counter)]
            spot = geometry.find_spot(env.footprint(o), region, occupants, prefer=(-1.0, 0.0),
                                      margin=max(self.margin, 0.01))
            if spot is None:
                return None
            step = self._move(env, o, counter, spot, region.floor_z)
            if step is None:
                return None
            actions += step
        return actions

    def _place_all(self, env: KitchenEnv, region: geometry.Region, spots: dict[str, tuple[float, float]]
                   ) -> Optional[list[Action]]:
        eye = env.camera.eye
        held = set(env.hands)
        order = sorted(spots, key=lambda o: (o not in held, -math.dist(eye[:2], spots[o])))
        actions: list[Action] = []
        for o in order:
            step = self._move(env, o, region.name, spots[o], region.floor_z)
            if step is None:
                return None
            actions += step
        return actions

    def _move(self, env: KitchenEnv, obj: str, target: str, spot: tuple[float, float], floor_z: float
              ) -> Optional[list[Action]]:
        """pick (unless held) + place with (u, v) the projection of the spot on the target's floor; checked where
        it lands."""
        picks = [] if obj in env.hands else [Action(op="pick", object=obj)]
        if picks and not env.step(picks[0]).ok:
            return None
        u, v = env.project((spot[0], spot[1], floor_z))
        if not (0 <= u <= 1000 and 0 <= v <= 1000):
            return None
        place = Action(op="place", object=obj, target=target, point=(float(round(u)), float(round(v))))
        if not env.step(place).ok:
            return None
        centre = env.footprint(obj).center
        if math.dist(centre, spot) > SPOT_TOLERANCE:
            return None
        return picks + [place]


def _assignments(env: KitchenEnv) -> list[dict[str, str]]:
    """Sorting: both food-type-to-container maps, the one giving the bigger container more food area first."""
    g = env.goal
    if g.family == "containment":
        return [{}]
    types = sorted({category(o) for o in g.objects})
    if len(types) != 2:
        return []
    area = {t: sum(env.footprint(o).area for o in g.objects if category(o) == t) for t in types}
    cap = {c: env.region(c).area for c in g.containers}
    big_type = max(types, key=lambda t: area[t])
    big_container = max(g.containers, key=lambda c: cap[c])
    other_type = next(t for t in types if t != big_type)
    other_container = next(c for c in g.containers if c != big_container)
    first = {big_type: big_container, other_type: other_container}
    second = {big_type: other_container, other_type: big_container}
    return [first, second]


# ----------------------------------------------------------------------------------------------------------------
# Instance metadata


def occupancy_ratio(env: KitchenEnv) -> float:
    """Task objects' footprint area over the available target area (both from projected bounding boxes; seed §4.2).

    Available area is the region's area less what its non-task occupants cover at the start. Sorting pools both
    containers; storing leftovers takes the tighter of its two stages (food into containers, containers into the
    fridge)."""
    g = env.goal

    def ratio(objects: Sequence[str], regions: Sequence[str]) -> float:
        free = 0.0
        for r in regions:
            others = [env.footprint(o) for o in env.occupants(r) if o not in objects]
            free += geometry.free_area(env.region(r), others)
        return geometry.occupancy_ratio([env.footprint(o) for o in objects], free)

    if g.family == "containment":
        return ratio(g.objects, [g.region])
    sort = ratio(g.objects, g.containers)
    if g.family == "sorting":
        return sort
    return max(sort, ratio(g.containers, [g.region]))


def sorting_regime(env: KitchenEnv, margin: float = geometry.DEFAULT_MARGIN) -> Optional[str]:
    """both_valid when either food type fits either (empty) container, one_valid when exactly one assignment
    fits and the other is certainly impossible (an item longer than the container is wide, or more food area
    than the container's floor); None when neither fits or the infeasible side is not certain."""
    g = env.goal
    types = sorted({category(o) for o in g.objects})
    if len(types) != 2:
        return None
    by_type = {t: [o for o in g.objects if category(o) == t] for t in types}

    def feasible(t: str, c: str) -> bool:
        fps = [env.footprint(o) for o in by_type[t]]
        return geometry.pack(fps, env.region(c), [], margin) is not None

    def impossible(t: str, c: str) -> bool:
        return certainly_too_small([env.spec(o) for o in by_type[t]], inner_radius(env.spec(c)))

    c1, c2 = g.containers
    t1, t2 = types
    a = feasible(t1, c1) and feasible(t2, c2)
    b = feasible(t1, c2) and feasible(t2, c1)
    if a and b:
        return "both_valid"
    if a and (impossible(t1, c2) or impossible(t2, c1)):
        return "one_valid"
    if b and (impossible(t1, c1) or impossible(t2, c2)):
        return "one_valid"
    return None


def certainly_too_small(items: Sequence[ObjectSpec], radius: float) -> bool:
    """No arrangement can put all items in a disk of this radius: one is longer than it is wide, or their
    area exceeds its area."""
    return max(longest_extent(o) for o in items) > 2 * radius or sum(shape_area(o) for o in items) > math.pi * radius**2
