"""Plan latency on a checkpoint (default: the tiny one), side by side in one run.

1. Decode speed: the runtime's loop vs transformers' ``generate()`` on the same prompt and image, greedy, the same
   number of new tokens. The untrained model never stops by itself in a useful place, so both decode exactly N
   tokens with end-of-sequence masked (``generate(min_new_tokens=N)`` masks it the same way) and with the same ids
   suppressed (the runtime never samples visual-thought pads/ends or image tokens; ``suppress_tokens`` does that
   for ``generate``). The token sequences are checked to be identical. Per-token cost = decode time / decode
   forwards: the runtime feeds each of its N tokens; ``generate`` runs N - 1 forwards after its prefill, timed as
   t(N) - t(1). The runtime runs twice, interleaved with ``generate``: with the eager cached step (the server's
   default) and with the step compiled at warm-up (``--compile-decode``; its compile time is reported, not
   counted). All run on a worker thread, as in the server.
2. One visual thought (``<|vt_start|>`` + K pads + ``<|vt_end|>`` as one chunk) vs one decode step, both one
   forward through the same warm KV cache, alternated so the context length is the same; best of 60 each; for
   each step kind. And one visual thought with projected latent feedback (the chunk, Z = f_phi(H), the chunk
   again with Z at its pads: what a ``latent_feedback = "projected"`` checkpoint pays) vs the same decode step.
3. The share of a ``POST /plan`` call spent outside the model (HTTP, JSON, base64 + PNG decode, prompt building,
   chat template, tokenisation, image preprocessing, parsing): a real server on a free loopback port, a 448 x 448
   PNG observation (the harness's frame size), a plan of ~300 new tokens.
   outside = client wall time - (prefill_ms + decode_ms).

The headline ``runtime_vs_generate``, ``visual_thought_vs_step`` and the /plan call use the fastest step the server
can run (``decode_step``: "compiled" when it compiled here, else "eager"); the ``*_eager`` figures sit beside them.
Last line: one JSON object with those and the figures they come from. Targets (2 CPU cores): >= 4, <= 2, <= 0.05.

    python bench/plan_latency.py [--checkpoint checkpoints/tiny-random] [--tokens 200] [--repeats 3] [--threads 1]
                                 [--no-compile]

On a machine other jobs are using, pass ``--threads 1``: two-thread torch ops wait for the busy core at every
parallel region and the figures turn to noise; the tiny model is no faster on two threads anyway.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from apivot_client.models import SceneObject  # noqa: E402
from planner.decoding import Decoder  # noqa: E402
from planner.policy import DecodeSettings  # noqa: E402
from planner.sequence import CachedSequence  # noqa: E402
from planner.modeling import load_planner_model  # noqa: E402
from planner.prompts import build_prompt  # noqa: E402

OBJECTS = [
    {"name": "bowl_1", "point": [310, 640]},
    {"name": "bowl_2", "point": [420, 655]},
    {"name": "bowl_3", "point": [515, 610]},
    {"name": "minifridge_1", "point": [760, 420]},
    {"name": "counter_1", "point": [400, 800]},
]
GOAL = "Place bowl_1, bowl_2 and bowl_3 inside minifridge_1."
CONSTRAINTS = ["minifridge_1 door is closed", "bowl_1 is on counter_1"]


def observation(size: int = 448) -> Image.Image:
    """A frame the size the harness renders (448 x 448), with gradients, blocks and sensor-like noise."""
    y, x = np.mgrid[0:size, 0:size]
    rgb = np.stack([(x * 255 // size), (y * 255 // size), ((x // 56 + y // 56) % 2) * 160 + 40], axis=-1)
    rng = np.random.default_rng(0)
    rgb = np.clip(rgb + rng.integers(-3, 4, rgb.shape), 0, 255).astype(np.uint8)
    return Image.fromarray(rgb)


def on_worker_thread(fn, *args):
    """Run fn on a worker thread, as the server runs every planner (the main thread's OpenMP team stalls on a
    busy machine: measured 30 ms vs 2.5 ms per decode step, for generate() and the runtime alike)."""
    with ThreadPoolExecutor(max_workers=1) as pool:
        return pool.submit(fn, *args).result()


def ms(seconds: float) -> float:
    return round(seconds * 1e3, 3)


def decode_speed(decoders: dict[str, Decoder], batch, tokens: int, repeats: int) -> dict:
    """ms per token of each runtime decoder (eager step, compiled step) and of generate(), interleaved."""
    eager = decoders["eager"]  # every decoder wraps the same model
    bundle = eager.bundle
    suppress = sorted(set(eager.always_blocked) | {bundle.visual_thought_ids.start})
    prompt_len = batch["input_ids"].shape[1]

    def run_generate(n: int):
        started = time.perf_counter()
        out = bundle.model.generate(
            **batch, max_new_tokens=n, min_new_tokens=n, do_sample=False, suppress_tokens=suppress
        )
        return time.perf_counter() - started, out[0, prompt_len:].tolist()

    settings = DecodeSettings(mode="never", max_new_tokens=tokens, ignore_stops=True)
    runtime_per_token = {name: [] for name in decoders}
    runtime_tokens, generate_per_token, generate_tokens = {}, [], None
    with torch.inference_mode():
        for decoder in decoders.values():  # warm every path
            decoder.decode(batch, DecodeSettings(mode="never", max_new_tokens=8, ignore_stops=True))
        run_generate(8)
        for _ in range(repeats):  # interleaved, so load changes hit all alike
            for name, decoder in decoders.items():
                out = decoder.decode(batch, settings)
                runtime_per_token[name].append(out.decode_ms / 1e3 / len(out.token_ids))
                runtime_tokens[name] = out.token_ids
            t_one, _ = run_generate(1)
            t_all, generate_tokens = run_generate(tokens)
            generate_per_token.append((t_all - t_one) / (tokens - 1))
    generate_s = statistics.median(generate_per_token)
    figures = {
        "new_tokens": tokens,
        "same_tokens": all(t == generate_tokens for t in runtime_tokens.values()),
        "generate_ms_per_token": ms(generate_s),
        "generate_tokens_per_s": round(1 / generate_s, 1),
    }
    for name in decoders:
        runtime_s = statistics.median(runtime_per_token[name])
        figures[f"runtime_{name}_ms_per_token"] = ms(runtime_s)
        figures[f"runtime_{name}_tokens_per_s"] = round(1 / runtime_s, 1)
        figures[f"runtime_{name}_vs_generate"] = round(generate_s / runtime_s, 3)
    return figures


def visual_thought_cost(decoder: Decoder, batch, repeats: int = 60) -> dict:
    vt = decoder.bundle.visual_thought_ids
    span = vt.span(decoder.k)
    text_token = decoder.tokenizer(" the", add_special_tokens=False)["input_ids"][:1]
    feedback = decoder.bundle.f_phi is not None
    step_s, chunk_s, feedback_s = [], [], []
    with torch.inference_mode():
        seq = CachedSequence(decoder, batch, capacity=repeats * (2 * len(span) + 1) + 16)
        for _ in range(4):
            seq.feed(text_token)
        for _ in range(repeats):
            started = time.perf_counter()
            seq.feed(text_token)
            step_s.append(time.perf_counter() - started)
            started = time.perf_counter()
            hidden = seq.feed(span)
            _ = hidden[1 : 1 + decoder.k].float().cpu()  # H, as the runtime takes it
            chunk_s.append(time.perf_counter() - started)
            if feedback:  # the same thought as a projected-feedback checkpoint decodes it (planner.decoding)
                started = time.perf_counter()
                hidden = seq.feed(span)
                latent = hidden[1 : 1 + decoder.k]
                seq.rewind(len(span))
                seq.feed(span, pad_inputs=decoder.project(latent))
                _ = latent.float().cpu()
                feedback_s.append(time.perf_counter() - started)
    # Best of N: each figure is a few milliseconds, so the minimum is the cost without other processes' noise.
    step, chunk = min(step_s), min(chunk_s)
    figures = {
        "decode_step_ms": ms(step),
        "visual_thought_ms": ms(chunk),
        "decode_step_median_ms": ms(statistics.median(step_s)),
        "visual_thought_median_ms": ms(statistics.median(chunk_s)),
        "visual_thought_tokens": len(span),
        "visual_thought_vs_step": round(chunk / step, 3),
    }
    if feedback:
        figures["feedback_visual_thought_ms"] = ms(min(feedback_s))
        figures["feedback_visual_thought_vs_step"] = round(min(feedback_s) / step, 3)
    return figures


def outside_model_share(checkpoint: Path, tokens: int, repeats: int, compile_decode: bool) -> dict:
    import httpx

    from server.background import BackgroundServer
    from server.config import CheckpointSpec, ServerConfig

    buffer = io.BytesIO()
    observation().save(buffer, format="PNG")
    body = {
        "goal": GOAL,
        "image": base64.b64encode(buffer.getvalue()).decode(),
        "objects": OBJECTS,
        "constraints": CONSTRAINTS,
        "max_new_tokens": tokens,
    }
    config = ServerConfig(
        checkpoints=[CheckpointSpec.parse(str(checkpoint))], request_timeout_s=600, compile_decode=compile_decode
    )
    shares, walls, model_ms, preprocess, http, completion = [], [], [], [], [], []
    with BackgroundServer(config) as server, httpx.Client(base_url=server.url, timeout=600) as client:
        deadline = time.monotonic() + 300  # loading includes compiling the step
        while client.get("/ready").status_code != 200:
            if time.monotonic() > deadline:
                raise RuntimeError("server not ready")
            time.sleep(0.05)
        client.post("/plan", json=dict(body, max_new_tokens=8)).raise_for_status()
        for _ in range(repeats):
            started = time.perf_counter()
            response = client.post("/plan", json=body)
            wall = time.perf_counter() - started
            response.raise_for_status()
            plan = response.json()
            inside = (plan["timing"]["prefill_ms"] + plan["timing"]["decode_ms"]) / 1e3
            shares.append((wall - inside) / wall)
            walls.append(wall)
            model_ms.append(inside * 1e3)
            preprocess.append(plan["timing"]["preprocess_ms"])
            http.append(wall * 1e3 - plan["timing"]["total_ms"])
            completion.append(plan["usage"]["completion_tokens"])
    share = statistics.median(shares)
    return {
        "plan_tokens": statistics.median(completion),
        "plan_wall_ms": round(statistics.median(walls) * 1e3, 1),
        "plan_model_ms": round(statistics.median(model_ms), 1),
        # image decode + prompt + chat template + tokenisation + image preprocessing (server-side)
        "plan_preprocess_ms": round(statistics.median(preprocess), 2),
        # client encode, HTTP, JSON parse and validation, response serialisation (outside the server's timer)
        "plan_http_json_ms": round(statistics.median(http), 2),
        "plan_outside_model_ms": round((statistics.median(walls) * 1e3 - statistics.median(model_ms)), 2),
        "outside_model_share": round(share, 4),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=ROOT / "checkpoints" / "tiny-random")
    parser.add_argument("--tokens", type=int, default=200, help="new tokens for the decode-speed comparison")
    parser.add_argument("--plan-tokens", type=int, default=300, help="new tokens of the /plan call")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None,
                        help="torch intra-op threads (default: torch's, one per core). 1 is as fast for the tiny "
                             "model and far less hurt by other processes on a busy machine")
    parser.add_argument("--no-compile", action="store_true",
                        help="measure the eager decode step only (the server's default, without --compile-decode)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    bundle = load_planner_model(args.checkpoint)
    decoders = {"eager": Decoder(bundle)}
    prompt = build_prompt(bundle.prompt_style, goal=GOAL, objects=[SceneObject(**o) for o in OBJECTS],
                          constraints=CONSTRAINTS, template=bundle.prompt_template)
    batch = decoders["eager"].encode_prompt(observation(), prompt)
    figures = {
        "checkpoint": str(args.checkpoint),
        "device": str(bundle.device),
        "torch_threads": torch.get_num_threads(),
        "prompt_tokens": int(batch["input_ids"].shape[1]),
    }
    if not args.no_compile:  # as the server's warm-up does with --compile-decode
        compiled = Decoder(bundle, compile_step=True)
        started = time.perf_counter()
        on_worker_thread(compiled.warmup, batch)
        figures["compile_warmup_s"] = round(time.perf_counter() - started, 1)
        if compiled.step_compiled:
            decoders["compiled"] = compiled
    # The headline figures are the fastest step the server can run: compiled when it compiled.
    headline = "compiled" if "compiled" in decoders else "eager"
    figures["decode_step"] = headline

    figures.update(on_worker_thread(decode_speed, decoders, batch, args.tokens, args.repeats))
    figures["runtime_ms_per_token"] = figures[f"runtime_{headline}_ms_per_token"]
    figures["runtime_vs_generate"] = figures[f"runtime_{headline}_vs_generate"]
    for name in decoders:
        print(f"decode ({name} step): runtime {figures[f'runtime_{name}_ms_per_token']} ms/token, generate() "
              f"{figures['generate_ms_per_token']} ms/token -> {figures[f'runtime_{name}_vs_generate']}x "
              f"(identical tokens: {figures['same_tokens']})")
    for name, decoder in decoders.items():
        cost = on_worker_thread(visual_thought_cost, decoder, batch)
        figures.update({f"{key}_{name}" if key != "visual_thought_tokens" else key: v for key, v in cost.items()})
        print(f"visual thought ({name} step): {cost['visual_thought_ms']} ms for {cost['visual_thought_tokens']} "
              f"tokens in one forward vs {cost['decode_step_ms']} ms per decode step -> "
              f"{cost['visual_thought_vs_step']} steps")
    figures["visual_thought_vs_step"] = figures[f"visual_thought_vs_step_{headline}"]
    if f"feedback_visual_thought_vs_step_{headline}" in figures:
        figures["feedback_visual_thought_vs_step"] = figures[f"feedback_visual_thought_vs_step_{headline}"]
    # What the chunk buys over feeding a thought token by token (as generate() would have to):
    figures["visual_thought_vs_token_by_token"] = round(
        figures["visual_thought_vs_step"] / figures["visual_thought_tokens"], 3
    )
    figures.update(outside_model_share(args.checkpoint, args.plan_tokens, args.repeats, headline == "compiled"))
    print(f"/plan of {figures['plan_tokens']} tokens ({headline} step): {figures['plan_wall_ms']} ms wall, "
          f"{figures['plan_model_ms']} ms in the model -> outside share {figures['outside_model_share']:.2%}")
    figures["targets"] = {"runtime_vs_generate": ">= 4", "visual_thought_vs_step": "<= 2",
                          "feedback_visual_thought_vs_step": "<= 4", "outside_model_share": "<= 0.05"}
    figures["targets_met"] = {
        "runtime_vs_generate": figures["runtime_vs_generate"] >= 4,
        "visual_thought_vs_step": figures["visual_thought_vs_step"] <= 2,
        "feedback_visual_thought_vs_step": figures.get("feedback_visual_thought_vs_step", float("inf")) <= 4,
        "outside_model_share": figures["outside_model_share"] <= 0.05,
    }
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
