"""The compiled decode step's check against the eager step: dtype-aware (relative tolerances, greedy tokens), so a
bf16 model keeps its compiled step, and a step that truly differs is refused."""

from __future__ import annotations

import os
import shutil

import pytest
import torch
from PIL import Image

from planner.decoding import STEP_RTOL, Decoder, step_disagreement
from planner.sequence import CachedSequence
from planner.modeling import load_planner_model


def feeds(n: int = 3, d: int = 64, vocab: int = 1000, seed: int = 0):
    """n (states [2, d], logits [V]) pairs of a plausible scale, greedy token 7 well ahead of the rest."""
    generator = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        logits = torch.randn(vocab, generator=generator) * 3
        logits[7] = logits.max() + 2.0
        out.append((torch.randn(2, d, generator=generator), logits))
    return out


def perturbed(pairs, relative: float, seed: int = 1):
    generator = torch.Generator().manual_seed(seed)
    out = []
    for states, logits in pairs:
        noise = [torch.randn(t.shape, generator=generator) for t in (states, logits)]
        out.append(tuple(t + relative * t.norm() / n.norm() * n for t, n in zip((states, logits), noise)))
    return out


def test_identical_steps_agree_in_every_dtype():
    pairs = feeds()
    for dtype in STEP_RTOL:
        assert step_disagreement(pairs, pairs, dtype) is None


def test_bf16_rounding_noise_passes_for_bf16_and_fails_for_fp32():
    pairs = feeds()
    noisy = perturbed(pairs, 1e-2)  # ~1 % norm-wise: what reordered bf16 reductions give after a few layers
    assert step_disagreement(noisy, pairs, torch.bfloat16) is None
    reason = step_disagreement(noisy, pairs, torch.float32)
    assert reason is not None and "states off by" in reason and "float32" in reason


def test_a_step_off_by_more_than_the_tolerance_is_refused():
    pairs = feeds()
    assert "off by" in step_disagreement(perturbed(pairs, 0.1), pairs, torch.bfloat16)
    broken = [(states, logits.clone()) for states, logits in pairs]
    broken[2][0][1, 5] = float("nan")
    assert "feed 2: states off by nan" in step_disagreement(broken, pairs, torch.bfloat16)
    assert "shape" in step_disagreement([(pairs[0][0][:1], pairs[0][1])], pairs[:1], torch.float32)


def test_a_different_greedy_token_is_refused_unless_the_eager_logits_tie():
    pairs = feeds(n=1, vocab=50_000)  # a long row, so that moving two logits barely moves its norm
    states, logits = pairs[0]
    runner_up = int(torch.topk(logits, 2).indices[1])
    flipped = logits.clone()
    flipped[runner_up] = logits[7] + 0.01  # the compiled step prefers the runner-up, 2+ below the eager greedy token
    reason = step_disagreement([(states, flipped)], pairs, torch.bfloat16)
    assert reason is not None and "greedy token" in reason and "eager 7" in reason
    tie = logits.clone()
    tie[runner_up] = logits[7] - 0.005  # an eager near-tie: within bf16's tolerance of the greedy logit
    nudged = tie.clone()
    nudged[runner_up] = logits[7] + 0.005
    assert step_disagreement([(states, nudged)], [(states, tie)], torch.bfloat16) is None
    assert "greedy token" in step_disagreement([(states, nudged)], [(states, tie)], torch.float32)


def has_cpp_compiler() -> bool:
    return shutil.which(os.environ.get("CXX", "g++")) is not None


@pytest.mark.slow
@pytest.mark.skipif(not has_cpp_compiler(), reason="torch.compile on a CPU needs a C++ compiler")
@pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated:DeprecationWarning")
def test_a_bf16_model_keeps_its_compiled_step_which_an_fp32_tolerance_would_have_refused(tiny_checkpoint):
    bundle = load_planner_model(tiny_checkpoint, dtype="bfloat16")
    compiled, eager = Decoder(bundle, compile_step=True), Decoder(bundle)
    batch = compiled.encode_prompt(Image.new("RGB", (64, 64)), "Place bowl_1 inside minifridge_1.")
    compiled.warmup(batch)
    assert compiled.step_compiled
    span = compiled.vt.span(compiled.k)
    with torch.inference_mode():
        runs = [CachedSequence(decoder, batch, capacity=64) for decoder in (compiled, eager)]
        token = [int(torch.argmax(runs[1].logits))]
        got, expected = ([(seq.feed(ids).clone(), seq.logits.clone()) for ids in (token, span, token)] for seq in runs)
    assert step_disagreement(got, expected, torch.bfloat16) is None
    assert step_disagreement(got, expected, torch.float32) is not None  # bf16 fusion rounds differently than eager
