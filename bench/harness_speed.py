"""Harness speed: observations/s at 448x448, actions/s, and expert episodes/min with 1 and 2 workers.

Baselines in the same run: a bare TinyRenderer call (what an observation costs beyond the render) and one worker
(what a second worker adds). An expert episode is what `python -m sim_harness expert` does per episode: draw the
instance (the expert checks it while drawing), build the 448x448 world, observe, plan, then execute every action
with an observation after each, and judge success after settling (1 s of simulation). The last line is one JSON
object.

The machine is shared, so beside wall-clock rates it reports rates per CPU-second of the benchmark's own processes
(``*_per_cpu_*``): what one dedicated core gives. ``cpu_efficiency_2w`` compares episodes per CPU-minute with 2
workers against 1 (1.0: the workers do not slow each other down), so on two idle cores 2 workers would run about
``2 x cpu_efficiency_2w`` times faster than one; ``scaling_2w`` is the wall-clock ratio actually measured.

    python bench/harness_speed.py [--episodes 18] [--seconds 4]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time

import pybullet as p

from sim_harness.env import KitchenEnv
from sim_harness.expert import ExpertPlanner
from sim_harness.suites import SUITES, make_instance

SUITE_CYCLE = sorted(SUITES)


def expert_episode(job: tuple[str, int]) -> tuple[bool, float]:
    """One episode; (success, CPU seconds it took)."""
    suite, index = job
    cpu = time.process_time()
    instance = make_instance(suite, index, seed=7)
    with KitchenEnv(instance, image_size=448) as env:
        env.observe()
        ok = True
        for action in ExpertPlanner().plan(env):
            if not env.step(action).ok:
                ok = False
                break
            env.observe()
        ok = ok and env.settled_success()[0]
    return ok, time.process_time() - cpu


def episodes_per_minute(jobs: list[tuple[str, int]], workers: int) -> tuple[float, float, int]:
    """(episodes per wall-clock minute, episodes per CPU-minute, successes)."""
    start = time.perf_counter()
    if workers == 1:
        results = [expert_episode(j) for j in jobs]
    else:
        with mp.get_context("fork").Pool(workers) as pool:
            results = pool.map(expert_episode, jobs, chunksize=1)
    wall = time.perf_counter() - start
    cpu = sum(c for _, c in results)
    return len(jobs) / wall * 60.0, len(jobs) / cpu * 60.0, sum(ok for ok, _ in results)


def rate(fn, seconds: float) -> tuple[float, float]:
    """(calls per wall-clock second, calls per CPU-second)."""
    n, start, cpu = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - start < seconds:
        fn()
        n += 1
    return n / (time.perf_counter() - start), n / (time.process_time() - cpu)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=18, help="expert episodes per worker setting")
    ap.add_argument("--seconds", type=float, default=4.0, help="seconds per observation/action rate")
    args = ap.parse_args()
    load_before = os.getloadavg()[0]

    instance = make_instance("sorting/long_horizon", 0, seed=7)
    with KitchenEnv(instance, image_size=448) as env:
        cam = env.camera
        render_only, render_only_cpu = rate(lambda: p.getCameraImage(
            cam.width, cam.height, cam.view_matrix, cam.projection_matrix, renderer=p.ER_TINY_RENDERER,
            physicsClientId=env._client), args.seconds)
        obs_per_s, obs_per_cpu_s = rate(env.observe, args.seconds)
        start_state = env.save_state()
        plan = list(instance.reference_plan)
        n_actions, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < args.seconds:
            env.restore_state(start_state)
            for action in plan:
                assert env.step(action).ok
                n_actions += 1
        actions_per_s = n_actions / (time.perf_counter() - t0)

    jobs = [(SUITE_CYCLE[k % len(SUITE_CYCLE)], 100 + k) for k in range(args.episodes)]
    one, one_cpu, ok1 = episodes_per_minute(jobs, 1)
    two, two_cpu, ok2 = episodes_per_minute(jobs, 2)
    figures = {
        "obs_per_s": round(obs_per_s, 2),
        "obs_per_cpu_s": round(obs_per_cpu_s, 2),
        "render_only_per_s": round(render_only, 2),
        "render_only_per_cpu_s": round(render_only_cpu, 2),
        "obs_vs_render_only": round(obs_per_cpu_s / render_only_cpu, 3),
        "actions_per_s": round(actions_per_s, 1),
        "expert_episodes_per_min_1w": round(one, 1),
        "expert_episodes_per_min_2w": round(two, 1),
        "scaling_2w": round(two / one, 3),
        "expert_episodes_per_cpu_min_1w": round(one_cpu, 1),
        "expert_episodes_per_cpu_min_2w": round(two_cpu, 1),
        "cpu_efficiency_2w": round(two_cpu / one_cpu, 3),
        "expert_successes": f"{ok1}/{len(jobs)} (1w), {ok2}/{len(jobs)} (2w)",
        "image_size": 448,
        "cpus": os.cpu_count(),
        "load_avg_before": round(load_before, 2),
        "load_avg_after": round(os.getloadavg()[0], 2),
    }
    print(f"observe: {obs_per_s:.1f}/s, {obs_per_cpu_s:.1f} per CPU-s (bare render {render_only_cpu:.1f} per CPU-s); "
          f"actions {actions_per_s:.0f}/s")
    print(f"expert episodes/min: {one:.1f} (1 worker), {two:.1f} (2 workers), x{two / one:.2f}; per CPU-minute "
          f"{one_cpu:.1f} and {two_cpu:.1f} (efficiency {two_cpu / one_cpu:.2f})")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
