"""The server hands freed heap back to the OS (server.memory): what a thread's arena keeps after its buffers are
freed, fragmented so that glibc cannot give it back by itself, goes back with release_free_heap."""

from __future__ import annotations

import platform
import threading

import psutil
import pytest

from server.memory import release_free_heap


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="malloc_trim is glibc's")
def test_freed_fragmented_heap_goes_back_to_the_os():
    process = psutil.Process()
    seen: dict[str, float] = {}

    def allocate_free_and_trim() -> None:  # in a thread of its own, as the server's decode and planner threads
        blocks = [bytearray(100_000) for _ in range(2000)]  # ~200 MB, below the mmap threshold: heap memory
        kept = blocks[::10]  # every tenth stays, so no free run reaches the top of the heap
        del blocks
        seen["freed"] = process.memory_info().rss
        seen["released"] = release_free_heap()
        seen["trimmed"] = process.memory_info().rss
        seen["kept"] = len(kept)

    before = process.memory_info().rss
    thread = threading.Thread(target=allocate_free_and_trim)
    thread.start()
    thread.join()
    mib = 2**20
    assert seen["freed"] - before > 150 * mib  # glibc kept the freed blocks resident
    assert seen["released"] is True
    assert seen["freed"] - seen["trimmed"] > 120 * mib  # most of them went back


@pytest.mark.parametrize("value", [-1.0, float("inf"), float("nan")])
def test_a_heap_trim_interval_that_is_not_seconds_is_refused(value):
    from server.config import ServerConfig

    with pytest.raises(ValueError, match="heap_trim_s"):
        ServerConfig(heap_trim_s=value).validate()


def test_a_server_trimming_its_heap_often_keeps_answering():
    import httpx

    from test_server_common import RANDOM_CHECKPOINT, plan_body, serve

    with serve(RANDOM_CHECKPOINT, heap_trim_s=0.05) as server:
        for _ in range(5):
            response = httpx.post(server.url + "/plan", json=plan_body(), timeout=60)
            assert response.status_code == 200, response.text
            threading.Event().wait(0.06)  # a trim between calls
        assert httpx.get(server.url + "/health").status_code == 200
