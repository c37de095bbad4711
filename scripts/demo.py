"""``make demo``: serve a checkpoint on a free loopback port, send the README's sample request through the client and
print the trace and the parsed actions, then run a short closed-loop evaluation against the same server and print
its results table, and stop the server. Exits non-zero on any failure.

The sample request is ``docs/sample_request.json`` (the README's curl example sends the same file): the observation
of containment/id instance 0 as the harness renders it; ``--write-sample`` regenerates it.
"""

from __future__ import annotations

import argparse
import base64
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "docs" / "sample_request.json"
SAMPLE_SUITE, SAMPLE_INDEX = "containment/id", 0

from apivot_client import PlannerClient, PlannerConnectionError, PlannerError  # noqa: E402
from apivot_client.models import PlanRequest  # noqa: E402


def sample_request() -> dict:
    """The first observation of containment/id instance 0, as the closed-loop evaluator would send it."""
    from sim_harness.env import KitchenEnv
    from sim_harness.suites import make_instance

    with KitchenEnv(make_instance(SAMPLE_SUITE, SAMPLE_INDEX, 0)) as env:
        obs = env.observe()
    return {
        "goal": obs.goal,
        "image": base64.b64encode(obs.png()).decode(),
        "objects": [o.model_dump() for o in obs.objects],
        "constraints": obs.constraints,
        "n_arms": obs.n_arms,
        "seed": 0,
    }


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def run(checkpoint: str, timeout_s: float, episodes: int, suite: str) -> int:
    request = PlanRequest.model_validate_json(SAMPLE.read_text())
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    # One torch thread and the compiled decode step: the closed loop's two harness workers share the cores with the
    # server, and a two-thread step that waits for a busy core is several times slower (docs/api.md).
    command = [sys.executable, "-m", "server", "--checkpoint", checkpoint, "--port", str(port), "--log-level", "warning",
               "--torch-threads", "1", "--compile-decode"]
    print(f"$ {' '.join(command[1:])}", flush=True)
    server = subprocess.Popen(command, cwd=ROOT)
    try:
        with PlannerClient(url, timeout=timeout_s) as client:
            deadline = time.monotonic() + timeout_s
            while not _ready(client):
                if server.poll() is not None:
                    print(f"demo: the server exited with status {server.returncode}", file=sys.stderr)
                    return 1
                if time.monotonic() > deadline:
                    print(f"demo: the server was not ready within {timeout_s:g} s", file=sys.stderr)
                    return 1
                time.sleep(0.1)
            info = client.planners()
            print(f"serving {', '.join(f'{p.name} ({p.kind}, {p.hash})' for p in info.planners)} at {url}")
            print(f"goal: {request.goal}")
            plan = client.send(request)
        print(f"\n--- trace ({plan.planner}, finish: {plan.finish_reason}) ---\n{plan.trace}\n")
        print("--- parsed actions ---")
        for action in plan.actions:
            print(f"  {action}")
        for invalid in plan.invalid_actions:
            print(f"  invalid: {invalid.line!r}: {invalid.reason}")
        print(f"\nusage: {json.dumps(plan.usage.model_dump())}")
        print(f"timing (ms): {json.dumps({k: round(v, 1) for k, v in plan.timing.model_dump().items()})}")
        return closed_loop(url, suite, episodes) if episodes else 0
    except PlannerError as exc:
        print(f"demo: {exc}", file=sys.stderr)
        return 1
    finally:
        server.terminate()
        try:
            server.wait(timeout=15)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()


def closed_loop(url: str, suite: str, episodes: int) -> int:
    """The harness's own evaluator against the running server, then the report's results table."""
    from sim_harness.report import load_runs, results_table

    out = ROOT / "runs" / "demo" / time.strftime("%Y%m%d-%H%M%S")
    command = [sys.executable, "-m", "sim_harness", "eval", "--endpoint", url, "--suite", suite,
               "--episodes", str(episodes), "--workers", "2", "--out", str(out)]
    print(f"\n$ {' '.join(command[1:])}", flush=True)
    if subprocess.run(command, cwd=ROOT).returncode != 0:
        print("demo: the closed-loop evaluation failed", file=sys.stderr)
        return 1
    print(f"\n{results_table(load_runs([str(out)]))}\nrun folder: {out.relative_to(ROOT)}")
    return 0


def _ready(client: PlannerClient) -> bool:
    try:
        return client.ready()
    except PlannerConnectionError:
        return False  # not listening yet


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default=str(ROOT / "checkpoints" / "apivot-tiny"))
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds for the server to be ready / to plan")
    parser.add_argument("--episodes", type=int, default=10, help="closed-loop episodes after the sample (0: none)")
    parser.add_argument("--suite", default=SAMPLE_SUITE, help="suite of the closed-loop episodes")
    parser.add_argument("--write-sample", type=Path, help="write a fresh sample request here and exit")
    args = parser.parse_args()
    if args.write_sample:
        args.write_sample.write_text(json.dumps(sample_request(), indent=1) + "\n")
        print(f"wrote {args.write_sample}")
        return 0
    return run(args.checkpoint, args.timeout, args.episodes, args.suite)


if __name__ == "__main__":
    sys.exit(main())
