"""Visual targets Z_gt (seed §3.2, "Visual alignment") of a training run: each future image through the model's own
frozen vision encoder, average-pooled to K features (``planner.latent.encode_visual_targets``, which the runtime's
oracle mode uses too, so training targets and oracle latents are the same function).

The targets of a dataset are computed once and kept in one safetensors file per encoder identity (a digest of the
vision tower's weights and config, the image processor's settings, K and the resize), keyed by each image's real path,
size and modification time; a run encodes only images the file does not hold yet.

Shapes: K latent tokens, d_E feature size, (h, w) merged grid of one image.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Iterable, Optional

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from planner.latent import encode_visual_targets, frozen_vision_encoder

from .collator import load_image

STORE_DTYPE = torch.float16  # 2 bytes per feature: 128 KiB per image on the 8B (16 x 4096)


def image_key(path: str | Path) -> str:
    """An image's identity in the cache: its real path (variants link their source's images), size and mtime."""
    real = Path(path).resolve()
    stat = real.stat()
    return f"{real}|{stat.st_size}|{stat.st_mtime_ns}"


def encoder_fingerprint(model, processor, k: int, size: Optional[int]) -> str:
    """A digest of everything Z_gt depends on: the vision tower's weights and config, the image processor, K, size."""
    digest = hashlib.sha256()
    vision = frozen_vision_encoder(model)
    digest.update(json.dumps(vision.config.to_dict(), sort_keys=True, default=str).encode())
    digest.update(json.dumps(processor.image_processor.to_dict(), sort_keys=True, default=str).encode())
    digest.update(f"k={k};size={size}".encode())
    with torch.no_grad():
        for name, tensor in sorted(vision.state_dict().items()):
            digest.update(name.encode())
            digest.update(tensor.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    return digest.hexdigest()[:20]


@torch.no_grad()
def encode_images(model, processor, paths: list[Path], *, k: int, size: Optional[int], batch_size: int = 8):
    """Z_gt of each image file: [n, K, d_E] float32 (``planner.latent.encode_visual_targets`` on the decoded images)."""
    out = []
    for start in range(0, len(paths), batch_size):
        images = [load_image(p) for p in paths[start : start + batch_size]]
        out.append(encode_visual_targets(model, processor, images, k=k, size=size))
    return torch.cat(out) if out else torch.empty(0, k, model.config.vision_config.out_hidden_size)


class VisualTargets:
    """Z_gt by image path, held in memory as float32 [K, d_E] tensors."""

    def __init__(self, table: dict[str, torch.Tensor]):
        self.table = table
        self._keys: dict[str, str] = {}

    def __len__(self) -> int:
        return len(self.table)

    def __call__(self, path) -> torch.Tensor:
        path = str(path)
        key = self._keys.get(path)
        if key is None:
            key = self._keys[path] = image_key(path)
        try:
            return self.table[key].float()
        except KeyError:
            raise KeyError(f"no visual target for {path}: it was not encoded for this run") from None


def cache_file(cache_dir: Path, fingerprint: str) -> Path:
    return Path(cache_dir) / f"z_gt-{fingerprint}.safetensors"


def read_cache(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        return {}
    with safe_open(str(path), framework="pt") as fh:
        return {key: fh.get_tensor(key) for key in fh.keys()}


def write_cache(path: Path, table: dict[str, torch.Tensor], fingerprint: str) -> None:
    """All of ``table`` under ``path``, through a temporary name, so a reader never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tensors = {key: t.to(STORE_DTYPE).contiguous() for key, t in table.items()}
    save_file(tensors, str(tmp), metadata={"apivot.z_gt": fingerprint})
    os.replace(tmp, path)


def build_visual_targets(
    model,
    processor,
    paths: Iterable[Path],
    *,
    k: int,
    size: Optional[int],
    cache_dir: Path,
    encode: bool = True,
    progress=None,
) -> VisualTargets:
    """Z_gt for every path: read from the cache, the missing ones encoded (when ``encode``) and added to it.

    Only one process of a multi-GPU run encodes (``encode=True``); the others read the file it wrote.
    """
    fingerprint = encoder_fingerprint(model, processor, k, size)
    path = cache_file(cache_dir, fingerprint)
    table = read_cache(path)
    wanted = {image_key(p): Path(p) for p in paths}
    missing = [key for key in wanted if key not in table]
    if missing and encode:
        batch = 64
        for start in range(0, len(missing), batch):
            keys = missing[start : start + batch]
            z = encode_images(model, processor, [wanted[key] for key in keys], k=k, size=size)
            table.update({key: z_i.to(STORE_DTYPE) for key, z_i in zip(keys, z)})
            if progress is not None:
                progress(len(keys))
        write_cache(path, table, fingerprint)
    elif missing:
        raise FileNotFoundError(f"{path} lacks {len(missing)} visual targets (the main process should have written them)")
    return VisualTargets({key: table[key] for key in wanted})
