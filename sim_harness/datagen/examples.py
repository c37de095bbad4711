"""From a replayed demonstration to training examples: one per start state t (the remaining plan from t, since the
closed-loop planner is re-invoked after every action), each with a modality per step and a rendered trace."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

from apivot_client.models import Action, InvalidAction
from planner.grammar import PromptStyle, ReferenceStep, parse_action_line, parse_output, render_trace
from planner.prompts import listed_points, occupants_by_target, restatement

from .expand import StepView
from .records import DemonstrationRecord, ExampleRecord, ExampleStep, StateRecord
from .skeleton import Subgoal


@dataclass(frozen=True)
class ExampleSlice:
    """The part of a demonstration one example covers, before modalities are chosen."""

    demo: DemonstrationRecord
    t: int
    subgoals: tuple[Subgoal, ...]
    held: tuple[bool, ...]  # the step's object is already in hand at t (its pick lies before t)

    @property
    def id(self) -> str:
        return example_id(self.demo.suite, self.demo.seed, self.demo.index, self.t)

    @property
    def plan(self) -> list[str]:
        return self.demo.plan[self.t :]

    @property
    def start(self) -> StateRecord:
        """The state the example starts from: its observation and the prompt's object list."""
        return next(s for s in self.demo.states if s.t == self.t)


def example_id(suite: str, seed: int, index: int, t: int) -> str:
    return f"{suite.replace('/', '-')}-s{seed}-i{index:05d}-t{t:02d}"


def remaining_subgoals(subgoals: Sequence[Subgoal], t: int) -> tuple[tuple[Subgoal, ...], tuple[bool, ...]]:
    """The subgoals not yet achieved after t actions, and for each whether its object is already held."""
    rest = [s for s in subgoals if s.last_action >= t]
    return tuple(rest), tuple(s.actions[0] < t for s in rest)


def slices(demo: DemonstrationRecord, starts: Sequence[int]) -> list[ExampleSlice]:
    out = []
    for t in starts:
        subgoals, held = remaining_subgoals(demo.subgoals, t)
        out.append(ExampleSlice(demo, t, subgoals, held))
    return out


def step_actions(demo: DemonstrationRecord, subgoal: Subgoal, t: int) -> list[str]:
    return [demo.plan[i] for i in subgoal.actions if i >= t]


def build_example(
    piece: ExampleSlice, visual_thoughts: Sequence[bool], texts: Sequence[str], *, style: PromptStyle, k: int
) -> ExampleRecord:
    """The example record, its trace rendered by the planner's own grammar and checked by its own parser."""
    demo, t = piece.demo, piece.t
    states = {s.t: s for s in demo.states}
    start = piece.start
    steps = [
        ExampleStep(
            subgoal=s.kind,
            placement=s.placement,
            purpose=s.purpose,
            constraint_type=s.constraint_type,
            tightness=s.tightness,
            modality="visual_thought" if vt else "text",
            future_image=states[s.last_action + 1].image,
            object=s.object,
            target=s.target,
            actions=step_actions(demo, s, t),
            metrics=s.metrics,
        )
        for s, vt in zip(piece.subgoals, visual_thoughts)
    ]
    names = [o.name for o in start.objects]
    plan = [parse_line(line, names) for line in piece.plan]
    trace = render_trace(
        [ReferenceStep(text=text, visual_thought=vt) for text, vt in zip(texts, visual_thoughts)], plan, style=style, k=k
    )
    check_trace(trace, names, plan, visual_thoughts, style=style)
    return ExampleRecord(
        id=piece.id,
        suite=demo.suite,
        seed=demo.seed,
        index=demo.index,
        instance=demo.instance,
        t=t,
        family=demo.family,
        goal=demo.goal,
        objects=start.objects,
        constraints=start.constraints,
        n_arms=demo.n_arms,
        image=start.image,
        style=style,
        k=k,
        trace=trace,
        plan=piece.plan,
        steps=steps,
        occupancy_ratio=demo.occupancy_ratio,
        n_prerequisites=demo.n_prerequisites,
        sorting_regime=demo.sorting_regime,
    )


def parse_line(line: str, names: Sequence[str]) -> Action:
    parsed = parse_action_line(line, names)
    if isinstance(parsed, InvalidAction):
        raise ValueError(f"plan line {line!r} does not parse against the example's objects: {parsed.reason}")
    return parsed


class TraceCheckError(AssertionError):
    """A rendered trace the planner's parser does not read back as written: a bug, never a data condition."""


def check_trace(
    trace: str, names: Sequence[str], plan: Sequence[Action], visual_thoughts: Sequence[bool], *, style: PromptStyle
) -> None:
    parsed = parse_output(trace, names, style=style)
    if parsed.invalid_actions or parsed.actions != list(plan):
        raise TraceCheckError(f"the answer does not parse back to the plan: {parsed.invalid_actions}")
    if [s.visual_thought for s in parsed.steps] != list(visual_thoughts):
        raise TraceCheckError("the steps' visual thoughts do not parse back as written")


def restate_target_points(piece: ExampleSlice, texts: Sequence[str], *, occupants: bool = False) -> list[str]:
    """Each step's text with its target's listed point appended as the prompt's object list writes it
    (``Target minifridge_1: [219, 540].``), where the step has a target in the start state's object list; with
    ``occupants``, then what the start state's facts put in or on that target, with their listed points.

    Why: a place's point is the target's listed point or a spot near it, and the tiny planners do not learn to read
    it from the prompt (``training placing``); restated in the trace, the same name and bracket precede the digits
    as in the object list, so writing them is a copy of the tokens that followed the last time. The occupants are
    the start state's for every step, as the runtime has only the request to write them from: the closed loop
    re-plans after each action, so the first step's are the ones acted on."""
    start = piece.start
    points = listed_points(start.objects)  # the prompt's object list
    held = occupants_by_target(start.objects, start.constraints) if occupants else None
    out = []
    for subgoal, text in zip(piece.subgoals, texts):
        point = points.get(subgoal.target) if subgoal.target else None
        if point is None:
            out.append(text)
            continue
        target_holds = None if held is None else held.get(subgoal.target, [])
        out.append(f"{text} {restatement(subgoal.target, point, target_holds)}")
    return out


def step_views(piece: ExampleSlice, visual_thoughts: Sequence[bool]) -> list[StepView]:
    return [StepView(s, vt, held) for s, vt, held in zip(piece.subgoals, visual_thoughts, piece.held)]
