"""The shipped recipe (configs/tiny/) is one that `make tiny-checkpoints` can run: its training configs validate,
each stage reads folders the pipeline script writes, and each wave's runs start from a run of an earlier wave (or
the random base). Checked without training anything, so a config edit that would only fail an hour into the recipe
fails here. The folder layout is the script's own (variant_folder, run_folders), not restated."""

from __future__ import annotations

import importlib.util
import tomllib
from pathlib import Path

import pytest

from training.config import TrainConfig

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "make_tiny_checkpoints.py"
PIPELINE = ROOT / "configs" / "tiny" / "pipeline.toml"


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("make_tiny_checkpoints", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def pipeline() -> dict:
    return tomllib.loads(PIPELINE.read_text())


@pytest.fixture(scope="module")
def configs(pipeline) -> dict[str, TrainConfig]:
    return {key: TrainConfig.model_validate(tomllib.loads((ROOT / path).read_text()))
            for key, path in pipeline["training"]["configs"].items()}


def test_every_stage_reads_folders_the_pipeline_writes(script, pipeline, configs):
    data = ROOT / pipeline["data"]
    made = set()
    for ds in pipeline["datasets"]:
        assert set(ds.get("variants", [])) <= set(script.VARIANT_OPTIONS), ds
        made.add(data / ds["name"])
        made |= {script.variant_folder(data, ds["name"], v) for v in ds.get("variants", [])}
    for key, config in configs.items():
        for stage in config.stages:
            folders = stage.data or config.data
            assert folders, f"{key}: stage {stage.name} has no data"
            missing = {f for f in folders if ROOT / f not in made}
            assert not missing, f"{key}: stage {stage.name} reads {missing}, which nothing writes"


def test_waves_start_from_the_random_base_or_an_earlier_wave(script, pipeline, configs):
    training = pipeline["training"]
    runs = script.run_folders(training["configs"])
    waves = training["waves"]
    assert sorted(k for wave in waves for k in wave) == sorted(configs), "every run in exactly one wave"
    available = {ROOT / pipeline["work"] / "random"}
    for wave in waves:
        for key in wave:
            assert ROOT / configs[key].base_model in available, f"{key} starts from {configs[key].base_model}"
        available |= {runs[key] for key in wave}
    # The script packages these three runs (package()): the base, and the two adapters that name it.
    assert {"pretrain", "apivot", "text"} <= set(configs)
    assert configs["apivot"].prompt_style == "apivot" and configs["text"].prompt_style == "text"
    assert configs["apivot"].base_model == configs["text"].base_model, "a fair comparison shares the base"


def test_text_tiny_and_apivot_tiny_get_the_same_passes_and_adapter(configs):
    apivot, text = configs["apivot"], configs["text"]
    passes = lambda c: sum(s.epochs or c.optim.epochs for s in c.stages if s.enabled)  # noqa: E731
    assert passes(apivot) == passes(text)
    assert apivot.lora == text.lora and apivot.optim.lr == text.optim.lr
    assert apivot.prompt_template == text.prompt_template
