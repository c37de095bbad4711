"""How soon a model planner gives its worker back once a request's deadline passes during a long prefill.

    python bench/prefill_deadline.py [--layers 8] [--constraints 32] [--deadline-s 0.5]

The prefill is one forward of the model; ``planner.sequence.checked_between_layers`` checks the deadline before each
vision block and decoder layer, so a stop costs at most one layer's share of it. Baseline in the same run: the
whole prefill (what a request held its worker for before the hooks, the deadline being checked only before and
after it). Builds an untrained tiny Qwen3-VL with ``--layers`` decoder layers in a temporary folder (about a second),
then times, for the same long prompt: the full prefill, and the time from the call to its DeadlineExceeded with a
deadline ``--deadline-s`` after the call. The figures are ONE JSON object on the last line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import tempfile
import time
from pathlib import Path

from PIL import Image

from apivot_client.models import PlanRequest, SceneObject
from planner.interface import DeadlineExceeded
from planner.runtime import ModelPlanner
from planner.tiny import TinySpec, build_tiny_checkpoint


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--layers", type=int, default=8, help="Decoder layers of the tiny model (the 8B has 36).")
    parser.add_argument("--constraints", type=int, default=32, help="500-character constraints (~500 tokens each).")
    parser.add_argument("--deadline-s", type=float, default=0.5)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    spec = TinySpec.load()
    spec = dataclasses.replace(spec, text_config={**spec.text_config, "num_hidden_layers": args.layers}, name="deep")
    with tempfile.TemporaryDirectory() as tmp:
        planner = ModelPlanner.from_checkpoint(build_tiny_checkpoint(Path(tmp) / "deep", spec))
        request = PlanRequest(
            goal="Place bowl_1 inside minifridge_1.",
            image="-",
            objects=[SceneObject(name="bowl_1", point=(1, 1)), SceneObject(name="minifridge_1", point=(2, 2))],
            constraints=[((f"x{i} qz ") * 80)[:500] for i in range(args.constraints)],
            max_new_tokens=1,
        )
        image = Image.new("RGB", (64, 64))
        full_s, stop_s = [], []
        for _ in range(args.repeats):
            result = planner.plan(request, image)
            full_s.append(result.prefill_ms / 1e3)
            started = time.monotonic()
            try:
                planner.plan(request, image, deadline=started + args.deadline_s)
                raise SystemExit("the deadline did not stop the call")
            except DeadlineExceeded:
                stop_s.append(time.monotonic() - started)
    full, stop = statistics.median(full_s), statistics.median(stop_s)
    print(json.dumps({
        "layers": args.layers,
        "prompt_tokens": result.usage.prompt_tokens,
        "deadline_s": args.deadline_s,
        "full_prefill_s": round(full, 2),
        "released_after_s": round(stop, 2),
        "overrun_s": round(stop - args.deadline_s, 2),
        "baseline_overrun_s": round(full - args.deadline_s, 2),
        "release_ratio_full_over_hooked": round(full / stop, 1),
    }))


if __name__ == "__main__":
    main()
