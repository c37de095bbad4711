"""Expert success per suite: draw N instances of each suite, plan each afresh in a new world, execute, check.

Drawing an instance already runs the expert (unsolvable draws are redrawn), so the interesting figures are:
``success`` -- a fresh plan in a fresh world succeeds, its goal surviving 1 s of settling under simulation
(planning and execution are reproducible end to end);
``first_draw_solved`` -- the share of instances whose first draw the expert solved, i.e. how often the raw
scene distribution needs resampling; and the suite's make-up: plan length, prerequisites, occupancy, regimes.
The baseline in the same run is the stored reference plan: ``fresh_plan_equals_reference`` counts agreement.

    python bench/expert_success.py [--episodes 100] [--seed 0] [--workers 2] [--suites containment/id ...]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import time
from collections import Counter

from sim_harness.env import KitchenEnv
from sim_harness.expert import ExpertPlanner
from sim_harness.suites import SUITES, make_instance


def run(job: tuple[str, int, int]) -> dict:
    suite, index, seed = job
    start = time.perf_counter()
    instance = make_instance(suite, index, seed)
    drawn = time.perf_counter() - start
    with KitchenEnv(instance, image_size=64) as env:
        plan = ExpertPlanner().plan(env)
        ok = all(env.step(a).ok for a in plan) and env.settled_success()[0]
    return {
        "suite": suite, "success": bool(ok), "attempt": instance.attempt, "plan_length": len(plan),
        "same_as_reference": plan == list(instance.reference_plan), "n_prerequisites": instance.n_prerequisites,
        "occupancy_ratio": instance.occupancy_ratio, "regime": instance.sorting_regime, "draw_s": drawn,
        "n_objects": len(instance.goal.objects),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--suites", nargs="*", default=sorted(SUITES))
    args = ap.parse_args()
    jobs = [(s, i, args.seed) for s in args.suites for i in range(args.episodes)]
    start = time.perf_counter()
    with mp.get_context("fork").Pool(args.workers) as pool:
        rows = pool.map(run, jobs, chunksize=4)
    per_suite = {}
    for suite in args.suites:
        r = [row for row in rows if row["suite"] == suite]
        occ = sorted(row["occupancy_ratio"] for row in r)
        per_suite[suite] = {
            "episodes": len(r),
            "success": sum(row["success"] for row in r) / len(r),
            "first_draw_solved": sum(row["attempt"] == 0 for row in r) / len(r),
            "mean_attempts": statistics.mean(row["attempt"] + 1 for row in r),
            "fresh_plan_equals_reference": sum(row["same_as_reference"] for row in r) / len(r),
            "mean_plan_length": statistics.mean(row["plan_length"] for row in r),
            "objects": dict(sorted(Counter(row["n_objects"] for row in r).items())),
            "prerequisites": dict(sorted(Counter(row["n_prerequisites"] for row in r).items())),
            "occupancy_ratio_quartiles": [round(occ[len(occ) // 4], 3), round(occ[len(occ) // 2], 3),
                                          round(occ[3 * len(occ) // 4], 3)],
            "regimes": dict(Counter(str(row["regime"]) for row in r)),
            "mean_draw_s": round(statistics.mean(row["draw_s"] for row in r), 3),
        }
        print(f"{suite:28s} success {per_suite[suite]['success']:.2f}  first draw solved "
              f"{per_suite[suite]['first_draw_solved']:.2f}  plan {per_suite[suite]['mean_plan_length']:.1f}")
    summary = {
        "episodes_per_suite": args.episodes, "seed": args.seed, "workers": args.workers,
        "min_success": min(v["success"] for v in per_suite.values()),
        "wall_s": round(time.perf_counter() - start, 1), "suites": per_suite,
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
