"""Adapters over a shared base (`python -m server --share-base`) against each adapter merged into a base of its own:
the weight memory two planners hold, and what the unmerged LoRA costs per decoded token, in one run.

    python bench/shared_base.py [--first checkpoints/apivot-tiny] [--second checkpoints/text-tiny] [--tokens 64]

Memory is counted exactly, as the bytes of the distinct tensors the planners compute with (what the weights take
whatever the allocator does around them): one planner merged, two merged, two on a shared base. Speed: the same
greedy plan (the sample request, `--tokens` new tokens, eager step) by the first checkpoint merged and on the shared
base, alternated `--repeats` times; ms per decoded token, median. The traces must be identical. Last line: one JSON
object (`weight_mb_*`, `two_shared_vs_two_merged`, `ms_per_token_*`, `unmerged_vs_merged_step`, `identical`).
On the tiny checkpoints the adapters (LoRA r 64 on a 128-wide model, plus their own embedding and lm_head rows) are
as large as the base itself, so sharing saves little there; the saving is the base's size per extra planner.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import torch
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from apivot_client.models import PlanRequest  # noqa: E402
from planner.manifest import Manifest  # noqa: E402
from planner.modeling import SharedBases, load_planner_model  # noqa: E402
from planner.runtime import ModelPlanner  # noqa: E402


def weight_bytes(*models: torch.nn.Module) -> int:
    storages = {p.data_ptr(): p.numel() * p.element_size() for m in models for p in m.parameters()}
    return sum(storages.values())


def planner(checkpoint: Path, bases=None) -> ModelPlanner:
    manifest = Manifest.load(checkpoint)
    return ModelPlanner(manifest.name, checkpoint, manifest, load_planner_model(checkpoint, manifest, bases=bases))


def ms_per_token(model_planner: ModelPlanner, request: PlanRequest, image: Image.Image) -> tuple[float, str]:
    result = model_planner.plan(request, image)
    return result.decode_ms / max(1, result.usage.completion_tokens + result.usage.visual_thought_tokens), result.trace


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--first", type=Path, default=ROOT / "checkpoints" / "apivot-tiny")
    parser.add_argument("--second", type=Path, default=ROOT / "checkpoints" / "text-tiny")
    parser.add_argument("--tokens", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    merged = [planner(args.first), planner(args.second)]
    bases = SharedBases()
    shared = [planner(args.first, bases), planner(args.second, bases)]
    one_mb = weight_bytes(merged[0].bundle.model) / 2**20
    two_merged_mb = weight_bytes(*(p.bundle.model for p in merged)) / 2**20
    two_shared_mb = weight_bytes(*(p.bundle.model for p in shared)) / 2**20

    sample = json.loads((ROOT / "docs" / "sample_request.json").read_text())
    request = PlanRequest.model_validate({**sample, "image": "-", "max_new_tokens": args.tokens, "temperature": 0})
    image = Image.new("RGB", (448, 448), (180, 170, 160))
    for p in (merged[0], shared[0]):
        p.warmup()
    timings: dict[str, list[float]] = {"merged": [], "shared": []}
    traces: dict[str, str] = {}
    for _ in range(args.repeats):
        for key, p in (("merged", merged[0]), ("shared", shared[0])):
            ms, traces[key] = ms_per_token(p, request, image)
            timings[key].append(ms)
    merged_ms, shared_ms = statistics.median(timings["merged"]), statistics.median(timings["shared"])
    identical = traces["merged"] == traces["shared"]
    print(f"weights: one planner {one_mb:.2f} MB, two merged {two_merged_mb:.2f} MB, two on a shared base "
          f"{two_shared_mb:.2f} MB ({two_shared_mb / two_merged_mb:.2f}x)")
    print(f"decode: merged {merged_ms:.2f} ms/token, unmerged on the shared base {shared_ms:.2f} ms/token "
          f"({shared_ms / merged_ms:.2f}x); identical traces: {identical}")
    print(json.dumps({
        "first": str(args.first), "second": str(args.second), "tokens": args.tokens, "threads": args.threads,
        "weight_mb_one": round(one_mb, 3), "weight_mb_two_merged": round(two_merged_mb, 3),
        "weight_mb_two_shared": round(two_shared_mb, 3),
        "two_shared_vs_two_merged": round(two_shared_mb / two_merged_mb, 3),
        "ms_per_token_merged": round(merged_ms, 3), "ms_per_token_shared": round(shared_ms, 3),
        "unmerged_vs_merged_step": round(shared_ms / merged_ms, 3), "identical": identical,
    }))


if __name__ == "__main__":
    main()
