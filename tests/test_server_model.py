"""The service hosting the real model runtime (a tiny, untrained Qwen3-VL checkpoint) beside the Random planner:
the contract end to end, concurrency that does not interfere, a full queue (503) and a deadline (504)."""

import asyncio
import threading
import time

import httpx
import openai
import pytest

from apivot_client import PlannerClient, ServiceUnavailableError
from apivot_client.models import PlanResponse, SceneObject
from planner.manifest import Manifest, content_hash
from planner.prompts import build_prompt

from test_server_common import GOAL, OBJECTS, RANDOM_CHECKPOINT, plan_body, png_b64, png_bytes, serve

SHORT = {"max_new_tokens": 16}


@pytest.fixture(scope="module")
def server(tiny_checkpoint):
    with serve(tiny_checkpoint, f"floor={RANDOM_CHECKPOINT}") as server:
        yield server


def test_the_model_planner_answers_the_contract(server, tiny_checkpoint):
    planners = httpx.get(server.url + "/planners").json()
    model = planners["planners"][0]
    assert planners["default"] == model["name"] and model["kind"] == "model" and model["num_latent_tokens"] == 16
    response = httpx.post(server.url + "/plan", json=plan_body(**SHORT), timeout=60)
    assert response.status_code == 200
    plan = PlanResponse.model_validate(response.json())
    assert plan.planner == model["name"] and plan.checkpoint.hash == content_hash(tiny_checkpoint)
    assert plan.checkpoint.name == model["checkpoint"] == Manifest.load(tiny_checkpoint).name  # not a server path
    usage = plan.usage
    assert usage.prompt_tokens > usage.image_tokens > 0
    assert usage.completion_tokens == usage.reasoning_tokens + usage.answer_tokens <= SHORT["max_new_tokens"]
    # Untrained weights write arbitrary text: still a 200, with the unparsed answer reported, never dropped.
    assert plan.actions or plan.invalid_actions
    assert plan.timing.prefill_ms > 0 and plan.timing.decode_ms > 0
    assert plan.timing.total_ms >= plan.timing.prefill_ms + plan.timing.decode_ms
    again = httpx.post(server.url + "/plan", json=plan_body(**SHORT), timeout=60).json()
    assert again["trace"] == plan.trace  # greedy by default: the same request gives the same trace


def _outcome(plan: dict) -> tuple:
    return plan["trace"], plan["usage"], plan["invalid_actions"], plan["seed"]


def test_concurrent_sampled_requests_get_what_each_gets_alone(server):
    bodies = [plan_body(seed=seed, temperature=0.9, top_p=0.95, **SHORT) for seed in range(8)]
    bodies[7]["planner"] = "floor"  # a second planner's worker runs meanwhile
    alone = [_outcome(httpx.post(server.url + "/plan", json=b, timeout=60).json()) for b in bodies]

    async def together():
        async with httpx.AsyncClient(base_url=server.url, timeout=120) as client:
            return await asyncio.gather(*(client.post("/plan", json=b) for b in bodies))

    responses = asyncio.run(together())
    assert [r.status_code for r in responses] == [200] * 8
    assert [_outcome(r.json()) for r in responses] == alone
    assert len({o[0] for o in alone[:7]}) > 1  # the seeds do change the sampled traces


def test_the_openai_route_serves_the_model_planner(server):
    planner = httpx.get(server.url + "/planners").json()["default"]
    objects = [SceneObject.model_validate(o) for o in OBJECTS]
    prompt = build_prompt("apivot", goal=GOAL, objects=objects)
    client = openai.OpenAI(base_url=server.url + "/v1", api_key="unused", max_retries=0)
    completion = client.chat.completions.create(
        model=planner,
        max_tokens=SHORT["max_new_tokens"],
        messages=[{"role": "user", "content": [
            {"type": "text", "text": prompt},
            {"type": "image_url", "image_url": {"url": "data:image/png;base64," + png_b64()}},
        ]}],
    )
    plan = httpx.post(server.url + "/plan", json=plan_body(**SHORT), timeout=60).json()
    assert completion.choices[0].message.content == plan["trace"]
    assert completion.usage.prompt_tokens == plan["usage"]["prompt_tokens"] > 0
    assert completion.usage.completion_tokens == plan["usage"]["completion_tokens"]


def _in_flight(url: str, planner: str) -> float:
    for line in httpx.get(url + "/metrics").text.splitlines():
        if line.startswith(f'apivot_in_flight{{planner="{planner}"}}'):
            return float(line.rsplit(" ", 1)[1])
    return 0.0


def test_a_full_queue_is_a_503_with_retry_after_and_the_deadline_a_504(tiny_checkpoint):
    # The long call holds the slot this long: the patient client below must meet a full queue. Its 8,192 tokens take
    # about 15 s on this machine's CPU; 3 s leaves five times that margin (at 6 s one suite run here saw it finish).
    timeout_s = 3.0
    with serve(tiny_checkpoint, queue_size=1, request_timeout_s=timeout_s) as server:
        planner = httpx.get(server.url + "/planners").json()["default"]
        long_call = {}

        def run_long() -> None:
            started = time.monotonic()
            # Greedy, no visual thoughts, an 8192-token budget: far longer than the timeout on any machine.
            response = httpx.post(server.url + "/plan", json=plan_body(max_new_tokens=8192, mode="never"), timeout=60)
            long_call.update(response=response, seconds=time.monotonic() - started)

        worker = threading.Thread(target=run_long)
        worker.start()
        while _in_flight(server.url, planner) < 1:
            time.sleep(0.01)

        refused = httpx.post(server.url + "/plan", json=plan_body(**SHORT))
        assert refused.status_code == 503 and refused.json()["error"]["code"] == "queue_full"
        assert int(refused.headers["retry-after"]) >= 1
        with PlannerClient(server.url, max_retries=0) as impatient, pytest.raises(ServiceUnavailableError) as full:
            impatient.plan(png_bytes(), GOAL, OBJECTS, **SHORT)
        assert full.value.code == "queue_full" and full.value.retry_after >= 1

        # A patient client waits as told (Retry-After, not its own 0.05 s backoff) and gets in once the slot frees.
        with PlannerClient(server.url, max_retries=8, backoff_s=0.05) as patient:
            started = time.monotonic()
            plan = patient.plan(png_bytes(), GOAL, OBJECTS, **SHORT)
            waited = time.monotonic() - started
        worker.join()
        assert plan.usage.completion_tokens > 0 and waited >= 1.0

        late = long_call["response"]
        assert late.status_code == 504, (long_call["seconds"], late.json().get("usage"),
                                         late.json().get("finish_reason"))
        assert late.json()["error"]["code"] == "deadline_exceeded"
        assert timeout_s <= long_call["seconds"] < timeout_s + 2
        assert _in_flight(server.url, planner) == 0

