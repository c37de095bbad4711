"""One demonstration, simulated (seed appendix A.2, steps 2-3): the expert's plan for an instance, replayed in the
harness action by action, with the geometric metrics of every placement taken from the simulator and the
observation rendered at every state an example starts from or a subgoal ends in. Runs in a worker process."""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Optional

from PIL import Image

from apivot_client.models import Action
from planner.grammar import format_action
from apivot_client.task_language import Goal

from .dataset import IMAGES, write_atomic
from .records import DemonstrationLine, DemonstrationRecord, SkippedRecord, StateRecord
from .skeleton import PURPOSE_OF, Placement, PlacementMetrics, Subgoal, classify, pair_subgoal_actions

# PNG compression only trades file size for encoding time; the pixels are identical at every level.
PNG_COMPRESS_LEVEL = 1


@dataclass(frozen=True)
class DemonstrationTask:
    suite: str
    index: int
    seed: int
    image_size: int
    mid_episode: bool
    out: str  # the dataset folder; images are written under out/images
    widen: bool = True  # move each place point to where it has room to spare (datagen/clearance.py)


def canonical(action: Action) -> Action:
    """The action as a planner writes it: placement points rounded to whole units of the 0-1000 image scale, so the
    answer line and the executed action are the same numbers."""
    if action.op != "place":
        return Action(op=action.op, object=action.object)
    u, v = action.point  # type: ignore[misc]
    return Action(op="place", object=action.object, target=action.target, point=(float(round(u)), float(round(v))))


def goal_targets(goal: Goal, obj: str) -> tuple[str, ...]:
    """Where the goal wants ``obj`` to end up (empty for objects the goal does not mention)."""
    if obj in goal.objects:
        return (goal.region,) if goal.family == "containment" else goal.containers
    if goal.family == "storing_leftovers" and obj in goal.containers:
        return (goal.region,)  # type: ignore[return-value]
    return ()


def goal_regions(goal: Goal) -> set[str]:
    return {r for r in (goal.region, *goal.containers) if r}


def placement_kind(goal: Goal, obj: str, source: Optional[str], target: str) -> Placement:
    if target in goal_targets(goal, obj):
        return "goal_placement"
    if source in goal_regions(goal) and target != source and not goal_targets(goal, obj):
        return "obstacle_clearing"
    return "repositioning"


def demonstrate(task: DemonstrationTask) -> str:
    """The demonstration line (JSON) of one suite instance: replayed and annotated, or skipped with the reason."""
    from sim_harness.suites import SuiteError, make_instance

    try:
        instance = make_instance(task.suite, task.index, task.seed)
    except SuiteError as exc:  # no solvable draw for this index: counted like any other skipped instance
        return SkippedRecord(index=task.index, suite=task.suite, seed=task.seed, reason=f"suite: {exc}").model_dump_json()
    return simulate(instance, image_size=task.image_size, mid_episode=task.mid_episode, out=Path(task.out),
                    widen=task.widen).model_dump_json()


def simulate(instance, *, image_size: int, mid_episode: bool, out: Path, widen: bool = True) -> DemonstrationLine:
    """Replay the expert's plan for ``instance`` (its reference plan, or the expert's when it has none; with
    ``widen``, the expert's plan with its place points given room to spare), annotate it, and write its
    observations under ``out/images``."""
    from sim_harness.env import KitchenEnv
    from sim_harness.expert import ExpertPlanner

    from .clearance import widened_plan

    with KitchenEnv(instance, image_size=image_size) as env:
        try:
            expert = ExpertPlanner()
            raw = widened_plan(env, expert) if widen else (instance.reference_plan or expert.plan(env))
            plan = [canonical(a) for a in raw]
        except Exception as exc:  # the expert failing on one instance is counted, not fatal to the whole run
            return _skipped(instance, f"expert: {exc!r}"[:500])
        return replay(env, instance, plan, starts=list(range(len(plan))) if mid_episode else [0], out=out)


def _skipped(instance, reason: str, index: Optional[int] = None) -> SkippedRecord:
    return SkippedRecord(index=instance.index if index is None else index, suite=instance.suite, seed=instance.seed,
                         reason=reason)


def _free_area(env, region: str) -> float:
    from sim_harness.geometry import free_area

    return free_area(env.region(region), [env.footprint(n) for n in env.occupants(region)])


def replay(env, instance, plan: list[Action], *, starts: list[int], out: Path,
           index: Optional[int] = None) -> DemonstrationLine:
    """Replay ``plan`` from the instance's start, recording the example ``starts`` and every state after them that
    ends a subgoal. ``index``: the record's number when it is not the instance's (a relabelled state)."""
    skip = partial(_skipped, instance, index=index)
    if not plan:
        return skip("empty: the expert returned no actions")
    try:
        groups = pair_subgoal_actions(plan)
    except ValueError as exc:
        return skip(f"unpaired: {exc}")
    goal: Goal = env.goal
    record_index = instance.index if index is None else index
    to_render = set(starts) | {g[-1] + 1 for g in groups if g[-1] + 1 > min(starts)}
    camera = _Recorder(env, out, out / IMAGES / f"i{record_index:05d}")
    # (action index, object, target) of every goal placement: the future that earlier placements must leave room for.
    goal_placements = [(i, a.object, a.target) for i, a in enumerate(plan) if a.op == "place" and a.target in goal_targets(goal, a.object)]
    sources: dict[str, Optional[str]] = {}
    source_free_before: dict[str, float] = {}
    metrics: dict[int, PlacementMetrics] = {}

    if 0 in to_render:
        camera.record(0)
    for i, action in enumerate(plan):
        if action.op == "pick":
            sources[action.object] = env.container_of(action.object) or env.parent(action.object)
            if sources[action.object] in goal_regions(goal):
                source_free_before[action.object] = _free_area(env, sources[action.object])
        free_before = _free_area(env, action.target) if action.op == "place" else 0.0
        result = env.step(action)
        if not result.ok:
            return skip(f"replay: action {i + 1} {format_action(action)} failed: {result.reason}")
        if action.op == "place":
            source = sources.get(action.object)
            later = [(o, tg) for j, o, tg in goal_placements if j > i]
            clearing = placement_kind(goal, action.object, source, action.target) == "obstacle_clearing"
            metrics[i] = PlacementMetrics(
                target=action.target,
                target_free_area_before=free_before,
                object_footprint=env.footprint(action.object).area,
                target_free_area_after=_free_area(env, action.target),
                remaining_goal_footprint=_footprint(env, [o for o, tg in later if tg == action.target]),
                cleared_region=source if clearing else None,
                cleared_region_free_area_before=source_free_before.get(action.object) if clearing else None,
                cleared_region_remaining_goal_footprint=(
                    _footprint(env, [o for o, tg in later if tg == source]) if clearing else None
                ),
            )
        if i + 1 in to_render:
            camera.record(i + 1)
    if not env.success():
        return skip("replay: the expert's plan ran without failing but does not reach the goal")

    usable = [t for t in starts if _observed(camera.states[t], plan[t:])]
    return DemonstrationRecord(
        index=record_index,
        suite=instance.suite,
        seed=instance.seed,
        instance=None if index is None else instance.index,
        family=goal.family,
        goal=goal.sentence(),
        n_arms=env.n_arms,
        occupancy_ratio=None if math.isnan(instance.occupancy_ratio) else float(instance.occupancy_ratio),
        n_prerequisites=int(instance.n_prerequisites),
        sorting_regime=instance.sorting_regime,
        plan=[format_action(a) for a in plan],
        subgoals=_annotate(goal, plan, groups, sources, metrics, goal_placements),
        states=[camera.states[t] for t in sorted(camera.states)],
        starts=usable,
        excluded_starts=len(starts) - len(usable),
    )


class _Recorder:
    """Renders the scene and stores it as one of the demonstration's states (an atomic PNG under images/)."""

    def __init__(self, env, out: Path, folder: Path) -> None:
        self.env, self.out, self.folder = env, out, folder
        self.states: dict[int, StateRecord] = {}
        folder.mkdir(parents=True, exist_ok=True)

    def record(self, t: int) -> None:
        obs = self.env.observe()
        buf = io.BytesIO()
        Image.fromarray(obs.rgb).save(buf, format="PNG", compress_level=PNG_COMPRESS_LEVEL)
        path = self.folder / f"t{t:02d}.png"
        write_atomic(path, buf.getvalue())
        self.states[t] = StateRecord(
            t=t, image=path.relative_to(self.out).as_posix(), objects=obs.objects, constraints=list(obs.constraints)
        )


def _free_area(env, region: str) -> float:
    from sim_harness.geometry import free_area

    return free_area(env.region(region), [env.footprint(n) for n in env.occupants(region)])


def _footprint(env, names: list[str]) -> float:
    return sum(env.footprint(n).area for n in names)


def _observed(state: StateRecord, rest: list[Action]) -> bool:
    """Whether every object the remaining plan names is in the state's object list (a planner can only name those)."""
    names = {o.name for o in state.objects}
    return all(a.object in names and (a.target is None or a.target in names) for a in rest)


def _annotate(
    goal: Goal,
    plan: list[Action],
    groups: list[tuple[int, ...]],
    sources: dict[str, Optional[str]],
    metrics: dict[int, PlacementMetrics],
    goal_placements: list[tuple[int, str, str]],
) -> list[Subgoal]:
    subgoals = []
    filled: set[str] = set()  # targets that already received a goal placement
    for group in groups:
        last = plan[group[-1]]
        if last.op == "open":
            ctype, tightness = classify("open", None)
            subgoals.append(Subgoal(kind="open", purpose=PURPOSE_OF["open"], constraint_type=ctype,
                                    tightness=tightness, object=last.object, actions=group))
            continue
        m = metrics[group[-1]]
        source = sources.get(last.object)
        kind = placement_kind(goal, last.object, source, last.target)
        ctype, tightness = classify("place", m)
        region = m.cleared_region if kind == "obstacle_clearing" else last.target
        subgoals.append(
            Subgoal(
                kind="place", placement=kind, purpose=PURPOSE_OF[kind], constraint_type=ctype, tightness=tightness,
                object=last.object, target=last.target, source=source, actions=group, metrics=m,
                remaining_goal_objects=tuple(o for j, o, tg in goal_placements if j > group[-1] and tg == region),
                first_into_target=kind == "goal_placement" and last.target not in filled,
            )
        )
        if kind == "goal_placement":
            filled.add(last.target)
    return subgoals
