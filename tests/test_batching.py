"""In-flight batching (planner.batching): requests decoded together write what each writes alone, whatever joins,
leaves, rewinds or thinks beside them; a request that stops (cancelled, past its deadline, failed) leaves the batch
without stalling the others; the server runs --max-batch-size calls at once over real HTTP."""

from __future__ import annotations

import base64
import io
import json
import shutil
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
import torch
from PIL import Image

from apivot_client.models import PlanRequest, PlanResponse
from planner.batching import ALLOTMENT, BatchEngine
from planner.interface import Cancelled, DeadlineExceeded
from planner.latent import decode_latent
from planner.registry import load_planner
from planner.runtime import ModelPlanner
from planner.sequence import CachedSequence
from server.config import ServerConfig

from test_server_common import plan_body, serve
from test_server_limits import LONG, _start_and_abandon, wait_for_in_flight
from test_training_common import ROOT

SHIPPED = ROOT / "checkpoints" / "apivot-tiny"
SAMPLE = json.loads((ROOT / "docs" / "sample_request.json").read_text())


def _image(shade: int = 0) -> Image.Image:
    image = Image.open(io.BytesIO(base64.b64decode(SAMPLE["image"]))).convert("RGB")
    return Image.eval(image, lambda v: (v + shade) % 256) if shade else image


def _png_b64(image: Image.Image) -> str:
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return base64.b64encode(buffer.getvalue()).decode()


def _mixed_requests() -> list[tuple[PlanRequest, Image.Image]]:
    """Eight requests that differ in what the batch must handle: modes (``always`` rewinds over step markers),
    budgets (one that ends at ``length``, reasoning budgets that close the section), prompts and images of other
    lengths, and the oracle's latents at the pads."""
    objects = SAMPLE["objects"]
    variants = [
        dict(mode="always", max_new_tokens=300),
        dict(mode="adaptive", max_new_tokens=200),
        dict(mode="never", max_new_tokens=120),
        dict(mode="always", max_new_tokens=260, max_reasoning_tokens=90),
        dict(mode="adaptive", max_new_tokens=40),  # ends at "length" while the others go on
        dict(mode="always", max_new_tokens=300, objects=objects[:-1]),  # a shorter prompt
        dict(mode="never", max_new_tokens=200, max_reasoning_tokens=30),
        dict(mode="always", max_new_tokens=280, goal=SAMPLE["goal"] + " Keep the counter clear."),
    ]
    return [(PlanRequest.model_validate({**SAMPLE, **fields}), _image(17 * i)) for i, fields in enumerate(variants)]


def _together(planner: ModelPlanner, calls, **kwargs) -> list:
    """Every call at once, each on its own thread as the server runs them; staggered starts so that requests join
    a batch that is already decoding."""

    def one(index_call):
        index, (request, image) = index_call
        time.sleep(0.02 * index)
        return planner.plan(request, image, **kwargs)

    with ThreadPoolExecutor(len(calls)) as pool:
        return list(pool.map(one, enumerate(calls)))


@pytest.fixture(scope="module")
def solo():
    return load_planner(SHIPPED)


@pytest.fixture(scope="module")
def projected(tmp_path_factory):
    """The shipped apivot-tiny with latent_feedback "projected": two chunk forwards (and a rewind) per thought."""
    folder = tmp_path_factory.mktemp("projected") / "apivot-tiny-projected"
    shutil.copytree(SHIPPED, folder)
    manifest = json.loads((folder / "planner.json").read_text())
    manifest.update(latent_feedback="projected", base_model=str((SHIPPED / manifest["base_model"]).resolve()))
    (folder / "planner.json").write_text(json.dumps(manifest))
    return load_planner(folder)


def _batched(planner: ModelPlanner, size: int, allotment: int = ALLOTMENT) -> ModelPlanner:
    """The same loaded weights behind a batch of ``size``; a small ``allotment`` lays the cache out again often."""
    batched = ModelPlanner(planner.name, planner.checkpoint_dir, planner.manifest, planner.bundle, max_batch_size=size)
    batched.engine = BatchEngine(planner.decoder, size, allotment=allotment)
    return batched


@pytest.mark.parametrize("feedback", ["none", "projected"])
def test_greedy_traces_of_eight_concurrent_mixed_requests_equal_each_alone(feedback, solo, projected):
    planner = solo if feedback == "none" else projected
    calls = _mixed_requests()
    alone = [planner.plan(request, image) for request, image in calls]
    batched = _batched(planner, 8, allotment=16)
    try:
        together = _together(batched, calls)
        engine = batched.engine
        assert engine.members == [] and sorted(engine.free_rows) == list(range(8))
        assert engine.fed > engine.steps  # requests did share forwards
        assert engine.layouts >= 2  # the cache filled up and was laid out again, holes and all
        assert engine.split_steps >= 1  # a visual thought beside single tokens
    finally:
        batched.close()
    assert sum(len(a.trace) for a in alone) > 1000 and sum(a.usage.visual_thoughts for a in alone) >= 6
    assert {a.finish_reason for a in alone} == {"stop", "length"}
    for a, b in zip(alone, together):
        assert b.trace == a.trace
        assert b.finish_reason == a.finish_reason and b.usage == a.usage
        assert [s.model_dump() for s in b.steps] == [s.model_dump() for s in a.steps]


def test_oracle_latents_and_latent_states_are_the_same_in_a_batch(solo):
    oracle_images = [_image(40), _image(90)]
    request = PlanRequest.model_validate({**SAMPLE, "mode": "oracle", "max_new_tokens": 260, "return_latents": True,
                                          "oracle_images": [_png_b64(image) for image in oracle_images]})
    calls = [(request, _image()), (PlanRequest.model_validate({**SAMPLE, "mode": "always", "return_latents": True,
                                                               "max_new_tokens": 300}), _image(5))]
    alone = [solo.plan(r, im, oracle_images=oracle_images if r.mode == "oracle" else None) for r, im in calls]
    batched = _batched(solo, 4)
    try:
        with ThreadPoolExecutor(2) as pool:
            together = list(pool.map(
                lambda c: batched.plan(*c, oracle_images=oracle_images if c[0].mode == "oracle" else None), calls))
    finally:
        batched.close()
    assert alone[0].usage.oracle_visual_thoughts == 2 and alone[1].latents
    for a, b in zip(alone, together):
        assert b.trace == a.trace and b.usage == a.usage
        for x, y in zip(a.latents, b.latents):
            assert x.step == y.step
            assert x.shape == y.shape
            torch.testing.assert_close(_latent(y), _latent(x), rtol=1e-4, atol=1e-4)


def _latent(latent) -> torch.Tensor:
    return torch.from_numpy(decode_latent(latent))


def test_seeded_sampling_in_a_batch_is_the_same_as_alone(solo):
    calls = [(PlanRequest.model_validate({**SAMPLE, "temperature": 0.9, "top_p": 0.95, "seed": 100 + i,
                                          "max_new_tokens": 150}), _image(3 * i)) for i in range(4)]
    alone = [solo.plan(r, im) for r, im in calls]
    batched = _batched(solo, 4)
    try:
        together = _together(batched, calls)
    finally:
        batched.close()
    assert len({a.trace for a in alone}) == 4  # the seeds sample different traces
    assert [b.trace for b in together] == [a.trace for a in alone]
    assert [b.seed for b in together] == [100, 101, 102, 103]


def test_a_cancelled_or_late_request_leaves_the_batch_and_the_others_finish(solo):
    long = PlanRequest.model_validate({**SAMPLE, "mode": "always", "max_new_tokens": 300})
    expected = solo.plan(long, _image())
    batched = _batched(solo, 4)
    cancelled = threading.Event()
    try:
        with ThreadPoolExecutor(3) as pool:
            running = pool.submit(batched.plan, long, _image())
            gives_up = pool.submit(batched.plan, long, _image(), cancelled=cancelled)
            late = pool.submit(batched.plan, long, _image(), deadline=time.monotonic() + 0.3)
            time.sleep(0.15)
            cancelled.set()
            with pytest.raises(Cancelled):
                gives_up.result(timeout=60)
            with pytest.raises(DeadlineExceeded):
                late.result(timeout=60)
            assert running.result(timeout=120).trace == expected.trace
        assert batched.engine.members == []
        # The batch is whole again: a request after them decodes as it would alone.
        assert batched.plan(long, _image()).trace == expected.trace
    finally:
        batched.close()


@pytest.mark.parametrize("batched", [False, True], ids=["alone", "batched"])
def test_a_feed_past_capacity_or_with_a_wrong_number_of_pad_inputs_is_refused_before_any_forward(solo, batched):
    decoder = solo.decoder
    batch = decoder.encode_prompt(_image(), "Pick the bowl.")
    with torch.inference_mode():
        sequence = CachedSequence(decoder, batch, capacity=decoder.k + 2, allotment=0 if batched else 256)
        if batched:
            sequence = BatchEngine(decoder, 2).open(sequence)
        before = sequence.length
        with pytest.raises(ValueError, match=f"holds {before + decoder.k + 2} tokens; {before} are in, "
                                             f"{decoder.k + 3} more do not fit"):
            sequence.feed(decoder.vt.span(decoder.k) + [decoder.vt.end])
        with pytest.raises(ValueError, match=f"{decoder.k} pads in the chunk but 1 pad inputs"):
            sequence.feed(decoder.vt.span(decoder.k), pad_inputs=torch.zeros(1, decoder.model.config.text_config.hidden_size))
        assert sequence.length == before
        sequence.feed(decoder.vt.span(decoder.k))  # exactly the capacity still fits
        assert sequence.length == before + decoder.k + 2


def test_max_batch_size_must_be_at_least_one():
    with pytest.raises(ValueError, match="max_batch_size must be >= 1, got 0"):
        ServerConfig(max_batch_size=0).validate()


def test_a_server_with_max_batch_size_answers_concurrent_calls_as_it_answers_them_one_by_one():
    bodies = [{**SAMPLE, "mode": mode, "max_new_tokens": 200}
              for mode in ("always", "adaptive", "never", "always", "adaptive", "always")]
    with serve(SHIPPED, max_batch_size=4, torch_threads=1) as server:
        one_by_one = [httpx.post(server.url + "/plan", json=body, timeout=120) for body in bodies]
        with ThreadPoolExecutor(len(bodies)) as pool:
            at_once = list(pool.map(lambda body: httpx.post(server.url + "/plan", json=body, timeout=120), bodies))
    for a, b in zip(one_by_one, at_once):
        assert a.status_code == b.status_code == 200, (a.text, b.text)
        first, second = PlanResponse.model_validate(a.json()), PlanResponse.model_validate(b.json())
        assert second.trace == first.trace and second.usage == first.usage


def test_clients_that_disconnect_leave_the_batch_while_another_call_decodes_beside_them(tiny_checkpoint):
    """Over real HTTP: two calls that would run for minutes and a short one share the batch (the short one waits
    for neither); each long one leaves the batch once its client goes away, and the short one's trace is its
    trace alone."""
    short = plan_body(max_new_tokens=40, mode="always")
    with serve(tiny_checkpoint, max_batch_size=4, torch_threads=1) as server:
        planner = httpx.get(server.url + "/planners").json()["default"]
        engine = server.app.state.service.workers[planner].planner.engine
        alone = httpx.post(server.url + "/plan", json=short, timeout=60).json()
        held = [_start_and_abandon(server.url, plan_body(**LONG)) for _ in range(2)]
        wait_for_in_flight(server.url, planner, 2)
        beside = httpx.post(server.url + "/plan", json=short, timeout=60).json()
        assert beside["trace"] == alone["trace"] and beside["timing"]["queue_ms"] < 500
        held[0].close()
        wait_for_in_flight(server.url, planner, 1, timeout_s=10)
        held[1].close()
        wait_for_in_flight(server.url, planner, 0, timeout_s=10)
        deadline = time.monotonic() + 10
        while engine.members and time.monotonic() < deadline:
            time.sleep(0.01)
        assert engine.members == []
