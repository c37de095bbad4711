"""The offline evaluation (python -m training evaluate): a planner's first action on dataset examples, executed from
each example's own simulator state. Checked on constructed answers whose outcome is known, and end to end through
the command with the tiny Qwen3-VL checkpoint."""

from __future__ import annotations

import json
from typing import Optional

import pytest
from PIL import Image

from apivot_client.models import PlannerInfo, PlanRequest, Usage
from planner.grammar import parse_output
from planner.interface import Planner, PlanResult
from training.evaluate import ExampleWorlds, evaluate, evaluate_example, load_dataset_examples, select

from test_training_common import run_cli, training_data  # noqa: F401 (fixture)


class FixedAnswerPlanner(Planner):
    """A planner whose output text is given (a stand-in for a model's answer): parsing, execution and scoring are
    the real ones, so the outcome of each answer is known in advance."""

    kind = "fixed"
    name = "fixed"

    def __init__(self, answer_for):
        self.answer_for = answer_for  # request -> answer lines

    def info(self) -> PlannerInfo:
        return PlannerInfo(name=self.name, kind=self.kind, checkpoint=self.name, hash="fixed")

    def plan(self, request: PlanRequest, image: Image.Image, *, deadline: Optional[float] = None,
             oracle_images=None) -> PlanResult:
        text = "Reasoning.\nAnswer:\n" + "\n".join(self.answer_for(request))
        parsed = parse_output(text, [o.name for o in request.objects], style="text")
        return PlanResult(trace=text, steps=parsed.steps, actions=parsed.actions,
                          invalid_actions=parsed.invalid_actions, finish_reason="stop",
                          usage=Usage(completion_tokens=len(text.split())))


@pytest.fixture(scope="module")
def examples(training_data):
    return load_dataset_examples([training_data["adaptive"]])


def test_the_experts_own_first_action_is_correct_everywhere(examples):
    by_goal = {e.record.goal + str(e.record.constraints): e.record.plan for e in examples}
    planner = FixedAnswerPlanner(lambda r: by_goal[r.goal + str(r.constraints)])
    report = evaluate(planner, examples, checkpoint="expert", data=["d"], mode="adaptive", progress=False)
    assert report.examples == len(examples) >= 3
    assert (report.first_action_valid, report.op_object_accuracy, report.first_action_correct) == (1.0, 1.0, 1.0)
    assert report.first_action_progress == 1.0
    assert report.parse_ok == 1.0 and report.failure_reasons == {}


def test_known_failures_are_scored_as_such(examples):
    place = next(e for e in examples if e.record.plan[0].startswith("place"))
    obj, target = place.record.plan[0][len("place("):].split(",")[:2]
    worlds = ExampleWorlds([place])
    cases = {
        "wrong point": [f"place({obj}, {target.strip()}, 500, 1000)"],  # the right subgoal, a point off the target
        "no action": ["not an action"],  # nothing parses
    }
    try:
        wrong = evaluate_example(FixedAnswerPlanner(lambda r: cases["wrong point"]), place, worlds, mode="adaptive")
        none = evaluate_example(FixedAnswerPlanner(lambda r: cases["no action"]), place, worlds, mode="adaptive")
        right = evaluate_example(FixedAnswerPlanner(lambda r: place.record.plan), place, worlds, mode="adaptive")
    finally:
        worlds.close()
    assert wrong.op_object_match and not wrong.valid and not wrong.correct and not wrong.progress and wrong.reason
    assert not none.parse_ok and not none.valid and none.reason.startswith("invalid")
    # The same example and state, only the answer differs; executions are undone, so it still succeeds after them.
    assert right.correct


def test_a_valid_action_that_is_not_the_experts_subgoal_is_not_correct(examples):
    pick = next(e for e in examples if e.record.plan[0].startswith("pick("))
    held = pick.record.plan[0]
    other = next(o.name for o in pick.record.objects if o.name.startswith("bowl_") and f"({o.name})" not in held)
    distractor = next(o.name for o in pick.record.objects if o.name.split("_")[0] in ("mug", "bottle", "jar", "can"))
    worlds = ExampleWorlds([pick])
    try:
        outcome = evaluate_example(FixedAnswerPlanner(lambda r: [f"pick({other})"]), pick, worlds, mode="adaptive")
        detour = evaluate_example(FixedAnswerPlanner(lambda r: [f"pick({distractor})"]), pick, worlds, mode="adaptive")
    finally:
        worlds.close()
    assert outcome.valid and not outcome.op_object_match and not outcome.correct
    # Another goal bowl first is as good as the expert's order: it makes progress; picking a distractor does not.
    assert outcome.progress
    assert detour.valid and not detour.progress


def test_select_draws_a_seeded_sample_in_order_without_aliasing():
    assert select(list(range(10)), None) == list(range(10))
    assert select(list(range(4)), 9) == [0, 1, 2, 3]
    picked = select(list(range(1000)), 100)
    assert picked == sorted(set(picked)) and len(picked) == 100 and picked == select(list(range(1000)), 100)
    assert 30 < sum(i % 2 for i in picked) < 70  # both parities: picks and places of a pick/place rhythm


def test_the_command_evaluates_a_checkpoint_and_prints_one_json_object(tiny_checkpoint, training_data, tmp_path):
    rows = tmp_path / "rows.jsonl"
    result = run_cli("training", "evaluate", "--checkpoint", str(tiny_checkpoint), "--data",
                     str(training_data["adaptive"]), "--limit", "2", "--max-new-tokens", "24", "--no-progress",
                     "--per-example", str(rows))
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["examples"] == 2 and 0.0 <= report["first_action_correct"] <= report["first_action_valid"] + 1e-9
    assert len(rows.read_text().splitlines()) == 2
    bad = run_cli("training", "evaluate", "--checkpoint", str(tiny_checkpoint), "--data", str(tmp_path),
                  check=False)
    assert bad.returncode == 2 and "examples.jsonl" in bad.stderr
