"""States a planner reached in the closed loop, labelled by the expert (DAgger: Ross et al., 2011).

A reference dataset shows the planner only the states the expert's own plans pass through. Once the planner acts,
its places land a little elsewhere than the expert's, and the next request is a state no example showed; its
mistakes compound. ``datagen relabel`` reads an evaluation run folder (``sim_harness eval``), rebuilds every state
its planner reached by replaying the actions that executed, and asks the expert (places widened, as ``datagen``)
what to do from there. Each such state becomes one demonstration record: its plan is the planner's executed actions
followed by the expert's, its one example start is where the planner's actions end, and ``instance`` names the
suite instance (``index`` numbers the record in the folder). The folder is a dataset like any other: ``datagen
variant`` writes its restated or text variants, and a training stage lists it beside the source dataset.

    python -m sim_harness datagen relabel --run runs/eval/containment-train --source data/containment \
        --out data/relabel/containment

Only states after at least one executed action are taken: the instance's start is the source dataset's own
example; with ``--source DATASET`` (the set the planner trained on) so are the states its demonstrations show (the
planner did what the expert did up to there). Resuming is the same call again (records are appended in task order,
as ``datagen`` appends them).
"""

from __future__ import annotations

import json
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

from tqdm import tqdm

from sim_harness.evaluation.runner import git_state

from .dataset import (
    DATAGEN_JSON,
    EXAMPLES,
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
from .demonstrate import canonical, replay
from .records import DemonstrationRecord, SkippedRecord


@dataclass(frozen=True)
class RelabelTask:
    """One reached state: the instance, and the actions that executed from its start to get there."""

    index: int  # the record's number in the folder
    suite: str
    instance: int
    seed: int
    executed: tuple[str, ...]
    image_size: int
    out: str


def reached_states(run: Path, *, image_size: int, out: Path, source: Optional[Path] = None,
                   episodes: Optional[int] = None) -> list[RelabelTask]:
    """Every state the run's planner reached after one or more executed actions, episode by episode in index order
    (a failed action leaves the state as it was, so it adds none); a solved episode's last state is left out, and
    so is a state ``source`` (a dataset of the same suite and seed) already shows: one its expert's plan reaches
    with the same actions. ``episodes``: only those of the first that many instance indices."""
    from sim_harness.evaluation.runlog import RunFolderError, read_episodes, read_steps

    if not (run / "episodes.jsonl").is_file():
        raise DatasetError(f"{run}: not a readable evaluation run folder (no episodes.jsonl)")
    try:
        finished, steps = read_episodes(run), read_steps(run)
    except (OSError, ValueError, RunFolderError) as exc:
        raise DatasetError(f"{run}: not a readable evaluation run folder ({exc})") from exc
    if not finished:
        raise DatasetError(f"{run}: the run has no finished episode")
    executed: dict[str, list[tuple[int, str]]] = {}
    for step in steps:
        if step.executed_action is not None and step.result is not None and step.result.ok:
            executed.setdefault(step.episode_id, []).append((step.step, step.executed_action))
    shown = _demonstrated_prefixes(source, finished[0]) if source is not None else set()
    tasks: list[RelabelTask] = []
    for episode in sorted(finished, key=lambda e: e.index):
        if episodes is not None and episode.index >= episodes:
            continue
        actions = [a for _, a in sorted(executed.get(episode.episode_id, []))]
        last = len(actions) - 1 if episode.success else len(actions)
        for k in range(1, last + 1):
            if (episode.index, tuple(actions[:k])) in shown:
                continue
            tasks.append(RelabelTask(len(tasks), episode.suite, episode.index, episode.seed, tuple(actions[:k]),
                                     image_size, str(out)))
    return tasks


def _demonstrated_prefixes(source: Path, episode) -> set[tuple[int, tuple[str, ...]]]:
    """(instance, actions) of every example start in ``source``: the states its demonstrations already show."""
    from .dataset import read_demonstrations

    settings = read_settings(source)
    if (settings["suite"], settings["seed"]) != (episode.suite, episode.seed):
        raise DatasetError(f"{source} holds {settings['suite']} seed {settings['seed']}, the run "
                           f"{episode.suite} seed {episode.seed}; give the dataset of the run's suite and seed")
    return {(d.index if d.instance is None else d.instance, tuple(d.plan[:t]))
            for d in read_demonstrations(source) if isinstance(d, DemonstrationRecord) for t in d.starts}


def relabel_state(task: RelabelTask) -> str:
    """The demonstration line (JSON) of one reached state: the executed actions, then the expert's widened plan
    from there, replayed from the instance's start; or why it was skipped. Runs in a worker process."""
    from apivot_client.models import InvalidAction
    from planner.grammar import parse_action_line
    from sim_harness.env import KitchenEnv
    from sim_harness.expert import ExpertPlanner
    from sim_harness.suites import SuiteError, make_instance

    from .clearance import widened_plan

    def skipped(reason: str) -> str:
        return SkippedRecord(index=task.index, suite=task.suite, seed=task.seed, reason=reason[:500]).model_dump_json()

    try:
        instance = make_instance(task.suite, task.instance, task.seed)
    except SuiteError as exc:
        return skipped(f"suite: {exc}")
    with KitchenEnv(instance, image_size=task.image_size) as env:
        prefix = []
        for line in task.executed:
            action = parse_action_line(line, list(env.names))
            if isinstance(action, InvalidAction):
                return skipped(f"executed: {line} does not parse here ({action.reason})")
            result = env.step(action)
            if not result.ok:
                return skipped(f"executed: {line} does not replay here ({result.reason})")
            prefix.append(canonical(action))
        if env.success():
            return skipped("solved: the planner had reached the goal")
        try:
            rest = [canonical(a) for a in widened_plan(env, ExpertPlanner())]
        except Exception as exc:  # the expert failing on one state is counted, not fatal to the whole run
            return skipped(f"expert: {exc!r}")
    with KitchenEnv(instance, image_size=task.image_size) as env:  # the record replays from the start, as it is read
        line = replay(env, instance, prefix + rest, starts=[len(prefix)], out=Path(task.out), index=task.index)
    return line.model_dump_json()


def relabel(run: Path, out: Path, *, source: Optional[Path] = None, episodes: Optional[int] = None, workers: int = 2,
            image_size: int = 448, progress: bool = True, variant: Optional[VariantConfig] = None) -> dict[str, Any]:
    """Relabel every state ``run`` reached (but those ``source`` shows) into the dataset folder ``out`` (resumed
    when it exists), then write its ``variant`` (adaptive 0.75 by default, as ``datagen``)."""
    run, out = Path(run), Path(out)
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    tasks = reached_states(run, image_size=image_size, out=out, source=source, episodes=episodes)
    if not tasks:
        raise DatasetError(f"{run}: its planner executed no action, so it reached no state to relabel")
    suite = tasks[0].suite
    identity = {"suite": suite, "seed": tasks[0].seed, "image_size": image_size, "mid_episode": False,
                "relabelled_run": str(run), "left_out_as_shown_by": None if source is None else str(source),
                "episodes": episodes, "reached_states": len(tasks)}
    make_folder(out)
    if (out / DATAGEN_JSON).exists():
        settings = read_settings(out)
        differ = [k for k, v in identity.items() if settings.get(k) != v]
        if differ:
            raise DatasetError(f"{out} was written from another run or with other settings ({', '.join(differ)} "
                               "differ); use a new folder")
    for name in (STATS, EXAMPLES):
        (out / name).unlink(missing_ok=True)
    log = DemonstrationLog(out)
    # n: the examples written so far; the folder is finished once stats.json exists (written last).
    write_atomic(out / DATAGEN_JSON, json.dumps({**identity, "n": log.n_examples(), "created_with": git_state()},
                                                indent=2) + "\n")
    todo = tasks[log.next_index:]
    bar = tqdm(total=len(tasks), initial=len(tasks) - len(todo), unit="state", disable=not progress,
               desc=f"relabel {suite}")
    pool = None if workers == 1 else ProcessPoolExecutor(max_workers=workers,
                                                         mp_context=multiprocessing.get_context("spawn"))
    try:
        for raw in (pool.map(relabel_state, todo) if pool else map(relabel_state, todo)):
            log.append(LINE.validate_json(raw))  # in task order, so a resumed run continues at log.next_index
            bar.update(1)
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    n = sum(len(d.starts) for d in log.demonstrations())
    if n == 0:
        raise DatasetError(f"none of the {len(tasks)} reached states could be relabelled; "
                           f"see {out}/demonstrations.jsonl")
    write_atomic(out / DATAGEN_JSON, json.dumps({**identity, "n": n, "created_with": git_state()}, indent=2) + "\n")
    return write_variant(out, out, variant or VariantConfig(), n=n)


__all__ = ["RelabelTask", "reached_states", "relabel", "relabel_state"]
