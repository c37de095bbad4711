"""Bounded work per request against the real model runtime (tiny, untrained Qwen3-VL checkpoints) over real HTTP on
loopback: degenerate sampling values, the prompt-token limit, the deadline inside the prefill, a client that goes
away, the drain at shutdown, and checkpoint verification."""

import asyncio
import dataclasses
import shutil
import socket
import threading
import time
from pathlib import Path
from typing import Callable

import httpx
import pytest

from apivot_client import PlannerClient, ServiceUnavailableError
from apivot_client.models import ErrorBody, PlanResponse
from planner.tiny import TinySpec, build_tiny_checkpoint

from test_server_common import (GOAL, OBJECTS, RANDOM_CHECKPOINT, frames_left_in_cycles, plan_body, png_b64, png_bytes,
                                serve)

SHORT = {"max_new_tokens": 16}
LONG = {"max_new_tokens": 8192, "mode": "never"}  # greedy, no visual thoughts: far longer than any test waits


def long_constraints(n: int) -> list[str]:
    """n constraints of 500 characters (the schema's most) that the tiny tokenizer splits into ~500 tokens each."""
    return [((f"x{i} qz ") * 80)[:500] for i in range(n)]


def in_flight(url: str, planner: str) -> float:
    for line in httpx.get(url + "/metrics").text.splitlines():
        if line.startswith(f'apivot_in_flight{{planner="{planner}"}}'):
            return float(line.rsplit(" ", 1)[1])
    return 0.0


def wait_until(condition: Callable[[], bool], what: str, timeout_s: float = 30.0) -> float:
    """Seconds until ``condition()`` holds."""
    started = time.monotonic()
    while not condition():
        assert time.monotonic() - started < timeout_s, f"never {what}"
        time.sleep(0.01)
    return time.monotonic() - started


def wait_for_in_flight(url: str, planner: str, count: int, timeout_s: float = 30.0) -> float:
    """Seconds until the planner has exactly ``count`` calls admitted."""
    return wait_until(lambda: in_flight(url, planner) == count, f"{count} calls in flight", timeout_s)


def code_of(response: httpx.Response) -> str:
    return ErrorBody.model_validate(response.json()).error.code


@pytest.fixture(scope="module")
def server(tiny_checkpoint):
    with serve(tiny_checkpoint, f"floor={RANDOM_CHECKPOINT}") as server:
        server.planner = httpx.get(server.url + "/planners").json()["default"]
        yield server


# -- sampling values ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "sampling",
    [{"temperature": 1e-300}, {"temperature": 5e-324}, {"temperature": 1.0, "top_p": 1e-300},
     {"temperature": 2.0, "top_p": 5e-324}, {"temperature": 1e-300, "top_p": 1e-300}],
    ids=["temperature-1e-300", "temperature-denormal", "top-p-1e-300", "top-p-denormal", "both"],
)
def test_degenerate_sampling_values_decode_greedily(server, sampling):
    greedy = httpx.post(server.url + "/plan", json=plan_body(**SHORT), timeout=60).json()
    response = httpx.post(server.url + "/plan", json=plan_body(seed=3, **SHORT, **sampling), timeout=60)
    assert response.status_code == 200, response.text
    assert response.json()["trace"] == greedy["trace"]


def test_degenerate_sampling_values_on_the_openai_route(server):
    from planner.prompts import build_prompt
    from apivot_client.models import SceneObject

    prompt = build_prompt("apivot", goal=GOAL, objects=[SceneObject.model_validate(o) for o in OBJECTS])
    body = {"model": server.planner, "max_tokens": 16, "temperature": 1e-300, "top_p": 1e-300, "messages": [
        {"role": "user", "content": [{"type": "text", "text": prompt},
                                     {"type": "image_url", "image_url": {"url": "data:image/png;base64," + png_b64()}}]}]}
    response = httpx.post(server.url + "/v1/chat/completions", json=body, timeout=60)
    assert response.status_code == 200, response.text


@pytest.mark.parametrize("size", [(300, 1), (16, 4000)], ids=["300x1", "16x4000"])
def test_an_image_the_processor_cannot_resize_is_a_400(server, size):
    response = httpx.post(server.url + "/plan", json=plan_body(image=png_b64(size), **SHORT), timeout=60)
    assert response.status_code == 400 and code_of(response) == "invalid_image"
    assert "200 times" in response.json()["error"]["message"]


@pytest.mark.parametrize("size", [(200, 1), (1, 200)], ids=["200x1", "1x200"])
def test_an_aspect_ratio_of_200_is_planned_for(server, size):
    assert httpx.post(server.url + "/plan", json=plan_body(image=png_b64(size), **SHORT), timeout=60).status_code == 200


# -- the prompt-token limit --------------------------------------------------------------------------------------


def test_a_prompt_longer_than_the_context_is_refused_before_the_prefill(server):
    started = time.monotonic()
    response = httpx.post(server.url + "/plan", json=plan_body(constraints=long_constraints(72), **SHORT), timeout=60)
    seconds = time.monotonic() - started
    assert response.status_code == 422 and code_of(response) == "prompt_too_long"
    message = response.json()["error"]["message"]
    assert "over this planner's limit of 32752" in message  # the tiny model's context, 32768, less 16 to generate
    assert seconds < 3.0  # tokenizing only: a 36k-token prefill alone takes several seconds on 2 cores
    assert in_flight(server.url, server.planner) == 0


def test_a_refused_call_is_freed_when_answered_not_at_a_later_garbage_collection(server):
    """A planner's error re-raised through the service (here the prompt-token limit) must not sit in a reference
    cycle: under load one kept the planner's tensors for minutes (bench/soak.py: resident memory +25 %, a sawtooth)."""
    body = plan_body(constraints=long_constraints(72), **SHORT)
    with frames_left_in_cycles() as cyclic:
        response = httpx.post(server.url + "/plan", json=body, timeout=60)
        assert response.status_code == 422 and code_of(response) == "prompt_too_long"
    assert cyclic == set()


def test_the_generation_budget_counts_against_the_context(server):
    body = plan_body(constraints=long_constraints(52), max_new_tokens=8192)  # ~27k prompt tokens + 8192 > 32768
    response = httpx.post(server.url + "/plan", json=body, timeout=60)
    assert response.status_code == 422 and code_of(response) == "prompt_too_long"
    assert "over this planner's limit of 24576" in response.json()["error"]["message"]  # 32768 - 8192


def test_a_configured_prompt_token_limit(tiny_checkpoint):
    with serve(tiny_checkpoint, max_prompt_tokens=100) as limited:
        response = httpx.post(limited.url + "/plan", json=plan_body(**SHORT), timeout=60)
    assert response.status_code == 422 and code_of(response) == "prompt_too_long"
    assert "limit of 100" in response.json()["error"]["message"]


# -- the deadline inside the prefill -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def deep_checkpoint(tmp_path_factory) -> Path:
    """The tiny model with 8 decoder layers: a long prompt's prefill takes seconds, one layer of it ~1/8."""
    spec = TinySpec.load()
    spec = dataclasses.replace(spec, text_config={**spec.text_config, "num_hidden_layers": 8}, name="tiny-deep")
    return build_tiny_checkpoint(tmp_path_factory.mktemp("deep") / "tiny-deep", spec)


@pytest.mark.slow
def test_a_long_prefill_stops_at_the_deadline_and_frees_the_worker(deep_checkpoint):
    timeout_s = 1.0
    # ~16.5k prompt tokens: the whole prefill takes ~7 s on a quiet 2-core machine (8 layers); it is one forward.
    body = plan_body(constraints=long_constraints(32), max_new_tokens=1)
    with serve(deep_checkpoint, request_timeout_s=timeout_s) as server:
        started = time.monotonic()
        response = httpx.post(server.url + "/plan", json=body, timeout=120)
        assert response.status_code == 504 and code_of(response) == "deadline_exceeded"
        assert time.monotonic() - started < timeout_s + 1
        wait_for_in_flight(server.url, "tiny-deep", 0, timeout_s=120)
        held_s = time.monotonic() - started - timeout_s  # how long the worker ran past the deadline
        quick = httpx.post(server.url + "/plan", json=plan_body(max_new_tokens=2), timeout=60)
        assert quick.status_code == 200 and quick.json()["timing"]["queue_ms"] < 500  # the next call gets it at once
    # The baseline, on the same machine now: the whole prefill of the same prompt, under a deadline it meets.
    with serve(deep_checkpoint, request_timeout_s=300) as patient:
        full_s = httpx.post(patient.url + "/plan", json=body, timeout=300).json()["timing"]["prefill_ms"] / 1e3
    # One layer is 1/8 of it; without the hooks the worker would run to the end of the prefill.
    assert held_s < 0.5 * full_s, f"held {held_s:.1f} s past the deadline; the whole prefill takes {full_s:.1f} s"


# -- a client that goes away -------------------------------------------------------------------------------------


def _start_and_abandon(url: str, body: dict) -> None:
    """Send a plan request on a raw connection and close it without reading the answer."""
    host, port = url.removeprefix("http://").split(":")
    payload = httpx.Request("POST", url + "/plan", json=body).content
    conn = socket.create_connection((host, int(port)), timeout=10)
    conn.sendall(f"POST /plan HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n"
                 f"Content-Length: {len(payload)}\r\n\r\n".encode() + payload)
    return conn


def test_a_client_that_disconnects_frees_the_worker_at_the_next_step(server):
    conn = _start_and_abandon(server.url, plan_body(**LONG))
    wait_for_in_flight(server.url, server.planner, 1)
    time.sleep(0.3)  # decoding
    conn.close()
    assert wait_for_in_flight(server.url, server.planner, 0, timeout_s=10) < 2.0
    quick = httpx.post(server.url + "/plan", json=plan_body(**SHORT), timeout=60)
    assert quick.status_code == 200 and quick.json()["timing"]["queue_ms"] < 500
    recorded = 'apivot_requests_total{planner="%s",route="/plan",status="499"}' % server.planner
    assert recorded in httpx.get(server.url + "/metrics").text


def test_a_queued_call_whose_client_left_never_runs(server):
    first = _start_and_abandon(server.url, plan_body(**LONG))
    wait_for_in_flight(server.url, server.planner, 1)
    second = _start_and_abandon(server.url, plan_body(**LONG))
    wait_for_in_flight(server.url, server.planner, 2)
    second.close()
    wait_for_in_flight(server.url, server.planner, 1, timeout_s=10)  # the waiting one left the queue
    first.close()
    wait_for_in_flight(server.url, server.planner, 0, timeout_s=10)


# -- admission before the image ----------------------------------------------------------------------------------


def test_a_full_queue_refuses_before_decoding_the_image(tiny_checkpoint):
    with serve(tiny_checkpoint, queue_size=1) as server:
        planner = httpx.get(server.url + "/planners").json()["default"]
        holder = _start_and_abandon(server.url, plan_body(**LONG))
        wait_for_in_flight(server.url, planner, 1)

        async def burst():
            # An image that is not even valid: refused with 503 (never a 400), so nothing looked at it.
            async with httpx.AsyncClient(base_url=server.url, timeout=60) as client:
                return await asyncio.gather(*(client.post("/plan", json=plan_body(image="!!not base64!!"))
                                              for _ in range(20)))

        started = time.monotonic()
        responses = asyncio.run(burst())
        seconds = time.monotonic() - started
        holder.close()
    assert [r.status_code for r in responses] == [503] * 20
    assert {code_of(r) for r in responses} == {"queue_full"}
    assert seconds < 5.0


# -- the client's Retry-After ------------------------------------------------------------------------------------


def test_the_client_waits_the_whole_retry_after_and_gives_up_on_a_longer_one(tiny_checkpoint):
    with serve(tiny_checkpoint, queue_size=1, request_timeout_s=3.0) as server:
        planner = httpx.get(server.url + "/planners").json()["default"]
        holder = threading.Thread(target=httpx.post, args=(server.url + "/plan",),
                                  kwargs={"json": plan_body(**LONG), "timeout": 60})
        holder.start()
        wait_for_in_flight(server.url, planner, 1)
        refused = httpx.post(server.url + "/plan", json=plan_body(**SHORT))
        retry_after = float(refused.headers["retry-after"])
        assert retry_after >= 1

        # Retry-After over what the caller will wait: raised at once, no sleep.
        with PlannerClient(server.url, max_retries=5, max_retry_after_s=retry_after / 2) as impatient:
            started = time.monotonic()
            with pytest.raises(ServiceUnavailableError) as full:
                impatient.plan(png_bytes(), GOAL, OBJECTS, **SHORT)
            assert time.monotonic() - started < 0.5 and full.value.retry_after == retry_after

        # Its own backoff capped at 0.05 s, yet it waits what the server asked for (not the cap) and gets in.
        with PlannerClient(server.url, max_retries=8, backoff_s=0.05, max_backoff_s=0.05) as patient:
            started = time.monotonic()
            plan = patient.plan(png_bytes(), GOAL, OBJECTS, **SHORT)
            waited = time.monotonic() - started
        holder.join()
    assert plan.usage.completion_tokens > 0 and waited >= retry_after


# -- the drain at shutdown ---------------------------------------------------------------------------------------


def test_shutdown_drains_what_fits_in_the_grace_period_and_answers_the_rest_503(tiny_checkpoint):
    grace_s = 2.0
    results: dict[str, httpx.Response] = {}

    def post(name: str, body: dict) -> None:
        results[name] = httpx.post(server.url + "/plan", json=body, timeout=60)

    with serve(tiny_checkpoint, shutdown_grace_s=grace_s) as server:
        planner = httpx.get(server.url + "/planners").json()["default"]
        calls = [threading.Thread(target=post, args=("short", plan_body(max_new_tokens=64, mode="never")))]
        calls += [threading.Thread(target=post, args=(f"long{i}", plan_body(**LONG))) for i in range(3)]
        calls[0].start()
        # On a loaded machine this thread may not poll again before the short call has finished: then it was admitted.
        wait_until(lambda: in_flight(server.url, planner) == 1 or "short" in results, "the short call admitted")
        for call in calls[1:]:
            call.start()
        wait_until(lambda: in_flight(server.url, planner) == 4 - ("short" in results), "the three long calls admitted")
        started = time.monotonic()
        server.stop()  # what SIGTERM does
        stopped_s = time.monotonic() - started
        for call in calls:
            call.join()
    assert results["short"].status_code == 200
    PlanResponse.model_validate(results["short"].json())
    for name in ("long0", "long1", "long2"):
        response = results[name]
        assert response.status_code == 503 and response.headers["content-type"] == "application/json"
        assert code_of(response) == "shutting_down" and response.headers["retry-after"] == "2"
    assert grace_s - 0.5 < stopped_s < grace_s + 3


# -- checkpoint verification -------------------------------------------------------------------------------------


def test_verified_checkpoints_load_and_a_corrupted_weight_file_stops_the_server(tiny_checkpoint, tmp_path):
    with serve(tiny_checkpoint, verify_checkpoints=True) as verified:
        assert httpx.get(verified.url + "/ready").status_code == 200

    corrupted = shutil.copytree(tiny_checkpoint, tmp_path / "corrupted")
    weights = corrupted / "base" / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-100] ^= 0xFF  # a tensor byte: the header, and so the load, stay intact
    weights.write_bytes(bytes(data))

    with serve(corrupted, ready=False) as unverified:  # without the flag it loads (identified by its hash only)
        deadline = time.monotonic() + 60
        while httpx.get(unverified.url + "/ready").status_code != 200:
            assert time.monotonic() < deadline
            time.sleep(0.05)
    with serve(corrupted, ready=False, verify_checkpoints=True) as refused:
        deadline = time.monotonic() + 60
        while (response := httpx.get(refused.url + "/ready")).json()["error"]["message"] == "planners are still loading":
            assert time.monotonic() < deadline
            time.sleep(0.05)
    assert response.status_code == 503
    assert "base/model.safetensors: contents differ from when it was saved" in response.json()["error"]["message"]
