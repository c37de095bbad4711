"""Mode oracle over real HTTP: the request contract (422s naming the field), a model planner answering it, and the
harness's --mode oracle sending the expert's future images at every call, marked privileged."""

from __future__ import annotations

import httpx
import pytest

from apivot_client import build_request
from apivot_client.models import PlanResponse
from sim_harness.evaluation.loop import EpisodeLimits
from sim_harness.evaluation.planners import PlannerConfig
from sim_harness.evaluation.runlog import read_manifest, read_steps
from sim_harness.evaluation.runner import EvalConfig, run_eval

from test_server_common import RANDOM_CHECKPOINT, plan_body, png_b64, serve

SHORT = {"max_new_tokens": 24}


@pytest.fixture(scope="module")
def server(tiny_checkpoint):
    with serve(tiny_checkpoint, f"floor={RANDOM_CHECKPOINT}") as server:
        yield server


@pytest.mark.parametrize("fields, field", [
    ({"mode": "oracle"}, "oracle_images"),  # oracle mode without images
    ({"mode": "always", "oracle_images": [png_b64()]}, "oracle_images"),  # images without oracle mode
    ({"mode": "oracle", "oracle_images": []}, "oracle_images"),
    ({"mode": "oracle", "oracle_images": ["not base64!"]}, "oracle_images.0"),
    ({"mode": "oracle", "oracle_images": [png_b64(), "aGVsbG8="]}, "oracle_images.1"),  # not an image
    ({"mode": "oracle", "oracle_images": [png_b64()], "planner": "floor"}, "mode"),  # a planner without thoughts
])
def test_bad_oracle_requests_name_the_field(server, fields, field):
    response = httpx.post(server.url + "/plan", json=plan_body(**SHORT, **fields), timeout=60)
    assert response.status_code in (400, 422), response.text
    error = response.json()["error"]
    assert error["field"] == field, error


def test_a_model_planner_answers_mode_oracle(server):
    response = httpx.post(server.url + "/plan", json=plan_body(**SHORT, mode="oracle", oracle_images=[png_b64()]),
                          timeout=60)
    assert response.status_code == 200, response.text
    plan = PlanResponse.model_validate(response.json())
    assert plan.mode == "oracle"
    assert plan.usage.oracle_visual_thoughts <= plan.usage.visual_thoughts <= 1


def test_the_client_encodes_oracle_images_from_arrays_pil_and_bytes():
    import numpy as np
    from PIL import Image

    from test_server_common import png_bytes

    request = build_request(np.zeros((8, 8, 3), np.uint8), "g", {"bowl_1": (1, 2)}, mode="oracle",
                            oracle_images=[np.zeros((8, 8, 3), np.uint8), Image.new("RGB", (4, 4)), png_bytes()])
    assert len(request.oracle_images) == 3 and all(isinstance(im, str) and im for im in request.oracle_images)


def test_harness_mode_oracle_sends_the_experts_future_images(server, tmp_path):
    out = tmp_path / "oracle"
    run_eval(EvalConfig(
        suite="containment/id", episodes=1, out=out, workers=1, progress=False,
        planner=PlannerConfig(endpoints=(server.url,), mode="oracle", max_new_tokens=32, ready_timeout_s=120),
        limits=EpisodeLimits(max_steps=2),
    ))
    manifest = read_manifest(out)
    assert manifest.label.endswith("(oracle)")
    assert manifest.planner_info["privileged"] is True
    steps = read_steps(out)
    assert steps and all(s.response_id is not None for s in steps)  # every call was answered: images were sent


def test_the_oracle_futures_walk_the_experts_plan_and_match_the_real_scene():
    """The loop renders the expert's futures once and walks them: each image is the scene the executed subgoal
    really leads to, a subgoal done leaves the images, and any other action drops them."""
    import numpy as np

    from sim_harness.env import KitchenEnv
    from sim_harness.evaluation.planners import OracleFutures
    from sim_harness.suites import make_instance

    env = KitchenEnv(make_instance("containment/id", 0, 0), image_size=64)
    try:
        futures = OracleFutures.plan_from(env)
        plan, images = list(futures.plan), futures.images()
        assert len(plan) >= 2 and len(images) == len(futures.ends) >= 1
        end = futures.ends[0]
        for action in plan[: end + 1]:
            assert env.step(action).ok
            assert futures.advance(action, True) is (futures.done < len(plan))
        assert np.array_equal(env.observe().rgb, images[0])  # the rendered future is the real one
        assert len(futures.images()) == len(images) - 1
        assert [np.array_equal(a, b) for a, b in zip(futures.images(), images[1:])] == [True] * (len(images) - 1)
        pick = next(i for i in range(end + 1, len(plan)) if plan[i].op == "pick")
        for action in plan[end + 1 : pick + 1]:
            assert env.step(action).ok and futures.advance(action, True)
        held = OracleFutures.plan_from(env)  # planned afresh with an object in hand: its place is a subgoal alone
        assert held.plan[0].op == "place" and len(held.images()) == len(futures.images())
        assert futures.advance(plan[0], False) is False  # a failed action leaves the plan
        assert futures.advance(plan[0], True) is False  # so does one that is not the plan's next
        assert futures.advance(None, True) is False
    finally:
        env.close()
