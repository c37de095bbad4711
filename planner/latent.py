"""The latent visual state H, the projection head f_phi and the visual targets Z_gt (seed §3.2, "Visual alignment").

A visual thought's latent visual state H (K x d) is the last-layer hidden states at its K ``<|vt_pad|>`` positions.
Training projects it into the frozen vision encoder's feature space, Z = f_phi(H) (K x d_E), and aligns Z with
Z_gt, the pooled features of the ground-truth future image. A checkpoint with ``latent_feedback = "projected"`` also
decodes with Z (``planner.decoding``). f_phi is saved next to the adapter as one safetensors file whose metadata
records its shape.

Z_gt (``encode_visual_targets``): E is the base model's frozen vision tower (``frozen_vision_encoder``) up to its
patch merger, i.e. its ``pooler_output``: one row per merged 2 x 2 patch block, already in the language model's
width (d_E = d for Qwen3-VL), which is what Stage 1 and the oracle mode write in place of the pads. DeepStack
features are not part of a thought. Pooling is 2-D over the merged grid (rows in raster order) to a fixed
sqrt(K) x sqrt(K) grid, so target k always covers the same region of the image.
"""

from __future__ import annotations

import base64
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import math

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from apivot_client.models import Latent

_METADATA_KEY = "apivot.projection_head"


class ProjectionHeadError(ValueError):
    """A projection-head file that cannot be loaded, with the reason."""


@dataclass(frozen=True)
class ProjectionHeadConfig:
    in_features: int  # d: the language model's hidden size
    out_features: int  # d_E: the vision encoder's feature size (its merger output, = d for Qwen3-VL)
    hidden_features: Optional[int] = None  # None: one linear map; else Linear -> GELU -> Linear


class ProjectionHead(nn.Module):
    """f_phi: R^d -> R^{d_E}, applied to each of the K latent tokens independently."""

    def __init__(self, config: ProjectionHeadConfig):
        super().__init__()
        self.config = config
        if config.hidden_features is None:
            self.net = nn.Sequential(nn.Linear(config.in_features, config.out_features))
        else:
            self.net = nn.Sequential(
                nn.Linear(config.in_features, config.hidden_features),
                nn.GELU(),
                nn.Linear(config.hidden_features, config.out_features),
            )

    def forward(self, latent_state: torch.Tensor) -> torch.Tensor:
        """[..., K, d] -> [..., K, d_E]."""
        return self.net(latent_state)


def save_projection_head(head: ProjectionHead, path: str | Path) -> Path:
    """Write f_phi as safetensors (float32), its config in the metadata; written to a temp name, then renamed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {name: t.detach().to("cpu", torch.float32).contiguous() for name, t in head.state_dict().items()}
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    save_file(tensors, str(tmp), metadata={_METADATA_KEY: json.dumps(asdict(head.config))})
    tmp.replace(path)
    return path


def load_projection_head(path: str | Path, device: str | torch.device = "cpu") -> ProjectionHead:
    """Read f_phi back; a missing, corrupt or mismatched file raises ProjectionHeadError naming the problem."""
    path = Path(path)
    if not path.is_file():
        raise ProjectionHeadError(f"{path}: projection head file not found")
    try:
        with safe_open(str(path), framework="pt") as fh:
            metadata = fh.metadata() or {}
        tensors = load_file(str(path))
    except (SafetensorError, OSError) as exc:
        raise ProjectionHeadError(f"{path}: not a readable safetensors file ({exc})") from exc
    if _METADATA_KEY not in metadata:
        raise ProjectionHeadError(f"{path}: no {_METADATA_KEY!r} metadata (not written by save_projection_head)")
    try:
        config = ProjectionHeadConfig(**json.loads(metadata[_METADATA_KEY]))
    except (TypeError, ValueError) as exc:
        raise ProjectionHeadError(f"{path}: bad projection head metadata ({exc})") from exc
    head = ProjectionHead(config)
    try:
        head.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        raise ProjectionHeadError(f"{path}: weights do not match {config} ({exc})") from exc
    return head.to(device).eval()


def encode_latent(latent_state: torch.Tensor, step: Optional[int] = None) -> Latent:
    """H (K x d) as the wire's little-endian float32 base64."""
    if latent_state.ndim != 2:
        raise ValueError(f"latent state must be K x d, got shape {tuple(latent_state.shape)}")
    array = latent_state.detach().to("cpu", torch.float32).numpy().astype("<f4", copy=False)
    return Latent(step=step, shape=tuple(array.shape), data=base64.b64encode(array.tobytes()).decode("ascii"))


def decode_latent(latent: Latent) -> np.ndarray:
    """The wire form back to a K x d float32 array."""
    raw = base64.b64decode(latent.data)
    k, d = latent.shape
    if len(raw) != k * d * 4:
        raise ValueError(f"latent data has {len(raw)} bytes, expected {k * d * 4} for shape {latent.shape}")
    return np.frombuffer(raw, dtype="<f4").reshape(k, d).copy()


# ----------------------------------------------------------------------------------------------------------------
# Visual targets


def pool_to_grid(features: torch.Tensor, grid_hw: tuple[int, int], k: int) -> torch.Tensor:
    """[h*w, d_E] merged-patch features in raster order -> [K, d_E] by adaptive average pooling to sqrt K x sqrt K."""
    h, w = grid_hw
    side = math.isqrt(k)
    grid = features.float().T.reshape(1, -1, h, w)  # [1, d_E, h, w]
    pooled = F.adaptive_avg_pool2d(grid, (side, side))  # [1, d_E, side, side]
    return pooled.flatten(2)[0].T.contiguous()  # [K, d_E], row-major over the grid


FROZEN_ENCODER_ATTR = "_apivot_frozen_vision_encoder"  # set by planner.modeling.apply_adapter when it merges


def frozen_vision_encoder(model) -> torch.nn.Module:
    """E, the base model's own vision tower: what Z_gt is encoded with, whatever the adapter trained.

    A checkpoint trained with ``train_vision_tower`` (LoRA) reads its observations through a trained copy of the
    tower (PEFT ``modules_to_save``) and keeps E beside it: unmerged, as the copy's ``original_module``; merged, as
    the attribute ``apply_adapter`` leaves on the model. Every other model's tower is E itself."""
    kept = getattr(model, FROZEN_ENCODER_ATTR, None)
    if kept is not None:
        return kept
    visual = model.model.visual
    return getattr(visual, "original_module", visual)


@torch.no_grad()
def encode_visual_targets(model, processor, images: list[Image.Image], *, k: int, size: Optional[int]) -> torch.Tensor:
    """Z_gt of each image: [n, K, d_E] float32 on the cpu (the tower runs in the model's dtype, in eval mode).

    ``size``: resize each image to this square first (a run's ``visual_target_size``); None keeps the image's size.
    """
    vision = frozen_vision_encoder(model)
    merge = vision.spatial_merge_size
    device, dtype = next(vision.parameters()).device, next(vision.parameters()).dtype
    if not images:
        return torch.empty(0, k, model.config.vision_config.out_hidden_size)
    if size is not None:
        images = [im.resize((size, size), Image.Resampling.BICUBIC) for im in images]
    was_training = vision.training
    vision.eval()
    try:
        pixels = processor.image_processor(images=images, return_tensors="pt")
        grid = pixels["image_grid_thw"].to(device)  # [n, 3]: (t, h, w) in patches
        merged = vision(pixels["pixel_values"].to(device, dtype), grid_thw=grid).pooler_output  # [sum h*w / merge^2, d_E]
    finally:
        vision.train(was_training)
    features = torch.split(merged, (grid.prod(-1) // merge**2).tolist())
    out = []
    for feats, (t, h, w) in zip(features, grid.tolist()):
        if t != 1:
            raise ValueError(f"an image encoded to {t} temporal patches; expected 1")
        out.append(pool_to_grid(feats, (h // merge, w // merge), k).cpu())
    return torch.stack(out)
