"""Qwen3-VL model folders with random weights, at the published sizes: the 8B without a hub download.

``write_random_base`` lays out a folder as the hub's ``Qwen/Qwen3-VL-8B-Instruct`` has it — ``config.json``,
sharded ``model-0000i-of-0000n.safetensors`` with their index, the real tokenizer, image-processor and generation
settings (``planner.qwen_tokenizer``) — from a published ``config.json`` (configs/qwen3-vl-8b), optionally with its
depth cut (``cut_depth``): every width, the 151,936-row vocabulary, the untied head, the rope sections, the
patch/merge sizes and DeepStack stay the 8B's, so what tiny widths hide (vocab rows, dtype casts, cache sizes,
DeepStack indexes) is exercised at the real sizes on a CPU.

The weights never exist in memory as a whole model: the model is built on the meta device, and each module is
materialised, initialised by the model's own ``_init_weights`` (normal(0, 0.02) linear and embedding weights, unit
norms, zero biases), cast to ``dtype`` and set aside for its shard; a shard is written once it holds ``shard_bytes``
and its modules are dropped. fp32 exists for one module at a time (initialising in fp32 and casting is ~2x faster
on a CPU than bf16's normal_), so the peak is about one shard plus the largest module (the 8B's embedding:
1.2 GB bf16 + 2.5 GB fp32 for a moment). The folder is written under a temporary name and renamed, so a folder
under the final name is complete.

``write_random_checkpoint`` adds what makes it a planner checkpoint (``planner.json``, ``f_phi.safetensors``),
served and trained as any other. The weights are random: the output of such a model is arbitrary text.

CLI::

    python -m planner.random_base --out /work/big/qwen3-vl-8b-random                    (the full 8B, ~17.5 GB)
    python -m planner.random_base --out DIR --text-layers 2 --vision-layers 4           (full width, cut depth)
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional, Sequence

import torch
from safetensors.torch import save_file
from torch import nn
from transformers import PreTrainedModel, Qwen3VLConfig, Qwen3VLForConditionalGeneration

from .latent import ProjectionHead, ProjectionHeadConfig, save_projection_head
from .manifest import Manifest
from .qwen_tokenizer import build_processor, write_processor_files

REPO = Path(__file__).resolve().parent.parent
QWEN3_VL_8B = REPO / "configs" / "qwen3-vl-8b"
UNTRAINED_NOTE = (
    "UNTRAINED: random weights at Qwen3-VL's published sizes (planner.random_base) with the real tokenizer. It "
    "exercises the whole pipeline at full width; its output is arbitrary text, not a plan."
)
SHARD_BYTES = 2 << 30


def cut_depth(config: Qwen3VLConfig, text_layers: Optional[int] = None,
              vision_layers: Optional[int] = None) -> Qwen3VLConfig:
    """``config`` with fewer text decoder layers and/or vision blocks, every width unchanged.

    DeepStack stays valid: the ViT level feeding text layer j is the one at the same relative depth of the cut tower
    (the 8B's [8, 16, 24] of 27 blocks become [1, 2, 3] of 4), and only as many levels are kept as there are text
    layers to receive them (the text model adds level j after its layer j and ignores the rest).
    """
    config = Qwen3VLConfig.from_dict(config.to_dict())
    text, vision = config.text_config, config.vision_config
    if text_layers is not None:
        if not 1 <= text_layers <= text.num_hidden_layers:
            raise ValueError(f"text_layers must be in [1, {text.num_hidden_layers}], got {text_layers}")
        text.num_hidden_layers = text_layers
    if vision_layers is not None:
        if not 1 <= vision_layers <= vision.depth:
            raise ValueError(f"vision_layers must be in [1, {vision.depth}], got {vision_layers}")
        vision.deepstack_visual_indexes = [index * vision_layers // vision.depth
                                           for index in vision.deepstack_visual_indexes]
        vision.depth = vision_layers
    levels = vision.deepstack_visual_indexes[: text.num_hidden_layers]
    if len(set(levels)) != len(levels) or any(not 0 <= i < vision.depth for i in levels):
        raise ValueError(f"DeepStack levels {levels} do not fit a {vision.depth}-block vision tower; keep more blocks")
    vision.deepstack_visual_indexes = levels
    return config


@dataclass(frozen=True)
class _Entry:
    """A module's own weights (not its children's), as they are named in the state dict."""

    owner: PreTrainedModel  # the (sub)model whose _init_weights initialises it
    module: nn.Module
    names: tuple[tuple[str, str], ...]  # (state-dict name, attribute name)
    nbytes: int


def _entries(model: PreTrainedModel, dtype: torch.dtype) -> Iterator[_Entry]:
    """Every module holding weights, in state-dict order, with the submodel that initialises it; shared weights once."""
    seen: set[int] = set()

    def walk(module: nn.Module, prefix: str, owner: PreTrainedModel):
        owner = module if isinstance(module, PreTrainedModel) else owner
        names, nbytes = [], 0
        for attr, tensor in [*module.named_parameters(recurse=False),
                             *((n, b) for n, b in module.named_buffers(recurse=False)
                               if n not in module._non_persistent_buffers_set)]:
            if id(tensor) in seen:
                continue
            seen.add(id(tensor))
            names.append((prefix + attr, attr))
            nbytes += tensor.numel() * (dtype.itemsize if tensor.is_floating_point() else tensor.element_size())
        if names:
            yield _Entry(owner, module, tuple(names), nbytes)
        for child_name, child in module.named_children():
            yield from walk(child, f"{prefix}{child_name}.", owner)

    yield from walk(model, "", model)


def _shards(entries: list[_Entry], shard_bytes: int) -> list[list[_Entry]]:
    shards: list[list[_Entry]] = [[]]
    size = 0
    for entry in entries:
        if shards[-1] and size + entry.nbytes > shard_bytes:
            shards.append([])
            size = 0
        shards[-1].append(entry)
        size += entry.nbytes
    return shards


@torch.no_grad()
def _materialise(entry: _Entry, dtype: torch.dtype, device: torch.device) -> dict[str, torch.Tensor]:
    """The entry's weights, initialised (fp32, on ``device``), cast and on the cpu; the module goes back to meta."""
    module = entry.module
    for attr, tensor in [*module._parameters.items(), *module._buffers.items()]:
        if tensor is not None and any(attr == a for _, a in entry.names):
            real = torch.empty(tensor.shape, dtype=torch.float32 if tensor.is_floating_point() else tensor.dtype,
                               device=device)
            if isinstance(tensor, nn.Parameter):
                module._parameters[attr] = nn.Parameter(real, requires_grad=False)
            else:
                module._buffers[attr] = real
    entry.owner._init_weights(module)
    out = {}
    for name, attr in entry.names:
        tensor = module._parameters[attr] if attr in module._parameters else module._buffers[attr]
        out[name] = (tensor.to(dtype) if tensor.is_floating_point() else tensor).to("cpu").contiguous()
    module.to_empty(device="meta", recurse=False)
    return out


def write_random_base(
    out_dir: str | Path,
    model_config: str | Path | Qwen3VLConfig = QWEN3_VL_8B,
    *,
    text_layers: Optional[int] = None,
    vision_layers: Optional[int] = None,
    dtype: torch.dtype = torch.bfloat16,
    image_size: Optional[int] = None,
    seed: int = 0,
    shard_bytes: int = SHARD_BYTES,
    init_device: str | torch.device = "cpu",
    overwrite: bool = False,
    log=print,
) -> Path:
    """Write a Qwen3-VL model folder with random weights to ``out_dir`` (see the module docstring); returns it.

    ``model_config``: a folder or file with a published ``config.json`` (default: the 8B's) or a config;
    ``image_size``: resize every image to that square instead of Qwen3-VL's dynamic resolution; ``init_device``:
    where the random values are drawn (a GPU draws the 8B's in seconds, a CPU core in minutes).
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise FileExistsError(f"{out_dir} already exists (pass overwrite=True / --overwrite to replace it)")
    config = model_config if isinstance(model_config, Qwen3VLConfig) else Qwen3VLConfig.from_pretrained(model_config)
    config = cut_depth(config, text_layers, vision_layers)
    processor = build_processor(image_size)
    if len(processor.tokenizer) > config.text_config.vocab_size:
        raise ValueError(f"the tokenizer has {len(processor.tokenizer)} tokens, the model only "
                         f"{config.text_config.vocab_size} embedding rows")
    started = time.perf_counter()
    torch.manual_seed(seed)
    with torch.device("meta"):
        model = Qwen3VLForConditionalGeneration._from_config(config, dtype=dtype)
    entries = list(_entries(model, dtype))
    shards = _shards(entries, shard_bytes)
    total = sum(e.nbytes for e in entries)
    tmp = out_dir.with_name(f".{out_dir.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        weight_map: dict[str, str] = {}
        for index, shard in enumerate(shards, start=1):
            name = f"model-{index:05d}-of-{len(shards):05d}.safetensors"
            tensors: dict[str, torch.Tensor] = {}
            for entry in shard:
                tensors.update(_materialise(entry, dtype, torch.device(init_device)))
            save_file(tensors, str(tmp / name), metadata={"format": "pt"})
            weight_map.update(dict.fromkeys(tensors, name))
            log(f"wrote {name} ({sum(t.nbytes for t in tensors.values()) / 2**30:.2f} GiB, "
                f"{time.perf_counter() - started:.0f} s)")
            del tensors
        index_file = {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}
        (tmp / "model.safetensors.index.json").write_text(json.dumps(index_file, indent=2) + "\n")
        config.save_pretrained(tmp)
        write_processor_files(tmp, processor)
        if out_dir.exists():
            shutil.rmtree(out_dir)
        tmp.rename(out_dir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    n_params = sum(e.nbytes for e in entries) // dtype.itemsize
    log(f"{out_dir}: {n_params / 1e9:.2f} B parameters ({total / 2**30:.2f} GiB {str(dtype).split('.')[-1]}) in "
        f"{time.perf_counter() - started:.0f} s")
    return out_dir


def write_random_checkpoint(
    out_dir: str | Path,
    model_config: str | Path | Qwen3VLConfig = QWEN3_VL_8B,
    *,
    name: str = "qwen3-vl-8b-random",
    num_latent_tokens: int = 16,
    overwrite: bool = False,
    **base_options,
) -> Path:
    """A planner checkpoint around a random base: ``planner.json``, ``base/`` (``write_random_base``) and a random
    f_phi (one linear map d -> d_E). planner.json is written last, so the folder is a checkpoint once complete."""
    out_dir = Path(out_dir)
    if (out_dir / "planner.json").exists() and not overwrite:
        raise FileExistsError(f"{out_dir} already holds a checkpoint (pass overwrite=True / --overwrite)")
    (out_dir / "planner.json").unlink(missing_ok=True)
    base = write_random_base(out_dir / "base", model_config, overwrite=True, **base_options)
    config = Qwen3VLConfig.from_pretrained(base)
    head = ProjectionHead(ProjectionHeadConfig(config.text_config.hidden_size, config.vision_config.out_hidden_size))
    save_projection_head(head, out_dir / "f_phi.safetensors")
    Manifest(name=name, kind="model", base_model="base", projection_head="f_phi.safetensors",
             num_latent_tokens=num_latent_tokens, prompt_style="apivot", notes=UNTRAINED_NOTE).save(out_dir)
    return out_dir


def main(argv: Optional[Sequence[str]] = None) -> None:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m planner.random_base", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="checkpoint folder (planner.json, base/, f_phi)")
    parser.add_argument("--config", type=Path, default=QWEN3_VL_8B, help="published config.json or its folder")
    parser.add_argument("--text-layers", type=int, default=None, help="cut the text model to this many layers")
    parser.add_argument("--vision-layers", type=int, default=None, help="cut the vision tower to this many blocks")
    parser.add_argument("--dtype", choices=["bfloat16", "float16", "float32"], default="bfloat16")
    parser.add_argument("--image-size", type=int, default=None, help="resize every image to this square")
    parser.add_argument("--name", default="qwen3-vl-8b-random", help="the checkpoint's planner name")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--overwrite", action="store_true", help="replace an existing checkpoint")
    args = parser.parse_args(argv)
    try:
        write_random_checkpoint(args.out, args.config, name=args.name, text_layers=args.text_layers,
                                vision_layers=args.vision_layers, dtype=getattr(torch, args.dtype),
                                image_size=args.image_size, seed=args.seed, overwrite=args.overwrite)
    except (FileExistsError, ValueError, OSError) as exc:
        parser.exit(2, f"error: {exc}\n")
    print(f"wrote {args.out} (serve it: python -m server --checkpoint {args.out} --dtype {args.dtype})")


if __name__ == "__main__":
    main()
