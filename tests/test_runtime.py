"""The Qwen3-VL runtime: chunked decoding through the KV cache, the mode policy, budgets, determinism, adapters.

Most checks need a model whose greedy output is known, so a module fixture overfits the tiny checkpoint to one
reference trace (a real training loop, ~80 AdamW steps) and saves it as a checkpoint. That model reproduces the
trace under adaptive decoding, which also proves the loop feeds visual thoughts exactly as training lays them out.
"""

from __future__ import annotations

import os
import re
import shutil

import numpy as np
import pytest
import torch
from PIL import Image

from apivot_client.models import Action, PlanRequest, SceneObject
from planner.decoding import Decoder
from planner.sequence import CachedSequence
from planner.grammar import VT_END, VT_PAD, VT_START, parse_output, visual_thought_span
from planner.interface import DeadlineExceeded
from planner.latent import decode_latent
from planner.manifest import Manifest
from planner.modeling import load_planner_model
from planner.prompts import build_prompt
from planner.registry import load_planner

K = 16
SPAN = visual_thought_span(K)
OBJECTS = [SceneObject(name="bowl_1", point=(120, 640)), SceneObject(name="minifridge_1", point=(700, 300))]
GOAL = "Place bowl_1 inside minifridge_1."
CONSTRAINTS = ["minifridge_1 door is closed"]
# Step 1 has no visual thought, step 2 has two: adaptive reproduces it, always must give each step exactly one.
REFERENCE = (
    "<think>Step 1: I need to open minifridge_1 first. The key constraint is none. "
    f"Step 2: Next, bowl_1 must be placed inside minifridge_1. Target minifridge_1: [700, 300]. {SPAN} "
    f"I check the free space again. {SPAN}"
    "</think><answer>\nopen(minifridge_1)\npick(bowl_1)\nplace(bowl_1, minifridge_1, 512, 300)\n</answer>"
)
PLAN = [
    Action(op="open", object="minifridge_1"),
    Action(op="pick", object="bowl_1"),
    Action(op="place", object="bowl_1", target="minifridge_1", point=(512, 300)),
]
_VT_SPAN_RE = re.compile(re.escape(VT_START) + f"(?:{re.escape(VT_PAD)})*" + re.escape(VT_END))
_STEP_RE = re.compile(r"Step\s+\d+\s*:")


def scene_image(seed: int = 0) -> Image.Image:
    return Image.fromarray(np.random.default_rng(seed).integers(0, 255, (256, 256, 3), dtype=np.uint8))


def request(**kw) -> PlanRequest:
    return PlanRequest(goal=GOAL, image="-", objects=OBJECTS, constraints=CONSTRAINTS, **kw)


def visual_thoughts_per_step(trace: str) -> list[int]:
    reasoning = trace.split("</think>")[0]
    return [len(_VT_SPAN_RE.findall(chunk)) for chunk in _STEP_RE.split(reasoning)[1:]]


def memorise(tiny_checkpoint, root, constraint_sets=(CONSTRAINTS,)):
    """A copy of the tiny checkpoint trained until its greedy output is REFERENCE for the request with each of the
    constraint sets (CE on the trace, pads and ends masked)."""
    shutil.copytree(tiny_checkpoint, root)
    bundle = load_planner_model(root)
    decoder = Decoder(bundle)
    tokenizer, vt = bundle.tokenizer, bundle.visual_thought_ids
    target = tokenizer(REFERENCE, add_special_tokens=False)["input_ids"] + [tokenizer.convert_tokens_to_ids("<|im_end|>")]
    examples = []
    for constraints in constraint_sets:
        batch = decoder.encode_prompt(scene_image(), build_prompt("apivot", goal=GOAL, objects=OBJECTS,
                                                                  constraints=constraints))
        prompt_len = batch["input_ids"].shape[1]
        input_ids = torch.cat([batch["input_ids"], torch.tensor([target])], dim=1)
        mm_types = torch.cat([batch["mm_token_type_ids"], torch.zeros(1, len(target), dtype=torch.long)], dim=1)
        labels = input_ids.clone()
        labels[:, :prompt_len] = -100
        labels[(labels == vt.pad) | (labels == vt.end)] = -100  # the runtime feeds these; only vt_start is learned
        examples.append(dict(input_ids=input_ids, pixel_values=batch["pixel_values"],
                             image_grid_thw=batch["image_grid_thw"], mm_token_type_ids=mm_types, labels=labels))
    model = bundle.model.train()
    torch.manual_seed(0)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=0.0)
    for _ in range(200 * len(examples)):
        loss = sum(model(**example).loss for example in examples) / len(examples)
        if loss.item() < 2e-3:
            break
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert loss.item() < 2e-3, f"the tiny model did not memorise the reference trace (loss {loss.item():.4f})"
    model.eval().save_pretrained(root / "base")
    manifest = Manifest.load(root)
    manifest.name, manifest.notes = "tiny-overfit", "overfit to one reference trace by tests/test_runtime.py"
    manifest.save(root)
    return root


@pytest.fixture(scope="module")
def overfit_checkpoint(tiny_checkpoint, tmp_path_factory):
    """The tiny checkpoint trained until its greedy output is REFERENCE."""
    return memorise(tiny_checkpoint, tmp_path_factory.mktemp("overfit") / "tiny-overfit")


@pytest.fixture(scope="module")
def overfit(overfit_checkpoint):
    return load_planner(overfit_checkpoint)


def assert_chunked_decode_matches_one_full_forward(decoder: Decoder, *, allotment: int = 256):
    """prefill (with the image) + one-token steps and visual-thought chunks through the cache == one teacher-forced
    pass of the model, logits and last-layer hidden states to 1e-4."""
    bundle, tokenizer, vt = decoder.bundle, decoder.tokenizer, decoder.vt
    batch = decoder.encode_prompt(scene_image(3), build_prompt("apivot", goal=GOAL, objects=OBJECTS))
    text_ids = tokenizer("<think>Step 1: open it. ", add_special_tokens=False)["input_ids"]
    tail_ids = tokenizer(" Step 2: done.</think>", add_special_tokens=False)["input_ids"]
    chunks = [[t] for t in text_ids] + [vt.span(K)] + [[t] for t in tail_ids]
    with torch.inference_mode():
        seq = CachedSequence(decoder, batch, capacity=64, allotment=allotment)
        hidden, logits = [], [seq.logits]
        for chunk in chunks:
            h = seq.feed(chunk)  # [n, d]
            hidden.append(h)
            logits.append(seq.logits)
        generated = [t for chunk in chunks for t in chunk]
        full_ids = torch.cat([batch["input_ids"], torch.tensor([generated])], dim=1)
        mm_types = torch.cat([batch["mm_token_type_ids"], torch.zeros(1, len(generated), dtype=torch.long)], dim=1)
        full = bundle.model(input_ids=full_ids, pixel_values=batch["pixel_values"],
                            image_grid_thw=batch["image_grid_thw"], mm_token_type_ids=mm_types,
                            output_hidden_states=True)
    prompt_len = batch["input_ids"].shape[1]
    full_hidden = full.hidden_states[-1][0, prompt_len:]  # post-norm last layer, [T, d]
    chunked_hidden = torch.cat(hidden)
    assert chunked_hidden.shape == full_hidden.shape
    assert torch.allclose(chunked_hidden, full_hidden, atol=1e-4), (chunked_hidden - full_hidden).abs().max()
    # logits after each chunk == full-pass logits at the chunk's last position (and after the prompt)
    ends = np.cumsum([0] + [len(c) for c in chunks]) + prompt_len - 1
    full_logits = full.logits[0, torch.tensor(ends)]
    assert torch.allclose(torch.stack(logits), full_logits, atol=1e-4)
    # H of the visual thought: the K pad positions of the chunk
    start = len(text_ids)
    assert torch.allclose(hidden[start][1 : K + 1], full_hidden[start + 1 : start + 1 + K], atol=1e-4)
    return seq


# allotment 256: one allocation (the capacity, 64); 5: the cache starts with 5 generated slots and doubles as it fills
@pytest.mark.parametrize("allotment", [256, 5])
def test_chunked_decode_matches_one_full_forward(tiny_checkpoint, allotment):
    decoder = Decoder(load_planner_model(tiny_checkpoint))
    assert not decoder.step_compiled  # one-token feeds take the lean eager step
    seq = assert_chunked_decode_matches_one_full_forward(decoder, allotment=allotment)
    slots = seq.filled.shape[-1] - seq.prompt_length
    assert slots == 64 if allotment == 256 else 5 < slots < 64


def test_rewind_forgets_tokens_across_cache_growth(tiny_checkpoint):
    """Feeding, rewinding (as ``always`` mode does) and feeding again == feeding only what was kept."""
    decoder = Decoder(load_planner_model(tiny_checkpoint))
    batch = decoder.encode_prompt(scene_image(4), build_prompt("apivot", goal=GOAL, objects=OBJECTS))
    words = decoder.tokenizer(" open the fridge then pick the bowl", add_special_tokens=False)["input_ids"]
    kept, dropped, after = words[:3], words[3:], [decoder.vt.span(K), [words[0]]]
    with torch.inference_mode():
        seq = CachedSequence(decoder, batch, capacity=48, allotment=4)
        for token in kept + dropped:
            seq.feed([token])
        seq.feed(decoder.vt.span(K))  # grows the cache past its first allotments
        seq.rewind(len(dropped) + K + 2)
        assert seq.length == seq.prompt_length + len(kept) and seq.logits is None
        got = [seq.feed(chunk) for chunk in after]
        fresh = CachedSequence(decoder, batch, capacity=48)
        for token in kept:
            fresh.feed([token])
        expected = [fresh.feed(chunk) for chunk in after]
    for g, e in zip(got, expected):
        assert torch.allclose(g, e, atol=1e-5)
    assert torch.allclose(seq.logits, fresh.logits, atol=1e-5)


def has_cpp_compiler() -> bool:
    return shutil.which(os.environ.get("CXX", "g++")) is not None


# inductor's own use of torch.jit.script_method warns; that is torch's business, not this test's
INDUCTOR_WARNS = pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated:DeprecationWarning")


@pytest.mark.slow
@pytest.mark.skipif(not has_cpp_compiler(), reason="torch.compile on a CPU needs a C++ compiler")
@INDUCTOR_WARNS
def test_compiled_step_matches_the_full_forward_and_never_recompiles(tiny_checkpoint, overfit):
    """The compiled one-token step (as ``--compile-decode`` warms it up) is the same model: the chunk-equivalence
    check holds with it, a plan decodes to the eager decoder's trace, and new cache lengths reuse its one graph."""
    decoder = Decoder(load_planner_model(tiny_checkpoint), compile_step=True)
    batch = decoder.encode_prompt(scene_image(3), build_prompt("apivot", goal=GOAL, objects=OBJECTS))
    decoder.warmup(batch)
    assert decoder.step_compiled
    with torch.compiler.set_stance("fail_on_recompile"):  # a recompile would raise
        assert_chunked_decode_matches_one_full_forward(decoder, allotment=5)
        # A second model of the same architecture shares the graph and computes with its own weights.
        compiled = load_planner(overfit.checkpoint_dir, compile_decode=True)
        compiled.warmup()
        assert compiled.decoder.step_compiled
        for kw in ({}, {"mode": "always", "max_new_tokens": 300}):  # a longer budget, a cache that grows, rewinds
            assert compiled.plan(request(**kw), scene_image()).trace == overfit.plan(request(**kw), scene_image()).trace


@INDUCTOR_WARNS
def test_step_stays_eager_when_it_cannot_compile(tiny_checkpoint, monkeypatch, caplog):
    """No working C++ compiler (the inductor CPU backend's need): the warm-up logs it and decoding stays eager."""
    import torch._functorch.config
    import torch._inductor.config

    monkeypatch.setattr(torch._inductor.config.cpp, "cxx", (None, "/nonexistent/c++"))
    monkeypatch.setattr(torch._inductor.config, "fx_graph_cache", False)  # no compiled graph from an earlier run
    monkeypatch.setattr(torch._functorch.config, "enable_autograd_cache", False)
    torch._dynamo.reset()
    planner = load_planner(tiny_checkpoint, compile_decode=True)
    with caplog.at_level("WARNING", logger="planner.decoding"):
        planner.warmup()
    torch._dynamo.reset()  # nothing half-compiled is left for later tests
    assert not planner.decoder.step_compiled
    assert "torch.compile of the decode step failed" in caplog.text and "C++ compiler" in caplog.text
    assert planner.plan(request(max_new_tokens=8), scene_image()).usage.completion_tokens == 8


def test_adaptive_greedy_reproduces_the_trained_trace(overfit):
    result = overfit.plan(request(), scene_image())
    assert result.trace == REFERENCE, result.trace
    assert result.finish_reason == "stop"
    assert result.actions == PLAN and result.invalid_actions == []
    assert [s.visual_thought for s in result.steps] == [False, True]
    usage = result.usage
    assert usage.visual_thoughts == 2 and usage.visual_thought_tokens == 2 * (K + 2)
    assert usage.image_tokens == 64 and usage.prompt_tokens > 64
    assert usage.completion_tokens == usage.reasoning_tokens + usage.answer_tokens
    tokenizer = overfit.bundle.tokenizer
    reasoning = REFERENCE[: REFERENCE.index("</think>") + len("</think>")]
    assert usage.reasoning_tokens == len(tokenizer(reasoning, add_special_tokens=False)["input_ids"])
    assert usage.completion_tokens == len(tokenizer(REFERENCE, add_special_tokens=False)["input_ids"])
    assert result.prefill_ms > 0 and result.decode_ms > 0 and result.preprocess_ms > 0
    assert result.latents is None


def test_latents_are_the_pad_hidden_states(overfit):
    result = overfit.plan(request(return_latents=True), scene_image())
    assert [latent.step for latent in result.latents] == [2, 2]
    hidden = overfit.bundle.model.config.text_config.hidden_size
    arrays = [decode_latent(latent) for latent in result.latents]
    assert all(a.shape == (K, hidden) and a.dtype == np.float32 for a in arrays)
    assert not np.allclose(arrays[0], arrays[1])  # the second thought attends to the first: a different state


def test_never_mode_gives_no_visual_thought(overfit):
    result = overfit.plan(request(mode="never", max_new_tokens=160), scene_image())
    assert VT_START not in result.trace and VT_PAD not in result.trace
    assert result.usage.visual_thoughts == 0 and not any(s.visual_thought for s in result.steps)


def test_always_mode_gives_each_step_exactly_one(overfit):
    result = overfit.plan(request(mode="always", max_new_tokens=200), scene_image())
    per_step = visual_thoughts_per_step(result.trace)
    assert per_step and per_step == [1] * len(per_step)
    assert result.usage.visual_thoughts == len(per_step)
    # step 1 had none in the reference: the runtime inserted it, after a space, before "Step 2:"
    assert result.trace.startswith("<think>Step 1: I need to open minifridge_1 first. The key constraint is none. "
                                   + SPAN)


def test_max_reasoning_tokens_closes_the_think_section(overfit):
    result = overfit.plan(request(max_reasoning_tokens=20, max_new_tokens=120), scene_image())
    assert result.usage.reasoning_tokens == 20
    assert "</think><answer>\n" in result.trace and result.trace.index("</think>") < 120
    tokenizer = overfit.bundle.tokenizer
    head = result.trace[: result.trace.index("</think>") + len("</think>")]
    assert len(tokenizer(head, add_special_tokens=False)["input_ids"]) == 20


def test_always_mode_spends_the_budget_on_the_missing_visual_thought(overfit):
    result = overfit.plan(request(mode="always", max_reasoning_tokens=32, max_new_tokens=120), scene_image())
    assert result.usage.reasoning_tokens <= 32
    per_step = visual_thoughts_per_step(result.trace)
    assert per_step == [1] and "</think><answer>" in result.trace


def test_max_new_tokens_stops_with_length(overfit):
    result = overfit.plan(request(max_new_tokens=25), scene_image())
    assert result.finish_reason == "length" and result.usage.completion_tokens <= 25
    assert REFERENCE.startswith(result.trace)


def test_same_request_and_seed_give_the_same_trace(tiny_checkpoint):
    planner = load_planner(tiny_checkpoint)
    sampled = [planner.plan(request(temperature=1.0, top_p=0.9, seed=s, max_new_tokens=60), scene_image())
               for s in (7, 7, 8)]
    assert sampled[0].trace == sampled[1].trace and sampled[0].seed == 7
    assert sampled[0].trace != sampled[2].trace
    greedy = [planner.plan(request(max_new_tokens=40), scene_image()).trace for _ in range(2)]
    assert greedy[0] == greedy[1]
    unseeded = planner.plan(request(temperature=1.0, max_new_tokens=30), scene_image())
    assert unseeded.seed is not None  # reported, so the caller can replay it
    replay = planner.plan(request(temperature=1.0, max_new_tokens=30, seed=unseeded.seed), scene_image())
    assert replay.trace == unseeded.trace


def test_deadline_is_checked_while_decoding(tiny_checkpoint):
    import time

    planner = load_planner(tiny_checkpoint)
    with pytest.raises(DeadlineExceeded):
        planner.plan(request(max_new_tokens=500), scene_image(), deadline=time.monotonic() + 0.05)


def test_text_style_masks_visual_thoughts_and_think_tags(overfit_checkpoint, tmp_path):
    root = tmp_path / "text-style"
    shutil.copytree(overfit_checkpoint, root)
    manifest = Manifest.load(root)
    manifest.prompt_style = "text"
    manifest.save(root)
    planner = load_planner(root)
    result = planner.plan(request(max_new_tokens=80, max_reasoning_tokens=30), scene_image())
    for tag in (VT_START, VT_PAD, VT_END, "<think>", "</think>"):
        assert tag not in result.trace
    assert "\nAnswer:\n" in result.trace and result.usage.visual_thoughts == 0
    assert result.usage.reasoning_tokens <= 30
    assert parse_output(result.trace, [o.name for o in OBJECTS], style="text").answer is not None


def test_peft_adapter_loads_and_is_merged(tiny_checkpoint, tmp_path):
    from peft import LoraConfig, get_peft_model

    root = tmp_path / "with-adapter"
    shutil.copytree(tiny_checkpoint, root)
    bundle = load_planner_model(root)
    vt = list(bundle.visual_thought_ids.as_tuple())
    config = LoraConfig(
        r=4, lora_alpha=8, init_lora_weights=False,
        target_modules=["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"],
        trainable_token_indices={"embed_tokens": vt, "lm_head": vt},
    )
    torch.manual_seed(1)
    peft_model = get_peft_model(bundle.model, config).eval()
    with torch.no_grad():  # give the new-token rows a trained-looking change too
        peft_model.base_model.model.model.language_model.embed_tokens.token_adapter.trainable_tokens_delta[
            "default"].add_(0.5)
    peft_model.save_pretrained(root / "adapter")
    manifest = Manifest.load(root)
    manifest.adapter = "adapter"
    manifest.save(root)

    decoder = Decoder(bundle)
    batch = decoder.encode_prompt(scene_image(), build_prompt("apivot", goal=GOAL, objects=OBJECTS))
    ids = torch.cat([batch["input_ids"], torch.tensor([vt[:1] + [vt[1]] * K + vt[2:]])], dim=1)
    mm_types = torch.cat([batch["mm_token_type_ids"], torch.zeros(1, K + 2, dtype=torch.long)], dim=1)
    inputs = dict(input_ids=ids, pixel_values=batch["pixel_values"], image_grid_thw=batch["image_grid_thw"],
                  mm_token_type_ids=mm_types)
    with torch.no_grad():
        expected = peft_model(**inputs).logits
        base = load_planner_model(tiny_checkpoint).model(**inputs).logits

    merged = load_planner_model(root)
    assert merged.adapter_ref and type(merged.model).__name__ == "Qwen3VLForConditionalGeneration"
    assert not any("lora" in name or "token_adapter" in name for name, _ in merged.model.named_modules())
    with torch.no_grad():
        got = merged.model(**inputs).logits
    assert torch.allclose(got, expected, atol=1e-4)
    assert not torch.allclose(got, base, atol=1e-2)
    planner = load_planner(root)
    assert planner.info().adapter == "adapter" and planner.plan(request(max_new_tokens=8), scene_image()).trace


def test_planner_info_and_warmup(tiny_checkpoint):
    planner = load_planner(tiny_checkpoint, name="tiny")
    info = planner.info()
    assert (info.name, info.kind, info.base_model, info.num_latent_tokens, info.prompt_style) == (
        "tiny", "model", "base", K, "apivot")
    assert len(info.hash) == 16 and planner.identity().hash == info.hash
    planner.warmup()


def restated_copy(checkpoint, tmp_path, *, occupants=False):
    """The checkpoint as one trained on restated traces says it is (planner.json ``restated_points``, and
    ``restated_occupants`` with ``occupants``)."""
    root = tmp_path / ("restated-occupants" if occupants else "restated")
    shutil.copytree(checkpoint, root)
    manifest = Manifest.load(root).model_copy(update={"restated_points": True, "restated_occupants": occupants})
    manifest.save(root)
    return load_planner(root)


def test_the_runtime_writes_a_restated_point_from_the_request(overfit_checkpoint, overfit, tmp_path):
    restated = restated_copy(overfit_checkpoint, tmp_path)
    # The point the model memorised is the listed one: writing it changes nothing, tokens and usage included.
    same = restated.plan(request(), scene_image())
    assert same.trace == REFERENCE and same.usage == overfit.plan(request(), scene_image()).usage
    # The fridge listed elsewhere: the restatement has the request's point, rounded as the object list writes it;
    # the checkpoint that does not restate writes the point it memorised.
    moved = [OBJECTS[0], SceneObject(name="minifridge_1", point=(640.4, 209.6))]
    got = restated.plan(request().model_copy(update={"objects": moved}), scene_image())
    assert "Target minifridge_1: [640, 210]." in got.trace and "[700, 300]" not in got.trace.split("</think>")[0]
    plain = overfit.plan(request().model_copy(update={"objects": moved}), scene_image())
    assert "Target minifridge_1: [700, 300]." in plain.trace
    # An object the request does not list is left to the model.
    renamed = [OBJECTS[0], SceneObject(name="minifridge_2", point=(640, 210))]
    other = restated.plan(request().model_copy(update={"objects": renamed}), scene_image())
    assert "[640, 210]" not in other.trace


def test_the_runtime_restates_a_targets_occupants_from_the_requests_facts(tiny_checkpoint, tmp_path):
    # Memorised for both fact sets, so the model starts the restatement in each and the runtime's part is tested
    # (a model memorised for one prompt only may or may not start it for the other, by the machine's float kernels).
    facts = [*CONSTRAINTS, "bowl_1 is inside minifridge_1"]
    both = memorise(tiny_checkpoint, tmp_path / "overfit-both", (CONSTRAINTS, facts))
    restated = restated_copy(both, tmp_path, occupants=True)
    empty = restated.plan(request(), scene_image())
    assert "Target minifridge_1: [700, 300], holding nothing" in empty.trace
    held = restated.plan(request().model_copy(update={"constraints": facts}), scene_image())
    assert "Target minifridge_1: [700, 300], holding bowl_1: [120, 640]" in held.trace
