"""The prepared GPU check of the 8B path: Qwen3-VL-8B at full size with random bf16 weights and the real tokenizer,
served and trained by the repository's own code, in one script (<= 8 minutes on one H100 / H200).

1. Build: ``planner.random_base`` writes the 8B folder (configs/qwen3-vl-8b/config.json, the real tokenizer and
   image settings; random values drawn on the GPU) and its planner checkpoint under ``--work``.
2. Load it as the server does (``ModelPlanner.from_checkpoint``, bf16, sdpa).
3. Batch-1 decode: exactly ``--tokens`` greedy tokens after a 448 x 448 observation and the APIVOT prompt, eager and
   then with the compiled step (CUDA graphs; ``--no-compile`` skips it). tokens/s = tokens / decode wall time, and
   its ratio to the HBM roofline: (card bandwidth / bytes of the weights a decode step reads, i.e. the text
   decoder layers, final norm and lm_head; the embedding is a gather and the vision tower is not run).
4. One visual thought (K + 2 tokens in one forward) / one decode step, through the same warm cache (median of 20).
5. Batch 1, 8 and 16 decode through the server's batching engine (planner.batching): that many requests on their
   own threads, ``--tokens`` greedy tokens each, tokens/s over the wall time (prefills included) and the ratio of
   8 and 16 to 1.
6. One LoRA training step at sequence ``--train-seq`` (1,200): the 8B config's LoRA r 16 / alpha 32, trainable
   visual-thought rows, f_phi, gradient checkpointing, bf16 (``training.model.prepare_trainee``), the curriculum's
   loss (``CurriculumModel``: CE on trace and plan + 5 L_vis on two visual thoughts), AdamW; tokens/s and peak
   memory (first step not timed).

The figures go to ``--out`` (default WORK/gpu_8b.json) after every phase, so a run cut short keeps what it measured;
the last line of stdout is the whole JSON object.

    python bench/gpu_8b.py [--work /tmp/gpu-8b] [--tokens 128] [--train-seq 1200] [--no-compile]
    python bench/gpu_8b.py --dry-run [--model-config DIR]    (CPU, depth cut to 2 text layers / 4 vision blocks)

Memory bandwidths (NVIDIA's datasheets) are looked up by the card's name; ``--bandwidth-tbps`` gives another.
"""

from __future__ import annotations

import argparse
import gc
import json
import resource
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Optional

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "client"))

from plan_latency import CONSTRAINTS, GOAL, OBJECTS, observation  # noqa: E402

from apivot_client.models import PlanRequest, SceneObject  # noqa: E402
from planner.batching import BatchEngine  # noqa: E402
from planner.decoding import Decoder  # noqa: E402
from planner.policy import DecodeSettings  # noqa: E402
from planner.sequence import CachedSequence  # noqa: E402
from planner.grammar import ReferenceStep, render_trace  # noqa: E402
from planner.random_base import QWEN3_VL_8B, write_random_checkpoint  # noqa: E402
from planner.runtime import ModelPlanner  # noqa: E402
from training.collator import IGNORE, prompt_messages  # noqa: E402
from training.config import apply_overrides, load_config  # noqa: E402
from training.model import CurriculumModel, load_trainee, resolve_base  # noqa: E402

# HBM bandwidth in TB/s by card name (first match wins: the more specific names first).
BANDWIDTH_TBPS = (("H200", 4.8), ("H100 NVL", 3.9), ("H100 PCIe", 2.0), ("H100", 3.35), ("H800", 3.35),
                  ("B200", 8.0), ("A100-SXM4-80GB", 2.039), ("A100 80GB", 1.935), ("A100", 1.555), ("L40S", 0.864))
LAMBDA_VIS = 5.0


def card_bandwidth(name: str) -> Optional[float]:
    return next((tbps for key, tbps in BANDWIDTH_TBPS if key in name), None)


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def decode_weight_bytes(model) -> int:
    """Bytes of the weights one decode step reads: the text decoder layers, the final norm and the lm_head."""
    text = model.model.language_model
    modules = [text.layers, text.norm, model.lm_head]
    return sum(p.numel() * p.element_size() for m in modules for p in m.parameters())


def decode_tokens_per_s(decoder: Decoder, batch, tokens: int, repeats: int = 2) -> float:
    """Greedy batch-1 decode of exactly ``tokens`` tokens (stops masked); best of ``repeats``."""
    settings = DecodeSettings(mode="never", max_new_tokens=tokens, ignore_stops=True)
    best = 0.0
    for _ in range(repeats):
        out = decoder.decode(batch, settings)
        best = max(best, len(out.token_ids) / (out.decode_ms / 1e3))
    return best


@torch.inference_mode()
def visual_thought_vs_step(decoder: Decoder, batch, repeats: int = 20) -> dict:
    """Median time of one visual-thought chunk and of one token, alternated through one warm cache."""
    span = decoder.vt.span(decoder.k)
    seq = CachedSequence(decoder, batch, capacity=(repeats + 1) * (len(span) + 1))
    device = decoder.bundle.device
    token = [int(torch.argmax(seq.logits))]
    seq.feed(token), seq.feed(span)  # warm both shapes
    times = {"thought": [], "step": []}
    for _ in range(repeats):
        for kind, ids in (("step", token), ("thought", span)):
            synchronize(device)
            started = time.perf_counter()
            seq.feed(ids)
            int(torch.argmax(seq.logits))  # what the loop does next: it waits for the logits
            times[kind].append(time.perf_counter() - started)
    thought, step = statistics.median(times["thought"]), statistics.median(times["step"])
    return {"visual_thought_ms": round(thought * 1e3, 3), "step_ms": round(step * 1e3, 3),
            "visual_thought_vs_step": round(thought / step, 3)}


def batch_decode_tokens_per_s(decoder: Decoder, batch, batch_size: int, tokens: int) -> dict:
    """``batch_size`` requests decoded together by the server's batching engine (planner.batching, in the model's
    dtype), each exactly ``tokens`` greedy tokens from the same prompt: generated tokens/s of all of them over the
    wall time from the first prefill to the last token (the prefills included, as a server's batch pays them), the
    engine's steps and its rows per step. Each request runs on its own thread, as the server's workers do."""
    settings = DecodeSettings(mode="never", max_new_tokens=tokens, ignore_stops=True)
    engine = BatchEngine(decoder, batch_size)
    outputs: list = [None] * batch_size

    def one(i: int) -> None:
        outputs[i] = decoder.decode(batch, settings, engine=engine)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(batch_size)]
    synchronize(decoder.bundle.device)
    started = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    synchronize(decoder.bundle.device)
    wall = time.perf_counter() - started
    engine.close()
    if any(o is None for o in outputs):
        raise RuntimeError("a batched request did not finish (its thread raised; see above)")
    generated = sum(len(o.token_ids) for o in outputs)
    return {"tokens_per_s": round(generated / wall, 2), "steps": engine.steps,
            "rows_per_step": round(engine.fed / max(engine.steps, 1), 2)}


def training_batch(processor, vt_ids, k: int, seq_len: int, d_e: int, device: torch.device, n_thoughts: int = 2):
    """One example of exactly ``seq_len`` tokens as the collator lays it out: the observation and the APIVOT prompt
    (labels ignored), then a reference trace with ``n_thoughts`` visual thoughts and its answer (labelled, but the
    pads and ends), with a random Z_gt per thought."""
    prompt = build_apivot_prompt()
    batch = processor.apply_chat_template(prompt_messages(observation(), prompt), add_generation_prompt=True,
                                          tokenize=True, return_dict=True, return_tensors="pt")
    prompt_ids = batch["input_ids"][0].tolist()
    room = seq_len - len(prompt_ids)
    span = vt_ids.span(k)
    if room < n_thoughts * len(span) + 16:
        raise SystemExit(f"--train-seq {seq_len} leaves {room} tokens after the {len(prompt_ids)}-token prompt")
    steps = [ReferenceStep(f"I need to place bowl_{i % 3 + 1} inside minifridge_1, which has room left at the back. "
                           "The key constraint is spatial capacity.", visual_thought=False) for i in range(200)]
    text = processor.tokenizer(render_trace(steps, [], style="apivot", k=k), add_special_tokens=False)["input_ids"]
    text = text[: room - n_thoughts * len(span)]
    cut = [len(text) * (i + 1) // (n_thoughts + 1) for i in range(n_thoughts)]
    assistant = []
    for i, piece in enumerate([text[a:b] for a, b in zip([0, *cut], [*cut, len(text)])]):
        assistant += piece + (span if i < n_thoughts else [])
    labels = [IGNORE] * len(prompt_ids) + [t if t not in (vt_ids.pad, vt_ids.end) else IGNORE for t in assistant]
    supervised = torch.tensor([label != IGNORE for label in labels])
    answer_from = len(labels) - 32  # the last tokens count as the plan
    position = torch.arange(len(labels))
    n = len(labels)
    out = {
        "input_ids": torch.tensor([prompt_ids + assistant]),
        "attention_mask": torch.ones(1, n, dtype=torch.long),
        "mm_token_type_ids": torch.cat([batch["mm_token_type_ids"], torch.zeros(1, len(assistant), dtype=torch.long)], 1),
        "pixel_values": batch["pixel_values"],
        "image_grid_thw": batch["image_grid_thw"],
        "labels": torch.tensor([labels]),
        "trace_mask": (supervised & (position < answer_from)).unsqueeze(0),
        "plan_mask": (supervised & (position >= answer_from)).unsqueeze(0),
        "visual_targets": torch.randn(n_thoughts, k, d_e),
    }
    return {key: value.to(device) for key, value in out.items()}


def build_apivot_prompt() -> str:
    from planner.prompts import build_prompt

    objects = [SceneObject(name=o["name"], point=tuple(o["point"])) for o in OBJECTS]
    return build_prompt("apivot", goal=GOAL, objects=objects, constraints=CONSTRAINTS)


def lora_training_step(checkpoint: Path, device: torch.device, seq_len: int, steps: int = 3) -> dict:
    """LoRA steps with the 8B config's settings on a synthetic example of ``seq_len`` tokens; the first is not
    timed."""
    config = apply_overrides(load_config(ROOT / "configs" / "qwen3-vl-8b.toml"), base_model=str(checkpoint))
    config = config.model_copy(update={"device": device.type, "dtype": "bfloat16"})
    dtype = torch.bfloat16
    trainee = load_trainee(config, resolve_base(config.base_model, config.num_latent_tokens), start_from=None,
                           device=device, dtype=dtype)
    k = config.num_latent_tokens
    module = CurriculumModel(trainee.qwen, trainee.f_phi, trainee.vt_ids, k).train()
    parameters = [p for _, p in trainee.language_model_parameters()] + list(trainee.f_phi.parameters())
    optimizer = torch.optim.AdamW(parameters, lr=config.optim.lr)
    batch = training_batch(trainee.processor, trainee.vt_ids, k, seq_len, trainee.qwen.config.vision_config.out_hidden_size,
                           device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times, losses = [], []
    for _ in range(steps):
        synchronize(device)
        started = time.perf_counter()
        parts = module(batch, inject=False, align=True)
        loss = parts["ce_plan"] + parts["ce_trace"] + LAMBDA_VIS * parts["l_vis"]
        loss.backward()
        if config.optim.max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(parameters, config.optim.max_grad_norm)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        losses.append(float(loss))
        synchronize(device)
        times.append(time.perf_counter() - started)
    step_s = statistics.median(times[1:]) if len(times) > 1 else times[0]
    trainable = sum(p.numel() for p in parameters)
    figures = {"sequence": seq_len, "step_s": round(step_s, 3), "tokens_per_s": round(seq_len / step_s, 1),
               "trainable_parameters": trainable, "gradient_checkpointing": trainee.qwen.is_gradient_checkpointing,
               "loss_first": round(losses[0], 4), "loss_last": round(losses[-1], 4)}
    if device.type == "cuda":
        figures["peak_memory_gib"] = round(torch.cuda.max_memory_allocated(device) / 2**30, 2)
    else:
        figures["peak_rss_gib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2)
    del module, trainee, optimizer, batch
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=None, help="folder for the 8B checkpoint (default: a temp one)")
    parser.add_argument("--out", type=Path, default=None, help="figures JSON, rewritten after every phase")
    parser.add_argument("--model-config", type=Path, default=QWEN3_VL_8B, help="published Qwen3-VL config.json")
    parser.add_argument("--tokens", type=int, default=128, help="decode tokens per timing")
    parser.add_argument("--train-seq", type=int, default=1200, help="sequence length of the training step")
    parser.add_argument("--bandwidth-tbps", type=float, default=None, help="the card's memory bandwidth")
    parser.add_argument("--no-compile", action="store_true", help="time the eager decode step only")
    parser.add_argument("--dry-run", action="store_true", help="on the CPU, depth cut to 2 text layers / 4 vision blocks")
    args = parser.parse_args()

    if args.dry_run:
        device, dtype, depth = torch.device("cpu"), torch.bfloat16, {"text_layers": 2, "vision_layers": 4}
    elif torch.cuda.is_available():
        device, dtype, depth = torch.device("cuda"), torch.bfloat16, {}
    else:
        raise SystemExit("no CUDA GPU here; --dry-run runs this script on the CPU at reduced depth")
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    bandwidth = args.bandwidth_tbps or (card_bandwidth(card) if device.type == "cuda" else None)
    work = Path(args.work or tempfile.mkdtemp(prefix="gpu-8b-"))
    out_file = args.out or work / "gpu_8b.json"
    figures: dict = {"device": card, "dry_run": args.dry_run, "hbm_bandwidth_tbps": bandwidth}

    def record(**values) -> None:
        figures.update(values)
        out_file.parent.mkdir(parents=True, exist_ok=True)
        out_file.write_text(json.dumps(figures, indent=2) + "\n")
        print(json.dumps(values), flush=True)

    started = time.perf_counter()
    checkpoint = work / "qwen3-vl-8b-random"
    write_random_checkpoint(checkpoint, args.model_config, dtype=dtype, init_device=device, overwrite=True, **depth)
    record(build_s=round(time.perf_counter() - started, 1))

    started = time.perf_counter()
    planner = ModelPlanner.from_checkpoint(checkpoint, device=device, dtype=dtype, attn_implementation="sdpa")
    model = planner.bundle.model
    synchronize(device)
    text, vision = model.config.text_config, model.config.vision_config
    weight_bytes = decode_weight_bytes(model)
    roofline = bandwidth * 1e12 / weight_bytes if bandwidth else None
    record(load_s=round(time.perf_counter() - started, 1),
           model={"parameters": sum(p.numel() for p in model.parameters()), "text_layers": text.num_hidden_layers,
                  "vision_layers": vision.depth, "hidden_size": text.hidden_size, "vocab_rows": text.vocab_size,
                  "decode_weight_bytes": weight_bytes},
           roofline_tokens_per_s=round(roofline, 1) if roofline else None)

    request = PlanRequest(goal=GOAL, image="-", objects=OBJECTS, constraints=CONSTRAINTS)
    batch = planner.decoder.encode_prompt(observation(), planner.prompt(request))
    decoder = planner.decoder
    decoder.warmup(batch)
    eager = decode_tokens_per_s(decoder, batch, args.tokens)
    thought = visual_thought_vs_step(decoder, batch)
    record(prompt_tokens=int(batch["input_ids"].shape[1]), decode_tokens=args.tokens,
           decode_tokens_per_s_eager=round(eager, 2), **{f"{key}_eager": v for key, v in thought.items()})

    batch1 = batch_decode_tokens_per_s(decoder, batch, 1, args.tokens)  # the engine alone: the batches' baseline
    record(batch1_decode_tokens_per_s=batch1["tokens_per_s"])
    for size in (8, 16):
        figures_b = batch_decode_tokens_per_s(decoder, batch, size, args.tokens)
        record(**{f"batch{size}_decode_tokens_per_s": figures_b["tokens_per_s"],
                  f"batch{size}_vs_batch1": round(figures_b["tokens_per_s"] / batch1["tokens_per_s"], 3),
                  f"batch{size}_rows_per_step": figures_b["rows_per_step"]})

    best, step_kind = eager, "eager"
    if not args.no_compile:
        started = time.perf_counter()
        compiled = Decoder(planner.bundle, compile_step=True)
        compiled.warmup(batch)
        record(compile_s=round(time.perf_counter() - started, 1), step_compiled=compiled.step_compiled)
        if compiled.step_compiled:
            best, step_kind = decode_tokens_per_s(compiled, batch, args.tokens), "compiled"
            thought = visual_thought_vs_step(compiled, batch)
            record(decode_tokens_per_s_compiled=round(best, 2))
        del compiled
    # The headline figures use the step the server would run: compiled when it compiled and checked, else eager.
    record(decode_step=step_kind, decode_tokens_per_s=round(best, 2),
           roofline_ratio=round(best / roofline, 3) if roofline else None, **thought)
    del planner, model, decoder, batch
    torch._dynamo.reset()  # the compiled graphs and their CUDA-graph memory pool
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()

    record(lora_train_step=lora_training_step(checkpoint, device, args.train_seq))
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
