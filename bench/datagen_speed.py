"""Dataset generation speed: examples per minute with 2 workers against 1 worker in the same run (448² images,
future images included, the default adaptive variant written). The last line is one JSON object.

    .venv/bin/python bench/datagen_speed.py --suite containment/train --n 200
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from sim_harness.datagen.generate import GenerationConfig, generate


def timed(suite: str, n: int, workers: int, seed: int) -> tuple[float, dict]:
    with tempfile.TemporaryDirectory(prefix="datagen-bench-") as tmp:
        start = time.perf_counter()
        stats = generate(GenerationConfig(suite=suite, n=n, seed=seed, workers=workers), Path(tmp) / "set",
                         progress=False)
        return time.perf_counter() - start, stats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="containment/train")
    parser.add_argument("--n", type=int, default=200, help="examples per measured run")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--target", type=int, default=2000, help="set size to extrapolate the time for")
    args = parser.parse_args()

    one_s, _ = timed(args.suite, args.n, 1, args.seed)
    two_s, stats = timed(args.suite, args.n, 2, args.seed)
    per_min_1w = args.n / one_s * 60
    per_min_2w = args.n / two_s * 60
    print(f"{args.suite}: {args.n} examples ({stats['n_demonstrations']} demonstrations), "
          f"1 worker {one_s:.1f} s, 2 workers {two_s:.1f} s", file=sys.stderr)
    print(json.dumps({
        "suite": args.suite,
        "n": args.n,
        "image_size": 448,
        "cpus": os.cpu_count(),
        "examples_per_min": round(per_min_2w, 1),
        "examples_per_min_1w": round(per_min_1w, 1),
        "scaling_2w": round(per_min_2w / per_min_1w, 2),
        "minutes_for_target_2w": round(args.target / per_min_2w, 1),
        "target": args.target,
        "target_examples_per_min": 60,
    }))


if __name__ == "__main__":
    main()
