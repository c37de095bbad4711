"""VLM-TAMP-style planning: subgoals from a real /plan endpoint, refined by the expert's placement search in the real
simulator."""

from __future__ import annotations

from pathlib import Path

import pytest

from apivot_client.models import Action
from sim_harness.baselines.vlm_tamp import VlmTampPlanner, refine
from sim_harness.env import KitchenEnv
from sim_harness.evaluation.planners import Episode, PlannerConfig
from sim_harness.evaluation.runlog import read_episodes, read_manifest
from sim_harness.evaluation.runner import EvalConfig, run_eval
from sim_harness.expert import ExpertPlanner
from sim_harness.scene import distractor
from sim_harness.suites import hand_built

from test_harness_actions import TOP, bowl, containment, kitchen
from test_server_common import serve

FAST_DOWNWARD = Path(__file__).resolve().parents[1] / "checkpoints" / "fast-downward"


def tight_fridge(*extra):
    """Two tall cartons fill the back of the fridge; the two bowls fit side by side only in the strip at the front."""
    fx, fy = 0.65 - 0.42 / 2 - 0.02, 0.65 - 0.5 / 2 - 0.05
    cartons = [distractor(f"carton_{k}", "carton", (0.26, 0.2, 0.34), (fx + 0.06, fy + s * 0.11, TOP + 0.0155, 0.0),
                          (0.9, 0.9, 0.9, 1.0), parent="minifridge_1") for k, s in ((1, -1), (2, 1))]
    scene = kitchen(bowl("bowl_1", 0.25, -0.35, radius=0.056), bowl("bowl_2", 0.3, 0.0, radius=0.056), *cartons, *extra)
    return hand_built(scene, containment("bowl_1", "bowl_2"))


def place(obj: str, target: str, u: float, v: float) -> Action:
    return Action(op="place", object=obj, target=target, point=(u, v))


def test_subgoals_with_arbitrary_points_are_refined_into_a_successful_episode():
    subgoals = [Action(op="pick", object="bowl_1"), place("bowl_1", "minifridge_1", 0, 0),
                Action(op="pick", object="bowl_2"), place("bowl_2", "minifridge_1", 1000, 1000)]
    with KitchenEnv(tight_fridge()) as env:
        before = env.save_state()
        actions, stopped = refine(env, subgoals, ExpertPlanner())
        assert stopped is None and env.save_state() == before  # refined in a snapshot
        assert [a.op for a in actions] == ["pick", "place", "pick", "place"]
        for action in actions:
            assert env.step(action).ok
        assert env.success()


def test_missing_preconditions_are_added_and_an_unrefinable_subgoal_is_named():
    roomy = kitchen(bowl("bowl_1", 0.25, -0.35, radius=0.05), door_open=False)
    with KitchenEnv(hand_built(roomy, containment("bowl_1"))) as env:
        actions, stopped = refine(env, [place("bowl_1", "minifridge_1", 500, 500)], ExpertPlanner())
        assert stopped is None and [a.op for a in actions] == ["open", "pick", "place"]
    bottle = distractor("bottle_1", "bottle", (0.07, 0.07, 0.25), (0.3, -0.1, TOP + 0.0005, 0.0), (0.2, 0.5, 0.3, 1))
    with KitchenEnv(tight_fridge(bottle)) as env:
        subgoals = [place("bowl_1", "minifridge_1", 1, 1), place("bowl_2", "bottle_1", 1, 1)]
        actions, stopped = refine(env, subgoals, ExpertPlanner())
        assert [a.op for a in actions] == ["pick", "place"]  # the first subgoal, refined
        assert stopped.line == "place(bowl_2, bottle_1, 1, 1)"
        assert "no collision-free placement of bowl_2 in or on bottle_1" in stopped.reason


@pytest.fixture(scope="module")
def server():
    with serve(FAST_DOWNWARD) as server:
        yield server


def test_over_a_real_endpoint_it_succeeds_where_the_endpoint_alone_fails(server):
    # Fast Downward alone fails this instance by geometry (test_baseline_fast_downward); as VLM-TAMP's subgoal
    # proposer it gives the right subgoals, and the refiner finds the places.
    instance = tight_fridge()
    tamp = VlmTampPlanner.from_config(PlannerConfig(endpoints=(server.url,), planner="fast-downward"))
    assert tamp.label() == "VLM-TAMP (fast-downward)" and tamp.identity()["vlm"]["planner_kind"] == "fast_downward"
    with KitchenEnv(instance) as env:
        episode = Episode(index=0, episode_id="custom/0", suite="custom/hand_built", planner_seed=7, instance=instance,
                          env=env)
        for step in range(4):
            reply = tamp.plan(env.observe(), episode, step)
            response = reply.response
            assert response.planner == "fast-downward" and response.usage.completion_tokens == 0
            assert response.trace.startswith("Answer:") and response.invalid_actions == []
            assert env.step(response.actions[0]).ok
        assert env.success()
    tamp.close()


def test_eval_runs_it_by_name(server, tmp_path):
    out = tmp_path / "tamp"
    summary = run_eval(EvalConfig(suite="containment/id", episodes=1, out=out, workers=1, progress=False,
                                  harness_planner="vlm_tamp", planner=PlannerConfig(endpoints=(server.url,))))
    manifest = read_manifest(out)
    assert manifest.kind == "vlm_tamp" and manifest.label == "VLM-TAMP (fast-downward)"
    assert manifest.planner_info["privileged"] and manifest.planner_info["vlm"]["planner"] == "fast-downward"
    [episode] = read_episodes(out)
    assert episode.success and summary["success_rate"] == 1.0
    assert episode.steps == episode.expert_plan_length  # every refined first action succeeded
