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


def test_the_margin_is_the_distance_to_the_nearest_failing_grid_point():
    from sim_harness.datagen.clearance import _Landing

    cells = [(i * SEARCH.step, j * SEARCH.step) for i in range(-5, 6) for j in range(-5, 6)]
    within = sorted(math.hypot(*c) for c in cells if 0 < math.hypot(*c) <= SEARCH.enough)
    assert [d for d, _ in SEARCH.neighbourhood] == within  # every grid point that near, nearest first
    with KitchenEnv(make_instance("containment/train", 2, 0), image_size=64) as env:
        plan = ExpertPlanner().plan(env)
        first_place = next(i for i, a in enumerate(plan) if a.op == "place")
        _replay(env, plan[:first_place])
        landing = _Landing(env, plan[first_place])
        u, v = env.label_point(plan[first_place].target)
        margins = []
        for k in range(-12, 13):  # across the target, from outside it to outside it
            point = (float(round(u + 8 * k)), float(round(v)))
            brute = min((math.hypot(du, dv) for _, (du, dv) in SEARCH.neighbourhood
                         if not landing.ok((point[0] + du, point[1] + dv))), default=SEARCH.enough)
            margins.append(landing.margin(point, SEARCH))
            assert margins[-1] == brute, point
        assert min(margins) == 8.0 and max(margins) == SEARCH.enough  # the line met an edge, and room to spare
        assert len(set(margins)) >= 5


@pytest.mark.parametrize("suite, index", [("containment/train", 1), ("sorting/train", 2)])
def test_landing_rays_that_end_under_the_counter_top_find_what_rays_to_the_ground_find(suite, index):
    # The env ends its landing rays 5 cm under the lowest fixed top (a third of the cost): every place over the
    # whole image must land, or fail, as with rays cast to the ground, at the same pose (Bullet interpolates the
    # hit along the ray, so a resting height may differ in its last bit).
    with KitchenEnv(make_instance(suite, index, 0), image_size=64) as env:
        plan = ExpertPlanner().plan(env)
        first_place = next(i for i, a in enumerate(plan) if a.op == "place")
        _replay(env, plan[:first_place])
        place = plan[first_place]
        short = env._ray_floor

        def outcomes(floor: float) -> list:
            env._ray_floor = floor
            out = []
            for u in range(20, 1000, 40):
                for v in range(20, 1000, 40):
                    with env.snapshot():
                        result = env.step(Action(op="place", object=place.object, target=place.target, point=(u, v)))
                        out.append((result.ok, result.reason, env.save_state()))
            return out

        assert short > 0.5  # it is the counter's top, not the ground
        cheap, full = outcomes(short), outcomes(-1.0)
        assert [o[:2] for o in cheap] == [o[:2] for o in full]
        assert sum(o[0] for o in cheap) >= 5  # the grid met the target, not only misses
        for (_, _, a), (_, _, b) in zip(cheap, full):
            assert a.hands == b.hands and a.parents == b.parents
            assert all(a.poses[n] == pytest.approx(b.poses[n], abs=1e-12) for n in a.poses)


def test_the_spot_is_the_nearest_comfortable_one_and_at_most_tries_are_checked_for_the_rest():
    from sim_harness.datagen.clearance import _Landing, comfortable_spot

    with KitchenEnv(make_instance("containment/train", 2, 0), image_size=64) as env:
        plan = widened_plan(env, ExpertPlanner())
        second_place = [i for i, a in enumerate(plan) if a.op == "place"][1]  # into a target that holds the first
        _replay(env, plan[:second_place])
        action = plan[second_place]
        landing = _Landing(env, action)
        u, v = env.label_point(action.target)

        def comfortable(point) -> bool:
            return landing.ok(point) and landing.margin(point, SEARCH) >= SEARCH.enough

        def distance(point) -> float:
            return math.hypot(point[0] - u, point[1] - v)

        spot = comfortable_spot(env, action, SEARCH, lambda point: True)
        assert comfortable(spot)
        nearer = [(float(round(u + du)), float(round(v + dv))) for du, dv in SEARCH.grid
                  if math.hypot(du, dv) < distance(spot) - 1]
        assert nearer and not any(comfortable(point) for point in nearer)

        asked = []
        fourth = comfortable_spot(env, action, SEARCH, lambda point: asked.append(point) or len(asked) > 3)
        assert fourth == asked[3] and len(asked) == 4 and all(comfortable(point) for point in asked)
        assert [distance(point) for point in asked] == sorted(distance(point) for point in asked)

        asked.clear()
        assert comfortable_spot(env, action, SEARCH, lambda point: asked.append(point) or False) is None
        # the first `tries` comfortable spots, then the widest of the rest, which is not comfortable
        assert len(asked) == SEARCH.tries + 1 and all(comfortable(point) for point in asked[:-1])
        assert landing.ok(asked[-1]) and not comfortable(asked[-1])
