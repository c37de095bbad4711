"""POST /plan with "stream": true over real HTTP: the events rebuild the trace the final plan carries (rewinds
included), visual-thought markers point at their thoughts, refusals stay HTTP errors while failures after the
stream began arrive as an error event, and a reader that stops ends the call; the sync and async clients."""

from __future__ import annotations

import asyncio
import json
import time

import httpx
import pytest

from apivot_client import (
    AsyncPlannerClient,
    GatewayTimeoutError,
    PlannerClient,
    PlanRequest,
    PlanResponse,
    TraceDelta,
    VisualThoughtEvent,
)
from apivot_client.models import ErrorBody
from planner.prompts import build_prompt

from test_server_common import RANDOM_CHECKPOINT, frames_left_in_cycles, plan_body, serve
from test_server_limits import LONG, wait_for_in_flight
from test_training_common import ROOT

SHIPPED = ROOT / "checkpoints" / "apivot-tiny"
SAMPLE = json.loads((ROOT / "docs" / "sample_request.json").read_text())
# Mode always under this reasoning budget takes text back: a step marker written before its step's visual thought
# (rewound to insert the thought), and one the budget leaves no thought for (rewound and closed, which nothing
# follows: the stream must still say so). Adaptive mode never takes text back.
REWINDS = {"mode": "always", "max_new_tokens": 300, "max_reasoning_tokens": 100}
APPENDS_ONLY = {"mode": "adaptive", "max_new_tokens": 300}


@pytest.fixture(scope="module")
def server():
    with serve(SHIPPED, f"floor={RANDOM_CHECKPOINT}", max_batch_size=4, torch_threads=1) as server:
        yield server


def _replay(events) -> tuple[str, list[VisualThoughtEvent], PlanResponse, int]:
    """The trace the deltas build, the thoughts, the final plan and how many deltas took text back."""
    trace, thoughts, final, rewinds, settled = "", [], None, 0, 0
    for event in events:
        assert final is None, "the plan is the last event"
        if isinstance(event, TraceDelta):
            assert settled <= event.offset <= len(trace)  # nothing settled is ever taken back
            rewinds += event.offset < len(trace)
            trace = trace[: event.offset] + event.text
            assert settled <= event.settled <= len(trace)
            settled = event.settled
        elif isinstance(event, VisualThoughtEvent):
            thoughts.append(event)
        else:
            final = event
    assert isinstance(final, PlanResponse)
    return trace, thoughts, final, rewinds


@pytest.mark.parametrize("fields", [APPENDS_ONLY, {"mode": "always", "max_new_tokens": 300}, REWINDS])
def test_the_events_rebuild_the_trace_of_the_plan_they_end_with(server, fields):
    request = PlanRequest.model_validate({**SAMPLE, **fields})
    with PlannerClient(server.url) as client:
        trace, thoughts, final, rewinds = _replay(client.send_stream(request))
        plain = client.send(request)
    assert trace == final.trace == plain.trace and len(trace) > 200
    assert final.usage == plain.usage and final.actions == plain.actions
    if fields is APPENDS_ONLY:
        assert rewinds == 0
    if fields is REWINDS:
        assert rewinds >= 1
    assert [t.index for t in thoughts] == list(range(final.usage.visual_thoughts)) and thoughts
    for thought in thoughts:
        assert trace[thought.offset :].startswith("<|vt_start|>")
        assert thought.forced in (True, False) and not thought.oracle


def test_the_wire_format_is_server_sent_events(server):
    body = {**SAMPLE, "max_new_tokens": 40, "stream": True}
    with httpx.stream("POST", server.url + "/plan", json=body, timeout=60) as response:
        assert response.status_code == 200
        assert response.headers["content-type"].startswith("text/event-stream")
        assert response.headers["cache-control"] == "no-cache"
        lines = list(response.iter_lines())
    names = [line.removeprefix("event: ") for line in lines if line.startswith("event: ")]
    assert names[-1] == "plan" and set(names[:-1]) <= {"trace", "visual_thought"} and "trace" in names
    assert len(names) == sum(line.startswith("data: ") for line in lines)


@pytest.mark.parametrize("fields, status, code", [
    ({"planner": "nope"}, 404, "unknown_planner"),
    ({"max_new_tokens": 0}, 422, "invalid_request"),
    ({"stream": "yes"}, 422, "invalid_request"),
])
def test_a_call_refused_before_it_begins_is_an_http_error_not_a_stream(server, fields, status, code):
    response = httpx.post(server.url + "/plan", json={**SAMPLE, "stream": True, **fields}, timeout=60)
    assert response.status_code == status and response.headers["content-type"] == "application/json"
    assert ErrorBody.model_validate(response.json()).error.code == code


def test_a_planner_that_plans_in_one_piece_streams_only_its_plan(server):
    with PlannerClient(server.url) as client:
        events = list(client.send_stream(PlanRequest.model_validate({**SAMPLE, "planner": "floor"})))
    assert len(events) == 1 and isinstance(events[0], PlanResponse) and events[0].planner == "floor"


def test_a_deadline_after_the_stream_began_is_an_error_event(tiny_checkpoint):
    with serve(tiny_checkpoint, request_timeout_s=1.0, torch_threads=1) as server:
        with PlannerClient(server.url, max_retries=0) as client, frames_left_in_cycles() as cyclic:
            events = []
            with pytest.raises(GatewayTimeoutError) as raised:
                for event in client.send_stream(PlanRequest.model_validate(plan_body(**LONG))):
                    events.append(event)
    assert raised.value.code == "deadline_exceeded" and raised.value.status == 504
    assert events and all(isinstance(e, TraceDelta) for e in events)  # it had been decoding
    assert cyclic == set()  # the planner's error is freed with its answer (test_server_limits says why)


def test_an_unexpected_planner_failure_after_the_stream_began_is_an_internal_error_event(server, monkeypatch, caplog):
    """Fault injection: the Random planner raising what no input should make it raise."""

    def fail(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(server.app.state.service.worker("floor").planner, "plan", fail)
    body = {**SAMPLE, "planner": "floor", "stream": True}
    with httpx.stream("POST", server.url + "/plan", json=body, timeout=60) as response:
        assert response.status_code == 200  # admitted and decoded: the stream had begun
        lines = list(response.iter_lines())
    assert lines[0] == "event: error"
    assert json.loads(lines[1].removeprefix("data: "))["error"] == {
        "code": "internal_error", "message": "the planner failed; the server log has the details", "field": None}
    assert "streamed plan call" in caplog.text and "RuntimeError: boom" in caplog.text


def test_a_reader_that_stops_reading_ends_the_call(tiny_checkpoint):
    with serve(tiny_checkpoint, torch_threads=1) as server:
        planner = httpx.get(server.url + "/planners").json()["default"]
        with PlannerClient(server.url) as client:
            stream = client.send_stream(PlanRequest.model_validate(plan_body(**LONG)))
            assert isinstance(next(stream), TraceDelta)
            wait_for_in_flight(server.url, planner, 1)
            stream.close()  # closes the connection
        started = time.monotonic()
        wait_for_in_flight(server.url, planner, 0, timeout_s=10)
        assert time.monotonic() - started < 5


def test_the_async_client_streams_the_same_events(server):
    request = PlanRequest.model_validate({**SAMPLE, **REWINDS})

    async def collect():
        async with AsyncPlannerClient(server.url) as client:
            return [event async for event in client.send_stream(request)]

    with PlannerClient(server.url) as client:
        expected = list(client.send_stream(request))
    got = asyncio.run(collect())
    assert [type(e) for e in got] == [type(e) for e in expected]
    assert [e.model_dump() for e in got[:-1]] == [e.model_dump() for e in expected[:-1]]
    assert got[-1].trace == expected[-1].trace


def test_concurrent_streams_in_one_batch_are_each_their_own(server):
    requests = [PlanRequest.model_validate({**SAMPLE, "mode": mode, "max_new_tokens": 200})
                for mode in ("always", "adaptive", "never")]
    with PlannerClient(server.url) as client:
        alone = [client.send(r).trace for r in requests]

    async def together():
        async with AsyncPlannerClient(server.url) as client:
            async def one(request):
                return _replay([event async for event in client.send_stream(request)])
            return await asyncio.gather(*(one(r) for r in requests))

    for (trace, _, final, _), expected in zip(asyncio.run(together()), alone):
        assert trace == final.trace == expected


# -- OpenAI's chunks (the official client, stream=True) ---------------------------------------------------------


def _chat(server):
    import openai

    return openai.OpenAI(base_url=server.url + "/v1", api_key="unused", max_retries=0)


def _chat_messages(request: PlanRequest, style: str = "apivot") -> list[dict]:
    prompt = build_prompt(style, goal=request.goal, objects=request.objects, constraints=request.constraints,
                          template="compact")
    return [{"role": "user", "content": [{"type": "text", "text": prompt},
                                         {"type": "image_url", "image_url": {"url": "data:image/png;base64," + request.image}}]}]


@pytest.mark.parametrize("fields", [{"mode": "always", "max_new_tokens": 300}, REWINDS])
def test_openai_stream_content_is_the_trace_though_the_planner_took_text_back(server, fields):
    request = PlanRequest.model_validate({**SAMPLE, **fields})
    extra = {"mode": fields["mode"], "max_reasoning_tokens": fields.get("max_reasoning_tokens")}
    extra = {k: v for k, v in extra.items() if v is not None}
    chat = _chat(server)
    chunks = list(chat.chat.completions.create(
        model="apivot-tiny", messages=_chat_messages(request), stream=True, max_tokens=fields["max_new_tokens"],
        stream_options={"include_usage": True}, extra_body=extra))
    plain = chat.chat.completions.create(model="apivot-tiny", messages=_chat_messages(request),
                                         max_tokens=fields["max_new_tokens"], extra_body=extra)
    content = "".join(c.choices[0].delta.content or "" for c in chunks if c.choices)
    assert content == plain.choices[0].message.content and len(content) > 200
    assert len([c for c in chunks if c.choices and c.choices[0].delta.content]) > 20  # it did stream
    assert chunks[0].choices[0].delta.role == "assistant"
    finish = [c.choices[0].finish_reason for c in chunks if c.choices and c.choices[0].finish_reason]
    assert finish == [plain.choices[0].finish_reason]
    assert chunks[-1].choices == [] and chunks[-1].usage.completion_tokens == plain.usage.completion_tokens


def test_openai_stream_error_after_it_began_raises_in_the_client(tiny_checkpoint):
    import openai

    request = PlanRequest.model_validate(plan_body(**LONG))
    with serve(tiny_checkpoint, request_timeout_s=1.0, torch_threads=1) as server:
        model = httpx.get(server.url + "/planners").json()["default"]
        stream = _chat(server).chat.completions.create(model=model, messages=_chat_messages(request),
                                                       stream=True, max_tokens=8192, extra_body={"mode": "never"})
        with pytest.raises(openai.APIError, match="no plan within"):
            for _ in stream:
                pass
