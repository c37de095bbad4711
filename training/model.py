"""The model being trained: the base Qwen3-VL with LoRA (or a full language-model fine-tune), the new token rows,
f_phi, Stage 1's ground-truth injection, and the stage result folders in the checkpoint format of planner.manifest.

What trains (seed appendix B, "Training and Compute"):
- LoRA (r 16, alpha 32) on the language model's q/k/v/o/gate/up/down projections only; the vision tower stays frozen,
  since Z_gt is its own output (with ``train_vision_tower`` a copy of it trains and is saved in the adapter, while
  the frozen original still encodes Z_gt);
- the rows of the three visual-thought tokens in ``embed_tokens`` and in the untied ``lm_head`` (PEFT
  ``trainable_token_indices``: only those rows train and are saved);
- f_phi, in the stages whose lambda_vis > 0.
With ``full_finetune`` every language-model weight trains instead (embeddings and lm_head whole), and the result is
a plain base model folder; there ``train_vision_tower`` trains the vision tower itself (building a base, the role VLM
pretraining plays), never in a stage that needs visual targets.

Shapes: B batch, L sequence, d hidden size, V vocabulary rows, N visual thoughts, K pads each, d_E feature size.
"""

from __future__ import annotations

import os
import shutil
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import torch
import torch.nn.functional as F
from peft import LoraConfig, PeftModel, get_peft_model
from peft.utils.other import _set_trainable
from torch import nn

from planner.latent import (
    ProjectionHead,
    ProjectionHeadConfig,
    frozen_vision_encoder,
    load_projection_head,
    save_projection_head,
)
from planner.manifest import MANIFEST_NAME, Manifest, ManifestError, resolve_ref, write_hashes
from planner.modeling import (
    ImageTextProcessor,
    VisualThoughtTokenIds,
    add_visual_thought_tokens,
    check_processor_matches_model,
    load_base_model,
    load_processor,
)

from .collator import IGNORE, model_inputs
from .config import TrainConfig
from .data import Restatement

ADAPTER_DIR = "adapter"
VISION_TOWER = "visual"  # Qwen3VLModel's vision tower, by the name PEFT's modules_to_save matches
BASE_DIR = "base"
F_PHI_FILE = "f_phi.safetensors"


class ModelSetupError(ValueError):
    """A base model or stage result that cannot be trained from, with the reason."""


# ----------------------------------------------------------------------------------------------------------------
# Where the weights come from


@dataclass(frozen=True)
class BaseSource:
    """The run's starting point, from ``base_model``: a planner checkpoint, a model folder or a hub id."""

    model_ref: str  # folder or hub id of the base weights
    processor_ref: str  # folder or hub id of the processor (tokenizer, image processor, chat template)
    f_phi: Optional[Path]  # a trained or initial f_phi to start from

    @property
    def local(self) -> bool:
        return Path(self.model_ref).is_dir()


def resolve_base(ref: str, k: int) -> BaseSource:
    folder = Path(ref)
    if not (folder / MANIFEST_NAME).is_file():
        return BaseSource(model_ref=ref, processor_ref=ref, f_phi=None)
    try:
        manifest = Manifest.load(folder)
    except ManifestError as exc:
        raise ModelSetupError(str(exc)) from exc
    if manifest.kind != "model" or not manifest.base_model:
        raise ModelSetupError(f"{folder}: base_model must be a model checkpoint, this one is {manifest.kind!r}")
    if manifest.adapter:
        raise ModelSetupError(
            f"{folder}: this checkpoint has a LoRA adapter; train from its base model, or from a full fine-tune "
            "(full_finetune = true writes a plain base model)"
        )
    if manifest.num_latent_tokens != k:
        raise ModelSetupError(f"{folder}: its num_latent_tokens is {manifest.num_latent_tokens}, the run's is {k}")
    f_phi = folder / manifest.projection_head if manifest.projection_head else None
    return BaseSource(
        model_ref=resolve_ref(folder, manifest.base_model),
        processor_ref=resolve_ref(folder, manifest.processor or manifest.base_model),
        f_phi=f_phi,
    )


# ----------------------------------------------------------------------------------------------------------------
# Building the trainee


def resolve_device(name: str) -> torch.device:
    """``auto``: cuda when present, else cpu."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def resolve_dtype(name: str, device: torch.device) -> torch.dtype:
    """``auto``: bfloat16 on cuda, float32 on cpu."""
    if name == "auto":
        return torch.bfloat16 if device.type == "cuda" else torch.float32
    return getattr(torch, name)


@dataclass
class Trainee:
    """Everything one stage trains, and what is needed to save it."""

    model: nn.Module  # the PeftModel (LoRA) or the Qwen3-VL model itself (full fine-tune)
    qwen: nn.Module  # the Qwen3VLForConditionalGeneration being called (LoRA layers injected in place)
    processor: ImageTextProcessor
    vt_ids: VisualThoughtTokenIds
    f_phi: ProjectionHead  # float32
    full_finetune: bool

    def language_model_parameters(self) -> list[tuple[str, nn.Parameter]]:
        """The trainable weights besides f_phi."""
        return [(n, p) for n, p in self.model.named_parameters() if p.requires_grad]


def lora_config(config: TrainConfig, vt_ids: VisualThoughtTokenIds) -> LoraConfig:
    """LoRA on the language model's projections, plus the visual-thought token rows (or, with
    ``lora.train_embeddings``, the whole embedding and lm_head)."""
    rows = list(vt_ids.as_tuple())
    embeddings = {"modules_to_save": ["embed_tokens", "lm_head"]} if config.lora.train_embeddings else {
        "trainable_token_indices": {"embed_tokens": rows, "lm_head": rows}}
    if config.train_vision_tower:
        embeddings["modules_to_save"] = [*embeddings.get("modules_to_save", []), VISION_TOWER]
    return LoraConfig(
        r=config.lora.r,
        lora_alpha=config.lora.alpha,
        lora_dropout=config.lora.dropout,
        target_modules=list(config.lora.target_modules),
        bias="none",
        **embeddings,
    )


def load_trainee(
    config: TrainConfig,
    base: BaseSource,
    *,
    start_from: Optional[Path],
    device: torch.device,
    dtype: torch.dtype,
) -> Trainee:
    """The base (or the previous stage's result, ``start_from``) ready to train on ``device``."""
    model_ref, processor_ref = base.model_ref, base.processor_ref
    if config.full_finetune and start_from is not None:
        model_ref = processor_ref = str(start_from / BASE_DIR)
    processor = load_processor(processor_ref)
    model = load_base_model(model_ref, device=device, dtype=dtype)
    f_phi_path = start_from / F_PHI_FILE if start_from is not None else base.f_phi
    f_phi = load_projection_head(f_phi_path, device=device) if f_phi_path is not None else None
    adapter = start_from / ADAPTER_DIR if start_from is not None and not config.full_finetune else None
    return prepare_trainee(config, model, processor, adapter=adapter, f_phi=f_phi)


def prepare_trainee(
    config: TrainConfig,
    model,
    processor: ImageTextProcessor,
    *,
    adapter: Optional[Path] = None,
    f_phi: Optional[ProjectionHead] = None,
) -> Trainee:
    """Make a loaded Qwen3-VL model trainable as configured: visual-thought tokens, LoRA (a new one, or ``adapter``
    to continue) or a full fine-tune, f_phi (a new one when None), gradient checkpointing."""
    device = model.device
    check_processor_matches_model(processor, model)
    vt_ids = add_visual_thought_tokens(model, processor.tokenizer)
    model.config.use_cache = False
    if config.full_finetune:
        model.requires_grad_(False)
        model.model.language_model.requires_grad_(True)
        model.lm_head.requires_grad_(True)
        if config.train_vision_tower:
            model.model.visual.requires_grad_(True)
        peft_or_model, qwen = model, model
    else:
        if adapter is not None:
            peft_or_model = PeftModel.from_pretrained(model, str(adapter), is_trainable=True)
            if config.train_vision_tower:
                train_vision_tower_copy(peft_or_model)
        else:
            peft_or_model = get_peft_model(model, lora_config(config, vt_ids))
        qwen = peft_or_model.get_base_model()
    if not (config.full_finetune and config.train_vision_tower):
        check_vision_tower_frozen(qwen)

    text, vision = qwen.config.text_config, qwen.config.vision_config
    if f_phi is None:
        f_phi = ProjectionHead(ProjectionHeadConfig(text.hidden_size, vision.out_hidden_size, config.f_phi_hidden))
    if (f_phi.config.in_features, f_phi.config.out_features) != (text.hidden_size, vision.out_hidden_size):
        raise ModelSetupError(
            f"f_phi maps {f_phi.config.in_features} -> {f_phi.config.out_features} features, the model needs "
            f"{text.hidden_size} -> {vision.out_hidden_size}"
        )
    f_phi = f_phi.to(device=device, dtype=torch.float32)

    use_checkpointing = config.gradient_checkpointing
    if use_checkpointing is None:
        use_checkpointing = device.type == "cuda"
    if use_checkpointing:
        # Non-reentrant: the injected targets and the frozen embeddings are inputs without requires_grad.
        qwen.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    return Trainee(peft_or_model, qwen, processor, vt_ids, f_phi, config.full_finetune)


def is_vision_tower_weight(name: str) -> bool:
    """A weight of the vision tower by its parameter name: the tower itself in a full fine-tune (``model.visual.…``),
    its trained copy in a LoRA run (``base_model.model.model.visual.modules_to_save.default.…``)."""
    return f".{VISION_TOWER}." in f".{name}"


def train_vision_tower_copy(peft_model: PeftModel) -> None:
    """A continued adapter that did not train the tower starts to: a trained copy of it joins the adapter's
    ``modules_to_save`` (initialised as the base's tower, which stays frozen beside it for Z_gt)."""
    adapter_config = peft_model.peft_config[peft_model.active_adapter]
    saved = list(adapter_config.modules_to_save or [])
    if VISION_TOWER in saved:
        return
    adapter_config.modules_to_save = [*saved, VISION_TOWER]
    # PEFT's own call for wrapping modules_to_save (what get_peft_model does for a new adapter); public API has no
    # way to add one to a loaded adapter.
    _set_trainable(peft_model, peft_model.active_adapter, module_names=[VISION_TOWER], inference_mode=False)


def check_vision_tower_frozen(qwen: nn.Module) -> None:
    """Z_gt is the frozen vision encoder's output (E, ``planner.latent.frozen_vision_encoder``), so nothing in it may
    train: no LoRA layer, no trainable weight."""
    encoder = frozen_vision_encoder(qwen)
    for name, module in encoder.named_modules():
        if hasattr(module, "lora_A"):
            raise ModelSetupError(f"LoRA reached the vision tower ({name}); restrict lora.target_modules")
    trainable = [n for n, p in encoder.named_parameters() if p.requires_grad]
    if trainable:
        raise ModelSetupError(f"vision tower weights would train: {trainable[:3]}")


# ----------------------------------------------------------------------------------------------------------------
# The forward pass and the three loss components


@contextmanager
def inject_visual_targets(qwen: nn.Module, pad_id: int, targets: torch.Tensor):
    """Stage 1: Z_gt [N, K, d] replaces the input embeddings at the N*K ``<|vt_pad|>`` positions.

    A forward hook on the embedding module the model calls (PEFT's wrapper when token rows train), so input_ids
    still reach the model and M-RoPE, the image placeholders and DeepStack work exactly as without injection.
    """
    embed = qwen.get_input_embeddings()

    def replace_pads(module, args, output):  # output: [B, L, d]
        pads = args[0] == pad_id  # [B, L]
        rows = targets.reshape(-1, output.shape[-1])  # [N*K, d], row-major over (batch, position) like pads
        if int(pads.sum()) != rows.shape[0]:
            raise ValueError(f"{int(pads.sum())} pad positions but {rows.shape[0]} target rows to inject")
        return output.masked_scatter(pads.unsqueeze(-1), rows.to(output.dtype))

    handle = embed.register_forward_hook(replace_pads)
    try:
        yield
    finally:
        handle.remove()


def mean_or_zero(values: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
    return values.mean() if values.numel() else anchor.sum() * 0.0


def token_losses(hidden: torch.Tensor, lm_head: nn.Module, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """(CE_trace, CE_plan): next-token cross-entropy over the labelled trace and plan tokens, fp32.

    The logits are computed only at the labelled positions: on the 8B a full [B, L, V] fp32 logit tensor would be
    several GB.
    """
    labels = batch["labels"][:, 1:]  # [B, L-1]: position t predicts token t+1
    selected = labels != IGNORE
    logits = lm_head(hidden[:, :-1][selected]).float()  # [T, V]
    ce = F.cross_entropy(logits, labels[selected], reduction="none")  # [T]
    trace = batch["trace_mask"][:, 1:][selected]
    plan = batch["plan_mask"][:, 1:][selected]
    return mean_or_zero(ce[trace], logits), mean_or_zero(ce[plan], logits)


def pad_states(hidden: torch.Tensor, input_ids: torch.Tensor, pad_id: int, k: int) -> torch.Tensor:
    """H of every thought in the batch: the last-layer (post-norm) hidden states AT the pads, unshifted, as the
    runtime reads the latent state; [N, K, d], row-major over (batch, position)."""
    return hidden[input_ids == pad_id].view(-1, k, hidden.shape[-1])


def visual_alignment_loss(latent_state: torch.Tensor, f_phi: nn.Module, z_gt: Optional[torch.Tensor]) -> torch.Tensor:
    """L_vis = mean over thoughts and their K tokens of 1 - cos(f_phi(H), Z_gt), in fp32. H: [N, K, d]."""
    if latent_state.shape[0] == 0:
        # A batch without thoughts (Stage 3) still touches f_phi, so that every process of a multi-GPU run reduces
        # the same parameters.
        return sum(p.sum() for p in f_phi.parameters()) * 0.0
    z = f_phi(latent_state.float())  # [N, K, d_E]
    if z_gt is None or z_gt.shape != z.shape:
        raise ValueError(f"visual targets of shape {None if z_gt is None else tuple(z_gt.shape)} for thoughts {tuple(z.shape)}")
    return (1.0 - F.cosine_similarity(z, z_gt.float(), dim=-1)).mean()


def thought_starts(input_ids: torch.Tensor, pad_id: int, k: int) -> list[int]:
    """Positions of the first pad of each visual thought in one sequence [L], in order."""
    pads = (input_ids == pad_id).nonzero().flatten().tolist()
    return pads[::k]


def projected_forward(qwen: nn.Module, f_phi: nn.Module, example: dict, pad_id: int, k: int):
    """One sequence through the model as the runtime decodes it with ``latent_feedback = "projected"``.

    Each thought's pads first enter as the pad embedding, giving H; then the span is computed again with
    Z = f_phi(H) at its pads, and everything after it attends to that. Done exactly, as the runtime does: segment j
    runs from thought j-1's pads (now carrying Z_{j-1}) through thought j's end (its pads still the pad embedding),
    over the KV cache of what came before; the cache is then cut back to thought j's first pad. Cost: the sequence
    once plus (K + 1) tokens per thought, in N + 1 forwards.

    ``example``: one unpadded sequence's batch entries (input_ids [1, L], mm_token_type_ids, pixel_values,
    image_grid_thw). Returns the final-pass hidden states [1, L, d] (what the cross-entropy reads) and H [N, K, d]
    (what the alignment reads).
    """
    from transformers import DynamicCache

    input_ids = example["input_ids"]  # [1, L]
    length = input_ids.shape[1]
    position_ids, _ = qwen.model.get_rope_index(input_ids, example["mm_token_type_ids"], example["image_grid_thw"])
    starts = thought_starts(input_ids[0], pad_id, k)  # s_j
    cache = DynamicCache(config=qwen.config.text_config)
    embed = qwen.get_input_embeddings()
    pieces, latent_states = [], []
    z_prev: Optional[torch.Tensor] = None  # Z of the thought whose pads open the current segment
    begin = 0
    for j, end in enumerate([s + k + 1 for s in starts] + [length]):  # a segment ends after thought j's vt_end
        if j == 0:
            out = qwen.model(
                input_ids=input_ids[:, :end], pixel_values=example["pixel_values"],
                image_grid_thw=example["image_grid_thw"], mm_token_type_ids=example["mm_token_type_ids"][:, :end],
                position_ids=position_ids[:, :, :end], cache=cache, use_cache=True,
            )
        else:
            embeds = embed(input_ids[:, begin:end])  # [1, n, d]
            embeds = torch.cat([z_prev.to(embeds.dtype).unsqueeze(0), embeds[:, k:]], dim=1)  # Z_{j-1} at its pads
            out = qwen.model.language_model(
                inputs_embeds=embeds, position_ids=position_ids[:, :, begin:end], cache=cache, use_cache=True
            )
        hidden = out.last_hidden_state  # [1, end - begin, d]
        if j == len(starts):
            pieces.append(hidden)
            break
        s = starts[j]
        latent_states.append(hidden[0, s - begin : s - begin + k])  # H_j: [K, d]
        z_prev = f_phi(latent_states[-1].float())  # Z_j: [K, d_E]
        pieces.append(hidden[:, : s - begin])  # up to thought j's pads: final; its pads are recomputed with Z_j
        cache.crop(-(end - s))  # forget thought j's pads and end: they are fed again with Z_j
        begin = s
    final = torch.cat(pieces, dim=1)  # [1, L, d]
    if final.shape[1] != length:
        raise RuntimeError(f"projected forward produced {final.shape[1]} positions for a sequence of {length}")
    h = torch.stack(latent_states) if latent_states else final.new_zeros(0, k, final.shape[-1])
    return final, h


def split_batch(batch: dict) -> list[dict]:
    """A right-padded batch as its B unpadded one-sequence batches (the model's inputs only)."""
    patches = batch["image_grid_thw"].prod(dim=-1).tolist()  # image patches of each example, in order
    offsets = [0]
    for n in patches:
        offsets.append(offsets[-1] + int(n))
    out = []
    for b, length in enumerate(batch["attention_mask"].sum(dim=1).tolist()):
        out.append({
            "input_ids": batch["input_ids"][b : b + 1, :length],
            "mm_token_type_ids": batch["mm_token_type_ids"][b : b + 1, :length],
            "pixel_values": batch["pixel_values"][offsets[b] : offsets[b + 1]],
            "image_grid_thw": batch["image_grid_thw"][b : b + 1],
        })
    return out


class CurriculumModel(nn.Module):
    """The model and f_phi as one module (one DDP wrapper), whose forward returns the three loss components.

    ``latent_feedback``: "none" — one teacher-forced forward, the pads enter as the pad embedding; "projected" —
    later tokens read the pads recomputed from Z = f_phi(H), exactly as the runtime decodes (``projected_forward``),
    one sequence at a time. Stage 1 (``inject``) is the same for both: Z_gt at the pads, one forward.
    """

    def __init__(self, qwen: nn.Module, f_phi: nn.Module, vt_ids: VisualThoughtTokenIds, k: int,
                 latent_feedback: str = "none"):
        super().__init__()
        self.qwen = qwen
        self.f_phi = f_phi
        self.vt = vt_ids
        self.k = k
        self.latent_feedback = latent_feedback

    def forward(self, batch: dict, *, inject: bool, align: bool) -> dict[str, torch.Tensor]:
        z_gt = batch.get("visual_targets")  # [N, K, d_E] or absent
        has_thoughts = bool((batch["input_ids"] == self.vt.pad).any())
        if self.latent_feedback == "projected" and not inject and has_thoughts:
            hidden, latent_state = self._projected(batch)
        else:
            injection = nullcontext()
            if inject and has_thoughts:
                if z_gt is None:
                    raise ValueError("Stage 1 injection needs visual targets for the batch's thoughts")
                injection = inject_visual_targets(self.qwen, self.vt.pad, z_gt)
            with injection:
                hidden = self.qwen.model(**model_inputs(batch), use_cache=False).last_hidden_state  # [B, L, d]
            latent_state = pad_states(hidden, batch["input_ids"], self.vt.pad, self.k)
        ce_trace, ce_plan = token_losses(hidden, self.qwen.lm_head, batch)
        if align:
            l_vis = visual_alignment_loss(latent_state, self.f_phi, z_gt)
        else:
            l_vis = torch.zeros((), device=hidden.device)
        return {"ce_plan": ce_plan, "ce_trace": ce_trace, "l_vis": l_vis}

    def _projected(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """Final hidden states [B, L, d] (zeros past each sequence's end) and H [N, K, d] in batch order."""
        rows, states = [], []
        length = batch["input_ids"].shape[1]
        for example in split_batch(batch):
            hidden, latent_state = projected_forward(self.qwen, self.f_phi, example, self.vt.pad, self.k)
            rows.append(F.pad(hidden, (0, 0, 0, length - hidden.shape[1])))
            states.append(latent_state)
        return torch.cat(rows), torch.cat(states)


# ----------------------------------------------------------------------------------------------------------------
# Saving: stage results are planner checkpoints


def link_or_copy_tree(src: Path, dst: Path) -> None:
    """dst as a copy of src whose files are hard links where the filesystem allows (a base model is GBs)."""

    def link(s, d):
        try:
            os.link(s, d)
        except OSError:
            shutil.copy2(s, d)

    shutil.copytree(src, dst, copy_function=link, symlinks=False)


def save_stage_result(
    trainee: Trainee,
    folder: Path,
    *,
    config: TrainConfig,
    base_model_ref: str,
    processor_ref: Optional[str],
    notes: str,
    restatement: Restatement = Restatement(),
) -> Path:
    """Write a servable checkpoint folder (planner.json, adapter/ or base/, f_phi) atomically: built under a temp
    name and renamed, so a folder under the final name is always complete.

    ``base_model_ref`` / ``processor_ref`` are what planner.json names (relative to ``folder``, or hub ids); a full
    fine-tune names its own ``base/``, which holds its processor too.
    """
    tmp = folder.with_name(f".{folder.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    if trainee.full_finetune:
        trainee.qwen.save_pretrained(tmp / BASE_DIR)
        trainee.processor.save_pretrained(tmp / BASE_DIR)
        base_model_ref, processor_ref, adapter = BASE_DIR, None, None
    else:
        trainee.model.save_pretrained(tmp / ADAPTER_DIR)
        adapter = ADAPTER_DIR
    save_projection_head(trainee.f_phi, tmp / F_PHI_FILE)
    Manifest(
        name=config.name,
        kind="model",
        base_model=base_model_ref,
        processor=processor_ref,
        adapter=adapter,
        projection_head=F_PHI_FILE,
        num_latent_tokens=config.num_latent_tokens,
        prompt_style=config.prompt_style,
        prompt_template=config.prompt_template,
        latent_feedback=config.latent_feedback,
        visual_target_size=config.visual_target_size,
        restated_points=restatement.points,
        restated_occupants=restatement.occupants,
        notes=notes,
    ).save(tmp)
    write_hashes(tmp)
    if folder.exists():
        shutil.rmtree(folder)
    tmp.rename(folder)
    return folder
