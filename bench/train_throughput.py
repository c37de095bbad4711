"""Training throughput of the curriculum on the tiny config (configs/tiny.toml), side by side in one run.

Each variant is a real ``run_curriculum`` run of one stage for --steps optimizer steps on the same data, from the
same base; tokens/s = sequence tokens (prompt with its image tokens + assistant turn, padding excluded) per second
of optimizer steps, the first step (warm-up) left out.

1. ``train_tokens_per_s``: the tiny config as written (Stage 2, generation: CE + lambda_vis * L_vis, f_phi trains;
   batch 1 x accumulation 4).
2. The same without the visual loss (lambda_vis 0, f_phi frozen): what the alignment costs.
3. The same 4 examples per step as one padded batch of 4 (batch 4 x accumulation 1): what batching does on CPU.
4. The tiny config with ``latent_feedback = "projected"``: every later token reads its thought's pads recomputed
   from Z = f_phi(H), computed exactly as the runtime decodes (one segment per thought over a KV cache).

The variants take turns for --repeats rounds and each keeps its best round, so a busy machine slows them alike.
Last line: one JSON object with ``train_tokens_per_s``, ``visual_loss_cost_ratio`` (without / with),
``padded_batch4_vs_config`` (batch 4 x 1 tokens/s over the config's) and ``projected_vs_none`` (tokens/s with
projected feedback over the config's, which has none), and the figures they come from.

    python bench/train_throughput.py [--data DIR] [--steps 6] [--repeats 2] [--threads N]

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


def throughput(config, out: Path, *, batch_size: int, grad_accum: int, lambda_vis: float,
               latent_feedback: str = "none") -> dict:
    stage = StageConfig(name="generation", lambda_vis=lambda_vis)
    optim = config.optim.model_copy(update={"batch_size": batch_size, "grad_accum": grad_accum})
    variant = config.model_copy(update={"out": str(out), "stages": [stage], "optim": optim,
                                        "latent_feedback": latent_feedback})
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
    parser.add_argument("--repeats", type=int, default=2, help="rounds; each variant keeps its best")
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
        variants = {
            "tiny_config": dict(batch_size=optim.batch_size, grad_accum=optim.grad_accum, lambda_vis=5.0),
            "no_visual_loss": dict(batch_size=optim.batch_size, grad_accum=optim.grad_accum, lambda_vis=0.0),
            "padded_batch4": dict(batch_size=4, grad_accum=1, lambda_vis=5.0),
            "projected_feedback": dict(batch_size=optim.batch_size, grad_accum=optim.grad_accum, lambda_vis=5.0,
                                       latent_feedback="projected"),
        }
        best: dict[str, dict] = {}
        for round_ in range(args.repeats):
            for name, settings in variants.items():
                result = throughput(config, tmp / f"{name}-{round_}", **settings)
                print(f"round {round_ + 1}, {name} {settings}: {result}", flush=True)
                if name not in best or result["tokens_per_s"] > best[name]["tokens_per_s"]:
                    best[name] = result

    figures = {
        "train_tokens_per_s": best["tiny_config"]["tokens_per_s"],
        "visual_loss_cost_ratio": round(best["no_visual_loss"]["tokens_per_s"] / best["tiny_config"]["tokens_per_s"], 3),
        "padded_batch4_vs_config": round(best["padded_batch4"]["tokens_per_s"] / best["tiny_config"]["tokens_per_s"], 3),
        "projected_vs_none": round(best["projected_feedback"]["tokens_per_s"] / best["tiny_config"]["tokens_per_s"], 3),
        **best,
        "steps_timed": args.steps - 1,
        "repeats": args.repeats,
        "device": "cuda" if torch.cuda.is_available() else "cpu",
        "torch_threads": torch.get_num_threads(),
    }
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
