"""The checkpoint manifest: validation errors name the problem, and the content hash tracks the files."""

from __future__ import annotations

import json

import pytest

from planner import manifest as manifest_module
from planner.manifest import Manifest, ManifestError, content_hash


def _checkpoint(tmp_path, **fields):
    root = tmp_path / "ckpt"
    (root / "base").mkdir(parents=True)
    (root / "base" / "config.json").write_text("{}")
    Manifest(name="demo", base_model="base", **fields).save(root)
    return root


def test_a_missing_or_invalid_manifest_is_a_clear_error(tmp_path):
    with pytest.raises(ManifestError, match="no planner.json"):
        Manifest.load(tmp_path)
    (tmp_path / "planner.json").write_text(json.dumps({"name": "x", "kind": "oracle"}))
    with pytest.raises(ManifestError, match="kind"):
        Manifest.load(tmp_path)
    (tmp_path / "planner.json").write_text("{not json")
    with pytest.raises(ManifestError):
        Manifest.load(tmp_path)


def test_the_hash_changes_with_any_file_and_with_a_hub_base(tmp_path):
    root = _checkpoint(tmp_path)
    before = content_hash(root)
    assert content_hash(root) == before
    (root / "base" / "config.json").write_text('{"hidden_size": 1}')
    assert content_hash(root) != before
    hub = Manifest(name="hub", base_model="Qwen/Qwen3-VL-8B-Instruct")
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    hub.save(tmp_path / "a")
    hub.model_copy(update={"base_model": "Qwen/Qwen3-VL-8B-Thinking"}).save(tmp_path / "b")
    assert content_hash(tmp_path / "a") != content_hash(tmp_path / "b")


def test_large_files_are_fingerprinted_by_size_and_ends(tmp_path, monkeypatch):
    monkeypatch.setattr(manifest_module, "WHOLE_FILE_LIMIT", 1024)
    monkeypatch.setattr(manifest_module, "WINDOW", 100)
    root = _checkpoint(tmp_path)
    shard = root / "base" / "model.safetensors"
    shard.write_bytes(bytes(range(256)) * 20)
    first = content_hash(root)
    data = bytearray(shard.read_bytes())
    data[-1] ^= 1  # the tail window sees this
    shard.write_bytes(bytes(data))
    assert content_hash(root) != first
    data[2000] ^= 1  # the middle of a large file is, by design, not read
    second = content_hash(root)
    shard.write_bytes(bytes(data))
    assert content_hash(root) == second
