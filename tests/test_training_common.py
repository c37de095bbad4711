"""Shared pieces of the training tests: a small dataset made by the real datagen CLI (one simulated containment
demonstration, its always / adaptive / text variants), tiny training configs, and a short trained curriculum run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args: str, timeout: float = 300, check: bool = True) -> subprocess.CompletedProcess:
    result = subprocess.run(
        [sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )
    if check and result.returncode != 0:
        raise AssertionError(f"{' '.join(args)} exited {result.returncode}:\n{result.stdout}\n{result.stderr}")
    return result


@pytest.fixture(scope="session")
def training_data(tmp_path_factory) -> dict[str, Path]:
    """Three examples of one expert demonstration (the start state and two mid-episode states), in every variant."""
    root = tmp_path_factory.mktemp("training-data")
    run_cli("sim_harness", "datagen", "--suite", "containment/train", "--n", "3", "--seed", "0", "--workers", "1",
            "--out", str(root / "source"), "--no-progress")
    folders = {}
    for modality in ("always", "adaptive", "text"):
        run_cli("sim_harness", "datagen", "variant", "--src", str(root / "source"), "--modality", modality,
                "--out", str(root / modality))
        folders[modality] = root / modality
    return folders


def tiny_config(base: Path, out: Path, data: dict[str, Path], **overrides):
    """The seed's curriculum on the tiny model, 2 optimizer steps of one example per stage."""
    from training.config import StageConfig, TrainConfig

    fields = dict(
        name="apivot-test",
        base_model=str(base),
        out=str(out),
        save_every=1,
        optim={"lr": 5e-3, "batch_size": 1, "grad_accum": 1, "max_steps": 2},
        stages=[
            StageConfig(name="comprehension", data=str(data["always"]), inject_targets=True),
            StageConfig(name="generation", data=str(data["always"]), lambda_vis=5.0),
            StageConfig(name="adaptive", data=str(data["adaptive"]), lambda_vis=5.0),
        ],
    )
    fields.update(overrides)
    return TrainConfig(**fields)


@pytest.fixture(scope="session")
def trained_run(tiny_checkpoint, training_data, tmp_path_factory) -> Path:
    """A finished three-stage run of the tiny model: the run folder, itself the final checkpoint."""
    from training.train import run_curriculum

    out = tmp_path_factory.mktemp("runs") / "apivot-test"
    assert run_curriculum(tiny_config(tiny_checkpoint, out, training_data), progress=False) == out
    return out
