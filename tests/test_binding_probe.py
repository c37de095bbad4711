"""The binding probe (python -m training binding): which of the scene's names the checkpoint puts first where the
reference trace names the held object. Its parts on constructed facts and log-probabilities, and the command end to
end on the tiny Qwen3-VL checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from training.binding import first_name_position, goal_names, held_object, movable_names, rank_names

from test_training_common import run_cli, training_data  # noqa: F401 (fixture)

FACTS = ["minifridge_1 door is open", "jar_1 is inside minifridge_1", "bowl_1 is on counter_1", "bowl_2 is held",
         "bowl_3 is on counter_1"]
SHIPPED_TEXT_TINY = Path(__file__).resolve().parents[1] / "checkpoints" / "text-tiny"  # names are one token each
NAMES = ["counter_1", "minifridge_1", "jar_1", "bowl_1", "bowl_2", "bowl_3"]


def test_the_held_object_is_read_from_its_fact_and_none_when_the_hand_is_empty():
    assert held_object(FACTS) == "bowl_2"
    assert held_object(["bowl_2 is held", "bowl_3 is held"]) == "bowl_2"
    assert held_object([f for f in FACTS if "held" not in f]) is None
    assert held_object(["bowl_2 is heldout"]) is None


def test_movable_names_leave_out_counters_and_the_containers_facts_describe():
    assert movable_names(NAMES, FACTS) == ["jar_1", "bowl_1", "bowl_2", "bowl_3"]
    assert movable_names(["shelf_1", "bowl_1"], ["bowl_1 is on shelf_1"]) == ["bowl_1"]
    assert goal_names("Place bowl_1, bowl_2 and bowl_3 inside minifridge_1.") == {"bowl_1", "bowl_2", "bowl_3",
                                                                                  "minifridge_1"}


def test_the_first_name_is_found_from_the_start_position_on():
    ids = [7, 3, 9, 5, 3]
    assert first_name_position(ids, 0, {"a": 3, "b": 5}) == 1
    assert first_name_position(ids, 2, {"a": 3, "b": 5}) == 3
    assert first_name_position(ids, 2, {"c": 8}) is None


def test_names_rank_by_the_log_probability_of_their_token():
    log_probs = torch.log_softmax(torch.tensor([0.0, 2.0, 1.0, 3.0]), dim=-1)
    assert rank_names(log_probs, {"a": 0, "b": 1, "c": 2, "d": 3}) == ["d", "b", "c", "a"]
    assert rank_names(log_probs, {"a": 0, "c": 2}) == ["c", "a"]


@pytest.mark.slow  # about 15-20 s on 2 cores: a process that loads a checkpoint; make test stays under 10 min
def test_the_command_prints_one_report_over_the_examples_with_an_object_held(training_data, tmp_path):
    from training.binding import held_object as held
    from training.evaluate import load_dataset_examples

    n_held = sum(held(e.record.constraints) is not None for e in load_dataset_examples([training_data["text"]]))
    result = run_cli("training", "binding", "--checkpoint", str(SHIPPED_TEXT_TINY), "--data",
                     str(training_data["text"]), "--no-progress", check=False)
    if n_held == 0:
        assert result.returncode == 2 and "none of the examples has an object held" in result.stderr
        return
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["examples"] == n_held
    assert 0.0 <= report["held_top1"] <= 1.0 and 0.0 < report["p_held"] < 1.0
    assert 0.0 < report["chance"] <= report["chance_goal"] <= 1.0
    bad = run_cli("training", "binding", "--checkpoint", str(tmp_path), "--data", str(training_data["text"]),
                  check=False)
    assert bad.returncode == 2 and "not a model checkpoint" in bad.stderr


def test_a_tokenizer_that_splits_names_is_refused_with_the_example_named(tiny_checkpoint, training_data):
    result = run_cli("training", "binding", "--checkpoint", str(tiny_checkpoint), "--data",
                     str(training_data["text"]), "--no-progress", check=False)
    assert result.returncode == 2 and "splits an object name" in result.stderr and "containment-train" in result.stderr
