"""Resumable training state of a stage: ``run/stages/<i>-<name>.resume/step-<n>/``.

It holds what the stage changes and nothing of the frozen base: the trainable weights (LoRA, token rows, f_phi — or
every language-model weight of a full fine-tune), the optimizer and the scheduler. A state is written under a temp
name and renamed, so ``step-<n>`` always is complete; only the newest is kept.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Optional

import torch
from safetensors.torch import load_file, save_file

STEP_PREFIX = "step-"


def _trainable(named_parameters) -> dict[str, torch.nn.Parameter]:
    return {name: p for name, p in named_parameters if p.requires_grad}


def latest_state(state_dir: Path) -> Optional[Path]:
    if not state_dir.is_dir():
        return None
    states = sorted(p for p in state_dir.iterdir() if p.is_dir() and p.name.startswith(STEP_PREFIX))
    return states[-1] if states else None


def save_state(state_dir: Path, step: int, named_parameters, optimizer, scheduler, progress: dict) -> Path:
    state_dir.mkdir(parents=True, exist_ok=True)
    final = state_dir / f"{STEP_PREFIX}{step:07d}"
    tmp = state_dir / f".{final.name}.tmp{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    weights = {n: p.detach().cpu().contiguous() for n, p in _trainable(named_parameters).items()}
    save_file(weights, str(tmp / "trainable.safetensors"))
    torch.save({"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict()}, tmp / "optimizer.pt")
    (tmp / "progress.json").write_text(json.dumps({**progress, "step": step}, indent=2) + "\n")
    shutil.rmtree(final, ignore_errors=True)
    tmp.rename(final)
    for older in state_dir.iterdir():
        if older != final and older.name.startswith(STEP_PREFIX):
            shutil.rmtree(older, ignore_errors=True)
    return final


def load_state(path: Path, named_parameters, optimizer, scheduler) -> dict:
    """Put a saved state back; returns its progress record (``step`` and what the run was started with)."""
    params = _trainable(named_parameters)
    weights = load_file(str(path / "trainable.safetensors"))
    if set(weights) != set(params):
        missing, extra = sorted(set(params) - set(weights)), sorted(set(weights) - set(params))
        raise ValueError(f"{path}: saved weights do not match the model (missing {missing[:3]}, unexpected {extra[:3]})")
    with torch.no_grad():
        for name, p in params.items():
            p.copy_(weights[name].to(p.device, p.dtype))
    saved = torch.load(path / "optimizer.pt", map_location="cpu", weights_only=False)
    optimizer.load_state_dict(saved["optimizer"])
    scheduler.load_state_dict(saved["scheduler"])
    return json.loads((path / "progress.json").read_text())
