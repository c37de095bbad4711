"""The server's settings: one dataclass, mapped one to one onto the command line (server/__main__.py)."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from planner.manifest import Manifest

API_KEY_ENV = "APIVOT_API_KEY"
MiB = 1 << 20

_DEVICE = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")
DTYPE_CHOICES = ("auto", "float32", "bfloat16", "float16")
# transformers' built-in kernels: sdpa (torch's scaled_dot_product_attention), eager (plain matmuls), flash attention
# 2 / 3 (their packages must be installed) and flex attention.
ATTN_IMPLEMENTATIONS = ("sdpa", "eager", "flash_attention_2", "flash_attention_3", "flex_attention")

_NAMED = re.compile(r"^(?P<name>[A-Za-z0-9][A-Za-z0-9._\-]*)=(?P<dir>.+)$")


@dataclass(frozen=True)
class CheckpointSpec:
    """One ``--checkpoint`` value: ``DIR`` (the planner takes the manifest's name) or ``NAME=DIR``."""

    path: Path
    name: Optional[str] = None

    @classmethod
    def parse(cls, text: str) -> "CheckpointSpec":
        match = _NAMED.match(text)
        if match and not Path(text).exists():
            return cls(path=Path(match["dir"]), name=match["name"])
        return cls(path=Path(text))


@dataclass
class ServerConfig:
    checkpoints: list[CheckpointSpec] = field(default_factory=list)
    host: str = "127.0.0.1"
    port: int = 8000
    api_key: Optional[str] = None  # when set, every route but /health needs "Authorization: Bearer <key>"
    max_body_bytes: int = 8 * MiB
    max_image_bytes: int = 6 * MiB  # decoded image file size
    max_image_pixels: int = 4096 * 4096
    queue_size: int = 16  # per planner: requests admitted (running + waiting); beyond it, 503 with Retry-After
    request_timeout_s: float = 120.0  # from arrival; past it, 504 (the planner gets it as its deadline)
    log_level: str = "info"
    torch_threads: Optional[int] = None  # torch intra-op threads, set before planners load (None: torch's default)
    compile_decode: bool = False  # model planners compile their decode step (one token, one visual thought) at warm-up (torch.compile)
    device: str = "auto"  # model planners' device: auto (cuda when present, else cpu), cpu, cuda, cuda:N
    dtype: str = "auto"  # model planners' weights: auto (bfloat16 on cuda, float32 on cpu), float32, bfloat16, float16
    attn_implementation: str = "sdpa"  # transformers' attention kernel of model planners

    def validate(self) -> None:
        limits = {
            "max_body_bytes": self.max_body_bytes,
            "max_image_bytes": self.max_image_bytes,
            "max_image_pixels": self.max_image_pixels,
            "queue_size": self.queue_size,
        }
        for name, value in limits.items():
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if self.torch_threads is not None and self.torch_threads < 1:
            raise ValueError(f"torch_threads must be >= 1, got {self.torch_threads}")
        if not self.request_timeout_s > 0:
            raise ValueError(f"request_timeout_s must be > 0, got {self.request_timeout_s}")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be in [0, 65535], got {self.port}")
        if self.api_key is not None and not self.api_key.strip():
            raise ValueError("api_key must not be empty")
        if not _DEVICE.match(self.device):
            raise ValueError(f"device must be auto, cpu, cuda or cuda:N, got {self.device!r}")
        if self.dtype not in DTYPE_CHOICES:
            raise ValueError(f"dtype must be one of {', '.join(DTYPE_CHOICES)}, got {self.dtype!r}")
        if self.attn_implementation not in ATTN_IMPLEMENTATIONS:
            raise ValueError(f"attn_implementation must be one of {', '.join(ATTN_IMPLEMENTATIONS)}, "
                             f"got {self.attn_implementation!r}")
        # Cheap checks of every checkpoint before anything loads: a manifest that reads, and unique planner names.
        names = [spec.name or Manifest.load(spec.path).name for spec in self.checkpoints]
        repeated = sorted({n for n in names if names.count(n) > 1})
        if repeated:
            raise ValueError(f"planner name(s) {', '.join(repeated)} given twice; name them with NAME=DIR")

    def model_options(self) -> dict:
        """What every model planner is loaded with (``ModelPlanner.from_checkpoint``'s keyword arguments)."""
        return {"compile_decode": self.compile_decode, "device": self.device, "dtype": self.dtype,
                "attn_implementation": self.attn_implementation}
