"""Training throughput of the curriculum on the tiny config (configs/tiny.toml), side by side in one run.

Each variant is a real ``run_curriculum`` run of one stage for --steps optimizer steps on the same data, from the
same base; tokens/s = sequence tokens (prompt with its image tokens + assistant turn, padding excluded) per second
of optimizer steps, the first step (warm-up) left out.

1. ``train_tokens_per_s``: the tiny config as written (Stage 2, generation: CE + lambda_vis * L_vis, f_phi trains).
2. The same without the visual loss (lambda_vis 0, f_phi frozen): what the alignment costs.
3. The same examples per step as batch 1 x accumulation 4 vs batch 4 x accumulation 1: what batching buys on CPU.

Last line: one JSON object with ``train_tokens_per_s``, ``visual_loss_cost_ratio`` (without / with) and
``batch4_vs_batch1`` (batch 4 tokens/s over batch 1 tokens/s), and the figures they come from.

    python bench/train_throughput.py [--data DIR] [--steps 6] [--threads N]

Without --data, a small dataset is generated first (one simulated containment demonstration, the always variant).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from training.config import StageConfig, apply_overrides, load_config  # noqa: E402
from training.metrics import read_metrics  # noqa: E402
from training.train import RunLayout, run_curriculum  # noqa: E402


def generate_data(folder: Path, n: int) -> Path:
    for args in (
        ["--suite", "containment/train", "--n", str(n), "--workers", "1", "--out", str(folder / "source"), "--no-progress"],
        ["variant", "--src", str(folder / "source"), "--modality", "always", "--out", str(folder / "always")],
    ):
        subprocess.run([sys.executable, "-m", "sim_harness", "datagen", *args], cwd=ROOT, check=True,
                       capture_output=True)
    return folder / "always"


def throughput(config, out: Path, *, batch_size: int, grad_accum: int, lambda_vis: float) -> dict:
    stage = StageConfig(name="generation", lambda_vis=lambda_vis)
    optim = config.optim.model_copy(update={"batch_size": batch_size, "grad_accum": grad_accum})
    variant = config.model_copy(update={"out": str(out), "stages": [stage], "optim": optim})
    run_curriculum(variant, progress=False)
    steps = read_metrics(RunLayout(out).metrics_file)[1:]  # the first step warms up
    tokens = sum(r["tokens"] for r in steps)
    seconds = sum(r["step_s"] for r in steps)
    return {"tokens_per_s": round(tokens / seconds, 1), "s_per_step": round(seconds / len(steps), 3),
            "tokens_per_step": tokens // len(steps)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=ROOT / "configs" / "tiny.toml")
    parser.add_argument("--data", type=Path, default=None, help="an apivot dataset folder (default: generate one)")
    parser.add_argument("--steps", type=int, default=6, help="optimizer steps per variant (the first is not timed)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    with tempfile.TemporaryDirectory(prefix="train-throughput-") as tmp:
        tmp = Path(tmp)
        data = args.data or generate_data(tmp / "data", n=4)
        config = apply_overrides(load_config(args.config), data=[str(data)], max_steps=args.steps)
        config = config.model_copy(update={"save_every": args.steps + 1})  # nothing to resume: no state writes
        optim = config.optim
        print(f"config {args.config.name}: batch {optim.batch_size} x accumulation {optim.grad_accum}, "
              f"{args.steps} steps per variant on {data}", flush=True)
        with_vis = throughput(config, tmp / "with-vis", batch_size=optim.batch_size, grad_accum=optim.grad_accum,
                              lambda_vis=5.0)
        print(f"tiny config, lambda_vis 5: {with_vis}", flush=True)
        without_vis = throughput(config, tmp / "no-vis", batch_size=optim.batch_size, grad_accum=optim.grad_accum,
                                 lambda_vis=0.0)
        print(f"tiny config, lambda_vis 0: {without_vis}", flush=True)
        batch1 = throughput(config, tmp / "b1", batch_size=1, grad_accum=4, lambda_vis=5.0)
        print(f"batch 1 x 4: {batch1}", flush=True)
        batch4 = throughput(config, tmp / "b4", batch_size=4, grad_accum=1, lambda_vis=5.0)
        print(f"batch 4 x 1: {batch4}", flush=True)

    figures = {
        "train_tokens_per_s": with_vis["tokens_per_s"],
        "visual_loss_cost_ratio": round(without_vis["tokens_per_s"] / with_vis["tokens_per_s"], 3),
        "batch4_vs_batch1": round(batch4["tokens_per_s"] / batch1["tokens_per_s"], 3),
        "tiny_config": with_vis,
        "no_visual_loss": without_vis,
        "batch1_x4": batch1,
        "batch4_x1": batch4,
        "steps_timed": args.steps - 1,
        "device": "cuda" if torch.cuda.is_available() else "cpu",
        "torch_threads": torch.get_num_threads(),
    }
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
