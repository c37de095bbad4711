"""Streamed plan calls: ``POST /plan`` with ``"stream": true`` (server-sent events of our own) and
``POST /v1/chat/completions`` with ``stream=true`` (OpenAI's chunks), both over one ``open_plan_stream``.

/plan's events (``event:`` name, ``data:`` one JSON object, the client's models in apivot_client.models):

- ``trace`` (``TraceDelta``): from char ``offset`` on the trace now reads ``text``;
- ``visual_thought`` (``VisualThoughtEvent``): a thought was decoded, where it starts in the trace;
- ``plan``: the ``PlanResponse`` a call without ``stream`` gets, last;
- ``error`` (``StreamError``): the call failed after the stream began (its deadline passed, the server is shutting
  down), with the status and error body it would have had; last.

OpenAI's chunks only append, so that stream holds back what the runtime may still take back (a step marker being
written: each ``trace`` event says where the final text ends) and its content is the trace exactly.

A stream begins once the call is admitted and its images decoded (``PlannerService.plan``'s ``on_start``): a call
refused before that (a bad field, an unknown planner, a full queue) gets its usual HTTP error, so a client tells
the two apart by the status line. Planners that plan in one piece (the baselines) send no ``trace`` events, only
the ``plan``. A client that goes away, or stops reading, ends the call as a disconnect does without streaming.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from typing import Any, AsyncIterator, Awaitable, Callable, Optional

from fastapi.sse import EventSourceResponse, format_sse_event

from apivot_client.models import PlanRequest, PlanResponse

from .errors import ApiError
from .service import PlannerService

log = logging.getLogger(__name__)

Event = tuple[str, Any]  # ("trace" | "visual_thought", dict), then ("plan", PlanResponse) or ("error", dict)
SSE_HEADERS = {"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}


async def open_plan_stream(service: PlannerService, request: PlanRequest, plan_id: str,
                           disconnected: Callable[[], Awaitable[None]]) -> AsyncIterator[Event]:
    """Start the call; once it has begun, its events. Raises the call's ApiError when it is refused first."""
    loop = asyncio.get_running_loop()
    events: asyncio.Queue = asyncio.Queue()
    started, consumer_gone = asyncio.Event(), asyncio.Event()

    def on_event(name: str, data: dict) -> None:  # on the planner's thread
        loop.call_soon_threadsafe(events.put_nowait, (name, data))

    async def gone() -> None:  # the connection closed, or the response stopped being read
        watchers = [asyncio.ensure_future(disconnected()), asyncio.ensure_future(consumer_gone.wait())]
        try:
            await asyncio.wait(watchers, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for watcher in watchers:
                watcher.cancel()

    call = asyncio.ensure_future(service.plan(request, plan_id, gone, on_start=started.set, on_event=on_event))
    start = asyncio.ensure_future(started.wait())
    await asyncio.wait([call, start], return_when=asyncio.FIRST_COMPLETED)
    start.cancel()
    if call.done() and not started.is_set():
        call.result()  # refused before it began: raises its ApiError, answered as usual

    async def stream() -> AsyncIterator[Event]:
        try:
            while True:
                next_event = asyncio.ensure_future(events.get())
                await asyncio.wait([next_event, call], return_when=asyncio.FIRST_COMPLETED)
                if next_event.done():
                    yield next_event.result()
                    continue
                next_event.cancel()
                while not events.empty():  # the planner's last events were queued before its result
                    yield events.get_nowait()
                # Read, not re-raised: raised here, the error's traceback would take in this frame, which keeps the
                # task that keeps the error, and the cycle would hold the planner's frames until a full collection.
                error = call.exception()
                if error is None:
                    yield "plan", call.result()
                elif isinstance(error, ApiError):
                    yield "error", _error(error.status_code, error.code, error.message, error.field)
                else:  # what would be a 500 without streaming
                    log.error("streamed plan call %s failed", plan_id, exc_info=error)
                    yield "error", _error(500, "internal_error", "the planner failed; the server log has the details")
                return
        finally:
            if not call.done():  # the client stopped reading: cancel the call as a disconnect would
                consumer_gone.set()
                call.add_done_callback(lambda task: task.cancelled() or task.exception())

    return stream()


def _error(status: int, code: str, message: str, field: Optional[str] = None) -> dict:
    return {"status": status, "error": {"code": code, "message": message, "field": field}}


def _data(payload: Any) -> str:
    return payload.model_dump_json() if isinstance(payload, PlanResponse) else json.dumps(payload, separators=(",", ":"))


# -- POST /plan ---------------------------------------------------------------------------------------------------


def plan_events(events: AsyncIterator[Event]) -> EventSourceResponse:
    async def body() -> AsyncIterator[bytes]:
        async for name, payload in events:
            yield format_sse_event(event=name, data_str=_data(payload))

    return EventSourceResponse(body(), headers=SSE_HEADERS)


# The 200 of POST /plan in the schema: a PlanResponse, or with "stream": true, the events above.
STREAM_RESPONSE = {200: {"content": {"text/event-stream": {"schema": {
    "type": "string",
    "description": "With \"stream\": true: server-sent events `trace` (TraceDelta), `visual_thought` "
                   "(VisualThoughtEvent), then `plan` (PlanResponse) or `error` (StreamError), each `data:` one "
                   "JSON object.",
}}}}}


# -- POST /v1/chat/completions ------------------------------------------------------------------------------------


def chat_chunks(events: AsyncIterator[Event], *, completion_id: str, model: str, include_usage: bool,
                usage_of: Callable[[PlanResponse], dict]) -> EventSourceResponse:
    """OpenAI's ``chat.completion.chunk`` stream: the role, the trace's settled text as it grows, the finish reason,
    the usage when asked for (``stream_options.include_usage``), ``[DONE]``; an error as ``{"error": ...}``."""
    created = int(time.time())

    def chunk(delta: dict, finish_reason: Optional[str] = None, **extra: Any) -> bytes:
        choices = [{"index": 0, "delta": delta, "finish_reason": finish_reason}] if delta is not None else []
        body = {"id": completion_id, "object": "chat.completion.chunk", "created": created, "model": model,
                "choices": choices, **extra}
        return format_sse_event(data_str=json.dumps(body, separators=(",", ":")))

    async def body() -> AsyncIterator[bytes]:
        yield chunk({"role": "assistant", "content": ""})
        trace, sent = "", 0
        async for name, payload in events:
            if name == "trace":
                trace = trace[: payload["offset"]] + payload["text"]
                settled = payload["settled"]
                if settled > sent:
                    yield chunk({"content": trace[sent:settled]})
                    sent = settled
            elif name == "plan":
                if not payload.trace.startswith(trace[:sent]):  # cannot happen: what was sent was settled
                    log.error("streamed chat completion %s sent text its trace does not start with", completion_id)
                if payload.trace[sent:]:
                    yield chunk({"content": payload.trace[sent:]})
                yield chunk({}, payload.finish_reason, system_fingerprint=payload.checkpoint.hash)
                if include_usage:
                    yield chunk(None, usage=usage_of(payload))
            elif name == "error":
                error = payload["error"]
                yield format_sse_event(data_str=json.dumps(
                    {"error": {"message": error["message"], "type": error["code"], "code": error["code"],
                               "param": error["field"]}}))
                return
        yield format_sse_event(data_str="[DONE]")

    return EventSourceResponse(body(), headers=SSE_HEADERS)
