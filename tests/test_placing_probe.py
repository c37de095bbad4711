"""The place probe (python -m training placing): the digits of the first place's point, teacher-forced, against the
reference and against copying the target's listed point. Its parts on constructed traces, the digit positions on the
shipped tokenizer's real encoding, and the command end to end on the shipped text-tiny."""

from __future__ import annotations

import json
import math
import re
import statistics
from pathlib import Path

import pytest

from training.placing import (
    MARGIN,
    REACH,
    PlaceReading,
    digit_positions,
    first_place,
    leading_digit_agrees,
    summarize,
)

from test_training_common import run_cli, training_data  # noqa: F401 (fixture)

SHIPPED_TEXT_TINY = Path(__file__).resolve().parents[1] / "checkpoints" / "text-tiny"
APIVOT_TRACE = ("<think>Step 1: bowl_2 is in my hand; place(bowl_9, x_1, 1, 2) is not an action here.</think>"
                "<answer>\nplace(bowl_2, minifridge_1, 851, 61)\npick(bowl_3)\n</answer>")
TEXT_TRACE = "Step 1: I open it.\nAnswer:\nopen(minifridge_1)\nplace(bowl_2, minifridge_1, 851, 611)"


def test_the_first_answer_action_is_read_when_it_is_a_place_and_never_from_the_reasoning():
    place = first_place(APIVOT_TRACE, APIVOT_TRACE.index("<answer>"))
    assert place is not None and place.target == "minifridge_1"
    assert APIVOT_TRACE[slice(*place.u)] == "851" and APIVOT_TRACE[slice(*place.v)] == "61"
    assert first_place(TEXT_TRACE, TEXT_TRACE.index("Answer:")) is None  # its first action is an open
    assert first_place(APIVOT_TRACE, -1) is None  # no answer section
    assert first_place("<answer>\nplace(bowl_2, box_1, 5, 6)\n</answer>", 0).target == "box_1"  # at the very start


def test_digit_positions_need_one_token_a_digit():
    offsets = [(0, 6), (6, 7), (7, 8), (8, 9), (9, 10), (10, 12)]  # "place(" "8" "5" "1" "," "61"
    assert digit_positions(offsets, (6, 9)) == [1, 2, 3]
    with pytest.raises(ValueError, match="merges the digits"):
        digit_positions(offsets, (10, 12))


def test_leading_digits_compare_the_hundred_unit_cell():
    assert leading_digit_agrees(851, 899) and leading_digit_agrees(5, 99)
    assert not leading_digit_agrees(899, 900) and not leading_digit_agrees(219, 819)


def test_the_report_scores_constructed_readings_against_the_reference_and_the_listed_point():
    listed = (500.0, 500.0)
    readings = [
        PlaceReading(predicted=(536, 500), reference=(500, 500), listed=listed),  # exactly MARGIN away, same cell
        PlaceReading(predicted=(628, 500), reference=(500, 500), listed=listed),  # exactly REACH from its target
        PlaceReading(predicted=(100, 500), reference=(600, 500), listed=listed),  # the other side, far off
        PlaceReading(predicted=(599, 537), reference=(600, 537), listed=listed),  # 1 unit off, but in the next cell
    ]
    report = summarize(readings, checkpoint="c")
    assert report.checkpoint == "c" and report.examples == 4
    assert report.within_margin == 0.5 and report.off_target == 0.25
    assert report.error_median == pytest.approx((36 + 128) / 2)
    assert (report.u_lead_top1, report.v_lead_top1, report.lead_top1) == (0.25, 1.0, 0.25)
    assert report.copy_error_median == pytest.approx((0 + 100) / 2)
    assert report.copy_within_margin == 0.5 and report.copy_lead_top1 == 0.5
    assert json.loads(report.to_json())["off_target"] == 0.25
    edge = summarize([PlaceReading(predicted=(0, 0), reference=(536, 500), listed=listed)], checkpoint="c")
    assert edge.copy_within_margin == 1.0 and edge.within_margin == 0.0 and edge.off_target == 1.0


def _first_places(folder: Path) -> list[tuple[list[int], list[float]]]:
    """(reference point, target's listed point) of every example with an object held whose answer begins with a
    place, read with a regex of the test's own."""
    out = []
    for line in (folder / "examples.jsonl").read_text().splitlines():
        ex = json.loads(line)
        if not any(c.endswith(" is held") for c in ex["constraints"]):
            continue
        answer = ex["trace"][ex["trace"].index("Answer:"):]
        first = re.search(r"(open|pick|place)\((\w+)(?:, (\w+), (\d+), (\d+))?\)", answer)
        if first.group(1) == "place":
            listed = next(o["point"] for o in ex["objects"] if o["name"] == first.group(3))
            out.append(([int(first.group(4)), int(first.group(5))], listed))
    return out


def test_the_positions_are_those_of_the_reference_digits_in_the_encoded_example(training_data):
    from planner.registry import load_planner
    from training.collator import Collator
    from training.evaluate import load_dataset_examples
    from training.placing import place_digits

    bundle = load_planner(SHIPPED_TEXT_TINY).bundle
    collator = Collator.of(bundle)
    checked = 0
    for example in load_dataset_examples([training_data["text"]]):
        encoded = collator.encode(example)
        found = place_digits(collator, example, encoded)
        if found is None:
            continue
        place, positions = found
        for span, at in zip((place.u, place.v), positions):
            digits = "".join(collator.tokenizer.decode([encoded.input_ids[p]]) for p in at)
            assert digits == example.record.trace[slice(*span)]
            assert all(p >= encoded.prompt_length for p in at)
        checked += 1
    assert checked == sum(1 for e in load_dataset_examples([training_data["text"]])
                          if first_place(e.record.trace, e.record.trace.find("Answer:")) is not None)


@pytest.mark.slow  # about 15-20 s on 2 cores: a process that loads a checkpoint; make test stays under 10 min
def test_the_command_reports_the_model_against_copying_the_listed_point(training_data, tmp_path):
    places = _first_places(training_data["text"])
    result = run_cli("training", "placing", "--checkpoint", str(SHIPPED_TEXT_TINY), "--data",
                     str(training_data["text"]), "--no-progress", check=False)
    assert places, "the fixture's demonstration has a mid-episode state with an object held"
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["examples"] == len(places)
    copy_errors = [math.dist(listed, ref) for ref, listed in places]
    assert report["copy_error_median"] == pytest.approx(statistics.median(copy_errors))
    assert report["copy_within_margin"] == pytest.approx(sum(e <= MARGIN for e in copy_errors) / len(places))
    assert report["copy_lead_top1"] == pytest.approx(sum(
        leading_digit_agrees(listed[0], ref[0]) and leading_digit_agrees(listed[1], ref[1]) for ref, listed in places
    ) / len(places))
    assert 0.0 <= report["lead_top1"] <= min(report["u_lead_top1"], report["v_lead_top1"]) <= 1.0
    assert report["error_median"] >= 0.0 and 0.0 <= report["within_margin"] <= 1.0
    assert 0.0 <= report["off_target"] <= 1.0 and REACH > MARGIN
    bad = run_cli("training", "placing", "--checkpoint", str(tmp_path), "--data", str(training_data["text"]),
                  check=False)
    assert bad.returncode == 2 and "not a model checkpoint" in bad.stderr
