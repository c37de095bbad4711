"""Shared pieces of the server and client tests: a real server on a free loopback port, a sample observation."""

import base64
import gc
import io
import time
import types
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import httpx
from PIL import Image

from server.background import BackgroundServer
from server.config import CheckpointSpec, ServerConfig

ROOT = Path(__file__).resolve().parents[1]
RANDOM_CHECKPOINT = ROOT / "checkpoints" / "random"
OBJECTS = [
    {"name": "bowl_1", "point": [310, 640]},
    {"name": "bowl_2", "point": [420, 655]},
    {"name": "minifridge_1", "point": [760, 420]},
]
GOAL = "Place bowl_1 and bowl_2 inside minifridge_1."


def png_bytes(size=(64, 48), color=(180, 40, 40)) -> bytes:
    buffer = io.BytesIO()
    Image.new("RGB", size, color).save(buffer, format="PNG")
    return buffer.getvalue()


def png_b64(size=(64, 48), color=(180, 40, 40)) -> str:
    return base64.b64encode(png_bytes(size, color)).decode()


def plan_body(**fields) -> dict:
    body = {"goal": GOAL, "image": png_b64(), "objects": OBJECTS}
    body.update(fields)
    return body


def wait_ready(url: str, timeout_s: float = 60.0, headers=None) -> None:
    deadline = time.monotonic() + timeout_s
    while httpx.get(url + "/ready", headers=headers).status_code != 200:
        assert time.monotonic() < deadline, "server not ready in time"
        time.sleep(0.02)


@contextmanager
def frames_left_in_cycles() -> Iterator[set[str]]:
    """The frames of server/ and planner/ code that the block's requests left in reference cycles. Such a frame (in a
    caught error's traceback, say) keeps its locals, a planner's tensors among them, until the next full garbage
    collection: minutes under load. The set is filled when the block ends."""
    ours = (str(ROOT / "server"), str(ROOT / "planner"))
    found: set[str] = set()
    gc.collect()
    gc.disable()
    try:
        yield found
        time.sleep(0.5)  # the server's thread leaves its handler after the answer is on the wire
        gc.set_debug(gc.DEBUG_SAVEALL)
        gc.collect()
        found.update(f"{o.f_code.co_filename}:{o.f_code.co_name}" for o in gc.garbage
                     if isinstance(o, types.FrameType) and o.f_code.co_filename.startswith(ours))
    finally:
        gc.set_debug(0)
        gc.garbage.clear()
        gc.enable()


@contextmanager
def serve(*checkpoints: str | Path, ready: bool = True, **settings) -> Iterator[BackgroundServer]:
    """A real server in a thread hosting the given checkpoints (DIR or NAME=DIR), stopped on exit."""
    config = ServerConfig(checkpoints=[CheckpointSpec.parse(str(c)) for c in checkpoints], **settings)
    with BackgroundServer(config) as server:
        if ready:
            key = settings.get("api_key")
            wait_ready(server.url, headers={"Authorization": f"Bearer {key}"} if key else None)
        yield server


def test_background_server_binds_a_free_loopback_port():
    with serve(RANDOM_CHECKPOINT) as first, serve(RANDOM_CHECKPOINT) as second:
        assert first.url.startswith("http://127.0.0.1:") and first.url != second.url
        assert httpx.get(first.url + "/health").json() == {"status": "ok"}
