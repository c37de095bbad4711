"""The expert planner solves a sample of every suite when its plan is executed in a fresh world (the full
count over 100 instances per suite is bench/expert_success.py)."""

from __future__ import annotations

import pytest
from apivot_client.models import Action

from sim_harness.env import KitchenEnv
from sim_harness.expert import ExpertPlanner
from sim_harness.suites import SUITES, make_instance


@pytest.mark.parametrize("suite", sorted(SUITES))
def test_expert_plans_succeed_when_executed(suite):
    instance = make_instance(suite, 5, 0)
    with KitchenEnv(instance) as env:
        plan = ExpertPlanner().plan(env)
        assert plan == list(instance.reference_plan)
        for action in plan:
            if action.op == "place":
                assert all(0 <= c <= 1000 and c == int(c) for c in action.point)
            result = env.step(action)
            assert result.ok, f"{action}: {result.reason}"
        assert env.settled_success() == (True, None)  # the goal survives 1 s of simulation


def test_expert_replans_from_an_intermediate_state_with_a_full_hand():
    instance = make_instance("storing_leftovers/id", 2, 0)
    with KitchenEnv(instance, image_size=96) as env:
        picks = [a for a in instance.reference_plan if a.op == "pick"]
        assert env.step(Action(op="pick", object=picks[-1].object)).ok  # a braiser, out of the expert's order
        plan = ExpertPlanner().plan(env)
        for action in plan:
            assert env.step(action).ok, action
        assert env.settled_success() == (True, None)
