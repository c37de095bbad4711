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


def test_the_tokenizer_reads_the_datasets_its_section_names_and_a_prefix_follows_its_source(script, pipeline):
    names = [ds["name"] for ds in pipeline["datasets"]]
    for i, ds in enumerate(pipeline["datasets"]):
        if "first_of" in ds:
            source = pipeline["datasets"][names.index(ds["first_of"])]
            assert names.index(ds["first_of"]) < i and ds["n"] <= source["n"], ds
    assert set(pipeline["tokenizer"]["datasets"]) <= set(names)
    folders = {"a": [Path("a"), Path("a-text")], "b": [Path("b")]}
    assert script.tokenizer_folders({"tokenizer": {"datasets": ["b", "a"]}}, folders) == [
        Path("b"), Path("a"), Path("a-text")]
    with pytest.raises(SystemExit, match="c not among"):
        script.tokenizer_folders({"tokenizer": {"datasets": ["a", "c"]}}, folders)
    later = {"seed": 0, "workers": 1, "datasets": [{"name": "b", "first_of": "a", "n": 2}, {"name": "a", "n": 4}]}
    with pytest.raises(SystemExit, match="first_of 'a' is not a dataset listed before it"):
        script._datasets(later, Path("unused"), script.Timings(Path("unused") / "timings.json"))


@pytest.mark.slow  # a dozen datagen processes, about 30 s
def test_datasets_are_made_once_and_again_when_the_recipe_asks_for_other_sizes(script, tmp_path):
    """The recipe's dataset step on a pipeline of 9 examples and their first 2: every folder is written, a second
    run skips them all, and a recipe with more examples makes the source again (resumed) and what derives from it;
    the prefix's perception describes only the scenes its examples come from."""
    import json

    def pipeline(n: int) -> dict:
        return {"seed": 0, "workers": 1, "datasets": [
            {"name": "c", "suite": "containment/train", "n": n, "variants": ["restate"]},
            {"name": "c-base", "first_of": "c", "n": 2, "variants": ["text", "perception"]}]}

    timings = script.Timings(tmp_path / "timings.json")
    folders = script._datasets(pipeline(9), tmp_path, timings)
    assert folders == {"c": [tmp_path / "c"], "c-base": [tmp_path / "c-base", tmp_path / "c-base-text",
                                                          tmp_path / "c-base-perception"]}
    made = dict(timings.data)
    assert set(made) == {"datagen c", "variant c-restate", "variant c-base", "variant c-base-text",
                         "variant c-base-perception"}
    stats = lambda name: json.loads((tmp_path / name / "stats.json").read_text())  # noqa: E731
    assert stats("c")["n_examples"] == 9 and stats("c-restate")["n_examples"] == 9
    assert stats("c-base")["n_examples"] == stats("c-base-text")["n_examples"] == 2
    demos = [json.loads(line) for line in (tmp_path / "c" / "demonstrations.jsonl").read_text().splitlines()]
    assert len(demos) >= 2 and stats("c-base-perception")["n_demonstrations"] < len(demos)
    first = {json.loads(line)["image"].split("/")[1] for line in
             (tmp_path / "c-base-perception" / "examples.jsonl").read_text().splitlines()}
    assert first == {"i00000"}, "the first two examples are of the first scene"

    (tmp_path / "c-base-text" / script.RECIPE_MARK).unlink()  # interrupted between its stats and its mark
    again = script.Timings(tmp_path / "again.json")
    script._datasets(pipeline(9), tmp_path, again)
    assert set(again.data) == {"variant c-base-text"}, "nothing else made twice"

    more = script.Timings(tmp_path / "more.json")
    script._datasets(pipeline(12), tmp_path, more)
    assert set(more.data) == set(made), "the source and all that derives from it"
    assert stats("c")["n_examples"] == stats("c-restate")["n_examples"] == 12 and stats("c-base")["n_examples"] == 2
