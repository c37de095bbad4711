"""The Fast Downward planner: the seed's symbolic baseline (§4.1, appendix C.3), behind the same /plan contract.

No neural model. Each request becomes a PDDL problem over ``fast_downward_domain.pddl``: the objects are the
request's objects, the initial state is read from its ``constraints`` fact lines and the goal from its goal sentence
(both through ``apivot_client.task_language``, the forms the harness writes), so it sees the same symbolic facts every
planner is told — the seed gives its Fast Downward the symbolic state inferred from the input (BLADE); here the
harness states it. The problem is solved by Fast Downward with A* search and the LM-cut heuristic (the
``fast-downward-opt`` engine of ``up-fast-downward``, the real binary), through ``unified-planning``.

Fast Downward knows nothing of geometry, so, as in the seed, its place actions are grounded by random sampling: each
place gets a seeded uniform point in the target's image region. The request gives only the target's centre, so the
region is the square of half-size ``region_half_size`` (default 40, in the 0-1000 image frame) around it: the median
projected interior half-height of the harness's sorting containers (braisers), the smallest place targets, so a
sample usually lands on the target but not always where the objects still to come leave room (docs/baselines.md).

A sorting goal ("one food type per container") is a disjunction over the food-type-to-container assignments; the
optimal search takes the shortest one and, with no notion of capacity, cannot tell a feasible one from another.
A goal sentence that is not one of the task language's forms raises ``GoalParseError`` (the server answers 422).
Usage counts zero tokens; timing is real.
"""

from __future__ import annotations

import itertools
import os
import random
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

from PIL import Image

from apivot_client.models import PRIMITIVE_OPS, Action, InvalidAction, PlannerInfo, PlanRequest, Usage
from planner.grammar import COORD_MAX, COORD_MIN, parse_output, render_trace
from planner.interface import DeadlineExceeded, Planner, PlanResult, check_deadline
from planner.manifest import Manifest, ManifestError, content_hash
from apivot_client.task_language import Goal, GoalParseError, category, parse_fact, parse_goal

from .random_planner import request_seed

DOMAIN_FILE = Path(__file__).with_name("fast_downward_domain.pddl")
ENGINE = "fast-downward-opt"  # up-fast-downward's optimal configuration: astar(lmcut())
DEFAULT_REGION_HALF_SIZE = 40.0
DEFAULT_SEARCH_TIME_LIMIT_S = 60.0


# ----------------------------------------------------------------------------------------------------------------
# The request, read symbolically


@dataclass
class SymbolicState:
    """The facts of one request, in the domain's predicates (see the domain file's header)."""

    items: list[str]
    hands: list[str]
    movable: set[str] = field(default_factory=set)
    containers: set[str] = field(default_factory=set)
    surfaces: set[str] = field(default_factory=set)
    door_closed: set[str] = field(default_factory=set)
    inside: set[tuple[str, str]] = field(default_factory=set)
    on: set[tuple[str, str]] = field(default_factory=set)
    held: dict[str, str] = field(default_factory=dict)  # hand -> object
    problems: list[str] = field(default_factory=list)  # why no plan can exist, when the facts say so

    @property
    def accessible(self) -> set[str]:
        return set(self.items) - self.door_closed

    @property
    def standing(self) -> set[str]:
        return set(self.items) - set(self.held.values())

    @property
    def free_hands(self) -> list[str]:
        return [h for h in self.hands if h not in self.held]


def symbolic_state(request: PlanRequest, goal: Goal) -> SymbolicState:
    """The request's objects and constraint lines as domain facts.

    Lines that are not fact forms (free text) are not part of the symbolic state, nor are facts about an object not
    in the request's object list (nothing can be done to it). A support or container that is not listed (``bowl_1
    is on counter_1`` with no ``counter_1``) is still an object one can pick from, but never a place target: the
    request gives no image point to place at.
    """
    listed = [o.name for o in request.objects]
    known = set(listed)
    state = SymbolicState(items=list(listed), hands=[f"hand_{k}" for k in range(1, request.n_arms + 1)])
    held: list[str] = []
    for line in request.constraints:
        fact = parse_fact(line)
        if fact is None or fact.subject not in known:
            continue
        if fact.kind in ("door_closed", "door_open"):
            state.containers.add(fact.subject)
            if fact.kind == "door_closed":
                state.door_closed.add(fact.subject)
            continue
        state.movable.add(fact.subject)
        if fact.other is not None and fact.other not in state.items:
            state.items.append(fact.other)
        if fact.kind == "inside":
            state.inside.add((fact.subject, fact.other))
            state.containers.add(fact.other)
        elif fact.kind == "on":
            state.on.add((fact.subject, fact.other))
            state.surfaces.add(fact.other)
        elif fact.subject not in held:
            held.append(fact.subject)
    state.containers |= {goal.region, *goal.containers} - {None}
    # A fixed object that is no container (the counter) is a surface: it rests nowhere, so it has no location fact.
    state.surfaces |= {n for n in listed if n not in state.movable and n not in state.containers}
    state.containers &= known
    state.surfaces &= known
    if len(held) > len(state.hands):
        state.problems.append(f"the constraints say {len(held)} objects are held, but the robot has {request.n_arms} arm(s)")
    state.held = dict(zip(state.hands, held))
    return state


def goal_formula(goal: Goal) -> list[list[tuple[str, str]]]:
    """The goal as a disjunction (outer list) of conjunctions of (object, container) ``in`` atoms."""
    if goal.family == "containment":
        return [[(o, goal.region) for o in goal.objects]]
    types = sorted({category(o) for o in goal.objects})
    if len(types) > len(goal.containers):
        raise GoalParseError(
            f"the goal sorts {len(types)} food types ({', '.join(types)}) into {len(goal.containers)} containers, "
            "one food type per container"
        )
    stored = [(c, goal.region) for c in goal.containers] if goal.family == "storing_leftovers" else []
    options = []
    for chosen in itertools.permutations(goal.containers, len(types)):
        assign = dict(zip(types, chosen))
        options.append([(o, assign[category(o)]) for o in goal.objects] + stored)
    return options


# ----------------------------------------------------------------------------------------------------------------
# The planner


class FastDownwardPlanner(Planner):
    kind = "fast_downward"

    def __init__(
        self,
        name: str,
        checkpoint_dir: Path,
        manifest: Manifest,
        *,
        region_half_size: float = DEFAULT_REGION_HALF_SIZE,
        search_time_limit_s: float = DEFAULT_SEARCH_TIME_LIMIT_S,
    ):
        from unified_planning.io import PDDLReader
        from unified_planning.shortcuts import get_environment

        get_environment().credits_stream = None  # the engines' credits banner would go to the server's stdout
        self.name = name
        self.region_half_size = region_half_size
        self.search_time_limit_s = search_time_limit_s
        self._domain = PDDLReader().parse_problem(str(DOMAIN_FILE))
        self._info = PlannerInfo(name=name, kind=self.kind, checkpoint=manifest.name, hash=content_hash(checkpoint_dir))

    @classmethod
    def from_checkpoint(cls, path: Path, manifest: Manifest, *, name: Optional[str] = None) -> "FastDownwardPlanner":
        options = dict(manifest.options)
        unknown = set(options) - {"region_half_size", "search_time_limit_s"}
        if unknown:
            raise ManifestError(f"{path}: unknown fast_downward options {sorted(unknown)}")
        settings = {}
        for key, low, high in (("region_half_size", 0.0, 500.0), ("search_time_limit_s", 0.1, 3600.0)):
            if key not in options:
                continue
            value = options[key]
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high:
                raise ManifestError(f"{path}: options.{key} must be a number in [{low:g}, {high:g}], got {value!r}")
            settings[key] = float(value)
        return cls(name or manifest.name, Path(path), manifest, **settings)

    def info(self) -> PlannerInfo:
        return self._info

    def warmup(self) -> None:
        """One solve, so the first request does not pay for starting Fast Downward's translator cold."""
        request = PlanRequest(
            goal="Place bowl_1 inside minifridge_1.",
            image="-",
            objects=[{"name": n, "point": (500, 500)} for n in ("counter_1", "minifridge_1", "bowl_1")],
            constraints=["minifridge_1 door is closed", "bowl_1 is on counter_1"],
        )
        self.solve(request, parse_goal(request.goal), deadline=None)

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
        goal = parse_goal(request.goal)  # GoalParseError: the server answers 422 naming the problem
        goal_formula(goal)  # an impossible sorting goal is the request's fault too
        seed = request.seed if request.seed is not None else request_seed(request)
        translated = time.perf_counter()
        symbolic, reason = self.solve(request, goal, deadline=deadline)
        points = {o.name: o.point for o in request.objects}
        rng = random.Random(seed)
        plan = [self._ground(step, points, rng) for step in symbolic]
        trace = render_trace([], plan, style="text").lstrip("\n")
        parsed = parse_output(trace, list(points), style="text", allowed_ops=request.actions or PRIMITIVE_OPS)
        invalid = parsed.invalid_actions + ([InvalidAction(line="", reason=reason)] if reason else [])
        return PlanResult(
            trace=trace,
            steps=parsed.steps,
            actions=parsed.actions,
            invalid_actions=invalid,
            finish_reason="stop",
            usage=Usage(),
            preprocess_ms=(translated - started) * 1000.0,
            decode_ms=(time.perf_counter() - translated) * 1000.0,
            seed=seed,
        )

    def solve(
        self, request: PlanRequest, goal: Goal, *, deadline: Optional[float]
    ) -> tuple[list[tuple[str, str, Optional[str]]], Optional[str]]:
        """Fast Downward's plan as (op, object, target) steps, or ([], why there is none)."""
        from unified_planning.engines import PlanGenerationResultStatus as Status
        from unified_planning.shortcuts import OneshotPlanner

        named = {n for atoms in goal_formula(goal) for pair in atoms for n in pair}
        missing = sorted(named - {o.name for o in request.objects})
        if missing:
            return [], f"Fast Downward cannot plan: the goal names {', '.join(missing)}, not in the request's objects"
        state = symbolic_state(request, goal)
        if state.problems:
            return [], "Fast Downward cannot plan: " + "; ".join(state.problems)
        problem = self._problem(state, goal)
        timeout = self.search_time_limit_s
        if deadline is not None:
            timeout = min(timeout, deadline - time.monotonic())
            if timeout <= 0:
                raise DeadlineExceeded()
        with _private_sas_file(OneshotPlanner(name=ENGINE)) as engine:
            result = engine.solve(problem, timeout=timeout)
        if result.status == Status.TIMEOUT:
            if deadline is not None and time.monotonic() >= deadline:
                raise DeadlineExceeded()
            return [], f"Fast Downward found no plan within {timeout:g} s"
        if result.plan is None:
            return [], f"Fast Downward found no plan: the symbolic problem is {result.status.name.lower()}"
        steps = []
        for call in result.plan.actions:
            args = [str(p) for p in call.actual_parameters]  # (hand, object[, container or surface])
            op = call.action.name.partition("-")[0]
            steps.append((op, args[1], args[2] if op == "place" else None))
        if not steps:
            return [], "Fast Downward: the goal already holds in the symbolic state; nothing to do"
        return steps, None

    def _problem(self, state: SymbolicState, goal: Goal):
        from unified_planning.shortcuts import And, Object, Or

        problem = self._domain.clone()
        problem.name = "request"
        item, hand = problem.user_type("item"), problem.user_type("hand")
        objects = {n: Object(n, item) for n in state.items}
        hands = {h: Object(h, hand) for h in state.hands}
        problem.add_objects([*objects.values(), *hands.values()])
        fluent = {f.name: f for f in problem.fluents}

        def true(name: str, *args) -> None:
            problem.set_initial_value(fluent[name](*args), True)

        for h in state.free_hands:
            true("free", hands[h])
        for h, o in state.held.items():
            true("holding", hands[h], objects[o])
        for name, members in (
            ("movable", state.movable),
            ("container", state.containers),
            ("surface", state.surfaces),
            ("door-closed", state.door_closed),
            ("accessible", state.accessible),
            ("standing", state.standing),
        ):
            for n in sorted(members):
                true(name, objects[n])
        for name, pairs in (("in", state.inside), ("on", state.on)):
            for a, b in sorted(pairs):
                true(name, objects[a], objects[b])
        options = [And(*(fluent["in"](objects[o], objects[c]) for o, c in atoms)) for atoms in goal_formula(goal)]
        problem.add_goal(options[0] if len(options) == 1 else Or(*options))
        return problem

    def _ground(self, step: tuple[str, str, Optional[str]], points: dict, rng: random.Random) -> Action:
        """The contract's action for one symbolic step; a place gets a seeded random point in the target's region."""
        op, obj, target = step
        if op != "place":
            return Action(op=op, object=obj)
        cu, cv = points[target]
        h = self.region_half_size
        u, v = (float(round(min(COORD_MAX, max(COORD_MIN, c + rng.uniform(-h, h))))) for c in (cu, cv))
        return Action(op="place", object=obj, target=target, point=(u, v))


def _private_sas_file(engine):
    """The engine with Fast Downward's translator output in the solve's own temporary folder (beside its plan file).
    Left to the driver it is output.sas in the working directory, which every solve running at the same time in
    the same folder (two servers, or two planners in one) overwrites: a search then reads another problem's task
    and returns a plan naming objects this one does not have."""
    base_cmd = engine._base_cmd

    def with_sas_file(plan_filename: str) -> list[str]:
        python, script, *options = base_cmd(plan_filename)
        sas_file = os.path.join(os.path.dirname(plan_filename), "output.sas")
        return [python, script, "--sas-file", sas_file, *options]

    engine._base_cmd = with_sas_file
    return engine
