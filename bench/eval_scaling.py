"""Closed-loop episodes per minute over one /plan server against two, the same run and the same harness workers.

    python bench/eval_scaling.py [--episodes 30] [--workers 4] [--checkpoint checkpoints/apivot-tiny]

Starts two servers on loopback (one torch thread each), runs the same `--episodes`-episode containment/id
evaluation first against one of them and then against both (`--endpoint` twice), and checks that the two runs
executed the same actions. The last line is one JSON object: `episodes_per_min_1_endpoint`,
`episodes_per_min_2_endpoints`, `endpoints_2_vs_1`, `identical_episodes`. On a machine with fewer cores than two
servers plus the workers need, the ratio measures the cores, not the routing: say how many there were.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim_harness.evaluation.loop import EpisodeLimits  # noqa: E402
from sim_harness.evaluation.planners import PlannerConfig  # noqa: E402
from sim_harness.evaluation.runlog import read_steps  # noqa: E402
from sim_harness.evaluation.runner import EvalConfig, run_eval  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(checkpoint: Path, *options: str) -> tuple[subprocess.Popen, str]:
    """``python -m server`` on a free loopback port with one torch thread, and ``options`` (more flags)."""
    port = free_port()
    process = subprocess.Popen(
        [sys.executable, "-m", "server", "--checkpoint", str(checkpoint), "--host", "127.0.0.1", "--port", str(port),
         "--torch-threads", "1", "--log-level", "warning", *options],
        cwd=ROOT, env=dict(os.environ, OMP_NUM_THREADS="1"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        text=True,
    )
    return process, f"http://127.0.0.1:{port}"


def wait_ready(process: subprocess.Popen, url: str, timeout_s: float = 180.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            if httpx.get(url + "/ready").status_code == 200:
                return
        except httpx.TransportError:
            pass
        if process.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"the server at {url} did not start: {process.stderr.read() if process.stderr else ''}")
        time.sleep(0.2)


def timed_run(endpoints: tuple[str, ...], out: Path, args: argparse.Namespace) -> float:
    config = EvalConfig(
        suite=args.suite, episodes=args.episodes, out=out, workers=args.workers, progress=False,
        planner=PlannerConfig(endpoints=endpoints, max_new_tokens=args.max_new_tokens),
        limits=EpisodeLimits(max_steps=args.max_steps),
    )
    started = time.perf_counter()
    run_eval(config)
    return time.perf_counter() - started


def executed(run: Path) -> list:
    return sorted((s.episode, s.step, s.executed_action, s.result) for s in read_steps(run))


def paired_runs(first: tuple[tuple[str, ...], argparse.Namespace],
                second: tuple[tuple[str, ...], argparse.Namespace]) -> tuple[float, float, bool]:
    """The baseline run and the candidate run, each ``(endpoints, args)``, one after the other: their seconds, and
    whether they executed the same actions (a speed-up that changes what the planner does is not one)."""
    with tempfile.TemporaryDirectory() as tmp:
        first_s = timed_run(first[0], Path(tmp) / "first", first[1])
        second_s = timed_run(second[0], Path(tmp) / "second", second[1])
        return first_s, second_s, executed(Path(tmp) / "first") == executed(Path(tmp) / "second")


def eval_arguments(doc: str, *, episodes: int, workers: int, workers_help: str) -> argparse.ArgumentParser:
    """The options of a bench that times ``run_eval`` against servers it starts: the checkpoint and the run."""
    parser = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=ROOT / "checkpoints" / "apivot-tiny")
    parser.add_argument("--suite", default="containment/id")
    parser.add_argument("--episodes", type=int, default=episodes)
    parser.add_argument("--workers", type=int, default=workers, help=workers_help)
    parser.add_argument("--max-steps", type=int, default=4, help="Planner calls per episode at most.")
    parser.add_argument("--max-new-tokens", type=int, default=256)
    return parser


def main() -> None:
    parser = eval_arguments(__doc__, episodes=30, workers=4, workers_help="Harness worker processes (both runs).")
    args = parser.parse_args()

    servers = [start_server(args.checkpoint) for _ in range(2)]
    try:
        for process, url in servers:
            wait_ready(process, url)
        urls = tuple(url for _, url in servers)
        one_s, two_s, identical = paired_runs((urls[:1], args), (urls, args))
    finally:
        for process, _ in servers:
            process.terminate()
            process.wait(timeout=30)
    one, two = args.episodes / one_s * 60, args.episodes / two_s * 60
    print(f"1 endpoint: {one:.2f} episodes/min; 2 endpoints: {two:.2f} ({two / one:.2f}x); "
          f"same episodes: {identical}; {os.cpu_count()} cores")
    print(json.dumps({
        "episodes": args.episodes, "workers": args.workers, "cpu_count": os.cpu_count(),
        "episodes_per_min_1_endpoint": round(one, 3), "episodes_per_min_2_endpoints": round(two, 3),
        "endpoints_2_vs_1": round(two / one, 3), "identical_episodes": identical,
    }))


if __name__ == "__main__":
    main()
