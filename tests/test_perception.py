"""datagen perception: the scene description of a state (points, doors, contents, the held object's fit), in the
scene's order or each kind's objects left to right, and the command's refusal of an order it does not know."""

from __future__ import annotations

from apivot_client.models import SceneObject
from sim_harness.datagen.perception import describe, kind_of, left_to_right
from sim_harness.datagen.records import StateRecord

from test_training_common import run_cli, training_data  # noqa: F401 (fixture)


def _objects(*items) -> list[SceneObject]:
    return [SceneObject(name=n, point=p) for n, p in items]


STATE = StateRecord(
    t=2, image="images/i00000/t02.png",
    objects=_objects(("counter_1", (491.6, 585.4)), ("minifridge_1", (818.0, 522.0)), ("jar_1", (658.0, 511.0)),
                     ("bowl_1", (420.0, 662.0)), ("braiser_1", (300.0, 400.0)), ("box_1", (100.0, 100.0))),
    constraints=["minifridge_1 door is open", "jar_1 is inside minifridge_1", "zucchini_1 is inside braiser_1",
                 "bowl_1 is held", "box_1 is inside braiser_1", "cabinet_1 door is closed"],
)


def test_a_state_is_described_point_by_point_then_contents_then_the_held_objects_fit():
    assert describe(STATE, "place(bowl_1, minifridge_1, 660.4, 483)") == (
        "counter_1: [492, 585]\n"
        "minifridge_1: [818, 522] (door open)\n"
        "jar_1: [658, 511]\n"
        "bowl_1: [420, 662]\n"
        "braiser_1: [300, 400]\n"
        "box_1: [100, 100]\n"
        "braiser_1 holds: zucchini_1, box_1\n"  # containers sorted, contents in the facts' order
        "minifridge_1 holds: jar_1\n"
        "bowl_1 fits inside minifridge_1 at [660, 483]"
    )
    assert describe(STATE, "place(bowl_1, counter_1, 500, 600)").endswith("bowl_1 fits on counter_1 at [500, 600]")
    points_and_contents = describe(STATE, None)
    assert points_and_contents.endswith("minifridge_1 holds: jar_1")
    # no fit without a place of the held object next
    assert describe(STATE, "pick(jar_1)") == points_and_contents
    assert describe(STATE, "place(jar_1, counter_1, 500, 600)") == points_and_contents
    assert describe(STATE, "place(bowl_9, minifridge_1, 500, 600)") == points_and_contents  # not a valid action
    closed = StateRecord(t=0, image="i.png", objects=_objects(("minifridge_1", (818.0, 522.0))),
                         constraints=["minifridge_1 door is closed"])
    assert describe(closed, None) == "minifridge_1: [818, 522] (door closed)"


def test_left_to_right_lists_each_kinds_objects_by_x_where_the_kind_stood():
    objects = _objects(("counter_1", (492, 585)), ("bowl_1", (420, 662)), ("jar_1", (658, 511)),
                       ("bowl_2", (170, 536)), ("bowl_3", (299, 700)), ("box_1", (300, 100)), ("box_2", (300, 50)))
    # by x, not by y (bowl_3 is the lowest, bowl_2 the highest), and then by y for box_1 and box_2
    assert [o.name for o in left_to_right(objects)] == \
        ["counter_1", "bowl_2", "jar_1", "bowl_3", "bowl_1", "box_2", "box_1"]
    assert (kind_of("bowl_12"), kind_of("soup_can_1"), kind_of("counter")) == ("bowl", "soup_can", "counter")
    state = StateRecord(t=0, image="i.png", objects=objects, constraints=["bowl_3 is inside box_1"])
    scene, ordered = describe(state, None), describe(state, None, "left-to-right")
    assert scene.splitlines()[1] == "bowl_1: [420, 662]" and ordered.splitlines()[1] == "bowl_2: [170, 536]"
    assert sorted(scene.splitlines()) == sorted(ordered.splitlines())  # the same facts, reordered
    assert describe(state, None, "scene") == scene


def test_the_perception_command_writes_the_order_asked_and_names_a_wrong_one(training_data, tmp_path):
    import json

    src = training_data["adaptive"].parent / "source"
    result = run_cli("sim_harness", "datagen", "perception", "--src", str(src), "--out", str(tmp_path / "p"),
                     "--order", "diagonal", check=False)
    assert result.returncode == 2 and "order must be one of scene, left-to-right" in result.stderr
    assert not (tmp_path / "p" / "examples.jsonl").exists()
    run_cli("sim_harness", "datagen", "perception", "--src", str(src), "--out", str(tmp_path / "ltr"),
            "--order", "left-to-right")
    assert json.loads((tmp_path / "ltr" / "stats.json").read_text())["order"] == "left-to-right"
    assert json.loads((tmp_path / "ltr" / "datagen.json").read_text())["order"] == "left-to-right"
