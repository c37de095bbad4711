"""Whole runs of the curriculum on the tiny model: the checkpoint it writes, served by the real server with the
logits training computed; Stage 1 leaving f_phi alone; stages chained; resuming; text SFT as a full fine-tune."""

from __future__ import annotations

import base64
import json
import os
import signal
import subprocess
import sys
import time

import httpx
import pytest
import torch
from safetensors.torch import load_file

from apivot_client.models import PlanRequest
from planner.sequence import CachedSequence
from planner.manifest import Manifest, verify_hashes
from planner.modeling import stop_token_ids
from planner.registry import load_planner
from training.collator import Collator, load_image, model_inputs
from training.config import StageConfig, TrainConfig
from training.data import DataError, load_examples
from training.metrics import read_metrics
from training.model import BaseSource, load_trainee
from training.train import TrainingError, micro_batch_schedule, run_curriculum

from test_server_common import serve
from test_training_common import (  # noqa: F401 (fixtures)
    ROOT,
    run_cli,
    tiny_config,
    trained_run,
    training_data,
)

K = 16


def _trainee_of(run, stage_folder):
    """A stage result loaded the way training loads it (PEFT, not merged)."""
    config = TrainConfig(base_model=str(run / "base"), out=str(run))
    base = BaseSource(model_ref=str(run / "base"), processor_ref=str(run / "base"), f_phi=None)
    return load_trainee(config, base, start_from=stage_folder, device=torch.device("cpu"), dtype=torch.float32)


def test_the_curriculum_writes_a_servable_checkpoint(trained_run, tiny_checkpoint):
    manifest = Manifest.load(trained_run)
    assert (manifest.kind, manifest.base_model, manifest.adapter) == ("model", "base", "adapter")
    assert manifest.num_latent_tokens == K and manifest.prompt_style == "apivot"
    assert (trained_run / "adapter" / "adapter_config.json").is_file() and (trained_run / "f_phi.safetensors").is_file()
    adapter = json.loads((trained_run / "adapter" / "adapter_config.json").read_text())
    assert sorted(adapter["target_modules"]) == sorted(["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj",
                                                        "up_proj", "down_proj"])
    assert set(adapter["trainable_token_indices"]) == {"embed_tokens", "lm_head"}
    stages = trained_run / "run" / "stages"
    assert sorted(p.name for p in stages.iterdir()) == ["1-comprehension", "2-generation", "3-adaptive"]
    assert all(Manifest.load(p).adapter == "adapter" for p in stages.iterdir())  # each stage result is servable
    for checkpoint in [trained_run, *stages.iterdir()]:  # each with the hashes --verify-checkpoints checks
        verify_hashes(checkpoint)

    # Stage 1 leaves f_phi as it was; Stages 2 and 3 train it.
    base_f_phi = load_file(str(tiny_checkpoint / "f_phi.safetensors"))
    by_stage = {p.name: load_file(str(p / "f_phi.safetensors")) for p in stages.iterdir()}
    assert all(torch.equal(by_stage["1-comprehension"][n], t) for n, t in base_f_phi.items())
    assert any(not torch.equal(by_stage["2-generation"][n], t) for n, t in base_f_phi.items())
    final = load_file(str(trained_run / "f_phi.safetensors"))
    assert all(torch.equal(final[n], t) for n, t in by_stage["3-adaptive"].items())

    records = read_metrics(trained_run / "run" / "metrics.jsonl")
    assert [(r["stage"], r["step"]) for r in records] == [
        (s, i) for s in ("comprehension", "generation", "adaptive") for i in (1, 2)]
    for r in records:
        assert r["ce_plan"] > 0 and r["ce_trace"] > 0 and r["tokens_per_s"] > 0
        assert (r["l_vis"] is None) == (r["stage"] == "comprehension")


def test_each_stage_starts_from_the_previous_stages_weights(trained_run, training_data):
    """Stage 2's first step runs at lr 0 (warm-up), so its logged loss is the loss of Stage 1's result on the
    first micro-batch of Stage 2's data order."""
    trainee = _trainee_of(trained_run, trained_run / "run" / "stages" / "1-comprehension")
    examples = load_examples(training_data["always"], prompt_style="apivot", k=K)
    order = micro_batch_schedule(len(examples), batch_size=1, world=1, rank=0, seed=0 + 1000 * 2, count=1)
    from training.targets import build_visual_targets

    paths = sorted({p for e in examples for p in e.thought_images})
    targets = build_visual_targets(trainee.qwen, trainee.processor, paths, k=K, size=None,
                                   cache_dir=trained_run / "run" / "visual_targets", encode=False)
    batch = Collator(trainee.processor, trainee.vt_ids, k=K, prompt_style="apivot", visual_target=targets)(
        [examples[i] for i in order[0]])
    from training.model import CurriculumModel

    with torch.no_grad():
        parts = CurriculumModel(trainee.qwen, trainee.f_phi, trainee.vt_ids, K)(batch, inject=False, align=True)
    logged = next(r for r in read_metrics(trained_run / "run" / "metrics.jsonl")
                  if r["stage"] == "generation" and r["step"] == 1)
    assert logged["lr"] == 0.0
    for key in ("ce_plan", "ce_trace", "l_vis"):
        assert abs(float(parts[key]) - logged[key]) < 1e-4, key


def test_the_server_plans_with_the_logits_of_training(trained_run, training_data):
    example = load_examples(training_data["adaptive"], prompt_style="apivot", k=K)[0]
    record = example.record
    trainee = _trainee_of(trained_run, trained_run)  # the final checkpoint, as PEFT during training
    collator = Collator(trainee.processor, trainee.vt_ids, k=K, prompt_style="apivot")
    encoded = collator.encode(example)
    n = encoded.prompt_length
    batch = collator([example])
    with torch.no_grad():
        hidden = trainee.qwen.model(**model_inputs(batch)).last_hidden_state[0]  # [L, d]
        logits = trainee.qwen.lm_head(hidden).float()  # [L, V]

    # The runtime, loaded by the server's own loader (adapter merged), teacher-forced on the reference output
    # exactly as it decodes: text tokens one at a time, each visual thought as one chunk.
    planner = load_planner(trained_run)
    decoder = planner.decoder
    request = PlanRequest(goal=record.goal, image=base64.b64encode(example.image_path.read_bytes()).decode(),
                          objects=record.objects, constraints=record.constraints, n_arms=record.n_arms)
    prompt = decoder.encode_prompt(load_image(example.image_path), planner.prompt(request))
    assert prompt["input_ids"][0].tolist() == encoded.input_ids[:n]
    assistant = encoded.input_ids[n:]
    with torch.inference_mode():
        seq = CachedSequence(decoder, prompt, capacity=len(assistant) + 8)
        torch.testing.assert_close(seq.logits, logits[n - 1], rtol=1e-4, atol=1e-4)
        at, thoughts = 0, 0
        while at < len(assistant) - 1:  # the end-of-turn token is never fed
            chunk = trainee.vt_ids.span(K) if assistant[at] == trainee.vt_ids.start else [assistant[at]]
            fed = seq.feed(chunk)
            last = n + at + len(chunk) - 1
            torch.testing.assert_close(seq.logits, logits[last], rtol=1e-4, atol=1e-4)
            if len(chunk) > 1:
                torch.testing.assert_close(fed[1 : 1 + K], hidden[n + at + 1 : n + at + 1 + K], rtol=1e-4, atol=1e-4)
                thoughts += 1
            at += len(chunk)
    assert thoughts == len(example.thought_images) > 0

    # And over HTTP: /plan's greedy trace is the one training's logits give, token by token.
    config = trainee.qwen.config  # mode "never": no thought; a planner never writes image tokens either
    blocked = [*trainee.vt_ids.as_tuple(), config.image_token_id, config.video_token_id,
               config.vision_start_token_id, config.vision_end_token_id]
    stops = stop_token_ids(trainee.qwen, trainee.processor.tokenizer)
    ids = list(encoded.input_ids[:n])
    generated = []
    for _ in range(12):
        step = dict(batch, input_ids=torch.tensor([ids]), attention_mask=torch.ones(1, len(ids), dtype=torch.long),
                    mm_token_type_ids=torch.tensor([encoded.mm_token_type_ids[:n] + [0] * len(generated)]))
        with torch.no_grad():
            last = trainee.qwen.lm_head(trainee.qwen.model(**model_inputs(step)).last_hidden_state[0, -1]).float()
        last[blocked] = float("-inf")
        token = int(last.argmax())
        if token in stops:
            break
        ids.append(token)
        generated.append(token)
    expected = trainee.processor.tokenizer.decode(generated, skip_special_tokens=False)
    with serve(trained_run) as server:
        body = request.model_dump(mode="json") | {"mode": "never", "max_new_tokens": 12}
        response = httpx.post(server.url + "/plan", json=body, timeout=120)
    assert response.status_code == 200, response.text
    assert response.json()["trace"] == expected


def test_skipping_a_stage_chains_the_ones_left(tiny_checkpoint, training_data, tmp_path):
    out = tmp_path / "no-stage-2"
    config = tiny_config(tiny_checkpoint, out, training_data, optim={"lr": 5e-3, "batch_size": 1, "grad_accum": 1,
                                                                      "max_steps": 1, "warmup_ratio": 0.0})
    assert run_curriculum(config, skip_stages=[2], progress=False) == out
    stages = sorted(p.name for p in (out / "run" / "stages").iterdir())
    assert stages == ["1-comprehension", "3-adaptive"]
    assert "stage 3 (adaptive)" in Manifest.load(out / "run" / "stages" / "3-adaptive").notes
    assert {r["stage"] for r in read_metrics(out / "run" / "metrics.jsonl")} == {"comprehension", "adaptive"}


def test_a_run_on_restated_traces_says_so_and_a_stage_mixing_them_is_refused(trained_run, tiny_checkpoint,
                                                                               training_data, tmp_path):
    restated = tmp_path / "restated"
    run_cli("sim_harness", "datagen", "variant", "--src", str(training_data["adaptive"].parent / "source"),
            "--modality", "adaptive", "--restate-points", "--restate-occupants", "--out", str(restated))
    one_step = {"lr": 5e-3, "batch_size": 1, "grad_accum": 1, "max_steps": 1, "warmup_ratio": 0.0}
    out = tmp_path / "restated-run"
    config = tiny_config(tiny_checkpoint, out, training_data, optim=one_step,
                         stages=[StageConfig(name="adaptive", data=str(restated))])
    assert run_curriculum(config, progress=False) == out
    for said in (Manifest.load(out), Manifest.load(out / "run" / "stages" / "1-adaptive")):
        assert said.restated_points and said.restated_occupants
    assert not Manifest.load(trained_run).restated_points and not Manifest.load(trained_run).restated_occupants
    mixed = tmp_path / "mixed"
    config = tiny_config(tiny_checkpoint, mixed, training_data, optim=one_step,
                         stages=[StageConfig(name="adaptive", data=[str(restated), str(training_data["adaptive"])])])
    with pytest.raises(DataError, match="mixes traces made with --restate-points"):
        run_curriculum(config, progress=False)
    # refused before a step: no metrics, no stage, no checkpoint
    assert not (mixed / "run" / "metrics.jsonl").exists()
    assert not (mixed / "run" / "stages").exists() and not (mixed / "planner.json").exists()


def test_one_step_of_each_stage_in_bfloat16(tiny_checkpoint, training_data, tmp_path):
    """bf16 training at tiny width (the full-width test computes in float32, see its docstring): each stage's
    losses finite and positive, and the result served in bf16."""
    out = tmp_path / "bf16"
    config = tiny_config(tiny_checkpoint, out, training_data, dtype="bfloat16",
                         optim={"lr": 5e-3, "batch_size": 1, "grad_accum": 1, "max_steps": 1, "warmup_ratio": 0.0})
    assert run_curriculum(config, progress=False) == out
    records = read_metrics(out / "run" / "metrics.jsonl")
    assert [r["stage"] for r in records] == ["comprehension", "generation", "adaptive"]
    for r in records:
        assert r["loss"] > 0 and r["ce_plan"] > 0 and 0 < r["grad_norm"] < float("inf")
    assert all(0 < r["l_vis"] <= 2 for r in records[1:])
    planner = load_planner(out, dtype="bfloat16")
    assert planner.bundle.dtype == torch.bfloat16


def test_text_sft_as_a_full_fine_tune_writes_a_plain_base(tiny_checkpoint, training_data, tmp_path):
    out = tmp_path / "text-base"
    config = tiny_config(
        tiny_checkpoint, out, training_data, name="text-base", prompt_style="text", full_finetune=True,
        optim={"lr": 1e-3, "batch_size": 1, "grad_accum": 1, "max_steps": 1, "warmup_ratio": 0.0},
        stages=[StageConfig(name="text_sft", data=str(training_data["text"]))],
    )
    assert run_curriculum(config, progress=False) == out
    manifest = Manifest.load(out)
    assert (manifest.base_model, manifest.adapter, manifest.prompt_style) == ("base", None, "text")
    verify_hashes(out)  # its own base/ included
    assert (out / "base" / "config.json").is_file() and (out / "base" / "tokenizer.json").is_file()
    trained = load_file(str(out / "base" / "model.safetensors"))
    original = load_file(str(tiny_checkpoint / "base" / "model.safetensors"))
    vision = [n for n in original if ".visual." in n]
    assert vision and all(torch.equal(trained[n], original[n]) for n in vision)
    assert not torch.equal(trained["model.language_model.layers.0.mlp.up_proj.weight"],
                           original["model.language_model.layers.0.mlp.up_proj.weight"])
    assert load_planner(out).info().prompt_style == "text"  # the server's loader takes it as it is

    # A later run names it as its base and adds LoRA on top.
    lora = tiny_config(out, tmp_path / "text-lora", training_data, name="text-lora", prompt_style="text",
                       optim={"lr": 1e-3, "batch_size": 1, "grad_accum": 1, "max_steps": 1},
                       stages=[StageConfig(name="text_sft", data=str(training_data["text"]))])
    final = run_curriculum(lora, progress=False)
    assert Manifest.load(final).adapter == "adapter"
    assert load_file(str(final / "base" / "model.safetensors")).keys() == trained.keys()


def test_a_base_build_may_train_the_vision_tower_but_no_stage_with_visual_targets(
    tiny_checkpoint, training_data, tmp_path
):
    out = tmp_path / "vision-base"
    config = tiny_config(
        tiny_checkpoint, out, training_data, name="vision-base", prompt_style="text", full_finetune=True,
        train_vision_tower=True,
        optim={"lr": 1e-3, "batch_size": 1, "grad_accum": 1, "max_steps": 1, "warmup_ratio": 0.0},
        stages=[StageConfig(name="text_sft", data=str(training_data["text"]))],
    )
    run_curriculum(config, progress=False)
    trained = load_file(str(out / "base" / "model.safetensors"))
    original = load_file(str(tiny_checkpoint / "base" / "model.safetensors"))
    assert any(not torch.equal(trained[n], original[n]) for n in original if ".visual." in n)
    with pytest.raises(ValueError, match="cannot train it at the same time"):
        tiny_config(tiny_checkpoint, out, training_data, full_finetune=True, train_vision_tower=True,
                    stages=[StageConfig(name="generation", data=str(training_data["always"]), lambda_vis=5.0)])


def _write_config(path, base, out, data, **extra):
    lines = [f'name = "resume"', f'base_model = "{base}"', f'out = "{out}"', "save_every = 1", "torch_threads = 1",
             *[f"{k} = {json.dumps(v)}" for k, v in extra.items()],
             "[optim]", "lr = 5e-3", "batch_size = 1", "grad_accum = 1", "max_steps = 5",
             "[[stages]]", 'name = "generation"', f'data = "{data}"', "lambda_vis = 5.0"]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.slow
def test_an_interrupted_run_resumes_to_the_weights_of_an_uninterrupted_one(tiny_checkpoint, training_data, tmp_path):
    out = tmp_path / "interrupted"
    config = _write_config(tmp_path / "resume.toml", tiny_checkpoint, out, training_data["always"])
    command = [sys.executable, "-m", "training", "curriculum", "--config", str(config), "--no-progress"]
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    resume = out / "run" / "stages" / "1-generation.resume"
    deadline = time.monotonic() + 240
    while not (resume.is_dir() and any(p.name.startswith("step-") for p in resume.iterdir())):
        assert process.poll() is None and time.monotonic() < deadline, process.communicate()[0]
        time.sleep(0.05)
    process.send_signal(signal.SIGINT)
    output, _ = process.communicate(timeout=120)
    assert process.returncode == 130, output
    assert "run again to resume" in output
    assert not (out / "planner.json").exists() and not (out / "run" / "stages" / "1-generation").exists()
    stopped_at = int(next(resume.iterdir()).name.split("-")[1])
    assert 1 <= stopped_at < 5

    finished = run_cli("training", "curriculum", "--config", str(config), "--no-progress")
    assert f"resuming after step {stopped_at} of 5" in finished.stderr
    steps = [r["step"] for r in read_metrics(out / "run" / "metrics.jsonl")]
    assert steps == [1, 2, 3, 4, 5]  # the steps after the last save, run again, are logged once
    assert not resume.exists() and Manifest.load(out).adapter == "adapter"

    straight = tmp_path / "straight"
    run_cli("training", "curriculum", "--config", str(_write_config(tmp_path / "straight.toml", tiny_checkpoint,
                                                                     straight, training_data["always"])), "--no-progress")
    resumed_weights = load_file(str(out / "adapter" / "adapter_model.safetensors"))
    straight_weights = load_file(str(straight / "adapter" / "adapter_model.safetensors"))
    assert resumed_weights.keys() == straight_weights.keys()
    for name, tensor in straight_weights.items():
        torch.testing.assert_close(resumed_weights[name], tensor, rtol=0, atol=1e-6)


def test_the_cli_names_what_is_wrong(tiny_checkpoint, training_data, tmp_path):
    missing = run_cli("training", "curriculum", "--config", str(tmp_path / "nope.toml"), check=False)
    assert missing.returncode == 2 and "config file not found" in missing.stderr
    config = _write_config(tmp_path / "c.toml", tiny_checkpoint, tmp_path / "out", tmp_path / "no-data")
    no_data = run_cli("training", "curriculum", "--config", str(config), "--no-progress", check=False)
    assert no_data.returncode == 2 and "no examples.jsonl" in no_data.stderr
    with pytest.raises(TrainingError, match="--stage 4 is not an enabled stage"):
        run_curriculum(tiny_config(tiny_checkpoint, tmp_path / "out2", training_data), only_stage=4)
    with pytest.raises(TrainingError, match="starts from .*1-comprehension, which is not trained yet"):
        run_curriculum(tiny_config(tiny_checkpoint, tmp_path / "out3", training_data), only_stage=2, progress=False)


def _tower_outputs(model, image) -> tuple[torch.Tensor, torch.Tensor]:
    """(what the planner's observations go through, Z_gt's encoder E) of one image: their pooled features."""
    from planner.latent import frozen_vision_encoder

    pixels = model_inputs_pixels(model, image)
    with torch.no_grad():
        seen = model.model.visual(*pixels).pooler_output
        encoded = frozen_vision_encoder(model)(*pixels).pooler_output
    return seen, encoded


def model_inputs_pixels(model, image):
    from planner.modeling import load_processor

    processor = load_processor(str(ROOT / "checkpoints" / "tiny-base" / "base"))
    out = processor.image_processor(images=[image], return_tensors="pt")
    return out["pixel_values"].to(model.dtype), out["image_grid_thw"]


def test_a_lora_run_trains_a_copy_of_the_vision_tower_and_z_gt_stays_the_frozen_towers(
    trained_run, tiny_checkpoint, training_data, tmp_path
):
    """``train_vision_tower`` with LoRA: the adapter saves a trained copy of the tower, the served planner sees
    through it, and Z_gt (training's targets, the oracle's latents) still come from the base's frozen tower, also
    when the run continues an adapter that never trained the tower."""
    import shutil

    from planner.latent import encode_visual_targets
    from planner.modeling import load_base_model

    out = tmp_path / "tower"
    stages = out / "run" / "stages"
    stages.mkdir(parents=True)
    shutil.copytree(trained_run, stages / "1-adaptive", ignore=shutil.ignore_patterns("run"))  # it trained no tower
    config = tiny_config(
        tiny_checkpoint, out, training_data, name="tower", train_vision_tower=True,
        optim={"lr": 1e-2, "batch_size": 1, "grad_accum": 1, "max_steps": 1, "warmup_ratio": 0.0},
        stages=[StageConfig(name="adaptive", data=str(training_data["adaptive"]), lambda_vis=5.0),
                StageConfig(name="more", data=str(training_data["adaptive"]), lambda_vis=5.0)],
    )
    run_curriculum(config, progress=False)

    saved = load_file(str(out / "adapter" / "adapter_model.safetensors"))
    original = load_file(str(tiny_checkpoint / "base" / "model.safetensors"))
    tower = {k.removeprefix("base_model.model."): v for k, v in saved.items() if ".visual." in k}
    assert set(tower) == {n for n in original if ".visual." in n}
    assert any(not torch.equal(v, original[n]) for n, v in tower.items())
    assert "visual" in json.loads((out / "adapter" / "adapter_config.json").read_text())["modules_to_save"]
    from planner.modeling import VisualThoughtTokenIds
    from training.model import lora_config

    new = lora_config(config, VisualThoughtTokenIds(start=1, pad=2, end=3))  # a new adapter, not a continued one
    frozen = lora_config(config.model_copy(update={"train_vision_tower": False}), VisualThoughtTokenIds(1, 2, 3))
    assert "visual" in new.modules_to_save and "visual" not in (frozen.modules_to_save or [])

    image = load_image(ROOT / "docs" / "scenes" / "containment.png")
    base = load_base_model(str(tiny_checkpoint / "base"), device=torch.device("cpu"), dtype=torch.float32)
    base_seen, _ = _tower_outputs(base, image)
    bundle = load_planner(out).bundle  # merged, as served
    seen, encoded = _tower_outputs(bundle.model, image)
    assert not torch.allclose(seen, base_seen, atol=1e-4)  # it sees through the trained copy
    torch.testing.assert_close(encoded, base_seen, rtol=0, atol=0)
    targets = encode_visual_targets(bundle.model, bundle.processor, [image], k=K, size=bundle.visual_target_size)
    torch.testing.assert_close(targets, encode_visual_targets(base, bundle.processor, [image], k=K,
                                                              size=bundle.visual_target_size), rtol=0, atol=0)
