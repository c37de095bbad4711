"""``PlannerClient`` / ``AsyncPlannerClient``: typed calls to a planner server over httpx.

    client = PlannerClient("http://127.0.0.1:8000")
    plan = client.plan(rgb, "Place bowl_1 inside minifridge_1.", {"bowl_1": (412, 630), "minifridge_1": (700, 420)})
    for action in plan.actions: ...

Requests are validated here with the same models the server uses, so a typo fails before anything is sent. A 503
(queue full, still loading, shutting down) is retried a bounded number of times: after the server's Retry-After
when it sends one (in full: waiting less only earns another 503), else after an exponential backoff capped at
``max_backoff_s``; a Retry-After over ``max_retry_after_s`` is not waited for, the error is raised at once. Any other
error status raises the typed error of ``apivot_client.errors``.

``plan_stream`` / ``send_stream`` ask for the answer as server-sent events and yield ``TraceDelta`` and
``VisualThoughtEvent`` while the planner decodes, then the ``PlanResponse``; a 503 before the stream begins is
retried as above, an ``error`` event raises the typed error of its status.
"""

from __future__ import annotations

import asyncio
import base64
import email.utils
import io
import os
import time
from typing import Any, AsyncIterator, Iterator, Mapping, Optional, Sequence, Union

import httpx
from httpx_sse import EventSource, ServerSentEvent
from pydantic import ValidationError

from .errors import PlannerConnectionError, ServiceUnavailableError, error_class
from .models import (
    ErrorBody,
    PlannersResponse,
    PlanRequest,
    PlanResponse,
    ReadyResponse,
    SceneObject,
    StreamError,
    TraceDelta,
    VisualThoughtEvent,
)

API_KEY_ENV = "APIVOT_API_KEY"
DEFAULT_TIMEOUT_S = 150.0  # above the server's default request timeout (120 s), so its 504 arrives first

StreamEvent = Union[TraceDelta, VisualThoughtEvent, PlanResponse]
_STREAM_EVENTS = {"trace": TraceDelta, "visual_thought": VisualThoughtEvent, "plan": PlanResponse}

ObjectsArg = Union[Mapping[str, Sequence[float]], Sequence[Union[SceneObject, Mapping[str, Any]]]]


def encode_image(image: Any) -> str:
    """Base64 of an image given as encoded PNG/JPEG bytes, a PIL image, or an HxW / HxWx3 / HxWx4 uint8 array."""
    if isinstance(image, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(image)).decode("ascii")
    module = type(image).__module__
    if module.startswith("numpy") or module.startswith("PIL."):
        try:
            from PIL import Image
        except ImportError:  # pragma: no cover - depends on the installation
            raise ImportError("encoding arrays and PIL images needs Pillow: pip install 'apivot-client[images]'")
        if module.startswith("numpy"):
            if str(image.dtype) != "uint8":
                raise TypeError(f"image array must be uint8 (HxW, HxWx3 or HxWx4), got {image.dtype}")
            image = Image.fromarray(image)
        buffer = io.BytesIO()
        image.save(buffer, format="PNG", compress_level=1)  # lossless (sim-reproducible) and quick to write
        return base64.b64encode(buffer.getvalue()).decode("ascii")
    raise TypeError(f"image must be PNG/JPEG bytes, a PIL image or a numpy array, not {type(image).__name__}")


def build_request(image: Any, goal: str, objects: ObjectsArg, **options: Any) -> PlanRequest:
    """A validated PlanRequest; ``objects`` may be ``{name: (x, y)}`` or a list of SceneObject / dicts;
    ``oracle_images`` (mode "oracle") may be arrays, PIL images or PNG/JPEG bytes, as ``image``."""
    if isinstance(objects, Mapping):
        objects = [{"name": name, "point": tuple(point)} for name, point in objects.items()]
    if options.get("oracle_images") is not None:
        options["oracle_images"] = [encode_image(im) for im in options["oracle_images"]]
    return PlanRequest(goal=goal, image=encode_image(image), objects=list(objects), **options)


def _retry_after(response: httpx.Response) -> Optional[float]:
    """Retry-After in seconds: delay-seconds or an HTTP-date (RFC 9110); None when absent or unreadable."""
    value = response.headers.get("retry-after", "").strip()
    if not value:
        return None
    try:
        seconds = float(value)
    except ValueError:
        try:
            seconds = email.utils.parsedate_to_datetime(value).timestamp() - time.time()
        except (TypeError, ValueError, IndexError, OverflowError):
            return None
    return max(0.0, seconds) if seconds == seconds else None  # NaN is no answer


def _raise_for_status(response: httpx.Response) -> None:
    if response.is_success:
        return
    try:
        detail = ErrorBody.model_validate_json(response.content).error
        code, message, field = detail.code, detail.message, detail.field
    except ValidationError:  # not our server's body (a proxy, say): keep what there is
        code, message, field = "http_error", response.text[:500] or response.reason_phrase, None
    raise error_class(response.status_code)(
        response.status_code,
        code,
        message,
        field,
        request_id=response.headers.get("x-request-id"),
        retry_after=_retry_after(response),
    )


def _stream_event(sse: ServerSentEvent) -> StreamEvent:
    """One event of a streamed /plan as its model; an ``error`` event raises its status's typed error."""
    if sse.event == "error":
        failure = StreamError.model_validate_json(sse.data)
        detail = failure.error
        raise error_class(failure.status)(failure.status, detail.code, detail.message, detail.field)
    model = _STREAM_EVENTS.get(sse.event)
    if model is None:
        raise PlannerConnectionError(f"unexpected event {sse.event!r} in a streamed /plan")
    return model.model_validate_json(sse.data)


def _stream_body(request: PlanRequest) -> str:
    return request.model_copy(update={"stream": True}).model_dump_json(exclude_unset=True)


_JSON = {"Content-Type": "application/json"}


class _ClientBase:
    """What the two twins share: settings, auth header, the retry schedule. Only the I/O differs."""

    _http_class: type = httpx.Client

    def __init__(
        self,
        base_url: str,
        api_key: Optional[str] = None,
        timeout: float = DEFAULT_TIMEOUT_S,
        *,
        max_retries: int = 3,
        backoff_s: float = 0.5,
        max_backoff_s: float = 10.0,
        max_retry_after_s: float = 120.0,
    ):
        if max_retries < 0:
            raise ValueError("max_retries must be >= 0")
        self.base_url = base_url.rstrip("/")
        self.max_retries = max_retries
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.max_retry_after_s = max_retry_after_s
        api_key = api_key if api_key is not None else os.environ.get(API_KEY_ENV)
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._http = self._http_class(base_url=self.base_url, headers=headers, timeout=timeout)

    def _retry_delay(self, attempt: int, error: ServiceUnavailableError) -> Optional[float]:
        """Seconds to wait before retry ``attempt`` (0-based), or None when retries are spent or the server asks for
        a longer wait than ``max_retry_after_s``."""
        if attempt >= self.max_retries:
            return None
        backoff = min(self.max_backoff_s, self.backoff_s * (2**attempt))
        if error.retry_after is None:
            return backoff
        if error.retry_after > self.max_retry_after_s:
            return None
        return max(backoff, error.retry_after)

    def _delay_before_retry(self, attempt: int, response: httpx.Response) -> float:
        """An error answer's typed error, raised, unless it is a 503 to retry: then the seconds to wait first."""
        try:
            _raise_for_status(response)
        except ServiceUnavailableError as error:
            delay = self._retry_delay(attempt, error)
            if delay is None:
                raise
            return delay
        raise AssertionError("not an error answer")  # callers pass error answers only

    def _connection_error(self, method: str, path: str, exc: Exception) -> PlannerConnectionError:
        return PlannerConnectionError(f"{method} {self.base_url}{path}: {exc!r}")


class PlannerClient(_ClientBase):
    """Blocking client. Use as a context manager, or call ``close()``."""

    def _send(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        attempt = 0
        while True:
            try:
                response = self._http.request(method, path, **kwargs)
                _raise_for_status(response)
                return response
            except httpx.TransportError as exc:
                raise self._connection_error(method, path, exc) from exc
            except ServiceUnavailableError as error:
                delay = self._retry_delay(attempt, error)
                if delay is None:
                    raise
                time.sleep(delay)
                attempt += 1

    def plan(self, image: Any, goal: str, objects: ObjectsArg, **options: Any) -> PlanResponse:
        """Plan for one observation; ``options`` are any other PlanRequest fields (planner, seed, mode, ...)."""
        return self.send(build_request(image, goal, objects, **options))

    def send(self, request: PlanRequest) -> PlanResponse:
        response = self._send("POST", "/plan", content=request.model_dump_json(exclude_unset=True),
                              headers={"Content-Type": "application/json"})
        return PlanResponse.model_validate_json(response.content)

    def plan_stream(self, image: Any, goal: str, objects: ObjectsArg, **options: Any) -> Iterator[StreamEvent]:
        """``plan`` as a stream: ``TraceDelta`` and ``VisualThoughtEvent`` as the planner decodes, the
        ``PlanResponse`` last."""
        return self.send_stream(build_request(image, goal, objects, **options))

    def send_stream(self, request: PlanRequest) -> Iterator[StreamEvent]:
        attempt = 0
        while True:
            try:
                with self._http.stream("POST", "/plan", content=_stream_body(request), headers=_JSON) as response:
                    if response.is_success:
                        for sse in EventSource(response).iter_sse():
                            yield _stream_event(sse)
                        return
                    response.read()
                    delay = self._delay_before_retry(attempt, response)
            except httpx.TransportError as exc:
                raise self._connection_error("POST", "/plan", exc) from exc
            time.sleep(delay)
            attempt += 1

    def planners(self) -> PlannersResponse:
        return PlannersResponse.model_validate_json(self._send("GET", "/planners").content)

    def health(self) -> dict:
        return self._send("GET", "/health").json()

    def version(self) -> dict:
        return self._send("GET", "/version").json()

    def readiness(self) -> ReadyResponse:
        """/ready's answer: the hosted planners and their calls in flight (ServiceUnavailableError while loading)."""
        return ReadyResponse.model_validate_json(self._send("GET", "/ready").content)

    def ready(self) -> bool:
        """True once every planner is loaded and warmed (a single check, no retries)."""
        try:
            _raise_for_status(self._http.get("/ready"))
            return True
        except ServiceUnavailableError:
            return False
        except httpx.TransportError as exc:
            raise self._connection_error("GET", "/ready", exc) from exc

    def wait_ready(self, timeout: float = 120.0, poll_s: float = 0.1) -> None:
        """Block until /ready answers 200; connection failures (a server still starting) count as not yet."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                if self.ready():
                    return
            except PlannerConnectionError:
                pass
            if time.monotonic() > deadline:
                raise PlannerConnectionError(f"{self.base_url} not ready after {timeout:g} s")
            time.sleep(poll_s)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "PlannerClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class AsyncPlannerClient(_ClientBase):
    """The asyncio twin of PlannerClient: the same constructor and methods, awaited."""

    _http_class = httpx.AsyncClient

    async def _send(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        attempt = 0
        while True:
            try:
                response = await self._http.request(method, path, **kwargs)
                _raise_for_status(response)
                return response
            except httpx.TransportError as exc:
                raise self._connection_error(method, path, exc) from exc
            except ServiceUnavailableError as error:
                delay = self._retry_delay(attempt, error)
                if delay is None:
                    raise
                await asyncio.sleep(delay)
                attempt += 1

    async def plan(self, image: Any, goal: str, objects: ObjectsArg, **options: Any) -> PlanResponse:
        return await self.send(build_request(image, goal, objects, **options))

    async def send(self, request: PlanRequest) -> PlanResponse:
        response = await self._send("POST", "/plan", content=request.model_dump_json(exclude_unset=True),
                                    headers={"Content-Type": "application/json"})
        return PlanResponse.model_validate_json(response.content)

    async def plan_stream(self, image: Any, goal: str, objects: ObjectsArg, **options: Any) -> AsyncIterator[StreamEvent]:
        async for event in self.send_stream(build_request(image, goal, objects, **options)):
            yield event

    async def send_stream(self, request: PlanRequest) -> AsyncIterator[StreamEvent]:
        attempt = 0
        while True:
            try:
                async with self._http.stream("POST", "/plan", content=_stream_body(request), headers=_JSON) as response:
                    if response.is_success:
                        async for sse in EventSource(response).aiter_sse():
                            yield _stream_event(sse)
                        return
                    await response.aread()
                    delay = self._delay_before_retry(attempt, response)
            except httpx.TransportError as exc:
                raise self._connection_error("POST", "/plan", exc) from exc
            await asyncio.sleep(delay)
            attempt += 1

    async def planners(self) -> PlannersResponse:
        return PlannersResponse.model_validate_json((await self._send("GET", "/planners")).content)

    async def health(self) -> dict:
        return (await self._send("GET", "/health")).json()

    async def version(self) -> dict:
        return (await self._send("GET", "/version")).json()

    async def readiness(self) -> ReadyResponse:
        return ReadyResponse.model_validate_json((await self._send("GET", "/ready")).content)

    async def ready(self) -> bool:
        try:
            _raise_for_status(await self._http.get("/ready"))
            return True
        except ServiceUnavailableError:
            return False
        except httpx.TransportError as exc:
            raise self._connection_error("GET", "/ready", exc) from exc

    async def wait_ready(self, timeout: float = 120.0, poll_s: float = 0.1) -> None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                if await self.ready():
                    return
            except PlannerConnectionError:
                pass
            if time.monotonic() > deadline:
                raise PlannerConnectionError(f"{self.base_url} not ready after {timeout:g} s")
            await asyncio.sleep(poll_s)

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> "AsyncPlannerClient":
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.aclose()
