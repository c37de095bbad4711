"""A whole evaluation run: N episodes of one suite with one planner, in a pool of worker processes (or as tasks on
a Ray cluster, ray_backend.py), logged to a resumable run folder with a live progress bar.

Each worker process owns its own planner and builds a fresh PyBullet DIRECT env per episode, and an episode's
result depends only on (suite, index, seed, planner), so results are the same whatever the worker count. Only the
main process writes the run folder.
"""

from __future__ import annotations

import multiprocessing
import subprocess
import sys
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Optional

from tqdm import tqdm

from .loop import EpisodeLimits, run_episode, split_suite
from .planners import EndpointUnavailable, EpisodePlanner, PlannerConfig, make_planner
from .records import EpisodeRecord, Manifest, StepRecord
from .runlog import RunFolder, now_iso
from .stats import summarize

# Config entries that decide an episode's result; a run folder is resumed only when they are unchanged.
RESULT_KEYS = (
    "suite",
    "seed",
    "harness_planner",
    "planner_identity",
    "mode",
    "max_new_tokens",
    "temperature",
    "max_steps",
    "episode_timeout_s",
    "image_size",
    "options",
)


class EvalError(Exception):
    """A run that cannot start as configured; the message says what to change."""


@dataclass(frozen=True)
class EvalConfig:
    suite: str
    episodes: int
    out: Path
    seed: int = 0
    workers: int = 1
    resume: bool = False
    harness_planner: str = "endpoint"
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    limits: EpisodeLimits = field(default_factory=EpisodeLimits)
    label: Optional[str] = None
    progress: bool = True
    ray: Optional[str] = None  # a Ray cluster to run the episodes on ('local', 'auto', an address); None: local workers


def git_state() -> dict:
    """The commit of the code that ran (and whether the work tree differed from it)."""
    repo = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=repo, capture_output=True, text=True, timeout=30, check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit, "dirty": bool(dirty)}


def _check_suite(suite: str) -> None:
    from sim_harness.suites import SUITES

    if suite not in SUITES:
        raise EvalError(f"unknown suite {suite!r}; known: {', '.join(sorted(SUITES))}")


def _manifest(config: EvalConfig, planner: EpisodePlanner) -> Manifest:
    stamp = now_iso()
    family, split = split_suite(config.suite)
    return Manifest(
        kind=config.harness_planner,
        label=config.label or planner.label(),
        config={
            "suite": config.suite,
            "family": family,
            "split": split,
            "episodes": config.episodes,
            "seed": config.seed,
            "workers": config.workers,
            "ray": config.ray,
            "harness_planner": config.harness_planner,
            "planner_identity": planner.identity(),
            "endpoints": list(config.planner.endpoints),
            "planner": config.planner.planner,
            "mode": config.planner.mode,
            "max_new_tokens": config.planner.max_new_tokens,
            "temperature": config.planner.temperature,
            "request_timeout_s": config.planner.request_timeout_s,
            "endpoint_timeout_s": config.planner.endpoint_timeout_s,
            "options": dict(config.planner.options),
            **asdict(config.limits),
        },
        git=git_state(),
        planner_info=planner.describe(),
        created=stamp,
        updated=stamp,
    )


def run_summary(manifest: Manifest, episodes: list[EpisodeRecord], planned: int) -> dict:
    """summary.json: the figures of the finished episodes and whether the run is complete."""
    done = {e.index for e in episodes}
    return {
        "label": manifest.label,
        "kind": manifest.kind,
        "suite": manifest.config["suite"],
        "family": manifest.config["family"],
        "split": manifest.config["split"],
        "episodes_planned": planned,
        "complete": all(i in done for i in range(planned)),
        **summarize(sorted(episodes, key=lambda e: e.index)),
    }


def run_eval(config: EvalConfig, on_episode: Optional[Callable[[EpisodeRecord], None]] = None) -> dict:
    """Run (or resume) an evaluation; returns its summary. Interrupting it loses only the episodes in flight.

    `on_episode` is called with each episode once it is logged (a live view, or a test's hook)."""
    if config.episodes < 1:
        raise EvalError(f"--episodes must be >= 1, got {config.episodes}")
    if config.workers < 1:
        raise EvalError(f"--workers must be >= 1, got {config.workers}")
    _check_suite(config.suite)
    planner = make_planner(config.harness_planner, config.planner)
    ray_started = False
    try:
        ray_started = _connect_ray(config)  # before the run folder is made: an unreachable cluster leaves none
        manifest = _manifest(config, planner)
        run = RunFolder(config.out)
        with run:
            finished = run.open(manifest, resume=config.resume, result_keys=RESULT_KEYS)
            todo = [i for i in range(config.episodes) if i not in finished]
            episodes = list(finished.values())
            bar = tqdm(
                total=config.episodes,
                initial=config.episodes - len(todo),
                desc=f"{manifest.label} {config.suite}",
                unit="ep",
                disable=not config.progress,
                file=sys.stderr,
            )
            try:
                for record, steps in _results(planner, config, todo):
                    run.append(record, steps)
                    episodes.append(record)
                    run.write_summary(run_summary(manifest, episodes, config.episodes))
                    bar.update(1)
                    bar.set_postfix(success=f"{sum(e.success for e in episodes)}/{len(episodes)}")
                    if on_episode is not None:
                        on_episode(record)
            finally:
                bar.close()
                summary = run_summary(manifest, episodes, config.episodes)
                run.write_summary(summary)
                run.update_manifest(manifest)
        return summary
    finally:
        planner.close()
        if ray_started:
            from . import ray_backend

            ray_backend.disconnect()


def _connect_ray(config: EvalConfig) -> bool:
    """Join the run's Ray cluster, if it has one; True when this run started it (and stops it at the end)."""
    if config.ray is None:
        return False
    from . import ray_backend

    try:
        return ray_backend.connect(config.ray, config.workers)
    except ray_backend.RayUnavailable as exc:
        raise EvalError(str(exc)) from exc


def _harness_failure(config: EvalConfig, index: int, exc: BaseException) -> EvalError:
    if isinstance(exc, EndpointUnavailable):
        return EvalError(f"stopped at episode {index} of {config.suite}: {exc}; the finished episodes are kept in "
                         f"{config.out}: run the same command with --resume once the endpoint answers again")
    # The simulator or the expert broke, not the planner: stop rather than count it as a planner's failure.
    return EvalError(
        f"episode {index} of {config.suite} (seed {config.seed}) failed inside the harness: {exc!r}; "
        f"the finished episodes are kept in {config.out}"
    )


def _results(planner: EpisodePlanner, config: EvalConfig,
             todo: list[int]) -> Iterator[tuple[EpisodeRecord, list[StepRecord]]]:
    if config.ray is not None:
        yield from _run_ray(config, todo)
    elif config.workers == 1 or len(todo) <= 1:
        yield from _run_inline(planner, config, todo)
    else:
        yield from _run_pool(config, todo)


def _run_inline(
    planner: EpisodePlanner, config: EvalConfig, todo: list[int]
) -> Iterator[tuple[EpisodeRecord, list[StepRecord]]]:
    for index in todo:
        try:
            result = run_episode(planner, config.suite, index, config.seed, config.limits)
        except Exception as exc:
            raise _harness_failure(config, index, exc) from exc
        yield result


def _run_ray(config: EvalConfig, todo: list[int]) -> Iterator[tuple[EpisodeRecord, list[StepRecord]]]:
    from . import ray_backend

    yield from ray_backend.run_tasks(
        config.harness_planner, config.planner, config.suite, config.seed, config.limits, todo,
        in_flight_max=config.workers, on_failure=lambda index, exc: _harness_failure(config, index, exc),
    )


# -- worker processes

_worker_planner: Optional[EpisodePlanner] = None


def _init_worker(kind: str, planner_config: PlannerConfig) -> None:
    global _worker_planner
    _worker_planner = make_planner(kind, planner_config)


def _worker_episode(suite: str, index: int, seed: int, limits: EpisodeLimits):
    assert _worker_planner is not None
    return run_episode(_worker_planner, suite, index, seed, limits)


def _run_pool(config: EvalConfig, todo: list[int]) -> Iterator[tuple[EpisodeRecord, list[StepRecord]]]:
    # spawn, not fork: a forked child would inherit the parent's HTTP connections and any simulator state.
    context = multiprocessing.get_context("spawn")
    workers = min(config.workers, len(todo))
    with ProcessPoolExecutor(
        max_workers=workers,
        mp_context=context,
        initializer=_init_worker,
        initargs=(config.harness_planner, config.planner),
    ) as pool:
        pending = iter(todo)
        in_flight: dict = {}

        def submit_next() -> None:
            index = next(pending, None)
            if index is not None:
                in_flight[pool.submit(_worker_episode, config.suite, index, config.seed, config.limits)] = index

        try:
            # Keep only `workers` episodes in flight, so an interruption loses at most that many.
            for _ in range(workers):
                submit_next()
            while in_flight:
                done, _ = wait(in_flight, return_when=FIRST_COMPLETED)
                for future in done:
                    index = in_flight.pop(future)
                    try:
                        result = future.result()
                    except Exception as exc:
                        raise _harness_failure(config, index, exc) from exc
                    yield result
                    submit_next()
        finally:
            for future in in_flight:
                future.cancel()
            pool.shutdown(wait=True, cancel_futures=True)
