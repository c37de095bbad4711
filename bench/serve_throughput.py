"""Throughput and latency of one /plan server under 1, 2, 4, 8 and 16 concurrent clients, batching and not.

    python bench/serve_throughput.py [--checkpoint checkpoints/apivot-tiny] [--seconds 30] [--max-new-tokens 64]
                                     [--max-batch-size 16] [--levels 1,2,4,8,16]

Starts two real servers on loopback (one torch thread each): one with ``--max-batch-size`` (in-flight batching,
planner.batching) and one with ``--max-batch-size 1`` (one call at a time, the baseline). Each client is a thread
that posts /plan calls back to back for ``--seconds`` at every level, cycling through 16 distinct greedy requests
(the sample request under each mode, with its image shaded 16 ways) with a fixed ``max_new_tokens``. The baseline
server runs the level 8 only. Every answer's trace is kept per request: ``identical_greedy`` is true when each
request got the same trace at every level from both servers (batched = alone).

Last line, one JSON object: per level ``requests_per_s``, ``tokens_per_s`` (completion tokens), ``p50_s``,
``p95_s``; ``throughput_8_vs_1`` and ``p50_8_vs_1`` on the batching server (targets >= 4 and <= 2.5),
``batched_vs_serial_8`` (requests/s at 8 clients, batching server over the baseline), ``identical_greedy``.
On a 2-core machine the clients' threads share the cores with the server's: say how many there were.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import os
import statistics
import threading
import time
from collections import defaultdict
from pathlib import Path

import httpx
from PIL import Image

from eval_scaling import ROOT, start_server, wait_ready

MODES = ("adaptive", "always", "never", "adaptive")


def bodies(max_new_tokens: int) -> list[dict]:
    sample = json.loads((ROOT / "docs" / "sample_request.json").read_text())
    image = Image.open(io.BytesIO(base64.b64decode(sample["image"]))).convert("RGB")
    out = []
    for i in range(16):
        buffer = io.BytesIO()
        Image.eval(image, lambda v, s=11 * i: (v + s) % 256).save(buffer, format="PNG")
        out.append({**sample, "image": base64.b64encode(buffer.getvalue()).decode(), "mode": MODES[i % len(MODES)],
                    "max_new_tokens": max_new_tokens, "temperature": 0.0})
    return out


def drive(url: str, requests: list[dict], clients: int, seconds: float, traces: dict) -> dict:
    """``clients`` threads posting back to back until ``seconds`` pass; the figures of the calls that ended."""
    latencies, tokens, failures = [], [], []
    lock = threading.Lock()
    stop_at = time.perf_counter() + seconds

    def client(index: int) -> None:
        with httpx.Client(timeout=300) as http:
            call = index
            while time.perf_counter() < stop_at:
                which = call % len(requests)
                started = time.perf_counter()
                response = http.post(url + "/plan", json=requests[which])
                elapsed = time.perf_counter() - started
                with lock:
                    if response.status_code != 200:
                        failures.append(response.status_code)
                    else:
                        body = response.json()
                        latencies.append(elapsed)
                        tokens.append(body["usage"]["completion_tokens"])
                        traces[which].add(body["trace"])
                call += clients

    started = time.perf_counter()
    threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    elapsed = time.perf_counter() - started
    if failures:
        raise SystemExit(f"{len(failures)} calls failed at {clients} clients: {sorted(set(failures))}")
    latencies.sort()
    return {
        "clients": clients, "requests": len(latencies), "requests_per_s": round(len(latencies) / elapsed, 3),
        "tokens_per_s": round(sum(tokens) / elapsed, 1), "p50_s": round(statistics.median(latencies), 4),
        "p95_s": round(latencies[min(len(latencies) - 1, int(0.95 * len(latencies)))], 4),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=ROOT / "checkpoints" / "apivot-tiny")
    parser.add_argument("--seconds", type=float, default=30.0, help="Seconds of calls at each level.")
    parser.add_argument("--max-new-tokens", type=int, default=64)
    parser.add_argument("--max-batch-size", type=int, default=16)
    parser.add_argument("--levels", default="1,2,4,8,16", help="Concurrent clients, comma-separated (8 included).")
    args = parser.parse_args()
    levels = sorted({int(level) for level in args.levels.split(",")} | {1, 8})

    requests = bodies(args.max_new_tokens)
    traces: dict[int, set] = defaultdict(set)
    batching = start_server(args.checkpoint, "--max-batch-size", str(args.max_batch_size), "--queue-size", "64")
    serial = start_server(args.checkpoint, "--max-batch-size", "1", "--queue-size", "64")
    try:
        for process, url in (batching, serial):
            wait_ready(process, url)
        for url in (batching[1], serial[1]):  # a first call each outside the timing
            httpx.post(url + "/plan", json=requests[0], timeout=300).raise_for_status()
        table = {level: drive(batching[1], requests, level, args.seconds, traces) for level in levels}
        baseline = drive(serial[1], requests, 8, args.seconds, traces)
    finally:
        for process, _ in (batching, serial):
            process.terminate()
            process.wait(timeout=30)

    print(f"{'clients':>8} {'req/s':>8} {'tok/s':>8} {'p50 s':>8} {'p95 s':>8}   (max_batch_size {args.max_batch_size}, "
          f"{os.cpu_count()} cores)")
    for row in [*table.values(), {**baseline, "clients": "8 serial"}]:
        print(f"{row['clients']:>8} {row['requests_per_s']:>8.2f} {row['tokens_per_s']:>8.1f} {row['p50_s']:>8.3f} "
              f"{row['p95_s']:>8.3f}")
    one, eight = table[1], table[8]
    print(json.dumps({
        "checkpoint": str(args.checkpoint), "max_new_tokens": args.max_new_tokens, "seconds": args.seconds,
        "max_batch_size": args.max_batch_size, "cpu_count": os.cpu_count(),
        "levels": {str(level): row for level, row in table.items()}, "serial_8": baseline,
        "throughput_8_vs_1": round(eight["requests_per_s"] / one["requests_per_s"], 3),
        "p50_8_vs_1": round(eight["p50_s"] / one["p50_s"], 3),
        "batched_vs_serial_8": round(eight["requests_per_s"] / baseline["requests_per_s"], 3),
        "identical_greedy": all(len(seen) == 1 for seen in traces.values()),
    }))


if __name__ == "__main__":
    main()
