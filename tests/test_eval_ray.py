"""Evaluation on Ray: a local Ray cluster with 2 CPUs, real /plan servers on loopback, the real simulator; the same
episodes as local workers, a Ray worker killed mid-run, an endpoint lost mid-run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim_harness.evaluation.loop import EpisodeLimits
from sim_harness.evaluation.planners import PlannerConfig
from sim_harness.evaluation.runlog import read_episodes, read_manifest
from sim_harness.evaluation.runner import EvalConfig, EvalError, run_eval
from test_eval_endpoints import executed, lose_an_endpoint_mid_run, random_server

ray = pytest.importorskip("ray", reason="the ray extra is not installed: pip install '.[ray]'")
from sim_harness.evaluation import ray_backend  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LIMITS = EpisodeLimits(max_steps=3)


@pytest.fixture(scope="module")
def cluster():
    started = ray_backend.connect("local", 2)
    yield
    if started:
        ray_backend.disconnect()


@pytest.fixture(scope="module")
def two_servers():
    with random_server() as first, random_server() as second:
        yield first, second


def episode_pids() -> list[int]:
    """Ray workers running an episode right now (Ray titles a busy worker ``ray::<function>``)."""
    pids = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and (entry / "cmdline").read_bytes().startswith(b"ray::_episode"):
                pids.append(int(entry.name))
        except OSError:
            continue
    return pids


def test_ray_auto_with_no_cluster_is_refused_before_the_run_folder_is_made(tmp_path):
    # A process of its own: this one may hold the module's local cluster, which `auto` would join.
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    done = subprocess.run(
        [sys.executable, "-m", "sim_harness", "expert", "--suite", "containment/id", "--episodes", "1",
         "--out", str(tmp_path / "run"), "--ray", "auto", "--no-progress"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=120,
    )
    assert done.returncode == 2, done.stderr
    assert "error: cannot reach the Ray cluster at 'auto'" in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_ray_runs_the_episodes_the_local_workers_run(cluster, two_servers, tmp_path):
    first, _ = two_servers
    config = dict(suite="containment/id", episodes=4, workers=2, progress=False, limits=LIMITS,
                  planner=PlannerConfig(endpoints=(first.url,)))
    summary = run_eval(EvalConfig(**config, out=tmp_path / "ray", ray="local"))
    run_eval(EvalConfig(**config, out=tmp_path / "local"))
    assert summary["complete"] and summary["episodes"] == 4
    assert executed(tmp_path / "ray") == executed(tmp_path / "local")
    assert read_manifest(tmp_path / "ray").config["ray"] == "local"
    assert read_manifest(tmp_path / "local").config["ray"] is None
    assert ray.is_initialized()  # the run joined the cluster it found and left it running


@pytest.mark.slow
def test_a_ray_worker_killed_mid_run_loses_no_finished_episode_and_the_run_completes(cluster, two_servers, tmp_path):
    first, _ = two_servers
    killed: list[int] = []
    finished_when_killed: list[int] = []

    def kill_a_busy_worker(record):
        if killed:
            return
        deadline = time.monotonic() + 30
        while not (busy := episode_pids()) and time.monotonic() < deadline:
            time.sleep(0.05)
        if busy:
            os.kill(busy[0], signal.SIGKILL)
            killed.append(busy[0])
            finished_when_killed.extend(e.index for e in read_episodes(tmp_path / "killed"))

    config = dict(suite="containment/id", episodes=5, workers=2, progress=False, limits=LIMITS,
                  planner=PlannerConfig(endpoints=(first.url,)))
    summary = run_eval(EvalConfig(**config, out=tmp_path / "killed", ray="local"), on_episode=kill_a_busy_worker)
    assert killed, "no Ray worker was running an episode to kill"
    assert summary["complete"] and summary["episodes"] == 5
    indices = [e.index for e in read_episodes(tmp_path / "killed")]
    assert sorted(indices) == [0, 1, 2, 3, 4]  # each once: the killed episode re-ran, no finished one did
    assert set(finished_when_killed) <= set(indices)
    run_eval(EvalConfig(**config, out=tmp_path / "local"))
    assert executed(tmp_path / "killed") == executed(tmp_path / "local")


@pytest.mark.slow
def test_an_endpoint_lost_mid_ray_run_leaves_the_rotation_and_the_run_finishes_on_the_other(
        cluster, two_servers, tmp_path):
    lose_an_endpoint_mid_run(two_servers[1], tmp_path, episodes=4, workers=2, ray="local")


@pytest.mark.slow
def test_an_episode_that_fails_inside_a_ray_task_stops_the_run_and_names_it(cluster, tmp_path):
    # The only endpoint gone for good after the first episode: the task's own EndpointUnavailable comes back
    # through Ray and stops the run with the message local workers give; the finished episode is kept for --resume.
    gone = random_server().start()
    planner = PlannerConfig(endpoints=(gone.url,), endpoint_timeout_s=1.0, backoff_s=0.05)
    config = EvalConfig(suite="containment/id", episodes=3, workers=1, progress=False, limits=LIMITS,
                        planner=planner, out=tmp_path / "gone", ray="local")
    with pytest.raises(EvalError, match=r"stopped at episode [12] of containment/id: .*--resume"):
        run_eval(config, on_episode=lambda record: gone.stop())
    assert [e.index for e in read_episodes(tmp_path / "gone")] == [0]
