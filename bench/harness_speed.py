"""Harness speed: observations/s at 448x448, actions/s, and expert episodes/min with 1 and 2 workers.

Baselines in the same run: a bare TinyRenderer call (what an observation costs beyond the render) and one worker
(what a second worker adds). An expert episode is what `python -m sim_harness expert` does per episode: draw the
instance (the expert checks it while drawing), build the 448x448 world, observe, plan, then execute every action
with an observation after each, and check success. The last line is one JSON object.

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


def expert_episode(job: tuple[str, int]) -> bool:
    suite, index = job
    instance = make_instance(suite, index, seed=7)
    with KitchenEnv(instance, image_size=448) as env:
        env.observe()
        for action in ExpertPlanner().plan(env):
            if not env.step(action).ok:
                return False
            env.observe()
        return env.success()


def episodes_per_minute(jobs: list[tuple[str, int]], workers: int) -> tuple[float, int]:
    start = time.perf_counter()
    if workers == 1:
        results = [expert_episode(j) for j in jobs]
    else:
        with mp.get_context("fork").Pool(workers) as pool:
            results = pool.map(expert_episode, jobs, chunksize=1)
    return len(jobs) / (time.perf_counter() - start) * 60.0, sum(results)


def rate(fn, seconds: float) -> float:
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        fn()
        n += 1
    return n / (time.perf_counter() - start)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=18, help="expert episodes per worker setting")
    ap.add_argument("--seconds", type=float, default=4.0, help="seconds per observation/action rate")
    args = ap.parse_args()
    load_before = os.getloadavg()[0]

    instance = make_instance("sorting/long_horizon", 0, seed=7)
    with KitchenEnv(instance, image_size=448) as env:
        cam = env.camera
        render_only = rate(lambda: p.getCameraImage(
            cam.width, cam.height, cam.view_matrix, cam.projection_matrix, renderer=p.ER_TINY_RENDERER,
            physicsClientId=env._client), args.seconds)
        obs_per_s = rate(env.observe, args.seconds)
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
    one, ok1 = episodes_per_minute(jobs, 1)
    two, ok2 = episodes_per_minute(jobs, 2)
    figures = {
        "obs_per_s": round(obs_per_s, 2),
        "render_only_per_s": round(render_only, 2),
        "obs_vs_render_only": round(obs_per_s / render_only, 3),
        "actions_per_s": round(actions_per_s, 1),
        "expert_episodes_per_min_1w": round(one, 1),
        "expert_episodes_per_min_2w": round(two, 1),
        "scaling_2w": round(two / one, 3),
        "expert_successes": f"{ok1}/{len(jobs)} (1w), {ok2}/{len(jobs)} (2w)",
        "image_size": 448,
        "cpus": os.cpu_count(),
        "load_avg_before": round(load_before, 2),
        "load_avg_after": round(os.getloadavg()[0], 2),
    }
    print(f"observe: {obs_per_s:.1f}/s (bare render {render_only:.1f}/s); actions {actions_per_s:.0f}/s")
    print(f"expert episodes/min: {one:.1f} (1 worker), {two:.1f} (2 workers), x{two / one:.2f}")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
