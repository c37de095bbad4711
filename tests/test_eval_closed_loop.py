"""The closed-loop evaluator end to end: a real server on loopback, the real simulator, real interruptions."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from server.background import BackgroundServer
from server.config import CheckpointSpec, ServerConfig
from sim_harness.evaluation.loop import EpisodeLimits, default_max_steps
from sim_harness.evaluation.planners import PlannerConfig
from sim_harness.evaluation.runlog import read_episodes, read_manifest, read_steps
from sim_harness.evaluation.runner import EvalConfig, EvalError, run_eval
from sim_harness.report import write_report
from sim_harness.suites import make_instance

ROOT = Path(__file__).resolve().parents[1]
RANDOM = ROOT / "checkpoints" / "random"


def random_server() -> BackgroundServer:
    return BackgroundServer(ServerConfig(checkpoints=[CheckpointSpec.parse(str(RANDOM))]))


def steps_by_episode(run: Path) -> dict[int, list]:
    out: dict[int, list] = {}
    for step in read_steps(run):
        out.setdefault(step.episode, []).append(step)
    return out


def assert_consistent(run: Path, episodes: int) -> None:
    """Every episode exactly once, and its step lines exactly steps 0..n-1 of it."""
    records = read_episodes(run)
    assert sorted(e.index for e in records) == list(range(episodes))
    steps = steps_by_episode(run)
    assert sorted(steps) == list(range(episodes))
    for e in records:
        assert [s.step for s in steps[e.index]] == list(range(e.steps)), f"episode {e.index}"


@pytest.fixture(scope="module")
def server():
    with random_server() as srv:
        yield srv


@pytest.fixture(scope="module")
def random_run(server, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "random"
    run_eval(EvalConfig(suite="containment/id", episodes=3, out=out, workers=2, progress=False,
                        planner=PlannerConfig(endpoints=(server.url,))))
    return out


def test_eval_against_the_real_server_writes_the_run_folder(random_run):
    manifest = read_manifest(random_run)
    assert manifest.kind == "endpoint" and manifest.label == "random"
    assert [p["name"] for p in manifest.planner_info["endpoints"][0]["planners"]["planners"]] == ["random"]
    assert "packages" in manifest.planner_info["endpoints"][0]["version"] and len(manifest.git["commit"]) == 40
    assert manifest.config["suite"] == "containment/id" and manifest.config["planner_identity"]["hash"]
    assert_consistent(random_run, 3)

    steps = steps_by_episode(random_run)
    for e in read_episodes(random_run):
        instance = make_instance("containment/id", e.index, 0)
        assert e.max_steps == default_max_steps(len(instance.reference_plan))
        assert e.occupancy_ratio == pytest.approx(instance.occupancy_ratio)
        assert (e.family, e.split, e.n_prerequisites) == ("containment", "id", instance.n_prerequisites)
        assert e.n_goal_objects == len(instance.goal.objects)
        assert e.places == [s.result.ok for s in steps[e.index] if (s.executed_action or "").startswith("place(")]
        if not e.success:  # the random planner samples a fresh seed per call: it never ends as repeated_failure
            assert (e.failure_reason == "max_steps" and e.steps == e.max_steps) or e.failure_reason == "unsettled"
        assert e.success <= steps[e.index][-1].success_after
        for s in steps[e.index]:
            assert s.request_id == f"containment.id.{e.index:05d}-s0.step{s.step}"
            assert s.planner == "random" and s.latency_ms > 0 and "total_ms" in s.timing
            if s.returned_actions:  # receding horizon: only the first returned action is executed
                assert s.executed_action == s.returned_actions[0] and s.result is not None
                assert (s.failure is None) == s.result.ok
            else:
                assert s.executed_action is None and s.failure.startswith("no valid action")

    summary = json.loads((random_run / "summary.json").read_text())
    records = read_episodes(random_run)
    assert summary["complete"] and summary["episodes"] == 3
    assert summary["successes"] == sum(e.success for e in records)
    assert summary["mean_steps"] == pytest.approx(sum(e.steps for e in records) / 3)
    assert summary["mean_completion_tokens"] == 0 and summary["visual_thought_rate"] is None  # random: no trace
    assert summary["server_errors"] == 0 and len(summary["ci95"]) == 2
    assert summary["repeated_failures"] == 0 and manifest.planner_info["fresh_seed_per_call"] is True


def test_episodes_do_not_depend_on_the_worker_count(server, random_run, tmp_path):
    out = tmp_path / "one-worker"
    run_eval(EvalConfig(suite="containment/id", episodes=2, out=out, workers=1, progress=False,
                        planner=PlannerConfig(endpoints=(server.url,)), limits=EpisodeLimits(max_steps=3)))
    two_workers, one_worker = steps_by_episode(random_run), steps_by_episode(out)
    for index in (0, 1):
        expected = [(s.returned_actions, s.executed_action, s.result) for s in two_workers[index][:3]]
        assert [(s.returned_actions, s.executed_action, s.result) for s in one_worker[index]] == expected


def test_a_server_that_goes_away_stops_the_run_with_a_clear_error_and_resume_finishes_it(tmp_path):
    out = tmp_path / "flaky"
    planner = PlannerConfig(endpoint_timeout_s=1.0, backoff_s=0.05)
    config = dict(suite="containment/id", episodes=3, out=out, workers=1, progress=False,
                  limits=EpisodeLimits(max_steps=3))
    first = random_server().start()

    def stop_after_first(record):
        if record.index == 0:
            first.stop()

    started = time.monotonic()
    with pytest.raises(EvalError) as stopped:
        run_eval(EvalConfig(**config, planner=replace(planner, endpoints=(first.url,))), on_episode=stop_after_first)
    assert time.monotonic() - started < 60  # stopped after the endpoint timeout, not retrying without end
    message = str(stopped.value)
    assert "stopped at episode 1" in message and "--endpoint-timeout-s 1" in message and "--resume" in message
    assert [e.index for e in read_episodes(out)] == [0]  # the finished episode is kept; nothing half-logged

    with random_server() as second:  # a new server (a new port: the endpoint is not part of a run's identity)
        summary = run_eval(EvalConfig(**config, resume=True, planner=replace(planner, endpoints=(second.url,))))
    assert summary["complete"] and summary["server_errors"] == 0
    assert_consistent(out, 3)


def test_a_short_outage_is_retried_and_counted(tmp_path):
    from sim_harness.evaluation.planners import EndpointUnavailable, Outage

    outage = Outage("http://x", timeout_s=0.3, backoff_s=0.1)
    delays = [outage.failed(OSError("down")) for _ in range(2)]
    assert delays[0] == pytest.approx(0.1) and delays[1] == pytest.approx(0.2)
    outage.answered()  # an answer ends the outage: the clock starts again
    assert outage.failed(OSError("down")) == pytest.approx(0.1)
    time.sleep(0.35)
    with pytest.raises(EndpointUnavailable, match="failing for 0 s|failing for [0-9]+ s"):
        outage.failed(OSError("still down"))


def test_an_interrupted_expert_run_resumes_without_duplicate_or_lost_episodes(tmp_path):
    out = tmp_path / "expert"
    command = [sys.executable, "-m", "sim_harness", "expert", "--suite", "containment/id", "--episodes", "6",
               "--workers", "2", "--out", str(out), "--no-progress"]
    proc = subprocess.Popen(command, cwd=ROOT, start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while not (out / "episodes.jsonl").exists() or not (out / "episodes.jsonl").read_text().strip():
            assert proc.poll() is None, proc.stdout.read().decode()
            assert time.monotonic() < deadline, "no episode finished in time"
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the run and its worker processes, mid-episode
        proc.wait()
    interrupted = read_episodes(out)
    assert 1 <= len(interrupted) < 6

    summary = run_eval(EvalConfig(suite="containment/id", episodes=6, out=out, workers=2, resume=True,
                                  harness_planner="expert", progress=False))
    assert summary["complete"] and summary["episodes"] == 6
    assert_consistent(out, 6)
    records = {e.index: e for e in read_episodes(out)}
    assert all(records[e.index] == e for e in interrupted)  # finished episodes were kept, not redone
    # The expert succeeds, executing exactly its reference plan.
    assert summary["success_rate"] == 1.0
    steps = steps_by_episode(out)
    for index in (0, 5):
        plan = [str(a) for a in make_instance("containment/id", index, 0).reference_plan]
        assert [s.executed_action for s in steps[index]] == plan
        assert all(s.result.ok for s in steps[index])
        assert records[index].places == [True] * sum(a.startswith("place(") for a in plan)


def test_report_on_real_run_folders(random_run, tmp_path):
    expert = tmp_path / "expert"
    run_eval(EvalConfig(suite="containment/id", episodes=2, out=expert, workers=1, harness_planner="expert",
                        progress=False))
    text = write_report([str(random_run), str(expert)], tmp_path / "report").read_text()
    rows = [line for line in text.splitlines() if line.startswith("| random |") or line.startswith("| expert |")]
    assert len(rows) == 2 and "1.000 [" in rows[1] and "(n=2)" in rows[1] and "(n=3)" in rows[0]
    assert (tmp_path / "report" / "success_by_occupancy.png").stat().st_size > 0
    assert (tmp_path / "report" / "success_vs_tokens.png").stat().st_size > 0


def test_eval_of_a_tiny_qwen3_vl_planner_logs_its_token_usage(tiny_checkpoint, tmp_path):
    out = tmp_path / "tiny"
    with BackgroundServer(ServerConfig(checkpoints=[CheckpointSpec.parse(str(tiny_checkpoint))])) as srv:
        summary = run_eval(EvalConfig(
            suite="containment/id", episodes=1, out=out, workers=1, progress=False,
            planner=PlannerConfig(endpoints=(srv.url,), mode="always", max_new_tokens=32, ready_timeout_s=120),
            limits=EpisodeLimits(max_steps=2),
        ))
    manifest = read_manifest(out)
    assert manifest.label.endswith("(always)") and manifest.config["planner_identity"]["planner_kind"] == "model"
    steps = read_steps(out)
    [episode] = read_episodes(out)
    # Greedy decoding ignores the seed, so the model gets the episode's one seed: after a failed step on an
    # unchanged observation the next request would be the very same, and the episode ends instead of repeating it.
    if steps[0].result is None or not steps[0].result.ok:
        assert len(steps) == 1 and episode.failure_reason == "repeated_failure"
        assert summary["repeated_failures"] == 1
    else:
        assert len(steps) == 2
    assert all(0 < s.usage.completion_tokens <= 32 for s in steps)
    assert all(s.usage.prompt_tokens > 0 and s.timing["decode_ms"] > 0 for s in steps)
    assert summary["mean_completion_tokens"] == pytest.approx(sum(s.usage.completion_tokens for s in steps) / len(steps))
    for s in steps:  # an untrained model: whatever it wrote is logged, and a step without an action is a failure
        assert (s.executed_action is None) == (not s.returned_actions)
        assert s.failure is not None or s.result.ok
