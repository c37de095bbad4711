"""The shipped recipe (configs/tiny/) is one that `make tiny-checkpoints` can run: its pipeline names datasets and
variants the script writes, its training configs validate, each stage reads folders the pipeline makes, and each
wave's runs start from a run of an earlier wave (or the random base). Checked without training anything, so a config
edit that would only fail an hour into the recipe fails here."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from training.config import TrainConfig

ROOT = Path(__file__).resolve().parent.parent
PIPELINE = ROOT / "configs" / "tiny" / "pipeline.toml"
VARIANTS = {"always", "text", "perception", "adaptive"}


@pytest.fixture(scope="module")
def pipeline() -> dict:
    return tomllib.loads(PIPELINE.read_text())


def dataset_folders(cfg: dict) -> set[str]:
    """What scripts/make_tiny_checkpoints.py writes under `data`: each source, and <name>-<variant> per variant."""
    folders = set()
    for ds in cfg["datasets"]:
        assert set(ds.get("variants", [])) <= VARIANTS, ds
        folders.add(f"{cfg['data']}/{ds['name']}")
        folders |= {f"{cfg['data']}/{ds['name']}-{v}" for v in ds.get("variants", [])}
    return folders


def test_every_stage_reads_folders_the_pipeline_writes(pipeline):
    made = dataset_folders(pipeline)
    for key, path in pipeline["training"]["configs"].items():
        config = TrainConfig.model_validate(tomllib.loads((ROOT / path).read_text()))
        for stage in config.stages:
            data = stage.data or config.data
            assert data, f"{key}: stage {stage.name} has no data"
            assert set(data) <= made, f"{key}: stage {stage.name} reads {set(data) - made}, which nothing writes"


def test_waves_start_from_the_random_base_or_an_earlier_wave(pipeline):
    training = pipeline["training"]
    configs = {k: TrainConfig.model_validate(tomllib.loads((ROOT / p).read_text())) for k, p in training["configs"].items()}
    waves = training["waves"]
    assert sorted(k for wave in waves for k in wave) == sorted(configs), "every run in exactly one wave"
    available = {f"{pipeline['work']}/random"}
    for wave in waves:
        for key in wave:
            assert configs[key].base_model in available, f"{key} starts from {configs[key].base_model}"
        available |= {configs[key].out for key in wave}
    # The script packages these three runs (package()): the base, and the two adapters that name it.
    assert {"pretrain", "apivot", "text"} <= set(configs)
    assert configs["apivot"].prompt_style == "apivot" and configs["text"].prompt_style == "text"
    assert configs["apivot"].base_model == configs["text"].base_model, "a fair comparison shares the base"


def test_text_tiny_and_apivot_tiny_get_the_same_passes_and_adapter(pipeline):
    training = pipeline["training"]
    apivot, text = (TrainConfig.model_validate(tomllib.loads((ROOT / training["configs"][k]).read_text()))
                    for k in ("apivot", "text"))
    passes = lambda c: sum(s.epochs or c.optim.epochs for s in c.stages if s.enabled)  # noqa: E731
    assert passes(apivot) == passes(text)
    assert apivot.lora == text.lora and apivot.optim.lr == text.optim.lr
    assert apivot.prompt_template == text.prompt_template
