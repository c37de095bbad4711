"""``datagen relabel`` (DAgger) against the real harness: the states a run's planner reached, rebuilt from the actions
that executed, each labelled by the expert from there; the records replay (the offline evaluation rebuilds the same
state), a failed action adds no state, a solved episode's goal state is left out, an interrupted folder resumes to
the same set, and bad input is refused with what is wrong."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from apivot_client.models import Action
from planner.grammar import format_action, parse_action_line
from sim_harness.datagen.dataset import DEMONSTRATIONS, EXAMPLES, STATS, DatasetError, read_demonstrations
from sim_harness.datagen.records import DemonstrationRecord, ExampleRecord, SkippedRecord
from sim_harness.datagen.relabel import reached_states, relabel
from sim_harness.env import KitchenEnv
from sim_harness.evaluation.records import EpisodeRecord, StepRecord, StepResultRecord
from sim_harness.expert import ExpertPlanner
from sim_harness.suites import make_instance
from training.data import load_examples
from training.evaluate import ExampleWorlds

SUITE = "containment/train"
SIZE = 64


def _episode(index: int, success: bool, n_steps: int) -> EpisodeRecord:
    return EpisodeRecord(index=index, episode_id=f"e{index}", suite=SUITE, family="containment", split="train", seed=0,
                         planner_seed=0, success=success, steps=n_steps, planner_calls=n_steps, failed_steps=0,
                         invalid_responses=0, max_steps=20)


def _step(index: int, step: int, action: str, ok: bool) -> StepRecord:
    return StepRecord(episode=index, episode_id=f"e{index}", step=step, executed_action=action,
                      result=StepResultRecord(ok=ok, reason=None if ok else "it did not land"))


def _write_run(folder: Path, episodes: list[EpisodeRecord], steps: list[StepRecord]) -> Path:
    folder.mkdir(parents=True)
    (folder / "episodes.jsonl").write_text("".join(e.model_dump_json() + "\n" for e in episodes))
    (folder / "steps.jsonl").write_text("".join(s.model_dump_json() + "\n" for s in steps))
    return folder


def _expert_plan(index: int) -> list[Action]:
    with KitchenEnv(make_instance(SUITE, index, 0), image_size=SIZE) as env:
        return ExpertPlanner().plan(env)


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """One episode: the expert's first three actions (its own place points, not the widened ones the datasets use),
    with a failed place between the second and the third."""
    lines = [format_action(a) for a in _expert_plan(0)[:3]]
    steps = [_step(0, 0, lines[0], True), _step(0, 1, lines[1], True),
             _step(0, 2, "place(bowl_1, counter_1, 1, 1)", False), _step(0, 3, lines[2], True)]
    return _write_run(tmp_path_factory.mktemp("relabel") / "run", [_episode(0, False, 4)], steps)


@pytest.fixture(scope="module")
def relabelled(run, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("relabel") / "data"
    relabel(run, out, workers=1, image_size=SIZE, progress=False)
    return out


def test_the_reached_states_are_those_after_each_executed_action_but_a_solved_goal(run, tmp_path):
    lines = [format_action(a) for a in _expert_plan(0)[:3]]
    assert [t.executed for t in reached_states(run, image_size=SIZE, out=tmp_path)] == [
        tuple(lines[:1]), tuple(lines[:2]), tuple(lines[:3])]  # the failed place adds no state
    plan = [format_action(a) for a in _expert_plan(1)]
    steps = [_step(1, i, line, True) for i, line in enumerate(plan)]
    solved = _write_run(tmp_path / "solved", [_episode(1, True, len(plan)), _episode(0, False, 4)],
                        steps + [_step(0, 0, lines[0], True)])
    tasks = reached_states(solved, image_size=SIZE, out=tmp_path)
    assert [t.executed for t in tasks] == [(lines[0],)] + [tuple(plan[:k]) for k in range(1, len(plan))]
    assert [t.instance for t in tasks] == [0] + [1] * (len(plan) - 1)  # episodes in index order, the goal left out
    assert [t.index for t in tasks] == list(range(len(tasks)))
    assert [t.instance for t in reached_states(solved, image_size=SIZE, out=tmp_path, episodes=1)] == [0]


def test_states_the_source_dataset_shows_are_left_out(run, tmp_path):
    """The run's planner did what the expert did (its own points, unwidened): a source whose demonstration of
    instance 0 is that plan shows every state the run reached, so none is left to relabel."""
    from sim_harness.datagen.dataset import DATAGEN_JSON
    from sim_harness.datagen.generate import GenerationConfig, generate

    source = tmp_path / "source"
    generate(GenerationConfig(suite=SUITE, n=1, seed=0, workers=1, image_size=SIZE, widen=False), source,
             progress=False)
    assert len(reached_states(run, image_size=SIZE, out=tmp_path)) == 3
    assert reached_states(run, image_size=SIZE, out=tmp_path, source=source) == []
    lines = [format_action(a) for a in _expert_plan(0)[:3]]
    nudged = lines[2][: lines[2].rindex(",")] + ", 1)"  # the third action's place elsewhere: a state no demo shows
    steps = [_step(0, 0, lines[0], True), _step(0, 1, lines[1], True), _step(0, 2, nudged, True)]
    new = _write_run(tmp_path / "new", [_episode(0, False, 3)], steps)
    assert [t.executed for t in reached_states(new, image_size=SIZE, out=tmp_path, source=source)] == [
        (*lines[:2], nudged)]
    # A relabelled source names its instance: the states it shows are that instance's, whatever its index.
    demo = json.loads((source / DEMONSTRATIONS).read_text())
    (source / DEMONSTRATIONS).write_text(json.dumps({**demo, "index": 7, "instance": 0}) + "\n")
    assert reached_states(run, image_size=SIZE, out=tmp_path, source=source) == []
    settings = json.loads((source / DATAGEN_JSON).read_text())
    (source / DATAGEN_JSON).write_text(json.dumps({**settings, "seed": 1}))
    with pytest.raises(DatasetError, match="give the dataset of the run's suite and seed"):
        reached_states(run, image_size=SIZE, out=tmp_path, source=source)


def test_each_record_is_the_planners_actions_then_the_experts_and_its_example_starts_after_them(run, relabelled):
    tasks = reached_states(run, image_size=SIZE, out=relabelled)
    lines = read_demonstrations(relabelled)
    assert [line.index for line in lines] == [t.index for t in tasks]
    demos = [line for line in lines if isinstance(line, DemonstrationRecord)]
    assert len(demos) == len(tasks), [line.reason for line in lines if isinstance(line, SkippedRecord)]
    for task, demo in zip(tasks, demos):
        k = len(task.executed)
        assert demo.instance == task.instance and demo.starts == [k]
        assert demo.plan[:k] == list(task.executed)
        assert len(demo.plan) > k  # the expert's widened plan from the reached state
    examples = [ExampleRecord.model_validate_json(x) for x in (relabelled / EXAMPLES).read_text().splitlines()]
    assert [(e.index, e.instance, e.t) for e in examples] == [(d.index, d.instance, d.starts[0]) for d in demos]
    assert len({e.id for e in examples}) == len(examples)
    assert json.loads((relabelled / STATS).read_text())["n_examples"] == len(examples)


def test_the_example_is_the_state_the_planner_reached_and_the_offline_evaluation_rebuilds_it(run, relabelled):
    """The record's prompt lists where the planner's own place put the bowl (not the widened spot the expert would
    have used), and ExampleWorlds, replaying the record from its instance, stands in that state."""
    examples = load_examples([relabelled], prompt_style="apivot", k=16)
    worlds = ExampleWorlds(examples)
    try:
        for example in examples:
            record = example.record
            with KitchenEnv(make_instance(SUITE, record.instance, 0), image_size=SIZE) as env:
                for line in record_plan(relabelled, record.index)[: record.t]:
                    assert env.step(parse_action_line(line, env.names)).ok
                expected = {o.name: o.point for o in env.observe().objects}
            got = {o.name: o.point for o in record.objects}
            assert got.keys() == expected.keys()
            for name, point in got.items():
                assert point == pytest.approx(expected[name], abs=1.0)
            rebuilt = worlds.at(example)
            assert {o.name: o.point for o in rebuilt.observe().objects}.keys() == got.keys()
    finally:
        worlds.close()


def record_plan(folder: Path, index: int) -> list[str]:
    return next(d.plan for d in read_demonstrations(folder) if d.index == index)


def test_an_interrupted_folder_resumes_to_the_same_set(run, relabelled, tmp_path):
    out = tmp_path / "data"
    shutil.copytree(relabelled, out)
    lines = (out / DEMONSTRATIONS).read_text().splitlines(keepends=True)
    (out / DEMONSTRATIONS).write_text(lines[0] + lines[1][:40])  # one record and a torn second
    (out / STATS).unlink()
    relabel(run, out, workers=1, image_size=SIZE, progress=False)
    assert (out / DEMONSTRATIONS).read_text() == (relabelled / DEMONSTRATIONS).read_text()
    assert (out / EXAMPLES).read_text() == (relabelled / EXAMPLES).read_text()


def test_bad_input_is_refused_with_what_is_wrong(run, relabelled, tmp_path):
    with pytest.raises(DatasetError, match="not a readable evaluation run folder"):
        relabel(tmp_path / "nothing", tmp_path / "out", workers=1, image_size=SIZE, progress=False)
    with pytest.raises(DatasetError, match="written from another run or with other settings"):
        relabel(run, relabelled, workers=1, image_size=SIZE * 2, progress=False)
    damaged = _write_run(tmp_path / "damaged", [_episode(0, False, 1), _episode(1, False, 1)], [])
    text = (damaged / "episodes.jsonl").read_text().splitlines()
    (damaged / "episodes.jsonl").write_text(text[0][:30] + "\n" + text[1] + "\n")
    with pytest.raises(DatasetError, match=r"damaged.*not a readable evaluation run folder \(.*line 1 is not JSON"):
        reached_states(damaged, image_size=SIZE, out=tmp_path)
    empty = _write_run(tmp_path / "empty", [], [])
    with pytest.raises(DatasetError, match="empty: the run has no finished episode"):
        reached_states(empty, image_size=SIZE, out=tmp_path)
    unsolved = _write_run(tmp_path / "idle", [_episode(0, False, 1)], [_step(0, 0, "pick(bowl_9)", False)])
    with pytest.raises(DatasetError, match="reached no state"):
        relabel(unsolved, tmp_path / "out2", workers=1, image_size=SIZE, progress=False)

    from sim_harness.cli import app

    result = CliRunner().invoke(app, ["datagen", "relabel", "--run", str(tmp_path / "nothing"), "--out",
                                      str(tmp_path / "out3"), "--no-progress"])
    assert result.exit_code == 2 and "not a readable evaluation run folder" in result.output
