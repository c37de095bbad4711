"""Load a Qwen3-VL planner: base model, processor, visual-thought tokens and the PEFT adapter.

The same functions load the tiny checkpoints built by ``planner.tiny`` and ``Qwen/Qwen3-VL-8B-Instruct``: nothing
here knows a token id or a size; ids come from the tokenizer, sizes from the model config.

Visual thoughts use three NEW tokens ``<|vt_start|>``, ``<|vt_pad|>``, ``<|vt_end|>``, never Qwen's own image
tokens: the processor expands every ``<|image_pad|>`` into an image, and M-RoPE and DeepStack treat those positions
as image patches. The new tokens are plain text to the model (``mm_token_type_ids`` 0, 1-D positions). On the 8B
they fall into the embedding rows the tokenizer leaves unused (151669..151935), so the matrix is never resized.

Shapes: d = text hidden size, V = embedding rows (>= len(tokenizer)).
"""

from __future__ import annotations

import copy
import itertools
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import torch
from tokenizers import AddedToken
from transformers import Qwen3VLForConditionalGeneration, Qwen3VLProcessor
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

from .latent import FROZEN_ENCODER_ATTR, ProjectionHead, frozen_vision_encoder, load_projection_head
from .manifest import Manifest, ManifestError, VisualThoughtTokens, resolve_ref

log = logging.getLogger(__name__)

THINK_OPEN, THINK_CLOSE = "<think>", "</think>"


class ModelLoadError(RuntimeError):
    """A base model, processor or adapter that cannot be loaded, with the reason and what to do about it."""


class ImageTextProcessor(Qwen3VLProcessor):
    """``Qwen3VLProcessor`` for image + text only.

    transformers 5.27 cannot build a Qwen3VLProcessor without a video processor (its class check needs torchvision,
    and ``None`` is rejected), and the planner never sees video. Dropping ``video_processor`` from the signature
    makes it an optional part; chat template, image-token expansion and ``mm_token_type_ids`` are Qwen3VLProcessor's.
    """

    def __init__(self, image_processor=None, tokenizer=None, chat_template=None, **kwargs):
        super().__init__(image_processor, tokenizer, None, chat_template=chat_template, **kwargs)


@dataclass(frozen=True)
class VisualThoughtTokenIds:
    start: int
    pad: int
    end: int

    def span(self, k: int) -> list[int]:
        """One visual thought as ids: start, K pads, end (K + 2 tokens)."""
        return [self.start] + [self.pad] * k + [self.end]

    def as_tuple(self) -> tuple[int, int, int]:
        return (self.start, self.pad, self.end)


DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def select_device(device: Optional[str | torch.device] = None, dtype: Optional[str | torch.dtype] = None):
    """cuda + bfloat16 when a GPU is present, else cpu + float32; either can be forced (``None`` or ``"auto"``: the
    default; a dtype by name: float32, bfloat16, float16)."""
    if device is None or device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ModelLoadError(f"device {device} asked for, but torch sees no CUDA GPU (torch {torch.__version__}, "
                             f"CUDA build: {torch.version.cuda or 'none'})")
    if dtype is None or dtype == "auto":
        dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    elif isinstance(dtype, str):
        if dtype not in DTYPES:
            raise ValueError(f"dtype must be auto or one of {', '.join(DTYPES)}, got {dtype!r}")
        dtype = DTYPES[dtype]
    return device, dtype


def require_local_or_cached(ref: str) -> None:
    """A reference that is neither a folder nor a hub id in the local Hugging Face cache fails here, with one error
    that names the cache it looked in and how to fill it (nothing is downloaded unless asked)."""
    if Path(ref).is_dir():
        return
    from huggingface_hub import constants, try_to_load_from_cache
    from huggingface_hub.errors import HFValidationError

    try:
        cached = try_to_load_from_cache(ref, "config.json")
    except HFValidationError:  # not a hub id at all: a path that does not exist
        raise ModelLoadError(f"{ref!r} is not a folder (nothing exists at {Path(ref).resolve()}) and not a hub id")
    if not isinstance(cached, str):
        folder = Path(constants.HF_HUB_CACHE) / f"models--{ref.replace('/', '--')}"
        raise ModelLoadError(
            f"{ref!r} is not a local folder and is not in the Hugging Face cache ({folder} has no snapshot with a "
            f"config.json; the cache is {constants.HF_HUB_CACHE}, set by HF_HUB_CACHE or HF_HOME). Fill it with "
            f"`hf download {ref}` where the hub is reachable (then copy that cache folder here, or point HF_HUB_CACHE "
            f"at it), or name a local model folder instead; nothing is downloaded unless allow_download is set"
        )


def _not_found(ref: str, what: str, exc: Exception) -> ModelLoadError:
    where = "the folder exists but is incomplete" if Path(ref).exists() else "the hub could not provide it"
    return ModelLoadError(f"cannot load the {what} from {ref!r}: {where} ({type(exc).__name__}: {exc})")


def load_processor(ref: str, *, allow_download: bool = False) -> ImageTextProcessor:
    """Processor (PIL image processor, tokenizer, chat template) from a local folder or a cached hub id."""
    if not allow_download:
        require_local_or_cached(ref)
    try:
        image_processor = Qwen2VLImageProcessorPil.from_pretrained(ref, local_files_only=not allow_download)
        return ImageTextProcessor.from_pretrained(
            ref, image_processor=image_processor, local_files_only=not allow_download
        )
    except (OSError, ValueError) as exc:
        raise _not_found(ref, "processor", exc) from exc


def load_base_model(
    ref: str,
    *,
    device: torch.device,
    dtype: torch.dtype,
    allow_download: bool = False,
    attn_implementation: Optional[str] = None,
) -> Qwen3VLForConditionalGeneration:
    """``attn_implementation``: transformers' attention kernel (sdpa, eager, flash_attention_2, ...; None: its
    default, sdpa where torch has it)."""
    if not allow_download:
        require_local_or_cached(ref)
    try:
        model = Qwen3VLForConditionalGeneration.from_pretrained(
            ref, dtype=dtype, device_map=str(device), local_files_only=not allow_download,
            attn_implementation=attn_implementation,
        )
    except (OSError, ValueError) as exc:
        raise _not_found(ref, "base model", exc) from exc
    return model.eval()


def visual_thought_token_ids(tokenizer, tokens: VisualThoughtTokens = VisualThoughtTokens()) -> VisualThoughtTokenIds:
    """Ids of the three visual-thought tokens; each must be one token of the tokenizer's vocabulary."""
    ids = []
    for text in (tokens.start, tokens.pad, tokens.end):
        token_id = tokenizer.convert_tokens_to_ids(text)
        if token_id is None or token_id == tokenizer.unk_token_id or tokenizer.convert_ids_to_tokens(token_id) != text:
            raise ModelLoadError(f"visual-thought token {text!r} is not in the tokenizer's vocabulary")
        ids.append(token_id)
    return VisualThoughtTokenIds(*ids)


def add_visual_thought_tokens(
    model: Qwen3VLForConditionalGeneration, tokenizer, tokens: VisualThoughtTokens = VisualThoughtTokens()
) -> VisualThoughtTokenIds:
    """Make sure the tokenizer and the model know the visual-thought tokens; returns their ids.

    Tokens the tokenizer lacks are added as special tokens and their embedding (and lm_head) rows are initialised
    with ``init_visual_thought_rows``. Tokens already present keep their rows: those are trained. The embedding
    matrix only grows when the new ids do not fit in its unused rows, and never shrinks.
    """
    missing = [t for t in (tokens.start, tokens.pad, tokens.end) if t not in tokenizer.get_vocab()]
    if missing:
        known_rows = len(tokenizer)
        tokenizer.add_tokens([AddedToken(t, special=True, normalized=False) for t in missing], special_tokens=True)
    ids = visual_thought_token_ids(tokenizer, tokens)
    rows = model.get_input_embeddings().weight.shape[0]
    if max(ids.as_tuple()) >= rows:
        log.warning("growing the embedding matrix from %d rows to fit the visual-thought tokens", rows)
        model.resize_token_embeddings(max(ids.as_tuple()) + 1, pad_to_multiple_of=64, mean_resizing=False)
    if missing:
        init_visual_thought_rows(model, ids, known_rows=known_rows)
    return ids


@torch.no_grad()
def init_visual_thought_rows(model: Qwen3VLForConditionalGeneration, ids: VisualThoughtTokenIds, *, known_rows: int):
    """Give new visual-thought tokens a start that is not arbitrary noise.

    vt_start / vt_end copy the ``<|vision_start|>`` / ``<|vision_end|>`` rows (a delimiter of visual content);
    vt_pad is the mean of the ``known_rows`` rows the tokenizer used before. The same holds for the lm_head rows:
    vision_start is never a generation target in pretraining, so a fresh vt_start is rarely sampled until trained.
    """
    start_src, end_src = model.config.vision_start_token_id, model.config.vision_end_token_id
    embed, head = model.get_input_embeddings().weight, model.get_output_embeddings().weight
    for weight in [embed] if head is embed else [embed, head]:  # [V, d]; a tied head is the same tensor
        weight[ids.start] = weight[start_src]
        weight[ids.end] = weight[end_src]
        weight[ids.pad] = weight[:known_rows].float().mean(dim=0).to(weight.dtype)


def apply_adapter(model: Qwen3VLForConditionalGeneration, adapter_dir: str, *, merge: bool = True):
    """Load a PEFT LoRA adapter (``save_pretrained`` layout) onto the model; merged into the weights by default."""
    from peft import PeftModel

    if not (Path(adapter_dir) / "adapter_config.json").is_file():
        raise ModelLoadError(f"{adapter_dir}: not a PEFT adapter folder (no adapter_config.json)")
    try:
        peft_model = PeftModel.from_pretrained(model, adapter_dir, is_trainable=False)
    except (OSError, ValueError, RuntimeError, KeyError) as exc:
        raise ModelLoadError(f"cannot apply the adapter {adapter_dir}: {type(exc).__name__}: {exc}") from exc
    # Unmerged: the model itself, its targeted layers now LoRA layers that add B A x to the base's output.
    if not merge:
        return peft_model.get_base_model().eval()
    frozen_encoder = frozen_vision_encoder(peft_model.get_base_model())
    merged = peft_model.merge_and_unload().eval()
    if merged.model.visual is not frozen_encoder:
        # The adapter trained a copy of the vision tower; E stays for Z_gt (oracle latents). Not a registered
        # submodule, so it is in neither the state dict nor the parameter count.
        object.__setattr__(merged, FROZEN_ENCODER_ATTR, frozen_encoder)
    return merged


def shared_copy(model: torch.nn.Module) -> torch.nn.Module:
    """A module tree of its own over the same parameter and buffer tensors: an adapter injected into the copy (its
    LoRA layers, its own embedding rows) stays out of the original and out of every other copy."""
    memo = {id(t): t for t in itertools.chain(model.parameters(), model.buffers())}
    return copy.deepcopy(model, memo)


class SharedBases:
    """Base models loaded once for all the checkpoints that name them (``--share-base``).

    Each planner gets ``shared_copy`` of the base and applies its adapter unmerged, so N adapters over one 8B hold
    one copy of its weights plus N adapters (LoRA matrices, and the embedding / lm_head copies of an adapter that
    trains them); the price is the unmerged LoRA's extra matmuls at every step. A key says what makes two loads the
    same base: the resolved folder, device, dtype and attention kernel.
    """

    def __init__(self) -> None:
        self._models: dict[tuple, torch.nn.Module] = {}

    def get(self, key: tuple, load: Callable[[], torch.nn.Module]) -> torch.nn.Module:
        if key not in self._models:
            self._models[key] = load()
        else:
            log.info("base %s already loaded: sharing its weights", key[0])
        return shared_copy(self._models[key])

    def __len__(self) -> int:
        return len(self._models)


def stop_token_ids(model: Qwen3VLForConditionalGeneration, tokenizer) -> frozenset[int]:
    """End-of-turn ids: the generation config's eos ids (Qwen: <|im_end|>, <|endoftext|>) and the tokenizer's eos."""
    eos = getattr(model.generation_config, "eos_token_id", None)
    ids = set(eos if isinstance(eos, (list, tuple)) else [] if eos is None else [eos])
    if tokenizer.eos_token_id is not None:
        ids.add(tokenizer.eos_token_id)
    if not ids:
        raise ModelLoadError("neither the generation config nor the tokenizer names an end-of-sequence token")
    return frozenset(ids)


def check_processor_matches_model(processor: ImageTextProcessor, model: Qwen3VLForConditionalGeneration) -> None:
    """The processor's image tokens must be the ids the model scatters image features into."""
    config = model.config
    pairs = {
        "image_token_id": processor.image_token_id,
        "vision_start_token_id": processor.vision_start_token_id,
        "vision_end_token_id": processor.vision_end_token_id,
    }
    for key, processor_id in pairs.items():
        if getattr(config, key) != processor_id:
            raise ModelLoadError(
                f"processor and model disagree on {key}: tokenizer says {processor_id}, config says "
                f"{getattr(config, key)}"
            )
    patch = processor.image_processor.patch_size
    merge = processor.image_processor.merge_size
    vision = config.vision_config
    if (patch, merge) != (vision.patch_size, vision.spatial_merge_size):
        raise ModelLoadError(
            f"image processor patch/merge size ({patch}, {merge}) differ from the vision tower's "
            f"({vision.patch_size}, {vision.spatial_merge_size})"
        )


@dataclass
class PlannerModel:
    """Everything a checkpoint loads into: the model ready for inference and what decoding needs to know."""

    model: Qwen3VLForConditionalGeneration
    processor: ImageTextProcessor
    visual_thought_ids: VisualThoughtTokenIds
    num_latent_tokens: int  # K
    prompt_style: str
    prompt_template: str
    latent_feedback: str  # "none" | "projected"
    visual_target_size: Optional[int]
    stop_ids: frozenset[int]
    think_close_id: Optional[int]
    f_phi: Optional[ProjectionHead]
    device: torch.device
    dtype: torch.dtype
    base_ref: str
    adapter_ref: Optional[str]

    @property
    def tokenizer(self):
        return self.processor.tokenizer


def single_token_id(tokenizer, text: str) -> Optional[int]:
    """The id of ``text`` when the tokenizer has it as one token, else None."""
    token_id = tokenizer.convert_tokens_to_ids(text)
    if token_id is None or token_id == tokenizer.unk_token_id:
        return None
    return token_id if tokenizer.convert_ids_to_tokens(token_id) == text else None


def load_planner_model(
    checkpoint_dir: str | Path,
    manifest: Optional[Manifest] = None,
    *,
    device: Optional[str | torch.device] = None,
    dtype: Optional[str | torch.dtype] = None,
    allow_download: bool = False,
    attn_implementation: Optional[str] = None,
    bases: Optional[SharedBases] = None,
) -> PlannerModel:
    """Load a checkpoint for inference: base -> visual-thought tokens -> adapter (merged) -> f_phi. With ``bases``,
    the base comes from there (loaded once for every checkpoint that names it) and the adapter stays unmerged."""
    checkpoint_dir = Path(checkpoint_dir)
    manifest = manifest or Manifest.load(checkpoint_dir)
    if manifest.kind != "model" or not manifest.base_model:
        raise ManifestError(f"{checkpoint_dir}: a model checkpoint needs kind 'model' and a base_model")
    device, dtype = select_device(device, dtype)
    base_ref = resolve_ref(checkpoint_dir, manifest.base_model)
    processor_ref = resolve_ref(checkpoint_dir, manifest.processor or manifest.base_model)
    processor = load_processor(processor_ref, allow_download=allow_download)

    def load_base() -> Qwen3VLForConditionalGeneration:
        return load_base_model(base_ref, device=device, dtype=dtype, allow_download=allow_download,
                               attn_implementation=attn_implementation)

    if bases is None:
        model = load_base()
    else:
        model = bases.get((base_ref, str(device), str(dtype), attn_implementation), load_base)  # base_ref: resolved
    check_processor_matches_model(processor, model)
    # On a shared base the rows of tokens it lacked are written again with the same values (a pure function of it).
    vt_ids = add_visual_thought_tokens(model, processor.tokenizer, manifest.visual_thought_tokens)
    adapter_ref = None
    if manifest.adapter:
        adapter_ref = str((checkpoint_dir / manifest.adapter).resolve())
        model = apply_adapter(model, adapter_ref, merge=bases is None)
    f_phi = None
    if manifest.projection_head:
        f_phi = load_projection_head(checkpoint_dir / manifest.projection_head, device=device)
        hidden = model.config.text_config.hidden_size
        if f_phi.config.in_features != hidden:
            raise ModelLoadError(
                f"projection head takes {f_phi.config.in_features}-d states but the model's hidden size is {hidden}"
            )
    return PlannerModel(
        model=model,
        processor=processor,
        visual_thought_ids=vt_ids,
        num_latent_tokens=manifest.num_latent_tokens,
        prompt_style=manifest.prompt_style,
        prompt_template=manifest.prompt_template,
        latent_feedback=manifest.latent_feedback,
        visual_target_size=manifest.visual_target_size,
        stop_ids=stop_token_ids(model, processor.tokenizer),
        think_close_id=single_token_id(processor.tokenizer, THINK_CLOSE),
        f_phi=f_phi,
        device=device,
        dtype=dtype,
        base_ref=base_ref,
        adapter_ref=adapter_ref,
    )
