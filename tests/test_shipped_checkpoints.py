"""The trained checkpoints shipped in checkpoints/ (make tiny-checkpoints): they load as committed, and on the README's
sample observation they plan the way their training taught them — a closed, grammatical trace whose actions name
objects of the scene. An untrained model (checkpoints/tiny-random) fails these checks, so they test the training."""

from __future__ import annotations

import base64
import io
from pathlib import Path

import pytest
from PIL import Image

from apivot_client.models import PlanRequest
from planner.manifest import Manifest
from planner.runtime import ModelPlanner

REPO = Path(__file__).resolve().parent.parent
SAMPLE = PlanRequest.model_validate_json((REPO / "docs" / "sample_request.json").read_text())
TRAINED = ("apivot-tiny", "text-tiny")


@pytest.fixture(scope="module")
def planners():
    loaded: dict[str, ModelPlanner] = {}

    def get(name: str) -> ModelPlanner:
        if name not in loaded:
            loaded[name] = ModelPlanner.from_checkpoint(REPO / "checkpoints" / name)
        return loaded[name]

    return get


def plan(planner: ModelPlanner, **update):
    request = SAMPLE.model_copy(update={"max_new_tokens": 768, **update})
    image = Image.open(io.BytesIO(base64.b64decode(request.image))).convert("RGB")
    return planner.plan(request, image)


def test_shipped_adapters_name_the_shipped_base():
    base = Manifest.load(REPO / "checkpoints" / "tiny-base")
    assert base.adapter is None and base.prompt_style == "text"
    for name in TRAINED:
        manifest = Manifest.load(REPO / "checkpoints" / name)
        assert manifest.name == name
        assert (REPO / "checkpoints" / name / manifest.base_model).resolve() == (REPO / "checkpoints/tiny-base/base").resolve()
        assert (REPO / "checkpoints" / name / manifest.adapter / "adapter_config.json").is_file()
    assert Manifest.load(REPO / "checkpoints" / "apivot-tiny").prompt_style == "apivot"
    assert Manifest.load(REPO / "checkpoints" / "text-tiny").prompt_style == "text"


@pytest.mark.parametrize("name", TRAINED)
def test_trained_planner_answers_the_sample_with_a_grammatical_plan(planners, name):
    result = plan(planners(name))
    scene = {o.name for o in SAMPLE.objects}
    assert result.finish_reason == "stop", result.trace
    assert result.invalid_actions == [], result.invalid_actions
    assert result.actions, result.trace
    for action in result.actions:
        assert action.object in scene
        assert action.target in scene | {None}


@pytest.mark.parametrize("mode", ["always", "never"])
def test_apivot_tiny_obeys_the_visual_thought_mode(planners, mode):
    result = plan(planners("apivot-tiny"), mode=mode)
    assert result.finish_reason == "stop", result.trace
    if mode == "always":
        assert result.usage.visual_thoughts == len(result.steps) > 0
        assert result.actions and not result.invalid_actions, result.trace
    else:
        # No plan is asserted: trained where most steps end in a visual thought, the tiny model often loses its way
        # when they are masked (docs/results.md measures how often).
        assert result.usage.visual_thoughts == 0 and "<|vt_start|>" not in result.trace
