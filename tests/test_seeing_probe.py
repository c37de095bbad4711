"""The seeing probe (python -m training seeing): the digits of each movable object's point in a scene description,
teacher-forced, against the blind guess of their mean. Its parts on constructed descriptions, the digit positions on
the shipped base's real encoding, and the command end to end on the shipped tiny-base."""

from __future__ import annotations

import json
import math
import statistics
from pathlib import Path

import pytest

from training.placing import MARGIN
from training.seeing import PointReading, movable_points, summarize

from test_training_common import run_cli, training_data  # noqa: F401 (fixture)

SHIPPED_BASE = Path(__file__).resolve().parents[1] / "checkpoints" / "tiny-base"
DESCRIPTION = ("counter_1: [492, 585]\nminifridge_1: [818, 522] (door open)\njar_1: [658, 511]\nbowl_1: [42, 7]\n"
               "braiser_1: [300, 400]\nminifridge_1 holds: jar_1\nbraiser_1 holds: zucchini_1\n"
               "bowl_1 fits inside minifridge_1 at [660, 483]")


def test_movable_points_leave_out_the_counter_doors_and_holders_and_never_read_the_fit_line():
    spans = movable_points(DESCRIPTION)
    assert [s.name for s in spans] == ["jar_1", "bowl_1"]
    assert [(DESCRIPTION[slice(*s.x)], DESCRIPTION[slice(*s.y)]) for s in spans] == [("658", "511"), ("42", "7")]
    assert movable_points("counter_1: [1, 2]\nminifridge_1: [3, 4] (door closed)") == []
    last = movable_points("box_1: [10, 20]")  # the last line, no newline after it
    assert [(s.name, s.x, s.y) for s in last] == [("box_1", (8, 10), (12, 14))]
    # a door two lines on belongs to that line's container, not to the object before it
    assert [s.name for s in movable_points("bowl_9: [1, 2]\ncabinet_1: [5, 6] (door closed)\nbox_1: [7, 8]")] == \
        ["bowl_9", "box_1"]


def test_the_report_scores_constructed_readings_against_their_mean():
    readings = [
        PointReading(predicted=(100, 150), reference=(100, 150)),  # exact
        PointReading(predicted=(336, 720), reference=(300, 720)),  # exactly MARGIN off, same cell
        PointReading(predicted=(150, 510), reference=(160, 560)),  # 51 off, same cell
        PointReading(predicted=(900, 100), reference=(540, 130)),  # far off, another cell
        PointReading(predicted=(280, 395), reference=(280, 395)),  # exact, and 21 from the mean
        PointReading(predicted=(310, 330), reference=(210, 330)),  # 100 off, the next cell; 75 from the mean, its cell
    ]
    report = summarize(readings, checkpoint="c", examples=4)
    assert (report.checkpoint, report.examples, report.objects) == ("c", 4, 6)
    assert report.error_median == pytest.approx((36 + math.dist((150, 510), (160, 560))) / 2)
    assert report.within_margin == pytest.approx(3 / 6) and report.lead_top1 == pytest.approx(4 / 6)
    mean = (265.0, 380.8333333333333)  # x and y apart: (100 + 300 + 160 + 540 + 280 + 210) / 6, ...
    blind = sorted(math.dist(mean, r.reference) for r in readings)
    assert report.blind_error_median == pytest.approx((blind[2] + blind[3]) / 2)
    assert report.blind_within_margin == pytest.approx(1 / 6) and report.blind_lead_top1 == pytest.approx(2 / 6)
    assert json.loads(report.to_json())["objects"] == 6
    assert MARGIN == 36
    # no kind given: each point is the only one of its kind, so the kind figures are the named ones
    assert (report.several_of_kind, report.kind_error_median, report.kind_within_margin) == \
        (0.0, report.error_median, report.within_margin)
    assert (report.blind_kind_error_median, report.blind_kind_within_margin) == \
        (report.blind_error_median, report.blind_within_margin)


def test_the_kind_figures_score_each_point_against_the_nearest_object_of_its_kind():
    bowls = ((100, 100), (500, 500), (900, 120))
    readings = [
        PointReading(predicted=(500, 510), reference=(100, 100), kind=bowls),  # on bowl 2, named bowl 1: 10 off
        PointReading(predicted=(130, 100), reference=(500, 500), kind=bowls),  # 30 from bowl 1
        PointReading(predicted=(700, 300), reference=(900, 120), kind=bowls),  # its own bowl is the nearest, 269 off
        PointReading(predicted=(300, 300), reference=(300, 340), kind=((300, 340),)),  # alone of its kind: 40 off
        PointReading(predicted=(610, 600), reference=(600, 600), kind=((600, 600), (200, 800))),  # one of two: 10
    ]
    report = summarize(readings, checkpoint="c", examples=2)
    assert report.several_of_kind == pytest.approx(4 / 5)
    assert report.kind_error_median == pytest.approx(30)
    assert report.kind_within_margin == pytest.approx(3 / 5)
    named = sorted(math.dist(r.predicted, r.reference) for r in readings)
    assert report.error_median == pytest.approx(named[2]) and report.within_margin == pytest.approx(1 / 5)
    mean = (480.0, 332.0)
    blind = sorted(min(math.dist(mean, q) for q in r.kind) for r in readings)
    assert report.blind_kind_error_median == pytest.approx(blind[2])
    assert report.blind_kind_within_margin == pytest.approx(sum(b <= MARGIN for b in blind) / 5)


@pytest.fixture(scope="module")
def perception_data(training_data, tmp_path_factory) -> Path:
    from sim_harness.datagen.perception import write_perception

    out = tmp_path_factory.mktemp("seeing") / "perception"
    write_perception(training_data["adaptive"].parent / "source", out)
    return out


def test_the_digits_read_are_those_of_the_reference_points_in_the_encoded_example(perception_data):
    from planner.registry import load_planner
    from training.collator import END_OF_TURN, Collator
    from training.evaluate import load_dataset_examples
    from training.placing import digit_positions

    bundle = load_planner(SHIPPED_BASE).bundle
    collator = Collator.of(bundle)
    checked = 0
    for example in load_dataset_examples([perception_data]):
        encoded = collator.encode(example)
        offsets = collator.tokenizer(example.record.answer + END_OF_TURN, add_special_tokens=False,
                                     return_offsets_mapping=True)["offset_mapping"]
        for span in movable_points(example.record.answer):
            for chars in (span.x, span.y):
                at = [encoded.prompt_length + i for i in digit_positions(offsets, chars)]
                assert "".join(collator.tokenizer.decode([encoded.input_ids[p]]) for p in at) == \
                    example.record.answer[slice(*chars)]
                checked += 1
    assert checked >= 6


@pytest.mark.slow  # about 15-20 s on 2 cores: a process that loads a checkpoint; make test stays under 10 min
def test_the_command_reports_the_base_against_the_blind_guess(perception_data, training_data, tmp_path):
    references = []
    examples = 0
    for line in (perception_data / "examples.jsonl").read_text().splitlines():
        answer = json.loads(line)["answer"]
        spans = movable_points(answer)
        examples += bool(spans)
        references += [(int(answer[slice(*s.x)]), int(answer[slice(*s.y)])) for s in spans]
    result = run_cli("training", "seeing", "--checkpoint", str(SHIPPED_BASE), "--data", str(perception_data),
                     "--no-progress", check=False)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert (report["examples"], report["objects"]) == (examples, len(references))
    mean = (statistics.fmean(r[0] for r in references), statistics.fmean(r[1] for r in references))
    assert report["blind_error_median"] == pytest.approx(statistics.median(math.dist(mean, r) for r in references))
    assert 0.0 <= report["within_margin"] <= 1.0 and report["error_median"] >= 0.0
    assert report["kind_error_median"] <= report["error_median"] and 0.0 < report["several_of_kind"] < 1.0
    not_perception = run_cli("training", "seeing", "--checkpoint", str(SHIPPED_BASE), "--data",
                             str(training_data["text"]), check=False)
    assert not_perception.returncode == 2 and "no perception example" in not_perception.stderr
    not_model = run_cli("training", "seeing", "--checkpoint", str(tmp_path), "--data", str(perception_data),
                        check=False)
    assert not_model.returncode == 2 and "not a model checkpoint" in not_model.stderr
