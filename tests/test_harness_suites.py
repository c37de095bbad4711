"""Suites: determinism, counts, disjoint splits, serialisation (instances drawn through the real expert)."""

from __future__ import annotations

import json

import pytest

from apivot_client.task_language import category, parse_goal
from sim_harness.env import KitchenEnv
from sim_harness.suites import SUITES, SuiteError, TaskInstance, make_instance


def test_same_suite_index_seed_gives_the_same_instance_and_image_bytes():
    a, b = make_instance("sorting/id", 3, 0), make_instance("sorting/id", 3, 0)
    assert a.to_dict() == b.to_dict()
    with KitchenEnv(a) as env_a, KitchenEnv(b) as env_b:
        obs_a, obs_b = env_a.observe(), env_b.observe()
        assert obs_a.png() == obs_b.png()
        assert obs_a.depth.tobytes() == obs_b.depth.tobytes()
        assert obs_a.objects == obs_b.objects and obs_a.constraints == obs_b.constraints
    assert make_instance("sorting/id", 4, 0).to_dict() != a.to_dict()
    assert make_instance("sorting/id", 3, 1).to_dict() != a.to_dict()


def test_splits_draw_from_different_seeds():
    train, held_out = make_instance("containment/train", 0, 0), make_instance("containment/id", 0, 0)
    assert train.scene_seed != held_out.scene_seed
    assert train.scene.to_dict() != held_out.scene.to_dict()


@pytest.mark.parametrize("suite", sorted(SUITES))
def test_instances_follow_their_suite(suite):
    cfg = SUITES[suite]
    for index in range(2):
        inst = make_instance(suite, index, 0)
        lo, hi = cfg.n_objects
        assert lo <= len(inst.goal.objects) <= hi
        assert parse_goal(inst.goal.sentence()) == inst.goal
        assert inst.reference_plan and inst.occupancy_ratio > 0
        if cfg.family == "containment":
            assert inst.sorting_regime is None
            assert all(category(o) == "bowl" for o in inst.goal.objects)
        else:
            assert inst.sorting_regime in ("both_valid", "one_valid")
            assert len({category(o) for o in inst.goal.objects}) == 2
        if cfg.complex:
            assert inst.n_prerequisites >= 2
        names = inst.scene.names
        assert "counter_1" in names and len(set(names)) == len(names)


def test_instances_round_trip_through_json():
    inst = make_instance("storing_leftovers/id", 1, 0)
    again = TaskInstance.from_dict(json.loads(json.dumps(inst.to_dict())))
    assert again == inst
    with KitchenEnv(inst, image_size=96) as a, KitchenEnv(again, image_size=96) as b:
        assert a.observe().png() == b.observe().png()


def test_bad_suites_are_named():
    with pytest.raises(SuiteError, match="unknown suite 'containment/ood'"):
        make_instance("containment/ood", 0, 0)
    with pytest.raises(SuiteError, match="index and seed must be >= 0"):
        make_instance("containment/id", -1, 0)


def test_render_writes_a_labelled_picture(tmp_path):
    from PIL import Image
    from typer.testing import CliRunner

    from sim_harness.cli import app

    out = tmp_path / "scene.png"
    result = CliRunner().invoke(app, ["render", "--suite", "containment/id", "--index", "0", "--size", "128",
                                      "--scale", "2", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "inside minifridge_1" in result.output
    with Image.open(out) as image:
        assert image.size == (256, 256)
    bad = CliRunner().invoke(app, ["render", "--suite", "nope/id", "--index", "0", "--out", str(out)])
    assert bad.exit_code != 0 and "unknown suite 'nope/id'" in bad.output


def test_the_object_count_is_drawn_once_not_with_each_redraw():
    """Redraws (attempt > 0) keep the count drawn for the instance, so they cannot skew counts towards small ones."""
    import numpy as np

    from sim_harness.suites import _FAMILY_CODE, _SPLIT_CODE

    redrawn = 0
    for suite in ("sorting/long_horizon", "storing_leftovers/id"):
        cfg = SUITES[suite]
        for index in range(6):
            inst = make_instance(suite, index, 0)
            fixed = np.random.default_rng(np.random.SeedSequence((_FAMILY_CODE[cfg.family], _SPLIT_CODE[cfg.split],
                                                                  0, index)))
            fixed.random()  # the regime comes first
            assert len(inst.goal.objects) == fixed.integers(cfg.n_objects[0], cfg.n_objects[1] + 1)
            redrawn += inst.attempt > 0
    assert redrawn > 0  # the property is exercised where it matters


def test_sorting_complex_shows_every_target_on_the_counter_and_needs_clearing_both_containers():
    for index in range(3):
        inst = make_instance("sorting/complex", index, 0)
        foods = {o.name: o for o in inst.scene.objects if o.name in inst.goal.objects}
        assert set(foods) == set(inst.goal.objects) and all(o.parent == "counter_1" for o in foods.values())
        with KitchenEnv(inst, image_size=448) as env:
            observation = env.observe()
            assert set(inst.goal.objects) <= {o.name for o in observation.objects}  # all visible, in the request
            facts = set(observation.constraints)
            assert all(f"{name} is on counter_1" in facts for name in inst.goal.objects)
        cleared = [a.object for a in inst.reference_plan if a.op == "place" and a.target == "counter_1"]
        assert inst.n_prerequisites == 2 and len(cleared) == 2


def test_long_horizon_splits_change_the_object_count_and_nothing_else_of_containment():
    """containment/long_horizon draws bowls, fridge and obstacles as containment/id does (docs/harness.md)."""
    def radii(suite: str) -> list[float]:
        out = []
        for index in range(4):
            inst = make_instance(suite, index, 0)
            out += [inst.scene.object(b).interior.half[0] for b in inst.goal.objects]
        return out

    long = radii("containment/long_horizon")
    assert len(long) >= 20 and max(long) > 0.065  # bowls as large as id's (4.5-9 cm), not capped at 6.2 cm
