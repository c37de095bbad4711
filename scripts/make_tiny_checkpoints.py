"""Retrain the shipped tiny checkpoints from scratch (``make tiny-checkpoints``).

    python scripts/make_tiny_checkpoints.py [--config configs/tiny/pipeline.toml]

Data flows one way, each step through the project's own CLI or API:
  1. the reference-trace datasets the config lists (python -m sim_harness datagen; the shipped recipe's are
     containment/train and sorting/train, and the first half of each, which the base learns from), with the
     variants it lists (VARIANT_OPTIONS)
  2. a tokenizer trained on every prompt (both templates) and trace of the datasets its section names, and a
     random tiny Qwen3-VL base
  3. the base's pretraining on perception answers: where objects are, what holds what, where things fit
  4. apivot-tiny (the three-stage curriculum) and text-tiny (text-only SFT), both from that base, side by side
  5. the shipped folders: checkpoints/tiny-base (the base, servable as the no-adapter text-prompt baseline),
     checkpoints/apivot-tiny and checkpoints/text-tiny (adapters + f_phi naming ../tiny-base/base)

A step whose output is complete is skipped, and every tool it calls resumes its own partial output, so an
interrupted run continues where it stopped. The wall time of each step goes to <work>/timings.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from planner.manifest import MANIFEST_NAME, Manifest, write_hashes  # noqa: E402


def _run(*args: str) -> None:
    print("+", " ".join(args), flush=True)
    subprocess.run([sys.executable, *args], cwd=ROOT, check=True)


class Timings:
    def __init__(self, path: Path):
        self.path = path
        self.data = json.loads(path.read_text()) if path.is_file() else {}

    def step(self, name: str, done: bool, action) -> None:
        if done:
            print(f"= {name}: complete, skipped", flush=True)
            return
        start = time.perf_counter()
        action()
        self.data[name] = round(time.perf_counter() - start, 1)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_text(json.dumps(self.data, indent=2) + "\n")


RECIPE_MARK = ".made_by"  # what wrote a dataset folder: its datagen command, then its source's mark; written last


def _mark(command: list[str], upstream: Path | None) -> str:
    return " ".join(command) + ("\n" + (upstream / RECIPE_MARK).read_text() if upstream else "")


def _complete_dataset(folder: Path, mark: str) -> bool:
    """Finished (datagen writes stats.json last) by this very command from this very source: a folder from a recipe
    with other sizes is made again (datagen resumes a source's finished demonstrations, so a larger n only
    simulates the new scenes), and so is everything derived from it."""
    made_by = folder / RECIPE_MARK
    return (folder / "stats.json").is_file() and made_by.is_file() and made_by.read_text() == mark


def _datagen(timings: Timings, name: str, folder: Path, command: list[str], *, upstream: Path | None = None,
             workers: str | None = None) -> None:
    """One datagen step, skipped when complete; the worker count changes nothing written, so it is not marked."""
    mark = _mark(command, upstream)
    extra = ["--workers", workers, "--no-progress"] if workers else []

    def make() -> None:
        (folder / RECIPE_MARK).unlink(missing_ok=True)
        _run("-m", "sim_harness", "datagen", *command, *extra)
        (folder / RECIPE_MARK).write_text(mark)

    timings.step(name, _complete_dataset(folder, mark), make)


def _complete_checkpoint(folder: Path) -> bool:
    return (folder / MANIFEST_NAME).is_file()  # written last by planner.tiny and by training


def tokenizer_corpus(dataset_folders: list[Path]) -> list[str]:
    """Every prompt (in its example's style, in both templates) and every trace of the datasets; a perception
    folder's questions and answers."""
    from apivot_client.models import SceneObject
    from planner.prompts import PROMPT_TEMPLATES, build_prompt

    texts = []
    for folder in dataset_folders:
        with (folder / "examples.jsonl").open() as fh:
            for line in fh:
                ex = json.loads(line)
                if ex.get("kind") == "perception":
                    texts += [ex["question"], ex["answer"]]
                    continue
                objects = [SceneObject.model_validate(o) for o in ex["objects"]]
                for template in PROMPT_TEMPLATES:
                    texts.append(build_prompt(ex["style"], goal=ex["goal"], objects=objects,
                                              constraints=ex["constraints"], n_arms=ex["n_arms"], template=template))
                texts.append(ex["trace"])
    return texts


def build_random_base(out: Path, model_config: Path, vocab_size: int, seed: int, datasets: list[Path]) -> None:
    from dataclasses import replace

    from planner.tiny import TinySpec, build_tiny_checkpoint

    spec = replace(TinySpec.load(model_config), tokenizer_vocab_size=vocab_size)
    build_tiny_checkpoint(out, spec, seed=seed, corpus=tokenizer_corpus(datasets), overwrite=True)


def _copy_into_place(build, dest: Path) -> None:
    """Build the folder under a temporary name and rename it, so a half-written checkpoint never exists."""
    tmp = dest.with_name(f".{dest.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    build(tmp)
    write_hashes(tmp)
    shutil.rmtree(dest, ignore_errors=True)
    tmp.rename(dest)


def package_base(pretrain_run: Path, dest: Path) -> None:
    """checkpoints/tiny-base: the pretrained base, servable as it is (text prompt, no adapter)."""
    pretrain = Manifest.load(pretrain_run)

    def build(tmp: Path) -> None:
        shutil.copytree(pretrain_run / pretrain.base_model, tmp / "base")
        shutil.copy2(pretrain_run / pretrain.projection_head, tmp / pretrain.projection_head)
        pretrain.model_copy(update={
            "name": "tiny-base",
            "base_model": "base",
            "notes": "Tiny Qwen3-VL base, pretrained here on perception questions about renders of containment/train "
                     "and sorting/train (make tiny-checkpoints); with no adapter and the text prompt it is the "
                     "seed's base-VLM baseline.",
        }).save(tmp)

    _copy_into_place(build, dest / "tiny-base")


def package_adapter(run: Path, name: str, dest: Path) -> None:
    """checkpoints/<name>: a run's LoRA adapter and f_phi, naming the shared base ../tiny-base/base."""
    manifest = Manifest.load(run)

    def build(tmp: Path) -> None:
        shutil.copytree(run / manifest.adapter, tmp / manifest.adapter)
        shutil.copy2(run / manifest.projection_head, tmp / manifest.projection_head)
        manifest.model_copy(update={
            "name": name,
            "base_model": "../tiny-base/base",
            "processor": None,
            "notes": f"{manifest.notes}; base: checkpoints/tiny-base (make tiny-checkpoints)",
        }).save(tmp)

    _copy_into_place(build, dest / name)


def package(runs: dict[str, Path], dest: Path) -> None:
    """The shipped layout: one base, and two adapters (plus f_phi) that name it."""
    package_base(runs["pretrain"], dest)
    package_adapter(runs["apivot"], "apivot-tiny", dest)
    package_adapter(runs["text"], "text-tiny", dest)


# Each variant a pipeline dataset may list: the datagen subcommand and options that write it from its source.
VARIANT_OPTIONS = {
    "always": ("variant", "--modality", "always"),
    "text": ("variant", "--modality", "text"),
    "perception": ("perception",),
    # The source's adaptive labels (and the text variant's traces), each step's text ending with its target's
    # listed point as the object list writes it; the shipped runs train on these, and the runtime writes the digits.
    "restate": ("variant", "--modality", "adaptive", "--restate-points"),
    "text-restate": ("variant", "--modality", "text", "--restate-points"),
}
# Not in the tokenizer's corpus: a restatement repeats the object list's `name: [u, v]`, which the prompts already
# carry, and the shipped checkpoints' tokenizer was learned without them (adding them would move its merges).
RESTATED = {"restate", "text-restate"}


def variant_folder(data: Path, name: str, variant: str) -> Path:
    """Where a dataset's variant is written (its source is data / name)."""
    return data / f"{name}-{variant}"


def run_folders(configs: dict[str, str]) -> dict[str, Path]:
    """Each training run's folder (its config's `out`), by its key in the pipeline."""
    return {key: ROOT / tomllib.loads((ROOT / config).read_text())["out"] for key, config in configs.items()}


def _datasets(cfg: dict, data: Path, timings: Timings) -> dict[str, list[Path]]:
    """Every dataset and variant of the recipe; returns, by dataset, the folders whose prompts and traces a
    tokenizer would read (the source and its variants but the restated)."""
    folders = {}
    for ds in cfg["datasets"]:
        src = data / ds["name"]
        if "first_of" in ds:  # the first n examples of another dataset, relabelled over those alone
            if ds["first_of"] not in folders:  # its record is read into this one's, so it must be made first
                raise SystemExit(f"{ds['name']}: first_of {ds['first_of']!r} is not a dataset listed before it")
            _datagen(timings, f"variant {ds['name']}", src, [
                "variant", "--src", str(data / ds["first_of"]), "--modality", "adaptive", "--n", str(ds["n"]),
                "--out", str(src)], upstream=data / ds["first_of"])
        else:
            _datagen(timings, f"datagen {ds['name']}", src, [
                "--suite", ds["suite"], "--n", str(ds["n"]), "--seed", str(ds.get("seed", cfg["seed"])),
                "--out", str(src)], workers=str(cfg["workers"]))
        folders[ds["name"]] = [src]
        for variant in ds.get("variants", []):
            out = variant_folder(data, ds["name"], variant)
            if variant not in VARIANT_OPTIONS:
                raise SystemExit(f"{ds['name']}: unknown variant {variant!r}; known: {', '.join(VARIANT_OPTIONS)}")
            command, *options = VARIANT_OPTIONS[variant]
            _datagen(timings, f"variant {out.name}", out, [command, "--src", str(src), *options, "--out", str(out)],
                     upstream=src)
            if variant not in RESTATED:
                folders[ds["name"]].append(out)
    return folders


def tokenizer_folders(cfg: dict, folders: dict[str, list[Path]]) -> list[Path]:
    """The folders of the datasets the [tokenizer] section names, in its order."""
    names = cfg["tokenizer"]["datasets"]
    unknown = [name for name in names if name not in folders]
    if unknown:
        raise SystemExit(f"[tokenizer] datasets: {', '.join(unknown)} not among the [[datasets]]")
    return [folder for name in names for folder in folders[name]]


def _train(waves: list[list[str]], configs: dict[str, str], timings: Timings) -> dict[str, Path]:
    """The training runs, wave by wave; the runs of one wave train side by side (each its own process)."""
    runs = run_folders(configs)
    for wave in waves:
        todo = [key for key in wave if not _complete_checkpoint(runs[key])]
        for key in sorted(set(wave) - set(todo)):
            print(f"= train {key}: complete, skipped", flush=True)
        if not todo:
            continue

        def train_wave(todo=todo) -> None:
            processes = []
            for key in todo:
                command = [sys.executable, "-m", "training", "curriculum", "--config", configs[key], "--no-progress"]
                print("+", " ".join(command[1:]), flush=True)
                processes.append((key, subprocess.Popen(command, cwd=ROOT)))
            failed = [key for key, process in processes if process.wait() != 0]
            if failed:
                raise SystemExit(f"training failed: {', '.join(failed)} (run the command again to resume)")

        timings.step("train " + " + ".join(todo), False, train_wave)
    return runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=ROOT / "configs" / "tiny" / "pipeline.toml")
    args = parser.parse_args()
    cfg = tomllib.loads(args.config.read_text())
    work, data, dest = ROOT / cfg["work"], ROOT / cfg["data"], ROOT / cfg["checkpoints"]
    timings = Timings(work / "timings.json")
    started = time.perf_counter()

    corpus = tokenizer_folders(cfg, _datasets(cfg, data, timings))
    random_base = work / "random"
    timings.step("tokenizer + random base", _complete_checkpoint(random_base), lambda: build_random_base(
        random_base, ROOT / cfg["tokenizer"]["model"], cfg["tokenizer"]["vocab_size"], cfg["seed"], corpus))
    training = cfg["training"]
    runs = _train(training["waves"], training["configs"], timings)
    timings.step("package", False, lambda: package(runs, dest))
    timings.data["this_invocation_s"] = round(time.perf_counter() - started, 1)
    timings.data["total_s"] = round(sum(v for k, v in timings.data.items() if k not in ("this_invocation_s", "total_s")), 1)
    timings.path.write_text(json.dumps(timings.data, indent=2) + "\n")
    print(json.dumps(timings.data), flush=True)


if __name__ == "__main__":
    main()
