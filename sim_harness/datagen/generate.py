"""Generating a dataset: demonstrations simulated by a pool of workers, appended in instance order (so the folder
is a deterministic function of its settings, whatever the worker count), then the default variant written.

Resuming is the same call again: finished demonstrations are kept, the next instance index continues, and the
derived files (examples.jsonl, stats.json) are removed first, so an interrupted run never looks finished.
"""

from __future__ import annotations

import json
import multiprocessing
import shutil
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

from tqdm import tqdm

from sim_harness.evaluation.runner import git_state

from .dataset import (
    DATAGEN_JSON,
    EXAMPLES,
    IMAGES,
    LINE,
    STATS,
    DatasetError,
    DemonstrationLog,
    VariantConfig,
    make_folder,
    read_settings,
    write_atomic,
    write_variant,
)
from .demonstrate import DemonstrationTask, demonstrate
from .records import DemonstrationRecord


@dataclass(frozen=True)
class GenerationConfig:
    suite: str
    n: int = 2000  # examples (a demonstration gives one per start state)
    seed: int = 0
    workers: int = 2
    image_size: int = 448
    mid_episode: bool = True  # examples from every intermediate state, not only the initial one
    widen: bool = True  # reference place points with room to spare (datagen/clearance.py), not the expert's own

    def __post_init__(self) -> None:
        if self.n < 1:
            raise ValueError(f"n must be at least 1, got {self.n}")
        if self.workers < 1:
            raise ValueError(f"workers must be at least 1, got {self.workers}")
        if not 32 <= self.image_size <= 2048:
            raise ValueError(f"image_size must be in [32, 2048], got {self.image_size}")

    def identity(self) -> dict[str, Any]:
        """The settings a resumed run must share with the folder it continues (n and workers may change)."""
        return {"suite": self.suite, "seed": self.seed, "image_size": self.image_size, "mid_episode": self.mid_episode,
                "widen": self.widen}


def _check_suite(suite: str) -> None:
    from sim_harness.suites import SUITES

    if suite not in SUITES:
        raise DatasetError(f"unknown suite {suite!r}; known: {', '.join(sorted(SUITES))}")


def _open_folder(config: GenerationConfig, out: Path) -> None:
    make_folder(out)
    created_with = None
    if (out / DATAGEN_JSON).exists():
        settings = read_settings(out)
        created_with = settings.get("created_with")
        if "source" in settings:
            raise DatasetError(f"{out} is a variant of {settings['source']}; generate into its source or a new folder")
        differ = {k: (settings.get(k), v) for k, v in config.identity().items() if settings.get(k) != v}
        if differ:
            what = ", ".join(f"{k}: folder has {old!r}, asked {new!r}" for k, (old, new) in differ.items())
            raise DatasetError(f"{out} was generated with other settings ({what}); use a new folder")
    for name in (STATS, EXAMPLES):
        (out / name).unlink(missing_ok=True)
    settings = {**config.identity(), "n": config.n, "created_with": created_with or git_state()}
    write_atomic(out / DATAGEN_JSON, json.dumps(settings, indent=2) + "\n")


def _remove_orphan_images(out: Path, next_index: int) -> None:
    """Images of demonstrations that were in flight when a run stopped (never referenced by any line)."""
    for folder in (out / IMAGES).glob("i*"):
        if folder.is_dir() and folder.name[1:].isdigit() and int(folder.name[1:]) >= next_index:
            shutil.rmtree(folder)


def generate(
    config: GenerationConfig, out: Path, variant: Optional[VariantConfig] = None, *, progress: bool = True
) -> dict[str, Any]:
    """Simulate until the folder holds ``config.n`` examples, then write ``variant`` (adaptive 0.75 by default)."""
    out = Path(out)
    _check_suite(config.suite)
    _open_folder(config, out)
    log = DemonstrationLog(out)
    _remove_orphan_images(out, log.next_index)
    bar = tqdm(total=config.n, initial=min(log.n_examples(), config.n), unit="ex", disable=not progress,
               desc=f"datagen {config.suite}")
    try:
        _simulate(config, out, log, bar)
    finally:
        bar.close()
        _remove_orphan_images(out, log.next_index)
    return write_variant(out, out, variant or VariantConfig(), n=config.n)


def _task(config: GenerationConfig, out: Path, index: int) -> DemonstrationTask:
    return DemonstrationTask(config.suite, index, config.seed, config.image_size, config.mid_episode, str(out),
                             config.widen)


def _simulate(config: GenerationConfig, out: Path, log: DemonstrationLog, bar: tqdm) -> None:
    done = log.n_examples()

    def take(raw: str) -> None:
        nonlocal done
        line = LINE.validate_json(raw)
        log.append(line)
        if isinstance(line, DemonstrationRecord):
            bar.update(min(len(line.starts), config.n - done))
            done += len(line.starts)

    if config.workers == 1:
        while done < config.n:
            take(demonstrate(_task(config, out, log.next_index)))
        return
    pool = ProcessPoolExecutor(max_workers=config.workers, mp_context=multiprocessing.get_context("spawn"))
    pending: dict[int, Future] = {}
    submitted = log.next_index
    try:
        while done < config.n:
            demos = log.demonstrations()
            per_demo = sum(len(d.starts) for d in demos) / len(demos) if demos else 4.0
            # Keep every worker busy, but stop short of instances the set will not need.
            while len(pending) < 2 * config.workers and done + len(pending) * per_demo < config.n:
                pending[submitted] = pool.submit(demonstrate, _task(config, out, submitted))
                submitted += 1
            take(pending.pop(log.next_index).result())
    finally:
        for future in pending.values():
            future.cancel()
        pool.shutdown(wait=True, cancel_futures=True)
