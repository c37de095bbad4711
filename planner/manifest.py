"""The checkpoint format: a folder holding ``planner.json`` and whatever that manifest names.

A model checkpoint names its base model (a folder, relative to the checkpoint, or a hub id such as
``Qwen/Qwen3-VL-8B-Instruct``), an optional PEFT LoRA adapter folder (``save_pretrained`` layout), the projection
head f_phi (safetensors), K, the visual-thought token strings and the prompt style. Baselines with no neural model
(``fast_downward``, ``random``) are checkpoints too, so one ``--checkpoint DIR`` flag serves every planner.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, model_validator

MANIFEST_NAME = "planner.json"
FORMAT = "apivot-planner/1"
HASHES_NAME = "hashes.json"  # sha256 of every file the checkpoint loads, written when it is saved


class ManifestError(ValueError):
    """A checkpoint folder that cannot be loaded, with the reason."""


class VisualThoughtTokens(BaseModel):
    model_config = ConfigDict(extra="forbid")
    start: str = "<|vt_start|>"
    pad: str = "<|vt_pad|>"
    end: str = "<|vt_end|>"


class Manifest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    format: Literal["apivot-planner/1"] = FORMAT
    name: str = Field(..., pattern=r"^[A-Za-z0-9][A-Za-z0-9._\-]*$", max_length=128)
    kind: Literal["model", "fast_downward", "random"] = "model"
    base_model: Optional[str] = None
    processor: Optional[str] = None  # default: the base model's folder / hub id
    adapter: Optional[str] = None
    projection_head: Optional[str] = None
    num_latent_tokens: int = Field(16, ge=1, le=256)
    visual_thought_tokens: VisualThoughtTokens = Field(default_factory=VisualThoughtTokens)
    prompt_style: Literal["apivot", "text"] = "apivot"
    # The instructions' wording (planner.prompts): the seed's verbatim, or the compact one a tiny model trains on.
    prompt_template: Literal["seed", "compact"] = "seed"
    # What later tokens read at a visual thought's pads (planner.decoding): "none", the pad embedding's own states;
    # "projected", the span fed again with Z = f_phi(H) as the pads' inputs.
    latent_feedback: Literal["none", "projected"] = "none"
    # Its traces restate each step's target's listed point (planner.prompts.restatement): the runtime writes the
    # digits from the request's object list once the model opens a restatement.
    restated_points: bool = False
    # ... and goes on with the target's occupants, from the request's facts (planner.prompts.occupants_by_target).
    restated_occupants: bool = False
    # Future images are resized to this square before their encoding into Z_gt (training and the oracle mode).
    visual_target_size: Optional[int] = Field(None, ge=32, le=4096)
    options: dict[str, Any] = Field(default_factory=dict)  # kind-specific settings
    notes: Optional[str] = None

    @model_validator(mode="after")
    def _occupants_extend_a_restatement(self) -> "Manifest":
        if self.restated_occupants and not self.restated_points:
            raise ValueError("restated_occupants extends a restated point: it needs restated_points true")
        return self

    @classmethod
    def load(cls, checkpoint_dir: str | Path) -> "Manifest":
        path = Path(checkpoint_dir) / MANIFEST_NAME
        if not path.is_file():
            raise ManifestError(f"{checkpoint_dir}: no {MANIFEST_NAME} in this folder")
        try:
            return cls.model_validate(json.loads(path.read_text()))
        except (json.JSONDecodeError, ValueError) as exc:
            raise ManifestError(f"{path}: {exc}") from exc

    def save(self, checkpoint_dir: str | Path) -> Path:
        path = Path(checkpoint_dir) / MANIFEST_NAME
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.model_dump(exclude_none=True), indent=2) + "\n")
        tmp.replace(path)
        return path


def resolve_ref(checkpoint_dir: str | Path, ref: str) -> str:
    """A manifest reference as a local path when it names a folder next to the checkpoint, else as given (hub id)."""
    local = (Path(checkpoint_dir) / ref).resolve()
    return str(local) if local.exists() else ref


# Files up to this size are hashed whole; a larger file (a multi-GB weight shard of a local 8B base) contributes its
# size and its first and last WINDOW bytes, so identifying a checkpoint never costs minutes at start-up.
WHOLE_FILE_LIMIT = 256 << 20
WINDOW = 8 << 20


def _hash_file(digest, path: Path) -> None:
    size = path.stat().st_size
    with path.open("rb") as fh:
        if size <= WHOLE_FILE_LIMIT:
            for block in iter(lambda: fh.read(1 << 20), b""):
                digest.update(block)
            return
        digest.update(f"size:{size}\n".encode())
        digest.update(fh.read(WINDOW))
        fh.seek(size - WINDOW)
        digest.update(fh.read(WINDOW))


def _checkpoint_files(root: Path) -> tuple[list[tuple[Path, Path]], list[str]]:
    """What a checkpoint loads: (folder, file) for its own files and those of a local base model / processor folder
    (each file once; the hash manifest excluded), and the hub ids it names instead of a folder."""
    folders = [root]
    hub_refs = []
    manifest = Manifest.load(root)
    for ref in (manifest.base_model, manifest.processor):
        if ref is None:
            continue
        resolved = Path(resolve_ref(root, ref))
        if resolved.exists() and resolved not in folders:
            folders.append(resolved)
        elif not resolved.exists():
            hub_refs.append(ref)
    seen: set[Path] = set()
    files = []
    for folder in folders:
        for path in sorted(p for p in folder.rglob("*") if p.is_file()):
            if path.resolve() in seen or path == root / HASHES_NAME:  # a base folder inside the checkpoint: once
                continue
            seen.add(path.resolve())
            files.append((folder, path))
    return files, hub_refs


def content_hash(checkpoint_dir: str | Path) -> str:
    """sha256 over the checkpoint's own files and, for a local base model, that folder's files too.

    A hub base model contributes only its id, since its weights are not ours to hash; files over 256 MiB contribute
    their size and first and last 8 MiB (see WHOLE_FILE_LIMIT).
    """
    root = Path(checkpoint_dir).resolve()
    digest = hashlib.sha256()
    files, hub_refs = _checkpoint_files(root)
    for ref in hub_refs:
        digest.update(f"hub:{ref}\n".encode())
    for folder, path in files:
        digest.update(str(path.relative_to(folder)).encode() + b"\0")
        _hash_file(digest, path)
    return digest.hexdigest()[:16]


# ----------------------------------------------------------------------------------------------------------------
# The hash manifest: every file's full sha256, written at save time, checked at load time when asked for.


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _file_hashes(root: Path) -> dict[str, str]:
    """sha256 of every file the checkpoint loads, keyed by its path relative to the checkpoint folder."""
    files, _ = _checkpoint_files(root)
    return {Path(os.path.relpath(path, root)).as_posix(): _sha256(path) for _, path in files}


def write_hashes(checkpoint_dir: str | Path) -> Path:
    """Write ``hashes.json`` (sha256 of every file the checkpoint loads, its local base model's included) once the
    checkpoint's files are complete; every code path that saves a checkpoint calls it last."""
    root = Path(checkpoint_dir).resolve()
    path = root / HASHES_NAME
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"algorithm": "sha256", "files": _file_hashes(root)}, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)
    return path


def verify_hashes(checkpoint_dir: str | Path) -> None:
    """Check every file the checkpoint loads against ``hashes.json``; ManifestError naming each file that differs,
    is missing or is not listed."""
    root = Path(checkpoint_dir).resolve()
    path = root / HASHES_NAME
    try:
        expected = json.loads(path.read_text())["files"]
    except FileNotFoundError:
        raise ManifestError(f"{root}: no {HASHES_NAME} to verify against (checkpoints saved by this code write one)")
    except (ValueError, KeyError, TypeError) as exc:
        raise ManifestError(f"{path}: unreadable hash manifest ({exc})") from exc
    actual = _file_hashes(root)
    problems = [f"{name}: contents differ from when it was saved" for name in sorted(expected.keys() & actual.keys())
                if expected[name] != actual[name]]
    problems += [f"{name}: missing" for name in sorted(expected.keys() - actual.keys())]
    problems += [f"{name}: not in {HASHES_NAME}" for name in sorted(actual.keys() - expected.keys())]
    if problems:
        raise ManifestError(f"{root}: checkpoint files fail verification: " + "; ".join(problems))
