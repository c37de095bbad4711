"""Closed-loop episodes per minute against one batching /plan server: 1 harness worker against N, same run.

    python bench/eval_workers.py [--episodes 50] [--workers 8] [--max-batch-size 8] [--checkpoint checkpoints/apivot-tiny]

Starts one server on loopback (one torch thread, ``--max-batch-size``), runs the same ``--episodes``-episode
containment/id evaluation with one harness worker (one call at a time: the baseline) and then with ``--workers``
(their calls decode together in the server's batch), and checks that both runs executed the same actions. The last
line is one JSON object: ``episodes_per_min_1_worker``, ``episodes_per_min_n_workers``, ``workers_n_vs_1`` (target
>= 3 at 8 workers), ``identical_episodes``. The workers' simulators share the machine's cores with the server: on a
machine with few cores the ratio measures the cores; say how many there were.
"""

from __future__ import annotations

import argparse
import json
import os

from eval_scaling import eval_arguments, paired_runs, start_server, wait_ready


def main() -> None:
    parser = eval_arguments(__doc__, episodes=50, workers=8, workers_help="Harness worker processes of the second run.")
    parser.add_argument("--max-batch-size", type=int, default=8)
    args = parser.parse_args()

    process, url = start_server(args.checkpoint, "--max-batch-size", str(args.max_batch_size))
    try:
        wait_ready(process, url)
        one_worker = argparse.Namespace(**{**vars(args), "workers": 1})
        one_s, many_s, identical = paired_runs(((url,), one_worker), ((url,), args))
    finally:
        process.terminate()
        process.wait(timeout=30)
    one, many = args.episodes / one_s * 60, args.episodes / many_s * 60
    print(f"1 worker: {one:.2f} episodes/min; {args.workers} workers: {many:.2f} ({many / one:.2f}x); "
          f"same episodes: {identical}; {os.cpu_count()} cores")
    print(json.dumps({
        "episodes": args.episodes, "workers": args.workers, "max_batch_size": args.max_batch_size,
        "cpu_count": os.cpu_count(), "episodes_per_min_1_worker": round(one, 3),
        "episodes_per_min_n_workers": round(many, 3), "workers_n_vs_1": round(many / one, 3),
        "identical_episodes": identical,
    }))


if __name__ == "__main__":
    main()
