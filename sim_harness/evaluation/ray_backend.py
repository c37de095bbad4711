"""Episodes as Ray tasks: one evaluation spread over the CPUs of a Ray cluster, logged by the driver exactly as the
local worker pool logs it (the same run folder, files and ``--resume``).

An episode's result depends only on (suite, index, seed, planner), so a task is a pure function of its arguments:
each builds its own PyBullet DIRECT world, and its worker process keeps one harness-side planner for all the
episodes it runs (HTTP connections are reused). Ray re-runs a task whose worker process or node died
(``max_retries``), so a lost worker costs only its unfinished episode; an exception raised by the episode itself
(the simulator broke, the endpoints are gone) is not retried and stops the run as it does locally.

``address``: ``local`` starts a Ray instance on this machine with ``workers`` CPUs (or uses the one this process
already started); anything else is handed to ``ray.init`` — ``auto`` for the cluster this machine joined with
``ray start``, or ``host:6379`` / ``ray://host:10001``. Every node must have this repository installed (the same
commit: the manifest records the driver's).
"""

from __future__ import annotations

import os
import pickle
from typing import Iterator, Optional

from .loop import EpisodeLimits, run_episode
from .planners import EpisodePlanner, PlannerConfig, make_planner
from .records import EpisodeRecord, StepRecord

# Re-runs of an episode whose worker process or node died before it returned (Ray's system failures only).
MAX_RETRIES = 3


class RayUnavailable(RuntimeError):
    """Ray is not installed or the cluster cannot be reached; the message says what to do."""


def import_ray():
    try:
        import ray
    except ImportError as exc:
        raise RayUnavailable("--ray needs Ray, an optional extra: pip install -c constraints.txt '.[ray]'") from exc
    return ray


# -- inside a Ray worker process

_planners: dict[bytes, EpisodePlanner] = {}


def _episode(kind: str, planner_config: PlannerConfig, suite: str, index: int, seed: int, limits: EpisodeLimits):
    key = pickle.dumps((kind, planner_config))  # PlannerConfig holds a dict: not hashable itself
    if key not in _planners:
        from . import endpoints

        # This process joins a run underway: an endpoint lost before it started has left the rotation, not the run.
        endpoints.JOINING_A_RUN = True
        _planners[key] = make_planner(kind, planner_config)
    return run_episode(_planners[key], suite, index, seed, limits)


# -- the driver


def connect(address: str, workers: int) -> bool:
    """Join (or start) the Ray cluster; True when this call started it (and ``disconnect`` should stop it)."""
    ray = import_ray()
    if ray.is_initialized():
        return False
    try:
        if address == "local":
            # Ray starts its workers at niceness 15, to keep its own daemons responsive; here the workers are the
            # run, and on a machine shared with other jobs (a server, training) niced workers ran 10-20x slower.
            os.environ.setdefault("RAY_worker_niceness", "0")
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, configure_logging=False)
        else:
            ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    except (ConnectionError, ValueError, RuntimeError) as exc:
        raise RayUnavailable(f"cannot reach the Ray cluster at {address!r}: {exc}") from exc
    return True


def disconnect() -> None:
    import_ray().shutdown()


def run_tasks(kind: str, planner_config: PlannerConfig, suite: str, seed: int, limits: EpisodeLimits,
              todo: list[int], in_flight_max: int, on_failure) -> Iterator[tuple[EpisodeRecord, list[StepRecord]]]:
    """Run the episodes ``todo`` as Ray tasks, at most ``in_flight_max`` at once (an interrupted driver loses only
    those), yielding each result as it arrives. ``on_failure(index, exc)`` returns the exception to raise for an
    episode that failed for good."""
    ray = import_ray()
    task = ray.remote(num_cpus=1, max_retries=MAX_RETRIES, retry_exceptions=False)(_episode)
    pending = iter(todo)
    in_flight: dict = {}

    def submit_next() -> None:
        index: Optional[int] = next(pending, None)
        if index is not None:
            in_flight[task.remote(kind, planner_config, suite, index, seed, limits)] = index

    try:
        for _ in range(in_flight_max):
            submit_next()
        while in_flight:
            done, _ = ray.wait(list(in_flight), num_returns=1)
            for ref in done:
                index = in_flight.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayTaskError as exc:
                    # The episode's own exception (EndpointUnavailable, a simulator error), without Ray's wrapping
                    # (the worker's traceback, coloured): the run stops with the message local workers give.
                    cause = exc.cause if isinstance(exc.cause, BaseException) else exc
                    raise on_failure(index, cause) from cause
                except ray.exceptions.RayError as exc:  # its worker died MAX_RETRIES + 1 times, or the node is gone
                    lost = RuntimeError(f"its Ray worker was lost {MAX_RETRIES + 1} times ({type(exc).__name__})")
                    raise on_failure(index, lost) from exc
                yield result
                submit_next()
    finally:
        for ref in in_flight:
            ray.cancel(ref, force=True)
