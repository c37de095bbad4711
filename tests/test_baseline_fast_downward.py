"""The Fast Downward baseline: PDDL from the request's goal sentence and fact lines, solved by the real Fast Downward
(A* + LM-cut), places grounded at seeded random points; in the real simulator and behind the real server."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
from PIL import Image

from apivot_client import PlannerClient, UnprocessableRequestError, build_request
from apivot_client.models import PlanRequest
from planner.baselines.fast_downward import FastDownwardPlanner
from planner.manifest import Manifest, ManifestError, content_hash
from planner.registry import load_planner
from apivot_client.task_language import GoalParseError, category
from sim_harness.env import KitchenEnv
from sim_harness.expert import ExpertPlanner
from sim_harness.scene import distractor
from sim_harness.suites import hand_built

from test_harness_actions import TOP, bowl, containment, kitchen
from test_server_common import plan_body, serve

CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "fast-downward"
IMAGE = Image.new("RGB", (16, 16))
POINTS = {"counter_1": (500, 600), "minifridge_1": (760, 420), "bowl_1": (300, 640), "bowl_2": (420, 650),
          "braiser_1": (300, 500), "braiser_2": (600, 520), "tomato_1": (350, 700), "tomato_2": (380, 710),
          "carrot_1": (450, 690), "bottle_1": (200, 650)}
# What geometry does to a place at a point that was not chosen for the space: the simulator's own reasons.
GEOMETRIC_FAILURES = ("collision with", "would not rest stably", "does not fit inside", "would land on")


@pytest.fixture(scope="module")
def planner() -> FastDownwardPlanner:
    return load_planner(CHECKPOINT)


def request(goal: str, constraints: list[str], names=None, **options) -> PlanRequest:
    names = names or [n for n in POINTS if n in goal or any(n in c for c in constraints)]
    objects = [{"name": n, "point": POINTS[n]} for n in names]
    return PlanRequest(goal=goal, image="-", objects=objects, constraints=constraints, **options)


def plan_lines(result) -> list[str]:
    return [str(a) for a in result.actions]


def test_loads_through_the_registry_with_its_identity(planner):
    info = planner.info()
    assert isinstance(planner, FastDownwardPlanner)
    assert (info.name, info.kind, info.checkpoint) == ("fast-downward", "fast_downward", "fast-downward")
    assert info.hash == content_hash(CHECKPOINT)
    assert planner.region_half_size == 40.0


def test_containment_opens_the_closed_door_first_and_places_every_bowl(planner):
    req = request("Place bowl_1 and bowl_2 inside minifridge_1.",
                  ["minifridge_1 door is closed", "bowl_1 is on counter_1", "bowl_2 is on counter_1"], seed=3)
    result = planner.plan(req, IMAGE)
    ops = [(a.op, a.object, a.target) for a in result.actions]
    assert ops[0] == ("open", "minifridge_1", None) and len(ops) == 5  # optimal: open + 2 x (pick, place)
    assert sorted(o for op, o, _ in ops if op == "pick") == ["bowl_1", "bowl_2"]
    for action in result.actions:
        if action.op == "place":
            assert action.target == "minifridge_1"
            assert all(abs(c - p) <= 40 and c == int(c) for c, p in zip(action.point, POINTS["minifridge_1"]))
    assert result.invalid_actions == [] and result.seed == 3 and result.steps == []
    assert result.usage.completion_tokens == 0 and result.decode_ms > 0
    assert plan_lines(planner.plan(req, IMAGE)) == plan_lines(result)  # same request, same plan
    points = {tuple(a.point) for s in range(8) for a in planner.plan(req.model_copy(update={"seed": s}), IMAGE).actions
              if a.op == "place"}
    assert len(points) > 8  # the seed moves the sampled points


def test_preconditions_come_from_the_fact_lines(planner):
    held = ["minifridge_1 door is closed", "bowl_1 is held"]
    one_arm = plan_lines(planner.plan(request("Place bowl_1 inside minifridge_1.", held, names=["counter_1",
                                                                    "minifridge_1", "bowl_1"], seed=0), IMAGE))
    # a full hand cannot open the door: put the bowl down on the counter, open, pick it up again, place it
    assert [line.split("(")[0] for line in one_arm] == ["place", "open", "pick", "place"]
    assert one_arm[0].startswith("place(bowl_1, counter_1") and one_arm[1] == "open(minifridge_1)"
    two_arms = planner.plan(request("Place bowl_1 inside minifridge_1.", held, names=["counter_1", "minifridge_1",
                                                                                     "bowl_1"], n_arms=2), IMAGE)
    assert [a.op for a in two_arms.actions] == ["open", "place"]
    shut_in = ["minifridge_1 door is closed", "tomato_1 is inside minifridge_1", "carrot_1 is on counter_1",
               "braiser_1 is on counter_1", "braiser_2 is on counter_1"]
    goal = "Sort tomato_1 and carrot_1 by food type into braiser_1 and braiser_2, one food type per container."
    result = planner.plan(request(goal, shut_in), IMAGE)
    assert plan_lines(result).index("open(minifridge_1)") < plan_lines(result).index("pick(tomato_1)")


def test_sorting_is_a_disjunction_over_assignments_and_storing_adds_the_fridge(planner):
    facts = [f"{n} is on counter_1" for n in ("tomato_1", "tomato_2", "carrot_1", "braiser_1", "braiser_2")]
    sort = "Sort tomato_1, tomato_2 and carrot_1 by food type into braiser_1 and braiser_2, one food type per container"
    result = planner.plan(request(sort + ".", facts), IMAGE)
    into = {a.object: a.target for a in result.actions if a.op == "place"}
    assert set(into) == {"tomato_1", "tomato_2", "carrot_1"} and into["tomato_1"] == into["tomato_2"]
    assert into["carrot_1"] != into["tomato_1"] and {category(t) for t in into.values()} == {"braiser"}
    stored = planner.plan(request(sort + ", then store braiser_1 and braiser_2 inside minifridge_1.",
                                  facts + ["minifridge_1 door is open"]), IMAGE)
    into = {a.object: a.target for a in stored.actions if a.op == "place"}
    assert into["braiser_1"] == into["braiser_2"] == "minifridge_1" and len(stored.actions) == 10


def test_no_plan_is_an_empty_answer_with_the_reason(planner):
    result = planner.plan(request("Place bowl_1 and bowl_2 inside minifridge_1.", ["bowl_1 is on counter_1"],
                                  names=["counter_1", "minifridge_1", "bowl_1"]), IMAGE)
    assert result.actions == [] and "bowl_2, not in the request's objects" in result.invalid_actions[0].reason
    done = planner.plan(request("Place bowl_1 inside minifridge_1.", ["bowl_1 is inside minifridge_1"],
                                names=["counter_1", "minifridge_1", "bowl_1"]), IMAGE)
    assert done.actions == [] and "already holds" in done.invalid_actions[0].reason
    with pytest.raises(GoalParseError, match="3 food types"):
        planner.plan(request("Sort tomato_1, carrot_1 and bowl_1 by food type into braiser_1 and braiser_2, one food "
                             "type per container.", []), IMAGE)


def test_bad_options_are_named(tmp_path):
    for options, message in (({"region_half_size": "big"}, "region_half_size must be a number"),
                             ({"search": "gbfs"}, "unknown fast_downward options")):
        Manifest(name="fd", kind="fast_downward", options=options).save(tmp_path)
        with pytest.raises(ManifestError, match=message):
            load_planner(tmp_path)


# ----------------------------------------------------------------------------------------------------------------
# In the simulator: symbolic structure is all it knows


def closed_loop(planner, instance, seed: int, max_steps: int) -> tuple[bool, list[str]]:
    """Receding horizon as the evaluator runs it: plan, execute the first action, re-observe."""
    failures = []
    with KitchenEnv(instance) as env:
        for step in range(max_steps):
            if env.success():
                return True, failures
            obs = env.observe()
            req = build_request(obs.rgb, obs.goal, obs.objects, constraints=obs.constraints, seed=seed + step)
            result = env.step(planner.plan(req, IMAGE).actions[0])
            if not result.ok:
                failures.append(result.reason)
        return env.success(), failures


def test_a_symbolic_only_containment_instance_is_solved(planner):
    roomy = kitchen(bowl("bowl_1", 0.25, -0.35, radius=0.05), bowl("bowl_2", 0.3, 0.0, radius=0.05), door_open=False)
    success, _ = closed_loop(planner, hand_built(roomy, containment("bowl_1", "bowl_2")), seed=0, max_steps=14)
    assert success


def test_a_tight_instance_fails_by_geometry_that_the_expert_solves(planner):
    fx, fy = 0.65 - 0.42 / 2 - 0.02, 0.65 - 0.5 / 2 - 0.05
    # two tall cartons fill the back of the fridge; the two bowls fit side by side only in the strip at the front
    cartons = [distractor(f"carton_{k}", "carton", (0.26, 0.2, 0.34), (fx + 0.06, fy + s * 0.11, TOP + 0.0155, 0.0),
                          (0.9, 0.9, 0.9, 1.0), parent="minifridge_1") for k, s in ((1, -1), (2, 1))]
    tight = kitchen(bowl("bowl_1", 0.25, -0.35, radius=0.056), bowl("bowl_2", 0.3, 0.0, radius=0.056), *cartons)
    instance = hand_built(tight, containment("bowl_1", "bowl_2"))
    with KitchenEnv(instance) as env:
        assert len(ExpertPlanner().plan(env)) == 4  # solvable: two precise places
    success, failures = closed_loop(planner, instance, seed=0, max_steps=2 * 4 + 4)
    assert not success and len(failures) >= 8
    assert all(reason.startswith(GEOMETRIC_FAILURES) or " ".join(reason.split()[1:]).startswith(GEOMETRIC_FAILURES)
               for reason in failures), failures


# ----------------------------------------------------------------------------------------------------------------
# Behind the server


@pytest.fixture(scope="module")
def server():
    with serve(CHECKPOINT) as server:
        yield server


def test_served_plans_are_zero_token_and_match_the_planner(server, planner):
    body = plan_body(seed=5, constraints=["minifridge_1 door is open", "bowl_1 is on counter_1",
                                          "bowl_2 is on counter_1"])
    response = httpx.post(server.url + "/plan", json=body, timeout=60).json()
    assert response["planner"] == "fast-downward" and response["usage"]["completion_tokens"] == 0
    assert response["trace"] == planner.plan(PlanRequest(**body), IMAGE).trace
    assert response["timing"]["total_ms"] >= response["timing"]["decode_ms"] > 0


@pytest.mark.parametrize("goal, message", [
    ("Make dinner, please.", "goal sentence not recognised"),
    ("Place bowl_1 and bowl_2 inside.", "goal sentence not recognised"),
    ("Sort bowl_1 and minifridge_1 and tomato_1 by food type into bowl_2 and braiser_1, one food type per container.",
     "3 food types"),
])
def test_an_unparseable_goal_is_a_422_naming_the_problem(server, goal, message):
    response = httpx.post(server.url + "/plan", json=plan_body(goal=goal), timeout=60)
    assert response.status_code == 422
    error = response.json()["error"]
    assert error["code"] == "invalid_request" and error["field"] == "goal" and message in error["message"]
    with PlannerClient(server.url) as client, pytest.raises(UnprocessableRequestError, match=message):
        client.send(PlanRequest(**plan_body(goal=goal)))


def test_solves_running_side_by_side_in_one_folder_keep_their_own_problems(planner):
    # Two servers started in one folder, or one serving two Fast Downward planners: their solves overlap, and each
    # must plan its own scene (the translator's output file once was shared, and plans named another scene's bowls).
    two = request("Place bowl_1 and bowl_2 inside minifridge_1.",
                  ["minifridge_1 door is closed", "bowl_1 is on counter_1", "bowl_2 is on counter_1"])
    one = request("Place bottle_1 inside minifridge_1.", ["bottle_1 is on counter_1"])
    expected = {id(two): plan_lines(planner.plan(two, IMAGE)), id(one): plan_lines(planner.plan(one, IMAGE))}
    with ThreadPoolExecutor(8) as pool:
        calls = [(req, pool.submit(planner.plan, req, IMAGE)) for req in [two, one] * 8]
        assert [plan_lines(future.result()) for _, future in calls] == [expected[id(req)] for req, _ in calls]
