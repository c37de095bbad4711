"""The annotated skeleton of a demonstration (seed §3.2 and appendix A.2, step 3).

A reference plan becomes a sequence of subgoals: each ``open`` is an open subgoal, each pick+place pair of one object
is a place subgoal marked as a goal placement, an obstacle clearing or a repositioning. Every subgoal carries a
purpose, a constraint type and a tightness score computed from XY-projected geometric metrics; the modality label is
assigned later, per dataset variant (``modality.py``), so one simulated set serves every variant.
"""

from __future__ import annotations

from typing import Literal, Optional, Sequence

from pydantic import BaseModel, ConfigDict

from apivot_client.models import Action

ConstraintType = Literal["symbolic_precondition", "current_geometric", "future_geometric_feasibility", "unconstrained"]
CONSTRAINT_TYPES: tuple[ConstraintType, ...] = (
    "symbolic_precondition",
    "current_geometric",
    "future_geometric_feasibility",
    "unconstrained",
)
Purpose = Literal["advance_task", "satisfy_precondition", "clear_obstacle"]
SubgoalKind = Literal["open", "place"]
Placement = Literal["goal_placement", "obstacle_clearing", "repositioning"]

# A placement whose every tightness ratio stays below this is typed `unconstrained`: the object takes less than an
# eighth of the free area it lands in and leaves room for eight times the goal footprint still to come. The adaptive
# modality gives exactly the steps above it a visual thought (modality.eligible), so a step whose text says it is
# unconstrained never carries one and every geometric step that names a constraint does: the words and the label
# agree. At 1/8 the share of steps with a visual thought is the seed's 0.75 on containment/train and sorting/train
# (0.747 and 0.744 on 2,000 examples each); at the former cut, 0.25, 67 % of steps described as unconstrained carried one.
UNCONSTRAINED_BELOW = 0.125

PURPOSE_OF: dict[str, Purpose] = {
    "open": "satisfy_precondition",
    "goal_placement": "advance_task",
    "obstacle_clearing": "clear_obstacle",
    # Moving an object somewhere that is not its goal only ever happens to make a later step possible.
    "repositioning": "satisfy_precondition",
}


class _Record(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PlacementMetrics(_Record):
    """Geometric metrics of one placement, all areas in m² of bounding boxes projected on the X-Y plane."""

    target: str  # the surface or container the object lands on
    target_free_area_before: float  # free area of the target before the placement (the placed object excluded)
    object_footprint: float  # the placed object's footprint where it comes to rest
    target_free_area_after: float  # free area of the target once the object rests there
    remaining_goal_footprint: float  # footprint of goal objects the plan still places on this target afterwards
    # Obstacle clearing: the goal region the object leaves, its free area before the object is taken out, and the
    # footprint of goal objects still to be placed there.
    cleared_region: Optional[str] = None
    cleared_region_free_area_before: Optional[float] = None
    cleared_region_remaining_goal_footprint: Optional[float] = None

    @property
    def free_space_margin(self) -> float:
        """Free area of the target left over once this object's footprint is taken out of it (m²)."""
        return self.target_free_area_before - self.object_footprint

    @property
    def current_tightness(self) -> float:
        """How much of the target's free area this object needs."""
        return _ratio(self.object_footprint, self.target_free_area_before)

    @property
    def future_tightness(self) -> float:
        """How much of the free area left after the placement the goal objects still to come need."""
        if self.cleared_region is not None:
            # Clearing: how badly the goal objects still to come need the room the obstacle is taking.
            return _ratio(self.cleared_region_remaining_goal_footprint or 0.0, self.cleared_region_free_area_before or 0.0)
        return _ratio(self.remaining_goal_footprint, self.target_free_area_after)


def _ratio(need: float, free: float) -> float:
    if need <= 0.0:
        return 0.0
    return need / free if free > 0.0 else float("inf")


def classify(kind: SubgoalKind, metrics: PlacementMetrics | None) -> tuple[ConstraintType, float]:
    """The constraint type and tightness in [0, 1] of a subgoal: opening is symbolic; a placement is typed by the
    larger of its current and future tightness, or unconstrained when both are small."""
    if kind == "open":
        return "symbolic_precondition", 0.0
    if metrics is None:
        raise ValueError("a place subgoal needs its placement metrics to be classified")
    current, future = metrics.current_tightness, metrics.future_tightness
    tightness = min(1.0, max(current, future))
    if tightness < UNCONSTRAINED_BELOW:
        return "unconstrained", tightness
    return ("current_geometric" if current >= future else "future_geometric_feasibility"), tightness


class Subgoal(_Record):
    """One reasoning step of a reference trace, before its modality is chosen."""

    kind: SubgoalKind
    placement: Optional[Placement] = None  # place subgoals only
    purpose: Purpose
    constraint_type: ConstraintType
    tightness: float
    object: str  # the object opened or moved
    target: Optional[str] = None  # place subgoals: where the object lands
    source: Optional[str] = None  # place subgoals: where the object was before it was picked
    actions: tuple[int, ...]  # indices into the demonstration's plan: (open,) or (pick, place)
    metrics: Optional[PlacementMetrics] = None
    remaining_goal_objects: tuple[str, ...] = ()  # goal objects the plan still places on `target` (or the cleared region)
    first_into_target: bool = False  # sorting: the first food placed into this container fixes its food type

    @property
    def last_action(self) -> int:
        return self.actions[-1]


def pair_subgoal_actions(plan: Sequence[Action], held_at_start: Sequence[str] = ()) -> list[tuple[int, ...]]:
    """Group a plan's action indices into subgoals: ``(open,)`` or ``(pick, place)`` of one object, in the order the
    subgoals complete. With two arms a pick may be followed by another pick before its place; pairing is by object.
    ``held_at_start``: objects in hand before the plan (a plan from mid-episode), whose place completes a subgoal
    alone, ``(place,)``."""
    groups: list[tuple[int, ...]] = []
    held: dict[str, Optional[int]] = dict.fromkeys(held_at_start)
    for i, action in enumerate(plan):
        if action.op == "open":
            groups.append((i,))
        elif action.op == "pick":
            if action.object in held:
                raise ValueError(f"action {i + 1} picks {action.object}, which is already held")
            held[action.object] = i
        elif action.object in held:
            picked = held.pop(action.object)
            groups.append((i,) if picked is None else (picked, i))
        else:
            raise ValueError(f"action {i + 1} places {action.object}, which was never picked")
    if held:
        raise ValueError(f"the plan ends holding {', '.join(sorted(held))}")
    return groups
