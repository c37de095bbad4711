"""Closed-loop episodes per minute over one /plan server against two, and through local workers against Ray tasks;
the same run and the same number of episodes in flight.

    python bench/eval_scaling.py [--episodes 30] [--workers 4] [--checkpoint checkpoints/apivot-tiny] [--no-ray]

Starts two servers on loopback (one torch thread each) and runs the same `--episodes`-episode containment/id
evaluation against one of them, then against both (`--endpoint` twice), then against both again as Ray tasks on a
local Ray instance with `--workers` CPUs (started before the clock, as a `ray start` cluster would be; its start is
reported apart), and checks that the runs executed the same actions. The last line is one JSON object:
`episodes_per_min_1_endpoint`, `episodes_per_min_2_endpoints`, `endpoints_2_vs_1`, `episodes_per_min_ray`,
`ray_vs_local` (Ray over local workers, both with 2 endpoints, run one after the other), `ray_start_s`,
`identical_episodes`. On a machine with fewer cores than two servers plus the workers need, the ratios measure the
cores, not the routing: say how many there were.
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
        suite=args.suite, episodes=args.episodes, out=out, workers=args.workers, progress=False, ray=args.ray,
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
    parser.set_defaults(ray=None)  # local worker processes; a run's Ray address otherwise
    return parser


def main() -> None:
    parser = eval_arguments(__doc__, episodes=30, workers=4, workers_help="Episodes in flight (every run).")
    parser.add_argument("--no-ray", action="store_true", help="Skip the Ray run (Ray is the optional [ray] extra).")
    args = parser.parse_args()

    servers = [start_server(args.checkpoint) for _ in range(2)]
    ray_started, ray_start_s, local_s, ray_s, ray_identical = False, None, None, None, None
    try:
        for process, url in servers:
            wait_ready(process, url)
        urls = tuple(url for _, url in servers)
        one_s, two_s, identical = paired_runs((urls[:1], args), (urls, args))
        if not args.no_ray:
            from sim_harness.evaluation import ray_backend

            started = time.perf_counter()
            ray_started = ray_backend.connect("local", args.workers)
            ray_start_s = time.perf_counter() - started
            # The local run again, beside the Ray run: the pair's ratio does not span the minutes between them.
            local_s, ray_s, ray_identical = paired_runs((urls, args), (urls, argparse.Namespace(**{**vars(args),
                                                                                           "ray": "local"})))
    finally:
        if ray_started:
            ray_backend.disconnect()
        for process, _ in servers:
            process.terminate()
            process.wait(timeout=30)
    one, two = args.episodes / one_s * 60, args.episodes / two_s * 60
    on_ray = args.episodes / ray_s * 60 if ray_s else None
    ray_vs_local = local_s / ray_s if ray_s else None
    print(f"1 endpoint: {one:.2f} episodes/min; 2 endpoints: {two:.2f} ({two / one:.2f}x); same episodes: "
          f"{identical}; {os.cpu_count()} cores")
    if on_ray is not None:
        print(f"2 endpoints on Ray: {on_ray:.2f} episodes/min ({ray_vs_local:.2f}x local workers beside it; "
              f"Ray started in {ray_start_s:.1f} s); same episodes: {ray_identical}")
    print(json.dumps({
        "episodes": args.episodes, "workers": args.workers, "cpu_count": os.cpu_count(),
        "episodes_per_min_1_endpoint": round(one, 3), "episodes_per_min_2_endpoints": round(two, 3),
        "endpoints_2_vs_1": round(two / one, 3),
        "episodes_per_min_ray": None if on_ray is None else round(on_ray, 3),
        "ray_vs_local": None if ray_vs_local is None else round(ray_vs_local, 3),
        "ray_start_s": None if ray_start_s is None else round(ray_start_s, 2),
        "identical_episodes": identical and ray_identical is not False,
    }))


if __name__ == "__main__":
    main()
