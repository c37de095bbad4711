"""One evaluation over several /plan servers: real servers on loopback, the real simulator, a server lost mid-run."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

from apivot_client import PlannerClient
from server.background import BackgroundServer
from server.config import CheckpointSpec, ServerConfig
from sim_harness.evaluation.endpoints import EndpointPool
from sim_harness.evaluation.loop import EpisodeLimits
from sim_harness.evaluation.planners import PlannerConfig, PlannerConfigError, make_planner
from sim_harness.evaluation.runlog import read_manifest, read_steps
from sim_harness.evaluation.runner import EvalConfig, run_eval

ROOT = Path(__file__).resolve().parents[1]
RANDOM = ROOT / "checkpoints" / "random"
LIMITS = EpisodeLimits(max_steps=3)


def random_server(spec: str = str(RANDOM), **settings) -> BackgroundServer:
    return BackgroundServer(ServerConfig(checkpoints=[CheckpointSpec.parse(spec)], **settings))


def plan_calls(url: str) -> int:
    """The /plan calls a server answered, from its own metrics."""
    text = httpx.get(url + "/metrics").text
    return int(sum(sample.value for family in text_string_to_metric_families(text) for sample in family.samples
                   if sample.name == "apivot_requests_total" and sample.labels.get("route") == "/plan"))


def executed(run: Path) -> list:
    return [(s.episode, s.step, s.returned_actions, s.executed_action, s.result) for s in
            sorted(read_steps(run), key=lambda s: (s.episode, s.step))]


@pytest.fixture(scope="module")
def two_servers():
    with random_server() as first, random_server() as second:
        yield first, second


def test_two_endpoints_share_the_calls_and_give_the_one_endpoint_results(two_servers, tmp_path):
    first, second = two_servers
    config = dict(suite="containment/id", episodes=4, workers=2, progress=False, limits=LIMITS)
    before = plan_calls(first.url), plan_calls(second.url)
    run_eval(EvalConfig(**config, out=tmp_path / "both", planner=PlannerConfig(endpoints=(first.url, second.url))))
    calls = plan_calls(first.url) - before[0], plan_calls(second.url) - before[1]
    assert min(calls) >= 2, calls  # both served, neither took everything
    run_eval(EvalConfig(**config, out=tmp_path / "one", planner=PlannerConfig(endpoints=(first.url,))))
    assert executed(tmp_path / "both") == executed(tmp_path / "one")  # same checkpoint, same seeds: same episodes
    manifest = read_manifest(tmp_path / "both")
    assert manifest.config["endpoints"] == [first.url, second.url]
    assert [e["endpoint"] for e in manifest.planner_info["endpoints"]] == [first.url, second.url]
    assert all(e["planners"]["default"] == "random" and "packages" in e["version"]
               for e in manifest.planner_info["endpoints"])


def test_the_least_loaded_endpoint_gets_the_call(two_servers):
    first, second = two_servers
    pool = EndpointPool.connect([first.url, second.url], planner=None, api_key=None, request_timeout_s=10,
                                ready_timeout_s=10, backoff_s=0.05)
    try:
        busy = first.app.state.service.workers["random"]
        busy.admit()  # one call admitted on the first server: it reports in_flight 1 until released
        try:
            assert PlannerClient(first.url).readiness().in_flight == {"random": 1}
            assert {pool.pick().url for _ in range(6)} == {second.url}
        finally:
            busy.release()
        assert {pool.pick().url for _ in range(6)} == {first.url, second.url}  # idle alike: round-robin
    finally:
        pool.close()


def test_endpoints_serving_different_checkpoints_under_one_name_are_refused(two_servers):
    first, _ = two_servers
    with random_server(f"random={ROOT / 'checkpoints' / 'fast-downward'}") as impostor:
        with pytest.raises(PlannerConfigError) as refused:
            make_planner("endpoint", PlannerConfig(endpoints=(first.url, impostor.url)))
        message = str(refused.value)
        assert "different checkpoints as 'random'" in message and first.url in message and impostor.url in message
    with pytest.raises(PlannerConfigError, match="names the same server twice"):
        make_planner("endpoint", PlannerConfig(endpoints=(first.url, first.url)))


def lose_an_endpoint_mid_run(survivor: BackgroundServer, out: Path, *, episodes: int, **settings) -> None:
    """A run over a doomed server and ``survivor``, the doomed one stopped once the first episode is logged: the run
    completes, and executes what a run against ``survivor`` alone does. ``settings``: more EvalConfig fields."""
    doomed = random_server().start()
    stopped = threading.Event()

    def stop_after_first(record):
        if not stopped.is_set():
            doomed.stop()
            stopped.set()

    config = dict(suite="containment/id", episodes=episodes, progress=False, limits=LIMITS, **settings)
    planner = PlannerConfig(endpoints=(doomed.url, survivor.url), endpoint_timeout_s=5.0, backoff_s=0.05)
    summary = run_eval(EvalConfig(**config, out=out / "lost", planner=planner), on_episode=stop_after_first)
    assert stopped.is_set() and summary["complete"] and summary["episodes"] == episodes
    config.pop("ray", None)
    run_eval(EvalConfig(**config, out=out / "one", planner=PlannerConfig(endpoints=(survivor.url,))))
    assert executed(out / "lost") == executed(out / "one")


def test_an_endpoint_lost_mid_run_leaves_the_rotation_and_the_run_finishes_on_the_other(two_servers, tmp_path):
    lose_an_endpoint_mid_run(two_servers[1], tmp_path, episodes=3, workers=1)


def test_a_failing_endpoint_backs_off_doubling_honours_retry_after_and_rejoins_on_an_answer(two_servers):
    first, _ = two_servers
    pool = EndpointPool.connect([first.url], planner=None, api_key=None, request_timeout_s=10, ready_timeout_s=10,
                                backoff_s=0.5)
    member, error = pool.first, RuntimeError("refused")
    try:
        for k, expected in enumerate((0.5, 1.0, 2.0)):  # backoff_s * 2**failures
            pool.failed(member, error)
            assert expected - 0.1 < member.retry_at - time.monotonic() <= expected, k
            assert pool.pick() is None and expected - 0.1 < pool.next_retry_in() <= expected
        pool.failed(member, error, retry_after=7.0)  # the server's Retry-After wins over the 4 s back-off
        assert 6.9 < pool.next_retry_in() <= 7.0
        for _ in range(8):
            pool.failed(member, error)
        assert 29.9 < pool.next_retry_in() <= 30.0  # never longer than 30 s
        pool.answered(member)
        assert member.failures == 0 and pool.next_retry_in() == 0.0 and pool.pick() is member
    finally:
        pool.close()


def test_a_process_joining_a_run_goes_on_with_the_endpoints_that_answer(two_servers, monkeypatch):
    """A Ray worker started after an endpoint was lost: the driver checked every endpoint at the run's start, so the
    lost one has left the rotation and the worker uses the rest; with none answering it says which and why. A run's
    start still refuses an endpoint that does not answer."""
    from sim_harness.evaluation import endpoints

    live = two_servers[0].url
    dead = random_server().start()
    dead_url = dead.url
    dead.stop()
    connect = dict(planner=None, api_key=None, request_timeout_s=10, backoff_s=0.05)
    with pytest.raises(PlannerConfigError, match=f"{dead_url} is not a usable planner server"):
        EndpointPool.connect([dead_url, live], ready_timeout_s=1.0, **connect)
    monkeypatch.setattr(endpoints, "JOIN_READY_S", 0.5)
    monkeypatch.setattr(endpoints, "JOINING_A_RUN", True)
    pool = EndpointPool.connect([dead_url, live], ready_timeout_s=60.0, **connect)
    try:
        assert [m.url for m in pool.members] == [live]
    finally:
        for member in pool.members:
            member.client.close()
    with pytest.raises(PlannerConfigError, match=f"no endpoint of the run answers: {dead_url}"):
        EndpointPool.connect([dead_url], ready_timeout_s=60.0, **connect)
