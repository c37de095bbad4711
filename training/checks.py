"""Measurements of each finished stage, taken with the runtime that serves it: the offline evaluation (the first
action of held-out examples executed in the simulator) and, for checkpoints with visual thoughts, the alignment
probe. One JSON line per stage in ``run/checks.jsonl``; a resumed run measures only the stages it has not."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Optional

from .config import TrainConfig

log = logging.getLogger("training")


def read_checks(path: Path) -> dict[str, dict]:
    """The checks already taken, by stage name."""
    if not path.is_file():
        return {}
    out = {}
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            break  # cut short by an interruption: taken again
        out[record["stage"]] = record
    return out


def run_stage_checks(config: TrainConfig, stage_name: str, checkpoint: Path, path: Path) -> Optional[dict]:
    """Measure the stage result ``checkpoint`` as configured in ``config.checks``; appended to ``path``."""
    from planner.registry import load_planner

    from .evaluate import evaluate, load_dataset_examples, select
    from .probe import probe

    checks = config.checks
    if not (checks.eval_data or checks.probe_data) or stage_name in read_checks(path):
        return None
    if checks.torch_threads is not None:
        import torch

        torch.set_num_threads(checks.torch_threads)
    planner = load_planner(checkpoint)
    record: dict = {"stage": stage_name, "checkpoint": str(checkpoint)}
    if checks.eval_data:
        examples = select(load_dataset_examples(checks.eval_data), checks.eval_limit)
        report = evaluate(planner, examples, checkpoint=str(checkpoint), data=checks.eval_data,
                          mode="adaptive", progress=False)
        record["evaluate"] = json.loads(report.to_json())
    if checks.probe_data and config.prompt_style == "apivot":
        examples = select(load_dataset_examples(checks.probe_data), checks.probe_limit)
        record["probe"] = json.loads(probe(planner, examples, checkpoint=str(checkpoint), progress=False).to_json())
    with path.open("a") as fh:
        fh.write(json.dumps(record) + "\n")
    log.info("stage %s checks: %s", stage_name, json.dumps({k: v for k, v in record.items() if k != "checkpoint"}))
    return record
