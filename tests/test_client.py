"""apivot_client against the real server on a free loopback port: both twins, every image form, typed errors."""

import asyncio
import io
import time

import httpx
import numpy as np
import pytest
from PIL import Image
from pydantic import ValidationError

from apivot_client import (
    AsyncPlannerClient,
    AuthenticationError,
    BadRequestError,
    GatewayTimeoutError,
    NotFoundError,
    PayloadTooLargeError,
    PlannerClient,
    PlannerConnectionError,
    ServiceUnavailableError,
    encode_image,
)
from apivot_client.models import PlanResponse
from planner.manifest import Manifest

from test_server_common import GOAL, OBJECTS, RANDOM_CHECKPOINT, serve

POINTS = {o["name"]: tuple(o["point"]) for o in OBJECTS}
RGB = np.random.default_rng(1).integers(0, 256, (48, 64, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def url():
    with serve(RANDOM_CHECKPOINT, f"floor={RANDOM_CHECKPOINT}") as server:
        yield server.url


@pytest.fixture
def client(url):
    with PlannerClient(url) as client:
        yield client


def _encoded(array: np.ndarray, fmt: str) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format=fmt)
    return buffer.getvalue()


@pytest.mark.parametrize(
    "image",
    [RGB, RGB[:, :, 0], np.dstack([RGB, RGB[:, :, :1]]), Image.fromarray(RGB), _encoded(RGB, "PNG"),
     _encoded(RGB, "JPEG")],
    ids=["rgb-array", "grey-array", "rgba-array", "pil", "png-bytes", "jpeg-bytes"],
)
def test_plan_takes_every_image_form(client, image):
    plan = client.plan(image, GOAL, POINTS, seed=3)
    assert isinstance(plan, PlanResponse) and plan.seed == 3 and plan.actions


def test_objects_as_mapping_or_list_and_options_pass_through(client, url):
    by_mapping = client.plan(RGB, GOAL, POINTS, seed=9, planner="floor", request_id="cli-1", step=2)
    by_list = client.plan(RGB, GOAL, OBJECTS, seed=9, planner="floor", request_id="cli-2", step=2)
    assert by_mapping.planner == "floor" and by_mapping.id == "cli-1"
    assert by_mapping.trace == by_list.trace
    raw = httpx.post(url + "/plan", json={"goal": GOAL, "image": encode_image(RGB), "objects": OBJECTS,
                                          "seed": 9, "planner": "floor", "step": 2}).json()
    assert raw["trace"] == by_mapping.trace


def test_ops_calls(client):
    assert client.health() == {"status": "ok"}
    assert client.ready() is True
    client.wait_ready(timeout=5)
    planners = client.planners()
    assert planners.default == "random" and [p.name for p in planners.planners] == ["random", "floor"]
    assert client.version()["packages"]["apivot-client"]


def test_a_typo_fails_before_anything_is_sent(client):
    with pytest.raises(ValidationError, match="temprature"):
        client.plan(RGB, GOAL, POINTS, temprature=0.5)
    with pytest.raises(TypeError, match="uint8"):
        client.plan(RGB.astype(np.float32), GOAL, POINTS)


def test_server_errors_are_typed_with_code_message_and_field(client):
    with pytest.raises(NotFoundError) as unknown:
        client.plan(RGB, GOAL, POINTS, planner="nope")
    assert (unknown.value.status, unknown.value.code, unknown.value.field) == (404, "unknown_planner", "planner")
    assert "random" in unknown.value.message and unknown.value.request_id
    with pytest.raises(BadRequestError) as not_image:
        client.plan(b"not an image at all", GOAL, POINTS)
    assert (not_image.value.code, not_image.value.field) == ("unsupported_image_format", "image")


def test_auth_and_the_api_key_environment_variable(monkeypatch):
    with serve(RANDOM_CHECKPOINT, api_key="k-123") as server:
        with PlannerClient(server.url) as anonymous, pytest.raises(AuthenticationError) as denied:
            anonymous.plan(RGB, GOAL, POINTS)
        assert denied.value.code == "unauthorized"
        with PlannerClient(server.url, api_key="wrong") as wrong, pytest.raises(AuthenticationError):
            wrong.planners()
        with PlannerClient(server.url, api_key="k-123") as keyed:
            assert keyed.plan(RGB, GOAL, POINTS).actions
        monkeypatch.setenv("APIVOT_API_KEY", "k-123")
        with PlannerClient(server.url) as from_env:
            assert from_env.ready() and from_env.health() == {"status": "ok"}


def test_payload_too_large_and_timeout_are_typed():
    with serve(RANDOM_CHECKPOINT, max_body_bytes=10_000) as server, PlannerClient(server.url) as client:
        big = np.random.default_rng(2).integers(0, 256, (100, 100, 3), dtype=np.uint8)
        with pytest.raises(PayloadTooLargeError) as too_large:
            client.plan(big, GOAL, POINTS)
        assert too_large.value.code == "body_too_large"
    with serve(RANDOM_CHECKPOINT, request_timeout_s=1e-6) as server, PlannerClient(server.url) as client:
        with pytest.raises(GatewayTimeoutError) as late:
            client.plan(RGB, GOAL, POINTS)
        assert late.value.code == "deadline_exceeded"


def _count(url: str, needle: str) -> float:
    for line in httpx.get(url + "/metrics").text.splitlines():
        if line.startswith(needle):
            return float(line.rsplit(" ", 1)[1])
    return 0.0


def test_503_is_retried_a_bounded_number_of_times_with_backoff(tmp_path):
    # A checkpoint whose manifest reads but whose planner cannot be built: the server stays up, never ready.
    Manifest(name="broken", kind="random", options={"max_actions": 0}).save(tmp_path)
    with serve(tmp_path, ready=False) as server:
        with PlannerClient(server.url, max_retries=2, backoff_s=0.1) as client:
            started = time.monotonic()
            with pytest.raises(ServiceUnavailableError) as unavailable:
                client.plan(RGB, GOAL, POINTS)
            elapsed = time.monotonic() - started
            assert client.ready() is False
            with pytest.raises(PlannerConnectionError, match="not ready"):
                client.wait_ready(timeout=0.2)
        assert unavailable.value.code == "not_ready" and "max_actions" in unavailable.value.message
        assert elapsed >= 0.1 + 0.2
        assert _count(server.url, 'apivot_requests_total{planner="",route="/plan",status="503"}') == 3


def test_connection_failure_is_typed():
    with serve(RANDOM_CHECKPOINT) as server:
        url = server.url
    with PlannerClient(url, timeout=2) as client, pytest.raises(PlannerConnectionError):
        client.health()


def test_async_twin(url):
    async def main():
        async with AsyncPlannerClient(url) as client:
            await client.wait_ready(timeout=5)
            assert await client.ready() and (await client.health()) == {"status": "ok"}
            assert (await client.planners()).default == "random"
            assert (await client.version())["device"]
            plans = await asyncio.gather(*(client.plan(RGB, GOAL, POINTS, seed=s) for s in range(4)))
            with pytest.raises(NotFoundError):
                await client.plan(RGB, GOAL, POINTS, planner="nope")
            return plans

    plans = asyncio.run(main())
    with PlannerClient(url) as sync:
        assert [p.trace for p in plans] == [sync.plan(RGB, GOAL, POINTS, seed=s).trace for s in range(4)]
