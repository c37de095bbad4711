"""Reference place points (datagen/clearance.py): each place moved to the comfortable spot nearest the target's listed
point, the expert replanning the rest, the plan still executing to the goal."""

from __future__ import annotations

import math

import pytest

from apivot_client.models import Action
from sim_harness.datagen.clearance import ClearanceSearch, widened_plan
from sim_harness.env import KitchenEnv
from sim_harness.expert import ExpertPlanner
from sim_harness.suites import make_instance

SEARCH = ClearanceSearch()


def _replay(env, plan) -> None:
    for action in plan:
        result = env.step(action)
        assert result.ok, (action, result.reason)


@pytest.mark.parametrize("suite, index", [("containment/train", 0), ("containment/train", 3), ("sorting/train", 1)])
def test_the_widened_plan_executes_to_the_goal_and_leaves_the_env_as_it_was(suite, index):
    with KitchenEnv(make_instance(suite, index, 0), image_size=64) as env:
        before = env.save_state()
        plan = widened_plan(env, ExpertPlanner())
        assert env.save_state() == before
        _replay(env, plan)
        assert env.success()


def _ring_success(env, plan, radius: float) -> tuple[int, int]:
    """Over the plan's places, in the states the plan reaches: how many of 8 points at ``radius`` around each place
    point land the way the place itself does (same container, same support), and how many were tried."""
    landed = tried = 0
    with env.snapshot():
        for action in plan:
            if action.op == "place":
                with env.snapshot():
                    env.step(action)
                    where = (env.container_of(action.object), env.parent(action.object))
                for k in range(8):
                    a = k * math.pi / 4
                    point = (action.point[0] + radius * math.cos(a), action.point[1] + radius * math.sin(a))
                    with env.snapshot():
                        ok = env.step(Action(op="place", object=action.object, target=action.target, point=point)).ok
                        landed += ok and (env.container_of(action.object), env.parent(action.object)) == where
                    tried += 1
            assert env.step(action).ok
    return landed, tried


def test_widened_places_have_more_room_than_the_experts_and_sit_nearer_the_targets_point():
    widened_room = expert_room = 0
    widened_dist = expert_dist = 0.0
    for index in range(4):
        with KitchenEnv(make_instance("containment/train", index, 0), image_size=64) as env:
            expert = ExpertPlanner().plan(env)
            widened = widened_plan(env, ExpertPlanner())
            widened_room += _ring_success(env, widened, 16.0)[0]
            expert_room += _ring_success(env, expert, 16.0)[0]
            for plan, total in ((widened, "w"), (expert, "e")):
                d = sum(math.dist(a.point, env.label_point(a.target)) for a in plan if a.op == "place")
                if total == "w":
                    widened_dist += d
                else:
                    expert_dist += d
    assert widened_room > expert_room
    assert widened_dist < expert_dist
