"""A text-prompt VLM baseline is any checkpoint with prompt style ``text`` (the seed's Qwen3-VL-8B-Instruct baseline
is the base model with no adapter): prompted with the seed's text-only prompt, parsed by the same grammar, end to end
through the real server and the evaluator. Here with a tiny, untrained Qwen3-VL."""

from __future__ import annotations

from dataclasses import replace

import pytest

from apivot_client.models import PlanRequest
from planner.grammar import parse_output
from planner.prompts import build_prompt
from planner.registry import load_planner
from planner.tiny import TinySpec, build_tiny_checkpoint
from sim_harness.env import KitchenEnv
from sim_harness.evaluation.loop import EpisodeLimits
from sim_harness.evaluation.planners import PlannerConfig
from sim_harness.evaluation.runlog import read_episodes, read_manifest, read_steps
from sim_harness.evaluation.runner import EvalConfig, run_eval
from sim_harness.suites import make_instance

from test_server_common import GOAL, OBJECTS, serve


@pytest.fixture(scope="module")
def text_checkpoint(tmp_path_factory):
    spec = replace(TinySpec.load(), prompt_style="text", name="tiny-text")
    return build_tiny_checkpoint(tmp_path_factory.mktemp("checkpoints") / "tiny-text", spec, seed=0)


def test_the_checkpoint_is_prompted_with_the_seeds_text_only_prompt(text_checkpoint):
    planner = load_planner(text_checkpoint)
    request = PlanRequest(goal=GOAL, image="-", objects=OBJECTS, constraints=["minifridge_1 door is closed"])
    assert planner.info().prompt_style == "text"
    assert planner.prompt(request) == build_prompt("text", goal=GOAL, objects=request.objects,
                                                   constraints=request.constraints)


def test_through_the_server_and_the_evaluator(text_checkpoint, tmp_path):
    out = tmp_path / "text"
    with serve(text_checkpoint) as server:
        run_eval(EvalConfig(suite="sorting/id", episodes=1, out=out, workers=1, progress=False,
                            planner=PlannerConfig(endpoints=(server.url,), max_new_tokens=48),
                            limits=EpisodeLimits(max_steps=2)))
    [info] = read_manifest(out).planner_info["endpoints"][0]["planners"]["planners"]
    assert info["prompt_style"] == "text" and info["kind"] == "model"
    steps = read_steps(out)
    [episode] = read_episodes(out)
    # a greedy model that failed its first step would be asked the very same request again: the episode ends there
    assert len(steps) == 2 or (len(steps) == 1 and episode.failure_reason == "repeated_failure")
    assert all(s.usage.completion_tokens > 0 and s.trace for s in steps)
    with KitchenEnv(make_instance("sorting/id", 0)) as env:
        names = [o.name for o in env.observe().objects]
    parsed = parse_output(steps[0].trace, names, style="text")  # what the server returned is the text grammar's
    assert steps[0].returned_actions == [str(a) for a in parsed.actions]
    assert steps[0].invalid_actions == parsed.invalid_actions
