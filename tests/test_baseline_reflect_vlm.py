"""Reflect-VLM-style planning: a real /plan endpoint proposes, the simulator rolls the proposal out in a private copy
of the scene, and the endpoint is asked again with what the rollout met."""

from __future__ import annotations

import re
from pathlib import Path

import httpx
import pytest

from apivot_client.models import Action
from planner.grammar import parse_action_line
from sim_harness.baselines.reflect_vlm import ReflectVlmPlanner, reflection_lines, roll_out
from sim_harness.env import KitchenEnv
from sim_harness.evaluation.planners import Episode, PlannerConfig, PlannerConfigError
from sim_harness.evaluation.runlog import read_manifest, read_steps
from sim_harness.evaluation.runner import EvalConfig, run_eval

from test_baseline_vlm_tamp import tight_fridge
from test_server_common import serve

FAST_DOWNWARD = Path(__file__).resolve().parents[1] / "checkpoints" / "fast-downward"


def test_the_rollout_stops_at_the_first_failing_action_and_leaves_the_scene_alone():
    plan = [Action(op="pick", object="bowl_1"),
            Action(op="place", object="bowl_1", target="minifridge_1", point=(0, 0)),
            Action(op="pick", object="bowl_2")]
    with KitchenEnv(tight_fridge()) as env:
        before = env.save_state()
        rollout = roll_out(env, plan)
        assert env.save_state() == before
    assert rollout.executed == 1 and rollout.failure.startswith("place(bowl_1, minifridge_1, 0, 0) fails: ")
    assert "bowl_1 is held" in rollout.facts and not rollout.success
    lines = reflection_lines(rollout)
    assert lines[0].startswith("The next 3 steps planned are [pick(bowl_1), place(bowl_1, minifridge_1, 0, 0)")
    assert lines[1] == f"If the plan were executed in order, after [pick(bowl_1)] the next action would fail: {rollout.failure}"
    assert "In that future state, bowl_1 is held" in lines
    assert lines[-1].startswith("Choose the immediate next action")


@pytest.fixture(scope="module")
def server():
    with serve(FAST_DOWNWARD) as server:
        yield server


def _plan_requests(url: str) -> float:
    metrics = httpx.get(url + "/metrics").text
    return sum(float(m) for m in re.findall(r'^apivot_requests_total\{[^}]*route="/plan"[^}]*\} (\S+)$', metrics, re.M))


def test_a_failing_proposal_is_reflected_on_with_its_failure(server):
    """Fast Downward proposes a plan whose place does not fit this fridge (it picks points at random); the rollout
    meets that failure and the second call carries it."""
    instance = tight_fridge()
    planner = ReflectVlmPlanner.from_config(PlannerConfig(endpoints=(server.url,), planner="fast-downward",
                                                          options={"n": "5"}))
    assert planner.describe()["privileged"] and planner.label() == "Reflect-VLM (fast-downward)"
    with KitchenEnv(instance) as env:
        episode = Episode(index=0, episode_id="custom/0", suite="custom/hand_built", planner_seed=7, instance=instance,
                          env=env)
        failed = 0
        for step in range(6):
            calls = _plan_requests(server.url)
            reply = planner.plan(env.observe(), episode, step)
            assert _plan_requests(server.url) - calls == 2  # the proposal, then the reflection
            trace = reply.response.trace
            proposal = re.match(r"\[proposal\] (.*)", trace).group(1)
            actions = list(reply.response.actions)
            with env.snapshot():  # the same rollout, recomputed here from what was proposed
                names = [o.name for o in env.observe().objects]
                rollout = roll_out(env, [parse_action_line(line.strip(), names)
                                         for line in re.split(r", (?=[a-z]+\()", proposal)])
            assert "\n".join(reflection_lines(rollout)) in trace
            failed += rollout.failure is not None
            if not env.step(actions[0]).ok:
                break
        assert failed >= 1
    planner.close()


def test_bad_options_are_refused(server):
    with pytest.raises(PlannerConfigError, match="n >= 1"):
        ReflectVlmPlanner.from_config(PlannerConfig(endpoints=(server.url,), options={"n": "0"}))
    with pytest.raises(PlannerConfigError, match="integers"):
        ReflectVlmPlanner.from_config(PlannerConfig(endpoints=(server.url,), options={"rounds": "two"}))


def test_eval_runs_it_by_name(server, tmp_path):
    out = tmp_path / "reflect"
    run_eval(EvalConfig(suite="containment/id", episodes=1, out=out, workers=1, progress=False,
                        harness_planner="reflect_vlm", planner=PlannerConfig(endpoints=(server.url,))))
    manifest = read_manifest(out)
    assert manifest.kind == "reflect_vlm" and manifest.planner_info["privileged"]
    assert all("[proposal]" in s.trace for s in read_steps(out) if s.response_id)
