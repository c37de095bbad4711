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
    max_batch_size: int = 1  # model planners: calls decoded together in one batch (planner.batching); 1: one at a time
    compile_decode: bool = False  # model planners compile their decode step (one token, one visual thought) at warm-up (torch.compile)
    device: str = "auto"  # model planners' device: auto (cuda when present, else cpu), cpu, cuda, cuda:N
    dtype: str = "auto"  # model planners' weights: auto (bfloat16 on cuda, float32 on cpu), float32, bfloat16, float16
    attn_implementation: str = "sdpa"  # transformers' attention kernel of model planners
    share_base: bool = False  # model planners naming the same base load it once, their adapters unmerged
    # Bounded work per request and per connection (docs/api.md, "Limits").
    max_prompt_tokens: Optional[int] = None  # model planners: None = the model's context less the request's max_new_tokens
    decode_workers: int = 2  # images decoded at once, all planners together (after admission)
    header_timeout_s: float = 10.0  # a request's headers must arrive within this (408, connection closed)
    body_timeout_s: float = 30.0  # ... and its body within this after them (408)
    keep_alive_s: float = 5.0  # an idle kept-alive connection is closed after this
    max_connections: int = 256  # open connections (uvicorn's limit_concurrency: a plain-text 503 beyond it)
    shutdown_grace_s: float = 10.0  # on SIGTERM: time admitted calls get to finish; the rest get 503 shutting_down
    verify_checkpoints: bool = False  # check weight files against the hash manifest written at save time
    heap_trim_s: float = 2.0  # every so often while plan calls end, free heap pages go back to the OS (0: never)

    def validate(self) -> None:
        limits = {
            "max_body_bytes": self.max_body_bytes,
            "max_image_bytes": self.max_image_bytes,
            "max_image_pixels": self.max_image_pixels,
            "queue_size": self.queue_size,
            "decode_workers": self.decode_workers,
            "max_batch_size": self.max_batch_size,
            "max_connections": self.max_connections,
        }
        for name, value in limits.items():
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if self.torch_threads is not None and self.torch_threads < 1:
            raise ValueError(f"torch_threads must be >= 1, got {self.torch_threads}")
        if self.max_prompt_tokens is not None and self.max_prompt_tokens < 1:
            raise ValueError(f"max_prompt_tokens must be >= 1, got {self.max_prompt_tokens}")
        durations = {
            "request_timeout_s": self.request_timeout_s,
            "header_timeout_s": self.header_timeout_s,
            "body_timeout_s": self.body_timeout_s,
            "keep_alive_s": self.keep_alive_s,
        }
        for name, value in durations.items():
            if not 0 < value < float("inf"):
                raise ValueError(f"{name} must be a number of seconds > 0, got {value}")
        if not 0 <= self.shutdown_grace_s < float("inf"):
            raise ValueError(f"shutdown_grace_s must be a number of seconds >= 0, got {self.shutdown_grace_s}")
        if not 0 <= self.heap_trim_s < float("inf"):
            raise ValueError(f"heap_trim_s must be a number of seconds >= 0 (0: never), got {self.heap_trim_s}")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be in [0, 65535], got {self.port}")
        if self.api_key is not None:
            check_api_key(self.api_key)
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
                "attn_implementation": self.attn_implementation, "max_prompt_tokens": self.max_prompt_tokens,
                "max_batch_size": self.max_batch_size}

# A bearer token as RFC 6750 allows it, but any printable ASCII but the space: what a client can send in a header.
_API_KEY = re.compile(r"^[\x21-\x7e]+$")


def check_api_key(key: str) -> None:
    """Refuse a key no client could ever match (the key itself is never echoed: it is a secret)."""
    if not key.strip():
        raise ValueError("api_key must not be empty")
    if key != key.strip():
        raise ValueError("api_key has leading or trailing whitespace; a bearer token cannot carry it")
    for position, char in enumerate(key, start=1):
        if not _API_KEY.match(char):
            kind = "whitespace" if char.isspace() else ("a control character" if ord(char) < 32 or ord(char) == 127
                                                       else "not ASCII")
            raise ValueError(f"api_key character {position} is {kind} (U+{ord(char):04X}); use printable ASCII only")
