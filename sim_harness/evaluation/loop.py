"""One closed-loop episode, receding horizon as in the seed (§3, appendix C.1).

Observe, ask the planner, execute only the first returned action, re-observe, and repeat until the task's success
predicate holds (read from the simulator, never from the planner), the step limit is reached, or the episode's
wall-time limit passes. A call that yields no executable action is a failed step with its reason, not a crash.

The episode succeeds only if its goal also survives settling (``KitchenEnv.settled_success``: ~1 s of simulation
under gravity); one whose goal falls apart ends as ``unsettled``. A planner that promises the same answer to the
same request (``EpisodePlanner.request_key``) and is about to be sent a request it already answered in this
episode with a failed step would fail the same way again, so the episode ends there as ``repeated_failure``.
The step limit (2 x the expert's plan length + 4) is this project's choice; the seed states none.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Optional

from .planners import Episode, EpisodePlanner, PlannerReply
from .records import EpisodeRecord, StepRecord, StepResultRecord
from .stats import place_outcomes


@dataclass(frozen=True)
class EpisodeLimits:
    max_steps: Optional[int] = None  # None: 2 x the expert's plan length + 4 (the project's choice, not the seed's)
    episode_timeout_s: float = 1800.0
    image_size: int = 448


def default_max_steps(expert_plan_length: int) -> int:
    return 2 * expert_plan_length + 4


def episode_id(suite: str, index: int, seed: int) -> str:
    return f"{suite}/{index:05d}-s{seed}"


def planner_seed(seed: int, index: int) -> int:
    """The base of an episode's planner seeds: a function of (run seed, index) only, never of the worker."""
    return seed * 100_003 + index


def split_suite(suite: str) -> tuple[str, str]:
    family, _, split = suite.partition("/")
    return family, split


def reference_plan(instance, env) -> list:
    """The expert's plan from the episode's initial state (its length sets the default step limit). Suite
    instances carry it, since drawing one runs the expert; other instances are planned here."""
    if instance.reference_plan:
        return list(instance.reference_plan)
    from sim_harness.expert import ExpertPlanner

    return list(ExpertPlanner().plan(env))


def run_episode(
    planner: EpisodePlanner, suite: str, index: int, seed: int, limits: EpisodeLimits
) -> tuple[EpisodeRecord, list[StepRecord]]:
    """Run episode `index` of `suite` under run seed `seed` with `planner`; the records to log."""
    from sim_harness.suites import make_instance

    return run_instance(planner, make_instance(suite, index, seed), limits)


def run_instance(planner: EpisodePlanner, instance, limits: EpisodeLimits) -> tuple[EpisodeRecord, list[StepRecord]]:
    """One episode on a given task instance (a suite's, or one built by hand)."""
    from sim_harness.env import KitchenEnv

    suite, index, seed = instance.suite, instance.index, instance.seed
    env = KitchenEnv(instance, image_size=limits.image_size)
    started = time.monotonic()  # the episode's clock: drawing the instance is not the planner's time
    try:
        reference = reference_plan(instance, env)
        reference_length = len(reference)
        max_steps = limits.max_steps if limits.max_steps is not None else default_max_steps(reference_length)
        episode = Episode(
            index=index,
            episode_id=episode_id(suite, index, seed),
            suite=suite,
            planner_seed=planner_seed(seed, index),
            instance=instance,
            env=env,
            reference_plan=reference,
        )
        planner.start_episode(episode)
        steps, failure_reason = _run_steps(planner, episode, env, max_steps, limits.episode_timeout_s, started)
        settle_failure = None
        if failure_reason is None:
            settled, settle_failure = env.settled_success()
            failure_reason = None if settled else "unsettled"
        success = failure_reason is None
    finally:
        env.close()

    family, split = split_suite(suite)
    responses = [s for s in steps if s.response_id is not None]
    failures = [s.failure for s in steps if s.failure]
    record = EpisodeRecord(
        index=index,
        episode_id=episode.episode_id,
        suite=suite,
        family=family,
        split=split,
        seed=seed,
        planner_seed=episode.planner_seed,
        success=success,
        steps=len(steps),
        planner_calls=len(steps),
        failed_steps=len(failures),
        invalid_responses=sum(1 for s in steps if s.response_id is not None and not s.returned_actions),
        failure_reason=None if success else (failure_reason or "max_steps"),
        last_failure=settle_failure or (failures[-1] if failures else None),
        max_steps=max_steps,
        expert_plan_length=reference_length,
        completion_tokens=sum(s.usage.completion_tokens for s in responses),
        reasoning_tokens=sum(s.usage.reasoning_tokens for s in responses),
        visual_thought_tokens=sum(s.usage.visual_thought_tokens for s in responses),
        visual_thoughts=sum(s.usage.visual_thoughts for s in responses),
        trace_steps=sum(len(s.trace_steps) for s in responses),
        trace_steps_with_visual_thought=sum(sum(t.visual_thought for t in s.trace_steps) for s in responses),
        server_errors=sum(s.server_errors for s in steps),
        planner_ms=sum(s.latency_ms for s in steps),
        wall_s=time.monotonic() - started,
        occupancy_ratio=instance.occupancy_ratio,
        n_prerequisites=instance.n_prerequisites,
        sorting_regime=instance.sorting_regime,
        n_arms=instance.n_arms,
        n_goal_objects=len(instance.goal.objects),
        places=place_outcomes(steps),
    )
    return record, steps


def _run_steps(
    planner: EpisodePlanner, episode: Episode, env, max_steps: int, timeout_s: float, started: float
) -> tuple[list[StepRecord], Optional[str]]:
    """The loop itself; returns the step records and why it stopped early (None: the goal holds)."""
    steps: list[StepRecord] = []
    failed_requests: set[str] = set()
    while not env.success():
        if len(steps) >= max_steps:
            return steps, "max_steps"
        if time.monotonic() - started > timeout_s:
            return steps, "wall_time"
        step = len(steps)
        observation = env.observe()
        key = planner.request_key(observation, episode, step)
        if key is not None and key in failed_requests:
            return steps, "repeated_failure"
        call_started = time.perf_counter()
        reply = planner.plan(observation, episode, step)
        record = _step_record(episode, step, reply, (time.perf_counter() - call_started) * 1000.0)
        action = None
        if reply.response is not None and reply.response.actions:
            action = reply.response.actions[0]
            result = env.step(action)
            record.executed_action = str(action)
            record.result = StepResultRecord(ok=bool(result.ok), reason=result.reason)
            if not result.ok:
                record.failure = f"{action} failed: {result.reason}"
        ok = bool(record.result and record.result.ok)
        planner.record_result(episode, step, action, ok)
        if key is not None and reply.response is not None and not ok:
            failed_requests.add(key)
        record.success_after = bool(env.success())
        steps.append(record)
    return steps, None


def _step_record(episode: Episode, step: int, reply: PlannerReply, latency_ms: float) -> StepRecord:
    record = StepRecord(
        episode=episode.index,
        episode_id=episode.episode_id,
        step=step,
        request_id=reply.request_id,
        latency_ms=latency_ms,
        server_errors=reply.server_errors,
    )
    response = reply.response
    if response is None:
        record.failure = reply.error or "the planner gave no response"
        return record
    record.response_id = response.id
    record.planner = response.planner
    record.returned_actions = [str(a) for a in response.actions]
    record.invalid_actions = list(response.invalid_actions)
    record.finish_reason = response.finish_reason
    record.trace = response.trace
    record.trace_steps = list(response.steps)
    record.usage = response.usage
    record.timing = response.timing.model_dump()
    if not response.actions:
        reasons = "; ".join(f"{i.line!r}: {i.reason}" if i.line else i.reason for i in response.invalid_actions)
        record.failure = "no valid action" + (f" ({reasons})" if reasons else " (empty answer)")
    return record
