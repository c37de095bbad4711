"""Training metrics: one JSON object per optimizer step in ``run/metrics.jsonl``, and TensorBoard when installed.

A resumed stage first drops the lines it is about to write again (the steps after its last save), so the file holds
each step once.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Optional

COMPONENTS = ("ce_plan", "ce_trace", "l_vis")


def read_metrics(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            break  # a line an interruption cut short is always the last one
    return records


class MetricsLog:
    def __init__(self, path: Path, tensorboard_dir: Optional[Path] = None):
        self.path = path
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tensorboard = None
        if tensorboard_dir is not None:
            try:
                from torch.utils.tensorboard import SummaryWriter  # needs the optional tensorboard package
            except ImportError:
                pass
            else:
                self.tensorboard = SummaryWriter(str(tensorboard_dir))

    def rewind(self, stage: str, keep_through_step: int) -> None:
        """Forget the stage's steps after ``keep_through_step`` (0: all of them), through a temp file."""
        records = read_metrics(self.path)
        kept = [r for r in records if not (r.get("stage") == stage and r.get("step", 0) > keep_through_step)]
        tmp = self.path.with_name(f".{self.path.name}.tmp{os.getpid()}")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in kept))
        os.replace(tmp, self.path)

    def write(self, record: dict) -> None:
        with open(self.path, "a") as fh:
            fh.write(json.dumps(record) + "\n")
        if self.tensorboard is not None:
            for key, value in record.items():
                if isinstance(value, (int, float)) and key not in ("step", "stage_index", "time"):
                    self.tensorboard.add_scalar(f"{record['stage']}/{key}", value, record["step"])

    def close(self) -> None:
        if self.tensorboard is not None:
            self.tensorboard.close()


def stage_summary(records: list[dict], stage: str) -> Optional[dict]:
    """The loss components at the stage's first and last logged step."""
    steps = [r for r in records if r.get("stage") == stage]
    if not steps:
        return None
    first, last = steps[0], steps[-1]
    return {
        "stage": stage,
        "steps": last["step"],
        "start": {k: first[k] for k in ("loss", *COMPONENTS)},
        "end": {k: last[k] for k in ("loss", *COMPONENTS)},
    }
