"""Latent feedback ("projected"): a visual thought's pads recomputed from Z = f_phi(H), in the runtime and in
training, and the two computing the same function; the oracle mode writing Z_gt at the pads."""

from __future__ import annotations

import base64
import io
import json
import shutil

import pytest
import torch
from PIL import Image

from apivot_client.models import PlanRequest
from planner.policy import DecodeSettings
from planner.sequence import CachedSequence
from planner.latent import encode_visual_targets
from planner.registry import load_planner
from training.collator import Collator, load_image, model_inputs
from training.config import TrainConfig
from training.data import load_examples
from training.model import CurriculumModel, load_trainee, projected_forward, resolve_base, split_batch

from test_training_common import ROOT, training_data  # noqa: F401 (fixture)

K = 16


@pytest.fixture(scope="module")
def projected_checkpoint(tiny_checkpoint, tmp_path_factory):
    """The tiny checkpoint with latent_feedback = "projected" (same weights, f_phi included)."""
    folder = tmp_path_factory.mktemp("projected") / "tiny-projected"
    shutil.copytree(tiny_checkpoint, folder)
    manifest = json.loads((folder / "planner.json").read_text())
    manifest["latent_feedback"] = "projected"
    (folder / "planner.json").write_text(json.dumps(manifest))
    return folder


@pytest.fixture(scope="module")
def trainee(tiny_checkpoint, tmp_path_factory):
    config = TrainConfig(base_model=str(tiny_checkpoint), out=str(tmp_path_factory.mktemp("unused")))
    torch.manual_seed(0)
    return load_trainee(config, resolve_base(str(tiny_checkpoint), K), start_from=None,
                        device=torch.device("cpu"), dtype=torch.float32)


def _request(record, image_path) -> PlanRequest:
    return PlanRequest(goal=record.goal, image=base64.b64encode(image_path.read_bytes()).decode(),
                       objects=record.objects, constraints=record.constraints, n_arms=record.n_arms)


def test_projected_training_forward_is_the_runtimes_decode(trainee, projected_checkpoint, training_data):
    """Teacher-forced on a reference trace with several thoughts, the runtime (prefill, one token at a time, each
    thought as its chunk then the chunk again with Z = f_phi(H)) gives the logits and H of the training forward."""
    example = max(load_examples(training_data["always"], prompt_style="apivot", k=K),
                  key=lambda e: e.record.trace.count("<|vt_start|>"))
    collator = Collator(trainee.processor, trainee.vt_ids, k=K, prompt_style="apivot")
    encoded, batch = collator.encode(example), collator([example])
    n = encoded.prompt_length
    with torch.no_grad():
        hidden, latent_state = projected_forward(trainee.qwen, trainee.f_phi, split_batch(batch)[0],
                                                 trainee.vt_ids.pad, K)
        logits = trainee.qwen.lm_head(hidden[0]).float()  # [L, V]
        plain = trainee.qwen.model(**model_inputs(batch)).last_hidden_state[0]
    thoughts = len(example.thought_images)
    assert thoughts >= 2 and latent_state.shape == (thoughts, K, hidden.shape[-1])
    # Feedback changes what comes after the first thought (it is not the plain forward), and nothing before it.
    first_pad = encoded.input_ids.index(trainee.vt_ids.pad)
    assert torch.allclose(hidden[0, :first_pad], plain[:first_pad], atol=1e-5)
    assert not torch.allclose(hidden[0, first_pad + K + 1 :], plain[first_pad + K + 1 :], atol=1e-3)

    planner = load_planner(projected_checkpoint)
    decoder = planner.decoder
    assert decoder.latent_feedback == "projected"
    prompt = decoder.encode_prompt(load_image(example.image_path), planner.prompt(_request(example.record, example.image_path)))
    assistant = encoded.input_ids[n:]
    with torch.inference_mode():
        seq = CachedSequence(decoder, prompt, capacity=len(assistant) + 2 * (K + 2))
        torch.testing.assert_close(seq.logits, logits[n - 1], rtol=1e-4, atol=1e-4)
        at, seen = 0, 0
        while at < len(assistant) - 1:
            if assistant[at] == trainee.vt_ids.start:
                span = trainee.vt_ids.span(K)
                fed = seq.feed(span)
                torch.testing.assert_close(fed[1 : 1 + K], latent_state[seen], rtol=1e-4, atol=1e-4)
                seq.rewind(len(span))
                seq.feed(span, pad_inputs=decoder.project(fed[1 : 1 + K]))
                seen, at = seen + 1, at + len(span)
            else:
                seq.feed([assistant[at]])
                at += 1
            torch.testing.assert_close(seq.logits, logits[n + at - 1], rtol=1e-4, atol=1e-4)
    assert seen == thoughts


class FeedLog:
    """Records every chunk fed through ``CachedSequence.feed`` that holds pads (the real method still runs)."""

    def __init__(self, pad_id: int):
        self.pad_id = pad_id
        self.pad_inputs: list = []

    def __enter__(self):
        original = self.original = CachedSequence.feed

        def feed(seq, ids, *, pad_inputs=None):
            if self.pad_id in ids:
                self.pad_inputs.append(None if pad_inputs is None else pad_inputs.clone())
            return original(seq, ids, pad_inputs=pad_inputs)

        CachedSequence.feed = feed
        return self

    def __exit__(self, *exc):
        CachedSequence.feed = self.original


def test_projected_decoding_feeds_each_thought_again_with_its_projection(tmp_path):
    """The decode loop feeds Z back by itself: with the shipped apivot-tiny weights (which write steps and
    thoughts), every thought is a chunk with the pad embedding, then the same chunk with f_phi(H) at its pads;
    "none" feeds it once. The trace up to the end of the first thought is the same."""
    shipped = ROOT / "checkpoints" / "apivot-tiny"
    manifest = json.loads((shipped / "planner.json").read_text())
    projected = tmp_path / "apivot-tiny-projected"
    shutil.copytree(shipped, projected)
    manifest.update(latent_feedback="projected", base_model=str((shipped / manifest["base_model"]).resolve()))
    (projected / "planner.json").write_text(json.dumps(manifest))
    sample = json.loads((ROOT / "docs" / "sample_request.json").read_text())
    request = PlanRequest.model_validate({**sample, "mode": "always", "max_new_tokens": 300})
    image = Image.open(io.BytesIO(base64.b64decode(sample["image"]))).convert("RGB")
    outputs, logs = [], []
    for folder in (shipped, projected):
        planner = load_planner(folder)
        prompt = planner.decoder.encode_prompt(image, planner.prompt(request))
        with torch.inference_mode(), FeedLog(planner.bundle.visual_thought_ids.pad) as log:
            outputs.append(planner.decoder.decode(prompt, DecodeSettings(mode="always", max_new_tokens=300)))
        logs.append(log.pad_inputs)
        decoder = planner.decoder
    (none, fed_back), (none_feeds, projected_feeds) = outputs, logs
    assert len(none.visual_thoughts) >= 2 and fed_back.visual_thoughts
    assert none_feeds == [None] * len(none.visual_thoughts)
    assert len(projected_feeds) == 2 * len(fed_back.visual_thoughts)
    for i, thought in enumerate(fed_back.visual_thoughts):
        assert projected_feeds[2 * i] is None
        with torch.inference_mode():
            expected = decoder.project(thought.latent_state)
        torch.testing.assert_close(projected_feeds[2 * i + 1], expected, rtol=1e-5, atol=1e-5)
    end = none.visual_thoughts[0].token_index + K + 2
    assert fed_back.token_ids[:end] == none.token_ids[:end]
    torch.testing.assert_close(fed_back.visual_thoughts[0].latent_state, none.visual_thoughts[0].latent_state)


def test_projected_training_step_backpropagates_into_f_phi_through_z(trainee, training_data):
    """In Stages 2-3 of a projected run the cross-entropy alone reaches f_phi (through Z at the pads)."""
    example = load_examples(training_data["always"], prompt_style="apivot", k=K)[0]
    batch = Collator(trainee.processor, trainee.vt_ids, k=K, prompt_style="apivot")([example])
    module = CurriculumModel(trainee.qwen, trainee.f_phi, trainee.vt_ids, K, latent_feedback="projected")
    trainee.f_phi.requires_grad_(True)
    trainee.f_phi.zero_grad(set_to_none=True)
    parts = module(batch, inject=False, align=False)
    (parts["ce_plan"] + parts["ce_trace"]).backward()
    grads = [p.grad for p in trainee.f_phi.parameters()]
    assert all(g is not None and float(g.abs().sum()) > 0 for g in grads)
    # With "none", the cross-entropy never reaches f_phi.
    trainee.f_phi.zero_grad(set_to_none=True)
    parts = CurriculumModel(trainee.qwen, trainee.f_phi, trainee.vt_ids, K)(batch, inject=False, align=False)
    (parts["ce_plan"] + parts["ce_trace"]).backward()
    assert all(p.grad is None for p in trainee.f_phi.parameters())
    trainee.f_phi.zero_grad(set_to_none=True)
    trainee.qwen.zero_grad(set_to_none=True)


def test_oracle_mode_writes_exactly_z_gt_at_the_pads():
    """The i-th thought's pad inputs are the planner's own encoding of the i-th oracle image (compared with a direct
    call of the vision tower), for every thought while images last; the rest are generated."""
    planner = load_planner(ROOT / "checkpoints" / "apivot-tiny")  # trained: it writes steps
    bundle = planner.bundle
    sample = json.loads((ROOT / "docs" / "sample_request.json").read_text())
    image = Image.open(io.BytesIO(base64.b64decode(sample["image"]))).convert("RGB")
    futures = [load_image(ROOT / "docs" / "scenes" / "containment.png")]  # fewer images than steps
    request = PlanRequest.model_validate({**sample, "mode": "oracle", "oracle_images": ["-"], "max_new_tokens": 300})
    with FeedLog(bundle.visual_thought_ids.pad) as log:
        result = planner.plan(request, image, oracle_images=futures)
    fed_inputs = log.pad_inputs
    with torch.no_grad():
        direct = bundle.model.model.get_image_features(
            *_pixels(bundle, futures[0])).pooler_output[0]  # [h*w, d]
    expected = encode_visual_targets(bundle.model, bundle.processor, futures, k=K, size=bundle.visual_target_size)[0]
    grid = _merged_grid(bundle, futures[0])
    by_hand = torch.nn.functional.adaptive_avg_pool2d(direct.T.reshape(1, -1, *grid), (4, 4)).flatten(2)[0].T
    torch.testing.assert_close(expected, by_hand, rtol=1e-5, atol=1e-5)
    assert len(fed_inputs) >= 2 and fed_inputs[0] is not None
    torch.testing.assert_close(fed_inputs[0].float(), expected, rtol=0, atol=0)
    assert all(z is None for z in fed_inputs[1:])  # later thoughts: generated ("none" feeds them once)
    assert (result.usage.visual_thoughts, result.usage.oracle_visual_thoughts) == (len(fed_inputs), 1)


def _pixels(bundle, image: Image.Image):
    pixels = bundle.processor.image_processor(images=[image], return_tensors="pt")
    return pixels["pixel_values"].to(bundle.dtype), pixels["image_grid_thw"]


def _merged_grid(bundle, image: Image.Image) -> tuple[int, int]:
    _, grid = _pixels(bundle, image)
    merge = bundle.model.model.visual.spatial_merge_size
    return int(grid[0, 1]) // merge, int(grid[0, 2]) // merge
