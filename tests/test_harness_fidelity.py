"""Successes that survive physics: the six reproductions of issue 15 (seed 0, every action through KitchenEnv.step)
give the physically right outcome, and a goal that settling does not hold is no success (real pybullet).

The reproductions were found on the seed-0 instances the suites drew before this change (the suites now draw the
object count once, which moved them): ``data/issue15_instances.json`` holds those instances as drawn then."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pytest
from apivot_client.models import Action

from apivot_client.task_language import Goal
from sim_harness import physics
from sim_harness.env import REST_GAP, KitchenEnv
from sim_harness.evaluation.loop import EpisodeLimits, run_instance
from sim_harness.evaluation.planners import ExpertEpisodePlanner
from sim_harness.scene import open_container
from sim_harness.suites import TaskInstance, hand_built, make_instance

from test_harness_actions import TOP, kitchen


def pick(obj: str) -> Action:
    return Action(op="pick", object=obj)


def place(obj: str, target: str, u: float, v: float) -> Action:
    return Action(op="place", object=obj, target=target, point=(u, v))


ISSUE_INSTANCES = json.loads((Path(__file__).parent / "data" / "issue15_instances.json").read_text())


def run(suite: str, index: int, actions: list[Action]) -> tuple[KitchenEnv, list]:
    env = KitchenEnv(TaskInstance.from_dict(ISSUE_INSTANCES[f"{suite}/{index}"]), image_size=64)
    results = []
    for action in actions:
        before = env.save_state()
        result = env.step(action)
        if not result.ok:
            assert env.save_state() == before, f"{action} failed but changed the state"
        results.append(result)
    return env, results


def test_a_bowl_is_not_supported_by_the_rim_of_another():
    actions = [Action(op="open", object="minifridge_1")]
    for k in range(1, 5):
        actions += [pick(f"bowl_{k}"), place(f"bowl_{k}", "minifridge_1", 244, 499)]
    env, results = run("containment/id", 1, actions)
    with env:
        assert all(r.ok for r in results[:4])  # the door and bowl_1, on the fridge floor
        assert not results[4].ok and results[4].reason == "bowl_2 would rest on the rim of bowl_1, not on its floor"
        assert not env.success()


def test_stability_counts_the_load_and_rejects_a_centre_at_the_support_edge():
    env, results = run("storing_leftovers/id", 1, [
        pick("tomato_1"), place("tomato_1", "braiser_1", 492, 595), pick("carrot_1"),
        place("carrot_1", "braiser_2", 754, 480), pick("braiser_2"), place("braiser_2", "minifridge_1", 200.6, 493.5),
    ])
    with env:
        assert all(r.ok for r in results[:5])
        assert not results[5].ok
        assert results[5].reason.startswith("braiser_2 would not rest stably on box_1: its centre of mass with what "
                                            "it carries")
        assert env.hands == ("braiser_2",) and env.parent("carrot_1") == "braiser_2"


def test_round_containers_have_round_interiors():
    env, results = run("sorting/id", 2, [pick("tomato_1"), place("tomato_1", "braiser_1", 645, 509)])
    with env:
        assert all(r.ok for r in results)
        lo, hi = env.interior_bounds("braiser_1")
        centre, radius = (lo[:2] + hi[:2]) / 2, (hi[0] - lo[0]) / 2
        assert env.footprint("tomato_1").farthest_from(*centre) <= radius + 1e-9  # was 1.9 cm past the interior
        assert env.inside("tomato_1", "braiser_1")
        assert env.settled_success()[1] == "the goal does not hold"  # one item: the goal is not reached yet


def test_a_bowl_centred_on_the_fridge_roof_edge_is_rejected():
    env, results = run("containment/id", 2, [pick("bowl_1"), place("bowl_1", "minifridge_1", 572, 300)])
    with env:
        assert results[0].ok and not results[1].ok
        assert results[1].reason.startswith("bowl_1 would not rest stably on minifridge_1")


def test_the_door_swing_is_checked_all_the_way():
    env, results = run("containment/id", 0, [pick("bottle_1"), place("bottle_1", "counter_1", 705, 675),
                                             Action(op="open", object="minifridge_1")])
    with env:
        assert results[0].ok and results[1].ok  # the bottle stands clear of the closed and of the open door...
        assert not results[2].ok and results[2].reason == "minifridge_1 door is blocked by bottle_1"  # ...not at 26°
        assert not env.door_open("minifridge_1")


@pytest.mark.parametrize("point", [(-101, 553), (500, 1000.5), (1001, 0), (float("nan"), 10)])
def test_points_outside_the_image_are_rejected_by_the_environment(point):
    env, results = run("sorting/id", 2, [pick("tomato_1"), place("tomato_1", "minifridge_1", *point)])
    with env:
        assert results[0].ok and not results[1].ok
        assert "is outside the image: u and v must be within 0-1000" in results[1].reason
        assert env.hands == ("tomato_1",)


def test_settling_measures_the_gap_to_the_surface_below_not_the_wall_beside():
    env, results = run("sorting/id", 2, [pick("tomato_1"), place("tomato_1", "braiser_2", 511.1, 519.2)])
    with env:
        assert all(r.ok for r in results)
        floor = env.interior_bounds("braiser_2")[0][2]
        assert env.aabb("tomato_1")[0][2] - floor == pytest.approx(REST_GAP, abs=2e-4)  # was 2.3 mm above it


# ----------------------------------------------------------------------------------------------------------------
# Success is judged after settling


def perched_scene():
    """Two bowls in the fridge, the second resting off-centre on the first one's rim: the kinematic goal holds."""
    floor_z = TOP + 0.015
    low = open_container("bowl_1", "bowl", 0.06, 0.05, (0.36, 0.42, floor_z + 0.0005, 0.0), (0.3, 0.4, 0.8, 1.0),
                         parent="minifridge_1")
    high = open_container("bowl_2", "bowl", 0.05, 0.04, (0.36, 0.42 + 0.085, floor_z + 0.051, 0.0),
                          (0.8, 0.4, 0.3, 1.0), parent="bowl_1")
    return kitchen(low, high)


def test_a_goal_that_settling_does_not_hold_is_no_success():
    instance = hand_built(perched_scene(), Goal("containment", ("bowl_1", "bowl_2"), region="minifridge_1"))
    with KitchenEnv(instance, image_size=64) as env:
        assert env.success()  # geometrically both bowls are inside the fridge
        before = env.save_state()
        ok, why = env.settled_success()
        assert not ok and "bowl_2" in why and why.startswith("the goal does not survive 1 s of simulation")
        assert env.save_state() == before  # judging leaves the kinematic state alone
        assert env.settled_success() == (ok, why)  # deterministic
    record, steps = run_instance(ExpertEpisodePlanner(), instance, EpisodeLimits(image_size=64))
    assert steps == [] and not record.success and record.failure_reason == "unsettled"
    assert record.last_failure == why


def test_settling_keeps_a_resting_scene_where_it_is():
    instance = make_instance("storing_leftovers/id", 0, 0)
    with KitchenEnv(instance, image_size=64) as env:
        for action in instance.reference_plan:
            assert env.step(action).ok
        settled = physics.settle(env.scene, {n: env.pose(n) for n in env.names},
                                 {n: env.door_angle(n) for n in env.names if env.spec(n).door})
        for name, (position, _) in settled.items():
            assert math.dist(position, env.pose(name)[:3]) < 0.003, name
        assert env.settled_success() == (True, None)


def _settle(env: KitchenEnv) -> dict:
    return physics.settle(env.scene, {n: env.pose(n) for n in env.names},
                          {n: env.door_angle(n) for n in env.names if env.spec(n).door})


@pytest.mark.parametrize("inset", [0.04, 0.012, -0.01, -0.035])
def test_the_stability_check_agrees_with_pybullet(inset):
    """A carton put on a flat box with its centre ``inset`` inside the box's edge (negative: past it): the harness
    accepts the placement exactly when pybullet keeps the carton where it stands."""
    from sim_harness.scene import distractor

    box_top = TOP + 0.0005 + 0.05
    base = distractor("box_1", "box", (0.16, 0.16, 0.05), (0.3, -0.2, TOP + 0.0005, 0.0), (0.6, 0.7, 0.8, 1.0))
    carton = distractor("carton_1", "carton", (0.08, 0.08, 0.18), (0.3, 0.3, TOP + 0.0005, 0.0), (0.9, 0.9, 0.9, 1.0))
    goal = Goal("containment", ("carton_1",), region="minifridge_1")
    x = 0.22 + inset  # box_1's edge facing the camera is at x = 0.22
    with KitchenEnv(hand_built(kitchen(base, carton), goal), image_size=448) as env:
        assert env.step(pick("carton_1")).ok
        u, v = env.project((x, -0.2, box_top if inset > 0 else TOP))  # what the camera sees at that spot
        result = env.step(place("carton_1", "box_1", round(u), round(v)))
        assert result.ok == (inset > 0), result.reason
        if result.ok:
            assert math.dist(_settle(env)["carton_1"][0], env.pose("carton_1")[:3]) < 0.002
        else:
            assert result.reason.startswith("carton_1 would not rest stably on box_1")
    # The same carton standing there from the start, without the harness's check: pybullet says whether it stays.
    standing = replace(carton, pose=(x, -0.2, box_top + 0.0005, 0.0), parent="box_1")
    with KitchenEnv(hand_built(kitchen(base, standing), goal), image_size=64) as env:
        moved = math.dist(_settle(env)["carton_1"][0], env.pose("carton_1")[:3])
        assert (moved < 0.002) == (inset > 0), moved


def test_the_door_swing_check_agrees_with_a_fine_sweep_of_pybullet_distances():
    """Bottles around the closed door's path: `open` fails exactly when some angle on the way (sampled every
    0.05°) puts the door more than 1 mm into the bottle, and leaves the door closed when it does."""
    import numpy as np
    import pybullet as p

    from sim_harness.scene import distractor

    rng = np.random.default_rng(3)
    outcomes = set()
    for k in range(10):
        # the door of kitchen()'s fridge hinges at about (0.21, 0.6) and sweeps the area in front of it, x < 0.21
        x, y = rng.uniform(-0.25, 0.2), rng.uniform(0.1, 0.62)
        bottle = distractor("bottle_1", "bottle", (0.06, 0.06, 0.22), (x, y, TOP + 0.0005, 0.0), (0.2, 0.5, 0.3, 1))
        goal = Goal("containment", ("bottle_1",), region="minifridge_1")
        with KitchenEnv(hand_built(kitchen(bottle, door_open=False), goal), image_size=64) as env:
            if env._penetration("minifridge_1", "bottle_1") is not None:
                continue  # overlaps the fridge itself
            fridge, uid = env._bodies["minifridge_1"], env._bodies["bottle_1"]
            deepest = 0.0
            for angle in np.linspace(0.0, env.spec("minifridge_1").door.open_angle, 2101):
                p.resetJointState(fridge, 0, float(angle), physicsClientId=env._client)
                pts = p.getClosestPoints(fridge, uid, 0.0, linkIndexA=0, physicsClientId=env._client)
                deepest = min([deepest] + [q[8] for q in pts])
            p.resetJointState(fridge, 0, 0.0, physicsClientId=env._client)
            if abs(deepest + 0.001) < 0.0005:
                continue  # within half a millimetre of the tolerance: either answer is right
            result = env.step(Action(op="open", object="minifridge_1"))
            assert result.ok == (deepest > -0.001), (x, y, deepest, result.reason)
            assert env.door_open("minifridge_1") == result.ok
            outcomes.add(result.ok)
    assert outcomes == {True, False}  # both sides of the rule were exercised
