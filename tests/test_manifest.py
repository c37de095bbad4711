"""The checkpoint manifest: validation errors name the problem, and the content hash tracks the files."""

from __future__ import annotations

import json

import pytest

from planner import manifest as manifest_module
from planner.manifest import Manifest, ManifestError, content_hash, verify_hashes, write_hashes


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
    (tmp_path / "planner.json").write_text(json.dumps({"name": "x", "restated_occupants": True}))
    with pytest.raises(ManifestError, match="restated_occupants .* needs restated_points"):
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


def test_the_hash_manifest_verifies_and_names_each_file_that_changed(tmp_path):
    root = _checkpoint(tmp_path)
    (root / "base" / "model.safetensors").write_bytes(b"weights")
    identity = content_hash(root)
    write_hashes(root)
    assert content_hash(root) == identity  # hashes.json is derived: it does not change the checkpoint's identity
    verify_hashes(root)
    (root / "base" / "model.safetensors").write_bytes(b"weighTs")
    (root / "base" / "config.json").unlink()
    (root / "base" / "extra.bin").write_bytes(b"")
    with pytest.raises(ManifestError) as failed:
        verify_hashes(root)
    message = str(failed.value)
    assert "base/model.safetensors: contents differ" in message
    assert "base/config.json: missing" in message and "base/extra.bin: not in hashes.json" in message
    assert "planner.json" not in message


def test_a_base_outside_the_checkpoint_is_verified_through_its_relative_path(tmp_path):
    (tmp_path / "shared" / "base").mkdir(parents=True)
    (tmp_path / "shared" / "base" / "model.safetensors").write_bytes(b"base weights")
    adapter = tmp_path / "adapter-ckpt"
    Manifest(name="lora", base_model="../shared/base", adapter="adapter").save(adapter)
    write_hashes(adapter)
    listed = json.loads((adapter / "hashes.json").read_text())["files"]
    assert set(listed) == {"planner.json", "../shared/base/model.safetensors"}
    verify_hashes(adapter)
    (tmp_path / "shared" / "base" / "model.safetensors").write_bytes(b"base weightz")
    with pytest.raises(ManifestError, match=r"\.\./shared/base/model.safetensors: contents differ"):
        verify_hashes(adapter)


def test_verifying_without_a_hash_manifest_or_with_a_broken_one_is_a_clear_error(tmp_path):
    root = _checkpoint(tmp_path)
    with pytest.raises(ManifestError, match="no hashes.json"):
        verify_hashes(root)
    (root / "hashes.json").write_text("{}")
    with pytest.raises(ManifestError, match="unreadable hash manifest"):
        verify_hashes(root)


def test_every_shipped_checkpoint_verifies():
    from pathlib import Path

    for checkpoint in sorted((Path(__file__).resolve().parents[1] / "checkpoints").iterdir()):
        verify_hashes(checkpoint)
