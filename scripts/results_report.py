"""docs/results.md: the shipped tiny planners against the expert in the harness's closed loop (issue 6).

    python scripts/results_report.py [--episodes 100] [--suites containment/id sorting/id storing_leftovers/id]
                                     [--runs runs/results] [--out docs] [--servers 2] [--with-base]

Rows: apivot-tiny in its three inference modes (adaptive, always, never), text-tiny (the text-finetuning baseline),
optionally the tiny base with no adapter (--with-base; the seed's base-VLM row), and the expert. Each run folder is
resumed when it exists, so rerunning continues (more --episodes extend the runs). The model runs are spread over
--servers server processes, each serving every checkpoint on one torch thread with the compiled decode step (it
falls back to eager decoding where it cannot compile), one run at a time per server; the
report (python -m sim_harness report) then writes docs/results.md with its plots, with docs/results-notes.md (the
discussion) placed after the table.
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
CHECKPOINTS = {"apivot-tiny": "checkpoints/apivot-tiny", "text-tiny": "checkpoints/text-tiny",
               "tiny-base": "checkpoints/tiny-base"}


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_server(log: Path) -> tuple[subprocess.Popen, str]:
    port = free_port()
    args = [PY, "-m", "server", "--port", str(port), "--torch-threads", "1", "--compile-decode", "--log-level", "warning"]
    for name, path in CHECKPOINTS.items():
        args += ["--checkpoint", f"{name}={path}"]
    return subprocess.Popen(args, cwd=ROOT, stdout=log.open("ab"), stderr=subprocess.STDOUT), f"http://127.0.0.1:{port}"


def run(out: Path, episodes: int, *args: str) -> None:
    resume = ["--resume"] if (out / "manifest.json").is_file() else []
    command = [PY, "-m", "sim_harness", *args, "--episodes", str(episodes), "--workers", "1", "--out", str(out),
               "--no-progress", *resume]
    started = time.perf_counter()
    subprocess.run(command, cwd=ROOT, check=True)
    with (out.parent / "timings.tsv").open("a") as fh:
        fh.write(f"{out.name}\t{episodes}\t{time.perf_counter() - started:.0f}\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--suites", nargs="+", default=["containment/id", "sorting/id", "storing_leftovers/id"])
    parser.add_argument("--runs", type=Path, default=ROOT / "runs" / "results")
    parser.add_argument("--out", type=Path, default=ROOT / "docs")
    parser.add_argument("--servers", type=int, default=2)
    parser.add_argument("--with-base", action="store_true", help="also the tiny base with no adapter")
    args = parser.parse_args()
    args.runs.mkdir(parents=True, exist_ok=True)

    model_runs = []  # (folder, eval arguments without --endpoint)
    for suite in args.suites:
        tag = suite.replace("/", "-")
        for mode in ("adaptive", "always", "never"):
            model_runs.append((args.runs / f"apivot-{mode}-{tag}", ["--suite", suite, "--planner", "apivot-tiny",
                               "--mode", mode, "--label", f"apivot-tiny ({mode})"]))
        model_runs.append((args.runs / f"text-{tag}", ["--suite", suite, "--planner", "text-tiny",
                           "--label", "text-tiny (text SFT)"]))
        if args.with_base:
            model_runs.append((args.runs / f"base-{tag}", ["--suite", suite, "--planner", "tiny-base",
                               "--label", "tiny base (no SFT)"]))
    for suite in args.suites:
        run(args.runs / f"expert-{suite.replace('/', '-')}", args.episodes, "expert", "--suite", suite,
            "--label", "expert")

    servers = [start_server(args.runs / f"server-{i}.log") for i in range(args.servers)]
    try:
        def lane(i: int) -> None:
            _, endpoint = servers[i]
            for out, eval_args in model_runs[i :: len(servers)]:
                run(out, args.episodes, "eval", "--endpoint", endpoint, "--ready-timeout-s", "600", *eval_args)

        with ThreadPoolExecutor(len(servers)) as pool:
            for future in [pool.submit(lane, i) for i in range(len(servers))]:
                future.result()
    finally:
        for process, _ in servers:
            process.terminate()
            process.wait(timeout=30)

    folders = sorted(str(p) for p in args.runs.iterdir() if (p / "manifest.json").is_file())
    notes = ROOT / "docs" / "results-notes.md"
    subprocess.run([PY, "-m", "sim_harness", "report", *folders, "--out", str(args.out), "--markdown", "results.md",
                    "--title", "Results: tiny APIVOT in the closed loop",
                    *(["--notes", str(notes)] if notes.is_file() else [])], cwd=ROOT, check=True)


if __name__ == "__main__":
    main()
