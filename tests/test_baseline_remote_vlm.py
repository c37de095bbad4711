"""The remote-VLM planner against a real OpenAI-compatible peer: this project's own server on loopback, through the
official openai client (POST /v1/chat/completions)."""

from __future__ import annotations

from pathlib import Path

import pytest

from apivot_client import PlannerClient, build_request
from sim_harness.baselines.remote_vlm import RemoteVlmPlanner
from sim_harness.env import KitchenEnv
from sim_harness.evaluation.planners import Episode, PlannerConfig, PlannerConfigError
from sim_harness.evaluation.runlog import read_episodes, read_manifest
from sim_harness.evaluation.runner import EvalConfig, run_eval
from sim_harness.suites import hand_built

from test_harness_actions import bowl, containment, kitchen
from test_server_common import serve

FAST_DOWNWARD = Path(__file__).resolve().parents[1] / "checkpoints" / "fast-downward"
KEY = "sk-loopback"
KEY_ENV = "APIVOT_TEST_REMOTE_KEY"


@pytest.fixture(scope="module")
def server(tiny_checkpoint):
    with serve(FAST_DOWNWARD, f"tiny={tiny_checkpoint}", api_key=KEY) as server:
        yield server


@pytest.fixture
def key_in_env(monkeypatch):
    monkeypatch.setenv(KEY_ENV, KEY)


def remote(server, model: str, **settings) -> RemoteVlmPlanner:
    options = {"api_key_env": KEY_ENV, **settings.pop("options", {})}
    return RemoteVlmPlanner.from_config(PlannerConfig(endpoints=(server.url + "/v1",), planner=model, options=options,
                                                      **settings))


@pytest.fixture
def episode():
    instance = hand_built(kitchen(bowl("bowl_1", 0.25, -0.35, radius=0.05), door_open=False), containment("bowl_1"))
    with KitchenEnv(instance) as env:
        yield Episode(index=0, episode_id="custom/0", suite="custom/hand_built", planner_seed=11, instance=instance,
                      env=env)


def direct_plan(server, observation, **options):
    """The same observation through POST /plan, as the endpoint planner sends it."""
    request = build_request(observation.rgb, observation.goal, list(observation.objects),
                            constraints=list(observation.constraints), n_arms=observation.n_arms, **options)
    with PlannerClient(server.url, api_key=KEY) as client:
        return client.send(request)


def test_a_call_round_trips_through_the_openai_route(server, key_in_env, episode):
    planner = remote(server, "fast-downward")
    observation = episode.env.observe()
    reply = planner.plan(observation, episode, 3)
    expected = direct_plan(server, observation, planner="fast-downward", seed=episode.call_seed(3))
    response = reply.response
    assert reply.error is None and response.trace == expected.trace
    assert response.actions == expected.actions and response.actions[0].op == "open"
    assert response.checkpoint.hash == expected.checkpoint.hash and response.planner == "fast-downward"
    assert response.usage.completion_tokens == 0 and response.timing.total_ms > 0
    planner.close()


def test_reasoning_tokens_come_from_the_api_usage(server, key_in_env, episode):
    planner = remote(server, "tiny", max_new_tokens=40, options={"thinking_budget": "12"})
    observation = episode.env.observe()
    response = planner.plan(observation, episode, 0).response
    expected = direct_plan(server, observation, planner="tiny", seed=episode.call_seed(0), max_new_tokens=40,
                           max_reasoning_tokens=12)
    assert response.trace == expected.trace
    usage, want = response.usage, expected.usage
    assert 0 < usage.reasoning_tokens == want.reasoning_tokens and usage.completion_tokens == want.completion_tokens
    assert usage.prompt_tokens == want.prompt_tokens and usage.answer_tokens == want.answer_tokens
    # the untrained model writes no 'Answer:' line in the text format: parsed, not crashed
    assert response.actions == [] and response.invalid_actions


def test_api_errors_are_failed_steps_and_bad_settings_are_named(server, key_in_env, episode, monkeypatch):
    reply = remote(server, "gpt-nope").plan(episode.env.observe(), episode, 0)
    assert reply.response is None and reply.error.startswith("API error 404")
    for settings, message in (
        ({"options": {"thinking_budget": "lots"}}, "thinking_budget must be a positive integer"),
        ({"options": {"extra_body": "[1]"}}, "extra_body must be a JSON object"),
        ({"options": {"temprature": "0"}}, "unknown option(s) temprature"),
        ({"api_key": "sk-wrong"}, "is not a usable chat-completions API"),
    ):
        with pytest.raises(PlannerConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
            remote(server, "fast-downward", **settings)
    monkeypatch.delenv(KEY_ENV)
    with pytest.raises(PlannerConfigError, match=f"set \\${KEY_ENV}"):
        remote(server, "fast-downward")


def test_eval_runs_it_by_name_and_keeps_the_key_out_of_the_run(server, key_in_env, tmp_path):
    out = tmp_path / "remote"
    config = PlannerConfig(endpoints=(server.url + "/v1",), planner="fast-downward", options={"api_key_env": KEY_ENV})
    run_eval(EvalConfig(suite="containment/id", episodes=1, out=out, workers=1, progress=False,
                        harness_planner="remote_vlm", planner=config))
    manifest = read_manifest(out)
    assert manifest.kind == "remote_vlm" and manifest.label == "fast-downward"
    assert manifest.planner_info["model"] == "fast-downward" and manifest.planner_info["prompt_style"] == "text"
    assert KEY not in (out / "manifest.json").read_text() and KEY not in (out / "steps.jsonl").read_text()
    [episode] = read_episodes(out)
    assert episode.planner_calls >= 1
