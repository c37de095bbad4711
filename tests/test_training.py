"""The training pieces on the tiny Qwen3-VL: config, collator (against the runtime's own tokenization), Z_gt and its
cache, Stage 1 injection, what trains, and Stage 2's alignment loss."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from transformers import get_cosine_schedule_with_warmup

from planner.grammar import ANSWER_OPEN, THINK_CLOSE, THINK_OPEN
from planner.modeling import VisualThoughtTokenIds, load_planner_model, stop_token_ids
from planner.decoding import Decoder
from training.collator import IGNORE, Collator, load_image
from training.config import ConfigError, TrainConfig, apply_overrides, load_config
from training.data import DataError, load_examples
from training.model import (
    CurriculumModel, ModelSetupError, check_vision_tower_frozen, is_vision_tower_weight, load_trainee, lora_config,
    pad_states, resolve_base, visual_alignment_loss,
)
from training.targets import build_visual_targets, cache_file, encoder_fingerprint
from training.train import RunLayout, TrainingError, _check_or_write_run_config, parameter_groups

from test_training_common import ROOT, tiny_config, training_data  # noqa: F401 (fixtures)

K = 16


@pytest.fixture(scope="module")
def trainee(tiny_checkpoint, tmp_path_factory):
    config = TrainConfig(base_model=str(tiny_checkpoint), out=str(tmp_path_factory.mktemp("unused")))
    return load_trainee(config, resolve_base(str(tiny_checkpoint), K), start_from=None,
                        device=torch.device("cpu"), dtype=torch.float32)


@pytest.fixture(scope="module")
def targets(trainee, training_data, tmp_path_factory):
    examples = load_examples(training_data["always"], prompt_style="apivot", k=K)
    paths = sorted({p for e in examples for p in e.thought_images})
    return build_visual_targets(trainee.qwen, trainee.processor, paths, k=K, size=None,
                                cache_dir=tmp_path_factory.mktemp("z-cache"))


# ---- config ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("train_embeddings", [False, True])
@pytest.mark.parametrize("train_vision_tower", [False, True])
def test_the_adapter_saves_the_vision_tower_and_the_embeddings_only_when_asked(train_embeddings, train_vision_tower):
    config = TrainConfig(lora={"r": 4, "alpha": 16, "dropout": 0.1, "train_embeddings": train_embeddings},
                         train_vision_tower=train_vision_tower)
    adapter = lora_config(config, VisualThoughtTokenIds(start=7, pad=8, end=9))
    saved = (["embed_tokens", "lm_head"] if train_embeddings else []) + (["visual"] if train_vision_tower else [])
    assert sorted(adapter.modules_to_save or []) == sorted(saved)
    # Without the whole embedding, only the visual-thought rows of it (and of lm_head) train.
    rows = None if train_embeddings else {"embed_tokens": [7, 8, 9], "lm_head": [7, 8, 9]}
    assert adapter.trainable_token_indices == rows
    # Not PEFT's defaults, so an argument lora_config forgets to pass shows.
    assert (adapter.r, adapter.lora_alpha, adapter.lora_dropout, adapter.bias) == (4, 16, 0.1, "none")
    assert "visual" not in str(adapter.target_modules)  # LoRA stays off the tower; a copy of it trains instead


def test_a_lora_on_the_vision_tower_is_refused_naming_the_layer(tiny_checkpoint, tmp_path):
    # Z_gt is the frozen tower's output: a LoRA on its attention (`qkv` is the tower's name alone) would move it.
    config = TrainConfig(base_model=str(tiny_checkpoint), out=str(tmp_path), lora={"target_modules": ["q_proj", "qkv"]})
    with pytest.raises(ModelSetupError, match=r"LoRA reached the vision tower \(blocks\.0\.attn\.qkv\)"):
        load_trainee(config, resolve_base(str(tiny_checkpoint), K), start_from=None,
                     device=torch.device("cpu"), dtype=torch.float32)


def test_a_trainable_weight_in_the_frozen_vision_tower_is_refused_naming_it(trainee):
    check_vision_tower_frozen(trainee.qwen)  # a LoRA run's tower is frozen as loaded
    weight = trainee.qwen.model.visual.blocks[1].mlp.linear_fc2.weight
    weight.requires_grad_(True)
    try:
        trained = r"vision tower weights would train: \['blocks\.1\.mlp\.linear_fc2\.weight'\]"
        with pytest.raises(ModelSetupError, match=trained):
            check_vision_tower_frozen(trainee.qwen)
    finally:
        weight.requires_grad_(False)


def test_the_vision_towers_copy_trains_at_its_own_rate_through_the_schedule(tiny_checkpoint, tmp_path):
    config = TrainConfig(base_model=str(tiny_checkpoint), out=str(tmp_path), train_vision_tower=True,
                         optim={"vision_tower_lr": 2e-4})
    tower_trainee = load_trainee(config, resolve_base(str(tiny_checkpoint), K), start_from=None,
                                 device=torch.device("cpu"), dtype=torch.float32)
    named = tower_trainee.language_model_parameters()
    copy = {id(p) for p in tower_trainee.qwen.model.visual.modules_to_save["default"].parameters()}
    frozen = {id(p) for p in tower_trainee.qwen.model.visual.original_module.parameters()}

    (everything,) = parameter_groups(named, 2e-3, None)
    assert everything["lr"] == 2e-3 and [id(p) for p in everything["params"]] == [id(p) for _, p in named]

    rest, tower = parameter_groups(named, 2e-3, 2e-4)
    assert {id(p) for p in tower["params"]} == copy and not frozen & {id(p) for p in rest["params"]}
    assert len(rest["params"]) + len(tower["params"]) == len(named) and rest["params"]  # the LoRA and embeddings
    optimizer = torch.optim.AdamW([rest, tower])
    schedule = get_cosine_schedule_with_warmup(optimizer, 2, 10)
    for _ in range(5):
        optimizer.step()
        schedule.step()
    main_lr, tower_lr = schedule.get_last_lr()
    assert 0 < main_lr < 2e-3 and tower_lr == pytest.approx(main_lr / 10)


def test_the_towers_weights_are_known_by_name_in_a_full_fine_tune(tiny_checkpoint):
    names = list(load_file(str(tiny_checkpoint / "base" / "model.safetensors")))
    tower = {n for n in names if n.startswith("model.visual.")}
    assert tower and len(tower) < len(names)
    assert {n for n in names if is_vision_tower_weight(n)} == tower


def test_a_run_resumes_only_with_the_settings_it_started_with(tmp_path):
    fresh = RunLayout(tmp_path / "new" / "run-out")  # no folder yet: the check makes it
    _check_or_write_run_config(fresh, TrainConfig(out=str(fresh.out)))
    assert json.loads(fresh.config_file.read_text())["out"] == str(fresh.out)
    layout = RunLayout(tmp_path / "run-out")
    layout.run.mkdir(parents=True)  # a start that stopped before its config was written
    config = TrainConfig(out=str(layout.out), optim={"lr": 2e-3})
    _check_or_write_run_config(layout, config)  # writes it
    _check_or_write_run_config(layout, config.model_copy(update={"torch_threads": 2}))  # how, not what, it trains
    refused = (rf"^{layout.out} holds a run started with other settings \(optim, seed differ\); resume it with the "
               r"same config, or give another --out$")
    with pytest.raises(TrainingError, match=refused):
        _check_or_write_run_config(layout, TrainConfig(out=str(layout.out), optim={"lr": 1e-3}, seed=1))
    # A run whose config predates a key compares as that key's default: it resumes.
    started = json.loads(layout.config_file.read_text())
    del started["optim"]["vision_tower_lr"]
    layout.config_file.write_text(json.dumps(started))
    _check_or_write_run_config(layout, config)
    started["optim"]["vision_tower_lr"] = None
    started["no_such_key"] = 1  # a key this version does not know is named, not a crash
    layout.config_file.write_text(json.dumps(started))
    with pytest.raises(TrainingError, match=r"\(no_such_key differ\)"):
        _check_or_write_run_config(layout, config)


def test_a_tower_rate_without_a_trained_tower_is_refused(trainee):
    message = r"^optim\.vision_tower_lr is set but no vision-tower weight trains in this stage$"
    with pytest.raises(TrainingError, match=message):
        parameter_groups(trainee.language_model_parameters(), 2e-3, 2e-4)


def test_the_defaults_are_the_seeds_hyperparameters():
    config = TrainConfig()
    assert (config.lora.r, config.lora.alpha) == (16, 32)
    assert config.lora.target_modules == ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]
    optim = config.optim
    assert (optim.lr, optim.warmup_ratio, optim.batch_size, optim.grad_accum, optim.epochs) == (4e-5, 0.08, 4, 16, 1)
    stages = config.stages
    assert [s.name for s in stages] == ["comprehension", "generation", "adaptive"]
    assert [(s.inject_targets, s.lambda_vis, s.lambda_trace) for s in stages] == [
        (True, 0.0, 1.0), (False, 5.0, 1.0), (False, 5.0, 1.0)]
    eight_b = load_config(ROOT / "configs" / "qwen3-vl-8b.toml")
    assert eight_b.base_model == "Qwen/Qwen3-VL-8B-Instruct"
    assert eight_b.optim == optim and eight_b.lora.r == 16 and eight_b.num_latent_tokens == 16


TRAINING_CONFIGS = sorted(p for p in (ROOT / "configs").rglob("*.toml") if p.name != "pipeline.toml")


@pytest.mark.parametrize("path", TRAINING_CONFIGS, ids=lambda p: str(p.relative_to(ROOT / "configs")))
def test_every_prepared_config_still_loads(path):
    # The experiments' headers are how their numbers in docs/training.md are reproduced; a key renamed or refused
    # later must fail here, not an hour into someone's rerun.
    assert load_config(path).name


def test_bad_configs_are_refused_with_the_key_named(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[optim]\nlearning_rate = 1e-4\n')
    with pytest.raises(ConfigError, match="optim.learning_rate"):
        load_config(bad)
    bad.write_text('[lora]\ntarget_modules = ["all-linear"]\n')
    with pytest.raises(ConfigError, match="vision tower"):
        load_config(bad)
    bad.write_text("num_latent_tokens = 12\n")
    with pytest.raises(ConfigError, match="perfect square"):
        load_config(bad)
    bad.write_text("[optim]\nvision_tower_lr = 1e-4\n")  # a rate for a tower that does not train
    with pytest.raises(ConfigError, match="optim.vision_tower_lr is set but the vision tower does not train"):
        load_config(bad)
    bad.write_text('prompt_style = "text"\n')  # the default stages inject and align: not for text traces
    with pytest.raises(ConfigError, match="text prompt style"):
        load_config(bad)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")


def test_command_line_overrides_replace_every_stages_data_and_length():
    config = apply_overrides(TrainConfig(), data=["d1", "d2"], out="o", max_steps=3)
    assert config.out == "o"
    assert all(config.stage_data(s) == [Path("d1"), Path("d2")] for s in config.stages)
    assert all(config.stage_max_steps(s) == 3 for s in config.stages)


# ---- collator --------------------------------------------------------------------------------------------------


def test_the_collator_tokenizes_exactly_as_the_runtime(tiny_checkpoint, trainee, training_data):
    example = load_examples(training_data["always"], prompt_style="apivot", k=K)[0]
    record = example.record
    collator = Collator(trainee.processor, trainee.vt_ids, k=K, prompt_style="apivot")
    encoded = collator.encode(example)

    # The user turn is byte for byte what the runtime prefills for the same request.
    from planner.prompts import build_prompt

    bundle = load_planner_model(tiny_checkpoint)
    runtime = Decoder(bundle).encode_prompt(
        load_image(example.image_path),
        build_prompt("apivot", goal=record.goal, objects=record.objects, constraints=record.constraints,
                     n_arms=record.n_arms),
    )
    n = encoded.prompt_length
    assert encoded.input_ids[:n] == runtime["input_ids"][0].tolist()
    assert encoded.mm_token_type_ids[:n] == runtime["mm_token_type_ids"][0].tolist()
    assert torch.equal(encoded.pixel_values, runtime["pixel_values"])
    assert torch.equal(encoded.image_grid_thw, runtime["image_grid_thw"])

    # The assistant turn: the trace, then the end-of-turn token the runtime stops at.
    tokenizer = trainee.processor.tokenizer
    assistant = encoded.input_ids[n:]
    assert tokenizer.decode(assistant, skip_special_tokens=False) == record.trace + "<|im_end|>"
    assert assistant[0] == tokenizer.convert_tokens_to_ids(THINK_OPEN)  # right after "<|im_start|>assistant\n"
    assert assistant[-1] in stop_token_ids(bundle.model, tokenizer)
    assert encoded.mm_token_type_ids[n:] == [0] * len(assistant)  # vt tokens are text to M-RoPE

    # Labels: none on the prompt, none on pads and ends, one on every <|vt_start|>.
    labels = encoded.labels
    vt = trainee.vt_ids
    assert labels[:n] == [IGNORE] * n
    for token, label in zip(assistant, labels[n:]):
        assert label == (IGNORE if token in (vt.pad, vt.end) else token)
    n_thoughts = record.trace.count("<|vt_start|>")
    assert n_thoughts == len(example.thought_images) > 0
    assert sum(1 for t, l in zip(encoded.input_ids, labels) if t == vt.start and l == vt.start) == n_thoughts

    # Trace and plan masks split the labelled tokens at the answer section.
    trace_ids = [t for t, m in zip(encoded.input_ids, encoded.trace_mask) if m]
    plan_ids = [t for t, m in zip(encoded.input_ids, encoded.plan_mask) if m]
    assert not any(a and b for a, b in zip(encoded.trace_mask, encoded.plan_mask))
    assert len(trace_ids) + len(plan_ids) == sum(1 for l in labels if l != IGNORE)
    plan_text = tokenizer.decode(plan_ids, skip_special_tokens=False)
    assert plan_text == record.trace[record.trace.index(ANSWER_OPEN):] + "<|im_end|>"
    assert tokenizer.decode(trace_ids, skip_special_tokens=False).endswith(THINK_CLOSE)


def test_text_style_masks_split_at_the_answer_line(trainee, training_data):
    example = load_examples(training_data["text"], prompt_style="text", k=K)[0]
    encoded = Collator(trainee.processor, trainee.vt_ids, k=K, prompt_style="text").encode(example)
    tokenizer = trainee.processor.tokenizer
    plan = tokenizer.decode([t for t, m in zip(encoded.input_ids, encoded.plan_mask) if m])
    assert plan.startswith("Answer:\n") and plan.endswith("<|im_end|>")
    assert trainee.vt_ids.start not in encoded.input_ids
    assert example.thought_images == []


def test_a_batch_pads_right_and_concatenates_the_images(trainee, training_data, targets):
    examples = load_examples(training_data["adaptive"], prompt_style="apivot", k=K)
    collator = Collator(trainee.processor, trainee.vt_ids, k=K, prompt_style="apivot", visual_target=targets)
    singles = [collator([e]) for e in examples]
    batch = collator(examples)
    lengths = [s["input_ids"].shape[1] for s in singles]
    assert batch["input_ids"].shape == (len(examples), max(lengths))
    for row, (single, length) in enumerate(zip(singles, lengths)):
        for key in ("input_ids", "mm_token_type_ids", "labels", "trace_mask", "plan_mask"):
            assert torch.equal(batch[key][row, :length], single[key][0])
        assert batch["attention_mask"][row].sum() == length
        assert (batch["labels"][row, length:] == IGNORE).all() and (batch["mm_token_type_ids"][row, length:] == 0).all()
    assert torch.equal(batch["pixel_values"], torch.cat([s["pixel_values"] for s in singles]))
    assert torch.equal(batch["image_grid_thw"], torch.cat([s["image_grid_thw"] for s in singles]))
    n_thoughts = int((batch["input_ids"] == trainee.vt_ids.start).sum())
    assert batch["visual_targets"].shape == (n_thoughts, K, trainee.qwen.config.vision_config.out_hidden_size)


def test_datasets_that_do_not_fit_the_run_are_refused(training_data, tmp_path):
    with pytest.raises(DataError, match="'text' prompt style"):
        load_examples(training_data["text"], prompt_style="apivot", k=K)
    with pytest.raises(DataError, match="k=16"):
        load_examples(training_data["always"], prompt_style="apivot", k=4)
    with pytest.raises(DataError, match="no examples.jsonl"):
        load_examples(tmp_path, prompt_style="apivot", k=K)


# ---- visual targets --------------------------------------------------------------------------------------------


def test_z_gt_pools_the_frozen_merger_output_and_is_cached(trainee, training_data, targets, tmp_path):
    example = load_examples(training_data["always"], prompt_style="apivot", k=K)[0]
    image = example.thought_images[0]
    pixels = trainee.processor.image_processor(images=[load_image(image)], return_tensors="pt")
    with torch.no_grad():
        merged = trainee.qwen.model.get_image_features(pixels["pixel_values"], pixels["image_grid_thw"]).pooler_output[0]
    _, h, w = (pixels["image_grid_thw"][0] // torch.tensor([1, 2, 2])).tolist()
    assert (h, w) == (8, 8)  # 256 x 256 -> 16 x 16 patches -> 8 x 8 merged: 4 x 4 windows of 2 x 2 blocks
    d = merged.shape[-1]
    expected = merged.view(4, 2, 4, 2, d).mean(dim=(1, 3)).reshape(K, d)  # raster order over the 4 x 4 grid
    assert torch.allclose(targets(image), expected.half().float(), atol=1e-6)

    # A second build reads the file and encodes nothing; a file's identity includes the vision tower's weights.
    cache_dir = tmp_path / "cache"
    build_visual_targets(trainee.qwen, trainee.processor, [image], k=K, size=None, cache_dir=cache_dir)
    path = cache_file(cache_dir, encoder_fingerprint(trainee.qwen, trainee.processor, K, None))
    stamp = path.stat().st_mtime_ns
    again = build_visual_targets(trainee.qwen, trainee.processor, [image], k=K, size=None, cache_dir=cache_dir)
    assert path.stat().st_mtime_ns == stamp and torch.equal(again(image), targets(image))
    with torch.no_grad():
        trainee.qwen.model.visual.merger.linear_fc2.bias.add_(1.0)
        other = encoder_fingerprint(trainee.qwen, trainee.processor, K, None)
        trainee.qwen.model.visual.merger.linear_fc2.bias.sub_(1.0)
    assert other != encoder_fingerprint(trainee.qwen, trainee.processor, K, None)


# ---- stage 1: injection ----------------------------------------------------------------------------------------


def test_stage1_replaces_the_pad_embeddings_with_the_targets(trainee, training_data, targets):
    examples = load_examples(training_data["always"], prompt_style="apivot", k=K)[:2]
    batch = Collator(trainee.processor, trainee.vt_ids, k=K, prompt_style="apivot", visual_target=targets)(examples)
    module = CurriculumModel(trainee.qwen, trainee.f_phi, trainee.vt_ids, K)
    first_layer = trainee.qwen.model.language_model.layers[0]
    seen = {}
    handle = first_layer.register_forward_pre_hook(
        lambda mod, args, kwargs: seen.__setitem__("x", kwargs.get("hidden_states", args[0] if args else None).detach()),
        with_kwargs=True)
    try:
        with torch.no_grad():
            module(batch, inject=True, align=False)
            injected = seen["x"]
            module(batch, inject=False, align=False)
            plain = seen["x"]
    finally:
        handle.remove()
    pads = batch["input_ids"] == trainee.vt_ids.pad
    z = batch["visual_targets"]  # [N, K, d]
    assert int(pads.sum()) == z.shape[0] * K
    assert torch.equal(injected[pads], z.reshape(-1, z.shape[-1]))  # row-major over (batch, position)
    pad_row = trainee.qwen.get_input_embeddings()(torch.tensor([trainee.vt_ids.pad]))[0]
    assert torch.equal(plain[pads], pad_row.expand(int(pads.sum()), -1))
    assert torch.equal(injected[~pads], plain[~pads])  # text and image positions are untouched


# ---- what trains -----------------------------------------------------------------------------------------------


def test_only_lora_the_new_token_rows_and_f_phi_train(trainee, training_data, targets):
    trainable = [n for n, p in trainee.model.named_parameters() if p.requires_grad]
    assert trainable and all(("lora_A" in n or "lora_B" in n or "trainable_tokens_delta" in n) for n in trainable)
    assert not any(".visual." in n for n in trainable)
    lora_modules = {n.split(".lora_")[0].rsplit(".", 1)[-1] for n in trainable if ".lora_" in n}
    assert lora_modules == {"q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"}
    assert all(n.startswith("base_model.model.model.language_model.layers.") for n in trainable if ".lora_" in n)
    rows = [p for n, p in trainee.model.named_parameters() if "trainable_tokens_delta" in n]
    assert len(rows) == 2 and all(r.shape[0] == 3 for r in rows)  # embed_tokens and the untied lm_head

    # One optimizer step of Stage 2 moves none of the frozen weights, the vision tower included.
    frozen = {n: p.detach().clone() for n, p in trainee.model.named_parameters() if not p.requires_grad}
    f_phi_before = {n: p.detach().clone() for n, p in trainee.f_phi.named_parameters()}
    lora_before = {n: p.detach().clone() for n, p in trainee.model.named_parameters() if p.requires_grad}
    examples = load_examples(training_data["always"], prompt_style="apivot", k=K)[:1]
    batch = Collator(trainee.processor, trainee.vt_ids, k=K, prompt_style="apivot", visual_target=targets)(examples)
    params = [p for p in trainee.model.parameters() if p.requires_grad] + list(trainee.f_phi.parameters())
    optimizer = torch.optim.AdamW(params, lr=1e-3)
    parts = CurriculumModel(trainee.qwen, trainee.f_phi, trainee.vt_ids, K)(batch, inject=False, align=True)
    (parts["ce_plan"] + parts["ce_trace"] + 5.0 * parts["l_vis"]).backward()
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    for name, before in frozen.items():
        assert torch.equal(dict(trainee.model.named_parameters())[name], before), name
    assert any(not torch.equal(p, f_phi_before[n]) for n, p in trainee.f_phi.named_parameters())
    changed = {n for n, p in trainee.model.named_parameters() if p.requires_grad and not torch.equal(p, lora_before[n])}
    assert any("lora_B" in n for n in changed) and any("trainable_tokens_delta" in n for n in changed)
    with torch.no_grad():  # put the module-scoped trainee back as it was
        for n, p in trainee.model.named_parameters():
            if n in lora_before:
                p.copy_(lora_before[n])
        for n, p in trainee.f_phi.named_parameters():
            p.copy_(f_phi_before[n])


# ---- stage 2: alignment ----------------------------------------------------------------------------------------


def test_stage2_alignment_loss_falls_over_30_steps(tiny_checkpoint, training_data, targets, tmp_path):
    config = TrainConfig(base_model=str(tiny_checkpoint), out=str(tmp_path))
    torch.manual_seed(0)  # the new LoRA weights
    trainee = load_trainee(config, resolve_base(str(tiny_checkpoint), K), start_from=None,
                           device=torch.device("cpu"), dtype=torch.float32)
    example = max(load_examples(training_data["always"], prompt_style="apivot", k=K),
                  key=lambda e: -len(e.record.trace))  # the shortest trace: the cheapest forward
    batch = Collator(trainee.processor, trainee.vt_ids, k=K, prompt_style="apivot", visual_target=targets)([example])
    module = CurriculumModel(trainee.qwen, trainee.f_phi, trainee.vt_ids, K).train()
    params = [p for p in trainee.model.parameters() if p.requires_grad] + list(trainee.f_phi.parameters())
    optimizer = torch.optim.AdamW(params, lr=1e-3)
    losses = []
    for _ in range(30):
        parts = module(batch, inject=False, align=True)
        (parts["ce_plan"] + parts["ce_trace"] + 5.0 * parts["l_vis"]).backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        losses.append(float(parts["l_vis"].detach()))
    assert all(math.isfinite(x) for x in losses)
    assert losses[-1] < 0.65 * losses[0], losses
    # It falls nearly step by step (AdamW at 1e-3 may overshoot on a few steps; a loss that is not trained rises or
    # wanders, which fails this).
    assert sum(b < a for a, b in zip(losses, losses[1:])) >= 24, losses
    # The loss is 1 - cos in fp32 at the pads, nothing else.
    with torch.no_grad():
        hidden = trainee.qwen.model(**{k: batch[k] for k in ("input_ids", "attention_mask", "mm_token_type_ids",
                                                                 "pixel_values", "image_grid_thw")}).last_hidden_state
        direct = visual_alignment_loss(pad_states(hidden, batch["input_ids"], trainee.vt_ids.pad, K), trainee.f_phi,
                                       batch["visual_targets"])
        pads = batch["input_ids"] == trainee.vt_ids.pad
        z = trainee.f_phi(hidden[pads].view(-1, K, hidden.shape[-1]))
        by_hand = 1 - (z * batch["visual_targets"]).sum(-1) / (z.norm(dim=-1) * batch["visual_targets"].norm(dim=-1))
    assert torch.allclose(direct, by_hand.mean(), atol=1e-6)
