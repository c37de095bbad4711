"""The LLM expander against an OpenAI-compatible chat endpoint on loopback (real HTTP, the openai client): valid
replies are used and cached, every kind of bad reply or transport failure falls back to the deterministic expander
and is counted."""

from __future__ import annotations

import json
import re
import socket
import threading
import time

import pytest
import uvicorn
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from apivot_client.task_language import parse_goal
from sim_harness.datagen.expand import StepView, TemplateExpander
from sim_harness.datagen.llm_expand import EXPANSION_PROMPT, LLMExpander, LLMExpanderConfig, build_prompt, validate_reply
from sim_harness.datagen.skeleton import PlacementMetrics, Subgoal

GOAL = parse_goal("Place bowl_1 and bowl_2 inside minifridge_1.")
STEPS = [
    StepView(
        Subgoal(kind="open", purpose="satisfy_precondition", constraint_type="symbolic_precondition", tightness=0.0,
                object="minifridge_1", actions=(0,)),
        visual_thought=False,
    ),
    StepView(
        Subgoal(kind="place", placement="goal_placement", purpose="advance_task",
                constraint_type="future_geometric_feasibility", tightness=0.8, object="bowl_1", target="minifridge_1",
                source="counter_1", actions=(1, 2), remaining_goal_objects=("bowl_2",),
                metrics=PlacementMetrics(target="minifridge_1", target_free_area_before=0.09, object_footprint=0.02,
                                         target_free_area_after=0.07, remaining_goal_footprint=0.056)),
        visual_thought=True,
    ),
]


class Endpoint:
    """An OpenAI-compatible /v1/chat/completions whose reply is chosen by ``mode``."""

    def __init__(self) -> None:
        self.mode = "valid"
        self.prompts: list[str] = []
        app = FastAPI()

        @app.post("/v1/chat/completions")
        async def complete(request: Request):
            body = await request.json()
            prompt = body["messages"][-1]["content"]
            self.prompts.append(prompt)
            if self.mode == "http500":
                return JSONResponse({"error": {"message": "overloaded"}}, status_code=500)
            n = len(re.findall(r"^Step \d+:$", prompt.split("Now generate reasoning for the following steps.")[1], re.M))
            entries = [{"step_index": i, "reasoning": f"I handle step {i} of the plan carefully."} for i in range(n)]
            entries[-1]["reasoning"] += " The task is complete, so I will output the final answer."
            content = {
                "valid": json.dumps(entries),
                "fenced": "```json\n" + json.dumps(entries) + "\n```",
                "bad_json": json.dumps(entries)[:-3],
                "wrong_count": json.dumps(entries[:-1]),
                "wrong_index": json.dumps([{**e, "step_index": e["step_index"] + 1} for e in entries]),
                "markup": json.dumps([{**e, "reasoning": e["reasoning"] + " Step 9: done"} for e in entries]),
            }[self.mode]
            return {
                "id": "chatcmpl-1",
                "object": "chat.completion",
                "created": int(time.time()),
                "model": body["model"],
                "choices": [{"index": 0, "finish_reason": "stop", "message": {"role": "assistant", "content": content}}],
                "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2},
            }

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> "Endpoint":
        self.thread.start()
        deadline = time.time() + 10
        while not self.server.started:
            assert time.time() < deadline, "the loopback endpoint did not start"
            time.sleep(0.02)
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(5)

    def config(self) -> LLMExpanderConfig:
        return LLMExpanderConfig(base_url=f"http://127.0.0.1:{self.port}/v1", model="expander-test", max_retries=0,
                                 timeout_s=10, concurrency=2)


@pytest.fixture(scope="module")
def endpoint():
    with Endpoint() as ep:
        yield ep


@pytest.fixture(autouse=True)
def api_key(monkeypatch):
    monkeypatch.setenv("APIVOT_EXPANDER_API_KEY", "test-key")


def test_the_prompt_is_the_seeds_with_the_steps_inserted():
    prompt = build_prompt(GOAL, STEPS)
    head, tail = EXPANSION_PROMPT.split("{INSERT STEPS FOR A GIVEN TRACE}")
    assert prompt.startswith(head) and prompt.endswith(tail)
    assert "For EACH step, write 2-3 sentences of reasoning that follow this structure:" in prompt
    assert "For the FINAL step only, append one additional closing sentence." in prompt
    assert "Step 1:\nAction: Move bowl_1 into minifridge_1\n" in prompt
    assert "Constraint type: future_geometric_feasibility\nModality: Text_image_post" in prompt
    assert "Step 0:\nAction: Open minifridge_1\n" in prompt and "Modality: Text\n" in prompt


def test_valid_replies_are_used_and_cached(endpoint, tmp_path):
    endpoint.mode = "valid"
    cache = tmp_path / "cache.jsonl"
    expander = LLMExpander(endpoint.config(), TemplateExpander(0), cache_path=cache)
    jobs = [(f"e{i}", GOAL, STEPS, "apivot") for i in range(3)]
    texts = expander.expand_all(jobs)
    assert texts[0][0] == "I handle step 0 of the plan carefully."
    assert texts[0][1].endswith("I will output the final answer.")
    assert expander.report()["calls"] == 3 and expander.report()["fallbacks"] == 0
    again = LLMExpander(endpoint.config(), TemplateExpander(0), cache_path=cache)
    calls_before = len(endpoint.prompts)
    assert again.expand("e1", GOAL, STEPS, "apivot") == texts[1]
    assert len(endpoint.prompts) == calls_before and again.report()["cache_hits"] == 1


def test_a_fenced_json_reply_is_accepted(endpoint):
    endpoint.mode = "fenced"
    expander = LLMExpander(endpoint.config(), TemplateExpander(0))
    assert expander.expand("e", GOAL, STEPS, "apivot")[0] == "I handle step 0 of the plan carefully."
    assert expander.fallbacks == 0


@pytest.mark.parametrize(
    "mode, reason",
    [
        ("bad_json", "invalid_json"),
        ("wrong_count", "wrong_step_count"),
        ("wrong_index", "wrong_step_index"),
        ("markup", "trace_markup"),
        ("http500", "InternalServerError"),
    ],
)
def test_every_failure_falls_back_to_the_deterministic_expander_and_is_counted(endpoint, mode, reason):
    endpoint.mode = mode
    expander = LLMExpander(endpoint.config(), TemplateExpander(5))
    texts = expander.expand("e1", GOAL, STEPS, "apivot")
    assert texts == TemplateExpander(5).expand("e1", GOAL, STEPS, "apivot")
    assert expander.report()["fallbacks"] == 1
    assert expander.report()["fallback_reasons"] == {reason: 1}


def test_an_unreachable_endpoint_falls_back():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens here once the socket closes
    config = LLMExpanderConfig(base_url=f"http://127.0.0.1:{port}/v1", model="m", max_retries=0, timeout_s=2)
    expander = LLMExpander(config, TemplateExpander(0))
    assert expander.expand("e", GOAL, STEPS, "apivot") == TemplateExpander(0).expand("e", GOAL, STEPS, "apivot")
    assert expander.report()["fallback_reasons"] == {"APIConnectionError": 1}


def test_a_missing_api_key_is_a_clear_error(monkeypatch, endpoint):
    monkeypatch.delenv("APIVOT_EXPANDER_API_KEY")
    with pytest.raises(ValueError, match="APIVOT_EXPANDER_API_KEY"):
        LLMExpander(endpoint.config(), TemplateExpander(0))


def test_validation_names_the_problem():
    good = [{"step_index": 0, "reasoning": "I open it."}, {"step_index": 1, "reasoning": "I place it. Done."}]
    assert validate_reply(json.dumps(good), 2) == ["I open it.", "I place it. Done."]
    for reply, kind in [
        ("{}", "not_a_list"),
        (json.dumps(good[:1]), "wrong_step_count"),
        (json.dumps([good[0], {"step_index": "1", "reasoning": "x"}]), "wrong_step_index"),
        (json.dumps([good[0], {"step_index": 1}]), "bad_entry"),
        (json.dumps([good[0], {"step_index": 1, "reasoning": "  "}]), "empty_reasoning"),
        (json.dumps([good[0], {"step_index": 1, "reasoning": "x <|vt_pad|>"}]), "trace_markup"),
        (json.dumps([good[0], {"step_index": 1, "reasoning": "ok\nAnswer: pick(bowl_1)"}]), "trace_markup"),
    ]:
        with pytest.raises(ValueError) as info:
            validate_reply(reply, 2)
        assert info.value.kind == kind, reply
