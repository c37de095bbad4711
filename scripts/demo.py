"""``make demo``: serve a checkpoint on a free loopback port, send the README's sample request through the client,
print the trace and the parsed actions, stop the server. Exits non-zero on any failure.

The sample request is ``docs/sample_request.json`` (the README's curl example sends the same file). It is a
drawn kitchen scene until the harness renders one; ``--write-sample`` regenerates it.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "docs" / "sample_request.json"

from apivot_client import PlannerClient, PlannerConnectionError, PlannerError  # noqa: E402
from apivot_client.models import PlanRequest  # noqa: E402


def sample_request() -> dict:
    """A 320x240 drawing of a counter, a closed minifridge and two bowls, with the objects' centre points."""
    from PIL import Image, ImageDraw

    width, height = 320, 240
    image = Image.new("RGB", (width, height), (222, 214, 198))  # wall
    draw = ImageDraw.Draw(image)
    draw.rectangle((0, 150, width, height), fill=(150, 112, 80))  # counter
    draw.rectangle((200, 70, 290, 170), fill=(235, 235, 240), outline=(90, 90, 100), width=3)  # minifridge_1
    draw.rectangle((205, 75, 285, 165), outline=(160, 160, 170), width=2)
    draw.ellipse((60, 140, 110, 165), fill=(60, 110, 190))  # bowl_1
    draw.ellipse((125, 142, 170, 166), fill=(200, 70, 60))  # bowl_2
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")

    def point(x: float, y: float) -> list[int]:
        return [round(1000 * x / width), round(1000 * y / height)]

    return {
        "goal": "Place bowl_1 and bowl_2 inside minifridge_1.",
        "image": base64.b64encode(buffer.getvalue()).decode(),
        "objects": [
            {"name": "bowl_1", "point": point(85, 152)},
            {"name": "bowl_2", "point": point(147, 154)},
            {"name": "minifridge_1", "point": point(245, 120)},
            {"name": "counter_1", "point": point(160, 200)},
        ],
        "constraints": ["minifridge_1 door is closed", "bowl_1 is on counter_1", "bowl_2 is on counter_1"],
        "max_new_tokens": 256,
        "seed": 0,
    }


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def run(checkpoint: str, timeout_s: float) -> int:
    request = PlanRequest.model_validate_json(SAMPLE.read_text())
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    command = [sys.executable, "-m", "server", "--checkpoint", checkpoint, "--port", str(port), "--log-level", "warning"]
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
        return 0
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


def _ready(client: PlannerClient) -> bool:
    try:
        return client.ready()
    except PlannerConnectionError:
        return False  # not listening yet


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default=str(ROOT / "checkpoints" / "apivot-tiny"))
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds for the server to be ready / to plan")
    parser.add_argument("--write-sample", type=Path, help="write a fresh sample request here and exit")
    args = parser.parse_args()
    if args.write_sample:
        args.write_sample.write_text(json.dumps(sample_request(), indent=1) + "\n")
        print(f"wrote {args.write_sample}")
        return 0
    return run(args.checkpoint, args.timeout)


if __name__ == "__main__":
    sys.exit(main())
