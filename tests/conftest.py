"""Shared fixtures.

``tiny_checkpoint``: a tiny, untrained Qwen3-VL planner checkpoint (planner.tiny with configs/tiny-qwen3vl.json,
seed 0) built once per test session into a temporary folder, in about a second. Its layout is a real checkpoint's:
``planner.json``, ``base/`` (model, tokenizer, processor config) and ``f_phi.safetensors``.
"""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    from planner.tiny import build_tiny_checkpoint

    return build_tiny_checkpoint(tmp_path_factory.mktemp("checkpoints") / "tiny-random", seed=0)
