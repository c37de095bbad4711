"""The offline evaluation: a checkpoint's first action on held-out examples, executed in the simulator.

The closed loop (``python -m sim_harness eval``) runs the planner, executes only its first action and asks again, so
an episode succeeds when every first action along it is right. This measures exactly that unit on a dataset of
reference examples, in minutes instead of hours: for each example the planner gets the observation the harness
recorded (image, object list, facts, goal), writes its trace as it would in the loop, and its first action is
executed from the example's own simulator state (the instance drawn again and the demonstration replayed to the
example's start).

Figures (one JSON object; ``per_example`` rows optionally to a file):
- ``first_action_valid``: the first action executes in the simulator (any valid action counts);
- ``op_object_accuracy``: the first action's op, object and target are the expert's;
- ``first_action_correct``: both, i.e. the expert's next subgoal action and it executes;
- ``first_action_progress``: the action executes and loses nothing: from the state it leaves the expert still
  reaches the goal in at least one action fewer than it needs from the example's state (another goal bowl picked
  first, a different free spot: a first action of a plan as short as the expert's). The unit of closed-loop success, which does not care
  which of several equally good actions a planner takes;
- ``place_success``: over examples whose expert first action is a ``place``, the planner places the same object on
  the same target and the place executes (the geometric part: the (u, v) point);
- ``parse_ok``: the response held at least one action and no invalid line;
- tokens per call (completion, visual-thought) and the share of trace steps with a visual thought.

    python -m training evaluate --checkpoint checkpoints/apivot-tiny --data data/dev/containment --limit 200
"""

from __future__ import annotations

import base64
import json
import random
import time
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable, Optional, Sequence

from PIL import Image

from apivot_client.models import Action, PlanRequest
from planner.grammar import format_action, parse_action_line

from .data import TrainingExample, load_examples

# The request fields the closed loop sends besides the observation (sim_harness/evaluation/planners.py).
DEFAULT_MAX_NEW_TOKENS = 1024


@dataclass
class ExampleOutcome:
    id: str
    family: str
    t: int
    expert_action: str
    expert_op: str
    constraint_type: str  # of the example's first subgoal
    predicted_action: Optional[str]
    parse_ok: bool
    valid: bool
    op_object_match: bool
    progress: bool  # executes, and the expert still finishes from there in one action fewer (see the module doc)
    reason: Optional[str]  # why the first action failed (the simulator's words), or why there was none
    completion_tokens: int
    visual_thoughts: int
    visual_thought_tokens: int
    trace_steps: int
    trace_steps_with_visual_thought: int
    planner_ms: float

    @property
    def correct(self) -> bool:
        return self.valid and self.op_object_match


@dataclass
class OfflineReport:
    checkpoint: str
    data: list[str]
    mode: str
    examples: int
    first_action_valid: float
    op_object_accuracy: float
    first_action_correct: float
    first_action_progress: float
    place_success: Optional[float]
    parse_ok: float
    completion_tokens: float
    visual_thought_tokens: float
    visual_thought_rate: Optional[float]
    ms_per_call: float
    wall_s: float
    by_op: dict = field(default_factory=dict)  # expert op -> first_action_progress, first_action_correct, n
    by_family: dict = field(default_factory=dict)
    failure_reasons: dict = field(default_factory=dict)  # the commonest, counted

    def to_json(self) -> str:
        return json.dumps(asdict(self))


def _mean(values: Sequence[float]) -> float:
    return sum(values) / len(values) if values else float("nan")


def select(examples: Sequence[TrainingExample], limit: Optional[int], seed: int = 0) -> list[TrainingExample]:
    """``limit`` examples drawn without replacement by a seeded generator, in dataset order. (Evenly spaced indices
    would alias with the plans' pick/place rhythm: every second example of a sorting set is a pick.)"""
    if limit is None or limit >= len(examples):
        return list(examples)
    return [examples[i] for i in sorted(random.Random(seed).sample(range(len(examples)), limit))]


def same_subgoal_action(predicted: Action, expert: Action) -> bool:
    """Op, object and target agree; a place's point is judged by the simulator, not compared."""
    return (predicted.op, predicted.object, predicted.target) == (expert.op, expert.object, expert.target)


def _demonstration_plans(examples: Iterable[TrainingExample]) -> dict[tuple[Path, int], list[str]]:
    """The full demonstration plan of every instance the examples come from, by (dataset folder, instance index)."""
    from sim_harness.datagen.dataset import read_demonstrations
    from sim_harness.datagen.records import DemonstrationRecord

    plans: dict[tuple[Path, int], list[str]] = {}
    for root in {e.root for e in examples}:
        for line in read_demonstrations(root):
            if isinstance(line, DemonstrationRecord):
                plans[(root, line.index)] = line.plan
    return plans


class ExampleWorlds:
    """Simulator states of examples: each instance drawn once, its demonstration replayed up to the example's t."""

    def __init__(self, examples: Sequence[TrainingExample]):
        self.plans = _demonstration_plans(examples)
        self._env = None
        self._key: Optional[tuple[Path, int]] = None
        self._t = 0

    def at(self, example: TrainingExample):
        """The env in the example's state (the same env object is reused while examples stay on one instance)."""
        from sim_harness.env import KitchenEnv
        from sim_harness.suites import make_instance

        record = example.record
        key = (example.root, record.index)
        if key != self._key or self._t > record.t:
            self.close()
            instance = record.index if record.instance is None else record.instance
            self._env = KitchenEnv(make_instance(record.suite, instance, record.seed), image_size=64)
            self._key, self._t = key, 0
        plan = self.plans[key]
        while self._t < record.t:
            action = parse_action_line(plan[self._t], [o for o in self._env.names])
            result = self._env.step(action)
            if not result.ok:
                raise RuntimeError(f"{record.id}: the demonstration does not replay ({plan[self._t]}: {result.reason})")
            self._t += 1
        return self._env

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None
            self._key = None


def request_for(example: TrainingExample, *, mode: str, max_new_tokens: int, image_b64: str = "-") -> PlanRequest:
    """The request the closed loop sends for this observation (greedy, as the harness's default)."""
    record = example.record
    return PlanRequest(
        goal=record.goal,
        image=image_b64,
        objects=record.objects,
        constraints=record.constraints,
        n_arms=record.n_arms,
        mode=mode,
        max_new_tokens=max_new_tokens,
        temperature=0.0,
        seed=0,
    )


def evaluate_example(planner, example: TrainingExample, worlds: ExampleWorlds, *, mode: str,
                     max_new_tokens: int = DEFAULT_MAX_NEW_TOKENS) -> ExampleOutcome:
    record = example.record
    names = [o.name for o in record.objects]
    expert = parse_action_line(record.plan[0], names)
    with Image.open(example.image_path) as image:
        image = image.convert("RGB")
    request = request_for(example, mode=mode, max_new_tokens=max_new_tokens,
                          image_b64=base64.b64encode(example.image_path.read_bytes()).decode("ascii"))
    started = time.perf_counter()
    result = planner.plan(request, image)
    planner_ms = (time.perf_counter() - started) * 1e3
    predicted = result.actions[0] if result.actions else None
    valid, progress, reason = False, False, None
    if predicted is None:
        reason = "no action" if not result.invalid_actions else f"invalid: {result.invalid_actions[0].reason}"
    else:
        env = worlds.at(example)
        remaining = expert_plan_length(env)
        with env.snapshot():
            step = env.step(predicted)
            valid, reason = step.ok, step.reason
            progress = valid and expert_plan_length(env) <= remaining - 1
    usage = result.usage
    return ExampleOutcome(
        id=record.id,
        family=record.family,
        t=record.t,
        expert_action=record.plan[0],
        expert_op=expert.op,
        constraint_type=record.steps[0].constraint_type if record.steps else "none",
        predicted_action=format_action(predicted) if predicted is not None else None,
        parse_ok=bool(result.actions) and not result.invalid_actions,
        valid=valid,
        op_object_match=predicted is not None and same_subgoal_action(predicted, expert),
        progress=progress,
        reason=None if valid else reason,
        completion_tokens=usage.completion_tokens,
        visual_thoughts=usage.visual_thoughts,
        visual_thought_tokens=usage.visual_thought_tokens,
        trace_steps=len(result.steps),
        trace_steps_with_visual_thought=sum(1 for s in result.steps if s.visual_thought),
        planner_ms=planner_ms,
    )


def expert_plan_length(env) -> float:
    """Actions the expert needs from the env's state (inf when it finds no plan); the env is left as it was."""
    from sim_harness.expert import ExpertPlanner, NoPlanFound

    try:
        return len(ExpertPlanner().plan(env))
    except NoPlanFound:
        return float("inf")


def _rate(outcomes: Sequence[ExampleOutcome], pick) -> float:
    return _mean([1.0 if pick(o) else 0.0 for o in outcomes])


def _breakdown(outcomes: Sequence[ExampleOutcome], key) -> dict:
    groups: dict[str, list[ExampleOutcome]] = defaultdict(list)
    for o in outcomes:
        groups[key(o)].append(o)
    return {k: {"first_action_progress": round(_rate(v, lambda o: o.progress), 4),
                "first_action_correct": round(_rate(v, lambda o: o.correct), 4), "n": len(v)}
            for k, v in sorted(groups.items())}


def _reason_kind(reason: str) -> str:
    """A failure reason without its object names and numbers, so like failures count together."""
    import re

    return re.sub(r"\b[a-z]+_\d+\b", "X", re.sub(r"-?\d+(\.\d+)?", "N", reason))


def summarize(outcomes: Sequence[ExampleOutcome], *, checkpoint: str, data: Sequence[str], mode: str,
              wall_s: float) -> OfflineReport:
    places = [o for o in outcomes if o.expert_op == "place"]
    steps = sum(o.trace_steps for o in outcomes)
    reasons: dict[str, int] = defaultdict(int)
    for o in outcomes:
        if not o.progress:
            reasons[_reason_kind(o.reason) if o.reason else "valid, but loses progress"] += 1
    return OfflineReport(
        checkpoint=checkpoint,
        data=list(data),
        mode=mode,
        examples=len(outcomes),
        first_action_valid=round(_rate(outcomes, lambda o: o.valid), 4),
        op_object_accuracy=round(_rate(outcomes, lambda o: o.op_object_match), 4),
        first_action_correct=round(_rate(outcomes, lambda o: o.correct), 4),
        first_action_progress=round(_rate(outcomes, lambda o: o.progress), 4),
        place_success=round(_rate(places, lambda o: o.correct), 4) if places else None,
        parse_ok=round(_rate(outcomes, lambda o: o.parse_ok), 4),
        completion_tokens=round(_mean([o.completion_tokens for o in outcomes]), 1),
        visual_thought_tokens=round(_mean([o.visual_thought_tokens for o in outcomes]), 1),
        visual_thought_rate=round(sum(o.trace_steps_with_visual_thought for o in outcomes) / steps, 4) if steps else None,
        ms_per_call=round(_mean([o.planner_ms for o in outcomes]), 1),
        wall_s=round(wall_s, 1),
        by_op=_breakdown(outcomes, lambda o: o.expert_op),
        by_family=_breakdown(outcomes, lambda o: o.family),
        failure_reasons=dict(sorted(reasons.items(), key=lambda kv: -kv[1])[:8]),
    )


def evaluate(planner, examples: Sequence[TrainingExample], *, checkpoint: str, data: Sequence[str], mode: str,
             max_new_tokens: int = DEFAULT_MAX_NEW_TOKENS, per_example: Optional[Path] = None,
             progress: bool = True) -> OfflineReport:
    """Evaluate ``planner`` (any ``planner.interface.Planner``) on ``examples``; rows to ``per_example`` (JSONL)."""
    from tqdm.auto import tqdm

    started = time.perf_counter()
    worlds = ExampleWorlds(examples)
    outcomes = []
    rows = per_example.open("w") if per_example is not None else None
    try:
        for example in tqdm(examples, desc="offline evaluation", disable=not progress, dynamic_ncols=True):
            outcome = evaluate_example(planner, example, worlds, mode=mode, max_new_tokens=max_new_tokens)
            outcomes.append(outcome)
            if rows is not None:
                rows.write(json.dumps(asdict(outcome)) + "\n")
    finally:
        worlds.close()
        if rows is not None:
            rows.close()
    return summarize(outcomes, checkpoint=checkpoint, data=data, mode=mode, wall_s=time.perf_counter() - started)


def load_dataset_examples(folders: Sequence[str | Path]) -> list[TrainingExample]:
    """Examples of any variant: the planner is prompted in its own style, so the dataset's style does not matter."""
    from .data import EXAMPLES, DataError

    out: list[TrainingExample] = []
    for folder in map(Path, folders):
        path = folder / EXAMPLES
        try:
            with path.open() as fh:
                first = json.loads(fh.readline())
        except (OSError, json.JSONDecodeError) as exc:
            raise DataError(f"{folder}: not a finished dataset folder ({type(exc).__name__}: {exc})") from exc
        if first.get("kind") == "perception":  # scene descriptions carry no prompt style or K
            out += load_examples([folder], prompt_style="text", k=0)
        else:
            out += load_examples([folder], prompt_style=first["style"], k=int(first["k"]))
    return out
