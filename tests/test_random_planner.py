"""The Random planner: well-formed actions over the request's objects, seeded per request, zero tokens."""

import base64
import io
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from apivot_client.models import PRIMITIVE_OPS, PlanRequest
from planner.baselines.random_planner import RandomPlanner
from planner.interface import DeadlineExceeded
from planner.manifest import Manifest, ManifestError, content_hash
from planner.registry import load_planner

CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "random"
IMAGE = Image.new("RGB", (32, 24), (90, 120, 30))


def _png() -> str:
    buffer = io.BytesIO()
    IMAGE.save(buffer, format="PNG")
    return base64.b64encode(buffer.getvalue()).decode()


def _request(names, **options) -> PlanRequest:
    objects = [{"name": n, "point": [100 * i % 1000, 37 * i % 1000]} for i, n in enumerate(names)]
    return PlanRequest(goal="Place bowl_1 inside minifridge_1.", image=_png(), objects=objects, **options)


@pytest.fixture(scope="module")
def planner() -> RandomPlanner:
    return load_planner(CHECKPOINT)


def test_loads_through_the_registry_with_its_identity(planner):
    assert isinstance(planner, RandomPlanner)
    info = planner.info()
    assert (info.name, info.kind, info.checkpoint) == ("random", "random", "random")
    assert info.hash == content_hash(CHECKPOINT)
    assert planner.identity().hash == info.hash
    assert load_planner(CHECKPOINT, name="floor").name == "floor"


names_strategy = st.lists(st.from_regex(r"[a-z]{1,6}_[0-9]", fullmatch=True), min_size=1, max_size=6, unique=True)
ops_strategy = st.none() | st.lists(st.sampled_from(PRIMITIVE_OPS), min_size=1, max_size=3, unique=True)


@settings(max_examples=60, deadline=None)
@given(names=names_strategy, ops=ops_strategy, seed=st.integers(0, 2**63 - 1))
def test_every_action_is_well_formed_over_the_request(planner, names, ops, seed):
    result = planner.plan(_request(names, actions=ops, seed=seed), IMAGE)
    allowed = ops or list(PRIMITIVE_OPS)
    assert result.invalid_actions == []
    assert result.seed == seed
    assert len(result.actions) <= planner.max_actions
    for action in result.actions:
        assert action.op in allowed
        assert action.object in names
        if action.op == "place":
            assert action.target in names and action.target != action.object
            assert all(0 <= c <= 1000 for c in action.point)
    usable = [op for op in allowed if op != "place" or len(names) > 1]
    assert bool(result.actions) == bool(usable)  # empty only when no well-formed action exists
    assert result.usage.completion_tokens == 0 and result.usage.prompt_tokens == 0
    assert result.finish_reason == "stop" and result.steps == []


def test_same_request_same_plan_and_seeds_vary_it(planner):
    names = ["bowl_1", "bowl_2", "minifridge_1", "plate_3"]
    first = planner.plan(_request(names, seed=7), IMAGE)
    assert planner.plan(_request(names, seed=7), IMAGE).trace == first.trace
    traces = {planner.plan(_request(names, seed=s), IMAGE).trace for s in range(20)}
    assert len(traces) > 15


def test_without_a_seed_the_seed_comes_from_the_request_and_is_returned(planner):
    names = ["bowl_1", "minifridge_1"]
    first = planner.plan(_request(names, request_id="a"), IMAGE)
    again = planner.plan(_request(names, request_id="b"), IMAGE)  # the caller's id does not change the plan
    assert first.seed is not None and first.seed == again.seed and first.trace == again.trace
    other_step = planner.plan(_request(names, step=3), IMAGE)
    assert other_step.seed != first.seed
    replay = planner.plan(_request(names, seed=first.seed), IMAGE)
    assert replay.trace == first.trace


def test_the_trace_is_the_text_style_answer_it_parsed(planner):
    result = planner.plan(_request(["bowl_1", "minifridge_1"], seed=1), IMAGE)
    assert result.trace.startswith("Answer:\n")
    assert result.trace.splitlines()[1:] == [str(a) for a in result.actions]


def test_a_passed_deadline_raises(planner):
    with pytest.raises(DeadlineExceeded):
        planner.plan(_request(["bowl_1"]), IMAGE, deadline=time.monotonic() - 1)


def test_timing_is_measured(planner):
    result = planner.plan(_request(["bowl_1", "minifridge_1"], seed=2), IMAGE)
    assert result.decode_ms > 0 and result.prefill_ms == 0


def test_bad_max_actions_is_a_manifest_error(tmp_path):
    Manifest(name="r", kind="random", options={"max_actions": 0}).save(tmp_path)
    with pytest.raises(ManifestError, match="max_actions"):
        load_planner(tmp_path)
    Manifest(name="r", kind="random", options={"max_actions": "3"}).save(tmp_path)
    with pytest.raises(ManifestError, match="max_actions"):
        load_planner(tmp_path)
