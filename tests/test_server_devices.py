"""Where and how model planners run: `--device`, `--dtype`, `--attn-implementation`, and the one error a base model
that is neither a folder nor in the Hugging Face cache gives."""

import os
import subprocess
import sys

import httpx
import pytest
import torch

from planner.manifest import Manifest

from test_server_common import ROOT, plan_body, serve

SERVER = [sys.executable, "-m", "server"]


def run(args, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(SERVER + args, cwd=ROOT, capture_output=True, text=True, timeout=300, **kwargs)


def test_a_checkpoint_served_in_bfloat16_with_eager_attention_plans(tiny_checkpoint):
    with serve(tiny_checkpoint, device="cpu", dtype="bfloat16", attn_implementation="eager") as server:
        planner = server.app.state.service.workers["tiny-random"].planner
        weights = {p.dtype for p in planner.bundle.model.parameters()}
        assert planner.bundle.dtype == torch.bfloat16 and weights == {torch.bfloat16}
        assert planner.bundle.model.config._attn_implementation == "eager"
        response = httpx.post(server.url + "/plan", json=plan_body(max_new_tokens=6, mode="always"), timeout=60)
        assert response.status_code == 200, response.text
        assert response.json()["usage"]["completion_tokens"] > 0


@pytest.mark.parametrize("flag, value, message", [
    ("--dtype", "float8", "dtype must be one of auto, float32, bfloat16, float16"),
    ("--device", "gpu0", "device must be auto, cpu, cuda or cuda:N"),
    ("--attn-implementation", "fast", "attn_implementation must be one of sdpa, eager"),
])
def test_bad_device_settings_are_usage_errors(tiny_checkpoint, flag, value, message):
    result = run(["--checkpoint", str(tiny_checkpoint), flag, value])
    assert result.returncode == 2 and message in result.stderr, result.stderr


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error of a machine without a GPU")
def test_cuda_without_a_gpu_stops_the_server_naming_it(tiny_checkpoint):
    result = run(["--checkpoint", str(tiny_checkpoint), "--device", "cuda", "--port", "0", "--log-level", "warning"])
    assert result.returncode == 1 and "device cuda asked for, but torch sees no CUDA GPU" in result.stderr


def test_a_hub_model_missing_from_the_cache_gives_one_error_naming_the_cache_and_the_fix(tmp_path):
    checkpoint, cache = tmp_path / "ckpt", tmp_path / "empty-cache"
    cache.mkdir()
    Manifest(name="qwen3-vl-8b", kind="model", base_model="Qwen/Qwen3-VL-8B-Instruct").save(checkpoint)
    env = dict(os.environ, HF_HUB_CACHE=str(cache), HF_HUB_OFFLINE="1")
    result = run(["--checkpoint", str(checkpoint), "--port", "0", "--log-level", "warning"], env=env)
    assert result.returncode == 1
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, result.stderr
    assert "'Qwen/Qwen3-VL-8B-Instruct' is not a local folder and is not in the Hugging Face cache" in errors[0]
    assert str(cache / "models--Qwen--Qwen3-VL-8B-Instruct") in errors[0]
    assert "`hf download Qwen/Qwen3-VL-8B-Instruct`" in errors[0]
