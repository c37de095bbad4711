"""The 8B at full width on a CPU: Qwen3-VL-8B's published config with its depth cut (2 text layers, 4 vision blocks,
DeepStack at ViT blocks 1 and 2), random bf16 weights, the real tokenizer and image settings, through the ordinary
path: one LoRA (r 16) optimizer step of each curriculum stage, then `python -m server --device cpu --dtype float32`
loading the result (manifest -> base -> adapter) and answering POST /plan with a visual thought.

It computes in float32: on a CPU without bf16 matrix units (AVX2 only, like the CI machine) bf16 matmuls at these
widths run 4-300x slower than float32 depending on the operands' layout (one thread here: `a @ b`, 512x4096 by
4096x4096, 72 s against 0.26 s; its backward 4.7 s against 0.54 s; `F.linear` 256x4096 by 4096x4096, 0.98 s against
0.14 s), which took this test past CI's time limit. The bf16 paths are tested at tiny width (test_server_devices,
test_compile_check, and test_training_run's bf16 step of each stage).

What the tiny widths cannot show shows here: the 151,936 vocabulary rows and the visual-thought tokens in its
unused rows 151,669..151,671, the untied head, bf16 shards upcast on load, M-RoPE sections [24, 20, 20], DeepStack's
indexes, and 4096-wide latents. About 3.7 GB of weights on disk, 7.4 GB in float32; the test process and the server
hold them one after the other.
"""

from __future__ import annotations

import base64
import gc
import io
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import torch
from PIL import Image
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from apivot_client.models import PlanRequest
from planner.policy import DecodeSettings
from planner.random_base import QWEN3_VL_8B, write_random_checkpoint
from planner.registry import load_planner
from training.config import StageConfig, TrainConfig
from training.metrics import read_metrics
from training.train import run_curriculum

from test_server_cli import free_port
from test_server_common import GOAL, OBJECTS, ROOT, png_bytes
from test_training_common import training_data  # noqa: F401 (fixture)

pytestmark = pytest.mark.slow
DTYPE = "float32"  # what the training step and the server compute in (the module docstring says why not bf16)
VT_IDS = [151669, 151670, 151671]  # <|vt_start|>, <|vt_pad|>, <|vt_end|>: the first rows the tokenizer leaves unused


@pytest.fixture(scope="module")
def full_width(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("full-width") / "qwen3-vl-8b-cut"
    return write_random_checkpoint(out, text_layers=2, vision_layers=4, name="qwen3-vl-8b-cut", log=lambda _: None)


@pytest.fixture(scope="module")
def trained(full_width, training_data, tmp_path_factory) -> Path:  # noqa: F811
    """One LoRA step of each of the seed's three stages, float32 over the bf16 shards, batch 1."""
    out = tmp_path_factory.mktemp("full-width-run") / "apivot-8b-cut"
    config = TrainConfig(
        name="apivot-8b-cut", base_model=str(full_width), out=str(out), device="cpu", dtype=DTYPE,
        torch_threads=2, save_every=10, optim={"lr": 1e-4, "batch_size": 1, "grad_accum": 1, "max_steps": 1},
        stages=[StageConfig(name="comprehension", data=str(training_data["always"]), inject_targets=True),
                StageConfig(name="generation", data=str(training_data["always"]), lambda_vis=5.0),
                StageConfig(name="adaptive", data=str(training_data["adaptive"]), lambda_vis=5.0)],
    )
    assert run_curriculum(config, progress=False) == out
    return out


def test_the_folder_has_the_8bs_widths_and_a_valid_cut(full_width):
    published = json.loads((QWEN3_VL_8B / "config.json").read_text())
    written = json.loads((full_width / "base" / "config.json").read_text())
    text, vision = written["text_config"], written["vision_config"]
    for key in ("hidden_size", "intermediate_size", "num_attention_heads", "num_key_value_heads", "head_dim",
                "vocab_size", "rms_norm_eps"):
        assert text[key] == published["text_config"][key], key
    assert text["rope_parameters"]["mrope_section"] == [24, 20, 20] and text["rope_parameters"]["rope_theta"] == 5e6
    for key in ("hidden_size", "intermediate_size", "num_heads", "out_hidden_size", "patch_size",
                "spatial_merge_size", "temporal_patch_size", "num_position_embeddings"):
        assert vision[key] == published["vision_config"][key], key
    assert (text["num_hidden_layers"], vision["depth"], vision["deepstack_visual_indexes"]) == (2, 4, [1, 2])
    assert written["tie_word_embeddings"] is False
    # Every weight of the cut model is in a shard, at its shape, in bf16.
    index = json.loads((full_width / "base" / "model.safetensors.index.json").read_text())["weight_map"]
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

    with torch.device("meta"):
        model = Qwen3VLForConditionalGeneration._from_config(Qwen3VLConfig.from_pretrained(full_width / "base"))
    shapes = {name: list(t.shape) for name, t in model.state_dict().items()}
    assert set(index) == set(shapes)
    assert shapes["lm_head.weight"] == [151936, 4096] and len(shapes) == len(index)
    for shard in sorted(set(index.values())):
        with safe_open(str(full_width / "base" / shard), framework="pt") as fh:
            for name in fh.keys():
                assert fh.get_slice(name).get_shape() == shapes[name] and fh.get_slice(name).get_dtype() == "BF16"


def test_one_lora_step_of_each_stage_at_full_width(trained):
    records = read_metrics(trained / "run" / "metrics.jsonl")
    assert [(r["stage"], r["step"]) for r in records] == [("comprehension", 1), ("generation", 1), ("adaptive", 1)]
    for r in records:
        assert math.isfinite(r["loss"]) and r["ce_plan"] > 0 and r["ce_trace"] > 0 and r["tokens"] > 500
        assert math.isfinite(r["grad_norm"]) and r["grad_norm"] > 0
    assert records[0]["l_vis"] is None and all(0 < r["l_vis"] <= 2 for r in records[1:])
    adapter = json.loads((trained / "adapter" / "adapter_config.json").read_text())
    assert adapter["r"] == 16 and adapter["lora_alpha"] == 32
    assert adapter["trainable_token_indices"] == {"embed_tokens": VT_IDS, "lm_head": VT_IDS}
    weights = load_file(str(trained / "adapter" / "adapter_model.safetensors"))
    lora_a = weights["base_model.model.model.language_model.layers.1.mlp.down_proj.lora_A.weight"]
    assert tuple(lora_a.shape) == (16, 12288)


def _prefer_visual_thoughts(run: Path) -> int:
    """A random model never writes <|vt_start|> itself. Point the adapter's trained lm_head row of <|vt_start|> at
    twice the row of the model's first greedy token: its logit is then twice that token's, so the plan starts with
    a visual thought. Returns that token."""
    planner = load_planner(run, device="cpu", dtype=DTYPE)  # what the server loads: base + merged adapter
    request = PlanRequest(goal=GOAL, image="-", objects=OBJECTS)
    image = Image.open(io.BytesIO(png_bytes())).convert("RGB")
    batch = planner.decoder.encode_prompt(image, planner.prompt(request))
    first = planner.decoder.decode(batch, DecodeSettings(mode="never", max_new_tokens=1)).token_ids[0]
    row = planner.bundle.model.lm_head.weight[first].detach().clone()
    del planner, batch
    gc.collect()  # the server loads its own copy next
    path = run / "adapter" / "adapter_model.safetensors"
    tensors = load_file(str(path))
    key = "base_model.model.lm_head.token_adapter.trainable_tokens_delta"  # rows of VT_IDS, in that order
    tensors[key][0] = 2 * row
    save_file(tensors, str(path), metadata={"format": "pt"})
    return first


def test_the_trained_checkpoint_plans_with_a_visual_thought_over_http(trained, tmp_path):
    _prefer_visual_thoughts(trained)
    port, log = free_port(), tmp_path / "server.log"
    with log.open("w") as sink, subprocess.Popen(
        [sys.executable, "-m", "server", "--checkpoint", str(trained), "--device", "cpu", "--dtype", DTYPE,
         "--port", str(port), "--torch-threads", "2"], cwd=ROOT, stdout=sink, stderr=subprocess.STDOUT) as process:
        url = f"http://127.0.0.1:{port}"
        try:
            deadline = time.monotonic() + 600
            while _status(url + "/ready") != 200:
                assert process.poll() is None and time.monotonic() < deadline, log.read_text()
                time.sleep(0.2)
            planners = httpx.get(url + "/planners").json()["planners"]
            assert planners[0]["adapter"] == "adapter" and planners[0]["base_model"] == "base"
            body = {"goal": GOAL, "image": base64.b64encode(png_bytes()).decode(), "objects": OBJECTS,
                    "max_new_tokens": 24, "return_latents": True}
            response = httpx.post(url + "/plan", json=body, timeout=600)
            assert response.status_code == 200, response.text
            plan = response.json()
        finally:
            process.terminate()
            process.wait(timeout=60)
    usage = plan["usage"]
    assert usage["visual_thoughts"] >= 1 and usage["visual_thought_tokens"] == 18 * usage["visual_thoughts"]
    assert usage["image_tokens"] > 0 and usage["prompt_tokens"] > usage["image_tokens"]
    assert usage["completion_tokens"] == usage["reasoning_tokens"] + usage["answer_tokens"] > 0
    assert plan["latents"][0]["shape"] == [16, 4096]  # H at full width
    assert plan["trace"].startswith("<|vt_start|>" + "<|vt_pad|>" * 16 + "<|vt_end|>")


def _status(url: str) -> int:
    try:
        return httpx.get(url).status_code
    except httpx.TransportError:  # not listening yet
        return 0
