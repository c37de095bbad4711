"""The alignment probe: is a visual thought's projected state specific to its own future image?

``1 - cos`` falling during training says that f_phi(H) points where Z_gt points on average; pooled merger features of
different scenes are highly correlated, so a head that predicts the dataset's mean Z_gt scores well too. The probe
measures, on held-out examples, in the checkpoint's own decode path (the runtime's prefill and cached steps,
teacher-forced along each reference trace, every thought fed as the runtime feeds it, with its latent feedback):

- ``l_vis``: mean 1 - cos(f_phi(H), Z_gt) over thoughts and their K tokens, against each thought's own Z_gt;
- ``l_vis_mean_baseline``: the same with the probe set's mean Z_gt as the prediction for every thought;
- ``retrieval_top1``: the share of thoughts whose f_phi(H) is closer (mean cosine over K) to its own Z_gt than to
  each of ``pool - 1`` other thoughts' Z_gt drawn from the probe set; ``chance`` = 1 / pool.

    python -m training probe --checkpoint checkpoints/apivot-tiny --data data/dev/containment-always --limit 100
"""

from __future__ import annotations

import json
import random
from dataclasses import asdict, dataclass
from typing import Sequence

import torch
import torch.nn.functional as F

from planner.sequence import CachedSequence
from planner.latent import encode_visual_targets

from .collator import Collator, load_image


@dataclass
class ProbeReport:
    checkpoint: str
    examples: int
    thoughts: int
    l_vis: float
    l_vis_mean_baseline: float
    retrieval_top1: float
    pool: int
    chance: float

    def to_json(self) -> str:
        return json.dumps(asdict(self))


def mean_cosine(z: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Mean over the K tokens of cos(z, target): z [K, d], targets [M, K, d] -> [M]."""
    return F.cosine_similarity(z.unsqueeze(0), targets, dim=-1).mean(dim=-1)


def alignment_figures(predicted: torch.Tensor, targets: torch.Tensor, *, pool: int, seed: int = 0) -> dict:
    """The probe's figures from f_phi(H) and Z_gt of N thoughts, both [N, K, d] (float32)."""
    n = predicted.shape[0]
    if n < 2:
        raise ValueError(f"the probe needs at least 2 visual thoughts, got {n}")
    pool = max(2, min(pool, n))
    l_vis = (1.0 - F.cosine_similarity(predicted, targets, dim=-1)).mean()
    mean_target = targets.mean(dim=0, keepdim=True).expand_as(targets)
    baseline = (1.0 - F.cosine_similarity(mean_target, targets, dim=-1)).mean()
    rng = random.Random(seed)
    hits = 0
    for i in range(n):
        others = rng.sample([j for j in range(n) if j != i], pool - 1)
        scores = mean_cosine(predicted[i], targets[[i] + others])  # [pool]: its own first
        hits += int(bool((scores[0] > scores[1:]).all()))
    return {"l_vis": float(l_vis), "l_vis_mean_baseline": float(baseline), "retrieval_top1": hits / n,
            "pool": pool, "chance": 1.0 / pool}


@torch.inference_mode()
def decoded_latents(planner, example, collator: Collator) -> list[torch.Tensor]:
    """H [K, d] of each thought of the example's reference trace, as the runtime computes it when it writes that
    trace (prefill, text tokens one at a time, each thought's chunk, and its feedback when the checkpoint has it)."""
    decoder = planner.decoder
    record = example.record
    encoded = collator.encode(example)
    assistant = encoded.input_ids[encoded.prompt_length :]
    from .evaluate import request_for

    prompt = decoder.encode_prompt(load_image(example.image_path), planner.prompt(request_for(
        example, mode="always", max_new_tokens=1)))
    if prompt["input_ids"][0].tolist() != encoded.input_ids[: encoded.prompt_length]:
        raise RuntimeError(f"{record.id}: the runtime's prompt differs from the training tokenization")
    seq = CachedSequence(decoder, prompt, capacity=len(assistant) + 2 * (decoder.k + 2))
    vt = decoder.vt
    span = vt.span(decoder.k)
    latents, at = [], 0
    while at < len(assistant) - 1:
        if assistant[at] == vt.start:
            hidden = seq.feed(span)
            latent = hidden[1 : 1 + decoder.k]
            if decoder.latent_feedback == "projected":
                seq.rewind(len(span))
                seq.feed(span, pad_inputs=decoder.project(latent))
            latents.append(latent.float())
            at += len(span)
        else:
            seq.feed([assistant[at]])
            at += 1
    return latents


def probe(planner, examples: Sequence, *, checkpoint: str, pool: int = 32, progress: bool = True) -> ProbeReport:
    """Run the probe of ``planner`` (a model planner with f_phi) over examples whose traces carry thoughts."""
    from tqdm.auto import tqdm

    bundle = planner.bundle
    if bundle.f_phi is None:
        raise ValueError(f"{checkpoint}: the checkpoint has no projection head f_phi to probe")
    collator = Collator.of(bundle)
    predicted, images = [], []
    used = 0
    for example in tqdm(examples, desc="probe", disable=not progress, dynamic_ncols=True):
        if not example.thought_images:
            continue
        latents = decoded_latents(planner, example, collator)
        if len(latents) != len(example.thought_images):
            raise RuntimeError(f"{example.record.id}: {len(latents)} thoughts decoded, "
                               f"{len(example.thought_images)} future images")
        with torch.inference_mode():
            predicted += [bundle.f_phi(h.to(next(bundle.f_phi.parameters()).dtype)).float().cpu() for h in latents]
        images += example.thought_images
        used += 1
    targets = []
    for start in range(0, len(images), 16):
        batch = [load_image(p) for p in images[start : start + 16]]
        targets.append(encode_visual_targets(bundle.model, bundle.processor, batch, k=bundle.num_latent_tokens,
                                             size=bundle.visual_target_size))
    figures = alignment_figures(torch.stack(predicted), torch.cat(targets).float(), pool=pool)
    return ProbeReport(checkpoint=checkpoint, examples=used, thoughts=len(predicted), **figures)
