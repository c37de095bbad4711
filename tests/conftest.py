"""Shared test set-up.

``tiny_checkpoint``: a tiny, untrained Qwen3-VL planner checkpoint (planner.tiny with configs/tiny-qwen3vl.json,
seed 0) built once per test session into a temporary folder, in about a second. Its layout is a real checkpoint's:
``planner.json``, ``base/`` (model, tokenizer, processor config) and ``f_phi.safetensors``.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# One OpenMP thread per process for the whole suite. The tiny models run no faster on two threads, and on a
# shared 2-core machine a two-thread torch op waits for a busy core at every parallel region (measured: a
# decode-step attention 0.04 ms with one thread, 12 ms with two while other jobs run). Set before torch loads.
os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    from planner.tiny import build_tiny_checkpoint

    return build_tiny_checkpoint(tmp_path_factory.mktemp("checkpoints") / "tiny-random", seed=0)
