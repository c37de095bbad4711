"""The report over run folders: one row per label, one column group per suite, exact figures, the seed's plots."""

from __future__ import annotations

import json

import pytest
from PIL import Image
from typer.testing import CliRunner

from apivot_client.models import TraceStep, Usage
from sim_harness.cli import app, load_commands
from sim_harness.evaluation.records import EpisodeRecord, Manifest, StepRecord, StepResultRecord
from sim_harness.evaluation.runlog import RunFolder
from sim_harness.evaluation.stats import wilson_interval
from sim_harness.report import (ReportError, compare_runs, load_run, load_runs, progress_table, results_table,
                                write_report)

OPEN_STEP = "I open minifridge_1. The key constraint is an ordering dependency: the door must be open first."
TIGHT_STEP = "I place bowl_1 inside minifridge_1. The key constraint is spatial capacity: it needs half the free space."
LOOSE_STEP = "I place bowl_2 inside minifridge_1. No real constraint applies here, since there is room to spare."


def make_run(path, label, suite, outcomes, *, tokens=0, vt_steps=None, occupancy=None, kind="endpoint", seed=0,
             max_steps=6, indices=None):
    """A run folder whose episode i (or indices[i]) succeeded iff outcomes[i]; each episode made one planner call."""
    family, _, split = suite.partition("/")
    manifest = Manifest(kind=kind, label=label, config={"suite": suite, "seed": seed, "episodes": len(outcomes)},
                        created="t", updated="t")
    with RunFolder(path) as run:
        run.open(manifest, resume=False, result_keys=("suite",))
        for i, ok in zip(indices or range(len(outcomes)), outcomes):
            trace = vt_steps or []
            steps = [StepRecord(episode=i, episode_id=f"{suite}/{i}", step=0, response_id=f"r{i}",
                                returned_actions=["open(minifridge_1)"], executed_action="open(minifridge_1)",
                                trace_steps=trace, usage=Usage(completion_tokens=tokens))]
            run.append(EpisodeRecord(
                index=i, episode_id=f"{suite}/{i}", suite=suite, family=family, split=split, seed=seed, planner_seed=i,
                success=ok, steps=1, planner_calls=1, failed_steps=0 if ok else 1, invalid_responses=0,
                failure_reason=None if ok else "max_steps", max_steps=max_steps, completion_tokens=tokens,
                trace_steps=len(trace), trace_steps_with_visual_thought=sum(t.visual_thought for t in trace),
                occupancy_ratio=None if occupancy is None else occupancy[i],
            ), steps)
    return path


def test_one_table_row_per_label_and_one_column_group_per_suite(tmp_path):
    trace = [TraceStep(index=1, text=OPEN_STEP, visual_thought=False),
             TraceStep(index=2, text=TIGHT_STEP, visual_thought=True),
             TraceStep(index=3, text=LOOSE_STEP, visual_thought=False)]
    a = make_run(tmp_path / "a", "apivot (adaptive)", "containment/id", [True] * 7 + [False] * 3, tokens=250,
                 vt_steps=trace, occupancy=[0.1 * i for i in range(10)])
    b = make_run(tmp_path / "b", "apivot (adaptive)", "sorting/id", [True, False, False, False], tokens=150,
                 vt_steps=trace, occupancy=[0.2, 0.4, 0.6, 0.8])
    c = make_run(tmp_path / "c", "expert", "containment/id", [True] * 5, kind="expert", occupancy=[0.5] * 5)
    report = write_report([str(c), str(a), str(b)], tmp_path / "out", markdown_name="results.md")
    text = report.read_text()
    table = [line for line in text.splitlines() if line.startswith("| ")]
    header, expert_row, apivot_row = table[0], table[1], table[2]
    assert header.startswith("| Planner | Avg success | Contain ID: success (95 % CI) | Contain ID: tokens")
    assert header.index("Contain ID") < header.index("Sort ID")  # families in the seed's order
    lo, hi = wilson_interval(7, 10)
    assert f"0.700 [{lo:.3f}, {hi:.3f}] (n=10)" in apivot_row
    assert "| 0.475 |" in apivot_row  # (0.7 + 0.25) / 2 over the two suites it covers
    assert "| 250 |" in apivot_row and "| 150 |" in apivot_row
    assert "33.3%" in apivot_row  # one step in three carries a visual thought
    assert expert_row.startswith("| expert | — |")  # no sorting run: no average
    assert "1.000 [" in expert_row and "| — | — | — |" in expert_row
    for png in ("success_by_occupancy.png", "success_vs_tokens.png", "visual_thoughts_by_constraint.png"):
        with Image.open(tmp_path / "out" / png) as image:
            assert image.format == "PNG" and image.width > 300
        assert f"]({png})" in text
    # Fig. 7 table: each constraint type is a third of the steps; only the capacity step has a visual thought.
    constraint_row = next(line for line in table if line.startswith("| apivot (adaptive) | 42 |"))
    assert constraint_row.count("33.3%") == 3 and "(100% VT)" in constraint_row and "(0% VT)" in constraint_row


def test_labels_can_be_given_on_the_command_line_and_collisions_are_refused(tmp_path):
    a = make_run(tmp_path / "a", "random", "containment/id", [False, True])
    b = make_run(tmp_path / "b", "random", "containment/id", [False, False])
    with pytest.raises(ReportError, match="DIR=LABEL"):
        load_runs([str(a), str(b)])
    table = results_table(load_runs([str(a), f"{b}=random (seed 1)"]))
    assert "| random |" in table and "| random (seed 1) |" in table


def test_a_folder_that_is_not_a_run_is_a_clear_error(tmp_path):
    with pytest.raises(ReportError, match="not a run folder"):
        write_report([str(tmp_path)], tmp_path / "out")


def test_runs_without_traces_or_occupancy_still_report(tmp_path):
    a = make_run(tmp_path / "a", "expert", "storing_leftovers/id", [True, True, False], kind="expert")
    text = write_report([str(a)], tmp_path / "out").read_text()
    assert "no occupancy plot" in text and "visual_thoughts_by_constraint" not in text
    assert not (tmp_path / "out" / "visual_thoughts_by_constraint.png").exists()


def test_notes_follow_the_results_table_and_a_missing_file_is_named(tmp_path):
    a = make_run(tmp_path / "a", "expert", "containment/id", [True, False], kind="expert")
    notes = tmp_path / "notes.md"
    notes.write_text("The expert solves what it planned.\n")
    text = write_report([str(a)], tmp_path / "out", notes=notes).read_text()
    table_end = max(i for i, line in enumerate(text.splitlines()) if line.startswith("| expert"))
    assert text.splitlines()[table_end + 2] == "The expert solves what it planned."
    with pytest.raises(ReportError, match="no such file"):
        write_report([str(a)], tmp_path / "out", notes=tmp_path / "missing.md")


def test_occupancy_is_binned_per_family(tmp_path):
    from sim_harness.report import load_run, occupancy_bin_edges, plot_success_by_occupancy

    a = make_run(tmp_path / "a", "p", "containment/id", [True, False, True, False], occupancy=[0.1, 0.2, 0.3, 0.4])
    b = make_run(tmp_path / "b", "p", "storing_leftovers/id", [False, True, False, True],
                 occupancy=[0.6, 0.7, 0.8, 0.9])
    runs = [load_run(str(a)), load_run(str(b))]
    # each family gets its own quantile edges (pooled ones would put each family into bins of its own)
    assert occupancy_bin_edges(runs[:1], 2).tolist() == pytest.approx([0.1, 0.25, 0.4])
    assert occupancy_bin_edges(runs[1:], 2).tolist() == pytest.approx([0.6, 0.75, 0.9])
    assert plot_success_by_occupancy(runs, tmp_path / "occ.png", n_bins=2)
    one = tmp_path / "one.png"
    assert plot_success_by_occupancy(runs[:1], one, n_bins=2)
    assert Image.open(tmp_path / "occ.png").size[0] > 1.8 * Image.open(one).size[0]  # a panel per family


def _placing_run(path, episodes, *, record_places):
    """episodes: (n_goal_objects, [place lands?]); with record_places False the run looks like one written before
    episodes kept their places and their goal sizes (the report reads the places from its steps)."""
    manifest = Manifest(kind="endpoint", label="p", config={"suite": "containment/id", "seed": 0,
                                                            "episodes": len(episodes)}, created="t", updated="t")
    with RunFolder(path) as run:
        run.open(manifest, resume=False, result_keys=("suite",))
        for i, (n_goal, places) in enumerate(episodes):
            steps = [StepRecord(episode=i, episode_id=f"containment/id/{i}", step=0, response_id="r",
                                executed_action="pick(bowl_1)", result=StepResultRecord(ok=True))]
            steps += [StepRecord(episode=i, episode_id=f"containment/id/{i}", step=j + 1, response_id="r",
                                 executed_action="place(bowl_1, minifridge_1, 500, 500)",
                                 result=StepResultRecord(ok=ok)) for j, ok in enumerate(places)]
            success = sum(places) == n_goal
            run.append(EpisodeRecord(
                index=i, episode_id=f"containment/id/{i}", suite="containment/id", family="containment", split="id",
                seed=0, planner_seed=i, success=success, steps=len(steps), planner_calls=len(steps),
                failed_steps=places.count(False), invalid_responses=0,
                failure_reason=None if success else "repeated_failure", max_steps=12,
                n_goal_objects=n_goal if record_places else None, places=places if record_places else None,
            ), steps)
    return path


def test_where_episodes_stop_by_goal_size_and_place_order(tmp_path):
    episodes = [(1, [True]), (2, [True, False]), (2, [True, True]), (3, [False]), (3, [True, True, True]),
                (4, [True, True, True, True, True])]
    new = _placing_run(tmp_path / "new", episodes, record_places=True)
    old = _placing_run(tmp_path / "old", episodes, record_places=False)
    rows = progress_table(load_runs([f"{new}=new", f"{old}=old"])).splitlines()
    assert rows[0].split(" | ")[3:] == ["1 object", "2 objects", "3 objects", "4 objects", "1st place lands",
                                        "2nd place lands", "3rd place lands", "4th+ place lands |"]
    landing = ["5/6 (0.83)", "3/4 (0.75)", "2/2 (1.00)", "2/2 (1.00)"]  # the fourth column holds the 4th and 5th
    assert rows[2].split(" | ")[3:] == ["1/1 (1.00)", "1/2 (0.50)", "1/2 (0.50)", "0/1 (0.00)", *landing[:-1],
                                        landing[-1] + " |"]
    # Read back from the steps of a run that did not record them: the same places, no goal sizes.
    assert rows[3].split(" | ")[3:] == ["—"] * 4 + landing[:-1] + [landing[-1] + " |"]
    assert "## Where episodes stop" in write_report([str(new)], tmp_path / "out").read_text()


def test_two_runs_pair_by_instance_over_the_episodes_both_finished(tmp_path):
    T, F = True, False
    # Instances 0-5 in both; a's 6 and 7 have no partner (b stopped early) and must not count.
    a = load_run(str(make_run(tmp_path / "a", "apivot", "containment/id", [T, T, F, T, F, F, T, T])))
    b = load_run(str(make_run(tmp_path / "b", "text", "containment/id", [T, F, T, F, F, T])))
    result = compare_runs(a, b)
    assert (result.episodes, result.both, result.only_a, result.only_b, result.neither) == (6, 1, 2, 2, 1)
    row = result.as_dict()
    assert row["success_a"] == pytest.approx(3 / 6) and row["success_b"] == pytest.approx(3 / 6)
    assert row["difference"] == 0 and row["sign_test_p"] == 1.0
    assert (row["suite"], row["episodes"], result.suite) == ("containment/id", 6, "containment/id")
    # Pairing is by index, not by order in the file.
    shuffled = load_run(str(make_run(tmp_path / "c", "text", "containment/id", [T, F, F, T, F, T],
                                     indices=[5, 4, 3, 2, 1, 0])))
    again = compare_runs(a, shuffled)
    assert (again.both, again.only_a, again.only_b, again.neither) == (1, 2, 2, 1)
    lopsided = compare_runs(load_run(str(make_run(tmp_path / "d", "x", "sorting/id", [T] * 8))),
                            load_run(str(make_run(tmp_path / "e", "y", "sorting/id", [F] * 8))))
    assert lopsided.only_a == 8 and lopsided.p_value == pytest.approx(0.0078125)
    assert lopsided.as_dict()["difference"] == 1.0


@pytest.mark.parametrize("b_kwargs, message", [
    ({"suite": "sorting/id"}, "only runs of one suite pair up"),
    ({"seed": 1}, "their run seeds differ"),
    ({"max_steps": 9}, r"different step limits \(6 against 9\)"),
    ({"indices": [10, 11]}, "no finished episode of the same instance"),
])
def test_runs_that_do_not_pair_are_named(tmp_path, b_kwargs, message):
    a = load_run(str(make_run(tmp_path / "a", "apivot", "containment/id", [True, False])))
    suite = b_kwargs.pop("suite", "containment/id")
    b = load_run(str(make_run(tmp_path / "b", "text", suite, [False, True], **b_kwargs)))
    with pytest.raises(ReportError, match=message):
        compare_runs(a, b)


def test_compare_command_prints_the_pairing_as_json_on_its_last_line_and_names_a_bad_pair(tmp_path):
    load_commands()
    a = make_run(tmp_path / "a", "apivot", "containment/id", [True, True, False])
    b = make_run(tmp_path / "b", "text", "containment/id", [False, True, False])
    result = CliRunner().invoke(app, ["compare", str(a), f"{b}=text-tiny"])
    assert result.exit_code == 0, result.output
    row = json.loads(result.output.strip().splitlines()[-1])
    assert (row["a"], row["b"], row["only_a"], row["only_b"], row["both"], row["neither"]) == ("apivot", "text-tiny", 1, 0, 1, 1)
    other = make_run(tmp_path / "c", "text", "sorting/id", [True])
    bad = CliRunner().invoke(app, ["compare", str(a), str(other)])
    assert bad.exit_code == 2 and "only runs of one suite pair up" in bad.output
    missing = CliRunner().invoke(app, ["compare", str(a), str(tmp_path / "nothing")])
    assert missing.exit_code == 2 and "nothing" in missing.output
