"""Soak: the real server under mixed valid and invalid traffic above its capacity, for a bounded time, loopback only.

    python bench/soak.py --minutes 10

Starts ``python -m server`` (the tiny model checkpoint beside the Random planner, a small queue) on a free loopback
port and keeps ``--concurrency`` callers busy, more than the queue admits, with a fixed rotation of requests:
valid plans (model and Random), degenerate sampling values, bad JSON, strict-type violations, unreadable and extreme
images, prompts over the token limit, bodies without a Content-Type, oversized bodies, unknown planners and routes,
and callers that give up mid-request. Every response must be the contract's: ``errors_5xx`` counts 5xx answers other
than the documented overload ones (503 ``queue_full`` / ``not_ready`` / ``shutting_down``, 504 ``deadline_exceeded``),
and any 5xx without the JSON error body. The server's resident memory is sampled every second.

Baseline in the same run: the p95 latency of the valid model request sent alone, before the load; the ratio is the
p95 under load over it. Memory: ``rss_end_mb`` against ``rss_warm_mb`` (after the warm-up, the first 10 % of the run),
target within 10 %; ``rss_late_peak_over_early_peak``, the highest sample of the warm run's second half over
its first half's, reads a leak through a sawtooth (memory held until a full garbage collection). The figures are
ONE JSON object on the last line.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import io
import json
import os
import random
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import httpx
import psutil
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "checkpoints" / "tiny-random"
RANDOM = ROOT / "checkpoints" / "random"
OVERLOAD = {(503, "queue_full"), (503, "not_ready"), (503, "shutting_down"), (504, "deadline_exceeded")}
OBJECTS = [{"name": "bowl_1", "point": [310, 640]}, {"name": "minifridge_1", "point": [760, 420]}]
GOAL = "Place bowl_1 inside minifridge_1."


def png_b64(size=(96, 72), seed=0) -> str:
    rng = random.Random(seed)
    image = Image.new("RGB", size, (rng.randrange(256), rng.randrange(256), rng.randrange(256)))
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return base64.b64encode(buffer.getvalue()).decode()


def body(**fields) -> dict:
    return {"goal": GOAL, "image": png_b64(), "objects": OBJECTS, "max_new_tokens": 24, **fields}


JSON = {"Content-Type": "application/json"}


def traffic() -> list[tuple[str, bool, dict]]:
    """(name, valid, httpx request kwargs) in the order the callers cycle through them."""
    valid = [
        ("model", True, dict(method="POST", url="/plan", json=body())),
        ("model-sampled", True, dict(method="POST", url="/plan", json=body(temperature=0.8, top_p=0.9, seed=1))),
        ("random", True, dict(method="POST", url="/plan", json=body(planner="floor"))),
        ("tiny-temperature", True, dict(method="POST", url="/plan", json=body(temperature=1e-300))),
        ("tiny-top-p", True, dict(method="POST", url="/plan", json=body(temperature=1.0, top_p=1e-300))),
    ]
    invalid = [
        ("bad-json", False, dict(method="POST", url="/plan", content=b'{"goal": ', headers=JSON)),
        ("strict-step", False, dict(method="POST", url="/plan", json=body(step=False))),
        ("strict-n-arms", False, dict(method="POST", url="/plan", json=body(n_arms=2.0))),
        ("no-content-type", False, dict(method="POST", url="/plan", content=json.dumps(body()).encode())),
        ("bad-image", False, dict(method="POST", url="/plan", json=body(image="!!"))),
        ("aspect-300x1", False, dict(method="POST", url="/plan", json=body(image=png_b64((300, 1))))),
        ("prompt-too-long", False, dict(method="POST", url="/plan",
                                        json=body(constraints=[(f"x{i} qz " * 80)[:500] for i in range(72)]))),
        ("unknown-planner", False, dict(method="POST", url="/plan", json=body(planner="gpt-9"))),
        ("too-large", False, dict(method="POST", url="/plan", content=b" " * (300 << 10), headers=JSON)),
        ("wrong-route", False, dict(method="GET", url="/plans")),
        ("wrong-method", False, dict(method="DELETE", url="/plan")),
    ]
    return valid + invalid


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Soak:
    def __init__(self, url: str, process: psutil.Process, seconds: float, concurrency: int):
        self.url = url
        self.process = process
        self.seconds = seconds
        self.concurrency = concurrency
        self.statuses: Counter = Counter()
        self.errors_5xx: Counter = Counter()
        self.valid_ms: list[float] = []
        self.abandoned = 0
        self.transport_errors: Counter = Counter()  # the client's side: a connection that failed
        self.rss: list[tuple[float, float]] = []  # (seconds since start, MiB)

    def rss_mb(self) -> float:
        return self.process.memory_info().rss / 2**20

    def record(self, name: str, valid: bool, response: httpx.Response, ms: float) -> None:
        self.statuses[response.status_code] += 1
        if response.status_code >= 500:
            try:
                code = response.json()["error"]["code"]
            except (ValueError, KeyError, TypeError):
                code = None
            if (response.status_code, code) not in OVERLOAD:
                self.errors_5xx[f"{name}: {response.status_code} {code or response.text[:80]!r}"] += 1
        if valid and response.status_code == 200:
            self.valid_ms.append(ms)

    async def caller(self, client: httpx.AsyncClient, index: int, stop_at: float) -> None:
        rotation = traffic()
        rng = random.Random(index)
        step = index
        while time.monotonic() < stop_at:
            name, valid, kwargs = rotation[step % len(rotation)]
            step += 1
            started = time.perf_counter()
            if valid and rng.random() < 0.05:  # a caller that gives up: the server must drop its call
                try:
                    await asyncio.wait_for(client.request(**kwargs), timeout=0.05)
                except (asyncio.TimeoutError, httpx.TransportError):
                    self.abandoned += 1
                    continue
            try:
                response = await client.request(**kwargs)
            except httpx.TransportError as exc:
                self.transport_errors[f"{name}: {type(exc).__name__}"] += 1
                continue
            self.record(name, valid, response, (time.perf_counter() - started) * 1e3)
            if response.status_code == 503:
                await asyncio.sleep(min(1.0, float(response.headers.get("retry-after", "1"))) * rng.random())

    async def sample_memory(self, stop_at: float) -> None:
        started = time.monotonic()
        while time.monotonic() < stop_at:
            self.rss.append((time.monotonic() - started, self.rss_mb()))
            await asyncio.sleep(1.0)

    async def run(self) -> None:
        stop_at = time.monotonic() + self.seconds
        limits = httpx.Limits(max_connections=self.concurrency + 4, max_keepalive_connections=self.concurrency)
        async with httpx.AsyncClient(base_url=self.url, timeout=120, limits=limits) as client:
            await asyncio.gather(self.sample_memory(stop_at),
                                 *(self.caller(client, i, stop_at) for i in range(self.concurrency)))


def p95(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(0.95 * len(ordered)))] if ordered else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="Length of the load phase (bounded).")
    parser.add_argument("--concurrency", type=int, default=12, help="Callers at once (the queue admits --queue-size).")
    parser.add_argument("--queue-size", type=int, default=4)
    parser.add_argument("--request-timeout-s", type=float, default=20.0)
    parser.add_argument("--alone", type=int, default=20, help="Valid requests sent alone first (the baseline).")
    parser.add_argument("--heap-trim-s", type=float, default=None,
                        help="The server's --heap-trim-s (default: the server's; 0: never trim, the memory baseline).")
    args = parser.parse_args()
    if not 0 < args.minutes <= 60:
        parser.error("--minutes must be in (0, 60]")

    port = free_port()
    env = dict(os.environ, OMP_NUM_THREADS="1")
    server = subprocess.Popen(
        [sys.executable, "-m", "server", "--checkpoint", str(MODEL), "--checkpoint", f"floor={RANDOM}",
         "--host", "127.0.0.1", "--port", str(port), "--queue-size", str(args.queue_size),
         "--request-timeout-s", str(args.request_timeout_s), "--max-body-bytes", str(256 << 10),
         "--torch-threads", "1", "--log-level", "warning",
         *([] if args.heap_trim_s is None else ["--heap-trim-s", str(args.heap_trim_s)])],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 180
        while True:
            try:
                if httpx.get(url + "/ready").status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if server.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"the server did not start: {server.stderr.read() if server.stderr else ''}")
            time.sleep(0.1)
        process = psutil.Process(server.pid)
        rss_start = process.memory_info().rss / 2**20

        alone_ms = []
        with httpx.Client(base_url=url, timeout=120) as client:
            for _ in range(args.alone):
                started = time.perf_counter()
                assert client.post("/plan", json=body()).status_code == 200
                alone_ms.append((time.perf_counter() - started) * 1e3)

        soak = Soak(url, process, args.minutes * 60, args.concurrency)
        asyncio.run(soak.run())
        time.sleep(2.0)  # abandoned calls leave the worker; the last responses are freed
        rss_end = soak.rss_mb()
        warm_until = 0.1 * args.minutes * 60
        warm = [mb for t, mb in soak.rss if t >= warm_until]
        rss_warm = warm[0] if warm else rss_start
        # Memory held until a full garbage collection makes a sawtooth, on which one end sample says only where the
        # run stopped; a leak also lifts the peaks of the run's later half.
        half = len(warm) // 2
        late_over_early = round(max(warm[half:]) / max(warm[:half]), 3) if half else None
        server.terminate()
        _, stderr = server.communicate(timeout=60)
    finally:
        if server.poll() is None:
            server.kill()

    figures = {
        "minutes": args.minutes,
        "concurrency": args.concurrency,
        "queue_size": args.queue_size,
        "heap_trim_s": args.heap_trim_s,
        "responses": sum(soak.statuses.values()),
        "status_counts": {str(k): v for k, v in sorted(soak.statuses.items())},
        "abandoned": soak.abandoned,
        "errors_5xx": sum(soak.errors_5xx.values()),
        "errors_5xx_by_kind": dict(soak.errors_5xx),
        "transport_errors": dict(soak.transport_errors),
        "rss_start_mb": round(rss_start, 1),
        "rss_warm_mb": round(rss_warm, 1),
        "rss_end_mb": round(rss_end, 1),
        "rss_peak_mb": round(max([rss_start, rss_end, *(mb for _, mb in soak.rss)]), 1),
        "rss_end_over_warm": round(rss_end / rss_warm, 3),
        "rss_late_peak_over_early_peak": late_over_early,
        "rss_by_minute_mb": [round(mb, 1) for t, mb in soak.rss if int(t) % 60 == 0],
        "p95_ms_alone": round(p95(alone_ms), 1),
        "p95_ms_valid": round(p95(soak.valid_ms), 1),
        "p95_ratio_load_over_alone": round(p95(soak.valid_ms) / p95(alone_ms), 2),
        "server_exit": server.returncode,
        "server_traceback": "Traceback" in stderr,
    }
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
